//! SAC v2 with automatic temperature (spec §6, i.e. the ParPI critic of spec §5 without the
//! discriminator), and the pieces ParPI builds on.
//!
//! Networks: a tanh-Gaussian policy π_φ (ReLU MLP trunk s → [μ; log σ], log σ clamped to
//! [`SacConfig::log_std_min`, `SacConfig::log_std_max`]), twin critics Q_1, Q_2 (an ensemble of
//! two ReLU MLPs on [s; a]) with Polyak targets Q̄_j, and the temperature α = exp(log α).
//!
//! One update:
//! 1. critic: y = r + γ(1 − terminal)(min_j Q̄_j(s′, ã′) − α log π(ã′|s′)), ã′ ~ π(·|s′);
//!    L_Q = Σ_j mean (Q_j(s, a) − y)² (spec §0: every member regressed to the same y);
//! 2. policy: L_π = mean (α log π(a_π|s) − min_j Q_j(s, a_π)), a_π = tanh(μ + σ ε) with its graph
//!    (the critic's weights detached: only φ is stepped);
//! 3. temperature: L_α = −log α · (mean sg(log π(a_π|s)) + H̄), H̄ = −dim A by default;
//! 4. Polyak: Q̄ ← τ Q + (1 − τ) Q̄.
//!
//! The log-density of a = tanh u, u ~ N(μ, σ²), is the numerically stable form of spec §5:
//! log π(a|s) = Σ_i [log N(u_i; μ_i, σ_i) − 2(log 2 − u_i − softplus(−2u_i))], the last term being
//! log(1 − tanh² u_i) without cancellation at large |u|.
//!
//! Acting: `explore` samples a = tanh(μ + σ ε); otherwise a = tanh μ.

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use candle_core::{DType, Device, Tensor, D};
use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::algo::{Algorithm, Metric};
use crate::error::{ensure, invalid, Context, LearnerError, Result};
use crate::nn::{Activation, Mlp, MlpConfig, MlpWeights};
use crate::ops::softplus;
use crate::optim::{clip_grad_norm, grad_norm, polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, RunRng};

use super::bc::parse_hidden;

const LN_2: f64 = std::f64::consts::LN_2;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

// ---------------------------------------------------------------------------------------------
// Configuration
// ---------------------------------------------------------------------------------------------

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
        }
    }
}

/// The keys [`SacConfig::set`] accepts.
pub const SAC_KEYS: &str = "obs_dim, act_dim, hidden (both nets), actor_hidden, critic_hidden, \
critic_layer_norm, discount (gamma), tau, lr (all three), actor_lr, critic_lr, alpha_lr, init_alpha, \
auto_alpha, target_entropy (a number or `auto`), log_std_min, log_std_max, grad_clip";

pub(crate) fn parse_f64(key: &str, v: &str) -> Result<f64> {
    v.trim()
        .parse::<f64>()
        .map_err(|_| invalid(format!("{key}: `{v}` is not a number")))
}

pub(crate) fn parse_usize(key: &str, v: &str) -> Result<usize> {
    v.trim()
        .parse::<usize>()
        .map_err(|_| invalid(format!("{key}: `{v}` is not a count")))
}

pub(crate) fn parse_bool(key: &str, v: &str) -> Result<bool> {
    match v.trim() {
        "true" | "1" | "yes" | "on" => Ok(true),
        "false" | "0" | "no" | "off" => Ok(false),
        _ => Err(invalid(format!("{key}: `{v}` is not true/false"))),
    }
}

impl SacConfig {
    /// Applies one `key=value` setting (see [`SAC_KEYS`]) and validates the result.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        if !self.set_field(key, value)? {
            return Err(invalid(format!(
                "unknown sac setting `{key}` (known: {SAC_KEYS})"
            )));
        }
        self.validate()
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
            _ => return Ok(false),
        }
        Ok(true)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.obs_dim >= 1 && self.act_dim >= 1,
            "obs_dim and act_dim must be ≥ 1, got {} and {}",
            self.obs_dim,
            self.act_dim
        );
        ensure!(
            !self.actor_hidden.is_empty() && !self.critic_hidden.is_empty(),
            "the actor and the critics need at least one hidden layer"
        );
        ensure!(
            (0.0..=1.0).contains(&self.discount),
            "discount must lie in [0, 1], got {}",
            self.discount
        );
        ensure!(
            (0.0..=1.0).contains(&self.tau),
            "tau must lie in [0, 1], got {}",
            self.tau
        );
        for (name, lr) in [
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("alpha_lr", self.alpha_lr),
        ] {
            ensure!(lr.is_finite() && lr > 0.0, "{name} must be > 0, got {lr}");
        }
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
        Ok(())
    }

    /// H̄: the configured target or −dim A.
    pub fn entropy_target(&self) -> f64 {
        self.target_entropy.unwrap_or(-(self.act_dim as f64))
    }
}

// ---------------------------------------------------------------------------------------------
// Small tensor helpers shared with ParPI and TD3
// ---------------------------------------------------------------------------------------------

/// A scalar tensor's value as f64.
pub(crate) fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f64>())
        .ctx("reading a scalar")?
        .first()
        .copied()
        .ok_or_else(|| invalid("empty scalar tensor"))
}

/// A batch converted to the networks' dtype and device.
pub(crate) struct BatchTensors {
    pub s: Tensor,
    pub a: Tensor,
    pub r: Tensor,
    pub done: Tensor,
    pub s2: Tensor,
}

pub(crate) fn batch_tensors(
    batch: &Batch,
    obs_dim: usize,
    act_dim: usize,
    dtype: DType,
    device: &Device,
) -> Result<BatchTensors> {
    let b = batch.len();
    ensure!(b >= 1, "an update needs a non-empty batch");
    ensure!(
        batch.observations.dims() == [b, obs_dim]
            && batch.next_observations.dims() == [b, obs_dim]
            && batch.actions.dims() == [b, act_dim]
            && batch.terminals.dims() == [b],
        "batch shapes: observations {:?}, next {:?}, actions {:?}, terminals {:?}, expected [{b}, {obs_dim}], [{b}, {act_dim}], [{b}]",
        batch.observations.dims(),
        batch.next_observations.dims(),
        batch.actions.dims(),
        batch.terminals.dims()
    );
    let t = |x: &Tensor, what: &str| {
        x.to_dtype(dtype)
            .and_then(|x| x.to_device(device))
            .with_ctx(|| format!("batch {what}"))
    };
    Ok(BatchTensors {
        s: t(&batch.observations, "observations")?,
        a: t(&batch.actions, "actions")?,
        r: t(&batch.rewards, "rewards")?,
        done: t(&batch.terminals, "terminals")?,
        s2: t(&batch.next_observations, "next observations")?,
    })
}

/// y = r + γ(1 − terminal)·next (truncation is not terminal: the loop bootstraps through it).
pub(crate) fn td_target(bt: &BatchTensors, discount: f64, next: &Tensor) -> Result<Tensor> {
    bt.done
        .affine(-discount, discount)
        .and_then(|m| m.mul(next))
        .and_then(|v| v + &bt.r)
        .ctx("TD target")
}

/// Observations (N × obs_dim, row-major) as an `[N, obs_dim]` tensor, checked against the
/// N × act_dim action slots.
pub(crate) fn observation_tensor(
    observations: &[f32],
    actions: &[f32],
    obs_dim: usize,
    act_dim: usize,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    let n = observations.len() / obs_dim;
    ensure!(
        observations.len() == n * obs_dim && actions.len() == n * act_dim,
        "{} observation values and {} action slots do not describe N × {obs_dim} → N × {act_dim}",
        observations.len(),
        actions.len()
    );
    Tensor::from_slice(observations, (n, obs_dim), device)
        .and_then(|s| s.to_dtype(dtype))
        .ctx("observations")
}

/// Writes `a` ([N, d]) into the action slots as f32.
pub(crate) fn write_actions(a: &Tensor, actions: &mut [f32]) -> Result<()> {
    let v: Vec<f32> = a
        .to_dtype(DType::F32)
        .and_then(|a| a.flatten_all())
        .and_then(|a| a.to_vec1())
        .ctx("reading actions")?;
    ensure!(
        v.len() == actions.len(),
        "{} actions for {} slots",
        v.len(),
        actions.len()
    );
    actions.copy_from_slice(&v);
    Ok(())
}

/// Backward of `loss`, optional global-norm clipping on `store`, one Adam step unless the
/// gradient is non-finite. Returns whether the step was skipped.
pub(crate) fn adam_step(
    loss: &Tensor,
    store: &ParamStore,
    adam: &mut Adam,
    clip: f64,
    what: &str,
) -> Result<bool> {
    let mut grads = loss.backward().with_ctx(|| format!("backward of {what}"))?;
    let norm = if clip > 0.0 {
        clip_grad_norm(&mut grads, store, clip)?
    } else {
        grad_norm(&grads, store)?
    };
    if norm.is_finite() {
        adam.step(&grads)?;
        Ok(false)
    } else {
        Ok(true)
    }
}

// ---------------------------------------------------------------------------------------------
// The tanh-Gaussian policy
// ---------------------------------------------------------------------------------------------

/// log(1 − tanh² u) = 2(log 2 − u − softplus(−2u)), elementwise (stable at any |u|).
pub fn log_one_minus_tanh_sq(u: &Tensor) -> Result<Tensor> {
    let sp = softplus(&u.affine(-2.0, 0.0).ctx("−2u")?)?;
    (u + sp)
        .and_then(|t| t.affine(-2.0, 2.0 * LN_2))
        .ctx("log(1 − tanh² u)")
}

/// Σ_i log N(u_i; μ_i, σ_i), σ = exp(log σ), over the last axis: `[B, d]` → `[B]`.
pub fn gaussian_log_prob(u: &Tensor, mu: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let z = (u - mu)
        .and_then(|d| d.mul(&log_std.neg()?.exp()?))
        .ctx("(u − μ)/σ")?;
    z.sqr()
        .and_then(|z2| z2.affine(-0.5, -HALF_LN_2PI))
        .and_then(|t| t - log_std)
        .and_then(|t| t.sum(D::Minus1))
        .ctx("log N(u; μ, σ)")
}

/// log π(tanh u) of the tanh-Gaussian (spec §5): Σ_i [log N(u_i; μ_i, σ_i) − log(1 − tanh² u_i)].
pub fn tanh_gaussian_log_prob(u: &Tensor, mu: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let jac = log_one_minus_tanh_sq(u)?
        .sum(D::Minus1)
        .ctx("Σ log(1 − tanh² u)")?;
    (gaussian_log_prob(u, mu, log_std)? - jac).ctx("tanh-Gaussian log-density")
}

/// A reparameterized draw: pre-tanh u, action a = tanh u and log π(a|s) (`[B]`).
pub struct PolicySample {
    pub u: Tensor,
    pub a: Tensor,
    pub log_prob: Tensor,
}

/// A tanh-Gaussian policy: ReLU MLP s → [μ; log σ], log σ clamped.
pub struct TanhGaussian {
    mlp: Mlp,
    act_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
}

impl TanhGaussian {
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        log_std_bounds: (f64, f64),
        rng: &mut RunRng,
    ) -> Result<TanhGaussian> {
        let cfg = MlpConfig::new(obs_dim, hidden, 2 * act_dim).with_activation(Activation::Relu);
        Ok(TanhGaussian {
            mlp: Mlp::new(store, prefix, &cfg, rng)?,
            act_dim,
            log_std_min: log_std_bounds.0,
            log_std_max: log_std_bounds.1,
        })
    }

    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// (μ, log σ), each `[B, d]`, from weights `w` (tracked or detached).
    pub fn dist(&self, w: &MlpWeights, s: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = w.forward(s)?;
        let d = self.act_dim;
        let mu = out.narrow(1, 0, d).ctx("μ")?;
        let log_std = out
            .narrow(1, d, d)
            .and_then(|l| l.clamp(self.log_std_min, self.log_std_max))
            .ctx("log σ")?;
        Ok((mu, log_std))
    }

    /// u = μ + σ ε, a = tanh u, log π(a|s); ε is `[B, d]` standard normal noise.
    pub fn sample(&self, w: &MlpWeights, s: &Tensor, eps: &Tensor) -> Result<PolicySample> {
        let (mu, log_std) = self.dist(w, s)?;
        let u = log_std
            .exp()
            .and_then(|sd| sd.mul(eps))
            .and_then(|n| n + &mu)
            .ctx("u = μ + σ ε")?;
        let a = u.tanh().ctx("tanh u")?;
        let log_prob = tanh_gaussian_log_prob(&u, &mu, &log_std)?;
        Ok(PolicySample { u, a, log_prob })
    }

    /// The deterministic action tanh μ.
    pub fn mean_action(&self, w: &MlpWeights, s: &Tensor) -> Result<Tensor> {
        self.dist(w, s)?.0.tanh().ctx("tanh μ")
    }
}

// ---------------------------------------------------------------------------------------------
// Twin critics
// ---------------------------------------------------------------------------------------------

/// Twin critics Q_1, Q_2 on [s; a] (an ensemble of two ReLU MLPs) and their Polyak targets.
pub struct TwinCritic {
    store: ParamStore,
    target_store: ParamStore,
    net: Mlp,
    target: Mlp,
    obs_dim: usize,
    act_dim: usize,
}

impl TwinCritic {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        prefix: &str,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        layer_norm: bool,
        dtype: DType,
        rng: &mut RunRng,
    ) -> Result<TwinCritic> {
        let mut store = ParamStore::new(dtype, &Device::Cpu)?;
        let cfg = MlpConfig::new(obs_dim + act_dim, hidden, 1)
            .with_activation(Activation::Relu)
            .with_layer_norm(layer_norm);
        let net = Mlp::new_ensemble(&mut store, prefix, &cfg, 2, rng)?;
        let target_store = store.deep_copy()?;
        let target = net.bind(&target_store)?;
        Ok(TwinCritic {
            store,
            target_store,
            net,
            target,
            obs_dim,
            act_dim,
        })
    }

    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    pub fn target_store(&self) -> &ParamStore {
        &self.target_store
    }

    pub fn net(&self) -> &Mlp {
        &self.net
    }

    /// Q_j(s, a) with parameter gradients: `[2, B]`.
    pub fn q(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.net.forward_cat(&[s, a])?.squeeze(2).ctx("Q(s, a)")
    }

    /// min_j Q_j(s, a) on detached weights (a gradient still reaches `a`): `[B]`.
    pub fn min_q(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.net
            .detached()
            .forward_cat(&[s, a])?
            .squeeze(2)
            .and_then(|q| q.min(0))
            .ctx("min_j Q_j(s, a)")
    }

    /// The target values Q̄_j(s, a): `[2, B]`.
    pub fn target_q(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.target
            .detached()
            .forward_cat(&[s, a])?
            .squeeze(2)
            .ctx("Q̄(s, a)")
    }

    /// min_j Q_j(s, a) (`[B]`) and its action gradient ∇_a min_j Q_j (`[B, d]`: the gradient of
    /// the smaller member, row by row) by the hand-written VJP on detached weights (spec §8).
    pub fn min_q_and_grad(&self, s: &Tensor, a: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[s, a], 1).ctx("[s; a]")?;
        let (b, w) = x.dims2().ctx("[s; a]")?;
        // A per-member input keeps the members' gradients apart ([E, B, in]).
        let xe = x
            .unsqueeze(0)
            .and_then(|x| x.broadcast_as((2, b, w)))
            .and_then(|x| x.contiguous())
            .ctx("per-member input")?;
        let ones = Tensor::ones((2, b, 1), x.dtype(), x.device()).ctx("cotangent")?;
        let (y, g) = self.net.detached().vjp(&xe, &ones)?;
        let y = y.squeeze(2).ctx("Q values")?;
        let m = y.min_keepdim(0).ctx("min_j Q_j")?;
        let mask = y
            .broadcast_le(&m)
            .and_then(|k| k.to_dtype(x.dtype()))
            .ctx("argmin mask")?;
        let weights = mask
            .broadcast_div(&mask.sum_keepdim(0).ctx("ties")?)
            .and_then(|w| w.unsqueeze(2))
            .ctx("member weights")?;
        let grad = g
            .narrow(2, self.obs_dim, self.act_dim)
            .and_then(|g| g.broadcast_mul(&weights))
            .and_then(|g| g.sum(0))
            .ctx("∇_a min_j Q_j")?;
        Ok((m.squeeze(0).ctx("min_j Q_j")?, grad))
    }

    /// L_Q = Σ_j mean_b (Q_j(s, a) − y)² and mean Q(s, a).
    pub fn td_loss(&self, s: &Tensor, a: &Tensor, y: &Tensor) -> Result<(Tensor, f64)> {
        let q = self.q(s, a)?;
        let loss = q
            .broadcast_sub(&y.unsqueeze(0).ctx("y")?)
            .and_then(|e| e.sqr())
            .and_then(|e| e.mean(1))
            .and_then(|e| e.sum_all())
            .ctx("L_Q")?;
        let q_mean = scalar(&q.mean_all().ctx("mean Q")?)?;
        Ok((loss, q_mean))
    }

    pub fn polyak(&self, tau: f64) -> Result<()> {
        polyak_update(&self.target_store, &self.store, tau)
    }
}

// ---------------------------------------------------------------------------------------------
// Checkpoint state file shared by SAC, TD3 and ParPI
// ---------------------------------------------------------------------------------------------

/// Writes `state.json`: the algorithm's name, its configuration (as serialized text, compared
/// verbatim on load) and its counters.
pub(crate) fn write_state(
    dir: &Path,
    algorithm: &str,
    config_json: &str,
    counters: &[(&str, u64)],
) -> Result<()> {
    let mut state = serde_json::Map::new();
    state.insert("algorithm".into(), Value::from(algorithm));
    state.insert("config_json".into(), Value::from(config_json));
    for (k, v) in counters {
        state.insert((*k).into(), Value::from(*v));
    }
    let path = dir.join("state.json");
    let text = serde_json::to_string_pretty(&Value::Object(state))
        .map_err(|e| invalid(format!("serializing the agent state: {e}")))?;
    fs::write(&path, text).map_err(|source| LearnerError::Io { path, source })
}

/// Reads what [`write_state`] wrote, checking the name and configuration; returns the counters.
pub(crate) fn read_state(
    dir: &Path,
    algorithm: &str,
    config_json: &str,
    counters: &[&str],
) -> Result<Vec<u64>> {
    let path = dir.join("state.json");
    let text = fs::read_to_string(&path).map_err(|source| LearnerError::Io {
        path: path.clone(),
        source,
    })?;
    let bad = |m: String| LearnerError::BadFile {
        path: path.clone(),
        message: m,
    };
    let state: Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let name = state.get("algorithm").and_then(Value::as_str).unwrap_or("");
    if name != algorithm {
        return Err(bad(format!("checkpoint of `{name}`, not `{algorithm}`")));
    }
    let saved = state
        .get("config_json")
        .and_then(Value::as_str)
        .unwrap_or("");
    if saved != config_json {
        return Err(bad(format!(
            "checkpoint configuration {saved} differs from this agent's {config_json}"
        )));
    }
    counters
        .iter()
        .map(|k| {
            state
                .get(*k)
                .and_then(Value::as_u64)
                .ok_or_else(|| bad(format!("`{k}` is missing or not a count")))
        })
        .collect()
}

pub(crate) fn to_json<T: Serialize>(config: &T, what: &str) -> Result<String> {
    serde_json::to_string(config)
        .map_err(|e| invalid(format!("serializing the {what} config: {e}")))
}

// ---------------------------------------------------------------------------------------------
// The soft actor-critic core (SAC, and ParPI's policy, critic and temperature)
// ---------------------------------------------------------------------------------------------

/// log π_β(tanh u | s) from (s, u): the behaviour prior of ParPI's offline soft value.
pub(crate) type LogPrior<'a> = &'a dyn Fn(&Tensor, &Tensor) -> Result<Tensor>;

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
        self.policy.sample(&self.policy.mlp().weights(), s, &eps)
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
        let next = self.sample_detached(s2, rng)?;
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
        let (loss, q_mean) = self.critic.td_loss(&bt.s, &bt.a, &y.detach())?;
        let value = scalar(&loss)?;
        let skipped = adam_step(
            &loss,
            self.critic.store(),
            &mut self.adam_critic,
            self.config.grad_clip,
            "L_Q",
        )?;
        Ok((value, q_mean, skipped))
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
        let s = observation_tensor(
            observations,
            actions,
            c.obs_dim,
            c.act_dim,
            self.dtype(),
            &Device::Cpu,
        )?;
        if s.dim(0).ctx("rows")? == 0 {
            return Ok(());
        }
        let a = if explore {
            self.sample_detached(&s, rng)?.a
        } else {
            self.policy.mean_action(&self.policy.mlp().detached(), &s)?
        };
        write_actions(&a, actions)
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

// ---------------------------------------------------------------------------------------------
// SAC
// ---------------------------------------------------------------------------------------------

/// The SAC v2 agent.
pub struct Sac {
    core: SoftCore,
    config_json: String,
    updates: u64,
}

impl Sac {
    pub fn new(config: SacConfig, rng: &mut RunRng) -> Result<Sac> {
        let config_json = to_json(&config, "SAC")?;
        Ok(Sac {
            core: SoftCore::new(config, "sac", rng)?,
            config_json,
            updates: 0,
        })
    }

    pub fn config(&self) -> &SacConfig {
        self.core.config()
    }

    pub fn core(&self) -> &SoftCore {
        &self.core
    }

    pub fn alpha(&self) -> Result<f64> {
        self.core.alpha()
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }
}

impl Algorithm for Sac {
    fn name(&self) -> &'static str {
        "sac"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let bt = self.core.tensors(batch)?;
        let alpha = self.core.alpha()?;
        // 1. critic: y = r + γ(1 − terminal)(min_j Q̄_j(s′, ã′) − α log π(ã′|s′))
        let next = self.core.soft_value(&bt.s2, alpha, rng, None)?;
        let y = td_target(&bt, self.core.config().discount, &next)?;
        let (critic_loss, q_mean, skip_q) = self.core.critic_step(&bt, &y)?;
        // 2. policy: L_π = mean(α log π(a_π|s) − min_j Q_j(s, a_π))
        let pi = self.core.sample_tracked(&bt.s, rng)?;
        let q_pi = self.core.critic().min_q(&bt.s, &pi.a)?;
        let actor_loss = (&pi.log_prob * alpha)
            .and_then(|l| l - q_pi)
            .and_then(|l| l.mean_all())
            .ctx("L_π")?;
        let mean_log_prob = scalar(&pi.log_prob.mean_all().ctx("mean log π")?)?;
        let actor_value = scalar(&actor_loss)?;
        let skip_pi = self.core.policy_step(&actor_loss)?;
        // 3. temperature, 4. Polyak
        self.core.temperature_step(mean_log_prob)?;
        self.core.polyak()?;
        self.updates += 1;
        Ok(vec![
            ("train/critic_loss".into(), critic_loss),
            ("train/actor_loss".into(), actor_value),
            ("train/q_mean".into(), q_mean),
            ("alpha".into(), alpha),
            ("train/entropy".into(), -mean_log_prob),
            (
                "train/nonfinite_grads".into(),
                (skip_q as u8 + skip_pi as u8) as f64,
            ),
        ])
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        self.core.act(observations, actions, rng, explore)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(dir, "sac")?;
        write_state(dir, "sac", &self.config_json, &[("updates", self.updates)])
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let counters = read_state(dir, "sac", &self.config_json, &["updates"])?;
        self.core.load(dir, "sac")?;
        self.updates = counters[0];
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::rng::{seeded, uniform};
    use rand::Rng;

    pub(crate) fn vec_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// A random batch of `b` gyroscope-shaped transitions (obs 9, act 2).
    pub(crate) fn random_batch(b: usize, obs: usize, act: usize, rng: &mut RunRng) -> Batch {
        let dev = Device::Cpu;
        let u = |rng: &mut RunRng, shape: (usize, usize)| {
            uniform(rng, -1.0, 1.0, shape, DType::F32, &dev).unwrap()
        };
        let flags: Vec<f32> = (0..b)
            .map(|_| if rng.random::<f64>() < 0.2 { 1.0 } else { 0.0 })
            .collect();
        Batch {
            observations: u(rng, (b, obs)),
            actions: u(rng, (b, act)),
            rewards: u(rng, (b, 1)).squeeze(1).unwrap(),
            next_observations: u(rng, (b, obs)),
            terminals: Tensor::from_vec(flags, b, &dev).unwrap(),
            truncations: Tensor::zeros(b, DType::F32, &dev).unwrap(),
        }
    }

    /// The one-state bandit: s = 0 (obs_dim 1), a ~ U[−1, 1]^d, r = −½ c ‖a − m‖², terminal.
    pub(crate) fn bandit_batch(b: usize, m: &[f64], c: f64, rng: &mut RunRng) -> Batch {
        let dev = Device::Cpu;
        let d = m.len();
        let a: Vec<f64> = (0..b * d)
            .map(|_| 2.0 * rng.random::<f64>() - 1.0)
            .collect();
        let r: Vec<f32> = (0..b)
            .map(|i| {
                let sq: f64 = (0..d).map(|j| (a[i * d + j] - m[j]).powi(2)).sum();
                (-0.5 * c * sq) as f32
            })
            .collect();
        let a: Vec<f32> = a.into_iter().map(|x| x as f32).collect();
        Batch {
            observations: Tensor::zeros((b, 1), DType::F32, &dev).unwrap(),
            actions: Tensor::from_vec(a, (b, d), &dev).unwrap(),
            rewards: Tensor::from_vec(r, b, &dev).unwrap(),
            next_observations: Tensor::zeros((b, 1), DType::F32, &dev).unwrap(),
            terminals: Tensor::ones(b, DType::F32, &dev).unwrap(),
            truncations: Tensor::zeros(b, DType::F32, &dev).unwrap(),
        }
    }

    /// Every file of a checkpoint directory by name, as comparable content: safetensors files
    /// as (metadata sorted, tensors by name with dtype, shape and raw bytes), others verbatim.
    pub(crate) fn dir_files(dir: &Path) -> Vec<(String, String)> {
        let mut v: Vec<_> = fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                let name = e.file_name().to_string_lossy().to_string();
                let bytes = fs::read(e.path()).unwrap();
                let content = if name.ends_with(".safetensors") {
                    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
                    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
                    let mut md: Vec<_> = meta
                        .metadata()
                        .clone()
                        .unwrap_or_default()
                        .into_iter()
                        .collect();
                    md.sort();
                    let mut ts: Vec<String> = st
                        .tensors()
                        .into_iter()
                        .map(|(n, t)| format!("{n} {:?} {:?} {:?}", t.dtype(), t.shape(), t.data()))
                        .collect();
                    ts.sort();
                    format!("{md:?} {ts:?}")
                } else {
                    String::from_utf8(bytes).unwrap()
                };
                (name, content)
            })
            .collect();
        v.sort();
        v
    }

    /// Runs `a` for `before` updates, saves it, loads the checkpoint into `b` (built from another
    /// seed), then runs both for `after` updates and some actions from the same RNG state and
    /// requires bit-identical telemetry, actions and checkpoints.
    pub(crate) fn check_resume(
        a: &mut dyn Algorithm,
        b: &mut dyn Algorithm,
        obs: usize,
        act: usize,
        before: usize,
        after: usize,
    ) {
        let mut rng = seeded(99);
        for _ in 0..before {
            let batch = random_batch(16, obs, act, &mut rng);
            a.update(&batch, &mut rng).unwrap();
        }
        let d1 = tempfile::tempdir().unwrap();
        a.save(d1.path()).unwrap();
        b.load(d1.path()).unwrap();
        let d2 = tempfile::tempdir().unwrap();
        b.save(d2.path()).unwrap();
        assert_eq!(
            dir_files(d1.path()),
            dir_files(d2.path()),
            "save → load → save"
        );
        let mut rb = rng.clone();
        for _ in 0..after {
            let batch = random_batch(16, obs, act, &mut rng);
            let batch_b = random_batch(16, obs, act, &mut rb);
            let ma = a.update(&batch, &mut rng).unwrap();
            let mb = b.update(&batch_b, &mut rb).unwrap();
            assert_eq!(ma, mb, "telemetry after resuming");
        }
        let o: Vec<f32> = (0..5 * obs).map(|i| (i as f32 * 0.37).sin()).collect();
        for explore in [false, true] {
            let (mut x, mut y) = (vec![0.0; 5 * act], vec![0.0; 5 * act]);
            a.act(&o, &mut x, &mut rng, explore).unwrap();
            b.act(&o, &mut y, &mut rb, explore).unwrap();
            assert_eq!(x, y, "actions after resuming (explore {explore})");
            assert!(x.iter().all(|v| v.abs() <= 1.0));
        }
        let (d3, d4) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        a.save(d3.path()).unwrap();
        b.save(d4.path()).unwrap();
        assert_eq!(
            dir_files(d3.path()),
            dir_files(d4.path()),
            "checkpoints after resuming"
        );
    }

    #[test]
    fn tanh_gaussian_log_prob_matches_change_of_variables() {
        let dev = Device::Cpu;
        let mut rng = seeded(3);
        let mu = normal(&mut rng, (64, 2), DType::F64, &dev).unwrap();
        let log_std = uniform(&mut rng, -2.0, 1.0, (64, 2), DType::F64, &dev).unwrap();
        let u = (normal(&mut rng, (64, 2), DType::F64, &dev).unwrap() * 2.5).unwrap();
        let ours = vec_f64(&tanh_gaussian_log_prob(&u, &mu, &log_std).unwrap());
        // Direct: log N(u) − Σ log |da/du| with da/du = 1 − tanh² u, in f64.
        let (uv, mv, lv) = (vec_f64(&u), vec_f64(&mu), vec_f64(&log_std));
        for (r, ours) in ours.iter().enumerate() {
            let mut direct = 0.0;
            for j in 0..2 {
                let i = 2 * r + j;
                let sd = lv[i].exp();
                let z = (uv[i] - mv[i]) / sd;
                let log_n = -0.5 * z * z - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                direct += log_n - (1.0 - uv[i].tanh().powi(2)).ln();
            }
            assert!(
                (ours - direct).abs() < 1e-9 * (1.0 + direct.abs()),
                "row {r}: {ours} vs {direct}"
            );
        }
        // The density of a integrates to one over (−1, 1) (1-D, midpoint rule in a).
        let n = 200_000;
        let a: Vec<f64> = (0..n)
            .map(|i| -1.0 + (i as f64 + 0.5) * 2.0 / n as f64)
            .collect();
        let u1: Vec<f64> = a.iter().map(|a| a.atanh()).collect();
        let u1 = Tensor::from_vec(u1, (n, 1), &dev).unwrap();
        for (m, l) in [(0.3, -0.5), (-1.5, 0.7), (2.0, -2.0)] {
            let mu = Tensor::full(m, (n, 1), &dev).unwrap();
            let ls = Tensor::full(l, (n, 1), &dev).unwrap();
            let p = vec_f64(&tanh_gaussian_log_prob(&u1, &mu, &ls).unwrap());
            let mass: f64 = p.iter().map(|lp| lp.exp() * 2.0 / n as f64).sum();
            assert!(
                (mass - 1.0).abs() < 2e-3,
                "mass {mass} for μ {m}, log σ {l}"
            );
        }
        // Stable at large |u| in f32, where 1 − tanh² u underflows: log(1 − tanh² u) ≈ log 4 − 2|u|.
        let big = Tensor::new(&[[-30.0f32], [25.0], [60.0]], &dev).unwrap();
        let got = vec_f64(&log_one_minus_tanh_sq(&big).unwrap());
        for (g, u) in got.iter().zip([-30.0f64, 25.0, 60.0]) {
            let want = 4f64.ln() - 2.0 * u.abs();
            assert!(g.is_finite() && (g - want).abs() < 1e-4, "{g} vs {want}");
        }
    }

    #[test]
    fn min_q_grad_matches_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = seeded(5);
        let critic = TwinCritic::new("q", 3, 2, &[16, 16], false, DType::F64, &mut rng).unwrap();
        let s = normal(&mut rng, (6, 3), DType::F64, &dev).unwrap();
        let a = uniform(&mut rng, -0.9, 0.9, (6, 2), DType::F64, &dev).unwrap();
        let (q, g) = critic.min_q_and_grad(&s, &a).unwrap();
        assert_eq!(vec_f64(&q), vec_f64(&critic.min_q(&s, &a).unwrap()));
        let (g, base) = (vec_f64(&g), vec_f64(&a));
        let eps = 1e-6;
        for i in 0..base.len() {
            let at = |d: f64| {
                let mut p = base.clone();
                p[i] += d;
                let at = Tensor::from_vec(p, (6, 2), &dev).unwrap();
                vec_f64(&critic.min_q(&s, &at).unwrap())[i / 2]
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!((g[i] - fd).abs() < 1e-6, "∂/∂a[{i}]: {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn config_set_parses_and_rejects() {
        let mut c = SacConfig::default();
        c.set("hidden", "32x2").unwrap();
        c.set("gamma", "0.98").unwrap();
        c.set("target_entropy", "-1.5").unwrap();
        assert_eq!(c.actor_hidden, vec![32, 32]);
        assert_eq!(c.critic_hidden, vec![32, 32]);
        assert_eq!(c.discount, 0.98);
        assert_eq!(c.entropy_target(), -1.5);
        c.set("target_entropy", "auto").unwrap();
        assert_eq!(c.entropy_target(), -2.0);
        let e = c.set("nope", "1").unwrap_err().to_string();
        assert!(e.contains("unknown sac setting `nope`"), "{e}");
        assert!(c
            .set("tau", "x")
            .unwrap_err()
            .to_string()
            .contains("not a number"));
        assert!(c.set("tau", "2").is_err());
        assert!(c.set("auto_alpha", "maybe").is_err());
        let json = serde_json::to_string(&SacConfig::default()).unwrap();
        let back: SacConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, SacConfig::default());
    }

    /// Spec §7: on a one-state bandit the temperature settles where the policy's entropy equals
    /// the target −dim A (= −2), at the α of the Gaussian optimum, and the policy centers near
    /// the optimum.
    #[test]
    fn temperature_meets_the_entropy_target_on_a_bandit() {
        let m = [0.3, -0.2];
        let c = 10.0;
        let config = SacConfig {
            obs_dim: 1,
            act_dim: 2,
            actor_hidden: vec![32, 32],
            critic_hidden: vec![32, 32],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 3e-3,
            init_alpha: 0.1,
            ..SacConfig::default()
        };
        let mut rng = seeded(11);
        let mut sac = Sac::new(config, &mut rng).unwrap();
        let (total, tail) = (2000, 500);
        let (mut ent, mut alpha) = (0.0, 0.0);
        for i in 0..total {
            let batch = bandit_batch(128, &m, c, &mut rng);
            let metrics = sac.update(&batch, &mut rng).unwrap();
            if i >= total - tail {
                let get = |k: &str| metrics.iter().find(|(n, _)| n == k).unwrap().1;
                ent += get("train/entropy") / tail as f64;
                alpha += get("alpha") / tail as f64;
            }
        }
        // Gaussian optimum exp(Q/α): σ² = α/c per dim; entropy −1 per dim ⇒ α* = c·e⁻²/(2πe).
        let alpha_star = c * (-2.0f64).exp() / (2.0 * std::f64::consts::PI * std::f64::consts::E);
        let s = Tensor::zeros((1, 1), DType::F32, &Device::Cpu).unwrap();
        let mean = vec_f64(
            &sac.core
                .policy()
                .mean_action(&sac.core.policy().mlp().detached(), &s)
                .unwrap(),
        );
        eprintln!(
            "SAC bandit: entropy {ent:.3} (target −2), α {alpha:.4} (Gaussian optimum {alpha_star:.4}), mean action {mean:?}"
        );
        assert!((ent + 2.0).abs() < 0.1, "entropy {ent}");
        assert!(
            (alpha / alpha_star - 1.0).abs() < 0.3,
            "α {alpha} vs {alpha_star}"
        );
        for (got, want) in mean.iter().zip(m) {
            // A 32×2 ReLU critic's peak sits a few hundredths off the true one.
            assert!((got - want).abs() < 0.1, "mean action {mean:?}");
        }
    }

    #[test]
    fn save_load_continue_is_exact() {
        let config = SacConfig {
            actor_hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            ..SacConfig::default()
        };
        let mut a = Sac::new(config.clone(), &mut seeded(1)).unwrap();
        let mut b = Sac::new(config, &mut seeded(2)).unwrap();
        check_resume(&mut a, &mut b, OBS_DIM, ACT_DIM, 3, 3);
        assert_eq!(a.updates(), 6);
        // A checkpoint of another configuration is refused.
        let d = tempfile::tempdir().unwrap();
        a.save(d.path()).unwrap();
        let mut other = Sac::new(SacConfig::default(), &mut seeded(3)).unwrap();
        assert!(other.load(d.path()).is_err());
    }
}
