//! What every node process shares: the context, the spinner thread, signals and clocks.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ros2_client::{
    Context, MessageInfo, Node, NodeName, NodeOptions, Publisher, ROSTime, ReadResult,
};
use serde::Serialize;

use super::RosError;
use super::context::{NetworkSettings, create_context};
use super::diag::{LEVEL_WARN, NodeStats};
use super::topics::{self, Topic};
use crate::msgs::{self, Header, Time};

/// A running ROS 2 node with its spinner on a background thread (parameter services, graph
/// events) and, with `use_sim_time`, its own `/clock` reader.
pub struct NodeRuntime {
    /// The node.
    pub node: Node,
    _context: Context,
    started: Instant,
    /// The newest `/clock` (`None` until the first) when on simulated time.
    sim_clock: Option<Arc<Mutex<Option<Time>>>>,
    /// Armed until the node has created its DDS entities ([`NodeRuntime::ready`]).
    startup: Option<StartupWatchdog>,
}

/// How long a node may take from joining the graph to entering its loop (creating its
/// participant, publishers, subscriptions and services; under a second here, loaded or not).
pub const STARTUP_LIMIT_S: f64 = 60.0;

/// Exit status of a node whose start-up did not finish in [`STARTUP_LIMIT_S`] (EX_TEMPFAIL:
/// `edam launch` restarts it, as any node that exits).
pub const STARTUP_HUNG_EXIT: i32 = 75;

/// Runs `on_timeout` on its own thread unless disarmed (dropped) within `limit`.
///
/// Why: a node that hangs while it creates its DDS entities is worse than one that fails. It
/// is alive, so `edam launch` does not restart it, and it never publishes. That happened
/// once, from a lock-order deadlock inside RustDDS under DDS Security
/// (`vendor/rustdds/EDAM-PATCH.md`, patch 6). That one is fixed, but the process now
/// exits and is restarted if any other such hang appears.
pub struct StartupWatchdog {
    _disarm: std::sync::mpsc::Sender<()>,
}

impl StartupWatchdog {
    /// Arms the watchdog: `on_timeout` runs after `limit` unless the watchdog was dropped.
    pub fn arm(limit: Duration, on_timeout: impl FnOnce() + Send + 'static) -> Self {
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let spawned = std::thread::Builder::new()
            .name("startup-watchdog".into())
            .spawn(move || {
                // Nothing is ever sent: a drop of the sender disconnects, which ends the wait.
                if let Err(std::sync::mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(limit) {
                    on_timeout();
                }
            });
        if let Err(e) = spawned {
            tracing::warn!("no start-up watchdog (cannot start its thread: {e})");
        }
        Self { _disarm: tx }
    }

    /// The watchdog of node `name`'s start-up: after `limit`, an error naming the node, then
    /// exit with [`STARTUP_HUNG_EXIT`].
    pub fn for_node(name: &str, limit: Duration) -> Self {
        let name = name.to_string();
        Self::arm(limit, move || {
            tracing::error!(
                "node {name}: start-up did not finish in {:.0} s (stuck while creating its DDS \
                 entities): exiting with status {STARTUP_HUNG_EXIT} so that `edam launch` \
                 restarts it",
                limit.as_secs_f64()
            );
            std::process::exit(STARTUP_HUNG_EXIT);
        })
    }
}

impl NodeRuntime {
    /// Creates node `/edam/<name>` on a participant built from `settings`.
    ///
    /// With `use_sim_time`, the node's clock ([`NodeRuntime::now`]) is the newest
    /// `rosgraph_msgs/Clock` on `/clock`, read by our own subscription. (Upstream ros2-client 0.12.1's spinner declared its own `/clock`
    /// reader as `builtin_interfaces/Time`, which a DDS that matches on type names, as Fast DDS
    /// does, never pairs with `ros2 bag play --clock`; the vendored copy types it
    /// `rosgraph_msgs/Clock`, see `vendor/ros2-client/EDAM-PATCH.md`, and it feeds only
    /// ros2-client's `Node::time_now`, which edam does not use.)
    pub fn start(
        name: &str,
        options: NodeOptions,
        settings: &NetworkSettings,
        use_sim_time: bool,
    ) -> Result<Self, RosError> {
        Self::start_with(name, options, settings, use_sim_time, None)
    }

    /// [`NodeRuntime::start`] for one of the nodes `edam launch` supervises: its start-up is
    /// watched ([`StartupWatchdog`], [`STARTUP_LIMIT_S`]) until [`NodeRuntime::ready`]. The
    /// tools (replay, record, probe) are not: a person or a test runs them and sees a hang.
    pub fn start_node(
        name: &str,
        options: NodeOptions,
        settings: &NetworkSettings,
        use_sim_time: bool,
    ) -> Result<Self, RosError> {
        let watchdog = StartupWatchdog::for_node(name, duration_s(STARTUP_LIMIT_S));
        Self::start_with(name, options, settings, use_sim_time, Some(watchdog))
    }

    fn start_with(
        name: &str,
        options: NodeOptions,
        settings: &NetworkSettings,
        use_sim_time: bool,
        startup: Option<StartupWatchdog>,
    ) -> Result<Self, RosError> {
        let context = create_context(settings, name)?;
        let node_name = NodeName::new("/edam", name)
            .map_err(|e| RosError::create(format!("node name {name}"), e))?;
        let mut node = context
            .new_node(node_name, options)
            .map_err(|e| RosError::create(format!("node {name}"), e))?;
        let spinner = node
            .spinner()
            .map_err(|e| RosError::create(format!("spinner of node {name}"), e))?;
        let thread_name = format!("{name}-spinner");
        std::thread::Builder::new()
            .name(thread_name)
            .spawn(move || {
                if let Err(e) = futures::executor::block_on(spinner.spin()) {
                    tracing::error!("spinner stopped: {e:?}");
                }
            })
            .map_err(|e| RosError::Runtime(format!("cannot start the spinner thread: {e}")))?;
        let sim_clock = if use_sim_time {
            let clock = Arc::new(Mutex::new(None));
            let sub = super::topics::subscription(&mut node, &super::topics::CLOCK)?;
            let latest = clock.clone();
            std::thread::Builder::new()
                .name(format!("{name}-clock"))
                .spawn(move || {
                    futures::executor::block_on(async {
                        use futures::StreamExt as _;
                        let mut stream = std::pin::pin!(sub.async_stream());
                        while let Some(r) = stream.next().await {
                            match r {
                                Ok((c, _)) => {
                                    if let Ok(mut t) = latest.lock() {
                                        *t = Some(c.clock);
                                    }
                                }
                                Err(e) => tracing::warn!("undecodable /clock dropped: {e:?}"),
                            }
                        }
                    })
                })
                .map_err(|e| RosError::Runtime(format!("cannot start the clock thread: {e}")))?;
            Some(clock)
        } else {
            None
        };
        Ok(Self {
            node,
            _context: context,
            started: Instant::now(),
            sim_clock,
            startup,
        })
    }

    /// The node has created its DDS entities and enters its loop: disarms the start-up
    /// watchdog ([`StartupWatchdog`]).
    pub fn ready(&mut self) {
        self.startup = None;
    }

    /// Seconds since the node started (monotonic; for rates and periods, not for stamps).
    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// The node's clock: the newest `/clock` when on simulated time (time zero before the
    /// first, as in rclcpp), else the system clock.
    pub fn now(&self) -> Time {
        match &self.sim_clock {
            Some(clock) => clock.lock().ok().and_then(|t| *t).unwrap_or_default(),
            None => time_from_ns(wall_now_ns()),
        }
    }

    /// A header at the node's current time.
    pub fn header(&self, frame_id: &str) -> Header {
        Header {
            stamp: self.now(),
            frame_id: frame_id.to_string(),
        }
    }
}

/// A publisher tied to its topic: a failed send is logged naming the topic here, once, and
/// the node goes on (a full writer cache or a departing participant is not a reason to stop).
pub struct Output<M: Serialize> {
    publisher: Publisher<M>,
    topic: Topic<M>,
}

impl<M: Serialize> Output<M> {
    /// A publisher on `topic` with the topic's QoS.
    pub fn create(node: &mut Node, topic: Topic<M>) -> Result<Self, RosError> {
        Ok(Self {
            publisher: topics::publisher(node, &topic)?,
            topic,
        })
    }

    /// Publishes `msg`; false (and a warning naming the topic) when it could not be sent.
    pub fn send(&self, msg: M) -> bool {
        match topics::publish(&self.publisher, &self.topic, msg) {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!("{e}");
                false
            }
        }
    }

    /// Whether any subscription is matched ([`topics::has_subscribers`]: what is built only
    /// for a listener is built only then).
    pub fn listened(&self, node: &Node) -> bool {
        topics::has_subscribers(&self.publisher, node)
    }

    /// How many subscriptions are matched.
    pub fn subscription_count(&self, node: &Node) -> usize {
        self.publisher.get_subscription_count(node)
    }
}

/// A sample from a subscription stream, or `None` for one that did not decode as the topic's
/// type: counted under `counter` and logged, rate-limited, naming `topic` (the one place
/// where the nodes handle undecodable input; content that decodes but is wrong is the
/// node's to judge).
pub fn accept<M>(
    stats: &mut NodeStats,
    counter: &'static str,
    topic: &str,
    received: ReadResult<(M, MessageInfo)>,
) -> Option<(M, MessageInfo)> {
    match received {
        Ok(sample) => Some(sample),
        Err(e) => {
            stats.error(
                counter,
                &format!("undecodable {topic} dropped"),
                &format!("{e:?}"),
            );
            None
        }
    }
}

/// A node's `/edam/status`: the stats as a `DiagnosticArray` at each status tick, and a last
/// one saying "stopped" when the node ends.
pub struct StatusOutput {
    out: Output<msgs::DiagnosticArray>,
    frame_id: String,
}

impl StatusOutput {
    /// The status publisher; the messages' header carries `frame_id`.
    pub fn create(node: &mut Node, frame_id: &str) -> Result<Self, RosError> {
        Ok(Self {
            out: Output::create(node, topics::STATUS)?,
            frame_id: frame_id.to_string(),
        })
    }

    /// Publishes `stats` now.
    pub fn publish(&self, rt: &NodeRuntime, stats: &NodeStats) {
        self.out.send(stats.to_message(rt.header(&self.frame_id)));
    }

    /// The last status ("stopped", with the final counters), and the summary in the log.
    pub fn stopped(&self, rt: &NodeRuntime, stats: &mut NodeStats) {
        stats.status(LEVEL_WARN, "stopped");
        self.publish(rt, stats);
        tracing::info!("{}", stats.summary());
    }
}

/// Nanoseconds since the epoch as a message time.
pub fn time_from_ns(ns: i64) -> Time {
    Time {
        sec: ns.div_euclid(1_000_000_000) as i32,
        nanosec: ns.rem_euclid(1_000_000_000) as u32,
    }
}

/// Wall-clock nanoseconds since the Unix epoch (what DDS source timestamps count).
pub fn wall_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// Wall-clock milliseconds since `t` (a DDS source timestamp), for latencies across
/// processes on one machine.
pub fn wall_ms_since(t: ROSTime) -> f64 {
    (wall_now_ns() - t.to_nanos()) as f64 * 1e-6
}

/// Resolves when SIGINT or SIGTERM arrives.
pub async fn shutdown_signal() -> Result<&'static str, RosError> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate())
        .map_err(|e| RosError::Runtime(format!("cannot install the SIGTERM handler: {e}")))?;
    let mut int = signal(SignalKind::interrupt())
        .map_err(|e| RosError::Runtime(format!("cannot install the SIGINT handler: {e}")))?;
    tokio::select! {
        _ = term.recv() => Ok("SIGTERM"),
        _ = int.recv() => Ok("SIGINT"),
    }
}

/// A single-threaded tokio runtime with timers and signals.
pub fn tokio_runtime() -> Result<tokio::runtime::Runtime, RosError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| RosError::Runtime(format!("cannot start tokio: {e}")))
}

/// `seconds` as a `Duration`, saturating: NaN and negative values give zero, values past a
/// century give a century. `Duration::from_secs_f64` panics on values past about 1.8e19 s,
/// and periods and timeouts come from parameter files.
pub fn duration_s(seconds: f64) -> Duration {
    const CENTURY_S: f64 = 100.0 * 365.25 * 86400.0;
    if seconds.is_nan() || seconds <= 0.0 {
        return Duration::ZERO;
    }
    Duration::from_secs_f64(seconds.min(CENTURY_S))
}

/// A periodic tick (first tick after one period; missed ticks are skipped, not bunched).
pub fn interval(period_s: f64) -> tokio::time::Interval {
    let period = duration_s(period_s.max(0.001));
    let mut i = tokio::time::interval_at(tokio::time::Instant::now() + period, period);
    i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    i
}

#[cfg(test)]
mod duration_tests {
    use super::*;

    #[test]
    fn durations_from_parameters_saturate_instead_of_panicking() {
        assert_eq!(duration_s(f64::NAN), Duration::ZERO);
        assert_eq!(duration_s(-3.0), Duration::ZERO);
        assert_eq!(duration_s(1.5), Duration::from_millis(1500));
        let century = duration_s(1e300);
        assert!(century >= Duration::from_secs(3_000_000_000));
        assert_eq!(duration_s(f64::INFINITY), century);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};

    fn fired_after(limit_ms: u64, keep_ms: u64, wait_ms: u64) -> bool {
        let fired = Arc::new(AtomicBool::new(false));
        let flag = fired.clone();
        let watchdog = StartupWatchdog::arm(Duration::from_millis(limit_ms), move || {
            flag.store(true, Ordering::SeqCst)
        });
        std::thread::sleep(Duration::from_millis(keep_ms));
        drop(watchdog);
        std::thread::sleep(Duration::from_millis(wait_ms));
        fired.load(Ordering::SeqCst)
    }

    #[test]
    fn startup_watchdog_fires_only_when_not_disarmed_in_time() {
        // Held past its limit: fires. Disarmed well before it: never fires, even later.
        assert!(fired_after(20, 300, 0));
        assert!(!fired_after(2_000, 0, 2_300));
    }
}

/// A node's thread, niced, that takes jobs from the node's loop (and hands its results back
/// through a tokio channel of its own, so the loop can `select!` on them): the tracker's
/// graph and keyframe workers, the depth node's network. Dropping it closes the channel, and
/// the thread ends after its current job.
pub struct WorkerThread<J> {
    jobs: Option<std::sync::mpsc::Sender<J>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl<J: Send + 'static> WorkerThread<J> {
    /// Starts `body` on a thread called `name`, at niceness `nice` (0: the caller's; a
    /// niceness below the process's needs privileges, and is warned about and left).
    pub fn spawn(
        name: &'static str,
        nice: i32,
        body: impl FnOnce(std::sync::mpsc::Receiver<J>) + Send + 'static,
    ) -> Result<Self, RosError> {
        let (tx, rx) = std::sync::mpsc::channel::<J>();
        let handle = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                if nice > 0 {
                    // Linux: a thread id names one thread for setpriority.
                    let tid = rustix::thread::gettid();
                    if let Err(e) = rustix::process::setpriority_process(Some(tid), nice) {
                        tracing::warn!("{name}: cannot set niceness {nice}: {e}");
                    }
                }
                body(rx)
            })
            .map_err(|e| RosError::create(name, e))?;
        Ok(Self {
            jobs: Some(tx),
            handle: Some(handle),
        })
    }

    /// False when the thread is gone.
    pub fn send(&self, job: J) -> bool {
        self.jobs.as_ref().is_some_and(|tx| tx.send(job).is_ok())
    }
}

impl<J> Drop for WorkerThread<J> {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
