//! The voxel-block hash map and depth integration.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::config::{BAND_SIGMAS, SdfMode};
use super::{FusionError, TsdfConfig};
use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Rgb8Image};

/// Voxels along one edge of a block.
pub const BLOCK_SIDE: usize = 8;
/// Voxels in one block (`8^3`).
pub const VOXELS_PER_BLOCK: usize = BLOCK_SIDE * BLOCK_SIDE * BLOCK_SIDE;

/// Integer coordinate of a block: the block holds the voxels `8 * coord + [0, 8)^3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlockCoord {
    /// Block index along x.
    pub x: i32,
    /// Block index along y.
    pub y: i32,
    /// Block index along z.
    pub z: i32,
}

impl BlockCoord {
    /// A block coordinate.
    pub const fn new(x: i32, y: i32, z: i32) -> Self {
        Self { x, y, z }
    }

    /// This coordinate moved by `(dx, dy, dz)` blocks.
    #[inline]
    pub const fn offset(self, dx: i32, dy: i32, dz: i32) -> Self {
        Self::new(self.x + dx, self.y + dy, self.z + dz)
    }
}

/// A multiplicative hash for integer keys (the std SipHash is DoS-resistant, which a map of
/// our own block coordinates does not need, and several times slower).
#[derive(Default, Clone, Copy)]
pub(crate) struct CoordHasher(u64);

impl Hasher for CoordHasher {
    #[inline]
    fn finish(&self) -> u64 {
        self.0
    }
    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    #[inline]
    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u32 as u64);
    }
    #[inline]
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(21) ^ i).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// A `HashMap` with [`CoordHasher`].
pub(crate) type CoordMap<K, V> = HashMap<K, V, BuildHasherDefault<CoordHasher>>;

/// One block of 8^3 voxels, x fastest: voxel `(i, j, k)` is at `i + 8 (j + 8 k)`.
#[derive(Clone)]
pub(crate) struct Block {
    pub(crate) coord: BlockCoord,
    /// Truncated signed distance in truncation units, `[-1, 1]`, positive in free space.
    pub(crate) tsdf: [f32; VOXELS_PER_BLOCK],
    /// Observation weight; 0 = never observed.
    pub(crate) weight: [f32; VOXELS_PER_BLOCK],
    /// RGB colour.
    pub(crate) color: [[u8; 3]; VOXELS_PER_BLOCK],
    /// Generation of the last integration that changed a voxel of this block.
    pub(crate) modified_generation: u64,
    /// Which signs its observed voxels have had: [`SIGN_NEGATIVE`], [`SIGN_POSITIVE`]
    /// (set on every update, never cleared, so a superset of the signs present). A block
    /// whose signs and its upper neighbours' are all one sign holds no surface: the mesher
    /// skips it without gathering its neighbourhood.
    pub(crate) sign_bits: u8,
}

impl Block {
    pub(crate) fn new(coord: BlockCoord) -> Self {
        Self {
            coord,
            tsdf: [1.0; VOXELS_PER_BLOCK],
            weight: [0.0; VOXELS_PER_BLOCK],
            color: [[0; 3]; VOXELS_PER_BLOCK],
            modified_generation: 0,
            sign_bits: 0,
        }
    }

    /// The exact [`Block::sign_bits`] of its current voxels (after loading).
    pub(crate) fn recompute_sign_bits(&mut self) {
        self.sign_bits = self
            .tsdf
            .iter()
            .zip(&self.weight)
            .filter(|(_, w)| **w > 0.0)
            .fold(0, |bits, (t, _)| bits | sign_bit(*t));
    }
}

/// [`Block::sign_bits`]: some observed voxel had a negative TSDF (behind the surface).
pub(crate) const SIGN_NEGATIVE: u8 = 1;
/// [`Block::sign_bits`]: some observed voxel had a TSDF >= 0 (in front of the surface).
pub(crate) const SIGN_POSITIVE: u8 = 2;

#[inline]
fn sign_bit(tsdf: f32) -> u8 {
    if tsdf < 0.0 {
        SIGN_NEGATIVE
    } else {
        SIGN_POSITIVE
    }
}

/// What one integration did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IntegrationStats {
    /// Blocks newly allocated by this frame.
    pub blocks_allocated: usize,
    /// Blocks in the frustum near the surface that were visited.
    pub blocks_visited: usize,
    /// Voxels whose value changed.
    pub voxels_updated: usize,
}

/// The per-frame constants of the voxel update, in `f32` for speed (world coordinates of a
/// few metres at most keep `f32` errors below a micrometre).
struct FrameContext<'a> {
    camera_from_world_rotation: Matrix3<f32>,
    camera_from_world_translation: Vector3<f32>,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: usize,
    height: usize,
    depth_m: &'a [f32],
    /// Per pixel, the observed surface's tangent plane (point-to-plane mode only).
    planes: &'a [PixelPlane],
    color: Option<&'a [[u8; 3]]>,
    voxel_size_m: f32,
    truncation_m: f32,
    /// The behind-surface band is `clamp(behind_band_per_depth * d, behind_band_min_m,
    /// truncation_m)` for depth `d`: voxels farther behind (along z) are left alone.
    behind_band_min_m: f32,
    behind_band_per_depth: f32,
    min_depth_m: f32,
    max_depth_m: f32,
    max_weight: f32,
    sdf_mode: SdfMode,
    generation: u64,
    /// Subtract the frame's observations instead of adding them.
    deintegrate: bool,
}

/// A read-only copy of a [`TsdfVolume`] at one moment ([`TsdfVolume::freeze`]), sharing
/// its blocks: what a snapshot writer serialises while the map goes on changing.
#[derive(Clone)]
pub struct FrozenVolume {
    pub(crate) config: TsdfConfig,
    pub(crate) generation: u64,
    pub(crate) blocks: Vec<Arc<Block>>,
}

impl FrozenVolume {
    /// Number of blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Serialise with one thread (a background writer should not compete with the
    /// tracking for the pool) or with rayon's pool.
    pub fn set_parallel(&mut self, parallel: bool) {
        self.config.parallel = parallel;
    }
}

/// A voxel-hashed TSDF volume. See the [module docs](super) for the maths.
#[derive(Clone)]
pub struct TsdfVolume {
    config: TsdfConfig,
    /// Shared with [`FrozenVolume`]s (snapshots being written): a block is copied only when
    /// it is changed while a snapshot still holds it (`Arc::make_mut`).
    blocks: Vec<Arc<Block>>,
    /// Per block, the generation of the last integration whose allocation touched it (dedup).
    touched_stamps: Vec<u64>,
    index: CoordMap<BlockCoord, u32>,
    generation: u64,
    /// Per image row, the block coordinates its rays touch (reused between frames).
    row_coords: Vec<Vec<BlockCoord>>,
    /// Indices of the blocks touched by the current frame (reused between frames).
    touched: Vec<u32>,
    /// The current frame's pixel planes (point-to-plane mode; reused between frames).
    planes: Vec<PixelPlane>,
    /// Scratch of the pixel planes.
    plane_scratch: PlaneScratch,
    /// Blocks freed because they held no observation any more, with the generation that
    /// freed them, so that the mesher re-meshes (empties) their chunks. An entry leaves when
    /// its block is allocated again, so this holds at most one entry per place ever mapped.
    freed: CoordMap<BlockCoord, u64>,
    /// Blocks freed so far because they were empty.
    blocks_freed: u64,
    /// Blocks evicted so far by [`Self::evict_least_recent`].
    blocks_evicted: u64,
}

impl std::fmt::Debug for TsdfVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TsdfVolume")
            .field("config", &self.config)
            .field("blocks", &self.blocks.len())
            .field("generation", &self.generation)
            .finish()
    }
}

impl TsdfVolume {
    /// An empty volume; the configuration is validated.
    pub fn new(config: TsdfConfig) -> Result<Self, FusionError> {
        config.validate()?;
        Ok(Self {
            config,
            blocks: Vec::new(),
            touched_stamps: Vec::new(),
            index: CoordMap::default(),
            generation: 0,
            row_coords: Vec::new(),
            touched: Vec::new(),
            planes: Vec::new(),
            plane_scratch: PlaneScratch::default(),
            freed: CoordMap::default(),
            blocks_freed: 0,
            blocks_evicted: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TsdfConfig {
        &self.config
    }

    /// Switches rayon parallelism on or off (results do not depend on it).
    pub fn set_parallel(&mut self, parallel: bool) {
        self.config.parallel = parallel;
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Number of integrations so far; each one that changed a voxel stamps its blocks with it.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Coordinates of all allocated blocks (in allocation order until a block is freed: the
    /// last block then takes the freed one's place).
    pub fn block_coords(&self) -> impl Iterator<Item = BlockCoord> + '_ {
        self.blocks.iter().map(|b| b.coord)
    }

    /// Coordinates of the blocks changed by an integration after generation `since`.
    pub fn blocks_modified_since(&self, since: u64) -> impl Iterator<Item = BlockCoord> + '_ {
        self.blocks
            .iter()
            .filter(move |b| b.modified_generation > since)
            .map(|b| b.coord)
    }

    /// Coordinates of the blocks freed after generation `since` (see
    /// [`Self::blocks_freed`]): places whose mesh must go.
    pub fn blocks_freed_since(&self, since: u64) -> impl Iterator<Item = BlockCoord> + '_ {
        self.freed
            .iter()
            .filter(move |&(_, &g)| g > since)
            .map(|(&c, _)| c)
    }

    /// Blocks freed so far because no voxel of theirs held an observation any more: after a
    /// de-integration (a keyframe re-fused elsewhere leaves its old place empty) or an
    /// integration whose band crossed a block without observing a voxel of it. An empty block
    /// means the same as no block (every voxel unobserved), so freeing it changes no TSDF
    /// value and no mesh; keeping it would grow the map with every pose correction.
    pub fn blocks_freed(&self) -> u64 {
        self.blocks_freed
    }

    /// Blocks evicted so far by [`Self::evict_least_recent`].
    pub fn blocks_evicted(&self) -> u64 {
        self.blocks_evicted
    }

    /// Bytes held by the voxel data and the hash maps (the per-frame scratch buffers excluded).
    pub fn memory_bytes(&self) -> usize {
        let per_block = std::mem::size_of::<Block>() + std::mem::size_of::<Arc<Block>>();
        let per_entry = std::mem::size_of::<(BlockCoord, u32)>() + 1;
        let per_freed = std::mem::size_of::<(BlockCoord, u64)>() + 1;
        self.blocks.len() * per_block
            + self.index.capacity() * per_entry
            + self.freed.capacity() * per_freed
    }

    /// The block index of a block coordinate, if allocated.
    #[inline]
    pub(crate) fn block_index(&self, coord: BlockCoord) -> Option<usize> {
        self.index.get(&coord).map(|&i| i as usize)
    }

    /// The block at an index from [`Self::block_index`].
    #[inline]
    pub(crate) fn block(&self, index: usize) -> &Block {
        &self.blocks[index]
    }

    /// All blocks.
    pub(crate) fn blocks(&self) -> &[Arc<Block>] {
        &self.blocks
    }

    /// Rebuilds a volume from parts (deserialisation); the caller has validated them.
    pub(crate) fn from_parts(
        config: TsdfConfig,
        generation: u64,
        blocks: Vec<Arc<Block>>,
    ) -> Result<Self, FusionError> {
        let mut volume = Self::new(config)?;
        volume.generation = generation;
        volume.index.reserve(blocks.len());
        for (i, block) in blocks.iter().enumerate() {
            volume.index.insert(block.coord, i as u32);
        }
        volume.touched_stamps = vec![0; blocks.len()];
        volume.blocks = blocks;
        Ok(volume)
    }

    /// The map as it is now, for writing a snapshot off the fusion thread: it shares the
    /// blocks (no copy now); a block changed later is copied then, once, while the frozen map
    /// is alive. Copying a 28k-block map (160 MB) took the fusion loop 200-700 ms per
    /// snapshot, and keyframes waited behind it.
    pub fn freeze(&self) -> FrozenVolume {
        FrozenVolume {
            config: self.config,
            generation: self.generation,
            blocks: self.blocks.clone(),
        }
    }

    /// The TSDF (truncation units) and weight of voxel `g` (global voxel index), or `None`
    /// when its block is not allocated.
    pub fn voxel(&self, g: [i32; 3]) -> Option<(f32, f32)> {
        let side = BLOCK_SIDE as i32;
        let coord = BlockCoord::new(
            g[0].div_euclid(side),
            g[1].div_euclid(side),
            g[2].div_euclid(side),
        );
        let block = &self.blocks[self.block_index(coord)?];
        let i = local_index(
            g[0].rem_euclid(side) as usize,
            g[1].rem_euclid(side) as usize,
            g[2].rem_euclid(side) as usize,
        );
        Some((block.tsdf[i], block.weight[i]))
    }

    /// Fuses one depth image (z-depth, metres, NaN invalid) with optional colour, seen by
    /// `camera` at `world_from_camera`.
    ///
    /// Errors: a non-finite pose, or a depth or colour image whose size is not the camera's.
    /// Nothing is changed when an error is returned.
    pub fn integrate(
        &mut self,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        depth_m: &DepthImage,
        color: Option<&Rgb8Image>,
    ) -> Result<IntegrationStats, FusionError> {
        self.update(camera, world_from_camera, depth_m, color, false)
    }

    /// Removes what [`TsdfVolume::integrate`] added for this frame (the same camera, pose,
    /// depth and colour): each voxel the frame observed gets its running average back without
    /// that observation, `tsdf' = (tsdf w - x w_obs) / (w - w_obs)`, `w' = w - w_obs`, and a
    /// voxel left with no weight is unobserved again. No block is allocated, and blocks left
    /// with no observed voxel are freed ([`Self::blocks_freed`]).
    ///
    /// This is the exact inverse (to `f32` round-off; colours to 8-bit rounding) as long as
    /// the voxels' weights were below `max_weight`. Once a voxel's weight is capped, the
    /// running average no longer holds its observations' sum: the inverse then removes the
    /// frame's observation as if it were an average member of weight `w_obs` out of `w`, which
    /// leaves a residue of the order of `w_obs / max_weight` of the difference between the
    /// frame's value and the voxel's (measured in the fusion tests).
    ///
    /// Errors as for [`TsdfVolume::integrate`].
    pub fn deintegrate(
        &mut self,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        depth_m: &DepthImage,
        color: Option<&Rgb8Image>,
    ) -> Result<IntegrationStats, FusionError> {
        self.update(camera, world_from_camera, depth_m, color, true)
    }

    fn update(
        &mut self,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        depth_m: &DepthImage,
        color: Option<&Rgb8Image>,
        deintegrate: bool,
    ) -> Result<IntegrationStats, FusionError> {
        check_pose(world_from_camera)?;
        check_size("depth", camera, depth_m.width(), depth_m.height())?;
        if let Some(c) = color {
            check_size("colour", camera, c.width(), c.height())?;
        }
        self.generation += 1;
        let generation = self.generation;
        let blocks_allocated = self.allocate(camera, world_from_camera, depth_m, !deintegrate);
        if self.config.sdf_mode == SdfMode::PointToPlane {
            fill_pixel_planes(
                &mut self.planes,
                &mut self.plane_scratch,
                camera,
                depth_m,
                &self.config,
            );
        } else {
            self.planes.clear();
        }

        let camera_from_world = world_from_camera.inverse();
        let r = camera_from_world.rotation.to_rotation_matrix().into_inner();
        let t = camera_from_world.translation.vector;
        let ctx = FrameContext {
            camera_from_world_rotation: r.cast::<f32>(),
            camera_from_world_translation: t.cast::<f32>(),
            fx: camera.fx as f32,
            fy: camera.fy as f32,
            cx: camera.cx as f32,
            cy: camera.cy as f32,
            width: camera.width as usize,
            height: camera.height as usize,
            depth_m: depth_m.data(),
            planes: &self.planes,
            color: color.map(|c| c.data()),
            voxel_size_m: self.config.voxel_size_m as f32,
            truncation_m: self.config.truncation_m as f32,
            behind_band_min_m: self.config.behind_band_m(0.0) as f32,
            behind_band_per_depth: (BAND_SIGMAS * self.config.depth_noise_rel) as f32,
            min_depth_m: self.config.min_depth_m as f32,
            max_depth_m: self.config.max_depth_m as f32,
            max_weight: self.config.max_weight,
            sdf_mode: self.config.sdf_mode,
            generation,
            deintegrate,
        };

        // Disjoint mutable borrows of the touched blocks: walk the block list once, in order.
        self.touched.sort_unstable();
        let mut wanted = self.touched.iter().peekable();
        let mut selected: Vec<&mut Arc<Block>> = Vec::with_capacity(self.touched.len());
        for (i, block) in self.blocks.iter_mut().enumerate() {
            if wanted.peek().is_some_and(|&&w| w as usize == i) {
                wanted.next();
                selected.push(block);
            }
        }
        let blocks_visited = selected.len();
        let voxels_updated = if self.config.parallel {
            selected
                .par_iter_mut()
                .map(|b| update_block(Arc::make_mut(b), &ctx))
                .sum()
        } else {
            selected
                .iter_mut()
                .map(|b| update_block(Arc::make_mut(b), &ctx))
                .sum()
        };
        self.free_touched(generation, false);
        Ok(IntegrationStats {
            blocks_allocated,
            blocks_visited,
            voxels_updated,
        })
    }

    /// Bounds the map: when more than `max_blocks` blocks are allocated, frees the least
    /// recently changed ones (oldest integration stamp first) until `keep_blocks` are left,
    /// and returns how many were freed. Their chunks are re-meshed (emptied) by the mesher, as
    /// for [`Self::blocks_freed`]. What goes first is what no recent frame has observed: on a
    /// long run that is the surface seen longest ago, and, after tracking drifted, the copies
    /// of the tissue left at the old poses.
    pub fn evict_least_recent(&mut self, max_blocks: usize, keep_blocks: usize) -> usize {
        if self.blocks.len() <= max_blocks {
            return 0;
        }
        let keep = keep_blocks.min(max_blocks);
        let n = self.blocks.len() - keep;
        let mut order: Vec<(u64, u32)> = self
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| (b.modified_generation, i as u32))
            .collect();
        order.select_nth_unstable(n - 1);
        order.truncate(n);
        // One generation for the whole eviction, so the mesher sees it after its last pass.
        self.generation += 1;
        self.touched.clear();
        self.touched.extend(order.iter().map(|&(_, i)| i));
        self.free_touched(self.generation, true);
        n
    }

    /// Frees the blocks of `self.touched`: all of them (`all`, an eviction), or those that
    /// hold no observed voxel (see [`Self::blocks_freed`]); records them for the mesher
    /// under `generation`.
    fn free_touched(&mut self, generation: u64, all: bool) {
        let mut empty: Vec<u32> = Vec::new();
        for &i in &self.touched {
            let block = &self.blocks[i as usize];
            if all || block.weight.iter().all(|&w| w <= 0.0) {
                empty.push(i);
            } else if !self.freed.is_empty() {
                // Mapped again: its own generation stamp now tells the mesher.
                self.freed.remove(&block.coord);
            }
        }
        if empty.is_empty() {
            return;
        }
        // Highest index first: the block `swap_remove` moves into a freed slot comes from the
        // end, past every index still to free, so it is never one of them.
        empty.sort_unstable_by(|a, b| b.cmp(a));
        for i in empty {
            let i = i as usize;
            let block = self.blocks.swap_remove(i);
            self.touched_stamps.swap_remove(i);
            self.index.remove(&block.coord);
            if let Some(moved) = self.blocks.get(i) {
                self.index.insert(moved.coord, i as u32);
            }
            // A block that never held an observation (allocated by this frame's band, not
            // observed) had no mesh: no chunk needs re-meshing for it.
            if block.modified_generation != 0 {
                self.freed.insert(block.coord, generation);
            }
            if all {
                self.blocks_evicted += 1;
            } else {
                self.blocks_freed += 1;
            }
        }
        self.touched.clear();
    }

    /// Allocates the blocks crossed by the band of every valid pixel's ray (from one truncation
    /// in front of the depth to the behind-surface band behind it) and fills `self.touched`
    /// with their indices; returns how many blocks are new.
    fn allocate(
        &mut self,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        depth_m: &DepthImage,
        allocate_new: bool,
    ) -> usize {
        let height = depth_m.height() as usize;
        let width = depth_m.width() as usize;
        self.row_coords.resize_with(height, Vec::new);
        let rotation = world_from_camera.rotation.to_rotation_matrix().into_inner();
        let config = self.config;
        let stride = config.allocation_stride_px.max(1) as usize;
        let data = depth_m.data();
        // Grid coordinates `q = p / voxel + 0.5` put voxel centre g at g + 0.5, so the cells
        // of size 8 in q are exactly the blocks (voxel g belongs to floor(g / 8)). `f32` is
        // ample in block units (a 1 km map is 1.25e5 blocks at 1 mm voxels; errors ~1e-2
        // voxel there, ~1e-6 voxel at endoscopic scale).
        let inv_block = 1.0 / (config.voxel_size_m * BLOCK_SIDE as f64);
        let shift = 0.5 / BLOCK_SIDE as f64;
        let origin = (world_from_camera.translation.vector * inv_block)
            .add_scalar(shift)
            .cast::<f32>();
        // World direction of the ray through pixel (u, v) with unit z, in block units:
        // R (x_u, y_v, 1) = R.col0 x_u + R.col1 y_v + R.col2.
        let col0 = (rotation.column(0) * inv_block).cast::<f32>();
        let col1 = (rotation.column(1) * inv_block).cast::<f32>();
        let col2 = (rotation.column(2) * inv_block).cast::<f32>();
        let (fx, fy, cx, cy) = (
            camera.fx as f32,
            camera.fy as f32,
            camera.cx as f32,
            camera.cy as f32,
        );
        let (min_d, max_d, trunc) = (
            config.min_depth_m as f32,
            config.max_depth_m as f32,
            config.truncation_m as f32,
        );
        let (band_min, band_per_depth) = (
            config.behind_band_m(0.0) as f32,
            (BAND_SIGMAS * config.depth_noise_rel) as f32,
        );
        let fill_row = |(v, coords): (usize, &mut Vec<BlockCoord>)| {
            coords.clear();
            if v % stride != 0 {
                return;
            }
            let row = &data[v * width..(v + 1) * width];
            let row_dir = col1 * ((v as f32 - cy) / fy) + col2;
            for u in (0..width).step_by(stride) {
                let d = row[u];
                if !(d >= min_d && d < max_d) {
                    continue;
                }
                let dir = col0 * ((u as f32 - cx) / fx) + row_dir;
                let z0 = (d - trunc).max(1e-6);
                let z1 = d + (band_per_depth * d).max(band_min).min(trunc);
                let a = origin + dir * z0;
                let b = origin + dir * z1;
                // Most rays' bands lie inside one block, the same as their neighbour's.
                let ca = BlockCoord::new(floor_i32(a.x), floor_i32(a.y), floor_i32(a.z));
                if coords.last() == Some(&ca)
                    && ca == BlockCoord::new(floor_i32(b.x), floor_i32(b.y), floor_i32(b.z))
                {
                    continue;
                }
                walk_cells(&a, &b, |c| {
                    // Neighbouring rays cross the same few blocks: a short look-back removes
                    // most duplicates before the hash map sees them.
                    let n = coords.len();
                    if !coords[n.saturating_sub(6)..].contains(&c) {
                        coords.push(c);
                    }
                });
            }
        };
        if config.parallel {
            self.row_coords
                .par_iter_mut()
                .enumerate()
                .for_each(fill_row);
        } else {
            self.row_coords.iter_mut().enumerate().for_each(fill_row);
        }

        let generation = self.generation;
        self.touched.clear();
        let mut allocated = 0;
        for coords in &self.row_coords {
            for &c in coords {
                let index = match self.index.get(&c) {
                    Some(&i) => i as usize,
                    None if !allocate_new => continue,
                    None => {
                        let i = self.blocks.len();
                        self.blocks.push(Arc::new(Block::new(c)));
                        self.touched_stamps.push(0);
                        self.index.insert(c, i as u32);
                        allocated += 1;
                        i
                    }
                };
                // The dedup stamp lives beside the block, not in it, so marking a block
                // touched never copies a block that a snapshot shares.
                let stamp = &mut self.touched_stamps[index];
                if *stamp != generation {
                    *stamp = generation;
                    self.touched.push(index as u32);
                }
            }
        }
        allocated
    }
}

/// The plane tangent to the observed surface at one pixel, in the camera frame: `[nx, ny, nz,
/// c]` with `n` a unit normal facing the camera, so that `n . p + c` is the signed distance of
/// a point `p` to the plane, positive on the camera's side. `c` is NaN where the pixel has no
/// reliable plane.
pub(crate) type PixelPlane = [f32; 4];

const NO_PLANE: PixelPlane = [0.0, 0.0, 0.0, f32::NAN];

/// Below this cosine of the angle between a pixel's ray and its plane normal (84 degrees) the
/// plane is not trusted: a pixel then spans ten or more pixel footprints along the ray, and
/// one pixel of depth error tilts the normal by tens of degrees. Such pixels fall back to the
/// z-depth difference (measured on the `edam synth` tube: a threshold of 0.02 or 0.3 both
/// raise the mean error, 0.0209 and 0.0196 against 0.0175 mm).
const MIN_PLANE_COS: f32 = 0.1;

/// A neighbour whose depth differs from the pixel's by more than this fraction of it is
/// across a depth discontinuity (an occluding edge), not on the same surface. A plane seen at
/// 85 degrees steps by `tan(85) / f`, 6 % per pixel at f = 192 px, so only silhouettes exceed
/// it.
const MAX_DEPTH_STEP_FRACTION: f32 = 0.1;

/// Two one-sided depth steps within this fraction of each other (plus
/// [`STEP_AGREEMENT_M`]) are the same surface: the central difference is used.
const STEP_AGREEMENT_FRACTION: f32 = 0.25;

/// Absolute slack of the step agreement, metres (half a step of the 0.02 mm depth PNGs).
const STEP_AGREEMENT_M: f32 = 1e-5;

/// Scratch buffers of [`fill_pixel_planes`], reused between frames.
#[derive(Clone, Default)]
pub(crate) struct PlaneScratch {
    /// The depth image with a one-pixel NaN border and NaN outside the depth range.
    padded: Vec<f32>,
    /// `(u - cx) / fx` per image column.
    ray_x: Vec<f32>,
}

/// Fills `planes` (resized to the image) with the tangent plane of every valid pixel of
/// `depth_m`: the normal is the cross product of the surface tangents along the image row and
/// column, chords between back-projected neighbours (pixel centres at integer coordinates).
fn fill_pixel_planes(
    planes: &mut Vec<PixelPlane>,
    scratch: &mut PlaneScratch,
    camera: &PinholeCamera,
    depth_m: &DepthImage,
    config: &TsdfConfig,
) {
    let width = depth_m.width() as usize;
    let height = depth_m.height() as usize;
    // Every entry is overwritten below: only a new size needs a reset.
    if planes.len() != width * height {
        planes.clear();
        planes.resize(width * height, NO_PLANE);
    }
    if width == 0 || height == 0 {
        return;
    }
    let (min_d, max_d) = (config.min_depth_m as f32, config.max_depth_m as f32);
    let padded_width = width + 2;
    // The border stays NaN; the interior is overwritten below.
    if scratch.padded.len() != padded_width * (height + 2) {
        scratch.padded.clear();
        scratch.padded.resize(padded_width * (height + 2), f32::NAN);
    }
    for (src, dst) in depth_m
        .data()
        .chunks_exact(width)
        .zip(scratch.padded.chunks_exact_mut(padded_width).skip(1))
    {
        for (d, out) in src.iter().zip(&mut dst[1..=width]) {
            *out = if *d >= min_d && *d < max_d {
                *d
            } else {
                f32::NAN
            };
        }
    }
    let (fx, fy, cx, cy) = (
        camera.fx as f32,
        camera.fy as f32,
        camera.cx as f32,
        camera.cy as f32,
    );
    scratch.ray_x.clear();
    scratch
        .ray_x
        .extend((0..width).map(|u| (u as f32 - cx) / fx));
    let frame = PlaneFrame {
        padded: &scratch.padded,
        padded_width,
        fx,
        fy,
        cy,
        ray_x: &scratch.ray_x,
    };
    // A row is ~1 us of work: bands of rows keep rayon's per-task cost small.
    let band = PLANE_ROWS_PER_TASK * width;
    let fill = |(k, rows): (usize, &mut [PixelPlane])| {
        for (j, row) in rows.chunks_mut(width).enumerate() {
            frame.row(k * PLANE_ROWS_PER_TASK + j, row);
        }
    };
    if config.parallel {
        planes.par_chunks_mut(band).enumerate().for_each(fill);
    } else {
        planes.chunks_mut(band).enumerate().for_each(fill);
    }
}

/// Image rows per rayon task of [`fill_pixel_planes`].
const PLANE_ROWS_PER_TASK: usize = 16;

/// What the pixel planes of one frame are computed from.
struct PlaneFrame<'a> {
    padded: &'a [f32],
    padded_width: usize,
    fx: f32,
    fy: f32,
    cy: f32,
    ray_x: &'a [f32],
}

impl PlaneFrame<'_> {
    /// The planes of image row `v`, without branches so that the compiler can vectorise it
    /// (NaN marks "no plane" and propagates).
    ///
    /// With the ray `r = (x, y, 1)` of a pixel of depth `d`, the chord to a neighbour one
    /// column over is `step r + span a`, `a = (1 / fx, 0, 0)` (see [`chord`]); along the
    /// column likewise with `b = (0, 1 / fy, 0)`. Their cross product, times `fx fy`, is
    /// `-(A, B, -(C + x A + y B))` with `A = fx step_u span_v`, `B = fy step_v span_u`,
    /// `C = span_u span_v > 0`, so the normal facing the camera is
    /// `(A, B, -(C + x A + y B)) / len`, its offset `-n . (d r) = d C / len` and its cosine to
    /// the ray `C / (len |r|)`.
    fn row(&self, v: usize, row: &mut [PixelPlane]) {
        let pw = self.padded_width;
        let y = (v as f32 - self.cy) / self.fy;
        let centre = (v + 1) * pw + 1;
        let cur = &self.padded[centre - 1..centre + row.len() + 1];
        let up = &self.padded[centre - pw..centre - pw + row.len()];
        let down = &self.padded[centre + pw..centre + pw + row.len()];
        let min_cos_sq = MIN_PLANE_COS * MIN_PLANE_COS;
        for (u, out) in row.iter_mut().enumerate() {
            let d = cur[u + 1];
            let (step_u, span_u) = chord(d, cur[u], cur[u + 2]);
            let (step_v, span_v) = chord(d, up[u], down[u]);
            let x = self.ray_x[u];
            let a = self.fx * step_u * span_v;
            let b = self.fy * step_v * span_u;
            let c = span_u * span_v;
            let nz = c + x * a + y * b;
            let len_sq = a * a + b * b + nz * nz;
            let ray_sq = x * x + y * y + 1.0;
            // Too grazing (cos < MIN_PLANE_COS, compared squared): no plane.
            let inv_len = if c * c >= min_cos_sq * len_sq * ray_sq {
                1.0 / len_sq.sqrt()
            } else {
                f32::NAN
            };
            *out = [a * inv_len, b * inv_len, -nz * inv_len, d * c * inv_len];
        }
    }
}

/// The chord of the surface along one image axis at a pixel of depth `d`, from its neighbours
/// `before` and `after` (NaN where invalid), as `(step, span)`: the chord is
/// `step * r + span * e` with `r` the pixel's ray and `e` one pixel along the axis at unit
/// depth. It is half the central chord where both depth steps agree (second order on smooth
/// surfaces), else the one-sided chord with the smaller step; NaN across a discontinuity on
/// both sides (or where `d` is NaN).
#[inline]
fn chord(d: f32, before: f32, after: f32) -> (f32, f32) {
    let max_step = MAX_DEPTH_STEP_FRACTION * d;
    let (sb, sa) = ((d - before).abs(), (after - d).abs());
    // NaN steps compare false, so an invalid neighbour is never chosen.
    let ok_b = sb < max_step;
    let ok_a = sa < max_step;
    let agree = (sa - sb).abs() <= STEP_AGREEMENT_FRACTION * sa.max(sb) + STEP_AGREEMENT_M;
    let central = ok_a && ok_b && agree;
    let use_before = ok_b && !(ok_a && sa < sb);
    // p_after - p_before = (after - before) r + (after + before) e; p - p_before =
    // (d - before) r + before e; p_after - p = (after - d) r + after e.
    let (step, span) = if central {
        (0.5 * (after - before), 0.5 * (after + before))
    } else if use_before {
        (d - before, before)
    } else {
        (after - d, after)
    };
    if ok_a || ok_b {
        (step, span)
    } else {
        (f32::NAN, f32::NAN)
    }
}

/// Index of voxel `(i, j, k)` inside a block.
#[inline]
pub(crate) const fn local_index(i: usize, j: usize, k: usize) -> usize {
    i + BLOCK_SIDE * (j + BLOCK_SIDE * k)
}

fn check_pose(pose: &Pose) -> Result<(), FusionError> {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    if t.iter().chain(q.iter()).all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(FusionError::NonFinitePose {
            translation: [t.x, t.y, t.z],
            quaternion: [q.x, q.y, q.z, q.w],
        })
    }
}

fn check_size(
    what: &'static str,
    camera: &PinholeCamera,
    width: u32,
    height: u32,
) -> Result<(), FusionError> {
    if (width, height) == (camera.width, camera.height) {
        Ok(())
    } else {
        Err(FusionError::ImageSize {
            what,
            expected_width: camera.width,
            expected_height: camera.height,
            got_width: width,
            got_height: height,
        })
    }
}

/// `floor` as an integer, without the libm call (`f32::floor` is not inlined without SSE4.1).
#[inline]
fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    t - ((t as f32) > x) as i32
}

/// Visits the unit grid cells crossed by the segment `a -> b` (3-D DDA, Amanatides and Woo
/// 1987), `a`'s cell first.
#[inline]
fn walk_cells(a: &Vector3<f32>, b: &Vector3<f32>, mut visit: impl FnMut(BlockCoord)) {
    let mut cell = [floor_i32(a.x), floor_i32(a.y), floor_i32(a.z)];
    let end = [floor_i32(b.x), floor_i32(b.y), floor_i32(b.z)];
    visit(BlockCoord::new(cell[0], cell[1], cell[2]));
    if cell == end {
        return;
    }
    let dir = b - a;
    let mut step = [0i32; 3];
    let mut t_max = [f32::INFINITY; 3];
    let mut t_delta = [f32::INFINITY; 3];
    for axis in 0..3 {
        let d = dir[axis];
        if d > 0.0 {
            step[axis] = 1;
            t_max[axis] = (cell[axis] as f32 + 1.0 - a[axis]) / d;
            t_delta[axis] = 1.0 / d;
        } else if d < 0.0 {
            step[axis] = -1;
            t_max[axis] = (a[axis] - cell[axis] as f32) / -d;
            t_delta[axis] = -1.0 / d;
        }
    }
    // A band segment spans a few blocks; the bound only guards against degenerate input.
    for _ in 0..64 {
        let axis = if t_max[0] <= t_max[1] && t_max[0] <= t_max[2] {
            0
        } else if t_max[1] <= t_max[2] {
            1
        } else {
            2
        };
        if t_max[axis] > 1.0 {
            break;
        }
        cell[axis] += step[axis];
        t_max[axis] += t_delta[axis];
        visit(BlockCoord::new(cell[0], cell[1], cell[2]));
        if cell == end {
            break;
        }
    }
}

/// Updates the voxels of one block from the frame; returns how many changed.
fn update_block(block: &mut Block, ctx: &FrameContext<'_>) -> usize {
    let side = BLOCK_SIDE as i32;
    let origin = Vector3::new(
        (block.coord.x * side) as f32,
        (block.coord.y * side) as f32,
        (block.coord.z * side) as f32,
    ) * ctx.voxel_size_m;
    let r = &ctx.camera_from_world_rotation;
    let base = r * origin + ctx.camera_from_world_translation;
    let step_x: Vector3<f32> = r.column(0) * ctx.voxel_size_m;
    let step_y: Vector3<f32> = r.column(1) * ctx.voxel_size_m;
    let step_z: Vector3<f32> = r.column(2) * ctx.voxel_size_m;
    let inv_trunc = 1.0 / ctx.truncation_m;
    let width_f = ctx.width as f32;
    let height_f = ctx.height as f32;
    let mut updated = 0;
    let mut signs = 0u8;
    for k in 0..BLOCK_SIDE {
        for j in 0..BLOCK_SIDE {
            let row_start = base + step_y * j as f32 + step_z * k as f32;
            for i in 0..BLOCK_SIDE {
                let p = row_start + step_x * i as f32;
                if p.z <= 0.0 {
                    continue;
                }
                let inv_z = 1.0 / p.z;
                let u = ctx.fx * p.x * inv_z + ctx.cx;
                let v = ctx.fy * p.y * inv_z + ctx.cy;
                // Round to nearest: pixel n covers [n - 0.5, n + 0.5). NaN fails the tests.
                if !(u >= -0.5 && u < width_f - 0.5 && v >= -0.5 && v < height_f - 0.5) {
                    continue;
                }
                let pixel = (v + 0.5) as usize * ctx.width + (u + 0.5) as usize;
                let d = ctx.depth_m[pixel];
                if !(d >= ctx.min_depth_m && d < ctx.max_depth_m) {
                    continue;
                }
                let along_z = d - p.z;
                let band = (ctx.behind_band_per_depth * d)
                    .max(ctx.behind_band_min_m)
                    .min(ctx.truncation_m);
                if along_z < -band {
                    continue;
                }
                let sdf = match ctx.sdf_mode {
                    SdfMode::AlongZ => along_z,
                    SdfMode::AlongRay => along_z * p.norm() * inv_z,
                    SdfMode::PointToPlane => {
                        let [nx, ny, nz, c] = ctx.planes[pixel];
                        if c.is_nan() {
                            along_z
                        } else {
                            nx * p.x + ny * p.y + nz * p.z + c
                        }
                    }
                };
                if sdf < -ctx.truncation_m {
                    continue;
                }
                let tsdf = (sdf * inv_trunc).min(1.0);
                // Behind the surface the projective distance is least trustworthy (at grazing
                // angles a voxel just inside is "far" behind along the ray): its weight drops
                // linearly from 1 at one voxel behind to 0 at one truncation (voxblox).
                let w_obs = if sdf < -ctx.voxel_size_m {
                    (ctx.truncation_m + sdf) / (ctx.truncation_m - ctx.voxel_size_m)
                } else {
                    1.0
                };
                if w_obs <= 0.0 {
                    continue;
                }
                let idx = local_index(i, j, k);
                let w = block.weight[idx];
                if ctx.deintegrate {
                    if w <= 0.0 {
                        continue;
                    }
                    let new_w = w - w_obs;
                    // Below a thousandth of an observation the voxel was this frame's alone
                    // (round-off, or a residue of the cap): unobserved again.
                    if new_w <= 1e-3 {
                        block.tsdf[idx] = 1.0;
                        block.weight[idx] = 0.0;
                        block.color[idx] = [0; 3];
                    } else {
                        block.tsdf[idx] =
                            ((block.tsdf[idx] * w - tsdf * w_obs) / new_w).clamp(-1.0, 1.0);
                        if let Some(colors) = ctx.color {
                            let c_obs = colors[pixel];
                            let c = &mut block.color[idx];
                            for ch in 0..3 {
                                let v = (c[ch] as f32 * w - c_obs[ch] as f32 * w_obs) / new_w;
                                c[ch] = (v.clamp(0.0, 255.0) + 0.5) as u8;
                            }
                        }
                        block.weight[idx] = new_w;
                        signs |= sign_bit(block.tsdf[idx]);
                    }
                    updated += 1;
                    continue;
                }
                let new_w = w + w_obs;
                block.tsdf[idx] = (block.tsdf[idx] * w + tsdf * w_obs) / new_w;
                if let Some(colors) = ctx.color {
                    let c_new = colors[pixel];
                    let c = &mut block.color[idx];
                    for ch in 0..3 {
                        let avg = (c[ch] as f32 * w + c_new[ch] as f32 * w_obs) / new_w;
                        c[ch] = (avg + 0.5) as u8;
                    }
                }
                block.weight[idx] = new_w.min(ctx.max_weight);
                signs |= sign_bit(block.tsdf[idx]);
                updated += 1;
            }
        }
    }
    block.sign_bits |= signs;
    if updated > 0 {
        block.modified_generation = ctx.generation;
    }
    updated
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::test_scene::{plane_depth, test_camera};

    #[test]
    fn fast_floor_matches_floor() {
        for x in [-2.5f32, -2.0, -0.1, 0.0, 0.3, 1.0, 7.99, -7.99] {
            assert_eq!(floor_i32(x), x.floor() as i32, "{x}");
        }
    }

    #[test]
    fn dda_visits_contiguous_cells() {
        let a = Vector3::new(0.2f32, 0.3, 0.1);
        let b = Vector3::new(2.7f32, -1.4, 0.9);
        let mut cells = Vec::new();
        walk_cells(&a, &b, |c| cells.push(c));
        assert_eq!(cells.first(), Some(&BlockCoord::new(0, 0, 0)));
        assert_eq!(cells.last(), Some(&BlockCoord::new(2, -2, 0)));
        for w in cells.windows(2) {
            let d = (w[1].x - w[0].x).abs() + (w[1].y - w[0].y).abs() + (w[1].z - w[0].z).abs();
            assert_eq!(d, 1, "face-connected steps: {cells:?}");
        }
    }

    #[test]
    fn rejects_bad_input_without_change() {
        let camera = test_camera();
        let mut volume = TsdfVolume::new(TsdfConfig::default()).expect("valid");
        let depth = plane_depth(&camera, 0.05);
        let mut nan_pose = Pose::identity();
        nan_pose.translation.vector.x = f64::NAN;
        assert!(matches!(
            volume.integrate(&camera, &nan_pose, &depth, None),
            Err(FusionError::NonFinitePose { .. })
        ));
        let small = DepthImage::new(10, 10, 0.05);
        let err = volume
            .integrate(&camera, &Pose::identity(), &small, None)
            .unwrap_err();
        assert!(matches!(err, FusionError::ImageSize { what: "depth", .. }));
        assert!(err.to_string().contains("10x10"), "{err}");
        let color = Rgb8Image::new(3, 3, [0; 3]);
        assert!(matches!(
            volume.integrate(&camera, &Pose::identity(), &depth, Some(&color)),
            Err(FusionError::ImageSize { what: "colour", .. })
        ));
        assert_eq!(volume.block_count(), 0);
        assert_eq!(volume.generation(), 0);
    }

    #[test]
    fn rejects_bad_config() {
        for config in [
            TsdfConfig {
                voxel_size_m: 0.0,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                voxel_size_m: f64::NAN,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                truncation_m: 0.0001,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                max_weight: 0.0,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                behind_band_voxels: 0.5,
                ..TsdfConfig::default()
            },
            TsdfConfig {
                depth_noise_rel: -0.01,
                ..TsdfConfig::default()
            },
        ] {
            assert!(matches!(
                TsdfVolume::new(config),
                Err(FusionError::InvalidConfig { .. })
            ));
        }
        let err = TsdfVolume::new(TsdfConfig {
            voxel_size_m: 0.0,
            ..TsdfConfig::default()
        })
        .unwrap_err();
        assert!(err.to_string().contains("voxel_size_m"), "{err}");
    }

    #[test]
    fn plane_gives_exact_signed_distance_and_capped_weight() {
        // A fronto-parallel plane at z = 50 mm seen from the origin: along z the signed
        // distance of a voxel at z is exactly 0.05 - z, independent of the pixel rounding, and
        // so is its distance to the plane (every pixel's tangent plane is the plane itself).
        let camera = test_camera();
        for sdf_mode in [SdfMode::PointToPlane, SdfMode::AlongZ] {
            let config = TsdfConfig {
                voxel_size_m: 0.002,
                truncation_m: 0.006,
                max_weight: 3.0,
                behind_band_voxels: 1.5,
                depth_noise_rel: 0.0,
                sdf_mode,
                parallel: false,
                ..TsdfConfig::default()
            };
            let mut volume = TsdfVolume::new(config).expect("valid");
            let depth = plane_depth(&camera, 0.05);
            for _ in 0..5 {
                volume
                    .integrate(&camera, &Pose::identity(), &depth, None)
                    .expect("integrates");
            }
            // Voxel (0, 0, 24) has its centre at z = 48 mm: 2 mm in front = 1/3 truncation.
            let (tsdf, weight) = volume.voxel([0, 0, 24]).expect("allocated");
            assert!((tsdf - 1.0 / 3.0).abs() < 1e-5, "{sdf_mode:?}: tsdf {tsdf}");
            assert_eq!(weight, 3.0, "weight capped at max_weight");
            // Far in front the value saturates at 1.
            let (tsdf_far, _) = volume.voxel([0, 0, 21]).expect("allocated");
            assert_eq!(tsdf_far, 1.0);
            // One voxel behind: -1/3, full weight.
            let (tsdf_behind, weight_behind) = volume.voxel([0, 0, 26]).expect("allocated");
            assert!((tsdf_behind + 1.0 / 3.0).abs() < 1e-5, "tsdf {tsdf_behind}");
            assert_eq!(weight_behind, 3.0);
            // Two voxels behind is beyond the 1.5-voxel band: not observed.
            assert!(volume.voxel([0, 0, 27]).is_none_or(|(_, w)| w == 0.0));
        }
        // With the band as wide as the truncation (the classic TSDF) it is observed, with the
        // weight drop-off behind the surface: (6 - 4) / (6 - 2) = 1/2 per frame.
        let mut volume = TsdfVolume::new(TsdfConfig {
            voxel_size_m: 0.002,
            truncation_m: 0.006,
            behind_band_voxels: 3.0,
            sdf_mode: SdfMode::AlongZ,
            parallel: false,
            ..TsdfConfig::default()
        })
        .expect("valid");
        for _ in 0..2 {
            volume
                .integrate(
                    &camera,
                    &Pose::identity(),
                    &plane_depth(&camera, 0.05),
                    None,
                )
                .expect("integrates");
        }
        let (tsdf_behind, weight_behind) = volume.voxel([0, 0, 27]).expect("allocated");
        assert!((tsdf_behind + 2.0 / 3.0).abs() < 1e-5, "tsdf {tsdf_behind}");
        assert!((weight_behind - 1.0).abs() < 1e-6, "weight {weight_behind}");
        // Beyond one truncation behind the surface nothing is observed.
        assert!(volume.voxel([0, 0, 29]).is_none_or(|(_, w)| w == 0.0));
    }

    #[test]
    fn behind_band_widens_with_the_depth_error() {
        let config = TsdfConfig {
            voxel_size_m: 0.002,
            truncation_m: 0.006,
            behind_band_voxels: 1.5,
            depth_noise_rel: 0.02,
            parallel: false,
            ..TsdfConfig::default()
        };
        // 1.5 voxels = 3 mm up to 50 mm (3 x 2 % x 50 mm), then wider, at most a truncation.
        assert!((config.behind_band_m(0.02) - 0.003).abs() < 1e-12);
        assert!((config.behind_band_m(0.08) - 0.0048).abs() < 1e-12);
        assert!((config.behind_band_m(0.2) - 0.006).abs() < 1e-12);
        // A plane at 80 mm: the voxel 4 mm behind it is inside the 4.8 mm band.
        let camera = test_camera();
        let mut volume = TsdfVolume::new(config).expect("valid");
        volume
            .integrate(
                &camera,
                &Pose::identity(),
                &plane_depth(&camera, 0.08),
                None,
            )
            .expect("integrates");
        let (tsdf, weight) = volume.voxel([0, 0, 42]).expect("allocated");
        assert!((tsdf + 2.0 / 3.0).abs() < 1e-5, "tsdf {tsdf}");
        assert!(weight > 0.0);
        // 6 mm behind is beyond it.
        assert!(volume.voxel([0, 0, 43]).is_none_or(|(_, w)| w == 0.0));
    }

    #[test]
    fn weight_cap_lets_the_map_adapt() {
        // With a cap of 4 the running average is an exponential filter with factor 4/5 per
        // frame: after the plane moves, the old value fades geometrically.
        let camera = test_camera();
        let config = TsdfConfig {
            voxel_size_m: 0.002,
            truncation_m: 0.006,
            max_weight: 4.0,
            parallel: false,
            ..TsdfConfig::default()
        };
        let mut volume = TsdfVolume::new(config).expect("valid");
        for _ in 0..20 {
            volume
                .integrate(
                    &camera,
                    &Pose::identity(),
                    &plane_depth(&camera, 0.05),
                    None,
                )
                .expect("integrates");
        }
        for _ in 0..20 {
            volume
                .integrate(
                    &camera,
                    &Pose::identity(),
                    &plane_depth(&camera, 0.052),
                    None,
                )
                .expect("integrates");
        }
        // Voxel z = 50 mm: 2 mm in front of the new plane = 1/3; old value was 0.
        let (tsdf, _) = volume.voxel([0, 0, 25]).expect("allocated");
        let expected = 1.0 / 3.0 * (1.0 - (0.8f32).powi(20));
        assert!((tsdf - expected).abs() < 1e-4, "{tsdf} vs {expected}");
    }

    #[test]
    fn parallel_and_serial_agree() {
        // A sphere, so that the pixel planes of the exact-depth mode vary across the image.
        let camera = test_camera();
        let pose = Pose::new(
            Vector3::new(0.001, -0.002, 0.0),
            Vector3::new(0.1, 0.05, 0.0),
        );
        let depth = crate::fusion::test_scene::sphere_depth(
            &camera,
            &pose,
            &Vector3::new(0.002, -0.001, 0.05),
            0.02,
        );
        for base in [TsdfConfig::default(), TsdfConfig::default().exact_depth()] {
            let mut results = Vec::new();
            for parallel in [false, true] {
                let mut volume = TsdfVolume::new(TsdfConfig { parallel, ..base }).expect("valid");
                volume.integrate(&camera, &pose, &depth, None).expect("ok");
                let mut voxels: Vec<(BlockCoord, Vec<u32>)> = volume
                    .blocks()
                    .iter()
                    .map(|b| (b.coord, b.tsdf.iter().map(|t| t.to_bits()).collect()))
                    .collect();
                voxels.sort_by_key(|(c, _)| *c);
                results.push(voxels);
            }
            assert!(!results[0].is_empty());
            assert_eq!(results[0], results[1], "{:?}", base.sdf_mode);
        }
    }
}
