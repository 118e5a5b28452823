//! One orchestration: a run spec becomes a run. [`plan`] validates a [`RunSpec`] and fills its
//! defaults (one table of them, in [`spec`]); [`execute`] trains the plan into a run directory
//! and writes its reports and plots. `gyro-server train`, the learner service (dashboard,
//! `gyroctl`, gRPC) and sweeps ([`sweep`]: many specs from one file) all go through these two functions, so the same spec with the
//! same seed is the same run everywhere. [`checkpoints`] picks a trained run's checkpoint (the
//! best evaluation's or the latest) and loads its policy, for serving and export.

pub mod checkpoints;
pub mod execute;
pub mod spec;
pub mod sweep;

pub use checkpoints::{CheckpointError, Selected, Which};
pub use execute::{
    checkpoint_step, execute, load_trained, local_env, read_metrics, read_run_file, EnvFactory,
    RunDir, RunFile, RunHooks,
};
pub use spec::{plan, DataChoice, Plan, RunSpec, DEFAULT_OFFLINE_STEPS};
pub use sweep::{Execution, SweepRun, SweepSpec, MAX_SWEEP_RUNS};
