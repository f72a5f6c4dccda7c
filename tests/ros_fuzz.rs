//! ibvs_node under hostile input on a real rosmaster: bursts of thousands
//! of Image, CompressedImage, CameraInfo and Odometry messages that lie
//! (sizes, steps, encodings, intrinsics, NaN odometry, corrupt JPEGs,
//! uniform and noise frames), with good frames of the target between the
//! bursts. The publishers and subscribers are rosrust, in this process.
//!
//! It asserts what the drone needs: the nodes stay up, every cmd_vel is
//! finite and within the saturation limits, every state of a hostile frame
//! is hover with a zero command, no non-zero cmd_vel arrives while only
//! hostile messages are being sent, and the servo flies again on the good
//! frames after every burst.

mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::Master;
use deep_ibvs::ibvs::Pose4;
use deep_ibvs::image::RgbImage;
use deep_ibvs::perception::compressed::encode_jpeg;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rosrust_msg::geometry_msgs::Twist;
use rosrust_msg::nav_msgs::Odometry;
use rosrust_msg::sensor_msgs::{CameraInfo, CompressedImage, Image};
use rosrust_msg::std_msgs::Header;

/// Stamps of hostile frames start here, those of good frames at GOOD_T0:
/// a state's header says which kind of frame it answers.
const HOSTILE_T0: f64 = 1000.0;
const GOOD_T0: f64 = 5000.0;
const BURSTS: usize = 5;
const HOSTILE_PER_BURST: usize = 2100;
const GOOD_PER_GAP: usize = 30;

fn header(t: f64) -> Header {
    Header {
        stamp: rosrust::Time::from_nanos((t * 1e9) as i64),
        frame_id: "camera_optical".into(),
        ..Default::default()
    }
}

fn start_view() -> RgbImage {
    common::view(Pose4::paper_start())
}

fn good_image(img: &RgbImage, t: f64) -> Image {
    Image {
        header: header(t),
        height: img.height,
        width: img.width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: img.width * 3,
        data: img.data.clone(),
    }
}

/// One lying or useless Image: mostly small (lying headers), some full
/// frames that are uniform or noise.
fn hostile_image(rng: &mut ChaCha8Rng, t: f64) -> Image {
    let mut msg = Image {
        header: header(t),
        height: 480,
        width: 640,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 1920,
        data: vec![0; rng.gen_range(0..4096)],
    };
    match rng.gen_range(0..10) {
        0 => msg.width = u32::MAX,
        1 => {
            msg.width = 16384;
            msg.height = 16384;
            msg.step = 16384 * 3;
        }
        2 => msg.encoding = ["yuv422", "", "rgb16", "bayer_rggb8", "32FC1", "\u{1F600}"][rng.gen_range(0..6)].into(),
        3 => msg.step = rng.gen(),
        4 => msg.step = 1919,
        5 | 6 => {
            let level = [0u8, 255, 128, 3][rng.gen_range(0..4)];
            msg.data = vec![level; 640 * 480 * 3];
        }
        7 => msg.data = (0..640 * 480 * 3).map(|_| rng.gen()).collect(),
        8 => {
            // One byte more than step * height.
            msg.data = vec![90; 640 * 480 * 3 + 1];
        }
        _ => {
            msg.height = 0;
            msg.width = 0;
        }
    }
    msg
}

fn hostile_compressed(rng: &mut ChaCha8Rng, t: f64, jpeg: &[u8], small_jpeg: &[u8]) -> CompressedImage {
    let data = match rng.gen_range(0..5) {
        0 => (0..rng.gen_range(0..3000)).map(|_| rng.gen()).collect(),
        1 => jpeg[..rng.gen_range(0..jpeg.len() / 2)].to_vec(),
        2 => small_jpeg.to_vec(),
        3 => {
            let mut j = jpeg.to_vec();
            for _ in 0..20 {
                let i = rng.gen_range(0..j.len());
                j[i] = rng.gen();
            }
            // Corrupting a JPEG can leave a valid, garbled image: make the
            // header claim another size so that it is surely hostile.
            if let Some(i) = j.windows(2).position(|w| w == [0xFF, 0xC0]) {
                if i + 8 < j.len() {
                    j[i + 5] = 0x7F;
                    j[i + 7] = 0x7F;
                }
            }
            j
        }
        _ => Vec::new(),
    };
    CompressedImage {
        header: header(t),
        format: "rgb8; jpeg compressed bgr8".into(),
        data,
    }
}

fn hostile_info(rng: &mut ChaCha8Rng) -> CameraInfo {
    let bad = [f64::NAN, f64::INFINITY, -f64::INFINITY, 0.0, -462.0, 1e300][rng.gen_range(0..6)];
    let (fx, cx) = if rng.gen() { (bad, 320.0) } else { (462.137, bad) };
    CameraInfo {
        header: header(0.0),
        width: [u32::MAX, 0, 640, 1][rng.gen_range(0..4)],
        height: [u32::MAX, 0, 480][rng.gen_range(0..3)],
        distortion_model: ["plumb_bob", "fisheye", ""][rng.gen_range(0..3)].into(),
        D: vec![bad; rng.gen_range(0..9)],
        K: [fx, 0.0, cx, 0.0, fx, 240.0, 0.0, 0.0, 1.0],
        P: [bad; 12],
        ..Default::default()
    }
}

fn hostile_odom(rng: &mut ChaCha8Rng) -> Odometry {
    let mut o = Odometry::default();
    let bad = [f64::NAN, f64::INFINITY, 1e308, -1e308][rng.gen_range(0..4)];
    o.pose.pose.orientation.w = if rng.gen() { bad } else { 0.0 };
    o.twist.twist.linear.x = bad;
    o
}

#[derive(Debug, Clone)]
struct Seen {
    at: Instant,
    fields: [f64; 4],
}

#[derive(Debug, Clone)]
struct State {
    stamp: f64,
    status: u8,
    command: [f64; 4],
}

fn fields(t: &Twist) -> [f64; 4] {
    [t.linear.x, t.linear.y, t.linear.z, t.angular.z]
}

/// What the two nodes published, by namespace ("" or "/z").
#[derive(Default)]
struct Recorded {
    cmds: Mutex<Vec<(String, Seen)>>,
    states: Mutex<Vec<(String, State)>>,
}

fn record(recorded: &Arc<Recorded>) -> Vec<rosrust::Subscriber> {
    let mut subs = Vec::new();
    for ns in ["", "/z"] {
        let (r, name) = (recorded.clone(), ns.to_string());
        let on_cmd = move |t: Twist| {
            let seen = Seen {
                at: Instant::now(),
                fields: fields(&t),
            };
            r.cmds.lock().unwrap().push((name.clone(), seen));
        };
        subs.push(rosrust::subscribe(&format!("{ns}/bebop/cmd_vel"), 1000, on_cmd).unwrap());
        let (r, name) = (recorded.clone(), ns.to_string());
        let on_state = move |m: rosrust_msg::deep_ibvs::ServoState| {
            let state = State {
                stamp: m.header.stamp.sec as f64 + m.header.stamp.nsec as f64 * 1e-9,
                status: m.status,
                command: fields(&m.command),
            };
            r.states.lock().unwrap().push((name.clone(), state));
        };
        subs.push(rosrust::subscribe(&format!("{ns}/ibvs_node/state"), 1000, on_state).unwrap());
    }
    subs
}

struct Publishers {
    image: rosrust::Publisher<Image>,
    jpeg: rosrust::Publisher<CompressedImage>,
    info: [rosrust::Publisher<CameraInfo>; 2],
    odom: [rosrust::Publisher<Odometry>; 2],
}

impl Publishers {
    /// Advertises, then waits (with a deadline) until both nodes are
    /// connected to everything.
    fn connect() -> Self {
        let p = Publishers {
            image: rosrust::publish("/bebop/image_raw", 100).unwrap(),
            jpeg: rosrust::publish("/z/bebop/image_raw/compressed", 100).unwrap(),
            info: [
                rosrust::publish("/bebop/camera_info", 100).unwrap(),
                rosrust::publish("/z/bebop/camera_info", 100).unwrap(),
            ],
            odom: [
                rosrust::publish("/bebop/odom", 100).unwrap(),
                rosrust::publish("/z/bebop/odom", 100).unwrap(),
            ],
        };
        let deadline = Instant::now() + Duration::from_secs(20);
        while !(p.image.subscriber_count() > 0
            && p.jpeg.subscriber_count() > 0
            && p.info.iter().all(|x| x.subscriber_count() > 0)
            && p.odom.iter().all(|x| x.subscriber_count() > 0))
        {
            assert!(Instant::now() < deadline, "the nodes did not subscribe");
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }
}

/// The script: hostile bursts, each followed by a second of good frames.
struct Script {
    rng: ChaCha8Rng,
    img: RgbImage,
    jpeg: Vec<u8>,
    small_jpeg: Vec<u8>,
    t_hostile: f64,
    t_good: f64,
    sent: usize,
    hostile_sent: usize,
    /// Wall-time windows in which only hostile messages were sent, after
    /// the last good frame's answer had time to arrive.
    hostile_windows: Vec<(Instant, Instant)>,
    /// Stamp ranges of the good frames after each burst.
    good_ranges: Vec<(f64, f64)>,
}

impl Script {
    fn new() -> Self {
        let img = start_view();
        Script {
            rng: ChaCha8Rng::seed_from_u64(7),
            jpeg: encode_jpeg(&img.data, img.width, img.height, 90).unwrap(),
            small_jpeg: encode_jpeg(&img.data[..64 * 48 * 3], 64, 48, 90).unwrap(),
            img,
            t_hostile: HOSTILE_T0,
            t_good: GOOD_T0,
            sent: 0,
            hostile_sent: 0,
            hostile_windows: Vec::new(),
            good_ranges: Vec::new(),
        }
    }

    fn burst(&mut self, p: &Publishers) {
        let start = Instant::now();
        for i in 0..HOSTILE_PER_BURST {
            self.t_hostile += 0.001;
            let (rng, t) = (&mut self.rng, self.t_hostile);
            match i % 4 {
                0 => p.image.send(hostile_image(rng, t)).unwrap(),
                1 => p
                    .jpeg
                    .send(hostile_compressed(rng, t, &self.jpeg, &self.small_jpeg))
                    .unwrap(),
                2 => p.info[rng.gen_range(0..2)].send(hostile_info(rng)).unwrap(),
                _ => p.odom[rng.gen_range(0..2)].send(hostile_odom(rng)).unwrap(),
            }
            self.sent += 1;
            self.hostile_sent += 1;
            if i % 64 == 0 {
                // Let the nodes breathe: the point is bad content, not a flood.
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        self.hostile_windows
            .push((start + Duration::from_millis(150), Instant::now()));
    }

    /// Good frames at 30 Hz, raw and compressed: both servos must fly again.
    fn good_frames(&mut self, p: &Publishers) {
        let from = self.t_good;
        for _ in 0..GOOD_PER_GAP {
            self.t_good += 1.0 / 30.0;
            p.image.send(good_image(&self.img, self.t_good)).unwrap();
            let compressed = CompressedImage {
                header: header(self.t_good),
                format: "rgb8; jpeg compressed bgr8".into(),
                data: self.jpeg.clone(),
            };
            p.jpeg.send(compressed).unwrap();
            self.sent += 2;
            std::thread::sleep(Duration::from_millis(33));
        }
        std::thread::sleep(Duration::from_millis(200));
        self.good_ranges.push((from, self.t_good));
    }
}

/// Every command finite and within the saturation (0.5 m/s horizontal,
/// 0.5 m/s vertical, 0.8 rad/s yaw; the velocity convention), and only
/// hover while only hostile messages arrive.
fn check_commands(cmds: &[(String, Seen)], hostile_windows: &[(Instant, Instant)]) {
    for (ns, c) in cmds {
        let [vx, vy, vz, wz] = c.fields;
        assert!(c.fields.iter().all(|v| v.is_finite()), "{ns}: {c:?}");
        assert!((vx * vx + vy * vy).sqrt() <= 0.5 + 1e-9 && vz.abs() <= 0.5 + 1e-9 && wz.abs() <= 0.8 + 1e-9);
    }
    for (from, to) in hostile_windows {
        let moving: Vec<_> = cmds
            .iter()
            .filter(|(_, c)| c.at >= *from && c.at <= *to && c.fields != [0.0; 4])
            .collect();
        assert!(moving.is_empty(), "non-zero cmd_vel during a hostile burst: {moving:?}");
    }
}

/// Every answer to a hostile frame is hover, and both servos fly again on
/// the good frames after every burst. Returns the hostile answers' count.
fn check_states(states: &[(String, State)], good_ranges: &[(f64, f64)]) -> usize {
    let hostile: Vec<_> = states
        .iter()
        .filter(|(_, s)| (HOSTILE_T0..GOOD_T0).contains(&s.stamp))
        .collect();
    assert!(hostile.len() > 500, "only {} hostile frames answered", hostile.len());
    for (ns, s) in &hostile {
        assert!(
            s.status >= 2 && s.command == [0.0; 4],
            "{ns}: hostile frame answered {s:?}"
        );
    }
    for (from, to) in good_ranges {
        for ns in ["", "/z"] {
            let flying = states
                .iter()
                .filter(|(n, s)| n == ns && s.stamp > *from && s.stamp <= *to + 1e-6 && s.status <= 1)
                .filter(|(_, s)| s.command[0] > 0.05)
                .count();
            assert!(
                flying >= GOOD_PER_GAP / 2,
                "{ns}: only {flying} good frames servoed after a burst"
            );
        }
    }
    hostile.len()
}

#[test]
fn hostile_bursts_get_hover_and_good_frames_fly_again() {
    let master = Master::start("fuzz");
    // Two servos: the raw stream in the root namespace, the compressed
    // stream in `z`, both with odometry.
    let raw_node = master.spawn("ibvs_raw", master.ibvs_node(&[("use_odom", "true")]));
    let mut cmd = master.ibvs_node(&[("use_odom", "true"), ("image_transport", "compressed")]);
    cmd.arg("__ns:=z");
    let z_node = master.spawn("ibvs_z", cmd);
    master.wait_for_publisher("/bebop/cmd_vel", Duration::from_secs(20));
    master.wait_for_publisher("/z/bebop/cmd_vel", Duration::from_secs(20));
    std::env::set_var("ROS_MASTER_URI", format!("http://127.0.0.1:{}", master.port));
    std::env::set_var("ROS_HOSTNAME", "127.0.0.1");
    rosrust::try_init_with_options("fuzzer", false).expect("rosrust init");

    let recorded = Arc::new(Recorded::default());
    let subs = record(&recorded);
    let publishers = Publishers::connect();
    let mut script = Script::new();
    for _ in 0..BURSTS {
        script.burst(&publishers);
        script.good_frames(&publishers);
    }
    std::thread::sleep(Duration::from_millis(300));
    drop(subs);

    assert!(
        master.alive(raw_node),
        "ibvs_node (raw) died:\n{}",
        master.log("ibvs_raw")
    );
    assert!(
        master.alive(z_node),
        "ibvs_node (compressed) died:\n{}",
        master.log("ibvs_z")
    );
    assert!(
        script.hostile_sent >= 10_000,
        "{} hostile messages",
        script.hostile_sent
    );
    let cmds = recorded.cmds.lock().unwrap().clone();
    let states = recorded.states.lock().unwrap().clone();
    check_commands(&cmds, &script.hostile_windows);
    let hostile_answered = check_states(&states, &script.good_ranges);
    // (The watchdog's states carry the wall clock, far above both ranges.)
    let good_answered = states
        .iter()
        .filter(|(_, s)| (GOOD_T0..GOOD_T0 + 1000.0).contains(&s.stamp))
        .count();
    println!(
        "fuzz: {} messages sent ({} hostile), {} cmd_vel received ({} non-zero), {hostile_answered} hostile frames answered (all hover), {good_answered} good frames answered",
        script.sent,
        script.hostile_sent,
        cmds.len(),
        cmds.iter().filter(|(_, c)| c.fields != [0.0; 4]).count(),
    );
}
