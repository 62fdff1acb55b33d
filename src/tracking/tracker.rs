//! Layer 3 of the tracker: the coarse-to-fine driver, the keyframe policy and the status.
//!
//! Per frame: the pose is initialised from the motion model (previous pose, or constant
//! velocity `T_k = T_{k-1} (T_{k-2}^-1 T_{k-1})`), then optimised from the coarsest pyramid
//! level to the finest. At the coarsest level a rotation-only stage (3 DoF, as the paper:
//! rotation dominates the image motion of a far surface) precedes the full stage. Each stage
//! iterates [`linearise`] and solves the damped normal equations on the mean-normalised
//! system: Levenberg-Marquardt (Marquardt's `diag(H)` scaling; `lambda` x4 on rejection,
//! /4 on acceptance) or, for the original, undamped Gauss-Newton that ends at the first cost
//! increase. A stage ends at its iteration cap, when the step (rad + m / `step_scale_m`) or
//! the relative cost decrease falls below the level's thresholds.
//!
//! The status of the frame comes from the finest level's statistics: too few valid
//! residuals, a low inlier ratio, a large RMS residual, an implausible brightness gain or an
//! ill-conditioned Hessian mean `Lost`; milder versions mean `Degraded`. A frame lost (or
//! degraded) from the prediction is aligned once more from the last trusted pose, a frame
//! still lost then against the keyframe before the current one (`retry_from_last_pose`,
//! `retry_degraded`, `fallback_keyframe`). A lost frame keeps
//! the motion-model pose and, if it has depth, becomes the new keyframe (re-anchoring, marked
//! in the result), so the tracker recovers instead of drifting silently.

use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::geometry::lie::{pose_is_finite, renormalised, se3_exp};
use crate::geometry::{PinholeCamera, Pose, Vector6};
use crate::image::{DepthImage, Rgb8Image};
use std::collections::BTreeMap;

use super::TrackingError;
use super::config::{KeyframePolicy, RobustLoss, StepControl, TrackerConfig};
use super::graph::{GraphCorrection, GraphJob, GraphOptimiser, GraphTotals, GraphUpdate};
use super::place::Thumbnail;
use super::pyramid::{FramePyramid, KeyPoint, Keyframe};
use super::step::{
    AffineBrightness, DepthTerm, Dofs, NormalEquations, PhotometricTerm, ResidualTerm, StepInputs,
    Vector8, linearise,
};

/// Below this mean cost the residual-growth keyframe criterion does not fire: noise and
/// interpolation alone give costs of a few units.
const MIN_GROWTH_COST: f64 = 10.0;

/// The shortest time between two poses that the speed gate allows for (a 60 Hz frame).
const MIN_GATE_INTERVAL_S: f64 = 1.0 / 60.0;

/// Robust loss of the depth residual, in units of `depth_sigma_m`.
const DEPTH_LOSS: RobustLoss = RobustLoss::Huber { k: 3.0 };

/// One frame handed to the tracker.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    /// Index in the sequence (the fixed keyframe interval counts it).
    pub frame_index: usize,
    /// Timestamp, seconds.
    pub timestamp_s: f64,
    /// Colour image, the camera's size.
    pub color: &'a Rgb8Image,
    /// Depth in metres (NaN invalid), needed for keyframes and the depth residual.
    pub depth_m: Option<&'a DepthImage>,
}

/// How well a frame was tracked.
/// Ordered from best to worst (`Ok < Degraded < Lost`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingStatus {
    /// Converged with enough inliers and a well-conditioned Hessian.
    Ok,
    /// Usable but suspicious: few inliers, high residual or poor conditioning.
    Degraded,
    /// Not trusted: the pose is the motion-model prediction.
    Lost,
}

/// The result of tracking one frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrackResult {
    /// Frame index.
    pub frame_index: usize,
    /// Timestamp, seconds.
    pub timestamp_s: f64,
    /// The estimated pose.
    #[serde(skip)]
    pub world_from_camera: Pose,
    /// Status.
    pub status: TrackingStatus,
    /// This frame became the keyframe.
    pub is_keyframe: bool,
    /// This frame became the keyframe because tracking was lost (re-anchoring).
    pub reanchored: bool,
    /// Lost (or degraded) when aligned from the motion model's prediction, this is the
    /// better alignment from the last trusted pose ([`TrackerConfig::retry_from_last_pose`]).
    pub retried: bool,
    /// Index of the keyframe this frame was tracked against (`None` for the first).
    pub keyframe_index: Option<usize>,
    /// Final mean cost at the finest level.
    pub cost: f64,
    /// Final RMS photometric residual, grey levels.
    pub rms_residual: f64,
    /// Valid photometric residuals at the finest level.
    pub valid: usize,
    /// Inliers at the finest level.
    pub inliers: usize,
    /// `inliers / reference points` at the finest level (see `Keyframe::reference_points`).
    pub inlier_ratio: f64,
    /// In-view points over the keyframe's reference points (at most 1).
    pub overlap: f64,
    /// Mean flow of the keyframe points, level-0 pixels.
    pub mean_flow_px: f64,
    /// Condition number of the Jacobi-scaled pose Hessian.
    pub condition: f64,
    /// Gauss-Newton iterations over all stages.
    pub iterations: u32,
    /// Estimated affine brightness relative to the keyframe.
    pub affine: AffineBrightness,
    /// The pose relative to the keyframe it was tracked against (identity for a keyframe):
    /// with the keyframe graph, `keyframe_poses()[keyframe] * keyframe_from_camera` is the
    /// frame's drift-corrected pose once the graph has moved that keyframe.
    #[serde(skip)]
    pub keyframe_from_camera: Pose,
    /// What the keyframe graph did, when this frame became a keyframe with the graph on.
    pub graph: Option<GraphUpdate>,
}

/// The photometric keyframe tracker. Owns every per-frame buffer.
#[derive(Debug)]
pub struct Tracker {
    config: TrackerConfig,
    camera: PinholeCamera,
    current: FramePyramid,
    /// The frame index whose grey and gradients `current` holds (the frame tracked last),
    /// `None` once it was swapped into a keyframe or rebuilt.
    current_frame: Option<usize>,
    keyframe: Keyframe,
    has_keyframe: bool,
    keyframe_age: u32,
    keyframe_first_cost: Option<f64>,
    previous: Option<Pose>,
    before_previous: Option<Pose>,
    previous_t_s: f64,
    before_previous_t_s: f64,
    affine: AffineBrightness,
    keyframe_wanted: bool,
    /// The keyframe graph when it runs in the tracker (`graph.on_worker` off).
    graph: GraphOptimiser,
    last_graph_update: Option<GraphUpdate>,
    /// A graph update finished since the last result was returned.
    graph_update_ready: bool,
    /// The map number (a reset starts a new one) and the serial of the next keyframe in it.
    map: u64,
    next_serial: u64,
    /// Serial of the current keyframe.
    keyframe_serial: Option<u64>,
    /// Poses of the keyframes not yet corrected by the graph, in the tracker's current frame
    /// (each adopted correction moves them), by serial: the newest is the parent of the next
    /// keyframe.
    live_poses: BTreeMap<u64, (usize, Pose)>,
    /// The latest pose of every keyframe of the map by frame index.
    keyframe_poses: BTreeMap<usize, Pose>,
    /// Graph totals as of the last adopted correction.
    graph_totals: GraphTotals,
    /// With `graph.on_worker`: the new keyframe's job, until taken.
    outbox: Option<GraphJob>,
    /// Pyramids handed back by the graph worker, reused for the next keyframes.
    spare_pyramids: Vec<FramePyramid>,
    /// The keyframe before the current one (its points and pose): a frame lost against a new
    /// keyframe is tried against it once more. Live, keyframes come from depth that arrives
    /// late, so the newest keyframe is several frames behind the image, and under load (the
    /// depth network slower) the first frames tracked against it failed where the previous
    /// keyframe, tracked frame after frame, still held (`edam track-live`: 35 of 600 Hamlyn
    /// frames lost at 8 frames of depth latency).
    fallback: Option<FallbackKeyframe>,
    /// Frames tracked against the fallback keyframe.
    fallbacks: u64,
    /// Frames lost (or degraded) from the prediction that came out better when aligned from
    /// the last pose ([`TrackerConfig::retry_from_last_pose`]).
    retries_held: u64,
    /// The newest tracked frame was lost: the motion model's poses are older than it.
    last_lost: bool,
    /// Counts the keyframes made (and resets): a keyframe built away from the tracker
    /// ([`Tracker::take_tracked_frame`]) is installed only if none was made meanwhile.
    keyframe_generation: u64,
    /// Graph corrections adopted, and the product of their rigid moves of the tracker's frame
    /// (newest on the left): what a keyframe built meanwhile must be moved by.
    moves_adopted: u64,
    world_moved: Pose,
    /// Counts the motion model's restarts (anchors, re-anchors).
    anchors: u64,
    /// Late keyframes re-aligned with their depth, and those whose re-alignment was refused
    /// (`refine_late_keyframes`).
    late_refined: u64,
    late_refine_refused: u64,
    last_refinement: Option<LateRefinement>,
    /// The index of the newest frame given to `track`: a late keyframe's age starts at the
    /// frames tracked since its own frame.
    newest_index: Option<usize>,
}

/// The frame given to the last [`Tracker::track`] call, taken out of the tracker to be made a
/// keyframe on another thread ([`TrackedFrame::into_keyframe`]) while the tracker goes on
/// with the next frames; [`Tracker::install_keyframe`] makes it the keyframe between two
/// frames. Live, the build (a depth transfer and the point selection, 15-50 ms) is then not
/// in the next image's wait.
/// An older frame (one whose depth came late, [`Tracker::frame_for_keyframe`]) is one too:
/// its pyramid is then built from scratch.
#[derive(Debug)]
pub struct TrackedFrame {
    frame_index: usize,
    timestamp_s: f64,
    world_from_camera: Pose,
    pyramid: FramePyramid,
    /// `pyramid` holds the frame's grey and gradients (else it is a spare to build in).
    built: bool,
    camera: PinholeCamera,
    ticket: Ticket,
    /// For an older frame with `refine_late_keyframes`: the keyframe to re-align it against.
    reference: Option<LateReference>,
}

/// A keyframe's points, pose and brightness model as a late frame was taken: what
/// [`TrackedFrame::into_keyframe`] re-aligns it against, away from the tracker.
#[derive(Debug, Clone)]
struct LateReference {
    points: Vec<Vec<KeyPoint>>,
    reference_points: usize,
    world_from_keyframe: Pose,
    affine: AffineBrightness,
}

/// A keyframe to re-align a late frame against ([`LateReference`], or the tracker's own).
#[derive(Clone, Copy)]
struct RefineAgainst<'a> {
    points: &'a [Vec<KeyPoint>],
    reference_points: usize,
    world_from_keyframe: Pose,
    affine: AffineBrightness,
}

impl RefineAgainst<'_> {
    /// A copy to hand to another thread.
    fn to_owned(self) -> LateReference {
        LateReference {
            points: self.points.to_vec(),
            reference_points: self.reference_points,
            world_from_keyframe: self.world_from_keyframe,
            affine: self.affine,
        }
    }
}

impl LateReference {
    fn against(&self) -> RefineAgainst<'_> {
        RefineAgainst {
            points: &self.points,
            reference_points: self.reference_points,
            world_from_keyframe: self.world_from_keyframe,
            affine: self.affine,
        }
    }
}

/// What the tracker looked like when a frame was taken: the install checks it.
#[derive(Debug, Clone, Copy)]
struct Ticket {
    map: u64,
    anchors: u64,
    keyframe_generation: u64,
    moves_adopted: u64,
    world_moved: Pose,
}

/// A keyframe built by [`TrackedFrame::into_keyframe`], for [`Tracker::install_keyframe`].
#[derive(Debug)]
pub struct PreparedKeyframe {
    keyframe: Keyframe,
    points: usize,
    ticket: Ticket,
    /// Re-aligned with its depth (`None`: not tried).
    refined: Option<LateRefinement>,
}

impl PreparedKeyframe {
    /// Its frame index.
    pub fn frame_index(&self) -> usize {
        self.keyframe.frame_index
    }

    /// Its pose (in the tracker's frame when it was taken): the tracked pose, or the
    /// re-aligned one ([`TrackerConfig::refine_late_keyframes`]).
    pub fn world_from_keyframe(&self) -> Pose {
        self.keyframe.world_from_keyframe
    }

    /// Gives its pyramid back (for [`Tracker::recycle_pyramid`]) when it is not installed.
    pub fn into_pyramid(self) -> FramePyramid {
        self.keyframe.pyramid
    }
}

impl TrackedFrame {
    /// Gives its pyramid back (for [`Tracker::recycle_pyramid`]) when it is not made a
    /// keyframe.
    pub fn into_pyramid(self) -> FramePyramid {
        self.pyramid
    }

    /// The frame made a keyframe with `depth_m` (its camera's size) and `color` (the frame's
    /// own image, for the border and highlight masks): the depth is added to its pyramid (or
    /// the pyramid built, for an older frame) and the points are selected with `config` (the
    /// tracker's). No tracker is needed, so this runs on any thread.
    pub fn into_keyframe(
        self,
        config: &TrackerConfig,
        color: &Rgb8Image,
        depth_m: &DepthImage,
    ) -> Result<PreparedKeyframe, TrackingError> {
        let TrackedFrame {
            frame_index,
            timestamp_s,
            world_from_camera,
            mut pyramid,
            built,
            camera,
            ticket,
            reference,
        } = self;
        check_depth_size(color, depth_m)?;
        if built {
            pyramid.add_depth(depth_m)?;
        } else {
            pyramid.build(&camera, color, Some(depth_m), config.levels)?;
        }
        let refined = reference.and_then(|r| {
            refine_with_depth(
                config,
                &pyramid,
                r.against(),
                frame_index,
                timestamp_s,
                world_from_camera,
            )
        });
        let mut keyframe = Keyframe::default();
        keyframe.frame_index = frame_index;
        keyframe.timestamp_s = timestamp_s;
        keyframe.world_from_keyframe = refined
            .and_then(|r| r.accepted.then_some(r.pose))
            .unwrap_or(world_from_camera);
        keyframe.pyramid = pyramid;
        let points = keyframe.select_points(config, color)?;
        Ok(PreparedKeyframe {
            keyframe,
            points,
            ticket,
            refined,
        })
    }
}

/// What re-aligning a late keyframe with its depth did
/// ([`TrackerConfig::refine_late_keyframes`], [`Tracker::take_late_refinement`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LateRefinement {
    /// The alignment was `Ok`: the keyframe is at `pose`, not at its tracked pose.
    pub accepted: bool,
    /// The re-aligned pose (in the tracker's frame when the frame was taken).
    pub pose: Pose,
    /// How far it lies from the tracked pose: translation, metres ...
    pub moved_m: f64,
    /// ... and rotation, radians.
    pub moved_rad: f64,
}

/// A frame tracked without its depth (at `world_from_camera`), re-aligned against the
/// `reference` keyframe now that `current` holds its depth: photometric and depth terms, from
/// the tracked pose, as [`Tracker::track`] aligns a frame that comes with depth. Accepted
/// when that alignment is `Ok` by the status thresholds (else the tracked pose is kept). The
/// speed gate is not applied: the tracker's motion model is newer than the frame. `None` for
/// a non-finite tracked pose.
fn refine_with_depth(
    config: &TrackerConfig,
    current: &FramePyramid,
    reference: RefineAgainst<'_>,
    frame_index: usize,
    timestamp_s: f64,
    world_from_camera: Pose,
) -> Option<LateRefinement> {
    if !pose_is_finite(&world_from_camera) {
        return None;
    }
    let (current_from_keyframe, affine, stats, condition, iterations) = Aligner { config }
        .optimise_against(
            current,
            reference.points,
            world_from_camera.inverse() * reference.world_from_keyframe,
            reference.affine,
            true,
            0,
        );
    let pose = renormalised(reference.world_from_keyframe * current_from_keyframe.inverse());
    let mut result = blank_result(frame_index, timestamp_s, pose);
    fill_statistics(
        &mut result,
        &stats,
        reference.reference_points,
        condition,
        iterations,
        affine,
    );
    let moved = world_from_camera.inverse() * pose;
    Some(LateRefinement {
        accepted: statistics_status(&config.status, &result, &pose) == TrackingStatus::Ok,
        pose,
        moved_m: moved.translation.vector.norm(),
        moved_rad: moved.rotation.angle(),
    })
}

/// A result with no statistics yet (lost, infinite costs) at `pose`.
fn blank_result(frame_index: usize, timestamp_s: f64, pose: Pose) -> TrackResult {
    TrackResult {
        frame_index,
        timestamp_s,
        world_from_camera: pose,
        status: TrackingStatus::Lost,
        is_keyframe: false,
        reanchored: false,
        retried: false,
        keyframe_index: None,
        cost: f64::INFINITY,
        rms_residual: f64::INFINITY,
        valid: 0,
        inliers: 0,
        inlier_ratio: 0.0,
        overlap: 0.0,
        mean_flow_px: 0.0,
        condition: f64::INFINITY,
        iterations: 0,
        affine: AffineBrightness::default(),
        keyframe_from_camera: Pose::identity(),
        graph: None,
    }
}

/// The status an alignment's statistics give (everything [`Tracker::track`] checks but the
/// speed gate).
fn statistics_status(
    s: &super::config::StatusThresholds,
    r: &TrackResult,
    pose: &Pose,
) -> TrackingStatus {
    if !pose_is_finite(pose)
        || r.valid < s.min_valid_points
        || r.inlier_ratio < s.lost_inlier_ratio
        || r.condition.is_nan()
        || r.condition >= 10.0 * s.degraded_condition
        || r.affine.log_gain.abs() > s.max_gain_ratio.ln()
        || r.rms_residual.is_nan()
        || r.rms_residual >= s.lost_rms_residual
    {
        TrackingStatus::Lost
    } else if r.inlier_ratio < s.degraded_inlier_ratio
        || r.rms_residual > s.degraded_rms_residual
        || r.condition > s.degraded_condition
    {
        TrackingStatus::Degraded
    } else {
        TrackingStatus::Ok
    }
}

/// `depth_m` has `color`'s size (the frame's: depth is per pixel of its image).
fn check_depth_size(color: &Rgb8Image, depth_m: &DepthImage) -> Result<(), TrackingError> {
    if depth_m.size() == color.size() {
        return Ok(());
    }
    Err(TrackingError::SizeMismatch {
        what: "depth image",
        expected_width: color.width(),
        expected_height: color.height(),
        got_width: depth_m.width(),
        got_height: depth_m.height(),
    })
}

/// `keyframe` as the fallback, with `points` (its points) and `affine` (the brightness of the
/// frames tracked against it).
fn fallback_of(
    keyframe: &Keyframe,
    points: Vec<Vec<KeyPoint>>,
    affine: AffineBrightness,
) -> FallbackKeyframe {
    FallbackKeyframe {
        frame_index: keyframe.frame_index,
        world_from_keyframe: keyframe.world_from_keyframe,
        points,
        reference_points: keyframe.reference_points,
        affine,
    }
}

/// What tracking against an earlier keyframe needs.
#[derive(Debug, Clone)]
struct FallbackKeyframe {
    frame_index: usize,
    world_from_keyframe: Pose,
    points: Vec<Vec<KeyPoint>>,
    reference_points: usize,
    affine: AffineBrightness,
}

impl Tracker {
    /// A tracker for images of `camera`'s size.
    pub fn new(camera: PinholeCamera, config: TrackerConfig) -> Result<Self, TrackingError> {
        config.validate()?;
        let finite = [camera.fx, camera.fy, camera.cx, camera.cy]
            .iter()
            .all(|v| v.is_finite());
        if !finite || camera.fx <= 0.0 || camera.fy <= 0.0 || camera.width < 8 || camera.height < 8
        {
            return Err(TrackingError::InvalidCamera {
                width: camera.width,
                height: camera.height,
            });
        }
        Ok(Self {
            camera,
            current: FramePyramid::new(),
            current_frame: None,
            keyframe: Keyframe::default(),
            has_keyframe: false,
            keyframe_age: 0,
            keyframe_first_cost: None,
            previous: None,
            before_previous: None,
            previous_t_s: f64::NAN,
            before_previous_t_s: f64::NAN,
            affine: AffineBrightness::default(),
            keyframe_wanted: false,
            graph: GraphOptimiser::new(camera, config.clone()),
            config,
            last_graph_update: None,
            graph_update_ready: false,
            map: 0,
            next_serial: 0,
            keyframe_serial: None,
            live_poses: BTreeMap::new(),
            keyframe_poses: BTreeMap::new(),
            graph_totals: GraphTotals::default(),
            outbox: None,
            spare_pyramids: Vec::new(),
            fallback: None,
            fallbacks: 0,
            retries_held: 0,
            last_lost: false,
            keyframe_generation: 0,
            moves_adopted: 0,
            world_moved: Pose::identity(),
            anchors: 0,
            late_refined: 0,
            late_refine_refused: 0,
            last_refinement: None,
            newest_index: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// The current keyframe, if any.
    pub fn keyframe(&self) -> Option<&Keyframe> {
        self.has_keyframe.then_some(&self.keyframe)
    }

    /// Whether the tracker would make a new keyframe if it had depth: the keyframe policy
    /// fired on a frame without depth, tracking was lost, or there is no keyframe yet. A live
    /// pipeline, where depth arrives later than the image, answers it with
    /// [`Tracker::promote_keyframe`].
    pub fn wants_keyframe_now(&self) -> bool {
        self.keyframe_wanted || !self.has_keyframe
    }

    /// Keeps wanting a keyframe with measured depth although the current one was just made
    /// (one whose depth was carried over from the keyframe before it: it refreshes the
    /// reference image but measured nothing new).
    pub fn want_keyframe(&mut self) {
        self.keyframe_wanted = true;
    }

    /// Makes an already tracked frame the keyframe, at the pose it was tracked at: for depth
    /// that arrives after its image was tracked. With
    /// [`TrackerConfig::refine_late_keyframes`] that pose is first re-aligned against the
    /// current keyframe with the depth ([`Tracker::late_refinements`] counts it; the
    /// keyframe's pose, [`Tracker::keyframe`], is the one it got). The motion model is not
    /// touched. Returns
    /// false (and keeps the old keyframe) when the frame has no depth or too few usable
    /// points.
    pub fn promote_keyframe(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
    ) -> Result<bool, TrackingError> {
        self.promote(frame, world_from_camera, true, false, true)
    }

    /// [`Tracker::promote_keyframe`] for the frame given to the last [`Tracker::track`] call
    /// (the same index and colour, as when late depth is moved into the newest frame): its
    /// grey and gradient pyramid is reused and only the depth is added (a rebuild doubled the
    /// cost of such a keyframe on the tracking thread). Another frame is built as usual. It
    /// is re-aligned with that depth as `promote_keyframe` re-aligns a late frame.
    pub fn promote_tracked_frame(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
    ) -> Result<bool, TrackingError> {
        self.promote(frame, world_from_camera, true, true, true)
    }

    /// Makes the frame given to the last [`Tracker::track`] call (as
    /// [`Tracker::promote_tracked_frame`]) the tracker's keyframe with depth that was not
    /// measured for it but moved into it from the current keyframe (a live tracker starved of
    /// depth). Unlike [`Tracker::promote_keyframe`] it is no keyframe of the map: it gets no
    /// graph serial and no graph job. Its depth is the old keyframe's, so an alignment to that
    /// keyframe would agree with itself by construction and pass as a strong edge, and a
    /// worker's job for it is time the depth network needs; the next measured keyframe enters
    /// the graph relative to the last graph keyframe, through the tracked poses. Returns
    /// false (and drops the old keyframe) as [`Tracker::promote_keyframe`] does.
    pub fn promote_carried_keyframe(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
    ) -> Result<bool, TrackingError> {
        self.promote(frame, world_from_camera, false, true, false)
    }

    /// `last_tracked`: the caller says `frame` is the one the last `track` call had (same
    /// colour); the index must match as well for the pyramid to be reused. `refine`: a frame
    /// tracked without the depth it now has, re-aligned with it first
    /// ([`TrackerConfig::refine_late_keyframes`]).
    fn promote(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
        in_graph: bool,
        last_tracked: bool,
        refine: bool,
    ) -> Result<bool, TrackingError> {
        let Some(depth) = frame.depth_m else {
            return Ok(false);
        };
        check_depth_size(frame.color, depth)?;
        if !pose_is_finite(&world_from_camera) {
            return Ok(false);
        }
        let had_keyframe = self.has_keyframe;
        if last_tracked && self.current_frame == Some(frame.frame_index) {
            // The frame tracked last: its grey and gradient pyramid is built, only the depth
            // is new.
            self.current.add_depth(depth)?;
        } else {
            self.current_frame = None;
            self.current
                .build(&self.camera, frame.color, Some(depth), self.config.levels)?;
        }
        let mut refined = None;
        let mut world_from_camera = world_from_camera;
        if refine && let Some(reference) = self.late_reference() {
            let pose = refine_with_depth(
                &self.config,
                &self.current,
                reference,
                frame.frame_index,
                frame.timestamp_s,
                world_from_camera,
            );
            if let Some(r) = pose
                && r.accepted
            {
                world_from_camera = r.pose;
            }
            refined = pose;
        }
        let ok = self.make_keyframe_in(frame, world_from_camera, in_graph)?;
        if ok {
            self.count_refinement(refined);
            self.age_late_keyframe();
        }
        // On failure make_keyframe has already dropped the old keyframe (its pyramid was
        // swapped out), so the tracker waits for the next frame with depth.
        if ok {
            self.keyframe_wanted = false;
            if !had_keyframe || self.last_lost {
                // A first anchor, or a re-anchor after a loss: the motion model starts here,
                // at rest. (After a loss its last trusted poses are older than the anchor,
                // which is itself their extrapolation: predicting from them put the next
                // frames so far off the anchor that no point of it was in view.)
                self.restart_motion(self.keyframe.world_from_keyframe, frame.timestamp_s);
            }
        }
        Ok(ok)
    }

    /// Runs the tracker once on a synthetic view of a textured plane 50 mm away (a keyframe,
    /// then one frame tracked against it with the texture moved), then forgets it all
    /// ([`Tracker::reset`]). The buffers a first keyframe and a first tracked frame allocate
    /// and touch then exist, so that the first real ones cost what later ones do: cold, they
    /// took 2-5x (`edam track` on Hamlyn: 49 ms for the first keyframe, 35 for the first
    /// tracked frame, against 21-29 and 6-13 later), and on a slow CPU the first poses of a
    /// live run waited 150-180 ms behind them. What is tracked next is unchanged (tested).
    pub fn warm_up(&mut self) -> Result<(), TrackingError> {
        let (w, h) = (self.camera.width, self.camera.height);
        let texture = |shift: f32| {
            let mut image = Rgb8Image::new(w, h, [0; 3]);
            for (i, p) in image.data_mut().iter_mut().enumerate() {
                let x = (i % w as usize) as f32 + shift;
                let y = (i / w as usize) as f32;
                let v = 128.0
                    + 50.0 * (0.31 * x).sin() * (0.23 * y).cos()
                    + 30.0 * (0.07 * (x + 2.0 * y)).sin();
                let g = v.clamp(0.0, 255.0) as u8;
                *p = [g, g, g];
            }
            image
        };
        let depth_m = DepthImage::new(w, h, 0.05);
        let (first, second) = (texture(0.0), texture(1.5));
        self.track(&FrameInput {
            frame_index: 0,
            timestamp_s: 0.0,
            color: &first,
            depth_m: Some(&depth_m),
        })?;
        self.track(&FrameInput {
            frame_index: 1,
            timestamp_s: 1.0 / 30.0,
            color: &second,
            depth_m: None,
        })?;
        self.reset();
        Ok(())
    }

    /// Forgets all state (the next frame with depth starts a new map at the identity).
    pub fn reset(&mut self) {
        self.current_frame = None;
        self.newest_index = None;
        self.keyframe_wanted = false;
        self.has_keyframe = false;
        self.previous = None;
        self.before_previous = None;
        self.affine = AffineBrightness::default();
        self.graph.clear();
        self.graph_update_ready = false;
        // A new map: corrections of the old one still in flight are ignored, and a worker's
        // optimiser forgets its graph on the first job of the new map.
        self.map += 1;
        self.next_serial = 0;
        self.keyframe_serial = None;
        self.live_poses.clear();
        self.keyframe_poses.clear();
        self.graph_totals = GraphTotals::default();
        self.outbox = None;
        self.fallback = None;
        self.keyframe_generation += 1;
    }

    /// The latest pose of every keyframe of the current map by frame index: with the keyframe
    /// graph on, these are the drift-corrected poses (they change as the graph is optimised).
    pub fn keyframe_poses(&self) -> &BTreeMap<usize, Pose> {
        &self.keyframe_poses
    }

    /// Runs the current keyframe's pending alignments and optimises the graph now (at the end
    /// of a sequence, so that the last keyframe's edges count).
    pub fn flush_graph(&mut self) {
        self.finish_graph();
        self.graph_update_ready = false;
    }

    /// Totals of the keyframe graph over this map (as of the last correction adopted).
    pub fn graph_totals(&self) -> GraphTotals {
        self.graph_totals
    }

    /// Frames so far that were lost against the current keyframe and tracked against the one
    /// before it.
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks
    }

    /// Frames so far that were lost (or degraded) when aligned from the prediction and came
    /// out better when aligned from the last trusted pose
    /// ([`TrackerConfig::retry_from_last_pose`], [`TrackerConfig::retry_degraded`]).
    pub fn retries_held(&self) -> u64 {
        self.retries_held
    }

    /// Late keyframes re-aligned with their depth before they became keyframes, and those
    /// whose re-alignment was not `Ok` (kept at the tracked pose), so far
    /// ([`TrackerConfig::refine_late_keyframes`]).
    pub fn late_refinements(&self) -> (u64, u64) {
        (self.late_refined, self.late_refine_refused)
    }

    /// A keyframe made of an older frame (late depth) is as old as the frames tracked since
    /// that frame: the keyframe interval counts from the frame, not from the install. Counted
    /// from the install, live keyframes (depth 3 frames late) were 9 frames apart where the
    /// policy asks for 5, and the frames tracked against them had twice the image motion.
    fn age_late_keyframe(&mut self) {
        let age = self
            .newest_index
            .map_or(0, |n| n.saturating_sub(self.keyframe.frame_index));
        self.keyframe_age = u32::try_from(age).unwrap_or(u32::MAX);
    }

    fn count_refinement(&mut self, refined: Option<LateRefinement>) {
        match refined {
            Some(r) if r.accepted => self.late_refined += 1,
            Some(_) => self.late_refine_refused += 1,
            None => {}
        }
        if refined.is_some() {
            self.last_refinement = refined;
        }
    }

    /// What the newest late keyframe's re-alignment did, once (`None` after it was taken,
    /// or when none was tried since).
    pub fn take_late_refinement(&mut self) -> Option<LateRefinement> {
        self.last_refinement.take()
    }

    /// The current keyframe as a late frame's re-alignment reference, when
    /// `refine_late_keyframes` applies (a keyframe, not lost since, depth residual on).
    fn late_reference(&self) -> Option<RefineAgainst<'_>> {
        (self.config.refine_late_keyframes
            && self.config.depth_residual
            && self.has_keyframe
            && !self.last_lost)
            .then_some(RefineAgainst {
                points: &self.keyframe.points,
                reference_points: self.keyframe.reference_points,
                world_from_keyframe: self.keyframe.world_from_keyframe,
                affine: self.affine,
            })
    }

    /// The serial number (0, 1, ... in the current map) of the current keyframe.
    pub fn keyframe_serial(&self) -> Option<u64> {
        self.keyframe_serial
    }

    /// With `graph.on_worker`: the newest keyframe's graph job, to run with a
    /// [`GraphOptimiser`] (on another thread) and hand back with
    /// [`Tracker::adopt_graph_correction`]. Take it after every frame: a keyframe whose job is
    /// not taken before the next keyframe is made never joins the graph.
    pub fn take_graph_job(&mut self) -> Option<GraphJob> {
        self.outbox.take()
    }

    /// Gives a pyramid back (from a finished [`GraphJob`]) for the next keyframes to reuse.
    pub fn recycle_pyramid(&mut self, pyramid: FramePyramid) {
        if self.spare_pyramids.len() < 2 {
            self.spare_pyramids.push(pyramid);
        }
    }

    /// Adopts a graph correction, between two frames: the whole live frame of the tracker
    /// (the current keyframe, the keyframes still waiting for the graph, the motion model) is
    /// moved rigidly by the correction of the corrected keyframe,
    /// `world_from_keyframe (graph) * world_from_keyframe (tracker)^-1`, so tracking continues
    /// relative to the corrected
    /// keyframe and nothing relative changes. Returns that rigid move (poses the caller holds
    /// in the tracker's frame, such as recently tracked frames, should move with it), or
    /// `None` for a correction of an old map (before a reset), which is ignored. Corrections
    /// must come in the order the jobs were taken.
    pub fn adopt_graph_correction(&mut self, correction: &GraphCorrection) -> Option<Pose> {
        if correction.map != self.map {
            return None;
        }
        for k in &correction.keyframe_poses {
            self.keyframe_poses
                .insert(k.frame_index, k.world_from_keyframe);
        }
        self.graph_totals = correction.totals;
        self.last_graph_update = Some(correction.update);
        self.graph_update_ready = true;
        let Some(&(_, tracked)) = self.live_poses.get(&correction.serial) else {
            return Some(Pose::identity());
        };
        let moved = renormalised(correction.world_from_keyframe * tracked.inverse());
        // The corrected keyframe is no longer live; the newer ones move with it.
        self.live_poses = self
            .live_poses
            .split_off(&correction.serial)
            .into_iter()
            .map(|(serial, (frame, pose))| (serial, (frame, renormalised(moved * pose))))
            .collect();
        if let Some(entry) = self.live_poses.get_mut(&correction.serial) {
            entry.1 = correction.world_from_keyframe;
        }
        // Keep the newest (the next keyframe's parent); the older corrected ones can go.
        let newest = self.live_poses.keys().next_back().copied();
        self.live_poses
            .retain(|&s, _| s > correction.serial || Some(s) == newest);
        for (_, (frame, pose)) in self.live_poses.iter() {
            self.keyframe_poses.insert(*frame, *pose);
        }
        self.keyframe_poses
            .insert(correction.frame_index, correction.world_from_keyframe);
        if self.has_keyframe {
            self.keyframe.world_from_keyframe =
                renormalised(moved * self.keyframe.world_from_keyframe);
        }
        if let Some(f) = self.fallback.as_mut() {
            f.world_from_keyframe = renormalised(moved * f.world_from_keyframe);
        }
        self.previous = self.previous.map(|p| renormalised(moved * p));
        self.before_previous = self.before_previous.map(|p| renormalised(moved * p));
        self.moves_adopted += 1;
        self.world_moved = renormalised(moved * self.world_moved);
        Some(moved)
    }

    /// What the keyframe graph did for the most recent keyframe (`None` before the first, or
    /// with the graph off).
    pub fn last_graph_update(&self) -> Option<GraphUpdate> {
        self.last_graph_update
    }

    fn predicted_pose(&self, timestamp_s: f64) -> Pose {
        match (self.previous, self.before_previous) {
            (Some(p), Some(pp)) if self.config.constant_velocity => {
                // Constant velocity from the last two *trusted* poses, as a rate, applied over
                // the time since the last one: frames lost on the way (a lossy link, a busy
                // node, a lost frame) then neither halve the prediction nor compound it. The
                // extrapolation is capped at three of the last intervals: beyond that the
                // motion is unknown and the last pose is the best guess.
                let step = pp.inverse() * p;
                let dt_prev = self.previous_t_s - self.before_previous_t_s;
                let dt = timestamp_s - self.previous_t_s;
                if !(dt_prev > 0.0 && dt.is_finite()) {
                    return p * step;
                }
                let ratio = dt / dt_prev;
                if (ratio - 1.0).abs() < 1e-3 {
                    p * step
                } else if (0.0..=3.0).contains(&ratio) {
                    p * crate::geometry::lie::se3_exp(
                        &(crate::geometry::lie::se3_log(&step) * ratio),
                    )
                } else {
                    p
                }
            }
            (Some(p), _) => p,
            _ => Pose::identity(),
        }
    }

    /// Tracks one frame. Errors only on inputs that do not match the camera; tracking
    /// failure is a [`TrackingStatus`]. With the keyframe graph on, up to
    /// `graph.alignments_per_frame` of the current keyframe's pending alignments run after
    /// the frame (all at once when it is 0).
    pub fn track(&mut self, frame: &FrameInput<'_>) -> Result<TrackResult, TrackingError> {
        let mut result = self.track_frame(frame)?;
        let budget = match self.config.graph.alignments_per_frame {
            0 => usize::MAX,
            n => n,
        };
        self.advance_graph(budget);
        if std::mem::take(&mut self.graph_update_ready) {
            result.graph = self.last_graph_update;
        }
        Ok(result)
    }

    fn track_frame(&mut self, frame: &FrameInput<'_>) -> Result<TrackResult, TrackingError> {
        let use_depth_term = self.config.depth_residual && frame.depth_m.is_some();
        self.current_frame = None;
        self.current.build(
            &self.camera,
            frame.color,
            if use_depth_term { frame.depth_m } else { None },
            self.config.levels,
        )?;
        self.current_frame = Some(frame.frame_index);
        self.newest_index = Some(frame.frame_index);
        if let Some(d) = frame.depth_m {
            check_depth_size(frame.color, d)?;
        }
        let prediction = self.predicted_pose(frame.timestamp_s);
        let mut result = blank_result(frame.frame_index, frame.timestamp_s, prediction);
        if !self.has_keyframe {
            // First frame (or after a reset / a failed start): anchor here.
            let anchored = self.make_keyframe(frame, prediction)?;
            self.keyframe_wanted = !anchored;
            result.is_keyframe = anchored;
            result.status = if anchored {
                TrackingStatus::Ok
            } else {
                TrackingStatus::Lost
            };
            if anchored {
                result.cost = 0.0;
                result.rms_residual = 0.0;
                result.inlier_ratio = 1.0;
                result.overlap = 1.0;
                result.condition = 1.0;
            }
            self.push_pose(prediction, frame.timestamp_s);
            return Ok(result);
        }
        result.keyframe_index = Some(self.keyframe.frame_index);
        let (mut result, mut world_from_camera, mut current_from_keyframe, mut affine) =
            self.solve_against_keyframe(&result, prediction, use_depth_term);
        if (result.status == TrackingStatus::Lost
            || (result.status == TrackingStatus::Degraded && self.config.retry_degraded))
            && self.config.retry_from_last_pose
            // The prediction extrapolated (else it was the last pose: nothing new to try).
            && self.before_previous.is_some()
            && let Some(last) = self.previous
        {
            let (mut retry, pose, c_from_k, r_affine) =
                self.solve_against_keyframe(&result, last, use_depth_term);
            // Only a better status is taken: a wrong minimum can have the lower cost (its
            // points shrunk into one patch).
            if retry.status < result.status {
                self.retries_held += 1;
                retry.retried = true;
                result = retry;
                world_from_camera = pose;
                current_from_keyframe = c_from_k;
                affine = r_affine;
            }
        }
        self.keyframe_age += 1;
        if result.status == TrackingStatus::Lost
            && self.config.fallback_keyframe
            && let Some(f) = self.fallback.as_ref()
        {
            // Lost against the newest keyframe: the one before it may still hold.
            let (c_from_f, f_affine, f_stats, f_condition, f_iterations) = Aligner {
                config: &self.config,
            }
            .optimise_against(
                &self.current,
                &f.points,
                prediction.inverse() * f.world_from_keyframe,
                f.affine,
                use_depth_term,
                0,
            );
            let mut retry = result;
            fill_statistics(
                &mut retry,
                &f_stats,
                f.reference_points,
                f_condition,
                f_iterations,
                f_affine,
            );
            retry.keyframe_index = Some(f.frame_index);
            let pose = renormalised(f.world_from_keyframe * c_from_f.inverse());
            retry.status = self.classify(&retry, &pose);
            if retry.status != TrackingStatus::Lost {
                let mut result = retry;
                self.fallbacks += 1;
                // The current keyframe's affine model stays its own.
                if let Some(f) = self.fallback.as_mut() {
                    f.affine = f_affine;
                }
                result.world_from_camera = pose;
                result.keyframe_from_camera = c_from_f.inverse();
                // With depth this frame becomes the keyframe (it tracked); without, the pose
                // goes to the motion model as any tracked frame's.
                if frame.depth_m.is_some() {
                    result.is_keyframe = self.make_keyframe(frame, pose)?;
                    if result.is_keyframe {
                        result.world_from_camera = self.keyframe.world_from_keyframe;
                        result.keyframe_from_camera = Pose::identity();
                    }
                }
                // The newest keyframe did not hold: a fresher one is wanted.
                self.keyframe_wanted = !result.is_keyframe;
                self.last_lost = false;
                self.push_pose(result.world_from_camera, frame.timestamp_s);
                return Ok(result);
            }
        }
        if result.status == TrackingStatus::Lost {
            // Do not trust the estimate: keep the prediction and re-anchor if depth allows.
            result.world_from_camera = prediction;
            self.last_lost = true;
            if frame.depth_m.is_some() {
                result.reanchored = self.make_keyframe(frame, prediction)?;
                result.is_keyframe = result.reanchored;
                if result.reanchored {
                    // The keyframe graph may have placed it against older keyframes.
                    result.world_from_camera = self.keyframe.world_from_keyframe;
                    self.restart_motion(result.world_from_camera, frame.timestamp_s);
                }
            }
            self.keyframe_wanted = !result.is_keyframe;
            // A lost frame's pose is the prediction itself: feeding it back would extrapolate
            // an extrapolation. The motion model keeps the last trusted poses.
            return Ok(result);
        }
        result.world_from_camera = world_from_camera;
        result.keyframe_from_camera = current_from_keyframe.inverse();
        self.last_lost = false;
        self.affine = affine;
        if self.keyframe_first_cost.is_none() {
            self.keyframe_first_cost = Some(result.cost);
        }
        // Sticky: a wish made on a frame without depth holds until a keyframe is made.
        let wants = self.keyframe_wanted || self.wants_keyframe(frame.frame_index, &result);
        if frame.depth_m.is_some() && wants {
            result.is_keyframe = self.make_keyframe(frame, world_from_camera)?;
            if result.is_keyframe {
                result.world_from_camera = self.keyframe.world_from_keyframe;
                result.keyframe_from_camera = Pose::identity();
            }
        }
        self.keyframe_wanted = wants && !result.is_keyframe;
        self.push_pose(result.world_from_camera, frame.timestamp_s);
        Ok(result)
    }

    fn push_pose(&mut self, pose: Pose, timestamp_s: f64) {
        // Renormalise: products of unit quaternions drift off the unit sphere over thousands
        // of frames, and the wire format is validated against that.
        let pose = Pose::from_parts(
            pose.translation,
            nalgebra::UnitQuaternion::new_normalize(pose.rotation.into_inner()),
        );
        self.before_previous = self.previous;
        self.before_previous_t_s = self.previous_t_s;
        self.previous = Some(pose);
        self.previous_t_s = timestamp_s;
    }

    /// The motion model at rest at `pose`: the next prediction is `pose` itself.
    fn restart_motion(&mut self, pose: Pose, timestamp_s: f64) {
        self.previous = Some(pose);
        self.previous_t_s = timestamp_s;
        self.before_previous = None;
        self.before_previous_t_s = f64::NAN;
        self.last_lost = false;
        self.anchors += 1;
    }

    fn classify(&self, r: &TrackResult, pose: &Pose) -> TrackingStatus {
        let s = &self.config.status;
        // Motion from the last trusted pose, against what a camera can do in the time between.
        // The time is at least a 60 Hz frame's, so that stamps too close together (a driver's
        // or a test's, or equal ones) do not make every frame lost.
        let implausible = self.previous.as_ref().is_some_and(|previous| {
            let dt = (r.timestamp_s - self.previous_t_s).max(MIN_GATE_INTERVAL_S);
            let moved = previous.inverse() * pose;
            let too_far =
                s.max_speed_m_s > 0.0 && moved.translation.vector.norm() > s.max_speed_m_s * dt;
            let too_turned = s.max_angular_speed_rad_s > 0.0
                && moved.rotation.angle() > s.max_angular_speed_rad_s * dt;
            too_far || too_turned
        });
        if implausible {
            TrackingStatus::Lost
        } else {
            statistics_status(s, r, pose)
        }
    }

    fn wants_keyframe(&self, frame_index: usize, r: &TrackResult) -> bool {
        match self.config.keyframe {
            KeyframePolicy::FixedInterval { every } => frame_index.is_multiple_of(every as usize),
            KeyframePolicy::Adaptive {
                min_overlap,
                max_mean_flow_px,
                max_cost_growth,
                max_interval,
            } => {
                let grown = self
                    .keyframe_first_cost
                    .is_some_and(|c0| r.cost > max_cost_growth * c0.max(MIN_GROWTH_COST));
                self.keyframe_age >= max_interval
                    || r.overlap < min_overlap
                    || r.mean_flow_px > max_mean_flow_px
                    || grown
                    || r.status == TrackingStatus::Degraded
            }
        }
    }

    /// Makes the current frame the keyframe at `world_from_camera`; false when it has too
    /// few usable points (no depth, black or textureless).
    fn make_keyframe(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
    ) -> Result<bool, TrackingError> {
        self.make_keyframe_in(frame, world_from_camera, true)
    }

    /// [`Tracker::make_keyframe`]; with `in_graph` false the keyframe is the tracker's only
    /// (no serial, no graph job: [`Tracker::promote_carried_keyframe`]).
    fn make_keyframe_in(
        &mut self,
        frame: &FrameInput<'_>,
        world_from_camera: Pose,
        in_graph: bool,
    ) -> Result<bool, TrackingError> {
        let Some(depth) = frame.depth_m else {
            return Ok(false);
        };
        if !self.current.has_depth() {
            self.current.add_depth(depth)?;
        }
        // The previous keyframe's pending alignments need its images: finish them first. The
        // correction moves the tracker's frame, and the new keyframe's pose, tracked in the
        // old frame, with it.
        let moved = self.finish_graph();
        let world_from_camera = renormalised(moved * world_from_camera);
        if self.has_keyframe {
            // Cloned, not taken: the selection below refills the buffers in place.
            let points = self.keyframe.points.clone();
            self.fallback = Some(fallback_of(&self.keyframe, points, self.affine));
        }
        // Swap buffers so that neither pyramid reallocates.
        std::mem::swap(&mut self.current, &mut self.keyframe.pyramid);
        self.current_frame = None;
        self.keyframe.frame_index = frame.frame_index;
        self.keyframe.timestamp_s = frame.timestamp_s;
        self.keyframe.world_from_keyframe = world_from_camera;
        let n = self.keyframe.select_points(&self.config, frame.color)?;
        Ok(self.adopt_keyframe(n, in_graph))
    }

    /// The bookkeeping of a new keyframe in `self.keyframe` with `n` points at level 0: false
    /// (no keyframe) when too few; with `in_graph`, its serial and graph job.
    fn adopt_keyframe(&mut self, n: usize, in_graph: bool) -> bool {
        let ok = n >= self.config.status.min_valid_points;
        self.keyframe_generation += 1;
        self.has_keyframe = ok;
        self.keyframe_age = 0;
        self.keyframe_first_cost = None;
        self.affine = AffineBrightness::default();
        self.keyframe_serial = None;
        if !ok || !in_graph {
            return ok;
        }
        let frame_index = self.keyframe.frame_index;
        let world_from_camera = self.keyframe.world_from_keyframe;
        let serial = self.next_serial;
        self.next_serial += 1;
        self.keyframe_serial = Some(serial);
        self.keyframe_poses.insert(frame_index, world_from_camera);
        if self.config.graph.enabled {
            let parent = self.live_poses.last_key_value().map(|(&s, &(_, p))| (s, p));
            self.live_poses
                .insert(serial, (frame_index, world_from_camera));
            let on_worker = self.config.graph.on_worker;
            let thumbnail = if self.config.graph.place_candidates > 0 {
                Thumbnail::of_pyramid(&self.keyframe.pyramid)
            } else {
                None
            };
            let pyramid = if on_worker {
                // The tracker needs only the keyframe's points from here on: its pyramid goes
                // to the worker, and a spare takes its place.
                let spare = self.spare_pyramids.pop().unwrap_or_default();
                std::mem::replace(&mut self.keyframe.pyramid, spare)
            } else {
                FramePyramid::new()
            };
            let job = GraphJob {
                map: self.map,
                serial,
                frame_index,
                world_from_keyframe: world_from_camera,
                parent,
                points: self.keyframe.points.clone(),
                thumbnail,
                pyramid,
            };
            if on_worker {
                self.outbox = Some(job);
            } else {
                self.graph.begin(&job);
                if self.config.graph.alignments_per_frame == 0 {
                    // All at once: the keyframe (and the motion model) move now.
                    self.finish_graph();
                }
            }
        }
        true
    }

    /// Takes the frame given to the last [`Tracker::track`] call (index `frame_index`, tracked
    /// at `world_from_camera`) out of the tracker, with its grey and gradient pyramid, to be
    /// made a keyframe elsewhere ([`TrackedFrame::into_keyframe`]) and installed with
    /// [`Tracker::install_keyframe`]. `None` when that frame is not the last tracked one (or
    /// was taken already). The next frame's pyramid is built in a spare.
    pub fn take_tracked_frame(
        &mut self,
        frame_index: usize,
        timestamp_s: f64,
        world_from_camera: Pose,
    ) -> Option<TrackedFrame> {
        if self.current_frame != Some(frame_index) || !pose_is_finite(&world_from_camera) {
            return None;
        }
        self.current_frame = None;
        let spare = self.spare_pyramids.pop().unwrap_or_default();
        let pyramid = std::mem::replace(&mut self.current, spare);
        Some(self.lend_frame(
            frame_index,
            timestamp_s,
            world_from_camera,
            pyramid,
            true,
            None,
        ))
    }

    /// An older frame (index `frame_index`, tracked at `world_from_camera`: late depth) to be
    /// made a keyframe elsewhere, as [`Tracker::promote_keyframe`] would make it here: its
    /// pyramid is built there, in a spare. `None` for a non-finite pose.
    pub fn frame_for_keyframe(
        &mut self,
        frame_index: usize,
        timestamp_s: f64,
        world_from_camera: Pose,
    ) -> Option<TrackedFrame> {
        if !pose_is_finite(&world_from_camera) {
            return None;
        }
        let spare = self.spare_pyramids.pop().unwrap_or_default();
        let reference = self.late_reference().map(RefineAgainst::to_owned);
        Some(self.lend_frame(
            frame_index,
            timestamp_s,
            world_from_camera,
            spare,
            false,
            reference,
        ))
    }

    /// A frame given out with `pyramid` (`built`: holding its grey and gradients) and a ticket
    /// of the tracker's state now.
    fn lend_frame(
        &self,
        frame_index: usize,
        timestamp_s: f64,
        world_from_camera: Pose,
        pyramid: FramePyramid,
        built: bool,
        reference: Option<LateReference>,
    ) -> TrackedFrame {
        TrackedFrame {
            frame_index,
            timestamp_s,
            world_from_camera,
            pyramid,
            built,
            reference,
            camera: self.camera,
            ticket: Ticket {
                map: self.map,
                anchors: self.anchors,
                keyframe_generation: self.keyframe_generation,
                moves_adopted: self.moves_adopted,
                world_moved: self.world_moved,
            },
        }
    }

    /// Makes `prepared` the keyframe (as [`Tracker::promote_tracked_frame`] or
    /// [`Tracker::promote_keyframe`] do, or with `in_graph` false as
    /// [`Tracker::promote_carried_keyframe`]) at its tracked pose, moved by the graph
    /// corrections adopted since it was taken. Refused (`Ok(false)`, the keyframe unchanged)
    /// when the tracker was reset, lost or re-anchored since then, and with
    /// `if_keyframe_unchanged` also when another keyframe was made: it was built against a
    /// state that is gone. Like a promotion, true when it became the keyframe; false after too
    /// few points (the old keyframe is then dropped).
    pub fn install_keyframe(
        &mut self,
        prepared: PreparedKeyframe,
        in_graph: bool,
        if_keyframe_unchanged: bool,
    ) -> Result<bool, TrackingError> {
        let PreparedKeyframe {
            mut keyframe,
            points,
            ticket,
            refined,
        } = prepared;
        if ticket.map != self.map
            || ticket.anchors != self.anchors
            || (if_keyframe_unchanged && ticket.keyframe_generation != self.keyframe_generation)
            || !self.has_keyframe
            || self.last_lost
        {
            self.recycle_pyramid(std::mem::take(&mut keyframe.pyramid));
            return Ok(false);
        }
        let mut pose = keyframe.world_from_keyframe;
        if ticket.moves_adopted != self.moves_adopted {
            pose = renormalised(self.world_moved * ticket.world_moved.inverse() * pose);
        }
        let moved = self.finish_graph();
        keyframe.world_from_keyframe = renormalised(moved * pose);
        // The old keyframe's points become the fallback (moved: nothing refills them), its
        // pyramid a spare.
        let old_points = std::mem::take(&mut self.keyframe.points);
        self.fallback = Some(fallback_of(&self.keyframe, old_points, self.affine));
        std::mem::swap(&mut self.keyframe, &mut keyframe);
        self.recycle_pyramid(std::mem::take(&mut keyframe.pyramid));
        let ok = self.adopt_keyframe(points, in_graph);
        if ok {
            self.keyframe_wanted = false;
            self.count_refinement(refined);
            self.age_late_keyframe();
        }
        Ok(ok)
    }

    /// Runs up to `budget` of the pending keyframe's alignments (all when `budget` is
    /// `usize::MAX`) and, when none is left, optimises the graph and moves the keyframe.
    fn advance_graph(&mut self, budget: usize) {
        if !self.graph.has_pending() {
            return;
        }
        for _ in 0..budget {
            if !self.graph.align_one(&self.keyframe.pyramid) {
                break;
            }
        }
        if !self.graph.has_candidates() {
            self.finish_graph();
        }
    }

    /// Runs what is left of the pending keyframe's alignments, optimises and adopts the
    /// correction; returns how it moved the tracker's frame (identity when nothing was
    /// pending).
    fn finish_graph(&mut self) -> Pose {
        if !self.graph.has_pending() {
            return Pose::identity();
        }
        while self.graph.align_one(&self.keyframe.pyramid) {}
        let correction = self.graph.finish();
        self.adopt_graph_correction(&correction)
            .unwrap_or_else(Pose::identity)
    }

    /// Coarse-to-fine optimisation of `current_from_keyframe`; returns the pose, the affine
    /// brightness, the finest-level statistics, the condition and the iteration count.
    /// `base` with the statistics and status of the current frame aligned to the keyframe
    /// from `world_from_camera_initial`, and the pose, keyframe-relative pose and brightness
    /// model found.
    fn solve_against_keyframe(
        &self,
        base: &TrackResult,
        world_from_camera_initial: Pose,
        use_depth_term: bool,
    ) -> (TrackResult, Pose, Pose, AffineBrightness) {
        let world_from_keyframe = self.keyframe.world_from_keyframe;
        let (current_from_keyframe, affine, stats, condition, iterations) = self.optimise(
            world_from_camera_initial.inverse() * world_from_keyframe,
            use_depth_term,
        );
        let mut result = *base;
        fill_statistics(
            &mut result,
            &stats,
            self.keyframe.reference_points,
            condition,
            iterations,
            affine,
        );
        let world_from_camera = renormalised(world_from_keyframe * current_from_keyframe.inverse());
        result.status = self.classify(&result, &world_from_camera);
        (result, world_from_camera, current_from_keyframe, affine)
    }

    fn optimise(
        &self,
        initial: Pose,
        use_depth_term: bool,
    ) -> (Pose, AffineBrightness, NormalEquations, f64, u32) {
        Aligner {
            config: &self.config,
        }
        .optimise_against(
            &self.current,
            &self.keyframe.points,
            initial,
            self.affine,
            use_depth_term,
            0,
        )
    }
}

/// The finest level's statistics of an optimisation into `result`; `reference_points` is the
/// keyframe's (the ratios' denominator).
fn fill_statistics(
    result: &mut TrackResult,
    stats: &NormalEquations,
    reference_points: usize,
    condition: f64,
    iterations: u32,
    affine: AffineBrightness,
) {
    let n_points = reference_points.max(1);
    result.iterations = iterations;
    result.valid = stats.valid;
    result.inliers = stats.inliers;
    result.cost = stats.mean_cost();
    result.rms_residual = if stats.valid > 0 {
        (stats.sum_sq_residual / stats.valid as f64).sqrt()
    } else {
        f64::INFINITY
    };
    result.inlier_ratio = (stats.inliers as f64 / n_points as f64).min(1.0);
    result.overlap = (stats.in_view as f64 / n_points as f64).min(1.0);
    result.mean_flow_px = if stats.in_view > 0 {
        stats.flow_sum_px / stats.in_view as f64
    } else {
        f64::INFINITY
    };
    result.condition = condition;
    result.affine = affine;
}

/// The coarse-to-fine optimisation on its own (the tracker's frame-to-keyframe tracking and
/// the graph's keyframe-to-keyframe alignments), with the settings of a [`TrackerConfig`].
pub(crate) struct Aligner<'a> {
    pub config: &'a TrackerConfig,
}

impl Aligner<'_> {
    /// [`Tracker::optimise`] of the frame in `current` against the reference `points` (a
    /// keyframe's, per level), from `initial` (`current_from_reference`) and `affine`.
    pub(crate) fn optimise_against(
        &self,
        current: &FramePyramid,
        reference_points: &[Vec<KeyPoint>],
        initial: Pose,
        affine: AffineBrightness,
        use_depth_term: bool,
        finest_level: usize,
    ) -> (Pose, AffineBrightness, NormalEquations, f64, u32) {
        let cfg = &self.config;
        let mut pose = initial;
        let mut affine = affine;
        let mut iterations = 0;
        let mut last = NormalEquations::default();
        let mut condition = f64::INFINITY;
        let n_levels = current.levels().len();
        for level in (finest_level.min(n_levels.saturating_sub(1))..n_levels).rev() {
            let cur = &current.levels()[level];
            let kf_level = if cfg.keyframe_full_resolution {
                0
            } else {
                level.min(reference_points.len().saturating_sub(1))
            };
            let Some(points) = reference_points.get(kf_level) else {
                break;
            };
            let photometric = PhotometricTerm {
                packed: &cur.packed,
                camera: &cur.camera,
                loss: cfg.robust,
            };
            let depth = DepthTerm {
                packed_depth: &cur.packed_depth,
                camera: &cur.camera,
                sigma_m: cfg.depth_sigma_m,
                sigma_ref_m: cfg.depth_sigma_ref_m,
                loss: DEPTH_LOSS,
            };
            let both: [&dyn ResidualTerm; 2] = [&photometric, &depth];
            let terms: &[&dyn ResidualTerm] = if use_depth_term && !cur.packed_depth.is_empty() {
                &both
            } else {
                &both[..1]
            };
            let scale = (1u32 << level) as f64;
            let inputs = StepInputs {
                points,
                camera: &cur.camera,
                margin_px: cfg.margin_px / scale,
                level_scale: scale,
                terms,
                inlier_residual: cfg.inlier_residual,
                parallel: cfg.parallel,
            };
            let full = if cfg.affine_brightness {
                Dofs::PoseAffine
            } else {
                Dofs::Pose
            };
            let stages: &[Dofs] = if level == n_levels - 1 && cfg.rotation_stage {
                &[Dofs::Rotation, full]
            } else {
                std::slice::from_ref(&full)
            };
            for &dofs in stages {
                let out = self.run_stage(&inputs, level as u32, dofs, pose, affine);
                pose = out.0;
                affine = out.1;
                last = out.2;
                iterations += out.3;
                condition = last.condition(Dofs::Pose);
            }
        }
        (pose, affine, last, condition, iterations)
    }

    /// Mean-normalised normal equations plus the affine prior.
    fn normalised(&self, mut ne: NormalEquations, affine: &AffineBrightness) -> NormalEquations {
        if ne.valid == 0 {
            return ne;
        }
        let inv = 1.0 / ne.valid as f64;
        ne.hessian *= inv;
        ne.gradient *= inv;
        ne.cost *= inv;
        if self.config.affine_brightness {
            let wa = self.config.affine_prior_weight;
            let wb = self.config.affine_prior_weight / (255.0 * 255.0);
            ne.hessian[(6, 6)] += wa;
            ne.hessian[(7, 7)] += wb;
            ne.gradient[6] += wa * affine.log_gain;
            ne.gradient[7] += wb * affine.offset;
            ne.cost += 0.5 * (wa * affine.log_gain.powi(2) + wb * affine.offset.powi(2));
        }
        // Stored as a sum again, so that `mean_cost` (cost / valid) is the normalised cost.
        ne.cost *= ne.valid as f64;
        ne
    }

    fn run_stage(
        &self,
        inputs: &StepInputs<'_>,
        level: u32,
        dofs: Dofs,
        mut pose: Pose,
        mut affine: AffineBrightness,
    ) -> (Pose, AffineBrightness, NormalEquations, u32) {
        let settings = self.config.level(level);
        let mut ne = self.normalised(linearise(inputs, &pose, &affine), &affine);
        let (mut lambda, max_rejections, damped) = match self.config.step_control {
            StepControl::StopAtFirstIncrease => (0.0, 0, false),
            StepControl::LevenbergMarquardt {
                initial_lambda,
                max_rejections,
            } => (initial_lambda, max_rejections, true),
        };
        let mut rejections = 0;
        let mut iterations = 0;
        while iterations < settings.max_iterations && ne.valid >= 6 {
            let Some(dx) = ne.solve(dofs, lambda) else {
                if damped && rejections < max_rejections {
                    lambda = (lambda * 10.0).max(1e-3);
                    rejections += 1;
                    continue;
                }
                break;
            };
            iterations += 1;
            let (new_pose, new_affine) = apply(&pose, &affine, &dx);
            let new_ne = self.normalised(linearise(inputs, &new_pose, &new_affine), &new_affine);
            let (c0, c1) = (ne.mean_cost(), new_ne.mean_cost());
            if new_ne.valid >= 6 && c1 < c0 {
                let rel = (c0 - c1) / c0.max(1e-12);
                pose = new_pose;
                affine = new_affine;
                ne = new_ne;
                rejections = 0;
                lambda *= 0.25;
                let step = Vector3::new(dx[0], dx[1], dx[2]).norm()
                    + Vector3::new(dx[3], dx[4], dx[5]).norm() / self.config.step_scale_m;
                if step < settings.min_step || rel < settings.min_relative_decrease {
                    break;
                }
            } else {
                if !damped {
                    break;
                }
                rejections += 1;
                if rejections > max_rejections {
                    break;
                }
                lambda = (lambda * 4.0).max(1e-4);
            }
        }
        (pose, affine, ne, iterations)
    }
}

/// `T <- exp(delta) T` for the pose, additive for the affine parameters.
fn apply(pose: &Pose, affine: &AffineBrightness, dx: &Vector8) -> (Pose, AffineBrightness) {
    let delta = Vector6::new(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5]);
    let mut new_pose = se3_exp(&delta) * pose;
    // Keep the quaternion normalised against round-off over many compositions.
    new_pose.rotation = UnitQuaternion::new_normalize(new_pose.rotation.into_inner());
    new_pose.translation = Translation3::from(new_pose.translation.vector);
    (
        new_pose,
        AffineBrightness {
            log_gain: affine.log_gain + dx[6],
            offset: affine.offset + dx[7],
        },
    )
}
