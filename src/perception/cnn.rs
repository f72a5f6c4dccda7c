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
    /// ([`CnnDetector::second_look`]; needs `align`).
    pub second_look: bool,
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
        Ok(Self {
            session,
            spec,
            config,
            pre: Preprocessor::new(),
            gray: opencv::core::Mat::default(),
            aligner,
            prior: None,
            fresh: None,
            times: CnnTimes::default(),
            arch,
        })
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

    /// The print aligned from the network's corners; `None` without an
    /// aligner.
    fn align(
        &mut self,
        det: &Detection,
    ) -> Result<Option<Result<super::align::Alignment, super::align::AlignError>>, CnnError> {
        let Some(aligner) = &self.aligner else { return Ok(None) };
        let t = Instant::now();
        let view = self.gray_view()?;
        let pyramid = GrayPyramid::new(view, PYRAMID_LEVELS);
        let mut result = aligner.align(&pyramid, &det.corners);
        // One corner far off (hidden, washed out, drawn to clutter) can put
        // the start outside the alignment's reach: start again from each
        // corner rebuilt from the other three, and keep the best match.
        // Only the starts the print correlates with best are aligned (up
        // to eight candidates, each a full alignment when it fails).
        if let (Err(_), Some(completion)) = (&result, &self.config.completion) {
            let mut starts: Vec<(f64, Corners)> = Vec::new();
            for i in 0..4 {
                for candidate in rectangle_corners(&completion.camera, &det.corners, i, completion.target_aspect) {
                    let mut start = det.corners;
                    start[i] = candidate;
                    let score = aligner.start_score(&pyramid, &start);
                    if score.is_finite() {
                        starts.push((score, start));
                    }
                }
            }
            starts.sort_by(|a, b| b.0.total_cmp(&a.0));
            let mut best: Option<super::align::Alignment> = None;
            for (_, start) in starts.iter().take(MAX_REBUILT_STARTS) {
                if let Ok(a) = aligner.align(&pyramid, start) {
                    if best.map_or(true, |b| a.score > b.score) {
                        best = Some(a);
                    }
                }
            }
            if let Some(b) = best {
                result = Ok(b);
            }
        }
        self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
        Ok(Some(result))
    }

    /// The print tracked from the last frame's aligned corners, else
    /// inference, alignment (else refinement and completion) and the
    /// sanity checks.
    pub fn detect_raw(&mut self, raw: &RawImage<'_>) -> Result<Detection, DetectError> {
        self.times = CnnTimes::default();
        if let Some(prior) = self.prior.take().filter(|_| self.config.track) {
            if let Some(a) = self.track(raw, &prior)? {
                self.prior = Some(a);
                return Ok(aligned_detection(&a));
            }
        }
        self.fresh = None;
        let result = self.detect_untracked(raw);
        self.prior = match &result {
            Ok(det) if matches!(det.source, CornerSource::Aligned { .. }) => {
                self.fresh.filter(|a| a.corners == det.corners)
            }
            _ => None,
        };
        result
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

    /// Inference, alignment (else refinement and completion) and the
    /// sanity checks.
    fn detect_untracked(&mut self, raw: &RawImage<'_>) -> Result<Detection, DetectError> {
        // A failed tracking attempt's time stays in `align_ms`.
        let mut det = self.infer(raw)?;
        if self.aligner.is_some() || self.config.refine.is_some() {
            self.update_gray()?;
        }
        // Only a plausible coarse detection is worth refining; an
        // implausible one may be the network drawn to something else, so
        // it looks again before the frame is given up.
        if let Err(e) = check(&det, raw.width, raw.height, &self.config.sanity) {
            return match self.second_look(raw)? {
                Some(a) => Ok(self.fresh_detection(a)),
                None => Err(e),
            };
        }
        match self.align(&det)? {
            Some(Ok(a)) => {
                let t = Instant::now();
                let aligned = aligned_detection(&a);
                let checked = check(&aligned, raw.width, raw.height, &self.config.sanity);
                self.times.decode_ms += t.elapsed().as_secs_f64() * 1000.0;
                if checked.is_ok() {
                    self.fresh = Some(a);
                    return Ok(aligned);
                }
            }
            Some(Err(e)) => {
                if let Some(a) = self.second_look(raw)? {
                    return Ok(self.fresh_detection(a));
                }
                det.source = CornerSource::EdgesAfterAlignFailed(e)
            }
            None => {}
        }
        let completed = self.refine(&mut det)?;
        let t = Instant::now();
        // A completion that the sanity checks reject falls back to the
        // corners as refined.
        if let Some(r) = completed.filter(|r| check(r, raw.width, raw.height, &self.config.sanity).is_ok()) {
            det = r;
        }
        check(&det, raw.width, raw.height, &self.config.sanity)?;
        self.times.decode_ms += t.elapsed().as_secs_f64() * 1000.0;
        // The edges may have brought the corners within the alignment's
        // reach: one more start from them.
        if let (Some(aligner), CornerSource::EdgesAfterAlignFailed(_)) = (&self.aligner, det.source) {
            let t = Instant::now();
            let view = self.gray_view()?;
            let result = aligner.align(&GrayPyramid::new(view, PYRAMID_LEVELS), &det.corners);
            self.times.align_ms += t.elapsed().as_secs_f64() * 1000.0;
            if let Ok(a) = result {
                let aligned = aligned_detection(&a);
                if check(&aligned, raw.width, raw.height, &self.config.sanity).is_ok() {
                    self.fresh = Some(a);
                    return Ok(aligned);
                }
            }
        }
        Ok(det)
    }

    /// The detection of an alignment found without tracking, kept as
    /// where the next frame's tracking starts.
    fn fresh_detection(&mut self, a: super::align::Alignment) -> Detection {
        self.fresh = Some(a);
        aligned_detection(&a)
    }
}

impl CnnDetector {
    /// The network once more on each of four overlapping windows of the
    /// frame (two thirds of its width and height, at its corners), when
    /// its look at the whole frame gave nothing the print aligns to: among
    /// look-alike patches, in a dark room or under a hotspot it can pick
    /// the wrong thing, and a window shows the print larger and with fewer
    /// distractions. Only an alignment of the print on the whole frame
    /// counts (the best, by its score); the servo verifies it as any
    /// other. `None` without an aligner, when disabled, or when no window
    /// aligns.
    fn second_look(&mut self, raw: &RawImage<'_>) -> Result<Option<super::align::Alignment>, CnnError> {
        if self.aligner.is_none() || !self.config.second_look {
            return Ok(None);
        }
        let t = Instant::now();
        let first = self.times;
        let (w, h) = (raw.width as usize, raw.height as usize);
        let (cw, ch) = (w * 2 / 3, h * 2 / 3);
        if cw < 32 || ch < 32 {
            return Ok(None);
        }
        use opencv::prelude::*;
        let cv = |e: opencv::Error| CnnError::Preprocess(PreprocessError::from(e));
        // The full frame in RGB, as the first look converted it (a crop of
        // any encoding is then a plain copy of rows).
        let rgb = self.pre.rgb().data_bytes().map_err(cv)?.to_vec();
        if rgb.len() != w * h * 3 {
            return Ok(None);
        }
        let mut crop = vec![0u8; cw * ch * 3];
        let mut starts = Vec::new();
        for (x0, y0) in [(0, 0), (w - cw, 0), (0, h - ch), (w - cw, h - ch)] {
            for (row, out) in crop.chunks_exact_mut(cw * 3).enumerate() {
                let start = ((y0 + row) * w + x0) * 3;
                out.copy_from_slice(&rgb[start..start + cw * 3]);
            }
            let window = RawImage::rgb8(cw as u32, ch as u32, &crop);
            let det = self.infer(&window)?;
            if check(&det, window.width, window.height, &self.config.sanity).is_ok() {
                starts.push(det.corners.map(|p| p + nalgebra::Vector2::new(x0 as f64, y0 as f64)));
            }
        }
        // One pyramid of the whole frame for every window's start.
        let mut best: Option<super::align::Alignment> = None;
        if let (Some(aligner), false) = (&self.aligner, starts.is_empty()) {
            let pyramid = GrayPyramid::new(self.gray_view()?, PYRAMID_LEVELS);
            for start in &starts {
                if let Ok(a) = aligner.align(&pyramid, start) {
                    if check(&aligned_detection(&a), raw.width, raw.height, &self.config.sanity).is_ok()
                        && best.map_or(true, |b| a.score > b.score)
                    {
                        best = Some(a);
                    }
                }
            }
        }
        // The first look's stage times stay those of the frame; the
        // windows' inference and alignment count as alignment time.
        self.times = CnnTimes {
            align_ms: first.align_ms + t.elapsed().as_secs_f64() * 1000.0,
            ..first
        };
        Ok(best)
    }
}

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
    if !prior.iter().all(|p| p.x.is_finite() && p.y.is_finite()) {
        return None;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in prior {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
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
        self.detect_raw(&image)
    }

    fn forget(&mut self) {
        self.prior = None;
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
}
