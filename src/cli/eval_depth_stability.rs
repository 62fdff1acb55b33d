//! `edam eval depth-stability`: how much the scale of predicted depth jumps between
//! consecutive frames. See `edam::eval::consistency::depth_scale_ratio`.

use std::path::PathBuf;

use anyhow::bail;
use edam::eval::consistency::{PairOptions, depth_scale_ratio};
use edam::fusion::poses::match_poses_to_frames;
use edam::io::dataset::{DatasetOptions, open_dataset};
use rayon::prelude::*;

use super::eval_depth::{has_pred, read_pred};

/// Arguments of `edam eval depth-stability`.
#[derive(Debug, clap::Args)]
pub struct EvalDepthStabilityArgs {
    /// The dataset (its frames' names and time stamps, and its camera).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Predicted depth folders (`edam depth` output, or `edam fuse --integrated-depth-out`),
    /// one row each; `LABEL=DIR` names the row. Consecutive frames that both have a
    /// prediction are compared.
    #[arg(long, required = true)]
    pub pred: Vec<String>,
    /// TUM trajectory (world_from_camera) whose relative poses move one frame's depth into
    /// the next (e.g. `edam track --depth gt`).
    #[arg(long)]
    pub trajectory: PathBuf,
    /// First frame index (inclusive).
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index (inclusive; default: the last frame).
    #[arg(long)]
    pub last: Option<usize>,
    /// Compare every `stride`-th pixel in x and y.
    #[arg(long, default_value_t = 2)]
    pub stride: u32,
    /// Largest time difference between a pose and its frame, seconds.
    #[arg(long, default_value_t = 1e-3)]
    pub max_dt: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    label: String,
    pairs: usize,
    /// Median over pairs of `|ratio - 1|`, percent.
    median_jitter_pct: f64,
    /// 90th percentile of `|ratio - 1|`, percent.
    p90_jitter_pct: f64,
    /// Median ratio (a drift of the scale shows here).
    median_ratio: f64,
}

/// Runs `edam eval depth-stability`.
pub fn run(args: EvalDepthStabilityArgs) -> anyhow::Result<()> {
    let seq = open_dataset(&args.dataset, &DatasetOptions::default())?;
    if seq.is_empty() {
        bail!("{}: no frames", args.dataset.display());
    }
    let last = args.last.unwrap_or(seq.len() - 1).min(seq.len() - 1);
    if args.first > last {
        bail!("--first {} is past --last {last}", args.first);
    }
    let poses = edam::io::trajectory::read_tum(&args.trajectory)?;
    let frame_times: Vec<f64> = seq.frames.iter().map(|f| f.timestamp_s).collect();
    let pose_times: Vec<f64> = poses.iter().map(|p| p.timestamp_s).collect();
    let matched = match_poses_to_frames(&frame_times, &pose_times, args.max_dt);
    let stems: Vec<String> = seq
        .frames
        .iter()
        .map(|f| {
            f.color_path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let options = PairOptions {
        stride: args.stride,
        min_compared: 200,
        ..PairOptions::default()
    };
    let mut rows = Vec::new();
    for spec in &args.pred {
        let (label, dir) = match spec.split_once('=') {
            Some((l, d)) if !l.is_empty() && !d.is_empty() => (l.to_string(), PathBuf::from(d)),
            _ => (spec.clone(), PathBuf::from(spec)),
        };
        let frames: Vec<usize> = (args.first..=last)
            .filter(|&i| matched[i].is_some() && has_pred(&dir, &stems[i]))
            .collect();
        if frames.len() < 2 {
            bail!(
                "{}: fewer than two frames in {}-{last} have both a prediction and a pose",
                dir.display(),
                args.first
            );
        }
        let ratios: Vec<Option<f64>> = frames
            .par_windows(2)
            .map(|w| -> anyhow::Result<Option<f64>> {
                let (a, b) = (w[0], w[1]);
                let (Some(pa), Some(pb)) = (matched[a], matched[b]) else {
                    return Ok(None);
                };
                let da = read_pred(&dir, &stems[a])?;
                let db = read_pred(&dir, &stems[b])?;
                let b_from_a = poses[pb].world_from_camera.inverse() * poses[pa].world_from_camera;
                Ok(depth_scale_ratio(
                    &seq.camera,
                    &da,
                    &db,
                    &b_from_a,
                    &options,
                )?)
            })
            .collect::<anyhow::Result<_>>()?;
        let mut jitter: Vec<f64> = ratios
            .iter()
            .flatten()
            .map(|r| (r - 1.0).abs() * 100.0)
            .collect();
        let mut all: Vec<f64> = ratios.iter().flatten().copied().collect();
        if jitter.is_empty() {
            bail!("{}: no consecutive pair overlapped", dir.display());
        }
        jitter.sort_by(f64::total_cmp);
        all.sort_by(f64::total_cmp);
        let q = |v: &[f64], f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
        rows.push(Row {
            label,
            pairs: jitter.len(),
            median_jitter_pct: q(&jitter, 0.5),
            p90_jitter_pct: q(&jitter, 0.9),
            median_ratio: q(&all, 0.5),
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "frames {}-{last}, poses from {}: scale ratio of consecutive predictions after warping",
            args.first,
            args.trajectory.display()
        );
        println!("| depth | pairs | median |ratio - 1| | p90 |ratio - 1| | median ratio |");
        println!("|---|---|---|---|---|");
        for r in &rows {
            println!(
                "| {} | {} | {:.2} % | {:.2} % | {:.4} |",
                r.label, r.pairs, r.median_jitter_pct, r.p90_jitter_pct, r.median_ratio
            );
        }
    }
    Ok(())
}
