//! Seeded random tensors: every noise draw, initial weight and minibatch of a run comes from the
//! run's own [`RunRng`] (spec §0), never from candle's unseedable device RNG.
//!
//! Values are drawn in f64 and rounded to the tensor's dtype, so an F32 and an F64 tensor drawn
//! from the same RNG state hold the same numbers up to rounding (the f64 gradient checks rely on it).

use candle_core::{DType, Device, Shape, Tensor};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::error::{ensure, Context, Result};

/// The run's random number generator (the simulator's generator too).
pub type RunRng = rand_xoshiro::Xoshiro256PlusPlus;

/// A [`RunRng`] from a seed.
pub fn seeded(seed: u64) -> RunRng {
    RunRng::seed_from_u64(seed)
}

/// A tensor built from f64 values, rounded to `dtype` (F32 or F64).
pub fn tensor_from_f64(
    values: Vec<f64>,
    shape: impl Into<Shape>,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    ensure!(
        values.len() == shape.elem_count(),
        "{} values cannot fill a tensor of shape {:?}",
        values.len(),
        shape.dims()
    );
    let t = match dtype {
        DType::F64 => Tensor::from_vec(values, shape, device),
        DType::F32 => Tensor::from_vec(
            values.into_iter().map(|v| v as f32).collect::<Vec<f32>>(),
            shape,
            device,
        ),
        other => {
            return Err(crate::error::invalid(format!(
                "unsupported dtype {other:?} (F32 or F64)"
            )))
        }
    };
    t.ctx("building a tensor")
}

/// Standard normal draws N(0, 1) of the given shape.
pub fn normal<R: Rng + ?Sized>(
    rng: &mut R,
    shape: impl Into<Shape>,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let values = (0..shape.elem_count())
        .map(|_| rng.sample::<f64, _>(StandardNormal))
        .collect();
    tensor_from_f64(values, shape, dtype, device)
}

/// Uniform draws on [lo, hi).
pub fn uniform<R: Rng + ?Sized>(
    rng: &mut R,
    lo: f64,
    hi: f64,
    shape: impl Into<Shape>,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    ensure!(
        lo.is_finite() && hi.is_finite() && lo <= hi,
        "uniform range [{lo}, {hi}) is not a finite interval"
    );
    let shape = shape.into();
    let values = (0..shape.elem_count())
        .map(|_| lo + (hi - lo) * rng.random::<f64>())
        .collect();
    tensor_from_f64(values, shape, dtype, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_tensor_and_dtypes_agree() {
        let dev = Device::Cpu;
        let a = normal(&mut seeded(7), (3, 4), DType::F32, &dev).unwrap();
        let b = normal(&mut seeded(7), (3, 4), DType::F32, &dev).unwrap();
        let c = normal(&mut seeded(7), (3, 4), DType::F64, &dev).unwrap();
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let c: Vec<f64> = c.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b);
        for (x, y) in a.iter().zip(&c) {
            assert_eq!(*x, *y as f32);
        }
        let d = normal(&mut seeded(8), (3, 4), DType::F32, &dev).unwrap();
        assert_ne!(a, d.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    }

    #[test]
    fn bad_arguments_are_errors() {
        let dev = Device::Cpu;
        assert!(uniform(&mut seeded(1), 1.0, 0.0, 3, DType::F32, &dev).is_err());
        assert!(normal(&mut seeded(1), 3, DType::U8, &dev).is_err());
        assert!(tensor_from_f64(vec![1.0; 5], (2, 3), DType::F32, &dev).is_err());
    }
}
