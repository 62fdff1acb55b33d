//! # edam
//!
//! Endo-Depth-and-Motion (Recasens et al., RA-L 2021) in Rust: a monocular endoscope video in,
//! a camera trajectory and a dense 3D map of the body cavity out.
//!
//! The library is layered (see `ARCHITECTURE.md`): the core modules [`geometry`], [`image`],
//! [`synth`], [`render`] (and, as they land, tracking, fusion, depth post-processing and evaluation) are
//! pure computation, with no file, network or clock access, so they can be tested,
//! benchmarked and reused offline. [`io`] reads and writes datasets, trajectories and meshes.

pub mod depth;
pub mod eval;
pub mod fusion;
pub mod fuzzing;
pub mod geometry;
pub mod image;
pub mod io;
pub mod msgs;
pub mod render;
pub mod ros;
pub mod synth;
pub mod tracking;
