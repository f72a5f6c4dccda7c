//! The simulated plant that stands in for Gazebo: quadrotor dynamics, the
//! Bebop's onboard autopilot, the test worlds and a pure-Rust camera
//! renderer. No ROS, no OpenCV, no ONNX Runtime: everything here is plain
//! Rust so that closed-loop experiments and dataset generation run anywhere
//! and deterministically.

pub mod controller;
pub mod dynamics;
pub mod flight;
pub mod render;
pub mod texgen;
pub mod texture;
pub mod world;

use nalgebra::{Isometry3, Translation3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::ibvs::camera::CameraMount;

pub use controller::{BodyCommand, CommandConvention, ControllerGains, OnboardController, OnboardLimits, Setpoint};
pub use dynamics::{rk4_step, QuadParams, QuadState};
pub use flight::{Flight, FlightConfig, FlightPhase};
pub use render::{apply_image_effects, render, RenderConfig, Renderer};
pub use texgen::target_texture;
pub use texture::{Filter, Texture};
pub use world::{TargetGeometry, World, WorldKind};

/// Everything that can go wrong in the plant.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PlantError {
    #[error("unknown {what} '{name}' (expected one of: {expected})")]
    UnknownName {
        what: &'static str,
        name: String,
        expected: &'static str,
    },
    #[error("invalid camera: {0}")]
    InvalidCamera(String),
    #[error("image size: {0}")]
    ImageSize(String),
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
}

/// The largest internal integration step, s: the attitude loop's natural
/// frequency is 20 rad/s, and 400 Hz keeps RK4 well inside its accuracy
/// region while a 30 Hz frame needs only 14 substeps.
pub const MAX_SUBSTEP: f64 = 1.0 / 400.0;

/// The longest `dt` one [`Plant::step`] call integrates (longer requests are
/// cut to this), s: a guard against a runaway loop on a bogus `dt`.
pub const MAX_STEP: f64 = 10.0;

/// What a [`Plant::step`] ended with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum StepOutcome {
    Ok,
    /// The body came within the collision radius of the wall or the floor
    /// at `position`; the plant is stopped from then on.
    Crashed {
        #[serde(with = "crate::ibvs::serde_na::vec3")]
        position: Vector3<f64>,
    },
}

/// The drone in its world: dynamics + autopilot + collision checks.
#[derive(Debug, Clone)]
pub struct Plant {
    params: QuadParams,
    controller: OnboardController,
    world: World,
    state: QuadState,
    mount: CameraMount,
    time: f64,
    crash: Option<Vector3<f64>>,
    min_wall_distance: f64,
}

impl Plant {
    /// A plant at time 0 in `initial`, hovering (no command yet).
    pub fn new(params: QuadParams, limits: OnboardLimits, world: World, initial: QuadState) -> Self {
        let mut plant = Self {
            params,
            controller: OnboardController::new(params, limits),
            world,
            state: initial,
            mount: CameraMount::default(),
            time: 0.0,
            crash: None,
            min_wall_distance: f64::INFINITY,
        };
        plant.min_wall_distance = plant.wall_distance();
        plant
    }

    /// Replaces the camera mounting (default: DESIGN section 2).
    pub fn with_camera_mount(mut self, mount: CameraMount) -> Self {
        self.mount = mount;
        self
    }

    /// Hands a command to the autopilot, stamped with the plant's time.
    pub fn command(&mut self, cmd: BodyCommand, convention: CommandConvention) {
        self.controller.set_command(cmd, convention, self.time);
    }

    /// Advances by `dt` seconds in substeps of at most [`MAX_SUBSTEP`].
    /// A non-finite or non-positive `dt` does nothing.
    pub fn step(&mut self, dt: f64) -> StepOutcome {
        if let Some(position) = self.crash {
            return StepOutcome::Crashed { position };
        }
        if !(dt.is_finite() && dt > 0.0) {
            return StepOutcome::Ok;
        }
        let dt = dt.min(MAX_STEP);
        let n = (dt / MAX_SUBSTEP).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        for _ in 0..n {
            let (thrust, torque) = self.controller.update(&self.state, self.time, h);
            self.state = rk4_step(&self.params, &self.state, thrust, torque, h);
            self.time += h;
            let wall = self.wall_distance();
            self.min_wall_distance = self.min_wall_distance.min(wall);
            let r = self.params.collision_radius;
            if wall < r || self.state.position.z < r {
                let position = self.state.position;
                self.crash = Some(position);
                self.state.velocity = Vector3::zeros();
                self.state.angular_velocity = Vector3::zeros();
                return StepOutcome::Crashed { position };
            }
        }
        StepOutcome::Ok
    }

    /// Lets `dt` seconds pass with the drone resting on the floor, motors
    /// off ([`Flight`]'s landed phase): time advances, the state does not,
    /// and no collision is checked (the floor is what it rests on). A
    /// non-finite or non-positive `dt` does nothing.
    pub fn rest(&mut self, dt: f64) {
        if dt.is_finite() && dt > 0.0 && self.crash.is_none() {
            self.time += dt.min(MAX_STEP);
        }
    }

    /// Puts the drone down where it is, its body centre at `height`: level,
    /// at rest, keeping its yaw, the autopilot's integrators and last
    /// command cleared (a touchdown ends the flight that wound them up).
    pub fn settle(&mut self, height: f64) {
        if self.crash.is_some() || !height.is_finite() {
            return;
        }
        let (_, _, yaw) = self.state.attitude.euler_angles();
        let position = Vector3::new(self.state.position.x, self.state.position.y, height);
        self.state = QuadState::hovering_at(position, yaw);
        self.controller.reset();
    }

    /// Distance of the body centre in front of the wall plane (negative
    /// once through it).
    fn wall_distance(&self) -> f64 {
        -self.state.position.y
    }

    /// Plant time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn state(&self) -> &QuadState {
        &self.state
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn params(&self) -> &QuadParams {
        &self.params
    }

    pub fn controller(&self) -> &OnboardController {
        &self.controller
    }

    pub fn camera_mount(&self) -> &CameraMount {
        &self.mount
    }

    /// Whether the drone has hit the wall or the floor.
    pub fn crashed(&self) -> bool {
        self.crash.is_some()
    }

    /// Where it crashed, if it did.
    pub fn crash_position(&self) -> Option<Vector3<f64>> {
        self.crash
    }

    /// The smallest distance of the body centre to the wall seen so far
    /// (including the initial state), m: the "overshoot toward the wall"
    /// metric.
    pub fn min_wall_distance(&self) -> f64 {
        self.min_wall_distance
    }

    /// wT_b: the body pose in the world.
    pub fn body_pose_world(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.state.position), self.state.attitude)
    }

    /// wT_c = wT_b * bT_c: the camera optical frame in the world.
    pub fn camera_pose_world(&self) -> Isometry3<f64> {
        self.body_pose_world() * self.mount.body_from_camera()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    const FRAME: f64 = 1.0 / 30.0;

    fn plant_at(x: f64, y: f64, z: f64) -> Plant {
        Plant::new(
            QuadParams::default(),
            OnboardLimits::default(),
            World::new(WorldKind::Ideal),
            QuadState::hovering_at(Vector3::new(x, y, z), FRAC_PI_2),
        )
    }

    fn tilt(s: &QuadState) -> f64 {
        let up = s.attitude * Vector3::z();
        up.z.clamp(-1.0, 1.0).acos()
    }

    /// Sends `cmd` every frame for `seconds`; returns the largest tilt seen.
    fn fly(p: &mut Plant, cmd: BodyCommand, conv: CommandConvention, seconds: f64) -> f64 {
        let mut max_tilt: f64 = 0.0;
        for _ in 0..(seconds / FRAME).round() as usize {
            p.command(cmd, conv);
            assert_eq!(p.step(FRAME), StepOutcome::Ok);
            max_tilt = max_tilt.max(tilt(p.state()));
        }
        max_tilt
    }

    #[test]
    fn hover_holds_position() {
        let mut p = plant_at(-1.0, -2.5, 1.5);
        let start = p.state().position;
        for _ in 0..150 {
            assert_eq!(p.step(FRAME), StepOutcome::Ok);
        }
        assert!((p.time() - 5.0).abs() < 1e-9);
        assert!((p.state().position - start).norm() < 1e-3);
    }

    #[test]
    fn forward_velocity_is_reached_without_exceeding_max_tilt() {
        let mut p = plant_at(-1.0, -2.5, 1.5);
        let cmd = BodyCommand::new(0.5, 0.0, 0.0, 0.0);
        let mut max_tilt: f64 = 0.0;
        let mut peak: f64 = 0.0;
        let mut v_at_1s = 0.0;
        for i in 0..90 {
            p.command(cmd, CommandConvention::Velocity);
            assert_eq!(p.step(FRAME), StepOutcome::Ok);
            max_tilt = max_tilt.max(tilt(p.state()));
            let v = p.state().heading_velocity();
            peak = peak.max(v.x);
            if i == 35 {
                v_at_1s = v.x;
            }
        }
        let v = p.state().heading_velocity();
        // Facing +y, forward is world +y.
        assert!((p.state().velocity.y - 0.5).abs() < 0.05, "v = {v:?}");
        assert!(v.y.abs() < 0.02 && v.z.abs() < 0.02);
        assert!(max_tilt <= OnboardLimits::default().max_tilt + 1e-6);
        assert!((v_at_1s - 0.5).abs() < 0.05, "v(1.2 s) = {v_at_1s}");
        assert!(peak < 0.55, "overshoot to {peak}");
    }

    #[test]
    fn large_step_saturates_at_max_tilt() {
        let mut p = plant_at(0.0, -20.0, 1.5);
        let max_tilt = fly(
            &mut p,
            BodyCommand::new(2.0, 0.0, 0.0, 0.0),
            CommandConvention::Velocity,
            2.0,
        );
        let lim = OnboardLimits::default().max_tilt;
        assert!(
            max_tilt <= lim * 1.05,
            "{} > {}",
            max_tilt.to_degrees(),
            lim.to_degrees()
        );
        assert!(max_tilt > lim * 0.9);
    }

    #[test]
    fn vertical_and_yaw_commands() {
        let mut p = plant_at(0.0, -2.0, 1.5);
        fly(
            &mut p,
            BodyCommand::new(0.0, 0.0, 0.4, 0.0),
            CommandConvention::Velocity,
            1.5,
        );
        assert!((p.state().velocity.z - 0.4).abs() < 0.04);
        let mut p = plant_at(0.0, -2.0, 1.5);
        let yaw0 = p.state().yaw();
        fly(
            &mut p,
            BodyCommand::new(0.0, 0.0, 0.0, 0.5),
            CommandConvention::Velocity,
            0.3,
        );
        assert!(
            (p.state().angular_velocity.z - 0.5).abs() < 0.05,
            "w = {}",
            p.state().angular_velocity.z
        );
        fly(
            &mut p,
            BodyCommand::new(0.0, 0.0, 0.0, 0.5),
            CommandConvention::Velocity,
            1.7,
        );
        let turned = p.state().yaw() - yaw0;
        assert!((turned - 1.0).abs() < 0.1, "turned {turned}");
    }

    #[test]
    fn bebop_convention_sets_attitude() {
        let mut p = plant_at(0.0, -10.0, 1.5);
        fly(
            &mut p,
            BodyCommand::new(0.5, 0.0, 0.0, 0.0),
            CommandConvention::Bebop,
            0.5,
        );
        let [roll, pitch, _] = p.state().euler();
        let want = 0.5 * OnboardLimits::default().max_tilt;
        assert!((pitch - want).abs() < 0.02, "pitch {} want {}", pitch, want);
        assert!(roll.abs() < 0.01);
        assert!(p.state().velocity.y > 0.5, "accelerating forward (+y)");
        // Full yaw rate is max_yaw_rate.
        let mut p = plant_at(0.0, -2.0, 1.5);
        fly(
            &mut p,
            BodyCommand::new(0.0, 0.0, 0.0, -1.0),
            CommandConvention::Bebop,
            0.6,
        );
        let r = p.state().angular_velocity.z;
        assert!((r + OnboardLimits::default().max_yaw_rate).abs() < 0.1, "r = {r}");
    }

    #[test]
    fn brakes_to_hover_after_command_timeout() {
        let mut p = plant_at(-1.0, -3.0, 1.5);
        fly(
            &mut p,
            BodyCommand::new(0.5, 0.2, 0.0, 0.0),
            CommandConvention::Velocity,
            2.0,
        );
        assert!(p.state().velocity.norm() > 0.4);
        // No more commands: after 0.2 s the autopilot hovers.
        for _ in 0..60 {
            assert_eq!(p.step(FRAME), StepOutcome::Ok);
        }
        assert!(p.state().velocity.norm() < 0.03, "v = {:?}", p.state().velocity);
    }

    #[test]
    fn nan_command_is_hover() {
        let mut p = plant_at(0.0, -2.0, 1.5);
        let start = p.state().position;
        fly(
            &mut p,
            BodyCommand::new(f64::NAN, f64::INFINITY, 0.0, f64::NEG_INFINITY),
            CommandConvention::Velocity,
            1.0,
        );
        fly(
            &mut p,
            BodyCommand::new(f64::NAN, 0.0, 0.0, 0.0),
            CommandConvention::Bebop,
            1.0,
        );
        assert!(p.state().is_finite());
        assert!((p.state().position - start).norm() < 1e-6);
        assert_eq!(p.step(f64::NAN), StepOutcome::Ok);
        assert!(p.state().is_finite());
    }

    #[test]
    fn flying_into_the_wall_crashes_and_stops() {
        let mut p = plant_at(0.0, -1.0, 1.0);
        let mut crashed = None;
        for _ in 0..300 {
            p.command(BodyCommand::new(1.0, 0.0, 0.0, 0.0), CommandConvention::Velocity);
            if let StepOutcome::Crashed { position } = p.step(FRAME) {
                crashed = Some(position);
                break;
            }
        }
        let position = crashed.unwrap_or_else(|| panic!("no crash, y = {}", p.state().position.y));
        assert!(p.crashed());
        assert!(position.y > -0.2 - 1e-9 && position.y < -0.15);
        assert!(p.min_wall_distance() < 0.2);
        let t = p.time();
        assert_eq!(p.step(FRAME), StepOutcome::Crashed { position });
        assert_eq!(p.time(), t);
        // The floor crashes too.
        let mut p = plant_at(0.0, -2.0, 0.5);
        let mut hit = false;
        for _ in 0..120 {
            p.command(BodyCommand::new(0.0, 0.0, -1.0, 0.0), CommandConvention::Velocity);
            hit |= matches!(p.step(FRAME), StepOutcome::Crashed { .. });
        }
        assert!(hit && p.crashed());
    }

    #[test]
    fn camera_pose_matches_mount() {
        let p = plant_at(0.0, -0.8, 1.0);
        let w_t_c = p.camera_pose_world();
        let origin = w_t_c.translation.vector;
        assert!((origin - Vector3::new(0.0, -0.7, 1.0)).norm() < 1e-12);
        // The optical axis looks at the wall (+y).
        let z = w_t_c.rotation * Vector3::z();
        assert!((z - Vector3::y()).norm() < 1e-12);
        assert!((p.min_wall_distance() - 0.8).abs() < 1e-12);
    }
}
