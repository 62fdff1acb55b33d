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
//! camera, projected, and written to its nearest pixel; the nearest surface wins, and among
//! splats of one surface the one projected closest to the pixel centre. The one-pixel cracks
//! that moving closer leaves (the pixels spread apart) are then filled from their neighbours.
//! (Writing each splat to the four pixels around it instead, the bilinear footprint, needs no
//! filling but took 13 ms per 640x480 frame on one thread, against 10 ms for this; `cargo
//! bench --bench depth_pre`, session 10.) Pixels nothing lands on (disocclusions and the part of
//! the target view the source did not see) are NaN, invalid as everywhere in edam.

use crate::geometry::{PinholeCamera, Pose};
use crate::image::DepthImage;

/// Depths within this fraction of each other are one surface for the z-buffer; a splat
/// nearer than that hides what is behind it.
const SAME_SURFACE: f32 = 0.01;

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
    transfer_depth_with(
        camera,
        source_depth_m,
        target_from_source,
        max_depth_m,
        true,
    )
}

/// [`transfer_depth`] on two threads (rayon's pool) with `parallel`, else on the caller's
/// thread alone (a thread of its own beside the tracker's, whose frames need the pool); the
/// result is the same.
pub fn transfer_depth_with(
    camera: &PinholeCamera,
    source_depth_m: &DepthImage,
    target_from_source: &Pose,
    max_depth_m: f64,
    parallel: bool,
) -> Option<(DepthImage, TransferReport)> {
    if source_depth_m.size() != (camera.width, camera.height) {
        return None;
    }
    let h = camera.height;
    let warp = Warp::new(camera, target_from_source, max_depth_m);
    // Two bands of source rows on two threads, each with its own z-buffer, then merged by
    // the same rule (10 ms per 640x480 frame on one thread, 4.8 ms on two; `cargo bench
    // --bench depth_pre`): the tracker node runs this between two images. On one thread the
    // same two bands, one after the other, so that the result does not depend on it.
    let mid = h / 2;
    let band_a = || warp.splat(source_depth_m, 0..mid);
    let band_b = || warp.splat(source_depth_m, mid..h);
    let ((mut out, dist2, valid_a), (out_b, dist2_b, valid_b)) = if parallel {
        rayon::join(band_a, band_b)
    } else {
        (band_a(), band_b())
    };
    for (i, (&z, &d2)) in out_b.data().iter().zip(&dist2_b).enumerate() {
        if z.is_finite() && wins(z, d2, out.data()[i], dist2[i]) {
            out.data_mut()[i] = z;
        }
    }
    let source_valid = valid_a + valid_b;
    fill_cracks(&mut out);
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

/// Whether a splat at depth `z`, projected `d2` (squared pixels) from the pixel centre,
/// replaces the value `current` written from `current_d2`: nearer surfaces hide farther ones;
/// within one surface the closer projection wins.
#[inline]
fn wins(z: f32, d2: f32, current: f32, current_d2: f32) -> bool {
    let in_front = z < current * (1.0 - SAME_SURFACE);
    let same_surface = (z - current).abs() <= current * SAME_SURFACE;
    in_front || (same_surface && d2 < current_d2)
}

/// The per-frame constants of the warp.
struct Warp {
    /// Rotation target_from_source.
    r: nalgebra::Matrix3<f64>,
    /// Its first column.
    r0: nalgebra::Vector3<f64>,
    /// Translation target_from_source.
    t: nalgebra::Vector3<f64>,
    camera: PinholeCamera,
    max_depth_m: f64,
}

impl Warp {
    fn new(camera: &PinholeCamera, target_from_source: &Pose, max_depth_m: f64) -> Self {
        let r = target_from_source
            .rotation
            .to_rotation_matrix()
            .into_inner();
        Self {
            r,
            r0: r.column(0).into_owned(),
            t: target_from_source.translation.vector,
            camera: *camera,
            max_depth_m,
        }
    }

    /// Splats the source rows `rows` into a fresh z-buffer (infinity: empty) with each
    /// value's squared distance to its pixel centre; also returns the valid source pixels.
    ///
    /// The moved point of pixel (x, y) at depth z is z * (ray_y + a_x * r0) + t, with
    /// a_x = (x - cx) / fx and ray_y = R (0, (y - cy) / fy, 1): a few multiply-adds and one
    /// division per pixel.
    fn splat(
        &self,
        source: &DepthImage,
        rows: std::ops::Range<u32>,
    ) -> (DepthImage, Vec<f32>, usize) {
        let c = &self.camera;
        let (w, h) = (c.width, c.height);
        let (wu, hu) = (w as usize, h as usize);
        let mut out = DepthImage::new(w, h, f32::INFINITY);
        let mut dist2 = vec![f32::INFINITY; wu * hu];
        let (wf, hf) = (w as f64 - 0.5, h as f64 - 0.5);
        let mut valid = 0usize;
        for y in rows {
            let ray_y = self.r * nalgebra::Vector3::new(0.0, (y as f64 - c.cy) / c.fy, 1.0);
            for (x, &zs) in source.row(y).iter().enumerate() {
                let z = zs as f64;
                if !(z.is_finite() && z > 0.0 && z < self.max_depth_m) {
                    continue;
                }
                valid += 1;
                let a = (x as f64 - c.cx) / c.fx;
                let p = (ray_y + self.r0 * a) * z + self.t;
                if !(p.z > 0.0 && p.z < self.max_depth_m) {
                    continue;
                }
                let inv_z = 1.0 / p.z;
                let (u, v) = (c.fx * p.x * inv_z + c.cx, c.fy * p.y * inv_z + c.cy);
                // The nearest pixel (centres at integers; `as` truncates, u + 0.5 >= 0 here).
                if !(u >= -0.5 && v >= -0.5 && u < wf && v < hf) {
                    continue;
                }
                let (pu, pv) = ((u + 0.5) as usize, (v + 0.5) as usize);
                let d2 = ((u - pu as f64).powi(2) + (v - pv as f64).powi(2)) as f32;
                let i = pv * wu + pu;
                let z_t = p.z as f32;
                if wins(z_t, d2, out.data()[i], dist2[i]) {
                    out.data_mut()[i] = z_t;
                    dist2[i] = d2;
                }
            }
        }
        (out, dist2, valid)
    }
}

/// Fills the one-pixel cracks that nearest-pixel splatting leaves where the view is
/// magnified (moving closer spreads the source pixels apart): a pixel nothing landed on that
/// has at least 4 of its 8 neighbours valid gets their mean when they are one surface, else
/// the farthest of them (what a disocclusion uncovers is the background). Reads the splatted
/// image only, so a filled pixel does not spread.
fn fill_cracks(depth: &mut DepthImage) {
    let (w, h) = (depth.width() as usize, depth.height() as usize);
    let mut fills = Vec::new();
    let d = depth.data();
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            if d[y * w + x].is_finite() {
                continue;
            }
            let (mut n, mut sum, mut lo, mut hi) = (0u32, 0.0f32, f32::INFINITY, 0.0f32);
            for (dx, dy) in [
                (-1i64, -1i64),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let z = d[(y as i64 + dy) as usize * w + (x as i64 + dx) as usize];
                if z.is_finite() {
                    n += 1;
                    sum += z;
                    lo = lo.min(z);
                    hi = hi.max(z);
                }
            }
            if n >= 4 {
                let z = if hi - lo <= lo * SAME_SURFACE {
                    sum / n as f32
                } else {
                    hi
                };
                fills.push((y * w + x, z));
            }
        }
    }
    let d = depth.data_mut();
    for (i, z) in fills {
        d[i] = z;
    }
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
    fn one_thread_gives_what_two_give() {
        let cam = camera();
        let src = plane_depth(&cam, &Pose::identity(), 0.05, 0.2);
        let moved = Pose::from_parts(
            Translation3::new(0.001, 0.002, -0.003),
            UnitQuaternion::from_euler_angles(0.01, 0.02, -0.01),
        );
        let (two, r2) = transfer_depth_with(&cam, &src, &moved, 0.3, true).unwrap();
        let (one, r1) = transfer_depth_with(&cam, &src, &moved, 0.3, false).unwrap();
        assert_eq!(r1, r2);
        assert!(r1.target_valid > 0);
        for (a, b) in one.data().iter().zip(two.data()) {
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
        }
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
