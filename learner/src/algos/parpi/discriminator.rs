//! ParPI's discriminator f_ω(s, a) (spec §5 step 4): the discrepancies, spectral normalization
//! and the gradient penalty.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::error::{invalid, Context, Result};
use crate::nn::{Activation, Mlp, MlpConfig};
use crate::ops::softplus;
use crate::optim::{Adam, AdamConfig};
use crate::params::ParamStore;
use crate::rng::{normal, RunRng};

use super::*;

pub(super) const SN_EPS: f64 = 1e-12;

pub(super) fn normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr().and_then(|t| t.sum_all()).ctx("norm")?;
    let n = scalar(&n)?.sqrt().max(SN_EPS);
    (x / n).ctx("normalizing")
}

/// One layer's effective weights: (W or W/σ, b).
pub type DiscLayer = (Tensor, Tensor);

/// What one discriminator step measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DiscStats {
    /// L_D including the gradient penalty.
    pub loss: f64,
    /// The discrepancy estimate before the step (see [`Discrepancy`]).
    pub estimate: f64,
    /// The gradient penalty alone (0 unless `wd-gp`).
    pub penalty: f64,
}

/// f_ω(s, a): a ReLU MLP on [s; a] → R, with optional spectral normalization of every linear
/// layer (W/σ(W), σ = vᵀ W u from one power iteration per forward on the detached weight, the
/// gradient flowing through W in both W and σ; u, v persist between forwards and are saved).
pub struct Discriminator {
    store: ParamStore,
    pub(super) mlp: Mlp,
    /// `{prefix}.{i}.sn_u` `[out]` and `{prefix}.{i}.sn_v` `[in]` per layer.
    sn: Option<ParamStore>,
    adam: Adam,
    act_start: usize,
    act_dim: usize,
}

impl Discriminator {
    /// A discriminator on inputs [s; a] with `obs_dim + act_dim` columns.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        prefix: &str,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        spectral_norm: bool,
        lr: f64,
        dtype: DType,
        rng: &mut RunRng,
    ) -> Result<Discriminator> {
        let mut store = ParamStore::new(dtype, &Device::Cpu)?;
        let cfg = MlpConfig::new(obs_dim + act_dim, hidden, 1).with_activation(Activation::Relu);
        let mlp = Mlp::new(&mut store, prefix, &cfg, rng)?;
        let sn = if spectral_norm {
            let mut sn = ParamStore::new(dtype, &Device::Cpu)?;
            for (i, l) in mlp.detached().layers().iter().enumerate() {
                let (fan_in, fan_out) = l.w.dims2().ctx("weight shape")?;
                let u = normalize(&normal(rng, fan_out, dtype, &Device::Cpu)?)?;
                sn.insert(&format!("{prefix}.{i}.sn_u"), &u)?;
                sn.insert(
                    &format!("{prefix}.{i}.sn_v"),
                    &Tensor::zeros(fan_in, dtype, &Device::Cpu).ctx("sn v")?,
                )?;
            }
            Some(sn)
        } else {
            None
        };
        let adam = Adam::new(&store, AdamConfig::default().with_lr(lr))?;
        let d = Discriminator {
            store,
            mlp,
            sn,
            adam,
            act_start: obs_dim,
            act_dim,
        };
        // As PyTorch's spectral_norm: 15 power iterations at creation, so σ starts accurate.
        for _ in 0..15 {
            d.power_iteration()?;
        }
        Ok(d)
    }

    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The power-iteration vectors (spectral normalization only).
    pub fn sn_store(&self) -> Option<&ParamStore> {
        self.sn.as_ref()
    }

    pub(super) fn sn_vectors(&self, i: usize) -> Option<(Tensor, Tensor)> {
        let sn = self.sn.as_ref()?;
        let names = sn.names();
        let u = sn.get(names[2 * i])?.as_tensor().clone();
        let v = sn.get(names[2 * i + 1])?.as_tensor().clone();
        Some((u, v))
    }

    /// One power iteration per layer on the detached weights: v ← W u/‖W u‖, u ← Wᵀ v/‖Wᵀ v‖.
    pub fn power_iteration(&self) -> Result<()> {
        let Some(sn) = &self.sn else {
            return Ok(());
        };
        let vars = sn.vars();
        for (i, l) in self.mlp.detached().layers().iter().enumerate() {
            let u = vars[2 * i].as_tensor();
            let v = normalize(
                &l.w.matmul(&u.unsqueeze(1).ctx("u")?)
                    .and_then(|t| t.squeeze(1))
                    .ctx("W u")?,
            )?;
            let u = normalize(
                &l.w.t()
                    .and_then(|wt| wt.matmul(&v.unsqueeze(1)?))
                    .and_then(|t| t.squeeze(1))
                    .ctx("Wᵀ v")?,
            )?;
            vars[2 * i].set(&u).ctx("storing u")?;
            vars[2 * i + 1].set(&v).ctx("storing v")?;
        }
        Ok(())
    }

    /// σ = vᵀ W u of layer `i` from the stored vectors (spectral normalization only).
    pub fn sigma(&self, i: usize) -> Result<f64> {
        let (u, v) = self
            .sn_vectors(i)
            .ok_or_else(|| invalid("no spectral normalization"))?;
        let w = self.mlp.detached().layers()[i].w.clone();
        scalar(&sn_sigma(&w, &u, &v)?)
    }

    /// The effective layers: tracked (gradients reach ω) or detached; W/σ with the stored u, v
    /// under spectral normalization (no power iteration here).
    pub fn layers(&self, tracked: bool) -> Result<Vec<DiscLayer>> {
        let w = if tracked {
            self.mlp.weights()
        } else {
            self.mlp.detached()
        };
        w.layers()
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let weight = match self.sn_vectors(i) {
                    Some((u, v)) => sn_weight(&l.w, &u, &v)?,
                    None => l.w.clone(),
                };
                Ok((weight, l.b.clone()))
            })
            .collect()
    }

    /// f on the current weights, detached (no power iteration): `[B]`.
    pub fn values(&self, x: &Tensor) -> Result<Tensor> {
        Ok(disc_forward(&self.layers(false)?, x)?.0)
    }

    /// One step of L_D (kind `kind`) on x_π against x′; `x_hat` (the interpolates) adds the
    /// gradient penalty `gp.weight`·mean(‖∇_â f‖ − `gp.center`)².
    pub fn step(
        &mut self,
        kind: Discrepancy,
        x_pi: &Tensor,
        x_p: &Tensor,
        x_hat: Option<&Tensor>,
        gp: Penalty,
    ) -> Result<DiscStats> {
        self.power_iteration()?;
        let layers = self.layers(true)?;
        let n = x_pi.dim(0).ctx("rows")?;
        let x = Tensor::cat(&[x_pi, x_p], 0).ctx("[x_π; x′]")?;
        let f = disc_forward(&layers, &x)?.0;
        let f_pi = f.narrow(0, 0, n).ctx("f(x_π)")?;
        let f_p = f.narrow(0, n, x_p.dim(0).ctx("rows")?).ctx("f(x′)")?;
        let (base, estimate) = disc_loss(kind, &f_pi, &f_p)?;
        let (loss, penalty) = match x_hat {
            Some(xh) => {
                let p = gradient_penalty(&layers, xh, self.act_start, self.act_dim, gp.center)?;
                let p = (p * gp.weight).ctx("weighted penalty")?;
                let value = scalar(&p)?;
                ((base + p).ctx("L_D + penalty")?, value)
            }
            None => (base, 0.0),
        };
        let value = scalar(&loss)?;
        adam_step(&loss, &self.store, &mut self.adam, 0.0, "L_D")?;
        Ok(DiscStats {
            loss: value,
            estimate,
            penalty,
        })
    }

    /// The policy's adversarial term on x = (s, a_π) (a graph into x only, ω detached; one power
    /// iteration under spectral normalization): jsd mean softplus(f), otherwise mean f.
    pub fn policy_term(&self, kind: Discrepancy, x: &Tensor) -> Result<Tensor> {
        self.power_iteration()?;
        let f = disc_forward(&self.layers(false)?, x)?.0;
        match kind {
            Discrepancy::Jsd => softplus(&f)?.mean_all().ctx("mean softplus f"),
            _ => f.mean_all().ctx("mean f"),
        }
    }

    pub(super) fn save(&self, dir: &Path, name: &str) -> Result<()> {
        self.store
            .save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
        self.adam
            .save(&dir.join(format!("{name}.adam.safetensors")))?;
        if let Some(sn) = &self.sn {
            sn.save(&dir.join(format!("{name}.sn.safetensors")), HashMap::new())?;
        }
        Ok(())
    }

    pub(super) fn load(&mut self, dir: &Path, name: &str) -> Result<()> {
        self.store.load(&dir.join(format!("{name}.safetensors")))?;
        self.adam
            .load(&dir.join(format!("{name}.adam.safetensors")))?;
        if let Some(sn) = &self.sn {
            sn.load(&dir.join(format!("{name}.sn.safetensors")))?;
        }
        Ok(())
    }
}

/// σ = vᵀ W u (`[1, 1]`), W `[in, out]`, u `[out]`, v `[in]` (u, v constants).
pub fn sn_sigma(w: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    v.unsqueeze(0)
        .and_then(|v| v.matmul(w))
        .and_then(|vw| vw.matmul(&u.unsqueeze(1)?))
        .ctx("σ = vᵀ W u")
}

/// W/σ(W) with σ = vᵀ W u; the gradient flows through W in both places.
pub fn sn_weight(w: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    w.broadcast_div(&sn_sigma(w, u, v)?).ctx("W/σ")
}

/// f(x) (`[B]`) and the ReLU masks of the hidden layers (constants: ReLU″ = 0 almost everywhere).
pub fn disc_forward(layers: &[DiscLayer], x: &Tensor) -> Result<(Tensor, Vec<Tensor>)> {
    let last = layers.len() - 1;
    let mut masks = Vec::with_capacity(last);
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        let z = h
            .matmul(w)
            .and_then(|z| z.broadcast_add(b))
            .with_ctx(|| format!("discriminator layer {i}"))?;
        if i == last {
            return Ok((z.squeeze(1).ctx("f")?, masks));
        }
        masks.push(crate::ops::relu_slope(&z)?);
        h = crate::ops::relu(&z)?;
    }
    Err(invalid("a discriminator has at least one layer"))
}

/// ∇_x f(x) (`[B, in]`) as an expression of the (tracked) weights: g = 1·W_Lᵀ, then
/// g ← (g ⊙ mask_i)·W_iᵀ down to the input. Differentiating it w.r.t. the weights is a first-order
/// backward that is exact for ReLU nets (the masks are locally constant), so the gradient penalty
/// needs no second-order autograd.
pub fn disc_input_grad(layers: &[DiscLayer], masks: &[Tensor]) -> Result<Tensor> {
    let last = layers.len() - 1;
    let rows = masks
        .first()
        .map(|m| m.dim(0))
        .transpose()
        .ctx("rows")?
        .ok_or_else(|| invalid("the input gradient needs a hidden layer"))?;
    let w_last = &layers[last].0;
    let ones = Tensor::ones((rows, 1), w_last.dtype(), w_last.device()).ctx("ones")?;
    let mut g = ones
        .matmul(&w_last.t().ctx("W_Lᵀ")?)
        .ctx("reverse pass through the output layer")?;
    for i in (0..last).rev() {
        g = g
            .mul(&masks[i])
            .and_then(|g| g.matmul(&layers[i].0.t()?))
            .with_ctx(|| format!("reverse pass through layer {i}"))?;
    }
    Ok(g)
}

/// The gradient penalty's weight and the norm it pulls ‖∇_â f‖ to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Penalty {
    pub weight: f64,
    pub center: f64,
}

/// mean(‖∇_â f(x̂)‖ − center)² over the action columns `act_start..act_start + act_dim` of x̂.
pub fn gradient_penalty(
    layers: &[DiscLayer],
    x_hat: &Tensor,
    act_start: usize,
    act_dim: usize,
    center: f64,
) -> Result<Tensor> {
    let (_, masks) = disc_forward(layers, x_hat)?;
    let g = disc_input_grad(layers, &masks)?;
    g.narrow(1, act_start, act_dim)
        .and_then(|g| g.sqr())
        .and_then(|g| g.sum(1))
        .and_then(|n| n.affine(1.0, SN_EPS))
        .and_then(|n| n.sqrt())
        .and_then(|n| n.affine(1.0, -center))
        .and_then(|n| n.sqr())
        .and_then(|n| n.mean_all())
        .ctx("gradient penalty")
}

/// L_D of `kind` (without the gradient penalty) and the discrepancy estimate.
pub fn disc_loss(kind: Discrepancy, f_pi: &Tensor, f_p: &Tensor) -> Result<(Tensor, f64)> {
    let mean = |t: &Tensor| t.mean_all().ctx("mean");
    let (m_pi, m_p) = (scalar(&mean(f_pi)?)?, scalar(&mean(f_p)?)?);
    match kind {
        Discrepancy::Jsd | Discrepancy::Rkl => {
            let loss = (mean(&softplus(&f_pi.neg().ctx("−f")?)?)? + mean(&softplus(f_p)?)?)
                .ctx("logistic L_D")?;
            let estimate = match kind {
                Discrepancy::Jsd => LN_2 - scalar(&loss)? / 2.0,
                _ => m_pi,
            };
            Ok((loss, estimate))
        }
        Discrepancy::WdSn | Discrepancy::WdGp => Ok((
            (mean(f_p)? - mean(f_pi)?).ctx("Wasserstein L_D")?,
            m_pi - m_p,
        )),
        Discrepancy::Hinge => {
            let a = f_pi
                .affine(-1.0, 1.0)
                .and_then(|t| t.relu())
                .ctx("relu(1 − f)")?;
            let b = f_p
                .affine(1.0, 1.0)
                .and_then(|t| t.relu())
                .ctx("relu(1 + f)")?;
            Ok(((mean(&a)? + mean(&b)?).ctx("hinge L_D")?, m_pi - m_p))
        }
    }
}
