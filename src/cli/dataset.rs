//! `deep_ibvs dataset`: labelled synthetic images for training and
//! evaluation.

use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::dataset::{write_dataset, DatasetConfig, DatasetError};
use crate::plant::world::WorldKind;

/// Options of `deep_ibvs dataset`.
#[derive(Debug, Clone, Args)]
pub struct DatasetArgs {
    /// Output folder (images/, labels.jsonl, dataset.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of images.
    #[arg(long, default_value_t = 1000)]
    pub count: usize,
    /// Dataset seed; a held-out set must use a seed not used for training.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Worlds to draw from (comma-separated; default: all six).
    #[arg(long, value_delimiter = ',')]
    pub worlds: Vec<WorldKind>,
    /// Render clean frames: no noise, blur or JPEG artefacts.
    #[arg(long)]
    pub no_augment: bool,
    /// Keep each world as it is (no walls, distractors or effects mixed in).
    #[arg(long)]
    pub no_mix: bool,
    /// Share of views with one or two corners outside the image.
    #[arg(long, default_value_t = 0.1)]
    pub partial_fraction: f64,
    /// Distance of the drone from the wall, "MIN,MAX" in m (default 0.45,3.2).
    #[arg(long, value_delimiter = ',')]
    pub wall_distance: Option<Vec<f64>>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `deep_ibvs dataset`.
pub fn main(args: &DatasetArgs, stdout: &mut dyn Write) -> Result<(), DatasetError> {
    if !(0.0..=1.0).contains(&args.partial_fraction) {
        return Err(DatasetError::Config(format!(
            "--partial-fraction {} must be in [0, 1]",
            args.partial_fraction
        )));
    }
    let wall_distance = match args.wall_distance.as_deref() {
        None => DatasetConfig::default().wall_distance,
        Some([lo, hi]) if lo.is_finite() && hi.is_finite() && 0.2 <= *lo && lo < hi => (*lo, *hi),
        Some(v) => {
            return Err(DatasetError::Config(format!(
                "--wall-distance {v:?}: expected MIN,MAX with 0.2 <= MIN < MAX"
            )))
        }
    };
    let config = DatasetConfig {
        wall_distance,
        worlds: if args.worlds.is_empty() {
            WorldKind::ALL.to_vec()
        } else {
            args.worlds.clone()
        },
        augment: !args.no_augment,
        mix_worlds: !args.no_mix,
        partial_fraction: args.partial_fraction,
        ..DatasetConfig::default()
    };
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(args.count as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} images, {per_sec}, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message("rendering");
    let progress = |n: usize| bar.set_position(n as u64);
    let summary = write_dataset(&config, &args.out, args.count, args.seed, &progress)?;
    bar.finish_and_clear();
    writeln!(stdout, "{}", serde_json::to_string(&summary).unwrap_or_default()).map_err(|e| DatasetError::Io {
        path: args.out.clone(),
        source: e,
    })?;
    Ok(())
}
