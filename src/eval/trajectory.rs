//! Trajectory metrics with the definitions of evo (Grupp, 2017) and Sturm et al. (IROS 2012).
//!
//! - **Association**: every estimated pose is matched to the ground-truth pose with the
//!   nearest timestamp if they differ by at most `max_time_difference_s` (evo's
//!   `associate_trajectories`, default 0.01 s); each ground-truth pose is used once.
//! - **Alignment**: the estimated positions are aligned to the ground-truth positions by
//!   Umeyama's least squares ([`crate::geometry::umeyama()`]), rigid (SE(3)) or with scale
//!   (Sim(3), for monocular scale ambiguity), or not at all.
//! - **ATE** (absolute trajectory error, evo `ape -r trans_part`): the RMSE of
//!   `|t_gt,i - S t_est,i|` over matched poses, `S` the alignment.
//! - **RPE** (relative pose error, evo `rpe --delta 1 --delta_unit f`): for consecutive
//!   matched pairs `E_i = (Q_i^-1 Q_{i+1})^-1 (P_i^-1 P_{i+1})` with `Q` ground truth and `P`
//!   the (scale-corrected) estimate; the translation part `|t(E_i)|` (metres per frame) and
//!   the rotation angle of `E_i` (degrees per frame), as RMSE and mean.
//!
//! Also the ground-truth-free figure used on real data, [`depth_warp_error`]: the keyframe's
//! depth warped with the estimated relative pose into a later frame against that frame's own
//! depth (median absolute error). A wrong pose misplaces the surface and raises it; depth
//! noise sets its floor.

use nalgebra::Point3;
use thiserror::Error;

use crate::geometry::{AlignmentError, PinholeCamera, Pose, Sim3, umeyama};
use crate::image::DepthImage;

/// evo's default association tolerance, seconds.
pub const DEFAULT_MAX_TIME_DIFFERENCE_S: f64 = 0.01;

/// Errors of the trajectory metrics.
#[derive(Debug, Error, PartialEq)]
pub enum TrajectoryError {
    /// Too few poses could be associated by timestamp.
    #[error(
        "only {matched} poses associated within {max_time_difference_s} s (need at least {needed})"
    )]
    TooFewMatches {
        /// Matched pairs.
        matched: usize,
        /// Needed.
        needed: usize,
        /// The tolerance used.
        max_time_difference_s: f64,
    },
    /// A pose or timestamp is NaN or infinite.
    #[error("{which} pose {index} is not finite")]
    NonFinite {
        /// "ground-truth" or "estimated".
        which: &'static str,
        /// Index in its trajectory.
        index: usize,
    },
    /// The alignment failed (degenerate trajectory).
    #[error("trajectory alignment failed")]
    Alignment(#[from] AlignmentError),
    /// Depth images do not match the camera.
    #[error("{what}: expected {expected_width}x{expected_height}, got {got_width}x{got_height}")]
    SizeMismatch {
        /// Which image.
        what: &'static str,
        /// Expected width.
        expected_width: u32,
        /// Expected height.
        expected_height: u32,
        /// Actual width.
        got_width: u32,
        /// Actual height.
        got_height: u32,
    },
}

/// A timestamped `world_from_camera` pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    /// Seconds.
    pub timestamp_s: f64,
    /// `world_from_camera`.
    pub world_from_camera: Pose,
}

/// How the estimate is aligned to the ground truth before the ATE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Alignment {
    /// None: both trajectories share the world frame.
    None,
    /// Rotation and translation.
    Se3,
    /// Rotation, translation and scale.
    Sim3,
}

/// The metrics of an estimated trajectory.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrajectoryMetrics {
    /// Associated pose pairs.
    pub matched: usize,
    /// ATE RMSE, metres.
    pub ate_rmse_m: f64,
    /// ATE mean, metres.
    pub ate_mean_m: f64,
    /// ATE median, metres.
    pub ate_median_m: f64,
    /// ATE maximum, metres.
    pub ate_max_m: f64,
    /// RPE translation RMSE, metres per frame.
    pub rpe_translation_rmse_m: f64,
    /// RPE translation mean, metres per frame.
    pub rpe_translation_mean_m: f64,
    /// RPE rotation RMSE, degrees per frame.
    pub rpe_rotation_rmse_deg: f64,
    /// RPE rotation mean, degrees per frame.
    pub rpe_rotation_mean_deg: f64,
    /// Scale of the alignment (1 unless Sim(3)).
    pub alignment_scale: f64,
    /// Per matched pair: the aligned position error, metres.
    #[serde(skip)]
    pub position_errors_m: Vec<f64>,
    /// Per matched pair: (ground-truth index, estimate index).
    #[serde(skip)]
    pub pairs: Vec<(usize, usize)>,
}

impl TrajectoryMetrics {
    /// Matched pairs before the first aligned position error above `threshold_m` (all of
    /// them when none exceeds it): "frames until failure".
    pub fn frames_until_failure(&self, threshold_m: f64) -> usize {
        self.position_errors_m
            .iter()
            .position(|&e| e.is_nan() || e > threshold_m)
            .unwrap_or(self.position_errors_m.len())
    }
}

/// Associates `estimate` with `ground_truth` by nearest timestamp within
/// `max_time_difference_s`; returns (ground-truth index, estimate index) in estimate order.
pub fn associate(
    ground_truth: &[StampedPose],
    estimate: &[StampedPose],
    max_time_difference_s: f64,
) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..ground_truth.len()).collect();
    order.sort_by(|&a, &b| {
        ground_truth[a]
            .timestamp_s
            .total_cmp(&ground_truth[b].timestamp_s)
    });
    let times: Vec<f64> = order.iter().map(|&i| ground_truth[i].timestamp_s).collect();
    let mut used = vec![false; ground_truth.len()];
    let mut pairs = Vec::new();
    for (ei, e) in estimate.iter().enumerate() {
        let t = e.timestamp_s;
        if !t.is_finite() {
            continue;
        }
        let k = times.partition_point(|&g| g < t);
        let mut best: Option<(f64, usize)> = None;
        for cand in [k.wrapping_sub(1), k] {
            if let Some(&g) = times.get(cand) {
                let d = (g - t).abs();
                if d <= max_time_difference_s && !used[order[cand]] && best.is_none_or(|b| d < b.0)
                {
                    best = Some((d, cand));
                }
            }
        }
        if let Some((_, cand)) = best {
            used[order[cand]] = true;
            pairs.push((order[cand], ei));
        }
    }
    pairs
}

/// Where an estimate's world frame lies in the ground truth's, from the estimate's first pose
/// alone: `gt_world_from_est_world = gt(t0) est(t0)^-1`, `t0` the earliest estimated pose that
/// associates with a ground-truth pose (within `max_time_difference_s`). Returns it with `t0`.
///
/// A tracker sets its world frame at its first keyframe, which is frame 0 only when the first
/// image was tracked: a live tracker that skipped the first images under load starts its world
/// a few frames later. A map compared with a ground-truth mesh without this anchor then scores
/// that start-up offset (0.5-1 mm on `edam synth`), not the map. Unlike the ATE's best-fit
/// alignment, the anchor uses one pose, so it hides no drift of the map's later parts.
pub fn anchor_at_first_pose(
    ground_truth: &[StampedPose],
    estimate: &[StampedPose],
    max_time_difference_s: f64,
) -> Option<(Pose, f64)> {
    associate(ground_truth, estimate, max_time_difference_s)
        .into_iter()
        .filter(|&(gi, ei)| {
            crate::geometry::lie::pose_is_finite(&ground_truth[gi].world_from_camera)
                && crate::geometry::lie::pose_is_finite(&estimate[ei].world_from_camera)
        })
        .min_by(|a, b| {
            estimate[a.1]
                .timestamp_s
                .total_cmp(&estimate[b.1].timestamp_s)
        })
        .map(|(gi, ei)| {
            (
                ground_truth[gi].world_from_camera * estimate[ei].world_from_camera.inverse(),
                estimate[ei].timestamp_s,
            )
        })
}

fn rmse_mean(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let sq = values.iter().map(|v| v * v).sum::<f64>() / n;
    (sq.sqrt(), values.iter().sum::<f64>() / n)
}

fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    super::median_in_place(&mut values.to_vec())
}

/// ATE and RPE of `estimate` against `ground_truth`.
pub fn evaluate(
    ground_truth: &[StampedPose],
    estimate: &[StampedPose],
    alignment: Alignment,
    max_time_difference_s: f64,
) -> Result<TrajectoryMetrics, TrajectoryError> {
    for (which, traj) in [("ground-truth", ground_truth), ("estimated", estimate)] {
        for (i, p) in traj.iter().enumerate() {
            if !crate::geometry::lie::pose_is_finite(&p.world_from_camera) {
                return Err(TrajectoryError::NonFinite { which, index: i });
            }
        }
    }
    let pairs = associate(ground_truth, estimate, max_time_difference_s);
    let needed = if alignment == Alignment::None { 1 } else { 3 };
    if pairs.len() < needed {
        return Err(TrajectoryError::TooFewMatches {
            matched: pairs.len(),
            needed,
            max_time_difference_s,
        });
    }
    let gt_pts: Vec<Point3<f64>> = pairs
        .iter()
        .map(|&(g, _)| Point3::from(ground_truth[g].world_from_camera.translation.vector))
        .collect();
    let est_pts: Vec<Point3<f64>> = pairs
        .iter()
        .map(|&(_, e)| Point3::from(estimate[e].world_from_camera.translation.vector))
        .collect();
    let sim = match alignment {
        Alignment::None => Sim3::identity(),
        Alignment::Se3 => umeyama(&est_pts, &gt_pts, false)?,
        Alignment::Sim3 => umeyama(&est_pts, &gt_pts, true)?,
    };
    let position_errors_m: Vec<f64> = est_pts
        .iter()
        .zip(&gt_pts)
        .map(|(e, g)| (sim.transform_point(e) - g).norm())
        .collect();
    let (ate_rmse_m, ate_mean_m) = rmse_mean(&position_errors_m);
    let ate_max_m = position_errors_m.iter().copied().fold(0.0, f64::max);
    let mut rpe_t = Vec::with_capacity(pairs.len());
    let mut rpe_r = Vec::with_capacity(pairs.len());
    for w in pairs.windows(2) {
        let (q0, q1) = (
            ground_truth[w[0].0].world_from_camera,
            ground_truth[w[1].0].world_from_camera,
        );
        let (mut p0, mut p1) = (
            estimate[w[0].1].world_from_camera,
            estimate[w[1].1].world_from_camera,
        );
        // Only the scale of the alignment acts on relative motion.
        p0.translation.vector *= sim.scale;
        p1.translation.vector *= sim.scale;
        let e = (q0.inverse() * q1).inverse() * (p0.inverse() * p1);
        rpe_t.push(e.translation.vector.norm());
        rpe_r.push(e.rotation.angle().to_degrees());
    }
    let (rpe_translation_rmse_m, rpe_translation_mean_m) = rmse_mean(&rpe_t);
    let (rpe_rotation_rmse_deg, rpe_rotation_mean_deg) = rmse_mean(&rpe_r);
    Ok(TrajectoryMetrics {
        matched: pairs.len(),
        ate_rmse_m,
        ate_mean_m,
        ate_median_m: median(&position_errors_m),
        ate_max_m,
        rpe_translation_rmse_m,
        rpe_translation_mean_m,
        rpe_rotation_rmse_deg,
        rpe_rotation_mean_deg,
        alignment_scale: sim.scale,
        position_errors_m,
        pairs,
    })
}

/// The ground-truth-free figure of [`depth_warp_error`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DepthWarpError {
    /// Median of `|Z_target(pi(T X)) - (T X)_z|`, metres.
    pub median_abs_error_m: f64,
    /// Pixels compared.
    pub compared: usize,
    /// Fraction of the keyframe's valid pixels that were compared (the rest left the view
    /// or hit invalid target depth).
    pub overlap: f64,
}

/// Warps the keyframe's depth with `target_from_keyframe` into the target frame and compares
/// with the target's own depth at the nearest pixel; every `stride`-th pixel in x and y.
/// `None` when nothing overlaps.
pub fn depth_warp_error(
    camera: &PinholeCamera,
    keyframe_depth_m: &DepthImage,
    target_depth_m: &DepthImage,
    target_from_keyframe: &Pose,
    stride: u32,
) -> Result<Option<DepthWarpError>, TrajectoryError> {
    let (errors, valid) = super::consistency::warped_depth_differences(
        camera,
        ("keyframe depth", keyframe_depth_m),
        ("target depth", target_depth_m),
        target_from_keyframe,
        stride,
        |z| z.is_finite() && z > 0.0,
    )?;
    if errors.is_empty() {
        return Ok(None);
    }
    let n = errors.len();
    Ok(Some(DepthWarpError {
        median_abs_error_m: median(&errors),
        compared: n,
        overlap: n as f64 / valid.max(1) as f64,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn pose(t: [f64; 3], r: [f64; 3]) -> Pose {
        Pose::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
        )
    }

    /// A curved, non-planar ground-truth trajectory of `n` poses at 10 Hz.
    fn ground_truth(n: usize) -> Vec<StampedPose> {
        (0..n)
            .map(|i| {
                let s = i as f64 * 0.1;
                StampedPose {
                    timestamp_s: s,
                    world_from_camera: pose(
                        [0.01 * s.sin(), 0.02 * s, 0.005 * (2.0 * s).cos()],
                        [0.1 * s, 0.05 * s.sin(), -0.03 * s],
                    ),
                }
            })
            .collect()
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(32))]
        /// ATE and RPE after SE(3) alignment are invariant under a rigid change of the
        /// estimate's world frame, whatever it is.
        #[test]
        fn se3_metrics_ignore_the_world_frame(
            t in proptest::array::uniform3(-1.0f64..1.0),
            r in proptest::array::uniform3(-3.0f64..3.0),
            noise in 0.0f64..0.003,
        ) {
            let gt = ground_truth(20);
            let est: Vec<StampedPose> = gt
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let mut q = *p;
                    // A deterministic wobble so the estimate has a non-zero error.
                    let k = i as f64;
                    q.world_from_camera.translation.vector +=
                        Vector3::new(k.sin(), (2.0 * k).cos(), (3.0 * k).sin()) * noise;
                    q
                })
                .collect();
            let moved: Vec<StampedPose> = est
                .iter()
                .map(|p| StampedPose {
                    timestamp_s: p.timestamp_s,
                    world_from_camera: pose(t, r) * p.world_from_camera,
                })
                .collect();
            let a = evaluate(&gt, &est, Alignment::Se3, 0.01).expect("ok");
            let b = evaluate(&gt, &moved, Alignment::Se3, 0.01).expect("ok");
            // Round-off of the SVD on metre-scale coordinates: far below a micrometre.
            proptest::prop_assert!((a.ate_rmse_m - b.ate_rmse_m).abs() < 1e-9);
            proptest::prop_assert!((a.rpe_translation_rmse_m - b.rpe_translation_rmse_m).abs() < 1e-9);
            proptest::prop_assert!((a.rpe_rotation_rmse_deg - b.rpe_rotation_rmse_deg).abs() < 1e-6);
        }
    }

    #[test]
    fn a_moved_copy_has_zero_error_after_alignment() {
        let gt = ground_truth(30);
        let offset = pose([0.3, -0.1, 0.2], [0.4, -0.2, 0.9]);
        let est: Vec<StampedPose> = gt
            .iter()
            .map(|p| StampedPose {
                timestamp_s: p.timestamp_s + 0.003, // within the tolerance
                world_from_camera: offset * p.world_from_camera,
            })
            .collect();
        let m = evaluate(&gt, &est, Alignment::Se3, DEFAULT_MAX_TIME_DIFFERENCE_S).expect("ok");
        assert_eq!(m.matched, 30);
        // Exact arithmetic would give 0; round-off in the SVD is below a nanometre.
        assert!(
            m.ate_rmse_m < 1e-9 && m.rpe_translation_rmse_m < 1e-9,
            "{m:?}"
        );
        assert!(m.rpe_rotation_rmse_deg < 1e-6, "{m:?}");
        // Without alignment the error is the offset's effect.
        let m = evaluate(&gt, &est, Alignment::None, DEFAULT_MAX_TIME_DIFFERENCE_S).expect("ok");
        assert!(m.ate_rmse_m > 0.1);
        // A scaled copy is exact only with Sim(3), and Sim(3) recovers the scale.
        let scaled: Vec<StampedPose> = est
            .iter()
            .map(|p| {
                let mut q = *p;
                q.world_from_camera.translation.vector *= 0.5;
                q
            })
            .collect();
        let m = evaluate(&gt, &scaled, Alignment::Sim3, DEFAULT_MAX_TIME_DIFFERENCE_S).expect("ok");
        assert!(
            m.ate_rmse_m < 1e-9 && (m.alignment_scale - 2.0).abs() < 1e-9,
            "{m:?}"
        );
        assert!(m.rpe_translation_rmse_m < 1e-9, "{m:?}");
    }

    #[test]
    fn the_anchor_maps_a_world_started_at_a_later_frame_onto_the_ground_truth() {
        let gt = ground_truth(20);
        // A tracker that started at frame 3 (identity there), and has no pose before it.
        let start = gt[3].world_from_camera;
        let est: Vec<StampedPose> = gt[3..]
            .iter()
            .rev() // the order of the file does not matter
            .map(|p| StampedPose {
                timestamp_s: p.timestamp_s,
                world_from_camera: start.inverse() * p.world_from_camera,
            })
            .collect();
        let (gt_from_est, t0) = anchor_at_first_pose(&gt, &est, 0.01).expect("anchored");
        assert!((t0 - 0.3).abs() < 1e-12, "{t0}");
        for (e, g) in est.iter().rev().zip(&gt[3..]) {
            let moved = gt_from_est * e.world_from_camera;
            assert!(
                (moved.translation.vector - g.world_from_camera.translation.vector).norm() < 1e-12
            );
            assert!(moved.rotation.angle_to(&g.world_from_camera.rotation) < 1e-9);
        }
        // No common timestamp: no anchor.
        let late: Vec<StampedPose> = est
            .iter()
            .map(|p| StampedPose {
                timestamp_s: p.timestamp_s + 100.0,
                ..*p
            })
            .collect();
        assert!(anchor_at_first_pose(&gt, &late, 0.01).is_none());
    }

    #[test]
    fn a_constant_position_offset_without_alignment() {
        let gt = ground_truth(10);
        let est: Vec<StampedPose> = gt
            .iter()
            .map(|p| {
                let mut q = *p;
                q.world_from_camera.translation.vector += Vector3::new(0.003, 0.0, 0.004);
                q
            })
            .collect();
        let m = evaluate(&gt, &est, Alignment::None, DEFAULT_MAX_TIME_DIFFERENCE_S).expect("ok");
        // Every position is off by exactly 5 mm.
        assert!((m.ate_rmse_m - 0.005).abs() < 1e-12 && (m.ate_max_m - 0.005).abs() < 1e-12);
        // P_i = D Q_i with D a world translation, so P_i^-1 P_{i+1} = Q_i^-1 Q_{i+1}: RPE 0.
        assert!(
            m.rpe_translation_rmse_m < 1e-12 && m.rpe_rotation_rmse_deg < 1e-9,
            "{m:?}"
        );
        assert_eq!(m.frames_until_failure(0.004), 0);
        assert_eq!(m.frames_until_failure(0.006), 10);
    }

    #[test]
    fn a_known_per_step_drift() {
        // Ground truth stands still; the estimate moves 1 mm along x per frame and turns
        // 0.1 degrees about z per frame, in its own frame.
        let n = 11;
        let gt: Vec<StampedPose> = (0..n)
            .map(|i| StampedPose {
                timestamp_s: i as f64,
                world_from_camera: Pose::identity(),
            })
            .collect();
        let step = pose([0.001, 0.0, 0.0], [0.0, 0.0, 0.1f64.to_radians()]);
        let mut p = Pose::identity();
        let mut est = Vec::new();
        for i in 0..n {
            est.push(StampedPose {
                timestamp_s: i as f64,
                world_from_camera: p,
            });
            p *= step;
        }
        let m = evaluate(&gt, &est, Alignment::None, DEFAULT_MAX_TIME_DIFFERENCE_S).expect("ok");
        // E_i = I^-1 * step: exactly 1 mm and 0.1 degrees per frame.
        assert!((m.rpe_translation_rmse_m - 0.001).abs() < 1e-12, "{m:?}");
        assert!((m.rpe_rotation_rmse_deg - 0.1).abs() < 1e-9, "{m:?}");
        // Positions lie on a circle of radius 1 mm / (2 sin(0.05 deg)); the last is about
        // 10 mm (slightly less, the chord) from the origin.
        assert!(m.ate_max_m > 0.0099 && m.ate_max_m < 0.010, "{m:?}");
        assert_eq!(m.frames_until_failure(0.0055), 6);
    }

    #[test]
    fn association_respects_the_tolerance_and_bad_input_is_an_error() {
        let gt = ground_truth(5);
        let mut est = gt.clone();
        est[2].timestamp_s += 0.05;
        let pairs = associate(&gt, &est, 0.01);
        assert_eq!(pairs, vec![(0, 0), (1, 1), (3, 3), (4, 4)]);
        assert!(matches!(
            evaluate(&gt, &est[..2], Alignment::Se3, 0.01),
            Err(TrajectoryError::TooFewMatches { .. })
        ));
        let mut nan = gt.clone();
        nan[1].world_from_camera.translation.vector.x = f64::NAN;
        assert!(matches!(
            evaluate(&gt, &nan, Alignment::Se3, 0.01),
            Err(TrajectoryError::NonFinite { index: 1, .. })
        ));
        assert!(evaluate(&[], &[], Alignment::None, 0.01).is_err());
    }

    #[test]
    fn depth_warp_is_zero_for_the_true_pose_and_grows_with_error() {
        let cam = PinholeCamera {
            fx: 80.0,
            fy: 80.0,
            cx: 39.5,
            cy: 29.5,
            width: 80,
            height: 60,
        };
        // A fronto-parallel plane at 50 mm seen by a camera that moves 2 mm closer.
        let kf = DepthImage::new(80, 60, 0.05);
        let target = DepthImage::new(80, 60, 0.048);
        let truth = pose([0.0, 0.0, -0.002], [0.0, 0.0, 0.0]);
        let e = depth_warp_error(&cam, &kf, &target, &truth, 1)
            .expect("sizes")
            .expect("overlap");
        // Moving 4 % closer pushes the outer 8 % of the pixels out of view: (48/50)^2 = 0.92.
        assert!(e.median_abs_error_m < 1e-7 && e.overlap > 0.9, "{e:?}");
        let wrong = pose([0.0, 0.0, -0.001], [0.0, 0.0, 0.0]);
        let e = depth_warp_error(&cam, &kf, &target, &wrong, 2)
            .expect("sizes")
            .expect("overlap");
        assert!((e.median_abs_error_m - 0.001).abs() < 1e-6, "{e:?}");
        let bad = DepthImage::new(10, 10, 0.05);
        assert!(depth_warp_error(&cam, &bad, &target, &truth, 1).is_err());
        let empty = DepthImage::new(80, 60, f32::NAN);
        assert!(
            depth_warp_error(&cam, &empty, &target, &truth, 1)
                .expect("sizes")
                .is_none()
        );
    }
}
