//! Headless rendering of triangle meshes: a software rasteriser with exact depth
//! ([`raster`]) and the overview picture of a mesh and a camera path ([`view`]) that
//! `edam render` writes.
//!
//! The rasteriser is what [`crate::synth`] renders its scenes with, so the synthetic depth is
//! exactly the depth of the ground-truth mesh. It is pure computation: the caller owns the
//! output buffers and passes the camera and pose in.

pub mod raster;
pub mod view;

pub use raster::{
    BAND_ROWS, CullMode, NO_TRIANGLE, RasterOptions, RasterOutput, RasterStats, Rasterizer,
    RenderError, TriangleClusters,
};
pub use view::{ViewCamera, ViewOptions, render_overview, view_camera};
