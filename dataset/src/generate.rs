//! `aap dataset generate`: sample episodes, run the behaviour policy in the
//! vectorised simulator, encode frames and write shards.
//!
//! A shard holds a fixed range of episode ids and is generated from the
//! config alone, so shards are independent: a rerun keeps the complete ones
//! (checked by checksum), redoes the rest, and ends with the same bytes as
//! an uninterrupted run; `--shard-index I --num-shards N` splits the shards
//! between machines. Rendering and simulation run on one thread; PNG
//! encoding and writing run on the others.

use crate::behaviour::{Behaviour, Student};
use crate::config::DatasetConfig;
use crate::manifest::{read_manifest_file, sha256_file, Manifest, ShardInfo, MANIFEST};
use crate::schema::{FrameEncoding, StepRow};
use crate::writer::{shard_name, ShardWriter};
use anyhow::{bail, Context, Result};
use render::atomic::write_json_atomic;
use render::envs::nav::{NavObs, VecNavEnv};
use render::gpu::Gpu;
use render::sim::{EpisodeSpec, TaskKind, END};
use render::tasks::sampler::{sample_episodes, SamplerConfig};
use render::tasks::{SceneCache, TaskConfig};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct GenerateOptions {
    /// This worker's slice: shards `k` with `k % num_shards == shard_index`.
    pub shard_index: usize,
    /// Workers the shards are dealt out to, at least 1 (default 1: this one writes them all).
    pub num_shards: usize,
    /// Show progress bars (they hide themselves when not on a terminal).
    pub progress: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            shard_index: 0,
            num_shards: 1,
            progress: false,
        }
    }
}

/// The manifest a worker writes: the whole manifest for one worker, a
/// part to be merged otherwise.
pub fn manifest_name(opts: &GenerateOptions) -> String {
    if opts.num_shards == 1 {
        MANIFEST.to_string()
    } else {
        format!(
            "manifest.part-{}-of-{}.json",
            opts.shard_index, opts.num_shards
        )
    }
}

/// Every episode of the dataset, in id order (deterministic from the
/// config). Scenes are loaded into `cache`, which the simulator reuses.
pub fn plan_episodes(
    cfg: &DatasetConfig,
    task: &TaskConfig,
    cache: &SceneCache,
) -> Result<Vec<EpisodeSpec>> {
    let mut scenes = Vec::new();
    for path in &cfg.scenes {
        for file in render::scene::scene_files(path)? {
            let name = file.display().to_string();
            scenes.push((name.clone(), cache.get(&name, task)?));
        }
    }
    sample_episodes(
        &scenes,
        cfg.task,
        cfg.episodes,
        cfg.seed,
        &SamplerConfig::default(),
        &cfg.drift_dist(),
    )
}

/// Generates (or completes) this worker's shards in `out`.
pub fn generate(cfg: &DatasetConfig, out: &Path, opts: &GenerateOptions) -> Result<Manifest> {
    generate_with_student(cfg, out, opts, None)
}

/// `generate`, the episodes acted by `student` (DAgger) when the config's
/// `behaviour.student` names one; the caller builds it from that checkpoint.
pub fn generate_with_student(
    cfg: &DatasetConfig,
    out: &Path,
    opts: &GenerateOptions,
    mut student: Option<&mut dyn Student>,
) -> Result<Manifest> {
    cfg.validate()?;
    if cfg.behaviour.student.is_some() != student.is_some() {
        bail!(
            "behaviour.student {}: the student policy must be given exactly when the config names one",
            match &cfg.behaviour.student {
                Some(p) => format!("is {}", p.display()),
                None => "is not set".into(),
            }
        );
    }
    if cfg.behaviour.student.is_some() && cfg.behaviour.student_sha256.is_none() {
        bail!("behaviour.student_sha256 is missing: the manifest must say which weights acted");
    }
    if opts.num_shards == 0 || opts.shard_index >= opts.num_shards {
        bail!(
            "--shard-index {} must be below --num-shards {}",
            opts.shard_index,
            opts.num_shards
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    crate::folder::claim(out, cfg)?;
    let task = TaskConfig {
        max_steps: cfg.max_steps,
        ..TaskConfig::default()
    };
    let mine: Vec<usize> = (0..cfg.num_shards())
        .filter(|k| k % opts.num_shards == opts.shard_index)
        .collect();
    let mut done = Vec::new();
    let mut todo = Vec::new();
    let mut adapter = None;
    for &k in &mine {
        match complete_shard(out, k)? {
            Some(info) => done.push(info),
            None => todo.push(k),
        }
    }
    if !todo.is_empty() {
        let scenes = Arc::new(SceneCache::default());
        let specs = plan_episodes(cfg, &task, &scenes)?;
        let bars = Bars::new(opts.progress, &todo, cfg, &specs);
        let sim = Sim {
            cfg,
            task: &task,
            gpu: Arc::new(Gpu::new()?),
            scenes,
        };
        adapter = Some(sim.gpu.describe());
        for &k in &todo {
            let lo = k * cfg.episodes_per_shard;
            let hi = ((k + 1) * cfg.episodes_per_shard).min(specs.len());
            let info = generate_shard(
                &sim,
                out,
                k,
                specs[lo..hi].to_vec(),
                student.as_mut().map(|s| &mut **s as &mut dyn Student),
                &bars,
            )?;
            write_json_atomic(&out.join(sidecar_name(k)), &info)?;
            done.push(info);
        }
        bars.finish();
    }
    let manifest = Manifest::new(cfg, done);
    write_json_atomic(&out.join(manifest_name(opts)), &manifest)?;
    // Beside, not inside, the manifest: the manifest is the same bytes on
    // every machine, this names the host, adapter, threads and command of
    // the process that wrote the last shards.
    if let Some(adapter) = adapter {
        let name = manifest_name(opts).replacen("manifest", "provenance", 1);
        write_json_atomic(
            &out.join(name),
            &crate::provenance::Provenance::here(Some(adapter)),
        )?;
    }
    Ok(manifest)
}

fn sidecar_name(k: usize) -> String {
    format!("{}.json", shard_name(k))
}

/// A shard counts as complete only if its file matches the checksum its
/// sidecar recorded; anything else (partial, corrupt, stray .tmp) is removed.
fn complete_shard(out: &Path, k: usize) -> Result<Option<ShardInfo>> {
    let path = out.join(shard_name(k));
    let side = out.join(sidecar_name(k));
    let tmp = path.with_extension("parquet.tmp");
    if tmp.exists() {
        std::fs::remove_file(&tmp)?;
    }
    if path.exists() && side.exists() {
        if let Ok(info) = serde_json::from_slice::<ShardInfo>(&std::fs::read(&side)?) {
            if info.index == k && sha256_file(&path)? == info.sha256 {
                return Ok(Some(info));
            }
        }
        log::warn!("{}: incomplete or corrupt, regenerating", path.display());
    }
    for p in [&path, &side] {
        if p.exists() {
            std::fs::remove_file(p)?;
        }
    }
    Ok(None)
}

/// A step before its frames are encoded.
struct RawStep {
    row: StepRow,
    rgb: Vec<u8>,
    depth: Option<Vec<f32>>,
    semantic: Option<Vec<u8>>,
}

/// What running episodes needs, shared by every shard of a run.
struct Sim<'a> {
    cfg: &'a DatasetConfig,
    task: &'a TaskConfig,
    gpu: Arc<Gpu>,
    scenes: Arc<SceneCache>,
}

fn generate_shard(
    sim: &Sim,
    out: &Path,
    k: usize,
    specs: Vec<EpisodeSpec>,
    student: Option<&mut dyn Student>,
    bars: &Bars,
) -> Result<ShardInfo> {
    let cfg = sim.cfg;
    let frames = cfg.frame_spec();
    let writer = ShardWriter::create(out, k, &frames, cfg.row_group_rows)?;
    let first_id = specs.first().map_or(0, |s| s.id);
    let count = specs.len();
    let (tx, rx) = crossbeam_channel::bounded::<Vec<RawStep>>(2 * cfg.num_envs);
    let written = bars.written.clone();
    // Encoder and writer: episodes arrive out of order, leave in id order.
    let writer_thread = std::thread::spawn(move || -> Result<ShardInfo> {
        let mut writer = writer;
        let mut waiting: BTreeMap<u64, Vec<RawStep>> = BTreeMap::new();
        let mut next = first_id;
        for episode in rx {
            waiting.insert(episode[0].row.episode_id, episode);
            while let Some(ep) = waiting.remove(&next) {
                writer.write_episode(encode(ep, &frames)?)?;
                written.inc(1);
                next += 1;
            }
        }
        if next != first_id + count as u64 {
            bail!("shard {k}: episodes {next}.. were never produced");
        }
        writer.finish()
    });
    let produced = run_episodes(sim, specs, student, &tx, bars);
    drop(tx);
    let info = writer_thread
        .join()
        .map_err(|_| anyhow::anyhow!("shard {k}: writer thread panicked"))?;
    produced?;
    info
}

fn encode(steps: Vec<RawStep>, frames: &crate::schema::FrameSpec) -> Result<Vec<StepRow>> {
    use rayon::prelude::*;
    let (w, h) = (frames.width, frames.height);
    steps
        .into_par_iter()
        .map(|s| {
            let mut row = s.row;
            row.rgb = match frames.encoding {
                FrameEncoding::Raw => s.rgb,
                FrameEncoding::Png => png_rgb(w, h, s.rgb)?,
            };
            if let Some(d) = s.depth {
                let mm: Vec<u16> = d
                    .iter()
                    .map(|m| (m * 1000.0).round().clamp(0.0, 65535.0) as u16)
                    .collect();
                row.depth = Some(png_depth(w, h, mm)?);
            }
            if let Some(c) = s.semantic {
                row.semantic = Some(png_semantic(w, h, c)?);
            }
            Ok(row)
        })
        .collect()
}

fn png_rgb(w: u32, h: u32, rgb: Vec<u8>) -> Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(w, h, rgb).context("frame size")?;
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

fn png_semantic(w: u32, h: u32, classes: Vec<u8>) -> Result<Vec<u8>> {
    let img = image::GrayImage::from_raw(w, h, classes).context("semantic frame size")?;
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

fn png_depth(w: u32, h: u32, mm: Vec<u16>) -> Result<Vec<u8>> {
    let img =
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, mm).context("depth size")?;
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

/// Runs the episodes through the vectorised simulator and sends each
/// finished episode's steps to the writer.
fn run_episodes(
    sim: &Sim,
    specs: Vec<EpisodeSpec>,
    mut student: Option<&mut dyn Student>,
    tx: &crossbeam_channel::Sender<Vec<RawStep>>,
    bars: &Bars,
) -> Result<()> {
    let cfg = sim.cfg;
    let n = cfg.num_envs.min(specs.len()).max(1);
    let mut env = VecNavEnv::with_scenes(
        sim.gpu.clone(),
        n,
        sim.task.clone(),
        cfg.camera,
        cfg.depth,
        specs,
        sim.scenes.clone(),
    )?
    .with_semantic(cfg.semantic);
    let mut obs: Vec<Option<NavObs>> = env.reset()?;
    let mut behaviour: HashMap<u64, Behaviour> = HashMap::new();
    let mut episodes: HashMap<u64, Vec<RawStep>> = HashMap::new();
    // The episode each slot's student state belongs to (every shard starts fresh).
    let mut slot_episode: Vec<Option<u64>> = vec![None; n];
    if let Some(s) = student.as_deref_mut() {
        s.begin(n)?;
    }
    loop {
        let mut actions = vec![END; n];
        let mut oracle = vec![END; n];
        let mut before = Vec::with_capacity(n);
        let logits = match student.as_deref_mut() {
            Some(s) => {
                for (k, sim) in env.sims().enumerate() {
                    let id = sim.map(|sim| sim.spec.id);
                    if id.is_some() && slot_episode[k] != id {
                        s.begin_episode(k)?;
                    }
                    slot_episode[k] = id;
                }
                let seen: Vec<Option<&NavObs>> = obs.iter().map(Option::as_ref).collect();
                Some(s.logits(&seen)?)
            }
            None => None,
        };
        for (k, sim) in env.sims().enumerate() {
            before.push(sim.map(|s| {
                let free = cfg
                    .free_space
                    .then(|| render::tasks::wander::free_space(&s.assets.grid, s.pose));
                (s.spec.clone(), s.pose, s.steps(), free)
            }));
            if let Some(s) = sim {
                let b = behaviour
                    .entry(s.spec.id)
                    .or_insert_with(|| Behaviour::new(cfg, s.spec.id));
                let own = logits.as_ref().map(|l| l[k].as_slice());
                (actions[k], oracle[k]) = b.act(&cfg.behaviour, s, own)?;
            }
        }
        if before.iter().all(Option::is_none) {
            return Ok(());
        }
        if let Some(s) = student.as_deref_mut() {
            s.record(&actions)?;
        }
        let steps = env.step(&actions)?;
        for (k, step) in steps.into_iter().enumerate() {
            let (Some(step), Some((spec, pose, t, free_space))) = (step, before[k].take()) else {
                continue;
            };
            let seen = obs[k]
                .take()
                .context("an environment stepped without an observation")?;
            let row = StepRow {
                episode_id: spec.id,
                step: t,
                scene: spec.scene.clone(),
                split: cfg.split.clone(),
                task: match spec.task {
                    TaskKind::PointNav => "pointnav".into(),
                    TaskKind::ObjectNav => "objectnav".into(),
                },
                drift_m: spec.drift_at(t).0,
                drift_r: spec.drift_at(t).1,
                disabled: spec.disabled,
                noise_seed: spec.noise_seed,
                action: actions[k] as u8,
                oracle_action: oracle[k] as u8,
                pose: [pose.x, pose.z, pose.yaw],
                next_pose: [step.info.pose.x, step.info.pose.z, step.info.pose.yaw],
                delta: step.info.motion.delta,
                gps_compass: seen.gps_compass,
                target: seen.target,
                reward: step.reward,
                done: step.done(),
                success: step.info.success,
                collision: step.info.motion.collided,
                rgb: Vec::new(),
                depth: None,
                semantic: None,
                free_space,
            };
            let done = step.done();
            episodes.entry(spec.id).or_default().push(RawStep {
                row,
                rgb: seen.rgb,
                depth: seen.depth,
                semantic: seen.semantic,
            });
            obs[k] = Some(step.obs);
            bars.frames.inc(1);
            if done {
                behaviour.remove(&spec.id);
                let ep = episodes.remove(&spec.id).expect("episode rows");
                tx.send(ep)
                    .map_err(|_| anyhow::anyhow!("the shard writer stopped"))?;
                bars.rendered.inc(1);
            }
        }
    }
}

/// Progress: episodes simulated, episodes written, frames/s.
struct Bars {
    _multi: indicatif::MultiProgress,
    rendered: indicatif::ProgressBar,
    written: indicatif::ProgressBar,
    frames: indicatif::ProgressBar,
}

impl Bars {
    fn new(show: bool, todo: &[usize], cfg: &DatasetConfig, specs: &[EpisodeSpec]) -> Bars {
        let episodes: u64 = todo
            .iter()
            .map(|&k| {
                (((k + 1) * cfg.episodes_per_shard).min(specs.len()) - k * cfg.episodes_per_shard)
                    as u64
            })
            .sum();
        let multi = if show {
            indicatif::MultiProgress::new()
        } else {
            indicatif::MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
        };
        let style = |t: &str| indicatif::ProgressStyle::with_template(t).unwrap();
        let rendered = multi.add(indicatif::ProgressBar::new(episodes).with_style(style(
            "simulate {bar:30} {pos}/{len} episodes  {per_sec}  eta {eta}",
        )));
        let written = multi.add(
            indicatif::ProgressBar::new(episodes)
                .with_style(style("write    {bar:30} {pos}/{len} episodes")),
        );
        let frames = multi.add(
            indicatif::ProgressBar::no_length().with_style(style("frames   {pos} ({per_sec})")),
        );
        Bars {
            _multi: multi,
            rendered,
            written,
            frames,
        }
    }

    fn finish(&self) {
        self.rendered.finish();
        self.written.finish();
        self.frames.finish();
    }
}

/// Joins the part manifests of `dirs` (workers of one dataset) into
/// `dirs[0]/manifest.json`, copying shards that live in other folders and
/// checking every checksum.
pub fn merge(dirs: &[PathBuf]) -> Result<Manifest> {
    let target = dirs
        .first()
        .context("merge needs at least one dataset folder")?;
    let mut config: Option<DatasetConfig> = None;
    let mut shards: BTreeMap<usize, ShardInfo> = BTreeMap::new();
    for dir in dirs {
        let mut parts: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().unwrap_or_default().to_string_lossy();
                n.starts_with("manifest.part-") && n.ends_with(".json")
            })
            .collect();
        parts.sort();
        for part in parts {
            let m = read_manifest_file(&part)?;
            match &config {
                None => config = Some(m.config.clone()),
                Some(c) if *c != m.config => {
                    bail!("{}: generated with a different config", part.display())
                }
                _ => {}
            }
            for s in m.shards {
                let src = dir.join(&s.file);
                if sha256_file(&src)? != s.sha256 {
                    bail!(
                        "{}: checksum does not match {}",
                        src.display(),
                        part.display()
                    );
                }
                if dir != target {
                    std::fs::copy(&src, target.join(&s.file))?;
                }
                shards.insert(s.index, s);
            }
        }
    }
    let config = config.context("no manifest.part-*.json found to merge")?;
    let manifest = Manifest::new(&config, shards.into_values().collect());
    write_json_atomic(&target.join(MANIFEST), &manifest)?;
    Ok(manifest)
}
