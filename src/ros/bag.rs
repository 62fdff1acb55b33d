//! rosbag2 over DDS: `edam record` (topics to an MCAP bag) and the bag half of `edam replay`.
//!
//! Messages of the types edam knows are decoded and re-published (or received and encoded)
//! with the wire structs of [`crate::msgs`], whose CDR is checked byte for byte against an
//! independent implementation; topics of other types are reported and skipped.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use ros2_client::qos::History;
use ros2_client::{MessageTypeName, Name, Node, QosProfile};

use super::RosError;
use super::context::NetworkSettings;
use super::runtime::{NodeRuntime, interval, shutdown_signal, tokio_runtime, wall_now_ns};
use super::topics;
use crate::io::bag::{BagReader, BagWriter};
use crate::msgs::{self, cdr};

/// Publishes one recorded message (CDR bytes) after decoding it.
type Sink = Box<dyn FnMut(&[u8]) -> Result<(), RosError>>;
/// Takes every message waiting on one subscription, as (receive time ns, CDR bytes).
type Source = Box<dyn FnMut() -> Result<Vec<(u64, Vec<u8>)>, RosError>>;

/// QoS for `topic`: the graph's own where the name is one of ours, else reliable keep last 10.
fn qos_for(topic: &str, depth: usize) -> QosProfile {
    topics::ALL
        .iter()
        .find(|t| t.name == topic)
        .map_or_else(QosProfile::publisher_default, |t| t.qos.profile())
        .history(History::KeepLast { depth })
}

fn split_type(type_name: &str) -> Option<(&str, &str)> {
    let mut parts = type_name.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(pkg), Some("msg"), Some(name), None) => Some((pkg, name)),
        _ => None,
    }
}

fn dds_topic(
    node: &mut Node,
    topic: &str,
    type_name: &str,
    qos: &QosProfile,
) -> Result<rustdds::Topic, RosError> {
    let (pkg, name) = split_type(type_name).ok_or_else(|| RosError::Param {
        node: "bag".into(),
        name: topic.into(),
        message: format!("type {type_name:?} is not of the form pkg/msg/Type"),
    })?;
    let (ns, base) = match topic.rsplit_once('/') {
        Some(("", base)) => ("/", base),
        Some((ns, base)) => (ns, base),
        None => ("/", topic),
    };
    let n = Name::new(ns, base).map_err(|e| RosError::create(format!("topic name {topic}"), e))?;
    node.create_topic(&n, MessageTypeName::new(pkg, name), qos)
        .map_err(|e| RosError::create(format!("topic {topic}"), e))
}

macro_rules! dispatch {
    ($type_name:expr, $T:ident, $body:block) => {
        match $type_name {
            "std_msgs/msg/Header" => {
                type $T = msgs::Header;
                Some($body)
            }
            "sensor_msgs/msg/Image" => {
                type $T = msgs::Image;
                Some($body)
            }
            "sensor_msgs/msg/CompressedImage" => {
                type $T = msgs::CompressedImage;
                Some($body)
            }
            "sensor_msgs/msg/CameraInfo" => {
                type $T = msgs::CameraInfo;
                Some($body)
            }
            "geometry_msgs/msg/PoseStamped" => {
                type $T = msgs::PoseStamped;
                Some($body)
            }
            "geometry_msgs/msg/TransformStamped" => {
                type $T = msgs::TransformStamped;
                Some($body)
            }
            "nav_msgs/msg/Path" => {
                type $T = msgs::Path;
                Some($body)
            }
            "tf2_msgs/msg/TFMessage" => {
                type $T = msgs::TfMessage;
                Some($body)
            }
            "visualization_msgs/msg/Marker" => {
                type $T = msgs::Marker;
                Some($body)
            }
            "diagnostic_msgs/msg/DiagnosticArray" => {
                type $T = msgs::DiagnosticArray;
                Some($body)
            }
            "rosgraph_msgs/msg/Clock" => {
                type $T = msgs::Clock;
                Some($body)
            }
            "edam_msgs/msg/PseudoRgbd" => {
                type $T = msgs::PseudoRgbd;
                Some($body)
            }
            "edam_msgs/msg/Keyframe" => {
                type $T = msgs::Keyframe;
                Some($body)
            }
            "edam_msgs/msg/MeshChunk" => {
                type $T = msgs::MeshChunk;
                Some($body)
            }
            "edam_msgs/msg/KeyframePoses" => {
                type $T = msgs::KeyframePoses;
                Some($body)
            }
            _ => None,
        }
    };
}

fn make_sink(node: &mut Node, topic: &str, type_name: &str) -> Result<Option<Sink>, RosError> {
    let qos = qos_for(topic, 10);
    let t = dds_topic(node, topic, type_name, &qos)?;
    let name = topic.to_string();
    let made: Option<Result<Sink, RosError>> = dispatch!(type_name, T, {
        node.create_publisher::<T>(&t, Some(qos.clone()))
            .map_err(|e| RosError::create(format!("publisher on {topic}"), e))
            .map(|p| -> Sink {
                Box::new(move |bytes: &[u8]| {
                    let m: T = cdr::decode(bytes, &name)?;
                    p.publish(m).map_err(|e| RosError::Publish {
                        topic: name.clone(),
                        message: e.to_string(),
                    })
                })
            })
    });
    made.transpose()
}

fn make_source(node: &mut Node, topic: &str, type_name: &str) -> Result<Option<Source>, RosError> {
    let qos = qos_for(topic, 100);
    let t = dds_topic(node, topic, type_name, &qos)?;
    let name = topic.to_string();
    let made: Option<Result<Source, RosError>> = dispatch!(type_name, T, {
        node.create_subscription::<T>(&t, Some(qos.clone()))
            .map_err(|e| RosError::create(format!("subscription on {topic}"), e))
            .map(|s| -> Source {
                Box::new(move || {
                    let mut out = Vec::new();
                    loop {
                        match s.take() {
                            Ok(Some((m, _))) => {
                                out.push((wall_now_ns().max(0) as u64, cdr::encode(&m)?))
                            }
                            Ok(None) => break,
                            Err(e) => {
                                tracing::warn!("{name}: undecodable message not recorded: {e:?}");
                            }
                        }
                    }
                    Ok(out)
                })
            })
    });
    made.transpose()
}

/// The ROS type of one of the graph's topics (`/edam/pose` -> `geometry_msgs/msg/PoseStamped`).
pub fn graph_type(topic: &str) -> Option<String> {
    topics::ALL
        .iter()
        .find(|t| t.name == topic)
        .map(|t| t.full_type())
}

/// What `record` wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordReport {
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// Seconds recorded.
    pub elapsed_s: f64,
    /// The bag folder.
    pub bag: std::path::PathBuf,
}

/// Records `topics` (name, type) into a new MCAP bag at `out` until SIGINT/SIGTERM or
/// `duration_s`.
pub fn record(
    out: &Path,
    topics_and_types: &[(String, String)],
    duration_s: Option<f64>,
    net: &NetworkSettings,
) -> Result<RecordReport, RosError> {
    let mut writer = BagWriter::create(out)?;
    let mut rt = NodeRuntime::start("record", ros2_client::NodeOptions::new(), net, false)?;
    let mut sources = Vec::new();
    for (topic, type_name) in topics_and_types {
        match make_source(&mut rt.node, topic, type_name)? {
            Some(s) => {
                writer.add_topic(topic, type_name, "")?;
                sources.push((topic.clone(), s));
            }
            None => {
                return Err(RosError::Param {
                    node: "record".into(),
                    name: topic.clone(),
                    message: format!("type {type_name} is not one edam can record"),
                });
            }
        }
    }
    let start = Instant::now();
    let mut report = RecordReport::default();
    // Each topic's first discovered writer is logged once (`/edam/pose: a writer matched`),
    // so that a user, or a test that must not start its camera before, sees when the
    // recording can begin: with DDS Security that is after the handshake, seconds later.
    let mut unmatched: Vec<String> = sources.iter().map(|(t, _)| t.clone()).collect();
    let mut last_match_check = Instant::now();
    tokio_runtime()?.block_on(async {
        let mut shutdown = std::pin::pin!(shutdown_signal());
        let mut tick = interval(0.002);
        loop {
            tokio::select! {
                sig = &mut shutdown => { tracing::info!("{}: closing the bag", sig?); break; }
                _ = tick.tick() => {
                    if !unmatched.is_empty() && last_match_check.elapsed() >= Duration::from_millis(50) {
                        last_match_check = Instant::now();
                        unmatched.retain(|topic| {
                            let matched = rt.node.publisher_count(topic) > 0;
                            if matched {
                                tracing::info!("{topic}: a writer matched");
                            }
                            !matched
                        });
                    }
                    for (topic, s) in sources.iter_mut() {
                        for (t, bytes) in s()? {
                            writer.write(topic, t, &bytes)?;
                            *report.counts.entry(topic.clone()).or_default() += 1;
                        }
                    }
                    if duration_s.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
                        break;
                    }
                }
            }
        }
        Ok::<(), RosError>(())
    })?;
    report.elapsed_s = start.elapsed().as_secs_f64();
    report.bag = writer.finish()?;
    Ok(report)
}

/// Plays a bag: every topic of a known type, with `/clock` from the log times (unless the bag
/// has its own `/clock`). Returns messages published per topic.
pub fn replay_bag(
    path: &Path,
    rate: f64,
    fast: bool,
    looping: bool,
    wait_for_subscribers: usize,
    net: &NetworkSettings,
) -> Result<BTreeMap<String, u64>, RosError> {
    let mut reader = BagReader::open(path)?;
    let mut rt = NodeRuntime::start("replay", ros2_client::NodeOptions::new(), net, false)?;
    let mut sinks: BTreeMap<String, Sink> = BTreeMap::new();
    for t in reader.topics().to_vec() {
        match make_sink(&mut rt.node, &t.name, &t.type_name)? {
            Some(s) => {
                sinks.insert(t.name.clone(), s);
            }
            None => tracing::warn!(
                "{}: type {} is not one edam knows: skipped",
                t.name,
                t.type_name
            ),
        }
    }
    let has_clock = sinks.contains_key(topics::CLOCK.name);
    let clock = topics::publisher(&mut rt.node, &topics::CLOCK)?;
    if wait_for_subscribers > 0 {
        // Count the subscribers of the camera topic the bag holds: raw, or (a bag of only
        // compressed images) image_transport's compressed one.
        let compressed_only = sinks.contains_key(topics::IMAGE_COMPRESSED.name)
            && !sinks.contains_key(topics::IMAGE.name);
        let raw_probe = topics::publisher(&mut rt.node, &topics::IMAGE)?;
        let compressed_probe = topics::publisher(&mut rt.node, &topics::IMAGE_COMPRESSED)?;
        let matched = |rt: &NodeRuntime| {
            if compressed_only {
                compressed_probe.get_subscription_count(&rt.node)
            } else {
                raw_probe.get_subscription_count(&rt.node)
            }
        };
        let t0 = Instant::now();
        while matched(&rt) < wait_for_subscribers && t0.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let mut counts = BTreeMap::new();
    loop {
        let start = Instant::now();
        let mut first: Option<u64> = None;
        for m in reader.messages(None)? {
            let m = m?;
            let t0 = *first.get_or_insert(m.log_time_ns);
            if !fast {
                let due = Duration::from_nanos(
                    ((m.log_time_ns.saturating_sub(t0)) as f64 / rate.max(1e-6)) as u64,
                );
                if let Some(wait) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            if let Some(sink) = sinks.get_mut(&m.topic) {
                if !has_clock {
                    let stamp = super::runtime::time_from_ns(m.log_time_ns as i64);
                    topics::publish(&clock, &topics::CLOCK, msgs::Clock { clock: stamp })?;
                }
                match sink(&m.data) {
                    Ok(()) => *counts.entry(m.topic.clone()).or_insert(0u64) += 1,
                    Err(e) => tracing::warn!(
                        "{}: message at {} ns not played: {e}",
                        m.topic,
                        m.log_time_ns
                    ),
                }
            }
        }
        if !looping {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    Ok(counts)
}
