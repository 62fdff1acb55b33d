//! Depth: the [`DepthEstimator`] trait, the Endo-Depth post-processing
//! ([`post`], pure), its ONNX Runtime backend ([`onnx`]) and semi-global stereo matching
//! ([`stereo`], pure) for rectified stereo endoscopes.
//!
//! Endo-Depth is Monodepth2 (a ResNet18 U-Net) trained self-supervised on endoscopy. The
//! network maps an RGB image in `[0, 1]` (normalisation is inside the network) to a sigmoid
//! disparity; [`post`] turns that into metric depth exactly as the original `test_simple` does
//! (see `../shared/docs/original-implementation.md` section 1).

pub mod multiview;
pub mod onnx;
pub mod post;
pub mod refine;
pub mod stereo;
pub mod transfer;

use crate::image::{DepthImage, ImageError, Rgb8Image};
use std::path::PathBuf;
use thiserror::Error;

/// Errors from depth estimation.
#[derive(Debug, Error)]
pub enum DepthError {
    /// No ONNX Runtime shared library could be found.
    #[error(
        "ONNX Runtime library not found (looked at: {looked_at}); run tools/setup.sh, or set ORT_DYLIB_PATH to libonnxruntime.so (PyPI package onnxruntime=={pinned}, onnxruntime/capi/)"
    )]
    LibraryNotFound {
        /// The places that were tried.
        looked_at: String,
        /// The version the project pins.
        pinned: &'static str,
    },
    /// The library exists but could not be loaded or is too old.
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    LibraryLoad {
        /// The library file.
        path: PathBuf,
        /// The loader's message.
        message: String,
    },
    /// The model file is missing.
    #[error("{path}: model file not found")]
    ModelMissing {
        /// The model path.
        path: PathBuf,
    },
    /// The model could not be loaded or run.
    #[error("{path}: {message}")]
    Model {
        /// The model path.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The model's inputs or outputs are not those of a depth network.
    #[error("{path}: {what}: expected {expected}, got {got}")]
    ModelShape {
        /// The model path.
        path: PathBuf,
        /// Which tensor.
        what: &'static str,
        /// What was expected.
        expected: String,
        /// What the model declares.
        got: String,
    },
    /// A parameter is out of range.
    #[error("invalid depth parameter {name} = {value}: {expected}")]
    Parameter {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// A buffer has the wrong size.
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// A monocular depth estimator: a colour frame in, metric depth (metres, NaN invalid) out.
pub trait DepthEstimator {
    /// The network's input size, `(width, height)`.
    fn input_size(&self) -> (u32, u32);

    /// Estimates depth for `color` into `depth_m`, which must have the frame's size. Pixels
    /// where `invalid` is `true` (e.g. the black border) become NaN.
    fn estimate(
        &mut self,
        color: &Rgb8Image,
        invalid: Option<&crate::image::Mask>,
        depth_m: &mut DepthImage,
    ) -> Result<(), DepthError>;
}
