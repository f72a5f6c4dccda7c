//! A bag of image_transport's compressed stream replays: JPEG frames and a
//! camera_info published by rosrust on a real master, recorded by Debian's
//! `rosbag record`, then fed through `deep_ibvs replay` (in-process and the
//! command), which must servo on the good JPEGs exactly as on their decoded
//! pixels and answer the corrupt one with BAD_IMAGE.

mod common;

use std::time::{Duration, Instant};

use common::Master;
use deep_ibvs::ibvs::{PinholeCamera, Pose4};
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::compressed::{decode_compressed, encode_jpeg};
use deep_ibvs::perception::Frame;
use deep_ibvs::ros::bag::replay;
use deep_ibvs::servo::{Measured, ServoCore, ServoParams, ServoStatus};
use rosrust_msg::sensor_msgs::{CameraInfo, CompressedImage};
use rosrust_msg::std_msgs::Header;

const TOPIC: &str = "/bebop/image_raw/compressed";
const FRAMES: usize = 12;
const CORRUPT_AT: usize = 5;

fn start_view() -> RgbImage {
    common::view(Pose4::paper_start())
}

fn header(t: f64) -> Header {
    Header {
        stamp: rosrust::Time::from_nanos((t * 1e9) as i64),
        frame_id: "camera_optical".into(),
        ..Default::default()
    }
}

#[test]
fn a_recorded_compressed_stream_replays_through_the_servo() {
    let master = Master::start("compressed_bag");
    let bag = master.home.join("compressed.bag");
    let mut record = master.command("rosbag");
    record
        .args(["record", "-O"])
        .arg(&bag)
        .args([TOPIC, "/bebop/camera_info"]);
    let recorder = master.spawn("record", record);
    std::env::set_var("ROS_MASTER_URI", format!("http://127.0.0.1:{}", master.port));
    std::env::set_var("ROS_HOSTNAME", "127.0.0.1");
    rosrust::try_init_with_options("compressed_publisher", false).expect("rosrust init");
    let images = rosrust::publish::<CompressedImage>(TOPIC, 100).unwrap();
    let infos = rosrust::publish::<CameraInfo>("/bebop/camera_info", 10).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while images.subscriber_count() == 0 || infos.subscriber_count() == 0 {
        assert!(Instant::now() < deadline, "rosbag record did not subscribe");
        std::thread::sleep(Duration::from_millis(20));
    }
    let img = start_view();
    let jpeg = encode_jpeg(&img.data, img.width, img.height, 90).unwrap();
    infos
        .send(deep_ibvs::ros::camera_info(&PinholeCamera::paper(), header(10.0)))
        .unwrap();
    for i in 0..FRAMES {
        let data = if i == CORRUPT_AT {
            jpeg[..jpeg.len() / 2].to_vec()
        } else {
            jpeg.clone()
        };
        let msg = CompressedImage {
            header: header(10.0 + i as f64 / 30.0),
            format: "rgb8; jpeg compressed bgr8".into(),
            data,
        };
        images.send(msg).unwrap();
        std::thread::sleep(Duration::from_millis(33));
    }
    // rosbag record writes the index on SIGINT and then renames
    // BAG.active to BAG. The `rosbag` wrapper forwards the signal to the
    // record binary and exits at once (its handler re-raises
    // KeyboardInterrupt), so its exit does not mean the bag is written:
    // wait (with a deadline) for the rename itself.
    std::thread::sleep(Duration::from_millis(300));
    master.signal(recorder, "INT");
    let active = master.home.join("compressed.bag.active");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !bag.exists() || active.exists() {
        assert!(
            Instant::now() < deadline,
            "rosbag record did not close the bag:\n{}",
            master.log("record")
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    let params = ServoParams::default();
    let steps = replay(&bag, &params, TOPIC, "/bebop/camera_info").unwrap();
    assert_eq!(steps.len(), FRAMES, "every recorded frame answered");
    // The same JPEG decoded and stepped directly, through a fresh servo.
    let decoded = decode_compressed(&jpeg, img.width, img.height).unwrap();
    let mut direct = ServoCore::new(params.to_config().unwrap()).unwrap();
    let expected = direct.step(
        &Frame::rgb(0.0, &{
            let mut rgb = RgbImage::new(img.width, img.height);
            for (o, i) in rgb.data.chunks_mut(3).zip(decoded.data.chunks(3)) {
                o.copy_from_slice(&[i[2], i[1], i[0]]);
            }
            rgb
        }),
        &Measured::default(),
    );
    assert_eq!(expected.status, ServoStatus::Ok, "{}", expected.status_text);
    for (i, s) in steps.iter().enumerate() {
        if i == CORRUPT_AT {
            assert_eq!(s.status, ServoStatus::BadImage as u8, "the cut JPEG");
            assert_eq!(s.command, [0.0; 4]);
        } else {
            assert!(s.status <= 1, "frame {i}: status {}", s.status);
            if i == 0 {
                for k in 0..4 {
                    assert!(
                        (s.command[k] - expected.command[k]).abs() < 1e-9,
                        "{:?} vs {:?}",
                        s.command,
                        expected.command
                    );
                }
            }
        }
    }
    // And the command line reads the same bag.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_deep_ibvs"))
        .args(["replay", "--image-topic", TOPIC])
        .arg(&bag)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), FRAMES);
}
