//! Synthetic endoscopy with exact ground truth: `edam synth`.
//!
//! A scene is a finely tessellated [`TriangleMesh`](crate::geometry::TriangleMesh) (edges of
//! about 0.8 mm) built once from a [`SynthConfig`] and rendered every frame with the
//! [`render`](crate::render) rasteriser, so the depth images are exactly the depth of the mesh
//! and the ground-truth mesh is the rendered surface. Two scenes:
//!
//! - `tube`: a colon-like tube with a gently curving centreline, radius about 20 mm and
//!   haustral folds (sharp periodic ridges, 3.5 mm high, every 20 mm, varying with the angle),
//!   with the camera inside moving forward along the axis, slightly off-axis, with a slow
//!   yaw / pitch wobble;
//! - `surface`: a tissue height field (smooth bumps of a few mm on a slightly concave wall)
//!   seen from 6 to 10 cm with slow motion, like the abdominal wall of Hamlyn rectified01.
//!
//! Appearance breaks the easy assumptions as real endoscopy does: a procedural albedo with
//! blotches, fine grain and branching vessels; a point light at the camera with
//! inverse-square falloff, cosine term, vignetting and Blinn-Phong highlights (or constant
//! ambient light for easy tests); Gaussian sensor noise; optional breathing deformation; an
//! optional rectification-like black border. Camera motion is a sum of slow sinusoids with
//! seed-random phases plus a 5-10 Hz hand tremor. Everything random comes from the seed
//! through an own [SplitMix64](rng) so the output never changes with crate versions.
//!
//! The world frame is the first camera's frame (`world_from_camera(0)` is the identity), the
//! convention the tracker uses, so trajectories compare without alignment.
//!
//! ```
//! use edam::synth::{SceneKind, SynthBuffers, SynthConfig, SynthScene};
//! let config = SynthConfig { scene: SceneKind::Surface, frames: 2, width: 64, height: 48, ..Default::default() };
//! let scene = SynthScene::new(&config).unwrap();
//! let mut buffers = SynthBuffers::default();
//! let frame = scene.render(1, &mut buffers).unwrap();
//! assert_eq!(frame.depth_m.size(), (64, 48));
//! ```

mod config;
mod geometry;
pub mod rng;
mod scene;
mod texture;

#[cfg(test)]
mod tests;

pub use config::{LightMode, SceneKind, SurfaceParams, SynthConfig, TubeParams};
pub use scene::{SynthBuffers, SynthFrame, SynthScene};
pub use texture::AlbedoTexture;

use thiserror::Error;

use crate::render::RenderError;

/// Errors of the synthetic generator.
#[derive(Debug, Error, PartialEq)]
pub enum SynthError {
    /// A config field is out of range.
    #[error("invalid synth config: {field} = {value}, expected {expected}")]
    InvalidConfig {
        /// The field (dotted path for nested ones).
        field: &'static str,
        /// Its value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
    /// The camera could not be built from the config.
    #[error("invalid camera: {reason}")]
    Camera {
        /// Why.
        reason: String,
    },
    /// A frame index past the end of the sequence.
    #[error("frame {index} requested, the sequence has {frames} frames")]
    FrameOutOfRange {
        /// Requested index.
        index: usize,
        /// Number of frames.
        frames: usize,
    },
    /// The seen-triangle flags do not match the mesh.
    #[error("seen flags: expected one per triangle ({expected}), got {got}")]
    SeenLength {
        /// Triangles in the scene mesh.
        expected: usize,
        /// Flags given.
        got: usize,
    },
    /// Rasterisation failed.
    #[error(transparent)]
    Render(#[from] RenderError),
}
