//! Elementwise operations that candle lacks or differentiates imprecisely/slowly: a fused GELU
//! whose derivative is exact and one pass, and a numerically stable softplus.
//!
//! Why not `Tensor::gelu`: candle 0.11's backward of its tanh-GELU rounds the constants to six
//! digits (so f64 gradient checks only agree to ≈ 1e-6) and takes about sixteen passes over the
//! activations. [`gelu`] computes the same function (the tanh form, as `jax.nn.gelu` and candle
//! use; in f32 with a rational tanh accurate to 6e-7, in f64 with libm's) with a one-pass
//! derivative. The derivative op has no backward of its own: differentiating through it (a second
//! derivative, e.g. with `CANDLE_GRAD_DO_NOT_DETACH=1`) is an explicit error, not a silently
//! partial gradient. On devices other than the CPU, [`gelu`] falls back to candle's op.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor};

use crate::error::{Context, Result};

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const GELU_A: f64 = 0.044_715;

/// The f32 GELU's constants, shared with the ONNX exporter, whose graph writes out the same
/// operations (so every runtime computes this function, not its own tanh).
pub(crate) mod gelu_constants {
    pub const C: f32 = super::SQRT_2_OVER_PI as f32;
    pub const A: f32 = super::GELU_A as f32;
    /// Eigen's `generic_fast_tanh_float`: tanh x ≈ x·p(x²)/q(x²) on |x| ≤ CLAMP.
    pub const CLAMP: f32 = 7.905_311;
    pub const P: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    pub const Q: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347e-4, 1.198_258_4e-6];
}

/// tanh in f32 by Eigen's rational approximation (`generic_fast_tanh_float`): |error| < 6e-7
/// (≈ 4 ulp near ±1 after f32 rounding), branch-free, several times faster than libm's `tanhf`
/// (which dominated the cost of a GELU layer). Both polynomials are evaluated by Estrin's scheme
/// in fused multiply-adds: a chain of 3 dependent steps instead of Horner's 6, which is what
/// limits a vector loop of it (1.4× faster than Horner's separate products and sums on EPYC).
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    use gelu_constants::{CLAMP, P, Q};
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let x4 = x2 * x2;
    let x8 = x4 * x4;
    let p03 = P[3].mul_add(x2, P[2]).mul_add(x4, P[1].mul_add(x2, P[0]));
    let p46 = P[6].mul_add(x4, P[5].mul_add(x2, P[4]));
    let p = p46.mul_add(x8, p03);
    let q = Q[3].mul_add(x2, Q[2]).mul_add(x4, Q[1].mul_add(x2, Q[0]));
    x * p / q
}

#[inline(always)]
fn tanh_f64(x: f64) -> f64 {
    x.tanh()
}

/// The f32 GELU and its derivative, in fused multiply-adds: gelu(x) = h·(1 + t) = fma(h, t, h)
/// with h = x/2 and t = tanh(c·x·(1 + a·x²)); gelu′(x) = (1 + t)/2 + h·(1 − t²)·c·(1 + 3a·x²).
/// The vector loops below compile each `mul_add` to an FMA instruction; code built without FMA
/// calls libm's `fmaf`, rounded the same, so every path gives the same bits (slowly there).
#[inline(always)]
pub(crate) fn gelu_f32(x: f32) -> f32 {
    gelu_and_slope_f32(x).0
}

#[inline(always)]
fn gelu_deriv_f32(x: f32) -> f32 {
    gelu_and_slope_f32(x).1
}

/// Both of the above from one tanh (the compiler drops the half a caller does not use).
#[inline(always)]
fn gelu_and_slope_f32(x: f32) -> (f32, f32) {
    use gelu_constants::{A, C};
    let x2 = x * x;
    let t = tanh_f32(C * x * A.mul_add(x2, 1.0));
    let h = 0.5 * x;
    let slope =
        (h * (-t).mul_add(t, 1.0) * C).mul_add((3.0 * A).mul_add(x2, 1.0), 0.5f32.mul_add(t, 0.5));
    (h.mul_add(t, h), slope)
}

#[inline(always)]
fn gelu_f64(x: f64) -> f64 {
    0.5 * x * (1.0 + tanh_f64(SQRT_2_OVER_PI * x * (1.0 + GELU_A * x * x)))
}

#[inline(always)]
fn gelu_deriv_f64(x: f64) -> f64 {
    let (c, a) = (SQRT_2_OVER_PI, GELU_A);
    let t = tanh_f64(c * x * (1.0 + a * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * a * x * x)
}

/// The f32 loops compiled for each instruction set, chosen at run time. Rust fuses only the
/// `mul_add`s it is given, each correctly rounded on every path, so every variant computes the
/// portable loop's bits, only more lanes at a time (tested).
mod gelu_loops {
    use super::{gelu_and_slope_f32, gelu_deriv_f32, gelu_f32};
    use std::sync::OnceLock;

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub(super) enum Isa {
        Avx512,
        Avx2,
        Portable,
    }

    impl Isa {
        pub(super) fn supported(self) -> bool {
            match self {
                Isa::Portable => true,
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
                #[cfg(not(target_arch = "x86_64"))]
                _ => false,
            }
        }
    }

    pub(super) fn best() -> Isa {
        static BEST: OnceLock<Isa> = OnceLock::new();
        *BEST.get_or_init(|| {
            [Isa::Avx512, Isa::Avx2]
                .into_iter()
                .find(|isa| isa.supported())
                .unwrap_or(Isa::Portable)
        })
    }

    // Collected from iterators, not written into zeroed buffers: no memset pass.
    macro_rules! variants {
        ($($($feature:literal)? => $fwd:ident, $bwd:ident, $both:ident;)*) => {$(
            $(#[cfg_attr(target_arch = "x86_64", target_feature(enable = $feature))])?
            unsafe fn $fwd(x: &[f32]) -> Vec<f32> {
                x.iter().map(|&x| gelu_f32(x)).collect()
            }
            $(#[cfg_attr(target_arch = "x86_64", target_feature(enable = $feature))])?
            unsafe fn $bwd(z: &[f32], g: &[f32]) -> Vec<f32> {
                z.iter().zip(g).map(|(&z, &g)| g * gelu_deriv_f32(z)).collect()
            }
            $(#[cfg_attr(target_arch = "x86_64", target_feature(enable = $feature))])?
            unsafe fn $both(x: &[f32]) -> (Vec<f32>, Vec<f32>) {
                let (mut y, mut s) = (Vec::with_capacity(x.len()), Vec::with_capacity(x.len()));
                let outputs = y.spare_capacity_mut().iter_mut().zip(s.spare_capacity_mut());
                for ((y, s), &x) in outputs.zip(x) {
                    let (value, slope) = gelu_and_slope_f32(x);
                    y.write(value);
                    s.write(slope);
                }
                // SAFETY: the loop wrote all x.len() elements of both.
                unsafe {
                    y.set_len(x.len());
                    s.set_len(x.len());
                }
                (y, s)
            }
        )*};
    }
    variants! {
        "avx512f,fma" => forward_avx512, backward_avx512, both_avx512;
        "avx2,fma" => forward_avx2, backward_avx2, both_avx2;
        => forward_portable, backward_portable, both_portable;
    }

    /// gelu(x) elementwise with `isa` (which must be [`Isa::supported`]).
    pub(super) fn forward(isa: Isa, x: &[f32]) -> Vec<f32> {
        assert!(isa.supported());
        // SAFETY: the instruction set was checked just above.
        unsafe {
            match isa {
                Isa::Avx512 => forward_avx512(x),
                Isa::Avx2 => forward_avx2(x),
                Isa::Portable => forward_portable(x),
            }
        }
    }

    /// (gelu(x), gelu′(x)) elementwise with `isa` (which must be [`Isa::supported`]).
    pub(super) fn with_slope(isa: Isa, x: &[f32]) -> (Vec<f32>, Vec<f32>) {
        assert!(isa.supported());
        // SAFETY: the instruction set was checked just above.
        unsafe {
            match isa {
                Isa::Avx512 => both_avx512(x),
                Isa::Avx2 => both_avx2(x),
                Isa::Portable => both_portable(x),
            }
        }
    }

    /// g ⊙ gelu′(z) elementwise with `isa` (which must be [`Isa::supported`]).
    pub(super) fn backward(isa: Isa, z: &[f32], g: &[f32]) -> Vec<f32> {
        assert!(isa.supported() && z.len() == g.len());
        // SAFETY: the instruction set was checked just above.
        unsafe {
            match isa {
                Isa::Avx512 => backward_avx512(z, g),
                Isa::Avx2 => backward_avx2(z, g),
                Isa::Portable => backward_portable(z, g),
            }
        }
    }
}

fn contiguous<'a, T>(data: &'a [T], layout: &Layout, op: &str) -> candle_core::Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// A custom op's CPU forward over a contiguous f32 or f64 input, elementwise (same shape out).
fn elementwise(
    s: &CpuStorage,
    l: &Layout,
    op: &str,
    f32s: impl FnOnce(&[f32]) -> Vec<f32>,
    f64s: impl FnOnce(&[f64]) -> Vec<f64>,
) -> candle_core::Result<(CpuStorage, Shape)> {
    let out = match s {
        CpuStorage::F32(v) => CpuStorage::F32(f32s(contiguous(v, l, op)?)),
        CpuStorage::F64(v) => CpuStorage::F64(f64s(contiguous(v, l, op)?)),
        other => candle_core::bail!("{op}: unsupported dtype {:?}", other.dtype()),
    };
    Ok((out, l.shape().clone()))
}

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "gyro-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        elementwise(
            s,
            l,
            self.name(),
            |x| gelu_loops::forward(gelu_loops::best(), x),
            |x| x.iter().map(|&x| gelu_f64(x)).collect(),
        )
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(gelu_backward_raw(arg, grad_res)?))
    }
}

/// `grad ⊙ gelu′(z)` in one pass; its backward is an error (see the module documentation).
struct GeluBackwardOp;

impl CustomOp2 for GeluBackwardOp {
    fn name(&self) -> &'static str {
        "gyro-gelu-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "gelu backward: shapes {:?} and {:?} differ",
                l1.shape(),
                l2.shape()
            );
        }
        let name = self.name();
        let out = match (s1, s2) {
            (CpuStorage::F32(z), CpuStorage::F32(g)) => CpuStorage::F32(gelu_loops::backward(
                gelu_loops::best(),
                contiguous(z, l1, name)?,
                contiguous(g, l2, name)?,
            )),
            (CpuStorage::F64(z), CpuStorage::F64(g)) => CpuStorage::F64(
                contiguous(z, l1, name)?
                    .iter()
                    .zip(contiguous(g, l2, name)?)
                    .map(|(&z, &g)| g * gelu_deriv_f64(z))
                    .collect(),
            ),
            _ => candle_core::bail!(
                "gelu backward: unsupported dtypes {:?}, {:?}",
                s1.dtype(),
                s2.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
        _: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        candle_core::bail!("second derivatives through the fused GELU are not supported (use Activation::Relu or candle's gelu)")
    }
}

fn gelu_backward_raw(z: &Tensor, grad: &Tensor) -> candle_core::Result<Tensor> {
    if !z.device().is_cpu() {
        return candle_gelu_backward(z, grad);
    }
    z.contiguous()?
        .apply_op2(&grad.contiguous()?, GeluBackwardOp)
}

/// The derivative with tensor ops, exact constants, for non-CPU devices.
fn candle_gelu_backward(z: &Tensor, grad: &Tensor) -> candle_core::Result<Tensor> {
    let z2 = z.sqr()?;
    let t = ((z2.affine(GELU_A, 1.0)? * z)? * SQRT_2_OVER_PI)?.tanh()?;
    let left = t.affine(0.5, 0.5)?;
    let right = ((z * t.sqr()?.affine(-1.0, 1.0)?)? * z2.affine(3.0 * GELU_A, 1.0)?)?;
    grad * (left + (right * (0.5 * SQRT_2_OVER_PI))?)?
}

/// GELU in its tanh form, 0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³))), with an exact one-pass backward.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return x.gelu().ctx("gelu");
    }
    x.contiguous().and_then(|x| x.apply_op1(GeluOp)).ctx("gelu")
}

/// `grad ⊙ gelu′(z)`: the backward of [`gelu`] as a plain op, for hand-written reverse passes.
pub fn gelu_backward(z: &Tensor, grad: &Tensor) -> Result<Tensor> {
    gelu_backward_raw(z, grad).ctx("gelu backward")
}

/// (gelu(z), gelu′(z)) from one tanh per element, for hand-written reverse passes that keep the
/// slope rather than z: the same bits as [`gelu`], and as the factor [`gelu_backward`] multiplies
/// the gradient by. The slope is never tracked; the activations are when z is (then by [`gelu`]).
pub fn gelu_with_slope(z: &Tensor) -> Result<(Tensor, Tensor)> {
    let fused = z.device().is_cpu() && z.dtype() == DType::F32 && !z.track_op();
    if !fused {
        let slope = gelu_backward(&z.detach(), &z.ones_like().ctx("gelu slope")?)?;
        return Ok((gelu(z)?, slope));
    }
    let z = z.contiguous().ctx("gelu")?;
    let (y, slope) = {
        let (storage, layout) = z.storage_and_layout();
        let candle_core::Storage::Cpu(CpuStorage::F32(v)) = &*storage else {
            return Err(crate::error::invalid("gelu: an f32 CPU tensor expected"));
        };
        let x = contiguous(v, layout, "gelu").ctx("gelu")?;
        gelu_loops::with_slope(gelu_loops::best(), x)
    };
    let as_tensor = |v: Vec<f32>| Tensor::from_vec(v, z.shape(), z.device()).ctx("gelu");
    Ok((as_tensor(y)?, as_tensor(slope)?))
}

/// max(z, 0), differentiable: candle's ReLU (the same bits forward and backward, 1 at the kink
/// as candle has it), with the backward's mask built in one pass instead of candle's comparison
/// against a zeros tensor (a third of an SAC update's time at 64×2 went there).
pub fn relu(z: &Tensor) -> Result<Tensor> {
    if !(z.device().is_cpu() && matches!(z.dtype(), DType::F32 | DType::F64)) {
        return z.relu().ctx("relu");
    }
    z.contiguous().and_then(|z| z.apply_op1(ReluOp)).ctx("relu")
}

struct ReluOp;

impl CustomOp1 for ReluOp {
    fn name(&self) -> &'static str {
        "gyro-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        elementwise(
            s,
            l,
            self.name(),
            |x| x.iter().map(|x| x.max(0.0)).collect(),
            |x| x.iter().map(|x| x.max(0.0)).collect(),
        )
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // A constant mask times the gradient, as candle's own backward: a second derivative
        // through it is candle's too.
        let mask = step_mask::<false>(arg)?;
        Ok(Some(grad_res.mul(&mask)?))
    }
}

/// 1[z > 0] (`STRICT`) or 1[z ≥ 0] in z's dtype (f32 or f64 on the CPU), in one branch-free pass.
fn step_mask<const STRICT: bool>(z: &Tensor) -> candle_core::Result<Tensor> {
    let z = z.detach().contiguous()?;
    let (storage, layout) = z.storage_and_layout();
    let (shape, dev) = (z.shape(), z.device());
    match &*storage {
        candle_core::Storage::Cpu(CpuStorage::F32(v)) => {
            let m: Vec<f32> = contiguous(v, layout, "relu mask")?
                .iter()
                .map(|&x| (if STRICT { x > 0.0 } else { x >= 0.0 }) as u8 as f32)
                .collect();
            Tensor::from_vec(m, shape, dev)
        }
        candle_core::Storage::Cpu(CpuStorage::F64(v)) => {
            let m: Vec<f64> = contiguous(v, layout, "relu mask")?
                .iter()
                .map(|&x| (if STRICT { x > 0.0 } else { x >= 0.0 }) as u8 as f64)
                .collect();
            Tensor::from_vec(m, shape, dev)
        }
        _ => candle_core::bail!("relu mask: an f32 or f64 CPU tensor expected"),
    }
}

/// `grad ⊙ 1[z > 0]`: the backward of ReLU for hand-written passes (0 at the kink).
pub fn relu_backward(z: &Tensor, grad: &Tensor) -> Result<Tensor> {
    grad.mul(&relu_slope(z)?).ctx("relu backward")
}

/// `1[z > 0]` in z's dtype: ReLU's derivative (0 at the kink).
pub fn relu_slope(z: &Tensor) -> Result<Tensor> {
    if z.device().is_cpu() && matches!(z.dtype(), DType::F32 | DType::F64) {
        return step_mask::<true>(z).ctx("relu slope");
    }
    z.gt(0.0)
        .and_then(|m| m.to_dtype(z.dtype()))
        .ctx("relu slope")
}

/// softplus(x) = log(1 + eˣ), computed as max(x, 0) + log(1 + e^(−|x|)) so it neither overflows
/// nor loses the linear tail (differentiable through candle's autograd).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    let tail = x
        .abs()
        .and_then(|a| a.neg())
        .and_then(|a| a.exp())
        .and_then(|e| e.affine(1.0, 1.0))
        .and_then(|e| e.log())
        .ctx("softplus tail")?;
    x.relu().and_then(|r| r + tail).ctx("softplus")
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn xs64() -> Tensor {
        let v: Vec<f64> = (-40..=40).map(|i| i as f64 * 0.15).collect();
        Tensor::from_vec(v, 81, &Device::Cpu).unwrap()
    }

    #[test]
    fn relu_is_candles_relu_forward_and_backward_bit_for_bit() {
        let dev = Device::Cpu;
        let mut v: Vec<f32> = (-50..50).map(|i| i as f32 * 0.37).collect();
        v.extend([0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, 1e-30, -1e-30]);
        let n = v.len();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        let g = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let ours = Var::from_tensor(&Tensor::from_vec(v.clone(), n, &dev).unwrap()).unwrap();
        let theirs = Var::from_tensor(&Tensor::from_vec(v, n, &dev).unwrap()).unwrap();
        let (y, y_ref) = (
            relu(ours.as_tensor()).unwrap(),
            theirs.as_tensor().relu().unwrap(),
        );
        assert_eq!(bits(&y), bits(&y_ref));
        let go = (y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let gt = (y_ref * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let (go, gt) = (
            go.get(ours.as_tensor()).unwrap(),
            gt.get(theirs.as_tensor()).unwrap(),
        );
        assert_eq!(bits(go), bits(gt));
        // The hand-written slope is 0 at the kink; in f64 as well.
        let z = Tensor::new(&[-1.0f64, 0.0, 2.0], &dev).unwrap();
        assert_eq!(
            relu_slope(&z).unwrap().to_vec1::<f64>().unwrap(),
            [0.0, 0.0, 1.0]
        );
    }

    #[test]
    fn fast_tanh_and_f32_gelu_are_accurate() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((tanh_f32(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < 6e-7, "tanh error {worst}");
        assert_eq!(tanh_f32(1e30), tanh_f32(8.0));
        assert!(tanh_f32(f32::NAN).is_nan());
        let x = xs64().to_dtype(DType::F32).unwrap();
        let ours: Vec<f32> = gelu(&x).unwrap().to_vec1().unwrap();
        let exact: Vec<f64> = gelu(&xs64()).unwrap().to_vec1().unwrap();
        for (a, b) in ours.iter().zip(&exact) {
            assert!(
                (*a as f64 - b).abs() < 2e-6 * b.abs().max(1.0),
                "{a} vs {b}"
            );
        }
        let theirs: Vec<f32> = x.gelu().unwrap().to_vec1().unwrap();
        for (a, b) in ours.iter().zip(&theirs) {
            assert!(
                (a - b).abs() < 2e-6 * b.abs().max(1.0),
                "ours {a}, candle {b}"
            );
        }
    }

    #[test]
    fn every_instruction_set_gives_the_portable_gelu_bits() {
        use gelu_loops::{backward, forward, Isa};
        // Every lane position and remainder length, the clamp, signed zeros, NaN and infinities.
        let mut x: Vec<f32> = (-4000..4000).map(|i| i as f32 * 3.7e-3).collect();
        x.extend([
            0.0,
            -0.0,
            9.0,
            -9.0,
            1e30,
            -1e30,
            f32::INFINITY,
            f32::NAN,
            1e-40,
        ]);
        let g: Vec<f32> = x.iter().map(|v| (v * 1.3).sin()).collect();
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        for len in [0, 1, 7, 8, 15, 17, 33, x.len()] {
            let want_f = bits(&forward(Isa::Portable, &x[..len]));
            let want_b = bits(&backward(Isa::Portable, &x[..len], &g[..len]));
            for isa in [Isa::Avx2, Isa::Avx512]
                .into_iter()
                .filter(|i| i.supported())
            {
                assert_eq!(
                    bits(&forward(isa, &x[..len])),
                    want_f,
                    "{isa:?} forward, {len}"
                );
                assert_eq!(
                    bits(&backward(isa, &x[..len], &g[..len])),
                    want_b,
                    "{isa:?} backward, {len}"
                );
            }
        }
        assert!(Isa::Portable.supported());
        // The one-pass pair is the forward and the derivative, bit for bit, on every ISA.
        let ones = vec![1f32; x.len()];
        for isa in [Isa::Portable, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.supported())
        {
            let (y, s) = gelu_loops::with_slope(isa, &x);
            assert_eq!(bits(&y), bits(&forward(Isa::Portable, &x)), "{isa:?} value");
            assert_eq!(
                bits(&s),
                bits(&backward(Isa::Portable, &x, &ones)),
                "{isa:?} slope"
            );
        }
        // And through tensors, the fused f32 path and the f64 fallback.
        let t = Tensor::from_vec(x.clone(), x.len(), &Device::Cpu).unwrap();
        let (y, s) = gelu_with_slope(&t).unwrap();
        let want_y: Vec<f32> = gelu(&t).unwrap().to_vec1().unwrap();
        let want_s: Vec<f32> = gelu_backward(&t, &t.ones_like().unwrap())
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(bits(&y.to_vec1::<f32>().unwrap()), bits(&want_y));
        assert_eq!(bits(&s.to_vec1::<f32>().unwrap()), bits(&want_s));
        let (y64, s64) = gelu_with_slope(&xs64()).unwrap();
        let ones64 = xs64().ones_like().unwrap();
        assert_eq!(
            y64.to_vec1::<f64>().unwrap(),
            gelu(&xs64()).unwrap().to_vec1::<f64>().unwrap()
        );
        assert_eq!(
            s64.to_vec1::<f64>().unwrap(),
            gelu_backward(&xs64(), &ones64)
                .unwrap()
                .to_vec1::<f64>()
                .unwrap()
        );
    }

    #[test]
    fn gelu_gradient_matches_central_differences_in_f64() {
        let x = xs64();
        let v = Var::from_tensor(&x).unwrap();
        let grads = gelu(v.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g: Vec<f64> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
        let xv: Vec<f64> = x.to_vec1().unwrap();
        let eps = 1e-6;
        for (xi, gi) in xv.iter().zip(&g) {
            let fd = (gelu_f64(xi + eps) - gelu_f64(xi - eps)) / (2.0 * eps);
            assert!((fd - gi).abs() < 1e-8, "x = {xi}: fd {fd}, grad {gi}");
        }
        // the tensor-op fallback agrees with the fused kernel
        let ones = x.ones_like().unwrap();
        let fb: Vec<f64> = candle_gelu_backward(&x, &ones).unwrap().to_vec1().unwrap();
        for (a, b) in fb.iter().zip(&g) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn second_derivative_through_gelu_is_an_error_not_a_wrong_number() {
        let x = xs64();
        let v = Var::from_tensor(&x).unwrap();
        let ones = x.ones_like().unwrap();
        // first order is fine and builds no graph when nothing is tracked
        let plain = gelu_backward(&x, &ones).unwrap();
        assert!(plain.backward().is_ok());
        // differentiating the derivative is refused
        let g = gelu_backward(v.as_tensor(), &ones).unwrap();
        let e = g.sum_all().unwrap().backward().unwrap_err().to_string();
        assert!(e.contains("second derivatives"), "{e}");
    }

    #[test]
    fn softplus_is_stable_and_its_gradient_is_the_sigmoid() {
        let x = Tensor::new(&[-80.0f64, -30.0, -1.0, 0.0, 2.0, 30.0, 80.0], &Device::Cpu).unwrap();
        let v = Var::from_tensor(&x).unwrap();
        let y = softplus(v.as_tensor()).unwrap();
        let yv: Vec<f64> = y.to_vec1().unwrap();
        let g: Vec<f64> = y
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .to_vec1()
            .unwrap();
        for ((xi, yi), gi) in x.to_vec1::<f64>().unwrap().iter().zip(&yv).zip(&g) {
            let exact = xi.max(0.0) + (-xi.abs()).exp().ln_1p();
            assert!(
                (yi - exact).abs() <= 1e-12 * exact.max(1.0),
                "softplus({xi}) = {yi}"
            );
            let sig = 1.0 / (1.0 + (-xi).exp());
            assert!(
                (gi - sig).abs() < 1e-12,
                "softplus'({xi}) = {gi}, sigmoid {sig}"
            );
        }
        let x32 = Tensor::new(&[-100.0f32, 100.0], &Device::Cpu).unwrap();
        let y32: Vec<f32> = softplus(&x32).unwrap().to_vec1().unwrap();
        assert!(y32.iter().all(|v| v.is_finite()));
        assert_eq!(y32[1], 100.0);
    }

    #[test]
    fn relu_backward_masks() {
        let z = Tensor::new(&[-1.0f32, 0.0, 2.0], &Device::Cpu).unwrap();
        let g = Tensor::new(&[5.0f32, 5.0, 5.0], &Device::Cpu).unwrap();
        assert_eq!(
            relu_backward(&z, &g).unwrap().to_vec1::<f32>().unwrap(),
            vec![0.0, 0.0, 5.0]
        );
    }
}
