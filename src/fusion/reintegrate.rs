//! The map follows corrected keyframe poses: each fused keyframe's depth and colour are kept
//! (compactly) with the pose they were fused at, and when the tracker's keyframe graph moves a
//! keyframe by more than a threshold, the keyframe is taken out of the volume at its old pose
//! ([`TsdfVolume::deintegrate`]) and fused again at the new one, as BundleFusion does.
//!
//! The cost is bounded: re-integrations (one de-integration plus one integration each) are
//! spent from a budget of [`ReintegrationConfig::reintegrations_per_s`], largest pose change
//! first, so a burst of corrections (a loop closure moving many keyframes) is spread over the
//! next seconds, and the keyframes that moved most are fixed first. Time is an argument
//! (`now_s`, any monotonic clock), so the logic is pure and testable.
//!
//! Depth is kept as 16-bit integers with a per-keyframe step (the largest valid depth over
//! 65534, so about 5 um at 0.3 m) and the keyframe is fused from that quantised copy in the
//! first place, so the de-integration subtracts exactly what was added. At 640x480 a keyframe
//! costs 0.6 MB of depth and 0.9 MB of colour; [`ReintegrationConfig::max_keyframes`] bounds
//! the store (the oldest go first: the graph moves recent keyframes most).

use std::collections::{BTreeMap, VecDeque};

use nalgebra::Vector3;

use super::{FusionError, TsdfVolume};
use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Rgb8Image};

/// Settings of the re-integration (`fusion.reintegration` in the params file).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReintegrationConfig {
    /// Keep keyframes and follow pose updates (default true).
    pub enabled: bool,
    /// Budget: at most this many re-integrations per second on average (default 4; each
    /// costs about two integrations). Unspent budget accumulates up to one second's worth.
    pub reintegrations_per_s: f64,
    /// A keyframe is re-integrated when its pose moved at least this far from the pose it
    /// was fused at, metres (default 0.0005, half a default voxel) ...
    pub min_translation_m: f64,
    /// ... or rotated at least this much, radians (default 0.002: 0.6 mm at 0.3 m).
    pub min_rotation_rad: f64,
    /// Keyframes kept for re-integration (default 150; the oldest are dropped first and can
    /// no longer follow corrections).
    pub max_keyframes: usize,
}

impl Default for ReintegrationConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            reintegrations_per_s: 4.0,
            min_translation_m: 0.0005,
            min_rotation_rad: 0.002,
            max_keyframes: 150,
        }
    }
}

impl ReintegrationConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), FusionError> {
        let bad = |name: &'static str, value: f64, expected: &'static str| {
            Err(FusionError::InvalidConfig {
                name,
                value,
                expected,
            })
        };
        if !(self.reintegrations_per_s.is_finite() && self.reintegrations_per_s >= 0.0) {
            return bad(
                "reintegration.reintegrations_per_s",
                self.reintegrations_per_s,
                "a rate >= 0",
            );
        }
        if !(self.min_translation_m.is_finite() && self.min_translation_m >= 0.0) {
            return bad(
                "reintegration.min_translation_m",
                self.min_translation_m,
                "a distance >= 0",
            );
        }
        if !(self.min_rotation_rad.is_finite() && self.min_rotation_rad >= 0.0) {
            return bad(
                "reintegration.min_rotation_rad",
                self.min_rotation_rad,
                "an angle >= 0",
            );
        }
        Ok(())
    }
}

/// A keyframe's depth as 16-bit steps (0 = invalid) and its colour.
#[derive(Debug, Clone)]
struct CompactFrame {
    camera: PinholeCamera,
    depth_steps: Vec<u16>,
    step_m: f32,
    color: Option<Rgb8Image>,
}

impl CompactFrame {
    fn new(camera: PinholeCamera, depth_m: &DepthImage, color: Option<&Rgb8Image>) -> Self {
        let max = depth_m
            .data()
            .iter()
            .copied()
            .filter(|d| d.is_finite() && *d > 0.0)
            .fold(0.0f32, f32::max);
        let step_m = if max > 0.0 { max / 65534.0 } else { 1.0 };
        let depth_steps = depth_m
            .data()
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    ((d / step_m).round() as u32).clamp(1, 65535) as u16
                } else {
                    0
                }
            })
            .collect();
        Self {
            camera,
            depth_steps,
            step_m,
            color: color.cloned(),
        }
    }

    fn depth(&self) -> DepthImage {
        let data = self
            .depth_steps
            .iter()
            .map(|&q| {
                if q == 0 {
                    f32::NAN
                } else {
                    q as f32 * self.step_m
                }
            })
            .collect();
        DepthImage::from_vec(self.camera.width, self.camera.height, data)
            .unwrap_or_else(|_| DepthImage::new(self.camera.width, self.camera.height, f32::NAN))
    }

    fn bytes(&self) -> usize {
        self.depth_steps.len() * 2 + self.color.as_ref().map_or(0, |c| c.data().len() * 3)
    }
}

#[derive(Debug, Clone)]
struct Kept {
    frame: CompactFrame,
    /// The pose the keyframe is in the volume at.
    fused_at: Pose,
    /// The newest pose the tracker gave it.
    target: Pose,
}

/// What one call of [`KeyframeStore::step`] did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReintegrationStats {
    /// Keyframes re-integrated.
    pub reintegrated: usize,
    /// Keyframes still waiting for budget.
    pub queued: usize,
}

/// Totals over the map.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReintegrationTotals {
    /// Pose updates received (keyframe, pose) pairs.
    pub pose_updates: u64,
    /// Of which for keyframes that are not kept (dropped from the store, not fused, or not
    /// arrived yet: those are remembered and applied when the keyframe comes).
    pub pose_updates_unknown: u64,
    /// Of which below the thresholds.
    pub pose_updates_below_threshold: u64,
    /// Re-integrations done.
    pub reintegrated: u64,
    /// Re-integrations that failed (the keyframe is dropped from the store).
    pub failed: u64,
}

/// The fused keyframes and the re-integration queue of one map.
#[derive(Debug, Clone)]
pub struct KeyframeStore {
    config: ReintegrationConfig,
    kept: BTreeMap<u32, Kept>,
    /// Ids in the order they were fused (for dropping the oldest).
    order: VecDeque<u32>,
    /// Poses received for keyframes not fused yet (pose updates can overtake a keyframe).
    early: BTreeMap<u32, Pose>,
    /// Keyframes waiting to be re-integrated.
    queued: std::collections::BTreeSet<u32>,
    budget: f64,
    last_step_s: Option<f64>,
    totals: ReintegrationTotals,
    /// Keyframes are kept only once pose updates come (a tracker without the keyframe
    /// graph sends none, and 150 kept keyframes are 230 MB at 640x480). The keyframes fused
    /// before the first update are not kept: the first is the graph's fixed node, and the
    /// first update comes with the second keyframe's optimisation.
    active: bool,
}

/// Early poses remembered at most (a keyframe that never comes must not grow the map).
const MAX_EARLY_POSES: usize = 256;

impl KeyframeStore {
    /// An empty store; the configuration is validated.
    pub fn new(config: ReintegrationConfig) -> Result<Self, FusionError> {
        config.validate()?;
        Ok(Self {
            config,
            kept: BTreeMap::new(),
            order: VecDeque::new(),
            early: BTreeMap::new(),
            queued: Default::default(),
            budget: 0.0,
            last_step_s: None,
            totals: ReintegrationTotals::default(),
            active: false,
        })
    }

    /// Forgets every keyframe (a new map).
    pub fn clear(&mut self) {
        self.kept.clear();
        self.order.clear();
        self.early.clear();
        self.queued.clear();
        self.totals = ReintegrationTotals::default();
        self.active = false;
    }

    /// Totals over the map.
    pub fn totals(&self) -> ReintegrationTotals {
        self.totals
    }

    /// Keyframes kept.
    pub fn len(&self) -> usize {
        self.kept.len()
    }

    /// Whether no keyframe is kept.
    pub fn is_empty(&self) -> bool {
        self.kept.is_empty()
    }

    /// Keyframes waiting for budget.
    pub fn queued(&self) -> usize {
        self.queued.len()
    }

    /// Bytes held by the kept frames.
    pub fn memory_bytes(&self) -> usize {
        self.kept.values().map(|k| k.frame.bytes()).sum()
    }

    /// Fuses keyframe `id` into `volume` at `world_from_camera` (or at a newer pose already
    /// received for it) and keeps it. With the store disabled this is a plain integration.
    /// Returns the pose it was fused at.
    pub fn fuse(
        &mut self,
        volume: &mut TsdfVolume,
        id: u32,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        depth_m: &DepthImage,
        color: Option<&Rgb8Image>,
    ) -> Result<Pose, FusionError> {
        if !self.config.enabled || self.config.max_keyframes == 0 {
            volume.integrate(camera, world_from_camera, depth_m, color)?;
            return Ok(*world_from_camera);
        }
        let pose = self.early.remove(&id).unwrap_or(*world_from_camera);
        if !self.active {
            volume.integrate(camera, &pose, depth_m, color)?;
            return Ok(pose);
        }
        // Keyframes come in id order: early poses of older ids (keyframes never fused, such as
        // re-anchors) will not be used.
        self.early.retain(|&k, _| k > id);
        let frame = CompactFrame::new(*camera, depth_m, color);
        // Fused from the quantised copy, so that a de-integration removes exactly this.
        volume.integrate(camera, &pose, &frame.depth(), frame.color.as_ref())?;
        if self.kept.contains_key(&id) {
            self.order.retain(|&k| k != id);
        }
        self.kept.insert(
            id,
            Kept {
                frame,
                fused_at: pose,
                target: pose,
            },
        );
        self.order.push_back(id);
        while self.order.len() > self.config.max_keyframes {
            if let Some(old) = self.order.pop_front() {
                self.kept.remove(&old);
                self.queued.remove(&old);
            }
        }
        Ok(pose)
    }

    /// New poses for keyframes (from the tracker's keyframe graph). A kept keyframe whose new
    /// pose is beyond the thresholds from where it is fused is queued; one not fused yet is
    /// remembered for when it comes. Non-finite poses are skipped.
    pub fn update_poses(&mut self, poses: &[(u32, Pose)]) {
        if !self.config.enabled {
            return;
        }
        self.active = true;
        for (id, pose) in poses {
            if !crate::geometry::lie::pose_is_finite(pose) {
                continue;
            }
            self.totals.pose_updates += 1;
            let Some(k) = self.kept.get_mut(id) else {
                self.totals.pose_updates_unknown += 1;
                if self.early.len() < MAX_EARLY_POSES || self.early.contains_key(id) {
                    // Ids older than every kept keyframe were dropped or not fused: no use.
                    if self.order.front().is_none_or(|first| id > first) {
                        self.early.insert(*id, *pose);
                    }
                }
                continue;
            };
            k.target = *pose;
            if priority(&self.config, k) >= 1.0 {
                self.queued.insert(*id);
            } else {
                self.queued.remove(id);
                self.totals.pose_updates_below_threshold += 1;
            }
        }
    }
}

/// How far a keyframe is from its target, in threshold units (>= 1: re-integrate).
fn priority(config: &ReintegrationConfig, k: &Kept) -> f64 {
    let (m, rad) = pose_change(&k.fused_at, &k.target);
    // A zero threshold means "any change".
    (m / config.min_translation_m.max(1e-12)).max(rad / config.min_rotation_rad.max(1e-12))
}

impl KeyframeStore {
    /// Re-integrates queued keyframes, largest pose change first, as far as the budget
    /// accrued up to `now_s` allows and at most `max_count` of them: a live caller passes 1
    /// and calls often, so the budget banked during a stall (up to a second's worth) is spent
    /// over the next calls and one call never holds a waiting keyframe up for more than one
    /// re-integration (four at once took 320-600 ms on a loaded 2-core machine).
    pub fn step(
        &mut self,
        volume: &mut TsdfVolume,
        now_s: f64,
        max_count: usize,
    ) -> ReintegrationStats {
        let rate = self.config.reintegrations_per_s;
        if let Some(last) = self.last_step_s {
            let dt = (now_s - last).max(0.0);
            self.budget = (self.budget + rate * dt).min(rate.max(1.0));
        }
        self.last_step_s = Some(now_s);
        let mut done = 0;
        while self.budget >= 1.0 && !self.queued.is_empty() && done < max_count {
            let Some(id) = self
                .queued
                .iter()
                .copied()
                .filter_map(|id| self.kept.get(&id).map(|k| (id, priority(&self.config, k))))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(id, _)| id)
            else {
                self.queued.clear();
                break;
            };
            self.queued.remove(&id);
            if self.reintegrate(volume, id).is_ok() {
                done += 1;
                self.totals.reintegrated += 1;
            } else {
                self.totals.failed += 1;
                self.kept.remove(&id);
                self.order.retain(|&k| k != id);
            }
            self.budget -= 1.0;
        }
        ReintegrationStats {
            reintegrated: done,
            queued: self.queued.len(),
        }
    }

    /// Re-integrates every queued keyframe now, whatever the budget (at the end of a
    /// sequence, offline).
    pub fn flush(&mut self, volume: &mut TsdfVolume) -> ReintegrationStats {
        let ids: Vec<u32> = std::mem::take(&mut self.queued).into_iter().collect();
        let mut done = 0;
        for id in ids {
            if self.reintegrate(volume, id).is_ok() {
                done += 1;
                self.totals.reintegrated += 1;
            } else {
                self.totals.failed += 1;
            }
        }
        ReintegrationStats {
            reintegrated: done,
            queued: 0,
        }
    }

    fn reintegrate(&mut self, volume: &mut TsdfVolume, id: u32) -> Result<(), FusionError> {
        let Some(k) = self.kept.get_mut(&id) else {
            return Ok(());
        };
        let depth = k.frame.depth();
        let color = k.frame.color.as_ref();
        volume.deintegrate(&k.frame.camera, &k.fused_at, &depth, color)?;
        volume.integrate(&k.frame.camera, &k.target, &depth, color)?;
        k.fused_at = k.target;
        Ok(())
    }
}

/// Translation (metres) and rotation angle (radians) between two poses.
fn pose_change(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.inverse() * b;
    let m = (a.translation.vector - b.translation.vector).norm();
    let axis = d.rotation.scaled_axis();
    let rad = Vector3::new(axis.x, axis.y, axis.z).norm();
    (m, rad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::TsdfConfig;
    use crate::fusion::test_scene::{
        gradient_color, look_at, sphere_depth, test_camera, views_all_around,
    };
    use nalgebra::{Translation3, UnitQuaternion};

    const RADIUS_M: f64 = 0.02;

    fn config(max_weight: f32) -> TsdfConfig {
        TsdfConfig {
            parallel: false,
            max_weight,
            ..TsdfConfig::default()
        }
    }

    /// Views of a sphere: (true pose, depth, colour).
    fn views() -> Vec<(Pose, DepthImage, Rgb8Image)> {
        let camera = test_camera();
        let color = gradient_color(&camera);
        views_all_around()
            .iter()
            .map(|dir| {
                let pose = look_at(&Vector3::zeros(), dir, 0.06);
                let depth = sphere_depth(&camera, &pose, &Vector3::zeros(), RADIUS_M);
                (pose, depth, color.clone())
            })
            .collect()
    }

    /// A 2 mm, 1.5 degree error.
    fn perturbed(p: &Pose) -> Pose {
        let e = Pose::from_parts(
            Translation3::new(0.0015, -0.001, 0.001),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.026, 0.0)),
        );
        e * p
    }

    /// (max, mean) |tsdf difference| over the voxels observed in either volume (an unobserved
    /// voxel counts as tsdf 1), and the max weight difference.
    fn difference(a: &TsdfVolume, b: &TsdfVolume) -> (f32, f32, f32) {
        let mut coords: Vec<_> = a.block_coords().chain(b.block_coords()).collect();
        coords.sort_by_key(|c| (c.x, c.y, c.z));
        coords.dedup();
        let (mut max, mut sum, mut n, mut max_w) = (0.0f32, 0.0f64, 0usize, 0.0f32);
        let side = crate::fusion::BLOCK_SIDE as i32;
        for c in coords {
            for k in 0..side {
                for j in 0..side {
                    for i in 0..side {
                        let g = [c.x * side + i, c.y * side + j, c.z * side + k];
                        let va = a.voxel(g).filter(|v| v.1 > 0.0).unwrap_or((1.0, 0.0));
                        let vb = b.voxel(g).filter(|v| v.1 > 0.0).unwrap_or((1.0, 0.0));
                        if va.1 == 0.0 && vb.1 == 0.0 {
                            continue;
                        }
                        let d = (va.0 - vb.0).abs();
                        max = max.max(d);
                        sum += f64::from(d);
                        n += 1;
                        max_w = max_w.max((va.1 - vb.1).abs());
                    }
                }
            }
        }
        (max, (sum / n.max(1) as f64) as f32, max_w)
    }

    /// Fuses every view through a store, keyframe `i` at `poses[i]`.
    fn fuse(poses: &[Pose], max_weight: f32) -> (TsdfVolume, KeyframeStore) {
        let camera = test_camera();
        let mut volume = TsdfVolume::new(config(max_weight)).expect("valid");
        let mut store = KeyframeStore::new(ReintegrationConfig::default()).expect("valid");
        // Keyframes are kept once pose updates come.
        store.update_poses(&[]);
        for (i, ((_, depth, color), pose)) in views().iter().zip(poses).enumerate() {
            store
                .fuse(&mut volume, i as u32, &camera, pose, depth, Some(color))
                .expect("fuses");
        }
        (volume, store)
    }

    #[test]
    fn deintegration_undoes_an_integration() {
        let camera = test_camera();
        let v = views();
        let mut with = TsdfVolume::new(config(64.0)).expect("valid");
        let mut without = TsdfVolume::new(config(64.0)).expect("valid");
        for (pose, depth, color) in &v[..5] {
            with.integrate(&camera, pose, depth, Some(color)).unwrap();
            without
                .integrate(&camera, pose, depth, Some(color))
                .unwrap();
        }
        let (p, d, c) = &v[5];
        with.integrate(&camera, p, d, Some(c)).unwrap();
        let blocks = with.block_count();
        let stats = with.deintegrate(&camera, p, d, Some(c)).unwrap();
        assert_eq!(stats.blocks_allocated, 0);
        // The blocks only the removed frame observed are freed: the map holds exactly the
        // blocks of the map that never saw it.
        assert!(
            with.block_count() < blocks,
            "the frame's own blocks are freed"
        );
        assert_eq!(with.block_count(), without.block_count());
        let (max, _, max_w) = difference(&with, &without);
        assert!(max < 1e-5 && max_w < 1e-5, "tsdf {max}, weight {max_w}");
    }

    /// The map's memory bound: the blocks changed longest ago go first, and their chunks are
    /// emptied.
    #[test]
    fn eviction_frees_the_least_recently_changed_blocks() {
        let camera = test_camera();
        let v = views();
        let mut volume = TsdfVolume::new(config(64.0)).expect("valid");
        let mut mesher = crate::fusion::ChunkMesher::new(4).expect("valid");
        for (pose, depth, color) in &v[..4] {
            volume.integrate(&camera, pose, depth, Some(color)).unwrap();
        }
        mesher.update(&volume);
        let stamps: Vec<(crate::fusion::BlockCoord, u64)> = volume
            .blocks()
            .iter()
            .map(|b| (b.coord, b.modified_generation))
            .collect();
        let n = volume.block_count();
        assert_eq!(
            volume.evict_least_recent(n, n / 2),
            0,
            "under the bound: nothing"
        );
        let evicted = volume.evict_least_recent(n - 1, n / 2);
        assert_eq!(evicted, n - n / 2);
        assert_eq!(volume.block_count(), n / 2);
        assert_eq!(volume.blocks_evicted(), evicted as u64);
        // Every survivor was changed at least as recently as every evicted block.
        let kept: std::collections::BTreeSet<_> = volume.block_coords().collect();
        let newest_evicted = stamps
            .iter()
            .filter(|(c, _)| !kept.contains(c))
            .map(|s| s.1)
            .max();
        let oldest_kept = stamps
            .iter()
            .filter(|(c, _)| kept.contains(c))
            .map(|s| s.1)
            .min();
        assert!(
            newest_evicted <= oldest_kept,
            "{newest_evicted:?} > {oldest_kept:?}"
        );
        // The evicted places are re-meshed (emptied) by the next update.
        let after = mesher.update(&volume);
        assert!(!after.is_empty());
        let mut check = crate::fusion::ChunkMesher::new(4).expect("valid");
        let fresh = check.update(&volume);
        let fresh_ids: std::collections::BTreeMap<_, _> = fresh
            .iter()
            .map(|c| (c.id, c.mesh.triangles.len()))
            .collect();
        for c in &after {
            assert_eq!(
                c.mesh.triangles.len(),
                fresh_ids.get(&c.id).copied().unwrap_or(0),
                "chunk {:?} equals a fresh mesh of the bounded map",
                c.id
            );
        }
    }

    /// Pose corrections must not grow the map: a keyframe re-fused elsewhere leaves no empty
    /// blocks behind, and the mesh of the place it left is emptied.
    #[test]
    fn removing_every_frame_frees_every_block_and_empties_the_mesh() {
        let camera = test_camera();
        let v = views();
        let mut volume = TsdfVolume::new(config(64.0)).expect("valid");
        let mut mesher = crate::fusion::ChunkMesher::new(4).expect("valid");
        for (pose, depth, color) in &v[..4] {
            volume.integrate(&camera, pose, depth, Some(color)).unwrap();
        }
        let published = mesher.update(&volume);
        assert!(published.iter().any(|c| !c.mesh.triangles.is_empty()));
        let freed_before = volume.blocks_freed();
        for (pose, depth, color) in &v[..4] {
            volume
                .deintegrate(&camera, pose, depth, Some(color))
                .unwrap();
        }
        assert_eq!(volume.block_count(), 0, "every block freed");
        assert!(volume.blocks_freed() > freed_before);
        let after = mesher.update(&volume);
        let published_ids: std::collections::BTreeSet<_> = published
            .iter()
            .filter(|c| !c.mesh.triangles.is_empty())
            .map(|c| c.id)
            .collect();
        let emptied: std::collections::BTreeSet<_> = after
            .iter()
            .filter(|c| c.mesh.triangles.is_empty())
            .map(|c| c.id)
            .collect();
        assert!(
            published_ids.is_subset(&emptied),
            "every chunk with triangles is re-sent empty"
        );
        assert!(after.iter().all(|c| c.mesh.triangles.is_empty()));
    }

    /// The check: keyframes fused at wrong poses, then corrected, give the map fused
    /// at the right poses from the start.
    #[test]
    fn a_corrected_map_equals_the_map_fused_at_the_right_poses() {
        let truth: Vec<Pose> = views().iter().map(|v| v.0).collect();
        let wrong_ids = [3usize, 6, 10];
        let mut wrong = truth.clone();
        for &i in &wrong_ids {
            wrong[i] = perturbed(&truth[i]);
        }
        let (reference, _) = fuse(&truth, 64.0);
        let (mut volume, mut store) = fuse(&wrong, 64.0);
        let before = difference(&volume, &reference);
        let updates: Vec<(u32, Pose)> = wrong_ids.iter().map(|&i| (i as u32, truth[i])).collect();
        // And a keyframe that did not move beyond the thresholds.
        let mut small = truth[1];
        small.translation.vector.x += 1e-5;
        store.update_poses(&updates);
        store.update_poses(&[(1, small)]);
        assert_eq!(store.queued(), 3);
        assert_eq!(store.totals().pose_updates_below_threshold, 1);
        store.step(&mut volume, 0.0, usize::MAX);
        let s = store.step(&mut volume, 10.0, usize::MAX);
        assert_eq!(
            s,
            ReintegrationStats {
                reintegrated: 3,
                queued: 0
            }
        );
        let after = difference(&volume, &reference);
        eprintln!(
            "wrong poses: max {:.4} mean {:.5}; corrected: max {:.6} mean {:.7} (truncation units)",
            before.0, before.1, after.0, after.1
        );
        assert!(before.0 > 0.5, "the wrong poses change the map: {before:?}");
        assert!(after.0 < 1e-4 && after.2 < 1e-4, "corrected: {after:?}");
        assert_eq!(
            volume.block_count(),
            reference.block_count(),
            "no empty block left where the wrong poses put the keyframes"
        );
    }

    /// With the weight cap reached the de-integration is approximate: measured, and still far
    /// better than leaving the wrong poses in.
    #[test]
    fn with_capped_weights_the_correction_is_approximate_but_close() {
        let truth: Vec<Pose> = views().iter().map(|v| v.0).collect();
        let mut wrong = truth.clone();
        // Early keyframes, so that later ones push the shared voxels to the cap.
        for i in [0usize, 2] {
            wrong[i] = perturbed(&truth[i]);
        }
        let cap = 3.0;
        let (reference, _) = fuse(&truth, cap);
        let (mut volume, mut store) = fuse(&wrong, cap);
        let before = difference(&volume, &reference);
        store.update_poses(&[(0, truth[0]), (2, truth[2])]);
        store.flush(&mut volume);
        let after = difference(&volume, &reference);
        eprintln!(
            "cap {cap}: wrong poses max {:.4} mean {:.5}; corrected max {:.4} mean {:.5}",
            before.0, before.1, after.0, after.1
        );
        assert!(after.1 < 0.5 * before.1, "{before:?} -> {after:?}");
    }

    #[test]
    fn the_budget_spends_on_the_largest_changes_first() {
        let truth: Vec<Pose> = views().iter().map(|v| v.0).collect();
        let (mut volume, mut store) = fuse(&truth, 64.0);
        let cfg = ReintegrationConfig {
            reintegrations_per_s: 2.0,
            ..ReintegrationConfig::default()
        };
        store.config = cfg;
        // Keyframe i moves by i mm.
        let updates: Vec<(u32, Pose)> = (1..=5u32)
            .map(|i| {
                let mut p = truth[i as usize];
                p.translation.vector.z += f64::from(i) * 1e-3;
                (i, p)
            })
            .collect();
        store.update_poses(&updates);
        assert_eq!(
            store.step(&mut volume, 100.0, usize::MAX).reintegrated,
            0,
            "no budget yet"
        );
        let s = store.step(&mut volume, 100.5, usize::MAX);
        assert_eq!(
            s,
            ReintegrationStats {
                reintegrated: 1,
                queued: 4
            }
        );
        assert!(!store.queued.contains(&5), "the largest went first");
        // A long pause banks at most one second of budget, spent one per call when the
        // caller asks for one at a time.
        let s = store.step(&mut volume, 1000.0, 1);
        assert_eq!(s.reintegrated, 1);
        let s = store.step(&mut volume, 1000.0, usize::MAX);
        assert_eq!(s.reintegrated, 1, "the rest of the banked budget");
        assert_eq!(store.step(&mut volume, 1000.0, usize::MAX).reintegrated, 0);
        assert!(store.queued.contains(&1) && store.queued.contains(&2));
        // An update before the keyframe arrives is applied when it does.
        store.update_poses(&[(40, truth[0])]);
        let camera = test_camera();
        let v = views();
        let fused_at = store
            .fuse(
                &mut volume,
                40,
                &camera,
                &perturbed(&truth[0]),
                &v[0].1,
                Some(&v[0].2),
            )
            .unwrap();
        assert_eq!(fused_at, truth[0]);
    }

    #[test]
    fn nothing_is_kept_until_pose_updates_come() {
        let camera = test_camera();
        let v = views();
        let mut volume = TsdfVolume::new(config(64.0)).expect("valid");
        let mut store = KeyframeStore::new(ReintegrationConfig::default()).expect("valid");
        store
            .fuse(&mut volume, 0, &camera, &v[0].0, &v[0].1, Some(&v[0].2))
            .unwrap();
        assert!(store.is_empty() && store.memory_bytes() == 0);
        store.update_poses(&[(0, v[0].0)]);
        assert_eq!(store.totals().pose_updates_unknown, 1);
        store
            .fuse(&mut volume, 1, &camera, &v[1].0, &v[1].1, Some(&v[1].2))
            .unwrap();
        assert_eq!(store.len(), 1);
        store.clear();
        store
            .fuse(&mut volume, 2, &camera, &v[2].0, &v[2].1, Some(&v[2].2))
            .unwrap();
        assert!(store.is_empty(), "a new map waits for updates again");
    }

    #[test]
    fn depth_is_kept_to_a_few_micrometres() {
        let camera = test_camera();
        let (_, depth, _) = &views()[0];
        let f = CompactFrame::new(camera, depth, None);
        let back = f.depth();
        for (a, b) in depth.data().iter().zip(back.data()) {
            if a.is_finite() && *a > 0.0 {
                assert!((a - b).abs() <= 0.5 * f.step_m * 1.001, "{a} {b}");
            } else {
                assert!(b.is_nan());
            }
        }
        assert!(f.step_m < 5e-6, "step {}", f.step_m);
    }
}
