//! Render time of one 640x480 frame per world, from the paper's start pose
//! and from its goal pose: criterion for the rasterizer (`render_<world>_
//! <pose>`, on the default threads), then a table of the rasterizer
//! against the reference ray caster (the renderer before it) measured in
//! the same run on 1 thread and on every core, and the simulator's speed
//! with a frame rendered at every camera tick (truth corners), with each
//! renderer.
//!
//! `cargo bench --bench render` (`-- --table` skips criterion).

use std::f64::consts::FRAC_PI_2;
use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, Criterion};
use deep_ibvs::ibvs::camera::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::truth::TruthDetector;
use deep_ibvs::plant::{render, QuadState, RenderConfig, Renderer, World, WorldKind};
use deep_ibvs::sim::{run, SimConfig};
use nalgebra::{Isometry3, Translation3, Vector3};

fn camera_pose(position: Vector3<f64>) -> Isometry3<f64> {
    let s = QuadState::hovering_at(position, FRAC_PI_2);
    Isometry3::from_parts(Translation3::from(s.position), s.attitude) * CameraMount::default().body_from_camera()
}

fn poses() -> [(&'static str, Isometry3<f64>); 2] {
    [
        ("start", camera_pose(Vector3::new(-1.0, -2.5, 1.5))),
        ("goal", camera_pose(Vector3::new(0.0, -0.8, 1.0))),
    ]
}

fn bench_render(c: &mut Criterion) {
    let camera = PinholeCamera::paper();
    let mut out = RgbImage::new(camera.width, camera.height);
    for kind in WorldKind::ALL {
        let world = World::new(kind);
        for (name, pose) in &poses() {
            c.bench_function(&format!("render_{kind}_{name}"), |b| {
                b.iter(|| {
                    let r = render(black_box(&world), &camera, black_box(pose), black_box(4.0), &mut out);
                    black_box(r.is_ok());
                })
            });
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(2));
    targets = bench_render
}

/// Median and best wall time of `f` over `n` runs, ms (on a shared
/// machine the best is the steadier figure).
fn time_ms(n: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[n / 2], t[0])
}

/// The rasterizer against the reference, same frames, same run.
fn table() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "\nrender one 640x480 frame, best of 15 (median in brackets), ms; ref = the ray caster before the rasterizer:"
    );
    println!(
        "{:<20} {:>16} {:>16} {:>5}   {:>16} {:>16} {:>5}",
        "world_pose", "ref 1 thread", "new 1 thread", "x", "ref all cores", "new all cores", "x"
    );
    let cfg = RenderConfig::default();
    let mut out = RgbImage::new(1, 1);
    let (mut log_single, mut log_all, mut count) = (0.0, 0.0, 0.0);
    for kind in WorldKind::ALL {
        let world = World::new(kind);
        for (name, pose) in &poses() {
            let mut time = |threads: usize, reference: bool| {
                let r = Renderer::new(cfg).with_threads(threads);
                time_ms(15, || {
                    let res = if reference {
                        r.render_reference(&world, pose, 4.0, &mut out)
                    } else {
                        r.render(&world, pose, 4.0, &mut out)
                    };
                    black_box(res.is_ok());
                })
            };
            let (r1, n1, ra, na) = (time(1, true), time(1, false), time(cores, true), time(cores, false));
            let cell = |(median, best): (f64, f64)| format!("{best:.2} ({median:.2})");
            println!(
                "{:<20} {:>16} {:>16} {:>5.1}   {:>16} {:>16} {:>5.1}",
                format!("{kind}_{name}"),
                cell(r1),
                cell(n1),
                r1.1 / n1.1,
                cell(ra),
                cell(na),
                ra.1 / na.1
            );
            let (r1, n1, ra, na) = (r1.1, n1.1, ra.1, na.1);
            log_single += (r1 / n1).ln();
            log_all += (ra / na).ln();
            count += 1.0;
        }
    }
    println!(
        "geometric mean speed-up: {:.1}x on 1 thread, {:.1}x on {cores} threads",
        (log_single / count).exp(),
        (log_all / count).exp()
    );
}

/// Simulated seconds per wall-clock second of the paper's run (ideal
/// world, 20 s, truth corners) rendering every frame, best of 3.
fn sim_speed() {
    println!("\nsimulator speed, rendering every frame (paper's start, ideal, 20 s simulated, best of 3):");
    println!("{:<34} {:>12} {:>14}", "renderer, threads", "wall (s)", "x real time");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for (name, renderer, threads) in [
        ("reference, all cores", "reference", cores),
        ("rasterizer, all cores", "raster", cores),
        ("reference, 1 thread", "reference", 1),
        ("rasterizer, 1 thread", "raster", 1),
    ] {
        std::env::set_var("DEEP_IBVS_RENDERER", renderer);
        std::env::set_var("DEEP_IBVS_RENDER_THREADS", threads.to_string());
        let config = SimConfig {
            duration: 20.0,
            always_render: true,
            ..SimConfig::default()
        };
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let start = Instant::now();
            let result = run(&config, Box::new(TruthDetector::default()));
            if result.is_ok() {
                best = best.min(start.elapsed().as_secs_f64());
            }
        }
        println!("{:<34} {:>12.3} {:>14.1}", name, best, 20.0 / best);
    }
    std::env::remove_var("DEEP_IBVS_RENDERER");
    std::env::remove_var("DEEP_IBVS_RENDER_THREADS");
}

/// `--profile WORLD POSE N`: N rasterized frames on one thread and
/// nothing else (for `perf`).
fn profile(args: &[String]) {
    let kind: WorldKind = args.first().and_then(|w| w.parse().ok()).unwrap_or(WorldKind::Ideal);
    let pose = poses()
        .into_iter()
        .find(|(n, _)| Some(*n) == args.get(1).map(String::as_str))
        .map_or_else(|| poses()[0].1, |(_, p)| p);
    let n: usize = args.get(2).and_then(|n| n.parse().ok()).unwrap_or(200);
    let world = World::new(kind);
    let r = Renderer::new(RenderConfig::default()).with_threads(1);
    let mut out = RgbImage::new(1, 1);
    let s = Instant::now();
    for _ in 0..n {
        black_box(r.render(&world, &pose, 4.0, &mut out).is_ok());
    }
    println!("{kind}: {:.3} ms per frame", s.elapsed().as_secs_f64() * 1e3 / n as f64);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--profile") {
        profile(&args[i + 1..]);
        return;
    }
    let table_only = args.iter().any(|a| a == "--table");
    if !table_only {
        benches();
        Criterion::default().configure_from_args().final_summary();
    }
    table();
    sim_speed();
}
