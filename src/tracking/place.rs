//! Place recognition for loop closure: a keyframe's tiny, zero-mean, unit-norm thumbnail
//! (PTAM's relocaliser uses the same idea: a heavily down-sampled, mean-subtracted image
//! compared by correlation), so a revisit is found by how the tissue *looks*, not by where
//! the drifted poses say the camera is.
//!
//! Why it is needed: the geometric loop candidates ([`predicted_overlap`] at the current pose
//! estimates) and their alignments both start from the drifted poses. Once the chain has
//! drifted by more than the alignment's basin (a few centimetres over tissue 5-10 cm away),
//! every geometric loop fails and the drift can only grow. A thumbnail match says "this
//! looks like keyframe k" whatever the poses, and the alignment to k then starts from the
//! same view (identity relative pose).
//!
//! [`predicted_overlap`]: super::graph

use super::pyramid::FramePyramid;
use crate::image::GreyImage;

/// Thumbnail width and height, cells.
pub const THUMB_W: usize = 32;
/// See [`THUMB_W`].
pub const THUMB_H: usize = 24;

/// A keyframe's thumbnail: the central part of the image (a margin of an eighth on each
/// side is left out, where endoscope images have their black border and vignetting)
/// averaged into `THUMB_W x THUMB_H` cells, blurred, minus its mean, scaled to unit norm.
/// Correlation of two thumbnails is then their dot product, unchanged by an affine
/// brightness change.
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    cells: Vec<f32>,
}

impl Thumbnail {
    /// The thumbnail of `grey` (any size at least `THUMB_W x THUMB_H` after the margins);
    /// `None` for a smaller or flat image (no texture to recognise).
    pub fn of(grey: &GreyImage) -> Option<Self> {
        let (w, h) = (grey.width() as usize, grey.height() as usize);
        let (x0, y0) = (w / 8, h / 8);
        let (cw, ch) = (w - 2 * x0, h - 2 * y0);
        if cw < THUMB_W || ch < THUMB_H {
            return None;
        }
        let data = grey.data();
        let mut sums = vec![0.0f64; THUMB_W * THUMB_H];
        let mut counts = vec![0u32; THUMB_W * THUMB_H];
        for y in 0..ch {
            let cy = y * THUMB_H / ch;
            let row = (y0 + y) * w + x0;
            for x in 0..cw {
                let v = data[row + x];
                if !v.is_finite() {
                    continue;
                }
                let c = cy * THUMB_W + x * THUMB_W / cw;
                sums[c] += f64::from(v);
                counts[c] += 1;
            }
        }
        let mut cells: Vec<f64> = sums
            .iter()
            .zip(&counts)
            .map(|(&s, &n)| if n > 0 { s / f64::from(n) } else { f64::NAN })
            .collect();
        let valid: Vec<f64> = cells.iter().copied().filter(|v| v.is_finite()).collect();
        if valid.len() < cells.len() / 2 {
            return None;
        }
        let mean = valid.iter().sum::<f64>() / valid.len() as f64;
        for c in &mut cells {
            *c = if c.is_finite() { *c - mean } else { 0.0 };
        }
        // Blurred, as PTAM blurs its small images: a view a few cells off still correlates.
        blur(&mut cells, THUMB_W, THUMB_H);
        blur(&mut cells, THUMB_W, THUMB_H);
        let mean = cells.iter().sum::<f64>() / cells.len() as f64;
        for c in &mut cells {
            *c -= mean;
        }
        let norm = cells.iter().map(|c| c * c).sum::<f64>().sqrt();
        // Grey levels are 0-255: a thumbnail whose cells vary by less than a hundredth of a
        // level on average has nothing to match on.
        if norm < 0.01 * (cells.len() as f64).sqrt() {
            return None;
        }
        Some(Self {
            cells: cells.iter().map(|c| (c / norm) as f32).collect(),
        })
    }

    /// The thumbnail of a keyframe's grey pyramid: from its coarsest level big enough for one
    /// (the cheapest to average).
    pub fn of_pyramid(pyramid: &FramePyramid) -> Option<Self> {
        pyramid
            .levels()
            .iter()
            .rev()
            .find_map(|level| Self::of(&level.grey))
    }

    /// Normalised cross-correlation with `other`, in [-1, 1].
    pub fn correlation(&self, other: &Thumbnail) -> f64 {
        self.cells
            .iter()
            .zip(&other.cells)
            .map(|(&a, &b)| f64::from(a) * f64::from(b))
            .sum()
    }
}

/// One pass of the binomial kernel `[1, 4, 6, 4, 1] / 16` along rows, then columns, edges
/// clamped.
fn blur(cells: &mut [f64], w: usize, h: usize) {
    const K: [f64; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let mut tmp = vec![0.0; cells.len()];
    for y in 0..h {
        for x in 0..w {
            tmp[y * w + x] = K
                .iter()
                .enumerate()
                .map(|(i, k)| k * cells[y * w + (x + i).saturating_sub(2).min(w - 1)])
                .sum();
        }
    }
    for y in 0..h {
        for x in 0..w {
            cells[y * w + x] = K
                .iter()
                .enumerate()
                .map(|(i, k)| k * tmp[(y + i).saturating_sub(2).min(h - 1) * w + x])
                .sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(w: u32, h: u32, shift: u32, gain: f32, bias: f32) -> GreyImage {
        let mut img = GreyImage::new(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (f64::from(x + shift), f64::from(y));
                let t = 100.0
                    + 60.0 * (u / 23.0).sin() * (v / 17.0).cos()
                    + 30.0 * (u / 7.0 + v / 11.0).sin();
                img.set(x, y, gain * t as f32 + bias);
            }
        }
        img
    }

    #[test]
    fn a_view_matches_itself_under_a_brightness_change_and_not_another_view() {
        let a = Thumbnail::of(&textured(160, 120, 0, 1.0, 0.0)).expect("textured");
        let brighter = Thumbnail::of(&textured(160, 120, 0, 1.4, -20.0)).expect("textured");
        let moved = Thumbnail::of(&textured(160, 120, 40, 1.0, 0.0)).expect("textured");
        assert!((a.correlation(&a) - 1.0).abs() < 1e-5);
        assert!(
            a.correlation(&brighter) > 0.999,
            "{}",
            a.correlation(&brighter)
        );
        assert!(a.correlation(&moved) < 0.6, "{}", a.correlation(&moved));
    }

    #[test]
    fn flat_or_tiny_images_have_no_thumbnail() {
        assert!(Thumbnail::of(&GreyImage::new(160, 120, 80.0)).is_none());
        assert!(Thumbnail::of(&textured(30, 20, 0, 1.0, 0.0)).is_none());
        let mut holes = textured(160, 120, 0, 1.0, 0.0);
        for y in 0..120 {
            for x in 0..160 {
                if x < 100 {
                    holes.set(x, y, f32::NAN);
                }
            }
        }
        assert!(Thumbnail::of(&holes).is_none());
    }
}
