//! `edam demo`: synthesise an endoscopy sequence with ground truth and run every stage on it,
//! each as its own `edam` subcommand (the same commands a user runs), then write a summary.
//!
//! Steps: `synth` -> `track` (ground-truth depth as pseudo-depth) -> `eval traj` -> `fuse` ->
//! `eval mesh` -> `render`. Each step's command line, duration and outcome go into
//! `summary.json`; the numbers that matter into `summary.md`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};

/// Arguments of `edam demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Frames to synthesise.
    #[arg(long, default_value_t = 120)]
    pub frames: usize,
    /// Image width.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    /// Image height.
    #[arg(long, default_value_t = 256)]
    pub height: u32,
    /// Random seed of the synthetic scene.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Scene: tube (colon-like) or surface (abdominal wall).
    #[arg(long, default_value = "tube")]
    pub scene: String,
}

struct Step {
    name: &'static str,
    args: Vec<String>,
    seconds: f64,
    stdout: String,
}

fn run_step(name: &'static str, args: Vec<String>) -> anyhow::Result<Step> {
    let exe = std::env::current_exe().context("cannot find the edam executable")?;
    eprintln!("demo: {name}: edam {}", args.join(" "));
    let t = Instant::now();
    let out = Command::new(exe)
        .args(&args)
        .output()
        .with_context(|| format!("cannot start step {name}"))?;
    let seconds = t.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    if !out.status.success() {
        bail!(
            "demo step {name} failed ({}):\n{}\n{}",
            out.status,
            stdout,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(Step {
        name,
        args,
        seconds,
        stdout,
    })
}

fn p(path: &Path) -> String {
    path.display().to_string()
}

fn json_of(step: &Step) -> serde_json::Value {
    serde_json::from_str(step.stdout.trim()).unwrap_or(serde_json::Value::Null)
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let seq = out.join("sequence");
    let traj = out.join("trajectory.txt");
    let mesh = out.join("mesh.ply");
    let view = out.join("view.png");
    let mut steps = Vec::new();
    steps.push(run_step(
        "synth",
        vec![
            "synth".into(),
            "--out".into(),
            p(&seq),
            "--frames".into(),
            args.frames.to_string(),
            "--width".into(),
            args.width.to_string(),
            "--height".into(),
            args.height.to_string(),
            "--seed".into(),
            args.seed.to_string(),
            "--scene".into(),
            args.scene.clone(),
        ],
    )?);
    steps.push(run_step(
        "track",
        vec![
            "track".into(),
            "--dataset".into(),
            p(&seq),
            "--depth".into(),
            "gt".into(),
            "--out".into(),
            p(&traj),
            "--json".into(),
            p(&out.join("track_stats.json")),
        ],
    )?);
    steps.push(run_step(
        "eval traj",
        vec![
            "eval".into(),
            "traj".into(),
            "--gt".into(),
            p(&seq.join("groundtruth.txt")),
            "--est".into(),
            p(&traj),
            "--json".into(),
        ],
    )?);
    steps.push(run_step(
        "fuse",
        vec![
            "fuse".into(),
            "--dataset".into(),
            p(&seq),
            "--trajectory".into(),
            p(&traj),
            "--out".into(),
            p(&mesh),
        ],
    )?);
    steps.push(run_step(
        "eval mesh",
        vec![
            "eval".into(),
            "mesh".into(),
            "--gt".into(),
            p(&seq.join("mesh_gt.ply")),
            "--est".into(),
            p(&mesh),
            "--json".into(),
        ],
    )?);
    steps.push(run_step(
        "render",
        vec![
            "render".into(),
            p(&mesh),
            "--trajectory".into(),
            p(&traj),
            "--out".into(),
            p(&view),
        ],
    )?);
    let traj_eval = json_of(&steps[2]);
    let mesh_eval = json_of(&steps[4]);
    let summary = serde_json::json!({
        "frames": args.frames,
        "size": [args.width, args.height],
        "scene": args.scene,
        "trajectory": p(&traj),
        "mesh": p(&mesh),
        "picture": p(&view),
        "trajectory_metrics": traj_eval,
        "mesh_metrics": mesh_eval,
        "steps": steps.iter().map(|s| serde_json::json!({
            "name": s.name, "command": format!("edam {}", s.args.join(" ")), "seconds": s.seconds,
        })).collect::<Vec<_>>(),
    });
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("cannot write {}", out.join("summary.json").display()))?;
    let mut md = format!(
        "# edam demo\n\n{} synthetic frames ({}x{}, {} scene, seed {}).\n\n| step | seconds |\n|---|---|\n",
        args.frames, args.width, args.height, args.scene, args.seed
    );
    for s in &steps {
        md.push_str(&format!("| {} | {:.2} |\n", s.name, s.seconds));
    }
    md.push_str(&format!(
        "\nTrajectory: {}\n\nMesh: {}\n\nPicture: {}\n",
        traj_eval, mesh_eval, p(&view)
    ));
    std::fs::write(out.join("summary.md"), &md)
        .with_context(|| format!("cannot write {}", out.join("summary.md").display()))?;
    println!("{md}");
    Ok(())
}
