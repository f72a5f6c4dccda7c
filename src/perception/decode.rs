//! Sanity checks on detected corners: the detection must look like the
//! target seen by a camera, or the servo would chase a hallucination.

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use super::{DetectError, Detection};
use crate::ibvs::features::{is_convex, signed_area};

/// Thresholds of the plausibility checks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SanityConfig {
    /// Smallest quadrilateral area, as a share of the image area.
    pub min_area_fraction: f64,
    /// Largest quadrilateral area, as a share of the image area.
    pub max_area_fraction: f64,
    /// Corners must lie at least this far inside the image, px (a corner
    /// pinned to the border is one the model could not see).
    pub border_margin_px: f64,
    /// Below this mean confidence the target counts as not in view.
    pub min_mean_confidence: f64,
    /// Largest ratio between the longest and the shortest side.
    pub max_side_ratio: f64,
}

impl Default for SanityConfig {
    /// A target of at least ~20x15 px and at most 90 % of the image, corners
    /// 1 px inside, mean confidence 0.3, sides within 1:8.
    fn default() -> Self {
        Self {
            min_area_fraction: 0.001,
            max_area_fraction: 0.9,
            border_margin_px: 1.0,
            min_mean_confidence: 0.3,
            max_side_ratio: 8.0,
        }
    }
}

/// Checks a detection in an image of `width` x `height` pixels.
pub fn check(det: &Detection, width: u32, height: u32, config: &SanityConfig) -> Result<(), DetectError> {
    let c = &det.corners;
    if !c.iter().all(|p| p.x.is_finite() && p.y.is_finite()) || !det.confidence.iter().all(|v| v.is_finite()) {
        return Err(DetectError::Implausible("non-finite corner or confidence".into()));
    }
    let mean_conf = det.confidence.iter().sum::<f64>() / 4.0;
    if mean_conf < config.min_mean_confidence {
        return Err(DetectError::TargetLost(format!(
            "mean confidence {mean_conf:.2} below {:.2}",
            config.min_mean_confidence
        )));
    }
    let m = config.border_margin_px;
    for (i, p) in c.iter().enumerate() {
        if p.x < m || p.y < m || p.x > width as f64 - 1.0 - m || p.y > height as f64 - 1.0 - m {
            return Err(DetectError::TargetLost(format!(
                "corner {} at ({:.1}, {:.1}) is at or past the border",
                i + 1,
                p.x,
                p.y
            )));
        }
    }
    if !is_convex(c) {
        return Err(DetectError::Implausible(
            "corners do not form a convex quadrilateral".into(),
        ));
    }
    let area = signed_area(c);
    if area <= 0.0 {
        return Err(DetectError::Implausible(
            "corners are not in the target's clockwise order".into(),
        ));
    }
    let image_area = width as f64 * height as f64;
    if area < config.min_area_fraction * image_area || area > config.max_area_fraction * image_area {
        return Err(DetectError::Implausible(format!(
            "area {:.0} px^2 is implausible",
            area
        )));
    }
    let sides: Vec<f64> = (0..4).map(|i| (c[(i + 1) % 4] - c[i]).norm()).collect();
    let (lo, hi) = sides
        .iter()
        .fold((f64::INFINITY, 0.0_f64), |(lo, hi), s| (lo.min(*s), hi.max(*s)));
    if hi > config.max_side_ratio * lo {
        return Err(DetectError::Implausible(format!("side ratio {:.1} too large", hi / lo)));
    }
    Ok(())
}

/// Orders four points of a quadrilateral seen roughly upright as the
/// target's: top-left, top-right, bottom-right, bottom-left (for detectors
/// that cannot tell the target's own orientation).
pub fn order_upright(points: [Point2<f64>; 4]) -> [Point2<f64>; 4] {
    let cx = points.iter().map(|p| p.x).sum::<f64>() / 4.0;
    let cy = points.iter().map(|p| p.y).sum::<f64>() / 4.0;
    let mut sorted = points;
    // Angle from the centroid, clockwise in image coordinates starting due left (-180 deg), so the
    // upper-left corner of an upright quadrilateral comes first.
    sorted.sort_by(|a, b| {
        let key = |p: &Point2<f64>| {
            let a = (p.y - cy).atan2(p.x - cx);
            (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
        };
        key(a).total_cmp(&key(b))
    });
    sorted
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(c: [(f64, f64); 4]) -> Detection {
        Detection {
            corners: c.map(|(x, y)| Point2::new(x, y)),
            confidence: [0.9; 4],
            source: crate::perception::CornerSource::Detector,
        }
    }

    const GOOD: [(f64, f64); 4] = [(221.0, 174.0), (419.0, 174.0), (419.0, 306.0), (221.0, 306.0)];

    #[test]
    fn a_plausible_target_passes() {
        assert!(check(&det(GOOD), 640, 480, &SanityConfig::default()).is_ok());
    }

    #[test]
    fn implausible_detections_are_rejected() {
        let cfg = SanityConfig::default();
        let mut crossed = GOOD;
        crossed.swap(1, 2);
        assert!(matches!(
            check(&det(crossed), 640, 480, &cfg),
            Err(DetectError::Implausible(_))
        ));
        let mut reversed = GOOD;
        reversed.reverse();
        assert!(
            check(&det(reversed), 640, 480, &cfg).is_err(),
            "counter-clockwise order"
        );
        let tiny = [(300.0, 200.0), (303.0, 200.0), (303.0, 202.0), (300.0, 202.0)];
        assert!(check(&det(tiny), 640, 480, &cfg).is_err());
        let mut at_border = GOOD;
        at_border[0] = (0.0, 174.0);
        assert!(matches!(
            check(&det(at_border), 640, 480, &cfg),
            Err(DetectError::TargetLost(_))
        ));
        let mut nan = GOOD;
        nan[2].0 = f64::NAN;
        assert!(check(&det(nan), 640, 480, &cfg).is_err());
        let mut unsure = det(GOOD);
        unsure.confidence = [0.1; 4];
        assert!(matches!(
            check(&unsure, 640, 480, &cfg),
            Err(DetectError::TargetLost(_))
        ));
        let sliver = [(100.0, 200.0), (600.0, 200.0), (600.0, 230.0), (100.0, 230.0)];
        assert!(check(&det(sliver), 640, 480, &cfg).is_err());
    }

    #[test]
    fn upright_order_is_recovered_from_any_permutation() {
        let pts = GOOD.map(|(x, y)| Point2::new(x, y));
        for perm in [[2, 0, 3, 1], [3, 2, 1, 0], [1, 3, 0, 2]] {
            let shuffled = perm.map(|i| pts[i]);
            assert_eq!(order_upright(shuffled), pts);
        }
    }
}
