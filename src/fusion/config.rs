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
    /// border or a view within about 6 degrees of grazing). The default.
    PointToPlane,
}

/// Parameters of a [`TsdfVolume`](super::TsdfVolume).
///
/// The `Default` is EDaM's setting for endoscopy (1 mm voxels, 5 mm truncation), a maximum
/// depth of 0.3 m (the 300 mm saturation of EDaM's depth), a weight cap of 64 observations,
/// allocation from every second pixel, point-to-plane signed distances, a behind-surface band
/// of two voxels and rayon parallelism on.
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
    /// Signed distance convention (default [`SdfMode::PointToPlane`]).
    pub sdf_mode: SdfMode,
    /// Voxels more than this many voxel edges behind the observed depth (along z, `z -
    /// depth_m`) are not updated (default 2). Behind the observed surface a depth image says
    /// nothing: a voxel there may be tissue or the free space hidden behind a fold. Updating
    /// it as "inside" up to a whole truncation (5 mm, 10 voxels at 0.5 mm) writes phantom
    /// surfaces behind every occluding edge; the zero crossing only needs the first voxel or
    /// two behind the surface. Values of `truncation_m / voxel_size_m` or more give the
    /// classic symmetric band. At least 1.
    pub behind_band_voxels: f64,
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
            sdf_mode: SdfMode::PointToPlane,
            behind_band_voxels: 2.0,
            parallel: true,
        }
    }
}

impl TsdfConfig {
    /// The behind-surface band in metres: `behind_band_voxels` voxel edges, at most one
    /// truncation.
    pub fn behind_band_m(&self) -> f64 {
        (self.behind_band_voxels * self.voxel_size_m).min(self.truncation_m)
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
        if self.allocation_stride_px == 0 {
            return bad("allocation_stride_px", 0.0, "a pixel stride of at least 1");
        }
        Ok(())
    }
}
