//! LayerNorm over the last axis for the networks' hand-written passes: candle's
//! `candle_nn::ops::layer_norm_slow`, bit for bit, in one pass per row.
//!
//! candle composes LayerNorm of about ten tensor operations (two row sums, a broadcast
//! subtraction, division, product and sum, a square root, …), each a pass over the activations
//! with an allocation of its own, and its backward of eight more. At the critics' sizes (64–256
//! units, 128-row lanes) those passes cost more than the arithmetic: 7 % of a TRQAM 64×2
//! update. [`layer_norm_taped`] and [`layer_norm_backward`] compute the same operations row by
//! row, in candle's order and rounding — its row sum (`vec_sum`: four 8-lane accumulators
//! over 32-element steps, combined pairwise, the tail added in turn; plain order without AVX2),
//! its `x / n` as `x · f32(1/n) + 0` — so the numbers do not depend on which path ran (tested
//! against the composition on every shape class). Tensors that are tracked, not f32, not on the
//! CPU, or of other layouts take the composition.

use candle_core::{DType, Storage, Tensor, D};

/// Errors as candle's, so callers add their context as to any tensor operation.
type Result<T> = candle_core::Result<T>;

fn invalid(message: &str) -> candle_core::Error {
    candle_core::Error::Msg(message.to_string())
}

/// ε of every LayerNorm (PyTorch's default), as candle's `layer_norm_slow` takes it.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// LayerNorm's output (x̂·γ + β), with x̂ = (x − mean)/σ and 1/σ (shape `[.., 1]`) for the
/// reverse pass. `scale` and `bias` are `[h]`, or `[E, 1, h]` for an `[E, B, h]` ensemble.
pub fn layer_norm_taped(
    x: &Tensor,
    scale: &Tensor,
    bias: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    match Rows::of(&[x, scale, bias]).filter(|_| bias.dims() == scale.dims()) {
        Some(rows) => fused_forward(x, scale, bias, rows),
        None => composed_forward(x, scale, bias),
    }
}

/// LayerNorm's output alone, differentiable where the inputs are tracked (candle's op then).
pub fn layer_norm(x: &Tensor, scale: &Tensor, bias: &Tensor) -> Result<Tensor> {
    match Rows::of(&[x, scale, bias]).filter(|_| bias.dims() == scale.dims()) {
        Some(rows) => Ok(fused_forward(x, scale, bias, rows)?.0),
        None => candle_nn::ops::layer_norm_slow(x, scale, bias, LAYER_NORM_EPS),
    }
}

/// The input gradient of LayerNorm for the output gradient `g`:
/// (1/σ)·(ĝ − mean ĝ − x̂·mean(ĝ ⊙ x̂)), ĝ = g ⊙ γ.
pub fn layer_norm_backward(
    g: &Tensor,
    xhat: &Tensor,
    inv_std: &Tensor,
    scale: &Tensor,
) -> Result<Tensor> {
    let rows = Rows::of(&[g, scale, xhat]).filter(|_| {
        inv_std.dims().last() == Some(&1)
            && inv_std.elem_count() * g.dim(D::Minus1).unwrap_or(0) == g.elem_count()
            && Rows::of(&[inv_std]).is_some()
    });
    match rows {
        Some(rows) => fused_backward(g, xhat, inv_std, scale, rows),
        None => composed_backward(g, xhat, inv_std, scale),
    }
}

/// The operations of `layer_norm_slow`, keeping x̂ and 1/σ.
fn composed_forward(
    x: &Tensor,
    scale: &Tensor,
    bias: &Tensor,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let h = x.dim(D::Minus1)? as f64;
    let xc = x.broadcast_sub(&(x.sum_keepdim(D::Minus1)? / h)?)?;
    let var = (xc.sqr()?.sum_keepdim(D::Minus1)? / h)?;
    let std = (var + LAYER_NORM_EPS as f64)?.sqrt()?;
    let xhat = xc.broadcast_div(&std)?;
    let y = xhat.broadcast_mul(scale)?.broadcast_add(bias)?;
    Ok((y, xhat, std.recip()?))
}

fn composed_backward(
    g: &Tensor,
    xhat: &Tensor,
    inv_std: &Tensor,
    scale: &Tensor,
) -> candle_core::Result<Tensor> {
    let gh = g.broadcast_mul(scale)?;
    let m1 = gh.mean_keepdim(D::Minus1)?;
    let m2 = (&gh * xhat)?.mean_keepdim(D::Minus1)?;
    gh.broadcast_sub(&m1)?
        .sub(&xhat.broadcast_mul(&m2)?)?
        .broadcast_mul(inv_std)
}

/// How the fused passes walk their operands: `rows` rows of `width`, the rows of each scale
/// row block `block` long (all rows for a `[h]` scale, B for an ensemble's `[E, 1, h]`).
#[derive(Clone, Copy)]
struct Rows {
    rows: usize,
    width: usize,
    block: usize,
}

impl Rows {
    /// The walk of `[x, scale, …]` when the fused passes apply: f32 CPU tensors, none tracked,
    /// candle's row sum reproducible here, the first operand's layout matched by the others
    /// (a scale-shaped third operand, as a bias, or an x-shaped one).
    fn of(tensors: &[&Tensor]) -> Option<Rows> {
        if !sum_order_known() {
            return None;
        }
        let plain = |t: &Tensor| {
            t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op() && t.elem_count() > 0
        };
        if !tensors.iter().all(|t| plain(t)) {
            return None;
        }
        let x = tensors[0];
        let width = *x.dims().last()?;
        let rows = x.elem_count() / width;
        if tensors.len() == 1 {
            return Some(Rows {
                rows,
                width,
                block: rows,
            });
        }
        let scale = tensors[1];
        let block = match (x.dims(), scale.dims()) {
            (_, [h]) if *h == width => rows,
            ([e, b, h], [e2, 1, h2]) if e == e2 && h == h2 => *b,
            _ => return None,
        };
        let fits = |t: &Tensor| t.dims() == x.dims() || t.dims() == scale.dims();
        tensors[2..]
            .iter()
            .all(|t| fits(t))
            .then_some(Rows { rows, width, block })
    }

    /// The scale row of row `r`.
    fn member(&self, r: usize) -> usize {
        r / self.block
    }
}

/// Whether candle's row sum on this CPU is one [`RowSum`] reproduces: on x86_64 it sums f32
/// rows in AVX2 lanes where the CPU has AVX2 and in plain order where it has not; elsewhere
/// (NEON, wasm) its order is its own and the composition runs.
fn sum_order_known() -> bool {
    cfg!(target_arch = "x86_64")
}

/// candle's f32 row sum (`candle_core::cpu::vec_sum`) as this CPU runs it.
#[derive(Clone, Copy, Debug, PartialEq)]
enum RowSum {
    /// Four 8-lane accumulators over 32-element steps, combined as (a0 + a1) + (a2 + a3); the
    /// lanes folded as the two 4-lane halves' sum and two horizontal adds; the tail in turn.
    Avx2Lanes,
    /// One accumulator, element after element.
    Plain,
}

impl RowSum {
    /// The order candle takes here (it asks the CPU for AVX2 at run time, as this does).
    fn here() -> RowSum {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return RowSum::Avx2Lanes;
        }
        RowSum::Plain
    }
}

/// Σ row in plain order.
#[inline(always)]
fn plain_sum(row: &[f32]) -> f32 {
    let mut sum = 0f32;
    for v in row {
        sum += v;
    }
    sum
}

/// Σ row in candle's AVX2 lane order ([`RowSum::Avx2Lanes`]), in AVX2 registers.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn avx2_lanes_sum(row: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let steps = row.len() / 32;
    let mut acc = [_mm256_setzero_ps(); 4];
    for chunk in row.chunks_exact(32) {
        for (j, a) in acc.iter_mut().enumerate() {
            // SAFETY: 8 f32 from chunk[8j..8j + 8], inside the 32-element chunk.
            let v = unsafe { _mm256_loadu_ps(chunk.as_ptr().add(8 * j)) };
            *a = _mm256_add_ps(*a, v);
        }
    }
    let a = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    let halves = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
    let pairs = _mm_hadd_ps(halves, halves);
    let mut sum = _mm_cvtss_f32(_mm_hadd_ps(pairs, pairs));
    for v in &row[steps * 32..] {
        sum += v;
    }
    sum
}

/// The f32 elements of a contiguous CPU tensor's storage.
fn data<'a>(storage: &'a Storage, layout: &candle_core::Layout) -> Result<&'a [f32]> {
    crate::optim::cpu_f32(storage, layout)
        .ok_or_else(|| invalid("layer norm: a contiguous f32 CPU operand expected"))
}

fn tensor(v: Vec<f32>, like: &Tensor, dims: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, dims, like.device())
}

fn contiguous(t: &Tensor) -> Result<Tensor> {
    t.contiguous()
}

fn fused_forward(
    x: &Tensor,
    scale: &Tensor,
    bias: &Tensor,
    walk: Rows,
) -> Result<(Tensor, Tensor, Tensor)> {
    let Rows { rows, width, .. } = walk;
    let (xt, st, bt) = (contiguous(x)?, contiguous(scale)?, contiguous(bias)?);
    let ((xs, xl), (ss, sl), (bs, bl)) = (
        xt.storage_and_layout(),
        st.storage_and_layout(),
        bt.storage_and_layout(),
    );
    let (xd, scale, bias) = (data(&xs, xl)?, data(&ss, sl)?, data(&bs, bl)?);
    let (mut y, mut xhat, mut inv_std) = (
        vec![0f32; rows * width],
        vec![0f32; rows * width],
        vec![0f32; rows],
    );
    let out = (&mut y[..], &mut xhat[..], &mut inv_std[..]);
    match RowSum::here() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `here` found AVX2.
        RowSum::Avx2Lanes => unsafe { forward_rows_avx2(walk, xd, scale, bias, out) },
        _ => forward_rows::<PlainSum>(walk, xd, scale, bias, out),
    }
    let dims = x.dims();
    let mut row_dims = dims.to_vec();
    if let Some(last) = row_dims.last_mut() {
        *last = 1;
    }
    Ok((
        tensor(y, x, dims)?,
        tensor(xhat, x, dims)?,
        tensor(inv_std, x, &row_dims)?,
    ))
}

fn fused_backward(
    g: &Tensor,
    xhat: &Tensor,
    inv_std: &Tensor,
    scale: &Tensor,
    walk: Rows,
) -> Result<Tensor> {
    let Rows { rows, width, .. } = walk;
    let (gt, xt, it, st) = (
        contiguous(g)?,
        contiguous(xhat)?,
        contiguous(inv_std)?,
        contiguous(scale)?,
    );
    let ((gs, gl), (xs, xl), (is, il), (ss, sl)) = (
        gt.storage_and_layout(),
        xt.storage_and_layout(),
        it.storage_and_layout(),
        st.storage_and_layout(),
    );
    let (gd, xd, inv_std, scale) = (
        data(&gs, gl)?,
        data(&xs, xl)?,
        data(&is, il)?,
        data(&ss, sl)?,
    );
    let mut out = vec![0f32; rows * width];
    match RowSum::here() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `here` found AVX2.
        RowSum::Avx2Lanes => unsafe { backward_rows_avx2(walk, gd, xd, inv_std, scale, &mut out) },
        _ => backward_rows::<PlainSum>(walk, gd, xd, inv_std, scale, &mut out),
    }
    tensor(out, g, g.dims())
}

/// A row sum the row loops are compiled with.
trait SumRows {
    fn sum(row: &[f32]) -> f32;
}

struct PlainSum;

impl SumRows for PlainSum {
    #[inline(always)]
    fn sum(row: &[f32]) -> f32 {
        plain_sum(row)
    }
}

#[cfg(target_arch = "x86_64")]
struct Avx2LanesSum;

#[cfg(target_arch = "x86_64")]
impl SumRows for Avx2LanesSum {
    #[inline(always)]
    fn sum(row: &[f32]) -> f32 {
        // SAFETY: only the `_avx2` row loops, entered where the CPU has AVX2, use this sum.
        unsafe { avx2_lanes_sum(row) }
    }
}

/// The forward pass over the rows: y = x̂·γ + β, x̂ and 1/σ, in candle's operations.
#[inline(always)]
fn forward_rows<S: SumRows>(
    walk: Rows,
    xd: &[f32],
    scale: &[f32],
    bias: &[f32],
    (y, xhat, inv_std): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let width = walk.width;
    // `x / n` and `var + ε` are candle affines: v·f32(mul) + f32(add).
    let inv_n = (1.0 / width as f64) as f32;
    let mut squares = vec![0f32; width];
    let outputs = y
        .chunks_exact_mut(width)
        .zip(xhat.chunks_exact_mut(width))
        .zip(inv_std.iter_mut());
    for (r, (row, ((y, xhat), inv))) in xd.chunks_exact(width).zip(outputs).enumerate() {
        let m = walk.member(r);
        let gamma = &scale[m * width..(m + 1) * width];
        let beta = &bias[m * width..(m + 1) * width];
        let mean = S::sum(row) * inv_n + 0.0;
        // x̂ holds the centred row until σ is known.
        for ((c, s), v) in xhat.iter_mut().zip(squares.iter_mut()).zip(row) {
            *c = v - mean;
            *s = *c * *c;
        }
        let var = S::sum(&squares) * inv_n + 0.0;
        let std = (var * 1.0 + LAYER_NORM_EPS).sqrt();
        for (((n, y), g), b) in xhat.iter_mut().zip(y.iter_mut()).zip(gamma).zip(beta) {
            *n /= std;
            *y = *n * g + b;
        }
        *inv = std.recip();
    }
}

/// The backward pass over the rows: (1/σ)·(ĝ − mean ĝ − x̂·mean(ĝ ⊙ x̂)).
#[inline(always)]
fn backward_rows<S: SumRows>(
    walk: Rows,
    gd: &[f32],
    xd: &[f32],
    inv_std: &[f32],
    scale: &[f32],
    out: &mut [f32],
) {
    let width = walk.width;
    let inv_n = (1.0 / width as f64) as f32;
    let (mut gh, mut ghx) = (vec![0f32; width], vec![0f32; width]);
    let rows_in = gd.chunks_exact(width).zip(xd.chunks_exact(width));
    for (r, ((g_row, xh), out)) in rows_in.zip(out.chunks_exact_mut(width)).enumerate() {
        let m = walk.member(r);
        let gamma = &scale[m * width..(m + 1) * width];
        for ((h, hx), ((gv, s), x)) in gh
            .iter_mut()
            .zip(ghx.iter_mut())
            .zip(g_row.iter().zip(gamma).zip(xh))
        {
            *h = gv * s;
            *hx = *h * x;
        }
        let m1 = S::sum(&gh) * inv_n + 0.0;
        let m2 = S::sum(&ghx) * inv_n + 0.0;
        for ((o, h), x) in out.iter_mut().zip(&gh).zip(xh) {
            *o = ((h - m1) - x * m2) * inv_std[r];
        }
    }
}

// The row loops compiled for AVX2: candle's lane-order sum in registers, and the elementwise
// arithmetic (each operation correctly rounded, none fused) eight lanes at a time — the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn forward_rows_avx2(
    walk: Rows,
    xd: &[f32],
    scale: &[f32],
    bias: &[f32],
    out: (&mut [f32], &mut [f32], &mut [f32]),
) {
    forward_rows::<Avx2LanesSum>(walk, xd, scale, bias, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn backward_rows_avx2(
    walk: Rows,
    gd: &[f32],
    xd: &[f32],
    inv_std: &[f32],
    scale: &[f32],
    out: &mut [f32],
) {
    backward_rows::<Avx2LanesSum>(walk, gd, xd, inv_std, scale, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn random(shape: &[usize], seed: u64, spread: f32) -> Tensor {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| rng.random_range(-1.0f32..1.0) * spread + 0.3)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.into_iter().map(f32::to_bits).collect()
    }

    /// Widths around candle's 32-element steps and 8-element lanes, a single network's `[h]`
    /// parameters and an ensemble's `[E, 1, h]`.
    #[test]
    fn the_fused_passes_are_candles_composition_bit_for_bit() {
        assert!(sum_order_known() || !cfg!(target_arch = "x86_64"));
        for width in [1, 7, 8, 31, 32, 33, 64, 100, 128, 256, 300] {
            for ensemble in [false, true] {
                let (x_dims, p_dims) = if ensemble {
                    (vec![3, 5, width], vec![3, 1, width])
                } else {
                    (vec![17, width], vec![width])
                };
                let seed = width as u64 * 2 + ensemble as u64;
                let x = random(&x_dims, seed, 3.0);
                let (scale, bias) = (
                    random(&p_dims, seed + 1, 1.0),
                    random(&p_dims, seed + 2, 1.0),
                );
                let g = random(&x_dims, seed + 3, 2.0);
                let (y, xhat, inv) = layer_norm_taped(&x, &scale, &bias).unwrap();
                let (y0, xhat0, inv0) = composed_forward(&x, &scale, &bias).unwrap();
                let what = format!("width {width}, ensemble {ensemble}");
                assert_eq!(bits(&y), bits(&y0), "{what}: output");
                assert_eq!(bits(&xhat), bits(&xhat0), "{what}: x̂");
                assert_eq!(inv.dims(), inv0.dims(), "{what}");
                assert_eq!(bits(&inv), bits(&inv0), "{what}: 1/σ");
                let slow =
                    candle_nn::ops::layer_norm_slow(&x, &scale, &bias, LAYER_NORM_EPS).unwrap();
                assert_eq!(
                    bits(&layer_norm(&x, &scale, &bias).unwrap()),
                    bits(&slow),
                    "{what}"
                );
                let gx = layer_norm_backward(&g, &xhat, &inv, &scale).unwrap();
                let gx0 = composed_backward(&g, &xhat0, &inv0, &scale).unwrap();
                assert_eq!(bits(&gx), bits(&gx0), "{what}: input gradient");
            }
        }
    }

    /// candle's AVX2 lane order written out element by element: the oracle of the vector sum.
    struct LanesOneByOne;

    impl SumRows for LanesOneByOne {
        fn sum(row: &[f32]) -> f32 {
            let steps = row.len() / 32 * 32;
            let mut acc = [[0f32; 8]; 4];
            for chunk in row[..steps].chunks_exact(32) {
                for (j, lanes) in acc.iter_mut().enumerate() {
                    for (l, a) in lanes.iter_mut().enumerate() {
                        *a += chunk[8 * j + l];
                    }
                }
            }
            let x = |j: usize, l: usize| acc[j][l];
            let x0: [f32; 8] = std::array::from_fn(|l| (x(0, l) + x(1, l)) + (x(2, l) + x(3, l)));
            let t0: [f32; 4] = std::array::from_fn(|l| x0[l] + x0[l + 4]);
            let mut sum = (t0[0] + t0[1]) + (t0[2] + t0[3]);
            for v in &row[steps..] {
                sum += v;
            }
            sum
        }
    }

    /// The AVX2 row loops (vector sum, the elementwise arithmetic in 8 lanes) give the bits of
    /// the portable loops with candle's lane order summed one element at a time, and the plain
    /// order is the sequential sum; rows of every length around the 8- and 32-element steps.
    #[test]
    fn the_avx2_row_loops_are_the_portable_ones_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            for width in (1..=100).chain([127, 128, 129, 255, 256, 300]) {
                let rows = 6;
                let walk = Rows {
                    rows,
                    width,
                    block: 3,
                };
                let v = |seed, n| bits_of(&random(&[n], seed, 3.0));
                let (x, scale, bias, g) = (
                    v(width as u64, rows * width),
                    v(width as u64 + 1, 2 * width),
                    v(width as u64 + 2, 2 * width),
                    v(width as u64 + 3, rows * width),
                );
                let sums: Vec<(u32, u32)> = x
                    .chunks(width)
                    .map(|r| {
                        // SAFETY: the CPU has AVX2.
                        let fast = unsafe { avx2_lanes_sum(r) };
                        (fast.to_bits(), LanesOneByOne::sum(r).to_bits())
                    })
                    .collect();
                assert!(sums.iter().all(|(a, b)| a == b), "width {width}: {sums:?}");
                let run = |avx2: bool| {
                    let (mut y, mut xhat, mut inv) = (
                        vec![0f32; rows * width],
                        vec![0f32; rows * width],
                        vec![0f32; rows],
                    );
                    let out = (&mut y[..], &mut xhat[..], &mut inv[..]);
                    if avx2 {
                        // SAFETY: the CPU has AVX2.
                        unsafe { forward_rows_avx2(walk, &x, &scale, &bias, out) }
                    } else {
                        forward_rows::<LanesOneByOne>(walk, &x, &scale, &bias, out)
                    }
                    let mut gx = vec![0f32; rows * width];
                    if avx2 {
                        // SAFETY: the CPU has AVX2.
                        unsafe { backward_rows_avx2(walk, &g, &xhat, &inv, &scale, &mut gx) }
                    } else {
                        backward_rows::<LanesOneByOne>(walk, &g, &xhat, &inv, &scale, &mut gx)
                    }
                    [y, xhat, inv, gx].map(|v| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>())
                };
                assert_eq!(run(true), run(false), "width {width}");
            }
        }
        let row: Vec<f32> = bits_of(&random(&[77], 9, 2.0));
        let mut want = 0f32;
        for v in &row {
            want += v;
        }
        assert_eq!(PlainSum::sum(&row).to_bits(), want.to_bits());
    }

    fn bits_of(t: &Tensor) -> Vec<f32> {
        t.to_vec1().unwrap()
    }

    /// A bias shaped like x (not like the scale) is no row vector: it takes the composition,
    /// which adds it element by element.
    #[test]
    fn an_x_shaped_bias_takes_candles_operations() {
        let x = random(&[6, 40], 11, 2.0);
        let (scale, bias) = (random(&[40], 12, 1.0), random(&[6, 40], 13, 1.0));
        let slow = candle_nn::ops::layer_norm_slow(&x, &scale, &bias, LAYER_NORM_EPS).unwrap();
        assert_eq!(bits(&layer_norm(&x, &scale, &bias).unwrap()), bits(&slow));
        let (y, _, _) = layer_norm_taped(&x, &scale, &bias).unwrap();
        assert_eq!(bits(&y), bits(&slow));
    }

    #[test]
    fn tracked_and_f64_inputs_take_candles_operations() {
        let x = Var::from_tensor(&random(&[4, 40], 1, 2.0)).unwrap();
        let (scale, bias) = (random(&[40], 2, 1.0), random(&[40], 3, 1.0));
        let y = layer_norm(x.as_tensor(), &scale, &bias).unwrap();
        assert!(y.track_op(), "a tracked input keeps its graph");
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(x.as_tensor()).is_some());
        let x64 = x.as_tensor().detach().to_dtype(DType::F64).unwrap();
        let (s64, b64) = (
            scale.to_dtype(DType::F64).unwrap(),
            bias.to_dtype(DType::F64).unwrap(),
        );
        let (y64, _, _) = layer_norm_taped(&x64, &s64, &b64).unwrap();
        let slow = candle_nn::ops::layer_norm_slow(&x64, &s64, &b64, LAYER_NORM_EPS).unwrap();
        assert_eq!(
            y64.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
            slow.flatten_all().unwrap().to_vec1::<f64>().unwrap()
        );
    }
}
