//! Fixture writers in the real on-disk formats (PNG, `.npy` v1.0, CSV, pose text).
#![allow(dead_code)]

use std::fs;
use std::path::Path;

/// Writes an 8-bit RGB PNG from a `(x, y) -> [r, g, b]` function.
pub fn write_rgb_png(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    img.save(path).unwrap();
}

/// Writes an 8-bit single-channel PNG from a `(x, y) -> value` function.
pub fn write_gray_png(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]));
    img.save(path).unwrap();
}

/// A `.npy` v1.0 file as NumPy writes it: magic, version 1.0, u16 header length, the dict padded
/// with spaces and a newline to a 64-byte boundary, then the raw little-endian data.
pub fn npy_bytes(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Writes a float32 `(h, w)` depth `.npy` (TartanAir layout).
pub fn write_depth_npy(path: &Path, h: usize, w: usize, f: impl Fn(usize, usize) -> f32) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut data = Vec::with_capacity(h * w * 4);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&f(x, y).to_le_bytes());
        }
    }
    fs::write(path, npy_bytes("<f4", &format!("({h}, {w})"), &data)).unwrap();
}

/// Formats a pose line as the TartanAir files do (`%.18e`, single spaces).
pub fn pose_line(values: [f64; 7]) -> String {
    values
        .iter()
        .map(|v| format!("{v:.18e}"))
        .map(|s| {
            // Rust prints 1.5e0; NumPy prints 1.5e+00. Convert the exponent to NumPy's form.
            let (mantissa, exp) = s.split_once('e').unwrap();
            let e: i32 = exp.parse().unwrap();
            let sign = if e < 0 { '-' } else { '+' };
            format!("{mantissa}e{sign}{:02}", e.abs())
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes `text` to `path`, creating parent folders.
pub fn write_text(path: &Path, text: &str) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    fs::write(path, text).unwrap();
}
