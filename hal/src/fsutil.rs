//! Atomic file writes and small file helpers shared by every writer in Kreisel.
//!
//! A write goes to a temporary file in the same folder, is flushed to disk, and is renamed over
//! the destination: a reader (or a resumed capture) sees either the old file or the new one,
//! never half of one, even if the process is killed or the disk fills up mid-way. The folder is
//! fsynced after the rename, so that the new name itself survives a power cut.
//!
//! Tests can widen the window between the temp file and the rename: with
//! `KREISEL_TEST_PAUSE_BEFORE_RENAME_MS=N` in the environment every write sleeps N ms after the
//! temp file is on disk and before it is renamed, so that a kill lands inside a write on
//! purpose (see the kill-and-resume tests).

use crate::error::{HalError, Result};
use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

/// The environment variable of the test pause (see the module docs).
pub const PAUSE_BEFORE_RENAME_ENV: &str = "KREISEL_TEST_PAUSE_BEFORE_RENAME_MS";

/// The test pause, read once per process.
fn pause_before_rename() -> Option<Duration> {
    static PAUSE: OnceLock<Option<Duration>> = OnceLock::new();
    *PAUSE.get_or_init(|| {
        std::env::var(PAUSE_BEFORE_RENAME_ENV)
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
            .filter(|&ms| ms > 0)
            .map(Duration::from_millis)
    })
}

/// Whether `name` is a temp file of [`write_atomic`] (`.NAME.PID.tmp`).
pub fn is_temp_file_name(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp")
}

/// Writes `bytes` to `path` atomically (temp file in the same folder + fsync + rename + fsync
/// of the folder).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| HalError::file("create folder", dir, e))?;
    let file_name = path.file_name().ok_or_else(|| {
        HalError::invalid("path", format!("`{}` has no file name", path.display()))
    })?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(HalError::file("write", path, e));
    }
    if let Some(pause) = pause_before_rename() {
        std::thread::sleep(pause);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        HalError::file("rename into place", path, e)
    })?;
    sync_dir(dir).map_err(|e| HalError::file("sync folder", dir, e))
}

/// Flushes a folder's entries (a rename into it) to disk.
#[cfg(unix)]
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// Folders cannot be opened as files here; the rename is as durable as the platform makes it.
#[cfg(not(unix))]
fn sync_dir(_dir: &Path) -> std::io::Result<()> {
    Ok(())
}

/// Serialises `value` as pretty JSON and writes it atomically.
pub fn write_json_atomic<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)
        .map_err(|e| HalError::invalid("json", format!("{}: {e}", path.display())))?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// Reads and parses a JSON file, naming the file (and serde's line/column) on failure.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| HalError::file("read", path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| HalError::bad_file(path, e.to_string()))
}

/// Encodes an image as PNG in memory.
pub fn encode_png<P, C>(image: &image::ImageBuffer<P, C>) -> Result<Vec<u8>>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| HalError::invalid("png", e.to_string()))?;
    Ok(out.into_inner())
}

/// Writes an image as PNG atomically.
pub fn write_png_atomic<P, C>(path: &Path, image: &image::ImageBuffer<P, C>) -> Result<()>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    write_atomic(path, &encode_png(image)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "temp file left behind");
    }

    #[test]
    fn read_json_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.json");
        std::fs::write(&p, b"{ not json").unwrap();
        let err = read_json::<serde_json::Value>(&p).unwrap_err().to_string();
        assert!(err.contains("bad.json"), "{err}");
    }
}
