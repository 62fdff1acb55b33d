//! 8-bit colour images (PNG, JPEG) and 16-bit depth PNGs.

use std::path::Path;

use image::{DynamicImage, ImageBuffer, ImageReader, Luma, Rgb};

use super::{IoError, os_error};
use crate::image::{DepthImage, Image, Rgb8Image};

/// Reads and decodes an image file (through [`decode`], the code the `image` fuzz target runs).
fn open(path: &Path) -> Result<DynamicImage, IoError> {
    let bytes =
        std::fs::read(path).map_err(|source| os_error(path, "cannot open image", source))?;
    decode(&bytes, path)
}

/// Decodes image bytes: the content decides the format, the extension of `path` is the
/// fallback (as `ImageReader::open` then `with_guessed_format` do). The codec's default
/// limits (512 MiB per allocation) bound what a header's width and height can make it
/// allocate.
fn decode(bytes: &[u8], path: &Path) -> Result<DynamicImage, IoError> {
    let mut reader = ImageReader::new(std::io::Cursor::new(bytes));
    if let Ok(format) = image::ImageFormat::from_path(path) {
        reader.set_format(format);
    }
    let reader = reader
        .with_guessed_format()
        .map_err(|source| os_error(path, "cannot read image", source))?;
    reader.decode().map_err(|source| IoError::Image {
        path: path.to_path_buf(),
        source,
    })
}

fn color_name(img: &DynamicImage) -> String {
    format!("{:?}", img.color())
}

/// Reads an 8-bit colour image (PNG or JPEG). Grey images are expanded to RGB and an alpha
/// channel is dropped; 16-bit colour is refused (the pipeline works on 8-bit video).
pub fn read_rgb(path: &Path) -> Result<Rgb8Image, IoError> {
    rgb_from_dynamic(open(path)?, path)
}

/// [`read_rgb`] on the bytes of an image file; `path` names the source in errors.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<Rgb8Image, IoError> {
    rgb_from_dynamic(decode(bytes, path)?, path)
}

fn rgb_from_dynamic(img: DynamicImage, path: &Path) -> Result<Rgb8Image, IoError> {
    let rgb = match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        DynamicImage::ImageRgba8(_)
        | DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_) => img.to_rgb8(),
        other => {
            return Err(IoError::PixelFormat {
                path: path.to_path_buf(),
                expected: "an 8-bit RGB, RGBA or grey image",
                got: color_name(&other),
            });
        }
    };
    let (w, h) = rgb.dimensions();
    let data = rgb
        .into_raw()
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    Image::from_vec(w, h, data).map_err(|e| IoError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes an 8-bit RGB PNG.
pub fn write_rgb_png(path: &Path, img: &Rgb8Image) -> Result<(), IoError> {
    let raw: Vec<u8> = img.data().iter().flatten().copied().collect();
    let buf: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(img.width(), img.height(), raw)
        .ok_or_else(|| IoError::Format {
            path: path.to_path_buf(),
            message: "pixel buffer does not match the image size".into(),
        })?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| IoError::Image {
            path: path.to_path_buf(),
            source,
        })
}

/// Reads a single-channel 16-bit depth PNG holding `units_per_m` units per metre (1000 for
/// millimetres, 5000 for TUM RGB-D). Zero means "no depth" and becomes NaN.
pub fn read_depth_png(path: &Path, units_per_m: f64) -> Result<DepthImage, IoError> {
    depth_from_dynamic(open(path)?, path, units_per_m)
}

/// [`read_depth_png`] on the bytes of a PNG file; `path` names the source in errors.
pub fn decode_depth_png(
    bytes: &[u8],
    path: &Path,
    units_per_m: f64,
) -> Result<DepthImage, IoError> {
    depth_from_dynamic(decode(bytes, path)?, path, units_per_m)
}

fn depth_from_dynamic(
    img: DynamicImage,
    path: &Path,
    units_per_m: f64,
) -> Result<DepthImage, IoError> {
    let DynamicImage::ImageLuma16(buf) = img else {
        return Err(IoError::PixelFormat {
            path: path.to_path_buf(),
            expected: "a single-channel 16-bit depth PNG",
            got: color_name(&img),
        });
    };
    let (w, h) = buf.dimensions();
    let scale = (1.0 / units_per_m) as f32;
    let data = buf
        .into_raw()
        .into_iter()
        .map(|v| if v == 0 { f32::NAN } else { v as f32 * scale })
        .collect();
    Image::from_vec(w, h, data).map_err(|e| IoError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes depth in metres as a 16-bit PNG of `units_per_m` units per metre, rounding to the
/// nearest unit. NaN, non-positive and out-of-range depths (beyond `65535 / units_per_m`) are
/// written as 0 ("no depth") rather than clipped, so no wrong depth is ever stored.
pub fn write_depth_png(path: &Path, depth_m: &DepthImage, units_per_m: f64) -> Result<(), IoError> {
    let raw: Vec<u16> = depth_m
        .data()
        .iter()
        .map(|&d| {
            let v = (d as f64 * units_per_m).round();
            if v.is_finite() && v >= 1.0 && v <= u16::MAX as f64 {
                v as u16
            } else {
                0
            }
        })
        .collect();
    let buf: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(depth_m.width(), depth_m.height(), raw).ok_or_else(|| {
            IoError::Format {
                path: path.to_path_buf(),
                message: "depth buffer does not match the image size".into(),
            }
        })?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| IoError::Image {
            path: path.to_path_buf(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_and_depth_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let rgb = Image::from_vec(2, 1, vec![[1, 2, 3], [250, 128, 0]]).expect("valid");
        let p = dir.path().join("c.png");
        write_rgb_png(&p, &rgb).expect("write");
        assert_eq!(read_rgb(&p).expect("read"), rgb);

        let depth = Image::from_vec(4, 1, vec![0.0831, f32::NAN, 70.0, 0.0]).expect("valid");
        let d = dir.path().join("d.png");
        write_depth_png(&d, &depth, 1000.0).expect("write");
        let back = read_depth_png(&d, 1000.0).expect("read");
        assert!((back.get(0, 0) - 0.083).abs() < 1e-6);
        // NaN, out of range (70 m > 65.535 m) and zero are all "no depth".
        assert!(back.get(1, 0).is_nan() && back.get(2, 0).is_nan() && back.get(3, 0).is_nan());
    }

    #[test]
    fn wrong_types_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let rgb = Image::new(2, 2, [9u8, 9, 9]);
        let p = dir.path().join("colour.png");
        write_rgb_png(&p, &rgb).expect("write");
        let err = read_depth_png(&p, 1000.0).unwrap_err().to_string();
        assert!(
            err.contains("colour.png") && err.contains("16-bit"),
            "{err}"
        );

        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not a png at all").expect("write");
        let err = read_rgb(&junk).unwrap_err().to_string();
        assert!(err.contains("junk.png"), "{err}");

        let missing = dir.path().join("nope.png");
        let err = read_rgb(&missing).unwrap_err();
        assert!(matches!(err, IoError::Missing { .. }), "{err}");
    }
}
