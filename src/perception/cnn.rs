//! The CNN corner detector: OpenCV preprocessing, ONNX Runtime inference
//! (through `ort`, CPU, loaded at run time from the onnxruntime wheel), and
//! decoding with sanity checks.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use nalgebra::Point2;

use crate::ibvs::Corners;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;
use thiserror::Error;

use super::align::{AlignConfig, GrayPyramid, PrintAligner, TemplateError};
use super::complete::{complete_corner, rectangle_corners, CompletionConfig};
use super::decode::{check, SanityConfig};
use super::preprocess::{InputSpec, PreprocessError, Preprocessor, RawImage, StageTimes};
use super::refine::{refine_corners, GrayView, RefineConfig};
use super::{CornerDetector, CornerSource, DetectError, DetectTimes, Detection, Frame};
use crate::ibvs::PinholeCamera;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum CnnError {
    #[error("model file {0} not found")]
    MissingModel(PathBuf),
    #[error("cannot load ONNX Runtime: {0}")]
    Runtime(String),
    #[error("cannot load model {path}: {message}")]
    BadModel { path: PathBuf, message: String },
    #[error("model {path} has the wrong interface: {message}")]
    WrongInterface { path: PathBuf, message: String },
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
    #[error("inference failed: {0}")]
    Inference(String),
    #[error(transparent)]
    Template(#[from] TemplateError),
}

impl From<CnnError> for DetectError {
    fn from(e: CnnError) -> Self {
        match e {
            CnnError::Preprocess(p) => DetectError::BadImage(p.to_string()),
            other => DetectError::Backend(other.to_string()),
        }
    }
}

/// Where the shipped model lives, relative to the package root.
pub const DEFAULT_MODEL: &str = "models/corners.onnx";

/// The ONNX Runtime library of the `onnxruntime==1.31.1` wheel.
pub const ORT_LIBRARY_NAME: &str = "libonnxruntime.so.1.31.1";

/// Settings of the CNN detector.
#[derive(Debug, Clone, PartialEq)]
pub struct CnnConfig {
    pub model: PathBuf,
    /// ONNX Runtime intra-op threads (spinning is always off, so idle
    /// threads do not burn the CPU the rest of the node needs).
    pub intra_threads: usize,
    pub sanity: SanityConfig,
    /// Sub-pixel refinement of the corners on the full-resolution frame.
    pub refine: Option<RefineConfig>,
    /// Rebuilding a corner the image does not show from the other three
    /// (after refinement; see [`complete_corner`]).
    pub completion: Option<CompletionConfig>,
    /// Direct alignment of the print after the network
    /// ([`PrintAligner`]); when it fails, the edge refinement and the
    /// completion place the corners.
    pub align: Option<AlignConfig>,
    /// The print aligned against (`models/target_print.png` by default; a
    /// user's own printed target replaces it).
    pub template: PathBuf,
    /// When the network's corners are implausible or the print does not
    /// align from them, run it again on four windows of the frame
    /// (the search's windows, see [`CnnConfig::frame_steps`]; needs
    /// `align`), and with [`CnnConfig::zoom`] close up on small prints.
    pub second_look: bool,
    /// In the second look, run the network close up on a small print a
    /// look found but could not align: the first look's plausible
    /// quadrilateral, or a quadrant's (a window of the frame's shape four
    /// times the print's size around it; needs `second_look`). At 40-90 px
    /// wide on a 640x480 frame the network placed such prints' corners too
    /// far off for the alignment, closer up not. A zoom that aligns
    /// nothing is tried again at half its size on the same centre
    /// ([`tight_zoom`]: the first look's quadrilateral, which sizes the
    /// zoom, may be far too large). Up to 3 a search, each a
    /// network run and an alignment, and up to 3 alignments from its
    /// corners rebuilt (as the first look's) when it aligns poorly or not
    /// at all: a failing search then takes up to [`LONGEST_SEARCH_FRAMES`]
    /// frames instead of 9.
    pub zoom: bool,
    /// When the servo refuses the print aligned from the network's corners
    /// (its verification: the print does not match there, or its content
    /// sits off the corners), search the next frame of the same view as
    /// for a print that did not align (the rebuilt starts, the second
    /// look), away from the refused corners ([`CornerDetector::refused`];
    /// needs `second_look`). An alignment drawn a few pixels off by an
    /// occluder or a look-alike passes the aligner's own checks, and the
    /// network's corners bring it back there on every frame: without the
    /// search a still view is refused frame after frame. Once per view:
    /// a search whose answer is refused too is not run again until the
    /// view changes.
    pub refusal_search: bool,
    /// How much of the search for a print that the first look did not
    /// align (the rebuilt starts, the second look's windows, the edges)
    /// one frame may run; the rest continues on the next frames, which
    /// answer [`DetectError::Searching`] meanwhile (the drone hovers, so
    /// they show the same view). In steps: a run of the network counts 1
    /// and an alignment 1, so every frame's first look (the network, and
    /// the alignment from its corners unless the search already failed
    /// it on this view) counts 1 or [`FIRST_LOOK_STEPS`], a rebuilt start
    /// 1, a window (network and alignment) 2, the edges 1 with an
    /// alignment from their corners and 0 without. The search's steps run
    /// while they fit; on a frame after a searching one at least one
    /// always runs, so that a search ends and one on a view that keeps
    /// changing still tries its starts. The default, 2, is the first look
    /// alone on the search's first frame (and the edges, when they need
    /// no alignment) and one step on each frame after it; 1 does the
    /// same. At least 1. Done in one frame, a failing search took 15-60 ms
    /// before the zooms (`bench-perception --slowest`), more with them;
    /// `u32::MAX` runs it in one frame again.
    pub frame_steps: u32,
    /// Align the print from the last frame's aligned corners first, and
    /// run the network only when that fails (needs `align`): between two
    /// frames at 30 Hz the print moves a few pixels, well inside the
    /// alignment's reach, and the alignment's own checks and the servo's
    /// verification judge a tracked frame exactly as a detected one. The
    /// prior is dropped on any failure and by [`CornerDetector::forget`].
    pub track: bool,
    /// Run the network on CUDA (needs the `cuda` cargo feature and a GPU
    /// build of ONNX Runtime at `ORT_DYLIB_PATH`, e.g. from the
    /// onnxruntime-gpu wheel); loading fails rather than silently falling
    /// back to the CPU.
    pub cuda: bool,
}

impl Default for CnnConfig {
    /// The shipped model, one inference thread, default sanity checks, the
    /// shipped print aligned, edge refinement and completion as fallback.
    fn default() -> Self {
        Self {
            model: default_model_path(),
            intra_threads: 1,
            sanity: SanityConfig::default(),
            refine: Some(RefineConfig::default()),
            completion: Some(CompletionConfig::default()),
            align: Some(AlignConfig::default()),
            template: super::verify::default_template_path(),
            second_look: true,
            zoom: true,
            refusal_search: true,
            frame_steps: DEFAULT_FRAME_STEPS,
            track: true,
            cuda: false,
        }
    }
}

/// `models/corners.onnx` under the working directory, else under the
/// package folder this binary was built from.
pub fn default_model_path() -> PathBuf {
    let local = PathBuf::from(DEFAULT_MODEL);
    if local.exists() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join(DEFAULT_MODEL)
}

/// Finds libonnxruntime: `ORT_DYLIB_PATH`, then the project's `.venv`
/// (where `scripts/setup.sh` installs the wheel), then the loader's search path.
pub fn find_ort_library() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    if let Ok(entries) = std::fs::read_dir(root.join(".venv/lib")) {
        for e in entries.flatten() {
            let candidate = e.path().join("site-packages/onnxruntime/capi").join(ORT_LIBRARY_NAME);
            if candidate.exists() {
                return candidate;
            }
        }
    }
    PathBuf::from(ORT_LIBRARY_NAME)
}

/// The process-wide ONNX Runtime environment (the library can be loaded once).
fn environment() -> Result<&'static ort::environment::Environment, CnnError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        let lib = find_ort_library();
        let builder = ort::init_from(&lib)
            .map_err(|e| format!("{} ({e}); set ORT_DYLIB_PATH or run scripts/setup.sh", lib.display()))?;
        builder.with_name("deep_ibvs").build().map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|e| CnnError::Runtime(e.clone()))
}

#[cfg(feature = "cuda")]
fn with_cuda(builder: ort::session::builder::SessionBuilder) -> Result<ort::session::builder::SessionBuilder, String> {
    builder
        .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
        .map_err(|e| format!("CUDA execution provider: {e}"))
}

#[cfg(not(feature = "cuda"))]
fn with_cuda(_: ort::session::builder::SessionBuilder) -> Result<ort::session::builder::SessionBuilder, String> {
    Err("CUDA requested, but deep_ibvs was built without the `cuda` feature".into())
}

/// Time spent per stage of the last detection, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CnnTimes {
    pub preprocess: StageTimes,
    pub infer_ms: f64,
    pub decode_ms: f64,
    pub refine_ms: f64,
    pub align_ms: f64,
    /// Calls of the aligner on the frame (tracked, from the network's
    /// corners, the search's): what its `align_ms` is made of. One call
    /// may fit the print several times (a tracked print's retry, the blur
    /// passes).
    pub alignments: u32,
    /// The frame's print was tracked from the last frame's (no inference).
    pub tracked: bool,
}

/// The CNN detector.
pub struct CnnDetector {
    session: Session,
    spec: InputSpec,
    config: CnnConfig,
    pre: Preprocessor,
    gray: opencv::core::Mat,
    aligner: Option<PrintAligner>,
    /// The last frame's alignment, where tracking starts from.
    prior: Option<super::align::Alignment>,
    /// The alignment this frame's untracked detection returned, if one.
    fresh: Option<super::align::Alignment>,
    /// The search a frame left unfinished, continued on the next.
    search: Option<Search>,
    /// The aligned print the servo last refused ([`CnnConfig::refusal_search`]).
    refused: Option<RefusedView>,
    /// Whether this frame's answer ended a search after a refusal.
    answered_refusal_search: bool,
    /// Whether this frame's answer is the print aligned from the first
    /// look's corners (what a search after a refusal looks beyond).
    answered_first_look: bool,
    /// The frame the search's windows are cut from, in RGB (the
    /// preprocessor's own buffer holds the window's).
    search_rgb: opencv::core::Mat,
    /// The stamp of the frame `detect` was last given.
    stamp: f64,
    /// Stage times of the last call.
    pub times: CnnTimes,
    /// The architecture named in the model's metadata.
    pub arch: String,
}

fn meta_f32(meta: &ort::session::ModelMetadata<'_>, key: &str, default: f32) -> Result<f32, String> {
    match meta.custom(key) {
        None => Ok(default),
        Some(v) => v
            .parse::<f32>()
            .map_err(|_| format!("metadata {key} = '{v}' is not a number")),
    }
}

impl CnnDetector {
    /// Loads and checks the model: one float input of shape [1, 3, H, W]
    /// matching its metadata, outputs `corners` [1, 4, 2] and `confidence` [1, 4].
    pub fn load(config: CnnConfig) -> Result<Self, CnnError> {
        let path = config.model.clone();
        if !path.is_file() {
            return Err(CnnError::MissingModel(path));
        }
        let env = environment()?;
        let bad = |message: String| CnnError::BadModel {
            path: path.clone(),
            message,
        };
        let builder = Session::builder(env).map_err(|e| bad(e.to_string()))?;
        let builder = if config.cuda {
            with_cuda(builder).map_err(&bad)?
        } else {
            builder
        };
        let session = builder
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| bad(e.to_string()))?
            .with_intra_threads(config.intra_threads.max(1))
            .map_err(|e| bad(e.to_string()))?
            .with_intra_op_spinning(false)
            .map_err(|e| bad(e.to_string()))?
            .with_inter_op_spinning(false)
            .map_err(|e| bad(e.to_string()))?
            .commit_from_file(&path)
            .map_err(|e| bad(e.to_string()))?;
        let wrong = |message: String| CnnError::WrongInterface {
            path: path.clone(),
            message,
        };
        let meta = session.metadata().map_err(|e| bad(e.to_string()))?;
        let arch = meta.custom("deep_ibvs.arch").unwrap_or_else(|| "unknown".into());
        let mean = meta_f32(&meta, "deep_ibvs.mean", 0.5).map_err(&wrong)?;
        let std = meta_f32(&meta, "deep_ibvs.std", 0.25).map_err(&wrong)?;
        if !mean.is_finite() || !std.is_finite() || std <= 0.0 {
            return Err(wrong(format!(
                "metadata deep_ibvs.mean = {mean}, deep_ibvs.std = {std}: need finite values and std > 0"
            )));
        }
        let equalize = meta.custom("deep_ibvs.equalize").map_or(true, |v| v != "none");
        drop(meta);

        if session.inputs().len() != 1 {
            return Err(wrong(format!("expected 1 input, found {}", session.inputs().len())));
        }
        let input_shape: Vec<i64> = session.inputs()[0]
            .dtype()
            .tensor_shape()
            .map(|s| s.iter().copied().collect())
            .ok_or_else(|| wrong("the input is not a tensor".into()))?;
        let [n, c, h, w] = input_shape[..] else {
            return Err(wrong(format!("input shape {input_shape:?} is not [1, 3, H, W]")));
        };
        if !(n == 1 || n == -1) || c != 3 || h <= 0 || w <= 0 {
            return Err(wrong(format!("input shape {input_shape:?} is not [1, 3, H, W]")));
        }
        let names: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        for needed in ["corners", "confidence"] {
            if !names.contains(&needed) {
                return Err(wrong(format!("no output named '{needed}' (outputs: {names:?})")));
            }
        }
        let aligner = match &config.align {
            Some(a) => Some(PrintAligner::load(&config.template, *a)?),
            None => None,
        };
        let spec = InputSpec {
            width: w as u32,
            height: h as u32,
            mean,
            std,
            equalize,
        };
        let mut detector = Self {
            session,
            spec,
            config,
            pre: Preprocessor::new(),
            gray: opencv::core::Mat::default(),
            aligner,
            prior: None,
            fresh: None,
            search: None,
            refused: None,
            answered_refusal_search: false,
            answered_first_look: false,
            search_rgb: opencv::core::Mat::default(),
            stamp: 0.0,
            times: CnnTimes::default(),
            arch,
        };
        detector.warm_up().map_err(|e| match e {
            CnnError::Inference(message) => bad(format!("the model could not be run: {message}")),
            other => other,
        })?;
        Ok(detector)
    }

    /// One inference on a gray frame at load. ONNX Runtime's first run
    /// allocates and prepares its kernels (about ten times a later run's
    /// cost), and the first frame the node answers must not pay it: it is
    /// held to `~frame_timeout` like any other. It also proves at load that
    /// the model runs, not only that its interface reads right.
    fn warm_up(&mut self) -> Result<(), CnnError> {
        let (w, h) = (self.spec.width, self.spec.height);
        let gray = vec![128u8; w as usize * h as usize * 3];
        self.infer(&RawImage::rgb8(w, h, &gray))?;
        self.times = CnnTimes::default();
        Ok(())
    }

    /// Replaces the corner completion (new intrinsics from camera_info).
    pub fn set_completion(&mut self, completion: Option<CompletionConfig>) {
        self.config.completion = completion;
    }

    /// The model's input format.
    pub fn input_spec(&self) -> InputSpec {
        self.spec
    }

    /// Runs the model on a raw frame; corners are in the frame's pixels.
    /// No sanity checks (see [`CornerDetector::detect`]).
    pub fn infer(&mut self, raw: &RawImage<'_>) -> Result<Detection, CnnError> {
        // The preprocessor's buffer is handed to ONNX Runtime as a view: no
        // per-frame copy or allocation.
        let tensor = self.pre.run(raw, &self.spec)?;
        let t = Instant::now();
        let shape = [1usize, 3, self.spec.height as usize, self.spec.width as usize];
        let input = TensorRef::from_array_view((shape, tensor)).map_err(|e| CnnError::Inference(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => input])
            .map_err(|e| CnnError::Inference(e.to_string()))?;
        self.times.infer_ms = t.elapsed().as_secs_f64() * 1000.0;
        self.times.preprocess = self.pre.times;
        let t = Instant::now();
        let extract = |name: &str, len: usize| -> Result<Vec<f32>, CnnError> {
            let value = outputs
                .get(name)
                .ok_or_else(|| CnnError::Inference(format!("no output '{name}'")))?;
            let (_, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| CnnError::Inference(e.to_string()))?;
            if data.len() != len {
                return Err(CnnError::Inference(format!(
                    "output '{name}' has {} values, expected {len}",
                    data.len()
                )));
            }
            Ok(data.to_vec())
        };
        let corners = extract("corners", 8)?;
        let confidence = extract("confidence", 4)?;
        let (w, h) = (raw.width as f64, raw.height as f64);
        let det = Detection {
            corners: [0, 1, 2, 3].map(|i| Point2::new(corners[2 * i] as f64 * w, corners[2 * i + 1] as f64 * h)),
            confidence: [0, 1, 2, 3].map(|i| confidence[i] as f64),
            source: crate::perception::CornerSource::Detector,
        };
        self.times.decode_ms = t.elapsed().as_secs_f64() * 1000.0;
        Ok(det)
    }

    /// The full-resolution frame of the last inference in gray.
    fn update_gray(&mut self) -> Result<(), CnnError> {
        let cv = |e: opencv::Error| CnnError::Preprocess(PreprocessError::from(e));
        opencv::imgproc::cvt_color(self.pre.rgb(), &mut self.gray, opencv::imgproc::COLOR_RGB2GRAY, 0).map_err(cv)
    }

    fn gray_view(&self) -> Result<GrayView<'_>, CnnError> {
        gray_view_of(&self.gray)
    }

    /// Refines corners on the full-resolution frame of the last inference;
    /// returns the detection with a corner the image does not show rebuilt
    /// from the other three, if one was (see [`complete_corner`]).
    fn refine(&mut self, det: &mut Detection) -> Result<Option<Detection>, CnnError> {
        let Some(cfg) = self.config.refine else { return Ok(None) };
        let t = Instant::now();
        let view = self.gray_view()?;
        det.corners = refine_corners(&view, &det.corners, &cfg).corners;
        if det.source == CornerSource::Detector {
            det.source = CornerSource::Edges;
        }
        let completed = self.config.completion.as_ref().and_then(|completion| {
            let out = complete_corner(&view, &det.corners, &cfg, completion);
            out.rebuilt.map(|_| Detection {
                corners: out.corners,
                confidence: det.confidence,
                source: det.source,
            })
        });
        self.times.refine_ms = t.elapsed().as_secs_f64() * 1000.0;
        Ok(completed)
    }

    /// The print tracked from the last frame's aligned corners, else
    /// inference, alignment (else the search: refinement and completion
    /// among its steps) and the sanity checks. While a search is
    /// unfinished the answer is [`DetectError::Searching`].
    pub fn detect_raw(&mut self, raw: &RawImage<'_>) -> Result<Detection, DetectError> {
        self.times = CnnTimes::default();
        self.answered_refusal_search = false;
        self.answered_first_look = false;
        if let Some(prior) = self.prior.take().filter(|_| self.config.track) {
            if let Some(a) = self.track(raw, &prior)? {
                self.prior = Some(a);
                return Ok(aligned_detection(&a));
            }
        }
        self.fresh = None;
        let pending = self.search.take().filter(|s| s.size == (raw.width, raw.height));
        let result = self.detect_untracked(raw, pending);
        self.prior = match &result {
            Ok(det) if matches!(det.source, CornerSource::Aligned { .. }) => {
                self.fresh.filter(|a| a.corners == det.corners)
            }
            _ => None,
        };
        result
    }

    /// The answer for a still view, from scratch: the frame looked at as
    /// often as the search takes (as a hovering drone sees it), at most
    /// [`super::MAX_STILL_FRAMES`] times. For single images (`detect`, `teach`,
    /// the evaluations); a stream calls [`CnnDetector::detect_raw`] once a
    /// frame.
    pub fn detect_still(&mut self, raw: &RawImage<'_>) -> Result<Detection, DetectError> {
        self.start_over();
        super::until_the_search_ends(|| self.detect_raw(raw))
    }

    /// Drops everything carried from one frame to the next: the tracked
    /// print, an unfinished search and the print the servo refused.
    pub fn start_over(&mut self) {
        self.prior = None;
        self.fresh = None;
        self.search = None;
        self.refused = None;
        self.answered_refusal_search = false;
        self.answered_first_look = false;
    }

    /// The servo refused `det`, this detector's last answer: the tracked
    /// print is dropped ([`CornerDetector::forget`]) and, for an aligned
    /// print, remembered, so that the next frame whose first look aligns
    /// it there again searches for another ([`CnnConfig::refusal_search`]).
    /// Whether that search is still to run: only a print aligned from the
    /// first look's corners starts one (a search's answer or the edges'
    /// have been past the first look already); once it has run for this
    /// view (its answer is refused too, or it found none), the refused
    /// print is remembered as searched, and the view is not searched again
    /// while the first look aligns there.
    pub fn refused(&mut self, det: &Detection) -> bool {
        self.prior = None;
        let from_search = std::mem::take(&mut self.answered_refusal_search);
        let from_first_look = std::mem::take(&mut self.answered_first_look);
        let before = self.refused.take();
        if !self.config.refusal_search || !self.looks_again() || !matches!(det.source, CornerSource::Aligned { .. }) {
            return false;
        }
        let stamp = self.stamp;
        let view = match before {
            // The search's answer, refused too: the view stays searched,
            // remembered by the first look's print.
            Some(r) if from_search => RefusedView { stamp, ..r },
            // The first look's print again, after the search: followed as
            // the view drifts.
            Some(r) if from_first_look && r.searched && same_quadrilateral(&r.corners, &det.corners) => RefusedView {
                corners: det.corners,
                searched: true,
                stamp,
            },
            _ if from_first_look => RefusedView {
                corners: det.corners,
                searched: false,
                stamp,
            },
            // Neither: nothing new to look beyond.
            other => {
                self.refused = other;
                return false;
            }
        };
        let to_search = !view.searched;
        self.refused = Some(view);
        to_search
    }

    /// Whether the last frame left a search unfinished.
    pub fn searching(&self) -> bool {
        self.search.is_some()
    }

    /// The print aligned from `prior` on this frame, if it aligns and the
    /// result is plausible.
    fn track(
        &mut self,
        raw: &RawImage<'_>,
        last: &super::align::Alignment,
    ) -> Result<Option<super::align::Alignment>, DetectError> {
        let prior = &last.corners;
        let Some(aligner) = &self.aligner else { return Ok(None) };
        let t = Instant::now();
        let window = tracking_window(prior, raw.width, raw.height);
        match window {
            Some(w) => Preprocessor::to_gray_window(raw, w, &mut self.gray),
            None => Preprocessor::to_gray(raw, &mut self.gray),
        }
        .map_err(CnnError::Preprocess)?;
        self.times.preprocess.convert_ms = t.elapsed().as_secs_f64() * 1000.0;
        let t = Instant::now();
        let view = gray_view_of(&self.gray)?;
        let origin = window.map_or((0, 0), |(x, y, _, _)| (x as usize, y as usize));
        let pyramid = GrayPyramid::window(view, origin, PYRAMID_LEVELS).ok_or(CnnError::Preprocess(
            PreprocessError::OpenCv(format!("tracking window at {origin:?} is off the pyramid's grid")),
        ))?;
        self.times.alignments += 1;
        let mut result = aligner.track(&pyramid, last);
        // When only the occluded score accepts the print (a plain occluder
        // over much of it), the print's shape is kept from the last frame,
        // only its move, turn and scale fitted, if that aligns: with half of the print hidden its perspective is
        // barely pinned (1.5-3 px off in the occlusion world), while at 30
        // Hz the shape changes by a fraction of a pixel. (Kept whenever a
        // sixth of the print was hidden, it lost the perspective change of
        // the approach: 3.4 px at t = 3 s; tried also when the full
        // alignment failed, it scaled a print in the background bag 7 %
        // too large, 4.6 px off, and passed.)
        if matches!(&result, Ok(a) if a.occluded) {
            self.times.alignments += 1;
            if let Ok(mut kept) = aligner.align_keeping_shape(&pyramid, prior) {
                // Its shape is the last frame's, not measured: the servo
                // takes only its move, turn and scale.
                kept.occluded = true;
                result = Ok(kept);
            }
        }
        self.times.align_ms = t.elapsed().as_secs_f64() * 1000.0;
        let tracked = result.ok().filter(|a| {
            check(&aligned_detection(a), raw.width, raw.height, &self.config.sanity).is_ok()
                && keeps_its_shape(prior, &a.corners)
        });
        self.times.tracked = tracked.is_some();
        Ok(tracked)
    }

    /// The first look (inference and the alignment from the network's
    /// corners); when that does not give a plausible print, the search
    /// (the rebuilt starts, the second look, the edges), as far as this
    /// frame's share of it goes ([`CnnConfig::frame_steps`]). Every frame
    /// looks first, so that a print coming back into view is found at
    /// once; the search a frame left (`pending`) goes on only when this
    /// frame's first look fails as that frame's did, from the same
    /// corners ([`Search::same_view`]): the view has not changed (on a
    /// still view the look is the same, so the search ends as it would in
    /// one frame), else a new search starts from this frame. When the
    /// network's corners are where the search's first look failed to
    /// align from, that alignment is not run again: on a drifting view
    /// (within [`SAME_VIEW_PX`]) the print is then found by the search's
    /// own steps, measured on the frame it answers.
    fn detect_untracked(&mut self, raw: &RawImage<'_>, pending: Option<Search>) -> Result<Detection, DetectError> {
        // A failed tracking attempt's time stays in `align_ms`.
        let det = self.infer(raw)?;
        // The last frame searched too: this frame runs a step at least,
        // of that search or of a new one (a view that keeps changing
        // starts a new search every frame).
        let searched_last_frame = pending.is_some();
        if self.aligner.is_some() || self.config.refine.is_some() {
            self.update_gray()?;
        }
        // Only a plausible coarse detection is worth refining; an
        // implausible one may be the network drawn to something else, so
        // it looks again before the frame is given up.
        if let Err(e) = check(&det, raw.width, raw.height, &self.config.sanity) {
            if !self.looks_again() {
                return Err(e);
            }
            // No zoom on corners the checks refused: on frames without the
            // print that is the usual look, and they show no small print.
            let phase = Phase::windows(None, raw.width, raw.height);
            let search = self.new_search(raw, det, phase, None, Some(e));
            return self.run_search(raw, search.or_continue(pending), 1, searched_last_frame);
        }
        // A search going on from this very view (the network's corners
        // where they were, and the alignment from them failed there): the
        // alignment from them is not run again. On a still view it fails
        // exactly as it did (the search ends as it would in one frame),
        // and it was the half of such a frame's time (`bench-perception
        // --slowest`); a print that moved into view moves the corners.
        // The frame counts the network alone of its share.
        // A search after a refusal is continued the same way: the aligned
        // print there is the one refused.
        let refused = self.refused.take();
        let pending = match pending {
            Some(mut search)
                if search.same_view(FirstFailure::NotAligned, &det)
                    || search.same_view(FirstFailure::ServoRefused, &det) =>
            {
                if search.first_failure == FirstFailure::ServoRefused {
                    let stamp = self.stamp;
                    self.refused = refused.map(|r| RefusedView { stamp, ..r });
                }
                search.frames += 1;
                return self.run_search(raw, search, 1, true);
            }
            other => other,
        };
        let t = Instant::now();
        self.times.alignments += u32::from(self.aligner.is_some());
        let first = match &self.aligner {
            None => None,
            Some(aligner) => {
                let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
                Some(match aligner.align(&pyramid, &det.corners) {
                    Ok(a) => Ok(a),
                    // One corner far off (hidden, washed out, drawn to
                    // clutter) can put the start outside the alignment's
                    // reach: the search starts again from corners rebuilt
                    // from the other three (a search going on from this
                    // view has its own and did not get here).
                    Err(e) => Err((
                        e,
                        rebuilt_starts(aligner, &pyramid, &det.corners, self.config.completion.as_ref()),
                    )),
                })
            }
        };
        self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
        let (phase, align_error) = match first {
            None => return self.finish_with_edges(raw, det, None),
            Some(Ok(a)) => {
                let t = Instant::now();
                let checked = check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity);
                self.times.decode_ms += t.elapsed().as_secs_f64() * 1000.0;
                if checked.is_ok() {
                    // The print the servo refused, aligned there again: a
                    // search for another, once per view (then the answer
                    // as it is, which the servo refuses again).
                    match refused {
                        Some(r) if same_quadrilateral(&r.corners, &a.corners) => {
                            self.refused = Some(RefusedView { stamp: self.stamp, ..r });
                            match pending {
                                // The search after the refusal, going on
                                // though the network's corners moved more
                                // than its first frame's allow (they can
                                // jitter while the alignment lands where
                                // it did): not started again every frame.
                                Some(mut search)
                                    if search.first_failure == FirstFailure::ServoRefused
                                        && search.avoid.is_some_and(|c| same_quadrilateral(&c, &r.corners)) =>
                                {
                                    search.frames += 1;
                                    return self.run_search(raw, search, FIRST_LOOK_STEPS, true);
                                }
                                _ if !r.searched => {
                                    let starts = self.rebuilt_starts_of(&det.corners)?;
                                    let phase = Phase::Rebuilt {
                                        starts,
                                        next: 0,
                                        best: None,
                                    };
                                    let mut search = self.new_search(raw, det, phase, None, None);
                                    search.first_failure = FirstFailure::ServoRefused;
                                    search.avoid = Some(r.corners);
                                    return self.run_search(raw, search, FIRST_LOOK_STEPS, searched_last_frame);
                                }
                                _ => {}
                            }
                        }
                        _ => {}
                    }
                    self.answered_first_look = true;
                    return Ok(self.fresh_detection(a));
                }
                (Phase::Edges, None)
            }
            Some(Err((e, starts))) => (
                Phase::Rebuilt {
                    starts,
                    next: 0,
                    best: None,
                },
                Some(e),
            ),
        };
        let search = self.new_search(raw, det, phase, align_error, None);
        self.run_search(raw, search.or_continue(pending), FIRST_LOOK_STEPS, searched_last_frame)
    }

    fn new_search(
        &self,
        raw: &RawImage<'_>,
        det: Detection,
        phase: Phase,
        align_error: Option<super::align::AlignError>,
        implausible: Option<DetectError>,
    ) -> Search {
        Search {
            first_failure: match (&implausible, &align_error) {
                (Some(_), _) => FirstFailure::Implausible,
                (None, Some(_)) => FirstFailure::NotAligned,
                (None, None) => FirstFailure::Refused,
            },
            det,
            align_error,
            implausible,
            phase,
            size: (raw.width, raw.height),
            stamp: self.stamp,
            best_frame: None,
            frames: 1,
            avoid: None,
        }
    }

    /// Whether the second look runs.
    fn looks_again(&self) -> bool {
        self.aligner.is_some() && self.config.second_look
    }

    /// Runs the search's steps while this frame's share lasts (`spent`:
    /// the steps the frame already used; at least one step runs on a
    /// frame after a searching one, `after_searching`: that covers every
    /// frame of a search after its first), then its answer, or
    /// [`DetectError::Searching`] with the search kept for the next frame.
    fn run_search(
        &mut self,
        raw: &RawImage<'_>,
        mut search: Search,
        mut spent: u32,
        after_searching: bool,
    ) -> Result<Detection, DetectError> {
        search.stamp = self.stamp;
        let mut rgb_ready = false;
        let mut ran = 0;
        loop {
            if let Some(answer) = self.settle(raw, &mut search) {
                return self.search_ended(&search, answer);
            }
            let cost = search.step_cost();
            let must_step = ran == 0 && after_searching;
            if !must_step && spent.saturating_add(cost) > self.config.frame_steps {
                break;
            }
            if matches!(search.phase, Phase::Windows { .. }) && !rgb_ready {
                // The windows are cut from the frame in RGB; the first
                // window's inference overwrites the preprocessor's copy.
                use opencv::prelude::*;
                let t = Instant::now();
                self.pre
                    .rgb()
                    .copy_to(&mut self.search_rgb)
                    .map_err(|e| CnnError::Preprocess(PreprocessError::from(e)))?;
                self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
                rgb_ready = true;
            }
            if let Some(answer) = self.search_step(raw, &mut search)? {
                return self.search_ended(&search, answer);
            }
            spent = spent.saturating_add(cost);
            ran += 1;
        }
        let reason = format!(
            "the first look found no print it could align; next: {}, on frame {} of the search",
            search.phase.describe(),
            search.frames + 1
        );
        self.search = Some(search);
        Err(DetectError::Searching(reason))
    }

    /// `answer`, the end of `search`: a search after a refusal has run on
    /// its view (it is not run again there, [`CnnDetector::refused`]).
    fn search_ended(
        &mut self,
        search: &Search,
        answer: Result<Detection, DetectError>,
    ) -> Result<Detection, DetectError> {
        if search.first_failure == FirstFailure::ServoRefused {
            if let Some(r) = &mut self.refused {
                r.searched = true;
            }
            self.answered_refusal_search = answer.is_ok();
        }
        answer
    }

    /// Rebuilt starts ([`rebuilt_starts`]) of `corners` on this frame.
    fn rebuilt_starts_of(&mut self, corners: &Corners) -> Result<Vec<Corners>, CnnError> {
        let Some(aligner) = &self.aligner else {
            return Ok(Vec::new());
        };
        let t = Instant::now();
        let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
        let starts = rebuilt_starts(aligner, &pyramid, corners, self.config.completion.as_ref());
        self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
        Ok(starts)
    }

    /// Ends a phase whose steps have all run: the answer, or the next
    /// phase. `None` while the phase has steps left.
    fn settle(&mut self, raw: &RawImage<'_>, search: &mut Search) -> Option<Result<Detection, DetectError>> {
        loop {
            match &mut search.phase {
                Phase::Rebuilt { starts, next, best } if *next >= starts.len() => {
                    let avoid = search.avoid;
                    match best.take().map(|a| self.on_this_frame(a, search.best_frame)) {
                        Some(Err(e)) => return Some(Err(e.into())),
                        Some(Ok(Some(a)))
                            if may_answer_refusal(avoid, &a)
                                && check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity)
                                    .is_ok() =>
                        {
                            return Some(Ok(self.fresh_detection(a)));
                        }
                        // An aligned print the checks refuse: the edges, from
                        // the network's corners as they are (after a
                        // refusal, the second look).
                        Some(Ok(Some(_))) if search.first_failure != FirstFailure::ServoRefused => {
                            search.align_error = None;
                            search.phase = Phase::Edges;
                        }
                        // It does not align on this frame: as if no start had.
                        Some(Ok(_)) | None if self.looks_again() => {
                            let zoom_on = self.config.zoom.then_some(&search.det.corners);
                            search.phase = Phase::windows(zoom_on, raw.width, raw.height)
                        }
                        Some(Ok(_)) | None => search.phase = Phase::Edges,
                    }
                }
                Phase::Windows { looks, next, best } if *next >= looks.len() => {
                    let avoid = search.avoid;
                    match best.take().map(|a| self.on_this_frame(a, search.best_frame)) {
                        Some(Err(e)) => return Some(Err(e.into())),
                        Some(Ok(Some(a)))
                            if may_answer_refusal(avoid, &a)
                                && check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity)
                                    .is_ok() =>
                        {
                            return Some(Ok(self.fresh_detection(a)));
                        }
                        _ => {}
                    }
                    if let Some(e) = search.implausible.take() {
                        return Some(Err(e));
                    }
                    // The edges would start from the network's corners,
                    // which put the refused print where it was.
                    if search.first_failure == FirstFailure::ServoRefused {
                        return Some(Err(DetectError::TargetLost(
                            "the servo refused the print aligned from the network's corners, and the search found no other"
                                .into(),
                        )));
                    }
                    search.phase = Phase::Edges;
                }
                _ => return None,
            }
        }
    }

    /// One step of the search on this frame; the answer if it ends the
    /// search.
    fn search_step(
        &mut self,
        raw: &RawImage<'_>,
        search: &mut Search,
    ) -> Result<Option<Result<Detection, DetectError>>, DetectError> {
        let avoid = search.avoid;
        let kept = |a: &super::align::Alignment| may_answer_refusal(avoid, a);
        match &mut search.phase {
            Phase::Rebuilt { starts, next, best } => {
                let Some(&start) = starts.get(*next) else {
                    return Ok(None);
                };
                *next += 1;
                let aligned = self.align_start(&start)?;
                if aligned.filter(kept).is_some_and(|a| keep_best(best, a)) {
                    search.best_frame = Some(self.fingerprint()?);
                }
                Ok(None)
            }
            Phase::Windows { looks, next, best } => {
                let Some(&step) = looks.get(*next) else { return Ok(None) };
                *next += 1;
                let aligned = match step {
                    Look::Window(window) => {
                        let look = self.window_look(raw, window)?;
                        match (look.aligned, look.plausible, window) {
                            // A zoom's print aligned, but poorly: perhaps a
                            // corner held off by a print-coloured
                            // background; its rebuilt starts may do better
                            // (the search keeps the best score).
                            (Some(a), _, Window::Zoom { .. }) if a.score < WEAK_ZOOM_SCORE => {
                                self.push_rebuilt_starts(looks, &a.corners)?;
                                Some(a)
                            }
                            (Some(a), _, _) => Some(a),
                            // The network put a small print here that did
                            // not align: closer up it is larger and its
                            // corners better placed.
                            (None, Some(corners), Window::Quadrant(_)) if self.config.zoom => {
                                push_zoom(looks, &corners, raw.width, raw.height);
                                None
                            }
                            // Close up, a corner that is hidden, washed out
                            // or drawn to clutter is what keeps the print
                            // from aligning: the zoom's corners rebuilt, as
                            // the first look's are; and the zoom again at
                            // half its size ([`tight_zoom`]).
                            (None, plausible, Window::Zoom { .. }) => {
                                if let Some(corners) = plausible {
                                    self.push_rebuilt_starts(looks, &corners)?;
                                }
                                push_tight_zoom(looks, window, raw.width, raw.height);
                                None
                            }
                            (None, _, _) => None,
                        }
                    }
                    // Checked as a window's alignment is, before it competes.
                    Look::Start(start) => self
                        .align_start(&start)?
                        .filter(|a| check(&aligned_detection(a), raw.width, raw.height, &self.config.sanity).is_ok()),
                };
                debug_assert!(looks.len() <= SEARCH_WINDOWS + MAX_ZOOMS * (1 + MAX_REBUILT_STARTS));
                if aligned.filter(kept).is_some_and(|a| keep_best(best, a)) {
                    search.best_frame = Some(self.fingerprint()?);
                }
                Ok(None)
            }
            Phase::Edges => {
                let mut det = search.det;
                if let Some(e) = search.align_error {
                    det.source = CornerSource::EdgesAfterAlignFailed(e);
                }
                Ok(Some(self.finish_with_edges(raw, det, search.align_error)))
            }
        }
    }

    /// Adds the rebuilt starts of `corners` ([`rebuilt_starts`]) to the
    /// second look's `looks`.
    fn push_rebuilt_starts(&mut self, looks: &mut Vec<Look>, corners: &Corners) -> Result<(), CnnError> {
        let starts = self.rebuilt_starts_of(corners)?;
        looks.extend(starts.into_iter().map(Look::Start));
        Ok(())
    }

    /// The print aligned on the whole frame from one of the search's
    /// starts (a rebuilt one), if it aligns.
    fn align_start(&mut self, start: &Corners) -> Result<Option<super::align::Alignment>, CnnError> {
        let Some(aligner) = &self.aligner else { return Ok(None) };
        let t = Instant::now();
        let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
        let aligned = aligner.align_in_search(&pyramid, start).ok();
        self.times.alignments += 1;
        self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
        Ok(aligned)
    }

    /// Refinement and completion from the network's corners and the
    /// sanity checks; when the alignment from the network's corners
    /// failed (`align_error`), one more start from the edges' corners,
    /// which may have brought them within its reach.
    fn finish_with_edges(
        &mut self,
        raw: &RawImage<'_>,
        mut det: Detection,
        align_error: Option<super::align::AlignError>,
    ) -> Result<Detection, DetectError> {
        let completed = self.refine(&mut det)?;
        let t = Instant::now();
        // A completion that the sanity checks reject falls back to the
        // corners as refined.
        if let Some(r) = completed.filter(|r| check(r, raw.width, raw.height, &self.config.sanity).is_ok()) {
            det = r;
        }
        check(&det, raw.width, raw.height, &self.config.sanity)?;
        self.times.decode_ms += t.elapsed().as_secs_f64() * 1000.0;
        if let (Some(aligner), Some(_)) = (&self.aligner, align_error) {
            let t = Instant::now();
            let view = self.gray_view()?;
            let result = aligner.align_in_search(&GrayPyramid::new(view, PYRAMID_LEVELS), &det.corners);
            self.times.alignments += 1;
            self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
            if let Ok(a) = result {
                if check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity).is_ok() {
                    return Ok(self.fresh_detection(a));
                }
            }
        }
        Ok(det)
    }

    /// A fingerprint of this frame's gray image: a search's best alignment
    /// found on an earlier frame stands as it is only on the same image.
    fn fingerprint(&self) -> Result<u64, CnnError> {
        use opencv::prelude::*;
        let data = self
            .gray
            .data_bytes()
            .map_err(|e| CnnError::Preprocess(PreprocessError::from(e)))?;
        const MIX: u64 = 0x517c_c1b7_2722_0a95;
        let mut h = data.len() as u64;
        let mut words = data.chunks_exact(8);
        for w in &mut words {
            let word = u64::from_le_bytes([w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]]);
            h = (h.rotate_left(5) ^ word).wrapping_mul(MIX);
        }
        for &b in words.remainder() {
            h = (h.rotate_left(5) ^ u64::from(b)).wrapping_mul(MIX);
        }
        Ok(h)
    }

    /// `a`, the search's best alignment, on this frame: as it is when it
    /// was found on this very image (`found_on`, a still view: the search
    /// then ends exactly as in one frame), else aligned again here from
    /// its corners, so that the answer is measured on the frame it is
    /// flown on, not a few frames before; `None` when it does not align
    /// here.
    fn on_this_frame(
        &mut self,
        a: super::align::Alignment,
        found_on: Option<u64>,
    ) -> Result<Option<super::align::Alignment>, CnnError> {
        if found_on == Some(self.fingerprint()?) {
            return Ok(Some(a));
        }
        let Some(aligner) = &self.aligner else { return Ok(None) };
        let t = Instant::now();
        let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
        let again = aligner.align(&pyramid, &a.corners).ok();
        self.times.alignments += 1;
        self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
        Ok(again)
    }

    /// The detection of an alignment found without tracking, kept as
    /// where the next frame's tracking starts.
    fn fresh_detection(&mut self, a: super::align::Alignment) -> Detection {
        self.fresh = Some(a);
        aligned_detection(&a)
    }

    /// The second look at `window`: the network once more on a window of
    /// the frame (see [`Window`]), and the print aligned on the whole
    /// frame from its corners if they are plausible. Among look-alike
    /// patches, in a dark room or under a hotspot the network's look at
    /// the whole frame can pick the wrong thing or place a small print's
    /// corners a third of its height off, and a window shows the print
    /// larger and with fewer distractions. Only an alignment of the print
    /// on the whole frame counts (the search keeps the best, by its
    /// score); the servo verifies it as any other. `search_rgb` holds the
    /// frame.
    fn window_look(&mut self, raw: &RawImage<'_>, window: Window) -> Result<WindowLook, CnnError> {
        let t = Instant::now();
        let first = self.times;
        let (w, h) = (raw.width as usize, raw.height as usize);
        let Some((x0, y0, cw, ch)) = window.rect(w, h) else {
            return Ok(WindowLook::default());
        };
        let crop = {
            use opencv::prelude::*;
            let rgb = self
                .search_rgb
                .data_bytes()
                .map_err(|e| CnnError::Preprocess(PreprocessError::from(e)))?;
            if rgb.len() != w * h * 3 {
                return Ok(WindowLook::default());
            }
            let mut crop = vec![0u8; cw * ch * 3];
            for (row, out) in crop.chunks_exact_mut(cw * 3).enumerate() {
                let start = ((y0 + row) * w + x0) * 3;
                out.copy_from_slice(&rgb[start..start + cw * 3]);
            }
            crop
        };
        let det = self.infer(&RawImage::rgb8(cw as u32, ch as u32, &crop))?;
        let mut look = WindowLook::default();
        let mut aligned = 0;
        if check(&det, cw as u32, ch as u32, &self.config.sanity).is_ok() {
            let start = det.corners.map(|p| p + nalgebra::Vector2::new(x0 as f64, y0 as f64));
            look.plausible = Some(start);
            if let Some(aligner) = &self.aligner {
                let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
                aligned = 1;
                if let Ok(a) = aligner.align_in_search(&pyramid, &start) {
                    if check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity).is_ok() {
                        look.aligned = Some(a);
                    }
                }
            }
        }
        // The frame's stage times stay those of its first look; the
        // window's inference and alignment count as alignment time.
        self.times = CnnTimes {
            align_ms: first.align_ms + t.elapsed().as_secs_f64() * 1000.0,
            alignments: first.alignments + aligned,
            ..first
        };
        Ok(look)
    }
}

/// The network's quadrilateral with one corner rebuilt from the other
/// three, for each corner and each way the rectangle allows: the
/// [`MAX_REBUILT_STARTS`] the print correlates with best where they put
/// it (a ranking that costs one sampling each, no iteration).
fn rebuilt_starts(
    aligner: &PrintAligner,
    pyramid: &GrayPyramid<'_>,
    corners: &Corners,
    completion: Option<&CompletionConfig>,
) -> Vec<Corners> {
    let Some(completion) = completion else {
        return Vec::new();
    };
    let mut starts: Vec<(f64, Corners)> = Vec::new();
    for i in 0..4 {
        for candidate in rectangle_corners(&completion.camera, corners, i, completion.target_aspect) {
            let mut start = *corners;
            start[i] = candidate;
            let score = aligner.start_score(pyramid, &start);
            if score.is_finite() {
                starts.push((score, start));
            }
        }
    }
    starts.sort_by(|a, b| b.0.total_cmp(&a.0));
    starts.into_iter().take(MAX_REBUILT_STARTS).map(|(_, s)| s).collect()
}

/// Keeps `a` as the search phase's `best` if it scores higher; whether it
/// did.
fn keep_best(best: &mut Option<super::align::Alignment>, a: super::align::Alignment) -> bool {
    let better = best.map_or(true, |b| a.score > b.score);
    if better {
        *best = Some(a);
    }
    better
}

/// A look for the print that its first frame did not finish
/// ([`CnnConfig::frame_steps`]): what is left to try, continued on the
/// next frames while their first look fails the same way. On a still view
/// it ends exactly as it would in one frame, up to
/// [`LONGEST_SEARCH_FRAMES`] frames later.
struct Search {
    /// The first look's detection: the network's corners, where the
    /// edges start from.
    det: Detection,
    /// Why the alignment from the network's corners failed: the edges'
    /// corners then carry it, and get one more start.
    align_error: Option<super::align::AlignError>,
    /// Why the network's corners were implausible: the answer when the
    /// windows find nothing.
    implausible: Option<DetectError>,
    phase: Phase,
    /// How the first look failed: the network's corners implausible, the
    /// alignment from them failing, or the aligned print refused by the
    /// checks.
    first_failure: FirstFailure,
    /// The frame's size: a frame of another size starts afresh.
    size: (u32, u32),
    /// The stamp of the last frame it ran on: a frame more than
    /// [`MAX_SEARCH_AGE_S`] after it (a dead topic) or before it drops
    /// the search.
    stamp: f64,
    /// The fingerprint of the frame the current phase's best alignment
    /// was found on ([`CnnDetector::on_this_frame`]).
    best_frame: Option<u64>,
    /// Frames it has run on.
    frames: u32,
    /// The print the servo refused, which a search after the refusal
    /// does not answer with again.
    avoid: Option<Corners>,
}

/// An aligned print the servo refused ([`CnnDetector::refused`]).
#[derive(Debug, Clone, Copy)]
struct RefusedView {
    corners: Corners,
    /// Whether the search after the refusal has run on this view.
    searched: bool,
    /// The stamp of the last frame that saw it: forgotten as a search is,
    /// on a frame more than [`MAX_SEARCH_AGE_S`] after it or before it.
    stamp: f64,
}

/// Whether two quadrilaterals are in the same place, as far as a still
/// view's drift goes: every corner within [`SAME_VIEW_PX`] of the other's
/// on each axis, and NaN where NaN was (a network answering NaN is the
/// same view as far as it can tell). The network's corners of a search's
/// first look, and the print the servo refused.
fn same_quadrilateral(a: &Corners, b: &Corners) -> bool {
    let near = |u: f64, v: f64| (u - v).abs() <= SAME_VIEW_PX || (u.is_nan() && v.is_nan());
    (0..4).all(|i| near(a[i].x, b[i].x) && near(a[i].y, b[i].y))
}

/// Whether `a` may be a search's answer, given the print the servo
/// refused on its view (`refused`, the search's [`Search::avoid`]; `None`:
/// any). Not that print again, and aligned at a ZNCC of at least
/// [`REFUSED_VIEW_MIN_SCORE`]: on a view whose first alignment was wrong
/// and passed the aligner (an occluder, a dark room), the search's many
/// starts give a poor fit more chances to pass the servo's checks too.
fn may_answer_refusal(refused: Option<Corners>, a: &super::align::Alignment) -> bool {
    refused.map_or(true, |c| {
        !same_quadrilateral(&c, &a.corners) && a.score >= REFUSED_VIEW_MIN_SCORE
    })
}

/// The alignment score a search after a refusal asks of its answer (the
/// aligner's own bar is 0.5). Measured with the search and no bar: of the
/// 10 frames it newly verified (the held-out renders, 300 per world at
/// seeds 910-915, and `eval-scenes` at seeds 7000 and 7100), the two
/// answers with a corner over 10 px off had scores of 0.590 and 0.592,
/// the eight within 6 px 0.668-0.976.
const REFUSED_VIEW_MIN_SCORE: f64 = 0.7;

/// How a first look failed ([`Search::same_view`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FirstFailure {
    Implausible,
    NotAligned,
    /// The aligned print the sanity checks refused.
    Refused,
    /// The aligned print the servo refused on the last frame, aligned
    /// there again ([`CnnConfig::refusal_search`]).
    ServoRefused,
}

/// Where a search stands.
enum Phase {
    /// Alignments from the rebuilt starts; the best, by its score, is the
    /// answer if the checks pass it.
    Rebuilt {
        starts: Vec<Corners>,
        next: usize,
        best: Option<super::align::Alignment>,
    },
    /// The second look's windows; the best alignment, by its score. A
    /// quadrant whose network found a small print that did not align
    /// adds a zoom on it ([`push_zoom`]), a zoom whose print did not
    /// align its rebuilt starts.
    Windows {
        looks: Vec<Look>,
        next: usize,
        best: Option<super::align::Alignment>,
    },
    /// The edge refinement and completion, the last step.
    Edges,
}

impl Search {
    /// Whether a first look that failed as `failure` with the network's
    /// corners of `det` saw the view this search started from: the same
    /// way of failing, and the corners within [`SAME_VIEW_PX`] of where
    /// they were.
    fn same_view(&self, failure: FirstFailure, det: &Detection) -> bool {
        self.first_failure == failure && same_quadrilateral(&det.corners, &self.det.corners)
    }

    /// The share of a frame its next step takes ([`CnnConfig::frame_steps`]):
    /// a rebuilt start 1 (an alignment), a window 2 (the network and an
    /// alignment), the edges 1 when the print is aligned from the edges'
    /// corners after (the first look's alignment failed), else 0 (the
    /// edge refinement alone: a first look whose aligned print the checks
    /// refused ends on its frame).
    fn step_cost(&self) -> u32 {
        match &self.phase {
            Phase::Rebuilt { .. } => 1,
            Phase::Windows { looks, next, .. } => match looks.get(*next) {
                Some(Look::Start(_)) => 1,
                Some(Look::Window(_)) | None => 2,
            },
            Phase::Edges => u32::from(self.align_error.is_some()),
        }
    }

    /// The search `pending` one frame on, if this frame's first look saw
    /// the view it started from; else `self`, a new search. (A search
    /// whose first look did not align from the same corners is continued
    /// before the alignment, in `detect_untracked`: here it is one whose
    /// network's corners were implausible or whose aligned print the
    /// checks refused.)
    fn or_continue(self, pending: Option<Search>) -> Search {
        match pending {
            Some(mut p) if p.same_view(self.first_failure, &self.det) => {
                p.frames += 1;
                p
            }
            _ => self,
        }
    }
}

impl Phase {
    /// The second look after a first look whose network put the print at
    /// `zoom_on` (`None` without [`CnnConfig::zoom`]): a zoom on it when
    /// it is small (the first look's corners are often near a small print
    /// but too far off for the alignment), then the four quadrants; each
    /// look may add more to the end (a quadrant's zoom, a zoom's rebuilt
    /// starts, a zoom again at half its size).
    fn windows(zoom_on: Option<&Corners>, width: u32, height: u32) -> Self {
        let mut looks = Vec::with_capacity(SEARCH_WINDOWS + MAX_ZOOMS);
        looks.extend(zoom_on.and_then(|c| zoom_window(c, width, height)).map(Look::Window));
        looks.extend((0..SEARCH_WINDOWS).map(|i| Look::Window(Window::Quadrant(i))));
        Phase::Windows {
            looks,
            next: 0,
            best: None,
        }
    }

    fn describe(&self) -> String {
        match self {
            Phase::Rebuilt { starts, next, .. } => {
                format!("start {} of {} with a corner rebuilt", next + 1, starts.len())
            }
            Phase::Windows { looks, next, .. } => match looks.get(*next) {
                Some(Look::Start(_)) => format!(
                    "look {} of {}, a zoom's start with a corner rebuilt",
                    next + 1,
                    looks.len()
                ),
                Some(Look::Window(_)) | None => format!("the network on window {} of {}", next + 1, looks.len()),
            },
            Phase::Edges => "the edges".into(),
        }
    }
}

/// What the first look (the network and the alignment from its corners)
/// counts of a frame's [`CnnConfig::frame_steps`]; the network alone
/// counts 1.
pub const FIRST_LOOK_STEPS: u32 = 2;

/// The default [`CnnConfig::frame_steps`]: the search's first frame is its
/// first look alone (whose failed alignment already took that frame's
/// time: a rebuilt start after it made the slowest frames of
/// `bench-perception`, 12-19 ms), every later frame the network and one
/// step (a rebuilt start, a window or the edges). 1 does the same; 3 runs
/// a rebuilt start (or, after an implausible look, a window) on the first
/// frame too, as before session 20, and up to two rebuilt starts on a
/// later one.
pub const DEFAULT_FRAME_STEPS: u32 = 2;

/// The most frames a search runs on a still view with the default
/// [`CnnConfig::frame_steps`] (one step a frame after the first): the
/// first look, its rebuilt starts, the zoom on its print and the four
/// quadrants, two more zooms (a quadrant's print's, or a zoom's again at
/// half its size), each zoom's rebuilt starts, the edges.
pub const LONGEST_SEARCH_FRAMES: usize =
    1 + MAX_REBUILT_STARTS + SEARCH_WINDOWS + MAX_ZOOMS * (1 + MAX_REBUILT_STARTS) + 1;
const _: () = assert!(LONGEST_SEARCH_FRAMES <= super::MAX_STILL_FRAMES);

/// The windows of the second look at the frame's corners
/// ([`Window::Quadrant`]).
const SEARCH_WINDOWS: usize = 4;

/// A window of the frame the second look runs the network on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Window {
    /// One of [`SEARCH_WINDOWS`] overlapping windows of two thirds of the
    /// frame's width and height, at its corners (top left, top right,
    /// bottom left, bottom right).
    Quadrant(usize),
    /// A window of the frame's shape around a small print a look found
    /// ([`zoom_window`]): left, top, width, height in the frame's pixels.
    Zoom { x0: usize, y0: usize, w: usize, h: usize },
}

impl Window {
    /// Left, top, width and height in a `w` x `h` frame; `None` for a
    /// window too small for the network or outside the frame.
    fn rect(self, w: usize, h: usize) -> Option<(usize, usize, usize, usize)> {
        let rect = match self {
            Window::Quadrant(i) => {
                let (cw, ch) = (w * 2 / 3, h * 2 / 3);
                let corners = [(0, 0), (w - cw, 0), (0, h - ch), (w - cw, h - ch)];
                let (x0, y0) = *corners.get(i)?;
                (x0, y0, cw, ch)
            }
            Window::Zoom {
                x0,
                y0,
                w: zoom_w,
                h: zoom_h,
            } => (x0, y0, zoom_w, zoom_h),
        };
        let (x0, y0, cw, ch) = rect;
        (cw >= MIN_WINDOW_PX && ch >= MIN_WINDOW_PX && x0 + cw <= w && y0 + ch <= h).then_some(rect)
    }
}

/// One step of the second look: the network on a window and the
/// alignment from its corners (a step of 2, [`CnnConfig::frame_steps`]),
/// or an alignment from a zoom's rebuilt start (1).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Look {
    Window(Window),
    Start(Corners),
}

/// The smallest window side the second look runs the network on.
const MIN_WINDOW_PX: usize = 32;

/// What one window of the second look gave: the print aligned on the
/// whole frame, and the network's corners there (in the frame) when they
/// were plausible.
#[derive(Default)]
struct WindowLook {
    aligned: Option<super::align::Alignment>,
    plausible: Option<Corners>,
}

/// A zoom's alignment scoring under this (median cell ZNCC) tries its
/// rebuilt starts too. The zooms' prints aligned where they are scored
/// 0.74 (under a hotspot) to 0.97 in the scenes looked at (session 22); a
/// yellow print on a yellow petal aligned with a corner 9 px out scored
/// 0.60, and 0.85 from its true corners.
const WEAK_ZOOM_SCORE: f64 = 0.75;

/// The most zoom windows one second look runs ([`push_zoom`],
/// [`push_tight_zoom`]; the first look's counts).
const MAX_ZOOMS: usize = 3;

/// A zoom window spans this many times the print's extent: the print
/// then fills a quarter of the window's width. (Windows of 3.4 and 5
/// times the print, centred on it, both gave corners the alignment
/// reaches for the five small prints the whole frame's look missed at
/// seed 7000.)
const ZOOM_SPAN: f64 = 4.0;

/// Only a print of at most this share of the frame's width (or, scaled
/// to it, height) is zoomed on: a larger one is as large in a quadrant.
const ZOOM_MAX_PRINT_SHARE: f64 = 0.25;

/// A zoom window is at least this share of the frame (for a 640x480
/// frame 160x120, the shipped network's own input, so that it is not
/// enlarged there; a smaller frame's windows are) and at most half of it;
/// and at least [`MIN_WINDOW_PX`] on each side.
const ZOOM_MIN_SHARE: f64 = 0.25;
const ZOOM_MAX_SHARE: f64 = 0.5;

/// The window of a `width` x `height` frame's shape centred on the
/// quadrilateral `corners`, [`ZOOM_SPAN`] times its extent; `None` when
/// the corners are not all finite, their centre is outside the frame or
/// they are too large to gain from a zoom ([`ZOOM_MAX_PRINT_SHARE`]).
fn zoom_window(corners: &Corners, width: u32, height: u32) -> Option<Window> {
    let (w, h) = (f64::from(width), f64::from(height));
    let (lo, hi) = finite_bounds(corners)?;
    let (cx, cy) = ((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0);
    let extent = (hi[0] - lo[0]).max((hi[1] - lo[1]) * w / h);
    if extent > w * ZOOM_MAX_PRINT_SHARE || !(0.0..w).contains(&cx) || !(0.0..h).contains(&cy) {
        return None;
    }
    let zw = (extent * ZOOM_SPAN)
        .clamp(w * ZOOM_MIN_SHARE, w * ZOOM_MAX_SHARE)
        .round();
    let zh = (zw * h / w).round().min(h);
    if zw < MIN_WINDOW_PX as f64 || zh < MIN_WINDOW_PX as f64 {
        return None;
    }
    let x0 = (cx - zw / 2.0).clamp(0.0, w - zw).round();
    let y0 = (cy - zh / 2.0).clamp(0.0, h - zh).round();
    Some(Window::Zoom {
        x0: x0 as usize,
        y0: y0 as usize,
        w: zw as usize,
        h: zh as usize,
    })
}

/// Adds the zoom window on `corners` (a quadrant's plausible print that
/// did not align) to `looks`, unless [`MAX_ZOOMS`] already run or one
/// of them already shows the whole quadrilateral.
fn push_zoom(looks: &mut Vec<Look>, corners: &Corners, width: u32, height: u32) {
    let zooms = zooms_in(looks);
    if zooms.len() >= MAX_ZOOMS {
        return;
    }
    let shown = |&(x0, y0, w, h): &(usize, usize, usize, usize)| {
        corners
            .iter()
            .all(|p| p.x >= x0 as f64 && p.x <= (x0 + w) as f64 && p.y >= y0 as f64 && p.y <= (y0 + h) as f64)
    };
    if zooms.iter().any(shown) {
        return;
    }
    looks.extend(zoom_window(corners, width, height).map(Look::Window));
}

/// The zoom windows among `looks` (left, top, width, height), the ones
/// [`MAX_ZOOMS`] counts.
fn zooms_in(looks: &[Look]) -> Vec<(usize, usize, usize, usize)> {
    looks
        .iter()
        .filter_map(|l| match *l {
            Look::Window(Window::Zoom { x0, y0, w, h }) => Some((x0, y0, w, h)),
            _ => None,
        })
        .collect()
}

/// Adds the zoom window `zoom` at half its size, on the same centre
/// ([`tight_zoom`]), to `looks`, unless [`MAX_ZOOMS`] already run, it
/// would not be smaller or it is there already.
///
/// A zoom is sized by the quadrilateral the network put the print at,
/// and a network that overshot a corner makes that too large: at seed
/// 7000, `clutter_024`'s print (68 px wide, on a wallpaper of green
/// rings) came out of the first look 111 px wide with a corner 55 px out,
/// its zoom of 320 px again put a corner 73 px out, and windows of
/// 160-240 px on the same centre gave corners within 2-10 px, from which
/// it aligns.
fn push_tight_zoom(looks: &mut Vec<Look>, zoom: Window, width: u32, height: u32) {
    if zooms_in(looks).len() >= MAX_ZOOMS {
        return;
    }
    let Some(tight) = tight_zoom(zoom, width, height) else {
        return;
    };
    if !looks.contains(&Look::Window(tight)) {
        looks.push(Look::Window(tight));
    }
}

/// The zoom window `zoom` at half its size (at least [`ZOOM_MIN_SHARE`]
/// of the frame), on the same centre and inside the frame; `None` for a
/// window that would not shrink by a fifth or more.
fn tight_zoom(zoom: Window, width: u32, height: u32) -> Option<Window> {
    let Window::Zoom { x0, y0, w, h } = zoom else {
        return None;
    };
    let (fw, fh) = (f64::from(width), f64::from(height));
    let tw = (w as f64 / 2.0).max(fw * ZOOM_MIN_SHARE).round();
    let th = (tw * fh / fw).round().min(fh);
    if tw > 0.8 * w as f64 || tw < MIN_WINDOW_PX as f64 || th < MIN_WINDOW_PX as f64 {
        return None;
    }
    let (cx, cy) = (x0 as f64 + w as f64 / 2.0, y0 as f64 + h as f64 / 2.0);
    Some(Window::Zoom {
        x0: (cx - tw / 2.0).clamp(0.0, fw - tw).round() as usize,
        y0: (cy - th / 2.0).clamp(0.0, fh - th).round() as usize,
        w: tw as usize,
        h: th as usize,
    })
}

/// A frame's first look sees the view a search started from when the
/// network's corners are within this many pixels of where they were
/// (on a still view they are exactly there; a hovering drone drifts a
/// pixel or two a frame).
const SAME_VIEW_PX: f64 = 4.0;

/// A search is dropped when a frame comes more than this many seconds
/// after the last frame it ran on (a dead topic, a replay that jumped):
/// its starts are of a view long gone. Counted from the last frame, not
/// the first, so that at a few frames a second the search still ends.
const MAX_SEARCH_AGE_S: f64 = 1.0;

/// The largest change of shape, beyond a similarity (a move, a turn, a
/// scale), that a tracked print may show between two frames: this many
/// pixels, or this share of its width if more. Between frames of a flight
/// the print's shape changes by under a pixel (the recorded bags at 10 Hz,
/// tilting: 0.9 px at most); a homography that ran off to a distorted
/// quadrilateral (one seen: a corner 25 px out, 16.5 px beyond a
/// similarity) can still match a blurred frame well enough to pass.
const TRACK_MAX_MISFIT_PX: f64 = 3.0;
const TRACK_MAX_MISFIT_SHARE: f64 = 0.03;

/// Whether the print tracked from `prior` to `tracked` moved as a rigid
/// print does (see [`TRACK_MAX_MISFIT_PX`]); else the network looks.
fn keeps_its_shape(prior: &Corners, tracked: &Corners) -> bool {
    let width = ((prior[1] - prior[0]).norm() + (prior[2] - prior[3]).norm()) / 2.0;
    if !tracked.iter().chain(prior).all(|p| p.x.is_finite() && p.y.is_finite()) {
        return false;
    }
    let misfit = crate::ibvs::predict::similarity_misfit(prior, tracked, &[0, 1, 2, 3]);
    misfit.is_finite() && misfit <= TRACK_MAX_MISFIT_PX.max(TRACK_MAX_MISFIT_SHARE * width)
}

/// A gray Mat as the alignment's view of it.
fn gray_view_of(gray: &opencv::core::Mat) -> Result<GrayView<'_>, CnnError> {
    use opencv::prelude::*;
    let cv = |e: opencv::Error| CnnError::Preprocess(PreprocessError::from(e));
    Ok(GrayView {
        width: gray.cols() as usize,
        height: gray.rows() as usize,
        data: gray.data_bytes().map_err(cv)?,
    })
}

/// A failed alignment starts again from at most this many of the
/// network's quadrilaterals with one corner rebuilt from the other three,
/// the ones the print correlates with best where they put it. Not fewer:
/// with one or two, the independent scenes and the held-out renders
/// accepted the same frames and the failing frames cost less, but one
/// clutter scene that the third start aligns then fell to the second
/// look, which put it 4.1 px off
/// (`the_second_look_finds_prints_the_first_look_missed_and_only_where_they_are`).
const MAX_REBUILT_STARTS: usize = 3;

/// Levels of the frame's pyramid above the frame (the alignment uses the
/// coarsest for a print over 1.5 frames wide).
const PYRAMID_LEVELS: usize = 4;

/// A tracked print may move this share of its width, or
/// [`TRACK_MARGIN_PX`] if more, between two frames: at 0.5 m/s and
/// 0.5 rad/s a print moves under 10 px per 33 ms frame. One that moves
/// further leaves the window, fails to align and is detected afresh.
const TRACK_MARGIN_SHARE: f64 = 0.25;
const TRACK_MARGIN_PX: f64 = 32.0;

/// The window `(x, y, width, height)` of a `width` x `height` frame that
/// tracking from `prior` reads: the prior's bounding box and the margin,
/// its origin on the pyramid's grid. `None` (read the whole frame) for a
/// prior that is not finite.
fn tracking_window(prior: &Corners, width: u32, height: u32) -> Option<(u32, u32, u32, u32)> {
    let (lo, hi) = finite_bounds(prior)?;
    let across = ((prior[1] - prior[0]).norm() + (prior[2] - prior[3]).norm()) / 2.0;
    let margin = (TRACK_MARGIN_SHARE * across).max(TRACK_MARGIN_PX);
    let grid = (1u32 << PYRAMID_LEVELS) as f64;
    let clamp = |v: f64, max: u32| v.clamp(0.0, max as f64) as u32;
    let x0 = clamp(((lo[0] - margin) / grid).floor() * grid, width);
    let y0 = clamp(((lo[1] - margin) / grid).floor() * grid, height);
    let x1 = clamp((hi[0] + margin + 1.0).ceil(), width);
    let y1 = clamp((hi[1] + margin + 1.0).ceil(), height);
    // A print off the frame leaves nothing to read: the whole frame
    // fails to align as well, and says so.
    (x1 > x0 + 8 && y1 > y0 + 8).then_some((x0, y0, x1 - x0, y1 - y0))
}

/// The corners' bounding box, `([x_min, y_min], [x_max, y_max])`; `None`
/// unless every corner is finite.
fn finite_bounds(corners: &Corners) -> Option<([f64; 2], [f64; 2])> {
    if !corners.iter().all(|p| p.x.is_finite() && p.y.is_finite()) {
        return None;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in corners {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    Some((lo, hi))
}

/// The detection of an alignment. Every corner comes from the whole
/// print's homography, not from what the network saw at that corner: a
/// hidden corner is as sure as the others (the law then keeps all four,
/// which pins the lateral offset the yaw otherwise hides).
fn aligned_detection(a: &super::align::Alignment) -> Detection {
    Detection {
        corners: a.corners,
        confidence: [1.0; 4],
        source: CornerSource::Aligned {
            score: a.score,
            inlier_share: a.inlier_share,
            occluded: !a.shape_pinned(),
        },
    }
}

impl CornerDetector for CnnDetector {
    fn name(&self) -> &str {
        "cnn"
    }

    fn detect(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError> {
        let image = frame.image.ok_or(DetectError::NoImage)?;
        // A dead topic or a replay that jumped: what the last frames left
        // is of another view.
        let current = |last: f64| (0.0..=MAX_SEARCH_AGE_S).contains(&(frame.stamp - last));
        self.search = self.search.take().filter(|s| current(s.stamp));
        self.refused = self.refused.take().filter(|r| current(r.stamp));
        self.stamp = frame.stamp;
        self.detect_raw(&image)
    }

    fn forget(&mut self) {
        self.prior = None;
    }

    fn refused(&mut self, det: &Detection) -> bool {
        CnnDetector::refused(self, det)
    }

    fn start_over(&mut self) {
        CnnDetector::start_over(self);
    }

    fn searching(&self) -> bool {
        CnnDetector::searching(self)
    }

    fn tracked(&self) -> bool {
        self.times.tracked
    }

    fn times(&self) -> DetectTimes {
        let t = &self.times;
        DetectTimes {
            convert: t.preprocess.convert_ms / 1000.0,
            preprocess: (t.preprocess.equalize_ms + t.preprocess.resize_ms + t.preprocess.normalize_ms) / 1000.0,
            infer: t.infer_ms / 1000.0,
            decode: (t.decode_ms + t.refine_ms + t.align_ms) / 1000.0,
        }
    }

    fn set_camera(&mut self, camera: &PinholeCamera) {
        if let Some(completion) = self.config.completion.as_mut() {
            completion.camera = *camera;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_reads_the_last_print_and_its_margin_on_the_pyramids_grid() {
        let prior = [
            Point2::new(200.3, 150.2),
            Point2::new(400.1, 152.0),
            Point2::new(398.0, 290.5),
            Point2::new(201.0, 288.0),
        ];
        let (x, y, w, h) = tracking_window(&prior, 640, 480).unwrap();
        let grid = 1u32 << PYRAMID_LEVELS;
        assert_eq!((x % grid, y % grid), (0, 0));
        // 200 px across: a margin of 50 px on every side.
        assert!(x as f64 <= 200.3 - 50.0 && y as f64 <= 150.2 - 50.0, "{x} {y}");
        assert!(
            (x + w) as f64 >= 400.1 + 50.0 && (y + h) as f64 >= 290.5 + 50.0,
            "{w} {h}"
        );
        assert!(
            w < 640 / 2 + 40 && h < 480 / 2 + 80,
            "{w} x {h}: most of the frame is not read"
        );
        // At the frame's edge the window stops there.
        let edge = prior.map(|p| Point2::new(p.x + 250.0, p.y));
        let (x, _, w, _) = tracking_window(&edge, 640, 480).unwrap();
        assert_eq!(x + w, 640);
        // Nothing to read from: the whole frame.
        assert!(tracking_window(&prior.map(|p| Point2::new(p.x, f64::NAN)), 640, 480).is_none());
        assert!(tracking_window(&prior.map(|p| Point2::new(p.x + 2000.0, p.y)), 640, 480).is_none());
    }

    #[test]
    fn a_tracked_print_must_move_as_a_rigid_print_does() {
        let prior = [(406.2, 268.7), (506.3, 267.3), (506.3, 333.1), (406.9, 334.6)].map(|(x, y)| Point2::new(x, y));
        // Moved, turned a little and nearer: the same shape.
        let (c, s) = (0.05f64.cos() * 1.1, 0.05f64.sin() * 1.1);
        let moved = prior.map(|p| Point2::new(c * p.x - s * p.y + 30.0, s * p.x + c * p.y - 12.0));
        assert!(keeps_its_shape(&prior, &moved));
        // Perspective between two frames: a pixel of change.
        let mut tilted = prior;
        tilted[1].y -= 1.0;
        tilted[2].y += 1.0;
        assert!(keeps_its_shape(&prior, &tilted));
        // One corner run off (the recorded bag's frame 14): not tracked.
        let mut distorted = prior;
        distorted[1] = Point2::new(528.6, 247.2);
        assert!(!keeps_its_shape(&prior, &distorted));
        let nan = prior.map(|_| Point2::new(f64::NAN, 0.0));
        assert!(!keeps_its_shape(&prior, &nan));
    }

    fn quad(x0: f64, y0: f64, w: f64, h: f64) -> Corners {
        [(x0, y0), (x0 + w, y0), (x0 + w, y0 + h), (x0, y0 + h)].map(|(x, y)| Point2::new(x, y))
    }

    fn rect_of(window: Option<Window>) -> (usize, usize, usize, usize) {
        match window {
            Some(Window::Zoom { x0, y0, w, h }) => (x0, y0, w, h),
            other => panic!("not a zoom: {other:?}"),
        }
    }

    #[test]
    fn a_zoom_window_has_the_frames_shape_four_times_the_print_around_it() {
        // A 60 x 40 px print centred at (300, 200): 240 x 180 around it.
        assert_eq!(
            rect_of(zoom_window(&quad(270.0, 180.0, 60.0, 40.0), 640, 480)),
            (180, 110, 240, 180)
        );
        // A tall print counts by its height in the frame's shape.
        assert_eq!(
            rect_of(zoom_window(&quad(290.0, 170.0, 20.0, 60.0), 640, 480)),
            (140, 80, 320, 240)
        );
        // A tiny one: the network's own input size, never enlarged.
        assert_eq!(
            rect_of(zoom_window(&quad(300.0, 200.0, 8.0, 6.0), 640, 480)),
            (224, 143, 160, 120)
        );
        // At the frame's corner the window stops at the edges.
        let (x0, y0, w, h) = rect_of(zoom_window(&quad(600.0, 450.0, 30.0, 20.0), 640, 480));
        assert_eq!((x0 + w, y0 + h), (640, 480));
        // Another frame size: the same shape as the frame.
        let (_, _, w, h) = rect_of(zoom_window(&quad(400.0, 200.0, 50.0, 30.0), 856, 480));
        assert!((w as f64 / h as f64 - 856.0 / 480.0).abs() < 0.01, "{w} x {h}");
        // Large prints, corners not all finite, a centre off the frame: none.
        assert!(zoom_window(&quad(100.0, 100.0, 200.0, 120.0), 640, 480).is_none());
        let mut nan = quad(270.0, 180.0, 60.0, 40.0);
        nan[2].x = f64::NAN;
        assert!(zoom_window(&nan, 640, 480).is_none());
        assert!(zoom_window(&quad(700.0, 100.0, 30.0, 20.0), 640, 480).is_none());
        // Every zoom window is inside the frame and large enough for the
        // network; a centre off the frame gives none, and so does a frame
        // whose windows would be under MIN_WINDOW_PX.
        for ((x, y), size, width, height, expected) in [
            ((0.0, 0.0), 12.0, 640, 480, true),
            ((320.0, 240.0), 12.0, 640, 480, true),
            ((-10.0, 470.0), 12.0, 640, 480, false),
            ((635.0, -5.0), 12.0, 640, 480, false),
            ((50.0, 40.0), 6.0, 200, 150, true),
            ((50.0, 40.0), 6.0, 120, 90, false),
        ] {
            let window = zoom_window(&quad(x, y, size, size * 0.75), width, height);
            assert_eq!(window.is_some(), expected, "({x}, {y}) in {width}x{height}: {window:?}");
            if let Some(w) = window {
                assert!(w.rect(width as usize, height as usize).is_some(), "{w:?}");
            }
        }
    }

    #[test]
    fn a_zoom_that_found_no_print_is_tried_again_at_half_its_size_on_its_centre() {
        let zoom = |x0, y0, w, h| Window::Zoom { x0, y0, w, h };
        // The largest zoom, 320 x 240 centred at (320, 262): 160 x 120 there.
        let wide = zoom(160, 142, 320, 240);
        assert_eq!(rect_of(tight_zoom(wide, 640, 480)), (240, 202, 160, 120));
        // A 240 x 180 zoom shrinks only to the network's own input size ...
        let mid = zoom(100, 100, 240, 180);
        assert_eq!(rect_of(tight_zoom(mid, 640, 480)), (140, 130, 160, 120));
        // ... and one that would not shrink by a fifth is not tried again.
        let small = zoom(0, 0, 192, 144);
        assert!(tight_zoom(small, 640, 480).is_none());
        assert!(tight_zoom(Window::Quadrant(0), 640, 480).is_none());
        // An odd-sized zoom at the frame's corner: its centre (480.5,
        // 360.5), the half window's corner rounded half away from zero.
        let odd = zoom(321, 241, 319, 239);
        assert_eq!(rect_of(tight_zoom(odd, 640, 480)), (401, 301, 160, 120));
        // Pushed once, and not beyond MAX_ZOOMS zooms in all.
        let mut looks = vec![Look::Window(wide)];
        push_tight_zoom(&mut looks, wide, 640, 480);
        push_tight_zoom(&mut looks, wide, 640, 480);
        assert_eq!(looks, vec![Look::Window(wide), Look::Window(zoom(240, 202, 160, 120))]);
        let mut full: Vec<Look> = (0..MAX_ZOOMS)
            .map(|i| Look::Window(zoom(10 * i, 0, 320, 240)))
            .collect();
        push_tight_zoom(&mut full, wide, 640, 480);
        assert_eq!(full.len(), MAX_ZOOMS);
    }

    /// After a refusal the search answers neither with the refused print
    /// (within `SAME_VIEW_PX` at every corner) nor with a fit under
    /// `REFUSED_VIEW_MIN_SCORE`; without one, with anything.
    #[test]
    fn a_search_after_a_refusal_answers_with_another_print_that_aligns_clearly() {
        let refused = [(100.0, 100.0), (200.0, 100.0), (200.0, 170.0), (100.0, 170.0)].map(|(x, y)| Point2::new(x, y));
        let aligned = |corners: Corners, score: f64| crate::perception::align::Alignment {
            corners,
            score,
            inlier_share: 1.0,
            iterations: 5,
            moved_px: 1.0,
            blur_variant: 0,
            occluded: false,
            hidden_share: 0.0,
        };
        let nudged = refused.map(|p| p + nalgebra::Vector2::new(3.0, -2.0));
        let mut one_corner_moved = refused;
        one_corner_moved[2].x += SAME_VIEW_PX + 1.0;
        assert!(!may_answer_refusal(Some(refused), &aligned(refused, 0.95)));
        assert!(!may_answer_refusal(Some(refused), &aligned(nudged, 0.95)));
        assert!(may_answer_refusal(Some(refused), &aligned(one_corner_moved, 0.95)));
        assert!(!may_answer_refusal(
            Some(refused),
            &aligned(one_corner_moved, REFUSED_VIEW_MIN_SCORE - 0.01)
        ));
        assert!(may_answer_refusal(None, &aligned(refused, 0.55)));
    }

    #[test]
    fn a_zoom_is_added_once_for_a_print_and_at_most_max_zooms_times() {
        let first = quad(270.0, 180.0, 60.0, 40.0);
        let Phase::Windows { mut looks, .. } = Phase::windows(Some(&first), 640, 480) else {
            panic!()
        };
        assert_eq!(looks.len(), 1 + SEARCH_WINDOWS);
        assert!(matches!(looks[0], Look::Window(Window::Zoom { .. })));
        // Without zoom: the four quadrants alone.
        let Phase::Windows { looks: plain, .. } = Phase::windows(None, 640, 480) else {
            panic!()
        };
        assert_eq!(
            plain,
            (0..SEARCH_WINDOWS)
                .map(|i| Look::Window(Window::Quadrant(i)))
                .collect::<Vec<_>>()
        );
        // A quadrant's print inside the first zoom's window: not again.
        push_zoom(&mut looks, &quad(275.0, 185.0, 50.0, 35.0), 640, 480);
        assert_eq!(looks.len(), 1 + SEARCH_WINDOWS);
        let zooms = |looks: &[Look]| {
            looks
                .iter()
                .filter(|l| matches!(l, Look::Window(Window::Zoom { .. })))
                .count()
        };
        // Elsewhere: a zoom each ...
        push_zoom(&mut looks, &quad(20.0, 400.0, 40.0, 30.0), 640, 480);
        assert_eq!(zooms(&looks), 2);
        // ... but not for one the last zoom's window (0, 355, 160, 120) shows ...
        push_zoom(&mut looks, &quad(110.0, 420.0, 40.0, 30.0), 640, 480);
        assert_eq!(zooms(&looks), 2);
        // ... and up to MAX_ZOOMS in all.
        for x in [220.0, 420.0, 560.0] {
            push_zoom(&mut looks, &quad(x, 400.0, 40.0, 30.0), 640, 480);
        }
        assert_eq!(zooms(&looks), MAX_ZOOMS);
        // A quadrant's window is where it always was.
        assert_eq!(Window::Quadrant(3).rect(640, 480), Some((214, 160, 426, 320)));
        assert_eq!(Window::Quadrant(4).rect(640, 480), None);
    }
}
