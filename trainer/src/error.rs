//! The trainer's error type. Every variant names the file or field at fault and keeps its cause
//! as the `source`, so `{e:#}` at the command line prints the whole chain once.

use kreisel_hal::HalError;
use std::path::PathBuf;

/// Errors of the offline trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// From reading a capture folder or a calibration, or from the simulator.
    #[error(transparent)]
    Hal(#[from] HalError),
    /// From the runtime (loading or running a network file).
    #[error(transparent)]
    Runtime(#[from] kreisel_runtime::RuntimeError),
    /// A file could not be read or written.
    #[error("{action} `{}`", path.display())]
    File {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An image file could not be decoded or encoded.
    #[error("`{}`: not a readable image", path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// A JSON file could not be parsed (or a value serialised).
    #[error("`{}`: not the expected JSON", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A file was read but its content is wrong.
    #[error("`{}`: {reason}", path.display())]
    BadFile { path: PathBuf, reason: String },
    /// An argument or configuration value is out of range.
    #[error("invalid `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// Something in a file or folder is wrong: where, with what is wrong as the source.
    #[error("in `{}`", path.display())]
    In {
        path: PathBuf,
        #[source]
        source: Box<TrainError>,
    },
    /// A capture folder that cannot be used as asked.
    #[error("capture `{}`: {reason}", path.display())]
    Capture { path: PathBuf, reason: String },
}

pub use kreisel_hal::error::chain;

/// Result with [`TrainError`].
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

impl TrainError {
    /// Shorthand for [`TrainError::Invalid`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        TrainError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`TrainError::BadFile`].
    pub fn bad_file(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        TrainError::BadFile {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`TrainError::File`].
    pub fn file(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::File {
            action,
            path: path.into(),
            source,
        }
    }

    /// `source` happened in the file or folder `path` ([`TrainError::In`]).
    pub fn within(path: impl Into<PathBuf>, source: impl Into<TrainError>) -> Self {
        TrainError::In {
            path: path.into(),
            source: Box::new(source.into()),
        }
    }

    /// Shorthand for [`TrainError::Image`].
    pub fn image(path: impl Into<PathBuf>, source: image::ImageError) -> Self {
        TrainError::Image {
            path: path.into(),
            source,
        }
    }

    /// Shorthand for [`TrainError::Json`].
    pub fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        TrainError::Json {
            path: path.into(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn the_cause_is_kept_as_source_and_not_repeated_in_the_message() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = TrainError::file("read", "/x/model.json", io);
        assert_eq!(e.to_string(), "read `/x/model.json`");
        assert_eq!(e.source().map(|s| s.to_string()).as_deref(), Some("gone"));
        let bad = serde_json::from_str::<u32>("[").unwrap_err();
        let e = TrainError::json("/x/summary.json", bad);
        assert!(e.to_string().contains("summary.json"));
        assert!(e.source().is_some());
        let hal: TrainError = HalError::invalid("stops", "0").into();
        assert_eq!(hal.to_string(), "invalid `stops`: 0");
    }
}
