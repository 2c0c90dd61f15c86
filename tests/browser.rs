//! The HTML report in a real browser: headless Chromium opens it from disk
//! and a probe script reports what loaded. The page must need no network,
//! every image must decode, and the summary must be there. The screenshot
//! is kept in the test's target folder (`CARGO_TARGET_TMPDIR`).
//!
//! Chromium is installed by `.ci/run`, which sets `AAP_REQUIRE_BROWSER=1`:
//! there a missing browser fails the test; elsewhere it is skipped, saying so.

mod common;

use common::{ok, s};
use std::path::{Path, PathBuf};
use std::process::Command;

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|b| {
            let out = Command::new("sh")
                .args(["-c", &format!("command -v {b}")])
                .output()
                .ok()?;
            let p = String::from_utf8_lossy(&out.stdout).trim().to_string();
            (out.status.success() && !p.is_empty()).then(|| PathBuf::from(p))
        })
}

/// Runs at the page's load event (inserted before `</body>`): what the
/// page fetched that is not inline, and whether each image decoded.
const PROBE: &str = r#"<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  // After `load` every image has loaded or failed; a failed one (bad
  // data, a missing file) has no natural size.
  const decoded = imgs.map(i => i.complete && i.naturalWidth > 0);
  const fetched = performance.getEntriesByType('resource').map(e => e.name)
    .filter(n => !n.startsWith('data:'));
  const pre = document.createElement('pre');
  pre.id = 'aap-probe';
  // The markers are split so the script's own text never matches them.
  pre.textContent = 'AAP-' + 'PROBE ' + JSON.stringify({
    images: imgs.length,
    undecoded: decoded.filter(d => !d).length,
    fetched,
    summary_rows: document.querySelectorAll('#summary table tr').length,
    svgs: document.querySelectorAll('svg').length,
  }) + ' E' + 'ND';
  document.body.appendChild(pre);
});
</script>
</body>"#;

fn browser(bin: &Path, args: &[&str]) -> std::process::Output {
    Command::new(bin)
        .args([
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            // Any host name fails to resolve: a network fetch cannot succeed.
            "--host-resolver-rules=MAP * ~NOTFOUND",
            "--virtual-time-budget=10000",
        ])
        .args(args)
        .output()
        .expect("running chromium")
}

#[test]
fn report_loads_offline_in_chromium_with_every_image_and_the_summary() {
    let Some(bin) = chromium() else {
        assert!(
            std::env::var("AAP_REQUIRE_BROWSER").is_err(),
            "AAP_REQUIRE_BROWSER is set but no chromium is installed"
        );
        eprintln!("skipped: no chromium (.ci/run installs it)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| s(&dir.path().join(p));
    ok(&[
        "dataset",
        "splits",
        "--out",
        &d("splits"),
        "--train-episodes",
        "1",
        "--val-episodes",
        "1",
        "--test-episodes",
        "3",
    ]);
    let tiny = train::models::ModelConfig::tiny(64, 64);
    eval::bench::write_untrained(&dir.path().join("aap"), "aap", &tiny, 1).unwrap();
    let (ck, sp) = (d("aap"), d("splits"));
    let (ea, eo) = (d("eval_aap"), d("eval_oracle"));
    let splits = ["--split", "test_dr_+90", "--split", "test_disabled_right"];
    for who in [["--checkpoint", &ck], ["--agent", "oracle"]] {
        let out = if who[0] == "--agent" { &eo } else { &ea };
        let mut a = vec!["eval"];
        a.extend(who);
        a.extend(["--splits", &sp, "--out", out]);
        a.extend(splits);
        ok(&a);
    }
    ok(&[
        "report",
        &d("eval_aap"),
        &d("eval_oracle"),
        "--out",
        &d("report"),
    ]);
    let html = std::fs::read_to_string(dir.path().join("report/report.html")).unwrap();
    assert!(html.contains("</body>"));
    // One d_r per model: its values are in the summary, not on an empty line plot.
    assert!(
        !html.contains("<section id=\"dr\">"),
        "a line plot of single points"
    );
    let probed = dir.path().join("report/probed.html");
    std::fs::write(&probed, html.replacen("</body>", PROBE, 1)).unwrap();
    let url = format!("file://{}", probed.display());

    let out = browser(&bin, &["--dump-dom", &url]);
    let dom = String::from_utf8_lossy(&out.stdout);
    let json = dom
        .split("AAP-PROBE ")
        .nth(1)
        .and_then(|t| t.split(" END").next())
        .unwrap_or_else(|| {
            panic!(
                "the probe did not run: {}",
                String::from_utf8_lossy(&out.stderr)
            )
        });
    let p: serde_json::Value = serde_json::from_str(json).unwrap();
    assert_eq!(p["fetched"], serde_json::json!([]), "the page fetched: {p}");
    // Maps and frame strips per model, all decoded.
    assert!(p["images"].as_u64().unwrap() >= 4, "{p}");
    assert_eq!(p["undecoded"], 0, "{p}");
    // The header row and one per split.
    assert_eq!(p["summary_rows"], 3, "{p}");
    assert!(p["svgs"].as_u64().unwrap() >= 2, "{p}");

    let shot = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("report_screenshot.png");
    let _ = std::fs::remove_file(&shot);
    let out = browser(
        &bin,
        &[
            &format!("--screenshot={}", shot.display()),
            "--window-size=1280,1600",
            &url,
        ],
    );
    let img = image::open(&shot).unwrap_or_else(|e| {
        panic!(
            "no screenshot {}: {e}; {}",
            shot.display(),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    // Not a blank page: the summary's text and bars put colour down.
    let rgb = img.to_rgb8();
    let inked = rgb.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    assert!(
        inked > 10_000,
        "{inked} non-white pixels in {}",
        shot.display()
    );
}
