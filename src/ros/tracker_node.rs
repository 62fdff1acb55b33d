//! The tracker node: a pose for every image, keyframes from the frames that have depth.
//!
//! Images arrive at the camera's rate; pseudo-RGBD frames arrive later and more rarely (the
//! depth node takes the newest image whenever it is free). [`TrackerCore`] keeps the two in
//! order: a frame newer than the last tracked one is tracked (with its depth, if it has
//! some); depth for a frame that was already tracked becomes the keyframe at the pose that
//! frame was tracked at, when the tracker wants one. Nothing waits for depth, so the pose
//! latency is the tracker's alone.

use std::collections::VecDeque;

use futures::{FutureExt, StreamExt};
use ros2_client::{MessageInfo, ReadResult};
use serde::{Deserialize, Serialize};

use super::RosError;
use super::context::NetworkSettings;
use super::diag::{LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, NodeStats};
use super::image_input::{self, CameraImage, ImageReliability, ImageTransport};
use super::runtime::{
    NodeRuntime, Output, StatusOutput, WorkerThread, accept, interval, shutdown_signal,
    time_from_ns, tokio_runtime, wall_ms_since,
};
use super::topics;
use crate::depth::transfer::transfer_depth_with;
use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Rgb8Image};
use crate::io::trajectory::{TimedPose, TumAppender};
use crate::msgs::convert::{camera_from_info, depth_from_image, pose_msg, rgb_from_image};
use crate::msgs::{self, Header, Time};
use crate::tracking::{
    FrameInput, TrackResult, Tracker, TrackerConfig, TrackingError, TrackingStatus,
};

/// Parameters of the tracker node (`tracker:` in the params file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerNodeConfig {
    /// The world frame's name (REP 105 `map`).
    pub map_frame: String,
    /// The camera's optical frame, used when an image header has no `frame_id`.
    pub camera_frame: String,
    /// Publish `map -> camera` on `/tf`.
    pub publish_tf: bool,
    /// Poses kept in `/edam/path` (older ones are dropped; the trajectory file has all).
    pub path_max_poses: usize,
    /// Seconds between `/edam/path` messages.
    pub path_period_s: f64,
    /// Seconds between `/edam/status` messages.
    pub status_period_s: f64,
    /// Tracked frames remembered for depth that arrives after its image (at 30 Hz, 90 frames
    /// are 3 s: much longer than any depth latency).
    pub history_frames: usize,
    /// TUM file the trajectory is appended to, frame by frame; empty: none.
    pub trajectory_out: String,
    /// `/edam/status` says "overloaded" when at least this share of the images of a status
    /// period was skipped (the tracker always takes the newest image; older ones still queued
    /// when it is free are skipped and counted as `images_skipped_overload`).
    pub overload_skipped_fraction: f64,
    /// ... or when tracking took at least this share of the period's wall time (the frame
    /// time is near the frame period: the next burst of images will be skipped).
    pub overload_busy_fraction: f64,
    /// Niceness of the keyframe graph's worker thread, relative to the tracker's (0..=19):
    /// the graph's alignments must not take the CPU the frame-to-keyframe tracking needs.
    pub graph_worker_nice: i32,
    /// When depth takes longer than this to arrive after its request (ms, smoothed over the
    /// last few requests), the CPU is short of what the depth network needs: keyframe graph
    /// jobs then run with the previous-keyframe alignment only (`graph_jobs_reduced`; the
    /// drift correction pauses, tracking keeps its depth). 0: never. On a CPU at a quarter
    /// of this machine's speed (`edam bench pipeline --cpus 0 --cpu-share 0.5`, 15 Hz) the
    /// full graph took the depth network from 210 to 495 ms per frame and 24-34 frames were
    /// lost, against 2 with the graph off; a quiet 2-core machine waits 100-160 ms.
    pub graph_reduce_above_depth_wait_ms: f64,
    /// At most this many keyframe graph jobs hold their keyframe's pyramid while they wait
    /// for the worker (1 or more). A job made when this many are in flight is sent without
    /// it (`graph_jobs_unaligned`): the graph places that keyframe by its tracked pose, with
    /// no alignment, and the pyramid goes back to the tracker. Each pyramid is several MB:
    /// on a CPU too slow for 30 Hz the worker fell 60-90 jobs behind in a minute and the
    /// tracker grew past 2 GB.
    pub graph_max_jobs_in_flight: u64,
    /// `raw`: `sensor_msgs/Image` on `/endoscope/image_raw`; `compressed`: JPEG or PNG
    /// `sensor_msgs/CompressedImage` on `/endoscope/image_raw/compressed` (image_transport).
    pub image_transport: ImageTransport,
    /// `best_effort` (default: matches every camera, but on a lossy link a frame with one lost
    /// datagram is lost) or `reliable` (lost fragments repaired; needs a reliable camera
    /// publisher, e.g. `edam replay --reliable-images`).
    pub image_reliability: ImageReliability,
    /// Depth that arrives after its image (the network's latency) is moved into the newest
    /// tracked frame, which becomes the keyframe (`keyframes_transferred`); off: the late
    /// frame itself is the keyframe. See [`TrackerCore::with_late_depth_transfer`].
    pub transfer_late_depth: bool,
    /// ... only when the depth's frame is at least this much older than the newest tracked
    /// frame (seconds): across a short latency the late frame's own image is the better
    /// reference (its depth and image agree exactly; a transferred depth carries the
    /// relative pose's error into the keyframe).
    pub transfer_late_depth_min_age_s: f64,
    /// When a keyframe has been wanted for `carry_keyframe_depth_after_s` and no depth came
    /// (the network's latency; seconds when its CPU is starved), the newest frame tracked
    /// `Ok` becomes the tracker's keyframe with the old keyframe's depth carried into it
    /// (`keyframes_carried`; not a map keyframe). At 0.05 s this happens for most keyframe
    /// wishes, before the measured depth comes. See
    /// [`TrackerCore::with_keyframe_depth_carry`].
    pub carry_keyframe_depth: bool,
    /// ... after this many seconds (of image stamps) without depth.
    pub carry_keyframe_depth_after_s: f64,
    /// ... and after a carry, the next one no sooner than this many seconds later while
    /// depth still has not come (a starved depth network otherwise gets a carry every
    /// `carry_keyframe_depth_after_s`, each a depth transfer and a keyframe build on the
    /// tracking thread). At most `carry_keyframe_depth_after_s` changes nothing.
    pub carry_keyframe_depth_repeat_s: f64,
    /// ... and only when at least this share of the keyframe's depth lands in the frame's view
    /// (0.5 before session 27). On a slow CPU the keyframe falls far behind a fast-moving
    /// camera, and with half required the carries there were refused, the tracker kept
    /// aligning to a keyframe 150-300 px of flow away and lost frames; a carried keyframe
    /// covers all of the old keyframe's depth that the camera still sees, which is what the
    /// old keyframe offers anyway (`edam track-live`, Hamlyn 0-249 bounced, ARCHITECTURE.md,
    /// "Lost frames on a slow CPU").
    pub carry_keyframe_depth_min_in_view: f64,
    /// Carried keyframes go to the keyframe graph like measured ones (a worker job each,
    /// whose correction moves the live frame). Off, they send none
    /// ([`Tracker::promote_carried_keyframe`](crate::tracking::Tracker::promote_carried_keyframe)):
    /// less work for the graph worker, but on Hamlyn frames 350-599 (`edam track-live`,
    /// network depth 3-15 frames late) k = 120 consistency grew from 2.6-4.7 to 3.0-12.4 mm.
    pub carried_keyframes_in_graph: bool,
    /// A carry's depth transfer and keyframe build run on a thread of their own while the
    /// tracker goes on with the next images against the old keyframe; the carried keyframe
    /// is installed between two frames when it is ready (the next image, mostly). Off, they
    /// run on the tracking thread after the pose is sent, and the next image waits for them
    /// (20-50 ms on this machine's CPU beside the depth network).
    pub carry_on_worker: bool,
    /// The keyframe of late depth (measured: the usual keyframe live) is built on the same
    /// thread (its pyramid and point selection, 15-35 ms) while the tracker goes on; it is
    /// installed and sent to the fusion when ready; so is the transfer of depth old enough
    /// to be moved into the newest frame (`transfer_late_depth`). Off: on the tracking
    /// thread, when the depth arrives. Anchors and re-anchors stay there.
    pub measured_keyframes_on_worker: bool,
    /// Niceness of that thread relative to the tracker's (0..=19). Default 5: on a CPU too
    /// slow for the camera its jobs (60-110 ms at p50 on half a core) had the tracker's
    /// priority, and they delayed both the next image and the depth network, which the
    /// tracker's pacing frees the CPU for (Hamlyn 0-249 bounced, 30 Hz on half a core, 5
    /// pairs: frames lost 10-22 at 0 against 0-10 at 5, image-to-pose p99 lower in 4 of 5).
    pub keyframe_worker_nice: i32,
    /// When depth arrives more than this many camera frames behind the newest image (its
    /// image's stamp against the newest's, over the camera's frame period), the tracker sheds
    /// images on purpose ([`DepthPacer`]; `images_paced`, also counted as
    /// `images_skipped_overload`) so that the niced depth network gets the CPU: on a CPU too
    /// slow for the camera, the accuracy follows the depth's age, not the tracked rate
    /// (`edam track-live`, Hamlyn 0-249 bounced: one image in three tracked with depth 3
    /// frames old drifts 6.6 mm, every image with depth 30 frames old 73 mm). In frames, not
    /// seconds: what a late keyframe costs is the motion between its image and the newest
    /// one, the frames in between. The shedding eases again when depth comes in under half
    /// of this. Before the map is anchored, the wait for the first depth counts as its age.
    /// 0: never. 10.5 (0.35 s at 30 Hz) was chosen on Hamlyn 0-249 (ARCHITECTURE.md,
    /// "The tracker paces itself to the depth").
    pub pace_depth_age_frames: f64,
    /// ... tracking at least one image in this many camera frames, however late depth comes.
    /// 2.5, chosen on Hamlyn 0-249 at 30 Hz on a CPU 0.45 as fast (`edam bench pipeline
    /// --cpu-speed 0.45`, 6 runs a setting): 512-639 poses of 1495 against 336-442 at 4.5
    /// (the quota-emulation's choice), image-to-pose p99 median 71 against 86 ms, frames lost
    /// and drift within the runs' spread (ARCHITECTURE.md, "The pacer's floor on a slower
    /// CPU").
    pub pace_max_interval_frames: f64,
    /// ... and only while tracking every image would take at least this share of one CPU (the
    /// median of the tracker's newest frame times over the camera's frame period): below it,
    /// shedding frees too little for the depth network to matter, and depth that is late for
    /// another reason (a lossy link's repairs: 3-5 ms frames, 0.1-0.15, depth 13 frames late
    /// in the `two_hosts` test) is not the tracker's doing. 0.4 (0.25 before session 26): on a
    /// loaded machine the lossy link's frames took 7 ms at the median (0.21) and their newest
    /// 31 crossed 0.25 often enough that 130-147 of 300 images were skipped in 4 of 8 runs (the
    /// test failed); on a CPU 0.45 as fast (the issue's slower machine) the tracker's frames
    /// take 18-25 ms at 30 Hz (0.54-0.74), and on one CPU at 180 Hz (the overload test) more
    /// than the frame period.
    pub pace_min_tracking_load: f64,
    /// ... and only while the depth node takes at least this many camera frames to answer a
    /// request (smoothed): a depth network short of CPU answers slowly (200-300 ms on half a
    /// core at 30 Hz), while depth late from a slow link comes soon after its request
    /// (about 100 ms on the `two_hosts` lossy link, 13 frames behind the newest image).
    pub pace_min_depth_wait_frames: f64,
    /// The tracker itself.
    pub tracker: TrackerConfig,
}

impl Default for TrackerNodeConfig {
    fn default() -> Self {
        Self {
            map_frame: "map".into(),
            camera_frame: "endoscope_optical".into(),
            publish_tf: true,
            path_max_poses: 2000,
            path_period_s: 0.5,
            status_period_s: 1.0,
            history_frames: 90,
            trajectory_out: String::new(),
            overload_skipped_fraction: 0.05,
            overload_busy_fraction: 0.9,
            graph_worker_nice: 10,
            graph_reduce_above_depth_wait_ms: 250.0,
            graph_max_jobs_in_flight: 4,
            image_transport: ImageTransport::Raw,
            image_reliability: ImageReliability::BestEffort,
            // Chosen on Hamlyn frames 0-249 (ARCHITECTURE.md, "Load").
            transfer_late_depth: true,
            transfer_late_depth_min_age_s: 0.4,
            // Chosen on Hamlyn frames 0-249 (ARCHITECTURE.md, "No depth yet").
            carry_keyframe_depth: true,
            carry_keyframe_depth_after_s: 0.05,
            carry_keyframe_depth_repeat_s: 0.05,
            carry_keyframe_depth_min_in_view: 0.25,
            carried_keyframes_in_graph: true,
            carry_on_worker: true,
            measured_keyframes_on_worker: true,
            keyframe_worker_nice: 5,
            pace_depth_age_frames: 10.5,
            pace_max_interval_frames: 2.5,
            pace_min_tracking_load: 0.4,
            pace_min_depth_wait_frames: 4.0,
            // See node_graph_settings. One thread per frame: beside the depth network and the
            // fusion, a frame split over rayon's two threads waits for the slower half
            // (image-to-pose p99 lower in 12 of 12 live pairs single-threaded; ARCHITECTURE.md,
            // "One thread per frame").
            tracker: TrackerConfig {
                graph: node_graph_settings(),
                parallel: false,
                ..TrackerConfig::default()
            },
        }
    }
}

impl TrackerNodeConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), RosError> {
        let bad = |name: &str, message: &str| RosError::Param {
            node: "tracker".into(),
            name: name.into(),
            message: message.into(),
        };
        if self.map_frame.is_empty() {
            return Err(bad("map_frame", "must not be empty"));
        }
        if !(self.path_period_s.is_finite() && self.path_period_s > 0.0) {
            return Err(bad("path_period_s", "must be a positive number of seconds"));
        }
        if !(self.status_period_s.is_finite() && self.status_period_s > 0.0) {
            return Err(bad(
                "status_period_s",
                "must be a positive number of seconds",
            ));
        }
        if self.history_frames == 0 {
            return Err(bad("history_frames", "must be at least 1"));
        }
        if !(self.graph_reduce_above_depth_wait_ms.is_finite()
            && self.graph_reduce_above_depth_wait_ms >= 0.0)
        {
            return Err(bad(
                "graph_reduce_above_depth_wait_ms",
                "must be a finite number of milliseconds, at least 0",
            ));
        }
        if !(self.transfer_late_depth_min_age_s.is_finite()
            && self.transfer_late_depth_min_age_s >= 0.0)
        {
            return Err(bad(
                "transfer_late_depth_min_age_s",
                "must be a finite number of seconds, at least 0",
            ));
        }
        for (name, v) in [
            ("pace_depth_age_frames", self.pace_depth_age_frames),
            ("pace_max_interval_frames", self.pace_max_interval_frames),
            ("pace_min_tracking_load", self.pace_min_tracking_load),
            (
                "pace_min_depth_wait_frames",
                self.pace_min_depth_wait_frames,
            ),
            (
                "carry_keyframe_depth_after_s",
                self.carry_keyframe_depth_after_s,
            ),
            (
                "carry_keyframe_depth_repeat_s",
                self.carry_keyframe_depth_repeat_s,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(name, "must be a finite number of seconds, at least 0"));
            }
        }
        let f = self.carry_keyframe_depth_min_in_view;
        if !(f.is_finite() && (0.0..=1.0).contains(&f)) {
            return Err(bad(
                "carry_keyframe_depth_min_in_view",
                "must be a fraction in [0, 1]",
            ));
        }
        if self.graph_max_jobs_in_flight == 0 {
            return Err(bad("graph_max_jobs_in_flight", "must be at least 1"));
        }
        if !(0..=19).contains(&self.graph_worker_nice) {
            return Err(bad("graph_worker_nice", "must be a niceness in 0..=19"));
        }
        if !(0..=19).contains(&self.keyframe_worker_nice) {
            return Err(bad("keyframe_worker_nice", "must be a niceness in 0..=19"));
        }
        for (name, v) in [
            ("overload_skipped_fraction", self.overload_skipped_fraction),
            ("overload_busy_fraction", self.overload_busy_fraction),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(bad(name, "must be a fraction in (0, 1]"));
            }
        }
        self.tracker
            .validate()
            .map_err(|e| bad("tracker", &e.to_string()))?;
        Ok(())
    }
}

/// The node's keyframe graph settings: on, on a worker thread (`on_worker`), so the keyframe
/// alignments and the optimisation never run in the tracking loop. On by default since
/// session 7: with network depth on Hamlyn it cuts the k = 120 consistency from 19.7 to
/// 7.6 mm (`edam track-live`, depth 3 frames late) and from 34 to 6.2 mm live (`edam bench
/// pipeline`, one pass); image-to-pose p99 stays where it is without it (interleaved 60 s
/// runs on the loaded 2-core machine: 49-57 ms against 43-56), keyframe-to-chunk p99 rises
/// from 0.8-1.4 s to 1.4-1.6 s (the fusion node's re-integrations). See ARCHITECTURE.md,
/// "Drift correction live". `tracker.graph.enabled: false` turns it off.
fn node_graph_settings() -> crate::tracking::GraphSettings {
    crate::tracking::GraphSettings {
        enabled: true,
        on_worker: true,
        alignments_per_frame: 1,
        ..Default::default()
    }
}

/// What happened to one input.
// One outcome per frame, moved once: boxing the large variant would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The frame was tracked.
    Tracked(Tracked),
    /// Depth for an already tracked frame made it the keyframe.
    Promoted {
        /// The frame's stamp.
        stamp_ns: i64,
        /// Its pose.
        world_from_camera: Pose,
        /// The new keyframe's id.
        keyframe_id: u32,
        /// The frame had been lost: its pose is the motion model's guess (a re-anchor for
        /// tracking, not to be fused).
        reanchored: bool,
        /// The frame itself was skipped (overload): its pose is interpolated between the
        /// tracked frames on either side.
        interpolated: bool,
        /// With late-depth transfer: the stamp (ns) of the newest tracked frame, which the
        /// depth was moved into and which is the tracker's keyframe. The keyframe sent for
        /// fusion is still the late frame (`stamp_ns`, its own image and depth, at its own
        /// pose): its pose updates follow the tracker's keyframe at the fixed offset between
        /// the two frames. `None`: the late frame itself is the keyframe.
        transferred_to_ns: Option<i64>,
    },
    /// Not used, and why.
    Dropped(DropReason),
}

/// Why an input was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// No camera info yet.
    NoCamera,
    /// Older than (or as old as) the last tracked frame, and not a useful keyframe.
    Stale,
    /// The image's size is not the camera's.
    WrongSize,
}

impl DropReason {
    /// The counter it is reported under.
    pub fn counter(self) -> &'static str {
        match self {
            Self::NoCamera => "dropped_no_camera_info",
            Self::Stale => "dropped_stale",
            Self::WrongSize => "dropped_wrong_size",
        }
    }
}

/// One tracked frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracked {
    /// Stamp, nanoseconds.
    pub stamp_ns: i64,
    /// The tracker's result.
    pub result: TrackResult,
    /// The map has been anchored (a pose can be published).
    pub anchored: bool,
    /// Set when this frame became keyframe `id`.
    pub keyframe_id: Option<u32>,
}

/// The node's logic without DDS: ordering, late depth, epochs, keyframe ids.
#[derive(Debug)]
pub struct TrackerCore {
    config: TrackerConfig,
    tracker: Option<Tracker>,
    camera: Option<PinholeCamera>,
    history: VecDeque<(i64, Pose, TrackingStatus)>,
    history_frames: usize,
    last_stamp_ns: Option<i64>,
    frames: usize,
    anchored: bool,
    map_epoch: u32,
    next_keyframe_id: u32,
    /// Keyframe id of each keyframe serial of the tracker (bounded by the graph's store), and
    /// the pose of that keyframe last sent (in its `Keyframe` or a `KeyframePoses`).
    /// With late-depth transfer the frame sent is not the keyframe: the third element is
    /// `keyframe_from_sent` (else the identity).
    keyframe_ids: std::collections::BTreeMap<u64, (u32, Pose, Pose)>,
    /// Late depth at least this much older than the newest tracked frame (ns) is moved into
    /// that frame, which becomes the keyframe ([`TrackerCore::with_late_depth_transfer`]);
    /// `None`: never.
    transfer_min_age_ns: Option<i64>,
    /// The newest tracked frame's colour, whose stamp is `last_stamp_ns` (kept only with the
    /// transfer or the carry on).
    newest_color: Option<Rgb8Image>,
    /// A keyframe wanted this long (ns) without depth arriving is made from the newest frame
    /// tracked `Ok`, with the keyframe's depth carried into it
    /// ([`TrackerCore::with_keyframe_depth_carry`]); `None`: never.
    carry_after_ns: Option<i64>,
    /// The least time between two carries, ns ([`TrackerCore::with_carry_repeat_s`]).
    carry_repeat_ns: i64,
    /// The least share of the keyframe's depth that must land in view for a carry
    /// ([`TrackerCore::with_carry_min_in_view`]).
    carry_min_in_view: f64,
    /// Carried keyframes go to the graph ([`TrackerNodeConfig::carried_keyframes_in_graph`]).
    carried_in_graph: bool,
    /// Stamp of the first tracked frame since which a keyframe has been wanted (or of the
    /// last carried keyframe).
    wanted_since_ns: Option<i64>,
    /// The tracker keyframe's frame index and depth (kept only with the carry on: the
    /// tracker hands the keyframe's images to the graph worker).
    keyframe_depth: Option<(usize, DepthImage)>,
    /// The newest tracked frame is due to carry the keyframe's depth: its stamp, pose and
    /// frame index ([`TrackerCore::carry_keyframe_depth`]).
    carry_due: Option<(i64, Pose, usize)>,
    /// A carry was begun and has not been finished ([`TrackerCore::begin_carry`]).
    carry_in_flight: bool,
    /// Late keyframes begun and not finished ([`TrackerCore::rgbd_begin`]), and all begun.
    measured_in_flight: usize,
    measured_begun: u64,
}

/// A keyframe moved less than this since its last sent pose is not sent again (metres; and
/// the same number in radians).
const POSE_UPDATE_EPSILON: f64 = 1e-6;

/// A graph job for the worker thread, with what the worker needs to know that the map or the
/// camera changed.
#[derive(Debug)]
pub struct WorkerJob {
    /// The core's map epoch when the job was made.
    pub map_epoch: u32,
    /// The camera.
    pub camera: PinholeCamera,
    /// The job.
    pub job: crate::tracking::GraphJob,
    /// Run it with the previous-keyframe alignment only (the CPU is short).
    pub reduced: bool,
    /// Sent without its pyramid (too many jobs in flight): no alignment, the keyframe is
    /// placed by its tracked pose.
    pub unaligned: bool,
}

impl WorkerJob {
    /// Runs the whole job here and now, on the caller's thread, with `optimiser` (the graph
    /// without a worker: `edam track-live` and tests). `job_ms` is 0 and the backlog 1.
    pub fn run_inline(self, optimiser: &mut crate::tracking::GraphOptimiser) -> WorkerResult {
        let effort = self.effort(false);
        let (correction, pyramid) = optimiser.run(self.job, effort);
        WorkerResult {
            map_epoch: self.map_epoch,
            correction,
            pyramid,
            job_ms: 0.0,
            reduced: effort != crate::tracking::GraphEffort::Full,
            backlog: 1,
        }
    }

    /// What the graph does with it: none of its alignments when it came without its
    /// pyramid, the reduced set when it was sent reduced or `behind` (the worker has newer
    /// jobs waiting), else all.
    pub fn effort(&self, behind: bool) -> crate::tracking::GraphEffort {
        use crate::tracking::GraphEffort;
        if self.unaligned {
            GraphEffort::Unaligned
        } else if self.reduced || behind {
            GraphEffort::Reduced
        } else {
            GraphEffort::Full
        }
    }
}

/// What the worker hands back.
#[derive(Debug)]
pub struct WorkerResult {
    /// The job's map epoch.
    pub map_epoch: u32,
    /// The correction.
    pub correction: crate::tracking::GraphCorrection,
    /// The job's pyramid, for reuse.
    pub pyramid: crate::tracking::FramePyramid,
    /// Wall time of the job, ms.
    pub job_ms: f64,
    /// The job ran with only the previous-keyframe alignment (the worker was behind).
    pub reduced: bool,
    /// Jobs waiting when this one started (itself included).
    pub backlog: usize,
}

/// Keyframe poses to send after a correction was adopted.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseUpdate {
    /// Map epoch.
    pub map_epoch: u32,
    /// `(keyframe_id, world_from_keyframe)` of each keyframe that moved.
    pub poses: Vec<(u32, Pose)>,
}

impl TrackerCore {
    /// A core for `config`, starting in map epoch `map_epoch`.
    pub fn new(config: TrackerConfig, history_frames: usize, map_epoch: u32) -> Self {
        Self {
            config,
            tracker: None,
            camera: None,
            history: VecDeque::new(),
            history_frames: history_frames.max(1),
            last_stamp_ns: None,
            frames: 0,
            anchored: false,
            map_epoch,
            next_keyframe_id: 0,
            keyframe_ids: Default::default(),
            transfer_min_age_ns: None,
            newest_color: None,
            carry_after_ns: None,
            carry_repeat_ns: 0,
            carry_min_in_view: 0.5,
            carried_in_graph: true,
            carry_due: None,
            carry_in_flight: false,
            measured_in_flight: 0,
            measured_begun: 0,
            wanted_since_ns: None,
            keyframe_depth: None,
        }
    }

    /// The core the tracker node runs with `node`'s parameters (the tracker, the history,
    /// the late-depth transfer), starting in map epoch `map_epoch`.
    pub fn for_node(node: &TrackerNodeConfig, map_epoch: u32) -> Self {
        Self::new(node.tracker.clone(), node.history_frames, map_epoch)
            .with_late_depth_transfer(
                node.transfer_late_depth
                    .then_some(node.transfer_late_depth_min_age_s),
            )
            .with_keyframe_depth_carry(
                node.carry_keyframe_depth
                    .then_some(node.carry_keyframe_depth_after_s),
            )
            .with_carry_repeat_s(node.carry_keyframe_depth_repeat_s)
            .with_carry_min_in_view(node.carry_keyframe_depth_min_in_view)
            .with_carried_keyframes_in_graph(node.carried_keyframes_in_graph)
    }

    /// Whether carried keyframes ([`TrackerCore::with_keyframe_depth_carry`]) go to the
    /// keyframe graph ([`TrackerNodeConfig::carried_keyframes_in_graph`]).
    pub fn with_carried_keyframes_in_graph(mut self, on: bool) -> Self {
        self.carried_in_graph = on;
        self
    }

    /// With `Some(after_s)`, when the tracker has wanted a keyframe for `after_s` seconds of
    /// stamps and no depth came (the depth network's latency, seconds on a busy CPU), the
    /// newest frame tracked `Ok` against the keyframe becomes the tracker's keyframe with the
    /// keyframe's depth moved into it by the tracked pose (`keyframes_carried`), and the
    /// timer starts again. The frames that follow are aligned to a reference image at most
    /// `after_s` old instead of one the camera keeps moving away from; the map gets nothing
    /// from it (its depth measured nothing new), and measured depth is still requested and
    /// made a keyframe when it comes. Skipped when less of the depth lands in view than
    /// [`TrackerCore::with_carry_min_in_view`] asks.
    pub fn with_keyframe_depth_carry(mut self, after_s: Option<f64>) -> Self {
        self.carry_after_ns = after_s.map(|s| (s * 1e9).round() as i64);
        self
    }

    /// After a carry ([`TrackerCore::with_keyframe_depth_carry`]), the next waits at least
    /// `repeat_s` seconds of stamps (no less than the carry's own delay).
    pub fn with_carry_repeat_s(mut self, repeat_s: f64) -> Self {
        self.carry_repeat_ns = (repeat_s * 1e9).round() as i64;
        self
    }

    /// A carry ([`TrackerCore::with_keyframe_depth_carry`]) needs at least `fraction` of the
    /// keyframe's valid depth to land in the frame's view (0.5 unless set; the node's
    /// parameter `carry_keyframe_depth_min_in_view`).
    pub fn with_carry_min_in_view(mut self, fraction: f64) -> Self {
        self.carry_min_in_view = fraction;
        self
    }

    /// With `Some(min_age_s)`, depth that arrives for an already tracked frame at least
    /// `min_age_s` older than the newest tracked frame (the network's latency) is
    /// moved by the tracked relative pose into the newest tracked frame, and that frame, the
    /// image the tracker saw last, becomes the keyframe: the frames that follow are aligned
    /// to a reference as old as the time since the depth arrived, not that plus the
    /// latency. Off, the late frame itself becomes the keyframe. The transfer is skipped (the
    /// late frame promoted as before) when either frame was not tracked `Ok` or less than
    /// half of the depth lands in the newest view.
    pub fn with_late_depth_transfer(mut self, min_age_s: Option<f64>) -> Self {
        self.transfer_min_age_ns = min_age_s.map(|s| (s * 1e9).round() as i64);
        self
    }

    /// The newest keyframe's graph job (keyframe graph on a worker), to send to the worker.
    pub fn take_graph_job(&mut self) -> Option<WorkerJob> {
        let (tracker, camera) = (self.tracker.as_mut()?, self.camera?);
        let job = tracker.take_graph_job()?;
        Some(WorkerJob {
            map_epoch: self.map_epoch,
            camera,
            job,
            reduced: false,
            unaligned: false,
        })
    }

    /// Hands a pyramid back to the tracker for reuse (one taken out of a graph job).
    pub fn recycle_pyramid(&mut self, pyramid: crate::tracking::FramePyramid) {
        if let Some(t) = self.tracker.as_mut() {
            t.recycle_pyramid(pyramid);
        }
    }

    /// Adopts a correction from the worker (between frames): the tracker moves its frame, the
    /// remembered poses of recent frames move with it (late depth is promoted at them), and
    /// the keyframes that moved are returned for `/edam/keyframe_poses`. `None` for a
    /// correction of an older map or camera.
    pub fn adopt(&mut self, result: WorkerResult) -> Option<PoseUpdate> {
        let tracker = self.tracker.as_mut()?;
        if result.map_epoch != self.map_epoch {
            return None;
        }
        tracker.recycle_pyramid(result.pyramid);
        let moved = tracker.adopt_graph_correction(&result.correction)?;
        for entry in self.history.iter_mut() {
            entry.1 = crate::geometry::lie::renormalised(moved * entry.1);
        }
        let mut poses = Vec::new();
        for k in &result.correction.keyframe_poses {
            let Some((id, sent, keyframe_from_sent)) = self.keyframe_ids.get_mut(&k.serial) else {
                continue;
            };
            let now =
                crate::geometry::lie::renormalised(k.world_from_keyframe * *keyframe_from_sent);
            let d = crate::geometry::lie::se3_log(&(now * sent.inverse()));
            let (rad, m) = (
                nalgebra::Vector3::new(d[0], d[1], d[2]).norm(),
                (now.translation.vector - sent.translation.vector).norm(),
            );
            if rad > POSE_UPDATE_EPSILON || m > POSE_UPDATE_EPSILON {
                *sent = now;
                poses.push((*id, now));
            }
        }
        // Keyframes that left the graph's store can no longer move.
        if let Some(oldest) = result.correction.keyframe_poses.first() {
            self.keyframe_ids = self.keyframe_ids.split_off(&oldest.serial);
        }
        Some(PoseUpdate {
            map_epoch: self.map_epoch,
            poses,
        })
    }

    /// Remembers keyframe `id` for pose updates: sent at `pose`, which is the tracker's
    /// keyframe pose times `keyframe_from_sent` (the identity unless late depth was
    /// transferred: then the frame sent is the late one, the keyframe the newest).
    fn note_keyframe(&mut self, id: u32, pose: Pose, keyframe_from_sent: Pose) {
        if let Some(serial) = self.tracker.as_ref().and_then(|t| t.keyframe_serial()) {
            self.keyframe_ids
                .insert(serial, (id, pose, keyframe_from_sent));
        }
    }

    /// The current map epoch (keyframes of different epochs are in different map frames).
    pub fn map_epoch(&self) -> u32 {
        self.map_epoch
    }

    /// The newest tracked frame's stamp.
    pub fn newest_stamp_ns(&self) -> Option<i64> {
        self.last_stamp_ns
    }

    /// The newest tracked frame's stamp and colour, kept with late-depth transfer.
    pub fn newest_color(&self) -> Option<(i64, &Rgb8Image)> {
        self.last_stamp_ns.zip(self.newest_color.as_ref())
    }

    /// Whether a map has been anchored in this epoch.
    pub fn anchored(&self) -> bool {
        self.anchored
    }

    /// What the newest late keyframe's re-alignment did, once
    /// ([`Tracker::take_late_refinement`]).
    pub fn take_late_refinement(&mut self) -> Option<crate::tracking::LateRefinement> {
        self.tracker
            .as_mut()
            .and_then(Tracker::take_late_refinement)
    }

    /// Late keyframes re-aligned with their depth, and those refused, by this camera's
    /// tracker ([`Tracker::late_refinements`]; a new camera starts them again).
    pub fn late_refinements(&self) -> (u64, u64) {
        self.tracker
            .as_ref()
            .map_or((0, 0), |t| t.late_refinements())
    }

    /// Frames lost (or degraded) from the motion model's prediction that came out better when
    /// aligned again from the last pose, so far ([`Tracker::retries_held`](crate::tracking::Tracker::retries_held)).
    pub fn retries_held(&self) -> u64 {
        self.tracker.as_ref().map_or(0, |t| t.retries_held())
    }

    /// Whether depth would be used now: no tracker yet (the first keyframe; depth also brings
    /// the camera), or the tracker wants a keyframe.
    pub fn wants_depth(&self) -> bool {
        // A late keyframe being built elsewhere answers the wish.
        self.measured_in_flight == 0 && self.tracker.as_ref().is_none_or(|t| t.wants_keyframe_now())
    }

    /// Sets the camera; a different camera resets the tracker (new epoch). Returns whether it
    /// changed.
    pub fn set_camera(&mut self, camera: PinholeCamera) -> Result<bool, TrackingError> {
        if self.camera == Some(camera) {
            return Ok(false);
        }
        let had = self.camera.is_some();
        let mut tracker = Tracker::new(camera, self.config.clone())?;
        // Now, while no depth has come to anchor a map: the first keyframe and the first
        // frames tracked after it otherwise pay for their buffers (150-180 ms on a slow CPU).
        tracker.warm_up()?;
        self.tracker = Some(tracker);
        self.camera = Some(camera);
        if had {
            self.start_epoch();
        }
        Ok(true)
    }

    /// Drops the map: the next frame with depth anchors a new one in a new epoch.
    pub fn reset(&mut self) {
        if let Some(t) = self.tracker.as_mut() {
            t.reset();
        }
        self.start_epoch();
    }

    fn start_epoch(&mut self) {
        self.map_epoch = self.map_epoch.wrapping_add(1);
        self.next_keyframe_id = 0;
        self.keyframe_ids.clear();
        self.anchored = false;
        self.history.clear();
        self.frames = 0;
        self.wanted_since_ns = None;
        self.keyframe_depth = None;
    }

    /// A frame without depth.
    pub fn image(&mut self, stamp_ns: i64, color: &Rgb8Image) -> Result<Outcome, TrackingError> {
        self.frame(stamp_ns, color, None, false)
            .map(DepthStep::done)
    }

    /// A frame with depth (a pseudo-RGBD message).
    pub fn rgbd(
        &mut self,
        stamp_ns: i64,
        color: &Rgb8Image,
        depth_m: &DepthImage,
    ) -> Result<Outcome, TrackingError> {
        self.frame(stamp_ns, color, Some(depth_m), false)
            .map(DepthStep::done)
    }

    /// [`TrackerCore::rgbd`], but the keyframe of late depth for a frame tracked `Ok` (the
    /// common case live) is not built here: it comes back as a [`MeasuredJob`] to run
    /// elsewhere ([`MeasuredJob::run`]) and finish with [`TrackerCore::finish_measured`],
    /// while the core goes on with the next images. No depth is wanted meanwhile, and no
    /// carry begins. Depth old enough to be moved into the newest tracked frame
    /// ([`TrackerCore::with_late_depth_transfer`]) is moved by the job too, which then builds
    /// the newest frame's keyframe (the late frame's when under half of the depth lands in
    /// view), as `rgbd` would. Everything else (tracking, anchoring, re-anchoring) happens
    /// here, as in `rgbd`.
    pub fn rgbd_begin(
        &mut self,
        stamp_ns: i64,
        color: &Rgb8Image,
        depth_m: &DepthImage,
    ) -> Result<DepthStep, TrackingError> {
        self.frame(stamp_ns, color, Some(depth_m), true)
    }

    /// The frame's handling: an outcome, or (with `defer`) the job of a late keyframe.
    fn frame(
        &mut self,
        stamp_ns: i64,
        color: &Rgb8Image,
        depth_m: Option<&DepthImage>,
        defer: bool,
    ) -> Result<DepthStep, TrackingError> {
        let (Some(tracker), Some(camera)) = (self.tracker.as_mut(), self.camera) else {
            return Ok(DepthStep::Done(Outcome::Dropped(DropReason::NoCamera)));
        };
        if color.size() != (camera.width, camera.height)
            || depth_m.is_some_and(|d| d.size() != color.size())
        {
            return Ok(DepthStep::Done(Outcome::Dropped(DropReason::WrongSize)));
        }
        let input = FrameInput {
            frame_index: self.frames,
            timestamp_s: stamp_ns as f64 * 1e-9,
            color,
            depth_m,
        };
        if self.last_stamp_ns.is_some_and(|last| stamp_ns <= last) {
            // Late depth: promote the frame if the tracker wants a keyframe.
            let Some(depth) = depth_m else {
                return Ok(DepthStep::Done(Outcome::Dropped(DropReason::Stale)));
            };
            // The history holds the newest tracked frames, numbered up to `self.frames - 1`:
            // the late frame's own index (a skipped frame's: the one tracked before it), not
            // the next frame's, which the input above carries.
            let first_index = self.frames.saturating_sub(self.history.len());
            let exact = self
                .history
                .iter()
                .position(|(s, _, _)| *s == stamp_ns)
                .map(|j| {
                    let (_, pose, status) = self.history[j];
                    (pose, status, false, first_index + j)
                });
            let anchoring = !self.anchored;
            let found = exact.or_else(|| {
                interpolated_pose(&self.history, stamp_ns).map(|(pose, status)| {
                    let before = self
                        .history
                        .iter()
                        .filter(|(s, _, _)| *s < stamp_ns)
                        .count();
                    (pose, status, true, first_index + before.saturating_sub(1))
                })
            });
            let (pose, status, interpolated, late_index) = match found {
                Some(f) => f,
                // No map yet: any depth anchors one (at the identity), whichever frame it is
                // for. Under load the depth node's frame is older than the tracker's newest
                // and often one the tracker skipped: refused as stale, no map was anchored
                // for 27 s of a 60 s overloaded run.
                None if anchoring => (Pose::identity(), TrackingStatus::Lost, false, self.frames),
                None => return Ok(DepthStep::Done(Outcome::Dropped(DropReason::Stale))),
            };
            if !tracker.wants_keyframe_now() {
                return Ok(DepthStep::Done(Outcome::Dropped(DropReason::Stale)));
            }
            // A lost frame's pose is the motion-model prediction: re-anchoring there is what
            // the offline tracker does with a lost frame that has depth (flagged, so the
            // fusion does not fuse a guess).
            let reanchored = status == TrackingStatus::Lost && !anchoring;
            let pose = if anchoring { Pose::identity() } else { pose };
            let input = FrameInput {
                frame_index: late_index,
                ..input
            };
            // Late-depth transfer: the newest tracked frame, tracked Ok, as is the late one.
            let transfer_to = if !anchoring && status == TrackingStatus::Ok {
                match (
                    self.history.back(),
                    self.newest_color.as_ref(),
                    self.transfer_min_age_ns,
                ) {
                    (
                        Some(&(s, newest_pose, TrackingStatus::Ok)),
                        Some(newest_color),
                        Some(min_age),
                    ) if s > stamp_ns && s - stamp_ns >= min_age => {
                        Some((s, newest_pose, newest_color))
                    }
                    _ => None,
                }
            } else {
                None
            };
            if defer
                && !anchoring
                && !reanchored
                && let Some(frame) =
                    tracker.frame_for_keyframe(input.frame_index, input.timestamp_s, pose)
            {
                // The transfer (a warp of the whole depth image) and the keyframe build go
                // to the worker too: on the tracking thread they delayed the next image by
                // 60-70 ms (median, 30 Hz on half a core), the overload run's p99.
                let transfer = transfer_to.and_then(|(s, newest_pose, newest_color)| {
                    tracker
                        .frame_for_keyframe(
                            self.frames.saturating_sub(1),
                            s as f64 * 1e-9,
                            newest_pose,
                        )
                        .map(|newest_frame| LateTransfer {
                            camera,
                            newest_stamp_ns: s,
                            newest_pose,
                            late_pose: pose,
                            newest_color: newest_color.clone(),
                            newest_frame,
                        })
                });
                self.measured_in_flight += 1;
                self.measured_begun += 1;
                return Ok(DepthStep::Build(Box::new(MeasuredJob {
                    config: self.config.clone(),
                    color: color.clone(),
                    depth_m: depth.clone(),
                    frame,
                    stamp_ns,
                    interpolated,
                    map_epoch: self.map_epoch,
                    transfer,
                })));
            }
            let transfer = transfer_to.and_then(|(s, newest_pose, newest_color)| {
                let newest_from_late = newest_pose.inverse() * pose;
                transfer_mostly_in_view(&camera, depth, &newest_from_late, true)
                    .map(|d| (s, newest_pose, newest_color, d))
            });
            let promoted = match &transfer {
                Some((s, newest_pose, newest_color, moved)) => {
                    let input = FrameInput {
                        // The newest tracked frame's own index.
                        frame_index: self.frames.saturating_sub(1),
                        timestamp_s: *s as f64 * 1e-9,
                        color: newest_color,
                        depth_m: Some(moved),
                    };
                    tracker
                        .promote_tracked_frame(&input, *newest_pose)?
                        .then(|| {
                            (
                                *s,
                                tracker
                                    .keyframe()
                                    .map_or(*newest_pose, |k| k.world_from_keyframe),
                            )
                        })
                }
                None => {
                    let input = FrameInput {
                        depth_m: Some(depth),
                        ..input
                    };
                    // The keyframe's pose: re-aligned with its depth
                    // (`refine_late_keyframes`), or the tracked one.
                    tracker.promote_keyframe(&input, pose)?.then(|| {
                        (
                            stamp_ns,
                            tracker.keyframe().map_or(pose, |k| k.world_from_keyframe),
                        )
                    })
                }
            };
            if let Some((keyframe_stamp_ns, world_from_keyframe)) = promoted {
                // What goes to the fusion: the keyframe itself, or, when the late depth was
                // moved into the newest frame, the late frame where the keyframe's
                // re-alignment puts it (its tracked pose relative to the newest frame's).
                let pose = match &transfer {
                    Some((_, newest_pose, ..)) => {
                        late_frame_pose(world_from_keyframe, newest_pose, &pose)
                    }
                    None => world_from_keyframe,
                };
                self.anchored = true;
                self.wanted_since_ns = None;
                if self.carry_after_ns.is_some() {
                    let index = tracker.keyframe().map_or(0, |k| k.frame_index);
                    let kept = transfer.as_ref().map_or(depth, |t| &t.3);
                    keep_keyframe_depth(&mut self.keyframe_depth, index, kept);
                }
                let id = self.next_keyframe_id;
                self.next_keyframe_id += 1;
                self.note_keyframe(id, pose, world_from_keyframe.inverse() * pose);
                return Ok(DepthStep::Done(Outcome::Promoted {
                    stamp_ns,
                    world_from_camera: pose,
                    keyframe_id: id,
                    reanchored,
                    interpolated,
                    transferred_to_ns: (keyframe_stamp_ns != stamp_ns).then_some(keyframe_stamp_ns),
                }));
            }
            return Ok(DepthStep::Done(Outcome::Dropped(DropReason::Stale)));
        }
        let result = tracker.track(&input)?;
        self.carry_due = None;
        if self.carry_after_ns.is_some() {
            if result.is_keyframe || !tracker.wants_keyframe_now() {
                self.wanted_since_ns = None;
            } else {
                let since = *self.wanted_since_ns.get_or_insert(stamp_ns);
                let due = self
                    .carry_after_ns
                    .is_some_and(|after| stamp_ns - since >= after);
                let keyframe = tracker.keyframe().filter(|k| {
                    // Not a degraded frame: its pose error would go into the depth (tried
                    // on Hamlyn frames 0-249: more runs worse than better).
                    result.status == TrackingStatus::Ok
                        && due
                        // Tracked against this keyframe, not the fallback.
                        && result.keyframe_index == Some(k.frame_index)
                });
                if keyframe.is_some() {
                    self.carry_due = Some((stamp_ns, result.world_from_camera, input.frame_index));
                }
            }
            if result.is_keyframe
                && let Some(d) = depth_m
            {
                keep_keyframe_depth(&mut self.keyframe_depth, input.frame_index, d);
            }
        }
        self.frames += 1;
        self.last_stamp_ns = Some(stamp_ns);
        let keyframe_id = if result.is_keyframe {
            self.anchored = true;
            let id = self.next_keyframe_id;
            self.next_keyframe_id += 1;
            self.note_keyframe(id, result.world_from_camera, Pose::identity());
            Some(id)
        } else {
            None
        };
        if self.history.len() == self.history_frames {
            self.history.pop_front();
        }
        self.history
            .push_back((stamp_ns, result.world_from_camera, result.status));
        if self.transfer_min_age_ns.is_some() || self.carry_after_ns.is_some() {
            match &mut self.newest_color {
                Some(c) => c.clone_from(color),
                None => self.newest_color = Some(color.clone()),
            }
        }
        Ok(DepthStep::Done(Outcome::Tracked(Tracked {
            stamp_ns,
            result,
            anchored: self.anchored,
            keyframe_id,
        })))
    }

    /// Makes the newest tracked frame the tracker's keyframe with the keyframe's depth carried
    /// into it, when [`TrackerCore::image`] found it due
    /// ([`TrackerCore::with_keyframe_depth_carry`]); true when it did. A step of its own so
    /// that a node publishes the frame's pose first: the transfer and the keyframe build
    /// (measured with `edam track-live`: 19-35 ms on 640x480 where tracking takes 5-7) are
    /// then not in that pose's latency. Nothing must be given to the core in between.
    /// [`TrackerCore::begin_carry`], [`CarryJob::run`] and [`TrackerCore::finish_carry`] here
    /// and now; the node runs the job on a thread of its own.
    pub fn carry_keyframe_depth(&mut self) -> Result<bool, RosError> {
        match self.begin_carry() {
            Some(job) => self.finish_carry(job.run(true)),
            None => Ok(false),
        }
    }

    /// Begins the carry that [`TrackerCore::image`] found due (see
    /// [`TrackerCore::carry_keyframe_depth`]): takes the newest tracked frame out of the
    /// tracker with what its keyframe build needs. `None` when none is due, or one is still
    /// in flight (at most one is: the next frame asks again). The core goes on tracking the
    /// next images against the current keyframe until [`TrackerCore::finish_carry`].
    pub fn begin_carry(&mut self) -> Option<CarryJob> {
        let (stamp_ns, world_from_camera, frame_index) = self.carry_due.take()?;
        if self.carry_in_flight
            || self.measured_in_flight > 0
            || self.last_stamp_ns != Some(stamp_ns)
        {
            return None;
        }
        let (tracker, camera, color) = (
            self.tracker.as_mut()?,
            self.camera?,
            self.newest_color.as_ref()?,
        );
        let k = tracker.keyframe()?;
        // The keyframe's own pyramid is the graph worker's by now: its depth is the core's
        // copy.
        let (_, depth) = self
            .keyframe_depth
            .as_ref()
            .filter(|(index, _)| *index == k.frame_index)?;
        let camera_from_keyframe = world_from_camera.inverse() * k.world_from_keyframe;
        let frame =
            tracker.take_tracked_frame(frame_index, stamp_ns as f64 * 1e-9, world_from_camera)?;
        self.carry_in_flight = true;
        Some(CarryJob {
            config: self.config.clone(),
            camera,
            min_in_view: self.carry_min_in_view,
            keyframe_depth_m: depth.clone(),
            camera_from_keyframe,
            color: color.clone(),
            frame,
            stamp_ns,
            map_epoch: self.map_epoch,
            measured_begun: self.measured_begun,
        })
    }

    /// Forgets every carry and late keyframe begun and not finished
    /// ([`TrackerCore::begin_carry`], [`TrackerCore::rgbd_begin`]): their jobs were lost
    /// (the thread that ran them is gone). Depth is wanted again, and carries begin again.
    pub fn abandon_builds(&mut self) {
        self.carry_in_flight = false;
        self.measured_in_flight = 0;
    }

    /// Ends a late keyframe begun by [`TrackerCore::rgbd_begin`]: its keyframe becomes the
    /// tracker's (moved by the graph corrections adopted meanwhile) and the outcome is what
    /// `rgbd` would have returned, `Promoted` with the keyframe's id and installed pose.
    /// `Dropped(Stale)` when the map changed or tracking was lost or re-anchored meanwhile.
    /// Jobs must be finished in the order they began.
    pub fn finish_measured(&mut self, built: MeasuredKeyframe) -> Result<Outcome, RosError> {
        self.measured_in_flight = self.measured_in_flight.saturating_sub(1);
        let Some(tracker) = self.tracker.as_mut() else {
            return Ok(Outcome::Dropped(DropReason::Stale));
        };
        if let Some(spare) = built.spare {
            tracker.recycle_pyramid(spare);
        }
        let prepared = built.prepared?;
        if built.map_epoch != self.map_epoch {
            tracker.recycle_pyramid(prepared.into_pyramid());
            return Ok(Outcome::Dropped(DropReason::Stale));
        }
        if !tracker.install_keyframe(prepared, true, false)? {
            return Ok(Outcome::Dropped(DropReason::Stale));
        }
        let Some(k) = tracker.keyframe() else {
            return Ok(Outcome::Dropped(DropReason::Stale));
        };
        let (index, world_from_keyframe) = (k.frame_index, k.world_from_keyframe);
        // What goes to the fusion: the keyframe itself, or, when the late depth was moved
        // into the newest frame, the late frame where the keyframe's installed pose puts it
        // (as `rgbd` does).
        let (pose, transferred_to_ns) = match built.transferred {
            Some((newest_stamp_ns, newest_pose, late_pose)) => (
                late_frame_pose(world_from_keyframe, &newest_pose, &late_pose),
                Some(newest_stamp_ns),
            ),
            None => (world_from_keyframe, None),
        };
        self.anchored = true;
        self.wanted_since_ns = None;
        if self.carry_after_ns.is_some() {
            keep_keyframe_depth(&mut self.keyframe_depth, index, &built.depth_m);
        }
        let id = self.next_keyframe_id;
        self.next_keyframe_id += 1;
        self.note_keyframe(id, pose, world_from_keyframe.inverse() * pose);
        Ok(Outcome::Promoted {
            stamp_ns: built.stamp_ns,
            world_from_camera: pose,
            keyframe_id: id,
            reanchored: false,
            interpolated: built.interpolated,
            transferred_to_ns,
        })
    }

    /// Ends a carry begun by [`TrackerCore::begin_carry`]: its keyframe becomes the tracker's,
    /// moved by the graph corrections adopted meanwhile; true when it did. Refused (false)
    /// when the map changed, another keyframe was made or tracking was lost since the carry
    /// began.
    pub fn finish_carry(&mut self, carried: CarriedKeyframe) -> Result<bool, RosError> {
        self.carry_in_flight = false;
        let Some(tracker) = self.tracker.as_mut() else {
            return Ok(false);
        };
        let (prepared, moved) = match carried.outcome {
            CarryOutcome::Built(built) => *built,
            CarryOutcome::OutOfView(pyramid) => {
                tracker.recycle_pyramid(pyramid);
                return Ok(false);
            }
            CarryOutcome::Failed(e) => return Err(e.into()),
        };
        // Measured depth begun since is the better keyframe: it is installed after this one.
        if carried.map_epoch != self.map_epoch || carried.measured_begun != self.measured_begun {
            tracker.recycle_pyramid(prepared.into_pyramid());
            return Ok(false);
        }
        let frame_index = prepared.frame_index();
        let made = tracker.install_keyframe(prepared, self.carried_in_graph, true)?;
        if made {
            tracker.want_keyframe();
            // The timer restarts so that the next carry is due `carry_repeat_ns` from now
            // (at the earliest `carry_after_ns`, as before).
            let after_ns = self.carry_after_ns.unwrap_or(0);
            self.wanted_since_ns =
                Some(carried.stamp_ns - after_ns + self.carry_repeat_ns.max(after_ns));
            self.keyframe_depth = Some((frame_index, moved));
        }
        Ok(made)
    }
}

/// A carry begun by [`TrackerCore::begin_carry`]: the depth transfer and the keyframe build,
/// which need no tracker ([`CarryJob::run`], on any thread).
#[derive(Debug)]
pub struct CarryJob {
    config: TrackerConfig,
    camera: PinholeCamera,
    min_in_view: f64,
    keyframe_depth_m: DepthImage,
    camera_from_keyframe: Pose,
    color: Rgb8Image,
    frame: crate::tracking::TrackedFrame,
    stamp_ns: i64,
    map_epoch: u32,
    measured_begun: u64,
}

/// A finished [`CarryJob`], for [`TrackerCore::finish_carry`].
#[derive(Debug)]
pub struct CarriedKeyframe {
    stamp_ns: i64,
    map_epoch: u32,
    measured_begun: u64,
    outcome: CarryOutcome,
    /// Wall time of the job, ms.
    pub job_ms: f64,
}

#[derive(Debug)]
enum CarryOutcome {
    /// The keyframe and its depth.
    Built(Box<(crate::tracking::PreparedKeyframe, DepthImage)>),
    /// Under half of the depth landed in the frame's view: no keyframe (the frame's pyramid,
    /// for reuse).
    OutOfView(crate::tracking::FramePyramid),
    Failed(TrackingError),
}

/// A late keyframe begun by [`TrackerCore::rgbd_begin`]: its pyramid build and point
/// selection, which need no tracker ([`MeasuredJob::run`], on any thread).
#[derive(Debug)]
pub struct MeasuredJob {
    config: TrackerConfig,
    color: Rgb8Image,
    depth_m: DepthImage,
    frame: crate::tracking::TrackedFrame,
    stamp_ns: i64,
    interpolated: bool,
    map_epoch: u32,
    /// Late depth old enough to be moved into the newest tracked frame first
    /// ([`TrackerCore::with_late_depth_transfer`]).
    transfer: Option<LateTransfer>,
}

/// The newest tracked frame that a [`MeasuredJob`]'s late depth moves into.
#[derive(Debug)]
struct LateTransfer {
    camera: PinholeCamera,
    newest_stamp_ns: i64,
    newest_pose: Pose,
    /// The late frame's tracked pose.
    late_pose: Pose,
    newest_color: Rgb8Image,
    newest_frame: crate::tracking::TrackedFrame,
}

/// A finished [`MeasuredJob`], for [`TrackerCore::finish_measured`].
#[derive(Debug)]
pub struct MeasuredKeyframe {
    stamp_ns: i64,
    interpolated: bool,
    map_epoch: u32,
    prepared: Result<crate::tracking::PreparedKeyframe, TrackingError>,
    /// The keyframe's depth (with a transfer, the moved depth).
    depth_m: DepthImage,
    /// With a transfer: the newest frame's stamp and pose, and the late frame's pose.
    transferred: Option<(i64, Pose, Pose)>,
    /// The pyramid of the frame not made a keyframe, for reuse.
    spare: Option<crate::tracking::FramePyramid>,
    /// Wall time of the job, ms.
    pub job_ms: f64,
}

impl MeasuredJob {
    /// Builds the keyframe: of the newest frame with the depth moved into it when the job
    /// has a transfer and at least half of the depth lands in that view, else of the late
    /// frame with its own depth (as [`TrackerCore::rgbd`] decides).
    pub fn run(self) -> MeasuredKeyframe {
        let start = std::time::Instant::now();
        let mut spare = None;
        let moved = match self.transfer {
            Some(t) => {
                let newest_from_late = t.newest_pose.inverse() * t.late_pose;
                match transfer_mostly_in_view(&t.camera, &self.depth_m, &newest_from_late, true) {
                    Some(moved) => Some((t, moved)),
                    None => {
                        // Out of view: the late frame is the keyframe.
                        spare = Some(t.newest_frame.into_pyramid());
                        None
                    }
                }
            }
            None => None,
        };
        let (prepared, depth_m, transferred) = match moved {
            Some((t, moved)) => {
                spare = Some(self.frame.into_pyramid());
                (
                    t.newest_frame
                        .into_keyframe(&self.config, &t.newest_color, &moved),
                    moved,
                    Some((t.newest_stamp_ns, t.newest_pose, t.late_pose)),
                )
            }
            None => (
                self.frame
                    .into_keyframe(&self.config, &self.color, &self.depth_m),
                self.depth_m,
                None,
            ),
        };
        MeasuredKeyframe {
            stamp_ns: self.stamp_ns,
            interpolated: self.interpolated,
            map_epoch: self.map_epoch,
            prepared,
            depth_m,
            transferred,
            spare,
            job_ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }
}

/// What [`TrackerCore::rgbd_begin`] did.
// One per depth message, moved once (as `Outcome`, its large variant).
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum DepthStep {
    /// Handled at once.
    Done(Outcome),
    /// A late keyframe to build elsewhere.
    Build(Box<MeasuredJob>),
}

impl DepthStep {
    /// The outcome of a step that cannot defer (`rgbd`, `image`).
    fn done(self) -> Outcome {
        match self {
            Self::Done(o) => o,
            // Only `rgbd_begin` defers; a job here would be lost, so it is dropped as stale.
            Self::Build(_) => Outcome::Dropped(DropReason::Stale),
        }
    }
}

impl CarryJob {
    /// Moves the keyframe's depth into the frame and builds the frame's keyframe; the
    /// transfer on two threads with `parallel` (rayon's pool), else on the caller's alone.
    /// The result does not depend on `parallel`.
    pub fn run(self, parallel: bool) -> CarriedKeyframe {
        let start = std::time::Instant::now();
        let moved = transfer_in_view(
            &self.camera,
            &self.keyframe_depth_m,
            &self.camera_from_keyframe,
            self.min_in_view,
            parallel,
        );
        let outcome = match moved {
            Some(moved) => match self.frame.into_keyframe(&self.config, &self.color, &moved) {
                Ok(prepared) => CarryOutcome::Built(Box::new((prepared, moved))),
                Err(e) => CarryOutcome::Failed(e),
            },
            None => CarryOutcome::OutOfView(self.frame.into_pyramid()),
        };
        CarriedKeyframe {
            stamp_ns: self.stamp_ns,
            map_epoch: self.map_epoch,
            measured_begun: self.measured_begun,
            outcome,
            job_ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }
}

/// Where a late frame whose depth was moved into the newest frame goes once that frame became
/// the keyframe at `world_from_keyframe`: its tracked pose relative to the newest frame's
/// (`newest_pose`, `late_pose`: both as tracked), carried along with the keyframe's.
fn late_frame_pose(world_from_keyframe: Pose, newest_pose: &Pose, late_pose: &Pose) -> Pose {
    crate::geometry::lie::renormalised(world_from_keyframe * (newest_pose.inverse() * late_pose))
}

/// `depth_m` moved into the camera at `target_from_source` ([`transfer_depth`]), or `None`
/// when less than half of it lands in that view (a keyframe made from it would track little).
fn transfer_mostly_in_view(
    camera: &PinholeCamera,
    depth_m: &DepthImage,
    target_from_source: &Pose,
    parallel: bool,
) -> Option<DepthImage> {
    transfer_in_view(camera, depth_m, target_from_source, 0.5, parallel)
}

/// [`transfer_mostly_in_view`] with at least `fraction` of the valid depth landing in view.
fn transfer_in_view(
    camera: &PinholeCamera,
    depth_m: &DepthImage,
    target_from_source: &Pose,
    fraction: f64,
    parallel: bool,
) -> Option<DepthImage> {
    transfer_depth_with(camera, depth_m, target_from_source, f64::INFINITY, parallel)
        .filter(|(_, r)| {
            r.target_valid > 0 && r.target_valid as f64 >= fraction * r.source_valid as f64
        })
        .map(|(d, _)| d)
}

/// Keeps a copy of the new keyframe's depth in `kept`, reusing its buffer.
fn keep_keyframe_depth(
    kept: &mut Option<(usize, DepthImage)>,
    frame_index: usize,
    depth_m: &DepthImage,
) {
    match kept {
        Some((index, d)) => {
            *index = frame_index;
            d.clone_from(depth_m);
        }
        None => *kept = Some((frame_index, depth_m.clone())),
    }
}

/// The widest gap between two tracked frames across which a skipped frame's pose is
/// interpolated (a tracker that keeps a third of the images at 30 Hz leaves 0.1 s gaps).
const MAX_INTERPOLATION_GAP_NS: i64 = 250_000_000;

/// The pose of a frame that was not tracked (skipped under overload) but lies between two
/// consecutive tracked frames of `history` at most [`MAX_INTERPOLATION_GAP_NS`] apart:
/// interpolated (linear in translation, slerp in rotation) at its stamp. Depth for a skipped
/// frame can then still become a keyframe: the depth node takes the newest image, which the
/// tracker, busy with an older one, may never see. The status is the worse of the two.
fn interpolated_pose(
    history: &VecDeque<(i64, Pose, TrackingStatus)>,
    stamp_ns: i64,
) -> Option<(Pose, TrackingStatus)> {
    let (a, b) = history
        .iter()
        .zip(history.iter().skip(1))
        .find(|(a, b)| a.0 < stamp_ns && stamp_ns < b.0)?;
    if b.0 - a.0 > MAX_INTERPOLATION_GAP_NS {
        return None;
    }
    let t = (stamp_ns - a.0) as f64 / (b.0 - a.0) as f64;
    let status = match (a.2, b.2) {
        (TrackingStatus::Lost, _) | (_, TrackingStatus::Lost) => TrackingStatus::Lost,
        (TrackingStatus::Degraded, _) | (_, TrackingStatus::Degraded) => TrackingStatus::Degraded,
        _ => TrackingStatus::Ok,
    };
    Some((a.1.lerp_slerp(&b.1, t), status))
}

/// The first step of [`DepthPacer`]'s shedding (camera frames between tracked images):
/// every other image.
const PACE_FIRST_INTERVAL_FRAMES: f64 = 1.35;

/// Sheds images on purpose while depth comes late
/// ([`TrackerNodeConfig::pace_depth_age_frames`]).
///
/// The tracker runs un-niced and always has a newest image waiting on a CPU too slow for the
/// camera, so the niced depth network gets a tenth of what is left and its depth comes a
/// second or more late. The tracker cannot make the network faster, but it can leave it the
/// CPU: each depth older than the target lengthens the shortest time between two tracked
/// images (multiplicatively, from every other image up to the maximum), each one
/// under half the target shortens it, and in between it holds. Driven by the depth's age
/// itself, so it needs no estimate of the CPU's speed and does nothing where depth keeps up.
#[derive(Debug, Clone, Default)]
pub struct DepthPacer {
    interval_frames: f64,
    last_start_s: Option<f64>,
    /// The newest frame times (ms), at most [`PACE_FRAME_TIMES`].
    frame_ms: VecDeque<f64>,
}

/// Frame times [`DepthPacer::tracking_load`] takes the median of.
const PACE_FRAME_TIMES: usize = 31;

impl DepthPacer {
    /// An image was tracked in `ms` of wall time.
    pub fn tracked(&mut self, ms: f64) {
        if ms.is_finite() && ms >= 0.0 {
            if self.frame_ms.len() == PACE_FRAME_TIMES {
                self.frame_ms.pop_front();
            }
            self.frame_ms.push_back(ms);
        }
    }

    /// The share of one CPU that tracking every image would take: the median of the newest
    /// frame times over the camera's frame period (0 before the first). The median, not the
    /// mean: a few slow frames (a keyframe install, the CPU taken for a moment) pulled a
    /// mean of 4.7 ms frames over the gate on the lossy link.
    pub fn tracking_load(&self, frame_period_s: f64) -> f64 {
        if self.frame_ms.is_empty() {
            return 0.0;
        }
        let mut v: Vec<f64> = self.frame_ms.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2] * 1e-3 / frame_period_s
    }

    /// Depth came `age_frames` camera frames behind the newest image, the depth node taking
    /// `wait_frames` to answer (smoothed; `None`: no request answered yet, taken as slow),
    /// the camera sending one every `frame_period_s`; `config`'s `pace_*` settings.
    pub fn depth_arrived(
        &mut self,
        age_frames: f64,
        wait_frames: Option<f64>,
        frame_period_s: f64,
        config: &TrackerNodeConfig,
    ) {
        // Depth late while tracking is cheap, or while the depth node answers quickly: not
        // the CPU's doing, so as if it were in time.
        let cpu_short = self.tracking_load(frame_period_s) >= config.pace_min_tracking_load
            && wait_frames.is_none_or(|w| w >= config.pace_min_depth_wait_frames);
        let age_frames = if cpu_short { age_frames } else { 0.0 };
        self.step(
            age_frames,
            config.pace_depth_age_frames,
            config.pace_max_interval_frames,
        );
    }

    fn step(&mut self, age_frames: f64, target_frames: f64, max_interval: f64) {
        if !age_frames.is_finite() {
            // Not a measurement: nothing changes.
        } else if target_frames <= 0.0 {
            self.interval_frames = 0.0;
        } else if age_frames > target_frames {
            self.interval_frames = (self.interval_frames * 1.5)
                .max(PACE_FIRST_INTERVAL_FRAMES)
                .min(max_interval);
        } else if age_frames < 0.5 * target_frames {
            self.interval_frames *= 0.7;
            if self.interval_frames < PACE_FIRST_INTERVAL_FRAMES {
                self.interval_frames = 0.0;
            }
        }
    }

    /// Whether an image that is ready at `now_s` (monotonic seconds) is tracked, the camera
    /// sending one every `frame_period_s`; if so, it starts the next interval.
    pub fn admit(&mut self, now_s: f64, frame_period_s: f64) -> bool {
        let interval_s = self.interval_frames * frame_period_s;
        let admit = self.last_start_s.is_none_or(|t| now_s - t >= interval_s);
        if admit {
            self.last_start_s = Some(now_s);
        }
        admit
    }

    /// Stops shedding at once.
    pub fn release(&mut self) {
        self.interval_frames = 0.0;
    }

    /// The shortest time between tracked images now, in camera frames (0: every image).
    pub fn interval_frames(&self) -> f64 {
        self.interval_frames
    }
}

/// Whether the tracker keeps up with the camera, one status period at a time: how many
/// images it skipped (it always takes the newest) and how much of the period it spent
/// tracking.
#[derive(Debug, Clone, Default)]
pub struct LoadMonitor {
    busy_ms: f64,
    tracked: u64,
    images_at: u64,
    skipped_at: u64,
}

/// One status period's load, from [`LoadMonitor::close`].
#[derive(Debug, Clone, PartialEq)]
pub struct LoadReport {
    /// Seconds the period lasted.
    pub period_s: f64,
    /// Images received in it.
    pub images: u64,
    /// Of which skipped (newer ones were already waiting).
    pub skipped: u64,
    /// Frames tracked (images and depth frames).
    pub tracked: u64,
    /// Share of the period's wall time spent tracking.
    pub busy_fraction: f64,
    /// The thresholds were crossed.
    pub overloaded: bool,
}

impl LoadMonitor {
    /// Records one tracked frame that took `ms` of wall time.
    pub fn tracked(&mut self, ms: f64) {
        if ms.is_finite() {
            self.busy_ms += ms;
        }
        self.tracked += 1;
    }

    /// Closes a period of `period_s` seconds, given the running totals of images received and
    /// skipped, against the node's thresholds.
    pub fn close(
        &mut self,
        period_s: f64,
        images_total: u64,
        skipped_total: u64,
        config: &TrackerNodeConfig,
    ) -> LoadReport {
        let images = images_total.saturating_sub(self.images_at);
        let skipped = skipped_total.saturating_sub(self.skipped_at);
        let busy_fraction = if period_s > 0.0 {
            self.busy_ms * 1e-3 / period_s
        } else {
            0.0
        };
        let overloaded = (skipped > 0
            && skipped as f64 >= config.overload_skipped_fraction * images as f64)
            || busy_fraction >= config.overload_busy_fraction;
        let report = LoadReport {
            period_s,
            images,
            skipped,
            tracked: self.tracked,
            busy_fraction,
            overloaded,
        };
        *self = Self {
            images_at: images_total,
            skipped_at: skipped_total,
            ..Self::default()
        };
        report
    }
}

impl LoadReport {
    /// Why the period counts as overloaded (`None` when it does not).
    pub fn reason(&self) -> Option<String> {
        if !self.overloaded {
            return None;
        }
        let per_frame_ms = if self.tracked > 0 {
            self.busy_fraction * self.period_s * 1e3 / self.tracked as f64
        } else {
            0.0
        };
        let frame_period_ms = if self.images > 0 {
            self.period_s * 1e3 / self.images as f64
        } else {
            f64::NAN
        };
        Some(format!(
            "overloaded: skipped {} of {} images in the last {:.1} s, tracking busy {:.0} % \
             ({per_frame_ms:.1} ms per frame, an image every {frame_period_ms:.1} ms)",
            self.skipped,
            self.images,
            self.period_s,
            self.busy_fraction * 100.0
        ))
    }
}

fn stamp_ns(t: &Time) -> i64 {
    t.sec as i64 * 1_000_000_000 + t.nanosec as i64
}

/// The keyframe graph's worker thread: jobs in (from the tracking loop), corrections out.
/// The alignments run single-threaded: the tracker's own frames use rayon's pool, and a
/// worker job there would hold a frame up.
fn start_graph_worker(
    mut config: TrackerConfig,
    nice: i32,
    results: tokio::sync::mpsc::UnboundedSender<WorkerResult>,
) -> Result<WorkerThread<WorkerJob>, RosError> {
    config.parallel = false;
    WorkerThread::spawn(
        "edam-graph",
        nice,
        move |rx: std::sync::mpsc::Receiver<WorkerJob>| {
            let mut optimiser: Option<(u32, PinholeCamera, crate::tracking::GraphOptimiser)> = None;
            while let Ok(first) = rx.recv() {
                // Whatever waits is done now; all but the newest with the previous
                // keyframe's alignment only, so a worker that fell behind catches up.
                let mut batch = vec![first];
                batch.extend(rx.try_iter());
                let n = batch.len();
                for (i, w) in batch.into_iter().enumerate() {
                    let start = std::time::Instant::now();
                    let fresh = optimiser
                        .as_ref()
                        .is_none_or(|(e, c, _)| *e != w.map_epoch || *c != w.camera);
                    if fresh {
                        optimiser = Some((
                            w.map_epoch,
                            w.camera,
                            crate::tracking::GraphOptimiser::new(w.camera, config.clone()),
                        ));
                    }
                    let Some((_, _, opt)) = optimiser.as_mut() else {
                        continue;
                    };
                    let effort = w.effort(i + 1 < n);
                    let reduced = effort != crate::tracking::GraphEffort::Full;
                    let (correction, pyramid) = opt.run(w.job, effort);
                    let result = WorkerResult {
                        map_epoch: w.map_epoch,
                        correction,
                        pyramid,
                        job_ms: start.elapsed().as_secs_f64() * 1e3,
                        reduced,
                        backlog: n - i,
                    };
                    if results.send(result).is_err() {
                        return;
                    }
                }
            }
        },
    )
}

/// A job for the keyframe worker.
#[derive(Debug)]
enum BuildJob {
    Carry(Box<CarryJob>),
    Measured(Box<MeasuredJob>),
}

/// What the keyframe worker hands back, in the order the jobs came.
#[derive(Debug)]
enum Built {
    Carry(Box<CarriedKeyframe>),
    Measured(Box<MeasuredKeyframe>),
}

/// The keyframe worker ([`TrackerNodeConfig::carry_on_worker`],
/// [`TrackerNodeConfig::measured_keyframes_on_worker`]): carries and late keyframes in, built
/// keyframes out, one at a time in order, at `nice` (`keyframe_worker_nice`): a keyframe is
/// the next frames' reference, due within a frame period. The transfer runs on this thread alone,
/// since the tracker's frames need rayon's pool.
fn start_keyframe_worker(
    nice: i32,
    results: tokio::sync::mpsc::UnboundedSender<Built>,
) -> Result<WorkerThread<BuildJob>, RosError> {
    WorkerThread::spawn(
        "edam-keyframes",
        nice,
        move |rx: std::sync::mpsc::Receiver<BuildJob>| {
            while let Ok(job) = rx.recv() {
                let built = match job {
                    BuildJob::Carry(j) => Built::Carry(Box::new(j.run(false))),
                    BuildJob::Measured(j) => Built::Measured(Box::new(j.run())),
                };
                if results.send(built).is_err() {
                    return;
                }
            }
        },
    )
}

fn keyframe_poses_msg(
    config: &TrackerNodeConfig,
    stamp: Time,
    update: &PoseUpdate,
) -> msgs::KeyframePoses {
    msgs::KeyframePoses {
        header: Header {
            stamp,
            frame_id: config.map_frame.clone(),
        },
        map_epoch: update.map_epoch,
        poses: update
            .poses
            .iter()
            .map(|(id, p)| msgs::KeyframePose {
                keyframe_id: *id,
                pose: pose_msg(p),
            })
            .collect(),
    }
}

/// How long a depth request waits for depth before it is sent again.
const DEPTH_REQUEST_TIMEOUT: std::time::Duration = std::time::Duration::from_millis(500);

/// The tracker node's counters, declared up front ([`NodeStats::declare`]): each is on
/// `/edam/status` from the first message, and adding to another is a bug (debug builds panic).
pub const COUNTERS: &[&str] = &[
    "images",
    "images_missed",
    "images_skipped_overload",
    "images_paced",
    "malformed_camera_info",
    "malformed_images",
    "malformed_depth",
    "errors",
    "initialising",
    "ok",
    "degraded",
    "lost",
    "reanchors",
    "resets",
    "depth_frames",
    "depth_requests",
    "dropped_no_camera_info",
    "dropped_stale",
    "dropped_wrong_size",
    "keyframes",
    "keyframes_from_late_depth",
    "keyframes_interpolated",
    "keyframes_transferred",
    "keyframes_refined",
    "keyframes_refine_refused",
    "keyframes_carried",
    "carries_refused",
    "keyframes_unsent_no_subscriber",
    "keyframe_pose_updates",
    "keyframe_pose_updates_unsent_no_subscriber",
    "keyframe_poses_sent",
    "graph_jobs",
    "graph_jobs_done",
    "graph_jobs_reduced",
    "graph_jobs_unaligned",
    "graph_corrections_stale",
    "graph_worker_gone",
    "overload_onsets",
    "overloaded_periods",
];

/// Runs the tracker node until SIGINT/SIGTERM.
pub fn run(
    config: TrackerNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    config.validate()?;
    tokio_runtime()?.block_on(run_async(config, net, use_sim_time))
}

/// The node's inputs in the order `select!` polls them, each handed to one [`TrackerNode`]
/// method: the loop is the node's whole schedule.
async fn run_async(
    config: TrackerNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    let options = super::params::node_options(&config, use_sim_time);
    let mut rt = NodeRuntime::start_node("tracker", options, &net, use_sim_time)?;
    let node = &mut rt.node;
    let image_sub = image_input::subscribe(node, config.image_transport, config.image_reliability)?;
    let info_sub = topics::subscription(node, &topics::CAMERA_INFO)?;
    let depth_sub = topics::subscription(node, &topics::DEPTH)?;
    let outputs = TrackerOutputs::create(node, &config)?;
    // The keyframe graph off the tracking loop: keyframes go to the worker, corrections come
    // back through `corrections` and are adopted between frames.
    let (results_tx, mut corrections) = tokio::sync::mpsc::unbounded_channel::<WorkerResult>();
    let mut n = TrackerNode::new(config, rt, outputs, results_tx)?;
    n.rt.ready();

    let mut images = std::pin::pin!(image_sub.stream());
    let mut infos = std::pin::pin!(info_sub.async_stream());
    let mut depths = std::pin::pin!(depth_sub.async_stream());
    let mut status_tick = interval(n.config.status_period_s);
    let mut path_tick = interval(n.config.path_period_s);
    let mut service_tick = interval(0.05);
    let mut shutdown = std::pin::pin!(shutdown_signal());
    n.stats.update_rates(n.rt.uptime_s());
    loop {
        // Back to the runtime once per message: while input is always ready (a CPU that
        // does not keep up), the loop would never return Pending, the timer driver would
        // never run, and the status, service and other ticks would stop (seen: 10 status
        // messages in 53 s from an overloaded tracker).
        tokio::task::yield_now().await;
        // Each arm finishes its message before the next select: a signal is handled between
        // frames, never in the middle of one.
        let tracked = tokio::select! {
            sig = &mut shutdown => {
                tracing::info!("{}: stopping the tracker", sig?);
                break;
            }
            Some(r) = infos.next() => {
                n.camera_info(r);
                None
            }
            Some(r) = images.next() => n.images(r, || images.next().now_or_never().flatten()),
            Some(r) = depths.next() => n.depth(r),
            Some(result) = corrections.recv() => {
                n.correction(result);
                None
            }
            built = n.built_rx.recv(), if n.keyframe_worker.is_some() => match built {
                Some(built) => n.on_built(built),
                // The worker ended (it panicked): nothing it was building will come.
                None => {
                    n.keyframe_worker_gone();
                    None
                }
            },
            _ = service_tick.tick() => {
                n.services();
                None
            }
            _ = path_tick.tick() => {
                n.publish_path();
                None
            }
            _ = status_tick.tick() => {
                n.status_tick();
                None
            }
        };
        n.feed_graph();
        n.request_depth();
        if let Some(t) = tracked {
            n.publish_outcome(t);
            n.carry_keyframe_depth();
        }
    }
    n.finish()
}

/// The tracker node's publishers and its service.
struct TrackerOutputs {
    pose: Output<msgs::PoseStamped>,
    path: Output<msgs::Path>,
    tf: Output<msgs::TfMessage>,
    keyframe: Output<msgs::Keyframe>,
    keyframe_poses: Output<msgs::KeyframePoses>,
    depth_wanted: Output<Header>,
    status: StatusOutput,
    reset: ros2_client::Server<msgs::ResetTrackerRequest, msgs::ResetTrackerResponse>,
}

impl TrackerOutputs {
    fn create(node: &mut ros2_client::Node, config: &TrackerNodeConfig) -> Result<Self, RosError> {
        Ok(Self {
            pose: Output::create(node, topics::POSE)?,
            path: Output::create(node, topics::PATH)?,
            tf: Output::create(node, topics::TF)?,
            keyframe: Output::create(node, topics::KEYFRAME)?,
            keyframe_poses: Output::create(node, topics::KEYFRAME_POSES)?,
            depth_wanted: Output::create(node, topics::DEPTH_WANTED)?,
            status: StatusOutput::create(node, &config.map_frame)?,
            reset: topics::server(node, "reset_tracker", "ResetTracker")?,
        })
    }
}

/// A frame the core tracked (or a late depth it promoted), waiting to be published.
struct TrackedInput {
    outcome: Outcome,
    header: Header,
    /// Image (or depth) source stamp to now, ms: NaN without a source stamp.
    latency_ms: f64,
    /// The pseudo-RGBD message, kept for the keyframe it may become.
    depth: Option<msgs::PseudoRgbd>,
}

/// A depth message's outcome, to publish (the message kept for the keyframe it may be).
fn depth_input(outcome: Outcome, m: msgs::PseudoRgbd, latency_ms: f64) -> TrackedInput {
    TrackedInput {
        outcome,
        header: m.header.clone(),
        latency_ms,
        depth: Some(m),
    }
}

/// Everything the tracker node keeps between messages: the pure [`TrackerCore`], the
/// node's statistics and outputs, and the small pieces of loop state (the path, depth
/// requests, load, the graph worker's bookkeeping). Each method is one input's handling.
struct TrackerNode {
    config: TrackerNodeConfig,
    rt: NodeRuntime,
    out: TrackerOutputs,
    core: TrackerCore,
    stats: NodeStats,
    trajectory: Option<TumAppender>,
    path: msgs::Path,
    path_changed: bool,
    image_gaps: super::diag::GapCounter,
    /// Depth on demand (the depth node's `on_demand`): one request per keyframe wanted, sent
    /// again when depth arrives and a keyframe is still wanted, or after
    /// DEPTH_REQUEST_TIMEOUT without depth (a lost request, a depth node that started later).
    request_sent: Option<std::time::Instant>,
    /// How long depth took to come after its request, smoothed (ms).
    depth_wait_ms: Option<f64>,
    pacer: DepthPacer,
    /// The stamp of the first image since the map was last unanchored (None once anchored).
    unanchored_since_ns: Option<i64>,
    /// The camera's frame period (s), smoothed over the image stamps.
    frame_period_s: f64,
    newest_stamp: Time,
    /// Load per status period, and the newest frame's status, combined into the message at
    /// each status tick.
    load: LoadMonitor,
    load_since_s: f64,
    frame_status: (u8, String),
    last_overloaded: bool,
    worker: Option<WorkerThread<WorkerJob>>,
    jobs_in_flight: u64,
    /// The keyframe worker ([`TrackerNodeConfig::carry_on_worker`]), what it hands back, and
    /// the depth messages of the late keyframes it is building (oldest first).
    keyframe_worker: Option<WorkerThread<BuildJob>>,
    built_rx: tokio::sync::mpsc::UnboundedReceiver<Built>,
    building: VecDeque<(msgs::PseudoRgbd, f64)>,
    backlog_max: usize,
    /// [`TrackerCore::late_refinements`] as last counted.
    refinements_counted: (u64, u64),
}

impl TrackerNode {
    fn new(
        config: TrackerNodeConfig,
        rt: NodeRuntime,
        out: TrackerOutputs,
        results: tokio::sync::mpsc::UnboundedSender<WorkerResult>,
    ) -> Result<Self, RosError> {
        // A new process is a new map: the epoch comes from the wall clock so that a restarted
        // tracker never reuses its predecessor's epoch (the fusion node starts a new map on it).
        let epoch0 = (super::runtime::wall_now_ns() / 1_000_000_000) as u32;
        let core = TrackerCore::for_node(&config, epoch0);
        let mut stats = NodeStats::new("tracker");
        stats.declare(COUNTERS);
        stats.set("map_epoch", core.map_epoch());
        tracing::info!(
            "tracker started, map epoch {}: waiting for camera_info and depth",
            core.map_epoch()
        );
        let trajectory = if config.trajectory_out.is_empty() {
            None
        } else {
            Some(TumAppender::create(std::path::Path::new(
                &config.trajectory_out,
            ))?)
        };
        let graph = &config.tracker.graph;
        let worker = if graph.enabled && graph.on_worker {
            Some(start_graph_worker(
                config.tracker.clone(),
                config.graph_worker_nice,
                results,
            )?)
        } else {
            None
        };
        let (built_tx, built_rx) = tokio::sync::mpsc::unbounded_channel();
        let wanted = (config.carry_keyframe_depth && config.carry_on_worker)
            || config.measured_keyframes_on_worker;
        let keyframe_worker = if wanted {
            Some(start_keyframe_worker(
                config.keyframe_worker_nice,
                built_tx,
            )?)
        } else {
            None
        };
        let path = msgs::Path {
            header: Header {
                stamp: Time::default(),
                frame_id: config.map_frame.clone(),
            },
            poses: Vec::new(),
        };
        let load_since_s = rt.uptime_s();
        Ok(Self {
            config,
            rt,
            out,
            core,
            stats,
            trajectory,
            path,
            path_changed: false,
            image_gaps: super::diag::GapCounter::default(),
            request_sent: None,
            depth_wait_ms: None,
            pacer: DepthPacer::default(),
            unanchored_since_ns: None,
            frame_period_s: 1.0 / 30.0,
            newest_stamp: Time::default(),
            load: LoadMonitor::default(),
            load_since_s,
            frame_status: (LEVEL_WARN, "waiting for camera_info and depth".to_string()),
            last_overloaded: false,
            worker,
            jobs_in_flight: 0,
            backlog_max: 0,
            refinements_counted: (0, 0),
            keyframe_worker,
            built_rx,
            building: VecDeque::new(),
        })
    }

    fn camera_info(&mut self, r: ReadResult<(msgs::CameraInfo, MessageInfo)>) {
        let topic = topics::CAMERA_INFO.name;
        let Some((info, _)) = accept(&mut self.stats, "malformed_camera_info", topic, r) else {
            return;
        };
        let camera = match camera_from_info(&info) {
            Ok(c) => c,
            Err(e) => {
                let what = "malformed /endoscope/camera_info";
                return self.stats.error("malformed_camera_info", what, &e);
            }
        };
        match self.core.set_camera(camera) {
            Ok(true) => {
                self.stats.set("map_epoch", self.core.map_epoch());
                tracing::info!(
                    "camera {}x{} fx {:.1}: tracking (map epoch {})",
                    camera.width,
                    camera.height,
                    camera.fx,
                    self.core.map_epoch()
                );
            }
            Ok(false) => {}
            Err(e) => self
                .stats
                .error("malformed_camera_info", "camera_info refused", &e),
        }
    }

    /// Tracks the newest of the images already received, `first` and whatever `more` still
    /// yields: the rest (the CPU did not keep up) are skipped and counted, so the pose latency
    /// is one frame's tracking, not a queue's. Taking them is cheap (no decoding), and they
    /// still count for the gap counter, so skipped is not reported as missed.
    fn images(
        &mut self,
        first: ReadResult<(CameraImage, MessageInfo)>,
        mut more: impl FnMut() -> Option<ReadResult<(CameraImage, MessageInfo)>>,
    ) -> Option<TrackedInput> {
        let topic = self.config.image_transport.topic().name;
        let mut newest: Option<(CameraImage, MessageInfo)> = None;
        let mut next = Some(first);
        while let Some(r) = next.take() {
            if let Some((img, info)) = accept(&mut self.stats, "malformed_images", topic, r) {
                self.stats.add("images", 1);
                // The camera's frame period, smoothed, from the stamps (for DepthPacer).
                let dt_s =
                    (stamp_ns(&img.header().stamp) - stamp_ns(&self.newest_stamp)) as f64 * 1e-9;
                if self.newest_stamp != Time::default() && dt_s > 0.0 && dt_s < 1.0 {
                    self.frame_period_s = 0.9 * self.frame_period_s + 0.1 * dt_s;
                }
                self.newest_stamp = img.header().stamp;
                self.image_gaps
                    .observe(info.publisher_gid().to_bytes16(), info.sequence_number());
                // A bad image is counted as bad, skipped or not; only a good one can be the
                // newest to track.
                if let Err(e) = img.check() {
                    self.stats
                        .error("malformed_images", "malformed image dropped", &e);
                } else if newest.replace((img, info)).is_some() {
                    self.stats.add("images_skipped_overload", 1);
                }
            }
            next = more();
        }
        let (img, info) = newest?;
        // Before the map is anchored, no depth at all is depth as late as the wait so far:
        // on a CPU too slow for the camera, the images the tracker cannot use yet had kept
        // the niced depth node from making the first depth for seconds (debug build, one CPU,
        // 180 Hz: 1237 of 1440 images before the anchor, in the build before the pacer too).
        if self.core.anchored() {
            // Anchored: the shedding for the wait is over (the depth's own age decides now).
            if self.unanchored_since_ns.take().is_some() {
                self.pacer.release();
            }
        } else {
            let newest_ns = stamp_ns(&self.newest_stamp);
            let since_ns = *self.unanchored_since_ns.get_or_insert(newest_ns);
            let waited_frames = (newest_ns - since_ns) as f64 * 1e-9 / self.frame_period_s;
            self.pacer
                .depth_arrived(waited_frames, None, self.frame_period_s, &self.config);
        }
        // Shed on purpose while depth is late (DepthPacer): the keyframes that are ready are
        // still installed and sent.
        if !self.pacer.admit(self.rt.uptime_s(), self.frame_period_s) {
            self.stats.add("images_skipped_overload", 1);
            self.stats.add("images_paced", 1);
            self.install_built();
            return None;
        }
        let color = match img.decode() {
            Ok(c) => c,
            Err(e) => {
                self.stats
                    .error("malformed_images", "malformed image dropped", &e);
                return None;
            }
        };
        // A keyframe that is ready is this image's reference.
        self.install_built();
        // How old the image is when tracking starts: with the newest taken, at most about a
        // frame period plus what the last frame took.
        if let Some(t) = info.source_timestamp() {
            self.stats.latency("image_age", wall_ms_since(t));
        }
        let start = std::time::Instant::now();
        match self.core.image(stamp_ns(&img.header().stamp), &color) {
            Ok(outcome) => {
                let ms = start.elapsed().as_secs_f64() * 1e3;
                self.stats.latency("track", ms);
                self.load.tracked(ms);
                self.pacer.tracked(ms);
                Some(TrackedInput {
                    outcome,
                    header: img.header().clone(),
                    latency_ms: info.source_timestamp().map_or(f64::NAN, wall_ms_since),
                    depth: None,
                })
            }
            Err(e) => {
                self.stats.error("errors", "tracking error", &e);
                None
            }
        }
    }

    /// Installs (and sends) the keyframes the keyframe worker has ready.
    fn install_built(&mut self) {
        while let Ok(b) = self.built_rx.try_recv() {
            if let Some(t) = self.on_built(b) {
                self.publish_outcome(t);
            }
        }
    }

    fn depth(&mut self, r: ReadResult<(msgs::PseudoRgbd, MessageInfo)>) -> Option<TrackedInput> {
        let (m, info) = accept(&mut self.stats, "malformed_depth", topics::DEPTH.name, r)?;
        self.stats.add("depth_frames", 1);
        if let Some(t) = self.request_sent.take() {
            // Smoothed over a few requests: one slow frame is not a slow CPU.
            let ms = t.elapsed().as_secs_f64() * 1e3;
            self.stats.latency("depth_wait", ms);
            self.depth_wait_ms = Some(self.depth_wait_ms.map_or(ms, |m| 0.7 * m + 0.3 * ms));
        }
        // How far the depth's image is behind the newest image: what the tracking's accuracy
        // follows (the request's wait leaves out how old the image it was for already was).
        let age_ns = stamp_ns(&self.newest_stamp) - stamp_ns(&m.header.stamp);
        if self.newest_stamp != Time::default() && age_ns >= 0 {
            let age_s = age_ns as f64 * 1e-9;
            self.stats.latency("depth_age", age_s * 1e3);
            let period_s = self.frame_period_s;
            let wait_frames = self.depth_wait_ms.map(|ms| ms * 1e-3 / period_s);
            self.pacer
                .depth_arrived(age_s / period_s, wait_frames, period_s, &self.config);
        }
        let decoded = rgb_from_image(&m.color, "/edam/depth color")
            .and_then(|c| depth_from_image(&m.depth, "/edam/depth depth").map(|d| (c, d)));
        let (color, depth) = match decoded {
            Ok(d) => d,
            Err(e) => {
                self.stats
                    .error("malformed_depth", "malformed /edam/depth dropped", &e);
                return None;
            }
        };
        // Before anchoring, the depth's own camera_info will do when /endoscope/camera_info
        // has not come yet.
        if !self.core.anchored()
            && let Ok(camera) = camera_from_info(&m.camera_info)
            && self.core.set_camera(camera).unwrap_or(false)
        {
            self.stats.set("map_epoch", self.core.map_epoch());
            tracing::info!(
                "camera {}x{} fx {:.1} (from /edam/depth): tracking (map epoch {})",
                camera.width,
                camera.height,
                camera.fx,
                self.core.map_epoch()
            );
        }
        let start = std::time::Instant::now();
        let stamp = stamp_ns(&m.header.stamp);
        let defer = self.config.measured_keyframes_on_worker && self.keyframe_worker.is_some();
        let step = if defer {
            self.core.rgbd_begin(stamp, &color, &depth)
        } else {
            self.core.rgbd(stamp, &color, &depth).map(DepthStep::Done)
        };
        let latency_ms = info.source_timestamp().map_or(f64::NAN, wall_ms_since);
        let step = match step {
            Ok(step) => step,
            Err(e) => {
                self.stats.error("errors", "tracking error", &e);
                return None;
            }
        };
        let ms = start.elapsed().as_secs_f64() * 1e3;
        self.stats.latency("track", ms);
        // Apart too: a frame with depth (tracked with it, or made a keyframe) costs more, and
        // delays the next image by as much.
        self.stats.latency("depth_frame", ms);
        self.load.tracked(ms);
        match step {
            DepthStep::Done(outcome) => Some(depth_input(outcome, m, latency_ms)),
            DepthStep::Build(job) => {
                let job = BuildJob::Measured(job);
                if let Some(w) = self.keyframe_worker.as_ref()
                    && w.send(job)
                {
                    self.building.push_back((m, latency_ms));
                } else {
                    // The job is lost with the thread; the depth is asked for again.
                    self.keyframe_worker_gone();
                }
                None
            }
        }
    }

    /// Adopts a correction from the graph worker and sends the keyframe poses it moved.
    fn correction(&mut self, result: WorkerResult) {
        let stats = &mut self.stats;
        self.jobs_in_flight = self.jobs_in_flight.saturating_sub(1);
        stats.add("graph_jobs_done", 1);
        stats.latency("graph_job", result.job_ms);
        if result.reduced {
            stats.add("graph_jobs_reduced", 1);
        }
        self.backlog_max = self.backlog_max.max(result.backlog);
        stats.set("graph_backlog_max", self.backlog_max);
        let update = result.correction.update;
        let totals = result.correction.totals;
        let start = std::time::Instant::now();
        let Some(u) = self.core.adopt(result) else {
            stats.add("graph_corrections_stale", 1);
            return;
        };
        stats.latency("graph_adopt", start.elapsed().as_secs_f64() * 1e3);
        stats.set("graph_window_edges", totals.window_edges);
        stats.set("graph_loop_edges", totals.loop_edges);
        stats.set("graph_place_edges", totals.place_edges);
        stats.set("graph_fallback_edges", totals.fallback_edges);
        stats.latency("graph_correction_mm", update.correction_m * 1e3);
        if u.poses.is_empty() {
            return;
        }
        stats.add("keyframe_pose_updates", 1);
        stats.add("keyframe_poses_sent", u.poses.len() as u64);
        if self.out.keyframe_poses.listened(&self.rt.node) {
            let m = keyframe_poses_msg(&self.config, self.newest_stamp, &u);
            self.out.keyframe_poses.send(m);
        } else {
            stats.add("keyframe_pose_updates_unsent_no_subscriber", 1);
        }
    }

    /// Answers `/edam/reset_tracker` requests.
    fn services(&mut self) {
        while let Ok(Some((id, _req))) = self.out.reset.receive_request() {
            self.core.reset();
            self.stats.add("resets", 1);
            self.stats.set("map_epoch", self.core.map_epoch());
            self.path.poses.clear();
            self.path_changed = true;
            tracing::warn!("reset requested: new map epoch {}", self.core.map_epoch());
            let resp = msgs::ResetTrackerResponse {
                success: true,
                message: format!("tracker reset; map epoch {}", self.core.map_epoch()),
                map_epoch: self.core.map_epoch(),
            };
            if let Err(e) = self.out.reset.send_response(id, resp) {
                tracing::warn!("cannot answer /edam/reset_tracker: {e:?}");
            }
        }
    }

    fn publish_path(&mut self) {
        // Only for a listener (topics::has_subscribers): a 2000-pose path twice a second to
        // nobody grew the tracker by 300 MB in 10 minutes. The flag stays set, so a viewer
        // that joins gets the path at the next tick.
        if self.path_changed && self.out.path.listened(&self.rt.node) {
            self.path.header.stamp = self
                .path
                .poses
                .last()
                .map(|p| p.header.stamp)
                .unwrap_or_default();
            self.out.path.send(self.path.clone());
            self.path_changed = false;
        }
    }

    fn status_tick(&mut self) {
        let now_s = self.rt.uptime_s();
        let stats = &mut self.stats;
        stats.update_rates(now_s);
        let missed = self.image_gaps.missing;
        stats.add(
            "images_missed",
            missed.saturating_sub(stats.count("images_missed")),
        );
        let report = self.load.close(
            now_s - self.load_since_s,
            stats.count("images"),
            stats.count("images_skipped_overload"),
            &self.config,
        );
        self.load_since_s = now_s;
        stats.set("busy_fraction", format!("{:.2}", report.busy_fraction));
        stats.set("overloaded", report.overloaded);
        let (level, message) = &self.frame_status;
        // Set here, not where depth arrives: the shedding also changes while the map waits
        // for its first depth, and at the anchor.
        let paced_ms = self.pacer.interval_frames() * self.frame_period_s * 1e3;
        stats.set("pace_interval_ms", format!("{paced_ms:.0}"));
        let why = report.reason().map(|why| {
            if paced_ms > 0.0 {
                format!("{why}; shedding images on purpose (one per {paced_ms:.0} ms) while depth comes late")
            } else {
                why
            }
        });
        match why {
            Some(why) => {
                stats.add("overloaded_periods", 1);
                if !self.last_overloaded {
                    // Each onset, rate-limited: load can come and go every period.
                    stats.error("overload_onsets", "tracker", &why);
                }
                stats.status((*level).max(LEVEL_WARN), format!("{message}; {why}"));
            }
            None => stats.status(*level, message.clone()),
        }
        self.last_overloaded = report.overloaded;
        if let Some(t) = self.trajectory.as_mut()
            && let Err(e) = t.flush()
        {
            tracing::warn!("{e}");
        }
        self.out.status.publish(&self.rt, &self.stats);
        tracing::debug!("{}", self.stats.summary());
    }

    /// Hands the core's pending keyframe-graph job to the worker.
    fn feed_graph(&mut self) {
        let Some(w) = self.worker.as_ref() else {
            return;
        };
        let Some(mut job) = self.core.take_graph_job() else {
            return;
        };
        let reduce_ms = self.config.graph_reduce_above_depth_wait_ms;
        job.reduced = reduce_ms > 0.0 && self.depth_wait_ms.is_some_and(|ms| ms > reduce_ms);
        if self.jobs_in_flight >= self.config.graph_max_jobs_in_flight {
            job.unaligned = true;
            self.core
                .recycle_pyramid(std::mem::take(&mut job.job.pyramid));
            self.stats.add("graph_jobs_unaligned", 1);
        }
        if w.send(job) {
            self.jobs_in_flight += 1;
            self.stats.add("graph_jobs", 1);
            self.stats.set("graph_jobs_in_flight", self.jobs_in_flight);
        } else {
            self.stats.add("graph_worker_gone", 1);
        }
    }

    /// Asks for depth while the core wants a keyframe (see `request_sent`).
    fn request_depth(&mut self) {
        if !self.core.wants_depth() {
            self.request_sent = None;
        } else if self
            .request_sent
            .is_none_or(|t| t.elapsed() >= DEPTH_REQUEST_TIMEOUT)
        {
            let request = Header {
                stamp: self.newest_stamp,
                frame_id: self.config.camera_frame.clone(),
            };
            if self.out.depth_wanted.send(request) {
                self.stats.add("depth_requests", 1);
            }
            self.request_sent = Some(std::time::Instant::now());
        }
    }

    /// Publishes what tracking a frame gave: its pose (on `/edam/pose`, `/tf`, the path and
    /// the trajectory file) and the keyframe it made.
    fn publish_outcome(&mut self, t: TrackedInput) {
        match t.outcome {
            Outcome::Dropped(reason) => self.stats.add(reason.counter(), 1),
            Outcome::Promoted {
                stamp_ns,
                world_from_camera,
                keyframe_id,
                reanchored,
                interpolated,
                transferred_to_ns,
            } => {
                let totals = self.core.late_refinements();
                let seen = self.refinements_counted;
                // Fewer than counted: a new camera's tracker counts from 0.
                let delta = |now: u64, then: u64| if now < then { now } else { now - then };
                self.refinements_counted = totals;
                let stats = &mut self.stats;
                stats.add("keyframes_refined", delta(totals.0, seen.0));
                stats.add("keyframes_refine_refused", delta(totals.1, seen.1));
                stats.add("keyframes", 1);
                stats.add("keyframes_from_late_depth", 1);
                if interpolated {
                    stats.add("keyframes_interpolated", 1);
                }
                if transferred_to_ns.is_some() {
                    stats.add("keyframes_transferred", 1);
                }
                // How far behind the newest tracked image the depth's own frame is (what
                // `transfer_late_depth_min_age_s` is compared with): the baseline a late
                // keyframe would leave, which the depth node's wait alone does not show.
                if let Some(newest) = self.core.newest_stamp_ns() {
                    stats.latency("late_depth_age", (newest - stamp_ns) as f64 * 1e-6);
                }
                if reanchored {
                    stats.add("reanchors", 1);
                    tracing::warn!(
                        "tracking lost: re-anchored on the depth of {:.3} s",
                        stamp_ns as f64 * 1e-9
                    );
                }
                if let Some(m) = t.depth {
                    let status = if reanchored {
                        msgs::Keyframe::STATUS_REANCHORED
                    } else {
                        msgs::Keyframe::STATUS_OK
                    };
                    self.send_keyframe(stamp_ns, &world_from_camera, keyframe_id, m, status);
                }
            }
            Outcome::Tracked(tracked) => {
                self.publish_tracked(&tracked, &t.header, t.latency_ms, t.depth)
            }
        }
    }

    fn publish_tracked(
        &mut self,
        t: &Tracked,
        header: &Header,
        latency_ms: f64,
        depth: Option<msgs::PseudoRgbd>,
    ) {
        let r = &t.result;
        let (counter, level, message) = match (t.anchored, r.status) {
            (false, _) => (
                "initialising",
                LEVEL_WARN,
                format!(
                    "initialising: waiting for depth (map epoch {})",
                    self.core.map_epoch()
                ),
            ),
            (true, TrackingStatus::Ok) => ("ok", LEVEL_OK, "tracking".to_string()),
            (true, TrackingStatus::Degraded) => {
                ("degraded", LEVEL_WARN, "tracking degraded".to_string())
            }
            (true, TrackingStatus::Lost) => ("lost", LEVEL_ERROR, "tracking lost".to_string()),
        };
        self.stats.add(counter, 1);
        self.frame_status = (level, message);
        if r.reanchored {
            tracing::warn!(
                "tracking lost at {:.3} s: re-anchored the keyframe there",
                r.timestamp_s
            );
        }
        if t.anchored && r.status != TrackingStatus::Lost {
            self.publish_pose(t, header, latency_ms);
        }
        if let (Some(id), Some(m)) = (t.keyframe_id, depth) {
            self.stats.add("keyframes", 1);
            let status = if r.reanchored {
                msgs::Keyframe::STATUS_REANCHORED
            } else if r.status == TrackingStatus::Degraded {
                msgs::Keyframe::STATUS_DEGRADED
            } else {
                msgs::Keyframe::STATUS_OK
            };
            self.send_keyframe(t.stamp_ns, &r.world_from_camera, id, m, status);
        }
    }

    fn publish_pose(&mut self, t: &Tracked, header: &Header, latency_ms: f64) {
        let r = &t.result;
        let pose_stamped = msgs::PoseStamped {
            header: Header {
                stamp: time_from_ns(t.stamp_ns),
                frame_id: self.config.map_frame.clone(),
            },
            pose: pose_msg(&r.world_from_camera),
        };
        self.out.pose.send(pose_stamped.clone());
        self.stats.latency("image_to_pose", latency_ms);
        if self.config.publish_tf && self.out.tf.listened(&self.rt.node) {
            let child = if header.frame_id.is_empty() {
                &self.config.camera_frame
            } else {
                &header.frame_id
            };
            self.out.tf.send(tf_message(&pose_stamped, child));
        }
        if self.path.poses.len() == self.config.path_max_poses.max(1) {
            self.path.poses.remove(0);
        }
        self.path.poses.push(pose_stamped);
        self.path_changed = true;
        if let Some(traj) = self.trajectory.as_mut()
            && let Err(e) = traj.append(&TimedPose {
                timestamp_s: r.timestamp_s,
                world_from_camera: r.world_from_camera,
            })
        {
            tracing::warn!("{e}");
        }
    }

    /// Publishes a keyframe when the fusion node listens; counts it unsent otherwise
    /// (volatile topic: nothing a subscriber could see is lost; see topics::has_subscribers).
    fn send_keyframe(
        &mut self,
        stamp_ns: i64,
        pose: &Pose,
        keyframe_id: u32,
        frame: msgs::PseudoRgbd,
        status: u8,
    ) {
        if !self.out.keyframe.listened(&self.rt.node) {
            self.stats.add("keyframes_unsent_no_subscriber", 1);
            return;
        }
        let kf = keyframe_msg(
            &self.config,
            &self.core,
            stamp_ns,
            pose,
            keyframe_id,
            frame,
            status,
        );
        self.out.keyframe.send(kf);
    }

    /// After the pose is out, so that a carried keyframe's depth transfer and keyframe build
    /// are not in that pose's latency: on the carry's worker, or here (the next image waits
    /// for them).
    fn carry_keyframe_depth(&mut self) {
        let start = std::time::Instant::now();
        let Some(job) = self.core.begin_carry() else {
            return;
        };
        let worker = self
            .keyframe_worker
            .as_ref()
            .filter(|_| self.config.carry_on_worker);
        match worker {
            Some(w) => {
                self.load.tracked(start.elapsed().as_secs_f64() * 1e3);
                if !w.send(BuildJob::Carry(Box::new(job))) {
                    self.keyframe_worker_gone();
                }
            }
            None => {
                let carried = job.run(true);
                self.finish_carry(carried, start);
            }
        }
    }

    /// The worker thread is gone (it panicked): the core must not wait for it, and the
    /// keyframes are built here from now on.
    fn keyframe_worker_gone(&mut self) {
        if self.keyframe_worker.take().is_none() {
            return;
        }
        self.stats.add("errors", 1);
        tracing::error!("the keyframe worker thread is gone: keyframes are built inline");
        // What it was building is lost: the core stops waiting for it (and wants depth again).
        self.core.abandon_builds();
        self.building.clear();
    }

    /// A keyframe from the worker, installed between two frames; a late one's outcome, to
    /// publish.
    fn on_built(&mut self, built: Built) -> Option<TrackedInput> {
        match built {
            Built::Carry(c) => {
                self.install_carried(*c);
                None
            }
            Built::Measured(m) => {
                self.stats.latency("keyframe_job", m.job_ms);
                let start = std::time::Instant::now();
                let outcome = self.core.finish_measured(*m);
                let ms = start.elapsed().as_secs_f64() * 1e3;
                self.load.tracked(ms);
                let (depth, latency_ms) = self.building.pop_front()?;
                match outcome {
                    Ok(outcome) => Some(depth_input(outcome, depth, latency_ms)),
                    Err(e) => {
                        self.stats.error("errors", "tracking error", &e);
                        None
                    }
                }
            }
        }
    }

    /// A carried keyframe from the worker, installed between two frames.
    fn install_carried(&mut self, carried: CarriedKeyframe) {
        let job_ms = carried.job_ms;
        let start = std::time::Instant::now();
        if self.finish_carry(carried, start) {
            self.stats.latency("carry_job", job_ms);
        }
    }

    /// Ends a carry; true when its keyframe was made. `start`: when the tracking thread's
    /// part began (its time is the carry's on this thread).
    fn finish_carry(&mut self, carried: CarriedKeyframe, start: std::time::Instant) -> bool {
        match self.core.finish_carry(carried) {
            Ok(true) => {
                let ms = start.elapsed().as_secs_f64() * 1e3;
                self.stats.add("keyframes_carried", 1);
                self.stats.latency("carry", ms);
                self.load.tracked(ms);
                true
            }
            Ok(false) => {
                self.stats.add("carries_refused", 1);
                false
            }
            Err(e) => {
                self.stats.error("errors", "tracking error", &e);
                false
            }
        }
    }

    /// The trajectory file flushed, the last status sent.
    fn finish(mut self) -> Result<(), RosError> {
        if let Some(mut t) = self.trajectory.take() {
            t.flush()?;
            tracing::info!("trajectory written to {}", self.config.trajectory_out);
        }
        self.out.status.stopped(&self.rt, &mut self.stats);
        Ok(())
    }
}

fn tf_message(pose: &msgs::PoseStamped, child: &str) -> msgs::TfMessage {
    msgs::TfMessage {
        transforms: vec![msgs::TransformStamped {
            header: pose.header.clone(),
            child_frame_id: child.to_string(),
            transform: msgs::Transform {
                translation: msgs::Vector3 {
                    x: pose.pose.position.x,
                    y: pose.pose.position.y,
                    z: pose.pose.position.z,
                },
                rotation: pose.pose.orientation,
            },
        }],
    }
}

fn keyframe_msg(
    config: &TrackerNodeConfig,
    core: &TrackerCore,
    stamp_ns: i64,
    pose: &Pose,
    keyframe_id: u32,
    frame: msgs::PseudoRgbd,
    status: u8,
) -> msgs::Keyframe {
    msgs::Keyframe {
        header: Header {
            stamp: time_from_ns(stamp_ns),
            frame_id: config.map_frame.clone(),
        },
        keyframe_id,
        map_epoch: core.map_epoch(),
        pose: pose_msg(pose),
        frame,
        status,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracking::KeyframePolicy;
    use crate::tracking::testkit::{TexturedPlane, camera, render};
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn late_depth_anchors_and_promotes_in_order() {
        let cam = camera(160, 128);
        let plane = TexturedPlane::default();
        let mut cfg = TrackerConfig {
            parallel: false,
            ..TrackerConfig::default()
        };
        cfg.keyframe = KeyframePolicy::FixedInterval { every: 3 };
        let mut core = TrackerCore::new(cfg, 10, 5);
        let frame = |i: usize| {
            let p = Pose::from_parts(
                Translation3::new(0.0004 * i as f64, 0.0, 0.0),
                UnitQuaternion::identity(),
            );
            render(&plane, &cam, &p, 1.0, 0.0)
        };
        let (c0, d0) = frame(0);
        assert_eq!(
            core.image(0, &c0).unwrap(),
            Outcome::Dropped(DropReason::NoCamera)
        );
        assert!(core.set_camera(cam).unwrap());
        assert!(!core.set_camera(cam).unwrap());
        // Image 0 cannot anchor; its depth, arriving later, does.
        let Outcome::Tracked(t) = core.image(0, &c0).unwrap() else {
            panic!()
        };
        assert!(!t.anchored);
        let o = core.rgbd(0, &c0, &d0).unwrap();
        assert!(
            matches!(o, Outcome::Promoted { keyframe_id: 0, .. }),
            "{o:?}"
        );
        // Frames 1..=3 are tracked; depth of 3 arrives after image 4.
        for i in 1..=4 {
            let (c, _) = frame(i);
            let Outcome::Tracked(t) = core.image(i as i64, &c).unwrap() else {
                panic!()
            };
            assert!(
                t.anchored && t.result.status != TrackingStatus::Lost,
                "{t:?}"
            );
        }
        let (c3, d3) = frame(3);
        let o = core.rgbd(3, &c3, &d3).unwrap();
        assert!(
            matches!(o, Outcome::Promoted { keyframe_id: 1, .. }),
            "{o:?}"
        );
        // Depth again for the same frame: nothing wanted any more.
        assert_eq!(
            core.rgbd(3, &c3, &d3).unwrap(),
            Outcome::Dropped(DropReason::Stale)
        );
        // A duplicate image is stale; a newer frame with depth is tracked directly.
        assert_eq!(
            core.image(4, &c3).unwrap(),
            Outcome::Dropped(DropReason::Stale)
        );
        let (c5, d5) = frame(5);
        assert!(matches!(
            core.rgbd(5, &c5, &d5).unwrap(),
            Outcome::Tracked(_)
        ));
        // Wrong sizes are refused, a reset starts a new epoch.
        let small = Rgb8Image::new(8, 8, [0, 0, 0]);
        assert_eq!(
            core.image(9, &small).unwrap(),
            Outcome::Dropped(DropReason::WrongSize)
        );
        core.reset();
        assert_eq!(core.map_epoch(), 6);
        assert!(!core.anchored());
    }

    /// A 160x128 camera sliding 0.4 mm per frame along x over a textured plane 1 m away:
    /// frame `i`'s image and depth. With [`every_third_keyframe`].
    fn sliding_frame(i: usize) -> (Rgb8Image, DepthImage) {
        let p = Pose::from_parts(
            Translation3::new(0.0004 * i as f64, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        render(&TexturedPlane::default(), &camera(160, 128), &p, 1.0, 0.0)
    }

    /// A single-threaded tracker that wants a keyframe every third frame.
    fn every_third_keyframe() -> TrackerConfig {
        TrackerConfig {
            parallel: false,
            keyframe: KeyframePolicy::FixedInterval { every: 3 },
            ..TrackerConfig::default()
        }
    }

    #[test]
    fn starved_of_depth_the_keyframe_depth_is_carried_into_the_newest_frame() {
        let frame = sliding_frame;
        // Stamps 100 ms apart; carry after 250 ms without depth.
        let stamp = stamp_100ms;
        let mut core = carrying_core();
        let (c0, d0) = frame(0);
        core.rgbd(stamp(0), &c0, &d0).unwrap();
        let mut carried = Vec::new();
        for i in 1..=9 {
            let t = track_sliding_ok(&mut core, i);
            assert!(
                (t.result.world_from_camera.translation.x - 0.0004 * i as f64).abs() < 2e-4,
                "frame {i}: {t:?}"
            );
            // A carried keyframe is the tracker's only: no map keyframe id.
            assert_eq!(t.keyframe_id, None);
            // The carry is its own step, after the frame's pose is out.
            if core.carry_keyframe_depth().unwrap() {
                carried.push(i);
            }
            assert!(!core.carry_keyframe_depth().unwrap(), "once per frame");
            // Measured depth is still wanted.
            assert!(core.wants_depth() || i < 3, "frame {i}");
        }
        // Frame 3 wanted a keyframe (every 3rd); 300 ms later, frame 6 got the carried
        // depth, and 300 ms after that frame 9.
        assert_eq!(carried, vec![6, 9]);
        let (c10, _) = frame(10);
        let Outcome::Tracked(t) = core.image(stamp(10), &c10).unwrap() else {
            panic!()
        };
        assert_eq!(t.result.keyframe_index, Some(9));
        // Depth that comes then is still a map keyframe.
        let (c8, d8) = frame(8);
        let Outcome::Promoted { keyframe_id, .. } = core.rgbd(stamp(8), &c8, &d8).unwrap() else {
            panic!("not promoted")
        };
        assert_eq!(keyframe_id, 1);
        assert!(!core.wants_depth());
    }

    /// Stamps 100 ms apart.
    fn stamp_100ms(i: usize) -> i64 {
        i as i64 * 100_000_000
    }

    /// A carry takes the keyframe's depth when at least `carry_keyframe_depth_min_in_view`
    /// of it lands in the frame's view: the camera moved 65 % of the image width sideways,
    /// about a third of a flat depth lands, which 0.25 carries and 0.5 (the old rule, still
    /// the late-depth transfer's) refuses.
    #[test]
    fn a_carry_takes_the_depth_that_lands_in_view_down_to_its_share() {
        let cam = camera(160, 128);
        let z_m = 0.05f32;
        let depth = DepthImage::new(160, 128, z_m);
        let shift_px = 0.65 * 160.0;
        let target_from_source = Pose::from_parts(
            Translation3::new(-shift_px * f64::from(z_m) / cam.fx, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let (_, report) =
            transfer_depth_with(&cam, &depth, &target_from_source, f64::INFINITY, false)
                .expect("sizes match");
        let landed = report.target_valid as f64 / report.source_valid as f64;
        assert!((0.3..0.4).contains(&landed), "{landed}");
        let moved = transfer_in_view(&cam, &depth, &target_from_source, 0.25, false)
            .expect("a third lands: carried at 0.25");
        assert_eq!(
            moved.data().iter().filter(|z| z.is_finite()).count(),
            report.target_valid
        );
        assert!(transfer_in_view(&cam, &depth, &target_from_source, 0.5, false).is_none());
        assert!(transfer_mostly_in_view(&cam, &depth, &target_from_source, false).is_none());
        // Nothing in view is never a carry, whatever the share.
        let away = Pose::from_parts(Translation3::new(1.0, 0.0, 0.0), UnitQuaternion::identity());
        assert!(transfer_in_view(&cam, &depth, &away, 0.0, false).is_none());
        // The node's default, and a share outside [0, 1] refused by name.
        let node = TrackerNodeConfig::default();
        assert_eq!(node.carry_keyframe_depth_min_in_view, 0.25);
        let bad = TrackerNodeConfig {
            carry_keyframe_depth_min_in_view: 1.5,
            ..node
        };
        let err = bad.validate().expect_err("1.5 is no share");
        assert!(
            err.to_string().contains("carry_keyframe_depth_min_in_view"),
            "{err}"
        );
    }

    /// A core on [`every_third_keyframe`] for [`sliding_frame`]'s camera that carries after
    /// 250 ms without depth.
    fn carrying_core() -> TrackerCore {
        let mut core =
            TrackerCore::new(every_third_keyframe(), 10, 1).with_keyframe_depth_carry(Some(0.25));
        core.set_camera(camera(160, 128)).unwrap();
        core
    }

    /// [`sliding_frame`] `i` given to `core` at [`stamp_100ms`]; it must be tracked `Ok`.
    fn track_sliding_ok(core: &mut TrackerCore, i: usize) -> Tracked {
        let (c, _) = sliding_frame(i);
        let Outcome::Tracked(t) = core.image(stamp_100ms(i), &c).unwrap() else {
            panic!("frame {i} not tracked")
        };
        assert_eq!(t.result.status, TrackingStatus::Ok, "{t:?}");
        t
    }

    #[test]
    fn a_carry_built_off_the_tracking_thread_is_installed_frames_later_or_refused() {
        let stamp = stamp_100ms;
        let mut core = carrying_core();
        let (c0, d0) = sliding_frame(0);
        core.rgbd(stamp(0), &c0, &d0).unwrap();
        let track = track_sliding_ok;
        for i in 1..=5 {
            track(&mut core, i);
            assert!(core.begin_carry().is_none(), "frame {i}: not due yet");
        }
        // Due at frame 6, as in the test above; the job runs elsewhere while frame 7 is
        // tracked against the anchor, and no second carry begins meanwhile.
        track(&mut core, 6);
        let job = core.begin_carry().expect("due at frame 6");
        let carried = std::thread::spawn(move || job.run(false)).join().unwrap();
        let t7 = track(&mut core, 7);
        assert_eq!(t7.result.keyframe_index, Some(0));
        assert!(core.begin_carry().is_none(), "one in flight");
        assert!(core.finish_carry(carried).unwrap());
        let t8 = track(&mut core, 8);
        assert_eq!(t8.result.keyframe_index, Some(6));
        assert!(
            (t8.result.world_from_camera.translation.x - 0.0032).abs() < 2e-4,
            "{t8:?}"
        );
        // Measured depth that comes while a carry is in flight wins: the carry is refused.
        for i in 9..=11 {
            track(&mut core, i);
            if let Some(job) = core.begin_carry() {
                let carried = job.run(true);
                // Depth for the frame before the carried one.
                let (c, d) = sliding_frame(i - 1);
                let promoted = core.rgbd(stamp(i - 1), &c, &d).unwrap();
                assert!(matches!(promoted, Outcome::Promoted { .. }), "{promoted:?}");
                assert!(!core.finish_carry(carried).unwrap(), "refused");
                // The next frame is tracked against the measured keyframe (numbered as its
                // own frame), not the carried frame.
                let t = track(&mut core, i + 1);
                assert_eq!(t.result.keyframe_index, Some(i - 1), "{t:?}");
                return;
            }
        }
        panic!("no second carry began");
    }

    #[test]
    fn a_late_keyframe_built_off_the_tracking_thread_is_promoted_when_finished() {
        let stamp = stamp_100ms;
        let mut core = carrying_core();
        let (c0, d0) = sliding_frame(0);
        // A frame with its depth is tracked (here: anchors) at once.
        assert!(matches!(
            core.rgbd_begin(stamp(0), &c0, &d0).unwrap(),
            DepthStep::Done(Outcome::Tracked(Tracked {
                keyframe_id: Some(0),
                ..
            }))
        ));
        for i in 1..=4 {
            let (c, _) = sliding_frame(i);
            assert!(matches!(
                core.image(stamp(i), &c).unwrap(),
                Outcome::Tracked(_)
            ));
        }
        assert!(core.wants_depth());
        // Depth for frame 3 comes late: its keyframe is built elsewhere while frame 5 is
        // tracked against the anchor; meanwhile no depth is wanted and no carry begins.
        let (c3, d3) = sliding_frame(3);
        let DepthStep::Build(job) = core.rgbd_begin(stamp(3), &c3, &d3).unwrap() else {
            panic!("not deferred")
        };
        assert!(!core.wants_depth());
        let built = std::thread::spawn(move || job.run()).join().unwrap();
        let (c5, _) = sliding_frame(5);
        let Outcome::Tracked(t5) = core.image(stamp(5), &c5).unwrap() else {
            panic!()
        };
        assert_eq!(t5.result.keyframe_index, Some(0));
        assert!(core.begin_carry().is_none());
        let Outcome::Promoted {
            stamp_ns,
            keyframe_id,
            world_from_camera,
            ..
        } = core.finish_measured(built).unwrap()
        else {
            panic!("not promoted")
        };
        assert_eq!((stamp_ns, keyframe_id), (stamp(3), 1));
        assert!((world_from_camera.translation.x - 0.0012).abs() < 2e-4);
        assert!(!core.wants_depth());
        let (c6, _) = sliding_frame(6);
        let Outcome::Tracked(t6) = core.image(stamp(6), &c6).unwrap() else {
            panic!()
        };
        assert!(t6.result.keyframe_index > Some(0), "{t6:?}");
        assert!((t6.result.world_from_camera.translation.x - 0.0024).abs() < 2e-4);
        // One finished after a reset is dropped, and the new map waits for its anchor.
        for i in 7..=9 {
            let (c, _) = sliding_frame(i);
            core.image(stamp(i), &c).unwrap();
        }
        let (c8, d8) = sliding_frame(8);
        let DepthStep::Build(job) = core.rgbd_begin(stamp(8), &c8, &d8).unwrap() else {
            panic!("not deferred")
        };
        core.reset();
        assert_eq!(
            core.finish_measured(job.run()).unwrap(),
            Outcome::Dropped(DropReason::Stale)
        );
        assert!(!core.anchored());
        assert!(core.wants_depth());
        // A job lost with its thread: abandoned, depth is wanted again.
        core.rgbd(stamp(10), &sliding_frame(10).0, &sliding_frame(10).1)
            .unwrap();
        for i in 11..=13 {
            core.image(stamp(i), &sliding_frame(i).0).unwrap();
        }
        let (c12, d12) = sliding_frame(12);
        let step = core.rgbd_begin(stamp(12), &c12, &d12).unwrap();
        assert!(matches!(step, DepthStep::Build(_)), "{step:?}");
        assert!(!core.wants_depth());
        core.abandon_builds();
        assert!(core.wants_depth());
    }

    #[test]
    fn a_carry_repeats_no_sooner_than_its_repeat_time() {
        let stamp = stamp_100ms;
        // Carry after 250 ms without depth, then again no sooner than 500 ms later.
        let mut core = carrying_core().with_carry_repeat_s(0.5);
        let (c0, d0) = sliding_frame(0);
        core.rgbd(stamp(0), &c0, &d0).unwrap();
        let mut carried = Vec::new();
        for i in 1..=12 {
            track_sliding_ok(&mut core, i);
            if core.carry_keyframe_depth().unwrap() {
                carried.push(i);
            }
        }
        // Wanted at frame 3, carried at 6 (as with the repeat at the carry's own 250 ms,
        // which carries at 6 and 9), then at 11, 500 ms after 6.
        assert_eq!(carried, vec![6, 11]);
    }

    #[test]
    fn carried_keyframes_out_of_the_graph_send_no_job_and_the_next_one_hangs_off_the_last() {
        let cam = camera(160, 128);
        let mut cfg = every_third_keyframe();
        cfg.graph.enabled = true;
        cfg.graph.on_worker = true;
        let frame = sliding_frame;
        let stamp = |i: usize| i as i64 * 100_000_000;
        let mut core = TrackerCore::new(cfg, 10, 1)
            .with_keyframe_depth_carry(Some(0.25))
            .with_carried_keyframes_in_graph(false);
        core.set_camera(cam).unwrap();
        let (c0, d0) = frame(0);
        core.rgbd(stamp(0), &c0, &d0).unwrap();
        let first = core.take_graph_job().expect("the anchor's job").job;
        assert_eq!((first.serial, first.parent.is_none()), (0, true));
        let mut carried = 0;
        for i in 1..=9 {
            track_sliding_ok(&mut core, i);
            carried += usize::from(core.carry_keyframe_depth().unwrap());
            // A carried keyframe is no keyframe of the graph: its depth is the old one's.
            assert!(core.take_graph_job().is_none(), "frame {i}");
        }
        assert_eq!(carried, 2);
        // Measured depth for frame 8: its job is the graph's second keyframe, placed relative
        // to the anchor (the last keyframe the graph has), at the pose frame 8 was tracked at.
        let (c8, d8) = frame(8);
        let Outcome::Promoted { keyframe_id, .. } = core.rgbd(stamp(8), &c8, &d8).unwrap() else {
            panic!("not promoted")
        };
        assert_eq!(keyframe_id, 1);
        let job = core.take_graph_job().expect("a job for measured depth").job;
        assert_eq!(job.serial, 1);
        let (parent, world_from_parent) = job.parent.expect("a parent");
        assert_eq!(parent, 0);
        assert!(
            (world_from_parent.translation.vector - first.world_from_keyframe.translation.vector)
                .norm()
                < 1e-12
        );
        assert!(
            (job.world_from_keyframe.translation.x - 0.0032).abs() < 2e-4,
            "{:?}",
            job.world_from_keyframe
        );
    }

    #[test]
    fn late_depth_is_transferred_into_the_newest_frame_when_old_enough() {
        let cam = camera(160, 128);
        let cfg = every_third_keyframe();
        let frame = sliding_frame;
        // Stamps 100 ms apart; transfer when the depth is at least 250 ms old.
        let stamp = |i: usize| i as i64 * 100_000_000;
        let mut core = TrackerCore::new(cfg, 10, 1).with_late_depth_transfer(Some(0.25));
        core.set_camera(cam).unwrap();
        let (c0, d0) = frame(0);
        core.rgbd(stamp(0), &c0, &d0).unwrap();
        for i in 1..=5 {
            track_sliding_ok(&mut core, i);
        }
        // Depth of frame 4 is 100 ms old: promoted as it is.
        let (c4, d4) = frame(4);
        let Outcome::Promoted {
            stamp_ns,
            transferred_to_ns,
            ..
        } = core.rgbd(stamp(4), &c4, &d4).unwrap()
        else {
            panic!()
        };
        assert_eq!((stamp_ns, transferred_to_ns), (stamp(4), None));
        for i in 6..=9 {
            let (c, _) = frame(i);
            assert!(matches!(
                core.image(stamp(i), &c).unwrap(),
                Outcome::Tracked(_)
            ));
        }
        // Depth of frame 6 is 300 ms old: moved into frame 9, which becomes the tracker's
        // keyframe; the keyframe sent is still frame 6, at frame 6's pose.
        let (c6, d6) = frame(6);
        let Outcome::Promoted {
            stamp_ns,
            world_from_camera,
            transferred_to_ns,
            ..
        } = core.rgbd(stamp(6), &c6, &d6).unwrap()
        else {
            panic!("not promoted")
        };
        assert_eq!((stamp_ns, transferred_to_ns), (stamp(6), Some(stamp(9))));
        assert!(
            (world_from_camera.translation.x - 0.0024).abs() < 2e-4,
            "{world_from_camera:?}"
        );
        let (_, &(_, _, keyframe_from_sent)) = core.keyframe_ids.last_key_value().unwrap();
        assert!(
            (keyframe_from_sent.translation.x + 0.0012).abs() < 2e-4,
            "{keyframe_from_sent:?}"
        );
        // The next frame is tracked against frame 9.
        let (c10, _) = frame(10);
        let Outcome::Tracked(t) = core.image(stamp(10), &c10).unwrap() else {
            panic!()
        };
        assert_eq!(t.result.status, TrackingStatus::Ok);
        assert_eq!(t.result.keyframe_index, Some(9));
        assert!((t.result.world_from_camera.translation.x - 0.004).abs() < 2e-4);
    }

    #[test]
    fn a_late_transfer_built_off_the_tracking_thread_matches_the_one_built_on_it() {
        let cam = camera(160, 128);
        let stamp = |i: usize| i as i64 * 100_000_000;
        let run = |deferred: bool| {
            let mut core = TrackerCore::new(every_third_keyframe(), 10, 1)
                .with_late_depth_transfer(Some(0.25));
            core.set_camera(cam).unwrap();
            let (c0, d0) = sliding_frame(0);
            core.rgbd(stamp(0), &c0, &d0).unwrap();
            for i in 1..=9 {
                track_sliding_ok(&mut core, i);
            }
            // Depth of frame 6, 300 ms old: moved into frame 9.
            let (c6, d6) = sliding_frame(6);
            let outcome = if deferred {
                let DepthStep::Build(job) = core.rgbd_begin(stamp(6), &c6, &d6).unwrap() else {
                    panic!("not deferred")
                };
                assert!(!core.wants_depth());
                let built = std::thread::spawn(move || job.run()).join().unwrap();
                core.finish_measured(built).unwrap()
            } else {
                core.rgbd(stamp(6), &c6, &d6).unwrap()
            };
            let (_, &(_, _, keyframe_from_sent)) = core.keyframe_ids.last_key_value().unwrap();
            let (c10, _) = sliding_frame(10);
            let Outcome::Tracked(t) = core.image(stamp(10), &c10).unwrap() else {
                panic!()
            };
            (outcome, keyframe_from_sent, t)
        };
        let (sync, sync_sent, sync_next) = run(false);
        let (deferred, deferred_sent, deferred_next) = run(true);
        let (
            Outcome::Promoted {
                stamp_ns,
                world_from_camera,
                transferred_to_ns,
                ..
            },
            Outcome::Promoted {
                stamp_ns: d_stamp_ns,
                world_from_camera: d_world_from_camera,
                transferred_to_ns: d_transferred_to_ns,
                ..
            },
        ) = (&sync, &deferred)
        else {
            panic!("not promoted: {sync:?} / {deferred:?}")
        };
        assert_eq!((*stamp_ns, *transferred_to_ns), (stamp(6), Some(stamp(9))));
        assert_eq!(
            (d_stamp_ns, d_transferred_to_ns),
            (stamp_ns, transferred_to_ns)
        );
        let close = |a: &Pose, b: &Pose| {
            (a.translation.vector - b.translation.vector).norm() < 1e-9
                && a.rotation.angle_to(&b.rotation) < 1e-9
        };
        assert!(close(world_from_camera, d_world_from_camera));
        assert!(close(&sync_sent, &deferred_sent));
        // The next frame is tracked against frame 9 in both, to the same pose.
        assert_eq!(deferred_next.result.keyframe_index, Some(9));
        assert_eq!(sync_next.result.keyframe_index, Some(9));
        assert!(close(
            &sync_next.result.world_from_camera,
            &deferred_next.result.world_from_camera
        ));
    }

    #[test]
    fn skipped_frames_keep_tracking_and_their_depth_still_makes_keyframes() {
        let cam = camera(160, 128);
        let plane = TexturedPlane::default();
        let cfg = TrackerConfig {
            parallel: false,
            ..TrackerConfig::default()
        };
        let mut core = TrackerCore::new(cfg, 30, 1);
        core.set_camera(cam).unwrap();
        // A steady 6 mm/s sideways at 30 Hz; an overloaded tracker sees every 2nd to 4th
        // image (real stamps, so the motion model predicts over the gaps).
        const FRAME_NS: i64 = 33_333_333;
        let pose = |i: i64| {
            Pose::from_parts(
                Translation3::new(0.0002 * i as f64, 0.0, 0.0),
                UnitQuaternion::identity(),
            )
        };
        let frame = |i: i64| render(&plane, &cam, &pose(i), 1.0, 0.0);
        // Frames 0 and 2 are tracked before any depth (no map yet); depth comes for frame 1,
        // which was skipped and lies outside any history entry: it anchors the map anyway.
        for i in [0, 2] {
            let (c, _) = frame(i);
            let Outcome::Tracked(t) = core.image(i * FRAME_NS, &c).unwrap() else {
                panic!("frame {i}")
            };
            assert!(!t.anchored);
        }
        let (c1, d1) = frame(1);
        let o = core.rgbd(FRAME_NS, &c1, &d1).unwrap();
        assert!(
            matches!(
                o,
                Outcome::Promoted {
                    keyframe_id: 0,
                    reanchored: false,
                    ..
                }
            ),
            "{o:?}"
        );
        // The map is frame 1's camera: poses are relative to it from here on.
        let pose = |i: i64| {
            Pose::from_parts(
                Translation3::new(0.0002 * (i - 1) as f64, 0.0, 0.0),
                UnitQuaternion::identity(),
            )
        };
        let tracked: Vec<i64> = vec![5, 9, 11, 14, 18, 21, 23, 27, 30];
        for &i in &tracked {
            let (c, _) = frame(i);
            let Outcome::Tracked(t) = core.image(i * FRAME_NS, &c).unwrap() else {
                panic!("frame {i} not tracked")
            };
            assert_ne!(t.result.status, TrackingStatus::Lost, "frame {i}: {t:?}");
            let err =
                (t.result.world_from_camera.translation.vector - pose(i).translation.vector).norm();
            assert!(err < 2e-4, "frame {i}: {err} m off");
        }
        // Ten frames without depth since keyframe 0: the tracker wants one (max_interval 5).
        // Depth for frame 25, which it skipped, is promoted at the pose interpolated between
        // frames 23 and 27.
        assert!(core.wants_depth());
        let (c25, d25) = frame(25);
        let o = core.rgbd(25 * FRAME_NS, &c25, &d25).unwrap();
        let Outcome::Promoted {
            world_from_camera,
            interpolated,
            reanchored,
            ..
        } = o
        else {
            panic!("{o:?}")
        };
        assert!(interpolated && !reanchored);
        let err = (world_from_camera.translation.vector - pose(25).translation.vector).norm();
        assert!(err < 2e-4, "interpolated pose {err} m off");
        // With a map, depth older than the history is stale.
        assert_eq!(
            core.rgbd(FRAME_NS, &c1, &d1).unwrap(),
            Outcome::Dropped(DropReason::Stale)
        );
    }

    /// The graph-on-a-worker protocol of the core, without the thread: keyframes become jobs,
    /// corrections come back as keyframe ids and poses; a reset makes old ones stale.
    #[test]
    fn graph_jobs_come_back_as_keyframe_pose_updates() {
        let cam = camera(128, 96);
        let plane = TexturedPlane::default();
        let mut cfg = TrackerConfig {
            parallel: false,
            ..TrackerConfig::default()
        };
        cfg.graph.enabled = true;
        cfg.graph.on_worker = true;
        cfg.keyframe = KeyframePolicy::FixedInterval { every: 3 };
        let mut core = TrackerCore::new(cfg.clone(), 30, 7);
        core.set_camera(cam).unwrap();
        let mut optimiser = crate::tracking::GraphOptimiser::new(cam, cfg);
        let mut results = Vec::new();
        let mut ids = Vec::new();
        for i in 0..20i64 {
            let p = Pose::from_parts(
                Translation3::new(0.0003 * i as f64, 0.0001 * i as f64, 0.0),
                UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(
                    0.0,
                    0.001 * i as f64,
                    0.0,
                )),
            );
            let (c, d) = render(&plane, &cam, &p, 1.0, 0.0);
            let Outcome::Tracked(t) = core.rgbd(i * 33_000_000, &c, &d).unwrap() else {
                panic!("frame {i}")
            };
            ids.extend(t.keyframe_id);
            if let Some(job) = core.take_graph_job() {
                assert_eq!(job.map_epoch, 7);
                results.push(job.run_inline(&mut optimiser));
            }
            // Adopted one frame late, as from a worker.
            if results.len() > 1 {
                let r = results.remove(0);
                let u = core.adopt(r).expect("same map");
                assert_eq!(u.map_epoch, 7);
                for (id, pose) in &u.poses {
                    assert!(ids.contains(id), "{id} is a keyframe id");
                    assert!(crate::geometry::lie::pose_is_finite(pose));
                }
            }
        }
        assert!(ids.len() >= 6, "{ids:?}");
        // A correction made before a reset is stale.
        let stale = results.pop().expect("one left");
        core.reset();
        assert!(core.adopt(stale).is_none());
    }

    #[test]
    fn pose_updates_of_a_transferred_keyframe_are_the_late_frames_pose() {
        let cam = camera(128, 96);
        let plane = TexturedPlane::default();
        let mut cfg = TrackerConfig {
            parallel: false,
            ..TrackerConfig::default()
        };
        cfg.graph.enabled = true;
        cfg.graph.on_worker = true;
        cfg.keyframe = KeyframePolicy::FixedInterval { every: 3 };
        let truth = |i: usize| {
            Pose::from_parts(
                Translation3::new(0.0003 * i as f64, 0.0001 * i as f64, 0.0),
                UnitQuaternion::identity(),
            )
        };
        let stamp = |i: usize| i as i64 * 100_000_000;
        let mut core = TrackerCore::new(cfg.clone(), 30, 1).with_late_depth_transfer(Some(0.25));
        core.set_camera(cam).unwrap();
        let mut optimiser = crate::tracking::GraphOptimiser::new(cam, cfg);
        let mut late: Vec<(u32, usize)> = Vec::new();
        let mut updates: Vec<(u32, Pose)> = Vec::new();
        for i in 0..24usize {
            let (c, d) = render(&plane, &cam, &truth(i), 1.0, 0.0);
            if i == 0 {
                core.rgbd(stamp(0), &c, &d).unwrap();
            } else {
                core.image(stamp(i), &c).unwrap();
            }
            // Depth of the frame 4 back arrives after every fourth image: 400 ms late.
            if i >= 4 && i % 4 == 0 {
                let (cl, dl) = render(&plane, &cam, &truth(i - 4), 1.0, 0.0);
                if let Outcome::Promoted {
                    keyframe_id,
                    transferred_to_ns: Some(to),
                    ..
                } = core.rgbd(stamp(i - 4), &cl, &dl).unwrap()
                {
                    assert_eq!(to, stamp(i));
                    late.push((keyframe_id, i - 4));
                }
            }
            if let Some(job) = core.take_graph_job() {
                let r = job.run_inline(&mut optimiser);
                updates.extend(core.adopt(r).expect("same map").poses);
            }
        }
        assert!(late.len() >= 3, "{late:?}");
        // Every update of a transferred keyframe puts it where its late frame was, not where
        // the tracker's keyframe (the newest frame, 1.3 mm further) is. (Without the offset
        // the first one was 1.24 mm away.)
        let mut checked = 0;
        for (id, pose) in &updates {
            if let Some(&(_, frame)) = late.iter().find(|(k, _)| k == id) {
                let err = (pose.translation.vector - truth(frame).translation.vector).norm();
                assert!(
                    err < 2e-4,
                    "keyframe {id} (frame {frame}) updated {err} m away"
                );
                checked += 1;
            }
        }
        assert!(
            checked >= 1,
            "no update of a transferred keyframe: {updates:?}"
        );
    }

    /// As in the live pipeline: images tracked, depth for an older frame promoted, graph
    /// corrections adopted a few frames late. Poses stay valid and tracking is not lost.
    #[test]
    fn late_depth_and_late_corrections_keep_tracking() {
        let cam = camera(128, 96);
        let plane = TexturedPlane::default();
        let mut cfg = TrackerConfig {
            parallel: false,
            ..TrackerConfig::default()
        };
        cfg.graph.enabled = true;
        cfg.graph.on_worker = true;
        let mut core = TrackerCore::new(cfg.clone(), 30, 7);
        core.set_camera(cam).unwrap();
        let mut optimiser = crate::tracking::GraphOptimiser::new(cam, cfg);
        let mut results: Vec<(i64, WorkerResult)> = Vec::new();
        let pose = |i: i64| {
            Pose::from_parts(
                Translation3::new(0.0002 * i as f64, 0.0001 * i as f64, 0.0),
                UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(
                    0.0,
                    0.0005 * i as f64,
                    0.0,
                )),
            )
        };
        let mut lost = 0;
        let mut keyframes = 0;
        for i in 0..80i64 {
            let (c, _) = render(&plane, &cam, &pose(i), 1.0, 0.0);
            if let Outcome::Tracked(t) = core.image(i * 33_000_000, &c).unwrap() {
                if t.anchored && t.result.status == TrackingStatus::Lost {
                    lost += 1;
                }
                let q = t.result.world_from_camera.rotation.into_inner().norm();
                assert!((q - 1.0).abs() < 1e-9, "frame {i}: |q| = {q}");
            }
            if i >= 2 && core.wants_depth() {
                let (c, d) = render(&plane, &cam, &pose(i - 2), 1.0, 0.0);
                if let Outcome::Promoted {
                    world_from_camera, ..
                } = core.rgbd((i - 2) * 33_000_000, &c, &d).unwrap()
                {
                    keyframes += 1;
                    let q = world_from_camera.rotation.into_inner().norm();
                    assert!((q - 1.0).abs() < 1e-9, "keyframe at {i}: |q| = {q}");
                }
            }
            if let Some(job) = core.take_graph_job() {
                results.push((i + 4, job.run_inline(&mut optimiser)));
            }
            while results.first().is_some_and(|(due, _)| *due <= i) {
                let (_, r) = results.remove(0);
                let u = core.adopt(r).expect("same map");
                for (_, p) in &u.poses {
                    let q = p.rotation.into_inner().norm();
                    assert!((q - 1.0).abs() < 1e-9, "update at {i}: |q| = {q}");
                }
            }
        }
        assert!(keyframes >= 8, "{keyframes} keyframes");
        assert_eq!(lost, 0, "frames lost");
    }

    /// Images admitted by `p` from a camera at `hz` over `seconds`.
    fn admitted(p: &mut DepthPacer, hz: f64, start_s: f64, seconds: f64) -> usize {
        let n = (seconds * hz).round() as usize;
        (0..n)
            .filter(|i| p.admit(start_s + *i as f64 / hz, 1.0 / hz))
            .count()
    }

    #[test]
    fn the_pacer_sheds_images_while_depth_is_late_and_stops_when_it_keeps_up() {
        // In camera frames: the node's defaults.
        let (target, max) = (10.5, 4.5);
        let mut p = DepthPacer::default();
        // Depth in time (and between half the target and the target): every image.
        p.step(3.0, target, max);
        p.step(8.0, target, max);
        assert_eq!(p.interval_frames(), 0.0);
        assert_eq!(admitted(&mut p, 30.0, 0.0, 1.0), 30);
        // Late depth: every other image first, then fewer, never under one in `max`.
        p.step(20.0, target, max);
        assert_eq!(p.interval_frames(), PACE_FIRST_INTERVAL_FRAMES);
        assert_eq!(admitted(&mut p, 30.0, 1.0, 1.0), 15);
        for _ in 0..10 {
            p.step(20.0, target, max);
        }
        assert_eq!(p.interval_frames(), max);
        let n = admitted(&mut p, 30.0, 2.0, 1.0);
        assert!(
            (6..=8).contains(&n),
            "{n} of 30 images a second, one in {max}"
        );
        // Frames, not seconds: at 15 Hz as many of the images, half as many a second.
        let n = admitted(&mut p, 15.0, 3.0, 2.0);
        assert!((5..=7).contains(&n), "{n} of 30 images in 2 s at 15 Hz");
        // Between half the target and the target: holds.
        p.step(8.0, target, max);
        assert_eq!(p.interval_frames(), max);
        // Depth keeps up again: back to every image within a few arrivals.
        for _ in 0..4 {
            p.step(2.0, target, max);
        }
        assert_eq!(p.interval_frames(), 0.0);
        assert_eq!(admitted(&mut p, 30.0, 5.0, 1.0), 30);
        // An age that is not a number changes nothing; off (target 0) never sheds.
        p.step(20.0, target, max);
        p.step(f64::NAN, target, max);
        assert_eq!(p.interval_frames(), PACE_FIRST_INTERVAL_FRAMES);
        p.step(100.0, 0.0, max);
        assert_eq!(p.interval_frames(), 0.0);
        p.step(20.0, target, max);
        p.step(20.0, target, max);
        p.release();
        assert_eq!(p.interval_frames(), 0.0);
    }

    #[test]
    fn the_pacer_leaves_late_depth_alone_while_tracking_is_cheap() {
        let config = TrackerNodeConfig::default();
        let period = 1.0 / 30.0;
        let mut p = DepthPacer::default();
        // 4 ms frames at 30 Hz: 0.12 of a CPU, under the default 0.4: late depth sheds nothing,
        // nor with a few slow frames among them (the median).
        for i in 0..40 {
            p.tracked(if i % 5 == 0 { 40.0 } else { 4.0 });
        }
        assert!((p.tracking_load(period) - 0.12).abs() < 1e-9);
        for _ in 0..5 {
            p.depth_arrived(30.0, Some(8.0), period, &config);
        }
        assert_eq!(p.interval_frames(), 0.0);
        // 10 ms frames, 0.3: a loaded machine's frames beside a lossy link, not short of CPU.
        for _ in 0..40 {
            p.tracked(10.0);
        }
        for _ in 0..5 {
            p.depth_arrived(30.0, Some(8.0), period, &config);
        }
        assert_eq!(p.interval_frames(), 0.0);
        // 15 ms frames: 0.45 of a CPU, so late depth sheds images.
        for _ in 0..60 {
            p.tracked(15.0);
        }
        assert!(p.tracking_load(period) > 0.44);
        p.depth_arrived(30.0, Some(8.0), period, &config);
        assert_eq!(p.interval_frames(), PACE_FIRST_INTERVAL_FRAMES);
        // A depth node that answers quickly (3 frames) is not short of CPU: eases.
        p.depth_arrived(30.0, Some(3.0), period, &config);
        assert_eq!(p.interval_frames(), 0.0);
        p.depth_arrived(30.0, None, period, &config);
        assert_eq!(p.interval_frames(), PACE_FIRST_INTERVAL_FRAMES);
        // Cheap again: the shedding eases as for depth in time.
        for _ in 0..60 {
            p.tracked(2.0);
        }
        for _ in 0..4 {
            p.depth_arrived(30.0, Some(8.0), period, &config);
        }
        assert_eq!(p.interval_frames(), 0.0);
    }

    #[test]
    fn load_monitor_says_overloaded_on_skips_or_busy_time() {
        let config = TrackerNodeConfig::default();
        let mut m = LoadMonitor::default();
        // 30 images, 15 skipped, 15 tracked at 30 ms: overloaded on both counts.
        for _ in 0..15 {
            m.tracked(30.0);
        }
        let r = m.close(1.0, 30, 15, &config);
        assert!(r.overloaded && r.skipped == 15 && r.images == 30, "{r:?}");
        assert!((r.busy_fraction - 0.45).abs() < 1e-9);
        let why = r.reason().unwrap();
        assert!(why.contains("skipped 15 of 30 images"), "{why}");
        // The next period counts from there: 30 more images, none skipped, 10 ms each.
        for _ in 0..30 {
            m.tracked(10.0);
        }
        let r = m.close(1.0, 60, 15, &config);
        assert!(
            !r.overloaded && r.skipped == 0 && r.reason().is_none(),
            "{r:?}"
        );
        // Busy alone: no skips, but tracking took 95 % of the period.
        for _ in 0..30 {
            m.tracked(31.7);
        }
        let r = m.close(1.0, 90, 15, &config);
        assert!(r.overloaded && r.skipped == 0, "{r:?}");
    }
}
