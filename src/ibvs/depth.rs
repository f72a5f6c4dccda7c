//! Depth of each corner from the target's known size: the planar pose of the
//! target from its four imaged corners (homography + orthonormalisation), in
//! pure Rust.

use nalgebra::{
    Isometry3, Matrix3, Point2, Point3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use super::features::Corners;
use super::IbvsError;

/// How the depth of each corner is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum DepthMode {
    /// The same depth for every corner (the desired depth, typically): cheap
    /// and robust, as in the paper.
    Fixed { depth: f64 },
    /// From the planar pose of a target of known size (metres); falls back to
    /// `fallback` when the pose cannot be recovered.
    TargetSize { width: f64, height: f64, fallback: f64 },
}

/// Corners of a `width` x `height` planar target in its own frame (origin at
/// the centre, x to its right, y down, z into the target), in the target's
/// order: top-left, top-right, bottom-right, bottom-left.
pub fn target_model_points(width: f64, height: f64) -> [Point3<f64>; 4] {
    let (hw, hh) = (0.5 * width, 0.5 * height);
    [
        Point3::new(-hw, -hh, 0.0),
        Point3::new(hw, -hh, 0.0),
        Point3::new(hw, hh, 0.0),
        Point3::new(-hw, hh, 0.0),
    ]
}

/// The homography H (h33 = 1) with `[x y 1]^T ~ H [X Y 1]^T` that maps
/// four plane points `from` onto `to` (a direct 8x8 solve); the planar
/// pose here and the print check of `perception::verify` share it.
pub fn homography_from_points(from: &[Point2<f64>; 4], to: &Corners) -> Result<Matrix3<f64>, IbvsError> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let (xm, ym) = (from[i].x, from[i].y);
        let (u, v) = (to[i].x, to[i].y);
        a.set_row(
            2 * i,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[xm, ym, 1.0, 0.0, 0.0, 0.0, -u * xm, -u * ym]),
        );
        a.set_row(
            2 * i + 1,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[0.0, 0.0, 0.0, xm, ym, 1.0, -v * xm, -v * ym]),
        );
        b[2 * i] = u;
        b[2 * i + 1] = v;
    }
    let h = a
        .lu()
        .solve(&b)
        .ok_or_else(|| IbvsError::DegenerateCorners("no homography maps the target onto these corners".into()))?;
    if !h.iter().all(|v| v.is_finite()) {
        return Err(IbvsError::NonFinite("homography"));
    }
    Ok(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0))
}

/// The homography of the target's model points (z = 0) onto the image.
fn homography(model: &[Point3<f64>; 4], image: &Corners) -> Result<Matrix3<f64>, IbvsError> {
    homography_from_points(&model.map(|p| Point2::new(p.x, p.y)), image)
}

/// Pose cT_t of a planar target of known size from its four corners in
/// normalized image coordinates (target frame as in [`target_model_points`]).
pub fn planar_target_pose(normalized: &Corners, width: f64, height: f64) -> Result<Isometry3<f64>, IbvsError> {
    if !(width.is_finite() && height.is_finite() && width > 0.0 && height > 0.0) {
        return Err(IbvsError::InvalidParameter(format!("target size {width} x {height} m")));
    }
    let model = target_model_points(width, height);
    let h = homography(&model, normalized)?;
    // H = s [r1 r2 t]; the scale makes r1 and r2 unit vectors.
    let h1: Vector3<f64> = h.column(0).into();
    let h2: Vector3<f64> = h.column(1).into();
    let h3: Vector3<f64> = h.column(2).into();
    let norm = 0.5 * (h1.norm() + h2.norm());
    if norm <= 1e-12 {
        return Err(IbvsError::DegenerateCorners("homography has no scale".into()));
    }
    // The target must lie in front of the camera: t.z > 0.
    let sign = if h3.z >= 0.0 { 1.0 } else { -1.0 };
    let scale = sign / norm;
    let r1 = h1 * scale;
    let r2 = h2 * scale;
    let t = h3 * scale;
    let r3 = r1.cross(&r2);
    let approx = Matrix3::from_columns(&[r1, r2, r3]);
    // Nearest rotation (polar decomposition by SVD).
    let svd = approx.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(IbvsError::NonFinite("pose SVD")),
    };
    let mut rotation = u * v_t;
    if rotation.determinant() < 0.0 {
        let mut d = Matrix3::identity();
        d[(2, 2)] = -1.0;
        rotation = u * d * v_t;
    }
    let pose = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
    );
    if !(t.iter().all(|v| v.is_finite()) && t.z > 0.0) {
        return Err(IbvsError::DegenerateCorners(
            "target is not in front of the camera".into(),
        ));
    }
    Ok(pose)
}

/// Depth Z (along the optical axis) of each corner.
pub fn corner_depths(normalized: &Corners, mode: &DepthMode) -> Result<[f64; 4], IbvsError> {
    match *mode {
        DepthMode::Fixed { depth } => {
            if !(depth.is_finite() && depth > 0.0) {
                return Err(IbvsError::InvalidDepth(depth));
            }
            Ok([depth; 4])
        }
        DepthMode::TargetSize {
            width,
            height,
            fallback,
        } => match planar_target_pose(normalized, width, height) {
            Ok(pose) => {
                let model = target_model_points(width, height);
                let depths = model.map(|p| (pose * p).z);
                if depths.iter().all(|z| z.is_finite() && *z > 0.0) {
                    Ok(depths)
                } else if fallback.is_finite() && fallback > 0.0 {
                    Ok([fallback; 4])
                } else {
                    Err(IbvsError::InvalidDepth(fallback))
                }
            }
            Err(_) if fallback.is_finite() && fallback > 0.0 => Ok([fallback; 4]),
            Err(e) => Err(e),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use proptest::prelude::*;

    fn project(pose: &Isometry3<f64>, width: f64, height: f64) -> Option<Corners> {
        let model = target_model_points(width, height);
        let mut out = [Point2::origin(); 4];
        for (o, p) in out.iter_mut().zip(model.iter()) {
            let q = pose * p;
            if q.z < 0.1 {
                return None;
            }
            *o = Point2::new(q.x / q.z, q.y / q.z);
        }
        Some(out)
    }

    proptest! {
        // The pose recovered from projected corners is the pose that
        // projected them.
        #[test]
        fn recovers_the_projecting_pose(
            t in (-0.5..0.5f64, -0.5..0.5f64, 0.5..4.0f64),
            r in (-0.6..0.6f64, -0.6..0.6f64, -3.1..3.1f64),
        ) {
            let pose = Isometry3::from_parts(
                Translation3::new(t.0, t.1, t.2),
                UnitQuaternion::from_euler_angles(r.0, r.1, r.2),
            );
            let corners = project(&pose, 0.3, 0.2).unwrap();
            let est = planar_target_pose(&corners, 0.3, 0.2).unwrap();
            prop_assert!((est.translation.vector - pose.translation.vector).norm() < 1e-6);
            prop_assert!(est.rotation.angle_to(&pose.rotation) < 1e-6);
            let depths = corner_depths(&corners, &DepthMode::TargetSize { width: 0.3, height: 0.2, fallback: 1.0 }).unwrap();
            for (z, p) in depths.iter().zip(target_model_points(0.3, 0.2).iter()) {
                prop_assert!((z - (pose * p).z).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn fixed_depth_is_validated() {
        let c = [Point2::origin(); 4];
        assert!(corner_depths(&c, &DepthMode::Fixed { depth: -1.0 }).is_err());
        assert_eq!(corner_depths(&c, &DepthMode::Fixed { depth: 0.7 }).unwrap(), [0.7; 4]);
    }

    #[test]
    fn degenerate_corners_fall_back() {
        let c = [Point2::origin(); 4];
        let mode = DepthMode::TargetSize {
            width: 0.3,
            height: 0.2,
            fallback: 0.7,
        };
        assert_eq!(corner_depths(&c, &mode).unwrap(), [0.7; 4]);
        let no_fallback = DepthMode::TargetSize {
            width: 0.3,
            height: 0.2,
            fallback: f64::NAN,
        };
        assert!(corner_depths(&c, &no_fallback).is_err());
    }
}
