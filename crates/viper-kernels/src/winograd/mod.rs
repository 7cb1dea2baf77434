//! Winograd F(2×2, 3×3) for the 3×3, stride-1, pad-1 convolutions of VGG: each 2×2 output
//! tile is `Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A` over its 4×4 input patch `d`, so the channel
//! contraction becomes 16 GEMMs (one per transform position ξ) with 2.25× fewer
//! multiply-adds than im2col (Lavin & Gray, "Fast Algorithms for Convolutional Neural
//! Networks", 2016). F(2×2, 3×3) only uses the constants 0, ±1 and ½, so it rounds about like
//! a direct convolution; larger tiles would not.
//!
//! The backward passes are the same algorithm run backwards:
//! * input gradient: a stride-1 pad-1 3×3 convolution of `dy` with the spatially flipped,
//!   transposed kernel, i.e. this forward again;
//! * weight gradient: `dU_ξ = Σ_tiles dM_ξ · V_ξᵀ` with `dM = A dY Aᵀ` the adjoint of the
//!   output transform, then `dg = Gᵀ dU G`, the adjoint of the filter transform.
//!
//! Layouts: `U` is `[16][C_out][C_in]`; a block of `nb` tiles has `V` `[16][C_in][nb]` and `M`
//! `[16][C_out][nb]`, each row followed by [`ROW_PAD`] unused elements (the transforms run whole
//! 16-element vector chunks past a row's end), so every GEMM reads and writes row-major
//! matrices with row stride `nb + ROW_PAD`. Tiles are
//! numbered image by image, then row by row; a block is a range of those numbers, small enough
//! that its `V` and `M` stay in L2 while the 16 GEMMs run.

use crate::conv_kernels::{
    for_each_unit, gemm_into, plan, sum_in_fixed_groups, unit, with_kept, written_zeros, ConvGeom,
};
use crate::simd::multiversion;
use candle_core::WithDType;
use rayon::prelude::*;
use transforms::{transform_input, transform_output_grad, write_output, Staging};

mod transforms;

/// Budget for one block's `V` + `M` (elements): 1.5 MiB of f32, within a 2 MiB L2.
const BLOCK_ELEMS: usize = 3 << 17;
/// Fewest tiles in a block, so each GEMM's `n` stays large enough to be efficient.
const MIN_BLOCK_TILES: usize = 64;
/// Below this many input or output channels the transforms cost more than the GEMMs save.
const MIN_CHANNELS: usize = 16;

/// Whether [`forward`] and [`grad_weight`] handle this convolution.
pub(crate) fn applies(g: &ConvGeom) -> bool {
    g.kh == 3
        && g.kw == 3
        && g.stride == 1
        && g.pad == 1
        && g.c_in >= MIN_CHANNELS
        && g.c_out >= MIN_CHANNELS
}

/// Tile grid of one image and the tile-range blocks of a unit of `imgs` images.
#[derive(Clone, Copy)]
struct Tiling {
    th: usize,
    tw: usize,
    block: usize,
}

impl Tiling {
    fn new(g: &ConvGeom) -> Tiling {
        // a block holds V (c_in rows per position) and M (c_out rows)
        let block = (BLOCK_ELEMS / (16 * (g.c_in + g.c_out).max(1))).max(MIN_BLOCK_TILES);
        Tiling {
            th: g.ho.div_ceil(2),
            tw: g.wo.div_ceil(2),
            block,
        }
    }
    fn per_image(&self) -> usize {
        self.th * self.tw
    }
    fn blocks(&self, imgs: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        // equal blocks: a short last block would make a GEMM with a tiny n
        let total = imgs * self.per_image();
        let size = total.div_ceil(total.div_ceil(self.block).max(1)).max(1);
        (0..total)
            .step_by(size)
            .map(move |t0| (t0, (t0 + size).min(total)))
    }
}

/// Unused elements after every row of `V`, `M` and the transforms' staging buffers.
const ROW_PAD: usize = 16;

/// Kernels per parallel work item of the filter transforms.
const FILTER_CHUNK: usize = 4096;
/// Kernels transformed together, one per vector lane, in the filter transforms.
const LANES: usize = 64;

/// `G·[g0, g1, g2]` lane by lane: `(g0, ½(g0 + g1 + g2), ½(g0 − g1 + g2), g2)`.
#[inline(always)]
fn g_apply<T: WithDType>(g: [&[T; LANES]; 3], out: [&mut [T; LANES]; 4]) {
    let half = T::from_f64(0.5);
    let [o0, o1, o2, o3] = out;
    for i in 0..LANES {
        let (a, b, c) = (g[0][i], g[1][i], g[2][i]);
        o0[i] = a;
        o1[i] = half * (a + b + c);
        o2[i] = half * (a - b + c);
        o3[i] = c;
    }
}

/// `Gᵀ·[v0, v1, v2, v3]` lane by lane: `(v0 + ½(v1 + v2), ½(v1 − v2), ½(v1 + v2) + v3)`.
#[inline(always)]
fn gt_apply<T: WithDType>(v: [&[T; LANES]; 4], out: [&mut [T; LANES]; 3]) {
    let half = T::from_f64(0.5);
    let [o0, o1, o2] = out;
    for i in 0..LANES {
        let (s, d) = (half * (v[1][i] + v[2][i]), half * (v[1][i] - v[2][i]));
        o0[i] = v[0][i] + s;
        o1[i] = d;
        o2[i] = s + v[3][i];
    }
}

/// [`filter_transform`] of one work item: `kernels` (9 values each) into the same range of
/// the 16 rows of `U`, [`LANES`] kernels at a time in structure-of-arrays form so that every
/// step is lane-wise arithmetic.
#[inline(always)]
fn filter_item_body<T: WithDType>(kernels: &[T], rows: &mut [&mut [T]]) {
    let zero = T::from_f64(0.0);
    let (mut g, mut c, mut u) = ([[zero; LANES]; 9], [[zero; LANES]; 12], [[zero; LANES]; 16]);
    for (chunk_index, chunk) in kernels.chunks(9 * LANES).enumerate() {
        let n = chunk.len() / 9;
        for (i, k) in chunk.chunks_exact(9).enumerate() {
            for j in 0..9 {
                g[j][i] = k[j];
            }
        }
        // c[4j + a] = (G·g)[a][j] (column j of g), then u[4a + b] = (G·(G·g)ᵀ)[b] of row a
        for j in 0..3 {
            let [c0, c1, c2, c3] = c[4 * j..4 * j + 4].each_mut_array();
            g_apply([&g[j], &g[3 + j], &g[6 + j]], [c0, c1, c2, c3]);
        }
        for a in 0..4 {
            let [u0, u1, u2, u3] = u[4 * a..4 * a + 4].each_mut_array();
            g_apply([&c[a], &c[4 + a], &c[8 + a]], [u0, u1, u2, u3]);
        }
        let at = chunk_index * LANES;
        for (row, ux) in rows.iter_mut().zip(&u) {
            row[at..at + n].copy_from_slice(&ux[..n]);
        }
    }
}

/// [`filter_transform_adjoint`] of one work item: kernels `p0 ..` from the 16 rows of `dU`.
#[inline(always)]
fn filter_adjoint_item_body<T: WithDType>(du: &[T], n: usize, p0: usize, kernels: &mut [T]) {
    let zero = T::from_f64(0.0);
    let (mut d, mut r, mut w) = ([[zero; LANES]; 16], [[zero; LANES]; 12], [[zero; LANES]; 9]);
    for (chunk_index, chunk) in kernels.chunks_mut(9 * LANES).enumerate() {
        let (m, at) = (chunk.len() / 9, p0 + chunk_index * LANES);
        for (xi, dx) in d.iter_mut().enumerate() {
            dx[..m].copy_from_slice(&du[xi * n + at..][..m]);
        }
        // r[3b + i] = (Gᵀ·dU)[i][b] (column b of dU), then w[3i + j] = ((Gᵀ·dU)·G)[i][j]
        for b in 0..4 {
            let [r0, r1, r2] = r[3 * b..3 * b + 3].each_mut_array();
            gt_apply([&d[b], &d[4 + b], &d[8 + b], &d[12 + b]], [r0, r1, r2]);
        }
        for i in 0..3 {
            let [w0, w1, w2] = w[3 * i..3 * i + 3].each_mut_array();
            gt_apply([&r[i], &r[3 + i], &r[6 + i], &r[9 + i]], [w0, w1, w2]);
        }
        for (i, k) in chunk.chunks_exact_mut(9).enumerate() {
            for j in 0..9 {
                k[j] = w[j][i];
            }
        }
    }
}

/// Mutable references to each element of a slice of known length, as an array.
trait EachMutArray<T> {
    fn each_mut_array<const N: usize>(&mut self) -> [&mut T; N];
}

impl<T> EachMutArray<T> for [T] {
    fn each_mut_array<const N: usize>(&mut self) -> [&mut T; N] {
        let array: &mut [T; N] = self.try_into().expect("slice of the array's length");
        array.each_mut()
    }
}

multiversion! {
    /// [`filter_item_body`] on the widest vector unit.
    fn filter_item => filter_item_body(kernels: &[T], rows: &mut [&mut [T]])
}

multiversion! {
    /// [`filter_adjoint_item_body`] on the widest vector unit.
    fn filter_adjoint_item => filter_adjoint_item_body(
        du: &[T],
        n: usize,
        p0: usize,
        kernels: &mut [T],
    )
}

/// `G g Gᵀ` of every (c_out, c_in) kernel, as `[16][C_out][C_in]`.
fn filter_transform<T: WithDType>(w: &[T], c_out: usize, c_in: usize) -> Vec<T> {
    let n = c_out * c_in;
    let mut u = vec![T::from_f64(0.0); 16 * n];
    // each work item owns the same kernel range of all 16 rows
    let mut items: Vec<Vec<&mut [T]>> = (0..n.div_ceil(FILTER_CHUNK)).map(|_| Vec::new()).collect();
    for row in u.chunks_mut(n.max(1)) {
        for (item, piece) in items.iter_mut().zip(row.chunks_mut(FILTER_CHUNK)) {
            item.push(piece);
        }
    }
    items
        .into_par_iter()
        .zip(w.par_chunks(9 * FILTER_CHUNK))
        .for_each(|(mut rows, kernels)| filter_item(kernels, &mut rows));
    u
}

/// `Gᵀ dU G`: the adjoint of [`filter_transform`], back to `[C_out, C_in, 3, 3]`.
fn filter_transform_adjoint<T: WithDType>(du: &[T], c_out: usize, c_in: usize) -> Vec<T> {
    let n = c_out * c_in;
    let mut w = vec![T::from_f64(0.0); 9 * n];
    w.par_chunks_mut(9 * FILTER_CHUNK)
        .enumerate()
        .for_each(|(item, kernels)| filter_adjoint_item(du, n, item * FILTER_CHUNK, kernels));
    w
}

/// Which matrix of `U` a GEMM reads as its left operand.
#[derive(Clone, Copy)]
enum KernelView {
    /// `U_ξ` itself: the forward convolution.
    Direct,
    /// `U_σ(ξ)ᵀ`, where σ swaps transform rows/columns 0 and 3: the transform of the kernel
    /// flipped in space with its channel axes swapped, since `G·rev(g)` is `G·g` with entries
    /// 0 and 3 swapped. Convolving `dy` with it gives the input gradient.
    FlippedTransposed,
}

impl KernelView {
    /// Offset of the operand in `U` and its (row, column) strides, for position `xi` of a
    /// convolution with geometry `g` (the input-gradient geometry for `FlippedTransposed`).
    fn operand(self, g: &ConvGeom, xi: usize) -> (usize, (usize, usize)) {
        let n = g.c_out * g.c_in;
        match self {
            KernelView::Direct => (xi * n, (g.c_in, 1)),
            KernelView::FlippedTransposed => {
                let sigma = |i: usize| if i == 0 || i == 3 { 3 - i } else { i };
                ((4 * sigma(xi / 4) + sigma(xi % 4)) * n, (1, g.c_out))
            }
        }
    }
}

/// Per-worker buffers: one block's `V` and `M` (or `dM`).
struct Scratch<T> {
    v: Vec<T>,
    m: Vec<T>,
    lines: Staging<T>,
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Scratch {
            v: Vec::new(),
            m: Vec::new(),
            lines: Staging::default(),
        }
    }
}

/// Forward of one unit of images.
#[allow(clippy::too_many_arguments)]
fn forward_unit<T: WithDType>(
    g: &ConvGeom,
    tiling: &Tiling,
    (u, view): (&[T], KernelView),
    x: (&[T], Option<&[T]>),
    bias_relu: Option<&[T]>,
    y: &mut [T],
    s: &mut Scratch<T>,
    par: gemm::Parallelism,
) {
    let imgs = y.len() / (g.c_out * g.ho * g.wo);
    let zero = T::from_f64(0.0);
    for (t0, t1) in tiling.blocks(imgs) {
        let nb = t1 - t0;
        let nbp = nb + ROW_PAD;
        transform_input(g, tiling, x, (t0, t1), &mut s.v, &mut s.lines);
        s.m.resize(16 * g.c_out * nbp, zero);
        for xi in 0..16 {
            let (offset, strides) = view.operand(g, xi);
            // SAFETY: M_ξ is [c_out, nb] and V_ξ [c_in, nb], row-major with row stride nbp, in
            // sized above; the U operand is a [c_out, c_in] matrix of `u` with these strides.
            unsafe {
                gemm_into(
                    (g.c_out, nb, g.c_in),
                    s.m[xi * g.c_out * nbp..].as_mut_ptr(),
                    nbp,
                    false,
                    u[offset..].as_ptr(),
                    strides,
                    s.v[xi * g.c_in * nbp..].as_ptr(),
                    (nbp, 1),
                    par,
                )
            }
        }
        write_output(g, tiling, &s.m, (t0, t1), bias_relu, y, &mut s.lines);
    }
}

/// `y = conv3x3(x, w)` (stride 1, pad 1), then `relu(y + b)` if `bias_relu` is given.
pub(crate) fn forward<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    w: &[T],
    bias_relu: Option<&[T]>,
) -> Vec<T> {
    let u = filter_transform(w, g.c_out, g.c_in);
    convolve(g, (x, None), (&u, KernelView::Direct), bias_relu)
}

/// Input gradient: the convolution of `dy` (times `[y > 0]` when the ReLU output `y` is
/// given) with `w` flipped in space and with its channel axes swapped, read from the transform
/// of `w` itself ([`KernelView::FlippedTransposed`]).
pub(crate) fn grad_input<T: WithDType>(
    g: &ConvGeom,
    (dy, relu_out): (&[T], Option<&[T]>),
    w: &[T],
) -> Vec<T> {
    let u = filter_transform(w, g.c_out, g.c_in);
    let gt = ConvGeom {
        c_in: g.c_out,
        c_out: g.c_in,
        ..*g
    };
    convolve(
        &gt,
        (dy, relu_out),
        (&u, KernelView::FlippedTransposed),
        None,
    )
}

/// The batch loop shared by [`forward`] and [`grad_input`].
fn convolve<T: WithDType>(
    g: &ConvGeom,
    (x, mask): (&[T], Option<&[T]>),
    kernel: (&[T], KernelView),
    bias_relu: Option<&[T]>,
) -> Vec<T> {
    let out_image = g.c_out * g.ho * g.wo;
    let mut y = vec![T::from_f64(0.0); g.batch * out_image];
    let tiling = Tiling::new(g);
    let (per, parallel, par) = plan(g);
    let (x_len, y_len) = (per * g.c_in * g.h * g.w, per * out_image);
    for_each_unit(&mut y, y_len, parallel, |i, yu, s| {
        let xu = (unit(x, i, x_len), mask.map(|m| unit(m, i, x_len)));
        forward_unit(g, &tiling, kernel, xu, bias_relu, yu, s, par)
    });
    y
}

/// `dU += Σ over the unit's tiles of dM_ξ · V_ξᵀ`.
#[allow(clippy::too_many_arguments)]
fn grad_weight_unit<T: WithDType>(
    g: &ConvGeom,
    tiling: &Tiling,
    x: &[T],
    dy: (&[T], Option<&[T]>),
    (du, db): (&mut [T], &mut [f64]),
    s: &mut Scratch<T>,
    par: gemm::Parallelism,
) {
    let imgs = dy.0.len() / (g.c_out * g.ho * g.wo);
    for (t0, t1) in tiling.blocks(imgs) {
        let (nb, nbp) = (t1 - t0, t1 - t0 + ROW_PAD);
        transform_input(g, tiling, (x, None), (t0, t1), &mut s.v, &mut s.lines);
        transform_output_grad(g, tiling, dy, (t0, t1), &mut s.m, &mut s.lines, db);
        for xi in 0..16 {
            // SAFETY: dU_ξ is [c_out, c_in]; dM_ξ [c_out, nb] with row stride nbp; V_ξᵀ is
            // read from the [c_in, nb] block with strides (1, nbp).
            unsafe {
                gemm_into(
                    (g.c_out, g.c_in, nb),
                    du[xi * g.c_out * g.c_in..].as_mut_ptr(),
                    g.c_in,
                    true,
                    s.m[xi * g.c_out * nbp..].as_ptr(),
                    (nbp, 1),
                    s.v[xi * g.c_in * nbp..].as_ptr(),
                    (1, nbp),
                    par,
                )
            }
        }
    }
}

/// Weight gradient, summed over the batch in a fixed order (see `conv_grad_weight`), and the
/// per-channel sums of the output gradient (the bias gradient, in f64). With the ReLU output
/// `relu_out`, the output gradient is `dy · [y > 0]`, applied as it is read.
pub(crate) fn grad_weight<T: WithDType>(
    g: &ConvGeom,
    x: &[T],
    (dy, relu_out): (&[T], Option<&[T]>),
) -> (Vec<T>, Vec<f64>) {
    let len = 16 * g.c_out * g.c_in;
    let tiling = Tiling::new(g);
    let (per, parallel, par) = plan(g);
    let (x_len, y_len) = (per * g.c_in * g.h * g.w, per * g.c_out * g.ho * g.wo);
    let (du, db) = sum_in_fixed_groups(
        g.batch.div_ceil(per),
        parallel,
        || (written_zeros(len), vec![0.0; g.c_out]),
        |i, (du, db)| {
            let dyu = (unit(dy, i, y_len), relu_out.map(|m| unit(m, i, y_len)));
            with_kept(|s| grad_weight_unit(g, &tiling, unit(x, i, x_len), dyu, (du, db), s, par))
        },
        |(du, db), (part, part_db)| {
            // elementwise, so the sum order per element stays fixed
            du.par_chunks_mut(FILTER_CHUNK)
                .zip(part.par_chunks(FILTER_CHUNK))
                .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, &b)| *a += b));
            db.iter_mut().zip(part_db).for_each(|(a, b)| *a += b);
        },
    );
    (filter_transform_adjoint(&du, g.c_out, g.c_in), db)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv_kernels::{im2col_forward, im2col_grad_input, im2col_grad_weight};
    use rand::{Rng, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f64> {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
    }

    fn rel_err(a: &[f64], b: &[f64]) -> f64 {
        let scale = b.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    /// Shapes with odd sizes, single rows/columns, batch 1, channels not a multiple of 8,
    /// several images per block (5 × 3×3), and blocks that end inside a tile row (272 tiles of
    /// 96 + 104 channels: 3 blocks of 91).
    const SHAPES: &[(usize, usize, usize, usize, usize)] = &[
        (1, 96, 104, 33, 31),
        (1, 16, 16, 1, 1),
        (2, 17, 19, 7, 9),
        (1, 16, 23, 5, 1),
        (3, 21, 16, 2, 6),
        (2, 16, 18, 33, 31),
        (5, 24, 17, 3, 3),
    ];

    #[test]
    fn all_three_passes_match_im2col_in_f64() {
        for (seed, &(b, ci, co, h, w)) in SHAPES.iter().enumerate() {
            let g = ConvGeom::new(&[b, ci, h, w], &[co, ci, 3, 3], 1, 1).unwrap();
            assert!(applies(&g));
            let s = 10 * seed as u64;
            let (x, wt) = (random(b * ci * h * w, s), random(co * ci * 9, s + 1));
            let (bias, dy) = (random(co, s + 2), random(b * co * h * w, s + 3));
            let cases = [
                (
                    "forward",
                    forward(&g, &x, &wt, None),
                    im2col_forward(&g, &x, &wt, None),
                ),
                (
                    "forward+bias+relu",
                    forward(&g, &x, &wt, Some(&bias)),
                    im2col_forward(&g, &x, &wt, Some(&bias)),
                ),
                (
                    "grad input",
                    grad_input(&g, (&dy, None), &wt),
                    im2col_grad_input(&g, &dy, &wt),
                ),
                (
                    "grad weight",
                    grad_weight(&g, &x, (&dy, None)).0,
                    im2col_grad_weight(&g, &x, &dy),
                ),
            ];
            for (what, ours, reference) in cases {
                let err = rel_err(&ours, &reference);
                assert!(
                    err < 1e-12,
                    "{what} {:?}: rel err {err:e}",
                    (b, ci, co, h, w)
                );
            }
        }
    }

    #[test]
    fn filter_transform_adjoint_is_the_transpose() {
        // <G g Gᵀ, r> = <g, Gᵀ r G> for random g and r
        let (co, ci) = (3, 2);
        let (g, r) = (random(co * ci * 9, 1), random(16 * co * ci, 2));
        let lhs: f64 = filter_transform(&g, co, ci)
            .iter()
            .zip(&r)
            .map(|(a, b)| a * b)
            .sum();
        let rhs: f64 = filter_transform_adjoint(&r, co, ci)
            .iter()
            .zip(&g)
            .map(|(a, b)| a * b)
            .sum();
        assert!(
            (lhs - rhs).abs() < 1e-12 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }
}
