//! The "target present" check against the shipped print: the true corners
//! of rendered views in every world pass, and frames without the target
//! (noise, uniform, gradients, walls, the clutter world's look-alike
//! poster) do not, whatever four corners a detector claims there.

use deep_ibvs::ibvs::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::preprocess::RawImage;
use deep_ibvs::perception::verify::{default_template_path, PrintTemplate, VerifyConfig};
use deep_ibvs::plant::render::render;
use deep_ibvs::plant::world::{World, WorldKind};
use deep_ibvs::sim::sweep::{random_start, StartDistribution};
use deep_ibvs::sim::{ground_truth, SimConfig};
use nalgebra::Point2;
use rand::{Rng, SeedableRng};

fn template() -> PrintTemplate {
    PrintTemplate::load(&default_template_path(), VerifyConfig::default()).unwrap()
}

#[test]
fn the_shipped_print_is_the_procedural_print() {
    let shipped = image::open(default_template_path()).unwrap().to_rgb8();
    let generated = deep_ibvs::plant::texture::target_texture();
    assert_eq!((shipped.width(), shipped.height()), (generated.width, generated.height));
    assert!(
        shipped.as_raw() == &generated.data,
        "models/target_print.png is stale: run `deep_ibvs print`"
    );
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn true_corners_pass_in_every_world_and_frames_without_the_target_do_not() {
    let t = template();
    let camera = PinholeCamera::paper();
    let mount = CameraMount::default();
    let mut img = RgbImage::new(camera.width, camera.height);
    let mut present = Vec::new();
    let mut absent = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for world in WorldKind::ALL {
        let config = SimConfig {
            world,
            ..SimConfig::default()
        };
        let w = World::new(world);
        for seed in 0..12u64 {
            let pose = random_start(&config, &StartDistribution::default(), 100 + seed).unwrap();
            let w_t_c = pose.camera_pose(&mount);
            let time = seed as f64 * 1.7;
            render(&w, &camera, &w_t_c, time, &mut img).unwrap();
            let gt = ground_truth(&w, &camera, &w_t_c, time);
            let raw = RawImage::rgb8(img.width, img.height, &img.data);
            present.push((world, t.check(&raw, &gt.corners)));
            // The same frame with the corners somewhere else: a poster, the
            // wall, a shifted or turned quadrilateral.
            let dx = rng.gen_range(60.0..200.0) * if rng.gen() { 1.0 } else { -1.0 };
            let shifted = gt.corners.map(|c| Point2::new(c.x + dx, c.y));
            let turned = [gt.corners[2], gt.corners[3], gt.corners[0], gt.corners[1]];
            absent.push(("shifted", t.check(&raw, &shifted)));
            absent.push(("half-turned", t.check(&raw, &turned)));
        }
    }
    // Frames that hold no target at all, with the quadrilaterals the
    // network tends to report (near the image centre, target-sized).
    for k in 0..150 {
        let (w, h) = (640usize, 480usize);
        let data: Vec<u8> = match k % 5 {
            0 => (0..w * h * 3).map(|_| rng.gen()).collect(),
            1 => vec![rng.gen(); w * h * 3],
            2 => (0..w * h * 3).map(|i| ((i / 3 % w) * 255 / w) as u8).collect(),
            3 => (0..w * h * 3).map(|i| ((i / 3 / w + i / 3 % w) % 256) as u8).collect(),
            _ => (0..w * h * 3)
                .map(|i| {
                    if (i / 3 / 40 + i / 3 % w / 40) % 2 == 0 {
                        30
                    } else {
                        220
                    }
                })
                .collect(),
        };
        let (cx, cy, s) = (
            rng.gen_range(150.0..490.0),
            rng.gen_range(120.0..360.0),
            rng.gen_range(40.0..150.0),
        );
        let quad =
            [(-1.5, -1.0), (1.5, -1.0), (1.5, 1.0), (-1.5, 1.0)].map(|(a, b)| Point2::new(cx + a * s, cy + b * s));
        absent.push(("no target", t.check(&RawImage::rgb8(640, 480, &data), &quad)));
    }
    let mut good: Vec<f64> = present.iter().map(|(_, v)| v.score).collect();
    let mut bad: Vec<f64> = absent.iter().map(|(_, v)| v.score).collect();
    let (min_good, p05_good) = (percentile(&mut good, 0.0), percentile(&mut good, 0.05));
    let max_bad = percentile(&mut bad, 1.0);
    println!(
        "print scores: target present ({} views) min {min_good:.3} p5 {p05_good:.3}; absent ({}) max {max_bad:.3} (before the turn check); threshold {}",
        good.len(),
        bad.len(),
        t.min_score()
    );
    for (world, v) in &present {
        assert!(v.passes(), "{world}: the true corners fail {v:?}");
    }
    for (what, v) in &absent {
        assert!(!v.passes(), "{what}: passes {v:?}");
    }
}
