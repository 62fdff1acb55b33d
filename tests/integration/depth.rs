//! Depth inference through ONNX Runtime, checked end to end with a tiny model whose output is
//! a known function of its input (`tests/data/tiny_disp.onnx`, made by
//! `tools/make_test_models.py`: disparity = mean of the three channels).

use super::kit::{edam, repo_root, run, text};
use edam::depth::onnx::{OnnxConfig, OnnxDepthEstimator, find_library};
use edam::depth::{DepthError, DepthEstimator};
use edam::image::{BlackBorderParams, Image, black_border_mask};
use std::path::PathBuf;

fn model(name: &str) -> PathBuf {
    repo_root().join("tests/data").join(name)
}

/// Skips with a printed reason, except under CI, where what is missing must be there
/// (tools/setup.sh installs it): there the test fails with `what` and the reason.
fn skip_unless_ci(what: &str, reason: &dyn std::fmt::Display) {
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must have {what}: {reason}"
    );
    eprintln!("SKIPPED: {reason}");
}

/// Whether the runtime library is there (see [`skip_unless_ci`]).
fn runtime_available() -> bool {
    match find_library() {
        Ok(_) => true,
        Err(e) => {
            skip_unless_ci("ONNX Runtime", &e);
            false
        }
    }
}

#[test]
fn whole_chain_matches_the_closed_form() {
    if !runtime_available() {
        return;
    }
    let mut net = OnnxDepthEstimator::open(&model("tiny_disp.onnx"), &OnnxConfig::default())
        .expect("tiny model loads");
    assert_eq!(net.input_size(), (48, 32));
    // The model's metadata sets 0.05 m per unit.
    assert_eq!(net.post_params().metres_per_unit, 0.05);
    let (w, h) = (96u32, 64u32);
    let mut color = Image::new(w, h, [200u8, 100, 60]);
    for y in 0..h {
        for x in 0..8 {
            color.set(x, y, [0, 0, 0]);
        }
    }
    let mut mask = Image::new(1, 1, false);
    black_border_mask(
        &color,
        &BlackBorderParams {
            max_level: 12,
            dilate_px: 0,
        },
        &mut mask,
    );
    let mut depth = Image::new(w, h, 0.0f32);
    net.estimate(&color, Some(&mask), &mut depth).expect("runs");
    let disp = (200.0 + 100.0 + 60.0) / 3.0 / 255.0;
    let expected = net.post_params().depth_m(disp);
    for y in 0..h {
        for x in 0..w {
            let d = depth.get(x, y);
            if x < 8 {
                assert!(d.is_nan(), "border pixel ({x}, {y}) must be NaN, got {d}");
            } else if x >= 12 {
                // Away from the border the resize never mixes in black pixels: exact up to
                // float rounding in resize, mean and conversion.
                assert!(
                    (d - expected).abs() < 1e-5 * expected,
                    "({x}, {y}): {d} vs {expected}"
                );
            }
        }
    }
    // A horizontal ramp: both resizes are linear maps in the interior, so the chain gives the
    // ramp's own disparity there (to within the 8-bit quantisation of the input, 1/255/2).
    let ramp = Image::from_vec(
        w,
        h,
        (0..w * h)
            .map(|i| {
                let v = (40 + 2 * (i % w)) as u8;
                [v, v, v]
            })
            .collect(),
    )
    .expect("valid");
    net.estimate(&ramp, None, &mut depth).expect("runs");
    let p = *net.post_params();
    for x in 4..w - 4 {
        let disp = (40.0 + 2.0 * x as f32) / 255.0;
        let d = depth.get(x, 30);
        let (lo, hi) = (p.depth_m(disp + 0.01), p.depth_m(disp - 0.01));
        assert!(d >= lo && d <= hi, "x {x}: {d} not in [{lo}, {hi}]");
    }
    // A depth buffer of the wrong size is refused, not written past.
    let mut wrong = Image::new(10, 10, 0.0f32);
    assert!(matches!(
        net.estimate(&color, None, &mut wrong),
        Err(DepthError::Image(_))
    ));
}

#[test]
fn bad_models_are_refused_with_the_reason() {
    if !runtime_available() {
        return;
    }
    let err = OnnxDepthEstimator::open(&model("wrong_input.onnx"), &OnnxConfig::default())
        .expect_err("one-channel input refused");
    let msg = err.to_string();
    assert!(
        msg.contains("wrong_input.onnx") && msg.contains("[1, 3, H, W]"),
        "{msg}"
    );

    let err = OnnxDepthEstimator::open(&model("does_not_exist.onnx"), &OnnxConfig::default())
        .expect_err("missing refused");
    assert!(matches!(err, DepthError::ModelMissing { .. }), "{err}");

    let dir = tempfile::tempdir().expect("tempdir");
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf").expect("write");
    let err = OnnxDepthEstimator::open(&junk, &OnnxConfig::default()).expect_err("junk refused");
    assert!(
        err.to_string().contains("junk.onnx")
            && err.to_string().contains("not a loadable ONNX model"),
        "{err}"
    );
    let err = OnnxDepthEstimator::open(
        &model("tiny_disp.onnx"),
        &OnnxConfig {
            intra_threads: 0,
            ..Default::default()
        },
    )
    .expect_err("zero threads refused");
    assert!(err.to_string().contains("intra_threads"), "{err}");
}

#[test]
fn a_library_that_cannot_load_is_named() {
    // Each case runs in its own process: the runtime is loaded once per process.
    let dir = tempfile::tempdir().expect("tempdir");
    let not_a_library = dir.path().join("libonnxruntime.so");
    std::fs::write(&not_a_library, b"not an ELF file").expect("write");
    let data = dir.path().join("data");
    for (lib, expect) in [
        (dir.path().join("missing/libonnxruntime.so"), "not found"),
        (not_a_library.clone(), "cannot load ONNX Runtime"),
    ] {
        let out = run(edam()
            .env("ORT_DYLIB_PATH", &lib)
            .args(["depth", "--model"])
            .arg(model("tiny_disp.onnx"))
            .arg("--dataset")
            .arg(repo_root().join("tests/data/tiny_dataset"))
            .arg("--out")
            .arg(&data));
        assert_eq!(out.status.code(), Some(1), "{}", text(&out));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&*lib.to_string_lossy()) && err.contains(expect),
            "{err}"
        );
    }
}

/// Builds a shared library from C source with the system compiler, or `None` when there is
/// none (see [`skip_unless_ci`]).
fn build_c_library(dir: &std::path::Path, name: &str, source: &str) -> Option<PathBuf> {
    let src = dir.join(format!("{name}.c"));
    let lib = dir.join(format!("{name}.so"));
    std::fs::write(&src, source).expect("write C source");
    match std::process::Command::new("cc")
        .args(["-shared", "-fPIC", "-o"])
        .arg(&lib)
        .arg(&src)
        .status()
    {
        Ok(s) if s.success() => Some(lib),
        other => {
            skip_unless_ci(
                "a C compiler",
                &format!("cannot build a test library with cc: {other:?}"),
            );
            None
        }
    }
}

#[test]
fn a_library_of_the_wrong_api_is_refused_by_name() {
    // Two impostors of libonnxruntime.so: one from an ONNX Runtime too old for the API edam
    // is built against (its OrtGetApiBase reports 1.10.0, and GetApi returns NULL for newer
    // versions, as a real old library does), and one that is a shared library but not ONNX
    // Runtime at all. Each must give an error naming the file and what was expected, never a
    // panic deep in the bindings.
    let dir = tempfile::tempdir().expect("tempdir");
    let old = build_c_library(
        dir.path(),
        "libonnxruntime_old",
        r#"#include <stddef.h>
typedef struct {
    const void *(*GetApi)(unsigned version);
    const char *(*GetVersionString)(void);
} OrtApiBase;
static const void *get_api(unsigned version) { (void)version; return NULL; }
static const char *version_string(void) { return "1.10.0"; }
static const OrtApiBase base = { get_api, version_string };
const OrtApiBase *OrtGetApiBase(void) { return &base; }
"#,
    );
    let foreign = build_c_library(
        dir.path(),
        "libnot_onnxruntime",
        "int some_other_function(void) { return 42; }\n",
    );
    let (Some(old), Some(foreign)) = (old, foreign) else {
        return;
    };
    let data = dir.path().join("data");
    for (lib, expect) in [
        (old, "expected version >= '1."),
        (foreign, "does not export `OrtGetApiBase`"),
    ] {
        let out = run(edam()
            .env("ORT_DYLIB_PATH", &lib)
            .args(["depth", "--model"])
            .arg(model("tiny_disp.onnx"))
            .arg("--dataset")
            .arg(repo_root().join("tests/data/tiny_dataset"))
            .arg("--out")
            .arg(&data));
        assert_eq!(out.status.code(), Some(1), "{}", text(&out));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&*lib.to_string_lossy())
                && err.contains(expect)
                && !err.contains("panicked"),
            "{lib:?}: {err}"
        );
    }
}

#[test]
fn depth_then_eval_on_a_dataset() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("pred");
    let out = run(edam()
        .args(["depth", "--model"])
        .arg(model("tiny_disp.onnx"))
        .arg("--dataset")
        .arg(repo_root().join("tests/data/tiny_dataset"))
        .arg("--out")
        .arg(&out_dir)
        .args(["--format", "png-mm"]));
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(std::fs::read_dir(&out_dir).expect("out").count(), 3);
    let out = run(edam()
        .args(["eval", "depth", "--json", "--scaling", "median", "--pred"])
        .arg(&out_dir)
        .arg("--gt")
        .arg(repo_root().join("tests/data/tiny_dataset")));
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["images"], 3);
    // The tiny dataset's depth is constant and so is the tiny model's output on its
    // constant frames: after median scaling the error is zero.
    assert!(v["mean"]["abs_rel"].as_f64().expect("number") < 1e-3, "{v}");
}
