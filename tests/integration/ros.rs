//! The ROS 2 node set over real DDS between real processes, each test in its own
//! loopback-only network namespace (see `kit::netns`).

// Helpers outside #[test] functions unwrap too: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::kit::{self, Proc, ate_mm, edam, netns, node, run, text, wait_exit};

fn write_params(dir: &Path, extra_fusion: &str) -> PathBuf {
    let p = dir.join("params.yaml");
    let d = dir.display();
    let text = format!(
        "depth:\n  ros__parameters:\n    source: topic\n\
         tracker:\n  ros__parameters:\n    trajectory_out: {d}/traj.txt\n\
         fusion:\n  ros__parameters:\n    mesh_out: {d}/mesh.ply\n    snapshot_path: {d}/map.edamsnap\n{extra_fusion}"
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn replay(seq: &Path, dir: &Path, extra: &[&str]) -> Proc {
    let mut cmd = edam();
    cmd.arg("replay")
        .arg(seq)
        .args([
            "--with-depth",
            "--localhost",
            "--wait-for-subscribers",
            "2",
            "--json",
        ])
        .args(extra);
    Proc::spawn("replay", cmd, &dir.join("replay.log"))
}

/// A counter from a node's final summary line. Strict: the nodes declare their counters, so
/// a missing one is a typo or a counter that no longer exists, not a zero.
fn counter(log: &str, key: &str) -> u64 {
    kit::summary_counter(log, key)
        .unwrap_or_else(|| panic!("no counter {key} in the node's summary:\n{log}"))
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = run(edam().args(args));
    assert!(out.status.success(), "{}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Mesh accuracy and completeness, the mesh anchored by the trajectory it was built with (the
/// tracker's world starts at its first keyframe, which under load is not always frame 0).
fn mesh_metrics(seq: &Path, mesh: &Path, trajectory: &Path) -> (f64, f64) {
    let gt = seq.join("mesh_gt.ply");
    let v = eval_json(&[
        "eval",
        "mesh",
        "--gt",
        gt.to_str().unwrap(),
        "--est",
        mesh.to_str().unwrap(),
        "--gt-trajectory",
        seq.join("groundtruth.txt").to_str().unwrap(),
        "--est-trajectory",
        trajectory.to_str().unwrap(),
        "--json",
    ]);
    (
        v["accuracy_mean_mm"].as_f64().unwrap(),
        v["completeness"].as_f64().unwrap(),
    )
}

#[test]
fn pipeline_tracks_and_maps_a_synthetic_sequence_over_dds() {
    if !netns::enter(
        module_path!(),
        "pipeline_tracks_and_maps_a_synthetic_sequence_over_dds",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = run(edam()
        .args([
            "bench",
            "pipeline",
            "--no-isolate",
            "--frames",
            "90",
            "--width",
            "320",
            "--height",
            "256",
            "--json",
            "--out",
        ])
        .arg(dir.path()));
    assert!(out.status.success(), "{}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("{r:#}");
    let images = r["images"].as_f64().unwrap();
    assert_eq!(images, 90.0);
    // Every image gets a pose over DDS but those the tracker counts as before its first
    // keyframe or skipped for overload (a loaded machine), and at most one in flight.
    let tracker = |key: &str| -> f64 {
        r["status"]["edam/tracker"][key]
            .as_str()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("the tracker's status has no {key}: {r}"))
    };
    let accounted =
        r["poses"].as_f64().unwrap() + tracker("initialising") + tracker("images_skipped_overload");
    assert!(accounted + 1.0 >= images, "{r}");
    assert!(r["poses"].as_f64().unwrap() >= 0.75 * images, "{r}");
    let ate = r["trajectory_metrics"]["ate_rmse_mm"].as_f64().unwrap();
    assert!(ate < 0.5, "ATE {ate} mm");
    let acc = r["mesh_metrics"]["accuracy_mean_mm"].as_f64().unwrap();
    let comp = r["mesh_metrics"]["completeness"].as_f64().unwrap();
    assert!(
        acc < 0.2 && comp > 0.85,
        "mesh accuracy {acc} mm, completeness {comp}"
    );
    assert!(
        r["chunks"].as_u64().unwrap() > 5 && r["triangles"].as_u64().unwrap() > 1000,
        "{r}"
    );
    assert_eq!(r["invalid_chunks"].as_u64(), Some(0));
    // Loose bounds: a debug build on two shared cores; the benchmark reports the real figure.
    let p99 = r["image_to_pose_ms_p99"].as_f64().unwrap();
    assert!(p99 > 0.0 && p99 < 500.0, "image-to-pose p99 {p99} ms");
    // Strict: every node declares its counters, so a missing key is a typo or a counter
    // that no longer exists, not a zero.
    let count = |node: &str, key: &str| -> u64 {
        r["status"][node][key]
            .as_str()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("the status of {node} has no {key}: {r}"))
    };
    let keyframes = count("edam/tracker", "keyframes");
    assert!(keyframes >= 5, "{r}");
    // Depth on demand: the tracker asked, and the depth node ran about once per keyframe
    // (no depth frame is computed only to be dropped as stale).
    let published = count("edam/depth", "published");
    assert!(count("edam/tracker", "depth_requests") >= keyframes, "{r}");
    assert!(count("edam/depth", "requests") > 0, "{r}");
    // Images nobody asked depth for are counted as such, not as "busy".
    assert!(count("edam/depth", "skipped_not_requested") > 0, "{r}");
    assert!(
        published >= keyframes && published <= keyframes + 2,
        "depth published {published} for {keyframes} keyframes\n{r}"
    );
    assert!(count("edam/tracker", "dropped_stale") <= 2, "{r}");
}

/// Triangles of a binary PLY written by edam (`element face N` in its header).
fn ply_faces(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(2048)]).into_owned();
    head.lines()
        .find_map(|l| l.strip_prefix("element face "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{}: no face count in the header", path.display()))
}

#[test]
fn a_late_viewer_gets_the_whole_map_on_sim_time_and_nothing_is_built_for_nobody() {
    if !netns::enter(
        module_path!(),
        "a_late_viewer_gets_the_whole_map_on_sim_time_and_nothing_is_built_for_nobody",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 60);
    let params = write_params(d, "    marker_period_s: 0.2\n");
    // On simulated time from the replay's /clock (which starts at 0 s), so the stamps of
    // what the nodes make themselves (chunks) must be in the sequence's time, not the wall's.
    let text = std::fs::read_to_string(&params).unwrap();
    std::fs::write(
        &params,
        format!("/**:\n  ros__parameters:\n    use_sim_time: true\n{text}"),
    )
    .unwrap();
    let _depth = node("depth", &params, d, "");
    let mut tracker = node("tracker", &params, d, "");
    let mut fusion = node("fusion", &params, d, "");
    // The whole sequence is mapped while no one subscribes to the chunks or the marker.
    let mut rep = replay(&seq, d, &[]);
    assert_eq!(wait_exit(&mut rep, 90.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(1500));
    // Then a viewer joins.
    let probe = edam::ros::probe::Probe::start(edam::ros::context::NetworkSettings::loopback(0))
        .expect("probe");
    std::thread::sleep(Duration::from_millis(4000));
    let report = probe.finish().expect("probe report");
    assert_eq!(fusion.stop(20.0), Some(0), "{}", fusion.log_text());
    assert_eq!(tracker.stop(20.0), Some(0));
    let log = fusion.log_text();
    assert!(counter(&log, "keyframes_fused") > 3, "{log}");
    assert!(counter(&log, "chunks_unsent_no_subscriber") > 0, "{log}");
    assert_eq!(counter(&log, "markers_published"), 0, "{log}");
    let republished = counter(&log, "chunks_republished_for_new_subscribers");
    assert!(republished > 5, "{log}");
    // What the late viewer holds is the map: every current chunk, and the same triangles as
    // the mesh the node wrote at exit.
    eprintln!(
        "late viewer: {} chunks, {} triangles; the node re-sent {republished} chunks, left {} unsent",
        report.chunks.len(),
        report.triangles(),
        counter(&log, "chunks_unsent_no_subscriber")
    );
    assert_eq!(report.invalid_chunks, 0);
    assert_eq!(report.chunks.len() as u64, republished, "{log}");
    // 60 frames at 30 Hz: the replay's clock ends near 2 s; the wall clock is ~1.8e9 s.
    for c in report.chunks.values() {
        let t = c.header.stamp.sec as f64 + c.header.stamp.nanosec as f64 * 1e-9;
        assert!(
            (0.5..10.0).contains(&t),
            "chunk stamped {t} s: not on /clock time"
        );
    }
    assert_eq!(report.triangles(), ply_faces(&d.join("mesh.ply")), "{log}");
}

#[test]
fn fusion_killed_mid_stream_resumes_from_its_snapshot() {
    if !netns::enter(
        module_path!(),
        "fusion_killed_mid_stream_resumes_from_its_snapshot",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 150);
    let params = write_params(d, "    snapshot_period_s: 0.3\n");
    let _depth = node("depth", &params, d, "");
    let mut tracker = node("tracker", &params, d, "");
    let mut fusion = node("fusion", &params, d, "");
    let mut rep = replay(&seq, d, &[]);
    // Let it fuse for a while, then crash it (no chance to save anything at exit).
    assert!(
        tracker.wait_for_log("tracking (map epoch", 60.0),
        "{}",
        tracker.log_text()
    );
    std::thread::sleep(Duration::from_millis(2000));
    fusion.kill();
    assert!(
        d.join("map.edamsnap").is_file(),
        "no snapshot before the crash"
    );
    let mut fusion2 = node("fusion", &params, d, "2");
    assert!(
        fusion2.wait_for_log("resuming from snapshot", 20.0),
        "{}",
        fusion2.log_text()
    );
    assert_eq!(wait_exit(&mut rep, 60.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(fusion2.stop(20.0), Some(0), "{}", fusion2.log_text());
    assert_eq!(tracker.stop(20.0), Some(0));
    let log = fusion2.log_text();
    assert!(counter(&log, "keyframes_fused") > 3, "{log}");
    // The final mesh covers the whole sequence: before and after the crash.
    let (acc, comp) = mesh_metrics(&seq, &d.join("mesh.ply"), &d.join("traj.txt"));
    eprintln!("after a fusion crash: accuracy {acc:.4} mm, completeness {comp:.3}");
    assert!(
        acc < 0.2 && comp > 0.85,
        "accuracy {acc} mm, completeness {comp}"
    );
}

#[test]
fn tracker_killed_mid_stream_reinitialises_and_says_so() {
    if !netns::enter(
        module_path!(),
        "tracker_killed_mid_stream_reinitialises_and_says_so",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 150);
    let params = write_params(d, "");
    let _depth = node("depth", &params, d, "");
    let mut tracker = node("tracker", &params, d, "");
    let mut fusion = node("fusion", &params, d, "");
    let mut rep = replay(&seq, d, &[]);
    assert!(
        tracker.wait_for_log("tracking (map epoch", 60.0),
        "{}",
        tracker.log_text()
    );
    std::thread::sleep(Duration::from_millis(1500));
    tracker.kill();
    // Epochs come from the wall clock in seconds: make sure the new one differs.
    std::thread::sleep(Duration::from_millis(1100));
    let mut tracker2 = node("tracker", &params, d, "2");
    assert!(
        tracker2.wait_for_log("waiting for camera_info and depth", 20.0),
        "{}",
        tracker2.log_text()
    );
    assert!(
        tracker2.wait_for_log("tracking (map epoch", 20.0),
        "{}",
        tracker2.log_text()
    );
    assert_eq!(wait_exit(&mut rep, 60.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(tracker2.stop(20.0), Some(0));
    assert_eq!(fusion.stop(20.0), Some(0));
    let tlog = tracker2.log_text();
    assert!(
        counter(&tlog, "ok") > 10 && counter(&tlog, "keyframes") > 2,
        "{tlog}"
    );
    let flog = fusion.log_text();
    assert!(flog.contains("starting a new map"), "{flog}");
    assert!(counter(&flog, "new_maps") == 1, "{flog}");
    // The new map is consistent in its own frame: the re-initialised trajectory still
    // matches the ground truth up to the SE(3) alignment.
    let ate = ate_mm(&seq, &d.join("traj.txt"));
    assert!(ate < 0.5, "ATE after re-initialisation {ate} mm");
}

#[test]
fn lossy_link_and_malformed_messages_are_counted_and_survived() {
    if !netns::enter(
        module_path!(),
        "lossy_link_and_malformed_messages_are_counted_and_survived",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 120);
    let params = write_params(d, "");
    // Uncapped depth on every image (not only on the tracker's requests), so that the depth
    // node gets to (and refuses) some of the bad images rather than sleeping past them.
    let text = std::fs::read_to_string(&params).unwrap();
    std::fs::write(
        &params,
        text.replace(
            "source: topic\n",
            "source: topic\n    max_rate_hz: 0.0\n    on_demand: false\n",
        ),
    )
    .unwrap();
    let mut depth = node("depth", &params, d, "");
    let mut tracker = node("tracker", &params, d, "");
    let mut fusion = node("fusion", &params, d, "");
    // Seed 1 keeps frame 0. The map frame is the first keyframe's camera frame and the mesh is
    // scored in the ground truth's frame (frame 0's) without alignment; seed 3, which drops
    // frames 0 and 1, anchors the map at frame 2, correctly, 1 mm away from it.
    let mut rep = replay(
        &seq,
        d,
        &[
            "--drop-fraction",
            "0.2",
            "--seed",
            "1",
            "--inject-faults-every",
            "10",
        ],
    );
    assert_eq!(wait_exit(&mut rep, 90.0), 0, "{}", rep.log_text());
    let report: serde_json::Value =
        serde_json::from_str(rep.log_text().lines().last().unwrap()).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    kit::stop_cleanly(&mut [&mut depth, &mut tracker, &mut fusion]);
    let (t, f, dl) = (tracker.log_text(), fusion.log_text(), depth.log_text());
    let dropped = report["dropped"].as_u64().unwrap();
    assert!((12..=36).contains(&dropped), "{report}");
    // The tracker saw the surviving images and every kind of bad input, counted and dropped.
    assert!(counter(&t, "malformed_images") >= 20, "{t}");
    assert!(counter(&t, "dropped_wrong_size") >= 5, "{t}");
    assert!(counter(&t, "malformed_camera_info") >= 5, "{t}");
    assert!(counter(&t, "malformed_depth") >= 10, "{t}");
    assert!(counter(&f, "malformed_keyframes") >= 10, "{f}");
    // The depth node pairs the newest image with its depth: on a loaded machine most bad
    // images are superseded before it gets to them (skipped busy; CI once saw 2 refused and 36
    // skipped of 131), the rest are refused; every image is accounted for (up to the pairing
    // window, 8, may still wait for their depth at the stop) and the bad camera infos counted.
    let outcomes = [
        "published",
        "refused",
        "skipped_busy",
        "skipped_not_requested",
        "skipped_no_subscriber",
        "dropped_no_camera_info",
    ]
    .iter()
    .map(|k| counter(&dl, k))
    .sum::<u64>();
    let images = counter(&dl, "images");
    assert!(
        counter(&dl, "refused") >= 1
            && outcomes <= images
            && outcomes + 8 >= images
            && counter(&dl, "malformed_camera_info") >= 10,
        "{dl}"
    );
    assert!(
        t.contains("malformed image dropped"),
        "the tracker says what it dropped"
    );
    // And it kept tracking: a pose for most images that arrived.
    // (Images skipped for overload are the tracker's choice on a loaded machine, not losses.)
    let tracked = counter(&t, "ok") + counter(&t, "degraded");
    assert!(
        tracked + counter(&t, "images_skipped_overload") > 70 && tracked > 50,
        "{t}"
    );
    let ate = ate_mm(&seq, &d.join("traj.txt"));
    eprintln!(
        "ATE {ate} mm; keyframes {}, carried {}",
        counter(&t, "keyframes"),
        counter(&t, "keyframes_carried")
    );
    assert!(ate < 0.5, "ATE with 20 % loss and faults: {ate} mm");
    let (acc, comp) = mesh_metrics(&seq, &d.join("mesh.ply"), &d.join("traj.txt"));
    assert!(acc < 0.2 && comp > 0.8, "mesh {acc} mm {comp}");
}

#[test]
fn environment_and_bad_parameters_are_refused_before_joining_the_network() {
    // No DDS socket is opened: every case fails at validation.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.yaml");
    std::fs::write(
        &bad,
        "fusion:\n  ros__parameters:\n    tsdf:\n      voxel_size_m: 0.0\n",
    )
    .unwrap();
    let out = run(edam().args(["node", "fusion", "--params"]).arg(&bad));
    assert!(!out.status.success());
    assert!(text(&out).contains("voxel_size_m"), "{}", text(&out));
    std::fs::write(&bad, "tracker:\n  ros__parameters:\n    levelz: 3\n").unwrap();
    let out = run(edam().args(["node", "tracker", "--params"]).arg(&bad));
    assert!(
        !out.status.success() && text(&out).contains("levelz"),
        "{}",
        text(&out)
    );
    let out = run(edam()
        .args(["node", "tracker", "--params"])
        .arg(dir.path().join("missing.yaml")));
    assert!(
        !out.status.success() && text(&out).contains("missing.yaml"),
        "{}",
        text(&out)
    );
    let out = run(edam()
        .args(["node", "tracker", "--params", "config/edam.yaml"])
        .current_dir(kit::repo_root())
        .env("ROS_DOMAIN_ID", "999"));
    assert!(
        !out.status.success() && text(&out).contains("ROS_DOMAIN_ID"),
        "{}",
        text(&out)
    );
    let out = run(edam()
        .args([
            "node",
            "depth",
            "--print-params",
            "--params",
            "config/edam.yaml",
        ])
        .current_dir(kit::repo_root()));
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["source"], "network");
}

#[test]
fn record_then_replay_a_bag_through_the_tracker() {
    if !netns::enter(
        module_path!(),
        "record_then_replay_a_bag_through_the_tracker",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 40);
    // Record the camera topics while the dataset plays.
    let mut rec_cmd = edam();
    rec_cmd
        .args(["record", "--localhost", "--out"])
        .arg(d.join("camera_bag"))
        .args([
            "/endoscope/image_raw",
            "/endoscope/camera_info",
            "/endoscope/depth",
        ]);
    let mut rec = Proc::spawn("record", rec_cmd, &d.join("record.log"));
    std::thread::sleep(Duration::from_millis(2000));
    let mut rep = replay(&seq, d, &[]);
    // The replay waits for two subscribers: give it the recorder plus a depth node.
    let params = write_params(d, "");
    let mut depth = node("depth", &params, d, "");
    assert_eq!(wait_exit(&mut rep, 60.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(rec.stop(10.0), Some(0), "{}", rec.log_text());
    let counts: serde_json::Value =
        serde_json::from_str(rec.log_text().lines().last().unwrap()).unwrap();
    let images = counts["counts"]["/endoscope/image_raw"].as_u64().unwrap();
    assert!(images >= 35, "{counts}");
    // Play the bag into the tracker; record its poses.
    let mut tracker = node("tracker", &params, d, "");
    let mut out_cmd = edam();
    out_cmd
        .args(["record", "--localhost", "--out"])
        .arg(d.join("pose_bag"))
        .arg("/edam/pose");
    let mut rec2 = Proc::spawn("record", out_cmd, &d.join("record2.log"));
    std::thread::sleep(Duration::from_millis(1500));
    let mut play_cmd = edam();
    play_cmd.arg("replay").arg(d.join("camera_bag")).args([
        "--localhost",
        "--wait-for-subscribers",
        "2",
        "--json",
    ]);
    let mut play = Proc::spawn("bag replay", play_cmd, &d.join("play.log"));
    assert_eq!(wait_exit(&mut play, 60.0), 0, "{}", play.log_text());
    let played: serde_json::Value =
        serde_json::from_str(play.log_text().lines().last().unwrap()).unwrap();
    assert_eq!(
        played["/endoscope/image_raw"].as_u64(),
        Some(images),
        "{played}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(rec2.stop(10.0), Some(0));
    assert_eq!(tracker.stop(10.0), Some(0));
    depth.stop(10.0);
    let poses: serde_json::Value =
        serde_json::from_str(rec2.log_text().lines().last().unwrap()).unwrap();
    let n = poses["counts"]["/edam/pose"].as_u64().unwrap_or(0);
    // Every image but those the tracker counted as before its first keyframe or skipped for
    // overload (a loaded machine), and the last few in flight.
    let log = tracker.log_text();
    let accounted = n + counter(&log, "initialising") + counter(&log, "images_skipped_overload");
    assert!(
        accounted + 3 >= images && 2 * n >= images,
        "{n} poses for {images} images\n{log}"
    );
    // The recorded trajectory is the right one.
    assert!(ate_mm(&seq, &d.join("traj.txt")) < 0.5);
    // And an independent reader (rosbags) reads the bag we wrote.
    let py = kit::repo_root().join(".venv/bin/python");
    if !py.exists() {
        eprintln!("SKIPPED part: no .venv for the rosbags check");
        return;
    }
    let out = run(std::process::Command::new(py)
        .arg(kit::repo_root().join("tools/bag_check.py"))
        .arg("read")
        .arg(d.join("pose_bag")));
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["topics"]["/edam/pose"]["count"].as_u64(), Some(n), "{v}");
}

#[test]
fn parameters_are_served_as_ros2_param_sees_them() {
    if !netns::enter(
        module_path!(),
        "parameters_are_served_as_ros2_param_sees_them",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let params = write_params(d, "");
    let mut tracker = node("tracker", &params, d, "");
    let param = |args: &[&str]| {
        run(edam()
            .arg("param")
            .args(args)
            .args(["--localhost", "--timeout-s", "30"]))
    };
    // list: every field of the tracker's config, dotted, plus use_sim_time.
    let out = param(&["list", "tracker"]);
    assert!(out.status.success(), "{}", text(&out));
    let names: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.trim().to_string())
        .collect();
    for want in [
        "use_sim_time",
        "map_frame",
        "trajectory_out",
        "tracker.levels",
        "tracker.keyframe.max_interval",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
    }
    // get: the values the params file (and the defaults under it) gave.
    let out = param(&["get", "/edam/tracker", "tracker.levels"]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        "Integer value is: 3"
    );
    let out = param(&["get", "tracker", "trajectory_out", "map_frame"]);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        stdout.contains(&format!(
            "trajectory_out: String value is: {}/traj.txt",
            d.display()
        )) && stdout.contains("map_frame: String value is: map"),
        "{stdout}"
    );
    // set: a change is refused with the reason (parameters are read at start); the value
    // it already has is accepted.
    let out = param(&["set", "tracker", "tracker.levels", "4"]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(
        text(&out).contains("read when the node starts"),
        "{}",
        text(&out)
    );
    let out = param(&["set", "tracker", "tracker.levels", "3"]);
    assert!(out.status.success(), "{}", text(&out));
    // A node that is not there: a clear error, not a hang.
    let out = run(edam().args([
        "param",
        "list",
        "nosuchnode",
        "--localhost",
        "--timeout-s",
        "2",
    ]));
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out).contains("/edam/nosuchnode: no parameter service"),
        "{}",
        text(&out)
    );
    assert_eq!(tracker.stop(20.0), Some(0), "{}", tracker.log_text());
}

/// Keyframes of a wall 40 mm away, keyframe 2 at a pose 3 mm too far forward (its wall lands
/// at 43 mm and drags the fused surface); then `/edam/keyframe_poses` corrects keyframe 2, and
/// the fusion node re-integrates it and sends the changed chunks again, with the surface back
/// at 40 mm.
#[test]
fn a_keyframe_pose_update_moves_the_map_and_resends_its_chunks() {
    if !netns::enter(
        module_path!(),
        "a_keyframe_pose_update_moves_the_map_and_resends_its_chunks",
    ) {
        return;
    }
    use edam::geometry::{PinholeCamera, Pose};
    use edam::msgs::convert::{camera_info, image_from_depth, image_from_rgb, pose_msg};
    use edam::msgs::{self, Header};
    use edam::ros::context::NetworkSettings;
    use edam::ros::topics;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let params = write_params(
        d,
        "    remesh_period_s: 0.1\n    reintegration:\n      reintegrations_per_s: 20.0\n",
    );
    let mut fusion = node("fusion", &params, d, "");
    let net = NetworkSettings::loopback(0);
    let mut rt = edam::ros::runtime::NodeRuntime::start(
        "keyframe_source",
        ros2_client::NodeOptions::new(),
        &net,
        false,
    )
    .unwrap();
    let kf_pub = topics::publisher(&mut rt.node, &topics::KEYFRAME).unwrap();
    let poses_pub = topics::publisher(&mut rt.node, &topics::KEYFRAME_POSES).unwrap();
    let probe = edam::ros::probe::Probe::start(net).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !(topics::has_subscribers(&kf_pub, &rt.node)
        && topics::has_subscribers(&poses_pub, &rt.node))
    {
        assert!(
            std::time::Instant::now() < deadline,
            "the fusion node never subscribed:\n{}",
            fusion.log_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let camera = PinholeCamera {
        width: 160,
        height: 128,
        fx: 150.0,
        fy: 150.0,
        cx: 79.5,
        cy: 63.5,
    };
    let header = Header {
        stamp: msgs::Time { sec: 1, nanosec: 0 },
        frame_id: "endoscope_optical".into(),
    };
    let depth = edam::image::DepthImage::new(160, 128, 0.04);
    let mut color = edam::image::Rgb8Image::new(160, 128, [0; 3]);
    for v in 0..128 {
        for u in 0..160 {
            color.set(u, v, [(u + v) as u8, 120, 90]);
        }
    }
    let frame = msgs::PseudoRgbd {
        header: header.clone(),
        color: image_from_rgb(&color, &header),
        depth: image_from_depth(&depth, &header),
        camera_info: camera_info(&camera, &header),
        inference_duration_s: 0.0,
    };
    let at = |x: f64, z: f64| Pose::translation(x, 0.0, z);
    let truth = [at(0.0, 0.0), at(0.001, 0.0), at(0.002, 0.0)];
    let sent = [truth[0], truth[1], at(0.002, 0.003)];
    let poses_update = |poses: Vec<msgs::KeyframePose>| msgs::KeyframePoses {
        header: Header {
            stamp: msgs::Time { sec: 2, nanosec: 0 },
            frame_id: "map".into(),
        },
        map_epoch: 5,
        poses,
    };
    let keyframe = |id: usize| msgs::Keyframe {
        header: Header {
            stamp: msgs::Time {
                sec: 1,
                nanosec: id as u32 * 100_000_000,
            },
            frame_id: "map".into(),
        },
        keyframe_id: id as u32,
        map_epoch: 5,
        pose: pose_msg(&sent[id]),
        frame: frame.clone(),
        status: msgs::Keyframe::STATUS_OK,
    };
    topics::publish(&kf_pub, &topics::KEYFRAME, keyframe(0)).unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    // The fusion node keeps keyframes for re-integration once pose updates come (a tracker
    // with the graph on sends one per keyframe after the first); this one says keyframe 0
    // stays put.
    topics::publish(
        &poses_pub,
        &topics::KEYFRAME_POSES,
        poses_update(vec![msgs::KeyframePose {
            keyframe_id: 0,
            pose: pose_msg(&truth[0]),
        }]),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    for id in 1..3 {
        topics::publish(&kf_pub, &topics::KEYFRAME, keyframe(id)).unwrap();
    }
    std::thread::sleep(Duration::from_millis(3000));
    let before = probe.finish().unwrap();
    // A second viewer: it gets the whole map on joining, then what changes.
    let probe = edam::ros::probe::Probe::start(net).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let update = poses_update(vec![msgs::KeyframePose {
        keyframe_id: 2,
        pose: pose_msg(&truth[2]),
    }]);
    topics::publish(&poses_pub, &topics::KEYFRAME_POSES, update).unwrap();
    std::thread::sleep(Duration::from_millis(3000));
    let after = probe.finish().unwrap();
    assert_eq!(fusion.stop(20.0), Some(0), "{}", fusion.log_text());
    let log = fusion.log_text();
    assert_eq!(counter(&log, "keyframes_fused"), 3, "{log}");
    assert_eq!(counter(&log, "keyframes_reintegrated"), 1, "{log}");
    let mean_z_mm = |r: &edam::ros::probe::ProbeReport| {
        let z: Vec<f32> = r
            .chunks
            .values()
            .flat_map(|c| c.vertices_m.chunks(3).map(|v| v[2]))
            .collect();
        assert!(!z.is_empty(), "no vertices");
        z.iter().map(|&v| f64::from(v)).sum::<f64>() / z.len() as f64 * 1e3
    };
    let (z_before, z_after) = (mean_z_mm(&before), mean_z_mm(&after));
    // Chunks re-sent: a higher version than the first viewer saw for some chunk.
    let resent = after
        .chunks
        .iter()
        .filter(|(k, c)| before.chunks.get(k).is_some_and(|b| c.version > b.version))
        .count();
    eprintln!(
        "pose update: wall at {z_before:.3} mm before, {z_after:.3} mm after; {resent} chunks re-sent ({} chunk messages)",
        after.chunk_messages
    );
    assert!(resent > 0, "no chunk re-sent");
    assert!(
        z_before > 40.5,
        "the wrong pose drags the wall: {z_before} mm"
    );
    assert!(
        (z_after - 40.0).abs() < 0.3,
        "corrected wall at {z_after} mm"
    );
    assert_eq!(after.invalid_chunks, 0);
}

/// What another participant learns, through discovery, about the locators of the readers of
/// an edam participant built with `net`: (unicast, multicast) of the `/edam/pose` reader.
fn announced_pose_reader_locators(
    net: edam::ros::context::NetworkSettings,
) -> (Vec<std::net::SocketAddr>, Vec<std::net::SocketAddr>) {
    // The observer is a plain RustDDS participant; only its discovery data is read.
    let observer = rustdds::DomainParticipantBuilder::new(0)
        .with_only_networks([std::net::Ipv4Addr::LOCALHOST])
        .build()
        .unwrap();
    let mut rt = edam::ros::runtime::NodeRuntime::start(
        "locator_probe",
        ros2_client::NodeOptions::new(),
        &net,
        false,
    )
    .unwrap();
    let _sub = edam::ros::topics::subscription(&mut rt.node, &edam::ros::topics::POSE).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(r) = observer
            .discovered_readers()
            .into_iter()
            .find(|r| r.subscription_topic_data.topic_name() == "rt/edam/pose")
        {
            let addrs = |ls: Vec<_>| ls.into_iter().map(std::net::SocketAddr::from).collect();
            return (
                addrs(r.reader_proxy.unicast_locator_list),
                addrs(r.reader_proxy.multicast_locator_list),
            );
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the observer never discovered the rt/edam/pose reader"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn readers_announce_unicast_user_data_locators_only_unless_multicast_is_asked_for() {
    if !netns::enter(
        module_path!(),
        "readers_announce_unicast_user_data_locators_only_unless_multicast_is_asked_for",
    ) {
        return;
    }
    let net = edam::ros::context::NetworkSettings::loopback(0);
    let (unicast, multicast) = announced_pose_reader_locators(net);
    eprintln!("default: unicast {unicast:?}, multicast {multicast:?}");
    assert!(!unicast.is_empty(), "no unicast locator announced");
    assert!(
        multicast.is_empty(),
        "multicast user-data locator announced: {multicast:?}"
    );
    // The option brings back upstream RustDDS's shared group, 239.255.0.1:7401.
    let with_mc = edam::ros::context::NetworkSettings {
        multicast_user_data: true,
        ..net
    };
    let (unicast, multicast) = announced_pose_reader_locators(with_mc);
    eprintln!("multicast_user_data: unicast {unicast:?}, multicast {multicast:?}");
    assert!(!unicast.is_empty());
    let group: std::net::SocketAddr = "239.255.0.1:7401".parse().unwrap();
    assert!(multicast.contains(&group), "{multicast:?}");
}

#[test]
fn every_clock_reader_of_a_node_is_typed_rosgraph_msgs_clock() {
    if !netns::enter(
        module_path!(),
        "every_clock_reader_of_a_node_is_typed_rosgraph_msgs_clock",
    ) {
        return;
    }
    let observer = rustdds::DomainParticipantBuilder::new(0)
        .with_only_networks([std::net::Ipv4Addr::LOCALHOST])
        .build()
        .unwrap();
    // On simulated time: then the node has two /clock readers, ros2-client's spinner's and
    // edam's own (src/ros/runtime.rs); both must carry ROS 2's type, or a DDS that matches on
    // type names (Fast DDS) never pairs them with `ros2 bag play --clock`.
    let _rt = edam::ros::runtime::NodeRuntime::start(
        "clock_probe",
        ros2_client::NodeOptions::new(),
        &edam::ros::context::NetworkSettings::loopback(0),
        true,
    )
    .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let types = loop {
        let types: Vec<String> = observer
            .discovered_readers()
            .into_iter()
            .filter(|r| r.subscription_topic_data.topic_name() == "rt/clock")
            .map(|r| r.subscription_topic_data.type_name().clone())
            .collect();
        if types.len() >= 2 || std::time::Instant::now() > deadline {
            break types;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("rt/clock readers: {types:?}");
    assert_eq!(
        types,
        vec!["rosgraph_msgs::msg::dds_::Clock_".to_string(); 2],
        "rt/clock readers"
    );
}
