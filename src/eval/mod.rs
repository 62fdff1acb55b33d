//! Evaluation against ground truth: trajectories (ATE, RPE), meshes (accuracy, completeness)
//! and, later, depth (Eigen metrics). Pure computation on values in memory.

pub mod consistency;
pub mod depth;
pub mod memory;
pub mod mesh;
pub mod perturb;
pub mod trajectory;

/// The median of values already sorted ascending (the mean of the two middle ones for an even
/// count); the caller handles the empty case.
pub(crate) fn median_sorted(v: &[f64]) -> f64 {
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The `q`-quantile (0 to 1) of sorted values, nearest rank; NaN when empty.
pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Sorts `v` and returns its median ([`median_sorted`]).
pub(crate) fn median_in_place(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    median_sorted(v)
}
