//! The console's one rule about files: only the data folder it was started on is reachable.
//!
//! Every path the page sends is relative to that folder. A path that is empty, absolute, holds
//! `..`, a backslash or a NUL is refused before anything touches the disk; a path that is
//! lexically inside but reaches outside through a symbolic link is refused after its longest
//! existing ancestor is resolved.

use super::ApiError;
use std::path::{Component, Path, PathBuf};

/// Longest path the page may send, bytes.
const MAX_PATH_BYTES: usize = 1024;

/// The data folder, resolved once at start-up.
#[derive(Debug, Clone)]
pub struct DataRoot {
    root: PathBuf,
}

impl DataRoot {
    /// Resolves `dir` (which must be a folder) to its canonical path.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let root = dir
            .canonicalize()
            .map_err(|e| anyhow::anyhow!("the data folder {}: {e}", dir.display()))?;
        if !root.is_dir() {
            anyhow::bail!("the data folder {} is not a folder", dir.display());
        }
        Ok(DataRoot { root })
    }

    /// The data folder itself.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// The file or folder `rel` (relative to the data folder, `/`-separated) names, which
    /// need not exist. `what` names the request field in errors.
    pub fn resolve(&self, what: &str, rel: &str) -> Result<PathBuf, ApiError> {
        let bad = |reason: &str| ApiError::bad_request(format!("`{what}` = {rel:?}: {reason}"));
        if rel.is_empty() {
            return Err(bad("empty; give a path inside the data folder"));
        }
        if rel.len() > MAX_PATH_BYTES {
            return Err(ApiError::bad_request(format!(
                "`{what}`: a path of {} bytes (at most {MAX_PATH_BYTES})",
                rel.len()
            )));
        }
        if rel.contains('\0') || rel.contains('\\') {
            return Err(bad("NUL and backslash are not allowed in paths"));
        }
        let p = Path::new(rel);
        let mut clean = PathBuf::new();
        for c in p.components() {
            match c {
                Component::Normal(part) => clean.push(part),
                Component::CurDir => {}
                Component::ParentDir => {
                    return Err(bad(
                        "`..` is not allowed: paths stay inside the data folder",
                    ))
                }
                Component::RootDir | Component::Prefix(_) => {
                    return Err(bad(
                        "absolute paths are not allowed: give a path relative to the data folder",
                    ))
                }
            }
        }
        if clean.as_os_str().is_empty() {
            return Err(bad("names no file inside the data folder"));
        }
        let full = self.root.join(&clean);
        // A link anywhere along the path must not lead out of the folder.
        let mut existing = full.clone();
        while std::fs::symlink_metadata(&existing).is_err() {
            if !existing.pop() {
                break;
            }
        }
        let resolved = existing
            .canonicalize()
            .map_err(|e| ApiError::bad_request(format!("`{what}` = {rel:?}: {e}")))?;
        if !resolved.starts_with(&self.root) {
            return Err(ApiError::forbidden(format!(
                "`{what}` = {rel:?} leads outside the data folder (through a link)"
            )));
        }
        Ok(full)
    }

    /// Like [`DataRoot::resolve`], for something that must exist already.
    pub fn existing(&self, what: &str, rel: &str) -> Result<PathBuf, ApiError> {
        let full = self.resolve(what, rel)?;
        if !full.exists() {
            return Err(ApiError::not_found(format!(
                "`{what}` = {rel:?}: no such file or folder in the data folder"
            )));
        }
        Ok(full)
    }

    /// `path` (inside the data folder) as the page names it: relative, `/`-separated. A path
    /// outside (a record pointing elsewhere) is `None`.
    pub fn relative(&self, path: &Path) -> Option<String> {
        let canon = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
        let rel = canon.strip_prefix(&self.root).ok()?;
        let parts: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        Some(parts.join("/"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_stay_inside_the_data_folder() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("captures/a")).unwrap();
        let root = DataRoot::open(dir.path()).unwrap();
        let ok = root.resolve("capture", "captures/a").unwrap();
        assert!(ok.starts_with(root.path()));
        assert_eq!(root.relative(&ok).as_deref(), Some("captures/a"));
        // Not there yet is fine for resolve, not for existing.
        assert!(root.resolve("capture", "captures/new").is_ok());
        assert_eq!(
            root.existing("capture", "captures/new").unwrap_err().status,
            axum::http::StatusCode::NOT_FOUND
        );
        for bad in [
            "",
            "../x",
            "captures/../../etc",
            "/etc/passwd",
            "a\\b",
            "a\0b",
            ".",
        ] {
            let e = root.resolve("capture", bad).unwrap_err();
            assert_eq!(e.status, axum::http::StatusCode::BAD_REQUEST, "{bad:?}");
            assert!(e.message.contains("capture"), "{}", e.message);
        }
        assert!(root.resolve("capture", &"a/".repeat(600)).is_err());
        // A link out of the folder is refused, even to a folder that exists.
        let outside = tempfile::tempdir().unwrap();
        std::os::unix::fs::symlink(outside.path(), dir.path().join("out")).unwrap();
        let e = root.resolve("capture", "out/secret").unwrap_err();
        assert_eq!(e.status, axum::http::StatusCode::FORBIDDEN);
        assert_eq!(root.relative(outside.path()), None);
    }

    proptest::proptest! {
        /// Whatever the page sends, a path that resolves is inside the data folder, also
        /// after every link along it is followed.
        #[test]
        fn nothing_resolves_outside(parts in proptest::collection::vec(
            proptest::prop_oneof![
                proptest::strategy::Just("..".to_string()),
                proptest::strategy::Just(".".to_string()),
                proptest::strategy::Just("".to_string()),
                proptest::strategy::Just("out".to_string()),
                proptest::strategy::Just("in".to_string()),
                proptest::strategy::Just("%2e%2e".to_string()),
                "[a-z./\\\\]{1,6}",
            ],
            0..6,
        ), leading_slash in proptest::bool::ANY) {
            let dir = tempfile::tempdir().unwrap();
            let outside = tempfile::tempdir().unwrap();
            std::fs::create_dir_all(dir.path().join("in/deeper")).unwrap();
            std::os::unix::fs::symlink(outside.path(), dir.path().join("out")).unwrap();
            std::os::unix::fs::symlink(outside.path(), dir.path().join("in/out")).unwrap();
            let root = DataRoot::open(dir.path()).unwrap();
            let rel = format!("{}{}", if leading_slash { "/" } else { "" }, parts.join("/"));
            if let Ok(p) = root.resolve("path", &rel) {
                proptest::prop_assert!(p.starts_with(root.path()), "{rel:?} → {}", p.display());
                let mut existing = p.clone();
                while std::fs::symlink_metadata(&existing).is_err() {
                    existing.pop();
                }
                let real = existing.canonicalize().unwrap();
                proptest::prop_assert!(real.starts_with(root.path()), "{rel:?} → {}", real.display());
            }
        }
    }
}
