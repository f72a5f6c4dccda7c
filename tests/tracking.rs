//! The tracked alignment (what ibvs_node runs on nearly every frame in
//! flight) after the camera's quicker moves between two frames at 30 Hz,
//! on the plant's renders against their true corners: a fit that ran off
//! the print (one side held on an edge of the wall while the other
//! followed) is aligned again keeping the last frame's shape first
//! (`PrintAligner::track`, `SHAPE_JUMP_PX`).

mod common;

use std::path::Path;

use deep_ibvs::ibvs::camera::{CameraMount, PinholeCamera};
use deep_ibvs::ibvs::{Corners, Pose4};
use deep_ibvs::perception::align::{AlignConfig, GrayPyramid, PrintAligner};
use deep_ibvs::perception::refine::GrayView;
use deep_ibvs::plant::{World, WorldKind};
use nalgebra::Vector3;

/// The ideal world from `pose`, in grey, and the print's true corners.
fn frame(pose: Pose4) -> (Vec<u8>, Corners) {
    let camera = PinholeCamera::paper();
    let gray = common::view(pose)
        .data
        .chunks_exact(3)
        .map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).round() as u8)
        .collect();
    let truth = World::new(WorldKind::Ideal)
        .target_corners_in_camera(&pose.camera_pose(&CameraMount::default()))
        .map(|p| camera.project(&p).expect("the print is in view"));
    (gray, truth)
}

fn pyramid(g: &[u8]) -> GrayPyramid<'_> {
    GrayPyramid::new(
        GrayView {
            width: 640,
            height: 480,
            data: g,
        },
        4,
    )
}

fn worst(a: &Corners, b: &Corners) -> f64 {
    (0..4).map(|i| (a[i] - b[i]).norm()).fold(0.0, f64::max)
}

/// The print tracked from its alignment at `from` to the frame after the
/// camera moved by `step` and turned `yaw_deg`: its worst corner's
/// distance from the truth there, px, that of the free fit alone
/// (`PrintAligner::track_freely`; infinite where it fails), and that of
/// the first frame's alignment (the renders' own offset, which the tracked
/// one keeps).
fn tracked_after(from: Pose4, step: Vector3<f64>, yaw_deg: f64) -> (f64, f64, f64) {
    let aligner = PrintAligner::load(Path::new("models/target_print.png"), AlignConfig::default()).expect("the print");
    let (first, truth) = frame(from);
    let last = aligner.align(&pyramid(&first), &truth).expect("the first frame aligns");
    let offset = worst(&last.corners, &truth);
    let to = Pose4 {
        position: (Vector3::from(from.position) + step).into(),
        yaw: from.yaw + yaw_deg.to_radians(),
    };
    let (next, truth) = frame(to);
    let frame = pyramid(&next);
    let tracked = aligner.track(&frame, &last).expect("tracked");
    let free = aligner
        .track_freely(&frame, &last)
        .map_or(f64::INFINITY, |a| worst(&a.corners, &truth));
    (worst(&tracked.corners, &truth), free, offset)
}

#[test]
fn a_print_tracked_through_a_quick_turn_at_the_start_keeps_its_shape() {
    // The paper's start, the print 58 px wide, turned -0.5 degrees (15
    // degrees a second): the free fit left the right side on the wall's
    // edge, the print 6 px wider, 6.4 px off the truth, and passed the
    // servo's checks.
    let (off, free, offset) = tracked_after(Pose4::paper_start(), Vector3::zeros(), -0.5);
    // The case still shows what it is for: the free fit runs off.
    assert!(
        free > offset + 3.0,
        "the free fit is {free:.2} px off: pick another case"
    );
    assert!(
        off < offset + 0.5,
        "{off:.2} px off the truth (the first frame {offset:.2})"
    );
}

#[test]
fn a_print_tracked_through_a_climb_at_the_goal_stays_on_the_print() {
    // The paper's goal, the print 200 px wide, 1 cm up (the free fit
    // collapsed) and 1 cm down turning 0.2 degrees (the free fit ran 37
    // px off onto the wall).
    for (step, yaw) in [
        (Vector3::new(0.0, 0.0, 0.01), 0.0),
        (Vector3::new(0.0, 0.0, -0.01), 0.2),
    ] {
        let (off, free, offset) = tracked_after(Pose4::paper_goal(), step, yaw);
        assert!(
            free > offset + 5.0,
            "{step:?}: the free fit is {free:.2} px off: pick another case"
        );
        assert!(
            off < offset + 0.3,
            "{step:?}, {yaw} deg: {off:.2} px off the truth (the first frame {offset:.2})"
        );
    }
}
