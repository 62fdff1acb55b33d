//! Validating conversions between wire types and core types. Every check names the field and
//! what was expected, because these messages come from other processes.

use nalgebra::{Quaternion as NaQuaternion, Translation3, UnitQuaternion};
use thiserror::Error;

use super::{CameraInfo, Header, Image, PoseMsg, PseudoRgbd, Quaternion, Time};
use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Image as CoreImage, Rgb8Image};

/// Why a message cannot be converted.
#[derive(Debug, Error, PartialEq)]
pub enum MsgError {
    /// An unsupported pixel encoding.
    #[error("{field}: encoding '{got}' is not supported; expected one of {expected}")]
    Encoding {
        /// Which image field.
        field: &'static str,
        /// The encoding found.
        got: String,
        /// The accepted encodings.
        expected: &'static str,
    },
    /// Sizes and byte counts disagree.
    #[error("{field}: {message}")]
    Layout {
        /// Which field.
        field: &'static str,
        /// What is wrong, with the numbers.
        message: String,
    },
    /// A number that must be finite (or in range) is not.
    #[error("{field}: {message}")]
    Value {
        /// Which field.
        field: &'static str,
        /// What was expected.
        message: String,
    },
    /// Compressed image bytes that do not decode (or do not match their format string).
    #[error("{field}: {message}")]
    Compressed {
        /// Which topic or field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// Serialized CDR bytes do not hold the expected message, or a message cannot be encoded.
    #[error("{what}: {message}")]
    Cdr {
        /// What was being decoded or encoded (a topic, a file, a type name).
        what: String,
        /// What is wrong, with the byte counts.
        message: String,
    },
}

/// Seconds as a ROS time (nanoseconds rounded).
pub fn time_from_seconds(t_s: f64) -> Time {
    let total_ns = (t_s * 1e9).round() as i64;
    Time {
        sec: total_ns.div_euclid(1_000_000_000) as i32,
        nanosec: total_ns.rem_euclid(1_000_000_000) as u32,
    }
}

/// A ROS time in seconds.
pub fn seconds_from_time(t: &Time) -> f64 {
    t.sec as f64 + t.nanosec as f64 * 1e-9
}

/// A core pose as `geometry_msgs/Pose`.
pub fn pose_msg(pose: &Pose) -> PoseMsg {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    PoseMsg {
        position: super::Point {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        orientation: Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        },
    }
}

impl TryFrom<&PoseMsg> for Pose {
    type Error = MsgError;
    fn try_from(m: &PoseMsg) -> Result<Self, MsgError> {
        let p = m.position;
        let q = m.orientation;
        if ![p.x, p.y, p.z].iter().all(|v| v.is_finite()) {
            return Err(MsgError::Value {
                field: "pose.position",
                message: format!("expected finite metres, got ({}, {}, {})", p.x, p.y, p.z),
            });
        }
        let quat = NaQuaternion::new(q.w, q.x, q.y, q.z);
        let norm = quat.norm();
        if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3) {
            return Err(MsgError::Value {
                field: "pose.orientation",
                message: format!("expected a unit quaternion, norm is {norm}"),
            });
        }
        Ok(Pose::from_parts(
            Translation3::new(p.x, p.y, p.z),
            UnitQuaternion::from_quaternion(quat),
        ))
    }
}

/// The pinhole camera of a `CameraInfo` of rectified images (zero distortion).
pub fn camera_from_info(info: &CameraInfo) -> Result<PinholeCamera, MsgError> {
    if info.d.iter().any(|&d| d != 0.0) {
        return Err(MsgError::Value {
            field: "camera_info.d",
            message: format!(
                "expected rectified images (zero distortion), got {:?} ({})",
                info.d, info.distortion_model
            ),
        });
    }
    PinholeCamera::from_k(&info.k, info.width, info.height).map_err(|e| MsgError::Value {
        field: "camera_info.k",
        message: e.to_string(),
    })
}

/// A `CameraInfo` for rectified images of `camera`.
pub fn camera_info(camera: &PinholeCamera, header: &Header) -> CameraInfo {
    let k = camera.k();
    CameraInfo {
        header: header.clone(),
        height: camera.height,
        width: camera.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k,
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
        roi: Default::default(),
    }
}

/// The right camera's `CameraInfo` of a rectified pair with baseline `baseline_m`: as
/// `camera_info`, with `P[3] = Tx = -fx * baseline` (the convention of `stereo_image_proc`
/// and the camera calibration tools: Tx in metres times pixels, negative for the right view).
pub fn right_camera_info(camera: &PinholeCamera, baseline_m: f64, header: &Header) -> CameraInfo {
    let mut info = camera_info(camera, header);
    info.p[3] = -camera.fx * baseline_m;
    info
}

/// The stereo baseline (metres) from the right camera's `CameraInfo`: `-P[3] / P[0]`, as
/// `stereo_image_proc` reads it. It must be positive and finite; the error names the field.
pub fn stereo_baseline_from_info(info: &CameraInfo, field: &'static str) -> Result<f64, MsgError> {
    let (fx, tx) = (info.p[0], info.p[3]);
    let baseline_m = -tx / fx;
    if !(fx.is_finite() && fx > 0.0 && baseline_m.is_finite() && baseline_m > 0.0) {
        return Err(MsgError::Value {
            field,
            message: format!(
                "P[0] = {fx}, P[3] = {tx}: expected the right view of a rectified pair \
                 (fx > 0 and Tx = -fx * baseline < 0)"
            ),
        });
    }
    Ok(baseline_m)
}

fn check_layout(img: &Image, field: &'static str, bytes_per_pixel: usize) -> Result<(), MsgError> {
    if img.width == 0 || img.height == 0 {
        return Err(MsgError::Layout {
            field,
            message: format!("empty image {}x{}", img.width, img.height),
        });
    }
    let row = img.width as u64 * bytes_per_pixel as u64;
    if (img.step as u64) < row {
        return Err(MsgError::Layout {
            field,
            message: format!(
                "step {} is shorter than a row of {} x {bytes_per_pixel} bytes",
                img.step, img.width
            ),
        });
    }
    let needed = img.step as u64 * (img.height as u64 - 1) + row;
    if (img.data.len() as u64) < needed {
        return Err(MsgError::Layout {
            field,
            message: format!(
                "data holds {} bytes, expected at least {needed} (step {} x height {})",
                img.data.len(),
                img.step,
                img.height
            ),
        });
    }
    Ok(())
}

/// Colour from `rgb8`, `bgr8`, `rgba8`, `bgra8` or `mono8`.
pub fn rgb_from_image(img: &Image, field: &'static str) -> Result<Rgb8Image, MsgError> {
    let (bpp, order) = colour_encoding(img, field)?;
    check_layout(img, field, bpp)?;
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = &img.data[y * step..y * step + w * bpp];
        data.extend(
            row.chunks_exact(bpp)
                .map(|p| [p[order[0]], p[order[1]], p[order[2]]]),
        );
    }
    CoreImage::from_vec(img.width, img.height, data).map_err(|e| MsgError::Layout {
        field,
        message: e.to_string(),
    })
}

/// Whether [`rgb_from_image`] would accept `img` (encoding and layout), without converting
/// it: cheap enough for the images a busy node skips, so a bad one is still counted as bad.
pub fn check_colour_image(img: &Image, field: &'static str) -> Result<(), MsgError> {
    let (bpp, _) = colour_encoding(img, field)?;
    check_layout(img, field, bpp)
}

/// Bytes per pixel and the RGB channel order of a colour encoding.
fn colour_encoding(img: &Image, field: &'static str) -> Result<(usize, [usize; 3]), MsgError> {
    match img.encoding.as_str() {
        "rgb8" => Ok((3, [0, 1, 2])),
        "bgr8" => Ok((3, [2, 1, 0])),
        "rgba8" => Ok((4, [0, 1, 2])),
        "bgra8" => Ok((4, [2, 1, 0])),
        "mono8" => Ok((1, [0, 0, 0])),
        other => Err(MsgError::Encoding {
            field,
            got: other.into(),
            expected: "rgb8, bgr8, rgba8, bgra8, mono8",
        }),
    }
}

/// Depth in metres from `32FC1` (metres, NaN invalid) or `16UC1` (millimetres, 0 invalid).
pub fn depth_from_image(img: &Image, field: &'static str) -> Result<DepthImage, MsgError> {
    let (bpp, mm) = match img.encoding.as_str() {
        "32FC1" => (4, false),
        "16UC1" | "mono16" => (2, true),
        other => {
            return Err(MsgError::Encoding {
                field,
                got: other.into(),
                expected: "32FC1 (metres) or 16UC1 (millimetres)",
            });
        }
    };
    check_layout(img, field, bpp)?;
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let big = img.is_bigendian != 0;
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = &img.data[y * step..y * step + w * bpp];
        for p in row.chunks_exact(bpp) {
            let v = if mm {
                let raw = if big {
                    u16::from_be_bytes([p[0], p[1]])
                } else {
                    u16::from_le_bytes([p[0], p[1]])
                };
                if raw == 0 {
                    f32::NAN
                } else {
                    raw as f32 * 1e-3
                }
            } else {
                let b = [p[0], p[1], p[2], p[3]];
                let v = if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                };
                // Non-positive and infinite depth is "no depth" (REP 118 uses +-Inf and NaN).
                if v.is_finite() && v > 0.0 {
                    v
                } else {
                    f32::NAN
                }
            };
            data.push(v);
        }
    }
    CoreImage::from_vec(img.width, img.height, data).map_err(|e| MsgError::Layout {
        field,
        message: e.to_string(),
    })
}

/// An `rgb8` image message.
pub fn image_from_rgb(img: &Rgb8Image, header: &Header) -> Image {
    Image {
        header: header.clone(),
        height: img.height(),
        width: img.width(),
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: img.width() * 3,
        data: img.data().iter().flatten().copied().collect(),
    }
}

/// A `32FC1` little-endian depth message in metres.
pub fn image_from_depth(depth_m: &DepthImage, header: &Header) -> Image {
    Image {
        header: header.clone(),
        height: depth_m.height(),
        width: depth_m.width(),
        encoding: "32FC1".into(),
        is_bigendian: 0,
        step: depth_m.width() * 4,
        data: depth_m
            .data()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    }
}

/// A validated pseudo-RGBD frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    /// Seconds.
    pub timestamp_s: f64,
    /// Colour.
    pub color: Rgb8Image,
    /// Depth, metres, NaN invalid.
    pub depth_m: DepthImage,
    /// Camera of both.
    pub camera: PinholeCamera,
}

impl TryFrom<&PseudoRgbd> for RgbdFrame {
    type Error = MsgError;
    fn try_from(m: &PseudoRgbd) -> Result<Self, MsgError> {
        let camera = camera_from_info(&m.camera_info)?;
        let color = rgb_from_image(&m.color, "color")?;
        let depth_m = depth_from_image(&m.depth, "depth")?;
        for (field, size) in [("color", color.size()), ("depth", depth_m.size())] {
            if size != (camera.width, camera.height) {
                return Err(MsgError::Layout {
                    field,
                    message: format!(
                        "{}x{} does not match camera_info {}x{}",
                        size.0, size.1, camera.width, camera.height
                    ),
                });
            }
        }
        Ok(Self {
            timestamp_s: seconds_from_time(&m.header.stamp),
            color,
            depth_m,
            camera,
        })
    }
}

/// The chunk as a wire message.
pub fn chunk_message(
    chunk: &crate::fusion::MeshChunk,
    header: Header,
    chunk_size_m: f32,
) -> super::MeshChunk {
    let m = &chunk.mesh;
    super::MeshChunk {
        header,
        chunk_x: chunk.id.x,
        chunk_y: chunk.id.y,
        chunk_z: chunk.id.z,
        chunk_size_m,
        version: chunk.version.min(u32::MAX as u64) as u32,
        vertices_m: m.vertices.iter().flatten().copied().collect(),
        normals: m.normals.iter().flatten().copied().collect(),
        colors: m.colors.iter().flatten().copied().collect(),
        triangles: m.triangles.iter().flatten().copied().collect(),
    }
}

/// The whole mesh as an rviz2 `TRIANGLE_LIST` marker, thinned to at most `max_triangles`.
pub fn marker_message(
    mesh: &crate::geometry::TriangleMesh,
    header: Header,
    max_triangles: usize,
) -> super::Marker {
    let n = mesh.triangles.len();
    let stride = n.div_ceil(max_triangles.max(1)).max(1);
    let mut points = Vec::new();
    let mut colors = Vec::new();
    for tri in mesh.triangles.iter().step_by(stride) {
        for &i in tri {
            let v = mesh.vertices[i as usize];
            points.push(super::Point {
                x: v[0] as f64,
                y: v[1] as f64,
                z: v[2] as f64,
            });
            let c = mesh
                .colors
                .get(i as usize)
                .copied()
                .unwrap_or([200, 120, 110]);
            colors.push(super::ColorRgba {
                r: c[0] as f32 / 255.0,
                g: c[1] as f32 / 255.0,
                b: c[2] as f32 / 255.0,
                a: 1.0,
            });
        }
    }
    super::Marker {
        header,
        ns: "edam_map".into(),
        id: 0,
        kind: super::MARKER_TRIANGLE_LIST,
        action: 0,
        pose: super::PoseMsg::default(),
        scale: super::Vector3 {
            x: 1.0,
            y: 1.0,
            z: 1.0,
        },
        color: super::ColorRgba {
            r: 1.0,
            g: 1.0,
            b: 1.0,
            a: 1.0,
        },
        points,
        colors,
        ..super::Marker::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Vector6, lie::se3_exp};

    #[test]
    fn time_round_trip() {
        let t = time_from_seconds(12.345678901);
        assert_eq!((t.sec, t.nanosec), (12, 345678901));
        assert!((seconds_from_time(&t) - 12.345678901).abs() < 1e-9);
        let neg = time_from_seconds(-0.25);
        assert_eq!((neg.sec, neg.nanosec), (-1, 750_000_000));
    }

    #[test]
    fn pose_round_trip_and_rejects() {
        let p = se3_exp(&Vector6::new(0.1, 0.2, -0.3, 0.01, 0.02, 0.03));
        let back = Pose::try_from(&pose_msg(&p)).expect("valid");
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-12);
        let mut bad = pose_msg(&p);
        bad.orientation.w = 3.0;
        assert!(
            Pose::try_from(&bad)
                .unwrap_err()
                .to_string()
                .contains("unit quaternion")
        );
        bad = pose_msg(&p);
        bad.position.x = f64::NAN;
        assert!(Pose::try_from(&bad).is_err());
    }

    #[test]
    fn images_round_trip_and_bad_layouts_are_named() {
        let rgb = CoreImage::from_vec(2, 2, vec![[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]])
            .expect("valid");
        let header = Header::default();
        let msg = image_from_rgb(&rgb, &header);
        assert_eq!(rgb_from_image(&msg, "image").expect("valid"), rgb);
        let mut bgr = msg.clone();
        bgr.encoding = "bgr8".into();
        assert_eq!(
            rgb_from_image(&bgr, "image").expect("valid").get(0, 0),
            [3, 2, 1]
        );
        let mut padded = msg.clone();
        padded.step = 8;
        padded.data = vec![1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        assert_eq!(rgb_from_image(&padded, "image").expect("valid"), rgb);
        let mut truncated = msg.clone();
        truncated.data.truncate(10);
        let err = rgb_from_image(&truncated, "image").unwrap_err().to_string();
        assert!(err.contains("image") && err.contains("10 bytes"), "{err}");
        let mut wrong = msg.clone();
        wrong.encoding = "yuv422".into();
        assert!(matches!(
            rgb_from_image(&wrong, "image"),
            Err(MsgError::Encoding { .. })
        ));
        let mut short_step = msg;
        short_step.step = 4;
        assert!(
            rgb_from_image(&short_step, "image")
                .unwrap_err()
                .to_string()
                .contains("step")
        );

        let depth = CoreImage::from_vec(2, 1, vec![0.08, f32::NAN]).expect("valid");
        let dmsg = image_from_depth(&depth, &header);
        let back = depth_from_image(&dmsg, "depth").expect("valid");
        assert_eq!(back.get(0, 0), 0.08);
        assert!(back.get(1, 0).is_nan());
        let mm = Image {
            encoding: "16UC1".into(),
            width: 2,
            height: 1,
            step: 4,
            data: vec![80, 0, 0, 0],
            ..Default::default()
        };
        let back = depth_from_image(&mm, "depth").expect("valid");
        assert!((back.get(0, 0) - 0.08).abs() < 1e-7 && back.get(1, 0).is_nan());
    }

    #[test]
    fn camera_info_round_trip_and_distortion_refused() {
        let cam = PinholeCamera::new(383.19, 383.19, 155.966, 124.334, 640, 480).expect("valid");
        let info = camera_info(&cam, &Header::default());
        assert_eq!(camera_from_info(&info).expect("valid"), cam);
        let mut distorted = info;
        distorted.d = vec![0.1, 0.0, 0.0, 0.0, 0.0];
        let err = camera_from_info(&distorted).unwrap_err().to_string();
        assert!(
            err.contains("camera_info.d") && err.contains("rectified"),
            "{err}"
        );
    }

    #[test]
    fn pseudo_rgbd_sizes_must_match_the_camera() {
        let cam = PinholeCamera::new(10.0, 10.0, 1.5, 1.0, 4, 3).expect("valid");
        let header = Header::default();
        let mut m = PseudoRgbd {
            header: header.clone(),
            color: image_from_rgb(&CoreImage::new(4, 3, [9, 9, 9]), &header),
            depth: image_from_depth(&CoreImage::new(4, 3, 0.05f32), &header),
            camera_info: camera_info(&cam, &header),
            inference_duration_s: 0.01,
        };
        assert!(RgbdFrame::try_from(&m).is_ok());
        m.depth = image_from_depth(&CoreImage::new(2, 3, 0.05f32), &header);
        let err = RgbdFrame::try_from(&m).unwrap_err().to_string();
        assert!(
            err.contains("depth") && err.contains("camera_info 4x3"),
            "{err}"
        );
    }
}
