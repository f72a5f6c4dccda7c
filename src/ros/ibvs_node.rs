//! `ibvs_node`: bebop/image_raw -> bebop/cmd_vel, with ~state and
//! ~debug_image. A thin shell: [`ServoCore`] does the work.
//!
//! Safety, in order of precedence:
//! - every command comes from [`ServoCore::step`], which saturates it and
//!   returns the zero twist (hover) on any failure;
//! - a callback that panicked anyway publishes hover;
//! - the watchdog publishes hover at `~watchdog_rate` while no image has
//!   arrived for `~frame_timeout` (wall time, not /clock);
//! - SIGINT/SIGTERM publish hover before the node leaves.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rosrust_msg::deep_ibvs::ServoState;
use rosrust_msg::geometry_msgs::Twist;
use rosrust_msg::nav_msgs::Odometry;
use rosrust_msg::sensor_msgs::{CameraInfo, Image};
use rosrust_msg::std_msgs::Header;

use super::{camera_from_info, draw_servo_overlay, private_params, raw_image, secs, servo_state, twist};
use crate::servo::{FrameWatchdog, Measured, ServoCore, ServoParams, ServoStatus, ServoStep};

/// Odometry older than this is not used, s.
const ODOM_MAX_AGE: Duration = Duration::from_millis(500);

struct Shared {
    core: Option<ServoCore>,
    /// Why `core` is missing (bad parameters, missing model).
    fault: String,
    watchdog: FrameWatchdog,
    odom: Option<(Measured, Instant)>,
    /// Last header seen, for the watchdog's states.
    frame_id: String,
}

struct Publishers {
    cmd: rosrust::Publisher<Twist>,
    state: rosrust::Publisher<ServoState>,
    debug: Option<rosrust::Publisher<Image>>,
}

impl Publishers {
    fn hover(&self, step: &ServoStep, frame_id: &str) {
        let header = Header {
            stamp: rosrust::now(),
            frame_id: frame_id.to_string(),
            ..Default::default()
        };
        if let Err(e) = self.cmd.send(twist(&[0.0; 4])) {
            rosrust::ros_err_throttle!(1.0, "cannot publish cmd_vel: {e}");
        }
        let _ = self.state.send(servo_state(step, header, f64::NAN));
    }
}

fn measured(shared: &Shared, now: Instant) -> Measured {
    match shared.odom {
        Some((m, at)) if now.saturating_duration_since(at) <= ODOM_MAX_AGE => m,
        _ => Measured::default(),
    }
}

fn on_image(shared: &Mutex<Shared>, pubs: &Publishers, msg: &Image) {
    let arrived = Instant::now();
    let age = secs(&rosrust::now()) - secs(&msg.header.stamp);
    let mut guard = match shared.lock() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    };
    let shared = &mut *guard;
    shared.watchdog.frame_arrived(arrived);
    shared.frame_id = msg.header.frame_id.clone();
    let m = measured(shared, arrived);
    let stamp = secs(&msg.header.stamp);
    let step = match shared.core.as_mut() {
        None => ServoStep::hover(
            stamp,
            ServoStatus::NoCameraInfo,
            shared.fault.clone(),
            &[nalgebra::Point2::origin(); 4],
        ),
        Some(core) => match raw_image(msg) {
            Ok(raw) => core.step(&raw, stamp, &m),
            Err(e) => core.hover(stamp, ServoStatus::BadImage, e.to_string()),
        },
    };
    if let Err(e) = pubs.cmd.send(twist(&step.command)) {
        rosrust::ros_err_throttle!(1.0, "cannot publish cmd_vel: {e}");
    }
    match step.status {
        ServoStatus::BadImage => {
            rosrust::ros_err_throttle!(1.0, "bad image, hovering: {}", step.status_text);
        }
        ServoStatus::TargetLost => {
            rosrust::ros_warn_throttle!(1.0, "target lost, hovering: {}", step.status_text);
        }
        ServoStatus::LawError => {
            rosrust::ros_warn_throttle!(1.0, "law failed, hovering: {}", step.status_text);
        }
        _ => {}
    }
    if step.stamp_went_back {
        rosrust::ros_warn_throttle!(
            5.0,
            "image stamps went backwards (a bag on loop?): carrying on from this frame"
        );
    }
    let _ = pubs.state.send(servo_state(&step, msg.header.clone(), age));
    if let Some(debug) = &pubs.debug {
        if debug.subscriber_count() > 0 {
            if let Ok(raw) = raw_image(msg) {
                publish_debug(debug, msg, &raw, &step);
            }
        }
    }
}

fn publish_debug(
    debug: &rosrust::Publisher<Image>,
    msg: &Image,
    raw: &crate::perception::preprocess::RawImage<'_>,
    step: &ServoStep,
) {
    let mut rgb = opencv::core::Mat::default();
    if crate::perception::preprocess::Preprocessor::to_rgb(raw, &mut rgb).is_err() {
        return;
    }
    use opencv::prelude::*;
    let Ok(bytes) = rgb.data_bytes() else { return };
    let mut data = bytes.to_vec();
    draw_servo_overlay(&mut data, raw.width, raw.height, step);
    let _ = debug.send(Image {
        header: msg.header.clone(),
        height: raw.height,
        width: raw.width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: raw.width * 3,
        data,
    });
}

fn on_camera_info(shared: &Mutex<Shared>, msg: &CameraInfo) {
    let mut guard = match shared.lock() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    };
    let Some(core) = guard.core.as_mut() else { return };
    match core.set_camera(camera_from_info(msg)) {
        Ok(true) => {
            rosrust::ros_info!("intrinsics from camera_info: {:?}", core.camera());
        }
        Ok(false) => {}
        Err(e) => {
            rosrust::ros_err_throttle!(5.0, "camera_info rejected, keeping the last intrinsics: {e}");
        }
    }
}

fn on_odom(shared: &Mutex<Shared>, msg: &Odometry) {
    let q = &msg.pose.pose.orientation;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
    let (roll, pitch, _) = q.euler_angles();
    // Odometry twist is in the child (body) frame; the heading frame is the
    // body frame levelled, which for small tilts is the same.
    let v = &msg.twist.twist.linear;
    let m = Measured {
        roll,
        pitch,
        velocity: Some([v.x, v.y]),
    };
    if [roll, pitch, v.x, v.y].iter().all(|x| x.is_finite()) {
        if let Ok(mut g) = shared.lock() {
            g.odom = Some((m, Instant::now()));
        }
    }
}

/// Runs the node until SIGINT/SIGTERM or the master shuts it down.
pub fn main() -> i32 {
    if let Err(e) = rosrust::try_init_with_options("ibvs_node", false) {
        eprintln!("ibvs_node: cannot reach the ROS master: {e}");
        return 1;
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        if let Err(e) = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)) {
            rosrust::ros_warn!("no SIGINT handler ({e}): hover on exit is not guaranteed");
        }
    }
    let (params, unknown) = match ServoParams::from_json_map(private_params()) {
        Ok(p) => p,
        Err(e) => {
            rosrust::ros_err!("{e}; using the defaults");
            (ServoParams::default(), Vec::new())
        }
    };
    for key in unknown {
        rosrust::ros_warn!("unknown parameter ~{key} (ignored)");
    }
    let (core, fault) = match params.to_config().and_then(ServoCore::new) {
        Ok(core) => {
            rosrust::ros_info!(
                "servo ready: detector {:?}, model {}, gain {:?}, convention {:?}",
                core.config().detector,
                core.config().model.display(),
                core.config().law.gain,
                core.config().convention
            );
            (Some(core), String::new())
        }
        Err(e) => {
            rosrust::ros_err!("servo cannot start, hovering: {e}");
            (None, format!("servo cannot start: {e}"))
        }
    };
    let shared = Arc::new(Mutex::new(Shared {
        core,
        fault,
        watchdog: FrameWatchdog::new(params.frame_timeout.max(0.01)),
        odom: None,
        frame_id: String::new(),
    }));
    let pubs = match (|| -> Result<Publishers, rosrust::error::Error> {
        Ok(Publishers {
            cmd: rosrust::publish("bebop/cmd_vel", 1)?,
            state: rosrust::publish("~state", 10)?,
            debug: if params.publish_debug_image {
                Some(rosrust::publish("~debug_image", 1)?)
            } else {
                None
            },
        })
    })() {
        Ok(p) => Arc::new(p),
        Err(e) => {
            eprintln!("ibvs_node: cannot advertise: {e}");
            return 1;
        }
    };
    let image_sub = {
        let (shared, pubs) = (shared.clone(), pubs.clone());
        rosrust::subscribe("bebop/image_raw", 1, move |msg: Image| {
            if catch_unwind(AssertUnwindSafe(|| on_image(&shared, &pubs, &msg))).is_err() {
                let _ = pubs.cmd.send(twist(&[0.0; 4]));
                rosrust::ros_err!("image callback panicked: hover published");
            }
        })
    };
    let info_sub = {
        let shared = shared.clone();
        rosrust::subscribe("bebop/camera_info", 1, move |msg: CameraInfo| {
            let _ = catch_unwind(AssertUnwindSafe(|| on_camera_info(&shared, &msg)));
        })
    };
    let odom_sub = if params.use_odom {
        let shared = shared.clone();
        Some(rosrust::subscribe("bebop/odom", 1, move |msg: Odometry| {
            let _ = catch_unwind(AssertUnwindSafe(|| on_odom(&shared, &msg)));
        }))
    } else {
        None
    };
    let (image_sub, info_sub) = match (image_sub, info_sub) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => {
            eprintln!("ibvs_node: cannot subscribe: {e}");
            return 1;
        }
    };
    let period = Duration::from_secs_f64(1.0 / params.watchdog_rate.clamp(10.0, 1000.0));
    while rosrust::is_ok() && !stop.load(Ordering::SeqCst) {
        std::thread::sleep(period);
        let now = Instant::now();
        let (expired, step, frame_id) = {
            let g = match shared.lock() {
                Ok(g) => g,
                Err(poisoned) => poisoned.into_inner(),
            };
            let (stamp, text) = (secs(&rosrust::now()), "no image within ~frame_timeout");
            let step = match &g.core {
                Some(core) => core.hover(stamp, ServoStatus::NoFrame, text),
                None => ServoStep::hover(stamp, ServoStatus::NoFrame, text, &[nalgebra::Point2::origin(); 4]),
            };
            (g.watchdog.expired(now), step, g.frame_id.clone())
        };
        if expired {
            rosrust::ros_warn_throttle!(2.0, "no image for {:?}: hovering", params.frame_timeout);
            pubs.hover(&step, &frame_id);
        }
    }
    // Stop image processing first, so no late command follows the hover.
    drop(image_sub);
    drop(info_sub);
    drop(odom_sub);
    for _ in 0..3 {
        let _ = pubs.cmd.send(twist(&[0.0; 4]));
        std::thread::sleep(Duration::from_millis(20));
    }
    rosrust::ros_info!("ibvs_node: shutting down after publishing hover");
    std::thread::sleep(Duration::from_millis(50));
    rosrust::shutdown();
    0
}
