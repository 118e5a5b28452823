//! The 2-DOF gyroscope, simulated exactly as `spec/gyroscope.md` specifies.
//!
//! - [`params`]: constants, inertias, friction presets, derived parameters (spec §1);
//! - [`dynamics`]: the equations of motion as pure functions, invariants, generic RK4 and an
//!   adaptive Dormand–Prince reference integrator (spec §2–§3);
//! - [`config`]: environment options, randomization presets, reset ranges, references (§3–§5);
//! - [`reward`]: the seven rewards (§6);
//! - [`batch`]: the batched, seeded, autoresetting environment ([`BatchEnv`]);
//! - [`policy`]: the [`Policy`] interface every controller implements, and the feedback-linearization
//!   controller [`FlController`] (§7);
//! - [`classical`]: the robust classical baselines (PID per axis, FL with integral action) and the
//!   registry that names every classical controller;
//! - [`eval`]: the evaluation protocol and its metrics (§8);
//! - [`scenario`]: the named scenarios (§10).
//!
//! No networking and no machine learning live here.

pub mod batch;
pub mod classical;
pub mod config;
pub mod dynamics;
pub mod eval;
pub mod fastmath;
pub mod params;
pub mod policy;
pub mod reward;
pub mod scenario;

pub use batch::{BatchEnv, StepBuffers, TrueState, ACT_DIM, OBS_DIM};
pub use config::{EnvConfig, Randomization};
pub use eval::{evaluate, EvalOptions, EvalReport, Trajectory};
pub use policy::{FlController, Policy, PolicyInput};
pub use scenario::Scenario;

/// Everything that can go wrong at the simulator's boundary.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SimError {
    #[error("unknown {kind} `{name}` (known: {known})")]
    UnknownName {
        kind: &'static str,
        name: String,
        known: &'static str,
    },
    #[error("invalid environment configuration: {0}")]
    InvalidConfig(String),
    #[error("batch size must be between 1 and {max}, got {requested}")]
    InvalidBatchSize { requested: usize, max: usize },
    #[error("expected {expected} action values (N × 2), got {got}")]
    ActionShape { expected: usize, got: usize },
    #[error("action of instance {instance}, component {component} is not finite ({value})")]
    NonFiniteAction {
        instance: usize,
        component: usize,
        value: f32,
    },
    #[error("policy `{policy}` failed: {message}")]
    Policy { policy: String, message: String },
}
