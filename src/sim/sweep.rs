//! Seeded random starts: how often the servo succeeds from anywhere the
//! drone could plausibly start with the target in view.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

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

/// One world's sweep: the runs' outcomes and their statistics.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    pub world: String,
    pub runs: usize,
    /// Converged (`||e|| < threshold` for good, by the end) without a crash.
    pub successes: usize,
    pub success_rate: f64,
    pub failed_seeds: Vec<u64>,
    /// Over the successful runs, s.
    pub median_convergence_time_s: Option<f64>,
    pub p95_convergence_time_s: Option<f64>,
    /// The same for the true corners' error (where the drone really is).
    pub median_true_convergence_time_s: Option<f64>,
    pub p95_true_convergence_time_s: Option<f64>,
    /// The closest any run came to the wall (body centre), m.
    pub min_wall_distance_m: f64,
    /// Final distance from the goal: median and largest over all runs, m.
    pub median_final_position_error_m: f64,
    pub max_final_position_error_m: f64,
    pub crashes: usize,
    /// Every command of every run within the saturation limits.
    pub commands_within_limits: bool,
}

/// One run of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRun {
    pub seed: u64,
    pub start: Pose4,
    pub summary: SimSummary,
}

/// The `q`-quantile (nearest rank) of sorted values.
fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted.get(rank.clamp(1, sorted.len()) - 1).copied()
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(|a, b| a.total_cmp(b));
    v
}

/// The statistics of one world's runs.
pub fn summarize_runs(world: &str, runs: &[SweepRun]) -> SweepSummary {
    let ok = |r: &SweepRun| r.summary.converged && !r.summary.crashed;
    let successes = runs.iter().filter(|r| ok(r)).count();
    let times = sorted(
        runs.iter()
            .filter(|r| ok(r))
            .filter_map(|r| r.summary.convergence_time_s)
            .collect(),
    );
    let true_times = sorted(
        runs.iter()
            .filter(|r| !r.summary.crashed)
            .filter_map(|r| r.summary.true_convergence_time_s)
            .collect(),
    );
    let final_errors = sorted(runs.iter().map(|r| r.summary.final_position_error_m).collect());
    SweepSummary {
        world: world.to_string(),
        runs: runs.len(),
        successes,
        success_rate: if runs.is_empty() {
            0.0
        } else {
            successes as f64 / runs.len() as f64
        },
        failed_seeds: runs.iter().filter(|r| !ok(r)).map(|r| r.seed).collect(),
        median_convergence_time_s: quantile(&times, 0.5),
        p95_convergence_time_s: quantile(&times, 0.95),
        median_true_convergence_time_s: quantile(&true_times, 0.5),
        p95_true_convergence_time_s: quantile(&true_times, 0.95),
        min_wall_distance_m: runs
            .iter()
            .map(|r| r.summary.min_wall_distance_m)
            .fold(f64::INFINITY, f64::min),
        median_final_position_error_m: quantile(&final_errors, 0.5).unwrap_or(f64::NAN),
        max_final_position_error_m: final_errors.last().copied().unwrap_or(f64::NAN),
        crashes: runs.iter().filter(|r| r.summary.crashed).count(),
        commands_within_limits: runs.iter().all(|r| r.summary.commands_within_limits),
    }
}

/// One run of a sweep: the start drawn from `seed`, the channel (jitter,
/// drops) seeded from it too.
fn one_run(
    base: &SimConfig,
    dist: &StartDistribution,
    seed: u64,
    make_detector: &(dyn Fn(u64) -> Result<BoxedDetector, SimError> + Sync),
    render_threads: Option<usize>,
) -> Result<SweepRun, SimError> {
    let start = random_start(base, dist, seed)?;
    let config = SimConfig {
        start,
        channel_seed: base.channel_seed ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        render_threads: base.render_threads.or(render_threads),
        ..base.clone()
    };
    let detector = make_detector(seed)?;
    let result = run(&config, detector)?;
    Ok(SweepRun {
        seed,
        start,
        summary: result.summary,
    })
}

/// The worker threads a sweep uses: `jobs`, or one per core.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Flies `runs` seeded random starts (seeds `seed`, `seed + 1`, ...) in
/// each of the worlds `bases` describe, on `jobs` threads that take the
/// (world, seed) runs from one queue. Each run depends on its seed only,
/// so the outcome is the same for any number of jobs (with the truth
/// detector exactly; a detector whose measured time enters the delay
/// varies with the machine's load). `make_detector` gives each run a fresh
/// detector. Returns each world's summary and runs, in the order given.
pub fn sweep_worlds(
    bases: &[SimConfig],
    dist: &StartDistribution,
    runs: usize,
    seed: u64,
    jobs: usize,
    make_detector: &(dyn Fn(u64) -> Result<BoxedDetector, SimError> + Sync),
) -> Result<Vec<(SweepSummary, Vec<SweepRun>)>, SimError> {
    for base in bases {
        // Fail early if the goal itself is unusable.
        desired_corners(base, &World::with_seed(base.world, base.world_seed))?;
    }
    let tasks: Vec<(usize, u64)> = (0..bases.len())
        .flat_map(|w| (0..runs as u64).map(move |i| (w, seed.wrapping_add(i))))
        .collect();
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<Result<SweepRun, SimError>>>> = tasks.iter().map(|_| Mutex::new(None)).collect();
    let threads = jobs.max(1).min(tasks.len().max(1));
    // Runs on several threads keep the cores busy: each renders alone
    // (unless its configuration says otherwise).
    let render_threads = (threads > 1).then_some(1);
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(&(w, s)) = tasks.get(i) else {
                    break;
                };
                let result = one_run(&bases[w], dist, s, make_detector, render_threads);
                if let Ok(mut slot) = slots[i].lock() {
                    *slot = Some(result);
                }
            });
        }
    });
    let mut per_world: Vec<Vec<SweepRun>> = bases.iter().map(|_| Vec::new()).collect();
    for ((w, _), slot) in tasks.iter().zip(slots) {
        let result = slot
            .into_inner()
            .ok()
            .flatten()
            .unwrap_or_else(|| Err(SimError::Config("a sweep worker panicked".into())));
        per_world[*w].push(result?);
    }
    Ok(bases
        .iter()
        .zip(per_world)
        .map(|(base, runs)| (summarize_runs(&base.world.to_string(), &runs), runs))
        .collect())
}

/// Flies `runs` seeded random starts (seeds `seed`, `seed + 1`, ...) in
/// one world, on one thread per core.
pub fn sweep(
    base: &SimConfig,
    dist: &StartDistribution,
    runs: usize,
    seed: u64,
    make_detector: &(dyn Fn(u64) -> Result<BoxedDetector, SimError> + Sync),
) -> Result<(SweepSummary, Vec<SweepRun>), SimError> {
    sweep_worlds(
        std::slice::from_ref(base),
        dist,
        runs,
        seed,
        default_jobs(),
        make_detector,
    )?
    .pop()
    .ok_or_else(|| SimError::Config("empty sweep".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), Some(10.0));
        assert_eq!(quantile(&v, 0.95), Some(19.0));
        assert_eq!(quantile(&[3.0], 0.95), Some(3.0));
        assert_eq!(quantile(&[], 0.5), None);
    }
}
