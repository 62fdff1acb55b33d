//! `edam bench pipeline --security KEYSTORE`: the same pipeline plain and secured by DDS
//! Security, in one command, on the same machine, alternating (plain, secure, secure, plain,
//! ...) so that drift in the machine's load falls on both alike; the report gives each run and
//! the medians, and the ratio of the secure median to the plain one.
//!
//! Each run is this command re-run as a child (in the same network namespace) without
//! `--security`, its `ROS_SECURITY_*` variables set (Enforce with KEYSTORE, or security off),
//! so that every participant of the run, the nodes, the camera and the probe, is secured the
//! way a deployment would secure it: through the environment.

use std::ffi::OsString;
use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::Context as _;
use edam::ros::security::{self as sec, SecuritySettings};

use super::pipeline::PipelineArgs;

/// One run's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunFigures {
    /// `plain` or `secure`.
    pub mode: &'static str,
    /// Image-to-pose latency p50, ms.
    pub p50_ms: f64,
    /// Image-to-pose latency p99, ms.
    pub p99_ms: f64,
    /// Poses per image sent.
    pub pose_ratio: f64,
    /// Images sent.
    pub images: u64,
    /// The run's folder (its pipeline.json).
    pub out: std::path::PathBuf,
}

/// The comparison.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SecurityBenchReport {
    /// Every run, in order.
    pub runs: Vec<RunFigures>,
    /// Median image-to-pose p50 of the plain runs, ms.
    pub plain_p50_ms: f64,
    /// Median image-to-pose p99 of the plain runs, ms.
    pub plain_p99_ms: f64,
    /// Median image-to-pose p50 of the secure runs, ms.
    pub secure_p50_ms: f64,
    /// Median image-to-pose p99 of the secure runs, ms.
    pub secure_p99_ms: f64,
    /// secure_p50_ms / plain_p50_ms.
    pub ratio_p50: f64,
    /// secure_p99_ms / plain_p99_ms.
    pub ratio_p99: f64,
    /// Median pose ratio, plain and secure.
    pub pose_ratio: [f64; 2],
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// This command's arguments without the options this driver sets itself.
fn child_args() -> Vec<OsString> {
    let mut out = Vec::new();
    let mut it = std::env::args_os().skip(1);
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if matches!(s.as_ref(), "--security" | "--pairs" | "--out") {
            it.next();
            continue;
        }
        if s.starts_with("--security=")
            || s.starts_with("--pairs=")
            || s.starts_with("--out=")
            || s == "--json"
            || s == "--no-isolate"
        {
            continue;
        }
        out.push(a);
    }
    out
}

/// Runs the comparison.
pub fn run_pairs(args: &PipelineArgs, keystore: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.pairs >= 1,
        "--pairs {}: expected at least 1",
        args.pairs
    );
    // Every participant of a run needs its enclave: say which is missing before anything runs.
    let mut nodes = vec!["depth", "tracker", "fusion", "replay", "probe"];
    if args.stalled_viewer {
        nodes.push("stalled_viewer");
    }
    for node in nodes {
        let enclave = format!("/edam/{node}");
        let dir = sec::enclave_dir(keystore, &enclave)?;
        sec::check_enclave(&enclave, &dir, sec::unix_now()).with_context(|| {
            format!(
                "--security {}: (create the edam enclaves with `edam security keystore create \
                 DIR --edam-enclaves`)",
                keystore.display()
            )
        })?;
    }
    let exe = std::env::current_exe().context("cannot find the edam executable")?;
    let base = child_args();
    let mut runs = Vec::new();
    for i in 0..args.pairs {
        let order = if i % 2 == 0 {
            ["plain", "secure"]
        } else {
            ["secure", "plain"]
        };
        for mode in order {
            let out = args.out.join(format!("{mode}-{}", i + 1));
            let settings = if mode == "secure" {
                SecuritySettings::enforced(keystore)
            } else {
                SecuritySettings::default()
            };
            eprintln!("bench pipeline: {mode} run {} of {}", i + 1, args.pairs);
            let child = Command::new(&exe)
                .args(&base)
                .args(["--no-isolate", "--json", "--out"])
                .arg(&out)
                .envs(settings.to_env())
                .stdout(Stdio::piped())
                .spawn()
                .context("cannot start the pipeline run")?;
            let output = child.wait_with_output()?;
            anyhow::ensure!(
                output.status.success(),
                "the {mode} pipeline run failed ({}); its output is in {}",
                output.status,
                out.display()
            );
            let text = String::from_utf8_lossy(&output.stdout);
            let line = text
                .lines()
                .rev()
                .find(|l| l.starts_with('{'))
                .with_context(|| format!("the {mode} run printed no JSON report"))?;
            let r: serde_json::Value = serde_json::from_str(line)?;
            let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
            runs.push(RunFigures {
                mode,
                p50_ms: f("image_to_pose_ms_p50"),
                p99_ms: f("image_to_pose_ms_p99"),
                pose_ratio: f("pose_ratio"),
                images: r["images"].as_u64().unwrap_or(0),
                out,
            });
        }
    }
    let of = |mode: &str, g: fn(&RunFigures) -> f64| {
        median(runs.iter().filter(|r| r.mode == mode).map(g).collect())
    };
    let report = SecurityBenchReport {
        plain_p50_ms: of("plain", |r| r.p50_ms),
        plain_p99_ms: of("plain", |r| r.p99_ms),
        secure_p50_ms: of("secure", |r| r.p50_ms),
        secure_p99_ms: of("secure", |r| r.p99_ms),
        ratio_p50: of("secure", |r| r.p50_ms) / of("plain", |r| r.p50_ms),
        ratio_p99: of("secure", |r| r.p99_ms) / of("plain", |r| r.p99_ms),
        pose_ratio: [
            of("plain", |r| r.pose_ratio),
            of("secure", |r| r.pose_ratio),
        ],
        runs,
    };
    std::fs::create_dir_all(&args.out)?;
    let path = args.out.join("security.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let mut s = String::from(
            "| run | image-to-pose p50 / p99 (ms) | poses per image |\n|---|---|---|\n",
        );
        for r in &report.runs {
            s.push_str(&format!(
                "| {} ({}) | {:.1} / {:.1} | {:.3} |\n",
                r.mode,
                r.out.display(),
                r.p50_ms,
                r.p99_ms,
                r.pose_ratio
            ));
        }
        s.push_str(&format!(
            "| median plain | {:.1} / {:.1} | {:.3} |\n| median secure | {:.1} / {:.1} | {:.3} |\n\
             | secure / plain | {:.2}x / {:.2}x | |\n",
            report.plain_p50_ms,
            report.plain_p99_ms,
            report.pose_ratio[0],
            report.secure_p50_ms,
            report.secure_p99_ms,
            report.pose_ratio[1],
            report.ratio_p50,
            report.ratio_p99
        ));
        println!("{s}");
    }
    Ok(())
}
