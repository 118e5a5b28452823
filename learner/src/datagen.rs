//! Offline datasets from the simulator: the named presets and the generator behind
//! `gyro-server dataset`.
//!
//! | preset | behaviour policy | default episodes |
//! |---|---|---|
//! | `fl-expert` | the FL controller, no noise (near-optimal, narrow action coverage) | 1000 |
//! | `fl-noisy` | FL plus Gaussian action noise σ = 0.3 before saturation | 1000 |
//! | `random` | uniform actions in [−1, 1]² (broad coverage, no competence) | 1000 |
//! | `mixed` | half the instances `fl-noisy`, half `random` | 1000 |
//!
//! Episodes start from the default reset distribution (spec §4) of the chosen environment
//! configuration, 110 steps each, so a 1000-episode dataset holds 110 000 transitions.

use gyro_sim::policy::{FlController, Policy, PolicyInput};
use gyro_sim::{EnvConfig, ACT_DIM, OBS_DIM};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, DatasetMeta};
use crate::env::{sim_error, EnvSource, LocalEnv};
use crate::error::{ensure, invalid, Result};
use crate::rng::seeded;
use crate::transitions::TransitionColumns;

/// Which behaviour policy generates the data.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "kebab-case")]
pub enum DataSource {
    /// FL with Gaussian action noise of standard deviation `noise` (normalized units).
    Fl { noise: f64 },
    /// Uniform actions in [−1, 1]².
    Random,
    /// The first `fl_fraction` of the instances run FL with `noise`, the rest random actions.
    Mixed { noise: f64, fl_fraction: f64 },
}

impl DataSource {
    /// The name recorded as the dataset's generating policy.
    pub fn describe(&self) -> String {
        match self {
            DataSource::Fl { noise } if *noise == 0.0 => "fl".to_string(),
            DataSource::Fl { noise } => format!("fl+noise(σ={noise})"),
            DataSource::Random => "random".to_string(),
            DataSource::Mixed { noise, fl_fraction } => {
                format!(
                    "mixed({:.0} % fl+noise(σ={noise}), rest random)",
                    100.0 * fl_fraction
                )
            }
        }
    }
}

/// Everything that determines a generated dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    pub name: String,
    pub source: DataSource,
    pub episodes: usize,
    pub env: EnvConfig,
    pub seed: u64,
    /// Instances stepped together while generating.
    pub parallel: usize,
}

/// Names of the presets.
pub const PRESETS: [&str; 4] = ["fl-expert", "fl-noisy", "random", "mixed"];

/// The preset `name` with its defaults.
pub fn preset(name: &str) -> Result<DatasetSpec> {
    let source = match name {
        "fl-expert" => DataSource::Fl { noise: 0.0 },
        "fl-noisy" => DataSource::Fl { noise: 0.3 },
        "random" => DataSource::Random,
        "mixed" => DataSource::Mixed {
            noise: 0.3,
            fl_fraction: 0.5,
        },
        other => {
            return Err(invalid(format!(
                "unknown dataset preset `{other}` (known: {})",
                PRESETS.join(", ")
            )))
        }
    };
    Ok(DatasetSpec {
        name: name.to_string(),
        source,
        episodes: 1000,
        env: EnvConfig::default(),
        seed: 0,
        parallel: 100,
    })
}

impl DatasetSpec {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            (1..=1_000_000).contains(&self.episodes),
            "episodes must be in 1..=1000000, got {}",
            self.episodes
        );
        ensure!(
            (1..=65_536).contains(&self.parallel),
            "parallel must be in 1..=65536, got {}",
            self.parallel
        );
        match self.source {
            DataSource::Fl { noise } | DataSource::Mixed { noise, .. } => {
                ensure!(
                    noise.is_finite() && noise >= 0.0,
                    "noise must be ≥ 0, got {noise}"
                );
            }
            DataSource::Random => {}
        }
        if let DataSource::Mixed { fl_fraction, .. } = self.source {
            ensure!(
                (0.0..=1.0).contains(&fl_fraction),
                "fl_fraction must be in [0, 1]"
            );
        }
        self.env.validate().map_err(sim_error)
    }
}

/// Generates the dataset; `progress(episodes_done)` is called after every round of episodes, and
/// returning `false` from it stops with [`crate::LearnerError::Cancelled`].
pub fn generate(spec: &DatasetSpec, mut progress: impl FnMut(usize) -> bool) -> Result<Dataset> {
    spec.validate()?;
    let n = spec.parallel.min(spec.episodes);
    let mut env = LocalEnv::new(spec.env.clone(), n, spec.seed, 1)?;
    // Noise and random actions come from their own stream, distinct from the instances' resets.
    let mut rng = seeded(spec.seed ^ 0x0DA7_A5E7_u64.rotate_left(17));
    let mut fl = FlController::default();
    let fl_instances = match spec.source {
        DataSource::Fl { .. } => n,
        DataSource::Random => 0,
        DataSource::Mixed { fl_fraction, .. } => (fl_fraction * n as f64).round() as usize,
    };
    let noise = match spec.source {
        DataSource::Fl { noise } | DataSource::Mixed { noise, .. } => noise,
        DataSource::Random => 0.0,
    };
    let steps = spec.env.episode_steps as usize;
    let mut columns = TransitionColumns::default();
    let mut states = Vec::with_capacity(n);
    let mut actions = vec![0.0f32; n * ACT_DIM];
    let mut done = 0;
    let mut obs = env.reset()?.observations.clone();
    while done < spec.episodes {
        let active = n.min(spec.episodes - done);
        for _ in 0..steps {
            env.true_states(&mut states)?;
            if fl_instances > 0 {
                fl.act(
                    &PolicyInput {
                        observations: &obs,
                        states: &states,
                    },
                    &mut actions,
                )
                .map_err(sim_error)?;
            }
            for (i, a) in actions.chunks_mut(ACT_DIM).enumerate() {
                for v in a.iter_mut() {
                    *v = if i < fl_instances {
                        let z: f64 = rng.sample(StandardNormal);
                        (*v as f64 + noise * z).clamp(-1.0, 1.0) as f32
                    } else {
                        rng.random_range(-1.0f32..=1.0)
                    };
                }
            }
            let out = env.step(&actions)?;
            for i in 0..active {
                columns
                    .observations
                    .extend_from_slice(&obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
                columns
                    .actions
                    .extend_from_slice(&actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
                columns.rewards.push(out.rewards[i]);
                columns
                    .next_observations
                    .extend_from_slice(&out.observations[i * OBS_DIM..(i + 1) * OBS_DIM]);
                columns.terminals.push(out.terminated[i]);
                columns.truncations.push(out.truncated[i]);
            }
            obs.copy_from_slice(&out.observations);
        }
        // Every instance was truncated at the same step: this step resets them all (its actions
        // are ignored by the autoreset contract).
        obs = env.step(&vec![0.0; n * ACT_DIM])?.observations.clone();
        done += active;
        if !progress(done) {
            return Err(crate::LearnerError::Cancelled);
        }
    }
    let mut meta = DatasetMeta::new(
        spec.env.clone(),
        &spec.source.describe(),
        spec.seed,
        done as u64,
    );
    meta.extra.insert("preset".to_string(), spec.name.clone());
    Dataset::new(meta, columns)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(name: &str) -> DatasetSpec {
        DatasetSpec {
            episodes: 7,
            parallel: 4,
            ..preset(name).unwrap()
        }
    }

    #[test]
    fn presets_generate_whole_episodes_with_truncation_flags() {
        for name in PRESETS {
            let mut calls = vec![];
            let d = generate(&small(name), |n| {
                calls.push(n);
                true
            })
            .unwrap();
            assert_eq!(d.len(), 7 * 110, "{name}");
            assert_eq!(calls, vec![4, 7]);
            let c = d.columns();
            assert_eq!(c.truncations.iter().filter(|&&t| t == 1).count(), 7);
            assert!(c.terminals.iter().all(|&t| t == 0));
            // rows are step-major within a round of 4 instances: s′ of (step 0, instance 0) is s
            // of (step 1, instance 0), four rows later
            assert_eq!(
                &c.next_observations[..OBS_DIM],
                &c.observations[4 * OBS_DIM..5 * OBS_DIM]
            );
            assert_eq!(d.meta.episodes, 7);
        }
    }

    #[test]
    fn fl_expert_data_is_competent_and_random_data_is_not() {
        let mean_reward = |name: &str| {
            let d = generate(&small(name), |_| true).unwrap();
            d.columns().rewards.iter().map(|&r| r as f64).sum::<f64>() / d.len() as f64
        };
        let (expert, noisy, random) = (
            mean_reward("fl-expert"),
            mean_reward("fl-noisy"),
            mean_reward("random"),
        );
        assert!(
            expert > noisy && noisy > random,
            "{expert} {noisy} {random}"
        );
        // FL actions are deterministic: regenerating gives the same data.
        assert_eq!(
            generate(&small("fl-noisy"), |_| true).unwrap(),
            generate(&small("fl-noisy"), |_| true).unwrap()
        );
    }

    #[test]
    fn bad_specs_are_errors() {
        assert!(preset("expert").is_err());
        let mut s = small("fl-noisy");
        s.source = DataSource::Fl { noise: f64::NAN };
        assert!(generate(&s, |_| true).is_err());
        let mut s = small("random");
        s.episodes = 0;
        assert!(generate(&s, |_| true).is_err());
    }
}
