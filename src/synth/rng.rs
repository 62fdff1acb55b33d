//! A tiny deterministic pseudo-random number generator (SplitMix64, Steele, Lea and Flood,
//! *Fast splittable pseudorandom number generators*, OOPSLA 2014).
//!
//! It is written out here instead of taken from a crate so that a given seed produces the
//! same scene, trajectory and noise forever, whatever crate versions the build resolves.

/// SplitMix64: a 64-bit state advanced by a Weyl increment and scrambled by a mixer.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

/// The SplitMix64 output mixer, also a good 64-bit hash.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hashes a seed and a few integers into one well-mixed 64-bit value (for per-row or
/// per-lattice-point streams that must not depend on evaluation order).
#[inline]
pub fn hash(seed: u64, parts: &[u64]) -> u64 {
    let mut h = mix64(seed ^ 0x9E37_79B9_7F4A_7C15);
    for &p in parts {
        h = mix64(h ^ p.wrapping_mul(0xD6E8_FEB8_6659_FD93));
    }
    h
}

/// A uniform value in `[0, 1)` from the top 53 bits of `bits`.
#[inline]
pub fn unit_f64(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl SplitMix64 {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    /// Uniform in `[0, 1)`.
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        unit_f64(self.next_u64())
    }

    /// Uniform in `[lo, hi)`.
    #[inline]
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// A random phase in `[0, 2 pi)`.
    #[inline]
    pub fn phase(&mut self) -> f64 {
        self.uniform(0.0, std::f64::consts::TAU)
    }

    /// Two independent standard normal values (Box-Muller).
    #[inline]
    pub fn normal_pair(&mut self) -> (f64, f64) {
        // 1 - u lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        (r * c, r * s)
    }

    /// One standard normal value.
    #[inline]
    pub fn normal(&mut self) -> f64 {
        self.normal_pair().0
    }
}

/// Entries of [`NormalTable`].
const NORMAL_TABLE: usize = 4096;

/// The standard normal quantile function (inverse CDF), Acklam's rational approximation
/// (relative error below 1.2e-9 over (0, 1)).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p <= 0.0 {
        f64::NEG_INFINITY
    } else if p >= 1.0 {
        f64::INFINITY
    } else if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Fast Gaussian samples for sensor noise: the quantile function tabulated at 4096 points
/// and interpolated linearly, fed with 21-bit uniforms (three samples per 64 random bits).
/// The distribution is the normal one truncated at +-3.5 sigma (the table's outermost
/// points), which a sensor-noise model does not miss; it is ten times cheaper than
/// Box-Muller.
#[derive(Debug, Clone)]
pub struct NormalTable {
    table: Vec<f32>,
}

impl Default for NormalTable {
    fn default() -> Self {
        let n = NORMAL_TABLE;
        let table = (0..=n)
            .map(|i| normal_quantile((i as f64 + 0.5) / (n as f64 + 1.0)) as f32)
            .collect();
        Self { table }
    }
}

impl NormalTable {
    /// Three standard normal samples from 64 random bits.
    #[inline]
    pub fn three(&self, bits: u64) -> [f32; 3] {
        let n = NORMAL_TABLE as u64;
        std::array::from_fn(|k| {
            let u = (bits >> (21 * k)) & 0x1F_FFFF;
            // The top 12 of the 21 bits index the table, the other 9 interpolate.
            let i = (u >> 9).min(n - 1) as usize;
            let a = (u & 0x1FF) as f32 * (1.0 / 512.0);
            self.table[i] + a * (self.table[i + 1] - self.table[i])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frozen_stream_and_moments() {
        // Frozen values: SplitMix64 from seed 0 (the reference implementation's first output).
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        let mut r = SplitMix64::new(7);
        let n = 20_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n / 2 {
            let (a, b) = r.normal_pair();
            s += a + b;
            s2 += a * a + b * b;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        // Standard errors: 1/sqrt(n) = 0.007 for the mean, sqrt(2/n) = 0.01 for the variance.
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
        assert_ne!(hash(1, &[2, 3]), hash(1, &[3, 2]));
        // The tabulated sampler has unit variance up to the truncation at 3.5 sigma (which
        // removes 0.05 % of the mass and 0.6 % of the variance).
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-6);
        let t = NormalTable::default();
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for _ in 0..n / 3 {
            for v in t.three(r.next_u64()) {
                s += v as f64;
                s2 += (v * v) as f64;
            }
        }
        let m = n / 3 * 3;
        let mean = s / m as f64;
        let var = s2 / m as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
    }
}
