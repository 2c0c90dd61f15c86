//! `aap dataset generate|merge|splits|inspect|validate`.

use anyhow::{Context, Result};
use clap::Subcommand;
use dataset::config::DatasetConfig;
use dataset::generate::{generate_with_student, merge, GenerateOptions};
use dataset::splits::{write_splits, SceneFolders, SplitsConfig};
use render::sim::TaskKind;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum DatasetCmd {
    /// Render drifted trajectories into parquet shards (resumes if rerun).
    Generate {
        /// Default: the shipped assets/configs/dataset.toml.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Override one config field, `KEY=VALUE` with a dotted key
        /// (`behaviour.beta=0.5`, `camera.width=128`); checked like the file.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Override the config's episode count.
        #[arg(long)]
        episodes: Option<usize>,
        /// Override the config's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the config's scene folders (repeat for several), e.g. the
        /// houses of `aap scenes generate --count 200`.
        #[arg(long)]
        scenes: Vec<PathBuf>,
        /// This worker's slice of shards (for job arrays).
        #[arg(long, default_value_t = 0)]
        shard_index: usize,
        #[arg(long, default_value_t = 1)]
        num_shards: usize,
        /// DAgger: a policy checkpoint (e.g. `aap bc`'s) that acts in the
        /// episodes; the oracle still labels every step.
        #[arg(long)]
        student: Option<PathBuf>,
        /// With --student: the probability per step of the oracle's action
        /// instead of the student's (DAgger's β).
        #[arg(value_parser = crate::finite_f32, long)]
        beta: Option<f32>,
    },
    /// Join the part manifests of workers into DIR[0]/manifest.json.
    Merge { dirs: Vec<PathBuf> },
    /// Rows, episodes, action and drift histograms, bytes per frame.
    Inspect {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Checksums, schema, row counts, every frame decodes; names what fails.
    Validate {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Write the episode-spec files of every split.
    Splits {
        /// Holds the `train/`, `val/` and `test/` scene folders.
        #[arg(long, default_value = "assets/scenes")]
        scenes: PathBuf,
        /// The training scenes, in place of `SCENES/train`.
        #[arg(long)]
        train_scenes: Option<PathBuf>,
        /// The validation scenes, in place of `SCENES/val` (e.g. the 20 houses of
        /// `aap scenes generate --count 20 --seed 2`).
        #[arg(long)]
        val_scenes: Option<PathBuf>,
        /// The test scenes, in place of `SCENES/test`.
        #[arg(long)]
        test_scenes: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "pointnav")]
        task: TaskKind,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1000)]
        train_episodes: usize,
        #[arg(long, default_value_t = 100)]
        val_episodes: usize,
        /// Episodes in each test split.
        #[arg(long, default_value_t = 100)]
        test_episodes: usize,
    },
}

pub fn run(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::Generate {
            config,
            out,
            sets,
            episodes,
            seed,
            scenes,
            shard_index,
            num_shards,
            student,
            beta,
        } => {
            let path = config.unwrap_or_else(|| crate::assets_dir().join("configs/dataset.toml"));
            let mut cfg = DatasetConfig::load_with(&path, &sets)?;
            if let Some(n) = episodes {
                cfg.episodes = n;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            if !scenes.is_empty() {
                cfg.scenes = scenes;
            }
            if let Some(dir) = student {
                cfg.behaviour.student = Some(dir);
                cfg.behaviour.student_sha256 = None;
            }
            if let Some(b) = beta {
                cfg.behaviour.beta = b;
            }
            cfg.validate()
                .with_context(|| format!("{}: invalid dataset config", path.display()))?;
            let mut student = train::bc::student::PolicyStudent::for_dataset(&mut cfg)?;
            let opts = GenerateOptions {
                shard_index,
                num_shards,
                progress: true,
            };
            let m = generate_with_student(
                &cfg,
                &out,
                &opts,
                student
                    .as_mut()
                    .map(|s| s as &mut dyn dataset::behaviour::Student),
            )?;
            println!(
                "{} shards, {} episodes, {} rows, {:.1} MB -> {}",
                m.shards.len(),
                m.total_episodes,
                m.total_rows,
                m.total_bytes as f64 / 1e6,
                out.join(dataset::generate::manifest_name(&opts)).display()
            );
            Ok(())
        }
        DatasetCmd::Inspect { dir, json } => {
            let r = dataset::validate::inspect(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{}: {} shards, {} episodes, {} rows, {:.1} MB",
                    dir.display(),
                    r.shards,
                    r.episodes,
                    r.rows,
                    r.bytes as f64 / 1e6
                );
                println!(
                    "  {:.0} bytes per frame, {}x{} {:?}",
                    r.rgb_bytes_per_frame, r.frames.width, r.frames.height, r.frames.encoding
                );
                println!("  actions {:?}", r.action_histogram);
                println!(
                    "  {:.1}% of the actions are the oracle's",
                    100.0 * r.oracle_agreement
                );
                println!("  (--json for the drift histograms and the rest)");
            }
            Ok(())
        }
        DatasetCmd::Validate { dir, json } => {
            let r = dataset::validate::validate(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                for p in r.problems() {
                    println!("{p}");
                }
                println!(
                    "{}: {}",
                    dir.display(),
                    if r.ok() { "ok" } else { "FAILED" }
                );
            }
            if !r.ok() {
                anyhow::bail!("{}: {} problem(s)", dir.display(), r.problems().len());
            }
            Ok(())
        }
        DatasetCmd::Merge { dirs } => {
            let m = merge(&dirs)?;
            println!(
                "{} shards, {} episodes, complete: {}",
                m.shards.len(),
                m.total_episodes,
                m.is_complete()
            );
            Ok(())
        }
        DatasetCmd::Splits {
            scenes,
            train_scenes,
            val_scenes,
            test_scenes,
            out,
            task,
            seed,
            train_episodes,
            val_episodes,
            test_episodes,
        } => {
            let cfg = SplitsConfig {
                task,
                seed,
                train_episodes,
                val_episodes,
                test_episodes,
            };
            let under = SceneFolders::under(&scenes);
            let folders = SceneFolders {
                train: train_scenes.unwrap_or(under.train),
                val: val_scenes.unwrap_or(under.val),
                test: test_scenes.unwrap_or(under.test),
            };
            let s = write_splits(&folders, &out, &cfg)?;
            for split in &s.splits {
                println!(
                    "{:<22} {:>5} episodes  {}",
                    split.name,
                    split.episodes,
                    split.file.display()
                );
            }
            Ok(())
        }
    }
}
