//! Rebuilding a corner the image does not show from the other three.
//!
//! The network places a corner that is hidden by an occluder or washed out
//! by a light spot 10-40 px off, and its confidence for that corner stays
//! high, so the law cannot leave it out. The three others are still right,
//! and the target is a rectangle of known aspect ratio seen by a camera of
//! known intrinsics: three corners then fix the fourth (a right angle and a
//! side ratio give the two unknown depth ratios). Which corner to rebuild is
//! decided by the image: each candidate quadrilateral is refined and scored
//! by how much of its border lies on an edge of the image, and a rebuild is
//! kept only when it explains the image clearly better than the network's
//! quadrilateral. Unlike a parallelogram rule, the rebuild is exact under
//! perspective, so tilted views are not made worse.

use nalgebra::{Point2, Vector2, Vector3};

use super::refine::{gradient_profile, refine_corners, strongest, GrayView, RefineConfig};
use crate::ibvs::PinholeCamera;

/// Settings of the corner completion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompletionConfig {
    /// Intrinsics of the frames (scaled to the frame if its size differs).
    pub camera: PinholeCamera,
    /// The target's width over its height (its top side over its left side).
    pub target_aspect: f64,
    /// A quadrilateral that is the image of such a rectangle to within this
    /// (plus the amplified noise) is left alone, px (see
    /// [`is_rectangle_image`]): the rebuild is only tried when the four
    /// corners cannot all be right.
    pub max_consistent_px: f64,
    /// The refined corners' expected error, px: how far a right detection
    /// may be from a rectangle's image is this, amplified by the view.
    pub corner_noise_px: f64,
    /// How much more of the border a rebuild must put on image edges.
    pub min_gain: f64,
}

impl Default for CompletionConfig {
    /// The paper's camera and target (0.30 m x 0.20 m); quadrilaterals
    /// within 3 px (plus 1.5 px of corner noise, as the view amplifies it)
    /// of a rectangle's image are left alone, and a rebuild
    /// must put another 6 % of the border on edges to be kept.
    fn default() -> Self {
        Self {
            camera: PinholeCamera::paper(),
            target_aspect: 1.5,
            max_consistent_px: 3.0,
            corner_noise_px: 1.5,
            min_gain: 0.06,
        }
    }
}

/// The outcome of [`complete_corner`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Completion {
    /// The corner that was rebuilt, if any.
    pub rebuilt: Option<usize>,
    /// The quadrilateral: rebuilt and refined, or the input unchanged.
    pub corners: [Point2<f64>; 4],
    /// Border support of the input and of the result (see
    /// [`border_support`]); NaN when the input was a rectangle's image and
    /// nothing was tried.
    pub support_before: f64,
    pub support_after: f64,
}

/// Where corner `missing` of a rectangle can lie, given the image of the
/// other three (pixels, target order: TL, TR, BR, BL). `aspect` is the
/// length of sides 0 and 2 (TL-TR, BR-BL) over sides 1 and 3. Empty if the
/// three points cannot be the image of a rectangle's corners in front of
/// the camera.
///
/// With the opposite corner at depth 1, the neighbours' depths `a` and `b`
/// must make the two sides from the opposite corner perpendicular and in
/// the right ratio. Like any three-point pose, this has more than one
/// solution for a tilted view (two meet for a frontal one): every distinct
/// solution is returned ([`quartic_depths`], polished by Newton's method),
/// and the fourth point or the image decides between them.
pub fn rectangle_corners(
    camera: &PinholeCamera,
    corners: &[Point2<f64>; 4],
    missing: usize,
    aspect: f64,
) -> Vec<Point2<f64>> {
    let mut out: Vec<Point2<f64>> = Vec::new();
    if missing > 3 || !(aspect.is_finite() && aspect > 0.0) {
        return out;
    }
    let ray = |p: Point2<f64>| {
        let n = camera.pixel_to_normalized(p);
        Vector3::new(n.x, n.y, 1.0)
    };
    let (prev, opposite, next) = ((missing + 3) % 4, (missing + 2) % 4, (missing + 1) % 4);
    let (rp, ro, rn) = (ray(corners[prev]), ray(corners[opposite]), ray(corners[next]));
    // Side `opposite -> prev` is side index `opposite`; `next -> opposite`
    // is side `next`. Even sides are the width.
    let length = |side: usize| if side % 2 == 0 { aspect } else { 1.0 };
    let rho2 = (length(opposite) / length(next)).powi(2);
    // Newton from the quartic's roots, and from a few depth ratios near a
    // frontal view's (where two roots meet and the eigenvalues come out a
    // near-real pair).
    let starts = quartic_depths(&rp, &ro, &rn, rho2).into_iter().chain([
        (1.0, 1.0),
        (0.6, 1.4),
        (1.4, 0.6),
        (0.6, 0.6),
        (1.4, 1.4),
    ]);
    for (a0, b0) in starts {
        let Some((a, b)) = solve_depths(&rp, &ro, &rn, rho2, a0, b0) else {
            continue;
        };
        let p = rp * a + rn * b - ro;
        if p.z <= 1e-6 {
            continue;
        }
        let px = camera.normalized_to_pixel(Point2::new(p.x / p.z, p.y / p.z));
        if px.x.is_finite() && px.y.is_finite() && out.iter().all(|q| (q - px).norm() > 0.01) {
            out.push(px);
        }
    }
    out
}

/// Every solution `(a, b)` of [`rectangle_corners`]' two conditions with
/// both depths positive, to be polished by [`solve_depths`]: the right
/// angle is linear in `a` for a given `b`, so `a = (b rn.ro - |ro|^2) / (b
/// rp.rn - rp.ro)`, and the side ratio then leaves a quartic in `b`, whose
/// roots are the eigenvalues of its companion matrix. Newton's method from
/// a few fixed depth ratios alone missed the true corner of close, tilted
/// views: the held-out renders' 311-351 px prints, whose true corners came
/// out 30-46 px from every solution found.
fn quartic_depths(rp: &Vector3<f64>, ro: &Vector3<f64>, rn: &Vector3<f64>, rho2: f64) -> Vec<(f64, f64)> {
    // Polynomials in b, lowest power first.
    fn times(p: &[f64], q: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; p.len() + q.len() - 1];
        for (i, x) in p.iter().enumerate() {
            for (j, y) in q.iter().enumerate() {
                out[i + j] += x * y;
            }
        }
        out
    }
    let (c1, c0) = (rn.dot(ro), ro.norm_squared());
    let (d1, d0) = (rp.dot(rn), rp.dot(ro));
    let (num, den) = ([-c0, c1], [-d0, d1]);
    // |a rp - ro|^2 - rho2 |b rn - ro|^2 = 0, times den^2.
    let sides = [c0 * (1.0 - rho2), 2.0 * rho2 * c1, -rho2 * rn.norm_squared()];
    let mut g = [0.0; 5];
    for (k, v) in times(&num, &num).iter().enumerate() {
        g[k] += rp.norm_squared() * v;
    }
    for (k, v) in times(&num, &den).iter().enumerate() {
        g[k] -= 2.0 * d0 * v;
    }
    for (k, v) in times(&times(&den, &den), &sides).iter().enumerate() {
        g[k] += v;
    }
    let lead = g[4];
    let size = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(size.is_finite() && lead.abs() > 1e-12 * size) {
        return Vec::new();
    }
    let companion = nalgebra::Matrix4::from_fn(|r, c| {
        if c == 3 {
            -g[r] / lead
        } else if r == c + 1 {
            1.0
        } else {
            0.0
        }
    });
    // Bounded: nalgebra's unbounded QR iteration can cycle on a companion
    // matrix (its issue 611), and this runs in the servo's checks; without
    // the eigenvalues the fixed starts remain.
    let Some(schur) = nalgebra::linalg::Schur::try_new(companion, f64::EPSILON, 200) else {
        return Vec::new();
    };
    schur
        .complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-3 * (1.0 + z.re.abs()) && z.re > 0.0)
        .filter_map(|z| {
            let b = z.re;
            let d = b * d1 - d0;
            let a = (b * c1 - c0) / d;
            (d.abs() > 1e-12 && a.is_finite() && a > 0.0).then_some((a, b))
        })
        .collect()
}

/// Newton's method on the two depth ratios of [`rectangle_corners`], from
/// `(a0, b0)`.
fn solve_depths(
    rp: &Vector3<f64>,
    ro: &Vector3<f64>,
    rn: &Vector3<f64>,
    rho2: f64,
    a0: f64,
    b0: f64,
) -> Option<(f64, f64)> {
    let (mut a, mut b) = (a0, b0);
    for _ in 0..40 {
        let side_a = rp * a - ro;
        let side_b = rn * b - ro;
        let f1 = side_a.dot(&side_b);
        let f2 = side_a.norm_squared() - rho2 * side_b.norm_squared();
        let (j11, j12) = (rp.dot(&side_b), side_a.dot(rn));
        let (j21, j22) = (2.0 * side_a.dot(rp), -2.0 * rho2 * side_b.dot(rn));
        let det = j11 * j22 - j12 * j21;
        if !det.is_finite() || det.abs() < 1e-14 {
            return None;
        }
        let da = (f1 * j22 - f2 * j12) / det;
        let db = (j11 * f2 - j21 * f1) / det;
        a -= da;
        b -= db;
        if da.abs() + db.abs() < 1e-13 {
            break;
        }
    }
    let side_a = rp * a - ro;
    let side_b = rn * b - ro;
    let scale = (side_a.norm() + side_b.norm()).powi(2);
    let residual = (side_a.dot(&side_b).abs() + (side_a.norm_squared() - rho2 * side_b.norm_squared()).abs()) / scale;
    (a > 0.0 && b > 0.0 && residual < 1e-9).then_some((a, b))
}

/// How far `quad` is from the image of a rectangle of the given aspect
/// ratio, px: over the four corners, the largest distance of a corner from
/// the nearest place the other three put it ([`rectangle_corners`]). With
/// one corner off by `d`, every corner's prediction involves it or is it,
/// so this is about `d`; for a right quadrilateral it is the detection
/// noise, amplified. The largest, not the smallest: the second three-point
/// solution can explain one misplaced corner, but not all four
/// leave-one-outs at once. `None` if some corner cannot be predicted.
pub fn rectangle_residual(camera: &PinholeCamera, quad: &[Point2<f64>; 4], aspect: f64) -> Option<f64> {
    let mut worst: Option<f64> = None;
    for i in 0..4 {
        let r = nearest_prediction(camera, quad, i, aspect)?.1;
        worst = Some(worst.map_or(r, |w| w.max(r)));
    }
    worst
}

/// Whether `quad` can be the image of the rectangle, given that each
/// corner may be off by `noise_px`: every corner within `tolerance_px` plus
/// the noise as amplified by its prediction from the other three. Three
/// points pin the fourth down poorly when the view is oblique or the
/// target small (1 px on one of them moves the prediction by several), so
/// a fixed tolerance would call most right detections wrong there.
pub fn is_rectangle_image(
    camera: &PinholeCamera,
    quad: &[Point2<f64>; 4],
    aspect: f64,
    tolerance_px: f64,
    noise_px: f64,
) -> bool {
    (0..4).all(|i| {
        nearest_prediction(camera, quad, i, aspect).is_some_and(|(predicted, residual)| {
            // The nudges cost six more solutions: only when needed.
            residual <= tolerance_px
                || residual <= tolerance_px + noise_px * prediction_gain(camera, quad, i, aspect, &predicted)
        })
    })
}

/// Where the other three put corner `i` (the solution nearest to it), and
/// its distance from there.
fn nearest_prediction(
    camera: &PinholeCamera,
    quad: &[Point2<f64>; 4],
    i: usize,
    aspect: f64,
) -> Option<(Point2<f64>, f64)> {
    rectangle_corners(camera, quad, i, aspect)
        .into_iter()
        .map(|p| (p, (p - quad[i]).norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// How far corner `i`'s prediction moves per pixel of error on the other
/// three: the largest of the six one-pixel nudges.
fn prediction_gain(
    camera: &PinholeCamera,
    quad: &[Point2<f64>; 4],
    i: usize,
    aspect: f64,
    predicted: &Point2<f64>,
) -> f64 {
    let mut gain: f64 = 0.0;
    for j in (0..4).filter(|j| *j != i) {
        for nudge in [Vector2::new(1.0, 0.0), Vector2::new(0.0, 1.0)] {
            let mut q = *quad;
            q[j] += nudge;
            let moved = rectangle_corners(camera, &q, i, aspect)
                .into_iter()
                .map(|p| (p - predicted).norm())
                .min_by(|a, b| a.total_cmp(b));
            gain = gain.max(moved.unwrap_or(f64::INFINITY));
        }
    }
    gain
}

/// Share, in [0, 1], of the probes along the whole border of `quad` whose
/// strongest edge across the border lies on it (within 1.5 px): how much of
/// the quadrilateral the image shows. Probes stay 3 px clear of the
/// corners; on each side only the majority polarity counts, as the
/// target's border has one polarity along a side.
pub fn border_support(img: &GrayView<'_>, quad: &[Point2<f64>; 4], cfg: &RefineConfig) -> f64 {
    const PROBES_PER_SIDE: usize = 16;
    const ON_LINE_PX: f64 = 1.5;
    // A narrow window: on brick or clutter a stronger edge a few pixels
    // away must not hide the border.
    const WINDOW_PX: f64 = 3.0;
    let step = 0.5;
    let steps = (WINDOW_PX / step).round() as i32;
    let mut hits = 0;
    for i in 0..4 {
        let (a, b) = (quad[i], quad[(i + 1) % 4]);
        let along = b - a;
        let length = along.norm();
        if length.is_nan() || length < 8.0 {
            continue;
        }
        let d = along / length;
        let n = Vector2::new(-d.y, d.x);
        let (mut positive, mut negative) = (0, 0);
        for k in 0..PROBES_PER_SIDE {
            let t = 3.0 + (length - 6.0) * (k as f64 + 0.5) / PROBES_PER_SIDE as f64;
            let p = a + d * t;
            if let Some(offset_and_sign) = strongest_edge(img, p, n, steps, step, cfg.min_gradient) {
                let (offset, sign) = offset_and_sign;
                if offset.abs() <= ON_LINE_PX {
                    if sign > 0.0 {
                        positive += 1;
                    } else {
                        negative += 1;
                    }
                }
            }
        }
        hits += positive.max(negative);
    }
    hits as f64 / (4 * PROBES_PER_SIDE) as f64
}

/// The offset (px along `n`) and sign of the strongest edge across `p`
/// within `steps * step` px, if it is at least `min_gradient` strong.
fn strongest_edge(
    img: &GrayView<'_>,
    p: Point2<f64>,
    n: Vector2<f64>,
    steps: i32,
    step: f64,
    min_gradient: f64,
) -> Option<(f64, f64)> {
    let grad = gradient_profile(img, p, n, steps, step)?;
    let (best, g) = strongest(&grad);
    (g.abs() >= min_gradient).then(|| ((best as f64 - steps as f64) * step, g.signum()))
}

/// Rebuild-and-refine rounds per candidate corner.
const ROUNDS: usize = 3;

/// Rebuilds the corner the image does not show, if there is one.
///
/// `corners` are the refined network corners. When they are not the image
/// of the target's rectangle ([`is_rectangle_image`]), each corner in turn
/// is rebuilt from the other three with [`rectangle_corners`] (each
/// solution) and refined; the candidate with the best border support wins
/// if it beats the input by `min_gain`.
pub fn complete_corner(
    img: &GrayView<'_>,
    corners: &[Point2<f64>; 4],
    refine: &RefineConfig,
    cfg: &CompletionConfig,
) -> Completion {
    let camera = scaled_camera(&cfg.camera, img.width, img.height);
    let mut out = Completion {
        rebuilt: None,
        corners: *corners,
        support_before: f64::NAN,
        support_after: f64::NAN,
    };
    // Most frames end here, on every frame's path: the border is only
    // measured when a rebuild is tried.
    if is_rectangle_image(
        &camera,
        corners,
        cfg.target_aspect,
        cfg.max_consistent_px,
        cfg.corner_noise_px,
    ) {
        return out;
    }
    let before = border_support(img, corners, refine);
    out.support_before = before;
    out.support_after = before;
    for (i, start) in (0..4).flat_map(|i| {
        rectangle_corners(&camera, corners, i, cfg.target_aspect)
            .into_iter()
            .map(move |p| (i, p))
    }) {
        // A misplaced corner also spoils the fit of its neighbours' other
        // sides; rebuilding and refining in turn lets both settle. The
        // rebuilt corner ends where the other three (refined) put it: the
        // image does not show it, so its own sides cannot place it.
        let mut refined = *corners;
        refined[i] = start;
        let mut settled = true;
        for _ in 0..ROUNDS {
            refined = refine_corners(img, &refined, refine).corners;
            match nearest_prediction(&camera, &refined, i, cfg.target_aspect) {
                Some((p, _)) => refined[i] = p,
                None => {
                    settled = false;
                    break;
                }
            }
        }
        if !settled {
            continue;
        }
        let support = border_support(img, &refined, refine);
        if support >= out.support_after.max(before + cfg.min_gain) {
            out = Completion {
                rebuilt: Some(i),
                corners: refined,
                support_before: before,
                support_after: support,
            };
        }
    }
    out
}

/// `camera` for frames of `width` x `height` (a camera_info of another
/// resolution, or the paper's camera on a resized stream).
fn scaled_camera(camera: &PinholeCamera, width: usize, height: usize) -> PinholeCamera {
    if camera.width as usize == width && camera.height as usize == height || camera.width == 0 || camera.height == 0 {
        return *camera;
    }
    let (sx, sy) = (width as f64 / camera.width as f64, height as f64 / camera.height as f64);
    PinholeCamera {
        width: width as u32,
        height: height as u32,
        fx: camera.fx * sx,
        fy: camera.fy * sy,
        cx: camera.cx * sx,
        cy: camera.cy * sy,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

    /// The image of a 0.30 m x 0.20 m rectangle (target order) seen from a
    /// camera at `distance` with the given roll, pitch, yaw of the target.
    fn rectangle_image(
        camera: &PinholeCamera,
        distance: f64,
        rpy: (f64, f64, f64),
        shift: (f64, f64),
    ) -> [Point2<f64>; 4] {
        let (hw, hh) = (0.15, 0.10);
        // Target frame: x right, y down, z away from the camera.
        let corners = [
            Point3::new(-hw, -hh, 0.0),
            Point3::new(hw, -hh, 0.0),
            Point3::new(hw, hh, 0.0),
            Point3::new(-hw, hh, 0.0),
        ];
        let pose = Isometry3::from_parts(
            Translation3::new(shift.0, shift.1, distance),
            UnitQuaternion::from_euler_angles(rpy.0, rpy.1, rpy.2),
        );
        corners.map(|p| camera.project(&(pose * p)).expect("in front"))
    }

    #[test]
    fn three_corners_of_a_tilted_rectangle_give_the_fourth() {
        let camera = PinholeCamera::paper();
        for (distance, rpy, shift) in [
            (0.8, (0.0, 0.0, 0.0), (0.0, 0.0)),
            (1.5, (0.3, -0.4, 0.2), (0.1, -0.05)),
            (2.5, (-0.5, 0.6, -0.3), (-0.3, 0.2)),
        ] {
            let quad = rectangle_image(&camera, distance, rpy, shift);
            for missing in 0..4 {
                let solutions = rectangle_corners(&camera, &quad, missing, 1.5);
                assert!(
                    solutions.iter().any(|p| (p - quad[missing]).norm() < 1e-6),
                    "{missing}: {solutions:?} vs {}",
                    quad[missing]
                );
            }
            let r = rectangle_residual(&camera, &quad, 1.5).expect("solvable");
            assert!(r < 1e-6);
            // One corner 10 px off is not a rectangle's image any more.
            for i in 0..4 {
                let mut moved = quad;
                moved[i] += Vector2::new(8.0, -6.0);
                let r = rectangle_residual(&camera, &moved, 1.5).unwrap_or(f64::INFINITY);
                assert!(r > 3.0, "corner {i} moved: residual {r}");
            }
        }
    }

    proptest::proptest! {
        /// Every corner of any rectangle's image is among the solutions
        /// its three others give: close, strongly tilted views included
        /// (the held-out renders' 300 px prints were not, from fixed
        /// starting depths alone). Within 0.01 px, the distance under which
        /// two solutions count as one: near a frontal view two roots meet,
        /// and there Newton's method converges only linearly (a view 2.9 m
        /// off, tilted 0.04 rad, ended 0.0067 px from its corner; within
        /// 1e-4 px, as first written, the test failed on it at random).
        #[test]
        fn every_view_of_a_rectangle_has_each_corner_among_the_solutions(
            distance in 0.35f64..3.0,
            roll in -1.1f64..1.1,
            pitch in -1.1f64..1.1,
            yaw in -3.1f64..3.1,
            shift in (-0.15f64..0.15, -0.1f64..0.1),
        ) {
            let camera = PinholeCamera::paper();
            let quad = rectangle_image(&camera, distance, (roll, pitch, yaw), shift);
            for missing in 0..4 {
                let solutions = rectangle_corners(&camera, &quad, missing, 1.5);
                proptest::prop_assert!(
                    solutions.iter().any(|p| (p - quad[missing]).norm() < 0.01),
                    "corner {}: {:?} vs {}", missing, solutions, quad[missing]
                );
            }
        }
    }

    #[test]
    fn a_hidden_corner_is_rebuilt_and_a_right_quadrilateral_left_alone() {
        let camera = PinholeCamera::paper();
        let truth = rectangle_image(&camera, 1.0, (0.1, -0.15, 0.05), (0.02, -0.01));
        let (w, h) = (640, 480);
        let mut data = crate::perception::refine::tests::render_quad(&truth, w, h);
        // A box in front of corner 1 (TR), as in the occlusion world.
        let hidden = truth[1];
        for y in (hidden.y as usize - 15)..(hidden.y as usize + 15) {
            for x in (hidden.x as usize - 15)..(hidden.x as usize + 15) {
                data[y * w + x] = 90;
            }
        }
        let img = GrayView {
            width: w,
            height: h,
            data: &data,
        };
        let refine = RefineConfig::default();
        let cfg = CompletionConfig {
            camera,
            ..CompletionConfig::default()
        };
        // The network puts the hidden corner 20 px off.
        let mut guess = truth;
        guess[1] += Vector2::new(-12.0, 16.0);
        let guess = refine_corners(&img, &guess, &refine).corners;
        let out = complete_corner(&img, &guess, &refine, &cfg);
        assert_eq!(out.rebuilt, Some(1), "{out:?}");
        assert!(out.support_after > out.support_before);
        let errors: Vec<f64> = out
            .corners
            .iter()
            .zip(truth.iter())
            .map(|(p, t)| (p - t).norm())
            .collect();
        assert!(errors[1] < 4.0, "the hidden corner, 20 px off before: {errors:?}");
        for i in [0, 2, 3] {
            assert!(errors[i] < 1.0, "{errors:?}");
        }
        // The right corners are a rectangle's image: nothing to rebuild.
        let right = complete_corner(&img, &truth, &refine, &cfg);
        assert_eq!((right.rebuilt, right.corners), (None, truth));
    }
}
