//! Interop: shards the generator writes are plain parquet that the tools
//! users already have read unmodified. pyarrow reads each shard (row count,
//! columns, schema metadata, the first frame's bytes) and DuckDB counts rows
//! over the folder; both must agree with the manifest and with
//! `DatasetReader`. Needs python3 with pyarrow and duckdb (`.ci/run`
//! installs them): without them the test fails rather than skipping.

use dataset::config::DatasetConfig;
use dataset::generate::{generate, GenerateOptions};
use dataset::reader::{decode_rgb, DatasetReader, WindowConfig};
use dataset::schema::{self, col};
use std::path::{Path, PathBuf};
use std::process::Command;

fn python(script: &str, args: &[&str]) -> String {
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("running python3");
    assert!(
        out.status.success(),
        "python3 failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn require_python_deps() {
    let ok = Command::new("python3")
        .args(["-c", "import pyarrow, duckdb"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "python3 with pyarrow and duckdb is needed for the interop test: run .ci/run (it pip-installs them), \
         or `pip install pyarrow duckdb`"
    );
}

const PYARROW: &str = r#"
import sys, pyarrow.parquet as pq
t = pq.read_table(sys.argv[1])
open(sys.argv[2], "wb").write(t.column("rgb")[0].as_py()["bytes"])
print(t.num_rows)
print(",".join(t.schema.names))
print(t.schema.metadata[b"aap.schema_version"].decode())
"#;

const DUCKDB: &str = r#"
import sys, duckdb
glob = sys.argv[1] + "/*.parquet"
print(duckdb.sql(f"select count(*) from '{glob}'").fetchall()[0][0])
print(duckdb.sql(f"select count(distinct episode_id) from '{glob}'").fetchall()[0][0])
"#;

fn generate_tiny(dir: &Path) -> dataset::manifest::Manifest {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = DatasetConfig {
        episodes: 4,
        episodes_per_shard: 2,
        scenes: vec![repo.join("assets/scenes/val")],
        max_steps: 20,
        ..Default::default()
    };
    generate(&cfg, dir, &GenerateOptions::default()).expect("generating the tiny dataset")
}

#[test]
fn pyarrow_and_duckdb_read_the_shards() {
    require_python_deps();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let m = generate_tiny(&dir);
    assert_eq!(m.shards.len(), 2);
    assert_eq!(m.total_episodes, 4);

    // Our own checks agree first.
    let v = dataset::validate::validate(&dir).unwrap();
    assert!(v.ok(), "{}", v.problems().join("\n"));

    // The first row of each shard as DatasetReader streams it.
    let reader = DatasetReader::open(&dir).unwrap();
    let spec = reader.frames();
    let mut firsts = Vec::new();
    let mut next_first = 0u64;
    let mut seen = 0u64;
    let mut shard_rows = m.shards.iter().map(|s| s.rows);
    for b in reader.batches(&[col::RGB]).unwrap() {
        let b = b.unwrap();
        let rgb = dataset::schema::png_values(b.column(0).as_ref()).expect("PNG frames");
        while next_first < seen + b.num_rows() as u64 {
            firsts.push(rgb.value((next_first - seen) as usize).to_vec());
            next_first += shard_rows.next().unwrap_or(u64::MAX / 2);
        }
        seen += b.num_rows() as u64;
    }
    assert_eq!(seen, m.total_rows);
    assert_eq!(firsts.len(), m.shards.len());

    let names: Vec<String> = schema::schema(&spec)
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    for (s, ours) in m.shards.iter().zip(&firsts) {
        let frame = tmp.path().join(format!("{}.row0.png", s.file));
        let out = python(
            PYARROW,
            &[dir.join(&s.file).to_str().unwrap(), frame.to_str().unwrap()],
        );
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(
            lines[0].parse::<u64>().unwrap(),
            s.rows,
            "{}: pyarrow row count",
            s.file
        );
        assert_eq!(lines[1], names.join(","), "{}: pyarrow columns", s.file);
        assert_eq!(
            lines[2],
            schema::SCHEMA_VERSION.to_string(),
            "{}: schema metadata",
            s.file
        );
        let theirs = std::fs::read(&frame).unwrap();
        assert_eq!(
            &theirs, ours,
            "{}: pyarrow's row-0 rgb bytes differ from DatasetReader's",
            s.file
        );
        // Decoded independently of the reader's PNG path.
        let img = image::load_from_memory(&theirs).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (spec.width, spec.height));
        assert_eq!(
            img.into_raw(),
            decode_rgb(&spec, ours).unwrap(),
            "{}: row-0 pixels",
            s.file
        );
    }

    let out = python(DUCKDB, &[dir.to_str().unwrap()]);
    let counts: Vec<u64> = out.lines().map(|l| l.trim().parse().unwrap()).collect();
    assert_eq!(
        counts,
        [m.total_rows, m.total_episodes],
        "duckdb: rows, episodes"
    );

    // The trainer's path works on generated data too.
    let cfg = WindowConfig {
        len: 4,
        batch: 2,
        seed: 1,
        shuffle_buffer: 2,
        decode_rgb: true,
        decode_depth: false,
        decode_semantic: false,
        read_free_space: false,
    };
    let n: usize = reader
        .windows(&cfg)
        .unwrap()
        .map(|w| w.unwrap().batch)
        .sum();
    assert!(n > 0, "no windows from {} rows", m.total_rows);
}
