//! Twin critics Q_1, Q_2 on [s; a] (an ensemble of two MLPs) with Polyak targets: SAC, TD3,
//! ParPI and TD3+BC.

use candle_core::{DType, Device, Tensor};

use crate::error::{Context, Result};
use crate::nn::{Activation, Mlp, MlpConfig};
use crate::optim::polyak_update;
use crate::params::ParamStore;
use crate::rng::RunRng;

use super::*;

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
