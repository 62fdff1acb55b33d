//! Layer 1 of the tracker: the image pyramids and the keyframe's precomputed points.
//!
//! The current frame is pyramided with OpenCV's `pyrDown` ([`crate::image::pyr_down`]); level
//! `l` has the camera [`PinholeCamera::at_pyramid_level`]`(l)`. Each level stores intensity and
//! its central-difference gradient interleaved (`[I, dI/dx, dI/dy]`), so one bilinear lookup
//! fetches all three. The keyframe keeps, per level, the points it will warp: the 3D point
//! `X_kf = Z K^-1 [u v 1]^T` of every selected pixel with finite depth, and its grey level.
//! Pixels are selected by gradient magnitude on a regular grid (one per cell, the strongest, as
//! DSO's point selection, Engel et al., PAMI 2018, section 3.2), so the cost of an iteration is
//! bounded whatever the resolution. All buffers are owned and reused: building a pyramid or a
//! keyframe allocates only when the image size grows.

use crate::geometry::PinholeCamera;
use crate::image::{
    BlackBorderParams, DepthImage, GreyImage, Image, Mask, Rgb8Image, add_specular_mask,
    black_border_mask, gradient_x, gradient_y, grey_from_rgb, pyr_down, pyr_down_depth,
    pyr_down_size,
};

use super::TrackingError;
use super::config::TrackerConfig;

/// Depth pyramids average only samples within this relative step of the centre sample.
const DEPTH_PYRAMID_MAX_STEP: f32 = 0.05;

/// One level of an image pyramid.
#[derive(Debug, Clone)]
pub struct PyramidLevel {
    /// The camera of this level.
    pub camera: PinholeCamera,
    /// Grey levels (0-255).
    pub grey: GreyImage,
    /// `[I, dI/dx, dI/dy]` per pixel, row-major, for one-lookup bilinear sampling.
    pub packed: Vec<[f32; 3]>,
    /// Depth in metres (NaN invalid), filled only when depth is pyramided.
    pub depth_m: DepthImage,
    /// `[Z, dZ/dx, dZ/dy]` per pixel, filled only when depth is pyramided.
    pub packed_depth: Vec<[f32; 3]>,
    grad_x: GreyImage,
    grad_y: GreyImage,
}

impl PyramidLevel {
    fn empty() -> Self {
        Self {
            camera: PinholeCamera {
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
                width: 0,
                height: 0,
            },
            grey: Image::new(0, 0, 0.0),
            packed: Vec::new(),
            depth_m: Image::new(0, 0, f32::NAN),
            packed_depth: Vec::new(),
            grad_x: Image::new(0, 0, 0.0),
            grad_y: Image::new(0, 0, 0.0),
        }
    }

    /// Width and height in pixels.
    pub fn size(&self) -> (usize, usize) {
        (self.grey.width() as usize, self.grey.height() as usize)
    }
}

/// The image pyramid of one frame, with owned buffers reused from frame to frame.
#[derive(Debug, Clone)]
pub struct FramePyramid {
    levels: Vec<PyramidLevel>,
    has_depth: bool,
}

impl Default for FramePyramid {
    fn default() -> Self {
        Self::new()
    }
}

impl FramePyramid {
    /// An empty pyramid; [`FramePyramid::build`] sizes it.
    pub fn new() -> Self {
        Self {
            levels: Vec::new(),
            has_depth: false,
        }
    }

    /// The levels, 0 = full resolution.
    pub fn levels(&self) -> &[PyramidLevel] {
        &self.levels
    }

    /// Whether the depth pyramid was built.
    pub fn has_depth(&self) -> bool {
        self.has_depth
    }

    /// Builds `levels` levels of grey, gradients and (when `depth_m` is given) depth.
    pub fn build(
        &mut self,
        camera: &PinholeCamera,
        color: &Rgb8Image,
        depth_m: Option<&DepthImage>,
        levels: u32,
    ) -> Result<(), TrackingError> {
        let (w, h) = (camera.width, camera.height);
        if color.size() != (w, h) {
            return Err(TrackingError::SizeMismatch {
                what: "colour image",
                expected_width: w,
                expected_height: h,
                got_width: color.width(),
                got_height: color.height(),
            });
        }
        if let Some(d) = depth_m
            && d.size() != (w, h)
        {
            return Err(TrackingError::SizeMismatch {
                what: "depth image",
                expected_width: w,
                expected_height: h,
                got_width: d.width(),
                got_height: d.height(),
            });
        }
        let n = levels.max(1) as usize;
        self.levels.resize_with(n, PyramidLevel::empty);
        let (mut lw, mut lh) = (w, h);
        for l in 0..n {
            if l > 0 {
                (lw, lh) = pyr_down_size(lw, lh);
            }
            let level = &mut self.levels[l];
            level.camera = camera.at_pyramid_level(l as u32);
            level.grey.reset(lw, lh, 0.0);
            level.grad_x.reset(lw, lh, 0.0);
            level.grad_y.reset(lw, lh, 0.0);
        }
        grey_from_rgb(color, &mut self.levels[0].grey)?;
        for l in 1..n {
            let (done, rest) = self.levels.split_at_mut(l);
            pyr_down(&done[l - 1].grey, &mut rest[0].grey)?;
        }
        for level in &mut self.levels {
            gradient_x(&level.grey, &mut level.grad_x)?;
            gradient_y(&level.grey, &mut level.grad_y)?;
            pack(&level.grey, &level.grad_x, &level.grad_y, &mut level.packed);
        }
        self.has_depth = false;
        if let Some(depth) = depth_m {
            self.add_depth(depth)?;
        }
        Ok(())
    }

    /// Adds the depth pyramid to a pyramid already built from a colour image of the same size.
    pub fn add_depth(&mut self, depth: &DepthImage) -> Result<(), TrackingError> {
        let Some((w, h)) = self.levels.first().map(|l| l.grey.size()) else {
            return Err(TrackingError::SizeMismatch {
                what: "depth image (pyramid not built)",
                expected_width: 0,
                expected_height: 0,
                got_width: depth.width(),
                got_height: depth.height(),
            });
        };
        if depth.size() != (w, h) {
            return Err(TrackingError::SizeMismatch {
                what: "depth image",
                expected_width: w,
                expected_height: h,
                got_width: depth.width(),
                got_height: depth.height(),
            });
        }
        let n = self.levels.len();
        {
            self.levels[0].depth_m.reset(w, h, f32::NAN);
            self.levels[0]
                .depth_m
                .data_mut()
                .copy_from_slice(depth.data());
            for l in 1..n {
                let (lw, lh) = self.levels[l].grey.size();
                self.levels[l].depth_m.reset(lw, lh, f32::NAN);
                let (done, rest) = self.levels.split_at_mut(l);
                pyr_down_depth(
                    &done[l - 1].depth_m,
                    &mut rest[0].depth_m,
                    DEPTH_PYRAMID_MAX_STEP,
                )?;
            }
            for level in &mut self.levels {
                // Sanitise: non-positive depth is invalid too.
                for d in level.depth_m.data_mut() {
                    if d.is_nan() || *d <= 0.0 {
                        *d = f32::NAN;
                    }
                }
                gradient_x(&level.depth_m, &mut level.grad_x)?;
                gradient_y(&level.depth_m, &mut level.grad_y)?;
                pack(
                    &level.depth_m,
                    &level.grad_x,
                    &level.grad_y,
                    &mut level.packed_depth,
                );
            }
        }
        self.has_depth = true;
        Ok(())
    }
}

fn pack(value: &GreyImage, gx: &GreyImage, gy: &GreyImage, out: &mut Vec<[f32; 3]>) {
    out.clear();
    out.extend(
        value
            .data()
            .iter()
            .zip(gx.data())
            .zip(gy.data())
            .map(|((&v, &x), &y)| [v, x, y]),
    );
}

/// A keyframe pixel ready to be warped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyPoint {
    /// `X_kf`: the back-projected point in the keyframe's camera frame, metres.
    pub point_in_keyframe: [f32; 3],
    /// Its grey level in the keyframe (0-255).
    pub intensity: f32,
    /// Its pixel coordinates in level-0 pixels of the keyframe.
    pub uv_level0: [f32; 2],
}

/// The reference frame of the tracker with its selected points per level.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Frame index in the sequence.
    pub frame_index: usize,
    /// Timestamp, seconds.
    pub timestamp_s: f64,
    /// Its pose in the world.
    pub world_from_keyframe: crate::geometry::Pose,
    /// Points per level (`points[l]` are warped at current level `l`, or all levels use
    /// `points[0]` when the config keeps the keyframe at full resolution).
    pub points: Vec<Vec<KeyPoint>>,
    /// The pyramid of the keyframe (grey, gradients, depth), kept for the GT-free evaluation
    /// and for reuse of its buffers.
    pub pyramid: FramePyramid,
    /// Level-0 points that lie inside the image margin in the keyframe itself: the
    /// denominator of the overlap and inlier ratios (points in the margin band cannot be
    /// residuals even without motion).
    pub reference_points: usize,
    border: Mask,
    selection: Vec<(f32, u32)>,
}

impl Default for Keyframe {
    fn default() -> Self {
        Self {
            frame_index: 0,
            timestamp_s: 0.0,
            world_from_keyframe: crate::geometry::Pose::identity(),
            points: Vec::new(),
            pyramid: FramePyramid::new(),
            reference_points: 0,
            border: Image::new(0, 0, false),
            selection: Vec::new(),
        }
    }
}

impl Keyframe {
    /// Selects the keyframe points from `pyramid` (which must hold depth). `color` is used
    /// for the black-border mask. Returns the number of points at level 0.
    pub fn select_points(
        &mut self,
        config: &TrackerConfig,
        color: &Rgb8Image,
    ) -> Result<usize, TrackingError> {
        if !self.pyramid.has_depth() {
            return Err(TrackingError::KeyframeWithoutDepth {
                frame_index: self.frame_index,
            });
        }
        if config.mask_black_border {
            black_border_mask(color, &BlackBorderParams::default(), &mut self.border);
        } else {
            self.border.reset(color.width(), color.height(), false);
        }
        if config.specular_level <= 255 {
            add_specular_mask(
                color,
                config.specular_level as u8,
                config.specular_dilate_px,
                &mut self.border,
            );
        }
        let n_point_levels = if config.keyframe_full_resolution {
            1
        } else {
            self.pyramid.levels().len()
        };
        self.points.resize_with(n_point_levels, Vec::new);
        for l in 0..n_point_levels {
            let settings = config.level(l as u32);
            let level = &self.pyramid.levels[l];
            let mut points = std::mem::take(&mut self.points[l]);
            select_level(
                level,
                l as u32,
                &self.border,
                config,
                settings.max_points,
                &mut self.selection,
                &mut points,
            );
            self.points[l] = points;
        }
        let (w, h) = (color.width() as f32, color.height() as f32);
        let m = config.margin_px as f32;
        self.reference_points = self.points.first().map_or(0, |pts| {
            pts.iter()
                .filter(|p| {
                    let [u, v] = p.uv_level0;
                    u >= m && v >= m && u <= w - 1.0 - m && v <= h - 1.0 - m
                })
                .count()
        });
        Ok(self.points.first().map_or(0, Vec::len))
    }
}

fn select_level(
    level: &PyramidLevel,
    l: u32,
    border: &Mask,
    config: &TrackerConfig,
    max_points: usize,
    candidates: &mut Vec<(f32, u32)>,
    out: &mut Vec<KeyPoint>,
) {
    out.clear();
    let (w, h) = level.size();
    if w == 0 || h == 0 {
        return;
    }
    let bw = border.width() as usize;
    let scale = (1u32 << l) as f32;
    let cam = &level.camera;
    // Candidate = (gradient magnitude^2, pixel index) of a usable pixel.
    let usable = |x: usize, y: usize| -> Option<f32> {
        let i = y * w + x;
        let d = level.depth_m.data()[i];
        let [v, gx, gy] = level.packed[i];
        if !(d.is_finite() && d > 0.0)
            || v <= config.min_keyframe_intensity
            || v >= config.max_keyframe_intensity
        {
            return None;
        }
        let (bx, by) = ((x << l).min(bw.saturating_sub(1)), y << l);
        if by < border.height() as usize && border.data()[by * bw + bx] {
            return None;
        }
        let g2 = gx * gx + gy * gy;
        (g2 >= config.min_gradient * config.min_gradient).then_some(g2)
    };
    candidates.clear();
    if max_points == 0 || max_points >= w * h {
        for y in 0..h {
            for x in 0..w {
                if let Some(g2) = usable(x, y) {
                    candidates.push((g2, (y * w + x) as u32));
                }
            }
        }
    } else {
        let cell = ((w * h) as f64 / max_points as f64).sqrt().ceil().max(1.0) as usize;
        for cy in (0..h).step_by(cell) {
            for cx in (0..w).step_by(cell) {
                let mut best: Option<(f32, u32)> = None;
                for y in cy..(cy + cell).min(h) {
                    for x in cx..(cx + cell).min(w) {
                        if let Some(g2) = usable(x, y)
                            && best.is_none_or(|(b, _)| g2 > b)
                        {
                            best = Some((g2, (y * w + x) as u32));
                        }
                    }
                }
                if let Some(b) = best {
                    candidates.push(b);
                }
            }
        }
        if candidates.len() > max_points {
            // Keep the strongest; the order of the survivors does not matter.
            candidates.select_nth_unstable_by(max_points, |a, b| b.0.total_cmp(&a.0));
            candidates.truncate(max_points);
            candidates.sort_unstable_by_key(|c| c.1);
        }
    }
    out.extend(candidates.iter().map(|&(_, i)| {
        let (x, y) = ((i as usize % w) as f64, (i as usize / w) as f64);
        let z = level.depth_m.data()[i as usize] as f64;
        let p = cam.unproject(x, y, z);
        KeyPoint {
            point_in_keyframe: [p.x as f32, p.y as f32, p.z as f32],
            intensity: level.packed[i as usize][0],
            uv_level0: [x as f32 * scale, y as f32 * scale],
        }
    }));
}
