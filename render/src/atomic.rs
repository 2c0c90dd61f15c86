//! Atomic file writes, the project's one home for them: every file a run
//! writes (configs, checkpoints, logs, results) goes through a temporary
//! name beside it, an fsync and a rename, so a kill never leaves a partial
//! file under the final name; folders (checkpoints) are swapped in by
//! renames the same way. It lives in the lowest crate so every crate
//! can use it.

use anyhow::{Context, Result};
use serde::Serialize;
use std::io::Write;
use std::path::Path;

/// Writes JSON atomically (see [`write_atomic`]), pretty, with a final newline.
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// Writes a file atomically: a temporary name beside it, fsync, rename.
/// The temporary name is unique to the process and call, so writers in
/// several processes (a job array on one folder) never share one; readers
/// see the old file or the new one, never a part.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f =
            std::fs::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))
    })
}

/// `write_atomic` for writers that want a path (safetensors, csv): `write`
/// fills the temporary file, which is then synced and renamed to `path`.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}-{n}.tmp", std::process::id()));
    let tmp = path.with_file_name(name);
    let written = (|| -> Result<()> {
        write(&tmp)?;
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming {}", tmp.display()))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Writes a whole folder atomically: `fill` writes into a fresh
/// `<dir>.tmp`, which then replaces `dir` (`swap_in`).
pub fn write_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)
            .with_context(|| format!("removing the leftover {}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    fill(&tmp)?;
    swap_in(&tmp, dir)
}

/// Replaces the folder `dir` with the finished folder `tmp` by renames: a
/// kill at any point leaves `dir` or `dir.old` whole (see `find_whole`).
pub fn swap_in(tmp: &Path, dir: &Path) -> Result<()> {
    let old = dir.with_extension("old");
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        std::fs::rename(dir, &old).with_context(|| format!("renaming {}", dir.display()))?;
    }
    std::fs::rename(tmp, dir).with_context(|| format!("renaming {}", tmp.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}
