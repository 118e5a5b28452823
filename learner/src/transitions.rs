//! The column layout of transitions (s, a, r, s′, terminal, truncated) shared by the replay buffer
//! and the dataset format, its validation, and the rule that turns an autoresetting environment's
//! step into transitions.
//!
//! Columns are flat and row-major: observations N × [`OBS_DIM`], actions N × [`ACT_DIM`], rewards N,
//! next observations N × [`OBS_DIM`], and two flag columns of N bytes holding 0 or 1. Truncation at
//! the episode time limit is not terminal (spec §0): the TD target bootstraps through it.

use gyro_sim::{StepBuffers, ACT_DIM, OBS_DIM};

use crate::error::{ensure, Result};

/// Borrowed transition columns.
#[derive(Clone, Copy, Debug)]
pub struct TransitionsRef<'a> {
    pub observations: &'a [f32],
    pub actions: &'a [f32],
    pub rewards: &'a [f32],
    pub next_observations: &'a [f32],
    pub terminals: &'a [u8],
    pub truncations: &'a [u8],
}

/// Owned transition columns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransitionColumns {
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub terminals: Vec<u8>,
    pub truncations: Vec<u8>,
}

fn first_non_finite(name: &str, values: &[f32], width: usize) -> Result<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(crate::error::invalid(format!(
            "{name}: non-finite value {} at row {}, column {}",
            values[i],
            i / width,
            i % width
        )));
    }
    Ok(())
}

impl<'a> TransitionsRef<'a> {
    /// Number of transitions (the length of the reward column).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks that every column has N rows, values are finite and flags are 0 or 1.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let check = |name: &str, got: usize, width: usize| -> Result<()> {
            ensure!(
                got == n * width,
                "{name}: {got} values, expected {n} rows × {width} = {}",
                n * width
            );
            Ok(())
        };
        check("observations", self.observations.len(), OBS_DIM)?;
        check("actions", self.actions.len(), ACT_DIM)?;
        check("next_observations", self.next_observations.len(), OBS_DIM)?;
        check("terminals", self.terminals.len(), 1)?;
        check("truncations", self.truncations.len(), 1)?;
        first_non_finite("observations", self.observations, OBS_DIM)?;
        first_non_finite("actions", self.actions, ACT_DIM)?;
        first_non_finite("rewards", self.rewards, 1)?;
        first_non_finite("next_observations", self.next_observations, OBS_DIM)?;
        for (name, flags) in [
            ("terminals", self.terminals),
            ("truncations", self.truncations),
        ] {
            if let Some(i) = flags.iter().position(|&f| f > 1) {
                return Err(crate::error::invalid(format!(
                    "{name}: row {i} holds {}, flags must be 0 or 1",
                    flags[i]
                )));
            }
        }
        Ok(())
    }

    /// Rows `start..start + len` (callers check the range).
    pub(crate) fn rows(&self, start: usize, len: usize) -> TransitionsRef<'a> {
        let r = |w: usize| start * w..(start + len) * w;
        TransitionsRef {
            observations: &self.observations[r(OBS_DIM)],
            actions: &self.actions[r(ACT_DIM)],
            rewards: &self.rewards[r(1)],
            next_observations: &self.next_observations[r(OBS_DIM)],
            terminals: &self.terminals[r(1)],
            truncations: &self.truncations[r(1)],
        }
    }
}

impl TransitionColumns {
    /// `n` rows of zeros.
    pub fn zeros(n: usize) -> TransitionColumns {
        TransitionColumns {
            observations: vec![0.0; n * OBS_DIM],
            actions: vec![0.0; n * ACT_DIM],
            rewards: vec![0.0; n],
            next_observations: vec![0.0; n * OBS_DIM],
            terminals: vec![0; n],
            truncations: vec![0; n],
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn view(&self) -> TransitionsRef<'_> {
        TransitionsRef {
            observations: &self.observations,
            actions: &self.actions,
            rewards: &self.rewards,
            next_observations: &self.next_observations,
            terminals: &self.terminals,
            truncations: &self.truncations,
        }
    }

    /// Appends validated transitions.
    pub fn extend(&mut self, t: TransitionsRef<'_>) -> Result<()> {
        t.validate()?;
        self.observations.extend_from_slice(t.observations);
        self.actions.extend_from_slice(t.actions);
        self.rewards.extend_from_slice(t.rewards);
        self.next_observations
            .extend_from_slice(t.next_observations);
        self.terminals.extend_from_slice(t.terminals);
        self.truncations.extend_from_slice(t.truncations);
        Ok(())
    }

    /// Overwrites rows `dst..dst + t.len()` with `t` (callers check the range).
    pub(crate) fn write_rows(&mut self, dst: usize, t: TransitionsRef<'_>) {
        let n = t.len();
        let r = |w: usize| dst * w..(dst + n) * w;
        self.observations[r(OBS_DIM)].copy_from_slice(t.observations);
        self.actions[r(ACT_DIM)].copy_from_slice(t.actions);
        self.rewards[r(1)].copy_from_slice(t.rewards);
        self.next_observations[r(OBS_DIM)].copy_from_slice(t.next_observations);
        self.terminals[r(1)].copy_from_slice(t.terminals);
        self.truncations[r(1)].copy_from_slice(t.truncations);
    }

    /// The transitions of one step of an autoresetting [`gyro_sim::BatchEnv`]: `prev_observations`
    /// are the observations the `actions` were chosen from, `step` what the environment returned.
    /// Instances whose returned observation starts a new episode (`first = 1`) are skipped: their
    /// action was ignored and the pair would join two episodes. A truncated instance yields its
    /// final observation as s′ with `truncated = 1`.
    pub fn from_env_step(
        prev_observations: &[f32],
        actions: &[f32],
        step: &StepBuffers,
    ) -> Result<TransitionColumns> {
        let n = step.rewards.len();
        ensure!(
            prev_observations.len() == n * OBS_DIM
                && actions.len() == n * ACT_DIM
                && step.observations.len() == n * OBS_DIM
                && step.terminated.len() == n
                && step.truncated.len() == n
                && step.first.len() == n,
            "environment step of {n} instances with {} previous observations and {} actions",
            prev_observations.len(),
            actions.len()
        );
        let mut out = TransitionColumns::default();
        for i in (0..n).filter(|&i| step.first[i] == 0) {
            let o = i * OBS_DIM..(i + 1) * OBS_DIM;
            let a = i * ACT_DIM..(i + 1) * ACT_DIM;
            out.observations
                .extend_from_slice(&prev_observations[o.clone()]);
            out.actions.extend_from_slice(&actions[a]);
            out.rewards.push(step.rewards[i]);
            out.next_observations
                .extend_from_slice(&step.observations[o]);
            out.terminals.push(u8::from(step.terminated[i] != 0));
            out.truncations.push(u8::from(step.truncated[i] != 0));
        }
        out.view().validate()?;
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gyro_sim::{BatchEnv, EnvConfig};
    use rand::Rng;

    /// `n` random valid transitions.
    pub(crate) fn random_columns(n: usize, rng: &mut impl Rng) -> TransitionColumns {
        let mut c = TransitionColumns::zeros(n);
        c.observations
            .iter_mut()
            .for_each(|v| *v = rng.random_range(-3.0..3.0));
        c.actions
            .iter_mut()
            .for_each(|v| *v = rng.random_range(-1.0..1.0));
        c.rewards
            .iter_mut()
            .for_each(|v| *v = rng.random_range(-2.0..0.0));
        c.next_observations
            .iter_mut()
            .for_each(|v| *v = rng.random_range(-3.0..3.0));
        c.terminals
            .iter_mut()
            .for_each(|v| *v = u8::from(rng.random_bool(0.1)));
        c.truncations
            .iter_mut()
            .for_each(|v| *v = u8::from(rng.random_bool(0.1)));
        c
    }

    #[test]
    fn validation_names_the_bad_column() {
        let mut c = random_columns(4, &mut crate::rng::seeded(1));
        assert!(c.view().validate().is_ok());
        c.rewards[2] = f32::NAN;
        let e = c.view().validate().unwrap_err().to_string();
        assert!(e.contains("rewards") && e.contains("row 2"), "{e}");
        c.rewards[2] = 0.0;
        c.next_observations[9 + 4] = f32::INFINITY;
        let e = c.view().validate().unwrap_err().to_string();
        assert!(
            e.contains("next_observations") && e.contains("row 1, column 4"),
            "{e}"
        );
        c.next_observations[13] = 0.0;
        c.truncations[0] = 7;
        assert!(c
            .view()
            .validate()
            .unwrap_err()
            .to_string()
            .contains("truncations"));
        c.truncations[0] = 0;
        c.actions.pop();
        assert!(c
            .view()
            .validate()
            .unwrap_err()
            .to_string()
            .contains("actions"));
    }

    #[test]
    fn env_steps_skip_reset_rows_and_keep_truncation() {
        let cfg = EnvConfig {
            episode_steps: 3,
            ..EnvConfig::default()
        };
        let mut env = BatchEnv::new(cfg, 2, 9, 1).unwrap();
        let mut prev = env.reset().observations.clone();
        let actions = vec![0.1f32; 4];
        let mut total = 0;
        let mut truncated = 0;
        for k in 0..8 {
            let step = env.step(&actions).unwrap().clone();
            let t = TransitionColumns::from_env_step(&prev, &actions, &step).unwrap();
            // steps 0,1,2 are transitions (the third truncates), step 3 is the reset, …
            let expect = if k % 4 == 3 { 0 } else { 2 };
            assert_eq!(t.len(), expect, "step {k}");
            if expect > 0 {
                assert_eq!(&t.next_observations[..], &step.observations[..]);
                assert_eq!(&t.observations[..], &prev[..]);
            }
            truncated += t.truncations.iter().filter(|&&f| f == 1).count();
            total += t.len();
            prev = step.observations.clone();
        }
        assert_eq!(total, 12);
        assert_eq!(truncated, 4);
        assert!(TransitionColumns::from_env_step(&prev[..9], &actions, env.buffers()).is_err());
    }
}
