//! Seeded random starts: how often the servo succeeds from anywhere the
//! drone could plausibly start with the target in view.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{desired_corners, ground_truth, run, SimConfig, SimError, SimSummary};
use crate::ibvs::Pose4;
use crate::plant::world::World;
use crate::servo::BoxedDetector;

/// Ranges the random starts are drawn from (DESIGN section 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartDistribution {
    /// Lateral offset from the target centre along the wall, m (+/-).
    pub lateral: f64,
    /// Distance from the wall, m.
    pub wall_distance: (f64, f64),
    /// Height, m.
    pub height: (f64, f64),
    /// Yaw offset from facing the wall, rad (+/-).
    pub yaw: f64,
    /// Margin the four corners must keep from the image border, px.
    pub margin_px: f64,
}

impl Default for StartDistribution {
    /// Lateral within +/-1 m, 1.5-3 m from the wall, 0.6-1.6 m high, yaw
    /// within +/-15 deg, all corners 10 px inside the image.
    fn default() -> Self {
        Self {
            lateral: 1.0,
            wall_distance: (1.5, 3.0),
            height: (0.6, 1.6),
            yaw: 15f64.to_radians(),
            margin_px: 10.0,
        }
    }
}

/// Draws a start from which the whole target is in view (rejection sampling).
pub fn random_start(config: &SimConfig, dist: &StartDistribution, seed: u64) -> Result<Pose4, SimError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let world = World::with_seed(config.world, config.world_seed);
    for _ in 0..10_000 {
        let pose = Pose4 {
            position: [
                rng.gen_range(-dist.lateral..=dist.lateral),
                -rng.gen_range(dist.wall_distance.0..=dist.wall_distance.1),
                rng.gen_range(dist.height.0..=dist.height.1),
            ],
            yaw: std::f64::consts::FRAC_PI_2 + rng.gen_range(-dist.yaw..=dist.yaw),
        };
        let gt = ground_truth(
            &world,
            &config.servo.camera,
            &pose.camera_pose(&config.servo.law.camera_mount),
            0.0,
        );
        if gt
            .corners
            .iter()
            .all(|c| config.servo.camera.contains(c, dist.margin_px))
        {
            return Ok(pose);
        }
    }
    Err(SimError::Config(
        "no start with the target in view in 10000 draws".into(),
    ))
}

/// One sweep's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    pub world: String,
    pub runs: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub failed_seeds: Vec<u64>,
    pub median_convergence_time_s: Option<f64>,
    pub crashes: usize,
}

/// One run of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRun {
    pub seed: u64,
    pub start: Pose4,
    pub summary: SimSummary,
}

/// Flies `runs` seeded random starts (seeds `seed`, `seed + 1`, ...).
/// `make_detector` gives each run a fresh detector.
pub fn sweep(
    base: &SimConfig,
    dist: &StartDistribution,
    runs: usize,
    seed: u64,
    make_detector: &(dyn Fn(u64) -> Result<BoxedDetector, SimError> + Sync),
) -> Result<(SweepSummary, Vec<SweepRun>), SimError> {
    // Fail early if the goal itself is unusable.
    desired_corners(base, &World::with_seed(base.world, base.world_seed))?;
    let seeds: Vec<u64> = (0..runs as u64).map(|i| seed.wrapping_add(i)).collect();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(runs.max(1));
    let chunk = seeds.len().div_ceil(threads.max(1)).max(1);
    let results: Vec<Result<SweepRun, SimError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|&s| {
                            let start = random_start(base, dist, s)?;
                            let config = SimConfig { start, ..base.clone() };
                            let detector = make_detector(s)?;
                            let result = run(&config, detector)?;
                            Ok(SweepRun {
                                seed: s,
                                start,
                                summary: result.summary,
                            })
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| {
                h.join()
                    .unwrap_or_else(|_| vec![Err(SimError::Config("a sweep worker panicked".into()))])
            })
            .collect()
    });
    let runs_done: Vec<SweepRun> = results.into_iter().collect::<Result<_, _>>()?;
    let successes = runs_done
        .iter()
        .filter(|r| r.summary.converged && !r.summary.crashed)
        .count();
    let mut times: Vec<f64> = runs_done.iter().filter_map(|r| r.summary.convergence_time_s).collect();
    times.sort_by(|a, b| a.total_cmp(b));
    let summary = SweepSummary {
        world: base.world.to_string(),
        runs: runs_done.len(),
        successes,
        success_rate: if runs_done.is_empty() {
            0.0
        } else {
            successes as f64 / runs_done.len() as f64
        },
        failed_seeds: runs_done
            .iter()
            .filter(|r| !r.summary.converged || r.summary.crashed)
            .map(|r| r.seed)
            .collect(),
        median_convergence_time_s: times.get(times.len() / 2).copied(),
        crashes: runs_done.iter().filter(|r| r.summary.crashed).count(),
    };
    Ok((summary, runs_done))
}
