//! The planar target and the drone poses the paper names: geometry both the
//! servo (its desired view) and the simulator (its world) share, so that
//! neither imports the other.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::camera::CameraMount;

/// The planar target on the wall: a `width` (along world x) by `height`
/// (along world z) rectangle centred at `center`, in the plane y = 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TargetGeometry {
    #[serde(with = "crate::ibvs::serde_na::point3")]
    pub center: Point3<f64>,
    pub width: f64,
    pub height: f64,
}

impl Default for TargetGeometry {
    /// DESIGN section 2: 0.30 m x 0.20 m, centred at (0, 0, 1.0).
    fn default() -> Self {
        Self {
            center: Point3::new(0.0, 0.0, 1.0),
            width: 0.30,
            height: 0.20,
        }
    }
}

impl TargetGeometry {
    /// Corners in the target's own order: its printed top-left first, then
    /// clockwise as seen by a viewer facing +y (TL, TR, BR, BL).
    pub fn corners_world(&self) -> [Point3<f64>; 4] {
        let (c, hw, hh) = (self.center, self.width / 2.0, self.height / 2.0);
        [
            Point3::new(c.x - hw, c.y, c.z + hh),
            Point3::new(c.x + hw, c.y, c.z + hh),
            Point3::new(c.x + hw, c.y, c.z - hh),
            Point3::new(c.x - hw, c.y, c.z - hh),
        ]
    }

    /// The corners in the camera optical frame, given wT_c.
    pub fn corners_in_camera(&self, w_t_c: &Isometry3<f64>) -> [Point3<f64>; 4] {
        self.corners_world().map(|p| w_t_c.inverse_transform_point(&p))
    }
}

/// A position and yaw in the world frame (a level drone: roll = pitch = 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose4 {
    pub position: [f64; 3],
    pub yaw: f64,
}

impl Pose4 {
    /// The paper's start: (-1, -2.5, 1.5), facing the wall.
    pub fn paper_start() -> Self {
        Self {
            position: [-1.0, -2.5, 1.5],
            yaw: std::f64::consts::FRAC_PI_2,
        }
    }

    /// The paper's goal: (0, -0.8, 1), facing the wall.
    pub fn paper_goal() -> Self {
        Self {
            position: [0.0, -0.8, 1.0],
            yaw: std::f64::consts::FRAC_PI_2,
        }
    }

    /// wT_b of a drone hovering level at this pose.
    pub fn body_pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.position)),
            UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw),
        )
    }

    /// wT_c of a drone hovering level at this pose with the camera `mount`.
    pub fn camera_pose(&self, mount: &CameraMount) -> Isometry3<f64> {
        self.body_pose() * mount.body_from_camera()
    }
}
