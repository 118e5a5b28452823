//! The tanh-Gaussian policy (SAC, ParPI, ParPI's behaviour model) and its stable log-density:
//! log π(a|s) = Σ_i [log N(u_i; μ_i, σ_i) − 2(log 2 − u_i − softplus(−2u_i))] for a = tanh u.
//!
//! Anchored ([`TanhGaussian::with_anchor`]), the mean is μ(s) = m(s) − m(s₀) with m the network's
//! mean head and s₀ the equilibrium of s (the features a state at rest on its target has,
//! [`crate::features::ERRORS_EQUILIBRIUM`]), so that tanh μ(s₀) = 0 exactly: the policy's
//! steady state sits on the target instead of wherever the network's output crosses zero.

use candle_core::{Device, Tensor, D};

use crate::error::{Context, Result};
use crate::export::{Head, Network, PolicyGraph};
use crate::nn::{Activation, Mlp, MlpConfig, MlpWeights};
use crate::ops::softplus;
use crate::params::ParamStore;
use crate::rng::RunRng;

const LN_2: f64 = std::f64::consts::LN_2;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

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
    anchor: Option<Anchor>,
}

/// The map s ↦ s₀ = s ⊙ keep + fixed that sets the equilibrium's features.
struct Anchor {
    /// (feature index, value) pairs, as exported.
    features: Vec<(usize, f32)>,
    /// `[1, obs_dim]`: 0 at the fixed features, 1 elsewhere.
    keep: Tensor,
    /// `[1, obs_dim]`: the fixed values, 0 elsewhere.
    fixed: Tensor,
}

impl Anchor {
    fn new(obs_dim: usize, features: &[(usize, f32)]) -> Result<Anchor> {
        crate::features::check_anchor(obs_dim, features)?;
        let (keep, fixed) = crate::features::anchor_masks(obs_dim, features);
        let row = |v: Vec<f32>| Tensor::from_vec(v, (1, obs_dim), &Device::Cpu).ctx("anchor");
        Ok(Anchor {
            features: features.to_vec(),
            keep: row(keep)?,
            fixed: row(fixed)?,
        })
    }

    /// s₀ for every row of `s` `[B, obs_dim]`, in its dtype.
    fn equilibrium(&self, s: &Tensor) -> Result<Tensor> {
        let (keep, fixed) = (
            self.keep.to_dtype(s.dtype()).ctx("keep")?,
            self.fixed.to_dtype(s.dtype()).ctx("fixed")?,
        );
        s.broadcast_mul(&keep)
            .and_then(|t| t.broadcast_add(&fixed))
            .ctx("s₀ = s ⊙ keep + fixed")
    }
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
            anchor: None,
        })
    }

    /// The policy anchored at the equilibrium `features` fix (module documentation).
    pub fn with_anchor(mut self, features: &[(usize, f32)]) -> Result<TanhGaussian> {
        self.anchor = Some(Anchor::new(self.mlp.detached().input_dim(), features)?);
        Ok(self)
    }

    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// (μ, log σ), each `[B, d]`, from weights `w` (tracked or detached).
    pub fn dist(&self, w: &MlpWeights, s: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = self.act_dim;
        let (out, mu) = match &self.anchor {
            None => {
                let out = w.forward(s)?;
                let mu = out.narrow(1, 0, d).ctx("μ")?;
                (out, mu)
            }
            Some(anchor) => {
                // One pass over [s; s₀]: one product per layer, as many rows as two passes.
                let rows = s.dim(0).ctx("rows")?;
                let both = Tensor::cat(&[s, &anchor.equilibrium(s)?], 0).ctx("[s; s₀]")?;
                let out_both = w.forward(&both)?;
                let out = out_both.narrow(0, 0, rows).ctx("m(s)")?;
                let mu = out
                    .narrow(1, 0, d)
                    .and_then(|m| m - out_both.narrow(0, rows, rows)?.narrow(1, 0, d)?)
                    .ctx("μ = m(s) − m(s₀)")?;
                (out, mu)
            }
        };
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

    /// The deterministic action tanh μ for export.
    pub fn exported_graph(&self) -> Result<PolicyGraph> {
        Ok(PolicyGraph::Mlp {
            net: Network::from_weights(&self.mlp.detached())?,
            head: Head::TanhOfMean,
            anchor: self.anchor.as_ref().map(|a| a.features.clone()),
        })
    }
}
