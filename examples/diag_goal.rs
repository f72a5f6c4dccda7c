use deep_ibvs::perception::cnn::{CnnConfig, CnnDetector};
use deep_ibvs::perception::{CornerDetector, Frame};
use deep_ibvs::plant::render::render;
use deep_ibvs::plant::world::{World, WorldKind};
use deep_ibvs::sim::{ground_truth, Pose4, SimConfig};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind = *WorldKind::ALL.iter().find(|k| k.as_str() == args[1]).unwrap();
    let cfg = SimConfig::default();
    let world = World::with_seed(kind, cfg.world_seed);
    let mut det = CnnDetector::load(CnnConfig::default()).unwrap();
    let mut img = deep_ibvs::image::RgbImage::new(cfg.camera.width, cfg.camera.height);
    let mut pose = Pose4::paper_goal();
    if args.len() > 3 {
        pose.position[0] = args[2].parse().unwrap();
        pose.position[1] = args[3].parse().unwrap();
    }
    let w_t_c = pose.camera_pose(&cfg.law.camera_mount);
    for k in 0..10 {
        let t = k as f64 * 1.7;
        let gt = ground_truth(&world, &cfg.camera, &w_t_c, t);
        render(&world, &cfg.camera, &w_t_c, t, &mut img).unwrap();
        if k == 0 {
            img.save_png(std::path::Path::new(&format!("/tmp/goal_{}.png", args[1])))
                .unwrap();
        }
        let f = Frame {
            stamp: t,
            image: Some(&img),
            ground_truth: Some(&gt),
        };
        match det.detect(&f) {
            Ok(d) => {
                let errs: Vec<String> = (0..4)
                    .map(|i| format!("{:5.1}", (d.corners[i] - gt.corners[i]).norm()))
                    .collect();
                let conf: Vec<String> = d.confidence.iter().map(|c| format!("{:.2}", c)).collect();
                println!(
                    "t={t:4.1} err={:?} conf={:?} det={:?} gt={:?}",
                    errs,
                    conf,
                    d.corners.iter().map(|p| (p.x.round(), p.y.round())).collect::<Vec<_>>(),
                    gt.corners
                        .iter()
                        .map(|p| (p.x.round(), p.y.round()))
                        .collect::<Vec<_>>()
                );
            }
            Err(e) => println!("t={t:4.1} vis={:?} {e}", gt.visible),
        }
    }
}
