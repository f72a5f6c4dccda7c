//! Frame preprocessing with OpenCV: decode any of the supported encodings to
//! RGB, resize to the model's input (INTER_AREA), equalize the luma
//! histogram (the paper's histogram equalization, on Y so colours keep their
//! hue), and scale to the model's float layout.
//!
//! Every step checks its input and returns a [`PreprocessError`]; a bad
//! frame never panics. `training/preprocess.py` is the same pipeline in
//! Python, so training and inference see identical tensors.

use std::ffi::c_void;
use std::time::Instant;

use opencv::core::{Mat, Size, CV_8UC1, CV_8UC3, CV_8UC4};
use opencv::imgproc;
use opencv::prelude::*;
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PreprocessError {
    #[error("unsupported encoding '{0}' (expected rgb8, bgr8, rgba8, bgra8 or mono8)")]
    UnsupportedEncoding(String),
    #[error("image has zero size ({width}x{height})")]
    ZeroSize { width: u32, height: u32 },
    #[error("image step {step} is smaller than a row ({row} bytes)")]
    BadStep { step: usize, row: usize },
    #[error("image data is {got} bytes, but step x height is {expected} (cv_bridge's rule: exactly)")]
    SizeMismatch { got: usize, expected: usize },
    #[error("image too large ({width}x{height})")]
    TooLarge { width: u32, height: u32 },
    #[error("OpenCV: {0}")]
    OpenCv(String),
    #[error("compressed image: {0}")]
    Compressed(String),
}

impl From<opencv::Error> for PreprocessError {
    fn from(e: opencv::Error) -> Self {
        PreprocessError::OpenCv(e.to_string())
    }
}

/// Pixel encodings accepted from a camera driver (sensor_msgs/Image names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
}

impl Encoding {
    /// Parses a sensor_msgs/Image encoding string.
    pub fn parse(s: &str) -> Result<Self, PreprocessError> {
        match s {
            "rgb8" => Ok(Self::Rgb8),
            "bgr8" => Ok(Self::Bgr8),
            "rgba8" => Ok(Self::Rgba8),
            "bgra8" => Ok(Self::Bgra8),
            "mono8" | "8UC1" => Ok(Self::Mono8),
            other => Err(PreprocessError::UnsupportedEncoding(other.to_string())),
        }
    }

    pub fn channels(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
            Self::Mono8 => 1,
        }
    }

    fn cv_type(self) -> i32 {
        match self.channels() {
            1 => CV_8UC1,
            3 => CV_8UC3,
            _ => CV_8UC4,
        }
    }
}

/// A borrowed frame as a driver delivers it (the fields of sensor_msgs/Image).
#[derive(Debug, Clone, Copy)]
pub struct RawImage<'a> {
    pub width: u32,
    pub height: u32,
    /// Bytes per row (may include padding).
    pub step: usize,
    pub encoding: Encoding,
    pub data: &'a [u8],
}

impl<'a> RawImage<'a> {
    /// A tightly packed RGB8 frame.
    pub fn rgb8(width: u32, height: u32, data: &'a [u8]) -> Self {
        Self {
            width,
            height,
            step: width as usize * 3,
            encoding: Encoding::Rgb8,
            data,
        }
    }

    /// Checks size, step and length against each other. The data must be
    /// exactly `step * height` bytes, as cv_bridge demands: a longer buffer
    /// means the header lies about the image (another size or encoding),
    /// and whatever its first bytes show is not the frame it claims to be.
    pub fn validate(&self) -> Result<(), PreprocessError> {
        if self.width == 0 || self.height == 0 {
            return Err(PreprocessError::ZeroSize {
                width: self.width,
                height: self.height,
            });
        }
        if self.width > 16384 || self.height > 16384 {
            return Err(PreprocessError::TooLarge {
                width: self.width,
                height: self.height,
            });
        }
        let row = self.width as usize * self.encoding.channels();
        if self.step < row {
            return Err(PreprocessError::BadStep { step: self.step, row });
        }
        let expected = self.step.saturating_mul(self.height as usize);
        if self.data.len() != expected {
            return Err(PreprocessError::SizeMismatch {
                got: self.data.len(),
                expected,
            });
        }
        Ok(())
    }
}

/// Standard deviation of the brightness over a grid of about 64 x 48
/// samples, 0..255. A covered lens, a dark room or an over-exposed sensor
/// gives a nearly uniform frame, on which a network still "finds" four
/// corners; no target can be seen on it, so the servo must not move.
pub fn brightness_spread(raw: &RawImage<'_>) -> Result<f64, PreprocessError> {
    raw.validate()?;
    let channels = raw.encoding.channels();
    let colour = channels.min(3);
    let (sx, sy) = ((raw.width / 64).max(1) as usize, (raw.height / 48).max(1) as usize);
    let (mut n, mut sum, mut sum_sq) = (0.0f64, 0.0f64, 0.0f64);
    for y in (sy / 2..raw.height as usize).step_by(sy) {
        let row = &raw.data[y * raw.step..];
        for x in (sx / 2..raw.width as usize).step_by(sx) {
            let px = &row[x * channels..x * channels + colour];
            let v = px.iter().map(|c| *c as f64).sum::<f64>() / colour as f64;
            n += 1.0;
            sum += v;
            sum_sq += v * v;
        }
    }
    if n == 0.0 {
        return Ok(0.0);
    }
    let mean = sum / n;
    Ok((sum_sq / n - mean * mean).max(0.0).sqrt())
}

/// The model's input format, read from the model's metadata.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputSpec {
    pub width: u32,
    pub height: u32,
    /// `(x / 255 - mean) / std`, RGB, channels first.
    pub mean: f32,
    pub std: f32,
    /// Equalize the luma histogram.
    pub equalize: bool,
}

impl Default for InputSpec {
    /// The shipped model's: 160x120 RGB, luma equalized, mean 0.5, std 0.25.
    fn default() -> Self {
        Self {
            width: 160,
            height: 120,
            mean: 0.5,
            std: 0.25,
            equalize: true,
        }
    }
}

/// Time spent in each stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub convert_ms: f64,
    pub resize_ms: f64,
    pub equalize_ms: f64,
    pub normalize_ms: f64,
}

/// The whole factor from `from` to `to` pixels when OpenCV's `INTER_AREA`
/// takes its area-fast path for it (which [`area_downscale`] repeats):
/// `from` a multiple of `to` whose factor, computed as OpenCV computes it
/// (`1 / (to / from)` in doubles), comes out whole. It does not for some
/// factors (49, 93, 98, ...), which OpenCV resizes with its general area
/// weights instead (found in review: bytes differed at 49 and 98).
pub fn area_fast_factor(from: usize, to: usize) -> Option<usize> {
    if to == 0 || from % to != 0 {
        return None;
    }
    let factor = from / to;
    let scale = 1.0 / (to as f64 / from as f64);
    ((scale - factor as f64).abs() < f64::EPSILON).then_some(factor)
}

/// The most rows an [`area_downscale`] block may have: their sums are
/// kept in 16 bits.
pub const MAX_AREA_ROWS: usize = (u16::MAX / 255) as usize;

/// OpenCV's `INTER_AREA` resize of a packed RGB8 frame by whole factors
/// `(fx, fy)` (`fx` at least 2): each output pixel the mean of its
/// block, rounded as OpenCV's area-fast path rounds it (`(sum + 2) >> 2`
/// for 2 x 2 blocks, its SIMD path, and only those: a 4 x 1 block is
/// rounded as the rest, found in review; otherwise `sum * (1 / area)` in
/// `f32`, rounded half to even), so the network sees the same bytes as
/// through `imgproc::resize` (the tests compare them). OpenCV runs that
/// path for such factors in scalar code: at 640x480 to the model's
/// 160x120 it was 0.43 ms at the median, a tenth of a network frame
/// (`bench-perception`). `fy` is at most [`MAX_AREA_ROWS`];
/// `column_sums` is a reusable buffer.
pub fn area_downscale(
    src: &[u8],
    (width, height): (usize, usize),
    (fx, fy): (usize, usize),
    dst: &mut [u8],
    column_sums: &mut Vec<u16>,
) -> Result<(), PreprocessError> {
    let (out_w, out_h) = (width / fx.max(1), height / fy.max(1));
    // A whole factor (not 0, `width` a multiple of `out_w`) OpenCV takes
    // its area-fast path for.
    let fast = area_fast_factor(width, out_w) == Some(fx) && area_fast_factor(height, out_h) == Some(fy);
    if !fast || fx < 2 || fy > MAX_AREA_ROWS {
        return Err(PreprocessError::OpenCv(format!(
            "{width}x{height} is not a whole multiple ({fx}, {fy}) of a frame"
        )));
    }
    if src.len() != width * height * 3 || dst.len() != out_w * out_h * 3 {
        return Err(PreprocessError::OpenCv(format!(
            "area resize: {} bytes in, {} out, for {width}x{height} by ({fx}, {fy})",
            src.len(),
            dst.len()
        )));
    }
    let row = width * 3;
    let area = (fx * fy) as u32;
    let inverse = 1.0f32 / area as f32;
    column_sums.resize(row, 0);
    for (oy, out_row) in dst.chunks_exact_mut(out_w * 3).enumerate() {
        let mut lines = src[oy * fy * row..][..fy * row].chunks_exact(row);
        if let Some(first) = lines.next() {
            for (s, &v) in column_sums.iter_mut().zip(first) {
                *s = v as u16;
            }
        }
        for line in lines {
            for (s, &v) in column_sums.iter_mut().zip(line) {
                *s += v as u16;
            }
        }
        for (out_px, block) in out_row.chunks_exact_mut(3).zip(column_sums.chunks_exact(3 * fx)) {
            let mut sum = [0u32; 3];
            for px in block.chunks_exact(3) {
                sum[0] += px[0] as u32;
                sum[1] += px[1] as u32;
                sum[2] += px[2] as u32;
            }
            for (o, s) in out_px.iter_mut().zip(sum) {
                *o = if (fx, fy) == (2, 2) {
                    ((s + 2) >> 2) as u8
                } else {
                    // Half to even, as cvRound: adding and taking away
                    // 2^23 leaves a float under 2^23 rounded to an integer
                    // in the default rounding mode (`round_ties_even` is a
                    // library call without SSE4.1, five times slower).
                    const ROUND: f32 = 8_388_608.0;
                    (((s as f32 * inverse) + ROUND) - ROUND).min(255.0) as u8
                };
            }
        }
    }
    Ok(())
}

/// Reusable buffers, so that steady-state frames allocate nothing.
#[derive(Default)]
pub struct Preprocessor {
    rgb: Mat,
    small: Mat,
    ycc: Mat,
    luma: Mat,
    luma_eq: Mat,
    equalized: Mat,
    /// One output row's sums down its blocks' rows ([`area_downscale`]).
    column_sums: Vec<u16>,
    /// The last result, channels first.
    pub tensor: Vec<f32>,
    pub times: StageTimes,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

impl Preprocessor {
    pub fn new() -> Self {
        Self::default()
    }

    /// The full-resolution RGB frame of the last [`Preprocessor::run`].
    pub fn rgb(&self) -> &Mat {
        &self.rgb
    }

    /// Converts a raw frame to an owned RGB8 Mat.
    pub fn to_rgb(raw: &RawImage<'_>, dst: &mut Mat) -> Result<(), PreprocessError> {
        let src = Self::borrow(raw)?;
        match raw.encoding {
            Encoding::Rgb8 => src.copy_to(dst)?,
            Encoding::Bgr8 => imgproc::cvt_color(&src, dst, imgproc::COLOR_BGR2RGB, 0)?,
            Encoding::Rgba8 => imgproc::cvt_color(&src, dst, imgproc::COLOR_RGBA2RGB, 0)?,
            Encoding::Bgra8 => imgproc::cvt_color(&src, dst, imgproc::COLOR_BGRA2RGB, 0)?,
            Encoding::Mono8 => imgproc::cvt_color(&src, dst, imgproc::COLOR_GRAY2RGB, 0)?,
        }
        Ok(())
    }

    /// Converts a raw frame straight to an owned 8-bit gray Mat (the
    /// luma of [`Preprocessor::to_rgb`]'s result, without the RGB copy).
    pub fn to_gray(raw: &RawImage<'_>, dst: &mut Mat) -> Result<(), PreprocessError> {
        Self::gray_of(&Self::borrow(raw)?, raw.encoding, dst)
    }

    fn gray_of<M>(src: &M, encoding: Encoding, dst: &mut Mat) -> Result<(), PreprocessError>
    where
        M: MatTraitConst + opencv::core::ToInputArray,
    {
        let code = match encoding {
            Encoding::Rgb8 => imgproc::COLOR_RGB2GRAY,
            Encoding::Bgr8 => imgproc::COLOR_BGR2GRAY,
            Encoding::Rgba8 => imgproc::COLOR_RGBA2GRAY,
            Encoding::Bgra8 => imgproc::COLOR_BGRA2GRAY,
            Encoding::Mono8 => return Ok(src.copy_to(dst)?),
        };
        Ok(imgproc::cvt_color(src, dst, code, 0)?)
    }

    /// Converts the window `(x, y, width, height)` of a raw frame to an
    /// owned 8-bit gray Mat of the window's size, as
    /// [`Preprocessor::to_gray`] converts the whole frame: tracking reads
    /// only the part of the frame around the last print.
    pub fn to_gray_window(
        raw: &RawImage<'_>,
        window: (u32, u32, u32, u32),
        dst: &mut Mat,
    ) -> Result<(), PreprocessError> {
        let (x, y, w, h) = window;
        let inside =
            x.checked_add(w).is_some_and(|r| r <= raw.width) && y.checked_add(h).is_some_and(|b| b <= raw.height);
        if !inside || w == 0 || h == 0 {
            return Err(PreprocessError::OpenCv(format!(
                "window {w}x{h} at ({x}, {y}) is not inside the {}x{} frame",
                raw.width, raw.height
            )));
        }
        let src = Self::borrow(raw)?;
        let rect = opencv::core::Rect::new(x as i32, y as i32, w as i32, h as i32);
        Self::gray_of(&Mat::roi(&src, rect)?, raw.encoding, dst)
    }

    /// The raw frame as a Mat over its own bytes, after validation.
    fn borrow<'a>(raw: &RawImage<'a>) -> Result<opencv::boxed_ref::BoxedRef<'a, Mat>, PreprocessError> {
        raw.validate()?;
        // SAFETY: `validate` checked that `data` holds exactly `height` rows
        // of `step` bytes, each at least a full row. The returned Mat borrows
        // the slice for its lifetime, and OpenCV only reads it as an input.
        let src = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                raw.height as i32,
                raw.width as i32,
                raw.encoding.cv_type(),
                raw.data.as_ptr() as *mut c_void,
                raw.step,
            )?
        };
        Ok(opencv::boxed_ref::BoxedRef::from(src))
    }

    /// Runs the whole pipeline; the result is in `self.tensor`
    /// (3 x height x width floats).
    pub fn run(&mut self, raw: &RawImage<'_>, spec: &InputSpec) -> Result<&[f32], PreprocessError> {
        if spec.width == 0 || spec.height == 0 || !(spec.std.is_finite() && spec.std > 0.0) || !spec.mean.is_finite() {
            return Err(PreprocessError::OpenCv(format!("invalid input spec {spec:?}")));
        }
        let t = Instant::now();
        Self::to_rgb(raw, &mut self.rgb)?;
        self.times.convert_ms = ms(t);

        let t = Instant::now();
        let (width, height) = (self.rgb.cols() as usize, self.rgb.rows() as usize);
        let (out_w, out_h) = (spec.width as usize, spec.height as usize);
        let factor = (area_fast_factor(width, out_w), area_fast_factor(height, out_h));
        if let (Some(fx @ 2..), Some(fy @ 1..=MAX_AREA_ROWS)) = factor {
            let factor = (fx, fy);
            if self.small.rows() != out_h as i32 || self.small.cols() != out_w as i32 || self.small.typ() != CV_8UC3 {
                self.small = Mat::new_rows_cols_with_default(
                    out_h as i32,
                    out_w as i32,
                    CV_8UC3,
                    opencv::core::Scalar::all(0.0),
                )?;
            }
            area_downscale(
                self.rgb.data_bytes()?,
                (width, height),
                factor,
                self.small.data_bytes_mut()?,
                &mut self.column_sums,
            )?;
        } else {
            imgproc::resize(
                &self.rgb,
                &mut self.small,
                Size::new(spec.width as i32, spec.height as i32),
                0.0,
                0.0,
                imgproc::INTER_AREA,
            )?;
        }
        self.times.resize_ms = ms(t);

        let t = Instant::now();
        let source = if spec.equalize {
            imgproc::cvt_color(&self.small, &mut self.ycc, imgproc::COLOR_RGB2YCrCb, 0)?;
            let mut planes = opencv::core::Vector::<Mat>::new();
            opencv::core::split(&self.ycc, &mut planes)?;
            self.luma = planes.get(0)?;
            imgproc::equalize_hist(&self.luma, &mut self.luma_eq)?;
            planes.set(0, self.luma_eq.clone())?;
            opencv::core::merge(&planes, &mut self.ycc)?;
            imgproc::cvt_color(&self.ycc, &mut self.equalized, imgproc::COLOR_YCrCb2RGB, 0)?;
            &self.equalized
        } else {
            &self.small
        };
        self.times.equalize_ms = ms(t);

        let t = Instant::now();
        let bytes = source.data_bytes()?;
        let plane = spec.width as usize * spec.height as usize;
        if bytes.len() != plane * 3 {
            return Err(PreprocessError::OpenCv(format!(
                "unexpected buffer of {} bytes",
                bytes.len()
            )));
        }
        self.tensor.resize(plane * 3, 0.0);
        let scale = 1.0 / (255.0 * spec.std);
        let offset = spec.mean / spec.std;
        let (r, rest) = self.tensor.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, px) in bytes.chunks_exact(3).enumerate() {
            r[i] = px[0] as f32 * scale - offset;
            g[i] = px[1] as f32 * scale - offset;
            b[i] = px[2] as f32 * scale - offset;
        }
        self.times.normalize_ms = ms(t);
        Ok(&self.tensor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(len: usize, seed: u64) -> Vec<u8> {
        let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (x >> 56) as u8
            })
            .collect()
    }

    /// `imgproc::resize` with `INTER_AREA` of a packed RGB8 frame.
    fn opencv_area(data: &[u8], (w, h): (usize, usize), (ow, oh): (usize, usize)) -> Vec<u8> {
        let src = Mat::from_slice(data)
            .unwrap()
            .reshape(3, h as i32)
            .unwrap()
            .try_clone()
            .unwrap();
        assert_eq!(src.cols() as usize, w);
        let mut out = Mat::default();
        imgproc::resize(
            &src,
            &mut out,
            Size::new(ow as i32, oh as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )
        .unwrap();
        out.data_bytes().unwrap().to_vec()
    }

    #[test]
    fn the_area_downscale_gives_opencvs_bytes_at_every_whole_factor() {
        // Noise (every rounding case) and flat runs of 255 (the top end).
        for (i, &((w, h), (fx, fy))) in [
            ((640, 480), (4, 4)),
            ((640, 480), (2, 2)),
            ((96, 72), (3, 3)),
            ((90, 60), (5, 2)),
            ((64, 48), (2, 1)),
            ((64, 48), (4, 1)),
            ((96, 48), (48, 2)),
            ((48, 48), (6, 4)),
            ((32, 24), (8, 8)),
        ]
        .iter()
        .enumerate()
        {
            let mut data = noise(w * h * 3, i as u64);
            for v in data.iter_mut().take(w * 3 * fy) {
                *v = 255;
            }
            let (ow, oh) = (w / fx, h / fy);
            let expected = opencv_area(&data, (w, h), (ow, oh));
            let mut got = vec![0u8; ow * oh * 3];
            area_downscale(&data, (w, h), (fx, fy), &mut got, &mut Vec::new()).unwrap();
            let differing = got.iter().zip(&expected).filter(|(a, b)| a != b).count();
            assert_eq!(
                differing,
                0,
                "{w}x{h} by ({fx}, {fy}): {differing} of {} bytes differ",
                got.len()
            );
        }
    }

    #[test]
    fn factors_opencv_resizes_otherwise_are_left_to_opencv() {
        assert_eq!(area_fast_factor(640, 160), Some(4));
        assert_eq!(area_fast_factor(480, 120), Some(4));
        assert_eq!(area_fast_factor(640, 161), None);
        assert_eq!(area_fast_factor(640, 0), None);
        for f in 1..=48 {
            assert_eq!(area_fast_factor(2 * f, 2), Some(f), "factor {f}");
        }
        // OpenCV's factor 1 / (1 / 49) is not whole in doubles: its
        // general path, whose bytes differ.
        assert_eq!(area_fast_factor(98, 2), None);
        let (w, h, oh) = (98usize, 800usize, 400usize);
        let data = noise(w * h * 3, 9);
        let mut out = vec![0u8; 2 * oh * 3];
        assert!(area_downscale(&data, (w, h), (49, 2), &mut out, &mut Vec::new()).is_err());
        // Through the pipeline such a frame is resized by OpenCV.
        let raw = RawImage {
            width: w as u32,
            height: h as u32,
            step: w * 3,
            encoding: Encoding::Rgb8,
            data: &data,
        };
        let spec = InputSpec {
            width: 2,
            height: oh as u32,
            equalize: false,
            ..InputSpec::default()
        };
        let mut pre = Preprocessor::new();
        pre.run(&raw, &spec).unwrap();
        let expected = opencv_area(&data, (w, h), (2, oh));
        assert_eq!(pre.small.data_bytes().unwrap(), expected);
        // And there OpenCV's bytes are not the blocks' rounded means: the
        // fast path would have given others.
        let mean_of_block = |ox: usize, oy: usize, c: usize| {
            let sum: u32 = (0..2)
                .flat_map(|dy| (0..49).map(move |dx| (dx, dy)))
                .map(|(dx, dy)| data[((2 * oy + dy) * w + 49 * ox + dx) * 3 + c] as u32)
                .sum();
            (sum as f32 * (1.0 / 98.0)).round_ties_even() as u8
        };
        let differing = (0..oh)
            .flat_map(|oy| (0..2).flat_map(move |ox| (0..3).map(move |c| (ox, oy, c))))
            .filter(|&(ox, oy, c)| mean_of_block(ox, oy, c) != expected[(oy * 2 + ox) * 3 + c])
            .count();
        assert!(differing > 0, "OpenCV's general path gave the fast path's bytes");
    }

    #[test]
    fn the_area_downscale_refuses_a_frame_that_is_not_a_whole_multiple() {
        let data = vec![0u8; 30 * 20 * 3];
        let mut out = vec![0u8; 7 * 5 * 3];
        assert!(area_downscale(&data, (30, 20), (4, 4), &mut out, &mut Vec::new()).is_err());
        assert!(area_downscale(&data, (30, 20), (1, 1), &mut out, &mut Vec::new()).is_err());
        let mut short = vec![0u8; 10];
        assert!(area_downscale(&data, (30, 20), (2, 2), &mut short, &mut Vec::new()).is_err());
    }

    fn gradient(width: u32, height: u32, channels: usize) -> Vec<u8> {
        (0..width as usize * height as usize * channels)
            .map(|i| (i * 7 % 251) as u8)
            .collect()
    }

    #[test]
    fn every_encoding_gives_the_same_tensor_for_the_same_picture() {
        let (w, h) = (64, 48);
        let rgb = gradient(w, h, 3);
        let to = |enc: Encoding| -> Vec<u8> {
            rgb.chunks_exact(3)
                .flat_map(|p| match enc {
                    Encoding::Rgb8 => vec![p[0], p[1], p[2]],
                    Encoding::Bgr8 => vec![p[2], p[1], p[0]],
                    Encoding::Rgba8 => vec![p[0], p[1], p[2], 255],
                    Encoding::Bgra8 => vec![p[2], p[1], p[0], 255],
                    Encoding::Mono8 => vec![p[0]],
                })
                .collect()
        };
        let spec = InputSpec {
            width: 32,
            height: 24,
            ..InputSpec::default()
        };
        let mut pre = Preprocessor::new();
        let reference = pre.run(&RawImage::rgb8(w, h, &rgb), &spec).unwrap().to_vec();
        assert_eq!(reference.len(), 3 * 32 * 24);
        for enc in [Encoding::Bgr8, Encoding::Rgba8, Encoding::Bgra8] {
            let data = to(enc);
            let raw = RawImage {
                width: w,
                height: h,
                step: w as usize * enc.channels(),
                encoding: enc,
                data: &data,
            };
            assert_eq!(pre.run(&raw, &spec).unwrap(), &reference[..], "{enc:?}");
        }
        // mono8: the three planes are equal.
        let data = to(Encoding::Mono8);
        let raw = RawImage {
            width: w,
            height: h,
            step: w as usize,
            encoding: Encoding::Mono8,
            data: &data,
        };
        let t = pre.run(&raw, &spec).unwrap();
        let plane = 32 * 24;
        assert_eq!(&t[..plane], &t[plane..2 * plane]);
    }

    #[test]
    fn padded_rows_are_honoured() {
        let (w, h) = (20, 10);
        let rgb = gradient(w, h, 3);
        let step = w as usize * 3 + 4;
        let mut padded = vec![0u8; step * h as usize];
        for y in 0..h as usize {
            padded[y * step..y * step + w as usize * 3]
                .copy_from_slice(&rgb[y * w as usize * 3..(y + 1) * w as usize * 3]);
        }
        let spec = InputSpec {
            width: 10,
            height: 5,
            ..InputSpec::default()
        };
        let mut pre = Preprocessor::new();
        let a = pre.run(&RawImage::rgb8(w, h, &rgb), &spec).unwrap().to_vec();
        let raw = RawImage {
            width: w,
            height: h,
            step,
            encoding: Encoding::Rgb8,
            data: &padded,
        };
        assert_eq!(pre.run(&raw, &spec).unwrap(), &a[..]);
    }

    #[test]
    fn malformed_frames_are_errors() {
        let data = vec![0u8; 100];
        let mut pre = Preprocessor::new();
        let spec = InputSpec::default();
        let zero = RawImage {
            width: 0,
            height: 10,
            step: 0,
            encoding: Encoding::Rgb8,
            data: &data,
        };
        assert!(matches!(pre.run(&zero, &spec), Err(PreprocessError::ZeroSize { .. })));
        let short_step = RawImage {
            width: 10,
            height: 2,
            step: 20,
            encoding: Encoding::Rgb8,
            data: &data,
        };
        assert!(matches!(
            pre.run(&short_step, &spec),
            Err(PreprocessError::BadStep { .. })
        ));
        let truncated = RawImage {
            width: 10,
            height: 10,
            step: 30,
            encoding: Encoding::Rgb8,
            data: &data,
        };
        assert!(matches!(
            pre.run(&truncated, &spec),
            Err(PreprocessError::SizeMismatch {
                got: 100,
                expected: 300
            })
        ));
        // One byte too many is as wrong as one too few.
        let long = vec![0u8; 301];
        let too_long = RawImage {
            data: &long,
            ..truncated
        };
        assert!(matches!(
            pre.run(&too_long, &spec),
            Err(PreprocessError::SizeMismatch { got: 301, .. })
        ));
        assert!(matches!(
            Encoding::parse("yuv422"),
            Err(PreprocessError::UnsupportedEncoding(_))
        ));
        assert_eq!(Encoding::parse("bgr8").unwrap(), Encoding::Bgr8);
    }

    #[test]
    fn uniform_frames_have_no_spread_and_textured_ones_do() {
        for level in [0u8, 128, 255] {
            let flat = vec![level; 64 * 48 * 3];
            assert_eq!(brightness_spread(&RawImage::rgb8(64, 48, &flat)).unwrap(), 0.0);
        }
        let g = gradient(64, 48, 3);
        assert!(brightness_spread(&RawImage::rgb8(64, 48, &g)).unwrap() > 20.0);
        let bgra: Vec<u8> = (0..64 * 48).flat_map(|i| [(i % 64 * 4) as u8, 0, 0, 255]).collect();
        let raw = RawImage {
            width: 64,
            height: 48,
            step: 64 * 4,
            encoding: Encoding::Bgra8,
            data: &bgra,
        };
        assert!(brightness_spread(&raw).unwrap() > 10.0, "alpha is not brightness");
    }

    #[test]
    fn equalization_stretches_a_dim_image() {
        let (w, h) = (64, 48);
        let dim: Vec<u8> = gradient(w, h, 3).iter().map(|v| 60 + v / 8).collect();
        let spec = InputSpec {
            width: 32,
            height: 24,
            ..InputSpec::default()
        };
        let flat = InputSpec {
            equalize: false,
            ..spec
        };
        let mut pre = Preprocessor::new();
        let range = |t: &[f32]| t.iter().cloned().fold(f32::MIN, f32::max) - t.iter().cloned().fold(f32::MAX, f32::min);
        let eq = range(pre.run(&RawImage::rgb8(w, h, &dim), &spec).unwrap());
        let raw = range(pre.run(&RawImage::rgb8(w, h, &dim), &flat).unwrap());
        assert!(eq > 2.0 * raw, "equalized range {eq} vs {raw}");
    }

    #[test]
    fn a_window_converts_as_the_same_part_of_the_whole_frame() {
        use opencv::prelude::*;
        let (w, h) = (64u32, 48u32);
        let rgb = gradient(w, h, 3);
        let raw = RawImage::rgb8(w, h, &rgb);
        let mut whole = Mat::default();
        Preprocessor::to_gray(&raw, &mut whole).unwrap();
        let mut part = Mat::default();
        Preprocessor::to_gray_window(&raw, (16, 8, 40, 32), &mut part).unwrap();
        assert_eq!((part.cols(), part.rows()), (40, 32));
        let (a, b) = (whole.data_bytes().unwrap(), part.data_bytes().unwrap());
        for y in 0..32 {
            for x in 0..40 {
                assert_eq!(b[y * 40 + x], a[(y + 8) * 64 + x + 16], "({x}, {y})");
            }
        }
        // Past the frame's edge, or empty: an error, not a panic.
        assert!(Preprocessor::to_gray_window(&raw, (32, 8, 40, 32), &mut part).is_err());
        assert!(Preprocessor::to_gray_window(&raw, (0, 0, 0, 32), &mut part).is_err());
        assert!(Preprocessor::to_gray_window(&raw, (u32::MAX, 0, 2, 2), &mut part).is_err());
    }
}
