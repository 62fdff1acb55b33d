//! `edam eval traj` (under construction).

/// Arguments of `edam eval traj`.
#[derive(Debug, clap::Args)]
pub struct EvalTrajArgs {}

/// Runs the subcommand.
pub fn run(_args: EvalTrajArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam eval traj is not implemented yet")
}
