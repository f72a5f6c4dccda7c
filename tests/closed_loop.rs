//! The paper's closed-loop experiment, end to end (plant + truth detector +
//! law), and the `deep_ibvs sim` command's outputs.

use std::process::Command;

use deep_ibvs::ibvs::Pose4;
use deep_ibvs::ibvs::{Gain, OutputConvention, Reduction};
use deep_ibvs::perception::truth::TruthDetector;
use deep_ibvs::perception::{CornerDetector, DetectError, Detection, Frame};
use deep_ibvs::plant::world::WorldKind;
use deep_ibvs::servo::{BoxedDetector, ServoConfig};
use deep_ibvs::sim::sweep::{sweep, StartDistribution};
use deep_ibvs::sim::{run, FrameStatus, SimConfig};
use nalgebra::Point2;

fn paper() -> SimConfig {
    SimConfig::default()
}

/// The paper's servo with another law.
fn servo(law: deep_ibvs::ibvs::LawConfig) -> ServoConfig {
    ServoConfig {
        law,
        ..ServoConfig::paper()
    }
}

#[test]
fn paper_experiment_converges_with_the_papers_gain() {
    let result = run(&paper(), Box::new(TruthDetector::default())).unwrap();
    let s = &result.summary;
    assert!(s.converged, "{s:?}");
    assert!(!s.crashed);
    assert!(
        s.final_position_error_m < 0.03,
        "ended {} m from the goal",
        s.final_position_error_m
    );
    // Never closer to the wall than the goal by more than 5 cm.
    assert!(
        s.min_wall_distance_m > 0.75,
        "min wall distance {}",
        s.min_wall_distance_m
    );
    // lambda = 0.1 is slow: an exponential decay from ||e|| ~ 1 to 0.01
    // takes about ln(100) / 0.1 = 46 s; the paper reports ~40 s.
    let t = s.convergence_time_s.unwrap();
    assert!((30.0..70.0).contains(&t), "convergence time {t}");
    // The error decays monotonically once the saturation lets go.
    let after: Vec<f64> = result
        .records
        .iter()
        .filter(|r| r.time > 10.0)
        .map(|r| r.error_norm)
        .collect();
    assert!(after.windows(2).all(|w| w[1] <= w[0] * 1.001));
}

#[test]
fn adaptive_gain_converges_in_under_ten_seconds() {
    for convention in [OutputConvention::Velocity, OutputConvention::Bebop] {
        let config = SimConfig {
            duration: 20.0,
            servo: ServoConfig {
                convention,
                ..servo(deep_ibvs::ibvs::LawConfig {
                    gain: Gain::adaptive_default(),
                    ..Default::default()
                })
            },
            ..paper()
        };
        let s = run(&config, Box::new(TruthDetector::default())).unwrap().summary;
        assert!(!s.crashed, "{convention:?}: crashed");
        let t = s.convergence_time_s.unwrap_or(f64::INFINITY);
        assert!(t < 10.0, "{convention:?}: converged at {t}");
        assert!(s.final_position_error_m < 0.03);
    }
}

#[test]
fn virtual_camera_reduction_converges_too() {
    let config = SimConfig {
        duration: 20.0,
        servo: servo(deep_ibvs::ibvs::LawConfig {
            gain: Gain::adaptive_default(),
            reduction: Reduction::VirtualCamera,
            ..Default::default()
        }),
        ..paper()
    };
    let s = run(&config, Box::new(TruthDetector::default())).unwrap().summary;
    assert!(s.converged && !s.crashed, "{s:?}");
}

#[test]
fn random_starts_succeed_in_the_ideal_world() {
    let config = SimConfig {
        duration: 25.0,
        servo: servo(deep_ibvs::ibvs::LawConfig {
            gain: Gain::adaptive_default(),
            ..Default::default()
        }),
        ..paper()
    };
    let make = |seed: u64| -> Result<BoxedDetector, deep_ibvs::sim::SimError> {
        Ok(Box::new(TruthDetector::new(0.0, false, seed)))
    };
    let (summary, runs) = sweep(&config, &StartDistribution::default(), 50, 1, &make).unwrap();
    assert_eq!(summary.runs, 50);
    assert!(summary.success_rate >= 0.95, "{summary:?}");
    // The starts really are different and really see the target.
    let mut xs: Vec<f64> = runs.iter().map(|r| r.start.position[0]).collect();
    xs.dedup();
    assert!(xs.len() > 40);
    // Seeded: the same seed gives the same start.
    let again = sweep(&config, &StartDistribution::default(), 2, 1, &make).unwrap().1;
    assert_eq!(again[0].start, runs[0].start);
}

#[test]
fn a_target_out_of_view_means_hover() {
    // Facing away from the wall: the detector never finds the target.
    let config = SimConfig {
        duration: 3.0,
        start: Pose4 {
            position: [0.0, -2.0, 1.0],
            yaw: -std::f64::consts::FRAC_PI_2,
        },
        ..paper()
    };
    let result = run(&config, Box::new(TruthDetector::default())).unwrap();
    assert!(result
        .records
        .iter()
        .all(|r| r.status == FrameStatus::Lost && r.command == [0.0; 4]));
    assert!(!result.summary.converged);
    assert!(result.summary.final_position_error_m > 1.0);
    // Hovering in place: it did not drift.
    let last = result.records.last().unwrap().position;
    assert!((last[1] + 2.0).abs() < 0.01 && (last[2] - 1.0).abs() < 0.01, "{last:?}");
}

/// A detector that always reports a small target in the image centre: the
/// servo keeps flying forward to make it bigger, straight into the wall.
struct FarAwayTarget;

impl CornerDetector for FarAwayTarget {
    fn name(&self) -> &str {
        "far-away"
    }
    fn needs_image(&self) -> bool {
        false
    }
    fn detect(&mut self, _frame: &Frame<'_>) -> Result<Detection, DetectError> {
        let c = [(300.0, 225.0), (340.0, 225.0), (340.0, 255.0), (300.0, 255.0)];
        Ok(Detection {
            corners: c.map(|(u, v)| Point2::new(u, v)),
            confidence: [1.0; 4],
            source: deep_ibvs::perception::CornerSource::Detector,
        })
    }
}

#[test]
fn flying_into_the_wall_is_recorded_as_a_crash() {
    let config = SimConfig {
        duration: 60.0,
        servo: servo(deep_ibvs::ibvs::LawConfig {
            gain: Gain::Constant { lambda: 1.0 },
            ..Default::default()
        }),
        ..paper()
    };
    let s = run(&config, Box::new(FarAwayTarget)).unwrap().summary;
    assert!(s.crashed, "{s:?}");
    assert!(!s.converged);
    assert!(s.simulated_s < 60.0, "the run stops at the crash");
    assert!(s.min_wall_distance_m < 0.3);
}

#[test]
fn every_world_flies_with_truth_corners() {
    for world in WorldKind::ALL {
        let config = SimConfig {
            world,
            duration: 15.0,
            servo: servo(deep_ibvs::ibvs::LawConfig {
                gain: Gain::adaptive_default(),
                ..Default::default()
            }),
            ..paper()
        };
        let s = run(&config, Box::new(TruthDetector::default())).unwrap().summary;
        assert_eq!(s.world, world.to_string());
        assert!(s.converged && !s.crashed, "{world}: {s:?}");
    }
}

fn deep_ibvs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
}

#[test]
fn sim_command_writes_csv_plots_and_a_json_summary() {
    let dir = std::env::temp_dir().join(format!("deep_ibvs_sim_cli_{}", std::process::id()));
    let out = deep_ibvs()
        .args([
            "sim",
            "--world",
            "ideal",
            "--gain",
            "adaptive",
            "--duration",
            "15",
            "--json",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "world",
        "converged",
        "convergence_time_s",
        "final_error_norm",
        "final_position_error_m",
        "min_wall_distance_m",
        "crashed",
    ] {
        assert!(summary.get(key).is_some(), "missing {key} in {summary}");
    }
    assert_eq!(summary["world"], "ideal");
    assert_eq!(summary["converged"], true);
    let csv = std::fs::read_to_string(dir.join("run.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    for col in ["t", "x", "roll", "cmd_vx", "u1", "v4", "error_norm", "cond"] {
        assert!(header.split(',').any(|c| c == col), "no column {col}");
    }
    assert_eq!(csv.lines().count(), 15 * 30 + 1, "one row per frame plus the header");
    for png in [
        "linear_velocity",
        "angular_velocity",
        "position",
        "euler_angles",
        "error_norm",
        "condition_number",
        "overview",
    ] {
        let bytes = std::fs::read(dir.join(format!("{png}.png"))).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(bytes.len() > 10_000, "{png}.png is suspiciously small");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sweep_command_prints_a_success_rate() {
    let out = deep_ibvs()
        .args([
            "sim",
            "--sweep",
            "4",
            "--seed",
            "9",
            "--world",
            "ideal",
            "--gain",
            "adaptive",
            "--duration",
            "20",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    let last: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(last["runs"], 4);
    let rate = last["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate));
    assert!(last["failed_seeds"].is_array());
}

#[test]
fn bad_arguments_are_clear_errors() {
    let out = deep_ibvs().args(["sim", "--world", "moon"]).output().unwrap();
    assert!(!out.status.success());
    let out = deep_ibvs()
        .args(["sim", "--start", "1,2", "--no-plots", "--out", "/tmp/deep_ibvs_bad"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--start"));
    let out = deep_ibvs()
        .args(["sim", "--lambda=-1", "--no-plots", "--out", "/tmp/deep_ibvs_bad"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("gain"));
}
