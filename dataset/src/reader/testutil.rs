//! Test-only: writes small synthetic datasets (shards + manifest) straight
//! through `ArrowWriter` and the row schema, so reader and validator tests
//! need neither the simulator nor the generator. Frame pixels encode
//! (episode, step, x, y) so a test can check it got the right frame.

use crate::config::DatasetConfig;
use crate::manifest::{sha256_file, Manifest, ShardInfo, MANIFEST};
use crate::schema::{self, FrameEncoding, FrameSpec, StepRow};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeBinaryArray, Float32Array, RecordBatch, StringArray,
    UInt16Array, UInt32Array, UInt64Array, UInt8Array,
};
use image::ImageEncoder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use render::atomic::write_json_atomic;
use std::path::Path;
use std::sync::Arc;

/// A small config: 8×6 frames, 2 episodes per shard, 7-row row groups (so
/// shards have several row groups and episodes straddle them).
pub(crate) fn config(encoding: FrameEncoding, depth: bool) -> DatasetConfig {
    DatasetConfig {
        episodes: 6,
        episodes_per_shard: 2,
        row_group_rows: 7,
        camera: render::Camera::with_size(8, 6),
        encoding,
        depth,
        ..Default::default()
    }
}

/// The RGB8 pixels of a synthetic frame.
pub(crate) fn pixels(spec: &FrameSpec, episode: u64, step: u32) -> Vec<u8> {
    let mut v = Vec::with_capacity((spec.width * spec.height * 3) as usize);
    for y in 0..spec.height {
        for x in 0..spec.width {
            v.extend_from_slice(&[episode as u8, step as u8, (x * 16 + y) as u8]);
        }
    }
    v
}

pub(crate) fn png_rgb(spec: &FrameSpec, px: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(px, spec.width, spec.height, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

fn png_depth(spec: &FrameSpec, step: u32) -> Vec<u8> {
    // The encoder takes 16-bit samples in native byte order.
    let mm: Vec<u8> = (0..spec.width * spec.height)
        .flat_map(|i| ((i + step * 100) as u16).to_ne_bytes())
        .collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&mm, spec.width, spec.height, image::ExtendedColorType::L16)
        .unwrap();
    out
}

/// The synthetic `free_space` of a step, inside [0, 3] m: heading k holds
/// (episode mod 4) / 2 + step / 100 + k / 10.
pub(crate) fn free_space(episode: u64, step: u32) -> [f32; schema::FREE_SPACE_LEN] {
    std::array::from_fn(|k| (episode % 4) as f32 / 2.0 + step as f32 / 100.0 + k as f32 / 10.0)
}

/// One synthetic episode of `len` steps; drift and the last step's `done`/`success` vary with the id.
pub(crate) fn episode(spec: &FrameSpec, id: u64, len: u32) -> Vec<StepRow> {
    (0..len)
        .map(|t| {
            let px = pixels(spec, id, t);
            StepRow {
                episode_id: id,
                step: t,
                scene: format!("scene_{}", id % 2),
                split: "train".into(),
                task: "pointnav".into(),
                drift_m: 0.01 * id as f32,
                drift_r: -(id as f32),
                disabled: 0,
                noise_seed: id * 7,
                action: ((id as u32 + t) % 4) as u8,
                oracle_action: ((id as u32 + 2 * t) % 5) as u8,
                pose: [t as f32, 0.0, 0.0],
                next_pose: [t as f32 + 1.0, 0.0, 0.0],
                delta: [id as f32, t as f32, 0.5],
                gps_compass: [t as f32 * 0.1, id as f32],
                // Null in some episodes (PointNav rows), a category in others.
                target: (id % 3 == 1).then_some(id as u8 + 2),
                reward: -0.01,
                done: t + 1 == len,
                success: t + 1 == len && id.is_multiple_of(2),
                collision: false,
                rgb: match spec.encoding {
                    FrameEncoding::Png => png_rgb(spec, &px),
                    FrameEncoding::Raw => px,
                },
                depth: spec.depth.then(|| png_depth(spec, t)),
                semantic: None,
                free_space: spec.free_space.then(|| free_space(id, t)),
            }
        })
        .collect()
}

/// Rows to one record batch of `schema::schema(spec)`.
pub(crate) fn to_batch(spec: &FrameSpec, rows: &[StepRow]) -> RecordBatch {
    let f32s = |f: &dyn Fn(&StepRow) -> f32| {
        Arc::new(Float32Array::from(rows.iter().map(f).collect::<Vec<_>>())) as ArrayRef
    };
    let bools = |f: &dyn Fn(&StepRow) -> bool| {
        Arc::new(BooleanArray::from(rows.iter().map(f).collect::<Vec<_>>())) as ArrayRef
    };
    let strs = |f: &dyn Fn(&StepRow) -> &str| {
        Arc::new(StringArray::from(rows.iter().map(f).collect::<Vec<_>>())) as ArrayRef
    };
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from(
            rows.iter().map(|r| r.episode_id).collect::<Vec<_>>(),
        )),
        Arc::new(UInt32Array::from(
            rows.iter().map(|r| r.step).collect::<Vec<_>>(),
        )),
        strs(&|r| &r.scene),
        strs(&|r| &r.split),
        strs(&|r| &r.task),
        f32s(&|r| r.drift_m),
        f32s(&|r| r.drift_r),
        Arc::new(UInt16Array::from(
            rows.iter().map(|r| r.disabled).collect::<Vec<_>>(),
        )),
        Arc::new(UInt64Array::from(
            rows.iter().map(|r| r.noise_seed).collect::<Vec<_>>(),
        )),
        Arc::new(UInt8Array::from(
            rows.iter().map(|r| r.action).collect::<Vec<_>>(),
        )),
        Arc::new(UInt8Array::from(
            rows.iter().map(|r| r.oracle_action).collect::<Vec<_>>(),
        )),
        f32s(&|r| r.pose[0]),
        f32s(&|r| r.pose[1]),
        f32s(&|r| r.pose[2]),
        f32s(&|r| r.next_pose[0]),
        f32s(&|r| r.next_pose[1]),
        f32s(&|r| r.next_pose[2]),
        f32s(&|r| r.delta[0]),
        f32s(&|r| r.delta[1]),
        f32s(&|r| r.delta[2]),
        f32s(&|r| r.gps_compass[0]),
        f32s(&|r| r.gps_compass[1]),
        Arc::new(UInt8Array::from(
            rows.iter().map(|r| r.target).collect::<Vec<_>>(),
        )),
        f32s(&|r| r.reward),
        bools(&|r| r.done),
        bools(&|r| r.success),
        bools(&|r| r.collision),
        match spec.encoding {
            FrameEncoding::Png => schema::png_column(rows.iter().map(|r| r.rgb.as_slice())),
            FrameEncoding::Raw => Arc::new(
                FixedSizeBinaryArray::try_from_iter(rows.iter().map(|r| r.rgb.as_slice())).unwrap(),
            ),
        },
    ];
    if spec.depth {
        cols.push(schema::png_column(
            rows.iter().map(|r| r.depth.as_deref().unwrap()),
        ));
    }
    if spec.free_space {
        let v: Vec<_> = rows.iter().map(|r| r.free_space.unwrap()).collect();
        cols.push(schema::free_space_column(&v));
    }
    RecordBatch::try_new(schema::schema(spec), cols).unwrap()
}

/// Writes one shard file; returns its manifest entry.
pub(crate) fn write_shard(
    dir: &Path,
    cfg: &DatasetConfig,
    index: usize,
    episodes: &[Vec<StepRow>],
) -> ShardInfo {
    let spec = cfg.frame_spec();
    let file = format!("shard-{index:05}.parquet");
    let path = dir.join(&file);
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).unwrap()))
        .set_max_row_group_row_count(Some(cfg.row_group_rows))
        .build();
    let mut w = ArrowWriter::try_new(
        std::fs::File::create(&path).unwrap(),
        schema::schema(&spec),
        Some(props),
    )
    .unwrap();
    let rows: Vec<StepRow> = episodes.iter().flatten().cloned().collect();
    w.write(&to_batch(&spec, &rows)).unwrap();
    w.close().unwrap();
    ShardInfo {
        file,
        index,
        rows: rows.len() as u64,
        episodes: episodes.len() as u64,
        first_episode: episodes[0][0].episode_id,
        bytes: std::fs::metadata(&path).unwrap().len(),
        sha256: sha256_file(&path).unwrap(),
    }
}

/// Episode lengths of the standard test dataset: mixed, some shorter than a window.
pub(crate) const LENS: [u32; 6] = [12, 5, 20, 9, 16, 3];

/// Writes a dataset of `lens.len()` episodes (ids 0..) with the config's
/// episodes per shard, plus its manifest.
pub(crate) fn write_dataset(dir: &Path, cfg: &DatasetConfig, lens: &[u32]) -> Manifest {
    let spec = cfg.frame_spec();
    let eps: Vec<Vec<StepRow>> = lens
        .iter()
        .enumerate()
        .map(|(i, &l)| episode(&spec, i as u64, l))
        .collect();
    let shards = eps
        .chunks(cfg.episodes_per_shard)
        .enumerate()
        .map(|(i, c)| write_shard(dir, cfg, i, c))
        .collect();
    let mut cfg = cfg.clone();
    cfg.episodes = lens.len();
    let m = Manifest::new(&cfg, shards);
    write_json_atomic(&dir.join(MANIFEST), &m).unwrap();
    m
}

/// Rewrites a manifest entry after a test changed the shard on purpose.
pub(crate) fn relist(dir: &Path, m: &mut Manifest, shard: usize) {
    let path = dir.join(&m.shards[shard].file);
    m.shards[shard].bytes = std::fs::metadata(&path).unwrap().len();
    m.shards[shard].sha256 = sha256_file(&path).unwrap();
    write_json_atomic(&dir.join(MANIFEST), m).unwrap();
}
