//! The paper's experiment closed through the real perception pipeline: the
//! renderer's frame -> OpenCV -> the shipped CNN -> refinement -> law, with
//! the measured perception time as extra delay.
//!
//! Today it converges in the ideal, markers and clutter worlds; in the
//! occlusion, illumination and background worlds it flies safely (no crash,
//! no lost frame) but does not settle below ||e|| = 0.01 (README, "Closed
//! loop through the CNN"). The test pins both facts so that a regression in
//! either shows.

use deep_ibvs::ibvs::{Gain, LawConfig};
use deep_ibvs::perception::cnn::{CnnConfig, CnnDetector};
use deep_ibvs::plant::world::WorldKind;
use deep_ibvs::sim::{run, SimConfig, SimSummary};

fn fly(world: WorldKind, duration: f64) -> SimSummary {
    let config = SimConfig {
        world,
        duration,
        measured_delay: true,
        law: LawConfig {
            gain: Gain::adaptive_default(),
            ..LawConfig::default()
        },
        ..SimConfig::default()
    };
    let mut cnn = CnnDetector::load(CnnConfig::default()).unwrap();
    run(&config, &mut cnn).unwrap().summary
}

#[test]
fn converges_through_the_cnn_in_the_ideal_markers_and_clutter_worlds() {
    for world in [WorldKind::Ideal, WorldKind::Markers, WorldKind::Clutter] {
        let s = fly(world, 30.0);
        assert!(!s.crashed, "{world}: crashed {s:?}");
        assert!(s.converged, "{world}: did not converge {s:?}");
        assert!(s.final_position_error_m < 0.03, "{world}: {s:?}");
        assert!(s.mean_perception_ms > 0.0);
    }
}

#[test]
fn flies_safely_through_the_cnn_in_the_hard_worlds() {
    for world in [WorldKind::Occlusion, WorldKind::Illumination, WorldKind::Background] {
        let s = fly(world, 15.0);
        assert!(!s.crashed, "{world}: crashed {s:?}");
        assert!(s.min_wall_distance_m > 0.6, "{world}: {s:?}");
        assert!(s.final_position_error_m < 0.3, "{world}: {s:?}");
    }
}
