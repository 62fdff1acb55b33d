//! The command line: errors name the file and what was expected, with a failure exit code.

use super::kit::{self, edam, run, text};

#[test]
fn info_on_a_missing_folder_fails_clearly() {
    let out = run(edam().args(["info", "/nonexistent/edam-data"]));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/edam-data") && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn info_on_an_empty_folder_names_the_layouts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = run(edam().arg("info").arg(dir.path()));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("rgb.txt") && err.contains("image01"), "{err}");
}

/// `edam track-live` runs the tracker node's core with skipped images, late depth and late
/// graph corrections: on the synthetic tube it tracks every image it is given, anchors from
/// late depth, adopts corrections, and its poses match the ground truth.
#[test]
fn track_live_tracks_with_late_depth_and_skipped_images() {
    let dir = tempfile::tempdir().expect("temp dir");
    let seq = kit::synth_sequence(dir.path(), 40);
    let traj = dir.path().join("live.txt");
    let out = kit::run(
        kit::edam()
            .args(["track-live", "--dataset"])
            .arg(&seq)
            .args([
                "--depth-latency-frames",
                "4",
                "--track-every",
                "2",
                "--graph",
                "true",
                "--json",
                "--out",
            ])
            .arg(&traj),
    );
    assert!(out.status.success(), "{}", kit::text(&out));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON summary");
    assert_eq!(s["images"], 40, "{s}");
    assert_eq!(s["tracked"], 20, "{s}");
    assert_eq!(s["skipped"], 20, "{s}");
    assert_eq!(s["lost"], 0, "{s}");
    assert!(s["keyframes"].as_u64() >= Some(3), "{s}");
    assert!(s["corrections"].as_u64() >= Some(2), "{s}");
    // Poses start once late depth anchored the map: all but the first few tracked images.
    let poses = s["poses"].as_u64().expect("poses");
    assert!((15..=20).contains(&poses), "{s}");
    let eval = kit::run(
        kit::edam()
            .args(["eval", "traj", "--json", "--gt"])
            .arg(seq.join("groundtruth.txt"))
            .arg("--est")
            .arg(&traj),
    );
    assert!(eval.status.success(), "{}", kit::text(&eval));
    let e: serde_json::Value = serde_json::from_slice(&eval.stdout).expect("JSON");
    assert_eq!(e["metrics"]["matched"].as_u64(), Some(poses), "{e}");
    let ate_mm = e["ate_rmse_mm"].as_f64().expect("ATE");
    assert!(ate_mm < 0.3, "ATE {ate_mm} mm");
}

/// Bad arguments of `edam track-live` are refused with the argument named.
#[test]
fn track_live_refuses_bad_arguments() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = kit::run(
        kit::edam()
            .args(["track-live", "--dataset"])
            .arg(dir.path())
            .args(["--track-every", "0"]),
    );
    assert!(!out.status.success());
    assert!(
        kit::text(&out).contains("--track-every 0"),
        "{}",
        kit::text(&out)
    );
}

/// `edam render --dataset --frame` draws the four panels at the asked size, falls back to the
/// nearest frame with a pose, and names what is missing.
#[test]
fn render_draws_the_four_panels_of_a_tracked_frame() {
    let dir = tempfile::tempdir().expect("temp dir");
    let seq = kit::synth_sequence(dir.path(), 6);
    // The ground truth as the "estimate", without frame 3's pose.
    let gt = std::fs::read_to_string(seq.join("groundtruth.txt")).expect("groundtruth");
    let poses: Vec<&str> = gt.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(poses.len(), 6);
    let traj = dir.path().join("traj.txt");
    let kept: Vec<&str> = poses
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 3)
        .map(|(_, l)| *l)
        .collect();
    std::fs::write(&traj, kept.join("\n") + "\n").expect("write trajectory");
    let png = dir.path().join("panels.png");
    let render = |frame: &str, depth: &str| {
        kit::run(
            kit::edam()
                .arg("render")
                .arg(seq.join("mesh_gt.ply"))
                .arg("--trajectory")
                .arg(&traj)
                .args([
                    "--width",
                    "320",
                    "--frame",
                    frame,
                    "--depth",
                    depth,
                    "--dataset",
                ])
                .arg(&seq)
                .arg("--out")
                .arg(&png),
        )
    };
    let out = render("3", "gt");
    assert!(out.status.success(), "{}", kit::text(&out));
    assert!(
        kit::text(&out).contains("frame 2 drawn"),
        "{}",
        kit::text(&out)
    );
    let img = image::open(&png).expect("a PNG").to_rgb8();
    // Panels 160 wide, as high as the 320x256 frames' aspect: 128; a 4-pixel gap.
    assert_eq!(img.dimensions(), (2 * 160 + 4, 2 * 128 + 4));
    let out = render("3", "/nonexistent/depth");
    assert_eq!(out.status.code(), Some(1), "{}", kit::text(&out));
    assert!(
        kit::text(&out).contains("--depth /nonexistent/depth: expected gt or a folder"),
        "{}",
        kit::text(&out)
    );
}

/// `edam track` with a config made for the node (`graph.on_worker: true`, the graph on the
/// node's worker thread) runs the graph's jobs itself: offline there is no worker, and such a
/// config once tracked with no graph at all.
#[test]
fn track_runs_the_graph_of_a_worker_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    let seq = kit::synth_sequence(dir.path(), 30);
    let config = dir.path().join("worker.json");
    std::fs::write(&config, r#"{"graph": {"on_worker": true}}"#).expect("config");
    let report = dir.path().join("track.json");
    let out = run(edam()
        .args(["track", "--dataset"])
        .arg(&seq)
        .arg("--config-json")
        .arg(&config)
        .arg("--json")
        .arg(&report)
        .arg("--out")
        .arg(dir.path().join("traj.txt")));
    assert!(out.status.success(), "{}", text(&out));
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).expect("report")).expect("JSON");
    assert_eq!(doc["config"]["graph"]["on_worker"], true, "{doc:#}");
    let graph = &doc["graph"];
    let keyframes = graph["keyframes"].as_u64().unwrap_or(0);
    assert!(keyframes >= 2, "{graph}");
    // Every keyframe after the first is aligned to the one before.
    assert!(
        graph["window_edges"].as_u64().unwrap_or(0) + 1 >= keyframes,
        "{graph}"
    );
}
