//! Deterministic depth corruption for robustness experiments: what a monocular depth network
//! gives instead of ground-truth depth, approximated as a per-frame global scale error plus
//! smooth, low-frequency relative noise,
//!
//! ```text
//! Z'(x, y) = s_k * (1 + n_k(x, y)) * Z(x, y),   s_k = 1 + e * u_k,   u_k ~ U(-1, 1)
//! n_k(x, y) = a * sum_j c_j cos(2 pi (f_j . (x / W, y / H)) + phi_j) / sqrt(J)
//! ```
//!
//! with `J = 4` random waves of 0.5-2 cycles per image and random phases. Everything is drawn
//! from a SplitMix64 stream seeded by `(seed, frame_index)`, so a run is reproducible and a
//! frame's corruption does not depend on which other frames were corrupted.

use crate::image::DepthImage;

/// Parameters of [`corrupt_depth`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthCorruption {
    /// Maximum per-frame relative scale error `e` (0.05 = up to +-5 %).
    pub scale_error: f64,
    /// Amplitude `a` of the smooth relative noise (0.02 = about 2 % RMS).
    pub smooth_noise: f64,
    /// Seed of the random stream.
    pub seed: u64,
}

impl Default for DepthCorruption {
    /// +-5 % per-frame scale and 2 % smooth noise, seed 0.
    fn default() -> Self {
        Self {
            scale_error: 0.05,
            smooth_noise: 0.02,
            seed: 0,
        }
    }
}

/// SplitMix64 (Steele et al. 2014): a tiny, well-mixed, seedable generator.
#[derive(Debug, Clone)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The scale factor `s_k` that [`corrupt_depth`] applies to frame `frame_index`.
pub fn frame_scale(params: &DepthCorruption, frame_index: usize) -> f64 {
    let mut rng = stream(params, frame_index);
    1.0 + params.scale_error * (2.0 * rng.uniform() - 1.0)
}

fn stream(params: &DepthCorruption, frame_index: usize) -> SplitMix64 {
    let mut rng =
        SplitMix64(params.seed ^ (frame_index as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
    rng.next_u64();
    rng
}

/// Corrupts `depth_m` in place for frame `frame_index`; NaN stays NaN.
pub fn corrupt_depth(depth_m: &mut DepthImage, frame_index: usize, params: &DepthCorruption) {
    const WAVES: usize = 4;
    let mut rng = stream(params, frame_index);
    let scale = 1.0 + params.scale_error * (2.0 * rng.uniform() - 1.0);
    let mut waves = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); WAVES];
    for w in &mut waves {
        let cycles = 0.5 + 1.5 * rng.uniform();
        let angle = std::f64::consts::TAU * rng.uniform();
        let phase = std::f64::consts::TAU * rng.uniform();
        let amplitude = 2.0 * rng.uniform() - 1.0;
        *w = (cycles * angle.cos(), cycles * angle.sin(), phase, amplitude);
    }
    let (width, height) = (depth_m.width() as f64, depth_m.height() as f64);
    let norm = params.smooth_noise / (WAVES as f64).sqrt();
    let w = depth_m.width() as usize;
    for (i, d) in depth_m.data_mut().iter_mut().enumerate() {
        if !d.is_finite() {
            continue;
        }
        let (x, y) = ((i % w) as f64 / width, (i / w) as f64 / height);
        let n: f64 = waves
            .iter()
            .map(|&(fx, fy, ph, a)| a * (std::f64::consts::TAU * (fx * x + fy * y) + ph).cos())
            .sum();
        *d = (*d as f64 * scale * (1.0 + norm * n)) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corruption_is_deterministic_bounded_and_smooth() {
        let params = DepthCorruption {
            scale_error: 0.05,
            smooth_noise: 0.02,
            seed: 42,
        };
        let mut depth = DepthImage::new(64, 48, 0.05);
        depth.set(3, 3, f32::NAN);
        let mut a = depth.clone();
        let mut b = depth.clone();
        corrupt_depth(&mut a, 7, &params);
        corrupt_depth(&mut b, 7, &params);
        assert_eq!(a.data().len(), b.data().len());
        assert!(
            a.data()
                .iter()
                .zip(b.data())
                .all(|(x, y)| x.to_bits() == y.to_bits())
        );
        assert!(a.get(3, 3).is_nan());
        let s = frame_scale(&params, 7);
        assert!((s - 1.0).abs() <= 0.05);
        for &v in a.data().iter().filter(|v| v.is_finite()) {
            // |n| <= a * sum |c_j| / sqrt(J) <= 2 a, so the relative error is bounded.
            let rel = v as f64 / (0.05 * s) - 1.0;
            assert!(rel.abs() <= 0.04 + 1e-6, "{rel}");
        }
        // Smooth: neighbouring pixels differ far less than the noise amplitude (at most 2
        // cycles per image, 64 px: a slope of 2 pi * 2 / 64 * 0.04 per pixel).
        for x in 10..63 {
            let d = (a.get(x, 20) - a.get(x - 1, 20)).abs() as f64 / 0.05;
            assert!(d < 0.01, "{d}");
        }
        // Different frames get different scales.
        let scales: Vec<f64> = (0..20).map(|k| frame_scale(&params, k)).collect();
        assert!(scales.iter().any(|&s| s > 1.02) && scales.iter().any(|&s| s < 0.98));
        let mut c = depth.clone();
        corrupt_depth(&mut c, 8, &params);
        assert!(c.get(10, 10) != a.get(10, 10));
    }
}
