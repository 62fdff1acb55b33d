//! `edam demo`: synthesise an endoscopy sequence with ground truth, run it through the three
//! ROS 2 nodes over DDS, and score what comes out; each step is its own `edam` subcommand (the
//! same commands a user runs), then a summary is written.
//!
//! Steps: `synth` -> `bench pipeline` (`edam launch` starts the depth, tracker and fusion node
//! processes; the headless publisher plays the sequence as a camera, with its depth standing in
//! for a stereo scope's; the nodes write the trajectory and the mesh at SIGTERM) -> `eval traj`
//! -> `eval mesh` -> `render` -> `depth` (the shipped network, offline) -> `eval depth`. The
//! demo first re-runs itself inside a new network namespace with only loopback, so its DDS
//! traffic can never leave the machine (a demo must not announce itself on a hospital
//! network). Each step's command line, duration and outcome go into `summary.json`; the numbers
//! that matter into `summary.md`.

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
    /// Do not re-run inside a loopback-only network namespace (the caller isolated it).
    #[arg(long)]
    pub no_isolate: bool,
    /// Real endoscopy (a Hamlyn rectified folder) for the monocular demo. Default:
    /// `EDAM_HAMLYN_DIR`, else `../shared/data/hamlyn/rectified01` when it exists; without one
    /// the demo runs on a synthetic sequence.
    #[arg(long)]
    pub hamlyn: Option<PathBuf>,
    /// Run the synthetic demo even when Hamlyn frames are found.
    #[arg(long)]
    pub synthetic: bool,
}

/// The Hamlyn folder the demo uses, if any (see [`DemoArgs::hamlyn`]).
fn hamlyn_dir(args: &DemoArgs) -> anyhow::Result<Option<PathBuf>> {
    if args.synthetic {
        return Ok(None);
    }
    if let Some(d) = &args.hamlyn {
        anyhow::ensure!(
            d.join("image01").is_dir(),
            "--hamlyn {}: expected a Hamlyn rectified folder (image01/, image02/, depth01/, intrinsics.txt)",
            d.display()
        );
        return Ok(Some(d.clone()));
    }
    if let Some(d) = std::env::var_os("EDAM_HAMLYN_DIR") {
        let d = PathBuf::from(d);
        anyhow::ensure!(
            d.join("image01").is_dir(),
            "EDAM_HAMLYN_DIR={}: expected a Hamlyn rectified folder (image01/, ...)",
            d.display()
        );
        return Ok(Some(d));
    }
    let d = PathBuf::from("../shared/data/hamlyn/rectified01");
    Ok(d.join("image01").is_dir().then_some(d))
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

/// Runs the steps in order; the first that fails stops the demo.
fn run_plan(plan: Vec<(&'static str, Vec<&str>)>) -> anyhow::Result<Vec<Step>> {
    plan.into_iter()
        .map(|(name, args)| run_step(name, args.into_iter().map(String::from).collect()))
        .collect()
}

/// Each step's name, command line and duration, for `summary.json`.
fn steps_json(steps: &[Step]) -> Vec<serde_json::Value> {
    steps
        .iter()
        .map(|s| {
            serde_json::json!({
                "name": s.name, "command": format!("edam {}", s.args.join(" ")), "seconds": s.seconds,
            })
        })
        .collect()
}

/// The rows of the summary's step table.
fn steps_table(steps: &[Step]) -> String {
    steps
        .iter()
        .map(|s| format!("| {} | {:.2} |\n", s.name, s.seconds))
        .collect()
}

/// A number of a step's JSON output, NaN when it is missing.
fn num(v: &serde_json::Value, key: &str) -> f64 {
    v.get(key).and_then(|x| x.as_f64()).unwrap_or(f64::NAN)
}

/// Writes `summary.json` and `summary.md` into `out` and prints the latter.
fn write_summary(out: &Path, summary: &serde_json::Value, md: &str) -> anyhow::Result<()> {
    let json = out.join("summary.json");
    std::fs::write(&json, serde_json::to_string_pretty(summary)?)
        .with_context(|| format!("cannot write {}", json.display()))?;
    let md_path = out.join("summary.md");
    std::fs::write(&md_path, md).with_context(|| format!("cannot write {}", md_path.display()))?;
    println!("{md}");
    Ok(())
}

fn json_of(step: &Step) -> serde_json::Value {
    serde_json::from_str(step.stdout.trim()).unwrap_or(serde_json::Value::Null)
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    if !args.no_isolate && !super::pipeline::isolated() {
        let status = super::pipeline::rerun_isolated()?;
        if !status.success() {
            bail!("the demo failed inside its network namespace ({status})");
        }
        return Ok(());
    }
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    if let Some(h) = hamlyn_dir(&args)? {
        return run_hamlyn(&h, out);
    }
    let seq = out.join("sequence");
    let traj = out.join("trajectory.txt");
    let mesh = out.join("mesh.ply");
    let view = out.join("view.png");
    let (seq_s, traj_s, mesh_s, view_s) = (p(&seq), p(&traj), p(&mesh), p(&view));
    let gt_traj = p(&seq.join("groundtruth.txt"));
    let gt_mesh = p(&seq.join("mesh_gt.ply"));
    let out_s = p(out);
    let pred = p(&out.join("depth_pred"));
    let middle = (args.frames / 2).to_string();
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
            "pipeline",
            vec![
                "bench",
                "pipeline",
                "--no-isolate",
                "--dataset",
                &seq_s,
                "--out",
                &out_s,
                "--json",
            ],
        ),
        (
            "eval traj",
            vec!["eval", "traj", "--gt", &gt_traj, "--est", &traj_s, "--json"],
        ),
        (
            "eval mesh",
            // Anchored at the tracker's first pose (its world starts at its first keyframe).
            vec![
                "eval",
                "mesh",
                "--gt",
                &gt_mesh,
                "--est",
                &mesh_s,
                "--gt-trajectory",
                &gt_traj,
                "--est-trajectory",
                &traj_s,
                "--json",
            ],
        ),
        // The four panels: the middle frame, the depth the pipeline had for it (the
        // sequence's own), the map from its estimated pose, the overview.
        panels_step(&mesh_s, &traj_s, &view_s, &seq_s, &middle, "gt"),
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
    let steps = run_plan(plan)?;
    let pipeline = json_of(&steps[1]);
    let traj_eval = json_of(&steps[2]);
    let mesh_eval = json_of(&steps[3]);
    let depth_eval = json_of(&steps[6]);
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
        "pipeline": pipeline,
        "steps": steps_json(&steps),
    });
    let mut md = format!(
        "# edam demo\n\n{} synthetic frames ({}x{}, {} scene, seed {}).\n\n| step | seconds |\n|---|---|\n",
        args.frames, args.width, args.height, args.scene, args.seed
    );
    md.push_str(&steps_table(&steps));
    md.push_str(&format!(
        "\nThe sequence went through the three ROS 2 nodes (depth, tracker, fusion: separate \
         processes) over DDS on loopback, played as a {:.0} Hz camera; the depth node forwarded \
         the sequence's depth, as it would a stereo scope's.\n\n\
         | pipeline | value |\n|---|---|\n\
         | images sent / poses received | {} / {} |\n\
         | image-to-pose latency p50 / p99 | {:.1} / {:.1} ms |\n\
         | keyframe-to-mesh-chunk latency p50 / p99 | {:.1} / {:.1} ms |\n\
         | map chunks received (newest versions) / triangles | {} / {} |\n",
        num(&pipeline, "fps"),
        num(&pipeline, "images"),
        num(&pipeline, "poses"),
        num(&pipeline, "image_to_pose_ms_p50"),
        num(&pipeline, "image_to_pose_ms_p99"),
        num(&pipeline, "keyframe_to_chunk_ms_p50"),
        num(&pipeline, "keyframe_to_chunk_ms_p99"),
        num(&pipeline, "chunks"),
        num(&pipeline, "triangles"),
    ));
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
    write_summary(out, &summary, &md)
}

/// The `edam render` step that draws the four panels (`render --dataset --frame --depth`).
fn panels_step<'a>(
    mesh: &'a str,
    trajectory: &'a str,
    out: &'a str,
    dataset: &'a str,
    frame: &'a str,
    depth: &'a str,
) -> (&'static str, Vec<&'a str>) {
    (
        "render",
        vec![
            "render",
            mesh,
            "--trajectory",
            trajectory,
            "--out",
            out,
            "--dataset",
            dataset,
            "--frame",
            frame,
            "--depth",
            depth,
        ],
    )
}

/// The monocular demo on real endoscopy: the Hamlyn frames played as a 30 Hz camera into the
/// three nodes, the depth node running the shipped network (no stereo, no ground truth in the
/// loop); then what can be scored without ground-truth poses.
fn run_hamlyn(hamlyn: &Path, out: &Path) -> anyhow::Result<()> {
    let traj = out.join("trajectory.txt");
    let mesh = out.join("mesh.ply");
    let view = out.join("view.png");
    let pred = out.join("depth_pred");
    let (h, traj_s, mesh_s, view_s, pred_s, out_s) =
        (p(hamlyn), p(&traj), p(&mesh), p(&view), p(&pred), p(out));
    let edam_traj = format!("edam={traj_s}");
    let plan: Vec<(&'static str, Vec<&str>)> = vec![
        (
            "pipeline",
            vec![
                "bench",
                "pipeline",
                "--no-isolate",
                "--dataset",
                &h,
                "--depth",
                "network",
                "--out",
                &out_s,
                "--json",
            ],
        ),
        // GT-free: each frame's stereo depth moved by the estimated motion onto a later frame.
        (
            "eval consistency",
            vec![
                "eval",
                "consistency",
                "--dataset",
                &h,
                "--trajectory",
                &edam_traj,
            ],
        ),
        (
            "depth",
            vec![
                "depth",
                "--dataset",
                &h,
                "--out",
                &pred_s,
                "--format",
                "png-mm",
                "--step",
                "10",
            ],
        ),
        // The four panels: frame 300 (or the nearest with a pose and a depth of the step
        // above), the network's depth for it, the map from its estimated pose, the overview.
        panels_step(&mesh_s, &traj_s, &view_s, &h, "300", &pred_s),
        (
            "eval depth",
            vec![
                "eval",
                "depth",
                "--pred",
                &pred_s,
                "--gt",
                &h,
                "--scaling",
                "none",
                "--allow-missing",
                "--json",
            ],
        ),
    ];
    let steps = run_plan(plan)?;
    let pipeline = json_of(&steps[0]);
    let consistency = steps[1].stdout.trim().to_string();
    let depth_eval = json_of(&steps[4]);
    let summary = serde_json::json!({
        "dataset": h,
        "trajectory": traj_s,
        "mesh": mesh_s,
        "picture": view_s,
        "pipeline": pipeline,
        "consistency": consistency,
        "depth_metrics": depth_eval,
        "steps": steps_json(&steps),
    });
    let mut md = format!(
        "# edam demo: monocular, real endoscopy\n\n`{h}` (Hamlyn, da Vinci, left view only) \
         played as a {:.0} Hz camera into the three ROS 2 nodes (separate processes, DDS on \
         loopback). The depth node ran the shipped network on the images the tracker asked \
         for; nothing from the stereo pair or its depth went into the pipeline.\n\n\
         | step | seconds |\n|---|---|\n",
        num(&pipeline, "fps")
    );
    md.push_str(&steps_table(&steps));
    let status = |node: &str, key: &str| {
        pipeline["status"][node][key]
            .as_str()
            .unwrap_or("?")
            .to_string()
    };
    md.push_str(&format!(
        "\n| pipeline | value |\n|---|---|\n\
         | images sent / poses received | {} / {} |\n\
         | image-to-pose latency p50 / p99 | {:.1} / {:.1} ms |\n\
         | keyframe-to-mesh-chunk latency p50 / p99 | {:.0} / {:.0} ms |\n\
         | keyframes / depth frames from the network | {} / {} |\n\
         | tracking lost (re-anchored) | {} |\n\
         | map chunks (newest versions) / triangles | {} / {} |\n",
        num(&pipeline, "images"),
        num(&pipeline, "poses"),
        num(&pipeline, "image_to_pose_ms_p50"),
        num(&pipeline, "image_to_pose_ms_p99"),
        num(&pipeline, "keyframe_to_chunk_ms_p50"),
        num(&pipeline, "keyframe_to_chunk_ms_p99"),
        status("edam/tracker", "keyframes"),
        status("edam/depth", "published"),
        pipeline["status"]["edam/tracker"]["reanchors"]
            .as_str()
            .unwrap_or("0"),
        num(&pipeline, "chunks"),
        num(&pipeline, "triangles"),
    ));
    md.push_str(&format!(
        "\nThere are no ground-truth poses for these frames. Tracking is scored by consistency \
         (`edam eval consistency`): frame i's stereo depth (`depth01`, used only here) moved by \
         the estimated motion onto frame i+k, median |z - z(i+k)|; the still camera is the \
         reference a tracker must beat.\n\n```\n{consistency}\n```\n"
    ));
    md.push_str(&format!(
        "\nDepth network against `depth01` (every 10th frame, no scaling: the metric depth the \
         map is built from): abs_rel {:.3}, RMSE {:.2} mm. The shipped model was trained on all \
         600 of these frames, so this shows the stage working, not how it generalises (its card, \
         `models/README.md`, has the held-out figures).\n\nPicture: `{view_s}` (frame 300 or \
         the nearest with a pose, the network's depth for it, the map rendered from its \
         estimated pose, and the map with the camera path). Files: `{traj_s}`, `{mesh_s}`, `summary.json`.\n",
        depth_eval
            .get("mean")
            .map_or(f64::NAN, |m| num(m, "abs_rel")),
        depth_eval
            .get("mean")
            .map_or(f64::NAN, |m| num(m, "rmse_mm")),
    ));
    write_summary(out, &summary, &md)
}
