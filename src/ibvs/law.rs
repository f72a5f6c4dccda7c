//! The IBVS law v_c = lambda * pinv(L) * e and its 4-DOF reduction to the
//! quadrotor's commandable twist (vx, vy, vz, wz).

use nalgebra::{
    DMatrix, Isometry3, Point2, Rotation3, SMatrix, Translation3, UnitQuaternion, Vector3, Vector4, Vector6,
};
use serde::{Deserialize, Serialize};

use super::camera::CameraMount;
use super::features::{error_vector, validate_corners, Corners, FeatureVector};
use super::frames::adjoint;
use super::gain::Gain;
use super::interaction::{interaction_of_kind, InteractionKind};
use super::linalg::{damped_inverse, pseudo_inverse, DEFAULT_PINV_THRESHOLD};
use super::IbvsError;

/// How the 6-DOF camera motion is reduced to the 4 DOF a quadrotor can
/// command (roll and pitch are used to translate, not to point the camera).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// Least squares over the controllable columns: `q = lambda * pinv(L cVb J) e`,
    /// J the 6x4 selector of (vx, vy, vz, wz) in the body frame (ViSP's
    /// `pinv(L * cVe * eJe)`).
    #[default]
    LeastSquares,
    /// The paper's virtual camera: features are derotated by the measured
    /// roll and pitch to a level camera, then the least-squares law runs on
    /// that camera, whose 4-DOF twist is the heading frame's.
    VirtualCamera,
}

impl std::str::FromStr for Reduction {
    type Err = IbvsError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "least_squares" | "least-squares" => Ok(Self::LeastSquares),
            "virtual_camera" | "virtual-camera" => Ok(Self::VirtualCamera),
            other => Err(IbvsError::InvalidParameter(format!(
                "reduction '{other}' (expected least_squares or virtual_camera)"
            ))),
        }
    }
}

/// Parameters of the servo law.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LawConfig {
    pub gain: Gain,
    pub interaction: InteractionKind,
    pub reduction: Reduction,
    /// Relative singular-value threshold of the pseudo-inverses.
    pub pinv_threshold: f64,
    /// bT_c, the camera's pose on the body.
    pub camera_mount: CameraMount,
    /// Damping of the 4-DOF inverse ([`damped_inverse`]); 0: the paper's
    /// pseudo-inverse.
    #[serde(default)]
    pub damping: f64,
}

impl Default for LawConfig {
    /// The paper's law: constant lambda = 0.1, L at the current features,
    /// least-squares 4-DOF reduction, the Bebop's forward camera.
    fn default() -> Self {
        Self {
            gain: Gain::default(),
            interaction: InteractionKind::Current,
            reduction: Reduction::LeastSquares,
            pinv_threshold: DEFAULT_PINV_THRESHOLD,
            camera_mount: CameraMount::default(),
            damping: 0.0,
        }
    }
}

/// One evaluation's inputs, all in normalized image coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoInput {
    pub current: Corners,
    pub desired: Corners,
    pub current_depths: [f64; 4],
    pub desired_depths: [f64; 4],
    /// Measured roll and pitch of the body (rad); used by the virtual camera.
    pub roll: f64,
    pub pitch: f64,
}

/// One evaluation's outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoOutput {
    /// The paper's 6-DOF law `lambda * pinv(L) * e`, in the (virtual) camera frame.
    pub camera_twist: Vector6<f64>,
    /// The commandable body twist (vx, vy, vz, wz), from the 4-DOF reduction.
    pub body_twist: Vector4<f64>,
    /// e = s_d - s (in the frame the law used).
    pub error: FeatureVector,
    pub error_norm: f64,
    /// cond(L) of the 8x6 interaction matrix.
    pub condition_number: f64,
    pub lambda: f64,
}

/// The 6x4 selector of the commandable body DOF (vx, vy, vz, wz).
pub(crate) fn selector() -> SMatrix<f64, 6, 4> {
    let mut j = SMatrix::<f64, 6, 4>::zeros();
    j[(0, 0)] = 1.0;
    j[(1, 1)] = 1.0;
    j[(2, 2)] = 1.0;
    j[(5, 3)] = 1.0;
    j
}

/// `cV_b J`: the camera twist of a body twist (vx, vy, vz, wz), for a
/// camera mounted at `mount`.
pub fn camera_twist_of_body(mount: &CameraMount) -> SMatrix<f64, 6, 4> {
    adjoint(&mount.body_from_camera().inverse()) * selector()
}

/// `||s_d - s||` over the rows of the corners with a non-zero weight,
/// scaled to four corners as [`LawConfig::compute_weighted`] reports it.
pub fn weighted_error_norm(current: &Corners, desired: &Corners, weights: &[f64; 4]) -> f64 {
    let mut error = error_vector(current, desired);
    for (i, w) in weights.iter().enumerate() {
        error[2 * i] *= w;
        error[2 * i + 1] *= w;
    }
    let sum: f64 = weights.iter().sum();
    if sum > 0.0 {
        error.norm() * (4.0 / sum).sqrt()
    } else {
        f64::NAN
    }
}

/// The features (and depths) the virtual camera sees: the real camera's
/// view derotated by the body's roll and pitch, as
/// [`Reduction::VirtualCamera`] does inside the law. The law on these with
/// zero roll and pitch is the virtual-camera law on the originals (the
/// centre's small shift aside).
pub fn level_view(
    mount: &CameraMount,
    corners: &Corners,
    depths: &[f64; 4],
    roll: f64,
    pitch: f64,
) -> Result<(Corners, [f64; 4]), IbvsError> {
    if !(roll.is_finite() && pitch.is_finite()) {
        return Err(IbvsError::NonFinite("roll/pitch"));
    }
    let b_t_c = mount.body_from_camera();
    let h_r_b = UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
    let v_r_c = b_t_c.rotation.inverse() * h_r_b * b_t_c.rotation;
    rotate_view(corners, depths, &v_r_c.to_rotation_matrix())
}

/// Rotates normalized points (and their depths) seen by a camera into those a
/// camera with rotation `v_r_c` relative to it, at the same centre, sees.
fn rotate_view(points: &Corners, depths: &[f64; 4], v_r_c: &Rotation3<f64>) -> Result<(Corners, [f64; 4]), IbvsError> {
    let mut out_points = [Point2::origin(); 4];
    let mut out_depths = [0.0; 4];
    for i in 0..4 {
        let ray = v_r_c * Vector3::new(points[i].x, points[i].y, 1.0);
        if ray.z <= 1e-9 {
            return Err(IbvsError::DegenerateCorners(
                "a corner is behind the virtual camera".into(),
            ));
        }
        out_points[i] = Point2::new(ray.x / ray.z, ray.y / ray.z);
        out_depths[i] = depths[i] * ray.z;
    }
    Ok((out_points, out_depths))
}

impl LawConfig {
    /// Checks every parameter once, so that `compute` only fails on bad input.
    pub fn validate(&self) -> Result<(), IbvsError> {
        self.gain.validate()?;
        if !(self.pinv_threshold.is_finite() && (0.0..1.0).contains(&self.pinv_threshold)) {
            return Err(IbvsError::InvalidParameter(format!(
                "pinv threshold {} must be in [0, 1)",
                self.pinv_threshold
            )));
        }
        let mount_ok = self
            .camera_mount
            .translation
            .iter()
            .chain(self.camera_mount.rpy.iter())
            .all(|v| v.is_finite());
        if !mount_ok {
            return Err(IbvsError::NonFinite("camera mount"));
        }
        if !(self.damping.is_finite() && (0.0..10.0).contains(&self.damping)) {
            return Err(IbvsError::InvalidParameter(format!(
                "damping {} must be in [0, 10)",
                self.damping
            )));
        }
        Ok(())
    }

    /// Evaluates the law. Any NaN, non-positive depth or degenerate corner set
    /// is an error (the caller then commands hover).
    pub fn compute(&self, input: &ServoInput) -> Result<ServoOutput, IbvsError> {
        self.compute_weighted(input, &[1.0; 4])
    }

    /// The law with a weight in [0, 1] per corner: the rows of a corner
    /// that the detector reports as hidden (weight 0) are left out, so an
    /// occluded corner's guess does not pull the drone. Three corners still
    /// give 6 equations for the 4 commanded DOF. `error_norm` is then over
    /// the weighted rows, scaled to four corners (`sqrt(4 / sum w)`), so it
    /// stays comparable with the unweighted one.
    pub fn compute_weighted(&self, input: &ServoInput, weights: &[f64; 4]) -> Result<ServoOutput, IbvsError> {
        if !weights.iter().all(|w| w.is_finite() && (0.0..=1.0).contains(w)) {
            return Err(IbvsError::InvalidParameter(format!(
                "corner weights {weights:?} must be in [0, 1]"
            )));
        }
        let used = weights.iter().filter(|w| **w > 0.0).count();
        if used < 3 {
            return Err(IbvsError::DegenerateCorners(format!(
                "only {used} usable corners (3 are needed)"
            )));
        }
        validate_corners(&input.current, 1e-8)?;
        validate_corners(&input.desired, 1e-8)?;
        for &z in input.current_depths.iter().chain(input.desired_depths.iter()) {
            if !(z.is_finite() && z > 0.0) {
                return Err(IbvsError::InvalidDepth(z));
            }
        }
        if !(input.roll.is_finite() && input.pitch.is_finite()) {
            return Err(IbvsError::NonFinite("roll/pitch"));
        }

        let b_t_c = self.camera_mount.body_from_camera();
        // The frame whose twist is commanded (body, or level heading frame)
        // and the camera the law is written for (real, or virtual level one).
        let (current, current_depths, frame_t_cam) = match self.reduction {
            Reduction::LeastSquares => (input.current, input.current_depths, b_t_c),
            Reduction::VirtualCamera => {
                // hR_b: body attitude relative to the yaw-only heading frame.
                let h_r_b = UnitQuaternion::from_euler_angles(input.roll, input.pitch, 0.0);
                // Virtual camera: the real one with the tilt removed, same centre.
                let v_r_c = b_t_c.rotation.inverse() * h_r_b * b_t_c.rotation;
                let (p, z) = rotate_view(&input.current, &input.current_depths, &v_r_c.to_rotation_matrix())?;
                let centre = h_r_b * b_t_c.translation.vector;
                let h_t_v = Isometry3::from_parts(Translation3::from(centre), b_t_c.rotation);
                (p, z, h_t_v)
            }
        };

        let mut l = interaction_of_kind(
            self.interaction,
            (&current, &current_depths),
            (&input.desired, &input.desired_depths),
        )?;
        let mut error = error_vector(&current, &input.desired);
        for (i, w) in weights.iter().enumerate() {
            for r in [2 * i, 2 * i + 1] {
                error[r] *= w;
                for c in 0..6 {
                    l[(r, c)] *= w;
                }
            }
        }
        let weight_sum: f64 = weights.iter().sum();
        let lambda = self.gain.value(error.amax());

        let l_dyn = DMatrix::from_column_slice(8, 6, l.as_slice());
        let l_pinv = pseudo_inverse(&l_dyn, self.pinv_threshold)?;
        let e_dyn = DMatrix::from_column_slice(8, 1, error.as_slice());
        let camera_twist_dyn = &l_pinv.matrix * &e_dyn * lambda;
        let camera_twist = Vector6::from_column_slice(camera_twist_dyn.as_slice());

        // 4-DOF: L * cV_frame * J, least squares.
        let c_v_frame = adjoint(&frame_t_cam.inverse());
        let l4 = l * c_v_frame * selector();
        let l4_dyn = DMatrix::from_column_slice(8, 4, l4.as_slice());
        let mut l4_pinv = pseudo_inverse(&l4_dyn, self.pinv_threshold)?;
        if l4_pinv.rank < 4 {
            return Err(IbvsError::Singular(l4_pinv.condition_number()));
        }
        if self.damping > 0.0 {
            l4_pinv = damped_inverse(&l4_dyn, self.damping)?;
        }
        let q = &l4_pinv.matrix * &e_dyn * lambda;
        let body_twist = Vector4::new(q[0], q[1], q[2], q[3]);

        if !(body_twist.iter().all(|v| v.is_finite()) && camera_twist.iter().all(|v| v.is_finite())) {
            return Err(IbvsError::NonFinite("control output"));
        }
        Ok(ServoOutput {
            camera_twist,
            body_twist,
            error,
            error_norm: error.norm() * (4.0 / weight_sum).sqrt(),
            condition_number: l_pinv.condition_number(),
            lambda,
        })
    }
}

/// Per-corner weights of the law from the detector's confidences: corners
/// below `min_confidence` (hidden, by the detector's own account) are left
/// out, as long as three remain (three points still fix the 4 DOF);
/// otherwise all four are used. A NaN confidence counts as unsure.
pub fn corner_weights(confidence: &[f64; 4], min_confidence: f64) -> [f64; 4] {
    let w = confidence.map(|c| if c >= min_confidence { 1.0 } else { 0.0 });
    if w.iter().sum::<f64>() >= 3.0 {
        w
    } else {
        [1.0; 4]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ibvs::camera::PinholeCamera;
    use nalgebra::Point3;
    use proptest::prelude::*;

    /// Target corners (world) of DESIGN section 2, and a helper projecting
    /// them from a body pose.
    fn target_world() -> [Point3<f64>; 4] {
        [
            Point3::new(-0.15, 0.0, 1.10),
            Point3::new(0.15, 0.0, 1.10),
            Point3::new(0.15, 0.0, 0.90),
            Point3::new(-0.15, 0.0, 0.90),
        ]
    }

    fn view(body: &Isometry3<f64>) -> Option<(Corners, [f64; 4])> {
        let w_t_c = body * CameraMount::default().body_from_camera();
        let mut pts = [Point2::origin(); 4];
        let mut z = [0.0; 4];
        for (i, p) in target_world().iter().enumerate() {
            let q = w_t_c.inverse() * p;
            pts[i] = PinholeCamera::project_normalized(&q)?;
            z[i] = q.z;
        }
        Some((pts, z))
    }

    fn body(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }

    fn goal() -> Isometry3<f64> {
        body(0.0, -0.8, 1.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2)
    }

    #[test]
    fn zero_error_gives_zero_twist() {
        let (s, z) = view(&goal()).unwrap();
        let out = LawConfig::default()
            .compute(&ServoInput {
                current: s,
                desired: s,
                current_depths: z,
                desired_depths: z,
                roll: 0.0,
                pitch: 0.0,
            })
            .unwrap();
        assert!(out.body_twist.norm() < 1e-12);
        assert!(out.camera_twist.norm() < 1e-12);
        assert!(out.condition_number.is_finite() && out.condition_number > 1.0);
    }

    #[test]
    fn drone_behind_goal_moves_towards_the_wall() {
        // 0.5 m further from the wall than the goal: the command must be
        // forward (+x body) and nothing much else.
        let (sd, zd) = view(&goal()).unwrap();
        let (s, z) = view(&body(0.0, -1.3, 1.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2)).unwrap();
        let out = LawConfig::default()
            .compute(&ServoInput {
                current: s,
                desired: sd,
                current_depths: z,
                desired_depths: zd,
                roll: 0.0,
                pitch: 0.0,
            })
            .unwrap();
        assert!(out.body_twist[0] > 0.0);
        assert!(out.body_twist[1].abs() < 1e-9 && out.body_twist[3].abs() < 1e-9);
    }

    #[test]
    fn virtual_camera_cancels_the_tilt() {
        // A tilted drone at the goal sees shifted features, yet the virtual
        // camera must find zero error; least squares alone would not.
        let (sd, zd) = view(&goal()).unwrap();
        // Tilt the drone about its camera centre, so that only the rotation
        // differs from the goal view.
        let h_r_b = UnitQuaternion::from_euler_angles(0.05, -0.08, 0.0);
        let rotation = goal().rotation * h_r_b;
        let t_bc = CameraMount::default().body_from_camera().translation.vector;
        let centre = goal().translation.vector + goal().rotation * t_bc;
        let tilted = Isometry3::from_parts(Translation3::from(centre - rotation * t_bc), rotation);
        let (s, z) = view(&tilted).unwrap();
        let input = ServoInput {
            current: s,
            desired: sd,
            current_depths: z,
            desired_depths: zd,
            roll: 0.05,
            pitch: -0.08,
        };
        let virt = LawConfig {
            reduction: Reduction::VirtualCamera,
            ..LawConfig::default()
        }
        .compute(&input)
        .unwrap();
        let ls = LawConfig::default().compute(&input).unwrap();
        assert!(virt.error_norm < 1e-9, "virtual error {}", virt.error_norm);
        assert!(virt.body_twist.norm() < 1e-9);
        assert!(ls.error_norm > 0.01, "the real camera sees the tilt: {}", ls.error_norm);
    }

    #[test]
    fn a_dropped_corner_does_not_pull_the_drone() {
        // Corner 3 is reported 40 px off (an occluded guess): with its weight
        // at zero the command equals the one computed from the true corners.
        let (sd, zd) = view(&goal()).unwrap();
        let (s, z) = view(&body(0.1, -1.3, 1.1, 0.0, 0.0, std::f64::consts::FRAC_PI_2)).unwrap();
        let law = LawConfig::default();
        let truth = ServoInput {
            current: s,
            desired: sd,
            current_depths: z,
            desired_depths: zd,
            roll: 0.0,
            pitch: 0.0,
        };
        let mut corrupted = truth;
        corrupted.current[2].x += 40.0 / 462.137;
        let w = [1.0, 1.0, 0.0, 1.0];
        let reference = law.compute_weighted(&truth, &w).unwrap();
        let dropped = law.compute_weighted(&corrupted, &w).unwrap();
        let naive = law.compute(&corrupted).unwrap();
        assert!((dropped.body_twist - reference.body_twist).norm() < 1e-12);
        assert!((naive.body_twist - reference.body_twist).norm() > 1e-3);
        // Three corners still drive the drone towards the goal.
        assert!(dropped.body_twist[0] > 0.0);
        assert!(law.compute_weighted(&truth, &[1.0, 0.0, 0.0, 1.0]).is_err());
        assert!(law.compute_weighted(&truth, &[1.0, 1.0, f64::NAN, 1.0]).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (s, z) = view(&goal()).unwrap();
        let law = LawConfig::default();
        let ok = ServoInput {
            current: s,
            desired: s,
            current_depths: z,
            desired_depths: z,
            roll: 0.0,
            pitch: 0.0,
        };
        let mut bad = ok;
        bad.current_depths[2] = 0.0;
        assert!(matches!(law.compute(&bad), Err(IbvsError::InvalidDepth(_))));
        let mut bad = ok;
        bad.current[1].y = f64::NAN;
        assert!(law.compute(&bad).is_err());
        let mut bad = ok;
        bad.current = [s[0]; 4];
        assert!(matches!(law.compute(&bad), Err(IbvsError::DegenerateCorners(_))));
        let mut bad = ok;
        bad.roll = f64::INFINITY;
        assert!(law.compute(&bad).is_err());
    }

    proptest! {
        // One small step of the law along the commanded 4-DOF twist reduces
        // ||e|| for random start poses that see the target.
        #[test]
        fn one_step_reduces_the_error(
            x in -0.8..0.8f64, y in -2.5..-1.0f64, z in 0.7..1.4f64,
            yaw_off in -0.3..0.3f64,
            interaction in prop_oneof![Just(InteractionKind::Current), Just(InteractionKind::Mean)],
        ) {
            let (sd, zd) = view(&goal()).unwrap();
            let start = body(x, y, z, 0.0, 0.0, std::f64::consts::FRAC_PI_2 + yaw_off);
            let Some((s, zs)) = view(&start) else { return Ok(()); };
            let cam = PinholeCamera::paper();
            if !s.iter().all(|p| cam.contains(&cam.normalized_to_pixel(*p), 0.0)) { return Ok(()); }
            let law = LawConfig { interaction, ..LawConfig::default() };
            let out = law.compute(&ServoInput { current: s, desired: sd, current_depths: zs, desired_depths: zd, roll: 0.0, pitch: 0.0 }).unwrap();
            // Integrate the body twist for a short time (level flight).
            let dt = 0.05;
            let q = out.body_twist;
            let v_world = start.rotation * Vector3::new(q[0], q[1], q[2]);
            let moved = Isometry3::from_parts(
                Translation3::from(start.translation.vector + v_world * dt),
                UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2 + yaw_off + q[3] * dt),
            );
            let (s1, _) = view(&moved).unwrap();
            let e0 = out.error_norm;
            let e1 = error_vector(&s1, &sd).norm();
            prop_assert!(e1 < e0, "error grew: {e0} -> {e1}");
        }
    }

    #[test]
    fn weights_leave_out_one_unsure_corner_but_never_two() {
        assert_eq!(corner_weights(&[0.9, 0.2, 0.8, 0.7], 0.5), [1.0, 0.0, 1.0, 1.0]);
        assert_eq!(corner_weights(&[0.9, 0.2, 0.1, 0.7], 0.5), [1.0; 4]);
        assert_eq!(corner_weights(&[0.9, f64::NAN, 0.8, 0.7], 0.5), [1.0, 0.0, 1.0, 1.0]);
    }
}
