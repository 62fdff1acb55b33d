//! Shared helpers: paths to the binary and to optional real data, and running commands.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `edam` binary built for this test run.
pub fn edam() -> Command {
    Command::new(env!("CARGO_BIN_EXE_edam"))
}

/// Runs a command, returning its output.
pub fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("the edam binary runs")
}

/// stdout and stderr of an output, for assertion messages.
pub fn text(out: &Output) -> String {
    format!(
        "status {:?}\n--- stdout\n{}\n--- stderr\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The repository root.
pub fn repo_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The Hamlyn rectified01 folder: `EDAM_HAMLYN_DIR`, else `../shared/data/hamlyn/rectified01`
/// beside the repository. `None` (and a printed reason) when it is absent, so tests that need
/// real data skip instead of failing on machines without it.
pub fn hamlyn_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("EDAM_HAMLYN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("../shared/data/hamlyn/rectified01"));
    if dir.join("image01").is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: Hamlyn data not found at {} (set EDAM_HAMLYN_DIR)",
            dir.display()
        );
        None
    }
}
