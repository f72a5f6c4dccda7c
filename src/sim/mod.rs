//! The paper's closed-loop experiment in one process, on virtual time: the
//! plant flies, the camera fires at its frame rate, and [`ServoCore`] (the
//! same servo ibvs_node runs, around the truth, CNN or classical detector)
//! answers each frame with a command that reaches the plant after the
//! perception delay. Runs as fast as the CPU allows.

pub mod plots;
pub mod sweep;

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;

use nalgebra::{Isometry3, Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use thiserror::Error;

use crate::ibvs::features::{error_vector, normalize_corners};
use crate::ibvs::{Corners, IbvsError, OutputConvention, PinholeCamera, Pose4};
use crate::image::RgbImage;
use crate::perception::preprocess::RawImage;
use crate::perception::{CornerSource, Frame, GroundTruth};
use crate::plant::controller::{BodyCommand, CommandConvention, OnboardLimits};
use crate::plant::dynamics::{QuadParams, QuadState};
use crate::plant::world::{World, WorldKind};
use crate::plant::{Plant, StepOutcome};
use crate::plant::{RenderConfig, Renderer};
use crate::servo::{BoxedDetector, DesiredView, Measured, ServoConfig, ServoCore, ServoStatus, ServoStep};

#[derive(Debug, Error)]
pub enum SimError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Ibvs(#[from] IbvsError),
    #[error("rendering failed: {0}")]
    Render(String),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("plot: {0}")]
    Plot(String),
}

/// A drone hovering level at `pose`.
fn hovering_at(pose: &Pose4) -> QuadState {
    QuadState::hovering_at(Vector3::from(pose.position), pose.yaw)
}

/// Everything one run needs.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub world: WorldKind,
    /// Seed of the world's randomised details (0 = the canonical world).
    pub world_seed: u64,
    pub start: Pose4,
    /// Where the servo is to take the drone: the run sets the servo's
    /// desired view to the target seen from here, and its target to the
    /// world's.
    pub goal: Pose4,
    /// Simulated seconds.
    pub duration: f64,
    pub frame_rate: f64,
    /// Time from a frame's capture to its command reaching the drone, s:
    /// the fixed part of the video stream's delay (a Bebop 2 over WiFi:
    /// about 0.1-0.2 s).
    pub perception_delay: f64,
    /// Each frame's delay varies by up to this much either way (uniform),
    /// s. Frames keep their order: one that would overtake the previous
    /// one arrives with it.
    pub delay_jitter: f64,
    /// Share of the frames lost on the way (never seen by the servo; the
    /// drone keeps the last command until the autopilot's watchdog).
    pub drop_rate: f64,
    /// Seed of the jitter and the drops (deterministic per seed).
    pub channel_seed: u64,
    /// Use this fixed servo time per frame instead of the measured one
    /// when `measured_delay` is set, s (deterministic runs of a detector
    /// whose time is real).
    pub fixed_processing: Option<f64>,
    /// Add the servo's measured wall-clock time per frame to the delay
    /// (for detectors whose cost is real: CNN, classical).
    pub measured_delay: bool,
    /// Physics step between camera frames, s (the plant substeps further).
    pub physics_dt: f64,
    /// The servo that flies: the same configuration ibvs_node builds from
    /// its parameters (camera, law, depth, saturation, output convention,
    /// confidence gating, tracker).
    pub servo: ServoConfig,
    pub quad: QuadParams,
    pub onboard: OnboardLimits,
    /// Stop early once converged for this long (None: run the full duration).
    pub stop_after_converged_s: Option<f64>,
    /// Render every frame even when the detector does not need images.
    pub always_render: bool,
    /// Threads to render each frame on (`None`: every core, or
    /// `DEEP_IBVS_RENDER_THREADS`). A sweep that already flies a run per
    /// core renders each run's frames on its own thread.
    pub render_threads: Option<usize>,
}

impl Default for SimConfig {
    /// The paper's experiment: ideal world, start and goal of section IV,
    /// the servo of [`ServoConfig::paper`] (lambda = 0.1, depth from the
    /// target's known size, velocity convention), a 30 Hz camera and one
    /// frame of perception delay.
    fn default() -> Self {
        Self {
            world: WorldKind::Ideal,
            world_seed: 0,
            start: Pose4::paper_start(),
            goal: Pose4::paper_goal(),
            duration: 90.0,
            frame_rate: 30.0,
            perception_delay: 1.0 / 30.0,
            delay_jitter: 0.0,
            drop_rate: 0.0,
            channel_seed: 0,
            fixed_processing: None,
            measured_delay: false,
            physics_dt: 1.0 / 200.0,
            servo: ServoConfig::paper(),
            quad: QuadParams::default(),
            onboard: OnboardLimits::default(),
            stop_after_converged_s: None,
            always_render: false,
            render_threads: None,
        }
    }
}

/// What happened at one camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum FrameStatus {
    Ok,
    /// The detector found nothing usable: hover.
    Lost,
    /// The law rejected the input (degenerate, NaN): hover.
    LawError,
}

/// One row of the run's log, at a camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimRecord {
    pub time: f64,
    pub position: [f64; 3],
    /// Roll, pitch, yaw (rad).
    pub euler: [f64; 3],
    /// Commanded body twist (vx, vy, vz, wz), m/s and rad/s, after saturation.
    pub command: [f64; 4],
    /// Measured body-frame velocity and yaw rate.
    pub velocity: [f64; 4],
    /// Detected corners, pixels (NaN when lost).
    pub corners: [f64; 8],
    pub error_norm: f64,
    pub condition_number: f64,
    pub lambda: f64,
    pub status: FrameStatus,
    /// `||s_d - s||` of the true corners where the drone really is (NaN
    /// when a corner is behind the camera): where the drone is, whatever
    /// the detector saw.
    pub true_error_norm: f64,
    /// The servo's filtered `||e||` (NaN without prediction).
    pub estimated_error_norm: f64,
    /// Mean distance of the detected corners from the true ones, over the
    /// corners inside the image, px (NaN when lost or without a truth).
    /// Only the simulator knows it: it tells a detector's error in flight
    /// apart from the law's.
    pub corner_error_px: f64,
    /// What placed the corners (see [`ServoStep::source`]).
    pub source: Option<CornerSource>,
}

/// The run's summary (the `--json` object).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SimSummary {
    pub world: String,
    pub detector: String,
    pub gain: String,
    pub converged: bool,
    pub convergence_time_s: Option<f64>,
    /// First time after which the true corners' `||e||` (where the drone
    /// really is) stays below the threshold; `None` after a crash.
    pub true_convergence_time_s: Option<f64>,
    pub final_error_norm: f64,
    pub initial_error_norm: f64,
    pub final_position_error_m: f64,
    pub min_wall_distance_m: f64,
    /// How much closer to the wall than the goal the drone came (>= 0).
    pub wall_overshoot_m: f64,
    pub crashed: bool,
    pub simulated_s: f64,
    pub frames: usize,
    pub frames_lost: usize,
    /// Frames the channel dropped (never seen by the servo).
    pub frames_dropped: usize,
    pub max_speed_m_s: f64,
    /// Largest commanded horizontal speed, vertical speed and yaw rate
    /// (the saturated body twist).
    pub max_command: [f64; 3],
    /// Every command within the servo's saturation limits.
    pub commands_within_limits: bool,
    /// Mean capture-to-action delay of the frames that reached the drone, s.
    pub mean_delay_s: f64,
    pub wall_clock_s: f64,
    pub real_time_factor: f64,
    /// Mean measured detector time per frame, ms (0 unless measured).
    pub mean_perception_ms: f64,
    /// Mean of [`SimRecord::corner_error_px`] over the frames with a
    /// detection, px (NaN if none).
    pub mean_corner_error_px: f64,
    /// Median ||e|| over the last 10 s (lost frames count as infinite).
    /// With a detector's noise, `converged` (below the threshold at every
    /// frame until the end) fails on a single bad frame; this says where
    /// the error settled.
    pub median_error_norm_last_10s: f64,
    /// Share of the last 10 s's frames with ||e|| below the threshold.
    pub share_converged_last_10s: f64,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct SimResult {
    pub records: Vec<SimRecord>,
    pub summary: SimSummary,
}

fn to_plant_convention(c: OutputConvention) -> CommandConvention {
    match c {
        OutputConvention::Velocity => CommandConvention::Velocity,
        OutputConvention::Bebop => CommandConvention::Bebop,
    }
}

/// Ground truth of the target as the camera at `w_t_c` sees it.
pub fn ground_truth(world: &World, camera: &PinholeCamera, w_t_c: &Isometry3<f64>, time: f64) -> GroundTruth {
    let in_cam = world.target_corners_in_camera(w_t_c);
    let mut corners = [Point2::new(f64::NAN, f64::NAN); 4];
    let mut in_image = [false; 4];
    for i in 0..4 {
        if let Some(px) = camera.project(&in_cam[i]) {
            corners[i] = px;
            in_image[i] = camera.contains(&px, 0.0);
        }
    }
    let occluded = world.corner_visibility(w_t_c, camera, time);
    let visible = [0, 1, 2, 3].map(|i| in_image[i] && occluded[i]);
    GroundTruth {
        corners,
        visible,
        in_image,
    }
}

/// The desired features: the target seen from the goal pose.
pub fn desired_corners(config: &SimConfig, world: &World) -> Result<Corners, SimError> {
    let camera = &config.servo.camera;
    let gt = ground_truth(
        world,
        camera,
        &config.goal.camera_pose(&config.servo.law.camera_mount),
        0.0,
    );
    if !gt.in_image.iter().all(|v| *v) {
        return Err(SimError::Config(
            "the target is not fully in view from the goal pose".into(),
        ));
    }
    Ok(gt.corners)
}

/// Mean pixel distance of `corners` from the truth over the corners inside
/// the image (occluded ones included: the law uses them too); NaN if none is.
pub fn mean_corner_error(corners: &Corners, truth: &GroundTruth) -> f64 {
    let errors: Vec<f64> = (0..4)
        .filter(|i| truth.in_image[*i])
        .map(|i| (corners[i] - truth.corners[i]).norm())
        .collect();
    if errors.is_empty() {
        f64::NAN
    } else {
        errors.iter().sum::<f64>() / errors.len() as f64
    }
}

/// ||e|| of the frames in the last `seconds` of the run (infinite for
/// frames without a law output).
fn last_window(records: &[SimRecord], seconds: f64) -> Vec<f64> {
    let end = records.last().map_or(0.0, |r| r.time);
    records
        .iter()
        .filter(|r| r.time > end - seconds)
        .map(|r| {
            if r.status == FrameStatus::Ok && r.error_norm.is_finite() {
                r.error_norm
            } else {
                f64::INFINITY
            }
        })
        .collect()
}

/// The median of `values` (NaN if empty).
fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let mid = sorted.len() / 2;
    if sorted.len() % 2 == 1 {
        sorted[mid]
    } else {
        0.5 * (sorted[mid - 1] + sorted[mid])
    }
}

/// First time after which the true corners' ||e|| stays below the
/// threshold until the end (lost frames do not count: the drone is where
/// it is).
pub fn true_convergence_time(records: &[SimRecord], threshold: f64) -> Option<f64> {
    // NaN (a corner behind the camera) counts as not converged.
    let last_bad = records
        .iter()
        .rposition(|r| r.true_error_norm.is_nan() || r.true_error_norm >= threshold);
    match last_bad {
        None => records.first().map(|r| r.time),
        Some(i) if i + 1 < records.len() => Some(records[i + 1].time),
        Some(_) => None,
    }
}

/// First time after which ||e|| stays below the threshold until the end.
pub fn convergence_time(records: &[SimRecord], threshold: f64) -> Option<f64> {
    let last_bad = records
        .iter()
        .rposition(|r| !(r.error_norm < threshold && r.status == FrameStatus::Ok));
    match last_bad {
        None => records.first().map(|r| r.time),
        Some(i) if i + 1 < records.len() => Some(records[i + 1].time),
        Some(_) => None,
    }
}

/// The servo the run flies: the configured one, aimed at the world's
/// target from the goal pose, around `detector`.
fn servo_for(config: &SimConfig, world: &World, detector: BoxedDetector) -> Result<ServoCore, SimError> {
    desired_corners(config, world)?;
    let servo = ServoConfig {
        target: world.target,
        desired: DesiredView::Pose(config.goal),
        ..config.servo.clone()
    };
    ServoCore::with_detector(servo, detector).map_err(|e| SimError::Config(e.to_string()))
}

fn validate(config: &SimConfig) -> Result<(), SimError> {
    if !(config.frame_rate > 0.0 && config.duration > 0.0 && config.perception_delay >= 0.0 && config.physics_dt > 0.0)
    {
        return Err(SimError::Config(
            "frame rate, duration and physics step must be > 0, delay >= 0".into(),
        ));
    }
    if !(config.frame_rate.is_finite() && config.duration.is_finite() && config.perception_delay.is_finite()) {
        return Err(SimError::Config("frame rate, duration and delay must be finite".into()));
    }
    if !(config.delay_jitter.is_finite() && config.delay_jitter >= 0.0) {
        return Err(SimError::Config(format!(
            "delay jitter {} must be finite and >= 0",
            config.delay_jitter
        )));
    }
    if !(0.0..1.0).contains(&config.drop_rate) {
        return Err(SimError::Config(format!(
            "drop rate {} must be in [0, 1)",
            config.drop_rate
        )));
    }
    if let Some(p) = config.fixed_processing {
        if !(p.is_finite() && p >= 0.0) {
            return Err(SimError::Config(format!("fixed processing time {p} must be >= 0")));
        }
    }
    Ok(())
}

/// The camera frame at the plant's present: rendered (when the detector
/// needs pixels), through the servo, into a record and a command that is
/// to reach the drone after the delay.
struct FrameLoop {
    world: World,
    servo: ServoCore,
    /// The servo's camera, on [`SimConfig::render_threads`].
    renderer: Renderer,
    image: RgbImage,
    needs_image: bool,
    pending: VecDeque<(f64, BodyCommand)>,
    records: Vec<SimRecord>,
    servo_time_sum: f64,
    /// The jitter and drops.
    channel: ChaCha8Rng,
    /// When the last command acts (commands act in order).
    last_act: f64,
    dropped: usize,
    delay_sum: f64,
    /// The desired features, normalized (for the true error).
    desired: Corners,
}

impl FrameLoop {
    fn frame(&mut self, config: &SimConfig, plant: &Plant) -> Result<(), SimError> {
        let now = plant.time();
        // Both draws every frame, so the sequence depends on the seed only.
        let dropped = self.channel.gen::<f64>() < config.drop_rate;
        let jitter = config.delay_jitter * (2.0 * self.channel.gen::<f64>() - 1.0);
        if dropped {
            self.dropped += 1;
            return Ok(());
        }
        let camera = *self.servo.camera();
        let w_t_c = plant.camera_pose_world();
        let gt = ground_truth(&self.world, &camera, &w_t_c, now);
        if self.needs_image {
            self.renderer
                .render(&self.world, &w_t_c, now, &mut self.image)
                .map_err(|e| SimError::Render(e.to_string()))?;
        }
        let frame = Frame {
            stamp: now,
            image: self
                .needs_image
                .then(|| RawImage::rgb8(self.image.width, self.image.height, &self.image.data)),
            ground_truth: Some(&gt),
        };
        let state = plant.state();
        let [roll, pitch, _] = state.euler();
        let heading = state.heading_velocity();
        let measured = Measured {
            roll,
            pitch,
            velocity: Some([heading.x, heading.y]),
            // The servo knows only its configured delay, not the channel's.
            frame_age: None,
            // Its own time as the plant is delayed by it: measured only
            // when the plant is delayed by the measured time.
            own_time: match (config.measured_delay, config.fixed_processing) {
                (false, _) => Some(0.0),
                (true, fixed) => fixed,
            },
        };
        let step = self.servo.step(&frame, &measured);
        let delay = if config.measured_delay {
            config.fixed_processing.unwrap_or(step.latency.total)
        } else {
            0.0
        };
        self.servo_time_sum += delay;
        let c = step.command;
        let acts = (now + (config.perception_delay + jitter).max(0.0) + delay).max(self.last_act);
        self.last_act = acts;
        self.delay_sum += acts - now;
        self.pending.push_back((acts, BodyCommand::new(c[0], c[1], c[2], c[3])));
        let truth = true_error_norm(&camera, &gt, &self.desired);
        self.records.push(record(now, state, &step, &gt, truth));
        Ok(())
    }
}

/// One row of the log from the servo's step.
/// `||s_d - s||` of the true corners (NaN if one is behind the camera).
fn true_error_norm(camera: &PinholeCamera, gt: &GroundTruth, desired: &Corners) -> f64 {
    if !gt.corners.iter().all(|c| c.x.is_finite() && c.y.is_finite()) {
        return f64::NAN;
    }
    error_vector(&normalize_corners(camera, &gt.corners), desired).norm()
}

fn record(now: f64, state: &QuadState, step: &ServoStep, gt: &GroundTruth, true_error_norm: f64) -> SimRecord {
    let v = state.body_velocity();
    let detected = step.detected_corners();
    SimRecord {
        time: now,
        position: state.position.into(),
        euler: state.euler(),
        command: step.body_twist,
        velocity: [v.x, v.y, v.z, state.angular_velocity.z],
        corners: if detected.is_some() {
            step.current_corners
        } else {
            [f64::NAN; 8]
        },
        error_norm: step.error_norm,
        condition_number: step.condition_number,
        lambda: step.lambda,
        status: match step.status {
            ServoStatus::Ok | ServoStatus::Converged => FrameStatus::Ok,
            ServoStatus::LawError => FrameStatus::LawError,
            _ => FrameStatus::Lost,
        },
        true_error_norm,
        estimated_error_norm: step.estimated_error_norm,
        corner_error_px: detected.map_or(f64::NAN, |c| mean_corner_error(&c, gt)),
        source: step.source,
    }
}

/// Runs one closed-loop experiment: the plant flies, the camera fires at
/// its frame rate, [`ServoCore`] (the node's servo) answers each frame, and
/// its command reaches the plant after the delay.
pub fn run(config: &SimConfig, detector: BoxedDetector) -> Result<SimResult, SimError> {
    validate(config)?;
    let wall_clock = std::time::Instant::now();
    let world = World::with_seed(config.world, config.world_seed);
    let servo = servo_for(config, &world, detector)?;
    let detector_name = servo.detector_name().to_string();
    // The simulated camera sits where the law believes it is.
    let mut plant = Plant::new(config.quad, config.onboard, world.clone(), hovering_at(&config.start))
        .with_camera_mount(config.servo.law.camera_mount);
    let camera = config.servo.camera;
    let desired = normalize_corners(&camera, servo.desired_pixels());
    // The frames are rendered through the servo's own camera.
    let renderer = Renderer::new(RenderConfig {
        camera: *servo.camera(),
        ..RenderConfig::default()
    });
    let renderer = match config.render_threads {
        Some(threads) => renderer.with_threads(threads),
        None => renderer,
    };
    let mut frames = FrameLoop {
        channel: ChaCha8Rng::seed_from_u64(config.channel_seed),
        last_act: f64::NEG_INFINITY,
        dropped: 0,
        delay_sum: 0.0,
        desired,
        needs_image: servo.detector_needs_image() || config.always_render,
        world,
        servo,
        renderer,
        image: RgbImage::new(camera.width, camera.height),
        pending: VecDeque::new(),
        records: Vec::new(),
        servo_time_sum: 0.0,
    };
    let frame_period = 1.0 / config.frame_rate;
    let (mut frame_index, mut next_frame) = (0u64, 0.0);
    let mut converged_since: Option<f64> = None;
    let mut max_speed: f64 = 0.0;
    let convention = to_plant_convention(config.servo.convention);
    let threshold = config.servo.convergence_threshold;
    while plant.time() < config.duration - 1e-9 && !plant.crashed() {
        let now = plant.time();
        if now + 1e-9 >= next_frame {
            frame_index += 1;
            next_frame = frame_index as f64 * frame_period;
            frames.frame(config, &plant)?;
            let ok = frames
                .records
                .last()
                .is_some_and(|r| r.status == FrameStatus::Ok && r.error_norm < threshold);
            converged_since = if ok { converged_since.or(Some(now)) } else { None };
            if let (Some(since), Some(hold)) = (converged_since, config.stop_after_converged_s) {
                if now - since >= hold {
                    break;
                }
            }
        }
        while let Some(&(at, cmd)) = frames.pending.front() {
            if at > plant.time() + 1e-9 {
                break;
            }
            plant.command(cmd, convention);
            frames.pending.pop_front();
        }
        // Step to whichever comes first: the next frame or the next command.
        let mut until = next_frame.min(plant.time() + config.physics_dt);
        if let Some(&(at, _)) = frames.pending.front() {
            until = until.min(at);
        }
        if let StepOutcome::Crashed { .. } = plant.step((until - plant.time()).max(1e-6)) {
            break;
        }
        max_speed = max_speed.max(plant.state().velocity.norm());
    }
    let summary = summarize(
        config,
        &plant,
        &frames,
        detector_name,
        max_speed,
        wall_clock.elapsed().as_secs_f64(),
    );
    Ok(SimResult {
        records: frames.records,
        summary,
    })
}

/// The run's figures from its log.
fn summarize(
    config: &SimConfig,
    plant: &Plant,
    frames: &FrameLoop,
    detector: String,
    max_speed: f64,
    elapsed: f64,
) -> SimSummary {
    let records = &frames.records;
    let servo_time_sum = frames.servo_time_sum;
    let sat = config.servo.saturation;
    let max_command = records.iter().fold([0.0f64; 3], |m, r| {
        let c = r.command;
        [m[0].max(c[0].hypot(c[1])), m[1].max(c[2].abs()), m[2].max(c[3].abs())]
    });
    let limits = [sat.max_horizontal_speed, sat.max_vertical_speed, sat.max_yaw_rate];
    let commands_within_limits = max_command
        .iter()
        .zip(limits.iter())
        .all(|(c, l)| *c <= l * (1.0 + 1e-9));
    let threshold = config.servo.convergence_threshold;
    let goal = Vector3::from(config.goal.position);
    let state = plant.state();
    let first_ok = |mut it: Box<dyn Iterator<Item = &SimRecord> + '_>| {
        it.find(|r| r.status == FrameStatus::Ok)
            .map_or(f64::NAN, |r| r.error_norm)
    };
    let (convergence_time_s, true_convergence_time_s) = if plant.crashed() {
        (None, None)
    } else {
        (
            convergence_time(records, threshold),
            true_convergence_time(records, threshold),
        )
    };
    let window = last_window(records, 10.0);
    let errors: Vec<f64> = records
        .iter()
        .map(|r| r.corner_error_px)
        .filter(|e| e.is_finite())
        .collect();
    SimSummary {
        world: config.world.to_string(),
        detector,
        gain: match config.servo.prediction {
            Some(_) => format!("{:?} with prediction", config.servo.law.gain),
            None => format!("{:?}", config.servo.law.gain),
        },
        converged: convergence_time_s.is_some() && !plant.crashed(),
        convergence_time_s,
        true_convergence_time_s,
        final_error_norm: first_ok(Box::new(records.iter().rev())),
        initial_error_norm: first_ok(Box::new(records.iter())),
        final_position_error_m: (state.position - goal).norm(),
        min_wall_distance_m: plant.min_wall_distance(),
        wall_overshoot_m: (goal.y.abs() - plant.min_wall_distance()).max(0.0),
        crashed: plant.crashed(),
        simulated_s: plant.time(),
        frames: records.len(),
        frames_lost: records.iter().filter(|r| r.status != FrameStatus::Ok).count(),
        frames_dropped: frames.dropped,
        max_speed_m_s: max_speed,
        max_command,
        commands_within_limits,
        mean_delay_s: if records.is_empty() {
            0.0
        } else {
            frames.delay_sum / records.len() as f64
        },
        wall_clock_s: elapsed,
        real_time_factor: if elapsed > 0.0 {
            plant.time() / elapsed
        } else {
            f64::INFINITY
        },
        mean_perception_ms: if records.is_empty() {
            0.0
        } else {
            1000.0 * servo_time_sum / records.len() as f64
        },
        median_error_norm_last_10s: median(&window),
        share_converged_last_10s: if window.is_empty() {
            0.0
        } else {
            window.iter().filter(|e| **e < threshold).count() as f64 / window.len() as f64
        },
        mean_corner_error_px: if errors.is_empty() {
            f64::NAN
        } else {
            errors.iter().sum::<f64>() / errors.len() as f64
        },
    }
}

/// Writes the run as CSV: one row per camera frame.
/// The CSV's `source`, `source_score` and `source_share`: what placed the
/// corners (`aligned`, `aligned_occluded`, `edges`, `edges_after_align_failed`,
/// `detector`; empty when the servo flew on none) and, for an alignment,
/// its ZNCC and the share of the print it was scored over (NaN otherwise).
fn source_columns(source: Option<&CornerSource>) -> (&'static str, f64, f64) {
    match source {
        None => ("", f64::NAN, f64::NAN),
        Some(CornerSource::Detector) => ("detector", f64::NAN, f64::NAN),
        Some(CornerSource::Edges) => ("edges", f64::NAN, f64::NAN),
        Some(CornerSource::EdgesAfterAlignFailed(_)) => ("edges_after_align_failed", f64::NAN, f64::NAN),
        Some(CornerSource::Aligned {
            score,
            inlier_share,
            occluded,
        }) => (
            if *occluded { "aligned_occluded" } else { "aligned" },
            *score,
            *inlier_share,
        ),
    }
}

pub fn write_csv(records: &[SimRecord], path: &Path) -> Result<(), SimError> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "t,x,y,z,roll,pitch,yaw,cmd_vx,cmd_vy,cmd_vz,cmd_wz,vx,vy,vz,wz,u1,v1,u2,v2,u3,v3,u4,v4,error_norm,cond,lambda,status,corner_error_px,true_error_norm,estimated_error_norm,source,source_score,source_share"
    )?;
    for r in records {
        let mut row: Vec<String> = vec![format!("{:.4}", r.time)];
        row.extend(r.position.iter().chain(r.euler.iter()).map(|v| format!("{v:.6}")));
        row.extend(r.command.iter().chain(r.velocity.iter()).map(|v| format!("{v:.6}")));
        row.extend(r.corners.iter().map(|v| format!("{v:.3}")));
        row.push(format!("{:.6e}", r.error_norm));
        row.push(format!("{:.6e}", r.condition_number));
        row.push(format!("{:.5}", r.lambda));
        row.push(format!("{:?}", r.status));
        row.push(format!("{:.3}", r.corner_error_px));
        row.push(format!("{:.6e}", r.true_error_norm));
        row.push(format!("{:.6e}", r.estimated_error_norm));
        let (source, score, share) = source_columns(r.source.as_ref());
        row.push(source.into());
        row.push(format!("{score:.3}"));
        row.push(format!("{share:.3}"));
        writeln!(f, "{}", row.join(","))?;
    }
    f.flush()?;
    Ok(())
}
