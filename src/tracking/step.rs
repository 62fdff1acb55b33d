//! Layer 2 of the tracker: one Gauss-Newton linearisation as a pure function.
//!
//! For keyframe point `X_kf` (metres, keyframe camera frame) and the current estimate
//! `T = current_from_keyframe`, the warped point is `X = T X_kf` and its pixel `u = pi(X)`
//! with the camera of the current pyramid level. Each [`ResidualTerm`] turns `(X, u)` into a
//! residual `r` and its derivative `dr/dX`; the pose Jacobian follows from the **left**
//! perturbation `T <- exp(delta) T` of [`crate::geometry::lie`]:
//!
//! ```text
//! dX/d(delta) = [ -[X]x  I3 ]            (exp_point_jacobian)
//! dr/d(delta) = dr/dX [ -[X]x  I3 ] = [ (X x dr/dX)^T   (dr/dX)^T ]
//! ```
//!
//! The photometric term (Steinbrucker et al. 2011, Kerl et al. 2013) is
//! `r = I_cur(pi(T X_kf)) - (exp(a) I_kf + b)` with `dr/dX = grad I_cur(u) dpi/dX` and the
//! affine brightness parameters `(a, b)` of DSO (Engel et al. 2018): `dr/da = -exp(a) I_kf`,
//! `dr/db = -1`. The depth term (Kerl et al. 2015, dense RGB-D) is
//! `r = (Z_cur(pi(X)) - X_z) / sigma` with `dr/dX = (grad Z_cur dpi/dX - e_z^T) / sigma`.
//!
//! The parameter vector is `[omega (3); upsilon (3); a; b]`. Residuals are weighted by the
//! IRLS weight of each term's robust loss, and the normal equations `H = sum w J^T J`,
//! `b = sum w r J^T` are accumulated in `f64` per chunk of points (in parallel with rayon when
//! asked) and summed.

use nalgebra::{SMatrix, SVector, Vector3};
use rayon::prelude::*;

use crate::geometry::{PinholeCamera, Pose};

use super::config::RobustLoss;
use super::pyramid::KeyPoint;

/// Number of parameters: 6 pose + 2 affine brightness.
pub const PARAMS: usize = 8;
/// An 8x8 matrix of the normal equations.
pub type Matrix8 = SMatrix<f64, PARAMS, PARAMS>;
/// An 8-vector of parameters.
pub type Vector8 = SVector<f64, PARAMS>;

/// Points per work item of the parallel accumulation.
const CHUNK: usize = 512;

/// Which parameters a stage estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Dofs {
    /// `omega` only (the coarse rotation stage).
    Rotation,
    /// The 6 pose parameters.
    Pose,
    /// Pose plus affine brightness `(a, b)`.
    PoseAffine,
}

impl Dofs {
    /// Whether parameter `i` is estimated.
    #[inline]
    pub fn active(self, i: usize) -> bool {
        match self {
            Dofs::Rotation => i < 3,
            Dofs::Pose => i < 6,
            Dofs::PoseAffine => i < PARAMS,
        }
    }

    /// Number of estimated parameters.
    pub fn count(self) -> usize {
        match self {
            Dofs::Rotation => 3,
            Dofs::Pose => 6,
            Dofs::PoseAffine => 8,
        }
    }
}

/// Affine brightness: the current frame sees `exp(a) I_kf + b`.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct AffineBrightness {
    /// Log gain.
    pub log_gain: f64,
    /// Offset, grey levels.
    pub offset: f64,
}

/// One residual of a term and its derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TermResidual {
    /// The residual value (in the term's units; photometric: grey levels).
    pub residual: f64,
    /// `dr / dX`, X the point in the current camera frame.
    pub d_residual_d_point: Vector3<f64>,
    /// `dr / d(a, b)`.
    pub d_residual_d_affine: [f64; 2],
}

/// A residual term of the tracker; terms are summed in the cost. Implementations hold
/// borrowed current-frame data and must be cheap to evaluate (they run per point).
pub trait ResidualTerm: Sync {
    /// The residual of keyframe point `point` warped to `point_in_current` at pixel
    /// `uv_in_current` (current pyramid level), or `None` where the term has no data.
    fn evaluate(
        &self,
        point: &KeyPoint,
        point_in_current: &Vector3<f64>,
        uv_in_current: (f64, f64),
        affine: &AffineBrightness,
    ) -> Option<TermResidual>;

    /// The robust loss of this term.
    fn loss(&self) -> RobustLoss;
}

/// Bilinear lookup of `[v, dv/dx, dv/dy]` at `(x, y)`; `None` outside the image.
#[inline(always)]
fn sample3(data: &[[f32; 3]], w: usize, h: usize, x: f64, y: f64) -> Option<[f64; 3]> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) || w < 2 || h < 2 {
        return None;
    }
    let x0 = (x as usize).min(w - 2);
    let y0 = (y as usize).min(h - 2);
    let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let i = y0 * w + x0;
    let (p00, p01, p10, p11) = (data[i], data[i + 1], data[i + w], data[i + w + 1]);
    let w00 = (1.0 - ax) * (1.0 - ay);
    let w01 = ax * (1.0 - ay);
    let w10 = (1.0 - ax) * ay;
    let w11 = ax * ay;
    let f = |k: usize| (w00 * p00[k] + w01 * p01[k] + w10 * p10[k] + w11 * p11[k]) as f64;
    Some([f(0), f(1), f(2)])
}

/// The photometric term `r = I_cur(u) - (exp(a) I_kf + b)`.
#[derive(Debug, Clone, Copy)]
pub struct PhotometricTerm<'a> {
    /// `[I, dI/dx, dI/dy]` of the current level.
    pub packed: &'a [[f32; 3]],
    /// The current level's camera.
    pub camera: &'a PinholeCamera,
    /// Robust loss.
    pub loss: RobustLoss,
}

impl ResidualTerm for PhotometricTerm<'_> {
    #[inline]
    fn evaluate(
        &self,
        point: &KeyPoint,
        x: &Vector3<f64>,
        uv: (f64, f64),
        affine: &AffineBrightness,
    ) -> Option<TermResidual> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let [i, gx, gy] = sample3(self.packed, w, h, uv.0, uv.1)?;
        let gain = affine.log_gain.exp();
        let reference = point.intensity as f64;
        let r = i - (gain * reference + affine.offset);
        let zi = 1.0 / x.z;
        let gu = gx * self.camera.fx * zi;
        let gv = gy * self.camera.fy * zi;
        Some(TermResidual {
            residual: r,
            d_residual_d_point: Vector3::new(gu, gv, -(gu * x.x + gv * x.y) * zi),
            d_residual_d_affine: [-gain * reference, -1.0],
        })
    }

    fn loss(&self) -> RobustLoss {
        self.loss
    }
}

/// The depth term `r = (Z_cur(u) - X_z) / sigma`.
#[derive(Debug, Clone, Copy)]
pub struct DepthTerm<'a> {
    /// `[Z, dZ/dx, dZ/dy]` of the current level, metres (NaN invalid).
    pub packed_depth: &'a [[f32; 3]],
    /// The current level's camera.
    pub camera: &'a PinholeCamera,
    /// Metres per unit of residual (at `sigma_ref_m` when that is set).
    pub sigma_m: f64,
    /// When > 0, the depth noise grows with depth as stereo's does (`sigma_z ~ z^2 / (f B)`):
    /// `sigma(z) = sigma_m * max(1, (z / sigma_ref_m)^2)`. 0 = constant `sigma_m`.
    pub sigma_ref_m: f64,
    /// Robust loss (in units of `sigma_m`).
    pub loss: RobustLoss,
}

impl ResidualTerm for DepthTerm<'_> {
    #[inline]
    fn evaluate(
        &self,
        _point: &KeyPoint,
        x: &Vector3<f64>,
        uv: (f64, f64),
        _affine: &AffineBrightness,
    ) -> Option<TermResidual> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let [z, gx, gy] = sample3(self.packed_depth, w, h, uv.0, uv.1)?;
        if !(z.is_finite() && gx.is_finite() && gy.is_finite()) {
            return None;
        }
        let sigma = if self.sigma_ref_m > 0.0 {
            self.sigma_m * (z / self.sigma_ref_m).powi(2).max(1.0)
        } else {
            self.sigma_m
        };
        let s = 1.0 / sigma;
        let zi = 1.0 / x.z;
        let gu = gx * self.camera.fx * zi;
        let gv = gy * self.camera.fy * zi;
        Some(TermResidual {
            residual: (z - x.z) * s,
            d_residual_d_point: Vector3::new(
                gu * s,
                gv * s,
                (-(gu * x.x + gv * x.y) * zi - 1.0) * s,
            ),
            d_residual_d_affine: [0.0, 0.0],
        })
    }

    fn loss(&self) -> RobustLoss {
        self.loss
    }
}

/// The accumulated normal equations and statistics of one linearisation. Sums, not means:
/// the driver divides by `valid`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations {
    /// `H = sum w J^T J` (8x8, symmetric).
    pub hessian: Matrix8,
    /// `b = sum w r J^T`.
    pub gradient: Vector8,
    /// `sum rho(r)` over all terms.
    pub cost: f64,
    /// Residuals of the first (photometric) term.
    pub valid: usize,
    /// First-term residuals with `|r| < inlier threshold`.
    pub inliers: usize,
    /// `sum r^2` of the first term.
    pub sum_sq_residual: f64,
    /// Points projecting inside the image margin.
    pub in_view: usize,
    /// Sum over in-view points of the flow `|u_cur - u_kf|`, level-0 pixels.
    pub flow_sum_px: f64,
}

impl Default for NormalEquations {
    fn default() -> Self {
        Self {
            hessian: Matrix8::zeros(),
            gradient: Vector8::zeros(),
            cost: 0.0,
            valid: 0,
            inliers: 0,
            sum_sq_residual: 0.0,
            in_view: 0,
            flow_sum_px: 0.0,
        }
    }
}

impl std::ops::AddAssign for NormalEquations {
    fn add_assign(&mut self, o: Self) {
        self.hessian += o.hessian;
        self.gradient += o.gradient;
        self.cost += o.cost;
        self.valid += o.valid;
        self.inliers += o.inliers;
        self.sum_sq_residual += o.sum_sq_residual;
        self.in_view += o.in_view;
        self.flow_sum_px += o.flow_sum_px;
    }
}

impl NormalEquations {
    /// Mean cost `cost / valid` (infinite without residuals).
    pub fn mean_cost(&self) -> f64 {
        if self.valid == 0 {
            f64::INFINITY
        } else {
            self.cost / self.valid as f64
        }
    }

    /// Solves `(H + lambda diag(H)) dx = -b` over the active parameters; inactive ones get 0.
    /// `None` when the damped system is not positive definite or the step is not finite.
    pub fn solve(&self, dofs: Dofs, lambda: f64) -> Option<Vector8> {
        let mut a = self.hessian;
        let mut rhs = -self.gradient;
        for i in 0..PARAMS {
            if dofs.active(i) {
                a[(i, i)] *= 1.0 + lambda;
            } else {
                for j in 0..PARAMS {
                    a[(i, j)] = 0.0;
                    a[(j, i)] = 0.0;
                }
                a[(i, i)] = 1.0;
                rhs[i] = 0.0;
            }
        }
        let dx = a.cholesky()?.solve(&rhs);
        dx.iter().all(|v| v.is_finite()).then_some(dx)
    }

    /// Condition number of the Jacobi-scaled Hessian over the active parameters (unit-free:
    /// rotations in radians and translations in metres are made comparable). Infinite when a
    /// parameter is unobserved.
    pub fn condition(&self, dofs: Dofs) -> f64 {
        let n = dofs.count().min(6);
        let mut scaled = SMatrix::<f64, 6, 6>::identity();
        for i in 0..n {
            for j in 0..n {
                let (di, dj) = (self.hessian[(i, i)], self.hessian[(j, j)]);
                if !(di > 0.0 && dj > 0.0) {
                    return f64::INFINITY;
                }
                scaled[(i, j)] = self.hessian[(i, j)] / (di * dj).sqrt();
            }
        }
        let eig = scaled.symmetric_eigenvalues();
        let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
        for &e in eig.iter().take(6) {
            lo = lo.min(e);
            hi = hi.max(e);
        }
        if lo.is_nan() || lo <= 0.0 || !hi.is_finite() {
            f64::INFINITY
        } else {
            hi / lo
        }
    }
}

/// The inputs of [`linearise`] that do not change between iterations.
#[derive(Clone, Copy)]
pub struct StepInputs<'a> {
    /// The keyframe points warped at this level.
    pub points: &'a [KeyPoint],
    /// The current level's camera.
    pub camera: &'a PinholeCamera,
    /// Margin that projections must keep from the border, pixels of this level.
    pub margin_px: f64,
    /// Level-0 pixels per pixel of this level (`2^level`).
    pub level_scale: f64,
    /// Residual terms; the first is the photometric one that the statistics describe.
    pub terms: &'a [&'a dyn ResidualTerm],
    /// First-term residuals below this magnitude are inliers.
    pub inlier_residual: f64,
    /// Accumulate with rayon.
    pub parallel: bool,
}

/// One Gauss-Newton linearisation at `current_from_keyframe` and `affine`: the normal
/// equations of all terms and the statistics. Pure; allocation-free.
pub fn linearise(
    inputs: &StepInputs<'_>,
    current_from_keyframe: &Pose,
    affine: &AffineBrightness,
) -> NormalEquations {
    let rot = current_from_keyframe
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let t = current_from_keyframe.translation.vector;
    let chunk = |points: &[KeyPoint]| {
        let mut acc = NormalEquations::default();
        // Upper triangle accumulated in a flat array; mirrored once per chunk.
        let mut h = [0.0f64; PARAMS * (PARAMS + 1) / 2];
        let mut g = [0.0f64; PARAMS];
        let cam = inputs.camera;
        for p in points {
            let xk = Vector3::new(
                p.point_in_keyframe[0] as f64,
                p.point_in_keyframe[1] as f64,
                p.point_in_keyframe[2] as f64,
            );
            let x = rot * xk + t;
            if x.z.is_nan() || x.z <= 1e-6 {
                continue;
            }
            let zi = 1.0 / x.z;
            let u = cam.fx * x.x * zi + cam.cx;
            let v = cam.fy * x.y * zi + cam.cy;
            let m = inputs.margin_px;
            if !(u >= m
                && v >= m
                && u <= cam.width as f64 - 1.0 - m
                && v <= cam.height as f64 - 1.0 - m)
            {
                continue;
            }
            acc.in_view += 1;
            let (du, dv) = (
                u * inputs.level_scale - p.uv_level0[0] as f64,
                v * inputs.level_scale - p.uv_level0[1] as f64,
            );
            acc.flow_sum_px += (du * du + dv * dv).sqrt();
            for (k, term) in inputs.terms.iter().enumerate() {
                let Some(res) = term.evaluate(p, &x, (u, v), affine) else {
                    continue;
                };
                let (rho, weight, r_used) = term.loss().evaluate(res.residual);
                if !(rho.is_finite() && r_used.is_finite()) {
                    continue;
                }
                let a = res.d_residual_d_point;
                let omega = x.cross(&a);
                let j = [
                    omega.x,
                    omega.y,
                    omega.z,
                    a.x,
                    a.y,
                    a.z,
                    res.d_residual_d_affine[0],
                    res.d_residual_d_affine[1],
                ];
                acc.cost += rho;
                if k == 0 {
                    acc.valid += 1;
                    acc.sum_sq_residual += res.residual * res.residual;
                    if res.residual.abs() < inputs.inlier_residual {
                        acc.inliers += 1;
                    }
                }
                if weight == 0.0 {
                    continue;
                }
                let mut idx = 0;
                for r in 0..PARAMS {
                    let wj = weight * j[r];
                    g[r] += wj * r_used;
                    for c in r..PARAMS {
                        h[idx] += wj * j[c];
                        idx += 1;
                    }
                }
            }
        }
        let mut idx = 0;
        for r in 0..PARAMS {
            acc.gradient[r] = g[r];
            for c in r..PARAMS {
                acc.hessian[(r, c)] = h[idx];
                acc.hessian[(c, r)] = h[idx];
                idx += 1;
            }
        }
        acc
    };
    if inputs.parallel {
        inputs
            .points
            .par_chunks(CHUNK)
            .map(chunk)
            .reduce(NormalEquations::default, |mut a, b| {
                a += b;
                a
            })
    } else {
        let mut total = NormalEquations::default();
        for c in inputs.points.chunks(CHUNK) {
            total += chunk(c);
        }
        total
    }
}
