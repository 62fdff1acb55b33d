//! Trajectory files: TUM (`timestamp tx ty tz qx qy qz qw`) and KITTI (a row-major 3x4
//! matrix per line). Both hold `world_from_camera` (T_wc), metres.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion};

use super::{IoError, read_text, write_file};
use crate::geometry::Pose;

/// A pose with its time stamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    /// Seconds (sequence time).
    pub timestamp_s: f64,
    /// `world_from_camera`.
    pub world_from_camera: Pose,
}

fn parse_numbers(path: &Path, line_no: usize, line: &str, n: usize) -> Result<Vec<f64>, IoError> {
    let values: Vec<&str> = line.split_whitespace().collect();
    if values.len() != n {
        return Err(IoError::Parse {
            path: path.to_path_buf(),
            line: line_no,
            message: format!("expected {n} numbers, found {}", values.len()),
        });
    }
    values
        .iter()
        .map(|s| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| IoError::Parse {
                    path: path.to_path_buf(),
                    line: line_no,
                    message: format!("'{s}' is not a finite number"),
                })
        })
        .collect()
}

/// Parses TUM trajectory text; `path` names the source in errors. Comment lines start with `#`.
/// The quaternion is normalised; one far from unit length (|q| outside 0.9..1.1) is an error.
pub fn parse_tum(text: &str, path: &Path) -> Result<Vec<TimedPose>, IoError> {
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v = parse_numbers(path, i + 1, line, 8)?;
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        let norm = q.norm();
        if !(0.9..=1.1).contains(&norm) {
            return Err(IoError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message: format!("quaternion (qx qy qz qw) has norm {norm:.4}, expected 1"),
            });
        }
        if let Some(last) = poses.last().map(|p: &TimedPose| p.timestamp_s)
            && v[0] < last
        {
            return Err(IoError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message: format!("timestamp {} is earlier than the previous {last}", v[0]),
            });
        }
        poses.push(TimedPose {
            timestamp_s: v[0],
            world_from_camera: Pose::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    Ok(poses)
}

/// Formats poses as TUM text.
pub fn format_tum(poses: &[TimedPose]) -> String {
    let mut out = String::from("# timestamp tx ty tz qx qy qz qw (world_from_camera, metres)\n");
    for p in poses {
        let t = p.world_from_camera.translation.vector;
        let q = p.world_from_camera.rotation.coords; // (x, y, z, w)
        let _ = writeln!(
            out,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            p.timestamp_s, t.x, t.y, t.z, q.x, q.y, q.z, q.w
        );
    }
    out
}

/// Reads a TUM trajectory file.
pub fn read_tum(path: &Path) -> Result<Vec<TimedPose>, IoError> {
    parse_tum(&read_text(path)?, path)
}

/// Writes a TUM trajectory file.
pub fn write_tum(path: &Path, poses: &[TimedPose]) -> Result<(), IoError> {
    write_file(path, format_tum(poses).as_bytes())
}

/// Parses KITTI trajectory text (12 numbers per line, row-major 3x4 `[R | t]`). KITTI has no
/// time stamps: pose `i` gets `timestamp_s = i`. The rotation block is projected onto the
/// nearest rotation; one far from orthonormal is an error.
pub fn parse_kitti(text: &str, path: &Path) -> Result<Vec<TimedPose>, IoError> {
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v = parse_numbers(path, i + 1, line, 12)?;
        let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        if (m * m.transpose() - Matrix3::identity()).norm() > 1e-3 || m.determinant() < 0.0 {
            return Err(IoError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                message: "the 3x3 block is not a rotation".into(),
            });
        }
        let rotation = Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity());
        poses.push(TimedPose {
            timestamp_s: poses.len() as f64,
            world_from_camera: Pose::from_parts(
                Translation3::new(v[3], v[7], v[11]),
                UnitQuaternion::from_rotation_matrix(&rotation),
            ),
        });
    }
    Ok(poses)
}

/// Formats poses as KITTI text (time stamps are dropped).
pub fn format_kitti(poses: &[TimedPose]) -> String {
    let mut out = String::new();
    for p in poses {
        let r = p
            .world_from_camera
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let t = p.world_from_camera.translation.vector;
        let _ = writeln!(
            out,
            "{:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e} {:.9e}",
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z
        );
    }
    out
}

/// Reads a KITTI trajectory file.
pub fn read_kitti(path: &Path) -> Result<Vec<TimedPose>, IoError> {
    parse_kitti(&read_text(path)?, path)
}

/// Writes a KITTI trajectory file.
pub fn write_kitti(path: &Path, poses: &[TimedPose]) -> Result<(), IoError> {
    write_file(path, format_kitti(poses).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Vector6, lie::se3_exp};

    fn sample() -> Vec<TimedPose> {
        (0..5)
            .map(|i| TimedPose {
                timestamp_s: i as f64 / 30.0,
                world_from_camera: se3_exp(&Vector6::new(
                    0.1 * i as f64,
                    -0.2,
                    0.05,
                    0.01 * i as f64,
                    0.002,
                    -0.3,
                )),
            })
            .collect()
    }

    fn close(a: &[TimedPose], b: &[TimedPose], tol: f64) -> bool {
        a.len() == b.len()
            && a.iter().zip(b).all(|(p, q)| {
                (p.world_from_camera.translation.vector - q.world_from_camera.translation.vector)
                    .norm()
                    < tol
                    && p.world_from_camera
                        .rotation
                        .angle_to(&q.world_from_camera.rotation)
                        < tol
            })
    }

    #[test]
    fn tum_and_kitti_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let poses = sample();
        let tum = dir.path().join("t.txt");
        write_tum(&tum, &poses).expect("write");
        let back = read_tum(&tum).expect("read");
        assert!(close(&poses, &back, 1e-8));
        assert!((back[3].timestamp_s - 0.1).abs() < 1e-6);
        let kitti = dir.path().join("k.txt");
        write_kitti(&kitti, &poses).expect("write");
        let back = read_kitti(&kitti).expect("read");
        assert!(close(&poses, &back, 1e-8));
        assert_eq!(back[4].timestamp_s, 4.0);
    }

    #[test]
    fn malformed_lines_name_file_and_line() {
        let p = Path::new("traj.txt");
        let err = parse_tum("# c\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", p).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("traj.txt:3: expected 8 numbers"),
            "{err}"
        );
        let err = parse_tum("0 0 0 x 0 0 0 1\n", p).unwrap_err();
        assert!(err.to_string().contains("traj.txt:1: 'x'"), "{err}");
        let err = parse_tum("0 0 0 0 0 0 0 2\n", p).unwrap_err();
        assert!(err.to_string().contains("norm"), "{err}");
        let err = parse_tum("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", p).unwrap_err();
        assert!(err.to_string().contains("earlier"), "{err}");
        let err = parse_tum("0 nan 0 0 0 0 0 1\n", p).unwrap_err();
        assert!(err.to_string().contains("finite"), "{err}");
        let err = parse_kitti("1 0 0 0 0 1 0 0 0 0 2 0\n", p).unwrap_err();
        assert!(err.to_string().contains("rotation"), "{err}");
    }
}

/// Writes a TUM trajectory one pose at a time (a node's output: memory stays flat however
/// long it runs, and a crash loses at most the unflushed tail).
#[derive(Debug)]
pub struct TumAppender {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl TumAppender {
    /// Creates (truncates) `path` and writes the header line.
    pub fn create(path: &Path) -> Result<Self, IoError> {
        use std::io::Write as _;
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            super::create_dir(parent)?;
        }
        let file =
            std::fs::File::create(path).map_err(|e| super::os_error(path, "cannot create", e))?;
        let mut out = std::io::BufWriter::new(file);
        out.write_all(b"# timestamp tx ty tz qx qy qz qw (world_from_camera, metres)\n")
            .map_err(|e| super::os_error(path, "cannot write", e))?;
        Ok(Self {
            path: path.to_path_buf(),
            out,
        })
    }

    /// Appends one pose.
    pub fn append(&mut self, pose: &TimedPose) -> Result<(), IoError> {
        use std::io::Write as _;
        let t = pose.world_from_camera.translation.vector;
        let q = pose.world_from_camera.rotation.coords;
        writeln!(
            self.out,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            pose.timestamp_s, t.x, t.y, t.z, q.x, q.y, q.z, q.w
        )
        .map_err(|e| super::os_error(&self.path, "cannot write", e))
    }

    /// Flushes what was appended to the file.
    pub fn flush(&mut self) -> Result<(), IoError> {
        use std::io::Write as _;
        self.out
            .flush()
            .map_err(|e| super::os_error(&self.path, "cannot write", e))
    }
}
