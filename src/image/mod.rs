//! Image buffers and the image operations the tracker, fusion and depth stages share.
//!
//! Conventions: row-major storage, `(x, y)` = (column, row), pixel centres at integer
//! coordinates. Grey images are `f32` on the 0-255 scale (as the original EDaM tracker keeps
//! them); depth images are `f32` metres with NaN for "no depth". Functions that run per frame
//! write into caller-owned buffers and check their sizes, so the hot loops never allocate.

mod border;
mod buffer;
mod convert;
mod gradient;
mod pyramid;
mod sample;

pub use border::{BlackBorderParams, add_specular_mask, black_border_mask};
pub use buffer::{DepthImage, GreyImage, Image, ImageError, Mask, Rgb8Image};
pub use convert::{grey_from_rgb, linear_taps, resize_bilinear_rgb};
pub use gradient::{gradient_x, gradient_y, gradients};
pub use pyramid::{pyr_down, pyr_down_depth, pyr_down_size};
pub use sample::{sample_bilinear, sample_bilinear_in};
