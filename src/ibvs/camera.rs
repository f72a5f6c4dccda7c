//! Pinhole camera model and the fixed body -> camera mounting.
//!
//! Everything downstream works in normalized image coordinates
//! `x = (u - cx) / fx`, `y = (v - cy) / fy` (DESIGN section 3), so the
//! intrinsics are needed only at the boundary with pixels.

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::IbvsError;

/// Intrinsics of an undistorted pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Default for PinholeCamera {
    /// The simulated Bebop 2 camera of the paper: 640x480, f = 462.137 px,
    /// principal point at the image centre, no distortion.
    fn default() -> Self {
        Self::paper()
    }
}

impl PinholeCamera {
    /// The paper's Gazebo camera (DESIGN section 2).
    pub fn paper() -> Self {
        Self {
            width: 640,
            height: 480,
            fx: 462.137,
            fy: 462.137,
            cx: 320.0,
            cy: 240.0,
        }
    }

    /// Builds a camera after checking that the intrinsics can be inverted.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, IbvsError> {
        let cam = Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// Rejects intrinsics that would produce NaN or infinite features.
    pub fn validate(&self) -> Result<(), IbvsError> {
        let finite = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(IbvsError::InvalidCamera(format!(
                "fx={} fy={} cx={} cy={} (focal lengths must be finite and > 0)",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        Ok(())
    }

    /// The 3x3 calibration matrix K.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Pixel (u, v) -> normalized (x, y).
    pub fn pixel_to_normalized(&self, pixel: Point2<f64>) -> Point2<f64> {
        Point2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }

    /// Normalized (x, y) -> pixel (u, v).
    pub fn normalized_to_pixel(&self, normalized: Point2<f64>) -> Point2<f64> {
        Point2::new(normalized.x * self.fx + self.cx, normalized.y * self.fy + self.cy)
    }

    /// Projects a point given in the camera optical frame to normalized
    /// coordinates; `None` when it is not in front of the camera.
    pub fn project_normalized(point_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if point_camera.z <= 1e-9 || !point_camera.coords.iter().all(|v| v.is_finite()) {
            return None;
        }
        Some(Point2::new(
            point_camera.x / point_camera.z,
            point_camera.y / point_camera.z,
        ))
    }

    /// Projects a point given in the camera optical frame to pixels.
    pub fn project(&self, point_camera: &Point3<f64>) -> Option<Point2<f64>> {
        Self::project_normalized(point_camera).map(|n| self.normalized_to_pixel(n))
    }

    /// Whether a pixel lies inside the image (with a margin in pixels).
    pub fn contains(&self, pixel: &Point2<f64>, margin: f64) -> bool {
        pixel.x >= margin
            && pixel.y >= margin
            && pixel.x <= self.width as f64 - 1.0 - margin
            && pixel.y <= self.height as f64 - 1.0 - margin
    }
}

/// Rotation from the camera optical frame (z forward, x right, y down) to the
/// body FLU frame (x forward, y left, z up) of a camera looking along body +x.
pub fn optical_to_flu_rotation() -> Rotation3<f64> {
    // Columns: the camera's x, y, z axes expressed in the body frame.
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    ))
}

/// Pose of the camera optical frame in the body frame (bT_c).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraMount {
    /// Camera origin in the body frame, metres.
    pub translation: [f64; 3],
    /// Extra roll, pitch, yaw (rad) of the camera on top of the forward-looking
    /// optical frame, applied in the body frame (a downward tilt is a positive pitch).
    pub rpy: [f64; 3],
}

impl Default for CameraMount {
    /// DESIGN section 2: the camera looks along body +x, 0.10 m ahead of the
    /// base link, level with it.
    fn default() -> Self {
        Self {
            translation: [0.10, 0.0, 0.0],
            rpy: [0.0, 0.0, 0.0],
        }
    }
}

impl CameraMount {
    /// bT_c as an isometry: maps camera-frame points to body-frame points.
    pub fn body_from_camera(&self) -> Isometry3<f64> {
        let extra = UnitQuaternion::from_euler_angles(self.rpy[0], self.rpy[1], self.rpy[2]);
        let rotation = extra * UnitQuaternion::from_rotation_matrix(&optical_to_flu_rotation());
        Isometry3::from_parts(
            Translation3::new(self.translation[0], self.translation[1], self.translation[2]),
            rotation,
        )
    }
}

/// Builds an isometry from a position and roll/pitch/yaw (ZYX convention, as
/// ROS' tf does).
pub fn isometry_from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::new(xyz[0], xyz[1], xyz[2])),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn pixel_normalized_round_trip() {
        let cam = PinholeCamera::paper();
        let p = Point2::new(100.5, 400.25);
        let back = cam.normalized_to_pixel(cam.pixel_to_normalized(p));
        assert_relative_eq!(p, back, epsilon = 1e-12);
    }

    #[test]
    fn mount_looks_along_body_x() {
        let b_t_c = CameraMount::default().body_from_camera();
        // The optical axis (camera +z) must be body +x; camera +y (down) body -z.
        let z = b_t_c.rotation * Vector3::z();
        let y = b_t_c.rotation * Vector3::y();
        assert_relative_eq!(z, Vector3::x(), epsilon = 1e-12);
        assert_relative_eq!(y, -Vector3::z(), epsilon = 1e-12);
        let origin = b_t_c * Point3::origin();
        assert_relative_eq!(origin, Point3::new(0.1, 0.0, 0.0), epsilon = 1e-12);
    }

    #[test]
    fn invalid_intrinsics_are_rejected() {
        assert!(PinholeCamera::new(640, 480, 0.0, 1.0, 0.0, 0.0).is_err());
        assert!(PinholeCamera::new(640, 480, f64::NAN, 1.0, 0.0, 0.0).is_err());
        assert!(PinholeCamera::new(640, 480, 400.0, 400.0, 320.0, 240.0).is_ok());
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        assert!(PinholeCamera::project_normalized(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(PinholeCamera::project_normalized(&Point3::new(0.2, 0.1, 2.0)).is_some());
    }
}
