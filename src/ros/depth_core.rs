//! The depth node's logic without DDS: which image runs next, and turning it into pseudo-RGBD.
//!
//! The node ([`super::depth_node`]) feeds [`DepthCore`] what arrives (camera_info, images,
//! sensor depth, requests) and asks it for the next job when it is free; [`DepthWork::process`]
//! runs the job through the configured [`DepthSource`], on the node's worker thread. The
//! rules live here so they are unit-tested without a network:
//! - never a queue: while the node works, a newer image replaces the waiting one, and each
//!   replaced image is counted (`skipped_busy`, or `skipped_not_requested` once a tracker drives
//!   the node by its requests);
//! - on demand: after the first request a frame runs only while one is outstanding, and one run
//!   answers one request whatever its outcome;
//! - a rate cap (`max_rate_hz`) between runs;
//! - `source: topic`: each image is paired with the sensor depth that has the same stamp, in a
//!   bounded window (`dropped_unpaired` counts what fell out of it); `source: stereo` pairs it
//!   the same way with the right view, and matches the pair ([`StereoMatcher`]) with the
//!   baseline of the right camera_info (`P[3] = -fx * baseline`).

use std::collections::VecDeque;
use std::time::Instant;

use super::RosError;
use super::depth_node::{DepthNodeConfig, DepthSource};
use super::diag::NodeStats;
use super::image_input::CameraImage;
use crate::depth::DepthEstimator;
use crate::depth::stereo::{StereoMatcher, StereoOutput};
use crate::geometry::PinholeCamera;
use crate::image::{BlackBorderParams, DepthImage, Image, Mask, black_border_mask};
use crate::msgs::convert::{
    MsgError, camera_from_info, depth_from_image, image_from_depth, rgb_from_image,
    stereo_baseline_from_info,
};
use crate::msgs::{self, Header};

/// The counters of the depth node, declared up front (see [`NodeStats::declare`]).
pub const COUNTERS: &[&str] = &[
    "images",
    "published",
    "requests",
    "refused",
    "skipped_busy",
    "skipped_not_requested",
    "skipped_no_subscriber",
    "dropped_no_camera_info",
    "dropped_unpaired",
    "malformed_camera_info",
    "malformed_images",
    "malformed_requests",
    "malformed_depth",
    "malformed_right_images",
    "malformed_right_camera_info",
];

/// One frame to turn into pseudo-RGBD.
#[derive(Debug, Clone)]
pub struct DepthJob {
    /// The colour image.
    pub image: CameraImage,
    /// Its partner with the same stamp: the sensor depth (`source: topic`) or the right
    /// view (`source: stereo`).
    pub partner: Option<msgs::Image>,
    /// When the image was published (DDS source timestamp, ns since the epoch), for latency.
    pub source_time_ns: Option<i64>,
}

/// What the node should do about the waiting frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Readiness {
    /// Nothing to run (no frame, or on demand with no request outstanding).
    Idle,
    /// A frame waits for the rate cap: ready in this many seconds.
    RateLimited(f64),
    /// Run [`DepthCore::take`] now.
    Ready,
}

/// The depth node's state between messages.
pub struct DepthCore {
    source: DepthSource,
    on_demand: bool,
    pairing_window: usize,
    min_period_s: f64,
    camera: Option<(PinholeCamera, msgs::CameraInfo)>,
    pending: Option<DepthJob>,
    colours: VecDeque<(CameraImage, Option<i64>)>,
    partners: VecDeque<msgs::Image>,
    baseline_m: Option<f64>,
    demand_driven: bool,
    wanted: bool,
    last_run_s: Option<f64>,
    running: bool,
    /// Counters and latencies (published by the node).
    pub stats: NodeStats,
}

/// What a job needs of the node's state when it runs: the camera, its camera_info (echoed in
/// the output), the stereo baseline. A copy, so that the job runs off the node's loop.
#[derive(Debug, Clone)]
pub struct JobContext {
    camera: PinholeCamera,
    info: msgs::CameraInfo,
    baseline_m: Option<f64>,
}

/// The depth node's processing: a job to pseudo-RGBD, with the buffers and the stereo
/// matcher it reuses. Apart from [`DepthCore`] so that it runs on a thread of its own at a
/// lower priority (`worker_nice`), while the node's loop takes in every message at the
/// tracker's (see [`super::depth_node`]).
pub struct DepthWork {
    source: DepthSource,
    mask_black_border: bool,
    stereo: Option<(StereoMatcher, StereoOutput)>,
    mask: Mask,
    depth_buf: DepthImage,
}

fn stamp_key(h: &Header) -> (i32, u32) {
    (h.stamp.sec, h.stamp.nanosec)
}

impl DepthCore {
    /// A core for `config` (validated by the caller; the stereo matcher's settings are
    /// checked here).
    pub fn new(config: &DepthNodeConfig) -> Result<Self, RosError> {
        let mut stats = NodeStats::new("depth");
        stats.declare(COUNTERS);
        Ok(Self {
            source: config.source,
            on_demand: config.on_demand,
            pairing_window: config.pairing_window.max(1),
            min_period_s: if config.max_rate_hz > 0.0 {
                1.0 / config.max_rate_hz
            } else {
                0.0
            },
            camera: None,
            pending: None,
            colours: VecDeque::new(),
            partners: VecDeque::new(),
            baseline_m: None,
            demand_driven: false,
            wanted: false,
            last_run_s: None,
            running: false,
            stats,
        })
    }

    /// Whether the frames wait for a partner with the same stamp (`topic`, `stereo`).
    fn paired(&self) -> bool {
        matches!(self.source, DepthSource::Topic | DepthSource::Stereo)
    }

    /// The camera, once a valid camera_info came.
    pub fn camera(&self) -> Option<&PinholeCamera> {
        self.camera.as_ref().map(|(c, _)| c)
    }

    /// Whether a tracker drives the node by its requests (after the first one).
    pub fn demand_driven(&self) -> bool {
        self.demand_driven
    }

    fn skip_counter(&self) -> &'static str {
        if self.demand_driven && !self.wanted {
            "skipped_not_requested"
        } else {
            "skipped_busy"
        }
    }

    /// A camera_info; returns the camera when it is new or changed. A malformed one is
    /// counted and its error returned (the previous camera stays).
    pub fn camera_info(
        &mut self,
        info: msgs::CameraInfo,
    ) -> Result<Option<PinholeCamera>, MsgError> {
        match camera_from_info(&info) {
            Ok(c) => {
                let changed = self.camera.as_ref().is_none_or(|(old, _)| *old != c);
                self.camera = Some((c, info));
                Ok(changed.then_some(c))
            }
            Err(e) => {
                self.stats.add("malformed_camera_info", 1);
                Err(e)
            }
        }
    }

    /// An image arrived (published at `source_time_ns`).
    pub fn image(&mut self, image: CameraImage, source_time_ns: Option<i64>) {
        self.stats.add("images", 1);
        if self.paired() {
            if self.colours.len() == self.pairing_window {
                // A newer image is waiting too: this one would be skipped for it anyway (the
                // node takes in every image before their partners when both are ready).
                self.colours.pop_front();
                let key = self.skip_counter();
                self.stats.add(key, 1);
            }
            self.colours.push_back((image, source_time_ns));
            self.pair();
        } else {
            self.replace_pending(DepthJob {
                image,
                partner: None,
                source_time_ns,
            });
        }
    }

    /// A sensor depth image (`source: topic`) or right view (`source: stereo`) arrived: the
    /// partner of the colour image with the same stamp. Ignored by the other sources.
    pub fn partner(&mut self, image: msgs::Image) {
        if !self.paired() {
            return;
        }
        if self.partners.len() == self.pairing_window {
            self.partners.pop_front();
            self.stats.add("dropped_unpaired", 1);
        }
        self.partners.push_back(image);
        self.pair();
    }

    /// The right camera's camera_info (`source: stereo`): its baseline. A malformed one is
    /// counted and its error returned (the previous baseline stays). Returns the baseline
    /// when it is new or changed.
    pub fn right_camera_info(&mut self, info: &msgs::CameraInfo) -> Result<Option<f64>, MsgError> {
        let checked = camera_from_info(info).and_then(|right| {
            let b = stereo_baseline_from_info(info, "/endoscope/right/camera_info P")?;
            Ok((right, b))
        });
        match checked {
            Ok((right, b)) => {
                if let Some((left, _)) = &self.camera
                    && (left.width, left.height) != (right.width, right.height)
                {
                    self.stats.add("malformed_right_camera_info", 1);
                    return Err(MsgError::Layout {
                        field: "/endoscope/right/camera_info",
                        message: format!(
                            "{}x{} does not match the left camera's {}x{}",
                            right.width, right.height, left.width, left.height
                        ),
                    });
                }
                let changed = self.baseline_m != Some(b);
                self.baseline_m = Some(b);
                Ok(changed.then_some(b))
            }
            Err(e) => {
                self.stats.add("malformed_right_camera_info", 1);
                Err(e)
            }
        }
    }

    /// A tracker asked for depth; returns true for the first request (the node switches to
    /// running on demand). Ignored without `on_demand`.
    pub fn request(&mut self) -> bool {
        if !self.on_demand {
            return false;
        }
        self.stats.add("requests", 1);
        let first = !self.demand_driven;
        self.demand_driven = true;
        self.wanted = true;
        first
    }

    fn replace_pending(&mut self, job: DepthJob) {
        if self.pending.take().is_some() {
            let key = self.skip_counter();
            self.stats.add(key, 1);
        }
        self.pending = Some(job);
    }

    /// Pairs the newest colour image that has a depth image with the same stamp; older
    /// colours are skipped, older depths dropped.
    fn pair(&mut self) {
        let found = self.colours.iter().rposition(|(c, _)| {
            self.partners
                .iter()
                .any(|d| stamp_key(&d.header) == stamp_key(c.header()))
        });
        let Some(i) = found else {
            return;
        };
        let Some((image, source_time_ns)) = self.colours.remove(i) else {
            return;
        };
        let key = self.skip_counter();
        self.stats.add(key, i as u64);
        self.colours.drain(..i);
        let stamp = stamp_key(image.header());
        let partner = self
            .partners
            .iter()
            .position(|d| stamp_key(&d.header) == stamp)
            .and_then(|j| self.partners.remove(j));
        self.partners.retain(|d| stamp_key(&d.header) > stamp);
        self.replace_pending(DepthJob {
            image,
            partner,
            source_time_ns,
        });
    }

    /// Whether the waiting frame may run at `now_s` (monotonic seconds).
    pub fn readiness(&self, now_s: f64) -> Readiness {
        if self.running || self.pending.is_none() || (self.demand_driven && !self.wanted) {
            return Readiness::Idle;
        }
        match self.last_run_s {
            Some(t) if now_s - t < self.min_period_s => {
                Readiness::RateLimited(self.min_period_s - (now_s - t))
            }
            _ => Readiness::Ready,
        }
    }

    /// The frame to run now, if [`Self::readiness`] is `Ready`: the run starts the rate
    /// period and answers the outstanding request.
    pub fn take(&mut self, now_s: f64) -> Option<DepthJob> {
        if self.readiness(now_s) != Readiness::Ready {
            return None;
        }
        self.last_run_s = Some(now_s);
        self.wanted = false;
        self.pending.take()
    }

    /// [`Self::take`], and the frame dropped as a start-up wait (counted as
    /// `dropped_no_camera_info`, the status says so) while [`Self::has_camera_info`] is false:
    /// what the node runs.
    pub fn take_with_camera(&mut self, now_s: f64) -> Option<DepthJob> {
        let job = self.take(now_s)?;
        if !self.has_camera_info() {
            self.stats.add("dropped_no_camera_info", 1);
            self.stats
                .status(super::diag::LEVEL_WARN, "waiting for camera_info");
            return None;
        }
        Some(job)
    }

    /// Marks a job as running (on the node's worker) or done: while one runs, nothing else
    /// is [`Readiness::Ready`], and newer images replace the waiting one (`skipped_busy`).
    pub fn set_running(&mut self, running: bool) {
        self.running = running;
    }

    /// Whether a job runs (see [`Self::set_running`]).
    pub fn running(&self) -> bool {
        self.running
    }

    /// What a job needs to run, once the camera_info has come.
    pub fn context(&self) -> Option<JobContext> {
        self.camera.as_ref().map(|(camera, info)| JobContext {
            camera: *camera,
            info: info.clone(),
            baseline_m: self.baseline_m,
        })
    }

    /// Drops the waiting frame because nobody listens (counted); an outstanding request
    /// stays outstanding, and the rate period does not start.
    pub fn skip_no_subscriber(&mut self) {
        if self.pending.take().is_some() {
            self.stats.add("skipped_no_subscriber", 1);
        }
    }

    /// Whether the camera_info a job needs has come: the camera's, and for `source: stereo`
    /// the right one's (the baseline). Before that a frame is dropped as a start-up wait
    /// (`dropped_no_camera_info`), not refused: a latched camera_info can come a few
    /// milliseconds after the first images.
    pub fn has_camera_info(&self) -> bool {
        self.camera.is_some() && (self.source != DepthSource::Stereo || self.baseline_m.is_some())
    }
}

impl DepthWork {
    /// The processing for `config` (validated by the caller; the stereo matcher's settings
    /// are checked here).
    pub fn new(config: &DepthNodeConfig) -> Result<Self, RosError> {
        let stereo = match config.source {
            DepthSource::Stereo => Some((
                StereoMatcher::new(config.stereo.clone()).map_err(|e| RosError::Param {
                    node: "depth".into(),
                    name: "stereo".into(),
                    message: e.to_string(),
                })?,
                StereoOutput::default(),
            )),
            _ => None,
        };
        Ok(Self {
            source: config.source,
            mask_black_border: config.mask_black_border,
            stereo,
            mask: Image::new(1, 1, false),
            depth_buf: DepthImage::new(1, 1, f32::NAN),
        })
    }

    /// Turns a job into pseudo-RGBD: the estimator's depth (`source: network`), or the
    /// paired sensor depth checked and forwarded (`source: topic`).
    /// `context` is [`DepthCore::context`]: without it (no camera_info yet) the frame is
    /// refused.
    pub fn process(
        &mut self,
        job: &DepthJob,
        context: Option<&JobContext>,
        estimator: Option<&mut dyn DepthEstimator>,
    ) -> Result<msgs::PseudoRgbd, RosError> {
        let Some(JobContext {
            camera: cam,
            info,
            baseline_m,
        }) = context
        else {
            return Err(RosError::Param {
                node: "depth".into(),
                name: "/endoscope/camera_info".into(),
                message: "no camera_info received yet: frame dropped".into(),
            });
        };
        let color = job.image.decode()?;
        let header = job.image.header();
        if color.size() != (cam.width, cam.height) {
            return Err(MsgError::Layout {
                field: job.image.topic(),
                message: format!(
                    "{}x{} does not match camera_info {}x{}",
                    color.width(),
                    color.height(),
                    cam.width,
                    cam.height
                ),
            }
            .into());
        }
        let start = Instant::now();
        let depth_msg = match (estimator, &job.partner) {
            (_, Some(right)) if self.source == DepthSource::Stereo => {
                let Some(baseline_m) = *baseline_m else {
                    return Err(RosError::Param {
                        node: "depth".into(),
                        name: "/endoscope/right/camera_info".into(),
                        message:
                            "no right camera_info (the stereo baseline) received yet: frame dropped"
                                .into(),
                    });
                };
                let right = rgb_from_image(right, "/endoscope/right/image_raw")?;
                if right.size() != color.size() {
                    return Err(MsgError::Layout {
                        field: "/endoscope/right/image_raw",
                        message: format!(
                            "{}x{} does not match the left image {}x{}",
                            right.width(),
                            right.height(),
                            color.width(),
                            color.height()
                        ),
                    }
                    .into());
                }
                let Some((matcher, out)) = self.stereo.as_mut() else {
                    return Err(RosError::Runtime("stereo source without a matcher".into()));
                };
                matcher
                    .compute(&color, &right, cam.fx, baseline_m, out)
                    .map_err(|e| RosError::Param {
                        node: "depth".into(),
                        name: "stereo".into(),
                        message: e.to_string(),
                    })?;
                image_from_depth(&out.depth, header)
            }
            (Some(net), _) => {
                self.depth_buf.reset(cam.width, cam.height, f32::NAN);
                let invalid = if self.mask_black_border {
                    black_border_mask(&color, &BlackBorderParams::default(), &mut self.mask);
                    Some(&self.mask)
                } else {
                    None
                };
                net.estimate(&color, invalid, &mut self.depth_buf)?;
                image_from_depth(&self.depth_buf, header)
            }
            (None, Some(d)) => {
                // Validate what is forwarded: encoding, layout and size.
                let depth = depth_from_image(d, "/endoscope/depth")?;
                if depth.size() != color.size() {
                    return Err(MsgError::Layout {
                        field: "/endoscope/depth",
                        message: format!(
                            "{}x{} does not match the image {}x{}",
                            depth.width(),
                            depth.height(),
                            color.width(),
                            color.height()
                        ),
                    }
                    .into());
                }
                image_from_depth(&depth, header)
            }
            (None, None) => {
                return Err(RosError::Param {
                    node: "depth".into(),
                    name: "source".into(),
                    message: "no depth for this frame".into(),
                });
            }
        };
        let mut camera_info = info.clone();
        camera_info.header = header.clone();
        Ok(msgs::PseudoRgbd {
            header: header.clone(),
            color: job.image.to_raw(&color),
            depth: depth_msg,
            camera_info,
            inference_duration_s: start.elapsed().as_secs_f32(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthError;
    use crate::image::Rgb8Image;
    use crate::msgs::Time;

    fn header(sec: i32) -> Header {
        Header {
            stamp: Time { sec, nanosec: 0 },
            frame_id: "camera".into(),
        }
    }

    fn image(sec: i32) -> CameraImage {
        let rgb = Rgb8Image::new(8, 6, [100, 50, 25]);
        CameraImage::Raw(crate::msgs::convert::image_from_rgb(&rgb, &header(sec)))
    }

    fn depth(sec: i32, width: u32) -> msgs::Image {
        image_from_depth(&DepthImage::new(width, 6, 0.05), &header(sec))
    }

    fn info() -> msgs::CameraInfo {
        let cam = PinholeCamera::new(5.0, 5.0, 4.0, 3.0, 8, 6).expect("camera");
        crate::msgs::convert::camera_info(&cam, &header(0))
    }

    fn config(source: DepthSource, on_demand: bool, max_rate_hz: f64) -> DepthNodeConfig {
        DepthNodeConfig {
            source,
            on_demand,
            max_rate_hz,
            pairing_window: 3,
            ..DepthNodeConfig::default()
        }
    }

    fn stamp(job: &DepthJob) -> i32 {
        job.image.header().stamp.sec
    }

    /// A constant-depth estimator.
    struct Flat(f32);
    impl DepthEstimator for Flat {
        fn input_size(&self) -> (u32, u32) {
            (8, 6)
        }
        fn estimate(
            &mut self,
            _color: &Rgb8Image,
            _invalid: Option<&Mask>,
            depth_m: &mut DepthImage,
        ) -> Result<(), DepthError> {
            depth_m.data_mut().fill(self.0);
            Ok(())
        }
    }

    #[test]
    fn the_newest_image_runs_and_replaced_ones_are_counted_busy() {
        let mut core = DepthCore::new(&config(DepthSource::Network, true, 0.0)).expect("core");
        for s in 1..=3 {
            core.image(image(s), None);
        }
        assert_eq!(core.readiness(0.0), Readiness::Ready);
        let job = core.take(0.0).expect("a job");
        assert_eq!(stamp(&job), 3);
        assert_eq!(core.stats.count("skipped_busy"), 2);
        assert_eq!(core.stats.count("images"), 3);
        assert_eq!(core.readiness(0.0), Readiness::Idle);
    }

    #[test]
    fn on_demand_one_run_answers_one_request() {
        let mut core = DepthCore::new(&config(DepthSource::Network, true, 0.0)).expect("core");
        assert!(core.request(), "the first request switches to demand");
        assert!(!core.request());
        core.image(image(1), None);
        assert!(core.take(0.0).is_some());
        // Not asked again: the next images wait and are replaced as not requested.
        core.image(image(2), None);
        core.image(image(3), None);
        assert_eq!(core.readiness(1.0), Readiness::Idle);
        assert!(core.take(1.0).is_none());
        assert_eq!(core.stats.count("skipped_not_requested"), 1);
        core.request();
        assert_eq!(core.take(1.0).map(|j| stamp(&j)), Some(3));
        // Without on_demand, requests change nothing and every frame runs.
        let mut free = DepthCore::new(&config(DepthSource::Network, false, 0.0)).expect("core");
        assert!(!free.request());
        assert_eq!(free.stats.count("requests"), 0);
        free.image(image(1), None);
        assert!(free.take(0.0).is_some());
        free.image(image(2), None);
        assert!(free.take(0.0).is_some());
    }

    #[test]
    fn while_a_job_runs_nothing_is_ready_and_newer_images_replace_the_waiting_one() {
        let mut core = DepthCore::new(&config(DepthSource::Network, false, 0.0)).expect("core");
        core.image(image(1), None);
        assert!(core.take(0.0).is_some());
        core.set_running(true);
        core.image(image(2), None);
        core.image(image(3), None);
        assert_eq!(core.readiness(1.0), Readiness::Idle, "the worker is busy");
        assert!(core.take(1.0).is_none());
        assert_eq!(core.stats.count("skipped_busy"), 1);
        core.set_running(false);
        assert_eq!(core.take(1.0).map(|j| stamp(&j)), Some(3), "the newest");
    }

    #[test]
    fn a_frame_nobody_listens_for_keeps_the_request() {
        let mut core = DepthCore::new(&config(DepthSource::Network, true, 4.0)).expect("core");
        core.request();
        core.image(image(1), None);
        core.skip_no_subscriber();
        assert_eq!(core.stats.count("skipped_no_subscriber"), 1);
        assert_eq!(core.readiness(0.0), Readiness::Idle, "nothing waits");
        core.image(image(2), None);
        assert_eq!(
            core.readiness(0.0),
            Readiness::Ready,
            "still asked, no rate period"
        );
        assert_eq!(core.take(0.0).map(|j| stamp(&j)), Some(2));
    }

    #[test]
    fn the_rate_cap_holds_the_next_run() {
        let mut core = DepthCore::new(&config(DepthSource::Network, false, 4.0)).expect("core");
        core.image(image(1), None);
        assert!(core.take(10.0).is_some());
        core.image(image(2), None);
        match core.readiness(10.1) {
            Readiness::RateLimited(wait_s) => assert!((wait_s - 0.15).abs() < 1e-9, "{wait_s}"),
            r => panic!("{r:?}"),
        }
        assert!(core.take(10.1).is_none());
        assert_eq!(core.readiness(10.25), Readiness::Ready);
        assert_eq!(core.take(10.25).map(|j| stamp(&j)), Some(2));
    }

    #[test]
    fn topic_source_pairs_by_stamp_in_a_bounded_window() {
        let mut core = DepthCore::new(&config(DepthSource::Topic, false, 0.0)).expect("core");
        core.image(image(1), None);
        core.image(image(2), None);
        assert_eq!(core.readiness(0.0), Readiness::Idle, "no depth yet");
        core.partner(depth(2, 8));
        let job = core.take(0.0).expect("paired");
        assert_eq!(stamp(&job), 2);
        assert!(job.partner.is_some());
        // Colour 1 was older than the pair: skipped.
        assert_eq!(core.stats.count("skipped_busy"), 1);
        // A depth that never finds its colour falls out of the window of 3.
        for s in 10..14 {
            core.partner(depth(s, 8));
        }
        assert_eq!(core.stats.count("dropped_unpaired"), 1);
        // Depth first, colour second pairs too.
        core.image(image(13), None);
        assert_eq!(core.take(0.0).map(|j| stamp(&j)), Some(13));
    }

    /// A textured rectified pair: the right view is the left shifted by `disparity_px`.
    fn stereo_pair(sec: i32, disparity_px: usize) -> (CameraImage, msgs::Image) {
        let (w, h) = (64u32, 48u32);
        let mut state = 12345u32;
        let mut texture = vec![0u8; (w as usize + disparity_px) * h as usize];
        for v in &mut texture {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *v = 40 + (state >> 24) as u8 / 2;
        }
        let row = w as usize + disparity_px;
        let view = |shift: usize| {
            let mut img = Rgb8Image::new(w, h, [0, 0, 0]);
            for y in 0..h as usize {
                for x in 0..w as usize {
                    let g = texture[y * row + x + shift];
                    img.data_mut()[y * w as usize + x] = [g, g, g];
                }
            }
            img
        };
        // The texture point that the left view sees at x, the right view sees at x - d.
        let left = view(0);
        let right = view(disparity_px);
        (
            CameraImage::Raw(crate::msgs::convert::image_from_rgb(&left, &header(sec))),
            crate::msgs::convert::image_from_rgb(&right, &header(sec)),
        )
    }

    #[test]
    fn stereo_source_pairs_the_views_and_matches_them_with_the_right_cameras_baseline() {
        let mut cfg = config(DepthSource::Stereo, false, 0.0);
        cfg.stereo.num_disparities = 16;
        cfg.stereo.mask_border = false;
        let mut core = DepthCore::new(&cfg).expect("core");
        assert!(!core.has_camera_info());
        let cam = PinholeCamera::new(50.0, 50.0, 32.0, 24.0, 64, 48).expect("camera");
        core.camera_info(crate::msgs::convert::camera_info(&cam, &header(0)))
            .expect("left");
        // The left camera is not enough for stereo: the baseline is still to come.
        assert!(!core.has_camera_info());
        // What the node runs drops a frame without the baseline as a start-up wait.
        let (left, right) = stereo_pair(4, 4);
        core.partner(right);
        core.image(left, None);
        assert!(core.take_with_camera(0.0).is_none());
        assert_eq!(core.stats.count("dropped_no_camera_info"), 1);
        let (left, right) = stereo_pair(5, 4);
        core.partner(right);
        core.image(left, None);
        let job = core.take(0.0).expect("paired");
        let mut work = DepthWork::new(&cfg).expect("work");
        let e = work
            .process(&job, core.context().as_ref(), None)
            .expect_err("no baseline yet");
        assert!(e.to_string().contains("right camera_info"), "{e}");
        // A right camera_info without a baseline (Tx = 0) is refused and counted.
        let plain = crate::msgs::convert::camera_info(&cam, &header(0));
        assert!(core.right_camera_info(&plain).is_err());
        assert_eq!(core.stats.count("malformed_right_camera_info"), 1);
        let info = crate::msgs::convert::right_camera_info(&cam, 0.005, &header(0));
        assert_eq!(core.right_camera_info(&info).expect("valid"), Some(0.005));
        assert!(core.has_camera_info());
        let out = work
            .process(&job, core.context().as_ref(), None)
            .expect("matched");
        let d = depth_from_image(&out.depth, "test").expect("32FC1");
        let mut valid: Vec<f32> = d.data().iter().copied().filter(|v| v.is_finite()).collect();
        assert!(
            valid.len() * 2 > d.data().len(),
            "{} valid of {}",
            valid.len(),
            d.data().len()
        );
        valid.sort_by(f32::total_cmp);
        // depth = fx * baseline / disparity = 50 * 0.005 / 4.
        let median = valid[valid.len() / 2];
        assert!((median - 0.0625).abs() < 0.001, "median depth {median}");
        // A right view of another size is named.
        let small =
            crate::msgs::convert::image_from_rgb(&Rgb8Image::new(32, 48, [9; 3]), &header(5));
        let wrong = DepthJob {
            partner: Some(small),
            ..job
        };
        let e = work
            .process(&wrong, core.context().as_ref(), None)
            .expect_err("size mismatch");
        assert!(e.to_string().contains("/endoscope/right/image_raw"), "{e}");
    }

    #[test]
    fn process_checks_the_camera_and_sizes_and_names_what_is_wrong() {
        let cfg = config(DepthSource::Topic, false, 0.0);
        let mut core = DepthCore::new(&cfg).expect("core");
        let mut work = DepthWork::new(&cfg).expect("work");
        let job = DepthJob {
            image: image(1),
            partner: Some(depth(1, 8)),
            source_time_ns: None,
        };
        let e = work
            .process(&job, core.context().as_ref(), None)
            .expect_err("no camera yet");
        assert!(e.to_string().contains("camera_info"), "{e}");
        assert!(core.camera_info(info()).expect("valid").is_some());
        assert!(
            core.camera_info(info()).expect("valid").is_none(),
            "unchanged"
        );
        let out = work
            .process(&job, core.context().as_ref(), None)
            .expect("forwarded");
        assert_eq!(out.depth.width, 8);
        let wrong = DepthJob {
            partner: Some(depth(1, 7)),
            ..job.clone()
        };
        let e = work
            .process(&wrong, core.context().as_ref(), None)
            .expect_err("size mismatch");
        assert!(e.to_string().contains("/endoscope/depth"), "{e}");
        let mut bad_info = info();
        bad_info.k[0] = f64::NAN;
        assert!(core.camera_info(bad_info).is_err());
        assert_eq!(core.stats.count("malformed_camera_info"), 1);
        // The network path, through the trait.
        let net_cfg = config(DepthSource::Network, false, 0.0);
        let mut net = DepthCore::new(&net_cfg).expect("core");
        let mut net_work = DepthWork::new(&net_cfg).expect("work");
        net.camera_info(info()).expect("valid");
        let job = DepthJob {
            partner: None,
            ..job
        };
        let mut flat = Flat(0.04);
        let out = net_work
            .process(
                &job,
                net.context().as_ref(),
                Some(&mut flat as &mut dyn DepthEstimator),
            )
            .expect("estimated");
        let d = depth_from_image(&out.depth, "test").expect("32FC1");
        // The uniform test image has no black border: every pixel keeps the estimate.
        assert!(d.data().iter().all(|&v| (v - 0.04).abs() < 1e-7));
    }
}
