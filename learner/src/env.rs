//! Where experience comes from: the [`EnvSource`] trait over batched, autoresetting gyroscopes.
//!
//! Algorithms and the training loop see environments only through this trait, so an in-process
//! [`LocalEnv`] (the `gyro-sim` batch) and a remote source (gRPC to simulator servers) are
//! interchangeable. Every source follows the simulator's autoreset contract: the step after a
//! truncation ignores the instance's action and returns its new first observation (`first = 1`).

use gyro_sim::{BatchEnv, EnvConfig, StepBuffers, TrueState};

use crate::error::{LearnerError, Result};

/// A batch of N environments stepped together.
pub trait EnvSource: Send {
    /// Number of instances N.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The environment configuration every instance runs.
    fn config(&self) -> &EnvConfig;
    /// Starts a new episode in every instance.
    fn reset(&mut self) -> Result<&StepBuffers>;
    /// One control step with N × 2 normalized actions.
    fn step(&mut self, actions: &[f32]) -> Result<&StepBuffers>;
    /// True states, for model-based controllers (FL) that generate data; sources that cannot
    /// observe them return an error.
    fn true_states(&self, out: &mut Vec<TrueState>) -> Result<()> {
        let _ = out;
        Err(LearnerError::Invalid(
            "this environment source does not expose true states".to_string(),
        ))
    }
}

/// The in-process source: a [`BatchEnv`] of the `gyro-sim` crate.
pub struct LocalEnv {
    env: BatchEnv,
}

impl LocalEnv {
    /// N instances seeded with `seed`, stepped on `threads` threads (see [`BatchEnv::new`]).
    pub fn new(config: EnvConfig, n: usize, seed: u64, threads: usize) -> Result<LocalEnv> {
        let env = BatchEnv::new(config, n, seed, threads).map_err(sim_error)?;
        Ok(LocalEnv { env })
    }
}

pub(crate) fn sim_error(e: gyro_sim::SimError) -> LearnerError {
    LearnerError::Invalid(format!("simulator: {e}"))
}

impl EnvSource for LocalEnv {
    fn len(&self) -> usize {
        self.env.len()
    }

    fn config(&self) -> &EnvConfig {
        self.env.config()
    }

    fn reset(&mut self) -> Result<&StepBuffers> {
        Ok(self.env.reset())
    }

    fn step(&mut self, actions: &[f32]) -> Result<&StepBuffers> {
        self.env.step(actions).map_err(sim_error)
    }

    fn true_states(&self, out: &mut Vec<TrueState>) -> Result<()> {
        self.env.true_states(out);
        Ok(())
    }
}
