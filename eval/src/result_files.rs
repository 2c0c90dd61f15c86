//! The result files of an evaluation: `results.json`, and `results.csv`
//! and `results.md` rendered from it (the markdown with the pooled drift
//! groups). Files are written atomically (temporary name, fsync, rename).

use crate::failures::failures_markdown;
use crate::metrics::METRICS;
use crate::per_scene::per_scene_markdown;
use crate::pooled::{pooled, pooled_markdown};
use crate::results::{EvalResults, RESULTS_CSV, RESULTS_JSON, RESULTS_MD};
use anyhow::{Context, Result};
use render::atomic::write_atomic;
use std::path::Path;

impl EvalResults {
    /// Writes the three result files into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        render::atomic::write_json_atomic(&dir.join(RESULTS_JSON), self)?;
        write_atomic(&dir.join(RESULTS_CSV), self.csv().as_bytes())?;
        write_atomic(&dir.join(RESULTS_MD), self.markdown().as_bytes())
    }

    /// One row per split and checkpoint, then `mean` and `std` rows per split.
    pub fn csv(&self) -> String {
        let mut s = String::from("model,split,checkpoint,episodes");
        for (m, _) in METRICS {
            s.push(',');
            s.push_str(m);
        }
        s.push('\n');
        let cell = |v: Option<f64>| v.map(|v| format!("{v:.6}")).unwrap_or_default();
        for split in &self.splits {
            for (k, m) in split.per_checkpoint.iter().enumerate() {
                let ck = self
                    .checkpoints
                    .get(k)
                    .cloned()
                    .unwrap_or_else(|| self.model.clone());
                s.push_str(&format!(
                    "{},{},{},{}",
                    self.model,
                    split.name,
                    csv_field(&ck),
                    m.episodes
                ));
                for (name, _) in METRICS {
                    s.push(',');
                    s.push_str(&cell(m.get(name)));
                }
                s.push('\n');
            }
            let episodes = split.per_checkpoint[0].episodes;
            for (row, pick) in [("mean", 0), ("std", 1)] {
                s.push_str(&format!("{},{},{row},{episodes}", self.model, split.name));
                for (name, _) in METRICS {
                    s.push(',');
                    let v = split
                        .aggregate
                        .get(name)
                        .map(|a| if pick == 0 { a.mean } else { a.std });
                    s.push_str(&cell(v));
                }
                s.push('\n');
            }
        }
        s
    }

    /// A markdown table of mean ± std per split, then the splits pooled by
    /// drift range, then SR per scene (two scenes or more), then the
    /// embedding probe's decodability (models with action embeddings).
    pub fn markdown(&self) -> String {
        let who = match self.checkpoints.len() {
            0 => format!("Seed {}", self.seed),
            n => format!("{n} checkpoint(s), seed {}", self.seed),
        };
        let mut s = format!(
            "# Evaluation: {}\n\n{who}. {}. {}.\n\n| split | episodes |",
            self.model, self.std_note, self.soft_spl_note
        );
        for (_, title) in METRICS {
            s.push_str(&format!(" {title} |"));
        }
        s.push_str("\n|---|---|");
        for _ in METRICS {
            s.push_str("---|");
        }
        s.push('\n');
        for split in &self.splits {
            s.push_str(&format!(
                "| {} | {} |",
                split.name, split.per_checkpoint[0].episodes
            ));
            for (name, _) in METRICS {
                let v = split
                    .aggregate
                    .get(name)
                    .map(|a| a.show_metric(name))
                    .unwrap_or_else(|| "–".into());
                s.push_str(&format!(" {v} |"));
            }
            s.push('\n');
        }
        s.push('\n');
        s.push_str(&pooled_markdown(&pooled(self)));
        let failed = failures_markdown(self);
        if !failed.is_empty() {
            s.push('\n');
            s.push_str(&failed);
        }
        let scenes = per_scene_markdown(self);
        if !scenes.is_empty() {
            s.push('\n');
            s.push_str(&scenes);
        }
        if let Some(p) = &self.probe {
            s.push('\n');
            s.push_str(&p.markdown());
        }
        s
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
