//! Photometric keyframe tracker (EDaM, Recasens et al., RA-L 2021, section V).
//!
//! Every frame is aligned to the current keyframe by minimising the photometric error
//!
//! ```text
//! E(T, a, b) = sum_p rho( I_cur(pi(T X_kf(p))) - (exp(a) I_kf(p) + b) )
//! ```
//!
//! over `T = current_from_keyframe` in SE(3) (left perturbation `T <- exp(delta) T`, tangent
//! `[omega; upsilon]`, see [`crate::geometry::lie`]) and, optionally, the affine brightness
//! `(a, b)` of DSO (Engel et al., PAMI 2018), which models the light that moves with the
//! endoscope. `X_kf(p)` is the keyframe pixel back-projected with its (pseudo-)depth; `rho`
//! is a robust loss ([`RobustLoss`]). An optional depth residual (Kerl et al., IROS 2013 /
//! dense RGB-D) joins when the current frame has depth.
//!
//! The module has the three layers of Open3D's odometry:
//! 1. [`pyramid`]: the current frame's image pyramid and the keyframe's selected points;
//! 2. [`step`]: one Gauss-Newton linearisation as a pure function returning the normal
//!    equations and statistics, with the residual terms behind the [`ResidualTerm`] trait;
//! 3. [`tracker`]: the coarse-to-fine driver (rotation-only stage at the coarsest level, then
//!    SE(3) per level, Levenberg-Marquardt or the original stop-at-first-increase), the
//!    keyframe policy and the per-frame status, with loss recovery by re-anchoring.
//!
//! [`TrackerConfig::original`] reproduces the published Python tracker; the `Default` is the
//! faster and more robust configuration.

pub mod config;
pub mod graph;
pub mod place;
pub mod pyramid;
pub mod step;
pub mod tracker;

pub use config::{
    GraphSettings, KeyframePolicy, LevelSettings, RobustLoss, StatusThresholds, StepControl,
    StoreEviction, TrackerConfig,
};
pub use graph::{
    GraphCorrection, GraphEffort, GraphJob, GraphOptimiser, GraphTotals, GraphUpdate, KeyframePose,
};
pub use pyramid::{FramePyramid, KeyPoint, Keyframe};
pub use step::{
    AffineBrightness, DepthTerm, Dofs, NormalEquations, PhotometricTerm, ResidualTerm, StepInputs,
    TermResidual, linearise,
};
pub use tracker::{
    FrameInput, LateRefinement, PreparedKeyframe, TrackResult, TrackedFrame, Tracker,
    TrackingStatus,
};

use thiserror::Error;

/// Errors of the tracker: inputs that cannot be tracked at all. Tracking failure is not an
/// error but a [`TrackingStatus`].
#[derive(Debug, Error, PartialEq)]
pub enum TrackingError {
    /// An image does not have the camera's size.
    #[error(
        "{what}: expected {expected_width}x{expected_height} (the camera's size), got {got_width}x{got_height}"
    )]
    SizeMismatch {
        /// Which input.
        what: &'static str,
        /// Expected width.
        expected_width: u32,
        /// Expected height.
        expected_height: u32,
        /// Actual width.
        got_width: u32,
        /// Actual height.
        got_height: u32,
    },
    /// The camera is unusable (non-positive or non-finite intrinsics, or smaller than 8x8).
    #[error(
        "camera {width}x{height} is unusable: expected finite positive focal lengths and at least 8x8 pixels"
    )]
    InvalidCamera {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A configuration value is out of range.
    #[error("tracker config: {field} must be {expected}")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// The valid range.
        expected: &'static str,
    },
    /// A keyframe was requested from a frame without depth.
    #[error("frame {frame_index} has no depth, so it cannot be a keyframe")]
    KeyframeWithoutDepth {
        /// Frame index.
        frame_index: usize,
    },
    /// An image operation failed (a size mismatch inside the pyramid).
    #[error(transparent)]
    Image(#[from] crate::image::ImageError),
}

pub mod testkit;

#[cfg(test)]
mod tests;
