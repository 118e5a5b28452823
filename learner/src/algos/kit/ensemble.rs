//! The critic ensemble of spec §0 (QAM, TRQAM, FQL): the TD loss with the aggregated target,
//! its hand-written gradient, and ∇_a of the ensemble mean through the action clip.

use candle_core::{Tensor, D};

use crate::error::{Context, Result};
use crate::flow::clip_action;
use crate::nn::{aggregate, concat_inputs, Aggregate, LayerGrads, Mlp, MlpWeights};

use super::*;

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
