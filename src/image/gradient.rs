//! Central-difference image gradients.

use super::{GreyImage, ImageError};
use rayon::prelude::*;

/// `dst(x, y) = (src(x+1, y) - src(x-1, y)) / 2`, replicating the border pixel (the kernel
/// `[-0.5, 0, 0.5]` of kornia's `spatial_gradient(mode="diff")`, as the original uses).
pub fn gradient_x(src: &GreyImage, dst: &mut GreyImage) -> Result<(), ImageError> {
    dst.check_size("gradient x output", src.width(), src.height())?;
    let w = src.width() as usize;
    if w == 0 {
        return Ok(());
    }
    dst.data_mut()
        .par_chunks_mut(w)
        .zip(src.data().par_chunks(w))
        .for_each(|(out, row)| {
            if w == 1 {
                out[0] = 0.0;
                return;
            }
            out[0] = 0.5 * (row[1] - row[0]);
            for x in 1..w - 1 {
                out[x] = 0.5 * (row[x + 1] - row[x - 1]);
            }
            out[w - 1] = 0.5 * (row[w - 1] - row[w - 2]);
        });
    Ok(())
}

/// `dst(x, y) = (src(x, y+1) - src(x, y-1)) / 2`, replicating the border row.
pub fn gradient_y(src: &GreyImage, dst: &mut GreyImage) -> Result<(), ImageError> {
    dst.check_size("gradient y output", src.width(), src.height())?;
    let (w, h) = (src.width() as usize, src.height() as usize);
    if w == 0 || h == 0 {
        return Ok(());
    }
    let data = src.data();
    dst.data_mut()
        .par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, out)| {
            let up = &data[y.saturating_sub(1) * w..][..w];
            let down = &data[(y + 1).min(h - 1) * w..][..w];
            for x in 0..w {
                out[x] = 0.5 * (down[x] - up[x]);
            }
        });
    Ok(())
}

/// Both gradients at once.
pub fn gradients(
    src: &GreyImage,
    dst_x: &mut GreyImage,
    dst_y: &mut GreyImage,
) -> Result<(), ImageError> {
    gradient_x(src, dst_x)?;
    gradient_y(src, dst_y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    #[test]
    fn gradient_of_a_ramp() {
        // I = 3x + 2y: gradients 3 and 2 in the interior, half that at replicated borders.
        let (w, h) = (5u32, 4u32);
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| 3.0 * x as f32 + 2.0 * y as f32))
            .collect();
        let img = Image::from_vec(w, h, data).expect("valid");
        let mut gx = Image::new(w, h, 0.0);
        let mut gy = Image::new(w, h, 0.0);
        gradients(&img, &mut gx, &mut gy).expect("sizes");
        assert_eq!(gx.get(2, 1), 3.0);
        assert_eq!(gx.get(0, 1), 1.5);
        assert_eq!(gx.get(4, 1), 1.5);
        assert_eq!(gy.get(2, 2), 2.0);
        assert_eq!(gy.get(2, 0), 1.0);
        assert_eq!(gy.get(2, 3), 1.0);
        let mut bad = Image::new(1, 1, 0.0);
        assert!(gradient_x(&img, &mut bad).is_err());
    }
}
