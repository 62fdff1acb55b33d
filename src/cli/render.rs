//! `edam render` (under construction).

/// Arguments of `edam render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {}

/// Runs the subcommand.
pub fn run(_args: RenderArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam render is not implemented yet")
}
