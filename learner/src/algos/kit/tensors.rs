//! Small tensor helpers every actor-critic update uses: a batch in the networks' dtype, the TD
//! target, observations in and actions out of the acting interface, one clipped Adam step.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};

use crate::error::{ensure, invalid, Context, Result};
use crate::optim::{clip_grad_norm, grad_norm, Adam};
use crate::params::ParamStore;
use crate::replay::Batch;

/// A scalar tensor's value as f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f64>())
        .ctx("reading a scalar")?
        .first()
        .copied()
        .ok_or_else(|| invalid("empty scalar tensor"))
}

/// A batch converted to the networks' dtype and device.
pub struct BatchTensors {
    pub s: Tensor,
    pub a: Tensor,
    pub r: Tensor,
    pub done: Tensor,
    pub s2: Tensor,
}

impl BatchTensors {
    /// Rows `start..start + len` of every field (views, no copies): one lane's rows
    /// ([`super::in_lanes`]).
    pub fn rows(&self, start: usize, len: usize) -> Result<BatchTensors> {
        let rows = |t: &Tensor, what: &str| crate::replay::batch_rows(t, what, start, len);
        Ok(BatchTensors {
            s: rows(&self.s, "observations")?,
            a: rows(&self.a, "actions")?,
            r: rows(&self.r, "rewards")?,
            done: rows(&self.done, "terminals")?,
            s2: rows(&self.s2, "next observations")?,
        })
    }

    /// The number of rows.
    pub fn row_count(&self) -> Result<usize> {
        self.s.dim(0).ctx("batch rows")
    }
}

/// Checks that a minibatch is non-empty and shaped [B, obs_dim] / [B, act_dim] / [B].
pub fn check_batch_shapes(batch: &Batch, obs_dim: usize, act_dim: usize) -> Result<()> {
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
    Ok(())
}

pub fn batch_tensors(
    batch: &Batch,
    obs_dim: usize,
    act_dim: usize,
    dtype: DType,
    device: &Device,
) -> Result<BatchTensors> {
    check_batch_shapes(batch, obs_dim, act_dim)?;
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
pub fn td_target(bt: &BatchTensors, discount: f64, next: &Tensor) -> Result<Tensor> {
    bt.done
        .affine(-discount, discount)
        .and_then(|m| m.mul(next))
        .and_then(|v| v + &bt.r)
        .ctx("TD target")
}

/// Observations (N × obs_dim, row-major) as an `[N, obs_dim]` tensor, checked against the
/// N × act_dim action slots.
pub fn observation_tensor(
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
pub fn write_actions(a: &Tensor, actions: &mut [f32]) -> Result<()> {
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

/// Backward of `loss`, then [`grads_step`]. Returns whether the step was skipped.
pub fn adam_step(
    loss: &Tensor,
    store: &ParamStore,
    adam: &mut Adam,
    clip: f64,
    what: &str,
) -> Result<bool> {
    let grads = loss.backward().with_ctx(|| format!("backward of {what}"))?;
    grads_step(grads, store, adam, clip)
}

/// Optional global-norm clipping of `grads` on `store`, one Adam step unless the gradient is
/// non-finite. Returns whether the step was skipped.
pub fn grads_step(
    mut grads: GradStore,
    store: &ParamStore,
    adam: &mut Adam,
    clip: f64,
) -> Result<bool> {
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

/// One acting step on N observations (N × obs_dim, row-major): checks them against the N × act_dim
/// action slots, runs `policy` on the `[N, obs_dim]` tensor in `dtype` (not at all for N = 0)
/// and writes its `[N, act_dim]` actions.
pub fn act_rows(
    observations: &[f32],
    actions: &mut [f32],
    (obs_dim, act_dim): (usize, usize),
    dtype: DType,
    policy: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<()> {
    let s = observation_tensor(observations, actions, obs_dim, act_dim, dtype, &Device::Cpu)?;
    if s.dim(0).ctx("rows")? == 0 {
        return Ok(());
    }
    write_actions(&policy(&s)?, actions)
}
