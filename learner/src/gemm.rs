//! Single-threaded f32 matrix products for the update's hot loops, with a runtime-chosen kernel.
//!
//! An update runs its halves on threads of their own with one thread per matmul, so what limits
//! it is how fast *one core* multiplies the 256-row matrices of the K-step flow chains. candle's
//! CPU matmul (the `gemm` crate) pays a fixed cost per call that is large at these shapes; [`matmul`]
//! packs both operands into panels and runs a register-blocked kernel instead:
//! - [`Kernel::Avx512`], 8×32 tiles, where the CPU has AVX-512F;
//! - [`Kernel::Avx2Fma`], 6×16 tiles, where it has AVX2 and FMA (AMD EPYC and most others);
//! - [`Kernel::Portable`], plain Rust, the reference the others are tested against.
//!
//! Every kernel sums each element in the same order — fused multiply-adds from zero over a block
//! of [`KC`] products, blocks added in turn, then the bias — so all three give the same bits, and a
//! row comes out the same alone or inside a batch. Outputs narrower than [`MIN_COLUMNS`] (network
//! heads, input gradients) take a narrow kernel where candle's matmul sums them as one chain of
//! fused multiply-adds (depths 3–512), in that order: the bits candle gave them, so moving them
//! here changed no trained network. Other dtypes, devices, ranks and shapes go to candle's matmul.
//!
//! It is a candle [`CustomOp2`] (with a bias, [`CustomOp3`]) with a backward pass, so autograd
//! through it is exact. Operands may be transposed or broadcast views: packing reads any strides.
//! `GYRO_GEMM=candle|portable|avx2|avx512` forces a choice (read once per process; a kernel the
//! CPU lacks falls back to the best it has), which is how the benchmarks compare them in one binary.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};

/// Narrower products take the narrow kernel (a 16- or 32-column panel would be mostly padding)
/// or candle's matmul.
const MIN_COLUMNS: usize = 16;
/// Depths of the narrow kernel's products (see [`takes_narrow`]).
const NARROW_DEPTHS: std::ops::RangeInclusive<usize> = 3..=512;
/// Depth of one packed block (keeps a packed B block of 256×n floats in L2). Part of the
/// summation order, so the same for every kernel.
const KC: usize = 256;

/// A register-blocked f32 kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// 8×32 tiles in AVX-512F registers.
    Avx512,
    /// 6×16 tiles in AVX2 registers with FMA.
    Avx2Fma,
    /// Plain Rust (`f32::mul_add`), the reference; slow where FMA is not a CPU instruction.
    Portable,
}

impl Kernel {
    /// Rows × columns of C per kernel call.
    fn tile(self) -> (usize, usize) {
        match self {
            Kernel::Avx512 => (8, 32),
            Kernel::Avx2Fma => (6, 16),
            Kernel::Portable => (4, 16),
        }
    }

    /// Whether this CPU can run it.
    pub fn supported(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The fastest kernel this CPU supports, if any beats candle here.
    pub fn best() -> Option<Kernel> {
        [Kernel::Avx512, Kernel::Avx2Fma]
            .into_iter()
            .find(|k| k.supported())
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2Fma => "avx2",
            Kernel::Portable => "portable",
        }
    }
}

/// The kernel [`matmul`] uses in this process (`None`: candle's matmul), from the CPU and
/// `GYRO_GEMM`.
pub fn kernel() -> Option<Kernel> {
    static CHOSEN: OnceLock<Option<Kernel>> = OnceLock::new();
    *CHOSEN.get_or_init(|| {
        let wanted = std::env::var("GYRO_GEMM").unwrap_or_default();
        match wanted.as_str() {
            "candle" => None,
            "portable" => Some(Kernel::Portable),
            "avx512" if Kernel::Avx512.supported() => Some(Kernel::Avx512),
            "avx2" if Kernel::Avx2Fma.supported() => Some(Kernel::Avx2Fma),
            "" | "avx512" | "avx2" => Kernel::best(),
            other => {
                tracing::warn!(
                    "GYRO_GEMM={other:?} is not one of candle, portable, avx2, avx512; using the best kernel"
                );
                Kernel::best()
            }
        }
    })
}

/// Whether `kernel` takes an `a · b` of these operands.
fn applies(kernel: Option<Kernel>, a: &Tensor, b: &Tensor) -> Option<Kernel> {
    let k = kernel?;
    let ok = a.dtype() == DType::F32
        && b.dtype() == DType::F32
        && a.device().is_cpu()
        && b.device().is_cpu()
        && matches!((a.rank(), b.rank()), (2, 2) | (3, 3))
        && {
            let (m, k) = (a.dims()[a.rank() - 2], a.dims()[a.rank() - 1]);
            let n = b.dims().last().copied().unwrap_or(0);
            // one row (column sums) streams B's rows at any width
            n >= MIN_COLUMNS || m == 1 || takes_narrow((m, k, n), a.stride(), b.stride())
        };
    ok.then_some(k)
}

/// Whether a product narrower than [`MIN_COLUMNS`] takes the narrow kernel: the shapes and
/// layouts at which candle's matmul (the `gemm` crate) sums each element as one chain of fused
/// multiply-adds from zero (its depth block is at least 512 products on every CPU), so that the
/// narrow kernel gives its bits (tested): a row-major B, and a row- or column-major A. A single
/// column, and a column-major B (which candle multiplies in another order), go to candle.
fn takes_narrow((m, k, n): (usize, usize, usize), a_stride: &[usize], b_stride: &[usize]) -> bool {
    let last_two = |s: &[usize]| (s.len() >= 2).then(|| (s[s.len() - 2], s[s.len() - 1]));
    let a_plain = matches!(last_two(a_stride), Some((rs, 1)) if rs == k)
        || matches!(last_two(a_stride), Some((1, cs)) if cs == m);
    let b_plain = last_two(b_stride) == Some((n, 1));
    m >= 2 && (2..MIN_COLUMNS).contains(&n) && NARROW_DEPTHS.contains(&k) && a_plain && b_plain
}

/// `a · b` with candle's broadcasting-free matmul semantics (`[.., m, k] · [.., k, n]`, equal
/// batch dimensions), through this process's [`kernel`] where it applies.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    matmul_with(kernel(), a, b)
}

/// [`matmul`] with a given kernel (`None`: candle's); the kernel must be [`Kernel::supported`].
pub fn matmul_with(kernel: Option<Kernel>, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    match applies(kernel, a, b) {
        // A shape error is reported by candle's matmul, in its words.
        Some(k) => a.apply_op2(b, MatMul(k)).or_else(|_| a.matmul(b)),
        None => a.matmul(b),
    }
}

/// `x · w + bias` (bias `[n]` for a `[m, k]·[k, n]` product, `[E, 1, n]` for an ensemble's), with
/// the bias added in the kernel's last pass over C: the same bits as the product followed by
/// `broadcast_add`, one pass and one allocation fewer.
pub fn linear(x: &Tensor, w: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
    linear_with(kernel(), x, w, bias)
}

/// [`linear`] with a given kernel (`None`: candle's matmul and `broadcast_add`).
pub fn linear_with(
    kernel: Option<Kernel>,
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
) -> candle_core::Result<Tensor> {
    let n = w.dims().last().copied().unwrap_or(0);
    let bias_fits = bias.dtype() == DType::F32
        && bias.device().is_cpu()
        && match x.rank() {
            2 => bias.dims() == [n],
            3 => bias.dims() == [x.dims()[0], 1, n],
            _ => false,
        };
    match applies(kernel, x, w) {
        Some(k) if bias_fits => x
            .apply_op3(w, bias, MatMul(k))
            .or_else(|_| matmul_with(kernel, x, w)?.broadcast_add(bias)),
        _ => matmul_with(kernel, x, w)?.broadcast_add(bias),
    }
}

/// Σ over rows of a `[rows, n]` matrix as `[n]` (of `[E, rows, n]` as `[E, 1, n]`, an
/// ensemble's bias layout): a ones row times the matrix, which the kernels take in one pass over
/// contiguous rows (candle's reduction over the row axis is several times slower at these shapes).
/// The bias gradient of [`linear`] and of the hand-written backward passes.
pub fn column_sums(g: &Tensor) -> candle_core::Result<Tensor> {
    column_sums_with(kernel(), g)
}

fn column_sums_with(kernel: Option<Kernel>, g: &Tensor) -> candle_core::Result<Tensor> {
    match *g.dims() {
        [rows, _] => Tensor::ones((1, rows), g.dtype(), g.device())
            .and_then(|o| matmul_with(kernel, &o, g))
            .and_then(|s| s.squeeze(0)),
        [e, rows, _] => Tensor::ones((e, 1, rows), g.dtype(), g.device())
            .and_then(|o| matmul_with(kernel, &o, g)),
        _ => candle_core::bail!("column sums of a tensor of shape {:?}", g.dims()),
    }
}

/// The product as a candle op (forward on the CPU kernel, backward through [`matmul`] again).
struct MatMul(Kernel);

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

fn matrix_dims(layout: &Layout) -> Option<([usize; 3], [usize; 3])> {
    match (layout.dims(), layout.stride()) {
        ([r, c], [rs, cs]) => Some(([1, *r, *c], [0, *rs, *cs])),
        ([b, r, c], [bs, rs, cs]) => Some(([*b, *r, *c], [*bs, *rs, *cs])),
        _ => None,
    }
}

impl MatMul {
    /// C = A·B (+ bias per batch), each batch through [`gemm`].
    fn product(
        &self,
        (a, l1): (&CpuStorage, &Layout),
        (b, l2): (&CpuStorage, &Layout),
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (a, b) else {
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
        let bias = match bias {
            None => None,
            Some((CpuStorage::F32(v), l)) => match l.contiguous_offsets() {
                Some((s, e)) if e - s == ba * n => Some(&v[s..e]),
                _ => candle_core::bail!("gyro matmul: a bias of {:?} for {n} columns", l.dims()),
            },
            Some(_) => candle_core::bail!("gyro matmul: an f32 bias only"),
        };
        // Not zeroed: every element is written before it is read (a KC block after the first,
        // or the bias, adds to what the first block wrote).
        let mut c: Vec<f32> = Vec::with_capacity(ba * m * n);
        let base = c.as_mut_ptr();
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
                let bias = bias.map(|v| &v[batch * n..(batch + 1) * n]);
                // SAFETY: batch·m·n + m·n ≤ the capacity.
                let out = unsafe { base.add(batch * m * n) };
                // SAFETY: `out` has room for m·n floats; gemm writes every one of them.
                unsafe { gemm(self.0, (m, n, k), av, bv, bias, out, scratch) };
            }
        });
        // SAFETY: every batch's m·n floats were written above.
        unsafe { c.set_len(ba * m * n) };
        let shape: Shape = if l1.dims().len() == 2 {
            (m, n).into()
        } else {
            (ba, m, n).into()
        };
        Ok((CpuStorage::F32(c), shape))
    }
}

/// Whether the product `a · b` ran on the narrow kernel. Its backward is then candle's own
/// (`grad · bᵀ` on candle's matmul, the bias gradient as candle's row sum): the products and
/// sums candle's autograd computed when these products were candle's, so the gradients keep
/// their bits too (the input gradient's depth is the narrow width, where candle's order is not
/// the kernels'; `aᵀ · grad` goes through [`matmul`], which gives candle's bits where it applies).
fn narrow_product(a: &Tensor, b: &Tensor) -> bool {
    let m = a.dims()[a.rank() - 2];
    b.dims().last().is_some_and(|&n| n < MIN_COLUMNS) && m > 1
}

/// Transposes the last two axes.
fn last_two(t: &Tensor) -> candle_core::Result<Tensor> {
    t.transpose(t.rank() - 2, t.rank() - 1)
}

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "gyro-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.product((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let ga = if narrow_product(a, b) {
            grad.matmul(&last_two(b)?)?
        } else {
            matmul(grad, &last_two(b)?)?
        };
        let gb = matmul(&last_two(a)?, grad)?;
        Ok((Some(ga), Some(gb)))
    }
}

impl CustomOp3 for MatMul {
    fn name(&self) -> &'static str {
        "gyro-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.product((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gw = matmul(&last_two(x)?, grad)?;
        if narrow_product(x, w) {
            // What candle's autograd of `x.matmul(w)?.broadcast_add(bias)` computes.
            let gx = grad.matmul(&last_two(w)?)?;
            let rows_axis = grad.rank() - 2;
            let gb = grad.sum_keepdim(rows_axis)?.reshape(bias.shape())?;
            return Ok((Some(gx), Some(gw), Some(gb)));
        }
        let gx = matmul(grad, &last_two(w)?)?;
        let gb = column_sums_with(Some(self.0), grad)?.reshape(bias.shape())?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// The packing buffer, kept per thread so the K-step chains do not allocate it on every call.
#[derive(Default)]
struct Scratch {
    b: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// C (m×n, row-major, written) = A (m×k) · B (k×n) (+ bias, one per column).
///
/// A is never packed: the kernels broadcast its elements one at a time, which reads any strides
/// (rows of a row-major A or columns of a transposed one) at the same speed. B is read in place
/// where its rows are contiguous and a panel is full, and packed (zero-padded) otherwise.
///
/// # Safety
/// `c` has room for m·n floats, which need not be initialized: every one is written.
unsafe fn gemm(
    kernel: Kernel,
    (m, n, k): (usize, usize, usize),
    a: View,
    b: View,
    bias: Option<&[f32]>,
    c: *mut f32,
    scratch: &mut Scratch,
) {
    debug_assert!(kernel.supported());
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY (for every use of `written`): called once all m·n floats of C are written.
    let written = || unsafe { std::slice::from_raw_parts_mut(c, m * n) };
    if k == 0 {
        // SAFETY: the caller's contract.
        unsafe { std::ptr::write_bytes(c, 0, m * n) };
        add_bias(written(), n, bias);
        return;
    }
    // Every element the kernels read through raw pointers lies inside the operands' storage.
    assert!(a.offset + (m - 1) * a.rs + (k - 1) * a.cs < a.data.len());
    assert!(b.offset + (k - 1) * b.rs + (n - 1) * b.cs < b.data.len());
    assert!(bias.is_none_or(|v| v.len() == n));
    if m == 1 && b.cs == 1 {
        // Column sums (a ones row) and other thin products: padding to a tile's rows would waste
        // the kernel, while B's rows stream contiguously.
        // SAFETY: the kernel's CPU features were checked when it was chosen.
        unsafe {
            match kernel {
                Kernel::Avx512 => thin_avx512(n, k, a, b, c, &mut scratch.b),
                Kernel::Avx2Fma => thin_avx2(n, k, a, b, c, &mut scratch.b),
                Kernel::Portable => thin_portable(n, k, a, b, c, &mut scratch.b),
            }
        }
        add_bias(written(), n, bias);
        return;
    }
    if n < MIN_COLUMNS {
        // SAFETY: the kernel's CPU features were checked when it was chosen; `c` has room for
        // m·n floats.
        unsafe { narrow(kernel, (m, n, k), a, b, c, &mut scratch.b) };
        add_bias(written(), n, bias);
        return;
    }
    let (mr_max, nr_max) = kernel.tile();
    let panels = n.div_ceil(nr_max);
    // Panels read in place: all of them where B's rows are contiguous, but the last if partial.
    let direct = |j0: usize| b.cs == 1 && j0 + nr_max <= n;
    scratch.b.resize(KC * nr_max * panels, 0.0);
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        let last_block = k0 + kc == k;
        for p in 0..panels {
            let j0 = p * nr_max;
            if !direct(j0) {
                let nr = nr_max.min(n - j0);
                let out = &mut scratch.b[p * KC * nr_max..(p + 1) * KC * nr_max];
                pack_b(b, k0, kc, j0, nr, nr_max, out);
            }
        }
        // Row tiles outside, panels inside: a tile's rows of A stay in L1 while B's panels pass.
        for i0 in (0..m).step_by(mr_max) {
            let mr = mr_max.min(m - i0);
            // Rows past the edge repeat the first row; their sums are not written.
            let mut rows = [std::ptr::null::<f32>(); 8];
            for (r, p) in rows.iter_mut().enumerate().take(mr_max) {
                let i = i0 + if r < mr { r } else { 0 };
                // SAFETY: (i, k0) is inside A (asserted above).
                *p = unsafe { a.data.as_ptr().add(a.offset + i * a.rs + k0 * a.cs) };
            }
            let a_rows = Rows {
                ptrs: rows,
                step: a.cs,
            };
            for p in 0..panels {
                let j0 = p * nr_max;
                let nr = nr_max.min(n - j0);
                let panel = if direct(j0) {
                    Panel {
                        // SAFETY: (k0, j0) is inside B (asserted above).
                        ptr: unsafe { b.data.as_ptr().add(b.offset + k0 * b.rs + j0) },
                        step: b.rs,
                    }
                } else {
                    Panel {
                        ptr: scratch.b[p * KC * nr_max..].as_ptr(),
                        step: nr_max,
                    }
                };
                let tile = Tile {
                    // SAFETY: (i0, j0) is inside C.
                    c: unsafe { c.add(i0 * n + j0) },
                    ldc: n,
                    rows: mr,
                    cols: nr,
                    accumulate: k0 > 0,
                    bias: bias.filter(|_| last_block).map(|v| &v[j0..j0 + nr]),
                };
                // SAFETY: the kernel's CPU features were checked when it was chosen; `a_rows`
                // and `panel` address kc products inside A and B (or the packed panel).
                unsafe {
                    match kernel {
                        Kernel::Avx512 => kernel_avx512(kc, a_rows, panel, tile),
                        Kernel::Avx2Fma => kernel_avx2(kc, a_rows, panel, tile),
                        Kernel::Portable => kernel_portable(kc, a_rows, panel, tile),
                    }
                }
            }
        }
    }
}

/// A tile's rows of A: row r's product kk is `*ptrs[r].add(kk · step)`.
#[derive(Clone, Copy)]
struct Rows {
    ptrs: [*const f32; 8],
    step: usize,
}

/// A panel of B: product kk's columns start at `ptr.add(kk · step)`, contiguous.
#[derive(Clone, Copy)]
struct Panel {
    ptr: *const f32,
    step: usize,
}

fn add_bias(c: &mut [f32], n: usize, bias: Option<&[f32]>) {
    if let Some(bias) = bias {
        for row in c.chunks_exact_mut(n) {
            for (y, b) in row.iter_mut().zip(bias) {
                *y += *b;
            }
        }
    }
}

/// C = A·B for one row and a row-contiguous B, as axpy updates over B's rows, each element summed
/// in the kernels' order (fused multiply-adds from zero within a KC block, blocks added in turn).
/// Compiled once per instruction set so the loop vectorizes at its width.
macro_rules! thin_product {
    ($name:ident $(, $feature:literal)?) => {
        $(#[cfg_attr(target_arch = "x86_64", target_feature(enable = $feature))])?
        unsafe fn $name(n: usize, k: usize, a: View, b: View, c: *mut f32, block: &mut Vec<f32>) {
            block.resize(n, 0.0);
            let block = &mut block[..n];
            for k0 in (0..k).step_by(KC) {
                block.fill(0.0);
                for p in k0..KC.min(k - k0) + k0 {
                    let x = a.at(0, p);
                    let start = b.offset + p * b.rs;
                    for (y, v) in block.iter_mut().zip(&b.data[start..start + n]) {
                        *y = x.mul_add(*v, *y);
                    }
                }
                if k0 == 0 {
                    // SAFETY: `c` has room for the row (the caller's contract).
                    unsafe { std::ptr::copy_nonoverlapping(block.as_ptr(), c, n) };
                } else {
                    // SAFETY: the first block wrote the row.
                    let row = unsafe { std::slice::from_raw_parts_mut(c, n) };
                    for (y, v) in row.iter_mut().zip(block.iter()) {
                        *y += *v;
                    }
                }
            }
        }
    };
}
thin_product!(thin_avx512, "avx512f");
thin_product!(thin_avx2, "avx2,fma");
thin_product!(thin_portable);

/// C = A·B for fewer than [`MIN_COLUMNS`] columns (network output layers, input gradients):
/// B packed as k rows of W floats (8 or 16, zero-padded), a block of R rows of A at a time, each
/// row's W sums in registers, one fused multiply-add chain from zero over all k products — the
/// order of candle's matmul at these shapes ([`takes_narrow`]). R·W independent chains keep the
/// FMA units from waiting on one.
///
/// # Safety
/// `c` has room for m·n floats; A's elements (m, k) lie inside its data (asserted by [`gemm`]);
/// the kernel's CPU features are present.
unsafe fn narrow(
    kernel: Kernel,
    (m, n, k): (usize, usize, usize),
    a: View,
    b: View,
    c: *mut f32,
    packed: &mut Vec<f32>,
) {
    let width = if n <= 8 { 8 } else { 16 };
    // The SIMD kernels load a row's n columns under a mask, so B's rows are read in place where
    // they are contiguous; otherwise (a transposed weight) they are packed first.
    let direct = b.cs == 1 && kernel != Kernel::Portable;
    let rows = if direct {
        // SAFETY: B's element (0, 0), inside its data (asserted by `gemm`).
        BRows {
            ptr: unsafe { b.data.as_ptr().add(b.offset) },
            step: b.rs,
        }
    } else {
        packed.clear();
        packed.resize(k * width, 0.0);
        for (p, row) in packed.chunks_exact_mut(width).enumerate() {
            for (j, v) in row.iter_mut().enumerate().take(n) {
                *v = b.at(p, j);
            }
        }
        BRows {
            ptr: packed.as_ptr(),
            step: width,
        }
    };
    // SAFETY (each call): the caller's contract; `rows` addresses k rows of n floats.
    unsafe {
        match (kernel, width) {
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx512, _) => narrow_x86::avx512(m, n, k, a, rows, c),
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx2Fma, 8) => narrow_x86::avx2_8(m, n, k, a, rows, c),
            #[cfg(target_arch = "x86_64")]
            (Kernel::Avx2Fma, _) => narrow_x86::avx2_16(m, n, k, a, rows, c),
            (_, 8) => narrow_portable::<8>(m, n, k, a, packed, c),
            _ => narrow_portable::<16>(m, n, k, a, packed, c),
        }
    }
}

/// B's rows for the narrow kernels: row p's n columns start at `ptr.add(p · step)`.
#[derive(Clone, Copy)]
struct BRows {
    ptr: *const f32,
    step: usize,
}

/// A's element (i, p), unchecked.
///
/// # Safety
/// (i, p) lies inside A.
#[inline(always)]
unsafe fn a_at(a: &View, i: usize, p: usize) -> f32 {
    // SAFETY: the caller's contract.
    unsafe { *a.data.get_unchecked(a.offset + i * a.rs + p * a.cs) }
}

/// The reference: `f32::mul_add` chains, a row at a time.
///
/// # Safety
/// As [`narrow`]'s; `packed` holds k rows of W floats.
unsafe fn narrow_portable<const W: usize>(
    m: usize,
    n: usize,
    k: usize,
    a: View,
    packed: &[f32],
    c: *mut f32,
) {
    for i in 0..m {
        let mut acc = [0f32; W];
        for p in 0..k {
            // SAFETY: (i, p) is inside A.
            let x = unsafe { a_at(&a, i, p) };
            for (s, &v) in acc.iter_mut().zip(&packed[p * W..(p + 1) * W]) {
                *s = x.mul_add(v, *s);
            }
        }
        // SAFETY: row i of C.
        unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), c.add(i * n), n) };
    }
}

/// The narrow kernel in AVX-512 and AVX2 registers: `fmadd(a, b, acc)` is `a.mul_add(b, acc)`,
/// so every variant gives the reference's bits.
#[cfg(target_arch = "x86_64")]
mod narrow_x86 {
    use super::{a_at, BRows, View};
    use std::arch::x86_64::*;

    /// R rows of one register of 16 columns each (n ≤ 16).
    #[target_feature(enable = "avx512f")]
    unsafe fn block512<const R: usize>(
        i0: usize,
        n: usize,
        k: usize,
        a: &View,
        b_rows: BRows,
        c: *mut f32,
    ) {
        let mut acc = [_mm512_setzero_ps(); R];
        let mask = ((1u32 << n) - 1) as u16;
        for p in 0..k {
            // SAFETY: row p of B holds n floats; the masked lanes are not read.
            let b = unsafe { _mm512_maskz_loadu_ps(mask, b_rows.ptr.add(p * b_rows.step)) };
            for (r, sums) in acc.iter_mut().enumerate() {
                // SAFETY: (i0 + r, p) is inside A (the caller's contract).
                let x = _mm512_set1_ps(unsafe { a_at(a, i0 + r, p) });
                *sums = _mm512_fmadd_ps(x, b, *sums);
            }
        }
        for (r, sums) in acc.iter().enumerate() {
            // SAFETY: the n floats of row i0 + r of C.
            unsafe { _mm512_mask_storeu_ps(c.add((i0 + r) * n), mask, *sums) };
        }
    }

    /// # Safety
    /// As `super::narrow`'s, with AVX-512F; `b_rows` addresses k rows of n floats.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512(m: usize, n: usize, k: usize, a: View, b_rows: BRows, c: *mut f32) {
        let mut i = 0;
        while i + 8 <= m {
            // SAFETY: the caller's contract, rows i..i + 8.
            unsafe { block512::<8>(i, n, k, &a, b_rows, c) };
            i += 8;
        }
        while i < m {
            // SAFETY: as above, row i.
            unsafe { block512::<1>(i, n, k, &a, b_rows, c) };
            i += 1;
        }
    }

    /// R rows of L registers of 8 columns each (n ≤ 8·L).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block256<const R: usize, const L: usize>(
        i0: usize,
        n: usize,
        k: usize,
        a: &View,
        b_rows: BRows,
        c: *mut f32,
    ) {
        let mut acc = [[_mm256_setzero_ps(); L]; R];
        // Lane j of register l is read where 8l + j < n.
        let masks: [__m256i; L] = std::array::from_fn(|l| {
            let lane = |j: i32| if 8 * l as i32 + j < n as i32 { -1 } else { 0 };
            _mm256_setr_epi32(
                lane(0),
                lane(1),
                lane(2),
                lane(3),
                lane(4),
                lane(5),
                lane(6),
                lane(7),
            )
        });
        for p in 0..k {
            // SAFETY: row p of B holds n floats; the masked lanes are not read.
            let b: [__m256; L] = std::array::from_fn(|l| unsafe {
                _mm256_maskload_ps(b_rows.ptr.add(p * b_rows.step + 8 * l), masks[l])
            });
            for (r, sums) in acc.iter_mut().enumerate() {
                // SAFETY: (i0 + r, p) is inside A (the caller's contract).
                let x = _mm256_set1_ps(unsafe { a_at(a, i0 + r, p) });
                for (s, b) in sums.iter_mut().zip(&b) {
                    *s = _mm256_fmadd_ps(x, *b, *s);
                }
            }
        }
        for (r, sums) in acc.iter().enumerate() {
            let mut row = [0f32; 16];
            for (l, s) in sums.iter().enumerate() {
                // SAFETY: 8 floats at row[8l..] (L ≤ 2).
                unsafe { _mm256_storeu_ps(row.as_mut_ptr().add(8 * l), *s) };
            }
            // SAFETY: the n floats of row i0 + r of C.
            unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), c.add((i0 + r) * n), n) };
        }
    }

    macro_rules! avx2_variant {
        ($name:ident, $lanes:literal, $rows:literal) => {
            /// # Safety
            /// As `super::narrow`'s, with AVX2 and FMA; `b_rows` addresses k rows of n floats.
            #[target_feature(enable = "avx2,fma")]
            pub(super) unsafe fn $name(
                m: usize,
                n: usize,
                k: usize,
                a: View,
                b_rows: BRows,
                c: *mut f32,
            ) {
                let mut i = 0;
                while i + $rows <= m {
                    // SAFETY: the caller's contract, rows i..i + R.
                    unsafe { block256::<$rows, $lanes>(i, n, k, &a, b_rows, c) };
                    i += $rows;
                }
                while i < m {
                    // SAFETY: as above, row i.
                    unsafe { block256::<1, $lanes>(i, n, k, &a, b_rows, c) };
                    i += 1;
                }
            }
        };
    }
    avx2_variant!(avx2_8, 1, 8);
    avx2_variant!(avx2_16, 2, 4);
}

/// B's rows k0..k0+kc, columns j0..j0+nr as kc rows of nr_max floats, zero-padded past nr
/// (panel p of the packing buffer).
fn pack_b(b: View, k0: usize, kc: usize, j0: usize, nr: usize, nr_max: usize, out: &mut [f32]) {
    for kk in 0..kc {
        let row = &mut out[kk * nr_max..(kk + 1) * nr_max];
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

/// Where one kernel call writes: `rows × cols` of C from `c`, row stride `ldc` (uninitialized
/// unless `accumulate`).
struct Tile<'a> {
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    /// Add to what C holds (a later KC block) rather than overwrite it.
    accumulate: bool,
    /// Added after the sum (the last KC block only), `cols` long.
    bias: Option<&'a [f32]>,
}

impl Tile<'_> {
    fn check(&self, (mr, nr): (usize, usize)) {
        assert!(self.rows <= mr && self.cols <= nr && self.rows > 0 && self.cols > 0);
        assert!(self.cols <= self.ldc);
        assert!(self.bias.is_none_or(|b| b.len() == self.cols));
    }

    /// Writes row r's sums (`acc[..cols]`), after what C holds and before the bias: the one
    /// order every kernel follows.
    ///
    /// # Safety
    /// Row r of the tile lies inside C.
    #[inline(always)]
    unsafe fn finish_row(&mut self, r: usize, acc: &[f32]) {
        // SAFETY: the caller's contract.
        let row = unsafe { self.c.add(r * self.ldc) };
        for (j, &sum) in acc.iter().enumerate().take(self.cols) {
            let mut v = sum;
            // SAFETY: j < cols, inside the row; read only once an earlier block wrote it.
            unsafe {
                if self.accumulate {
                    v += *row.add(j);
                }
                if let Some(b) = self.bias {
                    v += b[j];
                }
                row.add(j).write(v);
            }
        }
    }
}

/// The reference kernel: each element a chain of `mul_add` from zero, as the SIMD lanes do.
///
/// # Safety
/// `a` and `b` address `kc` products of the tile's rows and columns; the tile lies inside C.
unsafe fn kernel_portable(kc: usize, a: Rows, b: Panel, mut tile: Tile) {
    tile.check(Kernel::Portable.tile());
    let mut acc = [0f32; 16];
    for r in 0..tile.rows {
        for (j, s) in acc.iter_mut().enumerate().take(tile.cols) {
            let mut sum = 0f32;
            for kk in 0..kc {
                // SAFETY: the caller's contract.
                let (x, y) = unsafe { (*a.ptrs[r].add(kk * a.step), *b.ptr.add(kk * b.step + j)) };
                sum = x.mul_add(y, sum);
            }
            *s = sum;
        }
        // SAFETY: r < rows, inside C (the caller's contract).
        unsafe { tile.finish_row(r, &acc) };
    }
}

/// A register-blocked kernel for one instruction set: MR × 2·LANES tiles in 2·MR vector
/// accumulators, two loads of B and MR broadcasts of A per product, each lane summing in
/// [`kernel_portable`]'s order. Full tiles finish in vector registers, edge tiles through
/// [`Tile::finish_row`].
macro_rules! simd_kernel {
    ($name:ident, $feature:literal, mr: $mr:literal, lanes: $lanes:literal,
     $zero:ident, $load:ident, $store:ident, $splat:ident, $fmadd:ident, $add:ident) => {
        /// # Safety
        #[doc = concat!("The CPU has ", $feature, "; `a` and `b` address `kc` products of the")]
        /// tile's rows and columns; the tile lies inside C.
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        unsafe fn $name(kc: usize, a: Rows, b: Panel, mut tile: Tile) {
            use std::arch::x86_64::*;
            const MR: usize = $mr;
            const LANES: usize = $lanes;
            const NR: usize = 2 * LANES;
            tile.check((MR, NR));
            let mut c = [[$zero(); 2]; MR];
            for kk in 0..kc {
                // SAFETY: the caller's contract.
                unsafe {
                    let bk = b.ptr.add(kk * b.step);
                    let b0 = $load(bk);
                    let b1 = $load(bk.add(LANES));
                    for (r, cr) in c.iter_mut().enumerate() {
                        let ar = $splat(*a.ptrs[r].add(kk * a.step));
                        cr[0] = $fmadd(ar, b0, cr[0]);
                        cr[1] = $fmadd(ar, b1, cr[1]);
                    }
                }
            }
            if tile.rows == MR && tile.cols == NR {
                let out = tile.c;
                let bias = tile.bias.map(|v| v.as_ptr());
                for (r, cr) in c.iter().enumerate() {
                    // SAFETY: a full tile: row r's NR columns are inside C (the caller's
                    // contract), the bias holds NR floats.
                    unsafe {
                        let p = out.add(r * tile.ldc);
                        let (mut y0, mut y1) = (cr[0], cr[1]);
                        if tile.accumulate {
                            y0 = $add(y0, $load(p));
                            y1 = $add(y1, $load(p.add(LANES)));
                        }
                        if let Some(bias) = bias {
                            y0 = $add(y0, $load(bias));
                            y1 = $add(y1, $load(bias.add(LANES)));
                        }
                        $store(p, y0);
                        $store(p.add(LANES), y1);
                    }
                }
                return;
            }
            let mut spill = [0f32; NR];
            for (r, cr) in c.iter().enumerate().take(tile.rows) {
                // SAFETY: `spill` holds NR floats; r < rows, inside C (the caller's contract).
                unsafe {
                    $store(spill.as_mut_ptr(), cr[0]);
                    $store(spill.as_mut_ptr().add(LANES), cr[1]);
                    tile.finish_row(r, &spill);
                }
            }
        }
    };
}
simd_kernel!(kernel_avx512, "avx512f", mr: 8, lanes: 16,
    _mm512_setzero_ps, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_set1_ps, _mm512_fmadd_ps,
    _mm512_add_ps);
simd_kernel!(kernel_avx2, "avx2,fma", mr: 6, lanes: 8,
    _mm256_setzero_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_set1_ps, _mm256_fmadd_ps,
    _mm256_add_ps);

#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel_avx512(_: usize, _: Rows, _: Panel, _: Tile) {
    unreachable!("the AVX-512 kernel is only chosen on x86_64")
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel_avx2(_: usize, _: Rows, _: Panel, _: Tile) {
    unreachable!("the AVX2 kernel is only chosen on x86_64")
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

    /// Every kernel this CPU runs (the portable one always), and candle's matmul as `None`.
    fn kernels() -> Vec<Option<Kernel>> {
        let mut all = vec![None, Some(Kernel::Portable)];
        for k in [Kernel::Avx2Fma, Kernel::Avx512] {
            if k.supported() {
                all.push(Some(k));
            } else {
                eprintln!("this CPU has no {}: its kernel is not exercised", k.name());
            }
        }
        all
    }

    /// Shapes at the edges of every kernel's blocking (m around 6 and 8, n around 16 and 32, k
    /// around KC), a thin row, a narrow output.
    const SHAPES: [(usize, usize, usize); 9] = [
        (1, 1, 1),
        (7, 3, 31),
        (6, 17, 16),
        (8, 256, 32),
        (9, 257, 33),
        (13, 300, 47),
        (17, 513, 65),
        (256, 9, 256),
        (3, 600, 2),
    ];

    #[test]
    fn products_match_the_triple_loop_at_awkward_shapes_and_strides() {
        for kernel in kernels() {
            let mm = |a: &Tensor, b: &Tensor| matmul_with(kernel, a, b).unwrap();
            for (m, k, n) in SHAPES {
                let a = random(&[m, k], (m * 1000 + k) as u64);
                let b = random(&[k, n], (n * 1000 + k) as u64 + 7);
                let want = naive(&a, &b);
                assert_close(&mm(&a, &b), &want, k);
                // Transposed views (as the backward passes use them): (aᵀ)ᵀ and (bᵀ)ᵀ.
                let at = a.t().unwrap().contiguous().unwrap();
                let bt = b.t().unwrap().contiguous().unwrap();
                assert_close(&mm(&at.t().unwrap(), &bt.t().unwrap()), &want, k);
            }
            // Ensembles: batched, and a broadcast (stride-0) batch operand.
            let a = random(&[3, 20, 40], 1);
            let b = random(&[3, 40, 50], 2);
            assert_close(&mm(&a, &b), &naive(&a, &b), 40);
            let x = random(&[1, 20, 40], 3).broadcast_as((3, 20, 40)).unwrap();
            assert_close(&mm(&x, &b), &naive(&x.contiguous().unwrap(), &b), 40);
            // A column-sum shape: one row of ones.
            let ones = Tensor::ones((1, 300), DType::F32, &Device::Cpu).unwrap();
            let g = random(&[300, 70], 4);
            assert_close(&mm(&ones, &g), &naive(&ones, &g), 300);
        }
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.into_iter().map(f32::to_bits).collect()
    }

    #[test]
    fn every_simd_kernel_gives_the_portable_kernels_bits() {
        let simd: Vec<Kernel> = [Kernel::Avx2Fma, Kernel::Avx512]
            .into_iter()
            .filter(|k| k.supported())
            .collect();
        let portable = Some(Kernel::Portable);
        for (m, k, n) in SHAPES.into_iter().chain([(1, 700, 300), (40, 64, 64)]) {
            let a = random(&[m, k], (m * 31 + k) as u64);
            let b = random(&[k, n], (n * 17 + k) as u64);
            let bias = random(&[n], n as u64);
            let at = a.t().unwrap().contiguous().unwrap();
            let want = bits(&matmul_with(portable, &a, &b).unwrap());
            let want_t = bits(&matmul_with(portable, &at.t().unwrap(), &b).unwrap());
            let want_bias = bits(&linear_with(portable, &a, &b, &bias).unwrap());
            for &kernel in &simd {
                let got = matmul_with(Some(kernel), &a, &b).unwrap();
                assert_eq!(bits(&got), want, "{} at {m}×{k}·{k}×{n}", kernel.name());
                let got = matmul_with(Some(kernel), &at.t().unwrap(), &b).unwrap();
                assert_eq!(bits(&got), want_t, "{} on a transposed view", kernel.name());
                let got = linear_with(Some(kernel), &a, &b, &bias).unwrap();
                assert_eq!(bits(&got), want_bias, "{} with a bias", kernel.name());
            }
        }
        // An ensemble with its [E, 1, n] biases.
        let x = random(&[4, 30, 20], 21);
        let w = random(&[4, 20, 40], 22);
        let bias = random(&[4, 1, 40], 23);
        let want = bits(&linear_with(portable, &x, &w, &bias).unwrap());
        for &kernel in &simd {
            let got = linear_with(Some(kernel), &x, &w, &bias).unwrap();
            assert_eq!(bits(&got), want, "{} ensemble", kernel.name());
        }
    }

    /// Narrow products are candle's matmul bit for bit, for every kernel, at the depths and
    /// widths they take (row-major and transposed A, ensembles, with a bias), and the shapes
    /// outside them go to candle.
    #[test]
    fn narrow_products_are_candles_bit_for_bit() {
        let kernels: Vec<Kernel> = [Kernel::Portable, Kernel::Avx2Fma, Kernel::Avx512]
            .into_iter()
            .filter(|k| k.supported())
            .collect();
        for (m, k) in [
            (2, 3),
            (7, 9),
            (128, 12),
            (129, 64),
            (256, 128),
            (64, 256),
            (5, 300),
            (3, 512),
        ] {
            for n in 2..MIN_COLUMNS {
                let seed = (m * 10_000 + k * 100 + n) as u64;
                let a = random(&[m, k], seed);
                let at = random(&[k, m], seed + 1).t().unwrap();
                let b = random(&[k, n], seed + 2);
                let bias = random(&[n], seed + 3);
                // A column-major B goes to candle, whose order is then another.
                let bt = random(&[n, k], seed + 4).t().unwrap();
                assert!(takes_narrow((m, k, n), a.stride(), b.stride()));
                assert!(takes_narrow((m, k, n), at.stride(), b.stride()));
                assert!(!takes_narrow((m, k, n), a.stride(), bt.stride()));
                for &kernel in &kernels {
                    let what = format!("{} at {m}×{k}·{k}×{n}", kernel.name());
                    let ours = matmul_with(Some(kernel), &a, &bt).unwrap();
                    assert_eq!(bits(&ours), bits(&a.matmul(&bt).unwrap()), "{what}, Bᵀ");
                    for a in [&a, &at] {
                        let ours = matmul_with(Some(kernel), a, &b).unwrap();
                        assert_eq!(bits(&ours), bits(&a.matmul(&b).unwrap()), "{what}");
                        let ours = linear_with(Some(kernel), a, &b, &bias).unwrap();
                        let theirs = a.matmul(&b).unwrap().broadcast_add(&bias).unwrap();
                        assert_eq!(bits(&ours), bits(&theirs), "{what} with a bias");
                    }
                }
            }
        }
        let x = random(&[3, 40, 64], 31);
        let w = random(&[3, 64, 11], 32);
        for &kernel in &kernels {
            let ours = matmul_with(Some(kernel), &x, &w).unwrap();
            assert_eq!(
                bits(&ours),
                bits(&x.matmul(&w).unwrap()),
                "{kernel:?} ensemble"
            );
        }
        // The gradients through a narrow product are candle's autograd's, bit for bit.
        for (x_dims, w_dims, b_dims) in [
            (vec![128, 64], vec![64, 2], vec![2]),
            (vec![300, 9], vec![9, 4], vec![4]),
            (vec![2, 33, 64], vec![2, 64, 11], vec![2, 1, 11]),
        ] {
            let vars = [&x_dims, &w_dims, &b_dims]
                .map(|d| Var::from_tensor(&random(d, d.iter().product::<usize>() as u64)).unwrap());
            let [xv, wv, bv] = &vars;
            let upstream = random(
                &[&x_dims[..x_dims.len() - 1], &w_dims[w_dims.len() - 1..]].concat(),
                5,
            );
            let grads = |y: Tensor| {
                y.mul(&upstream)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap()
            };
            let theirs = grads(
                xv.matmul(wv)
                    .unwrap()
                    .broadcast_add(bv.as_tensor())
                    .unwrap(),
            );
            let theirs_plain = grads(xv.matmul(wv).unwrap());
            for &kernel in &kernels {
                let ours = grads(linear_with(Some(kernel), xv, wv, bv).unwrap());
                let ours_plain = grads(matmul_with(Some(kernel), xv, wv).unwrap());
                for var in &vars {
                    let what = format!("{kernel:?}, {x_dims:?}·{w_dims:?}, ∂/∂{:?}", var.dims());
                    assert_eq!(
                        bits(ours.get(var).unwrap()),
                        bits(theirs.get(var).unwrap()),
                        "{what}"
                    );
                    if let (Some(o), Some(t)) = (ours_plain.get(var), theirs_plain.get(var)) {
                        assert_eq!(bits(o), bits(t), "{what} without a bias");
                    }
                }
            }
        }
        for (m, k, n) in [(256, 64, 1), (256, 2, 4), (256, 513, 4), (1, 64, 2)] {
            assert!(
                !takes_narrow((m, k, n), &[k, 1], &[n, 1]),
                "{m}×{k}·{k}×{n}"
            );
        }
    }

    #[test]
    fn linear_is_the_product_then_the_bias_bit_for_bit_and_differentiates_like_candle() {
        for kernel in kernels() {
            for (x, w, bias) in [
                (random(&[37, 9], 1), random(&[9, 64], 2), random(&[64], 3)),
                (
                    random(&[5, 300], 4),
                    random(&[300, 20], 5),
                    random(&[20], 6),
                ),
                (random(&[1, 64], 7), random(&[64, 64], 8), random(&[64], 9)),
                (
                    random(&[3, 11, 9], 10),
                    random(&[3, 9, 32], 11),
                    random(&[3, 1, 32], 12),
                ),
                (
                    random(&[11, 64], 13),
                    random(&[64, 2], 14),
                    random(&[2], 15),
                ),
            ] {
                let fused = linear_with(kernel, &x, &w, &bias).unwrap();
                let apart = matmul_with(kernel, &x, &w)
                    .unwrap()
                    .broadcast_add(&bias)
                    .unwrap();
                assert_eq!(bits(&fused), bits(&apart), "{kernel:?} at {:?}", x.dims());
                // Gradients of ⟨v, x·w + b⟩ against candle's own ops.
                let vars = [&x, &w, &bias].map(|t| Var::from_tensor(t).unwrap());
                let v = random(fused.dims(), 99);
                let grads = |y: Tensor| y.mul(&v).unwrap().sum_all().unwrap().backward().unwrap();
                let [xv, wv, bv] = &vars;
                let ours = grads(linear_with(kernel, xv, wv, bv).unwrap());
                let theirs = grads(
                    xv.as_tensor()
                        .matmul(wv.as_tensor())
                        .unwrap()
                        .broadcast_add(bv.as_tensor())
                        .unwrap(),
                );
                for var in &vars {
                    let p: Vec<f32> = ours
                        .get(var)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    let q: Vec<f32> = theirs
                        .get(var)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    assert_eq!(ours.get(var).unwrap().dims(), var.dims());
                    for (p, q) in p.iter().zip(&q) {
                        assert!((p - q).abs() < 1e-4 * q.abs().max(1.0), "{p} vs {q}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_row_is_the_same_alone_and_inside_a_batch() {
        for (kernel, k) in kernels()
            .into_iter()
            .skip(1)
            .flat_map(|kn| [5, 256, 300].map(|k| (kn, k)))
        {
            let a = random(&[19, k], 11);
            let b = random(&[k, 70], 12);
            let all: Vec<Vec<f32>> = matmul_with(kernel, &a, &b).unwrap().to_vec2().unwrap();
            for (i, want) in all.iter().enumerate() {
                let one: Vec<Vec<f32>> = matmul_with(kernel, &a.narrow(0, i, 1).unwrap(), &b)
                    .unwrap()
                    .to_vec2()
                    .unwrap();
                assert_eq!(&one[0], want, "{kernel:?}: row {i}, k = {k}");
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

    /// `RAYON_NUM_THREADS=1 cargo test --release -p gyro-learner gemm_speed -- --ignored --nocapture`
    /// (one thread, as `gyro-server` runs candle's matmul)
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
        // The 64×2 default's products (forward, input and weight gradients), then larger ones.
        for (m, k, n) in [
            (256, 11, 64),
            (256, 64, 64),
            (256, 64, 2),
            (256, 2, 64),
            (64, 256, 64),
            (64, 256, 2),
            (1, 256, 64),
            (2560, 64, 64),
            (256, 128, 128),
            (256, 256, 256),
            (2560, 256, 256),
            (256, 2560, 256),
            (256, 128, 2),
            (2560, 128, 2),
            (2, 2560, 128),
        ] {
            let a = random(&[m, k], 1);
            let b = random(&[k, n], 2);
            let flop = 2.0 * (m * k * n) as f64;
            let mut line = format!("{m}×{k}·{k}×{n}:");
            for kernel in kernels() {
                let seconds = time(&|| {
                    matmul_with(kernel, &a, &b).unwrap();
                });
                let name = kernel.map_or("candle", Kernel::name);
                line += &format!(
                    " {name} {:.1} GFLOP/s ({:.3} ms);",
                    flop / seconds / 1e9,
                    seconds * 1e3
                );
            }
            println!("{line}");
        }
    }
}
