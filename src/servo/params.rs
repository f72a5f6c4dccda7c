//! The servo's parameters as users set them: flat, named like the private
//! ROS parameters of `ibvs_node` (and the keys of `config/ibvs.yaml`), each
//! with the paper's value as its default.
//!
//! A parameter of the wrong type or value is an error that names it, never
//! a silent default: a node that flew on defaults after a typo in one key
//! would send m/s to a driver that reads tilt fractions.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::ibvs::camera::{CameraMount, PinholeCamera};
use crate::ibvs::depth::DepthMode;
use crate::ibvs::gain::Gain;
use crate::ibvs::interaction::InteractionKind;
use crate::ibvs::law::{LawConfig, Reduction};
use crate::ibvs::linalg::DEFAULT_PINV_THRESHOLD;
use crate::ibvs::output::{BebopScaling, OutputConvention, Saturation};
use crate::ibvs::predict::PredictionConfig;
use crate::ibvs::{Pose4, TargetGeometry};
use crate::perception::track::TrackerConfig;
use crate::perception::verify::VerifyConfig;

use super::{DesiredView, DetectorKind, ServoConfig, ServoError};

/// `~gain`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainKind {
    /// The paper's constant `~lambda`.
    Constant,
    /// ViSP's adaptive gain (`~gain_at_zero`, `~gain_at_infinity`, `~gain_slope`).
    Adaptive,
    /// Constant `~predictive_lambda` with the delay compensation, the lead
    /// of the velocity lag and the feature filter (`~predict_delay`,
    /// `~velocity_time_constant`, `~yaw_rate_time_constant`, `~lag_compensation`, `~filter_weight`).
    Predictive,
}

/// The default gain of `~gain: predictive` (see README, *Fast servo*).
pub const PREDICTIVE_LAMBDA: f64 = 4.0;

/// The default damping of `~gain: predictive`'s 4-DOF inverse: at the
/// goal the smallest singular value (a lateral offset with a compensating
/// yaw) is about 0.05, the others 0.7-3.7.
pub const PREDICTIVE_DAMPING: f64 = 0.05;

/// `~depth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthKind {
    /// From the planar pose of the target of known size.
    #[serde(alias = "target-size")]
    TargetSize,
    /// `~fixed_depth` for every corner.
    Fixed,
}

/// `~image_transport`: which stream ibvs_node subscribes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageTransport {
    /// sensor_msgs/Image on `bebop/image_raw`.
    Raw,
    /// sensor_msgs/CompressedImage on `bebop/image_raw/compressed`
    /// (image_transport's name for it), JPEG or PNG.
    Compressed,
}

/// Every private parameter of `ibvs_node`. Unknown keys are ignored (the
/// node warns about them), missing keys take these defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ServoParams {
    /// ONNX model; empty: the shipped models/corners.onnx.
    pub model: String,
    pub detector: DetectorKind,
    /// ONNX Runtime intra-op threads.
    pub intra_threads: usize,
    /// CUDA execution provider (needs the `cuda` cargo feature).
    pub cuda: bool,
    pub gain: GainKind,
    pub lambda: f64,
    pub gain_at_zero: f64,
    pub gain_at_infinity: f64,
    pub gain_slope: f64,
    /// The constant gain of `predictive`.
    pub predictive_lambda: f64,
    /// The damping of the 4-DOF inverse with `predictive` (damped least
    /// squares; 0: the pseudo-inverse).
    pub predictive_damping: f64,
    /// Delay compensation and the feature filter with any gain (always on
    /// with `predictive`).
    pub predict: bool,
    /// Capture-to-action delay that the image stamps do not show, s (the
    /// node adds the image's age, now minus its stamp, and its own time).
    pub predict_delay: f64,
    /// The autopilot's velocity time constant, s.
    pub velocity_time_constant: f64,
    /// The autopilot's yaw-rate time constant, s.
    pub yaw_rate_time_constant: f64,
    /// Lead the velocity lag by one time constant.
    pub lag_compensation: bool,
    /// Weight of a new measurement in the feature and depth filter, (0, 1].
    pub filter_weight: f64,
    /// With odometry: weight per frame of the estimate of the autopilot's
    /// horizontal velocity offset, which the command cancels (0: off).
    pub velocity_offset_gain: f64,
    /// `current` (the paper's), `desired` or `mean`.
    pub interaction: InteractionKind,
    /// `least_squares` or `virtual_camera` (needs `~use_odom`).
    pub reduction: Reduction,
    pub depth: DepthKind,
    /// Depth used by `fixed`, and by `target_size` when the pose fails, m.
    pub fixed_depth: f64,
    pub target_width: f64,
    pub target_height: f64,
    /// Centre of the target in the world of `~desired_pose`, m (on a wall
    /// parallel to the world's x-z plane, facing -y).
    pub target_center: Vec<f64>,
    /// Desired corners in pixels, u0 v0 .. u3 v3 in the target's order
    /// (`deep_ibvs teach` writes them); empty: from the desired pose.
    pub desired_corners: Vec<f64>,
    /// Desired pose of the drone (x, y, z, yaw) relative to the target at
    /// `~target_center`, used when `desired_corners` is empty.
    pub desired_pose: Vec<f64>,
    /// Camera origin in the body frame, m, and its extra roll, pitch, yaw.
    pub camera_xyz: Vec<f64>,
    pub camera_rpy: Vec<f64>,
    /// Intrinsics used until a valid camera_info arrives.
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// The image stream is rectified: take camera_info's P, ignore D.
    pub rectified: bool,
    pub image_transport: ImageTransport,
    /// `velocity` (m/s, rad/s) or `bebop` (bebop_autonomy's [-1, 1] fields).
    pub convention: OutputConvention,
    pub max_linear_speed: f64,
    pub max_vertical_speed: f64,
    pub max_yaw_rate: f64,
    pub bebop_speed_at_full_tilt: f64,
    pub bebop_max_vertical_speed: f64,
    pub bebop_max_yaw_rate: f64,
    pub bebop_velocity_feedback: f64,
    /// Corners the detector is less sure of are left out of the law.
    pub min_corner_confidence: f64,
    /// Rebuild a corner the image does not show (hidden, washed out) from
    /// the other three and the target's shape (`cnn` only).
    pub complete_corners: bool,
    /// Leave a corner that jumps on its own between frames out of the law.
    pub track_corners: bool,
    /// ||e|| below which the state says converged.
    pub convergence_threshold: f64,
    /// A frame whose brightness varies less than this (0..255) is uniform
    /// (covered lens, dark room, saturated sensor): target lost.
    pub min_brightness_spread: f64,
    /// Verify every detection against the print (median ZNCC over its
    /// cells): a frame where it does not match is target lost.
    pub verify_target: bool,
    /// The print, PNG or JPEG; empty: the shipped models/target_print.png
    /// (`deep_ibvs print` writes it).
    pub template: String,
    /// The score (median ZNCC, -1..1) a detection must reach.
    pub min_target_score: f64,
    /// Align the print on the frame after the network (direct alignment
    /// of its whole appearance); false: edge refinement only.
    pub align_target: bool,
    /// When the print does not align from the network's corners, run the
    /// network again on four windows of the frame (and close up, with
    /// `zoom_look`).
    pub second_look: bool,
    /// In the second look, also run the network close up on a small
    /// print a look found but could not align (a window four times its
    /// size around it).
    pub zoom_look: bool,
    /// When the verification refuses the print aligned from the
    /// network's corners, search the next frame of the same view for
    /// another (the rebuilt starts and the second look), once per view.
    /// Needs `second_look` (off with it).
    pub refusal_search: bool,
    /// How much of the search for a print the first look did not align
    /// one frame may run (`CnnConfig::frame_steps`: the network counts 1,
    /// an alignment 1, a rebuilt start 1, a window 2, the edges 1 or 0; a
    /// frame after a searching one runs at least one step); the rest goes
    /// on on the next frames, which hover. The value is at least 1.
    pub search_frame_steps: i64,
    /// Align the print from the last flown frame's corners first and run
    /// the network only when that fails.
    pub track_print: bool,
    /// Hover when no frame has been answered for this long (wall time), s.
    pub frame_timeout: f64,
    /// Rate of the watchdog, which publishes hover while no frame is
    /// answered, Hz.
    pub watchdog_rate: f64,
    /// Subscribe to odometry for roll and pitch (virtual camera) and the
    /// measured velocity (bebop convention feedback).
    pub use_odom: bool,
    /// Publish ~debug_image (only for frames the servo accepted).
    pub publish_debug_image: bool,
}

impl Default for ServoParams {
    /// The paper's setup: the shipped CNN, lambda = 0.1, L at the current
    /// features, depth from the 0.30 x 0.20 m target, the desired view from
    /// the goal pose (0, -0.8, 1) facing the wall, the Bebop's 640x480
    /// camera with f = 462.137 px, the velocity convention, and hover within 100 ms of the last image
    /// (70 ms timeout, checked at 50 Hz).
    fn default() -> Self {
        let camera = PinholeCamera::paper();
        let goal = Pose4::paper_goal();
        let target = TargetGeometry::default();
        let mount = CameraMount::default();
        let saturation = Saturation::default();
        let bebop = BebopScaling::default();
        let prediction = PredictionConfig::default();
        Self {
            model: String::new(),
            detector: DetectorKind::Cnn,
            intra_threads: 1,
            cuda: false,
            gain: GainKind::Constant,
            lambda: 0.1,
            gain_at_zero: 2.0,
            gain_at_infinity: 0.5,
            gain_slope: 30.0,
            predictive_lambda: PREDICTIVE_LAMBDA,
            predictive_damping: PREDICTIVE_DAMPING,
            predict: false,
            predict_delay: prediction.delay,
            velocity_time_constant: prediction.velocity_time_constant,
            yaw_rate_time_constant: prediction.yaw_rate_time_constant,
            lag_compensation: prediction.lag_compensation,
            filter_weight: prediction.measurement_weight,
            velocity_offset_gain: prediction.offset_gain,
            interaction: InteractionKind::Current,
            reduction: Reduction::LeastSquares,
            depth: DepthKind::TargetSize,
            fixed_depth: 0.7,
            target_width: target.width,
            target_height: target.height,
            target_center: target.center.coords.as_slice().to_vec(),
            desired_corners: Vec::new(),
            desired_pose: vec![goal.position[0], goal.position[1], goal.position[2], goal.yaw],
            camera_xyz: mount.translation.to_vec(),
            camera_rpy: mount.rpy.to_vec(),
            width: camera.width,
            height: camera.height,
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            rectified: false,
            image_transport: ImageTransport::Raw,
            convention: OutputConvention::Velocity,
            max_linear_speed: saturation.max_horizontal_speed,
            max_vertical_speed: saturation.max_vertical_speed,
            max_yaw_rate: saturation.max_yaw_rate,
            bebop_speed_at_full_tilt: bebop.speed_at_full_tilt,
            bebop_max_vertical_speed: bebop.max_vertical_speed,
            bebop_max_yaw_rate: bebop.max_yaw_rate,
            bebop_velocity_feedback: bebop.velocity_feedback,
            min_corner_confidence: 0.5,
            complete_corners: true,
            track_corners: true,
            convergence_threshold: 0.01,
            min_brightness_spread: 1.0,
            verify_target: true,
            template: String::new(),
            min_target_score: VerifyConfig::default().min_score,
            align_target: true,
            second_look: true,
            zoom_look: true,
            refusal_search: true,
            search_frame_steps: crate::perception::cnn::DEFAULT_FRAME_STEPS as i64,
            track_print: true,
            frame_timeout: 0.07,
            watchdog_rate: 50.0,
            use_odom: false,
            publish_debug_image: true,
        }
    }
}

fn array<const N: usize>(name: &str, v: &[f64]) -> Result<[f64; N], ServoError> {
    let arr: [f64; N] = v
        .try_into()
        .map_err(|_| ServoError::Param(format!("~{name} needs {N} numbers, got {}", v.len())))?;
    if arr.iter().all(|x| x.is_finite()) {
        Ok(arr)
    } else {
        Err(ServoError::Param(format!("~{name} has a non-finite value: {v:?}")))
    }
}

fn positive(name: &str, v: f64) -> Result<f64, ServoError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ServoError::Param(format!("~{name} must be a positive number, got {v}")))
    }
}

fn in_range(name: &str, v: f64, range: std::ops::RangeInclusive<f64>) -> Result<f64, ServoError> {
    if range.contains(&v) {
        Ok(v)
    } else {
        Err(ServoError::Param(format!(
            "~{name} must be in {}..={}, got {v}",
            range.start(),
            range.end()
        )))
    }
}

/// A duration parameter in seconds, bounded before it becomes a
/// [`Duration`] (whose constructor panics on NaN, negatives and overflow).
pub fn bounded_duration(
    name: &str,
    seconds: f64,
    range: std::ops::RangeInclusive<f64>,
) -> Result<Duration, ServoError> {
    let s = in_range(name, seconds, range)?;
    Duration::try_from_secs_f64(s).map_err(|e| ServoError::Param(format!("~{name}: {e}")))
}

/// The node's own timing, checked like the servo's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeTiming {
    /// Hover when no frame has been answered for this long.
    pub frame_timeout: Duration,
    /// How often the watchdog looks.
    pub watchdog_period: Duration,
}

impl ServoParams {
    /// Checks every value and builds the servo's configuration.
    pub fn to_config(&self) -> Result<ServoConfig, ServoError> {
        let fixed_depth = positive("fixed_depth", self.fixed_depth)?;
        let target = self.target()?;
        let config = ServoConfig {
            detector: self.detector,
            model: if self.model.is_empty() {
                crate::perception::cnn::default_model_path()
            } else {
                self.model.clone().into()
            },
            intra_threads: self.intra_threads.clamp(1, 64),
            cuda: self.cuda,
            law: self.law()?,
            depth: match self.depth {
                DepthKind::TargetSize => DepthMode::TargetSize {
                    width: target.width,
                    height: target.height,
                    fallback: fixed_depth,
                },
                DepthKind::Fixed => DepthMode::Fixed { depth: fixed_depth },
            },
            target,
            desired: self.desired()?,
            camera: PinholeCamera::new(self.width, self.height, self.fx, self.fy, self.cx, self.cy)
                .map_err(|e| ServoError::Param(format!("~width/~height/~fx/~fy/~cx/~cy: {e}")))?,
            convention: self.convention,
            saturation: Saturation {
                max_horizontal_speed: positive("max_linear_speed", self.max_linear_speed)?,
                max_vertical_speed: positive("max_vertical_speed", self.max_vertical_speed)?,
                max_yaw_rate: positive("max_yaw_rate", self.max_yaw_rate)?,
            },
            bebop_scaling: BebopScaling {
                speed_at_full_tilt: positive("bebop_speed_at_full_tilt", self.bebop_speed_at_full_tilt)?,
                max_vertical_speed: positive("bebop_max_vertical_speed", self.bebop_max_vertical_speed)?,
                max_yaw_rate: positive("bebop_max_yaw_rate", self.bebop_max_yaw_rate)?,
                velocity_feedback: in_range("bebop_velocity_feedback", self.bebop_velocity_feedback, 0.0..=100.0)?,
            },
            min_corner_confidence: in_range("min_corner_confidence", self.min_corner_confidence, 0.0..=1.0)?,
            complete_corners: self.complete_corners,
            track: self.track_corners.then(TrackerConfig::default),
            convergence_threshold: positive("convergence_threshold", self.convergence_threshold)?,
            min_brightness_spread: in_range("min_brightness_spread", self.min_brightness_spread, 0.0..=128.0)?,
            verify: self.verify()?,
            template: self.template_path(),
            align: self.align_target.then(crate::perception::align::AlignConfig::default),
            second_look: self.second_look,
            zoom_look: self.zoom_look,
            refusal_search: self.refusal_search,
            search_frame_steps: match u32::try_from(self.search_frame_steps) {
                Ok(steps) if steps >= 1 => steps,
                _ => {
                    return Err(ServoError::Param(format!(
                        "~search_frame_steps must be a whole number of at least 1, got {}",
                        self.search_frame_steps
                    )))
                }
            },
            track_print: self.track_print,
            prediction: self.prediction()?,
        };
        self.timing()?;
        Ok(config)
    }

    /// The watchdog's timeout and period, bounded: a timeout of 1 ms to
    /// 10 s, a rate of 10 to 1000 Hz.
    pub fn timing(&self) -> Result<NodeTiming, ServoError> {
        let rate = in_range("watchdog_rate", self.watchdog_rate, 10.0..=1000.0)?;
        Ok(NodeTiming {
            frame_timeout: bounded_duration("frame_timeout", self.frame_timeout, 0.001..=10.0)?,
            watchdog_period: bounded_duration("watchdog_rate", 1.0 / rate, 0.001..=0.1)?,
        })
    }

    fn template_path(&self) -> std::path::PathBuf {
        if self.template.is_empty() {
            crate::perception::verify::default_template_path()
        } else {
            self.template.clone().into()
        }
    }

    fn verify(&self) -> Result<Option<VerifyConfig>, ServoError> {
        if !self.verify_target {
            return Ok(None);
        }
        Ok(Some(VerifyConfig {
            min_score: in_range("min_target_score", self.min_target_score, -1.0..=1.0)?,
            ..VerifyConfig::default()
        }))
    }

    fn target(&self) -> Result<TargetGeometry, ServoError> {
        let [x, y, z] = array::<3>("target_center", &self.target_center)?;
        Ok(TargetGeometry {
            center: nalgebra::Point3::new(x, y, z),
            width: positive("target_width", self.target_width)?,
            height: positive("target_height", self.target_height)?,
        })
    }

    fn law(&self) -> Result<LawConfig, ServoError> {
        let gain = match self.gain {
            GainKind::Constant => Gain::Constant {
                lambda: positive("lambda", self.lambda)?,
            },
            GainKind::Adaptive => Gain::Adaptive {
                at_zero: positive("gain_at_zero", self.gain_at_zero)?,
                at_infinity: positive("gain_at_infinity", self.gain_at_infinity)?,
                slope_at_zero: positive("gain_slope", self.gain_slope)?,
            },
            GainKind::Predictive => Gain::Constant {
                lambda: positive("predictive_lambda", self.predictive_lambda)?,
            },
        };
        let law = LawConfig {
            gain,
            interaction: self.interaction,
            reduction: self.reduction,
            pinv_threshold: DEFAULT_PINV_THRESHOLD,
            damping: match self.gain {
                GainKind::Predictive => in_range("predictive_damping", self.predictive_damping, 0.0..=5.0)?,
                _ => 0.0,
            },
            camera_mount: CameraMount {
                translation: array::<3>("camera_xyz", &self.camera_xyz)?,
                rpy: array::<3>("camera_rpy", &self.camera_rpy)?,
            },
        };
        law.validate().map_err(|e| ServoError::Param(format!("~gain: {e}")))?;
        Ok(law)
    }

    fn prediction(&self) -> Result<Option<PredictionConfig>, ServoError> {
        if !(self.predict || self.gain == GainKind::Predictive) {
            return Ok(None);
        }
        Ok(Some(PredictionConfig {
            delay: in_range("predict_delay", self.predict_delay, 0.0..=2.0)?,
            velocity_time_constant: in_range("velocity_time_constant", self.velocity_time_constant, 0.0..=5.0)?,
            yaw_rate_time_constant: in_range("yaw_rate_time_constant", self.yaw_rate_time_constant, 0.0..=5.0)?,
            lag_compensation: self.lag_compensation,
            measurement_weight: in_range("filter_weight", self.filter_weight, 0.01..=1.0)?,
            offset_gain: in_range("velocity_offset_gain", self.velocity_offset_gain, 0.0..=1.0)?,
            ..PredictionConfig::default()
        }))
    }

    fn desired(&self) -> Result<DesiredView, ServoError> {
        if self.desired_corners.is_empty() {
            let [x, y, z, yaw] = array::<4>("desired_pose", &self.desired_pose)?;
            Ok(DesiredView::Pose(Pose4 {
                position: [x, y, z],
                yaw,
            }))
        } else {
            let c = array::<8>("desired_corners", &self.desired_corners)?;
            Ok(DesiredView::Corners(
                [0, 1, 2, 3].map(|i| nalgebra::Point2::new(c[2 * i], c[2 * i + 1])),
            ))
        }
    }

    /// Reads the parameters from YAML (the keys of `config/ibvs.yaml`);
    /// an unknown key is an error (a file is written by hand: a typo must
    /// not pass as a default).
    pub fn from_yaml(text: &str) -> Result<Self, ServoError> {
        if text.trim().is_empty() {
            return Ok(Self::default());
        }
        let value: serde_yaml::Value =
            serde_yaml::from_str(text).map_err(|e| ServoError::Param(format!("in YAML: {e}")))?;
        let json = serde_json::to_value(value).map_err(|e| ServoError::Param(format!("in YAML: {e}")))?;
        let serde_json::Value::Object(map) = json else {
            return Err(ServoError::Param(
                "file: expected a mapping of parameter names to values".into(),
            ));
        };
        let (params, unknown) = Self::from_json_map(map)?;
        match unknown.first() {
            Some(key) => Err(ServoError::Param(format!("~{key}: unknown parameter"))),
            None => Ok(params),
        }
    }

    /// Reads the parameters from a JSON object (what the ROS node collects
    /// from the parameter server); keys that are not parameters are
    /// returned so that the caller can warn about them. A value of the
    /// wrong type is an error that names its key (a NaN or infinity, which
    /// JSON cannot hold, arrives as null and is named too).
    pub fn from_json_map(map: serde_json::Map<String, serde_json::Value>) -> Result<(Self, Vec<String>), ServoError> {
        let defaults = serde_json::to_value(Self::default()).map_err(|e| ServoError::Param(e.to_string()))?;
        let serde_json::Value::Object(mut merged) = defaults else {
            return Err(ServoError::Param("defaults are not an object".into()));
        };
        let mut unknown = Vec::new();
        // One key at a time, so that the error names the key.
        for (key, value) in map {
            if !merged.contains_key(&key) {
                unknown.push(key);
                continue;
            }
            if value.is_null() {
                return Err(ServoError::Param(format!(
                    "~{key}: not a finite value (NaN, inf or empty)"
                )));
            }
            merged.insert(key.clone(), value);
            if let Err(e) = serde_json::from_value::<Self>(serde_json::Value::Object(merged.clone())) {
                return Err(ServoError::Param(format!(
                    "~{key}: {}",
                    strip_serde_position(&e.to_string())
                )));
            }
        }
        let params = serde_json::from_value(serde_json::Value::Object(merged))
            .map_err(|e| ServoError::Param(format!("parameters: {e}")))?;
        Ok((params, unknown))
    }
}

/// serde_json's messages end in " at line 1 column 0", which means nothing
/// for a parameter server.
fn strip_serde_position(message: &str) -> &str {
    message.split(" at line ").next().unwrap_or(message)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use serde_json::json;

    #[test]
    fn the_shipped_yaml_names_every_parameter_with_its_default() {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/ibvs.yaml")).unwrap();
        assert_eq!(ServoParams::from_yaml(&text).unwrap(), ServoParams::default());
        // Every key of the parameters is written out in the file.
        let yaml: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        let defaults = serde_json::to_value(ServoParams::default()).unwrap();
        for key in defaults.as_object().unwrap().keys() {
            assert!(yaml.get(key.as_str()).is_some(), "config/ibvs.yaml lacks {key}");
        }
    }

    /// The search's switches reach the detector's configuration, each on
    /// its own, and a value that is not a boolean names its key.
    #[test]
    fn the_searchs_switches_reach_the_servo_each_on_its_own() {
        let on = ServoParams::default().to_config().unwrap();
        assert!(on.second_look && on.zoom_look && on.refusal_search);
        let off = ServoParams::from_yaml("refusal_search: false")
            .unwrap()
            .to_config()
            .unwrap();
        assert!(!off.refusal_search);
        assert!(off.second_look && off.zoom_look);
        let off = ServoParams::from_yaml("zoom_look: false").unwrap().to_config().unwrap();
        assert!(!off.zoom_look && off.refusal_search);
        let e = ServoParams::from_yaml("refusal_search: sometimes")
            .unwrap_err()
            .to_string();
        assert!(e.contains("~refusal_search"), "{e}");
    }

    #[test]
    fn defaults_are_the_papers_setup() {
        let params = ServoParams::default();
        let config = params.to_config().unwrap();
        assert_eq!(config, ServoConfig::paper());
        assert_eq!(config.law.gain, Gain::Constant { lambda: 0.1 });
        assert_eq!(config.camera, PinholeCamera::paper());
        assert_eq!(config.desired, DesiredView::Pose(Pose4::paper_goal()));
        assert_eq!(config.convention, OutputConvention::Velocity);
        let timing = params.timing().unwrap();
        assert!(
            timing.frame_timeout + timing.watchdog_period <= Duration::from_millis(100),
            "hover must follow within 100 ms"
        );
        assert!(config.model.ends_with("models/corners.onnx"));
    }

    #[test]
    fn yaml_overrides_only_what_it_names() {
        let p =
            ServoParams::from_yaml("gain: adaptive\nconvention: bebop\ndesired_corners: [1, 2, 3, 4, 5, 6, 7, 8]\n")
                .unwrap();
        assert_eq!(p.gain, GainKind::Adaptive);
        assert_eq!(p.fx, ServoParams::default().fx);
        let c = p.to_config().unwrap();
        assert_eq!(c.convention, OutputConvention::Bebop);
        match c.desired {
            DesiredView::Corners(k) => assert_eq!((k[3].x, k[3].y), (7.0, 8.0)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_search_share_of_a_frame_reaches_the_detector() {
        let config = ServoParams::from_yaml("search_frame_steps: 5")
            .unwrap()
            .to_config()
            .unwrap();
        assert_eq!(config.search_frame_steps, 5);
        let default = ServoParams::default().to_config().unwrap();
        assert_eq!(default.search_frame_steps, crate::perception::cnn::DEFAULT_FRAME_STEPS);
    }

    #[test]
    fn bad_values_are_named_in_the_error() {
        for (yaml, needle) in [
            ("gain: fast", "~gain"),
            ("lambda: -1\n", "~lambda"),
            ("lambda: fast\n", "~lambda"),
            ("desired_corners: [1, 2, 3]", "~desired_corners"),
            ("fx: .nan", "~fx"),
            ("convention: mavlink", "~convention"),
            ("frame_timeout: 0", "~frame_timeout"),
            ("frame_timeout: 1e20", "~frame_timeout"),
            ("watchdog_rate: 0.001", "~watchdog_rate"),
            ("min_corner_confidence: .nan", "~min_corner_confidence"),
            ("min_corner_confidence: 1.5", "~min_corner_confidence"),
            ("width: -3", "~width"),
            ("image_transport: theora", "~image_transport"),
            ("search_frame_steps: 0", "~search_frame_steps"),
            ("search_frame_steps: -2", "~search_frame_steps"),
            ("search_frame_steps: 1e10", "~search_frame_steps"),
            ("search_frame_steps: 99999999999", "~search_frame_steps"),
            ("lamda: 0.3", "~lamda: unknown parameter"),
        ] {
            let err = ServoParams::from_yaml(yaml).and_then(|p| p.to_config()).unwrap_err();
            assert!(err.to_string().contains(needle), "{yaml}: {err}");
        }
    }

    #[test]
    fn a_wrong_type_from_the_parameter_server_names_its_key_and_is_not_replaced_by_defaults() {
        let mut map = serde_json::Map::new();
        map.insert("convention".into(), json!("bebop"));
        map.insert("max_linear_speed".into(), json!("fast"));
        let err = ServoParams::from_json_map(map).unwrap_err().to_string();
        assert!(err.contains("~max_linear_speed"), "{err}");
        // A NaN double arrives from XML-RPC as null.
        let mut map = serde_json::Map::new();
        map.insert("lambda".into(), serde_json::Value::Null);
        let err = ServoParams::from_json_map(map).unwrap_err().to_string();
        assert!(err.contains("~lambda") && err.contains("finite"), "{err}");
    }

    #[test]
    fn unknown_keys_are_reported_not_fatal() {
        let mut map = serde_json::Map::new();
        map.insert("gain".into(), "adaptive".into());
        map.insert("lamda".into(), 0.3.into());
        let (p, unknown) = ServoParams::from_json_map(map).unwrap();
        assert_eq!(p.gain, GainKind::Adaptive);
        assert_eq!(unknown, vec!["lamda".to_string()]);
    }

    fn any_json() -> impl Strategy<Value = serde_json::Value> {
        let leaf = prop_oneof![
            Just(serde_json::Value::Null),
            any::<bool>().prop_map(serde_json::Value::from),
            any::<i64>().prop_map(serde_json::Value::from),
            any::<f64>().prop_map(
                |v| serde_json::Number::from_f64(v).map_or(serde_json::Value::Null, serde_json::Value::Number)
            ),
            "[a-z_]{0,12}".prop_map(serde_json::Value::from),
        ];
        leaf.prop_recursive(2, 12, 6, |inner| {
            proptest::collection::vec(inner, 0..9).prop_map(serde_json::Value::from)
        })
    }

    proptest! {
        /// Any parameter map either gives a configuration every value of
        /// which is usable, or an error that names a parameter.
        #[test]
        fn any_parameter_map_is_a_usable_config_or_a_named_error(
            entries in proptest::collection::vec(
                (prop_oneof![
                    Just("lambda"), Just("gain"), Just("frame_timeout"), Just("watchdog_rate"),
                    Just("min_corner_confidence"), Just("fx"), Just("width"), Just("desired_pose"),
                    Just("desired_corners"), Just("convention"), Just("max_linear_speed"),
                    Just("target_center"), Just("intra_threads"), Just("image_transport"), Just("search_frame_steps"),
                    Just("other"),
                ], any_json()),
                0..6,
            )
        ) {
            let map: serde_json::Map<String, serde_json::Value> =
                entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
            match ServoParams::from_json_map(map).and_then(|(p, _)| p.to_config().map(|c| (p, c))) {
                Ok((p, c)) => {
                    prop_assert!((0.0..=1.0).contains(&c.min_corner_confidence));
                    prop_assert!(c.search_frame_steps >= 1);
                    prop_assert!(c.saturation.validate().is_ok());
                    prop_assert!(c.camera.validate().is_ok());
                    prop_assert!(p.timing().is_ok());
                }
                Err(e) => prop_assert!(e.to_string().contains('~'), "{e}"),
            }
        }
    }
}
