//! TensorBoard event files next to a run's `metrics.jsonl`, so `tensorboard
//! --logdir RUNS` shows every scalar the JSON lines hold.
//!
//! The format is TensorFlow's record file: each record is
//! `len: u64 LE, masked_crc32c(len): u32, data, masked_crc32c(data): u32`,
//! and each `data` is an `Event` protobuf (wall_time = 1: double, step =
//! 2: int64, file_version = 3: string, summary = 5: `Summary { repeated
//! Value value = 1 }`, `Value { tag = 1: string, simple_value = 2: float }`).
//! Those few fields are encoded here by hand: a protobuf crate and its
//! generated code would be far more than the six fields need.
//!
//! The file is derived from the JSON records and rewritten atomically
//! whenever they are cut back (a resume), so the two never disagree. Wall
//! times are the run's accumulated seconds, not the clock, so a rewrite
//! reproduces the same bytes and TensorBoard's incremental reader keeps
//! working across it.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The event file of a run folder (the name must contain "tfevents").
pub const EVENTS_FILE: &str = "events.out.tfevents.aap";
/// Where `aap eval --tensorboard` appends a run's held-out numbers
/// (TensorBoard merges every event file of a folder).
pub const EVAL_EVENTS_FILE: &str = "events.out.tfevents.aap-eval";

fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(field: u32, wire: u32, out: &mut Vec<u8>) {
    varint(((field << 3) | wire) as u64, out);
}

fn bytes_field(field: u32, b: &[u8], out: &mut Vec<u8>) {
    key(field, 2, out);
    varint(b.len() as u64, out);
    out.extend_from_slice(b);
}

/// One `Event` with the header (`file_version`) or with scalars.
fn event(wall_time: f64, step: i64, version: Option<&str>, scalars: &[(String, f32)]) -> Vec<u8> {
    let mut e = Vec::new();
    key(1, 1, &mut e);
    e.extend_from_slice(&wall_time.to_le_bytes());
    key(2, 0, &mut e);
    varint(step as u64, &mut e);
    if let Some(v) = version {
        bytes_field(3, v.as_bytes(), &mut e);
    }
    if !scalars.is_empty() {
        let mut summary = Vec::new();
        for (tag, value) in scalars {
            let mut v = Vec::new();
            bytes_field(1, tag.as_bytes(), &mut v);
            key(2, 5, &mut v);
            v.extend_from_slice(&value.to_le_bytes());
            bytes_field(1, &v, &mut summary);
        }
        bytes_field(5, &summary, &mut e);
    }
    e
}

fn record(data: &[u8], out: &mut Vec<u8>) {
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
}

/// Every finite number in a JSON record, nested objects joined by `/`
/// (`val/cross_entropy`); strings, nulls and arrays are skipped.
pub fn scalars(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f32)>) {
    match v {
        serde_json::Value::Number(n) => {
            if let Some(x) = n.as_f64().filter(|x| x.is_finite()) {
                out.push((prefix.to_string(), x as f32));
            }
        }
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                scalars(&name, v, out);
            }
        }
        _ => {}
    }
}

/// One point of the run: its step (the x axis), its accumulated wall
/// seconds and its scalars.
pub struct Point {
    pub step: u64,
    pub seconds: f64,
    pub scalars: Vec<(String, f32)>,
}

fn header() -> Vec<u8> {
    let mut out = Vec::new();
    record(&event(0.0, 0, Some("brain.Event:2"), &[]), &mut out);
    out
}

fn encode(p: &Point) -> Vec<u8> {
    let mut out = Vec::new();
    record(&event(p.seconds, p.step as i64, None, &p.scalars), &mut out);
    out
}

/// Writes `dir`'s events anew from a stage's log records (`metrics.jsonl`):
/// every number of each record under `prefix/`, at the step and wall time
/// `at` gives; rewritten with the log, so a resume cuts both back alike.
pub fn rewrite_from_records<T: serde::Serialize>(
    dir: &Path,
    prefix: &str,
    records: &[T],
    at: impl Fn(&T) -> (u64, f64),
) -> Result<()> {
    let points = records
        .iter()
        .map(|r| {
            let mut values = Vec::new();
            scalars(prefix, &serde_json::to_value(r)?, &mut values);
            let (step, seconds) = at(r);
            Ok(Point {
                step,
                seconds,
                scalars: values,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    EventWriter::rewrite(dir, &points)?;
    Ok(())
}

/// An event file being appended to.
pub struct EventWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl EventWriter {
    /// Writes `dir/EVENTS_FILE` anew (atomically) holding `points`, then
    /// keeps it open for `append`.
    pub fn rewrite(dir: &Path, points: &[Point]) -> Result<EventWriter> {
        let path = dir.join(EVENTS_FILE);
        let mut bytes = header();
        for p in points {
            bytes.extend(encode(p));
        }
        render::atomic::write_atomic(&path, &bytes)?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(EventWriter { path, file })
    }

    /// Opens `dir/name` for appending, writing the header first if the
    /// file is new.
    pub fn open_append(dir: &Path, name: &str) -> Result<EventWriter> {
        let path = dir.join(name);
        let fresh = !path.exists();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        if fresh {
            file.write_all(&header())?;
        }
        Ok(EventWriter { path, file })
    }

    pub fn append(&mut self, p: &Point) -> Result<()> {
        self.file
            .write_all(&encode(p))
            .with_context(|| format!("appending to {}", self.path.display()))?;
        self.file.flush()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_frame_and_checksum_as_tensorflow_does() {
        // CRC-32C's check value, and TensorFlow's mask of it.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        let mut r = Vec::new();
        record(b"abc", &mut r);
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(&r[15..], &masked_crc(b"abc").to_le_bytes());
        // A scalar event: step 300 as a varint (0xac 0x02), the tag, the float.
        let e = event(1.5, 300, None, &[("sr".into(), 0.25)]);
        assert_eq!(
            &e[..9],
            &[&[0x09u8][..], &1.5f64.to_le_bytes()].concat()[..]
        );
        assert_eq!(&e[9..12], &[0x10, 0xac, 0x02]);
        assert!(e.windows(2).any(|w| w == b"sr"));
        assert!(e.ends_with(&0.25f32.to_le_bytes()));
    }

    #[test]
    fn nested_numbers_become_slash_joined_tags() {
        let v = serde_json::json!({"step": 3, "val": {"mse": 0.5, "name": "x"}, "lr": null});
        let mut s = Vec::new();
        scalars("", &v, &mut s);
        assert_eq!(s, [("step".to_string(), 3.0), ("val/mse".to_string(), 0.5)]);
    }
}
