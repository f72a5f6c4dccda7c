//! Frame-to-frame consistency of the corners.
//!
//! Between two frames 33 ms apart the target's image moves almost rigidly
//! (a similarity: shift, rotation, scale), while a corner the detector gets
//! wrong in one frame (hidden for a moment, under a light spot, pulled by a
//! brick joint) jumps on its own. The tracker finds such a corner and sets
//! its confidence to zero, so the law flies on the other three; it keeps
//! the corner's predicted position as the track for the next frame. A
//! corner is carried for at most `max_carried_frames` frames in a row, so a
//! track that was itself wrong gives way to the detector.

use nalgebra::{Point2, Vector2};

use super::Detection;
use crate::ibvs::Corners;

/// Settings of the tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// A corner further than this from where the other three's motion puts
    /// it is inconsistent, px.
    pub max_residual_px: f64,
    /// The other three must agree with one motion to within this (RMS), px.
    pub max_fit_rms_px: f64,
    /// A gap between frames longer than this restarts the track, s.
    pub max_gap_s: f64,
    /// Frames in a row a corner may be carried before the detector wins.
    pub max_carried_frames: u32,
}

impl Default for TrackerConfig {
    /// 3 px, 1 px RMS, 0.25 s (7 frames at 30 Hz) and 15 frames (0.5 s).
    fn default() -> Self {
        Self {
            max_residual_px: 3.0,
            max_fit_rms_px: 1.0,
            max_gap_s: 0.25,
            max_carried_frames: 15,
        }
    }
}

/// A 2-D similarity `p -> R(s, theta) p + t`, as `a = s cos`, `b = s sin`.
#[derive(Debug, Clone, Copy)]
struct Similarity {
    a: f64,
    b: f64,
    t: Vector2<f64>,
}

impl Similarity {
    /// The least-squares similarity from `from` to `to`; `None` when the
    /// points coincide.
    fn fit(from: &[Point2<f64>], to: &[Point2<f64>]) -> Option<Self> {
        let k = from.len() as f64;
        let mean_from = from.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / k;
        let mean_to = to.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / k;
        let (mut dot, mut cross, mut norm) = (0.0, 0.0, 0.0);
        for (p, q) in from.iter().zip(to) {
            let (u, v) = (p.coords - mean_from, q.coords - mean_to);
            dot += u.dot(&v);
            cross += u.x * v.y - u.y * v.x;
            norm += u.norm_squared();
        }
        if norm.is_nan() || norm <= 1e-9 {
            return None;
        }
        let (a, b) = (dot / norm, cross / norm);
        let rotated = Vector2::new(a * mean_from.x - b * mean_from.y, b * mean_from.x + a * mean_from.y);
        Some(Self {
            a,
            b,
            t: mean_to - rotated,
        })
    }

    fn apply(&self, p: &Point2<f64>) -> Point2<f64> {
        Point2::new(
            self.a * p.x - self.b * p.y + self.t.x,
            self.b * p.x + self.a * p.y + self.t.y,
        )
    }
}

/// The tracker's state: the last frame's corners and how long each has
/// been carried.
#[derive(Debug, Clone, Default)]
pub struct CornerTracker {
    config: TrackerConfig,
    last: Option<(f64, Corners)>,
    carried: [u32; 4],
}

/// What [`CornerTracker::update`] did with a detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracked {
    pub detection: Detection,
    /// The corner found inconsistent with the others' motion, if any.
    pub rejected: Option<usize>,
}

impl CornerTracker {
    pub fn new(config: TrackerConfig) -> Self {
        Self {
            config,
            last: None,
            carried: [0; 4],
        }
    }

    /// Forgets the track (the target was lost, or the stream restarted).
    pub fn reset(&mut self) {
        self.last = None;
        self.carried = [0; 4];
    }

    /// Checks one frame's detection against the last one.
    pub fn update(&mut self, stamp: f64, detection: &Detection) -> Tracked {
        let mut out = Tracked {
            detection: *detection,
            rejected: None,
        };
        let finite = detection.corners.iter().all(|p| p.x.is_finite() && p.y.is_finite());
        let previous = match self.last {
            Some((t, prev)) if finite && stamp >= t && stamp - t <= self.config.max_gap_s => prev,
            _ => {
                self.reset();
                if finite {
                    self.last = Some((stamp, detection.corners));
                }
                return out;
            }
        };
        let mut track = detection.corners;
        if let Some((i, predicted)) = self.inconsistent_corner(&previous, &detection.corners) {
            if self.carried[i] < self.config.max_carried_frames {
                self.carried[i] += 1;
                track[i] = predicted;
                out.detection.confidence[i] = 0.0;
                out.rejected = Some(i);
            }
        }
        for (i, c) in self.carried.iter_mut().enumerate() {
            if out.rejected != Some(i) {
                *c = 0;
            }
        }
        self.last = Some((stamp, track));
        out
    }

    /// A detector's result through an optional tracker: a detection is
    /// checked, a failure (target lost, bad frame) restarts the track.
    pub fn check<E>(tracker: Option<&mut Self>, stamp: f64, result: Result<Detection, E>) -> Result<Detection, E> {
        match (result, tracker) {
            (Ok(det), Some(t)) => Ok(t.update(stamp, &det).detection),
            (Err(e), Some(t)) => {
                t.reset();
                Err(e)
            }
            (result, None) => result,
        }
    }

    /// The one corner that does not move with the other three, and where
    /// their motion puts it.
    fn inconsistent_corner(&self, previous: &Corners, current: &Corners) -> Option<(usize, Point2<f64>)> {
        let mut best: Option<(usize, Point2<f64>, f64, f64)> = None;
        for i in 0..4 {
            let others: Vec<usize> = (0..4).filter(|j| *j != i).collect();
            let from: Vec<Point2<f64>> = others.iter().map(|j| previous[*j]).collect();
            let to: Vec<Point2<f64>> = others.iter().map(|j| current[*j]).collect();
            let Some(motion) = Similarity::fit(&from, &to) else {
                continue;
            };
            let rms = (from
                .iter()
                .zip(&to)
                .map(|(p, q)| (motion.apply(p) - q).norm_squared())
                .sum::<f64>()
                / 3.0)
                .sqrt();
            let predicted = motion.apply(&previous[i]);
            let residual = (predicted - current[i]).norm();
            if best.as_ref().map_or(true, |b| rms < b.2) {
                best = Some((i, predicted, rms, residual));
            }
        }
        best.filter(|(_, _, rms, residual)| {
            *rms <= self.config.max_fit_rms_px && *residual > self.config.max_residual_px
        })
        .map(|(i, p, _, _)| (i, p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn quad_at(shift: f64, scale: f64) -> Corners {
        let c = Point2::new(320.0 + shift, 240.0 + 0.5 * shift);
        let (hw, hh) = (100.0 * scale, 65.0 * scale);
        [
            Point2::new(c.x - hw, c.y - hh),
            Point2::new(c.x + hw, c.y - hh),
            Point2::new(c.x + hw, c.y + hh),
            Point2::new(c.x - hw, c.y + hh),
        ]
    }

    fn detection(corners: Corners) -> Detection {
        Detection {
            corners,
            confidence: [0.9; 4],
            source: crate::perception::CornerSource::Detector,
        }
    }

    #[test]
    fn a_rigidly_moving_target_passes_untouched() {
        let mut tracker = CornerTracker::default();
        for k in 0..60 {
            // Approaching and sliding: up to 2 px and 1 % scale per frame.
            let det = detection(quad_at(2.0 * k as f64, 1.0 + 0.01 * k as f64));
            let out = tracker.update(k as f64 / 30.0, &det);
            assert_eq!(out.rejected, None, "frame {k}");
            assert_eq!(out.detection, det);
        }
    }

    #[test]
    fn a_corner_that_jumps_on_its_own_is_left_out_then_taken_back() {
        let mut tracker = CornerTracker::default();
        let dt = 1.0 / 30.0;
        tracker.update(0.0, &detection(quad_at(0.0, 1.0)));
        let mut jumped = quad_at(1.0, 1.0);
        jumped[1] += Vector2::new(-8.0, 9.0);
        let out = tracker.update(dt, &detection(jumped));
        assert_eq!(out.rejected, Some(1));
        assert_eq!(out.detection.confidence, [0.9, 0.0, 0.9, 0.9]);
        assert_eq!(out.detection.corners, jumped, "the corners are reported as detected");
        // Back where the others' motion puts it: accepted again.
        let out = tracker.update(2.0 * dt, &detection(quad_at(2.0, 1.0)));
        assert_eq!(out.rejected, None);
        assert_eq!(out.detection.confidence, [0.9; 4]);
    }

    #[test]
    fn a_corner_off_for_longer_than_the_limit_goes_back_to_the_detector() {
        let config = TrackerConfig::default();
        let mut tracker = CornerTracker::new(config);
        let dt = 1.0 / 30.0;
        tracker.update(0.0, &detection(quad_at(0.0, 1.0)));
        let mut moved = quad_at(0.0, 1.0);
        moved[3] += Vector2::new(10.0, 0.0);
        let rejected = (1..=config.max_carried_frames + 3)
            .filter(|k| tracker.update(*k as f64 * dt, &detection(moved)).rejected == Some(3))
            .count();
        assert_eq!(rejected, config.max_carried_frames as usize);
    }

    #[test]
    fn a_gap_or_a_broken_detection_restarts_the_track() {
        let mut tracker = CornerTracker::default();
        tracker.update(0.0, &detection(quad_at(0.0, 1.0)));
        let mut jumped = quad_at(0.0, 1.0);
        jumped[0] += Vector2::new(12.0, 12.0);
        // Half a second later anything may have happened.
        assert_eq!(tracker.update(0.5, &detection(jumped)).rejected, None);
        let mut broken = jumped;
        broken[2] = Point2::new(f64::NAN, 3.0);
        assert_eq!(tracker.update(0.53, &detection(broken)).rejected, None);
        // The NaN frame left no track behind: the next one starts afresh.
        assert_eq!(tracker.update(0.56, &detection(quad_at(30.0, 1.0))).rejected, None);
        // Time going backwards (a replayed bag) restarts too.
        assert_eq!(tracker.update(0.1, &detection(jumped)).rejected, None);
    }

    proptest! {
        #[test]
        fn the_similarity_fit_recovers_an_exact_similarity(
            scale in 0.5..2.0f64, angle in -1.0..1.0f64, tx in -50.0..50.0f64, ty in -50.0..50.0f64,
            xs in proptest::collection::vec((0.0..640.0f64, 0.0..480.0f64), 3..6),
        ) {
            let truth = Similarity { a: scale * angle.cos(), b: scale * angle.sin(), t: Vector2::new(tx, ty) };
            let from: Vec<Point2<f64>> = xs.iter().map(|(x, y)| Point2::new(*x, *y)).collect();
            prop_assume!(from.iter().any(|p| (p - from[0]).norm() > 5.0));
            let to: Vec<Point2<f64>> = from.iter().map(|p| truth.apply(p)).collect();
            let fit = Similarity::fit(&from, &to).unwrap();
            for (p, q) in from.iter().zip(&to) {
                prop_assert!((fit.apply(p) - q).norm() < 1e-6);
            }
        }
    }
}
