//! Interop with independent DDS implementations, each as the only camera:
//!
//! - Eclipse Cyclone DDS (PyPI `cyclonedds`, its own C `libddsc`):
//!   `tests/interop/cyclone_peer.py` publishes a synthetic sequence's camera_info, images and
//!   depth to the three node processes and checks the poses and map chunks it gets back; this
//!   test checks its report and the tracker's trajectory against the ground truth. With
//!   `--xcdr2` its writers offer XCDR2, which edam's readers must refuse by name.
//! - eProsima Fast DDS 2.9 (Debian's `libfastrtps-dev`, ROS 2's default DDS):
//!   `tests/interop/fastdds_peer.cpp`, built here, does the same at 10 Hz for 120 frames and
//!   also counts `/tf`.
//!
//! `tests/interop/README.md` has the details.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use crate::kit::{self, wait_exit};

const FRAMES: usize = 60;

/// `.venv/bin/python` if it can import cyclonedds; `None` with a printed reason otherwise
/// (a failure under CI, see [`skip_unless_ci`]).
fn cyclone_python() -> Option<PathBuf> {
    let py = kit::repo_root().join(".venv/bin/python");
    if !py.is_file() {
        skip_unless_ci(
            "the test venv",
            &format!(
                "interop: {} not found (tools/setup.sh creates it)",
                py.display()
            ),
        );
        return None;
    }
    let ok = Command::new(&py)
        .args(["-c", "import cyclonedds.idl, cyclonedds.domain"])
        .output();
    match ok {
        Ok(o) if o.status.success() => Some(py),
        Ok(o) => {
            skip_unless_ci(
                "cyclonedds",
                &format!(
                    "interop: cyclonedds is not importable from {} (tools/setup.sh installs \
                     tools/requirements.txt): {}",
                    py.display(),
                    String::from_utf8_lossy(&o.stderr)
                        .lines()
                        .last()
                        .unwrap_or("")
                ),
            );
            None
        }
        Err(e) => {
            skip_unless_ci(
                "the test venv",
                &format!("interop: cannot run {}: {e}", py.display()),
            );
            None
        }
    }
}

/// Skips with a printed reason, except under CI (`CI` set, as CI services do), where
/// `tools/setup.sh full` has installed what is missing: there the test fails.
fn skip_unless_ci(what: &str, reason: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must have {what} (tools/setup.sh full installs it): {reason}"
    );
    eprintln!("SKIPPED: {reason}");
}

/// The nodes' parameters; `tracker_extra` and `fusion_extra` are more YAML lines (indented
/// by four spaces) for those nodes' `ros__parameters`.
fn write_params(dir: &Path, tracker_extra: &str, fusion_extra: &str) -> PathBuf {
    let params = dir.join("params.yaml");
    // All nodes on simulated time from the peer's /clock (rosgraph_msgs/Clock, as `ros2 bag
    // play --clock` publishes it): the chunks the fusion node stamps itself must carry the
    // peer's time, not the wall clock's.
    let text = format!(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n\
         depth:\n  ros__parameters:\n    source: topic\n\
         tracker:\n  ros__parameters:\n    trajectory_out: {}\n{tracker_extra}\
         fusion:\n  ros__parameters:\n    mesh_out: {}\n{fusion_extra}",
        dir.join("traj.txt").display(),
        dir.join("mesh.ply").display()
    );
    std::fs::write(&params, text).expect("params file");
    params
}

/// The last `name=N` in a node's log (the nodes' exit summaries), the key matched whole: the
/// nodes declare their counters, so `images=` must not match `malformed_images=`.
fn counter_in_log(log: &str, name: &str) -> Option<u64> {
    let key = format!("{name}=");
    log.split(|c: char| c == '(' || c == ',' || c == ')' || c.is_whitespace())
        .rev()
        .filter_map(|token| token.strip_prefix(key.as_str()))
        .find_map(|v| v.parse().ok())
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
    let params = write_params(dir.path(), "", "");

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

// ------------------------------------------------------------------------- Fast DDS
//
// eProsima Fast DDS 2.9 (Debian 12's `libfastrtps-dev`; ROS 2's default DDS) as the camera:
// `tests/interop/fastdds_peer.cpp`, compiled here, publishes camera_info, images and depth
// at 10 Hz and counts the poses, `/tf` and map chunks that come back.

/// Frames and rate of the Fast DDS run (issue 15's target: at least 95 % of 120 images sent
/// at 10 Hz produce a pose that Fast DDS receives).
const FASTDDS_FRAMES: usize = 120;
const FASTDDS_RATE_HZ: f64 = 10.0;
/// Share of the images that must come back as a pose (and as a `/tf` transform).
const FASTDDS_MIN_POSE_SHARE: f64 = 0.95;

/// FNV-1a, for the peer binary's cache key.
fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for &b in *part {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // Separate the parts, so that ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The Fast DDS peer binary, compiled from `tests/interop/fastdds_peer.cpp` with `g++` (or
/// `$CXX`) against the system's Fast DDS and cached under the target directory, keyed by the
/// source, the flags and the compiler's version. `None`, with a printed reason, when the
/// compiler or Fast DDS is missing (a failure under CI, see [`skip_unless_ci`]). A source that
/// does not compile fails the test wherever it runs.
fn fastdds_peer() -> Option<PathBuf> {
    const FLAGS: [&str; 4] = ["-std=c++17", "-O2", "-Wall", "-Wextra"];
    const LIBS: [&str; 2] = ["-lfastrtps", "-lfastcdr"];
    let src = kit::repo_root().join("tests/interop/fastdds_peer.cpp");
    let source = std::fs::read(&src).unwrap_or_else(|e| panic!("{}: {e}", src.display()));
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".to_string());
    let version = match Command::new(&cxx).arg("--version").output() {
        Ok(o) if o.status.success() => o.stdout,
        _ => {
            skip_unless_ci(
                "a C++ compiler",
                &format!("fastdds interop: no C++ compiler `{cxx}` (apt-get install g++)"),
            );
            return None;
        }
    };
    // Debian's libfastrtps-dev puts the headers here; without them there is nothing to build.
    let header = Path::new("/usr/include/fastdds/dds/domain/DomainParticipant.hpp");
    if !header.is_file() {
        skip_unless_ci(
            "Fast DDS",
            &format!(
                "fastdds interop: {} not found (apt-get install libfastrtps-dev)",
                header.display()
            ),
        );
        return None;
    }
    let key = fnv1a(&[
        &source,
        FLAGS.join(" ").as_bytes(),
        LIBS.join(" ").as_bytes(),
        cxx.as_bytes(),
        &version,
    ]);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fastdds-peer");
    let exe = dir.join(format!("fastdds_peer-{key:016x}"));
    if exe.is_file() {
        return Some(exe);
    }
    std::fs::create_dir_all(&dir).expect("peer cache folder");
    // Built to a private name and renamed into place, so that a concurrent test never runs
    // a half-written binary.
    let tmp = dir.join(format!(
        "fastdds_peer-{key:016x}.{}.tmp",
        std::process::id()
    ));
    let started = Instant::now();
    let out = Command::new(&cxx)
        .args(FLAGS)
        .arg(&src)
        .arg("-o")
        .arg(&tmp)
        .args(LIBS)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cxx}: {e}"));
    assert!(
        out.status.success(),
        "{cxx} could not build {}:\n{}",
        src.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::rename(&tmp, &exe).expect("move the peer binary into place");
    eprintln!(
        "fastdds interop: built {} in {:.1} s",
        exe.display(),
        started.elapsed().as_secs_f64()
    );
    Some(exe)
}

/// The peer's input (see `read_manifest` in the peer): the sequence decoded to raw rgb8 and
/// little-endian f32 metre files with a manifest, so that the C++ side needs no PNG library.
/// Returns the manifest's path and the frames' stamps in ns.
fn write_peer_input(seq: &Path, out: &Path) -> (PathBuf, Vec<i64>) {
    use edam::io::dataset::{DatasetOptions, open_dataset};
    let s = open_dataset(seq, &DatasetOptions::default()).expect("the synthetic sequence opens");
    std::fs::create_dir_all(out).expect("peer input folder");
    let c = &s.camera;
    let k = c.k();
    let mut manifest = format!("{} {}\n", c.width, c.height);
    for v in k {
        manifest.push_str(&format!("{v:.17e} "));
    }
    manifest.push('\n');
    let mut stamps = Vec::new();
    for i in 0..s.len() {
        let f = s.load(i).expect("frame loads");
        let ns = (f.timestamp_s * 1e9).round() as i64;
        let rgb: Vec<u8> = f.color.data().iter().flatten().copied().collect();
        std::fs::write(out.join(format!("{i:04}.rgb")), rgb).expect("rgb file");
        let depth = f.depth_m.expect("the synthetic sequence has depth");
        let bytes: Vec<u8> = depth.data().iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(out.join(format!("{i:04}.depth")), bytes).expect("depth file");
        manifest.push_str(&format!("{ns} {i:04}.rgb {i:04}.depth\n"));
        stamps.push(ns);
    }
    let path = out.join("manifest.txt");
    std::fs::write(&path, manifest).expect("manifest");
    (path, stamps)
}

fn u64_of(v: &serde_json::Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} missing from the report"))
}

/// What [`run_fastdds_peer`] saw.
struct FastDdsRun {
    /// The peer's exit code (-1: killed by a signal, such as Fast DDS's abort).
    peer_rc: i32,
    /// Its JSON line, if it printed one.
    report: Option<serde_json::Value>,
    /// `edam launch`'s exit code after SIGTERM (`None`: it had to be killed).
    launch_rc: Option<i32>,
    /// Both logs, for assertion messages.
    context: String,
    launch_log: String,
}

/// Lighter settings than the defaults, for a test that runs beside the rest of the suite on
/// 2 cores: the tracker skips an image whenever tracking one takes it longer than the 100 ms
/// frame period (it always tracks the newest), so a busy CPU shows up as missing poses (up to
/// 31 of 120 here, with the defaults and a load average of 10). A quarter of the default
/// points per pyramid level (then none skipped in 8 runs), and 2 mm voxels instead of 1 mm.
const FASTDDS_TRACKER_PARAMS: &str = "    tracker:\n      level_settings:\n\
     \x20       - {max_iterations: 8, min_step: 0.00002, min_relative_decrease: 0.001, max_points: 750}\n\
     \x20       - {max_iterations: 10, min_step: 0.00002, min_relative_decrease: 0.001, max_points: 500}\n\
     \x20       - {max_iterations: 15, min_step: 0.00002, min_relative_decrease: 0.001, max_points: 400}\n";
const FASTDDS_FUSION_PARAMS: &str =
    "    tsdf:\n      voxel_size_m: 0.002\n      truncation_m: 0.008\n";

/// Runs the Fast DDS peer (plus `extra` arguments) against `edam launch` (depth source
/// `topic`, simulated time from the peer's `/clock`).
fn run_fastdds_peer(peer: &Path, dir: &Path, manifest: &Path, extra: &[&str]) -> FastDdsRun {
    let params = write_params(dir, FASTDDS_TRACKER_PARAMS, FASTDDS_FUSION_PARAMS);
    let mut launch_cmd = kit::edam();
    launch_cmd
        .args(["launch", "--localhost", "--params"])
        .arg(&params);
    let mut launch = kit::Proc::spawn("edam launch", launch_cmd, &dir.join("launch.log"));
    assert!(
        launch.wait_for_log("tracker started", 60.0),
        "the tracker did not start\n{}",
        launch.log_text()
    );
    let mut peer_cmd = Command::new(peer);
    peer_cmd
        .arg(manifest)
        .args([
            "--rate-hz",
            &FASTDDS_RATE_HZ.to_string(),
            "--image-readers",
            "2",
            "--camera-info-readers",
            "2",
            "--timeout-s",
            "60",
            "--clock",
        ])
        .args(extra)
        // Fast DDS also loads an XML profile named by these variables, or
        // DEFAULT_FASTRTPS_PROFILES.xml from its working directory (the test's own folder,
        // which has none): the peer's transport is set in code, and nothing around it should
        // change it.
        .env_remove("FASTRTPS_DEFAULT_PROFILES_FILE")
        .env_remove("FASTDDS_DEFAULT_PROFILES_FILE")
        .current_dir(dir);
    let mut p = kit::Proc::spawn("fastdds peer", peer_cmd, &dir.join("peer.log"));
    let peer_rc = wait_exit(&mut p, 240.0);
    let peer_log = p.log_text();
    let launch_rc = launch.stop(30.0);
    let launch_log = launch.log_text();
    let report = peer_log
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).expect("the peer's report is JSON"));
    FastDdsRun {
        peer_rc,
        report,
        launch_rc,
        context: format!("--- peer log\n{peer_log}\n--- launch log\n{launch_log}"),
        launch_log,
    }
}

#[test]
fn fastdds_peer_drives_the_nodes() {
    let Some(peer) = fastdds_peer() else {
        return;
    };
    if !kit::netns::enter(module_path!(), "fastdds_peer_drives_the_nodes") {
        return;
    }
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let seq = kit::synth_sequence(dir.path(), FASTDDS_FRAMES);
    let (manifest, stamps) = write_peer_input(&seq, &dir.path().join("peer-input"));
    let run = run_fastdds_peer(&peer, dir.path(), &manifest, &["--match-timeout-s", "60"]);
    let context = &run.context;
    // A Fast DDS 2.9 abort (issue 15: `OutputTrafficManager.hpp:87` when its reliable
    // camera_info writer matched a second edam reader that announced a multicast user-data
    // locator) shows as SIGABRT here: no exit code, no report.
    assert_eq!(run.peer_rc, 0, "the Fast DDS peer failed\n{context}");
    assert_eq!(
        run.launch_rc,
        Some(0),
        "edam launch did not stop cleanly\n{context}"
    );
    let r = run
        .report
        .unwrap_or_else(|| panic!("no JSON report from the peer\n{context}"));
    let brief = {
        let mut b = r.clone();
        b["poses"] = serde_json::json!("(left out)");
        b
    };
    eprintln!("fastdds peer report: {brief}");

    // Both edam readers of camera_info and of the images matched (the second camera_info
    // reader is where Fast DDS used to abort), and everything went out.
    assert_eq!(r["matched"]["camera_info_readers"], 2, "{brief}");
    assert_eq!(r["matched"]["image_readers"], 2, "{brief}");
    assert_eq!(u64_of(&r, "images_sent"), FASTDDS_FRAMES as u64, "{brief}");
    assert_eq!(u64_of(&r, "depths_sent"), FASTDDS_FRAMES as u64, "{brief}");
    assert_eq!(u64_of(&r, "write_failures"), 0, "{brief}");

    // Poses back at Fast DDS: at least 95 % of the images, each at a stamp the peer sent,
    // in order, near the ground truth (unaligned: the map frame is the first camera, which
    // is the GT world here).
    let want = (FASTDDS_FRAMES as f64 * FASTDDS_MIN_POSE_SHARE).ceil() as usize;
    let poses = r["poses"].as_array().unwrap();
    let mut frames_with_pose: Vec<usize> = poses
        .iter()
        .filter_map(|p| usize::try_from(p[1].as_i64().unwrap()).ok())
        .collect();
    frames_with_pose.sort_unstable();
    frames_with_pose.dedup();
    let missing: Vec<usize> = (0..FASTDDS_FRAMES)
        .filter(|i| frames_with_pose.binary_search(i).is_err())
        .collect();
    // The tracker's own count says where a shortfall comes from: images that never reached
    // it (DDS), or images it skipped because the CPU was too busy (not DDS).
    let tracker = |name: &str| {
        let line = run
            .launch_log
            .lines()
            .find(|l| l.contains("tracker: stopped"))
            .unwrap_or_else(|| panic!("no tracker summary in the launch log\n{context}"));
        counter_in_log(line, name).unwrap_or(0)
    };
    let (tracker_images, tracker_skipped) = (tracker("images"), tracker("images_skipped_overload"));
    eprintln!(
        "fastdds interop: the tracker got {tracker_images} of {FASTDDS_FRAMES} images and skipped \
         {tracker_skipped} for overload"
    );
    assert!(
        frames_with_pose.len() >= want,
        "poses reached Fast DDS for {} of {FASTDDS_FRAMES} images (want >= {want}); none for \
         frames {missing:?}; the tracker got {tracker_images} images and skipped \
         {tracker_skipped} of them because the CPU was busy\n{brief}\n{context}",
        frames_with_pose.len()
    );
    // Fast DDS -> edam: the images reached the tracker (best effort, so not necessarily all).
    assert!(
        tracker_images >= want as u64,
        "the tracker got {tracker_images} of the {FASTDDS_FRAMES} images"
    );
    assert_eq!(
        r["poses_stamp_unmatched"].as_array().unwrap().len(),
        0,
        "{brief}"
    );
    assert_eq!(r["poses_stamp_matched"], r["poses_received"], "{brief}");
    assert_eq!(r["pose_stamps_increasing"], true, "{brief}");
    assert_eq!(r["poses_finite"], true, "{brief}");
    assert!(
        f64_of(&r, "pose_quaternion_norm_error_max") < 1e-6,
        "{brief}"
    );
    assert_eq!(r["pose_frame_ids"], serde_json::json!(["map"]), "{brief}");
    let s = edam::io::dataset::open_dataset(&seq, &Default::default()).unwrap();
    // The tracker's world is its first keyframe's camera, which is frame 0 only when the
    // first image was tracked (under load it skips to the newest: frames 0-3 had no pose in
    // some runs, and unanchored that start-up offset alone read as 1.4 deg). So the poses
    // are compared in the ground truth's frame through the first pose, as `edam eval mesh
    // --gt-trajectory` does; one pose, so the drift over the sequence still counts.
    let pose_of = |p: &serde_json::Value| -> edam::geometry::Pose {
        let v: Vec<f64> = (2..9).map(|j| p[j].as_f64().unwrap()).collect();
        edam::geometry::Pose::from_parts(
            nalgebra::Translation3::new(v[0], v[1], v[2]),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                v[6], v[3], v[4], v[5],
            )),
        )
    };
    let first = poses
        .iter()
        .min_by_key(|p| p[0].as_i64().unwrap())
        .expect("poses");
    let first_index = usize::try_from(first[1].as_i64().unwrap()).unwrap();
    let gt_from_est = s.frames[first_index]
        .world_from_camera_gt
        .expect("synth writes GT")
        * pose_of(first).inverse();
    let (mut pos_err_max, mut rot_err_max) = (0.0f64, 0.0f64);
    for p in poses {
        let i = usize::try_from(p[1].as_i64().unwrap()).unwrap();
        assert_eq!(p[0].as_i64().unwrap(), stamps[i]);
        let gt = s.frames[i].world_from_camera_gt.expect("synth writes GT");
        let est = gt_from_est * pose_of(p);
        let d = (est.translation.vector - gt.translation.vector).norm();
        let a = est.rotation.angle_to(&gt.rotation);
        pos_err_max = pos_err_max.max(d);
        rot_err_max = rot_err_max.max(a);
    }
    assert!(
        pos_err_max < 2e-3,
        "pose position error against the GT up to {:.3} mm (want < 2 mm)",
        pos_err_max * 1e3
    );
    // Anchored at the first pose only, so this is the drift over the 120 frames too (1.1-1.4
    // deg measured in session 9, quiet and loaded).
    assert!(
        rot_err_max < 1.5f64.to_radians(),
        "pose rotation error against the GT up to {:.3} deg (want < 1.5)",
        rot_err_max.to_degrees()
    );

    // /tf (reliable) at Fast DDS: map -> endoscope_optical, one per pose, at the same stamps
    // and positions.
    assert_eq!(
        r["tf_frame_pairs"],
        serde_json::json!(["map -> endoscope_optical"]),
        "{brief}"
    );
    let tf = u64_of(&r, "tf_transforms");
    assert!(
        tf >= want as u64,
        "{tf} /tf transforms reached Fast DDS (want >= {want})\n{brief}"
    );
    assert_eq!(u64_of(&r, "tf_stamp_matched"), tf, "{brief}");
    // /tf is reliable, so it counts the poses the tracker published: every one of them also
    // reached Fast DDS on the best-effort pose topic.
    assert_eq!(
        u64_of(&r, "poses_received"),
        tf,
        "Fast DDS got {} poses but {tf} /tf transforms",
        r["poses_received"]
    );
    assert!(
        u64_of(&r, "tf_compared_with_pose") >= want as u64,
        "{brief}"
    );
    assert!(f64_of(&r, "tf_pose_position_diff_m_max") < 1e-9, "{brief}");

    // Map chunks (reliable, transient local): every chunk the fusion node published, well
    // formed, inside the GT mesh's box plus 5 mm, on the peer's clock.
    let chunks = u64_of(&r, "chunks_received");
    let published = counter_in_log(&run.launch_log, "chunks_published")
        .unwrap_or_else(|| panic!("no chunks_published in the fusion's summary\n{context}"));
    assert!(chunks > 0, "no map chunks reached Fast DDS\n{context}");
    assert_eq!(
        chunks, published,
        "the fusion node published {published} chunks, Fast DDS got {chunks}"
    );
    assert!(u64_of(&r, "triangles_total") >= 1000, "{brief}");
    assert_eq!(u64_of(&r, "chunks_bad_layout"), 0, "{brief}");
    assert_eq!(u64_of(&r, "chunks_bad_index"), 0, "{brief}");
    assert_eq!(u64_of(&r, "vertices_nonfinite"), 0, "{brief}");
    assert_eq!(r["chunk_frame_ids"], serde_json::json!(["map"]), "{brief}");
    let gt_mesh =
        edam::io::ply::read_ply(&seq.join("mesh_gt.ply")).expect("synth writes a GT mesh");
    let margin = 0.005f32;
    for axis in 0..3 {
        let lo = gt_mesh
            .vertices
            .iter()
            .map(|v| v[axis])
            .fold(f32::INFINITY, f32::min)
            - margin;
        let hi = gt_mesh
            .vertices
            .iter()
            .map(|v| v[axis])
            .fold(f32::NEG_INFINITY, f32::max)
            + margin;
        let (got_lo, got_hi) = (
            r["vertices_min_m"][axis].as_f64().unwrap(),
            r["vertices_max_m"][axis].as_f64().unwrap(),
        );
        assert!(
            f64::from(lo) <= got_lo && got_hi <= f64::from(hi),
            "map axis {axis}: {got_lo}..{got_hi} m is outside the GT mesh's box {lo}..{hi} m"
        );
    }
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

    eprintln!(
        "fastdds interop: poses for {} of {FASTDDS_FRAMES} images at {FASTDDS_RATE_HZ} Hz \
         (missing {missing:?}), {tf} /tf, {chunks} chunks ({} triangles), pose error vs GT max \
         {:.4} mm / {:.4} deg, image-to-pose p50 {} ms p95 {} ms, test {:.1} s",
        frames_with_pose.len(),
        r["triangles_total"],
        pos_err_max * 1e3,
        rot_err_max.to_degrees(),
        r["image_to_pose_ms_p50"],
        r["image_to_pose_ms_p95"],
        started.elapsed().as_secs_f64()
    );
}

/// Writers that offer XCDR2 only (Cyclone DDS's default for its Python writers; the peer's
/// `--xcdr2`): edam's RustDDS readers read XCDR1 only, so they must not match them, and must
/// say which writer on which topic they refused, and why (vendor/rustdds/EDAM-PATCH.md).
/// Cyclone and not Fast DDS: Fast DDS 2.9 announces no data representation at all, even when
/// its writer's policy is set to XCDR2 (seen on the wire), so its writers always match.
#[test]
fn xcdr2_writers_are_named_in_a_warning() {
    let Some(python) = cyclone_python() else {
        return;
    };
    if !kit::netns::enter(module_path!(), "xcdr2_writers_are_named_in_a_warning") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = kit::synth_sequence(dir.path(), 2);
    let params = write_params(dir.path(), "", "");
    let mut launch_cmd = kit::edam();
    launch_cmd
        .args(["launch", "--localhost", "--params"])
        .arg(&params);
    let mut launch = kit::Proc::spawn("edam launch", launch_cmd, &dir.path().join("launch.log"));
    assert!(
        launch.wait_for_log("tracker started", 60.0),
        "the tracker did not start\n{}",
        launch.log_text()
    );
    // The peer gives up after 15 s without matches.
    let mut peer_cmd = Command::new(&python);
    peer_cmd
        .arg(kit::repo_root().join("tests/interop/cyclone_peer.py"))
        .arg(&seq)
        .args(["--image-readers", "2", "--match-timeout-s", "15", "--xcdr2"]);
    let mut peer = kit::Proc::spawn("cyclone peer", peer_cmd, &dir.path().join("peer.log"));
    let peer_rc = wait_exit(&mut peer, 120.0);
    let peer_log = peer.log_text();
    let launch_rc = launch.stop(30.0);
    let launch_log = launch.log_text();
    let context = format!("--- peer log\n{peer_log}\n--- launch log\n{launch_log}");
    assert_eq!(peer_rc, 1, "the peer should not have matched\n{context}");
    assert_eq!(
        launch_rc,
        Some(0),
        "edam launch did not stop cleanly\n{context}"
    );
    let r: serde_json::Value = peer_log
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap())
        .unwrap_or_else(|| panic!("no JSON report from the peer\n{context}"));
    for (topic, key, matched) in [
        ("rt/endoscope/image_raw", "image_raw", "image_readers"),
        (
            "rt/endoscope/camera_info",
            "camera_info",
            "camera_info_readers",
        ),
        ("rt/endoscope/depth", "depth", "depth_readers"),
    ] {
        assert_eq!(r["matched"][matched], 0, "{r}");
        let guid = r["writer_guids"][key].as_str().unwrap();
        let line = launch_log
            .lines()
            .find(|l| {
                l.contains("not matching remote writer")
                    && l.contains(guid)
                    && l.contains(&format!("{topic:?}"))
            })
            .unwrap_or_else(|| {
                panic!("no warning names the XCDR2 writer {guid} on {topic}\n{context}")
            });
        assert!(
            line.contains("WARN")
                && line.contains("offers data representation XCDR2")
                && line.contains("accepts only XCDR1"),
            "{line}"
        );
        eprintln!("xcdr2: {line}");
    }
    let warnings = launch_log
        .lines()
        .filter(|l| l.contains("not matching remote writer"))
        .count();
    eprintln!("xcdr2: {warnings} warnings in the launch log");
}
