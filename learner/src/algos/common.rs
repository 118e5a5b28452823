//! What QAM (spec §2) and TRQAM (spec §3) share: the configuration of the networks, the critic
//! ensemble with its pessimistic TD target, the memoryless controlled rollout, the lean adjoint,
//! the batched adjoint-matching loss with the path-KL estimate D̂, and the agent core that owns
//! every network, target and optimizer and runs one update. TRQAM is "QAM with these changes",
//! so the update is written once ([`AmCore::update`]) and parameterized by [`AmScales`].
//!
//! # Discrete scheme (h = 1/K, τ_k = k·h, g_k = √(2(1 − τ_k + h)/(τ_k + h)))
//! - rollout: X_{k+1} = X_k + h(2v_θ(s,X_k,τ_k) − X_k/(τ_k + h)) + √h·g_k·ε_k for k < K−1, and
//!   X_K = X_{K−1} + h·v_0(s, X_{K−1}, τ_{K−1}) ([`controlled_rollout`]);
//! - lean adjoint: ã_K = −c·∇_a mean_e Q̄_e(s, clip X_K) (zero outside [−1, 1]);
//!   ã_k = ã_{k+1} + h·J(X_k)ᵀã_{k+1}, J the x-Jacobian of 2v_0(s,x,τ_k+h) − x/(τ_k+h), one
//!   hand-written VJP per step through detached v_0 weights ([`lean_adjoint`]);
//! - L_AM = mean_b Σ_k ‖2(v_θ − v_0)/σ_k + σ_k·ã_k‖², σ_k = g_k·(sigma scale), all K·B rows in one
//!   tracked forward/backward ([`adjoint_matching`]); D̂ = mean_b Σ_k (2h/g_k²)‖v_θ − v_0‖² from
//!   the same forward values (parameters before the step).
//!
//! # Optimizers
//! Three Adam instances — critic ensemble, v_ψ, v_θ — stepped once per update from ONE backward
//! pass of L_Q + L_BC + L_θ. The three losses touch disjoint parameters (v_0, Q̄ and the adjoint
//! are constants), and Adam is elementwise, so without clipping this is exactly one Adam on the
//! sum. Global-norm clipping (`grad_clip`, default 1.0 as the official code) is applied per group:
//! unlike the official single clip over all parameters, a critic gradient spike does not shrink
//! the policy's step. A group whose gradient norm is not finite skips its step (telemetry
//! `train/nonfinite_grads` counts them).

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, D};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::algo::Metric;
use crate::error::{ensure, invalid, Context, LearnerError, Result};
use crate::flow::{
    bc_loss, bc_loss_sampled, clip_action, sample_actions, time_column, velocity, velocity_taped,
    velocity_vjp, FlowConfig, FlowPolicy,
};
use crate::nn::{
    aggregate, concat_inputs, Activation, Aggregate, LayerGrads, Mlp, MlpConfig, MlpWeights, Tape,
};
use crate::optim::{clip_grad_norm, grad_norm, polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, tensor_from_f64, uniform, RunRng};

/// Network and optimization settings shared by QAM and TRQAM (keys of `key=value` assignments).
///
/// Defaults, chosen for the 9-D gyroscope task (2-D actions): velocity nets 256×3 GELU (the
/// official code uses 512×4 for 20–60-D manipulation tasks; at 9 + 2 + 1 inputs 256×3 has ample
/// capacity and costs ≈ 0.27 MFLOP a row, spec §8), an ensemble of E = 2 critics 256×3 with
/// LayerNorm (the official E = 10 buys pessimism on large offline datasets; with ρ = 0.5 two
/// members already give the pessimistic target mean − ¼·|Q̄₁ − Q̄₂| at a fifth of the critic
/// cost),
/// ρ = 0.5, γ = 0.995, τ = 0.005, K = 10, Adam 3e-4 with global-norm clipping at 1.0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AmConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// K, flow steps of the sampler, the rollout and the adjoint.
    pub flow_steps: usize,
    /// Hidden widths of the velocity networks v_ψ, v_0, v_θ.
    pub hidden: Vec<usize>,
    /// Nonlinearity of the velocity networks and the critics.
    pub activation: Activation,
    /// LayerNorm in the velocity networks (the official default: off).
    pub flow_layer_norm: bool,
    /// Hidden widths of each critic.
    pub critic_hidden: Vec<usize>,
    /// LayerNorm in the critics (the official default: on).
    pub critic_layer_norm: bool,
    /// E, critic ensemble members.
    pub critics: usize,
    /// How the target ensemble is combined (`mean-std`, `min`, `mean`).
    pub aggregate: Aggregate,
    /// ρ of the `mean-std` target.
    pub rho: f64,
    /// γ.
    pub discount: f64,
    /// Polyak rate of Q̄ and v_0.
    pub tau: f64,
    /// Adam learning rate of all three groups.
    pub lr: f64,
    /// Global-norm gradient clipping per group; 0 disables it.
    pub grad_clip: f64,
}

impl Default for AmConfig {
    fn default() -> Self {
        AmConfig {
            obs_dim: gyro_sim::OBS_DIM,
            act_dim: gyro_sim::ACT_DIM,
            flow_steps: 10,
            hidden: vec![256, 256, 256],
            activation: Activation::Gelu,
            flow_layer_norm: false,
            critic_hidden: vec![256, 256, 256],
            critic_layer_norm: true,
            critics: 2,
            aggregate: Aggregate::MeanStd,
            rho: 0.5,
            discount: 0.995,
            tau: 0.005,
            lr: 3e-4,
            grad_clip: 1.0,
        }
    }
}

impl AmConfig {
    pub fn flow_config(&self) -> FlowConfig {
        FlowConfig {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            hidden: self.hidden.clone(),
            activation: self.activation,
            layer_norm: self.flow_layer_norm,
            init: Default::default(),
            steps: self.flow_steps,
        }
    }

    /// One critic: [s; a] → 1.
    pub fn critic_config(&self) -> MlpConfig {
        MlpConfig::new(self.obs_dim + self.act_dim, &self.critic_hidden, 1)
            .with_activation(self.activation)
            .with_layer_norm(self.critic_layer_norm)
    }

    pub fn validate(&self) -> Result<()> {
        self.flow_config().validate()?;
        self.critic_config().validate()?;
        ensure!(
            self.critics >= 1,
            "critics must be ≥ 1, got {}",
            self.critics
        );
        ensure!(
            self.rho.is_finite() && self.rho >= 0.0,
            "rho must be ≥ 0, got {}",
            self.rho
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
        AdamConfig::default().with_lr(self.lr).validate()?;
        ensure!(
            self.grad_clip.is_finite() && self.grad_clip >= 0.0,
            "grad_clip must be ≥ 0 (0 = off), got {}",
            self.grad_clip
        );
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// key=value configuration
// ---------------------------------------------------------------------------------------------

/// Parses `raw` as a value of the same JSON kind as `current`.
fn parse_like(current: &Value, raw: &str) -> std::result::Result<Value, String> {
    let number = |s: &str| -> std::result::Result<Value, String> {
        let s = s.trim();
        if let Ok(u) = s.parse::<u64>() {
            return Ok(Value::from(u));
        }
        if let Ok(i) = s.parse::<i64>() {
            return Ok(Value::from(i));
        }
        let f: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
        serde_json::Number::from_f64(f)
            .map(Value::Number)
            .ok_or_else(|| format!("`{s}` is not a finite number"))
    };
    match current {
        Value::Number(_) => number(raw),
        Value::Bool(_) => raw
            .trim()
            .parse::<bool>()
            .map(Value::Bool)
            .map_err(|_| format!("`{raw}` is not true or false")),
        Value::String(_) => Ok(Value::String(raw.trim().trim_matches('"').to_string())),
        Value::Array(_) => {
            if let Some((w, n)) = raw.trim().split_once('x') {
                let w = number(w)?;
                let n: usize = n
                    .trim()
                    .parse()
                    .map_err(|_| format!("`{raw}` is not WIDTHxDEPTH"))?;
                return Ok(Value::Array(vec![w; n]));
            }
            let inner = raw.trim().trim_start_matches('[').trim_end_matches(']');
            if inner.trim().is_empty() {
                return Ok(Value::Array(vec![]));
            }
            inner
                .split(',')
                .map(number)
                .collect::<std::result::Result<Vec<_>, _>>()
                .map(Value::Array)
        }
        _ => serde_json::from_str(raw).map_err(|e| format!("`{raw}`: {e}")),
    }
}

/// Splits `key=value`.
pub fn split_assignment(assignment: &str) -> Result<(&str, &str)> {
    assignment
        .split_once('=')
        .map(|(k, v)| (k.trim(), v.trim()))
        .ok_or_else(|| invalid(format!("`{assignment}` is not a key=value assignment")))
}

/// Sets one field of a flat serde configuration from its key and a string value. Numbers,
/// booleans, enum names (`mean-std`) and lists (`256x3`, `256,256` or `[256,256]`) are accepted;
/// an unknown key or an unparsable value is an error naming the key, the value and the valid keys.
pub fn set_config_field<T: Serialize + DeserializeOwned>(
    config: &mut T,
    key: &str,
    raw: &str,
) -> Result<()> {
    let key = key.trim();
    let mut value = serde_json::to_value(&*config)
        .map_err(|e| invalid(format!("serializing the configuration: {e}")))?;
    let map = value
        .as_object_mut()
        .ok_or_else(|| invalid("the configuration is not a key-value map"))?;
    let current = map.get(key).ok_or_else(|| {
        let mut keys: Vec<&str> = map.keys().map(String::as_str).collect();
        keys.sort_unstable();
        invalid(format!(
            "unknown configuration key `{key}`; valid keys: {}",
            keys.join(", ")
        ))
    })?;
    let new = parse_like(current, raw).map_err(|e| invalid(format!("`{key}={raw}`: {e}")))?;
    map.insert(key.to_string(), new);
    *config = serde_json::from_value(value).map_err(|e| invalid(format!("`{key}={raw}`: {e}")))?;
    Ok(())
}

/// Applies several `key=value` assignments in order.
pub fn apply_assignments<T, I, S>(config: &mut T, assignments: I) -> Result<()>
where
    T: Serialize + DeserializeOwned,
    I: IntoIterator<Item = S>,
    S: AsRef<str>,
{
    for a in assignments {
        let (k, v) = split_assignment(a.as_ref())?;
        set_config_field(config, k, v)?;
    }
    Ok(())
}

/// Deserializes a configuration from JSON, rejecting keys the configuration does not have
/// (flattened serde structs cannot use `deny_unknown_fields`).
pub fn config_from_json<T: Serialize + DeserializeOwned + Default>(json: &str) -> Result<T> {
    let given: Value =
        serde_json::from_str(json).map_err(|e| invalid(format!("configuration JSON: {e}")))?;
    let known = serde_json::to_value(T::default())
        .map_err(|e| invalid(format!("serializing the default configuration: {e}")))?;
    if let (Some(g), Some(k)) = (given.as_object(), known.as_object()) {
        if let Some(bad) = g.keys().find(|key| !k.contains_key(*key)) {
            return Err(invalid(format!("unknown configuration key `{bad}`")));
        }
    }
    serde_json::from_value(given).map_err(|e| invalid(format!("configuration JSON: {e}")))
}

// ---------------------------------------------------------------------------------------------
// The discrete memoryless scheme
// ---------------------------------------------------------------------------------------------

/// g_k = √(2(1 − τ_k + h)/(τ_k + h)) of the memoryless schedule with the offset h.
pub fn memoryless_g(k: usize, steps: usize) -> f64 {
    let h = 1.0 / steps as f64;
    let tau = k as f64 * h;
    (2.0 * (1.0 - tau + h) / (tau + h)).sqrt()
}

/// States of one controlled rollout: X_0..X_{K−1} (where the loss is evaluated) and X_K, with
/// v_θ(s, X_k, τ_k) for k < K−1 and the records of those passes: they are the adjoint-matching
/// loss's own forward values ([`adjoint_matching_grads`] reuses them).
pub struct Rollout {
    pub xs: Vec<Tensor>,
    pub terminal: Tensor,
    pub policy_passes: Vec<(Tensor, Tape)>,
}

/// The controlled memoryless rollout (spec §2.3) from `x0` [B, d] with noise `noise`
/// [K−1, B, d] (ignored for K = 1). Pass detached weights: nothing here needs a gradient.
pub fn controlled_rollout(
    theta: &MlpWeights,
    v0: &MlpWeights,
    s: &Tensor,
    x0: &Tensor,
    noise: &Tensor,
    steps: usize,
) -> Result<Rollout> {
    ensure!(steps >= 1, "the rollout needs at least one step");
    let (b, d) = x0.dims2().ctx("rollout x₀")?;
    if steps > 1 {
        ensure!(
            noise.dims() == [steps - 1, b, d],
            "rollout noise has shape {:?}, expected [{}, {b}, {d}]",
            noise.dims(),
            steps - 1
        );
    }
    let h = 1.0 / steps as f64;
    let (dtype, dev) = (x0.dtype(), x0.device());
    let mut xs = Vec::with_capacity(steps);
    let mut policy_passes = Vec::with_capacity(steps - 1);
    let mut x = x0.clone();
    for k in 0..steps - 1 {
        xs.push(x.clone());
        let tau = k as f64 * h;
        let (v, tape) = velocity_taped(theta, s, &x, &time_column(tau, b, dtype, dev)?)?;
        let eps = noise.get(k).ctx("rollout noise")?;
        // x + h(2v − x/(τ+h)) + √h·g·ε = x(1 − h/(τ+h)) + 2h·v + √h·g·ε
        x = (x.affine(1.0 - h / (tau + h), 0.0)? + (&v * (2.0 * h))?)
            .and_then(|y| y + (eps * (h.sqrt() * memoryless_g(k, steps)))?)
            .with_ctx(|| format!("rollout step {k}"))?;
        policy_passes.push((v, tape));
    }
    xs.push(x.clone());
    let tau = (steps - 1) as f64 * h;
    let v = velocity(v0, s, &x, &time_column(tau, b, dtype, dev)?)?;
    let terminal = (x + (v * h)?).ctx("rollout last (base) step")?;
    Ok(Rollout {
        xs,
        terminal,
        policy_passes,
    })
}

/// J(x)ᵀa for J the x-Jacobian of x ↦ 2v_0(s, x, t) − x/t: one reverse pass through v_0.
pub fn adjoint_vjp(v0: &MlpWeights, s: &Tensor, x: &Tensor, t: f64, a: &Tensor) -> Result<Tensor> {
    let rows = x.dims().first().copied().unwrap_or(0);
    let col = time_column(t, rows, x.dtype(), x.device())?;
    let (_, gx) = velocity_vjp(v0, s, x, &col, a)?;
    (gx * 2.0)
        .and_then(|g| g - a.affine(1.0 / t, 0.0)?)
        .ctx("adjoint vjp")
}

/// The lean adjoint (spec §2.4): ã_0..ã_{K−1} from ã_K = `terminal`, given X_0..X_{K−1}.
pub fn lean_adjoint(
    v0: &MlpWeights,
    s: &Tensor,
    xs: &[Tensor],
    terminal: &Tensor,
) -> Result<Vec<Tensor>> {
    let steps = xs.len();
    ensure!(steps >= 1, "the adjoint needs at least one state");
    let h = 1.0 / steps as f64;
    let mut out = vec![terminal.clone(); steps];
    let mut a = terminal.clone();
    for k in (0..steps).rev() {
        let jt = adjoint_vjp(v0, s, &xs[k], k as f64 * h + h, &a)?;
        a = (a + (jt * h)?).with_ctx(|| format!("adjoint step {k}"))?;
        out[k] = a.clone();
    }
    Ok(out)
}

/// ∇_a mean_e Q_e(s, clip(x)) [B, d] for an ensemble (or single critic) on [s; a], by one
/// hand-written reverse pass; components of `x` outside [−1, 1] get gradient zero (the clip).
/// Also returns mean_e Q_e(s, clip(x)), shape `[B]`.
pub fn critic_action_grad(q: &MlpWeights, s: &Tensor, x: &Tensor) -> Result<(Tensor, Tensor)> {
    let (b, d) = x.dims2().ctx("critic action gradient: actions")?;
    let obs = s.dims2().ctx("critic action gradient: observations")?.1;
    let a = clip_action(x)?;
    let input = concat_inputs(&[s, &a])?;
    let members = q.members().unwrap_or(1);
    let shape: Vec<usize> = match q.members() {
        Some(e) => vec![e, b, 1],
        None => vec![b, 1],
    };
    let cot = Tensor::ones(shape, x.dtype(), x.device())
        .and_then(|c| c.affine(1.0 / members as f64, 0.0))
        .ctx("critic cotangent")?;
    let (y, g) = q.vjp(&input, &cot)?;
    let mask = x
        .abs()
        .and_then(|m| m.le(1.0))
        .and_then(|m| m.to_dtype(x.dtype()))
        .ctx("clip mask")?;
    let grad = g
        .narrow(1, obs, d)
        .and_then(|g| g.mul(&mask))
        .ctx("action part of the critic gradient")?;
    let value = match q.members() {
        Some(_) => y.mean(0).and_then(|v| v.squeeze(1)),
        None => y.squeeze(1),
    }
    .ctx("critic value")?;
    Ok((grad, value))
}

/// A minibatch as the TD loss reads it; `a2` is the next action the policy chose at `s2`.
pub struct TdInputs<'a> {
    pub s: &'a Tensor,
    pub a: &'a Tensor,
    pub r: &'a Tensor,
    pub done: &'a Tensor,
    pub s2: &'a Tensor,
    pub a2: &'a Tensor,
}

/// The ensemble TD loss of spec §0: Σ_e mean_b (Q_e(s,a) − y)² with
/// y = r + γ(1 − terminal)·agg_e Q̄_e(s′, a′) (target through detached weights); returns the loss
/// (gradient into `critic` only) and mean Q(s, a).
pub fn td_loss(
    critic: &Mlp,
    target: &Mlp,
    t: TdInputs<'_>,
    how: Aggregate,
    rho: f64,
    discount: f64,
) -> Result<(Tensor, f64)> {
    let q2 = target
        .detached()
        .forward_cat(&[t.s2, t.a2])?
        .squeeze(2)
        .ctx("target values")?;
    let next = aggregate(&q2, how, rho)?;
    let y = t
        .done
        .affine(-discount, discount)
        .and_then(|m| m.mul(&next))
        .and_then(|v| v + t.r)
        .ctx("TD target")?;
    let q = critic.forward_cat(&[t.s, t.a])?.squeeze(2).ctx("Q(s, a)")?;
    let loss = q
        .broadcast_sub(&y)
        .and_then(|e| e.sqr())
        .and_then(|e| e.mean(1))
        .and_then(|e| e.sum_all())
        .ctx("L_Q")?;
    let q_mean = scalar(&q.mean_all().ctx("mean Q")?)?;
    Ok((loss, q_mean))
}

/// [`td_loss`] with a hand-written gradient: the critic runs one taped pass on detached weights
/// and ∂L_Q/∂Q_e = 2(Q_e − y)/B goes through [`MlpWeights::backward`]. Returns (L_Q, mean
/// Q(s, a), the critic's gradients layer by layer).
pub fn td_loss_grads(
    critic: &Mlp,
    target: &Mlp,
    t: TdInputs<'_>,
    how: Aggregate,
    rho: f64,
    discount: f64,
) -> Result<(f64, f64, Vec<LayerGrads>)> {
    let q2 = target
        .detached()
        .forward_cat(&[t.s2, t.a2])?
        .squeeze(D::Minus1)
        .ctx("target values")?;
    let next = aggregate(&q2, how, rho)?;
    let y = t
        .done
        .affine(-discount, discount)
        .and_then(|m| m.mul(&next))
        .and_then(|v| v + t.r)
        .ctx("TD target")?;
    let weights = critic.detached();
    let (q, tape) = weights.forward_taped(&concat_inputs(&[t.s, t.a])?)?;
    let rows = t.s.dims2().ctx("TD observations")?.0;
    let err = q
        .squeeze(D::Minus1)
        .and_then(|q| q.broadcast_sub(&y))
        .ctx("TD error")?;
    let loss = scalar(&err.sqr().and_then(|e| e.sum_all()).ctx("L_Q")?)? / rows as f64;
    let q_mean = scalar(&q.mean_all().ctx("mean Q")?)?;
    let cotangent = (err * (2.0 / rows as f64))
        .and_then(|c| c.unsqueeze(D::Minus1))
        .ctx("∂L_Q/∂Q")?;
    let grads = weights.backward(&tape, &cotangent)?;
    Ok((loss, q_mean, grads))
}

/// The adjoint-matching loss and the KL estimate of one rollout.
pub struct AmTerms {
    /// L_AM + kl_penalty·D̂ as a tracked scalar (parameter gradients into v_θ only).
    pub loss: Tensor,
    /// L_AM.
    pub am_loss: f64,
    /// D̂ = mean_b Σ_k (2h/g_k²)‖v_θ − v_0‖² (parameters before the step).
    pub kl: f64,
}

/// L_AM over all K time points in one batched pass of K·B rows (spec §2.5): `theta` tracked,
/// `v0` detached, σ_k = g_k·`sigma_scale`; `kl_penalty` > 0 adds kl_penalty·D̂ with its gradient
/// (TRQAM's external-λ variant).
pub fn adjoint_matching(
    theta: &MlpWeights,
    v0: &MlpWeights,
    s: &Tensor,
    xs: &[Tensor],
    adjoints: &[Tensor],
    sigma_scale: f64,
    kl_penalty: f64,
) -> Result<AmTerms> {
    let steps = xs.len();
    ensure!(
        steps >= 1 && adjoints.len() == steps,
        "adjoint matching needs K states and K adjoints, got {} and {}",
        xs.len(),
        adjoints.len()
    );
    let b = s.dims2().ctx("adjoint matching: observations")?.0;
    let (dtype, dev) = (s.dtype(), s.device());
    let h = 1.0 / steps as f64;
    let (mut tau, mut two_over_sigma, mut sigma, mut kl_w) = (
        Vec::with_capacity(steps * b),
        Vec::with_capacity(steps * b),
        Vec::with_capacity(steps * b),
        Vec::with_capacity(steps * b),
    );
    for k in 0..steps {
        let g = memoryless_g(k, steps);
        let sg = g * sigma_scale;
        for _ in 0..b {
            tau.push(k as f64 * h);
            two_over_sigma.push(2.0 / sg);
            sigma.push(sg);
            kl_w.push(2.0 * h / (g * g));
        }
    }
    let col = |v: Vec<f64>| tensor_from_f64(v, (steps * b, 1), dtype, dev);
    let (tau, two_over_sigma, sigma, kl_w) =
        (col(tau)?, col(two_over_sigma)?, col(sigma)?, col(kl_w)?);
    let s_rep = Tensor::cat(&vec![s; steps], 0).ctx("repeating observations")?;
    let x = Tensor::cat(xs, 0).ctx("stacking rollout states")?;
    let adj = Tensor::cat(adjoints, 0).ctx("stacking adjoints")?;
    let vt = velocity(theta, &s_rep, &x, &tau)?;
    let vb = velocity(v0, &s_rep, &x, &tau)?;
    let diff = (vt - vb).ctx("v_θ − v_0")?;
    let am = diff
        .broadcast_mul(&two_over_sigma)
        .and_then(|r| r + adj.broadcast_mul(&sigma)?)
        .and_then(|r| r.sqr())
        .and_then(|r| r.sum_all())
        .and_then(|r| r / b as f64)
        .ctx("L_AM")?;
    let kl_t = diff
        .sqr()
        .and_then(|d| d.broadcast_mul(&kl_w))
        .and_then(|d| d.sum_all())
        .and_then(|d| d / b as f64)
        .ctx("D̂")?;
    let am_loss = scalar(&am)?;
    let kl = scalar(&kl_t)?;
    let loss = if kl_penalty > 0.0 {
        (am + (kl_t * kl_penalty)?).ctx("L_AM + λ·D̂")?
    } else {
        am
    };
    Ok(AmTerms { loss, am_loss, kl })
}

/// The adjoint-matching loss's values and v_θ's parameter gradients (spec §2.5).
pub struct AmGrads {
    /// L_AM.
    pub am_loss: f64,
    /// D̂ (parameters before the step).
    pub kl: f64,
    /// ∂(L_AM + kl_penalty·D̂)/∂θ, layer by layer.
    pub grads: Vec<LayerGrads>,
}

/// v_0(s, X_k, τ_k) at every rollout state, as one K·B-row pass: the reference side of L_AM.
pub fn reference_velocities(v0: &MlpWeights, s: &Tensor, xs: &[Tensor]) -> Result<Tensor> {
    let steps = xs.len();
    ensure!(steps >= 1, "no rollout states");
    let b = s.dims2().ctx("reference velocities: observations")?.0;
    let h = 1.0 / steps as f64;
    let taus: Vec<f64> = (0..steps)
        .flat_map(|k| std::iter::repeat_n(k as f64 * h, b))
        .collect();
    let tau = tensor_from_f64(taus, (steps * b, 1), s.dtype(), s.device())?;
    let s_rep = Tensor::cat(&vec![s; steps], 0).ctx("repeating observations")?;
    let x = Tensor::cat(xs, 0).ctx("stacking rollout states")?;
    velocity(v0, &s_rep, &x, &tau)
}

/// [`adjoint_matching`] with a hand-written gradient: v_θ's values at X_0..X_{K−2} are the
/// rollout's own (`roll.policy_passes`), one more taped pass gives X_{K−1}'s, v_0 runs once on
/// all K·B rows, and ∂L/∂v_θ = (2/B)·(2/σ_k)·r (+ kl_penalty·(2/B)·(2h/g_k²)·(v_θ − v_0)) with
/// r = 2(v_θ − v_0)/σ_k + σ_k·ã_k goes through [`MlpWeights::backward`] on the stacked record.
/// `theta` must be the detached weights the rollout ran on; `vb` is
/// [`reference_velocities`] of the rollout (computed by the caller, so it can overlap the
/// adjoint).
pub fn adjoint_matching_grads(
    theta: &MlpWeights,
    vb: &Tensor,
    s: &Tensor,
    roll: &Rollout,
    adjoints: &[Tensor],
    sigma_scale: f64,
    kl_penalty: f64,
) -> Result<AmGrads> {
    let steps = roll.xs.len();
    ensure!(
        steps >= 1 && adjoints.len() == steps && roll.policy_passes.len() + 1 == steps,
        "adjoint matching needs K states, K − 1 policy passes and K adjoints, got {}, {} and {}",
        steps,
        roll.policy_passes.len(),
        adjoints.len()
    );
    let b = s.dims2().ctx("adjoint matching: observations")?.0;
    let (dtype, dev) = (s.dtype(), s.device());
    let h = 1.0 / steps as f64;
    let rows_of = |f: &dyn Fn(usize) -> f64| -> Result<Tensor> {
        let v: Vec<f64> = (0..steps)
            .flat_map(|k| std::iter::repeat_n(f(k), b))
            .collect();
        tensor_from_f64(v, (steps * b, 1), dtype, dev)
    };
    let g = |k: usize| memoryless_g(k, steps);
    let two_over_sigma = rows_of(&|k| 2.0 / (g(k) * sigma_scale))?;
    let sigma = rows_of(&|k| g(k) * sigma_scale)?;
    let kl_w = rows_of(&|k| 2.0 * h / (g(k) * g(k)))?;
    let last_tau = time_column((steps - 1) as f64 * h, b, dtype, dev)?;
    let (v_last, tape_last) = velocity_taped(theta, s, &roll.xs[steps - 1], &last_tau)?;
    let mut outputs: Vec<&Tensor> = roll.policy_passes.iter().map(|(v, _)| v).collect();
    outputs.push(&v_last);
    let mut tapes: Vec<&Tape> = roll.policy_passes.iter().map(|(_, t)| t).collect();
    tapes.push(&tape_last);
    let vt = Tensor::cat(&outputs, 0).ctx("stacking v_θ")?;
    let tape = Tape::stack(&tapes)?;
    let adj = Tensor::cat(adjoints, 0).ctx("stacking adjoints")?;
    ensure!(
        vb.dims() == vt.dims(),
        "reference velocities of shape {:?} for v_θ of shape {:?}",
        vb.dims(),
        vt.dims()
    );
    let diff = (vt - vb).ctx("v_θ − v_0")?;
    let residual = diff
        .broadcast_mul(&two_over_sigma)
        .and_then(|r| r + adj.broadcast_mul(&sigma)?)
        .ctx("AM residual")?;
    let am_loss = scalar(&residual.sqr().and_then(|r| r.sum_all()).ctx("L_AM")?)? / b as f64;
    let weighted_sq = diff.sqr().and_then(|d| d.broadcast_mul(&kl_w)).ctx("D̂")?;
    let kl = scalar(&weighted_sq.sum_all().ctx("D̂")?)? / b as f64;
    let mut cotangent = residual
        .broadcast_mul(&two_over_sigma)
        .and_then(|c| c * (2.0 / b as f64))
        .ctx("∂L_AM/∂v_θ")?;
    if kl_penalty > 0.0 {
        cotangent = diff
            .broadcast_mul(&kl_w)
            .and_then(|d| d * (2.0 * kl_penalty / b as f64))
            .and_then(|d| d + cotangent)
            .ctx("∂(λ·D̂)/∂v_θ")?;
    }
    let grads = theta.backward(&tape, &cotangent)?;
    Ok(AmGrads { am_loss, kl, grads })
}

pub(crate) fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .ctx("reading a scalar")
}

// ---------------------------------------------------------------------------------------------
// The agent core
// ---------------------------------------------------------------------------------------------

/// How one update scales the adjoint-matching problem (the only thing QAM and TRQAM differ in).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AmScales {
    /// c in ã_K = −c·∇_a Q̄ (QAM: inv_temp; TRQAM: 1).
    pub adjoint: f64,
    /// σ_k = g_k·sigma (QAM: 1; TRQAM internal: 1/√(κλ); external: 1/√κ).
    pub sigma: f64,
    /// Weight of a differentiable D̂ term in v_θ's loss (TRQAM external: λ; otherwise 0).
    pub kl_penalty: f64,
}

/// ∇_a Q(s, a) of a critic the caller supplies instead of the learned one (tests, bandits):
/// given s [B, obs] and clipped actions [B, d], returns the gradient [B, d].
pub type FixedCritic<'a> = &'a (dyn Fn(&Tensor, &Tensor) -> Result<Tensor> + Sync);

/// The random numbers of one update, drawn before its halves run concurrently.
struct UpdateDraws {
    /// x₀ and t of L_BC's interpolant.
    bc_x0: Tensor,
    bc_t: Tensor,
    /// X_0 and the noise of the controlled rollout.
    x0: Tensor,
    noise: Tensor,
}

/// What the policy half of an update hands back: gradients of v_ψ (L_BC) and v_θ (L_AM) and
/// telemetry.
struct PolicyHalf {
    grads: GradStore,
    bc_value: f64,
    am_loss: f64,
    kl: f64,
    adjoint_norm: f64,
}

/// Result of [`AmCore::update`]: telemetry and the KL estimate (for TRQAM's dual step).
pub struct AmUpdate {
    pub metrics: Vec<Metric>,
    pub kl: f64,
}

/// Every network, target and optimizer of a QAM/TRQAM agent, and the shared update.
///
/// v_θ and v_0 start as copies of v_ψ (spec §4: v_θ initialized from v_ψ; the official code draws
/// v_θ independently, which makes the first updates fight a large v_θ − v_0 gap).
pub struct AmCore {
    config: AmConfig,
    critic_store: ParamStore,
    critic: Mlp,
    critic_target_store: ParamStore,
    critic_target: Mlp,
    bc_store: ParamStore,
    bc: FlowPolicy,
    v0_store: ParamStore,
    v0: FlowPolicy,
    policy_store: ParamStore,
    policy: FlowPolicy,
    adam_critic: Adam,
    adam_bc: Adam,
    adam_policy: Adam,
    /// Updates of [`AmCore::update`] (counts of the fixed-critic ones included).
    updates: u64,
    /// BC pretraining steps of [`AmCore::bc_step`].
    bc_updates: u64,
}

const FILES: [&str; 8] = [
    "critic",
    "critic_target",
    "bc_flow",
    "reference_flow",
    "policy_flow",
    "adam_critic",
    "adam_bc",
    "adam_policy",
];

impl AmCore {
    /// Seeded initialization: the critic ensemble, then v_ψ (copied into v_0 and v_θ).
    pub fn new(config: &AmConfig, rng: &mut RunRng) -> Result<AmCore> {
        config.validate()?;
        let mut critic_store = ParamStore::cpu_f32();
        let critic = Mlp::new_ensemble(
            &mut critic_store,
            "critic",
            &config.critic_config(),
            config.critics,
            rng,
        )?;
        let critic_target_store = critic_store.deep_copy()?;
        let critic_target = critic.bind(&critic_target_store)?;
        let mut bc_store = ParamStore::cpu_f32();
        let bc = FlowPolicy::new(&mut bc_store, "flow", &config.flow_config(), rng)?;
        let v0_store = bc_store.deep_copy()?;
        let v0 = bc.bind(&v0_store)?;
        let policy_store = bc_store.deep_copy()?;
        let policy = bc.bind(&policy_store)?;
        let adam = |s: &ParamStore| Adam::new(s, AdamConfig::default().with_lr(config.lr));
        Ok(AmCore {
            adam_critic: adam(&critic_store)?,
            adam_bc: adam(&bc_store)?,
            adam_policy: adam(&policy_store)?,
            config: config.clone(),
            critic_store,
            critic,
            critic_target_store,
            critic_target,
            bc_store,
            bc,
            v0_store,
            v0,
            policy_store,
            policy,
            updates: 0,
            bc_updates: 0,
        })
    }

    pub fn config(&self) -> &AmConfig {
        &self.config
    }

    /// v_θ, the fine-tuned policy that acts.
    pub fn policy(&self) -> &FlowPolicy {
        &self.policy
    }

    /// v_0, the Polyak target of v_ψ (the reference).
    pub fn reference(&self) -> &FlowPolicy {
        &self.v0
    }

    /// v_ψ, the BC flow.
    pub fn bc_policy(&self) -> &FlowPolicy {
        &self.bc
    }

    pub fn critic(&self) -> &Mlp {
        &self.critic
    }

    pub fn critic_target(&self) -> &Mlp {
        &self.critic_target
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn bc_updates(&self) -> u64 {
        self.bc_updates
    }

    /// Every parameter store: (file stem, store), targets included.
    pub fn stores(&self) -> [(&'static str, &ParamStore); 5] {
        [
            (FILES[0], &self.critic_store),
            (FILES[1], &self.critic_target_store),
            (FILES[2], &self.bc_store),
            (FILES[3], &self.v0_store),
            (FILES[4], &self.policy_store),
        ]
    }

    fn dtype(&self) -> DType {
        self.bc_store.dtype()
    }

    fn device(&self) -> Device {
        self.bc_store.device().clone()
    }

    fn tensor(&self, t: &Tensor) -> Result<Tensor> {
        t.to_dtype(self.dtype())
            .and_then(|t| t.to_device(&self.device()))
            .ctx("batch tensor")
    }

    fn check_batch(&self, batch: &Batch) -> Result<()> {
        let b = batch.len();
        let (o, a) = (self.config.obs_dim, self.config.act_dim);
        ensure!(b >= 1, "an update needs a non-empty batch");
        ensure!(
            batch.observations.dims() == [b, o]
                && batch.next_observations.dims() == [b, o]
                && batch.actions.dims() == [b, a]
                && batch.terminals.dims() == [b],
            "batch shapes: observations {:?}, next {:?}, actions {:?}, terminals {:?}, expected [{b}, {o}], [{b}, {a}], [{b}]",
            batch.observations.dims(),
            batch.next_observations.dims(),
            batch.actions.dims(),
            batch.terminals.dims()
        );
        Ok(())
    }

    /// Actions of v_θ's ODE sampler for N observations (row-major N × obs → N × d): x₀ ~ N(0, I)
    /// from `rng` when exploring, x₀ = 0 (the noise's mode, so a deterministic function of s, as
    /// the evaluation protocol requires) otherwise.
    pub fn act(
        &self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let (o, d) = (self.config.obs_dim, self.config.act_dim);
        ensure!(
            observations.len().is_multiple_of(o) && actions.len() * o == observations.len() * d,
            "{} observation values and {} action slots do not describe N × {o} → N × {d}",
            observations.len(),
            actions.len()
        );
        let n = observations.len() / o;
        if n == 0 {
            return Ok(());
        }
        let s = Tensor::from_slice(observations, (n, o), &self.device())
            .and_then(|s| s.to_dtype(self.dtype()))
            .ctx("observations")?;
        let x0 = if explore {
            normal(rng, (n, d), self.dtype(), &self.device())?
        } else {
            Tensor::zeros((n, d), self.dtype(), &self.device()).ctx("x₀ = 0")?
        };
        let a: Vec<f32> = self
            .policy
            .act(&s, &x0)?
            .to_dtype(DType::F32)
            .and_then(|a| a.flatten_all())
            .and_then(|a| a.to_vec1())
            .ctx("reading actions")?;
        actions.copy_from_slice(&a);
        Ok(())
    }

    /// Steps v_ψ, v_θ and (with `critic`) the critic with `grads`; returns how many groups
    /// skipped their step for a non-finite gradient.
    fn step(&mut self, mut grads: GradStore, critic: bool) -> Result<usize> {
        let clip = self.config.grad_clip;
        let mut skipped = 0;
        let mut groups: Vec<(&ParamStore, &mut Adam)> = vec![
            (&self.bc_store, &mut self.adam_bc),
            (&self.policy_store, &mut self.adam_policy),
        ];
        if critic {
            groups.insert(0, (&self.critic_store, &mut self.adam_critic));
        }
        for (store, adam) in groups {
            let norm = if clip > 0.0 {
                clip_grad_norm(&mut grads, store, clip)?
            } else {
                grad_norm(&grads, store)?
            };
            if norm.is_finite() {
                adam.step(&grads)?;
            } else {
                skipped += 1;
            }
        }
        Ok(skipped)
    }

    /// The TD loss Σ_e mean_b (Q_e(s,a) − y)² with y = r + γ(1 − terminal)·agg Q̄(s′, a′),
    /// a′ = clip(ODE of v_θ at s′ from `x0`); returns (loss, mean Q(s, a), the critic's
    /// gradients).
    fn critic_loss(&self, batch: &Batch, x0: &Tensor) -> Result<(f64, f64, GradStore)> {
        let c = &self.config;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        let r = self.tensor(&batch.rewards)?;
        let done = self.tensor(&batch.terminals)?;
        let s2 = self.tensor(&batch.next_observations)?;
        let a2 = sample_actions(&self.policy.net().detached(), &s2, x0, c.flow_steps)?;
        let (loss, q_mean, layer_grads) = td_loss_grads(
            &self.critic,
            &self.critic_target,
            TdInputs {
                s: &s,
                a: &a,
                r: &r,
                done: &done,
                s2: &s2,
                a2: &a2,
            },
            c.aggregate,
            c.rho,
            c.discount,
        )?;
        let mut grads = GradStore::default();
        self.critic.insert_grads(&mut grads, layer_grads)?;
        Ok((loss, q_mean, grads))
    }

    /// Steps 2–5 of an update (BC loss and its gradient, rollout, lean adjoint, adjoint matching
    /// with v_θ's gradient), independent of the critic's step 1.
    fn policy_half(
        &self,
        batch: &Batch,
        draws: &UpdateDraws,
        scales: AmScales,
        fixed: Option<FixedCritic<'_>>,
    ) -> Result<PolicyHalf> {
        let c = &self.config;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        // 2. BC
        let bc = bc_loss(&self.bc.net().weights(), &s, &a, &draws.bc_x0, &draws.bc_t)?;
        let bc_value = scalar(&bc)?;
        let mut grads = bc.backward().ctx("backward of L_BC")?;
        // 3. controlled rollout
        let (theta_d, v0_d) = (self.policy.net().detached(), self.v0.net().detached());
        let roll = controlled_rollout(&theta_d, &v0_d, &s, &draws.x0, &draws.noise, c.flow_steps)?;
        // 4. lean adjoint
        let grad = match fixed {
            None => critic_action_grad(&self.critic_target.detached(), &s, &roll.terminal)?.0,
            Some(f) => {
                let mask = roll
                    .terminal
                    .abs()
                    .and_then(|m| m.le(1.0))
                    .and_then(|m| m.to_dtype(self.dtype()))
                    .ctx("clip mask")?;
                f(&s, &clip_action(&roll.terminal)?)?
                    .mul(&mask)
                    .ctx("fixed critic gradient")?
            }
        };
        let a_k = (grad * (-scales.adjoint)).ctx("ã_K")?;
        let adjoint_norm = scalar(
            &a_k.sqr()
                .and_then(|t| t.sum(1))
                .and_then(|t| t.sqrt())
                .and_then(|t| t.mean_all())
                .ctx("|ã_K|")?,
        )?;
        // the adjoint and v_0 at the rollout states are independent: overlap them
        let (adjoints, vb) = std::thread::scope(|scope| {
            let vb = scope.spawn(|| reference_velocities(&v0_d, &s, &roll.xs));
            let adjoints = lean_adjoint(&v0_d, &s, &roll.xs, &a_k);
            let vb = vb
                .join()
                .unwrap_or_else(|_| Err(invalid("the reference pass panicked")));
            (adjoints, vb)
        });
        let (adjoints, vb) = (adjoints?, vb?);
        // 5. adjoint matching on v_θ, gradient by hand through the rollout's own passes
        let am = adjoint_matching_grads(
            &theta_d,
            &vb,
            &s,
            &roll,
            &adjoints,
            scales.sigma,
            scales.kl_penalty,
        )?;
        self.policy.net().insert_grads(&mut grads, am.grads)?;
        Ok(PolicyHalf {
            grads,
            bc_value,
            am_loss: am.am_loss,
            kl: am.kl,
            adjoint_norm,
        })
    }

    /// One L_BC step on v_ψ alone (BC pretraining, spec §4); call [`AmCore::sync_policy_from_bc`]
    /// when it is done.
    pub fn bc_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        self.check_batch(batch)?;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        let loss = bc_loss_sampled(&self.bc.net().weights(), &s, &a, rng)?;
        let value = scalar(&loss)?;
        let mut grads = loss.backward().ctx("backward of L_BC")?;
        let norm = if self.config.grad_clip > 0.0 {
            clip_grad_norm(&mut grads, &self.bc_store, self.config.grad_clip)?
        } else {
            grad_norm(&grads, &self.bc_store)?
        };
        if norm.is_finite() {
            self.adam_bc.step(&grads)?;
        }
        self.bc_updates += 1;
        Ok(vec![("train/bc_loss".to_string(), value)])
    }

    /// Sets the learning rate of all three optimizers (schedules; the moments are kept).
    pub fn set_lr(&mut self, lr: f64) -> Result<()> {
        self.adam_critic.set_lr(lr)?;
        self.adam_bc.set_lr(lr)?;
        self.adam_policy.set_lr(lr)
    }

    /// Copies v_ψ into v_θ and v_0 (after BC pretraining, spec §4) and clears v_θ's Adam moments.
    pub fn sync_policy_from_bc(&mut self) -> Result<()> {
        self.v0_store.copy_from(&self.bc_store)?;
        self.policy_store.copy_from(&self.bc_store)?;
        self.adam_policy = Adam::new(&self.policy_store, *self.adam_policy.config())?;
        Ok(())
    }

    /// One update (spec §2 steps 1–6, with the scaling of `scales`). With `fixed` the critic is
    /// not learned: ã_K comes from the given ∇_a Q, and the critic and Q̄ are left alone.
    ///
    /// The critic's TD step (1) and the policy's steps (2–5) touch disjoint parameters and read
    /// only parameters from before the update, so they run concurrently on the rayon pool; every
    /// random number is drawn first, in a fixed order, so the result does not depend on the
    /// scheduling (or on the number of threads).
    pub fn update(
        &mut self,
        batch: &Batch,
        rng: &mut RunRng,
        scales: AmScales,
        fixed: Option<FixedCritic<'_>>,
    ) -> Result<AmUpdate> {
        self.check_batch(batch)?;
        let c = self.config.clone();
        let (b, d) = (batch.len(), c.act_dim);
        let (dtype, dev) = (self.dtype(), self.device());
        let target_x0 = match fixed {
            None => Some(normal(rng, (b, d), dtype, &dev)?),
            Some(_) => None,
        };
        let draws = UpdateDraws {
            bc_x0: normal(rng, (b, d), dtype, &dev)?,
            bc_t: uniform(rng, 0.0, 1.0, (b, 1), dtype, &dev)?,
            x0: normal(rng, (b, d), dtype, &dev)?,
            noise: normal(
                rng,
                (c.flow_steps.saturating_sub(1).max(1), b, d),
                dtype,
                &dev,
            )?,
        };
        let this = &*self;
        let critic_half = || -> Result<Option<(GradStore, f64, f64)>> {
            let Some(x0) = &target_x0 else {
                return Ok(None);
            };
            let (value, q_mean, grads) = this.critic_loss(batch, x0)?;
            Ok(Some((grads, value, q_mean)))
        };
        let (critic, policy) = std::thread::scope(|scope| {
            let critic = scope.spawn(critic_half);
            let policy = this.policy_half(batch, &draws, scales, fixed);
            let critic = critic
                .join()
                .unwrap_or_else(|_| Err(invalid("the critic half of the update panicked")));
            (critic, policy)
        });
        let (critic, policy) = (critic?, policy?);
        // 6. three Adam steps, Polyak
        let mut grads = policy.grads;
        let (critic_value, q_mean) = match critic {
            Some((g, v, q)) => {
                grads.extend(g).ctx("merging the critic's gradients")?;
                (v, q)
            }
            None => (0.0, 0.0),
        };
        let skipped = self.step(grads, fixed.is_none())?;
        if fixed.is_none() {
            polyak_update(&self.critic_target_store, &self.critic_store, c.tau)?;
        }
        polyak_update(&self.v0_store, &self.bc_store, c.tau)?;
        self.updates += 1;
        let metrics = vec![
            ("train/critic_loss".to_string(), critic_value),
            ("train/bc_loss".to_string(), policy.bc_value),
            ("train/am_loss".to_string(), policy.am_loss),
            ("train/q_mean".to_string(), q_mean),
            ("train/adjoint_norm".to_string(), policy.adjoint_norm),
            ("train/path_kl".to_string(), policy.kl),
            ("train/nonfinite_grads".to_string(), skipped as f64),
        ];
        Ok(AmUpdate {
            metrics,
            kl: policy.kl,
        })
    }

    /// Writes every store and optimizer state, and `state` (the caller's scalars) with the
    /// algorithm's name and configuration as `state.json`, into `dir`.
    pub fn save(
        &self,
        dir: &Path,
        algorithm: &str,
        config_json: &str,
        mut state: serde_json::Map<String, Value>,
    ) -> Result<()> {
        state.insert("algorithm".into(), Value::from(algorithm));
        state.insert("config_json".into(), Value::from(config_json));
        if let Ok(readable) = serde_json::from_str::<Value>(config_json) {
            state.insert("config".into(), readable);
        }
        for (name, store) in self.stores() {
            store.save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
        }
        for (name, adam) in [
            (FILES[5], &self.adam_critic),
            (FILES[6], &self.adam_bc),
            (FILES[7], &self.adam_policy),
        ] {
            adam.save(&dir.join(format!("{name}.safetensors")))?;
        }
        state.insert("updates".into(), Value::from(self.updates));
        state.insert("bc_updates".into(), Value::from(self.bc_updates));
        let path = dir.join("state.json");
        let text = serde_json::to_string_pretty(&Value::Object(state))
            .map_err(|e| invalid(format!("serializing the agent state: {e}")))?;
        fs::write(&path, text).map_err(|source| LearnerError::Io { path, source })
    }

    /// Restores what [`AmCore::save`] wrote and returns the caller's f64 scalars named `scalars`
    /// (read and checked before any tensor is touched).
    /// The saved `algorithm` and `config_json` must equal `algorithm` and `config_json` (a
    /// checkpoint continues exactly the run that wrote it; the configuration is compared as its
    /// serialized text, so no float is re-parsed).
    pub fn load(
        &mut self,
        dir: &Path,
        algorithm: &str,
        config_json: &str,
        scalars: &[&str],
    ) -> Result<Vec<f64>> {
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
        let state = state
            .as_object()
            .cloned()
            .ok_or_else(|| bad("not a JSON object".into()))?;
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
        let count = |key: &str| {
            state
                .get(key)
                .and_then(Value::as_u64)
                .ok_or_else(|| bad(format!("`{key}` is missing or not a count")))
        };
        let (updates, bc_updates) = (count("updates")?, count("bc_updates")?);
        let values = scalars
            .iter()
            .map(|k| f64_from_json(&state, k).map_err(|e| bad(e.to_string())))
            .collect::<Result<Vec<f64>>>()?;
        for (name, store) in self.stores() {
            store.load(&dir.join(format!("{name}.safetensors")))?;
        }
        self.adam_critic
            .load(&dir.join(format!("{}.safetensors", FILES[5])))?;
        self.adam_bc
            .load(&dir.join(format!("{}.safetensors", FILES[6])))?;
        self.adam_policy
            .load(&dir.join(format!("{}.safetensors", FILES[7])))?;
        self.updates = updates;
        self.bc_updates = bc_updates;
        Ok(values)
    }
}

/// An f64 stored exactly in JSON (its bit pattern as a hex string next to the readable value).
pub(crate) fn f64_to_json(x: f64) -> Value {
    serde_json::json!({ "value": if x.is_finite() { Value::from(x) } else { Value::Null }, "bits": format!("{:016x}", x.to_bits()) })
}

pub(crate) fn f64_from_json(state: &serde_json::Map<String, Value>, key: &str) -> Result<f64> {
    let bits = state
        .get(key)
        .and_then(|v| v.get("bits"))
        .and_then(Value::as_str)
        .ok_or_else(|| invalid(format!("agent state lacks `{key}`")))?;
    u64::from_str_radix(bits, 16)
        .map(f64::from_bits)
        .map_err(|e| invalid(format!("agent state `{key}`: {e}")))
}
#[cfg(test)]
pub(crate) mod testkit {
    //! Test support: 2×2 Gaussian algebra and the one-state bandit of spec §7 (π_0 = N(μ_0, Σ_0)
    //! learned by BC, Q(a) = −½(a−m)ᵀP(a−m)).
    use candle_core::{DType, Device, Tensor};

    use crate::algo::Metric;
    use crate::algos::common::FixedCritic;
    use crate::error::Result;
    use crate::replay::Batch;
    use crate::rng::{normal, RunRng};

    pub type M2 = [[f64; 2]; 2];

    pub fn inv(a: &M2) -> M2 {
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        [
            [a[1][1] / det, -a[0][1] / det],
            [-a[1][0] / det, a[0][0] / det],
        ]
    }

    pub fn mv(a: &M2, v: [f64; 2]) -> [f64; 2] {
        [
            a[0][0] * v[0] + a[0][1] * v[1],
            a[1][0] * v[0] + a[1][1] * v[1],
        ]
    }

    pub fn add(a: &M2, b: &M2, cb: f64) -> M2 {
        let mut o = *a;
        for i in 0..2 {
            for j in 0..2 {
                o[i][j] += cb * b[i][j];
            }
        }
        o
    }

    /// The tilted Gaussian N(μ0, Σ0)·exp(c·Q): (mean, covariance).
    pub fn tilt(mu0: [f64; 2], sigma0: &M2, m: [f64; 2], p: &M2, c: f64) -> ([f64; 2], M2) {
        let s0i = inv(sigma0);
        let lam = add(&s0i, p, c);
        let cov = inv(&lam);
        let r0 = mv(&s0i, mu0);
        let r1 = mv(p, m);
        let mean = mv(&cov, [r0[0] + c * r1[0], r0[1] + c * r1[1]]);
        (mean, cov)
    }

    /// KL(N(μ1, Σ1) ‖ N(μ0, Σ0)) in 2-D.
    pub fn kl_gauss(mu1: [f64; 2], s1: &M2, mu0: [f64; 2], s0: &M2) -> f64 {
        let s0i = inv(s0);
        let tr = s0i[0][0] * s1[0][0]
            + s0i[0][1] * s1[1][0]
            + s0i[1][0] * s1[0][1]
            + s0i[1][1] * s1[1][1];
        let d = [mu0[0] - mu1[0], mu0[1] - mu1[1]];
        let q = d[0] * mv(&s0i, d)[0] + d[1] * mv(&s0i, d)[1];
        let det = |a: &M2| a[0][0] * a[1][1] - a[0][1] * a[1][0];
        0.5 * (tr - 2.0 + q + (det(s0) / det(s1)).ln())
    }

    /// Sample mean and covariance of rows of a [N, 2] tensor.
    pub fn moments(x: &Tensor) -> ([f64; 2], M2) {
        let v: Vec<f64> = x
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let n = v.len() / 2;
        let mut mean = [0.0; 2];
        for r in 0..n {
            mean[0] += v[2 * r] / n as f64;
            mean[1] += v[2 * r + 1] / n as f64;
        }
        let mut cov = [[0.0; 2]; 2];
        for r in 0..n {
            let d = [v[2 * r] - mean[0], v[2 * r + 1] - mean[1]];
            for i in 0..2 {
                for j in 0..2 {
                    cov[i][j] += d[i] * d[j] / n as f64;
                }
            }
        }
        (mean, cov)
    }

    /// A batch of the bandit: s = 0 (obs_dim 1), a ~ N(μ0, diag(sd0²)), r = 0, never terminal.
    pub fn batch(rng: &mut RunRng, b: usize, mu0: [f64; 2], sd0: [f64; 2]) -> Result<Batch> {
        let dev = Device::Cpu;
        let z = normal(rng, (b, 2), DType::F32, &dev)?;
        let scale = Tensor::new(&[sd0[0] as f32, sd0[1] as f32], &dev)?;
        let shift = Tensor::new(&[mu0[0] as f32, mu0[1] as f32], &dev)?;
        let a = z.broadcast_mul(&scale)?.broadcast_add(&shift)?;
        let zeros1 = Tensor::zeros((b, 1), DType::F32, &dev)?;
        let zeros = Tensor::zeros(b, DType::F32, &dev)?;
        Ok(Batch {
            observations: zeros1.clone(),
            actions: a,
            rewards: zeros.clone(),
            next_observations: zeros1,
            terminals: zeros.clone(),
            truncations: zeros,
        })
    }

    /// A random batch of the gyroscope's shapes (9-D observations, 2-D actions).
    pub fn random_batch(rng: &mut RunRng, b: usize) -> Result<Batch> {
        use crate::rng::uniform;
        let dev = Device::Cpu;
        let term: Vec<f32> = (0..b).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect();
        Ok(Batch {
            observations: normal(rng, (b, 9), DType::F32, &dev)?,
            actions: uniform(rng, -1.0, 1.0, (b, 2), DType::F32, &dev)?,
            rewards: normal(rng, b, DType::F32, &dev)?,
            next_observations: normal(rng, (b, 9), DType::F32, &dev)?,
            terminals: Tensor::from_vec(term, b, &dev)?,
            truncations: Tensor::zeros(b, DType::F32, &dev)?,
        })
    }

    /// Every parameter of every store as bits, in order.
    pub fn store_bits(core: &crate::algos::common::AmCore) -> Vec<(String, Vec<u32>)> {
        core.stores()
            .iter()
            .flat_map(|(file, store)| {
                store.snapshot().unwrap().into_iter().map(move |(n, t)| {
                    let bits = t
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect();
                    (format!("{file}/{n}"), bits)
                })
            })
            .collect()
    }

    /// Everything of an agent a resume check compares: (name, bits).
    pub type StateBits = Vec<(String, Vec<u32>)>;

    /// Save → load → continue against continuing without the round trip: `make(seed)` builds an
    /// agent, `state(agent)` returns everything comparable (parameters as bits, scalars).
    pub fn check_resume<A: crate::algo::Algorithm>(
        make: &dyn Fn(u64) -> A,
        state: &dyn Fn(&A) -> StateBits,
    ) {
        let mut a = make(1);
        let mut rng = crate::rng::seeded(7);
        let mut data = crate::rng::seeded(8);
        for _ in 0..3 {
            let b = random_batch(&mut data, 16).unwrap();
            a.update(&b, &mut rng).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        a.save(dir.path()).unwrap();
        let mut b = make(99);
        assert_ne!(state(&a), state(&b), "a fresh agent differs before loading");
        b.load(dir.path()).unwrap();
        assert_eq!(state(&a), state(&b), "state right after load");
        let (mut rng_b, mut data_b) = (rng.clone(), data.clone());
        for i in 0..3 {
            let ba = random_batch(&mut data, 16).unwrap();
            let bb = random_batch(&mut data_b, 16).unwrap();
            let ma = a.update(&ba, &mut rng).unwrap();
            let mb = b.update(&bb, &mut rng_b).unwrap();
            assert_eq!(ma, mb, "telemetry of continued update {i}");
        }
        assert_eq!(state(&a), state(&b), "state after continuing");
        let obs = vec![0.3f32; 4 * 9];
        let (mut xa, mut xb) = (vec![0.0f32; 8], vec![0.0f32; 8]);
        a.act(&obs, &mut xa, &mut rng, false).unwrap();
        b.act(&obs, &mut xb, &mut rng_b, false).unwrap();
        assert_eq!(xa, xb, "actions");
        // a round trip of the continued agent is exact too, and reports missing files
        let dir2 = tempfile::tempdir().unwrap();
        assert!(b.load(dir2.path()).is_err(), "loading an empty directory");
    }

    /// The bandit of the tilting checks: π_0 = N(MU0, diag(SD0²)), Q(a) = −½(a − M)ᵀP(a − M).
    pub const MU0: [f64; 2] = [-0.1, 0.1];
    pub const SD0: [f64; 2] = [0.4, 0.3];
    pub const M: [f64; 2] = [0.5, -0.4];
    pub const P: M2 = [[6.0, 2.0], [2.0, 10.0]];

    pub fn sigma0() -> M2 {
        [[SD0[0] * SD0[0], 0.0], [0.0, SD0[1] * SD0[1]]]
    }

    /// Assignments of a bandit agent: s ∈ R¹ (always 0), K steps, velocity nets `width`×2, a
    /// token critic (never used: the critic is fixed).
    pub fn bandit_assignments(k: usize, width: usize) -> Vec<String> {
        vec![
            "obs_dim=1".into(),
            format!("flow_steps={k}"),
            format!("hidden={width}x2"),
            "critic_hidden=8".into(),
            "critics=1".into(),
        ]
    }

    /// What the bandit checks drive: QAM and TRQAM alike.
    pub trait BanditAgent {
        fn bc(&mut self, b: &Batch, rng: &mut RunRng);
        fn lr(&mut self, lr: f64);
        fn sync(&mut self);
        fn tune(&mut self, b: &Batch, g: FixedCritic<'_>, rng: &mut RunRng) -> Vec<Metric>;
    }

    macro_rules! bandit_agent {
        ($t:ty) => {
            impl BanditAgent for $t {
                fn bc(&mut self, b: &Batch, rng: &mut RunRng) {
                    self.bc_step(b, rng).unwrap();
                }
                fn lr(&mut self, lr: f64) {
                    self.set_lr(lr).unwrap();
                }
                fn sync(&mut self) {
                    self.sync_policy_from_bc().unwrap();
                }
                fn tune(&mut self, b: &Batch, g: FixedCritic<'_>, rng: &mut RunRng) -> Vec<Metric> {
                    self.update_with_fixed_critic(b, g, rng).unwrap()
                }
            }
        };
    }
    bandit_agent!(crate::algos::Qam);
    bandit_agent!(crate::algos::Trqam);

    /// BC pretraining on π_0 with a linearly decaying learning rate, then v_θ, v_0 ← v_ψ.
    pub fn pretrain<A: BanditAgent>(a: &mut A, rng: &mut RunRng, steps: usize, b: usize, lr: f64) {
        for i in 0..steps {
            a.lr(lr * (1.0 - i as f64 / steps as f64) + 1e-6);
            let batch = batch(rng, b, MU0, SD0).unwrap();
            a.bc(&batch, rng);
        }
        a.sync();
    }

    /// Fine-tuning against the fixed quadratic critic; `decay` lowers the learning rate linearly
    /// to 0. Returns each update's telemetry.
    pub fn fine_tune<A: BanditAgent>(
        a: &mut A,
        rng: &mut RunRng,
        steps: usize,
        b: usize,
        lr: f64,
        decay: bool,
    ) -> Vec<Vec<Metric>> {
        let grad = quadratic_grad(M, P);
        (0..steps)
            .map(|i| {
                let f = if decay {
                    1.0 - i as f64 / steps as f64
                } else {
                    1.0
                };
                a.lr(lr * f + 1e-6);
                let batch = batch(rng, b, MU0, SD0).unwrap();
                a.tune(&batch, &grad, rng)
            })
            .collect()
    }

    /// Moments of the K-step ODE samples (unclipped) of a velocity net at s = 0.
    pub fn ode_moments(net: &crate::nn::Mlp, k: usize, n: usize, seed: u64) -> ([f64; 2], M2) {
        let dev = Device::Cpu;
        let s = Tensor::zeros((n, 1), DType::F32, &dev).unwrap();
        let x0 = normal(&mut crate::rng::seeded(seed), (n, 2), DType::F32, &dev).unwrap();
        moments(&crate::flow::ode_integrate(&net.detached(), &s, &x0, k).unwrap())
    }

    pub fn metric(m: &[Metric], key: &str) -> f64 {
        m.iter()
            .find(|(k, _)| k == key)
            .unwrap_or_else(|| panic!("no metric {key}"))
            .1
    }

    /// ∇_a Q for Q(a) = −½(a−m)ᵀP(a−m): −(a − m)P (P symmetric), rows [B, 2].
    pub fn quadratic_grad(m: [f64; 2], p: M2) -> impl Fn(&Tensor, &Tensor) -> Result<Tensor> {
        move |_s: &Tensor, a: &Tensor| {
            let dev = a.device();
            let pm =
                Tensor::new(&[[p[0][0], p[0][1]], [p[1][0], p[1][1]]], dev)?.to_dtype(a.dtype())?;
            let mt = Tensor::new(&[m[0], m[1]], dev)?.to_dtype(a.dtype())?;
            Ok(a.broadcast_sub(&mt)?.matmul(&pm)?.neg()?)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testkit::*;
    use super::*;
    use crate::rng::{seeded, uniform};

    fn vec_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn t64(v: Vec<f64>, shape: &[usize]) -> Tensor {
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let scale = 1.0f64.max(x.abs()).max(y.abs());
            assert!((x - y).abs() <= tol * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// An f64 flow on [s; x; τ] with `hidden` widths (empty: linear, v = x·W_x + s·W_s + τ·w + b).
    fn flow64(obs: usize, hidden: &[usize], ln: bool, seed: u64) -> (ParamStore, FlowPolicy) {
        let mut store = ParamStore::new(DType::F64, &Device::Cpu).unwrap();
        let cfg = FlowConfig {
            obs_dim: obs,
            act_dim: 2,
            hidden: hidden.to_vec(),
            layer_norm: ln,
            steps: 4,
            ..FlowConfig::default()
        };
        let p = FlowPolicy::new(&mut store, "v", &cfg, &mut seeded(seed)).unwrap();
        (store, p)
    }

    /// Sets a linear flow's weight [obs + 3, 2] and bias so that v(s, x, τ) = A x + w τ + b
    /// (column form; the layer computes x·W, so W_x = Aᵀ) and s has no effect.
    fn set_linear(store: &ParamStore, obs: usize, a: &M2, w: [f64; 2], b: [f64; 2]) {
        let mut wt = vec![0.0; (obs + 3) * 2];
        for i in 0..2 {
            for j in 0..2 {
                // row obs + i (input x_i), column j (output v_j): A[j][i]
                wt[(obs + i) * 2 + j] = a[j][i];
            }
        }
        wt[(obs + 2) * 2] = w[0];
        wt[(obs + 2) * 2 + 1] = w[1];
        store
            .get("v.0.weight")
            .unwrap()
            .set(&t64(wt, &[obs + 3, 2]))
            .unwrap();
        store
            .get("v.0.bias")
            .unwrap()
            .set(&t64(b.to_vec(), &[2]))
            .unwrap();
    }

    fn mm(a: &M2, b: &M2) -> M2 {
        let mut o = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
            }
        }
        o
    }

    fn tr(a: &M2) -> M2 {
        [[a[0][0], a[1][0]], [a[0][1], a[1][1]]]
    }

    /// Spec §7: for v_0(x, τ) = A x + c the lean adjoint has a closed form. J_k = 2A − I/(τ_k + h)
    /// for every x, so ã_k = Π_{j=k}^{K−1}(I + hJ_jᵀ)ã_K, and with A = V·diag(α)·V⁻¹ (not
    /// symmetric, so a transposition error shows) I + hJ_jᵀ = V⁻ᵀ·diag(j/(j+1) + 2hα)·Vᵀ, giving
    /// ã_k = V⁻ᵀ·diag(Π_j (j/(j+1) + 2hα_i))·Vᵀ·ã_K.
    #[test]
    fn lean_adjoint_matches_the_closed_form_for_a_linear_reference() {
        let v: M2 = [[1.0, 0.5], [-0.3, 1.0]];
        let alpha = [0.7, -1.3];
        let a = mm(&mm(&v, &[[alpha[0], 0.0], [0.0, alpha[1]]]), &inv(&v));
        assert!((a[0][1] - a[1][0]).abs() > 0.1, "A must not be symmetric");
        let (store, p) = flow64(3, &[], false, 1);
        set_linear(&store, 3, &a, [0.4, -0.2], [0.1, 0.3]);
        let steps = 8;
        let h = 1.0 / steps as f64;
        let b = 5;
        let mut rng = seeded(2);
        let s = normal(&mut rng, (b, 3), DType::F64, &Device::Cpu).unwrap();
        // the states do not matter for a linear field; random ones prove it
        let xs: Vec<Tensor> = (0..steps)
            .map(|_| normal(&mut rng, (b, 2), DType::F64, &Device::Cpu).unwrap())
            .collect();
        let a_k = normal(&mut rng, (b, 2), DType::F64, &Device::Cpu).unwrap();
        let adj = lean_adjoint(&p.net().detached(), &s, &xs, &a_k).unwrap();
        assert_eq!(adj.len(), steps);
        let terminal = vec_f64(&a_k);
        let closed = |k: usize, mat: &M2| -> Vec<f64> {
            // V⁻ᵀ diag(Π) Vᵀ for the eigen-decomposition of `mat`'s transpose partner
            let _ = mat;
            let prod: Vec<f64> = (0..2)
                .map(|i| {
                    (k..steps)
                        .map(|j| j as f64 / (j + 1) as f64 + 2.0 * h * alpha[i])
                        .product()
                })
                .collect();
            let m = mm(
                &mm(&tr(&inv(&v)), &[[prod[0], 0.0], [0.0, prod[1]]]),
                &tr(&v),
            );
            (0..b)
                .flat_map(|r| mv(&m, [terminal[2 * r], terminal[2 * r + 1]]))
                .collect()
        };
        for (k, ak) in adj.iter().enumerate() {
            close(&vec_f64(ak), &closed(k, &a), 1e-12, &format!("ã_{k}"));
        }
        // The check can fail: the product with A in place of Aᵀ is far off.
        let prod: Vec<f64> = (0..2)
            .map(|i| {
                (0..steps)
                    .map(|j| j as f64 / (j + 1) as f64 + 2.0 * h * alpha[i])
                    .product()
            })
            .collect();
        let wrong = mm(&mm(&v, &[[prod[0], 0.0], [0.0, prod[1]]]), &inv(&v));
        let w: Vec<f64> = (0..b)
            .flat_map(|r| mv(&wrong, [terminal[2 * r], terminal[2 * r + 1]]))
            .collect();
        let err = vec_f64(&adj[0])
            .iter()
            .zip(&w)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(err > 1e-3, "A vs Aᵀ must be distinguishable, diff {err}");
    }

    /// ⟨c, f(x)⟩ central differences in x for f: [B, 2] → [B, 2] or [B].
    fn fd<F: Fn(&Tensor) -> Tensor>(f: F, x: &Tensor, c: Option<&Tensor>) -> Vec<f64> {
        let xv = vec_f64(x);
        let eps = 1e-6;
        let obj = |v: Vec<f64>| -> f64 {
            let y = f(&t64(v, x.dims()));
            let y = match c {
                Some(c) => y.mul(c).unwrap(),
                None => y,
            };
            y.sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        (0..xv.len())
            .map(|i| {
                let mut p = xv.clone();
                p[i] += eps;
                let mut m = xv.clone();
                m[i] -= eps;
                (obj(p) - obj(m)) / (2.0 * eps)
            })
            .collect()
    }

    /// Spec §7 gradients: the adjoint's VJP through v_0, the whole K-step adjoint along a base
    /// trajectory, and ∇_a mean_e Q̄_e(s, clip a), each against central differences in f64.
    #[test]
    fn vjps_match_finite_differences() {
        let dev = Device::Cpu;
        for ln in [false, true] {
            let (store, p) = flow64(3, &[16, 16], ln, 3);
            let mut rng = seeded(4);
            for (name, var) in store.iter() {
                if name.contains("ln_") {
                    let n = normal(&mut rng, var.dims(), DType::F64, &dev).unwrap();
                    var.set(&(var.as_tensor() + (n * 0.3).unwrap()).unwrap())
                        .unwrap();
                }
            }
            let w = p.net().detached();
            let b = 4;
            let s = normal(&mut rng, (b, 3), DType::F64, &dev).unwrap();
            let x = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
            let a = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
            let t = 0.35;
            let got = vec_f64(&adjoint_vjp(&w, &s, &x, t, &a).unwrap());
            let f = |xx: &Tensor| {
                let col = time_column(t, b, DType::F64, &dev).unwrap();
                (velocity(&w, &s, xx, &col).unwrap() * 2.0)
                    .unwrap()
                    .sub(&(xx / t).unwrap())
                    .unwrap()
            };
            close(
                &got,
                &fd(f, &x, Some(&a)),
                1e-7,
                &format!("J(x)ᵀa (ln {ln})"),
            );

            // Along the base map Φ_k(x) = x + h(2v_0(x, τ_k + h) − x/(τ_k + h)) the lean adjoint
            // is the exact gradient of ⟨ã_K, Φ_{K−1}∘…∘Φ_0(x_0)⟩.
            let steps = 5;
            let h = 1.0 / steps as f64;
            let phi = |k: usize, xx: &Tensor| -> Tensor {
                let tk = k as f64 * h + h;
                let col = time_column(tk, b, DType::F64, &dev).unwrap();
                let drift = (velocity(&w, &s, xx, &col).unwrap() * 2.0)
                    .unwrap()
                    .sub(&(xx / tk).unwrap())
                    .unwrap();
                (xx + (drift * h).unwrap()).unwrap()
            };
            let mut xs = vec![x.clone()];
            for k in 0..steps - 1 {
                let next = phi(k, xs.last().unwrap());
                xs.push(next);
            }
            let adj = lean_adjoint(&w, &s, &xs, &a).unwrap();
            let chain = |x0: &Tensor| {
                let mut y = x0.clone();
                for k in 0..steps {
                    y = phi(k, &y);
                }
                y
            };
            close(
                &vec_f64(&adj[0]),
                &fd(chain, &x, Some(&a)),
                1e-7,
                &format!("ã_0 along the base map (ln {ln})"),
            );
        }

        // The critic's action gradient, an ensemble of 3 with LayerNorm; the clip zeroes the
        // gradient of out-of-range components.
        let mut store = ParamStore::new(DType::F64, &dev).unwrap();
        let mut rng = seeded(5);
        let q = Mlp::new_ensemble(
            &mut store,
            "q",
            &MlpConfig::new(5, &[16, 16], 1).with_layer_norm(true),
            3,
            &mut rng,
        )
        .unwrap();
        let s = normal(&mut rng, (4, 3), DType::F64, &dev).unwrap();
        let x = t64(vec![0.3, -0.5, 1.3, 0.2, -0.9, -1.7, 0.05, 0.95], &[4, 2]);
        let w = q.detached();
        let (g, value) = critic_action_grad(&w, &s, &x).unwrap();
        let f = |xx: &Tensor| {
            let a = xx.clamp(-1.0, 1.0).unwrap();
            w.forward_cat(&[&s, &a]).unwrap().mean(0).unwrap()
        };
        let expect = fd(f, &x, None);
        close(&vec_f64(&g), &expect, 1e-7, "∇_a mean_e Q_e(s, clip a)");
        let gv = vec_f64(&g);
        assert!(
            gv[2] == 0.0 && gv[5] == 0.0 && gv[0] != 0.0,
            "clip mask: {gv:?}"
        );
        close(
            &vec_f64(&value),
            &vec_f64(&f(&x).squeeze(1).unwrap()),
            1e-12,
            "mean Q",
        );
    }

    /// Spec §7 KL, per sample: D̂ equals Σ_k KL(N(m_θ, g_k²hI) ‖ N(m_0, g_k²hI)) of the
    /// discretized transitions out of the visited X_k (means computed in full, x/(τ+h) terms
    /// included), averaged over the batch; L_AM equals its definition row by row.
    #[test]
    fn kl_estimate_is_the_gaussian_transition_kl() {
        let dev = Device::Cpu;
        let (_s1, theta) = flow64(1, &[16], false, 6);
        let (_s2, v0) = flow64(1, &[16], false, 7);
        let (tw, vw) = (theta.net().detached(), v0.net().detached());
        let steps = 6;
        let b = 7;
        let h = 1.0 / steps as f64;
        let mut rng = seeded(8);
        let s = normal(&mut rng, (b, 1), DType::F64, &dev).unwrap();
        let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
        let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
        let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
        let adj: Vec<Tensor> = (0..steps)
            .map(|_| normal(&mut rng, (b, 2), DType::F64, &dev).unwrap())
            .collect();
        let sigma_scale = 0.7;
        let terms = adjoint_matching(&tw, &vw, &s, &roll.xs, &adj, sigma_scale, 0.0).unwrap();
        let (mut kl, mut am) = (0.0, 0.0);
        for (k, (x, a_k)) in roll.xs.iter().zip(&adj).enumerate() {
            let tau = k as f64 * h;
            let col = time_column(tau, b, DType::F64, &dev).unwrap();
            let mean = |w: &MlpWeights| {
                let v = velocity(w, &s, x, &col).unwrap();
                let drift = (v * 2.0).unwrap().sub(&(x / (tau + h)).unwrap()).unwrap();
                vec_f64(&(x + (drift * h).unwrap()).unwrap())
            };
            let (mt, m0) = (mean(&tw), mean(&vw));
            let g2h = memoryless_g(k, steps).powi(2) * h;
            let vt = vec_f64(&velocity(&tw, &s, x, &col).unwrap());
            let vb = vec_f64(&velocity(&vw, &s, x, &col).unwrap());
            let ak = vec_f64(a_k);
            let sig = memoryless_g(k, steps) * sigma_scale;
            for i in 0..2 * b {
                kl += (mt[i] - m0[i]).powi(2) / (2.0 * g2h) / b as f64;
                am += (2.0 * (vt[i] - vb[i]) / sig + sig * ak[i]).powi(2) / b as f64;
            }
        }
        assert!(kl > 1e-3, "the two fields must differ");
        assert!(
            (terms.kl - kl).abs() <= 1e-10 * kl,
            "D̂ {} vs Gaussian KL {kl}",
            terms.kl
        );
        assert!(
            (terms.am_loss - am).abs() <= 1e-10 * am,
            "L_AM {} vs {am}",
            terms.am_loss
        );
        // with the penalty the loss is L_AM + λ·D̂
        let pen = adjoint_matching(&tw, &vw, &s, &roll.xs, &adj, sigma_scale, 2.5).unwrap();
        let l = pen.loss.to_scalar::<f64>().unwrap();
        assert!((l - (am + 2.5 * kl)).abs() <= 1e-10 * l);
    }

    /// Spec §7 KL, in expectation: with affine v_θ and v_0 every X_k of the controlled rollout is
    /// Gaussian with a mean and covariance propagated exactly
    /// (m_{k+1} = M_k m_k + 2h(w_θτ_k + b_θ), C_{k+1} = M_k C_k M_kᵀ + g_k²h I,
    /// M_k = k/(k+1)·I + 2hA_θ), so E[D̂] = Σ_k (2h/g_k²)(‖D m_k + e_k‖² + tr(D C_k Dᵀ)) with
    /// D = A_θ − A_0, e_k = (w_θ − w_0)τ_k + b_θ − b_0. The batch mean of D̂, the covariance of
    /// X_{K−1} (the noise scale) and the mean of X_K (the deterministic base step) match it.
    #[test]
    fn rollout_and_kl_match_the_gaussian_propagation_for_affine_fields() {
        let dev = Device::Cpu;
        let (st, theta) = flow64(1, &[], false, 9);
        let (s0, v0) = flow64(1, &[], false, 10);
        let at: M2 = [[-0.4, 0.3], [0.1, 0.2]];
        let a0: M2 = [[-0.1, 0.0], [0.2, -0.3]];
        let (wt, bt) = ([0.5, -0.3], [0.2, 0.1]);
        let (w0, b0) = ([0.1, 0.2], [-0.1, 0.3]);
        set_linear(&st, 1, &at, wt, bt);
        set_linear(&s0, 1, &a0, w0, b0);
        let steps = 5;
        let h = 1.0 / steps as f64;
        let b = 40_000;
        let mut rng = seeded(11);
        let s = uniform(&mut rng, -1.0, 1.0, (b, 1), DType::F64, &dev).unwrap();
        let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
        let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
        let (tw, vw) = (theta.net().detached(), v0.net().detached());
        let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
        let zeros: Vec<Tensor> = roll.xs.iter().map(|x| x.zeros_like().unwrap()).collect();
        let kl_mc = adjoint_matching(&tw, &vw, &s, &roll.xs, &zeros, 1.0, 0.0)
            .unwrap()
            .kl;
        let d = add(&at, &a0, -1.0);
        let (mut m, mut c) = ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]);
        let mut kl = 0.0;
        for k in 0..steps {
            let tau = k as f64 * h;
            let g2 = memoryless_g(k, steps).powi(2);
            let e = [
                (wt[0] - w0[0]) * tau + bt[0] - b0[0],
                (wt[1] - w0[1]) * tau + bt[1] - b0[1],
            ];
            let dm = mv(&d, m);
            let r = [dm[0] + e[0], dm[1] + e[1]];
            let dcd = mm(&mm(&d, &c), &tr(&d));
            kl += 2.0 * h / g2 * (r[0] * r[0] + r[1] * r[1] + dcd[0][0] + dcd[1][1]);
            if k + 1 < steps {
                let mk = add(
                    &[
                        [k as f64 / (k + 1) as f64, 0.0],
                        [0.0, k as f64 / (k + 1) as f64],
                    ],
                    &at,
                    2.0 * h,
                );
                let mm_ = mv(&mk, m);
                m = [
                    mm_[0] + 2.0 * h * (wt[0] * tau + bt[0]),
                    mm_[1] + 2.0 * h * (wt[1] * tau + bt[1]),
                ];
                c = add(
                    &mm(&mm(&mk, &c), &tr(&mk)),
                    &[[1.0, 0.0], [0.0, 1.0]],
                    g2 * h,
                );
            }
        }
        assert!(
            (kl_mc / kl - 1.0).abs() < 0.02,
            "MC D̂ {kl_mc} vs closed form {kl}"
        );
        let (mx, cx) = moments(&roll.xs[steps - 1]);
        for i in 0..2 {
            assert!(
                (mx[i] - m[i]).abs() < 0.02,
                "mean of X_(K−1) {mx:?} vs {m:?}"
            );
            for j in 0..2 {
                assert!(
                    (cx[i][j] - c[i][j]).abs() < 0.03 * c[i][i].max(c[j][j]),
                    "cov {cx:?} vs {c:?}"
                );
            }
        }
        let tau = (steps - 1) as f64 * h;
        let mk = add(&[[1.0, 0.0], [0.0, 1.0]], &a0, h);
        let mt = mv(&mk, m);
        let mt = [
            mt[0] + h * (w0[0] * tau + b0[0]),
            mt[1] + h * (w0[1] * tau + b0[1]),
        ];
        let (mterm, _) = moments(&roll.terminal);
        for i in 0..2 {
            assert!(
                (mterm[i] - mt[i]).abs() < 0.02,
                "mean of X_K {mterm:?} vs {mt:?}"
            );
        }
    }

    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
    #[serde(default)]
    struct Outer {
        #[serde(flatten)]
        am: AmConfig,
        extra: f64,
    }

    #[test]
    fn key_value_configuration() {
        let mut c = Outer::default();
        set_config_field(&mut c, "lr", "1e-3").unwrap();
        set_config_field(&mut c, "hidden", "64x2").unwrap();
        set_config_field(&mut c, "critic_hidden", "32,16").unwrap();
        set_config_field(&mut c, "aggregate", "min").unwrap();
        set_config_field(&mut c, "critic_layer_norm", "false").unwrap();
        set_config_field(&mut c, "flow_steps", "4").unwrap();
        set_config_field(&mut c, "extra", "2").unwrap();
        apply_assignments(&mut c, ["rho = 0.25", "activation=relu"]).unwrap();
        assert_eq!(c.am.lr, 1e-3);
        assert_eq!(c.am.hidden, vec![64, 64]);
        assert_eq!(c.am.critic_hidden, vec![32, 16]);
        assert_eq!(c.am.aggregate, Aggregate::Min);
        assert!(!c.am.critic_layer_norm);
        assert_eq!((c.am.flow_steps, c.extra, c.am.rho), (4, 2.0, 0.25));
        assert_eq!(c.am.activation, Activation::Relu);
        let e = set_config_field(&mut c, "lrr", "1")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown configuration key `lrr`") && e.contains("lr,"),
            "{e}"
        );
        for (k, v) in [
            ("lr", "fast"),
            ("flow_steps", "2.5"),
            ("flow_steps", "-1"),
            ("aggregate", "max"),
            ("critic_layer_norm", "yes"),
            ("hidden", "64xq"),
            ("lr", "nan"),
        ] {
            let before = c.clone();
            let e = set_config_field(&mut c, k, v).unwrap_err().to_string();
            assert!(e.contains(k) && e.contains(v), "{k}={v}: {e}");
            assert_eq!(
                c, before,
                "a failed assignment leaves the configuration alone"
            );
        }
        assert!(apply_assignments(&mut c, ["lr"]).is_err());
        let j = serde_json::to_string(&c).unwrap();
        assert_eq!(config_from_json::<Outer>(&j).unwrap(), c);
        assert!(config_from_json::<Outer>(r#"{"lr": 0.1, "bogus": 1}"#).is_err());
        assert_eq!(
            config_from_json::<Outer>(r#"{"lr": 0.5}"#).unwrap().am.lr,
            0.5
        );
    }

    /// The hand-written TD gradient equals candle's autograd of [`td_loss`] for an ensemble
    /// with LayerNorm under every aggregation; the values agree too.
    #[test]
    fn hand_written_td_gradient_equals_autograd() {
        let dev = Device::Cpu;
        let mut rng = seeded(31);
        let mut store = ParamStore::new(DType::F64, &dev).unwrap();
        let cfg = MlpConfig::new(5, &[12, 10], 1).with_layer_norm(true);
        let critic = Mlp::new_ensemble(&mut store, "q", &cfg, 3, &mut rng).unwrap();
        let target_store = store.deep_copy().unwrap();
        let target = critic.bind(&target_store).unwrap();
        for (_, v) in target_store.iter() {
            let n = normal(&mut rng, v.dims(), DType::F64, &dev).unwrap();
            v.set(&(v.as_tensor() + (n * 0.1).unwrap()).unwrap())
                .unwrap();
        }
        let b = 7;
        let t = |shape: &[usize], rng: &mut RunRng| {
            normal(rng, shape.to_vec(), DType::F64, &dev).unwrap()
        };
        let (s, a, r, s2, a2) = (
            t(&[b, 3], &mut rng),
            t(&[b, 2], &mut rng),
            t(&[b], &mut rng),
            t(&[b, 3], &mut rng),
            t(&[b, 2], &mut rng),
        );
        let done = t64(vec![0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0], &[b]);
        for how in [Aggregate::MeanStd, Aggregate::Min, Aggregate::Mean] {
            let inputs = || TdInputs {
                s: &s,
                a: &a,
                r: &r,
                done: &done,
                s2: &s2,
                a2: &a2,
            };
            let (loss, q_ref) = td_loss(&critic, &target, inputs(), how, 0.5, 0.9).unwrap();
            let auto = loss.backward().unwrap();
            let (value, q_mean, lg) =
                td_loss_grads(&critic, &target, inputs(), how, 0.5, 0.9).unwrap();
            let reference = scalar(&loss).unwrap();
            assert!(
                (value - reference).abs() <= 1e-12 * reference,
                "{how:?}: L_Q"
            );
            assert!((q_mean - q_ref).abs() <= 1e-12 * q_ref.abs().max(1.0));
            let mut grads = GradStore::default();
            critic.insert_grads(&mut grads, lg).unwrap();
            for (name, var) in store.iter() {
                let x = vec_f64(auto.get(var.as_tensor()).unwrap());
                let o = vec_f64(grads.get(var.as_tensor()).unwrap());
                assert!(x.iter().any(|g| g.abs() > 1e-8), "{name}: zero gradient");
                close(&o, &x, 1e-10, &format!("{how:?}: ∂L_Q/∂{name}"));
            }
        }
    }

    /// The hand-written adjoint-matching gradient (rollout passes reused, v_θ's parameter
    /// backward by hand) equals candle's autograd of the reference [`adjoint_matching`] loss,
    /// with and without the external-λ penalty and with LayerNorm; the values agree too.
    #[test]
    fn hand_written_adjoint_matching_gradient_equals_autograd() {
        let dev = Device::Cpu;
        for (ln, penalty) in [(false, 0.0), (false, 2.5), (true, 0.0), (true, 1.5)] {
            let (theta_store, theta) = flow64(3, &[16, 12], ln, 21);
            let (_s2, v0) = flow64(3, &[16, 12], ln, 22);
            let (tw, vw) = (theta.net().detached(), v0.net().detached());
            let (steps, b) = (5, 6);
            let mut rng = seeded(23);
            let s = normal(&mut rng, (b, 3), DType::F64, &dev).unwrap();
            let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
            let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
            let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
            let adj: Vec<Tensor> = (0..steps)
                .map(|_| normal(&mut rng, (b, 2), DType::F64, &dev).unwrap())
                .collect();
            let reference = adjoint_matching(
                &theta.net().weights(),
                &vw,
                &s,
                &roll.xs,
                &adj,
                0.8,
                penalty,
            )
            .unwrap();
            let auto = reference.loss.backward().unwrap();
            let vb = reference_velocities(&vw, &s, &roll.xs).unwrap();
            let ours = adjoint_matching_grads(&tw, &vb, &s, &roll, &adj, 0.8, penalty).unwrap();
            assert!((ours.am_loss - reference.am_loss).abs() <= 1e-12 * reference.am_loss);
            assert!((ours.kl - reference.kl).abs() <= 1e-12 * reference.kl.max(1e-300));
            let mut grads = GradStore::default();
            theta.net().insert_grads(&mut grads, ours.grads).unwrap();
            for (name, var) in theta_store.iter() {
                let a = vec_f64(auto.get(var.as_tensor()).unwrap());
                let o = vec_f64(grads.get(var.as_tensor()).unwrap());
                assert!(a.iter().any(|g| g.abs() > 1e-6), "{name}: gradient is zero");
                close(&o, &a, 1e-10, &format!("∂L/∂{name} (ln {ln}, λ {penalty})"));
            }
        }
    }

    /// Where an update's time goes, phase by phase, at the default 256×3 / E = 2 / B = 256 / K = 10
    /// (run with `RAYON_NUM_THREADS=1 cargo test --release -p gyro-learner phase_profile --
    /// --ignored --nocapture`; with more threads the two halves overlap inside `update`).
    #[test]
    #[ignore]
    fn phase_profile() {
        use std::time::Instant;
        let mut rng = seeded(3);
        let config = AmConfig::default();
        let mut core = AmCore::new(&config, &mut rng).unwrap();
        let batch = random_batch(&mut rng, 256).unwrap();
        let scales = AmScales {
            adjoint: 1.0,
            sigma: 1.0,
            kl_penalty: 0.0,
        };
        let reps = 10;
        let mut totals: Vec<(&'static str, f64)> = Vec::new();
        fn add(totals: &mut Vec<(&'static str, f64)>, name: &'static str, t: Instant) {
            let ms = t.elapsed().as_secs_f64() * 1e3;
            match totals.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => *v += ms,
                None => totals.push((name, ms)),
            }
        }
        for rep in 0..reps + 2 {
            let (b, d) = (256, 2);
            let dev = Device::Cpu;
            let x0c = normal(&mut rng, (b, d), DType::F32, &dev).unwrap();
            let draws = UpdateDraws {
                bc_x0: normal(&mut rng, (b, d), DType::F32, &dev).unwrap(),
                bc_t: uniform(&mut rng, 0.0, 1.0, (b, 1), DType::F32, &dev).unwrap(),
                x0: normal(&mut rng, (b, d), DType::F32, &dev).unwrap(),
                noise: normal(&mut rng, (9, b, d), DType::F32, &dev).unwrap(),
            };
            let t = Instant::now();
            let (_, _, gc) = core.critic_loss(&batch, &x0c).unwrap();
            add(&mut totals, "critic: target sampling + TD + backward", t);
            let s = core.tensor(&batch.observations).unwrap();
            let (theta_d, v0_d) = (core.policy.net().detached(), core.v0.net().detached());
            let t = Instant::now();
            let roll =
                controlled_rollout(&theta_d, &v0_d, &s, &draws.x0, &draws.noise, 10).unwrap();
            add(&mut totals, "policy: controlled rollout (taped)", t);
            let t = Instant::now();
            let grad = critic_action_grad(&core.critic_target.detached(), &s, &roll.terminal)
                .unwrap()
                .0;
            add(&mut totals, "policy: critic action gradient", t);
            let t = Instant::now();
            let adjoints = lean_adjoint(&v0_d, &s, &roll.xs, &(grad * -1.0).unwrap()).unwrap();
            add(&mut totals, "policy: lean adjoint (K VJPs)", t);
            let t = Instant::now();
            let vb = reference_velocities(&v0_d, &s, &roll.xs).unwrap();
            adjoint_matching_grads(&theta_d, &vb, &s, &roll, &adjoints, 1.0, 0.0).unwrap();
            add(&mut totals, "policy: adjoint matching + hand backward", t);
            let t = Instant::now();
            let mut half = core.policy_half(&batch, &draws, scales, None).unwrap();
            add(&mut totals, "policy half (all of the above + BC)", t);
            let t = Instant::now();
            half.grads.extend(gc).unwrap();
            core.step(half.grads, true).unwrap();
            polyak_update(&core.critic_target_store, &core.critic_store, 0.005).unwrap();
            polyak_update(&core.v0_store, &core.bc_store, 0.005).unwrap();
            add(&mut totals, "clip + Adam (3 groups) + Polyak", t);
            let t = Instant::now();
            core.update(&batch, &mut rng, scales, None).unwrap();
            add(&mut totals, "whole update (halves concurrent)", t);
            if rep < 2 {
                totals.clear();
            }
        }
        for (n, v) in &totals {
            eprintln!("{n:<44} {:8.2} ms", v / reps as f64);
        }
    }
}
