//! The keyframe store and pose graph of the tracker's drift correction (see
//! [`GraphSettings`](super::GraphSettings)). The alignment itself is the tracker's own
//! coarse-to-fine optimisation (`Aligner`); this module keeps the keyframes' points, their
//! graph nodes and their latest poses, picks the candidates to align to, and runs one new
//! keyframe's alignments and the optimisation ([`GraphOptimiser`]).
//!
//! The optimiser owns everything it needs, so it can run where the tracker is not: the
//! tracker either drives it itself, between frames ([`GraphSettings::on_worker`](crate::tracking::config::GraphSettings::on_worker) off), or
//! hands each new keyframe out as a [`GraphJob`] ([`Tracker::take_graph_job`]) to be run on
//! another thread, and adopts the returned [`GraphCorrection`] between two frames
//! ([`Tracker::adopt_graph_correction`]).
//!
//! A keyframe enters the graph *relative to its parent* (the keyframe made before it): its
//! initial pose is `world_from_parent (graph) * parent_from_keyframe (tracker)`. The tracker
//! and the graph may then disagree on where the parent is (corrections still in flight), and
//! the new node still starts where the tracker's relative motion puts it.
//!
//! [`Tracker::take_graph_job`]: super::Tracker::take_graph_job
//! [`Tracker::adopt_graph_correction`]: super::Tracker::adopt_graph_correction

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Matrix6, Vector3};

use crate::geometry::lie::{pose_is_finite, renormalised};
use crate::geometry::pose_graph::{NodeId, PoseGraph, PoseGraphOptions};
use crate::geometry::{PinholeCamera, Pose};

use super::TrackerConfig;
use super::config::StoreEviction;
use super::place::Thumbnail;
use super::pyramid::{FramePyramid, KeyPoint};
use super::step::AffineBrightness;
use super::tracker::Aligner;

/// A keyframe kept for alignment: its points (per level) and its graph node. The pyramid is
/// not kept: a new keyframe is the "current" image of the alignment, old ones only give
/// points, so a stored keyframe costs its points (about 150 kB at 640x480), not its images.
#[derive(Debug, Clone)]
pub(crate) struct StoredKeyframe {
    pub serial: u64,
    pub frame_index: usize,
    pub node: NodeId,
    pub points: Vec<Vec<KeyPoint>>,
    /// For place recognition (`None`: too small or flat to recognise).
    pub thumbnail: Option<Thumbnail>,
}

/// Which of a job's planned alignments [`GraphOptimiser::run`] does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphEffort {
    /// All of them: the window, the loop and the place candidates.
    Full,
    /// The CPU is short: the previous keyframe only (and the place candidate with
    /// `graph.reduced_keeps_place`).
    Reduced,
    /// None (the job came without its pyramid): the keyframe is placed by its tracked pose,
    /// with the weak fallback edge to its predecessor.
    Unaligned,
}

/// Why a stored keyframe is aligned to a new one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CandidateKind {
    /// One of the `window` newest.
    Window,
    /// An older keyframe that the current pose estimates say overlaps.
    Loop,
    /// An older keyframe that looks like the new one ([`Thumbnail`]), whatever the poses say:
    /// aligned from the same view, with no gate on how far that moves the estimate.
    Place,
}

/// What the graph did for one new keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct GraphUpdate {
    /// Alignments to recent keyframes that became edges.
    pub window_edges: u32,
    /// Alignments to older keyframes (loop closures) that became edges.
    pub loop_edges: u32,
    /// Of `loop_edges`, those found by place recognition (`GraphSettings::place_candidates`).
    pub place_edges: u32,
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
    /// Of `loop_edges`, those found by place recognition.
    pub place_edges: u64,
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
    /// Graph node of each stored keyframe, by serial.
    pub nodes: BTreeMap<u64, NodeId>,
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

    /// Drops keyframes beyond `max_stored` (and their nodes and edges): the oldest, or with
    /// [`StoreEviction::Coverage`] the newer of the closest pair (`step_scale_m` weighs
    /// rotation against translation), sparing the first and the `window` newest.
    pub fn trim(
        &mut self,
        max_stored: usize,
        eviction: StoreEviction,
        window: usize,
        step_scale_m: f64,
    ) {
        let max = max_stored.max(1);
        while self.stored.len() > max {
            let victim = match eviction {
                StoreEviction::Oldest => None,
                StoreEviction::Coverage => self.most_redundant(window, step_scale_m),
            };
            match victim {
                Some(i) => {
                    if let Some(k) = self.stored.remove(i) {
                        self.nodes.remove(&k.serial);
                        let _ = self.graph.remove_node(k.node);
                    }
                }
                None => {
                    if let Some(k) = self.stored.pop_front() {
                        self.nodes.remove(&k.serial);
                    }
                    if let Some(first) = self.stored.front() {
                        self.graph.remove_nodes_before(first.node);
                    }
                }
            }
        }
    }

    /// The index of the stored keyframe (not the first, not among the `window` newest) whose
    /// nearest stored neighbour in pose is the nearest; of two as near, the newer. `None`
    /// when there is no such keyframe.
    fn most_redundant(&self, window: usize, step_scale_m: f64) -> Option<usize> {
        let poses: Vec<Pose> = self
            .stored
            .iter()
            .map(|k| self.graph.pose(k.node).unwrap_or_else(|_| Pose::identity()))
            .collect();
        let n = poses.len();
        let last = n.checked_sub(window.max(1))?;
        let distance = |a: &Pose, b: &Pose| {
            let d = a.inverse() * b;
            d.translation.vector.norm() + step_scale_m * d.rotation.angle()
        };
        let mut best: Option<(f64, usize)> = None;
        for i in 1..last {
            let nearest = (0..n)
                .filter(|&j| j != i)
                .map(|j| distance(&poses[i], &poses[j]))
                .fold(f64::INFINITY, f64::min);
            // `<=`: of two as near, the newer goes (the older has the older loop edges).
            if best.is_none_or(|(d, _)| nearest <= d) {
                best = Some((nearest, i));
            }
        }
        best.map(|(_, i)| i)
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

/// A new keyframe for the graph: what [`GraphOptimiser`] needs to align it to the stored
/// keyframes, owned, so that it can be sent to another thread.
#[derive(Debug, Clone)]
pub struct GraphJob {
    /// The map (a tracker reset starts a new one; the optimiser then forgets the old graph).
    pub map: u64,
    /// The keyframe's serial number in its map (0, 1, ...; one per keyframe the tracker made).
    pub serial: u64,
    /// Its frame index.
    pub frame_index: usize,
    /// Its pose in the tracker's frame when it was made.
    pub world_from_keyframe: Pose,
    /// The keyframe made before it (its serial) and that one's pose in the tracker's frame at
    /// the same moment: the graph places the new keyframe relative to it.
    pub parent: Option<(u64, Pose)>,
    /// The keyframe's selected points, per level.
    pub(crate) points: Vec<Vec<KeyPoint>>,
    /// Its thumbnail, for place recognition ([`Thumbnail::of_pyramid`]).
    pub thumbnail: Option<Thumbnail>,
    /// The keyframe's pyramid (grey, gradients, depth): the "current" image of its
    /// alignments. Handed back with the correction for reuse.
    pub pyramid: FramePyramid,
}

/// One keyframe's pose after an optimisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframePose {
    /// Serial number in its map.
    pub serial: u64,
    /// Frame index.
    pub frame_index: usize,
    /// The optimised pose.
    pub world_from_keyframe: Pose,
}

/// What the graph did for one [`GraphJob`].
#[derive(Debug, Clone)]
pub struct GraphCorrection {
    /// The job's map.
    pub map: u64,
    /// The job's keyframe.
    pub serial: u64,
    /// Its frame index.
    pub frame_index: usize,
    /// Its optimised pose.
    pub world_from_keyframe: Pose,
    /// Edges added, alignments refused, how far the optimisation moved it.
    pub update: GraphUpdate,
    /// The poses of every keyframe still in the graph, oldest first (the job's included).
    pub keyframe_poses: Vec<KeyframePose>,
    /// Totals of the graph over the map.
    pub totals: GraphTotals,
}

/// The alignments of a new keyframe still to run, and what they found so far.
#[derive(Debug)]
struct Pending {
    map: u64,
    serial: u64,
    frame_index: usize,
    node: NodeId,
    /// The keyframe's initial pose in the graph.
    before: Pose,
    /// The previous keyframe's node.
    previous: Option<NodeId>,
    /// An alignment to the previous keyframe became an edge.
    previous_linked: bool,
    candidates: VecDeque<(NodeId, CandidateKind)>,
    update: GraphUpdate,
}

/// The keyframe graph and its optimisation, independent of the tracker: keyframes go in
/// ([`GraphOptimiser::run`], or [`GraphOptimiser::begin`], [`GraphOptimiser::align_one`],
/// [`GraphOptimiser::finish`] for a tracker that spreads the alignments over frames), and
/// corrected poses come out.
#[derive(Debug)]
pub struct GraphOptimiser {
    config: TrackerConfig,
    camera: PinholeCamera,
    graph: KeyframeGraph,
    map: u64,
    pending: Option<Pending>,
}

impl GraphOptimiser {
    /// An empty graph for keyframes of `camera`, with `config`'s graph and alignment settings.
    pub fn new(camera: PinholeCamera, config: TrackerConfig) -> Self {
        Self {
            config,
            camera,
            graph: KeyframeGraph::default(),
            map: 0,
            pending: None,
        }
    }

    /// Forgets every keyframe.
    pub fn clear(&mut self) {
        self.graph.clear();
        self.pending = None;
    }

    /// The latest pose of every keyframe of the current map, by frame index.
    pub fn keyframe_poses(&self) -> &BTreeMap<usize, Pose> {
        &self.graph.poses
    }

    /// Totals over the current map.
    pub fn totals(&self) -> GraphTotals {
        self.graph.totals
    }

    /// Aligns `job`'s keyframe to the stored keyframes `effort` asks for and optimises the
    /// graph. A worker that falls behind runs all but the newest of its waiting jobs
    /// [`GraphEffort::Reduced`]: each keyframe still joins the graph, linked to its
    /// predecessor, and the wide and loop edges are kept for the newest.
    pub fn run(&mut self, job: GraphJob, effort: GraphEffort) -> (GraphCorrection, FramePyramid) {
        self.begin(&job);
        let keep_place = self.config.graph.reduced_keeps_place;
        if let Some(p) = self.pending.as_mut() {
            match effort {
                GraphEffort::Full => {}
                GraphEffort::Reduced => {
                    // The first candidate is the previous keyframe (the window, newest
                    // first).
                    let mut first = true;
                    p.candidates.retain(|&(_, kind)| {
                        let keep = first || (keep_place && kind == CandidateKind::Place);
                        first = false;
                        keep
                    });
                }
                GraphEffort::Unaligned => p.candidates.clear(),
            }
        }
        while self.align_one(&job.pyramid) {}
        let correction = self.finish();
        (correction, job.pyramid)
    }

    /// Adds the job's keyframe to the graph and plans its alignments (its pyramid is not
    /// kept: pass it to [`GraphOptimiser::align_one`]). Anything still pending is finished
    /// first (its correction is returned).
    pub fn begin(&mut self, job: &GraphJob) -> Option<GraphCorrection> {
        let previous = if self.pending.is_some() {
            // Without the pyramid the remaining alignments cannot run: optimise with the
            // edges found so far.
            if let Some(p) = self.pending.as_mut() {
                p.candidates.clear();
            }
            Some(self.finish())
        } else {
            None
        };
        if job.map != self.map {
            self.clear();
            self.map = job.map;
        }
        let settings = self.config.graph;
        // Placed relative to its parent, where the graph has the parent now.
        let before = match job.parent {
            Some((parent, world_from_parent_tracked)) => self
                .graph
                .nodes
                .get(&parent)
                .and_then(|&n| self.graph.graph.pose(n).ok())
                .map_or(job.world_from_keyframe, |world_from_parent| {
                    renormalised(
                        world_from_parent
                            * world_from_parent_tracked.inverse()
                            * job.world_from_keyframe,
                    )
                }),
            None => job.world_from_keyframe,
        };
        let fixed = self.graph.stored.is_empty();
        let Ok(node) = self.graph.graph.add_node(before, fixed) else {
            return previous;
        };
        let n_stored = self.graph.stored.len();
        let window_start = n_stored.saturating_sub(settings.window.max(1));
        let mut candidates: VecDeque<(NodeId, CandidateKind)> = (window_start..n_stored)
            .rev()
            .map(|i| (self.graph.stored[i].node, CandidateKind::Window))
            .collect();
        let thumbnail = job.thumbnail.clone();
        if settings.loop_candidates > 0 && window_start > 0 {
            let camera = self.camera;
            let mut loops: Vec<(f64, NodeId)> = (0..window_start)
                .filter_map(|i| {
                    let k = &self.graph.stored[i];
                    let pose = self.graph.graph.pose(k.node).ok()?;
                    let coarse = k.points.last()?;
                    let o = predicted_overlap(&camera, coarse, &(before.inverse() * pose));
                    (o >= settings.min_loop_overlap).then_some((o, k.node))
                })
                .collect();
            loops.sort_by(|a, b| b.0.total_cmp(&a.0));
            candidates.extend(
                loops
                    .iter()
                    .take(settings.loop_candidates)
                    .map(|&(_, n)| (n, CandidateKind::Loop)),
            );
        }
        if settings.place_candidates > 0
            && window_start > 0
            && let Some(thumb) = &thumbnail
        {
            let matches: Vec<(f64, usize)> = (0..window_start)
                .filter_map(|i| {
                    let k = &self.graph.stored[i];
                    let c = thumb.correlation(k.thumbnail.as_ref()?);
                    (c >= settings.place_min_correlation
                        && !candidates.iter().any(|&(n, _)| n == k.node))
                    .then_some((c, i))
                })
                .collect();
            let best = matches
                .iter()
                .map(|m| m.0)
                .fold(f64::NEG_INFINITY, f64::max);
            // Of the views that match about as well as the best, the oldest: it closes the
            // longest loop, back to where the map was made first.
            let mut near_best: Vec<usize> = matches
                .iter()
                .filter(|m| m.0 >= best - settings.place_correlation_tie)
                .map(|m| m.1)
                .collect();
            near_best.sort_unstable();
            candidates.extend(
                near_best
                    .iter()
                    .take(settings.place_candidates)
                    .map(|&i| (self.graph.stored[i].node, CandidateKind::Place)),
            );
        }
        self.pending = Some(Pending {
            map: job.map,
            serial: job.serial,
            frame_index: job.frame_index,
            node,
            before,
            previous: self.graph.stored.back().map(|k| k.node),
            previous_linked: n_stored == 0,
            candidates,
            update: GraphUpdate::default(),
        });
        self.graph.stored.push_back(StoredKeyframe {
            serial: job.serial,
            frame_index: job.frame_index,
            node,
            points: job.points.clone(),
            thumbnail,
        });
        self.graph.nodes.insert(job.serial, node);
        previous
    }

    /// Whether a keyframe's alignments are planned and not yet finished.
    pub fn has_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Whether alignments are still planned for the pending keyframe.
    pub fn has_candidates(&self) -> bool {
        self.pending
            .as_ref()
            .is_some_and(|p| !p.candidates.is_empty())
    }

    /// Aligns the pending keyframe (whose pyramid is `pyramid`) to its next candidate and adds
    /// the edge when it passes the gates. False when no candidate was left.
    pub fn align_one(&mut self, pyramid: &FramePyramid) -> bool {
        let settings = self.config.graph;
        let Some(pending) = self.pending.as_mut() else {
            return false;
        };
        let Some((old_node, kind)) = pending.candidates.pop_front() else {
            return false;
        };
        let (new_node, before, previous) = (pending.node, pending.before, pending.previous);
        let Some(k) = self.graph.stored.iter().find(|k| k.node == old_node) else {
            return true;
        };
        let Ok(world_from_old) = self.graph.graph.pose(old_node) else {
            return true;
        };
        // A place match is a claim about the view, not the poses: start from the same view.
        let initial = if kind == CandidateKind::Place {
            Pose::identity()
        } else {
            before.inverse() * world_from_old
        };
        let use_depth = settings.depth_term && pyramid.has_depth();
        let aligner = Aligner {
            config: &self.config,
        };
        let (estimate, _affine, ne, condition, _) = aligner.optimise_against(
            pyramid,
            &k.points,
            initial,
            AffineBrightness::default(),
            use_depth,
            settings.finest_level as usize,
        );
        let s = &self.config.status;
        let rms = if ne.valid > 0 {
            (ne.sum_sq_residual / ne.valid as f64).sqrt()
        } else {
            f64::INFINITY
        };
        let inlier_ratio = ne.inliers as f64 / ne.in_view.max(1) as f64;
        let moved = crate::geometry::lie::se3_log(&(estimate * initial.inverse()));
        let (moved_rad, moved_m) = (
            Vector3::new(moved[0], moved[1], moved[2]).norm(),
            Vector3::new(moved[3], moved[4], moved[5]).norm(),
        );
        // Per kind: how far the alignment may move the estimate (times `max_correction_*`),
        // and the largest RMS residual it may leave.
        let (gate, max_rms) = match kind {
            CandidateKind::Window => (1.0, s.degraded_rms_residual),
            CandidateKind::Loop => (2.0, s.degraded_rms_residual),
            CandidateKind::Place => (
                f64::INFINITY,
                s.degraded_rms_residual.min(settings.place_max_rms_residual),
            ),
        };
        let is_loop = kind != CandidateKind::Window;
        let passes = ne.valid >= s.min_valid_points
            && inlier_ratio >= settings.min_inlier_ratio
            && rms <= max_rms
            && condition.is_finite()
            && condition <= s.degraded_condition
            && moved_rad <= gate * settings.max_correction_rad
            && moved_m <= gate * settings.max_correction_m
            && pose_is_finite(&estimate);
        let is_previous = Some(old_node) == previous;
        let mut added = false;
        if passes {
            // The normal equations are mean-normalised; the alignment's information is the
            // summed Hessian over the residual variance (2 x the mean robust cost).
            let h = ne.hessian.fixed_view::<6, 6>(0, 0).into_owned() * ne.valid as f64
                / (2.0 * ne.mean_cost()).max(1.0);
            let mut omega = information_from_left_hessian(&estimate, &h);
            if !is_previous {
                omega *= settings.wide_edge_weight;
            }
            let robust = is_loop.then_some(settings.loop_huber);
            added = self
                .graph
                .graph
                .add_edge(old_node, new_node, estimate, omega, robust)
                .is_ok();
        }
        if let Some(p) = self.pending.as_mut() {
            if !added {
                p.update.rejected += 1;
            } else if is_loop {
                p.update.loop_edges += 1;
                p.update.place_edges += u32::from(kind == CandidateKind::Place);
            } else {
                p.update.window_edges += 1;
                p.previous_linked |= is_previous;
            }
        }
        true
    }

    /// Adds the fallback edge if the chain broke and optimises; the pending keyframe's
    /// candidates not yet aligned are dropped. Returns the poses.
    pub fn finish(&mut self) -> GraphCorrection {
        let Some(pending) = self.pending.take() else {
            return GraphCorrection {
                map: self.map,
                serial: 0,
                frame_index: 0,
                world_from_keyframe: Pose::identity(),
                update: GraphUpdate::default(),
                keyframe_poses: Vec::new(),
                totals: self.graph.totals,
            };
        };
        let mut update = pending.update;
        let node = pending.node;
        if !pending.previous_linked
            && let Some(prev) = pending.previous
            && let Ok(world_from_prev) = self.graph.graph.pose(prev)
        {
            // No alignment to the previous keyframe passed: keep the chain with the tracked
            // relative pose, weakly.
            let measured = pending.before.inverse() * world_from_prev;
            if self
                .graph
                .graph
                .add_edge(prev, node, measured, fallback_information(), None)
                .is_ok()
            {
                self.graph.totals.fallback_edges += 1;
            }
        }
        if update.window_edges + update.loop_edges > 0 {
            let options = PoseGraphOptions {
                max_iterations: 20,
                cost_tolerance: 1e-9,
                ..Default::default()
            };
            if self.graph.graph.optimise(&options).is_err() {
                self.graph.totals.failed_optimisations += 1;
            }
        }
        self.graph.refresh_poses();
        let keyframe_poses = self
            .graph
            .stored
            .iter()
            .filter_map(|k| {
                Some(KeyframePose {
                    serial: k.serial,
                    frame_index: k.frame_index,
                    world_from_keyframe: self.graph.graph.pose(k.node).ok()?,
                })
            })
            .collect();
        let after = self.graph.graph.pose(node).unwrap_or(pending.before);
        self.graph.trim(
            self.config.graph.max_stored,
            self.config.graph.eviction,
            self.config.graph.window,
            self.config.step_scale_m,
        );
        let c = crate::geometry::lie::se3_log(&(after * pending.before.inverse()));
        update.correction_rad = Vector3::new(c[0], c[1], c[2]).norm();
        update.correction_m = (after.translation.vector - pending.before.translation.vector).norm();
        self.graph.totals.keyframes += 1;
        self.graph.totals.window_edges += u64::from(update.window_edges);
        self.graph.totals.loop_edges += u64::from(update.loop_edges);
        self.graph.totals.place_edges += u64::from(update.place_edges);
        self.graph.totals.rejected += u64::from(update.rejected);
        GraphCorrection {
            map: pending.map,
            serial: pending.serial,
            frame_index: pending.frame_index,
            world_from_keyframe: after,
            update,
            keyframe_poses,
            totals: self.graph.totals,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    /// A store of keyframes at these x positions (metres), in this order, each linked to the
    /// one before.
    fn store_at(xs: &[f64]) -> KeyframeGraph {
        let mut g = KeyframeGraph::default();
        let mut previous = None;
        for (i, &x) in xs.iter().enumerate() {
            let pose = Pose::from_parts(Translation3::new(x, 0.0, 0.0), Default::default());
            let node = g.graph.add_node(pose, i == 0).unwrap();
            if let Some(p) = previous {
                let measured = pose.inverse() * g.graph.pose(p).unwrap();
                g.graph
                    .add_edge(p, node, measured, Matrix6::identity(), None)
                    .unwrap();
            }
            previous = Some(node);
            g.nodes.insert(i as u64, node);
            g.stored.push_back(StoredKeyframe {
                serial: i as u64,
                frame_index: i,
                node,
                points: Vec::new(),
                thumbnail: None,
            });
        }
        g
    }

    fn serials(g: &KeyframeGraph) -> Vec<u64> {
        g.stored.iter().map(|k| k.serial).collect()
    }

    #[test]
    fn a_full_store_drops_the_oldest_or_the_most_redundant_keyframe() {
        // Keyframe 3 is 1 mm from keyframe 2 (a revisit), the others 1 m apart.
        let xs = [0.0, 1.0, 2.0, 2.001, 3.0, 4.0, 5.0];
        let mut g = store_at(&xs);
        g.trim(6, StoreEviction::Oldest, 2, 0.05);
        assert_eq!(serials(&g), vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(g.graph.node_count(), 6);
        let mut g = store_at(&xs);
        g.trim(6, StoreEviction::Coverage, 2, 0.05);
        assert_eq!(
            serials(&g),
            vec![0, 1, 2, 4, 5, 6],
            "the newer of the closest pair"
        );
        assert_eq!(g.graph.node_count(), 6);
        assert!(!g.nodes.contains_key(&3));
        // The chain is bridged over the removed node: one component, held by the first.
        let report = g.graph.optimise(&PoseGraphOptions::default()).unwrap();
        assert!(report.gauge_nodes.is_empty());
        // Neither the first nor the `window` newest go, even when they are the closest.
        let mut g = store_at(&[0.0, 0.0005, 2.0, 3.0, 4.0, 4.0005]);
        g.trim(5, StoreEviction::Coverage, 2, 0.05);
        assert_eq!(serials(&g), vec![0, 2, 3, 4, 5]);
        // Too few keyframes outside the protected ones: the oldest goes.
        let mut g = store_at(&[0.0, 1.0, 1.0]);
        g.trim(2, StoreEviction::Coverage, 2, 0.05);
        assert_eq!(serials(&g), vec![1, 2]);
    }
}
