//! Every saved fuzz input, replayed through the code its fuzz target runs
//! (`fuzz/src/lib.rs`): the seeds (`fuzz/seeds/<target>/`) and every
//! crash or hang a fuzzing run found, kept as a regression file under
//! `tests/fuzz/<target>/`. Each must return without a panic.

use std::path::Path;

fn replay(target: &str, run: fn(&[u8])) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    for dir in [
        root.join("fuzz/seeds").join(target),
        root.join("tests/fuzz").join(target),
    ] {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<_> = entries.map(|e| e.unwrap().path()).collect();
        files.sort();
        for f in files {
            let bytes = std::fs::read(&f).unwrap();
            let t0 = std::time::Instant::now();
            run(&bytes);
            assert!(
                t0.elapsed().as_secs() < 60,
                "{}: {:?}, a hang",
                f.display(),
                t0.elapsed()
            );
            n += 1;
        }
    }
    assert!(n > 0, "no saved inputs for {target}");
}

#[test]
fn gltf_load_inputs() {
    replay("gltf_load", aap_fuzz::gltf_load);
}

#[test]
fn episode_specs_inputs() {
    replay("episode_specs", aap_fuzz::episode_specs);
}

#[test]
fn config_toml_inputs() {
    replay("config_toml", aap_fuzz::config_toml);
}

#[test]
fn results_report_inputs() {
    replay("results_report", aap_fuzz::results_report);
}
