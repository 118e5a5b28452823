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

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{ensure, Context, Result};
use crate::flow::{time_column, velocity, velocity_taped, velocity_vjp, FlowConfig};
use crate::nn::{Activation, Aggregate, LayerGrads, MlpConfig, MlpWeights, Tape};
use crate::optim::AdamConfig;
use crate::rng::tensor_from_f64;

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

    /// One QAM/TRQAM update in GFLOP (spec §8): next-action ODE K·B, BC fit 3B, rollout
    /// (K−1)·B + B, adjoint VJPs 2K·B, AM loss with parameter gradients 3K·B and v_0 forward K·B
    /// rows of v; target critic E·B, critic fit 3E·B, terminal ∇_a Q̄ 2E·B rows of Q.
    pub fn update_gflop(&self, batch: usize) -> f64 {
        let fv = row_flops(self.obs_dim + self.act_dim + 1, &self.hidden, self.act_dim);
        let fq = row_flops(self.obs_dim + self.act_dim, &self.critic_hidden, 1);
        let (b, k, e) = (batch as f64, self.flow_steps as f64, self.critics as f64);
        ((k * b + 3.0 * b + (k - 1.0) * b + b + 2.0 * k * b + 3.0 * k * b + k * b) * fv
            + (e * b + 3.0 * e * b + 2.0 * e * b) * fq)
            / 1e9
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
        check_unit("discount", self.discount)?;
        check_unit("tau", self.tau)?;
        AdamConfig::default().with_lr(self.lr).validate()?;
        ensure!(
            self.grad_clip.is_finite() && self.grad_clip >= 0.0,
            "grad_clip must be ≥ 0 (0 = off), got {}",
            self.grad_clip
        );
        Ok(())
    }
}

mod core;
pub use self::core::*;

use super::kit::*;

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
