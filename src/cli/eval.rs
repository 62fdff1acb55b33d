//! `edam eval ...`: metrics against ground truth.

use clap::Subcommand;

/// What to evaluate.
#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Trajectory: ATE and RPE against a ground-truth trajectory.
    Traj(super::eval_traj::EvalTrajArgs),
    /// Mesh: accuracy, completeness and Chamfer distance against a ground-truth mesh.
    Mesh(super::eval_mesh::EvalMeshArgs),
    /// Mesh against held-out depth: render a fused mesh into frames that were not fused.
    MeshDepth(super::eval_mesh_depth::EvalMeshDepthArgs),
    /// Depth: Eigen metrics (abs_rel, rmse, deltas) per image, averaged over images.
    Depth(super::eval_depth::EvalDepthArgs),
    /// Tracking without ground truth: frame i's depth moved by the estimated relative pose
    /// into frame i + k, compared with that frame's depth, for several gaps k.
    Consistency(super::eval_consistency::EvalConsistencyArgs),
    /// Depth stability: the scale ratio between consecutive predicted depth maps after
    /// moving one into the other with a trajectory's poses.
    DepthStability(super::eval_depth_stability::EvalDepthStabilityArgs),
}

/// Runs an evaluation subcommand.
pub fn run(cmd: EvalCommand) -> anyhow::Result<()> {
    match cmd {
        EvalCommand::Traj(args) => super::eval_traj::run(args),
        EvalCommand::Mesh(args) => super::eval_mesh::run(args),
        EvalCommand::Depth(args) => super::eval_depth::run(args),
        EvalCommand::MeshDepth(args) => super::eval_mesh_depth::run(args),
        EvalCommand::Consistency(args) => super::eval_consistency::run(args),
        EvalCommand::DepthStability(args) => super::eval_depth_stability::run(args),
    }
}
