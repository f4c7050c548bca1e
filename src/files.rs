//! Crash-safe files: every file relce-gpu publishes is written to a temporary beside it, synced and
//! renamed over the final name, so a reader sees the old file or the new one, never a part. The
//! temporary's name ([`temporary`]) carries the writer's pid, so the leftovers of a writer that was
//! killed are recognised and removed ([`remove_temporaries`]) by the next process that owns the place.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The temporary an atomic write of `path` goes through: `.NAME.tmp-PID` in the same directory
/// (hidden, on the same file system, so the rename is atomic).
pub fn temporary(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `contents` (text or bytes) to `path` through its [`temporary`], fsync, rename and fsync of
/// the directory.
pub fn write_atomic(path: &Path, contents: impl AsRef<[u8]>) -> Result<()> {
    let tmp = temporary(path);
    let write = || -> std::io::Result<()> {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(contents.as_ref())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        match path.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(dir) => std::fs::File::open(dir)?.sync_all(),
            None => Ok(()),
        }
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io("writing", path, e)
    })
}

/// Removes the temporaries ([`temporary`], files or directories) that writers which died left in `dir`: all of them, or with
/// `of`, only those of that file name. Call it where no other process writes: in a run directory
/// while holding its lock, or for the files this process is about to write.
pub fn remove_temporaries(dir: &Path, of: Option<&str>) -> Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io("listing", dir, e)),
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some((file, pid)) = name.strip_prefix('.').and_then(|n| n.rsplit_once(".tmp-")) else {
            continue;
        };
        let ours = of.is_none_or(|of| of == file);
        if ours && !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()) {
            // A temporary directory is a Minari dataset being written (`data::minari::write`).
            let path = entry.path();
            let removed = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
            removed.map_err(|e| Error::io("removing", &path, e))?;
        }
    }
    Ok(())
}
