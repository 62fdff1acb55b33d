//! Subcommands of the `edam` binary: argument parsing and glue around the library.

pub mod bench;
pub mod bench_security;
pub mod demo;
pub mod depth;
pub mod eval;
pub mod eval_consistency;
pub mod eval_depth;
pub mod eval_depth_stability;
pub mod eval_mesh;
pub mod eval_mesh_depth;
pub mod eval_traj;
pub mod fuse;
pub mod info;
pub mod pipeline;
pub mod render;
pub mod ros;
pub mod security;
pub mod slow_cpu;
pub mod synth;
pub mod track;
pub mod track_live;

use indicatif::{ProgressBar, ProgressStyle};

/// Installs the `tracing` subscriber once, writing to stderr.
pub fn init_logging(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// A progress bar for `len` items on stderr, hidden when stderr is not a terminal.
pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    let style = ProgressStyle::with_template(
        "{msg:>10} [{elapsed_precise}] {bar:40} {pos}/{len} ({per_sec}, eta {eta})",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_message(what.to_string());
    bar
}
