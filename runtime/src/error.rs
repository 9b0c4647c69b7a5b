//! The runtime's error type. Every variant names what is at fault: the file, the metadata key,
//! the field or the device.

use std::path::{Path, PathBuf};

/// Errors from loading networks, reading frames and running them.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A file could not be read or written.
    #[error("{action} `{}`", path.display())]
    File {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its content is wrong (not ONNX, a tensor of the wrong shape, an
    /// image of the wrong kind).
    #[error("`{}`: {reason}", path.display())]
    BadFile { path: PathBuf, reason: String },
    /// A network file whose `kreisel.*` metadata breaks the contract.
    #[error(transparent)]
    Metadata(#[from] kreisel_models::onnx::MetadataError),
    /// An argument or option out of range (names the option).
    #[error("invalid `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// tract failed while running a network that loaded fine.
    #[error("running `{}` in tract: {reason}", path.display())]
    Inference { path: PathBuf, reason: String },
    /// From the hardware abstraction (capture folders, cameras).
    #[error(transparent)]
    Hal(#[from] kreisel_hal::HalError),
}

/// The runtime's result type.
pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;

impl RuntimeError {
    pub(crate) fn file(action: &'static str, path: &Path, source: std::io::Error) -> Self {
        RuntimeError::File {
            action,
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn bad_file(path: &Path, reason: impl Into<String>) -> Self {
        RuntimeError::BadFile {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }

    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        RuntimeError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
