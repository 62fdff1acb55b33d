//! `edam eval traj`: ATE and RPE of an estimated trajectory against ground truth (evo's
//! definitions, see `edam::eval::trajectory`).

use std::path::PathBuf;

use edam::eval::trajectory::{Alignment, StampedPose, evaluate};
use edam::io::trajectory::read_tum;

/// Arguments of `edam eval traj`.
#[derive(Debug, clap::Args)]
pub struct EvalTrajArgs {
    /// Ground-truth trajectory (TUM format).
    #[arg(long)]
    pub gt: PathBuf,
    /// Estimated trajectory (TUM format).
    #[arg(long)]
    pub est: PathBuf,
    /// Alignment of the estimate before the ATE.
    #[arg(long, value_enum, default_value_t = AlignChoice::Se3)]
    pub align: AlignChoice,
    /// Largest timestamp difference for association, seconds (evo's default).
    #[arg(long, default_value_t = 0.01)]
    pub max_dt: f64,
    /// Aligned position error that counts as a failure, millimetres (for "frames until
    /// failure").
    #[arg(long, default_value_t = 10.0)]
    pub failure_threshold_mm: f64,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Alignment choices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AlignChoice {
    /// No alignment.
    None,
    /// Rigid.
    Se3,
    /// Similarity (with scale).
    Sim3,
}

/// Runs `edam eval traj`.
pub fn run(args: EvalTrajArgs) -> anyhow::Result<()> {
    let load = |p: &PathBuf| -> anyhow::Result<Vec<StampedPose>> {
        Ok(read_tum(p)?
            .into_iter()
            .map(|t| StampedPose {
                timestamp_s: t.timestamp_s,
                world_from_camera: t.world_from_camera,
            })
            .collect())
    };
    let gt = load(&args.gt)?;
    let est = load(&args.est)?;
    let alignment = match args.align {
        AlignChoice::None => Alignment::None,
        AlignChoice::Se3 => Alignment::Se3,
        AlignChoice::Sim3 => Alignment::Sim3,
    };
    let m = evaluate(&gt, &est, alignment, args.max_dt)?;
    let until_failure = m.frames_until_failure(args.failure_threshold_mm * 1e-3);
    if args.json {
        let doc = serde_json::json!({
            "gt": args.gt,
            "est": args.est,
            "align": format!("{:?}", args.align).to_lowercase(),
            "metrics": m,
            "ate_rmse_mm": m.ate_rmse_m * 1e3,
            "rpe_translation_rmse_mm": m.rpe_translation_rmse_m * 1e3,
            "rpe_rotation_rmse_deg": m.rpe_rotation_rmse_deg,
            "failure_threshold_mm": args.failure_threshold_mm,
            "frames_until_failure": until_failure,
            "estimated_poses": est.len(),
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "matched poses      {} of {} estimated",
            m.matched,
            est.len()
        );
        println!(
            "ATE RMSE           {:.3} mm (mean {:.3}, median {:.3}, max {:.3})",
            m.ate_rmse_m * 1e3,
            m.ate_mean_m * 1e3,
            m.ate_median_m * 1e3,
            m.ate_max_m * 1e3
        );
        println!(
            "RPE translation    {:.4} mm/frame RMSE (mean {:.4})",
            m.rpe_translation_rmse_m * 1e3,
            m.rpe_translation_mean_m * 1e3
        );
        println!(
            "RPE rotation       {:.4} deg/frame RMSE (mean {:.4})",
            m.rpe_rotation_rmse_deg, m.rpe_rotation_mean_deg
        );
        if alignment == Alignment::Sim3 {
            println!("alignment scale    {:.5}", m.alignment_scale);
        }
        println!(
            "frames until failure {} (aligned error > {} mm)",
            until_failure, args.failure_threshold_mm
        );
    }
    Ok(())
}
