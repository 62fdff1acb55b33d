//! `edam eval depth`: Eigen metrics of predicted depth maps against ground truth.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use edam::eval::depth::{DepthEvalParams, DepthMetrics, Scaling, evaluate_image, mean_metrics};
use edam::image::DepthImage;
use edam::io::IoError;
use edam::io::dataset::{DatasetOptions, open_dataset};

/// Scaling choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScalingArg {
    /// Per-image median scaling.
    Median,
    /// Metric predictions as they are.
    None,
}

/// A trivial predictor to score the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    /// The median ground-truth depth of the evaluated frames, everywhere.
    Constant,
}

/// Arguments of `edam eval depth`.
#[derive(Debug, clap::Args)]
pub struct EvalDepthArgs {
    /// Predicted depth: a folder of uint16 mm PNGs (`STEM.png` or `STEM_depth.png`) or float
    /// metre `.npy` files, named after the ground-truth frames.
    #[arg(long, required_unless_present = "baseline")]
    pub pred: Option<PathBuf>,
    /// Ground truth: a dataset folder (its depth) or a folder of uint16 mm PNGs.
    #[arg(long)]
    pub gt: PathBuf,
    /// Per-image scaling.
    #[arg(long, value_enum, default_value_t = ScalingArg::None)]
    pub scaling: ScalingArg,
    /// Ground truth must exceed this, mm.
    #[arg(long, default_value_t = 1.0)]
    pub min_mm: f64,
    /// Ground truth must be below this, mm.
    #[arg(long, default_value_t = 300.0)]
    pub max_mm: f64,
    /// First frame index of the ground truth to evaluate (inclusive).
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index (inclusive).
    #[arg(long)]
    pub last: Option<usize>,
    /// Write per-frame metrics here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Score a trivial baseline instead of `--pred`.
    #[arg(long, value_enum)]
    pub baseline: Option<Baseline>,
    /// Skip ground-truth frames without a prediction (e.g. only keyframes were written)
    /// instead of failing; the count is printed.
    #[arg(long)]
    pub allow_missing: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Ground-truth frames: (name stem, depth loader).
fn gt_frames(gt: &Path) -> anyhow::Result<Vec<(String, PathBuf, f64)>> {
    match open_dataset(gt, &DatasetOptions::default()) {
        Ok(seq) => Ok(seq
            .frames
            .iter()
            .filter_map(|f| {
                let stem = f.color_path.file_stem()?.to_string_lossy().into_owned();
                Some((stem, f.depth_path.clone()?, seq.depth_units_per_m))
            })
            .collect()),
        Err(IoError::UnknownLayout { .. }) => {
            let mut out: Vec<(u64, String, PathBuf)> = Vec::new();
            for e in
                std::fs::read_dir(gt).with_context(|| format!("cannot list {}", gt.display()))?
            {
                let p = e?.path();
                if p.extension().is_some_and(|x| x == "png") {
                    let stem = p
                        .file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    let n = stem.parse::<u64>().with_context(|| {
                        format!("{}: ground-truth file names must be integers", p.display())
                    })?;
                    out.push((n, stem, p));
                }
            }
            out.sort();
            Ok(out.into_iter().map(|(_, s, p)| (s, p, 1000.0)).collect())
        }
        Err(e) => Err(e.into()),
    }
}

pub(crate) fn read_pred(dir: &Path, stem: &str) -> anyhow::Result<DepthImage> {
    for name in [format!("{stem}.png"), format!("{stem}_depth.png")] {
        let p = dir.join(&name);
        if p.is_file() {
            return Ok(edam::io::png::read_depth_png(&p, 1000.0)?);
        }
    }
    let p = dir.join(format!("{stem}.npy"));
    if p.is_file() {
        return Ok(edam::io::npy::read_npy_f32(&p)?);
    }
    bail!(
        "{}: no prediction for ground-truth frame {stem} (expected {stem}.png, {stem}_depth.png or {stem}.npy)",
        dir.display()
    )
}

/// Whether `dir` holds a prediction for frame `stem` (any of [`read_pred`]'s names).
pub(crate) fn has_pred(dir: &Path, stem: &str) -> bool {
    [
        format!("{stem}.png"),
        format!("{stem}_depth.png"),
        format!("{stem}.npy"),
    ]
    .iter()
    .any(|n| dir.join(n).is_file())
}

/// Runs `edam eval depth`.
pub fn run(args: EvalDepthArgs) -> anyhow::Result<()> {
    let frames = gt_frames(&args.gt)?;
    if frames.is_empty() {
        bail!("{}: no ground-truth depth frames", args.gt.display());
    }
    let last = args.last.unwrap_or(frames.len() - 1).min(frames.len() - 1);
    if args.first > last {
        bail!("--first {} is past the last frame {last}", args.first);
    }
    let frames = &frames[args.first..=last];
    let params = DepthEvalParams {
        min_mm: args.min_mm,
        max_mm: args.max_mm,
        scaling: match args.scaling {
            ScalingArg::Median => Scaling::Median,
            ScalingArg::None => Scaling::None,
        },
    };
    let load_gt = |(stem, path, units): &(String, PathBuf, f64)| -> anyhow::Result<(String, Vec<f32>, (u32, u32))> {
        let d = edam::io::png::read_depth_png(path, *units)?;
        let size = d.size();
        Ok((stem.clone(), d.data().iter().map(|v| v * 1000.0).collect(), size))
    };
    let gts: Vec<_> = frames.iter().map(load_gt).collect::<anyhow::Result<_>>()?;
    let constant_mm = if args.baseline.is_some() {
        let mut all: Vec<f32> = gts
            .iter()
            .flat_map(|(_, g, _)| g.iter().copied())
            .filter(|g| (*g as f64) > args.min_mm && (*g as f64) < args.max_mm)
            .collect();
        if all.is_empty() {
            bail!(
                "no valid ground-truth pixels in ({}, {}) mm",
                args.min_mm,
                args.max_mm
            );
        }
        all.sort_by(f32::total_cmp);
        Some(all[all.len() / 2])
    } else {
        None
    };
    let mut rows: Vec<(String, DepthMetrics)> = Vec::new();
    let mut skipped = 0usize;
    let mut missing = 0usize;
    for (stem, gt, size) in &gts {
        let pred: Vec<f32> = match (constant_mm, &args.pred) {
            (Some(c), _) => vec![c; gt.len()],
            (None, Some(dir)) => {
                if args.allow_missing && !has_pred(dir, stem) {
                    missing += 1;
                    continue;
                }
                let p = read_pred(dir, stem)?;
                if p.size() != *size {
                    bail!(
                        "{}: prediction for frame {stem} is {}x{}, ground truth {}x{}",
                        dir.display(),
                        p.width(),
                        p.height(),
                        size.0,
                        size.1
                    );
                }
                p.data().iter().map(|v| v * 1000.0).collect()
            }
            (None, None) => bail!("give --pred or --baseline"),
        };
        match evaluate_image(&pred, gt, &params)? {
            Some(m) => rows.push((stem.clone(), m)),
            None => skipped += 1,
        }
    }
    if rows.is_empty() {
        bail!("no frame had valid pixels");
    }
    let per_image: Vec<DepthMetrics> = rows.iter().map(|(_, m)| *m).collect();
    let mean = mean_metrics(&per_image);
    if let Some(csv) = &args.csv {
        let mut s = String::from(
            "frame,abs_rel,sq_rel_mm,rmse_mm,rmse_log,delta1,delta2,delta3,pearson,scale_ratio,valid_pixels\n",
        );
        for (stem, m) in &rows {
            s.push_str(&format!(
                "{stem},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{}\n",
                m.abs_rel,
                m.sq_rel_mm,
                m.rmse_mm,
                m.rmse_log,
                m.delta1,
                m.delta2,
                m.delta3,
                m.pearson,
                m.scale_ratio,
                m.valid_pixels
            ));
        }
        std::fs::write(csv, s).with_context(|| format!("cannot write {}", csv.display()))?;
    }
    let what = match (args.baseline, &args.pred) {
        (Some(_), _) => format!("constant {:.2} mm", constant_mm.unwrap_or(0.0)),
        (None, Some(p)) => p.display().to_string(),
        (None, None) => String::new(),
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "prediction": what, "images": rows.len(), "skipped_images": skipped,
                "frames_without_prediction": missing,
                "scaling": format!("{:?}", args.scaling).to_lowercase(), "mean": mean,
            }))?
        );
    } else {
        println!(
            "{} images ({} skipped without valid pixels, {} without a prediction), scaling {:?}, GT in ({}, {}) mm, prediction: {what}",
            rows.len(),
            skipped,
            missing,
            args.scaling,
            args.min_mm,
            args.max_mm
        );
        println!(
            "| abs_rel | sq_rel (mm) | rmse (mm) | rmse_log | d<1.25 | d<1.25^2 | d<1.25^3 | pearson |"
        );
        println!("|---|---|---|---|---|---|---|---|");
        println!(
            "| {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            mean.abs_rel,
            mean.sq_rel_mm,
            mean.rmse_mm,
            mean.rmse_log,
            mean.delta1,
            mean.delta2,
            mean.delta3,
            mean.pearson
        );
    }
    Ok(())
}
