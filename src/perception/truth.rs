//! The ground-truth detector: the true projected corners, optionally with
//! seeded pixel noise, behind the same trait as the CNN.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr_normal::standard_normal;

use super::{CornerDetector, DetectError, Detection, Frame};

/// Returns the frame's ground truth. A corner outside the image is "lost",
/// as it would be for a real detector; occlusion is ignored unless
/// `respect_occlusion` is set.
#[derive(Debug, Clone)]
pub struct TruthDetector {
    /// Standard deviation of Gaussian noise added to each coordinate, pixels.
    pub pixel_noise_std: f64,
    pub respect_occlusion: bool,
    rng: ChaCha8Rng,
}

impl Default for TruthDetector {
    /// Exact corners, occlusion ignored.
    fn default() -> Self {
        Self::new(0.0, false, 0)
    }
}

impl TruthDetector {
    pub fn new(pixel_noise_std: f64, respect_occlusion: bool, seed: u64) -> Self {
        Self {
            pixel_noise_std,
            respect_occlusion,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl CornerDetector for TruthDetector {
    fn name(&self) -> &str {
        "truth"
    }

    fn needs_image(&self) -> bool {
        false
    }

    fn detect(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError> {
        let truth = frame.ground_truth.ok_or(DetectError::NoGroundTruth)?;
        let seen = if self.respect_occlusion {
            truth.visible
        } else {
            truth.in_image
        };
        if let Some(i) = seen.iter().position(|v| !v) {
            return Err(DetectError::TargetLost(format!("corner {} is not visible", i + 1)));
        }
        let mut corners = truth.corners;
        if self.pixel_noise_std > 0.0 {
            for c in corners.iter_mut() {
                c.x += self.pixel_noise_std * standard_normal(&mut self.rng);
                c.y += self.pixel_noise_std * standard_normal(&mut self.rng);
            }
        }
        Ok(Detection {
            corners,
            confidence: [1.0; 4],
            source: crate::perception::CornerSource::Detector,
        })
    }
}

/// A Box-Muller standard normal, so that no distribution crate is needed.
mod rand_distr_normal {
    use rand::Rng;

    pub fn standard_normal<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::GroundTruth;
    use nalgebra::Point2;

    fn truth(in_image: [bool; 4]) -> GroundTruth {
        GroundTruth {
            corners: [
                Point2::new(200.0, 150.0),
                Point2::new(400.0, 150.0),
                Point2::new(400.0, 300.0),
                Point2::new(200.0, 300.0),
            ],
            visible: in_image,
            in_image,
        }
    }

    #[test]
    fn returns_exact_corners_without_noise() {
        let gt = truth([true; 4]);
        let d = TruthDetector::default()
            .detect(&Frame {
                stamp: 0.0,
                image: None,
                ground_truth: Some(&gt),
            })
            .unwrap();
        assert_eq!(d.corners, gt.corners);
    }

    #[test]
    fn a_corner_out_of_view_is_a_lost_target() {
        let gt = truth([true, true, false, true]);
        let r = TruthDetector::default().detect(&Frame {
            stamp: 0.0,
            image: None,
            ground_truth: Some(&gt),
        });
        assert!(matches!(r, Err(DetectError::TargetLost(_))));
        let r = TruthDetector::default().detect(&Frame {
            stamp: 0.0,
            image: None,
            ground_truth: None,
        });
        assert_eq!(r, Err(DetectError::NoGroundTruth));
    }

    #[test]
    fn noise_is_seeded_and_has_the_requested_spread() {
        let gt = truth([true; 4]);
        let frame = Frame {
            stamp: 0.0,
            image: None,
            ground_truth: Some(&gt),
        };
        let mut a = TruthDetector::new(2.0, false, 7);
        let mut b = TruthDetector::new(2.0, false, 7);
        let mut sum_sq = 0.0;
        let n = 2000;
        for _ in 0..n {
            let da = a.detect(&frame).unwrap();
            let db = b.detect(&frame).unwrap();
            assert_eq!(da, db);
            sum_sq += (da.corners[0].x - 200.0).powi(2);
        }
        let std = (sum_sq / n as f64).sqrt();
        assert!((std - 2.0).abs() < 0.2, "std {std}");
    }
}
