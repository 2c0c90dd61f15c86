//! The report's first screen: SR (and SPL) per split and model with the
//! best learned model bolded, the same SR as one grouped-bar figure, and one
//! sentence saying what was run.

use crate::plots::{self, BarSeries, Plot};
use crate::results::EvalResults;
use anyhow::Result;
use std::fmt::Write as _;
use std::path::PathBuf;

/// The summary's HTML (table and sentence) and its figure.
pub struct Summary {
    pub html: String,
    pub figure: Plot,
}

/// Split names in order of first appearance across the results.
fn split_names(results: &[(PathBuf, EvalResults)]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for (_, r) in results {
        for s in &r.splits {
            if !names.contains(&s.name) {
                names.push(s.name.clone());
            }
        }
    }
    names
}

/// A scripted agent (oracle, random) is a reference row, never "best".
fn learned(r: &EvalResults) -> bool {
    !r.checkpoints.is_empty()
}

pub fn summary(
    results: &[(PathBuf, EvalResults)],
    labels: &[String],
    esc: impl Fn(&str) -> String,
) -> Result<Summary> {
    let names = split_names(results);
    let mut html = String::new();
    let mut episodes: Vec<usize> = results
        .iter()
        .flat_map(|(_, r)| r.splits.iter().map(|s| s.per_checkpoint[0].episodes))
        .collect();
    episodes.sort();
    episodes.dedup();
    let eps = match (episodes.first(), episodes.last()) {
        (Some(a), Some(b)) if a != b => format!("{a}–{b}"),
        (Some(a), _) => a.to_string(),
        _ => "no".into(),
    };
    let who: Vec<String> = results
        .iter()
        .zip(labels)
        .map(|((_, r), l)| match r.checkpoints.len() {
            0 => format!("{} (scripted)", esc(l)),
            1 => esc(l),
            n => format!("{} ({n} checkpoints, mean ± std)", esc(l)),
        })
        .collect();
    let _ = writeln!(
        html,
        "<p>{} evaluated on {} split(s), {eps} episodes a split; a cell is SR % (SPL %). \
         Bold: the best learned model on that split (the oracle is a reference, not a contender).</p>",
        who.join(", "),
        names.len()
    );
    html.push_str("<table><tr><th>split</th>");
    for l in labels {
        let _ = write!(html, "<th>{}</th>", esc(l));
    }
    html.push_str("</tr>\n");
    for name in &names {
        let best = results
            .iter()
            .filter(|(_, r)| learned(r))
            .filter_map(|(_, r)| r.split(name).map(|s| s.aggregate.sr.mean))
            .fold(f64::NEG_INFINITY, f64::max);
        let _ = write!(html, "<tr><td>{}</td>", esc(name));
        for (_, r) in results {
            let Some(s) = r.split(name) else {
                html.push_str("<td>–</td>");
                continue;
            };
            let a = &s.aggregate;
            let spl = a.spl.as_ref().map_or("–".into(), |m| m.show_metric("spl"));
            let cell = format!("{} ({spl})", a.sr.show_metric("sr"));
            if learned(r) && a.sr.mean == best {
                let _ = write!(html, "<td><b>{cell}</b></td>");
            } else {
                let _ = write!(html, "<td>{cell}</td>");
            }
        }
        html.push_str("</tr>\n");
    }
    html.push_str("</table>\n");
    let series: Vec<BarSeries> = results
        .iter()
        .zip(labels)
        .map(|((_, r), l)| BarSeries {
            label: l.clone(),
            values: names
                .iter()
                .map(|n| {
                    r.split(n)
                        .map(|s| (100.0 * s.aggregate.sr.mean, 100.0 * s.aggregate.sr.std))
                })
                .collect(),
        })
        .collect();
    let cats: Vec<String> = names
        .iter()
        .map(|n| n.strip_prefix("test_").unwrap_or(n).to_string())
        .collect();
    let figure = plots::bar_chart("SR per split", "SR %", &cats, &series, (0.0, 100.0))?;
    Ok(Summary { html, figure })
}
