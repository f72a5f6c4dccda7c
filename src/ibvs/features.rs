//! Point features: the four target corners in normalized coordinates, in the
//! target's own order (printed top-left first, then clockwise).

use nalgebra::{Point2, SMatrix, SVector};

use super::camera::PinholeCamera;
use super::IbvsError;

/// Four image points in the target's own order.
pub type Corners = [Point2<f64>; 4];

/// The feature vector s in R^8: (x1, y1, ..., x4, y4).
pub type FeatureVector = SVector<f64, 8>;

/// The interaction matrix of four points, 8x6.
pub type InteractionMatrix = SMatrix<f64, 8, 6>;

/// Stacks four normalized points into s.
pub fn feature_vector(points: &Corners) -> FeatureVector {
    let mut s = FeatureVector::zeros();
    for (i, p) in points.iter().enumerate() {
        s[2 * i] = p.x;
        s[2 * i + 1] = p.y;
    }
    s
}

/// Converts pixel corners to normalized ones.
pub fn normalize_corners(camera: &PinholeCamera, pixels: &Corners) -> Corners {
    pixels.map(|p| camera.pixel_to_normalized(p))
}

/// Converts normalized corners to pixels.
pub fn corners_to_pixels(camera: &PinholeCamera, normalized: &Corners) -> Corners {
    normalized.map(|p| camera.normalized_to_pixel(p))
}

/// Signed area of the quadrilateral (shoelace formula). Positive for the
/// target's clockwise order in image coordinates (y down).
pub fn signed_area(points: &Corners) -> f64 {
    let mut area = 0.0;
    for i in 0..4 {
        let a = points[i];
        let b = points[(i + 1) % 4];
        area += a.x * b.y - b.x * a.y;
    }
    0.5 * area
}

/// Whether the quadrilateral is strictly convex with a consistent winding.
pub fn is_convex(points: &Corners) -> bool {
    let mut sign = 0.0;
    for i in 0..4 {
        let a = points[i];
        let b = points[(i + 1) % 4];
        let c = points[(i + 2) % 4];
        let cross = (b.x - a.x) * (c.y - b.y) - (b.y - a.y) * (c.x - b.x);
        if cross.abs() < 1e-15 {
            return false;
        }
        if sign == 0.0 {
            sign = cross.signum();
        } else if cross.signum() != sign {
            return false;
        }
    }
    true
}

/// Checks that corners are finite and form a non-degenerate convex
/// quadrilateral. `min_area` is in the units of the points.
pub fn validate_corners(points: &Corners, min_area: f64) -> Result<(), IbvsError> {
    if !points.iter().all(|p| p.x.is_finite() && p.y.is_finite()) {
        return Err(IbvsError::NonFinite("corners"));
    }
    let area = signed_area(points).abs();
    if area <= min_area {
        return Err(IbvsError::DegenerateCorners(format!(
            "quadrilateral area {area:.3e} is below {min_area:.3e}"
        )));
    }
    if !is_convex(points) {
        return Err(IbvsError::DegenerateCorners(
            "quadrilateral is not convex (corners crossed or collinear)".into(),
        ));
    }
    Ok(())
}

/// The rotation-invariant ||e|| used in the plots: the Euclidean norm of
/// e = s_d - s in normalized coordinates.
pub fn error_vector(current: &Corners, desired: &Corners) -> FeatureVector {
    feature_vector(desired) - feature_vector(current)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Corners {
        [
            Point2::new(-1.0, -1.0),
            Point2::new(1.0, -1.0),
            Point2::new(1.0, 1.0),
            Point2::new(-1.0, 1.0),
        ]
    }

    #[test]
    fn clockwise_in_image_has_positive_area() {
        assert!((signed_area(&square()) - 4.0).abs() < 1e-12);
        assert!(is_convex(&square()));
    }

    #[test]
    fn crossed_corners_are_rejected() {
        let mut c = square();
        c.swap(1, 2);
        assert!(validate_corners(&c, 1e-9).is_err());
    }

    #[test]
    fn collinear_corners_are_rejected() {
        let c = [
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(2.0, 0.0),
            Point2::new(3.0, 0.0),
        ];
        assert!(validate_corners(&c, 1e-9).is_err());
    }

    #[test]
    fn nan_corners_are_rejected() {
        let mut c = square();
        c[3].x = f64::NAN;
        assert_eq!(validate_corners(&c, 1e-9), Err(IbvsError::NonFinite("corners")));
    }
}
