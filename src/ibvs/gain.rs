//! Control gains: the paper's constant lambda and ViSP's adaptive gain.

use serde::{Deserialize, Serialize};

use super::IbvsError;

/// lambda as a function of the error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Gain {
    /// The paper's choice: lambda = 0.1, slow (about 40 s) but gentle.
    Constant { lambda: f64 },
    /// ViSP's `vpAdaptiveGain`: high near convergence (where a constant gain
    /// would crawl), low far away (where it would saturate the drone).
    /// `lambda(x) = (at_zero - at_infinity) * exp(-slope_at_zero * x / (at_zero - at_infinity)) + at_infinity`,
    /// with `x = ||e||_inf`.
    Adaptive {
        at_zero: f64,
        at_infinity: f64,
        slope_at_zero: f64,
    },
}

impl Default for Gain {
    /// The paper's constant 0.1.
    fn default() -> Self {
        Gain::Constant { lambda: 0.1 }
    }
}

impl Gain {
    /// Adaptive gain tuned for the simulated Bebop 2: about 2.0 near the goal,
    /// 0.5 far from it. Chosen by running the paper's experiment (see README).
    pub fn adaptive_default() -> Self {
        Gain::Adaptive {
            at_zero: 2.0,
            at_infinity: 0.5,
            slope_at_zero: 30.0,
        }
    }

    /// Rejects gains that would make the law diverge or produce NaN.
    pub fn validate(&self) -> Result<(), IbvsError> {
        match *self {
            Gain::Constant { lambda } if lambda.is_finite() && lambda > 0.0 => Ok(()),
            Gain::Constant { lambda } => Err(IbvsError::InvalidParameter(format!("gain {lambda} must be > 0"))),
            Gain::Adaptive {
                at_zero,
                at_infinity,
                slope_at_zero,
            } => {
                let finite = at_zero.is_finite() && at_infinity.is_finite() && slope_at_zero.is_finite();
                if !finite || at_infinity <= 0.0 || at_zero < at_infinity || slope_at_zero <= 0.0 {
                    return Err(IbvsError::InvalidParameter(format!(
                        "adaptive gain needs at_zero >= at_infinity > 0 and slope > 0, got {at_zero}, {at_infinity}, {slope_at_zero}"
                    )));
                }
                Ok(())
            }
        }
    }

    /// lambda for an error whose infinity norm is `error_inf_norm`.
    pub fn value(&self, error_inf_norm: f64) -> f64 {
        match *self {
            Gain::Constant { lambda } => lambda,
            Gain::Adaptive {
                at_zero,
                at_infinity,
                slope_at_zero,
            } => {
                let span = at_zero - at_infinity;
                if span <= 0.0 {
                    return at_infinity;
                }
                span * (-slope_at_zero * error_inf_norm / span).exp() + at_infinity
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn adaptive_gain_matches_its_limits_and_slope() {
        let g = Gain::Adaptive {
            at_zero: 4.0,
            at_infinity: 0.4,
            slope_at_zero: 30.0,
        };
        assert!((g.value(0.0) - 4.0).abs() < 1e-12);
        assert!((g.value(1e6) - 0.4).abs() < 1e-12);
        // d lambda / dx at 0 must be -slope_at_zero.
        let h = 1e-7;
        let slope = (g.value(h) - g.value(0.0)) / h;
        assert!((slope + 30.0).abs() < 1e-3, "slope {slope}");
    }

    proptest! {
        #[test]
        fn adaptive_gain_is_monotone_decreasing(a in 0.0..2.0f64, b in 0.0..2.0f64) {
            let g = Gain::adaptive_default();
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            prop_assert!(g.value(lo) >= g.value(hi));
        }
    }

    #[test]
    fn invalid_gains_are_rejected() {
        assert!(Gain::Constant { lambda: 0.0 }.validate().is_err());
        assert!(Gain::Constant { lambda: f64::NAN }.validate().is_err());
        assert!(Gain::Adaptive {
            at_zero: 0.1,
            at_infinity: 1.0,
            slope_at_zero: 1.0
        }
        .validate()
        .is_err());
        assert!(Gain::default().validate().is_ok());
        assert!(Gain::adaptive_default().validate().is_ok());
    }
}
