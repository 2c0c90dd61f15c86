//! Episode-contiguous training windows for recurrent pretraining.
//!
//! Shards are visited in a seeded random order; whole episodes go into a
//! shuffle buffer of at most `shuffle_buffer` episodes; each draw takes the
//! next window of a random buffered episode, so a batch mixes episodes.
//! Each episode of `T` steps is cut into `floor(T / len)` windows of `len`
//! consecutive steps starting at a random offset in `0..=T % len`; the steps
//! before the offset and after the last full window are dropped (never
//! padded), and an episode shorter than `len` yields no window. The last batch
//! of a pass may hold fewer than `batch` windows. One iterator is one pass;
//! use a new seed per epoch. Same dataset + same config = same batches.

use super::{decode_depth, decode_rgb_into, decode_semantic, Batches, DatasetReader, Located};
use crate::schema::{col, FrameEncoding, FrameSpec, FREE_SPACE_LEN};
use anyhow::{anyhow, bail, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, UInt32Type, UInt64Type, UInt8Type};
use arrow_array::{Array, RecordBatch};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

#[derive(Clone, Debug, PartialEq)]
pub struct WindowConfig {
    /// Steps per window.
    pub len: usize,
    /// Windows per batch.
    pub batch: usize,
    /// Seeds the shard order, the window offsets and the shuffle (default 0).
    pub seed: u64,
    /// Episodes held in memory for shuffling (bounds memory: about
    /// `shuffle_buffer` × episode length × encoded frame size).
    pub shuffle_buffer: usize,
    /// Decode frames into `WindowBatch::rgb` (otherwise the rgb column is not read).
    pub decode_rgb: bool,
    /// Decode depth into `WindowBatch::depth` (the dataset must store depth).
    pub decode_depth: bool,
    /// Decode semantic frames into `WindowBatch::semantic` (the dataset
    /// must store them).
    pub decode_semantic: bool,
    /// Read `free_space` into `WindowBatch::free_space` (the dataset must
    /// store it).
    pub read_free_space: bool,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            len: 32,
            batch: 16,
            seed: 0,
            shuffle_buffer: 64,
            decode_rgb: true,
            decode_depth: false,
            decode_semantic: false,
            read_free_space: false,
        }
    }
}

/// `batch` windows of `len` steps. Per-step fields are laid out window-major:
/// index `w * len + t` is step `t` of window `w`.
#[derive(Clone, Debug, PartialEq)]
pub struct WindowBatch {
    pub batch: usize,
    pub len: usize,
    pub width: u32,
    pub height: u32,
    /// Per window.
    pub episode_id: Vec<u64>,
    /// Per window: the step index of the window's first step.
    pub start: Vec<u32>,
    pub drift_m: Vec<f32>,
    pub drift_r: Vec<f32>,
    /// Per window: the ObjectNav target category (None in PointNav).
    pub target: Vec<Option<u8>>,
    /// Per step.
    pub actions: Vec<u8>,
    /// Per step: the drift-aware oracle's action at that state.
    pub oracle_actions: Vec<u8>,
    /// Per step: (delta_x, delta_z, delta_yaw).
    pub delta: Vec<[f32; 3]>,
    /// Per step: (gps_rho, gps_phi).
    pub gps: Vec<[f32; 2]>,
    pub reward: Vec<f32>,
    pub done: Vec<bool>,
    /// RGB8, `batch * len * height * width * 3` bytes, window-major then step
    /// then row-major pixels; `None` unless `decode_rgb`.
    pub rgb: Option<Vec<u8>>,
    /// Metric depth in metres, `batch * len * height * width`, laid out as
    /// `rgb` (0 where the ray hit nothing); `None` unless `decode_depth`.
    pub depth: Option<Vec<f32>>,
    /// Semantic classes (1 + ObjectNav category, 0 elsewhere), laid out as
    /// `depth`; `None` unless `decode_semantic`.
    pub semantic: Option<Vec<u8>>,
    /// Per step: metres of free floor along `schema::FREE_SPACE_HEADINGS`;
    /// `None` unless `read_free_space`.
    pub free_space: Option<Vec<[f32; FREE_SPACE_LEN]>>,
}

/// A buffered episode, frames still encoded (decoded only when windowed).
struct Episode {
    id: u64,
    shard: usize,
    first_row: u64,
    drift: [f32; 2],
    target: Option<u8>,
    actions: Vec<u8>,
    oracle_actions: Vec<u8>,
    delta: Vec<[f32; 3]>,
    gps: Vec<[f32; 2]>,
    reward: Vec<f32>,
    done: Vec<bool>,
    free_space: Vec<[f32; FREE_SPACE_LEN]>,
    frames: Vec<u8>,
    /// `frames[off[t]..off[t + 1]]` is step t's encoded frame.
    off: Vec<usize>,
    /// Encoded depth frames, indexed by `depth_off` like `frames`.
    depth: Vec<u8>,
    depth_off: Vec<usize>,
    /// Encoded semantic frames, likewise.
    semantic: Vec<u8>,
    semantic_off: Vec<usize>,
    /// Window starts not yet drawn, in order.
    starts: std::vec::IntoIter<u32>,
}

impl Episode {
    fn steps(&self) -> usize {
        self.actions.len()
    }
}

struct Job {
    bytes: Vec<u8>,
    off: Vec<usize>,
    depth: Vec<u8>,
    depth_off: Vec<usize>,
    semantic: Vec<u8>,
    semantic_off: Vec<usize>,
    file: String,
    first_row: u64,
    id: u64,
    start: usize,
}

/// Iterator of `WindowBatch`es (see `DatasetReader::windows`). Stops after the first error.
pub struct Windows {
    cfg: WindowConfig,
    frames: FrameSpec,
    src: Batches,
    rng: ChaCha8Rng,
    pool: Vec<Episode>,
    building: Option<Episode>,
    pending: Option<(Located, usize)>,
    src_done: bool,
    failed: bool,
}

const COLS: [&str; 14] = [
    col::EPISODE,
    col::STEP,
    col::ACTION,
    col::ORACLE_ACTION,
    col::DELTA_X,
    col::DELTA_Z,
    col::DELTA_YAW,
    col::GPS_RHO,
    col::GPS_PHI,
    col::DONE,
    col::DRIFT_M,
    col::DRIFT_R,
    col::REWARD,
    col::TARGET,
];

impl Windows {
    pub(crate) fn new(reader: &DatasetReader, cfg: &WindowConfig) -> Result<Windows> {
        if cfg.len == 0 || cfg.batch == 0 || cfg.shuffle_buffer == 0 {
            bail!("window len, batch and shuffle_buffer must be at least 1, got {cfg:?}");
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut shards = reader.manifest().shards.clone();
        shards.shuffle(&mut rng);
        let mut cols: Vec<&str> = COLS.to_vec();
        if cfg.decode_rgb {
            cols.push(col::RGB);
        }
        if cfg.decode_depth {
            if !reader.frames().depth {
                bail!(
                    "{}: depth was asked for but the dataset stores none (generate it with depth = true)",
                    reader.dir().display()
                );
            }
            cols.push(col::DEPTH);
        }
        if cfg.decode_semantic {
            if !reader.frames().semantic {
                bail!(
                    "{}: semantic frames were asked for but the dataset stores none (generate it with semantic = true)",
                    reader.dir().display()
                );
            }
            cols.push(col::SEMANTIC);
        }
        if cfg.read_free_space {
            if !reader.frames().free_space {
                bail!(
                    "{}: free_space was asked for but the dataset stores none (generate it with free_space = true)",
                    reader.dir().display()
                );
            }
            cols.push(col::FREE_SPACE);
        }
        Ok(Windows {
            cfg: cfg.clone(),
            frames: reader.frames(),
            src: reader.batches_in_order(&cols, shards)?,
            rng,
            pool: Vec::new(),
            building: None,
            pending: None,
            src_done: false,
            failed: false,
        })
    }

    /// Closes the episode being built: picks its window starts.
    fn finish(&mut self, mut ep: Episode) -> Episode {
        let (t, len) = (ep.steps(), self.cfg.len);
        let mut starts = Vec::new();
        if t >= len {
            let off = self.rng.random_range(0..=t % len);
            starts.extend((off..=t - len).step_by(len).map(|s| s as u32));
        }
        ep.starts = starts.into_iter();
        ep
    }

    /// The next whole episode of the stream, or None at its end.
    fn next_episode(&mut self) -> Result<Option<Episode>> {
        loop {
            let need_batch = match &self.pending {
                None => true,
                Some((l, row)) => *row >= l.batch.num_rows(),
            };
            if need_batch {
                match self.src.next_located() {
                    None => {
                        self.pending = None;
                        return Ok(self.building.take().map(|e| self.finish(e)));
                    }
                    Some(Err(e)) => return Err(e),
                    Some(Ok(l)) => {
                        // Episodes never span shards: close the open one.
                        let crossed = self.building.as_ref().is_some_and(|e| e.shard != l.shard);
                        self.pending = Some((l, 0));
                        if crossed {
                            let ep = self.building.take().expect("building");
                            return Ok(Some(self.finish(ep)));
                        }
                    }
                }
            }
            if let Some(ep) = self.consume_rows()? {
                return Ok(Some(self.finish(ep)));
            }
        }
    }

    /// Appends rows of the pending batch to the open episode; returns the
    /// episode once a row of the next one shows up.
    fn consume_rows(&mut self) -> Result<Option<Episode>> {
        let (l, row) = self.pending.as_mut().expect("pending batch");
        let b = &l.batch;
        let file = self.src.shard_file(l.shard).to_string();
        let typed =
            Cols::new(b, &self.cfg, self.frames.encoding).map_err(|e| anyhow!("{file}: {e}"))?;
        while *row < b.num_rows() {
            let r = *row;
            let shard_row = l.first_row + r as u64;
            let (id, step) = (typed.episode.value(r), typed.step.value(r));
            if let Some(ep) = &self.building {
                if ep.id != id {
                    return Ok(self.building.take());
                }
                if step as usize != ep.steps() {
                    bail!("{file} row {shard_row}: episode {id} step {step} follows step {} (rows must be ordered by episode then step)", ep.steps() - 1);
                }
            } else {
                if step != 0 {
                    bail!("{file} row {shard_row}: episode {id} starts at step {step}, not 0");
                }
                self.building = Some(Episode {
                    id,
                    shard: l.shard,
                    first_row: shard_row,
                    drift: [typed.drift_m.value(r), typed.drift_r.value(r)],
                    target: typed.target.is_valid(r).then(|| typed.target.value(r)),
                    actions: Vec::new(),
                    oracle_actions: Vec::new(),
                    delta: Vec::new(),
                    gps: Vec::new(),
                    reward: Vec::new(),
                    done: Vec::new(),
                    free_space: Vec::new(),
                    frames: Vec::new(),
                    off: vec![0],
                    depth: Vec::new(),
                    depth_off: vec![0],
                    semantic: Vec::new(),
                    semantic_off: vec![0],
                    starts: Vec::new().into_iter(),
                });
            }
            let ep = self.building.as_mut().expect("building");
            ep.actions.push(typed.action.value(r));
            ep.oracle_actions.push(typed.oracle.value(r));
            ep.delta
                .push([typed.dx.value(r), typed.dz.value(r), typed.dyaw.value(r)]);
            ep.gps.push([typed.rho.value(r), typed.phi.value(r)]);
            ep.reward.push(typed.reward.value(r));
            ep.done.push(typed.done.value(r));
            if let Some(f) = typed.free_space(r) {
                ep.free_space.push(f);
            }
            if let Some(f) = typed.frame(r) {
                ep.frames.extend_from_slice(f);
                ep.off.push(ep.frames.len());
            }
            if let Some(d) = typed.depth.map(|a| a.value(r)) {
                ep.depth.extend_from_slice(d);
                ep.depth_off.push(ep.depth.len());
            }
            if let Some(d) = typed.semantic.map(|a| a.value(r)) {
                ep.semantic.extend_from_slice(d);
                ep.semantic_off.push(ep.semantic.len());
            }
            *row += 1;
        }
        Ok(None)
    }

    fn fill_pool(&mut self) -> Result<()> {
        while !self.src_done && self.pool.len() < self.cfg.shuffle_buffer {
            match self.next_episode()? {
                None => self.src_done = true,
                Some(ep) if ep.starts.len() > 0 => self.pool.push(ep),
                Some(_) => {} // shorter than a window
            }
        }
        Ok(())
    }

    fn next_batch(&mut self) -> Result<Option<WindowBatch>> {
        let (len, fb) = (
            self.cfg.len,
            self.frames.width as usize * self.frames.height as usize * 3,
        );
        let mut wb = WindowBatch {
            batch: 0,
            len,
            width: self.frames.width,
            height: self.frames.height,
            episode_id: vec![],
            start: vec![],
            drift_m: vec![],
            drift_r: vec![],
            target: vec![],
            actions: vec![],
            oracle_actions: vec![],
            delta: vec![],
            gps: vec![],
            reward: vec![],
            done: vec![],
            rgb: None,
            depth: None,
            semantic: None,
            free_space: self.cfg.read_free_space.then(Vec::new),
        };
        // Encoded frames of each picked window, decoded below in parallel.
        let mut jobs: Vec<Job> = Vec::new();
        while wb.batch < self.cfg.batch {
            self.fill_pool()?;
            if self.pool.is_empty() {
                break;
            }
            let i = self.rng.random_range(0..self.pool.len());
            let s = self.pool[i]
                .starts
                .next()
                .expect("pooled episodes have windows") as usize;
            let ep = &self.pool[i];
            let r = s..s + len;
            wb.episode_id.push(ep.id);
            wb.start.push(s as u32);
            wb.drift_m.push(ep.drift[0]);
            wb.drift_r.push(ep.drift[1]);
            wb.target.push(ep.target);
            wb.actions.extend_from_slice(&ep.actions[r.clone()]);
            wb.oracle_actions
                .extend_from_slice(&ep.oracle_actions[r.clone()]);
            wb.delta.extend_from_slice(&ep.delta[r.clone()]);
            wb.gps.extend_from_slice(&ep.gps[r.clone()]);
            wb.reward.extend_from_slice(&ep.reward[r.clone()]);
            wb.done.extend_from_slice(&ep.done[r.clone()]);
            if let Some(f) = wb.free_space.as_mut() {
                f.extend_from_slice(&ep.free_space[r]);
            }
            wb.batch += 1;
            if self.cfg.decode_rgb || self.cfg.decode_depth || self.cfg.decode_semantic {
                // Copied out: the episode may leave the pool before decoding.
                let cut = |bytes: &[u8], off: &[usize]| -> (Vec<u8>, Vec<usize>) {
                    if off.len() <= s + len {
                        return (Vec::new(), Vec::new());
                    }
                    let (a, b) = (off[s], off[s + len]);
                    (
                        bytes[a..b].to_vec(),
                        off[s..=s + len].iter().map(|o| o - a).collect(),
                    )
                };
                let (bytes, off) = cut(&ep.frames, &ep.off);
                let (depth, depth_off) = cut(&ep.depth, &ep.depth_off);
                let (semantic, semantic_off) = cut(&ep.semantic, &ep.semantic_off);
                jobs.push(Job {
                    bytes,
                    off,
                    depth,
                    depth_off,
                    semantic,
                    semantic_off,
                    file: self.src.shard_file(ep.shard).to_string(),
                    first_row: ep.first_row + s as u64,
                    id: ep.id,
                    start: s,
                });
            }
            if self.pool[i].starts.len() == 0 {
                self.pool.swap_remove(i);
            }
        }
        if self.cfg.decode_rgb && wb.batch > 0 {
            let frames = self.frames;
            let mut rgb = vec![0u8; wb.batch * len * fb];
            rgb.par_chunks_mut(len * fb)
                .zip(jobs.par_iter())
                .try_for_each(|(out, j)| -> Result<()> {
                    for (t, o) in out.chunks_exact_mut(fb).enumerate() {
                        decode_rgb_into(&frames, &j.bytes[j.off[t]..j.off[t + 1]], o)
                            .with_context(|| {
                                format!(
                                    "{} row {} (episode {} step {})",
                                    j.file,
                                    j.first_row + t as u64,
                                    j.id,
                                    j.start + t
                                )
                            })?;
                    }
                    Ok(())
                })?;
            wb.rgb = Some(rgb);
        }
        if self.cfg.decode_depth && wb.batch > 0 {
            let frames = self.frames;
            let px = frames.width as usize * frames.height as usize;
            let mut depth = vec![0f32; wb.batch * len * px];
            depth
                .par_chunks_mut(len * px)
                .zip(jobs.par_iter())
                .try_for_each(|(out, j)| -> Result<()> {
                    for (t, o) in out.chunks_exact_mut(px).enumerate() {
                        let mm =
                            decode_depth(&frames, &j.depth[j.depth_off[t]..j.depth_off[t + 1]])
                                .with_context(|| {
                                    format!(
                                        "{} row {} (episode {} step {}): column depth",
                                        j.file,
                                        j.first_row + t as u64,
                                        j.id,
                                        j.start + t
                                    )
                                })?;
                        for (d, m) in o.iter_mut().zip(mm) {
                            *d = m as f32 / 1000.0;
                        }
                    }
                    Ok(())
                })?;
            wb.depth = Some(depth);
        }
        if self.cfg.decode_semantic && wb.batch > 0 {
            let frames = self.frames;
            let px = frames.width as usize * frames.height as usize;
            let mut semantic = vec![0u8; wb.batch * len * px];
            semantic
                .par_chunks_mut(len * px)
                .zip(jobs.par_iter())
                .try_for_each(|(out, j)| -> Result<()> {
                    for (t, o) in out.chunks_exact_mut(px).enumerate() {
                        let bytes = &j.semantic[j.semantic_off[t]..j.semantic_off[t + 1]];
                        o.copy_from_slice(&decode_semantic(&frames, bytes).with_context(|| {
                            format!(
                                "{} row {} (episode {} step {}): column semantic",
                                j.file,
                                j.first_row + t as u64,
                                j.id,
                                j.start + t
                            )
                        })?);
                    }
                    Ok(())
                })?;
            wb.semantic = Some(semantic);
        }
        Ok((wb.batch > 0).then_some(wb))
    }
}

impl Iterator for Windows {
    type Item = Result<WindowBatch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let r = self.next_batch().transpose();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }
}

/// The window columns of one batch, typed once per batch.
struct Cols<'a> {
    episode: &'a arrow_array::PrimitiveArray<UInt64Type>,
    step: &'a arrow_array::PrimitiveArray<UInt32Type>,
    action: &'a arrow_array::PrimitiveArray<UInt8Type>,
    oracle: &'a arrow_array::PrimitiveArray<UInt8Type>,
    dx: &'a arrow_array::PrimitiveArray<Float32Type>,
    dz: &'a arrow_array::PrimitiveArray<Float32Type>,
    dyaw: &'a arrow_array::PrimitiveArray<Float32Type>,
    rho: &'a arrow_array::PrimitiveArray<Float32Type>,
    phi: &'a arrow_array::PrimitiveArray<Float32Type>,
    done: &'a arrow_array::BooleanArray,
    drift_m: &'a arrow_array::PrimitiveArray<Float32Type>,
    drift_r: &'a arrow_array::PrimitiveArray<Float32Type>,
    reward: &'a arrow_array::PrimitiveArray<Float32Type>,
    target: &'a arrow_array::PrimitiveArray<UInt8Type>,
    png: Option<&'a arrow_array::BinaryArray>,
    raw: Option<&'a arrow_array::FixedSizeBinaryArray>,
    depth: Option<&'a arrow_array::BinaryArray>,
    semantic: Option<&'a arrow_array::BinaryArray>,
    /// `free_space`'s flat values, `FREE_SPACE_LEN` a row.
    free_space: Option<&'a [f32]>,
}

impl<'a> Cols<'a> {
    fn new(b: &'a RecordBatch, cfg: &WindowConfig, enc: FrameEncoding) -> Result<Cols<'a>> {
        let rgb = cfg.decode_rgb;
        // The rgb column follows the fixed ones, then depth, semantic and free_space.
        let depth_col = COLS.len() + usize::from(rgb);
        let semantic_col = depth_col + usize::from(cfg.decode_depth);
        let free_space_col = semantic_col + usize::from(cfg.decode_semantic);
        let c = |i: usize| b.column(i).as_ref();
        let f32c = |i: usize| {
            c(i).as_primitive_opt::<Float32Type>()
                .ok_or_else(|| anyhow!("column {} is not Float32", COLS[i]))
        };
        Ok(Cols {
            episode: c(0)
                .as_primitive_opt()
                .ok_or_else(|| anyhow!("episode_id is not UInt64"))?,
            step: c(1)
                .as_primitive_opt()
                .ok_or_else(|| anyhow!("step is not UInt32"))?,
            action: c(2)
                .as_primitive_opt()
                .ok_or_else(|| anyhow!("action is not UInt8"))?,
            oracle: c(3)
                .as_primitive_opt()
                .ok_or_else(|| anyhow!("oracle_action is not UInt8"))?,
            dx: f32c(4)?,
            dz: f32c(5)?,
            dyaw: f32c(6)?,
            rho: f32c(7)?,
            phi: f32c(8)?,
            done: c(9)
                .as_boolean_opt()
                .ok_or_else(|| anyhow!("done is not Boolean"))?,
            drift_m: f32c(10)?,
            drift_r: f32c(11)?,
            reward: f32c(12)?,
            target: c(13)
                .as_primitive_opt()
                .ok_or_else(|| anyhow!("target is not UInt8"))?,
            png: if rgb && enc == FrameEncoding::Png {
                Some(
                    crate::schema::png_values(c(COLS.len()))
                        .ok_or_else(|| anyhow!("rgb is not a PNG image column"))?,
                )
            } else {
                None
            },
            raw: if rgb && enc == FrameEncoding::Raw {
                Some(
                    c(COLS.len())
                        .as_fixed_size_binary_opt()
                        .ok_or_else(|| anyhow!("rgb is not FixedSizeBinary"))?,
                )
            } else {
                None
            },
            depth: if cfg.decode_depth {
                Some(
                    crate::schema::png_values(c(depth_col))
                        .ok_or_else(|| anyhow!("depth is not a PNG image column"))?,
                )
            } else {
                None
            },
            semantic: if cfg.decode_semantic {
                Some(
                    crate::schema::png_values(c(semantic_col))
                        .ok_or_else(|| anyhow!("semantic is not a PNG image column"))?,
                )
            } else {
                None
            },
            free_space: if cfg.read_free_space {
                Some(free_space_values(c(free_space_col))?)
            } else {
                None
            },
        })
    }

    fn free_space(&self, r: usize) -> Option<[f32; FREE_SPACE_LEN]> {
        self.free_space.map(|v| {
            v[r * FREE_SPACE_LEN..(r + 1) * FREE_SPACE_LEN]
                .try_into()
                .expect("FREE_SPACE_LEN values a row")
        })
    }

    fn frame(&self, r: usize) -> Option<&'a [u8]> {
        self.png
            .map(|a| a.value(r))
            .or_else(|| self.raw.map(|a| a.value(r)))
    }
}

/// The flat values of a `free_space` column, `FREE_SPACE_LEN` a row, row 0 first.
pub(crate) fn free_space_values(a: &dyn Array) -> Result<&[f32]> {
    let list = a
        .as_fixed_size_list_opt()
        .filter(|l| l.value_length() as usize == FREE_SPACE_LEN)
        .ok_or_else(|| anyhow!("free_space is not a list of {FREE_SPACE_LEN} Float32"))?;
    let values = list
        .values()
        .as_primitive_opt::<Float32Type>()
        .ok_or_else(|| anyhow!("free_space is not a list of {FREE_SPACE_LEN} Float32"))?;
    // A sliced list slices its values too (its own offset is always 0).
    values
        .values()
        .get(..list.len() * FREE_SPACE_LEN)
        .ok_or_else(|| anyhow!("free_space holds fewer values than its rows need"))
}
