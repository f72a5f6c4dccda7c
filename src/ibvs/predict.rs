//! Delay compensation for the servo: the commands in flight, the drone's
//! velocity response to them, and the features predicted to the time a new
//! command acts.
//!
//! A frame captured at `t` is answered with a command that reaches the
//! drone at `t + h` (the video stream, the servo's own time, the command's
//! way back). Meanwhile the drone keeps moving under the commands already
//! sent. The autopilot follows a velocity command with a lag (about a
//! first-order response, time constant `tau`), so the velocity at any time
//! follows from the commands and the times they act ([`CommandHistory`]).
//! The features move as `s_dot = L(s, Z) cV_b J q` (the law's own model),
//! so integrating that along the predicted velocity gives the features at
//! `t + h` ([`propagate`]). With `lag_compensation` the law also leads the
//! lag: the error it acts on is the one at `t + h + tau` with the velocity
//! at `t + h` held, so that `q = lambda * L4^+ (e - tau L4 v)`; for a
//! first-order lag that makes the closed loop `e_dot = -lambda e` again
//! (poles at `-lambda` and `-1/tau`), so lambda is no longer bounded by
//! the lag (about 2 for 0.25 s without it) but by the frame rate and the
//! noise.
//!
//! Everything here is on the image stamps' clock and uses nalgebra only.

use std::collections::VecDeque;

use nalgebra::{Point2, SMatrix, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use super::features::Corners;
use super::interaction::point_interaction;
use super::IbvsError;

/// How the servo predicts (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PredictionConfig {
    /// Capture-to-action delay that no clock of the servo sees, s: on a
    /// Bebop 2 the WiFi video stream before the driver stamps the image
    /// (about 0.1-0.2 s) plus the command's way to the drone. The servo
    /// adds the image's age when it arrives (stamp vs now, where the
    /// stamps are taken at capture) and its own processing time.
    pub delay: f64,
    /// First-order time constant of the autopilot's velocity response
    /// (horizontal and vertical), s (0: the drone takes the commanded
    /// velocity at once).
    pub velocity_time_constant: f64,
    /// The same for the yaw rate, s (the yaw-rate loop is faster).
    pub yaw_rate_time_constant: f64,
    /// Lead the velocity lag (act on the error one time constant later).
    pub lag_compensation: bool,
    /// Weight of a new measurement in the feature and depth filter, (0, 1]
    /// (1: no filter). The rest is the previous estimate moved by the
    /// commands in flight, so the filter lags only the model's errors.
    pub measurement_weight: f64,
    /// A command stops acting this long after it arrives unless another
    /// follows (bebop_autonomy's cmd_vel watchdog: 0.2 s), s.
    pub command_hold: f64,
    /// A measurement further than this plus the predicted motion since the
    /// last frame from the prediction (largest coordinate, normalized
    /// units) is an outlier too.
    pub max_innovation: f64,
    /// A frame whose corners are further than this (normalized units)
    /// from the predicted corners moved by the best similarity
    /// ([`similarity_misfit`]) is an outlier: the filter keeps its
    /// prediction instead (the network misplacing corners next to an
    /// occluder, verified all the same).
    pub outlier_gate: f64,
    /// Outliers that agree with each other (within the same gates) this
    /// many frames in a row are a view that really changed: the filter
    /// restarts from the measurement. Outliers that flicker (an occluder's
    /// edge) never restart it.
    pub agree_frames: u32,
    /// With a measured horizontal velocity: the weight per frame of the
    /// estimate of the autopilot's velocity offset (the drone flying
    /// slower or faster than commanded, as an integrator that wound up
    /// while braking makes it), which the command then cancels; 0: off.
    pub offset_gain: f64,
}

impl Default for PredictionConfig {
    /// One frame (33 ms) of delay, a 0.2 s velocity lag (the simulated
    /// Bebop 2's P gain alone gives 0.25 s; with its integrator the
    /// response is faster at first, and 0.2 s converged fastest from the
    /// paper's start: README, *Fast servo*) and the 0.07 s yaw-rate lag,
    /// compensated, measurements weighted 0.5, the driver's 0.2 s
    /// watchdog, outliers beyond 3 px of shape or 8 px of jump (at
    /// f = 462 px: the servo hovers on them) until 10 of them in a row
    /// agree with each other.
    fn default() -> Self {
        Self {
            delay: 1.0 / 30.0,
            velocity_time_constant: 0.2,
            yaw_rate_time_constant: 0.07,
            lag_compensation: true,
            measurement_weight: 0.5,
            command_hold: 0.2,
            max_innovation: 8.0 / 462.137,
            outlier_gate: 3.0 / 462.137,
            agree_frames: 10,
            offset_gain: 0.0,
        }
    }
}

impl PredictionConfig {
    pub fn validate(&self) -> Result<(), IbvsError> {
        let ok = self.delay.is_finite()
            && (0.0..=2.0).contains(&self.delay)
            && self.velocity_time_constant.is_finite()
            && (0.0..=5.0).contains(&self.velocity_time_constant)
            && self.yaw_rate_time_constant.is_finite()
            && (0.0..=5.0).contains(&self.yaw_rate_time_constant)
            && self.measurement_weight.is_finite()
            && self.measurement_weight > 0.0
            && self.measurement_weight <= 1.0
            && self.command_hold.is_finite()
            && self.command_hold > 0.0
            && self.max_innovation.is_finite()
            && self.max_innovation > 0.0
            && self.outlier_gate.is_finite()
            && self.outlier_gate > 0.0
            && self.offset_gain.is_finite()
            && (0.0..=1.0).contains(&self.offset_gain);
        if ok {
            Ok(())
        } else {
            Err(IbvsError::InvalidParameter(format!(
                "prediction needs a delay in 0..2 s, a time constant in 0..5 s, a measurement weight in (0, 1], a positive command hold and innovation limit; got {self:?}"
            )))
        }
    }

    /// The time constants of (vx, vy, vz, wz).
    pub fn time_constants(&self) -> Vector4<f64> {
        let v = self.velocity_time_constant;
        Vector4::new(v, v, v, self.yaw_rate_time_constant)
    }

    /// How far ahead of the action the law looks, per component: the
    /// lag's time constants when it is compensated, else 0.
    pub fn lead(&self) -> Vector4<f64> {
        if self.lag_compensation {
            self.time_constants()
        } else {
            Vector4::zeros()
        }
    }
}

/// The velocity after `dt` of a first-order response with time constants
/// `tau` (per component) from `v` towards the input `u`, and its mean over
/// the interval.
fn first_order(v: &Vector4<f64>, u: &Vector4<f64>, dt: f64, tau: &Vector4<f64>) -> (Vector4<f64>, Vector4<f64>) {
    let mut end = *v;
    let mut mean = *v;
    if dt <= 0.0 {
        return (end, mean);
    }
    for i in 0..4 {
        if tau[i] <= 0.0 {
            end[i] = u[i];
            mean[i] = u[i];
        } else {
            let decay = (-dt / tau[i]).exp();
            end[i] = u[i] + (v[i] - u[i]) * decay;
            mean[i] = u[i] + (v[i] - u[i]) * (tau[i] / dt * (1.0 - decay));
        }
    }
    (end, mean)
}

/// The commands sent and the times they act, and the drone's velocity
/// (vx, vy, vz, wz in the body frame) that follows from them.
#[derive(Debug, Clone)]
pub struct CommandHistory {
    tau: Vector4<f64>,
    hold: f64,
    /// The velocity is known at `anchor_time` ...
    anchor_time: f64,
    anchor_velocity: Vector4<f64>,
    /// ... and the command in force then (acts at, twist).
    anchor_command: Option<(f64, Vector4<f64>)>,
    /// The commands acting after the anchor, in order.
    queue: VecDeque<(f64, Vector4<f64>)>,
}

impl CommandHistory {
    /// An empty history: the drone holds still (hovers) until a command acts.
    /// `time_constants`: of (vx, vy, vz, wz), s.
    pub fn new(time_constants: Vector4<f64>, command_hold: f64) -> Self {
        Self {
            tau: time_constants.map(|t| t.max(0.0)),
            hold: command_hold,
            anchor_time: f64::NEG_INFINITY,
            anchor_velocity: Vector4::zeros(),
            anchor_command: None,
            queue: VecDeque::new(),
        }
    }

    /// Forgets everything (the drone is taken to hover).
    pub fn reset(&mut self) {
        *self = Self::new(self.tau, self.hold);
    }

    /// Records a command that acts at `acts_at`. Commands act in the order
    /// they are sent, so one that would overtake the previous acts with it.
    /// Returns the time it acts, or `None` (ignored) for a non-finite input.
    pub fn push(&mut self, acts_at: f64, twist: Vector4<f64>) -> Option<f64> {
        if !(acts_at.is_finite() && twist.iter().all(|v| v.is_finite())) {
            return None;
        }
        let last = self.queue.back().map(|c| c.0).or(self.anchor_command.map(|c| c.0));
        let at = last.map_or(acts_at, |l| acts_at.max(l)).max(self.anchor_time);
        self.queue.push_back((at, twist));
        Some(at)
    }

    /// When the last command acts.
    pub fn last_act(&self) -> Option<f64> {
        self.queue.back().map(|c| c.0).or(self.anchor_command.map(|c| c.0))
    }

    /// The command in force at `t` (zero after the hold runs out), and the
    /// time at which that changes next.
    fn input_at(&self, t: f64) -> (Vector4<f64>, f64) {
        let mut current = self.anchor_command;
        let mut next_change = f64::INFINITY;
        for &(at, q) in &self.queue {
            if at <= t {
                current = Some((at, q));
            } else {
                next_change = at;
                break;
            }
        }
        match current {
            Some((at, q)) if t < at + self.hold => (q, next_change.min(at + self.hold)),
            _ => (Vector4::zeros(), next_change),
        }
    }

    /// Walks the velocity from the anchor to `t0`, then over `[t0, t1]`
    /// in pieces of at most `max_dt`, calling `f(dt, mean velocity)` on
    /// each piece; returns the velocity at `t1`.
    fn walk(&self, t0: f64, t1: f64, max_dt: f64, mut f: impl FnMut(f64, &Vector4<f64>)) -> Vector4<f64> {
        let mut v = self.anchor_velocity;
        let mut t = if self.anchor_time.is_finite() {
            self.anchor_time
        } else {
            // Nothing before the first command: the drone was still.
            self.queue.front().map_or(t0, |c| c.0.min(t0))
        };
        let max_dt = if max_dt > 0.0 { max_dt } else { f64::INFINITY };
        while t < t1 {
            let (u, change) = self.input_at(t);
            let in_window = t >= t0;
            let end = if in_window {
                change.min(t1).min(t + max_dt)
            } else {
                change.min(t0)
            };
            let dt = end - t;
            if dt <= 0.0 {
                break;
            }
            let (next, mean) = first_order(&v, &u, dt, &self.tau);
            if in_window {
                f(dt, &mean);
            }
            v = next;
            t = end;
        }
        v
    }

    /// The drone's velocity at `t` (at or after the anchor).
    pub fn velocity_at(&self, t: f64) -> Vector4<f64> {
        self.walk(t, t, 0.0, |_, _| {})
    }

    /// The mean velocity over consecutive pieces of `[t0, t1]` (each at
    /// most `max_dt` long, split where a command acts or runs out), with
    /// the velocity at `t1`.
    pub fn pieces(&self, t0: f64, t1: f64, max_dt: f64) -> (Vec<(f64, Vector4<f64>)>, Vector4<f64>) {
        let mut out = Vec::new();
        let end = self.walk(t0, t1, max_dt, |dt, v| out.push((dt, *v)));
        (out, end)
    }

    /// Replaces the horizontal velocity (vx, vy) known at the anchor by a
    /// measured one (odometry at the frame's capture): the model's
    /// velocity drifts from the drone's where the autopilot is not a
    /// first-order lag (an integrator that winds up while braking).
    pub fn correct_horizontal_velocity(&mut self, v: [f64; 2]) {
        if self.anchor_time.is_finite() && v.iter().all(|x| x.is_finite()) {
            self.anchor_velocity[0] = v[0];
            self.anchor_velocity[1] = v[1];
        }
    }

    /// The velocity known at the anchor.
    pub fn anchor_velocity(&self) -> Option<(f64, Vector4<f64>)> {
        self.anchor_time
            .is_finite()
            .then_some((self.anchor_time, self.anchor_velocity))
    }

    /// Moves the anchor to `t`, dropping the commands that are no longer
    /// needed to know the velocity at `t` and after. Times before the
    /// anchor can no longer be asked for.
    pub fn forget_before(&mut self, t: f64) {
        if !(t.is_finite() && t > self.anchor_time) {
            return;
        }
        let v = self.velocity_at(t);
        while let Some(&(at, q)) = self.queue.front() {
            if at <= t {
                self.anchor_command = Some((at, q));
                self.queue.pop_front();
            } else {
                break;
            }
        }
        self.anchor_velocity = v;
        self.anchor_time = t;
    }
}

/// A similarity `w - to = c (z - from)` in complex numbers.
struct SimilarityFit {
    from: (f64, f64),
    to: (f64, f64),
    c: (f64, f64),
}

impl SimilarityFit {
    /// The image of `p`.
    fn apply(&self, p: &Point2<f64>) -> Point2<f64> {
        let ((cr, ci), (zx, zy)) = (self.c, (p.x - self.from.0, p.y - self.from.1));
        Point2::new(self.to.0 + cr * zx - ci * zy, self.to.1 + cr * zy + ci * zx)
    }
}

/// The best similarity image of `predicted` fitted to `measured` (least
/// squares over the corners `used`), about the centres of both. `None`
/// with fewer than two corners or all of them at one point.
fn fit_similarity(predicted: &Corners, measured: &Corners, used: &[usize]) -> Option<SimilarityFit> {
    if used.len() < 2 {
        return None;
    }
    let n = used.len() as f64;
    let mean = |c: &Corners| {
        let (x, y) = used.iter().fold((0.0, 0.0), |(x, y), &i| (x + c[i].x, y + c[i].y));
        (x / n, y / n)
    };
    let (px, py) = mean(predicted);
    let (mx, my) = mean(measured);
    let (mut re, mut im, mut norm) = (0.0, 0.0, 0.0);
    for &i in used {
        let (zx, zy) = (predicted[i].x - px, predicted[i].y - py);
        let (wx, wy) = (measured[i].x - mx, measured[i].y - my);
        re += wx * zx + wy * zy;
        im += wy * zx - wx * zy;
        norm += zx * zx + zy * zy;
    }
    (norm > 0.0 && re.is_finite() && im.is_finite()).then(|| SimilarityFit {
        from: (px, py),
        to: (mx, my),
        c: (re / norm, im / norm),
    })
}

/// How far `measured` is from the best similarity image of `predicted`
/// (least squares over the corners `used`): the largest distance of a used
/// corner, normalized units. A drone's unmodelled motion moves the four
/// corners almost alike (translation, scale, roll); a misplaced corner
/// does not. 0 with fewer than three corners.
pub fn similarity_misfit(predicted: &Corners, measured: &Corners, used: &[usize]) -> f64 {
    if used.len() < 3 {
        return 0.0;
    }
    let Some(fit) = fit_similarity(predicted, measured, used) else {
        return f64::INFINITY;
    };
    used.iter()
        .map(|&i| (measured[i] - fit.apply(&predicted[i])).norm())
        .fold(0.0, f64::max)
}

/// A measurement whose shape is believed only beyond `deadband`
/// (normalized units): within it, [`similarity_onto`] (the prediction's
/// shape, the measurement's position, turn and size); beyond it, the
/// measurement pulled towards that by `deadband` along each corner's
/// line, so that no corner is more than `similarity_misfit - deadband`
/// from the similarity image. An occluder biases a shape by a bounded
/// amount, which the deadband absorbs; a shape the drone's drift changed
/// by more is followed, less the deadband.
pub fn shape_beyond_deadband(predicted: &Corners, measured: &Corners, used: &[usize], deadband: f64) -> Corners {
    // One fit for the image and its misfit (as `similarity_onto` and
    // `similarity_misfit` would each fit it); no fit: the measurement.
    let Some(fit) = fit_similarity(predicted, measured, used) else {
        return *measured;
    };
    let onto = predicted.map(|p| fit.apply(&p));
    let misfit = if used.len() < 3 {
        0.0
    } else {
        used.iter().map(|&i| (measured[i] - onto[i]).norm()).fold(0.0, f64::max)
    };
    // A zero misfit (0 / 0 is NaN) is handled by the clamp: NaN.min(1) is 1.
    let towards_onto = (deadband / misfit).min(1.0);
    [0, 1, 2, 3].map(|i| measured[i] + (onto[i] - measured[i]) * towards_onto)
}

/// `predicted` moved, turned and scaled onto `measured` as well as a
/// similarity can (least squares over the corners `used`; all four
/// corners are mapped): what a measurement says when only its position,
/// turn and size are to be believed, its shape being the prediction's.
/// `measured` itself when no similarity can be fitted.
pub fn similarity_onto(predicted: &Corners, measured: &Corners, used: &[usize]) -> Corners {
    match fit_similarity(predicted, measured, used) {
        Some(fit) => predicted.map(|p| fit.apply(&p)),
        None => *measured,
    }
}

/// Moves the features and their depths along the body twists `pieces`
/// (`(dt, q)`, q = (vx, vy, vz, wz) in the body frame) by `s_dot = L(s, Z)
/// v_c`, `Z_dot = -v_z - Z (w_x y - w_y x)`, `v_c = c_v_b4 q` (midpoint
/// rule per piece). Fails on a point that goes behind the camera.
pub fn propagate(
    corners: &Corners,
    depths: &[f64; 4],
    c_v_b4: &SMatrix<f64, 6, 4>,
    pieces: &[(f64, Vector4<f64>)],
) -> Result<(Corners, [f64; 4]), IbvsError> {
    let mut s = *corners;
    let mut z = *depths;
    let rate = |s: &Corners, z: &[f64; 4], v: &Vector6<f64>| -> Result<([Point2<f64>; 4], [f64; 4]), IbvsError> {
        let mut ds = [Point2::origin(); 4];
        let mut dz = [0.0; 4];
        for i in 0..4 {
            let l = point_interaction(s[i].x, s[i].y, z[i])?;
            let d = l * v;
            ds[i] = Point2::new(d[0], d[1]);
            dz[i] = -v[2] - z[i] * (v[3] * s[i].y - v[4] * s[i].x);
        }
        Ok((ds, dz))
    };
    for (dt, q) in pieces {
        let v = c_v_b4 * q;
        let (ds, dz) = rate(&s, &z, &v)?;
        let mut mid_s = s;
        let mut mid_z = z;
        for i in 0..4 {
            mid_s[i] = Point2::new(s[i].x + 0.5 * dt * ds[i].x, s[i].y + 0.5 * dt * ds[i].y);
            mid_z[i] = z[i] + 0.5 * dt * dz[i];
        }
        let (ds, dz) = rate(&mid_s, &mid_z, &v)?;
        for i in 0..4 {
            s[i] = Point2::new(s[i].x + dt * ds[i].x, s[i].y + dt * ds[i].y);
            z[i] += dt * dz[i];
        }
        if !z.iter().all(|v| v.is_finite() && *v > 1e-3) || !s.iter().all(|p| p.x.is_finite() && p.y.is_finite()) {
            return Err(IbvsError::DegenerateCorners(
                "a predicted corner left the camera's front".into(),
            ));
        }
    }
    Ok((s, z))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ibvs::camera::{CameraMount, PinholeCamera};
    use crate::ibvs::frames::adjoint;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
    use proptest::prelude::*;

    use crate::ibvs::law::selector;

    fn c_v_b4() -> SMatrix<f64, 6, 4> {
        adjoint(&CameraMount::default().body_from_camera().inverse()) * selector()
    }

    fn target() -> [Point3<f64>; 4] {
        [
            Point3::new(-0.15, 0.0, 1.10),
            Point3::new(0.15, 0.0, 1.10),
            Point3::new(0.15, 0.0, 0.90),
            Point3::new(-0.15, 0.0, 0.90),
        ]
    }

    fn view(body: &Isometry3<f64>) -> (Corners, [f64; 4]) {
        let w_t_c = body * CameraMount::default().body_from_camera();
        let mut pts = [Point2::origin(); 4];
        let mut z = [0.0; 4];
        for (i, p) in target().iter().enumerate() {
            let q = w_t_c.inverse() * p;
            pts[i] = PinholeCamera::project_normalized(&q).unwrap();
            z[i] = q.z;
        }
        (pts, z)
    }

    /// Flies a level body with body-frame twist pieces (exact for each
    /// piece by fine Euler steps).
    fn fly(start: &Isometry3<f64>, pieces: &[(f64, Vector4<f64>)]) -> Isometry3<f64> {
        let mut pose = *start;
        for (dt, q) in pieces {
            let n = 2000;
            let h = dt / n as f64;
            for _ in 0..n {
                let v = pose.rotation * Vector3::new(q[0], q[1], q[2]);
                pose = Isometry3::from_parts(
                    Translation3::from(pose.translation.vector + v * h),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q[3] * h) * pose.rotation,
                );
            }
        }
        pose
    }

    #[test]
    fn first_order_matches_its_closed_form() {
        let v = Vector4::new(0.0, 0.0, 0.0, 0.0);
        let u = Vector4::new(1.0, -0.5, 0.2, 0.1);
        let (end, mean) = first_order(&v, &u, 0.25, &Vector4::repeat(0.25));
        assert!((end[0] - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
        // The mean is the integral over the interval divided by its length.
        let n = 100_000;
        let numeric: f64 = (0..n).map(|k| 1.0 - (-(k as f64 + 0.5) / n as f64).exp()).sum::<f64>() / n as f64;
        assert!((mean[0] - numeric).abs() < 1e-8, "{} vs {numeric}", mean[0]);
        let (end, _) = first_order(&v, &u, 0.1, &Vector4::zeros());
        assert_eq!(end, u);
    }

    #[test]
    fn history_follows_the_commands_with_the_lag_and_the_hold() {
        let mut h = CommandHistory::new(Vector4::repeat(0.25), 0.2);
        let u = Vector4::new(0.5, 0.0, 0.0, 0.0);
        // One command every 33 ms from t = 0.1 until 1.0, then silence.
        let mut t = 0.1;
        while t < 1.0 {
            h.push(t, u);
            t += 1.0 / 30.0;
        }
        assert_eq!(h.velocity_at(0.05), Vector4::zeros());
        let v = h.velocity_at(0.6);
        let expected = 0.5 * (1.0 - (-(0.6 - 0.1) / 0.25f64).exp());
        assert!((v[0] - expected).abs() < 1e-9, "{} vs {expected}", v[0]);
        // The last command runs out 0.2 s after it acts: the drone slows.
        let last = h.last_act().unwrap();
        let at_out = h.velocity_at(last + 0.2);
        let later = h.velocity_at(last + 0.7);
        assert!((later[0] - at_out[0] * (-0.5 / 0.25f64).exp()).abs() < 1e-9);
        // Forgetting the past changes nothing about the future.
        let before = h.velocity_at(0.9);
        h.forget_before(0.5);
        assert!((h.velocity_at(0.9) - before).norm() < 1e-12);
        // A command that would overtake the previous one acts with it.
        assert_eq!(h.push(0.2, u), Some(last));
        assert_eq!(h.push(f64::NAN, u), None);
    }

    #[test]
    fn pieces_integrate_the_velocity() {
        let mut h = CommandHistory::new(Vector4::repeat(0.25), 0.2);
        h.push(0.0, Vector4::new(0.4, 0.0, 0.0, 0.0));
        h.push(0.1, Vector4::new(0.4, 0.0, 0.0, 0.0));
        h.push(0.2, Vector4::new(0.4, 0.0, 0.0, 0.0));
        let (pieces, end) = h.pieces(0.05, 0.3, 0.02);
        assert!(pieces.iter().all(|(dt, _)| *dt <= 0.02 + 1e-12));
        let total: f64 = pieces.iter().map(|(dt, _)| dt).sum();
        assert!((total - 0.25).abs() < 1e-12);
        // Displacement: the integral of 0.4 (1 - exp(-t / 0.25)).
        let x = |t: f64| 0.4 * (t - 0.25 * (1.0 - (-t / 0.25f64).exp()));
        let moved: f64 = pieces.iter().map(|(dt, v)| dt * v[0]).sum();
        assert!((moved - (x(0.3) - x(0.05))).abs() < 1e-12);
        assert!((end[0] - 0.4 * (1.0 - (-1.2f64).exp())).abs() < 1e-12);
    }

    proptest! {
        // A similarity's image is fitted exactly; any measurement's fit
        // has no misfit left against it (its shape is the prediction's),
        // shares the measurement's centre, and is the closest such image:
        // no nearby similarity lands nearer the measurement.
        #[test]
        fn the_similarity_onto_a_measurement_keeps_the_predicted_shape(
            pts in proptest::array::uniform8(-0.4..0.4f64),
            (scale, turn, tx, ty) in (0.7..1.4f64, -0.5..0.5f64, -0.2..0.2f64, -0.2..0.2f64),
            noise in proptest::array::uniform8(-0.01..0.01f64),
        ) {
            let predicted: Corners = [0, 1, 2, 3].map(|i| Point2::new(pts[2 * i], pts[2 * i + 1]));
            let spread = predicted.iter().map(|p| (p - predicted[0]).norm()).fold(0.0, f64::max);
            prop_assume!(spread > 0.05);
            let (c, s) = (scale * turn.cos(), scale * turn.sin());
            let moved = predicted.map(|p| Point2::new(c * p.x - s * p.y + tx, s * p.x + c * p.y + ty));
            let all = [0, 1, 2, 3];
            let fitted = similarity_onto(&predicted, &moved, &all);
            for i in 0..4 {
                prop_assert!((fitted[i] - moved[i]).norm() < 1e-12);
            }
            let measured: Corners = [0, 1, 2, 3].map(|i| moved[i] + nalgebra::Vector2::new(noise[2 * i], noise[2 * i + 1]));
            let fitted = similarity_onto(&predicted, &measured, &all);
            prop_assert!(similarity_misfit(&predicted, &fitted, &all) < 1e-12);
            let centre = |c: &Corners| c.iter().fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords) / 4.0;
            prop_assert!((centre(&fitted) - centre(&measured)).norm() < 1e-12);
            let cost = |c: &Corners| (0..4).map(|i| (c[i] - measured[i]).norm_squared()).sum::<f64>();
            // Perturbing the fitted similarity (its scale-turn and shift)
            // only moves it further from the measurement.
            let (pc, mc) = (centre(&predicted), centre(&fitted));
            let z = |p: &Point2<f64>| p.coords - pc;
            prop_assume!(z(&predicted[1]).norm() > 0.01);
            // The fitted scale-turn, read back from one corner (a
            // similarity maps every corner by the same one).
            let (re, im) = {
                let a = z(&predicted[1]);
                let b = fitted[1].coords - mc;
                let n = a.norm_squared();
                ((b.x * a.x + b.y * a.y) / n, (b.y * a.x - b.x * a.y) / n)
            };
            for (dre, dim, dx, dy) in [(1e-3, 0.0, 0.0, 0.0), (-1e-3, 0.0, 0.0, 0.0), (0.0, 1e-3, 0.0, 0.0), (0.0, -1e-3, 0.0, 0.0), (0.0, 0.0, 1e-3, 0.0), (0.0, 0.0, 0.0, -1e-3)] {
                let other = predicted.map(|p| {
                    let v = z(&p);
                    Point2::new(mc.x + dx + (re + dre) * v.x - (im + dim) * v.y, mc.y + dy + (re + dre) * v.y + (im + dim) * v.x)
                });
                prop_assert!(cost(&other) >= cost(&fitted) - 1e-15);
            }
        }
    }

    proptest! {
        // Within the deadband the shape is the prediction's (the
        // similarity image); beyond it each corner is pulled towards that
        // image by the deadband's share of its misfit, so the largest
        // distance left is the misfit less the deadband, and the result's
        // position is the measurement's.
        #[test]
        fn a_shape_is_believed_only_beyond_the_deadband(
            pts in proptest::array::uniform8(-0.4..0.4f64),
            (scale, turn, tx, ty) in (0.7..1.4f64, -0.5..0.5f64, -0.2..0.2f64, -0.2..0.2f64),
            bend in proptest::array::uniform8(-0.02..0.02f64),
            deadband in 0.0..0.02f64,
        ) {
            let predicted: Corners = [0, 1, 2, 3].map(|i| Point2::new(pts[2 * i], pts[2 * i + 1]));
            let spread = predicted.iter().map(|p| (p - predicted[0]).norm()).fold(0.0, f64::max);
            prop_assume!(spread > 0.05);
            let (c, s) = (scale * turn.cos(), scale * turn.sin());
            let measured: Corners = [0, 1, 2, 3].map(|i| {
                let p = predicted[i];
                Point2::new(c * p.x - s * p.y + tx + bend[2 * i], s * p.x + c * p.y + ty + bend[2 * i + 1])
            });
            let all = [0, 1, 2, 3];
            let misfit = similarity_misfit(&predicted, &measured, &all);
            let onto = similarity_onto(&predicted, &measured, &all);
            let got = shape_beyond_deadband(&predicted, &measured, &all, deadband);
            let left = (0..4).map(|i| (got[i] - onto[i]).norm()).fold(0.0, f64::max);
            if misfit <= deadband {
                prop_assert!(left < 1e-12, "{left} left within the deadband");
            } else {
                prop_assert!((left - (misfit - deadband)).abs() < 1e-12, "{left} vs {misfit} - {deadband}");
                // Each corner lies on the segment from the measurement to
                // the similarity image.
                for i in 0..4 {
                    let (a, b) = ((got[i] - measured[i]).norm(), (onto[i] - got[i]).norm());
                    prop_assert!((a + b - (onto[i] - measured[i]).norm()).abs() < 1e-12);
                }
            }
            let centre = |c: &Corners| c.iter().fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords) / 4.0;
            prop_assert!((centre(&got) - centre(&measured)).norm() < 1e-12);
            // No deadband: the measurement itself.
            let raw = shape_beyond_deadband(&predicted, &measured, &all, 0.0);
            for i in 0..4 {
                prop_assert!((raw[i] - measured[i]).norm() < 1e-12);
            }
        }
    }

    proptest! {
        // The propagated features are those seen from where the drone
        // flies along the same twists (no tilt), to within a
        // thousandth of the motion.
        #[test]
        fn propagation_matches_the_projected_motion(
            x in -0.6..0.6f64, y in -2.5..-1.0f64, z in 0.7..1.4f64, yaw in -0.25..0.25f64,
            q in proptest::array::uniform4(-0.5..0.5f64),
            dt in 0.05..0.4f64,
        ) {
            let start = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2 + yaw),
            );
            let (s0, z0) = view(&start);
            let cam = PinholeCamera::paper();
            prop_assume!(s0.iter().all(|p| cam.contains(&cam.normalized_to_pixel(*p), 0.0)));
            let twist = Vector4::new(q[0], q[1], q[2], q[3] * 0.8);
            let n = (dt / 0.01).ceil() as usize;
            let pieces: Vec<_> = (0..n).map(|_| (dt / n as f64, twist)).collect();
            let (s1, z1) = propagate(&s0, &z0, &c_v_b4(), &pieces).unwrap();
            let (truth, zt) = view(&fly(&start, &pieces));
            let motion: f64 = (0..4).map(|i| (truth[i] - s0[i]).norm()).fold(0.0, f64::max);
            for i in 0..4 {
                prop_assert!((s1[i] - truth[i]).norm() < 1e-3 * motion.max(1e-3) + 1e-6,
                    "corner {i}: {:?} vs {:?} (motion {motion})", s1[i], truth[i]);
                prop_assert!((z1[i] - zt[i]).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn propagation_against_finite_differences() {
        // One tiny step is L v_c: the rate equals the finite difference of
        // the projected motion.
        let start = Isometry3::from_parts(
            Translation3::new(0.2, -1.5, 1.2),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2 + 0.1),
        );
        let (s0, z0) = view(&start);
        let q = Vector4::new(0.3, -0.2, 0.1, 0.4);
        let h = 1e-6;
        let (s1, _) = propagate(&s0, &z0, &c_v_b4(), &[(h, q)]).unwrap();
        let (truth, _) = view(&fly(&start, &[(h, q)]));
        for i in 0..4 {
            let rate = (s1[i] - s0[i]) / h;
            let expected = (truth[i] - s0[i]) / h;
            assert!((rate - expected).norm() < 1e-4, "{rate:?} vs {expected:?}");
        }
    }

    #[test]
    fn history_predicts_a_delayed_lagging_plant() {
        // A plant that takes each command `delay` after its frame and
        // follows it with a first-order lag (fine Euler steps), fed 30 Hz
        // commands of a changing direction: the history, told the same
        // delay, knows its velocity at any time.
        let (tau, delay, hold) = (0.25, 0.15, 0.2);
        let mut h = CommandHistory::new(Vector4::new(tau, tau, tau, 0.07), hold);
        let command = |k: usize| {
            let t = k as f64 / 30.0;
            Vector4::new(0.5 * (2.0 * t).sin(), 0.3 * (3.0 * t).cos(), -0.2, 0.4 * t.sin())
        };
        let mut sent = Vec::new();
        for k in 0..90 {
            let at = k as f64 / 30.0 + delay;
            h.push(at, command(k));
            sent.push((at, command(k)));
        }
        let dt = 1e-5;
        let mut v = Vector4::zeros();
        let mut t = 0.0;
        let mut checks = 0;
        for check in [0.1, 0.5, 1.234, 2.0, 3.1] {
            while t < check - 1e-12 {
                let u = sent
                    .iter()
                    .rev()
                    .find(|(at, _)| *at <= t)
                    .map_or(Vector4::zeros(), |c| c.1);
                let rate = (u - v).component_div(&Vector4::new(tau, tau, tau, 0.07));
                v += rate * dt;
                t += dt;
            }
            let predicted = h.velocity_at(check);
            assert!((predicted - v).norm() < 1e-3, "t = {check}: {predicted:?} vs {v:?}");
            checks += 1;
        }
        assert_eq!(checks, 5);
        // After the last command runs out, the plant hovers (the driver's
        // watchdog): the prediction decays to zero.
        let end = h.last_act().unwrap() + hold + 2.0;
        assert!(h.velocity_at(end).norm() < 0.01);
    }

    #[test]
    fn a_similarity_fits_exactly_and_a_moved_corner_does_not() {
        let p: Corners = [
            Point2::new(-0.2, -0.1),
            Point2::new(0.2, -0.12),
            Point2::new(0.21, 0.1),
            Point2::new(-0.19, 0.11),
        ];
        let (c, s, t) = (0.1f64.cos() * 1.3, 0.1f64.sin() * 1.3, (0.05, -0.02));
        let q = p.map(|v| Point2::new(c * v.x - s * v.y + t.0, s * v.x + c * v.y + t.1));
        let all = [0, 1, 2, 3];
        assert!(similarity_misfit(&p, &q, &all) < 1e-12);
        let mut bad = q;
        bad[1].x -= 0.03;
        let misfit = similarity_misfit(&p, &bad, &all);
        assert!(misfit > 0.01 && misfit < 0.03, "{misfit}");
        // Left out, the moved corner does not count.
        assert!(similarity_misfit(&p, &bad, &[0, 2, 3]) < 1e-12);
        assert_eq!(similarity_misfit(&p, &bad, &[0, 2]), 0.0);
    }

    #[test]
    fn config_is_validated() {
        assert!(PredictionConfig::default().validate().is_ok());
        for bad in [
            PredictionConfig {
                delay: -0.1,
                ..Default::default()
            },
            PredictionConfig {
                measurement_weight: 0.0,
                ..Default::default()
            },
            PredictionConfig {
                velocity_time_constant: f64::NAN,
                ..Default::default()
            },
        ] {
            assert!(bad.validate().is_err());
        }
    }
}
