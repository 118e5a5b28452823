//! Row lanes: one update's batch run as two halves, one per core, whose gradients merge into the
//! whole batch's.
//!
//! Every loss of the off-policy updates here is a mean over the batch's rows of a function of one
//! row and of parameters fixed during the step, so the batch's gradient is the row-weighted sum of
//! the halves' gradients: Σ_l (n_l / n)·∇ mean_l. At the gyroscope's sizes (64–128 units, 256
//! rows) a product is too small to split across cores by itself, while a half batch costs well
//! over half a whole one's time; two lanes of rows use both cores with one hand-off per phase.
//!
//! The split depends on the number of rows alone, never on the machine's threads, so a seed gives
//! the same numbers everywhere.

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor};

use super::fork;
use crate::error::{Context, Result};
use crate::optim::cpu_f32;
use crate::params::ParamStore;

/// Rows below which an update is not split: at 64×2 a 32-row half still gains from the second
/// core, smaller ones lose it to the hand-off.
pub const MIN_LANE_ROWS: usize = 32;

/// The row ranges (start, len) of an update's lanes: two halves (the first the larger) from
/// 2·[`MIN_LANE_ROWS`] rows on, the whole batch below.
pub fn row_lanes(rows: usize) -> Vec<(usize, usize)> {
    if rows >= 2 * MIN_LANE_ROWS {
        let first = rows.div_ceil(2);
        vec![(0, first), (first, rows - first)]
    } else {
        vec![(0, rows)]
    }
}

/// Runs `lane(start, len)` for each of [`row_lanes`]`(rows)`, the two halves at once (the second
/// on the fork helper), and returns each result with its row count.
pub fn in_lanes<T: Send>(
    what: &str,
    rows: usize,
    lane: impl Fn(usize, usize) -> Result<T> + Sync,
) -> Result<Vec<(usize, T)>> {
    match row_lanes(rows).as_slice() {
        &[(s1, n1), (s2, n2)] => {
            let (first, second) = fork(what, || lane(s1, n1), || lane(s2, n2));
            Ok(vec![(n1, first?), (n2, second?)])
        }
        _ => Ok(vec![(rows, lane(0, rows)?)]),
    }
}

/// Σ_l w_l·g_l for every parameter of `stores` that has a gradient in some lane,
/// w_l = (rows of lane l) / (rows of all lanes): the lanes' means become the batch's mean. One
/// lane's gradients are returned as they are.
pub fn merge_lane_grads<'a>(
    lanes: impl IntoIterator<Item = (usize, &'a GradStore)>,
    stores: &[&ParamStore],
) -> Result<GradStore> {
    let lanes: Vec<(usize, &GradStore)> = lanes.into_iter().collect();
    let total: usize = lanes.iter().map(|(rows, _)| rows).sum();
    let mut merged = GradStore::default();
    for store in stores {
        for (name, var) in store.iter() {
            let ctx = || format!("merging the lanes' gradients of {name}");
            let parts: Vec<(f64, &Tensor)> = lanes
                .iter()
                .filter_map(|(rows, grads)| {
                    let g = grads.get(var.as_tensor())?;
                    Some((*rows as f64 / total as f64, g))
                })
                .collect();
            let sum = match parts.as_slice() {
                [] => continue,
                _ if lanes.len() == 1 => parts[0].1.clone(),
                _ => match fused_weighted_sum(&parts).with_ctx(ctx)? {
                    Some(sum) => sum,
                    None => {
                        let mut sum: Option<Tensor> = None;
                        for (w, g) in &parts {
                            let g = g.affine(*w, 0.0).with_ctx(ctx)?;
                            sum = Some(match sum {
                                None => g,
                                Some(s) => (s + g).with_ctx(ctx)?,
                            });
                        }
                        sum.expect("at least one part")
                    }
                },
            };
            merged.insert(var.as_tensor(), sum.detach());
        }
    }
    Ok(merged)
}

/// Σ_l w_l·g_l over f32 CPU tensors of one shape in one pass, as the composition computes it:
/// candle's `g.affine(w, 0)` is `g·f32(w) + 0`, the sum is taken in lane order. `None` for other
/// tensors.
fn fused_weighted_sum(parts: &[(f64, &Tensor)]) -> candle_core::Result<Option<Tensor>> {
    let (_, first) = parts[0];
    let plain =
        |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu() && t.shape() == first.shape();
    if !parts.iter().all(|(_, g)| plain(g)) {
        return Ok(None);
    }
    let guards: Vec<_> = parts.iter().map(|(_, g)| g.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(parts.len());
    for (storage, layout) in &guards {
        let Some(x) = cpu_f32(storage, layout) else {
            return Ok(None);
        };
        slices.push(x);
    }
    let weights: Vec<f32> = parts.iter().map(|(w, _)| *w as f32).collect();
    let mut sum: Vec<f32> = slices[0].iter().map(|&g| g * weights[0] + 0.0).collect();
    for (x, &w) in slices[1..].iter().zip(&weights[1..]) {
        for (s, &g) in sum.iter_mut().zip(*x) {
            *s += g * w + 0.0;
        }
    }
    Tensor::from_vec(sum, first.shape(), first.device()).map(Some)
}

/// Σ_l (n_l / n)·value_l: a per-lane mean over rows as the batch's mean.
pub fn lane_mean<T>(lanes: &[(usize, T)], value: impl Fn(&T) -> f64) -> f64 {
    let total: usize = lanes.iter().map(|(rows, _)| rows).sum();
    lanes
        .iter()
        .map(|(rows, lane)| *rows as f64 / total as f64 * value(lane))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, seeded};
    use candle_core::{DType, Device};

    #[test]
    fn lanes_cover_the_rows_once() {
        assert_eq!(row_lanes(1), vec![(0, 1)]);
        assert_eq!(row_lanes(63), vec![(0, 63)]);
        assert_eq!(row_lanes(64), vec![(0, 32), (32, 32)]);
        assert_eq!(row_lanes(71), vec![(0, 36), (36, 35)]);
        for rows in 1..300 {
            let lanes = row_lanes(rows);
            let mut next = 0;
            for (start, len) in lanes {
                assert_eq!(start, next);
                assert!(len >= 1);
                next += len;
            }
            assert_eq!(next, rows);
        }
    }

    /// The one-pass weighted sum is the composition of affines and adds it replaces, bit for
    /// bit, for two and three lanes of unequal weights; other tensors take the composition.
    #[test]
    fn the_fused_merge_is_the_composition_bit_for_bit() {
        let dev = Device::Cpu;
        let mut rng = seeded(9);
        let parts: Vec<Tensor> = (0..3)
            .map(|_| normal(&mut rng, (7, 33), DType::F32, &dev).unwrap())
            .collect();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        for weights in [vec![129.0 / 257.0, 128.0 / 257.0], vec![0.3, 0.5, 0.2]] {
            let parts: Vec<(f64, &Tensor)> = weights.iter().copied().zip(&parts).collect();
            let mut want: Option<Tensor> = None;
            for (w, g) in &parts {
                let g = g.affine(*w, 0.0).unwrap();
                want = Some(match want {
                    None => g,
                    Some(s) => (s + g).unwrap(),
                });
            }
            let got = fused_weighted_sum(&parts).unwrap().unwrap();
            assert_eq!(bits(&got), bits(&want.unwrap()), "{weights:?}");
        }
        let g64 = parts[0].to_dtype(DType::F64).unwrap();
        assert!(fused_weighted_sum(&[(0.5, &g64), (0.5, &g64)])
            .unwrap()
            .is_none());
        let other = normal(&mut rng, (33, 7), DType::F32, &dev)
            .unwrap()
            .t()
            .unwrap();
        assert!(fused_weighted_sum(&[(0.5, &parts[0]), (0.5, &other)])
            .unwrap()
            .is_none());
    }

    /// The merged gradient of per-lane means is the whole batch's, and `lane_mean` its mean.
    #[test]
    fn merged_lane_gradients_are_the_batchs() {
        let dev = Device::Cpu;
        let mut rng = seeded(4);
        let mut store = ParamStore::cpu_f32();
        let w = store
            .insert("w", &normal(&mut rng, (3, 2), DType::F32, &dev).unwrap())
            .unwrap();
        let x = normal(&mut rng, (71, 3), DType::F32, &dev).unwrap();
        let loss = |x: &Tensor| x.matmul(w.as_tensor())?.sqr()?.mean_all();
        let whole = loss(&x).unwrap();
        let want = whole.backward().unwrap();
        let lanes = in_lanes("test lanes", 71, |start, len| {
            let l = loss(&x.narrow(0, start, len)?)?;
            Ok((l.backward()?, l.to_scalar::<f32>()? as f64))
        })
        .unwrap();
        assert_eq!(lanes.len(), 2);
        let merged = merge_lane_grads(lanes.iter().map(|(n, l)| (*n, &l.0)), &[&store]).unwrap();
        let (got, want) = (
            merged.get(w.as_tensor()).unwrap().flatten_all().unwrap(),
            want.get(w.as_tensor()).unwrap().flatten_all().unwrap(),
        );
        for (g, e) in got
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(want.to_vec1::<f32>().unwrap())
        {
            assert!((g - e).abs() <= 1e-5 * (1.0 + e.abs()), "{g} vs {e}");
        }
        let mean = lane_mean(&lanes, |l| l.1);
        let whole = whole.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (mean - whole).abs() < 1e-5 * whole.abs(),
            "{mean} vs {whole}"
        );
    }
}
