//! `edam demo`: synthesise an endoscopy sequence with ground truth and run every stage on it,
//! each as its own `edam` subcommand (the same commands a user runs), then write a summary.
//!
//! Steps: `synth` -> `track` (ground-truth depth as pseudo-depth) -> `eval traj` -> `fuse` ->
//! `eval mesh` -> `render` -> `depth` (the shipped network) -> `eval depth`. Each step's command line, duration and outcome go into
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
    let (seq_s, traj_s, mesh_s, view_s) = (p(&seq), p(&traj), p(&mesh), p(&view));
    let gt_traj = p(&seq.join("groundtruth.txt"));
    let gt_mesh = p(&seq.join("mesh_gt.ply"));
    let stats = p(&out.join("track_stats.json"));
    let pred = p(&out.join("depth_pred"));
    let (frames, width, height, seed) = (
        args.frames.to_string(),
        args.width.to_string(),
        args.height.to_string(),
        args.seed.to_string(),
    );
    let plan: Vec<(&'static str, Vec<&str>)> = vec![
        (
            "synth",
            vec![
                "synth",
                "--out",
                &seq_s,
                "--frames",
                &frames,
                "--width",
                &width,
                "--height",
                &height,
                "--seed",
                &seed,
                "--scene",
                &args.scene,
            ],
        ),
        (
            "track",
            vec![
                "track",
                "--dataset",
                &seq_s,
                "--depth",
                "gt",
                "--out",
                &traj_s,
                "--json",
                &stats,
            ],
        ),
        (
            "eval traj",
            vec!["eval", "traj", "--gt", &gt_traj, "--est", &traj_s, "--json"],
        ),
        (
            "fuse",
            vec![
                "fuse",
                "--dataset",
                &seq_s,
                "--trajectory",
                &traj_s,
                "--out",
                &mesh_s,
            ],
        ),
        (
            "eval mesh",
            vec!["eval", "mesh", "--gt", &gt_mesh, "--est", &mesh_s, "--json"],
        ),
        (
            "render",
            vec!["render", &mesh_s, "--trajectory", &traj_s, "--out", &view_s],
        ),
        // The shipped depth network on the same frames (it was trained on Hamlyn: the tube is
        // out of its domain, so this shows the stage running, not its accuracy).
        (
            "depth",
            vec![
                "depth",
                "--dataset",
                &seq_s,
                "--out",
                &pred,
                "--format",
                "png-mm",
            ],
        ),
        (
            "eval depth",
            vec![
                "eval",
                "depth",
                "--pred",
                &pred,
                "--gt",
                &seq_s,
                "--scaling",
                "median",
                "--json",
            ],
        ),
    ];
    let mut steps = Vec::with_capacity(plan.len());
    for (name, step_args) in plan {
        steps.push(run_step(
            name,
            step_args.into_iter().map(String::from).collect(),
        )?);
    }
    let traj_eval = json_of(&steps[2]);
    let mesh_eval = json_of(&steps[4]);
    let depth_eval = json_of(&steps[7]);
    let summary = serde_json::json!({
        "frames": args.frames,
        "size": [args.width, args.height],
        "scene": args.scene,
        "trajectory": p(&traj),
        "mesh": p(&mesh),
        "picture": p(&view),
        "trajectory_metrics": traj_eval,
        "mesh_metrics": mesh_eval,
        "depth_metrics": depth_eval,
        "steps": steps.iter().map(|s| serde_json::json!({
            "name": s.name, "command": format!("edam {}", s.args.join(" ")), "seconds": s.seconds,
        })).collect::<Vec<_>>(),
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )
    .with_context(|| format!("cannot write {}", out.join("summary.json").display()))?;
    let mut md = format!(
        "# edam demo\n\n{} synthetic frames ({}x{}, {} scene, seed {}).\n\n| step | seconds |\n|---|---|\n",
        args.frames, args.width, args.height, args.scene, args.seed
    );
    for s in &steps {
        md.push_str(&format!("| {} | {:.2} |\n", s.name, s.seconds));
    }
    let num =
        |v: &serde_json::Value, key: &str| v.get(key).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    md.push_str(&format!(
        "\n| result | value |\n|---|---|\n\
         | trajectory ATE RMSE (SE(3)-aligned) | {:.3} mm |\n\
         | RPE translation / rotation | {:.3} mm/frame, {:.3} deg/frame |\n\
         | frames tracked until failure | {} of {} |\n\
         | mesh accuracy mean / median / p95 | {:.3} / {:.3} / {:.3} mm |\n\
         | mesh completeness within 1 mm | {:.1} % |\n\
         | depth network (shipped model, median scaling) abs_rel / RMSE | {:.3} / {:.2} mm |\n\
         | total time | {:.1} s |\n\nFiles: `{}`, `{}`, `{}`, `summary.json`.\n",
        num(&traj_eval, "ate_rmse_mm"),
        num(&traj_eval, "rpe_translation_rmse_mm"),
        num(&traj_eval, "rpe_rotation_rmse_deg"),
        traj_eval
            .get("frames_until_failure")
            .cloned()
            .unwrap_or_default(),
        args.frames,
        num(&mesh_eval, "accuracy_mean_mm"),
        num(&mesh_eval, "accuracy_median_mm"),
        num(&mesh_eval, "accuracy_p95_mm"),
        num(&mesh_eval, "completeness") * 100.0,
        depth_eval
            .get("mean")
            .map_or(f64::NAN, |m| num(m, "abs_rel")),
        depth_eval
            .get("mean")
            .map_or(f64::NAN, |m| num(m, "rmse_mm")),
        steps.iter().map(|s| s.seconds).sum::<f64>(),
        p(&traj),
        p(&mesh),
        p(&view),
    ));
    std::fs::write(out.join("summary.md"), &md)
        .with_context(|| format!("cannot write {}", out.join("summary.md").display()))?;
    println!("{md}");
    Ok(())
}
