//! Detection of the black border that rectified endoscope frames have.
//!
//! Rectification warps the image, leaving black regions (about 35 px on the left of Hamlyn
//! rectified01, some at the bottom) whose edge is blurred by interpolation and JPEG. Those
//! pixels have no texture and, in the original EDaM tracker, made the SVD fail (its issue
//! #26). The border is the set of dark pixels 4-connected to the image edge; a dark region
//! inside the image (a shadow, a lumen) is not border.

use super::{Mask, Rgb8Image};

/// Parameters of [`black_border_mask`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BlackBorderParams {
    /// A pixel is dark when its brightest channel is at most this (0-255). Default 12.
    pub max_level: u8,
    /// The border region grows by this many pixels to cover the blurred fringe. Default 3.
    pub dilate_px: u32,
}

impl Default for BlackBorderParams {
    fn default() -> Self {
        Self {
            max_level: 12,
            dilate_px: 3,
        }
    }
}

/// Marks the black border: `true` = border pixel (to be ignored). `dst` is resized to the
/// image. Allocates a work queue; it runs once per keyframe, not per pixel loop.
pub fn black_border_mask(src: &Rgb8Image, params: &BlackBorderParams, dst: &mut Mask) {
    let (w, h) = (src.width() as usize, src.height() as usize);
    dst.reset(src.width(), src.height(), false);
    if w == 0 || h == 0 {
        return;
    }
    let data = src.data();
    let dark = |i: usize| data[i].iter().copied().max().unwrap_or(0) <= params.max_level;
    let out = dst.data_mut();
    let mut queue: Vec<usize> = Vec::new();
    let push = |i: usize, out: &mut [bool], queue: &mut Vec<usize>| {
        if !out[i] && dark(i) {
            out[i] = true;
            queue.push(i);
        }
    };
    for x in 0..w {
        push(x, out, &mut queue);
        push((h - 1) * w + x, out, &mut queue);
    }
    for y in 0..h {
        push(y * w, out, &mut queue);
        push(y * w + w - 1, out, &mut queue);
    }
    while let Some(i) = queue.pop() {
        let (x, y) = (i % w, i / w);
        if x > 0 {
            push(i - 1, out, &mut queue);
        }
        if x + 1 < w {
            push(i + 1, out, &mut queue);
        }
        if y > 0 {
            push(i - w, out, &mut queue);
        }
        if y + 1 < h {
            push(i + w, out, &mut queue);
        }
    }
    if params.dilate_px > 0 {
        dilate(out, w, h, params.dilate_px as usize);
    }
}

/// Adds specular highlights to `mask` (`true` = ignore): pixels whose brightest channel is at
/// least `saturation_level`, grown by `dilate_px` pixels. Highlights on wet tissue move with
/// the light and the view, and their edges have the strongest gradients of the image, so a
/// gradient-based point selection would pick exactly the points that lie about the motion.
/// `mask` must have the image's size (e.g. the output of [`black_border_mask`]).
pub fn add_specular_mask(src: &Rgb8Image, saturation_level: u8, dilate_px: u32, mask: &mut Mask) {
    let (w, h) = (src.width() as usize, src.height() as usize);
    if w == 0 || h == 0 || mask.size() != src.size() {
        return;
    }
    let mut spec: Vec<bool> = src
        .data()
        .iter()
        .map(|p| p.iter().copied().max().unwrap_or(0) >= saturation_level)
        .collect();
    if !spec.iter().any(|&b| b) {
        return;
    }
    if dilate_px > 0 {
        dilate(&mut spec, w, h, dilate_px as usize);
    }
    for (m, s) in mask.data_mut().iter_mut().zip(spec) {
        *m |= s;
    }
}

/// Square dilation by `r` pixels, separable (rows then columns). Each pass ORs `2r + 1`
/// shifted copies of whole rows: straight-line byte loops the compiler vectorises, and the
/// column pass walks memory in row order (a per-column walk was 8x slower on 640x480).
fn dilate(mask: &mut [bool], w: usize, h: usize, r: usize) {
    let mut tmp = vec![false; w * h];
    for (src, dst) in mask.chunks(w).zip(tmp.chunks_mut(w)) {
        for d in 0..=r.min(w - 1) {
            // dst[x] |= src[x + d] and dst[x + d] |= src[x]
            for (o, &v) in dst[..w - d].iter_mut().zip(&src[d..]) {
                *o |= v;
            }
            for (o, &v) in dst[d..].iter_mut().zip(&src[..w - d]) {
                *o |= v;
            }
        }
    }
    for y in 0..h {
        let out = &mut mask[y * w..(y + 1) * w];
        out.fill(false);
        for sy in y.saturating_sub(r)..=(y + r).min(h - 1) {
            for (o, &v) in out.iter_mut().zip(&tmp[sy * w..(sy + 1) * w]) {
                *o |= v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    #[test]
    fn dilation_equals_the_square_neighbourhood_by_brute_force() {
        let (w, h) = (23usize, 17usize);
        // A fixed scatter of set pixels, including the corners and edges.
        let seed: Vec<bool> = (0..w * h)
            .map(|i| (i * 7919 + i / 5) % 13 == 0 || i == 0 || i == w * h - 1)
            .collect();
        for r in [0usize, 1, 3, 30] {
            let mut got = seed.clone();
            dilate(&mut got, w, h, r);
            for y in 0..h {
                for x in 0..w {
                    let want = (y.saturating_sub(r)..=(y + r).min(h - 1)).any(|sy| {
                        (x.saturating_sub(r)..=(x + r).min(w - 1)).any(|sx| seed[sy * w + sx])
                    });
                    assert_eq!(got[y * w + x], want, "r {r}, pixel ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn specular_mask_grows_saturated_pixels_and_keeps_the_border() {
        let (w, h) = (30u32, 20u32);
        let mut img = Image::new(w, h, [120u8, 60, 50]);
        img.set(15, 10, [255, 250, 248]);
        let mut mask = Mask::new(w, h, false);
        mask.set(0, 0, true);
        add_specular_mask(&img, 245, 2, &mut mask);
        for y in 0..h {
            for x in 0..w {
                let near = x.abs_diff(15) <= 2 && y.abs_diff(10) <= 2;
                assert_eq!(mask.get(x, y), near || (x, y) == (0, 0), "({x}, {y})");
            }
        }
    }

    #[test]
    fn finds_left_band_but_not_interior_shadow() {
        let (w, h) = (40u32, 20u32);
        let mut img = Image::new(w, h, [120u8, 60, 50]);
        for y in 0..h {
            for x in 0..6 {
                img.set(x, y, [3, 2, 1]);
            }
        }
        // An interior dark blob, not touching the edge.
        for y in 8..12 {
            for x in 20..24 {
                img.set(x, y, [0, 0, 0]);
            }
        }
        let mut mask = Image::new(1, 1, false);
        black_border_mask(
            &img,
            &BlackBorderParams {
                max_level: 12,
                dilate_px: 2,
            },
            &mut mask,
        );
        assert!(mask.get(0, 10) && mask.get(5, 10) && mask.get(7, 10));
        assert!(!mask.get(8, 10));
        assert!(!mask.get(21, 9));
        let count = mask.data().iter().filter(|&&m| m).count();
        assert_eq!(count, 8 * h as usize);
    }
}
