//! The servo's perception on frames its renderer did not make and whose
//! photographs training never saw: a small fixed set of the second scene
//! generator (`deep_ibvs eval-scenes`), photographs from Debian's
//! mate-backgrounds and ukui-wallpapers (scripts/setup.sh installs them),
//! pinned to the figures the README reports for the full set.

use deep_ibvs::cli::scenes::{evaluate, servo_for, EvalScenesArgs};
use deep_ibvs::dataset::scenes::{PhotoLibrary, PhotoSplit, Scene, SceneCategory};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::cnn::{CnnConfig, CnnDetector};
use deep_ibvs::perception::preprocess::RawImage;
use deep_ibvs::perception::CornerSource;

fn args(per_category: usize, absent: usize) -> EvalScenesArgs {
    EvalScenesArgs {
        per_category,
        absent_per_category: absent,
        seed: 7000,
        photos: Some(10),
        split: PhotoSplit::Evaluation,
        model: None,
        no_align: false,
        no_verify: false,
        draw: None,
        json: false,
        reasons: false,
        calibrate: false,
    }
}

fn photos() -> PhotoLibrary {
    PhotoLibrary::load(PhotoSplit::Evaluation, Some(10))
        .expect("the evaluation photographs: run scripts/setup.sh (mate-backgrounds, ukui-wallpapers)")
}

/// Frames of the second scene generator from `photos`, with the shipped
/// print and the paper's camera: `(category, seed, index)`.
fn scenes(photos: &PhotoLibrary) -> impl Fn(SceneCategory, u64, u64) -> Scene + '_ {
    let print = deep_ibvs::cli::detect::load_rgb(&deep_ibvs::perception::verify::default_template_path()).unwrap();
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
    move |category, seed, index| {
        deep_ibvs::dataset::scenes::scene(photos, &print, &camera, category, seed, index).unwrap()
    }
}

#[test]
fn the_fixed_independent_set_meets_its_pinned_figures() {
    let args = args(6, 14);
    let photos = photos();
    let mut servo = servo_for(&args).unwrap();
    let (rows, absent) = evaluate(&args, &photos, &mut servo).unwrap();
    // Never a frame without the print flown on (126 frames: uniform,
    // noise, gradients, photographs, walls, posters, the look-alike).
    let all_absent = absent.last().unwrap();
    assert_eq!(all_absent.frames, 9 * 14);
    assert_eq!(all_absent.accepted, 0, "false accepts: {absent:?}");
    // Never a frame flown on with corners more than 20 px off.
    for r in &rows {
        assert_eq!(r.wrong_accepts, 0, "{r:?}");
    }
    let row = |name: &str| rows.iter().find(|r| r.category == name).unwrap();
    // Aligned on the whole print: a fraction of a pixel where it is seen.
    assert!(row("plain_wall").median_accepted_px <= 0.7, "{:?}", row("plain_wall"));
    assert!(row("all").median_accepted_px <= 0.7, "{:?}", row("all"));
    for name in ["plain_wall", "photo_wall", "occluded"] {
        assert!(row(name).accepted >= 5, "{:?}", row(name));
    }
    assert!(
        row("all").accepted as f64 >= 0.7 * row("all").frames as f64,
        "{:?}",
        row("all")
    );
}

#[test]
fn the_cnn_reports_aligned_corners_on_a_scene_and_the_reason_when_it_cannot() {
    let photos = photos();
    let scene = scenes(&photos);
    let mut cnn = CnnDetector::load(CnnConfig::default()).unwrap();
    let mut aligned = 0;
    for i in 0..4 {
        let s = scene(SceneCategory::PlainWall, 11, i);
        let det = cnn.detect_still(&RawImage::rgb8(640, 480, &s.image.data)).unwrap();
        if let CornerSource::Aligned { score, .. } = det.source {
            aligned += 1;
            assert!(score > 0.8, "{score}");
            let e = (0..4)
                .map(|k| (det.corners[k] - s.corners[k]).norm())
                .fold(0.0, f64::max);
            assert!(e < 1.0, "scene {i}: corner {e:.2} px off");
        }
    }
    assert!(aligned >= 3, "{aligned} of 4 plain-wall scenes aligned");
    // A uniform grey frame: the network still answers, the alignment says
    // why it cannot confirm it.
    let grey = RgbImage {
        width: 640,
        height: 480,
        data: vec![128; 640 * 480 * 3],
    };
    if let Ok(det) = cnn.detect_still(&RawImage::rgb8(640, 480, &grey.data)) {
        assert!(
            matches!(det.source, CornerSource::EdgesAfterAlignFailed(_)),
            "{}",
            det.source
        );
    }
}

#[test]
fn the_second_look_finds_prints_the_first_look_missed_and_only_where_they_are() {
    let photos = photos();
    let scene = scenes(&photos);
    let mut once = CnnDetector::load(CnnConfig {
        second_look: false,
        track: false,
        ..CnnConfig::default()
    })
    .unwrap();
    let mut twice = CnnDetector::load(CnnConfig::default()).unwrap();
    let (mut missed, mut found) = (0, 0);
    for category in [SceneCategory::Clutter, SceneCategory::Dark, SceneCategory::Bright] {
        for i in 0..30 {
            let s = scene(category, 7000, i);
            let raw = RawImage::rgb8(640, 480, &s.image.data);
            let first = once.detect_still(&raw);
            if matches!(&first, Ok(d) if matches!(d.source, CornerSource::Aligned { .. })) {
                continue;
            }
            missed += 1;
            if let Ok(d) = twice.detect_still(&raw) {
                if let CornerSource::Aligned { .. } = d.source {
                    let e = (0..4).map(|k| (d.corners[k] - s.corners[k]).norm()).fold(0.0, f64::max);
                    assert!(e < 3.0, "{category} {i}: the second look aligned {e:.1} px off");
                    found += 1;
                }
            }
        }
    }
    assert!(
        missed > 0,
        "the first look missed nothing: the set no longer tests the second look"
    );
    assert!(
        found > 0,
        "the second look found none of the {missed} prints the first look missed"
    );
}

/// Small prints (40-90 px wide) that neither the network's look at the
/// whole frame nor its four quadrants place well enough for the
/// alignment: a hotspot beside one, a yellow print on a yellow petal, an
/// occluder on a corner (the pinned set's photographs; the zoom on the
/// first look's print), and a dark room whose first look is far off but
/// whose top-left quadrant finds the print 20 px off (all the evaluation
/// photographs; the zoom on a quadrant's print), and a print on a
/// wallpaper of green rings whose first look overshot a corner by 55 px,
/// so that its zoom was too wide to place it (the zoom again at half its
/// size, `tight_zoom`). Close up (`CnnConfig::zoom`) each aligns where it
/// is; without, none does.
#[test]
fn small_prints_the_whole_frames_look_misses_are_aligned_close_up() {
    let pinned = photos();
    let all = PhotoLibrary::load(PhotoSplit::Evaluation, None).unwrap();
    let config = CnnConfig {
        track: false,
        ..CnnConfig::default()
    };
    let mut far = CnnDetector::load(CnnConfig {
        zoom: false,
        ..config.clone()
    })
    .unwrap();
    let mut close = CnnDetector::load(config).unwrap();
    for (photos, category, i) in [
        (&pinned, SceneCategory::Bright, 4),
        (&pinned, SceneCategory::Clutter, 3),
        (&pinned, SceneCategory::Occluded, 16),
        (&all, SceneCategory::Dark, 31),
        (&all, SceneCategory::Clutter, 24),
    ] {
        let s = scenes(photos)(category, 7000, i);
        let raw = RawImage::rgb8(640, 480, &s.image.data);
        let worst = |d: &deep_ibvs::perception::Detection| {
            (0..4).map(|k| (d.corners[k] - s.corners[k]).norm()).fold(0.0, f64::max)
        };
        let aligned_within = |got: &Result<deep_ibvs::perception::Detection, _>, px: f64| matches!(got, Ok(d) if matches!(d.source, CornerSource::Aligned { .. }) && worst(d) < px);
        let width = (0..4).map(|k| s.corners[k].x).fold(f64::NEG_INFINITY, f64::max)
            - (0..4).map(|k| s.corners[k].x).fold(f64::INFINITY, f64::min);
        assert!(
            width < 100.0,
            "{category} {i}: the print is {width:.0} px wide, not small"
        );
        let from_far = far.detect_still(&raw);
        assert!(
            !aligned_within(&from_far, 3.0),
            "{category} {i}: aligned without the zoom ({from_far:?}): the scene no longer tests it"
        );
        let from_close = close.detect_still(&raw);
        assert!(
            aligned_within(&from_close, 2.0),
            "{category} {i}: {from_close:?} (truth {:?})",
            s.corners
        );
    }
}

/// Prints whose first alignment lands a few pixels off and passes the
/// aligner, which the servo's verification then refuses (the print's
/// content sits off the corners): seed 7100's occluded frame 22 (an
/// occluder on a corner) and dark frame 9 (a dark room). Without the
/// search after a refusal (`ServoConfig::refusal_search`) both are lost,
/// frame after frame on a still view; with it both are verified where
/// they are. The dark one's search also aligns a poor fit with a corner
/// 36 px off (ZNCC 0.59) that passes the servo's checks: the bar on a
/// search's answer after a refusal (0.7) keeps it out, and the print is
/// found at 0.75.
#[test]
fn a_print_the_servo_refused_is_searched_for_again_away_from_the_refused_corners() {
    use deep_ibvs::perception::Frame;
    let all = PhotoLibrary::load(PhotoSplit::Evaluation, None).unwrap();
    let scene = scenes(&all);
    let mut config = deep_ibvs::servo::ServoConfig::paper();
    config.track = None;
    let mut searching = deep_ibvs::servo::ServoCore::new(config.clone()).unwrap();
    let mut without = deep_ibvs::servo::ServoCore::new(deep_ibvs::servo::ServoConfig {
        refusal_search: false,
        ..config
    })
    .unwrap();
    for (category, i) in [(SceneCategory::Occluded, 22), (SceneCategory::Dark, 9)] {
        let s = scene(category, 7100, i);
        let frame = Frame::rgb(0.0, &s.image);
        let refused = without.perceive(&frame);
        assert!(
            matches!(&refused, Err(e) if e.to_string().contains("corners misplaced")),
            "{category} {i}: {refused:?}: the scene no longer tests a refusal"
        );
        let worst = |d: &deep_ibvs::perception::Detection| {
            (0..4).map(|k| (d.corners[k] - s.corners[k]).norm()).fold(0.0, f64::max)
        };
        let found = searching.perceive(&frame);
        assert!(
            matches!(&found, Ok(d) if worst(d) < 1.0),
            "{category} {i}: {found:?} (truth {:?})",
            s.corners
        );
    }
}

/// The search after a refusal runs once per view: when its answer is
/// refused too (the servo's call here), the first look's print is
/// answered as it is on the next frames, without another search, until
/// the view changes; a detector that starts over forgets the refusal.
#[test]
fn the_search_after_a_refusal_runs_once_per_view() {
    use deep_ibvs::perception::DetectError;
    let all = PhotoLibrary::load(PhotoSplit::Evaluation, None).unwrap();
    let s = scenes(&all)(SceneCategory::Occluded, 7100, 22);
    let raw = RawImage::rgb8(640, 480, &s.image.data);
    let mut cnn = CnnDetector::load(CnnConfig {
        track: false,
        ..CnnConfig::default()
    })
    .unwrap();
    let first = cnn.detect_raw(&raw).unwrap();
    assert!(matches!(first.source, CornerSource::Aligned { .. }), "{}", first.source);
    assert!(cnn.refused(&first), "a refused aligned print is searched for again");
    // The next frames of the still view run the search to its answer.
    let mut frames = 0;
    let answer = loop {
        frames += 1;
        match cnn.detect_raw(&raw) {
            Err(DetectError::Searching(_)) if frames < 30 => continue,
            other => break other.unwrap(),
        }
    };
    assert!(
        (0..4).any(|k| (answer.corners[k] - first.corners[k]).norm() > 4.0),
        "the search answered with the refused print"
    );
    // Refused too: no second search on this view.
    assert!(!cnn.refused(&answer));
    let again = cnn.detect_raw(&raw).unwrap();
    assert_eq!(again.corners, first.corners, "the first look's print, as it is");
    assert!(!cnn.refused(&again));
    // Started over (a view unrelated to the last), the refusal is forgotten.
    cnn.start_over();
    let fresh = cnn.detect_raw(&raw).unwrap();
    assert_eq!(fresh.corners, first.corners);
    assert!(cnn.refused(&fresh));
    // So is a refusal seconds old (a dead topic), as a search is: the
    // first look's print is answered as it is, no search.
    use deep_ibvs::perception::{CornerDetector, Frame};
    let at = |stamp: f64| Frame {
        stamp,
        image: Some(raw),
        ground_truth: None,
    };
    cnn.start_over();
    let first = CornerDetector::detect(&mut cnn, &at(10.0)).unwrap();
    assert!(cnn.refused(&first));
    let late = CornerDetector::detect(&mut cnn, &at(12.0)).unwrap();
    assert_eq!(late.corners, first.corners);
    // And on a frame 33 ms later it searches (the refused print is not
    // answered as it is).
    assert!(cnn.refused(&late));
    let next = CornerDetector::detect(&mut cnn, &at(12.033));
    assert!(!matches!(&next, Ok(d) if d.corners == late.corners), "{next:?}");
}

/// Poster wall 213 without the print at seed 8000 (`eval-scenes --seed
/// 8000 --per-category 0 --absent-per-category 240`, every photograph):
/// from the network's corners the light's refit fits the poster's flat
/// face and the fit diverges. Undoing that refit on a fresh fit too
/// (`LIGHT_REFIT_MAX_GROWTH`, which only a tracked print gets) let it
/// settle on part of a poster, 35 px across and sheared, at 0.75, and the
/// servo flew on it: the lone false accept of 2,160.
#[test]
fn a_print_aligned_onto_part_of_a_poster_is_never_flown_on() {
    use deep_ibvs::dataset::scenes::{absent_scene, AbsentCategory};
    use deep_ibvs::perception::Frame;
    let photos = PhotoLibrary::load(PhotoSplit::Evaluation, None)
        .expect("the evaluation photographs: run scripts/setup.sh (mate-backgrounds, ukui-wallpapers)");
    let lookalike = deep_ibvs::plant::texgen::generate_lookalike_texture();
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
    let img = absent_scene(&photos, &lookalike, &camera, AbsentCategory::PosterWall, 8000, 213).unwrap();
    let mut servo = servo_for(&args(0, 0)).unwrap();
    let got = servo.perceive(&Frame::rgb(0.0, &img));
    assert!(got.is_err(), "flown on without the print: {:?}", got.map(|d| d.source));
}
