//! The fusion node: keyframes in, TSDF fused, changed map regions out as mesh chunks.
//!
//! It keeps a snapshot of the whole volume on disk (written atomically every
//! `snapshot_period_s` and at exit) and resumes from it when restarted, so a killed fusion
//! node loses at most the keyframes of one period. Keyframes carry the tracker's map epoch;
//! a new epoch (the tracker was reset or restarted) starts a new map, and the old one is
//! saved first.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use futures::StreamExt;
use ros2_client::{MessageInfo, ReadResult};
use serde::{Deserialize, Serialize};

use super::RosError;
use super::context::NetworkSettings;
use super::diag::{LEVEL_OK, LEVEL_WARN, NodeStats};
use super::runtime::{
    NodeRuntime, Output, StatusOutput, accept, interval, shutdown_signal, tokio_runtime,
    wall_ms_since,
};
use super::topics;
use crate::fusion::snapshot::{Snapshot, parse_snapshot, snapshot_header};
use crate::fusion::{
    ChunkMesher, KeyframeStore, MeshChunk, ReintegrationConfig, ReintegrationStats, TsdfConfig,
    TsdfVolume, merge_chunks,
};
use crate::geometry::{Pose, TriangleMesh};
use crate::image::DepthImage;
use crate::msgs::convert::RgbdFrame;
use crate::msgs::{self, Header};

/// Parameters of the fusion node (`fusion:` in the params file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionNodeConfig {
    /// The world frame's name.
    pub map_frame: String,
    /// The volume.
    pub tsdf: TsdfConfig,
    /// Chunk edge in blocks of 8 voxels (4: 32 voxels, 32 mm at 1 mm voxels).
    pub chunk_size_blocks: u32,
    /// At least this many seconds between re-meshes (default 0.5; 0 = after every keyframe).
    /// Consecutive keyframes touch mostly the same blocks, so one re-mesh after several
    /// keyframes costs about what one after each costs: at 640x480 and 1 mm voxels re-meshing
    /// took 150 ms against 33 ms of integration, and re-meshing every keyframe (6 per second)
    /// saturated the node. Chunks then lag the keyframe by at most this period plus one re-mesh.
    /// Default 0.3 s (was 0.5): with the keyframe graph's re-integrations on, keyframe-to-chunk
    /// p50 went from 0.54-0.67 s to 0.43 s in interleaved Hamlyn runs, image-to-pose p99
    /// unchanged within the machine's noise (re-meshing runs niced, and every at least three
    /// re-mesh costs apart).
    pub remesh_period_s: f64,
    /// Seconds between `/edam/mesh_marker` updates (the whole mesh; 0 = never).
    pub marker_period_s: f64,
    /// At most this many triangles in the marker (uniformly thinned beyond).
    pub marker_max_triangles: usize,
    /// Seconds between `/edam/status` messages.
    pub status_period_s: f64,
    /// Snapshot file of the volume; empty: no snapshots.
    pub snapshot_path: String,
    /// Seconds between snapshots (when the map changed); at least 20 times what the last
    /// snapshot cost, so a large map is not copied more than ~5 % of the time.
    pub snapshot_period_s: f64,
    /// Load `snapshot_path` at start when it exists.
    pub resume: bool,
    /// Mesh (binary PLY) written at exit; empty: none.
    pub mesh_out: String,
    /// Folder for `SaveMap` requests with an empty path.
    pub output_dir: String,
    /// Following the keyframe poses the tracker's graph corrects (`/edam/keyframe_poses`):
    /// keyframes kept, thresholds, budget.
    pub reintegration: ReintegrationConfig,
    /// Refining each keyframe's depth against the map before fusing it (`depth::refine`:
    /// a robust scale, or scale and shift, fitted to the map's ray-cast depth). Off by
    /// default: on Hamlyn it changed the fused depth's abs_rel by under 0.002 (ARCHITECTURE,
    /// "Depth refinement at run time").
    pub depth_refine: crate::depth::refine::RefineSettings,
    /// The map's memory bound, in blocks of 8^3 voxels (about 5.6 kB each: 30000 is about
    /// 170 MB, 2.5x the 11.6k blocks of all 600 Hamlyn frames fused at consistent poses).
    /// Past it the blocks changed longest ago are evicted down to 90 % of it
    /// (`TsdfVolume::evict_least_recent`) and their chunks re-sent empty; 0: unbounded. Without
    /// a bound the map of a monocular run grows for as long as it runs (Hamlyn at 30 Hz:
    /// 18k blocks after 3 minutes, 76k after 10), because every drift of the poses leaves a
    /// copy of the tissue at the old place.
    pub max_blocks: usize,
    /// The latency the node aims at from a keyframe to its chunks, seconds: past it (less a
    /// re-mesh's cost) re-meshing may take half of the node's time instead of a third.
    pub chunk_latency_target_s: f64,
}

impl Default for FusionNodeConfig {
    fn default() -> Self {
        Self {
            map_frame: "map".into(),
            tsdf: TsdfConfig::default(),
            chunk_size_blocks: 4,
            remesh_period_s: 0.3,
            marker_period_s: 1.0,
            marker_max_triangles: 300_000,
            status_period_s: 1.0,
            snapshot_path: String::new(),
            snapshot_period_s: 5.0,
            resume: true,
            mesh_out: String::new(),
            output_dir: ".".into(),
            reintegration: ReintegrationConfig::default(),
            depth_refine: crate::depth::refine::RefineSettings::default(),
            max_blocks: 30_000,
            chunk_latency_target_s: 0.7,
        }
    }
}

impl FusionNodeConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), RosError> {
        let bad = |name: &str, message: String| RosError::Param {
            node: "fusion".into(),
            name: name.into(),
            message,
        };
        self.tsdf
            .validate()
            .map_err(|e| bad("tsdf", e.to_string()))?;
        self.reintegration
            .validate()
            .map_err(|e| bad("reintegration", e.to_string()))?;
        self.depth_refine
            .validate()
            .map_err(|e| bad("depth_refine", e))?;
        ChunkMesher::new(self.chunk_size_blocks)
            .map_err(|e| bad("chunk_size_blocks", e.to_string()))?;
        for (name, v) in [
            ("marker_period_s", self.marker_period_s),
            ("remesh_period_s", self.remesh_period_s),
            ("snapshot_period_s", self.snapshot_period_s),
            ("chunk_latency_target_s", self.chunk_latency_target_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(
                    name,
                    format!("must be a number of seconds >= 0, got {v}"),
                ));
            }
        }
        if !(self.status_period_s.is_finite() && self.status_period_s > 0.0) {
            return Err(bad(
                "status_period_s",
                "must be a positive number of seconds".into(),
            ));
        }
        Ok(())
    }
}

/// A re-mesh runs at most once per this many of its own costs (and at most every
/// `remesh_period_s`): on a core too slow for the map, chunks come later rather than
/// keyframes being dropped.
const REMESH_COST_FACTOR: u32 = 3;

/// A pending re-mesh goes before waiting keyframes once this long has passed since the last
/// (and four times its usual spacing): chunks still come when integration never catches up.
const REMESH_OVERDUE: std::time::Duration = std::time::Duration::from_secs(5);

/// `/edam/status` says "overloaded" when a keyframe waited longer than this for integration.
const KEYFRAME_WAIT_OVERLOAD_MS: f64 = 1000.0;

/// Reads a snapshot's bytes (`parse_snapshot`), naming the file and the parameter in errors.
fn load_snapshot(bytes: &[u8], path: &Path, parallel: bool) -> Result<Snapshot, RosError> {
    parse_snapshot(bytes, parallel).map_err(|e| RosError::Param {
        node: "fusion".into(),
        name: "snapshot_path".into(),
        message: format!("{}: {e}", path.display()),
    })
}

/// A snapshot taken but not yet serialised: the node's header and the frozen map.
pub struct PendingSnapshot {
    prefix: Vec<u8>,
    volume: crate::fusion::FrozenVolume,
}

impl PendingSnapshot {
    /// The snapshot file's bytes (serialised and sealed with the map's checksum).
    pub fn seal(self) -> Vec<u8> {
        self.volume.to_unsealed_bytes(self.prefix).seal()
    }

    /// Writes the snapshot file atomically, serialising the map piece by piece into it: the
    /// same bytes as [`Self::seal`] without a copy of the whole map in memory.
    pub fn write_to(&self, path: &Path) -> Result<(), RosError> {
        crate::io::write_atomic_with(path, |out| self.volume.write_sealed(&self.prefix, out))
            .map_err(RosError::from)
    }
}

/// The map and its bookkeeping, without DDS.
pub struct FusionCore {
    config: FusionNodeConfig,
    volume: TsdfVolume,
    mesher: ChunkMesher,
    /// Epoch of the fused keyframes (`None` until the first).
    pub map_epoch: Option<u32>,
    /// Keyframes fused.
    pub keyframes: u64,
    /// Keyframes that never arrived (gaps in the ids).
    pub keyframes_missed: u64,
    last_keyframe_id: Option<u32>,
    chunks: std::collections::BTreeMap<crate::fusion::ChunkId, MeshChunk>,
    dirty_since_snapshot: bool,
    changed_since_marker: bool,
    pending_deletions: Vec<MeshChunk>,
    /// The fused keyframes, for re-integration at corrected poses.
    store: KeyframeStore,
    /// Keyframes whose depth was corrected against the map (`depth_refine`).
    pub keyframes_refined: u64,
    /// The last correction applied.
    pub last_depth_correction: Option<crate::depth::refine::DepthCorrection>,
}

/// What a keyframe did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyframeOutcome {
    /// Fused into the current map.
    Fused,
    /// Started a new map (a new epoch); the old map was handed back first.
    NewMap {
        /// The previous epoch.
        previous: Option<u32>,
    },
    /// Older than the last fused keyframe of the epoch (a duplicate): ignored.
    Duplicate,
}

impl FusionCore {
    /// An empty map.
    pub fn new(config: FusionNodeConfig) -> Result<Self, RosError> {
        let volume = TsdfVolume::new(config.tsdf)?;
        let mesher = ChunkMesher::new(config.chunk_size_blocks)?;
        let store = KeyframeStore::new(config.reintegration)?;
        Ok(Self {
            store,
            config,
            volume,
            mesher,
            map_epoch: None,
            keyframes: 0,
            keyframes_missed: 0,
            last_keyframe_id: None,
            chunks: Default::default(),
            dirty_since_snapshot: false,
            changed_since_marker: false,
            pending_deletions: Vec::new(),
            keyframes_refined: 0,
            last_depth_correction: None,
        })
    }

    /// Continues from a snapshot.
    pub fn restore(&mut self, s: Snapshot) {
        // The snapshot has the volume, not the keyframes: what it holds can no longer follow
        // pose corrections.
        self.store.clear();
        self.volume = s.volume;
        self.mesher.reset();
        self.chunks.clear();
        self.map_epoch = s.map_epoch;
        self.keyframes = s.keyframes;
        self.last_keyframe_id = s.last_keyframe_id;
        self.changed_since_marker = true;
    }

    /// The current map, frozen for a snapshot: [`PendingSnapshot::seal`] gives its bytes,
    /// off the fusion loop (freezing copies nothing; see [`TsdfVolume::freeze`]).
    pub fn snapshot(&self) -> PendingSnapshot {
        let out = snapshot_header(self.map_epoch, self.keyframes, self.last_keyframe_id);
        let mut volume = self.volume.freeze();
        // The writer runs beside the tracking: one thread, not rayon's pool.
        volume.set_parallel(false);
        PendingSnapshot {
            prefix: out,
            volume,
        }
    }

    /// Fuses one keyframe.
    pub fn keyframe(
        &mut self,
        map_epoch: u32,
        keyframe_id: u32,
        world_from_camera: &Pose,
        frame: &RgbdFrame,
    ) -> Result<KeyframeOutcome, RosError> {
        let mut outcome = KeyframeOutcome::Fused;
        if self.map_epoch != Some(map_epoch) {
            if self.map_epoch.is_some() && self.volume.block_count() > 0 {
                outcome = KeyframeOutcome::NewMap {
                    previous: self.map_epoch,
                };
            }
            self.start_map(map_epoch)?;
        } else if let Some(last) = self.last_keyframe_id {
            if keyframe_id <= last {
                return Ok(KeyframeOutcome::Duplicate);
            }
            self.keyframes_missed += u64::from(keyframe_id - last - 1);
        }
        let refined = self.refine_depth(frame, world_from_camera);
        self.store.fuse(
            &mut self.volume,
            keyframe_id,
            &frame.camera,
            world_from_camera,
            refined.as_ref().unwrap_or(&frame.depth_m),
            Some(&frame.color),
        )?;
        self.last_keyframe_id = Some(keyframe_id);
        self.keyframes += 1;
        self.bound_map();
        self.dirty_since_snapshot = true;
        self.changed_since_marker = true;
        Ok(outcome)
    }

    /// Applies `max_blocks` (see [`FusionNodeConfig::max_blocks`]).
    fn bound_map(&mut self) {
        let max = self.config.max_blocks;
        if max > 0 {
            self.volume.evict_least_recent(max, max - max / 10);
        }
    }

    /// The keyframe's depth corrected against the map, when `depth_refine` is on and the
    /// fit is accepted; `None`: fuse the depth as received.
    fn refine_depth(&mut self, frame: &RgbdFrame, world_from_camera: &Pose) -> Option<DepthImage> {
        use crate::depth::refine::{RefineMode, apply, fit_to_reference};
        if self.config.depth_refine.mode == RefineMode::Off || self.volume.block_count() == 0 {
            return None;
        }
        let options = crate::fusion::raycast::RaycastOptions {
            max_depth_m: self.config.tsdf.max_depth_m,
            ..Default::default()
        };
        let map_depth = crate::fusion::raycast::render_depth(
            &self.volume,
            &frame.camera,
            world_from_camera,
            &options,
        );
        let correction =
            fit_to_reference(&frame.depth_m, &map_depth, &self.config.depth_refine).ok()?;
        let mut depth = frame.depth_m.clone();
        apply(&mut depth, &correction);
        self.keyframes_refined += 1;
        self.last_depth_correction = Some(correction);
        Some(depth)
    }

    /// A keyframe received but deliberately not fused (a re-anchor): its id is not a gap, so
    /// it is not counted in `keyframes_missed` (it was, and read as keyframes lost to load).
    pub fn not_fused(&mut self, map_epoch: u32, keyframe_id: u32) {
        if self.map_epoch != Some(map_epoch) {
            return;
        }
        if let Some(last) = self.last_keyframe_id {
            if keyframe_id <= last {
                return;
            }
            self.keyframes_missed += u64::from(keyframe_id - last - 1);
        }
        self.last_keyframe_id = Some(keyframe_id);
    }

    /// New poses of keyframes of map `map_epoch` (from the tracker's keyframe graph): those
    /// that moved beyond the thresholds are queued for re-integration. Updates for another
    /// map are ignored (false).
    pub fn keyframe_poses(&mut self, map_epoch: u32, poses: &[(u32, Pose)]) -> bool {
        if self.map_epoch != Some(map_epoch) {
            return false;
        }
        self.store.update_poses(poses);
        true
    }

    /// Re-integrates queued keyframes as far as the budget accrued up to `now_s` (monotonic
    /// seconds) allows; the changed chunks go out with the next re-mesh.
    pub fn reintegrate(&mut self, now_s: f64) -> ReintegrationStats {
        // One at a time: the node's loop comes back between them for waiting keyframes.
        let s = self.store.step(&mut self.volume, now_s, 1);
        if s.reintegrated > 0 {
            self.bound_map();
            self.dirty_since_snapshot = true;
            self.changed_since_marker = true;
        }
        s
    }

    /// The keyframe store (for its counters).
    pub fn keyframe_store(&self) -> &KeyframeStore {
        &self.store
    }

    /// Bytes of the meshes of the chunks kept for late subscribers and snapshots.
    pub fn chunk_bytes(&self) -> usize {
        self.chunks.values().map(|c| c.mesh.heap_bytes()).sum()
    }

    fn start_map(&mut self, map_epoch: u32) -> Result<(), RosError> {
        self.volume = TsdfVolume::new(self.config.tsdf)?;
        self.store.clear();
        // The old map's chunks go out empty with the next remesh, so viewers drop them.
        self.pending_deletions = self.mesher.clear_published();
        self.chunks.clear();
        self.map_epoch = Some(map_epoch);
        self.last_keyframe_id = None;
        self.keyframes = 0;
        Ok(())
    }

    /// Re-meshes the changed chunks and returns them.
    pub fn remesh(&mut self) -> Vec<MeshChunk> {
        let mut out = std::mem::take(&mut self.pending_deletions);
        out.extend(self.mesher.update(&self.volume));
        for c in &out {
            if c.mesh.triangles.is_empty() {
                self.chunks.remove(&c.id);
            } else {
                self.chunks.insert(c.id, c.clone());
            }
        }
        out
    }

    /// The current chunks (the whole map), by id.
    pub fn chunks(&self) -> impl Iterator<Item = &MeshChunk> {
        self.chunks.values()
    }

    /// The whole mesh from the current chunks.
    pub fn mesh(&self) -> TriangleMesh {
        merge_chunks(self.chunks.values())
    }

    /// The volume.
    pub fn volume(&self) -> &TsdfVolume {
        &self.volume
    }

    #[cfg(test)]
    fn clone_chunk_count(&mut self) -> usize {
        self.mesher.reset();
        self.remesh().len()
    }

    /// Edge of a chunk, metres.
    pub fn chunk_size_m(&self) -> f32 {
        (self.config.tsdf.voxel_size_m * 8.0 * self.config.chunk_size_blocks as f64) as f32
    }
}

fn save_mesh(mesh: &TriangleMesh, path: &Path) -> Result<(), RosError> {
    crate::io::create_parent_folder(path)?;
    crate::io::ply::write_ply(path, mesh)?;
    Ok(())
}

/// The fusion node's counters, declared up front ([`NodeStats::declare`]): each is on
/// `/edam/status` from the first message, and adding to another is a bug (debug builds panic).
pub const COUNTERS: &[&str] = &[
    "keyframes_received",
    "keyframes_fused",
    "keyframes_duplicate",
    "keyframes_missed",
    "keyframes_reanchor_not_fused",
    "keyframes_refused",
    "keyframes_reintegrated",
    "malformed_keyframes",
    "malformed_pose_updates",
    "pose_updates_received",
    "pose_updates_other_map",
    "new_maps",
    "chunks_published",
    "chunks_republished_for_new_subscribers",
    "chunks_unsent_no_subscriber",
    "markers_published",
    "remeshes_overdue",
    "overloaded_periods",
    "snapshots",
    "snapshot_failures",
];

/// Runs the fusion node until SIGINT/SIGTERM.
pub fn run(
    config: FusionNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    config.validate()?;
    tokio_runtime()?.block_on(run_async(config, net, use_sim_time))
}

/// The node's inputs in the order `select!` polls them, each handed to one [`FusionNode`]
/// method: the loop is the node's whole schedule.
async fn run_async(
    config: FusionNodeConfig,
    net: NetworkSettings,
    use_sim_time: bool,
) -> Result<(), RosError> {
    let core = resumed_core(&config)?;
    let options = super::params::node_options(&config, use_sim_time);
    let mut rt = NodeRuntime::start_node("fusion", options, &net, use_sim_time)?;
    let node = &mut rt.node;
    let keyframe_sub = topics::subscription(node, &topics::KEYFRAME)?;
    let poses_sub = topics::subscription(node, &topics::KEYFRAME_POSES)?;
    let out = FusionOutputs::create(node, &config)?;
    let mut n = FusionNode::new(config, rt, out, core);
    n.rt.ready();

    let mut keyframes = std::pin::pin!(keyframe_sub.async_stream());
    let mut pose_updates = std::pin::pin!(poses_sub.async_stream());
    let mut status_tick = interval(n.config.status_period_s);
    // Re-integrations are spent from the budget on this tick, after waiting keyframes.
    let mut reintegrate_tick = interval(0.1);
    // Wakes the loop for a deferred re-mesh when no keyframe arrives to do it.
    let mut remesh_tick = interval(n.config.remesh_period_s.max(0.01));
    let mut service_tick = interval(0.05);
    let period_or_hour = |s: f64| if s > 0.0 { s } else { 3600.0 };
    let mut marker_tick = interval(period_or_hour(n.config.marker_period_s));
    let mut snapshot_tick = interval(period_or_hour(n.config.snapshot_period_s));
    let mut shutdown = std::pin::pin!(shutdown_signal());
    n.stats.update_rates(n.rt.uptime_s());
    loop {
        // Back to the runtime once per message: while input is always ready (a CPU that
        // does not keep up), the loop would never return Pending, the timer driver would
        // never run, and the status, service and other ticks would stop (seen: 10 status
        // messages in 53 s from an overloaded tracker).
        tokio::task::yield_now().await;
        let remesh = n.remesh_schedule();
        tokio::select! {
            // In this order: a keyframe that is waiting goes before a re-mesh, the marker and
            // a snapshot; the timers before it are cheap and fire once per period.
            biased;
            sig = &mut shutdown => {
                tracing::info!("{}: stopping the fusion", sig?);
                break;
            }
            _ = status_tick.tick() => n.status_tick(),
            _ = std::future::ready(()), if remesh == Remesh::Overdue => n.remesh(remesh),
            Some(r) = keyframes.next() => n.keyframe(r),
            Some(r) = pose_updates.next() => n.keyframe_poses(r),
            _ = std::future::ready(()), if remesh == Remesh::Due => n.remesh(remesh),
            _ = reintegrate_tick.tick(), if n.core.keyframe_store().queued() > 0 => n.reintegrate(),
            _ = remesh_tick.tick(), if n.remesh_pending => {}
            _ = service_tick.tick() => n.services(),
            _ = marker_tick.tick(), if n.config.marker_period_s > 0.0 => n.publish_marker(),
            _ = snapshot_tick.tick(), if n.config.snapshot_period_s > 0.0 => n.snapshot_tick(),
        }
    }
    n.finish()
}

/// The core, resumed from the snapshot file when `resume` is set and the file exists.
fn resumed_core(config: &FusionNodeConfig) -> Result<FusionCore, RosError> {
    let mut core = FusionCore::new(config.clone())?;
    let path = Path::new(&config.snapshot_path);
    if config.snapshot_path.is_empty() || !config.resume || !path.exists() {
        return Ok(core);
    }
    let bytes = std::fs::read(path).map_err(|e| {
        RosError::Io(crate::io::IoError::Os {
            path: path.to_path_buf(),
            action: "cannot read",
            source: e,
        })
    })?;
    let s = load_snapshot(&bytes, path, config.tsdf.parallel)?;
    tracing::info!(
        "resuming from snapshot {}: {} blocks, {} keyframes, map epoch {:?}",
        path.display(),
        s.volume.block_count(),
        s.keyframes,
        s.map_epoch
    );
    core.restore(s);
    Ok(core)
}

/// Whether a re-mesh may run now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Remesh {
    /// Nothing to re-mesh, or too soon after the last.
    NotYet,
    /// When no keyframe waits.
    Due,
    /// Before waiting keyframes: a backlog that never clears would otherwise keep the map
    /// unpublished.
    Overdue,
}

/// When the next re-mesh may run. Background work waits for the keyframes: a re-mesh only
/// when none is queued, and at most one REMESH_COST_FACTOR-th of the time (a re-mesh of a
/// large map on a loaded core took 330 ms, and every 0.5 s it left integration 1/3 of the
/// node's time: the keyframe queue, keep last 64, overflowed and keyframes were never
/// fused). A backlog that never clears (integration alone is more than the CPU gives)
/// would keep the map unpublished: past REMESH_OVERDUE the re-mesh goes first. A keyframe's
/// chunks are owed within `chunk_latency_target_s`: once the oldest keyframe not yet meshed
/// is that old (`owed`), re-meshes may come one cost apart (half the node's time) instead of
/// REMESH_COST_FACTOR costs apart.
fn remesh_schedule(
    pending: bool,
    since_remesh: Option<Duration>,
    last_cost: Duration,
    period: Duration,
    owed: bool,
) -> Remesh {
    let spacing = last_cost * if owed { 1 } else { REMESH_COST_FACTOR };
    if !pending || since_remesh.is_some_and(|d| d < period.max(spacing)) {
        return Remesh::NotYet;
    }
    let overdue =
        since_remesh.is_some_and(|d| d >= REMESH_OVERDUE.max(last_cost * (4 * REMESH_COST_FACTOR)));
    if overdue {
        Remesh::Overdue
    } else {
        Remesh::Due
    }
}

/// The fusion node's publishers and its service.
struct FusionOutputs {
    chunk: Output<msgs::MeshChunk>,
    marker: Output<msgs::Marker>,
    status: StatusOutput,
    save: ros2_client::Server<msgs::SaveMapRequest, msgs::SaveMapResponse>,
}

impl FusionOutputs {
    fn create(node: &mut ros2_client::Node, config: &FusionNodeConfig) -> Result<Self, RosError> {
        Ok(Self {
            chunk: Output::create(node, topics::MAP_CHUNK)?,
            marker: Output::create(node, topics::MESH_MARKER)?,
            status: StatusOutput::create(node, &config.map_frame)?,
            save: topics::server(node, "save_map", "SaveMap")?,
        })
    }
}

/// Everything the fusion node keeps between messages: the pure [`FusionCore`], the node's
/// statistics and outputs, and the scheduling of re-meshes, re-integrations and snapshots.
/// Each method is one input's handling.
struct FusionNode {
    config: FusionNodeConfig,
    rt: NodeRuntime,
    out: FusionOutputs,
    core: FusionCore,
    stats: NodeStats,
    snapshot_path: Option<PathBuf>,
    remesh_period: Duration,
    /// A restored map is published at once, for viewers that start with the node.
    remesh_pending: bool,
    last_remesh: Option<Instant>,
    last_remesh_cost: Duration,
    /// The source stamp of the oldest keyframe fused since the last re-mesh.
    pending_latency_from: Option<ros2_client::ROSTime>,
    /// When the first re-integration since the last re-mesh started.
    reintegrated_at: Option<Instant>,
    /// The longest a keyframe waited for integration in this status period (ms): over
    /// KEYFRAME_WAIT_OVERLOAD_MS the node is behind and says so.
    period_max_wait_ms: f64,
    chunk_subscribers: usize,
    snapshot_writer: Option<std::thread::JoinHandle<Result<f64, RosError>>>,
    /// A big map costs a second or more per snapshot (copy plus write): snapshots then come
    /// at most every 20 costs, so they never take more than ~5 % of the node's time.
    snapshot_due: Option<(Instant, f64)>,
    /// Mesh bytes of the newest chunk messages sent, as many as the writer's history holds.
    chunks_sent_bytes: std::collections::VecDeque<usize>,
}

impl FusionNode {
    fn new(
        config: FusionNodeConfig,
        rt: NodeRuntime,
        out: FusionOutputs,
        core: FusionCore,
    ) -> Self {
        let mut stats = NodeStats::new("fusion");
        stats.declare(COUNTERS);
        stats.status(LEVEL_OK, "waiting for keyframes");
        let snapshot_path =
            (!config.snapshot_path.is_empty()).then(|| PathBuf::from(&config.snapshot_path));
        Self {
            remesh_period: super::runtime::duration_s(config.remesh_period_s),
            remesh_pending: core.volume().block_count() > 0,
            config,
            rt,
            out,
            core,
            stats,
            snapshot_path,
            last_remesh: None,
            last_remesh_cost: Duration::ZERO,
            pending_latency_from: None,
            reintegrated_at: None,
            period_max_wait_ms: 0.0,
            chunk_subscribers: 0,
            snapshot_writer: None,
            snapshot_due: None,
            chunks_sent_bytes: Default::default(),
        }
    }

    fn remesh_schedule(&self) -> Remesh {
        let owed = self.pending_latency_from.is_some_and(|t| {
            wall_ms_since(t) * 1e-3 + self.last_remesh_cost.as_secs_f64()
                >= self.config.chunk_latency_target_s
        });
        remesh_schedule(
            self.remesh_pending,
            self.last_remesh.map(|t| t.elapsed()),
            self.last_remesh_cost,
            self.remesh_period,
            owed,
        )
    }

    fn status_tick(&mut self) {
        let (core, stats) = (&self.core, &mut self.stats);
        stats.update_rates(self.rt.uptime_s());
        let volume = core.volume();
        stats.set("blocks", volume.block_count());
        stats.set("memory_bytes", volume.memory_bytes());
        stats.set("blocks_freed_empty", volume.blocks_freed());
        stats.set("blocks_evicted", volume.blocks_evicted());
        let store = core.keyframe_store();
        stats.set("keyframes_kept", store.len());
        stats.set("keyframes_kept_bytes", store.memory_bytes());
        stats.set("reintegration_queue", store.queued());
        // Where a soak's memory goes besides the volume and the store: the chunks kept here,
        // and what the chunk writer's history (keep last 256) can hold at most.
        stats.set("chunks_kept_bytes", core.chunk_bytes());
        stats.set(
            "chunks_sent_newest_bytes",
            self.chunks_sent_bytes.iter().sum::<usize>(),
        );
        let t = store.totals();
        stats.set("pose_updates_applied", t.pose_updates);
        stats.set("pose_updates_unknown", t.pose_updates_unknown);
        stats.set(
            "pose_updates_below_threshold",
            t.pose_updates_below_threshold,
        );
        let epoch = core.map_epoch.map_or("none".to_string(), |e| e.to_string());
        stats.set("map_epoch", epoch);
        let missed = core.keyframes_missed;
        stats.add(
            "keyframes_missed",
            missed.saturating_sub(stats.count("keyframes_missed")),
        );
        let refused = stats.count("malformed_keyframes") + stats.count("keyframes_refused");
        let mut level = if refused > 0 { LEVEL_WARN } else { LEVEL_OK };
        let mut message = format!(
            "{} keyframes fused, {} blocks",
            core.keyframes,
            volume.block_count()
        );
        let overloaded = self.period_max_wait_ms > KEYFRAME_WAIT_OVERLOAD_MS;
        stats.set("overloaded", overloaded);
        if overloaded {
            stats.add("overloaded_periods", 1);
            level = LEVEL_WARN;
            let every_s = (self.remesh_period)
                .max(self.last_remesh_cost * REMESH_COST_FACTOR)
                .as_secs_f64();
            message.push_str(&format!(
                "; overloaded: a keyframe waited {:.0} ms for integration (re-meshing every {every_s:.1} s)",
                self.period_max_wait_ms
            ));
        }
        self.period_max_wait_ms = 0.0;
        stats.status(level, message);
        self.out.status.publish(&self.rt, &self.stats);
    }

    fn remesh(&mut self, why: Remesh) {
        if why == Remesh::Overdue {
            self.stats.add("remeshes_overdue", 1);
        }
        self.remesh_pending = false;
        let start = Instant::now();
        self.remesh_and_publish();
        self.last_remesh_cost = start.elapsed();
        self.last_remesh = Some(Instant::now());
        if why == Remesh::Due
            && let Some(t) = self.reintegrated_at.take()
        {
            self.stats
                .latency("reintegration_to_chunk", t.elapsed().as_secs_f64() * 1e3);
        }
    }

    /// Re-meshes the changed blocks and publishes their chunks.
    fn remesh_and_publish(&mut self) {
        let latency_from = self.pending_latency_from.take();
        let start = Instant::now();
        let chunks = self.core.remesh();
        self.stats
            .latency("remesh", start.elapsed().as_secs_f64() * 1e3);
        if !self.out.chunk.listened(&self.rt.node) {
            // Nobody listens: a viewer that joins later gets the whole map then.
            self.stats
                .add("chunks_unsent_no_subscriber", chunks.len() as u64);
            return;
        }
        let header = self.rt.header(&self.config.map_frame);
        let n = publish_chunks(
            &self.out.chunk,
            header,
            self.core.chunk_size_m(),
            &chunks,
            &mut self.chunks_sent_bytes,
        );
        self.stats.add("chunks_published", n);
        if let Some(t) = latency_from {
            self.stats.latency("keyframe_to_chunk", wall_ms_since(t));
        }
    }

    fn keyframe(&mut self, r: ReadResult<(msgs::Keyframe, MessageInfo)>) {
        let topic = topics::KEYFRAME.name;
        let Some((kf, info)) = accept(&mut self.stats, "malformed_keyframes", topic, r) else {
            return;
        };
        let stats = &mut self.stats;
        stats.add("keyframes_received", 1);
        if let Some(t) = info.source_timestamp() {
            let waited = wall_ms_since(t);
            stats.latency("keyframe_wait", waited);
            self.period_max_wait_ms = self.period_max_wait_ms.max(waited);
        }
        let decoded =
            RgbdFrame::try_from(&kf.frame).and_then(|f| Pose::try_from(&kf.pose).map(|p| (f, p)));
        let (frame, pose) = match decoded {
            Ok(d) => d,
            Err(e) => {
                let what = "malformed /edam/keyframe dropped";
                return stats.error("malformed_keyframes", what, &e);
            }
        };
        if kf.status == msgs::Keyframe::STATUS_REANCHORED {
            // The tracker lost this frame: its pose is a guess that anchors tracking, not a
            // measurement to fuse.
            stats.add("keyframes_reanchor_not_fused", 1);
            self.core.not_fused(kf.map_epoch, kf.keyframe_id);
            return;
        }
        let start = Instant::now();
        let outcome = match self
            .core
            .keyframe(kf.map_epoch, kf.keyframe_id, &pose, &frame)
        {
            Ok(o) => o,
            Err(e) => return stats.error("keyframes_refused", "keyframe refused", &e),
        };
        stats.latency("integrate", start.elapsed().as_secs_f64() * 1e3);
        match outcome {
            KeyframeOutcome::Duplicate => return stats.add("keyframes_duplicate", 1),
            KeyframeOutcome::NewMap { previous } => {
                stats.add("new_maps", 1);
                tracing::warn!(
                    "keyframe of map epoch {} (was {previous:?}): the tracker was reset or restarted; starting a new map",
                    kf.map_epoch
                );
            }
            KeyframeOutcome::Fused => {}
        }
        stats.add("keyframes_fused", 1);
        if self.config.depth_refine.mode != crate::depth::refine::RefineMode::Off {
            stats.set("keyframes_depth_refined", self.core.keyframes_refined);
        }
        self.remesh_pending = true;
        if self.pending_latency_from.is_none() {
            self.pending_latency_from = info.source_timestamp();
        }
    }

    fn keyframe_poses(&mut self, r: ReadResult<(msgs::KeyframePoses, MessageInfo)>) {
        let topic = topics::KEYFRAME_POSES.name;
        let Some((m, _)) = accept(&mut self.stats, "malformed_pose_updates", topic, r) else {
            return;
        };
        self.stats.add("pose_updates_received", 1);
        let poses: Result<Vec<(u32, Pose)>, _> = m
            .poses
            .iter()
            .map(|p| Pose::try_from(&p.pose).map(|pose| (p.keyframe_id, pose)))
            .collect();
        match poses {
            Ok(poses) => {
                if !self.core.keyframe_poses(m.map_epoch, &poses) {
                    self.stats.add("pose_updates_other_map", 1);
                }
            }
            Err(e) => self.stats.error(
                "malformed_pose_updates",
                "malformed /edam/keyframe_poses dropped",
                &e,
            ),
        }
    }

    fn reintegrate(&mut self) {
        let start = Instant::now();
        let s = self.core.reintegrate(self.rt.uptime_s());
        if s.reintegrated > 0 {
            let ms = start.elapsed().as_secs_f64() * 1e3 / s.reintegrated as f64;
            self.stats.latency("reintegrate", ms);
            self.stats
                .add("keyframes_reintegrated", s.reintegrated as u64);
            self.remesh_pending = true;
            self.reintegrated_at.get_or_insert(start);
        }
        self.stats.set("reintegration_queue", s.queued);
    }

    /// A viewer that joins gets the whole current map, not only the chunk messages still in
    /// the writer's history (keep last 256); `/edam/save_map` requests are answered.
    fn services(&mut self) {
        let subscribers = self.out.chunk.subscription_count(&self.rt.node);
        if subscribers > self.chunk_subscribers {
            let header = self.rt.header(&self.config.map_frame);
            let n = publish_chunks(
                &self.out.chunk,
                header,
                self.core.chunk_size_m(),
                self.core.chunks(),
                &mut self.chunks_sent_bytes,
            );
            self.stats.add("chunks_published", n);
            self.stats.add("chunks_republished_for_new_subscribers", n);
        }
        self.chunk_subscribers = subscribers;
        while let Ok(Some((id, req))) = self.out.save.receive_request() {
            let resp = save_map(&mut self.core, &self.config, &req);
            tracing::info!("save_map: {}", resp.message);
            if let Err(e) = self.out.save.send_response(id, resp) {
                tracing::warn!("cannot answer /edam/save_map: {e:?}");
            }
        }
    }

    fn publish_marker(&mut self) {
        // Built only for a listener (see topics::has_subscribers); the flag stays set, so a
        // viewer that starts later gets the mesh at the next tick.
        if self.core.changed_since_marker && self.out.marker.listened(&self.rt.node) {
            self.core.changed_since_marker = false;
            let header = self.rt.header(&self.config.map_frame);
            let max_triangles = self.config.marker_max_triangles;
            let m = msgs::convert::marker_message(&self.core.mesh(), header, max_triangles);
            if self.out.marker.send(m) {
                self.stats.add("markers_published", 1);
            }
        }
    }

    /// The bytes are taken here (a copy of the volume); the file is written on a thread,
    /// which at 640x480 and 1 mm voxels (140 MB) took over a second of the loop. One write at
    /// a time: a tick that finds the last one running waits for the next.
    fn snapshot_tick(&mut self) {
        if self
            .snapshot_writer
            .as_ref()
            .is_some_and(|h| h.is_finished())
            && let Some(h) = self.snapshot_writer.take()
            && !snapshot_finished(h, &mut self.stats)
        {
            self.core.dirty_since_snapshot = true; // retried now
        }
        let period_s = self.config.snapshot_period_s;
        let due = self.snapshot_due.is_none_or(|(t, cost_s)| {
            t.elapsed().as_secs_f64() >= (20.0 * cost_s).max(period_s) - 0.01
        });
        let Some(p) = &self.snapshot_path else {
            return;
        };
        if !self.core.dirty_since_snapshot || self.snapshot_writer.is_some() || !due {
            return;
        }
        let start = Instant::now();
        let bytes = self.core.snapshot();
        self.core.dirty_since_snapshot = false;
        let copy_ms = start.elapsed().as_secs_f64() * 1e3;
        self.stats.latency("snapshot_copy", copy_ms);
        // The write's cost is counted as the last one's (it runs on its thread).
        let write_ms = self
            .stats
            .latency_quantile("snapshot_write", 0.5)
            .unwrap_or(0.0);
        self.snapshot_due = Some((start, (copy_ms + write_ms) * 1e-3));
        let path = p.clone();
        self.snapshot_writer = Some(std::thread::spawn(move || {
            let start = Instant::now();
            bytes
                .write_to(&path)
                .map(|()| start.elapsed().as_secs_f64() * 1e3)
        }));
    }

    /// Keyframes fused since the last re-mesh still reach the viewers; the snapshot and the
    /// mesh file are written; the last status is sent.
    fn finish(mut self) -> Result<(), RosError> {
        if self.remesh_pending {
            self.remesh_and_publish();
        }
        if let Some(h) = self.snapshot_writer.take() {
            snapshot_finished(h, &mut self.stats);
        }
        let core = &mut self.core;
        if core.keyframes > 0 || core.volume().block_count() > 0 {
            if let Some(p) = &self.snapshot_path {
                core.snapshot().write_to(p)?;
                tracing::info!("snapshot written to {}", p.display());
            }
            if !self.config.mesh_out.is_empty() {
                core.remesh();
                let mesh = core.mesh();
                save_mesh(&mesh, Path::new(&self.config.mesh_out))?;
                tracing::info!(
                    "mesh ({} triangles) written to {}",
                    mesh.triangles.len(),
                    self.config.mesh_out
                );
            }
        }
        self.out.status.stopped(&self.rt, &mut self.stats);
        Ok(())
    }
}

/// Publishes `chunks` with one header; returns how many went out (failures are logged).
fn publish_chunks<'a>(
    out: &Output<msgs::MeshChunk>,
    header: Header,
    chunk_size_m: f32,
    chunks: impl IntoIterator<Item = &'a MeshChunk>,
    sent_bytes: &mut std::collections::VecDeque<usize>,
) -> u64 {
    chunks
        .into_iter()
        .filter(|c| {
            let sent = out.send(msgs::convert::chunk_message(
                c,
                header.clone(),
                chunk_size_m,
            ));
            if sent {
                if sent_bytes.len() == topics::MAP_CHUNK_DEPTH {
                    sent_bytes.pop_front();
                }
                sent_bytes.push_back(c.mesh.heap_bytes());
            }
            sent
        })
        .count() as u64
}

/// Collects a snapshot thread's result into the stats; false when it failed.
fn snapshot_finished(
    h: std::thread::JoinHandle<Result<f64, RosError>>,
    stats: &mut NodeStats,
) -> bool {
    match h.join() {
        Ok(Ok(ms)) => {
            stats.add("snapshots", 1);
            stats.latency("snapshot_write", ms);
            true
        }
        Ok(Err(e)) => {
            stats.add("snapshot_failures", 1);
            tracing::warn!("snapshot failed: {e}");
            false
        }
        Err(_) => {
            stats.add("snapshot_failures", 1);
            tracing::warn!("snapshot thread panicked");
            false
        }
    }
}

fn save_map(
    core: &mut FusionCore,
    config: &FusionNodeConfig,
    req: &msgs::SaveMapRequest,
) -> msgs::SaveMapResponse {
    let dir = if req.path.is_empty() {
        PathBuf::from(&config.output_dir)
    } else {
        PathBuf::from(&req.path)
    };
    core.remesh();
    let mesh = core.mesh();
    let mesh_path = dir.join("mesh.ply");
    let mut files = Vec::new();
    let mut result = save_mesh(&mesh, &mesh_path);
    if result.is_ok() {
        files.push(mesh_path.display().to_string());
        if req.include_volume {
            let p = dir.join("map.edamsnap");
            result = core.snapshot().write_to(&p);
            if result.is_ok() {
                files.push(p.display().to_string());
            }
        }
    }
    match result {
        Ok(()) => msgs::SaveMapResponse {
            success: true,
            message: format!(
                "{} triangles saved to {}",
                mesh.triangles.len(),
                dir.display()
            ),
            files,
        },
        Err(e) => msgs::SaveMapResponse {
            success: false,
            message: e.to_string(),
            files,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remeshes_wait_for_their_spacing_then_for_keyframes_then_go_first() {
        let ms = Duration::from_millis;
        let period = ms(500);
        // Nothing to re-mesh, or never re-meshed yet.
        assert_eq!(
            remesh_schedule(false, None, ms(0), period, false),
            Remesh::NotYet
        );
        assert_eq!(
            remesh_schedule(true, None, ms(0), period, false),
            Remesh::Due
        );
        // A cheap re-mesh waits for the period; a costly one for REMESH_COST_FACTOR costs.
        assert_eq!(
            remesh_schedule(true, Some(ms(400)), ms(10), period, false),
            Remesh::NotYet
        );
        assert_eq!(
            remesh_schedule(true, Some(ms(600)), ms(10), period, false),
            Remesh::Due
        );
        assert_eq!(
            remesh_schedule(true, Some(ms(800)), ms(300), period, false),
            Remesh::NotYet
        );
        assert_eq!(
            remesh_schedule(true, Some(ms(900)), ms(300), period, false),
            Remesh::Due
        );
        // Owed chunks: one cost apart is enough.
        assert_eq!(
            remesh_schedule(true, Some(ms(600)), ms(300), period, true),
            Remesh::Due
        );
        // Overdue: ahead of waiting keyframes, after REMESH_OVERDUE or 12 costs.
        assert_eq!(
            remesh_schedule(true, Some(ms(5000)), ms(10), period, false),
            Remesh::Overdue
        );
        assert_eq!(
            remesh_schedule(true, Some(ms(5000)), ms(1000), period, false),
            Remesh::Due
        );
        assert_eq!(
            remesh_schedule(true, Some(ms(12000)), ms(1000), period, false),
            Remesh::Overdue
        );
    }
    use crate::fusion::test_scene::{plane_depth, test_camera};
    use crate::image::Rgb8Image;

    fn frame() -> RgbdFrame {
        let camera = test_camera();
        RgbdFrame {
            timestamp_s: 0.0,
            color: Rgb8Image::new(camera.width, camera.height, [90, 60, 50]),
            depth_m: plane_depth(&camera, 0.05),
            camera,
        }
    }

    fn config() -> FusionNodeConfig {
        FusionNodeConfig {
            tsdf: TsdfConfig {
                parallel: false,
                ..TsdfConfig::default()
            },
            ..FusionNodeConfig::default()
        }
    }

    #[test]
    fn keyframes_epochs_gaps_and_duplicates() {
        let mut core = FusionCore::new(config()).unwrap();
        let f = frame();
        let id = Pose::identity();
        assert_eq!(
            core.keyframe(7, 0, &id, &f).unwrap(),
            KeyframeOutcome::Fused
        );
        assert_eq!(
            core.keyframe(7, 3, &id, &f).unwrap(),
            KeyframeOutcome::Fused
        );
        assert_eq!(core.keyframes_missed, 2);
        assert_eq!(
            core.keyframe(7, 3, &id, &f).unwrap(),
            KeyframeOutcome::Duplicate
        );
        // A re-anchor that is received but not fused is no gap.
        core.not_fused(7, 4);
        assert_eq!(
            core.keyframe(7, 5, &id, &f).unwrap(),
            KeyframeOutcome::Fused
        );
        assert_eq!(core.keyframes_missed, 2);
        let chunks = core.remesh();
        assert!(!chunks.is_empty() && core.mesh().triangles.len() > 10);
        // A new epoch starts a new map; the old chunks come back empty so viewers drop them.
        assert_eq!(
            core.keyframe(8, 0, &Pose::translation(0.0, 0.0, 1.0), &f)
                .unwrap(),
            KeyframeOutcome::NewMap { previous: Some(7) }
        );
        let again = core.remesh();
        assert!(again.iter().any(|c| c.mesh.triangles.is_empty()));
        assert_eq!(core.keyframes, 1);
    }

    #[test]
    fn depth_refine_pulls_a_misscaled_keyframe_to_the_map() {
        let mut config = config();
        config.depth_refine.mode = crate::depth::refine::RefineMode::Scale;
        let mut core = FusionCore::new(config).unwrap();
        let id = Pose::identity();
        let f = frame();
        // Two keyframes build the map of the wall at 50 mm (the ray cast counts voxels seen
        // at least twice, so neither of them is refined).
        core.keyframe(0, 0, &id, &f).unwrap();
        core.keyframe(0, 1, &id, &f).unwrap();
        // The network's depth of the third came out 8 % too far.
        let mut far = frame();
        far.depth_m = far.depth_m.map(|z| z * 1.08);
        core.keyframe(0, 2, &id, &far).unwrap();
        assert_eq!(core.keyframes_refined, 1);
        let c = core.last_depth_correction.expect("a correction");
        assert!((c.scale * 1.08 - 1.0).abs() < 0.01, "{c:?}");
    }

    #[test]
    fn a_snapshot_written_piece_by_piece_is_the_sealed_bytes() {
        let mut core = FusionCore::new(config()).unwrap();
        core.keyframe(3, 5, &Pose::identity(), &frame()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/map.edamsnap");
        core.snapshot().write_to(&p).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), core.snapshot().seal());
        assert!(!p.with_extension("tmp").exists());
    }

    #[test]
    fn snapshot_round_trip_and_refusals() {
        let mut core = FusionCore::new(config()).unwrap();
        core.keyframe(3, 5, &Pose::identity(), &frame()).unwrap();
        let bytes = core.snapshot().seal();
        let p = Path::new("snap.edamsnap");
        let s = load_snapshot(&bytes, p, false).unwrap();
        assert_eq!(
            (s.map_epoch, s.keyframes, s.last_keyframe_id),
            (Some(3), 1, Some(5))
        );
        assert_eq!(s.volume.block_count(), core.volume().block_count());
        let mut resumed = FusionCore::new(config()).unwrap();
        resumed.restore(s);
        // The restored map is meshed whole and continues the id sequence.
        assert_eq!(resumed.remesh().len(), core.clone_chunk_count());
        assert_eq!(
            resumed.keyframe(3, 5, &Pose::identity(), &frame()).unwrap(),
            KeyframeOutcome::Duplicate
        );
        let e = load_snapshot(&bytes[..bytes.len() - 3], p, false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("snap.edamsnap") && e.contains("truncated"),
            "{e}"
        );
        let mut other = bytes.clone();
        other[8] = 9;
        let e = load_snapshot(&other, p, false).unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");
        assert!(load_snapshot(b"hello", p, false).is_err());
    }
}
