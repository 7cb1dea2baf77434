//! Data checks before a long run: every frame file of a tree, read once, each bad file reported
//! by name. Two depths: [`CheckDepth::Headers`] (cheap: a file's header and its end, no pixel
//! decoded; what `viper train` runs before writing anything) and [`CheckDepth::Full`] (every
//! image decoded and every depth file read, as training will; `viper dataset check`).

use crate::dataset::{Dataset, Frame, FrameMeta, Split};
use crate::error::{DatasetError, Result};
use crate::spec::MissingFramePolicy;
use rayon::prelude::*;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// How much of each file a check reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckDepth {
    /// Exists, its header parses (image format and size, `.npy` dtype and shape), and its
    /// length fits the header (a PNG ends with its `IEND` chunk, a JPEG with its end marker, a
    /// `.npy` holds exactly shape × 4 bytes of data).
    Headers,
    /// Decodes every image and reads every depth file and pose as training does.
    Full,
}

/// One bad file found by [`Dataset::check`].
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct BadFile {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it (the message names the file).
    pub error: String,
}

impl std::fmt::Display for BadFile {
    /// The error, prefixed by the file unless the error already names it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let path = self.path.display().to_string();
        if self.error.contains(&path) {
            write!(f, "{}", self.error)
        } else {
            write!(f, "{path}: {}", self.error)
        }
    }
}

impl Dataset {
    /// Every frame of both splits of every environment, with its environment's name.
    pub fn all_frames(&self) -> Vec<(&str, &Frame)> {
        let mut frames = Vec::new();
        for env in self.environments() {
            for split in [Split::Train, Split::Test] {
                for sequence in env.sequences(split) {
                    frames.extend(sequence.frames.iter().map(|f| (env.name.as_str(), f)));
                }
            }
        }
        frames
    }

    /// Checks every frame file of the tree at `depth`, in parallel; `on_frame` is called once per
    /// frame checked (for a progress bar). Returns every bad file, sorted, each once.
    pub fn check(&self, depth: CheckDepth, on_frame: impl Fn() + Sync) -> Vec<BadFile> {
        let size = self.spec().image_size;
        let mut bad: Vec<BadFile> = self
            .all_frames()
            .par_iter()
            .flat_map_iter(|(env, frame)| {
                let errors = match depth {
                    CheckDepth::Headers => self.frame_headers(frame),
                    CheckDepth::Full => {
                        let image = self.load_image(frame, size).err();
                        // TartanAir: the depth .npy and pose of the frame (RobotCar's INS and
                        // Nordland's frame numbers were read when the tree was opened).
                        let geometry = self.geometry(env, frame).err();
                        image.into_iter().chain(geometry).collect()
                    }
                };
                on_frame();
                errors.into_iter().map(|e| BadFile {
                    path: error_path(&e).unwrap_or(&frame.image).to_path_buf(),
                    error: e.to_string(),
                })
            })
            .collect();
        bad.sort();
        bad.dedup();
        bad
    }

    fn frame_headers(&self, frame: &Frame) -> Vec<DatasetError> {
        let mut errors = Vec::new();
        let black_if_missing = self.spec().nordland().missing_frame == MissingFramePolicy::Black;
        let absent = matches!(&frame.meta, FrameMeta::Nordland(n) if !n.present);
        if !(absent && black_if_missing) {
            errors.extend(image_header(&frame.image).err());
        }
        if let FrameMeta::Tartanair(t) = &frame.meta {
            errors.extend(npy_header(&t.depth).err());
        }
        errors
    }
}

fn error_path(e: &DatasetError) -> Option<&Path> {
    match e {
        DatasetError::Io { path, .. }
        | DatasetError::Parse { path, .. }
        | DatasetError::Format { path, .. }
        | DatasetError::Image { path, .. }
        | DatasetError::MissingDir { path, .. } => Some(path),
        _ => None,
    }
}

/// The image's header decodes (format and size) and its file is not cut short.
pub fn image_header(path: &Path) -> Result<(u32, u32)> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| DatasetError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DatasetError::io(path, e))?;
    let format = reader.format();
    let (w, h) = reader
        .into_dimensions()
        .map_err(|source| DatasetError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    // The end of the file: a PNG's last chunk is IEND (with its fixed CRC), a JPEG ends with
    // the EOI marker. A file cut short (an interrupted copy) has neither.
    let expected_end: &[u8] = match format {
        Some(image::ImageFormat::Png) => {
            &[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82]
        }
        Some(image::ImageFormat::Jpeg) => &[0xFF, 0xD9],
        _ => &[],
    };
    if !expected_end.is_empty() {
        let tail = read_tail(path, expected_end.len())?;
        if tail != expected_end {
            return Err(DatasetError::format(
                path,
                "truncated image: the file does not end with its format's end marker",
            ));
        }
    }
    Ok((w, h))
}

fn read_tail(path: &Path, n: usize) -> Result<Vec<u8>> {
    let mut file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let len = file
        .metadata()
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    let n = n.min(len as usize);
    file.seek(SeekFrom::Start(len - n as u64))
        .map_err(|e| DatasetError::io(path, e))?;
    let mut tail = vec![0; n];
    file.read_exact(&mut tail)
        .map_err(|e| DatasetError::io(path, e))?;
    Ok(tail)
}

/// A depth `.npy`'s header: little-endian float32, C order, 2-D, and exactly H·W·4 bytes of
/// data after it. Returns `(H, W)`.
pub fn npy_header(path: &Path) -> Result<(usize, usize)> {
    let mut file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let len = file
        .metadata()
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    // npyz leaves the reader at the first data byte, which gives the header's length.
    let header = npyz::NpyHeader::from_reader(&mut file)
        .map_err(|e| DatasetError::format(path, format!("not a valid .npy file: {e}")))?;
    let data_start = file
        .stream_position()
        .map_err(|e| DatasetError::io(path, e))?;
    let (h, w) = crate::tartanair::depth_shape(&header, path)?;
    let expected = data_start + (h * w * 4) as u64;
    if len != expected {
        return Err(DatasetError::format(
            path,
            format!(
                "{len} bytes, but its header ({h}×{w} float32) says {expected}: truncated or padded"
            ),
        ));
    }
    Ok((h, w))
}
