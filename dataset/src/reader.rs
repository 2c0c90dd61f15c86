//! Reading a dataset for the trainer: `DatasetReader` opens a dataset folder
//! through its manifest and streams record batches over all shards with
//! column projection, one row group at a time; `windows` (in
//! `reader/windows.rs`) cuts episodes into shuffled, fixed-length windows for
//! recurrent pretraining. Every error names the shard (and row) it comes from:
//! a damaged shard is an error, never garbage and never a panic.

#[cfg(test)]
mod tests;
#[cfg(test)]
pub(crate) mod testutil;
mod windows;

pub(crate) use windows::free_space_values;
pub use windows::{WindowBatch, WindowConfig, Windows};

use crate::manifest::{read_manifest, sha256_file, Manifest, ShardInfo};
use crate::schema::{self, FrameEncoding, FrameSpec, READABLE_VERSIONS};
use anyhow::{anyhow, bail, Context, Result};
use arrow_array::RecordBatch;
use arrow_schema::Schema;
use image::ImageDecoder;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ProjectionMask;
use std::fs::File;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

/// An opened dataset folder.
#[derive(Clone, Debug)]
pub struct DatasetReader {
    dir: PathBuf,
    manifest: Manifest,
    verify_checksums: bool,
}

impl DatasetReader {
    /// Reads `dir/manifest.json` and checks that every listed shard exists
    /// with the listed byte size (cheap: catches truncated or missing shards
    /// before training starts).
    pub fn open(dir: &Path) -> Result<DatasetReader> {
        let manifest =
            read_manifest(dir).with_context(|| format!("opening dataset {}", dir.display()))?;
        for s in &manifest.shards {
            check_size(dir, s)?;
        }
        Ok(DatasetReader {
            dir: dir.to_path_buf(),
            manifest,
            verify_checksums: true,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn frames(&self) -> FrameSpec {
        self.manifest.frames
    }

    /// On by default: each shard's sha256 is checked against the manifest
    /// when streaming reaches it. Parquet pages carry no checksum here, so
    /// this is what turns flipped bytes into an error instead of wrong values.
    /// It reads each shard twice (the second time mostly from the page cache).
    pub fn with_checksums(mut self, verify: bool) -> DatasetReader {
        self.verify_checksums = verify;
        self
    }

    /// Streams record batches over all shards in manifest order, holding
    /// only the asked columns, in the asked order. A batch never spans shards.
    pub fn batches(&self, columns: &[&str]) -> Result<Batches> {
        self.batches_in_order(columns, self.manifest.shards.clone())
    }

    pub(crate) fn batches_in_order(
        &self,
        columns: &[&str],
        shards: Vec<ShardInfo>,
    ) -> Result<Batches> {
        let known = schema::schema(&self.manifest.frames);
        for c in columns {
            if known.field_with_name(c).is_err() {
                let names: Vec<&str> = known.fields().iter().map(|f| f.name().as_str()).collect();
                bail!(
                    "{}: unknown column {c:?}; the schema has {}",
                    self.dir.display(),
                    names.join(", ")
                );
            }
        }
        Ok(Batches {
            dir: self.dir.clone(),
            frames: self.manifest.frames,
            columns: columns.iter().map(|c| c.to_string()).collect(),
            shards,
            next_shard: 0,
            current: None,
            verify: self.verify_checksums,
            batch_rows: self.manifest.config.row_group_rows.clamp(1, 1 << 16),
            failed: false,
        })
    }

    /// Shuffled episode-contiguous windows; see `WindowConfig`.
    pub fn windows(&self, cfg: &WindowConfig) -> Result<Windows> {
        Windows::new(self, cfg)
    }
}

fn check_size(dir: &Path, s: &ShardInfo) -> Result<()> {
    let path = dir.join(&s.file);
    let meta = std::fs::metadata(&path).with_context(|| {
        format!(
            "{}: shard {} listed in the manifest is missing",
            dir.display(),
            s.file
        )
    })?;
    if meta.len() != s.bytes {
        bail!(
            "{}: shard {} has {} bytes but the manifest says {} (truncated or rewritten)",
            dir.display(),
            s.file,
            meta.len(),
            s.bytes
        );
    }
    Ok(())
}

/// Iterator over record batches of all shards (see `DatasetReader::batches`).
/// Stops after the first error.
pub struct Batches {
    dir: PathBuf,
    frames: FrameSpec,
    columns: Vec<String>,
    shards: Vec<ShardInfo>,
    next_shard: usize,
    current: Option<ShardStream>,
    verify: bool,
    batch_rows: usize,
    failed: bool,
}

struct ShardStream {
    pos: usize,
    reader: ParquetRecordBatchReader,
    /// Output position of each asked column inside the projected batch
    /// (parquet returns projected columns in file order).
    reorder: Vec<usize>,
    rows_seen: u64,
    rows_expected: u64,
}

/// One batch plus where it came from, for error messages further down.
pub(crate) struct Located {
    /// Position of the shard in the iteration order.
    pub shard: usize,
    /// Row index within the shard of the batch's first row.
    pub first_row: u64,
    pub batch: RecordBatch,
}

impl Batches {
    pub(crate) fn shard_file(&self, pos: usize) -> &str {
        &self.shards[pos].file
    }

    fn open_next(&mut self) -> Result<ShardStream> {
        let pos = self.next_shard;
        self.next_shard += 1;
        let info = &self.shards[pos];
        let path = self.dir.join(&info.file);
        check_size(&self.dir, info)?;
        if self.verify {
            let got = sha256_file(&path)?;
            if got != info.sha256 {
                bail!(
                    "{}: sha256 {got} but the manifest says {} (corrupt or rewritten shard)",
                    path.display(),
                    info.sha256
                );
            }
        }
        let builder = open_builder(&path)?;
        check_schema(builder.schema(), &self.frames)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let rows = builder.metadata().file_metadata().num_rows();
        if rows < 0 || rows as u64 != info.rows {
            bail!(
                "{}: {rows} rows but the manifest says {}",
                path.display(),
                info.rows
            );
        }
        let file_schema = builder.schema().clone();
        let mut idx: Vec<usize> = self
            .columns
            .iter()
            .map(|c| file_schema.index_of(c))
            .collect::<Result<_, _>>()?;
        let wanted = idx.clone();
        idx.sort_unstable();
        idx.dedup();
        let reorder = wanted
            .iter()
            .map(|w| idx.binary_search(w).expect("column was projected"))
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), idx);
        let reader = builder
            .with_projection(mask)
            .with_batch_size(self.batch_rows)
            .build()
            .with_context(|| format!("{}: cannot read", path.display()))?;
        Ok(ShardStream {
            pos,
            reader,
            reorder,
            rows_seen: 0,
            rows_expected: info.rows,
        })
    }

    pub(crate) fn next_located(&mut self) -> Option<Result<Located>> {
        if self.failed {
            return None;
        }
        let r = self.step();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }

    fn step(&mut self) -> Option<Result<Located>> {
        loop {
            if self.current.is_none() {
                if self.next_shard >= self.shards.len() {
                    return None;
                }
                match self.open_next() {
                    Ok(s) => self.current = Some(s),
                    Err(e) => return Some(Err(e)),
                }
            }
            let cur = self.current.as_mut().expect("current shard");
            let file = self.dir.join(&self.shards[cur.pos].file);
            // The decoder is not meant to panic on bad input, but a shard is
            // untrusted data: turn a panic into an error naming the file.
            let next = catch_unwind(AssertUnwindSafe(|| cur.reader.next()));
            match next {
                Err(_) => {
                    return Some(Err(anyhow!(
                        "{}: parquet decoder panicked (corrupt shard)",
                        file.display()
                    )))
                }
                Ok(Some(Err(e))) => {
                    return Some(Err(anyhow!(e).context(format!(
                        "{}: corrupt shard (row {})",
                        file.display(),
                        cur.rows_seen
                    ))))
                }
                Ok(Some(Ok(b))) => {
                    let first_row = cur.rows_seen;
                    cur.rows_seen += b.num_rows() as u64;
                    if cur.rows_seen > cur.rows_expected {
                        return Some(Err(anyhow!(
                            "{}: more rows than the {} in its footer",
                            file.display(),
                            cur.rows_expected
                        )));
                    }
                    let batch = match b.project(&cur.reorder) {
                        Ok(b) => b,
                        Err(e) => {
                            return Some(Err(anyhow!(e)
                                .context(format!("{}: projecting columns", file.display()))))
                        }
                    };
                    return Some(Ok(Located {
                        shard: cur.pos,
                        first_row,
                        batch,
                    }));
                }
                Ok(None) => {
                    if cur.rows_seen != cur.rows_expected {
                        return Some(Err(anyhow!(
                            "{}: read {} rows but the footer says {}",
                            file.display(),
                            cur.rows_seen,
                            cur.rows_expected
                        )));
                    }
                    self.current = None;
                }
            }
        }
    }
}

impl Iterator for Batches {
    type Item = Result<RecordBatch>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_located().map(|r| r.map(|l| l.batch))
    }
}

/// Opens a shard's parquet footer; errors name the file.
pub(crate) fn open_builder(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    match catch_unwind(AssertUnwindSafe(|| {
        ParquetRecordBatchReaderBuilder::try_new(f)
    })) {
        Ok(Ok(b)) => Ok(b),
        Ok(Err(e)) => Err(anyhow!(e).context(format!(
            "{}: not a readable parquet file (bad footer or metadata)",
            path.display()
        ))),
        Err(_) => bail!(
            "{}: parquet footer reader panicked (corrupt shard)",
            path.display()
        ),
    }
}

/// Checks a shard's arrow schema against `schema::schema(frames)`: field
/// names, types and nullability in order, the schema version and the frame
/// spec in its metadata.
pub(crate) fn check_schema(file: &Schema, frames: &FrameSpec) -> std::result::Result<(), String> {
    let version = file.metadata().get("aap.schema_version");
    let Some(v) = version
        .and_then(|v| v.parse::<u32>().ok())
        .filter(|v| READABLE_VERSIONS.contains(v))
    else {
        return Err(format!(
            "schema metadata aap.schema_version is {version:?}, this build reads {READABLE_VERSIONS:?}"
        ));
    };
    let want = schema::schema_of_version(frames, v);
    let got_names: Vec<&str> = file.fields().iter().map(|f| f.name().as_str()).collect();
    let want_names: Vec<&str> = want.fields().iter().map(|f| f.name().as_str()).collect();
    if got_names != want_names {
        return Err(format!(
            "columns [{}] but the schema has [{}]",
            got_names.join(", "),
            want_names.join(", ")
        ));
    }
    for (g, w) in file.fields().iter().zip(want.fields().iter()) {
        if g.data_type() != w.data_type() || g.is_nullable() != w.is_nullable() {
            return Err(format!(
                "column {}: {:?} (nullable {}) but the schema has {:?} (nullable {})",
                g.name(),
                g.data_type(),
                g.is_nullable(),
                w.data_type(),
                w.is_nullable()
            ));
        }
    }
    let spec: Option<FrameSpec> = file
        .metadata()
        .get("aap.frames")
        .and_then(|s| serde_json::from_str(s).ok());
    if spec.as_ref() != Some(frames) {
        return Err(format!(
            "schema metadata aap.frames is {spec:?} but the manifest says {frames:?}"
        ));
    }
    Ok(())
}

/// Decodes one stored frame (PNG or raw, per `frames.encoding`) into `out`,
/// which must hold `width * height * 3` bytes. PNGs must be 8-bit RGB of
/// exactly the frame size.
pub fn decode_rgb_into(frames: &FrameSpec, bytes: &[u8], out: &mut [u8]) -> Result<()> {
    let (w, h) = (frames.width, frames.height);
    let n = w as usize * h as usize * 3;
    if out.len() != n {
        bail!("output buffer holds {} bytes, a frame needs {n}", out.len());
    }
    match frames.encoding {
        FrameEncoding::Raw => {
            if bytes.len() != n {
                bail!(
                    "raw frame has {} bytes, expected {n} ({w}x{h} RGB8)",
                    bytes.len()
                );
            }
            out.copy_from_slice(bytes);
        }
        FrameEncoding::Png => {
            let dec = image::codecs::png::PngDecoder::new(std::io::Cursor::new(bytes))
                .context("rgb is not a PNG")?;
            let (gw, gh) = dec.dimensions();
            if (gw, gh) != (w, h) || dec.color_type() != image::ColorType::Rgb8 {
                bail!(
                    "rgb PNG is {gw}x{gh} {:?}, expected {w}x{h} Rgb8",
                    dec.color_type()
                );
            }
            dec.read_image(out).context("rgb PNG does not decode")?;
        }
    }
    Ok(())
}

/// Decodes one frame into a new buffer (see `decode_rgb_into`).
pub fn decode_rgb(frames: &FrameSpec, bytes: &[u8]) -> Result<Vec<u8>> {
    let mut out = vec![0u8; frames.width as usize * frames.height as usize * 3];
    decode_rgb_into(frames, bytes, &mut out)?;
    Ok(out)
}

/// The samples of a grayscale PNG frame of the frame size in `color`
/// (bytes as `image` hands them over); errors name the column `what`.
fn decode_gray(
    frames: &FrameSpec,
    bytes: &[u8],
    what: &str,
    color: image::ColorType,
) -> Result<Vec<u8>> {
    let (w, h) = (frames.width, frames.height);
    let dec = image::codecs::png::PngDecoder::new(std::io::Cursor::new(bytes))
        .with_context(|| format!("{what} is not a PNG"))?;
    let (gw, gh) = dec.dimensions();
    if (gw, gh) != (w, h) || dec.color_type() != color {
        bail!(
            "{what} PNG is {gw}x{gh} {:?}, expected {w}x{h} {color:?}",
            dec.color_type()
        );
    }
    let mut buf = vec![0u8; (w * h) as usize * color.bytes_per_pixel() as usize];
    dec.read_image(&mut buf)
        .with_context(|| format!("{what} PNG does not decode"))?;
    Ok(buf)
}

/// Decodes a semantic frame: an 8-bit grayscale PNG of the frame size,
/// per pixel 1 + an ObjectNav category index, 0 elsewhere.
pub fn decode_semantic(frames: &FrameSpec, bytes: &[u8]) -> Result<Vec<u8>> {
    let buf = decode_gray(frames, bytes, "semantic", image::ColorType::L8)?;
    let classes = render::tasks::OBJECTNAV_CATEGORIES.len() as u8;
    if let Some(c) = buf.iter().find(|&&c| c > classes) {
        bail!("semantic class {c} is above the {classes} ObjectNav categories");
    }
    Ok(buf)
}

/// Decodes a depth frame: a 16-bit grayscale PNG of the frame size, in millimetres.
pub fn decode_depth(frames: &FrameSpec, bytes: &[u8]) -> Result<Vec<u16>> {
    let buf = decode_gray(frames, bytes, "depth", image::ColorType::L16)?;
    // `image` hands 16-bit samples over in native byte order.
    Ok(buf
        .chunks_exact(2)
        .map(|c| u16::from_ne_bytes([c[0], c[1]]))
        .collect())
}
