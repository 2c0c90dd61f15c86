//! `aap dataset validate` and `aap dataset inspect`.
//!
//! `validate` checks a dataset folder end to end against its manifest: every
//! shard's presence, size, sha256, schema, row and episode counts, step
//! order, and that every frame (and depth map) decodes to the frame size; it
//! also reports stray shards and leftover `*.tmp` files. Problems go into the
//! report (naming the shard and the row within it) rather than stopping at
//! the first. `inspect` summarises a dataset from its non-frame columns only.

use crate::manifest::{read_manifest, sha256_file, ShardInfo};
use crate::reader::{
    check_schema, decode_depth, decode_rgb_into, decode_semantic, open_builder, DatasetReader,
};
use crate::schema::{col, FrameSpec, FREE_SPACE_LEN, FREE_SPACE_MAX};
use anyhow::{anyhow, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, UInt32Type, UInt64Type, UInt8Type};
use arrow_array::RecordBatch;
use parquet::arrow::ProjectionMask;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// Row-level problems kept per shard; the rest are only counted.
const MAX_ISSUES: usize = 20;

#[derive(Clone, Debug, Serialize)]
pub struct ValidateReport {
    pub dir: String,
    /// Every planned shard is listed (a worker's partial dataset is not).
    pub complete: bool,
    /// Problems of the manifest itself (totals, names, frame spec).
    pub errors: Vec<String>,
    pub shards: Vec<ShardReport>,
    /// `*.parquet` files in the folder that the manifest does not list.
    pub unlisted_shards: Vec<String>,
    /// Leftover temporary files (an interrupted write).
    pub tmp_files: Vec<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ShardReport {
    pub file: String,
    pub ok: bool,
    /// Rows and episodes actually read.
    pub rows: u64,
    pub episodes: u64,
    pub errors: Vec<Issue>,
    /// Problems beyond the first `MAX_ISSUES` shown.
    pub more_errors: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Issue {
    /// Row index within the shard, when the problem is in one row.
    pub row: Option<u64>,
    /// Self-contained: names the shard (and row).
    pub message: String,
}

impl ValidateReport {
    pub fn ok(&self) -> bool {
        self.errors.is_empty()
            && self.shards.iter().all(|s| s.ok)
            && self.unlisted_shards.is_empty()
            && self.tmp_files.is_empty()
    }

    /// Every problem as one line, for printing.
    pub fn problems(&self) -> Vec<String> {
        let mut v = self.errors.clone();
        for s in &self.shards {
            v.extend(s.errors.iter().map(|i| i.message.clone()));
            if s.more_errors > 0 {
                v.push(format!("{}: {} more problems", s.file, s.more_errors));
            }
        }
        v.extend(
            self.unlisted_shards
                .iter()
                .map(|f| format!("{f}: shard file not listed in the manifest")),
        );
        v.extend(
            self.tmp_files
                .iter()
                .map(|f| format!("{f}: leftover temporary file (interrupted write?)")),
        );
        v
    }
}

impl ShardReport {
    fn issue(&mut self, row: Option<u64>, what: impl std::fmt::Display) {
        if self.errors.len() >= MAX_ISSUES {
            self.more_errors += 1;
            return;
        }
        let message = match row {
            Some(r) => format!("{} row {r}: {what}", self.file),
            None => format!("{}: {what}", self.file),
        };
        self.errors.push(Issue { row, message });
    }
}

/// Validates the dataset in `dir`. Errs only when there is no readable manifest.
pub fn validate(dir: &Path) -> Result<ValidateReport> {
    let m = read_manifest(dir)?;
    let mut errors = Vec::new();
    let sum = |f: fn(&ShardInfo) -> u64| m.shards.iter().map(f).sum::<u64>();
    for (name, total, listed) in [
        ("total_rows", m.total_rows, sum(|s| s.rows)),
        ("total_episodes", m.total_episodes, sum(|s| s.episodes)),
        ("total_bytes", m.total_bytes, sum(|s| s.bytes)),
    ] {
        if total != listed {
            errors.push(format!(
                "manifest: {name} is {total} but its shards add up to {listed}"
            ));
        }
    }
    if m.frames != m.config.frame_spec() {
        errors.push(format!(
            "manifest: frames {:?} disagree with its config's {:?}",
            m.frames,
            m.config.frame_spec()
        ));
    }
    let cfg_file = dir.join(crate::folder::CONFIG_FILE);
    if cfg_file.exists() {
        let same = std::fs::read(&cfg_file)
            .ok()
            .and_then(|b| serde_json::from_slice::<crate::config::DatasetConfig>(&b).ok())
            .map(|c| c == m.config);
        match same {
            Some(true) => {}
            Some(false) => errors.push(format!(
                "{}: the config its shards were generated from is not the manifest's",
                crate::folder::CONFIG_FILE
            )),
            None => errors.push(format!(
                "{}: unreadable or not a dataset config",
                crate::folder::CONFIG_FILE
            )),
        }
    }
    let mut seen = HashSet::new();
    for s in &m.shards {
        if s.file != crate::writer::shard_name(s.index) || !seen.insert(s.index) {
            errors.push(format!(
                "manifest: shard {} listed as {} (duplicate index or wrong name)",
                s.index, s.file
            ));
        }
    }
    let shards = m
        .shards
        .par_iter()
        .map(|s| validate_shard(dir, s, &m.frames))
        .collect();

    let listed: HashSet<&str> = m.shards.iter().map(|s| s.file.as_str()).collect();
    let (mut unlisted_shards, mut tmp_files) = (Vec::new(), Vec::new());
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let name = entry?.file_name().to_string_lossy().into_owned();
        if name.ends_with(".tmp") {
            tmp_files.push(name);
        } else if name.ends_with(".parquet") && !listed.contains(name.as_str()) {
            unlisted_shards.push(name);
        }
    }
    unlisted_shards.sort();
    tmp_files.sort();
    Ok(ValidateReport {
        dir: dir.display().to_string(),
        complete: m.is_complete(),
        errors,
        shards,
        unlisted_shards,
        tmp_files,
    })
}

fn validate_shard(dir: &Path, info: &ShardInfo, frames: &FrameSpec) -> ShardReport {
    let mut rep = ShardReport {
        file: info.file.clone(),
        ok: false,
        rows: 0,
        episodes: 0,
        errors: vec![],
        more_errors: 0,
    };
    let path = dir.join(&info.file);
    match std::fs::metadata(&path) {
        Err(_) => rep.issue(None, "listed in the manifest but missing"),
        Ok(md) => {
            if md.len() != info.bytes {
                rep.issue(
                    None,
                    format!("{} bytes but the manifest says {}", md.len(), info.bytes),
                );
            }
            match sha256_file(&path) {
                Ok(h) if h == info.sha256 => {}
                Ok(h) => rep.issue(
                    None,
                    format!("sha256 {h} but the manifest says {}", info.sha256),
                ),
                Err(e) => rep.issue(None, format!("{e:#}")),
            }
            // Content checks run even after a checksum failure: they locate the damage.
            if let Err(e) = check_content(&path, info, frames, &mut rep) {
                rep.issue(None, format!("{e:#}"));
            }
        }
    }
    rep.ok = rep.errors.is_empty();
    rep
}

/// Schema, counts, step order and frame decoding; row problems go into `rep`.
fn check_content(
    path: &Path,
    info: &ShardInfo,
    frames: &FrameSpec,
    rep: &mut ShardReport,
) -> Result<()> {
    let builder = open_builder(path)?;
    check_schema(builder.schema(), frames).map_err(|e| anyhow!("schema: {e}"))?;
    let footer_rows = builder.metadata().file_metadata().num_rows() as u64;
    if footer_rows != info.rows {
        rep.issue(
            None,
            format!(
                "footer says {footer_rows} rows but the manifest says {}",
                info.rows
            ),
        );
    }
    let mut names = vec![col::EPISODE, col::STEP, col::DONE, col::RGB];
    if frames.depth {
        names.push(col::DEPTH);
    }
    if frames.semantic {
        names.push(col::SEMANTIC);
    }
    if frames.free_space {
        names.push(col::FREE_SPACE);
    }
    let idx: Vec<usize> = names
        .iter()
        .map(|n| builder.schema().index_of(n))
        .collect::<Result<_, _>>()?;
    let mask = ProjectionMask::roots(builder.parquet_schema(), idx);
    let mut reader = builder.with_projection(mask).with_batch_size(256).build()?;
    let mut walk = Walk::default();
    let mut rgb = vec![0u8; frames.width as usize * frames.height as usize * 3];
    loop {
        // Untrusted bytes: a decoder panic becomes a report entry.
        let next = catch_unwind(AssertUnwindSafe(|| reader.next())).map_err(|_| {
            anyhow!(
                "parquet decoder panicked after row {} (corrupt shard)",
                rep.rows
            )
        })?;
        let Some(batch) = next else { break };
        let batch = batch.map_err(|e| anyhow!("corrupt data after row {}: {e}", rep.rows))?;
        check_batch(&batch, frames, &mut walk, &mut rgb, rep)?;
    }
    if rep.rows != info.rows {
        rep.issue(
            None,
            format!("read {} rows but the manifest says {}", rep.rows, info.rows),
        );
    }
    if rep.episodes != info.episodes {
        rep.issue(
            None,
            format!(
                "holds {} episodes but the manifest says {}",
                rep.episodes, info.episodes
            ),
        );
    }
    if walk.first != Some(info.first_episode) && info.rows > 0 {
        rep.issue(
            None,
            format!(
                "first episode is {:?} but the manifest says {}",
                walk.first, info.first_episode
            ),
        );
    }
    Ok(())
}

/// Episode/step bookkeeping while walking a shard's rows.
#[derive(Default)]
struct Walk {
    first: Option<u64>,
    /// (episode, last step, last step was done)
    cur: Option<(u64, u32, bool)>,
    seen: HashSet<u64>,
}

fn check_batch(
    b: &RecordBatch,
    frames: &FrameSpec,
    walk: &mut Walk,
    rgb: &mut [u8],
    rep: &mut ShardReport,
) -> Result<()> {
    let ep = b
        .column(0)
        .as_primitive_opt::<UInt64Type>()
        .ok_or_else(|| anyhow!("episode_id is not UInt64"))?;
    let step = b
        .column(1)
        .as_primitive_opt::<UInt32Type>()
        .ok_or_else(|| anyhow!("step is not UInt32"))?;
    let done = b
        .column(2)
        .as_boolean_opt()
        .ok_or_else(|| anyhow!("done is not Boolean"))?;
    let frame = |r: usize| -> &[u8] {
        let c = b.column(3);
        crate::schema::png_values(c.as_ref())
            .map(|a| a.value(r))
            .or_else(|| c.as_fixed_size_binary_opt().map(|a| a.value(r)))
            .unwrap_or(&[])
    };
    let depth = if frames.depth {
        Some(
            crate::schema::png_values(b.column(4).as_ref())
                .ok_or_else(|| anyhow!("depth is not a PNG image column"))?,
        )
    } else {
        None
    };
    // Projected columns come in schema order: ..., rgb, depth, semantic.
    let semantic = if frames.semantic {
        Some(
            crate::schema::png_values(b.column(4 + frames.depth as usize).as_ref())
                .ok_or_else(|| anyhow!("semantic is not a PNG image column"))?,
        )
    } else {
        None
    };
    let free_space = if frames.free_space {
        let c = 4 + frames.depth as usize + frames.semantic as usize;
        Some(crate::reader::free_space_values(b.column(c).as_ref())?)
    } else {
        None
    };
    for r in 0..b.num_rows() {
        let row = Some(rep.rows);
        let (id, s) = (ep.value(r), step.value(r));
        walk.first.get_or_insert(id);
        match walk.cur {
            Some((cur, last, was_done)) if cur == id => {
                if s != last.wrapping_add(1) {
                    rep.issue(
                        row,
                        format!(
                            "episode {id} step {s} follows step {last} (steps must be contiguous)"
                        ),
                    );
                } else if was_done {
                    rep.issue(
                        row,
                        format!("episode {id} goes on after its done step {last}"),
                    );
                }
            }
            _ => {
                if !walk.seen.insert(id) {
                    rep.issue(
                        row,
                        format!("episode {id} appears again after other episodes"),
                    );
                }
                if s != 0 {
                    rep.issue(row, format!("episode {id} starts at step {s}, not 0"));
                }
                rep.episodes += 1;
            }
        }
        walk.cur = Some((id, s, done.value(r)));
        if let Err(e) = decode_rgb_into(frames, frame(r), rgb) {
            rep.issue(row, format!("episode {id} step {s}: rgb: {e:#}"));
        }
        if let Some(d) = depth {
            if let Err(e) = decode_depth(frames, d.value(r)) {
                rep.issue(row, format!("episode {id} step {s}: depth: {e:#}"));
            }
        }
        if let Some(c) = semantic {
            if let Err(e) = decode_semantic(frames, c.value(r)) {
                rep.issue(row, format!("episode {id} step {s}: semantic: {e:#}"));
            }
        }
        if let Some(v) = free_space {
            let v = &v[r * FREE_SPACE_LEN..(r + 1) * FREE_SPACE_LEN];
            if let Some(m) = v.iter().find(|m| !(0.0..=FREE_SPACE_MAX).contains(*m)) {
                rep.issue(
                    row,
                    format!(
                        "episode {id} step {s}: free_space: {m} m is outside [0, {FREE_SPACE_MAX}]"
                    ),
                );
            }
        }
        rep.rows += 1;
    }
    Ok(())
}

#[derive(Clone, Debug, Serialize)]
pub struct Histogram {
    /// `counts.len() + 1` bin edges; the last bin includes its upper edge.
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
}

impl Histogram {
    /// `bins` equal bins over the observed range (one bin if all values are equal).
    fn of(values: &[f64], bins: usize) -> Histogram {
        let (lo, hi) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
        if values.is_empty() || lo >= hi {
            let edges = if values.is_empty() {
                vec![]
            } else {
                vec![lo, hi]
            };
            return Histogram {
                edges,
                counts: if values.is_empty() {
                    vec![]
                } else {
                    vec![values.len() as u64]
                },
            };
        }
        let w = (hi - lo) / bins as f64;
        let mut counts = vec![0; bins];
        for v in values {
            counts[(((v - lo) / w) as usize).min(bins - 1)] += 1;
        }
        Histogram {
            edges: (0..=bins)
                .map(|i| if i == bins { hi } else { lo + w * i as f64 })
                .collect(),
            counts,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct InspectReport {
    pub dir: String,
    pub frames: FrameSpec,
    pub shards: usize,
    pub planned_shards: usize,
    pub rows: u64,
    pub episodes: u64,
    /// Shard bytes on disk.
    pub bytes: u64,
    /// Mean stored size of a frame: the rgb column chunks' bytes on disk per row.
    pub rgb_bytes_per_frame: f64,
    /// The same before parquet compression (for PNG: the PNG size).
    pub rgb_uncompressed_bytes_per_frame: f64,
    pub depth_bytes_per_frame: Option<f64>,
    /// Rows per action value 0..16.
    pub action_histogram: Vec<u64>,
    /// Rows with an action value of 16 or more.
    pub actions_out_of_range: u64,
    /// Share of rows whose action is the oracle's (`oracle_action`).
    pub oracle_agreement: f64,
    /// Per episode, 10 bins over the observed range.
    pub drift_m: Histogram,
    pub drift_r: Histogram,
    /// Fraction of episodes with a row marked success.
    pub success_rate: f64,
    pub mean_episode_len: f64,
    pub min_episode_len: u64,
    pub max_episode_len: u64,
    /// Episodes per split, task and scene.
    pub splits: BTreeMap<String, u64>,
    pub tasks: BTreeMap<String, u64>,
    pub scenes: BTreeMap<String, u64>,
}

struct EpisodeAgg {
    len: u64,
    drift: [f32; 2],
    success: bool,
    labels: [String; 3],
}

/// Summarises the dataset in `dir` from its non-frame columns and the
/// parquet footers (frame sizes): frames are never read or decoded, and
/// checksums are not checked (that is `validate`'s job).
pub fn inspect(dir: &Path) -> Result<InspectReport> {
    let reader = DatasetReader::open(dir)?.with_checksums(false);
    let m = reader.manifest().clone();
    let (mut rgb_c, mut rgb_u, mut depth_c) = (0i64, 0i64, 0i64);
    for s in &m.shards {
        let b = open_builder(&dir.join(&s.file))?;
        for rg in b.metadata().row_groups() {
            for c in rg.columns() {
                // A frame column is a struct from schema 3 on (`rgb.bytes`, `rgb.path`).
                match c.column_path().parts()[0].as_str() {
                    col::RGB => {
                        (rgb_c, rgb_u) =
                            (rgb_c + c.compressed_size(), rgb_u + c.uncompressed_size())
                    }
                    col::DEPTH => depth_c += c.compressed_size(),
                    _ => {}
                }
            }
        }
    }
    let cols = [
        col::EPISODE,
        col::SCENE,
        col::SPLIT,
        col::TASK,
        col::DRIFT_M,
        col::DRIFT_R,
        col::ACTION,
        col::SUCCESS,
        col::ORACLE_ACTION,
    ];
    let mut eps: BTreeMap<u64, EpisodeAgg> = BTreeMap::new();
    let (mut actions, mut out_of_range, mut rows) = (vec![0u64; 16], 0u64, 0u64);
    let mut agree = 0u64;
    for b in reader.batches(&cols)? {
        let b = b?;
        let id = b.column(0).as_primitive::<UInt64Type>();
        let s = |i: usize| b.column(i).as_string::<i32>();
        let f = |i: usize| b.column(i).as_primitive::<Float32Type>();
        let act = b.column(6).as_primitive::<UInt8Type>();
        let ok = b.column(7).as_boolean();
        let oracle = b.column(8).as_primitive::<UInt8Type>();
        for r in 0..b.num_rows() {
            let e = eps.entry(id.value(r)).or_insert_with(|| EpisodeAgg {
                len: 0,
                drift: [f(4).value(r), f(5).value(r)],
                success: false,
                labels: [
                    s(2).value(r).to_string(),
                    s(3).value(r).to_string(),
                    s(1).value(r).to_string(),
                ],
            });
            e.len += 1;
            e.success |= ok.value(r);
            agree += u64::from(act.value(r) == oracle.value(r));
            match actions.get_mut(act.value(r) as usize) {
                Some(n) => *n += 1,
                None => out_of_range += 1,
            }
        }
        rows += b.num_rows() as u64;
    }
    let n = eps.len().max(1) as f64;
    let per_row = |bytes: i64| {
        if rows == 0 {
            0.0
        } else {
            bytes as f64 / rows as f64
        }
    };
    let mut counts: [BTreeMap<String, u64>; 3] = Default::default();
    for e in eps.values() {
        for (c, l) in counts.iter_mut().zip(&e.labels) {
            *c.entry(l.clone()).or_default() += 1;
        }
    }
    let [splits, tasks, scenes] = counts;
    let drift = |k: usize| {
        Histogram::of(
            &eps.values().map(|e| e.drift[k] as f64).collect::<Vec<_>>(),
            10,
        )
    };
    Ok(InspectReport {
        dir: dir.display().to_string(),
        frames: m.frames,
        shards: m.shards.len(),
        planned_shards: m.planned_shards,
        rows,
        episodes: eps.len() as u64,
        bytes: m.total_bytes,
        rgb_bytes_per_frame: per_row(rgb_c),
        rgb_uncompressed_bytes_per_frame: per_row(rgb_u),
        depth_bytes_per_frame: m.frames.depth.then(|| per_row(depth_c)),
        action_histogram: actions,
        actions_out_of_range: out_of_range,
        oracle_agreement: agree as f64 / rows.max(1) as f64,
        drift_m: drift(0),
        drift_r: drift(1),
        success_rate: eps.values().filter(|e| e.success).count() as f64 / n,
        mean_episode_len: rows as f64 / n,
        min_episode_len: eps.values().map(|e| e.len).min().unwrap_or(0),
        max_episode_len: eps.values().map(|e| e.len).max().unwrap_or(0),
        splits,
        tasks,
        scenes,
    })
}

#[cfg(test)]
mod tests;
