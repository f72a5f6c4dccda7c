//! `plant_node`: the simulated Bebop 2 and its world, standing in for
//! Gazebo. Subscribes to bebop/cmd_vel (either convention); publishes
//! bebop/image_raw (rgb8, stamped at capture), bebop/camera_info,
//! bebop/odom, /tf, ~path and ~target (for rviz), and /clock when
//! /use_sim_time is set. bebop/reset puts the drone back at its start.
//! bebop/takeoff and bebop/land (std_msgs/Empty) fly the automatic climb
//! and descent of bebop_autonomy's driver ([`crate::plant::Flight`]); with
//! `~start_landed` the drone starts on the floor and ignores cmd_vel until
//! it has taken off, so launch files written for the real driver run here.
//!
//! The physics runs in simulated time, paced to the wall clock by
//! `~real_time_factor`; a command older than the onboard timeout (0.2 s)
//! makes the simulated drone hover, as the real driver does.

use std::ops::RangeInclusive;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use rosrust_msg::geometry_msgs::{PoseStamped, Twist};
use rosrust_msg::nav_msgs::{Odometry, Path};
use rosrust_msg::rosgraph_msgs::Clock;
use rosrust_msg::sensor_msgs::{CameraInfo, Image};
use rosrust_msg::std_msgs::{ColorRGBA, Empty, Header};
use rosrust_msg::tf2_msgs::TFMessage;
use rosrust_msg::visualization_msgs::Marker;
use serde::{Deserialize, Serialize};

use super::{camera_info, pose, private_params, time_from_secs, transform_stamped, twist_fields, wall_secs};
use crate::ibvs::{CameraMount, PinholeCamera};
use crate::image::RgbImage;
use crate::plant::controller::{BodyCommand, CommandConvention, OnboardLimits};
use crate::plant::dynamics::{QuadParams, QuadState};
use crate::plant::flight::{Flight, FlightConfig, FlightPhase};
use crate::plant::render::{RenderConfig, Renderer};
use crate::plant::world::{World, WorldKind};
use crate::plant::Plant;

/// Private parameters of `plant_node`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlantParams {
    /// ideal, occlusion, illumination, markers, clutter or background.
    pub world: String,
    pub world_seed: u64,
    /// Convention of the incoming cmd_vel: velocity or bebop.
    pub convention: String,
    pub frame_rate: f64,
    pub physics_rate: f64,
    /// Simulated seconds per wall second (1 = real time).
    pub real_time_factor: f64,
    /// Start pose x, y, z, yaw (the paper's by default).
    pub start_pose: Vec<f64>,
    /// TF frames of the odometry, the body and the camera (optical).
    pub odom_frame: String,
    pub base_frame: String,
    pub camera_frame: String,
    /// Start on the floor below the start pose, motors off, ignoring
    /// cmd_vel until bebop/takeoff (which climbs to the start pose's
    /// height), as the real drone does; false: start hovering there.
    pub start_landed: bool,
}

impl Default for PlantParams {
    /// The paper's experiment: ideal world, drone hovering at
    /// (-1, -2.5, 1.5) facing the wall, 30 Hz camera, velocity convention,
    /// real time.
    fn default() -> Self {
        let start = crate::ibvs::Pose4::paper_start();
        Self {
            world: "ideal".into(),
            world_seed: 0,
            convention: "velocity".into(),
            frame_rate: 30.0,
            physics_rate: 200.0,
            real_time_factor: 1.0,
            start_pose: vec![start.position[0], start.position[1], start.position[2], start.yaw],
            odom_frame: "odom".into(),
            base_frame: "base_link".into(),
            camera_frame: "camera_optical".into(),
            start_landed: false,
        }
    }
}

/// What the plant node runs, checked.
#[derive(Debug, Clone)]
pub struct PlantSetup {
    pub world: World,
    pub convention: CommandConvention,
    pub frame_period: f64,
    pub physics_dt: f64,
    pub real_time_factor: f64,
    pub start: QuadState,
    /// The takeoff/land state machine at the start (Landed with
    /// `~start_landed`, else Flying).
    pub flight: Flight,
}

impl PlantParams {
    pub fn to_setup(&self) -> Result<PlantSetup, String> {
        let kind = WorldKind::ALL
            .iter()
            .find(|k| k.as_str() == self.world)
            .ok_or_else(|| {
                format!(
                    "~world '{}': expected one of ideal, occlusion, illumination, markers, clutter, background",
                    self.world
                )
            })?;
        let convention = match self.convention.as_str() {
            "velocity" => CommandConvention::Velocity,
            "bebop" => CommandConvention::Bebop,
            other => return Err(format!("~convention '{other}': expected velocity or bebop")),
        };
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(format!("~{name} must be > 0, got {v}"))
            }
        };
        let [x, y, z, yaw]: [f64; 4] = self
            .start_pose
            .as_slice()
            .try_into()
            .map_err(|_| "~start_pose needs x, y, z, yaw".to_string())?;
        if ![x, y, z, yaw].iter().all(|v| v.is_finite()) {
            return Err("~start_pose must be finite".into());
        }
        let phase = if self.start_landed {
            FlightPhase::Landed
        } else {
            FlightPhase::Flying
        };
        let flight = Flight::new(FlightConfig::for_plant(&QuadParams::default(), z), phase)
            .map_err(|e| format!("~start_pose's height: {e}"))?;
        Ok(PlantSetup {
            world: World::with_seed(*kind, self.world_seed),
            convention,
            frame_period: 1.0 / positive("frame_rate", self.frame_rate)?,
            physics_dt: 1.0 / positive("physics_rate", self.physics_rate)?,
            real_time_factor: real_time_factor(self.real_time_factor)?,
            start: QuadState::hovering_at(Vector3::new(x, y, flight.start_height()), yaw),
            flight,
        })
    }
}

/// The accepted `~real_time_factor`s: slower than 1/100 or faster than 100x
/// real time is a typo, and would make the pacing's wall times absurd.
pub const REAL_TIME_FACTOR_RANGE: RangeInclusive<f64> = 0.01..=100.0;

/// Checks `~real_time_factor` against [`REAL_TIME_FACTOR_RANGE`] (NaN fails).
fn real_time_factor(v: f64) -> Result<f64, String> {
    if REAL_TIME_FACTOR_RANGE.contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "~real_time_factor must be in [{}, {}], got {v}",
            REAL_TIME_FACTOR_RANGE.start(),
            REAL_TIME_FACTOR_RANGE.end()
        ))
    }
}

fn header(stamp: rosrust::Time, frame: &str) -> Header {
    Header {
        stamp,
        frame_id: frame.into(),
        ..Default::default()
    }
}

/// Runs the node until SIGINT/SIGTERM or the master shuts it down.
pub fn main() -> i32 {
    if let Err(e) = rosrust::try_init("plant_node") {
        eprintln!("plant_node: cannot reach the ROS master: {e}");
        return 1;
    }
    let params: PlantParams = match serde_json::from_value(serde_json::Value::Object(private_params())) {
        Ok(p) => p,
        Err(e) => {
            rosrust::ros_err!("plant_node parameters: {e}");
            return 2;
        }
    };
    let setup = match params.to_setup() {
        Ok(s) => s,
        Err(e) => {
            rosrust::ros_err!("plant_node: {e}");
            return 2;
        }
    };
    let sim_time = rosrust::param("/use_sim_time")
        .and_then(|p| p.get::<bool>().ok())
        .unwrap_or(false);
    match run(&params, &setup, sim_time) {
        Ok(()) => 0,
        Err(e) => {
            rosrust::ros_err!("plant_node: {e}");
            1
        }
    }
}

/// The simulation loop: one physics step per tick, the camera frame's
/// messages every `frame_period` of simulated time, paced to the wall clock.
fn run(params: &PlantParams, setup: &PlantSetup, sim_time: bool) -> Result<(), rosrust::error::Error> {
    let camera = PinholeCamera::paper();
    let mount = CameraMount::default();
    let make_plant = || {
        Plant::new(
            QuadParams::default(),
            OnboardLimits::default(),
            setup.world.clone(),
            setup.start,
        )
        .with_camera_mount(mount)
    };
    let mut plant = make_plant();
    let mut flight = setup.flight.clone();
    let mut out = FrameOutput::new(params, camera, mount, Publishers::advertise(sim_time)?);
    let inbox = Inbox::default();
    let _subscribers = inbox.subscribe()?;
    let pacer = Pacer::start(setup.real_time_factor);
    let mut sim_offset = 0.0;
    let mut next_frame = 0.0;
    let mut crashed_reported = false;
    rosrust::ros_info!(
        "plant_node: world {}, convention {:?}, {} Hz camera, {}x real time{}",
        params.world,
        setup.convention,
        1.0 / setup.frame_period,
        setup.real_time_factor,
        if sim_time { ", publishing /clock" } else { "" }
    );
    while rosrust::is_ok() {
        if inbox.take_reset() {
            sim_offset += plant.time();
            plant = make_plant();
            flight = setup.flight.clone();
            next_frame = 0.0;
            out.path.poses.clear();
            crashed_reported = false;
            rosrust::ros_info!("plant_node: reset to the start pose");
        }
        if inbox.take_flag(&inbox.takeoff) {
            if flight.takeoff() {
                rosrust::ros_info!("plant_node: taking off to {} m", flight.config().takeoff_height);
            } else {
                rosrust::ros_info!("plant_node: takeoff ignored ({:?})", flight.phase());
            }
        }
        if inbox.take_flag(&inbox.land) {
            if flight.land() {
                rosrust::ros_info!("plant_node: landing");
            } else {
                rosrust::ros_info!("plant_node: land ignored ({:?})", flight.phase());
            }
        }
        // Taken every tick so that a command sent while landed or during
        // the climb is dropped, not flown once the drone is in the air.
        if let Some(cmd) = inbox.take_command() {
            if flight.accepts_commands() {
                plant.command(cmd, setup.convention);
            }
        }
        let phase = flight.phase();
        let t = plant.time();
        let stamp = time_from_secs(if sim_time { sim_offset + t } else { wall_secs() });
        out.publish_clock(stamp);
        if t + 1e-9 >= next_frame {
            next_frame += setup.frame_period;
            out.publish_frame(&plant, stamp);
            if plant.crashed() && !crashed_reported {
                crashed_reported = true;
                rosrust::ros_err!("plant_node: the drone crashed at {:?}", plant.crash_position());
            }
        }
        let _ = flight.step(&mut plant, setup.physics_dt);
        if flight.phase() != phase {
            rosrust::ros_info!(
                "plant_node: {:?} at z = {:.2} m",
                flight.phase(),
                plant.state().position.z
            );
        }
        pacer.wait_until(plant.time() + sim_offset);
    }
    Ok(())
}

/// The node's publishers.
struct Publishers {
    image: rosrust::Publisher<Image>,
    info: rosrust::Publisher<CameraInfo>,
    odom: rosrust::Publisher<Odometry>,
    tf: rosrust::Publisher<TFMessage>,
    path: rosrust::Publisher<Path>,
    target: rosrust::Publisher<Marker>,
    /// Only when /use_sim_time is set.
    clock: Option<rosrust::Publisher<Clock>>,
}

impl Publishers {
    fn advertise(sim_time: bool) -> Result<Self, rosrust::error::Error> {
        Ok(Self {
            image: rosrust::publish("bebop/image_raw", 2)?,
            info: rosrust::publish("bebop/camera_info", 2)?,
            odom: rosrust::publish("bebop/odom", 10)?,
            tf: rosrust::publish("/tf", 10)?,
            path: rosrust::publish("~path", 1)?,
            target: rosrust::publish("~target", 1)?,
            clock: if sim_time {
                Some(rosrust::publish("/clock", 10)?)
            } else {
                None
            },
        })
    }
}

/// What the subscriptions hand over to the simulation loop.
#[derive(Default)]
struct Inbox {
    /// The latest bebop/cmd_vel, not yet given to the plant.
    latest_cmd: Arc<Mutex<Option<BodyCommand>>>,
    /// Set by bebop/reset.
    reset: Arc<AtomicBool>,
    /// Set by bebop/takeoff and bebop/land.
    takeoff: Arc<AtomicBool>,
    land: Arc<AtomicBool>,
}

impl Inbox {
    /// Subscribes bebop/cmd_vel, bebop/reset, bebop/takeoff and
    /// bebop/land; the subscriptions last as long as the returned handles.
    fn subscribe(&self) -> Result<[rosrust::Subscriber; 4], rosrust::error::Error> {
        let latest = self.latest_cmd.clone();
        let cmd_sub = rosrust::subscribe("bebop/cmd_vel", 1, move |msg: Twist| {
            let [vx, vy, vz, wz] = twist_fields(&msg);
            if let Ok(mut c) = latest.lock() {
                *c = Some(BodyCommand::new(vx, vy, vz, wz));
            }
        })?;
        let reset = self.reset.clone();
        let reset_sub = rosrust::subscribe("bebop/reset", 1, move |_: Empty| reset.store(true, Ordering::SeqCst))?;
        let takeoff = self.takeoff.clone();
        let takeoff_sub = rosrust::subscribe("bebop/takeoff", 1, move |_: Empty| {
            takeoff.store(true, Ordering::SeqCst)
        })?;
        let land = self.land.clone();
        let land_sub = rosrust::subscribe("bebop/land", 1, move |_: Empty| land.store(true, Ordering::SeqCst))?;
        Ok([cmd_sub, reset_sub, takeoff_sub, land_sub])
    }

    /// The command received since the last call, if any.
    fn take_command(&self) -> Option<BodyCommand> {
        self.latest_cmd.lock().ok().and_then(|mut c| c.take())
    }

    /// Whether a reset was requested since the last call.
    fn take_reset(&self) -> bool {
        self.take_flag(&self.reset)
    }

    /// Whether `flag` (one of the inbox's) was set since the last call.
    fn take_flag(&self, flag: &AtomicBool) -> bool {
        flag.swap(false, Ordering::SeqCst)
    }
}

/// Everything published once per camera frame: the rendered image and its
/// camera_info, odometry, TF, and the rviz path and target.
struct FrameOutput<'a> {
    params: &'a PlantParams,
    camera: PinholeCamera,
    mount: CameraMount,
    renderer: Renderer,
    pubs: Publishers,
    /// The render buffer, reused from frame to frame.
    image: RgbImage,
    /// The flown path (the last 2000 to 3000 poses).
    path: Path,
}

impl<'a> FrameOutput<'a> {
    fn new(params: &'a PlantParams, camera: PinholeCamera, mount: CameraMount, pubs: Publishers) -> Self {
        Self {
            params,
            camera,
            mount,
            renderer: Renderer::new(RenderConfig {
                camera,
                ..RenderConfig::default()
            }),
            pubs,
            image: RgbImage::new(camera.width, camera.height),
            path: Path::default(),
        }
    }

    /// /clock, when simulated time is on.
    fn publish_clock(&self, stamp: rosrust::Time) {
        if let Some(clock) = &self.pubs.clock {
            let _ = clock.send(Clock { clock: stamp });
        }
    }

    /// All of one camera frame's messages, stamped `stamp`.
    fn publish_frame(&mut self, plant: &Plant, stamp: rosrust::Time) {
        self.publish_image(plant, stamp);
        self.publish_odom_and_tf(plant, stamp);
        self.publish_path_and_target(plant, stamp);
    }

    /// Renders the camera view and publishes it with its camera_info (both
    /// skipped if the render fails).
    fn publish_image(&mut self, plant: &Plant, stamp: rosrust::Time) {
        let w_t_c = plant.camera_pose_world();
        if self
            .renderer
            .render(plant.world(), &w_t_c, plant.time(), &mut self.image)
            .is_err()
        {
            return;
        }
        let frame = &self.params.camera_frame;
        let msg = Image {
            header: header(stamp, frame),
            height: self.image.height,
            width: self.image.width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: self.image.width * 3,
            data: self.image.data.clone(),
        };
        let _ = self.pubs.image.send(msg);
        let _ = self.pubs.info.send(camera_info(&self.camera, header(stamp, frame)));
    }

    /// bebop/odom (twist in the body frame) and the odom -> base -> camera
    /// transforms.
    fn publish_odom_and_tf(&self, plant: &Plant, stamp: rosrust::Time) {
        let params = self.params;
        let state = *plant.state();
        let body = plant.body_pose_world();
        let v = state.body_velocity();
        let w = state.angular_velocity;
        let mut odom = Odometry {
            header: header(stamp, &params.odom_frame),
            child_frame_id: params.base_frame.clone(),
            ..Default::default()
        };
        odom.pose.pose = pose(&body);
        odom.twist.twist.linear.x = v.x;
        odom.twist.twist.linear.y = v.y;
        odom.twist.twist.linear.z = v.z;
        odom.twist.twist.angular.x = w.x;
        odom.twist.twist.angular.y = w.y;
        odom.twist.twist.angular.z = w.z;
        let _ = self.pubs.odom.send(odom);
        let _ = self.pubs.tf.send(TFMessage {
            transforms: vec![
                transform_stamped(&body, header(stamp, &params.odom_frame), &params.base_frame),
                transform_stamped(
                    &self.mount.body_from_camera(),
                    header(stamp, &params.base_frame),
                    &params.camera_frame,
                ),
            ],
        });
    }

    /// ~path (the flown path, trimmed to its last poses) and ~target (the
    /// print's mesh and the wall, two markers).
    fn publish_path_and_target(&mut self, plant: &Plant, stamp: rosrust::Time) {
        let odom_frame = &self.params.odom_frame;
        self.path.header = header(stamp, odom_frame);
        self.path.poses.push(PoseStamped {
            header: header(stamp, odom_frame),
            pose: pose(&plant.body_pose_world()),
        });
        if self.path.poses.len() > 3000 {
            self.path.poses.drain(..1000);
        }
        let _ = self.pubs.path.send(self.path.clone());
        for marker in [target_marker, wall_marker] {
            let _ = self.pubs.target.send(marker(plant.world(), header(stamp, odom_frame)));
        }
    }
}

/// Paces the simulation to the wall clock.
struct Pacer {
    wall_start: Instant,
    real_time_factor: f64,
}

impl Pacer {
    /// Starts the wall clock now; `real_time_factor` is a validated one
    /// (see [`PlantParams::to_setup`]).
    fn start(real_time_factor: f64) -> Self {
        Self {
            wall_start: Instant::now(),
            real_time_factor,
        }
    }

    /// Sleeps until `sim_now` simulated seconds are due on the wall clock.
    fn wait_until(&self, sim_now: f64) {
        let due = wall_time_due(sim_now, self.real_time_factor);
        let elapsed = self.wall_start.elapsed();
        if due > elapsed {
            std::thread::sleep(due - elapsed);
        }
    }
}

/// The wall time at which `sim_secs` simulated seconds are due at
/// `real_time_factor`; zero (do not wait) when that is negative, not a
/// number or too large for a [`Duration`], so it never panics.
fn wall_time_due(sim_secs: f64, real_time_factor: f64) -> Duration {
    Duration::try_from_secs_f64(sim_secs / real_time_factor).unwrap_or(Duration::ZERO)
}

/// The mesh of the print for rviz: a unit square textured with
/// models/target_print.png (see the .dae), scaled to the target's size.
/// Resolved by rviz through the ROS package path, so it works from the
/// source, devel and install spaces alike.
pub const TARGET_MESH: &str = "package://deep_ibvs/models/target.dae";

/// How far the print's mesh stands in front of the wall's face, m: enough
/// that rviz's depth buffer does not mix the two.
const PRINT_STANDOFF: f64 = 0.003;

/// The target as rviz draws it: the print's mesh with its own texture
/// (`mesh_use_embedded_materials`, colour all zero so rviz does not tint it).
fn target_marker(world: &World, header: Header) -> Marker {
    let target = &world.target;
    let mut m = Marker {
        header,
        ns: "target".into(),
        id: 0,
        type_: Marker::MESH_RESOURCE as i32,
        action: Marker::ADD as i32,
        mesh_resource: TARGET_MESH.into(),
        mesh_use_embedded_materials: true,
        ..Default::default()
    };
    m.pose.position.x = target.center.x;
    m.pose.position.y = target.center.y - PRINT_STANDOFF;
    m.pose.position.z = target.center.z;
    m.pose.orientation.w = 1.0;
    m.scale.x = target.width;
    m.scale.y = 1.0;
    m.scale.z = target.height;
    m
}

/// The wall the target hangs on (its face is the plane y = 0, the drone
/// flies at y < 0): a slab as wide and high as the world's, 10 cm thick.
fn wall_marker(world: &World, header: Header) -> Marker {
    let wall = &world.wall;
    let thickness = 0.1;
    let mut m = Marker {
        header,
        ns: "wall".into(),
        id: 0,
        type_: Marker::CUBE as i32,
        action: Marker::ADD as i32,
        ..Default::default()
    };
    m.pose.position.y = thickness / 2.0;
    m.pose.position.z = wall.height / 2.0;
    m.pose.orientation.w = 1.0;
    m.scale.x = 2.0 * wall.half_width;
    m.scale.y = thickness;
    m.scale.z = wall.height;
    m.color = ColorRGBA {
        r: 0.62,
        g: 0.45,
        b: 0.38,
        a: 1.0,
    };
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_params_are_valid() {
        let setup = PlantParams::default().to_setup().unwrap();
        assert_eq!(setup.real_time_factor, 1.0);
    }

    #[test]
    fn bad_real_time_factor_is_rejected() {
        for bad in [0.0, 1e-300, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e9] {
            let params = PlantParams {
                real_time_factor: bad,
                ..PlantParams::default()
            };
            let err = params.to_setup().map(|_| ()).unwrap_err();
            assert!(err.contains("real_time_factor"), "{bad}: {err}");
        }
        for good in [0.01, 0.5, 1.0, 100.0] {
            let params = PlantParams {
                real_time_factor: good,
                ..PlantParams::default()
            };
            assert_eq!(params.to_setup().map(|s| s.real_time_factor), Ok(good));
        }
    }

    #[test]
    fn start_landed_starts_on_the_floor_below_the_start_pose() {
        let flying = PlantParams::default().to_setup().unwrap();
        assert_eq!(flying.flight.phase(), FlightPhase::Flying);
        assert_eq!(flying.start.position.z, 1.5);
        let landed = PlantParams {
            start_landed: true,
            ..PlantParams::default()
        }
        .to_setup()
        .unwrap();
        assert_eq!(landed.flight.phase(), FlightPhase::Landed);
        assert_eq!(landed.flight.config().takeoff_height, 1.5);
        assert_eq!(landed.start.position.z, landed.flight.config().ground_height);
        assert_eq!(landed.start.position.xy(), flying.start.position.xy());
        // A start pose on the floor leaves no height to take off to.
        let err = PlantParams {
            start_pose: vec![0.0, -2.0, 0.1, 0.0],
            ..PlantParams::default()
        }
        .to_setup()
        .map(|_| ())
        .unwrap_err();
        assert!(err.contains("start_pose") && err.contains("takeoff height"), "{err}");
    }

    /// The target's mesh is one rviz can load from this package: a
    /// package:// path to a file that is here and installed by
    /// CMakeLists.txt, whose texture is here too.
    #[test]
    fn target_marker_is_the_textured_print_mesh() {
        let world = World::new(WorldKind::Ideal);
        let m = target_marker(&world, Header::default());
        assert_eq!(m.type_, Marker::MESH_RESOURCE as i32);
        assert!(m.mesh_use_embedded_materials);
        assert_eq!((m.color.r, m.color.g, m.color.b, m.color.a), (0.0, 0.0, 0.0, 0.0));
        assert_eq!((m.scale.x, m.scale.z), (world.target.width, world.target.height));
        let relative = m.mesh_resource.strip_prefix("package://deep_ibvs/").unwrap();
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let dae = std::fs::read_to_string(root.join(relative)).unwrap();
        let texture = dae
            .split("<init_from>")
            .nth(1)
            .and_then(|t| t.split("</init_from>").next())
            .unwrap();
        assert_eq!(texture, "target_print.png");
        let print = root.join("models").join(texture);
        assert!(print.metadata().unwrap().len() > 10_000, "{}", print.display());
        let cmake = std::fs::read_to_string(root.join("CMakeLists.txt")).unwrap();
        for installed in [relative, "models/target_print.png"] {
            assert!(cmake.contains(installed), "CMakeLists.txt does not install {installed}");
        }
        // In front of the wall's face, which the wall marker starts at.
        let wall = wall_marker(&world, Header::default());
        assert!(m.pose.position.y < 0.0);
        assert!((wall.pose.position.y - wall.scale.y / 2.0).abs() < 1e-12);
        assert!(wall.scale.z >= world.target.center.z + world.target.height / 2.0);
    }

    #[test]
    fn wall_time_due_never_panics() {
        assert_eq!(wall_time_due(3.0, 2.0), Duration::from_secs_f64(1.5));
        for (sim, rtf) in [(1.0, 1e-300), (1e300, 0.01), (f64::NAN, 1.0), (-1.0, 1.0), (1.0, 0.0)] {
            assert_eq!(wall_time_due(sim, rtf), Duration::ZERO, "{sim} / {rtf}");
        }
    }
}
