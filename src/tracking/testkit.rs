//! Synthetic scenes with known motion for the tracker's tests and benchmarks: a camera looking
//! at a tilted textured plane, rendered analytically per pixel (ray-plane intersection, then
//! a procedural texture of the world point), so images and depth are exact and no file is
//! needed. The texture is a sum of sinusoids with wavelengths of 5-12 mm, at least 8 px at
//! the default 50 mm distance for the smallest (96 px wide) test camera: smooth enough for the basin of convergence, rich enough to
//! constrain all six degrees of freedom.

use nalgebra::{Point3, Vector3};

use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Image, Rgb8Image};

/// A textured plane `n . X = d` in the world frame.
#[derive(Debug, Clone, Copy)]
pub struct TexturedPlane {
    /// Unit normal, world frame.
    pub normal: Vector3<f64>,
    /// Offset, metres.
    pub offset_m: f64,
    /// Texture phase (different values give different textures).
    pub phase: f64,
}

impl Default for TexturedPlane {
    /// A plane 50 mm in front of the identity camera, tilted by about 11 degrees.
    fn default() -> Self {
        let normal = Vector3::new(0.15, -0.12, 1.0).normalize();
        Self {
            normal,
            offset_m: 0.05 * normal.z,
            phase: 0.0,
        }
    }
}

impl TexturedPlane {
    /// Grey level (0-255) of the texture at world point `p`.
    pub fn texture(&self, p: &Point3<f64>) -> f64 {
        let (x, y, z) = (p.x * 1000.0, p.y * 1000.0, p.z * 1000.0);
        let ph = self.phase;
        let v = 120.0
            + 45.0 * (x * 0.55 + ph).sin()
            + 35.0 * (y * 0.5 + 0.3 * x + 2.0 * ph).sin()
            + 25.0 * ((x - y) * 0.7 + z * 0.3 + 1.3).sin()
            + 15.0 * ((x + 2.0 * y) * 0.45 + 0.7 * ph).cos();
        v.clamp(0.0, 255.0)
    }
}

/// The default test camera: `width x height`, 90-degree-ish field of view.
pub fn camera(width: u32, height: u32) -> PinholeCamera {
    let f = 0.9 * width as f64;
    PinholeCamera {
        fx: f,
        fy: f,
        cx: (width as f64 - 1.0) / 2.0,
        cy: (height as f64 - 1.0) / 2.0,
        width,
        height,
    }
}

/// Renders the plane seen from `world_from_camera`: colour (grey texture times `gain` plus
/// `offset`, clamped, in all three channels) and z-depth in metres (NaN where the ray misses).
pub fn render(
    plane: &TexturedPlane,
    camera: &PinholeCamera,
    world_from_camera: &Pose,
    gain: f64,
    offset: f64,
) -> (Rgb8Image, DepthImage) {
    let (w, h) = (camera.width, camera.height);
    let mut color = Image::new(w, h, [0u8; 3]);
    let mut depth = Image::new(w, h, f32::NAN);
    let origin = world_from_camera.translation.vector;
    for y in 0..h {
        for x in 0..w {
            let ray_in_camera = camera.unproject(x as f64, y as f64, 1.0);
            let ray = world_from_camera.rotation * ray_in_camera;
            let denom = plane.normal.dot(&ray);
            if denom.abs() < 1e-9 {
                continue;
            }
            let s = (plane.offset_m - plane.normal.dot(&origin)) / denom;
            if s <= 0.0 {
                continue;
            }
            let p = Point3::from(origin + ray * s);
            let g = (plane.texture(&p) * gain + offset)
                .round()
                .clamp(0.0, 255.0) as u8;
            color.set(x, y, [g, g, g]);
            depth.set(x, y, s as f32);
        }
    }
    (color, depth)
}

/// Rotation angle (degrees) and translation (metres) between two poses.
pub fn pose_error(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.rotation.angle().to_degrees(), d.translation.vector.norm())
}

/// A deterministic pseudo-random grey image (a different "scene" with no structure), for
/// loss tests.
pub fn noise_image(width: u32, height: u32, seed: u64) -> Rgb8Image {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut img = Image::new(width, height, [0u8; 3]);
    for p in img.data_mut() {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let g = (state >> 56) as u8;
        *p = [g, g, g];
    }
    img
}
