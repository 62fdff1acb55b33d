//! `sensor_msgs/CompressedImage` as `image_transport`'s `compressed` transport writes it:
//! the format strings, decoding (JPEG and PNG) to the [`Rgb8Image`] the raw path gives, and
//! encoding (for `edam replay --compressed` and `edam record --compress-images`).
//!
//! The one place edam decodes compressed images: the depth and tracker nodes both go through
//! [`rgb_from_compressed`] (via `ros::image_input`). Bytes come from other processes, so every
//! failure is a [`MsgError`] naming the topic, and the decoder's size limits bound what a
//! header can make it allocate.

use std::io::Cursor;

use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ExtendedColorType, ImageEncoder, ImageFormat, ImageReader, Limits};

use super::convert::MsgError;
use super::{CompressedImage, Header};
use crate::image::{Image as CoreImage, Rgb8Image};

/// The codecs of the `compressed` transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Codec {
    /// JPEG (lossy; `compressed_image_transport`'s default).
    Jpeg,
    /// PNG (lossless).
    Png,
}

impl Codec {
    /// The name in format strings.
    pub fn name(self) -> &'static str {
        match self {
            Self::Jpeg => "jpeg",
            Self::Png => "png",
        }
    }

    fn image_format(self) -> ImageFormat {
        match self {
            Self::Jpeg => ImageFormat::Jpeg,
            Self::Png => ImageFormat::Png,
        }
    }
}

impl std::str::FromStr for Codec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "jpeg" | "jpg" => Ok(Self::Jpeg),
            "png" => Ok(Self::Png),
            other => Err(format!("'{other}': expected jpeg or png")),
        }
    }
}

/// JPEG quality `compressed_image_transport` uses by default (its `jpeg_quality`).
pub const DEFAULT_JPEG_QUALITY: u8 = 95;
/// zlib level `compressed_image_transport` uses by default (its `png_level`).
pub const DEFAULT_PNG_LEVEL: u8 = 3;

/// Largest width or height decoded: above any endoscope (4K is 3840 wide), and it bounds the
/// allocation a forged header can ask for (8192 x 8192 RGB is 192 MiB).
pub const MAX_SIDE_PX: u32 = 8192;

const FORMATS: &str = "jpeg or png, e.g. \"rgb8; jpeg compressed bgr8\" or \"png\"";

/// The codec a format string names: `jpeg`, `png` (ROS 1 and many drivers), or
/// `compressed_image_transport`'s `"<encoding>; jpeg compressed <bgr8|mono8>"` /
/// `"<encoding>; png compressed <bgr8|...>"`. `compressedDepth` (16-bit depth) is refused:
/// it is not a colour image.
pub fn codec_of_format(format: &str, field: &'static str) -> Result<Codec, MsgError> {
    let lower = format.to_ascii_lowercase();
    let refuse = || MsgError::Encoding {
        field,
        got: format.into(),
        expected: FORMATS,
    };
    if lower.contains("compresseddepth") {
        return Err(refuse());
    }
    // The part after ';' says how it was compressed; without one the whole string does.
    let how = lower.rsplit_once(';').map_or(lower.as_str(), |(_, h)| h);
    let mut codec = None;
    for word in how.split_whitespace() {
        let found = match word {
            "jpeg" | "jpg" => Codec::Jpeg,
            "png" => Codec::Png,
            _ => continue,
        };
        if codec.is_some_and(|c| c != found) {
            return Err(refuse());
        }
        codec = Some(found);
    }
    codec.ok_or_else(refuse)
}

/// The codec the bytes are in, from their signature.
fn codec_of_bytes(data: &[u8]) -> Option<Codec> {
    if data.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(Codec::Jpeg)
    } else if data.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(Codec::Png)
    } else {
        None
    }
}

fn decode_error(field: &'static str, message: String) -> MsgError {
    MsgError::Compressed { field, message }
}

/// An image reader over a message's bytes.
type BytesReader<'a> = ImageReader<Cursor<&'a [u8]>>;

/// A reader for the message's bytes after checking that the format string and the bytes'
/// signature name the same codec (a mislabelled stream is a broken publisher).
fn reader<'a>(
    msg: &'a CompressedImage,
    field: &'static str,
) -> Result<(BytesReader<'a>, Codec), MsgError> {
    let codec = codec_of_format(&msg.format, field)?;
    match codec_of_bytes(&msg.data) {
        Some(c) if c == codec => {}
        got => {
            let head: Vec<String> = msg
                .data
                .iter()
                .take(4)
                .map(|b| format!("{b:02x}"))
                .collect();
            return Err(decode_error(
                field,
                format!(
                    "format '{}' says {}, but the {} bytes are {} (first bytes {})",
                    msg.format,
                    codec.name(),
                    msg.data.len(),
                    got.map_or("neither JPEG nor PNG", |c| c.name()),
                    head.join(" ")
                ),
            ));
        }
    }
    let mut r = ImageReader::with_format(Cursor::new(msg.data.as_slice()), codec.image_format());
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE_PX);
    limits.max_image_height = Some(MAX_SIDE_PX);
    r.limits(limits);
    Ok((r, codec))
}

/// Width and height from the compressed stream's header, without decoding the pixels: the
/// cheap check for images a busy node skips (format, signature and header are checked; a
/// stream damaged after its header is found only by [`rgb_from_compressed`]).
pub fn check_compressed(
    msg: &CompressedImage,
    field: &'static str,
) -> Result<(u32, u32), MsgError> {
    let (r, codec) = reader(msg, field)?;
    r.into_dimensions()
        .map_err(|e| decode_error(field, format!("bad {} header: {e}", codec.name())))
}

/// Decodes a compressed colour image to RGB: the same [`Rgb8Image`] that
/// [`super::convert::rgb_from_image`] gives for the raw image. Grey images are expanded to
/// RGB, alpha is dropped, 16-bit images are refused (as on the raw path).
pub fn rgb_from_compressed(
    msg: &CompressedImage,
    field: &'static str,
) -> Result<Rgb8Image, MsgError> {
    let (r, codec) = reader(msg, field)?;
    let img = r.decode().map_err(|e| {
        decode_error(
            field,
            format!(
                "{} bytes of {} do not decode: {}",
                msg.data.len(),
                codec.name(),
                e.to_string().trim_end()
            ),
        )
    })?;
    let rgb = match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        DynamicImage::ImageRgba8(_)
        | DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_) => img.to_rgb8(),
        other => {
            return Err(MsgError::Encoding {
                field,
                got: format!("{} {:?}", msg.format, other.color()),
                expected: "an 8-bit RGB, RGBA or grey JPEG or PNG",
            });
        }
    };
    let (w, h) = rgb.dimensions();
    let data = rgb
        .into_raw()
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    CoreImage::from_vec(w, h, data).map_err(|e| decode_error(field, e.to_string()))
}

/// An RGB image as a `CompressedImage` with the format string `compressed_image_transport`
/// writes for an `rgb8` source (`"rgb8; jpeg compressed bgr8"`, `"rgb8; png compressed bgr8"`:
/// it hands OpenCV BGR, and the files are ordinary JPEG / PNG either way). `jpeg_quality`
/// 1-100; PNG uses zlib level [`DEFAULT_PNG_LEVEL`].
pub fn compressed_from_rgb(
    img: &Rgb8Image,
    header: &Header,
    codec: Codec,
    jpeg_quality: u8,
) -> Result<CompressedImage, MsgError> {
    let raw: Vec<u8> = img.data().iter().flatten().copied().collect();
    let mut data = Vec::with_capacity(raw.len() / 4);
    let (w, h) = (img.width(), img.height());
    let result = match codec {
        Codec::Jpeg => JpegEncoder::new_with_quality(&mut data, jpeg_quality.clamp(1, 100))
            .write_image(&raw, w, h, ExtendedColorType::Rgb8),
        Codec::Png => PngEncoder::new_with_quality(
            &mut data,
            CompressionType::Level(DEFAULT_PNG_LEVEL),
            FilterType::Adaptive,
        )
        .write_image(&raw, w, h, ExtendedColorType::Rgb8),
    };
    result.map_err(|e| decode_error("compressed image", format!("cannot encode {w}x{h}: {e}")))?;
    Ok(CompressedImage {
        header: header.clone(),
        format: format!("rgb8; {} compressed bgr8", codec.name()),
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(w: u32, h: u32) -> Rgb8Image {
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 7) as u8, (y * 5) as u8, ((x + y) * 3) as u8]
            })
            .collect();
        CoreImage::from_vec(w, h, data).expect("valid")
    }

    #[test]
    fn format_strings_as_image_transport_writes_them() {
        for (f, c) in [
            ("jpeg", Codec::Jpeg),
            ("png", Codec::Png),
            ("rgb8; jpeg compressed bgr8", Codec::Jpeg),
            ("bgr8; jpeg compressed bgr8", Codec::Jpeg),
            ("mono8; jpeg compressed mono8", Codec::Jpeg),
            ("rgb8; png compressed bgr8", Codec::Png),
            ("JPEG", Codec::Jpeg),
        ] {
            assert_eq!(codec_of_format(f, "t"), Ok(c), "{f}");
        }
        for f in ["", "16UC1; compressedDepth png", "theora", "rgb8; jpeg png"] {
            assert!(
                matches!(codec_of_format(f, "t"), Err(MsgError::Encoding { .. })),
                "{f}"
            );
        }
    }

    #[test]
    fn png_round_trip_is_exact_and_jpeg_is_close() {
        let img = texture(64, 48);
        let header = Header::default();
        let png = compressed_from_rgb(&img, &header, Codec::Png, 0).expect("encodes");
        assert_eq!(png.format, "rgb8; png compressed bgr8");
        assert_eq!(check_compressed(&png, "t"), Ok((64, 48)));
        assert_eq!(rgb_from_compressed(&png, "t").expect("decodes"), img);
        let jpeg = compressed_from_rgb(&img, &header, Codec::Jpeg, 95).expect("encodes");
        let back = rgb_from_compressed(&jpeg, "t").expect("decodes");
        assert_eq!(back.size(), (64, 48));
        let err: f64 = img
            .data()
            .iter()
            .zip(back.data())
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] as f64 - b[k] as f64).abs()))
            .sum::<f64>()
            / (64.0 * 48.0 * 3.0);
        assert!(err < 6.0, "mean abs error {err}");
    }

    #[test]
    fn bad_bytes_are_errors_that_name_the_topic() {
        let img = texture(32, 32);
        let good = compressed_from_rgb(&img, &Header::default(), Codec::Jpeg, 90).expect("ok");
        let mut garbage = good.clone();
        garbage.data = vec![0x42; 500];
        let e = rgb_from_compressed(&garbage, "/cam/compressed").unwrap_err();
        assert!(e.to_string().contains("/cam/compressed"), "{e}");
        assert!(e.to_string().contains("neither JPEG nor PNG"), "{e}");
        let mut mislabelled = good.clone();
        mislabelled.format = "png".into();
        assert!(rgb_from_compressed(&mislabelled, "t").is_err());
        // A valid start of image, then nonsense: the header check or the decoder refuses it.
        let mut corrupt = good.clone();
        for b in corrupt.data.iter_mut().skip(3) {
            *b = 0x5A;
        }
        assert!(rgb_from_compressed(&corrupt, "t").is_err());
        let mut cut = good.clone();
        cut.data.truncate(cut.data.len() / 2);
        let e = rgb_from_compressed(&cut, "t").unwrap_err().to_string();
        assert!(e.contains("do not decode") && !e.ends_with('\n'), "{e}");
        let mut empty = good;
        empty.data.clear();
        assert!(check_compressed(&empty, "t").is_err());
    }
}
