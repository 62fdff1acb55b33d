//! image_transport's `compressed` transport between real processes over DDS, each test in
//! its own loopback-only network namespace (see `kit::netns`): a dataset played as JPEG,
//! recorded, read back by rosbags and replayed from the bag into the tracker; bad JPEG / PNG
//! bytes counted on `/edam/status` while the nodes keep running; the depth node's
//! `/edam/depth_image`.

// Helpers outside #[test] functions unwrap too: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use edam::io::bag::BagReader;
use edam::msgs;

use crate::kit::{self, Proc, ate_mm, edam, netns, node, run, text, wait_exit};

/// Depth from `/endoscope/depth` (the synthetic sequence's exact depth), both nodes on the
/// compressed transport.
fn write_params(dir: &Path, depth_extra: &str) -> PathBuf {
    let p = dir.join("params.yaml");
    let d = dir.display();
    std::fs::write(
        &p,
        format!(
            "depth:\n  ros__parameters:\n    source: topic\n    image_transport: compressed\n{depth_extra}\
             tracker:\n  ros__parameters:\n    image_transport: compressed\n    trajectory_out: {d}/traj.txt\n"
        ),
    )
    .unwrap();
    p
}

fn record(dir: &Path, name: &str, topics: &[&str]) -> Proc {
    let mut cmd = edam();
    cmd.args(["record", "--localhost", "--out"])
        .arg(dir.join(name))
        .args(topics);
    Proc::spawn("record", cmd, &dir.join(format!("{name}.log")))
}

fn last_json(p: &Proc) -> serde_json::Value {
    let log = p.log_text();
    let line = log.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{}: {e}\n{log}", p.name))
}

/// The project venv's Python (with rosbags); under CI its absence fails the test.
fn venv_python() -> Option<PathBuf> {
    let py = kit::repo_root().join(".venv/bin/python");
    if py.exists() {
        return Some(py);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must have {} (tools/setup.sh full)",
        py.display()
    );
    eprintln!("SKIPPED part: no {} for the rosbags check", py.display());
    None
}

#[test]
fn compressed_images_are_recorded_read_by_rosbags_and_replayed_into_the_tracker() {
    if !netns::enter(
        module_path!(),
        "compressed_images_are_recorded_read_by_rosbags_and_replayed_into_the_tracker",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 40);
    let params = write_params(d, "    on_demand: false\n    max_rate_hz: 0.0\n");
    // Phase 1: the dataset as a JPEG camera; the recorder stores the compressed topic as it
    // is sent (what `ros2 bag record .../compressed` does) and the depth node's depth image.
    let mut rec = record(
        d,
        "camera_bag",
        &[
            "/endoscope/image_raw/compressed",
            "/endoscope/camera_info",
            "/endoscope/depth",
            "/edam/depth_image",
        ],
    );
    let mut depth = node("depth", &params, d, "");
    std::thread::sleep(Duration::from_millis(1500));
    let mut rep_cmd = edam();
    rep_cmd.arg("replay").arg(&seq).args([
        "--with-depth",
        "--compressed",
        "jpeg",
        "--localhost",
        "--wait-for-subscribers",
        "2",
        "--json",
    ]);
    let mut rep = Proc::spawn("replay", rep_cmd, &d.join("replay.log"));
    assert_eq!(wait_exit(&mut rep, 90.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(1000));
    assert_eq!(rec.stop(10.0), Some(0), "{}", rec.log_text());
    let counts = last_json(&rec);
    let images = counts["counts"]["/endoscope/image_raw/compressed"]
        .as_u64()
        .unwrap_or(0);
    assert!(images >= 35, "{counts}");
    assert!(
        counts["counts"].get("/endoscope/image_raw").is_none(),
        "{counts}"
    );

    // The depth node decoded the JPEG frames and published their depth as REP 118 images
    // (32FC1 metres, NaN invalid) with the camera image's stamp and frame.
    let bag = d.join("camera_bag");
    let mut reader = BagReader::open(&bag).unwrap();
    let mut image_stamps = Vec::new();
    let mut depth_images = Vec::new();
    for m in reader.messages(None).unwrap() {
        let m = m.unwrap();
        match m.topic.as_str() {
            "/endoscope/image_raw/compressed" => {
                let c: msgs::CompressedImage = msgs::cdr::decode(&m.data, &m.topic).unwrap();
                assert_eq!(c.format, "rgb8; jpeg compressed bgr8");
                assert_eq!(&c.data[..3], &[0xFF, 0xD8, 0xFF]);
                image_stamps.push(c.header.stamp);
            }
            "/edam/depth_image" => {
                let i: msgs::Image = msgs::cdr::decode(&m.data, &m.topic).unwrap();
                depth_images.push(i);
            }
            _ => {}
        }
    }
    assert!(
        depth_images.len() >= 20,
        "{} depth images",
        depth_images.len()
    );
    // Best effort on loopback loses next to nothing; allow a frame or two.
    let matched = depth_images
        .iter()
        .filter(|i| image_stamps.contains(&i.header.stamp))
        .count();
    assert!(
        matched + 2 >= depth_images.len(),
        "{matched} of {}",
        depth_images.len()
    );
    for i in &depth_images {
        assert_eq!(
            (i.encoding.as_str(), i.width, i.height, i.step),
            ("32FC1", 320, 256, 320 * 4)
        );
        assert_eq!(i.header.frame_id, "endoscope_optical");
        let depth = edam::msgs::convert::depth_from_image(i, "depth").unwrap();
        let valid: Vec<f32> = depth
            .data()
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect();
        // The tube is a few centimetres deep.
        assert!(valid.len() > 320 * 256 / 2, "{} valid pixels", valid.len());
        assert!(valid.iter().all(|&v| v > 0.001 && v < 0.3));
    }

    // An independent reader (rosbags) reads the recorded bag, compressed images included.
    if let Some(py) = venv_python() {
        let out = run(std::process::Command::new(py)
            .arg(kit::repo_root().join("tools/bag_check.py"))
            .arg("read")
            .arg(&bag));
        assert!(out.status.success(), "{}", text(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let t = &v["topics"]["/endoscope/image_raw/compressed"];
        assert_eq!(t["type"], "sensor_msgs/msg/CompressedImage", "{t}");
        assert_eq!(t["count"].as_u64(), Some(images), "{t}");
    }
    // And Foxglove's MCAP reader: schemas, channels, encodings, every message decoded.
    if let Some(py) = crate::viewers::mcap_python() {
        let summary = crate::viewers::mcap_check(&py, &crate::viewers::mcap_file(&bag));
        crate::viewers::assert_foxglove_reads(&summary);
        let c = &summary["channels"]["/endoscope/image_raw/compressed"];
        assert_eq!(c["decoded"].as_u64(), Some(images), "{c}");
        assert_eq!(c["first"]["format"], "rgb8; jpeg compressed bgr8", "{c}");
        let d = &summary["channels"]["/edam/depth_image"];
        assert_eq!(d["first"]["encoding"], "32FC1", "{d}");
    }

    // Phase 2: the bag, which holds only compressed images, played into the tracker.
    let mut tracker = node("tracker", &params, d, "");
    let mut rec2 = record(d, "pose_bag", &["/edam/pose"]);
    std::thread::sleep(Duration::from_millis(1500));
    let mut play_cmd = edam();
    play_cmd
        .arg("replay")
        .arg(&bag)
        .args(["--localhost", "--wait-for-subscribers", "2", "--json"]);
    let mut play = Proc::spawn("bag replay", play_cmd, &d.join("play.log"));
    assert_eq!(wait_exit(&mut play, 90.0), 0, "{}", play.log_text());
    let played = last_json(&play);
    assert_eq!(
        played["/endoscope/image_raw/compressed"].as_u64(),
        Some(images),
        "{played}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(rec2.stop(10.0), Some(0), "{}", rec2.log_text());
    assert_eq!(tracker.stop(10.0), Some(0), "{}", tracker.log_text());
    assert_eq!(depth.stop(10.0), Some(0), "{}", depth.log_text());
    let poses = last_json(&rec2)["counts"]["/edam/pose"]
        .as_u64()
        .unwrap_or(0);
    // Every image got a pose but those the tracker counted as skipped for overload (a loaded
    // machine: 13 of 40 seen with a training run beside the tests) or as before its first
    // keyframe, and the last few in flight; and it did track.
    let log = tracker.log_text();
    let count = |key: &str| {
        kit::summary_counter(&log, key).unwrap_or_else(|| panic!("no counter {key}:\n{log}"))
    };
    let accounted = poses + count("images_skipped_overload") + count("initialising");
    assert!(
        accounted + 3 >= images && 2 * poses >= images,
        "{poses} poses for {images} images\n{log}"
    );
    let ate = ate_mm(&seq, &d.join("traj.txt"));
    eprintln!("ATE over JPEG frames: {ate:.3} mm");
    assert!(ate < 0.5, "ATE over JPEG frames {ate} mm");
}

#[test]
fn bad_jpeg_bytes_are_counted_on_status_and_the_nodes_keep_running() {
    if !netns::enter(
        module_path!(),
        "bad_jpeg_bytes_are_counted_on_status_and_the_nodes_keep_running",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = kit::synth_sequence(d, 60);
    let params = write_params(d, "");
    let mut depth = node("depth", &params, d, "");
    let mut tracker = node("tracker", &params, d, "");
    let probe = edam::ros::probe::Probe::start(edam::ros::context::NetworkSettings::loopback(0))
        .expect("probe");
    std::thread::sleep(Duration::from_millis(1000));
    // Every 10th frame, five bad compressed images follow the good one: random bytes, a cut
    // JPEG, a scrambled JPEG, a PNG labelled JPEG, an unknown format.
    let mut rep_cmd = edam();
    rep_cmd.arg("replay").arg(&seq).args([
        "--with-depth",
        "--compressed",
        "jpeg",
        "--inject-faults-every",
        "10",
        "--localhost",
        "--wait-for-subscribers",
        "2",
        "--json",
    ]);
    let mut rep = Proc::spawn("replay", rep_cmd, &d.join("replay.log"));
    assert_eq!(wait_exit(&mut rep, 90.0), 0, "{}", rep.log_text());
    // Two status periods, so the last status counts everything.
    std::thread::sleep(Duration::from_millis(2500));
    let report = probe.finish().unwrap();
    for p in [&mut depth, &mut tracker] {
        assert!(
            matches!(p.child.try_wait(), Ok(None)),
            "{} died:\n{}",
            p.name,
            p.log_text()
        );
    }
    let malformed = report
        .status_value("tracker", "malformed_images")
        .unwrap_or(0.0);
    // 6 bursts of 5: the signature, format and header checks catch at least 3 of each even
    // when the tracker skips them; the others fail to decode when they are the newest.
    assert!(
        malformed >= 18.0,
        "tracker malformed_images {malformed}: {:?}\n{}",
        report.status.get("edam/tracker"),
        tracker.log_text()
    );
    let t = tracker.log_text();
    assert!(
        t.contains("/endoscope/image_raw/compressed"),
        "the tracker names the topic of what it dropped:\n{t}"
    );
    // And it kept tracking: a pose for (nearly) every good image, but those the tracker
    // counted as skipped for overload (a loaded machine) or before its first keyframe.
    let count = |key: &str| report.status_value("tracker", key).unwrap_or(0.0) as usize;
    let accounted = report.poses.len() + count("images_skipped_overload") + count("initialising");
    assert!(
        accounted >= 55 && report.poses.len() >= 40,
        "{} poses for 60 images: {:?}",
        report.poses.len(),
        report.status.get("edam/tracker")
    );
    for p in [&mut depth, &mut tracker] {
        assert_eq!(p.stop(20.0), Some(0), "{}:\n{}", p.name, p.log_text());
    }
}

#[test]
fn image_transport_is_a_documented_parameter_of_both_nodes_and_bad_values_are_refused() {
    // No DDS socket is opened: --print-params and validation run before joining the network.
    for kind in ["depth", "tracker"] {
        let out = run(edam()
            .args([
                "node",
                kind,
                "--print-params",
                "--params",
                "config/edam.yaml",
            ])
            .current_dir(kit::repo_root()));
        assert!(out.status.success(), "{}", text(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["image_transport"], "raw", "{kind}: {v}");
    }
    let config = std::fs::read_to_string(kit::repo_root().join("config/edam.yaml")).unwrap();
    assert_eq!(config.matches("image_transport:").count(), 2);
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.yaml");
    std::fs::write(
        &bad,
        "tracker:\n  ros__parameters:\n    image_transport: theora\n",
    )
    .unwrap();
    let out = run(edam().args(["node", "tracker", "--params"]).arg(&bad));
    assert!(
        !out.status.success() && text(&out).contains("theora"),
        "{}",
        text(&out)
    );
}
