//! A subscriber to the pipeline's outputs, for benchmarks, tests and the demo: it records when
//! each pose and map chunk arrived and keeps the newest status of every node.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread::JoinHandle;

use futures::StreamExt;

use super::RosError;
use super::context::NetworkSettings;
use super::runtime::{NodeRuntime, interval, tokio_runtime, wall_now_ns};
use super::topics;
use crate::msgs;

/// What the probe saw.
#[derive(Debug, Clone, Default)]
pub struct ProbeReport {
    /// Every pose: its stamp, the wall time it arrived (ns since the epoch), the pose.
    pub poses: Vec<(msgs::Time, i64, msgs::PoseMsg)>,
    /// Chunk messages received.
    pub chunk_messages: usize,
    /// Newest version of each chunk id.
    pub chunks: BTreeMap<(i32, i32, i32), msgs::MeshChunk>,
    /// Chunks whose triangles index past their vertices or whose vertices are not finite.
    pub invalid_chunks: usize,
    /// Newest status values per node name (`edam/tracker`, ...).
    pub status: BTreeMap<String, BTreeMap<String, String>>,
    /// Undecodable messages.
    pub errors: usize,
    /// Every node's status values about every [`STATUS_HISTORY_PERIOD_NS`]: wall time of
    /// arrival (ns since the epoch), node name, values. What a soak needs to show growth, and
    /// what a latency tail needs to be explained (the depth age, the track time of the second
    /// it happened in).
    pub status_history: Vec<(i64, String, BTreeMap<String, String>)>,
}

/// How often the probe keeps a node's status in [`ProbeReport::status_history`]: every
/// status, at the nodes' 1 Hz (was 10 s: too coarse to say what an 8 s overload test's one
/// bad second was). A 10-minute soak keeps about 2400 entries, a few MB in the bench.
pub const STATUS_HISTORY_PERIOD_NS: i64 = 900_000_000;

impl ProbeReport {
    /// A status value of `node` (`"tracker"`) as a number.
    pub fn status_value(&self, node: &str, key: &str) -> Option<f64> {
        self.status
            .get(&format!("edam/{node}"))
            .and_then(|m| m.get(key))
            .and_then(|v| v.parse().ok())
    }

    /// Triangles over the newest version of every chunk.
    pub fn triangles(&self) -> usize {
        self.chunks.values().map(|c| c.triangles.len() / 3).sum()
    }
}

fn chunk_is_valid(c: &msgs::MeshChunk) -> bool {
    let n = c.vertices_m.len();
    n.is_multiple_of(3)
        && c.triangles.len().is_multiple_of(3)
        && c.vertices_m.iter().all(|v| v.is_finite())
        && c.triangles.iter().all(|&i| (i as usize) < n / 3)
        && (c.colors.is_empty() || c.colors.len() == n)
        && (c.normals.is_empty() || c.normals.len() == n)
}

/// A running probe.
pub struct Probe {
    stop: Arc<AtomicBool>,
    poses_seen: Arc<AtomicUsize>,
    handle: JoinHandle<Result<ProbeReport, RosError>>,
}

impl Probe {
    /// Starts the probe on its own thread and participant.
    pub fn start(net: NetworkSettings) -> Result<Self, RosError> {
        let stop = Arc::new(AtomicBool::new(false));
        let poses_seen = Arc::new(AtomicUsize::new(0));
        let (flag, seen) = (stop.clone(), poses_seen.clone());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("probe".into())
            .spawn(move || tokio_runtime()?.block_on(run(net, flag, seen, ready_tx)))
            .map_err(|e| RosError::Runtime(format!("cannot start the probe thread: {e}")))?;
        // Wait until the subscriptions exist, so nothing published after `start` is missed.
        let _ = ready_rx.recv();
        Ok(Self {
            stop,
            poses_seen,
            handle,
        })
    }

    /// A live count of the poses received so far (for a caller that waits for the first).
    pub fn poses_seen(&self) -> Arc<AtomicUsize> {
        self.poses_seen.clone()
    }

    /// Stops the probe and returns what it saw.
    pub fn finish(self) -> Result<ProbeReport, RosError> {
        self.stop.store(true, Ordering::SeqCst);
        self.handle
            .join()
            .map_err(|_| RosError::Runtime("the probe thread panicked".into()))?
    }
}

async fn run(
    net: NetworkSettings,
    stop: Arc<AtomicBool>,
    poses_seen: Arc<AtomicUsize>,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<ProbeReport, RosError> {
    let mut rt = NodeRuntime::start("probe", ros2_client::NodeOptions::new(), &net, false)?;
    let node = &mut rt.node;
    let pose_sub = topics::subscription(node, &topics::POSE)?;
    let chunk_sub = topics::subscription(node, &topics::MAP_CHUNK)?;
    let status_sub = topics::subscription(node, &topics::STATUS)?;
    let _ = ready.send(());
    let mut poses = std::pin::pin!(pose_sub.async_stream());
    let mut chunks = std::pin::pin!(chunk_sub.async_stream());
    let mut status = std::pin::pin!(status_sub.async_stream());
    let mut tick = interval(0.02);
    let mut report = ProbeReport::default();
    let mut last_kept: BTreeMap<String, i64> = BTreeMap::new();
    loop {
        tokio::select! {
            Some(r) = poses.next() => match r {
                Ok((p, _)) => {
                    report.poses.push((p.header.stamp, wall_now_ns(), p.pose));
                    poses_seen.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => report.errors += 1,
            },
            Some(r) = chunks.next() => match r {
                Ok((c, _)) => {
                    report.chunk_messages += 1;
                    if !chunk_is_valid(&c) {
                        report.invalid_chunks += 1;
                    }
                    let key = (c.chunk_x, c.chunk_y, c.chunk_z);
                    if report.chunks.get(&key).is_none_or(|old| old.version < c.version) {
                        report.chunks.insert(key, c);
                    }
                }
                Err(_) => report.errors += 1,
            },
            Some(r) = status.next() => match r {
                Ok((d, _)) => for s in d.status {
                    let entry = report.status.entry(s.name.clone()).or_default();
                    for kv in s.values {
                        entry.insert(kv.key, kv.value);
                    }
                    entry.insert("message".into(), s.message);
                    let now = wall_now_ns();
                    let due = last_kept
                        .get(&s.name)
                        .is_none_or(|&t| now - t >= STATUS_HISTORY_PERIOD_NS);
                    if due {
                        last_kept.insert(s.name.clone(), now);
                        report.status_history.push((now, s.name, entry.clone()));
                    }
                },
                Err(_) => report.errors += 1,
            },
            _ = tick.tick() => {
                if stop.load(Ordering::SeqCst) {
                    break;
                }
            }
        }
    }
    Ok(report)
}

/// A viewer that subscribes to every topic the nodes publish, with each topic's QoS (reliable
/// where the topic is), and never takes a sample: the slow consumer of issue #16 (a viewer
/// that hung, or a recorder whose disk is full). Reliable writers must neither grow without
/// bound nor stall their node because of it; `edam bench pipeline --stalled-viewer` runs one
/// beside the nodes and reports their memory.
pub struct StalledViewer {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<Result<(), RosError>>,
}

impl StalledViewer {
    /// Starts the viewer on its own thread and participant; returns once its readers exist.
    pub fn start(net: NetworkSettings) -> Result<Self, RosError> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("stalled-viewer".into())
            .spawn(move || tokio_runtime()?.block_on(stall(net, flag, ready_tx)))
            .map_err(|e| RosError::Runtime(format!("cannot start the stalled viewer: {e}")))?;
        let _ = ready_rx.recv();
        Ok(Self { stop, handle })
    }

    /// Stops the viewer.
    pub fn finish(self) -> Result<(), RosError> {
        self.stop.store(true, Ordering::SeqCst);
        self.handle
            .join()
            .map_err(|_| RosError::Runtime("the stalled viewer's thread panicked".into()))?
    }
}

async fn stall(
    net: NetworkSettings,
    stop: Arc<AtomicBool>,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<(), RosError> {
    let mut rt = NodeRuntime::start(
        "stalled_viewer",
        ros2_client::NodeOptions::new(),
        &net,
        false,
    )?;
    let node = &mut rt.node;
    // Held, never read.
    let _subs = (
        topics::subscription(node, &topics::POSE)?,
        topics::subscription(node, &topics::PATH)?,
        topics::subscription(node, &topics::TF)?,
        topics::subscription(node, &topics::DEPTH)?,
        topics::subscription(node, &topics::KEYFRAME)?,
        topics::subscription(node, &topics::KEYFRAME_POSES)?,
        topics::subscription(node, &topics::MAP_CHUNK)?,
        topics::subscription(node, &topics::MESH_MARKER)?,
        topics::subscription(node, &topics::STATUS)?,
    );
    let _ = ready.send(());
    let mut tick = interval(0.1);
    while !stop.load(Ordering::SeqCst) {
        tick.tick().await;
    }
    Ok(())
}
