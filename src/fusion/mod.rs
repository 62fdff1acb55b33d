//! Voxel-hashed TSDF fusion, incremental marching cubes and streamable mesh chunks.
//!
//! # The map
//! Space is cut into voxels of edge `voxel_size_m`; voxel `g = (gx, gy, gz)` (integers) has its
//! centre at `g * voxel_size_m` in the world frame. Voxels are stored in blocks of 8^3
//! ([`BLOCK_SIDE`]), kept in a hash map keyed by the block coordinate `floor(g / 8)`, as in
//! voxel hashing (Niessner et al., SIGGRAPH Asia 2013), voxblox (Oleynikova et al., IROS 2017),
//! nvblox and Open3D's `VoxelBlockGrid`. Only blocks near an observed surface are allocated, so
//! memory grows with the observed surface area, not with the bounding box.
//!
//! Each voxel holds a truncated signed distance `tsdf` in units of the truncation distance
//! (`[-1, 1]`, positive in front of the surface, in free space), a weight and an RGB colour.
//!
//! # Integration (Curless and Levoy, SIGGRAPH 1996; KinectFusion, ISMAR 2011)
//! For a depth image with pose `world_from_camera`:
//! 1. *Allocation*: every valid depth pixel (finite, `min_depth_m <= d < max_depth_m`) casts
//!    the segment of its ray between z-depths `d - truncation_m` and `d + band(d)`, the
//!    behind-surface band ([`TsdfConfig::behind_band_m`]); every block that segment crosses is
//!    allocated (3-D DDA, Amanatides and Woo 1987). These are the blocks in the frustum near
//!    the observed surface; only they are updated.
//! 2. *Pixel planes* (only for [`SdfMode::PointToPlane`]): every valid pixel gets the plane
//!    tangent to the observed surface, its normal the cross product of the surface chords
//!    along the image row and column (back-projected neighbours; central where both sides
//!    agree, else the side with the smaller depth step, none across a discontinuity on both
//!    sides or within 6 degrees of grazing).
//! 3. *Update* (rayon over blocks): each voxel centre `p` is moved to the camera frame and
//!    projected with [`PinholeCamera::project`](crate::geometry::PinholeCamera::project). The
//!    pixel is chosen by **rounding to nearest**, with pixel centres at integer coordinates:
//!    pixel `(u, v)` covers `[u - 0.5, u + 0.5)`. (Truncating with `floor`, as some
//!    implementations do, shifts the map by half a pixel.) With the pixel's depth `d` and the
//!    voxel's z-depth `z`, a voxel more than the band behind the surface (`z - d > band(d)`)
//!    is left alone: it is occluded, not observed. The signed distance is `d - z`
//!    ([`SdfMode::AlongZ`], the default), `(d - z) |p| / z` along the ray
//!    ([`SdfMode::AlongRay`]) or the distance of `p` to the pixel's tangent plane
//!    ([`SdfMode::PointToPlane`], Bylow et al., RSS 2013; `d - z` where a pixel has no
//!    plane). Voxels more than one truncation behind are left alone too. Otherwise
//!    `tsdf = min(sdf / truncation_m, 1)` enters a weighted running average. The
//!    observation weight is 1 in front of the surface and drops linearly from 1 at one voxel
//!    behind it to 0 at one truncation behind it (the "drop-off" of voxblox). The accumulated
//!    weight is capped at `max_weight`, so old observations fade out exponentially and the
//!    map keeps adapting.
//!
//! # The behind-surface band and the tangent plane
//! Behind the observed surface a depth image says nothing: a voxel there may be tissue or
//! the free space hidden behind an occluding edge (a haustral fold, seen from the front
//! only). The classic band of a whole truncation (5 mm, ten voxels at 0.5 mm) marks that
//! free space as "inside", and marching cubes puts phantom surfaces where it meets the free
//! space seen past the edge. With exact depth the zero crossing needs only the first voxel or
//! two behind the surface. With noisy depth the band must also cover the depth error: a frame
//! that sees the surface a little in front of where it is would otherwise not count for the
//! voxels behind the true surface, while frames that see it behind still carve them as free
//! space, and the surface is pushed back and torn. Hence `band(d) = clamp(max(
//! behind_band_voxels voxel, 3 depth_noise_rel d), truncation)`: two voxels where the depth
//! error allows, wider where the expected error (default 2 % of the depth) is larger.
//!
//! The z-depth difference is `1 / cos(theta)` times the true distance at a view angle
//! `theta`, and it reads the depth of the nearest pixel centre, which at grazing angles is
//! off by up to half a pixel times the depth slope. Views at different angles then disagree
//! on the *scale* of the distance, and wherever the views that reach the voxels on the two
//! sides of the surface differ (the behind side is cut by the band), the zero crossing
//! moves. The tangent plane gives the true scale at the voxel's sub-pixel position (a
//! cylinder seen from inside, 0.5 mm voxels: mean error 0.018 mm with the classic z-depth
//! TSDF, 0.0006 mm point-to-plane). It needs exact depth and a narrow band: depth noise tilts
//! the normals, and behind a grazing surface the plane distance stays small far along the
//! ray, so a wide band fills the shadow of every fold with "just inside" voxels.
//! [`TsdfConfig::exact_depth`] is that setting.
//!
//! Measured on `edam synth --frames 300` (tube, GT depth and poses, 5 mm truncation), mean
//! accuracy (estimate to GT, `edam eval mesh --seen-radius-mm 2`) at 0.5 / 1 mm voxels: the
//! classic TSDF 0.058 / 0.053 mm, the default 0.041 / 0.039 mm, `exact_depth` 0.019 / 0.029
//! mm. With 1 % depth noise and 1 % per-frame scale errors added: classic 0.187 / 0.138 mm,
//! default 0.176 / 0.128 mm (and `exact_depth`, wrongly used there, 0.88 / 0.31 mm).
//!
//! # Meshing
//! Marching cubes (Lorensen and Cline, SIGGRAPH 1987) runs on the lattice of voxel centres. The
//! cube owned by voxel `g` has corners `g + {0,1}^3`; a surface vertex lies on the lattice edge
//! from voxel `g` to `g + e_axis` and is owned by its *lowest* endpoint `g`, so each vertex is
//! computed once and shared by every cube (and block) that touches the edge, across block
//! borders: the full mesh has no duplicate vertices. The triangle table is derived at compile
//! time from a face rule (see [`marching_cubes`]) that makes the surface watertight. Normals
//! are the normalised TSDF gradient (central differences), interpolated along the edge like the
//! position and the colour.
//!
//! Meshing is incremental: every block remembers the integration (the volume's *generation*)
//! that last changed it, and [`ChunkMesher`] re-meshes only the chunks (cubes of
//! `chunk_size_blocks^3` blocks) whose triangles can depend on a changed block, giving each a
//! version counter, for streaming to viewers.
//!
//! # Persistence
//! [`TsdfVolume::to_bytes`] / [`TsdfVolume::from_bytes`] serialise the whole map with a magic,
//! a format version, explicit lengths and a checksum; a truncated or foreign file is refused,
//! never half-loaded. Writing the bytes to a file is the caller's business (`io`, `cli`).

pub mod chunks;
pub mod config;
pub mod marching_cubes;
pub mod poses;
pub mod raycast;
pub mod reintegrate;
pub mod serialize;
pub mod snapshot;
pub mod volume;

#[cfg(test)]
pub(crate) mod test_scene;
#[cfg(test)]
mod tests;

pub use chunks::{ChunkId, ChunkMesher, MeshChunk, merge_chunks};
pub use config::{SdfMode, TsdfConfig};
pub use poses::{match_poses_to_frames, require_pose_for_every_frame};
pub use reintegrate::{
    KeyframeStore, ReintegrationConfig, ReintegrationStats, ReintegrationTotals,
};
pub use volume::{
    BLOCK_SIDE, BlockCoord, FrozenVolume, IntegrationStats, TsdfVolume, VOXELS_PER_BLOCK,
};

use thiserror::Error;

/// Errors of the fusion module.
#[derive(Debug, Error, PartialEq)]
pub enum FusionError {
    /// A configuration value is out of range.
    #[error("invalid fusion parameter {name} = {value}: expected {expected}")]
    InvalidConfig {
        /// Field name.
        name: &'static str,
        /// The offending value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// The pose has a NaN or infinite entry.
    #[error(
        "world_from_camera pose is not finite (translation {translation:?}, rotation quaternion {quaternion:?})"
    )]
    NonFinitePose {
        /// Translation, metres.
        translation: [f64; 3],
        /// Unit quaternion `[x, y, z, w]`.
        quaternion: [f64; 4],
    },
    /// An image does not match the camera.
    #[error(
        "{what} is {got_width}x{got_height}, expected the camera's {expected_width}x{expected_height}"
    )]
    ImageSize {
        /// Which image (`depth` or `colour`).
        what: &'static str,
        /// Camera width.
        expected_width: u32,
        /// Camera height.
        expected_height: u32,
        /// Image width.
        got_width: u32,
        /// Image height.
        got_height: u32,
    },
    /// A chunk size of zero blocks.
    #[error("chunk_size_blocks = {got}: expected at least 1 block")]
    InvalidChunkSize {
        /// The offending size.
        got: u32,
    },
    /// A frame has no pose in the trajectory.
    #[error(
        "frame {frame} (t = {timestamp_s:.6} s) has no pose within {tolerance_s} s: the trajectory has {poses} poses from {first_pose_s:.6} to {last_pose_s:.6} s (shorter than the sequence?)"
    )]
    MissingPose {
        /// Frame index in the sequence.
        frame: usize,
        /// The frame's time stamp, seconds.
        timestamp_s: f64,
        /// Largest accepted time difference, seconds.
        tolerance_s: f64,
        /// Number of poses in the trajectory.
        poses: usize,
        /// First pose time, seconds.
        first_pose_s: f64,
        /// Last pose time, seconds.
        last_pose_s: f64,
    },
    /// A serialised map could not be read.
    #[error(transparent)]
    Map(#[from] serialize::MapFormatError),
}
