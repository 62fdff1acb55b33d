//! Shared helpers: paths to the binary and to optional real data, and running commands.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `edam` binary built for this test run.
pub fn edam() -> Command {
    Command::new(env!("CARGO_BIN_EXE_edam"))
}

/// Runs a command, returning its output.
pub fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("the edam binary runs")
}

/// stdout and stderr of an output, for assertion messages.
pub fn text(out: &Output) -> String {
    format!(
        "status {:?}\n--- stdout\n{}\n--- stderr\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The repository root.
pub fn repo_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The Hamlyn rectified01 folder: `EDAM_HAMLYN_DIR`, else `../shared/data/hamlyn/rectified01`
/// beside the repository. `None` (and a printed reason) when it is absent, so tests that need
/// real data skip instead of failing on machines without it; under CI a missing data set fails.
pub fn hamlyn_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("EDAM_HAMLYN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("../shared/data/hamlyn/rectified01"));
    if dir.join("image01").is_dir() {
        Some(dir)
    } else {
        // Under CI (`CI` set; `.ci/run` sets it) the data set must be there: a skip would hide
        // that the real-data tests never ran.
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must have the Hamlyn data at {} (set EDAM_HAMLYN_DIR)",
            dir.display()
        );
        eprintln!(
            "SKIPPED: Hamlyn data not found at {} (set EDAM_HAMLYN_DIR)",
            dir.display()
        );
        None
    }
}

/// Network isolation for tests that open DDS sockets.
///
/// Every such test starts with `if !kit::netns::enter(module_path!(), "test_name") { return; }`.
/// Outside a namespace, `enter` re-runs this one test inside a fresh user + network namespace
/// that has only loopback (`unshare -rn`, loopback up with multicast and a 224.0.0.0/4 route),
/// waits for it, asserts that it passed and returns false. Inside, it checks that loopback is
/// the only interface and returns true. So `cargo test` never sends DDS traffic outside
/// 127.0.0.0/8, wherever it runs. Set `EDAM_SKIP_DDS_TESTS=1` to skip them on a machine
/// without user namespaces (they fail loudly otherwise, rather than pass unseen).
pub mod netns {
    use std::process::Command;

    const INSIDE: &str = "EDAM_TEST_IN_NETNS";

    /// Interfaces of the current network namespace (from `/proc/self/net/dev`, which, unlike
    /// `/sys/class/net`, follows the namespace).
    pub fn interfaces() -> Vec<String> {
        let text = std::fs::read_to_string("/proc/self/net/dev").unwrap_or_default();
        text.lines()
            .skip(2)
            .filter_map(|l| l.split(':').next())
            .map(|s| s.trim().to_string())
            .collect()
    }

    /// True inside the isolated namespace; false after running the test there.
    pub fn enter(module_path: &str, test: &str) -> bool {
        if std::env::var_os(INSIDE).is_some() {
            let ifs = interfaces();
            assert_eq!(
                ifs,
                vec!["lo".to_string()],
                "refusing to run DDS: this namespace has interfaces {ifs:?}"
            );
            return true;
        }
        if std::env::var_os("EDAM_SKIP_DDS_TESTS").is_some() {
            eprintln!("SKIPPED: {test}: EDAM_SKIP_DDS_TESTS is set");
            return false;
        }
        // libtest names tests by module path without the crate name.
        let name = match module_path.split_once("::") {
            Some((_, rest)) => format!("{rest}::{test}"),
            None => test.to_string(),
        };
        // One DDS test at a time: each starts several processes, and timing bounds mean
        // little when five such tests share two cores. The lock is released on drop.
        let lock_path =
            std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("edam-dds-tests.lock");
        let lock = std::fs::File::create(&lock_path).expect("lock file");
        lock.lock().expect("lock the DDS test lock file");
        let exe = std::env::current_exe().expect("the test binary's path");
        let script = "ip link set lo up && ip link set lo multicast on && \
                      ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"";
        let status = Command::new("unshare")
            .args(["-rn", "sh", "-c", script])
            .arg(&exe)
            .args([name.as_str(), "--exact", "--nocapture", "--test-threads=1"])
            .env(INSIDE, "1")
            .env("ROS_LOCALHOST_ONLY", "1")
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info,rustdds=error,ros2_client=warn".into()))
            .status()
            .expect("unshare (util-linux) and ip (iproute2) are installed: tools/setup.sh installs them");
        assert!(
            status.success(),
            "{name} failed inside its network namespace ({status}); if `unshare -rn` itself \
             failed, this machine lacks user namespaces: set EDAM_SKIP_DDS_TESTS=1 to skip"
        );
        false
    }
}

/// A child process that is stopped (SIGTERM, then SIGKILL) when dropped, with its output in a
/// log file for assertion messages.
pub struct Proc {
    /// The child.
    pub child: std::process::Child,
    /// Its combined stdout/stderr.
    pub log: PathBuf,
    /// What it is (for messages).
    pub name: String,
}

impl Proc {
    /// Starts `cmd` with output to `log`.
    pub fn spawn(name: &str, mut cmd: Command, log: &Path) -> Proc {
        let out = std::fs::File::create(log).expect("log file");
        let err = out.try_clone().expect("log file");
        let child = cmd
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Proc {
            child,
            log: log.to_path_buf(),
            name: name.to_string(),
        }
    }

    /// The log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGTERM and wait up to `timeout_s`; returns the exit code (None if killed).
    pub fn stop(&mut self, timeout_s: f64) -> Option<i32> {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(timeout_s);
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s.code();
            }
            if std::time::Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                return None;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    /// SIGKILL now (a crash).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits until the log contains `needle` (true) or `timeout_s` passes (false).
    pub fn wait_for_log(&self, needle: &str, timeout_s: f64) -> bool {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(timeout_s);
        while std::time::Instant::now() < deadline {
            if self.log_text().contains(needle) {
                return true;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        false
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.stop(5.0);
        }
    }
}

/// Synthesises a small tube sequence (320x256) into `dir` and returns its path.
pub fn synth_sequence(dir: &Path, frames: usize) -> PathBuf {
    let seq = dir.join("sequence");
    let out = run(edam()
        .args([
            "synth",
            "--scene",
            "tube",
            "--frames",
            &frames.to_string(),
            "--out",
        ])
        .arg(&seq));
    assert!(out.status.success(), "{}", text(&out));
    seq
}

/// `key=value` from a node's final summary line (`tracker: stopped (a=1, b=2, ...)`); `None`
/// when the node has no such counter (a node that declares its counters lists every one).
pub fn summary_counter(log: &str, key: &str) -> Option<u64> {
    log.lines()
        .rev()
        .find(|l| l.contains(": stopped ("))
        .and_then(|l| {
            l.split(['(', ',', ')']).map(str::trim).find_map(|kv| {
                kv.strip_prefix(&format!("{key}="))
                    .and_then(|v| v.parse().ok())
            })
        })
}

/// Waits for `p` to exit within `timeout_s` and returns its exit code; kills it and fails the
/// test otherwise.
pub fn wait_exit(p: &mut Proc, timeout_s: f64) -> i32 {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(timeout_s);
    loop {
        if let Some(s) = p.child.try_wait().expect("child status") {
            return s.code().unwrap_or(-1);
        }
        if std::time::Instant::now() > deadline {
            p.kill();
            panic!(
                "{} did not finish within {timeout_s} s:\n{}",
                p.name,
                p.log_text()
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Stops every process (SIGTERM, up to 20 s each) and asserts that each exited cleanly.
pub fn stop_cleanly(procs: &mut [&mut Proc]) {
    for p in procs.iter_mut() {
        assert_eq!(
            p.stop(20.0),
            Some(0),
            "{} did not exit cleanly:\n{}",
            p.name,
            p.log_text()
        );
    }
}

/// Starts `edam node KIND --localhost --params PARAMS`, logging to `DIR/KIND{tag}.log`.
pub fn node(kind: &str, params: &Path, dir: &Path, tag: &str) -> Proc {
    let mut cmd = edam();
    cmd.args(["node", kind, "--localhost", "--params"])
        .arg(params);
    Proc::spawn(
        &format!("{kind} node"),
        cmd,
        &dir.join(format!("{kind}{tag}.log")),
    )
}

/// ATE RMSE (mm, SE(3)-aligned) of trajectory `traj` against `seq`'s ground truth.
pub fn ate_mm(seq: &Path, traj: &Path) -> f64 {
    let out = run(edam()
        .args(["eval", "traj", "--json", "--gt"])
        .arg(seq.join("groundtruth.txt"))
        .arg("--est")
        .arg(traj));
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("eval traj JSON");
    v["ate_rmse_mm"].as_f64().expect("ate_rmse_mm")
}
