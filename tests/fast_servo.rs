//! Issue 12: the predictive servo (delay compensation, the lag's lead, the
//! feature filter) against the simulated Bebop 2 with truth corners, the
//! channel's jitter and drops, and the parallel sweep.

use deep_ibvs::perception::truth::TruthDetector;
use deep_ibvs::plant::world::WorldKind;
use deep_ibvs::servo::{BoxedDetector, ServoConfig};
use deep_ibvs::sim::sweep::{sweep_worlds, StartDistribution};
use deep_ibvs::sim::{run, SimConfig, SimError};

mod common;

/// The paper's experiment with the predictive law compensating `delay`.
fn predictive(delay: f64) -> SimConfig {
    SimConfig {
        duration: 12.0,
        perception_delay: delay,
        servo: common::predictive_servo(delay),
        ..SimConfig::default()
    }
}

#[test]
fn predictive_law_converges_within_five_seconds_from_the_papers_start() {
    let result = run(&predictive(1.0 / 30.0), Box::new(TruthDetector::default())).unwrap();
    let s = &result.summary;
    assert!(!s.crashed, "{s:?}");
    let t = s.convergence_time_s.unwrap_or(f64::INFINITY);
    assert!(t <= 5.0, "converged at {t} s: {s:?}");
    // The goal is 0.80 m from the wall: at most 2 cm of overshoot.
    assert!(s.min_wall_distance_m >= 0.78, "closest {} m", s.min_wall_distance_m);
    assert!(s.commands_within_limits, "largest command {:?}", s.max_command);
    assert!(s.final_position_error_m < 0.005, "{} m", s.final_position_error_m);
    // Not a lucky frame: the error stays down to the end of 12 s.
    assert!(s.final_error_norm < 0.005, "{s:?}");
}

#[test]
fn the_papers_gain_is_still_the_default_and_unchanged() {
    let s = run(&SimConfig::default(), Box::new(TruthDetector::default()))
        .unwrap()
        .summary;
    assert_eq!(ServoConfig::paper().prediction, None);
    let t = s.convergence_time_s.unwrap();
    assert!((45.0..50.0).contains(&t), "lambda = 0.1 converged at {t} s");
}

#[test]
fn predictive_law_is_stable_under_150_ms_with_jitter_drops_and_noise() {
    for seed in [1, 2, 3] {
        let config = SimConfig {
            delay_jitter: 0.03,
            drop_rate: 0.05,
            channel_seed: seed,
            duration: 15.0,
            ..predictive(0.15)
        };
        // Exact corners: converged (strictly) within 8 s.
        let s = run(&config, Box::new(TruthDetector::default())).unwrap().summary;
        assert!(!s.crashed, "seed {seed}: {s:?}");
        let t = s.convergence_time_s.unwrap_or(f64::INFINITY);
        assert!(t <= 8.0, "seed {seed}: converged at {t} s: {s:?}");
        assert!(s.min_wall_distance_m >= 0.78, "seed {seed}: {s:?}");
        assert!(s.commands_within_limits, "seed {seed}: {s:?}");
        assert!(s.frames_dropped > 0 && s.mean_delay_s > 0.14, "{s:?}");
        // With 0.2 px of corner noise: settled and still, no oscillation.
        let noisy = run(&config, Box::new(TruthDetector::new(0.2, false, seed)))
            .unwrap()
            .summary;
        assert!(
            !noisy.crashed && noisy.min_wall_distance_m >= 0.78,
            "seed {seed}: {noisy:?}"
        );
        assert!(noisy.median_error_norm_last_10s < 0.006, "seed {seed}: {noisy:?}");
        assert!(noisy.final_position_error_m < 0.005, "seed {seed}: {noisy:?}");
    }
}

#[test]
fn without_compensation_the_same_gain_oscillates_under_the_delay() {
    // The same gain without the prediction: what the prediction buys.
    let mut config = SimConfig {
        duration: 15.0,
        ..predictive(0.15)
    };
    config.servo.prediction = None;
    let s = run(&config, Box::new(TruthDetector::default())).unwrap().summary;
    let t = s.convergence_time_s.unwrap_or(f64::INFINITY);
    assert!(s.crashed || t > 8.0 || s.min_wall_distance_m < 0.78, "{s:?}");
}

#[test]
fn jitter_and_drops_are_deterministic_per_seed() {
    let config = |seed| SimConfig {
        delay_jitter: 0.03,
        drop_rate: 0.1,
        channel_seed: seed,
        duration: 4.0,
        ..predictive(0.15)
    };
    let a = run(&config(7), Box::new(TruthDetector::default())).unwrap();
    let b = run(&config(7), Box::new(TruthDetector::default())).unwrap();
    let c = run(&config(8), Box::new(TruthDetector::default())).unwrap();
    // Debug strings: NaN fields (hover frames) compare equal there.
    assert_eq!(format!("{:?}", a.records), format!("{:?}", b.records));
    assert_eq!(a.summary.frames_dropped, b.summary.frames_dropped);
    assert_ne!(format!("{:?}", a.records), format!("{:?}", c.records));
    // About a tenth of the 120 frames dropped.
    let dropped = a.summary.frames_dropped;
    assert!((4..=25).contains(&dropped), "{dropped} dropped");
    assert_eq!(a.records.len() + dropped, 120);
}

#[test]
fn a_parallel_sweep_equals_a_serial_one() {
    let base = SimConfig {
        delay_jitter: 0.02,
        drop_rate: 0.05,
        duration: 10.0,
        ..predictive(0.1)
    };
    let bases: Vec<SimConfig> = [WorldKind::Ideal, WorldKind::Clutter]
        .into_iter()
        .map(|world| SimConfig { world, ..base.clone() })
        .collect();
    let make = |seed: u64| -> Result<BoxedDetector, SimError> { Ok(Box::new(TruthDetector::new(0.3, false, seed))) };
    let dist = StartDistribution::default();
    let serial = sweep_worlds(&bases, &dist, 5, 11, 1, &make).unwrap();
    let parallel = sweep_worlds(&bases, &dist, 5, 11, 3, &make).unwrap();
    let json = |v: &[(
        deep_ibvs::sim::sweep::SweepSummary,
        Vec<deep_ibvs::sim::sweep::SweepRun>,
    )]| {
        v.iter()
            .map(|(s, runs)| {
                let mut runs: Vec<_> = runs.iter().map(|r| r.summary.clone()).collect();
                for r in &mut runs {
                    r.wall_clock_s = 0.0;
                    r.real_time_factor = 0.0;
                }
                serde_json::to_string(&(s, runs)).unwrap()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(json(&serial), json(&parallel));
    for (s, runs) in &serial {
        assert_eq!(runs.len(), 5);
        assert_eq!(s.successes, 5, "{s:?}");
        assert!(s.p95_convergence_time_s >= s.median_convergence_time_s);
    }
}
