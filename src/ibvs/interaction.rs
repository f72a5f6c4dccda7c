//! The point interaction matrix, s_dot = L v_c (DESIGN section 3).

use nalgebra::{SMatrix, Vector6};
use serde::{Deserialize, Serialize};

use super::features::{Corners, InteractionMatrix};
use super::IbvsError;

/// Which features and depths the interaction matrix is evaluated at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InteractionKind {
    /// L(s, Z): exact locally, the paper's choice.
    #[default]
    Current,
    /// L(s_d, Z_d): constant, cheap, poor far from the goal.
    Desired,
    /// (L(s, Z) + L(s_d, Z_d)) / 2: the best-behaved in practice (Malis).
    Mean,
}

impl std::str::FromStr for InteractionKind {
    type Err = IbvsError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "current" => Ok(Self::Current),
            "desired" => Ok(Self::Desired),
            "mean" => Ok(Self::Mean),
            other => Err(IbvsError::InvalidParameter(format!(
                "interaction kind '{other}' (expected current, desired or mean)"
            ))),
        }
    }
}

/// The 2x6 interaction matrix of one normalized point at depth z.
pub fn point_interaction(x: f64, y: f64, z: f64) -> Result<SMatrix<f64, 2, 6>, IbvsError> {
    if !(z.is_finite() && z > 0.0) {
        return Err(IbvsError::InvalidDepth(z));
    }
    if !(x.is_finite() && y.is_finite()) {
        return Err(IbvsError::NonFinite("feature point"));
    }
    let iz = 1.0 / z;
    Ok(SMatrix::<f64, 2, 6>::from_row_slice(&[
        -iz,
        0.0,
        x * iz,
        x * y,
        -(1.0 + x * x),
        y,
        0.0,
        -iz,
        y * iz,
        1.0 + y * y,
        -x * y,
        -x,
    ]))
}

/// The 8x6 interaction matrix of four points with a depth each.
pub fn interaction_matrix(points: &Corners, depths: &[f64; 4]) -> Result<InteractionMatrix, IbvsError> {
    let mut l = InteractionMatrix::zeros();
    for (i, (p, &z)) in points.iter().zip(depths.iter()).enumerate() {
        l.fixed_view_mut::<2, 6>(2 * i, 0)
            .copy_from(&point_interaction(p.x, p.y, z)?);
    }
    Ok(l)
}

/// The interaction matrix of the chosen kind.
pub fn interaction_of_kind(
    kind: InteractionKind,
    current: (&Corners, &[f64; 4]),
    desired: (&Corners, &[f64; 4]),
) -> Result<InteractionMatrix, IbvsError> {
    match kind {
        InteractionKind::Current => interaction_matrix(current.0, current.1),
        InteractionKind::Desired => interaction_matrix(desired.0, desired.1),
        InteractionKind::Mean => {
            Ok((interaction_matrix(current.0, current.1)? + interaction_matrix(desired.0, desired.1)?) * 0.5)
        }
    }
}

/// The image velocity of the point features under a camera twist.
pub fn feature_velocity(l: &InteractionMatrix, camera_twist: &Vector6<f64>) -> nalgebra::SVector<f64, 8> {
    l * camera_twist
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
    use proptest::prelude::*;

    fn project(p: &Point3<f64>) -> (f64, f64) {
        (p.x / p.z, p.y / p.z)
    }

    proptest! {
        // L v must be the time derivative of the projection of a static point
        // seen from a camera moving with twist v (expressed in the camera frame).
        #[test]
        fn matches_finite_difference_of_projection(
            xyz in (-1.0..1.0f64, -1.0..1.0f64, 0.5..4.0f64),
            v in proptest::array::uniform6(-1.0..1.0f64),
        ) {
            let point = Point3::new(xyz.0, xyz.1, xyz.2);
            let twist = Vector6::from_row_slice(&v);
            let (x, y) = project(&point);
            let l = point_interaction(x, y, point.z).unwrap();
            let predicted = l * twist;

            // Camera pose after dt under the twist: c0_T_c(dt) = exp(dt * twist).
            let dt = 1e-6;
            let lin = Vector3::new(v[0], v[1], v[2]) * dt;
            let ang = Vector3::new(v[3], v[4], v[5]) * dt;
            let motion = Isometry3::from_parts(Translation3::from(lin), UnitQuaternion::from_scaled_axis(ang));
            let moved = motion.inverse() * point;
            let (x1, y1) = project(&moved);
            // Central difference: also move by -dt.
            let motion_back = Isometry3::from_parts(Translation3::from(-lin), UnitQuaternion::from_scaled_axis(-ang));
            let moved_back = motion_back.inverse() * point;
            let (x0, y0) = project(&moved_back);
            let fd = [(x1 - x0) / (2.0 * dt), (y1 - y0) / (2.0 * dt)];
            prop_assert!((predicted[0] - fd[0]).abs() < 1e-5 * (1.0 + fd[0].abs()), "x: {} vs {}", predicted[0], fd[0]);
            prop_assert!((predicted[1] - fd[1]).abs() < 1e-5 * (1.0 + fd[1].abs()), "y: {} vs {}", predicted[1], fd[1]);
        }
    }

    #[test]
    fn bad_depth_is_rejected() {
        assert_eq!(point_interaction(0.0, 0.0, 0.0), Err(IbvsError::InvalidDepth(0.0)));
        assert!(point_interaction(0.0, 0.0, -1.0).is_err());
        assert!(point_interaction(0.0, 0.0, f64::NAN).is_err());
    }
}
