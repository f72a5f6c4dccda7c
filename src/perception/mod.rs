//! Corner detection: the one small trait every detector implements, and the
//! ground-truth detector used until (and beside) the CNN.
//!
//! Perception never imports ROS: detectors take a [`Frame`] and return
//! pixel corners in the target's own order.

pub mod align;
pub mod classical;
pub mod cnn;
pub mod complete;
pub mod compressed;
pub mod decode;
pub mod preprocess;
pub mod refine;
pub mod track;
pub mod truth;
pub mod undistort;
pub mod verify;

use thiserror::Error;

use crate::ibvs::{Corners, PinholeCamera};
use crate::image::RgbImage;
use preprocess::RawImage;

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
    /// The frame's share of a search for the target ran out before the
    /// search ended: it goes on on the next frame (hover meanwhile).
    #[error("target lost, still searching: {0}")]
    Searching(String),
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

/// One camera frame as a detector sees it: the driver's buffer as it came
/// (any supported encoding, any row step), so that the node, the bag
/// replay and the simulator hand the detector the same thing.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Seconds (sim time or header stamp).
    pub stamp: f64,
    pub image: Option<RawImage<'a>>,
    /// Present only in simulation and labelled data.
    pub ground_truth: Option<&'a GroundTruth>,
}

impl<'a> Frame<'a> {
    /// A rendered or loaded RGB8 image without ground truth.
    pub fn rgb(stamp: f64, image: &'a RgbImage) -> Self {
        Self {
            stamp,
            image: Some(RawImage::rgb8(image.width, image.height, &image.data)),
            ground_truth: None,
        }
    }

    /// Ground truth only (the truth detector needs no pixels).
    pub fn truth(stamp: f64, ground_truth: &'a GroundTruth) -> Self {
        Self {
            stamp,
            image: None,
            ground_truth: Some(ground_truth),
        }
    }
}

/// Wall time of the stages of the last detection, seconds (zero for the
/// stages a detector does not have).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct DetectTimes {
    /// Encoding conversion to RGB.
    pub convert: f64,
    /// Equalization, resizing and scaling to the network's input.
    pub preprocess: f64,
    pub infer: f64,
    /// Decoding the outputs, refinement, completion and the checks.
    pub decode: f64,
}

/// Where a detection's corners come from: the last stage that placed them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum CornerSource {
    /// As the detector found them (truth, network alone, classical).
    #[default]
    Detector,
    /// The edge refinement (and corner completion) after the network.
    Edges,
    /// The print's homography, aligned on its whole appearance
    /// ([`align::PrintAligner`]); `occluded`: a plain occluder hides
    /// enough of the print that its shape is barely pinned by what is
    /// seen ([`align::Alignment::shape_pinned`]): the servo takes only its
    /// move, turn and scale.
    Aligned {
        score: f64,
        inlier_share: f64,
        occluded: bool,
    },
    /// The alignment failed (the reason), so the edge refinement placed them.
    EdgesAfterAlignFailed(align::AlignError),
}

impl std::fmt::Display for CornerSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CornerSource::Detector => f.write_str("detector"),
            CornerSource::Edges => f.write_str("edges"),
            CornerSource::Aligned {
                score,
                inlier_share,
                occluded,
            } => {
                write!(
                    f,
                    "aligned (ZNCC {score:.3} over {:.0} % of the print{})",
                    inlier_share * 100.0,
                    if *occluded { ", under an occluder" } else { "" }
                )
            }
            CornerSource::EdgesAfterAlignFailed(e) => write!(f, "edges (alignment failed: {e})"),
        }
    }
}

/// Corners found in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Pixels, target order (printed top-left first, clockwise).
    pub corners: Corners,
    /// Per corner, in [0, 1].
    pub confidence: [f64; 4],
    pub source: CornerSource,
}

/// A single image looks at a still view at most this many times
/// ([`detect_still`]; the CNN's longest search,
/// [`cnn::LONGEST_SEARCH_FRAMES`], takes fewer frames).
pub const MAX_STILL_FRAMES: usize = 24;

/// The answer for a single image, from scratch: the detector started
/// over and the frame looked at as often as its search takes (as a
/// hovering drone sees it), at most [`MAX_STILL_FRAMES`] times.
pub fn detect_still(detector: &mut dyn CornerDetector, frame: &Frame<'_>) -> Result<Detection, DetectError> {
    detector.start_over();
    until_the_search_ends(|| detector.detect(frame))
}

/// `look` at a still view again while it answers
/// [`DetectError::Searching`], at most [`MAX_STILL_FRAMES`] times; a
/// search that has not ended by then (it never should) is the target
/// lost, not a search that the caller would wait on.
pub fn until_the_search_ends(
    mut look: impl FnMut() -> Result<Detection, DetectError>,
) -> Result<Detection, DetectError> {
    let mut result = look();
    for _ in 1..MAX_STILL_FRAMES {
        if !matches!(result, Err(DetectError::Searching(_))) {
            break;
        }
        result = look();
    }
    match result {
        Err(DetectError::Searching(reason)) => Err(DetectError::TargetLost(format!(
            "the search did not end in {MAX_STILL_FRAMES} looks at the frame ({reason})"
        ))),
        other => other,
    }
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
    /// Where the last `detect` spent its time.
    fn times(&self) -> DetectTimes {
        DetectTimes::default()
    }
    /// Whether the detector's wall time is part of the loop's delay (the
    /// CNN and classical detectors; the truth detector costs nothing real),
    /// so the simulator delays the command by it.
    fn costs_real_time(&self) -> bool {
        self.needs_image()
    }
    /// New intrinsics (from camera_info): detectors whose geometry depends
    /// on them (the CNN's corner completion) follow.
    fn set_camera(&mut self, _camera: &PinholeCamera) {}
    /// Drops what the detector carries from one frame to the next (the
    /// CNN's tracked print): the servo calls it on every frame it did not
    /// fly on (through [`CornerDetector::refused`] when its verification
    /// refused a detection), so a rejected detection is never the start of
    /// the next.
    fn forget(&mut self) {}
    /// The servo refused the detection this detector answered last (the
    /// verification against the print): like [`CornerDetector::forget`],
    /// and a detector that can look differently at the same view (the
    /// CNN's search after a refusal, `CnnConfig::refusal_search`) may do
    /// so on the next frame. Whether it will: a single image is then
    /// worth looking at once more.
    fn refused(&mut self, _det: &Detection) -> bool {
        self.forget();
        false
    }
    /// Drops everything carried from one frame to the next, an
    /// unfinished search included ([`CornerDetector::forget`] keeps
    /// that: a frame the servo hovered on because the search was not
    /// done must not end it). For a view unrelated to the last.
    fn start_over(&mut self) {
        self.forget();
    }
    /// Whether the last `detect` left a search unfinished, to go on on
    /// the next frame (the CNN's, [`cnn::CnnConfig::frame_steps`]).
    fn searching(&self) -> bool {
        false
    }
    /// Whether the last `detect` followed the print from the last frame
    /// (the CNN's tracked alignment) instead of finding it afresh: the
    /// servo looks afresh on the same frame when it refuses such a
    /// detection.
    fn tracked(&self) -> bool {
        false
    }
}
