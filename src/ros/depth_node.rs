//! The depth node: the newest image, whenever it is free, to pseudo-RGBD.
//!
//! `source: network` runs the ONNX depth network (the default, monocular scopes);
//! `source: topic` pairs each image with the `32FC1` depth published on `/endoscope/depth`
//! with the same stamp (a stereo scope's depth, or ground truth in tests) and forwards it
//! unchanged. Either way the node never builds a queue: while it works, newer images replace
//! the waiting one, and each replaced image is counted as skipped.

use std::collections::VecDeque;
use std::time::Instant;

use futures::StreamExt;
use serde::{Deserialize, Serialize};

use super::RosError;
use super::context::NetworkSettings;
use super::diag::{LEVEL_OK, LEVEL_WARN, NodeStats, log_limited};
use super::runtime::{NodeRuntime, interval, shutdown_signal, tokio_runtime, wall_ms_since};
use super::topics::{self, publish};
use crate::depth::DepthEstimator;
use crate::depth::onnx::{OnnxConfig, OnnxDepthEstimator};
use crate::geometry::PinholeCamera;
use crate::image::{BlackBorderParams, DepthImage, Image, black_border_mask};
use crate::msgs::convert::{camera_from_info, depth_from_image, image_from_depth, rgb_from_image};
use crate::msgs::{self, Header};

/// Where the depth comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    /// The ONNX depth network.
    Network,
    /// `/endoscope/depth`, paired with the image by stamp.
    Topic,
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
            mask_black_border: true,
            on_demand: true,
            max_rate_hz: 8.0,
            status_period_s: 1.0,
            pairing_window: 8,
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
        if self.pairing_window == 0 {
            return Err(bad("pairing_window", "must be at least 1".into()));
        }
        Ok(())
    }
}

/// The counter for an image replaced before it was processed: on demand and not asked for,
/// it was never meant to run; otherwise the node was busy (or rate-capped).
fn skip_counter(demand_driven: bool, wanted: bool) -> &'static str {
    if demand_driven && !wanted {
        "skipped_not_requested"
    } else {
        "skipped_busy"
    }
}

fn stamp_key(h: &Header) -> (i32, u32) {
    (h.stamp.sec, h.stamp.nanosec)
}

/// Runs the depth node until SIGINT/SIGTERM.
pub fn run(
    config: DepthNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    config.validate()?;
    // Load the network before joining the graph: a missing model or runtime is a start-up
    // error with a message, not a node that silently publishes nothing.
    let estimator = match config.source {
        DepthSource::Network => {
            let e = OnnxDepthEstimator::open(std::path::Path::new(&config.model), &config.onnx)?;
            let (w, h) = e.input_size();
            tracing::info!(
                "depth network {} ({w}x{h}, {:.3} mm per unit)",
                config.model,
                e.post_params().metres_per_unit * 1e3
            );
            Some(e)
        }
        DepthSource::Topic => None,
    };
    tokio_runtime()?.block_on(run_async(config, net, use_sim_time, estimator))
}

struct Pending {
    image: msgs::Image,
    depth: Option<msgs::Image>,
    source_time: Option<ros2_client::ROSTime>,
}

async fn run_async(
    config: DepthNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
    mut estimator: Option<OnnxDepthEstimator>,
) -> Result<(), RosError> {
    let options = super::params::node_options(&config, use_sim_time);
    let mut rt = NodeRuntime::start("depth", options, &net, use_sim_time)?;
    let node = &mut rt.node;
    let image_sub = topics::subscription::<msgs::Image>(node, &topics::IMAGE)?;
    let info_sub = topics::subscription::<msgs::CameraInfo>(node, &topics::CAMERA_INFO)?;
    let sensor_sub = topics::subscription::<msgs::Image>(node, &topics::SENSOR_DEPTH)?;
    let want_sub = topics::subscription::<msgs::Header>(node, &topics::DEPTH_WANTED)?;
    let depth_pub = topics::publisher::<msgs::PseudoRgbd>(node, &topics::DEPTH)?;
    let status_pub = topics::publisher::<msgs::DiagnosticArray>(node, &topics::STATUS)?;

    let mut stats = NodeStats::new("depth");
    stats.status(LEVEL_WARN, "waiting for camera_info");
    let mut camera: Option<(PinholeCamera, msgs::CameraInfo)> = None;
    let mut pending: Option<Pending> = None;
    let mut colours: VecDeque<(msgs::Image, Option<ros2_client::ROSTime>)> = VecDeque::new();
    let mut depths: VecDeque<msgs::Image> = VecDeque::new();
    let mut mask = Image::new(1, 1, false);
    let mut depth_buf = DepthImage::new(1, 1, f32::NAN);
    let min_period_s = if config.max_rate_hz > 0.0 {
        1.0 / config.max_rate_hz
    } else {
        0.0
    };
    let mut last_run: Option<Instant> = None;

    let mut images = std::pin::pin!(image_sub.async_stream());
    let mut infos = std::pin::pin!(info_sub.async_stream());
    let mut sensor = std::pin::pin!(sensor_sub.async_stream());
    let mut wants = std::pin::pin!(want_sub.async_stream());
    // Demand: set by the first request (`on_demand`); then a frame runs only while wanted.
    let mut demand_driven = false;
    let mut wanted = false;
    let mut status_tick = interval(config.status_period_s);
    let mut shutdown = std::pin::pin!(shutdown_signal());
    stats.update_rates(rt.uptime_s());
    let topic_mode = config.source == DepthSource::Topic;

    loop {
        // Back to the runtime once per message: while input is always ready (a CPU that
        // does not keep up), the loop would never return Pending, the timer driver would
        // never run, and the status, service and other ticks would stop (seen: 10 status
        // messages in 53 s from an overloaded tracker).
        tokio::task::yield_now().await;
        let rate_ready = last_run.is_none_or(|t| t.elapsed().as_secs_f64() >= min_period_s);
        let asked = !demand_driven || wanted;
        tokio::select! {
            // Messages first: everything already received is taken in before the next frame
            // is processed, so the frame processed is the newest.
            biased;
            sig = &mut shutdown => {
                tracing::info!("{}: stopping the depth node", sig?);
                break;
            }
            Some(r) = infos.next() => match r.map_err(|e| format!("{e:?}")).and_then(|(info, _)| camera_from_info(&info).map(|c| (c, info)).map_err(|e| e.to_string())) {
                Ok((c, info)) => {
                    if camera.as_ref().is_none_or(|(old, _)| *old != c) {
                        tracing::info!("camera {}x{}", c.width, c.height);
                    }
                    camera = Some((c, info));
                }
                Err(e) => { stats.add("malformed_camera_info", 1); log_limited(stats.count("malformed_camera_info"), "malformed /endoscope/camera_info dropped", &e); }
            },
            Some(r) = images.next() => match r {
                Ok((img, info)) => {
                    stats.add("images", 1);
                    if topic_mode {
                        if colours.len() == config.pairing_window { colours.pop_front(); stats.add("dropped_unpaired", 1); }
                        colours.push_back((img, info.source_timestamp()));
                    } else {
                        if pending.take().is_some() { stats.add(skip_counter(demand_driven, wanted), 1); }
                        pending = Some(Pending { image: img, depth: None, source_time: info.source_timestamp() });
                    }
                }
                Err(e) => { stats.add("malformed_images", 1); log_limited(stats.count("malformed_images"), "undecodable image dropped", &format!("{e:?}")); }
            },
            Some(r) = wants.next(), if config.on_demand => match r {
                Ok(_) => {
                    stats.add("requests", 1);
                    if !demand_driven { tracing::info!("depth on demand: a tracker asks on /edam/depth_wanted"); }
                    demand_driven = true;
                    wanted = true;
                }
                Err(e) => { stats.add("malformed_requests", 1); log_limited(stats.count("malformed_requests"), "undecodable /edam/depth_wanted dropped", &format!("{e:?}")); }
            },
            Some(r) = sensor.next(), if topic_mode => match r {
                Ok((d, _)) => {
                    if depths.len() == config.pairing_window { depths.pop_front(); stats.add("dropped_unpaired", 1); }
                    depths.push_back(d);
                }
                Err(e) => { stats.add("malformed_depth", 1); log_limited(stats.count("malformed_depth"), "undecodable /endoscope/depth dropped", &format!("{e:?}")); }
            },
            _ = status_tick.tick() => {
                stats.update_rates(rt.uptime_s());
                if let Err(e) = publish(&status_pub, &topics::STATUS, stats.to_message(rt.header(""))) { tracing::warn!("{e}"); }
            }
            _ = std::future::ready(()), if pending.is_some() && rate_ready && asked => {
                if let Some(p) = pending.take() {
                    if !topics::has_subscribers(&depth_pub, &rt.node) {
                        // No tracker listens: the network would run for nobody, and the
                        // unacknowledged 2 MB samples would pile up (topics::has_subscribers).
                        stats.add("skipped_no_subscriber", 1);
                        stats.status(LEVEL_WARN, "no subscriber on /edam/depth");
                        continue;
                    }
                    last_run = Some(Instant::now());
                    // One run per request, whatever its outcome: a tracker that still
                    // wants depth asks again.
                    wanted = false;
                    match process(&p, camera.as_ref(), estimator.as_mut(), &config, &mut mask, &mut depth_buf) {
                        Ok(msg) => {
                            stats.latency("process", last_run.map_or(f64::NAN, |t| t.elapsed().as_secs_f64() * 1e3));
                            if let Some(t) = p.source_time { stats.latency("image_to_depth", wall_ms_since(t)); }
                            if let Err(e) = publish(&depth_pub, &topics::DEPTH, msg) { tracing::warn!("{e}"); }
                            stats.add("published", 1);
                            stats.status(LEVEL_OK, "publishing depth");
                        }
                        Err(e) => { stats.add("refused", 1); log_limited(stats.count("refused"), "frame refused", &e); }
                    }
                }
            }
            _ = tokio::time::sleep(std::time::Duration::from_millis(2)), if pending.is_some() && !rate_ready && asked => {}
        }
        if topic_mode {
            // Pair the newest colour that has a depth image with the same stamp.
            let found = colours.iter().rposition(|(c, _)| {
                depths
                    .iter()
                    .any(|d| stamp_key(&d.header) == stamp_key(&c.header))
            });
            if let Some(i) = found {
                let (img, t) = colours
                    .remove(i)
                    .map_or((msgs::Image::default(), None), |x| x);
                stats.add(skip_counter(demand_driven, wanted), i as u64);
                colours.drain(..i);
                let key = stamp_key(&img.header);
                let j = depths.iter().position(|d| stamp_key(&d.header) == key);
                let depth = j.and_then(|j| depths.remove(j));
                depths.retain(|d| stamp_key(&d.header) > key);
                if pending.take().is_some() {
                    stats.add(skip_counter(demand_driven, wanted), 1);
                }
                pending = Some(Pending {
                    image: img,
                    depth,
                    source_time: t,
                });
            }
        }
    }
    stats.status(LEVEL_WARN, "stopped");
    let _ = publish(
        &status_pub,
        &topics::STATUS,
        stats.to_message(rt.header("")),
    );
    tracing::info!("{}", stats.summary());
    Ok(())
}

fn process(
    p: &Pending,
    camera: Option<&(PinholeCamera, msgs::CameraInfo)>,
    estimator: Option<&mut OnnxDepthEstimator>,
    config: &DepthNodeConfig,
    mask: &mut crate::image::Mask,
    depth_buf: &mut DepthImage,
) -> Result<msgs::PseudoRgbd, RosError> {
    let Some((cam, info)) = camera else {
        return Err(RosError::Param {
            node: "depth".into(),
            name: "/endoscope/camera_info".into(),
            message: "no camera_info received yet: frame dropped".into(),
        });
    };
    let color = rgb_from_image(&p.image, "/endoscope/image_raw")?;
    if color.size() != (cam.width, cam.height) {
        return Err(crate::msgs::convert::MsgError::Layout {
            field: "/endoscope/image_raw",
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
    let depth_msg = match (estimator, &p.depth) {
        (Some(net), _) => {
            depth_buf.reset(cam.width, cam.height, f32::NAN);
            let invalid = if config.mask_black_border {
                black_border_mask(&color, &BlackBorderParams::default(), mask);
                Some(&*mask)
            } else {
                None
            };
            net.estimate(&color, invalid, depth_buf)?;
            image_from_depth(depth_buf, &p.image.header)
        }
        (None, Some(d)) => {
            // Validate what is forwarded: encoding, layout and size.
            let depth = depth_from_image(d, "/endoscope/depth")?;
            if depth.size() != color.size() {
                return Err(crate::msgs::convert::MsgError::Layout {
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
            image_from_depth(&depth, &p.image.header)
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
    camera_info.header = p.image.header.clone();
    Ok(msgs::PseudoRgbd {
        header: p.image.header.clone(),
        color: p.image.clone(),
        depth: depth_msg,
        camera_info,
        inference_duration_s: start.elapsed().as_secs_f32(),
    })
}
