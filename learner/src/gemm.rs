//! Single-threaded f32 matrix products for the update's hot loops.
//!
//! An update runs its halves on threads of their own with one thread per matmul, so what limits
//! it is how fast *one core* multiplies the 256-row matrices of the K-step flow chains. candle's
//! CPU matmul (the `gemm` crate) uses AVX2 on stable Rust and pays a fixed cost per call that is
//! large at these shapes; [`matmul`] packs both operands into panels and runs an 8×32 AVX-512
//! register-blocked kernel instead, where the CPU has AVX-512F and the operands are f32 on the CPU,
//! and falls back to candle's matmul everywhere else (other dtypes, devices, ranks or CPUs).
//!
//! It is a candle [`CustomOp2`] with a backward pass, so autograd through it is exact. Operands may
//! be transposed or broadcast views: packing reads any strides. `GYRO_GEMM=candle` turns the kernel
//! off (read once per process), which is how the benchmarks compare both in one binary.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};

/// Rows of A (and C) per kernel call.
const MR: usize = 8;
/// Columns of B (and C) per kernel call: two 16-float registers.
const NR: usize = 32;
/// Narrower products go to candle's matmul.
const MIN_COLUMNS: usize = 16;
/// Depth of one packed block (keeps a packed B block of 256×n floats in L2).
const KC: usize = 256;

/// Whether [`matmul`] uses the AVX-512 kernel on this machine (and `GYRO_GEMM` allows it).
pub fn kernel_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let allowed = std::env::var("GYRO_GEMM").map_or(true, |v| v != "candle");
        allowed && cpu_has_avx512()
    })
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_avx512() -> bool {
    false
}

/// `a · b` with candle's broadcasting-free matmul semantics (`[.., m, k] · [.., k, n]`, equal
/// batch dimensions), through the AVX-512 kernel where it applies.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let applies = kernel_available()
        && a.dtype() == DType::F32
        && b.dtype() == DType::F32
        && a.device().is_cpu()
        && b.device().is_cpu()
        && matches!((a.rank(), b.rank()), (2, 2) | (3, 3))
        // Output layers (an action, a Q value): a 32-column panel would be mostly padding, and
        // candle's kernel is faster there.
        && b.dims().last().is_some_and(|&n| n >= MIN_COLUMNS);
    if !applies {
        return a.matmul(b);
    }
    // A shape error is reported by candle's matmul, in its words.
    a.apply_op2(b, MatMul).or_else(|_| a.matmul(b))
}

/// The product as a candle op (forward on the CPU kernel, backward through [`matmul`] again).
struct MatMul;

/// Element (i, j) of a matrix is `data[offset + i·rs + j·cs]`.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    offset: usize,
    rs: usize,
    cs: usize,
}

impl View<'_> {
    #[inline(always)]
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[self.offset + i * self.rs + j * self.cs]
    }
}

/// (batch, rows, cols) and the element strides (batch, row, col) of a rank-2 or rank-3 layout.
fn matrix_dims(layout: &Layout) -> Option<([usize; 3], [usize; 3])> {
    match (layout.dims(), layout.stride()) {
        ([r, c], [rs, cs]) => Some(([1, *r, *c], [0, *rs, *cs])),
        ([b, r, c], [bs, rs, cs]) => Some(([*b, *r, *c], [*bs, *rs, *cs])),
        _ => None,
    }
}

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "gyro-avx512-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
            candle_core::bail!("gyro matmul: f32 operands only");
        };
        let (Some(([ba, m, k], [bsa, rsa, csa])), Some(([bb, k2, n], [bsb, rsb, csb]))) =
            (matrix_dims(l1), matrix_dims(l2))
        else {
            candle_core::bail!("gyro matmul: rank-2 or rank-3 operands only");
        };
        if ba != bb || k != k2 || l1.dims().len() != l2.dims().len() {
            candle_core::bail!(
                "gyro matmul: shapes {:?} and {:?} do not multiply",
                l1.dims(),
                l2.dims()
            );
        }
        let mut c = vec![0f32; ba * m * n];
        SCRATCH.with_borrow_mut(|scratch| {
            for batch in 0..ba {
                let av = View {
                    data: a,
                    offset: l1.start_offset() + batch * bsa,
                    rs: rsa,
                    cs: csa,
                };
                let bv = View {
                    data: b,
                    offset: l2.start_offset() + batch * bsb,
                    rs: rsb,
                    cs: csb,
                };
                gemm(
                    m,
                    n,
                    k,
                    av,
                    bv,
                    &mut c[batch * m * n..(batch + 1) * m * n],
                    scratch,
                );
            }
        });
        let shape: Shape = if l1.dims().len() == 2 {
            (m, n).into()
        } else {
            (ba, m, n).into()
        };
        Ok((CpuStorage::F32(c), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let last_two = |t: &Tensor| t.transpose(t.rank() - 2, t.rank() - 1);
        let ga = matmul(grad, &last_two(b)?)?;
        let gb = matmul(&last_two(a)?, grad)?;
        Ok((Some(ga), Some(gb)))
    }
}

/// Packing buffers, kept per thread so the K-step chains do not allocate them on every call.
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// C (m×n, row-major, overwritten) = A (m×k) · B (k×n).
fn gemm(m: usize, n: usize, k: usize, a: View, b: View, c: &mut [f32], scratch: &mut Scratch) {
    debug_assert_eq!(c.len(), m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        c.fill(0.0);
        return;
    }
    if m == 1 && b.cs == 1 {
        // Column sums (a ones row) and other thin products: padding to MR rows would waste the
        // kernel, while B's rows stream contiguously.
        // SAFETY: AVX-512F was checked before the op was applied.
        unsafe { gemm_thin(m, n, k, a, b, c, &mut scratch.b) };
        return;
    }
    let panels = n.div_ceil(NR);
    scratch.b.resize(KC * panels * NR, 0.0);
    scratch.a.resize(MR * KC, 0.0);
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        pack_b(b, k0, kc, n, &mut scratch.b);
        for i0 in (0..m).step_by(MR) {
            let mr = MR.min(m - i0);
            pack_a(a, i0, mr, k0, kc, &mut scratch.a);
            for p in 0..panels {
                let j0 = p * NR;
                let nr = NR.min(n - j0);
                let tile = Tile {
                    c: &mut c[i0 * n + j0..],
                    ldc: n,
                    rows: mr,
                    cols: nr,
                    accumulate: k0 > 0,
                };
                // SAFETY: `kernel_available()` checked AVX-512F before the op was applied; the
                // packed buffers hold kc·MR and kc·NR floats for this block.
                unsafe { kernel_8x32(kc, &scratch.a, &scratch.b[p * KC * NR..], tile) };
            }
        }
    }
}

/// C = A·B for one row and a row-contiguous B, as axpy updates over B's rows (compiled
/// for AVX-512 so the loop vectorizes 16 wide). Each element is summed in the kernel's order —
/// fused multiply-adds from zero within a KC block, blocks added in turn — so a row comes out the
/// same whether it is multiplied alone or inside a larger batch.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f"))]
unsafe fn gemm_thin(
    m: usize,
    n: usize,
    k: usize,
    a: View,
    b: View,
    c: &mut [f32],
    block: &mut Vec<f32>,
) {
    block.resize(n, 0.0);
    let block = &mut block[..n];
    for i in 0..m {
        let row = &mut c[i * n..(i + 1) * n];
        for k0 in (0..k).step_by(KC) {
            block.fill(0.0);
            for p in k0..KC.min(k - k0) + k0 {
                let x = a.at(i, p);
                let start = b.offset + p * b.rs;
                for (y, v) in block.iter_mut().zip(&b.data[start..start + n]) {
                    *y = x.mul_add(*v, *y);
                }
            }
            if k0 == 0 {
                row.copy_from_slice(block);
            } else {
                for (y, v) in row.iter_mut().zip(block.iter()) {
                    *y += *v;
                }
            }
        }
    }
}

/// B's rows k0..k0+kc as `panels` panels of kc × NR floats, zero-padded past column n.
fn pack_b(b: View, k0: usize, kc: usize, n: usize, out: &mut [f32]) {
    let panels = n.div_ceil(NR);
    for p in 0..panels {
        let j0 = p * NR;
        let nr = NR.min(n - j0);
        let panel = &mut out[p * KC * NR..p * KC * NR + kc * NR];
        for kk in 0..kc {
            let row = &mut panel[kk * NR..(kk + 1) * NR];
            if b.cs == 1 {
                let start = b.offset + (k0 + kk) * b.rs + j0;
                row[..nr].copy_from_slice(&b.data[start..start + nr]);
            } else {
                for (j, v) in row[..nr].iter_mut().enumerate() {
                    *v = b.at(k0 + kk, j0 + j);
                }
            }
            row[nr..].fill(0.0);
        }
    }
}

/// A's rows i0..i0+mr, columns k0..k0+kc as kc groups of MR floats, zero-padded past row mr.
fn pack_a(a: View, i0: usize, mr: usize, k0: usize, kc: usize, out: &mut [f32]) {
    for kk in 0..kc {
        let group = &mut out[kk * MR..(kk + 1) * MR];
        for (r, v) in group.iter_mut().enumerate() {
            *v = if r < mr { a.at(i0 + r, k0 + kk) } else { 0.0 };
        }
    }
}

/// Where one kernel call writes: `rows × cols` of C from `c[0]`, row stride `ldc`.
struct Tile<'a> {
    c: &'a mut [f32],
    ldc: usize,
    rows: usize,
    cols: usize,
    accumulate: bool,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn kernel_8x32(kc: usize, ap: &[f32], bp: &[f32], tile: Tile) {
    use std::arch::x86_64::*;
    assert!(ap.len() >= kc * MR && bp.len() >= kc * NR);
    assert!(tile.rows <= MR && tile.cols <= NR && tile.rows > 0 && tile.cols > 0);
    assert!(tile.c.len() >= (tile.rows - 1) * tile.ldc + tile.cols);
    let a = ap.as_ptr();
    let b = bp.as_ptr();
    macro_rules! zero {
        () => {
            _mm512_setzero_ps()
        };
    }
    let (mut c00, mut c01, mut c10, mut c11) = (zero!(), zero!(), zero!(), zero!());
    let (mut c20, mut c21, mut c30, mut c31) = (zero!(), zero!(), zero!(), zero!());
    let (mut c40, mut c41, mut c50, mut c51) = (zero!(), zero!(), zero!(), zero!());
    let (mut c60, mut c61, mut c70, mut c71) = (zero!(), zero!(), zero!(), zero!());
    for kk in 0..kc {
        // SAFETY: kk < kc and the asserts above bound every read.
        unsafe {
            let b0 = _mm512_loadu_ps(b.add(kk * NR));
            let b1 = _mm512_loadu_ps(b.add(kk * NR + 16));
            let ak = a.add(kk * MR);
            macro_rules! row {
                ($r:expr, $x0:ident, $x1:ident) => {
                    let ar = _mm512_set1_ps(*ak.add($r));
                    $x0 = _mm512_fmadd_ps(ar, b0, $x0);
                    $x1 = _mm512_fmadd_ps(ar, b1, $x1);
                };
            }
            row!(0, c00, c01);
            row!(1, c10, c11);
            row!(2, c20, c21);
            row!(3, c30, c31);
            row!(4, c40, c41);
            row!(5, c50, c51);
            row!(6, c60, c61);
            row!(7, c70, c71);
        }
    }
    let rows = [
        (c00, c01),
        (c10, c11),
        (c20, c21),
        (c30, c31),
        (c40, c41),
        (c50, c51),
        (c60, c61),
        (c70, c71),
    ];
    let lanes = |n: usize| -> __mmask16 {
        if n >= 16 {
            0xFFFF
        } else {
            ((1u32 << n) - 1) as __mmask16
        }
    };
    let m0 = lanes(tile.cols);
    let m1 = lanes(tile.cols.saturating_sub(16));
    let c = tile.c.as_mut_ptr();
    for (r, (x0, x1)) in rows.into_iter().enumerate().take(tile.rows) {
        // SAFETY: row r < rows and the masks cover only columns < cols, inside `tile.c`.
        unsafe {
            let p = c.add(r * tile.ldc);
            let (mut y0, mut y1) = (x0, x1);
            if tile.accumulate {
                y0 = _mm512_add_ps(y0, _mm512_maskz_loadu_ps(m0, p));
                y1 = _mm512_add_ps(y1, _mm512_maskz_loadu_ps(m1, p.add(16)));
            }
            _mm512_mask_storeu_ps(p, m0, y0);
            if m1 != 0 {
                _mm512_mask_storeu_ps(p.add(16), m1, y1);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel_8x32(_kc: usize, _ap: &[f32], _bp: &[f32], _tile: Tile) {
    unreachable!("the AVX-512 kernel is only selected on x86_64")
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// The product in f64 by the textbook triple loop (an independent truth), with Σ|a·b| of
    /// every element for the rounding bound.
    fn naive(a: &Tensor, b: &Tensor) -> Vec<(f64, f64)> {
        let a = a.to_dtype(DType::F64).unwrap();
        let b = b.to_dtype(DType::F64).unwrap();
        let (a3, b3) = if a.rank() == 2 {
            (a.unsqueeze(0).unwrap(), b.unsqueeze(0).unwrap())
        } else {
            (a, b)
        };
        let av: Vec<Vec<Vec<f64>>> = a3.to_vec3().unwrap();
        let bv: Vec<Vec<Vec<f64>>> = b3.to_vec3().unwrap();
        let mut out = vec![];
        for (am, bm) in av.iter().zip(&bv) {
            for row in am {
                let columns = bm[0].len();
                out.extend((0..columns).map(|j| {
                    let terms = row.iter().zip(bm).map(|(x, brow)| x * brow[j]);
                    (terms.clone().sum::<f64>(), terms.map(f64::abs).sum::<f64>())
                }));
            }
        }
        out
    }

    /// Within the worst-case bound of f32 summation, k·ε·Σ|a·b| (twice γ_k).
    fn assert_close(c: &Tensor, expected: &[(f64, f64)], k: usize) {
        let got: Vec<f32> = c.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got.len(), expected.len());
        for (i, (g, (e, abs))) in got.iter().zip(expected).enumerate() {
            let tol = k as f64 * f32::EPSILON as f64 * abs + 1e-30;
            assert!(
                (*g as f64 - e).abs() <= tol,
                "element {i}: {g} vs {e} (k = {k})"
            );
        }
    }

    #[test]
    fn products_match_the_triple_loop_at_awkward_shapes_and_strides() {
        if !kernel_available() {
            eprintln!("no AVX-512 here: only the fallback is exercised");
        }
        // Edges of every blocking size: m around MR, n around NR, k around KC.
        for (m, k, n) in [
            (1, 1, 1),
            (7, 3, 31),
            (8, 256, 32),
            (9, 257, 33),
            (17, 513, 65),
            (256, 9, 256),
            (3, 600, 2),
        ] {
            let a = random(&[m, k], (m * 1000 + k) as u64);
            let b = random(&[k, n], (n * 1000 + k) as u64 + 7);
            let want = naive(&a, &b);
            assert_close(&matmul(&a, &b).unwrap(), &want, k);
            // Transposed views (as the backward passes use them): (aᵀ)ᵀ and (bᵀ)ᵀ.
            let at = a.t().unwrap().contiguous().unwrap();
            let bt = b.t().unwrap().contiguous().unwrap();
            assert_close(
                &matmul(&at.t().unwrap(), &bt.t().unwrap()).unwrap(),
                &want,
                k,
            );
        }
        // Ensembles: batched, and a broadcast (stride-0) batch operand.
        let a = random(&[3, 20, 40], 1);
        let b = random(&[3, 40, 50], 2);
        assert_close(&matmul(&a, &b).unwrap(), &naive(&a, &b), 40);
        let x = random(&[1, 20, 40], 3).broadcast_as((3, 20, 40)).unwrap();
        assert_close(
            &matmul(&x, &b).unwrap(),
            &naive(&x.contiguous().unwrap(), &b),
            40,
        );
        // A column-sum shape: one row of ones.
        let ones = Tensor::ones((1, 300), DType::F32, &Device::Cpu).unwrap();
        let g = random(&[300, 70], 4);
        assert_close(&matmul(&ones, &g).unwrap(), &naive(&ones, &g), 300);
    }

    #[test]
    fn a_row_is_the_same_alone_and_inside_a_batch() {
        for k in [5, 256, 300] {
            let a = random(&[19, k], 11);
            let b = random(&[k, 70], 12);
            let all: Vec<Vec<f32>> = matmul(&a, &b).unwrap().to_vec2().unwrap();
            for (i, want) in all.iter().enumerate() {
                let one: Vec<Vec<f32>> = matmul(&a.narrow(0, i, 1).unwrap(), &b)
                    .unwrap()
                    .to_vec2()
                    .unwrap();
                assert_eq!(&one[0], want, "row {i}, k = {k}");
            }
        }
    }

    #[test]
    fn agrees_with_candle_and_falls_back_for_other_dtypes() {
        let a = random(&[37, 70], 5);
        let b = random(&[70, 45], 6);
        let ours: Vec<f32> = matmul(&a, &b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let candle: Vec<f32> = a
            .matmul(&b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (x, y) in ours.iter().zip(&candle) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        let a64 = a.to_dtype(DType::F64).unwrap();
        let b64 = b.to_dtype(DType::F64).unwrap();
        let c64 = matmul(&a64, &b64).unwrap();
        assert_eq!(c64.dtype(), DType::F64);
        assert_close(&c64.to_dtype(DType::F32).unwrap(), &naive(&a, &b), 70);
        assert!(matmul(&a, &a).is_err(), "37×70 · 37×70 must be refused");
    }

    #[test]
    fn gradients_through_the_op_are_candles() {
        let a = Var::from_tensor(&random(&[12, 33], 8)).unwrap();
        let b = Var::from_tensor(&random(&[33, 40], 9)).unwrap();
        let w = random(&[12, 40], 10);
        let grads = |product: &Tensor| {
            product
                .mul(&w)
                .and_then(|p| p.sum_all())
                .and_then(|l| l.backward())
                .unwrap()
        };
        let ours = grads(&matmul(a.as_tensor(), b.as_tensor()).unwrap());
        let theirs = grads(&a.as_tensor().matmul(b.as_tensor()).unwrap());
        for v in [&a, &b] {
            let x: Vec<f32> = ours
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let y: Vec<f32> = theirs
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() < 1e-5, "{p} vs {q}");
            }
        }
    }

    /// `cargo test --release -p gyro-learner gemm_speed -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn gemm_speed() {
        let time = |f: &dyn Fn()| {
            f();
            let reps = 50;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() / reps as f64
        };
        for (m, k, n) in [
            (256, 256, 256),
            (2560, 256, 256),
            (256, 2560, 256),
            (256, 9, 256),
            (256, 128, 128),
            (2560, 128, 128),
            (128, 2560, 128),
            (256, 11, 128),
            (256, 128, 2),
            (2560, 128, 2),
            (2, 2560, 128),
            (1, 2560, 128),
        ] {
            let a = random(&[m, k], 1);
            let b = random(&[k, n], 2);
            let flop = 2.0 * (m * k * n) as f64;
            let ours = time(&|| {
                matmul(&a, &b).unwrap();
            });
            let theirs = time(&|| {
                a.matmul(&b).unwrap();
            });
            println!(
                "{m}×{k}·{k}×{n}: ours {:.1} GFLOP/s ({:.3} ms), candle {:.1} GFLOP/s ({:.3} ms)",
                flop / ours / 1e9,
                ours * 1e3,
                flop / theirs / 1e9,
                theirs * 1e3
            );
        }
    }
}
