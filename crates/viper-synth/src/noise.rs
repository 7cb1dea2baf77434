//! Integer hashing and value noise: the per-pixel "randomness" of textures and sensor noise.
//!
//! Textures must be a pure function of world coordinates (so a place looks the same from every
//! pose), hence hashing instead of a sequential RNG. The hash seeds themselves come from the
//! world's seeded `ChaCha8Rng`.

/// Colour in linear RGB, each channel nominally in [0, 1].
pub type Rgb = [f32; 3];

/// A 32-bit integer hash of two coordinates and a seed (a variant of the "lowbias32" mixer).
#[inline]
pub fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x9E37_79B1) ^ (y as u32).wrapping_mul(0x85EB_CA77) ^ seed;
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846C_A68B);
    h ^= h >> 16;
    h
}

/// `hash2` mapped to [0, 1).
#[inline]
pub fn hash_f(x: i32, y: i32, seed: u32) -> f32 {
    (hash2(x, y, seed) >> 8) as f32 / (1u32 << 24) as f32
}

/// Smooth value noise in [0, 1): bilinear interpolation of hashed lattice values with a
/// smoothstep fade; lattice spacing 1.
pub fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (xi, yi) = (xf as i32, yf as i32);
    let (tx, ty) = (fade(x - xf), fade(y - yf));
    let a = hash_f(xi, yi, seed);
    let b = hash_f(xi + 1, yi, seed);
    let c = hash_f(xi, yi + 1, seed);
    let d = hash_f(xi + 1, yi + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Two octaves of value noise, in [0, 1).
pub fn fbm(x: f32, y: f32, seed: u32) -> f32 {
    0.65 * value_noise(x, y, seed) + 0.35 * value_noise(2.03 * x, 2.03 * y, seed ^ 0x5bd1_e995)
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Linear interpolation of two colours.
#[inline]
pub fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Colour times a scalar.
#[inline]
pub fn scale(a: Rgb, s: f32) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Component-wise product (albedo × light).
#[inline]
pub fn mul(a: Rgb, b: Rgb) -> Rgb {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

/// Component-wise sum.
#[inline]
pub fn add(a: Rgb, b: Rgb) -> Rgb {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// A colour from hue (turns), saturation and value, all in [0, 1].
pub fn hsv(h: f32, s: f32, v: f32) -> Rgb {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// Luma (Rec. 601 weights).
#[inline]
pub fn luma(c: Rgb) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_deterministic_and_spread() {
        assert_eq!(hash2(3, 4, 7), hash2(3, 4, 7));
        assert_ne!(hash2(3, 4, 7), hash2(4, 3, 7));
        // Mean of 10 000 uniform draws is 0.5 ± 3σ (σ = 1/sqrt(12·10⁴) ≈ 0.0029).
        let mean: f32 = (0..10_000).map(|i| hash_f(i, i / 7, 11)).sum::<f32>() / 10_000.0;
        assert!((mean - 0.5).abs() < 0.009, "mean {mean}");
    }

    #[test]
    fn value_noise_hits_lattice_values_and_is_continuous() {
        assert_eq!(value_noise(2.0, 5.0, 1), hash_f(2, 5, 1));
        let a = value_noise(2.999_9, 5.5, 1);
        let b = value_noise(3.000_1, 5.5, 1);
        assert!((a - b).abs() < 1e-3);
    }

    #[test]
    fn hsv_primaries() {
        assert_eq!(hsv(0.0, 1.0, 1.0), [1.0, 0.0, 0.0]);
        // hue 1/3 → green; f32 rounding of 6·(1/3) may land just below 2.
        let g = hsv(1.0 / 3.0, 1.0, 1.0);
        assert!(g[0] < 1e-5 && (g[1] - 1.0).abs() < 1e-6 && g[2].abs() < 1e-6);
    }
}
