//! The one place the row schema is defined. One row per step: the frame the
//! agent saw, the action it took, and what the action really did.
//! Bump `SCHEMA_VERSION` on any change; readers refuse versions outside
//! `READABLE_VERSIONS`.

use arrow_array::{Array, ArrayRef, BinaryArray, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;

/// 2: `oracle_action` (the drift-aware oracle's action at every state).
/// 3: PNG frames (`rgb`, `depth`) stored as Hugging Face image structs
/// `{bytes, path}` (path null), so `datasets` decodes them as images.
pub const SCHEMA_VERSION: u32 = 3;

/// What this build reads: version 2 stored PNG frames as plain `Binary`.
pub const READABLE_VERSIONS: [u32; 2] = [2, 3];

/// The storage of a PNG frame column from version 3 on: the `Image`
/// feature's arrow type in `datasets`, fields nullable as it declares them.
fn image_type() -> DataType {
    DataType::Struct(image_fields())
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// A PNG frame column of the current version from encoded frames.
pub fn png_column<'a>(frames: impl Iterator<Item = &'a [u8]>) -> ArrayRef {
    let bytes: BinaryArray = frames.map(Some).collect();
    let n = bytes.len();
    let path = arrow_array::StringArray::new_null(n);
    std::sync::Arc::new(StructArray::new(
        image_fields(),
        vec![
            std::sync::Arc::new(bytes) as ArrayRef,
            std::sync::Arc::new(path),
        ],
        None,
    ))
}

/// A `free_space` column of the current version from its rows' values.
pub fn free_space_column(rows: &[[f32; FREE_SPACE_LEN]]) -> ArrayRef {
    let values = arrow_array::Float32Array::from(rows.concat());
    let DataType::FixedSizeList(item, len) = free_space_type() else {
        unreachable!("free_space is a fixed-size list")
    };
    Arc::new(arrow_array::FixedSizeListArray::new(
        item,
        len,
        Arc::new(values),
        None,
    ))
}

/// The PNG bytes of a frame column of any readable version (an image
/// struct's `bytes`, or version 2's plain `Binary`); `None` if it is neither.
pub fn png_values(column: &dyn Array) -> Option<&BinaryArray> {
    use arrow_array::cast::AsArray;
    match column.as_struct_opt() {
        Some(s) => s.column_by_name("bytes")?.as_binary_opt::<i32>(),
        None => column.as_binary_opt::<i32>(),
    }
}

/// How frames are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameEncoding {
    /// PNG bytes per frame (`Binary`).
    Png,
    /// Raw RGB8 (`FixedSizeBinary(width * height * 3)`).
    Raw,
}

/// What a dataset's frames look like; part of the schema.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameSpec {
    pub width: u32,
    pub height: u32,
    pub encoding: FrameEncoding,
    /// Also store depth as 16-bit PNG in millimetres.
    pub depth: bool,
    /// Also store semantic frames as 8-bit PNG (1 + ObjectNav category
    /// index, 0 elsewhere). Absent from older specs; unset, a shard's
    /// bytes are what they were before the column existed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub semantic: bool,
    /// Also store `free_space`: metres of free floor along each of
    /// `FREE_SPACE_HEADINGS` from the frame's pose, up to 3 m (the
    /// encoder's `free_space` target). Absent from older specs, as `semantic`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub free_space: bool,
}

/// The headings of the `free_space` column (degrees clockwise of the
/// agent's), as the reactive teachers measure them.
pub use render::tasks::wander::{FREE_SPACE_AHEAD, FREE_SPACE_HEADINGS};

/// The most a `free_space` value can be: how far the teachers look.
pub const FREE_SPACE_MAX: f32 = render::tasks::wander::LOOK;

/// Values per row of the `free_space` column.
pub const FREE_SPACE_LEN: usize = FREE_SPACE_HEADINGS.len();

/// The `free_space` column's type: a fixed-size list of metres.
fn free_space_type() -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        FREE_SPACE_LEN as i32,
    )
}

/// Column names, in schema order.
pub mod col {
    pub const EPISODE: &str = "episode_id";
    pub const STEP: &str = "step";
    pub const SCENE: &str = "scene";
    pub const SPLIT: &str = "split";
    pub const TASK: &str = "task";
    pub const DRIFT_M: &str = "drift_m";
    pub const DRIFT_R: &str = "drift_r";
    pub const DISABLED: &str = "disabled";
    pub const NOISE_SEED: &str = "noise_seed";
    pub const ACTION: &str = "action";
    pub const ORACLE_ACTION: &str = "oracle_action";
    pub const X: &str = "x";
    pub const Z: &str = "z";
    pub const YAW: &str = "yaw";
    pub const NEXT_X: &str = "next_x";
    pub const NEXT_Z: &str = "next_z";
    pub const NEXT_YAW: &str = "next_yaw";
    pub const DELTA_X: &str = "delta_x";
    pub const DELTA_Z: &str = "delta_z";
    pub const DELTA_YAW: &str = "delta_yaw";
    pub const GPS_RHO: &str = "gps_rho";
    pub const GPS_PHI: &str = "gps_phi";
    pub const TARGET: &str = "target";
    pub const REWARD: &str = "reward";
    pub const DONE: &str = "done";
    pub const SUCCESS: &str = "success";
    pub const COLLISION: &str = "collision";
    pub const RGB: &str = "rgb";
    pub const DEPTH: &str = "depth";
    pub const SEMANTIC: &str = "semantic";
    pub const FREE_SPACE: &str = "free_space";
}

/// The arrow schema of a shard with these frames; metadata carries the
/// schema version and the frame spec so a shard describes itself.
pub fn schema(frames: &FrameSpec) -> Arc<Schema> {
    schema_of_version(frames, SCHEMA_VERSION)
}

/// The schema a shard of `version` (one of `READABLE_VERSIONS`) has.
pub fn schema_of_version(frames: &FrameSpec, version: u32) -> Arc<Schema> {
    use DataType::*;
    let f = |name: &str, t: DataType| Field::new(name, t, false);
    let png = |name: &str| {
        if version >= 3 {
            Field::new(name, image_type(), true)
        } else {
            f(name, Binary)
        }
    };
    let mut fields = vec![
        f(col::EPISODE, UInt64),
        f(col::STEP, UInt32),
        f(col::SCENE, Utf8),
        f(col::SPLIT, Utf8),
        f(col::TASK, Utf8),
        f(col::DRIFT_M, Float32),
        f(col::DRIFT_R, Float32),
        f(col::DISABLED, UInt16),
        f(col::NOISE_SEED, UInt64),
        f(col::ACTION, UInt8),
        f(col::ORACLE_ACTION, UInt8),
        f(col::X, Float32),
        f(col::Z, Float32),
        f(col::YAW, Float32),
        f(col::NEXT_X, Float32),
        f(col::NEXT_Z, Float32),
        f(col::NEXT_YAW, Float32),
        f(col::DELTA_X, Float32),
        f(col::DELTA_Z, Float32),
        f(col::DELTA_YAW, Float32),
        f(col::GPS_RHO, Float32),
        f(col::GPS_PHI, Float32),
        Field::new(col::TARGET, UInt8, true),
        f(col::REWARD, Float32),
        f(col::DONE, Boolean),
        f(col::SUCCESS, Boolean),
        f(col::COLLISION, Boolean),
        match frames.encoding {
            FrameEncoding::Png => png(col::RGB),
            FrameEncoding::Raw => f(
                col::RGB,
                FixedSizeBinary((frames.width * frames.height * 3) as i32),
            ),
        },
    ];
    if frames.depth {
        fields.push(png(col::DEPTH));
    }
    if frames.semantic {
        fields.push(png(col::SEMANTIC));
    }
    if frames.free_space {
        fields.push(f(col::FREE_SPACE, free_space_type()));
    }
    let mut metadata = HashMap::from([
        ("aap.schema_version".to_string(), version.to_string()),
        (
            "aap.frames".to_string(),
            serde_json::to_string(frames).expect("frame spec serialises"),
        ),
    ]);
    if let Some(features) = huggingface_features(&fields, frames).filter(|_| version >= 3) {
        metadata.insert("huggingface".to_string(), features);
    }
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

/// The `huggingface` schema metadata that makes `datasets.load_dataset(
/// "parquet", ...)` decode PNG frames as images (`datasets` takes a
/// feature from the metadata only where its arrow type equals the
/// column's, hence the image structs) and keep every other column's type.
/// Raw RGB8 frames are not an image format `datasets` decodes, so a raw
/// shard carries none and loads with `rgb` as bytes.
fn huggingface_features(fields: &[Field], frames: &FrameSpec) -> Option<String> {
    if frames.encoding != FrameEncoding::Png {
        return None;
    }
    let mut features = serde_json::Map::new();
    for field in fields {
        let feature = match (field.name().as_str(), field.data_type()) {
            (col::RGB | col::DEPTH | col::SEMANTIC, _) => serde_json::json!({"_type": "Image"}),
            (col::FREE_SPACE, _) => serde_json::json!({
                "feature": {"dtype": "float32", "_type": "Value"},
                "length": FREE_SPACE_LEN,
                "_type": "Sequence",
            }),
            (_, t) => serde_json::json!({"dtype": value_dtype(t), "_type": "Value"}),
        };
        features.insert(field.name().clone(), feature);
    }
    // serde_json's map sorts its keys; `datasets` takes the column order
    // from the file's schema, so the order here does not matter.
    Some(serde_json::json!({"info": {"features": features}}).to_string())
}

/// The `datasets` name of an arrow type (its `Value(dtype)`).
fn value_dtype(t: &DataType) -> &'static str {
    match t {
        DataType::UInt64 => "uint64",
        DataType::UInt32 => "uint32",
        DataType::UInt16 => "uint16",
        DataType::UInt8 => "uint8",
        DataType::Float32 => "float32",
        DataType::Boolean => "bool",
        DataType::Utf8 => "string",
        other => unreachable!("no column of the schema is {other:?}"),
    }
}

/// One step as the generator records it.
#[derive(Clone, Debug, PartialEq)]
pub struct StepRow {
    pub episode_id: u64,
    pub step: u32,
    pub scene: String,
    pub split: String,
    pub task: String,
    pub drift_m: f32,
    pub drift_r: f32,
    pub disabled: u16,
    pub noise_seed: u64,
    pub action: u8,
    /// What the drift-aware oracle would do here (the label `aap bc`
    /// clones; equal to `action` where the behaviour followed it).
    pub oracle_action: u8,
    pub pose: [f32; 3],
    pub next_pose: [f32; 3],
    pub delta: [f32; 3],
    pub gps_compass: [f32; 2],
    pub target: Option<u8>,
    pub reward: f32,
    pub done: bool,
    pub success: bool,
    pub collision: bool,
    /// Encoded as the frame spec says (PNG bytes or raw RGB8).
    pub rgb: Vec<u8>,
    /// 16-bit PNG, millimetres.
    pub depth: Option<Vec<u8>>,
    /// 8-bit PNG of semantic classes.
    pub semantic: Option<Vec<u8>>,
    /// Free floor along `FREE_SPACE_HEADINGS`, metres.
    pub free_space: Option<[f32; FREE_SPACE_LEN]>,
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) fn spec(encoding: FrameEncoding, depth: bool) -> FrameSpec {
        FrameSpec {
            width: 8,
            height: 8,
            encoding,
            depth,
            semantic: false,
            free_space: false,
        }
    }

    #[test]
    fn png_shards_describe_their_frames_as_images_for_hugging_face() {
        let s = schema(&spec(FrameEncoding::Png, true));
        let meta: serde_json::Value = serde_json::from_str(&s.metadata()["huggingface"]).unwrap();
        let features = meta["info"]["features"].as_object().unwrap();
        assert_eq!(features.len(), s.fields().len(), "one feature per column");
        assert_eq!(features["rgb"]["_type"], "Image");
        assert_eq!(features["depth"]["_type"], "Image");
        assert_eq!(features["episode_id"]["dtype"], "uint64");
        assert_eq!(features["done"]["dtype"], "bool");
        assert_eq!(features["scene"]["dtype"], "string");
        assert_eq!(s.field_with_name("rgb").unwrap().data_type(), &image_type());
        // Version 2 (still read) stored plain binary and no features.
        let v2 = schema_of_version(&spec(FrameEncoding::Png, true), 2);
        assert_eq!(
            v2.field_with_name("depth").unwrap().data_type(),
            &DataType::Binary
        );
        assert!(!v2.metadata().contains_key("huggingface"));
        // Raw frames are not an image format; they carry no features.
        let raw = schema(&spec(FrameEncoding::Raw, false));
        assert!(!raw.metadata().contains_key("huggingface"));
    }
}

#[cfg(test)]
mod png_tests {
    use super::*;

    #[test]
    fn png_values_reads_image_structs_and_plain_binary_alike() {
        let frames: [&[u8]; 3] = [b"a", b"bc", b""];
        let v3 = png_column(frames.into_iter());
        let v2: BinaryArray = frames.into_iter().map(Some).collect();
        for col in [v3.as_ref(), &v2 as &dyn Array] {
            let b = png_values(col).unwrap();
            assert_eq!((0..3).map(|r| b.value(r)).collect::<Vec<_>>(), frames);
        }
        // A slice keeps rows aligned (arrow slices struct children with it).
        let sliced = v3.slice(1, 2);
        assert_eq!(png_values(sliced.as_ref()).unwrap().value(0), b"bc");
        assert!(png_values(&arrow_array::UInt8Array::from(vec![1u8])).is_none());
    }

    #[test]
    fn free_space_is_a_float_sequence_for_hugging_face_and_absent_unless_asked() {
        let plain = super::tests::spec(FrameEncoding::Png, false);
        assert!(schema(&plain).field_with_name(col::FREE_SPACE).is_err());
        let with = FrameSpec {
            free_space: true,
            ..plain
        };
        let s = schema(&with);
        assert_eq!(s.fields().last().unwrap().name(), col::FREE_SPACE);
        let meta: serde_json::Value = serde_json::from_str(&s.metadata()["huggingface"]).unwrap();
        let f = &meta["info"]["features"][col::FREE_SPACE];
        assert_eq!(f["_type"], "Sequence");
        assert_eq!(f["length"], FREE_SPACE_LEN);
        assert_eq!(f["feature"]["dtype"], "float32");
        // An old spec without the field reads as one without the column.
        let old: FrameSpec =
            serde_json::from_str(r#"{"width":8,"height":8,"encoding":"png","depth":false}"#)
                .unwrap();
        assert_eq!(old, plain);
        assert!(!serde_json::to_string(&plain)
            .unwrap()
            .contains("free_space"));
    }
}
