//! One error type for every loader: each variant names the file (and line) it is about, so a user
//! can fix their tree without reading the loader's source.

use std::path::PathBuf;

/// Everything that can go wrong while reading a dataset tree or a spec.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A directory the layout requires does not exist.
    #[error("{}: missing directory ({what})", path.display())]
    MissingDir {
        /// The directory that was expected.
        path: PathBuf,
        /// What it should have held.
        what: String,
    },
    /// A file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A text file has a malformed line (1-based line number).
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with that line.
        message: String,
    },
    /// A file is malformed as a whole (wrong dtype, wrong shape, NaN values, too few rows …).
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// An image could not be decoded (truncated PNG, wrong format …).
    #[error("{}: cannot decode image: {source}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// The spec (TOML/JSON) is invalid.
    #[error("{origin}: invalid dataset spec: {message}")]
    Spec {
        /// The spec file, or `builtin:<name>` for an embedded one.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// A request that does not fit the dataset (unknown environment, mismatched frames …).
    #[error("{0}")]
    Invalid(String),
}

/// Shorthand used across the crate.
pub type Result<T> = std::result::Result<T, DatasetError>;

impl DatasetError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DatasetError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        DatasetError::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DatasetError::Format {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// Fails with [`DatasetError::MissingDir`] unless `path` is a directory.
pub(crate) fn require_dir(path: &std::path::Path, what: &str) -> Result<()> {
    if path.is_dir() {
        Ok(())
    } else {
        Err(DatasetError::MissingDir {
            path: path.to_path_buf(),
            what: what.to_string(),
        })
    }
}

/// Directory entries of `dir`, sorted by file name, with I/O errors naming the directory.
pub(crate) fn sorted_entries(dir: &std::path::Path) -> Result<Vec<std::fs::DirEntry>> {
    let read = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?;
    let mut entries = Vec::new();
    for entry in read {
        entries.push(entry.map_err(|e| DatasetError::io(dir, e))?);
    }
    entries.sort_by_key(|e| e.file_name());
    Ok(entries)
}
