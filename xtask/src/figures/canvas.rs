//! What every figure shares: the bundled font, drawing into an RGB buffer, atomic PNG output,
//! the colour ramp.
//!
//! plotters draws text with `ab_glyph` from a font registered at run time; the font is
//! DejaVu Sans, bundled (`xtask/assets/`, licence next to it) so figures have text on machines
//! without system fonts.

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Context};
use plotters::coord::Shift;
use plotters::prelude::*;

/// DejaVu Sans (Bitstream Vera licence, `xtask/assets/DejaVuSans-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// The font family every figure names.
pub const SANS: &str = "sans-serif";

/// Registers the bundled font as [`SANS`] (once per process).
pub fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a font file checked in with the source: failure is a build defect.
        if plotters::style::register_font(SANS, FontStyle::Normal, FONT).is_err() {
            panic!("the bundled DejaVuSans.ttf is not a valid font");
        }
    });
}

/// A plotters error as an anyhow error (plotters' errors are not all `Send + Sync`).
pub fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// Draws a `width × height` figure with `draw` into a white RGB buffer and returns the buffer
/// (row-major, 3 bytes per pixel).
pub fn render(
    (width, height): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<u8>> {
    register_font();
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    Ok(buf)
}

/// Renders a figure and writes it as PNG atomically.
pub fn write_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let buf = render(size, draw).with_context(|| format!("drawing {}", path.display()))?;
    let img = image::RgbImage::from_raw(size.0, size.1, buf)
        .context("figure buffer has the wrong size")?;
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .with_context(|| format!("encoding {}", path.display()))?;
    viper_runner::atomic::write_bytes(path, png.get_ref())
}

/// A colour ramp from dark blue (0) through green to yellow (1) (viridis' end and middle
/// points); NaN and out-of-range values clamp to the ends.
pub fn ramp(v: f64) -> RGBColor {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let lerp = |a: f64, b: f64, t: f64| (a + (b - a) * t).round() as u8;
    if v < 0.5 {
        let t = v / 0.5;
        RGBColor(
            lerp(68.0, 33.0, t),
            lerp(1.0, 145.0, t),
            lerp(84.0, 140.0, t),
        )
    } else {
        let t = (v - 0.5) / 0.5;
        RGBColor(
            lerp(33.0, 253.0, t),
            lerp(145.0, 231.0, t),
            lerp(140.0, 37.0, t),
        )
    }
}

/// A generous width estimate in pixels of the widest of `labels` in 13 px DejaVu Sans (its
/// glyphs average under 8 px), for sizing label areas before drawing.
pub fn label_width(labels: &[String]) -> u32 {
    labels
        .iter()
        .map(|l| l.chars().count() as u32 * 8)
        .max()
        .unwrap_or(0)
}

/// Black or white, whichever reads better on `background` (Rec. 601 luma).
pub fn text_colour_on(background: RGBColor) -> RGBColor {
    let RGBColor(r, g, b) = background;
    let luma = 0.299 * r as f64 + 0.587 * g as f64 + 0.114 * b as f64;
    if luma > 140.0 {
        BLACK
    } else {
        WHITE
    }
}

/// Pixels of `buf` (a `width`-wide RGB buffer) in the rectangle `[x0, x1) × [y0, y1)` that are
/// not white: text (or anything else) drawn there.
#[cfg(test)]
pub fn ink_in(buf: &[u8], width: u32, (x0, y0): (u32, u32), (x1, y1): (u32, u32)) -> usize {
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let i = 3 * (y as usize * width as usize + x as usize);
            if buf[i..i + 3] != [255, 255, 255] {
                n += 1;
            }
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_and_middle() {
        assert_eq!(ramp(0.0), RGBColor(68, 1, 84));
        assert_eq!(ramp(0.5), RGBColor(33, 145, 140));
        assert_eq!(ramp(1.0), RGBColor(253, 231, 37));
        // out of range and NaN clamp to the ends
        assert_eq!(ramp(2.0), ramp(1.0));
        assert_eq!(ramp(f64::NAN), ramp(0.0));
    }

    #[test]
    fn text_colour_contrasts() {
        // luma of the dark end: 0.299·68 + 0.587·1 + 0.114·84 = 30.5 → white text;
        // of the bright end: 0.299·253 + 0.587·231 + 0.114·37 = 215.4 → black text.
        assert_eq!(text_colour_on(ramp(0.0)), WHITE);
        assert_eq!(text_colour_on(ramp(1.0)), BLACK);
    }

    #[test]
    fn the_bundled_font_really_draws_text() {
        // A 200×60 canvas with one word at (10, 10) in 24 px: its glyphs must leave ink in the
        // box they occupy and none in the bottom-right corner, which nothing touches.
        let (w, h) = (200, 60);
        let buf = render((w, h), |root| {
            root.draw(&Text::new("Title", (10, 10), (SANS, 24).into_font()))
                .map_err(plot_err)
        })
        .unwrap();
        let ink = ink_in(&buf, w, (10, 5), (100, 40));
        assert!(ink > 50, "only {ink} text pixels where the word goes");
        assert_eq!(ink_in(&buf, w, (150, 45), (200, 60)), 0);
    }
}
