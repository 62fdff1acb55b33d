//! The keyframe store and pose graph of the tracker's drift correction (see
//! [`GraphSettings`](super::GraphSettings)). The alignment itself is the tracker's own
//! coarse-to-fine optimisation (`Tracker::optimise_against`); this module keeps the keyframes'
//! points, their graph nodes and their latest poses, and picks the candidates to align to.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::Matrix6;

use crate::geometry::pose_graph::{NodeId, PoseGraph};
use crate::geometry::{PinholeCamera, Pose};

use super::pyramid::KeyPoint;

/// A keyframe kept for alignment: its points (per level) and its graph node. The pyramid is
/// not kept: a new keyframe is the "current" image of the alignment, old ones only give
/// points, so a stored keyframe costs its points (about 150 kB at 640x480), not its images.
#[derive(Debug, Clone)]
pub(crate) struct StoredKeyframe {
    pub frame_index: usize,
    pub node: NodeId,
    pub points: Vec<Vec<KeyPoint>>,
}

/// What the graph did for one new keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct GraphUpdate {
    /// Alignments to recent keyframes that became edges.
    pub window_edges: u32,
    /// Alignments to older keyframes (loop closures) that became edges.
    pub loop_edges: u32,
    /// Alignments tried and refused by the gates.
    pub rejected: u32,
    /// How far the optimisation moved the new keyframe, metres.
    pub correction_m: f64,
    /// How far it rotated the new keyframe, radians.
    pub correction_rad: f64,
}

/// Totals over a run.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct GraphTotals {
    /// Keyframes added.
    pub keyframes: u64,
    /// Window edges.
    pub window_edges: u64,
    /// Loop-closure edges.
    pub loop_edges: u64,
    /// Refused alignments.
    pub rejected: u64,
    /// Odometry edges added because no alignment to the previous keyframe passed.
    pub fallback_edges: u64,
    /// Optimisations that failed (the poses were left as they were).
    pub failed_optimisations: u64,
}

/// The store and the graph.
#[derive(Debug, Default)]
pub(crate) struct KeyframeGraph {
    pub graph: PoseGraph,
    pub stored: VecDeque<StoredKeyframe>,
    /// The latest pose of every keyframe ever made in this map, by frame index (poses of
    /// keyframes dropped from the store stay as they were last optimised).
    pub poses: BTreeMap<usize, Pose>,
    pub totals: GraphTotals,
}

impl KeyframeGraph {
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// Copies every stored node's pose into `poses`.
    pub fn refresh_poses(&mut self) {
        for k in &self.stored {
            if let Ok(p) = self.graph.pose(k.node) {
                self.poses.insert(k.frame_index, p);
            }
        }
    }

    /// Drops the oldest keyframes beyond `max_stored` (and their nodes and edges).
    pub fn trim(&mut self, max_stored: usize) {
        let max = max_stored.max(1);
        if self.stored.len() <= max {
            return;
        }
        while self.stored.len() > max {
            self.stored.pop_front();
        }
        if let Some(first) = self.stored.front() {
            self.graph.remove_nodes_before(first.node);
        }
    }
}

/// The fraction of `points` (a keyframe's coarsest level) that project inside `camera`
/// (level 0) with a positive depth, at `target_from_source`.
pub(crate) fn predicted_overlap(
    camera: &PinholeCamera,
    points: &[KeyPoint],
    target_from_source: &Pose,
) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let (w, h) = (camera.width as f64, camera.height as f64);
    let inside = points
        .iter()
        .filter(|p| {
            let [x, y, z] = p.point_in_keyframe;
            let q = target_from_source
                * nalgebra::Point3::new(f64::from(x), f64::from(y), f64::from(z));
            camera
                .project(&q.coords)
                .is_some_and(|uv| uv.x >= 0.0 && uv.y >= 0.0 && uv.x < w && uv.y < h)
        })
        .count();
    inside as f64 / points.len() as f64
}

/// The information of the graph residual `log(Z^-1 E)` from the Hessian `h` of the
/// alignment's left perturbation `E = exp(delta) Z`: `r = Ad(Z^-1) delta`, so
/// `Omega = Ad(Z)^T H Ad(Z)`.
pub(crate) fn information_from_left_hessian(measured: &Pose, h: &Matrix6<f64>) -> Matrix6<f64> {
    let ad = crate::geometry::lie::se3_adjoint(measured);
    let omega = ad.transpose() * h * ad;
    0.5 * (omega + omega.transpose())
}

/// A weak information for an odometry edge that keeps the graph connected when no alignment
/// passed: 1 degree and 2 mm standard deviation.
pub(crate) fn fallback_information() -> Matrix6<f64> {
    let sr = 1.0f64.to_radians();
    let st = 0.002f64;
    Matrix6::from_diagonal(&nalgebra::Vector6::new(
        1.0 / (sr * sr),
        1.0 / (sr * sr),
        1.0 / (sr * sr),
        1.0 / (st * st),
        1.0 / (st * st),
        1.0 / (st * st),
    ))
}
