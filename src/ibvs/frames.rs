//! Rigid-body frame changes for twists.

use nalgebra::{Isometry3, Matrix3, Matrix6, Vector3, Vector6};

/// The skew-symmetric matrix [t]x with [t]x v = t x v.
pub fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

/// Adjoint of aT_b = (R, t): maps a twist (v, w) expressed in frame b to the
/// same rigid motion expressed in frame a: `Ad = [R, [t]x R ; 0, R]`.
pub fn adjoint(a_t_b: &Isometry3<f64>) -> Matrix6<f64> {
    let r = a_t_b.rotation.to_rotation_matrix().into_inner();
    let t = a_t_b.translation.vector;
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(skew(&t) * r));
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad
}

/// Expresses a twist given in frame b in frame a.
pub fn transform_twist(a_t_b: &Isometry3<f64>, twist_b: &Vector6<f64>) -> Vector6<f64> {
    adjoint(a_t_b) * twist_b
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion};
    use proptest::prelude::*;

    fn isometry() -> impl Strategy<Value = Isometry3<f64>> {
        (
            proptest::array::uniform3(-2.0..2.0f64),
            proptest::array::uniform3(-3.1..3.1f64),
        )
            .prop_map(|(t, r)| {
                Isometry3::from_parts(
                    Translation3::new(t[0], t[1], t[2]),
                    UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
                )
            })
    }

    proptest! {
        #[test]
        fn adjoint_of_inverse_is_inverse_of_adjoint(t in isometry()) {
            let lhs = adjoint(&t.inverse());
            let rhs = adjoint(&t).try_inverse().unwrap();
            prop_assert!((lhs - rhs).abs().max() < 1e-9);
        }

        #[test]
        fn adjoint_is_a_homomorphism(a in isometry(), b in isometry()) {
            let lhs = adjoint(&(a * b));
            let rhs = adjoint(&a) * adjoint(&b);
            prop_assert!((lhs - rhs).abs().max() < 1e-9);
        }

        // The velocity of a point rigidly attached to the moving frame must
        // be the same whichever frame the twist was written in.
        #[test]
        fn point_velocity_is_frame_independent(
            a_t_b in isometry(),
            v in proptest::array::uniform6(-1.0..1.0f64),
            p in proptest::array::uniform3(-1.0..1.0f64),
        ) {
            let twist_b = Vector6::from_row_slice(&v);
            let twist_a = transform_twist(&a_t_b, &twist_b);
            let p_b = Point3::new(p[0], p[1], p[2]);
            // Velocity of the point, in b: v + w x p.
            let vel_b = twist_b.fixed_rows::<3>(0) + twist_b.fixed_rows::<3>(3).cross(&p_b.coords);
            let p_a = a_t_b * p_b;
            let vel_a = twist_a.fixed_rows::<3>(0) + twist_a.fixed_rows::<3>(3).cross(&p_a.coords);
            let expected = a_t_b.rotation * vel_b;
            prop_assert!((vel_a - expected).norm() < 1e-9);
        }
    }

    #[test]
    fn skew_matches_cross_product() {
        let a = Vector3::new(1.0, -2.0, 0.5);
        let b = Vector3::new(0.3, 0.7, -1.1);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-12);
    }
}
