//! TartanAir "surface IoU" (AirLoop `feature_pt_ncovis`), exactly as
//! `reference/dataset-formats.md` §4.7 describes it, quirks included:
//! - the probe lattice is `(H/8) × (W/8)` but transposed: the *horizontal* normalised coordinate
//!   takes `H/8` values and the vertical one `W/8` (kornia argument order in AirLoop);
//! - the source depth is sampled with the `align_corners=False` mapping, but back-projected with the
//!   `align_corners=True` one;
//! - the destination depth is sampled at the projected pixel with `align_corners=True`, zero
//!   padding; a probe is occluded when `z > d₂ + 0.01`;
//! - coverage bins use round-half-to-even on a 12 × 16 grid;
//! - the result is asymmetric: `siou(a, b) != siou(b, a)` in general.
//!
//! Probe world points are computed once per frame ([`CovisFrame::new`]); a pair then costs one
//! projection per probe, which is what the benchmark counts. Arithmetic is f32, like AirLoop's.

/// Pinhole intrinsics at the network resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
}

/// World→camera extrinsic `[R | t]` (row-major 3×4), camera in OpenCV axes (x right, y down, z fwd).
pub type Extrinsic = [[f32; 4]; 3];

/// Coverage grid of step 9: 12 rows × 16 columns.
const GRID_W: usize = 16;
const GRID_H: usize = 12;
/// Occlusion tolerance of step 7, metres.
const OCCLUSION_EPS: f32 = 0.01;

/// One TartanAir frame as the sIoU needs it: depth at network size, pose, intrinsics, and the world
/// points of its probe lattice (structure of arrays, for the projection loop).
#[derive(Debug, Clone)]
pub struct CovisFrame {
    height: usize,
    width: usize,
    depth: Vec<f32>,
    /// `K·[R | t]`: world point → homogeneous pixel.
    projection: [[f32; 4]; 3],
    probe_x: Vec<f32>,
    probe_y: Vec<f32>,
    probe_z: Vec<f32>,
}

/// The pieces of one sIoU evaluation (step 8–10).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Overlap {
    /// Fraction of source probes valid in the destination (A_x).
    pub a_x: f32,
    /// Fraction of the 12×16 destination cells hit by a valid probe (A_1).
    pub a_1: f32,
    /// `A_x / (1 + A_x / max(A_1, 1e-6) − A_x)`.
    pub siou: f32,
}

/// Bilinear sample of a row-major `h×w` plane at pixel coordinates `(x, y)` (pixel centres at
/// integers), zero outside the image (grid_sample's `padding_mode="zeros"`).
#[inline]
fn sample_zero_padded(plane: &[f32], h: usize, w: usize, x: f32, y: f32) -> f32 {
    let x0f = x.floor();
    let y0f = y.floor();
    let wx = x - x0f;
    let wy = y - y0f;
    let (x0, y0) = (x0f as i64, y0f as i64);
    let tap = |xi: i64, yi: i64| -> f32 {
        if xi >= 0 && yi >= 0 && (xi as usize) < w && (yi as usize) < h {
            plane[yi as usize * w + xi as usize]
        } else {
            0.0
        }
    };
    (tap(x0, y0) * (1.0 - wx) + tap(x0 + 1, y0) * wx) * (1.0 - wy)
        + (tap(x0, y0 + 1) * (1.0 - wx) + tap(x0 + 1, y0 + 1) * wx) * wy
}

impl CovisFrame {
    /// Builds the frame and its probe points. `depth` is row-major `height×width` metres at the
    /// network size (z-depth along the optical axis); non-finite depths give probes that never
    /// validate. Panics if `depth.len() != height * width` or the size is below 8×8 (programming
    /// errors: the loaders check user data before this).
    pub fn new(
        depth: Vec<f32>,
        height: usize,
        width: usize,
        extrinsic: Extrinsic,
        k: Intrinsics,
    ) -> Self {
        assert_eq!(depth.len(), height * width, "depth plane size");
        assert!(height >= 8 && width >= 8, "sIoU needs at least 8×8 pixels");
        let (hf, wf) = (height as f32, width as f32);
        // Step 1: transposed lattice (H/8 horizontal values, W/8 vertical values), index i·(W/8)+j.
        let (nh, nw) = (height / 8, width / 8);
        let r = extrinsic;
        let mut probe_x = Vec::with_capacity(nh * nw);
        let mut probe_y = Vec::with_capacity(nh * nw);
        let mut probe_z = Vec::with_capacity(nh * nw);
        for i in 0..nh {
            let xn = (2 * i + 1) as f32 / nh as f32 - 1.0;
            for j in 0..nw {
                let yn = (2 * j + 1) as f32 / nw as f32 - 1.0;
                // Step 2: align_corners=False sampling of the source depth.
                let px = ((xn + 1.0) * wf - 1.0) / 2.0;
                let py = ((yn + 1.0) * hf - 1.0) / 2.0;
                let d = sample_zero_padded(&depth, height, width, px, py);
                // Step 3: align_corners=True back-projection, then X = Rᵀ(p − t).
                let u = (xn + 1.0) * (wf - 1.0) / 2.0;
                let v = (yn + 1.0) * (hf - 1.0) / 2.0;
                let p = [d * (u - k.cx) / k.fx, d * (v - k.cy) / k.fy, d];
                let q = [p[0] - r[0][3], p[1] - r[1][3], p[2] - r[2][3]];
                probe_x.push(r[0][0] * q[0] + r[1][0] * q[1] + r[2][0] * q[2]);
                probe_y.push(r[0][1] * q[0] + r[1][1] * q[1] + r[2][1] * q[2]);
                probe_z.push(r[0][2] * q[0] + r[1][2] * q[1] + r[2][2] * q[2]);
            }
        }
        let kr = [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]];
        let mut projection = [[0.0f32; 4]; 3];
        for (row, krow) in projection.iter_mut().zip(kr) {
            for (col, out) in row.iter_mut().enumerate() {
                *out = (0..3).map(|m| krow[m] * r[m][col]).sum();
            }
        }
        CovisFrame {
            height,
            width,
            depth,
            projection,
            probe_x,
            probe_y,
            probe_z,
        }
    }

    /// Number of probes (`(H/8)·(W/8)`, 1200 at 240×320).
    pub fn probe_count(&self) -> usize {
        self.probe_x.len()
    }

    /// Network size `(H, W)` of the depth plane.
    pub fn size(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// World point of probe `i` (NED world coordinates for TartanAir).
    pub fn probe_point(&self, i: usize) -> [f32; 3] {
        [self.probe_x[i], self.probe_y[i], self.probe_z[i]]
    }
}

/// Steps 4–10: the overlap of `src`'s probes seen from `dst`.
pub fn overlap(src: &CovisFrame, dst: &CovisFrame) -> Overlap {
    let p = &dst.projection;
    let (h, w) = (dst.height, dst.width);
    let (wm1, hm1) = ((w - 1) as f32, (h - 1) as f32);
    let mut valid = 0usize;
    let mut cells = [0u64; 3]; // 192 coverage bits
    for ((&x, &y), &z) in src.probe_x.iter().zip(&src.probe_y).zip(&src.probe_z) {
        // Step 4.
        let a = p[0][0] * x + p[0][1] * y + p[0][2] * z + p[0][3];
        let b = p[1][0] * x + p[1][1] * y + p[1][2] * z + p[1][3];
        let c = p[2][0] * x + p[2][1] * y + p[2][2] * z + p[2][3];
        let (u, v) = if c.abs() > 1e-8 {
            (a / c, b / c)
        } else {
            (a, b)
        };
        // Step 5.
        let xn = 2.0 * u / wm1 - 1.0;
        let yn = 2.0 * v / hm1 - 1.0;
        // Step 7, written as "valid" so NaN coordinates are invalid.
        if !(c >= 0.0 && xn.abs() <= 1.0 && yn.abs() <= 1.0) {
            continue;
        }
        // Step 6: align_corners=True sample at (u, v).
        let d2 = sample_zero_padded(&dst.depth, h, w, u, v);
        let occluded = c > d2 + OCCLUSION_EPS;
        if occluded || d2.is_nan() {
            continue;
        }
        valid += 1;
        // Step 9: half-to-even rounding, as torch.round.
        let bx = ((xn + 1.0) * 7.5).round_ties_even() as usize;
        let by = ((yn + 1.0) * 5.5).round_ties_even() as usize;
        let cell = by.min(GRID_H - 1) * GRID_W + bx.min(GRID_W - 1);
        cells[cell / 64] |= 1u64 << (cell % 64);
    }
    let a_x = valid as f32 / src.probe_count() as f32;
    let hit: u32 = cells.iter().map(|c| c.count_ones()).sum();
    let a_1 = hit as f32 / (GRID_W * GRID_H) as f32;
    let siou = a_x / (1.0 + a_x / a_1.max(1e-6) - a_x);
    Overlap { a_x, a_1, siou }
}

/// sIoU(src → dst): `src`'s probes projected into `dst` (row = query convention of evaluation).
pub fn siou(src: &CovisFrame, dst: &CovisFrame) -> f32 {
    overlap(src, dst).siou
}
