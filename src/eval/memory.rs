//! Whether a process's resident memory grows over a long run (a soak), from samples taken at
//! a fixed period: growth between the start and the end of the run after its warm-up, and
//! the trend, both robust to the transient swings of a working set (meshing, snapshots).

use serde::Serialize;

use super::{median_in_place, percentile};

/// The memory trend of one process over a run, MB.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MemoryTrend {
    /// Median of the first tenth of the samples after the warm-up.
    pub early_median_mb: f64,
    /// Median of the last tenth of the run.
    pub late_median_mb: f64,
    /// `late_median_mb - early_median_mb`: what a soak's "growth" means here.
    pub growth_mb: f64,
    /// Least-squares slope over the samples after the warm-up, MB per minute.
    pub slope_mb_per_min: f64,
    /// 5th and 95th percentiles after the warm-up (the swing of the working set).
    pub p5_mb: f64,
    /// See `p5_mb`.
    pub p95_mb: f64,
    /// The median of each whole minute of the run, warm-up included (a map that fills to its
    /// bound, then stays there, shows as a rise and a plateau).
    pub minute_medians_mb: Vec<f64>,
}

/// The trend of `samples_mb`, one every `period_s`, after the first `warmup_fraction` of
/// them. `None` with fewer than 20 samples after the warm-up (a tenth would be one sample).
pub fn memory_trend(
    samples_mb: &[f64],
    period_s: f64,
    warmup_fraction: f64,
) -> Option<MemoryTrend> {
    let skip = ((samples_mb.len() as f64) * warmup_fraction.clamp(0.0, 0.9)) as usize;
    let kept = &samples_mb[skip.min(samples_mb.len())..];
    let n = kept.len();
    if n < 20 || period_s.is_nan() || period_s <= 0.0 {
        return None;
    }
    let tenth = n / 10;
    let early_median_mb = median_in_place(&mut kept[..tenth].to_vec());
    let late_median_mb = median_in_place(&mut kept[n - tenth..].to_vec());
    // Least squares of value on time (minutes).
    let t = |i: usize| i as f64 * period_s / 60.0;
    let mean_t = (0..n).map(t).sum::<f64>() / n as f64;
    let mean_v = kept.iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, v) in kept.iter().enumerate() {
        sxy += (t(i) - mean_t) * (v - mean_v);
        sxx += (t(i) - mean_t).powi(2);
    }
    let mut sorted = kept.to_vec();
    sorted.sort_by(f64::total_cmp);
    let per_minute = ((60.0 / period_s).round() as usize).max(1);
    let minute_medians_mb = samples_mb
        .chunks_exact(per_minute)
        .map(|c| median_in_place(&mut c.to_vec()))
        .collect();
    Some(MemoryTrend {
        minute_medians_mb,
        early_median_mb,
        late_median_mb,
        growth_mb: late_median_mb - early_median_mb,
        slope_mb_per_min: sxy / sxx,
        p5_mb: percentile(&sorted, 0.05),
        p95_mb: percentile(&sorted, 0.95),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_swinging_series_has_no_growth_and_a_ramp_has_its_slope() {
        // 10 minutes at 1 Hz: 300 MB with a 200 MB spike every 30 s (a snapshot, a re-mesh).
        let flat: Vec<f64> = (0..600)
            .map(|i| if i % 30 < 3 { 500.0 } else { 300.0 })
            .collect();
        let f = memory_trend(&flat, 1.0, 0.2).unwrap();
        assert_eq!(f.growth_mb, 0.0);
        assert!(f.slope_mb_per_min.abs() < 1.0, "{f:?}");
        assert_eq!((f.p5_mb, f.p95_mb), (300.0, 500.0));
        assert_eq!(f.minute_medians_mb, vec![300.0; 10]);
        // A leak of 10 MB a minute under the same spikes.
        let leak: Vec<f64> = flat
            .iter()
            .enumerate()
            .map(|(i, v)| v + i as f64 / 6.0)
            .collect();
        let l = memory_trend(&leak, 1.0, 0.2).unwrap();
        assert!((l.slope_mb_per_min - 10.0).abs() < 1.0, "{l:?}");
        assert!((l.growth_mb - 72.0).abs() < 3.0, "{l:?}");
        // Too short after the warm-up; a bad period.
        assert!(memory_trend(&flat[..20], 1.0, 0.2).is_none());
        assert!(memory_trend(&flat, 0.0, 0.2).is_none());
    }
}
