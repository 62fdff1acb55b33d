//! Colour conversion and resizing.

use super::{GreyImage, ImageError, Rgb8Image};
use rayon::prelude::*;

/// Rec. 601 luminance exactly as OpenCV's `cvtColor(RGB2GRAY)` on 8-bit input: fixed-point
/// coefficients 4899, 9617, 1868 out of 2^14 with rounding, so the result is the same integer
/// grey level (kept as `f32`) that the original EDaM tracker sees.
pub fn grey_from_rgb(src: &Rgb8Image, dst: &mut GreyImage) -> Result<(), ImageError> {
    dst.check_size("grey output", src.width(), src.height())?;
    dst.data_mut()
        .par_chunks_mut(4096)
        .zip(src.data().par_chunks(4096))
        .for_each(|(out, inp)| {
            for (o, p) in out.iter_mut().zip(inp) {
                let y = (p[0] as u32 * 4899 + p[1] as u32 * 9617 + p[2] as u32 * 1868 + 8192) >> 14;
                *o = y as f32;
            }
        });
    Ok(())
}

/// Linear interpolation taps from `src_len` samples onto `dst_len`, edges onto edges
/// (`align_corners = False`): per output index, the two source indices and the weight of the
/// second. Shared by every bilinear resampler here, so they sample the same positions.
pub fn linear_taps(src_len: usize, dst_len: usize) -> Vec<(usize, usize, f32)> {
    let scale = src_len as f32 / dst_len as f32;
    let last = src_len.saturating_sub(1);
    (0..dst_len)
        .map(|i| {
            let f = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (f as usize).min(last);
            (i0, (i0 + 1).min(last), f - i0 as f32)
        })
        .collect()
}

/// Resizes RGB with bilinear interpolation, mapping image edges onto image edges
/// (`align_corners = False`, as PyTorch and OpenCV `INTER_LINEAR`), output in `[0, 1]` as
/// planar channels `[r..., g..., b...]` of `dst_width * dst_height` each, the layout an ONNX
/// network takes.
pub fn resize_bilinear_rgb(
    src: &Rgb8Image,
    dst_width: u32,
    dst_height: u32,
    planar_out: &mut [f32],
) -> Result<(), ImageError> {
    let n = dst_width as usize * dst_height as usize;
    if planar_out.len() != 3 * n {
        return Err(ImageError::DataLength {
            expected: 3 * n,
            got: planar_out.len(),
            width: dst_width,
            height: dst_height,
        });
    }
    if src.is_empty() {
        return Err(ImageError::Empty {
            width: src.width(),
            height: src.height(),
        });
    }
    let sw = src.width() as usize;
    let data = src.data();
    let (r_plane, rest) = planar_out.split_at_mut(n);
    let (g_plane, b_plane) = rest.split_at_mut(n);
    let w = dst_width as usize;
    // Taps are computed once per call, not per pixel.
    let taps = linear_taps(sw, w);
    let row_taps = linear_taps(src.height() as usize, dst_height as usize);
    // Rows in blocks: one row of 320 pixels is too little work per rayon task.
    const ROWS: usize = 16;
    r_plane
        .par_chunks_mut(w * ROWS)
        .zip(g_plane.par_chunks_mut(w * ROWS))
        .zip(b_plane.par_chunks_mut(w * ROWS))
        .enumerate()
        .for_each(|(block, ((r_rows, g_rows), b_rows))| {
            for (i, ((r, g), b)) in r_rows
                .chunks_mut(w)
                .zip(g_rows.chunks_mut(w))
                .zip(b_rows.chunks_mut(w))
                .enumerate()
            {
                let (y0, y1, wy) = row_taps[block * ROWS + i];
                let row0 = &data[y0 * sw..(y0 + 1) * sw];
                let row1 = &data[y1 * sw..(y1 + 1) * sw];
                for (x, &(x0, x1, wx)) in taps.iter().enumerate() {
                    let (p00, p01, p10, p11) = (row0[x0], row0[x1], row1[x0], row1[x1]);
                    let mut out = [0.0f32; 3];
                    for (c, o) in out.iter_mut().enumerate() {
                        let top = p00[c] as f32 * (1.0 - wx) + p01[c] as f32 * wx;
                        let bottom = p10[c] as f32 * (1.0 - wx) + p11[c] as f32 * wx;
                        *o = (top * (1.0 - wy) + bottom * wy) * (1.0 / 255.0);
                    }
                    r[x] = out[0];
                    g[x] = out[1];
                    b[x] = out[2];
                }
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    #[test]
    fn grey_matches_opencv_fixed_point() {
        // Values computed by hand from OpenCV's formula.
        let src = Image::from_vec(
            4,
            1,
            vec![[255, 255, 255], [255, 0, 0], [0, 255, 0], [10, 200, 30]],
        )
        .expect("valid");
        let mut dst = Image::new(4, 1, 0.0);
        grey_from_rgb(&src, &mut dst).expect("sizes match");
        // 255: (255*16384+8192)>>14 = 255; red: (1249245+8192)>>14 = 76; green: 150;
        // (48990+1923400+56040+8192)>>14 = 124.
        assert_eq!(dst.data(), &[255.0, 76.0, 150.0, 124.0]);
        let mut wrong = Image::new(3, 1, 0.0);
        assert!(grey_from_rgb(&src, &mut wrong).is_err());
    }

    #[test]
    fn resize_identity_and_halving() {
        let src = Image::from_vec(2, 2, vec![[0, 0, 0], [255, 0, 0], [0, 255, 0], [0, 0, 255]])
            .expect("valid");
        let mut out = vec![0.0; 12];
        resize_bilinear_rgb(&src, 2, 2, &mut out).expect("ok");
        assert_eq!(&out[0..4], &[0.0, 1.0, 0.0, 0.0]);
        let mut one = vec![0.0; 3];
        resize_bilinear_rgb(&src, 1, 1, &mut one).expect("ok");
        assert!(one.iter().all(|v| (v - 0.25).abs() < 1e-6), "{one:?}");
        assert!(resize_bilinear_rgb(&src, 1, 1, &mut out).is_err());
    }
}
