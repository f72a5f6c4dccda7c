//! `deep_ibvs sim`: argument parsing into a [`SimConfig`] and the run or
//! sweep it asks for.

use std::io::Write;
use std::path::PathBuf;

use clap::{Args, ValueEnum};
use serde_json::json;

use crate::ibvs::Pose4;
use crate::ibvs::{DepthMode, Gain, InteractionKind, OutputConvention, PredictionConfig, Reduction};
use crate::perception::classical::ClassicalDetector;
use crate::perception::cnn::{default_model_path, CnnConfig, CnnDetector};
use crate::perception::complete::CompletionConfig;
use crate::perception::refine::RefineConfig;
use crate::perception::truth::TruthDetector;
use crate::plant::world::WorldKind;
use crate::servo::BoxedDetector;
use crate::sim::plots::write_plots;
use crate::sim::sweep::{default_jobs, sweep_worlds, StartDistribution, SweepSummary};
use crate::sim::{run, write_csv, SimConfig, SimError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GainKind {
    /// The paper's constant --lambda.
    Constant,
    /// ViSP's adaptive gain.
    Adaptive,
    /// Constant --predictive-lambda with the delay compensation, the lag's
    /// lead and the feature filter (issue 12's law).
    Predictive,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DetectorKind {
    /// The true projected corners (no image processing).
    Truth,
    /// The CNN on the rendered frame (ONNX Runtime).
    Cnn,
    /// Canny + quadrilateral on the rendered frame (OpenCV).
    Classical,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DepthKind {
    /// From the target's known size (planar pose).
    TargetSize,
    /// The desired depth for every corner.
    Fixed,
}

/// Options of `deep_ibvs sim`.
#[derive(Debug, Clone, Args)]
pub struct SimArgs {
    /// World: ideal, occlusion, illumination, markers, clutter, background
    /// (a sweep without --world flies every world).
    #[arg(long)]
    pub world: Option<WorldKind>,
    #[arg(long, value_enum, default_value_t = DetectorKind::Truth)]
    pub detector: DetectorKind,
    #[arg(long, value_enum, default_value_t = GainKind::Constant)]
    pub gain: GainKind,
    /// Constant gain (the paper: 0.1).
    #[arg(long, default_value_t = 0.1)]
    pub lambda: f64,
    /// Adaptive gain near zero error.
    #[arg(long, default_value_t = 2.0)]
    pub gain_at_zero: f64,
    /// Adaptive gain for large errors.
    #[arg(long, default_value_t = 0.5)]
    pub gain_at_infinity: f64,
    /// Adaptive gain slope at zero error.
    #[arg(long, default_value_t = 30.0)]
    pub gain_slope: f64,
    /// The gain of --gain predictive.
    #[arg(long, default_value_t = crate::servo::params::PREDICTIVE_LAMBDA)]
    pub predictive_lambda: f64,
    /// Damping of the 4-DOF inverse (default: 0, with --gain predictive
    /// 0.05).
    #[arg(long)]
    pub damping: Option<f64>,
    /// Delay compensation and the feature filter with any gain (on with
    /// --gain predictive).
    #[arg(long)]
    pub predict: bool,
    /// The delay the servo compensates, ms (default: --delay-ms, the
    /// channel's fixed part; the jitter is unknown to the servo). The
    /// servo adds its own measured time.
    #[arg(long)]
    pub predict_delay_ms: Option<f64>,
    /// The autopilot's velocity time constant the prediction assumes, s.
    #[arg(long, default_value_t = 0.2)]
    pub velocity_time_constant: f64,
    /// The autopilot's yaw-rate time constant the prediction assumes, s.
    #[arg(long, default_value_t = 0.07)]
    pub yaw_rate_time_constant: f64,
    /// Prediction without the lead of the velocity lag.
    #[arg(long)]
    pub no_lag_compensation: bool,
    /// Weight of each new measurement in the feature filter (1: none).
    #[arg(long, default_value_t = 0.5)]
    pub filter_weight: f64,
    /// Weight per frame of the autopilot's velocity offset estimate (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub velocity_offset_gain: f64,
    #[arg(long, default_value = "current")]
    pub interaction: InteractionKind,
    /// 4-DOF reduction (default: least_squares; virtual_camera with
    /// --gain predictive, which needs the measured tilt).
    #[arg(long)]
    pub reduction: Option<Reduction>,
    #[arg(long, value_enum, default_value_t = DepthKind::TargetSize)]
    pub depth: DepthKind,
    /// cmd_vel convention the plant receives: velocity or bebop.
    #[arg(long, default_value = "velocity")]
    pub convention: OutputConvention,
    /// Perception delay, ms (frame capture to command at the drone). With
    /// the cnn and classical detectors the measured detection time is added.
    #[arg(long, default_value_t = 33.3)]
    pub delay_ms: f64,
    /// Each frame's delay varies uniformly by up to this much either way,
    /// ms (frames keep their order).
    #[arg(long, default_value_t = 0.0)]
    pub delay_jitter_ms: f64,
    /// Share of the frames lost on the way (0..1), seeded by --seed.
    #[arg(long, default_value_t = 0.0)]
    pub drop_rate: f64,
    /// With --detector cnn or classical: this fixed servo time per frame
    /// in the delay instead of the measured one, ms (runs that do not
    /// depend on the machine's load).
    #[arg(long)]
    pub processing_ms: Option<f64>,
    /// Threads of a sweep (default: one per core).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// End a run once ||e|| has stayed below the threshold this long, s
    /// (a sweep's runs then cost what they need; "for good" means for
    /// this long).
    #[arg(long)]
    pub stop_after_converged: Option<f64>,
    /// ONNX model for --detector cnn (default: models/corners.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// --detector cnn without the sub-pixel edge refinement.
    #[arg(long)]
    pub no_refine: bool,
    /// --detector cnn without rebuilding a corner the image does not show
    /// from the other three.
    #[arg(long)]
    pub no_complete: bool,
    /// Without the frame-to-frame check that leaves a corner jumping on its
    /// own out of the law.
    #[arg(long)]
    pub no_track: bool,
    /// Without verifying each detection against the print (the servo then
    /// flies on whatever four corners the detector reports).
    #[arg(long)]
    pub no_verify: bool,
    /// Simulated seconds (default: 90, enough for lambda = 0.1).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Start pose "x,y,z,yaw_deg" (default: the paper's).
    #[arg(long)]
    pub start: Option<String>,
    /// Gaussian pixel noise on the truth detector's corners (std, px).
    #[arg(long, default_value_t = 0.0)]
    pub noise_px: f64,
    /// Output folder for the CSV and the plots.
    #[arg(long, default_value = "out/sim")]
    pub out: PathBuf,
    /// Skip the plots (CSV and summary only).
    #[arg(long)]
    pub no_plots: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Fly N seeded random starts per world instead of one run.
    #[arg(long)]
    pub sweep: Option<usize>,
    /// First seed of the sweep (runs use seed, seed+1, ...).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn parse_start(s: &str) -> Result<Pose4, SimError> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| SimError::Config(format!("--start '{s}': {e} (expected x,y,z,yaw_deg)")))?;
    match v.as_slice() {
        [x, y, z, yaw] if v.iter().all(|a| a.is_finite()) => Ok(Pose4 {
            position: [*x, *y, *z],
            yaw: yaw.to_radians(),
        }),
        _ => Err(SimError::Config(format!(
            "--start '{s}': expected four finite numbers x,y,z,yaw_deg"
        ))),
    }
}

impl SimArgs {
    /// The configuration these arguments describe, for one world.
    pub fn config(&self, world: WorldKind) -> Result<SimConfig, SimError> {
        let mut config = SimConfig {
            world,
            ..SimConfig::default()
        };
        config.servo.law.gain = match self.gain {
            GainKind::Constant => Gain::Constant { lambda: self.lambda },
            GainKind::Adaptive => Gain::Adaptive {
                at_zero: self.gain_at_zero,
                at_infinity: self.gain_at_infinity,
                slope_at_zero: self.gain_slope,
            },
            GainKind::Predictive => Gain::Constant {
                lambda: self.predictive_lambda,
            },
        };
        let ms = |name: &str, v: f64| -> Result<f64, SimError> {
            if v.is_finite() && v >= 0.0 {
                Ok(v / 1000.0)
            } else {
                Err(SimError::Config(format!("--{name} {v} must be >= 0")))
            }
        };
        if self.predict || self.gain == GainKind::Predictive {
            let prediction = PredictionConfig {
                delay: ms("predict-delay-ms", self.predict_delay_ms.unwrap_or(self.delay_ms))?,
                velocity_time_constant: self.velocity_time_constant,
                yaw_rate_time_constant: self.yaw_rate_time_constant,
                lag_compensation: !self.no_lag_compensation,
                measurement_weight: self.filter_weight,
                offset_gain: self.velocity_offset_gain,
                ..PredictionConfig::default()
            };
            prediction.validate()?;
            config.servo.prediction = Some(prediction);
        }
        config.delay_jitter = ms("delay-jitter-ms", self.delay_jitter_ms)?;
        if !(0.0..1.0).contains(&self.drop_rate) {
            return Err(SimError::Config(format!(
                "--drop-rate {} must be in [0, 1)",
                self.drop_rate
            )));
        }
        config.drop_rate = self.drop_rate;
        config.channel_seed = self.seed;
        config.fixed_processing = self.processing_ms.map(|p| ms("processing-ms", p)).transpose()?;
        config.servo.law.interaction = self.interaction;
        config.servo.law.damping = self.damping.unwrap_or(match self.gain {
            GainKind::Predictive => crate::servo::params::PREDICTIVE_DAMPING,
            _ => 0.0,
        });
        config.servo.law.reduction = self.reduction.unwrap_or(match self.gain {
            GainKind::Predictive => Reduction::VirtualCamera,
            _ => Reduction::LeastSquares,
        });
        let goal_depth = config.goal.position[1].abs() - config.servo.law.camera_mount.translation[0];
        config.servo.depth = match self.depth {
            DepthKind::TargetSize => DepthMode::TargetSize {
                width: 0.30,
                height: 0.20,
                fallback: goal_depth,
            },
            DepthKind::Fixed => DepthMode::Fixed { depth: goal_depth },
        };
        config.servo.convention = self.convention;
        if !(self.delay_ms.is_finite() && self.delay_ms >= 0.0) {
            return Err(SimError::Config(format!("--delay-ms {} must be >= 0", self.delay_ms)));
        }
        config.perception_delay = self.delay_ms / 1000.0;
        config.measured_delay = self.detector != DetectorKind::Truth;
        if self.no_track {
            config.servo.track = None;
        }
        if self.no_verify {
            config.servo.verify = None;
        }
        config.duration = self.duration.unwrap_or(match self.gain {
            GainKind::Constant => 90.0,
            GainKind::Adaptive => 30.0,
            GainKind::Predictive => 20.0,
        });
        if let Some(s) = &self.start {
            config.start = parse_start(s)?;
        }
        if let Some(hold) = self.stop_after_converged {
            if !(hold.is_finite() && hold > 0.0) {
                return Err(SimError::Config(format!("--stop-after-converged {hold} must be > 0")));
            }
            config.stop_after_converged_s = Some(hold);
        }
        config.servo.law.validate()?;
        Ok(config)
    }

    fn detector(&self, seed: u64) -> Result<BoxedDetector, SimError> {
        Ok(match self.detector {
            DetectorKind::Truth => Box::new(TruthDetector::new(self.noise_px, false, seed)),
            DetectorKind::Classical => Box::new(ClassicalDetector::default()),
            DetectorKind::Cnn => Box::new(
                CnnDetector::load(CnnConfig {
                    model: self.model.clone().unwrap_or_else(default_model_path),
                    refine: (!self.no_refine).then(RefineConfig::default),
                    completion: (!self.no_complete).then(CompletionConfig::default),
                    ..CnnConfig::default()
                })
                .map_err(|e| SimError::Config(e.to_string()))?,
            ),
        })
    }
}

/// Runs `deep_ibvs sim` and writes to `stdout`.
pub fn main(args: &SimArgs, stdout: &mut dyn Write) -> Result<(), SimError> {
    match args.sweep {
        Some(n) => run_sweep(args, n, stdout),
        None => run_single(args, stdout),
    }
}

fn run_single(args: &SimArgs, stdout: &mut dyn Write) -> Result<(), SimError> {
    let world = args.world.unwrap_or(WorldKind::Ideal);
    let config = args.config(world)?;
    let detector = args.detector(args.seed)?;
    let detector_name = detector.name().to_string();
    let result = run(&config, detector)?;
    std::fs::create_dir_all(&args.out)?;
    let csv = args.out.join("run.csv");
    write_csv(&result.records, &csv)?;
    let mut plots = Vec::new();
    if !args.no_plots {
        let title = format!(
            "deep_ibvs sim: world {world}, detector {detector_name}, gain {:?}",
            config.servo.law.gain
        );
        plots = write_plots(&result.records, &args.out, &title)?;
    }
    let s = &result.summary;
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(s).unwrap_or_default(),
    )?;
    if args.json {
        writeln!(stdout, "{}", serde_json::to_string(s).unwrap_or_default())?;
    } else {
        writeln!(stdout, "world {}  detector {}  gain {}", s.world, s.detector, s.gain)?;
        match s.convergence_time_s {
            Some(t) => writeln!(stdout, "converged: yes, ||e|| < 0.01 from t = {t:.2} s")?,
            None => writeln!(stdout, "converged: no")?,
        }
        if let Some(t) = s.true_convergence_time_s {
            writeln!(stdout, "true corners' ||e|| < 0.01 from t = {t:.2} s")?;
        }
        writeln!(
            stdout,
            "largest command: {:.3} m/s horizontal, {:.3} m/s vertical, {:.3} rad/s yaw (within limits: {})",
            s.max_command[0], s.max_command[1], s.max_command[2], s.commands_within_limits
        )?;
        writeln!(
            stdout,
            "final ||e|| {:.5}   initial ||e|| {:.4}",
            s.final_error_norm, s.initial_error_norm
        )?;
        writeln!(
            stdout,
            "final position error {:.4} m   min wall distance {:.3} m   crashed {}",
            s.final_position_error_m, s.min_wall_distance_m, s.crashed
        )?;
        writeln!(
            stdout,
            "frames {} (lost {})   {:.1} s simulated in {:.2} s ({:.0}x real time)",
            s.frames, s.frames_lost, s.simulated_s, s.wall_clock_s, s.real_time_factor
        )?;
        writeln!(stdout, "wrote {}", csv.display())?;
        for p in plots {
            writeln!(stdout, "wrote {}", p.display())?;
        }
    }
    Ok(())
}

fn opt_s(t: Option<f64>) -> String {
    t.map_or("-".to_string(), |t| format!("{t:.1}"))
}

/// The per-world table of a sweep (Markdown).
pub fn sweep_table(rows: &[SweepSummary]) -> String {
    let mut out = String::from(
        "| world | success | median / p95 convergence, s | true corners: median / p95, s | closest to the wall, m | final position error, median / max, m | crashes | commands within limits |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {}/{} ({:.0} %) | {} / {} | {} / {} | {:.3} | {:.4} / {:.4} | {} | {} |\n",
            r.world,
            r.successes,
            r.runs,
            100.0 * r.success_rate,
            opt_s(r.median_convergence_time_s),
            opt_s(r.p95_convergence_time_s),
            opt_s(r.median_true_convergence_time_s),
            opt_s(r.p95_true_convergence_time_s),
            r.min_wall_distance_m,
            r.median_final_position_error_m,
            r.max_final_position_error_m,
            r.crashes,
            if r.commands_within_limits { "yes" } else { "no" },
        ));
    }
    out
}

fn run_sweep(args: &SimArgs, runs: usize, stdout: &mut dyn Write) -> Result<(), SimError> {
    let worlds: Vec<WorldKind> = match args.world {
        Some(w) => vec![w],
        None => WorldKind::ALL.to_vec(),
    };
    let started = std::time::Instant::now();
    let bases: Vec<SimConfig> = worlds.iter().map(|w| args.config(*w)).collect::<Result<_, _>>()?;
    let make = |seed: u64| args.detector(seed);
    let jobs = args.jobs.unwrap_or_else(default_jobs).max(1);
    let results = sweep_worlds(&bases, &StartDistribution::default(), runs, args.seed, jobs, &make)?;
    let per_world: Vec<SweepSummary> = results.into_iter().map(|(s, _)| s).collect();
    let total_runs: usize = per_world.iter().map(|s| s.runs).sum();
    let total_ok: usize = per_world.iter().map(|s| s.successes).sum();
    let failures: Vec<_> = per_world
        .iter()
        .flat_map(|s| {
            s.failed_seeds
                .iter()
                .map(|seed| json!({"world": s.world, "seed": seed}))
                .collect::<Vec<_>>()
        })
        .collect();
    let rate = if total_runs == 0 {
        0.0
    } else {
        total_ok as f64 / total_runs as f64
    };
    let wall = started.elapsed().as_secs_f64();
    if args.json {
        for summary in &per_world {
            writeln!(stdout, "{}", serde_json::to_string(summary).unwrap_or_default())?;
        }
        let line = json!({
            "success_rate": rate,
            "runs": total_runs,
            "successes": total_ok,
            "failures": failures,
            "failed_seeds": per_world.iter().flat_map(|w| w.failed_seeds.clone()).collect::<Vec<_>>(),
            "seed": args.seed,
            "jobs": jobs,
            "wall_clock_s": wall,
        });
        writeln!(stdout, "{line}")?;
    } else {
        for summary in &per_world {
            writeln!(
                stdout,
                "{:<13} {}/{} succeeded ({:.1}%), crashes {}, median convergence {}, failed seeds {:?}",
                summary.world,
                summary.successes,
                summary.runs,
                100.0 * summary.success_rate,
                summary.crashes,
                summary
                    .median_convergence_time_s
                    .map_or("-".to_string(), |t| format!("{t:.1} s")),
                summary.failed_seeds
            )?;
        }
        write!(stdout, "{}", sweep_table(&per_world))?;
        writeln!(
            stdout,
            "overall: {total_ok}/{total_runs} succeeded ({:.1}%) in {wall:.1} s on {jobs} threads",
            100.0 * rate
        )?;
    }
    Ok(())
}
