//! What every off-policy algorithm exposes to the shared training loop ([`crate::train`]).
//!
//! An algorithm owns its networks, targets, optimizers and scalar state (λ, KL EMA, step counts).
//! The loop owns the environments, the replay buffer, the run's RNG, evaluation and telemetry, so
//! none of that is written twice.

use std::path::Path;

use gyro_sim::{Policy, PolicyInput, SimError, ACT_DIM};

use candle_core::{DType, Device, Tensor};

use crate::error::{ensure, invalid, Context, Result};
use crate::export::ExportedPolicy;
use crate::replay::Batch;
use crate::rng::normal;
use crate::rng::RunRng;

/// One telemetry value: a `group/name` key (`train/critic_loss`, `trqam/lambda`, …) and its value.
pub type Metric = (String, f64);

/// An off-policy algorithm as the training loop drives it.
pub trait Algorithm: Send {
    /// Short name: `bc`, `qam`, `trqam`, `fql`, …
    fn name(&self) -> &'static str;
    /// One update on a minibatch; returns this update's telemetry.
    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>>;
    /// Actions for N observations (N × 9, row-major) written to N × 2. `explore` adds the
    /// algorithm's exploration noise; without it actions are deterministic given `rng`'s state.
    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()>;
    /// One behaviour-cloning pretraining update (spec §4 step 2), for algorithms that have one;
    /// `None` means the algorithm has no pretraining phase and the loop skips it.
    fn pretrain_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Option<Vec<Metric>>> {
        let _ = (batch, rng);
        Ok(None)
    }
    /// Called once when pretraining ends (e.g. to start v_θ and v₀ from the pretrained v_ψ).
    fn finish_pretraining(&mut self) -> Result<()> {
        Ok(())
    }
    /// Writes everything needed to continue exactly (weights, targets, optimizer moments, scalar
    /// state) into the directory `dir`, which exists and is empty.
    fn save(&self, dir: &Path) -> Result<()>;
    /// Restores what [`Algorithm::save`] wrote.
    fn load(&mut self, dir: &Path) -> Result<()>;
    /// The deterministic policy (what `act` computes without `explore`) as a plain description
    /// of its computation and weights, for export ([`crate::export`]).
    fn exported_policy(&self) -> Result<ExportedPolicy> {
        Err(invalid(format!(
            "{} cannot be exported: it describes no deterministic policy",
            self.name()
        )))
    }
    /// Actions for N observations from the given latent noise (N × 2, row-major): x₀ of a flow
    /// policy, z of FQL's one-step policy. `act` is this with N(0, I) noise when exploring and
    /// with 0 otherwise; what an exported graph's `noise` input is checked against. Policies
    /// without a noise input refuse.
    fn act_from_noise(
        &mut self,
        observations: &[f32],
        noise: &[f32],
        actions: &mut [f32],
    ) -> Result<()> {
        let _ = (observations, noise, actions);
        Err(invalid(format!("{} has no noise input", self.name())))
    }
}

/// Where the latent noise of a policy with a noise input comes from.
pub enum Noise<'a> {
    /// N(0, I) from the run's RNG: exploration.
    Draw(&'a mut RunRng),
    /// 0, so the action is a deterministic function of s: evaluation.
    Zero,
    /// Given values, N × d row-major ([`Algorithm::act_from_noise`]).
    Given(&'a [f32]),
}

impl<'a> Noise<'a> {
    /// What `act(…, rng, explore)` uses.
    pub fn for_acting(rng: &'a mut RunRng, explore: bool) -> Noise<'a> {
        if explore {
            Noise::Draw(rng)
        } else {
            Noise::Zero
        }
    }

    /// The `[n, d]` noise tensor.
    pub fn tensor(self, (n, d): (usize, usize), dtype: DType, device: &Device) -> Result<Tensor> {
        match self {
            Noise::Draw(rng) => normal(rng, (n, d), dtype, device),
            Noise::Zero => Tensor::zeros((n, d), dtype, device).ctx("zero noise"),
            Noise::Given(values) => {
                ensure!(
                    values.len() == n * d,
                    "{} noise values for {n} rows of {d}",
                    values.len()
                );
                ensure!(
                    values.iter().all(|v| v.is_finite()),
                    "the noise has a value that is not finite"
                );
                Tensor::from_slice(values, (n, d), device)
                    .and_then(|t| t.to_dtype(dtype))
                    .ctx("given noise")
            }
        }
    }
}

/// The acting step every policy with a latent noise input shares: checks the shapes, builds the
/// observation tensor and the noise ([`Noise`]), runs `policy(s, noise)` and copies the actions
/// out.
pub fn act_with_noise(
    observations: &[f32],
    actions: &mut [f32],
    (obs_dim, act_dim): (usize, usize),
    noise: Noise<'_>,
    policy: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<()> {
    let n = observations.len() / obs_dim;
    ensure!(
        observations.len() == n * obs_dim && actions.len() == n * act_dim,
        "{} observation values and {} action slots",
        observations.len(),
        actions.len()
    );
    let s = Tensor::from_slice(observations, (n, obs_dim), &Device::Cpu).ctx("observations")?;
    let noise = noise.tensor((n, act_dim), DType::F32, &Device::Cpu)?;
    let a: Vec<f32> = policy(&s, &noise)?
        .flatten_all()
        .and_then(|a| a.to_vec1())
        .ctx("actions")?;
    actions.copy_from_slice(&a);
    Ok(())
}

/// An algorithm acting deterministically in the simulator (evaluation), with its own seeded RNG
/// for the flow policies' x₀.
pub struct AlgoPolicy<'a> {
    pub algo: &'a mut dyn Algorithm,
    pub rng: RunRng,
    pub label: String,
}

impl Policy for AlgoPolicy<'_> {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn act(
        &mut self,
        input: &PolicyInput<'_>,
        actions: &mut [f32],
    ) -> std::result::Result<(), SimError> {
        if actions.len() != input.len() * ACT_DIM {
            return Err(SimError::ActionShape {
                expected: input.len() * ACT_DIM,
                got: actions.len(),
            });
        }
        self.algo
            .act(input.observations, actions, &mut self.rng, false)
            .map_err(|e| SimError::Policy {
                policy: self.label.clone(),
                message: e.to_string(),
            })
    }
}
