//! Lens distortion of a camera_info (REP 104): the detector finds corners
//! in the raw, distorted image; the law needs where an ideal pinhole camera
//! with the same K would have seen them. OpenCV's `undistortPoints` does
//! the inversion, for the two models ROS drivers publish (`plumb_bob`, 5
//! coefficients, and `rational_polynomial`, 8).
//!
//! Only the four corners are undistorted, never the image: it costs
//! microseconds, and the network keeps seeing the frames it was trained on.

use opencv::core::{no_array, Mat, Point2d};
use opencv::prelude::*;
use thiserror::Error;

use crate::ibvs::{Corners, PinholeCamera};

#[derive(Debug, Error, Clone, PartialEq)]
pub enum LensError {
    #[error("distortion model '{model}' with {count} coefficients: expected plumb_bob (5), rational_polynomial (8) or no distortion")]
    UnsupportedModel { model: String, count: usize },
    #[error("distortion coefficient {index} is not finite ({value})")]
    NonFinite { index: usize, value: f64 },
    #[error("OpenCV undistortPoints: {0}")]
    OpenCv(String),
}

impl From<opencv::Error> for LensError {
    fn from(e: opencv::Error) -> Self {
        LensError::OpenCv(e.to_string())
    }
}

/// The distortion models of sensor_msgs/CameraInfo this servo can invert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DistortionModel {
    /// No distortion (all coefficients zero, or none given).
    None,
    /// k1, k2, p1, p2, k3.
    PlumbBob,
    /// k1, k2, p1, p2, k3, k4, k5, k6.
    RationalPolynomial,
}

/// A camera with its lens: the pinhole `camera` (K) and the distortion
/// that maps its ideal image to the pixels the driver sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    pub camera: PinholeCamera,
    pub model: DistortionModel,
    /// The model's coefficients in OpenCV's order, zero-padded to 8.
    pub coefficients: [f64; 8],
}

impl Lens {
    /// An undistorted camera (simulators, rectified streams).
    pub fn pinhole(camera: PinholeCamera) -> Self {
        Self {
            camera,
            model: DistortionModel::None,
            coefficients: [0.0; 8],
        }
    }

    /// From camera_info's `distortion_model` and `D`. An empty `D`, or one
    /// of zeros, is no distortion whatever the model's name says.
    pub fn new(camera: PinholeCamera, model: &str, d: &[f64]) -> Result<Self, LensError> {
        if let Some((index, value)) = d.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(LensError::NonFinite { index, value: *value });
        }
        if d.iter().all(|v| *v == 0.0) {
            return Ok(Self::pinhole(camera));
        }
        let unsupported = || LensError::UnsupportedModel {
            model: model.to_string(),
            count: d.len(),
        };
        let kind = match (model, d.len()) {
            ("plumb_bob", 5) => DistortionModel::PlumbBob,
            ("rational_polynomial", 8) => DistortionModel::RationalPolynomial,
            _ => return Err(unsupported()),
        };
        let mut coefficients = [0.0; 8];
        coefficients[..d.len()].copy_from_slice(d);
        Ok(Self {
            camera,
            model: kind,
            coefficients,
        })
    }

    fn coefficient_count(&self) -> usize {
        match self.model {
            DistortionModel::None => 0,
            DistortionModel::PlumbBob => 5,
            DistortionModel::RationalPolynomial => 8,
        }
    }

    /// Where the pinhole camera K would have seen each distorted pixel
    /// (pixels again, so that K normalizes them).
    pub fn undistort(&self, pixels: &Corners) -> Result<Corners, LensError> {
        if self.model == DistortionModel::None {
            return Ok(*pixels);
        }
        let c = &self.camera;
        let k = Mat::from_slice_2d(&[[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])?;
        let d = Mat::from_slice(&self.coefficients[..self.coefficient_count()])?;
        let src: Vec<Point2d> = pixels.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let src = Mat::from_slice(&src)?;
        let mut dst = Mat::default();
        // OpenCV's default stops after 5 iterations, which leaves half a
        // pixel at the corners of a strongly distorted image; iterate to
        // convergence instead.
        let criteria = opencv::core::TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            100,
            1e-10,
        )?;
        opencv::calib3d::undistort_points_iter(&src, &mut dst, &k, &d, &no_array(), &k, criteria)?;
        let out = dst.data_typed::<Point2d>()?;
        if out.len() != 4 {
            return Err(LensError::OpenCv(format!("{} points back, expected 4", out.len())));
        }
        Ok([0, 1, 2, 3].map(|i| nalgebra::Point2::new(out[i].x, out[i].y)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use proptest::prelude::*;

    /// The forward models of the OpenCV documentation, written out here
    /// independently of OpenCV: normalized (x, y) -> distorted pixel.
    fn distort(lens: &Lens, x: f64, y: f64) -> Point2<f64> {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = lens.coefficients;
        let r2 = x * x + y * y;
        let radial =
            (1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2) / (1.0 + k4 * r2 + k5 * r2 * r2 + k6 * r2 * r2 * r2);
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let c = &lens.camera;
        Point2::new(c.fx * xd + c.cx, c.fy * yd + c.cy)
    }

    fn bebop_lens(model: &str, d: &[f64]) -> Lens {
        let camera = PinholeCamera::new(856, 480, 537.3, 527.0, 427.3, 240.2).unwrap();
        Lens::new(camera, model, d).unwrap()
    }

    proptest! {
        #[test]
        fn undistort_inverts_the_forward_model(
            x in -0.6f64..0.6, y in -0.35f64..0.35,
            k1 in -0.3f64..0.3, k2 in -0.1f64..0.1, p1 in -0.005f64..0.005, p2 in -0.005f64..0.005,
            rational in any::<bool>(),
        ) {
            let lens = if rational {
                bebop_lens("rational_polynomial", &[k1, k2, p1, p2, 0.01, 0.05, 0.0, 0.01])
            } else {
                bebop_lens("plumb_bob", &[k1, k2, p1, p2, 0.0])
            };
            let ideal = lens.camera.normalized_to_pixel(Point2::new(x, y));
            let seen = distort(&lens, x, y);
            let corners = [seen, seen, seen, seen];
            let back = lens.undistort(&corners).unwrap();
            // OpenCV iterates a fixed number of times: sub-pixel, not exact.
            prop_assert!((back[0] - ideal).norm() < 0.5, "{:?} vs {:?} (distorted {:?})", back[0], ideal, seen);
        }
    }

    #[test]
    fn real_distortion_moves_the_corners_and_zero_does_not() {
        let lens = bebop_lens("plumb_bob", &[-0.25, 0.07, 0.001, -0.002, 0.0]);
        let far = Point2::new(800.0, 450.0);
        let corners = [far, Point2::new(50.0, 30.0), Point2::new(427.3, 240.2), far];
        let out = lens.undistort(&corners).unwrap();
        assert!((out[0] - far).norm() > 10.0, "barrel distortion at the image's edge");
        assert!((out[2] - corners[2]).norm() < 1e-6, "the principal point does not move");
        let none = bebop_lens("plumb_bob", &[0.0; 5]);
        assert_eq!(none.model, DistortionModel::None);
        assert_eq!(none.undistort(&corners).unwrap(), corners);
    }

    #[test]
    fn unknown_models_and_bad_coefficients_are_rejected() {
        let camera = PinholeCamera::paper();
        assert!(matches!(
            Lens::new(camera, "equidistant", &[0.1, 0.0, 0.0, 0.0]),
            Err(LensError::UnsupportedModel { .. })
        ));
        assert!(matches!(
            Lens::new(camera, "plumb_bob", &[0.1, 0.0, 0.0]),
            Err(LensError::UnsupportedModel { count: 3, .. })
        ));
        assert!(matches!(
            Lens::new(camera, "plumb_bob", &[0.1, f64::NAN, 0.0, 0.0, 0.0]),
            Err(LensError::NonFinite { index: 1, .. })
        ));
        assert_eq!(Lens::new(camera, "", &[]).unwrap(), Lens::pinhole(camera));
    }
}
