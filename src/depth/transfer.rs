//! Depth transfer: a depth map moved into another camera pose of the same camera.
//!
//! Live, the network's depth arrives some frames after the image it is for. Made a keyframe
//! as it is, that image is already old: every frame until the next depth is aligned across
//! the latency plus the keyframe interval, and on a slow CPU that baseline is what loses
//! tracking (see ARCHITECTURE.md, "Load"). Moved into the newest tracked frame by the
//! tracked relative pose, the same depth makes a keyframe of the image the tracker has just
//! seen: the photometric baseline restarts at zero, while the depth (and its scale) is still
//! the network's.
//!
//! Forward warping with a z-buffer: every valid source pixel is moved to 3D, into the target
//! camera, projected, and written to the pixels around its projection (the bilinear
//! footprint, so that moving closer, which spreads the pixels apart by up to 2x, leaves no
//! cracks); the nearest surface wins. Pixels nothing lands on (disocclusions and the part of
//! the target view the source did not see) are NaN, invalid as everywhere in edam.

use crate::geometry::{PinholeCamera, Pose};
use crate::image::DepthImage;
use nalgebra::Point3;

/// Depths within this fraction of each other are one surface for the z-buffer; a splat
/// nearer than that hides what is behind it.
const SAME_SURFACE: f64 = 0.01;

/// What [`transfer_depth`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransferReport {
    /// Valid pixels of the source.
    pub source_valid: usize,
    /// Valid pixels of the result.
    pub target_valid: usize,
}

/// Moves `source_depth_m` (z-depth in metres of a camera at `source`) into the camera at
/// `target`, where `target_from_source` maps source-camera points into the target camera.
/// Depth at or beyond `max_depth_m`, and non-finite or non-positive depth, is invalid.
/// Both images have `camera`'s size; a source of another size gives `None`.
pub fn transfer_depth(
    camera: &PinholeCamera,
    source_depth_m: &DepthImage,
    target_from_source: &Pose,
    max_depth_m: f64,
) -> Option<(DepthImage, TransferReport)> {
    if source_depth_m.size() != (camera.width, camera.height) {
        return None;
    }
    let (w, h) = (camera.width, camera.height);
    let mut out = DepthImage::new(w, h, f32::INFINITY);
    // Squared distance of the written value's projection to the pixel centre: among splats of
    // one surface (depths within SAME_SURFACE) the closest projection wins, so that a slanted
    // surface keeps its own depth at each pixel instead of its nearest neighbour's.
    let mut dist2 = vec![f64::INFINITY; (w * h) as usize];
    let mut source_valid = 0usize;
    for y in 0..h {
        for x in 0..w {
            let z = source_depth_m.get(x, y) as f64;
            if !(z.is_finite() && z > 0.0 && z < max_depth_m) {
                continue;
            }
            source_valid += 1;
            let p = target_from_source * Point3::from(camera.unproject(x as f64, y as f64, z));
            let z_t = p.z;
            if !(z_t > 0.0 && z_t < max_depth_m) {
                continue;
            }
            let Some(uv) = camera.project(&p.coords) else {
                continue;
            };
            // The four pixels around the projection (pixel centres at integers).
            let (u0, v0) = (uv.x.floor(), uv.y.floor());
            for (du, dv) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
                let (u, v) = (u0 + du, v0 + dv);
                if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                    continue;
                }
                let d2 = (uv.x - u).powi(2) + (uv.y - v).powi(2);
                let (u, v) = (u as u32, v as u32);
                let i = (v * w + u) as usize;
                let current = out.get(u, v) as f64;
                let in_front = z_t < current * (1.0 - SAME_SURFACE);
                let same_surface = (z_t - current).abs() <= current * SAME_SURFACE;
                if in_front || (same_surface && d2 < dist2[i]) {
                    out.set(u, v, z_t as f32);
                    dist2[i] = d2;
                }
            }
        }
    }
    let mut target_valid = 0usize;
    for z in out.data_mut() {
        if z.is_finite() {
            target_valid += 1;
        } else {
            *z = f32::NAN;
        }
    }
    Some((
        out,
        TransferReport {
            source_valid,
            target_valid,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera() -> PinholeCamera {
        PinholeCamera::new(100.0, 100.0, 31.5, 23.5, 64, 48).unwrap()
    }

    /// Depth of the plane z = z0 + a x (camera frame) seen by `camera` at `world_from_camera`.
    fn plane_depth(cam: &PinholeCamera, world_from_camera: &Pose, z0: f64, a: f64) -> DepthImage {
        let mut d = DepthImage::new(cam.width, cam.height, f32::NAN);
        for y in 0..cam.height {
            for x in 0..cam.width {
                // Ray in the world: origin c, direction r; plane n.p = z0 with n = (-a, 0, 1).
                let ray_c = cam.unproject(x as f64, y as f64, 1.0);
                let r = world_from_camera.rotation * ray_c;
                let c = world_from_camera.translation.vector;
                let n = Vector3::new(-a, 0.0, 1.0);
                let t = (z0 - n.dot(&c)) / n.dot(&r);
                if t > 0.0 {
                    // z-depth in this camera is t times the ray's z (1).
                    d.set(x, y, t as f32);
                }
            }
        }
        d
    }

    #[test]
    fn identity_keeps_every_pixel() {
        let cam = camera();
        let src = plane_depth(&cam, &Pose::identity(), 0.05, 0.2);
        let (out, r) = transfer_depth(&cam, &src, &Pose::identity(), 0.3).unwrap();
        assert_eq!(r.source_valid, 64 * 48);
        assert_eq!(r.target_valid, 64 * 48);
        for (a, b) in out.data().iter().zip(src.data()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn a_moved_camera_sees_the_same_plane() {
        let cam = camera();
        let world_from_source = Pose::identity();
        let world_from_target = Pose::from_parts(
            Translation3::new(0.002, -0.001, 0.004),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.01),
        );
        let src = plane_depth(&cam, &world_from_source, 0.05, 0.2);
        let truth = plane_depth(&cam, &world_from_target, 0.05, 0.2);
        let target_from_source = world_from_target.inverse() * world_from_source;
        let (out, r) = transfer_depth(&cam, &src, &target_from_source, 0.3).unwrap();
        // The camera moved 4 mm closer: the view is covered but for a margin at the border.
        assert!(r.target_valid as f64 > 0.8 * (64.0 * 48.0), "{r:?}");
        let mut worst = 0.0f64;
        for (a, b) in out.data().iter().zip(truth.data()) {
            if a.is_finite() {
                // Nearest-pixel splatting: the error is the depth change across a pixel.
                worst = worst.max(((a - b) / b).abs() as f64);
            }
        }
        assert!(worst < 0.01, "relative error {worst}");
    }

    #[test]
    fn the_nearest_surface_wins_and_unseen_pixels_are_invalid() {
        let cam = camera();
        let mut src = DepthImage::new(64, 48, f32::NAN);
        // Far background on the left half, a near patch in the middle.
        for y in 0..48 {
            for x in 0..32 {
                src.set(x, y, 0.1);
            }
        }
        for y in 20..28 {
            for x in 28..36 {
                src.set(x, y, 0.02);
            }
        }
        // Move sideways: the near patch slides over the background more than the
        // background moves.
        let target_from_source = Pose::from_parts(
            Translation3::new(-0.001, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let (out, _) = transfer_depth(&cam, &src, &target_from_source, 0.3).unwrap();
        // The patch moved 5 px left (100 * 0.001 / 0.02, to columns 23-31), over the
        // background, which moved 1 px.
        assert!((out.get(26, 24) - 0.02).abs() < 1e-4, "{}", out.get(26, 24));
        assert!(out.get(33, 24).is_nan());
        assert!((out.get(10, 10) - 0.1).abs() < 1e-4);
        // The right half saw nothing.
        assert!(out.get(60, 10).is_nan());
    }

    #[test]
    fn a_wrong_size_is_refused_and_far_depth_dropped() {
        let cam = camera();
        assert!(
            transfer_depth(&cam, &DepthImage::new(10, 10, 0.05), &Pose::identity(), 0.3).is_none()
        );
        let src = DepthImage::new(64, 48, 0.5);
        let (out, r) = transfer_depth(&cam, &src, &Pose::identity(), 0.3).unwrap();
        assert_eq!((r.source_valid, r.target_valid), (0, 0));
        assert!(out.data().iter().all(|z| z.is_nan()));
    }
}
