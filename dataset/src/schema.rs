//! The one place the row schema is defined. One row per step: the frame the
//! agent saw, the action it took, and what the action really did.
//! Bump `SCHEMA_VERSION` on any change; readers refuse other versions.

use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;

/// 2: `oracle_action` (the drift-aware oracle's action at every state).
pub const SCHEMA_VERSION: u32 = 2;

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
}

/// The arrow schema of a shard with these frames; metadata carries the
/// schema version and the frame spec so a shard describes itself.
pub fn schema(frames: &FrameSpec) -> Arc<Schema> {
    use DataType::*;
    let f = |name: &str, t: DataType| Field::new(name, t, false);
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
            FrameEncoding::Png => f(col::RGB, Binary),
            FrameEncoding::Raw => f(
                col::RGB,
                FixedSizeBinary((frames.width * frames.height * 3) as i32),
            ),
        },
    ];
    if frames.depth {
        fields.push(f(col::DEPTH, Binary));
    }
    let metadata = HashMap::from([
        ("aap.schema_version".to_string(), SCHEMA_VERSION.to_string()),
        (
            "aap.frames".to_string(),
            serde_json::to_string(frames).expect("frame spec serialises"),
        ),
    ]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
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
}
