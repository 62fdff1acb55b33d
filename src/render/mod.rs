//! Headless rendering of triangle meshes: a software rasteriser with exact depth
//! ([`raster`]), the overview picture of a mesh and a camera path ([`view`]) that
//! `edam render` writes, and the demo's four panels ([`composite`]).
//!
//! The rasteriser is what [`crate::synth`] renders its scenes with, so the synthetic depth is
//! exactly the depth of the ground-truth mesh. It is pure computation: the caller owns the
//! output buffers and passes the camera and pose in.

pub mod composite;
pub mod raster;
pub mod view;

pub use composite::{CompositeInputs, render_composite};
pub use raster::{
    BAND_ROWS, CullMode, NO_TRIANGLE, RasterOptions, RasterOutput, RasterStats, Rasterizer,
    RenderError, TriangleClusters,
};
pub use view::{ViewCamera, ViewOptions, render_overview, render_view, view_camera};
