//! `edam demo` (under construction).

/// Arguments of `edam demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {}

/// Runs the subcommand.
pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!("edam demo is not implemented yet")
}
