//! The pinhole camera model with pixel centres at integer coordinates.

use nalgebra::{Matrix3, Vector2, Vector3};
use thiserror::Error;

/// Errors from building a camera.
#[derive(Debug, Error, PartialEq)]
pub enum CameraError {
    /// A parameter is not finite or out of its valid range.
    #[error("invalid camera parameter {name} = {value}: {expected}")]
    InvalidParameter {
        /// Parameter name (`fx`, `fy`, `cx`, `cy`, `width`, `height`).
        name: &'static str,
        /// The offending value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// A 3x3 intrinsics matrix is not of the form `[fx s cx; 0 fy cy; 0 0 1]` with zero skew.
    #[error("intrinsics matrix is not a pinhole K ({reason}): {matrix:?}")]
    NotPinholeK {
        /// Row-major matrix.
        matrix: [f64; 9],
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The text of an `intrinsics.txt` could not be parsed.
    #[error("intrinsics text line {line}: {reason}")]
    Parse {
        /// 1-based line number.
        line: usize,
        /// What was expected.
        reason: String,
    },
}

/// A pinhole camera without distortion (rectified images).
///
/// `u = fx * x / z + cx`, `v = fy * y / z + cy`, with the pixel `(u, v)` centred at integer
/// coordinates, so `(0, 0)` is the centre of the top-left pixel.
///
/// ```
/// use edam::geometry::PinholeCamera;
/// let camera = PinholeCamera::new(383.19, 383.19, 155.966, 124.334, 640, 480)?;
/// let point_in_camera = camera.unproject(200.0, 100.0, 0.08);
/// let uv = camera.project(&point_in_camera).expect("in front of the camera");
/// assert!((uv.x - 200.0).abs() < 1e-9 && (uv.y - 100.0).abs() < 1e-9);
/// // Pyramid level 1 halves the focal lengths and keeps pixel 2i at i.
/// assert_eq!(camera.at_pyramid_level(1).width, 320);
/// # Ok::<(), edam::geometry::CameraError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PinholeCamera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl PinholeCamera {
    /// A validated camera: focal lengths finite and positive, principal point finite, size
    /// non-zero.
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        for (name, value) in [("fx", fx), ("fy", fy)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(CameraError::InvalidParameter {
                    name,
                    value,
                    expected: "a finite focal length > 0 pixels",
                });
            }
        }
        for (name, value) in [("cx", cx), ("cy", cy)] {
            if !value.is_finite() {
                return Err(CameraError::InvalidParameter {
                    name,
                    value,
                    expected: "a finite principal point",
                });
            }
        }
        for (name, value) in [("width", width), ("height", height)] {
            if value == 0 {
                return Err(CameraError::InvalidParameter {
                    name,
                    value: 0.0,
                    expected: "an image size > 0 pixels",
                });
            }
        }
        Ok(Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// From a row-major 3x3 K (as in `sensor_msgs/CameraInfo.k` or `intrinsics.txt`).
    pub fn from_k(k: &[f64; 9], width: u32, height: u32) -> Result<Self, CameraError> {
        let tol = 1e-9;
        if k.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::NotPinholeK {
                matrix: *k,
                reason: "non-finite entry",
            });
        }
        if k[3].abs() > tol || k[6].abs() > tol || k[7].abs() > tol || (k[8] - 1.0).abs() > tol {
            return Err(CameraError::NotPinholeK {
                matrix: *k,
                reason: "the last row must be [0 0 1] and K[1][0] must be 0",
            });
        }
        if k[1].abs() > 1e-6 * k[0].abs().max(1.0) {
            return Err(CameraError::NotPinholeK {
                matrix: *k,
                reason: "skew must be zero",
            });
        }
        Self::new(k[0], k[4], k[2], k[5], width, height)
    }

    /// Parses the text of an EDaM / Hamlyn `intrinsics.txt`: three lines of three numbers,
    /// `fx 0 cx / 0 fy cy / 0 0 1`. The image size is not in the file and is given here.
    pub fn from_intrinsics_text(text: &str, width: u32, height: u32) -> Result<Self, CameraError> {
        let mut k = [0.0f64; 9];
        let mut rows = 0usize;
        for (i, line) in text.lines().enumerate() {
            let trimmed = line.trim();
            if trimmed.is_empty() || trimmed.starts_with('#') {
                continue;
            }
            if rows == 3 {
                return Err(CameraError::Parse {
                    line: i + 1,
                    reason: "more than 3 rows; expected a 3x3 matrix".into(),
                });
            }
            let values: Vec<&str> = trimmed
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|s| !s.is_empty())
                .collect();
            if values.len() != 3 {
                return Err(CameraError::Parse {
                    line: i + 1,
                    reason: format!("expected 3 numbers, found {}", values.len()),
                });
            }
            for (j, s) in values.iter().enumerate() {
                k[rows * 3 + j] = s.parse::<f64>().map_err(|_| CameraError::Parse {
                    line: i + 1,
                    reason: format!("'{s}' is not a number"),
                })?;
            }
            rows += 1;
        }
        if rows != 3 {
            return Err(CameraError::Parse {
                line: text.lines().count().max(1),
                reason: format!("expected 3 rows of a 3x3 matrix, found {rows}"),
            });
        }
        Self::from_k(&k, width, height)
    }

    /// Row-major 3x3 K.
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// K as a matrix.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The camera of pyramid level `level` as produced by a 2x decimation per level that keeps
    /// pixel `2i` of level `l` at pixel `i` of level `l + 1` (OpenCV `pyrDown`): focal lengths
    /// and principal point halve, the size becomes `ceil(size / 2)`.
    pub fn at_pyramid_level(&self, level: u32) -> Self {
        let mut cam = *self;
        for _ in 0..level {
            cam.fx *= 0.5;
            cam.fy *= 0.5;
            cam.cx *= 0.5;
            cam.cy *= 0.5;
            cam.width = cam.width.div_ceil(2);
            cam.height = cam.height.div_ceil(2);
        }
        cam
    }

    /// A copy resized to `width x height` (e.g. a network's input), scaling so that the image
    /// *edges* map onto each other (pixel centres at integer coordinates on both sides).
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    /// Projects a point in the camera frame to pixel coordinates; `None` behind or on the
    /// camera plane (`z <= 0`). The result may lie outside the image.
    #[inline]
    pub fn project(&self, point_in_camera: &Vector3<f64>) -> Option<Vector2<f64>> {
        let z = point_in_camera.z;
        if z <= 0.0 || !z.is_finite() {
            return None;
        }
        let inv_z = 1.0 / z;
        Some(Vector2::new(
            self.fx * point_in_camera.x * inv_z + self.cx,
            self.fy * point_in_camera.y * inv_z + self.cy,
        ))
    }

    /// The point at z-depth `depth_m` (distance along the optical axis, not along the ray)
    /// seen at pixel `(u, v)`.
    #[inline]
    pub fn unproject(&self, u: f64, v: f64, depth_m: f64) -> Vector3<f64> {
        Vector3::new(
            (u - self.cx) / self.fx * depth_m,
            (v - self.cy) / self.fy * depth_m,
            depth_m,
        )
    }

    /// Whether pixel coordinates lie inside the image with a margin of `margin_px` pixels from
    /// the outermost pixel centres.
    #[inline]
    pub fn contains(&self, uv: &Vector2<f64>, margin_px: f64) -> bool {
        uv.x >= margin_px
            && uv.y >= margin_px
            && uv.x <= self.width as f64 - 1.0 - margin_px
            && uv.y <= self.height as f64 - 1.0 - margin_px
    }

    /// `d(project(p)) / d(p)` at `p`, a 2x3 matrix in row-major order.
    #[inline]
    pub fn project_jacobian(&self, point_in_camera: &Vector3<f64>) -> [[f64; 3]; 2] {
        let inv_z = 1.0 / point_in_camera.z;
        let inv_z2 = inv_z * inv_z;
        [
            [self.fx * inv_z, 0.0, -self.fx * point_in_camera.x * inv_z2],
            [0.0, self.fy * inv_z, -self.fy * point_in_camera.y * inv_z2],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> PinholeCamera {
        PinholeCamera::new(383.19, 383.19, 155.966, 124.334, 640, 480).expect("valid")
    }

    #[test]
    fn project_unproject_round_trip() {
        let c = cam();
        let p = c.unproject(100.25, 300.5, 0.083);
        let uv = c.project(&p).expect("in front");
        assert!((uv.x - 100.25).abs() < 1e-12 && (uv.y - 300.5).abs() < 1e-12);
        assert!(c.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn pyramid_levels_keep_even_pixels() {
        let c = cam();
        let c1 = c.at_pyramid_level(1);
        assert_eq!((c1.width, c1.height), (320, 240));
        let p = c.unproject(40.0, 60.0, 0.1);
        let uv1 = c1.project(&p).expect("in front");
        assert!((uv1.x - 20.0).abs() < 1e-12 && (uv1.y - 30.0).abs() < 1e-12);
        let odd = PinholeCamera::new(100.0, 100.0, 50.0, 40.0, 101, 81).expect("valid");
        let o2 = odd.at_pyramid_level(2);
        assert_eq!((o2.width, o2.height), (26, 21));
    }

    #[test]
    fn resized_maps_edges_to_edges() {
        let c = PinholeCamera::new(100.0, 100.0, 319.5, 239.5, 640, 480).expect("valid");
        let r = c.resized(320, 240);
        assert!((r.cx - 159.5).abs() < 1e-12 && (r.fx - 50.0).abs() < 1e-12);
    }

    #[test]
    fn parses_intrinsics_text() {
        let text = "383.1901395 0 155.966\n0 383.1901395 124.334\n0 0 1\n";
        let c = PinholeCamera::from_intrinsics_text(text, 640, 480).expect("parses");
        assert_eq!(c.fx, 383.1901395);
        assert_eq!(c.cy, 124.334);
    }

    #[test]
    fn rejects_bad_intrinsics() {
        let bad_rows = "1 0 2\n0 1 2\n";
        assert!(matches!(
            PinholeCamera::from_intrinsics_text(bad_rows, 10, 10),
            Err(CameraError::Parse { .. })
        ));
        let not_number = "1 0 2\n0 x 2\n0 0 1";
        let err = PinholeCamera::from_intrinsics_text(not_number, 10, 10).unwrap_err();
        assert!(err.to_string().contains("line 2"), "{err}");
        let bad_last_row = "1 0 2\n0 1 2\n0 0 2";
        assert!(matches!(
            PinholeCamera::from_intrinsics_text(bad_last_row, 10, 10),
            Err(CameraError::NotPinholeK { .. })
        ));
        assert!(PinholeCamera::new(-1.0, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(PinholeCamera::new(1.0, 1.0, 0.0, 0.0, 0, 10).is_err());
    }

    #[test]
    fn project_jacobian_matches_differences() {
        let c = cam();
        let p = Vector3::new(0.01, -0.02, 0.08);
        let j = c.project_jacobian(&p);
        let h = 1e-7;
        for k in 0..3 {
            let mut dp = Vector3::zeros();
            dp[k] = h;
            let a = c.project(&(p + dp)).expect("front");
            let b = c.project(&(p - dp)).expect("front");
            let d = (a - b) / (2.0 * h);
            assert!((d.x - j[0][k]).abs() < 1e-3 * j[0][k].abs().max(1.0));
            assert!((d.y - j[1][k]).abs() < 1e-3 * j[1][k].abs().max(1.0));
        }
    }
}
