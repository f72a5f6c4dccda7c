//! Pure visual-servoing math: camera model, point features, interaction
//! matrix, control law, gains, frame changes, 4-DOF reduction, depth and
//! output mapping. Depends on nalgebra only, so it can be tested and reused
//! without ROS, OpenCV or ONNX Runtime.

use thiserror::Error;

/// Everything that can go wrong in the servo math. Each variant names the
/// offending input so that a caller can log it and fall back to hover.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum IbvsError {
    #[error("invalid camera intrinsics: {0}")]
    InvalidCamera(String),
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("depth must be finite and > 0, got {0}")]
    InvalidDepth(f64),
    #[error("degenerate corners: {0}")]
    DegenerateCorners(String),
    #[error("interaction matrix is rank deficient (cond = {0})")]
    Singular(f64),
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
}

pub mod camera;
pub mod depth;
pub mod features;
pub mod frames;
pub mod gain;
pub mod interaction;
pub mod law;
pub mod linalg;
pub mod output;
pub mod predict;
pub(crate) mod serde_na;
pub mod target;

pub use camera::{CameraMount, PinholeCamera};
pub use depth::DepthMode;
pub use features::Corners;
pub use gain::Gain;
pub use interaction::InteractionKind;
pub use law::{LawConfig, Reduction, ServoInput, ServoOutput};
pub use output::{BebopScaling, OutputConvention, Saturation};
pub use predict::{CommandHistory, PredictionConfig};
pub use target::{Pose4, TargetGeometry};
