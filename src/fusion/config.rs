//! Configuration of the TSDF volume.

use super::FusionError;

/// Which distance the projective signed distance measures.
///
/// All three have the same zero level along each pixel's ray; they differ in the magnitude
/// off the surface, which matters wherever the TSDF averages views seen at different angles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SdfMode {
    /// `sdf = depth_m - z`: the difference of z-depths along the optical axis (Open3D,
    /// KinectFusion). Cheapest; at a view angle `theta` to the surface normal it is about
    /// `1 / cos(theta)` times the true distance, and it uses the depth of the nearest pixel
    /// centre, not of the voxel's exact projection.
    AlongZ,
    /// `sdf = (depth_m - z) * |point_in_camera| / z`: the distance along the viewing ray
    /// (voxblox). Same zero level, larger magnitude off-axis, so the band is slightly thinner.
    AlongRay,
    /// The signed distance of the voxel centre to the plane tangent to the observed surface
    /// at the pixel (normal from the depth image's neighbouring pixels): close to the true
    /// (Euclidean) distance at any view angle, and exact to sub-pixel position on a planar
    /// patch (Bylow et al., RSS 2013, "point-to-plane"). Falls back to [`SdfMode::AlongZ`]
    /// where the pixel has no reliable plane (a depth discontinuity on both sides, an image
    /// border or a view within about 6 degrees of grazing). For exact depth (synthetic or
    /// ground truth) with `depth_noise_rel = 0`: with noisy depth its normals are noisy, and
    /// with a wide behind-surface band the small plane distances behind grazing surfaces
    /// make phantom surfaces (see the [module docs](super)).
    PointToPlane,
}

/// Standard deviations of the depth error that the behind-surface band covers.
pub const BAND_SIGMAS: f64 = 3.0;

/// Parameters of a [`TsdfVolume`](super::TsdfVolume).
///
/// The `Default` is EDaM's setting for endoscopy (1 mm voxels, 5 mm truncation), a maximum
/// depth of 0.3 m (the 300 mm saturation of EDaM's depth), a weight cap of 64 observations,
/// allocation from every second pixel, z-depth signed distances, a behind-surface band of
/// two voxels or three standard deviations of a 2 % depth error, and rayon parallelism on.
/// [`TsdfConfig::exact_depth`] is the setting for exact (synthetic, ground-truth) depth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TsdfConfig {
    /// Edge of one voxel, metres (default 0.001).
    pub voxel_size_m: f64,
    /// Truncation distance of the signed distance, metres (default 0.005). Must be at least
    /// one voxel so that every zero crossing has samples on both sides.
    pub truncation_m: f64,
    /// Depth pixels closer than this are ignored, metres (default 0.0).
    pub min_depth_m: f64,
    /// Depth pixels at or beyond this are ignored, metres (default 0.3: EDaM saturates its
    /// depth at 300 mm, so a saturated pixel is "unknown", not a far wall).
    pub max_depth_m: f64,
    /// Cap of the per-voxel weight, in observations (default 64). A capped running average
    /// forgets old observations exponentially, so the map keeps adapting to tissue motion and
    /// pose corrections.
    pub max_weight: f32,
    /// Allocation casts the rays of every `allocation_stride_px`-th pixel in both directions
    /// (default 2; 1 = every pixel; Open3D's `ScalableTSDFVolume` uses 4). A block of 8 voxels
    /// spans 10 or more pixels at endoscopic depths (8 mm at 0.3 m is 10 pixels at f = 383),
    /// so a stride of 2 misses at most slivers of the band narrower than two pixel footprints
    /// (0.4 mm at 80 mm), and allocation costs a quarter. The voxel update itself always uses
    /// every pixel.
    pub allocation_stride_px: u32,
    /// Signed distance convention (default [`SdfMode::AlongZ`]).
    pub sdf_mode: SdfMode,
    /// The behind-surface band is at least this many voxel edges (default 2, at least 1).
    /// Voxels farther behind the observed depth (along z, `z - depth_m`) than the band are
    /// not updated: behind the observed surface a depth image says nothing, and a voxel there
    /// may be tissue or the free space hidden behind a fold. Updating it as "inside" up to a
    /// whole truncation (5 mm, 10 voxels at 0.5 mm) writes phantom surfaces behind every
    /// occluding edge; with exact depth the zero crossing needs only the first voxel or two
    /// behind the surface. See [`TsdfConfig::behind_band_m`].
    pub behind_band_voxels: f64,
    /// Relative standard deviation of the depth, `sigma(depth) / depth` (default 0.02; 0 for
    /// exact depth). The behind-surface band widens to three of these standard deviations:
    /// a frame whose depth errs by more than the band is otherwise left out of the voxels
    /// behind the true surface while still carving them as free space, which pushes the
    /// surface back and tears holes (measured on the `edam synth` tube with 1 % depth noise
    /// and 1 % per-frame scale errors, 0.5 mm voxels: mean error 0.19 mm with the whole
    /// truncation behind, 0.87 mm with a fixed two-voxel band, 0.18 mm with this rule).
    pub depth_noise_rel: f64,
    /// Use rayon over blocks (default true). False runs everything on the calling thread, for
    /// deterministic tests and single-thread benchmarks (results are identical either way).
    pub parallel: bool,
}

impl Default for TsdfConfig {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.001,
            truncation_m: 0.005,
            min_depth_m: 0.0,
            max_depth_m: 0.3,
            max_weight: 64.0,
            allocation_stride_px: 2,
            sdf_mode: SdfMode::AlongZ,
            behind_band_voxels: 2.0,
            depth_noise_rel: 0.02,
            parallel: true,
        }
    }
}

impl TsdfConfig {
    /// The setting for exact depth (synthetic or ground truth): point-to-plane distances and
    /// a two-voxel behind-surface band at every depth; the other fields are kept.
    pub fn exact_depth(self) -> Self {
        Self {
            sdf_mode: SdfMode::PointToPlane,
            behind_band_voxels: 2.0,
            depth_noise_rel: 0.0,
            ..self
        }
    }

    /// The behind-surface band for an observed depth, metres: `behind_band_voxels` voxel
    /// edges or `3 depth_noise_rel depth_m`, whichever is wider, at most one truncation.
    pub fn behind_band_m(&self, depth_m: f64) -> f64 {
        (self.behind_band_voxels * self.voxel_size_m)
            .max(BAND_SIGMAS * self.depth_noise_rel * depth_m)
            .min(self.truncation_m)
    }

    /// Checks every field; the error names the field and what was expected.
    pub fn validate(&self) -> Result<(), FusionError> {
        let bad = |name: &'static str, value: f64, expected: &'static str| {
            Err(FusionError::InvalidConfig {
                name,
                value,
                expected,
            })
        };
        if !(self.voxel_size_m.is_finite() && self.voxel_size_m > 0.0) {
            return bad(
                "voxel_size_m",
                self.voxel_size_m,
                "a finite voxel size > 0 m",
            );
        }
        if !(self.truncation_m.is_finite() && self.truncation_m >= self.voxel_size_m) {
            return bad(
                "truncation_m",
                self.truncation_m,
                "a finite truncation >= voxel_size_m",
            );
        }
        if !(self.min_depth_m.is_finite() && self.min_depth_m >= 0.0) {
            return bad("min_depth_m", self.min_depth_m, "a finite depth >= 0 m");
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > self.min_depth_m) {
            return bad(
                "max_depth_m",
                self.max_depth_m,
                "a finite depth > min_depth_m",
            );
        }
        if !(self.max_weight.is_finite() && self.max_weight >= 1.0) {
            return bad(
                "max_weight",
                self.max_weight as f64,
                "a finite weight cap >= 1 observation",
            );
        }
        if !(self.behind_band_voxels.is_finite() && self.behind_band_voxels >= 1.0) {
            return bad(
                "behind_band_voxels",
                self.behind_band_voxels,
                "a finite band of at least 1 voxel",
            );
        }
        if !(self.depth_noise_rel.is_finite() && self.depth_noise_rel >= 0.0) {
            return bad(
                "depth_noise_rel",
                self.depth_noise_rel,
                "a finite relative depth error >= 0",
            );
        }
        if self.allocation_stride_px == 0 {
            return bad("allocation_stride_px", 0.0, "a pixel stride of at least 1");
        }
        Ok(())
    }
}
