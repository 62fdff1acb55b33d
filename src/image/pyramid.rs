//! Gaussian pyramids: OpenCV `pyrDown` for grey images and a NaN-aware variant for depth.

use super::{DepthImage, GreyImage, ImageError};
use rayon::prelude::*;

/// The 5-tap binomial kernel of `pyrDown`, `[1 4 6 4 1] / 16`.
const KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// The size of the next pyramid level, `((w + 1) / 2, (h + 1) / 2)` as OpenCV.
pub fn pyr_down_size(width: u32, height: u32) -> (u32, u32) {
    (width.div_ceil(2), height.div_ceil(2))
}

/// `BORDER_REFLECT_101`: `-1 -> 1`, `n -> n - 2`.
#[inline]
fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    // One reflection suffices for the 2-pixel reach of the kernel unless n is tiny.
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * n - 2 - i };
    }
    i as usize
}

/// OpenCV `pyrDown`: a 5x5 Gaussian (`[1 4 6 4 1]^2 / 256`, reflect-101 border) then keeping
/// every even pixel, so output pixel `i` sits on input pixel `2i` (see
/// `PinholeCamera::at_pyramid_level`). Computed in `f32` without OpenCV's rounding to 8 bits.
pub fn pyr_down(src: &GreyImage, dst: &mut GreyImage) -> Result<(), ImageError> {
    let (dw, dh) = pyr_down_size(src.width(), src.height());
    dst.check_size("pyrDown output", dw, dh)?;
    if src.is_empty() {
        return Ok(());
    }
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let data = src.data();
    dst.data_mut()
        .par_chunks_mut(dw as usize)
        .enumerate()
        .for_each(|(oy, out)| {
            let cy = 2 * oy as isize;
            let rows: [usize; 5] =
                std::array::from_fn(|k| reflect101(cy + k as isize - 2, sh) * sw);
            for (ox, o) in out.iter_mut().enumerate() {
                let cx = 2 * ox as isize;
                let interior = cx >= 2 && (cx as usize) + 2 < sw;
                let mut acc = 0.0f32;
                for (ky, &row) in rows.iter().enumerate() {
                    let mut racc = 0.0f32;
                    if interior {
                        let base = row + cx as usize - 2;
                        for (kx, kw) in KERNEL.iter().enumerate() {
                            racc += kw * data[base + kx];
                        }
                    } else {
                        for (kx, kw) in KERNEL.iter().enumerate() {
                            racc += kw * data[row + reflect101(cx + kx as isize - 2, sw)];
                        }
                    }
                    acc += KERNEL[ky] * racc;
                }
                *o = acc;
            }
        });
    Ok(())
}

/// A NaN-aware `pyrDown` for depth: the same 5x5 Gaussian and the same sampling grid, but
/// averaging only the valid (finite) samples that lie within `max_relative_step` of the centre
/// sample's depth, so depth is never blended across an occlusion edge. The output is NaN where
/// the centre sample is invalid or the accepted samples carry less than a quarter of the
/// kernel's weight.
pub fn pyr_down_depth(
    src: &DepthImage,
    dst: &mut DepthImage,
    max_relative_step: f32,
) -> Result<(), ImageError> {
    let (dw, dh) = pyr_down_size(src.width(), src.height());
    dst.check_size("depth pyrDown output", dw, dh)?;
    if src.is_empty() {
        return Ok(());
    }
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let data = src.data();
    dst.data_mut()
        .par_chunks_mut(dw as usize)
        .enumerate()
        .for_each(|(oy, out)| {
            let cy = 2 * oy as isize;
            for (ox, o) in out.iter_mut().enumerate() {
                let cx = 2 * ox as isize;
                let centre = data[(cy as usize) * sw + cx as usize];
                if !centre.is_finite() {
                    *o = f32::NAN;
                    continue;
                }
                let tol = max_relative_step * centre;
                let mut acc = 0.0f32;
                let mut wsum = 0.0f32;
                for (ky, kwy) in KERNEL.iter().enumerate() {
                    let row = reflect101(cy + ky as isize - 2, sh) * sw;
                    for (kx, kwx) in KERNEL.iter().enumerate() {
                        let d = data[row + reflect101(cx + kx as isize - 2, sw)];
                        if d.is_finite() && (d - centre).abs() <= tol {
                            let w = kwy * kwx;
                            acc += w * d;
                            wsum += w;
                        }
                    }
                }
                *o = if wsum >= 0.25 { acc / wsum } else { f32::NAN };
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    #[test]
    fn constant_and_ramp_are_preserved() {
        let (w, h) = (9u32, 7u32);
        let c = Image::new(w, h, 42.0f32);
        let (dw, dh) = pyr_down_size(w, h);
        assert_eq!((dw, dh), (5, 4));
        let mut out = Image::new(dw, dh, 0.0);
        pyr_down(&c, &mut out).expect("sizes");
        assert!(out.data().iter().all(|v| (v - 42.0).abs() < 1e-4));
        // A linear ramp is reproduced exactly in the interior (the kernel is symmetric):
        // output pixel i has the value of input pixel 2i.
        let ramp =
            Image::from_vec(w, h, (0..w * h).map(|i| (i % w) as f32).collect()).expect("valid");
        pyr_down(&ramp, &mut out).expect("sizes");
        assert!((out.get(2, 1) - 4.0).abs() < 1e-5);
    }

    #[test]
    fn matches_opencv_on_an_impulse() {
        // pyrDown of a unit impulse at (4, 4) of a 9x9 image: output (2, 2) gets 36/256,
        // (1, 2) and (3, 2) get 6/256 (the outer kernel taps), (1, 1) gets 1/256.
        let mut img = Image::new(9, 9, 0.0f32);
        img.set(4, 4, 1.0);
        let mut out = Image::new(5, 5, 0.0);
        pyr_down(&img, &mut out).expect("sizes");
        assert!((out.get(2, 2) - 36.0 / 256.0).abs() < 1e-7);
        assert!((out.get(1, 2) - 6.0 / 256.0).abs() < 1e-7);
        assert!((out.get(1, 1) - 1.0 / 256.0).abs() < 1e-7);
        // Reflect-101 at the border: an impulse at (1, 0) reaches output (0, 0) through both
        // taps at -1 -> 1 and +1 with weight 4 each: (4+4)/16 * 6/16.
        let mut edge = Image::new(9, 9, 0.0f32);
        edge.set(1, 0, 1.0);
        pyr_down(&edge, &mut out).expect("sizes");
        assert!((out.get(0, 0) - 8.0 / 16.0 * 6.0 / 16.0).abs() < 1e-7);
    }

    #[test]
    fn depth_pyramid_ignores_nan_and_edges() {
        let (w, h) = (8u32, 8u32);
        let mut d = Image::new(w, h, 0.1f32);
        for y in 0..h {
            for x in 4..w {
                d.set(x, y, 0.2);
            }
        }
        d.set(2, 2, f32::NAN);
        let mut out = Image::new(4, 4, 0.0);
        pyr_down_depth(&d, &mut out, 0.1).expect("sizes");
        // The centre (2, 2) is NaN -> output (1, 1) NaN.
        assert!(out.get(1, 1).is_nan());
        // Next to the step the far side is never mixed in.
        assert!((out.get(1, 0) - 0.1).abs() < 1e-7);
        assert!((out.get(2, 0) - 0.2).abs() < 1e-7);
        let mut wrong = Image::new(3, 3, 0.0);
        assert!(pyr_down_depth(&d, &mut wrong, 0.1).is_err());
    }
}
