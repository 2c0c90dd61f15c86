//! `aap report`: one self-contained HTML page (no network: plots inline as
//! SVG, maps and frames as base64 PNG) comparing the models of several
//! evaluation folders, one folder per model. Plots are also written as PNG
//! and SVG files under `out/plots/`.

use crate::examples::{base64, map_png, FrameStrips};
use crate::metrics::METRICS;
use crate::plots::{self, Plot, ScatterGroup, Series};
use crate::results::{EnvKind, EvalResults, SplitResult, Trajectory};
use anyhow::{bail, Context, Result};
use dataset::manifest::plain_file_name;
use render::atomic::write_atomic;
use render::tasks::SceneCache;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const REPORT_HTML: &str = "report.html";

/// What the report wrote.
#[derive(Debug, Serialize)]
pub struct ReportSummary {
    pub html: PathBuf,
    pub models: Vec<String>,
    pub plots: Vec<PathBuf>,
    pub sections: Vec<String>,
    /// Why frame strips are missing, if they are.
    pub frames_note: Option<String>,
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn img(png: &[u8], alt: &str, class: &str) -> String {
    format!(
        "<img class=\"{class}\" alt=\"{}\" src=\"data:image/png;base64,{}\">",
        esc(alt),
        base64(png)
    )
}

/// Labels: the model name, made unique with the folder name when needed.
fn labels(results: &[(PathBuf, EvalResults)]) -> Vec<String> {
    results
        .iter()
        .map(|(dir, r)| {
            let same = results.iter().filter(|(_, o)| o.model == r.model).count();
            if same > 1 {
                let d = dir
                    .file_name()
                    .map_or(String::new(), |d| d.to_string_lossy().into_owned());
                format!("{} ({d})", r.model)
            } else {
                r.model.clone()
            }
        })
        .collect()
}

struct Page {
    html: String,
    sections: Vec<String>,
    plots: Vec<PathBuf>,
    dir: PathBuf,
}

impl Page {
    fn section(&mut self, id: &str, title: &str) {
        self.sections.push(id.to_string());
        let _ = writeln!(self.html, "<section id=\"{id}\"><h2>{}</h2>", esc(title));
    }

    fn end(&mut self) {
        self.html.push_str("</section>\n");
    }

    fn plot(&mut self, name: &str, p: &Plot) -> Result<()> {
        let dir = self.dir.join("plots");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (ext, bytes) in [("png", p.png.as_slice()), ("svg", p.svg.as_bytes())] {
            // Names come from results files: never a path out of `plots/`.
            let f = dir.join(plain_file_name(&format!("{name}.{ext}"))?);
            write_atomic(&f, bytes)?;
            self.plots.push(f);
        }
        let _ = writeln!(self.html, "<figure class=\"plot\">{}</figure>", p.svg);
        Ok(())
    }
}

/// Splits named `prefix…` with a drift on `axis` ("m" or "r"): x values per split.
fn drift_splits<'a>(r: &'a EvalResults, prefix: &str, axis: char) -> Vec<(f64, &'a SplitResult)> {
    r.splits
        .iter()
        .filter(|s| s.name.starts_with(prefix) && s.disabled == 0)
        .filter_map(|s| {
            let x = if axis == 'm' { s.drift_m } else { s.drift_r }?;
            Some((x as f64, s))
        })
        .collect()
}

fn metric_table(results: &[(PathBuf, EvalResults)], labels: &[String], html: &mut String) {
    html.push_str("<table><tr><th>split</th><th>model</th><th>episodes</th>");
    for (_, title) in METRICS {
        let _ = write!(html, "<th>{}</th>", esc(title));
    }
    html.push_str("</tr>\n");
    let mut names: Vec<&str> = Vec::new();
    for (_, r) in results {
        for s in &r.splits {
            if !names.contains(&s.name.as_str()) {
                names.push(&s.name);
            }
        }
    }
    for name in names {
        for ((_, r), label) in results.iter().zip(labels) {
            let Some(s) = r.split(name) else { continue };
            let _ = write!(
                html,
                "<tr><td>{}</td><td>{}</td><td>{}</td>",
                esc(name),
                esc(label),
                s.per_checkpoint[0].episodes
            );
            for (m, _) in METRICS {
                let v = s
                    .aggregate
                    .get(m)
                    .map_or("–".to_string(), |a| a.show_metric(m));
                let _ = write!(html, "<td>{v}</td>");
            }
            html.push_str("</tr>\n");
        }
    }
    html.push_str("</table>\n");
}

/// The first nav split (in preference order) where every nav model kept a
/// path of one same episode; with that episode's paths per model.
fn common_examples(
    results: &[(PathBuf, EvalResults)],
    max: usize,
) -> Vec<(String, Vec<Option<&Trajectory>>)> {
    let nav: Vec<&EvalResults> = results
        .iter()
        .map(|(_, r)| r)
        .filter(|r| r.env == EnvKind::Nav)
        .collect();
    let Some(first) = nav.first() else {
        return Vec::new();
    };
    let preferred = [
        "test_disabled_right",
        "test_dr_+90",
        "test_dm_+0.2",
        "test_dr_+180",
    ];
    let mut names: Vec<&str> = preferred
        .iter()
        .copied()
        .filter(|p| first.split(p).is_some())
        .collect();
    for s in &first.splits {
        if !names.contains(&s.name.as_str()) {
            names.push(&s.name);
        }
    }
    let mut out = Vec::new();
    for name in names {
        let Some(s0) = first.split(name) else {
            continue;
        };
        let common = s0.trajectories.iter().map(|t| t.spec.id).find(|id| {
            nav.iter().all(|r| {
                r.split(name)
                    .is_some_and(|s| s.trajectories.iter().any(|t| t.spec.id == *id))
            })
        });
        let Some(id) = common else { continue };
        let per_model = results
            .iter()
            .map(|(_, r)| {
                r.split(name)
                    .and_then(|s| s.trajectories.iter().find(|t| t.spec.id == id))
            })
            .collect();
        out.push((name.to_string(), per_model));
        if out.len() >= max {
            break;
        }
    }
    out
}

/// Writes `out/report.html` (and plots) from evaluation folders.
pub fn report(eval_dirs: &[PathBuf], out: &Path) -> Result<ReportSummary> {
    if eval_dirs.is_empty() {
        bail!("no evaluation folders given");
    }
    let results: Vec<(PathBuf, EvalResults)> = eval_dirs
        .iter()
        .map(|d| Ok((d.clone(), EvalResults::load(d)?)))
        .collect::<Result<_>>()?;
    let labels = labels(&results);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut page = Page {
        html: String::new(),
        sections: Vec::new(),
        plots: Vec::new(),
        dir: out.to_path_buf(),
    };
    let _ = write!(
        page.html,
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>AAP evaluation report</title>\n\
         <style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto;color:#222}}\
         table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}\
         figure.plot{{display:inline-block;margin:4px}}figure.plot svg{{max-width:100%;height:auto}}\
         .map{{max-width:320px}}.strip{{height:96px;image-rendering:pixelated}}\
         .row{{display:flex;flex-wrap:wrap;gap:16px}}.card{{border:1px solid #ddd;padding:8px}}</style>\n\
         </head><body>\n<h1>Moving forward by moving backward: evaluation report</h1>\n"
    );
    // The first screen: what was run, who did best where.
    let summary = crate::summary::summary(&results, &labels, esc)?;
    page.section("summary", "Summary");
    page.html.push_str(&summary.html);
    page.plot("summary_sr", &summary.figure)?;
    page.end();
    page.html.push_str("<h2>Evaluations</h2>\n<ul>\n");
    for ((dir, r), label) in results.iter().zip(&labels) {
        let _ = writeln!(
            page.html,
            "<li><b>{}</b> ({}): {} checkpoint(s), {} split(s), from <code>{}</code></li>",
            esc(label),
            match r.env {
                EnvKind::Nav => "navigation",
                EnvKind::Particle => "particle",
            },
            r.checkpoints.len(),
            r.splits.len(),
            esc(&dir.display().to_string())
        );
    }
    let _ = write!(
        page.html,
        "</ul>\n<p>{}. {}.</p>\n",
        esc(&results[0].1.std_note),
        esc(&results[0].1.soft_spl_note)
    );

    // Metric-vs-drift figures, one line per model.
    let axes = [
        (
            "dm",
            "Unseen movement drift d_m",
            "test_dm_",
            'm',
            "d_m (m)",
        ),
        (
            "dr",
            "Unseen rotation drift d_r",
            "test_dr_",
            'r',
            "d_r (degrees)",
        ),
        (
            "particle",
            "Particle environment: rotation drift",
            "particle_dr_",
            'r',
            "d_r (degrees)",
        ),
    ];
    for (id, title, prefix, axis, x_label) in axes {
        let metrics: &[(&str, &str)] = if id == "particle" {
            &[("sr", "SR")]
        } else {
            &[
                ("sr", "SR"),
                ("spl", "SPL"),
                ("soft_spl", "soft-SPL (clamped)"),
            ]
        };
        let mut figures = Vec::new();
        for (metric, name) in metrics {
            let series: Vec<Series> = results
                .iter()
                .zip(&labels)
                .filter_map(|((_, r), label)| {
                    let points: Vec<(f64, f64, f64)> = drift_splits(r, prefix, axis)
                        .into_iter()
                        .filter_map(|(x, s)| {
                            let a = s.aggregate.get(metric)?;
                            Some((x, a.mean * 100.0, a.std * 100.0))
                        })
                        .collect();
                    (!points.is_empty()).then(|| Series {
                        label: label.clone(),
                        points,
                    })
                })
                .collect();
            // A line needs two drifts; single values are in the summary's
            // table and bars.
            if series.iter().any(|s| s.points.len() >= 2) {
                let p = plots::line_chart(
                    &format!("{name} vs {}", x_label.split(' ').next().unwrap_or("")),
                    x_label,
                    &format!("{name} %"),
                    &series,
                    Some((0.0, 100.0)),
                )?;
                figures.push((format!("{metric}_vs_{id}"), p));
            }
        }
        if !figures.is_empty() {
            page.section(id, title);
            for (name, p) in &figures {
                page.plot(name, p)?;
            }
            page.end();
        }
    }

    // Disabled actions: SR, ADR, DAU per model and split.
    let disabled: Vec<String> = {
        let mut v: Vec<String> = Vec::new();
        for (_, r) in &results {
            for s in r.splits.iter().filter(|s| s.disabled != 0) {
                if !v.contains(&s.name) {
                    v.push(s.name.clone());
                }
            }
        }
        v
    };
    if !disabled.is_empty() {
        page.section("disabled", "Disabled actions");
        page.html.push_str("<table><tr><th>model</th>");
        for name in &disabled {
            let _ = write!(
                page.html,
                "<th>{0} SR %</th><th>{0} ADR %</th><th>{0} DAU</th>",
                esc(name)
            );
        }
        page.html.push_str("</tr>\n");
        for ((_, r), label) in results.iter().zip(&labels) {
            let _ = write!(page.html, "<tr><td>{}</td>", esc(label));
            for name in &disabled {
                for m in ["sr", "adr", "dau"] {
                    let v = r
                        .split(name)
                        .and_then(|s| s.aggregate.get(m))
                        .map_or("–".into(), |a| a.show_metric(m));
                    let _ = write!(page.html, "<td>{v}</td>");
                }
            }
            page.html.push_str("</tr>\n");
        }
        page.html.push_str(
            "</table>\n<p>ADR: share of episodes in which no disabled action is used more than \
             once. DAU: uses of disabled actions per episode.</p>\n",
        );
        page.end();
    }

    page.section("splits", "All splits");
    metric_table(&results, &labels, &mut page.html);
    page.end();

    let frames_note = examples_section(&mut page, &results, &labels)?;
    probe_section(&mut page, &results, &labels)?;

    page.html.push_str("</body></html>\n");
    let html = out.join(REPORT_HTML);
    write_atomic(&html, page.html.as_bytes())?;
    Ok(ReportSummary {
        html,
        models: labels,
        plots: page.plots,
        sections: page.sections,
        frames_note,
    })
}

/// Frames in an example's GIF (evenly spaced along the episode).
const GIF_FRAMES: usize = 32;

fn examples_section(
    page: &mut Page,
    results: &[(PathBuf, EvalResults)],
    labels: &[String],
) -> Result<Option<String>> {
    let examples = common_examples(results, 2);
    if examples.is_empty() {
        return Ok(None);
    }
    page.section("examples", "Qualitative examples");
    page.html.push_str(
        "<p>Each model's path on the same episode (blue; green start, red goal), and frames \
         along it.</p>\n",
    );
    let scenes = SceneCache::default();
    let mut strips = match FrameStrips::new() {
        Ok(s) => Some(s),
        Err(e) => {
            log::warn!("report: no frames rendered: {e:#}");
            None
        }
    };
    let mut note = strips
        .is_none()
        .then(|| "no GPU adapter: frames not rendered".to_string());
    let maps = page.dir.join("maps");
    std::fs::create_dir_all(&maps).with_context(|| format!("creating {}", maps.display()))?;
    for (split, per_model) in &examples {
        let id = per_model.iter().flatten().next().map_or(0, |t| t.spec.id);
        let _ = write!(
            page.html,
            "<h3>{} — episode {id}</h3>\n<div class=\"row\">\n",
            esc(split)
        );
        for (k, t) in per_model.iter().enumerate() {
            let Some(t) = t else { continue };
            let r = &results[k].1;
            let task = r.task.clone().unwrap_or_default();
            // Split names come from results.json: never a path out of `maps/`.
            let file = maps.join(plain_file_name(&format!(
                "{}_{}_{k}.png",
                split, t.spec.id
            ))?);
            let png = map_png(&scenes, &task, t, &file)?;
            let _ = write!(
                page.html,
                "<div class=\"card\"><b>{}</b> — {} in {} steps<br>{}",
                esc(&labels[k]),
                if t.success { "success" } else { "failure" },
                t.actions.len(),
                img(&png, &format!("map of {}", labels[k]), "map")
            );
            if let (Some(s), Some(camera)) = (strips.as_mut(), r.camera.as_ref()) {
                let episode = crate::examples::Episode {
                    scenes: &scenes,
                    task: &task,
                    camera,
                    t,
                };
                match s.strip(&episode, 6) {
                    Ok(strip) => {
                        let png = plots::encode_png(&strip)?;
                        let f = maps.join(plain_file_name(&format!(
                            "{}_{}_{k}_frames.png",
                            split, t.spec.id
                        ))?);
                        write_atomic(&f, &png)?;
                        let _ = write!(page.html, "<br>{}", img(&png, "frames", "strip"));
                    }
                    Err(e) => note = Some(format!("frames not rendered: {e:#}")),
                }
                match s.gif(&episode, GIF_FRAMES) {
                    Ok(gif) => {
                        let name = format!("{}_{}_{k}.gif", split, t.spec.id);
                        write_atomic(&maps.join(plain_file_name(&name)?), &gif)?;
                        // Linked, not inlined: the page stays small.
                        let _ = write!(
                            page.html,
                            "<br><a href=\"maps/{0}\">the episode as a GIF</a>",
                            esc(&name)
                        );
                    }
                    Err(e) => note = Some(format!("episode GIF not written: {e:#}")),
                }
            }
            page.html.push_str("</div>\n");
        }
        page.html.push_str("</div>\n");
    }
    if let Some(n) = &note {
        let _ = writeln!(page.html, "<p><i>{}</i></p>", esc(n));
    }
    page.end();
    Ok(note)
}

fn probe_section(
    page: &mut Page,
    results: &[(PathBuf, EvalResults)],
    labels: &[String],
) -> Result<()> {
    let with: Vec<usize> = (0..results.len())
        .filter(|&k| results[k].1.probe.is_some())
        .collect();
    if with.is_empty() {
        return Ok(());
    }
    page.section("probe", "Action-embedding probe");
    page.html.push_str(
        "<p>Action embeddings at one step of eval episodes, projected by PCA (per model and \
         action kind) and coloured by the action's true effect under that episode's drift. \
         Embeddings that encode action impact group by colour, not by nominal action.</p>\n",
    );
    for k in with {
        let probe = results[k].1.probe.as_ref().expect("filtered");
        for g in &probe.groups {
            let cyclic = g.name != "move";
            let (lo, hi) = g
                .points
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                    (a.min(p.effective as f64), b.max(p.effective as f64))
                });
            // Bins: 30° for angles, 0.05 m for movement.
            let width = if cyclic { 30.0 } else { 0.05 };
            let mut bins: Vec<(i64, ScatterGroup)> = Vec::new();
            for p in &g.points {
                let b = (p.effective as f64 / width).round() as i64;
                let pos = match bins.iter().position(|(x, _)| *x == b) {
                    Some(i) => i,
                    None => {
                        let v = b as f64 * width;
                        let t = if cyclic {
                            (v + 180.0) / 360.0
                        } else {
                            (v - lo) / (hi - lo).max(1e-9)
                        };
                        bins.push((
                            b,
                            ScatterGroup {
                                label: if cyclic {
                                    format!("{v:+.0}°")
                                } else {
                                    format!("{v:.2} m")
                                },
                                colour: plots::ramp(t, cyclic),
                                points: Vec::new(),
                            },
                        ));
                        bins.len() - 1
                    }
                };
                bins[pos].1.points.push((p.x as f64, p.y as f64));
            }
            bins.sort_by_key(|(b, _)| *b);
            let groups: Vec<ScatterGroup> = bins.into_iter().map(|(_, g)| g).collect();
            let title = format!(
                "{}: {} actions at step {} (PC1 {:.0}%, PC2 {:.0}%)",
                labels[k],
                g.name,
                probe.step,
                g.explained[0] * 100.0,
                g.explained[1] * 100.0
            );
            let p = plots::scatter(&title, &groups)?;
            let safe: String = labels[k]
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
                .collect();
            page.plot(&format!("probe_{safe}_{}", g.name), &p)?;
            let _ = writeln!(page.html, "<p>Colour: {}.</p>", esc(&g.quantity));
            if let Some(d) = &g.decodability {
                let _ = writeln!(
                    page.html,
                    "<p>Decodability of the effect over the {} actions already taken ({} episodes, \
                     cross-validated ridge): R² {:.2} from the embedding, {:.2} from the nominal \
                     action alone.</p>",
                    d.points, d.episodes, d.r2_embedding, d.r2_action
                );
            }
            if let Some(d) = &g.decodability_realized {
                let _ = writeln!(
                    page.html,
                    "<p>Of what each did the last time it was used (collisions and noise \
                     included): R² {:.2} from the embedding, {:.2} from the action.</p>",
                    d.r2_embedding, d.r2_action
                );
            }
        }
    }
    page.end();
    Ok(())
}
