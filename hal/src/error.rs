//! The error type of the HAL. Every variant names what is at fault: the file, the device, the
//! field or the command.

use std::path::PathBuf;

/// Errors from devices, files and the simulator.
#[derive(Debug, thiserror::Error)]
pub enum HalError {
    /// A device URI that no backend understands.
    #[error("unknown device URI `{uri}`: {reason}")]
    BadUri { uri: String, reason: String },
    /// A backend that exists but was not compiled in.
    #[error("device `{uri}` needs the cargo feature `{feature}`, which this build lacks")]
    FeatureMissing { uri: String, feature: &'static str },
    /// The device is not there (unplugged, wrong path, wrong serial number).
    #[error("device `{device}` not found: {reason}")]
    NotFound { device: String, reason: String },
    /// The device answered, but not like the device it should be.
    #[error("device `{device}` is not a {expected}: {reason}")]
    WrongDevice {
        device: String,
        expected: &'static str,
        reason: String,
    },
    /// The device did not answer in time.
    #[error("device `{device}` did not answer `{command}` within {timeout_ms} ms (after {attempts} attempts)")]
    Timeout {
        device: String,
        command: String,
        timeout_ms: u64,
        attempts: u32,
    },
    /// The device answered with an error.
    #[error("device `{device}` refused `{command}`: {reason}")]
    DeviceError {
        device: String,
        command: String,
        reason: String,
    },
    /// The device accepted a command but it did not do what was asked (lost steps, homing
    /// found no home, a move that did not end, a fault while moving), or it answered something
    /// this driver cannot read.
    #[error("device `{device}`: `{command}` failed: {reason}")]
    DeviceFailed {
        device: String,
        command: String,
        reason: String,
    },
    /// Input/output on a device failed.
    #[error("I/O on device `{device}`")]
    DeviceIo {
        device: String,
        #[source]
        source: std::io::Error,
    },
    /// A file could not be read or written.
    #[error("{action} `{}`", path.display())]
    File {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its content is wrong.
    #[error("`{}`: {reason}", path.display())]
    BadFile { path: PathBuf, reason: String },
    /// An argument or configuration value is out of range.
    #[error("invalid `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// A capture folder that cannot be written or resumed as asked.
    #[error("capture `{}`: {reason}", path.display())]
    Capture { path: PathBuf, reason: String },
    /// Work stopped because its caller asked it to (a paused capture); what is on disk is
    /// kept, and running it again resumes it.
    #[error("{what}: interrupted on request after {done} of {total}; run it again to resume")]
    Interrupted { what: String, done: u32, total: u32 },
}

/// An error and its causes as one line, `outer: cause: cause` (what `{e:#}` prints at the
/// command line). Messages never repeat their cause, so each part appears once.
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(cause) = next {
        out.push_str(": ");
        out.push_str(&cause.to_string());
        next = cause.source();
    }
    out
}

/// Result with [`HalError`].
pub type Result<T, E = HalError> = std::result::Result<T, E>;

impl HalError {
    /// Shorthand for [`HalError::Invalid`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        HalError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`HalError::BadFile`].
    pub fn bad_file(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        HalError::BadFile {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`HalError::File`].
    pub fn file(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        HalError::File {
            action,
            path: path.into(),
            source,
        }
    }
}
