//! `edam bench pipeline`: the three nodes over DDS, fed by the headless publisher, measured
//! from outside. The demo runs the same thing on a short sequence.
//!
//! It starts `edam launch` (three node processes), plays the dataset in-process as a camera,
//! listens to `/edam/pose`, `/edam/map_chunk` and `/edam/status` with a probe, samples the
//! nodes' resident memory every second, stops the nodes with SIGTERM (they write the
//! trajectory and the mesh), and scores both against the ground truth when there is one.
//! Unless `--no-isolate`, it first re-runs itself inside a new network namespace that has
//! only loopback, so nothing is ever sent beyond 127.0.0.0/8.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use edam::ros::context::NetworkSettings;
use edam::ros::probe::Probe;
use edam::ros::replay::{ReplayOptions, replay_dataset};

/// Arguments of `edam bench pipeline`.
#[derive(Debug, Clone, clap::Args)]
pub struct PipelineArgs {
    /// Dataset to play; none: synthesise a tube sequence into OUT/sequence.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Frames to synthesise.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Width of the synthesised frames.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Height of the synthesised frames.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Params file for the nodes (e.g. config/edam.yaml); none: built-in defaults. Either
    /// way the outputs go to OUT (the file's `trajectory_out`, `mesh_out`, `snapshot_path`
    /// and `output_dir` are replaced in OUT/params.yaml, which the nodes read), and --depth,
    /// when given, replaces its depth source.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Depth source: topic (the dataset's depth, as a stereo scope would give) or network
    /// (the ONNX model); default: the params file's, else topic.
    #[arg(long)]
    pub depth: Option<String>,
    /// Frames per second of the camera.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Play forwards and backwards (continuous motion) until --duration-s.
    #[arg(long)]
    pub bounce: bool,
    /// Seconds to play (with --bounce).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Share of image messages not sent.
    #[arg(long, default_value_t = 0.0)]
    pub drop_fraction: f64,
    /// Bursts `FACTOR,ON_S,EVERY_S`: for ON_S seconds out of every EVERY_S, images come
    /// FACTOR times as often (`3,2,6`: 90 Hz for 2 s in every 6 at 30 Hz); the report splits
    /// the latency and the pose share into inside and outside the bursts.
    #[arg(long, value_parser = super::ros::parse_burst)]
    pub burst: Option<edam::ros::replay::Burst>,
    /// Publish the camera's images compressed (jpeg or png, encoded before they are due, as
    /// a camera driver would) on /endoscope/image_raw/compressed, and run the depth and
    /// tracker nodes with `image_transport: compressed` (over the params file's): each node
    /// then receives tens of kilobytes an image instead of 0.9 MB and decodes only the
    /// images it uses.
    #[arg(long, value_name = "CODEC")]
    pub compressed: Option<edam::msgs::compressed::Codec>,
    /// Output folder.
    #[arg(long, default_value = "out/pipeline")]
    pub out: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Do not re-run inside an isolated network namespace (the caller isolated it, or
    /// ROS_LOCALHOST_ONLY=1 is enough for you).
    #[arg(long)]
    pub no_isolate: bool,
    /// Pin everything (the nodes, the replay, the probe, the burners) to these CPUs, as
    /// `taskset -c` does (`0`, `0,2`, `0-1`): overload on purpose, on any machine.
    #[arg(long)]
    pub cpus: Option<String>,
    /// Run N busy-loop threads (niceness 0, like the tracker) beside the nodes while the
    /// camera plays: other load at the tracker's priority. (It takes ten times more from the
    /// niced depth and fusion nodes than from the tracker: see --cpu-share for a slower CPU.)
    #[arg(long, default_value_t = 0)]
    pub burn_cpu: usize,
    /// Give the node processes only this share of the CPUs' time (a CPU cgroup with a
    /// quota per 10 ms): a CPU that much slower for every node alike, their niceness still
    /// deciding among them, while the camera and the probe keep real time. Needs a writable
    /// cgroup (root).
    #[arg(long, default_value_t = 1.0)]
    pub cpu_share: f64,
    /// Make every CPU this slower while the camera plays (`edam bench slow-cpu --speed F`
    /// beside the nodes, under `chrt -f 1`; root): each core keeps F of its time, taken in
    /// every 2 ms, for the nodes, the camera and the probe alike. Closer to a slower machine
    /// than --cpu-share, whose quota the CPUs share: there a niced node on one core slows
    /// the tracker on the other.
    #[arg(long, default_value_t = 1.0)]
    pub cpu_speed: f64,
    /// Give the depth node alone this share of the CPUs' time (its own CPU cgroup, which it
    /// joins within a second of the first pose, so that its start-up, the model loading,
    /// and the map's anchoring are the same as without): a depth network starved on
    /// purpose, reproducibly, while the tracker and the fusion keep their CPU (root).
    #[arg(long, default_value_t = 1.0)]
    pub depth_cpu_share: f64,
    /// Run a viewer beside the nodes that subscribes to every output topic (reliable where
    /// the topic is) and never reads: a slow consumer; the report's memory shows whether it
    /// grows any node.
    #[arg(long)]
    pub stalled_viewer: bool,
    /// Niceness per node, `node=N`, over `edam launch`'s defaults (passed to it as its
    /// `--nice`): the priorities among the nodes on a CPU too slow for them.
    #[arg(long, value_delimiter = ',')]
    pub nice: Vec<String>,
    /// Compare with DDS Security: run the pipeline plain and secured with this keystore
    /// (Enforce; the enclaves of `edam security keystore create DIR --edam-enclaves`),
    /// alternating, --pairs times each, and report both and their medians.
    #[arg(long)]
    pub security: Option<PathBuf>,
    /// Plain + secure run pairs with --security.
    #[arg(long, default_value_t = 1)]
    pub pairs: usize,
}

/// A CPU cgroup (v1 `cpu` controller or v2 `cpu.max`) that gives the node processes
/// `share` of the time of the CPUs they may use, in 10 ms periods: a slower CPU for all of
/// them alike, their niceness still deciding among them. Removed on drop. (Stopping the
/// nodes with SIGSTOP / SIGCONT, as `cpulimit` does, broke DDS discovery: epoll_wait fails
/// with EINTR after a stop, which RustDDS does not retry.)
struct CpuCgroup {
    dir: PathBuf,
}

impl CpuCgroup {
    const PERIOD_US: u64 = 10_000;

    /// A cgroup `edam-bench-<pid><suffix>` with `share` of `cpus` CPUs; `flag` names the
    /// option in errors.
    fn create(share: f64, cpus: usize, flag: &str, suffix: &str) -> anyhow::Result<Self> {
        anyhow::ensure!(
            share.is_finite() && share > 0.0 && share < 1.0,
            "{flag} {share}: expected a fraction in (0, 1)"
        );
        // The kernel's smallest quota is 1 ms.
        let quota_us = ((share * cpus.max(1) as f64 * Self::PERIOD_US as f64) as u64).max(1000);
        let name = format!("edam-bench-{}{suffix}", std::process::id());
        let v1 = Path::new("/sys/fs/cgroup/cpu");
        let v2 = Path::new("/sys/fs/cgroup");
        let write = |path: PathBuf, text: String| {
            std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
        };
        let hint = format!(
            "{flag} needs a writable CPU cgroup (root, or a delegated cgroup); \
             --cpus and --burn-cpu need none"
        );
        if v1.join("cpu.cfs_quota_us").is_file() {
            let dir = v1.join(name);
            std::fs::create_dir(&dir)
                .with_context(|| format!("cannot create {} ({hint})", dir.display()))?;
            let cg = Self { dir };
            write(
                cg.dir.join("cpu.cfs_period_us"),
                Self::PERIOD_US.to_string(),
            )?;
            write(cg.dir.join("cpu.cfs_quota_us"), quota_us.to_string())?;
            Ok(cg)
        } else if std::fs::read_to_string(v2.join("cgroup.controllers"))
            .is_ok_and(|c| c.split_whitespace().any(|w| w == "cpu"))
        {
            let dir = v2.join(name);
            std::fs::create_dir(&dir)
                .with_context(|| format!("cannot create {} ({hint})", dir.display()))?;
            let cg = Self { dir };
            write(
                cg.dir.join("cpu.max"),
                format!("{quota_us} {}", Self::PERIOD_US),
            )?;
            Ok(cg)
        } else {
            bail!("no CPU cgroup controller under /sys/fs/cgroup ({hint})");
        }
    }

    /// The file a process writes its pid to, to join.
    fn procs(&self) -> PathBuf {
        self.dir.join("cgroup.procs")
    }
}

impl Drop for CpuCgroup {
    fn drop(&mut self) {
        // The nodes have exited by now; their exit may take a moment to leave the group.
        for _ in 0..50 {
            if std::fs::remove_dir(&self.dir).is_ok() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        tracing::warn!("cannot remove the cgroup {}", self.dir.display());
    }
}

/// The CPUs of a `taskset -c` style list (`0`, `0,2`, `1-3`).
pub fn parse_cpu_list(list: &str) -> anyhow::Result<Vec<usize>> {
    let mut cpus = Vec::new();
    for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (lo, hi) = match part.split_once('-') {
            Some((a, b)) => (a.trim().parse::<usize>(), b.trim().parse::<usize>()),
            None => (part.parse::<usize>(), part.parse::<usize>()),
        };
        let (Ok(lo), Ok(hi)) = (lo, hi) else {
            bail!(
                "--cpus {list}: {part:?} is not a CPU number or range (expected e.g. 0,2 or 0-1)"
            );
        };
        anyhow::ensure!(lo <= hi, "--cpus {list}: range {part} is backwards");
        cpus.extend(lo..=hi);
    }
    anyhow::ensure!(!cpus.is_empty(), "--cpus {list:?}: no CPU named");
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

/// Restricts this process's main thread, and so every thread and child process it starts
/// from now on, to `cpus` (sched_setaffinity). Refused when a CPU is not one this process
/// may already use.
pub fn pin_to_cpus(cpus: &[usize]) -> anyhow::Result<()> {
    use rustix::thread::{CpuSet, sched_getaffinity, sched_setaffinity};
    let allowed = sched_getaffinity(None).context("cannot read this process's CPU affinity")?;
    let mut set = CpuSet::new();
    for &c in cpus {
        anyhow::ensure!(
            c < CpuSet::MAX_CPU && allowed.is_set(c),
            "--cpus: CPU {c} is not available to this process"
        );
        set.set(c);
    }
    sched_setaffinity(None, &set).context("cannot set the CPU affinity (--cpus)")
}

/// `n` busy-loop threads until the returned guard is dropped.
struct Burners {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Burners {
    fn start(n: usize) -> anyhow::Result<Self> {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut threads = Vec::new();
        for i in 0..n {
            let flag = stop.clone();
            threads.push(
                std::thread::Builder::new()
                    .name(format!("burn-cpu-{i}"))
                    .spawn(move || {
                        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                            std::hint::spin_loop();
                        }
                    })
                    .context("cannot start a --burn-cpu thread")?,
            );
        }
        Ok(Self { stop, threads })
    }
}

impl Drop for Burners {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// `edam bench slow-cpu` running beside the nodes (`--cpu-speed`) until dropped.
struct SlowCpu {
    child: Option<Child>,
}

impl SlowCpu {
    /// Starts it for `speed` < 1 (else does nothing), for at most the play time plus two
    /// minutes: it also stops when this process's end closes its standard input.
    fn start(speed: f64, duration_s: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(
            speed.is_finite() && speed > 0.0 && speed <= 1.0,
            "--cpu-speed {speed}: expected a share of each CPU in (0, 1] (1: full speed)"
        );
        if speed == 1.0 {
            return Ok(Self { child: None });
        }
        let args = super::slow_cpu::SlowCpuArgs {
            speed,
            period_ms: 2.0,
            duration_s: (duration_s + 120.0).min(7200.0),
            while_stdin_open: true,
        };
        super::slow_cpu::check(&args).context("--cpu-speed")?;
        let exe = std::env::current_exe().context("cannot find the edam executable")?;
        let child = Command::new("chrt")
            .args(["-f", "1"])
            .arg(exe)
            .args(["bench", "slow-cpu", "--while-stdin-open", "--speed"])
            .arg(speed.to_string())
            .arg("--period-ms")
            .arg(args.period_ms.to_string())
            .arg("--duration-s")
            .arg(args.duration_s.to_string())
            .stdin(std::process::Stdio::piped())
            .spawn()
            .context(
                "--cpu-speed: cannot start `chrt -f 1 edam bench slow-cpu` (chrt is in \
                 util-linux; a real-time priority needs root)",
            )?;
        let mut guard = Self { child: Some(child) };
        // A refusal (no real-time priority) shows at once: fail the run rather than measure
        // an unslowed machine.
        std::thread::sleep(Duration::from_millis(200));
        if let Some(c) = guard.child.as_mut()
            && let Some(status) = c.try_wait()?
        {
            guard.child = None;
            bail!(
                "--cpu-speed: edam bench slow-cpu stopped at once ({status}); see its error above"
            );
        }
        Ok(guard)
    }
}

impl Drop for SlowCpu {
    fn drop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        // Closing its standard input stops it within a period.
        drop(child.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

/// True when the only network interface is loopback (read from /proc/self/net/dev, which
/// follows the namespace).
pub fn isolated() -> bool {
    let text = std::fs::read_to_string("/proc/self/net/dev").unwrap_or_default();
    let ifs: Vec<&str> = text
        .lines()
        .skip(2)
        .filter_map(|l| l.split(':').next())
        .map(str::trim)
        .collect();
    ifs == ["lo"]
}

/// Re-runs this command inside a new user + network namespace with only loopback (multicast
/// on, a 224.0.0.0/4 route), returning its exit status.
pub fn rerun_isolated() -> anyhow::Result<std::process::ExitStatus> {
    let exe = std::env::current_exe().context("cannot find the edam executable")?;
    let script = "ip link set lo up && ip link set lo multicast on && \
                  ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"";
    // Root keeps its own user namespace (`-n`): a new one (`-r`) would deny the real-time
    // priority --cpu-speed needs. Anyone else maps to root in a new one, as before.
    let flags = if rustix::process::geteuid().is_root() {
        "-n"
    } else {
        "-rn"
    };
    Command::new("unshare")
        .args([flags, "sh", "-c", script])
        .arg(exe)
        .args(std::env::args_os().skip(1))
        .env("ROS_LOCALHOST_ONLY", "1")
        .status()
        .context(
            "cannot create a loopback-only network namespace (`unshare -rn`, util-linux, and \
             `ip`, iproute2, are needed; tools/setup.sh installs them); pass --no-isolate to \
             run in the current namespace with DDS restricted to 127.0.0.1",
        )
}

/// What one pipeline run measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PipelineReport {
    /// Frames played.
    pub frames: usize,
    /// Images published.
    pub images: usize,
    /// Seconds of playing.
    pub play_s: f64,
    /// Camera rate asked for.
    pub fps: f64,
    /// Image size.
    pub size: [u32; 2],
    /// The CPUs everything was pinned to (`--cpus`), when asked.
    pub cpus: Option<Vec<usize>>,
    /// Busy-loop threads beside the nodes (`--burn-cpu`).
    pub burn_cpu: usize,
    /// Share of the time the nodes were let run (`--cpu-share`).
    pub cpu_share: f64,
    /// Share of the time the depth node alone was let run (`--depth-cpu-share`).
    pub depth_cpu_share: f64,
    /// Share of each CPU's time left while the camera played (`--cpu-speed`).
    pub cpu_speed: f64,
    /// A viewer that never reads was subscribed to every output topic (`--stalled-viewer`).
    pub stalled_viewer: bool,
    /// Poses received by the probe.
    pub poses: usize,
    /// Poses received per image published.
    pub pose_ratio: f64,
    /// Poses per second over the play time.
    pub pose_rate_hz: f64,
    /// Image-to-pose latency (publish to arrival at the probe), ms.
    pub image_to_pose_ms_p50: f64,
    /// Same, 99th percentile.
    pub image_to_pose_ms_p99: f64,
    /// The bursts asked for (`--burst`).
    pub burst: Option<edam::ros::replay::Burst>,
    /// Images published during bursts.
    pub burst_images: usize,
    /// Poses received per image published, for the images of bursts only (NaN: none).
    pub pose_ratio_in_bursts: f64,
    /// Image-to-pose latency p99 of the images published during bursts, ms.
    pub image_to_pose_ms_p99_in_bursts: f64,
    /// Same, for the images published between bursts.
    pub image_to_pose_ms_p99_between_bursts: f64,
    /// Keyframe-to-chunk latency from the fusion node's status, ms.
    pub keyframe_to_chunk_ms_p50: Option<f64>,
    /// Same, 99th percentile.
    pub keyframe_to_chunk_ms_p99: Option<f64>,
    /// Chunk messages received; chunks with triangles at the end; triangles.
    pub chunk_messages: usize,
    /// Chunks (newest versions) with triangles.
    pub chunks: usize,
    /// Triangles over the newest chunk versions.
    pub triangles: usize,
    /// Chunks that failed validation at the probe.
    pub invalid_chunks: usize,
    /// The nodes' final status values.
    pub status: BTreeMap<String, BTreeMap<String, String>>,
    /// Resident memory per node, MB: after the first 10 % of the run, at the end, the most.
    pub memory_mb: BTreeMap<String, [f64; 3]>,
    /// Each node's memory trend after the first 20 % of the run (growth between its first
    /// and last tenths, slope, swing; `edam::eval::memory`): what a soak is judged on.
    pub memory_trend: BTreeMap<String, edam::eval::memory::MemoryTrend>,
    /// The trajectory file written by the tracker.
    pub trajectory: PathBuf,
    /// The mesh written by the fusion node.
    pub mesh: PathBuf,
    /// `edam eval traj --json` output, when there is ground truth.
    pub trajectory_metrics: Option<serde_json::Value>,
    /// `edam eval mesh --json` output, when there is a GT mesh.
    pub mesh_metrics: Option<serde_json::Value>,
}

/// The `q` quantile of `v` (nearest rank; NaN, which JSON writes as null, for none).
pub(super) fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

fn rss_mb(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn node_children(launch_pid: u32) -> Vec<(String, u32)> {
    let text = std::fs::read_to_string(format!("/proc/{launch_pid}/task/{launch_pid}/children"))
        .unwrap_or_default();
    text.split_whitespace()
        .filter_map(|p| p.parse::<u32>().ok())
        .filter_map(|pid| {
            let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
            let args: Vec<String> = cmd
                .split(|b| *b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let i = args.iter().position(|a| a == "node")?;
            Some((args.get(i + 1)?.clone(), pid))
        })
        .collect()
}

fn eval_json(args: &[&str]) -> Option<serde_json::Value> {
    let exe = std::env::current_exe().ok()?;
    let out = Command::new(exe).args(args).output().ok()?;
    if !out.status.success() {
        tracing::warn!(
            "edam {} failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
        return None;
    }
    serde_json::from_slice(&out.stdout).ok()
}

/// Writes the nodes' params file at `path`: `user`'s (or none) with the outputs in `out`,
/// the depth source `depth` (when given) and, with `compressed`, the compressed image
/// transport for the depth and tracker nodes set over it.
fn write_params(
    user: Option<&Path>,
    path: &Path,
    out: &Path,
    depth: Option<&str>,
    compressed: bool,
) -> anyhow::Result<()> {
    use serde_yaml::{Mapping, Value};
    if let Some(depth) = depth {
        anyhow::ensure!(
            depth == "topic" || depth == "network",
            "--depth {depth}: expected topic or network"
        );
    }
    let (mut root, name) = match user {
        Some(user) => {
            let text = std::fs::read_to_string(user)
                .with_context(|| format!("cannot read the params file {}", user.display()))?;
            let root: Value = serde_yaml::from_str(&text)
                .with_context(|| format!("{}: not YAML", user.display()))?;
            (root, user.display().to_string())
        }
        None => (Value::Null, String::new()),
    };
    if root.is_null() {
        root = Value::Mapping(Mapping::new());
    }
    let Value::Mapping(nodes) = &mut root else {
        anyhow::bail!("{name}: expected a mapping of node names to `ros__parameters`");
    };
    let p = |file: &str| Value::String(out.join(file).display().to_string());
    let depth_source = depth.or(user.is_none().then_some("topic"));
    let settings = [
        (
            "depth",
            "source",
            depth_source.map(|d| Value::String(d.into())),
        ),
        ("tracker", "trajectory_out", Some(p("trajectory.txt"))),
        ("fusion", "mesh_out", Some(p("mesh.ply"))),
        ("fusion", "snapshot_path", Some(p("map.edamsnap"))),
        ("fusion", "output_dir", Some(p("saved"))),
        (
            "depth",
            "image_transport",
            compressed.then(|| Value::String("compressed".into())),
        ),
        (
            "tracker",
            "image_transport",
            compressed.then(|| Value::String("compressed".into())),
        ),
    ];
    for (node, key, value) in settings {
        let Some(value) = value else { continue };
        let section = nodes
            .entry(node.into())
            .or_insert_with(|| Value::Mapping(Mapping::new()));
        if section.is_null() {
            *section = Value::Mapping(Mapping::new());
        }
        let Value::Mapping(section) = section else {
            anyhow::bail!("{name}: section `{node}` must be a mapping");
        };
        let params = section
            .entry("ros__parameters".into())
            .or_insert_with(|| Value::Mapping(Mapping::new()));
        let Value::Mapping(params) = params else {
            anyhow::bail!("{name}: `{node}.ros__parameters` must be a mapping");
        };
        params.insert(key.into(), value);
    }
    let origin = if name.is_empty() {
        "the built-in defaults".to_string()
    } else {
        name
    };
    let text = format!(
        "# written by edam bench pipeline: {origin}, outputs in {}\n{}",
        out.display(),
        serde_yaml::to_string(&root)?
    );
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes what a soak needs to show growth over time: `OUT/memory.csv` (each node's resident
/// memory, one sample a second) and `OUT/status_history.jsonl` (each node's status values
/// about every second, with the seconds since `t0_ns`, the first image's publish time, as in
/// `OUT/poses.csv`: negative before the camera started).
fn write_timeline(
    out: &Path,
    memory: &BTreeMap<String, Vec<f64>>,
    report: &edam::ros::probe::ProbeReport,
    t0_ns: i64,
) -> anyhow::Result<()> {
    let mut csv = String::from("second,node,rss_mb\n");
    for (node, v) in memory {
        for (i, mb) in v.iter().enumerate() {
            csv.push_str(&format!("{i},{node},{mb:.1}\n"));
        }
    }
    let path = out.join("memory.csv");
    std::fs::write(&path, csv).with_context(|| format!("cannot write {}", path.display()))?;
    let mut lines = String::new();
    for (t, node, values) in &report.status_history {
        let line = serde_json::json!({
            "s": (t - t0_ns) as f64 * 1e-9,
            "node": node,
            "values": values,
        });
        lines.push_str(&line.to_string());
        lines.push('\n');
    }
    let path = out.join("status_history.jsonl");
    std::fs::write(&path, lines).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes `OUT/poses.csv`: for every pose the probe received, when its image was published
/// and when the pose arrived (seconds since the first image), its stamp, and the latency.
/// Where in the run a latency tail sits, and whether it is one stall (many poses late
/// together) or scattered, is what tells its causes apart.
fn write_pose_times(
    out: &Path,
    sent: &BTreeMap<(i32, u32), i64>,
    report: &edam::ros::probe::ProbeReport,
    t0_ns: i64,
) -> anyhow::Result<()> {
    let s = |ns: i64| (ns - t0_ns) as f64 * 1e-9;
    let mut csv = String::from("image_sent_s,pose_received_s,stamp_s,image_to_pose_ms\n");
    for (t, recv, _) in &report.poses {
        let stamp = edam::msgs::convert::seconds_from_time(t);
        match sent.get(&(t.sec, t.nanosec)) {
            Some(&w) => csv.push_str(&format!(
                "{:.4},{:.4},{stamp:.4},{:.2}\n",
                s(w),
                s(*recv),
                (recv - w) as f64 * 1e-6
            )),
            // A pose whose stamp no published image has (a bug, or another camera).
            None => csv.push_str(&format!(",{:.4},{stamp:.4},\n", s(*recv))),
        }
    }
    let path = out.join("poses.csv");
    std::fs::write(&path, csv).with_context(|| format!("cannot write {}", path.display()))
}

/// Runs the pipeline once and returns the report (the caller prints it).
pub fn run_pipeline(args: &PipelineArgs) -> anyhow::Result<PipelineReport> {
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let exe = std::env::current_exe().context("cannot find the edam executable")?;
    let dataset = match &args.dataset {
        Some(d) => d.clone(),
        None => {
            let seq = out.join("sequence");
            eprintln!(
                "pipeline: synthesising {} frames ({}x{}) into {}",
                args.frames,
                args.width,
                args.height,
                seq.display()
            );
            let st = Command::new(&exe)
                .args([
                    "synth",
                    "--scene",
                    "tube",
                    "--frames",
                    &args.frames.to_string(),
                    "--width",
                    &args.width.to_string(),
                    "--height",
                    &args.height.to_string(),
                    "--out",
                ])
                .arg(&seq)
                .status()?;
            anyhow::ensure!(st.success(), "edam synth failed");
            seq
        }
    };
    for f in ["trajectory.txt", "mesh.ply", "map.edamsnap"] {
        let _ = std::fs::remove_file(out.join(f));
    }
    let params = out.join("params.yaml");
    write_params(
        args.params.as_deref(),
        &params,
        out,
        args.depth.as_deref(),
        args.compressed.is_some(),
    )?;
    let net = NetworkSettings {
        localhost_only: true,
        ..NetworkSettings::from_env()?
    };
    let cpus = rustix::thread::sched_getaffinity(None)
        .map(|s| s.count() as usize)
        .unwrap_or(1);
    let cgroup = if args.cpu_share < 1.0 {
        Some(CpuCgroup::create(args.cpu_share, cpus, "--cpu-share", "")?)
    } else {
        None
    };
    let depth_cgroup = if args.depth_cpu_share < 1.0 {
        Some(CpuCgroup::create(
            args.depth_cpu_share,
            cpus,
            "--depth-cpu-share",
            "-depth",
        )?)
    } else {
        None
    };
    let depth_procs = depth_cgroup.as_ref().map(CpuCgroup::procs);
    let mut launch_cmd = match &cgroup {
        // The launch joins the cgroup before it starts a node, so every node is in it from
        // its first instruction; the replay and the probe stay outside (real time).
        Some(cg) => {
            let mut c = Command::new("sh");
            c.args(["-c", "echo $$ > \"$0\" && exec \"$@\""])
                .arg(cg.procs())
                .arg(&exe);
            c
        }
        None => Command::new(&exe),
    };
    let mut launch: Child = launch_cmd
        .args(["launch", "--localhost", "--params"])
        .arg(&params)
        .args(args.nice.iter().flat_map(|kv| ["--nice", kv.as_str()]))
        .envs(net.to_env())
        .spawn()
        .context("cannot start edam launch")?;
    let result = (|| -> anyhow::Result<PipelineReport> {
        let probe = Probe::start(net)?;
        let stalled = if args.stalled_viewer {
            Some(edam::ros::probe::StalledViewer::start(net)?)
        } else {
            None
        };
        // Memory sampler.
        let launch_pid = launch.id();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let poses_seen = probe.poses_seen();
        let sampler = std::thread::spawn(move || {
            let mut samples: BTreeMap<String, Vec<f64>> = BTreeMap::new();
            let mut starved = None;
            while !flag.load(std::sync::atomic::Ordering::SeqCst) {
                for (name, pid) in node_children(launch_pid) {
                    if let Some(mb) = rss_mb(pid) {
                        samples.entry(name.clone()).or_default().push(mb);
                    }
                    // The depth node (each one, if the launch restarts it) joins its cgroup;
                    // its threads move with it.
                    if let Some(procs) = depth_procs.as_ref().filter(|_| name == "depth")
                        && starved != Some(pid)
                        && poses_seen.load(std::sync::atomic::Ordering::Relaxed) > 0
                    {
                        match std::fs::write(procs, pid.to_string()) {
                            Ok(()) => starved = Some(pid),
                            Err(e) => tracing::warn!(
                                "cannot move the depth node into {}: {e}",
                                procs.display()
                            ),
                        }
                    }
                }
                std::thread::sleep(Duration::from_secs(1));
            }
            samples
        });
        let options = ReplayOptions {
            fps: args.fps,
            bounce: args.bounce,
            duration_s: args.duration_s,
            // The dataset's depth is the topic source's input; with the network nobody
            // reads it, and decoding and sending it cost the CPU the nodes are measured on.
            with_depth: args.depth.as_deref() != Some("network"),
            // On a CPU slowed on purpose the camera must cost what a driver does, not the
            // dataset's PNG decoding (17.6 % of the slowed CPU at 30 Hz, 2.7 % cached).
            cache_frames: args.cpu_speed < 1.0,
            drop_fraction: args.drop_fraction,
            burst: args.burst,
            wait_for_subscribers: 2,
            wait_timeout_s: 60.0,
            compressed: args.compressed,
            ..ReplayOptions::default()
        };
        let started = Instant::now();
        // The burners run while the camera plays and the last frames drain, not during the
        // start-up or the scoring.
        let burners = Burners::start(args.burn_cpu)?;
        // Without a duration (one play) it is bounded by its own limit and stopped when dropped.
        let slowed = SlowCpu::start(args.cpu_speed, args.duration_s.unwrap_or(7080.0))?;
        let replay = replay_dataset(&dataset, &options, &net)?;
        // Let the last frames through the pipeline.
        std::thread::sleep(Duration::from_millis(1500));
        drop(slowed);
        drop(burners);
        edam::ros::launch::terminate(&launch);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if launch.try_wait()?.is_some() {
                break;
            }
            if Instant::now() > deadline {
                let _ = launch.kill();
                bail!("the nodes did not stop within 30 s of SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        let samples = sampler.join().unwrap_or_default();
        let report = probe.finish()?;
        if let Some(v) = stalled {
            v.finish()?;
        }
        tracing::debug!("pipeline ran {:.1} s", started.elapsed().as_secs_f64());

        let sent: BTreeMap<(i32, u32), i64> = replay
            .published
            .iter()
            .map(|(w, t)| ((t.sec, t.nanosec), *w))
            .collect();
        // Latency per pose, with whether its image was played in a burst (stamps are play
        // time with a camera rate).
        let in_burst = |t: &edam::msgs::Time| {
            args.burst
                .is_some_and(|b| b.active(edam::msgs::convert::seconds_from_time(t)))
        };
        let timed: Vec<(f64, bool)> = report
            .poses
            .iter()
            .filter_map(|(t, recv, _)| {
                sent.get(&(t.sec, t.nanosec))
                    .map(|w| ((recv - w) as f64 * 1e-6, in_burst(t)))
            })
            .collect();
        // One origin for the timelines: the first image's publish time.
        let t0_ns = replay.published.iter().map(|(w, _)| *w).min().unwrap_or(0);
        write_pose_times(out, &sent, &report, t0_ns)?;
        let mut lat: Vec<f64> = timed.iter().map(|(l, _)| *l).collect();
        let mut lat_in: Vec<f64> = timed.iter().filter(|(_, b)| *b).map(|(l, _)| *l).collect();
        let mut lat_out: Vec<f64> = timed.iter().filter(|(_, b)| !*b).map(|(l, _)| *l).collect();
        write_timeline(out, &samples, &report, t0_ns)?;
        let memory_trend = samples
            .iter()
            .filter_map(|(k, v)| {
                edam::eval::memory::memory_trend(v, 1.0, 0.2).map(|t| (k.clone(), t))
            })
            .collect();
        let memory_mb = samples
            .into_iter()
            .filter(|(_, v)| !v.is_empty())
            .map(|(k, v)| {
                let skip = v.len() / 10;
                let max = v.iter().copied().fold(f64::MIN, f64::max);
                (k, [v[skip], v[v.len() - 1], max])
            })
            .collect();
        let traj = out.join("trajectory.txt");
        let mesh = out.join("mesh.ply");
        let gt = dataset.join("groundtruth.txt");
        let gt_mesh = dataset.join("mesh_gt.ply");
        let trajectory_metrics = (gt.is_file() && traj.is_file() && !args.bounce)
            .then(|| {
                eval_json(&[
                    "eval",
                    "traj",
                    "--gt",
                    &gt.display().to_string(),
                    "--est",
                    &traj.display().to_string(),
                    "--json",
                ])
            })
            .flatten();
        // The map is in the tracker's world, which starts at its first keyframe: anchored at
        // the first pose (when the tracker skipped the first images under load, frame 0 is
        // not it; see `anchor_at_first_pose`).
        let mesh_metrics = (gt_mesh.is_file() && mesh.is_file())
            .then(|| {
                let (gt_mesh, mesh) = (gt_mesh.display().to_string(), mesh.display().to_string());
                let (gt, traj) = (gt.display().to_string(), traj.display().to_string());
                let mut a = vec!["eval", "mesh", "--gt", &gt_mesh, "--est", &mesh, "--json"];
                if trajectory_metrics.is_some() {
                    a.extend(["--gt-trajectory", &gt, "--est-trajectory", &traj]);
                }
                eval_json(&a)
            })
            .flatten();
        let chunks = report
            .chunks
            .values()
            .filter(|c| !c.triangles.is_empty())
            .count();
        Ok(PipelineReport {
            frames: replay.frames,
            images: replay.images,
            play_s: replay.elapsed_s,
            fps: args.fps,
            size: [0, 0],
            cpus: args.cpus.as_deref().map(parse_cpu_list).transpose()?,
            burn_cpu: args.burn_cpu,
            stalled_viewer: args.stalled_viewer,
            cpu_share: args.cpu_share,
            depth_cpu_share: args.depth_cpu_share,
            cpu_speed: args.cpu_speed,
            poses: report.poses.len(),
            pose_ratio: report.poses.len() as f64 / replay.images.max(1) as f64,
            pose_rate_hz: report.poses.len() as f64 / replay.elapsed_s.max(1e-9),
            image_to_pose_ms_p50: quantile(&mut lat, 0.5),
            image_to_pose_ms_p99: quantile(&mut lat, 0.99),
            burst: args.burst,
            burst_images: replay.burst_images,
            pose_ratio_in_bursts: if replay.burst_images > 0 {
                lat_in.len() as f64 / replay.burst_images as f64
            } else {
                f64::NAN
            },
            image_to_pose_ms_p99_in_bursts: quantile(&mut lat_in, 0.99),
            image_to_pose_ms_p99_between_bursts: quantile(&mut lat_out, 0.99),
            keyframe_to_chunk_ms_p50: report.status_value("fusion", "keyframe_to_chunk_ms_p50"),
            keyframe_to_chunk_ms_p99: report.status_value("fusion", "keyframe_to_chunk_ms_p99"),
            chunk_messages: report.chunk_messages,
            chunks,
            triangles: report.triangles(),
            invalid_chunks: report.invalid_chunks,
            status: report.status,
            memory_mb,
            memory_trend,
            trajectory: traj,
            mesh,
            trajectory_metrics,
            mesh_metrics,
        })
    })();
    if let Ok(None) = launch.try_wait() {
        edam::ros::launch::terminate(&launch);
        let _ = launch.wait();
    }
    let mut report = result?;
    if let Ok(seq) = edam::io::dataset::open_dataset(&dataset, &Default::default()) {
        report.size = [seq.camera.width, seq.camera.height];
    }
    std::fs::write(
        out.join("pipeline.json"),
        serde_json::to_string_pretty(&report)?,
    )
    .with_context(|| format!("cannot write {}", out.join("pipeline.json").display()))?;
    Ok(report)
}

/// One table of the report.
pub fn table(r: &PipelineReport) -> String {
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.1}"));
    let num = |v: &Option<serde_json::Value>, k: &str| {
        v.as_ref().and_then(|j| j.get(k)).and_then(|x| x.as_f64())
    };
    let mut s = format!(
        "| measure | value |\n|---|---|\n\
         | frames played / images sent | {} / {} ({}x{}, {:.0} Hz asked, {:.1} s) |\n\
         | poses received | {} ({:.1} % of images, {:.1} Hz) |\n\
         | image-to-pose latency p50 / p99 | {:.1} / {:.1} ms |\n\
         | keyframe-to-chunk latency p50 / p99 | {} / {} ms |\n\
         | map chunks: messages / chunks / triangles | {} / {} / {} |\n",
        r.frames,
        r.images,
        r.size[0],
        r.size[1],
        r.fps,
        r.play_s,
        r.poses,
        r.pose_ratio * 100.0,
        r.pose_rate_hz,
        r.image_to_pose_ms_p50,
        r.image_to_pose_ms_p99,
        f(r.keyframe_to_chunk_ms_p50),
        f(r.keyframe_to_chunk_ms_p99),
        r.chunk_messages,
        r.chunks,
        r.triangles,
    );
    if let Some(b) = r.burst {
        s.push_str(&format!(
            "| bursts ({}x for {} s in every {} s): images / poses per image / image-to-pose p99 in, between | {} / {:.1} % / {:.1}, {:.1} ms |\n",
            b.factor,
            b.on_s,
            b.every_s,
            r.burst_images,
            r.pose_ratio_in_bursts * 100.0,
            r.image_to_pose_ms_p99_in_bursts,
            r.image_to_pose_ms_p99_between_bursts,
        ));
    }
    if let Some(d) = r.status.get("edam/depth") {
        s.push_str(&format!(
            "| depth node: published / skipped while busy / not requested | {} / {} / {} |\n",
            d.get("published").map_or("0", String::as_str),
            d.get("skipped_busy").map_or("0", String::as_str),
            d.get("skipped_not_requested").map_or("0", String::as_str)
        ));
    }
    let get = |node: &str, key: &str| -> String {
        r.status
            .get(node)
            .and_then(|m| m.get(key))
            .map_or("0".to_string(), String::clone)
    };
    if r.status.contains_key("edam/tracker") {
        let t = |k: &str| get("edam/tracker", k);
        s.push_str(&format!(
            "| tracker: keyframes / ok / degraded / lost | {} / {} / {} / {} |\n",
            t("keyframes"),
            t("ok"),
            t("degraded"),
            t("lost")
        ));
        s.push_str(&format!(
            "| tracker: images skipped (overload) / missed / overloaded periods | {} / {} / {} |\n",
            t("images_skipped_overload"),
            t("images_missed"),
            t("overloaded_periods")
        ));
        s.push_str(&format!(
            "| tracker: keyframes carried (no depth came) | {} |\n",
            t("keyframes_carried")
        ));
    }
    if r.status.contains_key("edam/fusion") {
        let f = |k: &str| get("edam/fusion", k);
        s.push_str(&format!(
            "| fusion: keyframes fused / missed / overloaded periods | {} / {} / {} |\n",
            f("keyframes_fused"),
            f("keyframes_missed"),
            f("overloaded_periods")
        ));
    }
    if r.depth_cpu_share < 1.0 {
        s.push_str(&format!(
            "| constrained depth node | runs {:.0} % of the CPUs' time |\n",
            r.depth_cpu_share * 100.0
        ));
    }
    if r.cpus.is_some() || r.burn_cpu > 0 || r.cpu_share < 1.0 || r.cpu_speed < 1.0 {
        s.push_str(&format!(
            "| constrained | CPUs {}, {} busy-loop threads, nodes run {:.0} % of the time, each CPU at {:.0} % of its speed |\n",
            r.cpus
                .as_ref()
                .map_or("all".to_string(), |c| format!("{c:?}")),
            r.burn_cpu,
            r.cpu_share * 100.0,
            r.cpu_speed * 100.0
        ));
    }
    for (node, [start, end, max]) in &r.memory_mb {
        s.push_str(&format!(
            "| memory {node}: after warm-up / end / max | {start:.0} / {end:.0} / {max:.0} MB |\n"
        ));
    }
    for (node, t) in &r.memory_trend {
        s.push_str(&format!(
            "| memory {node} after warm-up: first / last tenth (growth), slope, p5-p95 | {:.0} / {:.0} MB ({:+.0} MB), {:+.1} MB/min, {:.0}-{:.0} MB |\n",
            t.early_median_mb, t.late_median_mb, t.growth_mb, t.slope_mb_per_min, t.p5_mb, t.p95_mb
        ));
    }
    if let Some(ate) = num(&r.trajectory_metrics, "ate_rmse_mm") {
        s.push_str(&format!(
            "| trajectory ATE RMSE (SE(3)-aligned) | {ate:.3} mm |\n"
        ));
    }
    if let Some(acc) = num(&r.mesh_metrics, "accuracy_mean_mm") {
        s.push_str(&format!(
            "| mesh accuracy mean / completeness within 1 mm | {acc:.3} mm / {:.1} % |\n",
            num(&r.mesh_metrics, "completeness").unwrap_or(f64::NAN) * 100.0
        ));
    }
    s
}

/// `edam bench pipeline`.
pub fn run(args: PipelineArgs) -> anyhow::Result<()> {
    if let Some(list) = &args.cpus {
        // Before any other thread or child exists: all of them inherit it (the re-run in the
        // namespace sets it again, to the same CPUs).
        pin_to_cpus(&parse_cpu_list(list)?)?;
    }
    if !args.no_isolate && !isolated() {
        let status = rerun_isolated()?;
        if !status.success() {
            bail!("edam bench pipeline failed inside its network namespace ({status})");
        }
        return Ok(());
    }
    if let Some(keystore) = &args.security {
        return super::bench_security::run_pairs(&args, keystore);
    }
    let report = run_pipeline(&args)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", table(&report));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::write_params;

    /// `node.ros__parameters.key` of the YAML file at `path`.
    fn get(path: &std::path::Path, node: &str, key: &str) -> serde_yaml::Value {
        let text = std::fs::read_to_string(path).unwrap();
        let root: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        root[node]["ros__parameters"][key].clone()
    }

    #[test]
    fn the_bench_sets_its_outputs_and_depth_over_a_params_file() {
        let dir = tempfile::tempdir().unwrap();
        let user = dir.path().join("user.yaml");
        std::fs::write(
            &user,
            "depth:\n  ros__parameters:\n    source: network\ntracker:\n  ros__parameters:\n    trajectory_out: /elsewhere.txt\n    history_frames: 42\n",
        )
        .unwrap();
        let out = dir.path().join("out");
        let w = dir.path().join("params.yaml");
        let path = |f: &str| serde_yaml::Value::from(out.join(f).display().to_string());
        write_params(Some(&user), &w, &out, None, false).unwrap();
        assert_eq!(
            get(&w, "depth", "source"),
            "network",
            "the file's source kept"
        );
        assert_eq!(
            get(&w, "tracker", "history_frames"),
            42,
            "the file's settings kept"
        );
        assert_eq!(get(&w, "tracker", "trajectory_out"), path("trajectory.txt"));
        assert_eq!(get(&w, "fusion", "mesh_out"), path("mesh.ply"));
        assert_eq!(get(&w, "fusion", "output_dir"), path("saved"));
        // The nodes' own reader takes it.
        assert!(edam::ros::params::ParamsFile::read(&w).is_ok());
        write_params(Some(&user), &w, &out, Some("topic"), false).unwrap();
        assert_eq!(get(&w, "depth", "source"), "topic", "--depth wins");
        assert!(get(&w, "tracker", "image_transport").is_null());
        // --compressed: both camera readers on the compressed transport.
        write_params(Some(&user), &w, &out, None, true).unwrap();
        assert_eq!(get(&w, "depth", "image_transport"), "compressed");
        assert_eq!(get(&w, "tracker", "image_transport"), "compressed");
        assert!(edam::ros::params::ParamsFile::read(&w).is_ok());
        // No file: the built-in defaults with the topic as the source.
        write_params(None, &w, &out, None, false).unwrap();
        assert_eq!(get(&w, "depth", "source"), "topic");
        assert_eq!(get(&w, "tracker", "trajectory_out"), path("trajectory.txt"));
        // A file that is not a mapping of nodes is refused, by name; so is an unknown source.
        std::fs::write(&user, "- a\n- b\n").unwrap();
        let e = write_params(Some(&user), &w, &out, None, false).unwrap_err();
        assert!(e.to_string().contains("user.yaml"), "{e}");
        assert!(write_params(None, &w, &out, Some("stereo"), false).is_err());
    }
}
