//! Core benchmarks: the servo law (microseconds per evaluation), the depth
//! from the target's size, and the simulator's speed as a multiple of real
//! time (printed after criterion's table).

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, Criterion};
use deep_ibvs::ibvs::depth::corner_depths;
use deep_ibvs::ibvs::features::normalize_corners;
use deep_ibvs::ibvs::{DepthMode, InteractionKind, LawConfig, PinholeCamera, Reduction, ServoInput};
use deep_ibvs::perception::truth::TruthDetector;
use deep_ibvs::sim::{run, SimConfig};
use nalgebra::Point2;

fn input() -> ServoInput {
    let cam = PinholeCamera::paper();
    let current = normalize_corners(
        &cam,
        &[
            Point2::new(252.0, 86.0),
            Point2::new(331.0, 88.0),
            Point2::new(330.0, 140.0),
            Point2::new(251.0, 139.0),
        ],
    );
    let desired = normalize_corners(
        &cam,
        &[
            Point2::new(221.0, 174.0),
            Point2::new(419.0, 174.0),
            Point2::new(419.0, 306.0),
            Point2::new(221.0, 306.0),
        ],
    );
    ServoInput {
        current,
        desired,
        current_depths: [1.8; 4],
        desired_depths: [0.7; 4],
        roll: 0.02,
        pitch: -0.03,
    }
}

fn law(c: &mut Criterion) {
    let inp = input();
    for (name, cfg) in [
        ("law/least_squares_current", LawConfig::default()),
        (
            "law/least_squares_mean",
            LawConfig {
                interaction: InteractionKind::Mean,
                ..LawConfig::default()
            },
        ),
        (
            "law/virtual_camera",
            LawConfig {
                reduction: Reduction::VirtualCamera,
                ..LawConfig::default()
            },
        ),
    ] {
        c.bench_function(name, |b| b.iter(|| cfg.compute(black_box(&inp))));
    }
    let mode = DepthMode::TargetSize {
        width: 0.3,
        height: 0.2,
        fallback: 0.7,
    };
    c.bench_function("depth/target_size_pose", |b| {
        b.iter(|| corner_depths(black_box(&inp.current), &mode))
    });
}

criterion_group!(benches, law);

/// Simulated seconds per wall-clock second for the paper's run (truth
/// detector, no rendering) and for the same run rendering every frame.
fn sim_speed() {
    println!("\nsimulator speed (paper's start, ideal world, 20 s simulated):");
    println!("{:<34} {:>12} {:>16}", "mode", "wall (s)", "x real time");
    for (name, render) in [
        ("truth corners, no rendering", false),
        ("truth corners, render every frame", true),
    ] {
        let config = SimConfig {
            duration: 20.0,
            always_render: render,
            ..SimConfig::default()
        };
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let start = Instant::now();
            let result = run(&config, Box::new(TruthDetector::default()));
            let elapsed = start.elapsed().as_secs_f64();
            if result.is_ok() {
                best = best.min(elapsed);
            }
        }
        println!("{:<34} {:>12.3} {:>16.0}", name, best, 20.0 / best);
    }
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    sim_speed();
}
