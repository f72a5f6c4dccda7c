//! Labelled synthetic images for training and evaluating corner detectors:
//! the plant's renderer under domain randomization (poses of a tilting
//! quadrotor, every world's effects mixed, distractors, sensor noise, blur,
//! compression), with the four corners in the target's own order.

pub mod augment;
pub mod scenes;

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::ibvs::camera::{CameraMount, PinholeCamera};
use crate::image::RgbImage;
use crate::plant::render::render;
use crate::plant::world::{World, WorldKind};

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("invalid dataset configuration: {0}")]
    Config(String),
    #[error("rendering failed: {0}")]
    Render(String),
    #[error("i/o on {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("image encoding failed: {0}")]
    Encode(String),
    #[error("bad label file {path}, line {line}: {message}")]
    Label {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Ranges the views are drawn from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetConfig {
    pub worlds: Vec<WorldKind>,
    pub camera: PinholeCamera,
    /// Lateral offset of the drone from the target centre, m (+/-).
    pub lateral: f64,
    /// Distance of the drone from the wall, m.
    pub wall_distance: (f64, f64),
    /// Height, m.
    pub height: (f64, f64),
    /// Yaw away from pointing at the target, rad (+/-).
    pub yaw_off_target: f64,
    /// Roll and pitch of a tilting quadrotor, rad (+/-).
    pub tilt: f64,
    /// Share of views with one or two corners outside the image.
    pub partial_fraction: f64,
    /// Apply sensor noise, blur and JPEG artefacts.
    pub augment: bool,
    /// Mix in other worlds' walls, distractors, occluders and effects.
    pub mix_worlds: bool,
}

impl Default for DatasetConfig {
    /// Every world; the flight envelope of the paper's experiment and of the
    /// sweeps widened (0.45-3.2 m from the wall, lateral +/-1.3 m, 0.4-1.9 m
    /// high, yaw +/-0.35 rad off the target, tilt +/-0.3 rad), 10 % partial
    /// views, augmentation and world mixing on.
    fn default() -> Self {
        Self {
            worlds: WorldKind::ALL.to_vec(),
            camera: PinholeCamera::paper(),
            lateral: 1.3,
            wall_distance: (0.45, 3.2),
            height: (0.4, 1.9),
            yaw_off_target: 0.35,
            tilt: 0.3,
            partial_fraction: 0.1,
            augment: true,
            mix_worlds: true,
        }
    }
}

/// One label line of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Label {
    /// Path of the image, relative to the dataset folder.
    pub image: String,
    pub width: u32,
    pub height: u32,
    /// Pixels, in the target's order (its top-left first, clockwise).
    pub corners: [[f64; 2]; 4],
    /// Per corner: inside the image and not hidden by an occluder.
    pub visible: [bool; 4],
    pub world: String,
    pub seed: u64,
}

/// A rendered, labelled sample.
#[derive(Debug, Clone)]
pub struct Sample {
    pub image: RgbImage,
    pub corners: [Point2<f64>; 4],
    pub visible: [bool; 4],
    pub world: WorldKind,
    pub seed: u64,
}

/// The seed of sample `index` of a dataset with seed `seed` (splitmix64, so
/// that neighbouring datasets share no samples).
pub fn sample_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(index.wrapping_mul(0xbf58_476d_1ce4_e5b9));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn camera_pose(position: Vector3<f64>, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
    let body = Isometry3::from_parts(
        Translation3::from(position),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    );
    body * CameraMount::default().body_from_camera()
}

/// Builds the (possibly mixed) world of one sample.
fn sample_world(config: &DatasetConfig, rng: &mut ChaCha8Rng, seed: u64) -> Result<World, DatasetError> {
    if config.worlds.is_empty() {
        return Err(DatasetError::Config("no worlds to draw from".into()));
    }
    let kind = config.worlds[rng.gen_range(0..config.worlds.len())];
    let mut world = World::with_seed(kind, seed);
    if config.mix_worlds {
        // Mix one other world's ingredient in, so that the detector never
        // learns "brick wall => no distractors" and the like.
        let other = World::with_seed(WorldKind::ALL[rng.gen_range(0..WorldKind::ALL.len())], seed ^ 0x5a5a);
        match rng.gen_range(0..5) {
            0 => world.wall = other.wall,
            1 => world.decals.extend(other.decals.into_iter().skip(1)),
            2 => world.occluder = world.occluder.or(other.occluder),
            3 => world.effects = other.effects,
            _ => {}
        }
        if rng.gen_bool(0.3) {
            world.lighting = other.lighting;
        }
    }
    Ok(world)
}

/// Renders sample `index` of the dataset `(config, seed)`; deterministic.
pub fn generate_sample(config: &DatasetConfig, seed: u64, index: u64) -> Result<Sample, DatasetError> {
    let s = sample_seed(seed, index);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let world = sample_world(config, &mut rng, s)?;
    let cam = config.camera;
    let want_partial = rng.gen_bool(config.partial_fraction.clamp(0.0, 1.0));
    let centre = world
        .target
        .corners_world()
        .iter()
        .fold(Vector3::zeros(), |a, p| a + p.coords)
        / 4.0;
    for _ in 0..1000 {
        let position = Vector3::new(
            centre.x + rng.gen_range(-config.lateral..=config.lateral),
            -rng.gen_range(config.wall_distance.0..=config.wall_distance.1),
            rng.gen_range(config.height.0..=config.height.1),
        );
        let to_target = centre - position;
        let yaw = to_target.y.atan2(to_target.x) + rng.gen_range(-config.yaw_off_target..=config.yaw_off_target);
        let roll = rng.gen_range(-config.tilt..=config.tilt);
        let pitch = rng.gen_range(-config.tilt..=config.tilt);
        let w_t_c = camera_pose(position, roll, pitch, yaw);
        let in_cam = world.target_corners_in_camera(&w_t_c);
        let px: Vec<Option<Point2<f64>>> = in_cam.iter().map(|p| cam.project(p)).collect();
        if px.iter().any(|p| p.is_none()) {
            continue;
        }
        let corners = [0, 1, 2, 3].map(|i| px[i].unwrap_or(Point2::origin()));
        let inside = corners.map(|c| cam.contains(&c, 0.0));
        let n_inside = inside.iter().filter(|v| **v).count();
        // Big enough to be worth detecting: at least 24 px across.
        let span = (corners[1] - corners[0]).norm().max((corners[2] - corners[3]).norm());
        let ok = if want_partial {
            (2..4).contains(&n_inside)
        } else {
            n_inside == 4
        };
        if !ok || span < 24.0 {
            continue;
        }
        let time = rng.gen_range(0.0..60.0);
        let mut image = RgbImage::new(cam.width, cam.height);
        render(&world, &cam, &w_t_c, time, &mut image).map_err(|e| DatasetError::Render(e.to_string()))?;
        let unoccluded = world.corner_visibility(&w_t_c, &cam, time);
        let visible = [0, 1, 2, 3].map(|i| inside[i] && unoccluded[i]);
        if config.augment {
            augment::augment(&mut image, &mut rng)?;
        }
        return Ok(Sample {
            image,
            corners,
            visible,
            world: world.kind,
            seed: s,
        });
    }
    Err(DatasetError::Config(format!(
        "sample {index}: no view with the target found in 1000 draws"
    )))
}

/// Summary of a written dataset.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetSummary {
    pub count: usize,
    pub seed: u64,
    pub per_world: Vec<(String, usize)>,
    pub partial: usize,
    pub with_hidden_corner: usize,
}

/// Writes `count` images as `images/{prefix}NNNNNN.png` and their labels
/// as `labels.jsonl` (one [`Label`] per line, in index order); `make`
/// returns sample `i`'s image and its label (whose `image` field is filled
/// in here). Images are made on every core; the output does not depend on
/// the number of cores. `progress` is called after each image.
pub fn write_labelled(
    out: &Path,
    count: usize,
    prefix: &str,
    progress: &(dyn Fn(usize) + Sync),
    make: &(dyn Fn(usize) -> Result<(RgbImage, Label), DatasetError> + Sync),
) -> Result<Vec<Label>, DatasetError> {
    let images = out.join("images");
    std::fs::create_dir_all(&images).map_err(io_err(&images))?;
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, count.max(1));
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Result<Label, DatasetError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (images, done) = (&images, &done);
                scope.spawn(move || {
                    (t..count)
                        .step_by(threads)
                        .map(|i| {
                            let (image, label) = make(i)?;
                            let name = format!("{prefix}{i:06}.png");
                            let path = images.join(&name);
                            image
                                .save_png(&path)
                                .map_err(|e| DatasetError::Encode(format!("{}: {e}", path.display())))?;
                            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                            progress(n);
                            Ok(Label {
                                image: format!("images/{name}"),
                                ..label
                            })
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut all: Vec<Result<Label, DatasetError>> = Vec::new();
        for h in handles {
            match h.join() {
                Ok(v) => all.extend(v),
                Err(_) => all.push(Err(DatasetError::Config("a dataset worker panicked".into()))),
            }
        }
        all
    });
    let mut labels: Vec<Label> = results.into_iter().collect::<Result<_, _>>()?;
    labels.sort_by(|a, b| a.image.cmp(&b.image));
    let labels_path = out.join("labels.jsonl");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&labels_path).map_err(io_err(&labels_path))?);
    for l in &labels {
        let line = serde_json::to_string(l).map_err(|e| DatasetError::Encode(e.to_string()))?;
        writeln!(f, "{line}").map_err(io_err(&labels_path))?;
    }
    f.flush().map_err(io_err(&labels_path))?;
    Ok(labels)
}

/// Writes `count` samples as `images/NNNNNN.png` plus `labels.jsonl` (one
/// [`Label`] per line) and `dataset.json` (the configuration and seed).
/// `progress` is called after each sample. Samples are rendered on every
/// core; the output does not depend on the number of cores.
pub fn write_dataset(
    config: &DatasetConfig,
    out: &Path,
    count: usize,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<DatasetSummary, DatasetError> {
    let labels = write_labelled(out, count, "", progress, &|i| {
        let sample = generate_sample(config, seed, i as u64)?;
        let label = Label {
            image: String::new(),
            width: sample.image.width,
            height: sample.image.height,
            corners: sample.corners.map(|c| [c.x, c.y]),
            visible: sample.visible,
            world: sample.world.to_string(),
            seed: sample.seed,
        };
        Ok((sample.image, label))
    })?;
    let mut per_world: Vec<(String, usize)> = Vec::new();
    for w in WorldKind::ALL {
        let n = labels.iter().filter(|l| l.world == w.to_string()).count();
        if n > 0 {
            per_world.push((w.to_string(), n));
        }
    }
    let summary = DatasetSummary {
        count: labels.len(),
        seed,
        per_world,
        partial: labels
            .iter()
            .filter(|l| {
                l.corners
                    .iter()
                    .any(|c| !config.camera.contains(&Point2::new(c[0], c[1]), 0.0))
            })
            .count(),
        with_hidden_corner: labels.iter().filter(|l| l.visible.iter().any(|v| !v)).count(),
    };
    let meta_path = out.join("dataset.json");
    let meta = serde_json::json!({ "seed": seed, "count": count, "config": config, "summary": summary });
    std::fs::write(&meta_path, serde_json::to_string_pretty(&meta).unwrap_or_default()).map_err(io_err(&meta_path))?;
    Ok(summary)
}

/// Reads `labels.jsonl` of a dataset folder.
pub fn read_labels(dir: &Path) -> Result<Vec<Label>, DatasetError> {
    let path = dir.join("labels.jsonl");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| DatasetError::Label {
                path: path.clone(),
                line: i + 1,
                message: e.to_string(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_deterministic_and_labelled_in_view() {
        let config = DatasetConfig::default();
        let cam = config.camera;
        for i in 0..6 {
            let a = generate_sample(&config, 42, i).unwrap();
            let b = generate_sample(&config, 42, i).unwrap();
            assert_eq!(a.image, b.image);
            assert_eq!(a.corners, b.corners);
            let inside = a.corners.iter().filter(|c| cam.contains(c, 0.0)).count();
            assert!(inside >= 2);
            // Visible corners are inside the image.
            for (c, v) in a.corners.iter().zip(a.visible.iter()) {
                if *v {
                    assert!(cam.contains(c, 0.0));
                }
            }
        }
        let other = generate_sample(&config, 43, 0).unwrap();
        assert_ne!(other.image, generate_sample(&config, 42, 0).unwrap().image);
    }

    #[test]
    fn target_order_is_kept_under_tilt_and_yaw() {
        // Without a roll beyond 90 deg the target's top-left stays the
        // upper-left-most corner: TL above BL, TL left of TR.
        let config = DatasetConfig {
            augment: false,
            ..DatasetConfig::default()
        };
        for i in 0..20 {
            let s = generate_sample(&config, 7, i).unwrap();
            let [tl, tr, br, bl] = s.corners;
            assert!(tl.x < tr.x && bl.x < br.x, "sample {i}: {:?}", s.corners);
            assert!(tl.y < bl.y && tr.y < br.y, "sample {i}: {:?}", s.corners);
        }
    }

    #[test]
    fn empty_world_list_is_an_error() {
        let config = DatasetConfig {
            worlds: vec![],
            ..DatasetConfig::default()
        };
        assert!(matches!(generate_sample(&config, 1, 0), Err(DatasetError::Config(_))));
    }

    #[test]
    fn written_dataset_reads_back() {
        let dir = std::env::temp_dir().join(format!("deep_ibvs_dataset_{}", std::process::id()));
        let config = DatasetConfig {
            worlds: vec![WorldKind::Ideal, WorldKind::Clutter],
            ..DatasetConfig::default()
        };
        let summary = write_dataset(&config, &dir, 5, 3, &|_| {}).unwrap();
        assert_eq!(summary.count, 5);
        let labels = read_labels(&dir).unwrap();
        assert_eq!(labels.len(), 5);
        for (i, l) in labels.iter().enumerate() {
            assert_eq!(l.image, format!("images/{i:06}.png"));
            assert!(dir.join(&l.image).exists());
            assert!(l.world == "ideal" || l.world == "clutter");
            assert_eq!(l.seed, sample_seed(3, i as u64));
        }
        std::fs::write(dir.join("labels.jsonl"), "{\"image\": 3}\n").unwrap();
        assert!(matches!(read_labels(&dir), Err(DatasetError::Label { line: 1, .. })));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
