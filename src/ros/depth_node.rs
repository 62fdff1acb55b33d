//! The depth node: the newest image, whenever it is free, to pseudo-RGBD.
//!
//! `source: network` runs the ONNX depth network (the default, monocular scopes);
//! `source: topic` pairs each image with the `32FC1` depth published on `/endoscope/depth`
//! with the same stamp (a stereo scope's depth, or ground truth in tests) and forwards it
//! unchanged; `source: stereo` pairs it with the right view on `/endoscope/right/image_raw`
//! and matches the pair (census + semi-global matching, [`crate::depth::stereo`]). Either way the node never builds a queue: while it works, newer images replace
//! the waiting one, and each replaced image is counted as skipped.

use std::time::Instant;

use futures::StreamExt;
use serde::{Deserialize, Serialize};

use super::RosError;
use super::context::NetworkSettings;
use super::depth_core::{DepthCore, DepthJob, DepthWork, JobContext, Readiness};
use super::diag::{LEVEL_OK, LEVEL_WARN, log_limited};
use super::image_input::{self, ImageReliability, ImageTransport};
use super::runtime::{
    NodeRuntime, Output, StatusOutput, WorkerThread, accept, duration_s, interval, shutdown_signal,
    tokio_runtime, wall_now_ns,
};
use super::topics;
use crate::depth::DepthEstimator;
use crate::depth::onnx::{OnnxConfig, OnnxDepthEstimator};
use crate::depth::stereo::StereoConfig;
use crate::msgs;

/// Where the depth comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    /// The ONNX depth network.
    Network,
    /// `/endoscope/depth`, paired with the image by stamp.
    Topic,
    /// A rectified stereo scope: the image (left) and `/endoscope/right/image_raw` with the
    /// same stamp, matched semi-globally (`stereo:` settings); the baseline comes from
    /// `/endoscope/right/camera_info`'s `P[3]`.
    Stereo,
}

/// Parameters of the depth node (`depth:` in the params file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthNodeConfig {
    /// Where depth comes from.
    pub source: DepthSource,
    /// The ONNX model (`source: network`).
    pub model: String,
    /// ONNX Runtime session and post-processing.
    pub onnx: OnnxConfig,
    /// The stereo matcher (`source: stereo`).
    pub stereo: StereoConfig,
    /// Mark the black border of rectified frames invalid (NaN).
    pub mask_black_border: bool,
    /// Once a tracker asks for depth on `/edam/depth_wanted`, run only when asked (the tracker
    /// needs depth only for keyframes). Until the first request, and with `false`, the node
    /// runs on every image it can, up to `max_rate_hz`.
    pub on_demand: bool,
    /// At most this many frames per second (default 8; 0: as fast as the node can). The
    /// tracker uses depth only for keyframes, which it wants at most every 5th frame (6 Hz at
    /// 30 Hz): running the network faster takes the CPU the tracker needs. Measured with
    /// Hamlyn 640x480 at 30 Hz on 2 cores (`edam bench pipeline --depth network`, 120 s):
    /// image-to-pose p99 66.7 ms uncapped (21.9 depth frames/s), 46.9 ms at 8 Hz.
    pub max_rate_hz: f64,
    /// Seconds between `/edam/status` messages.
    pub status_period_s: f64,
    /// Images (and depth images) kept while waiting for their partner (`source: topic`).
    pub pairing_window: usize,
    /// `raw`: `sensor_msgs/Image` on `/endoscope/image_raw`; `compressed`: JPEG or PNG
    /// `sensor_msgs/CompressedImage` on `/endoscope/image_raw/compressed` (image_transport).
    pub image_transport: ImageTransport,
    /// `best_effort` (default: matches every camera, but on a lossy link a frame with one lost
    /// datagram is lost) or `reliable` (lost fragments repaired; needs a reliable camera
    /// publisher, e.g. `edam replay --reliable-images`).
    pub image_reliability: ImageReliability,
    /// The niceness of the thread that runs the network, the stereo matcher or the depth
    /// check (0..=19, default 10): where the node's loop runs at the tracker's priority
    /// (`edam launch --nice depth=0`; the default niceness is 10), only this work yields to
    /// tracking. (With the whole node at nice 10, one overloaded CPU starved the
    /// loop of whole pairs: at 180 Hz it published its first depth after 8 s in 1 of 12 runs,
    /// and the tracker lost 131 and 303 frames in two others, on depth seconds late.) Below
    /// the process's own niceness it needs privileges: warned about, and left.
    pub worker_nice: i32,
}

impl Default for DepthNodeConfig {
    fn default() -> Self {
        Self {
            source: DepthSource::Network,
            model: "models/endo_depth.onnx".into(),
            onnx: OnnxConfig {
                intra_threads: 1,
                ..OnnxConfig::default()
            },
            stereo: StereoConfig::default(),
            mask_black_border: true,
            on_demand: true,
            max_rate_hz: 8.0,
            status_period_s: 1.0,
            pairing_window: 8,
            image_transport: ImageTransport::Raw,
            image_reliability: ImageReliability::BestEffort,
            worker_nice: 10,
        }
    }
}

impl DepthNodeConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), RosError> {
        let bad = |name: &str, message: String| RosError::Param {
            node: "depth".into(),
            name: name.into(),
            message,
        };
        if !(self.max_rate_hz.is_finite() && self.max_rate_hz >= 0.0) {
            return Err(bad(
                "max_rate_hz",
                format!("must be >= 0, got {}", self.max_rate_hz),
            ));
        }
        if !(self.status_period_s.is_finite() && self.status_period_s > 0.0) {
            return Err(bad(
                "status_period_s",
                "must be a positive number of seconds".into(),
            ));
        }
        if self.onnx.intra_threads == 0 {
            return Err(bad("onnx.intra_threads", "must be at least 1".into()));
        }
        if self.source == DepthSource::Network && self.model.is_empty() {
            return Err(bad(
                "model",
                "an ONNX model path is needed for source: network".into(),
            ));
        }
        if self.source == DepthSource::Stereo
            && let Err(e) = self.stereo.validate()
        {
            return Err(bad("stereo", e.to_string()));
        }
        if self.pairing_window == 0 {
            return Err(bad("pairing_window", "must be at least 1".into()));
        }
        if !(0..=19).contains(&self.worker_nice) {
            return Err(bad(
                "worker_nice",
                format!("must be a niceness in 0..=19, got {}", self.worker_nice),
            ));
        }
        Ok(())
    }
}

/// Runs the depth node until SIGINT/SIGTERM.
pub fn run(
    config: DepthNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    config.validate()?;
    let (done_tx, done_rx) = tokio::sync::mpsc::unbounded_channel();
    let worker = start_worker(&config, done_tx)?;
    tokio_runtime()?.block_on(run_async(config, net, use_sim_time, worker, done_rx))
}

/// A job for the worker: what to run, with what the node knew when it took it.
type WorkerJob = (DepthJob, JobContext);

/// The worker's answer: the pseudo-RGBD (or why the frame was refused), how long it took
/// (ms), and when its image was published (ns since the epoch).
type WorkerDone = (Result<msgs::PseudoRgbd, RosError>, f64, Option<i64>);

/// Starts the depth worker at `worker_nice`, and waits until it has loaded the network: the
/// network is opened on the worker so that the ONNX Runtime threads it may start are niced
/// with it, and before the node joins the graph, so that a missing model or runtime is a
/// start-up error with a message, not a node that silently publishes nothing.
fn start_worker(
    config: &DepthNodeConfig,
    done: tokio::sync::mpsc::UnboundedSender<WorkerDone>,
) -> Result<WorkerThread<WorkerJob>, RosError> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), RosError>>();
    let config = config.clone();
    let worker = WorkerThread::spawn(
        "edam-depth",
        config.worker_nice,
        move |jobs: std::sync::mpsc::Receiver<WorkerJob>| {
            let opened =
                open_estimator(&config).and_then(|e| DepthWork::new(&config).map(|w| (w, e)));
            let (mut work, mut estimator) = match opened {
                Ok(o) => {
                    let _ = ready_tx.send(Ok(()));
                    o
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while let Ok((job, context)) = jobs.recv() {
                let started = Instant::now();
                let result = work.process(
                    &job,
                    Some(&context),
                    estimator
                        .as_mut()
                        .map(|e| &mut **e as &mut dyn DepthEstimator),
                );
                let ms = started.elapsed().as_secs_f64() * 1e3;
                if done.send((result, ms, job.source_time_ns)).is_err() {
                    return;
                }
            }
        },
    )?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(worker),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(RosError::Runtime(
            "the depth worker thread ended before it loaded the network".into(),
        )),
    }
}

/// The depth network for `source: network` (none for the other sources).
fn open_estimator(config: &DepthNodeConfig) -> Result<Option<Box<dyn DepthEstimator>>, RosError> {
    match config.source {
        DepthSource::Network => {
            let e = OnnxDepthEstimator::open(std::path::Path::new(&config.model), &config.onnx)?;
            let (w, h) = e.input_size();
            tracing::info!(
                "depth network {} ({w}x{h}, {:.3} mm per unit)",
                config.model,
                e.post_params().metres_per_unit * 1e3
            );
            Ok(Some(Box::new(e)))
        }
        DepthSource::Topic | DepthSource::Stereo => Ok(None),
    }
}

async fn run_async(
    config: DepthNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
    worker: WorkerThread<WorkerJob>,
    mut done: tokio::sync::mpsc::UnboundedReceiver<WorkerDone>,
) -> Result<(), RosError> {
    let options = super::params::node_options(&config, use_sim_time);
    let mut rt = NodeRuntime::start_node("depth", options, &net, use_sim_time)?;
    let node = &mut rt.node;
    let image_sub = image_input::subscribe(node, config.image_transport, config.image_reliability)?;
    let info_sub = topics::subscription(node, &topics::CAMERA_INFO)?;
    // The partner of each image: the sensor depth, or the right view of a stereo scope.
    let stereo = config.source == DepthSource::Stereo;
    let partner_topic = if stereo {
        &topics::IMAGE_RIGHT
    } else {
        &topics::SENSOR_DEPTH
    };
    let partner_counter = if stereo {
        "malformed_right_images"
    } else {
        "malformed_depth"
    };
    // A camera stream like the images, so at the same reliability.
    let sensor_sub =
        topics::subscription_with(node, partner_topic, &config.image_reliability.profile())?;
    let right_info_sub = stereo
        .then(|| topics::subscription(node, &topics::CAMERA_INFO_RIGHT))
        .transpose()?;
    let want_sub = topics::subscription(node, &topics::DEPTH_WANTED)?;
    let depth_out = Output::create(node, topics::DEPTH)?;
    let depth_image_out = Output::create(node, topics::DEPTH_IMAGE)?;
    let status = StatusOutput::create(node, "")?;
    rt.ready();

    let mut core = DepthCore::new(&config)?;
    core.stats.status(LEVEL_WARN, "waiting for camera_info");
    let mut images = std::pin::pin!(image_sub.stream());
    let mut infos = std::pin::pin!(info_sub.async_stream());
    let mut sensor = std::pin::pin!(sensor_sub.async_stream());
    let mut right_infos = std::pin::pin!(match &right_info_sub {
        Some(s) => futures::stream::StreamExt::left_stream(s.async_stream()),
        None => futures::stream::StreamExt::right_stream(futures::stream::pending()),
    });
    let mut wants = std::pin::pin!(want_sub.async_stream());
    let mut status_tick = interval(config.status_period_s);
    let mut shutdown = std::pin::pin!(shutdown_signal());
    core.stats.update_rates(rt.uptime_s());
    let paired = matches!(config.source, DepthSource::Topic | DepthSource::Stereo);
    let image_topic = config.image_transport.topic().name;

    loop {
        // Back to the runtime once per message: while input is always ready (a CPU that
        // does not keep up), the loop would never return Pending, the timer driver would
        // never run, and the status, service and other ticks would stop (seen: 10 status
        // messages in 53 s from an overloaded tracker).
        tokio::task::yield_now().await;
        let readiness = core.readiness(rt.uptime_s());
        let wait = match readiness {
            Readiness::RateLimited(s) => Some(duration_s(s)),
            _ => None,
        };
        tokio::select! {
            // Messages first: everything already received is taken in before the next frame
            // is processed, so the frame processed is the newest.
            biased;
            sig = &mut shutdown => {
                tracing::info!("{}: stopping the depth node", sig?);
                break;
            }
            Some(r) = infos.next() => if let Some((info, _)) = accept(&mut core.stats, "malformed_camera_info", topics::CAMERA_INFO.name, r) {
                match core.camera_info(info) {
                    Ok(Some(c)) => tracing::info!("camera {}x{}", c.width, c.height),
                    Ok(None) => {}
                    Err(e) => log_limited(core.stats.count("malformed_camera_info"), "malformed /endoscope/camera_info dropped", &e),
                }
            },
            // While the worker runs an unpaired source (the network), the images wait in the
            // reader's bounded history, undecoded: each would be replaced by the next, and the
            // newest is taken when the worker is free. A paired source takes them in, to pair.
            Some(r) = images.next(), if paired || !core.running() => if let Some((img, info)) = accept(&mut core.stats, "malformed_images", image_topic, r) {
                core.image(img, info.source_timestamp().map(|t| t.to_nanos()));
            },
            Some(r) = wants.next(), if config.on_demand => if accept(&mut core.stats, "malformed_requests", topics::DEPTH_WANTED.name, r).is_some() && core.request() {
                tracing::info!("depth on demand: a tracker asks on /edam/depth_wanted");
            },
            Some(r) = sensor.next(), if paired => if let Some((d, _)) = accept(&mut core.stats, partner_counter, partner_topic.name, r) {
                core.partner(d);
            },
            Some(r) = right_infos.next(), if stereo => if let Some((info, _)) = accept(&mut core.stats, "malformed_right_camera_info", topics::CAMERA_INFO_RIGHT.name, r) {
                match core.right_camera_info(&info) {
                    Ok(Some(b)) => tracing::info!("stereo baseline {:.4} mm", b * 1e3),
                    Ok(None) => {}
                    Err(e) => log_limited(core.stats.count("malformed_right_camera_info"), "malformed /endoscope/right/camera_info dropped", &e),
                }
            },
            _ = status_tick.tick() => {
                core.stats.update_rates(rt.uptime_s());
                status.publish(&rt, &core.stats);
            }
            r = done.recv() => {
                // None: the worker ended (it panicked) with the channel's sender; what it
                // ran will not come. The node ends with an error (`edam launch` restarts it).
                let Some((result, ms, source_time_ns)) = r else {
                    return Err(RosError::Runtime("the depth worker thread is gone".into()));
                };
                core.set_running(false);
                match result {
                    Ok(msg) => {
                        core.stats.latency("process", ms);
                        if let Some(t) = source_time_ns { core.stats.latency("image_to_depth", (wall_now_ns() - t) as f64 * 1e-6); }
                        if depth_image_out.listened(&rt.node) { depth_image_out.send(msg.depth.clone()); }
                        if depth_out.listened(&rt.node) { depth_out.send(msg); }
                        core.stats.add("published", 1);
                        core.stats.status(LEVEL_OK, "publishing depth");
                    }
                    Err(e) => core.stats.error("refused", "frame refused", &e),
                }
            }
            _ = std::future::ready(()), if readiness == Readiness::Ready => {
                let to_tracker = depth_out.listened(&rt.node);
                let to_viewer = depth_image_out.listened(&rt.node);
                if !to_tracker && !to_viewer {
                    // No tracker listens: the network would run for nobody, and the
                    // unacknowledged 2 MB samples would pile up (topics::has_subscribers).
                    core.skip_no_subscriber();
                    core.stats.status(LEVEL_WARN, "no subscriber on /edam/depth");
                    continue;
                }
                let Some(job) = core.take_with_camera(rt.uptime_s()) else { continue };
                let Some(context) = core.context() else { continue };
                if !worker.send((job, context)) {
                    // It panicked: the node ends with an error (and `edam launch` restarts it).
                    return Err(RosError::Runtime("the depth worker thread is gone".into()));
                }
                core.set_running(true);
            }
            _ = tokio::time::sleep(wait.unwrap_or_default()), if wait.is_some() => {}
        }
    }
    status.stopped(&rt, &mut core.stats);
    Ok(())
}
