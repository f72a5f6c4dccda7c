//! "Is the target really there?": the four corners a detector reports are
//! only a claim. A network shown noise, a dark room or a poster still
//! answers with four points; the servo must not fly on them. The check maps
//! the known print (a PNG of it, `models/target_print.png`) through the
//! homography the corners define and compares it with the frame by
//! zero-mean normalized cross-correlation (ZNCC), per cell of a grid over
//! the print. ZNCC ignores gain and bias (exposure, a dim room); the median
//! over the cells ignores a corner hidden by an occluder or washed out by a
//! light spot.
//!
//! The median cannot see one or two corners misplaced (the cells at the
//! other corners still match): [`PrintTemplate::displaced_cells`] looks
//! for each cell's content a few samples around where the corners put it.
//!
//! Pure Rust over the driver's buffer (any encoding): about 6,000 bilinear
//! samples a frame for the match and as many for the displacement test,
//! no copy of the image.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2};
use thiserror::Error;

use super::preprocess::RawImage;
use crate::ibvs::Corners;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum VerifyError {
    #[error("print template {path}: {reason}")]
    Template { path: PathBuf, reason: String },
}

/// Where the shipped print lives, relative to the package root.
pub const DEFAULT_TEMPLATE: &str = "models/target_print.png";

/// `models/target_print.png` under the working directory, else under the
/// package folder this binary was built from.
pub fn default_template_path() -> PathBuf {
    let local = PathBuf::from(DEFAULT_TEMPLATE);
    if local.exists() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join(DEFAULT_TEMPLATE)
}

/// Settings of the check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerifyConfig {
    /// The print is compared at this many samples across (and its aspect
    /// ratio down).
    pub samples_across: usize,
    /// Cells of the comparison grid (across, down).
    pub cells: (usize, usize),
    /// The median ZNCC over the textured cells must reach this.
    pub min_score: f64,
    /// The displacement test ([`PrintTemplate::displaced_cells`]) judges a
    /// cell only when at least this share of its samples is seen (in the
    /// image, not hidden by a plain occluder).
    pub displacement_min_seen: f64,
}

impl Default for VerifyConfig {
    /// 32 samples across (coarse enough that corners 2-5 px off still line
    /// the print up), a 6 x 4 grid, median ZNCC >= 0.5 (measured: see the
    /// README, *Safety*), and cells judged for their displacement when at
    /// least half seen. What is left of a cell half under an occluder is
    /// mostly the occluder's rim and shading, whose edges match the print's
    /// content some samples off: at a third seen, the true corners of 3 of
    /// the held-out occlusion world's 265 full views and 1 of the clutter
    /// world's 275 read misplaced (clutter 000254: a dark box with two
    /// shaded faces over a corner, the aligned corners 0.15 px from the
    /// truth), at half 1 and 0; of 1,687 quadrilaterals on the independent
    /// scenes (seed 7000) with one or two corners moved 5-12 px that the
    /// median checks pass, 45.8 % are told instead of 46.4 % (session 27,
    /// a throwaway probe), and none of those scenes' true corners reads
    /// misplaced at either. (The aligner screens its own fits at a third:
    /// see `ALIGNER_DISPLACEMENT_MIN_SEEN`.)
    fn default() -> Self {
        Self {
            samples_across: 32,
            cells: (6, 4),
            min_score: 0.5,
            displacement_min_seen: 0.5,
        }
    }
}

/// The print, resampled to the comparison grid, in brightness 0..255.
#[derive(Debug, Clone, PartialEq)]
pub struct PrintTemplate {
    width: usize,
    height: usize,
    gray: Vec<f64>,
    /// The samples of the print blurred by each of [`BLUR_SAMPLES`]: a
    /// blurred frame is compared with a print blurred as much (only where
    /// the alignment placed the corners, see
    /// [`PrintTemplate::check_exact_and_interior`]).
    blurred: Vec<Vec<f64>>,
    /// [`sharpness`] of the sharp print's samples, then of each blurred
    /// variant's.
    sharpness: Vec<f64>,
    config: VerifyConfig,
    /// Cells whose print has texture enough to correlate.
    cells: Vec<Cell>,
    /// Each of [`PrintTemplate::cells`]' sample indices (the groups of
    /// [`robust_light`]).
    cell_samples: Vec<Vec<usize>>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

/// The homography that maps the unit square's corners (0,0), (1,0), (1,1),
/// (0,1) onto `corners` (the print's TL, TR, BR, BL); `None` if degenerate.
pub fn square_to_quad(corners: &Corners) -> Option<Matrix3<f64>> {
    let square = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].map(|(u, v)| Point2::new(u, v));
    crate::ibvs::depth::homography_from_points(&square, corners).ok()
}

fn apply(h: &Matrix3<f64>, u: f64, v: f64) -> Option<Point2<f64>> {
    let p = h * nalgebra::Vector3::new(u, v, 1.0);
    (p.z.abs() > 1e-12).then(|| Point2::new(p.x / p.z, p.y / p.z))
}

/// Bilinear brightness (mean of the colour channels) at a pixel position;
/// `None` outside the image. Inlined: the verification reads some 10,000
/// a frame, and a call each (with its spills) was a third of their cost.
#[inline(always)]
fn brightness_at(raw: &RawImage<'_>, x: f64, y: f64) -> Option<f64> {
    let (w, h) = (raw.width as f64, raw.height as f64);
    if !(x >= 0.0 && y >= 0.0 && x <= w - 1.0 && y <= h - 1.0) {
        return None;
    }
    let channels = raw.encoding.channels();
    let colour = channels.min(3);
    // Truncation is the floor here (both are at least 0), and inline:
    // `f64::floor` is a call on the baseline x86-64 target.
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = (
        (x0 + 1).min(raw.width as usize - 1),
        (y0 + 1).min(raw.height as usize - 1),
    );
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    // The channels' sum, an exact integer, divided once at the end: the
    // verification reads some 12,000 of these per frame, and a division
    // per pixel (and a loop over its channels) was most of their cost
    // (`perf annotate`).
    // Three channels inside the image (the common case): the four pixels
    // as two runs of six bytes, two bounds checks instead of four.
    if colour == 3 && channels == 3 && x1 == x0 + 1 && y1 == y0 + 1 {
        let i = y0 * raw.step + x0 * 3;
        if let (Some(&[r0, g0, b0, r1, g1, b1]), Some(&[r2, g2, b2, r3, g3, b3])) =
            (raw.data.get(i..i + 6), raw.data.get(i + raw.step..i + raw.step + 6))
        {
            let sum = |r: u8, g: u8, b: u8| f64::from(u16::from(r) + u16::from(g) + u16::from(b));
            let top = sum(r0, g0, b0) * (1.0 - fx) + sum(r1, g1, b1) * fx;
            let bottom = sum(r2, g2, b2) * (1.0 - fx) + sum(r3, g3, b3) * fx;
            // A product, not a division: a division's latency was most of
            // the read's time (`perf annotate`).
            return Some((top * (1.0 - fy) + bottom * fy) * (1.0 / 3.0));
        }
    }
    let px = |xx: usize, yy: usize| -> f64 {
        let i = yy * raw.step + xx * channels;
        match raw.data.get(i..i + colour) {
            Some(&[r, g, b]) => f64::from(u16::from(r) + u16::from(g) + u16::from(b)),
            Some(p) => f64::from(p.iter().map(|c| u32::from(*c)).sum::<u32>()),
            None => 0.0,
        }
    };
    let top = px(x0, y0) * (1.0 - fx) + px(x1, y0) * fx;
    let bottom = px(x0, y1) * (1.0 - fx) + px(x1, y1) * fx;
    Some((top * (1.0 - fy) + bottom * fy) / colour as f64)
}

/// Gaussian blurs, in the template's samples, of the print's variants.
const BLUR_SAMPLES: [f64; 4] = [0.5, 1.0, 1.5, 2.5];

/// A verdict against a blurred print needs at least this inside score ...
const BLURRED_MIN_INTERIOR: f64 = 0.6;

/// ... and this lead of its score over the best turn.
const BLURRED_MIN_LEAD: f64 = 0.35;

/// A blurred print judged on its inside alone needs at least this inside
/// score ...
const BLURRED_INSIDE_ONLY_MIN: f64 = 0.85;

/// ... and this lead over the inside score of every turn.
const BLURRED_INSIDE_ONLY_LEAD: f64 = 0.5;

/// Whether a verdict against a blurred print, with its inside score,
/// clears the blurred bars: it passes, its inside reaches
/// [`BLURRED_MIN_INTERIOR`] (and the caller's `min_interior`), and it leads
/// the turns by [`BLURRED_MIN_LEAD`].
fn clears_blurred_bars((verdict, interior): &(Verdict, f64), min_interior: f64) -> bool {
    verdict.passes()
        && *interior >= BLURRED_MIN_INTERIOR.max(min_interior)
        && verdict.score >= verdict.turned + BLURRED_MIN_LEAD
}

/// How sharp a grid of samples is, whatever its gain: the mean absolute
/// difference of neighbouring samples over their standard deviation (both
/// over the finite samples). Blur lowers it; brightness and contrast do
/// not change it.
pub(crate) fn sharpness(values: &[f64], width: usize) -> f64 {
    let (mut diff, mut pairs) = (0.0, 0.0);
    for (k, v) in values.iter().enumerate().filter(|(_, v)| v.is_finite()) {
        for n in [k + 1, k + width] {
            if (n != k + 1 || n % width != 0) && n < values.len() && values[n].is_finite() {
                diff += (v - values[n]).abs();
                pairs += 1.0;
            }
        }
    }
    let seen: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let n = seen.len() as f64;
    let mean = seen.iter().sum::<f64>() / n;
    let std = (seen.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
    if pairs == 0.0 || std.is_nan() || std <= 0.0 {
        return f64::NAN;
    }
    diff / pairs / std
}

/// A verdict needs at least this many cells seen: the median of a few
/// cells of noise reaches 0.5 by chance (a proptest found one with 3).
const MIN_SEEN_CELLS: usize = 6;

/// A frame cell whose brightness varies less than this (grey levels) is
/// flat.
const FLAT_STD: f64 = 1.0;

/// The corners in the order of the print turned by `k` quarters (the
/// turns a verdict must beat).
fn turned_by(corners: &Corners, k: usize) -> Corners {
    [0, 1, 2, 3].map(|i| corners[(i + k) % 4])
}

/// ZNCC of two patches; `None` when the frame's patch is flat.
fn zncc(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len() as f64;
    if a.len() != b.len() || a.len() < 8 {
        return None;
    }
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (da, db) = (x - ma, y - mb);
        sab += da * db;
        saa += da * da;
        sbb += db * db;
    }
    // A flat patch of the frame (washed out by a light spot, behind a
    // plain occluder) shows nothing of the print: not evidence either way.
    if saa < 1e-9 || sbb < n * FLAT_STD * FLAT_STD {
        return None;
    }
    Some(sab / (saa * sbb).sqrt())
}

/// The image area, px², that cell `c` of a `w` x `h` grid covers under `h`.
fn cell_footprint(homography: &Matrix3<f64>, c: &Cell, w: usize, h: usize) -> f64 {
    let (w, h) = (w as f64, h as f64);
    let quad = [(c.x0, c.y0), (c.x1, c.y0), (c.x1, c.y1), (c.x0, c.y1)]
        .map(|(x, y)| apply(homography, x as f64 / w, y as f64 / h).unwrap_or(Point2::origin()));
    crate::ibvs::features::signed_area(&quad).abs()
}

impl PrintTemplate {
    /// Resamples an RGB8 print (tightly packed) by area averaging, in the
    /// brightness the servo reads the driver's buffer with (the mean of
    /// the colour channels).
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8], config: VerifyConfig) -> Result<Self, String> {
        Self::from_rgb_as(width, height, rgb, config, |p| {
            (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0
        })
    }

    /// [`PrintTemplate::from_rgb`] with the brightness of a pixel as
    /// `brightness` reads it (the aligner's frames are luma).
    pub(crate) fn from_rgb_as(
        width: u32,
        height: u32,
        rgb: &[u8],
        config: VerifyConfig,
        brightness: impl Fn(&[u8]) -> f64,
    ) -> Result<Self, String> {
        if width < 8 || height < 8 || rgb.len() != width as usize * height as usize * 3 {
            return Err(format!("{width}x{height} print with {} bytes", rgb.len()));
        }
        if config.samples_across < 8 || config.cells.0 == 0 || config.cells.1 == 0 {
            return Err(format!("invalid verification settings {config:?}"));
        }
        let tw = config.samples_across;
        let th = ((tw as f64 * height as f64 / width as f64).round() as usize).max(4);
        let (sx, sy) = (width as f64 / tw as f64, height as f64 / th as f64);
        let mut gray = vec![0.0; tw * th];
        for ty in 0..th {
            for tx in 0..tw {
                let (x0, x1) = (
                    (tx as f64 * sx) as usize,
                    (((tx + 1) as f64 * sx) as usize).min(width as usize),
                );
                let (y0, y1) = (
                    (ty as f64 * sy) as usize,
                    (((ty + 1) as f64 * sy) as usize).min(height as usize),
                );
                let (mut sum, mut n) = (0.0, 0.0);
                for y in y0..y1.max(y0 + 1) {
                    for x in x0..x1.max(x0 + 1) {
                        let i = (y * width as usize + x) * 3;
                        sum += brightness(&rgb[i..i + 3]);
                        n += 1.0;
                    }
                }
                gray[ty * tw + tx] = sum / n;
            }
        }
        let blurred = BLUR_SAMPLES
            .iter()
            .map(|sigma| crate::perception::align::gaussian_blur(&gray, tw, th, *sigma))
            .collect();
        let sharpness = std::iter::once(&gray)
            .chain(&blurred)
            .map(|v: &Vec<f64>| sharpness(v, tw))
            .collect();
        let mut template = Self {
            width: tw,
            height: th,
            gray,
            blurred,
            sharpness,
            config,
            cells: Vec::new(),
            cell_samples: Vec::new(),
        };
        template.cells = template.textured_cells();
        template.cell_samples = template
            .cells
            .iter()
            .map(|c| {
                (c.y0..c.y1)
                    .flat_map(|y| (c.x0..c.x1).map(move |x| y * tw + x))
                    .collect()
            })
            .collect();
        if template.cells.len() < MIN_SEEN_CELLS {
            return Err(format!(
                "the print has {} textured cells, fewer than {MIN_SEEN_CELLS}: too plain to verify against",
                template.cells.len()
            ));
        }
        Ok(template)
    }

    /// Loads a PNG or JPEG of the print.
    pub fn load(path: &Path, config: VerifyConfig) -> Result<Self, VerifyError> {
        let err = |reason: String| VerifyError::Template {
            path: path.to_path_buf(),
            reason,
        };
        let img = image::open(path).map_err(|e| err(e.to_string()))?.to_rgb8();
        Self::from_rgb(img.width(), img.height(), img.as_raw(), config).map_err(err)
    }

    fn textured_cells(&self) -> Vec<Cell> {
        let (cx, cy) = self.config.cells;
        let mut out = Vec::new();
        for j in 0..cy {
            for i in 0..cx {
                let cell = Cell {
                    x0: i * self.width / cx,
                    x1: (i + 1) * self.width / cx,
                    y0: j * self.height / cy,
                    y1: (j + 1) * self.height / cy,
                };
                let values: Vec<f64> = (cell.y0..cell.y1)
                    .flat_map(|y| (cell.x0..cell.x1).map(move |x| (x, y)))
                    .map(|(x, y)| self.gray[y * self.width + x])
                    .collect();
                let n = values.len() as f64;
                let mean = values.iter().sum::<f64>() / n;
                let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
                if var.sqrt() > 8.0 {
                    out.push(cell);
                }
            }
        }
        out
    }

    pub fn min_score(&self) -> f64 {
        self.config.min_score
    }

    /// The median ZNCC between the print mapped onto `corners` and the
    /// frame, over the print's textured cells that the frame does not show
    /// flat (saturated, or hidden by something plain); a cell outside the
    /// image scores 0. Fewer than half the cells seen (a uniform frame, a
    /// print mostly washed out) scores 0: not verified.
    pub fn score(&self, raw: &RawImage<'_>, corners: &Corners) -> f64 {
        self.score_sampled(raw, corners, &[0.25, 0.75])
    }

    /// [`PrintTemplate::score`] against the print's samples `print`, with
    /// one sample per grid point: enough to tell a turned print, at a
    /// quarter of the cost.
    fn quick_score_against(&self, print: &[f64], raw: &RawImage<'_>, corners: &Corners) -> f64 {
        self.sample(raw, corners, &[0.5])
            .map_or(0.0, |(h, frame)| self.cell_score_against(print, &h, &frame, 0))
    }

    /// Each grid sample averages the frame at `sub` x `sub` points of its
    /// footprint, as the template's samples average the print's pixels.
    fn score_sampled(&self, raw: &RawImage<'_>, corners: &Corners, sub: &[f64]) -> f64 {
        let Some((h, frame)) = self.sample(raw, corners, sub) else {
            return 0.0;
        };
        self.median_cell_score(&h, &frame)
    }

    /// ZNCC of the whole print against the frame at `corners`: smooth in
    /// the corners, the objective of [`PrintTemplate::align`].
    fn global_score(&self, raw: &RawImage<'_>, corners: &Corners) -> f64 {
        let Some((_, frame)) = self.sample(raw, corners, &[0.25, 0.75]) else {
            return f64::NEG_INFINITY;
        };
        let (a, b): (Vec<f64>, Vec<f64>) = self
            .gray
            .iter()
            .zip(&frame)
            .filter(|(_, f)| f.is_finite())
            .map(|(g, f)| (*g, *f))
            .unzip();
        zncc(&a, &b).unwrap_or(f64::NEG_INFINITY)
    }

    /// The frame at the template's grid points under the homography of
    /// `corners` (NaN outside the image); `None` for a quadrilateral that
    /// is not convex, or too small to give each sample a pixel of its own
    /// (a few pixels of anything correlate with anything).
    fn sample(&self, raw: &RawImage<'_>, corners: &Corners, sub: &[f64]) -> Option<(Matrix3<f64>, Vec<f64>)> {
        self.sample_grid(corners, 0, sub, |x, y| brightness_at(raw, x, y))
    }

    /// [`PrintTemplate::sample`] on the template's grid extended by
    /// `margin` samples on each side (beyond the print), in a frame whose
    /// brightness at a pixel position `brightness` gives (`None` outside
    /// it).
    fn sample_grid(
        &self,
        corners: &Corners,
        margin: usize,
        sub: &[f64],
        brightness: impl Fn(f64, f64) -> Option<f64>,
    ) -> Option<(Matrix3<f64>, Vec<f64>)> {
        let area = crate::ibvs::features::signed_area(corners).abs();
        if !crate::ibvs::features::is_convex(corners) || area < (self.width * self.height) as f64 {
            return None;
        }
        let h = square_to_quad(corners)?;
        let (w, ht) = (self.width + 2 * margin, self.height + 2 * margin);
        let mut frame = vec![f64::NAN; w * ht];
        let full = (sub.len() * sub.len()) as f64;
        // The print's u of every column's sub-samples, and per row the part
        // of the homography's image that depends on v alone: a sub-sample
        // then costs three products and one division, not a 3x3 product
        // and three divisions (the verification maps some 10,000 a frame).
        let (inv_w, inv_h) = (1.0 / self.width as f64, 1.0 / self.height as f64);
        let us: Vec<f64> = (0..w)
            .flat_map(|ex| sub.iter().map(move |dx| (ex as f64 - margin as f64 + dx) * inv_w))
            .collect();
        let mut rows: Vec<[f64; 3]> = Vec::with_capacity(sub.len());
        for ey in 0..ht {
            rows.clear();
            rows.extend(sub.iter().map(|dy| {
                let v = (ey as f64 - margin as f64 + dy) * inv_h;
                [
                    h[(0, 1)] * v + h[(0, 2)],
                    h[(1, 1)] * v + h[(1, 2)],
                    h[(2, 1)] * v + h[(2, 2)],
                ]
            }));
            for ex in 0..w {
                let (mut sum, mut n) = (0.0, 0.0);
                for row in &rows {
                    for &u in &us[ex * sub.len()..(ex + 1) * sub.len()] {
                        let z = h[(2, 0)] * u + row[2];
                        if z.abs() <= 1e-12 {
                            continue;
                        }
                        let iz = 1.0 / z;
                        let (x, y) = ((h[(0, 0)] * u + row[0]) * iz, (h[(1, 0)] * u + row[1]) * iz);
                        if let Some(b) = brightness(x, y) {
                            sum += b;
                            n += 1.0;
                        }
                    }
                }
                if n == full {
                    frame[ey * w + ex] = sum / n;
                }
            }
        }
        Some((h, frame))
    }

    /// [`PrintTemplate::score`] without the print's outermost ring of
    /// samples (its dark border and where it meets the wall). A card of
    /// any colour on a wall of another has an outline the border's cells
    /// correlate with, and a blank card's inside is flat, so left out: its
    /// outline alone passes the plain score. Inside the ring only the
    /// print's own content counts.
    pub fn interior_score(&self, raw: &RawImage<'_>, corners: &Corners) -> f64 {
        let Some((h, frame)) = self.sample(raw, corners, &[0.25, 0.75]) else {
            return 0.0;
        };
        self.cell_score(&h, &frame, 1)
    }

    /// The median ZNCC over the seen textured cells (see [`PrintTemplate::score`]).
    fn median_cell_score(&self, h: &Matrix3<f64>, frame: &[f64]) -> f64 {
        self.cell_score(h, frame, 0)
    }

    fn cell_score(&self, h: &Matrix3<f64>, frame: &[f64], ring: usize) -> f64 {
        self.cell_score_against(&self.gray, h, frame, ring)
    }

    /// [`PrintTemplate::median_cell_score`] without the outermost `ring`
    /// samples on each side.
    /// [`PrintTemplate::cell_score`] against the print's samples `print`
    /// (sharp or blurred).
    fn cell_score_against(&self, print: &[f64], h: &Matrix3<f64>, frame: &[f64], ring: usize) -> f64 {
        let inside = |x: usize, y: usize| x >= ring && y >= ring && x + ring < self.width && y + ring < self.height;
        // One pair of buffers for every cell: the verification scores the
        // cells four to six times a frame, and a pair of growing vectors
        // per cell was most of its allocations (`perf` of `make latency`).
        let largest = self
            .cells
            .iter()
            .map(|c| (c.x1 - c.x0) * (c.y1 - c.y0))
            .max()
            .unwrap_or(0);
        let (mut a, mut b) = (Vec::with_capacity(largest), Vec::with_capacity(largest));
        let mut scores: Vec<f64> = Vec::with_capacity(self.cells.len());
        for c in &self.cells {
            a.clear();
            b.clear();
            let mut cell_samples = 0;
            for y in c.y0..c.y1 {
                for x in c.x0..c.x1 {
                    if !inside(x, y) {
                        continue;
                    }
                    cell_samples += 1;
                    let f = frame[y * self.width + x];
                    if f.is_finite() {
                        a.push(print[y * self.width + x]);
                        b.push(f);
                    }
                }
            }
            let score = if a.len() < cell_samples / 2 {
                // Mostly outside the image: counts against.
                Some(0.0)
            } else if cell_footprint(h, c, self.width, self.height) < ((c.x1 - c.x0) * (c.y1 - c.y0)) as f64 {
                // A cell squeezed into fewer pixels than it has samples (a
                // sliver of a quadrilateral) holds too few independent
                // pixels to correlate: it counts against.
                Some(0.0)
            } else {
                zncc(&a, &b)
            };
            scores.extend(score);
        }
        if scores.len() * 2 < self.cells.len() || scores.len() < MIN_SEEN_CELLS {
            return 0.0;
        }
        scores.sort_by(|a, b| a.total_cmp(b));
        scores[scores.len() / 2]
    }
}

/// The bars of [`PrintTemplate::check_occluded`]: the median cell ZNCC
/// with what a plain occluder hides left out, its lead over the print's
/// turns scored the same way, the inside's score and the cells scored.
const OCCLUDED_MIN_SCORE: f64 = 0.7;
const OCCLUDED_MIN_LEAD: f64 = 0.25;
const OCCLUDED_MIN_INTERIOR: f64 = 0.5;
const OCCLUDED_MIN_CELLS: usize = 6;
/// A cell with less than this share of its samples seen is left out.
const OCCLUDED_MIN_CELL_SEEN: f64 = 0.7;

/// The residuals' 30 % quantile, as a normal spread: 1 / 0.385.
const QUANTILE_TO_SCALE: f64 = 1.0 / 0.385;

/// The residual of a frame sample `f` against its print sample `p` under
/// the light `(gain, bias)`, in the print's grey levels: `f / gain - bias /
/// gain - p`, with a product by 1 / gain in place of a division per sample.
fn residual_under((gain, bias): (f64, f64)) -> impl Fn(f64, f64) -> f64 {
    let (ig, bg) = (1.0 / gain, bias / gain);
    move |f, p| f * ig - bg - p
}

/// [`robust_light`]'s cost of the light `(gain, bias)`: the residuals'
/// ([`residual_under`]) `quantile`-th smallest magnitude as a spread;
/// infinite without samples. `buffer` is scratch.
fn lower_quantile(frame: &[f64], print: &[f64], light: (f64, f64), quantile: usize, buffer: &mut Vec<f64>) -> f64 {
    let residual = residual_under(light);
    buffer.clear();
    buffer.extend(frame.iter().zip(print).map(|(f, p)| residual(*f, *p).abs()));
    if buffer.is_empty() {
        return f64::INFINITY;
    }
    *buffer.select_nth_unstable_by(quantile, |a, b| a.total_cmp(b)).1 * QUANTILE_TO_SCALE
}

/// The light `(gain, bias)` of `frame = gain * print + bias` over the
/// finite pairs, robust to a plain occluder over half of them: the best of
/// a plain fit over all and over each of `groups` (by the residuals'
/// lower quantile), refitted twice under Tukey weights.
fn robust_light(print: &[f64], frame: &[f64], groups: &[Vec<usize>]) -> (f64, f64) {
    let fit = |idx: &mut dyn Iterator<Item = (usize, f64)>| -> (f64, f64) {
        let (mut w, mut t, mut i, mut tt, mut ti) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (k, wk) in idx {
            let (a, b) = (print[k], frame[k]);
            w += wk;
            t += wk * a;
            i += wk * b;
            tt += wk * a * a;
            ti += wk * a * b;
        }
        let var = tt * w - t * t;
        if w < 8.0 || var.abs() < 1e-9 {
            return (f64::NAN, f64::NAN);
        }
        let g = (ti * w - t * i) / var;
        (g, (i - g * t) / w)
    };
    let seen: Vec<usize> = (0..frame.len()).filter(|k| frame[*k].is_finite()).collect();
    // The seen pairs side by side, so that the residual passes (26 to 28
    // of them over every seen sample) run in vectors, with a product by
    // 1 / gain in place of a division per sample.
    let (ps, fs): (Vec<f64>, Vec<f64>) = seen.iter().map(|&k| (print[k], frame[k])).unzip();
    let quantile = seen.len() * 3 / 10;
    let mut buffer = Vec::with_capacity(seen.len());
    let mut best = (f64::INFINITY, (f64::NAN, f64::NAN));
    let candidates = std::iter::once(fit(&mut seen.iter().map(|&k| (k, 1.0)))).chain(
        groups
            .iter()
            .map(|g| fit(&mut g.iter().copied().filter(|k| frame[*k].is_finite()).map(|k| (k, 1.0)))),
    );
    for light in candidates.collect::<Vec<_>>() {
        if !(light.0.is_finite() && light.0 > 0.0) {
            continue;
        }
        // A light whose residuals' lower quantile cannot beat the best
        // one's: fewer than `quantile + 1` of them under it (each scaled
        // as the quantile is, so the test is exact). Skipped without the
        // selection: most of the 25 lights are.
        if best.0.is_finite() {
            let residual = residual_under(light);
            let under = fs
                .iter()
                .zip(&ps)
                .filter(|(f, p)| residual(**f, **p).abs() * QUANTILE_TO_SCALE < best.0)
                .count();
            if under <= quantile {
                continue;
            }
        }
        let cost = lower_quantile(&fs, &ps, light, quantile, &mut buffer);
        if cost < best.0 {
            best = (cost, light);
        }
    }
    let mut light = best.1;
    for _ in 0..2 {
        if !(light.0.is_finite() && light.0 > 0.0) {
            break;
        }
        let scale = lower_quantile(&fs, &ps, light, quantile, &mut buffer).max(2.0);
        let residual = residual_under(light);
        let ic = 1.0 / (4.685 * scale);
        let next = fit(&mut seen.iter().zip(fs.iter().zip(&ps)).filter_map(|(&k, (f, p))| {
            let u = residual(*f, *p) * ic;
            (u.abs() < 1.0).then_some((k, (1.0 - u * u) * (1.0 - u * u)))
        }));
        if !(next.0.is_finite() && next.0 > 0.0) {
            break;
        }
        light = next;
    }
    light
}

impl PrintTemplate {
    /// The samples of `frame` (at the template's grid) a plain occluder
    /// hides from the print's samples `print`, under the frame's light
    /// fitted robustly over the cells ([`robust_light`],
    /// [`crate::perception::align::hidden_by_flat`]).
    fn hidden_by_occluder(&self, print: &[f64], frame: &[f64]) -> Vec<bool> {
        let light = robust_light(print, frame, &self.cell_samples);
        crate::perception::align::hidden_by_flat(frame, print, self.width, light)
    }

    /// The median ZNCC over the textured cells against the print's samples
    /// `print`, with the samples a plain occluder hides
    /// ([`crate::perception::align::hidden_by_flat`]) and the outermost
    /// `ring` left out; a cell mostly hidden or outside the image is
    /// skipped (no evidence either way), as is one flat in the frame.
    /// Returns the score and the cells scored (0 and 0 for an unseen or
    /// too small print).
    fn occluded_cell_score(&self, print: &[f64], h: &Matrix3<f64>, frame: &[f64], ring: usize) -> (f64, usize) {
        let hidden = self.hidden_by_occluder(print, frame);
        let inside = |x: usize, y: usize| x >= ring && y >= ring && x + ring < self.width && y + ring < self.height;
        let mut scores = Vec::new();
        for c in &self.cells {
            if cell_footprint(h, c, self.width, self.height) < ((c.x1 - c.x0) * (c.y1 - c.y0)) as f64 {
                return (0.0, 0);
            }
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let mut samples = 0;
            for y in c.y0..c.y1 {
                for x in c.x0..c.x1 {
                    if !inside(x, y) {
                        continue;
                    }
                    samples += 1;
                    let k = y * self.width + x;
                    if frame[k].is_finite() && !hidden[k] {
                        a.push(print[k]);
                        b.push(frame[k]);
                    }
                }
            }
            if samples == 0 || (a.len() as f64) < OCCLUDED_MIN_CELL_SEEN * samples as f64 {
                continue;
            }
            if let Some(z) = zncc(&a, &b) {
                scores.push(z);
            }
        }
        if scores.is_empty() {
            return (0.0, 0);
        }
        scores.sort_by(|a, b| a.total_cmp(b));
        (scores[scores.len() / 2], scores.len())
    }

    /// Whether the frame shows the print at `corners` (aligned corners)
    /// with a plain occluder over part of it: the occluded cell score
    /// ([`PrintTemplate::occluded_cell_score`]) of at least
    /// [`OCCLUDED_MIN_SCORE`] over at least [`OCCLUDED_MIN_CELLS`] cells,
    /// a lead of [`OCCLUDED_MIN_LEAD`] over each turn of the print scored
    /// the same way, and an inside (without the outer ring) of at least
    /// [`OCCLUDED_MIN_INTERIOR`] over at least 3 cells. Against the
    /// sharp print only. Returns the verdict and the inside's score.
    pub fn check_occluded(&self, raw: &RawImage<'_>, corners: &Corners) -> (Verdict, f64) {
        let failed = |score: f64| {
            (
                Verdict {
                    score,
                    turned: f64::NAN,
                    min_score: OCCLUDED_MIN_SCORE,
                },
                0.0,
            )
        };
        let Some((h, frame)) = self.sample(raw, corners, &[0.25, 0.75]) else {
            return failed(0.0);
        };
        let (score, cells) = self.occluded_cell_score(&self.gray, &h, &frame, 0);
        if score < OCCLUDED_MIN_SCORE || cells < OCCLUDED_MIN_CELLS {
            return failed(score);
        }
        let (interior, inner_cells) = self.occluded_cell_score(&self.gray, &h, &frame, 1);
        let mut turned = f64::NEG_INFINITY;
        for k in 1..4 {
            let c = turned_by(corners, k);
            let t = match self.sample(raw, &c, &[0.5]) {
                Some((ht, ft)) => self.occluded_cell_score(&self.gray, &ht, &ft, 0).0,
                None => 0.0,
            };
            turned = turned.max(t);
        }
        let lead_ok = score >= turned + OCCLUDED_MIN_LEAD;
        let inside_ok = interior >= OCCLUDED_MIN_INTERIOR && inner_cells >= 3;
        (
            Verdict {
                score,
                // A lead or an inside short of the bars fails the verdict.
                turned: if lead_ok && inside_ok { turned } else { score },
                min_score: OCCLUDED_MIN_SCORE,
            },
            interior,
        )
    }
}

/// How far, in template samples, [`PrintTemplate::displaced_cells`]
/// looks for a cell's content around where the corners put it.
const DISPLACEMENT_REACH: usize = 6;
/// A cell is displaced when, moved by [`DISPLACEMENT_MIN_SHIFT`] samples
/// or more, it matches the frame at least this well ...
const DISPLACED_MIN_ZNCC: f64 = 0.7;
/// ... and by this much better than where the corners put it.
const DISPLACED_MIN_GAIN: f64 = 0.3;
/// Moves of less than this many samples are the alignment's own
/// imprecision (and a blurred frame's), not a displacement.
const DISPLACEMENT_MIN_SHIFT: isize = 2;

/// The corners are misplaced from this many displaced cells that agree
/// with a neighbour ([`Displacement::coherent`]), or from one more
/// displaced at all. On the independent scenes' true corners (280 frames,
/// seed 7000, the 42 evaluation photographs) none is: at most 2 coherent
/// cells (an occluder's edge) and 3 displaced (noise, the print's repeated
/// bars); nor 3 of the occlusion world's 265 held-out full views (its box's
/// shaded faces). Of 4,049 quadrilaterals with one or two corners moved
/// 5-12 px that the median checks pass on those scenes, 58 % are told
/// (50-63 % per category; 88 % without the peak test of
/// [`PEAK_MIN_DROP`], which then refused 33 of the 265 occlusion views).
const MISPLACED_MIN_CELLS: usize = 3;

/// The frame beyond the displacement test's search, for the peak's
/// flanks: the margin of its sampled grid, in template samples.
const DISPLACEMENT_MARGIN: usize = DISPLACEMENT_REACH + PEAK_FLANK as usize;

/// The outcome of [`PrintTemplate::displaced_cells`] (nothing judged: the
/// default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Displacement {
    /// Cells whose content the frame shows clearly elsewhere.
    pub displaced: usize,
    /// Cells that could be judged (textured, seen over their reach).
    pub judged: usize,
    /// Displaced cells with a displaced neighbour moved alike.
    pub coherent: usize,
}

impl Displacement {
    /// Whether the frame shows enough of the print elsewhere than where
    /// the corners put it to call them misplaced.
    pub fn misplaced(&self) -> bool {
        self.coherent >= MISPLACED_MIN_CELLS || self.displaced > MISPLACED_MIN_CELLS
    }
}

impl PrintTemplate {
    /// Whether the print's content sits where `corners` put it, cell by
    /// cell: a cell is displaced when the frame shows its content clearly
    /// better a few samples away ([`DISPLACED_MIN_ZNCC`],
    /// [`DISPLACED_MIN_GAIN`]) than where the corners put it. The median
    /// of the cells, the other checks' measure, cannot see one or two
    /// corners misplaced: the cells near the other corners still match
    /// (one or two corners moved 5-12 px on the independent scenes'
    /// prints passed 25-36 % of the time), and a side of the print put
    /// over a plain wall reads as a plain occluder. An occluder does not
    /// show the print a few samples away; a misplaced corner does.
    pub fn displaced_cells(&self, raw: &RawImage<'_>, corners: &Corners) -> Displacement {
        self.displaced_cells_with(corners, |x, y| brightness_at(raw, x, y))
    }

    /// [`PrintTemplate::displaced_cells`] in a frame whose brightness at a
    /// pixel position `brightness` gives (`None` outside it).
    pub(crate) fn displaced_cells_with(
        &self,
        corners: &Corners,
        brightness: impl Fn(f64, f64) -> Option<f64>,
    ) -> Displacement {
        match self.sample_extended(corners, brightness) {
            Some((_, extended, core)) => self.displaced_in(&extended, &core),
            None => Displacement::default(),
        }
    }

    /// [`PrintTemplate::displaced_cells`] on the frame sampled at the
    /// template's grid extended by [`DISPLACEMENT_MARGIN`] (`frame`) and
    /// at the grid itself (`core`, the same samples).
    fn displaced_in(&self, frame: &[f64], core: &[f64]) -> Displacement {
        let m = DISPLACEMENT_MARGIN;
        let ew = self.width + 2 * m;
        // What a plain occluder hides where the corners put the print is
        // no evidence either way, there or moved: its edge would otherwise
        // pull the cells along it off it, all alike.
        let hidden = self.hidden_by_occluder(&self.gray, core);
        let mut moved: Vec<(f64, f64, (isize, isize))> = Vec::new();
        let (mut a, mut seen) = (Vec::new(), Vec::new());
        let mut judged = 0;
        for c in &self.cells {
            if !self.centred_cell(c, core, &hidden, &mut a, &mut seen) {
                continue;
            }
            let saa: f64 = a.iter().map(|v| v * v).sum();
            if saa < 1e-9 {
                continue;
            }
            let matches = CellMatches::new(frame, ew, &seen, &a, saa);
            let Some(here) = matches.at(0, 0) else { continue };
            let here = here.unwrap_or(0.0);
            let reach = DISPLACEMENT_REACH as isize;
            let mut best = f64::NEG_INFINITY;
            let mut best_at = (0, 0);
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    if dx.abs().max(dy.abs()) < DISPLACEMENT_MIN_SHIFT {
                        continue;
                    }
                    if let Some(Some(z)) = matches.at(dx, dy) {
                        if z > best {
                            best = z;
                            best_at = (dx, dy);
                        }
                    }
                }
            }
            judged += 1;
            // Content that pins the move (the print's corners, bars, the
            // leaf) matches at a peak; an edge (an occluder's outline, a
            // straight border) matches along a ridge, wherever it lies.
            let f = PEAK_FLANK;
            let peaked = [(f, 0), (-f, 0), (0, f), (0, -f)].iter().all(|(ex, ey)| {
                matches
                    .at(best_at.0 + ex, best_at.1 + ey)
                    .flatten()
                    .map_or(true, |z| z <= best - PEAK_MIN_DROP)
            });
            if best >= DISPLACED_MIN_ZNCC && best >= here + DISPLACED_MIN_GAIN && peaked {
                moved.push(((c.x0 + c.x1) as f64 / 2.0, (c.y0 + c.y1) as f64 / 2.0, best_at));
            }
        }
        self.displacement_of(judged, &moved)
    }

    /// The print's samples of cell `c` that the frame shows (`core` finite,
    /// not `hidden`), centred, into `a`, and their indices in the extended
    /// grid into `seen`; false when too few are seen to judge the cell.
    fn centred_cell(&self, c: &Cell, core: &[f64], hidden: &[bool], a: &mut Vec<f64>, seen: &mut Vec<usize>) -> bool {
        let m = DISPLACEMENT_MARGIN;
        let ew = self.width + 2 * m;
        a.clear();
        seen.clear();
        for y in c.y0..c.y1 {
            for x in c.x0..c.x1 {
                let k = y * self.width + x;
                if core[k].is_finite() && !hidden[k] {
                    a.push(self.gray[k]);
                    seen.push((y + m) * ew + x + m);
                }
            }
        }
        let size = (c.x1 - c.x0) * (c.y1 - c.y0);
        if (seen.len() as f64) < self.config.displacement_min_seen * size as f64 || seen.len() < 8 {
            return false;
        }
        // The print's samples centred once: each move then costs one
        // pass of three sums over the frame's samples.
        let n = a.len() as f64;
        let mean = a.iter().sum::<f64>() / n;
        a.iter_mut().for_each(|v| *v -= mean);
        true
    }

    /// The outcome from the cells judged and the moves of the displaced
    /// ones (at their centres, in template samples).
    fn displacement_of(&self, judged: usize, moved: &[(f64, f64, (isize, isize))]) -> Displacement {
        // A misplaced corner moves the cells around it alike; chance
        // matches (the print's repeated bars, an occluder's texture) point
        // anywhere.
        let (cw, ch) = (
            self.width as f64 / self.config.cells.0 as f64,
            self.height as f64 / self.config.cells.1 as f64,
        );
        let coherent = moved
            .iter()
            .enumerate()
            .filter(|(k, (x, y, (dx, dy)))| {
                moved.iter().enumerate().any(|(j, (x2, y2, (dx2, dy2)))| {
                    j != *k
                        && (x - x2).abs() <= 1.5 * cw
                        && (y - y2).abs() <= 1.5 * ch
                        && (dx - dx2).abs() <= COHERENT_SHIFT
                        && (dy - dy2).abs() <= COHERENT_SHIFT
                })
            })
            .count();
        Displacement {
            displaced: moved.len(),
            judged,
            coherent,
        }
    }
}

/// Moves of the search, along each axis, and the lanes they are summed in
/// (one more: an even count, for two-wide vectors; the extra lane, a move
/// of `reach + 1`, lies inside the grid's margin and is not read).
const SHIFTS: usize = 2 * DISPLACEMENT_REACH + 1;
const SHIFT_LANES: usize = SHIFTS + 1;

/// One cell's ZNCC against the frame at every move of the displacement
/// test's search, summed for all horizontal moves of a row at once: each
/// of the cell's samples reads one contiguous run of the frame's row (13
/// sums a vector each instead of 13 scattered reads). Each move's sums
/// run over the cell's samples in the same order as a move summed alone,
/// so every ZNCC is the same number, bit for bit.
struct CellMatches<'a> {
    frame: &'a [f64],
    width: usize,
    seen: &'a [usize],
    a: &'a [f64],
    saa: f64,
    /// By vertical, then horizontal move, `-reach..=reach`.
    table: [[Option<Option<f64>>; SHIFTS]; SHIFTS],
}

impl<'a> CellMatches<'a> {
    /// `frame`: the extended grid, `width` samples wide; `seen`: the
    /// cell's samples' indices in it; `a`: the print's samples there,
    /// centred; `saa`: their sum of squares.
    fn new(frame: &'a [f64], width: usize, seen: &'a [usize], a: &'a [f64], saa: f64) -> Self {
        let reach = DISPLACEMENT_REACH as isize;
        let mut table = [[None; SHIFTS]; SHIFTS];
        let n = a.len() as f64;
        for (row, dy) in (-reach..=reach).enumerate() {
            // Two passes of 8 and 6 lanes: three sums of each fit the
            // vector registers (all 14 at once spill).
            let first = dy * width as isize - reach;
            let (sb, sbb, sab) = lane_sums::<8>(frame, seen, a, first);
            let (sb2, sbb2, sab2) = lane_sums::<{ SHIFT_LANES - 8 }>(frame, seen, a, first + 8);
            for (col, entry) in table[row].iter_mut().enumerate() {
                *entry = if col < 8 {
                    zncc_of_sums(n, saa, sb[col], sbb[col], sab[col])
                } else {
                    zncc_of_sums(n, saa, sb2[col - 8], sbb2[col - 8], sab2[col - 8])
                };
            }
        }
        Self {
            frame,
            width,
            seen,
            a,
            saa,
            table,
        }
    }

    /// The ZNCC of the cell moved by (dx, dy): `None` where the moved cell
    /// leaves the image, `Some(None)` where the frame is flat there.
    fn at(&self, dx: isize, dy: isize) -> Option<Option<f64>> {
        let reach = DISPLACEMENT_REACH as isize;
        if dx.abs() <= reach && dy.abs() <= reach {
            return self.table[(dy + reach) as usize][(dx + reach) as usize];
        }
        // A peak's flank beyond the search: summed alone (one lane).
        let ([sb], [sbb], [sab]) = lane_sums::<1>(self.frame, self.seen, self.a, dy * self.width as isize + dx);
        zncc_of_sums(self.a.len() as f64, self.saa, sb, sbb, sab)
    }
}

/// The sums of the frame's samples, their squares and their products with
/// `a`, over the samples `seen`, moved by `offset + j` for each lane `j`;
/// NaN where a move reads outside `frame` (never, by the grid's margin).
#[inline(always)]
fn lane_sums<const L: usize>(
    frame: &[f64],
    seen: &[usize],
    a: &[f64],
    offset: isize,
) -> ([f64; L], [f64; L], [f64; L]) {
    let (mut sb, mut sbb, mut sab) = ([0.0f64; L], [0.0f64; L], [0.0f64; L]);
    for (k, ta) in seen.iter().zip(a) {
        let run = usize::try_from(*k as isize + offset)
            .ok()
            .and_then(|s| frame.get(s..s + L))
            .and_then(|r| <&[f64; L]>::try_from(r).ok());
        let run = run.unwrap_or(&[f64::NAN; L]);
        for j in 0..L {
            let v = run[j];
            sb[j] += v;
            sbb[j] += v * v;
            sab[j] += ta * v;
        }
    }
    (sb, sbb, sab)
}

/// The ZNCC of `n` centred print samples (sum of squares `saa`) with frame
/// samples of sum `sb` and sum of squares `sbb`, their products summing to
/// `sab`: `None` for a NaN among the frame's (outside the image),
/// `Some(None)` where the frame is flat.
fn zncc_of_sums(n: f64, saa: f64, sb: f64, sbb: f64, sab: f64) -> Option<Option<f64>> {
    // NaN (outside the image) spreads to the sums.
    let var = sbb - sb * sb / n;
    var.is_finite()
        .then(|| (var >= n * FLAT_STD * FLAT_STD).then(|| sab / (saa * var).sqrt()))
}

/// A displaced cell's match must fall by [`PEAK_MIN_DROP`] this many
/// samples away from its best move, along both axes.
const PEAK_FLANK: isize = 2;
const PEAK_MIN_DROP: f64 = 0.1;

/// Two neighbouring displaced cells agree when their moves differ by at
/// most this many samples along each axis.
const COHERENT_SHIFT: isize = 2;

/// The verdict on one frame's corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// [`PrintTemplate::best_score`] in the corners' order.
    pub score: f64,
    /// The best [`PrintTemplate::score`] of the three other corner orders
    /// (the print turned by a quarter, a half, three quarters); NaN when
    /// `score` fails on its own.
    pub turned: f64,
    pub min_score: f64,
}

impl Verdict {
    /// The print is there, and the right way up: the median cell matches,
    /// and no turn of the corners matches better (the median alone cannot
    /// see the print's small asymmetric corner).
    pub fn passes(&self) -> bool {
        self.score >= self.min_score && self.turned.is_finite() && self.score > self.turned
    }
}

impl PrintTemplate {
    /// Whether the frame shows the print at `corners`, in their order
    /// (with the small search of [`PrintTemplate::best_score`]).
    pub fn check(&self, raw: &RawImage<'_>, corners: &Corners) -> Verdict {
        self.verdict(raw, corners, self.best_score(raw, corners))
    }

    /// [`PrintTemplate::check`] without the search (for many candidates).
    pub fn check_exact(&self, raw: &RawImage<'_>, corners: &Corners) -> Verdict {
        self.verdict(raw, corners, self.score(raw, corners))
    }

    /// [`PrintTemplate::check_exact`] and [`PrintTemplate::interior_score`]
    /// from one sampling of the frame (every aligned frame needs both).
    ///
    /// A frame the sharp print does not confirm is judged once more
    /// against the print blurred as much as the frame is there (its turns
    /// included): a frame blurred by a few pixels scores under 0.5 against
    /// the sharp print where the alignment placed it exactly. The blur is
    /// read from the frame's own [`sharpness`], not chosen by the score
    /// over all the blurs (a blurred print correlates better with anything
    /// smooth): only the nearest and, since noise makes a frame look
    /// sharper than it is, the one a step blurrier compete, and a
    /// blurred verdict must be clear: an inside score of at least
    /// [`BLURRED_MIN_INTERIOR`] and a lead of [`BLURRED_MIN_LEAD`] over the
    /// turns. Blurred prints in the held-out renders have insides of 0.77
    /// and more and leads of 0.43 and more; the posters and look-alikes a
    /// blurred print let through (4-10 of 1080 independent frames without
    /// the print) had insides of 0.16-0.72 or leads of 0.05-0.28, and one
    /// poster of 2160 (seed 8000) an inside of 0.80 with a lead of 0.31:
    /// under heavy blur the turns correlate too, and only a clear lead
    /// confirms the print's orientation. Only for corners the print was
    /// aligned to.
    ///
    /// The sharp print's verdict is kept when it passes with an inside
    /// score of at least `min_interior` (the caller's bar), else the
    /// blurred one's when it clears the bars above, else the sharp one's.
    pub fn check_exact_and_interior(&self, raw: &RawImage<'_>, corners: &Corners, min_interior: f64) -> (Verdict, f64) {
        let sampled = self.sample(raw, corners, &[0.25, 0.75]);
        self.check_exact_and_interior_from(
            raw,
            corners,
            sampled.as_ref().map(|(h, f)| (h, f.as_slice())),
            min_interior,
        )
    }

    /// [`PrintTemplate::check_exact_and_interior`] and
    /// [`PrintTemplate::displaced_cells`] of one aligned quadrilateral from
    /// one sampling of the frame (the displacement test's grid holds the
    /// check's): what the servo runs on every aligned frame.
    pub fn check_aligned(
        &self,
        raw: &RawImage<'_>,
        corners: &Corners,
        min_interior: f64,
    ) -> (Verdict, f64, Displacement) {
        let Some((h, extended, core)) = self.sample_extended(corners, |x, y| brightness_at(raw, x, y)) else {
            let (verdict, interior) = self.check_exact_and_interior_from(raw, corners, None, min_interior);
            return (verdict, interior, Displacement::default());
        };
        let (verdict, interior) = self.check_exact_and_interior_from(raw, corners, Some((&h, &core)), min_interior);
        (verdict, interior, self.displaced_in(&extended, &core))
    }

    /// [`PrintTemplate::check`] and, where the corners' own score passes
    /// (no search needed), [`PrintTemplate::displaced_cells`] from the same
    /// sampling of the frame: what the servo runs on a detection it may fly
    /// on as it is.
    pub fn check_with_displacement(&self, raw: &RawImage<'_>, corners: &Corners) -> (Verdict, Option<Displacement>) {
        if let Some((h, extended, core)) = self.sample_extended(corners, |x, y| brightness_at(raw, x, y)) {
            let first = self.median_cell_score(&h, &core);
            if first >= self.config.min_score {
                return (
                    self.verdict(raw, corners, first),
                    Some(self.displaced_in(&extended, &core)),
                );
            }
        }
        (self.check(raw, corners), None)
    }

    /// The frame at the template's grid extended by
    /// [`DISPLACEMENT_MARGIN`], and the grid's own samples cut from it.
    /// In a frame whose brightness at a pixel position `brightness` gives.
    fn sample_extended(
        &self,
        corners: &Corners,
        brightness: impl Fn(f64, f64) -> Option<f64>,
    ) -> Option<(Matrix3<f64>, Vec<f64>, Vec<f64>)> {
        let m = DISPLACEMENT_MARGIN;
        let (h, extended) = self.sample_grid(corners, m, &[0.25, 0.75], brightness)?;
        let ew = self.width + 2 * m;
        let core: Vec<f64> = (0..self.height)
            .flat_map(|y| (0..self.width).map(move |x| (x, y)))
            .map(|(x, y)| extended[(y + m) * ew + x + m])
            .collect();
        Some((h, extended, core))
    }

    /// [`PrintTemplate::check_exact_and_interior`] on the frame sampled at
    /// the template's grid (`None`: the quadrilateral cannot be sampled).
    fn check_exact_and_interior_from(
        &self,
        raw: &RawImage<'_>,
        corners: &Corners,
        sampled: Option<(&Matrix3<f64>, &[f64])>,
        min_interior: f64,
    ) -> (Verdict, f64) {
        let Some((h, frame)) = sampled else {
            return (self.verdict(raw, corners, 0.0), 0.0);
        };
        let sharp = self.verdict(raw, corners, self.cell_score(h, frame, 0));
        let sharp_interior = self.cell_score(h, frame, 1);
        if sharp.passes() && sharp_interior >= min_interior {
            return (sharp, sharp_interior);
        }
        let nearest = self.nearest_blur(frame);
        // A frame that reads as sharp is judged against the sharp print
        // alone.
        let Some(print) = nearest.checked_sub(1).and_then(|k| self.blurred.get(k)) else {
            return (sharp, sharp_interior);
        };
        // Noise only ever makes a frame look sharper than its blur (it
        // adds to the neighbours' differences): the print blurred one step
        // more than the nearest competes too, under the same bars. A noisy
        // frame blurred by a pixel (sharpness 0.38, between the 0.5 and
        // 1.0 px prints' 0.46 and 0.29) scores 0.62 inside 0.57 against
        // the nearest and 0.82 inside 0.83 against the next.
        let at_nearest = self.judged_against(print, raw, corners, h, frame);
        let one_more = self
            .blurred
            .get(nearest)
            .map(|p| self.judged_against(p, raw, corners, h, frame));
        let confirmed = std::iter::once(at_nearest)
            .chain(one_more)
            .filter(|judged| clears_blurred_bars(judged, min_interior))
            .max_by(|a, b| a.0.score.total_cmp(&b.0.score));
        if let Some(confirmed) = confirmed {
            return confirmed;
        }
        let interior = at_nearest.1;
        // A small print blurred by about its border's width: the border
        // runs into the wall, which the blurred print cannot know (it is
        // blurred on its own), so the outer cells mismatch and the plain
        // score stays under its bar (0.16-0.49 on the held-out renders'
        // 45-px prints, whose insides score 0.92-0.94 against the turns'
        // 0.09-0.15). Judged on the inside alone then, by a wide margin
        // over the inside of every turn.
        if interior >= BLURRED_INSIDE_ONLY_MIN.max(min_interior) {
            let turned = (1..4)
                .map(|k| {
                    let turn = turned_by(corners, k);
                    self.sample(raw, &turn, &[0.25, 0.75])
                        .map_or(f64::NEG_INFINITY, |(h, frame)| {
                            self.cell_score_against(print, &h, &frame, 1)
                        })
                })
                .fold(f64::NEG_INFINITY, f64::max);
            if interior >= turned + BLURRED_INSIDE_ONLY_LEAD {
                let verdict = Verdict {
                    score: interior,
                    turned,
                    min_score: self.config.min_score,
                };
                return (verdict, interior);
            }
        }
        (sharp, sharp_interior)
    }

    /// The verdict and the inside score of the frame's samples `frame` at
    /// `corners` (homography `h`) against the print's samples `print`.
    fn judged_against(
        &self,
        print: &[f64],
        raw: &RawImage<'_>,
        corners: &Corners,
        h: &Matrix3<f64>,
        frame: &[f64],
    ) -> (Verdict, f64) {
        let verdict = self.verdict_against(print, raw, corners, self.cell_score_against(print, h, frame, 0));
        (verdict, self.cell_score_against(print, h, frame, 1))
    }

    /// The print variant (0 sharp, `k` the blur `BLUR_SAMPLES[k - 1]`)
    /// whose [`sharpness`] is nearest, by ratio, the frame's samples'
    /// `frame` (the template's grid).
    fn nearest_blur(&self, frame: &[f64]) -> usize {
        let seen = sharpness(frame, self.width);
        let mut nearest = (0, f64::INFINITY);
        for (k, s) in self.sharpness.iter().enumerate() {
            let distance = (s / seen).ln().abs();
            if distance < nearest.1 {
                nearest = (k, distance);
            }
        }
        nearest.0
    }

    fn verdict(&self, raw: &RawImage<'_>, corners: &Corners, score: f64) -> Verdict {
        self.verdict_against(&self.gray, raw, corners, score)
    }

    /// The verdict with the turns scored against the print's samples
    /// `print` (sharp or blurred, as the score was).
    fn verdict_against(&self, print: &[f64], raw: &RawImage<'_>, corners: &Corners, score: f64) -> Verdict {
        // The turns only matter for a score that passes on its own (a
        // failing one is not checked against them: NaN).
        let turned = if score >= self.config.min_score {
            (1..4)
                .map(|k| self.quick_score_against(print, raw, &turned_by(corners, k)))
                .fold(f64::NEG_INFINITY, f64::max)
        } else {
            f64::NAN
        };
        Verdict {
            score,
            turned,
            min_score: self.config.min_score,
        }
    }

    /// Aligns the print to the frame from `corners`: coordinate ascent of
    /// the whole print's ZNCC over the eight corner coordinates, in steps of 4, 2, 1 and
    /// 0.5 px, no corner moving more than `max_shift_px` from where it
    /// started. It needs no contrast at the print's border: the whole
    /// print's appearance pulls the corners into place (a network's corners
    /// 2-6 px inside a print on brick, say). Returns the corners and their
    /// score.
    pub fn align(&self, raw: &RawImage<'_>, corners: &Corners, max_shift_px: f64) -> (Corners, f64) {
        let mut best = *corners;
        let mut best_score = self.global_score(raw, &best);
        for step in [4.0, 2.0, 1.0, 0.5] {
            for _pass in 0..3 {
                let mut improved = false;
                for i in 0..4 {
                    for (dx, dy) in [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)] {
                        let mut c = best;
                        c[i] += nalgebra::Vector2::new(dx, dy);
                        if (c[i] - corners[i]).norm() > max_shift_px {
                            continue;
                        }
                        let s = self.global_score(raw, &c);
                        if s > best_score + 1e-5 {
                            best = c;
                            best_score = s;
                            improved = true;
                        }
                    }
                }
                if !improved {
                    break;
                }
            }
        }
        (best, self.score(raw, &best))
    }

    /// [`PrintTemplate::score`] at `corners`, and, if that falls short, the
    /// best over the quadrilateral scaled by up to 4 % about its centre and
    /// shifted by up to 2 px: a detector whose corners sit a few pixels
    /// inside a distant print (an edge taken on the wrong side of the
    /// border) still shows the print, which the law can fly to. A frame
    /// without the print gains nothing from the search (the tests measure
    /// it).
    pub fn best_score(&self, raw: &RawImage<'_>, corners: &Corners) -> f64 {
        let first = self.score(raw, corners);
        if first >= self.config.min_score {
            return first;
        }
        let centre = corners.iter().fold(nalgebra::Vector2::zeros(), |s, p| s + p.coords) / 4.0;
        let mut best = first;
        for scale in [1.02, 1.04, 0.98, 0.96] {
            for (dx, dy) in [(0.0, 0.0), (2.0, 0.0), (-2.0, 0.0), (0.0, 2.0), (0.0, -2.0)] {
                let moved = corners
                    .map(|p| Point2::from(centre + (p.coords - centre) * scale + nalgebra::Vector2::new(dx, dy)));
                best = best.max(self.score(raw, &moved));
                if best >= self.config.min_score {
                    return best;
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A small asymmetric "print": blobs of brightness with a dark block
    /// top-left.
    fn print() -> (u32, u32, Vec<u8>) {
        let (w, h) = (120u32, 80u32);
        let mut rgb = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f64 / 9.0, y as f64 / 7.0);
                let v = if x < 30 && y < 30 {
                    20
                } else {
                    (130.0 + 90.0 * (fx.sin() * fy.cos() + 0.3 * (fx * 0.37 + fy * 1.3).sin()).clamp(-1.0, 1.0)) as u8
                };
                rgb.extend_from_slice(&[v, v / 2, 255 - v]);
            }
        }
        (w, h, rgb)
    }

    /// The print pasted axis-aligned into a grey frame at (x0, y0), scale k.
    fn frame_with_print(k: f64, x0: f64, y0: f64, gain: f64, bias: f64) -> (Vec<u8>, Corners) {
        let (w, h, rgb) = print();
        let (fw, fh) = (320usize, 240usize);
        let mut out = vec![128u8; fw * fh * 3];
        for y in 0..fh {
            for x in 0..fw {
                let (u, v) = ((x as f64 - x0) / k, (y as f64 - y0) / k);
                if u >= 0.0 && v >= 0.0 && (u as u32) < w && (v as u32) < h {
                    let i = (v as usize * w as usize + u as usize) * 3;
                    for c in 0..3 {
                        out[(y * fw + x) * 3 + c] = (rgb[i + c] as f64 * gain + bias).clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
        let (pw, ph) = (w as f64 * k, h as f64 * k);
        let corners = [
            Point2::new(x0, y0),
            Point2::new(x0 + pw, y0),
            Point2::new(x0 + pw, y0 + ph),
            Point2::new(x0, y0 + ph),
        ];
        (out, corners)
    }

    #[test]
    fn alignment_pulls_corners_that_are_off_into_place() {
        let (w, h, rgb) = print();
        let t = PrintTemplate::from_rgb(w, h, &rgb, VerifyConfig::default()).unwrap();
        let (frame, truth) = frame_with_print(1.5, 60.0, 40.0, 1.0, 0.0);
        let raw = RawImage::rgb8(320, 240, &frame);
        // Every corner 4 px inside the print, and one 3 px along.
        let mut off =
            [(4.0, 4.0), (-4.0, 4.0), (-4.0, -4.0), (4.0, -4.0)].map(|(dx, dy)| nalgebra::Vector2::new(dx, dy));
        off[1].x += 3.0;
        let start: Corners = [0, 1, 2, 3].map(|i| truth[i] + off[i]);
        let (aligned, score) = t.align(&raw, &start, 8.0);
        let before: f64 = (0..4).map(|i| (start[i] - truth[i]).norm()).sum::<f64>() / 4.0;
        let after: f64 = (0..4).map(|i| (aligned[i] - truth[i]).norm()).sum::<f64>() / 4.0;
        assert!(after < 1.5 && after < before / 3.0, "{before:.2} px -> {after:.2} px");
        assert!(score > t.score(&raw, &start), "{score}");
        // It never wanders further than allowed.
        let (bounded, _) = t.align(&raw, &start, 2.0);
        assert!((0..4).all(|i| (bounded[i] - start[i]).norm() <= 2.0 + 1e-9));
    }

    #[test]
    fn the_homography_maps_the_square_onto_the_quad() {
        let q = [
            Point2::new(10.0, 20.0),
            Point2::new(200.0, 35.0),
            Point2::new(180.0, 150.0),
            Point2::new(25.0, 120.0),
        ];
        let h = square_to_quad(&q).unwrap();
        for ((u, v), p) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].iter().zip(q.iter()) {
            assert!((apply(&h, *u, *v).unwrap() - p).norm() < 1e-9);
        }
        assert!(square_to_quad(&[Point2::new(1.0, 1.0); 4]).is_none());
    }

    #[test]
    fn the_print_where_the_corners_say_scores_high_even_dimmed_and_elsewhere_low() {
        let (w, h, rgb) = print();
        let t = PrintTemplate::from_rgb(w, h, &rgb, VerifyConfig::default()).unwrap();
        let (frame, corners) = frame_with_print(1.5, 60.0, 40.0, 1.0, 0.0);
        let raw = RawImage::rgb8(320, 240, &frame);
        let good = t.score(&raw, &corners);
        assert!(good > 0.9, "{good}");
        // A dark room: a fifth of the light and an offset.
        let (dim, _) = frame_with_print(1.5, 60.0, 40.0, 0.2, 10.0);
        let dim_score = t.score(&RawImage::rgb8(320, 240, &dim), &corners);
        assert!(dim_score > 0.8, "{dim_score}");
        // The same corners on a frame without the print, or rotated by a
        // quarter turn (the order would be wrong).
        let grey = vec![128u8; 320 * 240 * 3];
        assert!(t.score(&RawImage::rgb8(320, 240, &grey), &corners) < 0.1);
        assert!(t.check(&raw, &corners).passes());
        assert!(!t.check(&RawImage::rgb8(320, 240, &grey), &corners).passes());
        for k in 1..4 {
            let turned = turned_by(&corners, k);
            let v = t.check(&raw, &turned);
            assert!(!v.passes(), "turned by {k} quarters: {v:?}");
        }
    }

    fn shipped() -> &'static PrintTemplate {
        static T: std::sync::OnceLock<PrintTemplate> = std::sync::OnceLock::new();
        T.get_or_init(|| PrintTemplate::load(&default_template_path(), VerifyConfig::default()).unwrap())
    }

    #[test]
    fn a_blurred_print_is_judged_against_a_print_blurred_as_much() {
        use crate::image::RgbImage;
        use rand::SeedableRng;
        let img = image::open(default_template_path()).unwrap().to_rgb8();
        let print = RgbImage {
            width: img.width(),
            height: img.height(),
            data: img.into_raw(),
        };
        // A distant print (32 px across), smeared by 5 px of motion, with
        // sensor noise: the sharp print scores it 0.34.
        let (cx, cy, half) = (320.0, 240.0, 16.0);
        let corners = [
            (cx - half, cy - half * 0.66),
            (cx + half, cy - half * 0.64),
            (cx + half * 0.98, cy + half * 0.68),
            (cx - half * 1.01, cy + half * 0.66),
        ]
        .map(|(x, y)| Point2::new(x, y));
        let mut frame = RgbImage::new(640, 480);
        for px in frame.data.chunks_exact_mut(3) {
            px.copy_from_slice(&[90, 130, 110]);
        }
        crate::dataset::scenes::warp_onto(&mut frame, &print, &corners, 4, 1.0);
        crate::dataset::augment::motion_blur(&mut frame, 5, 0.7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        crate::dataset::augment::gaussian_noise(&mut frame, 5.0, &mut rng);
        let raw = RawImage::rgb8(640, 480, &frame.data);
        let t = shipped();
        let sharp = t.check_exact(&raw, &corners);
        assert!(!sharp.passes(), "the sharp print alone rejects it: {sharp:?}");
        let (verdict, interior) = t.check_exact_and_interior(&raw, &corners, 0.25);
        assert!(
            clears_blurred_bars(&(verdict, interior), 0.0),
            "{verdict:?}, inside {interior}"
        );
        // The same frame with the corners a quarter turn round, or where
        // the print is not, still fails.
        let turned = [1, 2, 3, 0].map(|i| corners[i]);
        assert!(!t.check_exact_and_interior(&raw, &turned, 0.25).0.passes());
        let elsewhere = corners.map(|p| p + nalgebra::Vector2::new(-200.0, 150.0));
        assert!(!t.check_exact_and_interior(&raw, &elsewhere, 0.25).0.passes());
    }

    #[test]
    fn a_small_print_blurred_past_its_border_is_judged_on_its_inside() {
        use crate::dataset::{generate_sample, DatasetConfig};
        use crate::plant::WorldKind;
        // Held-out renders of the markers world (`deep_ibvs dataset --seed
        // 913 --worlds markers`, frames 20 and 40): 45-px prints at about
        // 3 m, out of focus, that the servo rejected where the alignment put
        // them (0.1-0.6 px from the truth) before this rule.
        let config = DatasetConfig {
            worlds: vec![WorldKind::Markers],
            ..DatasetConfig::default()
        };
        let t = shipped();
        let aligner = crate::perception::align::PrintAligner::load(
            &default_template_path(),
            crate::perception::align::AlignConfig::default(),
        )
        .unwrap();
        for index in [20, 40] {
            let sample = generate_sample(&config, 913, index).unwrap();
            let raw = RawImage::rgb8(sample.image.width, sample.image.height, &sample.image.data);
            let gray: Vec<u8> = sample
                .image
                .data
                .chunks_exact(3)
                .map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).round() as u8)
                .collect();
            let view = crate::perception::refine::GrayView {
                width: 640,
                height: 480,
                data: &gray,
            };
            let aligned = aligner
                .align(&crate::perception::align::GrayPyramid::new(view, 4), &sample.corners)
                .unwrap();
            let corners = aligned.corners;
            let off = (0..4)
                .map(|i| (corners[i] - sample.corners[i]).norm())
                .fold(0.0, f64::max);
            assert!(off < 1.0, "frame {index}: aligned {off:.2} px from the truth");
            let (h, samples) = t.sample(&raw, &corners, &[0.25, 0.75]).unwrap();
            let nearest = t.nearest_blur(&samples);
            assert!(nearest > 0, "frame {index} reads as blurred");
            // The case: neither the sharp print nor the print blurred as
            // much confirms it by the rules before.
            assert!(!t.check_exact(&raw, &corners).passes(), "frame {index}: sharp");
            let (whole, inside) = t.judged_against(&t.blurred[nearest - 1], &raw, &corners, &h, &samples);
            assert!(
                !clears_blurred_bars(&(whole, inside), 0.0),
                "frame {index}: the print blurred as much confirms it already: {whole:?}, inside {inside:.2}"
            );
            let (verdict, interior) = t.check_exact_and_interior(&raw, &corners, 0.25);
            assert!(
                verdict.passes()
                    && interior >= BLURRED_INSIDE_ONLY_MIN
                    && interior >= verdict.turned + BLURRED_INSIDE_ONLY_LEAD,
                "frame {index}: {verdict:?}, inside {interior}"
            );
            // Turned a quarter, or where the print is not: still rejected.
            let turned = [1, 2, 3, 0].map(|i| corners[i]);
            assert!(
                !t.check_exact_and_interior(&raw, &turned, 0.25).0.passes(),
                "frame {index} turned"
            );
            let elsewhere = corners.map(|p| p + nalgebra::Vector2::new(-200.0, -150.0));
            assert!(
                !t.check_exact_and_interior(&raw, &elsewhere, 0.25).0.passes(),
                "frame {index} elsewhere"
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
        /// Smooth noise (blurred, so that a blurred print could match it)
        /// with random quadrilaterals never passes the aligned check.
        #[test]
        fn blurred_noise_never_passes_as_an_aligned_print(seed in any::<u64>(), q in proptest::array::uniform8(0.0f64..320.0), radius in 0usize..4) {
            use rand::{Rng, SeedableRng};
            let t = shipped();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut noise = crate::image::RgbImage::new(320, 240);
            for v in noise.data.iter_mut() {
                *v = rng.gen();
            }
            crate::dataset::augment::box_blur(&mut noise, radius);
            let corners = [0, 1, 2, 3].map(|i| Point2::new(q[2 * i], q[2 * i + 1] * 0.75));
            let (v, interior) = t.check_exact_and_interior(&RawImage::rgb8(320, 240, &noise.data), &corners, 0.25);
            prop_assert!(!(v.passes() && interior >= 0.25), "{:?} inside {}", v, interior);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 1024, ..ProptestConfig::default() })]
        /// Random noise frames with random quadrilaterals never pass.
        #[test]
        fn noise_never_passes(seed in any::<u64>(), q in proptest::array::uniform8(0.0f64..320.0)) {
            use rand::{Rng, SeedableRng};
            // The shipped print, the one the servo checks against.
            let t = shipped();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let noise: Vec<u8> = (0..320 * 240 * 3).map(|_| rng.gen()).collect();
            let corners = [0, 1, 2, 3].map(|i| Point2::new(q[2 * i], q[2 * i + 1] * 0.75));
            let v = t.check(&RawImage::rgb8(320, 240, &noise), &corners);
            prop_assert!(!v.passes(), "{:?}", v);
        }
    }

    #[test]
    fn the_inside_tells_the_print_from_a_blank_cards_outline() {
        let (w, h, rgb) = print();
        let t = PrintTemplate::from_rgb(w, h, &rgb, VerifyConfig::default()).unwrap();
        let (frame, corners) = frame_with_print(2.0, 40.0, 30.0, 1.0, 0.0);
        let raw = RawImage::rgb8(320, 240, &frame);
        assert!(t.interior_score(&raw, &corners) > 0.9);
        // A white card of the print's size on a blue wall: its edge cells
        // correlate with the print's outer samples, its inside is flat.
        let mut card = vec![0u8; 320 * 240 * 3];
        for (i, px) in card.chunks_exact_mut(3).enumerate() {
            let (x, y) = ((i % 320) as f64, (i / 320) as f64);
            let inside = (40.0..280.0).contains(&x) && (30.0..190.0).contains(&y);
            px.copy_from_slice(if inside { &[250, 250, 246] } else { &[70, 80, 200] });
        }
        let raw = RawImage::rgb8(320, 240, &card);
        assert!(
            t.interior_score(&raw, &corners) < 0.1,
            "{}",
            t.interior_score(&raw, &corners)
        );
    }

    /// The shipped print, about `across` px wide, on a plain dark wall of
    /// noise, and its corners.
    fn small_dark_print(across: f64) -> (crate::image::RgbImage, Corners) {
        use rand::SeedableRng;
        let print = crate::cli::detect::load_rgb(&default_template_path()).unwrap();
        let (cx, cy, half) = (300.0, 200.0, across / 2.0);
        let corners = [
            (cx - half, cy - half * 0.64),
            (cx + half, cy - half * 0.70),
            (cx + half * 1.02, cy + half * 0.66),
            (cx - half * 0.97, cy + half * 0.68),
        ]
        .map(|(x, y)| Point2::new(x, y));
        let mut frame = crate::image::RgbImage::new(640, 480);
        for px in frame.data.chunks_exact_mut(3) {
            px.copy_from_slice(&[40, 36, 30]);
        }
        crate::dataset::scenes::warp_onto(&mut frame, &print, &corners, 4, 1.0);
        for v in frame.data.iter_mut() {
            *v = (*v as f64 * 0.3) as u8;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        crate::dataset::augment::gaussian_noise(&mut frame, 2.0, &mut rng);
        (frame, corners)
    }

    /// The checks the servo applies to aligned corners, before the
    /// displacement test.
    fn median_checks_pass(t: &PrintTemplate, raw: &RawImage<'_>, c: &Corners) -> bool {
        let (v, inside) = t.check_exact_and_interior(raw, c, 0.25);
        (v.passes() && inside >= 0.25) || t.check_occluded(raw, c).0.passes()
    }

    /// The servo's one sampling for an aligned frame gives what the check
    /// and the displacement test give on their own, to the bit: the
    /// displacement test's grid holds the check's samples.
    #[test]
    fn one_sampling_for_the_check_and_the_displacement_test_changes_neither() {
        use rand::{Rng, SeedableRng};
        let t = shipped();
        let (frame, truth) = small_dark_print(60.0);
        let raw = RawImage::rgb8(640, 480, &frame.data);
        let bits = |v: &Verdict, i: f64| {
            [
                v.score.to_bits(),
                v.turned.to_bits(),
                v.min_score.to_bits(),
                i.to_bits(),
            ]
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut judged = 0;
        for n in 0..60 {
            let mut c = truth;
            if n > 0 {
                for p in c.iter_mut() {
                    *p += nalgebra::Vector2::new(rng.gen_range(-8.0..8.0), rng.gen_range(-8.0..8.0));
                }
            }
            // Off the image's edge, and too small to sample, too.
            if n == 1 {
                c = c.map(|p| p - nalgebra::Vector2::new(330.0, 0.0));
            }
            if n == 2 {
                c = c.map(|p| truth[0] + (p - truth[0]) * 0.05);
            }
            let (v, i) = t.check_exact_and_interior(&raw, &c, 0.5);
            let d = t.displaced_cells(&raw, &c);
            let (va, ia, da) = t.check_aligned(&raw, &c, 0.5);
            assert_eq!(bits(&v, i), bits(&va, ia), "{n}: {v:?} {i} vs {va:?} {ia}");
            assert_eq!(d, da, "{n}");
            let (vc, dc) = t.check_with_displacement(&raw, &c);
            let vp = t.check(&raw, &c);
            assert_eq!(bits(&vp, 0.0), bits(&vc, 0.0), "{n}: {vp:?} vs {vc:?}");
            assert!(dc.is_none_or(|dc| dc == d), "{n}");
            judged += usize::from(d.judged > 0);
        }
        assert!(judged >= 50, "{judged} of 60 quadrilaterals judged");
    }

    #[test]
    fn the_moves_summed_a_row_at_a_time_are_each_move_summed_alone_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let t = shipped();
        let (frame, truth) = small_dark_print(60.0);
        let raw = RawImage::rgb8(640, 480, &frame.data);
        let ew = t.width + 2 * DISPLACEMENT_MARGIN;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (mut compared, mut off_image, mut flat) = (0, 0, 0);
        for n in 0..12 {
            let mut c = truth;
            for p in c.iter_mut() {
                *p += nalgebra::Vector2::new(rng.gen_range(-6.0..6.0), rng.gen_range(-6.0..6.0));
            }
            // Partly off the image's left edge: moves that read NaN.
            if n == 1 {
                c = c.map(|p| p - nalgebra::Vector2::new(truth[0].x + 20.0, 0.0));
            }
            let Some((_, extended, core)) = t.sample_extended(&c, |x, y| brightness_at(&raw, x, y)) else {
                continue;
            };
            let hidden = vec![false; core.len()];
            let (mut a, mut seen) = (Vec::new(), Vec::new());
            for cell in &t.cells {
                if !t.centred_cell(cell, &core, &hidden, &mut a, &mut seen) {
                    continue;
                }
                let saa: f64 = a.iter().map(|v| v * v).sum();
                let matches = CellMatches::new(&extended, ew, &seen, &a, saa);
                let reach = DISPLACEMENT_MARGIN as isize;
                for dy in -reach..=reach {
                    for dx in -reach..=reach {
                        let offset = dy * ew as isize + dx;
                        let (mut sb, mut sbb, mut sab) = (0.0f64, 0.0f64, 0.0f64);
                        for (k, ta) in seen.iter().zip(&a) {
                            let v = extended[(*k as isize + offset) as usize];
                            sb += v;
                            sbb += v * v;
                            sab += ta * v;
                        }
                        let var = sbb - sb * sb / a.len() as f64;
                        let alone = var
                            .is_finite()
                            .then(|| (var >= a.len() as f64).then(|| sab / (saa * var).sqrt()));
                        let bits = |z: Option<Option<f64>>| z.map(|z| z.map(f64::to_bits));
                        assert_eq!(bits(matches.at(dx, dy)), bits(alone), "quad {n}, move ({dx}, {dy})");
                        compared += 1;
                        off_image += usize::from(alone.is_none());
                        flat += usize::from(alone == Some(None));
                    }
                }
            }
        }
        assert!(
            compared > 10_000 && off_image > 0,
            "{compared} moves, {off_image} off the image, {flat} flat"
        );
    }

    #[test]
    fn corners_misplaced_where_the_cells_median_cannot_see_it_are_told_by_the_displaced_content() {
        use rand::{Rng, SeedableRng};
        let t = shipped();
        let (frame, truth) = small_dark_print(60.0);
        let raw = RawImage::rgb8(640, 480, &frame.data);
        assert!(median_checks_pass(t, &raw, &truth));
        let d = t.displaced_cells(&raw, &truth);
        assert!(!d.misplaced() && d.judged >= 20, "{d:?}");
        // One or two neighbouring corners moved 6-10 px: the median of the
        // cells passes some of them (the cells at the other corners still
        // match); the displaced content tells most (44 of 69 when written).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut passed, mut told) = (0, 0);
        for _ in 0..200 {
            let mut c = truth;
            let k = rng.gen_range(0..4usize);
            let angle = rng.gen_range(0.0..std::f64::consts::TAU);
            let shift = nalgebra::Vector2::new(angle.cos(), angle.sin()) * rng.gen_range(6.0..10.0);
            c[k] += shift;
            if rng.gen_bool(0.5) {
                c[(k + 1) % 4] += shift;
            }
            if median_checks_pass(t, &raw, &c) {
                passed += 1;
                told += usize::from(t.displaced_cells(&raw, &c).misplaced());
            }
        }
        assert!(
            passed >= 10,
            "the median passes only {passed} of 200: the frame no longer tests the gap"
        );
        assert!(told * 2 >= passed, "{told} of {passed} misplaced corners told");
        // The bottom side over the wall below the print: the wall is flat,
        // so the median takes it for a plain occluder.
        let mut low = truth;
        low[2].y += 8.0;
        low[3].y += 8.0;
        assert!(
            t.displaced_cells(&raw, &low).misplaced(),
            "{:?}",
            t.displaced_cells(&raw, &low)
        );
    }

    #[test]
    fn the_light_is_fitted_on_what_a_plain_occluder_leaves_seen() {
        let t = shipped();
        let (gain, bias) = (0.6, 20.0);
        let mut frame: Vec<f64> = t.gray.iter().map(|p| gain * p + bias).collect();
        // A plain box over the left 45 % of the print, and a few samples
        // off the image.
        for (k, v) in frame.iter_mut().enumerate() {
            if (k % t.width) * 100 < 45 * t.width {
                *v = 200.0;
            }
        }
        frame[t.width * 3 + 30] = f64::NAN;
        let (g, b) = robust_light(&t.gray, &frame, &t.cell_samples);
        assert!((g - gain).abs() < 1e-6 && (b - bias).abs() < 1e-4, "light ({g}, {b})");
        // The plain fit over every sample is far off: the occluder decides it.
        let n = frame.iter().filter(|v| v.is_finite()).count() as f64;
        let pairs = || t.gray.iter().zip(&frame).filter(|(_, f)| f.is_finite());
        let (mp, mf) = (
            pairs().map(|(p, _)| p).sum::<f64>() / n,
            pairs().map(|(_, f)| f).sum::<f64>() / n,
        );
        let cov: f64 = pairs().map(|(p, f)| (p - mp) * (f - mf)).sum();
        let var: f64 = pairs().map(|(p, _)| (p - mp) * (p - mp)).sum();
        assert!((cov / var - gain).abs() > 0.1, "plain gain {}", cov / var);
    }

    #[test]
    fn an_occluder_over_a_corner_is_not_taken_for_a_misplaced_corner() {
        use rand::{Rng, SeedableRng};
        let t = shipped();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for across in [60.0, 120.0, 240.0] {
            for corner in 0..4 {
                let (mut frame, truth) = small_dark_print(across);
                // A patch of coarse random texture (a photograph's
                // stand-in), or a plain one, over a third of the print's
                // width around the corner.
                let r = (across / 3.0) as i64;
                let textured = corner % 2 == 0;
                let (px, py) = (truth[corner].x as i64, truth[corner].y as i64);
                let cells: Vec<u8> = (0..64).map(|_| rng.gen()).collect();
                for y in (py - r).max(0)..(py + r).min(480) {
                    for x in (px - r).max(0)..(px + r).min(640) {
                        let v = if textured {
                            cells[(((y / 5) % 8) * 8 + (x / 5) % 8) as usize] / 3
                        } else {
                            50
                        };
                        let i = (y as usize * 640 + x as usize) * 3;
                        frame.data[i..i + 3].copy_from_slice(&[v, v, v]);
                    }
                }
                let raw = RawImage::rgb8(640, 480, &frame.data);
                let d = t.displaced_cells(&raw, &truth);
                assert!(
                    !d.misplaced(),
                    "{across} px, corner {corner}, textured {textured}: {d:?}"
                );
            }
        }
    }
}

/// The noise allowance on a real frame of the second scene generator.
#[cfg(test)]
mod noisy_scene_tests {
    use super::*;

    /// A print blurred by a box of 1-2 px, with noise and JPEG at q30
    /// (the independent set's noisy frame 11, seed 7000, all the
    /// evaluation photographs): its noise makes it look sharper than it
    /// is, so the print nearest its sharpness (0.5 px) misses the bars,
    /// and the next (1 px) confirms it, as the check now does.
    #[test]
    fn a_noisy_blurred_frame_is_confirmed_against_the_print_blurred_one_step_more() {
        use crate::dataset::scenes::{scene, PhotoLibrary, PhotoSplit, SceneCategory};
        let photos = PhotoLibrary::load(PhotoSplit::Evaluation, None)
            .expect("the evaluation photographs: run scripts/setup.sh (mate-backgrounds, ukui-wallpapers)");
        let print = crate::cli::detect::load_rgb(&default_template_path()).unwrap();
        let camera = crate::ibvs::PinholeCamera::paper();
        let t = PrintTemplate::load(&default_template_path(), VerifyConfig::default()).unwrap();
        let s = scene(&photos, &print, &camera, SceneCategory::Noisy, 7000, 11).unwrap();
        let raw = RawImage::rgb8(640, 480, &s.image.data);
        // The sharp print's inside (0.47) is under this bar: the blurred
        // prints are judged.
        let min_interior = 0.6;
        let (h, frame) = t.sample(&raw, &s.corners, &[0.25, 0.75]).unwrap();
        let nearest = t.nearest_blur(&frame);
        assert!(
            nearest >= 1,
            "the frame looks sharp ({:.3}): it no longer tests the blur",
            sharpness(&frame, t.width)
        );
        let (alone, alone_interior) = t.judged_against(&t.blurred[nearest - 1], &raw, &s.corners, &h, &frame);
        assert!(
            !clears_blurred_bars(&(alone, alone_interior), 0.0),
            "the nearest print confirms it alone ({alone:?}, inside {alone_interior:.3}): it no longer tests the allowance"
        );
        let sharp = t.cell_score(&h, &frame, 0);
        assert!(
            sharp < 0.55,
            "the sharp print scores {sharp:.3}: it no longer tests the blur"
        );
        let (verdict, interior) = t.check_exact_and_interior(&raw, &s.corners, min_interior);
        assert!(
            verdict.passes() && verdict.score > 0.75 && interior > 0.75,
            "{verdict:?}, inside {interior:.3}"
        );
    }
}
