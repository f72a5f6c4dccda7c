//! `ibvs_node`: bebop/image_raw (or its compressed stream) -> bebop/cmd_vel,
//! with ~state and ~debug_image. A thin shell: [`ServoShell`] holds the
//! locking and the watchdog, [`crate::servo::ServoCore`] does the work.
//!
//! Safety, in order of precedence:
//! - every command comes from [`crate::servo::ServoCore::step`], which
//!   saturates it and returns the zero twist (hover) on any failure;
//! - parameters of the wrong type or value stop the servo (hover, status
//!   BAD_PARAMETER naming the parameter), never fall back to defaults;
//! - a callback that panicked anyway publishes hover;
//! - the watchdog publishes hover at `~watchdog_rate` while no frame has
//!   been answered for `~frame_timeout` (wall time, not /clock), whether
//!   no frame comes or one is stuck in processing;
//! - SIGINT/SIGTERM publish hover before the node leaves.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rosrust_msg::deep_ibvs::ServoState;
use rosrust_msg::geometry_msgs::Twist;
use rosrust_msg::nav_msgs::Odometry;
use rosrust_msg::sensor_msgs::{CameraInfo, CompressedImage, Image};
use rosrust_msg::std_msgs::Header;

use super::image_subscriber::{ImageSubscriber, Received, SubscribeError};
use super::shell::{Outputs, ServoShell};
use super::{calibration_from_info, debug_image, private_params, raw_image_view, secs, servo_state, twist};
use crate::perception::compressed::decode_compressed;
use crate::perception::Frame;
use crate::servo::params::{ImageTransport, NodeTiming};
use crate::servo::{Measured, ServoCore, ServoParams, ServoStatus, ServoStep};

struct Publishers {
    cmd: rosrust::Publisher<Twist>,
    state: rosrust::Publisher<ServoState>,
    debug: Option<rosrust::Publisher<Image>>,
}

/// The publishers with the header of the frame being answered.
struct FrameOutputs<'a> {
    pubs: &'a Publishers,
    header: Header,
}

impl Outputs for FrameOutputs<'_> {
    fn command(&self, fields: &[f64; 4]) {
        if let Err(e) = self.pubs.cmd.send(twist(fields)) {
            rosrust::ros_err_throttle!(1.0, "cannot publish cmd_vel: {e}");
        }
    }

    fn state(&self, step: &ServoStep, image_age: f64) {
        log_step(step);
        let _ = self.pubs.state.send(servo_state(step, self.header.clone(), image_age));
    }
}

fn log_step(step: &ServoStep) {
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
        ServoStatus::BadParameter => {
            rosrust::ros_err_throttle!(2.0, "servo not running, hovering: {}", step.status_text);
        }
        ServoStatus::NoFrame if step.status_text.starts_with("processing took") => {
            rosrust::ros_warn_throttle!(1.0, "{}", step.status_text);
        }
        _ => {}
    }
    if step.stamp_went_back {
        rosrust::ros_warn_throttle!(
            5.0,
            "image stamps went backwards (a bag on loop?): carrying on from this frame"
        );
    }
}

fn on_image(shell: &ServoShell, pubs: &Publishers, received: Received<'_>) {
    let now = rosrust::now();
    let msg = match received {
        Ok(msg) => msg,
        Err(e) => {
            // Bytes that are no sensor_msgs/Image: hover, saying why.
            let outputs = FrameOutputs {
                pubs,
                header: Header {
                    stamp: now,
                    ..Header::default()
                },
            };
            shell.on_frame(Err(e.to_string()), f64::NAN, &outputs);
            return;
        }
    };
    let stamp = rosrust::Time {
        sec: msg.stamp_sec,
        nsec: msg.stamp_nsec,
    };
    let age = secs(&now) - secs(&stamp);
    let frame = raw_image_view(&msg).map(|raw| Frame {
        stamp: secs(&stamp),
        image: Some(raw),
        ground_truth: None,
    });
    let header = Header {
        seq: msg.seq,
        stamp,
        frame_id: msg.frame_id.to_owned(),
    };
    let outputs = FrameOutputs { pubs, header };
    let step = shell.on_frame(frame.map_err(|e| e.to_string()), age, &outputs);
    // Only a frame the servo accepted is worth converting for rviz: a
    // rejected one may lie about its size (up to gigabytes).
    if let (Some(debug), true) = (&pubs.debug, step.status.is_servoing()) {
        if debug.subscriber_count() > 0 {
            if let Ok(raw) = raw_image_view(&msg) {
                publish_debug(debug, &outputs.header, &raw, &step);
            }
        }
    }
}

fn on_compressed(shell: &ServoShell, pubs: &Publishers, msg: &CompressedImage) {
    let age = secs(&rosrust::now()) - secs(&msg.header.stamp);
    let (w, h) = shell
        .with_servo(|s| (s.camera().width, s.camera().height))
        .unwrap_or((0, 0));
    let decoded = decode_compressed(&msg.data, w, h).map_err(|e| format!("{} ({})", e, msg.format));
    let frame = decoded.as_ref().map(|d| Frame {
        stamp: secs(&msg.header.stamp),
        image: Some(d.raw()),
        ground_truth: None,
    });
    let outputs = FrameOutputs {
        pubs,
        header: msg.header.clone(),
    };
    let step = shell.on_frame(frame.map_err(|e| e.clone()), age, &outputs);
    if let (Some(debug), true, Ok(d)) = (&pubs.debug, step.status.is_servoing(), &decoded) {
        if debug.subscriber_count() > 0 {
            publish_debug(debug, &msg.header, &d.raw(), &step);
        }
    }
}

fn publish_debug(
    debug: &rosrust::Publisher<Image>,
    header: &Header,
    raw: &crate::perception::preprocess::RawImage<'_>,
    step: &ServoStep,
) {
    if let Some(image) = debug_image(header, raw, step) {
        let _ = debug.send(image);
    }
}

fn on_camera_info(shell: &ServoShell, rectified: bool, msg: &CameraInfo) {
    let lens = match calibration_from_info(msg).lens(rectified) {
        Ok(lens) => lens,
        Err(e) => {
            rosrust::ros_err_throttle!(5.0, "camera_info rejected, keeping the last intrinsics: {e}");
            return;
        }
    };
    match shell.set_lens(lens) {
        Some(Ok(true)) => {
            rosrust::ros_info!("intrinsics from camera_info: {:?}", lens);
        }
        Some(Err(e)) => {
            rosrust::ros_err_throttle!(5.0, "camera_info rejected, keeping the last intrinsics: {e}");
        }
        _ => {}
    }
}

fn on_odom(shell: &ServoShell, msg: &Odometry) {
    let q = &msg.pose.pose.orientation;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
    let (roll, pitch, _) = q.euler_angles();
    // Odometry twist is in the child (body) frame; the heading frame is the
    // body frame levelled, which for small tilts is the same.
    let v = &msg.twist.twist.linear;
    shell.on_odom(
        Measured {
            roll,
            pitch,
            velocity: Some([v.x, v.y]),
            frame_age: None,
            own_time: None,
        },
        Instant::now(),
    );
}

/// The parameters, checked; any error stops the servo (with the reason)
/// rather than flying on defaults.
fn load_servo() -> (ServoParams, Result<ServoCore, (ServoStatus, String)>) {
    let params = match ServoParams::from_json_map(private_params()) {
        Ok((params, unknown)) => {
            for key in unknown {
                rosrust::ros_warn!("unknown parameter ~{key} (ignored)");
            }
            params
        }
        Err(e) => {
            rosrust::ros_err!("servo not started, hovering: {e}");
            return (ServoParams::default(), Err((ServoStatus::BadParameter, e.to_string())));
        }
    };
    let servo = params
        .timing()
        .and_then(|_| params.to_config())
        .and_then(ServoCore::new);
    match servo {
        Ok(core) => {
            let c = core.config();
            rosrust::ros_info!(
                "servo ready: detector {:?}, model {}, gain {:?}, convention {:?}, transport {:?}",
                c.detector,
                c.model.display(),
                c.law.gain,
                c.convention,
                params.image_transport
            );
            (params, Ok(core))
        }
        Err(e) => {
            rosrust::ros_err!("servo not started, hovering: {e}");
            (
                params,
                Err((ServoStatus::BadParameter, format!("servo not started: {e}"))),
            )
        }
    }
}

fn advertise(params: &ServoParams) -> Result<Publishers, rosrust::error::Error> {
    Ok(Publishers {
        cmd: rosrust::publish("bebop/cmd_vel", 1)?,
        state: rosrust::publish("~state", 10)?,
        debug: if params.publish_debug_image {
            Some(rosrust::publish("~debug_image", 1)?)
        } else {
            None
        },
    })
}

/// The node's subscriptions; dropping them stops image processing (the
/// raw image subscriber waits for a frame being answered).
struct Subscriptions {
    /// The raw image stream, read by [`ImageSubscriber`] (not rosrust).
    image: Option<ImageSubscriber>,
    ros: Vec<rosrust::Subscriber>,
}

#[derive(Debug, thiserror::Error)]
enum SubscriptionError {
    #[error(transparent)]
    Rosrust(#[from] rosrust::error::Error),
    #[error(transparent)]
    Image(#[from] SubscribeError),
}

/// Subscriptions live as long as the returned handles.
fn subscribe(
    params: &ServoParams,
    shell: &Arc<ServoShell>,
    pubs: &Arc<Publishers>,
) -> Result<Subscriptions, SubscriptionError> {
    let mut subs = Subscriptions {
        image: None,
        ros: Vec::new(),
    };
    let guard_hover = |pubs: &Publishers, what: &str| {
        let _ = pubs.cmd.send(twist(&[0.0; 4]));
        rosrust::ros_err!("{what} callback panicked: hover published");
    };
    let (s, p) = (shell.clone(), pubs.clone());
    match params.image_transport {
        ImageTransport::Raw => {
            let image = ImageSubscriber::subscribe("bebop/image_raw", move |received| {
                if catch_unwind(AssertUnwindSafe(|| on_image(&s, &p, received))).is_err() {
                    guard_hover(&p, "image");
                }
            })?;
            rosrust::ros_info!("images from {} (read by the node's own subscriber)", image.topic());
            subs.image = Some(image);
        }
        ImageTransport::Compressed => subs.ros.push(rosrust::subscribe(
            "bebop/image_raw/compressed",
            1,
            move |msg: CompressedImage| {
                if catch_unwind(AssertUnwindSafe(|| on_compressed(&s, &p, &msg))).is_err() {
                    guard_hover(&p, "compressed image");
                }
            },
        )?),
    }
    let (s, rectified) = (shell.clone(), params.rectified);
    subs.ros
        .push(rosrust::subscribe("bebop/camera_info", 1, move |msg: CameraInfo| {
            let _ = catch_unwind(AssertUnwindSafe(|| on_camera_info(&s, rectified, &msg)));
        })?);
    if params.use_odom {
        let s = shell.clone();
        subs.ros.push(rosrust::subscribe("bebop/odom", 1, move |msg: Odometry| {
            let _ = catch_unwind(AssertUnwindSafe(|| on_odom(&s, &msg)));
        })?);
    }
    Ok(subs)
}

/// The node's timing, or a safe one (70 ms, 50 Hz) when the parameters
/// are bad: the watchdog must run even then.
fn timing_or_safe(params: &ServoParams) -> NodeTiming {
    params.timing().unwrap_or_else(|_| {
        ServoParams::default().timing().unwrap_or(NodeTiming {
            frame_timeout: Duration::from_millis(70),
            watchdog_period: Duration::from_millis(20),
        })
    })
}

/// How often the node sets TCP_NODELAY on the connections opened since.
const NODELAY_PERIOD: Duration = Duration::from_millis(500);

fn set_nodelay() {
    if let Err(e) = crate::ros::nodelay::set_on_open_sockets() {
        rosrust::ros_warn_throttle!(60.0, "cannot set TCP_NODELAY on the node's sockets: {e}");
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
    let (params, servo) = load_servo();
    let shell = Arc::new(ServoShell::new(servo, timing_or_safe(&params)));
    let pubs = match advertise(&params) {
        Ok(p) => Arc::new(p),
        Err(e) => {
            eprintln!("ibvs_node: cannot advertise: {e}");
            return 1;
        }
    };
    let subs = match subscribe(&params, &shell, &pubs) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ibvs_node: cannot subscribe: {e}");
            return 1;
        }
    };
    let period = shell.timing().watchdog_period;
    let mut nodelay_at = Instant::now();
    set_nodelay();
    while rosrust::is_ok() && !stop.load(Ordering::SeqCst) {
        std::thread::sleep(period);
        // Subscribers that connected since (see `crate::ros::nodelay`).
        if nodelay_at.elapsed() >= NODELAY_PERIOD {
            nodelay_at = Instant::now();
            set_nodelay();
        }
        let now = rosrust::now();
        let outputs = FrameOutputs {
            pubs: &pubs,
            header: Header {
                stamp: now,
                ..Header::default()
            },
        };
        if shell.watchdog_tick(Instant::now(), secs(&now), &outputs) {
            rosrust::ros_warn_throttle!(
                2.0,
                "no frame answered within {:?}: hovering",
                shell.timing().frame_timeout
            );
        }
    }
    // Hover at once (stopping may wait on the master or on a frame being
    // answered), then stop image processing, so that no late command
    // follows the hover below.
    let _ = pubs.cmd.send(twist(&[0.0; 4]));
    drop(subs.image);
    drop(subs.ros);
    for _ in 0..3 {
        let _ = pubs.cmd.send(twist(&[0.0; 4]));
        std::thread::sleep(Duration::from_millis(20));
    }
    rosrust::ros_info!("ibvs_node: shutting down after publishing hover");
    std::thread::sleep(Duration::from_millis(50));
    rosrust::shutdown();
    0
}
