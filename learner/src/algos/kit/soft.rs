//! The soft actor-critic core: SAC's configuration (spec §5/§6 defaults), and the policy, twin
//! critics and temperature with their optimizers that SAC and ParPI share, with the update steps
//! (critic, policy, temperature, Polyak) written once.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ensure, invalid, Context, Result};
use crate::export::ExportedPolicy;
use crate::features::ERRORS_EQUILIBRIUM;
use crate::optim::{Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, RunRng};

use super::{
    act_rows, adam_step, batch_tensors, check_actor_critic, grads_step, parse_bool, parse_f64,
    parse_hidden, parse_usize, scalar, BatchTensors, PolicySample, TanhGaussian, TwinCritic,
};
use gyro_sim::{ACT_DIM, OBS_DIM};

/// SAC hyperparameters (spec §5 defaults, seed Table 6: Adam 3e-4 for all, γ 0.99, 256×2 ReLU,
/// τ 0.005; batch 256 and the 10⁶ buffer are loop settings).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SacConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    /// LayerNorm after each hidden activation of the critics (off in SAC).
    pub critic_layer_norm: bool,
    pub discount: f64,
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    /// α at the start (SAC v2: 1).
    pub init_alpha: f64,
    /// Tune α to the entropy target; otherwise α stays at `init_alpha`.
    pub auto_alpha: bool,
    /// Entropy target H̄; `None` means −dim A.
    pub target_entropy: Option<f64>,
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Global-norm gradient clipping per network (0 disables it, the SAC default).
    pub grad_clip: f64,
    /// Anchor the policy at rest on the target: μ(s) = m(s) − m(s₀) with s₀ the features of
    /// [`crate::features::ERRORS_EQUILIBRIUM`], so that the mean action there is exactly 0 (off
    /// in SAC; needs the `errors` or `fine-errors` observation).
    pub anchor: bool,
    /// CAPS's temporal smoothness weight λ_T (Mysore et al., 2021): L_π gains
    /// λ_T · mean ‖tanh μ(s) − tanh μ(s′)‖ over the batch's transitions, so that the deterministic
    /// action changes little from one control step to the next, which is what the evaluation's
    /// control variation measures (0, the default, leaves the loss as it is).
    pub smoothness: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            critic_layer_norm: false,
            discount: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            init_alpha: 1.0,
            auto_alpha: true,
            target_entropy: None,
            log_std_min: -20.0,
            log_std_max: 2.0,
            grad_clip: 0.0,
            anchor: false,
            smoothness: 0.0,
        }
    }
}

/// The keys [`SacConfig::set`] accepts.
pub const SAC_KEYS: &str = "obs_dim, act_dim, hidden (both nets), actor_hidden, critic_hidden, \
critic_layer_norm, discount (gamma), tau, lr (all three), actor_lr, critic_lr, alpha_lr, init_alpha, \
auto_alpha, target_entropy (a number or `auto`), log_std_min, log_std_max, grad_clip, anchor, smoothness";

impl SacConfig {
    /// Stores one `key=value` setting (see [`SAC_KEYS`]); validation is at build.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        if !self.set_field(key, value)? {
            return Err(invalid(format!(
                "unknown sac setting `{key}` (known: {SAC_KEYS})"
            )));
        }
        Ok(())
    }

    /// Sets `key` if it is a SAC key (`Ok(false)` if it is not); does not validate.
    pub(crate) fn set_field(&mut self, key: &str, value: &str) -> Result<bool> {
        match key {
            "obs_dim" => self.obs_dim = parse_usize(key, value)?,
            "act_dim" => self.act_dim = parse_usize(key, value)?,
            "hidden" => {
                let h = parse_hidden(value)?;
                self.actor_hidden = h.clone();
                self.critic_hidden = h;
            }
            "actor_hidden" => self.actor_hidden = parse_hidden(value)?,
            "critic_hidden" => self.critic_hidden = parse_hidden(value)?,
            "critic_layer_norm" => self.critic_layer_norm = parse_bool(key, value)?,
            "discount" | "gamma" => self.discount = parse_f64(key, value)?,
            "tau" => self.tau = parse_f64(key, value)?,
            "lr" => {
                let lr = parse_f64(key, value)?;
                self.actor_lr = lr;
                self.critic_lr = lr;
                self.alpha_lr = lr;
            }
            "actor_lr" => self.actor_lr = parse_f64(key, value)?,
            "critic_lr" => self.critic_lr = parse_f64(key, value)?,
            "alpha_lr" => self.alpha_lr = parse_f64(key, value)?,
            "init_alpha" | "alpha" => self.init_alpha = parse_f64(key, value)?,
            "auto_alpha" => self.auto_alpha = parse_bool(key, value)?,
            "target_entropy" => {
                self.target_entropy = match value.trim() {
                    "auto" => None,
                    v => Some(parse_f64(key, v)?),
                }
            }
            "log_std_min" => self.log_std_min = parse_f64(key, value)?,
            "log_std_max" => self.log_std_max = parse_f64(key, value)?,
            "grad_clip" => self.grad_clip = parse_f64(key, value)?,
            "anchor" => self.anchor = parse_bool(key, value)?,
            "smoothness" => self.smoothness = parse_f64(key, value)?,
            _ => return Ok(false),
        }
        Ok(true)
    }

    pub fn validate(&self) -> Result<()> {
        check_actor_critic(
            (self.obs_dim, self.act_dim),
            (&self.actor_hidden, &self.critic_hidden),
            (self.discount, self.tau),
            &[
                ("actor_lr", self.actor_lr),
                ("critic_lr", self.critic_lr),
                ("alpha_lr", self.alpha_lr),
            ],
        )?;
        ensure!(
            self.init_alpha.is_finite() && self.init_alpha > 0.0,
            "init_alpha must be > 0, got {}",
            self.init_alpha
        );
        if let Some(h) = self.target_entropy {
            ensure!(h.is_finite(), "target_entropy must be finite, got {h}");
        }
        ensure!(
            self.log_std_min.is_finite()
                && self.log_std_max.is_finite()
                && self.log_std_min < self.log_std_max,
            "need log_std_min < log_std_max, got {} and {}",
            self.log_std_min,
            self.log_std_max
        );
        ensure!(
            self.grad_clip.is_finite() && self.grad_clip >= 0.0,
            "grad_clip must be ≥ 0, got {}",
            self.grad_clip
        );
        ensure!(
            self.smoothness.is_finite() && self.smoothness >= 0.0,
            "smoothness must be ≥ 0, got {}",
            self.smoothness
        );
        Ok(())
    }

    /// The comparison label's suffix for the policy's options: `-anchored`, `-smooth{λ_T}`.
    pub fn policy_variant(&self) -> String {
        let mut label = String::new();
        if self.anchor {
            label.push_str("-anchored");
        }
        if self.smoothness != 0.0 {
            label.push_str(&format!("-smooth{}", self.smoothness));
        }
        label
    }

    /// H̄: the configured target or −dim A.
    pub fn entropy_target(&self) -> f64 {
        self.target_entropy.unwrap_or(-(self.act_dim as f64))
    }
}

/// log π_β(tanh u | s) from (s, u): the behaviour prior of ParPI's offline soft value.
pub type LogPrior<'a> = &'a dyn Fn(&Tensor, &Tensor) -> Result<Tensor>;

/// Policy, twin critics and temperature with their optimizers: everything SAC and ParPI share.
pub struct SoftCore {
    config: SacConfig,
    policy_store: ParamStore,
    policy: TanhGaussian,
    adam_policy: Adam,
    critic: TwinCritic,
    adam_critic: Adam,
    /// `log_alpha` `[1]`.
    alpha_store: ParamStore,
    log_alpha: candle_core::Var,
    adam_alpha: Adam,
}

impl SoftCore {
    pub fn new(config: SacConfig, prefix: &str, rng: &mut RunRng) -> Result<SoftCore> {
        config.validate()?;
        let c = &config;
        let mut policy_store = ParamStore::cpu_f32();
        let policy = TanhGaussian::new(
            &mut policy_store,
            &format!("{prefix}.policy"),
            c.obs_dim,
            &c.actor_hidden,
            c.act_dim,
            (c.log_std_min, c.log_std_max),
            rng,
        )?;
        let policy = match c.anchor {
            true => policy.with_anchor(&ERRORS_EQUILIBRIUM)?,
            false => policy,
        };
        let critic = TwinCritic::new(
            &format!("{prefix}.critic"),
            c.obs_dim,
            c.act_dim,
            &c.critic_hidden,
            c.critic_layer_norm,
            DType::F32,
            rng,
        )?;
        let mut alpha_store = ParamStore::cpu_f32();
        let log_alpha = alpha_store.insert(
            &format!("{prefix}.log_alpha"),
            &Tensor::new(&[c.init_alpha.ln() as f32], &Device::Cpu).ctx("log α")?,
        )?;
        let adam =
            |store: &ParamStore, lr: f64| Adam::new(store, AdamConfig::default().with_lr(lr));
        Ok(SoftCore {
            adam_policy: adam(&policy_store, c.actor_lr)?,
            adam_critic: adam(critic.store(), c.critic_lr)?,
            adam_alpha: adam(&alpha_store, c.alpha_lr)?,
            config,
            policy_store,
            policy,
            critic,
            alpha_store,
            log_alpha,
        })
    }

    pub fn config(&self) -> &SacConfig {
        &self.config
    }

    pub fn policy(&self) -> &TanhGaussian {
        &self.policy
    }

    /// The deterministic policy tanh μ for export.
    pub fn exported_policy(&self) -> Result<ExportedPolicy> {
        Ok(ExportedPolicy::raw(self.policy.exported_graph()?))
    }

    pub fn critic(&self) -> &TwinCritic {
        &self.critic
    }

    pub(crate) fn dtype(&self) -> DType {
        self.policy_store.dtype()
    }

    pub(crate) fn tensors(&self, batch: &Batch) -> Result<BatchTensors> {
        batch_tensors(
            batch,
            self.config.obs_dim,
            self.config.act_dim,
            self.dtype(),
            &Device::Cpu,
        )
    }

    /// The current temperature α.
    pub fn alpha(&self) -> Result<f64> {
        Ok(scalar(self.log_alpha.as_tensor())?.exp())
    }

    /// Standard normal noise `[B, d]` in the networks' dtype.
    pub(crate) fn noise(&self, rows: usize, rng: &mut RunRng) -> Result<Tensor> {
        normal(rng, (rows, self.config.act_dim), self.dtype(), &Device::Cpu)
    }

    /// A draw from π(·|s) through the tracked policy weights (gradients reach φ).
    pub fn sample_tracked(&self, s: &Tensor, rng: &mut RunRng) -> Result<PolicySample> {
        let eps = self.noise(s.dim(0).ctx("rows")?, rng)?;
        self.sample_tracked_with(s, &eps)
    }

    /// The draw tanh(μ + σ ε) of the given standard normal `eps` `[B, d]`, through the tracked
    /// policy weights.
    pub(crate) fn sample_tracked_with(&self, s: &Tensor, eps: &Tensor) -> Result<PolicySample> {
        self.policy.sample(&self.policy.mlp().weights(), s, eps)
    }

    /// CAPS's temporal term through the tracked policy weights: (λ_T · D, D) with
    /// D = mean ‖tanh μ(s) − tanh μ(s′)‖ over the rows, or `None` when λ_T = 0. The norm is
    /// √(‖·‖² + 10⁻¹²): an anchored policy rests where both actions are exactly 0, and the plain
    /// norm has no gradient there.
    pub(crate) fn temporal_smoothness(
        &self,
        s: &Tensor,
        s2: &Tensor,
    ) -> Result<Option<(Tensor, f64)>> {
        let weight = self.config.smoothness;
        if weight == 0.0 {
            return Ok(None);
        }
        let rows = s.dim(0).ctx("rows")?;
        let both = Tensor::cat(&[s, s2], 0).ctx("[s; s′]")?;
        let a = self
            .policy
            .mean_action(&self.policy.mlp().weights(), &both)?;
        let distance = a
            .narrow(0, 0, rows)
            .and_then(|a0| a0 - a.narrow(0, rows, rows)?)
            .and_then(|d| {
                d.sqr()?
                    .sum_keepdim(1)?
                    .affine(1.0, 1e-12)?
                    .sqrt()?
                    .mean_all()
            })
            .ctx("mean ‖tanh μ(s) − tanh μ(s′)‖")?;
        let value = scalar(&distance)?;
        Ok(Some(((distance * weight).ctx("λ_T · D")?, value)))
    }

    /// A draw from π(·|s) with no graph.
    pub fn sample_detached(&self, s: &Tensor, rng: &mut RunRng) -> Result<PolicySample> {
        let eps = self.noise(s.dim(0).ctx("rows")?, rng)?;
        self.policy.sample(&self.policy.mlp().detached(), s, &eps)
    }

    /// The SAC soft value of s′: min_j Q̄_j(s′, ã′) − α(log π(ã′|s′) − log π_β(ã′|s′)), ã′ ~ π;
    /// `prior` gives log π_β of the draw (its pre-tanh u′ and the states), or nothing online.
    pub(crate) fn soft_value(
        &self,
        s2: &Tensor,
        alpha: f64,
        rng: &mut RunRng,
        prior: Option<LogPrior<'_>>,
    ) -> Result<Tensor> {
        let eps = self.noise(s2.dim(0).ctx("rows")?, rng)?;
        self.soft_value_with(s2, alpha, &eps, prior)
    }

    /// [`SoftCore::soft_value`] with ã′ = tanh(μ + σ ε) of the given standard normal `eps`.
    pub(crate) fn soft_value_with(
        &self,
        s2: &Tensor,
        alpha: f64,
        eps: &Tensor,
        prior: Option<LogPrior<'_>>,
    ) -> Result<Tensor> {
        let next = self.policy.sample(&self.policy.mlp().detached(), s2, eps)?;
        let q2 = self.critic.target_q(s2, &next.a)?.min(0).ctx("min_j Q̄_j")?;
        let mut penalty = next.log_prob.clone();
        if let Some(log_prior) = prior {
            penalty = (penalty - log_prior(s2, &next.u)?).ctx("log π − log π_β")?;
        }
        (q2 - (penalty * alpha)?).ctx("soft value")
    }

    /// One critic step on the target `y`; returns (L_Q, mean Q, skipped).
    pub(crate) fn critic_step(
        &mut self,
        bt: &BatchTensors,
        y: &Tensor,
    ) -> Result<(f64, f64, bool)> {
        let (grads, value, q_mean) = self.critic_grads(bt, y)?;
        Ok((value, q_mean, self.critic_grads_step(grads)?))
    }

    /// The gradients of L_Q on the target `y` (rows of a lane or the whole batch), with L_Q and
    /// mean Q.
    pub(crate) fn critic_grads(
        &self,
        bt: &BatchTensors,
        y: &Tensor,
    ) -> Result<(GradStore, f64, f64)> {
        let (loss, q_mean) = self.critic.td_loss(&bt.s, &bt.a, &y.detach())?;
        let grads = loss.backward().ctx("backward of L_Q")?;
        Ok((grads, scalar(&loss)?, q_mean))
    }

    /// One critic Adam step on (merged) gradients of L_Q; returns skipped.
    pub(crate) fn critic_grads_step(&mut self, grads: GradStore) -> Result<bool> {
        grads_step(
            grads,
            self.critic.store(),
            &mut self.adam_critic,
            self.config.grad_clip,
        )
    }

    /// One policy step on `loss` (built from [`SoftCore::sample_tracked`]); returns skipped.
    pub(crate) fn policy_step(&mut self, loss: &Tensor) -> Result<bool> {
        adam_step(
            loss,
            &self.policy_store,
            &mut self.adam_policy,
            self.config.grad_clip,
            "L_π",
        )
    }

    /// One policy Adam step on (merged) gradients of L_π; returns skipped.
    pub(crate) fn policy_grads_step(&mut self, grads: GradStore) -> Result<bool> {
        grads_step(
            grads,
            &self.policy_store,
            &mut self.adam_policy,
            self.config.grad_clip,
        )
    }

    /// The policy's parameters (what its gradients are merged over).
    pub(crate) fn policy_store(&self) -> &ParamStore {
        &self.policy_store
    }

    /// L_α = −log α · (mean log π + H̄) with log π's mean `mean_log_prob` (no gradient).
    pub(crate) fn temperature_step(&mut self, mean_log_prob: f64) -> Result<()> {
        if !self.config.auto_alpha {
            return Ok(());
        }
        let coef = -(mean_log_prob + self.config.entropy_target());
        let loss = (self.log_alpha.as_tensor() * coef)
            .and_then(|l| l.sum_all())
            .ctx("L_α")?;
        adam_step(&loss, &self.alpha_store, &mut self.adam_alpha, 0.0, "L_α")?;
        Ok(())
    }

    pub(crate) fn polyak(&self) -> Result<()> {
        self.critic.polyak(self.config.tau)
    }

    pub(crate) fn act(
        &self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let c = &self.config;
        act_rows(
            observations,
            actions,
            (c.obs_dim, c.act_dim),
            self.dtype(),
            |s| {
                if explore {
                    Ok(self.sample_detached(s, rng)?.a)
                } else {
                    self.policy.mean_action(&self.policy.mlp().detached(), s)
                }
            },
        )
    }

    fn files(&self, prefix: &str) -> [(String, &ParamStore, Option<&Adam>); 4] {
        [
            (
                format!("{prefix}.policy"),
                &self.policy_store,
                Some(&self.adam_policy),
            ),
            (
                format!("{prefix}.critic"),
                self.critic.store(),
                Some(&self.adam_critic),
            ),
            (
                format!("{prefix}.critic_target"),
                self.critic.target_store(),
                None,
            ),
            (
                format!("{prefix}.log_alpha"),
                &self.alpha_store,
                Some(&self.adam_alpha),
            ),
        ]
    }

    /// Writes every store (targets and log α included) and optimizer state into `dir`.
    pub(crate) fn save(&self, dir: &Path, prefix: &str) -> Result<()> {
        for (name, store, adam) in self.files(prefix) {
            store.save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
            if let Some(adam) = adam {
                adam.save(&dir.join(format!("{name}.adam.safetensors")))?;
            }
        }
        Ok(())
    }

    pub(crate) fn load(&mut self, dir: &Path, prefix: &str) -> Result<()> {
        for (name, store, _) in self.files(prefix) {
            store.load(&dir.join(format!("{name}.safetensors")))?;
        }
        for (name, adam) in [
            ("policy", &mut self.adam_policy),
            ("critic", &mut self.adam_critic),
            ("log_alpha", &mut self.adam_alpha),
        ] {
            adam.load(&dir.join(format!("{prefix}.{name}.adam.safetensors")))?;
        }
        Ok(())
    }
}
