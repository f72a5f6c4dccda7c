//! `deep_ibvs teach IMAGE`: an image of the desired view in, the YAML's
//! desired_corners out, close to where the target really is, with the rest
//! of the file (comments included) kept.

use std::process::Command;

use deep_ibvs::ibvs::Pose4;
use deep_ibvs::ibvs::{CameraMount, PinholeCamera};
use deep_ibvs::image::RgbImage;
use deep_ibvs::plant::render::render;
use deep_ibvs::plant::world::{World, WorldKind};
use deep_ibvs::servo::ServoParams;

#[test]
fn teach_writes_the_corners_of_the_shown_view_into_the_yaml() {
    let dir = std::env::temp_dir().join(format!("deep_ibvs_teach_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A desired view other than the default: 1.0 m from the wall, 10 cm left.
    let pose = Pose4 {
        position: [-0.1, -1.0, 1.05],
        yaw: std::f64::consts::FRAC_PI_2,
    };
    let camera = PinholeCamera::paper();
    let world = World::new(WorldKind::Ideal);
    let w_t_c = pose.camera_pose(&CameraMount::default());
    let mut img = RgbImage::new(camera.width, camera.height);
    render(&world, &camera, &w_t_c, 0.0, &mut img).unwrap();
    let image = dir.join("desired.png");
    img.save_png(&image).unwrap();
    let truth = world
        .target_corners_in_camera(&w_t_c)
        .map(|p| camera.project(&p).unwrap());

    let yaml = dir.join("ibvs.yaml");
    std::fs::copy(concat!(env!("CARGO_MANIFEST_DIR"), "/config/ibvs.yaml"), &yaml).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
        .arg("teach")
        .arg(&image)
        .arg("--config")
        .arg(&yaml)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(text.starts_with("# ibvs_node's private parameters"), "comments lost");
    let params = ServoParams::from_yaml(&text).unwrap();
    assert_eq!(params.desired_corners.len(), 8);
    for (i, t) in truth.iter().enumerate() {
        let (u, v) = (params.desired_corners[2 * i], params.desired_corners[2 * i + 1]);
        assert!(
            (u - t.x).abs() < 2.0 && (v - t.y).abs() < 2.0,
            "corner {i}: ({u}, {v}) vs {t:?}"
        );
    }
    // A blank image teaches nothing and leaves the file alone.
    let blank = dir.join("blank.png");
    RgbImage::new(camera.width, camera.height).save_png(&blank).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
        .arg("teach")
        .arg(&blank)
        .arg("--config")
        .arg(&yaml)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert_eq!(std::fs::read_to_string(&yaml).unwrap(), text);
    let _ = std::fs::remove_dir_all(&dir);
}
