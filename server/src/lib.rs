//! `gyro-server` as a library: every module of the server, for the binary (`src/main.rs`, the
//! command line over them) and for code that drives the services without a process — the fuzz
//! targets under `fuzz/` and the request-robustness tests, through [`request_check`].

pub mod bench;
pub mod bench_http;
pub mod compare_cmd;
pub mod dataset_cmd;
pub mod envargs;
pub mod learner;
pub mod plot;
pub mod remote_env;
pub mod request_check;
pub mod shutdown;
pub mod sim_commands;
pub mod sim_service;
pub mod train_cmd;
pub mod up;
