//! Least-squares rigid and similarity alignment of point sets (Umeyama, PAMI 1991).

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use thiserror::Error;

use super::Pose;

/// Errors from [`umeyama`].
#[derive(Debug, Error, PartialEq)]
pub enum AlignmentError {
    /// The two point sets differ in length.
    #[error("point sets differ in length: {source_len} source vs {target_len} target points")]
    LengthMismatch {
        /// Number of source points.
        source_len: usize,
        /// Number of target points.
        target_len: usize,
    },
    /// Fewer points than the alignment needs.
    #[error("alignment needs at least {needed} points, got {got}")]
    TooFewPoints {
        /// Minimum number of points.
        needed: usize,
        /// Number given.
        got: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {index} is not finite")]
    NonFinite {
        /// Index of the offending point.
        index: usize,
    },
    /// All source points coincide, so rotation and scale are undetermined.
    #[error("source points are degenerate (spread {spread_m2:e} m^2); rotation is undetermined")]
    Degenerate {
        /// Variance of the source points.
        spread_m2: f64,
    },
}

/// A similarity transform `p -> scale * rotation * p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Scale factor (1 for a rigid alignment).
    pub scale: f64,
    /// Rotation.
    pub rotation: UnitQuaternion<f64>,
    /// Translation.
    pub translation: Vector3<f64>,
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * p.coords * self.scale + self.translation)
    }

    /// Applies the transform to a pose `frame_from_camera`: the position is mapped as a point
    /// and the orientation is rotated (scale does not act on orientations).
    pub fn transform_pose(&self, pose: &Pose) -> Pose {
        let position = self.transform_point(&Point3::from(pose.translation.vector));
        Pose::from_parts(position.coords.into(), self.rotation * pose.rotation)
    }
}

/// Finds the similarity (`with_scale`) or rigid transform that maps `source[i]` onto
/// `target[i]` in the least-squares sense, minimising `sum |target - (s R source + t)|^2`.
///
/// Needs 3 points for a unique answer (fewer are rejected; collinear points still give a
/// minimiser, with the rotation about the line undetermined).
pub fn umeyama(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    with_scale: bool,
) -> Result<Sim3, AlignmentError> {
    if source.len() != target.len() {
        return Err(AlignmentError::LengthMismatch {
            source_len: source.len(),
            target_len: target.len(),
        });
    }
    let n = source.len();
    if n < 3 {
        return Err(AlignmentError::TooFewPoints { needed: 3, got: n });
    }
    for (i, (a, b)) in source.iter().zip(target).enumerate() {
        if !(a.coords.iter().all(|v| v.is_finite()) && b.coords.iter().all(|v| v.is_finite())) {
            return Err(AlignmentError::NonFinite { index: i });
        }
    }
    let inv_n = 1.0 / n as f64;
    let mean_src = source
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        * inv_n;
    let mean_dst = target
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        * inv_n;
    let mut cov = Matrix3::zeros();
    let mut var_src = 0.0;
    for (a, b) in source.iter().zip(target) {
        let da = a.coords - mean_src;
        let db = b.coords - mean_dst;
        cov += db * da.transpose();
        var_src += da.norm_squared();
    }
    cov *= inv_n;
    var_src *= inv_n;
    if var_src < 1e-24 {
        return Err(AlignmentError::Degenerate { spread_m2: var_src });
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(AlignmentError::Degenerate { spread_m2: var_src });
    };
    let mut s = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        s.z = -1.0;
    }
    let rotation = u * Matrix3::from_diagonal(&s) * v_t;
    let scale = if with_scale {
        svd.singular_values.dot(&s) / var_src
    } else {
        1.0
    };
    let rotation = Rotation3::from_matrix_unchecked(rotation);
    let translation = mean_dst - rotation * mean_src * scale;
    Ok(Sim3 {
        scale,
        rotation: UnitQuaternion::from_rotation_matrix(&rotation),
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::lie::{Vector6, se3_exp};
    use proptest::prelude::*;

    fn cloud() -> Vec<Point3<f64>> {
        (0..20)
            .map(|i| {
                let f = i as f64;
                Point3::new((f * 0.7).sin(), (f * 1.3).cos() * 0.5, f * 0.05)
            })
            .collect()
    }

    proptest! {
        #[test]
        fn recovers_a_known_similarity(
            w in proptest::array::uniform3(-1.5f64..1.5),
            t in proptest::array::uniform3(-1.0f64..1.0),
            s in 0.2f64..5.0,
        ) {
            let pose = se3_exp(&Vector6::new(w[0], w[1], w[2], t[0], t[1], t[2]));
            let src = cloud();
            let dst: Vec<_> = src
                .iter()
                .map(|p| Point3::from(pose.rotation * p.coords * s + pose.translation.vector))
                .collect();
            let sim = umeyama(&src, &dst, true).expect("aligns");
            prop_assert!((sim.scale - s).abs() < 1e-9 * s);
            prop_assert!(sim.rotation.angle_to(&pose.rotation) < 1e-9);
            prop_assert!((sim.translation - pose.translation.vector).norm() < 1e-9);
            let rigid = umeyama(&src, &src.iter().map(|p| pose * p).collect::<Vec<_>>(), false)
                .expect("aligns");
            prop_assert!((rigid.scale - 1.0).abs() < 1e-15);
            prop_assert!(rigid.rotation.angle_to(&pose.rotation) < 1e-9);
        }
    }

    #[test]
    fn rejects_bad_input() {
        let a = cloud();
        assert!(matches!(
            umeyama(&a[..2], &a[..2], true),
            Err(AlignmentError::TooFewPoints { .. })
        ));
        assert!(matches!(
            umeyama(&a[..5], &a[..4], true),
            Err(AlignmentError::LengthMismatch { .. })
        ));
        let same = vec![Point3::new(1.0, 1.0, 1.0); 5];
        assert!(matches!(
            umeyama(&same, &same, true),
            Err(AlignmentError::Degenerate { .. })
        ));
        let mut nan = a.clone();
        nan[3].x = f64::NAN;
        assert_eq!(
            umeyama(&nan, &a, false),
            Err(AlignmentError::NonFinite { index: 3 })
        );
    }

    #[test]
    fn never_returns_a_reflection() {
        // A mirrored target: the best proper rotation, not the reflection, must come back.
        let src = cloud();
        let dst: Vec<_> = src.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let sim = umeyama(&src, &dst, false).expect("aligns");
        let m = sim.rotation.to_rotation_matrix();
        assert!((m.matrix().determinant() - 1.0).abs() < 1e-12);
    }
}
