//! `edam track` (under construction).

/// Arguments of `edam track`.
#[derive(Debug, clap::Args)]
pub struct TrackArgs {}

/// Runs the subcommand.
pub fn run(_args: TrackArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam track is not implemented yet")
}
