//! Atomic shard writing: rows go to `shard-NNNNN.parquet.tmp`, which is
//! fsynced and renamed only when complete, so a partial file is never taken
//! for a shard. Row groups are capped, so the writer's memory stays flat.

use crate::manifest::{sha256_file, ShardInfo};
use crate::schema::{schema, FrameEncoding, FrameSpec, StepRow};
use anyhow::{Context, Result};
use arrow_array::builder::{
    BooleanBuilder, FixedSizeBinaryBuilder, Float32Builder, StringBuilder, UInt16Builder,
    UInt32Builder, UInt64Builder, UInt8Builder,
};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub fn shard_name(index: usize) -> String {
    format!("shard-{index:05}.parquet")
}

pub struct ShardWriter {
    index: usize,
    tmp: PathBuf,
    path: PathBuf,
    schema: SchemaRef,
    frames: FrameSpec,
    writer: ArrowWriter<File>,
    pending: Vec<StepRow>,
    row_group_rows: usize,
    rows: u64,
    episodes: u64,
    first_episode: Option<u64>,
}

impl ShardWriter {
    pub fn create(
        dir: &Path,
        index: usize,
        frames: &FrameSpec,
        row_group_rows: usize,
    ) -> Result<ShardWriter> {
        let path = dir.join(shard_name(index));
        let tmp = path.with_extension("parquet.tmp");
        let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let schema = schema(frames);
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
            .set_max_row_group_row_count(Some(row_group_rows))
            .build();
        let writer = ArrowWriter::try_new(file, schema.clone(), Some(props))?;
        Ok(ShardWriter {
            index,
            tmp,
            path,
            schema,
            frames: *frames,
            writer,
            pending: Vec::new(),
            row_group_rows,
            rows: 0,
            episodes: 0,
            first_episode: None,
        })
    }

    /// Appends one whole episode (rows in step order).
    pub fn write_episode(&mut self, rows: Vec<StepRow>) -> Result<()> {
        if let Some(r) = rows.first() {
            self.first_episode.get_or_insert(r.episode_id);
        }
        self.episodes += 1;
        self.rows += rows.len() as u64;
        self.pending.extend(rows);
        while self.pending.len() >= self.row_group_rows {
            let rest = self.pending.split_off(self.row_group_rows);
            let batch = std::mem::replace(&mut self.pending, rest);
            self.flush(&batch)?;
        }
        Ok(())
    }

    fn flush(&mut self, rows: &[StepRow]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        let batch = to_batch(&self.schema, &self.frames, rows)?;
        self.writer
            .write(&batch)
            .with_context(|| format!("writing {}", self.tmp.display()))
    }

    /// Closes the file, makes it durable, renames it into place.
    pub fn finish(mut self) -> Result<ShardInfo> {
        let rest = std::mem::take(&mut self.pending);
        self.flush(&rest)?;
        let file = self
            .writer
            .into_inner()
            .with_context(|| format!("closing {}", self.tmp.display()))?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("renaming {}", self.tmp.display()))?;
        Ok(ShardInfo {
            file: shard_name(self.index),
            index: self.index,
            rows: self.rows,
            episodes: self.episodes,
            first_episode: self.first_episode.unwrap_or(0),
            bytes: std::fs::metadata(&self.path)?.len(),
            sha256: sha256_file(&self.path)?,
        })
    }
}

fn to_batch(schema: &SchemaRef, frames: &FrameSpec, rows: &[StepRow]) -> Result<RecordBatch> {
    let n = rows.len();
    macro_rules! column {
        ($builder:ty, $f:expr) => {{
            let mut b = <$builder>::with_capacity(n);
            for r in rows {
                b.append_value($f(r));
            }
            Arc::new(b.finish()) as ArrayRef
        }};
    }
    macro_rules! text {
        ($field:ident) => {{
            let mut b = StringBuilder::new();
            for r in rows {
                b.append_value(&r.$field);
            }
            Arc::new(b.finish()) as ArrayRef
        }};
    }
    let mut target = UInt8Builder::with_capacity(n);
    for r in rows {
        target.append_option(r.target);
    }
    let rgb: ArrayRef = match frames.encoding {
        FrameEncoding::Png => crate::schema::png_column(rows.iter().map(|r| r.rgb.as_slice())),
        FrameEncoding::Raw => {
            let mut b =
                FixedSizeBinaryBuilder::with_capacity(n, (frames.width * frames.height * 3) as i32);
            for r in rows {
                b.append_value(&r.rgb)
                    .context("raw frame has the wrong size")?;
            }
            Arc::new(b.finish())
        }
    };
    let mut cols: Vec<ArrayRef> = vec![
        column!(UInt64Builder, |r: &StepRow| r.episode_id),
        column!(UInt32Builder, |r: &StepRow| r.step),
        text!(scene),
        text!(split),
        text!(task),
        column!(Float32Builder, |r: &StepRow| r.drift_m),
        column!(Float32Builder, |r: &StepRow| r.drift_r),
        column!(UInt16Builder, |r: &StepRow| r.disabled),
        column!(UInt64Builder, |r: &StepRow| r.noise_seed),
        column!(UInt8Builder, |r: &StepRow| r.action),
        column!(UInt8Builder, |r: &StepRow| r.oracle_action),
        column!(Float32Builder, |r: &StepRow| r.pose[0]),
        column!(Float32Builder, |r: &StepRow| r.pose[1]),
        column!(Float32Builder, |r: &StepRow| r.pose[2]),
        column!(Float32Builder, |r: &StepRow| r.next_pose[0]),
        column!(Float32Builder, |r: &StepRow| r.next_pose[1]),
        column!(Float32Builder, |r: &StepRow| r.next_pose[2]),
        column!(Float32Builder, |r: &StepRow| r.delta[0]),
        column!(Float32Builder, |r: &StepRow| r.delta[1]),
        column!(Float32Builder, |r: &StepRow| r.delta[2]),
        column!(Float32Builder, |r: &StepRow| r.gps_compass[0]),
        column!(Float32Builder, |r: &StepRow| r.gps_compass[1]),
        Arc::new(target.finish()),
        column!(Float32Builder, |r: &StepRow| r.reward),
        column!(BooleanBuilder, |r: &StepRow| r.done),
        column!(BooleanBuilder, |r: &StepRow| r.success),
        column!(BooleanBuilder, |r: &StepRow| r.collision),
        rgb,
    ];
    if frames.depth {
        let depth = rows
            .iter()
            .map(|r| r.depth.as_deref())
            .collect::<Option<Vec<&[u8]>>>()
            .context("a row has no depth frame but the dataset stores depth")?;
        cols.push(crate::schema::png_column(depth.into_iter()));
    }
    if frames.semantic {
        let semantic = rows
            .iter()
            .map(|r| r.semantic.as_deref())
            .collect::<Option<Vec<&[u8]>>>()
            .context("a row has no semantic frame but the dataset stores them")?;
        cols.push(crate::schema::png_column(semantic.into_iter()));
    }
    if frames.free_space {
        let values = rows
            .iter()
            .map(|r| r.free_space)
            .collect::<Option<Vec<_>>>()
            .context("a row has no free_space but the dataset stores it")?;
        cols.push(crate::schema::free_space_column(&values));
    }
    Ok(RecordBatch::try_new(schema.clone(), cols)?)
}
