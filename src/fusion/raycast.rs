//! Rendering the map's depth from a camera pose by ray casting the TSDF (KinectFusion's
//! "surface prediction"), on a sparse pixel grid.
//!
//! Used to compare a new keyframe's depth with what the map already says about the same
//! tissue (`depth::refine`). Each ray marches along the pixel's z-depth from `min_depth_m`:
//! in big steps (0.8 truncation) through unknown space and voxels marked "far in front"
//! (`tsdf = 1`), in steps of the measured distance near the surface, and stops at the first
//! observed `+ -> -` sign change of the trilinearly interpolated TSDF, where the zero
//! crossing is interpolated linearly between the two samples. A `- -> +` change (seen from
//! behind) or a ray that leaves observed space ends it without a depth. Only voxels with a
//! weight of at least `min_weight` count as observed.

use nalgebra::Vector3;

use crate::geometry::{PinholeCamera, Pose};
use crate::image::DepthImage;

use super::volume::TsdfVolume;

/// Settings of [`render_depth`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RaycastOptions {
    /// Cast a ray from every `stride_px`-th pixel in x and y; the others stay NaN.
    pub stride_px: u32,
    /// Where the rays start, z-depth in metres.
    pub min_depth_m: f64,
    /// Where they end, z-depth in metres.
    pub max_depth_m: f64,
    /// Voxels with less accumulated weight are treated as unobserved.
    pub min_weight: f32,
}

impl Default for RaycastOptions {
    fn default() -> Self {
        Self {
            stride_px: 4,
            min_depth_m: 0.005,
            max_depth_m: 0.3,
            min_weight: 2.0,
        }
    }
}

/// The map's z-depth (metres) seen by `camera` at `world_from_camera`: a full-size image,
/// NaN where no ray was cast or none hit the surface.
pub fn render_depth(
    volume: &TsdfVolume,
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    options: &RaycastOptions,
) -> DepthImage {
    let mut out = DepthImage::new(camera.width, camera.height, f32::NAN);
    let stride = options.stride_px.max(1) as usize;
    let rotation = world_from_camera.rotation.to_rotation_matrix();
    let origin = world_from_camera.translation.vector;
    let voxel = volume.config().voxel_size_m;
    let truncation = volume.config().truncation_m;
    let rows: Vec<u32> = (0..camera.height).step_by(stride).collect();
    let hits: Vec<(u32, Vec<(u32, f32)>)> = {
        use rayon::prelude::*;
        let cast_row = |&y: &u32| {
            let mut row = Vec::new();
            for x in (0..camera.width).step_by(stride) {
                let ray_camera = Vector3::new(
                    (x as f64 - camera.cx) / camera.fx,
                    (y as f64 - camera.cy) / camera.fy,
                    1.0,
                );
                let ray_world = rotation * ray_camera;
                if let Some(z) = cast(volume, &origin, &ray_world, voxel, truncation, options) {
                    row.push((x, z as f32));
                }
            }
            (y, row)
        };
        if volume.config().parallel {
            rows.par_iter().map(cast_row).collect()
        } else {
            rows.iter().map(cast_row).collect()
        }
    };
    for (y, row) in hits {
        for (x, z) in row {
            out.set(x, y, z);
        }
    }
    out
}

/// The z-depth of the first front-facing zero crossing along `origin + z * ray` (the ray
/// has z-component 1 in the camera frame, so the parameter is the z-depth).
fn cast(
    volume: &TsdfVolume,
    origin: &Vector3<f64>,
    ray: &Vector3<f64>,
    voxel_size_m: f64,
    truncation_m: f64,
    options: &RaycastOptions,
) -> Option<f64> {
    // Metric distance per unit of z along this ray.
    let length_per_z = ray.norm();
    let big_step = 0.8 * truncation_m / length_per_z;
    let small_step = 0.5 * voxel_size_m / length_per_z;
    let mut z = options.min_depth_m;
    let mut previous: Option<(f64, f64)> = None;
    while z < options.max_depth_m {
        let p = origin + ray * z;
        match sample(volume, &p, voxel_size_m, options.min_weight) {
            Some(tsdf) => {
                if let Some((z0, t0)) = previous {
                    if t0 > 0.0 && tsdf <= 0.0 {
                        let f = t0 / (t0 - tsdf);
                        return Some(z0 + f * (z - z0));
                    }
                    if t0 < 0.0 && tsdf >= 0.0 {
                        return None; // the back of a surface
                    }
                }
                previous = Some((z, tsdf));
                // The TSDF is a distance (in truncations) up to 1: step by most of it.
                let step = if tsdf >= 0.99 {
                    big_step
                } else {
                    (0.8 * tsdf.abs() * truncation_m / length_per_z).max(small_step)
                };
                z += step;
            }
            None => {
                previous = None;
                z += big_step;
            }
        }
    }
    None
}

/// Trilinear TSDF at a world point; `None` when any of the 8 voxels is unobserved.
fn sample(
    volume: &TsdfVolume,
    p: &Vector3<f64>,
    voxel_size_m: f64,
    min_weight: f32,
) -> Option<f64> {
    // Voxel g has its centre at g * voxel_size_m.
    let g = p / voxel_size_m;
    let base = [g.x.floor(), g.y.floor(), g.z.floor()];
    let frac = [g.x - base[0], g.y - base[1], g.z - base[2]];
    let b = [base[0] as i32, base[1] as i32, base[2] as i32];
    let mut value = 0.0;
    for corner in 0..8 {
        let d = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
        let (tsdf, weight) = volume.voxel([b[0] + d[0], b[1] + d[1], b[2] + d[2]])?;
        if weight < min_weight {
            return None;
        }
        let mut w = 1.0;
        for a in 0..3 {
            w *= if d[a] == 1 { frac[a] } else { 1.0 - frac[a] };
        }
        value += w * tsdf as f64;
    }
    Some(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::TsdfConfig;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(200.0, 200.0, 79.5, 59.5, 160, 120).expect("valid camera")
    }

    /// A fronto-parallel wall at `z_m`, seen from the origin.
    fn wall(z_m: f32) -> DepthImage {
        DepthImage::new(160, 120, z_m)
    }

    #[test]
    fn renders_a_wall_at_its_depth_from_another_pose() {
        let cam = camera();
        let mut volume = TsdfVolume::new(TsdfConfig {
            voxel_size_m: 0.001,
            truncation_m: 0.004,
            ..TsdfConfig::default()
        })
        .expect("valid config");
        for _ in 0..3 {
            volume
                .integrate(&cam, &Pose::identity(), &wall(0.06), None)
                .expect("integrates");
        }
        // 5 mm closer to the wall: the map is 55 mm away there.
        let pose = Pose::translation(0.0, 0.0, 0.005);
        let depth = render_depth(&volume, &cam, &pose, &RaycastOptions::default());
        let hits: Vec<f32> = depth
            .data()
            .iter()
            .copied()
            .filter(|z| z.is_finite())
            .collect();
        assert!(hits.len() > 500, "{} rays hit", hits.len());
        let worst = hits
            .iter()
            .map(|z| (z - 0.055).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-4, "worst depth error {worst} m");
        // Nothing was cast between grid pixels.
        assert!(!depth.get(1, 1).is_finite());
    }

    #[test]
    fn an_empty_map_renders_nothing() {
        let cam = camera();
        let volume = TsdfVolume::new(TsdfConfig::default()).expect("valid config");
        let depth = render_depth(&volume, &cam, &Pose::identity(), &RaycastOptions::default());
        assert_eq!(depth.count_finite(), 0);
    }
}
