//! NumPy `.npy` files of `float32` 2-D arrays (depth in metres), version 1.0, little endian.

use std::path::Path;

use super::{IoError, os_error, write_file};
use crate::image::{DepthImage, Image};

/// Writes a depth image as a `(height, width)` `<f4` array.
pub fn write_npy_f32(path: &Path, img: &DepthImage) -> Result<(), IoError> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
        img.height(),
        img.width()
    );
    // Magic (6) + version (2) + header length (2) + header, padded with spaces to a
    // multiple of 64 and ended by a newline.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.div_ceil(64) * 64 - total));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + img.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in img.data() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    write_file(path, &out)
}

/// Reads a 2-D `<f4` (or `<f8`) array written by NumPy or [`write_npy_f32`].
pub fn read_npy_f32(path: &Path) -> Result<DepthImage, IoError> {
    let bytes = std::fs::read(path).map_err(|e| os_error(path, "cannot read", e))?;
    parse_npy_f32(&bytes, path)
}

/// Parses the bytes of a 2-D `<f4` (or `<f8`) `.npy` file; `path` names the source in errors.
pub fn parse_npy_f32(bytes: &[u8], path: &Path) -> Result<DepthImage, IoError> {
    let err = |message: String| IoError::Format {
        path: path.to_path_buf(),
        message,
    };
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(err("not a .npy file (bad magic)".into()));
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(err(format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| err("truncated header".into()))?;
    let f64_data = if header.contains("'<f4'") {
        false
    } else if header.contains("'<f8'") {
        true
    } else {
        return Err(err(format!(
            "expected a float32 or float64 array, header {header}"
        )));
    };
    if header.contains("'fortran_order': True") {
        return Err(err("Fortran-ordered arrays are not supported".into()));
    }
    let shape_text = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| err(format!("no shape in header {header}")))?;
    let dims: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| err(format!("bad shape ({shape_text})")))?;
    // Accept (h, w) and (1, h, w) / (1, 1, h, w).
    let squeezed: Vec<usize> = dims.iter().copied().skip_while(|&d| d == 1).collect();
    let [h, w] = squeezed.as_slice() else {
        return Err(err(format!("expected a 2-D array, shape ({shape_text})")));
    };
    let body = bytes.get(start + header_len..).unwrap_or(&[]);
    let item = if f64_data { 8 } else { 4 };
    // Sizes from the header are checked against what the file holds before anything is
    // allocated: a shape like (99999999999, 99999999999) overflows `h * w`.
    let n_bytes = h
        .checked_mul(*w)
        .and_then(|n| n.checked_mul(item))
        .filter(|_| u32::try_from(*h).is_ok() && u32::try_from(*w).is_ok())
        .ok_or_else(|| err(format!("shape ({shape_text}) is too large for an image")))?;
    let n = n_bytes / item;
    if body.len() < n_bytes {
        return Err(err(format!(
            "truncated: {} data bytes for {n} values",
            body.len()
        )));
    }
    let data = body[..n_bytes]
        .chunks_exact(item)
        .map(|c| {
            if f64_data {
                f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
            } else {
                f32::from_le_bytes([c[0], c[1], c[2], c[3]])
            }
        })
        .collect();
    Image::from_vec(*w as u32, *h as u32, data).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("d.npy");
        let img = Image::from_vec(3, 2, vec![0.1, f32::NAN, 0.3, 0.4, 0.5, 0.6]).expect("valid");
        write_npy_f32(&p, &img).expect("write");
        let bytes = std::fs::read(&p).expect("read");
        assert_eq!((bytes.len() - 24) % 4, 0);
        let back = read_npy_f32(&p).expect("read");
        assert_eq!(back.size(), (3, 2));
        assert!(back.get(1, 0).is_nan() && back.get(2, 1) == 0.6);
        std::fs::write(&p, &bytes[..bytes.len() - 4]).expect("write");
        assert!(
            read_npy_f32(&p)
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
        std::fs::write(&p, b"hello world").expect("write");
        assert!(read_npy_f32(&p).unwrap_err().to_string().contains("magic"));
    }

    /// A header whose shape multiplies past `usize` (or past an image's `u32` sides) is a
    /// clear error, not an overflow or an allocation failure.
    #[test]
    fn a_huge_shape_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("huge.npy");
        for shape in ["(99999999999, 99999999999)", "(5000000000, 1)"] {
            let mut header =
                format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
            while (10 + header.len() + 1) % 64 != 0 {
                header.push(' ');
            }
            header.push('\n');
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
            bytes.extend_from_slice(header.as_bytes());
            bytes.extend_from_slice(&[0u8; 16]);
            std::fs::write(&p, &bytes).expect("write");
            let err = read_npy_f32(&p).unwrap_err().to_string();
            assert!(
                err.contains("huge.npy")
                    && (err.contains("too large") || err.contains("truncated")),
                "{shape}: {err}"
            );
        }
    }
}
