//! `edam synth` (under construction).

/// Arguments of `edam synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {}

/// Runs the subcommand.
pub fn run(_args: SynthArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam synth is not implemented yet")
}
