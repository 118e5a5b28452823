//! `gyro-server` as a library: every module of the server, for the binary (`src/main.rs`, the
//! command line over them) and for code that drives the services without a process — the fuzz
//! targets under `fuzz/` and the request-robustness tests, through [`request_check`].
//!
//! The map of the crate, in the shape of the system (see `../shared/ARCHITECTURE.md`):
//!
//! | module | what | serves or uses |
//! |---|---|---|
//! | [`sim_service`] | the gRPC simulator service `gyro.sim.v1.Simulator`: batches, sessions, limits, and `dm_env_rpc.v1.Environment` over the same batches (`dm_env`); `gyro-server sim` | `gyro-sim` |
//! | [`learner_service`] | the learner service: run manager and threads, SQLite store, gRPC `gyro.learner.v1.Learner`, HTTP API + SSE + `/metrics` + dashboard; `gyro-server learner` | `gyro-learner`, [`remote_env`] |
//! | [`remote_env`] | `RemoteEnv`: the learner's environment over one or more sim servers (sharding, failover) | the sim service's gRPC |
//! | [`commands`] | the other commands, one file each: `up`, `rollout`, `eval`, `dataset`, `train`, `compare`, `bench`, `health` | both services |
//! | [`sweep_worker`] | a worker of an external sweep: claims a run from the learner, reports its events and its final report | the learner service's gRPC |
//! | [`request_check`] | decoding and validating requests without a network, for the fuzz targets and `tests/request_fuzz.rs` | both services |
//! | [`util`] | what several commands share: environment options, log setup, allocator settings, graceful shutdown | — |
//!
//! Runs are planned and trained by one orchestration in the learner crate (`gyro_learner::run`),
//! which `commands::train`, the learner service's run threads and sweep workers all call;
//! `commands::up` is the learner service plus a default run.

pub mod commands;
pub mod learner_service;
pub mod remote_env;
pub mod request_check;
pub mod sim_service;
pub mod sweep_worker;
pub mod util;
