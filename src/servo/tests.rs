use super::*;
use crate::image::RgbImage;
use crate::perception::preprocess::{Encoding, RawImage};
use crate::perception::truth::TruthDetector;
use crate::perception::{CornerDetector, DetectError, Detection, GroundTruth};
use crate::plant::render::render;
use crate::plant::world::{World, WorldKind};

fn core(detector: DetectorKind) -> ServoCore {
    ServoCore::new(ServoConfig {
        detector,
        ..ServoConfig::paper()
    })
    .unwrap()
}

fn rendered(pose: Pose4) -> RgbImage {
    let camera = PinholeCamera::paper();
    let world = World::new(WorldKind::Ideal);
    let mut img = RgbImage::new(camera.width, camera.height);
    render(
        &world,
        &camera,
        &pose.camera_pose(&LawConfig::default().camera_mount),
        0.0,
        &mut img,
    )
    .unwrap();
    img
}

/// A 640x480 frame of fine pseudo-random texture without the print.
fn patterned_wall() -> RgbImage {
    RgbImage {
        width: 640,
        height: 480,
        data: (0..640usize * 480 * 3).map(|i| ((i * 7919) % 251) as u8).collect(),
    }
}

fn step_on(servo: &mut ServoCore, img: &RgbImage, stamp: f64) -> ServoStep {
    servo.step(&Frame::rgb(stamp, img), &Measured::default())
}

#[test]
fn the_start_view_gives_a_saturated_command_towards_the_goal() {
    let mut servo = core(DetectorKind::Cnn);
    let step = step_on(&mut servo, &rendered(Pose4::paper_start()), 1.0);
    assert_eq!(step.status, ServoStatus::Ok, "{}", step.status_text);
    // The start is behind, left of and above the goal (world x -1, y -2.5
    // vs -0.8, z 1.5 vs 1): in body FLU, forward, right, down.
    let [vx, vy, vz, _] = step.command;
    assert!(vx > 0.05 && vy < 0.0 && vz < 0.0, "{:?}", step.command);
    let horizontal = (vx * vx + vy * vy).sqrt();
    assert!(horizontal <= 0.5 + 1e-9);
    assert!(step.latency.total >= step.latency.infer && step.latency.infer > 0.0);
}

#[test]
fn the_goal_view_is_converged_and_nearly_still() {
    let mut servo = core(DetectorKind::Cnn);
    let step = step_on(&mut servo, &rendered(Pose4::paper_goal()), 1.0);
    assert_eq!(
        step.status,
        ServoStatus::Converged,
        "{} {}",
        step.status_text,
        step.error_norm
    );
    assert!(step.command.iter().all(|v| v.abs() < 0.01), "{:?}", step.command);
}

#[test]
fn the_desired_view_from_the_pose_is_the_configured_target_seen_from_it() {
    // The servo computes it from its own target geometry; the simulator's
    // world puts the same target in the same place.
    let servo = core(DetectorKind::Classical);
    let camera = PinholeCamera::paper();
    let mount = LawConfig::default().camera_mount;
    let in_cam = World::new(WorldKind::Ideal).target_corners_in_camera(&Pose4::paper_goal().camera_pose(&mount));
    for (d, p) in servo.desired_pixels().iter().zip(in_cam.iter()) {
        assert!((d - camera.project(p).unwrap()).norm() < 1e-9);
    }
    // A target hung elsewhere moves the desired view.
    let moved = ServoCore::new(ServoConfig {
        detector: DetectorKind::Classical,
        target: TargetGeometry {
            center: nalgebra::Point3::new(0.1, 0.0, 1.0),
            ..TargetGeometry::default()
        },
        ..ServoConfig::paper()
    })
    .unwrap();
    assert!(moved.desired_pixels()[0].x > servo.desired_pixels()[0].x + 10.0);
}

#[test]
fn bad_images_hover_with_a_reason() {
    let mut servo = core(DetectorKind::Cnn);
    let img = rendered(Pose4::paper_start());
    let m = Measured::default();
    let frame = |raw| Frame {
        stamp: 1.0,
        image: Some(raw),
        ground_truth: None,
    };
    let truncated = RawImage::rgb8(img.width, img.height, &img.data[..1000]);
    let step = servo.step(&frame(truncated), &m);
    assert_eq!((step.status, step.command), (ServoStatus::BadImage, [0.0; 4]));
    let small = RawImage::rgb8(320, 240, &img.data);
    assert_eq!(servo.step(&frame(small), &m).status, ServoStatus::BadImage);
    // Longer than step * height: cv_bridge rejects it, so does the servo.
    let mut long = img.data.clone();
    long.extend_from_slice(&[0; 3]);
    let step = servo.step(&frame(RawImage::rgb8(img.width, img.height, &long)), &m);
    assert_eq!((step.status, step.command), (ServoStatus::BadImage, [0.0; 4]));
    assert!(step.status_text.contains("exactly"), "{}", step.status_text);
    let blank = vec![90u8; img.data.len()];
    let step = servo.step(&frame(RawImage::rgb8(img.width, img.height, &blank)), &m);
    assert_eq!((step.status, step.command), (ServoStatus::TargetLost, [0.0; 4]));
    // The frame is still good after all that.
    assert_eq!(servo.step(&Frame::rgb(2.0, &img), &m).status, ServoStatus::Ok);
}

#[test]
fn uniform_frames_of_any_encoding_never_move_the_drone() {
    let mut servo = core(DetectorKind::Cnn);
    let (w, h) = (640u32, 480u32);
    for encoding in [
        Encoding::Rgb8,
        Encoding::Bgr8,
        Encoding::Rgba8,
        Encoding::Bgra8,
        Encoding::Mono8,
    ] {
        for level in [0u8, 1, 128, 254, 255] {
            let data = vec![level; (w * h) as usize * encoding.channels()];
            let raw = RawImage {
                width: w,
                height: h,
                step: w as usize * encoding.channels(),
                encoding,
                data: &data,
            };
            let step = servo.step(
                &Frame {
                    stamp: 1.0,
                    image: Some(raw),
                    ground_truth: None,
                },
                &Measured::default(),
            );
            assert_eq!(step.command, [0.0; 4], "{encoding:?} {level}: {}", step.status_text);
            assert_eq!(step.status, ServoStatus::TargetLost, "{encoding:?} {level}");
        }
    }
}

#[test]
fn stamps_going_back_are_flagged_and_servoing_goes_on() {
    let mut servo = core(DetectorKind::Cnn);
    let img = rendered(Pose4::paper_start());
    assert!(!step_on(&mut servo, &img, 10.0).stamp_went_back);
    let back = step_on(&mut servo, &img, 2.0);
    assert!(back.stamp_went_back);
    assert_eq!(back.status, ServoStatus::Ok);
    assert!(!step_on(&mut servo, &img, 2.1).stamp_went_back);
}

#[test]
fn camera_info_with_zeros_or_nan_is_rejected_and_the_old_one_kept() {
    let mut servo = core(DetectorKind::Classical);
    let good = *servo.camera();
    for bad in [
        PinholeCamera { fx: 0.0, ..good },
        PinholeCamera { fy: f64::NAN, ..good },
        PinholeCamera { width: 0, ..good },
    ] {
        assert!(servo.set_camera(bad).is_err());
        assert_eq!(*servo.camera(), good);
    }
    let zoomed = PinholeCamera {
        fx: 500.0,
        fy: 500.0,
        ..good
    };
    let before = *servo.desired_pixels();
    assert!(servo.set_camera(zoomed).unwrap());
    // The desired view from a pose follows the new focal length.
    assert!((servo.desired_pixels()[0].x - before[0].x).abs() > 1.0);
}

/// The truth of the paper's goal view, for the law-only tests.
fn goal_truth() -> GroundTruth {
    let camera = PinholeCamera::paper();
    let mount = LawConfig::default().camera_mount;
    let in_cam = TargetGeometry::default().corners_in_camera(&Pose4::paper_goal().camera_pose(&mount));
    GroundTruth {
        corners: in_cam.map(|p| camera.project(&p).unwrap()),
        visible: [true; 4],
        in_image: [true; 4],
    }
}

#[test]
fn the_distortion_of_camera_info_is_applied_to_the_corners() {
    let servo_with = |lens: Option<Lens>| {
        let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(TruthDetector::default())).unwrap();
        if let Some(lens) = lens {
            servo.set_lens(lens).unwrap();
        }
        servo
    };
    let truth = goal_truth();
    let m = Measured::default();
    let mut pinhole = servo_with(None);
    let at_goal = pinhole.step(&Frame::truth(1.0, &truth), &m);
    assert_eq!(at_goal.status, ServoStatus::Converged);
    // The same pixels through a barrel-distorted lens are not where a
    // pinhole would have seen them: the servo must see an error.
    let lens = Lens::new(PinholeCamera::paper(), "plumb_bob", &[-0.3, 0.1, 0.0, 0.0, 0.0]).unwrap();
    let mut distorted = servo_with(Some(lens));
    let step = distorted.step(&Frame::truth(1.0, &truth), &m);
    assert!(
        step.error_norm > 10.0 * at_goal.error_norm.max(1e-4),
        "{}",
        step.error_norm
    );
    // And pixels distorted by that lens are servoed to the goal.
    let seen = truth.corners.map(|px| {
        let n = PinholeCamera::paper().pixel_to_normalized(px);
        let r2 = n.x * n.x + n.y * n.y;
        let k = 1.0 - 0.3 * r2 + 0.1 * r2 * r2;
        PinholeCamera::paper().normalized_to_pixel(Point2::new(n.x * k, n.y * k))
    });
    let bent = GroundTruth { corners: seen, ..truth };
    let step = distorted.step(&Frame::truth(2.0, &bent), &m);
    assert_eq!(step.status, ServoStatus::Converged, "{}", step.error_norm);
}

#[test]
fn a_non_finite_law_output_is_hover_with_the_corners_kept() {
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(TruthDetector::default())).unwrap();
    let mut truth = goal_truth();
    truth.corners[2] = Point2::new(f64::NAN, 3.0);
    let step = servo.step(&Frame::truth(1.0, &truth), &Measured::default());
    assert_eq!(step.command, [0.0; 4]);
    assert!(!step.status.is_servoing(), "{:?}", step.status);
}

#[test]
fn the_start_view_of_every_world_is_verified_and_servoed() {
    let mut servo = core(DetectorKind::Cnn);
    let camera = PinholeCamera::paper();
    for world in WorldKind::ALL {
        let mut img = RgbImage::new(camera.width, camera.height);
        let pose = Pose4::paper_start().camera_pose(&LawConfig::default().camera_mount);
        render(&World::new(world), &camera, &pose, 0.0, &mut img).unwrap();
        let step = step_on(&mut servo, &img, 1.0);
        assert_eq!(step.status, ServoStatus::Ok, "{world}: {}", step.status_text);
    }
}

/// Reports fixed corners, whatever the frame, as the detector's own.
fn fixed(corners: Corners) -> FixedFrom {
    FixedFrom(corners, crate::perception::CornerSource::Detector)
}

/// Reports fixed corners with a fixed source.
struct FixedFrom(Corners, crate::perception::CornerSource);

impl CornerDetector for FixedFrom {
    fn name(&self) -> &str {
        "fixed"
    }
    fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
        Ok(Detection {
            corners: self.0,
            confidence: [1.0; 4],
            source: self.1,
        })
    }
}

#[test]
fn aligned_corners_fly_only_where_the_print_is_and_a_failed_alignment_never_flies() {
    use crate::perception::align::AlignError;
    use crate::perception::CornerSource;
    let img = rendered(Pose4::paper_goal());
    let truth = goal_truth().corners;
    let aligned = CornerSource::Aligned {
        score: 0.97,
        inlier_share: 0.9,
        occluded: false,
    };
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(FixedFrom(truth, aligned))).unwrap();
    let step = step_on(&mut servo, &img, 1.0);
    assert!(step.status.is_servoing(), "{}", step.status_text);
    assert_eq!(
        step.detected_corners().unwrap(),
        truth,
        "aligned corners are kept as they are"
    );
    // The same "aligned" corners where the print is not: target lost.
    let wall = patterned_wall();
    let step = step_on(&mut servo, &wall, 2.0);
    assert_eq!((step.status, step.command), (ServoStatus::TargetLost, [0.0; 4]));
    // The detector's alignment failed: the edges' corners fly only if the
    // print confirms them clearly (the true ones do), never on the wall.
    let failed = CornerSource::EdgesAfterAlignFailed(AlignError::NoContrast(0.01));
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(FixedFrom(truth, failed))).unwrap();
    let step = step_on(&mut servo, &img, 1.0);
    assert!(step.status.is_servoing(), "{}", step.status_text);
    let step = step_on(&mut servo, &wall, 2.0);
    assert_eq!((step.status, step.command), (ServoStatus::TargetLost, [0.0; 4]));
    assert!(
        step.status_text.contains("could not be aligned"),
        "{}",
        step.status_text
    );
}

/// [`FixedFrom`], answered as the print followed from the last frame.
struct FixedTracked(Corners, crate::perception::CornerSource);

impl CornerDetector for FixedTracked {
    fn name(&self) -> &str {
        "fixed, tracked"
    }
    fn detect(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError> {
        FixedFrom(self.0, self.1).detect(frame)
    }
    fn tracked(&self) -> bool {
        true
    }
}

/// A print aligned afresh under an occluder whose corners cannot be the
/// image of the target's rectangle is refused by that test (in the
/// held-out markers world such a fit had run onto a neighbouring marker);
/// not when it is not under an occluder (the verification judges it as
/// any other), nor when it was tracked (its shape the last verified
/// frame's).
#[test]
fn a_fresh_fit_under_an_occluder_must_be_the_image_of_the_rectangle() {
    use crate::perception::CornerSource;
    let img = rendered(Pose4::paper_goal());
    let truth = goal_truth().corners;
    let mut stretched = truth;
    stretched[0] += nalgebra::Vector2::new(-15.0, -12.0);
    let aligned = |occluded| CornerSource::Aligned {
        score: 0.9,
        inlier_share: 0.7,
        occluded,
    };
    let refusal = "not the image of the target's rectangle";
    let answer = |detector: BoxedDetector| {
        let mut servo = ServoCore::with_detector(ServoConfig::paper(), detector).unwrap();
        step_on(&mut servo, &img, 1.0)
    };
    let step = answer(Box::new(FixedFrom(stretched, aligned(true))));
    assert_eq!((step.status, step.command), (ServoStatus::TargetLost, [0.0; 4]));
    assert!(step.status_text.contains(refusal), "{}", step.status_text);
    // The true corners under an occluder are the rectangle's image.
    let step = answer(Box::new(FixedFrom(truth, aligned(true))));
    assert!(step.status.is_servoing(), "{}", step.status_text);
    for detector in [
        Box::new(FixedFrom(stretched, aligned(false))) as BoxedDetector,
        Box::new(FixedTracked(stretched, aligned(true))),
    ] {
        let step = answer(detector);
        assert!(!step.status_text.contains(refusal), "{}", step.status_text);
    }
}

#[test]
fn corners_the_median_checks_pass_but_that_misplace_the_print_never_fly() {
    use crate::perception::verify::{default_template_path, PrintTemplate, VerifyConfig};
    use crate::perception::CornerSource;
    use rand::{Rng, SeedableRng};
    let img = rendered(Pose4::paper_goal());
    let truth = goal_truth().corners;
    let raw = RawImage::rgb8(640, 480, &img.data);
    let template = PrintTemplate::load(&default_template_path(), VerifyConfig::default()).unwrap();
    let aligned = CornerSource::Aligned {
        score: 0.9,
        inlier_share: 0.9,
        occluded: false,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let mut tested = 0;
    for k in 0..120 {
        // One or two neighbouring corners moved 10-25 px.
        let mut c = truth;
        let i = rng.gen_range(0..4usize);
        let angle = rng.gen_range(0.0..std::f64::consts::TAU);
        let shift = nalgebra::Vector2::new(angle.cos(), angle.sin()) * rng.gen_range(10.0..25.0);
        c[i] += shift;
        if rng.gen_bool(0.5) {
            c[(i + 1) % 4] += shift;
        }
        let (v, inside) = template.check_exact_and_interior(&raw, &c, INTERIOR_MIN_SCORE);
        let median_passes = v.passes() && inside >= INTERIOR_MIN_SCORE;
        if !(median_passes && template.displaced_cells(&raw, &c).misplaced()) {
            continue;
        }
        tested += 1;
        let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(FixedFrom(c, aligned))).unwrap();
        let step = step_on(&mut servo, &img, 1.0 + k as f64);
        assert_eq!(
            (step.status, step.command),
            (ServoStatus::TargetLost, [0.0; 4]),
            "{c:?}"
        );
        assert!(step.status_text.contains("corners misplaced"), "{}", step.status_text);
    }
    assert!(
        tested >= 3,
        "only {tested} misplaced quadrilaterals pass the median checks: the test no longer tests the gate"
    );
}

/// A white card with anti-aliased edges on a blue wall, where the print
/// would be at the goal: the poster the independent scenes found passing.
fn blank_card(corners: &Corners) -> RgbImage {
    let mut img = RgbImage::new(640, 480);
    for px in img.data.chunks_exact_mut(3) {
        px.copy_from_slice(&[70, 80, 200]);
    }
    let mut card = RgbImage::new(60, 40);
    for px in card.data.chunks_exact_mut(3) {
        px.copy_from_slice(&[250, 250, 246]);
    }
    crate::dataset::scenes::warp_onto(&mut img, &card, corners, 4, 1.0);
    img
}

#[test]
fn a_blank_cards_outline_is_not_the_print_whatever_the_detector_says() {
    use crate::perception::align::AlignError;
    use crate::perception::CornerSource;
    let truth = goal_truth().corners;
    let card = blank_card(&truth);
    let sources = [
        CornerSource::Aligned {
            score: 0.6,
            inlier_share: 0.8,
            occluded: false,
        },
        CornerSource::EdgesAfterAlignFailed(AlignError::NoContrast(0.01)),
    ];
    for source in sources {
        let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(FixedFrom(truth, source))).unwrap();
        // The print itself at the same corners flies ...
        let step = step_on(&mut servo, &rendered(Pose4::paper_goal()), 1.0);
        assert!(step.status.is_servoing(), "{source}: {}", step.status_text);
        // ... its outline alone does not.
        let step = step_on(&mut servo, &card, 2.0);
        assert_eq!(
            (step.status, step.command),
            (ServoStatus::TargetLost, [0.0; 4]),
            "{source}: {}",
            step.status_text
        );
    }
}

#[test]
fn a_misplaced_corner_is_rebuilt_from_the_three_the_print_confirms_and_a_phantom_is_rejected() {
    let img = rendered(Pose4::paper_goal());
    let truth = goal_truth().corners;
    let mut misplaced = truth;
    misplaced[2] += nalgebra::Vector2::new(-18.0, -14.0);
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(fixed(misplaced))).unwrap();
    let step = step_on(&mut servo, &img, 1.0);
    assert!(step.status.is_servoing(), "{}", step.status_text);
    let fixed = step.detected_corners().unwrap();
    assert!((fixed[2] - truth[2]).norm() < 1.0, "{:?} vs {:?}", fixed[2], truth[2]);
    assert!((fixed[0] - truth[0]).norm() < 1e-9, "the others are kept");
    // The same corners on a frame without the print: target lost, hover.
    let mut wall = RgbImage::new(640, 480);
    for (i, v) in wall.data.iter_mut().enumerate() {
        *v = (((i / 3) % 640 / 7 + (i / 3) / 640 / 5) * 37 % 200) as u8 + 30;
    }
    let step = step_on(&mut servo, &wall, 2.0);
    assert_eq!(
        (step.status, step.command),
        (ServoStatus::TargetLost, [0.0; 4]),
        "{}",
        step.status_text
    );
}

mod untrusted {
    use super::*;
    use proptest::prelude::*;
    use std::sync::Mutex;
    use std::sync::OnceLock;

    /// One CNN servo for all cases (loading the model per case is slow).
    fn shared() -> &'static Mutex<ServoCore> {
        static CORE: OnceLock<Mutex<ServoCore>> = OnceLock::new();
        CORE.get_or_init(|| Mutex::new(core(DetectorKind::Cnn)))
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]
        /// Whatever a sensor_msgs/Image claims, the servo answers without a
        /// panic, with a finite command, and hovers unless the header and
        /// the data agree exactly.
        #[test]
        fn any_image_header_and_data_is_a_safe_answer(
            width in prop_oneof![Just(640u32), Just(0), Just(u32::MAX), 1u32..2000],
            height in prop_oneof![Just(480u32), Just(0), Just(u32::MAX), 1u32..2000],
            step_delta in prop_oneof![Just(0i64), -3i64..3, any::<i32>().prop_map(|v| v as i64)],
            encoding in prop_oneof![
                Just("rgb8".to_string()), Just("bgr8".to_string()), Just("mono8".to_string()),
                Just("rgba8".to_string()), "\\\\PC{0,12}",
            ],
            length_delta in prop_oneof![Just(0i64), -2i64..2, -100_000i64..100_000],
            fill in any::<u8>(),
        ) {
            let channels = crate::perception::preprocess::Encoding::parse(&encoding).map_or(3, |e| e.channels());
            let step = (width as i64 * channels as i64 + step_delta).clamp(0, u32::MAX as i64) as usize;
            let exact = (step as u64).saturating_mul(height as u64);
            // Never allocate more than a real frame's worth.
            let len = (exact.min(640 * 480 * 4) as i64 + length_delta).clamp(0, 640 * 480 * 4) as usize;
            let data = vec![fill; len];
            let m = Measured::default();
            let mut servo = shared().lock().unwrap_or_else(|p| p.into_inner());
            let result = match crate::perception::preprocess::Encoding::parse(&encoding) {
                Ok(enc) => {
                    let raw = RawImage { width, height, step, encoding: enc, data: &data };
                    let answer = servo.step(&Frame { stamp: 1.0, image: Some(raw), ground_truth: None }, &m);
                    Some((answer, raw.validate().is_ok()))
                }
                Err(_) => None,
            };
            if let Some((answer, valid)) = result {
                prop_assert!(answer.command.iter().all(|v| v.is_finite()));
                if !valid {
                    prop_assert_eq!(answer.status, ServoStatus::BadImage, "{}", answer.status_text);
                    prop_assert_eq!(answer.command, [0.0; 4]);
                }
                // A uniform frame never moves the drone.
                prop_assert_eq!(answer.command, [0.0; 4]);
            }
        }
    }
}

/// A detection of corners the print was aligned to, as the CNN reports it.
fn aligned_at(corners: Corners) -> Detection {
    Detection {
        corners,
        confidence: [1.0; 4],
        source: crate::perception::CornerSource::Aligned {
            score: 0.97,
            inlier_share: 0.9,
            occluded: false,
        },
    }
}

/// Fixed aligned corners, counting the servo's calls to `forget`.
struct Forgetful(Corners, std::sync::Arc<std::sync::atomic::AtomicUsize>);

impl CornerDetector for Forgetful {
    fn name(&self) -> &str {
        "forgetful"
    }
    fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
        Ok(aligned_at(self.0))
    }
    fn forget(&mut self) {
        self.1.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }
}

#[test]
fn a_frame_not_flown_on_is_never_the_start_of_the_next() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let forgotten = std::sync::Arc::new(AtomicUsize::new(0));
    let detector = Forgetful(goal_truth().corners, forgotten.clone());
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(detector)).unwrap();
    let img = rendered(Pose4::paper_goal());
    assert!(step_on(&mut servo, &img, 1.0).status.is_servoing());
    assert!(step_on(&mut servo, &img, 2.0).status.is_servoing());
    assert_eq!(forgotten.load(Ordering::SeqCst), 0, "verified frames keep the track");
    // The same corners where the print is not: not flown on, forgotten.
    let wall = patterned_wall();
    assert_eq!(step_on(&mut servo, &wall, 3.0).status, ServoStatus::TargetLost);
    assert_eq!(forgotten.load(Ordering::SeqCst), 1);
    // A bag played again (the stamp goes back) starts afresh.
    assert!(step_on(&mut servo, &img, 0.5).status.is_servoing());
    assert_eq!(forgotten.load(Ordering::SeqCst), 2);
}

/// A detector whose search takes `searching` frames before it finds the
/// print's aligned corners; counts the servo's calls to `start_over`.
struct SlowToFind {
    corners: Corners,
    searching: usize,
    looked: usize,
    started_over: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl CornerDetector for SlowToFind {
    fn name(&self) -> &str {
        "slow-to-find"
    }
    fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
        self.looked += 1;
        if self.looked <= self.searching {
            Err(DetectError::Searching(format!(
                "step {} of {}",
                self.looked, self.searching
            )))
        } else {
            Ok(aligned_at(self.corners))
        }
    }
    fn start_over(&mut self) {
        self.started_over.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.looked = 0;
    }
    fn searching(&self) -> bool {
        self.looked < self.searching
    }
}

#[test]
fn a_frame_the_search_did_not_finish_hovers_and_the_next_frame_goes_on_with_it() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let started_over = std::sync::Arc::new(AtomicUsize::new(0));
    let detector = SlowToFind {
        corners: goal_truth().corners,
        searching: 2,
        looked: 0,
        started_over: started_over.clone(),
    };
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(detector)).unwrap();
    let img = rendered(Pose4::paper_goal());
    for t in [1.0, 1.033] {
        let step = step_on(&mut servo, &img, t);
        assert_eq!(step.status, ServoStatus::TargetLost, "{}", step.status_text);
        assert!(step.status_text.contains("still searching"), "{}", step.status_text);
        assert_eq!(step.body_twist, [0.0; 4], "a frame not verified is the zero twist");
    }
    // The hover frames did not end the search: the third frame finds it.
    let step = step_on(&mut servo, &img, 1.067);
    assert!(step.status.is_servoing(), "{}", step.status_text);
    assert_eq!(started_over.load(Ordering::SeqCst), 0);
    // An independent view starts over and runs the search to its end.
    assert!(servo.perceive(&Frame::rgb(0.0, &img)).is_ok());
    assert_eq!(started_over.load(Ordering::SeqCst), 1);
}

/// Aligned corners, fresh or followed from the last frame: followed, it
/// returns `followed` (where the frame does not show the print), fresh
/// the print's corners; counts its detections.
struct FollowsWrongly {
    fresh: Corners,
    followed: Corners,
    has_prior: bool,
    last_followed: bool,
    detections: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl CornerDetector for FollowsWrongly {
    fn name(&self) -> &str {
        "follows-wrongly"
    }
    fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
        self.detections.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.last_followed = self.has_prior;
        self.has_prior = true;
        Ok(aligned_at(if self.last_followed { self.followed } else { self.fresh }))
    }
    fn forget(&mut self) {
        self.has_prior = false;
    }
    fn tracked(&self) -> bool {
        self.last_followed
    }
}

/// A print followed from the last frame that the servo refuses (here the
/// print moved 12 px off its corners: what the aligner's tracked path no
/// longer tests itself) is looked for afresh on the same frame, and that
/// frame is flown on; a fresh detection refused is not retried.
#[test]
fn a_followed_print_the_servo_refuses_is_looked_for_afresh_on_the_same_frame() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let truth = goal_truth().corners;
    let detections = std::sync::Arc::new(AtomicUsize::new(0));
    let detector = FollowsWrongly {
        fresh: truth,
        followed: truth.map(|p| p + nalgebra::Vector2::new(12.0, 0.0)),
        has_prior: false,
        last_followed: false,
        detections: detections.clone(),
    };
    let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(detector)).unwrap();
    let img = rendered(Pose4::paper_goal());
    let first = step_on(&mut servo, &img, 1.0);
    assert!(first.status.is_servoing(), "{}", first.status_text);
    // Followed, refused, then fresh: flown on.
    let second = step_on(&mut servo, &img, 1.1);
    assert!(second.status.is_servoing(), "{}", second.status_text);
    assert_eq!(detections.load(Ordering::SeqCst), 3);
    // A fresh detection where the print is not: refused once, no retry.
    let wall = patterned_wall();
    let mut servo = ServoCore::with_detector(
        ServoConfig::paper(),
        Box::new(FollowsWrongly {
            fresh: truth,
            followed: truth,
            has_prior: false,
            last_followed: false,
            detections: detections.clone(),
        }),
    )
    .unwrap();
    detections.store(0, Ordering::SeqCst);
    assert_eq!(step_on(&mut servo, &wall, 1.0).status, ServoStatus::TargetLost);
    assert_eq!(step_on(&mut servo, &wall, 1.1).status, ServoStatus::TargetLost);
    assert_eq!(
        detections.load(Ordering::SeqCst),
        2,
        "a fresh detection refused is not retried"
    );
}

/// Aligned corners `wrong` until the servo refuses them, then `right`
/// (a detector that searches the view again after a refusal, as the
/// CNN's `refusal_search`); records the corners refused and the looks.
struct LooksAgainWhenRefused {
    wrong: Corners,
    right: Corners,
    looks_again: bool,
    was_refused: bool,
    refused: std::sync::Arc<std::sync::Mutex<Vec<Corners>>>,
    looked: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl CornerDetector for LooksAgainWhenRefused {
    fn name(&self) -> &str {
        "looks-again-when-refused"
    }
    fn detect(&mut self, _: &Frame<'_>) -> Result<Detection, DetectError> {
        self.looked.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(aligned_at(if self.was_refused { self.right } else { self.wrong }))
    }
    fn refused(&mut self, det: &Detection) -> bool {
        self.refused.lock().unwrap().push(det.corners);
        self.was_refused = self.looks_again;
        self.looks_again
    }
    fn start_over(&mut self) {
        self.was_refused = false;
    }
}

/// The servo tells the detector which detection its verification refused
/// (the CNN then searches the view away from it): on a stream the next
/// frame, on a single image ([`ServoCore::perceive`]) at once, when the
/// detector says it will look differently, and only then.
#[test]
fn the_detector_learns_which_detection_the_servo_refused_and_may_look_again() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let truth = goal_truth().corners;
    let wrong = truth.map(|p| p + nalgebra::Vector2::new(14.0, -9.0));
    let img = rendered(Pose4::paper_goal());
    for looks_again in [true, false] {
        let refused = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let looked = std::sync::Arc::new(AtomicUsize::new(0));
        let detector = LooksAgainWhenRefused {
            wrong,
            right: truth,
            looks_again,
            was_refused: false,
            refused: refused.clone(),
            looked: looked.clone(),
        };
        let mut servo = ServoCore::with_detector(ServoConfig::paper(), Box::new(detector)).unwrap();
        let first = step_on(&mut servo, &img, 1.0);
        assert_eq!(first.status, ServoStatus::TargetLost, "{}", first.status_text);
        assert_eq!(first.body_twist, [0.0; 4]);
        assert_eq!(
            *refused.lock().unwrap(),
            vec![wrong],
            "the refused corners reach the detector"
        );
        let second = step_on(&mut servo, &img, 1.033);
        assert_eq!(second.status.is_servoing(), looks_again, "{}", second.status_text);
        refused.lock().unwrap().clear();
        looked.store(0, Ordering::SeqCst);
        let single = servo.perceive(&Frame::rgb(0.0, &img));
        assert_eq!(single.is_ok(), looks_again, "{single:?}");
        assert_eq!(
            looked.load(Ordering::SeqCst),
            if looks_again { 2 } else { 1 },
            "a single image is looked at again only when the detector will look differently"
        );
        assert_eq!(*refused.lock().unwrap(), vec![wrong]);
    }
}

/// The paper's servo with the predictive law, verification off (the
/// truth corners come without pixels) and the frame-to-frame check off
/// (it would leave a jumping corner out for 15 frames first).
fn predictive_core() -> ServoCore {
    let params = ServoParams {
        gain: params::GainKind::Predictive,
        reduction: crate::ibvs::Reduction::VirtualCamera,
        verify_target: false,
        track_corners: false,
        ..ServoParams::default()
    };
    let config = params.to_config().unwrap();
    assert!(config.prediction.is_some());
    assert_eq!(config.law.gain, crate::ibvs::Gain::Constant { lambda: 4.0 });
    ServoCore::with_detector(config, Box::new(TruthDetector::default())).unwrap()
}

#[test]
fn the_predictive_servo_hovers_on_a_corner_that_jumps_and_flies_on_again() {
    let mut servo = predictive_core();
    let truth = goal_truth();
    let mut jumped = truth;
    jumped.corners[1].x -= 15.0;
    for k in 0..40 {
        let gt = if (20..25).contains(&k) { &jumped } else { &truth };
        let step = servo.step(&Frame::truth(k as f64 / 30.0, gt), &Measured::default());
        if (20..25).contains(&k) {
            // The jump is measured, but not believed: hover, and why.
            assert_eq!(step.status, ServoStatus::TargetLost, "frame {k}: {}", step.status_text);
            assert!(
                step.status_text.contains("contradicts the prediction"),
                "{}",
                step.status_text
            );
            assert_eq!(step.command, [0.0; 4]);
            assert!(step.error_norm > 0.02);
        } else {
            assert_eq!(step.status, ServoStatus::Converged, "frame {k}: {}", step.status_text);
            assert!(step.command.iter().all(|v| v.abs() < 1e-6), "{:?}", step.command);
            assert!((step.horizon - 1.0 / 30.0).abs() < 1e-9);
        }
    }
}

#[test]
fn the_predictive_servo_takes_a_lasting_change_but_not_a_flickering_one() {
    // A view that really changed (15 px in one corner, and it stays so)
    // is taken once 10 frames in a row agree on it.
    let mut servo = predictive_core();
    let truth = goal_truth();
    let mut moved = truth;
    moved.corners[1].x -= 15.0;
    let mut statuses = Vec::new();
    for k in 0..100 {
        let gt = if k < 10 { &truth } else { &moved };
        statuses.push(
            servo
                .step(&Frame::truth(k as f64 / 30.0, gt), &Measured::default())
                .status,
        );
    }
    let lost = statuses.iter().filter(|s| **s == ServoStatus::TargetLost).count();
    assert_eq!(lost, 10, "{statuses:?}");
    assert!(statuses[21..].iter().all(|s| s.is_servoing()), "{statuses:?}");
    // A corner that flickers between two wrong places is never taken.
    let mut servo = predictive_core();
    let mut other = truth;
    other.corners[1].x -= 8.0;
    other.corners[2].y += 9.0;
    for k in 0..100 {
        let gt = match k {
            0..=9 => &truth,
            _ if k % 2 == 0 => &moved,
            _ => &other,
        };
        let step = servo.step(&Frame::truth(k as f64 / 30.0, gt), &Measured::default());
        if k >= 10 {
            assert_eq!(step.status, ServoStatus::TargetLost, "frame {k}: {}", step.status_text);
        }
    }
}

#[test]
fn the_papers_servo_has_no_prediction_and_reports_nan_for_it() {
    let mut servo = ServoCore::with_detector(
        ServoConfig {
            verify: None,
            ..ServoConfig::paper()
        },
        Box::new(TruthDetector::default()),
    )
    .unwrap();
    let step = servo.step(&Frame::truth(0.0, &goal_truth()), &Measured::default());
    assert!(step.horizon.is_nan() && step.estimated_error_norm.is_nan());
    assert_eq!(step.status, ServoStatus::Converged);
}
