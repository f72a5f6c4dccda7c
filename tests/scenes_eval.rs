//! The servo's perception on frames its renderer did not make and whose
//! photographs training never saw: a small fixed set of the second scene
//! generator (`deep_ibvs eval-scenes`), photographs from Debian's
//! mate-backgrounds and ukui-wallpapers (scripts/setup.sh installs them),
//! pinned to the figures the README reports for the full set.

use deep_ibvs::cli::scenes::{evaluate, servo_for, EvalScenesArgs};
use deep_ibvs::dataset::scenes::{PhotoLibrary, PhotoSplit};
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
    let print = deep_ibvs::cli::detect::load_rgb(&deep_ibvs::perception::verify::default_template_path()).unwrap();
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
    let mut cnn = CnnDetector::load(CnnConfig::default()).unwrap();
    let mut aligned = 0;
    for i in 0..4 {
        let s = deep_ibvs::dataset::scenes::scene(
            &photos,
            &print,
            &camera,
            deep_ibvs::dataset::scenes::SceneCategory::PlainWall,
            11,
            i,
        )
        .unwrap();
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
    let print = deep_ibvs::cli::detect::load_rgb(&deep_ibvs::perception::verify::default_template_path()).unwrap();
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
    let mut once = CnnDetector::load(CnnConfig {
        second_look: false,
        track: false,
        ..CnnConfig::default()
    })
    .unwrap();
    let mut twice = CnnDetector::load(CnnConfig::default()).unwrap();
    let (mut missed, mut found) = (0, 0);
    for category in [
        deep_ibvs::dataset::scenes::SceneCategory::Clutter,
        deep_ibvs::dataset::scenes::SceneCategory::Dark,
        deep_ibvs::dataset::scenes::SceneCategory::Bright,
    ] {
        for i in 0..30 {
            let s = deep_ibvs::dataset::scenes::scene(&photos, &print, &camera, category, 7000, i).unwrap();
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
/// photographs; the zoom on a quadrant's print). Close up
/// (`CnnConfig::zoom`) each aligns where it is; without, none does.
#[test]
fn small_prints_the_whole_frames_look_misses_are_aligned_close_up() {
    use deep_ibvs::dataset::scenes::SceneCategory;
    let pinned = photos();
    let all = PhotoLibrary::load(PhotoSplit::Evaluation, None).unwrap();
    let print = deep_ibvs::cli::detect::load_rgb(&deep_ibvs::perception::verify::default_template_path()).unwrap();
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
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
    ] {
        let s = deep_ibvs::dataset::scenes::scene(photos, &print, &camera, category, 7000, i).unwrap();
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
