//! Bilinear sampling with pixel centres at integer coordinates.

use super::Image;

/// Bilinear interpolation at `(x, y)`; `None` outside `[0, w-1] x [0, h-1]`, the region where
/// all four neighbours exist (PyTorch `grid_sample(align_corners=True)` convention). NaN
/// neighbours propagate into the result, which is what a depth lookup wants.
#[inline]
pub fn sample_bilinear(img: &Image<f32>, x: f64, y: f64) -> Option<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    sample_bilinear_in(img.data(), w, h, x as f32, y as f32)
}

/// [`sample_bilinear`] on a raw row-major slice of `w * h` pixels, for hot loops that already
/// hold the slice.
#[inline]
pub fn sample_bilinear_in(data: &[f32], w: usize, h: usize, x: f32, y: f32) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) || w < 2 || h < 2 {
        return None;
    }
    // Keep x0 <= w - 2 so x0 + 1 exists; at x == w - 1 the weight of x0 + 1 becomes 1.
    let x0 = (x as usize).min(w - 2);
    let y0 = (y as usize).min(h - 2);
    let ax = x - x0 as f32;
    let ay = y - y0 as f32;
    let i = y0 * w + x0;
    let top = data[i] + ax * (data[i + 1] - data[i]);
    let bottom = data[i + w] + ax * (data[i + w + 1] - data[i + w]);
    Some(top + ay * (bottom - top))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_on_pixel_centres_and_linear_between() {
        let img = Image::from_vec(3, 2, vec![0.0, 1.0, 2.0, 10.0, 11.0, 12.0]).expect("valid");
        assert_eq!(sample_bilinear(&img, 1.0, 1.0), Some(11.0));
        assert_eq!(sample_bilinear(&img, 2.0, 1.0), Some(12.0));
        assert_eq!(sample_bilinear(&img, 0.5, 0.5), Some(5.5));
        assert_eq!(sample_bilinear(&img, 2.01, 0.0), None);
        assert_eq!(sample_bilinear(&img, -0.01, 0.0), None);
        assert_eq!(sample_bilinear(&img, f64::NAN, 0.0), None);
        let nan = Image::from_vec(2, 2, vec![f32::NAN, 1.0, 1.0, 1.0]).expect("valid");
        assert!(sample_bilinear(&nan, 0.5, 0.5).expect("inside").is_nan());
    }
}
