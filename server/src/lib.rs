//! `gyro-server` as a library: every module of the server, for the binary (`src/main.rs`, the
//! command line over them) and for code that drives the services without a process — the fuzz
//! targets under `fuzz/` and the request-robustness tests, through [`request_check`].

pub mod commands;
pub mod learner_service;
pub mod remote_env;
pub mod request_check;
pub mod sim_service;
pub mod util;
