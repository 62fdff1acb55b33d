//! Tracker tests on synthetic scenes with known motion.

use nalgebra::{Translation3, UnitQuaternion, Vector3};

use super::testkit::{TexturedPlane, camera, pose_error, render};
use super::*;
use crate::geometry::Pose;
use crate::image::Image;

fn motion(t_mm: [f64; 3], r_rad: [f64; 3]) -> Pose {
    Pose::from_parts(
        Translation3::new(t_mm[0] * 1e-3, t_mm[1] * 1e-3, t_mm[2] * 1e-3),
        UnitQuaternion::from_scaled_axis(Vector3::new(r_rad[0], r_rad[1], r_rad[2])),
    )
}

fn sequential(mut c: TrackerConfig) -> TrackerConfig {
    c.parallel = false;
    c
}

/// Tracks frame 1 (at `world_from_1`) against frame 0 (identity) and returns the result.
fn track_pair(config: TrackerConfig, world_from_1: &Pose, gain: f64, offset: f64) -> TrackResult {
    track_pair_at(config, world_from_1, gain, offset, 0.1)
}

/// [`track_pair`] with frame 1 `t1_s` seconds after frame 0.
fn track_pair_at(
    config: TrackerConfig,
    world_from_1: &Pose,
    gain: f64,
    offset: f64,
    t1_s: f64,
) -> TrackResult {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let (c1, d1) = render(&plane, &cam, world_from_1, gain, offset);
    let mut tracker = Tracker::new(cam, config).expect("valid config");
    let first = tracker
        .track(&FrameInput {
            frame_index: 0,
            timestamp_s: 0.0,
            color: &c0,
            depth_m: Some(&d0),
        })
        .expect("sizes match");
    assert!(first.is_keyframe && first.status == TrackingStatus::Ok);
    tracker
        .track(&FrameInput {
            frame_index: 1,
            timestamp_s: t1_s,
            color: &c1,
            depth_m: Some(&d1),
        })
        .expect("sizes match")
}

#[test]
fn default_recovers_known_motion() {
    // 2.5 mm and 1.7 degrees between frames, larger than a typical endoscope step at 25 Hz.
    let gt = motion([2.0, -1.0, 1.5], [0.02, -0.015, 0.01]);
    let r = track_pair(sequential(TrackerConfig::default()), &gt, 1.0, 0.0);
    let (rot_deg, t_m) = pose_error(&r.world_from_camera, &gt);
    // Images are rendered exactly and rounded to 8 bits; the remaining error comes from
    // quantisation and bilinear interpolation, well below 0.05 mm (1/50 of the step) and
    // 0.05 degrees.
    assert!(
        t_m < 5e-5 && rot_deg < 0.05,
        "error {t_m} m, {rot_deg} deg: {r:?}"
    );
    assert_eq!(r.status, TrackingStatus::Ok, "{r:?}");
    // A quarter of the keyframe leaves the view with this motion; nearly all that stay are
    // inliers.
    assert!(
        r.inlier_ratio > 0.6 && r.inliers as f64 > 0.95 * r.valid as f64,
        "{r:?}"
    );
}

#[test]
fn original_recovers_known_motion() {
    let gt = motion([1.0, 0.5, -1.0], [0.01, 0.005, -0.01]);
    let r = track_pair(sequential(TrackerConfig::original()), &gt, 1.0, 0.0);
    let (rot_deg, t_m) = pose_error(&r.world_from_camera, &gt);
    // Same reasoning as the default; the full-resolution keyframe only adds aliasing at the
    // half-resolution level, which the full-resolution stage removes.
    assert!(
        t_m < 5e-5 && rot_deg < 0.05,
        "error {t_m} m, {rot_deg} deg: {r:?}"
    );
}

#[test]
fn affine_brightness_handles_a_light_change() {
    let gt = motion([1.5, 0.5, 1.0], [0.01, -0.01, 0.005]);
    let r = track_pair(sequential(TrackerConfig::default()), &gt, 1.25, -12.0);
    let (rot_deg, t_m) = pose_error(&r.world_from_camera, &gt);
    // A 25 % gain change: with the affine model the pose is as good as without the change
    // (clipping at 255 removes a few pixels, hence 0.1 mm).
    assert!(
        t_m < 1e-4 && rot_deg < 0.1,
        "error {t_m} m, {rot_deg} deg: {r:?}"
    );
    assert!(
        (r.affine.log_gain - 1.25f64.ln()).abs() < 0.03,
        "{:?}",
        r.affine
    );
    let mut no_affine = sequential(TrackerConfig::default());
    no_affine.affine_brightness = false;
    let r2 = track_pair(no_affine, &gt, 1.25, -12.0);
    assert!(
        r2.rms_residual > 2.0 * r.rms_residual,
        "{} vs {}",
        r2.rms_residual,
        r.rms_residual
    );
}

#[test]
fn depth_residual_recovers_known_motion() {
    let gt = motion([2.0, 1.0, 2.0], [0.01, 0.01, -0.01]);
    let mut cfg = sequential(TrackerConfig::default());
    cfg.depth_residual = true;
    let r = track_pair(cfg, &gt, 1.0, 0.0);
    let (rot_deg, t_m) = pose_error(&r.world_from_camera, &gt);
    assert!(
        t_m < 5e-5 && rot_deg < 0.05,
        "error {t_m} m, {rot_deg} deg: {r:?}"
    );
}

/// A smooth field `v(x, y)` with exact gradient, packed as the tracker stores images.
fn quadratic_field(w: u32, h: u32, c: [f64; 6]) -> Vec<[f32; 3]> {
    let mut out = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let (x, y) = (x as f64, y as f64);
            let v = c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * y * y + c[5] * x * y;
            let gx = c[1] + 2.0 * c[3] * x + c[5] * y;
            let gy = c[2] + 2.0 * c[4] * y + c[5] * x;
            out.push([v as f32, gx as f32, gy as f32]);
        }
    }
    out
}

#[test]
fn gradient_matches_central_differences_of_the_cost() {
    // The current image and depth are quadratic fields with exact gradients, so the bilinear
    // interpolation of the gradient images is the exact derivative and the analytic gradient
    // b = sum r J^T must equal the derivative of the cost up to the kinks of bilinear
    // interpolation of the values themselves, which average out over the points.
    let cam = camera(96, 80);
    let plane = TexturedPlane::default();
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let mut cfg = sequential(TrackerConfig::default());
    cfg.keyframe_full_resolution = true;
    cfg.level_settings[0].max_points = 0;
    cfg.mask_black_border = false;
    let mut kf = Keyframe::default();
    kf.pyramid.build(&cam, &c0, Some(&d0), 1).expect("sizes");
    kf.select_points(&cfg, &c0).expect("depth");
    let image = quadratic_field(96, 80, [20.0, 1.1, 0.7, 0.004, 0.006, -0.003]);
    let depth = quadratic_field(96, 80, [0.045, 1e-4, -5e-5, 2e-7, 1e-7, 1e-7]);
    let photometric = PhotometricTerm {
        packed: &image,
        camera: &cam,
        loss: RobustLoss::L2,
    };
    let depth_term = DepthTerm {
        packed_depth: &depth,
        camera: &cam,
        sigma_m: 0.001,
        sigma_ref_m: 0.0,
        loss: RobustLoss::L2,
    };
    let terms: [&dyn ResidualTerm; 2] = [&photometric, &depth_term];
    let inputs = StepInputs {
        points: &kf.points[0],
        camera: &cam,
        margin_px: 10.0,
        level_scale: 1.0,
        terms: &terms,
        inlier_residual: 30.0,
        parallel: false,
    };
    let at = motion([0.3, 0.0, 0.2], [0.005, 0.0, -0.002]).inverse();
    let affine = AffineBrightness {
        log_gain: 0.05,
        offset: 3.0,
    };
    let ne = linearise(&inputs, &at, &affine);
    assert!(ne.valid > 3000, "{}", ne.valid);
    // Steps move points by about 0.01-0.1 px: the margin keeps the valid set fixed.
    let eps = [1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5, 1e-3, 1e-2];
    for (i, &h) in eps.iter().enumerate() {
        let cost_at = |s: f64| {
            let mut dx = step::Vector8::zeros();
            dx[i] = s * h;
            let d6 = crate::geometry::Vector6::new(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5]);
            let pose = crate::geometry::lie::se3_exp(&d6) * at;
            let a = AffineBrightness {
                log_gain: affine.log_gain + dx[6],
                offset: affine.offset + dx[7],
            };
            let e = linearise(&inputs, &pose, &a);
            assert_eq!(e.valid, ne.valid, "valid set changed");
            e.cost
        };
        let numeric = (cost_at(1.0) - cost_at(-1.0)) / (2.0 * h);
        let analytic = ne.gradient[i];
        let tol = 0.01 * analytic.abs().max(1e-3 * ne.gradient.norm());
        assert!(
            (numeric - analytic).abs() < tol,
            "parameter {i}: analytic {analytic}, numeric {numeric}"
        );
    }
}

#[test]
fn sequential_mode_is_deterministic_and_parallel_agrees() {
    let gt = motion([1.0, -0.5, 0.5], [0.005, 0.01, 0.0]);
    let a = track_pair(sequential(TrackerConfig::default()), &gt, 1.0, 0.0);
    let b = track_pair(sequential(TrackerConfig::default()), &gt, 1.0, 0.0);
    assert_eq!(a.world_from_camera, b.world_from_camera);
    let p = track_pair(TrackerConfig::default(), &gt, 1.0, 0.0);
    let (rot_deg, t_m) = pose_error(&a.world_from_camera, &p.world_from_camera);
    // Only the summation order differs.
    assert!(t_m < 1e-6 && rot_deg < 1e-3, "{t_m} {rot_deg}");
}

#[test]
fn a_sequence_tracks_without_loss_and_keyframes_follow_the_policy() {
    let cam = camera(128, 96);
    let plane = TexturedPlane::default();
    let mut cfg = sequential(TrackerConfig::default());
    cfg.keyframe = KeyframePolicy::FixedInterval { every: 3 };
    let mut tracker = Tracker::new(cam, cfg).expect("valid");
    let step = motion([0.6, 0.3, 0.4], [0.004, -0.003, 0.002]);
    let mut gt = Pose::identity();
    let mut keyframes = Vec::new();
    for i in 0..8 {
        let (c, d) = render(&plane, &cam, &gt, 1.0, 0.0);
        let r = tracker
            .track(&FrameInput {
                frame_index: i,
                timestamp_s: i as f64 * 0.04,
                color: &c,
                depth_m: Some(&d),
            })
            .expect("sizes");
        assert_eq!(r.status, TrackingStatus::Ok, "frame {i}: {r:?}");
        let (rot_deg, t_m) = pose_error(&r.world_from_camera, &gt);
        // Drift over 7 steps of 0.8 mm stays below 0.2 mm with exact depth.
        assert!(
            t_m < 2e-4 && rot_deg < 0.1,
            "frame {i}: {t_m} m {rot_deg} deg"
        );
        if r.is_keyframe {
            keyframes.push(i);
        }
        gt *= step;
    }
    assert_eq!(keyframes, vec![0, 3, 6]);
}

#[test]
fn a_pose_faster_than_a_camera_moves_is_lost() {
    // 5.4 mm: 0.054 m/s over 0.1 s (a camera), 0.32 m/s over a 60 Hz frame, the shortest
    // time the gate allows for (stamps 1 ns apart must not make every frame lost).
    let world_from_1 = motion([4.0, -2.0, 3.0], [0.0, 0.0, 0.001]);
    let config = TrackerConfig::default();
    assert_eq!(config.status.max_speed_m_s, 1.0);
    let slow = track_pair_at(config.clone(), &world_from_1, 1.0, 0.0, 0.1);
    assert_eq!(slow.status, TrackingStatus::Ok, "{slow:?}");
    let close_stamps = track_pair_at(config.clone(), &world_from_1, 1.0, 0.0, 1e-9);
    assert_eq!(close_stamps.status, TrackingStatus::Ok, "{close_stamps:?}");
    // At 0.2 m/s allowed, 5.4 mm in a 60 Hz frame's time is too fast.
    let mut strict = config.clone();
    strict.status.max_speed_m_s = 0.2;
    let fast = track_pair_at(strict.clone(), &world_from_1, 1.0, 0.0, 0.001);
    assert_eq!(fast.status, TrackingStatus::Lost, "{fast:?}");
    // The same solve with the gate off is Ok: only the speed made it lost.
    let mut off = strict;
    off.status.max_speed_m_s = 0.0;
    off.status.max_angular_speed_rad_s = 0.0;
    let ungated = track_pair_at(off, &world_from_1, 1.0, 0.0, 0.001);
    assert_eq!(ungated.status, TrackingStatus::Ok, "{ungated:?}");
    assert!(pose_error(&ungated.world_from_camera, &world_from_1).1 < 0.2e-3);
}

#[test]
fn loss_is_reported_and_the_tracker_reanchors() {
    let cam = camera(96, 80);
    let plane = TexturedPlane::default();
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let c1 = super::testkit::noise_image(96, 80, 7);
    let d1 = d0.clone();
    let mut tracker = Tracker::new(cam, sequential(TrackerConfig::default())).expect("valid");
    let input = |c, d| FrameInput {
        frame_index: 0,
        timestamp_s: 0.0,
        color: c,
        depth_m: Some(d),
    };
    tracker.track(&input(&c0, &d0)).expect("sizes");
    let r = tracker.track(&input(&c1, &d1)).expect("sizes");
    // White noise leaves residuals of about 70 grey levels RMS whatever the pose: lost, and
    // the frame (which has depth) becomes the new anchor.
    assert_eq!(r.status, TrackingStatus::Lost, "{r:?}");
    assert!(r.reanchored && r.is_keyframe, "{r:?}");
}

#[test]
fn bad_inputs_give_a_status_or_an_error_never_a_panic() {
    let cam = camera(64, 48);
    let plane = TexturedPlane::default();
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let nan_depth = Image::new(64, 48, f32::NAN);
    let black = Image::new(64, 48, [0u8; 3]);
    let white = Image::new(64, 48, [255u8; 3]);
    for config in [TrackerConfig::default(), TrackerConfig::original()] {
        let config = sequential(config);
        let frame = |c, d| FrameInput {
            frame_index: 1,
            timestamp_s: 0.0,
            color: c,
            depth_m: d,
        };
        // All-NaN depth: no keyframe, lost, then recovery once depth arrives.
        let mut t = Tracker::new(cam, config.clone()).expect("valid");
        let r = t.track(&frame(&c0, Some(&nan_depth))).expect("sizes");
        assert!(r.status == TrackingStatus::Lost && !r.is_keyframe);
        let r = t.track(&frame(&c0, None)).expect("sizes");
        assert_eq!(r.status, TrackingStatus::Lost);
        let r = t.track(&frame(&c0, Some(&d0))).expect("sizes");
        assert!(r.is_keyframe && r.status == TrackingStatus::Ok);
        // Black and saturated frames against a good keyframe: lost, pose stays finite.
        for bad in [&black, &white] {
            let r = t.track(&frame(bad, None)).expect("sizes");
            assert_eq!(r.status, TrackingStatus::Lost, "{r:?}");
            assert!(crate::geometry::lie::pose_is_finite(&r.world_from_camera));
        }
        // Black or saturated keyframes are refused.
        let mut t = Tracker::new(cam, config.clone()).expect("valid");
        for bad in [&black, &white] {
            let r = t.track(&frame(bad, Some(&d0))).expect("sizes");
            if bad == &black {
                assert!(!r.is_keyframe, "{r:?}");
            }
            assert!(crate::geometry::lie::pose_is_finite(&r.world_from_camera));
        }
        // A camera that does not match the image: a clear error.
        let mut t = Tracker::new(camera(80, 48), config.clone()).expect("valid");
        let err = t.track(&frame(&c0, Some(&d0))).expect_err("size mismatch");
        assert!(err.to_string().contains("expected 80x48"), "{err}");
        let wrong_depth = Image::new(32, 24, 0.05f32);
        let mut t = Tracker::new(cam, config.clone()).expect("valid");
        assert!(t.track(&frame(&c0, Some(&wrong_depth))).is_err());
        // A one-frame sequence: the keyframe, status ok.
        let mut t = Tracker::new(cam, config).expect("valid");
        let r = t.track(&frame(&c0, Some(&d0))).expect("sizes");
        assert!(r.is_keyframe && r.status == TrackingStatus::Ok);
    }
    // Invalid cameras and configs are refused up front.
    let mut bad_cam = cam;
    bad_cam.fx = f64::NAN;
    assert!(Tracker::new(bad_cam, TrackerConfig::default()).is_err());
    let bad_cfg = TrackerConfig {
        levels: 0,
        ..TrackerConfig::default()
    };
    assert!(Tracker::new(cam, bad_cfg).is_err());
    for (field, set) in [
        (
            "graph.place_min_correlation",
            (|c| c.graph.place_min_correlation = 1.5) as fn(&mut TrackerConfig),
        ),
        ("graph.place_correlation_tie", |c| {
            c.graph.place_correlation_tie = -0.1
        }),
        ("graph.place_max_rms_residual", |c| {
            c.graph.place_max_rms_residual = f64::NAN
        }),
    ] {
        let mut c = TrackerConfig::default();
        set(&mut c);
        match c.validate() {
            Err(TrackingError::InvalidConfig { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

#[test]
fn robust_losses_have_consistent_weights() {
    // w(r) = rho'(r) / r, checked by central differences away from the thresholds.
    for loss in [
        RobustLoss::L2,
        RobustLoss::Huber { k: 10.0 },
        RobustLoss::Tukey { c: 30.0 },
    ] {
        for r in [-40.0, -12.0, -3.0, 0.5, 7.0, 25.0, 50.0] {
            let h = 1e-5;
            let d = (loss.evaluate(r + h).0 - loss.evaluate(r - h).0) / (2.0 * h);
            let (_, w, ru) = loss.evaluate(r);
            assert!(
                (d - w * ru).abs() < 1e-4,
                "{loss:?} at {r}: {d} vs {}",
                w * ru
            );
        }
    }
    let (_, w, ru) = RobustLoss::OriginalClamp { gamma: 120.0 }.evaluate(200.0);
    assert_eq!((w, ru), (1.0, 120.0));
}

#[test]
fn adaptive_policy_adds_keyframes_as_the_view_drifts() {
    let cam = camera(96, 80);
    let plane = TexturedPlane::default();
    let mut cfg = sequential(TrackerConfig::default());
    cfg.keyframe = KeyframePolicy::Adaptive {
        min_overlap: 0.8,
        max_mean_flow_px: 100.0,
        max_cost_growth: 1e9,
        max_interval: 100,
    };
    let mut tracker = Tracker::new(cam, cfg).expect("valid");
    // A steady 2 mm sideways motion: about 3.5 px of flow per frame at 50 mm (f = 86 px), so
    // the overlap with a keyframe falls below 80 % after about 5 frames (16 px of the 80 px
    // usable width) and a new keyframe follows.
    let step = motion([2.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
    let mut gt = Pose::identity();
    let mut keyframes = 0;
    for i in 0..12 {
        let (c, d) = render(&plane, &cam, &gt, 1.0, 0.0);
        let r = tracker
            .track(&FrameInput {
                frame_index: i,
                timestamp_s: i as f64,
                color: &c,
                depth_m: Some(&d),
            })
            .expect("sizes");
        assert_ne!(r.status, TrackingStatus::Lost, "frame {i}: {r:?}");
        if r.is_keyframe {
            keyframes += 1;
            if i > 0 {
                assert!(r.overlap < 0.8, "frame {i}: {r:?}");
            }
        }
        gt *= step;
    }
    assert!((2..=6).contains(&keyframes), "{keyframes} keyframes");
}

#[test]
fn config_round_trips_through_json_and_rejects_unknown_fields() {
    for c in [TrackerConfig::default(), TrackerConfig::original()] {
        let text = serde_json::to_string(&c).expect("serialisable");
        let back: TrackerConfig = serde_json::from_str(&text).expect("parses");
        assert_eq!(back, c);
    }
    assert!(serde_json::from_str::<TrackerConfig>(r#"{"levles": 2}"#).is_err());
    let partial: TrackerConfig =
        serde_json::from_str(r#"{"levels": 2}"#).expect("defaults fill in");
    assert_eq!(partial.levels, 2);
}

#[test]
fn late_depth_is_promoted_at_the_tracked_pose() {
    // The live pipeline: images are tracked without depth; depth for an earlier frame arrives
    // later and becomes the keyframe at the pose that frame was tracked at.
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let mut config = sequential(TrackerConfig::default());
    config.keyframe = KeyframePolicy::FixedInterval { every: 2 };
    let mut tracker = Tracker::new(cam, config).unwrap();
    let poses: Vec<Pose> = (0..5)
        .map(|i| {
            motion(
                [0.6 * i as f64, -0.2 * i as f64, 0.3 * i as f64],
                [0.004 * i as f64, 0.0, 0.0],
            )
        })
        .collect();
    let frames: Vec<_> = poses
        .iter()
        .map(|p| render(&plane, &cam, p, 1.0, 0.0))
        .collect();
    // Without depth nothing can anchor.
    let r = tracker
        .track(&FrameInput {
            frame_index: 0,
            timestamp_s: 0.0,
            color: &frames[0].0,
            depth_m: None,
        })
        .unwrap();
    assert_eq!(r.status, TrackingStatus::Lost);
    assert!(tracker.wants_keyframe_now());
    // Depth of frame 0 arrives: it anchors the map at the identity.
    let ok = tracker
        .promote_keyframe(
            &FrameInput {
                frame_index: 0,
                timestamp_s: 0.0,
                color: &frames[0].0,
                depth_m: Some(&frames[0].1),
            },
            Pose::identity(),
        )
        .unwrap();
    assert!(ok && !tracker.wants_keyframe_now());
    let mut tracked = Vec::new();
    for i in 1..5 {
        let r = tracker
            .track(&FrameInput {
                frame_index: i,
                timestamp_s: i as f64,
                color: &frames[i].0,
                depth_m: None,
            })
            .unwrap();
        assert_ne!(r.status, TrackingStatus::Lost, "frame {i}: {r:?}");
        assert!(!r.is_keyframe);
        tracked.push(r.world_from_camera);
        if i == 2 {
            // The fixed interval fired on a frame without depth.
            assert!(tracker.wants_keyframe_now());
            // Depth for frame 2 arrives after frame 2 was tracked.
            let ok = tracker
                .promote_keyframe(
                    &FrameInput {
                        frame_index: 2,
                        timestamp_s: 2.0,
                        color: &frames[2].0,
                        depth_m: Some(&frames[2].1),
                    },
                    r.world_from_camera,
                )
                .unwrap();
            assert!(ok);
            assert_eq!(tracker.keyframe().map(|k| k.frame_index), Some(2));
        }
    }
    for (i, p) in tracked.iter().enumerate() {
        let (rot_deg, t_m) = pose_error(p, &poses[i + 1]);
        assert!(
            t_m < 2e-4 && rot_deg < 0.1,
            "frame {}: {t_m} m {rot_deg} deg",
            i + 1
        );
    }
}

/// A late keyframe ([`Tracker::promote_keyframe`], and built off the tracker with
/// [`Tracker::frame_for_keyframe`]) whose tracked pose is off is re-aligned with its depth
/// (`refine_late_keyframes`), and kept at the tracked pose with that off.
#[test]
fn a_late_keyframe_is_realigned_with_its_depth() {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let truth = motion([0.6, -0.2, 0.3], [0.004, 0.0, 0.0]);
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let (c1, d1) = render(&plane, &cam, &truth, 1.0, 0.0);
    // The tracked pose of frame 1, off by 1.5 mm and 0.2 degrees (a photometric estimate's
    // error on real video is of this order).
    let off = truth * motion([1.5, 0.0, -0.5], [0.0, 0.0035, 0.0]);
    let frame1 = FrameInput {
        frame_index: 1,
        timestamp_s: 0.1,
        color: &c1,
        depth_m: Some(&d1),
    };
    for (refine, deferred) in [(true, false), (true, true), (false, false), (false, true)] {
        let mut config = sequential(TrackerConfig::default());
        config.refine_late_keyframes = refine;
        config.graph.enabled = false;
        let mut tracker = Tracker::new(cam, config.clone()).unwrap();
        tracker
            .track(&FrameInput {
                frame_index: 0,
                timestamp_s: 0.0,
                color: &c0,
                depth_m: Some(&d0),
            })
            .unwrap();
        let ok = if deferred {
            let frame = tracker.frame_for_keyframe(1, 0.1, off).unwrap();
            let prepared = frame.into_keyframe(&config, &c1, &d1).unwrap();
            tracker.install_keyframe(prepared, true, false).unwrap()
        } else {
            tracker.promote_keyframe(&frame1, off).unwrap()
        };
        assert!(ok, "refine {refine} deferred {deferred}");
        let pose = tracker.keyframe().unwrap().world_from_keyframe;
        let (rot_deg, t_m) = pose_error(&pose, &truth);
        if refine {
            assert!(
                t_m < 2e-4 && rot_deg < 0.05,
                "deferred {deferred}: {t_m} m {rot_deg} deg"
            );
            assert_eq!(tracker.late_refinements(), (1, 0));
            let r = tracker.take_late_refinement().expect("tried");
            assert!(r.accepted && (r.moved_m - 1.58e-3).abs() < 3e-4, "{r:?}");
            assert!(tracker.take_late_refinement().is_none(), "taken once");
        } else {
            assert!(tracker.take_late_refinement().is_none());
            let (rot_off, t_off) = pose_error(&pose, &off);
            assert!(t_off < 1e-12 && rot_off < 1e-9, "kept at the tracked pose");
            assert_eq!(tracker.late_refinements(), (0, 0));
        }
    }
}

/// The keyframe interval of a late keyframe counts from its own frame, not from when its
/// depth came: depth 2 frames late, a keyframe every 5 frames is wanted 3 frames after the
/// install (it was 5, so live keyframes were 5 + latency apart), for a promoted and for an
/// installed (built elsewhere) late keyframe.
#[test]
fn a_late_keyframes_age_counts_from_its_own_frame() {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let mut cfg = sequential(TrackerConfig::default());
    cfg.graph.enabled = false;
    cfg.keyframe = KeyframePolicy::Adaptive {
        min_overlap: 0.0,
        max_mean_flow_px: 1e9,
        max_cost_growth: 1e9,
        max_interval: 5,
    };
    for deferred in [false, true] {
        let mut tracker = Tracker::new(cam, cfg.clone()).unwrap();
        let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
        let input = input_100ms;
        let anchor = tracker
            .track(&FrameInput {
                depth_m: Some(&d0),
                ..input(0, &c0)
            })
            .unwrap();
        assert!(anchor.is_keyframe);
        let mut poses = vec![Pose::identity()];
        for i in 1..=8 {
            let (c, _) = sliding(&cam, i);
            let r = tracker.track(&input(i, &c)).unwrap();
            assert_eq!(r.status, TrackingStatus::Ok, "frame {i}");
            poses.push(r.world_from_camera);
            assert_eq!(tracker.wants_keyframe_now(), i >= 5, "frame {i}");
        }
        // Depth for frame 6 comes after frame 8 was tracked.
        let (c6, p6) = sliding(&cam, 6);
        let (_, d6) = render(&plane, &cam, &p6, 1.0, 0.0);
        let made = if deferred {
            let frame = tracker.frame_for_keyframe(6, 0.6, poses[6]).unwrap();
            let prepared = frame.into_keyframe(&cfg, &c6, &d6).unwrap();
            tracker.install_keyframe(prepared, true, false).unwrap()
        } else {
            tracker
                .promote_keyframe(
                    &FrameInput {
                        depth_m: Some(&d6),
                        ..input(6, &c6)
                    },
                    poses[6],
                )
                .unwrap()
        };
        assert!(made && !tracker.wants_keyframe_now());
        for i in 9..=11 {
            let (c, _) = sliding(&cam, i);
            let r = tracker.track(&input(i, &c)).unwrap();
            assert_eq!(r.keyframe_index, Some(6));
            assert_eq!(
                tracker.wants_keyframe_now(),
                i >= 11,
                "deferred {deferred}, frame {i}: 5 frames after frame 6"
            );
        }
    }
}

/// Out and back over the same texture with noisy depth (as a stereo scope's): the keyframe
/// graph's window and loop edges must at least
/// halve the error of the final pose (which is the first pose again).
/// How the revisit test runs the keyframe graph.
#[derive(Debug, Clone, Copy, PartialEq)]
enum GraphMode {
    Off,
    /// In the tracker, all of a keyframe's alignments at once.
    InLoop,
    /// On a "worker": each job run at once and adopted before the next frame.
    WorkerNow,
    /// On a "worker" that lags: each correction adopted `n` frames after its job.
    WorkerLate(usize),
}

/// Out and back over the same texture with noisy depth (as a stereo scope's); returns the
/// final pose's translation and rotation error, the graph totals and every pose.
fn revisit(mode: GraphMode) -> (f64, f64, GraphTotals, Vec<(usize, Pose)>) {
    let cam = camera(128, 96);
    let plane = TexturedPlane::default();
    let step = motion([0.5, 0.25, 0.1], [0.003, -0.002, 0.001]);
    let n = 60usize;
    let mut cfg = sequential(TrackerConfig::default());
    cfg.graph.enabled = mode != GraphMode::Off;
    cfg.graph.on_worker = matches!(mode, GraphMode::WorkerNow | GraphMode::WorkerLate(_));
    let mut tracker = Tracker::new(cam, cfg.clone()).expect("valid");
    let mut optimiser = GraphOptimiser::new(cam, cfg);
    let mut in_flight: std::collections::VecDeque<(usize, GraphCorrection)> = Default::default();
    let mut gt = Pose::identity();
    let mut last = Pose::identity();
    let mut poses = Vec::new();
    for i in 0..n {
        let (c, mut d) = render(&plane, &cam, &gt, 1.0, 0.0);
        // Deterministic per-pixel noise of up to +-1 mm (stereo-like; fresh every frame).
        for (j, v) in d.data_mut().iter_mut().enumerate() {
            let h = (j as u64 ^ ((i as u64) << 32)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            *v += ((h >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.002;
        }
        // Corrections that are due are adopted between frames, as the node does.
        while in_flight.front().is_some_and(|(due, _)| *due <= i) {
            let (_, c) = in_flight.pop_front().expect("front");
            assert!(tracker.adopt_graph_correction(&c).is_some());
        }
        let r = tracker
            .track(&FrameInput {
                frame_index: i,
                timestamp_s: i as f64 * 0.04,
                color: &c,
                depth_m: Some(&d),
            })
            .expect("sizes");
        assert_ne!(r.status, TrackingStatus::Lost, "frame {i}: {r:?}");
        if let Some(job) = tracker.take_graph_job() {
            let (correction, pyramid) = optimiser.run(job, GraphEffort::Full);
            tracker.recycle_pyramid(pyramid);
            let delay = match mode {
                GraphMode::WorkerLate(k) => k,
                _ => 0,
            };
            in_flight.push_back((i + 1 + delay, correction));
        }
        // The graph's final estimate of this frame: its keyframe's latest pose.
        last = match r.keyframe_index {
            Some(k) if !r.is_keyframe => {
                tracker
                    .keyframe_poses()
                    .get(&k)
                    .copied()
                    .unwrap_or(r.world_from_camera)
                    * r.keyframe_from_camera
            }
            _ => r.world_from_camera,
        };
        // A keyframe's own pose is reported before (worker) or after (in the tracker) its
        // correction; the frames between keyframes are comparable.
        if !r.is_keyframe {
            poses.push((i, r.world_from_camera));
        }
        if i + 1 < n / 2 {
            gt *= step;
        } else if i + 1 < n {
            gt *= step.inverse();
        }
    }
    for (_, c) in in_flight {
        tracker.adopt_graph_correction(&c);
    }
    let (rot_deg, t_m) = pose_error(&last, &gt);
    (t_m, rot_deg, tracker.graph_totals(), poses)
}

/// The graph's window and loop edges must at least halve the error of the final pose of the
/// revisit (which is the first pose again).
#[test]
fn the_keyframe_graph_halves_the_drift_of_a_revisit() {
    let (t_off, r_off, _, _) = revisit(GraphMode::Off);
    let (t_on, r_on, totals, _) = revisit(GraphMode::InLoop);
    eprintln!(
        "revisit: final error {:.4} mm / {r_on:.4} deg with the graph, {:.4} mm / {r_off:.4} deg without ({totals:?})",
        t_on * 1e3,
        t_off * 1e3
    );
    assert!(totals.loop_edges > 0, "no loop closed: {totals:?}");
    assert!(
        t_on <= 0.5 * t_off,
        "final translation error with the graph {t_on} m, without {t_off} m ({totals:?})"
    );
    assert!(
        r_on <= r_off.max(0.01),
        "rotation {r_on} deg vs {r_off} deg"
    );
}

/// The graph on a worker whose corrections come back before the next frame is the graph in
/// the tracker, pose for pose (to round-off: the worker's path composes the correction once
/// more, and the optimisations' stopping rules amplify 1e-16 differences to about 1e-8); one
/// that lags by a few frames still halves the drift.
#[test]
fn the_graph_on_a_worker_matches_the_graph_in_the_tracker() {
    let (t_in, _, totals_in, poses_in) = revisit(GraphMode::InLoop);
    let (t_now, _, totals_now, poses_now) = revisit(GraphMode::WorkerNow);
    assert_eq!(totals_in, totals_now);
    assert_eq!(poses_in.len(), poses_now.len());
    for ((i, a), (j, b)) in poses_in.iter().zip(&poses_now) {
        assert_eq!(i, j, "the same frames are keyframes");
        let (rot_deg, t_m) = pose_error(a, b);
        assert!(
            t_m < 1e-7 && rot_deg < 1e-4,
            "frame {i}: {t_m} m {rot_deg} deg"
        );
    }
    assert!((t_in - t_now).abs() < 1e-7);
    let (t_off, _, _, _) = revisit(GraphMode::Off);
    let (t_late, _, totals_late, _) = revisit(GraphMode::WorkerLate(3));
    eprintln!(
        "revisit final error: off {:.4} mm, in the tracker {:.4} mm, worker 3 frames late {:.4} mm ({totals_late:?})",
        t_off * 1e3,
        t_in * 1e3,
        t_late * 1e3
    );
    assert!(totals_late.loop_edges > 0, "{totals_late:?}");
    assert!(
        t_late <= 0.5 * t_off,
        "late worker {t_late} m, off {t_off} m"
    );
}

/// Live, a keyframe comes from late depth; when a frame is lost against it (here: the frame
/// the depth came with is garbage, as a motion-blurred or smeared frame in a fast motion
/// is), the frame is tracked against the keyframe before it, the pose stays right, and a
/// fresher keyframe is asked for. Without the fallback the frame is lost.
#[test]
fn a_frame_lost_against_a_bad_new_keyframe_tracks_against_the_previous_one() {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let poses: Vec<Pose> = (0..4)
        .map(|i| {
            motion(
                [0.3 * i as f64, -0.1 * i as f64, 0.2 * i as f64],
                [0.002 * i as f64, 0.0, 0.0],
            )
        })
        .collect();
    let frames: Vec<_> = poses
        .iter()
        .map(|p| render(&plane, &cam, p, 1.0, 0.0))
        .collect();
    let garbage = super::testkit::noise_image(160, 128, 3);
    let run = |fallback: bool| {
        let mut config = sequential(TrackerConfig::default());
        config.fallback_keyframe = fallback;
        config.graph.enabled = false;
        config.keyframe = KeyframePolicy::FixedInterval { every: 1000 };
        let mut tracker = Tracker::new(cam, config).unwrap();
        let input = |i: usize, depth: bool| FrameInput {
            frame_index: i,
            timestamp_s: i as f64 * 0.033,
            color: &frames[i].0,
            depth_m: depth.then_some(&frames[i].1),
        };
        assert!(tracker.track(&input(0, true)).unwrap().is_keyframe);
        for i in 1..3 {
            let r = tracker.track(&input(i, false)).unwrap();
            assert_eq!(r.status, TrackingStatus::Ok, "frame {i}: {r:?}");
        }
        let bad = FrameInput {
            color: &garbage,
            ..input(2, true)
        };
        assert!(tracker.promote_keyframe(&bad, poses[2]).unwrap());
        let r = tracker.track(&input(3, false)).unwrap();
        (r, tracker.fallbacks(), tracker.wants_keyframe_now())
    };
    let (r, fallbacks, wants) = run(true);
    let (r_deg, t_m) = pose_error(&r.world_from_camera, &poses[3]);
    assert_ne!(r.status, TrackingStatus::Lost, "{r:?}");
    assert_eq!(
        r.keyframe_index,
        Some(0),
        "tracked against the previous keyframe"
    );
    assert_eq!(fallbacks, 1);
    assert!(wants, "a fresher keyframe is wanted");
    assert!(t_m < 2e-4 && r_deg < 0.1, "error {t_m} m, {r_deg} deg");
    let (r, fallbacks, _) = run(false);
    assert_eq!(fallbacks, 0);
    assert_eq!(
        r.status,
        TrackingStatus::Lost,
        "without the fallback: {r:?}"
    );
}

/// Promoting the frame just tracked reuses its pyramid: the keyframe is the one a rebuild
/// gives (same points, same depth), and a different colour under another index is built.
#[test]
fn promoting_the_frame_just_tracked_reuses_its_pyramid_and_gives_the_same_keyframe() {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let poses: Vec<Pose> = (0..2)
        .map(|i| motion([0.2 * i as f64, 0.0, 0.0], [0.001 * i as f64, 0.0, 0.0]))
        .collect();
    let frames: Vec<_> = poses
        .iter()
        .map(|p| render(&plane, &cam, p, 1.0, 0.0))
        .collect();
    let keyframe_after = |reuse: bool| {
        let mut config = sequential(TrackerConfig::default());
        config.graph.enabled = false;
        config.keyframe = KeyframePolicy::FixedInterval { every: 1000 };
        let mut tracker = Tracker::new(cam, config).unwrap();
        let input = |i: usize, depth: bool| FrameInput {
            frame_index: i,
            timestamp_s: i as f64 * 0.033,
            color: &frames[i].0,
            depth_m: depth.then_some(&frames[i].1),
        };
        assert!(tracker.track(&input(0, true)).unwrap().is_keyframe);
        let r = tracker.track(&input(1, false)).unwrap();
        assert_eq!(r.status, TrackingStatus::Ok);
        let made = if reuse {
            tracker.promote_tracked_frame(&input(1, true), r.world_from_camera)
        } else {
            tracker.promote_keyframe(&input(1, true), r.world_from_camera)
        };
        assert!(made.unwrap());
        let k = tracker.keyframe().unwrap();
        (k.frame_index, k.points.clone(), k.reference_points)
    };
    let (rebuilt, reused) = (keyframe_after(false), keyframe_after(true));
    assert_eq!(rebuilt.0, 1);
    assert_eq!((rebuilt.0, rebuilt.2), (reused.0, reused.2));
    assert_eq!(rebuilt.1.len(), reused.1.len());
    for (a, b) in rebuilt.1.iter().zip(&reused.1) {
        assert!(!a.is_empty());
        assert_eq!(a, b);
    }
}

/// Frames of a camera sliding 0.5 mm per frame along x over the textured plane.
/// Frame `i` of a 10 Hz sequence, without depth.
fn input_100ms(i: usize, color: &crate::image::Rgb8Image) -> FrameInput<'_> {
    FrameInput {
        frame_index: i,
        timestamp_s: i as f64 * 0.1,
        color,
        depth_m: None,
    }
}

fn sliding(cam: &crate::geometry::PinholeCamera, i: usize) -> (crate::image::Rgb8Image, Pose) {
    let p = motion([0.5 * i as f64, 0.0, 0.0], [0.0, 0.0, 0.0]);
    (render(&TexturedPlane::default(), cam, &p, 1.0, 0.0).0, p)
}

#[test]
fn a_keyframe_built_off_the_tracker_is_installed_moved_with_the_corrections_meanwhile() {
    let cam = camera(160, 128);
    let mut cfg = sequential(TrackerConfig::default());
    cfg.graph.enabled = true;
    cfg.graph.on_worker = true;
    let plane = TexturedPlane::default();
    let (c0, d0) = render(&plane, &cam, &Pose::identity(), 1.0, 0.0);
    let mut tracker = Tracker::new(cam, cfg.clone()).expect("valid config");
    let input = input_100ms;
    let anchor = tracker
        .track(&FrameInput {
            depth_m: Some(&d0),
            ..input(0, &c0)
        })
        .expect("sizes match");
    assert!(anchor.is_keyframe);
    assert!(tracker.take_graph_job().is_some());
    let (c1, _) = sliding(&cam, 1);
    let r1 = tracker.track(&input(1, &c1)).expect("sizes match");
    assert_eq!(r1.status, TrackingStatus::Ok);
    // Only the frame tracked last can be taken, and only once.
    assert!(
        tracker
            .take_tracked_frame(0, 0.0, r1.world_from_camera)
            .is_none()
    );
    let taken = tracker
        .take_tracked_frame(1, 0.1, r1.world_from_camera)
        .expect("the last tracked frame");
    assert!(
        tracker
            .take_tracked_frame(1, 0.1, r1.world_from_camera)
            .is_none()
    );
    // Its depth: the plane seen from frame 1.
    let (_, d1) = render(&plane, &cam, &sliding(&cam, 1).1, 1.0, 0.0);
    let prepared = taken.into_keyframe(&cfg, &c1, &d1).expect("depth");
    // Meanwhile: frame 2 is tracked against the anchor, and a correction moves the anchor
    // (and so the tracker's frame) 1 mm along y.
    let (c2, _) = sliding(&cam, 2);
    let r2 = tracker.track(&input(2, &c2)).expect("sizes match");
    assert_eq!(r2.keyframe_index, Some(0));
    let shift = motion([0.0, 1.0, 0.0], [0.0, 0.0, 0.0]);
    let correction = graph::GraphCorrection {
        map: 0,
        serial: 0,
        frame_index: 0,
        world_from_keyframe: shift,
        update: Default::default(),
        keyframe_poses: Vec::new(),
        totals: Default::default(),
    };
    assert!(tracker.adopt_graph_correction(&correction).is_some());
    assert!(
        tracker
            .install_keyframe(prepared, true, true)
            .expect("installed")
    );
    let k = tracker.keyframe().expect("a keyframe");
    assert_eq!(k.frame_index, 1);
    let expected = shift * r1.world_from_camera;
    let (rot_deg, t_m) = pose_error(&k.world_from_keyframe, &expected);
    assert!(t_m < 1e-9 && rot_deg < 1e-6, "{t_m} m, {rot_deg} deg");
    // It is a graph keyframe: its job hangs off the anchor.
    let job = tracker.take_graph_job().expect("a job");
    assert_eq!((job.serial, job.parent.map(|p| p.0)), (1, Some(0)));
    // The next frame is tracked against it, in the moved frame.
    let (c3, p3) = sliding(&cam, 3);
    let r3 = tracker.track(&input(3, &c3)).expect("sizes match");
    assert_eq!(r3.keyframe_index, Some(1));
    let (_, t_m) = pose_error(&r3.world_from_camera, &(shift * p3));
    assert!(t_m < 1e-4, "{t_m} m");

    // A keyframe made meanwhile (here a reset) refuses the install.
    let taken = tracker
        .take_tracked_frame(3, 0.3, r3.world_from_camera)
        .expect("the last tracked frame");
    let (_, d3) = render(&plane, &cam, &p3, 1.0, 0.0);
    let prepared = taken.into_keyframe(&cfg, &c3, &d3).expect("depth");
    tracker.reset();
    assert!(
        !tracker
            .install_keyframe(prepared, true, true)
            .expect("refused")
    );
    assert!(tracker.keyframe().is_none());
}

/// A keyframe job for the graph, rendered at `world_from_true` and claimed at
/// `world_from_claimed` (what a drifted tracker would say), parent `parent`.
fn job_at(
    serial: u64,
    world_from_true: &Pose,
    world_from_claimed: Pose,
    parent: Option<(u64, Pose)>,
    cfg: &TrackerConfig,
) -> GraphJob {
    let cam = camera(128, 96);
    let (c, d) = render(&TexturedPlane::default(), &cam, world_from_true, 1.0, 0.0);
    let mut kf = Keyframe::default();
    kf.pyramid
        .build(&cam, &c, Some(&d), cfg.levels)
        .expect("sizes");
    kf.select_points(cfg, &c).expect("depth");
    GraphJob {
        map: 0,
        serial,
        frame_index: serial as usize * 5,
        world_from_keyframe: world_from_claimed,
        parent,
        points: kf.points,
        thumbnail: crate::tracking::place::Thumbnail::of_pyramid(&kf.pyramid),
        pyramid: kf.pyramid,
    }
}

/// Out 12 mm and back to about the first view, with the tracker's poses 60 mm off on the way back
/// (the drift of a long live run): neither the window nor the geometric loop candidates can
/// see the first keyframe from there, but its thumbnail matches, and the alignment from the
/// same view puts the revisit back where the first keyframe is. Without place recognition it
/// stays where the drifted tracker put it.
#[test]
fn place_recognition_closes_a_loop_past_the_drift_the_poses_can_see() {
    let revisit = |place_candidates: usize, effort: GraphEffort, reduced_keeps_place: bool| {
        let mut cfg = sequential(TrackerConfig::default());
        cfg.graph.place_candidates = place_candidates;
        cfg.graph.reduced_keeps_place = reduced_keeps_place;
        let mut optimiser = GraphOptimiser::new(camera(128, 96), cfg.clone());
        let out: Vec<Pose> = (0..5)
            .map(|k| motion([3.0 * k as f64, 0.0, 0.0], [0.0; 3]))
            .collect();
        let mut parent = None;
        for (k, pose) in out.iter().enumerate() {
            let (c, _) = optimiser.run(
                job_at(k as u64, pose, *pose, parent, &cfg),
                GraphEffort::Full,
            );
            assert!(
                c.update.window_edges > 0 || k == 0,
                "keyframe {k}: {:?}",
                c.update
            );
            parent = Some((k as u64, *pose));
        }
        // The revisit: truly near the first view (not the same image), claimed 60 mm past
        // the last keyframe.
        let truth = motion([1.0, -0.5, 0.3], [0.003, -0.002, 0.001]);
        let claimed = motion([12.0 + 60.0, 0.0, 0.0], [0.0; 3]);
        let (c, _) = optimiser.run(job_at(5, &truth, claimed, parent, &cfg), effort);
        (pose_error(&c.world_from_keyframe, &truth).1, c.update)
    };
    let final_error = |place_candidates| revisit(place_candidates, GraphEffort::Full, false);
    let (t_off, update_off) = final_error(0);
    let (t_on, update_on) = final_error(1);
    eprintln!(
        "revisit error: {:.2} mm without place recognition ({update_off:?}), {:.3} mm with ({update_on:?})",
        t_off * 1e3,
        t_on * 1e3
    );
    assert_eq!(update_off.loop_edges, 0, "{update_off:?}");
    assert!(t_off > 0.05, "{t_off} m");
    assert_eq!(update_on.place_edges, 1, "{update_on:?}");
    assert!(t_on < 0.5e-3, "{t_on} m");
    // A reduced job (the worker short of CPU) aligns the previous keyframe only, and with
    // `reduced_keeps_place` its place candidate too, which closes the same loop.
    let (t_reduced, update_reduced) = revisit(1, GraphEffort::Reduced, false);
    assert_eq!(update_reduced.place_edges, 0, "{update_reduced:?}");
    assert!(t_reduced > 0.05, "{t_reduced} m");
    let (t_kept, update_kept) = revisit(1, GraphEffort::Reduced, true);
    assert_eq!(update_kept.place_edges, 1, "{update_kept:?}");
    assert!(update_kept.window_edges <= 1, "{update_kept:?}");
    assert!(t_kept < 0.5e-3, "{t_kept} m");
}

/// A job sent without its pyramid (the node's worker too far behind,
/// `graph_max_jobs_in_flight`) and run with no alignment: the graph places its keyframe by
/// the tracked relative pose (the weak fallback edge), keeps its points, and the next full
/// job aligns to it as usual.
#[test]
fn an_unaligned_job_keeps_the_chain_at_the_tracked_pose() {
    let cfg = sequential(TrackerConfig::default());
    let mut optimiser = GraphOptimiser::new(camera(128, 96), cfg.clone());
    let poses: Vec<Pose> = (0..5)
        .map(|k| motion([2.0 * k as f64, 0.0, 0.0], [0.0; 3]))
        .collect();
    let mut parent = None;
    for (k, pose) in poses.iter().enumerate() {
        let mut job = job_at(k as u64, pose, *pose, parent, &cfg);
        let unaligned = k == 3;
        if unaligned {
            job.pyramid = crate::tracking::FramePyramid::default();
        }
        let before = optimiser.totals().fallback_edges;
        let (c, _) = optimiser.run(
            job,
            if unaligned {
                GraphEffort::Unaligned
            } else {
                GraphEffort::Full
            },
        );
        if unaligned {
            assert_eq!(c.update.window_edges, 0, "{:?}", c.update);
            assert_eq!(optimiser.totals().fallback_edges, before + 1);
            // Relative to its parent where the graph has it now (within microns of the
            // tracked pose: the alignments before moved the chain that little).
            let (_, t) = pose_error(&c.world_from_keyframe, pose);
            assert!(t < 1e-5, "placed {t} m from its tracked pose");
        } else if k > 0 {
            assert!(c.update.window_edges > 0, "keyframe {k}: {:?}", c.update);
        }
        parent = Some((k as u64, *pose));
    }
}

#[test]
fn a_warmed_up_tracker_tracks_exactly_as_a_fresh_one() {
    let cam = camera(128, 96);
    let plane = TexturedPlane::default();
    let cfg = sequential(TrackerConfig::default());
    let mut fresh = Tracker::new(cam, cfg.clone()).expect("valid");
    let mut warmed = Tracker::new(cam, cfg).expect("valid");
    warmed.warm_up().expect("warm-up");
    let step = motion([0.6, 0.3, 0.4], [0.004, -0.003, 0.002]);
    let mut gt = Pose::identity();
    for i in 0..10 {
        let (c, d) = render(&plane, &cam, &gt, 1.0, 0.0);
        let input = FrameInput {
            frame_index: i,
            timestamp_s: i as f64 * 0.04,
            color: &c,
            // Depth on every other frame, as a live tracker gets it.
            depth_m: (i % 2 == 0).then_some(&d),
        };
        let a = fresh.track(&input).expect("fresh");
        let b = warmed.track(&input).expect("warmed");
        assert_eq!(a.world_from_camera, b.world_from_camera, "frame {i}");
        assert_eq!(
            (a.status, a.is_keyframe, a.iterations, a.keyframe_index),
            (b.status, b.is_keyframe, b.iterations, b.keyframe_index),
            "frame {i}"
        );
        gt *= step;
    }
    assert_eq!(fresh.keyframe_poses(), warmed.keyframe_poses());
}

/// A camera that turns back: the constant-velocity prediction points the wrong way (frames
/// at 0, 3.5 and 7 mm, then back at 2 mm: predicted at 10.5). Aligned from the prediction,
/// the frame slides into a wrong minimum (RMS residual 41 grey levels; lost at this test's
/// 35, so that the plane's periodic texture need not be pushed further); aligned again from
/// the last pose (`retry_from_last_pose`), it holds, at the right pose.
#[test]
fn a_frame_lost_from_the_prediction_is_aligned_again_from_the_last_pose() {
    let cam = camera(160, 128);
    let plane = TexturedPlane::default();
    let poses: Vec<Pose> = [0.0, 3.5, 7.0, 2.0]
        .iter()
        .map(|&x| motion([x, 0.0, 0.0], [0.0, 0.0, 0.0]))
        .collect();
    let frames: Vec<_> = poses
        .iter()
        .map(|p| render(&plane, &cam, p, 1.0, 0.0))
        .collect();
    let run = |retry: Retry| {
        let mut config = sequential(TrackerConfig::default());
        config.retry_from_last_pose = retry != Retry::Off;
        config.retry_degraded = retry == Retry::Degraded;
        if matches!(retry, Retry::Off | Retry::Lost) {
            config.status.lost_rms_residual = 35.0;
        }
        config.fallback_keyframe = false;
        config.graph.enabled = false;
        config.keyframe = KeyframePolicy::FixedInterval { every: 1000 };
        let mut tracker = Tracker::new(cam, config).unwrap();
        let input = |i: usize| FrameInput {
            frame_index: i,
            timestamp_s: i as f64 * 0.033,
            color: &frames[i].0,
            depth_m: (i == 0).then_some(&frames[i].1),
        };
        assert!(tracker.track(&input(0)).unwrap().is_keyframe);
        for i in 1..3 {
            let r = tracker.track(&input(i)).unwrap();
            assert_eq!(r.status, TrackingStatus::Ok, "frame {i}: {r:?}");
            assert!(!r.retried);
        }
        let r = tracker.track(&input(3)).unwrap();
        (r, tracker.retries_held())
    };
    let (r, held) = run(Retry::Off);
    assert_eq!(r.status, TrackingStatus::Lost, "from the prediction: {r:?}");
    assert!(!r.retried && held == 0);
    let (r, held) = run(Retry::Lost);
    assert_eq!(r.status, TrackingStatus::Ok, "from the last pose: {r:?}");
    assert!(r.retried && held == 1);
    let (r_deg, t_m) = pose_error(&r.world_from_camera, &poses[3]);
    assert!(t_m < 1e-4 && r_deg < 0.05, "error {t_m} m, {r_deg} deg");
    // At the default thresholds the wrong minimum is only `Degraded`: retried too
    // (`retry_degraded`), it holds as well; without, the wrong pose is the frame's.
    let (r, held) = run(Retry::Degraded);
    assert_eq!(r.status, TrackingStatus::Ok, "from the last pose: {r:?}");
    assert!(r.retried && held == 1);
    assert!(pose_error(&r.world_from_camera, &poses[3]).1 < 1e-4);
    let (r, held) = run(Retry::LostOnly);
    assert_eq!(r.status, TrackingStatus::Degraded, "{r:?}");
    assert!(!r.retried && held == 0);
    assert!(pose_error(&r.world_from_camera, &poses[3]).1 > 1e-3);
}

/// Which frames `a_frame_lost_from_the_prediction_is_aligned_again_from_the_last_pose`
/// retries, at which `Lost` threshold.
#[derive(Clone, Copy, PartialEq)]
enum Retry {
    /// No retry, lost at an RMS residual of 35.
    Off,
    /// Lost frames retried, lost at 35.
    Lost,
    /// Lost frames retried, default thresholds.
    LostOnly,
    /// Lost and degraded frames retried, default thresholds.
    Degraded,
}
