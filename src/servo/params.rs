//! The servo's parameters as users set them: flat, named like the private
//! ROS parameters of `ibvs_node` (and the keys of `config/ibvs.yaml`), each
//! with the paper's value as its default.

use serde::{Deserialize, Serialize};

use crate::ibvs::camera::{CameraMount, PinholeCamera};
use crate::ibvs::depth::DepthMode;
use crate::ibvs::gain::Gain;
use crate::ibvs::interaction::InteractionKind;
use crate::ibvs::law::{LawConfig, Reduction};
use crate::ibvs::linalg::DEFAULT_PINV_THRESHOLD;
use crate::ibvs::output::{BebopScaling, OutputConvention, Saturation};
use crate::sim::Pose4;

use super::{DesiredView, DetectorKind, ServoConfig, ServoError};

/// Every private parameter of `ibvs_node`. Unknown keys are ignored (the
/// node warns about them), missing keys take these defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ServoParams {
    /// ONNX model; empty: the shipped models/corners.onnx.
    pub model: String,
    /// `cnn` or `classical`.
    pub detector: String,
    /// ONNX Runtime intra-op threads.
    pub intra_threads: usize,
    /// CUDA execution provider (needs the `cuda` cargo feature).
    pub cuda: bool,
    /// `constant` (the paper's) or `adaptive`.
    pub gain: String,
    pub lambda: f64,
    pub gain_at_zero: f64,
    pub gain_at_infinity: f64,
    pub gain_slope: f64,
    /// `current` (the paper's), `desired` or `mean`.
    pub interaction: String,
    /// `least_squares` or `virtual_camera` (needs `~use_odom`).
    pub reduction: String,
    /// `target_size` (planar pose from the corners) or `fixed`.
    pub depth: String,
    /// Depth used by `fixed`, and by `target_size` when the pose fails, m.
    pub fixed_depth: f64,
    pub target_width: f64,
    pub target_height: f64,
    /// Desired corners in pixels, u0 v0 .. u3 v3 in the target's order
    /// (`deep_ibvs teach` writes them); empty: from the desired pose.
    pub desired_corners: Vec<f64>,
    /// Desired pose of the drone (x, y, z, yaw) in the paper's world, used
    /// when `desired_corners` is empty.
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
    /// `velocity` (m/s, rad/s) or `bebop` (bebop_autonomy's [-1, 1] fields).
    pub convention: String,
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
    /// Hover when no image has arrived for this long (wall time), s.
    pub frame_timeout: f64,
    /// Rate of the watchdog, which publishes hover while no image arrives, Hz.
    pub watchdog_rate: f64,
    /// Subscribe to odometry for roll and pitch (virtual camera) and the
    /// measured velocity (bebop convention feedback).
    pub use_odom: bool,
    /// Publish ~debug_image.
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
        let mount = CameraMount::default();
        let saturation = Saturation::default();
        let bebop = BebopScaling::default();
        Self {
            model: String::new(),
            detector: "cnn".into(),
            intra_threads: 1,
            cuda: false,
            gain: "constant".into(),
            lambda: 0.1,
            gain_at_zero: 2.0,
            gain_at_infinity: 0.5,
            gain_slope: 30.0,
            interaction: "current".into(),
            reduction: "least_squares".into(),
            depth: "target_size".into(),
            fixed_depth: 0.7,
            target_width: 0.30,
            target_height: 0.20,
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
            convention: "velocity".into(),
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

impl ServoParams {
    /// Checks every value and builds the servo's configuration.
    pub fn to_config(&self) -> Result<ServoConfig, ServoError> {
        let detector = match self.detector.as_str() {
            "cnn" => DetectorKind::Cnn,
            "classical" => DetectorKind::Classical,
            other => {
                return Err(ServoError::Param(format!(
                    "~detector '{other}': expected cnn or classical"
                )))
            }
        };
        let gain = match self.gain.as_str() {
            "constant" => Gain::Constant {
                lambda: positive("lambda", self.lambda)?,
            },
            "adaptive" => Gain::Adaptive {
                at_zero: positive("gain_at_zero", self.gain_at_zero)?,
                at_infinity: positive("gain_at_infinity", self.gain_at_infinity)?,
                slope_at_zero: positive("gain_slope", self.gain_slope)?,
            },
            other => {
                return Err(ServoError::Param(format!(
                    "~gain '{other}': expected constant or adaptive"
                )))
            }
        };
        let interaction = match self.interaction.as_str() {
            "current" => InteractionKind::Current,
            "desired" => InteractionKind::Desired,
            "mean" => InteractionKind::Mean,
            other => {
                return Err(ServoError::Param(format!(
                    "~interaction '{other}': expected current, desired or mean"
                )))
            }
        };
        let reduction = match self.reduction.as_str() {
            "least_squares" => Reduction::LeastSquares,
            "virtual_camera" => Reduction::VirtualCamera,
            other => {
                return Err(ServoError::Param(format!(
                    "~reduction '{other}': expected least_squares or virtual_camera"
                )))
            }
        };
        let fixed_depth = positive("fixed_depth", self.fixed_depth)?;
        let depth = match self.depth.as_str() {
            "target_size" | "target-size" => DepthMode::TargetSize {
                width: positive("target_width", self.target_width)?,
                height: positive("target_height", self.target_height)?,
                fallback: fixed_depth,
            },
            "fixed" => DepthMode::Fixed { depth: fixed_depth },
            other => {
                return Err(ServoError::Param(format!(
                    "~depth '{other}': expected target_size or fixed"
                )))
            }
        };
        let desired = if self.desired_corners.is_empty() {
            let [x, y, z, yaw] = array::<4>("desired_pose", &self.desired_pose)?;
            DesiredView::Pose(Pose4 {
                position: [x, y, z],
                yaw,
            })
        } else {
            let c = array::<8>("desired_corners", &self.desired_corners)?;
            DesiredView::Corners([0, 1, 2, 3].map(|i| nalgebra::Point2::new(c[2 * i], c[2 * i + 1])))
        };
        let convention = match self.convention.as_str() {
            "velocity" => OutputConvention::Velocity,
            "bebop" => OutputConvention::Bebop,
            other => {
                return Err(ServoError::Param(format!(
                    "~convention '{other}': expected velocity or bebop"
                )))
            }
        };
        let saturation = Saturation {
            max_horizontal_speed: positive("max_linear_speed", self.max_linear_speed)?,
            max_vertical_speed: positive("max_vertical_speed", self.max_vertical_speed)?,
            max_yaw_rate: positive("max_yaw_rate", self.max_yaw_rate)?,
        };
        let bebop_scaling = BebopScaling {
            speed_at_full_tilt: positive("bebop_speed_at_full_tilt", self.bebop_speed_at_full_tilt)?,
            max_vertical_speed: positive("bebop_max_vertical_speed", self.bebop_max_vertical_speed)?,
            max_yaw_rate: positive("bebop_max_yaw_rate", self.bebop_max_yaw_rate)?,
            velocity_feedback: if self.bebop_velocity_feedback.is_finite() && self.bebop_velocity_feedback >= 0.0 {
                self.bebop_velocity_feedback
            } else {
                return Err(ServoError::Param("~bebop_velocity_feedback must be >= 0".into()));
            },
        };
        let camera = PinholeCamera::new(self.width, self.height, self.fx, self.fy, self.cx, self.cy)
            .map_err(|e| ServoError::Param(format!("camera fallback: {e}")))?;
        let model = if self.model.is_empty() {
            crate::perception::cnn::default_model_path()
        } else {
            self.model.clone().into()
        };
        let config = ServoConfig {
            detector,
            model,
            intra_threads: self.intra_threads.max(1),
            cuda: self.cuda,
            law: LawConfig {
                gain,
                interaction,
                reduction,
                pinv_threshold: DEFAULT_PINV_THRESHOLD,
                camera_mount: CameraMount {
                    translation: array::<3>("camera_xyz", &self.camera_xyz)?,
                    rpy: array::<3>("camera_rpy", &self.camera_rpy)?,
                },
            },
            depth,
            desired,
            camera,
            convention,
            saturation,
            bebop_scaling,
            min_corner_confidence: self.min_corner_confidence.clamp(0.0, 1.0),
            complete_corners: self.complete_corners,
            track_corners: self.track_corners,
            convergence_threshold: positive("convergence_threshold", self.convergence_threshold)?,
            frame_timeout_s: positive("frame_timeout", self.frame_timeout)?,
        };
        Ok(config)
    }

    /// Reads the parameters from YAML (the keys of `config/ibvs.yaml`).
    pub fn from_yaml(text: &str) -> Result<Self, ServoError> {
        if text.trim().is_empty() {
            return Ok(Self::default());
        }
        serde_yaml::from_str(text).map_err(|e| ServoError::Param(format!("YAML: {e}")))
    }

    /// Reads the parameters from a JSON object (what the ROS node collects
    /// from the parameter server); keys that are not parameters are
    /// returned so that the caller can warn about them.
    pub fn from_json_map(map: serde_json::Map<String, serde_json::Value>) -> Result<(Self, Vec<String>), ServoError> {
        let known = serde_json::to_value(Self::default())
            .map_err(|e| ServoError::Param(e.to_string()))?
            .as_object()
            .map(|o| o.keys().cloned().collect::<Vec<_>>())
            .unwrap_or_default();
        let unknown = map.keys().filter(|k| !known.contains(k)).cloned().collect();
        let params = serde_json::from_value(serde_json::Value::Object(map))
            .map_err(|e| ServoError::Param(format!("parameters: {e}")))?;
        Ok((params, unknown))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_setup() {
        let config = ServoParams::default().to_config().unwrap();
        assert_eq!(config.law.gain, Gain::Constant { lambda: 0.1 });
        assert_eq!(config.camera, PinholeCamera::paper());
        assert_eq!(config.desired, DesiredView::Pose(Pose4::paper_goal()));
        assert_eq!(config.convention, OutputConvention::Velocity);
        assert!(
            config.frame_timeout_s <= 0.1 - 0.02,
            "hover must follow within 100 ms at 50 Hz"
        );
        assert!(config.model.ends_with("models/corners.onnx"));
    }

    #[test]
    fn yaml_overrides_only_what_it_names() {
        let p =
            ServoParams::from_yaml("gain: adaptive\nconvention: bebop\ndesired_corners: [1, 2, 3, 4, 5, 6, 7, 8]\n")
                .unwrap();
        assert_eq!(p.gain, "adaptive");
        assert_eq!(p.fx, ServoParams::default().fx);
        let c = p.to_config().unwrap();
        assert_eq!(c.convention, OutputConvention::Bebop);
        match c.desired {
            DesiredView::Corners(k) => assert_eq!((k[3].x, k[3].y), (7.0, 8.0)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bad_values_are_named_in_the_error() {
        for (yaml, needle) in [
            ("gain: fast", "~gain"),
            ("lambda: -1\n", "~lambda"),
            ("desired_corners: [1, 2, 3]", "~desired_corners"),
            ("fx: .nan", "camera fallback"),
            ("convention: mavlink", "~convention"),
            ("frame_timeout: 0", "~frame_timeout"),
        ] {
            let err = ServoParams::from_yaml(yaml).and_then(|p| p.to_config()).unwrap_err();
            assert!(err.to_string().contains(needle), "{yaml}: {err}");
        }
    }

    #[test]
    fn unknown_keys_are_reported_not_fatal() {
        let mut map = serde_json::Map::new();
        map.insert("gain".into(), "adaptive".into());
        map.insert("lamda".into(), 0.3.into());
        let (p, unknown) = ServoParams::from_json_map(map).unwrap();
        assert_eq!(p.gain, "adaptive");
        assert_eq!(unknown, vec!["lamda".to_string()]);
    }
}
