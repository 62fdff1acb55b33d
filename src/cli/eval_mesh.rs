//! `edam eval mesh` (under construction).

/// Arguments of `edam eval mesh`.
#[derive(Debug, clap::Args)]
pub struct EvalMeshArgs {}

/// Runs the subcommand.
pub fn run(_args: EvalMeshArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam eval mesh is not implemented yet")
}
