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

/// Prefix of the staging directory of `name` (`.nordland.partial-XXXXXX`), beside its target.
fn staging_prefix(name: &str) -> String {
    format!(".{name}.partial-")
}

/// Whether `dir` is absent or an empty directory: the only targets a staged tree may take.
pub fn is_absent_or_empty(dir: &Path) -> Result<bool> {
    match fs::read_dir(dir) {
        Ok(mut entries) => Ok(entries.next().is_none()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", dir.display())),
    }
}

/// A directory built under a temporary name next to its target and renamed at the end.
///
/// The target must be absent or empty: a staged tree never replaces (and so never deletes) data
/// it did not write. A staging directory left by a killed writer is removed by
/// [`remove_stale_staging`] at the next start.
pub struct Staging {
    tmp: tempfile::TempDir,
    target: PathBuf,
}

impl Staging {
    /// Starts staging `target` (its parent is created if needed); refuses a target that holds
    /// anything.
    pub fn new(target: &Path) -> Result<Staging> {
        refuse_non_empty(target)?;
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
            .prefix(&staging_prefix(name))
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

    /// Renames the staged tree into `target`. An empty directory in its place is removed first
    /// (`remove_dir` removes only empty ones, so a file that appeared meanwhile is never lost);
    /// on any error the staged tree is removed and the target left as it was.
    pub fn commit(self) -> Result<()> {
        if self.target.is_dir() {
            fs::remove_dir(&self.target).with_context(|| {
                format!(
                    "cannot write {}: it is no longer empty (nothing there was replaced)",
                    self.target.display()
                )
            })?;
        }
        // `self.tmp` still owns the staged tree here: an error above drops and removes it.
        let staged = self.tmp.keep();
        fs::rename(&staged, &self.target).map_err(|e| {
            let _ = fs::remove_dir_all(&staged);
            anyhow::Error::new(e).context(format!("cannot rename into {}", self.target.display()))
        })
    }
}

/// Fails, naming `target`, unless it is absent or an empty directory.
pub fn refuse_non_empty(target: &Path) -> Result<()> {
    if target.exists() && !is_absent_or_empty(target)? {
        anyhow::bail!(
            "{} already holds data; viper synth never replaces a tree (move it away or choose \
             another --out)",
            target.display()
        );
    }
    Ok(())
}

/// Removes the staging directories (`.robotcar.partial-*`, `.nordland.partial-*`,
/// `.tartanair.partial-*`) that killed writers left in `out`, and returns them.
///
/// Only call it while no other writer can be staging into `out` (the `viper synth` command
/// holds an exclusive lock on `out` for that): a live writer's staging directory looks the same.
pub fn remove_stale_staging(out: &Path) -> Result<Vec<PathBuf>> {
    let entries = match fs::read_dir(out) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", out.display())),
    };
    let prefixes: Vec<String> = ["robotcar", "nordland", "tartanair"]
        .iter()
        .map(|n| staging_prefix(n))
        .collect();
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("cannot read {}", out.display()))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if prefixes.iter().any(|p| name.starts_with(p.as_str())) {
            let path = entry.path();
            if path.is_dir() {
                fs::remove_dir_all(&path)
            } else {
                fs::remove_file(&path)
            }
            .with_context(|| format!("cannot remove the stale {}", path.display()))?;
            removed.push(path);
        }
    }
    removed.sort();
    Ok(removed)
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
        // A tree that holds data is never replaced: refused before anything is staged.
        let err = Staging::new(&target)
            .err()
            .expect("a non-empty target is refused");
        assert!(format!("{err:#}").contains("already holds data"), "{err:#}");
        assert_eq!(fs::read(target.join("a")).unwrap(), b"1");
        // Only the target remains: no staging directory is left behind.
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
        // An empty directory in its place is taken.
        let empty = root.path().join("tartanair");
        fs::create_dir(&empty).unwrap();
        let st = Staging::new(&empty).unwrap();
        fs::write(st.path().join("b"), b"2").unwrap();
        st.commit().unwrap();
        assert_eq!(fs::read(empty.join("b")).unwrap(), b"2");
        fs::remove_dir_all(&empty).unwrap();
        // Filled while staging: the commit fails, the new file stays, the staged tree goes.
        fs::create_dir(&empty).unwrap();
        let st = Staging::new(&empty).unwrap();
        fs::write(empty.join("theirs"), b"t").unwrap();
        assert!(st.commit().is_err());
        assert_eq!(fs::read(empty.join("theirs")).unwrap(), b"t");
        fs::remove_dir_all(&empty).unwrap();
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
        // A dropped (interrupted) staging leaves nothing.
        let st = Staging::new(&root.path().join("nordland")).unwrap();
        fs::write(st.path().join("c"), b"3").unwrap();
        drop(st);
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
    }

    #[test]
    fn stale_staging_directories_are_removed_and_nothing_else() {
        let root = tempfile::tempdir().unwrap();
        let stale = root.path().join(".nordland.partial-abc123");
        fs::create_dir_all(stale.join("spring")).unwrap();
        fs::write(stale.join("spring/1.png"), b"x").unwrap();
        let stale_file = root.path().join(".robotcar.partial-zz");
        fs::write(&stale_file, b"").unwrap();
        fs::create_dir(root.path().join("nordland")).unwrap();
        fs::write(root.path().join("notes.partial-keep"), b"mine").unwrap();
        let removed = remove_stale_staging(root.path()).unwrap();
        assert_eq!(removed, vec![stale.clone(), stale_file.clone()]);
        assert!(!stale.exists() && !stale_file.exists());
        assert!(root.path().join("nordland").is_dir());
        assert!(root.path().join("notes.partial-keep").is_file());
        assert!(remove_stale_staging(&root.path().join("none"))
            .unwrap()
            .is_empty());
    }
}
