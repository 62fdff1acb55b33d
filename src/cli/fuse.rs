//! `edam fuse` (under construction).

/// Arguments of `edam fuse`.
#[derive(Debug, clap::Args)]
pub struct FuseArgs {}

/// Runs the subcommand.
pub fn run(_args: FuseArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam fuse is not implemented yet")
}
