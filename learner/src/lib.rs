//! Off-policy learning for the gyroscope (TRQAM, QAM, ParPI, TD3, TD3+BC, SAC, BC, FQL): the
//! algorithms, the shared training loop, and the one orchestration that turns a run spec into a run.
//!
//! The math follows `spec/algorithms.md`. Modules, bottom up:
//!
//! | module | its one job |
//! |---|---|
//! | [`error`] | the error type; every failure says what was being done |
//! | [`rng`] | seeded random tensors from the run's RNG ([`rng::RunRng`]) |
//! | [`ops`] | elementwise ops candle lacks: exact fused GELU backward, stable softplus |
//! | [`norm`] | LayerNorm for the hand-written passes: candle's `layer_norm_slow` bit for bit, one pass per row |
//! | [`params`] | [`ParamStore`]: named, ordered candle `Var`s; save/restore, deep copies for targets |
//! | [`nn`] | [`Mlp`] and ensembles: init, tracked/detached forward, hand-written input VJP, aggregation |
//! | [`optim`] | [`Adam`] with exact state save/restore, global-norm clipping, Polyak updates |
//! | [`transitions`] | the column layout of transitions and the autoreset rule for env steps |
//! | [`replay`] | [`ReplayBuffer`]: ring buffer, seeded uniform minibatches, exact save/restore |
//! | [`dataset`] | [`Dataset`]: the offline safetensors format, validated loading, atomic writes |
//! | [`actors`] | remote actors: the online phase's experience source ([`actors::ActorMode`]) and the hook the loop serves them through |
//! | [`features`] | observation features the networks see (`raw`, or the tracking `errors`) and the wrapper that applies them |
//! | [`algo`] | the [`algo::Algorithm`] trait the training loop drives, and its evaluation adapter |
//! | [`algos`] | the algorithms, one file each, their kit, and the registry: the one place an algorithm is named |
//! | [`export`] | a deterministic policy as plain data, its ONNX graph, and the export of a run's checkpoint |
//! | [`train`] | the shared training loop: offline and online phases, evaluation, metric events, exact checkpoints |
//! | [`env`] | [`env::EnvSource`]: the trait every environment source (local or remote) implements |
//! | [`datagen`] | the named offline datasets (`fl-expert`, `fl-noisy`, `random`, `mixed`) and their generator |
//! | [`flow`] | [`FlowPolicy`]: velocity field, Euler ODE sampler, flow-matching loss L_BC |
//! | [`run`] | the orchestration: run spec → validated plan → trained run directory with reports and plots |
//! | [`compare`] | the comparison of runs (per method mean ± std, the report's columns, curves, KL tracking): one library for the CLI, the service and the dashboard |
//! | [`plot`] | SVG plots: step responses, learning curves, comparison curves |
//! | [`tensorboard`] | TensorBoard event files (TFRecord framing, scalar summaries) and their sink |
//!
//! Conventions: tensors are row-major `[B, …]`; ensembles put members first, `[E, B, …]`.
//! Parameters are F32 in training and F64 in gradient checks (everything is dtype-generic).
//! Environments are reached only through the `gyro-sim` crate.

pub mod actors;
pub mod algo;
pub mod algos;
pub mod compare;
pub mod datagen;
pub mod dataset;
pub mod env;
pub mod error;
pub mod export;
pub mod features;
pub mod flow;
pub mod gemm;
mod io;
pub mod nn;
pub mod norm;
pub mod ops;
pub mod optim;
pub mod params;
pub mod plot;
pub mod replay;
pub mod rng;
pub mod run;
pub mod tensorboard;
pub mod train;
pub mod transitions;

pub use dataset::{Dataset, DatasetMeta, DATASET_FORMAT_VERSION};
pub use error::{LearnerError, Result};
pub use flow::{FlowActor, FlowConfig, FlowPolicy};
pub use nn::{aggregate, Activation, Aggregate, Init, Mlp, MlpConfig, MlpWeights};
pub use optim::{clip_grad_norm, grad_norm, polyak_update, Adam, AdamConfig, DEFAULT_TAU};
pub use params::ParamStore;
pub use replay::{Batch, ReplayBuffer, BYTES_PER_TRANSITION};
pub use rng::RunRng;
pub use transitions::{TransitionColumns, TransitionsRef};
