//! Configuration of the TSDF volume.

use super::FusionError;

/// Which distance the projective signed distance measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SdfMode {
    /// `sdf = depth_m - z`: the difference of z-depths along the optical axis (Open3D,
    /// KinectFusion). Cheapest; the zero level is the same as along the ray.
    AlongZ,
    /// `sdf = (depth_m - z) * |point_in_camera| / z`: the distance along the viewing ray
    /// (voxblox). Same zero level, larger magnitude off-axis, so the band is slightly thinner.
    AlongRay,
}

/// Parameters of a [`TsdfVolume`](super::TsdfVolume).
///
/// The `Default` is EDaM's setting for endoscopy (1 mm voxels, 5 mm truncation), a maximum
/// depth of 0.3 m (the 300 mm saturation of EDaM's depth), a weight cap of 64 observations,
/// allocation from every second pixel and rayon parallelism on.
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
    /// Signed distance convention (default along z).
    pub sdf_mode: SdfMode,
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
            parallel: true,
        }
    }
}

impl TsdfConfig {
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
        if self.allocation_stride_px == 0 {
            return bad("allocation_stride_px", 0.0, "a pixel stride of at least 1");
        }
        Ok(())
    }
}
