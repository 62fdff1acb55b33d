//! Ground-truth-free tracking accuracy on real video: **multi-gap depth consistency**.
//!
//! For a pair of frames `(i, i + k)` with depth (stereo depth on Hamlyn, any TUM dataset's
//! sensor depth), frame `i`'s depth is moved by the estimated relative pose
//! `T_(i+k)<-i = (world_from_camera_(i+k))^-1 world_from_camera_i` into frame `i + k`; the
//! pair's figure is the median `|z_moved - z_(i+k)|` over the pixels valid in both (nearest
//! pixel, depth in `(min, max)`). Pairs start every `every` frames; each gap `k` is summarised
//! by the median (and mean and p90) of its pairs' medians. A tracker that drifts shows it as a
//! figure that grows with `k`; the still camera (identity relative poses) is the reference for
//! "no motion explained", and depth noise sets the floor at small `k`.
//!
//! Pure computation: the caller loads the depth maps (see `edam eval consistency`).

use crate::geometry::{PinholeCamera, Pose};
use crate::image::DepthImage;

use super::trajectory::TrajectoryError;
use super::{median_in_place, median_sorted};

/// One pair of frames to compare.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct FramePair {
    /// Index of the frame whose depth is moved.
    pub source: usize,
    /// Index of the frame it is compared with (`source + gap`).
    pub target: usize,
    /// The gap, frames.
    pub gap: usize,
}

/// The pairs `(i, i + k)` for every gap `k` with `i = first, first + every, ...` and
/// `i + k <= last` (inclusive), gaps in the given order.
pub fn plan_pairs(first: usize, last: usize, gaps: &[usize], every: usize) -> Vec<FramePair> {
    let every = every.max(1);
    let mut pairs = Vec::new();
    for &gap in gaps {
        if gap == 0 {
            continue;
        }
        let mut i = first;
        while i + gap <= last {
            pairs.push(FramePair {
                source: i,
                target: i + gap,
                gap,
            });
            i += every;
        }
    }
    pairs
}

/// Settings of one pair's comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairOptions {
    /// Every `stride`-th pixel of the source in x and y.
    pub stride: u32,
    /// Depth at or below this is invalid, metres.
    pub min_depth_m: f64,
    /// Depth at or above this is invalid, metres (Hamlyn: 0.3, EDaM's saturation).
    pub max_depth_m: f64,
    /// Fewer compared pixels than this: the pair does not count (no overlap).
    pub min_compared: usize,
}

impl Default for PairOptions {
    fn default() -> Self {
        Self {
            stride: 2,
            min_depth_m: 0.001,
            max_depth_m: 0.3,
            min_compared: 200,
        }
    }
}

/// One pair's figure.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PairConsistency {
    /// The pair.
    #[serde(flatten)]
    pub pair: FramePair,
    /// Median `|z_moved - z_target|`, metres.
    pub median_abs_m: f64,
    /// Pixels compared.
    pub compared: usize,
    /// Compared over the source's valid pixels.
    pub overlap: f64,
}

/// Compares one pair: `source_depth_m` moved by `target_from_source` into the target.
/// `None` when fewer than `options.min_compared` pixels overlap.
pub fn pair_consistency(
    camera: &PinholeCamera,
    pair: FramePair,
    source_depth_m: &DepthImage,
    target_depth_m: &DepthImage,
    target_from_source: &Pose,
    options: &PairOptions,
) -> Result<Option<PairConsistency>, TrajectoryError> {
    let (pairs, source_valid) = option_pairs(
        camera,
        source_depth_m,
        target_depth_m,
        target_from_source,
        options,
    )?;
    if pairs.len() < options.min_compared.max(1) {
        return Ok(None);
    }
    let mut errors: Vec<f64> = pairs.iter().map(|(moved, t)| (t - moved).abs()).collect();
    let compared = errors.len();
    Ok(Some(PairConsistency {
        pair,
        median_abs_m: median_in_place(&mut errors),
        compared,
        overlap: compared as f64 / source_valid.max(1) as f64,
    }))
}

/// [`warped_depth_pairs`] with the validity and stride of `options` (the step that
/// [`pair_consistency`] and [`depth_scale_ratio`] share).
fn option_pairs(
    camera: &PinholeCamera,
    source_depth_m: &DepthImage,
    target_depth_m: &DepthImage,
    target_from_source: &Pose,
    options: &PairOptions,
) -> Result<(Vec<(f64, f64)>, usize), TrajectoryError> {
    let valid = |z: f64| z.is_finite() && z > options.min_depth_m && z < options.max_depth_m;
    warped_depth_pairs(
        camera,
        ("source depth", source_depth_m),
        ("target depth", target_depth_m),
        target_from_source,
        options.stride,
        valid,
    )
}

/// Moves every `stride`-th valid pixel of `source` by `target_from_source` into the target
/// and returns `|z_target - z_moved|` at the nearest target pixel where that is valid, and
/// the number of valid source pixels. `valid` decides both. The shared kernel of
/// [`pair_consistency`] and `trajectory::depth_warp_error`; each image comes with its name
/// for the size error.
pub(crate) fn warped_depth_differences(
    camera: &PinholeCamera,
    source: (&'static str, &DepthImage),
    target: (&'static str, &DepthImage),
    target_from_source: &Pose,
    stride: u32,
    valid: impl Fn(f64) -> bool,
) -> Result<(Vec<f64>, usize), TrajectoryError> {
    let (pairs, source_valid) =
        warped_depth_pairs(camera, source, target, target_from_source, stride, valid)?;
    Ok((
        pairs
            .into_iter()
            .map(|(moved, t)| (t - moved).abs())
            .collect(),
        source_valid,
    ))
}

/// As `warped_depth_differences`, but returns the pairs `(z_moved, z_target)` themselves.
pub fn warped_depth_pairs(
    camera: &PinholeCamera,
    source: (&'static str, &DepthImage),
    target: (&'static str, &DepthImage),
    target_from_source: &Pose,
    stride: u32,
    valid: impl Fn(f64) -> bool,
) -> Result<(Vec<(f64, f64)>, usize), TrajectoryError> {
    for (what, d) in [source, target] {
        if d.size() != (camera.width, camera.height) {
            return Err(TrajectoryError::SizeMismatch {
                what,
                expected_width: camera.width,
                expected_height: camera.height,
                got_width: d.width(),
                got_height: d.height(),
            });
        }
    }
    let (source, target) = (source.1, target.1);
    let stride = stride.max(1) as usize;
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut pairs = Vec::new();
    let mut source_valid = 0usize;
    for y in (0..camera.height).step_by(stride) {
        for x in (0..camera.width).step_by(stride) {
            let z = source.get(x, y) as f64;
            if !valid(z) {
                continue;
            }
            source_valid += 1;
            let p = target_from_source
                * nalgebra::Point3::from(camera.unproject(x as f64, y as f64, z));
            let Some(uv) = camera.project(&p.coords) else {
                continue;
            };
            let (u, v) = (uv.x.round(), uv.y.round());
            if !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
                continue;
            }
            let zt = target.get(u as u32, v as u32) as f64;
            if valid(zt) {
                pairs.push((p.z, zt));
            }
        }
    }
    Ok((pairs, source_valid))
}

/// The **scale jitter** of a depth sequence between two frames: the median of
/// `z_target / z_moved` over the source's pixels moved into the target by
/// `target_from_source` (1 for depth of a stable scale; 1.05 when the target's depth came out
/// 5 % farther). `None` with fewer than `min_pairs` overlapping pixels.
pub fn depth_scale_ratio(
    camera: &PinholeCamera,
    source_depth_m: &DepthImage,
    target_depth_m: &DepthImage,
    target_from_source: &Pose,
    options: &PairOptions,
) -> Result<Option<f64>, TrajectoryError> {
    let (pairs, _) = option_pairs(
        camera,
        source_depth_m,
        target_depth_m,
        target_from_source,
        options,
    )?;
    if pairs.len() < options.min_compared.max(1) {
        return Ok(None);
    }
    let mut ratios: Vec<f64> = pairs.iter().map(|(moved, t)| t / moved).collect();
    Ok(Some(median_in_place(&mut ratios)))
}

/// The summary of one gap over its pairs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GapConsistency {
    /// The gap `k`, frames.
    pub gap: usize,
    /// Pairs planned.
    pub pairs_planned: usize,
    /// Pairs that counted (both poses known, enough overlap).
    pub pairs: usize,
    /// Median over pairs of the pair medians, metres (the headline figure).
    pub median_m: f64,
    /// Mean over pairs, metres.
    pub mean_m: f64,
    /// 90th percentile over pairs, metres.
    pub p90_m: f64,
}

/// Summarises the pairs of each gap (`planned` is the list from [`plan_pairs`]; `results` the
/// pairs that counted). Gaps with no counted pair have NaN figures.
pub fn summarise(planned: &[FramePair], results: &[PairConsistency]) -> Vec<GapConsistency> {
    let mut gaps: Vec<usize> = Vec::new();
    for p in planned {
        if !gaps.contains(&p.gap) {
            gaps.push(p.gap);
        }
    }
    gaps.iter()
        .map(|&gap| {
            let mut values: Vec<f64> = results
                .iter()
                .filter(|r| r.pair.gap == gap)
                .map(|r| r.median_abs_m)
                .collect();
            let n = values.len();
            let mean = if n > 0 {
                values.iter().sum::<f64>() / n as f64
            } else {
                f64::NAN
            };
            values.sort_by(f64::total_cmp);
            let quantile = |q: f64| {
                if n == 0 {
                    f64::NAN
                } else {
                    values[((n - 1) as f64 * q).round() as usize]
                }
            };
            GapConsistency {
                gap,
                pairs_planned: planned.iter().filter(|p| p.gap == gap).count(),
                pairs: n,
                median_m: if n == 0 {
                    f64::NAN
                } else {
                    median_sorted(&values)
                },
                mean_m: mean,
                p90_m: quantile(0.9),
            }
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera() -> PinholeCamera {
        PinholeCamera::new(200.0, 200.0, 79.5, 59.5, 160, 120).unwrap()
    }

    /// Depth of a tilted plane `z = 0.05 + 0.0002 x` seen from a camera at `pose`.
    fn plane_depth(cam: &PinholeCamera, world_from_camera: &Pose) -> DepthImage {
        let mut d = DepthImage::new(cam.width, cam.height, f32::NAN);
        // Plane n . X = c in the world: z - 0.2 x = 0.05.
        let n_w = Vector3::new(-0.2, 0.0, 1.0);
        let c = 0.05;
        for y in 0..cam.height {
            for x in 0..cam.width {
                let ray_c = cam.unproject(x as f64, y as f64, 1.0);
                let ray_w = world_from_camera.rotation * ray_c;
                let o = world_from_camera.translation.vector;
                let t = (c - n_w.dot(&o)) / n_w.dot(&ray_w);
                d.set(x, y, t as f32);
            }
        }
        d
    }

    fn pose(t: [f64; 3], r: [f64; 3]) -> Pose {
        Pose::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
        )
    }

    #[test]
    fn pairs_cover_each_gap_inside_the_range() {
        let p = plan_pairs(10, 40, &[5, 20], 10);
        let five: Vec<_> = p.iter().filter(|q| q.gap == 5).map(|q| q.source).collect();
        let twenty: Vec<_> = p.iter().filter(|q| q.gap == 20).map(|q| q.source).collect();
        assert_eq!(five, vec![10, 20, 30]);
        assert_eq!(twenty, vec![10, 20]);
        assert!(
            p.iter()
                .all(|q| q.target == q.source + q.gap && q.target <= 40)
        );
        assert!(plan_pairs(0, 10, &[0, 11], 1).is_empty());
    }

    #[test]
    fn true_relative_poses_are_consistent_and_the_still_camera_is_not() {
        let cam = camera();
        let a = pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
        let b = pose([0.004, -0.002, 0.003], [0.02, -0.03, 0.01]);
        let (da, db) = (plane_depth(&cam, &a), plane_depth(&cam, &b));
        let pair = FramePair {
            source: 0,
            target: 5,
            gap: 5,
        };
        let opts = PairOptions {
            stride: 1,
            ..Default::default()
        };
        let truth = b.inverse() * a;
        let exact = pair_consistency(&cam, pair, &da, &db, &truth, &opts)
            .unwrap()
            .unwrap();
        // Only the nearest-pixel lookup on a tilted plane remains: well under 0.1 mm.
        assert!(exact.median_abs_m < 1e-4, "{exact:?}");
        assert!(exact.overlap > 0.5);
        let still = pair_consistency(&cam, pair, &da, &db, &Pose::identity(), &opts)
            .unwrap()
            .unwrap();
        assert!(
            still.median_abs_m > 10.0 * exact.median_abs_m.max(1e-5),
            "{still:?}"
        );
    }

    #[test]
    fn no_overlap_is_none_and_wrong_sizes_are_errors() {
        let cam = camera();
        let a = pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
        let d = plane_depth(&cam, &a);
        let pair = FramePair {
            source: 0,
            target: 1,
            gap: 1,
        };
        let away = pose([0.0, 0.0, 0.0], [0.0, 3.0, 0.0]);
        assert!(
            pair_consistency(&cam, pair, &d, &d, &away, &PairOptions::default())
                .unwrap()
                .is_none()
        );
        let small = DepthImage::new(10, 10, 0.0);
        assert!(pair_consistency(&cam, pair, &small, &d, &a, &PairOptions::default()).is_err());
    }

    #[test]
    fn summary_takes_the_median_over_pairs() {
        let planned = plan_pairs(0, 30, &[10], 10);
        let results: Vec<PairConsistency> = [0.001, 0.003, 0.002]
            .iter()
            .zip(&planned)
            .map(|(&m, &pair)| PairConsistency {
                pair,
                median_abs_m: m,
                compared: 1000,
                overlap: 1.0,
            })
            .collect();
        let s = summarise(&planned, &results[..3]);
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].pairs_planned, 3);
        assert_eq!(s[0].pairs, 3);
        assert!((s[0].median_m - 0.002).abs() < 1e-12);
        assert!((s[0].mean_m - 0.002).abs() < 1e-12);
        let none = summarise(&planned, &[]);
        assert!(none[0].median_m.is_nan());
    }
}
