//! Run-time refinement of a keyframe's depth against what the map already knows.
//!
//! The network's depth is one view: its scale wanders from keyframe to keyframe (the
//! network's metric scale is learnt, and a frame that sees more of a far wall comes out
//! scaled differently), and the tracker and the map suffer from that jitter. Before a
//! keyframe is fused, its depth is compared with the map's depth rendered from the
//! keyframe's pose (`fusion::raycast`) where both exist, and a robust affine correction
//! `d' = scale * d + shift` (or scale alone) is fitted and applied. The map is the
//! weighted average of many keyframes, so each new keyframe is pulled to their consensus
//! instead of adding its own scale error.
//!
//! The fit: pairs `(d_i, r_i)` of the keyframe's and the map's depth; an initial scale
//! `median(r / d)`; then iteratively reweighted least squares with Huber weights (threshold
//! 1.5 robust sigmas, sigma from the median absolute residual) on `r - (scale d + shift)`.
//! Pixels where the two disagree by more than `gate_rel` of the depth after the initial
//! scale are left out (a fold seen for the first time, tissue that moved). A fit with too
//! few pairs, or whose scale leaves `[1 / max_scale_change, max_scale_change]`, is refused:
//! the depth is then used as the network gave it.

use crate::image::DepthImage;

/// The correction a fit may apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefineMode {
    /// No refinement.
    Off,
    /// `d' = scale * d`.
    Scale,
    /// `d' = scale * d + shift`.
    ScaleShift,
}

/// Settings of [`fit_to_reference`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineSettings {
    /// What to fit.
    pub mode: RefineMode,
    /// Fewer valid pairs than this: no correction.
    pub min_pairs: usize,
    /// Pairs that disagree by more than this fraction of the depth (after the initial scale)
    /// are left out.
    pub gate_rel: f64,
    /// Largest accepted scale change (and its inverse); beyond it the fit is refused.
    pub max_scale_change: f64,
    /// Largest accepted shift, metres.
    pub max_shift_m: f64,
}

impl Default for RefineSettings {
    fn default() -> Self {
        Self {
            mode: RefineMode::Off,
            min_pairs: 300,
            gate_rel: 0.15,
            max_scale_change: 1.5,
            max_shift_m: 0.01,
        }
    }
}

impl RefineSettings {
    /// Checks every field; the message names it.
    pub fn validate(&self) -> Result<(), String> {
        if self.min_pairs < 3 {
            return Err(format!(
                "min_pairs = {}: expected at least 3",
                self.min_pairs
            ));
        }
        if !(self.gate_rel.is_finite() && self.gate_rel > 0.0) {
            return Err(format!(
                "gate_rel = {}: expected a positive fraction",
                self.gate_rel
            ));
        }
        if !(self.max_scale_change.is_finite() && self.max_scale_change > 1.0) {
            return Err(format!(
                "max_scale_change = {}: expected a factor above 1",
                self.max_scale_change
            ));
        }
        if !(self.max_shift_m.is_finite() && self.max_shift_m >= 0.0) {
            return Err(format!(
                "max_shift_m = {}: expected metres >= 0",
                self.max_shift_m
            ));
        }
        Ok(())
    }
}

/// A fitted correction `d' = scale * d + shift_m`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DepthCorrection {
    /// Multiplies the depth.
    pub scale: f64,
    /// Added after scaling, metres.
    pub shift_m: f64,
    /// Pairs that entered the fit (after the gate).
    pub pairs: usize,
    /// Median `|r - d'|` over those pairs after the fit, metres.
    pub median_residual_m: f64,
}

/// Why no correction was applied.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum NoCorrection {
    /// Refinement is off.
    Off,
    /// Too little overlap with the map.
    TooFewPairs {
        /// Pairs found.
        pairs: usize,
    },
    /// The fitted scale or shift is out of bounds.
    OutOfBounds {
        /// The fitted scale.
        scale: f64,
        /// The fitted shift, metres.
        shift_m: f64,
    },
}

/// Fits the correction that brings `depth_m` to `reference_m` (both z-depth in metres, NaN
/// invalid, same size; the reference is typically sparse). Pure.
pub fn fit_to_reference(
    depth_m: &DepthImage,
    reference_m: &DepthImage,
    settings: &RefineSettings,
) -> Result<DepthCorrection, NoCorrection> {
    if settings.mode == RefineMode::Off {
        return Err(NoCorrection::Off);
    }
    if depth_m.size() != reference_m.size() {
        return Err(NoCorrection::TooFewPairs { pairs: 0 });
    }
    let valid = |z: f32| z.is_finite() && z > 0.0;
    let pairs: Vec<(f64, f64)> = depth_m
        .data()
        .iter()
        .zip(reference_m.data())
        .filter(|(d, r)| valid(**d) && valid(**r))
        .map(|(&d, &r)| (d as f64, r as f64))
        .collect();
    if pairs.len() < settings.min_pairs {
        return Err(NoCorrection::TooFewPairs { pairs: pairs.len() });
    }
    let mut ratios: Vec<f64> = pairs.iter().map(|(d, r)| r / d).collect();
    let scale0 = median(&mut ratios);
    let gated: Vec<(f64, f64)> = pairs
        .into_iter()
        .filter(|(d, r)| (r - scale0 * d).abs() <= settings.gate_rel * r)
        .collect();
    if gated.len() < settings.min_pairs {
        return Err(NoCorrection::TooFewPairs { pairs: gated.len() });
    }
    let (mut scale, mut shift) = (scale0, 0.0);
    let mut residuals: Vec<f64> = Vec::with_capacity(gated.len());
    for _ in 0..10 {
        residuals.clear();
        residuals.extend(gated.iter().map(|(d, r)| (r - (scale * d + shift)).abs()));
        let sigma = (1.4826 * median(&mut residuals)).max(1e-6);
        let threshold = 1.5 * sigma;
        // Weighted normal equations of r = scale d + shift (or r = scale d).
        let (mut sw, mut swd, mut swr, mut swdd, mut swdr) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (d, r) in &gated {
            let e = (r - (scale * d + shift)).abs();
            let w = if e <= threshold { 1.0 } else { threshold / e };
            sw += w;
            swd += w * d;
            swr += w * r;
            swdd += w * d * d;
            swdr += w * d * r;
        }
        let (new_scale, new_shift) = match settings.mode {
            RefineMode::ScaleShift => {
                let det = sw * swdd - swd * swd;
                if det.abs() < 1e-18 {
                    (swdr / swdd, 0.0)
                } else {
                    (
                        (sw * swdr - swd * swr) / det,
                        (swdd * swr - swd * swdr) / det,
                    )
                }
            }
            _ => (swdr / swdd, 0.0),
        };
        let converged = (new_scale - scale).abs() < 1e-7 && (new_shift - shift).abs() < 1e-8;
        scale = new_scale;
        shift = new_shift;
        if converged {
            break;
        }
    }
    let bounded = scale.is_finite()
        && shift.is_finite()
        && scale <= settings.max_scale_change
        && scale >= 1.0 / settings.max_scale_change
        && shift.abs() <= settings.max_shift_m;
    if !bounded {
        return Err(NoCorrection::OutOfBounds {
            scale,
            shift_m: shift,
        });
    }
    residuals.clear();
    residuals.extend(gated.iter().map(|(d, r)| (r - (scale * d + shift)).abs()));
    Ok(DepthCorrection {
        scale,
        shift_m: shift,
        pairs: gated.len(),
        median_residual_m: median(&mut residuals),
    })
}

/// Applies a correction in place (NaN stays NaN; a pixel the shift would make non-positive
/// becomes NaN).
pub fn apply(depth_m: &mut DepthImage, correction: &DepthCorrection) {
    let (s, t) = (correction.scale as f32, correction.shift_m as f32);
    for z in depth_m.data_mut() {
        if z.is_finite() {
            let v = s * *z + t;
            *z = if v > 0.0 { v } else { f32::NAN };
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let (_, m, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    *m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted surface's depth, 80x60.
    fn surface() -> DepthImage {
        let mut d = DepthImage::new(80, 60, 0.0);
        for y in 0..60 {
            for x in 0..80 {
                d.set(x, y, 0.05 + 0.0004 * x as f32 + 0.0002 * y as f32);
            }
        }
        d
    }

    fn settings(mode: RefineMode) -> RefineSettings {
        RefineSettings {
            mode,
            ..RefineSettings::default()
        }
    }

    #[test]
    fn recovers_scale_and_shift_despite_outliers_and_a_sparse_reference() {
        let truth = surface();
        // The keyframe's depth: 12 % too far and 1 mm short.
        let depth = truth.map(|z| (z + 0.001) / 1.12);
        let mut reference = DepthImage::new(80, 60, f32::NAN);
        for y in (0..60).step_by(2) {
            for x in (0..80).step_by(2) {
                // A fold the map has not seen yet: far off, must be gated out.
                let z = if x < 16 {
                    truth.get(x, y) * 1.5
                } else {
                    truth.get(x, y)
                };
                reference.set(x, y, z);
            }
        }
        let fit = fit_to_reference(&depth, &reference, &settings(RefineMode::ScaleShift))
            .expect("enough overlap");
        let mut corrected = depth.clone();
        apply(&mut corrected, &fit);
        let worst = truth
            .data()
            .iter()
            .zip(corrected.data())
            .map(|(t, c)| (t - c).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "worst error {worst} m after {fit:?}");
        // Scale alone gets the scale about right but cannot remove the shift.
        let scale_only = fit_to_reference(&depth, &reference, &settings(RefineMode::Scale))
            .expect("enough overlap");
        assert!((scale_only.scale - 1.12).abs() < 0.03, "{scale_only:?}");
        assert_eq!(scale_only.shift_m, 0.0);
    }

    #[test]
    fn refuses_without_overlap_or_when_off() {
        let depth = surface();
        let empty = DepthImage::new(80, 60, f32::NAN);
        assert_eq!(
            fit_to_reference(&depth, &empty, &settings(RefineMode::Scale)),
            Err(NoCorrection::TooFewPairs { pairs: 0 })
        );
        assert_eq!(
            fit_to_reference(&depth, &depth, &settings(RefineMode::Off)),
            Err(NoCorrection::Off)
        );
    }

    #[test]
    fn refuses_an_implausible_scale() {
        let depth = surface();
        let far = depth.map(|z| z * 2.0);
        let fit = fit_to_reference(&depth, &far, &settings(RefineMode::Scale));
        assert!(
            matches!(fit, Err(NoCorrection::OutOfBounds { .. })),
            "{fit:?}"
        );
    }
}
