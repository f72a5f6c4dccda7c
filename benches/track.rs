//! The tracked alignment (what ibvs_node runs on nearly every frame in
//! flight): the print aligned from the last frame's alignment on the next
//! frame, the camera 1 cm and 0.3 degrees of yaw further, in the ideal and
//! occlusion worlds, at the paper's start (print about 60 px wide) and goal
//! (about 200 px). Prints the median and best of 200 runs per case, ms,
//! and beside it the servo's test of the print's content sitting where the
//! aligned corners put it (`PrintTemplate::displaced_cells`, which the
//! aligner and the servo each run on every aligned frame).
//!
//! A second table tracks the print through 12 moves of a frame, a third
//! the same frame again and again (a hover).
//!
//! `cargo bench --bench track`

use std::f64::consts::FRAC_PI_2;
use std::hint::black_box;
use std::time::Instant;

use deep_ibvs::ibvs::camera::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::align::{AlignConfig, GrayPyramid, PrintAligner};
use deep_ibvs::perception::preprocess::RawImage;
use deep_ibvs::perception::refine::GrayView;
use deep_ibvs::perception::verify::{PrintTemplate, VerifyConfig};
use deep_ibvs::plant::{render, QuadState, World, WorldKind};
use nalgebra::{Isometry3, Point2, Translation3, Vector3};

fn camera_pose(position: Vector3<f64>, yaw: f64) -> Isometry3<f64> {
    let s = QuadState::hovering_at(position, yaw);
    Isometry3::from_parts(Translation3::from(s.position), s.attitude) * CameraMount::default().body_from_camera()
}

fn gray(img: &RgbImage) -> Vec<u8> {
    img.data
        .chunks_exact(3)
        .map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).round() as u8)
        .collect()
}

fn view(g: &[u8]) -> GrayView<'_> {
    GrayView {
        width: 640,
        height: 480,
        data: g,
    }
}

/// Moves of the camera between two frames at 30 Hz (up to 0.45 m/s and
/// 15 deg/s): along and across the wall, up, and turning, alone and
/// together.
const MOVES: [([f64; 3], f64); 12] = [
    ([0.01, 0.0, 0.0], 0.3),
    ([-0.01, 0.0, 0.0], -0.3),
    ([0.0, 0.01, 0.0], 0.0),
    ([0.0, -0.015, 0.0], 0.0),
    ([0.0, 0.0, 0.01], 0.0),
    ([0.0, 0.0, -0.01], 0.2),
    ([0.005, 0.005, 0.0], 0.0),
    ([0.0, 0.0, 0.0], 0.5),
    ([0.0, 0.0, 0.0], -0.5),
    ([0.01, -0.01, 0.005], 0.3),
    ([-0.005, 0.01, -0.005], -0.2),
    ([0.003, 0.0, 0.0], 0.1),
];

/// The tracked alignment after each of [`MOVES`] from `at`: median time
/// over all moves and runs, ms, the mean iterations, the worst corner's
/// distance from the truth, px, and the moves whose tracking failed.
fn over_moves(
    aligner: &PrintAligner,
    camera: &PinholeCamera,
    world: &World,
    at: Vector3<f64>,
    runs: usize,
) -> (f64, f64, f64, usize) {
    let (mut times, mut iterations, mut worst, mut failed) = (Vec::new(), 0usize, 0.0f64, 0);
    let before = camera_pose(at, FRAC_PI_2);
    let corners_at = |pose: &Isometry3<f64>| truth_at(world, camera, pose);
    let mut frame = RgbImage::new(camera.width, camera.height);
    render(world, camera, &before, 2.0, &mut frame).unwrap_or_else(|e| panic!("{e}"));
    let first = gray(&frame);
    let Ok(last) = aligner.align(&GrayPyramid::new(view(&first), 4), &corners_at(&before)) else {
        return (f64::NAN, f64::NAN, f64::NAN, MOVES.len());
    };
    for (step, yaw_deg) in MOVES {
        let after = camera_pose(at + Vector3::from(step), FRAC_PI_2 + yaw_deg.to_radians());
        render(world, camera, &after, 2.0, &mut frame).unwrap_or_else(|e| panic!("{e}"));
        let g = gray(&frame);
        let pyramid = GrayPyramid::new(view(&g), 4);
        for _ in 0..runs {
            let t = Instant::now();
            black_box(aligner.track(black_box(&pyramid), &last).is_ok());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        match aligner.track(&pyramid, &last) {
            Ok(a) => {
                let truth = corners_at(&after);
                let off = (0..4).map(|i| (a.corners[i] - truth[i]).norm()).fold(0.0, f64::max);
                // A corner the camera cannot project has no truth to
                // judge by: counted as failed, not as 0 px.
                if (0..4).all(|i| truth[i].x.is_finite() && truth[i].y.is_finite()) {
                    iterations += a.iterations;
                    worst = worst.max(off);
                } else {
                    failed += 1;
                }
            }
            Err(_) => failed += 1,
        }
    }
    times.sort_by(f64::total_cmp);
    let tracked = (MOVES.len() - failed).max(1);
    (
        times[times.len() / 2],
        iterations as f64 / tracked as f64,
        worst,
        failed,
    )
}

/// The print's true corners in the frame from `pose` (NaN for a corner
/// the camera cannot project).
fn truth_at(world: &World, camera: &PinholeCamera, pose: &Isometry3<f64>) -> [Point2<f64>; 4] {
    world
        .target_corners_in_camera(pose)
        .map(|p| camera.project(&p).unwrap_or(Point2::new(f64::NAN, f64::NAN)))
}

fn main() {
    let camera = PinholeCamera::paper();
    let aligner = PrintAligner::load(std::path::Path::new("models/target_print.png"), AlignConfig::default())
        .unwrap_or_else(|e| panic!("{e}"));
    let template = PrintTemplate::load(std::path::Path::new("models/target_print.png"), VerifyConfig::default())
        .unwrap_or_else(|e| panic!("{e}"));
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this
    // binary too, where three runs check that it works.
    let runs = if std::env::args().any(|a| a == "--bench") {
        200
    } else {
        3
    };
    println!("tracked alignment of one 640x480 frame, median (best) of {runs} runs, ms; the displacement test:");
    for kind in [WorldKind::Ideal, WorldKind::Occlusion] {
        let world = World::new(kind);
        for (name, at) in [
            ("start", Vector3::new(-1.0, -2.5, 1.5)),
            ("goal", Vector3::new(0.0, -0.8, 1.0)),
        ] {
            let before = camera_pose(at, FRAC_PI_2);
            let after = camera_pose(at + Vector3::new(0.01, 0.0, 0.0), FRAC_PI_2 + 0.3f64.to_radians());
            let mut frames = [
                RgbImage::new(camera.width, camera.height),
                RgbImage::new(camera.width, camera.height),
            ];
            // The occluder's swing puts its edge over the print at t = 2 s.
            let time = 2.0;
            render(&world, &camera, &before, time, &mut frames[0]).unwrap_or_else(|e| panic!("{e}"));
            render(&world, &camera, &after, time, &mut frames[1]).unwrap_or_else(|e| panic!("{e}"));
            let truth = truth_at(&world, &camera, &before);
            let grays = [gray(&frames[0]), gray(&frames[1])];
            let Ok(last) = aligner.align(&GrayPyramid::new(view(&grays[0]), 4), &truth) else {
                println!("{kind}_{name}: the first frame does not align; skipped");
                continue;
            };
            let pyramid = GrayPyramid::new(view(&grays[1]), 4);
            let mut times: Vec<f64> = (0..runs)
                .map(|_| {
                    let t = Instant::now();
                    black_box(aligner.track(black_box(&pyramid), &last).is_ok());
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            let result = aligner.track(&pyramid, &last);
            let truth_after = truth_at(&world, &camera, &after);
            let raw = RawImage::rgb8(camera.width, camera.height, &frames[1].data);
            let corners = result.as_ref().map_or(last.corners, |a| a.corners);
            let mut test: Vec<f64> = (0..runs)
                .map(|_| {
                    let t = Instant::now();
                    black_box(template.displaced_cells(black_box(&raw), &corners));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            test.sort_by(f64::total_cmp);
            let displacement = template.displaced_cells(&raw, &corners);
            println!(
                "{:<16} {:>6.3} ({:.3})  {}; displacement test {:.3} ({:.3}), {} of {} cells displaced",
                format!("{kind}_{name}"),
                times[runs / 2],
                times[0],
                match result {
                    Ok(a) => format!(
                        "{} iterations, {:.3} px off the truth",
                        a.iterations,
                        (0..4)
                            .map(|i| (a.corners[i] - truth_after[i]).norm())
                            .fold(0.0, f64::max)
                    ),
                    Err(e) => format!("fails: {e}"),
                },
                test[runs / 2],
                test[0],
                displacement.displaced,
                displacement.judged
            );
        }
    }
    let move_runs = runs.min(20);
    println!(
        "over {} moves of one frame at 30 Hz, median of {move_runs} runs each, ms; mean iterations; worst corner off the truth:",
        MOVES.len()
    );
    for kind in [WorldKind::Ideal, WorldKind::Occlusion] {
        let world = World::new(kind);
        for (name, at) in [
            ("start", Vector3::new(-1.0, -2.5, 1.5)),
            ("goal", Vector3::new(0.0, -0.8, 1.0)),
        ] {
            let (median, iterations, worst, failed) = over_moves(&aligner, &camera, &world, at, move_runs);
            println!(
                "{:<16} {median:>6.3}  {iterations:.1} iterations, {worst:.2} px off the truth, {failed} failed",
                format!("{kind}_{name}")
            );
        }
    }
    println!("a still view (a hover: the same frame tracked again and again), median (best) of {runs} frames, ms; iterations a frame:");
    for kind in [WorldKind::Ideal, WorldKind::Occlusion] {
        let world = World::new(kind);
        for (name, at) in [
            ("start", Vector3::new(-1.0, -2.5, 1.5)),
            ("goal", Vector3::new(0.0, -0.8, 1.0)),
        ] {
            let pose = camera_pose(at, FRAC_PI_2);
            let mut frame = RgbImage::new(camera.width, camera.height);
            render(&world, &camera, &pose, 2.0, &mut frame).unwrap_or_else(|e| panic!("{e}"));
            let g = gray(&frame);
            let pyramid = GrayPyramid::new(view(&g), 4);
            let Ok(mut last) = aligner.align(&pyramid, &truth_at(&world, &camera, &pose)) else {
                println!("{kind}_{name}: the frame does not align; skipped");
                continue;
            };
            let (mut times, mut iterations) = (Vec::new(), Vec::new());
            for _ in 0..runs {
                let t = Instant::now();
                let tracked = aligner.track(black_box(&pyramid), &last);
                times.push(t.elapsed().as_secs_f64() * 1e3);
                match tracked {
                    Ok(a) => {
                        iterations.push(a.iterations);
                        last = a;
                    }
                    Err(e) => {
                        println!("{kind}_{name}: tracking fails: {e}");
                        break;
                    }
                }
            }
            times.sort_by(f64::total_cmp);
            iterations.sort_unstable();
            println!(
                "{:<16} {:>6.3} ({:.3})  {} iterations (median; {}-{})",
                format!("{kind}_{name}"),
                times[times.len() / 2],
                times[0],
                iterations.get(iterations.len() / 2).copied().unwrap_or(0),
                iterations.first().copied().unwrap_or(0),
                iterations.last().copied().unwrap_or(0)
            );
        }
    }
}
