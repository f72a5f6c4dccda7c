//! The perception pipeline through OpenCV and ONNX Runtime: the shipped
//! model on rendered frames, the classical detector, and every bad input
//! (missing, corrupt or wrong models, unsupported encodings, truncated
//! frames) answered with a clear error instead of a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

use deep_ibvs::ibvs::camera::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::cnn::{default_model_path, CnnConfig, CnnDetector, CnnError};
use deep_ibvs::perception::preprocess::{Encoding, PreprocessError, RawImage};
use deep_ibvs::perception::{CornerDetector, CornerSource, DetectError, Frame};
use deep_ibvs::plant::render::render;
use deep_ibvs::plant::world::{World, WorldKind};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn load(model: PathBuf) -> Result<CnnDetector, CnnError> {
    CnnDetector::load(CnnConfig {
        model,
        ..CnnConfig::default()
    })
}

fn goal_view(world: WorldKind) -> (RgbImage, [nalgebra::Point2<f64>; 4]) {
    view_from(0.0, world)
}

/// The view from the goal moved `dx` m along the wall.
fn view_from(dx: f64, world: WorldKind) -> (RgbImage, [nalgebra::Point2<f64>; 4]) {
    let cam = PinholeCamera::paper();
    let body = Isometry3::from_parts(
        Translation3::new(dx, -0.8, 1.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
    );
    let w_t_c = body * CameraMount::default().body_from_camera();
    let w = World::new(world);
    let mut img = RgbImage::new(640, 480);
    render(&w, &cam, &w_t_c, 0.0, &mut img).unwrap();
    let corners = w.target_corners_in_camera(&w_t_c).map(|p| cam.project(&p).unwrap());
    (img, corners)
}

#[test]
fn a_missing_model_is_a_clear_error() {
    let err = load(PathBuf::from("/nonexistent/corners.onnx")).err().unwrap();
    assert_eq!(err, CnnError::MissingModel(PathBuf::from("/nonexistent/corners.onnx")));
    assert!(err.to_string().contains("not found"));
}

#[test]
fn a_corrupt_model_is_a_clear_error() {
    let path = std::env::temp_dir().join(format!("deep_ibvs_corrupt_{}.onnx", std::process::id()));
    std::fs::write(&path, b"this is not an onnx model, just bytes").unwrap();
    let err = load(path.clone()).err().unwrap();
    assert!(matches!(err, CnnError::BadModel { .. }), "{err}");
    // A truncated copy of a real model too.
    let real = std::fs::read(fixture("constant_output.onnx")).unwrap();
    std::fs::write(&path, &real[..real.len() / 2]).unwrap();
    assert!(matches!(load(path.clone()), Err(CnnError::BadModel { .. })));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_model_with_the_wrong_interface_is_rejected() {
    let err = load(fixture("wrong_input_shape.onnx")).err().unwrap();
    assert!(matches!(err, CnnError::WrongInterface { .. }), "{err}");
    assert!(err.to_string().contains("[1, 3, H, W]"));
    let err = load(fixture("no_corners_output.onnx")).err().unwrap();
    assert!(err.to_string().contains("corners"), "{err}");
    // Its metadata's std is 0: every input would normalise to infinity.
    let err = load(fixture("zero_std.onnx")).err().unwrap();
    assert!(matches!(err, CnnError::WrongInterface { .. }), "{err}");
    assert!(err.to_string().contains("std > 0"), "{err}");
}

#[test]
fn a_model_that_fails_when_it_runs_is_rejected_at_load_not_at_the_first_frame() {
    // Its interface reads right; its `corners` come out [1, 4, 3].
    let err = load(fixture("fails_at_run.onnx")).err().unwrap();
    assert!(matches!(err, CnnError::BadModel { .. }), "{err}");
    assert!(err.to_string().contains("could not be run"), "{err}");
    // The detector's own check of the output's length rejected it.
    assert!(err.to_string().contains("12 values, expected 8"), "{err}");
}

#[test]
fn a_degenerate_model_output_is_implausible_not_a_panic() {
    // Every corner at the image centre.
    let mut d = load(fixture("constant_output.onnx")).unwrap();
    let (img, _) = goal_view(WorldKind::Ideal);
    let raw = RawImage::rgb8(img.width, img.height, &img.data);
    let det = d.infer(&raw).unwrap();
    assert!(det.corners.iter().all(|c| c == &det.corners[0]));
    assert!(matches!(
        d.detect_still(&raw),
        Err(DetectError::Implausible(_)) | Err(DetectError::TargetLost(_))
    ));
}

#[test]
fn bad_frames_are_errors_and_the_detector_keeps_working() {
    let mut d = load(fixture("constant_output.onnx")).unwrap();
    let data = vec![7u8; 1000];
    let truncated = RawImage {
        width: 640,
        height: 480,
        step: 1920,
        encoding: Encoding::Rgb8,
        data: &data,
    };
    let err = d.detect_raw(&truncated).err().unwrap();
    assert!(
        matches!(err, DetectError::BadImage(ref m) if m.contains("step x height")),
        "{err}"
    );
    let zero = RawImage {
        width: 0,
        height: 0,
        step: 0,
        encoding: Encoding::Rgb8,
        data: &data,
    };
    assert!(matches!(d.detect_raw(&zero), Err(DetectError::BadImage(_))));
    assert!(matches!(
        Encoding::parse("yuv422"),
        Err(PreprocessError::UnsupportedEncoding(_))
    ));
    // ... and the next good frame still goes through.
    let (img, _) = goal_view(WorldKind::Ideal);
    assert!(d.infer(&RawImage::rgb8(img.width, img.height, &img.data)).is_ok());
    assert_eq!(
        d.detect(&Frame {
            stamp: 0.0,
            image: None,
            ground_truth: None
        }),
        Err(DetectError::NoImage)
    );
}

/// The goal view of every world but `illumination`, where the specular
/// hotspot sits on the target's top-right corner at the goal and the model
/// misplaces that corner by ~20 px (README, known limitations).
#[test]
fn the_shipped_model_finds_the_target_at_the_goal() {
    let mut d = load(default_model_path()).unwrap();
    assert_eq!(d.input_spec().width, 160);
    for world in WorldKind::ALL.into_iter().filter(|w| *w != WorldKind::Illumination) {
        let (img, truth) = goal_view(world);
        // Each world's view on its own (one detector would otherwise track
        // the last world's print, at the same place), searched to its end.
        let det = deep_ibvs::perception::detect_still(&mut d, &Frame::rgb(0.0, &img))
            .unwrap_or_else(|e| panic!("{world}: {e}"));
        assert!(!d.times.tracked, "{world}: found afresh, not tracked");
        for (c, t) in det.corners.iter().zip(truth.iter()) {
            assert!((c - t).norm() < 5.0, "{world}: corner {c:?} vs truth {t:?}");
        }
    }
}

#[test]
fn the_classical_detector_finds_the_target_in_the_ideal_world() {
    let mut d = deep_ibvs::perception::classical::ClassicalDetector::default();
    let (img, truth) = goal_view(WorldKind::Ideal);
    let det = d.detect(&Frame::rgb(0.0, &img)).unwrap();
    for (c, t) in det.corners.iter().zip(truth.iter()) {
        assert!((c - t).norm() < 6.0, "corner {c:?} vs truth {t:?}");
    }
}

#[test]
fn detect_command_prints_one_json_line_per_image() {
    let dir = std::env::temp_dir().join(format!("deep_ibvs_detect_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (img, _) = goal_view(WorldKind::Clutter);
    let good = dir.join("goal.png");
    img.save_png(&good).unwrap();
    let bad = dir.join("broken.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
        .arg("detect")
        .arg(&good)
        .arg(&bad)
        .arg("--draw")
        .arg(dir.join("draw"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0]["ok"], true);
    assert_eq!(lines[0]["corners"].as_array().unwrap().len(), 4);
    assert_eq!(lines[0]["confidence"].as_array().unwrap().len(), 4);
    assert_eq!(lines[1]["ok"], false);
    assert!(lines[1]["error"].as_str().unwrap().contains("cannot read"));
    assert!(dir.join("draw/goal.png").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn annotate_labels_photos_of_the_target_on_a_plain_wall() {
    let dir = std::env::temp_dir().join(format!("deep_ibvs_annotate_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (img, truth) = goal_view(WorldKind::Ideal);
    img.save_png(&dir.join("photo1.png")).unwrap();
    std::fs::write(dir.join("broken.jpg"), b"no").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
        .arg("annotate")
        .arg(&dir)
        .arg("--review")
        .arg(dir.join("review"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let labels = deep_ibvs::dataset::read_labels(&dir).unwrap();
    assert_eq!(labels.len(), 1);
    for (c, t) in labels[0].corners.iter().zip(truth.iter()) {
        assert!((c[0] - t.x).abs() < 5.0 && (c[1] - t.y).abs() < 5.0, "{c:?} vs {t:?}");
    }
    assert!(dir.join("review/photo1.png").exists());
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 of 2 photos labelled"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[cfg(not(feature = "cuda"))]
#[test]
fn cuda_without_the_feature_is_a_clear_error_not_a_silent_cpu_fallback() {
    let err = CnnDetector::load(CnnConfig {
        cuda: true,
        ..CnnConfig::default()
    })
    .err()
    .expect("loading with cuda must fail without the feature");
    assert!(err.to_string().contains("`cuda` feature"), "{err}");
}

#[test]
fn a_flight_is_tracked_without_the_network_and_a_lost_print_brings_it_back() {
    let mut det = load(default_model_path()).unwrap();
    let error = |a: &[nalgebra::Point2<f64>; 4], b: &[nalgebra::Point2<f64>; 4]| {
        (0..4).map(|i| (a[i] - b[i]).norm()).fold(0.0, f64::max)
    };
    // 1 cm per frame along the wall: the print moves about 6 px a frame.
    for k in 0..6 {
        let (img, truth) = view_from(-0.03 + 0.01 * k as f64, WorldKind::Ideal);
        let d = det.detect(&Frame::rgb(k as f64, &img)).unwrap();
        assert!(
            error(&d.corners, &truth) < 0.5,
            "frame {k}: {:?} vs {truth:?}",
            d.corners
        );
        if k == 0 {
            assert!(
                !det.times.tracked && det.times.infer_ms > 0.0,
                "the first frame runs the network"
            );
        } else {
            assert!(det.times.tracked, "frame {k} is tracked");
            assert_eq!(det.times.infer_ms, 0.0, "frame {k} runs no inference");
        }
    }
    // The print gone: tracking fails and the network looks; the next
    // frame has nothing to track from.
    let blank = RgbImage {
        width: 640,
        height: 480,
        data: vec![128; 640 * 480 * 3],
    };
    let _ = det.detect(&Frame::rgb(6.0, &blank));
    assert!(!det.times.tracked && det.times.infer_ms > 0.0);
    let (img, truth) = goal_view(WorldKind::Ideal);
    let d = det.detect(&Frame::rgb(7.0, &img)).unwrap();
    assert!(!det.times.tracked && error(&d.corners, &truth) < 0.5);
    assert!(det.detect(&Frame::rgb(8.0, &img)).is_ok() && det.times.tracked);
    // `forget` drops the track; with tracking off there is none.
    det.forget();
    det.detect(&Frame::rgb(9.0, &img)).unwrap();
    assert!(!det.times.tracked);
    let mut untracked = CnnDetector::load(CnnConfig {
        track: false,
        ..CnnConfig::default()
    })
    .unwrap();
    for k in 0..2 {
        untracked.detect(&Frame::rgb(k as f64, &img)).unwrap();
        assert!(!untracked.times.tracked && untracked.times.infer_ms > 0.0);
    }
}

/// Renders of `bench-perception` (seed 424242) whose first look does not
/// align the print, and where the search ends: a quadrilateral the
/// checks refuse (10, 214), a rebuilt start on the search's second frame
/// (31, 172, 287), a window (181), the edges (11, 60, 104, 183).
const SEARCHED_VIEWS: [u64; 10] = [10, 11, 31, 60, 104, 172, 181, 183, 214, 287];

/// The shipped pipeline without tracking (independent views), with
/// `frame_steps` of the search a frame (`u32::MAX`: all in one frame).
fn untracked(frame_steps: u32) -> CnnDetector {
    CnnDetector::load(CnnConfig {
        track: false,
        frame_steps,
        ..CnnConfig::default()
    })
    .unwrap()
}

fn bench_view(i: u64) -> RgbImage {
    deep_ibvs::dataset::generate_sample(&deep_ibvs::dataset::DatasetConfig::default(), 424242, i)
        .unwrap()
        .image
}

#[test]
fn a_search_spread_over_frames_of_a_still_view_ends_as_it_would_in_one_frame() {
    let mut spread = untracked(CnnConfig::default().frame_steps);
    let mut once = untracked(u32::MAX);
    let (mut spread_views, mut longest, mut aligned_later, mut continued_alignments) = (0, 0, 0, 0);
    for i in SEARCHED_VIEWS {
        let img = bench_view(i);
        let raw = RawImage::rgb8(img.width, img.height, &img.data);
        once.start_over();
        let expected = once.detect_raw(&raw);
        assert!(!once.searching(), "view {i}: unbounded, the search ends on its frame");
        spread.start_over();
        let mut frames = 1;
        let mut got = spread.detect_raw(&raw);
        while let Err(DetectError::Searching(reason)) = &got {
            assert!(spread.searching(), "view {i}: {reason}");
            assert!(
                reason.contains(&format!("on frame {} of the search", frames + 1)),
                "view {i}: {reason}"
            );
            frames += 1;
            assert!(frames <= deep_ibvs::perception::MAX_STILL_FRAMES, "view {i}: no end");
            got = spread.detect_raw(&raw);
            // A frame that goes on with the search from the same view
            // runs one step of it, not the first look's alignment again
            // (which fails as it did: the view is the same).
            assert!(
                spread.times.alignments <= 1,
                "view {i}, frame {frames}: {} alignments",
                spread.times.alignments
            );
            continued_alignments += spread.times.alignments;
        }
        assert!(!spread.searching());
        assert_eq!(got, expected, "view {i}, after {frames} frames");
        aligned_later +=
            usize::from(frames > 1 && matches!(&got, Ok(d) if matches!(d.source, CornerSource::Aligned { .. })));
        spread_views += usize::from(frames > 1);
        longest = longest.max(frames);
    }
    assert!(
        spread_views >= 5,
        "{spread_views} of the views needed more than one frame"
    );
    assert!(longest >= 4, "the longest search took {longest} frames");
    assert!(
        aligned_later >= 3,
        "{aligned_later} searches aligned the print after their first frame"
    );
    assert!(
        continued_alignments >= 10,
        "{continued_alignments} alignments on the searches' later frames"
    );
}

#[test]
fn a_search_on_a_view_that_keeps_changing_still_runs_a_step_every_frame() {
    // The drone drifts 8 px a frame while the first look fails: every
    // frame's network's corners are elsewhere, so every frame starts a new
    // search; each one after a searching frame still runs a step of it
    // (an alignment more than the first look's), where a search's very
    // first frame runs the first look alone.
    let mut d = untracked(CnnConfig::default().frame_steps);
    let mut checked = 0;
    for i in SEARCHED_VIEWS {
        let img = bench_view(i);
        let shifted = |dx: u32| {
            let mut moved = img.clone();
            for y in 0..img.height {
                for x in 0..img.width {
                    moved.put(x, y, img.get(x.saturating_sub(dx), y).unwrap());
                }
            }
            moved
        };
        d.start_over();
        let first = d.detect_raw(&RawImage::rgb8(img.width, img.height, &img.data));
        let fresh_search = |r: &Result<_, DetectError>| matches!(r, Err(DetectError::Searching(reason)) if reason.contains("on frame 2 of the search"));
        if !fresh_search(&first) {
            continue;
        }
        let first_alignments = d.times.alignments;
        assert!(
            first_alignments <= 1,
            "view {i}: the first frame ran {first_alignments} alignments"
        );
        for (k, dx) in [8u32, 16, 24].into_iter().enumerate() {
            let moved = shifted(dx);
            let r = d.detect_raw(&RawImage::rgb8(moved.width, moved.height, &moved.data));
            if !d.searching() {
                break;
            }
            // A new search (the view moved) whose first look aligned
            // from the network's corners and failed: one step after it.
            if fresh_search(&r) && d.times.alignments >= 1 {
                assert!(
                    d.times.alignments >= 2,
                    "view {i}, frame {}: {} alignments, no step of the new search ran",
                    k + 2,
                    d.times.alignments
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 2, "{checked} frames of a changing view checked");
}

#[test]
fn an_unfinished_search_is_dropped_for_a_late_frame_another_size_or_a_new_view() {
    let mut d = untracked(CnnConfig::default().frame_steps);
    let img = bench_view(60);
    let searching_on = |r: &Result<_, DetectError>, frame: usize| match r {
        Err(DetectError::Searching(reason)) => reason.contains(&format!("on frame {frame} of the search")),
        _ => false,
    };
    let first = d.detect(&Frame::rgb(10.0, &img));
    assert!(searching_on(&first, 2), "{first:?}");
    let next = d.detect(&Frame::rgb(10.033, &img));
    assert!(searching_on(&next, 3), "{next:?}");
    // At a few frames a second the search goes on: the age counts from
    // its last frame.
    let slow = d.detect(&Frame::rgb(10.5, &img));
    assert!(searching_on(&slow, 4), "{slow:?}");
    // A second and more later (a dead topic): the view it searched is gone.
    let late = d.detect(&Frame::rgb(12.0, &img));
    assert!(searching_on(&late, 2), "{late:?}");
    // A stamp that went back (a bag played again) starts afresh too.
    let back = d.detect(&Frame::rgb(11.0, &img));
    assert!(searching_on(&back, 2), "{back:?}");
    // A frame of another size is another camera.
    let mut small = RgbImage::new(320, 240);
    for y in 0..240 {
        for x in 0..320 {
            small.put(x, y, img.get(x * 2, y * 2).unwrap());
        }
    }
    let other = d.detect(&Frame::rgb(11.033, &small));
    assert!(!searching_on(&other, 3), "{other:?}");
    d.detect(&Frame::rgb(11.066, &img)).ok();
    d.start_over();
    assert!(!d.searching());
    // Every frame looks first: the print plainly in view ends a search at
    // once.
    assert!(searching_on(&d.detect(&Frame::rgb(20.0, &img)), 2));
    let (goal, truth) = goal_view(WorldKind::Ideal);
    let found = d.detect(&Frame::rgb(20.033, &goal)).unwrap();
    assert!((0..4).all(|k| (found.corners[k] - truth[k]).norm() < 0.5), "{found:?}");
    assert!(!d.searching());
}

#[test]
fn an_alignment_the_search_found_frames_ago_is_measured_again_on_the_frame_it_answers() {
    let mut spread = untracked(CnnConfig::default().frame_steps);
    let mut once = untracked(u32::MAX);
    // The drone drifts on the search's last frame: the print moves a
    // pixel to the right.
    let shift = 1u32;
    let mut checked = 0;
    for i in [31u64, 172, 287] {
        let img = bench_view(i);
        let mut moved = img.clone();
        for y in 0..img.height {
            for x in 0..img.width {
                moved.put(x, y, img.get(x.saturating_sub(shift), y).unwrap());
            }
        }
        let still = RawImage::rgb8(img.width, img.height, &img.data);
        let last = RawImage::rgb8(moved.width, moved.height, &moved.data);
        // How many frames the search takes on the still view.
        spread.start_over();
        let mut frames = 1;
        while matches!(spread.detect_raw(&still), Err(DetectError::Searching(_))) {
            frames += 1;
        }
        let Ok(before) = once.detect_still(&still) else {
            continue;
        };
        let Ok(after) = once.detect_still(&last) else { continue };
        if frames < 2 || !matches!(before.source, CornerSource::Aligned { .. }) {
            continue;
        }
        spread.start_over();
        for _ in 1..frames {
            assert!(matches!(spread.detect_raw(&still), Err(DetectError::Searching(_))));
        }
        let Ok(got) = spread.detect_raw(&last) else {
            continue;
        };
        // Where the print is in the frame answered, as an alignment on it
        // from scratch puts it, not where it was a frame before.
        let off = |a: &deep_ibvs::perception::Detection| {
            (0..4)
                .map(|k| (got.corners[k] - a.corners[k]).norm())
                .fold(0.0, f64::max)
        };
        assert!(
            off(&after) < 0.3 && off(&before) > 0.7,
            "view {i}: {:.2} px from the print on the frame answered, {:.2} from where it was",
            off(&after),
            off(&before)
        );
        checked += 1;
    }
    assert!(
        checked >= 2,
        "{checked} views answered an alignment after their first frame"
    );
}

/// Held-out render `index` of `deep_ibvs dataset --seed SEED --worlds
/// WORLD`, and what the servo's perception (no tracker) makes of it: the
/// detection and its worst corner's distance from the truth, px.
fn perceived_held_out(
    world: WorldKind,
    seed: u64,
    index: u64,
) -> Result<(deep_ibvs::perception::Detection, f64), deep_ibvs::perception::DetectError> {
    use deep_ibvs::dataset::{generate_sample, DatasetConfig};
    use deep_ibvs::servo::{ServoConfig, ServoCore};
    let config = DatasetConfig {
        worlds: vec![world],
        ..DatasetConfig::default()
    };
    let sample = generate_sample(&config, seed, index).unwrap();
    let mut servo = ServoCore::new(ServoConfig {
        track: None,
        ..ServoConfig::paper()
    })
    .unwrap();
    let det = servo.perceive(&Frame::rgb(0.0, &sample.image))?;
    let worst = (0..4)
        .map(|i| (det.corners[i] - sample.corners[i]).norm())
        .fold(0.0, f64::max);
    Ok((det, worst))
}

/// Held-out renders (`deep_ibvs dataset --count 300 --seed S --worlds W`)
/// whose print the occluded score passed aligned onto a neighbouring
/// marker (markers, seed 913, frame 268: a corner 29 px off, 10 px on
/// average) or poster (clutter, seed 914, frame 280: 33 px, 14 on
/// average), which the servo flew on. Such a fit is not the image of the
/// target's rectangle (`OCCLUDED_RECTANGLE_PX`): never flown on now, and
/// the markers frame's print is found by the search after the refusal.
#[test]
fn a_print_aligned_under_an_occluder_onto_a_neighbour_is_never_flown_on() {
    for (world, seed, index, found_again) in [
        (WorldKind::Markers, 913, 268, true),
        (WorldKind::Clutter, 914, 280, false),
    ] {
        match perceived_held_out(world, seed, index) {
            Ok((det, worst)) => {
                assert!(
                    worst < 2.0,
                    "{world} {index}: flown on with a corner {worst:.1} px off ({})",
                    det.source
                );
            }
            Err(e) => assert!(!found_again, "{world} {index}: {e}"),
        }
    }
}

/// Held-out renders whose print sits under a box, its corners judged by
/// the displacement test at two strictnesses. Clutter (seed 914, frame
/// 254): a dark box with two shaded faces over the top-right corner of a
/// 150 px print, aligned within 0.15 px of the truth; with cells a third
/// seen, 4 of 21 read displaced (the box's rim in cells half under it)
/// and the servo refused it; it judges cells at least half seen
/// (`VerifyConfig::displacement_min_seen`). Occlusion (seed 911, frame
/// 141): the aligner's own screening of a fresh fit keeps judging cells a
/// third seen (`ALIGNER_DISPLACEMENT_MIN_SEEN`); at half, a fit with the
/// hidden corner 11.6 px off passed it, the servo refused that fit and
/// the search was over, where at a third the search went on and found the
/// print within 3 px.
#[test]
fn a_box_over_a_corner_is_judged_on_cells_half_seen_and_screened_on_cells_a_third_seen() {
    for (world, seed, index, within) in [
        (WorldKind::Clutter, 914, 254, 1.0),
        (WorldKind::Occlusion, 911, 141, 4.0),
    ] {
        let (det, worst) = perceived_held_out(world, seed, index).unwrap_or_else(|e| panic!("{world} {index}: {e}"));
        assert!(
            worst < within,
            "{world} {index}: a corner {worst:.2} px off ({})",
            det.source
        );
    }
}
