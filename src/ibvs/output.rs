//! Saturation and the mapping of the 4-DOF body twist to the two
//! /bebop/cmd_vel conventions (DESIGN section 3).

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use super::IbvsError;

/// The two meanings of /bebop/cmd_vel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OutputConvention {
    /// m/s and rad/s, as Gazebo's velocity controllers take them.
    #[default]
    Velocity,
    /// bebop_autonomy: every field a fraction in [-1, 1] of the drone's
    /// configured maximum (tilt for linear.x/y, vertical speed, yaw rate).
    Bebop,
}

impl std::str::FromStr for OutputConvention {
    type Err = IbvsError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "velocity" => Ok(Self::Velocity),
            "bebop" => Ok(Self::Bebop),
            other => Err(IbvsError::InvalidParameter(format!(
                "output convention '{other}' (expected velocity or bebop)"
            ))),
        }
    }
}

/// Velocity limits applied to every command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Saturation {
    /// Horizontal speed limit, m/s.
    pub max_horizontal_speed: f64,
    /// Vertical speed limit, m/s.
    pub max_vertical_speed: f64,
    /// Yaw-rate limit, rad/s.
    pub max_yaw_rate: f64,
}

impl Default for Saturation {
    /// Indoor-safe limits, well inside the Bebop 2's envelope: 0.5 m/s
    /// horizontally and vertically, 0.8 rad/s in yaw.
    fn default() -> Self {
        Self {
            max_horizontal_speed: 0.5,
            max_vertical_speed: 0.5,
            max_yaw_rate: 0.8,
        }
    }
}

impl Saturation {
    pub fn validate(&self) -> Result<(), IbvsError> {
        let all = [self.max_horizontal_speed, self.max_vertical_speed, self.max_yaw_rate];
        if all.iter().all(|v| v.is_finite() && *v > 0.0) {
            Ok(())
        } else {
            Err(IbvsError::InvalidParameter(format!(
                "saturation limits {all:?} must be finite and > 0"
            )))
        }
    }

    /// Scales the whole twist by one factor so that every limit holds: the
    /// direction (and so the image-space trajectory) is kept, unlike
    /// clamping each component. Non-finite input yields the zero twist.
    pub fn apply(&self, twist: &Vector4<f64>) -> Vector4<f64> {
        if !twist.iter().all(|v| v.is_finite()) {
            return Vector4::zeros();
        }
        let horizontal = (twist[0] * twist[0] + twist[1] * twist[1]).sqrt();
        let mut scale: f64 = 1.0;
        if horizontal > self.max_horizontal_speed {
            scale = scale.min(self.max_horizontal_speed / horizontal);
        }
        if twist[2].abs() > self.max_vertical_speed {
            scale = scale.min(self.max_vertical_speed / twist[2].abs());
        }
        if twist[3].abs() > self.max_yaw_rate {
            scale = scale.min(self.max_yaw_rate / twist[3].abs());
        }
        twist * scale
    }
}

/// How the `bebop` convention's fractions map to physical units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BebopScaling {
    /// Steady horizontal speed the drone settles at under a full-tilt
    /// command (linear.x = 1), m/s.
    pub speed_at_full_tilt: f64,
    /// The driver's max vertical speed (SpeedSettingsMaxVerticalSpeedCurrent), m/s.
    pub max_vertical_speed: f64,
    /// The driver's max rotation speed (SpeedSettingsMaxRotationSpeedCurrent), rad/s.
    pub max_yaw_rate: f64,
    /// Feedback gain on the measured horizontal velocity. linear.x/y are
    /// tilt (attitude) setpoints, so without feedback the speed follows a
    /// command only through drag, with a time constant m / drag (1.6 s on
    /// the Bebop 2) that makes the servo overshoot; with a measured
    /// velocity (odometry) the fraction becomes
    /// `(v + k (v - v_measured)) / speed_at_full_tilt`, which shortens that
    /// time constant by 1 + k.
    pub velocity_feedback: f64,
}

impl Default for BebopScaling {
    /// Matches the simulated Bebop 2 (plant): a 20 deg max tilt settles at
    /// m g tan(20 deg) / drag = 0.399 * 9.81 * 0.364 / 0.25 = 5.7 m/s; max
    /// vertical speed 1 m/s; max rotation speed 100 deg/s; velocity feedback
    /// 6 (the 1.6 s lag becomes about 0.25 s). On a real drone, measure the
    /// speed at full tilt for the configured max tilt.
    fn default() -> Self {
        Self {
            speed_at_full_tilt: 5.7,
            max_vertical_speed: 1.0,
            max_yaw_rate: 100f64.to_radians(),
            velocity_feedback: 6.0,
        }
    }
}

/// Maps a saturated body twist to the four cmd_vel fields (linear.x, linear.y,
/// linear.z, angular.z) in the chosen convention; the `bebop` fields are
/// clamped to [-1, 1]. `measured` is the drone's measured horizontal velocity
/// in the heading frame (vx, vy), used by the `bebop` convention's velocity
/// feedback when present. Non-finite input yields the zero twist (hover).
pub fn to_command(
    twist: &Vector4<f64>,
    convention: OutputConvention,
    scaling: &BebopScaling,
    measured: Option<[f64; 2]>,
) -> [f64; 4] {
    if !twist.iter().all(|v| v.is_finite()) {
        return [0.0; 4];
    }
    match convention {
        OutputConvention::Velocity => [twist[0], twist[1], twist[2], twist[3]],
        OutputConvention::Bebop => {
            if twist.iter().all(|v| *v == 0.0) {
                // The driver's hover request: the drone brakes by itself.
                return [0.0; 4];
            }
            let f = |v: f64, max: f64| if max > 0.0 { (v / max).clamp(-1.0, 1.0) } else { 0.0 };
            let k = scaling.velocity_feedback;
            let (vx, vy) = match measured {
                Some([mx, my]) if mx.is_finite() && my.is_finite() && k.is_finite() && k > 0.0 => {
                    (twist[0] + k * (twist[0] - mx), twist[1] + k * (twist[1] - my))
                }
                _ => (twist[0], twist[1]),
            };
            [
                f(vx, scaling.speed_at_full_tilt),
                f(vy, scaling.speed_at_full_tilt),
                f(twist[2], scaling.max_vertical_speed),
                f(twist[3], scaling.max_yaw_rate),
            ]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn saturation_keeps_direction_and_limits(v in proptest::array::uniform4(-5.0..5.0f64)) {
            let sat = Saturation::default();
            let t = Vector4::from_row_slice(&v);
            let s = sat.apply(&t);
            prop_assert!((s[0].hypot(s[1])) <= sat.max_horizontal_speed + 1e-12);
            prop_assert!(s[2].abs() <= sat.max_vertical_speed + 1e-12);
            prop_assert!(s[3].abs() <= sat.max_yaw_rate + 1e-12);
            // Parallel: s = k t with 0 < k <= 1.
            if t.norm() > 1e-9 {
                let k = s.dot(&t) / t.norm_squared();
                prop_assert!(k > 0.0 && k <= 1.0 + 1e-12);
                prop_assert!((s - t * k).norm() < 1e-9);
            }
        }

        #[test]
        fn bebop_fields_stay_in_unit_range(v in proptest::array::uniform4(-50.0..50.0f64)) {
            let c = to_command(&Vector4::from_row_slice(&v), OutputConvention::Bebop, &BebopScaling::default(), Some([v[1], v[0]]));
            prop_assert!(c.iter().all(|x| (-1.0..=1.0).contains(x)));
        }
    }

    #[test]
    fn nan_becomes_hover() {
        let t = Vector4::new(f64::NAN, 0.0, 0.0, 0.0);
        assert_eq!(Saturation::default().apply(&t), Vector4::zeros());
        assert_eq!(
            to_command(&t, OutputConvention::Bebop, &BebopScaling::default(), None),
            [0.0; 4]
        );
    }

    #[test]
    fn velocity_feedback_pushes_against_a_lagging_drone() {
        let s = BebopScaling::default();
        let t = Vector4::new(0.3, 0.0, 0.0, 0.0);
        let slow = to_command(&t, OutputConvention::Bebop, &s, Some([0.0, 0.0]));
        let fast = to_command(&t, OutputConvention::Bebop, &s, Some([0.6, 0.0]));
        let open = to_command(&t, OutputConvention::Bebop, &s, None);
        assert!(slow[0] > open[0] && open[0] > 0.0 && fast[0] < 0.0);
        // At the commanded speed the feedback adds nothing.
        let matched = to_command(&t, OutputConvention::Bebop, &s, Some([0.3, 0.0]));
        assert!((matched[0] - open[0]).abs() < 1e-12);
    }

    #[test]
    fn small_twist_is_untouched() {
        let t = Vector4::new(0.1, -0.1, 0.05, 0.1);
        assert_eq!(Saturation::default().apply(&t), t);
        let c = to_command(&t, OutputConvention::Bebop, &BebopScaling::default(), None);
        assert!((c[0] - 0.1 / 5.7).abs() < 1e-12 && (c[2] - 0.05).abs() < 1e-12);
    }
}
