//! Depth metrics of Eigen et al. (2014) as Monodepth2 and the EDaM paper compute them: per
//! image over the pixels whose ground truth is valid, then averaged over images.
//!
//! For an image with valid pixels `i` (ground truth within `(min, max)` and a finite
//! prediction), after optional per-image median scaling (`pred *= median(gt) / median(pred)`)
//! and clamping the prediction to `[min, max]`:
//!
//! ```text
//! abs_rel  = mean(|gt - pred| / gt)          sq_rel = mean((gt - pred)^2 / gt)
//! rmse     = sqrt(mean((gt - pred)^2))       rmse_log = sqrt(mean((ln gt - ln pred)^2))
//! delta_k  = mean(max(gt / pred, pred / gt) < 1.25^k),  k = 1, 2, 3
//! ```
//!
//! Depths are in millimetres here, as the endoscopy literature reports them, so `sq_rel` and
//! `rmse` are in mm. Pearson's correlation of prediction and ground truth is added as a
//! scale-free measure of structure.

use thiserror::Error;

/// Errors from depth evaluation.
#[derive(Debug, Error, PartialEq)]
pub enum DepthEvalError {
    /// Prediction and ground truth differ in size.
    #[error("prediction has {pred} pixels, ground truth {gt}")]
    SizeMismatch {
        /// Prediction pixels.
        pred: usize,
        /// Ground-truth pixels.
        gt: usize,
    },
    /// The valid range is empty or not finite.
    #[error("invalid depth range ({min_mm}, {max_mm}) mm")]
    Range {
        /// Lower bound.
        min_mm: f64,
        /// Upper bound.
        max_mm: f64,
    },
}

/// Per-image scaling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scaling {
    /// Use the prediction's metric scale as is (stereo-trained models).
    None,
    /// Multiply each prediction by `median(gt) / median(pred)` (monocular models).
    Median,
}

/// Evaluation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthEvalParams {
    /// Ground truth must exceed this, mm. Default 1.
    pub min_mm: f64,
    /// Ground truth must be below this, mm. Default 300.
    pub max_mm: f64,
    /// Per-image scaling. Default none.
    pub scaling: Scaling,
}

impl Default for DepthEvalParams {
    fn default() -> Self {
        Self {
            min_mm: 1.0,
            max_mm: 300.0,
            scaling: Scaling::None,
        }
    }
}

/// The metrics of one image (or their mean over images).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct DepthMetrics {
    /// Mean absolute relative error.
    pub abs_rel: f64,
    /// Mean squared relative error, mm.
    pub sq_rel_mm: f64,
    /// Root mean squared error, mm.
    pub rmse_mm: f64,
    /// RMSE of log depth.
    pub rmse_log: f64,
    /// Share with ratio below 1.25.
    pub delta1: f64,
    /// Share with ratio below 1.25^2.
    pub delta2: f64,
    /// Share with ratio below 1.25^3.
    pub delta3: f64,
    /// Pearson correlation of prediction and ground truth (before scaling; scale-free).
    pub pearson: f64,
    /// The median-scaling ratio applied (1 without scaling).
    pub scale_ratio: f64,
    /// Valid pixels evaluated.
    pub valid_pixels: usize,
}

fn median(values: &mut [f64]) -> f64 {
    super::median_in_place(values)
}

/// Metrics of one image, depths in mm (NaN = invalid). `None` when no pixel is valid.
pub fn evaluate_image(
    pred_mm: &[f32],
    gt_mm: &[f32],
    params: &DepthEvalParams,
) -> Result<Option<DepthMetrics>, DepthEvalError> {
    if pred_mm.len() != gt_mm.len() {
        return Err(DepthEvalError::SizeMismatch {
            pred: pred_mm.len(),
            gt: gt_mm.len(),
        });
    }
    if !(params.min_mm.is_finite() && params.max_mm.is_finite() && params.min_mm < params.max_mm) {
        return Err(DepthEvalError::Range {
            min_mm: params.min_mm,
            max_mm: params.max_mm,
        });
    }
    let (mut gt, mut pred): (Vec<f64>, Vec<f64>) = gt_mm
        .iter()
        .zip(pred_mm)
        .filter(|(g, p)| {
            let g = **g as f64;
            g > params.min_mm && g < params.max_mm && p.is_finite() && **p > 0.0
        })
        .map(|(g, p)| (*g as f64, *p as f64))
        .unzip();
    if gt.is_empty() {
        return Ok(None);
    }
    let pearson = pearson(&gt, &pred);
    let scale_ratio = match params.scaling {
        Scaling::None => 1.0,
        Scaling::Median => {
            let mut a = gt.clone();
            let mut b = pred.clone();
            median(&mut a) / median(&mut b)
        }
    };
    for p in &mut pred {
        *p = (*p * scale_ratio).clamp(params.min_mm, params.max_mm);
    }
    let n = gt.len() as f64;
    let mut m = DepthMetrics {
        pearson,
        scale_ratio,
        valid_pixels: gt.len(),
        ..Default::default()
    };
    let (mut se, mut sle) = (0.0, 0.0);
    for (g, p) in gt.iter_mut().zip(&pred) {
        let d = *g - p;
        m.abs_rel += d.abs() / *g;
        m.sq_rel_mm += d * d / *g;
        se += d * d;
        let dl = g.ln() - p.ln();
        sle += dl * dl;
        let ratio = (*g / p).max(p / *g);
        m.delta1 += (ratio < 1.25) as u8 as f64;
        m.delta2 += (ratio < 1.25 * 1.25) as u8 as f64;
        m.delta3 += (ratio < 1.25 * 1.25 * 1.25) as u8 as f64;
    }
    m.abs_rel /= n;
    m.sq_rel_mm /= n;
    m.rmse_mm = (se / n).sqrt();
    m.rmse_log = (sle / n).sqrt();
    m.delta1 /= n;
    m.delta2 /= n;
    m.delta3 /= n;
    Ok(Some(m))
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// The mean of per-image metrics (images with no valid pixel are skipped by the caller).
pub fn mean_metrics(per_image: &[DepthMetrics]) -> DepthMetrics {
    let n = per_image.len().max(1) as f64;
    let mut m = DepthMetrics::default();
    for x in per_image {
        m.abs_rel += x.abs_rel / n;
        m.sq_rel_mm += x.sq_rel_mm / n;
        m.rmse_mm += x.rmse_mm / n;
        m.rmse_log += x.rmse_log / n;
        m.delta1 += x.delta1 / n;
        m.delta2 += x.delta2 / n;
        m.delta3 += x.delta3 / n;
        m.pearson += x.pearson / n;
        m.scale_ratio += x.scale_ratio / n;
        m.valid_pixels += x.valid_pixels;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_case() {
        // gt 100, 200; pred 110, 180 (mm).
        let m = evaluate_image(
            &[110.0, 180.0],
            &[100.0, 200.0],
            &DepthEvalParams::default(),
        )
        .expect("ok")
        .expect("valid");
        assert!((m.abs_rel - 0.1).abs() < 1e-12); // (0.1 + 0.1) / 2
        assert!((m.sq_rel_mm - (100.0 / 100.0 + 400.0 / 200.0) / 2.0).abs() < 1e-12);
        assert!((m.rmse_mm - ((100.0f64 + 400.0) / 2.0).sqrt()).abs() < 1e-12);
        let l1 = (100.0f64).ln() - (110.0f64).ln();
        let l2 = (200.0f64).ln() - (180.0f64).ln();
        assert!((m.rmse_log - ((l1 * l1 + l2 * l2) / 2.0).sqrt()).abs() < 1e-12);
        assert_eq!((m.delta1, m.delta2, m.delta3), (1.0, 1.0, 1.0));
        assert!((m.pearson - 1.0).abs() < 1e-12);
    }

    #[test]
    fn median_scaling_removes_scale() {
        let gt = [50.0f32, 80.0, 120.0, 0.0, 400.0];
        let pred: Vec<f32> = gt.iter().map(|g| g * 3.0).collect();
        let p = DepthEvalParams {
            scaling: Scaling::Median,
            ..Default::default()
        };
        let m = evaluate_image(&pred, &gt, &p).expect("ok").expect("valid");
        assert!(m.abs_rel < 1e-7 && (m.scale_ratio - 1.0 / 3.0).abs() < 1e-7);
        // gt 0 and 400 mm are outside (1, 300): 3 valid pixels.
        assert_eq!(m.valid_pixels, 3);
        let none = evaluate_image(&pred, &gt, &DepthEvalParams::default())
            .expect("ok")
            .expect("v");
        // Unscaled: pred = 3 gt, clamped at 300 for gt = 120 -> |gt - pred| / gt = 2, 2, 1.5.
        assert!((none.abs_rel - (2.0 + 2.0 + 1.5) / 3.0).abs() < 1e-7);
        assert!(none.delta3 < 1e-12);
    }

    #[test]
    fn ratio_thresholds() {
        // Ratios 1.2, 1.5, 1.9, 2.5.
        let gt = [100.0f32; 4];
        let pred = [120.0f32, 150.0, 190.0, 250.0];
        let m = evaluate_image(&pred, &gt, &DepthEvalParams::default())
            .expect("ok")
            .expect("v");
        assert_eq!((m.delta1, m.delta2, m.delta3), (0.25, 0.5, 0.75));
    }

    #[test]
    fn invalid_inputs() {
        assert!(matches!(
            evaluate_image(&[1.0], &[1.0, 2.0], &DepthEvalParams::default()),
            Err(DepthEvalError::SizeMismatch { .. })
        ));
        let p = DepthEvalParams {
            min_mm: 5.0,
            max_mm: 5.0,
            ..Default::default()
        };
        assert!(evaluate_image(&[1.0], &[1.0], &p).is_err());
        let nothing =
            evaluate_image(&[f32::NAN], &[100.0], &DepthEvalParams::default()).expect("ok");
        assert!(nothing.is_none());
        let m = mean_metrics(&[
            DepthMetrics {
                abs_rel: 0.1,
                ..Default::default()
            },
            DepthMetrics {
                abs_rel: 0.3,
                ..Default::default()
            },
        ]);
        assert!((m.abs_rel - 0.2).abs() < 1e-12);
    }
}
