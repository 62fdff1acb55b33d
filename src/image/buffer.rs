//! The owned image buffer type and its errors.

use thiserror::Error;

/// Errors from image operations.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ImageError {
    /// An input or output buffer has the wrong size.
    #[error("{what}: expected {expected_width}x{expected_height}, got {got_width}x{got_height}")]
    SizeMismatch {
        /// Which buffer.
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
    /// The pixel vector does not hold `width * height` pixels.
    #[error("pixel data holds {got} pixels, expected {expected} ({width}x{height})")]
    DataLength {
        /// `width * height`.
        expected: usize,
        /// Actual number of pixels.
        got: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A zero-sized image where pixels are needed.
    #[error("image is empty ({width}x{height})")]
    Empty {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
}

/// A row-major image of `T` pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    width: u32,
    height: u32,
    data: Vec<T>,
}

/// 8-bit RGB colour.
pub type Rgb8Image = Image<[u8; 3]>;
/// Grey levels as `f32` on the 0-255 scale.
pub type GreyImage = Image<f32>;
/// Z-depth in metres, `f32`, NaN where there is no depth.
pub type DepthImage = Image<f32>;
/// A per-pixel flag; what `true` means is named by the producer.
pub type Mask = Image<bool>;

impl<T: Copy> Image<T> {
    /// An image filled with `value`.
    pub fn new(width: u32, height: u32, value: T) -> Self {
        Self {
            width,
            height,
            data: vec![value; width as usize * height as usize],
        }
    }

    /// Wraps a row-major pixel vector, checking its length.
    pub fn from_vec(width: u32, height: u32, data: Vec<T>) -> Result<Self, ImageError> {
        let expected = width as usize * height as usize;
        if data.len() != expected {
            return Err(ImageError::DataLength {
                expected,
                got: data.len(),
                width,
                height,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    #[inline]
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    #[inline]
    pub fn height(&self) -> u32 {
        self.height
    }

    /// `(width, height)`.
    #[inline]
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Number of pixels.
    #[inline]
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the image has no pixels.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The pixels, row-major.
    #[inline]
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The pixels, row-major, mutable.
    #[inline]
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Consumes the image, returning its pixels.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// Pixel `(x, y)`. Panics outside the image (an indexing bug, not a data error).
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> T {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Sets pixel `(x, y)`.
    #[inline]
    pub fn set(&mut self, x: u32, y: u32, value: T) {
        let w = self.width as usize;
        self.data[y as usize * w + x as usize] = value;
    }

    /// Row `y`.
    #[inline]
    pub fn row(&self, y: u32) -> &[T] {
        let w = self.width as usize;
        &self.data[y as usize * w..(y as usize + 1) * w]
    }

    /// Row `y`, mutable.
    #[inline]
    pub fn row_mut(&mut self, y: u32) -> &mut [T] {
        let w = self.width as usize;
        &mut self.data[y as usize * w..(y as usize + 1) * w]
    }

    /// Makes the buffer `width x height` (reusing its allocation) and fills it with `value`.
    pub fn reset(&mut self, width: u32, height: u32, value: T) {
        self.width = width;
        self.height = height;
        self.data.clear();
        self.data.resize(width as usize * height as usize, value);
    }

    /// Errors unless the image is `width x height`; `what` names the buffer in the message.
    pub fn check_size(
        &self,
        what: &'static str,
        width: u32,
        height: u32,
    ) -> Result<(), ImageError> {
        if self.width != width || self.height != height {
            return Err(ImageError::SizeMismatch {
                what,
                expected_width: width,
                expected_height: height,
                got_width: self.width,
                got_height: self.height,
            });
        }
        Ok(())
    }

    /// A new image with `f` applied to every pixel.
    pub fn map<U: Copy>(&self, f: impl Fn(T) -> U) -> Image<U> {
        Image {
            width: self.width,
            height: self.height,
            data: self.data.iter().map(|&p| f(p)).collect(),
        }
    }
}

impl Image<f32> {
    /// Number of finite pixels (valid depth).
    pub fn count_finite(&self) -> usize {
        self.data.iter().filter(|v| v.is_finite()).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_vec_checks_length() {
        assert!(Image::from_vec(2, 2, vec![0u8; 4]).is_ok());
        let err = Image::from_vec(2, 2, vec![0u8; 3]).unwrap_err();
        assert!(err.to_string().contains("expected 4"), "{err}");
        let img = Image::new(3, 2, 1.0f32);
        assert!(img.check_size("grey", 3, 2).is_ok());
        assert!(
            img.check_size("grey", 2, 3)
                .unwrap_err()
                .to_string()
                .contains("grey")
        );
    }

    #[test]
    fn rows_and_pixels() {
        let mut img = Image::from_vec(3, 2, vec![0, 1, 2, 3, 4, 5]).expect("valid");
        assert_eq!(img.row(1), &[3, 4, 5]);
        img.set(2, 0, 9);
        assert_eq!(img.get(2, 0), 9);
        img.reset(1, 1, 7);
        assert_eq!(img.data(), &[7]);
    }
}
