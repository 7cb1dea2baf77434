//! Writers of the three on-disk formats, and their shared plumbing: staging directories that are
//! renamed into place at the end (no half-written tree under the real name), PNG / `.npy`
//! encoding, and the progress bar.

pub mod nordland;
pub mod robotcar;
pub mod tartanair;

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{ExtendedColorType, ImageEncoder};
use indicatif::{ProgressBar, ProgressStyle};

/// A directory built under a temporary name next to its target and renamed at the end.
pub struct Staging {
    tmp: tempfile::TempDir,
    target: PathBuf,
}

impl Staging {
    /// Starts staging `target` (its parent is created if needed).
    pub fn new(target: &Path) -> Result<Staging> {
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        let name = target
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("synth");
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}.partial-"))
            .tempdir_in(parent)
            .with_context(|| {
                format!("cannot create a staging directory in {}", parent.display())
            })?;
        Ok(Staging {
            tmp,
            target: target.to_path_buf(),
        })
    }

    /// Where to write the contents.
    pub fn path(&self) -> &Path {
        self.tmp.path()
    }

    /// Replaces `target` by the staged tree (a previous tree is moved aside, then deleted).
    pub fn commit(self) -> Result<()> {
        let staged = self.tmp.keep();
        if self.target.exists() {
            let old = staged.with_extension("old");
            fs::rename(&self.target, &old)
                .with_context(|| format!("cannot move {} aside", self.target.display()))?;
            fs::rename(&staged, &self.target)
                .with_context(|| format!("cannot rename into {}", self.target.display()))?;
            fs::remove_dir_all(&old).with_context(|| format!("cannot remove {}", old.display()))?;
        } else {
            fs::rename(&staged, &self.target)
                .with_context(|| format!("cannot rename into {}", self.target.display()))?;
        }
        Ok(())
    }
}

/// Creates `dir` and its parents.
pub fn mkdirs(dir: &Path) -> Result<()> {
    fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))
}

/// Writes an 8-bit PNG (1 channel = grayscale, 3 = RGB).
pub fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    data: &[u8],
) -> Result<()> {
    let mut buf = Vec::with_capacity(data.len() / 2 + 1024);
    let colour = if channels == 1 {
        ExtendedColorType::L8
    } else {
        ExtendedColorType::Rgb8
    };
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(data, width as u32, height as u32, colour)
        .with_context(|| format!("cannot encode {}", path.display()))?;
    fs::write(path, buf).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes a float32 `H × W` array as `.npy` (v1.0, `<f4`, C order) through npyz.
pub fn write_npy_f32(path: &Path, height: usize, width: usize, data: &[f32]) -> Result<()> {
    use npyz::WriterBuilder;
    let mut buf = Vec::with_capacity(data.len() * 4 + 128);
    {
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[height as u64, width as u64])
            .writer(&mut buf)
            .begin_nd()
            .with_context(|| format!("cannot encode {}", path.display()))?;
        w.extend(data.iter().copied())
            .with_context(|| format!("cannot encode {}", path.display()))?;
        w.finish()
            .with_context(|| format!("cannot encode {}", path.display()))?;
    }
    fs::write(path, buf).with_context(|| format!("cannot write {}", path.display()))
}

/// `x` like C's `%.18e` (`8.164753913879394531e+00`), the format of TartanAir's pose files.
pub fn fmt_e18(x: f64) -> String {
    let s = format!("{x:.18e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let e: i32 = exp.parse().unwrap_or(0);
            format!("{mantissa}e{}{:02}", if e < 0 { '-' } else { '+' }, e.abs())
        }
        None => s,
    }
}

/// A progress bar over `total` frames, hidden when `show` is false.
pub fn progress(total: u64, show: bool, label: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total);
    let style = ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} frames ({eta})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    pb.set_style(style);
    pb.set_prefix(label.to_string());
    pb
}

/// Total size of the files under `dir`, bytes.
pub fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    if let Ok(entries) = fs::read_dir(dir) {
        for entry in entries.flatten() {
            let p = entry.path();
            match entry.metadata() {
                Ok(m) if m.is_dir() => total += dir_bytes(&p),
                Ok(m) => total += m.len(),
                Err(_) => {}
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn e18_matches_c_printf() {
        // printf("%.18e", 8.164753913879394531) = 8.164753913879394531e+00 (a TartanAir value;
        // it is exactly representable to these digits)
        assert_eq!(fmt_e18(8.164_753_913_879_395), "8.164753913879394531e+00");
        assert_eq!(fmt_e18(-0.0), "-0.000000000000000000e+00");
        // Python: "%.18e" % 1.5e-7
        assert_eq!(fmt_e18(1.5e-7), "1.499999999999999932e-07");
        assert_eq!(fmt_e18(-123.0), "-1.230000000000000000e+02");
    }

    #[test]
    fn staging_renames_and_replaces() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("robotcar");
        let st = Staging::new(&target).unwrap();
        fs::write(st.path().join("a"), b"1").unwrap();
        assert!(
            !target.exists(),
            "nothing under the real name before commit"
        );
        st.commit().unwrap();
        assert_eq!(fs::read(target.join("a")).unwrap(), b"1");
        let st = Staging::new(&target).unwrap();
        fs::write(st.path().join("b"), b"2").unwrap();
        st.commit().unwrap();
        assert!(!target.join("a").exists() && target.join("b").exists());
        // Only the target remains: no staging or old directories are left behind.
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
        // A dropped (interrupted) staging leaves nothing.
        let st = Staging::new(&root.path().join("nordland")).unwrap();
        fs::write(st.path().join("c"), b"3").unwrap();
        drop(st);
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
    }
}
