//! `manifest.json`: what a dataset holds, shard by shard, with checksums,
//! so a reader knows what to expect and a rerun knows what is complete.

use crate::config::DatasetConfig;
use crate::schema::{FrameSpec, READABLE_VERSIONS, SCHEMA_VERSION};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::Path;

pub const MANIFEST: &str = "manifest.json";

/// One complete shard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// File name inside the dataset folder.
    pub file: String,
    pub index: usize,
    pub rows: u64,
    pub episodes: u64,
    pub first_episode: u64,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub schema_version: u32,
    pub frames: FrameSpec,
    pub config: DatasetConfig,
    /// `git rev-parse HEAD` of the tree that generated it, if known.
    pub git_revision: Option<String>,
    /// Shards the config plans in total.
    pub planned_shards: usize,
    pub shards: Vec<ShardInfo>,
    pub total_rows: u64,
    pub total_episodes: u64,
    pub total_bytes: u64,
}

impl Manifest {
    pub fn new(config: &DatasetConfig, mut shards: Vec<ShardInfo>) -> Manifest {
        shards.sort_by_key(|s| s.index);
        Manifest {
            schema_version: SCHEMA_VERSION,
            frames: config.frame_spec(),
            config: config.clone(),
            git_revision: crate::provenance::git_revision(),
            planned_shards: config.num_shards(),
            total_rows: shards.iter().map(|s| s.rows).sum(),
            total_episodes: shards.iter().map(|s| s.episodes).sum(),
            total_bytes: shards.iter().map(|s| s.bytes).sum(),
            shards,
        }
    }

    /// Whether every planned shard is present.
    pub fn is_complete(&self) -> bool {
        self.shards.len() == self.planned_shards
    }
}

/// Reads `dir/manifest.json`, refusing other schema versions.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    read_manifest_file(&dir.join(MANIFEST))
}

pub fn read_manifest_file(path: &Path) -> Result<Manifest> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let m: Manifest = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a dataset manifest", path.display()))?;
    if !READABLE_VERSIONS.contains(&m.schema_version) {
        bail!(
            "{}: schema_version {} but this build reads {READABLE_VERSIONS:?}",
            path.display(),
            m.schema_version,
        );
    }
    for (i, shard) in m.shards.iter().enumerate() {
        plain_file_name(&shard.file)
            .with_context(|| format!("{}: shards[{i}].file", path.display()))?;
    }
    Ok(m)
}

/// Refuses a name read out of a file that is not one plain file name (no
/// directory part, no `..`, not absolute, nothing odd), so a path built
/// from it stays in the folder it is joined to.
pub fn plain_file_name(name: &str) -> Result<&str> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\', ':', '\0'])
        && !name.chars().any(char::is_control);
    if !ok {
        bail!("{name:?} is not a plain file name");
    }
    Ok(name)
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::plain_file_name;

    #[test]
    fn names_that_leave_their_folder_are_refused() {
        for bad in [
            "",
            ".",
            "..",
            "../x",
            "a/b",
            "/etc/passwd",
            "a\\b",
            "c:x",
            "a\nb",
            "a\0b",
        ] {
            assert!(plain_file_name(bad).is_err(), "{bad:?}");
        }
        for good in ["shard-00001.parquet", "results.json", "..x", "a b.png"] {
            assert_eq!(plain_file_name(good).unwrap(), good);
        }
    }
}
