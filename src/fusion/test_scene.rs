//! Analytic scenes for the fusion tests: depth rendered by ray casting a plane, a sphere, a
//! capped cylinder seen from inside or a thin plate in front of a wall.

use nalgebra::Vector3;

use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Rgb8Image};

/// A small camera so that tests stay fast in the dev profile.
pub(crate) fn test_camera() -> PinholeCamera {
    PinholeCamera::new(80.0, 80.0, 47.5, 39.5, 96, 80).expect("valid camera")
}

/// A fronto-parallel plane at z-depth `z_m` in front of the camera.
pub(crate) fn plane_depth(camera: &PinholeCamera, z_m: f32) -> DepthImage {
    DepthImage::new(camera.width, camera.height, z_m)
}

/// Z-depth by ray casting: for every pixel centre, `hit(origin, direction)` returns the ray
/// parameter of the surface (both in the world frame; the direction has unit camera z, so the
/// parameter is the z-depth), or `None`. Non-positive and non-finite hits stay NaN.
fn ray_cast(
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    hit: impl Fn(&Vector3<f64>, &Vector3<f64>) -> Option<f64>,
) -> DepthImage {
    let mut depth = DepthImage::new(camera.width, camera.height, f32::NAN);
    let o = world_from_camera.translation.vector;
    for v in 0..camera.height {
        for u in 0..camera.width {
            let d = world_from_camera.rotation * camera.unproject(u as f64, v as f64, 1.0);
            if let Some(s) = hit(&o, &d).filter(|s| s.is_finite() && *s > 0.0) {
                depth.set(u, v, s as f32);
            }
        }
    }
    depth
}

/// Z-depth of a sphere seen from `world_from_camera` (nearest intersection of each pixel
/// centre's ray), NaN where the ray misses.
pub(crate) fn sphere_depth(
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    centre_in_world: &Vector3<f64>,
    radius_m: f64,
) -> DepthImage {
    ray_cast(camera, world_from_camera, |o, d| {
        // |o + s d - centre|^2 = r^2.
        let oc = o - centre_in_world;
        let a = d.norm_squared();
        let b = 2.0 * d.dot(&oc);
        let c = oc.norm_squared() - radius_m * radius_m;
        let disc = b * b - 4.0 * a * c;
        (disc >= 0.0).then(|| (-b - disc.sqrt()) / (2.0 * a))
    })
}

/// Z-depth of the cylinder `x^2 + y^2 = radius_m^2`, capped by the plane `z = cap_z_m`, seen
/// from a camera inside it (the far intersection of each pixel centre's ray), NaN where the
/// ray leaves through the open end.
pub(crate) fn tube_depth(
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    radius_m: f64,
    cap_z_m: f64,
) -> DepthImage {
    ray_cast(camera, world_from_camera, |o, d| {
        let a = d.x * d.x + d.y * d.y;
        let b = 2.0 * (o.x * d.x + o.y * d.y);
        let c = o.x * o.x + o.y * o.y - radius_m * radius_m;
        let mut s = f64::INFINITY;
        if a > 0.0 {
            s = (-b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / (2.0 * a);
        }
        if d.z > 0.0 {
            s = s.min((cap_z_m - o.z) / d.z);
        }
        Some(s)
    })
}

/// Z-depth of an infinitely thin square plate `|x|, |y| <= half_size_m` at `z = plate_z_m`
/// in front of the wall `z = wall_z_m`, seen from `world_from_camera` (looking towards +z).
pub(crate) fn plate_depth(
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    half_size_m: f64,
    plate_z_m: f64,
    wall_z_m: f64,
) -> DepthImage {
    ray_cast(camera, world_from_camera, |o, d| {
        if d.z <= 0.0 {
            return None;
        }
        let s_plate = (plate_z_m - o.z) / d.z;
        let hit = o + d * s_plate;
        Some(
            if s_plate > 0.0 && hit.x.abs() <= half_size_m && hit.y.abs() <= half_size_m {
                s_plate
            } else {
                (wall_z_m - o.z) / d.z
            },
        )
    })
}

/// A colour image with a horizontal gradient, so colour interpolation can be checked.
pub(crate) fn gradient_color(camera: &PinholeCamera) -> Rgb8Image {
    let mut img = Rgb8Image::new(camera.width, camera.height, [0; 3]);
    for v in 0..camera.height {
        for u in 0..camera.width {
            img.set(u, v, [(u * 255 / camera.width) as u8, 128, 200]);
        }
    }
    img
}

/// A camera at `distance_m` from `target`, looking at it from direction `dir` (unit, from the
/// target to the camera), with an "up" chosen away from `dir`.
pub(crate) fn look_at(target: &Vector3<f64>, dir: &Vector3<f64>, distance_m: f64) -> Pose {
    let eye = target + dir.normalize() * distance_m;
    let z = (target - eye).normalize();
    let helper = if z.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let x = helper.cross(&z).normalize();
    let y = z.cross(&x);
    let rotation =
        nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Pose::from_parts(
        nalgebra::Translation3::from(eye),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The six axis directions and the eight cube diagonals: views all around a sphere.
pub(crate) fn views_all_around() -> Vec<Vector3<f64>> {
    let mut dirs = Vec::new();
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            let mut d = Vector3::zeros();
            d[axis] = sign;
            dirs.push(d);
        }
    }
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for sz in [-1.0, 1.0] {
                dirs.push(Vector3::new(sx, sy, sz).normalize());
            }
        }
    }
    dirs
}
