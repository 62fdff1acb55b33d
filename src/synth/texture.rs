//! Procedural tissue albedo: a pinkish-red base, low-frequency blotches, a fine mucosal
//! grain, and branching darker vessels, precomputed once into a periodic texture that the
//! shader samples bilinearly.
//!
//! The texture is periodic along both axes (value-noise lattices wrap, vessels are drawn
//! modulo the period), so a tube's circumference closes without a seam. Albedo is linear
//! reflectance in `[0, 1]` per channel; tone mapping happens in the shader.

use rayon::prelude::*;

use super::rng::{SplitMix64, hash, unit_f64};

/// A periodic RGB albedo texture over surface coordinates `(s, t)` in metres.
///
/// Texels are stored as 8-bit linear albedo in 8 x 8 tiles: a pixel row of an endoscope
/// image crosses texture rows at every step (around a tube), and tiles keep those reads in a
/// few cache lines, which made the shader three times faster than a row-major `f32` layout.
#[derive(Debug, Clone)]
pub struct AlbedoTexture {
    width: usize,
    height: usize,
    tiles_x: usize,
    texel_s_m: f64,
    texel_t_m: f64,
    data: Vec<[u8; 4]>,
}

/// Side of a texture tile, texels.
const TILE: usize = 8;

/// Linear albedo of healthy mucosa (salmon pink after gamma).
const BASE: [f32; 3] = [0.70, 0.24, 0.17];
/// How much a fully opaque vessel removes from each channel (red stays, green and blue go).
const VESSEL_ABSORPTION: [f32; 3] = [0.45, 0.80, 0.65];

/// Periodic value noise with `cells_s x cells_t` lattice cells over the unit square,
/// smoothstep-interpolated; values in `[0, 1)`.
fn value_noise(seed: u64, x: f64, y: f64, cells_s: u64, cells_t: u64) -> f64 {
    let fx = x * cells_s as f64;
    let fy = y * cells_t as f64;
    let (x0, y0) = (fx.floor(), fy.floor());
    let (ax, ay) = (fx - x0, fy - y0);
    let sx = ax * ax * (3.0 - 2.0 * ax);
    let sy = ay * ay * (3.0 - 2.0 * ay);
    let xi = (x0 as i64).rem_euclid(cells_s as i64) as u64;
    let yi = (y0 as i64).rem_euclid(cells_t as i64) as u64;
    let x1 = (xi + 1) % cells_s;
    let y1 = (yi + 1) % cells_t;
    let v = |a: u64, b: u64| unit_f64(hash(seed, &[a, b]));
    let top = v(xi, yi) + sx * (v(x1, yi) - v(xi, yi));
    let bottom = v(xi, y1) + sx * (v(x1, y1) - v(xi, y1));
    top + sy * (bottom - top)
}

impl AlbedoTexture {
    /// Generates the texture of a `size_s_m x size_t_m` periodic domain at about `texel_m`
    /// per texel (the exact texel sizes divide the periods).
    pub fn generate(seed: u64, size_s_m: f64, size_t_m: f64, texel_m: f64) -> Self {
        let width = ((size_s_m / texel_m).round() as usize).max(4);
        let height = ((size_t_m / texel_m).round() as usize).max(4);
        let (texel_s_m, texel_t_m) = (size_s_m / width as f64, size_t_m / height as f64);
        // Lattice cell counts for features of a given size, at least one cell per period.
        let cells = |feature_m: f64| {
            (
                ((size_s_m / feature_m).round() as u64).max(1),
                ((size_t_m / feature_m).round() as u64).max(1),
            )
        };
        let blotch = [cells(0.012), cells(0.005)];
        let hue = cells(0.02);
        let grain = [cells(0.0012), cells(0.0005)];
        let vessels = draw_vessels(seed, width, height, texel_s_m, texel_t_m);
        let mut rows = vec![[0u8; 4]; width * height];
        rows.par_chunks_mut(width).enumerate().for_each(|(j, row)| {
            let y = (j as f64 + 0.5) / height as f64;
            for (i, px) in row.iter_mut().enumerate() {
                let x = (i as f64 + 0.5) / width as f64;
                let b = 0.65 * value_noise(seed ^ 1, x, y, blotch[0].0, blotch[0].1)
                    + 0.35 * value_noise(seed ^ 2, x, y, blotch[1].0, blotch[1].1);
                let h = value_noise(seed ^ 3, x, y, hue.0, hue.1);
                let g = 0.6 * value_noise(seed ^ 4, x, y, grain[0].0, grain[0].1)
                    + 0.4 * value_noise(seed ^ 5, x, y, grain[1].0, grain[1].1);
                // Brightness: blotches +-22 %, grain +-10 %; hue: towards yellow or deep red.
                let brightness = (0.78 + 0.44 * b) * (0.9 + 0.2 * g);
                let warm = (h - 0.5) as f32 * 0.5;
                let base = [
                    BASE[0],
                    BASE[1] * (1.0 + warm),
                    BASE[2] * (1.0 - 0.6 * warm),
                ];
                let v = vessels[j * width + i];
                let c: [f32; 3] = std::array::from_fn(|k| {
                    (base[k] * brightness as f32 * (1.0 - v * VESSEL_ABSORPTION[k])).clamp(0.0, 1.0)
                });
                *px = [
                    (c[0] * 255.0 + 0.5) as u8,
                    (c[1] * 255.0 + 0.5) as u8,
                    (c[2] * 255.0 + 0.5) as u8,
                    0,
                ];
            }
        });
        let tiles_x = width.div_ceil(TILE);
        let tiles_y = height.div_ceil(TILE);
        let mut data = vec![[0u8; 4]; tiles_x * tiles_y * TILE * TILE];
        for j in 0..height {
            for i in 0..width {
                data[tiled_index(tiles_x, i, j)] = rows[j * width + i];
            }
        }
        Self {
            width,
            height,
            tiles_x,
            texel_s_m,
            texel_t_m,
            data,
        }
    }

    /// Bilinear albedo at `(s, t)` metres, wrapping both axes; texel centres sit at
    /// `(i + 0.5) * texel`.
    #[inline]
    pub fn sample(&self, s_m: f32, t_m: f32) -> [f32; 3] {
        let fx = s_m as f64 / self.texel_s_m - 0.5;
        let fy = t_m as f64 / self.texel_t_m - 0.5;
        if !(fx.is_finite() && fy.is_finite()) {
            return [0.0; 3];
        }
        // floor() without the libm call (texture coordinates are small).
        let floor = |v: f64| {
            let i = v as i64;
            if (i as f64) > v { i - 1 } else { i }
        };
        let (x0, y0) = (floor(fx), floor(fy));
        let (ax, ay) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
        let (w, h) = (self.width as i64, self.height as i64);
        // Integer division is slow: wrap by comparison in the common in-range case.
        let wrap = |i: i64, n: i64| {
            if (0..n).contains(&i) {
                i as usize
            } else {
                i.rem_euclid(n) as usize
            }
        };
        let xi = wrap(x0, w);
        let yi = wrap(y0, h);
        let x1 = if xi + 1 == self.width { 0 } else { xi + 1 };
        let y1 = if yi + 1 == self.height { 0 } else { yi + 1 };
        let p = |x: usize, y: usize| self.data[tiled_index(self.tiles_x, x, y)];
        let (a, b, c, d) = (p(xi, yi), p(x1, yi), p(xi, y1), p(x1, y1));
        std::array::from_fn(|k| {
            let (a, b, c, d) = (a[k] as f32, b[k] as f32, c[k] as f32, d[k] as f32);
            let top = a + ax * (b - a);
            let bottom = c + ax * (d - c);
            (top + ay * (bottom - top)) * (1.0 / 255.0)
        })
    }

    /// `(width, height)` in texels.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}

/// Index of texel `(x, y)` in the tiled layout.
#[inline]
fn tiled_index(tiles_x: usize, x: usize, y: usize) -> usize {
    (((y / TILE) * tiles_x + x / TILE) * TILE + y % TILE) * TILE + x % TILE
}

/// Draws branching vessel trees into an opacity map (0 = none, 1 = opaque vessel).
fn draw_vessels(
    seed: u64,
    width: usize,
    height: usize,
    texel_s_m: f64,
    texel_t_m: f64,
) -> Vec<f32> {
    let mut map = vec![0.0f32; width * height];
    let (size_s, size_t) = (width as f64 * texel_s_m, height as f64 * texel_t_m);
    let mut rng = SplitMix64::new(hash(seed, &[0x7e55e1]));
    // About one tree per 12 cm^2 of tissue.
    let trees = ((size_s * size_t / 12e-4).round() as usize).max(2);
    struct Branch {
        s: f64,
        t: f64,
        dir: f64,
        width_m: f64,
        opacity: f32,
        length_m: f64,
        depth: u32,
    }
    let mut stack: Vec<Branch> = Vec::new();
    for _ in 0..trees {
        stack.push(Branch {
            s: rng.uniform(0.0, size_s),
            t: rng.uniform(0.0, size_t),
            dir: rng.phase(),
            width_m: rng.uniform(0.35e-3, 0.9e-3),
            opacity: rng.uniform(0.55, 0.9) as f32,
            length_m: rng.uniform(0.02, 0.05),
            depth: 0,
        });
        while let Some(mut b) = stack.pop() {
            let step = 0.4e-3;
            let steps = (b.length_m / step) as usize;
            for _ in 0..steps {
                let (ns, nt) = (b.s + step * b.dir.cos(), b.t + step * b.dir.sin());
                stamp_segment(
                    &mut map,
                    width,
                    height,
                    texel_s_m,
                    texel_t_m,
                    (b.s, b.t),
                    (ns, nt),
                    b.width_m,
                    b.opacity,
                );
                b.s = ns;
                b.t = nt;
                b.dir += 0.12 * rng.normal();
                b.width_m *= 0.996;
                if b.depth < 3 && rng.next_f64() < 0.025 {
                    let side = if rng.next_f64() < 0.5 { -1.0 } else { 1.0 };
                    stack.push(Branch {
                        s: b.s,
                        t: b.t,
                        dir: b.dir + side * rng.uniform(0.4, 1.0),
                        width_m: b.width_m * rng.uniform(0.5, 0.8),
                        opacity: b.opacity * 0.85,
                        length_m: b.length_m * rng.uniform(0.3, 0.6),
                        depth: b.depth + 1,
                    });
                }
            }
        }
    }
    map
}

/// Adds a segment of a vessel with a smooth cross profile to the opacity map (max blend),
/// wrapping around both periods.
fn stamp_segment(
    map: &mut [f32],
    width: usize,
    height: usize,
    texel_s_m: f64,
    texel_t_m: f64,
    a: (f64, f64),
    b: (f64, f64),
    width_m: f64,
    opacity: f32,
) {
    let r = 0.5 * width_m + texel_s_m.max(texel_t_m);
    let (lo_s, hi_s) = (a.0.min(b.0) - r, a.0.max(b.0) + r);
    let (lo_t, hi_t) = (a.1.min(b.1) - r, a.1.max(b.1) + r);
    let (i0, i1) = (
        (lo_s / texel_s_m).floor() as i64,
        (hi_s / texel_s_m).ceil() as i64,
    );
    let (j0, j1) = (
        (lo_t / texel_t_m).floor() as i64,
        (hi_t / texel_t_m).ceil() as i64,
    );
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = (dx * dx + dy * dy).max(1e-18);
    for j in j0..=j1 {
        for i in i0..=i1 {
            let (ps, pt) = ((i as f64 + 0.5) * texel_s_m, (j as f64 + 0.5) * texel_t_m);
            let u = (((ps - a.0) * dx + (pt - a.1) * dy) / len2).clamp(0.0, 1.0);
            let (qs, qt) = (a.0 + u * dx - ps, a.1 + u * dy - pt);
            let d = (qs * qs + qt * qt).sqrt() / (0.5 * width_m);
            if d >= 1.3 {
                continue;
            }
            // A soft-edged tube profile: opaque in the middle, fading over the rim.
            let x = (d / 1.3).min(1.0);
            let v = opacity * (1.0 - x * x * (3.0 - 2.0 * x)) as f32;
            let idx = (j.rem_euclid(height as i64) as usize) * width
                + i.rem_euclid(width as i64) as usize;
            if v > map[idx] {
                map[idx] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn periodic_tinted_and_deterministic() {
        let a = AlbedoTexture::generate(3, 0.02, 0.01, 0.0002);
        let b = AlbedoTexture::generate(3, 0.02, 0.01, 0.0002);
        assert_eq!(a.data, b.data);
        // Periodic: sampling one period away gives the same value.
        let p = a.sample(0.0031, 0.0047);
        let q = a.sample(0.0031 + 0.02, 0.0047 - 0.01);
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-4);
        }
        // Reddish everywhere: red dominates green and blue in every texel.
        let (w, h) = a.size();
        for j in 0..h {
            for i in 0..w {
                let c = a.data[tiled_index(a.tiles_x, i, j)];
                assert!(c[0] > c[1] && c[0] > c[2], "texel ({i}, {j}) = {c:?}");
            }
        }
        let c = AlbedoTexture::generate(4, 0.02, 0.01, 0.0002);
        assert_ne!(a.data, c.data);
    }
}
