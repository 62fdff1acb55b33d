//! The headless publisher: plays an image folder (any dataset layout) as if it were a camera,
//! or a rosbag2 recording, with `/clock`.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::{Duration, Instant};

use ros2_client::Publisher;

use super::RosError;
use super::context::NetworkSettings;
use super::image_input::ImageReliability;
use super::runtime::NodeRuntime;
use super::topics::{self, publish};
use crate::io::dataset::{DatasetOptions, Frame, Sequence, open_dataset};
use crate::msgs::compressed::{Codec, compressed_from_rgb};
use crate::msgs::convert::{
    camera_info, image_from_depth, image_from_rgb, right_camera_info, time_from_seconds,
};
use crate::msgs::{self, Header};

/// How to play.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    /// Speed factor (1 = real time). Ignored with `fast`.
    pub rate: f64,
    /// No waiting between messages.
    pub fast: bool,
    /// Play again from the start when done (stamps keep increasing).
    pub looping: bool,
    /// Play forwards, then backwards, and so on (continuous camera motion for long runs).
    pub bounce: bool,
    /// Stop after this many seconds of playing (with `looping` or `bounce`).
    pub duration_s: Option<f64>,
    /// Also publish the dataset's depth on `/endoscope/depth` (`32FC1`, metres).
    pub with_depth: bool,
    /// Frames per second for datasets without usable time stamps (0: use the stamps).
    pub fps: f64,
    /// Share of image messages not published (a lossy link), 0..1, deterministic by `seed`.
    pub drop_fraction: f64,
    /// Seed of the drop pattern.
    pub seed: u64,
    /// Every this many frames, also publish malformed messages on every input topic (0: never).
    pub inject_faults_every: usize,
    /// Publish at most this many frames.
    pub max_frames: Option<usize>,
    /// Wait (at most this long, seconds) until this many subscribers match the image topic.
    pub wait_for_subscribers: usize,
    /// How long to wait for them.
    pub wait_timeout_s: f64,
    /// The frame of the images' headers.
    pub camera_frame: String,
    /// Publish the images as `sensor_msgs/CompressedImage` in this codec on
    /// `/endoscope/image_raw/compressed` (image_transport's `compressed` transport) instead of
    /// raw on `/endoscope/image_raw`. Frames are encoded on the prefetch thread.
    pub compressed: Option<Codec>,
    /// JPEG quality (1-100) with `compressed: Some(Codec::Jpeg)`.
    pub jpeg_quality: u8,
    /// Keep decoded frames (up to 2 GiB) and decode a frame played again (a bounce, a loop,
    /// a bounced folder of links) only once, so that the camera costs what a driver does.
    /// Off by default: the one-CPU overload test's camera decodes each frame, and with the
    /// camera that cheap its tracker missed 19-33 of 1440 images at 180 Hz (1 % allowed).
    pub cache_frames: bool,
    /// Also publish the right views (Hamlyn `image02/`, `edam synth --stereo-baseline-mm`) on
    /// `/endoscope/right/image_raw`, and the right camera on `/endoscope/right/camera_info`
    /// with this baseline (metres) in `P[3]`: a stereo scope, for the depth node's `stereo`
    /// source. Every frame must have its right view.
    pub stereo_baseline_m: Option<f64>,
    /// Bursts of images faster than the camera's rate (a driver flushing a backlog, a link
    /// that delivers in clumps): frames come this much more often for part of the time. Needs
    /// a play-position clock (`fps` > 0 or `bounce`); the stamps follow the bursts.
    pub burst: Option<Burst>,
    /// Reliability of the camera streams (images, right views, sensor depth): best effort
    /// (a sensor-data camera) or reliable, for nodes with `image_reliability: reliable` on a
    /// lossy link (a reliable writer also serves best-effort readers, without repair).
    pub image_reliability: ImageReliability,
}

/// Bursts of frames: for `on_s` seconds out of every `every_s`, frames come `factor` times
/// as often as the camera's rate (the first burst starts `every_s - on_s` into the play, so
/// a run has settled before it).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Burst {
    /// Rate during a burst over the nominal rate (> 1).
    pub factor: f64,
    /// Seconds each burst lasts.
    pub on_s: f64,
    /// Seconds from one burst's start to the next (> `on_s`).
    pub every_s: f64,
}

impl Burst {
    /// Whether play time `t_s` (seconds since the first frame) falls in a burst.
    pub fn active(&self, t_s: f64) -> bool {
        let phase = t_s.rem_euclid(self.every_s);
        phase >= self.every_s - self.on_s
    }

    /// Checks the three numbers, naming the one that is wrong.
    pub fn validate(&self) -> Result<(), RosError> {
        let bad = |name: &str, message: String| {
            Err(RosError::Param {
                node: "replay".into(),
                name: format!("burst {name}"),
                message,
            })
        };
        if !(self.factor.is_finite() && self.factor > 1.0) {
            return bad("factor", format!("{}: expected a number > 1", self.factor));
        }
        if !(self.on_s.is_finite() && self.on_s > 0.0) {
            return bad("length", format!("{} s: expected > 0", self.on_s));
        }
        if !(self.every_s.is_finite() && self.every_s > self.on_s) {
            return bad(
                "period",
                format!(
                    "{} s: expected more than the burst length, {} s",
                    self.every_s, self.on_s
                ),
            );
        }
        Ok(())
    }
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            rate: 1.0,
            fast: false,
            looping: false,
            bounce: false,
            duration_s: None,
            with_depth: false,
            fps: 0.0,
            drop_fraction: 0.0,
            seed: 0,
            inject_faults_every: 0,
            max_frames: None,
            wait_for_subscribers: 0,
            wait_timeout_s: 30.0,
            camera_frame: "endoscope_optical".into(),
            compressed: None,
            jpeg_quality: crate::msgs::compressed::DEFAULT_JPEG_QUALITY,
            cache_frames: false,
            stereo_baseline_m: None,
            burst: None,
            image_reliability: ImageReliability::BestEffort,
        }
    }
}

/// What was played.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ReplayReport {
    /// Frames played (published or deliberately dropped).
    pub frames: usize,
    /// Image messages published.
    pub images: usize,
    /// Image messages deliberately not published.
    pub dropped: usize,
    /// Depth messages published.
    pub depths: usize,
    /// Right views published (stereo).
    pub right_images: usize,
    /// Malformed messages published.
    pub faults: usize,
    /// Frames published later than their schedule by more than one frame period.
    pub late_frames: usize,
    /// Images published during bursts (`ReplayOptions::burst`).
    pub burst_images: usize,
    /// Seconds of playing.
    pub elapsed_s: f64,
    /// Publish time (wall clock, ns since the epoch) and stamp of every published image, for
    /// latency measurement by the caller (bounded by the frame count).
    #[serde(skip)]
    pub published: Vec<(i64, msgs::Time)>,
}

/// splitmix64: a deterministic drop pattern without a dependency.
fn unit_random(seed: u64, i: u64) -> f64 {
    let mut z = seed.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Frame order for `n` frames: forwards, or forwards-backwards for `bounce`.
fn frame_index(k: usize, n: usize, bounce: bool) -> (usize, usize) {
    if !bounce || n < 2 {
        return (k % n, k / n);
    }
    let period = 2 * (n - 1);
    let p = k % period;
    let i = if p < n { p } else { period - p };
    (i, k / period)
}

struct Publishers {
    image: Publisher<msgs::Image>,
    compressed: Publisher<msgs::CompressedImage>,
    info: Publisher<msgs::CameraInfo>,
    right: Option<(Publisher<msgs::Image>, Publisher<msgs::CameraInfo>)>,
    depth: Publisher<msgs::Image>,
    clock: Publisher<msgs::Clock>,
    fault_image: Option<Publisher<msgs::Image>>,
    fault_compressed: Option<Publisher<msgs::CompressedImage>>,
    fault_info: Option<Publisher<msgs::CameraInfo>>,
    fault_rgbd: Option<Publisher<msgs::PseudoRgbd>>,
    fault_keyframe: Option<Publisher<msgs::Keyframe>>,
}

/// Plays a dataset folder. Frames are decoded on a prefetch thread (at most 8 ahead), so
/// decoding never delays the schedule.
pub fn replay_dataset(
    root: &Path,
    options: &ReplayOptions,
    net: &NetworkSettings,
) -> Result<ReplayReport, RosError> {
    let seq = open_dataset(root, &DatasetOptions::default())?;
    if seq.is_empty() {
        return Err(RosError::Io(crate::io::IoError::Missing {
            path: root.to_path_buf(),
            expected: "at least one frame".into(),
        }));
    }
    if let Some(b) = &options.burst {
        b.validate()?;
        if !stamps_from_play_position(options) || options.fast {
            return Err(RosError::Param {
                node: "replay".into(),
                name: "burst".into(),
                message: "bursts need a camera rate (fps > 0 or bounce) and real-time play".into(),
            });
        }
    }
    let mut rt = NodeRuntime::start("replay", ros2_client::NodeOptions::new(), net, false)?;
    if let Some(b) = options.stereo_baseline_m {
        if !(b.is_finite() && b > 0.0) {
            return Err(RosError::Param {
                node: "replay".into(),
                name: "stereo baseline".into(),
                message: format!("{b} m: expected a baseline > 0"),
            });
        }
        if let Some(f) = seq.frames.iter().find(|f| f.right_path.is_none()) {
            return Err(RosError::Io(crate::io::IoError::Missing {
                path: f.color_path.clone(),
                expected: "a right view for this frame (stereo replay: Hamlyn image02/, or edam synth --stereo-baseline-mm)".into(),
            }));
        }
    }
    let pubs = make_publishers(
        &mut rt,
        options.inject_faults_every > 0,
        options.stereo_baseline_m.is_some(),
        options.image_reliability,
    )?;
    match options.compressed {
        None => wait_for_subscribers(&rt, &pubs.image, &topics::IMAGE, options)?,
        Some(_) => wait_for_subscribers(&rt, &pubs.compressed, &topics::IMAGE_COMPRESSED, options)?,
    }
    let header0 = Header {
        stamp: msgs::Time::default(),
        frame_id: options.camera_frame.clone(),
    };
    let info = camera_info(&seq.camera, &header0);
    publish(&pubs.info, &topics::CAMERA_INFO, info.clone())?;
    let right_info = options
        .stereo_baseline_m
        .map(|b| right_camera_info(&seq.camera, b, &header0));
    if let (Some((_, p)), Some(i)) = (&pubs.right, &right_info) {
        publish(p, &topics::CAMERA_INFO_RIGHT, i.clone())?;
    }

    let n = seq.len();
    let total = match (options.looping || options.bounce, options.max_frames) {
        (_, Some(m)) => m,
        (true, None) => usize::MAX,
        (false, None) => n,
    };
    let period_s = if options.fps > 0.0 {
        1.0 / options.fps
    } else {
        nominal_period(&seq)
    };
    let span_s = seq.frames[n - 1].timestamp_s - seq.frames[0].timestamp_s + period_s;
    let rx = prefetch(seq.clone(), total, options);
    let start = Instant::now();
    let mut report = ReplayReport::default();
    // Play time of the next frame on the play-position clock: one period per frame, or a
    // burst's shorter one.
    let mut next_t_s = 0.0;
    for (k, item) in rx.iter().enumerate() {
        let (frame, lap, compressed) = item?;
        // Stamps keep increasing over laps; a bounced lap plays the frames in reverse, so its
        // stamps come from the play position, not the file.
        let in_burst = options.burst.is_some_and(|b| b.active(next_t_s));
        let t_s = if stamps_from_play_position(options) {
            let t = next_t_s;
            next_t_s += frame_interval_s(t, period_s, options.burst);
            t
        } else {
            frame.timestamp_s - seq.frames[0].timestamp_s + lap as f64 * span_s
        };
        let due_s = if options.fast {
            0.0
        } else {
            t_s / options.rate.max(1e-6)
        };
        let now_s = start.elapsed().as_secs_f64();
        if due_s > now_s {
            std::thread::sleep(super::runtime::duration_s(due_s - now_s));
        } else if now_s - due_s > period_s && !options.fast {
            report.late_frames += 1;
        }
        if let Some(limit) = options.duration_s
            && start.elapsed().as_secs_f64() > limit
        {
            break;
        }
        let stamp = time_from_seconds(t_s);
        let header = Header {
            stamp,
            frame_id: options.camera_frame.clone(),
        };
        publish(&pubs.clock, &topics::CLOCK, msgs::Clock { clock: stamp })?;
        if k % 30 == 0 {
            // Re-announce the camera now and then for nodes that (re)started since.
            publish(&pubs.info, &topics::CAMERA_INFO, info.clone())?;
            if let (Some((_, p)), Some(i)) = (&pubs.right, &right_info) {
                publish(p, &topics::CAMERA_INFO_RIGHT, i.clone())?;
            }
        }
        if options.with_depth
            && let Some(d) = &frame.depth_m
        {
            publish(
                &pubs.depth,
                &topics::SENSOR_DEPTH,
                image_from_depth(d, &header),
            )?;
            report.depths += 1;
        }
        if options.drop_fraction > 0.0
            && unit_random(options.seed, k as u64) < options.drop_fraction
        {
            report.dropped += 1;
        } else {
            // The right view first: the depth node pairs them by stamp when the left comes.
            if let (Some((p, _)), Some(r)) = (&pubs.right, &frame.right) {
                publish(p, &topics::IMAGE_RIGHT, image_from_rgb(r, &header))?;
                report.right_images += 1;
            }
            match compressed {
                Some(mut m) => {
                    m.header = header.clone();
                    publish(&pubs.compressed, &topics::IMAGE_COMPRESSED, m)?;
                }
                None => publish(
                    &pubs.image,
                    &topics::IMAGE,
                    image_from_rgb(&frame.color, &header),
                )?,
            }
            report.images += 1;
            report.burst_images += usize::from(in_burst);
            report
                .published
                .push((super::runtime::wall_now_ns(), stamp));
        }
        if options.inject_faults_every > 0
            && k % options.inject_faults_every == options.inject_faults_every / 2
        {
            report.faults += publish_faults(&pubs, &frame, &header, &seq)?;
        }
        report.frames += 1;
    }
    report.elapsed_s = start.elapsed().as_secs_f64();
    // Give best-effort readers a moment before the participant goes away.
    std::thread::sleep(Duration::from_millis(200));
    Ok(report)
}

/// Whether the stamps come from the play position (a camera rate, or a bounced play whose
/// reversed laps have no file stamps to use) rather than from the files.
fn stamps_from_play_position(options: &ReplayOptions) -> bool {
    options.bounce || options.fps > 0.0
}

/// Seconds from a frame played at `t_s` to the next: the camera's period, or a burst's
/// shorter one.
fn frame_interval_s(t_s: f64, period_s: f64, burst: Option<Burst>) -> f64 {
    match burst {
        Some(b) if b.active(t_s) => period_s / b.factor,
        _ => period_s,
    }
}

fn nominal_period(seq: &Sequence) -> f64 {
    let n = seq.len();
    if n >= 2 {
        let dt = (seq.frames[n - 1].timestamp_s - seq.frames[0].timestamp_s) / (n - 1) as f64;
        if dt.is_finite() && dt > 0.0 {
            return dt;
        }
    }
    1.0 / crate::io::dataset::NOMINAL_FPS
}

/// A frame, its lap, and its compressed image (header to be filled in) when asked for.
type Prefetched = Result<(Frame, usize, Option<msgs::CompressedImage>), RosError>;

fn prefetch(mut seq: Sequence, total: usize, options: &ReplayOptions) -> Receiver<Prefetched> {
    let (tx, rx) = sync_channel::<Prefetched>(8);
    let bounce = options.bounce;
    let (codec, quality) = (options.compressed, options.jpeg_quality);
    let cache_frames = options.cache_frames;
    // Files nobody is sent are not decoded (nor cached): the dataset's depth without
    // `with_depth` (with the network as the depth source), the right views without stereo.
    // Every frame has its right view with stereo (checked before playing).
    let stereo = options.stereo_baseline_m.is_some();
    for entry in &mut seq.frames {
        if !options.with_depth {
            entry.depth_path = None;
        }
        if !stereo {
            entry.right_path = None;
        }
    }
    std::thread::spawn(move || {
        let n = seq.len();
        // Off, frames load as they always did: no key is made (its paths resolved) per frame.
        let mut cache = cache_frames.then(|| FrameCache::new(FrameCache::MAX_BYTES));
        for k in 0..total {
            let (i, lap) = frame_index(k, n, bounce);
            let loaded = match cache.as_mut() {
                Some(c) => c.load(&seq, i),
                None => seq.load(i).map_err(RosError::from),
            };
            let item = loaded.and_then(|f| {
                let c = codec
                    .map(|c| compressed_from_rgb(&f.color, &Header::default(), c, quality))
                    .transpose()?;
                Ok((f, lap, c))
            });
            let failed = item.is_err();
            if tx.send(item).is_err() || failed {
                break;
            }
        }
    });
    rx
}

/// Decoded frames by their files, so that a replay that comes back to a frame (`bounce`, a
/// bounced folder of links, a loop) decodes it once: the camera's cost is then what a camera
/// driver's is (a copy into the message), not the dataset's PNG decoding, which on a CPU
/// slowed on purpose (`edam bench pipeline --cpu-speed`) took CPU from the nodes it
/// measures. Bounded by bytes: past the bound frames are decoded each time, as before.
struct FrameCache {
    frames: std::collections::HashMap<Vec<PathBuf>, Frame>,
    bytes: usize,
    max_bytes: usize,
}

impl FrameCache {
    /// 2 GiB: a 600-frame 640x480 sequence with depth and its right view is 1.7 GB.
    const MAX_BYTES: usize = 2 << 30;

    fn new(max_bytes: usize) -> Self {
        Self {
            frames: std::collections::HashMap::new(),
            bytes: 0,
            max_bytes,
        }
    }

    /// Frame `i` of `seq`, from the cache when its files (links resolved) were decoded
    /// before; its index, time and ground truth are always entry `i`'s.
    fn load(&mut self, seq: &Sequence, i: usize) -> Result<Frame, RosError> {
        let Some(entry) = seq.frames.get(i) else {
            return Ok(seq.load(i)?);
        };
        let key: Vec<PathBuf> = std::iter::once(&entry.color_path)
            .chain(entry.depth_path.iter())
            .chain(entry.right_path.iter())
            .map(|p| std::fs::canonicalize(p).unwrap_or_else(|_| p.clone()))
            .collect();
        if let Some(f) = self.frames.get(&key) {
            return Ok(Frame {
                index: i,
                timestamp_s: entry.timestamp_s,
                world_from_camera_gt: entry.world_from_camera_gt,
                ..f.clone()
            });
        }
        let f = seq.load(i)?;
        let size = f.color.len() * 3
            + f.right.as_ref().map_or(0, |r| r.len() * 3)
            + f.depth_m.as_ref().map_or(0, |d| d.len() * 4);
        if self.bytes + size <= self.max_bytes {
            self.bytes += size;
            self.frames.insert(key, f.clone());
        }
        Ok(f)
    }
}

fn make_publishers(
    rt: &mut NodeRuntime,
    faults: bool,
    stereo: bool,
    reliability: ImageReliability,
) -> Result<Publishers, RosError> {
    let node = &mut rt.node;
    let camera = reliability.profile();
    let right = if stereo {
        Some((
            topics::publisher_with(node, &topics::IMAGE_RIGHT, &camera)?,
            topics::publisher(node, &topics::CAMERA_INFO_RIGHT)?,
        ))
    } else {
        None
    };
    Ok(Publishers {
        image: topics::publisher_with(node, &topics::IMAGE, &camera)?,
        compressed: topics::publisher_with(node, &topics::IMAGE_COMPRESSED, &camera)?,
        info: topics::publisher(node, &topics::CAMERA_INFO)?,
        right,
        depth: topics::publisher_with(node, &topics::SENSOR_DEPTH, &camera)?,
        clock: topics::publisher(node, &topics::CLOCK)?,
        fault_image: faults
            .then(|| topics::publisher(node, &topics::IMAGE))
            .transpose()?,
        fault_compressed: faults
            .then(|| topics::publisher(node, &topics::IMAGE_COMPRESSED))
            .transpose()?,
        // A second writer: the good camera stays latched on the first one. (Its QoS must be
        // transient local like the readers', or it would not match them at all.)
        fault_info: faults
            .then(|| topics::publisher(node, &topics::CAMERA_INFO))
            .transpose()?,
        fault_rgbd: faults
            .then(|| topics::publisher(node, &topics::DEPTH))
            .transpose()?,
        fault_keyframe: faults
            .then(|| topics::publisher(node, &topics::KEYFRAME))
            .transpose()?,
    })
}

fn wait_for_subscribers<M: serde::Serialize>(
    rt: &NodeRuntime,
    image: &Publisher<M>,
    spec: &topics::Topic<M>,
    options: &ReplayOptions,
) -> Result<(), RosError> {
    if options.wait_for_subscribers == 0 {
        return Ok(());
    }
    let start = Instant::now();
    loop {
        let n = image.get_subscription_count(&rt.node);
        if n >= options.wait_for_subscribers {
            tracing::info!("{n} subscribers on {}: starting", spec.name);
            // Matching is per writer; give the other topics' endpoints a moment too.
            std::thread::sleep(Duration::from_millis(500));
            return Ok(());
        }
        if start.elapsed().as_secs_f64() > options.wait_timeout_s {
            return Err(RosError::Runtime(format!(
                "only {n} of {} subscribers matched {} after {:.0} s",
                options.wait_for_subscribers, spec.name, options.wait_timeout_s
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Publishes one malformed message of each kind on every input topic; returns how many.
fn publish_faults(
    p: &Publishers,
    frame: &Frame,
    header: &Header,
    seq: &Sequence,
) -> Result<usize, RosError> {
    let mut n = 0;
    let good = image_from_rgb(&frame.color, header);
    if let Some(pub_) = &p.fault_image {
        let mut wrong_encoding = good.clone();
        wrong_encoding.encoding = "yuv422_unknown".into();
        let mut truncated = good.clone();
        truncated.data.truncate(truncated.data.len() / 2);
        let mut wrong_size =
            image_from_rgb(&crate::image::Rgb8Image::new(16, 12, [0, 0, 0]), header);
        wrong_size.header.stamp.nanosec = wrong_size.header.stamp.nanosec.saturating_add(1);
        for m in [wrong_encoding, truncated, wrong_size] {
            publish(pub_, &topics::IMAGE, m)?;
            n += 1;
        }
    }
    if let Some(pub_) = &p.fault_compressed {
        n += publish_compressed_faults(pub_, frame, header)?;
    }
    if let Some(pub_) = &p.fault_info {
        let mut bad = camera_info(&seq.camera, header);
        bad.k[0] = f64::NAN;
        publish(pub_, &topics::CAMERA_INFO, bad)?;
        n += 1;
    }
    if let Some(pub_) = &p.fault_rgbd {
        let mut depth = image_from_depth(
            &crate::image::DepthImage::new(seq.camera.width, seq.camera.height, 0.05),
            header,
        );
        depth.data.truncate(10);
        let m = msgs::PseudoRgbd {
            header: header.clone(),
            color: good.clone(),
            depth,
            camera_info: camera_info(&seq.camera, header),
            inference_duration_s: 0.0,
        };
        publish(pub_, &topics::DEPTH, m.clone())?;
        let mut wrong_encoding = m;
        wrong_encoding.depth = image_from_depth(
            &crate::image::DepthImage::new(seq.camera.width, seq.camera.height, 0.05),
            header,
        );
        wrong_encoding.depth.encoding = "rgb8".into();
        publish(pub_, &topics::DEPTH, wrong_encoding)?;
        n += 2;
    }
    if let Some(pub_) = &p.fault_keyframe {
        let mut kf = msgs::Keyframe {
            header: header.clone(),
            keyframe_id: u32::MAX,
            map_epoch: 0,
            pose: msgs::PoseMsg::default(),
            frame: msgs::PseudoRgbd {
                header: header.clone(),
                color: good,
                depth: image_from_depth(&crate::image::DepthImage::new(4, 4, 0.05), header),
                camera_info: camera_info(&seq.camera, header),
                inference_duration_s: 0.0,
            },
            status: 0,
        };
        publish(pub_, &topics::KEYFRAME, kf.clone())?;
        kf.pose.orientation.w = f64::NAN;
        publish(pub_, &topics::KEYFRAME, kf)?;
        n += 2;
    }
    Ok(n)
}

/// Bad JPEG and PNG messages on the compressed topic: random bytes labelled JPEG, a JPEG cut
/// in half, a JPEG whose data after the start-of-image marker is noise, a PNG labelled JPEG,
/// and an unknown format. Returns how many.
fn publish_compressed_faults(
    p: &Publisher<msgs::CompressedImage>,
    frame: &Frame,
    header: &Header,
) -> Result<usize, RosError> {
    let jpeg = compressed_from_rgb(&frame.color, header, Codec::Jpeg, 90)?;
    let png = compressed_from_rgb(&frame.color, header, Codec::Png, 0)?;
    let mut noise = jpeg.clone();
    noise.data = (0..4096u64)
        .map(|i| (unit_random(header.stamp.nanosec as u64, i) * 256.0) as u8)
        .collect();
    let mut cut = jpeg.clone();
    cut.data.truncate(cut.data.len() / 2);
    let mut scrambled = jpeg.clone();
    for (i, b) in scrambled.data.iter_mut().enumerate().skip(3) {
        *b = (unit_random(7, i as u64) * 256.0) as u8;
    }
    let mut mislabelled = png;
    mislabelled.format = jpeg.format.clone();
    let mut unknown = jpeg;
    unknown.format = "rgb8; theora compressed".into();
    let faults = [noise, cut, scrambled, mislabelled, unknown];
    let n = faults.len();
    for m in faults {
        publish(p, &topics::IMAGE_COMPRESSED, m)?;
    }
    Ok(n)
}

/// Whether `path` looks like a rosbag2 recording rather than an image folder.
pub fn is_bag(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    ext == "mcap" || ext == "db3" || path.join("metadata.yaml").is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cached_frames_are_the_frames_decoded_and_the_cache_keeps_its_bound() {
        use crate::geometry::PinholeCamera;
        use crate::image::Image;
        let dir = tempfile::tempdir().expect("tempdir");
        let cam = PinholeCamera::new(20.0, 20.0, 7.5, 5.5, 16, 12).expect("camera");
        let mut w = crate::io::dataset::TumWriter::create(dir.path(), &cam, 5000.0).expect("tum");
        for i in 0..3u8 {
            let color = Image::new(16, 12, [i * 10, 100, 200]);
            let depth = Image::new(16, 12, 0.05 + 0.001 * f32::from(i));
            w.write_frame(f64::from(i) / 30.0, &color, Some(&depth), None, None)
                .expect("frame");
        }
        w.finish().expect("finish");
        let seq = open_dataset(dir.path(), &DatasetOptions::default()).expect("opens");
        let frame_bytes = 16 * 12 * (3 + 4);
        let mut cache = FrameCache::new(2 * frame_bytes);
        for k in 0..9 {
            let (i, _) = frame_index(k, seq.len(), true);
            let cached = cache.load(&seq, i).expect("cached load");
            assert_eq!(cached, seq.load(i).expect("load"), "frame {i}, play {k}");
        }
        // Two of the three frames fit: the third is decoded each time.
        assert_eq!(cache.frames.len(), 2);
        assert_eq!(cache.bytes, 2 * frame_bytes);
        let mut none = FrameCache::new(0);
        assert_eq!(
            none.load(&seq, 1).expect("load"),
            seq.load(1).expect("load")
        );
        assert!(none.frames.is_empty());
    }

    #[test]
    fn bounce_order_and_drop_pattern() {
        let order: Vec<usize> = (0..9).map(|k| frame_index(k, 4, true).0).collect();
        assert_eq!(order, vec![0, 1, 2, 3, 2, 1, 0, 1, 2]);
        let order: Vec<(usize, usize)> = (0..5).map(|k| frame_index(k, 2, false)).collect();
        assert_eq!(order, vec![(0, 0), (1, 0), (0, 1), (1, 1), (0, 2)]);
        let dropped = (0..10_000).filter(|&i| unit_random(7, i) < 0.2).count();
        assert!((1800..2200).contains(&dropped), "{dropped}");
        assert_eq!(unit_random(7, 3), unit_random(7, 3));
    }

    #[test]
    fn bursts_play_faster_for_their_share_of_the_time() {
        let b = Burst {
            factor: 3.0,
            on_s: 2.0,
            every_s: 6.0,
        };
        b.validate().expect("valid");
        assert!(!b.active(0.0) && !b.active(3.99) && b.active(4.0) && b.active(5.99));
        assert!(!b.active(6.0) && b.active(10.5));
        // 12 s at 30 Hz: 4 s plain (120 frames) and 2 s at 90 Hz (180), twice; a burst
        // starts with the first frame due in it, up to one plain period late.
        let (mut t, mut plain, mut fast) = (0.0, 0, 0);
        while t < 12.0 - 1e-9 {
            if b.active(t) {
                fast += 1
            } else {
                plain += 1
            }
            t += frame_interval_s(t, 1.0 / 30.0, Some(b));
        }
        assert!((239..=243).contains(&plain), "{plain}");
        assert!((354..=362).contains(&fast), "{fast}");
        for bad in [
            Burst { factor: 1.0, ..b },
            Burst { on_s: 0.0, ..b },
            Burst { every_s: 2.0, ..b },
            Burst {
                factor: f64::NAN,
                ..b
            },
        ] {
            let e = bad.validate().expect_err("invalid").to_string();
            assert!(e.contains("burst"), "{e}");
        }
    }
}
