//! `edam info` (under construction).

/// Arguments of `edam info`.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {}

/// Runs the subcommand.
pub fn run(_args: InfoArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam info is not implemented yet")
}
