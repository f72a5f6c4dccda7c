//! `plant_node`: the simulated Bebop 2 and its world, standing in for
//! Gazebo. Subscribes to bebop/cmd_vel (either convention); publishes
//! bebop/image_raw (rgb8, stamped at capture), bebop/camera_info,
//! bebop/odom, /tf, ~path and ~target (for rviz), and /clock when
//! /use_sim_time is set. bebop/reset puts the drone back at its start.
//!
//! The physics runs in simulated time, paced to the wall clock by
//! `~real_time_factor`; a command older than the onboard timeout (0.2 s)
//! makes the simulated drone hover, as the real driver does.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use rosrust_msg::geometry_msgs::{PoseStamped, Twist};
use rosrust_msg::nav_msgs::{Odometry, Path};
use rosrust_msg::rosgraph_msgs::Clock;
use rosrust_msg::sensor_msgs::Image;
use rosrust_msg::std_msgs::{ColorRGBA, Empty, Header};
use rosrust_msg::tf2_msgs::TFMessage;
use rosrust_msg::visualization_msgs::Marker;
use serde::{Deserialize, Serialize};

use super::{camera_info, pose, private_params, time_from_secs, transform_stamped, twist_fields, wall_secs};
use crate::ibvs::{CameraMount, PinholeCamera};
use crate::image::RgbImage;
use crate::plant::controller::{BodyCommand, CommandConvention, OnboardLimits};
use crate::plant::dynamics::{QuadParams, QuadState};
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
}

impl Default for PlantParams {
    /// The paper's experiment: ideal world, drone hovering at
    /// (-1, -2.5, 1.5) facing the wall, 30 Hz camera, velocity convention,
    /// real time.
    fn default() -> Self {
        let start = crate::sim::Pose4::paper_start();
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
        Ok(PlantSetup {
            world: World::with_seed(*kind, self.world_seed),
            convention,
            frame_period: 1.0 / positive("frame_rate", self.frame_rate)?,
            physics_dt: 1.0 / positive("physics_rate", self.physics_rate)?,
            real_time_factor: positive("real_time_factor", self.real_time_factor)?,
            start: QuadState::hovering_at(Vector3::new(x, y, z), yaw),
        })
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

fn run(params: &PlantParams, setup: &PlantSetup, sim_time: bool) -> Result<(), rosrust::error::Error> {
    let camera = PinholeCamera::paper();
    let mount = CameraMount::default();
    let renderer = Renderer::new(RenderConfig {
        camera,
        ..RenderConfig::default()
    });
    let make_plant = || {
        Plant::new(
            QuadParams::default(),
            OnboardLimits::default(),
            setup.world.clone(),
            setup.start,
        )
        .with_camera_mount(mount)
    };
    let plant = Arc::new(Mutex::new(make_plant()));
    let latest_cmd: Arc<Mutex<Option<BodyCommand>>> = Arc::new(Mutex::new(None));
    let reset = Arc::new(AtomicBool::new(false));

    let image_pub = rosrust::publish::<Image>("bebop/image_raw", 2)?;
    let info_pub = rosrust::publish("bebop/camera_info", 2)?;
    let odom_pub = rosrust::publish::<Odometry>("bebop/odom", 10)?;
    let tf_pub = rosrust::publish::<TFMessage>("/tf", 10)?;
    let path_pub = rosrust::publish::<Path>("~path", 1)?;
    let target_pub = rosrust::publish::<Marker>("~target", 1)?;
    let clock_pub = if sim_time {
        Some(rosrust::publish::<Clock>("/clock", 10)?)
    } else {
        None
    };
    let _cmd_sub = {
        let latest = latest_cmd.clone();
        rosrust::subscribe("bebop/cmd_vel", 1, move |msg: Twist| {
            let [vx, vy, vz, wz] = twist_fields(&msg);
            if let Ok(mut c) = latest.lock() {
                *c = Some(BodyCommand::new(vx, vy, vz, wz));
            }
        })?
    };
    let _reset_sub = {
        let reset = reset.clone();
        rosrust::subscribe("bebop/reset", 1, move |_: Empty| reset.store(true, Ordering::SeqCst))?
    };
    let mut image = RgbImage::new(camera.width, camera.height);
    let mut path = Path::default();
    let wall_start = Instant::now();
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
        let mut p = match plant.lock() {
            Ok(p) => p,
            Err(poisoned) => poisoned.into_inner(),
        };
        if reset.swap(false, Ordering::SeqCst) {
            sim_offset += p.time();
            *p = make_plant();
            next_frame = 0.0;
            path.poses.clear();
            crashed_reported = false;
            rosrust::ros_info!("plant_node: reset to the start pose");
        }
        if let Some(cmd) = latest_cmd.lock().ok().and_then(|mut c| c.take()) {
            p.command(cmd, setup.convention);
        }
        let t = p.time();
        let stamp_secs = if sim_time { sim_offset + t } else { wall_secs() };
        let stamp = time_from_secs(stamp_secs);
        if let Some(clock) = &clock_pub {
            let _ = clock.send(Clock { clock: stamp });
        }
        if t + 1e-9 >= next_frame {
            next_frame += setup.frame_period;
            let w_t_c = p.camera_pose_world();
            if renderer.render(p.world(), &w_t_c, t, &mut image).is_ok() {
                let msg = Image {
                    header: header(stamp, &params.camera_frame),
                    height: image.height,
                    width: image.width,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: image.width * 3,
                    data: image.data.clone(),
                };
                let _ = image_pub.send(msg);
                let _ = info_pub.send(camera_info(&camera, header(stamp, &params.camera_frame)));
            }
            let state = *p.state();
            let body = p.body_pose_world();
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
            let _ = odom_pub.send(odom);
            let _ = tf_pub.send(TFMessage {
                transforms: vec![
                    transform_stamped(&body, header(stamp, &params.odom_frame), &params.base_frame),
                    transform_stamped(
                        &mount.body_from_camera(),
                        header(stamp, &params.base_frame),
                        &params.camera_frame,
                    ),
                ],
            });
            path.header = header(stamp, &params.odom_frame);
            path.poses.push(PoseStamped {
                header: header(stamp, &params.odom_frame),
                pose: pose(&body),
            });
            if path.poses.len() > 3000 {
                path.poses.drain(..1000);
            }
            let _ = path_pub.send(path.clone());
            let _ = target_pub.send(target_marker(p.world(), header(stamp, &params.odom_frame)));
            if p.crashed() && !crashed_reported {
                crashed_reported = true;
                rosrust::ros_err!("plant_node: the drone crashed at {:?}", p.crash_position());
            }
        }
        let _ = p.step(setup.physics_dt);
        let sim_now = p.time() + sim_offset;
        drop(p);
        // Pace the simulation to the wall clock.
        let due = Duration::from_secs_f64(sim_now / setup.real_time_factor);
        let elapsed = wall_start.elapsed();
        if due > elapsed {
            std::thread::sleep(due - elapsed);
        }
    }
    Ok(())
}

fn target_marker(world: &World, header: Header) -> Marker {
    let target = &world.target;
    let mut m = Marker {
        header,
        ns: "target".into(),
        id: 0,
        type_: Marker::CUBE as i32,
        action: Marker::ADD as i32,
        ..Default::default()
    };
    m.pose.position.x = target.center.x;
    m.pose.position.y = target.center.y;
    m.pose.position.z = target.center.z;
    m.pose.orientation.w = 1.0;
    m.scale.x = target.width;
    m.scale.y = 0.005;
    m.scale.z = target.height;
    m.color = ColorRGBA {
        r: 0.9,
        g: 0.6,
        b: 0.1,
        a: 1.0,
    };
    m
}
