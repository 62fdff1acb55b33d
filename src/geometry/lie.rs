//! The rotation group SO(3) and the rigid-motion group SE(3).
//!
//! **Convention, the one used throughout edam.** A tangent vector of SE(3) is
//! `xi = [omega; upsilon]` (rotation first, then translation, as the original EDaM code orders
//! its parameters), with
//!
//! ```text
//! exp(xi) = [ Exp(omega)   J_l(omega) * upsilon ]
//!           [ 0            1                    ]
//! ```
//!
//! where `Exp` is Rodrigues' formula and `J_l` the left Jacobian of SO(3). Perturbations are
//! **left** multiplications, `T' = exp(delta) * T`, so a step of Gauss-Newton on a pose
//! `camera_from_world` moves it in the camera frame. Under this convention
//!
//! ```text
//! d(exp(delta) * p) / d(delta) at delta = 0  =  [ -[p]x   I3 ]          (3x6)
//! exp(Ad_T * xi) = T * exp(xi) * T^-1,   Ad_T = [ R      0 ]
//!                                              [ [t]x R R ]
//! exp(xi + d) ~ exp(J_l(xi) * d) * exp(xi)  for small d.
//! ```
//!
//! Formulas follow Barfoot, *State Estimation for Robotics* (2017), section 7.1, reordered
//! for rotation-first tangents.

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `b_from_a` in double precision.
pub type Pose = Isometry3<f64>;
/// A tangent vector of SE(3), `[omega; upsilon]`.
pub type Vector6 = nalgebra::Vector6<f64>;

/// Below this angle (radians) series expansions replace the closed forms.
const SMALL_ANGLE: f64 = 1e-5;

/// The skew-symmetric matrix `[v]x` with `[v]x * w = v x w`.
#[inline]
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The inverse of [`hat`]: the vector of a skew-symmetric matrix (the antisymmetric part of
/// any matrix).
#[inline]
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

/// SO(3) exponential (Rodrigues).
pub fn so3_exp(omega: &Vector3<f64>) -> Rotation3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let (a, b) = if theta < SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    Rotation3::from_matrix_unchecked(Matrix3::identity() + k * a + k * k * b)
}

/// SO(3) logarithm, the rotation vector with angle in `[0, pi]`.
pub fn so3_log(rotation: &Rotation3<f64>) -> Vector3<f64> {
    // The quaternion route is accurate at every angle, including near pi where the matrix
    // formula loses precision.
    let q = UnitQuaternion::from_rotation_matrix(rotation);
    let q = if q.w < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    };
    let v = q.imag();
    let s = v.norm();
    let w = q.w;
    if s < SMALL_ANGLE * 0.5 {
        // theta = 2 atan2(s, w) ~ 2 s / w
        return v * (2.0 / w) * (1.0 - s * s / (3.0 * w * w));
    }
    let theta = 2.0 * s.atan2(w);
    v * (theta / s)
}

/// The left Jacobian of SO(3): `J_l = I + (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2`.
pub fn so3_left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let (a, b) = if theta < SMALL_ANGLE {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    Matrix3::identity() + k * a + k * k * b
}

/// The inverse of [`so3_left_jacobian`].
pub fn so3_left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let c = if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let half = 0.5 * theta;
        (1.0 - half * half.cos() / half.sin()) / theta2
    };
    Matrix3::identity() - k * 0.5 + k * k * c
}

/// SE(3) exponential of `xi = [omega; upsilon]`.
///
/// ```
/// use edam::geometry::{Vector6, lie::{se3_exp, se3_log}};
/// // A quarter turn about z and 1 cm along x, in the rotation-first order.
/// let xi = Vector6::new(0.0, 0.0, std::f64::consts::FRAC_PI_2, 0.01, 0.0, 0.0);
/// let world_from_camera = se3_exp(&xi);
/// assert!((se3_log(&world_from_camera) - xi).norm() < 1e-12);
/// ```
pub fn se3_exp(xi: &Vector6) -> Pose {
    let omega = xi.fixed_rows::<3>(0).into_owned();
    let upsilon = xi.fixed_rows::<3>(3).into_owned();
    let rotation = so3_exp(&omega);
    let t = so3_left_jacobian(&omega) * upsilon;
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// `pose` with its rotation quaternion scaled back to unit norm. nalgebra takes a unit
/// quaternion's inverse as its conjugate, so a chain like `a * b.inverse() * c` multiplies
/// any norm error instead of cancelling it; poses that are composed again and again (the
/// tracker's frame moved by every graph correction) must be renormalised each time, or the
/// error grows geometrically (seen: unit quaternions of norm 1742 after 50 keyframes).
pub fn renormalised(mut pose: Pose) -> Pose {
    pose.rotation.renormalize();
    pose
}

/// SE(3) logarithm, `[omega; upsilon]`.
pub fn se3_log(pose: &Pose) -> Vector6 {
    let omega = so3_log(&pose.rotation.to_rotation_matrix());
    let upsilon = so3_left_jacobian_inverse(&omega) * pose.translation.vector;
    let mut xi = Vector6::zeros();
    xi.fixed_rows_mut::<3>(0).copy_from(&omega);
    xi.fixed_rows_mut::<3>(3).copy_from(&upsilon);
    xi
}

/// The adjoint of `pose`, `exp(Ad * xi) = pose * exp(xi) * pose^-1`.
pub fn se3_adjoint(pose: &Pose) -> Matrix6<f64> {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let t = pose.translation.vector;
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 0).copy_from(&(hat(&t) * r));
    ad
}

/// The left Jacobian of SE(3) for rotation-first tangents: `[[J_l, 0], [Q, J_l]]`,
/// `exp(xi + d) ~ exp(J * d) * exp(xi)`.
pub fn se3_left_jacobian(xi: &Vector6) -> Matrix6<f64> {
    let omega = xi.fixed_rows::<3>(0).into_owned();
    let upsilon = xi.fixed_rows::<3>(3).into_owned();
    let j = so3_left_jacobian(&omega);
    let q = se3_q(&omega, &upsilon);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&q);
    out
}

/// The inverse of [`se3_left_jacobian`]: `[[J_l^-1, 0], [-J_l^-1 Q J_l^-1, J_l^-1]]`, so that
/// `log(exp(d) * exp(xi)) ~ xi + J^-1 * d` for small `d`.
pub fn se3_left_jacobian_inverse(xi: &Vector6) -> Matrix6<f64> {
    let omega = xi.fixed_rows::<3>(0).into_owned();
    let upsilon = xi.fixed_rows::<3>(3).into_owned();
    let j_inv = so3_left_jacobian_inverse(&omega);
    let q = se3_q(&omega, &upsilon);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j_inv);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j_inv);
    out.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-(j_inv * q * j_inv)));
    out
}

/// Barfoot's `Q(rho, phi)` block of the SE(3) left Jacobian.
fn se3_q(phi: &Vector3<f64>, rho: &Vector3<f64>) -> Matrix3<f64> {
    let p = hat(phi);
    let r = hat(rho);
    let t2 = phi.norm_squared();
    let t = t2.sqrt();
    let (a, b, c) = if t < SMALL_ANGLE * 10.0 {
        (
            1.0 / 6.0 - t2 / 120.0,
            1.0 / 24.0 - t2 / 720.0,
            1.0 / 120.0 - t2 / 2520.0,
        )
    } else {
        let (s, co) = t.sin_cos();
        (
            (t - s) / (t2 * t),
            (t2 + 2.0 * co - 2.0) / (2.0 * t2 * t2),
            (2.0 * t - 3.0 * s + t * co) / (2.0 * t2 * t2 * t),
        )
    };
    let pr = p * r;
    let rp = r * p;
    let prp = pr * p;
    r * 0.5 + (pr + rp + prp) * a + (p * pr + rp * p - prp * 3.0) * b + (prp * p + p * prp) * c
}

/// `d(exp(delta) * p) / d(delta)` at `delta = 0`: `[-[p]x | I3]`, as 3 rows of 6.
#[inline]
pub fn exp_point_jacobian(p: &Vector3<f64>) -> [[f64; 6]; 3] {
    [
        [0.0, p.z, -p.y, 1.0, 0.0, 0.0],
        [-p.z, 0.0, p.x, 0.0, 1.0, 0.0],
        [p.y, -p.x, 0.0, 0.0, 0.0, 1.0],
    ]
}

/// Whether every component of a pose is finite.
pub fn pose_is_finite(pose: &Pose) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn vec3(max: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-max..max, -max..max, -max..max).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    fn tangent() -> impl Strategy<Value = Vector6> {
        // Angles up to ~2.7 rad: well inside (0, pi), where log is the inverse of exp.
        (vec3(1.55), vec3(0.5)).prop_map(|(w, v)| {
            let mut xi = Vector6::zeros();
            xi.fixed_rows_mut::<3>(0).copy_from(&w);
            xi.fixed_rows_mut::<3>(3).copy_from(&v);
            xi
        })
    }

    fn small_tangent() -> impl Strategy<Value = Vector6> {
        (vec3(1e-6), vec3(1e-6)).prop_map(|(w, v)| {
            let mut xi = Vector6::zeros();
            xi.fixed_rows_mut::<3>(0).copy_from(&w);
            xi.fixed_rows_mut::<3>(3).copy_from(&v);
            xi
        })
    }

    fn unit(i: usize) -> Vector6 {
        let mut e = Vector6::zeros();
        e[i] = 1.0;
        e
    }

    proptest! {
        #[test]
        fn hat_vee_round_trip(v in vec3(10.0)) {
            prop_assert!((vee(&hat(&v)) - v).norm() < 1e-12);
            let w = Vector3::new(0.3, -1.0, 2.0);
            prop_assert!((hat(&v) * w - v.cross(&w)).norm() < 1e-12);
        }

        #[test]
        fn so3_exp_log_round_trip(w in vec3(1.8)) {
            let r = so3_exp(&w);
            prop_assert!((r.matrix() * r.matrix().transpose() - Matrix3::identity()).norm() < 1e-12);
            prop_assert!((so3_log(&r) - w).norm() < 1e-9);
        }

        #[test]
        fn se3_exp_log_round_trip(xi in tangent()) {
            prop_assert!((se3_log(&se3_exp(&xi)) - xi).norm() < 1e-9);
        }

        #[test]
        fn se3_exp_log_round_trip_small(xi in small_tangent()) {
            prop_assert!((se3_log(&se3_exp(&xi)) - xi).norm() < 1e-15);
        }

        #[test]
        fn inverse_is_negated_tangent(xi in tangent()) {
            let t = se3_exp(&xi);
            let inv = se3_exp(&(-xi));
            prop_assert!((se3_log(&(t * inv))).norm() < 1e-9);
            prop_assert!((se3_log(&t.inverse()) + xi).norm() < 1e-9);
        }

        #[test]
        fn composition_is_associative(a in tangent(), b in tangent(), c in tangent()) {
            let (ta, tb, tc) = (se3_exp(&a), se3_exp(&b), se3_exp(&c));
            let p = Vector3::new(0.1, -0.2, 0.3);
            let left = ((ta * tb) * tc) * nalgebra::Point3::from(p);
            let right = (ta * (tb * tc)) * nalgebra::Point3::from(p);
            prop_assert!((left - right).norm() < 1e-12);
        }

        #[test]
        fn one_parameter_subgroup(xi in tangent(), s in 0.0f64..1.0) {
            let a = se3_exp(&(xi * s));
            let b = se3_exp(&(xi * (1.0 - s)));
            prop_assert!((se3_log(&(a * b)) - xi).norm() < 1e-9);
        }

        #[test]
        fn adjoint_conjugates(t in tangent(), xi in tangent()) {
            let pose = se3_exp(&t);
            let lhs = se3_exp(&(se3_adjoint(&pose) * xi));
            let rhs = pose * se3_exp(&xi) * pose.inverse();
            prop_assert!(se3_log(&(lhs.inverse() * rhs)).norm() < 1e-9);
        }

        #[test]
        fn so3_left_jacobian_matches_differences(w in vec3(1.5)) {
            // exp(w + h e) ~ Exp(J_l h e) Exp(w)
            let j = so3_left_jacobian(&w);
            let h = 1e-6;
            for i in 0..3 {
                let mut e = Vector3::zeros();
                e[i] = h;
                let plus = so3_exp(&(w + e)) * so3_exp(&w).inverse();
                let minus = so3_exp(&(w - e)) * so3_exp(&w).inverse();
                let numeric = (so3_log(&plus) - so3_log(&minus)) / (2.0 * h);
                prop_assert!((numeric - j.column(i)).norm() < 1e-6, "{numeric} vs {}", j.column(i));
            }
            prop_assert!((so3_left_jacobian_inverse(&w) * j - Matrix3::identity()).norm() < 1e-9);
        }

        #[test]
        fn se3_left_jacobian_matches_differences(xi in tangent()) {
            let j = se3_left_jacobian(&xi);
            let h = 1e-6;
            let base_inv = se3_exp(&xi).inverse();
            for i in 0..6 {
                let e = unit(i) * h;
                let plus = se3_log(&(se3_exp(&(xi + e)) * base_inv));
                let minus = se3_log(&(se3_exp(&(xi - e)) * base_inv));
                let numeric = (plus - minus) / (2.0 * h);
                prop_assert!((numeric - j.column(i)).norm() < 1e-6, "col {i}: {numeric} vs {}", j.column(i));
            }
        }

        #[test]
        fn se3_left_jacobian_inverse_inverts(xi in tangent()) {
            let product = se3_left_jacobian_inverse(&xi) * se3_left_jacobian(&xi);
            prop_assert!((product - Matrix6::identity()).norm() < 1e-9);
        }

        #[test]
        fn exp_point_jacobian_matches_differences(p in vec3(0.2), xi in tangent()) {
            let jac = exp_point_jacobian(&p);
            let pose = se3_exp(&xi);
            // At an arbitrary pose T: d(exp(d) T q)/dd = jac at p = T q.
            let q = pose.inverse() * nalgebra::Point3::from(p);
            let h = 1e-6;
            for i in 0..6 {
                let plus = (se3_exp(&(unit(i) * h)) * pose) * q;
                let minus = (se3_exp(&(unit(i) * -h)) * pose) * q;
                let numeric = (plus - minus) / (2.0 * h);
                for r in 0..3 {
                    prop_assert!((numeric[r] - jac[r][i]).abs() < 1e-7);
                }
            }
        }
    }

    #[test]
    fn log_near_pi_is_accurate() {
        let w = Vector3::new(0.0, 0.0, std::f64::consts::PI - 1e-9);
        assert!((so3_log(&so3_exp(&w)) - w).norm() < 1e-7);
    }
}
