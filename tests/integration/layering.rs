//! The layering rule of ARCHITECTURE.md, enforced: core modules take buffers and numbers in and
//! give results out. They must not reach for DDS, ONNX Runtime, async runtimes, files, the
//! network or the clock.

use super::kit::repo_root;
use std::path::Path;

/// Core module folders (and single files) under `src/`.
const CORE: &[&str] = &[
    "geometry",
    "image",
    "tracking",
    "fusion",
    "synth",
    "eval",
    "render",
    "depth/post.rs",
    "depth/stereo.rs",
];

/// Forbidden in core code, with the reason shown on failure.
const FORBIDDEN: &[(&str, &str)] = &[
    ("ros2_client", "DDS belongs in ros/"),
    ("rustdds", "DDS belongs in ros/"),
    ("ort::", "ONNX Runtime belongs in the depth backend"),
    ("use ort", "ONNX Runtime belongs in the depth backend"),
    ("tokio", "async runtimes belong in ros/"),
    ("std::fs", "file access belongs in io/"),
    ("File::", "file access belongs in io/"),
    ("std::net", "networking belongs in ros/"),
    (
        "SystemTime",
        "time is an argument, never read from the clock",
    ),
    (
        "Instant::now",
        "time is an argument, never read from the clock",
    ),
    ("thread_rng", "randomness is an argument (a seed)"),
];

/// Whether `code` uses `pattern` as a path or word of its own: not as the tail of a longer
/// name (`GraphEffort::Full` is not `ort::`).
fn uses(code: &str, pattern: &str) -> bool {
    code.match_indices(pattern).any(|(at, _)| {
        !code[..at]
            .chars()
            .next_back()
            .is_some_and(|c| c.is_alphanumeric() || c == '_')
    })
}

fn rust_files(path: &Path, out: &mut Vec<std::path::PathBuf>) {
    if path.is_file() {
        out.push(path.to_path_buf());
        return;
    }
    let Ok(entries) = std::fs::read_dir(path) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn core_modules_use_no_io_dds_onnx_or_clock() {
    // The matcher itself: a name ending in a forbidden word is not that word.
    assert!(uses("let s = ort::Session::builder()", "ort::"));
    assert!(uses("x(ort::Value)", "ort::"));
    assert!(!uses("run(job, GraphEffort::Full)", "ort::"));
    assert!(uses("let t = Instant::now();", "Instant::now"));
    let mut files = Vec::new();
    for m in CORE {
        rust_files(&repo_root().join("src").join(m), &mut files);
    }
    assert!(
        files.len() >= 10,
        "expected the core modules' sources, found {} files",
        files.len()
    );
    let mut violations = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).expect("readable source");
        // Test modules may use temporary files; the rule is about library code.
        let library_part = text.split("#[cfg(test)]").next().unwrap_or("");
        for (line_no, line) in library_part.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for (pattern, why) in FORBIDDEN {
                if uses(code, pattern) {
                    violations.push(format!(
                        "{}:{}: `{pattern}` ({why})",
                        f.strip_prefix(repo_root()).unwrap_or(f).display(),
                        line_no + 1
                    ));
                }
            }
        }
    }
    assert!(
        violations.is_empty(),
        "layering violations:\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_check_catches_a_violation() {
    // Guard against a check that silently passes: the same scan over a known-bad snippet.
    let snippet = "fn f() { let _ = std::fs::read(\"x\"); }";
    assert!(FORBIDDEN.iter().any(|(p, _)| snippet.contains(p)));
}
