//! Plain-slice convolution kernels: im2col / col2im over tiles of output rows plus `gemm`.
//!
//! Layouts are candle's: `x` is NCHW, `w` is `[C_out, C_in, k_h, k_w]` (= a row-major
//! `[C_out, K]` matrix with `K = C_in·k_h·k_w`), `y` is NCHW. A tile of output rows
//! `r0..r1` has `nt = (r1 - r0)·W_out` pixels and its im2col matrix is `[K, nt]`, row-major.
//! Tiles keep that matrix in L2 instead of materialising it for the whole image.

use crate::winograd;
use candle_core::WithDType;
use rayon::prelude::*;
use std::any::Any;
use std::cell::RefCell;

/// Target number of elements of one im2col tile: as many f32 as fill one core's L2 (512 Ki on
/// a 2 MiB L2, 128 Ki on a 512 KiB one).
fn tile_elems() -> usize {
    crate::cache::l2_bytes() / std::mem::size_of::<f32>()
}
/// Lower bound on the pixels in a tile, so the GEMM's `n` stays large enough to be efficient.
const MIN_TILE_PIXELS: usize = 1024;

/// Shape of one convolution (dilation 1, one group).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    /// Images.
    pub batch: usize,
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (every side).
    pub pad: usize,
    /// Output height.
    pub ho: usize,
    /// Output width.
    pub wo: usize,
}

impl ConvGeom {
    /// Validates the shapes and computes the output size; errors read like candle's.
    pub fn new(
        x: &[usize],
        wt: &[usize],
        stride: usize,
        pad: usize,
    ) -> candle_core::Result<ConvGeom> {
        let (&[batch, c_in, h, w], &[c_out, c_in_w, kh, kw]) = (x, wt) else {
            candle_core::bail!("conv2d: expected 4-d input and kernel, got {x:?} and {wt:?}")
        };
        if c_in != c_in_w {
            candle_core::bail!("conv2d: input has {c_in} channels but the kernel expects {c_in_w}")
        }
        if stride == 0 {
            candle_core::bail!("conv2d: stride must be positive")
        }
        if h + 2 * pad < kh || w + 2 * pad < kw {
            candle_core::bail!(
                "conv2d: kernel {kh}x{kw} larger than padded input {h}x{w} (pad {pad})"
            )
        }
        let ho = (h + 2 * pad - kh) / stride + 1;
        let wo = (w + 2 * pad - kw) / stride + 1;
        Ok(ConvGeom {
            batch,
            c_in,
            h,
            w,
            c_out,
            kh,
            kw,
            stride,
            pad,
            ho,
            wo,
        })
    }

    /// Rows of the im2col matrix.
    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }
    fn in_image(&self) -> usize {
        self.c_in * self.h * self.w
    }
    fn out_image(&self) -> usize {
        self.c_out * self.ho * self.wo
    }
    /// A 1×1 stride-1 unpadded conv reads the input image directly as its im2col matrix.
    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }
    /// Output-row tiles `(r0, r1)`.
    fn tiles(&self) -> Vec<(usize, usize)> {
        let want = (tile_elems() / self.k().max(1)).max(MIN_TILE_PIXELS);
        let rows = want.div_ceil(self.wo.max(1)).clamp(1, self.ho.max(1));
        (0..self.ho)
            .step_by(rows)
            .map(|r0| (r0, (r0 + rows).min(self.ho)))
            .collect()
    }
    /// Output columns `lo..hi` whose input column `ox·s + kj − pad` lies inside the image.
    fn valid_cols(&self, kj: usize) -> (usize, usize) {
        let lo = if self.pad > kj {
            (self.pad - kj).div_ceil(self.stride)
        } else {
            0
        };
        let hi = if self.w + self.pad > kj {
            ((self.w - 1 + self.pad - kj) / self.stride + 1).min(self.wo)
        } else {
            0
        };
        (lo.min(self.wo), hi.max(lo.min(self.wo)))
    }
    /// Input row read by output row `oy` and kernel row `ki`, if inside the image.
    fn input_row(&self, oy: usize, ki: usize) -> Option<usize> {
        let iy = (oy * self.stride + ki).checked_sub(self.pad)?;
        (iy < self.h).then_some(iy)
    }
}

/// Fills columns `off..off + nt` of every row of `col` (row length `ld`, `K` rows) with the
/// patches of output rows `r0..r1` of one image (`nt = (r1 - r0)·W_out`).
fn im2col<T: WithDType>(
    x: &[T],
    g: &ConvGeom,
    (r0, r1): (usize, usize),
    col: &mut [T],
    ld: usize,
    off: usize,
) {
    let nt = (r1 - r0) * g.wo;
    let zero = T::from_f64(0.0);
    let plane_len = g.h * g.w;
    for ci in 0..g.c_in {
        let plane = &x[ci * plane_len..(ci + 1) * plane_len];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ((ci * g.kh + ki) * g.kw + kj) * ld + off;
                let dst = &mut col[row..row + nt];
                let (lo, hi) = g.valid_cols(kj);
                for oy in r0..r1 {
                    let seg = &mut dst[(oy - r0) * g.wo..(oy - r0 + 1) * g.wo];
                    let Some(iy) = g.input_row(oy, ki) else {
                        seg.fill(zero);
                        continue;
                    };
                    let src = &plane[iy * g.w..(iy + 1) * g.w];
                    seg[..lo].fill(zero);
                    seg[hi..].fill(zero);
                    if g.stride == 1 {
                        let ix0 = lo + kj - g.pad;
                        seg[lo..hi].copy_from_slice(&src[ix0..ix0 + (hi - lo)]);
                    } else {
                        for (ox, v) in seg.iter_mut().enumerate().take(hi).skip(lo) {
                            *v = src[ox * g.stride + kj - g.pad];
                        }
                    }
                }
            }
        }
    }
}

/// Adds the patch gradients in columns `off..off + nt` of `col` (row length `ld`; output rows
/// `r0..r1`) back into one image `dx`.
fn col2im_add<T: WithDType>(
    col: &[T],
    ld: usize,
    off: usize,
    g: &ConvGeom,
    (r0, r1): (usize, usize),
    dx: &mut [T],
) {
    let nt = (r1 - r0) * g.wo;
    let plane_len = g.h * g.w;
    for ci in 0..g.c_in {
        let plane = &mut dx[ci * plane_len..(ci + 1) * plane_len];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ((ci * g.kh + ki) * g.kw + kj) * ld + off;
                let src_rows = &col[row..row + nt];
                let (lo, hi) = g.valid_cols(kj);
                for oy in r0..r1 {
                    let Some(iy) = g.input_row(oy, ki) else {
                        continue;
                    };
                    let seg = &src_rows[(oy - r0) * g.wo..(oy - r0 + 1) * g.wo];
                    let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                    if g.stride == 1 {
                        let ix0 = lo + kj - g.pad;
                        for (d, &s) in dst[ix0..ix0 + (hi - lo)].iter_mut().zip(&seg[lo..hi]) {
                            *d += s;
                        }
                    } else {
                        for (ox, &s) in seg.iter().enumerate().take(hi).skip(lo) {
                            dst[ox * g.stride + kj - g.pad] += s;
                        }
                    }
                }
            }
        }
    }
}

/// Row-major GEMM `dst (m×n, row stride dst_rs) (+)= lhs (m×k) · rhs (k×n)` with explicit
/// strides for the operands.
///
/// # Safety
/// Every index the strides address must lie inside the allocations behind the pointers.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_into<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    lhs: *const T,
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: *const T,
    (rhs_rs, rhs_cs): (usize, usize),
    par: gemm::Parallelism,
) {
    let one = T::from_f64(1.0);
    // SAFETY: forwarded to the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs,
            lhs_cs as isize,
            lhs_rs as isize,
            rhs,
            rhs_cs as isize,
            rhs_rs as isize,
            one,
            one,
            false,
            false,
            false,
            par,
        )
    }
}

/// Per-worker scratch: the im2col matrix and a `[C_out, pixels]` staging matrix.
struct Scratch<T> {
    col: Vec<T>,
    tmp: Vec<T>,
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Scratch {
            col: Vec::new(),
            tmp: Vec::new(),
        }
    }
}

/// How a batch is split: `per_unit` images per work unit (several small images are packed into
/// one GEMM so that its `n` stays large), units spread over rayon when there are enough of
/// them, otherwise run in turn with a parallel GEMM.
pub(crate) fn plan(g: &ConvGeom) -> (usize, bool, gemm::Parallelism) {
    let threads = rayon::current_num_threads().max(1);
    let hw = g.ho * g.wo;
    let per_unit = if hw == 0 || hw >= MIN_TILE_PIXELS {
        1
    } else {
        MIN_TILE_PIXELS
            .div_ceil(hw)
            .min(g.batch.div_ceil(threads))
            .max(1)
    };
    let units = g.batch.div_ceil(per_unit);
    match threads {
        1 => (per_unit, false, gemm::Parallelism::None),
        t if units >= t => (per_unit, true, gemm::Parallelism::None),
        t => (per_unit, false, gemm::Parallelism::Rayon(t)),
    }
}

/// Unit `i` of `len` elements of `v` (the last unit may be shorter).
pub(crate) fn unit<T>(v: &[T], i: usize, len: usize) -> &[T] {
    &v[i * len..((i + 1) * len).min(v.len())]
}

/// Runs `f` with a scratch `S` kept by this thread from its previous call (a new one the
/// first time, or while a call further up this thread's stack holds it).
///
/// Why: the kernels' buffers are sized by the layer, and a new one is zero-filled on first
/// use; allocated per call, that fill ran on every convolution of every step.
pub(crate) fn with_kept<S: Default + 'static, R>(f: impl FnOnce(&mut S) -> R) -> R {
    thread_local! {
        static KEPT: RefCell<Vec<Box<dyn Any>>> = const { RefCell::new(Vec::new()) };
    }
    let taken = KEPT.with(|kept| {
        let mut kept = kept.borrow_mut();
        // the last one put back: after a nested call, the outer call's
        let at = kept.iter().rposition(|s| s.is::<S>())?;
        kept.swap_remove(at).downcast::<S>().ok()
    });
    let mut scratch = taken.unwrap_or_default();
    let result = f(&mut scratch);
    KEPT.with(|kept| kept.borrow_mut().push(scratch));
    result
}

/// Runs `f(i, out_i, scratch)` for each `unit_len`-element unit `out_i` of `out`: spread over
/// the rayon pool when `parallel`, else in turn; each thread's scratch is [`with_kept`].
pub(crate) fn for_each_unit<T: Send, S: Default + 'static>(
    out: &mut [T],
    unit_len: usize,
    parallel: bool,
    f: impl Fn(usize, &mut [T], &mut S) + Sync + Send,
) {
    if parallel {
        out.par_chunks_mut(unit_len)
            .enumerate()
            .for_each(|(i, o)| with_kept(|s| f(i, o, s)));
    } else {
        with_kept(|s| {
            for (i, o) in out.chunks_mut(unit_len).enumerate() {
                f(i, o, s);
            }
        })
    }
}

/// Sums `add_unit(i, acc)` over units `0..units` so that a fixed thread count gives the same
/// bits every run: the units are cut into fixed contiguous groups (one per thread when
/// `parallel`, else a single group on this thread), each group accumulates into its own
/// `new()` in unit order, and `merge` folds the groups in group order. (rayon's `fold` groups
/// by work stealing, which made the sum, and so training, differ from run to run.)
pub(crate) fn sum_in_fixed_groups<A: Send>(
    units: usize,
    parallel: bool,
    new: impl Fn() -> A + Sync,
    add_unit: impl Fn(usize, &mut A) + Sync,
    merge: impl Fn(&mut A, A),
) -> A {
    let threads = if parallel {
        rayon::current_num_threads().max(1)
    } else {
        1
    };
    let per_group = units.div_ceil(threads).max(1);
    let group = |gi: usize| {
        let mut acc = new();
        for i in gi * per_group..((gi + 1) * per_group).min(units) {
            add_unit(i, &mut acc);
        }
        acc
    };
    let groups = units.div_ceil(per_group);
    let partials: Vec<A> = if parallel {
        (0..groups).into_par_iter().map(group).collect()
    } else {
        (0..groups).map(group).collect()
    };
    let mut parts = partials.into_iter();
    let mut total = parts.next().unwrap_or_else(&new);
    for part in parts {
        merge(&mut total, part);
    }
    total
}

/// `len` zeros, written rather than taken from fresh zero pages: an accumulating GEMM reads
/// before it writes, which on never-touched pages costs a copy-on-write fault and a TLB
/// shootdown per page.
pub(crate) fn written_zeros<T: WithDType>(len: usize) -> Vec<T> {
    let mut v = Vec::with_capacity(len);
    v.resize(len, T::from_f64(0.0));
    v
}

/// Copies the `[C_out, hw]` blocks of consecutive images into one `[C_out, imgs·hw]` matrix.
fn pack_images<T: WithDType>(g: &ConvGeom, images: &[T], packed: &mut Vec<T>) {
    let (hw, out) = (g.ho * g.wo, g.out_image());
    let imgs = images.len() / out;
    let nt = imgs * hw;
    packed.resize(g.c_out * nt, T::from_f64(0.0));
    for j in 0..imgs {
        for co in 0..g.c_out {
            let a = j * out + co * hw;
            let b = co * nt + j * hw;
            packed[b..b + hw].copy_from_slice(&images[a..a + hw]);
        }
    }
}

/// The `[k, nt]` patch matrix of output rows `r0..r1` of one image and its row stride: the
/// input itself for a 1×1 stride-1 conv, else im2col into `col`.
fn tile_patches<'a, T: WithDType>(
    g: &ConvGeom,
    x: &'a [T],
    (r0, r1): (usize, usize),
    col: &'a mut Vec<T>,
) -> (&'a [T], usize) {
    let nt = (r1 - r0) * g.wo;
    if g.is_pointwise() {
        (&x[r0 * g.wo..], g.ho * g.wo)
    } else {
        col.resize(g.k() * nt, T::from_f64(0.0));
        im2col(x, g, (r0, r1), col, nt, 0);
        (&col[..], nt)
    }
}

/// Forward of one unit: `y = W · im2col(x)`.
fn forward_unit<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    wt: &[T],
    bias_relu: Option<&[T]>,
    y: &mut [T],
    s: &mut Scratch<T>,
    par: gemm::Parallelism,
) {
    let (k, hw) = (g.k(), g.ho * g.wo);
    let imgs = y.len() / g.out_image();
    let zero = T::from_f64(0.0);
    if imgs == 1 {
        for (r0, r1) in g.tiles() {
            let nt = (r1 - r0) * g.wo;
            let (rhs, rhs_rs) = tile_patches(g, x, (r0, r1), &mut s.col);
            // SAFETY: y holds c_out rows of hw, tile columns r0·wo..r1·wo; wt is [c_out, k];
            // rhs is [k, nt] with row stride rhs_rs.
            unsafe {
                gemm_into(
                    (g.c_out, nt, k),
                    y[r0 * g.wo..].as_mut_ptr(),
                    hw,
                    false,
                    wt.as_ptr(),
                    (k, 1),
                    rhs.as_ptr(),
                    (rhs_rs, 1),
                    par,
                )
            }
            if let Some(b) = bias_relu {
                // while the tile is still in cache
                for (co, &bc) in b.iter().enumerate() {
                    add_relu(&mut y[co * hw + r0 * g.wo..co * hw + r1 * g.wo], bc);
                }
            }
        }
        return;
    }
    let nt = imgs * hw;
    s.col.resize(k * nt, zero);
    for j in 0..imgs {
        im2col(&x[j * g.in_image()..], g, (0, g.ho), &mut s.col, nt, j * hw);
    }
    s.tmp.resize(g.c_out * nt, zero);
    // SAFETY: tmp is [c_out, nt], wt [c_out, k], col [k, nt], all row-major.
    unsafe {
        gemm_into(
            (g.c_out, nt, k),
            s.tmp.as_mut_ptr(),
            nt,
            false,
            wt.as_ptr(),
            (k, 1),
            s.col.as_ptr(),
            (nt, 1),
            par,
        )
    }
    for j in 0..imgs {
        for co in 0..g.c_out {
            let a = j * g.out_image() + co * hw;
            let dst = &mut y[a..a + hw];
            dst.copy_from_slice(&s.tmp[co * nt + j * hw..co * nt + (j + 1) * hw]);
            if let Some(b) = bias_relu {
                add_relu(dst, b[co]);
            }
        }
    }
}

/// `v = max(v + b, 0)` in place.
fn add_relu<T: WithDType>(v: &mut [T], b: T) {
    let zero = T::from_f64(0.0);
    for x in v {
        let t = *x + b;
        *x = if t > zero { t } else { zero };
    }
}

/// Input gradient of one unit: `dx = col2im(Wᵀ · dy)`.
fn grad_input_unit<T: WithDType>(
    g: &ConvGeom,
    dy: &[T],
    wt: &[T],
    dx: &mut [T],
    s: &mut Scratch<T>,
    par: gemm::Parallelism,
) {
    let (k, hw) = (g.k(), g.ho * g.wo);
    let imgs = dy.len() / g.out_image();
    let zero = T::from_f64(0.0);
    if !g.is_pointwise() {
        // Written before col2im reads it: adding into never-touched zero pages costs a
        // copy-on-write fault and a TLB shootdown per page (6 % of a VGG step in `perf`).
        dx.fill(zero);
    }
    if imgs == 1 {
        for (r0, r1) in g.tiles() {
            let nt = (r1 - r0) * g.wo;
            let pointwise = g.is_pointwise();
            let (dst, dst_rs) = if pointwise {
                (dx[r0 * g.wo..].as_mut_ptr(), hw)
            } else {
                s.col.resize(k * nt, zero);
                (s.col.as_mut_ptr(), nt)
            };
            // SAFETY: Wᵀ is read from the [c_out, k] kernel with strides (1, k); dy tile
            // columns r0·wo..r1·wo of c_out rows of hw; dst is [k, nt] with row stride dst_rs.
            unsafe {
                gemm_into(
                    (k, nt, g.c_out),
                    dst,
                    dst_rs,
                    false,
                    wt.as_ptr(),
                    (1, k),
                    dy[r0 * g.wo..].as_ptr(),
                    (hw, 1),
                    par,
                )
            }
            if !pointwise {
                col2im_add(&s.col, nt, 0, g, (r0, r1), dx);
            }
        }
        return;
    }
    let nt = imgs * hw;
    pack_images(g, dy, &mut s.tmp);
    s.col.resize(k * nt, zero);
    // SAFETY: col is [k, nt]; Wᵀ read with strides (1, k); tmp is [c_out, nt].
    unsafe {
        gemm_into(
            (k, nt, g.c_out),
            s.col.as_mut_ptr(),
            nt,
            false,
            wt.as_ptr(),
            (1, k),
            s.tmp.as_ptr(),
            (nt, 1),
            par,
        )
    }
    for j in 0..imgs {
        col2im_add(
            &s.col,
            nt,
            j * hw,
            g,
            (0, g.ho),
            &mut dx[j * g.in_image()..],
        );
    }
}

/// Weight-gradient contribution of one unit: `dw += dy · im2col(x)ᵀ`.
fn grad_weight_unit<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    dy: &[T],
    dw: &mut [T],
    s: &mut Scratch<T>,
    par: gemm::Parallelism,
) {
    let (k, hw) = (g.k(), g.ho * g.wo);
    let imgs = dy.len() / g.out_image();
    let zero = T::from_f64(0.0);
    if imgs == 1 {
        for (r0, r1) in g.tiles() {
            let nt = (r1 - r0) * g.wo;
            let (rhs, rhs_cs) = tile_patches(g, x, (r0, r1), &mut s.col);
            // SAFETY: dy tile is [c_out, nt] with row stride hw; the transposed patch matrix
            // is read with strides (1, rhs_cs) from a [k, ·] buffer; dw is [c_out, k].
            unsafe {
                gemm_into(
                    (g.c_out, k, nt),
                    dw.as_mut_ptr(),
                    k,
                    true,
                    dy[r0 * g.wo..].as_ptr(),
                    (hw, 1),
                    rhs.as_ptr(),
                    (1, rhs_cs),
                    par,
                )
            }
        }
        return;
    }
    let nt = imgs * hw;
    s.col.resize(k * nt, zero);
    for j in 0..imgs {
        im2col(&x[j * g.in_image()..], g, (0, g.ho), &mut s.col, nt, j * hw);
    }
    pack_images(g, dy, &mut s.tmp);
    // SAFETY: tmp is [c_out, nt]; colᵀ read with strides (1, nt) from [k, nt]; dw [c_out, k].
    unsafe {
        gemm_into(
            (g.c_out, k, nt),
            dw.as_mut_ptr(),
            k,
            true,
            s.tmp.as_ptr(),
            (nt, 1),
            s.col.as_ptr(),
            (1, nt),
            par,
        )
    }
}

/// Forward convolution of a whole batch; with `bias_relu` the result is `relu(conv + b)`.
/// 3×3 stride-1 pad-1 convolutions with enough channels run on Winograd F(2×2, 3×3).
pub fn conv_forward<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    wt: &[T],
    bias_relu: Option<&[T]>,
) -> Vec<T> {
    if winograd::applies(g) {
        return winograd::forward(g, x, wt, bias_relu);
    }
    im2col_forward(g, x, wt, bias_relu)
}

/// Gradient of the loss with respect to the input.
pub fn conv_grad_input<T: WithDType>(g: &ConvGeom, dy: &[T], wt: &[T]) -> Vec<T> {
    if winograd::applies(g) {
        return winograd::grad_input(g, (dy, None), wt);
    }
    im2col_grad_input(g, dy, wt)
}

/// Gradient of the loss with respect to the kernel, summed over the batch.
pub fn conv_grad_weight<T: WithDType>(g: &ConvGeom, x: &[T], dy: &[T]) -> Vec<T> {
    if winograd::applies(g) {
        return winograd::grad_weight(g, x, (dy, None)).0;
    }
    im2col_grad_weight(g, x, dy)
}

/// Backward of `y = relu(conv(x, w) + b)` from its output `y` and `dy`: the input gradient
/// (when `want_dx`), the kernel gradient and the bias gradient. On Winograd the ReLU mask is
/// applied while `dy` is read, so no masked copy of `dy` is made; the im2col path masks first.
pub fn conv_bias_relu_backward<T: WithDType>(
    g: &ConvGeom,
    (x, wt): (&[T], &[T]),
    (y, dy): (&[T], &[T]),
    want_dx: bool,
) -> (Option<Vec<T>>, Vec<T>, Vec<T>) {
    let to_t = |sums: Vec<f64>| sums.into_iter().map(T::from_f64).collect::<Vec<T>>();
    if winograd::applies(g) {
        let dx = want_dx.then(|| winograd::grad_input(g, (dy, Some(y)), wt));
        let (dw, db) = winograd::grad_weight(g, x, (dy, Some(y)));
        return (dx, dw, to_t(db));
    }
    let (dz, db) = crate::bias::relu_mask_and_channel_sums(y, dy, (g.batch, g.c_out, g.ho * g.wo));
    let dx = want_dx.then(|| im2col_grad_input(g, &dz, wt));
    (dx, im2col_grad_weight(g, x, &dz), to_t(db))
}

/// [`conv_forward`] on im2col + GEMM, for every shape.
pub(crate) fn im2col_forward<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    wt: &[T],
    bias_relu: Option<&[T]>,
) -> Vec<T> {
    let mut y = vec![T::from_f64(0.0); g.batch * g.out_image()];
    if g.out_image() == 0 || g.in_image() == 0 {
        return y;
    }
    let (per, parallel, par) = plan(g);
    let (x_len, y_len) = (per * g.in_image(), per * g.out_image());
    for_each_unit(&mut y, y_len, parallel, |i, yu, s| {
        forward_unit(g, unit(x, i, x_len), wt, bias_relu, yu, s, par)
    });
    y
}

/// [`conv_grad_input`] on GEMM + col2im, for every shape.
pub(crate) fn im2col_grad_input<T: WithDType>(g: &ConvGeom, dy: &[T], wt: &[T]) -> Vec<T> {
    let mut dx = vec![T::from_f64(0.0); g.batch * g.in_image()];
    if g.in_image() == 0 || g.out_image() == 0 {
        return dx;
    }
    let (per, parallel, par) = plan(g);
    let (x_len, y_len) = (per * g.in_image(), per * g.out_image());
    for_each_unit(&mut dx, x_len, parallel, |i, dxu, s| {
        grad_input_unit(g, unit(dy, i, y_len), wt, dxu, s, par)
    });
    dx
}

/// [`conv_grad_weight`] on im2col + GEMM, for every shape.
pub(crate) fn im2col_grad_weight<T: WithDType>(g: &ConvGeom, x: &[T], dy: &[T]) -> Vec<T> {
    let len = g.c_out * g.k();
    let zero = T::from_f64(0.0);
    if g.in_image() == 0 || g.out_image() == 0 {
        return vec![zero; len];
    }
    let (per, parallel, par) = plan(g);
    let (x_len, y_len) = (per * g.in_image(), per * g.out_image());
    let dw = sum_in_fixed_groups(
        g.batch.div_ceil(per),
        parallel,
        || written_zeros(len),
        |i, dw| {
            with_kept(|s| grad_weight_unit(g, unit(x, i, x_len), unit(dy, i, y_len), dw, s, par))
        },
        |total, part| total.iter_mut().zip(&part).for_each(|(a, &b)| *a += b),
    );
    dw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_scratch_is_reused_and_a_nested_call_gets_its_own() {
        #[derive(Default)]
        struct Probe(Vec<u32>);
        with_kept(|p: &mut Probe| p.0.push(1));
        with_kept(|p: &mut Probe| {
            assert_eq!(p.0, [1], "the previous call's scratch");
            with_kept(|q: &mut Probe| {
                assert!(q.0.is_empty(), "the outer call holds the kept one");
                q.0.push(9);
            });
            p.0.push(2);
        });
        with_kept(|p: &mut Probe| assert_eq!(p.0, [1, 2], "the outer call's, put back last"));
        let other = std::thread::spawn(|| with_kept(|p: &mut Probe| p.0.len()));
        assert_eq!(other.join().unwrap(), 0, "kept per thread");
    }
}
