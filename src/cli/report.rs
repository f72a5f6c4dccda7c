//! `deep_ibvs report BAG`: the paper-style plots and a summary of a
//! recorded experiment (ibvs_node's ~state and the drone's odometry).

use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use nalgebra::{UnitQuaternion, Vector3};
use rosrust_msg::deep_ibvs::ServoState;
use rosrust_msg::nav_msgs::Odometry;
use serde::Serialize;

use crate::ros::bag::{decode, read_raw};
use crate::ros::twist_fields;
use crate::sim::plots::write_plots;
use crate::sim::{convergence_time, FrameStatus, SimRecord};

/// Options of `deep_ibvs report`.
#[derive(Debug, Clone, Args)]
pub struct ReportArgs {
    /// A bag recorded by launch/experiments.launch (or sim.launch record:=true).
    pub bag: PathBuf,
    /// Folder for the plots (default: next to the bag, named after it).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value = "/ibvs_node/state")]
    pub state_topic: String,
    #[arg(long, default_value = "/bebop/odom")]
    pub odom_topic: String,
    /// Goal position x,y,z for the final position error (the paper's by default).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, -0.8, 1.0])]
    pub goal: Vec<f64>,
    #[arg(long, default_value_t = 0.01)]
    pub convergence_threshold: f64,
}

/// What the report prints (one JSON object).
#[derive(Debug, Clone, Serialize)]
pub struct ReportSummary {
    pub bag: String,
    pub states: usize,
    pub odometry: usize,
    pub duration_s: f64,
    pub converged: bool,
    pub convergence_time_s: Option<f64>,
    pub initial_error_norm: f64,
    pub final_error_norm: f64,
    pub final_position_error_m: Option<f64>,
    pub min_wall_distance_m: Option<f64>,
    pub frames_hovering: usize,
    pub median_latency_total_ms: f64,
    pub plots: Vec<String>,
}

/// Builds the per-frame records of a recorded run: each servo state joined
/// with the latest odometry received before it.
pub fn records_from_bag(args: &ReportArgs) -> Result<(Vec<SimRecord>, usize, Vec<f64>), String> {
    let raw = read_raw(&args.bag, &[args.state_topic.as_str(), args.odom_topic.as_str()]).map_err(|e| e.to_string())?;
    let states: Vec<(u64, ServoState)> = decode(&args.bag, &raw, &args.state_topic).map_err(|e| e.to_string())?;
    let odom: Vec<(u64, Odometry)> = decode(&args.bag, &raw, &args.odom_topic).map_err(|e| e.to_string())?;
    if states.is_empty() {
        return Err(format!("{}: no messages on {}", args.bag.display(), args.state_topic));
    }
    let t0 = states[0].0;
    let mut records = Vec::with_capacity(states.len());
    let mut latencies = Vec::new();
    let mut k = 0;
    for (t, s) in &states {
        while k + 1 < odom.len() && odom[k + 1].0 <= *t {
            k += 1;
        }
        let (position, euler, velocity) = match odom.get(k).filter(|(ot, _)| *ot <= *t) {
            Some((_, o)) => {
                let p = &o.pose.pose.position;
                let q = &o.pose.pose.orientation;
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
                let (r, pi, y) = q.euler_angles();
                let v = &o.twist.twist;
                (
                    [p.x, p.y, p.z],
                    [r, pi, y],
                    [v.linear.x, v.linear.y, v.linear.z, v.angular.z],
                )
            }
            None => ([f64::NAN; 3], [f64::NAN; 3], [f64::NAN; 4]),
        };
        let status = match s.status {
            0 | 1 => FrameStatus::Ok,
            4 => FrameStatus::LawError,
            _ => FrameStatus::Lost,
        };
        if s.latency_total.is_finite() && s.latency_total > 0.0 {
            latencies.push(s.latency_total * 1000.0);
        }
        records.push(SimRecord {
            time: (*t - t0) as f64 * 1e-9,
            position,
            euler,
            command: twist_fields(&s.body_twist),
            velocity,
            corners: s.current_corners,
            error_norm: s.error_norm,
            condition_number: s.condition_number,
            lambda: s.lambda,
            status,
            true_error_norm: f64::NAN,
            estimated_error_norm: f64::NAN,
            corner_error_px: f64::NAN,
            source: None,
        });
    }
    Ok((records, odom.len(), latencies))
}

pub fn main(args: &ReportArgs, out: &mut dyn Write) -> Result<(), String> {
    let (records, odometry, mut latencies) = records_from_bag(args)?;
    let out_dir = args.out.clone().unwrap_or_else(|| args.bag.with_extension(""));
    let title = format!("deep_ibvs: {}", args.bag.display());
    let plots = write_plots(&records, &out_dir, &title).map_err(|e| e.to_string())?;
    let goal: [f64; 3] = args
        .goal
        .as_slice()
        .try_into()
        .map_err(|_| "--goal needs x,y,z".to_string())?;
    let last = records.last().ok_or("no records")?;
    let finite_error = |r: &&SimRecord| r.error_norm.is_finite();
    let final_position_error_m = last
        .position
        .iter()
        .all(|v| v.is_finite())
        .then(|| (Vector3::from(last.position) - Vector3::from(goal)).norm());
    let min_wall = records
        .iter()
        .map(|r| r.position[1].abs())
        .filter(|v| v.is_finite())
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.min(v))));
    latencies.sort_by(|a, b| a.total_cmp(b));
    let convergence_time_s = convergence_time(&records, args.convergence_threshold);
    let summary = ReportSummary {
        bag: args.bag.display().to_string(),
        states: records.len(),
        odometry,
        duration_s: last.time,
        converged: convergence_time_s.is_some(),
        convergence_time_s,
        initial_error_norm: records.iter().find(finite_error).map_or(f64::NAN, |r| r.error_norm),
        final_error_norm: records
            .iter()
            .rev()
            .find(finite_error)
            .map_or(f64::NAN, |r| r.error_norm),
        final_position_error_m,
        min_wall_distance_m: min_wall,
        frames_hovering: records.iter().filter(|r| r.status != FrameStatus::Ok).count(),
        median_latency_total_ms: latencies.get(latencies.len() / 2).copied().unwrap_or(f64::NAN),
        plots: plots.iter().map(|p| p.display().to_string()).collect(),
    };
    let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
    writeln!(out, "{text}").map_err(|e| e.to_string())
}
