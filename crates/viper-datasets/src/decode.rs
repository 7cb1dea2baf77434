//! Frame image decoding to the network input: f32 CHW RGB in [0, 1], no normalisation.
//! - RobotCar: 8-bit GBRG mosaic → half-resolution demosaic → torch bilinear (no antialias; a 2×
//!   shrink is the 2×2 mean). AirLoop's centre crop to 480×640 is a no-op on real frames and is not
//!   applied, so other resolutions are simply resized.
//! - Nordland: RGB → centre crop to the spec's aspect → PIL bilinear, rounded to 8 bits, / 255.
//! - TartanAir: RGB → PIL bilinear, rounded to 8 bits, / 255.

use crate::dataset::{Frame, FrameMeta};
use crate::error::{DatasetError, Result};
use crate::nordland::centre_crop_box;
use crate::resample::{resize_antialiased, resize_bilinear};
use crate::robotcar::demosaic_gbrg_half;
use crate::spec::{DatasetSpec, Format, MissingFramePolicy};
use std::path::Path;

/// A 3×H×W f32 image, row-major per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct ChwImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `3·H·W` values: the R plane, then G, then B.
    pub data: Vec<f32>,
}

/// Decodes frames of one dataset at one network size. Cheap to clone; `Send + Sync`.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    format: Format,
    size: [usize; 2],
    crop_aspect: [u32; 2],
    missing: MissingFramePolicy,
}

fn open_image(path: &Path) -> Result<image::DynamicImage> {
    let image_error = |source| DatasetError::Image {
        path: path.to_path_buf(),
        source,
    };
    image::ImageReader::open(path)
        .map_err(|e| DatasetError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DatasetError::io(path, e))?
        .decode()
        .map_err(image_error)
}

/// PIL's 8-bit path: resize each channel of an interleaved RGB buffer, round, clamp, / 255.
fn rgb8_to_chw(
    rgb: &[u8],
    w: usize,
    crop: (usize, usize, usize, usize),
    size: [usize; 2],
) -> Vec<f32> {
    let (left, top, cw, ch) = crop;
    let [oh, ow] = size;
    let mut out = Vec::with_capacity(3 * oh * ow);
    let mut plane = vec![0.0f32; cw * ch];
    for c in 0..3 {
        for y in 0..ch {
            let row = (top + y) * w;
            for x in 0..cw {
                plane[y * cw + x] = rgb[3 * (row + left + x) + c] as f32;
            }
        }
        let resized = resize_antialiased(&plane, ch, cw, oh, ow);
        out.extend(resized.iter().map(|v| v.round().clamp(0.0, 255.0) / 255.0));
    }
    out
}

impl FrameDecoder {
    /// A decoder for `spec`'s format producing `size = [H, W]` images.
    pub fn new(spec: &DatasetSpec, size: [usize; 2]) -> Self {
        let nordland = spec.nordland();
        FrameDecoder {
            format: spec.format,
            size,
            crop_aspect: nordland.crop_aspect,
            missing: nordland.missing_frame,
        }
    }

    /// Output size `[H, W]`.
    pub fn size(&self) -> [usize; 2] {
        self.size
    }

    /// Decodes one frame.
    pub fn decode(&self, frame: &Frame) -> Result<ChwImage> {
        let [oh, ow] = self.size;
        if let FrameMeta::Nordland(n) = &frame.meta {
            if !n.present && self.missing == MissingFramePolicy::Black {
                return Ok(ChwImage {
                    height: oh,
                    width: ow,
                    data: vec![0.0; 3 * oh * ow],
                });
            }
        }
        let path = &frame.image;
        let image = open_image(path)?;
        let (w, h) = (image.width() as usize, image.height() as usize);
        let data = match self.format {
            Format::Robotcar => {
                let image::DynamicImage::ImageLuma8(raw) = image else {
                    return Err(DatasetError::format(
                        path,
                        format!(
                            "expected an 8-bit single-channel Bayer PNG, found {:?}",
                            image.color()
                        ),
                    ));
                };
                if w % 2 != 0 || h % 2 != 0 || w < 2 || h < 2 {
                    return Err(DatasetError::format(
                        path,
                        format!("Bayer mosaic must have even sides, found {w}×{h}"),
                    ));
                }
                let rgb = demosaic_gbrg_half(raw.as_raw(), h, w);
                let (hh, hw) = (h / 2, w / 2);
                let plane = hh * hw;
                let mut out = Vec::with_capacity(3 * oh * ow);
                for c in 0..3 {
                    out.extend(resize_bilinear(
                        &rgb[c * plane..(c + 1) * plane],
                        hh,
                        hw,
                        oh,
                        ow,
                    ));
                }
                out
            }
            Format::Nordland => {
                let rgb = image.to_rgb8();
                let crop = centre_crop_box(w, h, self.crop_aspect);
                rgb8_to_chw(rgb.as_raw(), w, crop, self.size)
            }
            Format::Tartanair => {
                let rgb = image.to_rgb8();
                rgb8_to_chw(rgb.as_raw(), w, (0, 0, w, h), self.size)
            }
        };
        Ok(ChwImage {
            height: oh,
            width: ow,
            data,
        })
    }
}
