//! Interop with an independent DDS: Eclipse Cyclone DDS (PyPI `cyclonedds`, its own C
//! `libddsc`) is the only camera. `tests/interop/cyclone_peer.py` publishes a synthetic
//! sequence's camera_info, images and depth to the three node processes and checks the poses
//! and map chunks it gets back; this test checks its report and the tracker's trajectory
//! against the ground truth.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::kit;

const FRAMES: usize = 60;

/// `.venv/bin/python` if it can import cyclonedds; `None` with a printed reason otherwise.
fn cyclone_python() -> Option<PathBuf> {
    let py = kit::repo_root().join(".venv/bin/python");
    if !py.is_file() {
        eprintln!(
            "SKIPPED: interop: {} not found (tools/setup.sh creates it)",
            py.display()
        );
        return None;
    }
    let ok = Command::new(&py)
        .args(["-c", "import cyclonedds.idl, cyclonedds.domain"])
        .output();
    match ok {
        Ok(o) if o.status.success() => Some(py),
        Ok(o) => {
            eprintln!(
                "SKIPPED: interop: cyclonedds is not importable from {} (tools/setup.sh installs \
                 tools/requirements.txt): {}",
                py.display(),
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
            None
        }
        Err(e) => {
            eprintln!("SKIPPED: interop: cannot run {}: {e}", py.display());
            None
        }
    }
}

fn write_params(dir: &Path) -> PathBuf {
    let params = dir.join("params.yaml");
    // All nodes on simulated time from the peer's /clock (rosgraph_msgs/Clock, as `ros2 bag
    // play --clock` publishes it): the chunks the fusion node stamps itself must carry the
    // peer's time, not the wall clock's.
    let text = format!(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n\
         depth:\n  ros__parameters:\n    source: topic\n\
         tracker:\n  ros__parameters:\n    trajectory_out: {}\n\
         fusion:\n  ros__parameters:\n    mesh_out: {}\n",
        dir.join("traj.txt").display(),
        dir.join("mesh.ply").display()
    );
    std::fs::write(&params, text).expect("params file");
    params
}

/// Waits for `p` to exit within `timeout_s`; kills it and fails otherwise.
fn wait_exit(p: &mut kit::Proc, timeout_s: f64) -> i32 {
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    loop {
        if let Some(s) = p.child.try_wait().expect("child status") {
            return s.code().unwrap_or(-1);
        }
        if Instant::now() > deadline {
            p.kill();
            panic!(
                "{} did not finish within {timeout_s} s\n{}",
                p.name,
                p.log_text()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The last `name=N` in a node's log (the nodes' exit summaries).
fn counter_in_log(log: &str, name: &str) -> Option<u64> {
    let key = format!("{name}=");
    let at = log.rfind(&key)? + key.len();
    log[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

fn f64_of(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing from {v}"))
}

#[test]
fn cyclone_dds_peer_drives_the_nodes() {
    let Some(python) = cyclone_python() else {
        return;
    };
    if !kit::netns::enter(module_path!(), "cyclone_dds_peer_drives_the_nodes") {
        return;
    }
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let seq = kit::synth_sequence(dir.path(), FRAMES);
    let params = write_params(dir.path());

    let mut launch_cmd = kit::edam();
    launch_cmd
        .args(["launch", "--localhost", "--params"])
        .arg(&params);
    let mut launch = kit::Proc::spawn("edam launch", launch_cmd, &dir.path().join("launch.log"));

    // Fail fast (with the log) when the nodes do not come up at all.
    assert!(
        launch.wait_for_log("tracker started", 60.0),
        "the tracker did not start\n{}",
        launch.log_text()
    );

    // The peer waits for every edam endpoint it needs (the depth node's and the tracker's
    // image readers, the pose and chunk writers), so it is the only synchronisation.
    let mut peer_cmd = Command::new(&python);
    peer_cmd
        .arg(kit::repo_root().join("tests/interop/cyclone_peer.py"))
        .arg(&seq)
        .args([
            "--rate-hz",
            "15",
            "--image-readers",
            "2",
            "--match-timeout-s",
            "60",
            "--timeout-s",
            "60",
            "--clock",
        ]);
    let mut peer = kit::Proc::spawn("cyclone peer", peer_cmd, &dir.path().join("peer.log"));
    let peer_rc = wait_exit(&mut peer, 240.0);
    let peer_log = peer.log_text();
    let launch_rc = launch.stop(30.0);
    let launch_log = launch.log_text();
    let context = format!("--- peer log\n{peer_log}\n--- launch log\n{launch_log}");
    assert_eq!(peer_rc, 0, "the Cyclone peer failed\n{context}");
    assert_eq!(
        launch_rc,
        Some(0),
        "edam launch did not stop cleanly\n{context}"
    );

    let line = peer_log
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON report from the peer\n{context}"));
    let r: serde_json::Value = serde_json::from_str(line).unwrap();
    eprintln!("cyclone peer report: {r}");

    // Everything went out.
    assert_eq!(r["images_sent"], FRAMES, "{context}");
    assert_eq!(r["depths_sent"], FRAMES, "{context}");

    // Poses: one per frame after the first few (the first frame anchors the map), each
    // stamped with an image stamp the peer sent, in order, near the ground truth.
    let indices: Vec<u64> = r["pose_frame_indices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let skip = 3;
    let after_first_few = indices.iter().filter(|&&i| i >= skip as u64).count();
    let want = ((FRAMES - skip) as f64 * 0.8).ceil() as usize;
    assert!(
        after_first_few >= want,
        "poses for {after_first_few} of the {} frames after the first {skip} (want >= {want})\n{context}",
        FRAMES - skip
    );
    assert_eq!(
        r["poses_stamp_unmatched"].as_array().unwrap().len(),
        0,
        "poses with stamps the peer never sent: {}",
        r["poses_stamp_unmatched"]
    );
    assert_eq!(r["poses_stamp_matched"], r["poses_received"]);
    assert_eq!(r["pose_stamps_increasing"], true);
    assert_eq!(r["poses_finite"], true);
    assert!(f64_of(&r, "pose_quaternion_norm_error_max") < 1e-6);
    assert_eq!(r["pose_frame_ids"], serde_json::json!(["map"]));
    // Unaligned, at the same stamps: the map frame is the first camera, the GT world here.
    let pos_err_m = f64_of(&r, "gt_position_error_m_max");
    assert!(
        pos_err_m < 2e-3,
        "pose position error against the GT up to {:.3} mm (want < 2 mm)",
        pos_err_m * 1e3
    );

    // Map chunks: present, well-formed, finite, inside the GT mesh's box (plus 5 mm).
    let chunks = r["chunks_received"].as_u64().unwrap();
    let triangles = r["triangles_total"].as_u64().unwrap();
    assert!(chunks > 0, "no map chunks reached the peer\n{context}");
    assert!(
        triangles >= 1000,
        "only {triangles} triangles in the newest chunks"
    );
    assert_eq!(r["chunks_bad_layout"], 0);
    assert_eq!(r["triangle_indices_valid"], true, "{r}");
    assert_eq!(r["vertices_finite"], true, "{r}");
    assert_eq!(r["vertices_in_box"], true, "{r}");
    assert_eq!(r["chunk_frame_ids"], serde_json::json!(["map"]));
    // On the peer's clock: between its first frame's stamp and a second after its last.
    let (lo, hi) = (
        f64_of(&r, "chunk_stamp_ns_min"),
        f64_of(&r, "chunk_stamp_ns_max"),
    );
    let (first, last) = (
        f64_of(&r, "first_sent_stamp_ns"),
        f64_of(&r, "last_sent_stamp_ns"),
    );
    assert!(
        first <= lo && hi <= last + 1e9,
        "chunk stamps {lo}..{hi} ns are not on the peer's /clock ({first}..{last} ns)"
    );
    // The chunk topic is reliable: the peer gets every chunk the fusion node published (its
    // summary on exit says how many).
    let published = counter_in_log(&launch_log, "chunks_published")
        .unwrap_or_else(|| panic!("no chunks_published in the fusion's summary\n{context}"));
    assert_eq!(
        chunks, published,
        "the fusion node published {published} chunks, the peer got {chunks}"
    );

    // The tracker's trajectory file (written on SIGTERM) against the ground truth.
    let traj = dir.path().join("traj.txt");
    let out = kit::run(
        kit::edam()
            .args(["eval", "traj", "--json", "--gt"])
            .arg(seq.join("groundtruth.txt"))
            .arg("--est")
            .arg(&traj),
    );
    assert!(out.status.success(), "{}", kit::text(&out));
    let e: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ate_mm = f64_of(&e, "ate_rmse_mm");
    let matched = e["metrics"]["matched"].as_u64().unwrap();
    eprintln!(
        "interop: {} poses, {chunks} chunks ({triangles} triangles), traj ATE {ate_mm:.4} mm over \
         {matched} poses, pose error vs GT max {:.4} mm, peer image-to-pose p50 {} ms, test {:.1} s",
        r["poses_received"],
        pos_err_m * 1e3,
        r["image_to_pose_ms_p50"],
        started.elapsed().as_secs_f64()
    );
    assert!(ate_mm < 1.0, "ATE {ate_mm} mm (want < 1 mm)\n{e}");
    assert!(
        matched >= r["poses_received"].as_u64().unwrap(),
        "the trajectory file has {matched} poses matched to the GT, fewer than the {} the peer \
         received",
        r["poses_received"]
    );
    assert!(
        dir.path().join("mesh.ply").is_file(),
        "the fusion node wrote no mesh"
    );
}
