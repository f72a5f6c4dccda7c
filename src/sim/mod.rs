//! The paper's closed-loop experiment in one process, on virtual time: the
//! plant flies, the camera fires at its frame rate, a detector finds the
//! corners, the IBVS law computes a twist that reaches the plant after the
//! perception delay. Runs as fast as the CPU allows.

pub mod plots;
pub mod sweep;

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;

use nalgebra::{Isometry3, Point2, Translation3, Vector3, Vector4};
use serde::Serialize;
use thiserror::Error;

use crate::ibvs::camera::CameraMount;
use crate::ibvs::depth::corner_depths;
use crate::ibvs::features::normalize_corners;
use crate::ibvs::{
    BebopScaling, Corners, DepthMode, IbvsError, LawConfig, OutputConvention, PinholeCamera, Saturation, ServoInput,
};
use crate::image::RgbImage;
use crate::perception::track::{CornerTracker, TrackerConfig};
use crate::perception::{CornerDetector, Frame, GroundTruth};
use crate::plant::controller::{BodyCommand, CommandConvention, OnboardLimits};
use crate::plant::dynamics::{QuadParams, QuadState};
use crate::plant::render::render;
use crate::plant::world::{World, WorldKind};
use crate::plant::{Plant, StepOutcome};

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

/// A position and yaw in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose4 {
    pub position: [f64; 3],
    pub yaw: f64,
}

impl Pose4 {
    /// The paper's start: (-1, -2.5, 1.5), facing the wall.
    pub fn paper_start() -> Self {
        Self {
            position: [-1.0, -2.5, 1.5],
            yaw: std::f64::consts::FRAC_PI_2,
        }
    }

    /// The paper's goal: (0, -0.8, 1), facing the wall.
    pub fn paper_goal() -> Self {
        Self {
            position: [0.0, -0.8, 1.0],
            yaw: std::f64::consts::FRAC_PI_2,
        }
    }

    fn state(&self) -> QuadState {
        QuadState::hovering_at(Vector3::from(self.position), self.yaw)
    }

    /// wT_c of a drone hovering level at this pose with the camera `mount`.
    pub fn camera_pose(&self, mount: &CameraMount) -> Isometry3<f64> {
        let state = self.state();
        Isometry3::from_parts(Translation3::from(state.position), state.attitude) * mount.body_from_camera()
    }
}

/// Everything one run needs.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub world: WorldKind,
    /// Seed of the world's randomised details (0 = the canonical world).
    pub world_seed: u64,
    pub start: Pose4,
    pub goal: Pose4,
    /// Simulated seconds.
    pub duration: f64,
    pub camera: PinholeCamera,
    pub frame_rate: f64,
    /// Time from a frame's capture to its command reaching the drone, s.
    pub perception_delay: f64,
    /// Add the detector's measured wall-clock time per frame to the delay
    /// (the CNN and classical detectors measure themselves).
    pub measured_delay: bool,
    /// Physics step between camera frames, s (the plant substeps further).
    pub physics_dt: f64,
    pub law: LawConfig,
    pub depth: DepthMode,
    pub saturation: Saturation,
    pub convention: OutputConvention,
    pub bebop_scaling: BebopScaling,
    pub quad: QuadParams,
    pub onboard: OnboardLimits,
    /// ||e|| below which the servo counts as converged.
    pub convergence_threshold: f64,
    /// Corners the detector is less sure of than this are left out of the
    /// law (see [`corner_weights`]).
    pub min_corner_confidence: f64,
    /// Frame-to-frame consistency check of the detected corners (a corner
    /// that jumps on its own is left out of the law); `None` turns it off.
    pub track: Option<TrackerConfig>,
    /// Stop early once converged for this long (None: run the full duration).
    pub stop_after_converged_s: Option<f64>,
    /// Render every frame even when the detector does not need images.
    pub always_render: bool,
}

impl Default for SimConfig {
    /// The paper's experiment: ideal world, start and goal of section IV,
    /// lambda = 0.1, 30 Hz camera, one frame of perception delay, depth from
    /// the target's known size, velocity convention.
    fn default() -> Self {
        Self {
            world: WorldKind::Ideal,
            world_seed: 0,
            start: Pose4::paper_start(),
            goal: Pose4::paper_goal(),
            duration: 90.0,
            camera: PinholeCamera::paper(),
            frame_rate: 30.0,
            perception_delay: 1.0 / 30.0,
            measured_delay: false,
            physics_dt: 1.0 / 200.0,
            law: LawConfig::default(),
            depth: DepthMode::TargetSize {
                width: 0.30,
                height: 0.20,
                fallback: 0.7,
            },
            saturation: Saturation::default(),
            convention: OutputConvention::Velocity,
            bebop_scaling: BebopScaling::default(),
            quad: QuadParams::default(),
            onboard: OnboardLimits::default(),
            convergence_threshold: 0.01,
            min_corner_confidence: 0.5,
            track: Some(TrackerConfig::default()),
            stop_after_converged_s: None,
            always_render: false,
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
    /// Mean distance of the detected corners from the true ones, over the
    /// corners inside the image, px (NaN when lost or without a truth).
    /// Only the simulator knows it: it tells a detector's error in flight
    /// apart from the law's.
    pub corner_error_px: f64,
}

/// The run's summary (the `--json` object).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SimSummary {
    pub world: String,
    pub detector: String,
    pub gain: String,
    pub converged: bool,
    pub convergence_time_s: Option<f64>,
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
    pub max_speed_m_s: f64,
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
    let gt = ground_truth(
        world,
        &config.camera,
        &config.goal.camera_pose(&config.law.camera_mount),
        0.0,
    );
    if !gt.in_image.iter().all(|v| *v) {
        return Err(SimError::Config(
            "the target is not fully in view from the goal pose".into(),
        ));
    }
    Ok(gt.corners)
}

/// Per-corner weights of the law from the detector's confidences: corners
/// below `min_confidence` (hidden, by the detector's own account) are left
/// out, as long as three remain; otherwise all four are used.
pub fn corner_weights(confidence: &[f64; 4], min_confidence: f64) -> [f64; 4] {
    let w = confidence.map(|c| if c >= min_confidence { 1.0 } else { 0.0 });
    if w.iter().sum::<f64>() >= 3.0 {
        w
    } else {
        [1.0; 4]
    }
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

/// Runs one closed-loop experiment.
pub fn run(config: &SimConfig, detector: &mut dyn CornerDetector) -> Result<SimResult, SimError> {
    config.law.validate()?;
    config.saturation.validate()?;
    config.camera.validate()?;
    if !(config.frame_rate > 0.0 && config.duration > 0.0 && config.perception_delay >= 0.0 && config.physics_dt > 0.0)
    {
        return Err(SimError::Config(
            "frame rate, duration and physics step must be > 0, delay >= 0".into(),
        ));
    }
    let wall_clock = std::time::Instant::now();
    let world = World::with_seed(config.world, config.world_seed);
    let desired_px = desired_corners(config, &world)?;
    let desired = normalize_corners(&config.camera, &desired_px);
    let desired_depths = corner_depths(&desired, &config.depth)?;

    // The simulated camera sits where the law believes it is.
    let mut plant = Plant::new(config.quad, config.onboard, world.clone(), config.start.state())
        .with_camera_mount(config.law.camera_mount);
    let mut image = RgbImage::new(config.camera.width, config.camera.height);
    let frame_period = 1.0 / config.frame_rate;
    let mut frame_index: u64 = 0;
    let mut next_frame = 0.0;
    let mut pending: VecDeque<(f64, BodyCommand)> = VecDeque::new();
    let mut records = Vec::new();
    let mut converged_since: Option<f64> = None;
    let mut max_speed: f64 = 0.0;
    let mut perception_time_sum = 0.0;
    let convention = to_plant_convention(config.convention);
    let needs_image = detector.needs_image() || config.always_render;
    let mut tracker = config.track.map(CornerTracker::new);

    let goal = Vector3::from(config.goal.position);
    while plant.time() < config.duration - 1e-9 && !plant.crashed() {
        let now = plant.time();
        if now + 1e-9 >= next_frame {
            frame_index += 1;
            next_frame = frame_index as f64 * frame_period;
            let w_t_c = plant.camera_pose_world();
            let gt = ground_truth(&world, &config.camera, &w_t_c, now);
            if needs_image {
                render(&world, &config.camera, &w_t_c, now, &mut image).map_err(|e| SimError::Render(e.to_string()))?;
            }
            let frame = Frame {
                stamp: now,
                image: needs_image.then_some(&image),
                ground_truth: Some(&gt),
            };
            let state = plant.state();
            let [roll, pitch, _] = state.euler();
            let mut record = SimRecord {
                time: now,
                position: state.position.into(),
                euler: state.euler(),
                command: [0.0; 4],
                velocity: {
                    let v = state.body_velocity();
                    [v.x, v.y, v.z, state.angular_velocity.z]
                },
                corners: [f64::NAN; 8],
                error_norm: f64::NAN,
                condition_number: f64::NAN,
                lambda: f64::NAN,
                status: FrameStatus::Lost,
                corner_error_px: f64::NAN,
            };
            let detection = CornerTracker::check(tracker.as_mut(), now, detector.detect(&frame));
            let twist = match detection {
                Ok(det) => {
                    for i in 0..4 {
                        record.corners[2 * i] = det.corners[i].x;
                        record.corners[2 * i + 1] = det.corners[i].y;
                    }
                    record.corner_error_px = mean_corner_error(&det.corners, &gt);
                    let current = normalize_corners(&config.camera, &det.corners);
                    let weights = corner_weights(&det.confidence, config.min_corner_confidence);
                    let result = corner_depths(&current, &config.depth).and_then(|current_depths| {
                        config.law.compute_weighted(
                            &ServoInput {
                                current,
                                desired,
                                current_depths,
                                desired_depths,
                                roll,
                                pitch,
                            },
                            &weights,
                        )
                    });
                    match result {
                        Ok(out) => {
                            record.error_norm = out.error_norm;
                            record.condition_number = out.condition_number;
                            record.lambda = out.lambda;
                            record.status = FrameStatus::Ok;
                            config.saturation.apply(&out.body_twist)
                        }
                        Err(_) => {
                            record.status = FrameStatus::LawError;
                            Vector4::zeros()
                        }
                    }
                }
                Err(_) => Vector4::zeros(),
            };
            record.command = [twist[0], twist[1], twist[2], twist[3]];
            let measured = state.heading_velocity();
            let fields = crate::ibvs::output::to_command(
                &twist,
                config.convention,
                &config.bebop_scaling,
                Some([measured.x, measured.y]),
            );
            let measured = if config.measured_delay {
                detector.last_latency_s().unwrap_or(0.0)
            } else {
                0.0
            };
            perception_time_sum += measured;
            pending.push_back((
                now + config.perception_delay + measured,
                BodyCommand::new(fields[0], fields[1], fields[2], fields[3]),
            ));

            let ok = record.status == FrameStatus::Ok && record.error_norm < config.convergence_threshold;
            converged_since = if ok { converged_since.or(Some(now)) } else { None };
            records.push(record);
            if let (Some(since), Some(hold)) = (converged_since, config.stop_after_converged_s) {
                if now - since >= hold {
                    break;
                }
            }
        }
        while let Some(&(at, cmd)) = pending.front() {
            if at > plant.time() + 1e-9 {
                break;
            }
            plant.command(cmd, convention);
            pending.pop_front();
        }
        // Step to whichever comes first: the next frame or the next command.
        let mut until = next_frame.min(plant.time() + config.physics_dt);
        if let Some(&(at, _)) = pending.front() {
            until = until.min(at);
        }
        let dt = (until - plant.time()).max(1e-6);
        if let StepOutcome::Crashed { .. } = plant.step(dt) {
            break;
        }
        max_speed = max_speed.max(plant.state().velocity.norm());
    }

    let state = plant.state();
    let final_error_norm = records
        .iter()
        .rev()
        .find(|r| r.status == FrameStatus::Ok)
        .map_or(f64::NAN, |r| r.error_norm);
    let convergence_time_s = if plant.crashed() {
        None
    } else {
        convergence_time(&records, config.convergence_threshold)
    };
    let goal_wall_distance = goal.y.abs();
    let elapsed = wall_clock.elapsed().as_secs_f64();
    let summary = SimSummary {
        world: config.world.to_string(),
        detector: detector.name().to_string(),
        gain: format!("{:?}", config.law.gain),
        converged: convergence_time_s.is_some() && !plant.crashed(),
        convergence_time_s,
        final_error_norm,
        initial_error_norm: records
            .iter()
            .find(|r| r.status == FrameStatus::Ok)
            .map_or(f64::NAN, |r| r.error_norm),
        final_position_error_m: (state.position - goal).norm(),
        min_wall_distance_m: plant.min_wall_distance(),
        wall_overshoot_m: (goal_wall_distance - plant.min_wall_distance()).max(0.0),
        crashed: plant.crashed(),
        simulated_s: plant.time(),
        frames: records.len(),
        frames_lost: records.iter().filter(|r| r.status != FrameStatus::Ok).count(),
        max_speed_m_s: max_speed,
        wall_clock_s: elapsed,
        real_time_factor: if elapsed > 0.0 {
            plant.time() / elapsed
        } else {
            f64::INFINITY
        },
        mean_perception_ms: if records.is_empty() {
            0.0
        } else {
            1000.0 * perception_time_sum / records.len() as f64
        },
        median_error_norm_last_10s: median(&last_window(&records, 10.0)),
        share_converged_last_10s: {
            let window = last_window(&records, 10.0);
            if window.is_empty() {
                0.0
            } else {
                window.iter().filter(|e| **e < config.convergence_threshold).count() as f64 / window.len() as f64
            }
        },
        mean_corner_error_px: {
            let errors: Vec<f64> = records
                .iter()
                .map(|r| r.corner_error_px)
                .filter(|e| e.is_finite())
                .collect();
            if errors.is_empty() {
                f64::NAN
            } else {
                errors.iter().sum::<f64>() / errors.len() as f64
            }
        },
    };
    Ok(SimResult { records, summary })
}

/// Writes the run as CSV: one row per camera frame.
pub fn write_csv(records: &[SimRecord], path: &Path) -> Result<(), SimError> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "t,x,y,z,roll,pitch,yaw,cmd_vx,cmd_vy,cmd_vz,cmd_wz,vx,vy,vz,wz,u1,v1,u2,v2,u3,v3,u4,v4,error_norm,cond,lambda,status,corner_error_px"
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
        writeln!(f, "{}", row.join(","))?;
    }
    f.flush()?;
    Ok(())
}
