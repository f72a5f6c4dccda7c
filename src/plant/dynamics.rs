//! Rigid-body dynamics of the quadrotor: thrust along body +z, body torques,
//! linear drag, gravity, integrated with a fixed-step RK4.
//!
//! The model is deliberately simple (no rotor dynamics, no ground effect):
//! the servo loop runs at 30 Hz and the onboard autopilot hides everything
//! faster than ~10 Hz, so what matters for IBVS is the cascade of tilt ->
//! acceleration -> velocity, which this reproduces.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Physical parameters of the airframe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QuadParams {
    /// Mass in kg.
    pub mass: f64,
    /// Diagonal of the inertia tensor in the body frame, kg m^2.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub inertia: Vector3<f64>,
    /// Linear drag coefficients per body axis, N/(m/s): the force is
    /// `-R diag(drag) R^T v` (drag acts in the body frame, where the
    /// airframe's shape makes it anisotropic).
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub drag: Vector3<f64>,
    /// Gravitational acceleration, m/s^2 (acts along world -z).
    pub gravity: f64,
    /// Airframe bounding box (length, width, height) in m, for reference.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub size: Vector3<f64>,
    /// Radius of the sphere around the body centre used for collision
    /// checks against the wall and the floor, m.
    pub collision_radius: f64,
    /// Largest collective thrust the rotors can produce, N.
    pub max_thrust: f64,
    /// Largest body torque magnitude per axis, N m (keeps a badly tuned or
    /// saturated controller from spinning the model unphysically fast).
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub max_torque: Vector3<f64>,
}

impl Default for QuadParams {
    /// The paper's Bebop 2 (DESIGN section 2): 0.399 kg, Ixx = Iyy = 0.01152,
    /// Izz = 0.0218 kg m^2, 328 x 328 x 89 mm. Drag 0.25 N/(m/s) in the
    /// horizontal body axes and 0.4 vertically (the flat airframe and the
    /// rotor disks resist vertical motion more): a terminal speed of about
    /// 5 m/s at 20 deg tilt, in line with a Bebop's top indoor speed.
    /// Collision radius 0.2 m: half the 0.328 m diagonal span of the arms
    /// plus a little for the propellers. Max thrust 2.5 m g (a light quad's
    /// usual thrust-to-weight ratio).
    fn default() -> Self {
        let mass = 0.399;
        let gravity = 9.81;
        Self {
            mass,
            inertia: Vector3::new(0.01152, 0.01152, 0.0218),
            drag: Vector3::new(0.25, 0.25, 0.4),
            gravity,
            size: Vector3::new(0.328, 0.328, 0.089),
            collision_radius: 0.2,
            max_thrust: 2.5 * mass * gravity,
            max_torque: Vector3::new(0.5, 0.5, 0.2),
        }
    }
}

impl QuadParams {
    /// The thrust that balances gravity, N.
    pub fn hover_thrust(&self) -> f64 {
        self.mass * self.gravity
    }
}

/// Full state of the rigid body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QuadState {
    /// Position of the body centre in the world (ENU), m.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub position: Vector3<f64>,
    /// Velocity of the body centre in the world frame, m/s.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub velocity: Vector3<f64>,
    /// Attitude, body (FLU) -> world.
    #[serde(with = "crate::ibvs::serde_na::unit_quat")]
    pub attitude: UnitQuaternion<f64>,
    /// Angular velocity in the body frame, rad/s.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub angular_velocity: Vector3<f64>,
}

impl QuadState {
    /// At rest, level, at `position` with heading `yaw` (rad, about world z).
    pub fn hovering_at(position: Vector3<f64>, yaw: f64) -> Self {
        Self {
            position,
            velocity: Vector3::zeros(),
            attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            angular_velocity: Vector3::zeros(),
        }
    }

    /// Roll, pitch, yaw (ZYX), rad, as nalgebra's `euler_angles()`.
    pub fn euler(&self) -> [f64; 3] {
        let (r, p, y) = self.attitude.euler_angles();
        [r, p, y]
    }

    /// Velocity expressed in the body frame.
    pub fn body_velocity(&self) -> Vector3<f64> {
        self.attitude.inverse_transform_vector(&self.velocity)
    }

    /// Heading (yaw) in rad.
    pub fn yaw(&self) -> f64 {
        self.euler()[2]
    }

    /// Velocity in the yaw-only heading frame (x forward along the heading,
    /// y left, z up): the frame in which the Bebop interprets commands.
    pub fn heading_velocity(&self) -> Vector3<f64> {
        let (s, c) = self.yaw().sin_cos();
        let v = self.velocity;
        Vector3::new(c * v.x + s * v.y, -s * v.x + c * v.y, v.z)
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
            && self.velocity.iter().all(|v| v.is_finite())
            && self.attitude.coords.iter().all(|v| v.is_finite())
            && self.angular_velocity.iter().all(|v| v.is_finite())
    }
}

/// Time derivative of the state, with the quaternion as a raw 4-vector so
/// that RK4 can combine stages linearly.
#[derive(Clone, Copy)]
struct Deriv {
    dp: Vector3<f64>,
    dv: Vector3<f64>,
    dq: Quaternion<f64>,
    dw: Vector3<f64>,
}

/// The state with a non-normalized quaternion (RK4 intermediate stages).
#[derive(Clone, Copy)]
struct RawState {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: Quaternion<f64>,
    w: Vector3<f64>,
}

fn derivative(params: &QuadParams, s: &RawState, thrust: f64, torque: &Vector3<f64>) -> Deriv {
    // Normalize for the rotation used in the forces; the raw q drifts only
    // by O(dt^5) between stages.
    let rot = UnitQuaternion::new_normalize(s.q);
    let body_v = rot.inverse_transform_vector(&s.v);
    let drag_body = -params.drag.component_mul(&body_v);
    let force = rot * (Vector3::new(0.0, 0.0, thrust) + drag_body);
    let dv = force / params.mass - Vector3::new(0.0, 0.0, params.gravity);
    // q_dot = 1/2 q (x) (0, w_body)
    let dq = s.q * Quaternion::from_imag(s.w) * 0.5;
    let iw = params.inertia.component_mul(&s.w);
    let dw = (torque - s.w.cross(&iw)).component_div(&params.inertia);
    Deriv { dp: s.v, dv, dq, dw }
}

fn advance(s: &RawState, d: &Deriv, h: f64) -> RawState {
    RawState {
        p: s.p + d.dp * h,
        v: s.v + d.dv * h,
        q: s.q + d.dq * h,
        w: s.w + d.dw * h,
    }
}

/// One classical RK4 step of length `dt` with thrust (N, along body +z) and
/// body torque (N m) held constant over the step. The quaternion is
/// renormalized at the end. Inputs are clamped to the airframe's limits, and
/// non-finite inputs are replaced by hover thrust / zero torque so that a
/// bad command can never put NaN into the state.
pub fn rk4_step(params: &QuadParams, state: &QuadState, thrust: f64, torque: Vector3<f64>, dt: f64) -> QuadState {
    if !(dt.is_finite() && dt > 0.0) {
        return *state;
    }
    let thrust = if thrust.is_finite() {
        thrust.clamp(0.0, params.max_thrust)
    } else {
        params.hover_thrust()
    };
    let torque = if torque.iter().all(|v| v.is_finite()) {
        torque.zip_map(&params.max_torque, |t, m| t.clamp(-m, m))
    } else {
        Vector3::zeros()
    };
    let s0 = RawState {
        p: state.position,
        v: state.velocity,
        q: *state.attitude.quaternion(),
        w: state.angular_velocity,
    };
    let k1 = derivative(params, &s0, thrust, &torque);
    let k2 = derivative(params, &advance(&s0, &k1, dt / 2.0), thrust, &torque);
    let k3 = derivative(params, &advance(&s0, &k2, dt / 2.0), thrust, &torque);
    let k4 = derivative(params, &advance(&s0, &k3, dt), thrust, &torque);
    let w6 = dt / 6.0;
    let p = s0.p + (k1.dp + k2.dp * 2.0 + k3.dp * 2.0 + k4.dp) * w6;
    let v = s0.v + (k1.dv + k2.dv * 2.0 + k3.dv * 2.0 + k4.dv) * w6;
    let q = s0.q + (k1.dq + k2.dq * 2.0 + k3.dq * 2.0 + k4.dq) * w6;
    let w = s0.w + (k1.dw + k2.dw * 2.0 + k3.dw * 2.0 + k4.dw) * w6;
    let next = QuadState {
        position: p,
        velocity: v,
        attitude: UnitQuaternion::new_normalize(q),
        angular_velocity: w,
    };
    if next.is_finite() {
        next
    } else {
        *state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn hover_is_an_equilibrium() {
        let params = QuadParams::default();
        let start = QuadState::hovering_at(Vector3::new(-1.0, -2.5, 1.5), 0.5 * std::f64::consts::PI);
        let mut s = start;
        let dt = 1.0 / 400.0;
        for _ in 0..2000 {
            s = rk4_step(&params, &s, params.hover_thrust(), Vector3::zeros(), dt);
        }
        assert!((s.position - start.position).norm() < 1e-3);
        assert!(s.velocity.norm() < 1e-3);
        assert_relative_eq!(s.euler()[2], start.euler()[2], epsilon = 1e-9);
    }

    #[test]
    fn free_fall_matches_gravity_without_drag() {
        let params = QuadParams {
            drag: Vector3::zeros(),
            ..QuadParams::default()
        };
        let mut s = QuadState::hovering_at(Vector3::new(0.0, 0.0, 10.0), 0.0);
        for _ in 0..100 {
            s = rk4_step(&params, &s, 0.0, Vector3::zeros(), 0.01);
        }
        assert_relative_eq!(s.position.z, 10.0 - 0.5 * 9.81, epsilon = 1e-9);
    }

    #[test]
    fn positive_pitch_accelerates_forward() {
        let params = QuadParams::default();
        let mut s = QuadState::hovering_at(Vector3::zeros(), 0.0);
        s.attitude = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0);
        let s1 = rk4_step(&params, &s, params.hover_thrust(), Vector3::zeros(), 0.1);
        assert!(s1.velocity.x > 0.0);
        let mut s = QuadState::hovering_at(Vector3::zeros(), 0.0);
        s.attitude = UnitQuaternion::from_euler_angles(-0.1, 0.0, 0.0);
        let s1 = rk4_step(&params, &s, params.hover_thrust(), Vector3::zeros(), 0.1);
        assert!(s1.velocity.y > 0.0, "negative roll moves left (+y)");
    }

    #[test]
    fn body_velocity_rotates_into_body_frame() {
        let mut s = QuadState::hovering_at(Vector3::zeros(), 0.5 * std::f64::consts::PI);
        s.velocity = Vector3::new(0.0, 1.0, 0.0);
        assert_relative_eq!(s.body_velocity(), Vector3::new(1.0, 0.0, 0.0), epsilon = 1e-12);
        assert_relative_eq!(s.heading_velocity(), Vector3::new(1.0, 0.0, 0.0), epsilon = 1e-12);
    }

    #[test]
    fn non_finite_inputs_keep_state_finite() {
        let params = QuadParams::default();
        let s = QuadState::hovering_at(Vector3::zeros(), 0.0);
        let s1 = rk4_step(&params, &s, f64::NAN, Vector3::new(f64::INFINITY, 0.0, 0.0), 0.01);
        assert!(s1.is_finite());
        assert_eq!(rk4_step(&params, &s, 1.0, Vector3::zeros(), f64::NAN), s);
    }
}
