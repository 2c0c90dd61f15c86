//! Metric logs that a resume reads (`metrics.jsonl` of the offline stages):
//! rewritten whole through a temp file and a rename, read tolerantly.

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Serialize};
use std::path::Path;

/// Every record of `path` (none if it does not exist). A torn last line (a
/// kill mid-write by an older build) is dropped with a warning; a bad line
/// elsewhere is an error naming the file and line.
pub fn read_records<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let lines = text.lines().count();
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        match serde_json::from_str(line) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines => {
                log::warn!("{}: dropping a torn last line", path.display())
            }
            Err(e) => bail!("{} line {}: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
}

/// Rewrites the whole log through a temp file, an fsync and a rename.
pub fn write_records<T: Serialize>(path: &Path, records: &[T]) -> Result<()> {
    let mut text = String::new();
    for r in records {
        text += &serde_json::to_string(r)?;
        text.push('\n');
    }
    render::atomic::write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_torn_last_line_is_dropped_and_a_bad_middle_line_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.jsonl");
        write_records(&p, &[1u32, 2, 3]).unwrap();
        assert_eq!(read_records::<u32>(&p).unwrap(), vec![1, 2, 3]);
        std::fs::write(&p, "1\n2\n{\"tor").unwrap();
        assert_eq!(read_records::<u32>(&p).unwrap(), vec![1, 2]);
        std::fs::write(&p, "1\nxx\n3\n").unwrap();
        let e = read_records::<u32>(&p).unwrap_err().to_string();
        assert!(e.contains("m.jsonl line 2"), "{e}");
        assert!(read_records::<u32>(&dir.path().join("none.jsonl"))
            .unwrap()
            .is_empty());
    }
}
