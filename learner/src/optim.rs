//! Optimization over a [`ParamStore`] (spec §0): Adam with bias correction and no weight decay,
//! whose moments and step count save and restore exactly; global-norm gradient clipping over a
//! candle `GradStore`; Polyak averaging of target networks.
//!
//! Adam follows PyTorch/optax: with g the gradient at step t (counting from 1),
//! m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², θ ← θ − lr·(m/(1−β₁ᵗ)) / (√(v/(1−β₂ᵗ)) + ε).
//! A parameter without a gradient in the `GradStore` is treated as having gradient zero (its
//! moments decay and momentum still moves it), which is what optax does with one optimizer over
//! a whole parameter tree.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{safetensors::Load, DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{ensure, invalid, Context, Result};
use crate::io::{bad_file, write_safetensors, StFile};
use crate::params::ParamStore;

/// Adam's hyperparameters (spec §0 defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl AdamConfig {
    pub fn with_lr(mut self, lr: f64) -> AdamConfig {
        self.lr = lr;
        self
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.lr.is_finite() && self.lr >= 0.0,
            "Adam lr must be finite and ≥ 0, got {}",
            self.lr
        );
        ensure!(
            (0.0..1.0).contains(&self.beta1) && (0.0..1.0).contains(&self.beta2),
            "Adam betas must lie in [0, 1), got {} and {}",
            self.beta1,
            self.beta2
        );
        ensure!(
            self.eps.is_finite() && self.eps > 0.0,
            "Adam eps must be positive, got {}",
            self.eps
        );
        Ok(())
    }
}

struct Slot {
    name: String,
    param: Var,
    m: Tensor,
    v: Tensor,
}

/// One Adam step of one parameter in candle's tensor operations: (θ, m, v) after the step.
fn composed_adam(
    c: &AdamConfig,
    bc1: f64,
    bc2: f64,
    param: &Tensor,
    g: Option<&Tensor>,
    m: &Tensor,
    v: &Tensor,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let (m, v) = match g {
        Some(g) => (
            ((m * c.beta1)? + (g * (1.0 - c.beta1))?)?,
            ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?,
        ),
        None => ((m * c.beta1)?, (v * c.beta2)?),
    };
    let denom = ((v.sqrt()? / bc2.sqrt())? + c.eps)?;
    let update = (m.div(&denom)? * (c.lr / bc1))?;
    Ok((param.sub(&update)?, m, v))
}

/// [`composed_adam`] with a gradient in one pass over f32 CPU tensors, operation for operation
/// (candle's `t * a`, `t / a` and `t + a` by a scalar are `t·f32(mul) + f32(add)`): the same
/// bits, without a dozen passes and allocations per parameter. `None` where the tensors are of
/// another kind.
fn fused_adam(
    c: &AdamConfig,
    bc1: f64,
    bc2: f64,
    param: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
) -> candle_core::Result<Option<(Tensor, Tensor, Tensor)>> {
    let all = [param, g, m, v];
    if !all
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.device().is_cpu() && t.is_contiguous())
    {
        return Ok(None);
    }
    let guards: Vec<_> = all.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(4);
    for (storage, layout) in &guards {
        let Some(x) = cpu_f32(storage, layout) else {
            return Ok(None);
        };
        slices.push(x);
    }
    let [p0, g, m0, v0] = [slices[0], slices[1], slices[2], slices[3]];
    let f = |x: f64| x as f32;
    let (b1, one_b1, b2, one_b2) = (f(c.beta1), f(1.0 - c.beta1), f(c.beta2), f(1.0 - c.beta2));
    let (inv_sqrt_bc2, eps, step) = (f(1.0 / bc2.sqrt()), f(c.eps), f(c.lr / bc1));
    let n = p0.len();
    let (mut p, mut m, mut v) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    let outputs = p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut());
    let inputs = p0.iter().zip(g).zip(m0).zip(v0);
    // Written element by element into sized buffers, so the loop vectorizes (√ and ÷ too).
    for (((p, m), v), (((&p0, &g), &m0), &v0)) in outputs.zip(inputs) {
        *m = (m0 * b1 + 0.0) + (g * one_b1 + 0.0);
        *v = (v0 * b2 + 0.0) + ((g * g) * one_b2 + 0.0);
        let denom = (v.sqrt() * inv_sqrt_bc2 + 0.0) * 1.0 + eps;
        *p = p0 - ((*m / denom) * step + 0.0);
    }
    let (shape, dev) = (param.shape(), param.device());
    Ok(Some((
        Tensor::from_vec(p, shape, dev)?,
        Tensor::from_vec(m, shape, dev)?,
        Tensor::from_vec(v, shape, dev)?,
    )))
}

/// Adam over the parameters of one store.
pub struct Adam {
    config: AdamConfig,
    step: u64,
    slots: Vec<Slot>,
}

impl Adam {
    /// Zero moments for every parameter of `store` (its current set; later insertions are not
    /// covered).
    pub fn new(store: &ParamStore, config: AdamConfig) -> Result<Adam> {
        config.validate()?;
        let slots = store
            .iter()
            .map(|(name, var)| {
                let z = var
                    .as_tensor()
                    .zeros_like()
                    .with_ctx(|| format!("Adam moments of `{name}`"))?;
                Ok(Slot {
                    name: name.to_string(),
                    param: var.clone(),
                    m: z.clone(),
                    v: z,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Adam {
            config,
            step: 0,
            slots,
        })
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Changes the learning rate (schedules); the moments are kept.
    pub fn set_lr(&mut self, lr: f64) -> Result<()> {
        let c = AdamConfig { lr, ..self.config };
        c.validate()?;
        self.config = c;
        Ok(())
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One Adam step from the gradients in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let t = self.step + 1;
        let bc1 = 1.0 - self.config.beta1.powf(t as f64);
        let bc2 = 1.0 - self.config.beta2.powf(t as f64);
        for s in &mut self.slots {
            let name = &s.name;
            let g = match grads.get(s.param.as_tensor()) {
                Some(g) => {
                    ensure!(
                        g.dims() == s.param.dims(),
                        "gradient of `{name}` has shape {:?}, the parameter {:?}",
                        g.dims(),
                        s.param.dims()
                    );
                    // A variable's gradient from candle's backward still carries the op graph of
                    // the step that produced it (candle detaches only non-variable nodes); moments
                    // built from it would chain every step's graph and never free them.
                    Some(
                        g.detach()
                            .to_dtype(s.m.dtype())
                            .with_ctx(|| format!("gradient of `{name}`"))?,
                    )
                }
                None => None,
            };
            let fused = match &g {
                Some(g) => fused_adam(&self.config, bc1, bc2, s.param.as_tensor(), g, &s.m, &s.v)
                    .with_ctx(|| format!("Adam update of `{name}`"))?,
                None => None,
            };
            let (p, m, v) = match fused {
                Some(new) => new,
                None => composed_adam(
                    &self.config,
                    bc1,
                    bc2,
                    s.param.as_tensor(),
                    g.as_ref(),
                    &s.m,
                    &s.v,
                )
                .with_ctx(|| format!("Adam update of `{name}`"))?,
            };
            s.param
                .set(&p)
                .with_ctx(|| format!("Adam update of `{name}`"))?;
            s.m = m.detach();
            s.v = v.detach();
        }
        self.step = t;
        Ok(())
    }

    /// The optimizer state as named tensors (`adam.m.<param>`, `adam.v.<param>`) and the step
    /// count, for checkpoints that gather several parts in one file.
    pub fn state(&self) -> (u64, Vec<(String, Tensor)>) {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.push((format!("adam.m.{}", s.name), s.m.clone()));
            out.push((format!("adam.v.{}", s.name), s.v.clone()));
        }
        (self.step, out)
    }

    /// Restores a state from [`Adam::state`]: every moment of every parameter must be present with
    /// the parameter's shape, and nothing else.
    pub fn restore(&mut self, step: u64, tensors: &[(String, Tensor)]) -> Result<()> {
        let map: HashMap<&str, &Tensor> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        ensure!(
            map.len() == tensors.len() && tensors.len() == 2 * self.slots.len(),
            "Adam state holds {} tensors, expected {} (m and v of {} parameters)",
            tensors.len(),
            2 * self.slots.len(),
            self.slots.len()
        );
        let mut restored = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let get = |kind: &str| -> Result<Tensor> {
                let key = format!("adam.{kind}.{}", s.name);
                let t = map
                    .get(key.as_str())
                    .ok_or_else(|| invalid(format!("Adam state lacks `{key}`")))?;
                ensure!(
                    t.dims() == s.param.dims(),
                    "`{key}` has shape {:?}, the parameter {:?}",
                    t.dims(),
                    s.param.dims()
                );
                t.to_dtype(s.param.dtype())
                    .and_then(|t| t.to_device(s.param.device()))
                    .with_ctx(|| format!("restoring `{key}`"))
            };
            restored.push((get("m")?, get("v")?));
        }
        for (s, (m, v)) in self.slots.iter_mut().zip(restored) {
            s.m = m.detach();
            s.v = v.detach();
        }
        self.step = step;
        Ok(())
    }

    /// Saves the state to a safetensors file (step count in the metadata).
    pub fn save(&self, path: &Path) -> Result<()> {
        let (step, tensors) = self.state();
        let meta = HashMap::from([
            ("format".to_string(), "gyro-adam".to_string()),
            ("step".to_string(), step.to_string()),
        ]);
        write_safetensors(path, tensors, meta)
    }

    /// Restores the state from a file written by [`Adam::save`].
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let file = StFile::read(path)?;
        let content = file.parse()?;
        let step: u64 = content.meta_parse("step")?;
        let device = self
            .slots
            .first()
            .map(|s| s.param.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let mut tensors = Vec::new();
        for (name, view) in content.tensors.tensors() {
            let t = view
                .load(&device)
                .map_err(|e| bad_file(path, format!("tensor `{name}`: {e}")))?;
            tensors.push((name, t));
        }
        self.restore(step, &tensors)
            .map_err(|e| bad_file(path, e.to_string()))
    }
}

/// Global L2 norm of the gradients of `store`'s parameters (missing gradients count as zero).
pub fn grad_norm(grads: &GradStore, store: &ParamStore) -> Result<f64> {
    let mut sq = 0.0f64;
    for (name, var) in store.iter() {
        if let Some(g) = grads.get(var.as_tensor()) {
            sq += match fused_sum_of_squares(g) {
                Some(s) => s,
                None => g
                    .to_dtype(DType::F64)
                    .and_then(|g| g.sqr())
                    .and_then(|g| g.sum_all())
                    .and_then(|g| g.to_scalar::<f64>())
                    .with_ctx(|| format!("norm of the gradient of `{name}`"))?,
            };
        }
    }
    Ok(sq.sqrt())
}

/// The f32 elements of a contiguous f32 CPU tensor's storage, or `None` for other tensors.
pub(crate) fn cpu_f32<'a>(
    storage: &'a candle_core::Storage,
    layout: &candle_core::Layout,
) -> Option<&'a [f32]> {
    use candle_core::{CpuStorage, Storage};
    let (Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) =
        (storage, layout.contiguous_offsets())
    else {
        return None;
    };
    Some(&data[start..end])
}

/// Σ g² of an f32 CPU tensor as the composition `to_dtype(F64)`, `sqr`, `sum_all` computes it
/// (candle sums f64 elements in turn from zero), in one pass and no allocation.
fn fused_sum_of_squares(g: &Tensor) -> Option<f64> {
    if g.dtype() != DType::F32 || !g.device().is_cpu() {
        return None;
    }
    let (storage, layout) = g.storage_and_layout();
    let x = cpu_f32(&storage, layout)?;
    let mut sum = 0f64;
    for &v in x {
        let v = v as f64;
        sum += v * v;
    }
    Some(sum)
}

/// Scales the gradients of `store`'s parameters so that their global norm is at most `max_norm`
/// (factor max_norm / norm when norm > max_norm, as optax's `clip_by_global_norm`). Returns the
/// norm before clipping. A non-finite norm leaves the gradients untouched; the caller should skip
/// the step when the returned norm is not finite.
pub fn clip_grad_norm(grads: &mut GradStore, store: &ParamStore, max_norm: f64) -> Result<f64> {
    ensure!(
        max_norm.is_finite() && max_norm > 0.0,
        "the clipping norm must be positive, got {max_norm}"
    );
    let norm = grad_norm(grads, store)?;
    if norm.is_finite() && norm > max_norm {
        let scale = max_norm / norm;
        for (name, var) in store.iter() {
            if let Some(g) = grads.remove(var.as_tensor()) {
                let scaled =
                    (g * scale).with_ctx(|| format!("clipping the gradient of `{name}`"))?;
                grads.insert(var.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// The spec's Polyak rate τ (§0).
pub const DEFAULT_TAU: f64 = 0.005;

/// Polyak averaging, target ← τ·online + (1 − τ)·target, parameter by parameter (the stores must
/// have the same layout).
pub fn polyak_update(target: &ParamStore, online: &ParamStore, tau: f64) -> Result<()> {
    ensure!(
        (0.0..=1.0).contains(&tau),
        "Polyak τ must lie in [0, 1], got {tau}"
    );
    target.check_same_layout(online)?;
    for ((name, t), (_, o)) in target.iter().zip(online.iter()) {
        let ctx = || format!("Polyak update of `{name}`");
        let new = match fused_polyak(t.as_tensor(), o.as_tensor(), tau).with_ctx(ctx)? {
            Some(new) => new,
            None => ((o.as_tensor() * tau)? + (t.as_tensor() * (1.0 - tau))?).with_ctx(ctx)?,
        };
        t.set(&new).with_ctx(ctx)?;
    }
    Ok(())
}

/// τ·online + (1 − τ)·target in one pass over f32 CPU tensors, as candle's `t * a` (the affine
/// `t·f32(a) + 0`) and `+` compute it; `None` for other tensors.
fn fused_polyak(target: &Tensor, online: &Tensor, tau: f64) -> candle_core::Result<Option<Tensor>> {
    let plain = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu();
    if !plain(target) || !plain(online) || target.shape() != online.shape() {
        return Ok(None);
    }
    let ((ts, tl), (os, ol)) = (target.storage_and_layout(), online.storage_and_layout());
    let (Some(t), Some(o)) = (cpu_f32(&ts, tl), cpu_f32(&os, ol)) else {
        return Ok(None);
    };
    let (a, b) = (tau as f32, (1.0 - tau) as f32);
    let new: Vec<f32> = o
        .iter()
        .zip(t)
        .map(|(&o, &t)| (o * a + 0.0) + (t * b + 0.0))
        .collect();
    Tensor::from_vec(new, target.shape(), target.device()).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn one_param(values: &[f32]) -> ParamStore {
        let mut s = ParamStore::cpu_f32();
        s.insert("p", &Tensor::new(values, &Device::Cpu).unwrap())
            .unwrap();
        s
    }

    fn grads_of(store: &ParamStore, g: &[f32]) -> GradStore {
        // loss = Σ gᵢ pᵢ has gradient g
        let p = store.get("p").unwrap().as_tensor();
        let c = Tensor::new(g, &Device::Cpu).unwrap();
        p.mul(&c).unwrap().sum_all().unwrap().backward().unwrap()
    }

    fn values(store: &ParamStore) -> Vec<f32> {
        store.get("p").unwrap().as_tensor().to_vec1().unwrap()
    }

    #[test]
    fn adam_first_steps_match_hand_computed_values() {
        let store = one_param(&[1.0, -2.0, 0.5]);
        let cfg = AdamConfig::default().with_lr(0.1);
        let mut adam = Adam::new(&store, cfg).unwrap();
        let gs = [[0.5f32, -1.0, 0.0], [0.1, 2.0, -3.0], [-0.4, 0.0, 1.0]];
        // reference in f64
        let (mut p, mut m, mut v) = ([1.0f64, -2.0, 0.5], [0.0f64; 3], [0.0f64; 3]);
        for (t, g) in gs.iter().enumerate() {
            adam.step(&grads_of(&store, g)).unwrap();
            let t = (t + 1) as f64;
            for i in 0..3 {
                let gi = g[i] as f64;
                m[i] = 0.9 * m[i] + 0.1 * gi;
                v[i] = 0.999 * v[i] + 0.001 * gi * gi;
                let mh = m[i] / (1.0 - 0.9f64.powf(t));
                let vh = v[i] / (1.0 - 0.999f64.powf(t));
                p[i] -= 0.1 * mh / (vh.sqrt() + 1e-8);
            }
            for (a, b) in values(&store).iter().zip(&p) {
                assert!((*a as f64 - b).abs() < 2e-6, "step {t}: {a} vs {b}");
            }
        }
        // The first step moves each coordinate with a gradient by lr (up to eps), the sign of −g.
        let s2 = one_param(&[0.0, 0.0]);
        let mut a2 = Adam::new(&s2, AdamConfig::default()).unwrap();
        a2.step(&grads_of(&s2, &[123.0, -1e-3])).unwrap();
        let v2 = values(&s2);
        assert!(
            (v2[0] + 3e-4).abs() < 1e-9 && (v2[1] - 3e-4).abs() < 1e-8,
            "{v2:?}"
        );
        assert_eq!(adam.step_count(), 3);
    }

    fn random_tensor(shape: &[usize], seed: u64, spread: f32) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let mut v: Vec<f32> = (0..n)
            .map(|_| rng.random_range(-1.0f32..1.0) * spread)
            .collect();
        // signed zeros, a subnormal and a large value among them
        for (i, x) in [0.0, -0.0, 1e-40, 3e4].into_iter().enumerate() {
            if i < n {
                v[i * 7 % n] = x;
            }
        }
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.into_iter().map(f32::to_bits).collect()
    }

    /// The one-pass Σ g² and Polyak average are the compositions they replace, bit for bit.
    #[test]
    fn the_fused_norm_and_polyak_are_the_compositions_bit_for_bit() {
        for (i, shape) in [
            vec![1],
            vec![5],
            vec![64],
            vec![9, 64],
            vec![2, 1, 64],
            vec![64, 65],
        ]
        .into_iter()
        .enumerate()
        {
            let g = random_tensor(&shape, i as u64, 3.0);
            let composed = g
                .to_dtype(DType::F64)
                .and_then(|g| g.sqr())
                .and_then(|g| g.sum_all())
                .and_then(|g| g.to_scalar::<f64>())
                .unwrap();
            assert_eq!(
                fused_sum_of_squares(&g).unwrap().to_bits(),
                composed.to_bits(),
                "{shape:?}"
            );
            let t = random_tensor(&shape, i as u64 + 100, 1.0);
            for tau in [0.005, 0.3, 1.0, 0.0] {
                let want = ((&g * tau).unwrap() + (&t * (1.0 - tau)).unwrap()).unwrap();
                let got = fused_polyak(&t, &g, tau).unwrap().unwrap();
                assert_eq!(got.dims(), want.dims());
                assert_eq!(bits(&got), bits(&want), "{shape:?}, τ = {tau}");
            }
        }
        // Other tensors take the composition.
        let g64 = random_tensor(&[4], 1, 1.0).to_dtype(DType::F64).unwrap();
        assert!(fused_sum_of_squares(&g64).is_none());
        assert!(fused_polyak(&g64, &g64, 0.5).unwrap().is_none());
        let strided = random_tensor(&[3, 4], 2, 1.0).t().unwrap();
        assert!(fused_sum_of_squares(&strided).is_none());
        let store = one_param(&[1.0, -2.0, 3.0]);
        let grads = grads_of(&store, &[3.0, 4.0, 12.0]);
        assert_eq!(grad_norm(&grads, &store).unwrap(), 13.0);
        let target = store.deep_copy().unwrap();
        store
            .get("p")
            .unwrap()
            .set(&Tensor::new(&[3f32, 2.0, 1.0], &Device::Cpu).unwrap())
            .unwrap();
        polyak_update(&target, &store, 0.5).unwrap();
        assert_eq!(values(&target), vec![2.0, 0.0, 2.0]);
    }

    /// The one-pass f32 step is candle's tensor composition bit for bit, over many steps (bias
    /// corrections near 1 and far from it), with signed zeros, tiny and large gradients.
    #[test]
    fn the_fused_step_is_the_tensor_composition_bit_for_bit() {
        let dev = Device::Cpu;
        let c = AdamConfig::default().with_lr(1e-3);
        let n = 37;
        let mut rng = crate::rng::seeded(5);
        let mut p = crate::rng::normal(&mut rng, n, DType::F32, &dev).unwrap();
        let (mut m, mut v) = (p.zeros_like().unwrap(), p.zeros_like().unwrap());
        let bits = |t: &Tensor| -> Vec<u32> {
            t.to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f32::to_bits)
                .collect()
        };
        for t in 1..=40u64 {
            let mut g: Vec<f32> = crate::rng::normal(&mut rng, n, DType::F32, &dev)
                .unwrap()
                .to_vec1()
                .unwrap();
            g[0] = 0.0;
            g[1] = -0.0;
            g[2] = 1e-30;
            g[3] = 3e4;
            let g = Tensor::new(g.as_slice(), &dev).unwrap();
            let bc1 = 1.0 - c.beta1.powf(t as f64);
            let bc2 = 1.0 - c.beta2.powf(t as f64);
            let (p1, m1, v1) = fused_adam(&c, bc1, bc2, &p, &g, &m, &v).unwrap().unwrap();
            let (p0, m0, v0) = composed_adam(&c, bc1, bc2, &p, Some(&g), &m, &v).unwrap();
            assert_eq!(bits(&p1), bits(&p0), "θ at step {t}");
            assert_eq!(bits(&m1), bits(&m0), "m at step {t}");
            assert_eq!(bits(&v1), bits(&v0), "v at step {t}");
            (p, m, v) = (p1, m1, v1);
        }
        // Other dtypes take the composition.
        let p64 = p.to_dtype(DType::F64).unwrap();
        assert!(fused_adam(&c, 0.1, 0.001, &p64, &p64, &p64, &p64)
            .unwrap()
            .is_none());
    }

    #[test]
    fn adam_state_save_restore_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        let store = one_param(&[1.0, -2.0, 0.5]);
        let mut adam = Adam::new(&store, AdamConfig::default()).unwrap();
        for g in [[0.3f32, -0.2, 0.1], [0.7, 0.7, -0.7]] {
            adam.step(&grads_of(&store, &g)).unwrap();
        }
        adam.save(&path).unwrap();
        let twin_store = store.deep_copy().unwrap();
        let mut twin = Adam::new(&twin_store, AdamConfig::default()).unwrap();
        twin.load(&path).unwrap();
        assert_eq!(twin.step_count(), 2);
        let g = [0.05f32, -3.0, 1.5];
        adam.step(&grads_of(&store, &g)).unwrap();
        twin.step(&grads_of(&twin_store, &g)).unwrap();
        let bits = |s: &ParamStore| values(s).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&store), bits(&twin_store));
        // a state for another store is rejected
        let mut other = Adam::new(&one_param(&[0.0]), AdamConfig::default()).unwrap();
        assert!(other.load(&path).is_err());
    }

    #[test]
    fn missing_gradient_counts_as_zero() {
        let store = one_param(&[1.0]);
        let mut adam = Adam::new(&store, AdamConfig::default().with_lr(0.1)).unwrap();
        adam.step(&grads_of(&store, &[1.0])).unwrap();
        let after1 = values(&store)[0];
        let empty = Tensor::new(1.0f32, &Device::Cpu)
            .unwrap()
            .backward()
            .unwrap();
        adam.step(&empty).unwrap();
        let after2 = values(&store)[0];
        assert!(after2 < after1, "momentum keeps moving the parameter");
        assert_eq!(adam.step_count(), 2);
    }

    #[test]
    fn clipping_scales_the_global_norm_to_exactly_the_limit() {
        let mut store = one_param(&[0.0, 0.0]);
        store
            .insert("q", &Tensor::new(&[0.0f32], &Device::Cpu).unwrap())
            .unwrap();
        let p = store.get("p").unwrap().as_tensor().clone();
        let q = store.get("q").unwrap().as_tensor().clone();
        let loss = (p
            .mul(&Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            + q.mul(&Tensor::new(&[12.0f32], &Device::Cpu).unwrap())
                .unwrap()
                .sum_all()
                .unwrap())
        .unwrap();
        let mut grads = loss.backward().unwrap();
        let before = clip_grad_norm(&mut grads, &store, 1.0).unwrap();
        assert!((before - 13.0).abs() < 1e-6);
        let after = grad_norm(&grads, &store).unwrap();
        assert!((after - 1.0).abs() < 1e-6, "{after}");
        let gp: Vec<f32> = grads.get(&p).unwrap().to_vec1().unwrap();
        assert!((gp[0] - 3.0 / 13.0).abs() < 1e-6 && (gp[1] - 4.0 / 13.0).abs() < 1e-6);
        // under the limit: unchanged
        let again = clip_grad_norm(&mut grads, &store, 5.0).unwrap();
        assert!((again - 1.0).abs() < 1e-6);
        assert!((grad_norm(&grads, &store).unwrap() - 1.0).abs() < 1e-6);
        assert!(clip_grad_norm(&mut grads, &store, 0.0).is_err());
    }

    #[test]
    fn polyak_moves_targets_by_tau() {
        let online = one_param(&[1.0, 2.0]);
        let target = one_param(&[0.0, 10.0]);
        polyak_update(&target, &online, 0.25).unwrap();
        assert_eq!(values(&target), vec![0.25, 8.0]);
        polyak_update(&target, &online, 1.0).unwrap();
        assert_eq!(values(&target), vec![1.0, 2.0]);
        assert!(polyak_update(&target, &online, 1.5).is_err());
        assert!(polyak_update(&target, &one_param(&[1.0]), 0.5).is_err());
    }

    #[test]
    fn bad_configs_are_errors() {
        let s = one_param(&[0.0]);
        assert!(Adam::new(
            &s,
            AdamConfig {
                beta1: 1.0,
                ..Default::default()
            }
        )
        .is_err());
        assert!(Adam::new(
            &s,
            AdamConfig {
                lr: f64::NAN,
                ..Default::default()
            }
        )
        .is_err());
        let mut a = Adam::new(&s, AdamConfig::default()).unwrap();
        assert!(a.set_lr(-1.0).is_err());
        assert!(a.restore(0, &[]).is_err());
    }
}
