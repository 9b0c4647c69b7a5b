//! The pseudo-terminal plumbing: a pty pair whose slave is reachable under a stable link name
//! in a private temporary folder, so a cable pull can remove it and a replug put a new one in
//! its place.

use kreisel_hal::error::{HalError, Result};
use serialport::{SerialPort, TTYPort};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// The pty currently "plugged in".
pub(super) struct Link {
    pub(super) master: TTYPort,
    /// Kept open so the master never polls hung up and the driver's lock is not cleared.
    _slave: TTYPort,
}

pub(super) fn unique_dir() -> Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let base = std::env::temp_dir();
    for _ in 0..100 {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let dir = base.join(format!(
            "kreisel-tt-{}-{}-{nanos:08x}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::SeqCst)
        ));
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(HalError::file("create folder", dir, e)),
        }
    }
    Err(HalError::invalid(
        "temp_dir",
        format!("no free folder name under {}", base.display()),
    ))
}

pub(super) fn device_name(path: &Path) -> String {
    format!("sim-firmware:{}", path.display())
}

/// Opens a pty pair and points `link` at its slave (atomically, through a rename).
pub(super) fn plug(link: &Path) -> Result<Link> {
    let io_err = |e: std::io::Error| HalError::DeviceIo {
        device: device_name(link),
        source: e,
    };
    let (mut master, slave) =
        TTYPort::pair().map_err(|e| io_err(std::io::Error::other(e.to_string())))?;
    master
        .set_timeout(Duration::from_millis(5))
        .map_err(|e| io_err(std::io::Error::other(e.to_string())))?;
    let pts = slave
        .name()
        .ok_or_else(|| io_err(std::io::Error::other("pty slave has no name")))?;
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(&pts, &tmp).map_err(|e| HalError::file("create link", &tmp, e))?;
    std::fs::rename(&tmp, link).map_err(|e| HalError::file("rename link", link, e))?;
    Ok(Link {
        master,
        _slave: slave,
    })
}
