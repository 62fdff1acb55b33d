//! Endo-Depth post-processing, pure: sigmoid disparity at the network's size to metric depth
//! at the frame's size.
//!
//! As the original `test_simple` (Monodepth2): the disparity is first upsampled bilinearly to
//! the frame size (`align_corners = False`), then `disp_to_depth`:
//!
//! ```text
//! scaled = 1 / max_depth + (1 / min_depth - 1 / max_depth) * disp      (network units)
//! depth  = metres_per_unit / scaled, clamped to saturation_m
//! ```
//!
//! With `min_depth = 0.1`, `max_depth = 100` and the Hamlyn stereo scale of 52.864 mm per unit
//! (Monodepth2 trains stereo with an imposed baseline of 0.1 units; Hamlyn's average baseline
//! is 5.2864 mm), and saturation at 300 mm.

use rayon::prelude::*;

use super::DepthError;
use crate::image::{DepthImage, ImageError, Mask, linear_taps};

/// Parameters of the disparity to depth conversion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthPostParams {
    /// Smallest depth the network can express, network units. Default 0.1.
    pub min_depth_units: f64,
    /// Largest depth the network can express, network units. Default 100.
    pub max_depth_units: f64,
    /// Metres per network unit. Default 0.052864 (Hamlyn stereo models).
    pub metres_per_unit: f64,
    /// Depth is clamped to this, metres (the original saturates at 300 mm). Default 0.3.
    pub saturation_m: f64,
}

impl Default for DepthPostParams {
    fn default() -> Self {
        Self {
            min_depth_units: 0.1,
            max_depth_units: 100.0,
            metres_per_unit: 0.052864,
            saturation_m: 0.3,
        }
    }
}

/// Monodepth2 stereo training imposes a baseline of 0.1 network units.
pub const TRAINING_BASELINE_UNITS: f64 = 0.1;

/// The metric scale of a stereo-trained model for a scope with this stereo baseline.
pub fn metres_per_unit_from_baseline(baseline_m: f64) -> f64 {
    baseline_m / TRAINING_BASELINE_UNITS
}

impl DepthPostParams {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), DepthError> {
        let checks: [(&'static str, f64, bool, &'static str); 4] = [
            (
                "min_depth_units",
                self.min_depth_units,
                self.min_depth_units > 0.0,
                "> 0",
            ),
            (
                "max_depth_units",
                self.max_depth_units,
                self.max_depth_units > self.min_depth_units,
                "> min_depth_units",
            ),
            (
                "metres_per_unit",
                self.metres_per_unit,
                self.metres_per_unit > 0.0,
                "> 0",
            ),
            (
                "saturation_m",
                self.saturation_m,
                self.saturation_m > 0.0,
                "> 0",
            ),
        ];
        for (name, value, ok, expected) in checks {
            if !(value.is_finite() && ok) {
                return Err(DepthError::Parameter {
                    name,
                    value,
                    expected,
                });
            }
        }
        Ok(())
    }

    /// Depth in metres of one disparity value.
    #[inline]
    pub fn depth_m(&self, disp: f32) -> f32 {
        let inv_max = 1.0 / self.max_depth_units;
        let inv_min = 1.0 / self.min_depth_units;
        let scaled = inv_max + (inv_min - inv_max) * disp as f64;
        ((self.metres_per_unit / scaled).min(self.saturation_m)) as f32
    }
}

/// Upsamples `disp` (`disp_width x disp_height`, row-major) to `depth_m`'s size with bilinear
/// interpolation (`align_corners = False`), converts it to metres and writes NaN where
/// `invalid` is set or the disparity is not finite. `invalid` must have `depth_m`'s size.
pub fn depth_from_disparity(
    disp: &[f32],
    disp_width: u32,
    disp_height: u32,
    params: &DepthPostParams,
    invalid: Option<&Mask>,
    depth_m: &mut DepthImage,
) -> Result<(), DepthError> {
    let expected = disp_width as usize * disp_height as usize;
    if disp.len() != expected || expected == 0 {
        return Err(DepthError::Image(ImageError::DataLength {
            expected,
            got: disp.len(),
            width: disp_width,
            height: disp_height,
        }));
    }
    if let Some(m) = invalid {
        m.check_size("invalid-pixel mask", depth_m.width(), depth_m.height())?;
    }
    params.validate()?;
    let (w, h) = (depth_m.width() as usize, depth_m.height() as usize);
    if w == 0 || h == 0 {
        return Ok(());
    }
    let sw = disp_width as usize;
    // Taps are the same for every row and column: computed once per call.
    let taps = linear_taps(sw, w);
    let row_taps = linear_taps(disp_height as usize, h);
    let mask = invalid.map(|m| m.data());
    depth_m
        .data_mut()
        .par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, out)| {
            let (y0, y1, wy) = row_taps[y];
            let r0 = &disp[y0 * sw..(y0 + 1) * sw];
            let r1 = &disp[y1 * sw..(y1 + 1) * sw];
            for (x, o) in out.iter_mut().enumerate() {
                if mask.is_some_and(|m| m[y * w + x]) {
                    *o = f32::NAN;
                    continue;
                }
                let (x0, x1, wx) = taps[x];
                let top = r0[x0] + wx * (r0[x1] - r0[x0]);
                let bottom = r1[x0] + wx * (r1[x1] - r1[x0]);
                let d = top + wy * (bottom - top);
                *o = if d.is_finite() {
                    params.depth_m(d)
                } else {
                    f32::NAN
                };
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    #[test]
    fn disp_to_depth_matches_the_original() {
        let p = DepthPostParams::default();
        // disp = 1 -> 0.1 units -> 5.2864 mm; disp = 0 -> 100 units, saturated at 0.3 m.
        assert!((p.depth_m(1.0) - 0.0052864).abs() < 1e-9);
        assert!((p.depth_m(0.0) - 0.3).abs() < 1e-9);
        // disp = 0.1: scaled = 0.01 + 0.999 = 1.009 units^-1 -> 52.864 / 1.009 mm.
        assert!((p.depth_m(0.1) as f64 - 0.052864 / 1.009).abs() < 1e-8);
        assert!((metres_per_unit_from_baseline(0.0052864) - 0.052864).abs() < 1e-12);
    }

    #[test]
    fn upsampling_is_align_corners_false() {
        // 2x1 disparity [0.2, 0.6] -> 4x1: output x maps to (x + 0.5) / 2 - 0.5 =
        // -0.25 (clamped 0), 0.25, 0.75, 1.25 (clamped to 1) -> 0.2, 0.3, 0.5, 0.6.
        let p = DepthPostParams::default();
        let mut out = Image::new(4, 1, 0.0f32);
        depth_from_disparity(&[0.2, 0.6], 2, 1, &p, None, &mut out).expect("ok");
        for (x, d) in [0.2f32, 0.3, 0.5, 0.6].iter().enumerate() {
            assert!((out.get(x as u32, 0) - p.depth_m(*d)).abs() < 1e-7, "x {x}");
        }
    }

    #[test]
    fn mask_and_bad_input() {
        let p = DepthPostParams::default();
        let mut out = Image::new(2, 2, 0.0f32);
        let mut mask = Image::new(2, 2, false);
        mask.set(0, 0, true);
        depth_from_disparity(&[0.5; 4], 2, 2, &p, Some(&mask), &mut out).expect("ok");
        assert!(out.get(0, 0).is_nan() && out.get(1, 1).is_finite());
        assert!(depth_from_disparity(&[0.5; 3], 2, 2, &p, None, &mut out).is_err());
        let wrong_mask = Image::new(3, 2, false);
        assert!(depth_from_disparity(&[0.5; 4], 2, 2, &p, Some(&wrong_mask), &mut out).is_err());
        let bad = DepthPostParams {
            metres_per_unit: 0.0,
            ..p
        };
        let err = depth_from_disparity(&[0.5; 4], 2, 2, &bad, None, &mut out).unwrap_err();
        assert!(err.to_string().contains("metres_per_unit"), "{err}");
        let nan_disp = [f32::NAN, 0.5, 0.5, 0.5];
        depth_from_disparity(&nan_disp, 2, 2, &p, None, &mut out).expect("ok");
        assert!(out.get(0, 0).is_nan());
    }
}
