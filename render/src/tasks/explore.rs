//! ObjectNav: what an episode's agent has seen so far, kept for the
//! exploring teacher (`oracle::explorer_action`). A teacher a student can
//! imitate acts only on what the student could know: which parts of the
//! house have been in view, and which instances of the target have shown
//! in a frame. The grid cells in view are worked out lazily from the
//! recorded poses, so episodes nobody asks about pay only a push per step.

use super::SceneAssets;
use crate::camera::{Camera, Pose};
use crate::nav::DistanceField;
use std::sync::Arc;

/// Metres out to which the floor in the frame counts as seen: at 64² and a
/// 79° field of view a pixel there spans ~5 cm, so a 20 cm object is a few
/// pixels wide.
pub const EXPLORE_RANGE: f32 = 2.5;

/// Cells this close to where the agent stood count as seen whatever way it
/// faced: the room it stands in is known after a turn, and chasing unseen
/// cells right behind it would only spin the teacher.
pub const EXPLORE_NEAR: f32 = 0.75;

/// Metres past the agent's distance to a frontier cell that its field
/// covers: farther than any short plan or detour of the teacher goes.
const FIELD_MARGIN: f32 = 2.0;

/// Where the exploring teacher goes next.
pub enum Guide {
    /// The target has shown in a frame: the field to the views of the
    /// instances that did.
    Seen(Arc<DistanceField>),
    /// The nearest cell not yet in view, and the field to it.
    Frontier(Arc<DistanceField>),
    /// Every reachable cell has been in view and the target never was (or a
    /// field could not be built): nothing to imitate, the oracle decides.
    Exhausted,
}

/// An episode's record of what was seen.
#[derive(Default)]
pub struct Exploration {
    /// Poses of the frames observed, in order, and the camera they share.
    views: Vec<Pose>,
    camera: Option<Camera>,
    /// Target instances (mask ids) that have shown in a frame, sorted.
    seen_targets: Vec<u32>,
    /// Per grid cell: in view in one of the first `processed` frames.
    explored: Vec<bool>,
    processed: usize,
    /// The frontier cell being walked to, and its field.
    frontier: Option<(usize, Arc<DistanceField>)>,
    /// The field to the seen targets' views, and how many targets it covers.
    seen_field: Option<(usize, Arc<DistanceField>)>,
}

impl Exploration {
    /// Records a frame: where it was taken and the target instances it showed.
    pub fn observe(&mut self, pose: Pose, camera: &Camera, targets: impl Iterator<Item = u32>) {
        self.views.push(pose);
        self.camera = Some(*camera);
        for id in targets {
            if let Err(k) = self.seen_targets.binary_search(&id) {
                self.seen_targets.insert(k, id);
            }
        }
    }

    /// Target instances seen so far (mask ids, sorted).
    pub fn seen_targets(&self) -> &[u32] {
        &self.seen_targets
    }

    /// Where to go from `pose`, given everything observed so far.
    pub fn guide(&mut self, assets: &SceneAssets, pose: Pose) -> Guide {
        if !self.seen_targets.is_empty() {
            let n = self.seen_targets.len();
            if self.seen_field.as_ref().is_none_or(|(m, _)| *m != n) {
                let cells = assets.goal_cells_of(&self.seen_targets);
                match assets.grid.geodesic_to_cells(&cells) {
                    Ok(f) => self.seen_field = Some((n, Arc::new(f))),
                    // Seen, but no view of it can be reached (through a window, say).
                    Err(_) => return self.frontier_guide(assets, pose),
                }
            }
            let field = &self.seen_field.as_ref().expect("set above").1;
            if field.reachable(pose.x, pose.z) {
                return Guide::Seen(field.clone());
            }
        }
        self.frontier_guide(assets, pose)
    }

    fn frontier_guide(&mut self, assets: &SceneAssets, pose: Pose) -> Guide {
        self.catch_up(assets);
        if let Some((cell, field)) = &self.frontier {
            if !self.explored[*cell] {
                return Guide::Frontier(field.clone());
            }
        }
        self.frontier = None;
        let grid = &assets.grid;
        let explored = &self.explored;
        let Ok(Some((cell, d))) = grid.nearest_cell(pose.x, pose.z, |k| !explored[k]) else {
            return Guide::Exhausted;
        };
        // The walk there stays within a few steps of the shortest path, so
        // the field is needed only a little farther out than the agent.
        let Ok(field) = grid.geodesic_to_cells_within(&[cell], d + FIELD_MARGIN) else {
            return Guide::Exhausted;
        };
        let field = Arc::new(field);
        self.frontier = Some((cell, field.clone()));
        Guide::Frontier(field)
    }

    /// Marks the cells in view in every frame not yet processed.
    fn catch_up(&mut self, assets: &SceneAssets) {
        let grid = &assets.grid;
        if self.explored.is_empty() {
            let (w, h) = grid.dims();
            self.explored = vec![false; w * h];
        }
        let Some(camera) = self.camera else {
            return;
        };
        for pose in &self.views[self.processed..] {
            mark_in_view(assets, pose, &camera, &mut self.explored);
        }
        self.processed = self.views.len();
    }
}

/// Marks the navigable cells the camera at `pose` sees: within
/// `EXPLORE_RANGE`, inside the horizontal field of view (or within
/// `EXPLORE_NEAR`), and with no blocked cell on the floor line to them.
fn mark_in_view(assets: &SceneAssets, pose: &Pose, camera: &Camera, explored: &mut [bool]) {
    let grid = &assets.grid;
    let (w, h) = grid.dims();
    let (ox, oz) = grid.origin();
    let cell = grid.cell_size();
    let half_fov = (camera.hfov * 0.5).to_radians();
    let fwd = pose.forward();
    let span = |v: f32, o: f32, n: usize| {
        let lo = ((v - EXPLORE_RANGE - o) / cell).floor().max(0.0) as usize;
        let hi = (((v + EXPLORE_RANGE - o) / cell).ceil().max(0.0) as usize).min(n);
        lo..hi
    };
    for j in span(pose.z, oz, h) {
        for i in span(pose.x, ox, w) {
            let k = j * w + i;
            if explored[k] || !grid.is_navigable_cell(k) {
                continue;
            }
            let (cx, cz) = grid.cell_center(k);
            let (dx, dz) = (cx - pose.x, cz - pose.z);
            let d = dx.hypot(dz);
            if d > EXPLORE_RANGE {
                continue;
            }
            // Beyond the near disc (so d > 0): inside the horizontal field of view.
            if d > EXPLORE_NEAR
                && ((fwd.x * dx + fwd.z * dz) / d).clamp(-1.0, 1.0).acos() > half_fov
            {
                continue;
            }
            if floor_line_clear(assets, (pose.x, pose.z), (cx, cz)) {
                explored[k] = true;
            }
        }
    }
}

/// Whether no blocked cell lies on the segment a→b, sampled every half cell.
fn floor_line_clear(assets: &SceneAssets, a: (f32, f32), b: (f32, f32)) -> bool {
    let grid = &assets.grid;
    let len = (b.0 - a.0).hypot(b.1 - a.1);
    let n = (len / (0.5 * grid.cell_size())).ceil() as usize;
    (1..n).all(|s| {
        let t = s as f32 / n as f32;
        let (x, z) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        grid.cell_of(x, z).is_some_and(|k| !grid.is_blocked_cell(k))
    })
}
