//! `edam eval mesh`: accuracy, completeness and Chamfer distance of a mesh against a
//! ground-truth mesh.

use std::path::PathBuf;

use anyhow::Context;
use edam::eval::mesh::{MeshEvalConfig, evaluate_mesh};
use edam::eval::trajectory::{StampedPose, anchor_at_first_pose};
use edam::io::ply::read_ply;
use edam::io::trajectory::read_tum;

/// Arguments of `edam eval mesh`.
#[derive(Debug, clap::Args)]
pub struct EvalMeshArgs {
    /// Ground-truth mesh (PLY).
    #[arg(long)]
    pub gt: PathBuf,
    /// Estimated mesh (PLY), in the same frame (or in the estimated trajectory's world, with
    /// `--gt-trajectory` and `--est-trajectory`).
    #[arg(long)]
    pub est: PathBuf,
    /// Ground-truth trajectory (TUM) for anchoring the estimate's world frame: the mesh is
    /// moved by `gt(t0) est(t0)^-1` at the first estimated pose `t0` before it is scored (a
    /// tracker starts its world at its first keyframe, not always frame 0). Needs
    /// `--est-trajectory`.
    #[arg(long, requires = "est_trajectory")]
    pub gt_trajectory: Option<PathBuf>,
    /// The trajectory (TUM) whose world frame the estimated mesh is in.
    #[arg(long, requires = "gt_trajectory")]
    pub est_trajectory: Option<PathBuf>,
    /// Largest timestamp difference when matching the two trajectories, seconds.
    #[arg(long, default_value_t = 0.01)]
    pub max_dt: f64,
    /// Completeness tolerance, millimetres.
    #[arg(long, default_value_t = 1.0)]
    pub tolerance_mm: f64,
    /// Ground-truth surface sample spacing, millimetres.
    #[arg(long, default_value_t = 0.5)]
    pub sample_spacing_mm: f64,
    /// Distances are capped here, millimetres (bounds the search and far outliers' weight).
    #[arg(long, default_value_t = 3.0)]
    pub max_distance_mm: f64,
    /// Keep in accuracy the estimated vertices whose nearest GT point is on the GT's open
    /// border (by default they are beyond a cropped GT, unmeasurable, and left out).
    #[arg(long)]
    pub keep_beyond_gt_boundary: bool,
    /// Count in completeness only the ground truth within this distance of an estimated
    /// vertex (leaves out what no camera saw). Default: all of the ground truth.
    #[arg(long)]
    pub seen_radius_mm: Option<f64>,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `edam eval mesh`.
pub fn run(args: EvalMeshArgs) -> anyhow::Result<()> {
    let gt = read_ply(&args.gt)?;
    let mut est = read_ply(&args.est)?;
    let mut anchor = None;
    if let (Some(g), Some(e)) = (&args.gt_trajectory, &args.est_trajectory) {
        let load = |p: &PathBuf| -> anyhow::Result<Vec<StampedPose>> {
            Ok(read_tum(p)?
                .into_iter()
                .map(|t| StampedPose {
                    timestamp_s: t.timestamp_s,
                    world_from_camera: t.world_from_camera,
                })
                .collect())
        };
        let (gt_from_est, t0) = anchor_at_first_pose(&load(g)?, &load(e)?, args.max_dt)
            .with_context(|| {
                format!(
                    "no pose of {} matches a pose of {} within {} s: cannot anchor the mesh",
                    e.display(),
                    g.display(),
                    args.max_dt
                )
            })?;
        est = est.transformed(&gt_from_est);
        anchor = Some((gt_from_est, t0));
    }
    let config = MeshEvalConfig {
        tolerance_m: args.tolerance_mm * 1e-3,
        sample_spacing_m: args.sample_spacing_mm * 1e-3,
        max_distance_m: args.max_distance_mm * 1e-3,
        keep_beyond_boundary: args.keep_beyond_gt_boundary,
        seen_radius_m: args.seen_radius_mm.map(|r| r * 1e-3),
    };
    let m = evaluate_mesh(&gt, &est, &config)?;
    if args.json {
        let mut doc = serde_json::to_value(&m)?;
        if let (Some((p, t0)), Some(obj)) = (anchor, doc.as_object_mut()) {
            obj.insert("anchored_at_s".into(), t0.into());
            obj.insert(
                "anchor_offset_mm".into(),
                (p.translation.vector.norm() * 1e3).into(),
            );
        }
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        if let Some((p, t0)) = anchor {
            println!(
                "anchored at the estimate's first pose (t = {t0:.6} s): its world is {:.4} mm \
                 from the ground truth's",
                p.translation.vector.norm() * 1e3
            );
        }
        println!(
            "accuracy (estimate -> GT surface): mean {:.4} mm, median {:.4} mm, p95 {:.4} mm \
             over {} vertices ({} beyond the GT border left out)",
            m.accuracy_mean_mm,
            m.accuracy_median_mm,
            m.accuracy_p95_mm,
            m.estimate_vertices,
            m.estimate_vertices_beyond_boundary
        );
        println!(
            "completeness: {:.2} % of {:.2} cm^2 of GT within {} mm (GT -> estimate mean {:.4} mm)",
            100.0 * m.completeness,
            m.ground_truth_area_cm2,
            m.completeness_tolerance_mm,
            m.completeness_mean_mm
        );
        println!("chamfer: {:.4} mm", m.chamfer_mm);
    }
    Ok(())
}
