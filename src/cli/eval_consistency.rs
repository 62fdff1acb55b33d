//! `edam eval consistency`: ground-truth-free tracking accuracy on real video with depth
//! (Hamlyn's stereo depth, any TUM dataset's sensor depth). See `edam::eval::consistency`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use edam::eval::consistency::{
    GapConsistency, PairConsistency, PairOptions, pair_consistency, plan_pairs, summarise,
};
use edam::fusion::poses::match_poses_to_frames;
use edam::geometry::Pose;
use edam::image::DepthImage;
use edam::io::dataset::{DatasetOptions, open_dataset};
use rayon::prelude::*;

/// Arguments of `edam eval consistency`.
#[derive(Debug, clap::Args)]
pub struct EvalConsistencyArgs {
    /// The dataset whose depth is compared (Hamlyn rectified, TUM RGB-D with depth).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Estimated trajectories (TUM, world_from_camera), one row each; `LABEL=FILE` names the
    /// row. The still camera (identity relative poses) is always added as the reference.
    #[arg(long, required = true)]
    pub trajectory: Vec<String>,
    /// Gaps `k` between the compared frames, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "5,20,60,120")]
    pub k: Vec<usize>,
    /// A pair starts every this many frames.
    #[arg(long, default_value_t = 10)]
    pub every: usize,
    /// First frame index of the evaluated range (default: the first frame with a pose in
    /// every trajectory).
    #[arg(long)]
    pub first: Option<usize>,
    /// Last frame index, inclusive (default: the last frame with a pose in every trajectory).
    #[arg(long)]
    pub last: Option<usize>,
    /// Compare every `stride`-th pixel in x and y.
    #[arg(long, default_value_t = 2)]
    pub stride: u32,
    /// Depth at or beyond this is ignored, metres (EDaM's saturation, 0.3).
    #[arg(long, default_value_t = 0.3)]
    pub max_depth_m: f64,
    /// Largest time difference between a pose and its frame, seconds.
    #[arg(long, default_value_t = 1e-3)]
    pub max_dt: f64,
    /// Print JSON (all pairs and the summaries) instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    label: String,
    trajectory: Option<PathBuf>,
    gaps: Vec<GapConsistency>,
    pairs: Vec<PairConsistency>,
    pairs_without_pose: usize,
}

/// Runs `edam eval consistency`.
pub fn run(args: EvalConsistencyArgs) -> anyhow::Result<()> {
    if args.every == 0 {
        bail!("--every must be at least 1");
    }
    if args.k.is_empty() || args.k.contains(&0) {
        bail!("--k: expected positive frame gaps, e.g. 5,20,60,120");
    }
    let seq = open_dataset(&args.dataset, &DatasetOptions::default())?;
    if seq.is_empty() {
        bail!("{}: no frames", args.dataset.display());
    }
    let frame_times: Vec<f64> = seq.frames.iter().map(|f| f.timestamp_s).collect();
    let mut estimates: Vec<(String, PathBuf, Vec<Option<Pose>>)> = Vec::new();
    for spec in &args.trajectory {
        let (label, path) = match spec.split_once('=') {
            Some((l, p)) if !l.is_empty() && !p.is_empty() => (l.to_string(), PathBuf::from(p)),
            _ => {
                let p = PathBuf::from(spec);
                let l = p
                    .file_stem()
                    .map_or_else(|| spec.clone(), |s| s.to_string_lossy().into_owned());
                (l, p)
            }
        };
        let poses = edam::io::trajectory::read_tum(&path)?;
        let pose_times: Vec<f64> = poses.iter().map(|p| p.timestamp_s).collect();
        let matched = match_poses_to_frames(&frame_times, &pose_times, args.max_dt);
        let per_frame: Vec<Option<Pose>> = matched
            .iter()
            .map(|m| m.map(|j| poses[j].world_from_camera))
            .collect();
        if per_frame.iter().all(Option::is_none) {
            bail!(
                "{}: no pose matches a frame of {} within {} s (are the timestamps the dataset's?)",
                path.display(),
                args.dataset.display(),
                args.max_dt
            );
        }
        estimates.push((label, path, per_frame));
    }
    // The common range: where every trajectory has poses, unless given.
    let first_posed = |v: &Vec<Option<Pose>>| v.iter().position(Option::is_some).unwrap_or(0);
    let last_posed = |v: &Vec<Option<Pose>>| v.iter().rposition(Option::is_some).unwrap_or(0);
    let first = args.first.unwrap_or_else(|| {
        estimates
            .iter()
            .map(|e| first_posed(&e.2))
            .max()
            .unwrap_or(0)
    });
    let last = args
        .last
        .unwrap_or_else(|| {
            estimates
                .iter()
                .map(|e| last_posed(&e.2))
                .min()
                .unwrap_or(0)
        })
        .min(seq.len() - 1);
    if first > last {
        bail!("--first {first} is past --last {last}");
    }
    let planned = plan_pairs(first, last, &args.k, args.every);
    if planned.is_empty() {
        bail!(
            "frames {first}-{last} are too few for the gaps {:?} (need at least {} frames)",
            args.k,
            args.k.iter().min().copied().unwrap_or(0) + 1
        );
    }
    // Load each needed depth map once, in parallel.
    let mut needed: Vec<usize> = planned.iter().flat_map(|p| [p.source, p.target]).collect();
    needed.sort_unstable();
    needed.dedup();
    let loaded: Vec<(usize, DepthImage)> = needed
        .par_iter()
        .map(|&i| -> anyhow::Result<(usize, DepthImage)> {
            let frame = seq
                .load(i)
                .with_context(|| format!("frame {i} of {}", seq.root.display()))?;
            let depth = frame.depth_m.with_context(|| {
                format!(
                    "{}: frame {i} has no depth (consistency needs depth in every compared frame)",
                    seq.root.display()
                )
            })?;
            Ok((i, depth))
        })
        .collect::<anyhow::Result<_>>()?;
    let depth: BTreeMap<usize, DepthImage> = loaded.into_iter().collect();
    let options = PairOptions {
        stride: args.stride,
        max_depth_m: args.max_depth_m,
        ..Default::default()
    };
    let evaluate =
        |poses: Option<&Vec<Option<Pose>>>| -> anyhow::Result<(Vec<PairConsistency>, usize)> {
            let results: Vec<Option<Option<PairConsistency>>> = planned
                .par_iter()
                .map(|p| -> anyhow::Result<Option<Option<PairConsistency>>> {
                    let target_from_source = match poses {
                        None => Pose::identity(),
                        Some(v) => match (v[p.source], v[p.target]) {
                            (Some(a), Some(b)) => b.inverse() * a,
                            _ => return Ok(None),
                        },
                    };
                    let (Some(ds), Some(dt)) = (depth.get(&p.source), depth.get(&p.target)) else {
                        return Ok(None);
                    };
                    Ok(Some(pair_consistency(
                        &seq.camera,
                        *p,
                        ds,
                        dt,
                        &target_from_source,
                        &options,
                    )?))
                })
                .collect::<anyhow::Result<_>>()?;
            let without_pose = results.iter().filter(|r| r.is_none()).count();
            Ok((
                results.into_iter().flatten().flatten().collect(),
                without_pose,
            ))
        };
    let mut rows = Vec::new();
    let (still, _) = evaluate(None)?;
    rows.push(Row {
        label: "still camera".into(),
        trajectory: None,
        gaps: summarise(&planned, &still),
        pairs: still,
        pairs_without_pose: 0,
    });
    for (label, path, poses) in &estimates {
        let (pairs, without_pose) = evaluate(Some(poses))?;
        rows.push(Row {
            label: label.clone(),
            trajectory: Some(path.clone()),
            gaps: summarise(&planned, &pairs),
            pairs,
            pairs_without_pose: without_pose,
        });
    }
    if args.json {
        let doc = serde_json::json!({
            "dataset": seq.root,
            "first": first,
            "last": last,
            "every": args.every,
            "stride": args.stride,
            "max_depth_m": args.max_depth_m,
            "rows": rows,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "consistency on {} frames {first}-{last}, a pair every {} frames: median over pairs of the median |z moved - z| (mm)",
        seq.root.display(),
        args.every
    );
    let header: Vec<String> = args.k.iter().map(|k| format!("k = {k}")).collect();
    println!("| trajectory | {} | pairs |", header.join(" | "));
    println!("|---|{}---|", "---|".repeat(args.k.len()));
    for row in &rows {
        let cells: Vec<String> = row
            .gaps
            .iter()
            .map(|g| format!("{:.2}", g.median_m * 1e3))
            .collect();
        let counted: usize = row.gaps.iter().map(|g| g.pairs).sum();
        println!(
            "| {} | {} | {counted} / {} |",
            row.label,
            cells.join(" | "),
            planned.len()
        );
    }
    Ok(())
}
