//! Sub-pixel refinement of a detected quadrilateral on the full-resolution
//! image: the CNN runs on a 4x smaller input, so its corners are good to a
//! few pixels; the target's four straight borders pin them down further.
//! Each side is sampled along its normal, the strongest edge near the
//! predicted side is located to sub-pixel precision, a line is fitted
//! robustly to those edge points, and adjacent lines are intersected. A
//! corner that is occluded still gets refined as long as its two sides are
//! partly visible; a side that cannot be fitted leaves its corners as they
//! were.

use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};

/// A borrowed 8-bit grayscale image.
#[derive(Debug, Clone, Copy)]
pub struct GrayView<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

impl GrayView<'_> {
    /// Bilinear sample; `None` outside the image.
    pub(crate) fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |x: usize, y: usize| self.data[y * self.width + x] as f64;
        let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
        let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }
}

/// Parameters of the refinement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefineConfig {
    /// How far from the predicted side to look for the edge, px.
    pub search_px: f64,
    /// Profiles per side.
    pub samples_per_side: usize,
    /// Smallest share of a side's profiles that must find a consistent edge.
    pub min_inlier_share: f64,
    /// Weakest edge accepted (grey levels per px).
    pub min_gradient: f64,
    /// A refined corner further than this from the original is discarded, px.
    pub max_shift_px: f64,
}

impl Default for RefineConfig {
    /// Search +/-5 px, 24 profiles per side, 60 % of them consistent, edges
    /// of at least 6 grey levels per px, corners moved by at most 4 px; a
    /// corner with less than half of its border probes on the border is
    /// not seen.
    fn default() -> Self {
        Self {
            search_px: 5.0,
            samples_per_side: 24,
            min_inlier_share: 0.6,
            min_gradient: 6.0,
            max_shift_px: 4.0,
        }
    }
}

/// A line n . p = c with |n| = 1.
#[derive(Debug, Clone, Copy)]
struct Line {
    n: Vector2<f64>,
    c: f64,
}

fn fit_line(points: &[Point2<f64>]) -> Option<Line> {
    if points.len() < 2 {
        return None;
    }
    let k = points.len() as f64;
    let mean = points.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / k;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let d = p.coords - mean;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    // Direction: principal eigenvector of the scatter matrix.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let dir = Vector2::new(theta.cos(), theta.sin());
    let n = Vector2::new(-dir.y, dir.x);
    Some(Line { n, c: n.dot(&mean) })
}

fn intersect(a: &Line, b: &Line) -> Option<Point2<f64>> {
    let det = a.n.x * b.n.y - a.n.y * b.n.x;
    if det.abs() < 1e-6 {
        return None;
    }
    Some(Point2::new(
        (a.c * b.n.y - b.c * a.n.y) / det,
        (a.n.x * b.c - b.n.x * a.c) / det,
    ))
}

/// The image's derivative along `n` at `p + k * step * n`, k = -steps..=steps
/// (central differences, grey levels per px); `None` where it leaves the image.
pub(crate) fn gradient_profile(
    img: &GrayView<'_>,
    p: Point2<f64>,
    n: Vector2<f64>,
    steps: i32,
    step: f64,
) -> Option<Vec<f64>> {
    let profile: Option<Vec<f64>> = (-steps - 1..=steps + 1)
        .map(|k| {
            let q = p + n * (k as f64 * step);
            img.sample(q.x, q.y)
        })
        .collect();
    let profile = profile?;
    Some(
        (1..profile.len() - 1)
            .map(|i| (profile[i + 1] - profile[i - 1]) / (2.0 * step))
            .collect(),
    )
}

/// Index and value of the largest |gradient| (the first of equals).
pub(crate) fn strongest(grad: &[f64]) -> (usize, f64) {
    grad.iter().enumerate().fold(
        (0, 0.0_f64),
        |(bi, bg), (i, g)| if g.abs() > bg.abs() { (i, *g) } else { (bi, bg) },
    )
}

/// Fits one side from `a` to `b`; `None` if too few consistent edge points.
fn fit_side(img: &GrayView<'_>, a: Point2<f64>, b: Point2<f64>, cfg: &RefineConfig) -> Option<Line> {
    let along = b - a;
    let length = along.norm();
    if length < 8.0 {
        return None;
    }
    let d = along / length;
    let n = Vector2::new(-d.y, d.x);
    let step = 0.5;
    let steps = (cfg.search_px / step).round() as i32;
    let mut hits: Vec<(Point2<f64>, f64)> = Vec::new();
    for s in 0..cfg.samples_per_side {
        // Stay away from the corners, where the other side's edge interferes.
        let t = 0.15 + 0.7 * (s as f64 + 0.5) / cfg.samples_per_side as f64;
        let p = a + along * t;
        let Some(grad) = gradient_profile(img, p, n, steps, step) else {
            continue;
        };
        let (best, g) = strongest(&grad);
        if g.abs() < cfg.min_gradient || best == 0 || best + 1 >= grad.len() {
            continue;
        }
        // Parabola through the peak and its neighbours.
        let (l, c, r) = (grad[best - 1].abs(), grad[best].abs(), grad[best + 1].abs());
        let denom = l - 2.0 * c + r;
        let frac = if denom.abs() > 1e-9 {
            (0.5 * (l - r) / denom).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let offset = ((best as f64 + frac) - (steps as f64)) * step;
        hits.push((p + n * offset, g.signum()));
    }
    // The target's border has one polarity along a side: keep the majority.
    let positive = hits.iter().filter(|h| h.1 > 0.0).count();
    let sign = if positive * 2 >= hits.len() { 1.0 } else { -1.0 };
    let mut points: Vec<Point2<f64>> = hits.iter().filter(|h| h.1 == sign).map(|h| h.0).collect();
    let needed = ((cfg.samples_per_side as f64) * cfg.min_inlier_share).ceil() as usize;
    if points.len() < needed.max(3) {
        return None;
    }
    // Two rounds of outlier rejection.
    for _ in 0..2 {
        let line = fit_line(&points)?;
        let mut residuals: Vec<f64> = points.iter().map(|p| (line.n.dot(&p.coords) - line.c).abs()).collect();
        residuals.sort_by(|x, y| x.total_cmp(y));
        let tolerance = (3.0 * residuals[residuals.len() / 2]).max(0.5);
        points.retain(|p| (line.n.dot(&p.coords) - line.c).abs() <= tolerance);
        if points.len() < needed.max(3) {
            return None;
        }
    }
    fit_line(&points)
}

/// The outcome of [`refine_corners`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refinement {
    /// The corners, refined where both of their sides could be fitted.
    pub corners: [Point2<f64>; 4],
    /// How many corners were refined.
    pub refined: usize,
}

/// Refines the four corners (target order); corners whose sides cannot be
/// fitted are returned unchanged.
pub fn refine_corners(img: &GrayView<'_>, corners: &[Point2<f64>; 4], cfg: &RefineConfig) -> Refinement {
    if img.width < 2 || img.height < 2 || img.data.len() < img.width * img.height {
        return Refinement {
            corners: *corners,
            refined: 0,
        };
    }
    let sides: [Option<Line>; 4] = [0, 1, 2, 3].map(|i| fit_side(img, corners[i], corners[(i + 1) % 4], cfg));
    let mut out = *corners;
    let mut refined = 0;
    for i in 0..4 {
        // Corner i joins side i-1 (from corner i-1) and side i (to corner i+1).
        if let (Some(prev), Some(next)) = (&sides[(i + 3) % 4], &sides[i]) {
            if let Some(p) = intersect(prev, next) {
                if (p - corners[i]).norm() <= cfg.max_shift_px && p.x.is_finite() && p.y.is_finite() {
                    out[i] = p;
                    refined += 1;
                }
            }
        }
    }
    Refinement { corners: out, refined }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A dark quadrilateral (anti-aliased by supersampling) on a light
    /// background, with known corners.
    pub fn render_quad(corners: &[Point2<f64>; 4], w: usize, h: usize) -> Vec<u8> {
        let inside = |x: f64, y: f64| {
            (0..4).all(|i| {
                let a = corners[i];
                let b = corners[(i + 1) % 4];
                (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x) >= 0.0
            })
        };
        let mut data = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0_f64;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let (px, py) = (
                            x as f64 + (sx as f64 + 0.5) / 4.0 - 0.5,
                            y as f64 + (sy as f64 + 0.5) / 4.0 - 0.5,
                        );
                        acc += if inside(px, py) { 40.0 } else { 210.0 };
                    }
                }
                data[y * w + x] = (acc / 16.0).round() as u8;
            }
        }
        data
    }

    #[test]
    fn recovers_corners_to_subpixel_from_a_few_pixels_off() {
        let truth = [
            Point2::new(201.3, 152.7),
            Point2::new(418.6, 160.2),
            Point2::new(410.1, 305.4),
            Point2::new(207.8, 298.9),
        ];
        let (w, h) = (640, 480);
        let data = render_quad(&truth, w, h);
        let img = GrayView {
            width: w,
            height: h,
            data: &data,
        };
        let offsets = [(3.0, -2.0), (-2.5, 3.0), (2.0, 2.0), (-3.0, -1.5)];
        let guess = [0, 1, 2, 3].map(|i| Point2::new(truth[i].x + offsets[i].0, truth[i].y + offsets[i].1));
        let result = refine_corners(&img, &guess, &RefineConfig::default());
        assert_eq!(result.refined, 4);
        for (r, t) in result.corners.iter().zip(truth.iter()) {
            assert!((r - t).norm() < 0.3, "{r:?} vs {t:?}");
        }
    }

    #[test]
    fn a_blank_image_leaves_the_corners_alone() {
        let data = vec![128u8; 640 * 480];
        let img = GrayView {
            width: 640,
            height: 480,
            data: &data,
        };
        let guess = [
            Point2::new(200.0, 150.0),
            Point2::new(420.0, 150.0),
            Point2::new(420.0, 300.0),
            Point2::new(200.0, 300.0),
        ];
        let result = refine_corners(&img, &guess, &RefineConfig::default());
        assert_eq!((result.corners, result.refined), (guess, 0));
        let tiny = GrayView {
            width: 1,
            height: 1,
            data: &data[..1],
        };
        assert_eq!(refine_corners(&tiny, &guess, &RefineConfig::default()).refined, 0);
    }
}
