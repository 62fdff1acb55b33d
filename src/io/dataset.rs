//! Dataset folders, read into one [`Sequence`] type whatever their layout.
//!
//! | layout | detected by | colour | depth | right | poses |
//! |---|---|---|---|---|---|
//! | TUM RGB-D | `rgb.txt` | `rgb.txt` entries | `depth.txt` (or `associations.txt`), 5000 units/m unless `depth_scale.txt` or an option says otherwise | `right.txt` (edam extension) | `groundtruth.txt` |
//! | Hamlyn rectified | `image01/` | `image01/*.jpg` | `depth01/*.png`, mm | `image02/` | none |
//! | EDaM test | `color/` | `color/*.jpg` | `depth/*.png`, mm | none | none |
//!
//! All need `intrinsics.txt` (3x3 K) at the root. Frames are listed when the sequence opens
//! (cheap) and decoded on demand by [`Sequence::load`], so a 600-frame sequence costs no
//! memory until it is read. Hamlyn and EDaM frames have no time stamps: frame `n` (the integer
//! file name) is at `n / NOMINAL_FPS` seconds.

use std::path::{Path, PathBuf};

use nalgebra::Translation3;

use super::png::{read_depth_png, read_rgb, write_depth_png, write_rgb_png};
use super::trajectory::{TimedPose, format_tum, parse_tum};
use super::{IoError, create_dir, read_text, write_file};
use crate::geometry::{PinholeCamera, Pose};
use crate::image::{DepthImage, Rgb8Image};

/// Frame rate assumed for layouts without time stamps, frames per second.
pub const NOMINAL_FPS: f64 = 30.0;
/// TUM RGB-D depth PNGs hold 5000 units per metre.
pub const TUM_DEPTH_UNITS_PER_M: f64 = 5000.0;
/// Hamlyn and EDaM depth PNGs hold millimetres.
pub const MM_DEPTH_UNITS_PER_M: f64 = 1000.0;
/// Largest time difference for associating TUM colour, depth, right and pose entries, seconds
/// (the TUM `associate.py` default).
pub const ASSOCIATION_TOLERANCE_S: f64 = 0.02;

/// Options for [`open_dataset`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DatasetOptions {
    /// Depth PNG units per metre; `None` takes the layout's default (or `depth_scale.txt`).
    pub depth_units_per_m: Option<f64>,
}

/// The folder layouts edam reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum DatasetLayout {
    /// TUM RGB-D (`rgb.txt`, `depth.txt`, ...), also what `edam synth` writes.
    Tum,
    /// Hamlyn rectified (`image01/`, `image02/`, `depth01/`).
    Hamlyn,
    /// The original EDaM test layout (`color/`, `depth/`).
    EdamTest,
}

/// One frame's files and metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEntry {
    /// Position in the sequence, from 0.
    pub index: usize,
    /// Seconds.
    pub timestamp_s: f64,
    /// Colour image.
    pub color_path: PathBuf,
    /// Depth PNG, if the frame has depth.
    pub depth_path: Option<PathBuf>,
    /// Right stereo image, if any.
    pub right_path: Option<PathBuf>,
    /// Ground-truth `world_from_camera`, if any.
    pub world_from_camera_gt: Option<Pose>,
}

/// A dataset: camera, frame list and depth units. Frames load on demand.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// The dataset folder.
    pub root: PathBuf,
    /// Which layout it has.
    pub layout: DatasetLayout,
    /// The (left) camera; its size is the first colour image's.
    pub camera: PinholeCamera,
    /// Frames in time order.
    pub frames: Vec<FrameEntry>,
    /// Depth PNG units per metre.
    pub depth_units_per_m: f64,
}

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Position in the sequence.
    pub index: usize,
    /// Seconds.
    pub timestamp_s: f64,
    /// Colour.
    pub color: Rgb8Image,
    /// Depth in metres, NaN invalid.
    pub depth_m: Option<DepthImage>,
    /// Right stereo view.
    pub right: Option<Rgb8Image>,
    /// Ground-truth `world_from_camera`.
    pub world_from_camera_gt: Option<Pose>,
}

impl Sequence {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are no frames (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Whether any frame has ground-truth poses.
    pub fn has_ground_truth(&self) -> bool {
        self.frames.iter().any(|f| f.world_from_camera_gt.is_some())
    }

    /// Decodes frame `i`, checking every image against the camera's size.
    pub fn load(&self, i: usize) -> Result<Frame, IoError> {
        let entry = self.frames.get(i).ok_or_else(|| IoError::FrameIndex {
            path: self.root.clone(),
            index: i,
            len: self.frames.len(),
        })?;
        let color = read_rgb(&entry.color_path)?;
        self.check_size(
            &entry.color_path,
            color.size(),
            "the camera size, from the first frame",
        )?;
        let depth_m = match &entry.depth_path {
            Some(p) => {
                let d = read_depth_png(p, self.depth_units_per_m)?;
                self.check_size(p, d.size(), "the colour image size")?;
                Some(d)
            }
            None => None,
        };
        let right = match &entry.right_path {
            Some(p) => {
                let r = read_rgb(p)?;
                self.check_size(p, r.size(), "the left image size")?;
                Some(r)
            }
            None => None,
        };
        Ok(Frame {
            index: entry.index,
            timestamp_s: entry.timestamp_s,
            color,
            depth_m,
            right,
            world_from_camera_gt: entry.world_from_camera_gt,
        })
    }

    fn check_size(
        &self,
        path: &Path,
        got: (u32, u32),
        reason: &'static str,
    ) -> Result<(), IoError> {
        if got != (self.camera.width, self.camera.height) {
            return Err(IoError::Size {
                path: path.to_path_buf(),
                expected_width: self.camera.width,
                expected_height: self.camera.height,
                got_width: got.0,
                got_height: got.1,
                reason,
            });
        }
        Ok(())
    }
}

/// The stereo baseline of a dataset folder, metres, where the folder records one: `edam synth
/// --stereo-baseline-mm` writes it to `scene.json` (`config.stereo_baseline_m`); Hamlyn's
/// rectified folders state it in their `README.md` ("Stereo baseline: 5.382236 mm"). `None`
/// when neither says; an error when a file says something unreadable.
pub fn stereo_baseline_m(root: &Path) -> Result<Option<f64>, IoError> {
    let scene = root.join("scene.json");
    if scene.is_file() {
        let text = read_text(&scene)?;
        let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| IoError::Format {
            path: scene.clone(),
            message: format!("invalid JSON: {e}"),
        })?;
        if let Some(b) = json.pointer("/config/stereo_baseline_m") {
            return match b.as_f64() {
                Some(b) if b.is_finite() && b > 0.0 => Ok(Some(b)),
                // edam synth writes 0 (or null) for a monocular sequence.
                Some(0.0) => Ok(None),
                None if b.is_null() => Ok(None),
                _ => Err(IoError::Format {
                    path: scene,
                    message: format!(
                        "config.stereo_baseline_m = {b}: expected a baseline in metres > 0"
                    ),
                }),
            };
        }
    }
    let readme = root.join("README.md");
    if readme.is_file() {
        let text = read_text(&readme)?;
        for (n, line) in text.lines().enumerate() {
            let Some(rest) = line.split("Stereo baseline:").nth(1) else {
                continue;
            };
            let rest = rest.trim_start();
            let value = rest.split_whitespace().next().unwrap_or("");
            let mm: Option<f64> = value.parse().ok();
            let unit_ok = rest[value.len()..].trim_start().starts_with("mm");
            return match mm {
                Some(mm) if unit_ok && mm.is_finite() && mm > 0.0 => Ok(Some(mm * 1e-3)),
                _ => Err(IoError::Parse {
                    path: readme,
                    line: n + 1,
                    message: format!(
                        "'{}': expected \"Stereo baseline: <millimetres> mm\"",
                        line.trim()
                    ),
                }),
            };
        }
    }
    Ok(None)
}

/// Opens a dataset folder, detecting its layout.
pub fn open_dataset(root: &Path, options: &DatasetOptions) -> Result<Sequence, IoError> {
    if !root.is_dir() {
        return Err(IoError::Missing {
            path: root.to_path_buf(),
            expected: "a dataset folder".into(),
        });
    }
    if let Some(units) = options.depth_units_per_m
        && !(units.is_finite() && units > 0.0)
    {
        return Err(IoError::Format {
            path: root.to_path_buf(),
            message: format!("depth scale {units} units per metre: expected a finite number > 0"),
        });
    }
    let (layout, frames, default_units) = if root.join("rgb.txt").is_file() {
        let (frames, units) = list_tum(root)?;
        (DatasetLayout::Tum, frames, units)
    } else if root.join("image01").is_dir() {
        let frames = list_numbered(root, "image01", Some("depth01"), Some("image02"))?;
        (DatasetLayout::Hamlyn, frames, MM_DEPTH_UNITS_PER_M)
    } else if root.join("color").is_dir() {
        let frames = list_numbered(root, "color", Some("depth"), None)?;
        (DatasetLayout::EdamTest, frames, MM_DEPTH_UNITS_PER_M)
    } else {
        let found: Vec<String> = std::fs::read_dir(root)
            .map_err(|e| super::os_error(root, "cannot list folder", e))?
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .take(10)
            .collect();
        return Err(IoError::UnknownLayout {
            path: root.to_path_buf(),
            message: format!(
                "expected rgb.txt (TUM), image01/ (Hamlyn) or color/ (EDaM test); found {}",
                if found.is_empty() {
                    "an empty folder".to_string()
                } else {
                    found.join(", ")
                }
            ),
        });
    };
    let camera = read_camera(root, &frames[0].color_path)?;
    Ok(Sequence {
        root: root.to_path_buf(),
        layout,
        camera,
        frames,
        depth_units_per_m: options.depth_units_per_m.unwrap_or(default_units),
    })
}

/// Reads `intrinsics.txt`, sizing the camera from `first_image`.
fn read_camera(root: &Path, first_image: &Path) -> Result<PinholeCamera, IoError> {
    let path = root.join("intrinsics.txt");
    if !path.is_file() {
        return Err(IoError::Missing {
            path,
            expected: "the 3x3 camera matrix 'fx 0 cx / 0 fy cy / 0 0 1'".into(),
        });
    }
    let (w, h) = image::image_dimensions(first_image).map_err(|source| IoError::Image {
        path: first_image.to_path_buf(),
        source,
    })?;
    let camera =
        PinholeCamera::from_intrinsics_text(&read_text(&path)?, w, h).map_err(|source| {
            IoError::Camera {
                path: path.clone(),
                source,
            }
        })?;
    if !(0.0..w as f64).contains(&camera.cx) || !(0.0..h as f64).contains(&camera.cy) {
        return Err(IoError::Format {
            path,
            message: format!(
                "principal point ({}, {}) lies outside the {w}x{h} images (first: {})",
                camera.cx,
                camera.cy,
                first_image.display()
            ),
        });
    }
    Ok(camera)
}

fn is_image(path: &Path) -> bool {
    matches!(
        path.extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref(),
        Some("jpg" | "jpeg" | "png")
    )
}

/// Lists `folder`'s images sorted by their integer file name (as the original code does),
/// pairing each with `depth_folder/<stem>.png` and `right_folder/<same name>` when present.
fn list_numbered(
    root: &Path,
    folder: &str,
    depth_folder: Option<&str>,
    right_folder: Option<&str>,
) -> Result<Vec<FrameEntry>, IoError> {
    let dir = root.join(folder);
    let mut images: Vec<(u64, PathBuf)> = Vec::new();
    for entry in
        std::fs::read_dir(&dir).map_err(|e| super::os_error(&dir, "cannot list folder", e))?
    {
        let path = entry
            .map_err(|e| super::os_error(&dir, "cannot list folder", e))?
            .path();
        if !is_image(&path) {
            continue;
        }
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or_default();
        let number = stem.parse::<u64>().map_err(|_| IoError::Format {
            path: path.clone(),
            message: "frame file names must be integers (e.g. 0000000042.jpg)".into(),
        })?;
        images.push((number, path));
    }
    if images.is_empty() {
        return Err(IoError::Format {
            path: dir,
            message: "holds no .jpg or .png frames".into(),
        });
    }
    images.sort();
    Ok(images
        .into_iter()
        .enumerate()
        .map(|(index, (number, color_path))| {
            let stem = color_path
                .file_stem()
                .map(|s| s.to_os_string())
                .unwrap_or_default();
            let depth_path = depth_folder
                .map(|d| root.join(d).join(&stem).with_extension("png"))
                .filter(|p| p.is_file());
            let right_path = right_folder
                .and_then(|r| color_path.file_name().map(|n| root.join(r).join(n)))
                .filter(|p| p.is_file());
            FrameEntry {
                index,
                timestamp_s: number as f64 / NOMINAL_FPS,
                color_path,
                depth_path,
                right_path,
                world_from_camera_gt: None,
            }
        })
        .collect())
}

/// Parses a TUM list file (`timestamp path` per line) into (time, absolute path).
fn read_tum_list(root: &Path, name: &str) -> Result<Vec<(f64, PathBuf)>, IoError> {
    let path = root.join(name);
    let text = read_text(&path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(t), Some(file), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(IoError::Parse {
                path,
                line: i + 1,
                message: "expected 'timestamp filename'".into(),
            });
        };
        let t = t
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| IoError::Parse {
                path: path.clone(),
                line: i + 1,
                message: format!("'{t}' is not a time stamp in seconds"),
            })?;
        let file_path = root.join(file);
        if !file_path.is_file() {
            return Err(IoError::Parse {
                path,
                line: i + 1,
                message: format!("lists '{file}', which does not exist"),
            });
        }
        out.push((t, file_path));
    }
    Ok(out)
}

/// The entry of `sorted` nearest to `t`, if within the association tolerance.
fn nearest<T: Clone>(sorted: &[(f64, T)], t: f64) -> Option<T> {
    let i = sorted.partition_point(|(s, _)| *s < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| sorted.get(j))
        .filter(|(s, _)| (s - t).abs() <= ASSOCIATION_TOLERANCE_S)
        .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
        .map(|(_, v)| v.clone())
}

/// The ground-truth pose at `t`: interpolated (linear position, slerp rotation) between the
/// samples around it when they are at most 0.1 s apart, else the nearest within tolerance.
fn pose_at(gt: &[TimedPose], t: f64) -> Option<Pose> {
    let i = gt.partition_point(|p| p.timestamp_s < t);
    if i > 0 && i < gt.len() {
        let (a, b) = (&gt[i - 1], &gt[i]);
        let span = b.timestamp_s - a.timestamp_s;
        if span > 0.0 && span <= 0.1 {
            let s = (t - a.timestamp_s) / span;
            let ta = a.world_from_camera.translation.vector;
            let tb = b.world_from_camera.translation.vector;
            let rotation = a
                .world_from_camera
                .rotation
                .slerp(&b.world_from_camera.rotation, s);
            return Some(Pose::from_parts(
                Translation3::from(ta + (tb - ta) * s),
                rotation,
            ));
        }
    }
    let pairs: Vec<(f64, Pose)> = gt
        .iter()
        .map(|p| (p.timestamp_s, p.world_from_camera))
        .collect();
    nearest(&pairs, t)
}

fn list_tum(root: &Path) -> Result<(Vec<FrameEntry>, f64), IoError> {
    let rgb = read_tum_list(root, "rgb.txt")?;
    if rgb.is_empty() {
        return Err(IoError::Format {
            path: root.join("rgb.txt"),
            message: "lists no frames".into(),
        });
    }
    // Colour-depth pairs: associations.txt when present, else nearest time stamps.
    let depth_for: Vec<Option<PathBuf>> = if root.join("associations.txt").is_file() {
        let path = root.join("associations.txt");
        let text = read_text(&path)?;
        let mut by_rgb: Vec<(f64, PathBuf)> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let parts: Vec<&str> = line.split_whitespace().collect();
            if parts.len() != 4 {
                return Err(IoError::Parse {
                    path,
                    line: i + 1,
                    message: "expected 't_rgb rgb_file t_depth depth_file'".into(),
                });
            }
            let t = parts[0].parse::<f64>().map_err(|_| IoError::Parse {
                path: path.clone(),
                line: i + 1,
                message: format!("'{}' is not a time stamp", parts[0]),
            })?;
            let depth = root.join(parts[3]);
            if !depth.is_file() {
                return Err(IoError::Parse {
                    path,
                    line: i + 1,
                    message: format!("lists '{}', which does not exist", parts[3]),
                });
            }
            by_rgb.push((t, depth));
        }
        by_rgb.sort_by(|a, b| a.0.total_cmp(&b.0));
        rgb.iter().map(|(t, _)| nearest(&by_rgb, *t)).collect()
    } else if root.join("depth.txt").is_file() {
        let mut depth = read_tum_list(root, "depth.txt")?;
        depth.sort_by(|a, b| a.0.total_cmp(&b.0));
        rgb.iter().map(|(t, _)| nearest(&depth, *t)).collect()
    } else {
        vec![None; rgb.len()]
    };
    let right_for: Vec<Option<PathBuf>> = if root.join("right.txt").is_file() {
        let mut right = read_tum_list(root, "right.txt")?;
        right.sort_by(|a, b| a.0.total_cmp(&b.0));
        rgb.iter().map(|(t, _)| nearest(&right, *t)).collect()
    } else {
        vec![None; rgb.len()]
    };
    let gt = if root.join("groundtruth.txt").is_file() {
        let path = root.join("groundtruth.txt");
        parse_tum(&read_text(&path)?, &path)?
    } else {
        Vec::new()
    };
    let units = if root.join("depth_scale.txt").is_file() {
        let path = root.join("depth_scale.txt");
        let text = read_text(&path)?;
        text.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v > 0.0)
            .ok_or_else(|| IoError::Parse {
                path,
                line: 1,
                message: format!(
                    "'{}' is not a depth scale (units per metre > 0)",
                    text.trim()
                ),
            })?
    } else {
        TUM_DEPTH_UNITS_PER_M
    };
    let frames = rgb
        .into_iter()
        .zip(depth_for)
        .zip(right_for)
        .enumerate()
        .map(
            |(index, (((t, color_path), depth_path), right_path))| FrameEntry {
                index,
                timestamp_s: t,
                color_path,
                depth_path,
                right_path,
                world_from_camera_gt: pose_at(&gt, t),
            },
        )
        .collect();
    Ok((frames, units))
}

/// Writes a sequence in the TUM RGB-D layout (as `edam synth` does): `rgb/`, `depth/`,
/// `right/`, their list files, `associations.txt`, `groundtruth.txt`, `intrinsics.txt` and
/// `depth_scale.txt`. Files are written as frames arrive; the lists by [`TumWriter::finish`].
#[derive(Debug)]
pub struct TumWriter {
    root: PathBuf,
    camera: PinholeCamera,
    units_per_m: f64,
    rgb: Vec<(f64, String)>,
    depth: Vec<(f64, String)>,
    right: Vec<(f64, String)>,
    poses: Vec<TimedPose>,
}

impl TumWriter {
    /// Creates the folder (and `rgb/`, `depth/`).
    pub fn create(root: &Path, camera: &PinholeCamera, units_per_m: f64) -> Result<Self, IoError> {
        if !(units_per_m.is_finite() && units_per_m > 0.0) {
            return Err(IoError::Format {
                path: root.to_path_buf(),
                message: format!("depth scale {units_per_m}: expected units per metre > 0"),
            });
        }
        create_dir(&root.join("rgb"))?;
        create_dir(&root.join("depth"))?;
        Ok(Self {
            root: root.to_path_buf(),
            camera: *camera,
            units_per_m,
            rgb: Vec::new(),
            depth: Vec::new(),
            right: Vec::new(),
            poses: Vec::new(),
        })
    }

    /// Writes one frame's images and records its entries.
    pub fn write_frame(
        &mut self,
        timestamp_s: f64,
        color: &Rgb8Image,
        depth_m: Option<&DepthImage>,
        right: Option<&Rgb8Image>,
        world_from_camera_gt: Option<&Pose>,
    ) -> Result<(), IoError> {
        let n = self.rgb.len();
        let name = format!("{n:06}.png");
        let rgb_rel = format!("rgb/{name}");
        let path = self.root.join(&rgb_rel);
        self.check(&path, color.size())?;
        write_rgb_png(&path, color)?;
        self.rgb.push((timestamp_s, rgb_rel));
        if let Some(d) = depth_m {
            let rel = format!("depth/{name}");
            let path = self.root.join(&rel);
            self.check(&path, d.size())?;
            write_depth_png(&path, d, self.units_per_m)?;
            self.depth.push((timestamp_s, rel));
        }
        if let Some(r) = right {
            if self.right.is_empty() {
                create_dir(&self.root.join("right"))?;
            }
            let rel = format!("right/{name}");
            let path = self.root.join(&rel);
            self.check(&path, r.size())?;
            write_rgb_png(&path, r)?;
            self.right.push((timestamp_s, rel));
        }
        if let Some(p) = world_from_camera_gt {
            self.poses.push(TimedPose {
                timestamp_s,
                world_from_camera: *p,
            });
        }
        Ok(())
    }

    fn check(&self, path: &Path, got: (u32, u32)) -> Result<(), IoError> {
        if got != (self.camera.width, self.camera.height) {
            return Err(IoError::Size {
                path: path.to_path_buf(),
                expected_width: self.camera.width,
                expected_height: self.camera.height,
                got_width: got.0,
                got_height: got.1,
                reason: "the camera size",
            });
        }
        Ok(())
    }

    /// Writes the list files, intrinsics and depth scale.
    pub fn finish(self) -> Result<(), IoError> {
        let list = |header: &str, entries: &[(f64, String)]| {
            let mut s = format!("# {header}\n# timestamp filename\n");
            for (t, f) in entries {
                s.push_str(&format!("{t:.6} {f}\n"));
            }
            s
        };
        write_file(
            &self.root.join("rgb.txt"),
            list("colour images", &self.rgb).as_bytes(),
        )?;
        if !self.depth.is_empty() {
            write_file(
                &self.root.join("depth.txt"),
                list("depth images", &self.depth).as_bytes(),
            )?;
            let mut assoc = String::new();
            for (t, f) in &self.rgb {
                if let Some((td, fd)) = self.depth.iter().find(|(td, _)| td == t) {
                    assoc.push_str(&format!("{t:.6} {f} {td:.6} {fd}\n"));
                }
            }
            write_file(&self.root.join("associations.txt"), assoc.as_bytes())?;
            write_file(
                &self.root.join("depth_scale.txt"),
                format!("{}\n", self.units_per_m).as_bytes(),
            )?;
        }
        if !self.right.is_empty() {
            write_file(
                &self.root.join("right.txt"),
                list("right stereo images", &self.right).as_bytes(),
            )?;
        }
        if !self.poses.is_empty() {
            write_file(
                &self.root.join("groundtruth.txt"),
                format_tum(&self.poses).as_bytes(),
            )?;
        }
        let c = &self.camera;
        write_file(
            &self.root.join("intrinsics.txt"),
            format!("{} 0 {}\n0 {} {}\n0 0 1\n", c.fx, c.cx, c.fy, c.cy).as_bytes(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Vector6, lie::se3_exp};
    use crate::image::Image;

    #[test]
    fn the_stereo_baseline_comes_from_scene_json_or_the_hamlyn_readme() {
        let dir = tempfile::tempdir().expect("tempdir");
        let d = dir.path();
        assert_eq!(stereo_baseline_m(d).expect("nothing"), None);
        std::fs::write(
            d.join("README.md"),
            "# x\nStereo baseline: 5.382236 mm (rectified01)\n",
        )
        .expect("write");
        let b = stereo_baseline_m(d).expect("readme").expect("a baseline");
        assert!((b - 0.005382236).abs() < 1e-12);
        std::fs::write(d.join("README.md"), "Stereo baseline: five mm\n").expect("write");
        let e = stereo_baseline_m(d).expect_err("unparsable");
        assert!(e.to_string().contains("README.md:1"), "{e}");
        // scene.json wins; 0 means monocular.
        std::fs::write(
            d.join("scene.json"),
            r#"{"config":{"stereo_baseline_m":0.004}}"#,
        )
        .expect("write");
        assert_eq!(stereo_baseline_m(d).expect("scene"), Some(0.004));
        std::fs::write(
            d.join("scene.json"),
            r#"{"config":{"stereo_baseline_m":0.0}}"#,
        )
        .expect("write");
        assert_eq!(stereo_baseline_m(d).expect("mono"), None);
        std::fs::write(
            d.join("scene.json"),
            r#"{"config":{"stereo_baseline_m":-1}}"#,
        )
        .expect("write");
        assert!(stereo_baseline_m(d).is_err());
    }

    fn camera() -> PinholeCamera {
        PinholeCamera::new(20.0, 20.0, 7.5, 5.5, 16, 12).expect("valid")
    }

    fn write_tum_fixture(dir: &Path) {
        let cam = camera();
        let mut w = TumWriter::create(dir, &cam, 50_000.0).expect("create");
        for i in 0..3 {
            let color = Image::new(16, 12, [i as u8 * 10, 100, 200]);
            let depth = Image::new(16, 12, 0.05 + 0.001 * i as f32);
            let right = Image::new(16, 12, [1, 2, 3]);
            let pose = se3_exp(&Vector6::new(
                0.0,
                0.01 * i as f64,
                0.0,
                0.001 * i as f64,
                0.0,
                0.0,
            ));
            w.write_frame(
                i as f64 / 30.0,
                &color,
                Some(&depth),
                Some(&right),
                Some(&pose),
            )
            .expect("frame");
        }
        w.finish().expect("finish");
    }

    #[test]
    fn tum_written_then_read() {
        let dir = tempfile::tempdir().expect("tempdir");
        write_tum_fixture(dir.path());
        let seq = open_dataset(dir.path(), &DatasetOptions::default()).expect("opens");
        assert_eq!(seq.layout, DatasetLayout::Tum);
        assert_eq!(seq.len(), 3);
        assert_eq!(seq.depth_units_per_m, 50_000.0);
        assert_eq!(seq.camera, camera());
        let f = seq.load(2).expect("loads");
        let d = f.depth_m.expect("depth");
        assert!((d.get(3, 3) - 0.052).abs() < 1e-5);
        assert_eq!(f.right.expect("right").get(0, 0), [1, 2, 3]);
        let gt = f.world_from_camera_gt.expect("gt");
        assert!((gt.translation.vector.x - 0.002).abs() < 1e-6);
        assert!(matches!(seq.load(3), Err(IoError::FrameIndex { .. })));
    }

    #[test]
    fn tum_without_associations_matches_by_time() {
        let dir = tempfile::tempdir().expect("tempdir");
        write_tum_fixture(dir.path());
        std::fs::remove_file(dir.path().join("associations.txt")).expect("rm");
        let seq = open_dataset(
            dir.path(),
            &DatasetOptions {
                depth_units_per_m: Some(50_000.0),
            },
        )
        .expect("opens");
        assert!(seq.frames.iter().all(|f| f.depth_path.is_some()));
    }

    #[test]
    fn bad_datasets_name_the_problem() {
        let dir = tempfile::tempdir().expect("tempdir");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("empty folder"), "{err}");
        let err = open_dataset(&dir.path().join("nope"), &DatasetOptions::default()).unwrap_err();
        assert!(matches!(err, IoError::Missing { .. }));

        write_tum_fixture(dir.path());
        // A malformed list line.
        std::fs::write(dir.path().join("rgb.txt"), "0.0 rgb/000000.png\n0.1\n").expect("write");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("rgb.txt:2"), "{err}");
        // A listed file that is missing.
        std::fs::write(dir.path().join("rgb.txt"), "0.0 rgb/missing.png\n").expect("write");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.png"), "{err}");
        write_tum_fixture(dir.path());
        // No intrinsics.
        std::fs::remove_file(dir.path().join("intrinsics.txt")).expect("rm");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("intrinsics.txt") && err.contains("missing"),
            "{err}"
        );
        // Intrinsics whose principal point is outside the images.
        std::fs::write(
            dir.path().join("intrinsics.txt"),
            "20 0 700\n0 20 5\n0 0 1\n",
        )
        .expect("write");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("outside the 16x12"), "{err}");
        std::fs::write(dir.path().join("intrinsics.txt"), "20 0 7\n0 20 5\n").expect("write");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("intrinsics.txt"), "{err}");
        // A frame of the wrong size, and a depth PNG that is colour.
        write_tum_fixture(dir.path());
        write_rgb_png(
            &dir.path().join("rgb/000001.png"),
            &Image::new(8, 8, [0, 0, 0]),
        )
        .expect("w");
        write_rgb_png(
            &dir.path().join("depth/000002.png"),
            &Image::new(16, 12, [0, 0, 0]),
        )
        .expect("w");
        let seq = open_dataset(dir.path(), &DatasetOptions::default()).expect("opens");
        let err = seq.load(1).unwrap_err().to_string();
        assert!(
            err.contains("000001.png") && err.contains("expected 16x12"),
            "{err}"
        );
        let err = seq.load(2).unwrap_err().to_string();
        assert!(
            err.contains("depth/000002.png") && err.contains("16-bit"),
            "{err}"
        );
        // A malformed ground-truth line.
        std::fs::write(dir.path().join("groundtruth.txt"), "0 0 0\n").expect("write");
        let err = open_dataset(dir.path(), &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("groundtruth.txt:1"), "{err}");
    }

    #[test]
    fn numbered_layouts() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        for d in ["image01", "image02", "depth01"] {
            std::fs::create_dir(root.join(d)).expect("mkdir");
        }
        std::fs::write(root.join("intrinsics.txt"), "20 0 7.5\n0 20 5.5\n0 0 1\n").expect("w");
        for i in [10u32, 2, 1] {
            let name = format!("{i:010}.png");
            write_rgb_png(
                &root.join("image01").join(&name),
                &Image::new(16, 12, [5, 5, 5]),
            )
            .expect("w");
            write_rgb_png(
                &root.join("image02").join(&name),
                &Image::new(16, 12, [6, 6, 6]),
            )
            .expect("w");
            if i != 2 {
                write_depth_png(
                    &root.join("depth01").join(&name),
                    &Image::new(16, 12, 0.08),
                    1000.0,
                )
                .expect("w");
            }
        }
        let seq = open_dataset(root, &DatasetOptions::default()).expect("opens");
        assert_eq!(seq.layout, DatasetLayout::Hamlyn);
        // Sorted by integer name: 1, 2, 10.
        assert!(seq.frames[2].color_path.ends_with("0000000010.png"));
        assert!((seq.frames[2].timestamp_s - 10.0 / NOMINAL_FPS).abs() < 1e-12);
        assert!(seq.frames[1].depth_path.is_none());
        let f = seq.load(0).expect("loads");
        assert!((f.depth_m.expect("depth").get(0, 0) - 0.08).abs() < 1e-6);
        assert!(f.right.is_some());
        // A non-numeric file name is refused with its name.
        write_rgb_png(
            &root.join("image01").join("left.png"),
            &Image::new(16, 12, [5, 5, 5]),
        )
        .expect("w");
        let err = open_dataset(root, &DatasetOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("left.png") && err.contains("integers"),
            "{err}"
        );
    }
}
