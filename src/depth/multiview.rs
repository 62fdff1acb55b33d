//! Multi-view photometric refinement of a keyframe's depth (a plane sweep around the
//! network's prior).
//!
//! The network sees one image; the frames around a keyframe see the same tissue from a few
//! millimetres away, and with the tracker's poses their parallax measures depth. For a grid
//! of keyframe pixels, depth hypotheses `z0 (1 + delta)` around the prior `z0` (`delta` in
//! `[-range_rel, range_rel]`) are scored by the zero-mean normalised cross-correlation of the
//! keyframe's patch with the patch at the projected position in each view (fronto-parallel
//! patches: at a few millimetres of baseline the patch's own distortion is a fraction of a
//! pixel). ZNCC, not intensity differences, because the light moves with the scope and the
//! brightness of the tissue changes between views. A pixel is *measured* when:
//! - at least `min_views` views see the whole patch at every hypothesis,
//! - the sweep moves the patch by at least `min_sweep_px` in some view (no parallax, no
//!   information: a still camera refines nothing),
//! - the best hypothesis is not at the edge of the range, and its correlation beats
//!   `min_zncc` and is clearly better than the sweep's average (`min_contrast`).
//!
//! The best hypothesis is refined by a parabola through its neighbours. Only the *ratio*
//! `z / z0` is kept, and it is smoothed with a median over `smooth_radius_cells` grid cells
//! (measured cells only); where a cell has too few measured neighbours the prior stays. The
//! refined depth is `z0` times the bilinearly interpolated ratio field: the network's fine
//! structure is kept and the photometric evidence corrects its low-frequency shape.
//!
//! Pure computation; the poses come from the tracker and the images from the caller.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use crate::geometry::{PinholeCamera, Pose};
use crate::image::sample_bilinear_in;
use crate::image::{DepthImage, GreyImage, Mask};

/// Settings of [`refine_multiview`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MultiViewSettings {
    /// Grid spacing of the measured pixels, pixels.
    pub grid_px: u32,
    /// Patch half-size, pixels (the patch is `2 r + 1` square, sampled every `patch_step_px`).
    pub patch_radius_px: u32,
    /// Spacing of the patch samples, pixels.
    pub patch_step_px: u32,
    /// Hypotheses per pixel (odd: the prior is one of them).
    pub hypotheses: usize,
    /// Relative half-range of the sweep around the prior.
    pub range_rel: f64,
    /// Views that must see the patch.
    pub min_views: usize,
    /// Smallest patch displacement over the sweep in the best view, pixels.
    pub min_sweep_px: f64,
    /// Smallest mean ZNCC of the best hypothesis.
    pub min_zncc: f64,
    /// The best mean ZNCC must beat the sweep's average by this much.
    pub min_contrast: f64,
    /// Keyframe patches with a grey-level standard deviation below this carry no texture.
    pub min_patch_std: f64,
    /// Radius of the median over the ratio field, grid cells.
    pub smooth_radius_cells: u32,
    /// Measured cells needed inside that radius for a cell to move.
    pub min_support: usize,
}

impl Default for MultiViewSettings {
    fn default() -> Self {
        Self {
            grid_px: 4,
            patch_radius_px: 4,
            patch_step_px: 2,
            hypotheses: 41,
            range_rel: 0.2,
            min_views: 1,
            min_sweep_px: 3.0,
            min_zncc: 0.6,
            min_contrast: 0.15,
            min_patch_std: 2.0,
            smooth_radius_cells: 4,
            min_support: 8,
        }
    }
}

impl MultiViewSettings {
    /// Checks every field; the message names it.
    pub fn validate(&self) -> Result<(), String> {
        if self.grid_px == 0 || self.patch_step_px == 0 {
            return Err("grid_px and patch_step_px must be at least 1".into());
        }
        if self.hypotheses < 3 || self.hypotheses.is_multiple_of(2) {
            return Err(format!(
                "hypotheses = {}: expected an odd number of at least 3",
                self.hypotheses
            ));
        }
        if !(self.range_rel.is_finite() && self.range_rel > 0.0 && self.range_rel < 0.9) {
            return Err(format!("range_rel = {}: expected (0, 0.9)", self.range_rel));
        }
        if self.min_views == 0 {
            return Err("min_views must be at least 1".into());
        }
        for (name, v) in [
            ("min_sweep_px", self.min_sweep_px),
            ("min_zncc", self.min_zncc),
            ("min_contrast", self.min_contrast),
            ("min_patch_std", self.min_patch_std),
        ] {
            if !v.is_finite() {
                return Err(format!("{name} = {v}: expected a finite number"));
            }
        }
        Ok(())
    }
}

/// Another view of the keyframe's tissue.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// Its grey image (same camera as the keyframe).
    pub grey: &'a GreyImage,
    /// The pose taking keyframe coordinates to this view's.
    pub view_from_keyframe: Pose,
}

/// What a refinement did.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct MultiViewStats {
    /// Grid cells with a prior depth.
    pub cells: usize,
    /// Cells with a confident photometric measurement.
    pub measured: usize,
    /// Cells whose ratio was moved (enough measured support).
    pub moved: usize,
    /// Median `|ratio - 1|` over moved cells.
    pub median_change_rel: f64,
}

/// Refines `prior_depth_m` of the keyframe with image `grey` from the other views; pixels
/// marked in `ignore` (the black border and specular highlights, as `image::border` marks
/// them) are not measured. Returns the refined depth (NaN where the prior is NaN).
pub fn refine_multiview(
    camera: &PinholeCamera,
    grey: &GreyImage,
    ignore: Option<&Mask>,
    prior_depth_m: &DepthImage,
    views: &[View<'_>],
    settings: &MultiViewSettings,
) -> (DepthImage, MultiViewStats) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let grid = settings.grid_px.max(1) as usize;
    let (gw, gh) = (w.div_ceil(grid), h.div_ceil(grid));
    let sizes_ok = grey.size() == (camera.width, camera.height)
        && prior_depth_m.size() == grey.size()
        && ignore.is_none_or(|m| m.size() == grey.size())
        && views.iter().all(|v| v.grey.size() == grey.size());
    if !sizes_ok || views.len() < settings.min_views {
        return (prior_depth_m.clone(), MultiViewStats::default());
    }
    let offsets = patch_offsets(settings);
    let n_hyp = settings.hypotheses;
    let deltas: Vec<f64> = (0..n_hyp)
        .map(|k| settings.range_rel * (2.0 * k as f64 / (n_hyp - 1) as f64 - 1.0))
        .collect();
    // Per grid cell: Some(ratio) where measured; None where not; and whether a prior exists.
    let cells: Vec<(bool, Option<f64>)> = (0..gh * gw)
        .into_par_iter()
        .map(|c| {
            let (x, y) = ((c % gw) * grid, (c / gw) * grid);
            let z0 = prior_depth_m.get(x as u32, y as u32) as f64;
            if !(z0.is_finite() && z0 > 0.0) {
                return (false, None);
            }
            if ignore.is_some_and(|m| m.get(x as u32, y as u32)) {
                return (true, None);
            }
            (
                true,
                measure(camera, grey, views, &offsets, &deltas, x, y, z0, settings),
            )
        })
        .collect();
    let mut stats = MultiViewStats {
        cells: cells.iter().filter(|c| c.0).count(),
        measured: cells.iter().filter(|c| c.1.is_some()).count(),
        ..Default::default()
    };
    // Median of the measured ratios around each cell.
    let r = settings.smooth_radius_cells as isize;
    let smoothed: Vec<f32> = (0..gh * gw)
        .into_par_iter()
        .map(|c| {
            let (cx, cy) = ((c % gw) as isize, (c / gw) as isize);
            let mut near: Vec<f64> = Vec::new();
            for dy in -r..=r {
                for dx in -r..=r {
                    let (x, y) = (cx + dx, cy + dy);
                    if x < 0 || y < 0 || x >= gw as isize || y >= gh as isize {
                        continue;
                    }
                    if let Some(ratio) = cells[y as usize * gw + x as usize].1 {
                        near.push(ratio);
                    }
                }
            }
            if near.len() < settings.min_support {
                return 1.0;
            }
            let mid = near.len() / 2;
            let (_, m, _) = near.select_nth_unstable_by(mid, f64::total_cmp);
            *m as f32
        })
        .collect();
    let mut changes: Vec<f64> = smoothed
        .iter()
        .zip(&cells)
        .filter(|(s, c)| c.0 && **s != 1.0)
        .map(|(s, _)| (*s as f64 - 1.0).abs())
        .collect();
    stats.moved = changes.len();
    if !changes.is_empty() {
        let mid = changes.len() / 2;
        let (_, m, _) = changes.select_nth_unstable_by(mid, f64::total_cmp);
        stats.median_change_rel = *m;
    }
    // Bilinear ratio field over the grid (cell centres at multiples of `grid`).
    let mut out = prior_depth_m.clone();
    let inv = 1.0 / grid as f32;
    for y in 0..h {
        for x in 0..w {
            let z = prior_depth_m.get(x as u32, y as u32);
            if !z.is_finite() {
                continue;
            }
            let gx = (x as f32 * inv).min((gw - 1) as f32);
            let gy = (y as f32 * inv).min((gh - 1) as f32);
            let ratio = if gw >= 2 && gh >= 2 {
                sample_bilinear_in(&smoothed, gw, gh, gx, gy).unwrap_or(1.0)
            } else {
                smoothed[0]
            };
            out.set(x as u32, y as u32, z * ratio);
        }
    }
    (out, stats)
}

fn patch_offsets(settings: &MultiViewSettings) -> Vec<(f64, f64)> {
    let r = settings.patch_radius_px as i64;
    let step = settings.patch_step_px.max(1) as usize;
    let mut v = Vec::new();
    for dy in (-r..=r).step_by(step) {
        for dx in (-r..=r).step_by(step) {
            v.push((dx as f64, dy as f64));
        }
    }
    v
}

/// The photometric ratio `z* / z0` at keyframe pixel `(x, y)`, or `None` when not confident.
#[allow(clippy::too_many_arguments)]
fn measure(
    camera: &PinholeCamera,
    grey: &GreyImage,
    views: &[View<'_>],
    offsets: &[(f64, f64)],
    deltas: &[f64],
    x: usize,
    y: usize,
    z0: f64,
    settings: &MultiViewSettings,
) -> Option<f64> {
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    // The keyframe's patch, zero mean and unit norm.
    let mut reference = Vec::with_capacity(offsets.len());
    for &(dx, dy) in offsets {
        reference.push(sample_bilinear_in(
            grey.data(),
            w,
            h,
            (x as f64 + dx) as f32,
            (y as f64 + dy) as f32,
        )? as f64);
    }
    let std = normalise(&mut reference)?;
    if std < settings.min_patch_std {
        return None;
    }
    let ray = camera.unproject(x as f64, y as f64, 1.0);
    let mut score = vec![0.0f64; deltas.len()];
    let mut used = 0usize;
    let mut best_sweep = 0.0f64;
    let mut patch = vec![0.0f64; offsets.len()];
    'views: for view in views {
        let data = view.grey.data();
        let mut view_score = vec![0.0f64; deltas.len()];
        let mut first: Option<(f64, f64)> = None;
        let mut last = (0.0, 0.0);
        for (k, delta) in deltas.iter().enumerate() {
            let p = view.view_from_keyframe * Point3::from(ray * (z0 * (1.0 + delta)));
            let Some(uv) = camera.project(&Vector3::new(p.x, p.y, p.z)) else {
                continue 'views;
            };
            first.get_or_insert((uv.x, uv.y));
            last = (uv.x, uv.y);
            for (value, &(dx, dy)) in patch.iter_mut().zip(offsets) {
                match sample_bilinear_in(data, w, h, (uv.x + dx) as f32, (uv.y + dy) as f32) {
                    Some(v) => *value = v as f64,
                    None => continue 'views,
                }
            }
            let Some(_) = normalise(&mut patch) else {
                continue 'views;
            };
            view_score[k] = reference.iter().zip(&patch).map(|(a, b)| a * b).sum();
        }
        let Some(first) = first else { continue };
        let sweep = ((last.0 - first.0).powi(2) + (last.1 - first.1).powi(2)).sqrt();
        best_sweep = best_sweep.max(sweep);
        for (s, v) in score.iter_mut().zip(&view_score) {
            *s += v;
        }
        used += 1;
    }
    if used < settings.min_views || best_sweep < settings.min_sweep_px {
        return None;
    }
    for s in &mut score {
        *s /= used as f64;
    }
    let (best, &best_score) = score.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    let mean = score.iter().sum::<f64>() / score.len() as f64;
    if best == 0
        || best + 1 == score.len()
        || best_score < settings.min_zncc
        || best_score - mean < settings.min_contrast
    {
        return None;
    }
    // Parabola through the best and its neighbours.
    let (a, b, c) = (score[best - 1], best_score, score[best + 1]);
    let denom = a - 2.0 * b + c;
    let offset = if denom < 0.0 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let step = deltas[1] - deltas[0];
    Some(1.0 + deltas[best] + offset * step)
}

/// Subtracts the mean and divides by the norm; returns the standard deviation, `None` for a
/// flat patch.
fn normalise(v: &mut [f64]) -> Option<f64> {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let mut norm = 0.0;
    for x in v.iter_mut() {
        *x -= mean;
        norm += *x * *x;
    }
    if norm <= 1e-12 {
        return None;
    }
    let norm = norm.sqrt();
    for x in v.iter_mut() {
        *x /= norm;
    }
    Some(norm / n.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: u32 = 160;
    const H: u32 = 120;
    const Z_M: f64 = 0.06;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(150.0, 150.0, 79.5, 59.5, W, H).expect("valid camera")
    }

    /// Texture on the wall `z = Z_M` of the keyframe, at wall coordinates (metres).
    fn texture(x: f64, y: f64) -> f32 {
        let a = (x * 900.0).sin() * (y * 700.0).cos();
        let b = ((x + 2.0 * y) * 2300.0).sin();
        (128.0 + 60.0 * a + 40.0 * b) as f32
    }

    /// The image of the wall seen from `view_from_keyframe`.
    fn render(cam: &PinholeCamera, view_from_keyframe: &Pose) -> GreyImage {
        let keyframe_from_view = view_from_keyframe.inverse();
        let mut img = GreyImage::new(W, H, 0.0);
        for v in 0..H {
            for u in 0..W {
                let dir = keyframe_from_view.rotation * cam.unproject(u as f64, v as f64, 1.0);
                let origin = keyframe_from_view.translation.vector;
                let t = (Z_M - origin.z) / dir.z;
                let p = origin + dir * t;
                img.set(u, v, texture(p.x, p.y));
            }
        }
        img
    }

    #[test]
    fn corrects_a_wrong_prior_on_a_textured_wall() {
        let cam = camera();
        let grey = render(&cam, &Pose::identity());
        // A prior 10 % too far on the left half and 6 % too close on the right.
        let mut prior = DepthImage::new(W, H, Z_M as f32);
        for v in 0..H {
            for u in 0..W {
                let f = if u < W / 2 { 1.10 } else { 0.94 };
                prior.set(u, v, (Z_M * f) as f32);
            }
        }
        let poses = [
            Pose::translation(0.004, 0.0, 0.0),
            Pose::translation(-0.003, 0.002, 0.0),
        ];
        let images: Vec<GreyImage> = poses.iter().map(|p| render(&cam, p)).collect();
        let views: Vec<View<'_>> = images
            .iter()
            .zip(&poses)
            .map(|(g, p)| View {
                grey: g,
                view_from_keyframe: *p,
            })
            .collect();
        let settings = MultiViewSettings::default();
        let (refined, stats) = refine_multiview(&cam, &grey, None, &prior, &views, &settings);
        assert!(stats.measured > stats.cells / 2, "{stats:?}");
        let error = |d: &DepthImage| {
            // Away from the step between the halves, which the smoothing blurs.
            let mut e = Vec::new();
            for v in 10..H - 10 {
                for u in (10..W / 2 - 20).chain(W / 2 + 20..W - 10) {
                    e.push(((d.get(u, v) as f64 - Z_M) / Z_M).abs());
                }
            }
            e.sort_by(f64::total_cmp);
            e[e.len() / 2]
        };
        let (before, after) = (error(&prior), error(&refined));
        assert!(
            after < 0.01 && after < before / 5.0,
            "median abs_rel {before} -> {after}"
        );
    }

    #[test]
    fn a_still_camera_changes_nothing() {
        let cam = camera();
        let grey = render(&cam, &Pose::identity());
        let prior = DepthImage::new(W, H, (Z_M * 1.1) as f32);
        let views = [View {
            grey: &grey,
            view_from_keyframe: Pose::identity(),
        }];
        let (refined, stats) = refine_multiview(
            &cam,
            &grey,
            None,
            &prior,
            &views,
            &MultiViewSettings::default(),
        );
        assert_eq!(stats.measured, 0);
        assert_eq!(refined.data(), prior.data());
    }
}
