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
    fn sample(&self, x: f64, y: f64) -> Option<f64> {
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
    /// A corner whose support (see [`Refinement::support`]) is below this counts
    /// as not seen by the image, and may be repaired from the other three
    /// (see [`repair_corner`]); 0 turns the repair off.
    pub min_corner_support: f64,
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
            min_corner_support: 0.0,
        }
    }
}

impl RefineConfig {
    /// The command-line choices: no refinement at all, the default, or the
    /// default with the corner repair on.
    pub fn options(refine: bool, repair: bool) -> Option<Self> {
        refine.then(|| Self {
            min_corner_support: if repair { REPAIR_MIN_SUPPORT } else { 0.0 },
            ..Self::default()
        })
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
        let profile: Option<Vec<f64>> = (-steps - 1..=steps + 1)
            .map(|k| {
                let q = p + n * (k as f64 * step);
                img.sample(q.x, q.y)
            })
            .collect();
        let Some(profile) = profile else { continue };
        // Central differences, grey levels per px.
        let grad: Vec<f64> = (1..profile.len() - 1)
            .map(|i| (profile[i + 1] - profile[i - 1]) / (2.0 * step))
            .collect();
        let (best, g) = grad.iter().enumerate().fold(
            (0, 0.0_f64),
            |(bi, bg), (i, g)| if g.abs() > bg.abs() { (i, *g) } else { (bi, bg) },
        );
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
    /// Per corner, in [0, 1]: how well the image supports it (see
    /// `support_with_sides`); measured only when the repair is on
    /// (`min_corner_support > 0`), NaN otherwise.
    pub support: [f64; 4],
}

/// Refines the four corners (target order); corners whose sides cannot be
/// fitted are returned unchanged. With the repair on, also measures each
/// corner's support (off, that work is skipped: it is on every frame's path).
pub fn refine_corners(img: &GrayView<'_>, corners: &[Point2<f64>; 4], cfg: &RefineConfig) -> Refinement {
    if img.width < 2 || img.height < 2 || img.data.len() < img.width * img.height {
        return Refinement {
            corners: *corners,
            refined: 0,
            support: [0.0; 4],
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
    let support = if cfg.min_corner_support > 0.0 {
        support_with_sides(img, &out, &sides, cfg)
    } else {
        [f64::NAN; 4]
    };
    Refinement {
        corners: out,
        refined,
        support,
    }
}

/// How well the image supports each corner, in [0, 1].
///
/// The network's confidence does not drop reliably when a corner is hidden
/// by an occluder or washed out by a light spot, and a corner it misplaces
/// by more than a few pixels is off the target's border too. Either way the
/// border next to the corner is missing from where the corner says it is,
/// which is what this measures.
///
/// For each of the corner's two sides: 0 if the corner lies more than
/// 1.5 px off the side's fitted line, else the share of probes along that
/// line, from 3 px to a fifth of the side away from the corner, whose
/// strongest edge across the line lies on it. The corner's support is the
/// smaller of its two sides'. Sides that could not be fitted are taken as
/// the chord between the two corners.
fn support_with_sides(
    img: &GrayView<'_>,
    corners: &[Point2<f64>; 4],
    sides: &[Option<Line>; 4],
    cfg: &RefineConfig,
) -> [f64; 4] {
    const PROBES_PER_SIDE: usize = 6;
    const ON_LINE_PX: f64 = 1.5;
    // A narrow window: on brick or clutter a stronger edge a few pixels
    // away must not hide the border.
    const WINDOW_PX: f64 = 3.0;
    let step = 0.5;
    let steps = (WINDOW_PX.min(cfg.search_px) / step).round() as i32;
    // Whether the strongest edge across `n` at `p` lies on the line.
    let probe = |p: Point2<f64>, n: Vector2<f64>| -> bool {
        let profile: Option<Vec<f64>> = (-steps - 1..=steps + 1)
            .map(|k| {
                let q = p + n * (k as f64 * step);
                img.sample(q.x, q.y)
            })
            .collect();
        let Some(profile) = profile else { return false };
        let (best, g) = (1..profile.len() - 1)
            .map(|i| (i - 1, ((profile[i + 1] - profile[i - 1]) / (2.0 * step)).abs()))
            .fold((0, 0.0_f64), |(bi, bg), (i, g)| if g > bg { (i, g) } else { (bi, bg) });
        g >= cfg.min_gradient && ((best as f64 - steps as f64) * step).abs() <= ON_LINE_PX
    };
    // Support of corner `i` from side `side`, which runs towards corner `other`.
    let side_support = |i: usize, other: usize, side: usize| -> f64 {
        let corner = corners[i];
        let chord = corners[other] - corner;
        let length = chord.norm();
        if length.is_nan() || length < 16.0 {
            return 0.0;
        }
        let (start, d) = match &sides[side] {
            Some(line) => {
                let off = line.n.dot(&corner.coords) - line.c;
                if off.abs() > ON_LINE_PX {
                    return 0.0;
                }
                let dir = Vector2::new(line.n.y, -line.n.x);
                let dir = if dir.dot(&chord) >= 0.0 { dir } else { -dir };
                (corner - line.n * off, dir)
            }
            None => (corner, chord / length),
        };
        let n = Vector2::new(-d.y, d.x);
        let reach = (0.2 * length).max(6.0);
        let hits = (0..PROBES_PER_SIDE)
            .filter(|k| {
                let dist = 3.0 + (reach - 3.0) * (*k as f64 + 0.5) / PROBES_PER_SIDE as f64;
                probe(start + d * dist, n)
            })
            .count();
        hits as f64 / PROBES_PER_SIDE as f64
    };
    // Corner i: side i-1 runs from corner i-1 to i, side i from i to i+1.
    [0, 1, 2, 3].map(|i| side_support(i, (i + 1) % 4, i).min(side_support(i, (i + 3) % 4, (i + 3) % 4)))
}

/// The `min_corner_support` that turns the repair on: a corner with less
/// than half of its border probes on the border is not seen.
pub const REPAIR_MIN_SUPPORT: f64 = 0.5;

/// cos(82 deg): how far from a right angle the kept corners may be.
const MAX_COS_RIGHT_ANGLE: f64 = 0.139;

/// Which corner to rebuild from the other three, if any, and the refined
/// quadrilateral with it rebuilt.
///
/// The drone always faces the target's wall, so the target's image is a
/// near-parallelogram: a corner the image does not show (occluded, washed
/// out by a light spot, misplaced on a periodic texture) is then better
/// placed at `a + c - b` from its three neighbours than where the network
/// put it. A repair is tried when the four corners are not a parallelogram
/// (by more than 3 px), some corner's support is below `min_support`, and
/// the three corners kept make a right angle (within 8 deg: a near-frontal
/// view).
/// Each such corner is rebuilt in turn; the rebuild that leaves the other
/// three corners best supported by the image wins, and only if those three
/// are then supported on average. Views with true perspective have all four
/// corners supported and are left alone. Off when `min_corner_support` is 0.
pub fn repair_corner(
    img: &GrayView<'_>,
    corners: &[Point2<f64>; 4],
    support: &[f64; 4],
    cfg: &RefineConfig,
) -> Option<(usize, [Point2<f64>; 4])> {
    if cfg.min_corner_support <= 0.0 {
        return None;
    }
    let residual = (corners[0] - corners[1] + (corners[2] - corners[3])).norm();
    if residual.is_nan() || residual <= 3.0 || support.iter().all(|s| *s >= cfg.min_corner_support) {
        return None;
    }
    let mut best: Option<(usize, [Point2<f64>; 4], f64)> = None;
    for i in (0..4).filter(|i| support[*i] < cfg.min_corner_support) {
        let (prev, opposite, next) = (corners[(i + 3) % 4], corners[(i + 2) % 4], corners[(i + 1) % 4]);
        // Only a near-frontal view (the three kept corners at a right
        // angle) is a parallelogram; under perspective, leave it alone.
        let (a, b) = (prev - opposite, next - opposite);
        let cos = a.dot(&b) / (a.norm() * b.norm());
        if cos.is_nan() || cos.abs() > MAX_COS_RIGHT_ANGLE {
            continue;
        }
        let rebuilt = Point2::from(prev.coords + next.coords - opposite.coords);
        if !(rebuilt.x.is_finite() && rebuilt.y.is_finite()) {
            continue;
        }
        let mut quad = *corners;
        quad[i] = rebuilt;
        // The rebuilt quadrilateral's sides are right again: refine it.
        let after = refine_corners(img, &quad, cfg);
        let others = (0..4).filter(|j| *j != i).map(|j| after.support[j]).sum::<f64>() / 3.0;
        if best.as_ref().map_or(true, |(_, _, score)| others > *score) {
            best = Some((i, after.corners, others));
        }
    }
    best.filter(|(_, _, score)| *score >= cfg.min_corner_support)
        .map(|(i, q, _)| (i, q))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dark quadrilateral (anti-aliased by supersampling) on a light
    /// background, with known corners.
    fn render_quad(corners: &[Point2<f64>; 4], w: usize, h: usize) -> Vec<u8> {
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
        let with_support = RefineConfig::options(true, true).unwrap();
        let result = refine_corners(&img, &guess, &with_support);
        assert_eq!(result.refined, 4);
        for (r, t) in result.corners.iter().zip(truth.iter()) {
            assert!((r - t).norm() < 0.3, "{r:?} vs {t:?}");
        }
        assert_eq!(result.support, [1.0; 4]);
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
        let with_support = RefineConfig::options(true, true).unwrap();
        let result = refine_corners(&img, &guess, &with_support);
        assert_eq!((result.corners, result.refined, result.support), (guess, 0, [0.0; 4]));
        // Without the repair the support is not measured at all.
        assert!(refine_corners(&img, &guess, &RefineConfig::default())
            .support
            .iter()
            .all(|s| s.is_nan()));
        let tiny = GrayView {
            width: 1,
            height: 1,
            data: &data[..1],
        };
        assert_eq!(refine_corners(&tiny, &guess, &RefineConfig::default()).refined, 0);
    }

    #[test]
    fn command_line_options_map_to_configs() {
        assert_eq!(RefineConfig::options(false, true), None);
        assert_eq!(RefineConfig::options(true, false), Some(RefineConfig::default()));
        let repair = RefineConfig::options(true, true).unwrap();
        assert_eq!(repair.min_corner_support, REPAIR_MIN_SUPPORT);
        assert_eq!(repair.search_px, RefineConfig::default().search_px);
    }

    #[test]
    fn a_corner_off_the_border_is_unsupported_and_rebuilt_from_the_other_three() {
        let truth = [
            Point2::new(201.0, 150.0),
            Point2::new(421.0, 152.0),
            Point2::new(419.0, 302.0),
            Point2::new(199.0, 300.0),
        ];
        let data = render_quad(&truth, 640, 480);
        let img = GrayView {
            width: 640,
            height: 480,
            data: &data,
        };
        // Corner 1 is 25 px off (as the network puts a hidden corner).
        let mut guess = truth;
        guess[1] = Point2::new(440.0, 170.0);
        let cfg = RefineConfig {
            min_corner_support: REPAIR_MIN_SUPPORT,
            ..RefineConfig::default()
        };
        let result = refine_corners(&img, &guess, &cfg);
        assert!(result.support[1] < 0.5, "{:?}", result.support);
        let (i, quad) = repair_corner(&img, &result.corners, &result.support, &cfg).unwrap();
        assert_eq!(i, 1);
        for (p, t) in quad.iter().zip(truth.iter()) {
            assert!((p - t).norm() < 1.0, "{p:?} vs {t:?}");
        }
        // The true quadrilateral needs no repair.
        let good = refine_corners(&img, &truth, &cfg);
        assert_eq!(repair_corner(&img, &good.corners, &good.support, &cfg), None);
    }
}
