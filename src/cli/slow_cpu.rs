//! `edam bench slow-cpu`: every CPU this process may use made slower, as a slower machine of
//! the same kind would be, by real-time busy loops that take a fixed share of each CPU in
//! short periods, all CPUs in step.
//!
//! Why not a CPU cgroup quota (`edam bench pipeline --cpu-share`): a quota is shared by the
//! group's CPUs, so a niced thread running on one CPU spends the quota of a nice-0 thread on
//! the other, and the whole group then stalls until the next period. A slower CPU slows each
//! core alone: a niced depth network on one core does not slow the tracker on the other.
//! Here each CPU is taken away for the same part of every period, whoever would have run on
//! it, so each core keeps `speed` of its time and the scheduler still decides among the
//! tasks within that time, per core, by their niceness.

use std::io::Read;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail, ensure};
use rustix::thread::{CpuSet, sched_getaffinity, sched_setaffinity};

/// Arguments of `edam bench slow-cpu`.
#[derive(Debug, Clone, clap::Args)]
pub struct SlowCpuArgs {
    /// Share of each CPU's time left to everything else, in [0.05, 0.95] (0.4: a machine
    /// 2.5 times slower).
    #[arg(long)]
    pub speed: f64,
    /// Length of one period, ms: each CPU is taken for (1 - speed) of every period. Short
    /// periods are closer to a uniformly slower CPU; each costs two context switches.
    #[arg(long, default_value_t = 2.0)]
    pub period_ms: f64,
    /// Stop after this many seconds (at most 7200).
    #[arg(long)]
    pub duration_s: f64,
    /// Also stop when standard input is closed (how `edam bench pipeline --cpu-speed` stops
    /// it, and stops it if the bench itself dies).
    #[arg(long)]
    pub while_stdin_open: bool,
}

/// The scheduling policy of the calling thread from `/proc/thread-self/stat` (field 41:
/// 0 normal, 1 FIFO, 2 round-robin).
fn scheduling_policy() -> anyhow::Result<u32> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat")
        .context("cannot read /proc/thread-self/stat")?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let after = stat
        .rfind(')')
        .map(|i| &stat[i + 1..])
        .context("/proc/thread-self/stat: no command name")?;
    // Fields 3.. follow; the policy is field 41, the 39th after the name.
    after
        .split_whitespace()
        .nth(38)
        .and_then(|f| f.parse().ok())
        .context("/proc/thread-self/stat: no scheduling policy (field 41)")
}

/// Checks the arguments: the speed, period and duration bounds that keep a real-time busy
/// loop from taking a CPU for good.
pub fn check(args: &SlowCpuArgs) -> anyhow::Result<()> {
    ensure!(
        args.speed.is_finite() && (0.05..=0.95).contains(&args.speed),
        "--speed {}: expected a share of the CPU in [0.05, 0.95]",
        args.speed
    );
    ensure!(
        args.period_ms.is_finite() && (0.5..=50.0).contains(&args.period_ms),
        "--period-ms {}: expected 0.5 to 50 ms",
        args.period_ms
    );
    ensure!(
        args.duration_s.is_finite() && args.duration_s > 0.0 && args.duration_s <= 7200.0,
        "--duration-s {}: expected more than 0 and at most 7200 s",
        args.duration_s
    );
    Ok(())
}

/// Runs the busy loops until the duration is over (or standard input closes).
pub fn run(args: SlowCpuArgs) -> anyhow::Result<()> {
    check(&args)?;
    match scheduling_policy()? {
        1 | 2 => {}
        p => bail!(
            "edam bench slow-cpu runs at scheduling policy {p}, not a real-time one: at a normal \
             priority its loops are more tasks beside the others, not a slower CPU. Start it as \
             `chrt -f 1 edam bench slow-cpu ...` (root, or an RLIMIT_RTPRIO of at least 1)"
        ),
    }
    let allowed = sched_getaffinity(None).context("cannot read this process's CPU affinity")?;
    let cpus: Vec<usize> = (0..CpuSet::MAX_CPU)
        .filter(|&c| allowed.is_set(c))
        .collect();
    ensure!(!cpus.is_empty(), "no CPU in this process's affinity");
    let period = Duration::from_secs_f64(args.period_ms * 1e-3);
    let burn = period.mul_f64(1.0 - args.speed);
    let stop = Arc::new(AtomicBool::new(false));
    eprintln!(
        "slowing CPUs {cpus:?} to {:.0} % of their time ({:.1} ms taken in every {:.1} ms) for \
         {} s",
        args.speed * 100.0,
        burn.as_secs_f64() * 1e3,
        args.period_ms,
        args.duration_s
    );
    if args.while_stdin_open {
        let flag = stop.clone();
        std::thread::Builder::new()
            .name("slow-cpu-stdin".into())
            .spawn(move || {
                let mut buf = [0u8; 64];
                // EOF or an error: the parent is gone or asked to stop.
                while let Ok(n) = std::io::stdin().read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                }
                flag.store(true, Ordering::Relaxed);
            })
            .context("cannot start the stdin watcher")?;
    }
    // One clock for every loop, so that all CPUs are taken at the same time: a task the
    // scheduler moves to another CPU finds it taken too, as on a uniformly slower machine.
    let origin = Instant::now();
    let end = origin + Duration::from_secs_f64(args.duration_s);
    let mut threads = Vec::new();
    for &cpu in &cpus {
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name(format!("slow-cpu-{cpu}"))
            .spawn(move || -> anyhow::Result<()> {
                let mut set = CpuSet::new();
                set.set(cpu);
                sched_setaffinity(None, &set)
                    .with_context(|| format!("cannot pin a busy loop to CPU {cpu}"))?;
                burn_loop(origin, end, period, burn, &flag);
                Ok(())
            })
            .context("cannot start a busy-loop thread")?;
        threads.push(handle);
    }
    let mut first_error = None;
    for t in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                stop.store(true, Ordering::Relaxed);
                first_error.get_or_insert(e);
            }
            Err(_) => {
                stop.store(true, Ordering::Relaxed);
                first_error.get_or_insert(anyhow::anyhow!("a busy-loop thread panicked"));
            }
        }
    }
    match first_error {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Takes the CPU for `burn` at the start of every `period` counted from `origin`, sleeping
/// the rest, until `end` or `stop`. A period it wakes up late for is taken only for what is
/// left of its burn, so the share taken never exceeds `burn / period`.
fn burn_loop(origin: Instant, end: Instant, period: Duration, burn: Duration, stop: &AtomicBool) {
    let period_ns = period.as_nanos().max(1);
    loop {
        let now = Instant::now();
        if now >= end || stop.load(Ordering::Relaxed) {
            return;
        }
        let k = (now - origin).as_nanos() / period_ns;
        let start = origin + Duration::from_nanos((k * period_ns) as u64);
        let burn_end = start + burn;
        while Instant::now() < burn_end {
            std::hint::spin_loop();
        }
        let next = start + period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(speed: f64, period_ms: f64, duration_s: f64) -> SlowCpuArgs {
        SlowCpuArgs {
            speed,
            period_ms,
            duration_s,
            while_stdin_open: false,
        }
    }

    #[test]
    fn bounds_that_could_take_a_cpu_for_good_are_refused() {
        assert!(check(&args(0.4, 2.0, 60.0)).is_ok());
        for bad in [
            args(0.0, 2.0, 60.0),
            args(0.01, 2.0, 60.0),
            args(1.0, 2.0, 60.0),
            args(f64::NAN, 2.0, 60.0),
            args(0.4, 0.1, 60.0),
            args(0.4, 100.0, 60.0),
            args(0.4, 2.0, 0.0),
            args(0.4, 2.0, 1e9),
            args(0.4, 2.0, f64::INFINITY),
        ] {
            let e = check(&bad).expect_err("refused");
            assert!(e.to_string().contains("expected"), "{e}");
        }
    }

    #[test]
    fn this_thread_s_policy_is_read() {
        // Tests run at a normal priority unless started under chrt.
        let p = scheduling_policy().expect("policy");
        assert!(p <= 6, "policy {p}");
    }

    #[test]
    fn a_loop_takes_its_share_of_a_period_and_stops() {
        // At a normal priority it is only a busy thread: this checks the timing logic (the
        // burn share of the wall time and the stop), not a slower CPU.
        let origin = Instant::now();
        let end = origin + Duration::from_millis(200);
        let stop = AtomicBool::new(false);
        let t = std::time::Instant::now();
        burn_loop(
            origin,
            end,
            Duration::from_millis(4),
            Duration::from_millis(1),
            &stop,
        );
        let wall = t.elapsed();
        assert!(wall >= Duration::from_millis(195), "{wall:?}");
        assert!(wall < Duration::from_secs(5), "{wall:?}");
        stop.store(true, Ordering::Relaxed);
        let t = Instant::now();
        burn_loop(
            Instant::now(),
            Instant::now() + Duration::from_secs(60),
            Duration::from_millis(4),
            Duration::from_millis(1),
            &stop,
        );
        assert!(t.elapsed() < Duration::from_millis(50));
    }
}
