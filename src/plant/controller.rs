//! The Bebop's onboard autopilot, as the IBVS node sees it through
//! `/bebop/cmd_vel`: a cascade of velocity -> tilt -> torque loops.
//!
//! Two command conventions are accepted (DESIGN section 3):
//! - [`CommandConvention::Velocity`]: m/s and rad/s in the drone's yaw-only
//!   heading frame, as a Gazebo velocity controller takes them;
//! - [`CommandConvention::Bebop`]: bebop_autonomy's normalized fields in
//!   [-1, 1]; `vx`/`vy` are fractions of the max tilt (an attitude setpoint,
//!   as on the real drone), `vz` of the max vertical speed, `wz` of the max
//!   yaw rate; an all-zero twist means hover.
//!
//! In both, "hover" means actively holding zero velocity, and the autopilot
//! falls back to hover when no command arrived within `command_timeout`
//! (the driver's watchdog), or when a command holds a non-finite field.

use std::fmt;
use std::str::FromStr;

use nalgebra::{UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::dynamics::{QuadParams, QuadState};
use super::PlantError;

/// How the fields of a [`BodyCommand`] are to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CommandConvention {
    /// m/s and rad/s in the heading frame.
    Velocity,
    /// bebop_autonomy's normalized [-1, 1] fields.
    Bebop,
}

impl FromStr for CommandConvention {
    type Err = PlantError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "velocity" => Ok(Self::Velocity),
            "bebop" => Ok(Self::Bebop),
            other => Err(PlantError::UnknownName {
                what: "command convention",
                name: other.to_string(),
                expected: "velocity, bebop",
            }),
        }
    }
}

impl fmt::Display for CommandConvention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Velocity => "velocity",
            Self::Bebop => "bebop",
        })
    }
}

/// The 4-DOF command of a `/bebop/cmd_vel` twist (linear x, y, z and
/// angular z), in the heading frame (x forward, y left, z up).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BodyCommand {
    pub vx: f64,
    pub vy: f64,
    pub vz: f64,
    pub wz: f64,
}

impl BodyCommand {
    /// The all-zero twist: hover.
    pub const HOVER: Self = Self {
        vx: 0.0,
        vy: 0.0,
        vz: 0.0,
        wz: 0.0,
    };

    pub fn new(vx: f64, vy: f64, vz: f64, wz: f64) -> Self {
        Self { vx, vy, vz, wz }
    }

    /// Whether every field is finite.
    pub fn is_finite(&self) -> bool {
        [self.vx, self.vy, self.vz, self.wz].iter().all(|v| v.is_finite())
    }

    /// Whether every field is exactly zero (the Bebop's hover request).
    pub fn is_zero(&self) -> bool {
        [self.vx, self.vy, self.vz, self.wz].iter().all(|v| *v == 0.0)
    }
}

/// Limits of the onboard autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OnboardLimits {
    /// Largest tilt (rad). bebop_autonomy: `PilotingSettingsMaxTiltCurrent`.
    pub max_tilt: f64,
    /// Largest vertical speed (m/s). bebop_autonomy:
    /// `SpeedSettingsMaxVerticalSpeedCurrent`.
    pub max_vertical_speed: f64,
    /// Largest yaw rate (rad/s). bebop_autonomy:
    /// `SpeedSettingsMaxRotationSpeedCurrent`.
    pub max_yaw_rate: f64,
    /// Hover when no command arrived for this long (s): the driver's cmd_vel
    /// watchdog.
    pub command_timeout: f64,
    /// Largest horizontal speed setpoint accepted in the Velocity convention
    /// (m/s). Not a Bebop setting: a simulator safety clamp.
    pub max_horizontal_speed: f64,
}

impl Default for OnboardLimits {
    /// Max tilt 20 deg, max vertical speed 1.0 m/s, max yaw rate 100 deg/s
    /// (the settings bebop_autonomy exposes under the names above; these are
    /// the values this project assumes), watchdog 0.2 s (the driver zeroes
    /// cmd_vel after 0.2 s, DESIGN section 2), horizontal speed clamp 2 m/s.
    fn default() -> Self {
        Self {
            max_tilt: 20f64.to_radians(),
            max_vertical_speed: 1.0,
            max_yaw_rate: 100f64.to_radians(),
            command_timeout: 0.2,
            max_horizontal_speed: 2.0,
        }
    }
}

/// Gains of the cascade. The defaults give a first-order-like response to a
/// velocity step with a time constant of 0.25 s (settles in ~1 s), an
/// attitude loop with a natural frequency of 20 rad/s and damping 0.8 (ten
/// times faster, so the cascade separates), and a yaw-rate loop with a time
/// constant of ~0.07 s (torque-limited to ~0.3 s for a full-rate step).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ControllerGains {
    /// Horizontal velocity P gain, (m/s^2)/(m/s).
    pub velocity_p: f64,
    /// Horizontal velocity I gain, (m/s^2)/m; absorbs model mismatch.
    pub velocity_i: f64,
    /// Vertical velocity P gain.
    pub vertical_p: f64,
    /// Vertical velocity I gain.
    pub vertical_i: f64,
    /// Limit of each integrator's contribution, m/s^2.
    pub integral_limit: f64,
    /// Attitude P gain, (rad/s^2)/rad.
    pub attitude_p: f64,
    /// Attitude D gain on the body rate, (rad/s^2)/(rad/s).
    pub attitude_d: f64,
    /// Yaw-rate P gain, (rad/s^2)/(rad/s).
    pub yaw_rate_p: f64,
}

impl Default for ControllerGains {
    fn default() -> Self {
        Self {
            velocity_p: 4.0,
            velocity_i: 0.8,
            vertical_p: 4.0,
            vertical_i: 0.8,
            integral_limit: 1.5,
            attitude_p: 400.0,
            attitude_d: 32.0,
            yaw_rate_p: 15.0,
        }
    }
}

/// What the autopilot is tracking at a given time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Heading-frame velocity (m/s) and yaw rate (rad/s).
    Velocity { velocity: Vector3<f64>, yaw_rate: f64 },
    /// Roll and pitch (rad), vertical speed (m/s) and yaw rate (rad/s).
    Attitude {
        roll: f64,
        pitch: f64,
        vertical_speed: f64,
        yaw_rate: f64,
    },
}

impl Setpoint {
    /// Zero-velocity hold.
    pub const HOVER: Self = Self::Velocity {
        velocity: Vector3::new(0.0, 0.0, 0.0),
        yaw_rate: 0.0,
    };
}

/// The last command received, with the plant time it arrived at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedCommand {
    pub command: BodyCommand,
    pub convention: CommandConvention,
    pub stamp: f64,
}

/// The cascaded onboard controller. It keeps the integrator states and the
/// last command; [`OnboardController::update`] returns thrust and torque.
#[derive(Debug, Clone)]
pub struct OnboardController {
    pub params: QuadParams,
    pub limits: OnboardLimits,
    pub gains: ControllerGains,
    integral_xy: Vector2<f64>,
    integral_z: f64,
    last: Option<StampedCommand>,
}

impl OnboardController {
    pub fn new(params: QuadParams, limits: OnboardLimits) -> Self {
        Self::with_gains(params, limits, ControllerGains::default())
    }

    pub fn with_gains(params: QuadParams, limits: OnboardLimits, gains: ControllerGains) -> Self {
        Self {
            params,
            limits,
            gains,
            integral_xy: Vector2::zeros(),
            integral_z: 0.0,
            last: None,
        }
    }

    /// Records a command received at plant time `stamp`.
    pub fn set_command(&mut self, command: BodyCommand, convention: CommandConvention, stamp: f64) {
        self.last = Some(StampedCommand {
            command,
            convention,
            stamp,
        });
    }

    /// The last command received, if any.
    pub fn last_command(&self) -> Option<StampedCommand> {
        self.last
    }

    /// Clears integrators and the last command.
    pub fn reset(&mut self) {
        self.integral_xy = Vector2::zeros();
        self.integral_z = 0.0;
        self.last = None;
    }

    /// The setpoint in force at `time`: hover unless a finite, non-stale,
    /// non-zero command is there.
    pub fn setpoint(&self, time: f64) -> Setpoint {
        let Some(last) = self.last else {
            return Setpoint::HOVER;
        };
        let cmd = last.command;
        let age = time - last.stamp;
        let stale = age.is_nan() || age > self.limits.command_timeout;
        if stale || !cmd.is_finite() || cmd.is_zero() {
            return Setpoint::HOVER;
        }
        let l = &self.limits;
        match last.convention {
            CommandConvention::Velocity => {
                let mut h = Vector2::new(cmd.vx, cmd.vy);
                let n = h.norm();
                if n > l.max_horizontal_speed {
                    h *= l.max_horizontal_speed / n;
                }
                let vz = cmd.vz.clamp(-l.max_vertical_speed, l.max_vertical_speed);
                Setpoint::Velocity {
                    velocity: Vector3::new(h.x, h.y, vz),
                    yaw_rate: cmd.wz.clamp(-l.max_yaw_rate, l.max_yaw_rate),
                }
            }
            CommandConvention::Bebop => {
                let f = |v: f64| v.clamp(-1.0, 1.0);
                Setpoint::Attitude {
                    // +x needs nose down = positive pitch about body y (FLU);
                    // +y (left) needs a negative roll.
                    pitch: f(cmd.vx) * l.max_tilt,
                    roll: -f(cmd.vy) * l.max_tilt,
                    vertical_speed: f(cmd.vz) * l.max_vertical_speed,
                    yaw_rate: f(cmd.wz) * l.max_yaw_rate,
                }
            }
        }
    }

    /// One control update at plant time `time` over a step of `dt` seconds:
    /// returns the collective thrust (N) and body torque (N m).
    pub fn update(&mut self, state: &QuadState, time: f64, dt: f64) -> (f64, Vector3<f64>) {
        let p = self.params;
        let g = p.gravity;
        let k = self.gains;
        let dt = if dt.is_finite() && dt > 0.0 { dt } else { 0.0 };
        let v = state.heading_velocity();
        let setpoint = self.setpoint(time);
        let (vz_des, yaw_rate_des) = match setpoint {
            Setpoint::Velocity { velocity, yaw_rate } => (velocity.z, yaw_rate),
            Setpoint::Attitude {
                vertical_speed,
                yaw_rate,
                ..
            } => (vertical_speed, yaw_rate),
        };

        // Vertical loop: PI + drag feed-forward -> vertical acceleration.
        let ez = vz_des - v.z;
        let az_unsat = k.vertical_p * ez + self.integral_z + p.drag.z / p.mass * v.z;
        let az = az_unsat.clamp(-0.7 * g, 0.7 * g);
        if az == az_unsat {
            self.integral_z = (self.integral_z + k.vertical_i * ez * dt).clamp(-k.integral_limit, k.integral_limit);
        }

        // Horizontal loop -> desired roll and pitch (heading frame).
        let (roll_des, pitch_des) = match setpoint {
            Setpoint::Velocity { velocity, .. } => {
                let e = Vector2::new(velocity.x - v.x, velocity.y - v.y);
                let drag_ff = Vector2::new(p.drag.x * v.x, p.drag.y * v.y) / p.mass;
                let a_unsat = e * k.velocity_p + self.integral_xy + drag_ff;
                let fz = g + az;
                let a_max = fz * self.limits.max_tilt.tan();
                let n = a_unsat.norm();
                let a = if n > a_max { a_unsat * (a_max / n) } else { a_unsat };
                if n <= a_max {
                    self.integral_xy += e * (k.velocity_i * dt);
                    let m = self.integral_xy.norm();
                    if m > k.integral_limit {
                        self.integral_xy *= k.integral_limit / m;
                    }
                }
                let pitch = a.x.atan2(fz);
                let roll = (-a.y).atan2((a.x * a.x + fz * fz).sqrt());
                (roll, pitch)
            }
            Setpoint::Attitude { roll, pitch, .. } => (roll, pitch),
        };

        // Thrust: the vertical acceleration, corrected for the current tilt.
        let [roll, pitch, yaw] = state.euler();
        let tilt_cos = (roll.cos() * pitch.cos()).max(0.5);
        let thrust = (p.mass * (g + az) / tilt_cos).clamp(0.0, p.max_thrust);

        // Attitude loop: PD on the quaternion error (body frame), yaw left to
        // the rate loop.
        let q_des = UnitQuaternion::from_euler_angles(roll_des, pitch_des, yaw);
        let mut q_err = state.attitude.inverse() * q_des;
        if q_err.w < 0.0 {
            q_err = UnitQuaternion::new_unchecked(-q_err.into_inner());
        }
        let e = q_err.imag() * 2.0;
        let w = state.angular_velocity;
        let alpha = Vector3::new(
            k.attitude_p * e.x - k.attitude_d * w.x,
            k.attitude_p * e.y - k.attitude_d * w.y,
            k.yaw_rate_p * (yaw_rate_des - w.z),
        );
        let torque = p.inertia.component_mul(&alpha) + w.cross(&p.inertia.component_mul(&w));
        if thrust.is_finite() && torque.iter().all(|t| t.is_finite()) {
            (thrust, torque)
        } else {
            (p.hover_thrust(), Vector3::zeros())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convention_parses_and_prints() {
        assert_eq!(
            "velocity".parse::<CommandConvention>().ok(),
            Some(CommandConvention::Velocity)
        );
        assert_eq!(
            "Bebop".parse::<CommandConvention>().ok(),
            Some(CommandConvention::Bebop)
        );
        assert!("twist".parse::<CommandConvention>().is_err());
        assert_eq!(CommandConvention::Bebop.to_string(), "bebop");
        let json = serde_json::to_string(&CommandConvention::Velocity).unwrap_or_default();
        assert_eq!(json, "\"velocity\"");
    }

    #[test]
    fn stale_nan_and_zero_commands_mean_hover() {
        let mut c = OnboardController::new(QuadParams::default(), OnboardLimits::default());
        assert_eq!(c.setpoint(0.0), Setpoint::HOVER);
        c.set_command(BodyCommand::new(0.5, 0.0, 0.0, 0.0), CommandConvention::Velocity, 1.0);
        assert_ne!(c.setpoint(1.1), Setpoint::HOVER);
        assert_eq!(c.setpoint(1.25), Setpoint::HOVER);
        c.set_command(
            BodyCommand::new(f64::NAN, 0.0, 0.0, 0.0),
            CommandConvention::Velocity,
            2.0,
        );
        assert_eq!(c.setpoint(2.0), Setpoint::HOVER);
        c.set_command(BodyCommand::HOVER, CommandConvention::Bebop, 3.0);
        assert_eq!(c.setpoint(3.0), Setpoint::HOVER);
    }

    #[test]
    fn bebop_fields_are_clamped_fractions() {
        let l = OnboardLimits::default();
        let mut c = OnboardController::new(QuadParams::default(), l);
        c.set_command(BodyCommand::new(2.0, -0.5, 0.5, -1.0), CommandConvention::Bebop, 0.0);
        match c.setpoint(0.0) {
            Setpoint::Attitude {
                roll,
                pitch,
                vertical_speed,
                yaw_rate,
            } => {
                assert!((pitch - l.max_tilt).abs() < 1e-12);
                assert!((roll - 0.5 * l.max_tilt).abs() < 1e-12);
                assert!((vertical_speed - 0.5 * l.max_vertical_speed).abs() < 1e-12);
                assert!((yaw_rate + l.max_yaw_rate).abs() < 1e-12);
            }
            other => panic!("expected attitude setpoint, got {other:?}"),
        }
    }
}
