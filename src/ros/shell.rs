//! ibvs_node's logic without ROS: which lock guards what, when the
//! watchdog hovers, what a frame that took too long publishes. rosrust
//! only wires callbacks to these methods ([`super::ibvs_node`]), so the
//! tests drive the same code with a stalling detector and a poisoned lock.
//!
//! Locks, and why they are separate:
//! - `servo`: held for one frame's processing only. A stalled inference
//!   holds it, so nothing on the hover path takes it.
//! - `answer`: when a command was last published and the desired corners
//!   for the watchdog's state; taken for microseconds.
//! - `odom`: the last odometry; a poisoned lock is recovered, not skipped.

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::ibvs::Corners;
use crate::perception::undistort::Lens;
use crate::perception::Frame;
use crate::servo::params::NodeTiming;
use crate::servo::{Measured, ServoCore, ServoStatus, ServoStep};

/// Odometry older than this is not used.
pub const ODOM_MAX_AGE: Duration = Duration::from_millis(500);

/// Takes a lock even if a panicking callback poisoned it: every guarded
/// value here is valid whatever point a panic left it at (a whole value is
/// replaced at a time), and a servo that stops reading odometry, or a
/// watchdog that stops hovering, after one panic is worse.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Where the node's answers go (rosrust publishers in the node, a recorder
/// in the tests).
pub trait Outputs {
    /// The cmd_vel fields.
    fn command(&self, fields: &[f64; 4]);
    /// The ~state of a step; `image_age` is now minus the image's stamp.
    fn state(&self, step: &ServoStep, image_age: f64);
}

#[derive(Debug, Clone, Copy)]
struct Answer {
    at: Option<Instant>,
    desired: Corners,
}

/// The servo and its safety nets, shared between the callbacks and the
/// watchdog thread.
pub struct ServoShell {
    /// The servo, or why it could not start (then every frame is hover).
    servo: Mutex<Result<ServoCore, (ServoStatus, String)>>,
    answer: Mutex<Answer>,
    odom: Mutex<Option<(Measured, Instant)>>,
    timing: NodeTiming,
}

impl ServoShell {
    pub fn new(servo: Result<ServoCore, (ServoStatus, String)>, timing: NodeTiming) -> Self {
        let desired = servo
            .as_ref()
            .map_or([nalgebra::Point2::new(f64::NAN, f64::NAN); 4], |s| *s.desired_pixels());
        Self {
            servo: Mutex::new(servo),
            answer: Mutex::new(Answer { at: None, desired }),
            odom: Mutex::new(None),
            timing,
        }
    }

    pub fn timing(&self) -> NodeTiming {
        self.timing
    }

    /// Runs `f` on the servo (for camera_info, logging); `None` if it did
    /// not start.
    pub fn with_servo<R>(&self, f: impl FnOnce(&mut ServoCore) -> R) -> Option<R> {
        lock(&self.servo).as_mut().ok().map(f)
    }

    /// New intrinsics and distortion; the watchdog's desired corners follow.
    pub fn set_lens(&self, lens: Lens) -> Option<Result<bool, crate::servo::ServoError>> {
        let result = self.with_servo(|s| s.set_lens(lens).map(|changed| (changed, *s.desired_pixels())))?;
        Some(result.map(|(changed, desired)| {
            lock(&self.answer).desired = desired;
            changed
        }))
    }

    /// Takes odometry that a flying Bebop can produce (tilts under 90
    /// degrees, speeds under 30 m/s); anything else is ignored and the last
    /// good one kept until it is too old.
    pub fn on_odom(&self, measured: Measured, at: Instant) {
        let tilt_ok = [measured.roll, measured.pitch]
            .iter()
            .all(|v| v.is_finite() && v.abs() < std::f64::consts::FRAC_PI_2);
        let speed_ok = measured
            .velocity
            .map_or(true, |v| v.iter().all(|x| x.is_finite() && x.abs() < 30.0));
        if tilt_ok && speed_ok {
            *lock(&self.odom) = Some((measured, at));
        }
    }

    fn measured(&self, now: Instant) -> Measured {
        match *lock(&self.odom) {
            Some((m, at)) if now.saturating_duration_since(at) <= ODOM_MAX_AGE => m,
            _ => Measured::default(),
        }
    }

    /// A hover step with the desired corners the watchdog knows.
    fn hover(&self, stamp: f64, status: ServoStatus, text: impl Into<String>) -> ServoStep {
        ServoStep::hover(stamp, status, text, &lock(&self.answer).desired)
    }

    /// One frame (or the reason there is none: a message that could not
    /// be read) in, its command and state out. A frame whose processing
    /// took longer than the timeout answers hover: the watchdog has hovered
    /// meanwhile, and a command computed from a stale view must not follow.
    pub fn on_frame(&self, frame: Result<Frame<'_>, String>, image_age: f64, outputs: &dyn Outputs) -> ServoStep {
        let started = Instant::now();
        let measured = Measured {
            // The prediction adds the image's age (stamp vs now) to its
            // configured delay, when the stamp is plausible.
            frame_age: (image_age.is_finite() && (0.0..=1.0).contains(&image_age)).then_some(image_age),
            ..self.measured(started)
        };
        let stamp = frame.as_ref().map_or(f64::NAN, |f| f.stamp);
        let mut step = match (&mut *lock(&self.servo), frame) {
            (Err((status, why)), _) => self.hover(stamp, *status, why.clone()),
            (Ok(servo), Err(why)) => servo.hover(stamp, ServoStatus::BadImage, why),
            (Ok(servo), Ok(frame)) => servo.step(&frame, &measured),
        };
        let took = started.elapsed();
        if took > self.timing.frame_timeout {
            let latency = step.latency;
            step = self.hover(
                step.stamp,
                ServoStatus::NoFrame,
                format!(
                    "processing took {:.0} ms > ~frame_timeout {:.0} ms: hover",
                    took.as_secs_f64() * 1e3,
                    self.timing.frame_timeout.as_secs_f64() * 1e3
                ),
            );
            step.latency = latency;
        }
        outputs.command(&step.command);
        lock(&self.answer).at = Some(Instant::now());
        outputs.state(&step, image_age);
        step
    }

    /// Called at the watchdog's rate: publishes hover when no frame has
    /// been answered within the timeout (none arrives, or one is stuck in
    /// processing). Returns whether it did.
    pub fn watchdog_tick(&self, now: Instant, stamp: f64, outputs: &dyn Outputs) -> bool {
        let last = lock(&self.answer).at;
        let expired = last.map_or(true, |at| now.saturating_duration_since(at) > self.timing.frame_timeout);
        if expired {
            let step = self.hover(stamp, ServoStatus::NoFrame, "no frame answered within ~frame_timeout");
            outputs.command(&step.command);
            outputs.state(&step, f64::NAN);
        }
        expired
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use crate::perception::{CornerDetector, DetectError, Detection};
    use crate::servo::ServoConfig;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;

    /// Records what the node would publish.
    #[derive(Default)]
    struct Recorder {
        commands: Mutex<Vec<(Instant, [f64; 4], ServoStatus)>>,
        last_status: Mutex<Option<ServoStatus>>,
    }

    impl Outputs for Recorder {
        fn command(&self, fields: &[f64; 4]) {
            lock(&self.commands).push((Instant::now(), *fields, ServoStatus::Ok));
        }
        fn state(&self, step: &ServoStep, _: f64) {
            if let Some(last) = lock(&self.commands).last_mut() {
                last.2 = step.status;
            }
            *lock(&self.last_status) = Some(step.status);
        }
    }

    /// A detector that sees the target at the paper's start view and takes
    /// `stall_ms` (shared, so a test can change it) to do so.
    struct Stalling {
        stall_ms: Arc<AtomicU64>,
        corners: Corners,
    }

    impl CornerDetector for Stalling {
        fn name(&self) -> &str {
            "stalling"
        }
        fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
            std::thread::sleep(Duration::from_millis(self.stall_ms.load(Ordering::SeqCst)));
            Ok(Detection {
                corners: self.corners,
                confidence: [1.0; 4],
                source: crate::perception::CornerSource::Detector,
            })
        }
    }

    fn start_view_corners() -> Corners {
        let config = ServoConfig::paper();
        let camera = config.camera;
        let pose = crate::ibvs::Pose4::paper_start().camera_pose(&config.law.camera_mount);
        config
            .target
            .corners_in_camera(&pose)
            .map(|p| camera.project(&p).unwrap())
    }

    fn shell(stall_ms: Arc<AtomicU64>) -> Arc<ServoShell> {
        let detector = Stalling {
            stall_ms,
            corners: start_view_corners(),
        };
        // The stalling detector's corners are not on a print: this test is
        // about the watchdog, so the print check is off.
        let config = ServoConfig {
            verify: None,
            ..ServoConfig::paper()
        };
        let servo = ServoCore::with_detector(config, Box::new(detector)).unwrap();
        let timing = NodeTiming {
            frame_timeout: Duration::from_millis(70),
            watchdog_period: Duration::from_millis(10),
        };
        Arc::new(ServoShell::new(Ok(servo), timing))
    }

    fn textured() -> RgbImage {
        let mut img = RgbImage::new(640, 480);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = (i * 31 % 251) as u8;
        }
        img
    }

    #[test]
    fn the_watchdog_hovers_on_time_while_a_frame_stalls_and_the_stale_command_is_not_sent() {
        let stall = Arc::new(AtomicU64::new(0));
        let shell = shell(stall.clone());
        let out = Arc::new(Recorder::default());
        let img = textured();
        let step = shell.on_frame(Ok(Frame::rgb(1.0, &img)), 0.0, out.as_ref());
        assert_eq!(step.status, ServoStatus::Ok, "{}", step.status_text);
        assert!(step.command.iter().any(|v| *v != 0.0));

        // The next frame's inference stalls for 400 ms.
        stall.store(400, Ordering::SeqCst);
        let worker = {
            let (shell, out) = (shell.clone(), out.clone());
            std::thread::spawn(move || {
                let img = textured();
                shell.on_frame(Ok(Frame::rgb(1.1, &img)), 0.0, out.as_ref())
            })
        };
        let begun = Instant::now();
        let mut first_hover = None;
        while begun.elapsed() < Duration::from_millis(350) {
            if shell.watchdog_tick(Instant::now(), 0.0, out.as_ref()) && first_hover.is_none() {
                first_hover = Some(begun.elapsed());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let late = worker.join().unwrap();
        let first_hover = first_hover.expect("the watchdog never hovered during the stall");
        assert!(
            first_hover <= Duration::from_millis(100),
            "hover came {first_hover:?} into the stall"
        );
        // The stalled frame's own answer is hover too.
        assert_eq!(late.status, ServoStatus::NoFrame, "{}", late.status_text);
        assert_eq!(late.command, [0.0; 4]);
        let commands = lock(&out.commands);
        let after_first: Vec<_> = commands.iter().skip(1).collect();
        assert!(
            after_first.iter().all(|(_, c, _)| *c == [0.0; 4]),
            "a non-zero command during the stall"
        );
    }

    #[test]
    fn odometry_survives_a_poisoned_lock() {
        let shell = shell(Arc::new(AtomicU64::new(0)));
        let poisoner = {
            let shell = shell.clone();
            std::thread::spawn(move || {
                let _guard = shell.odom.lock().unwrap();
                panic!("a callback panicked while holding the odometry");
            })
        };
        assert!(poisoner.join().is_err());
        assert!(shell.odom.is_poisoned());
        let m = Measured {
            roll: 0.1,
            pitch: -0.05,
            velocity: Some([0.2, 0.0]),
            frame_age: None,
            own_time: None,
        };
        let now = Instant::now();
        shell.on_odom(m, now);
        assert_eq!(shell.measured(now), m);
        // Non-finite odometry is ignored, the last good one kept.
        shell.on_odom(Measured { roll: f64::NAN, ..m }, now);
        assert_eq!(shell.measured(now), m);
        // ... until it is too old to use.
        assert_eq!(shell.measured(now + ODOM_MAX_AGE * 2), Measured::default());
    }

    #[test]
    fn a_servo_that_could_not_start_answers_every_frame_with_hover_and_the_reason() {
        let timing = NodeTiming {
            frame_timeout: Duration::from_millis(70),
            watchdog_period: Duration::from_millis(20),
        };
        let shell = ServoShell::new(
            Err((ServoStatus::BadParameter, "~max_linear_speed: invalid type".into())),
            timing,
        );
        let out = Recorder::default();
        let img = textured();
        let step = shell.on_frame(Ok(Frame::rgb(1.0, &img)), 0.0, &out);
        assert_eq!(step.status, ServoStatus::BadParameter);
        assert!(step.status_text.contains("~max_linear_speed"));
        assert_eq!(lock(&out.commands)[0].1, [0.0; 4]);
        let step = shell.on_frame(Err("unknown encoding".into()), 0.0, &out);
        assert_eq!((step.status, step.command), (ServoStatus::BadParameter, [0.0; 4]));
    }
}
