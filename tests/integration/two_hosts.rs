//! Two hosts (issue 16, item 5): the node set split over two network namespaces joined by a
//! veth pair, so that discovery and data cross a real link between two addresses rather
//! than loopback. Loopback-only tests cannot catch a participant that announces a locator
//! its peer cannot reach (`127.0.0.1`, or the wrong interface's address).
//!
//! The test's own parent namespace has only loopback (`kit::netns`); inside it the test
//! creates two child namespaces ("hosts"), moves one end of a veth pair into each and gives
//! them addresses it picks itself (10.77.0.1 and 10.77.0.2): the pair is the only link
//! either host has, and nothing in the parent routes anywhere, so no packet can leave the
//! test. Host A runs the camera (`edam replay`) and the depth node, host B the tracker and
//! the fusion node: images and depth go A -> B, the tracker's depth requests B -> A.

// Helpers outside #[test] functions unwrap too: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::kit::{self, Proc, ate_mm, netns, text, wait_exit};

/// The two addresses, one per host, on a /24 of their own.
const ADDR: [&str; 2] = ["10.77.0.1", "10.77.0.2"];
const IFACE: [&str; 2] = ["edam-a", "edam-b"];

/// Two network namespaces, each held open by a sleeping process, joined by a veth pair.
struct Hosts {
    holders: [Child; 2],
}

fn sh(script: &str) {
    let out = Command::new("sh").args(["-c", script]).output().unwrap();
    assert!(
        out.status.success(),
        "`{script}` failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Hosts {
    fn create() -> Hosts {
        let holder = || {
            Command::new("unshare")
                .args(["-n", "sleep", "3600"])
                .stdin(Stdio::null())
                .spawn()
                .expect("unshare (util-linux)")
        };
        let holders = [holder(), holder()];
        let hosts = Hosts { holders };
        // `unshare` has made the namespace once the holder's netns differs from ours.
        let ours = std::fs::read_link("/proc/self/ns/net").unwrap();
        for h in &hosts.holders {
            let path = format!("/proc/{}/ns/net", h.id());
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            while std::fs::read_link(&path).ok().is_none_or(|ns| ns == ours) {
                assert!(
                    std::time::Instant::now() < deadline,
                    "the host namespace did not appear"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        sh(&format!(
            "ip link add {} type veth peer name {}",
            IFACE[0], IFACE[1]
        ));
        for i in 0..2 {
            let pid = hosts.holders[i].id();
            sh(&format!("ip link set {} netns {pid}", IFACE[i]));
            // Loopback up (a participant talks to itself there), the veth end up with its
            // address, and multicast (SPDP discovery) routed over the veth.
            sh(&format!(
                "nsenter -t {pid} -n sh -c 'ip link set lo up && ip addr add {}/24 dev {} && \
                 ip link set {} up && ip link set {} multicast on && \
                 ip route add 224.0.0.0/4 dev {}'",
                ADDR[i], IFACE[i], IFACE[i], IFACE[i], IFACE[i]
            ));
        }
        // Nothing is left in the parent but loopback.
        assert_eq!(netns::interfaces(), vec!["lo".to_string()]);
        hosts
    }

    /// `program args..` in host `i`'s namespace (nsenter execs it: the child's pid is the
    /// program's, so SIGTERM reaches it). Not restricted to loopback: the nodes must use the
    /// veth.
    fn command(&self, i: usize, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.args(["-t", &self.holders[i].id().to_string(), "-n", "--"])
            .arg(program)
            .env_remove("ROS_LOCALHOST_ONLY");
        c
    }

    fn edam(&self, i: usize) -> Command {
        self.command(i, Path::new(env!("CARGO_BIN_EXE_edam")))
    }

    /// Runs `script` with `sh` in host `i`.
    fn sh(&self, i: usize, script: &str) -> std::process::Output {
        self.command(i, Path::new("/bin/sh"))
            .args(["-c", script])
            .output()
            .unwrap()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for h in &mut self.holders {
            let _ = h.kill();
            let _ = h.wait();
        }
    }
}

/// How the camera streams cross the link.
#[derive(Debug, Clone, Copy)]
struct Camera {
    /// Reliable (lost fragments repaired) rather than best effort.
    reliable: bool,
    /// JPEG on `/endoscope/image_raw/compressed` rather than raw `rgb8`.
    jpeg: bool,
}

fn write_params(dir: &Path, camera: Camera) -> std::path::PathBuf {
    let p = dir.join("params.yaml");
    let d = dir.display();
    let reliability = if camera.reliable {
        "reliable"
    } else {
        "best_effort"
    };
    let transport = if camera.jpeg { "compressed" } else { "raw" };
    let input = format!("    image_reliability: {reliability}\n    image_transport: {transport}\n");
    std::fs::write(
        &p,
        format!(
            "depth:\n  ros__parameters:\n    source: topic\n{input}\
             tracker:\n  ros__parameters:\n    trajectory_out: {d}/traj.txt\n{input}\
             fusion:\n  ros__parameters:\n    mesh_out: {d}/mesh.ply\n    snapshot_path: {d}/map.edamsnap\n"
        ),
    )
    .unwrap();
    p
}

fn counter(log: &str, key: &str) -> u64 {
    kit::summary_counter(log, key)
        .unwrap_or_else(|| panic!("no counter {key} in the node's summary:\n{log}"))
}

/// What one run over the two hosts gave.
struct Run {
    images: u64,
    tracked: u64,
    skipped_overload: u64,
    keyframes: u64,
    depth_published: u64,
    fusion_log: String,
    ate_mm: f64,
}

/// The camera and the depth node on host A, the tracker and the fusion node on host B; with
/// `reliable`, the camera streams are reliable end to end (publisher and readers).
fn run_split(hosts: &Hosts, dir: &Path, seq: &Path, camera: Camera) -> Run {
    let params = write_params(dir, camera);
    let node = |host: usize, kind: &str| {
        let mut cmd = hosts.edam(host);
        cmd.args(["node", kind, "--params"]).arg(&params);
        Proc::spawn(
            &format!("{kind} node (host {host})"),
            cmd,
            &dir.join(format!("{kind}.log")),
        )
    };
    let mut depth = node(0, "depth");
    let mut tracker = node(1, "tracker");
    let mut fusion = node(1, "fusion");
    let mut cmd = hosts.edam(0);
    // Waits for two image subscribers: the depth node beside it and the tracker across the
    // link, so discovery over the veth is part of what must work.
    cmd.arg("replay")
        .arg(seq)
        .args(["--with-depth", "--wait-for-subscribers", "2", "--json"]);
    if camera.reliable {
        cmd.arg("--reliable-images");
    }
    if camera.jpeg {
        cmd.args(["--compressed", "jpeg"]);
    }
    let mut rep = Proc::spawn("replay (host 0)", cmd, &dir.join("replay.log"));
    assert_eq!(wait_exit(&mut rep, 120.0), 0, "{}", rep.log_text());
    let report: serde_json::Value =
        serde_json::from_str(rep.log_text().lines().last().unwrap()).unwrap();
    std::thread::sleep(Duration::from_millis(2000));
    kit::stop_cleanly(&mut [&mut depth, &mut tracker, &mut fusion]);
    let (t, dl) = (tracker.log_text(), depth.log_text());
    eprintln!("replay: {report}");
    eprintln!("{}", t.lines().last().unwrap_or_default());
    eprintln!("{}", dl.lines().last().unwrap_or_default());
    let fl = fusion.log_text();
    eprintln!(
        "{}",
        fl.lines()
            .rfind(|l| l.contains(": stopped ("))
            .unwrap_or_default()
    );
    Run {
        images: report["images"].as_u64().unwrap(),
        tracked: counter(&t, "ok") + counter(&t, "degraded"),
        skipped_overload: counter(&t, "images_skipped_overload"),
        keyframes: counter(&t, "keyframes"),
        depth_published: counter(&dl, "published"),
        fusion_log: fusion.log_text(),
        ate_mm: ate_mm(seq, &dir.join("traj.txt")),
    }
}

/// Asserts that at least `min_share` of the images got a pose on host B, that depth crossed
/// the link on the tracker's requests and that the keyframes reached the fusion node.
fn assert_tracked_over_the_link(r: &Run, what: &str, min_share: f64, max_ate_mm: Option<f64>) {
    // Images the tracker skipped for overload (a loaded machine: CI runs a debug build) are
    // its choice, not losses; but most must be tracked.
    let share = (r.tracked + r.skipped_overload) as f64 / r.images as f64;
    eprintln!(
        "{what}: {} of {} images tracked ({:.1} %), {} keyframes, {} depth maps, ATE {:.3} mm",
        r.tracked,
        r.images,
        100.0 * share,
        r.keyframes,
        r.depth_published,
        r.ate_mm
    );
    assert!(
        share >= min_share && r.tracked as f64 >= 0.6 * r.images as f64,
        "{what}: {} of {} images tracked, {} skipped for overload",
        r.tracked,
        r.images,
        r.skipped_overload
    );
    // Depth crossed the link on request, and keyframes reached the fusion node.
    assert!(
        r.keyframes >= 2 && r.depth_published >= r.keyframes,
        "{what}"
    );
    // Every keyframe the tracker sent (but one in flight at the stop) reached the fusion
    // node, and each was fused or, built across a re-anchor, counted as not fused.
    let f = |k: &str| counter(&r.fusion_log, k);
    assert!(
        f("keyframes_received") + 1 >= r.keyframes
            && f("keyframes_fused") + f("keyframes_reanchor_not_fused") + 1
                >= f("keyframes_received")
            && f("keyframes_fused") >= 2,
        "{what}: {}",
        r.fusion_log
            .lines()
            .rfind(|l| l.contains(": stopped ("))
            .unwrap_or_default()
    );
    if let Some(max) = max_ate_mm {
        assert!(r.ate_mm < max, "{what}: ATE {} mm", r.ate_mm);
    }
}

#[test]
fn nodes_on_two_hosts_joined_by_a_veth_pair_discover_each_other_and_track() {
    if !netns::enter(
        module_path!(),
        "nodes_on_two_hosts_joined_by_a_veth_pair_discover_each_other_and_track",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = kit::synth_sequence(dir.path(), 120);
    let hosts = Hosts::create();
    // The link itself: each host reaches the other's address and nothing else.
    let route = hosts.sh(0, &format!("ip route get {}", ADDR[1]));
    assert!(
        route.status.success() && String::from_utf8_lossy(&route.stdout).contains(IFACE[0]),
        "{route:?}"
    );
    let outside = hosts.sh(0, "ip route get 192.0.2.1");
    assert!(
        !outside.status.success(),
        "host A must have no route out of the test: {outside:?}"
    );

    let clean = dir.path().join("clean");
    std::fs::create_dir_all(&clean).unwrap();
    let camera = Camera {
        reliable: false,
        jpeg: false,
    };
    let r = run_split(&hosts, &clean, &seq, camera);
    assert_tracked_over_the_link(&r, "clean link", 0.9, Some(0.5));
}

/// Drops `permille` of the datagrams each host sends on its veth end (nftables, random per
/// datagram), and delays them where the kernel has netem. Returns what was applied, or why
/// not.
fn degrade_link(hosts: &Hosts, permille: u32, delay_ms: u32) -> Result<String, String> {
    let mut applied = Vec::new();
    for (i, iface) in IFACE.iter().enumerate() {
        let rules = format!(
            "table inet edam_loss {{\n  chain out {{\n    type filter hook output priority 0;\n    \
             oifname \"{iface}\" numgen random mod 1000 < {permille} counter drop\n  }}\n}}"
        );
        let out = hosts.sh(i, &format!("nft -f - <<'EOF'\n{rules}\nEOF"));
        if !out.status.success() {
            return Err(format!("nft: {}", text(&out)));
        }
        let out = hosts.sh(
            i,
            &format!("tc qdisc add dev {iface} root netem delay {delay_ms}ms"),
        );
        if out.status.success() {
            applied.push(format!("{iface}: netem delay {delay_ms} ms"));
        } else {
            applied.push(format!(
                "{iface}: no delay (netem: {})",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
    }
    Ok(applied.join("; "))
}

/// Datagrams the loss rule dropped on host `i`.
fn dropped_datagrams(hosts: &Hosts, i: usize) -> u64 {
    let out = hosts.sh(i, "nft list table inet edam_loss");
    let s = String::from_utf8_lossy(&out.stdout).to_string();
    s.split("packets ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no drop counter in {s}"))
}

#[test]
fn nodes_on_two_hosts_keep_tracking_over_a_lossy_link() {
    if !netns::enter(
        module_path!(),
        "nodes_on_two_hosts_keep_tracking_over_a_lossy_link",
    ) {
        return;
    }
    if Command::new("nft").arg("--version").output().is_err() {
        // Under CI the tool must be there (tools/setup.sh full installs it).
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must have nft (nftables): tools/setup.sh full installs it"
        );
        eprintln!("SKIPPED: nft (nftables) is not installed: tools/setup.sh full installs it");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = kit::synth_sequence(dir.path(), 300);
    let hosts = Hosts::create();
    // 2 % of datagrams lost each way. nftables (`tools/setup.sh full` installs it) drops
    // whole UDP datagrams; netem, where the kernel has it, adds the 5 ms delay (this
    // machine's kernel is built without it: CONFIG_NET_SCH_NETEM is not set).
    let applied = match degrade_link(&hosts, 20, 5) {
        Ok(a) => a,
        Err(e) => panic!("cannot make the link lossy: {e}"),
    };
    eprintln!("link: 2 % loss each way; {applied}");
    // The camera reliable and JPEG-compressed (ARCHITECTURE, "A lossy link between hosts").
    // Best effort loses nearly every raw frame here: a 320x256 rgb8 image is about 200
    // datagrams of 1.2 kB, and one lost datagram loses the frame (5 of 120 tracked when
    // tried). Reliable raw frames are repaired, but the repairs fall behind (image age 1.1 s,
    // 70 of 300 tracked); JPEG frames are about 20 datagrams.
    let camera = Camera {
        reliable: true,
        jpeg: true,
    };
    let r = run_split(&hosts, dir.path(), &seq, camera);
    let dropped = [dropped_datagrams(&hosts, 0), dropped_datagrams(&hosts, 1)];
    eprintln!(
        "datagrams dropped: host A {}, host B {}",
        dropped[0], dropped[1]
    );
    assert!(
        dropped[0] > 0 && dropped[1] > 0,
        "the loss rule dropped nothing: {dropped:?}"
    );
    // 235-287 of 300 tracked in 17 runs (release and debug builds); most of the rest is the
    // start, waiting for the first depth across the lossy link (initialising 29). The
    // trajectory is not asserted: it is worse than on a clean link and varies from run to
    // run (ATE 1.0-104 mm, once 6.8 m, against 0.1). A solve that diverged by 94-372 mm a
    // frame is now lost by the speed gate (`status.max_speed_m_s`), but a slower divergence
    // is not caught: an open problem (ARCHITECTURE, "Two hosts, and a lossy link").
    assert_tracked_over_the_link(&r, "2 % loss", 0.8, None);
}
