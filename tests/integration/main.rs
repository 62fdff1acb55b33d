//! edam's integration tests, one binary (as ripgrep's `tests/tests.rs`): each module is a
//! chapter, `kit` is the shared test kit.

mod kit;

mod bag;
mod cli;
mod compressed;
mod datasets;
mod depth;
mod fuzz_corpus;
mod interop;
mod layering;
mod msgs;
mod ros;
mod security;
mod stereo;
mod two_hosts;
mod viewers;
