//! The servo as a plain algorithm: one camera frame in, one command out,
//! plus the state that explains it. This is the one pipeline from corners
//! to command: `ibvs_node`, `deep_ibvs replay` and `deep_ibvs sim` (with
//! the truth, CNN or classical detector) all call [`ServoCore::step`], so
//! every closed-loop figure is a figure of the code that flies.
//!
//! It depends on `ibvs` (the law) and `perception` (the detectors) only:
//! the target's geometry and the desired view are parameters, not the
//! simulator's world.
//!
//! Every failure (a malformed image, a uniform frame, a lost target, a
//! NaN, a singular interaction matrix) yields the zero command (hover) and
//! a status code, never a panic.

pub mod calibration;
pub mod params;

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Point2, Vector4};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::ibvs::depth::{corner_depths, DepthMode};
use crate::ibvs::features::normalize_corners;
use crate::ibvs::law::{camera_twist_of_body, corner_weights, weighted_error_norm, LawConfig, ServoInput, ServoOutput};
use crate::ibvs::output::{to_command, BebopScaling, OutputConvention, Saturation};
use crate::ibvs::predict::{propagate, CommandHistory, PredictionConfig};
use crate::ibvs::{Corners, PinholeCamera, Pose4, TargetGeometry};
use crate::perception::align::AlignConfig;
use crate::perception::classical::{ClassicalConfig, ClassicalDetector};
use crate::perception::cnn::{CnnConfig, CnnDetector};
use crate::perception::complete::{is_rectangle_image, rectangle_corners, CompletionConfig};
use crate::perception::preprocess::brightness_spread;
use crate::perception::track::{CornerTracker, TrackerConfig};
use crate::perception::undistort::Lens;
use crate::perception::verify::{Displacement, PrintTemplate, VerifyConfig};
use crate::perception::{CornerDetector, CornerSource, DetectError, Detection, Frame};

pub use calibration::CameraCalibration;
pub use params::ServoParams;

#[derive(Debug, Error)]
pub enum ServoError {
    #[error("parameter {0}")]
    Param(String),
    #[error("detector: {0}")]
    Detector(String),
    #[error("camera: {0}")]
    Camera(String),
}

/// Which detector [`ServoCore::new`] loads (the simulator may hand the
/// servo any other [`CornerDetector`], such as the truth).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectorKind {
    Cnn,
    Classical,
}

/// Where the desired features come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DesiredView {
    /// Taught corners, pixels of the (raw) image, target order.
    Corners(Corners),
    /// The target seen from this drone pose; follows the intrinsics when
    /// camera_info changes them.
    Pose(Pose4),
}

/// Everything the servo needs, checked (see [`ServoParams::to_config`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ServoConfig {
    pub detector: DetectorKind,
    pub model: PathBuf,
    pub intra_threads: usize,
    pub cuda: bool,
    pub law: LawConfig,
    pub depth: DepthMode,
    /// The printed target: its size (for depth and the corner completion)
    /// and, for [`DesiredView::Pose`], where it hangs.
    pub target: TargetGeometry,
    pub desired: DesiredView,
    /// Intrinsics until a valid camera_info replaces them.
    pub camera: PinholeCamera,
    pub convention: OutputConvention,
    pub saturation: Saturation,
    pub bebop_scaling: BebopScaling,
    pub min_corner_confidence: f64,
    pub complete_corners: bool,
    /// Frame-to-frame check of the corners; `None` turns it off.
    pub track: Option<TrackerConfig>,
    pub convergence_threshold: f64,
    /// A frame whose brightness varies less than this (0..255, see
    /// [`brightness_spread`]) shows no target: hover.
    pub min_brightness_spread: f64,
    /// The print (PNG or JPEG), which the CNN's alignment and the
    /// verification compare the frame with.
    pub template: PathBuf,
    /// The CNN's direct alignment of the print after the network (see
    /// [`crate::perception::align`]); `None`: edge refinement only.
    pub align: Option<AlignConfig>,
    /// The CNN looks again at four windows of a frame whose print it could
    /// not align (see `CnnConfig::second_look`): one frame in 20-40 more
    /// verified among clutter, dark and bright scenes, at 4 more
    /// inferences on those frames (up to 7 with the zooms, `zoom_look`).
    pub second_look: bool,
    /// The second look also runs the network close up on small prints a
    /// look found but could not align (`CnnConfig::zoom`).
    pub zoom_look: bool,
    /// A print aligned from the network's corners that the verification
    /// refuses is searched for again on the next frame of the same view,
    /// away from the refused corners (`CnnConfig::refusal_search`; needs
    /// `second_look`, whose steps it runs).
    pub refusal_search: bool,
    /// The share of a frame the CNN's search for a print its first look
    /// did not align may take (`CnnConfig::frame_steps`); the rest goes on
    /// on the next frames, which hover.
    pub search_frame_steps: u32,
    /// The CNN aligns the print from the last flown frame's corners first,
    /// and runs the network only when that fails (see
    /// `CnnConfig::track`): most frames of a flight then cost an alignment
    /// and no inference.
    pub track_print: bool,
    /// Every detection on a frame is verified against the print (see
    /// [`crate::perception::verify`]); `None` turns the check off.
    pub verify: Option<VerifyConfig>,
    /// Delay compensation and the feature filter (see
    /// [`crate::ibvs::predict`]): the law acts on the features predicted to
    /// the time its command acts; `None`: the paper's law on the measured
    /// features.
    pub prediction: Option<PredictionConfig>,
}

impl ServoConfig {
    /// The paper's setup (the defaults of [`ServoParams`]).
    pub fn paper() -> Self {
        let target = TargetGeometry::default();
        Self {
            detector: DetectorKind::Cnn,
            model: crate::perception::cnn::default_model_path(),
            intra_threads: 1,
            cuda: false,
            law: LawConfig::default(),
            depth: DepthMode::TargetSize {
                width: target.width,
                height: target.height,
                fallback: 0.7,
            },
            target,
            desired: DesiredView::Pose(Pose4::paper_goal()),
            camera: PinholeCamera::paper(),
            convention: OutputConvention::Velocity,
            saturation: Saturation::default(),
            bebop_scaling: BebopScaling::default(),
            min_corner_confidence: 0.5,
            complete_corners: true,
            track: Some(TrackerConfig::default()),
            convergence_threshold: 0.01,
            min_brightness_spread: 1.0,
            template: crate::perception::verify::default_template_path(),
            align: Some(AlignConfig::default()),
            second_look: true,
            zoom_look: true,
            refusal_search: true,
            search_frame_steps: crate::perception::cnn::DEFAULT_FRAME_STEPS,
            track_print: true,
            verify: Some(VerifyConfig::default()),
            prediction: None,
        }
    }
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
    BadParameter = 7,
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
    /// With prediction: `||s_d - s||` of the filtered features at the
    /// frame's capture (weighted like `error_norm`); NaN otherwise.
    pub estimated_error_norm: f64,
    /// With prediction: how far ahead of the capture the command acts (the
    /// delay the servo compensated), s; NaN otherwise.
    pub horizon: f64,
    /// The stamp went backwards from the previous image (a bag on loop, a
    /// restarted driver): the servo carries on from this image.
    pub stamp_went_back: bool,
    /// What placed the corners the servo flew on (`None` when it flew on
    /// none): a frame whose alignment does not pin the print's shape (an
    /// occluder over part of it) moves the feature filter by a similarity
    /// alone, and the simulator's CSV says which frames those were.
    #[serde(skip)]
    pub source: Option<CornerSource>,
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
            estimated_error_norm: f64::NAN,
            horizon: f64::NAN,
            stamp_went_back: false,
            source: None,
        }
    }

    /// The detected corners (pixels), if this step had a detection.
    pub fn detected_corners(&self) -> Option<Corners> {
        let c = self.current_corners;
        c.iter()
            .all(|v| v.is_finite())
            .then(|| [0, 1, 2, 3].map(|i| Point2::new(c[2 * i], c[2 * i + 1])))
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
    /// Seconds from the frame's stamp to its arrival at the servo, where
    /// the caller knows it (ibvs_node: now minus the header stamp); the
    /// prediction adds it to its configured delay.
    pub frame_age: Option<f64>,
    /// The servo's own time for this frame as the caller accounts for it,
    /// s: the simulator's fixed processing time (or 0 where it adds none
    /// to the loop's delay), so that the prediction compensates the delay
    /// the plant applies and a run does not depend on the machine's load.
    /// `None` (ibvs_node): the time measured, for a detector whose time is
    /// real.
    pub own_time: Option<f64>,
}

/// The desired view, computed once per intrinsics.
#[derive(Debug, Clone, Copy)]
struct Desired {
    /// Pixels, for the state and the overlay.
    pixels: Corners,
    normalized: Corners,
    depths: [f64; 4],
}

/// A print score above which a detection is taken as it is; below it (but
/// passing), single-corner rebuilds are tried in case one corner is far
/// off (the median of the cells cannot see one corner's region).
const CONFIDENT_SCORE: f64 = 0.9;

/// The score corners that the detector could not align must reach (see
/// `ServoCore::verify`; calibrated on the independent scenes: README,
/// *Perception outside the renderer*).
const UNALIGNED_MIN_SCORE: f64 = 0.75;

/// The print's inside, without its border ring
/// ([`PrintTemplate::interior_score`]), must correlate at least this well.
/// Measured on the independent scenes (README, *Perception outside the
/// renderer*): true prints 0.29 and more (the lowest an occluder over a
/// corner), blank cards and washed-out posters below 0.1.
const INTERIOR_MIN_SCORE: f64 = 0.25;

/// How far the alignment may move a corner from the detector's, px.
const MAX_ALIGN_SHIFT_PX: f64 = 8.0;

/// A print aligned afresh under an occluder (its shape barely pinned by
/// what is seen) must still be the image of the target's rectangle to
/// within this many pixels at every corner (plus 1.5 px of corner noise as
/// the view amplifies it; [`is_rectangle_image`]). The occluded score
/// judges only what the mask leaves, and in the held-out markers and
/// clutter worlds it passed fits that had run to a neighbouring marker or
/// poster: one corner 29 and 33 px off, 10 and 14 px on average. On the
/// held-out occlusion world's true prints under the box a bound of 3 px
/// refused 7 more full views (of 265), 6 px 4, and 10 px none (README,
/// *Perception outside the renderer*). A tracked print is not judged so:
/// its shape is the last verified frame's, kept under an occluder or
/// within `keeps_its_shape`'s misfit of it, and a kept shape moved across
/// the frame drifts from an exact image of the rectangle (17-18 px carried
/// 200 px at 1 m) without being a wrong fit.
const OCCLUDED_RECTANGLE_PX: f64 = 10.0;

/// A detector that may be handed to the servo (it runs in ROS callbacks).
pub type BoxedDetector = Box<dyn CornerDetector + Send>;

/// The servo: detector, frame checks, tracker, law, saturation and output
/// convention.
pub struct ServoCore {
    config: ServoConfig,
    detector: BoxedDetector,
    lens: Lens,
    desired: Desired,
    last_stamp: Option<f64>,
    tracker: Option<CornerTracker>,
    template: Option<PrintTemplate>,
    predictor: Option<Predictor>,
}

/// A gap between frames after which the filter starts again, s.
const MAX_FILTER_GAP_S: f64 = 0.5;

/// The longest piece of the prediction's integration, s.
const PREDICTION_STEP_S: f64 = 0.01;

/// The prediction's state: the commands in flight and the filtered
/// features (normalized, undistorted) and depths at the last frame.
#[derive(Debug, Clone)]
struct Predictor {
    config: PredictionConfig,
    history: CommandHistory,
    estimate: Option<(f64, Corners, [f64; 4])>,
    /// The autopilot's horizontal velocity offset (what the drone flies
    /// on top of the command), estimated from the measured velocity.
    offset: [f64; 2],
    /// When the anchor's velocity was last a measured one.
    measured_at: Option<f64>,
    /// Frames in a row whose shape the filter did not believe, the last
    /// of them, and how many in a row agreed with the one before.
    outlier_frames: u32,
    doubted: Option<Corners>,
    agreeing: u32,
    /// Why the last frame was not believed (the servo hovers on it).
    rejected: Option<String>,
}

/// For messages: normalized units in pixels of the paper's camera.
const PX_PER_NORMALIZED: f64 = 462.137;

/// How far (px, the largest corner's distance beyond a similarity) a
/// measurement whose shape is not pinned may differ from the predicted
/// shape and still move the filter by a similarity alone. A similarity is
/// blind to the mode the drone controls worst (a lateral offset with a
/// compensating yaw changes the print's perspective, not its position or
/// size): fed only similarities while a box hid half of the print, the
/// drone drifted in that mode until the true error left 0.01 with the
/// filter's still at 0.004. An occluder biased the shape by 0.5-2 px at
/// the far corners; what exceeds the deadband is taken as the drone's
/// drift (all of a shape difference at once hovered the drone early in
/// the approach: a prediction 3 px off a similarity reads as a misplaced
/// corner). Over 48 deterministic runs of the occlusion world
/// (`--processing-ms 1..24`, both delays) 1.0 px and 1.5 px both met the
/// issue's targets in 45; the true error stayed converged in 47 with
/// 1.0 px and in 45 with 1.5 px (on the first 24, 0.75 px: 22).
const UNPINNED_SHAPE_DEADBAND_PX: f64 = 1.0;

impl Predictor {
    fn new(config: PredictionConfig) -> Self {
        Self {
            config,
            history: CommandHistory::new(config.time_constants(), config.command_hold),
            estimate: None,
            offset: [0.0; 2],
            measured_at: None,
            outlier_frames: 0,
            doubted: None,
            agreeing: 0,
            rejected: None,
        }
    }

    fn reset(&mut self) {
        self.history.reset();
        self.estimate = None;
        self.offset = [0.0; 2];
        self.measured_at = None;
        self.outlier_frames = 0;
        self.doubted = None;
        self.agreeing = 0;
    }

    /// Updates the offset from the measured velocity against the model's
    /// (which started from the previous measurement) and re-anchors the
    /// model on the measurement. A first-order lag misses an input offset
    /// `w` by `w (1 - exp(-dt / tau))` over `dt`.
    fn measure_velocity(&mut self, stamp: f64, velocity: Option<[f64; 2]>) {
        let Some(v) = velocity.filter(|v| v.iter().all(|x| x.is_finite())) else {
            self.measured_at = None;
            return;
        };
        let tau = self.config.velocity_time_constant;
        if let (Some(since), Some((at, model)), true) = (
            self.measured_at,
            self.history.anchor_velocity(),
            self.config.offset_gain > 0.0 && tau > 0.0,
        ) {
            let dt = stamp - since;
            let seen = 1.0 - (-dt / tau).exp();
            if at == stamp && dt > 0.0 && dt <= MAX_FILTER_GAP_S && seen > 1e-6 {
                for i in 0..2 {
                    let w = (v[i] - model[i]) / seen;
                    self.offset[i] += self.config.offset_gain * (w - self.offset[i]);
                }
            }
        }
        self.history.correct_horizontal_velocity(v);
        self.measured_at = Some(stamp);
    }

    /// The command to send for the twist `q` the law wants the drone to
    /// fly: less the offset the autopilot adds.
    fn offset_command(&self, q: &Vector4<f64>) -> Vector4<f64> {
        Vector4::new(q[0] - self.offset[0], q[1] - self.offset[1], q[2], q[3])
    }

    /// What the drone flies for the command `c` sent.
    fn effective(&self, c: &[f64; 4]) -> Vector4<f64> {
        Vector4::new(c[0] + self.offset[0], c[1] + self.offset[1], c[2], c[3])
    }

    /// Filters the measured features (the previous estimate moved by the
    /// commands in flight, blended with the measurement; a corner the law
    /// leaves out keeps the prediction), then predicts them to the time
    /// the command acts (`stamp + horizon`, plus the lag's lead). Returns
    /// the filtered features and depths at `stamp` and the predicted ones.
    ///
    /// `shape_pinned`: whether the measurement's shape is to be believed.
    /// A print seen partly under an occluder (a fifth of it or more hidden,
    /// or accepted only by the occluded score) pins
    /// its position, turn and size, not its perspective: its corners on
    /// the hidden side ran 1.2-1.7 px off for a second in the occlusion
    /// world, a shape error the drone cannot null, which it answered by
    /// sliding sideways and yawing (the mode the image barely sees) until
    /// the true error left 0.01. Such a measurement corrects the
    /// prediction only by the similarity that best moves it onto the
    /// measurement; the shape stays the prediction's, which the commands
    /// carry from the last frames seen whole, within
    /// [`UNPINNED_SHAPE_DEADBAND_PX`] of the measured one.
    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn filter_and_predict(
        &mut self,
        stamp: f64,
        horizon: f64,
        measured: (&Corners, &[f64; 4]),
        weights: &[f64; 4],
        c_v_b4: &nalgebra::SMatrix<f64, 6, 4>,
        velocity: Option<[f64; 2]>,
        shape_pinned: bool,
    ) -> ((Corners, [f64; 4]), (Corners, [f64; 4])) {
        let cfg = self.config;
        self.rejected = None;
        let (mut s, mut z) = (*measured.0, *measured.1);
        if let Some((t_prev, s_prev, z_prev)) = self.estimate {
            let gap = stamp - t_prev;
            if gap > 0.0 && gap <= MAX_FILTER_GAP_S {
                let (pieces, _) = self.history.pieces(t_prev, stamp, PREDICTION_STEP_S);
                if let Ok((sp, zp)) = propagate(&s_prev, &z_prev, c_v_b4, &pieces) {
                    if !shape_pinned {
                        let used: Vec<usize> = (0..4).filter(|i| weights[*i] > 0.0).collect();
                        // The shape is the prediction's within a deadband;
                        // beyond it the prediction has drifted more than an
                        // occluder biases a shape (see
                        // `UNPINNED_SHAPE_DEADBAND_PX`).
                        let deadband = UNPINNED_SHAPE_DEADBAND_PX / PX_PER_NORMALIZED;
                        s = crate::ibvs::predict::shape_beyond_deadband(&sp, &s, &used, deadband);
                    }
                    // A frame whose quadrilateral does not have the
                    // predicted shape (beyond a similarity: the drone's
                    // unmodelled motion moves all corners alike) is an
                    // occluder's edge or a misplaced corner, verified all
                    // the same: the filter keeps its prediction, for a
                    // while.
                    let used: Vec<usize> = (0..4).filter(|i| weights[*i] > 0.0).collect();
                    let misfit = crate::ibvs::predict::similarity_misfit(&sp, &s, &used);
                    // So is a jump of the whole quadrilateral that the
                    // commands cannot explain.
                    let innovation = used
                        .iter()
                        .map(|&i| (s[i].x - sp[i].x).abs().max((s[i].y - sp[i].y).abs()))
                        .fold(0.0, f64::max);
                    // (The model's error grows with the motion it predicts.)
                    let motion = used
                        .iter()
                        .map(|&i| (sp[i].x - s_prev[i].x).abs().max((sp[i].y - s_prev[i].y).abs()))
                        .fold(0.0, f64::max);
                    let suspicious = misfit > cfg.outlier_gate || innovation > cfg.max_innovation + motion;
                    // Outliers that agree with each other for a while are a
                    // view that changed: taken. Flickering ones never are.
                    let agrees = self.doubted.is_some_and(|prev| {
                        let jump = used
                            .iter()
                            .map(|&i| (s[i].x - prev[i].x).abs().max((s[i].y - prev[i].y).abs()))
                            .fold(0.0, f64::max);
                        crate::ibvs::predict::similarity_misfit(&prev, &s, &used) <= cfg.outlier_gate
                            && jump <= cfg.max_innovation + motion
                    });
                    self.agreeing = if suspicious && agrees { self.agreeing + 1 } else { 0 };
                    self.doubted = suspicious.then_some(s);
                    let outlier = suspicious && self.agreeing < cfg.agree_frames;
                    self.outlier_frames = if outlier { self.outlier_frames + 1 } else { 0 };
                    if !outlier {
                        self.doubted = None;
                        self.agreeing = 0;
                    }
                    if outlier {
                        self.rejected = Some(format!(
                            "the detection contradicts the prediction from the commands in flight (shape {:.1} px off a similarity, jump {:.1} px; {} such frames in a row, {} of them agreeing, {} needed): hover",
                            misfit * PX_PER_NORMALIZED,
                            innovation * PX_PER_NORMALIZED,
                            self.outlier_frames,
                            self.agreeing,
                            cfg.agree_frames
                        ));
                    }
                    // A changed view: the measurement as it is.
                    if !suspicious || outlier {
                        let a = cfg.measurement_weight;
                        for i in 0..4 {
                            let w = if weights[i] > 0.0 && !outlier { a } else { 0.0 };
                            s[i] = Point2::new(sp[i].x + w * (s[i].x - sp[i].x), sp[i].y + w * (s[i].y - sp[i].y));
                            z[i] = zp[i] + w * (z[i] - zp[i]);
                        }
                    }
                }
            }
        }
        self.estimate = Some((stamp, s, z));
        self.history.forget_before(stamp);
        self.measure_velocity(stamp, velocity);
        let (mut pieces, v_act) = self.history.pieces(stamp, stamp + horizon, PREDICTION_STEP_S);
        // The lead: each component's velocity held for its time constant
        // (the same displacement as the component's lead).
        let lead = cfg.lead();
        let longest = lead.max();
        if longest > 0.0 {
            let n = (longest / PREDICTION_STEP_S).ceil().max(1.0);
            let v_lead = v_act.component_mul(&lead) / longest;
            pieces.extend(std::iter::repeat((longest / n, v_lead)).take(n as usize));
        }
        let predicted = propagate(&s, &z, c_v_b4, &pieces).unwrap_or((s, z));
        ((s, z), predicted)
    }
}

/// The corner completion for `camera` and the configured target's shape.
fn completion_for(config: &ServoConfig, camera: &PinholeCamera) -> CompletionConfig {
    CompletionConfig {
        camera: *camera,
        target_aspect: config.target.width / config.target.height,
        ..CompletionConfig::default()
    }
}

/// Loads the detector `config` names (the ONNX model for `cnn`). A missing
/// or corrupt model is an error here, at start.
pub fn load_detector(config: &ServoConfig) -> Result<BoxedDetector, ServoError> {
    Ok(match config.detector {
        DetectorKind::Cnn => Box::new(
            CnnDetector::load(CnnConfig {
                model: config.model.clone(),
                intra_threads: config.intra_threads,
                cuda: config.cuda,
                completion: config.complete_corners.then(|| completion_for(config, &config.camera)),
                align: config.align,
                second_look: config.second_look,
                zoom: config.zoom_look,
                refusal_search: config.refusal_search,
                frame_steps: config.search_frame_steps,
                track: config.track_print,
                template: config.template.clone(),
                ..CnnConfig::default()
            })
            .map_err(|e| ServoError::Detector(e.to_string()))?,
        ),
        DetectorKind::Classical => Box::new(ClassicalDetector::new(ClassicalConfig::default())),
    })
}

/// The desired view for `lens`: the taught pixels (undistorted by the lens)
/// or the configured target seen from the desired pose.
fn desired_view(config: &ServoConfig, lens: &Lens) -> Result<Desired, ServoError> {
    let camera = &lens.camera;
    let (pixels, ideal) = match &config.desired {
        DesiredView::Corners(c) => {
            let ideal = lens.undistort(c).map_err(|e| ServoError::Camera(e.to_string()))?;
            (*c, ideal)
        }
        DesiredView::Pose(pose) => {
            let in_cam = config
                .target
                .corners_in_camera(&pose.camera_pose(&config.law.camera_mount));
            let mut out = [Point2::origin(); 4];
            for (o, p) in out.iter_mut().zip(in_cam.iter()) {
                *o = camera.project(p).filter(|px| camera.contains(px, 0.0)).ok_or_else(|| {
                    ServoError::Param("~desired_pose: the target is not fully in view from it".into())
                })?;
            }
            (out, out)
        }
    };
    let normalized = normalize_corners(camera, &ideal);
    let depths =
        corner_depths(&normalized, &config.depth).map_err(|e| ServoError::Param(format!("desired view: {e}")))?;
    Ok(Desired {
        pixels,
        normalized,
        depths,
    })
}

impl ServoCore {
    /// The servo with the detector its configuration names.
    pub fn new(config: ServoConfig) -> Result<Self, ServoError> {
        let detector = load_detector(&config)?;
        Self::with_detector(config, detector)
    }

    /// The servo around any detector (the simulator's truth detector, a
    /// test's). `config.detector` and the model fields are then unused.
    pub fn with_detector(config: ServoConfig, mut detector: BoxedDetector) -> Result<Self, ServoError> {
        config
            .law
            .validate()
            .and_then(|_| config.prediction.map_or(Ok(()), |p| p.validate()))
            .and_then(|_| config.saturation.validate())
            .and_then(|_| config.camera.validate())
            .map_err(|e| ServoError::Param(e.to_string()))?;
        let lens = Lens::pinhole(config.camera);
        let desired = desired_view(&config, &lens)?;
        detector.set_camera(&config.camera);
        let template = match &config.verify {
            Some(verify) => Some(
                PrintTemplate::load(&config.template, *verify)
                    .map_err(|e| ServoError::Param(format!("~template: {e}")))?,
            ),
            None => None,
        };
        Ok(Self {
            detector,
            lens,
            desired,
            last_stamp: None,
            tracker: config.track.map(CornerTracker::new),
            template,
            predictor: config.prediction.map(Predictor::new),
            config,
        })
    }

    pub fn config(&self) -> &ServoConfig {
        &self.config
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.lens.camera
    }

    pub fn lens(&self) -> &Lens {
        &self.lens
    }

    pub fn detector_name(&self) -> &str {
        self.detector.name()
    }

    /// Whether the detector's wall time is part of the loop's delay.
    pub fn detector_costs_real_time(&self) -> bool {
        self.detector.costs_real_time()
    }

    /// Whether the detector needs pixels (the truth detector does not).
    pub fn detector_needs_image(&self) -> bool {
        self.detector.needs_image()
    }

    pub fn desired_pixels(&self) -> &Corners {
        &self.desired.pixels
    }

    /// Replaces the intrinsics and distortion (from a camera_info, checked
    /// by [`CameraCalibration::lens`]). A desired view that no longer fits
    /// is rejected and the old lens kept. Returns whether anything changed.
    pub fn set_lens(&mut self, lens: Lens) -> Result<bool, ServoError> {
        lens.camera.validate().map_err(|e| ServoError::Camera(e.to_string()))?;
        if lens == self.lens {
            return Ok(false);
        }
        let desired = desired_view(&self.config, &lens)?;
        self.lens = lens;
        self.desired = desired;
        self.detector.set_camera(&lens.camera);
        Ok(true)
    }

    /// Replaces the intrinsics of an undistorted camera.
    pub fn set_camera(&mut self, camera: PinholeCamera) -> Result<bool, ServoError> {
        self.set_lens(Lens::pinhole(camera))
    }

    /// A hover step with this core's desired corners.
    pub fn hover(&self, stamp: f64, status: ServoStatus, text: impl Into<String>) -> ServoStep {
        ServoStep::hover(stamp, status, text, &self.desired.pixels)
    }

    /// One frame in, one step out.
    pub fn step(&mut self, frame: &Frame<'_>, measured: &Measured) -> ServoStep {
        let start = Instant::now();
        let stamp_went_back = self.last_stamp.is_some_and(|last| frame.stamp < last);
        self.last_stamp = Some(frame.stamp);
        if stamp_went_back || !frame.stamp.is_finite() {
            self.detector.forget();
            if let Some(p) = &mut self.predictor {
                p.reset();
            }
        }
        let mut latency = StageLatency::default();
        let track_before = self.tracker.clone();
        let detection = self.detect(frame, &mut latency);
        let followed = self.detector.tracked();
        let (mut checked, mut refused) = self.judge(frame, detection);
        if checked.is_err() && followed {
            // The print followed from the last frame and refused here is
            // looked for afresh on the same frame (the network's start and
            // the rebuilt ones), before hovering: the aligner leaves the
            // displacement test of a tracked fit to this verification.
            self.detector.forget();
            self.tracker = track_before;
            let detection = self.detect(frame, &mut latency);
            (checked, refused) = self.judge(frame, detection);
        }
        let horizon = self.horizon(measured, start);
        let mut step = match checked {
            Ok(det) => {
                let t = Instant::now();
                let step = self.control(frame.stamp, &det, measured, horizon);
                latency.control = t.elapsed().as_secs_f64();
                step
            }
            Err(e) => {
                // What was not flown on must not start the next frame; a
                // detection the verification refused is the detector's to
                // know (the CNN searches the view again, away from it).
                if let Some(det) = &refused {
                    self.detector.refused(det);
                } else {
                    self.detector.forget();
                }
                let status = match e {
                    DetectError::BadImage(_) | DetectError::NoImage => ServoStatus::BadImage,
                    _ => ServoStatus::TargetLost,
                };
                self.hover(frame.stamp, status, e.to_string())
            }
        };
        step.stamp_went_back = stamp_went_back;
        step.latency = latency;
        step.latency.total = start.elapsed().as_secs_f64();
        if let Some(p) = &mut self.predictor {
            // Every answer acts, hover included (the zero twist), with
            // the autopilot's offset on top.
            let effective = p.effective(&step.body_twist);
            p.history.push(frame.stamp + horizon, effective);
            step.horizon = horizon;
        }
        step
    }

    /// The time from the frame's capture to its command acting, as the
    /// servo knows it: the configured delay, the frame's age on arrival
    /// (when the caller knows it) and the servo's own time (the caller's
    /// account of it, [`Measured::own_time`], else the time so far when
    /// the detector's time is real). 0 without prediction.
    fn horizon(&self, measured: &Measured, start: Instant) -> f64 {
        let Some(p) = &self.predictor else {
            return 0.0;
        };
        let age = measured
            .frame_age
            .filter(|a| a.is_finite() && (0.0..=1.0).contains(a))
            .unwrap_or(0.0);
        let own = match measured.own_time {
            Some(t) if t.is_finite() && t >= 0.0 => t,
            _ if self.detector.costs_real_time() => start.elapsed().as_secs_f64(),
            _ => 0.0,
        };
        p.config.delay + age + own
    }

    /// Forgets the commands in flight and the filtered features (the drone
    /// was taken to hover by something else: the node's watchdog, a reset).
    pub fn reset_prediction(&mut self) {
        if let Some(p) = &mut self.predictor {
            p.reset();
        }
    }

    /// What the servo would fly on in `frame` seen on its own: the
    /// frame's checks, the detector and the verification, without the
    /// tracker (for evaluating perception on independent frames).
    /// A search the detector spreads over frames runs to its end, on the
    /// frame as a hovering drone would see it again and again.
    pub fn perceive(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError> {
        self.detector.start_over();
        let mut latency = StageLatency::default();
        let det = crate::perception::until_the_search_ends(|| self.detect(frame, &mut latency))?;
        let verified = self.verify(frame, det);
        // Told of a refusal, the detector may look at the view differently
        // once more, as the next frames of a hovering drone would show it.
        if verified.is_err() && self.detector.refused(&det) {
            let det = crate::perception::until_the_search_ends(|| self.detect(frame, &mut latency))?;
            return self.verify(frame, det);
        }
        verified
    }

    /// The tracker's check and the verification of a detection: what to
    /// fly on, and the detection the verification refused, if it did.
    fn judge(
        &mut self,
        frame: &Frame<'_>,
        detection: Result<Detection, DetectError>,
    ) -> (Result<Detection, DetectError>, Option<Detection>) {
        match CornerTracker::check(self.tracker.as_mut(), frame.stamp, detection) {
            Ok(det) => match self.verify(frame, det) {
                Ok(d) => (Ok(d), None),
                Err(e) => (Err(e), Some(det)),
            },
            Err(e) => (Err(e), None),
        }
    }

    /// The frame's checks, then the detector.
    fn detect(&mut self, frame: &Frame<'_>, latency: &mut StageLatency) -> Result<Detection, DetectError> {
        if let Some(raw) = &frame.image {
            let camera = &self.lens.camera;
            if raw.width != camera.width || raw.height != camera.height {
                return Err(DetectError::BadImage(format!(
                    "{}x{} image, but the camera is {}x{}",
                    raw.width, raw.height, camera.width, camera.height
                )));
            }
            let spread = brightness_spread(raw).map_err(|e| DetectError::BadImage(e.to_string()))?;
            if spread.is_nan() || spread < self.config.min_brightness_spread {
                return Err(DetectError::TargetLost(format!(
                    "uniform frame (brightness spread {spread:.2} < {}): covered lens, dark or saturated",
                    self.config.min_brightness_spread
                )));
            }
        }
        let result = self.detector.detect(frame);
        // Added, not set: a frame looked at twice (a refused tracked print
        // looked for afresh) pays for both looks.
        let t = self.detector.times();
        latency.convert += t.convert;
        latency.preprocess += t.preprocess;
        latency.infer += t.infer;
        latency.decode += t.decode;
        result
    }

    /// The detection, with the corners the frame confirms. The print is
    /// checked where the corners put it (median ZNCC, robust to one corner
    /// region hidden or washed out, and so half-blind to one corner
    /// misplaced). When that fails, the print is aligned to the frame from
    /// the corners (up to [`MAX_ALIGN_SHIFT_PX`]); when it fails, scores
    /// below [`CONFIDENT_SCORE`], or the four corners cannot be the image of
    /// the target's rectangle, each corner in turn (one the law leaves out
    /// first) is put where a rectangle through the other three puts it,
    /// and the quadrilateral the print confirms best is kept: the law then
    /// flies on corners the frame verified, not on a corner the network
    /// misplaced (on brick, 25 px at times). Nothing confirmed: target lost.
    fn verify(&self, frame: &Frame<'_>, det: Detection) -> Result<Detection, DetectError> {
        let (det, displacement) = self.verify_match(frame, det)?;
        // Whatever confirmed the corners, the print's content must sit
        // where they put it: the median of the cells is blind to one or
        // two corners misplaced (PrintTemplate::displaced_cells).
        if let (Some(template), Some(raw)) = (&self.template, &frame.image) {
            let d = displacement.unwrap_or_else(|| template.displaced_cells(raw, &det.corners));
            if d.misplaced() {
                return Err(DetectError::TargetLost(format!(
                    "the print's content sits off the corners in {} of {} cells: corners misplaced",
                    d.displaced, d.judged
                )));
            }
        }
        Ok(det)
    }

    /// Whether `corners` can be the image of the target's rectangle through
    /// this camera: every corner within `tolerance_px` (plus the
    /// completion's corner noise as the view amplifies it) of where the
    /// other three put it ([`is_rectangle_image`]).
    fn is_target_image(&self, corners: &Corners, tolerance_px: f64) -> bool {
        let aspect = self.config.target.width / self.config.target.height;
        let noise = CompletionConfig::default().corner_noise_px;
        is_rectangle_image(&self.lens.camera, corners, aspect, tolerance_px, noise)
    }

    /// The detection, with the corners the frame confirms (see
    /// [`ServoCore::verify`]), and for aligned corners their displacement
    /// test, from the same sampling of the frame.
    fn verify_match(
        &self,
        frame: &Frame<'_>,
        det: Detection,
    ) -> Result<(Detection, Option<Displacement>), DetectError> {
        let (Some(template), Some(raw)) = (&self.template, &frame.image) else {
            return Ok((det, None));
        };
        // A detector that aligns the print and could not: the edge-refined
        // corners must match clearly better than the plain check asks (a
        // blank card on a wall reaches 0.5; an occluder over a third of a
        // distant print defeats the alignment but not the cells).
        let strict = match det.source {
            CornerSource::EdgesAfterAlignFailed(reason) => Some(reason),
            _ => None,
        };
        let passes =
            |v: &crate::perception::verify::Verdict| v.passes() && (strict.is_none() || v.score >= UNALIGNED_MIN_SCORE);
        // Corners from the print's aligned homography are its best
        // explanation of the frame: they pass as they are, or not at all.
        if let CornerSource::Aligned { occluded, .. } = det.source {
            if occluded && !self.detector.tracked() && !self.is_target_image(&det.corners, OCCLUDED_RECTANGLE_PX) {
                return Err(DetectError::TargetLost(format!(
                    "the print aligned under an occluder is not the image of the target's rectangle (a corner more than {OCCLUDED_RECTANGLE_PX} px, plus the corner noise the view amplifies, from where the other three put it)"
                )));
            }
            let (verdict, interior, displacement) = template.check_aligned(raw, &det.corners, INTERIOR_MIN_SCORE);
            // A plain occluder over up to about half of the print: judged
            // again without what it hides, with higher bars.
            let (verdict, interior) = if verdict.passes() && interior >= INTERIOR_MIN_SCORE {
                (verdict, interior)
            } else {
                match template.check_occluded(raw, &det.corners) {
                    (v, i) if v.passes() => (v, i),
                    _ => (verdict, interior),
                }
            };
            return if verdict.passes() && interior >= INTERIOR_MIN_SCORE {
                Ok((det, Some(displacement)))
            } else if verdict.passes() {
                Err(DetectError::TargetLost(format!(
                    "the aligned print's inside does not match the frame (score {interior:.2} without its border, needs {INTERIOR_MIN_SCORE:.2}): an outline, not the print"
                )))
            } else {
                Err(DetectError::TargetLost(format!(
                    "the aligned print does not match the frame (score {:.2}, turned {:.2}, needs {:.2} and more than turned)",
                    verdict.score, verdict.turned, verdict.min_score
                )))
            };
        }
        let camera = &self.lens.camera;
        let aspect = self.config.target.width / self.config.target.height;
        let (verdict, displacement) = template.check_with_displacement(raw, &det.corners);
        let consistent = self.is_target_image(&det.corners, CompletionConfig::default().max_consistent_px);
        // True corners score 0.94 or more (README, *Safety*); a pass below
        // that may hide one misplaced corner, which the median cannot see.
        if passes(&verdict) && consistent && verdict.score >= CONFIDENT_SCORE {
            return Ok((det, displacement));
        }
        // An alignment or a rebuild must explain the frame clearly better
        // than corners that already pass.
        let mut best = passes(&verdict).then_some((verdict.score + 0.02, det.corners));
        // The alignment only rescues corners the print does not confirm:
        // applied to every passing detection it trades the network's
        // unbiased noise for a bias of its own, which the drone turns into
        // a lateral offset with a compensating yaw (the mode the image
        // barely sees: 6.6 cm on brick instead of 1-3 cm).
        if !passes(&verdict) {
            let (aligned, _) = template.align(raw, &det.corners, MAX_ALIGN_SHIFT_PX);
            let v = template.check_exact(raw, &aligned);
            if passes(&v) {
                best = Some((v.score, aligned));
            }
        }
        let weights = corner_weights(&det.confidence, self.config.min_corner_confidence);
        let mut order: Vec<usize> = (0..4).collect();
        order.sort_by_key(|i| weights[*i] != 0.0);
        for i in order {
            for candidate in rectangle_corners(camera, &det.corners, i, aspect) {
                let mut corners = det.corners;
                corners[i] = candidate;
                let v = template.check_exact(raw, &corners);
                if passes(&v) && best.map_or(true, |(s, _)| v.score > s) {
                    best = Some((v.score, corners));
                }
            }
        }
        // The edges found an outline the print could not be aligned to:
        // its inside must show the print too (a blank card's does not).
        if let (Some((_, corners)), Some(reason)) = (best, strict) {
            let interior = template.interior_score(raw, &corners);
            if interior < INTERIOR_MIN_SCORE {
                return Err(DetectError::TargetLost(format!(
                    "the print could not be aligned ({reason}) and the inside of the edges' quadrilateral does not show it (score {interior:.2} without its border, needs {INTERIOR_MIN_SCORE:.2})"
                )));
            }
        }
        match best {
            Some((_, corners)) => Ok((Detection { corners, ..det }, None)),
            None => Err(DetectError::TargetLost(match strict {
                Some(reason) => format!(
                    "the print could not be aligned ({reason}) and the edges' quadrilateral does not show it clearly (score {:.2}, turned {:.2}, needs {UNALIGNED_MIN_SCORE:.2} and more than turned)",
                    verdict.score, verdict.turned
                ),
                None => format!(
                    "the detected quadrilateral does not show the print (score {:.2}, turned {:.2}, needs {:.2} and more than turned)",
                    verdict.score, verdict.turned, verdict.min_score
                ),
            })),
        }
    }

    /// Corners to command: depth, law, saturation, output convention, and
    /// a finite check of everything that reaches the drone.
    fn control(&mut self, stamp: f64, det: &Detection, measured: &Measured, horizon: f64) -> ServoStep {
        let mut step = self.hover(stamp, ServoStatus::Ok, "");
        step.current_corners = flatten(&det.corners);
        step.confidence = det.confidence;
        step.source = Some(det.source);
        let law = self.law_output(stamp, det, measured, horizon, &mut step);
        // A verified detection the prediction does not believe: hover.
        if let Some(why) = self.predictor.as_mut().and_then(|p| p.rejected.take()) {
            step.status = ServoStatus::TargetLost;
            step.status_text = why;
            return step;
        }
        let out = match law {
            Ok(out) if out.body_twist.iter().all(|v| v.is_finite()) => out,
            Ok(_) => return self.law_error(step, "non-finite twist".into()),
            Err(e) => return self.law_error(step, e),
        };
        let mut twist: Vector4<f64> = self.config.saturation.apply(&out.body_twist);
        if let (Some(p), OutputConvention::Velocity) = (&self.predictor, self.config.convention) {
            // The bebop convention's own velocity feedback does this there.
            twist = self.config.saturation.apply(&p.offset_command(&twist));
        }
        let command = to_command(
            &twist,
            self.config.convention,
            &self.config.bebop_scaling,
            measured.velocity,
        );
        if !command.iter().all(|v| v.is_finite()) {
            return self.law_error(step, "non-finite command".into());
        }
        step.body_twist = [twist[0], twist[1], twist[2], twist[3]];
        step.command = command;
        if self.predictor.is_none() {
            step.error.copy_from_slice(out.error.as_slice());
            step.error_norm = out.error_norm;
        }
        step.condition_number = out.condition_number;
        step.lambda = out.lambda;
        if step.error_norm < self.config.convergence_threshold {
            step.status = ServoStatus::Converged;
            step.status_text = "converged".into();
        }
        step
    }

    /// The law on the frame's corners (with prediction: on the filtered
    /// corners predicted to the time the command acts). With prediction,
    /// `step`'s error and its norm are the measured ones (the frame's
    /// `s_d - s`, as without), its estimate the filtered one.
    fn law_output(
        &mut self,
        stamp: f64,
        det: &Detection,
        measured: &Measured,
        horizon: f64,
        step: &mut ServoStep,
    ) -> Result<ServoOutput, String> {
        let ideal = self.lens.undistort(&det.corners).map_err(|e| e.to_string())?;
        let mut current = normalize_corners(&self.lens.camera, &ideal);
        let mut current_depths = corner_depths(&current, &self.config.depth).map_err(|e| e.to_string())?;
        step.depths = current_depths;
        let weights = corner_weights(&det.confidence, self.config.min_corner_confidence);
        let (mut roll, mut pitch) = (measured.roll, measured.pitch);
        if let Some(p) = &mut self.predictor {
            let desired = &self.desired.normalized;
            let e = crate::ibvs::features::error_vector(&current, desired);
            for (i, w) in weights.iter().enumerate() {
                step.error[2 * i] = e[2 * i] * w;
                step.error[2 * i + 1] = e[2 * i + 1] * w;
            }
            step.error_norm = weighted_error_norm(&current, desired, &weights);
            let c_v_b4 = camera_twist_of_body(&self.config.law.camera_mount);
            // With the virtual camera the filter and the prediction work
            // on the level view (the tilt, which the commands' model does
            // not know, moves the real view by tens of pixels while the
            // drone brakes), and the law then runs on it without tilt. The
            // estimate's error is then the level view's.
            if self.config.law.reduction == crate::ibvs::Reduction::VirtualCamera {
                let mount = &self.config.law.camera_mount;
                (current, current_depths) = crate::ibvs::law::level_view(mount, &current, &current_depths, roll, pitch)
                    .map_err(|e| e.to_string())?;
                (roll, pitch) = (0.0, 0.0);
            }
            let shape_pinned = !matches!(det.source, CornerSource::Aligned { occluded: true, .. });
            let ((filtered, _), (predicted, predicted_depths)) = p.filter_and_predict(
                stamp,
                horizon,
                (&current, &current_depths),
                &weights,
                &c_v_b4,
                measured.velocity,
                shape_pinned,
            );
            step.estimated_error_norm = weighted_error_norm(&filtered, desired, &weights);
            current = predicted;
            current_depths = predicted_depths;
        }
        self.config
            .law
            .compute_weighted(
                &ServoInput {
                    current,
                    desired: self.desired.normalized,
                    current_depths,
                    desired_depths: self.desired.depths,
                    roll,
                    pitch,
                },
                &weights,
            )
            .map_err(|e| e.to_string())
    }

    /// Hover, keeping what the step knew (the corners) for the state.
    fn law_error(&self, mut step: ServoStep, why: String) -> ServoStep {
        step.status = ServoStatus::LawError;
        step.status_text = why;
        step.body_twist = [0.0; 4];
        step.command = [0.0; 4];
        step
    }
}

#[cfg(test)]
mod tests;
