//! Ground-truth self-consistency and behaviour tests of the generator, on small images.

use nalgebra::{Point3, Translation3, Vector3};

use super::*;
use crate::geometry::{Pose, TriangleMesh};
use crate::image::{DepthImage, sample_bilinear};

fn small(scene: SceneKind) -> SynthConfig {
    SynthConfig {
        scene,
        frames: 8,
        width: 96,
        height: 80,
        // Coarser texels than the default 0.2 mm keep the texture build fast in the dev
        // profile; geometry (what these tests check) is unchanged.
        texel_size_m: 0.0005,
        ..Default::default()
    }
}

/// Errors (metres) of frame `i`'s back-projected depth moved into frame `j` and compared with
/// frame `j`'s depth sampled bilinearly.
fn reprojection_errors(
    scene: &SynthScene,
    depth_i: &DepthImage,
    pose_i: &Pose,
    depth_j: &DepthImage,
    pose_j: &Pose,
) -> Vec<f64> {
    let cam = scene.camera();
    let j_from_i = pose_j.inverse() * pose_i;
    let mut errors = Vec::new();
    for v in 0..cam.height {
        for u in 0..cam.width {
            let z = depth_i.get(u, v);
            if !z.is_finite() {
                continue;
            }
            let p = j_from_i * Point3::from(cam.unproject(u as f64, v as f64, z as f64));
            let Some(uv) = cam.project(&p.coords) else {
                continue;
            };
            let Some(zj) = sample_smooth(depth_j, uv.x, uv.y) else {
                continue;
            };
            errors.push((zj - p.z).abs());
        }
    }
    errors
}

/// Bilinear depth at `(x, y)`, `None` when a neighbour is invalid or the four neighbours
/// straddle a depth discontinuity, where interpolating would mix two surfaces. A wall seen
/// at 80 degrees from the ray changes depth by `tan(80) / f = 10 %` per pixel at f = 58 px;
/// a fold's silhouette jumps by 25 % or more: 15 % separates them.
fn sample_smooth(depth: &DepthImage, x: f64, y: f64) -> Option<f64> {
    let (w, h) = depth.size();
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = ((x as u32).min(w - 2), (y as u32).min(h - 2));
    let n = [
        depth.get(x0, y0),
        depth.get(x0 + 1, y0),
        depth.get(x0, y0 + 1),
        depth.get(x0 + 1, y0 + 1),
    ];
    let lo = n.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = n.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if n.iter().any(|d| !d.is_finite()) || hi - lo > 0.15 * lo {
        return None;
    }
    sample_bilinear(depth, x, y).map(|d| d as f64)
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn check_consistency(kind: SceneKind) {
    let scene = SynthScene::new(&small(kind)).expect("valid config");
    let mut buffers = SynthBuffers::default();
    let f0 = scene.render(0, &mut buffers).expect("renders").clone();
    assert_eq!(
        f0.world_from_camera,
        Pose::identity(),
        "frame 0 defines the world"
    );
    let f4 = scene.render(4, &mut buffers).expect("renders").clone();
    let mut errors = reprojection_errors(
        &scene,
        &f0.depth_m,
        &f0.world_from_camera,
        &f4.depth_m,
        &f4.world_from_camera,
    );
    let valid = errors.len();
    assert!(
        valid > 96 * 80 / 2,
        "{kind:?}: only {valid} pixels reproject into frame 4"
    );
    // Errors above 1 mm are occlusions (a fold hides what frame 0 saw); they must be rare.
    let occluded = errors.iter().filter(|e| **e > 1e-3).count();
    assert!(
        occluded * 20 < valid,
        "{kind:?}: {occluded} of {valid} pixels disagree by > 1 mm"
    );
    errors.retain(|e| *e <= 1e-3);
    let m = median(&mut errors);
    eprintln!(
        "{kind:?}: median |error| {:.5} mm over {} pixels, {occluded} occluded",
        m * 1e3,
        errors.len()
    );
    // The depth is exact up to f32 rounding; what remains is bilinear interpolation of z
    // between pixel centres (z is not affine in the image), far below 0.05 mm.
    assert!(m < 5e-5, "{kind:?}: median reprojection error {m} m");
}

#[test]
fn tube_ground_truth_is_self_consistent() {
    check_consistency(SceneKind::Tube);
}

#[test]
fn surface_ground_truth_is_self_consistent() {
    check_consistency(SceneKind::Surface);
}

/// The nearest intersection of the ray `t * dir` (t > 0, from the origin) with the mesh
/// triangles, in camera coordinates (Moller-Trumbore).
fn nearest_hit(mesh: &TriangleMesh, camera_from_world: &Pose, dir: &Vector3<f64>) -> Option<f64> {
    let mut best: Option<f64> = None;
    for tri in &mesh.triangles {
        let [a, b, c] = tri.map(|i| {
            let v = mesh.vertices[i as usize];
            (camera_from_world * Point3::new(v[0] as f64, v[1] as f64, v[2] as f64)).coords
        });
        let (e1, e2) = (b - a, c - a);
        let p = dir.cross(&e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-18 {
            continue;
        }
        let s = -a;
        let u = s.dot(&p) / det;
        if !(-1e-9..=1.0 + 1e-9).contains(&u) {
            continue;
        }
        let q = s.cross(&e1);
        let v = dir.dot(&q) / det;
        if v < -1e-9 || u + v > 1.0 + 1e-9 {
            continue;
        }
        let t = e2.dot(&q) / det;
        if t > 0.0 && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    }
    best
}

#[test]
fn rendered_depth_is_the_nearest_mesh_surface() {
    let config = SynthConfig {
        frames: 3,
        width: 48,
        height: 40,
        ..small(SceneKind::Tube)
    };
    let scene = SynthScene::new(&config).expect("valid config");
    let mut buffers = SynthBuffers::default();
    let frame = scene.render(2, &mut buffers).expect("renders").clone();
    let mut seen = vec![false; scene.mesh().triangles.len()];
    for &t in &frame.visible_triangles {
        seen[t as usize] = true;
    }
    let gt = scene.mesh_subset(&seen).expect("one flag per triangle");
    assert_eq!(gt.triangles.len(), frame.visible_triangles.len());
    let cam = scene.camera();
    let camera_from_world = frame.world_from_camera.inverse();
    let mut checked = 0;
    for v in (1..cam.height).step_by(6) {
        for u in (1..cam.width).step_by(6) {
            let z = frame.depth_m.get(u, v) as f64;
            let dir = Vector3::new(
                (u as f64 - cam.cx) / cam.fx,
                (v as f64 - cam.cy) / cam.fy,
                1.0,
            );
            // Against the whole scene mesh: the depth is the *nearest* surface (occlusion is
            // right), and against the seen GT mesh: that surface is in the GT mesh.
            let whole = nearest_hit(scene.mesh(), &camera_from_world, &dir)
                .expect("the tube surrounds the camera");
            let part =
                nearest_hit(&gt, &camera_from_world, &dir).expect("the GT mesh covers every pixel");
            // f32 vertices and depth: 1e-5 relative is a few ulps at these depths.
            assert!(
                (z - whole).abs() < 1e-5 * whole,
                "pixel ({u}, {v}): depth {z}, mesh {whole}"
            );
            assert!(
                (z - part).abs() < 1e-5 * part,
                "pixel ({u}, {v}): depth {z}, GT mesh {part}"
            );
            checked += 1;
        }
    }
    assert!(checked >= 40);
    assert!(matches!(
        scene.mesh_subset(&seen[1..]),
        Err(SynthError::SeenLength { .. })
    ));
}

#[test]
fn deterministic_for_a_seed_and_thread_count() {
    let config = small(SceneKind::Surface);
    let a = SynthScene::new(&config).expect("valid");
    let b = SynthScene::new(&config).expect("valid");
    let mut par = SynthBuffers::new(true);
    let mut seq = SynthBuffers::new(false);
    let fa = a.render(3, &mut par).expect("renders").clone();
    let fb = b.render(3, &mut seq).expect("renders").clone();
    assert_eq!(
        fa.color, fb.color,
        "same seed, same bytes (1 thread or many)"
    );
    assert_eq!(
        fa.depth_m
            .data()
            .iter()
            .map(|d| d.to_bits())
            .collect::<Vec<_>>(),
        fb.depth_m
            .data()
            .iter()
            .map(|d| d.to_bits())
            .collect::<Vec<_>>()
    );
    assert_eq!(fa.world_from_camera, fb.world_from_camera);
    let other = SynthScene::new(&SynthConfig { seed: 2, ..config }).expect("valid");
    let fc = other.render(3, &mut par).expect("renders");
    assert_ne!(fa.color, fc.color, "another seed, another sequence");
    assert_ne!(fa.world_from_camera, fc.world_from_camera);
}

#[test]
fn config_validation() {
    let bad = |c: SynthConfig| match SynthScene::new(&c) {
        Err(SynthError::InvalidConfig { field, .. }) => field,
        other => panic!("expected an invalid config, got {:?}", other.map(|_| ())),
    };
    let ok = small(SceneKind::Tube);
    assert_eq!(
        bad(SynthConfig {
            frames: 0,
            ..ok.clone()
        }),
        "frames"
    );
    assert_eq!(
        bad(SynthConfig {
            width: 0,
            ..ok.clone()
        }),
        "width"
    );
    assert_eq!(
        bad(SynthConfig {
            height: 0,
            ..ok.clone()
        }),
        "height"
    );
    assert_eq!(
        bad(SynthConfig {
            stereo_baseline_m: -0.001,
            ..ok.clone()
        }),
        "stereo_baseline_m"
    );
    assert_eq!(
        bad(SynthConfig {
            fps: f64::NAN,
            ..ok.clone()
        }),
        "fps"
    );
    assert_eq!(
        bad(SynthConfig {
            noise_sigma: -1.0,
            ..ok.clone()
        }),
        "noise_sigma"
    );
    assert_eq!(
        bad(SynthConfig {
            frames: 10_000_000,
            ..ok.clone()
        }),
        "frames"
    );
    let mut t = ok.clone();
    t.tube.fold_amplitude_m = 0.05;
    assert_eq!(bad(t), "tube.fold_amplitude_m");
    let err = SynthScene::new(&SynthConfig {
        frames: 0,
        ..ok.clone()
    })
    .expect_err("invalid");
    assert!(err.to_string().contains("frames = 0"), "{err}");
    // Serde: defaults fill missing fields, unknown fields are rejected.
    let parsed: SynthConfig =
        serde_json::from_str(r#"{"frames": 5, "scene": "surface"}"#).expect("parses");
    assert_eq!(
        (parsed.frames, parsed.scene, parsed.width),
        (5, SceneKind::Surface, 320)
    );
    assert!(serde_json::from_str::<SynthConfig>(r#"{"frame": 5}"#).is_err());
    let scene = SynthScene::new(&ok).expect("valid");
    let mut buffers = SynthBuffers::default();
    assert!(matches!(
        scene.render(8, &mut buffers),
        Err(SynthError::FrameOutOfRange {
            index: 8,
            frames: 8
        })
    ));
}

#[test]
fn stereo_disparity_is_fx_baseline_over_depth() {
    let baseline_m = 0.005;
    let config = SynthConfig {
        stereo_baseline_m: baseline_m,
        ..small(SceneKind::Surface)
    };
    let scene = SynthScene::new(&config).expect("valid");
    let mut buffers = SynthBuffers::default();
    let frame = scene.render(1, &mut buffers).expect("renders");
    let right = frame.right_depth_m.as_ref().expect("stereo");
    assert!(frame.right_color.is_some());
    let cam = scene.camera();
    let mut errors = Vec::new();
    for v in 0..cam.height {
        for u in 0..cam.width {
            let z = frame.depth_m.get(u, v) as f64;
            if !z.is_finite() {
                continue;
            }
            // Rectified pair: the same row, shifted left by the disparity fx * B / Z.
            let ur = u as f64 - cam.fx * baseline_m / z;
            if let Some(zr) = sample_bilinear(right, ur, v as f64).filter(|d| d.is_finite()) {
                errors.push((zr as f64 - z).abs());
            }
        }
    }
    assert!(errors.len() > 96 * 80 / 2);
    // A wrong disparity of a pixel on this sloped surface changes the depth by ~0.1 mm.
    let m = median(&mut errors);
    assert!(m < 2e-5, "median depth difference at the disparity {m} m");
}

#[test]
fn co_located_light_brightens_as_the_camera_approaches() {
    let mut config = SynthConfig {
        noise_sigma: 0.0,
        specular: 0.0,
        exposure: 0.3,
        ..small(SceneKind::Surface)
    };
    config.surface.bump_amplitude_m = 0.0;
    let centre_mean = |config: &SynthConfig, advance_m: f64| {
        let scene = SynthScene::new(config).expect("valid");
        let pose = Pose::identity() * Translation3::new(0.0, 0.0, advance_m);
        let mut buffers = SynthBuffers::default();
        let f = scene
            .render_at(0, 0.0, &pose, &mut buffers)
            .expect("renders");
        let mut sum = 0.0;
        let mut n = 0.0;
        for v in 30..50 {
            for u in 38..58 {
                let [r, g, b] = f.color.get(u, v);
                sum += r as f64 + g as f64 + b as f64;
                n += 3.0;
            }
        }
        sum / n
    };
    let far = centre_mean(&config, 0.0);
    let near = centre_mean(&config, 0.03);
    // Moving 30 of the 80 mm closer raises the irradiance 2.5x (inverse square): about 1.5x in
    // grey levels after the 1/2.2 gamma. Require a clear increase.
    assert!(near > 1.25 * far, "near {near} vs far {far}");
    config.light = LightMode::Ambient;
    let far = centre_mean(&config, 0.0);
    let near = centre_mean(&config, 0.03);
    // Ambient light: the mean albedo of a different patch of the same texture.
    assert!(
        (near - far).abs() < 0.1 * far,
        "ambient: near {near} vs far {far}"
    );
}

#[test]
fn black_border_and_breathing() {
    let config = SynthConfig {
        black_border: true,
        deform: true,
        ..small(SceneKind::Tube)
    };
    let scene = SynthScene::new(&config).expect("valid");
    let rigid = SynthScene::new(&SynthConfig {
        deform: false,
        ..config.clone()
    })
    .expect("valid");
    let mut buffers = SynthBuffers::default();
    let f0 = scene.render(0, &mut buffers).expect("renders").clone();
    // The left 10 % is border: no depth, dark pixels (noise only).
    for v in 0..80 {
        for u in 0..9 {
            assert!(f0.depth_m.get(u, v).is_nan());
            assert!(f0.color.get(u, v).iter().all(|&c| c < 16));
        }
    }
    assert!(f0.depth_m.get(48, 79).is_nan(), "curved bottom edge");
    assert!(f0.depth_m.get(48, 40).is_finite());
    // Breathing is zero at t = 0 and moves the surface later; the GT mesh is the rest state.
    let r0 = rigid.render(0, &mut buffers).expect("renders").clone();
    assert_eq!(
        f0.depth_m
            .data()
            .iter()
            .map(|d| d.to_bits())
            .collect::<Vec<_>>(),
        r0.depth_m
            .data()
            .iter()
            .map(|d| d.to_bits())
            .collect::<Vec<_>>()
    );
    let t = 1.0; // a quarter of the 4 s breathing period: the largest displacement
    let pose = scene.world_from_camera(0).expect("frame 0");
    let moved = scene
        .render_at(0, t, &pose, &mut buffers)
        .expect("renders")
        .clone();
    let still = rigid
        .render_at(0, t, &pose, &mut buffers)
        .expect("renders")
        .clone();
    let mut diffs: Vec<f64> = moved
        .depth_m
        .data()
        .iter()
        .zip(still.depth_m.data())
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .map(|(a, b)| (a - b).abs() as f64)
        .collect();
    let m = median(&mut diffs);
    // Displacements of 0.5-1 mm along the normal, seen at an angle: a few tenths of a mm.
    assert!(m > 1e-4 && m < 3e-3, "median breathing depth change {m} m");
}

#[test]
fn parameters_json_records_the_config() {
    let scene = SynthScene::new(&small(SceneKind::Tube)).expect("valid");
    let json = scene.parameters_json();
    assert_eq!(json["config"]["frames"], 8);
    assert_eq!(json["config"]["scene"], "tube");
    assert!(json["derived"]["fold_phase"].is_number());
    let back: SynthConfig = serde_json::from_value(json["config"].clone()).expect("round trip");
    assert_eq!(&back, scene.config());
}
