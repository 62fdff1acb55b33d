//! `edam info DIR`: what a dataset folder holds.

use std::path::PathBuf;

use anyhow::Context;
use edam::io::dataset::{DatasetOptions, open_dataset};

/// Arguments of `edam info`.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// Dataset folder (TUM RGB-D, Hamlyn rectified or EDaM test layout).
    pub dataset: PathBuf,
    /// Depth PNG units per metre (default: the layout's, e.g. 5000 for TUM, 1000 for Hamlyn).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// Decode every frame (checks all files) instead of only the first.
    #[arg(long)]
    pub check_all: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `edam info`.
pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let options = DatasetOptions {
        depth_units_per_m: args.depth_scale,
    };
    let seq = open_dataset(&args.dataset, &options)?;
    let to_check = if args.check_all { seq.len() } else { 1 };
    let bar = super::progress_bar(to_check as u64, "checking");
    let mut depth_stats = None;
    for i in 0..to_check {
        let frame = seq
            .load(i)
            .with_context(|| format!("frame {i} of {}", seq.root.display()))?;
        if i == 0
            && let Some(d) = &frame.depth_m
        {
            let mut valid: Vec<f32> = d.data().iter().copied().filter(|v| v.is_finite()).collect();
            valid.sort_by(f32::total_cmp);
            if !valid.is_empty() {
                depth_stats = Some((
                    valid.len() as f64 / d.len() as f64,
                    valid[0],
                    valid[valid.len() / 2],
                    valid[valid.len() - 1],
                ));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let with_depth = seq.frames.iter().filter(|f| f.depth_path.is_some()).count();
    let with_right = seq.frames.iter().filter(|f| f.right_path.is_some()).count();
    let with_gt = seq
        .frames
        .iter()
        .filter(|f| f.world_from_camera_gt.is_some())
        .count();
    let c = seq.camera;
    let duration_s = seq.frames.last().map_or(0.0, |f| f.timestamp_s) - seq.frames[0].timestamp_s;
    if args.json {
        let value = serde_json::json!({
            "root": seq.root,
            "layout": seq.layout,
            "frames": seq.len(),
            "duration_s": duration_s,
            "camera": c,
            "depth_units_per_m": seq.depth_units_per_m,
            "frames_with_depth": with_depth,
            "frames_with_right": with_right,
            "frames_with_ground_truth": with_gt,
            "frames_checked": to_check,
            "first_depth": depth_stats.map(|(v, min, med, max)| serde_json::json!({
                "valid_fraction": v, "min_m": min, "median_m": med, "max_m": max })),
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        println!("dataset   {} ({:?} layout)", seq.root.display(), seq.layout);
        println!("frames    {} over {duration_s:.2} s", seq.len());
        println!(
            "camera    {}x{} fx {:.3} fy {:.3} cx {:.3} cy {:.3}",
            c.width, c.height, c.fx, c.fy, c.cx, c.cy
        );
        println!(
            "depth     {with_depth} frames, {} units per metre",
            seq.depth_units_per_m
        );
        if let Some((v, min, med, max)) = depth_stats {
            println!(
                "          first frame: {:.1} % valid, {:.1} / {:.1} / {:.1} mm min / median / max",
                v * 100.0,
                min * 1e3,
                med * 1e3,
                max * 1e3
            );
        }
        println!("right     {with_right} frames");
        println!("gt poses  {with_gt} frames");
        println!("checked   {to_check} frames decoded without error");
    }
    Ok(())
}
