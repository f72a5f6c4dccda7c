//! Direct alignment of the known print: the homography of the whole
//! print, refined against the frame by inverse-compositional Lucas-Kanade
//! (Baker & Matthews 2004), started from the network's corners. The
//! corners the servo flies on are the print's corners mapped through it.
//!
//! Why not edges: the edge refinement takes the strongest edge near a
//! guess, which on a wall the colour of the print's border is the border's
//! inner edge (2-5 px inside), and a hidden or washed-out corner has no
//! edge at all. The print's whole appearance, thousands of pixels, pins
//! the homography whatever the wall does.
//!
//! What makes it work outside the renderer:
//! - photometric normalisation: each iteration fits the frame as
//!   `gain * print + bias`, over the whole print and then per 4 x 3 cell of
//!   it (a dim room, over-exposure, a lamp's glow over one corner);
//! - robust weights: pixels clipped by the sensor (a hotspot, black) are
//!   left out, and the residuals are weighted by Huber for the first two
//!   iterations of a level and by Tukey after, with a scale from their
//!   median absolute deviation, so an occluder over a corner is ignored
//!   rather than fitted; a step that makes the mean residual worse is
//!   undone;
//! - coarse to fine: the frame is box-filtered into a pyramid and the print
//!   resampled to the width it has at each level, so a sample sees the same
//!   footprint in both;
//! - it says when it fails (too few pixels seen, a singular system, a
//!   diverging or collapsing quadrilateral, a poor final match: the median
//!   ZNCC over the print's cells the frame does not show flat), and the
//!   detector then falls back to its edge refinement.
//!
//! Pure Rust over an 8-bit gray view: no OpenCV in the loop, so the same
//! code runs in the tests on images the tests make.

use std::path::Path;

use nalgebra::{Matrix3, Point2, SMatrix, SVector, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::refine::GrayView;
use crate::ibvs::features::{is_convex, signed_area};
use crate::ibvs::Corners;

/// Why an alignment was not accepted. `Copy` so that a detection can carry
/// the reason.
#[derive(Debug, Error, Clone, Copy, PartialEq)]
pub enum AlignError {
    #[error("the start quadrilateral is degenerate or not convex")]
    Degenerate,
    #[error("the print is {0:.0} px across: too small to align")]
    TooSmall(f64),
    #[error("only {0:.0} % of the print's pixels are seen unclipped")]
    TooFewPixels(f64),
    #[error("the frame's brightness does not follow the print's (gain {0:.2})")]
    NoContrast(f64),
    #[error("the alignment's system is singular")]
    Singular,
    #[error("a corner moved {0:.1} px from the start: diverged")]
    Diverged(f64),
    #[error("the aligned quadrilateral is no longer convex")]
    Collapsed,
    #[error("the aligned print matches poorly (median cell ZNCC {score:.2}, {inliers:.0} % of the print scored)")]
    PoorMatch { score: f64, inliers: f64 },
    #[error("the aligned print's content sits off its corners in {displaced} of {judged} cells: a wrong fit")]
    Misplaced { displaced: usize, judged: usize },
    #[error("the tracked print's shape changed {0:.1} px since the last frame beyond a move, a turn and a scale: a wrong fit")]
    ShapeJump(f64),
}

/// Errors of loading a template.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TemplateError {
    #[error("print template {path}: {reason}")]
    Load { path: String, reason: String },
    #[error("print template: {0}")]
    Invalid(String),
}

/// Settings of the alignment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignConfig {
    /// The print is resampled to at most this width at the finest level;
    /// a larger print is aligned on a coarser pyramid level.
    pub max_template_width: usize,
    /// The coarsest template width (and the smallest print aligned), px.
    pub min_template_width: usize,
    /// At most this many of the print's strongest-gradient pixels drive
    /// the update (the flat ones carry no information on the geometry).
    pub max_pixels: usize,
    /// Iterations per level.
    pub max_iterations: usize,
    /// Iterations per pass (up to three a level, one per blur variant) of
    /// an alignment the search runs after the first look failed ([`PrintAligner::align_in_search`]: a rebuilt
    /// start, a window's corners, the edges' corners). Such starts that
    /// had not converged by then were the slowest frames of
    /// `bench-perception` (one alignment of 8-14 ms), and the independent
    /// scenes and the held-out renders barely tell the difference (README,
    /// *Perception latency*, session 20).
    #[serde(default = "default_search_max_iterations")]
    pub search_max_iterations: usize,
    /// The finest level has converged when no corner moves more than
    /// this, in its pixels.
    pub tolerance_px: f64,
    /// A level before the finest has converged when no corner moves more
    /// than this, in its pixels: it need only bring the print within the
    /// finest level's reach, and its last tenths of a pixel crept at
    /// 0.1-0.2 px an iteration (a tracked print 200 px wide at the paper's
    /// goal: 17 iterations at 0.1, 13 at 0.15, `cargo bench --bench
    /// track`). Not looser: at 0.2 a tracked print with half of it behind
    /// the occlusion world's box ended 1.9 px off instead of 0.15 (the
    /// finest level's robust weights start from where the coarse one
    /// stopped).
    pub coarse_tolerance_px: f64,
    /// A corner may move at most this share of the print's width plus
    /// `max_shift_px` from where the network put it.
    pub max_shift_share: f64,
    pub max_shift_px: f64,
    /// Frame pixels at or below / at or above these grey levels are
    /// clipped by the sensor and carry no information.
    pub dark_clip: u8,
    pub bright_clip: u8,
    /// The aligned print must match at least this well (median ZNCC over
    /// the cells seen, see `final_score`) ...
    pub min_zncc: f64,
    /// ... over at least this share of its pixels.
    pub min_inlier_share: f64,
    /// Align a blurred frame with the print blurred as much (the variant
    /// that correlates best with the frame where the print is, chosen per
    /// level): the sharp print against a blurred frame pulls the corners
    /// inward, a pixel or more.
    pub match_blur: bool,
}

impl Default for AlignConfig {
    /// Templates 24-192 px wide, the 3000 strongest-gradient pixels, 30
    /// iterations per level to 0.02 px (a level before the finest to 0.15
    /// px; 18 for the search's starts), corners within 50 % of the print's
    /// width + 6 px of the start, grey levels 0-2 and 253-255 clipped, and a
    /// final median cell ZNCC >= 0.5 (scored with the print about 64 px across) over >= 60 % of it (values measured on the
    /// independent scenes: README, *Perception outside the renderer*).
    fn default() -> Self {
        Self {
            max_template_width: 192,
            min_template_width: 24,
            max_pixels: 3000,
            max_iterations: 30,
            search_max_iterations: default_search_max_iterations(),
            tolerance_px: 0.02,
            coarse_tolerance_px: 0.15,
            max_shift_share: 0.5,
            max_shift_px: 6.0,
            dark_clip: 2,
            bright_clip: 253,
            min_zncc: 0.5,
            min_inlier_share: 0.6,
            match_blur: true,
        }
    }
}

/// The default [`AlignConfig::search_max_iterations`].
fn default_search_max_iterations() -> usize {
    18
}

/// The most a tracked print's shape may change between two frames, px
/// (see [`PrintAligner::track`]). On `cargo bench --bench track`'s 48
/// moves of up to 1.5 cm and 0.5 degrees a frame, the fits that stayed on
/// the print changed it 0.02-0.61 px; the ones that had run off, 1.1-17.7.
pub const SHAPE_JUMP_PX: f64 = 1.0;

/// The print's width in the frame: the mean of its top and bottom sides.
fn width_across(corners: &Corners) -> f64 {
    ((corners[1] - corners[0]).norm() + (corners[2] - corners[3]).norm()) / 2.0
}

/// A successful alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub corners: Corners,
    /// Median ZNCC of the print and the frame over the print's cells the
    /// frame does not show flat.
    pub score: f64,
    /// Share of the print's pixels in the cells scored (an occluder, a
    /// hotspot and the part outside the image are not).
    pub inlier_share: f64,
    pub iterations: usize,
    /// The largest corner move from the start, px.
    pub moved_px: f64,
    /// The blur variant of the print the finest level ended with: the
    /// next frame's tracking starts with it.
    pub blur_variant: usize,
    /// Accepted by the occluded score ([`PrintAligner::occluded_score`]):
    /// a plain occluder hides part of the print.
    pub occluded: bool,
    /// Share of the print's pixels (those inside the frame) that the
    /// frame shows flat where the print is not, or flat and off the
    /// print's brightness ([`hidden_by_flat`]): a plain occluder over the
    /// print, whatever the score. 0 when the light could not be fitted.
    pub hidden_share: f64,
}

/// From this share of the print hidden by a plain occluder
/// ([`Alignment::hidden_share`]) an alignment pins the print's position,
/// turn and size, not its shape. In the occlusion world the box hid 20-45 %
/// of the print for seconds while the plain score still passed (0.80
/// over 83-92 % of the cells), and the far corners came out 0.5-1.3 px
/// off, a shape error the drone flew on. Frames without an occluder
/// reach at most 0.12-0.17 (one 20 s run through each world: flat parts
/// of the print, a hotspot).
pub const SHAPE_UNPINNED_HIDDEN_SHARE: f64 = 0.2;

impl Alignment {
    /// Whether the alignment's shape (its perspective, beyond a
    /// similarity) is the frame's: not when only the occluded score
    /// accepted it, nor when a plain occluder hides
    /// [`SHAPE_UNPINNED_HIDDEN_SHARE`] of the print or more.
    pub fn shape_pinned(&self) -> bool {
        !self.occluded && self.hidden_share < SHAPE_UNPINNED_HIDDEN_SHARE
    }
}

/// The print at one resolution.
#[derive(Debug, Clone)]
struct TemplateLevel {
    width: usize,
    /// Every pixel's print coordinate (centred: x in [-1, 1], y in
    /// [-aspect, aspect]) and brightness.
    all_q: Vec<[f64; 2]>,
    all_t: Vec<f64>,
    /// The pixels that drive the update, with their steepest-descent rows
    /// (the print's gradient times the warp's Jacobian at identity).
    q: Vec<[f64; 2]>,
    t: Vec<f64>,
    sd: Vec<[f64; 8]>,
    /// Which of the [`PHOTO_CELLS`] each driving pixel's light is fitted in.
    cell: Vec<u8>,
    /// The range of the print's brightness over each driving pixel and
    /// its four neighbours [`FLAT_REACH`] pixels away: what the frame
    /// shows there when the print is seen (see [`FLAT_RANGE`]).
    reach_range: Vec<f64>,
    /// Each driving pixel's four neighbours [`FLAT_REACH`] template pixels
    /// away (left, right, up, down; four per pixel), where the flat test
    /// and the occluder's rim read the frame, and the print's brightness
    /// there and twice as far out (NaN off the print's inside, where a
    /// blurred print's outline mixes with the wall).
    reach_q: Vec<[f64; 2]>,
    reach_t: Vec<f64>,
    far_t: Vec<f64>,
    /// The standard deviation of the print's brightness.
    spread: f64,
}

/// Weighted sums of a photometric fit `frame = gain * print + bias`.
#[derive(Debug, Clone, Copy, Default)]
struct LightSums {
    w: f64,
    t: f64,
    i: f64,
    tt: f64,
    ti: f64,
}

impl LightSums {
    fn add(&mut self, w: f64, t: f64, i: f64) {
        self.w += w;
        self.t += w * t;
        self.i += w * i;
        self.tt += w * t * t;
        self.ti += w * t * i;
    }

    /// (gain, bias), or NaNs with too little weight or no contrast.
    fn solve(&self) -> (f64, f64) {
        let var = self.tt * self.w - self.t * self.t;
        if self.w < 16.0 || var.abs() < 1e-9 {
            return (f64::NAN, f64::NAN);
        }
        let gain = (self.ti * self.w - self.t * self.i) / var;
        (gain, (self.i - gain * self.t) / self.w)
    }
}

/// The print prepared for alignment at several resolutions.
#[derive(Debug, Clone)]
pub struct PrintAligner {
    /// Height over width of the print.
    aspect: f64,
    levels: Vec<TemplateLevel>,
    /// Per level, the print blurred by each of [`BLUR_SIGMAS`] (those that
    /// leave enough of its inside to align on).
    blurred: Vec<Vec<TemplateLevel>>,
    /// Per level, the brightness of the sharp print and of each blurred
    /// one at the sharp level's driving pixels: what the blur is chosen by.
    blur_probes: Vec<Vec<Vec<f64>>>,
    /// Per level, the sharpness of the sharp print and of each variant in
    /// `blurred` (see [`crate::perception::verify::sharpness`]).
    sharpness: Vec<Vec<f64>>,
    /// The print at the servo check's grid, in luma: an alignment whose
    /// content the frame shows a few samples off its corners is a wrong
    /// fit ([`crate::perception::verify::PrintTemplate::displaced_cells`]),
    /// which the cell scores cannot see (a side of the print over a plain
    /// wall reads as an occluder).
    displacement: crate::perception::verify::PrintTemplate,
    config: AlignConfig,
}

/// Gaussian blurs (template pixels) of the print's variants.
const BLUR_SIGMAS: [f64; 4] = [1.0, 2.0, 3.5, 5.5];

/// A blurred variant replaces the sharp print only when it correlates
/// this much better with the frame.
const BLUR_MARGIN: f64 = 0.01;

/// Separable Gaussian blur of a `w` x `h` grid, edges clamped.
pub(crate) fn gaussian_blur(src: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / norm).collect();
    let rows = blur_pass(src, w, h, &kernel, true);
    blur_pass(&rows, w, h, &kernel, false)
}

/// One 1-D pass of [`gaussian_blur`], along rows (`horizontal`) or columns.
fn blur_pass(src: &[f64], w: usize, h: usize, kernel: &[f64], horizontal: bool) -> Vec<f64> {
    let r = (kernel.len() / 2) as isize;
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = kernel
                .iter()
                .enumerate()
                .map(|(i, k)| {
                    let d = i as isize - r;
                    let at = if horizontal {
                        y * w + (x as isize + d).clamp(0, w as isize - 1) as usize
                    } else {
                        (y as isize + d).clamp(0, h as isize - 1) as usize * w + x
                    };
                    k * src[at]
                })
                .sum();
        }
    }
    out
}

/// Zero-mean normalized cross-correlation of the pairs where `b` is
/// finite; NaN with too few or a flat side.
fn zncc_where_seen(a: &[f64], b: &[f64]) -> f64 {
    let (mut n, mut sa, mut sb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b).filter(|(_, y)| y.is_finite()) {
        n += 1.0;
        sa += x;
        sb += y;
    }
    if n < 32.0 {
        return f64::NAN;
    }
    let (ma, mb) = (sa / n, sb / n);
    let (mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b).filter(|(_, y)| y.is_finite()) {
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
        sab += (x - ma) * (y - mb);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return f64::NAN;
    }
    sab / (saa * sbb).sqrt()
}

/// Luma (ITU-R BT.601, as OpenCV's RGB2GRAY) of an RGB8 pixel.
fn luma(p: &[u8]) -> f64 {
    0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
}

/// Area resampling of a gray image to `tw` x `th`.
fn area_resample(src: &[f64], w: usize, h: usize, tw: usize, th: usize) -> Vec<f64> {
    let (sx, sy) = (w as f64 / tw as f64, h as f64 / th as f64);
    let mut out = vec![0.0; tw * th];
    for ty in 0..th {
        let (y0, y1) = (ty as f64 * sy, (ty + 1) as f64 * sy);
        for tx in 0..tw {
            let (x0, x1) = (tx as f64 * sx, (tx + 1) as f64 * sx);
            let (mut sum, mut area) = (0.0, 0.0);
            let mut y = y0.floor() as usize;
            while (y as f64) < y1 && y < h {
                let wy = (y1.min(y as f64 + 1.0) - y0.max(y as f64)).max(0.0);
                let mut x = x0.floor() as usize;
                while (x as f64) < x1 && x < w {
                    let wx = (x1.min(x as f64 + 1.0) - x0.max(x as f64)).max(0.0);
                    sum += src[y * w + x] * wx * wy;
                    area += wx * wy;
                    x += 1;
                }
                y += 1;
            }
            out[ty * tw + tx] = if area > 0.0 { sum / area } else { 0.0 };
        }
    }
    out
}

/// The warp's 3x3 matrix for parameters `p` (identity at zero).
fn warp_matrix(p: &SVector<f64, 8>) -> Matrix3<f64> {
    Matrix3::new(1.0 + p[0], p[2], p[4], p[1], 1.0 + p[3], p[5], p[6], p[7], 1.0)
}

fn project(h: &Matrix3<f64>, q: [f64; 2]) -> Option<(f64, f64)> {
    let p = h * Vector3::new(q[0], q[1], 1.0);
    (p.z.abs() > 1e-9).then(|| (p.x / p.z, p.y / p.z))
}

/// An 8-bit gray frame, or a window of it, and its 2x2 box-filtered
/// levels.
#[derive(Debug)]
pub struct GrayPyramid<'a> {
    base: GrayView<'a>,
    /// Where `base` sits in the frame, level-0 pixels (multiples of
    /// 2^levels, so that every level's pixels are the frame's own).
    origin: (usize, usize),
    /// Level 1, 2, ...: (width, height, brightness).
    coarse: Vec<(usize, usize, Vec<f32>)>,
}

impl<'a> GrayPyramid<'a> {
    /// Builds `levels` levels above the frame (fewer if the frame gets too
    /// small).
    pub fn new(base: GrayView<'a>, levels: usize) -> Self {
        Self::build(base, (0, 0), levels)
    }

    /// The pyramid of a window of the frame whose top-left pixel is the
    /// frame's `origin`: tracking needs only the part of the frame around
    /// the last print, a tenth to a half of the frame. Positions stay the
    /// frame's; the frame outside the window reads as unseen. An origin
    /// that is not a multiple of 2^levels leaves the window's levels off
    /// the frame's grid: `None`.
    pub fn window(base: GrayView<'a>, origin: (usize, usize), levels: usize) -> Option<Self> {
        let grid = 1usize << levels.min(16);
        (origin.0 % grid == 0 && origin.1 % grid == 0).then(|| Self::build(base, origin, levels))
    }

    fn build(base: GrayView<'a>, origin: (usize, usize), levels: usize) -> Self {
        let mut coarse: Vec<(usize, usize, Vec<f32>)> = Vec::new();
        for _ in 0..levels {
            let (w, h) = coarse.last().map_or((base.width, base.height), |(w, h, _)| (*w, *h));
            let (nw, nh) = (w / 2, h / 2);
            if nw < 8 || nh < 8 {
                break;
            }
            let mut out = vec![0f32; nw * nh];
            match coarse.last() {
                // Row by row over slices, so that the sums vectorize (the
                // same sums in the same order as pixel by pixel).
                None => {
                    for (y, row) in out.chunks_exact_mut(nw).enumerate() {
                        let top = &base.data[2 * y * w..][..2 * nw];
                        let bottom = &base.data[(2 * y + 1) * w..][..2 * nw];
                        for ((o, a), b) in row.iter_mut().zip(top.chunks_exact(2)).zip(bottom.chunks_exact(2)) {
                            let s = a[0] as u32 + a[1] as u32 + b[0] as u32 + b[1] as u32;
                            *o = s as f32 * 0.25;
                        }
                    }
                }
                Some((_, _, d)) => {
                    for (y, row) in out.chunks_exact_mut(nw).enumerate() {
                        let top = &d[2 * y * w..][..2 * nw];
                        let bottom = &d[(2 * y + 1) * w..][..2 * nw];
                        for ((o, a), b) in row.iter_mut().zip(top.chunks_exact(2)).zip(bottom.chunks_exact(2)) {
                            *o = (a[0] + a[1] + b[0] + b[1]) * 0.25;
                        }
                    }
                }
            }
            coarse.push((nw, nh, out));
        }
        Self { base, origin, coarse }
    }

    /// How many levels there are, the frame included.
    pub fn levels(&self) -> usize {
        1 + self.coarse.len()
    }
}

impl GrayPyramid<'_> {
    /// Bilinear brightness at a level's pixel position (the frame's
    /// positions); `None` outside the frame or the window.
    #[inline]
    fn sample(&self, level: usize, x: f64, y: f64) -> Option<f64> {
        let (x, y) = (x - (self.origin.0 >> level) as f64, y - (self.origin.1 >> level) as f64);
        let v = match level {
            0 => bilinear(self.base.data, self.base.width, self.base.height, x, y),
            l => {
                let (w, h, data) = &self.coarse[l - 1];
                bilinear(data, *w, *h, x, y)
            }
        };
        v.is_finite().then_some(v)
    }

    /// The level's brightness where `hl` (print coordinates to the level's
    /// pixels) puts each of `qs`, NaN outside the frame: one pass, the
    /// level chosen once (the alignment's largest cost is sampling).
    fn sample_warped(&self, level: usize, hl: &Matrix3<f64>, qs: &[[f64; 2]]) -> Vec<f64> {
        let origin = ((self.origin.0 >> level) as f64, (self.origin.1 >> level) as f64);
        match level {
            0 => warped(self.base.data, self.base.width, self.base.height, origin, hl, qs),
            l => {
                let (w, h, data) = &self.coarse[l - 1];
                warped(data, *w, *h, origin, hl, qs)
            }
        }
    }

    /// The level's brightness `reach` of its pixels left, right, above
    /// and below where `hl` puts each of `qs` (four per point, in that
    /// order; NaN where unseen or where the warp does not project), into
    /// `out`: the level and the warp's entries resolved once for all
    /// points (sampled one by one through [`GrayPyramid::sample`] they were
    /// a quarter of a fresh alignment's time, `perf` of `bench-perception`).
    ///
    /// Where left and right already differ by `settled_span` or more,
    /// above and below are not sampled (NaN): a test of whether the frame
    /// is flat around the point, whose span those two already settle, is
    /// the same without them, and on a textured print that saves most of
    /// their samples.
    fn sample_around(
        &self,
        level: usize,
        hl: &Matrix3<f64>,
        qs: &[[f64; 2]],
        (reach, settled_span): (f64, f64),
        out: &mut Vec<f64>,
    ) {
        let origin = ((self.origin.0 >> level) as f64, (self.origin.1 >> level) as f64);
        let size = (self.base.width, self.base.height);
        match level {
            0 => warped_around(self.base.data, size, origin, hl, qs, (reach, settled_span), out),
            l => {
                let (w, h, data) = &self.coarse[l - 1];
                warped_around(data, (*w, *h), origin, hl, qs, (reach, settled_span), out)
            }
        }
    }
}

/// A warp's entries row by row, read once for a batch of points, not
/// through nalgebra's checked indexing at every point (the same products
/// in the same order as `project`).
fn entries(m: &Matrix3<f64>) -> [f64; 9] {
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
    ]
}

/// The samples of [`GrayPyramid::sample_around`] on one level's image
/// (see [`warped`] for `origin` and `m`), into `out`.
fn warped_around<T: Copy + Into<f64>>(
    data: &[T],
    (w, h): (usize, usize),
    origin: (f64, f64),
    m: &Matrix3<f64>,
    qs: &[[f64; 2]],
    (reach, settled_span): (f64, f64),
    out: &mut Vec<f64>,
) {
    let [m00, m01, m02, m10, m11, m12, m20, m21, m22] = entries(m);
    out.clear();
    out.reserve(4 * qs.len());
    for q in qs {
        let z = m20 * q[0] + m21 * q[1] + m22;
        if z.abs() <= 1e-9 {
            out.extend([f64::NAN; 4]);
            continue;
        }
        let x = (m00 * q[0] + m01 * q[1] + m02) / z;
        let y = (m10 * q[0] + m11 * q[1] + m12) / z;
        // The position's offset first, then the window's origin: the same
        // sums as `GrayPyramid::sample` at (x + dx, y + dy).
        let at = |dx: f64, dy: f64| bilinear(data, w, h, (x + dx) - origin.0, (y + dy) - origin.1);
        let (left, right) = (at(-reach, 0.0), at(reach, 0.0));
        out.extend([left, right]);
        // NaN fails the comparison: above and below are then sampled.
        if (left - right).abs() >= settled_span {
            out.extend([f64::NAN; 2]);
        } else {
            out.extend([at(0.0, -reach), at(0.0, reach)]);
        }
    }
}

/// Bilinear samples of a `w` x `h` image whose top-left pixel is the
/// level's `origin`, at `m` applied to each of `qs`; NaN outside.
fn warped<T: Copy + Into<f64>>(
    data: &[T],
    w: usize,
    h: usize,
    origin: (f64, f64),
    m: &Matrix3<f64>,
    qs: &[[f64; 2]],
) -> Vec<f64> {
    let [m00, m01, m02, m10, m11, m12, m20, m21, m22] = entries(m);
    qs.iter()
        .map(|q| {
            let z = m20 * q[0] + m21 * q[1] + m22;
            if z.abs() <= 1e-9 {
                return f64::NAN;
            }
            let x = (m00 * q[0] + m01 * q[1] + m02) / z - origin.0;
            let y = (m10 * q[0] + m11 * q[1] + m12) / z - origin.1;
            bilinear(data, w, h, x, y)
        })
        .collect()
}

/// Bilinear brightness of a `w` x `h` image at its own pixel position
/// `(x, y)`; NaN outside.
#[inline]
fn bilinear<T: Copy + Into<f64>>(data: &[T], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let (wmax, hmax) = (w.saturating_sub(1) as f64, h.saturating_sub(1) as f64);
    if !(x >= 0.0 && y >= 0.0 && x <= wmax && y <= hmax) {
        return f64::NAN;
    }
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (r0, r1) = (y0 * w, y1 * w);
    // A buffer shorter than w x h (never built so) reads as unseen.
    let (Some(&a), Some(&b), Some(&c), Some(&d)) = (
        data.get(r0 + x0),
        data.get(r0 + x1),
        data.get(r1 + x0),
        data.get(r1 + x1),
    ) else {
        return f64::NAN;
    };
    let (a, b, c, d): (f64, f64, f64, f64) = (a.into(), b.into(), c.into(), d.into());
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let top = a + (b - a) * fx;
    let bottom = c + (d - c) * fx;
    top + (bottom - top) * fy
}

/// How far (level pixels, at any corner) the print may move before the
/// frame around its driving pixels is sampled again.
const AROUND_REUSE_PX: f64 = 0.2;

/// The frame at each driving pixel's four neighbours FLAT_REACH template
/// pixels away (`reach_q`), for a tracked level's flat and rim tests,
/// kept over the level's iterations while the print moves less than
/// [`AROUND_REUSE_PX`]: sampled afresh on every iteration they were four
/// bilinear samples per driving pixel for tests that a fifth of a pixel
/// does not change (kept, the track bench runs 9 % fewer instructions).
///
/// From the network's corners (not tracking) the neighbours are the
/// frame's, FLAT_REACH of the level's pixels left, right, above and below
/// each driving pixel ([`Neighbours::Frame`]), kept the same way: sampled
/// afresh they were a third of a fresh alignment's time (`perf` of
/// `bench-perception`).
#[derive(Debug, Default)]
struct AroundCache {
    at: Option<Corners>,
    values: Vec<f64>,
}

impl AroundCache {
    /// Whether the samples were taken with the print's corners within
    /// [`AROUND_REUSE_PX`] of `corners`.
    fn still_fresh(&self, corners: Option<Corners>) -> bool {
        match (self.at, corners) {
            (Some(then), Some(now)) => (0..4).all(|i| (then[i] - now[i]).norm() < AROUND_REUSE_PX),
            _ => false,
        }
    }

    /// The frame at each driving pixel's four neighbours (see
    /// [`Neighbours`]), four per pixel, NaN where unseen or where the warp
    /// does not project; sampled again only when the print moved.
    fn around(
        &mut self,
        frame: &GrayPyramid<'_>,
        level: usize,
        hl: &Matrix3<f64>,
        template: &TemplateLevel,
        corners: Option<Corners>,
        of: Neighbours,
    ) -> &[f64] {
        if !self.still_fresh(corners) {
            match of {
                Neighbours::Template => self.values = frame.sample_warped(level, hl, &template.reach_q),
                Neighbours::Frame => frame.sample_around(
                    level,
                    hl,
                    &template.q,
                    (FLAT_REACH as f64, FLAT_RANGE),
                    &mut self.values,
                ),
            }
            self.at = corners;
        }
        &self.values
    }
}

/// Where [`AroundCache`] reads the frame around a driving pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Neighbours {
    /// FLAT_REACH template pixels away (`reach_q`): tracking.
    Template,
    /// FLAT_REACH of the level's pixels left, right, above and below:
    /// from the network's corners.
    Frame,
}

/// The state of one pass of a level over its iterations, so that a pass
/// paused at a looser tolerance resumes as if it had not stopped.
#[derive(Debug)]
struct LevelPass {
    /// The iteration to run next (Huber before the third, Tukey after).
    next: usize,
    /// The scale of the last iteration's residuals (infinite before the
    /// first: unit weights).
    sigma: f64,
    /// The best estimate so far by the residuals' mean absolute value: a
    /// step that makes it clearly worse (on a blurred frame the
    /// inverse-compositional step can drift, one side of the print
    /// stretching by a pixel each iteration) is undone and the pass ends.
    best: Option<(f64, Matrix3<f64>)>,
    around: AroundCache,
    /// Converged to the configured tolerance, or stopped by a worse step.
    ended: bool,
    /// The pass runs at most this many iterations (and at most the
    /// configured count).
    until: usize,
}

impl Default for LevelPass {
    fn default() -> Self {
        Self {
            next: 0,
            sigma: f64::INFINITY,
            best: None,
            around: AroundCache::default(),
            ended: false,
            until: usize::MAX,
        }
    }
}

/// The map from level-0 pixel positions to level `level`'s (see
/// [`to_level`]).
fn level_scale(level: usize) -> Matrix3<f64> {
    let (inv_s, off) = (1.0 / (1usize << level) as f64, to_level(0.0, level));
    Matrix3::new(inv_s, 0.0, off, 0.0, inv_s, off, 0.0, 0.0, 1.0)
}

/// Level-0 pixel position of a level-`l` position: a 2x2 box puts level
/// `l`'s pixel `i` at the centre of level 0's pixels `2^l i .. 2^l (i+1)`.
fn to_level(x0: f64, level: usize) -> f64 {
    let s = (1usize << level) as f64;
    (x0 - (s - 1.0) / 2.0) / s
}

/// A coarser level is aligned first only when the print is at least this
/// wide there: a smaller template with an occluder over a third of it runs
/// away (the occlusion world's start view, 58 px across, did).
const COARSE_MIN_WIDTH: f64 = 40.0;

/// The finest level's pass from the network's corners pauses for the
/// blur check when no corner moves more than this, in its pixels (see
/// `align_from`): the print then sits where the blur can be judged.
const PAUSE_TOLERANCE_PX: f64 = 0.1;

/// From a pass's fourth iteration on, residuals whose mean absolute value
/// comes out over this factor times the best so far end the pass at the
/// best estimate (see [`LevelPass::best`]).
const WORSE_STEP: f64 = 1.02;

/// The aligner's own displacement test of a fresh fit judges a cell a
/// third seen, where the servo's needs it half seen
/// ([`crate::perception::verify::VerifyConfig::displacement_min_seen`]): a
/// fit it calls misplaced only goes on to the search's other starts, and
/// the cells half under an occluder catch fits run off under it. Judged
/// half seen here too, the held-out occlusion world's 000141 (a box over
/// a corner) was aligned with that corner 11.6 px off, which the servo
/// then refused with the search over; a third seen here, the search went
/// on and found the print within 3 px.
const ALIGNER_DISPLACEMENT_MIN_SEEN: f64 = 0.35;

/// At most this many passes of one pyramid level, each with the variant of
/// the print (its blur) that the last one's end asked for.
const MAX_LEVEL_PASSES: usize = 3;

/// A tracked pass of a level that asked for another variant of the print:
/// where it ended, and the best mean absolute residual it saw (what
/// [`LevelPass::best`] keeps, measured before a step, so at times some
/// steps before where the pass ended), to choose
/// between the variants when the blur cycles. A heuristic, not a like for
/// like measure: each variant drives the fit with its own pixels, the flat
/// test leaves out different ones, and the mean counts an occluder's
/// pixels; it tells apart fits as different as the occlusion world's
/// (residuals 8.7 and 19), not near ties.
struct RanPass {
    variant: usize,
    h: Matrix3<f64>,
    light: (f64, f64),
    explained: f64,
}
/// An occluder is flat where the print is not: see [`hidden_by_flat`];
/// the driving pixels it hides are left out once the robust phase
/// starts. Without it a dark plain box over half of the print drew the
/// print's dark areas onto it (the hidden corner 2-5 px inward in the
/// occlusion world), since part of every dark-to-bright edge under it
/// still fits.
const FLAT_RANGE: f64 = 4.0;
const FLAT_SHARE: f64 = 0.25;
const FLAT_REACH: usize = 2;

/// Cells of the print (across, down) whose light is fitted on its own.
const PHOTO_CELLS: (usize, usize) = (4, 3);

/// The print's width, px, at which the final match is scored.
const SCORE_WIDTH: f64 = 64.0;

/// Template widths prepared (the finest is the configured maximum).
fn template_widths(config: &AlignConfig) -> Vec<usize> {
    let mut widths = vec![config.min_template_width.max(8)];
    while let Some(&last) = widths.last() {
        let next = ((last as f64 * 1.5).round() as usize).min(config.max_template_width);
        if next <= last {
            break;
        }
        widths.push(next);
    }
    widths
}

/// A robust scale (standard deviation) of absolute residuals from their
/// 30th percentile (0.385 sigma for Gaussian residuals): unlike the median
/// absolute deviation it holds with up to about two thirds of the
/// residuals from an occluder (reorders the slice; 0 for an empty one).
///
/// The residuals come as their bit patterns ([`f64::to_bits`]): for
/// non-negative floats the patterns order as the values do, and a
/// selection on integers takes a fraction of the time of one by
/// `total_cmp` (three per iteration of the alignment, over every driving
/// pixel).
fn lower_scale(abs_residual_bits: &mut [u64]) -> f64 {
    if abs_residual_bits.is_empty() {
        return 0.0;
    }
    let k = lower_rank(abs_residual_bits.len());
    f64::from_bits(*abs_residual_bits.select_nth_unstable(k).1) / LOWER_QUANTILE_SIGMAS
}

/// [`lower_scale`] of the seen pixels' residuals `(value - bias) / gain -
/// print` under one light, computed in `buf`.
fn scale_under(values: &[f64], print: &[f64], (gain, bias): (f64, f64), buf: &mut Vec<u64>) -> f64 {
    buf.clear();
    buf.extend(
        values
            .iter()
            .zip(print)
            .filter(|(v, _)| v.is_finite())
            .map(|(v, t)| ((v - bias) / gain - t).abs().to_bits()),
    );
    lower_scale(buf)
}

/// Whether [`scale_under`] of the same arguments is under `bound`, by
/// counting instead of selecting: the scale is the `k`-th smallest of the
/// residuals' `|r| / 0.385` (`k` = 30 % of the seen pixels, a division is
/// monotonic), so it is under `bound` exactly when more than `k` of them
/// are.
fn scale_under_is_below(values: &[f64], print: &[f64], (gain, bias): (f64, f64), bound: f64) -> bool {
    let (mut seen, mut below) = (0usize, 0usize);
    for (v, t) in values.iter().zip(print) {
        if v.is_finite() {
            seen += 1;
            below += usize::from(((v - bias) / gain - t).abs() / LOWER_QUANTILE_SIGMAS < bound);
        }
    }
    if seen == 0 {
        return 0.0 < bound;
    }
    below > lower_rank(seen)
}

/// The 30th percentile's index among `len` residuals ([`lower_scale`],
/// [`scale_under_is_below`]).
fn lower_rank(len: usize) -> usize {
    len * 3 / 10
}

/// The 30th percentile of Gaussian residuals' magnitudes, in sigmas.
const LOWER_QUANTILE_SIGMAS: f64 = 0.385;

/// Median of a slice (reorders it); 0 for an empty one.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Robust {
    Huber,
    Tukey,
}

impl Robust {
    fn weight(self, r: f64, sigma: f64) -> f64 {
        match self {
            Robust::Huber => {
                let k = 1.345 * sigma;
                if r.abs() <= k {
                    1.0
                } else {
                    k / r.abs()
                }
            }
            Robust::Tukey => {
                let c = 4.685 * sigma;
                if r.abs() >= c {
                    0.0
                } else {
                    let u = r / c;
                    (1.0 - u * u) * (1.0 - u * u)
                }
            }
        }
    }
}

/// How an alignment starts and what it fits ([`PrintAligner::align_from`]).
#[derive(Debug, Clone, Copy)]
struct Fit {
    /// The blur variant the last frame ended with.
    tracked_blur: Option<usize>,
    /// The start's shape kept: only a move, a turn and a scale fitted.
    similarity: bool,
    /// From the last frame's print, within a pixel or so (the occluder's
    /// rim is left out, see `iteration`).
    tracking: bool,
    /// A level before the finest that moves the print less than its
    /// tolerance leaves it where it started: for a print the last frame
    /// pinned (seen whole, no occluder). Under the occlusion world's box a
    /// tracked print crept 0.8-1.3 px off the truth with it (`sim --world
    /// occlusion --gain adaptive`, at 18.8 s): there the coarse level's
    /// small moves are the ones the finest level does not make alone.
    coarse_rests: bool,
    /// One of the search's starts: at most `search_max_iterations` a pass.
    searching: bool,
}

impl Fit {
    /// From the network's corners (or any start a few pixels off).
    const FRESH: Fit = Fit {
        tracked_blur: None,
        similarity: false,
        tracking: false,
        coarse_rests: false,
        searching: false,
    };
    /// From the last frame's print.
    const TRACKED: Fit = Fit {
        tracking: true,
        ..Fit::FRESH
    };
}

impl PrintAligner {
    /// Prepares an RGB8 print (tightly packed, top-left corner of the
    /// target first).
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8], config: AlignConfig) -> Result<Self, TemplateError> {
        let (w, h) = (width as usize, height as usize);
        if w < 16 || h < 16 || rgb.len() != w * h * 3 {
            return Err(TemplateError::Invalid(format!(
                "{width}x{height} print with {} bytes",
                rgb.len()
            )));
        }
        if config.min_template_width < 8
            || config.max_template_width < config.min_template_width
            || config.max_pixels < 64
            || config.max_iterations == 0
            || config.search_max_iterations == 0
            || config.tolerance_px.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
            || config.coarse_tolerance_px.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
            || !(0.0..=1.0).contains(&config.min_zncc)
            || !(0.0..=1.0).contains(&config.min_inlier_share)
        {
            return Err(TemplateError::Invalid(format!("invalid alignment settings {config:?}")));
        }
        let gray: Vec<f64> = rgb.chunks_exact(3).map(luma).collect();
        let aspect = h as f64 / w as f64;
        let (mut levels, mut blurred, mut blur_probes, mut sharpness) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for tw in template_widths(&config) {
            let th = ((tw as f64 * aspect).round() as usize).max(4);
            let t = area_resample(&gray, w, h, tw, th);
            let sharp = Self::level(tw, th, aspect, t.clone(), config.max_pixels, 1);
            // The driving pixels' grid indices, where each variant is probed.
            let at: Vec<usize> = sharp
                .q
                .iter()
                .map(|q| {
                    let i = ((q[0] + 1.0) / 2.0 * tw as f64 - 0.5).round() as usize;
                    let j = ((q[1] / aspect + 1.0) / 2.0 * th as f64 - 0.5).round() as usize;
                    j.min(th - 1) * tw + i.min(tw - 1)
                })
                .collect();
            let mut probes = vec![at.iter().map(|&k| t[k]).collect::<Vec<f64>>()];
            let mut variants = Vec::new();
            if config.match_blur {
                // A variant whose inside is too small to drive the update
                // (a blur that wide on a template that small) is left out.
                for sigma in BLUR_SIGMAS {
                    let b = gaussian_blur(&t, tw, th, sigma);
                    let margin = (2.0 * sigma).ceil() as usize;
                    let probe = at.iter().map(|&k| b[k]).collect();
                    let variant = Self::level(tw, th, aspect, b, config.max_pixels, margin);
                    if variant.q.len() >= 64 {
                        probes.push(probe);
                        variants.push(variant);
                    }
                }
            }
            sharpness.push(
                std::iter::once(&sharp)
                    .chain(&variants)
                    .map(|l| crate::perception::verify::sharpness(&l.all_t, tw))
                    .collect(),
            );
            levels.push(sharp);
            blurred.push(variants);
            blur_probes.push(probes);
        }
        let spread = {
            let finest = levels.last().map_or(&[][..], |l: &TemplateLevel| &l.all_t[..]);
            let n = finest.len().max(1) as f64;
            let m = finest.iter().sum::<f64>() / n;
            (finest.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n).sqrt()
        };
        if spread < 10.0 || levels.iter().any(|l| l.q.len() < 64) {
            return Err(TemplateError::Invalid(
                "the print is too plain to align (brightness spread under 10 grey levels)".into(),
            ));
        }
        let displacement = crate::perception::verify::PrintTemplate::from_rgb_as(
            width,
            height,
            rgb,
            crate::perception::verify::VerifyConfig {
                displacement_min_seen: ALIGNER_DISPLACEMENT_MIN_SEEN,
                ..Default::default()
            },
            luma,
        )
        .map_err(TemplateError::Invalid)?;
        Ok(Self {
            aspect,
            levels,
            blurred,
            blur_probes,
            sharpness,
            displacement,
            config,
        })
    }

    /// Loads a PNG or JPEG of the print.
    pub fn load(path: &Path, config: AlignConfig) -> Result<Self, TemplateError> {
        let img = image::open(path)
            .map_err(|e| TemplateError::Load {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?
            .to_rgb8();
        Self::from_rgb(img.width(), img.height(), img.as_raw(), config)
    }

    pub fn config(&self) -> &AlignConfig {
        &self.config
    }

    /// The print at one resolution; the driving pixels keep `margin`
    /// pixels from its outline (a blurred print's outline mixes with a
    /// wall the template does not know).
    fn level(tw: usize, th: usize, aspect: f64, t: Vec<f64>, max_pixels: usize, margin: usize) -> TemplateLevel {
        let q_of = |i: usize, j: usize| {
            [
                (i as f64 + 0.5) / tw as f64 * 2.0 - 1.0,
                ((j as f64 + 0.5) / th as f64 * 2.0 - 1.0) * aspect,
            ]
        };
        // d(pixel)/d(q): the same across and down, since th/tw = aspect.
        let (sx, sy) = (tw as f64 / 2.0, th as f64 / (2.0 * aspect));
        let mut candidates: Vec<(f64, usize, usize, [f64; 2])> = Vec::new();
        let m = margin.max(1);
        for j in m..th.saturating_sub(m) {
            for i in m..tw.saturating_sub(m) {
                let gx = (t[j * tw + i + 1] - t[j * tw + i - 1]) / 2.0 * sx;
                let gy = (t[(j + 1) * tw + i] - t[(j - 1) * tw + i]) / 2.0 * sy;
                let g2 = gx * gx + gy * gy;
                if g2 > 0.0 {
                    candidates.push((g2, i, j, [gx, gy]));
                }
            }
        }
        // The strongest gradients, spread by taking every k-th of them in
        // raster order after the cut (so a single high-contrast block does
        // not take the whole budget).
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
        candidates.truncate((max_pixels * 2).min(candidates.len()));
        candidates.sort_by_key(|c| (c.2, c.1));
        let stride = candidates.len().div_ceil(max_pixels).max(1);
        let (mut q, mut tv, mut sd, mut cell) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut reach_range = Vec::new();
        let (mut reach_q, mut reach_t, mut far_t) = (Vec::new(), Vec::new(), Vec::new());
        let r = FLAT_REACH as isize;
        let at =
            |i: isize, j: isize| t[(j.clamp(0, th as isize - 1) as usize) * tw + i.clamp(0, tw as isize - 1) as usize];
        for (_, i, j, [gx, gy]) in candidates.into_iter().step_by(stride) {
            let [x, y] = q_of(i, j);
            q.push([x, y]);
            let cx = (((x + 1.0) / 2.0 * PHOTO_CELLS.0 as f64) as usize).min(PHOTO_CELLS.0 - 1);
            let cy = (((y / aspect + 1.0) / 2.0 * PHOTO_CELLS.1 as f64) as usize).min(PHOTO_CELLS.1 - 1);
            cell.push((cy * PHOTO_CELLS.0 + cx) as u8);
            let (ii, jj) = (i as isize, j as isize);
            let around = [
                at(ii, jj),
                at(ii - r, jj),
                at(ii + r, jj),
                at(ii, jj - r),
                at(ii, jj + r),
            ];
            let (lo, hi) = around
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
            reach_range.push(hi - lo);
            // The print's inside: where a driving pixel could be.
            let mm = m as isize;
            let inside = |i: isize, j: isize| i >= mm && j >= mm && i < tw as isize - mm && j < th as isize - mm;
            let print_at = |i: isize, j: isize| {
                if inside(i, j) {
                    t[j as usize * tw + i as usize]
                } else {
                    f64::NAN
                }
            };
            for (di, dj) in [(-r, 0), (r, 0), (0, -r), (0, r)] {
                let (ni, nj) = (ii + di, jj + dj);
                reach_q.push([
                    (ni as f64 + 0.5) / tw as f64 * 2.0 - 1.0,
                    ((nj as f64 + 0.5) / th as f64 * 2.0 - 1.0) * aspect,
                ]);
                reach_t.push(print_at(ni, nj));
                far_t.push(print_at(ii + 2 * di, jj + 2 * dj));
            }
            tv.push(t[j * tw + i]);
            sd.push([
                gx * x,
                gy * x,
                gx * y,
                gy * y,
                gx,
                gy,
                -(gx * x * x + gy * x * y),
                -(gx * x * y + gy * y * y),
            ]);
        }
        let spread = {
            let n = t.len().max(1) as f64;
            let (sum, sq) = t.iter().fold((0.0, 0.0), |(a, b), v| (a + v, b + v * v));
            (sq / n - (sum / n) * (sum / n)).max(0.0).sqrt()
        };
        let all_q = (0..th)
            .flat_map(|j| (0..tw).map(move |i| (i, j)))
            .map(|(i, j)| q_of(i, j))
            .collect();
        TemplateLevel {
            width: tw,
            all_q,
            all_t: t,
            q,
            t: tv,
            sd,
            cell,
            reach_range,
            reach_q,
            reach_t,
            far_t,
            spread,
        }
    }

    /// The print's corners in its centred coordinates (TL, TR, BR, BL).
    fn print_corners(&self) -> [Point2<f64>; 4] {
        let a = self.aspect;
        [(-1.0, -a), (1.0, -a), (1.0, a), (-1.0, a)].map(|(x, y)| Point2::new(x, y))
    }

    fn corners_of(&self, h: &Matrix3<f64>) -> Option<Corners> {
        let mut out = [Point2::origin(); 4];
        for (o, c) in out.iter_mut().zip(self.print_corners()) {
            let (x, y) = project(h, [c.x, c.y])?;
            *o = Point2::new(x, y);
        }
        out.iter().all(|p| p.x.is_finite() && p.y.is_finite()).then_some(out)
    }

    /// The template level whose width is nearest (in ratio) to `width`.
    fn nearest_level(&self, width: f64) -> usize {
        let mut best = 0;
        for (k, l) in self.levels.iter().enumerate() {
            if (l.width as f64 / width).ln().abs() < (self.levels[best].width as f64 / width).ln().abs() {
                best = k;
            }
        }
        best
    }

    /// Aligns the print to `frame` from `start` (the print's corners in the
    /// frame's pixels, TL, TR, BR, BL).
    pub fn align(&self, frame: &GrayPyramid<'_>, start: &Corners) -> Result<Alignment, AlignError> {
        self.align_from(frame, start, Fit::FRESH)
    }

    /// [`PrintAligner::align`] for a start of the search that runs after
    /// the first look failed: at most
    /// [`AlignConfig::search_max_iterations`] a pass.
    pub fn align_in_search(&self, frame: &GrayPyramid<'_>, start: &Corners) -> Result<Alignment, AlignError> {
        self.align_from(
            frame,
            start,
            Fit {
                searching: true,
                ..Fit::FRESH
            },
        )
    }

    /// [`PrintAligner::align`] keeping the start's shape: only a move, a
    /// turn and a scale of the print (in its own coordinates) are fitted.
    /// For tracking under an occluder: with half of the print hidden the
    /// perspective of the rest is barely pinned (the hidden side of the
    /// occlusion world's print ran 1.5-3 px out), while between two frames
    /// 33 ms apart the print's shape changes by a fraction of a pixel.
    pub fn align_keeping_shape(&self, frame: &GrayPyramid<'_>, start: &Corners) -> Result<Alignment, AlignError> {
        self.align_from(
            frame,
            start,
            Fit {
                similarity: true,
                ..Fit::TRACKED
            },
        )
    }

    /// How well the sharp print correlates with the frame where `start`
    /// puts it, on the level an alignment from there would begin with: a
    /// ranking of starts that costs one sampling of the print, no
    /// iteration. NaN for a start that cannot be aligned from.
    pub fn start_score(&self, frame: &GrayPyramid<'_>, start: &Corners) -> f64 {
        if !is_convex(start) || signed_area(start).abs() < 16.0 {
            return f64::NAN;
        }
        let Ok(h) = crate::ibvs::depth::homography_from_points(&self.print_corners(), start) else {
            return f64::NAN;
        };
        let across = width_across(start);
        let level = self.schedule(frame, across)[0];
        let scale = level_scale(level);
        let k = self.nearest_level(across / (1usize << level) as f64);
        let values = frame.sample_warped(level, &(scale * h), &self.levels[k].q);
        self.blur_probes[k]
            .first()
            .map_or(f64::NAN, |sharp| zncc_where_seen(sharp, &values))
    }

    /// The pyramid levels an alignment of a print `across` px wide runs
    /// on, coarsest first: the finest level where the print fits the
    /// largest template (with a little slack), and one coarser level first
    /// when the print is still wide enough there.
    fn schedule(&self, frame: &GrayPyramid<'_>, across: f64) -> Vec<usize> {
        let mut fine = 0;
        while fine + 1 < frame.levels()
            && across / (1usize << fine) as f64 > self.config.max_template_width as f64 * 1.25
        {
            fine += 1;
        }
        if fine + 1 < frame.levels() && across / (2usize << fine) as f64 >= COARSE_MIN_WIDTH {
            vec![fine + 1, fine]
        } else {
            vec![fine]
        }
    }

    /// A print aligned on one level starts with the blur the last frame
    /// ended with (the blur the frame has, not the sharp print, which on
    /// a blurred frame costs a second pass); when that fails, the
    /// alignment from the last corners as [`PrintAligner::align`] runs it.
    ///
    /// Between two frames 33 ms apart the print's shape changes by a
    /// fraction of a pixel beyond a move, a turn and a scale. A fit whose
    /// shape changed more than [`SHAPE_JUMP_PX`] has run off: one side of
    /// the print held on an edge of the wall while the other followed
    /// (the paper's start, turned -0.5 degrees: the print 6 px wider than
    /// it is, and the servo's checks passed it). It is aligned again,
    /// first keeping the last frame's shape, then freely from there, as
    /// is a fit that diverged or collapsed; if that too changes the
    /// shape, [`AlignError::ShapeJump`]. Only shapes the frames pin are
    /// judged ([`Alignment::shape_pinned`], this frame's and the last).
    pub fn track(&self, frame: &GrayPyramid<'_>, last: &Alignment) -> Result<Alignment, AlignError> {
        let shape_change = |now: &Corners| crate::ibvs::predict::similarity_misfit(&last.corners, now, &[0, 1, 2, 3]);
        // A shape the frame does not pin (a plain occluder over much of
        // the print, or a fifth of it unseen) is not judged, in this frame
        // or as the last one: `CnnDetector::track` keeps an occluded
        // print's shape, and the servo believes an unpinned one's only
        // beyond a deadband (`ServoCore`'s corner filter); a last shape
        // kept through an occlusion is seconds old.
        let judged = |a: &Alignment| last.shape_pinned() && a.shape_pinned();
        let plain = match self.track_freely(frame, last) {
            Ok(plain) if !judged(&plain) || shape_change(&plain.corners) <= SHAPE_JUMP_PX => return Ok(plain),
            Ok(plain) => plain.iterations,
            // Run off so far that the fit fell apart: the same again.
            Err(AlignError::Diverged(_) | AlignError::Collapsed) => 0,
            Err(e) => return Err(e),
        };
        // Brought near keeping the last frame's shape, then fitted freely
        // from there (on `cargo bench --bench track`'s 48 moves: the two
        // prints that had run off, 6.4 and 37 px, ended 1.1 and 0.1 px
        // off the truth, and the one that had collapsed 0.1 px).
        let near = self.align_from(
            frame,
            &last.corners,
            Fit {
                tracked_blur: Some(last.blur_variant),
                similarity: true,
                ..Fit::TRACKED
            },
        )?;
        let mut again = self.align_from(
            frame,
            &near.corners,
            Fit {
                tracked_blur: Some(near.blur_variant),
                ..Fit::TRACKED
            },
        )?;
        let jump = shape_change(&again.corners);
        // NaN or infinite (no similarity fits) is a jump too.
        let kept_its_shape = jump <= SHAPE_JUMP_PX;
        if judged(&again) && !kept_its_shape {
            return Err(AlignError::ShapeJump(jump));
        }
        // Two fits, each bounded from its own start: the whole move is
        // bounded from the last frame's print as one fit's is.
        again.moved_px = (0..4)
            .map(|i| (again.corners[i] - last.corners[i]).norm())
            .fold(0.0, f64::max);
        if again.moved_px > self.max_shift(width_across(&last.corners)) {
            return Err(AlignError::Diverged(again.moved_px));
        }
        again.iterations += plain + near.iterations;
        Ok(again)
    }

    /// How far a corner may move from its start in one alignment of a
    /// print `across` px wide.
    fn max_shift(&self, across: f64) -> f64 {
        self.config.max_shift_share * across + self.config.max_shift_px
    }

    /// [`PrintAligner::track`] without the test of the print's shape: the
    /// free fit from the last frame's print, which `track` judges (public
    /// so that tests and benches can show what the test changes).
    pub fn track_freely(&self, frame: &GrayPyramid<'_>, last: &Alignment) -> Result<Alignment, AlignError> {
        // A print the last frame pinned lets a coarse level rest where it
        // finds the print in place (see `align_from`).
        let fit = Fit {
            tracked_blur: Some(last.blur_variant),
            coarse_rests: last.shape_pinned(),
            ..Fit::TRACKED
        };
        match self.align_from(frame, &last.corners, fit) {
            Err(_) if last.blur_variant != 0 => self.align_from(
                frame,
                &last.corners,
                Fit {
                    tracked_blur: None,
                    ..fit
                },
            ),
            result => result,
        }
    }

    /// The alignment from `start`, coarse to fine, as `fit` says.
    fn align_from(&self, frame: &GrayPyramid<'_>, start: &Corners, fit: Fit) -> Result<Alignment, AlignError> {
        let Fit {
            tracked_blur,
            similarity,
            tracking,
            coarse_rests,
            searching,
        } = fit;
        let cfg = &self.config;
        if !is_convex(start) || signed_area(start).abs() < 16.0 {
            return Err(AlignError::Degenerate);
        }
        let mut h = crate::ibvs::depth::homography_from_points(&self.print_corners(), start)
            .map_err(|_| AlignError::Degenerate)?;
        let across = width_across(start);
        if across < cfg.min_template_width as f64 {
            return Err(AlignError::TooSmall(across));
        }
        let max_shift = self.max_shift(across);
        let schedule = self.schedule(frame, across);
        let mut iterations = 0;
        let mut final_variant = 0;
        // The frame's light (gain, bias) over the print, carried from
        // iteration to iteration and level to level.
        let mut light = (f64::NAN, f64::NAN);
        for (n, &level) in schedule.iter().enumerate() {
            let scale = level_scale(level);
            let k = self.nearest_level(across / (1usize << level) as f64);
            // The blur is judged only where the print already sits (a
            // blurred print correlates better with a misplaced start than
            // the sharp one does): the first level starts sharp, a later
            // one from the estimate of the level before; after a pass, a
            // print blurred differently that correlates better with the
            // frame there runs the level again, at most twice.
            // A tracked print aligned on one level starts with the blur
            // its last frame ended with: it sits where the print already
            // is. (A coarse level's template is another, and its result
            // picks the finest level's blur.)
            let finest = n + 1 == schedule.len();
            let mut variant = match (n, tracked_blur) {
                (0, Some(v)) if finest && v <= self.blurred[k].len() => v,
                (0, _) => 0,
                _ => self.blur_variant(frame, level, k, &(scale * h)),
            };
            let pause_tolerance = PAUSE_TOLERANCE_PX.max(cfg.tolerance_px);
            let level_start = h;
            // The tracked passes of this level whose end asked for
            // another variant (empty, so never allocated, for a fresh fit).
            let mut ran: Vec<RanPass> = Vec::new();
            for pass_index in 0..MAX_LEVEL_PASSES {
                let template = self.variant(k, variant);
                let mut pass = LevelPass {
                    until: if searching {
                        cfg.search_max_iterations
                    } else {
                        usize::MAX
                    },
                    ..LevelPass::default()
                };
                let run = |h: &mut Matrix3<f64>, light: &mut (f64, f64), pass: &mut LevelPass, tolerance: f64| {
                    self.align_level(
                        frame, level, template, &scale, h, start, max_shift, tolerance, light, similarity, tracking,
                        pass,
                    )
                };
                // A level before the finest need only bring the print
                // within the finest level's reach (`coarse_tolerance_px`).
                // From the network's corners the finest level's pass
                // pauses at PAUSE_TOLERANCE_PX for the blur: another
                // variant then runs the level again, and the iterations
                // from there to the fine tolerance were spent on the
                // wrong print (2-15 of a pass of 5-21 on the renders of
                // `bench-perception`); the same variant resumes the pass
                // where it paused, exactly as if it had not. A tracked
                // print starts with the blur it ended with and rarely
                // changes it: it does not pause.
                let pauses = finest && !tracking;
                let tolerance = if !finest {
                    cfg.coarse_tolerance_px.max(cfg.tolerance_px)
                } else if pauses {
                    pause_tolerance
                } else {
                    cfg.tolerance_px
                };
                iterations += run(&mut h, &mut light, &mut pass, tolerance)?;
                let next = self.blur_variant(frame, level, k, &(scale * h));
                if next == variant {
                    // A pass that already converged resumes with nothing
                    // to do.
                    if pauses {
                        iterations += run(&mut h, &mut light, &mut pass, cfg.tolerance_px)?;
                    }
                    break;
                }
                // A tracked print whose blur cycles: at each pass's end
                // the blur asks for a variant this level ran already (an
                // occluder's sharp edge over a blurred print correlates
                // with the sharp one), or the passes are spent. The pass
                // whose print explained the frame best (its least mean
                // absolute residual) is kept. A third pass used to run and
                // be kept whatever it explained: a still tracked print at
                // the paper's goal under the occlusion world's box ran
                // 14-16 iterations a frame and ended on the sharp print
                // with the box in its light (mean residual 19 against the
                // blurred print's 8.7; `cargo bench --bench track`). A
                // fresh fit keeps its third pass: it starts from the second
                // one's end, nearer the print than the first one's start,
                // and with the choice instead `eval-scenes` lost a few
                // hundredths of a pixel in every category (0.26 -> 0.29 px).
                if tracking {
                    let explained = pass.best.map_or(f64::INFINITY, |(cost, _)| cost);
                    ran.push(RanPass {
                        variant,
                        h,
                        light,
                        explained: if explained.is_nan() { f64::INFINITY } else { explained },
                    });
                    if pass_index + 1 == MAX_LEVEL_PASSES || ran.iter().any(|r| r.variant == next) {
                        if let Some(kept) = ran.iter().min_by(|a, b| a.explained.total_cmp(&b.explained)) {
                            (variant, h, light) = (kept.variant, kept.h, kept.light);
                        }
                        break;
                    }
                }
                variant = next;
            }
            if finest {
                final_variant = variant;
            } else if coarse_rests && self.within_tolerance(&level_start, &h, level) {
                // A level before the finest need only bring the print
                // within the finest level's reach; one that moved it less
                // than its own tolerance found it there already, and its
                // own optimum (another template, resampled and blurred
                // differently) lies a tenth of its pixel or so off the
                // finest level's: kept, it cost a still tracked print at
                // the paper's goal three more iterations there, every
                // frame, to take it back.
                h = level_start;
            }
        }
        let corners = self.corners_of(&h).ok_or(AlignError::Collapsed)?;
        // The match is judged at about 64 px across, where a sample
        // averages enough pixels that sensor noise and JPEG do not decide
        // it (the geometry was settled at the finest level).
        let mut level = 0;
        while level + 1 < frame.levels() && across / (1usize << level) as f64 > SCORE_WIDTH * 1.25 {
            level += 1;
        }
        // Judged against the print blurred as much as the frame is there,
        // by the frame's own sharpness (not by the score, which a blurred
        // print raises on anything smooth: the servo's verification reads
        // the blur the same way).
        let k = self.nearest_level(across / (1usize << level) as f64);
        let (variant, samples) = self.sharpness_variant(frame, &h, k, level);
        let template = self.variant(k, variant);
        let (mut score, mut inlier_share) = self.final_score(&samples, template);
        // What a plain occluder hides, once: for the occluded score and
        // for the share that decides whether the shape is pinned.
        let hidden = hidden_by_flat(&samples, &template.all_t, template.width, light);
        let mut occluded_path = false;
        if score.is_nan() || score < cfg.min_zncc || inlier_share.is_nan() || inlier_share < cfg.min_inlier_share {
            // A plain occluder over up to about half of the print: scored
            // without what it hides, on finer cells, with higher bars.
            let occluded = self.occluded_score(&samples, template, &hidden);
            let passes = if tracking {
                occluded.passes_with(OCCLUDED_TRACKED_MIN_ZNCC)
            } else {
                occluded.passes()
            };
            if !passes {
                return Err(AlignError::PoorMatch {
                    score,
                    inliers: inlier_share * 100.0,
                });
            }
            (score, inlier_share) = (occluded.score, occluded.share);
            occluded_path = true;
        }
        // A fresh fit that misplaces the print still has other starts to
        // try here (the rebuilt ones, the second look, the edges). A
        // tracked one is judged by the servo's own displacement test,
        // which it runs on every frame it would fly on and after which it
        // looks afresh on the same frame (`ServoCore::step`): run here
        // too, the test cost a tracked frame in ibvs_node about a sixth of
        // its time (`perf` of `make latency`).
        if !tracking {
            let displaced = self
                .displacement
                .displaced_cells_with(&corners, |x, y| frame.sample(0, x, y));
            if displaced.misplaced() {
                return Err(AlignError::Misplaced {
                    displaced: displaced.displaced,
                    judged: displaced.judged,
                });
            }
        }
        let moved_px = (0..4).map(|i| (corners[i] - start[i]).norm()).fold(0.0, f64::max);
        let hidden_share = hidden_share(&samples, &hidden, (cfg.dark_clip as f64, cfg.bright_clip as f64));
        Ok(Alignment {
            corners,
            score,
            inlier_share,
            iterations,
            moved_px,
            blur_variant: final_variant,
            occluded: occluded_path,
            hidden_share,
        })
    }

    /// Whether the print moved less from `before` to `after` than a level
    /// before the finest must bring it (`coarse_tolerance_px`, in the
    /// pixels of pyramid level `level`).
    fn within_tolerance(&self, before: &Matrix3<f64>, after: &Matrix3<f64>, level: usize) -> bool {
        let tolerance = self.config.coarse_tolerance_px.max(self.config.tolerance_px);
        match (self.corners_of(before), self.corners_of(after)) {
            (Some(a), Some(b)) => {
                (0..4).map(|i| (a[i] - b[i]).norm()).fold(0.0, f64::max) / ((1usize << level) as f64) < tolerance
            }
            _ => false,
        }
    }

    /// The print at template level `k`: sharp (variant 0) or blurred
    /// (`blurred[k][variant - 1]`).
    fn variant(&self, k: usize, variant: usize) -> &TemplateLevel {
        match variant {
            0 => &self.levels[k],
            v => &self.blurred[k][v - 1],
        }
    }

    /// Which variant of the print at template level `k` correlates best
    /// with the frame where `hl` (the warp into pyramid level `level`)
    /// puts it; a blurred one must beat the sharper ones by
    /// [`BLUR_MARGIN`].
    fn blur_variant(&self, frame: &GrayPyramid<'_>, level: usize, k: usize, hl: &Matrix3<f64>) -> usize {
        if self.blurred[k].is_empty() {
            return 0;
        }
        let values = frame.sample_warped(level, hl, &self.levels[k].q);
        let scores: Vec<f64> = self.blur_probes[k]
            .iter()
            .map(|p| zncc_where_seen(p, &values))
            .collect();
        let mut best = 0;
        for (j, s) in scores.iter().enumerate().skip(1) {
            if *s > scores[best] + BLUR_MARGIN || (scores[best].is_nan() && s.is_finite()) {
                best = j;
            }
        }
        best
    }

    /// The variant of the print at template level `k` whose
    /// [`crate::perception::verify::sharpness`] is nearest the frame's
    /// where `h` puts the print (pyramid level `level`), and the frame's
    /// brightness at each of the level's pixels (NaN outside the frame;
    /// every variant of a level shares that grid).
    fn sharpness_variant(
        &self,
        frame: &GrayPyramid<'_>,
        h: &Matrix3<f64>,
        k: usize,
        level: usize,
    ) -> (usize, Vec<f64>) {
        let template = &self.levels[k];
        let scale = level_scale(level);
        let values = frame.sample_warped(level, &(scale * h), &template.all_q);
        let seen = crate::perception::verify::sharpness(&values, template.width);
        let mut nearest = (0, f64::INFINITY);
        for (j, v) in self.sharpness[k].iter().enumerate() {
            let distance = (v / seen).ln().abs();
            if distance < nearest.1 {
                nearest = (j, distance);
            }
        }
        (nearest.0, values)
    }

    /// Gauss-Newton on one pyramid level, updating `h`; the iterations
    /// run.
    #[allow(clippy::too_many_arguments)]
    fn align_level(
        &self,
        frame: &GrayPyramid<'_>,
        level: usize,
        template: &TemplateLevel,
        scale: &Matrix3<f64>,
        h: &mut Matrix3<f64>,
        start: &Corners,
        max_shift: f64,
        tolerance_px: f64,
        light: &mut (f64, f64),
        similarity: bool,
        tracking: bool,
        pass: &mut LevelPass,
    ) -> Result<usize, AlignError> {
        let cfg = &self.config;
        let mut iterations = 0;
        let LevelPass {
            next: first,
            sigma,
            best,
            around,
            ended,
            until,
        } = pass;
        if *ended {
            return Ok(0);
        }
        for k in *first..cfg.max_iterations.min(*until) {
            iterations += 1;
            *first = k + 1;
            // Huber while the scale of the residuals is still that of the
            // start's misalignment, then Tukey, which gives an occluder no
            // weight at all.
            let robust = if k < 2 { Robust::Huber } else { Robust::Tukey };
            let hl = scale * *h;
            // The cost over which this iteration's step would be undone
            // and the pass ended: past it the step is not worth solving.
            let worse_than = match *best {
                Some((c, _)) if k >= 3 => c * WORSE_STEP,
                _ => f64::INFINITY,
            };
            let (dp, cost) = self.iteration(
                frame, level, template, &hl, robust, sigma, light, similarity, tracking, around, worse_than,
            )?;
            match *best {
                Some((_, previous)) if cost > worse_than => {
                    *h = previous;
                    *ended = true;
                    break;
                }
                Some((c, _)) if cost >= c => {}
                _ => *best = Some((cost, *h)),
            }
            let inv = warp_matrix(&dp).try_inverse().ok_or(AlignError::Singular)?;
            let before = self.corners_of(h).ok_or(AlignError::Collapsed)?;
            *h *= inv;
            let after = self.corners_of(h).ok_or(AlignError::Collapsed)?;
            if !is_convex(&after) {
                return Err(AlignError::Collapsed);
            }
            let moved = (0..4).map(|i| (after[i] - start[i]).norm()).fold(0.0, f64::max);
            if moved > max_shift {
                return Err(AlignError::Diverged(moved));
            }
            let change = (0..4).map(|i| (after[i] - before[i]).norm()).fold(0.0, f64::max) / (1usize << level) as f64;
            if change < tolerance_px {
                // Paused at a looser tolerance, it resumes only if it has
                // not converged to the configured one already.
                *ended = change < cfg.tolerance_px;
                break;
            }
        }
        Ok(iterations)
    }

    /// One Gauss-Newton step: the frame sampled at the driving pixels, the
    /// gain and bias fitted, the robust weights, and the update. Returns
    /// the update and the mean absolute residual before it; when that is
    /// over `worse_than` (the pass will undo the step and end), a zero
    /// update without the weights and the normal equations, and without
    /// the residuals' scale in `sigma` (an ended pass never reads it).
    /// Such a step's normal equations are then never solved: where they
    /// were singular the pass ends at its best estimate instead of the
    /// alignment failing with [`AlignError::Singular`].
    // `k` indexes the template's parallel arrays and the sampled values.
    #[allow(clippy::needless_range_loop, clippy::too_many_arguments)]
    fn iteration(
        &self,
        frame: &GrayPyramid<'_>,
        level: usize,
        template: &TemplateLevel,
        hl: &Matrix3<f64>,
        robust: Robust,
        sigma: &mut f64,
        light: &mut (f64, f64),
        similarity: bool,
        tracking: bool,
        cache: &mut AroundCache,
        worse_than: f64,
    ) -> Result<(SVector<f64, 8>, f64), AlignError> {
        let cfg = &self.config;
        let n = template.q.len();
        let (lo, hi) = (cfg.dark_clip as f64, cfg.bright_clip as f64);
        let mut values = frame.sample_warped(level, hl, &template.q);
        for v in &mut values {
            // NaN (unseen) fails both comparisons and stays NaN.
            if !(*v > lo && *v < hi) {
                *v = f64::NAN;
            }
        }
        // Tracking: the frame at each driving pixel's four neighbours
        // FLAT_REACH template pixels away (where `reach_range` measured the
        // print, in one batch), for the flat test and the rim below. From
        // the network's corners, a few pixels off, the flat test reads the
        // frame FLAT_REACH of the level's pixels away instead and the rim
        // is not tested: with the template's neighbours and the rim, the
        // held-out occlusion renders verified 235 of 265 full views instead
        // of 241 (alignments 14-22 px off that the occluded acceptance
        // took), and the rim alone cost 2 of them.
        // The template's neighbours, for the rim test (tracking only).
        let mut around: &[f64] = &[];
        if robust == Robust::Tukey && light.0.is_finite() {
            let of = if tracking {
                Neighbours::Template
            } else {
                Neighbours::Frame
            };
            let neighbours = cache.around(frame, level, hl, template, self.corners_of(hl), of);
            if tracking {
                around = neighbours;
            }
            for k in 0..n {
                let v = values[k];
                if !v.is_finite() {
                    continue;
                }
                let (lo_v, hi_v) = neighbours[4 * k..4 * k + 4]
                    .iter()
                    .filter(|u| u.is_finite())
                    .fold((v, v), |(a, b), u| (a.min(*u), b.max(*u)));
                let span = hi_v - lo_v;
                if span < FLAT_RANGE && span < FLAT_SHARE * light.0 * template.reach_range[k] {
                    values[k] = f64::NAN;
                }
            }
        }
        let seen = values.iter().filter(|v| v.is_finite()).count();
        if (seen as f64) < 0.2 * n as f64 || seen < 32 {
            return Err(AlignError::TooFewPixels(100.0 * seen as f64 / n as f64));
        }
        // Weights of the previous residuals' scale (all 1 on the first
        // iteration of a level), then the photometric fit under them.
        let weight_of_residual = |k: usize, r: f64, sigma: f64| -> f64 {
            if !values[k].is_finite() {
                return 0.0;
            }
            if !sigma.is_finite() {
                return 1.0;
            }
            robust.weight(r, sigma)
        };
        let weight_of = |k: usize, gain: f64, bias: f64, sigma: f64| -> f64 {
            weight_of_residual(k, (values[k] - bias) / gain - template.t[k], sigma)
        };
        // The light: from the last iteration's (the first iteration of an
        // alignment starts from the best of a plain least-squares fit over
        // the whole print and one per cell, by the residuals' lower
        // quantile: an occluder over half of the print drags the plain fit's
        // gain to zero), then refitted twice under Tukey weights at the
        // inliers' scale. A plain fit under an occluder that dark and that
        // large collapses.
        let plain = |sums: &LightSums| sums.solve();
        // One buffer for every residual scale of this iteration.
        let mut scratch: Vec<u64> = Vec::with_capacity(n);
        let (mut gain, mut bias) = if light.0.is_finite() && light.0 > 0.0 {
            *light
        } else {
            let mut global = LightSums::default();
            let mut cell_sums = [LightSums::default(); PHOTO_CELLS.0 * PHOTO_CELLS.1];
            for k in (0..n).filter(|k| values[*k].is_finite()) {
                global.add(1.0, template.t[k], values[k]);
                cell_sums[template.cell[k] as usize].add(1.0, template.t[k], values[k]);
            }
            let mut best = (f64::INFINITY, plain(&global));
            for (g, b) in std::iter::once(plain(&global)).chain(cell_sums.iter().map(plain)) {
                if !(g.is_finite() && g > 0.02) {
                    continue;
                }
                // Most candidates lose to the best so far: a count tells
                // that without the selection (13 selections over every
                // driving pixel were 7 % of a tracked frame's iterations,
                // `perf` of `make latency`).
                if best.0.is_finite() && !scale_under_is_below(&values, &template.t, (g, b), best.0) {
                    continue;
                }
                let cost = scale_under(&values, &template.t, (g, b), &mut scratch);
                if cost < best.0 {
                    best = (cost, (g, b));
                }
            }
            best.1
        };
        let mut light_scale = f64::INFINITY;
        let mut light_residuals: Vec<f64> = Vec::with_capacity(n);
        // The light before the last refit and the residuals' scale under
        // it (see LIGHT_REFIT_MAX_GROWTH).
        let mut before_refit: Option<((f64, f64), f64)> = None;
        for _ in 0..2 {
            if !(gain.is_finite() && gain > 0.0) {
                break;
            }
            // The seen pixels' residuals under this light, once for its
            // scale and its weights.
            light_residuals.clear();
            light_residuals.extend(
                values
                    .iter()
                    .zip(&template.t)
                    .filter(|(v, _)| v.is_finite())
                    .map(|(v, t)| (v - bias) / gain - t),
            );
            scratch.clear();
            scratch.extend(light_residuals.iter().map(|r| r.abs().to_bits()));
            let scale = lower_scale(&mut scratch).max(2.0);
            if let Some((light_before, scale_before)) = before_refit.filter(|_| tracking) {
                if scale > LIGHT_REFIT_MAX_GROWTH * scale_before {
                    (gain, bias) = light_before;
                    break;
                }
            }
            before_refit = Some(((gain, bias), scale));
            light_scale = scale;
            let mut sums = LightSums::default();
            let seen = (0..n).filter(|k| values[*k].is_finite());
            for (k, r) in seen.zip(&light_residuals) {
                let w = Robust::Tukey.weight(*r, scale);
                if w > 0.0 {
                    sums.add(w, template.t[k], values[k]);
                }
            }
            let (g, b) = sums.solve();
            if !(g.is_finite() && g > 0.0) {
                break;
            }
            (gain, bias) = (g, b);
        }
        // A dark room at 15 % brightness still fits a gain of 0.05 and
        // aligns; below 0.02 the frame barely follows the print at all.
        if gain.is_nan() || gain <= 0.02 {
            return Err(AlignError::NoContrast(gain));
        }
        // The print's 4 x 3 cells: the light is fitted per cell (a lamp's
        // glow over one corner, a window on one side), not only globally,
        // under the global fit's weights (at the light's own scale on a
        // level's first iteration), all cells in one pass; a cell that
        // cannot be fitted (too few pixels seen, no contrast) keeps the
        // global light.
        *light = (gain, bias);
        let cell_sigma = if sigma.is_finite() { *sigma } else { light_scale };
        let mut cell_sums = [LightSums::default(); PHOTO_CELLS.0 * PHOTO_CELLS.1];
        for k in 0..n {
            let w = weight_of(k, gain, bias, cell_sigma);
            if w > 0.0 {
                cell_sums[template.cell[k] as usize].add(w, template.t[k], values[k]);
            }
        }
        let mut cells = [(gain, bias); PHOTO_CELLS.0 * PHOTO_CELLS.1];
        for (cell, sums) in cells.iter_mut().zip(&cell_sums) {
            let (g, b) = sums.solve();
            if g.is_finite() && g > 0.2 * gain && g < 5.0 * gain {
                *cell = (g, b);
            }
        }
        let light_of = |k: usize| cells[template.cell[k] as usize];
        // Each pixel's residual under its cell's light, once for the scale,
        // the weights and the step (NaN where unseen).
        let residuals: Vec<f64> = (0..n)
            .map(|k| {
                let (g, b) = light_of(k);
                (values[k] - b) / g - template.t[k]
            })
            .collect();
        scratch.clear();
        scratch.extend(
            (0..n)
                .filter(|k| values[*k].is_finite())
                .map(|k| residuals[k].abs().to_bits()),
        );
        let mean_abs = scratch.iter().map(|b| f64::from_bits(*b)).sum::<f64>() / scratch.len().max(1) as f64;
        // The pass undoes this step and ends: the rest would be thrown
        // away (the last iteration of every still tracked frame).
        if mean_abs > worse_than {
            return Ok((SVector::zeros(), mean_abs));
        }
        *sigma = lower_scale(&mut scratch).max(2.0);
        let mut weights: Vec<f64> = (0..n).map(|k| weight_of_residual(k, residuals[k], *sigma)).collect();
        if !around.is_empty() {
            // The rim of an occluder: its edge covers the pixels along it
            // partly (and the frame's blur mixes it in), so they show
            // neither the print nor the occluder, their residuals are a
            // fraction of the occluder's and stay under Tukey's cut, and
            // the flat test, which needs the frame flat on both sides,
            // misses them. On the occlusion world's box edge over the
            // print's inner border (-30 to -60 grey levels at a scale of
            // 19) they drew the hidden corner 2 px off. A driving pixel is
            // left out when, along one of the four directions, the frame
            // FLAT_REACH and twice that away is the same flat occluder:
            // flat between the two, off the print at both (beyond Tukey's
            // cut), and either flat where the print is not or off the
            // print's brightness by LEVEL_MISMATCH of its spread (the
            // tests of `hidden_by_flat`). Clipped samples are not an
            // occluder (the pixels beside a clipped white block are
            // sound).
            let cut = 4.685 * *sigma;
            for (k, w) in weights.iter_mut().enumerate() {
                if *w <= 0.0 {
                    continue;
                }
                let (g, b) = light_of(k);
                let off = |u: f64, t: f64| u > lo && u < hi && t.is_finite() && ((u - b) / g - t).abs() >= cut;
                let rim = (0..4).any(|d| {
                    let (u, t) = (around[4 * k + d], template.reach_t[4 * k + d]);
                    let t2 = template.far_t[4 * k + d];
                    if !off(u, t) || !t2.is_finite() {
                        return false;
                    }
                    let (q, qd) = (template.q[k], template.reach_q[4 * k + d]);
                    let far = [2.0 * qd[0] - q[0], 2.0 * qd[1] - q[1]];
                    let Some(u2) = project(hl, far).and_then(|(x, y)| frame.sample(level, x, y)) else {
                        return false;
                    };
                    let span = (u2 - u).abs();
                    let mismatch = LEVEL_MISMATCH * template.spread;
                    span < FLAT_RANGE
                        && off(u2, t2)
                        && (span < FLAT_SHARE * g * (t2 - t).abs()
                            || (((u - b) / g - t).abs() > mismatch && ((u2 - b) / g - t2).abs() > mismatch))
                });
                if rim {
                    *w = 0.0;
                }
            }
        }
        // Plain arrays, not nalgebra's checked indexing: the same sums in
        // the same order (the track bench: 4-6 % off a tracked frame).
        let mut upper = [[0.0f64; 8]; 8];
        let mut g = [0.0f64; 8];
        for k in 0..n {
            let w = weights[k];
            if w <= 0.0 {
                continue;
            }
            let r = residuals[k];
            let j = &template.sd[k];
            // Rank-one update of the upper triangle.
            for a in 0..8 {
                let wa = w * j[a];
                g[a] += wa * r;
                for b in a..8 {
                    upper[a][b] += wa * j[b];
                }
            }
        }
        let hess = SMatrix::<f64, 8, 8>::from_fn(|a, b| if a <= b { upper[a][b] } else { upper[b][a] });
        let grad = SVector::<f64, 8>::from_row_slice(&g);
        let dp = if similarity {
            // Only a move, a turn and a scale of the print in its own
            // (isotropic) coordinates: p = S q, q = (scale, turn, tx, ty).
            let mut basis = SMatrix::<f64, 8, 4>::zeros();
            basis[(0, 0)] = 1.0;
            basis[(3, 0)] = 1.0;
            basis[(1, 1)] = 1.0;
            basis[(2, 1)] = -1.0;
            basis[(4, 2)] = 1.0;
            basis[(5, 3)] = 1.0;
            let reduced = basis.transpose() * hess * basis;
            let dq = reduced
                .cholesky()
                .ok_or(AlignError::Singular)?
                .solve(&(basis.transpose() * grad));
            basis * dq
        } else {
            hess.cholesky().ok_or(AlignError::Singular)?.solve(&grad)
        };
        if dp.iter().any(|v| !v.is_finite()) {
            return Err(AlignError::Singular);
        }
        Ok((dp, mean_abs))
    }

    /// How well the aligned print matches the frame: the median ZNCC over
    /// a 4 x 3 grid of the print's cells, leaving out cells the frame shows
    /// flat (an occluder, a washed-out spot: no evidence either way) and
    /// cells the print has no texture in; and the share of the print's
    /// pixels in the cells scored. A global ZNCC cannot tell a plain
    /// occluder over a third of the print from a mismatch.
    ///
    /// `samples` is the frame at each of the template's pixels (NaN
    /// outside it), as [`PrintAligner::sharpness_variant`] sampled it.
    fn final_score(&self, samples: &[f64], template: &TemplateLevel) -> (f64, f64) {
        const CELLS: (usize, usize) = (4, 3);
        let (lo, hi) = (self.config.dark_clip as f64, self.config.bright_clip as f64);
        let tw = template.width;
        let th = template.all_q.len() / tw;
        let mut cells: Vec<Vec<(f64, f64)>> = vec![Vec::new(); CELLS.0 * CELLS.1];
        for (k, (t, &v)) in template.all_t.iter().zip(samples).enumerate() {
            let (i, j) = (k % tw, k / tw);
            let cell = (j * CELLS.1 / th.max(1)).min(CELLS.1 - 1) * CELLS.0 + (i * CELLS.0 / tw).min(CELLS.0 - 1);
            // NaN (outside the frame) fails both comparisons.
            if v > lo && v < hi {
                cells[cell].push((*t, v));
            }
        }
        let total = template.all_q.len() as f64;
        let mut scores = Vec::new();
        let mut scored_pixels = 0usize;
        for pairs in &cells {
            let n = pairs.len() as f64;
            if pairs.len() < 16 {
                continue;
            }
            let (mt, mi) = pairs.iter().fold((0.0, 0.0), |(a, b), (t, i)| (a + t, b + i));
            let (mt, mi) = (mt / n, mi / n);
            let (mut stt, mut sii, mut sti) = (0.0, 0.0, 0.0);
            for (t, i) in pairs {
                stt += (t - mt) * (t - mt);
                sii += (i - mi) * (i - mi);
                sti += (t - mt) * (i - mi);
            }
            // Flat in the print (nothing to compare) or in the frame.
            if stt < n * 16.0 || sii < n * 4.0 {
                continue;
            }
            scores.push(sti / (stt * sii).sqrt());
            scored_pixels += pairs.len();
        }
        if scores.len() < 4 {
            return (0.0, scored_pixels as f64 / total);
        }
        (median(&mut scores), scored_pixels as f64 / total)
    }
}

/// How much the first Tukey refit of the light may raise the residuals'
/// lower scale ([`lower_scale`]) before a tracked print undoes it (the
/// second refit starts from a light that passed, and is not measured). Under a box
/// over half of the print the residuals' scale is large to begin with
/// (the print's visible part blurred, in the box's shadow), Tukey's cut
/// then takes the box in, and the refit's least squares over box and
/// print drags the gain towards the box's flat face: on the held-out
/// occlusion render 181 (a box over 55 % of a 150 px print) from the true
/// corners, 0.63 -> 0.09, the scale 94 -> 480, and the fit ran 97 px off.
/// A refit that leaves the print's pixels explained twice as badly as the
/// light it started from has fitted the occluder. In the occlusion world's 20 s
/// flight (`sim --world occlusion --detector cnn --gain adaptive`) the
/// tracked print no longer creeps under the box at the end: the true
/// corners' error converges at 6.83 s instead of 19.33 s, the drone ends
/// 3.7 mm from the goal instead of 28.7. A fresh fit keeps the refit: a
/// fit from the network's corners onto something else diverges that way,
/// and undone there it settled once on part of a poster that the servo
/// then flew on (the independent poster wall 213 at seed 8000, the one
/// false accept of 2,160), where it had gained one held-out occlusion
/// view of 265.
const LIGHT_REFIT_MAX_GROWTH: f64 = 2.0;

/// The finer cells (across, down) of [`PrintAligner::occluded_score`].
const OCCLUDED_CELLS: (usize, usize) = (8, 6);
/// A cell with less than this share of its pixels seen (not hidden, not
/// outside the frame, not clipped) is left out of the occluded score.
const OCCLUDED_MIN_CELL_SEEN: f64 = 0.7;
/// The occluded score's bars: the median cell ZNCC over the cells scored,
/// the share of the print's pixels in them, and, of the cells off the
/// outer ring (a card's outline matches the print's border, not its
/// inside), how many must be scored and their median.
const OCCLUDED_MIN_ZNCC: f64 = 0.6;
/// The occluded score's median cell ZNCC bar where the print is tracked
/// from the last frame's, within a pixel or so. As an occluder's edge
/// crosses the print's features the cells along it dip: in the occlusion
/// world's 20 s runs at 33 ms (the box over 55-60 % of the print near the
/// end) the tracked score fell from 0.85 to 0.70 over a dozen frames and
/// then to 0.5996 for one, the lone refused frame of 5 runs in 24. A
/// print verified on the last frame is not replaced by a look-alike at
/// the same place between two frames, and the servo still verifies every
/// frame on its own bars (`PrintTemplate::check_occluded`, 0.7).
const OCCLUDED_TRACKED_MIN_ZNCC: f64 = 0.5;
const OCCLUDED_MIN_SHARE: f64 = 0.3;
const OCCLUDED_MIN_INNER_CELLS: usize = 2;
const OCCLUDED_MIN_INNER_ZNCC: f64 = 0.4;

/// The match of an aligned print with a plain occluder left out (see
/// [`PrintAligner::occluded_score`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct OccludedScore {
    pub score: f64,
    pub share: f64,
    pub inner_score: f64,
    pub inner_cells: usize,
}

impl OccludedScore {
    pub fn passes(&self) -> bool {
        self.passes_with(OCCLUDED_MIN_ZNCC)
    }

    /// [`OccludedScore::passes`] with the median cell ZNCC's bar
    /// `min_zncc` (lower where the print is tracked, see
    /// [`OCCLUDED_TRACKED_MIN_ZNCC`]).
    pub fn passes_with(&self, min_zncc: f64) -> bool {
        self.score >= min_zncc
            && self.share >= OCCLUDED_MIN_SHARE
            && self.inner_cells >= OCCLUDED_MIN_INNER_CELLS
            && self.inner_score >= OCCLUDED_MIN_INNER_ZNCC
    }
}

/// Which samples of a `width`-wide grid a plain occluder hides: where the
/// frame `frame` spans under [`FLAT_RANGE`] grey levels over the sample
/// and its neighbours [`FLAT_REACH`] samples away, and either under
/// [`FLAT_SHARE`] of what the print `print` spans there under the light
/// `(gain, bias)`, or off the print's brightness there by more than
/// [`LEVEL_MISMATCH`] of the print's spread (a flat print area under a
/// box of another colour); then grown by [`FLAT_REACH`] samples over the
/// occluder's own edge. NaN samples are not hidden: they are not seen at
/// all.
pub(crate) fn hidden_by_flat(frame: &[f64], print: &[f64], width: usize, light: (f64, f64)) -> Vec<bool> {
    let height = frame.len() / width.max(1);
    let r = FLAT_REACH as isize;
    let cross = [(0, 0), (-r, 0), (r, 0), (0, -r), (0, r)];
    let at = |i: isize, j: isize| -> Option<usize> {
        (i >= 0 && j >= 0 && i < width as isize && j < height as isize).then(|| j as usize * width + i as usize)
    };
    let span = |v: &[f64], i: isize, j: isize| -> f64 {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (di, dj) in cross {
            if let Some(u) = at(i + di, j + dj).map(|k| v[k]).filter(|u| u.is_finite()) {
                lo = lo.min(u);
                hi = hi.max(u);
            }
        }
        hi - lo
    };
    let (gain, bias) = if light.0.is_finite() && light.0 > 0.0 && light.1.is_finite() {
        light
    } else {
        return vec![false; frame.len()];
    };
    let n = print.len().max(1) as f64;
    let mean = print.iter().sum::<f64>() / n;
    let spread = (print.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
    let core: Vec<bool> = (0..frame.len())
        .map(|k| {
            if !frame[k].is_finite() {
                return false;
            }
            let (i, j) = ((k % width) as isize, (k / width) as isize);
            let seen = span(frame, i, j);
            seen < FLAT_RANGE
                && (seen < FLAT_SHARE * gain * span(print, i, j)
                    || (frame[k] - (gain * print[k] + bias)).abs() > LEVEL_MISMATCH * gain * spread)
        })
        .collect();
    (0..frame.len())
        .map(|k| {
            let (i, j) = ((k % width) as isize, (k / width) as isize);
            frame[k].is_finite() && cross.iter().any(|(di, dj)| at(i + di, j + dj).is_some_and(|m| core[m]))
        })
        .collect()
}

/// See [`hidden_by_flat`].
const LEVEL_MISMATCH: f64 = 0.5;

/// The share of the template's pixels seen in the frame (inside it and
/// not clipped) that [`hidden_by_flat`] marked `hidden`; 0 without a light
/// (nothing is marked then).
fn hidden_share(samples: &[f64], hidden: &[bool], (lo, hi): (f64, f64)) -> f64 {
    let (mut seen, mut flat) = (0usize, 0usize);
    for (v, h) in samples.iter().zip(hidden) {
        if *v > lo && *v < hi {
            seen += 1;
            flat += usize::from(*h);
        }
    }
    if seen == 0 {
        0.0
    } else {
        flat as f64 / seen as f64
    }
}

impl PrintAligner {
    /// The final match with a plain occluder left out: the template's
    /// pixels the frame shows flat where the print is not
    /// ([`hidden_by_flat`]) are not compared, the print is cut into the
    /// finer [`OCCLUDED_CELLS`], a cell mostly hidden, outside the frame
    /// or clipped is skipped (no evidence either way), and the others are
    /// scored by ZNCC over their seen pixels (a cell flat in the print or
    /// in the frame is skipped too). The cells off the outer ring are
    /// counted apart. Nothing is selected by how well it matches: only by
    /// what the frame shows flat (`hidden`, [`hidden_by_flat`] of
    /// `samples` under the alignment's light).
    fn occluded_score(&self, samples: &[f64], template: &TemplateLevel, hidden: &[bool]) -> OccludedScore {
        let (lo, hi) = (self.config.dark_clip as f64, self.config.bright_clip as f64);
        let tw = template.width;
        let th = template.all_q.len() / tw.max(1);
        let (cx, cy) = OCCLUDED_CELLS;
        let mut cells: Vec<(usize, Vec<(f64, f64)>)> = vec![(0, Vec::new()); cx * cy];
        for (k, (t, &v)) in template.all_t.iter().zip(samples).enumerate() {
            let (i, j) = (k % tw, k / tw);
            let cell = (j * cy / th.max(1)).min(cy - 1) * cx + (i * cx / tw).min(cx - 1);
            cells[cell].0 += 1;
            if v > lo && v < hi && !hidden[k] {
                cells[cell].1.push((*t, v));
            }
        }
        let total = template.all_q.len() as f64;
        let (mut scores, mut inner) = (Vec::new(), Vec::new());
        let mut scored_pixels = 0usize;
        for (c, (size, pairs)) in cells.iter().enumerate() {
            let n = pairs.len() as f64;
            if pairs.len() < 16 || n < OCCLUDED_MIN_CELL_SEEN * *size as f64 {
                continue;
            }
            let Some(z) = pair_zncc(pairs) else { continue };
            scores.push(z);
            scored_pixels += pairs.len();
            let (i, j) = (c % cx, c / cx);
            if i > 0 && j > 0 && i + 1 < cx && j + 1 < cy {
                inner.push(z);
            }
        }
        OccludedScore {
            score: if scores.len() < 8 { 0.0 } else { median(&mut scores) },
            share: scored_pixels as f64 / total,
            inner_cells: inner.len(),
            inner_score: median(&mut inner),
        }
    }
}

/// ZNCC of (print, frame) pairs; `None` where the print or the frame is
/// flat (the thresholds of [`PrintAligner::final_score`]).
fn pair_zncc(pairs: &[(f64, f64)]) -> Option<f64> {
    let n = pairs.len() as f64;
    let (mt, mi) = pairs.iter().fold((0.0, 0.0), |(a, b), (t, i)| (a + t, b + i));
    let (mt, mi) = (mt / n, mi / n);
    let (mut stt, mut sii, mut sti) = (0.0, 0.0, 0.0);
    for (t, i) in pairs {
        stt += (t - mt) * (t - mt);
        sii += (i - mi) * (i - mi);
        sti += (t - mt) * (i - mi);
    }
    (stt >= n * 16.0 && sii >= n * 4.0).then(|| sti / (stt * sii).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::scenes::warp_onto;
    use crate::image::RgbImage;
    use rand::{Rng, SeedableRng};

    fn print() -> RgbImage {
        let img = image::open(crate::perception::verify::default_template_path())
            .unwrap()
            .to_rgb8();
        RgbImage {
            width: img.width(),
            height: img.height(),
            data: img.into_raw(),
        }
    }

    /// The aligner of the shipped print with `config`.
    fn aligner_with(config: AlignConfig) -> Result<PrintAligner, TemplateError> {
        let p = print();
        PrintAligner::from_rgb(p.width, p.height, &p.data, config)
    }

    fn aligner() -> PrintAligner {
        aligner_with(AlignConfig::default()).unwrap()
    }

    fn gray(img: &RgbImage) -> Vec<u8> {
        img.data.chunks_exact(3).map(|p| luma(p).round() as u8).collect()
    }

    fn wall(colour: [u8; 3]) -> RgbImage {
        let mut img = RgbImage::new(640, 480);
        for px in img.data.chunks_exact_mut(3) {
            px.copy_from_slice(&colour);
        }
        img
    }

    fn quad(cx: f64, cy: f64, half_w: f64, skew: f64) -> Corners {
        let hh = half_w * 2.0 / 3.0;
        [
            Point2::new(cx - half_w, cy - hh + skew),
            Point2::new(cx + half_w, cy - hh - skew),
            Point2::new(cx + half_w * 0.95, cy + hh + skew),
            Point2::new(cx - half_w * 1.02, cy + hh),
        ]
    }

    fn perturbed(c: &Corners, px: f64, seed: u64) -> Corners {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        c.map(|p| p + nalgebra::Vector2::new(rng.gen_range(-px..px), rng.gen_range(-px..px)))
    }

    fn max_error(a: &Corners, b: &Corners) -> f64 {
        (0..4).map(|i| (a[i] - b[i]).norm()).fold(0.0, f64::max)
    }

    /// The pyramid of a 640 x 480 gray frame.
    fn pyramid_of(gray: &[u8]) -> GrayPyramid<'_> {
        GrayPyramid::new(
            GrayView {
                width: 640,
                height: 480,
                data: gray,
            },
            4,
        )
    }

    fn align_on(img: &RgbImage, start: &Corners) -> Result<Alignment, AlignError> {
        let g = gray(img);
        let view = GrayView {
            width: img.width as usize,
            height: img.height as usize,
            data: &g,
        };
        aligner().align(&GrayPyramid::new(view, 4), start)
    }

    #[test]
    fn a_window_of_the_frame_aligns_the_print_exactly_as_the_whole_frame() {
        let truth = quad(300.0, 230.0, 110.0, 5.0);
        let mut img = wall([150, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let start = perturbed(&truth, 3.0, 7);
        let whole = align_on(&img, &start).unwrap();
        // The print's box and 48 px around it, from a corner on the grid.
        let (x0, y0, x1, y1) = (144usize, 112usize, 464usize, 352usize);
        let g = gray(&img);
        let cut: Vec<u8> = (y0..y1).flat_map(|y| g[y * 640 + x0..y * 640 + x1].to_vec()).collect();
        let view = GrayView {
            width: x1 - x0,
            height: y1 - y0,
            data: &cut,
        };
        let windowed = aligner()
            .align(&GrayPyramid::window(view, (x0, y0), 4).unwrap(), &start)
            .unwrap();
        assert!(max_error(&whole.corners, &windowed.corners) < 1e-9);
        assert_eq!(whole.score, windowed.score);
        // Off the grid the coarse levels would not be the frame's pixels.
        let view = GrayView {
            width: x1 - x0,
            height: y1 - y0,
            data: &cut,
        };
        assert!(GrayPyramid::window(view, (x0 + 4, y0), 4).is_none());
        // A window that cuts two thirds of the print off reads them as
        // unseen: too little of the print is left to accept.
        let half: Vec<u8> = (y0..y1).flat_map(|y| g[y * 640 + x0..y * 640 + 256].to_vec()).collect();
        let view = GrayView {
            width: 256 - x0,
            height: y1 - y0,
            data: &half,
        };
        assert!(aligner()
            .align(&GrayPyramid::window(view, (x0, y0), 4).unwrap(), &start)
            .is_err());
    }

    #[test]
    fn tracking_a_blurred_print_starts_with_its_blur_and_lands_where_aligning_does() {
        // A print 70 px across (one level), blurred as by motion or focus.
        let truth = quad(300.0, 250.0, 35.0, 1.5);
        let mut img = wall([90, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        crate::dataset::augment::box_blur(&mut img, 2);
        crate::dataset::augment::box_blur(&mut img, 2);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let first = aligner.align(&frame, &perturbed(&truth, 2.0, 3)).unwrap();
        assert!(
            first.blur_variant > 0,
            "the frame is blurred: variant {}",
            first.blur_variant
        );
        // The next frame, the same view: tracked from the last alignment,
        // and aligned afresh from its corners.
        let tracked = aligner.track(&frame, &first).unwrap();
        let fresh = aligner.align(&frame, &first.corners).unwrap();
        assert_eq!(tracked.blur_variant, fresh.blur_variant);
        let apart = max_error(&tracked.corners, &fresh.corners);
        assert!(apart < 0.1, "tracked and fresh {apart:.3} px apart");
        assert!(
            max_error(&tracked.corners, &truth) < 1.0,
            "{:.2} px",
            max_error(&tracked.corners, &truth)
        );
        assert!(
            tracked.iterations < fresh.iterations,
            "tracked {} iterations, fresh {}",
            tracked.iterations,
            fresh.iterations
        );
    }

    #[test]
    fn a_still_print_on_two_levels_is_left_where_it_was_by_the_coarse_one() {
        // A print wide enough for two levels, aligned, then tracked on the
        // same frame again and again (a hover): the coarse level finds it
        // in place (it moves it less than its tolerance) and leaves it
        // there, so the finest level starts from the last frame's print;
        // kept, the coarse level's own optimum (another template) moved it
        // a tenth of a pixel or more, and the finest level took it back
        // on every frame.
        let aligner = aligner();
        for half_w in [80.0, 110.0] {
            let truth = quad(320.0, 240.0, half_w, half_w * 0.05);
            let mut img = wall([150, 140, 120]);
            warp_onto(&mut img, &print(), &truth, 4, 1.0);
            let g = gray(&img);
            let frame = pyramid_of(&g);
            let schedule = aligner.schedule(&frame, half_w * 2.0);
            assert_eq!(schedule.len(), 2, "half width {half_w}");
            let mut last = aligner.align(&frame, &perturbed(&truth, 2.0, 7)).unwrap();
            last = aligner.track(&frame, &last).unwrap();
            let coarse = schedule[0];
            let coarse_move = |a: &Alignment| {
                let scale = level_scale(coarse);
                let mut pass = LevelPass::default();
                let mut h = crate::ibvs::depth::homography_from_points(&aligner.print_corners(), &a.corners).unwrap();
                let before = h;
                let k = aligner.nearest_level(half_w * 2.0 / (1usize << coarse) as f64);
                let template = aligner.variant(k, 0);
                let mut light = (f64::NAN, f64::NAN);
                let tolerance = aligner.config.coarse_tolerance_px;
                aligner
                    .align_level(
                        &frame, coarse, template, &scale, &mut h, &a.corners, 100.0, tolerance, &mut light, false,
                        true, &mut pass,
                    )
                    .unwrap();
                (aligner.within_tolerance(&before, &h, coarse), h != before)
            };
            // The coarse level, run alone, does move the print, if less
            // than its tolerance.
            assert_eq!(coarse_move(&last), (true, true), "half width {half_w}");
            for _ in 0..3 {
                let again = aligner.track(&frame, &last).unwrap();
                let moved = max_error(&again.corners, &last.corners);
                assert!(moved < 0.03, "half width {half_w}: moved {moved:.3} px");
                assert!(
                    again.iterations <= 3,
                    "half width {half_w}: {} iterations for a still print",
                    again.iterations
                );
                last = again;
            }
        }
    }

    #[test]
    fn a_coarse_level_need_only_bring_the_print_within_the_finest_levels_reach() {
        // Prints wide enough for two levels (the coarse one at least
        // COARSE_MIN_WIDTH across), aligned from a few pixels off and then
        // tracked one frame on (moved 2 px), with the coarse level run to
        // the default tolerance and to the fine one: the finest level ends
        // where it ends from the tighter start, on fewer iterations.
        let tight = aligner_with(AlignConfig {
            coarse_tolerance_px: AlignConfig::default().tolerance_px,
            ..AlignConfig::default()
        })
        .unwrap();
        let loose = aligner();
        let (mut tight_iterations, mut loose_iterations) = (0, 0);
        for (seed, half_w) in [(1u64, 50.0), (2, 80.0), (3, 110.0)] {
            let truth = quad(320.0, 240.0, half_w, half_w * 0.05);
            let mut img = wall([150, 140, 120]);
            warp_onto(&mut img, &print(), &truth, 4, 1.0);
            let g = gray(&img);
            let frame = pyramid_of(&g);
            let start = perturbed(&truth, 2.0 + half_w * 0.04, seed);
            assert_eq!(loose.schedule(&frame, half_w * 2.0).len(), 2, "half width {half_w}");
            let a = loose.align(&frame, &start).unwrap();
            let b = tight.align(&frame, &start).unwrap();
            let apart = max_error(&a.corners, &b.corners);
            assert!(apart < 0.05, "half width {half_w}: {apart:.3} px apart");
            assert!(max_error(&a.corners, &truth) < 0.25, "half width {half_w}");
            let moved = a.corners.map(|c| c + nalgebra::Vector2::new(2.0, -1.0));
            let last = Alignment { corners: moved, ..a };
            let (ta, tb) = (loose.track(&frame, &last).unwrap(), tight.track(&frame, &last).unwrap());
            let apart = max_error(&ta.corners, &tb.corners);
            assert!(apart < 0.05, "half width {half_w}, tracked: {apart:.3} px apart");
            loose_iterations += a.iterations + ta.iterations;
            tight_iterations += b.iterations + tb.iterations;
        }
        assert!(
            loose_iterations < tight_iterations,
            "{loose_iterations} iterations against {tight_iterations}"
        );
    }

    #[test]
    fn the_frame_around_the_driving_pixels_is_sampled_again_only_when_the_print_moved() {
        let truth = quad(320.0, 240.0, 60.0, 2.0);
        let mut img = wall([150, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let k = aligner.nearest_level(120.0);
        let template = &aligner.levels[k];
        let h_at = |dx: f64| {
            let moved = truth.map(|p| p + nalgebra::Vector2::new(dx, 0.0));
            crate::ibvs::depth::homography_from_points(&aligner.print_corners(), &moved).unwrap()
        };
        let fresh = |dx: f64| frame.sample_warped(0, &h_at(dx), &template.reach_q);
        let same =
            |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        // A fresh cache per kind of neighbours, each sampled where the
        // print is moved by dx.
        let sampler = |of: Neighbours| {
            let (frame, aligner, h_at) = (&frame, &aligner, &h_at);
            let mut cache = AroundCache::default();
            move |dx: f64| {
                let h = h_at(dx);
                cache
                    .around(frame, 0, &h, template, aligner.corners_of(&h), of)
                    .to_vec()
            }
        };
        let mut around_at = sampler(Neighbours::Template);
        let first = around_at(0.0);
        assert!(same(&first, &fresh(0.0)));
        // A tenth of a pixel: the samples kept.
        let kept = around_at(0.1);
        assert!(same(&kept, &first));
        assert!(!same(&kept, &fresh(0.1)), "a tenth of a pixel changes the samples");
        // Beyond AROUND_REUSE_PX of where they were taken: sampled again.
        let again = around_at(0.3);
        assert!(same(&again, &fresh(0.3)));

        // From the network's corners: the frame's own neighbours, kept the
        // same way, checked through another path (the whole warp shifted
        // by FLAT_REACH in the frame, one direction at a time).
        let reach = FLAT_REACH as f64;
        let shifted = |dx: f64, d: (f64, f64)| {
            let t = Matrix3::new(1.0, 0.0, d.0, 0.0, 1.0, d.1, 0.0, 0.0, 1.0);
            frame.sample_warped(0, &(t * h_at(dx)), &template.q)
        };
        let all_four = |dx: f64| {
            let sides: Vec<Vec<f64>> = [(-reach, 0.0), (reach, 0.0), (0.0, -reach), (0.0, reach)]
                .iter()
                .map(|d| shifted(dx, *d))
                .collect();
            (0..template.q.len())
                .flat_map(|k| (0..4).map(move |d| (k, d)))
                .map(|(k, d)| sides[d][k])
                .collect::<Vec<f64>>()
        };
        // Above and below are left out where left and right differ by
        // FLAT_RANGE already.
        let reference = |dx: f64| {
            let mut all = all_four(dx);
            for four in all.chunks_exact_mut(4) {
                if (four[0] - four[1]).abs() >= FLAT_RANGE {
                    four[2] = f64::NAN;
                    four[3] = f64::NAN;
                }
            }
            all
        };
        // The flat test's span (over the point and its neighbours seen) is
        // under FLAT_RANGE at the same points with the two left out as
        // with all four.
        let centre = frame.sample_warped(0, &h_at(0.0), &template.q);
        let flat_at = |around: &[f64]| -> Vec<bool> {
            centre
                .iter()
                .zip(around.chunks_exact(4))
                .map(|(v, four)| {
                    let (lo, hi) = four
                        .iter()
                        .filter(|u| u.is_finite())
                        .fold((*v, *v), |(a, b), u| (a.min(*u), b.max(*u)));
                    hi - lo < FLAT_RANGE
                })
                .collect()
        };
        let lazy = reference(0.0);
        let left_out = lazy.chunks_exact(4).filter(|f| f[2].is_nan()).count();
        let sampled = lazy.chunks_exact(4).filter(|f| f[2].is_finite()).count();
        assert!(
            left_out > 0 && sampled > 0,
            "{left_out} points left out, {sampled} sampled"
        );
        let flat = flat_at(&lazy);
        assert_eq!(flat, flat_at(&all_four(0.0)));
        assert!(flat.iter().any(|f| *f) && flat.iter().any(|f| !*f));
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-9)
        };
        let mut cross_at = sampler(Neighbours::Frame);
        let first = cross_at(0.0);
        assert_eq!(first.len(), 4 * template.q.len());
        assert!(close(&first, &reference(0.0)));
        let kept = cross_at(0.1);
        assert!(same(&kept, &first));
        assert!(!close(&kept, &reference(0.1)), "a tenth of a pixel changes the samples");
        let again = cross_at(0.3);
        assert!(close(&again, &reference(0.3)));
    }

    /// The warp, each call's iterations, and the light.
    type PassRun = (Matrix3<f64>, Vec<usize>, (f64, f64));

    /// One pass of the finest level from `start` with the sharp
    /// `template`, run to each of `tolerances` in turn (a pause at each
    /// but the last).
    fn run_pass(
        aligner: &PrintAligner,
        frame: &GrayPyramid<'_>,
        template: &TemplateLevel,
        start: &Corners,
        tolerances: &[f64],
    ) -> Result<PassRun, AlignError> {
        let mut h = crate::ibvs::depth::homography_from_points(&aligner.print_corners(), start).unwrap();
        let mut light = (f64::NAN, f64::NAN);
        let mut pass = LevelPass::default();
        let mut calls = Vec::new();
        for &tolerance in tolerances {
            calls.push(aligner.align_level(
                frame,
                0,
                template,
                &level_scale(0),
                &mut h,
                start,
                60.0,
                tolerance,
                &mut light,
                false,
                false,
                &mut pass,
            )?);
        }
        Ok((h, calls, light))
    }

    #[test]
    fn a_pass_paused_at_a_looser_tolerance_resumes_as_if_it_had_not_stopped() {
        let truth = quad(320.0, 240.0, 120.0, 3.0);
        let mut img = wall([150, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let start = [
            truth[0] + nalgebra::Vector2::new(2.5, -1.5),
            truth[1] + nalgebra::Vector2::new(-1.0, 2.0),
            truth[2] + nalgebra::Vector2::new(1.5, 1.0),
            truth[3] + nalgebra::Vector2::new(-2.0, -1.0),
        ];
        let template = aligner.variant(aligner.nearest_level(120.0), 0);
        let fine = aligner.config.tolerance_px;
        let run = |tolerances: &[f64]| run_pass(&aligner, &frame, template, &start, tolerances).unwrap();
        let (whole, whole_calls, whole_light) = run(&[fine]);
        let (resumed, resumed_calls, resumed_light) = run(&[PAUSE_TOLERANCE_PX, fine]);
        assert!(
            resumed_calls[0] < whole_calls[0],
            "the pause stopped nothing: {resumed_calls:?}"
        );
        assert!(resumed_calls[1] > 0, "{resumed_calls:?}");
        assert_eq!(resumed_calls.iter().sum::<usize>(), whole_calls[0]);
        assert_eq!(resumed, whole, "the same warp, bit for bit");
        assert_eq!(resumed_light.0.to_bits(), whole_light.0.to_bits());
        // The sharp print alone on the anti-aliased frame (the blurred
        // variants do the last half pixel): it did converge.
        let error = max_error(&aligner.corners_of(&whole).unwrap(), &truth);
        assert!(error < 1.0, "{error:.2} px");
        // Resumed after it converged, a pass runs nothing more.
        let (_, done_calls, _) = run(&[fine, fine]);
        assert_eq!(done_calls[1], 0);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 24, ..proptest::prelude::ProptestConfig::default() })]
        /// From any start a few pixels off, paused anywhere, a pass ends
        /// where the unpaused pass ends, or fails as it fails.
        #[test]
        fn a_pass_paused_anywhere_ends_as_the_unpaused_pass(
            offsets in proptest::collection::vec(-4.0f64..4.0, 8),
            pause in 0.03f64..0.6,
            width in 70.0f64..160.0,
        ) {
            let truth = quad(320.0, 240.0, width, 3.0);
            let mut img = wall([150, 140, 120]);
            warp_onto(&mut img, &print(), &truth, 2, 1.0);
            let g = gray(&img);
            let frame = pyramid_of(&g);
            let aligner = aligner();
            let start: Corners =
                std::array::from_fn(|i| truth[i] + nalgebra::Vector2::new(offsets[2 * i], offsets[2 * i + 1]));
            let template = aligner.variant(aligner.nearest_level(width), 0);
            let fine = aligner.config.tolerance_px;
            let run = |tolerances: &[f64]| {
                run_pass(&aligner, &frame, template, &start, tolerances)
                    .map(|(h, calls, _)| (h, calls.iter().sum::<usize>()))
            };
            proptest::prop_assert_eq!(run(&[pause, fine]), run(&[fine]));
        }
    }

    proptest::proptest! {
        /// The count answers what the selection would: whether a light's
        /// residual scale is under a bound, for any residuals (unseen
        /// pixels among them) and any bound, the scale itself included.
        #[test]
        fn counting_tells_whether_a_lights_scale_is_under_a_bound_as_selecting_does(
            values in proptest::collection::vec(proptest::option::weighted(0.9, 0.0f64..255.0), 1..400),
            print_seed in 0u64..1000,
            gain in 0.05f64..3.0,
            bias in -50.0f64..100.0,
            bound in 0.0f64..200.0,
        ) {
            let values: Vec<f64> = values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect();
            let print: Vec<f64> = (0..values.len() as u64).map(|k| ((k * 37 + print_seed) % 256) as f64).collect();
            let mut buf = Vec::new();
            let scale = scale_under(&values, &print, (gain, bias), &mut buf);
            for b in [bound, scale, f64::from_bits(scale.to_bits() + 1)] {
                proptest::prop_assert_eq!(scale_under_is_below(&values, &print, (gain, bias), b), scale < b);
            }
        }
    }

    #[test]
    fn a_start_nearer_the_print_scores_higher_before_any_iteration() {
        let truth = quad(320.0, 240.0, 90.0, 3.0);
        let mut img = wall([150, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let mut scores = Vec::new();
        for off in [0.0, 6.0, 14.0, 30.0] {
            let mut start = truth;
            start[2] += nalgebra::Vector2::new(off, off * 0.7);
            scores.push(aligner.start_score(&frame, &start));
        }
        assert!(scores[0] > 0.9, "{scores:?}");
        assert!(scores.windows(2).all(|w| w[0] > w[1]), "{scores:?}");
        let mut folded = truth;
        folded.swap(1, 2);
        assert!(aligner.start_score(&frame, &folded).is_nan());
    }

    #[test]
    fn recovers_the_print_from_corners_several_pixels_off_at_every_distance() {
        for (k, half_w) in [30.0, 60.0, 110.0, 200.0].into_iter().enumerate() {
            let truth = quad(320.0, 240.0, half_w, half_w * 0.05);
            let mut img = wall([150, 140, 120]);
            warp_onto(&mut img, &print(), &truth, 4, 1.0);
            let start = perturbed(&truth, 2.0 + half_w * 0.04, k as u64);
            let a = align_on(&img, &start).unwrap_or_else(|e| panic!("half width {half_w}: {e}"));
            let e = max_error(&a.corners, &truth);
            assert!(
                e < 0.25,
                "half width {half_w}: {e:.3} px (start {:.1})",
                max_error(&start, &truth)
            );
            assert!(a.score > 0.95, "{}", a.score);
        }
    }

    #[test]
    fn needs_no_contrast_at_the_border_and_ignores_gain_and_bias() {
        let p = print();
        let border = [p.data[3 * 2], p.data[3 * 2 + 1], p.data[3 * 2 + 2]];
        let truth = quad(300.0, 250.0, 120.0, 6.0);
        let mut img = wall(border);
        warp_onto(&mut img, &p, &truth, 4, 1.0);
        // A dim room: 25 % brightness.
        for v in img.data.iter_mut() {
            *v = (*v as f64 * 0.25 + 3.0).round() as u8;
        }
        let start = perturbed(&truth, 5.0, 7);
        let a = align_on(&img, &start).unwrap();
        assert!(max_error(&a.corners, &truth) < 0.3, "{:?}", a);
    }

    #[test]
    fn survives_a_hidden_and_a_washed_out_corner() {
        let truth = quad(320.0, 240.0, 150.0, -5.0);
        let mut img = wall([90, 110, 140]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        // A plain yellow occluder over the top-left corner.
        for y in 120..200 {
            for x in 140..230 {
                img.put(x, y, [240, 220, 40]);
            }
        }
        // A saturated light spot on the bottom-right corner.
        let br = truth[2];
        for y in 0..480u32 {
            for x in 0..640u32 {
                if (x as f64 - br.x).hypot(y as f64 - br.y) < 35.0 {
                    img.put(x, y, [255, 255, 255]);
                }
            }
        }
        let start = perturbed(&truth, 5.0, 11);
        let a = align_on(&img, &start).unwrap();
        let e = max_error(&a.corners, &truth);
        assert!(e < 0.5, "{e:.3} px");
        assert!(a.score > 0.8, "the seen cells match: {}", a.score);
    }

    /// A dark plain box (the occlusion world's) over the print's right
    /// part and its top-right corner, `share` of the print's width.
    fn boxed(img: &mut RgbImage, truth: &Corners, share: f64) {
        let (x0, x1) = (truth[0].x, truth[1].x);
        let left = x1 - share * (x1 - x0);
        for y in (truth[0].y - 12.0) as u32..(truth[0].y + 0.85 * (truth[3].y - truth[0].y)) as u32 {
            for x in left as u32..(x1 + 50.0) as u32 {
                img.put(x, y, [80, 62, 47]);
            }
        }
    }

    #[test]
    fn a_dark_box_over_half_the_print_and_a_corner_is_seen_through() {
        let p = print();
        let t = crate::perception::verify::PrintTemplate::load(
            &crate::perception::verify::default_template_path(),
            crate::perception::verify::VerifyConfig::default(),
        )
        .unwrap();
        for (k, share) in [0.35, 0.45, 0.5].into_iter().enumerate() {
            let truth = quad(320.0, 240.0, 100.0, 1.5);
            let mut img = wall([225, 200, 195]);
            warp_onto(&mut img, &p, &truth, 4, 1.0);
            boxed(&mut img, &truth, share);
            // Tracked: from the last frame's corners, 2 px off.
            let start = perturbed(&truth, 2.0, 20 + k as u64);
            let a = align_on(&img, &start).unwrap_or_else(|e| panic!("box over {share}: {e}"));
            let e = max_error(&a.corners, &truth);
            assert!(e < 1.0, "box over {share}: {e:.2} px");
            // The servo's check of aligned corners confirms it, the right
            // way up only.
            let raw = crate::perception::preprocess::RawImage::rgb8(640, 480, &img.data);
            let (v, inside) = t.check_occluded(&raw, &a.corners);
            assert!(v.passes() && inside >= 0.5, "box over {share}: {v:?} inside {inside}");
            let turned = [1, 2, 3, 0].map(|i| a.corners[i]);
            assert!(!t.check_occluded(&raw, &turned).0.passes());
            // The same box on the wall without the print: nothing to see.
            let mut empty = wall([225, 200, 195]);
            boxed(&mut empty, &truth, share);
            assert!(align_on(&empty, &start).is_err(), "box over {share} without the print");
            let raw = crate::perception::preprocess::RawImage::rgb8(640, 480, &empty.data);
            assert!(!t.check_occluded(&raw, &truth).0.passes());
            // A blank card of the print's size under the box: its outline
            // is not the print.
            let mut card = wall([225, 200, 195]);
            let white = RgbImage {
                width: p.width,
                height: p.height,
                data: vec![245; p.data.len()],
            };
            warp_onto(&mut card, &white, &truth, 4, 1.0);
            boxed(&mut card, &truth, share);
            assert!(align_on(&card, &start).is_err(), "a card under a box over {share}");
            let raw = crate::perception::preprocess::RawImage::rgb8(640, 480, &card.data);
            assert!(!t.check_occluded(&raw, &truth).0.passes());
        }
    }

    /// Held-out occlusion render 181 (`deep_ibvs dataset --count 300
    /// --seed 911 --worlds occlusion`): a box over 55 % of a blurred 150 px
    /// print, in its shadow. From the true corners the light's Tukey refit
    /// took the box in (the gain 0.63 -> 0.09, the residuals' scale 94 ->
    /// 480) and the fit ran 97 px off. A tracked print undoes such a
    /// refit ([`LIGHT_REFIT_MAX_GROWTH`]): the light stays on the print,
    /// the fit neither diverges nor loses the contrast, and it is refused
    /// only for how little of the print the box leaves to score. A fresh
    /// fit does not: there the diverging fit is what keeps a look-alike
    /// out.
    #[test]
    fn a_tracked_print_undoes_a_refit_of_the_light_that_fits_a_large_box() {
        use crate::dataset::{generate_sample, DatasetConfig};
        use crate::plant::world::WorldKind;
        let config = DatasetConfig {
            worlds: vec![WorldKind::Occlusion],
            ..DatasetConfig::default()
        };
        let sample = generate_sample(&config, 911, 181).unwrap();
        let g = gray(&sample.image);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let last = Alignment {
            corners: sample.corners,
            score: 0.7,
            inlier_share: 0.5,
            iterations: 0,
            moved_px: 0.0,
            blur_variant: 0,
            occluded: true,
            hidden_share: 0.5,
        };
        // Refused for what the box leaves to score, or (a better fit
        // under the box one day) where the print is.
        let tracked = aligner.track_freely(&frame, &last);
        match &tracked {
            Err(AlignError::PoorMatch { .. }) => {}
            Ok(a) => assert!(max_error(&a.corners, &sample.corners) < 3.0, "{a:?}"),
            Err(e) => panic!("{e:?}"),
        }
        let fresh = aligner.align(&frame, &sample.corners);
        assert!(matches!(fresh, Err(AlignError::Diverged(_))), "{fresh:?}");
    }

    /// A box over a fifth or more of the print leaves the shape unpinned
    /// whether or not the plain score still passes; the print seen whole,
    /// or with a sliver covered, pins it.
    #[test]
    fn a_box_over_a_fifth_of_the_print_unpins_its_shape() {
        let p = print();
        let truth = quad(320.0, 240.0, 100.0, 1.5);
        let mut whole = wall([225, 200, 195]);
        warp_onto(&mut whole, &p, &truth, 4, 1.0);
        for k in 0..3 {
            let start = perturbed(&truth, 1.0, 40 + k);
            let a = align_on(&whole, &start).unwrap_or_else(|e| panic!("whole print: {e}"));
            assert!(a.shape_pinned() && a.hidden_share < 0.1, "whole print: {a:?}");
        }
        let mut shares = Vec::new();
        for share in [0.05, 0.3, 0.45] {
            let mut img = whole.clone();
            boxed(&mut img, &truth, share);
            let a = align_on(&img, &perturbed(&truth, 1.0, 50)).unwrap_or_else(|e| panic!("box over {share}: {e}"));
            assert_eq!(a.shape_pinned(), share < 0.2, "box over {share}: {a:?}");
            shares.push(a.hidden_share);
        }
        // More box, more of the print hidden.
        assert!(shares.windows(2).all(|w| w[0] < w[1]), "{shares:?}");
    }

    /// The frame the plant renders from camera pose `w_t_c` at time `t`,
    /// and the print's true corners in it.
    fn rendered(
        world: &crate::plant::world::World,
        camera: &crate::ibvs::camera::PinholeCamera,
        w_t_c: &nalgebra::Isometry3<f64>,
        t: f64,
    ) -> (RgbImage, Corners) {
        let mut img = RgbImage::new(1, 1);
        crate::plant::render::render(world, camera, w_t_c, t, &mut img).unwrap();
        let truth = world
            .target_corners_in_camera(w_t_c)
            .map(|p| camera.project(&p).unwrap());
        (img, truth)
    }

    /// The occlusion world's box coming over the print's top-right corner
    /// (two frames of the closed loop near the goal, rendered as the sim
    /// renders them): the box's edge runs along the print's inner border,
    /// and the pixels it covers in part drew the corner 2.3 and 2.1 px off
    /// before the rim was left out.
    #[test]
    fn the_rim_of_a_box_edge_over_the_border_does_not_draw_the_corner() {
        use crate::ibvs::camera::{CameraMount, PinholeCamera};
        use crate::plant::world::{World, WorldKind};
        use nalgebra::{Isometry3, Translation3, UnitQuaternion};
        let aligner = aligner();
        let world = World::with_seed(WorldKind::Occlusion, 0);
        let camera = PinholeCamera::paper();
        for (t, x, y, z, roll, pitch, yaw) in [
            (18.5333, 0.000910, -0.800436, 1.000019, 0.001053, 0.000171, 1.571798),
            (18.6667, 0.000915, -0.800483, 0.999948, 0.008945, 0.002168, 1.574086),
        ] {
            let w_t_b = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(roll, pitch, yaw),
            );
            let w_t_c = w_t_b * CameraMount::default().body_from_camera();
            let (img, truth) = rendered(&world, &camera, &w_t_c, t);
            let g = gray(&img);
            let pyramid = pyramid_of(&g);
            // Tracked from a print aligned on this frame from the truth.
            let first = aligner.align(&pyramid, &truth).unwrap();
            let a = aligner.track(&pyramid, &first).unwrap();
            let e = max_error(&a.corners, &truth);
            assert!(e < 0.5, "t = {t}: {e:.2} px");
        }
    }

    /// A hover at the paper's goal with the occlusion world's box over
    /// the print (`cargo bench --bench track`'s still view): at the end of
    /// the sharp print's pass the blurred one correlates better, and at the
    /// end of the blurred one's the sharp one (the box's sharp edge). A
    /// third pass went back to the sharp print, whose light takes the box
    /// in, 14-16 iterations every frame, and the blur kept alternated from
    /// frame to frame (1, 0, 1, 0); now the pass that explains the frame
    /// best (the blurred print) is kept after two.
    #[test]
    fn a_tracked_print_whose_blur_cycles_keeps_the_pass_that_explains_the_frame() {
        use crate::ibvs::camera::{CameraMount, PinholeCamera};
        use crate::plant::world::{World, WorldKind};
        use crate::plant::QuadState;
        use nalgebra::{Isometry3, Translation3, Vector3};
        let aligner = aligner();
        let world = World::new(WorldKind::Occlusion);
        let camera = PinholeCamera::paper();
        let s = QuadState::hovering_at(Vector3::new(0.0, -0.8, 1.0), std::f64::consts::FRAC_PI_2);
        let w_t_c = Isometry3::from_parts(Translation3::from(s.position), s.attitude)
            * CameraMount::default().body_from_camera();
        let (img, truth) = rendered(&world, &camera, &w_t_c, 2.0);
        let g = gray(&img);
        let pyramid = pyramid_of(&g);
        let mut last = aligner.align(&pyramid, &truth).unwrap();
        let mut variants = Vec::new();
        for frame in 0..4 {
            let a = aligner.track(&pyramid, &last).unwrap();
            assert!(max_error(&a.corners, &truth) < 0.3, "frame {frame}: {a:?}");
            // Measured 10-12 a frame (14-16 with the third pass).
            assert!(a.iterations <= 12, "frame {frame}: {} iterations", a.iterations);
            variants.push(a.blur_variant);
            last = a;
        }
        // The blurred print kept, every frame.
        assert!(variants.iter().all(|v| *v > 0), "{variants:?}");
    }

    #[test]
    fn keeping_the_shape_fits_only_a_move_a_turn_and_a_scale() {
        let truth = quad(320.0, 240.0, 100.0, 1.5);
        let mut img = wall([225, 200, 195]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        boxed(&mut img, &truth, 0.5);
        // The last frame's print: 2 px to the left, 1.5 px down, 1 % smaller.
        let c = truth.iter().fold(nalgebra::Vector2::zeros(), |s, p| s + p.coords) / 4.0;
        let prior = truth.map(|p| Point2::from(c + (p.coords - c) * 0.99 + nalgebra::Vector2::new(-2.0, 1.5)));
        let g = gray(&img);
        let view = GrayView {
            width: 640,
            height: 480,
            data: &g,
        };
        let a = aligner()
            .align_keeping_shape(&GrayPyramid::new(view, 4), &prior)
            .unwrap();
        let e = max_error(&a.corners, &truth);
        assert!(e < 0.5, "{e:.2} px");
        // The prior's shape: a similarity of it (up to the perspective the
        // similarity in the print's own coordinates goes through).
        let misfit = crate::ibvs::predict::similarity_misfit(&prior, &a.corners, &[0, 1, 2, 3]);
        assert!(misfit < 0.1, "shape changed by {misfit:.3} px");
    }

    #[test]
    fn says_when_there_is_no_print() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let start = quad(320.0, 240.0, 120.0, 0.0);
        let mut noise = wall([0, 0, 0]);
        for v in noise.data.iter_mut() {
            *v = rng.gen_range(0..=255);
        }
        for img in [wall([0, 0, 0]), wall([128, 128, 128]), wall([255, 255, 255]), noise] {
            assert!(align_on(&img, &start).is_err());
        }
    }

    #[test]
    fn a_tracked_print_that_keeps_its_shape_is_the_free_fit_and_one_that_changed_it_is_refused() {
        let truth = quad(320.0, 240.0, 60.0, 1.0);
        let mut img = wall([110, 120, 100]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let aligner = aligner();
        let aligned = aligner.align(&frame, &truth).unwrap();
        // The last frame's print 2 px to the left and 1 px up: the same
        // shape, so the tracked fit is the free one, bit for bit.
        let moved = Alignment {
            corners: truth.map(|p| p + nalgebra::Vector2::new(-2.0, -1.0)),
            ..aligned
        };
        let tracked = aligner.track(&frame, &moved).unwrap();
        assert_eq!(Ok(tracked), aligner.track_freely(&frame, &moved));
        assert!(max_error(&tracked.corners, &truth) < 0.3);
        // The last frame's print with its top-right corner 4 px out: this
        // frame's print is 2 px beyond a move, a turn and a scale of it,
        // which no flight does between two frames. Kept or not, the fit
        // lands on the print's own shape, and tracking refuses it (the
        // network looks).
        let mut bent = truth;
        bent[1] += nalgebra::Vector2::new(4.0, -3.0);
        let last = Alignment {
            corners: bent,
            ..aligned
        };
        let free = aligner.track_freely(&frame, &last).unwrap();
        assert!(max_error(&free.corners, &truth) < 0.3);
        match aligner.track(&frame, &last) {
            Err(AlignError::ShapeJump(jump)) => assert!(jump > SHAPE_JUMP_PX, "{jump}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_searchs_starts_run_at_most_their_own_iterations_a_level() {
        // A start 6 px off a print 90 px wide (one level): the full
        // alignment takes more iterations than a search's start may, which
        // then stops where it stands (and is judged there).
        let truth = quad(320.0, 240.0, 45.0, 2.0);
        let mut img = wall([150, 140, 120]);
        warp_onto(&mut img, &print(), &truth, 4, 1.0);
        let g = gray(&img);
        let frame = pyramid_of(&g);
        let start = perturbed(&truth, 6.0, 5);
        let full = aligner().align(&frame, &start).unwrap();
        let cap = 3;
        let capped = aligner_with(AlignConfig {
            search_max_iterations: cap,
            ..AlignConfig::default()
        })
        .unwrap();
        assert_eq!(capped.align(&frame, &start).unwrap().iterations, full.iterations);
        let levels = capped.schedule(&frame, 90.0).len();
        assert!(full.iterations > cap * levels, "{} iterations", full.iterations);
        let searched = capped.align_in_search(&frame, &start);
        // At most `cap` a pass: three blur passes a level at most.
        let iterations = match &searched {
            Ok(a) => a.iterations,
            Err(e) => panic!("{e}"),
        };
        assert!(iterations <= cap * 3 * levels, "{iterations} iterations");
        assert!(iterations < full.iterations, "{iterations} against {}", full.iterations);
        // With the default cap the search's start ends as the full one on
        // a start this near.
        let default = aligner().align_in_search(&frame, &start).unwrap();
        assert!(max_error(&default.corners, &full.corners) < 0.05);
    }

    #[test]
    fn rejects_a_degenerate_start_and_bad_settings() {
        let img = wall([100, 100, 100]);
        let line = [(10.0, 10.0), (100.0, 10.0), (200.0, 10.0), (300.0, 10.0)].map(|(x, y)| Point2::new(x, y));
        assert_eq!(align_on(&img, &line), Err(AlignError::Degenerate));
        assert!(aligner_with(AlignConfig {
            max_iterations: 0,
            ..AlignConfig::default()
        })
        .is_err());
        assert!(aligner_with(AlignConfig {
            search_max_iterations: 0,
            ..AlignConfig::default()
        })
        .is_err());
        for coarse_tolerance_px in [0.0, -0.3, f64::NAN] {
            assert!(aligner_with(AlignConfig {
                coarse_tolerance_px,
                ..AlignConfig::default()
            })
            .is_err());
        }
        let flat = vec![128u8; 64 * 64 * 3];
        assert!(PrintAligner::from_rgb(64, 64, &flat, AlignConfig::default()).is_err());
    }

    /// A print `half_w` px half-wide on a plain wall, box-blurred twice
    /// with `radius`, aligned from 2 px off by `aligner`: the worst corner
    /// error over a few positions and walls.
    fn blurred_error(aligner: &PrintAligner, half_w: f64, radius: usize) -> f64 {
        let mut worst: f64 = 0.0;
        for seed in 0..3u64 {
            let truth = quad(
                320.0 + seed as f64 * 3.1,
                240.0 - seed as f64 * 2.3,
                half_w,
                half_w * 0.04,
            );
            let mut img = wall([60 + 40 * seed as u8, 140, 120]);
            warp_onto(&mut img, &print(), &truth, 4, 1.0);
            crate::dataset::augment::box_blur(&mut img, radius);
            crate::dataset::augment::box_blur(&mut img, radius);
            let g = gray(&img);
            let view = GrayView {
                width: 640,
                height: 480,
                data: &g,
            };
            let a = aligner
                .align(&GrayPyramid::new(view, 4), &perturbed(&truth, 2.0, seed))
                .unwrap_or_else(|e| panic!("half width {half_w}, blur {radius}: {e}"));
            worst = worst.max(max_error(&a.corners, &truth));
        }
        worst
    }

    #[test]
    fn a_blurred_print_is_aligned_with_a_blurred_print_not_pulled_inward() {
        let sharp_only = aligner_with(AlignConfig {
            match_blur: false,
            ..AlignConfig::default()
        })
        .unwrap();
        let matched = aligner();
        // Box radius 6 twice: a Gaussian of about 5 px.
        let before = blurred_error(&sharp_only, 100.0, 6);
        assert!(before > 4.0, "the sharp print alone is pulled inward: {before:.2} px");
        for (half_w, radius) in [(60.0, 4), (100.0, 6), (150.0, 6), (100.0, 2)] {
            let e = blurred_error(&matched, half_w, radius);
            assert!(e < 1.3, "half width {half_w}, blur {radius}: {e:.2} px");
        }
        // A sharp frame keeps the sharp print's precision.
        assert!(blurred_error(&matched, 100.0, 0) < 0.15);
    }
}
