//! Image resampling on f32 planes, written out so each dataset gets the filter AirLoop's pipeline
//! applies to it:
//! - [`resize_antialiased`]: PIL's `BILINEAR` (torchvision `Resize` on PIL images: Nordland,
//!   TartanAir RGB and depth). A triangle filter whose support grows with the shrink factor; for a 2×
//!   shrink each output is `(1, 3, 3, 1)/8` of four inputs, renormalised at the borders. The weights
//!   follow Pillow's `ImagingResample` (`precompute_coeffs`) exactly, in f64.
//! - [`resize_bilinear`]: `torch.nn.functional.interpolate(bilinear, align_corners=False)` without
//!   antialiasing (torchvision ≤ 0.8 on tensors: RobotCar). An exact 2× shrink is the 2×2 mean.
//!
//! `image::imageops::resize` is not used: it clamps float pixels to [0, 1], which would destroy
//! depth in metres.

/// Pillow's per-output-sample taps: `(first input index, weights)`.
fn pil_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = filter_scale; // bilinear support 1.0, stretched when shrinking
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero; the arguments are ≥ -support + 0.5 so `trunc` matches.
            let xmin = ((center - support + 0.5).trunc().max(0.0)) as usize;
            let xmax = ((center + support + 0.5).trunc() as usize).min(in_size);
            let mut weights: Vec<f64> = (xmin..xmax)
                .map(|x| {
                    let t = ((x as f64 - center + 0.5) / filter_scale).abs();
                    if t < 1.0 {
                        1.0 - t
                    } else {
                        0.0
                    }
                })
                .collect();
            let total: f64 = weights.iter().sum();
            if total > 0.0 {
                weights.iter_mut().for_each(|w| *w /= total);
            }
            (xmin, weights)
        })
        .collect()
}

/// PIL-bilinear (antialiased) resize of one row-major `h×w` plane to `oh×ow`.
pub fn resize_antialiased(plane: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    debug_assert_eq!(plane.len(), h * w);
    if h == oh && w == ow {
        return plane.to_vec();
    }
    // Horizontal pass first, as Pillow does, keeping f64 in between.
    let cols = pil_coeffs(w, ow);
    let mut tmp = vec![0.0f64; h * ow];
    for y in 0..h {
        let row = &plane[y * w..(y + 1) * w];
        for (x, (start, weights)) in cols.iter().enumerate() {
            tmp[y * ow + x] = weights
                .iter()
                .enumerate()
                .map(|(k, wt)| wt * row[start + k] as f64)
                .sum();
        }
    }
    let rows = pil_coeffs(h, oh);
    let mut out = vec![0.0f32; oh * ow];
    for (y, (start, weights)) in rows.iter().enumerate() {
        for x in 0..ow {
            let v: f64 = weights
                .iter()
                .enumerate()
                .map(|(k, wt)| wt * tmp[(start + k) * ow + x])
                .sum();
            out[y * ow + x] = v as f32;
        }
    }
    out
}

/// Source taps of torch's `align_corners=False` bilinear: `(i0, i1, weight of i1)`.
fn torch_taps(in_size: usize, out_size: usize) -> Vec<(usize, usize, f32)> {
    let scale = in_size as f32 / out_size as f32;
    (0..out_size)
        .map(|o| {
            let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(in_size - 1);
            let i1 = (i0 + 1).min(in_size - 1);
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

/// Non-antialiased bilinear resize (`align_corners=False`) of a row-major `h×w` plane.
pub fn resize_bilinear(plane: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    debug_assert_eq!(plane.len(), h * w);
    if h == oh && w == ow {
        return plane.to_vec();
    }
    let xs = torch_taps(w, ow);
    let ys = torch_taps(h, oh);
    let mut out = Vec::with_capacity(oh * ow);
    for &(y0, y1, wy) in &ys {
        for &(x0, x1, wx) in &xs {
            let top = plane[y0 * w + x0] * (1.0 - wx) + plane[y0 * w + x1] * wx;
            let bottom = plane[y1 * w + x0] * (1.0 - wx) + plane[y1 * w + x1] * wx;
            out.push(top * (1.0 - wy) + bottom * wy);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pil_two_times_shrink_uses_one_three_three_one_over_eight() {
        // 8 → 4: output 1 covers inputs 1..=4 with weights 1/8, 3/8, 3/8, 1/8;
        // output 0 is renormalised at the border: inputs 0,1,2 with 0.75, 0.75, 0.25 over 1.75.
        let row: Vec<f32> = vec![8.0, 16.0, 24.0, 32.0, 40.0, 48.0, 56.0, 64.0];
        let out = resize_antialiased(&row, 1, 8, 1, 4);
        let expect1 = (16.0 + 3.0 * 24.0 + 3.0 * 32.0 + 40.0) / 8.0; // = 28
        let expect0 = (0.75 * 8.0 + 0.75 * 16.0 + 0.25 * 24.0) / 1.75; // = 13.714285…
        assert!((out[1] - expect1).abs() < 1e-5, "{out:?}");
        assert!((out[0] - expect0).abs() < 1e-5, "{out:?}");
    }

    #[test]
    fn pil_resize_keeps_a_constant_plane_exact() {
        let plane = vec![10.0f32; 48 * 64];
        let out = resize_antialiased(&plane, 48, 64, 24, 32);
        assert!(out.iter().all(|&v| v == 10.0));
        let odd = resize_antialiased(&plane, 48, 64, 17, 23);
        assert!(odd.iter().all(|&v| (v - 10.0).abs() < 1e-5));
    }

    #[test]
    fn torch_bilinear_two_times_shrink_is_the_block_mean() {
        // 2×4 → 1×2: output 0 = mean(1, 2, 5, 6) = 3.5, output 1 = mean(3, 4, 7, 8) = 5.5.
        let plane = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        assert_eq!(resize_bilinear(&plane, 2, 4, 1, 2), vec![3.5, 5.5]);
    }
}
