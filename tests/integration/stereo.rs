//! A stereo scope over DDS: `edam replay --stereo` publishes both rectified views and the right
//! camera (baseline in `P[3]`), the depth node's `source: stereo` matches them, and the tracker
//! tracks on that depth; the camera topics recorded into a bag replay the same way.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::Duration;

use crate::kit::{self, Proc, ate_mm, edam, netns, node, run, text, wait_exit};

fn count(log: &str, key: &str) -> u64 {
    kit::summary_counter(log, key).unwrap_or_else(|| panic!("no counter {key}:\n{log}"))
}

/// Depth and tracker nodes on stereo, the camera played by `play`; returns the depth node's
/// and the tracker's logs once both stopped.
fn run_stereo_nodes(d: &Path, tag: &str, play: impl FnOnce() -> Proc) -> (String, String) {
    let params = d.join(format!("params{tag}.yaml"));
    std::fs::write(
        &params,
        format!(
            "depth:\n  ros__parameters:\n    source: stereo\n    stereo:\n      num_disparities: 64\n\
             tracker:\n  ros__parameters:\n    trajectory_out: {}/traj{tag}.txt\n",
            d.display()
        ),
    )
    .unwrap();
    let mut depth = node("depth", &params, d, tag);
    let mut tracker = node("tracker", &params, d, tag);
    let mut rep = play();
    assert_eq!(wait_exit(&mut rep, 90.0), 0, "{}", rep.log_text());
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(tracker.stop(10.0), Some(0), "{}", tracker.log_text());
    assert_eq!(depth.stop(10.0), Some(0), "{}", depth.log_text());
    (depth.log_text(), tracker.log_text())
}

fn check_tracking_on_stereo(seq: &Path, d: &Path, tag: &str, dl: &str, tl: &str) {
    assert!(dl.contains("stereo baseline 4.0000 mm"), "{dl}");
    let keyframes = count(tl, "keyframes");
    let published = count(dl, "published");
    assert!(keyframes >= 3, "{tl}");
    assert!(
        published >= keyframes,
        "depth published {published} for {keyframes} keyframes\n{dl}"
    );
    for key in [
        "refused",
        "malformed_right_images",
        "malformed_right_camera_info",
        "dropped_unpaired",
    ] {
        assert_eq!(kit::summary_counter(dl, key), Some(0), "{key}\n{dl}");
    }
    let poses = count(tl, "ok") + count(tl, "degraded");
    let images = count(tl, "images");
    let accounted = poses + count(tl, "initialising") + count(tl, "images_skipped_overload");
    assert!(accounted + 3 >= images && 2 * poses >= images, "{tl}");
    let ate = ate_mm(seq, &d.join(format!("traj{tag}.txt")));
    eprintln!(
        "stereo{tag}: {published} depth frames, {keyframes} keyframes, {poses} poses, ATE {ate:.3} mm"
    );
    // Stereo depth is noisier than the ground truth the other DDS tests use (0.1 mm there).
    assert!(ate < 1.0, "ATE on stereo depth {ate} mm");
}

#[test]
fn a_stereo_scope_is_matched_by_the_depth_node_and_tracked_live_and_from_a_bag() {
    if !netns::enter(
        module_path!(),
        "a_stereo_scope_is_matched_by_the_depth_node_and_tracked_live_and_from_a_bag",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = d.join("sequence");
    let out = run(edam()
        .args([
            "synth",
            "--scene",
            "tube",
            "--frames",
            "40",
            "--stereo-baseline-mm",
            "4",
            "--out",
        ])
        .arg(&seq));
    assert!(out.status.success(), "{}", text(&out));

    // Live: the replay plays both views (its baseline from scene.json); a recorder keeps the
    // camera topics.
    let mut rec_cmd = edam();
    rec_cmd
        .args(["record", "--localhost", "--out"])
        .arg(d.join("stereo_bag"))
        .args([
            "/endoscope/image_raw",
            "/endoscope/camera_info",
            "/endoscope/right/image_raw",
            "/endoscope/right/camera_info",
        ]);
    let mut rec = Proc::spawn("record", rec_cmd, &d.join("record.log"));
    std::thread::sleep(Duration::from_millis(1500));
    let (dl, tl) = run_stereo_nodes(d, "", || {
        let mut cmd = edam();
        // A quarter of real time: the tests' build matches a 320x256 pair in about 250 ms
        // (100 ms in release), and this test is about the stereo path, not its speed
        // (`bench/peers/stereo.py` measures that).
        cmd.arg("replay").arg(&seq).args([
            "--stereo",
            "--rate",
            "0.25",
            "--localhost",
            "--wait-for-subscribers",
            "3",
            "--json",
        ]);
        Proc::spawn("replay", cmd, &d.join("replay.log"))
    });
    assert_eq!(rec.stop(10.0), Some(0), "{}", rec.log_text());
    check_tracking_on_stereo(&seq, d, "", &dl, &tl);
    let counts: serde_json::Value =
        serde_json::from_str(rec.log_text().lines().last().unwrap()).unwrap();
    assert!(
        counts["counts"]["/endoscope/right/image_raw"].as_u64() >= Some(35)
            && counts["counts"]["/endoscope/right/camera_info"].as_u64() >= Some(1),
        "{counts}"
    );

    // From the bag: both views and the right camera replay as recorded.
    let (dl, tl) = run_stereo_nodes(d, "_bag", || {
        let mut cmd = edam();
        cmd.arg("replay").arg(d.join("stereo_bag")).args([
            "--rate",
            "0.25",
            "--localhost",
            "--wait-for-subscribers",
            "2",
            "--json",
        ]);
        Proc::spawn("bag replay", cmd, &d.join("bag_replay.log"))
    });
    check_tracking_on_stereo(&seq, d, "_bag", &dl, &tl);
}
