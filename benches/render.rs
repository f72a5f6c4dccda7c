//! Render time of one 640x480 frame per world, from the paper's start pose
//! and from its goal pose (the camera must keep up with 30 Hz on one core).

use std::f64::consts::FRAC_PI_2;
use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use deep_ibvs::ibvs::camera::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::plant::{render, QuadState, World, WorldKind};
use nalgebra::{Isometry3, Translation3, Vector3};

fn camera_pose(position: Vector3<f64>) -> Isometry3<f64> {
    let s = QuadState::hovering_at(position, FRAC_PI_2);
    Isometry3::from_parts(Translation3::from(s.position), s.attitude) * CameraMount::default().body_from_camera()
}

fn bench_render(c: &mut Criterion) {
    let camera = PinholeCamera::paper();
    let poses = [
        ("start", camera_pose(Vector3::new(-1.0, -2.5, 1.5))),
        ("goal", camera_pose(Vector3::new(0.0, -0.8, 1.0))),
    ];
    let mut out = RgbImage::new(camera.width, camera.height);
    for kind in WorldKind::ALL {
        let world = World::new(kind);
        for (name, pose) in &poses {
            c.bench_function(&format!("render_{kind}_{name}"), |b| {
                b.iter(|| {
                    let r = render(black_box(&world), &camera, black_box(pose), black_box(4.0), &mut out);
                    black_box(r.is_ok());
                })
            });
        }
    }
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
