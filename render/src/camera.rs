//! Agent poses and the pinhole camera that sees from them.
//!
//! Convention (shared by the simulator): the agent stands on the floor at
//! (x, z); `yaw` is in degrees, clockwise seen from above, and yaw 0 looks
//! along -Z (Habitat's forward). So yaw 90 looks along +X.

use glam::{Mat4, Vec3};
use serde::{Deserialize, Serialize};

/// Where an agent stands and which way it faces.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub x: f32,
    pub z: f32,
    /// Degrees, clockwise from -Z seen from above.
    pub yaw: f32,
}

impl Pose {
    pub fn new(x: f32, z: f32, yaw: f32) -> Self {
        Pose { x, z, yaw }
    }

    /// Unit vector the agent faces, in the floor plane.
    pub fn forward(&self) -> Vec3 {
        let r = self.yaw.to_radians();
        Vec3::new(r.sin(), 0.0, -r.cos())
    }
}

/// Intrinsics of the agent's camera. Any resolution and horizontal FOV.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view in degrees (AllenAct's ObjectNav uses 79).
    pub hfov: f32,
    /// Eye height above the floor in metres.
    pub eye_height: f32,
    /// Degrees the camera looks down from horizontal (AI2-THOR's "horizon";
    /// ObjectNav needs ~30 to see objects on the floor within 1 m).
    pub pitch: f32,
    pub near: f32,
    pub far: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            width: 128,
            height: 128,
            hfov: 79.0,
            eye_height: 1.5,
            pitch: 0.0,
            near: 0.05,
            far: 100.0,
        }
    }
}

impl Camera {
    /// Degrees a task's camera looks down unless told otherwise: ObjectNav
    /// 30 (AI2-THOR's ObjectNav horizon; a level camera 1.5 m up sees the
    /// floor only from 1.8 m on, so objects on it within reach are out of
    /// view), PointNav 0.
    pub fn default_pitch(task: crate::sim::TaskKind) -> f32 {
        match task {
            crate::sim::TaskKind::ObjectNav => 30.0,
            crate::sim::TaskKind::PointNav => 0.0,
        }
    }

    /// The first of pitch, hfov and eye height in which `other` looks
    /// otherwise than `self` (name, ours, theirs): frames of the two are
    /// not the same view of a house, whatever their resolution.
    pub fn view_mismatch(&self, other: &Camera) -> Option<(&'static str, f32, f32)> {
        [
            ("pitch", self.pitch, other.pitch),
            ("hfov", self.hfov, other.hfov),
            ("eye_height", self.eye_height, other.eye_height),
        ]
        .into_iter()
        .find(|(_, a, b)| (a - b).abs() > 1e-4)
    }

    pub fn with_size(width: u32, height: u32) -> Self {
        Camera {
            width,
            height,
            ..Camera::default()
        }
    }

    /// Vertical FOV in radians matching `hfov` at this aspect ratio.
    pub fn vfov(&self) -> f32 {
        let half_h = (self.hfov.to_radians() * 0.5).tan();
        2.0 * (half_h * self.height as f32 / self.width as f32).atan()
    }

    pub fn eye(&self, pose: &Pose) -> Vec3 {
        Vec3::new(pose.x, self.eye_height, pose.z)
    }

    /// Unit viewing direction: the pose's heading tilted down by `pitch`.
    pub fn direction(&self, pose: &Pose) -> Vec3 {
        let (s, c) = self.pitch.to_radians().sin_cos();
        let f = pose.forward();
        Vec3::new(f.x * c, -s, f.z * c)
    }

    pub fn view(&self, pose: &Pose) -> Mat4 {
        Mat4::look_to_rh(self.eye(pose), self.direction(pose), Vec3::Y)
    }

    /// Projection with wgpu's [0, 1] depth range.
    pub fn projection(&self) -> Mat4 {
        Mat4::perspective_rh(
            self.vfov(),
            self.width as f32 / self.height as f32,
            self.near,
            self.far,
        )
    }

    /// Checks the values a user can set; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(format!(
                "camera width/height must be in 1..=4096, got {}x{}",
                self.width, self.height
            ));
        }
        if !(self.hfov > 0.0 && self.hfov < 180.0) {
            return Err(format!(
                "camera hfov must be in (0, 180) degrees, got {}",
                self.hfov
            ));
        }
        if self.pitch.is_nan() || self.pitch.abs() >= 89.0 {
            return Err(format!(
                "camera pitch must be in (-89, 89) degrees, got {}",
                self.pitch
            ));
        }
        if !self.eye_height.is_finite() {
            return Err("camera eye_height must be finite".into());
        }
        if !(self.near > 0.0 && self.far > self.near && self.far.is_finite()) {
            return Err(format!(
                "camera needs 0 < near < far, got near {} far {}",
                self.near, self.far
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_view_mismatch_names_the_first_field_and_ignores_resolution() {
        let level = Camera::with_size(64, 64);
        assert_eq!(level.view_mismatch(&Camera::with_size(32, 32)), None);
        let down = Camera {
            pitch: 30.0,
            hfov: 90.0,
            ..level
        };
        assert_eq!(level.view_mismatch(&down), Some(("pitch", 0.0, 30.0)));
        let tall = Camera {
            eye_height: 1.2,
            ..level
        };
        assert_eq!(level.view_mismatch(&tall), Some(("eye_height", 1.5, 1.2)));
    }

    #[test]
    fn yaw_is_clockwise_from_minus_z() {
        let f = Pose::new(0.0, 0.0, 90.0).forward();
        assert!((f - Vec3::X).length() < 1e-6);
        let f = Pose::new(0.0, 0.0, 0.0).forward();
        assert!((f + Vec3::Z).length() < 1e-6);
    }

    #[test]
    fn point_ahead_projects_to_centre() {
        let cam = Camera::default();
        let pose = Pose::new(1.0, 2.0, 30.0);
        let p = cam.eye(&pose) + pose.forward() * 3.0;
        let clip = cam.projection() * cam.view(&pose) * p.extend(1.0);
        assert!(clip.x.abs() / clip.w < 1e-5 && clip.y.abs() / clip.w < 1e-5);
    }

    #[test]
    fn pitch_looks_down() {
        let cam = Camera {
            pitch: 30.0,
            ..Camera::default()
        };
        let pose = Pose::new(0.0, 0.0, 0.0);
        // The floor point 1.5 / tan 30° ahead is at the image centre.
        let p = Vec3::new(0.0, 0.0, -1.5 / 30f32.to_radians().tan());
        let clip = cam.projection() * cam.view(&pose) * p.extend(1.0);
        assert!(clip.x.abs() / clip.w < 1e-5 && clip.y.abs() / clip.w < 1e-5);
    }

    #[test]
    fn hfov_is_horizontal() {
        let cam = Camera {
            width: 200,
            height: 100,
            hfov: 90.0,
            ..Camera::default()
        };
        // A point 45 deg to the right lands on the right edge.
        let pose = Pose::new(0.0, 0.0, 0.0);
        let p = cam.eye(&pose) + Vec3::new(1.0, 0.0, -1.0);
        let clip = cam.projection() * cam.view(&pose) * p.extend(1.0);
        assert!((clip.x / clip.w - 1.0).abs() < 1e-5);
    }
}
