//! The `gyro-server` commands, one file each, each with its arguments (`…Args`, for clap) and
//! `run(args)`. The two service commands live with their services: `sim` is
//! [`crate::sim_service::run`] and `learner` is [`crate::learner_service::run`].
//!
//! | command | file | what |
//! |---|---|---|
//! | `algorithms` | [`algorithms`] | the algorithm registry: every algorithm, or one's settings with their defaults |
//! | `up` | [`up`] | the learner service with the in-process simulator and a default TRQAM run: everything on one machine |
//! | `rollout` | [`rollout`] | one scenario episode with a controller, as JSON or CSV (and a plot) |
//! | `eval` | [`eval`] | the evaluation protocol for a controller or a trained run directory |
//! | `baselines` | [`baselines`] | every classical controller (fl, pid, fl-i) on the protocol, nominal and randomized; `--tune` reruns the gain search |
//! | `dataset` | [`dataset`] | an offline dataset (presets fl-expert, fl-noisy, random, mixed) as safetensors |
//! | `train` | [`train`] | one training run into a run directory, from a run spec (the learner service's orchestration) |
//! | `sweep` | [`sweep`] | a whole sweep file on this machine (no server): its runs, then their comparison |
//! | `compare` | [`compare`] | finished run directories beside the report's TD3 and FL columns, curves and plots |
//! | `bench sim`, `bench learner`, `bench http`, `bench act` | [`bench`] (`bench/http.rs`, `bench/act.rs`) | throughput: environment steps, updates, a learner's HTTP API under load, and Act's latency (REST or gRPC) |
//! | `health` | [`health`] | probe a server's gRPC health and/or `/healthz` (the container images' health check) |
//! | `export` | [`export`] | a trained run's deterministic policy as an ONNX file |
//! | `card` | [`card`] | a trained run's controller for `models/`: the ONNX file and its card, evaluated beside the classical controllers |
//! | `act` | [`act`] | a trained run's native policy on JSON observations (the reference for exported files) |
//! | `simulate` | [`simulate`] | the batched simulator driven by recorded actions (.npy in, .npy out): the reference for simulator clients |

pub mod act;
pub mod algorithms;
pub mod baselines;
pub mod bench;
pub mod card;
pub mod compare;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod health;
pub mod rollout;
pub mod simulate;
pub mod sweep;
pub mod train;
pub mod up;
