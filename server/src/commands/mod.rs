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
//! | `dataset` | [`dataset`] | an offline dataset (presets fl-expert, fl-noisy, random, mixed) as safetensors |
//! | `train` | [`train`] | one training run into a run directory, from a run spec (the learner service's orchestration) |
//! | `sweep` | [`sweep`] | a whole sweep file on this machine (no server): its runs, then their comparison |
//! | `compare` | [`compare`] | finished run directories beside the report's TD3 and FL columns, curves and plots |
//! | `bench sim`, `bench learner`, `bench http` | [`bench`] (`bench/http.rs` for `http`) | throughput: environment steps, updates, and a learner's HTTP API under load |
//! | `health` | [`health`] | probe a server's gRPC health and/or `/healthz` (the container images' health check) |

pub mod algorithms;
pub mod bench;
pub mod compare;
pub mod dataset;
pub mod eval;
pub mod health;
pub mod rollout;
pub mod sweep;
pub mod train;
pub mod up;
