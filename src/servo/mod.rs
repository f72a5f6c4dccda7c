//! The servo as a plain algorithm: one camera image in, one command out,
//! plus the state that explains it. `ibvs_node` is a thin ROS shell around
//! [`ServoCore`]; the in-process bag replay tests call it directly.
//!
//! Every failure (a malformed image, a lost target, a NaN, a singular
//! interaction matrix) yields the zero command (hover) and a status code,
//! never a panic.

pub mod params;

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Point2, Vector4};
use serde::Serialize;
use thiserror::Error;

use crate::ibvs::depth::{corner_depths, DepthMode};
use crate::ibvs::features::normalize_corners;
use crate::ibvs::law::{LawConfig, ServoInput};
use crate::ibvs::output::{to_command, BebopScaling, OutputConvention, Saturation};
use crate::ibvs::{Corners, PinholeCamera};
use crate::perception::classical::{ClassicalConfig, ClassicalDetector};
use crate::perception::cnn::{CnnConfig, CnnDetector};
use crate::perception::complete::CompletionConfig;
use crate::perception::preprocess::RawImage;
use crate::perception::track::CornerTracker;
use crate::perception::{DetectError, Detection};
use crate::plant::world::{World, WorldKind};
use crate::sim::{corner_weights, Pose4};

pub use params::ServoParams;

#[derive(Debug, Error)]
pub enum ServoError {
    #[error("parameter: {0}")]
    Param(String),
    #[error("detector: {0}")]
    Detector(String),
    #[error("camera: {0}")]
    Camera(String),
}

/// Which detector the servo runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum DetectorKind {
    Cnn,
    Classical,
}

/// Where the desired features come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DesiredView {
    /// Taught corners, pixels, target order.
    Corners(Corners),
    /// The target of the paper's world seen from this drone pose; follows
    /// the intrinsics when camera_info changes them.
    Pose(Pose4),
}

/// Everything the servo needs, checked (see [`ServoParams::to_config`]).
#[derive(Debug, Clone)]
pub struct ServoConfig {
    pub detector: DetectorKind,
    pub model: PathBuf,
    pub intra_threads: usize,
    pub cuda: bool,
    pub law: LawConfig,
    pub depth: DepthMode,
    pub desired: DesiredView,
    /// Intrinsics until a valid camera_info replaces them.
    pub camera: PinholeCamera,
    pub convention: OutputConvention,
    pub saturation: Saturation,
    pub bebop_scaling: BebopScaling,
    pub min_corner_confidence: f64,
    pub complete_corners: bool,
    pub track_corners: bool,
    pub convergence_threshold: f64,
    pub frame_timeout_s: f64,
}

/// The status codes of deep_ibvs/ServoState (same numbers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[repr(u8)]
pub enum ServoStatus {
    Ok = 0,
    Converged = 1,
    TargetLost = 2,
    BadImage = 3,
    LawError = 4,
    NoFrame = 5,
    NoCameraInfo = 6,
}

impl ServoStatus {
    /// Whether the command is the law's (as opposed to hover).
    pub fn is_servoing(self) -> bool {
        matches!(self, ServoStatus::Ok | ServoStatus::Converged)
    }
}

/// Wall time per stage, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageLatency {
    pub convert: f64,
    pub preprocess: f64,
    pub infer: f64,
    pub decode: f64,
    pub control: f64,
    pub total: f64,
}

/// What one step did: the fields of deep_ibvs/ServoState without ROS.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ServoStep {
    /// Stamp of the image, seconds.
    pub stamp: f64,
    pub status: ServoStatus,
    pub status_text: String,
    pub current_corners: [f64; 8],
    pub desired_corners: [f64; 8],
    pub confidence: [f64; 4],
    pub error: [f64; 8],
    pub error_norm: f64,
    pub condition_number: f64,
    pub depths: [f64; 4],
    pub lambda: f64,
    /// Saturated body twist (vx, vy, vz, wz).
    pub body_twist: [f64; 4],
    /// The cmd_vel fields (linear.x, linear.y, linear.z, angular.z) in the
    /// output convention: all zero unless the status is servoing.
    pub command: [f64; 4],
    pub latency: StageLatency,
    /// The stamp went backwards from the previous image (a bag on loop, a
    /// restarted driver): the servo carries on from this image.
    pub stamp_went_back: bool,
}

impl ServoStep {
    /// A hover step that says why.
    pub fn hover(stamp: f64, status: ServoStatus, text: impl Into<String>, desired: &Corners) -> Self {
        Self {
            stamp,
            status,
            status_text: text.into(),
            current_corners: [f64::NAN; 8],
            desired_corners: flatten(desired),
            confidence: [0.0; 4],
            error: [f64::NAN; 8],
            error_norm: f64::NAN,
            condition_number: f64::NAN,
            depths: [f64::NAN; 4],
            lambda: f64::NAN,
            body_twist: [0.0; 4],
            command: [0.0; 4],
            latency: StageLatency::default(),
            stamp_went_back: false,
        }
    }
}

fn flatten(c: &Corners) -> [f64; 8] {
    let mut out = [0.0; 8];
    for i in 0..4 {
        out[2 * i] = c[i].x;
        out[2 * i + 1] = c[i].y;
    }
    out
}

/// What the drone measured, when odometry is available.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measured {
    pub roll: f64,
    pub pitch: f64,
    /// Horizontal velocity in the heading frame (vx, vy), m/s.
    pub velocity: Option<[f64; 2]>,
}

enum Detector {
    Cnn(Box<CnnDetector>),
    Classical(ClassicalDetector),
}

/// The servo: detector, law, saturation and output convention.
pub struct ServoCore {
    config: ServoConfig,
    detector: Detector,
    camera: PinholeCamera,
    desired_px: Corners,
    last_stamp: Option<f64>,
    tracker: Option<CornerTracker>,
}

/// The corner completion for `camera` and the configured target's shape.
fn completion_for(config: &ServoConfig, camera: &PinholeCamera) -> CompletionConfig {
    let defaults = CompletionConfig::default();
    CompletionConfig {
        camera: *camera,
        target_aspect: match config.depth {
            DepthMode::TargetSize { width, height, .. } if width > 0.0 && height > 0.0 => width / height,
            _ => defaults.target_aspect,
        },
        ..defaults
    }
}

/// The desired corners for `camera` (pixels).
pub fn desired_pixels(desired: &DesiredView, camera: &PinholeCamera, law: &LawConfig) -> Result<Corners, ServoError> {
    match desired {
        DesiredView::Corners(c) => Ok(*c),
        DesiredView::Pose(pose) => {
            let world = World::new(WorldKind::Ideal);
            let in_cam = world.target_corners_in_camera(&pose.camera_pose(&law.camera_mount));
            let mut out = [Point2::origin(); 4];
            for (o, p) in out.iter_mut().zip(in_cam.iter()) {
                *o = camera
                    .project(p)
                    .filter(|px| camera.contains(px, 0.0))
                    .ok_or_else(|| ServoError::Param("the target is not fully in view from ~desired_pose".into()))?;
            }
            Ok(out)
        }
    }
}

impl ServoCore {
    /// Loads the detector (the ONNX model for `cnn`) and computes the
    /// desired view. A missing or corrupt model is an error here, at start.
    pub fn new(config: ServoConfig) -> Result<Self, ServoError> {
        let detector = match config.detector {
            DetectorKind::Cnn => Detector::Cnn(Box::new(
                CnnDetector::load(CnnConfig {
                    model: config.model.clone(),
                    intra_threads: config.intra_threads,
                    cuda: config.cuda,
                    completion: config.complete_corners.then(|| completion_for(&config, &config.camera)),
                    ..CnnConfig::default()
                })
                .map_err(|e| ServoError::Detector(e.to_string()))?,
            )),
            DetectorKind::Classical => Detector::Classical(ClassicalDetector::new(ClassicalConfig::default())),
        };
        let camera = config.camera;
        let desired_px = desired_pixels(&config.desired, &camera, &config.law)?;
        Ok(Self {
            detector,
            camera,
            desired_px,
            last_stamp: None,
            tracker: config.track_corners.then(CornerTracker::default),
            config,
        })
    }

    pub fn config(&self) -> &ServoConfig {
        &self.config
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    pub fn desired_pixels(&self) -> &Corners {
        &self.desired_px
    }

    /// Replaces the intrinsics (from camera_info). Zeros, NaN or a desired
    /// view that no longer fits are rejected and the old ones kept.
    pub fn set_camera(&mut self, camera: PinholeCamera) -> Result<bool, ServoError> {
        camera.validate().map_err(|e| ServoError::Camera(e.to_string()))?;
        if camera.width == 0 || camera.height == 0 {
            return Err(ServoError::Camera(format!(
                "image size {}x{}",
                camera.width, camera.height
            )));
        }
        if camera == self.camera {
            return Ok(false);
        }
        let desired = desired_pixels(&self.config.desired, &camera, &self.config.law)?;
        self.camera = camera;
        self.desired_px = desired;
        if let Detector::Cnn(cnn) = &mut self.detector {
            cnn.set_completion(
                self.config
                    .complete_corners
                    .then(|| completion_for(&self.config, &camera)),
            );
        }
        Ok(true)
    }

    /// A hover step with this core's desired corners.
    pub fn hover(&self, stamp: f64, status: ServoStatus, text: impl Into<String>) -> ServoStep {
        ServoStep::hover(stamp, status, text, &self.desired_px)
    }

    /// One image in, one step out.
    pub fn step(&mut self, raw: &RawImage<'_>, stamp: f64, measured: &Measured) -> ServoStep {
        let start = Instant::now();
        let stamp_went_back = self.last_stamp.is_some_and(|last| stamp < last);
        self.last_stamp = Some(stamp);
        let mut step = self.step_inner(raw, stamp, measured);
        step.stamp_went_back = stamp_went_back;
        step.latency.total = start.elapsed().as_secs_f64();
        step
    }

    fn detect(&mut self, raw: &RawImage<'_>, latency: &mut StageLatency) -> Result<Detection, DetectError> {
        if raw.width != self.camera.width || raw.height != self.camera.height {
            return Err(DetectError::BadImage(format!(
                "{}x{} image, but the camera is {}x{}",
                raw.width, raw.height, self.camera.width, self.camera.height
            )));
        }
        raw.validate().map_err(|e| DetectError::BadImage(e.to_string()))?;
        match &mut self.detector {
            Detector::Cnn(cnn) => {
                let result = cnn.detect_raw(raw);
                let t = &cnn.times;
                latency.convert = t.preprocess.convert_ms / 1000.0;
                latency.preprocess =
                    (t.preprocess.equalize_ms + t.preprocess.resize_ms + t.preprocess.normalize_ms) / 1000.0;
                latency.infer = t.infer_ms / 1000.0;
                latency.decode = (t.decode_ms + t.refine_ms) / 1000.0;
                result
            }
            Detector::Classical(classical) => {
                let t = Instant::now();
                let result = classical.detect_raw(raw);
                latency.decode = t.elapsed().as_secs_f64();
                result
            }
        }
    }

    fn step_inner(&mut self, raw: &RawImage<'_>, stamp: f64, measured: &Measured) -> ServoStep {
        let mut latency = StageLatency::default();
        let detection = self.detect(raw, &mut latency);
        let det = match CornerTracker::check(self.tracker.as_mut(), stamp, detection) {
            Ok(det) => det,
            Err(e) => {
                let status = match e {
                    DetectError::BadImage(_) => ServoStatus::BadImage,
                    _ => ServoStatus::TargetLost,
                };
                let mut step = self.hover(stamp, status, e.to_string());
                step.latency = latency;
                return step;
            }
        };
        let t = Instant::now();
        let mut step = self.hover(stamp, ServoStatus::Ok, "");
        step.current_corners = flatten(&det.corners);
        step.confidence = det.confidence;
        let current = normalize_corners(&self.camera, &det.corners);
        let desired = normalize_corners(&self.camera, &self.desired_px);
        let weights = corner_weights(&det.confidence, self.config.min_corner_confidence);
        let result = corner_depths(&current, &self.config.depth).and_then(|current_depths| {
            let desired_depths = corner_depths(&desired, &self.config.depth)?;
            step.depths = current_depths;
            self.config.law.compute_weighted(
                &ServoInput {
                    current,
                    desired,
                    current_depths,
                    desired_depths,
                    roll: measured.roll,
                    pitch: measured.pitch,
                },
                &weights,
            )
        });
        match result {
            Ok(out) if out.body_twist.iter().all(|v| v.is_finite()) => {
                let twist: Vector4<f64> = self.config.saturation.apply(&out.body_twist);
                let command = to_command(
                    &twist,
                    self.config.convention,
                    &self.config.bebop_scaling,
                    measured.velocity,
                );
                if command.iter().all(|v| v.is_finite()) {
                    step.body_twist = [twist[0], twist[1], twist[2], twist[3]];
                    step.command = command;
                    for i in 0..8 {
                        step.error[i] = out.error[i];
                    }
                    step.error_norm = out.error_norm;
                    step.condition_number = out.condition_number;
                    step.lambda = out.lambda;
                    if out.error_norm < self.config.convergence_threshold {
                        step.status = ServoStatus::Converged;
                        step.status_text = "converged".into();
                    }
                } else {
                    step.status = ServoStatus::LawError;
                    step.status_text = "non-finite command".into();
                }
            }
            Ok(_) => {
                step.status = ServoStatus::LawError;
                step.status_text = "non-finite twist".into();
            }
            Err(e) => {
                step.status = ServoStatus::LawError;
                step.status_text = e.to_string();
            }
        }
        step.latency = latency;
        step.latency.control = t.elapsed().as_secs_f64();
        step
    }
}

/// Hover when no image has arrived for `timeout` of wall time (sim time may
/// stand still at 0 until /clock arrives, so it cannot be trusted here).
#[derive(Debug, Clone, Copy)]
pub struct FrameWatchdog {
    timeout: std::time::Duration,
    last_frame: Option<Instant>,
}

impl FrameWatchdog {
    pub fn new(timeout_s: f64) -> Self {
        Self {
            timeout: std::time::Duration::from_secs_f64(timeout_s.max(0.0)),
            last_frame: None,
        }
    }

    pub fn frame_arrived(&mut self, at: Instant) {
        self.last_frame = Some(at);
    }

    /// Whether the servo must hover at `now`: no image yet, or none for
    /// longer than the timeout.
    pub fn expired(&self, now: Instant) -> bool {
        self.last_frame
            .map_or(true, |last| now.saturating_duration_since(last) > self.timeout)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use crate::plant::render::render;
    use std::time::Duration;

    fn core(detector: &str) -> ServoCore {
        let params = ServoParams {
            detector: detector.into(),
            ..ServoParams::default()
        };
        ServoCore::new(params.to_config().unwrap()).unwrap()
    }

    fn rendered(pose: Pose4) -> RgbImage {
        let camera = PinholeCamera::paper();
        let world = World::new(WorldKind::Ideal);
        let mut img = RgbImage::new(camera.width, camera.height);
        render(
            &world,
            &camera,
            &pose.camera_pose(&LawConfig::default().camera_mount),
            0.0,
            &mut img,
        )
        .unwrap();
        img
    }

    #[test]
    fn the_start_view_gives_a_saturated_command_towards_the_goal() {
        let mut servo = core("cnn");
        let img = rendered(Pose4::paper_start());
        let step = servo.step(
            &RawImage::rgb8(img.width, img.height, &img.data),
            1.0,
            &Measured::default(),
        );
        assert_eq!(step.status, ServoStatus::Ok, "{}", step.status_text);
        // The start is behind, left of and above the goal (world x -1, y -2.5
        // vs -0.8, z 1.5 vs 1): in body FLU, forward, right, down.
        let [vx, vy, vz, _] = step.command;
        assert!(vx > 0.05 && vy < 0.0 && vz < 0.0, "{:?}", step.command);
        let horizontal = (vx * vx + vy * vy).sqrt();
        assert!(horizontal <= 0.5 + 1e-9);
        assert!(step.latency.total >= step.latency.infer && step.latency.infer > 0.0);
    }

    #[test]
    fn the_goal_view_is_converged_and_nearly_still() {
        let mut servo = core("cnn");
        let img = rendered(Pose4::paper_goal());
        let step = servo.step(
            &RawImage::rgb8(img.width, img.height, &img.data),
            1.0,
            &Measured::default(),
        );
        assert_eq!(
            step.status,
            ServoStatus::Converged,
            "{} {}",
            step.status_text,
            step.error_norm
        );
        assert!(step.command.iter().all(|v| v.abs() < 0.01), "{:?}", step.command);
    }

    #[test]
    fn bad_images_hover_with_a_reason() {
        let mut servo = core("cnn");
        let img = rendered(Pose4::paper_start());
        let m = Measured::default();
        let truncated = RawImage::rgb8(img.width, img.height, &img.data[..1000]);
        let step = servo.step(&truncated, 1.0, &m);
        assert_eq!((step.status, step.command), (ServoStatus::BadImage, [0.0; 4]));
        let small = RawImage::rgb8(320, 240, &img.data);
        assert_eq!(servo.step(&small, 1.0, &m).status, ServoStatus::BadImage);
        let blank = vec![90u8; img.data.len()];
        let step = servo.step(&RawImage::rgb8(img.width, img.height, &blank), 1.0, &m);
        assert_eq!((step.status, step.command), (ServoStatus::TargetLost, [0.0; 4]));
    }

    #[test]
    fn stamps_going_back_are_flagged_and_servoing_goes_on() {
        let mut servo = core("cnn");
        let img = rendered(Pose4::paper_start());
        let raw = RawImage::rgb8(img.width, img.height, &img.data);
        let m = Measured::default();
        assert!(!servo.step(&raw, 10.0, &m).stamp_went_back);
        let back = servo.step(&raw, 2.0, &m);
        assert!(back.stamp_went_back);
        assert_eq!(back.status, ServoStatus::Ok);
        assert!(!servo.step(&raw, 2.1, &m).stamp_went_back);
    }

    #[test]
    fn camera_info_with_zeros_or_nan_is_rejected_and_the_old_one_kept() {
        let mut servo = core("classical");
        let good = *servo.camera();
        for bad in [
            PinholeCamera { fx: 0.0, ..good },
            PinholeCamera { fy: f64::NAN, ..good },
            PinholeCamera { width: 0, ..good },
        ] {
            assert!(servo.set_camera(bad).is_err());
            assert_eq!(*servo.camera(), good);
        }
        let zoomed = PinholeCamera {
            fx: 500.0,
            fy: 500.0,
            ..good
        };
        let before = *servo.desired_pixels();
        assert!(servo.set_camera(zoomed).unwrap());
        // The desired view from a pose follows the new focal length.
        assert!((servo.desired_pixels()[0].x - before[0].x).abs() > 1.0);
    }

    #[test]
    fn the_watchdog_fires_after_the_timeout_only() {
        let mut w = FrameWatchdog::new(0.1);
        let t0 = Instant::now();
        assert!(w.expired(t0), "no frame yet");
        w.frame_arrived(t0);
        assert!(!w.expired(t0 + Duration::from_millis(99)));
        assert!(w.expired(t0 + Duration::from_millis(101)));
    }
}
