//! The command line: errors name the file and what was expected, with a failure exit code.

use super::kit::{edam, run, text};

#[test]
fn info_on_a_missing_folder_fails_clearly() {
    let out = run(edam().args(["info", "/nonexistent/edam-data"]));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/edam-data") && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn info_on_an_empty_folder_names_the_layouts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = run(edam().arg("info").arg(dir.path()));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("rgb.txt") && err.contains("image01"), "{err}");
}
