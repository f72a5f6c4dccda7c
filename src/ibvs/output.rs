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
        let all = [
            self.max_horizontal_speed,
            self.max_vertical_speed,
            self.max_yaw_rate,
        ];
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
}

impl Default for BebopScaling {
    /// Matches the simulated Bebop's onboard limits (plant::controller).
    fn default() -> Self {
        Self {
            speed_at_full_tilt: 2.0,
            max_vertical_speed: 1.0,
            max_yaw_rate: 100f64.to_radians(),
        }
    }
}

/// Maps a saturated body twist to the four cmd_vel fields (linear.x, linear.y,
/// linear.z, angular.z) in the chosen convention; the `bebop` fields are
/// clamped to [-1, 1]. Non-finite input yields the zero twist (hover).
pub fn to_command(
    twist: &Vector4<f64>,
    convention: OutputConvention,
    scaling: &BebopScaling,
) -> [f64; 4] {
    if !twist.iter().all(|v| v.is_finite()) {
        return [0.0; 4];
    }
    match convention {
        OutputConvention::Velocity => [twist[0], twist[1], twist[2], twist[3]],
        OutputConvention::Bebop => {
            let f = |v: f64, max: f64| {
                if max > 0.0 {
                    (v / max).clamp(-1.0, 1.0)
                } else {
                    0.0
                }
            };
            [
                f(twist[0], scaling.speed_at_full_tilt),
                f(twist[1], scaling.speed_at_full_tilt),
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
            let c = to_command(&Vector4::from_row_slice(&v), OutputConvention::Bebop, &BebopScaling::default());
            prop_assert!(c.iter().all(|x| (-1.0..=1.0).contains(x)));
        }
    }

    #[test]
    fn nan_becomes_hover() {
        let t = Vector4::new(f64::NAN, 0.0, 0.0, 0.0);
        assert_eq!(Saturation::default().apply(&t), Vector4::zeros());
        assert_eq!(
            to_command(&t, OutputConvention::Bebop, &BebopScaling::default()),
            [0.0; 4]
        );
    }

    #[test]
    fn small_twist_is_untouched() {
        let t = Vector4::new(0.1, -0.1, 0.05, 0.1);
        assert_eq!(Saturation::default().apply(&t), t);
        let c = to_command(&t, OutputConvention::Bebop, &BebopScaling::default());
        assert!((c[0] - 0.05).abs() < 1e-12 && (c[2] - 0.05).abs() < 1e-12);
    }
}
