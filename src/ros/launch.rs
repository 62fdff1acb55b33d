//! `edam launch`: the three nodes as child processes with one params file, like
//! `ros2 launch`. A node that dies is restarted (with a back-off, a bounded number of times);
//! SIGINT/SIGTERM stops them all: SIGTERM first, so each saves its outputs, then SIGKILL
//! after a grace period.

use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal, kill_process};

use super::RosError;
use super::context::NetworkSettings;
use super::runtime::{shutdown_signal, tokio_runtime};

/// How to launch.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// The `edam` executable.
    pub exe: PathBuf,
    /// The params file every node reads.
    pub params: PathBuf,
    /// Which nodes (names of [`super::nodes::NODES`]).
    pub nodes: Vec<String>,
    /// Restarts allowed per node before the launch gives up.
    pub max_restarts: u32,
    /// Seconds a node gets to exit after SIGTERM.
    pub grace_s: f64,
    /// Networking for the children.
    pub net: NetworkSettings,
    /// `use_sim_time` for the children.
    pub use_sim_time: bool,
    /// Niceness per node name (missing: 0).
    pub nice: std::collections::BTreeMap<String, i32>,
}

struct Managed {
    name: String,
    child: Child,
    restarts: u32,
    started: Instant,
}

fn spawn(opts: &LaunchOptions, name: &str) -> Result<Child, RosError> {
    let mut cmd = Command::new(&opts.exe);
    cmd.arg("node").arg(name).arg("--params").arg(&opts.params);
    if opts.use_sim_time {
        cmd.arg("--use-sim-time");
    }
    if let Some(n) = opts.nice.get(name).filter(|n| **n > 0) {
        cmd.arg("--nice").arg(n.to_string());
    }
    for (k, v) in opts.net.to_env() {
        cmd.env(k, v);
    }
    cmd.spawn().map_err(|e| {
        RosError::Runtime(format!(
            "cannot start node {name} ({}): {e}",
            opts.exe.display()
        ))
    })
}

/// Sends SIGTERM to `child`.
pub fn terminate(child: &Child) {
    if let Some(pid) = Pid::from_raw(child.id() as i32) {
        let _ = kill_process(pid, Signal::TERM);
    }
}

/// Runs the nodes until a signal (returns `Ok`) or until a node exhausts its restarts.
pub fn launch(opts: &LaunchOptions) -> Result<(), RosError> {
    for n in &opts.nodes {
        super::nodes::node(n)?;
    }
    let mut nodes = Vec::new();
    for n in &opts.nodes {
        nodes.push(Managed {
            name: n.clone(),
            child: spawn(opts, n)?,
            restarts: 0,
            started: Instant::now(),
        });
        tracing::info!("started node {n}");
    }
    let result = tokio_runtime()?.block_on(async {
        let mut shutdown = std::pin::pin!(shutdown_signal());
        loop {
            tokio::select! {
                sig = &mut shutdown => {
                    tracing::info!("{}: stopping all nodes", sig?);
                    return Ok(());
                }
                _ = tokio::time::sleep(Duration::from_millis(100)) => {
                    for m in nodes.iter_mut() {
                        let Ok(Some(status)) = m.child.try_wait() else { continue };
                        // A node that ran for a minute earns its restarts back.
                        if m.started.elapsed() > Duration::from_secs(60) {
                            m.restarts = 0;
                        }
                        if m.restarts >= opts.max_restarts {
                            return Err(RosError::Runtime(format!(
                                "node {} exited ({status}) {} times: giving up", m.name, m.restarts + 1
                            )));
                        }
                        m.restarts += 1;
                        tracing::warn!("node {} exited ({status}): restart {} of {}", m.name, m.restarts, opts.max_restarts);
                        tokio::time::sleep(Duration::from_millis(300 * u64::from(m.restarts))).await;
                        m.child = spawn(opts, &m.name)?;
                        m.started = Instant::now();
                    }
                }
            }
        }
    });
    stop_all(&mut nodes, opts.grace_s);
    result
}

fn stop_all(nodes: &mut [Managed], grace_s: f64) {
    for m in nodes.iter() {
        terminate(&m.child);
    }
    let deadline = Instant::now() + super::runtime::duration_s(grace_s);
    for m in nodes.iter_mut() {
        loop {
            match m.child.try_wait() {
                Ok(Some(status)) => {
                    tracing::info!("node {} stopped ({status})", m.name);
                    break;
                }
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(50))
                }
                _ => {
                    tracing::warn!("node {} did not stop in {grace_s} s: killing it", m.name);
                    let _ = m.child.kill();
                    let _ = m.child.wait();
                    break;
                }
            }
        }
    }
}
