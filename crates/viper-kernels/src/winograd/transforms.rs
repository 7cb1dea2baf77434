//! The data transforms of Winograd F(2×2, 3×3) over one block of tiles: `V = Bᵀ d B` of the
//! input patches, `y = Aᵀ M A` of the GEMM results and `dM = A dy Aᵀ` of the output gradient.
//!
//! Each runs its arithmetic as one vector loop ([`lanewise`]) per channel over a whole image's
//! part of the block (the input transform) or the whole block (the others), not one per tile
//! row: on the small images of the `cpu` and `quick` profiles a tile row has 2–20 tiles, and
//! loops that short ran scalar and spent their time in setup. The input transform gets there
//! by splitting each padded input row into four column views, so that the 16 values of every
//! tile's patch are shifted slices of eight planes (see [`transform_input_body`]).
//!
//! Every value is computed by the same expressions in the same order as a per-tile
//! evaluation, so results do not depend on the block or segment layout.

use super::{Tiling, ROW_PAD};
use crate::conv_kernels::ConvGeom;
use crate::simd::multiversion;
use candle_core::WithDType;

/// Vector chunk of the transforms' loops.
const W: usize = 16;

/// `n` rounded up to whole [`W`]-element chunks (at most `ROW_PAD` more).
fn chunked(n: usize) -> usize {
    n.div_ceil(W) * W
}

/// `outs[k][i] = f([ins[0][i], …])[k]` for every `i`, [`W`] lanes at a time through local
/// arrays: the slices all come from a few scratch buffers, and without this LLVM could not
/// rule out their overlap and kept these loops scalar. Every slice must hold whole chunks
/// (see [`chunked`]): the padding lanes are computed and stored like the others.
#[inline(always)]
fn lanewise<T: WithDType, const NI: usize, const NO: usize>(
    ins: [&[T]; NI],
    mut outs: [&mut [T]; NO],
    f: impl Fn([T; NI]) -> [T; NO],
) {
    let zero = T::from_f64(0.0);
    let n = outs.first().map_or(0, |o| o.len());
    debug_assert!(n.is_multiple_of(W) && ins.iter().all(|i| i.len() >= n));
    for start in (0..n).step_by(W) {
        // fixed-length views: the reads below need no bounds checks
        let pad = [zero; W];
        let mut a: [&[T; W]; NI] = [&pad; NI];
        for (ak, ik) in a.iter_mut().zip(&ins) {
            *ak = ik[start..start + W].try_into().expect("a whole chunk");
        }
        let mut r = [[zero; W]; NO];
        for i in 0..W {
            let v = f(std::array::from_fn(|k| a[k][i]));
            for (rk, vk) in r.iter_mut().zip(v) {
                rk[i] = vk;
            }
        }
        for (ok, rk) in outs.iter_mut().zip(&r) {
            ok[start..start + W].copy_from_slice(rk);
        }
    }
}

/// Piece `k` of `buf` cut into pieces of `len` (an image channel's plane, a row).
fn piece<T>(buf: &[T], k: usize, len: usize) -> &[T] {
    &buf[k * len..][..len]
}

/// `n` consecutive mutable slices of `len` elements, `stride` apart, from `buf[start..]`.
fn rows_mut<T, const N: usize>(
    buf: &mut [T],
    start: usize,
    stride: usize,
    len: usize,
) -> [&mut [T]; N] {
    let mut rest = &mut buf[start..];
    std::array::from_fn(|k| {
        let taken = std::mem::take(&mut rest);
        let (row, tail) = taken.split_at_mut(if k + 1 < N { stride } else { len });
        rest = tail;
        &mut row[..len]
    })
}

/// Tiles `s..e` of image `j` (numbered inside the image), the first at position `at` of its
/// block.
#[derive(Clone, Copy)]
struct Segment {
    j: usize,
    s: usize,
    e: usize,
    at: usize,
}

impl Segment {
    /// Tile rows `ty0..ty1` the segment touches.
    fn rows(&self, tw: usize) -> (usize, usize) {
        (self.s / tw, (self.e - 1) / tw + 1)
    }
    /// The segment's tiles in tile row `ty`: `(first tile, count)`.
    fn row_span(&self, ty: usize, tw: usize) -> (usize, usize) {
        let (lo, hi) = (self.s.max(ty * tw), self.e.min((ty + 1) * tw));
        (lo, hi - lo)
    }
}

/// The per-image pieces of tiles `t0..t1` of a unit, in tile order.
fn segments(tiling: &Tiling, (t0, t1): (usize, usize)) -> impl Iterator<Item = Segment> {
    let per = tiling.per_image();
    let images = if t1 > t0 {
        t0 / per..(t1 - 1) / per + 1
    } else {
        0..0
    };
    images.map(move |j| {
        let (lo, hi) = (t0.max(j * per), t1.min((j + 1) * per));
        Segment {
            j,
            s: lo - j * per,
            e: hi - j * per,
            at: lo - t0,
        }
    })
}

/// Staging buffers of the transforms (reused across calls).
pub(super) struct Staging<T> {
    /// Input transform: a segment's column views of its padded input rows.
    planes: Vec<T>,
    /// Input transform: one padded input row; output transforms: the per-tile values
    /// between the GEMM rows and the image.
    staged: Vec<T>,
}

impl<T> Default for Staging<T> {
    fn default() -> Self {
        Staging {
            planes: Vec::new(),
            staged: Vec::new(),
        }
    }
}

/// The four column views of one input row for the input transform: tile column `tx` reads
/// input columns `2tx − 1 .. 2tx + 3` (zero outside the row), so view `b` holds column
/// `2tx + b − 1` for every `tx`. With `mask`, each value is `x · [y > 0]` (the ReLU backward
/// of the input gradient). `None` gives an all-zero row (the padding above and below).
/// `padded` is scratch for the row with its zero borders.
#[inline(always)]
fn row_column_views<T: WithDType>(
    row: Option<(&[T], Option<&[T]>)>,
    padded: &mut [T],
    views: [&mut [T]; 4],
) {
    let zero = T::from_f64(0.0);
    let [v0, v1, v2, v3] = views;
    let tw = v0.len();
    let (v0, v1, v2, v3) = (&mut v0[..tw], &mut v1[..tw], &mut v2[..tw], &mut v3[..tw]);
    // plain index loops: iterator chains here were left out of line, without AVX
    let Some((x, mask)) = row else {
        for tx in 0..tw {
            (v0[tx], v1[tx], v2[tx], v3[tx]) = (zero, zero, zero, zero);
        }
        return;
    };
    let w = x.len();
    let p = &mut padded[..2 * tw + 2];
    p[0] = zero;
    match mask {
        None => p[1..=w].copy_from_slice(x),
        Some(y) => {
            for i in 0..w {
                p[1 + i] = if y[i] > zero { x[i] } else { zero };
            }
        }
    }
    // one or two zeros past the row's end (single writes: a fill would call memset)
    p[w + 1] = zero;
    if w + 2 < p.len() {
        p[w + 2] = zero;
    }
    for tx in 0..tw {
        let q = &p[2 * tx..2 * tx + 4];
        (v0[tx], v1[tx], v2[tx], v3[tx]) = (q[0], q[1], q[2], q[3]);
    }
}

/// `Bᵀ d B` of one 4×4 patch `d` (row-major), rows first: `Bᵀ` maps rows `(d0, d1, d2, d3)`
/// to `(d0 − d2, d1 + d2, d2 − d1, d1 − d3)`, and `·B` does the same to columns.
#[inline(always)]
fn input_tile<T: WithDType>(d: [T; 16]) -> [T; 16] {
    let zero = T::from_f64(0.0);
    let mut r = [zero; 16];
    for b in 0..4 {
        let (d0, d1, d2, d3) = (d[b], d[4 + b], d[8 + b], d[12 + b]);
        r[b] = d0 - d2;
        r[4 + b] = d1 + d2;
        r[8 + b] = d2 - d1;
        r[12 + b] = d1 - d3;
    }
    let mut v = [zero; 16];
    for a in 0..4 {
        let (r0, r1, r2, r3) = (r[4 * a], r[4 * a + 1], r[4 * a + 2], r[4 * a + 3]);
        v[4 * a] = r0 - r2;
        v[4 * a + 1] = r1 + r2;
        v[4 * a + 2] = r2 - r1;
        v[4 * a + 3] = r1 - r3;
    }
    v
}

/// `V` of tiles `t0..t1` of a unit (`x` holds its images), as `[16][C_in][t1 − t0]` with
/// padded rows; with `mask`, of `x · [mask > 0]`.
///
/// Per segment and channel, each padded input row is split into its four column views
/// ([`row_column_views`]), one plane per (row parity, view), `tw` wide. Value `(a, b)` of the
/// patch of the segment's `i`-th tile is then element `i + ⌊a/2⌋·tw` of plane
/// `(a mod 2, b)`, counted from the segment's first tile, so one vector loop over shifted
/// slices writes the segment's row of `V` directly.
#[inline(always)]
fn transform_input_body<T: WithDType>(
    g: &ConvGeom,
    tiling: &Tiling,
    (x, mask): (&[T], Option<&[T]>),
    block: (usize, usize),
    v: &mut Vec<T>,
    l: &mut Staging<T>,
) {
    let (nb, zero) = (block.1 - block.0, T::from_f64(0.0));
    let nbp = nb + ROW_PAD;
    v.resize(16 * g.c_in * nbp, zero);
    let (plane, tw) = (g.h * g.w, tiling.tw);
    l.staged.resize(2 * tw + 2, zero);
    for seg in segments(tiling, block) {
        let (ty0, ty1) = seg.rows(tw);
        // plane rows ty0..=ty1, and room for a whole last chunk read one row down
        let plen = (ty1 - ty0 + 2) * tw + W;
        l.planes.resize(8 * plen, zero);
        let first = seg.s - ty0 * tw;
        let n = chunked(seg.e - seg.s);
        for c in 0..g.c_in {
            let k = seg.j * g.c_in + c;
            let (src, msk) = (piece(x, k, plane), mask.map(|m| piece(m, k, plane)));
            for r in 0..=ty1 - ty0 {
                for rp in 0..2 {
                    let views = rows_mut::<T, 4>(&mut l.planes, 4 * rp * plen + r * tw, plen, tw);
                    // padded row 2(ty0 + r) + rp is input row 2(ty0 + r) + rp − 1
                    let iy = (2 * (ty0 + r) + rp).checked_sub(1).filter(|&iy| iy < g.h);
                    let row = |p| piece(p, iy.unwrap_or(0), g.w);
                    let input = iy.map(|_| (row(src), msk.map(row)));
                    row_column_views(input, &mut l.staged, views);
                }
            }
            let ins: [&[T]; 16] = std::array::from_fn(|p| {
                let (a, b) = (p / 4, p % 4);
                &l.planes[(4 * (a % 2) + b) * plen + first + (a / 2) * tw..][..n]
            });
            // a whole last chunk may run past the segment: into the next segment's tiles,
            // written after this, or the row padding
            let outs = rows_mut::<T, 16>(&mut v[c * nbp + seg.at..], 0, g.c_in * nbp, n);
            lanewise(ins, outs, input_tile);
        }
    }
}

/// `Aᵀ M A` of one tile's 16 GEMM results, rows first: `Aᵀ` maps `(m0, m1, m2, m3)` to
/// `(m0 + m1 + m2, m1 − m2 − m3)`. Returns the 2×2 output, row-major.
#[inline(always)]
fn output_tile<T: WithDType>(m: [T; 16]) -> [T; 4] {
    let zero = T::from_f64(0.0);
    let mut s = [zero; 8];
    for b in 0..4 {
        let (m0, m1, m2, m3) = (m[b], m[4 + b], m[8 + b], m[12 + b]);
        s[b] = m0 + m1 + m2;
        s[4 + b] = m1 - m2 - m3;
    }
    let mut y = [zero; 4];
    for a in 0..2 {
        let (s0, s1, s2, s3) = (s[4 * a], s[4 * a + 1], s[4 * a + 2], s[4 * a + 3]);
        y[2 * a] = s0 + s1 + s2;
        y[2 * a + 1] = s1 - s2 - s3;
    }
    y
}

/// Writes the outputs of tiles `t0..t1` from `M` into the unit's `y` (bias + ReLU if given):
/// one vector loop per channel gives every tile's 2×2 output, then each tile row's even and
/// odd output columns are interleaved into the image.
#[inline(always)]
fn write_output_body<T: WithDType>(
    g: &ConvGeom,
    tiling: &Tiling,
    m: &[T],
    block: (usize, usize),
    bias_relu: Option<&[T]>,
    y: &mut [T],
    l: &mut Staging<T>,
) {
    let (nb, zero) = (block.1 - block.0, T::from_f64(0.0));
    let (nbp, n_chunked) = (nb + ROW_PAD, chunked(nb));
    let (plane, tw) = (g.ho * g.wo, tiling.tw);
    l.staged.resize(4 * nbp, zero);
    for c in 0..g.c_out {
        let ins: [&[T]; 16] = std::array::from_fn(|xi| &m[(xi * g.c_out + c) * nbp..][..n_chunked]);
        let outs = rows_mut::<T, 4>(&mut l.staged, 0, nbp, n_chunked);
        lanewise(ins, outs, output_tile);
        for seg in segments(tiling, block) {
            let dst = &mut y[(seg.j * g.c_out + c) * plane..][..plane];
            let (ty0, ty1) = seg.rows(tw);
            for ty in ty0..ty1 {
                let (lo, n) = seg.row_span(ty, tw);
                let at = seg.at + lo - seg.s;
                let tx0 = lo - ty * tw;
                for a in 0..2 {
                    let oy = 2 * ty + a;
                    if oy >= g.ho {
                        continue;
                    }
                    let e = &l.staged[2 * a * nbp + at..][..n];
                    let o = &l.staged[(2 * a + 1) * nbp + at..][..n];
                    let (c0, c1) = (2 * tx0, (2 * (tx0 + n)).min(g.wo));
                    let out = &mut dst[oy * g.wo + c0..oy * g.wo + c1];
                    let mut pairs = out.chunks_exact_mut(2);
                    for ((p, &e), &o) in (&mut pairs).zip(e).zip(o) {
                        p[0] = e;
                        p[1] = o;
                    }
                    if let [last] = pairs.into_remainder() {
                        *last = e[n - 1];
                    }
                    if let Some(b) = bias_relu {
                        let bc = b[c];
                        for v in out.iter_mut() {
                            let t = *v + bc;
                            *v = if t > zero { t } else { zero };
                        }
                    }
                }
            }
        }
    }
}

/// `A dy Aᵀ` of one 2×2 gradient tile `(e0, o0; e1, o1)` (rows 0 and 1, even and odd
/// columns), columns first: `A` maps `(p, q)` to `(p, p + q, p − q, −q)`. Returns the 16
/// values of `dM`, row-major.
#[inline(always)]
fn output_grad_tile<T: WithDType>([e0, o0, e1, o1]: [T; 4]) -> [T; 16] {
    let zero = T::from_f64(0.0);
    let expand = |p: T, q: T| [p, p + q, p - q, zero - q];
    let (x0, x1) = (expand(e0, o0), expand(e1, o1));
    let mut dm = [zero; 16];
    for b in 0..4 {
        let col = expand(x0[b], x1[b]);
        for a in 0..4 {
            dm[4 * a + b] = col[a];
        }
    }
    dm
}

/// `dM` of tiles `t0..t1` from the output gradient `dy` of a unit, as `[16][C_out][t1 − t0]`
/// with padded rows, zeros past the image edge (with `mask`: of `dy · [mask > 0]`, the ReLU backward).
/// Adds each channel's gradient sum to `bias_grad`, tile row by tile row.
#[inline(always)]
fn transform_output_grad_body<T: WithDType>(
    g: &ConvGeom,
    tiling: &Tiling,
    (dy, mask): (&[T], Option<&[T]>),
    block: (usize, usize),
    dm: &mut Vec<T>,
    l: &mut Staging<T>,
    bias_grad: &mut [f64],
) {
    let (nb, zero) = (block.1 - block.0, T::from_f64(0.0));
    let (nbp, n_chunked) = (nb + ROW_PAD, chunked(nb));
    dm.resize(16 * g.c_out * nbp, zero);
    let (plane, tw) = (g.ho * g.wo, tiling.tw);
    l.staged.resize(4 * nbp, zero);
    for c in 0..g.c_out {
        // staged rows: even and odd columns of output row 0, then of row 1, per tile
        for seg in segments(tiling, block) {
            let k = seg.j * g.c_out + c;
            let (src, msk) = (piece(dy, k, plane), mask.map(|m| piece(m, k, plane)));
            let (ty0, ty1) = seg.rows(tw);
            for ty in ty0..ty1 {
                let (lo, n) = seg.row_span(ty, tw);
                let (at, tx0) = (seg.at + lo - seg.s, lo - ty * tw);
                let mut sum = 0.0f64;
                for r in 0..2 {
                    let [e, o] = rows_mut::<T, 2>(&mut l.staged, 2 * r * nbp + at, nbp, n);
                    let oy = 2 * ty + r;
                    if oy >= g.ho {
                        e.fill(zero);
                        o.fill(zero);
                        continue;
                    }
                    let row = oy * g.wo + 2 * tx0..(oy + 1) * g.wo;
                    let vals = &src[row.clone()];
                    // tiles with both columns inside the image; an odd width leaves one
                    // column to the last tile of the row
                    let full = n.min(vals.len() / 2);
                    let (e, o) = (&mut e[..n], &mut o[..n]);
                    match msk {
                        None => {
                            for k in 0..full {
                                (e[k], o[k]) = (vals[2 * k], vals[2 * k + 1]);
                            }
                        }
                        Some(m) => {
                            let ms = &m[row.clone()];
                            let keep = |i: usize| if ms[i] > zero { vals[i] } else { zero };
                            for k in 0..full {
                                (e[k], o[k]) = (keep(2 * k), keep(2 * k + 1));
                            }
                        }
                    }
                    if full < n {
                        let i = 2 * full;
                        let kept = msk.is_none_or(|m| m[row.start + i] > zero);
                        (e[full], o[full]) = (if kept { vals[i] } else { zero }, zero);
                    }
                    for k in 0..n {
                        sum += e[k].to_f64() + o[k].to_f64();
                    }
                }
                bias_grad[c] += sum;
            }
        }
        let ins: [&[T]; 4] = std::array::from_fn(|k| &l.staged[k * nbp..][..n_chunked]);
        let outs = rows_mut::<T, 16>(&mut dm[c * nbp..], 0, g.c_out * nbp, n_chunked);
        lanewise(ins, outs, output_grad_tile);
    }
}

multiversion! {
    /// [`transform_input_body`] on the widest vector unit.
    pub(super) fn transform_input => transform_input_body(
        g: &ConvGeom,
        tiling: &Tiling,
        x: (&[T], Option<&[T]>),
        block: (usize, usize),
        v: &mut Vec<T>,
        l: &mut Staging<T>,
    )
}

multiversion! {
    /// [`transform_output_grad_body`] on the widest vector unit.
    pub(super) fn transform_output_grad => transform_output_grad_body(
        g: &ConvGeom,
        tiling: &Tiling,
        dy: (&[T], Option<&[T]>),
        block: (usize, usize),
        dm: &mut Vec<T>,
        l: &mut Staging<T>,
        bias_grad: &mut [f64],
    )
}

multiversion! {
    /// [`write_output_body`] on the widest vector unit.
    pub(super) fn write_output => write_output_body(
        g: &ConvGeom,
        tiling: &Tiling,
        m: &[T],
        block: (usize, usize),
        bias_relu: Option<&[T]>,
        y: &mut [T],
        l: &mut Staging<T>,
    )
}
