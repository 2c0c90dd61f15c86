//! A dataset folder remembers the config its shards came from, so a rerun
//! with another config or seed is refused instead of mixing its shards with
//! the old ones under a manifest that names only the new config.

use crate::config::DatasetConfig;
use crate::manifest::{read_manifest_file, MANIFEST};
use crate::schema::SCHEMA_VERSION;
use anyhow::{bail, Context, Result};
use render::atomic::write_json_atomic;
use std::path::{Path, PathBuf};

/// The config a folder's shards are generated from, written before the
/// first shard.
pub const CONFIG_FILE: &str = "dataset_config.json";

/// Claims `out` for `cfg`: a fresh folder records it, a folder of the same
/// config is accepted, any other is refused naming the fields that differ.
pub fn claim(out: &Path, cfg: &DatasetConfig) -> Result<()> {
    let path = out.join(CONFIG_FILE);
    // Shards of an older schema are still read, but never mixed with new ones.
    if out.join(MANIFEST).exists() {
        let m = read_manifest_file(&out.join(MANIFEST))?;
        if m.schema_version != SCHEMA_VERSION {
            bail!(
                "{} holds a dataset of schema version {} and this build writes {SCHEMA_VERSION}; \
                 it is still readable as it is, but generate into a new --out",
                out.display(),
                m.schema_version
            );
        }
    }
    let old: Option<(PathBuf, DatasetConfig)> = if path.exists() {
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let c = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not a dataset config", path.display()))?;
        Some((path.clone(), c))
    } else if out.join(MANIFEST).exists() {
        // A folder generated before the config file existed.
        let m = read_manifest_file(&out.join(MANIFEST))?;
        Some((out.join(MANIFEST), m.config))
    } else {
        let stray = std::fs::read_dir(out)?
            .filter_map(|e| e.ok())
            .any(|e| e.file_name().to_string_lossy().starts_with("shard-"));
        if stray {
            bail!(
                "{} holds shards but no {CONFIG_FILE} or {MANIFEST} saying what generated them; choose a new --out or empty the folder",
                out.display()
            );
        }
        None
    };
    match old {
        Some((from, old)) if old != *cfg => bail!(
            "{} holds a dataset generated with another config ({}: {} differ); choose a new --out or remove the folder",
            out.display(),
            from.display(),
            differing_fields(&old, cfg).join(", ")
        ),
        Some(_) if path.exists() => Ok(()),
        _ => write_json_atomic(&path, cfg),
    }
}

/// The top-level config fields (dotted one level into tables) whose values differ.
fn differing_fields(a: &DatasetConfig, b: &DatasetConfig) -> Vec<String> {
    let (a, b) = (serde_json::to_value(a), serde_json::to_value(b));
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) = (a, b) else {
        return vec!["the settings".into()];
    };
    let mut out = Vec::new();
    for (k, va) in &a {
        let vb = b.get(k).unwrap_or(&serde_json::Value::Null);
        match (va, vb) {
            (serde_json::Value::Object(ta), serde_json::Value::Object(tb)) => {
                let keys: std::collections::BTreeSet<&String> =
                    ta.keys().chain(tb.keys()).collect();
                for kk in keys {
                    if ta.get(kk) != tb.get(kk) {
                        out.push(format!("{k}.{kk}"));
                    }
                }
            }
            _ if va != vb => out.push(k.clone()),
            _ => {}
        }
    }
    if out.is_empty() {
        out.push("the settings".into());
    }
    out
}
