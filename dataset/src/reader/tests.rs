//! Reader tests on synthetic datasets written by `testutil`.

use super::testutil::{self, LENS};
use super::*;
use crate::manifest;
use crate::schema::col;
use arrow_array::cast::AsArray;
use arrow_array::types::{UInt32Type, UInt64Type};
use std::collections::BTreeMap;

fn dataset(enc: FrameEncoding) -> (tempfile::TempDir, Manifest) {
    let dir = tempfile::tempdir().unwrap();
    let m = testutil::write_dataset(dir.path(), &testutil::config(enc, false), &LENS);
    (dir, m)
}

fn err_text<T>(r: Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

/// Collects every batch, returning the first error as text.
fn drain(r: &DatasetReader, cols: &[&str]) -> Result<u64> {
    let mut n = 0;
    for b in r.batches(cols)? {
        n += b?.num_rows() as u64;
    }
    Ok(n)
}

#[test]
fn projection_returns_only_the_asked_columns_in_order() {
    let (dir, m) = dataset(FrameEncoding::Png);
    let r = DatasetReader::open(dir.path()).unwrap();
    assert_eq!(r.manifest(), &m);
    let mut rows = 0;
    let mut last = None;
    for b in r.batches(&[col::STEP, col::EPISODE]).unwrap() {
        let b = b.unwrap();
        let schema = b.schema();
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(names, [col::STEP, col::EPISODE]);
        let (steps, eps) = (
            b.column(0).as_primitive::<UInt32Type>(),
            b.column(1).as_primitive::<UInt64Type>(),
        );
        for i in 0..b.num_rows() {
            // Rows come in manifest order: episode then step.
            let key = (eps.value(i), steps.value(i));
            assert!(last.is_none_or(|l| l < key), "{last:?} then {key:?}");
            last = Some(key);
        }
        rows += b.num_rows() as u64;
    }
    assert_eq!(rows, m.total_rows);
    assert_eq!(rows, LENS.iter().map(|&l| l as u64).sum::<u64>());
    // Row groups of 7 rows: batches stay within one row group's size.
    assert!(r
        .batches(&[col::RGB])
        .unwrap()
        .all(|b| b.unwrap().num_rows() <= 7));
}

#[test]
fn unknown_column_is_named() {
    let (dir, _) = dataset(FrameEncoding::Png);
    let r = DatasetReader::open(dir.path()).unwrap();
    let e = err_text(r.batches(&[col::STEP, "stepz"]));
    assert!(e.contains("\"stepz\""), "{e}");
}

fn all_windows(r: &DatasetReader, cfg: &WindowConfig) -> Vec<WindowBatch> {
    r.windows(cfg).unwrap().collect::<Result<Vec<_>>>().unwrap()
}

fn check_windows(enc: FrameEncoding) {
    let (dir, m) = dataset(enc);
    let r = DatasetReader::open(dir.path()).unwrap();
    let cfg = WindowConfig {
        len: 4,
        batch: 3,
        seed: 7,
        shuffle_buffer: 2,
        decode_rgb: true,
        decode_depth: false,
        decode_semantic: false,
        read_free_space: false,
    };
    let spec = m.frames;
    let fb = (spec.width * spec.height * 3) as usize;
    let mut per_episode: BTreeMap<u64, Vec<u32>> = BTreeMap::new();
    let batches = all_windows(&r, &cfg);
    for (k, wb) in batches.iter().enumerate() {
        assert!(
            wb.batch == cfg.batch || k + 1 == batches.len(),
            "only the last batch may be short"
        );
        let rgb = wb.rgb.as_ref().unwrap();
        assert_eq!(rgb.len(), wb.batch * cfg.len * fb);
        for w in 0..wb.batch {
            let (id, s) = (wb.episode_id[w], wb.start[w]);
            per_episode.entry(id).or_default().push(s);
            assert_eq!(wb.drift_r[w], -(id as f32));
            assert_eq!(wb.target[w], (id % 3 == 1).then_some(id as u8 + 2));
            for t in 0..cfg.len {
                let i = w * cfg.len + t;
                let step = s + t as u32;
                // testutil stores (episode, step) in delta: same episode, consecutive steps.
                assert_eq!(wb.delta[i], [id as f32, step as f32, 0.5]);
                assert_eq!(wb.actions[i], ((id as u32 + step) % 4) as u8);
                assert_eq!(wb.reward[i], -0.01);
                assert_eq!(wb.oracle_actions[i], ((id as u32 + 2 * step) % 5) as u8);
                assert_eq!(wb.done[i], step + 1 == LENS[id as usize]);
                assert_eq!(
                    &rgb[i * fb..(i + 1) * fb],
                    testutil::pixels(&spec, id, step).as_slice()
                );
            }
        }
    }
    // Every episode gives floor(T / len) non-overlapping windows inside it.
    for (id, &t) in LENS.iter().enumerate() {
        let mut starts = per_episode.remove(&(id as u64)).unwrap_or_default();
        starts.sort();
        assert_eq!(starts.len(), t as usize / cfg.len, "episode {id}");
        assert!(starts.windows(2).all(|p| p[1] - p[0] >= cfg.len as u32));
        assert!(starts
            .last()
            .is_none_or(|&s| s as usize + cfg.len <= t as usize));
    }
}

#[test]
fn windows_are_episode_contiguous_png() {
    check_windows(FrameEncoding::Png);
}

#[test]
fn windows_are_episode_contiguous_raw() {
    check_windows(FrameEncoding::Raw);
}

/// Depth rides along with the frames: metres, each step's own depth frame.
#[test]
fn windows_decode_depth_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let m = testutil::write_dataset(
        dir.path(),
        &testutil::config(FrameEncoding::Png, true),
        &LENS,
    );
    let r = DatasetReader::open(dir.path()).unwrap();
    let cfg = WindowConfig {
        len: 3,
        batch: 2,
        seed: 1,
        shuffle_buffer: 2,
        decode_rgb: true,
        decode_depth: true,
        decode_semantic: false,
        read_free_space: false,
    };
    let px = (m.frames.width * m.frames.height) as usize;
    let mut seen = 0;
    for wb in all_windows(&r, &cfg) {
        let depth = wb.depth.as_ref().unwrap();
        assert_eq!(depth.len(), wb.batch * cfg.len * px);
        for w in 0..wb.batch {
            for t in 0..cfg.len {
                let step = wb.start[w] + t as u32;
                let frame = &depth[(w * cfg.len + t) * px..][..px];
                // testutil writes pixel i of step s as i + 100 s millimetres.
                for (i, d) in frame.iter().enumerate() {
                    assert_eq!(*d, (i as u32 + step * 100) as f32 / 1000.0);
                }
                seen += 1;
            }
        }
    }
    assert!(seen > 0);
    // A dataset without depth says so instead of yielding empty frames.
    let (plain, _) = dataset(FrameEncoding::Png);
    let e = err_text(DatasetReader::open(plain.path()).unwrap().windows(&cfg));
    assert!(e.contains("stores none"), "{e}");
}

#[test]
fn windows_are_deterministic_per_seed() {
    let (dir, _) = dataset(FrameEncoding::Png);
    let r = DatasetReader::open(dir.path()).unwrap();
    let cfg = |seed| WindowConfig {
        len: 3,
        batch: 2,
        seed,
        shuffle_buffer: 3,
        decode_rgb: false,
        decode_depth: false,
        decode_semantic: false,
        read_free_space: false,
    };
    let a = all_windows(&r, &cfg(1));
    assert_eq!(a, all_windows(&r, &cfg(1)));
    assert!(a.iter().all(|w| w.rgb.is_none()));
    let key = |v: &[WindowBatch]| {
        v.iter()
            .flat_map(|w| w.episode_id.iter().zip(&w.start).map(|(&e, &s)| (e, s)))
            .collect::<Vec<_>>()
    };
    let differ = (2..6)
        .filter(|&s| key(&all_windows(&r, &cfg(s))) != key(&a))
        .count();
    assert!(
        differ >= 3,
        "only {differ} of 4 other seeds changed the windows"
    );
}

#[test]
fn truncated_shard_is_named() {
    let (dir, mut m) = dataset(FrameEncoding::Png);
    let path = dir.path().join("shard-00001.parquet");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = err_text(DatasetReader::open(dir.path()));
    assert!(
        e.contains("shard-00001.parquet") && e.contains("truncated"),
        "{e}"
    );
    // Even with a manifest that agrees with the damage, the footer check names it.
    testutil::relist(dir.path(), &mut m, 1);
    let r = DatasetReader::open(dir.path()).unwrap();
    let e = err_text(drain(&r, &[col::STEP]));
    assert!(e.contains("shard-00001.parquet"), "{e}");
}

#[test]
fn flipped_bytes_are_named() {
    let (dir, mut m) = dataset(FrameEncoding::Png);
    let path = dir.path().join("shard-00002.parquet");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&path, &bytes).unwrap();
    let r = DatasetReader::open(dir.path()).unwrap();
    let e = err_text(drain(&r, &[col::STEP, col::RGB]));
    assert!(
        e.contains("shard-00002.parquet") && e.contains("sha256"),
        "{e}"
    );
    // Without checksums: an error naming the shard or data, never a panic.
    if let Err(e) = drain(&r.clone().with_checksums(false), &[col::STEP, col::RGB]) {
        assert!(format!("{e:#}").contains("shard-00002.parquet"), "{e:#}");
    }
    // A damaged footer is caught without checksums.
    let n = bytes.len();
    bytes[n - 6] ^= 0xff;
    std::fs::write(&path, &bytes).unwrap();
    testutil::relist(dir.path(), &mut m, 2);
    let r = DatasetReader::open(dir.path())
        .unwrap()
        .with_checksums(false);
    let e = err_text(drain(&r, &[col::STEP]));
    assert!(e.contains("shard-00002.parquet"), "{e}");
}

#[test]
fn row_count_and_schema_must_match_the_manifest() {
    let (dir, mut m) = dataset(FrameEncoding::Png);
    m.shards[1].rows += 1;
    render::atomic::write_json_atomic(&dir.path().join(manifest::MANIFEST), &m).unwrap();
    let e = err_text(drain(
        &DatasetReader::open(dir.path()).unwrap(),
        &[col::STEP],
    ));
    assert!(
        e.contains("shard-00001.parquet") && e.contains("rows"),
        "{e}"
    );

    m.shards[1].rows -= 1;
    m.frames.width += 1;
    render::atomic::write_json_atomic(&dir.path().join(manifest::MANIFEST), &m).unwrap();
    let e = err_text(drain(
        &DatasetReader::open(dir.path()).unwrap(),
        &[col::STEP],
    ));
    assert!(
        e.contains("shard-00000.parquet") && e.contains("aap.frames"),
        "{e}"
    );
}

#[test]
fn missing_shard_is_named() {
    let (dir, _) = dataset(FrameEncoding::Raw);
    std::fs::remove_file(dir.path().join("shard-00000.parquet")).unwrap();
    let e = err_text(DatasetReader::open(dir.path()));
    assert!(
        e.contains("shard-00000.parquet") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn depth_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let m = testutil::write_dataset(
        dir.path(),
        &testutil::config(FrameEncoding::Png, true),
        &[3],
    );
    let r = DatasetReader::open(dir.path()).unwrap();
    let b = r.batches(&[col::DEPTH]).unwrap().next().unwrap().unwrap();
    let d = decode_depth(
        &m.frames,
        crate::schema::png_values(b.column(0).as_ref())
            .unwrap()
            .value(2),
    )
    .unwrap();
    assert_eq!(d.len(), 48);
    assert_eq!((d[0], d[47]), (200, 247));
}

#[test]
fn semantic_frames_decode_and_bad_ones_are_refused() {
    let spec = FrameSpec {
        semantic: true,
        ..testutil::config(FrameEncoding::Png, false).frame_spec()
    };
    let png = |w: u32, h: u32, v: u8| {
        let mut out = Vec::new();
        image::GrayImage::from_pixel(w, h, image::Luma([v]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    };
    let (w, h) = (spec.width, spec.height);
    assert_eq!(
        crate::reader::decode_semantic(&spec, &png(w, h, 12)).unwrap(),
        vec![12u8; (w * h) as usize]
    );
    for (bytes, why) in [
        (png(w, h, 13), "above the 12"),
        (png(w + 1, h, 1), "expected"),
        (
            testutil::png_rgb(&spec, &vec![0u8; (w * h * 3) as usize]),
            "L8",
        ),
        (b"not a png".to_vec(), "not a PNG"),
    ] {
        let e = format!(
            "{:#}",
            crate::reader::decode_semantic(&spec, &bytes).unwrap_err()
        );
        assert!(e.contains(why), "{e}");
    }
}

#[test]
fn free_space_is_read_per_step_and_asked_of_datasets_that_store_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = crate::config::DatasetConfig {
        free_space: true,
        ..testutil::config(FrameEncoding::Png, false)
    };
    testutil::write_dataset(dir.path(), &cfg, &LENS);
    let r = DatasetReader::open(dir.path()).unwrap();
    assert!(r.frames().free_space);
    let wc = WindowConfig {
        len: 4,
        batch: 3,
        decode_rgb: false,
        read_free_space: true,
        ..Default::default()
    };
    let mut seen = 0;
    for wb in all_windows(&r, &wc) {
        let f = wb.free_space.as_ref().unwrap();
        assert_eq!(f.len(), wb.batch * wc.len);
        for w in 0..wb.batch {
            for t in 0..wc.len {
                let step = wb.start[w] + t as u32;
                assert_eq!(
                    f[w * wc.len + t],
                    testutil::free_space(wb.episode_id[w], step)
                );
                seen += 1;
            }
        }
    }
    assert!(seen > 0);
    // Without the column, asking for it names the folder and the setting.
    let (plain, _) = dataset(FrameEncoding::Png);
    let r = DatasetReader::open(plain.path()).unwrap();
    let e = err_text(r.windows(&wc));
    assert!(
        e.contains("free_space was asked for") && e.contains("free_space = true"),
        "{e}"
    );
    assert!(e.contains(&plain.path().display().to_string()), "{e}");
}
