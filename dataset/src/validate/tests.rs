//! Validate/inspect tests on synthetic datasets written by `reader::testutil`.

use super::*;
use crate::config::DatasetConfig;
use crate::manifest::Manifest;
use crate::reader::testutil::{self, LENS};
use crate::schema::FrameEncoding;

fn dataset(enc: FrameEncoding, depth: bool) -> (tempfile::TempDir, Manifest) {
    let dir = tempfile::tempdir().unwrap();
    let m = testutil::write_dataset(dir.path(), &testutil::config(enc, depth), &LENS);
    (dir, m)
}

fn problems(r: &ValidateReport) -> String {
    r.problems().join("\n")
}

#[test]
fn clean_datasets_are_ok() {
    for (enc, depth) in [(FrameEncoding::Png, true), (FrameEncoding::Raw, false)] {
        let (dir, m) = dataset(enc, depth);
        let r = validate(dir.path()).unwrap();
        assert!(r.ok(), "{}", problems(&r));
        assert!(r.complete);
        assert_eq!(r.shards.iter().map(|s| s.rows).sum::<u64>(), m.total_rows);
        assert_eq!(r.shards.iter().map(|s| s.episodes).sum::<u64>(), 6);
        serde_json::to_string(&r).unwrap();
    }
}

#[test]
fn a_corrupt_byte_fails_the_checksum_of_that_shard() {
    let (dir, _) = dataset(FrameEncoding::Png, false);
    let path = dir.path().join("shard-00001.parquet");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let r = validate(dir.path()).unwrap();
    assert!(!r.ok());
    let bad: Vec<&ShardReport> = r.shards.iter().filter(|s| !s.ok).collect();
    assert_eq!(bad.len(), 1, "{}", problems(&r));
    assert_eq!(bad[0].file, "shard-00001.parquet");
    assert!(
        bad[0]
            .errors
            .iter()
            .any(|i| i.message.starts_with("shard-00001.parquet: sha256")),
        "{}",
        problems(&r)
    );
}

/// Rewrites shard 0 with episode 0's rows changed by `edit`, keeping the manifest's checksum right.
fn rewrite_shard0(
    enc: FrameEncoding,
    depth: bool,
    edit: impl Fn(&mut Vec<crate::schema::StepRow>),
) -> (tempfile::TempDir, ValidateReport) {
    let (dir, mut m) = dataset(enc, depth);
    let cfg = testutil::config(enc, depth);
    let spec = cfg.frame_spec();
    let mut e0 = testutil::episode(&spec, 0, LENS[0]);
    edit(&mut e0);
    let e1 = testutil::episode(&spec, 1, LENS[1]);
    m.shards[0] = testutil::write_shard(dir.path(), &cfg, 0, &[e0, e1]);
    testutil::relist(dir.path(), &mut m, 0);
    let r = validate(dir.path()).unwrap();
    (dir, r)
}

#[test]
fn a_garbage_frame_names_shard_and_row() {
    let (_dir, r) = rewrite_shard0(FrameEncoding::Png, false, |e| {
        e[3].rgb = b"garbage, not a PNG".to_vec()
    });
    assert!(!r.ok());
    let s = &r.shards[0];
    assert_eq!(s.errors.len(), 1, "{}", problems(&r));
    assert_eq!(s.errors[0].row, Some(3));
    assert!(
        s.errors[0]
            .message
            .starts_with("shard-00000.parquet row 3: episode 0 step 3: rgb"),
        "{}",
        s.errors[0].message
    );
    assert!(r.shards[1..].iter().all(|s| s.ok));
}

#[test]
fn a_wrong_size_frame_and_bad_depth_are_found() {
    let (_dir, r) = rewrite_shard0(FrameEncoding::Png, true, |e| {
        let spec = FrameSpec {
            width: 4,
            ..testutil::config(FrameEncoding::Png, true).frame_spec()
        };
        e[5].rgb = testutil::png_rgb(&spec, &[9u8; 4 * 6 * 3]);
        e[7].depth = Some(e[7].rgb.clone());
    });
    let msgs = problems(&r);
    assert!(
        msgs.contains("shard-00000.parquet row 5: episode 0 step 5: rgb: rgb PNG is 4x6"),
        "{msgs}"
    );
    assert!(
        msgs.contains("shard-00000.parquet row 7: episode 0 step 7: depth"),
        "{msgs}"
    );
}

#[test]
fn broken_step_order_is_found() {
    let (_dir, r) = rewrite_shard0(FrameEncoding::Raw, false, |e| {
        e.remove(4);
    });
    let msgs = problems(&r);
    assert!(
        msgs.contains("shard-00000.parquet row 4: episode 0 step 5 follows step 3"),
        "{msgs}"
    );
    // The manifest entry was rewritten from the file, so counts agree: only the order fails.
    assert_eq!(r.shards[0].errors.len(), 1, "{msgs}");
}

#[test]
fn stray_files_are_reported() {
    let (dir, _) = dataset(FrameEncoding::Png, false);
    std::fs::write(dir.path().join("shard-00099.parquet.tmp"), b"partial").unwrap();
    std::fs::copy(
        dir.path().join("shard-00000.parquet"),
        dir.path().join("shard-00042.parquet"),
    )
    .unwrap();
    let r = validate(dir.path()).unwrap();
    assert!(!r.ok());
    assert!(r.shards.iter().all(|s| s.ok));
    assert_eq!(r.tmp_files, ["shard-00099.parquet.tmp"]);
    assert_eq!(r.unlisted_shards, ["shard-00042.parquet"]);
}

#[test]
fn truncated_and_missing_shards_are_named() {
    let (dir, _) = dataset(FrameEncoding::Png, false);
    let path = dir.path().join("shard-00002.parquet");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::remove_file(dir.path().join("shard-00001.parquet")).unwrap();
    let r = validate(dir.path()).unwrap();
    let msgs = problems(&r);
    assert!(
        msgs.contains("shard-00002.parquet: ") && msgs.contains("not a readable parquet file"),
        "{msgs}"
    );
    assert!(
        msgs.contains("shard-00001.parquet: listed in the manifest but missing"),
        "{msgs}"
    );
    assert!(r.shards[0].ok);
}

#[test]
fn manifest_totals_are_checked() {
    let (dir, mut m) = dataset(FrameEncoding::Png, false);
    m.total_rows += 1;
    render::atomic::write_json_atomic(&dir.path().join(crate::manifest::MANIFEST), &m).unwrap();
    let r = validate(dir.path()).unwrap();
    assert!(!r.ok());
    assert!(problems(&r).contains("total_rows"), "{}", problems(&r));
}

#[test]
fn inspect_summarises_without_decoding_frames() {
    // A garbage frame does not bother inspect: it never reads the rgb column.
    let (dir, r) = rewrite_shard0(FrameEncoding::Png, false, |e| {
        e[3].rgb = b"garbage".to_vec()
    });
    assert!(!r.ok());
    let i = inspect(dir.path()).unwrap();
    let rows: u64 = LENS.iter().map(|&l| l as u64).sum();
    assert_eq!((i.rows, i.episodes, i.shards), (rows, 6, 3));
    assert_eq!(i.action_histogram.len(), 16);
    assert_eq!(i.action_histogram.iter().sum::<u64>(), rows);
    assert!(i.action_histogram[4..].iter().all(|&n| n == 0));
    assert_eq!(i.drift_r.counts.len(), 10);
    assert_eq!(i.drift_r.edges.len(), 11);
    assert_eq!(i.drift_r.counts.iter().sum::<u64>(), 6);
    assert_eq!((i.drift_r.edges[0], i.drift_r.edges[10]), (-5.0, 0.0));
    assert_eq!((i.drift_r.counts[0], i.drift_r.counts[9]), (1, 1));
    assert_eq!(i.drift_m.counts.iter().sum::<u64>(), 6);
    assert_eq!(i.success_rate, 0.5);
    assert_eq!(i.mean_episode_len, rows as f64 / 6.0);
    assert_eq!((i.min_episode_len, i.max_episode_len), (3, 20));
    assert_eq!(i.scenes.get("scene_0"), Some(&3));
    assert_eq!(i.splits.get("train"), Some(&6));
    assert_eq!(i.tasks.get("pointnav"), Some(&6));
    assert!(i.rgb_bytes_per_frame > 0.0 && i.rgb_uncompressed_bytes_per_frame > 20.0);
    assert!(i.depth_bytes_per_frame.is_none());
    serde_json::to_string(&i).unwrap();
}

#[test]
fn free_space_out_of_range_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = DatasetConfig {
        free_space: true,
        ..testutil::config(FrameEncoding::Png, false)
    };
    let mut m = testutil::write_dataset(dir.path(), &cfg, &LENS);
    assert!(validate(dir.path()).unwrap().ok());
    let spec = cfg.frame_spec();
    let mut e0 = testutil::episode(&spec, 0, LENS[0]);
    e0[2].free_space.as_mut().unwrap()[1] = f32::NAN;
    e0[4].free_space.as_mut().unwrap()[0] = -0.5;
    let e1 = testutil::episode(&spec, 1, LENS[1]);
    m.shards[0] = testutil::write_shard(dir.path(), &cfg, 0, &[e0, e1]);
    testutil::relist(dir.path(), &mut m, 0);
    let r = validate(dir.path()).unwrap();
    let msgs = problems(&r);
    assert!(
        msgs.contains("shard-00000.parquet row 2: episode 0 step 2: free_space: NaN m"),
        "{msgs}"
    );
    assert!(
        msgs.contains("row 4: episode 0 step 4: free_space: -0.5 m is outside [0, 3]"),
        "{msgs}"
    );
    assert_eq!(r.shards[0].errors.len(), 2, "{msgs}");
}
