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

/// Square dilation by `r` pixels, separable (rows then columns).
fn dilate(mask: &mut [bool], w: usize, h: usize, r: usize) {
    let mut tmp = vec![false; w * h];
    for y in 0..h {
        let row = &mask[y * w..(y + 1) * w];
        let mut last_set: Option<usize> = None;
        // Forward pass records the nearest set pixel to the left, backward pass to the right.
        for x in 0..w {
            if row[x] {
                last_set = Some(x);
            }
            if last_set.is_some_and(|s| x - s <= r) {
                tmp[y * w + x] = true;
            }
        }
        let mut next_set: Option<usize> = None;
        for x in (0..w).rev() {
            if row[x] {
                next_set = Some(x);
            }
            if next_set.is_some_and(|s| s - x <= r) {
                tmp[y * w + x] = true;
            }
        }
    }
    for x in 0..w {
        let mut last_set: Option<usize> = None;
        for y in 0..h {
            if tmp[y * w + x] {
                last_set = Some(y);
            }
            mask[y * w + x] = last_set.is_some_and(|s| y - s <= r);
        }
        let mut next_set: Option<usize> = None;
        for y in (0..h).rev() {
            if tmp[y * w + x] {
                next_set = Some(y);
            }
            if next_set.is_some_and(|s| s - y <= r) {
                mask[y * w + x] = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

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
