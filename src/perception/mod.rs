//! Corner detection: the one small trait every detector implements, and the
//! ground-truth detector used until (and beside) the CNN.
//!
//! Perception never imports ROS: detectors take a [`Frame`] and return
//! pixel corners in the target's own order.

pub mod classical;
pub mod cnn;
pub mod complete;
pub mod decode;
pub mod preprocess;
pub mod refine;
pub mod track;
pub mod truth;

use thiserror::Error;

use crate::ibvs::Corners;
use crate::image::RgbImage;

/// What a detector can fail with; every variant leads the caller to command
/// hover and report the reason.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum DetectError {
    #[error("detector needs an image but the frame has none")]
    NoImage,
    #[error("detector needs ground truth but the frame has none")]
    NoGroundTruth,
    #[error("target lost: {0}")]
    TargetLost(String),
    #[error("implausible detection: {0}")]
    Implausible(String),
    #[error("detector backend failed: {0}")]
    Backend(String),
    #[error("bad image: {0}")]
    BadImage(String),
}

/// The true corners of a simulated frame (pixels, target order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruth {
    pub corners: Corners,
    /// Per corner: in front of the camera, inside the image and not occluded.
    pub visible: [bool; 4],
    /// Per corner: in front of the camera and inside the image (occluders ignored).
    pub in_image: [bool; 4],
}

/// One camera frame as a detector sees it.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Seconds (sim time or header stamp).
    pub stamp: f64,
    pub image: Option<&'a RgbImage>,
    /// Present only in simulation and labelled data.
    pub ground_truth: Option<&'a GroundTruth>,
}

/// Corners found in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Pixels, target order (printed top-left first, clockwise).
    pub corners: Corners,
    /// Per corner, in [0, 1].
    pub confidence: [f64; 4],
}

/// A corner detector. `&mut self` so that detectors may keep state (a
/// tracker, an inference session, a noise generator).
pub trait CornerDetector {
    /// A short name for logs and summaries.
    fn name(&self) -> &str;
    /// Whether the caller must render or decode an image for it; the truth
    /// detector does not, which keeps sweeps fast.
    fn needs_image(&self) -> bool {
        true
    }
    fn detect(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError>;
    /// Wall-clock seconds the last `detect` took, for detectors whose cost
    /// is real (the simulator then delays the command by it).
    fn last_latency_s(&self) -> Option<f64> {
        None
    }
}
