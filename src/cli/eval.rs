//! `deep_ibvs eval`: corner accuracy of a detector on a labelled dataset,
//! per world (mean and p95 corner error in pixels of the full image, share
//! of frames over 10 px), through the same pipeline the servo uses.

use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point2;
use serde::Serialize;

use super::detect::{load_rgb, ImageDetector};
use crate::dataset::read_labels;
use crate::perception::classical::ClassicalDetector;
use crate::perception::cnn::{default_model_path, CnnConfig, CnnDetector};
use crate::perception::complete::CompletionConfig;
use crate::perception::preprocess::RawImage;
use crate::perception::refine::RefineConfig;
use crate::perception::{DetectError, Detection};

/// Options of `deep_ibvs eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// A folder written by `deep_ibvs dataset` (use a seed not used for training).
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value_t = ImageDetector::Cnn)]
    pub detector: ImageDetector,
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Evaluate only views with all four corners inside the image.
    #[arg(long)]
    pub full_views_only: bool,
    /// Skip the sub-pixel refinement (CNN corners as they come).
    #[arg(long)]
    pub no_refine: bool,
    /// Without rebuilding a corner the image does not show from the other three.
    #[arg(long)]
    pub no_complete: bool,
    /// Judge what the servo would fly on: the frame checks, the CNN (with
    /// the alignment) and the verification against the print (a frame the
    /// servo does not verify counts as rejected).
    #[arg(long)]
    pub servo: bool,
    /// Without the direct alignment of the print (edge refinement only).
    #[arg(long)]
    pub no_align: bool,
    #[arg(long)]
    pub json: bool,
    #[arg(long)]
    pub quiet: bool,
    /// Print why frames were rejected (grouped, without their numbers).
    #[arg(long)]
    pub reasons: bool,
    /// Print each frame the table counts as missed on stderr (rejected, or
    /// its corners in the image over 10 px off on average): its file, the
    /// print's size, and the error or the corners' mean and worst distance.
    #[arg(long)]
    pub misses: bool,
}

/// One world's row of the table.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AccuracyRow {
    pub world: String,
    pub images: usize,
    /// Frames where the detector returned corners that passed its checks.
    pub detected: usize,
    /// Over the corners inside the image of detected frames.
    pub mean_px: f64,
    pub p95_px: f64,
    /// Frames whose mean corner error exceeds 10 px, or with no detection.
    pub share_over_10px: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// One evaluated frame: world, detection (if any), true corners, and which
/// corners are inside the image.
pub type EvaluatedFrame = (String, Option<Detection>, [Point2<f64>; 4], [bool; 4]);

/// The distance to the truth of each corner inside the image, px.
fn inside_errors(d: &Detection, truth: &[Point2<f64>; 4], inside: &[bool; 4]) -> Vec<f64> {
    (0..4)
        .filter(|&i| inside[i])
        .map(|i| (d.corners[i] - truth[i]).norm())
        .collect()
}

/// Whether a detection's corners inside the image are more than 10 px off
/// on average (a NaN corner counts as off): a miss in the table.
fn over_10px(errors: &[f64]) -> bool {
    let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    !errors.is_empty() && (mean.is_nan() || mean > 10.0)
}

/// Builds the table from per-frame results.
pub fn table(frames: &[EvaluatedFrame]) -> Vec<AccuracyRow> {
    let mut worlds: Vec<String> = frames.iter().map(|f| f.0.clone()).collect();
    worlds.sort();
    worlds.dedup();
    worlds.push("all".into());
    worlds
        .into_iter()
        .map(|w| {
            let sel: Vec<_> = frames.iter().filter(|f| w == "all" || f.0 == w).collect();
            let mut errors = Vec::new();
            let mut over = 0usize;
            let mut detected = 0usize;
            for (_, det, truth, inside) in &sel {
                match det {
                    None => over += 1,
                    Some(d) => {
                        detected += 1;
                        let e = inside_errors(d, truth, inside);
                        if over_10px(&e) {
                            over += 1;
                        }
                        errors.extend(e);
                    }
                }
            }
            errors.sort_by(|a, b| a.total_cmp(b));
            AccuracyRow {
                world: w,
                images: sel.len(),
                detected,
                mean_px: if errors.is_empty() {
                    f64::NAN
                } else {
                    errors.iter().sum::<f64>() / errors.len() as f64
                },
                p95_px: percentile(&errors, 0.95),
                share_over_10px: if sel.is_empty() {
                    0.0
                } else {
                    over as f64 / sel.len() as f64
                },
            }
        })
        .collect()
}

/// Runs `deep_ibvs eval`.
pub fn main(args: &EvalArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let labels = read_labels(&args.data).map_err(|e| e.to_string())?;
    let mut cnn = None;
    let mut classical = None;
    let mut servo = None;
    match (args.detector, args.servo) {
        (detector, true) => {
            let mut config = crate::servo::ServoConfig::paper();
            config.detector = match detector {
                ImageDetector::Cnn => crate::servo::DetectorKind::Cnn,
                ImageDetector::Classical => crate::servo::DetectorKind::Classical,
            };
            if let Some(m) = &args.model {
                config.model = m.clone();
            }
            if args.no_align {
                config.align = None;
            }
            config.complete_corners = !args.no_complete;
            config.track = None;
            servo = Some(crate::servo::ServoCore::new(config).map_err(|e| e.to_string())?);
        }
        (ImageDetector::Cnn, false) => {
            cnn = Some(
                CnnDetector::load(CnnConfig {
                    model: args.model.clone().unwrap_or_else(default_model_path),
                    refine: (!args.no_refine).then(RefineConfig::default),
                    completion: (!args.no_complete).then(CompletionConfig::default),
                    align: if args.no_align {
                        None
                    } else {
                        CnnConfig::default().align
                    },
                    // Independent frames: nothing to track from one to the next.
                    track: false,
                    ..CnnConfig::default()
                })
                .map_err(|e| e.to_string())?,
            )
        }
        (ImageDetector::Classical, false) => classical = Some(ClassicalDetector::default()),
    }
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(labels.len() as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("evaluating [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut frames = Vec::new();
    let mut reasons = std::collections::BTreeMap::new();
    for l in &labels {
        bar.inc(1);
        let truth = l.corners.map(|[u, v]| Point2::new(u, v));
        let inside = truth.map(|p| p.x >= 0.0 && p.y >= 0.0 && p.x < l.width as f64 && p.y < l.height as f64);
        if args.full_views_only && !inside.iter().all(|v| *v) {
            continue;
        }
        let img = load_rgb(&args.data.join(&l.image))?;
        let raw = RawImage::rgb8(img.width, img.height, &img.data);
        let result: Result<Detection, DetectError> = match (&mut cnn, &mut classical, &mut servo) {
            (Some(d), _, _) => d.detect_still(&raw),
            (_, Some(d), _) => d.detect_raw(&raw),
            (_, _, Some(s)) => s.perceive(&crate::perception::Frame::rgb(0.0, &img)),
            _ => Err(DetectError::Backend("no detector".into())),
        };
        if let (Err(e), true) = (&result, args.reasons) {
            let text = super::reason_key(&e.to_string());
            let partial = if inside.iter().all(|v| *v) {
                "full view"
            } else {
                "partial view"
            };
            *reasons.entry(format!("{partial}: {text}")).or_insert(0usize) += 1;
        }
        if args.misses {
            if let Some(line) = miss_line(&l.image, &truth, &inside, &result) {
                bar.suspend(|| eprintln!("{line}"));
            }
        }
        frames.push((l.world.clone(), result.ok(), truth, inside));
    }
    bar.finish_and_clear();
    for (reason, n) in &reasons {
        eprintln!("{n} x {reason}");
    }
    let rows = table(&frames);
    if args.json {
        writeln!(stdout, "{}", serde_json::to_string(&rows).unwrap_or_default()).map_err(|e| e.to_string())?;
    } else {
        writeln!(
            stdout,
            "| world | images | detected | mean px | p95 px | frames > 10 px |"
        )
        .map_err(|e| e.to_string())?;
        writeln!(stdout, "|---|---|---|---|---|---|").map_err(|e| e.to_string())?;
        for r in rows {
            writeln!(
                stdout,
                "| {} | {} | {} | {:.2} | {:.2} | {:.1} % |",
                r.world,
                r.images,
                r.detected,
                r.mean_px,
                r.p95_px,
                100.0 * r.share_over_10px
            )
            .map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}

/// One line for a frame the table counts as missed: rejected, or
/// [`over_10px`]; `None` for a frame within 10 px.
fn miss_line(
    image: &str,
    truth: &[Point2<f64>; 4],
    inside: &[bool; 4],
    result: &Result<Detection, DetectError>,
) -> Option<String> {
    let across = (0..4)
        .map(|i| (truth[i] - truth[(i + 2) % 4]).norm())
        .fold(0.0, f64::max);
    match result {
        Err(e) => Some(format!("miss {image} (print {across:.0} px across): {e}")),
        Ok(d) => {
            let errors = inside_errors(d, truth, inside);
            let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
            // NaN stays NaN (f64::max would drop it).
            let worst = errors
                .iter()
                .fold(0.0, |m: f64, &e| if e.is_nan() || e > m { e } else { m });
            over_10px(&errors).then(|| {
                format!(
                    "miss {image} (print {across:.0} px across): corners {mean:.1} px off on average, the worst {worst:.1} ({:?})",
                    d.source
                )
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 x 30 px print's corners.
    fn rectangle() -> [Point2<f64>; 4] {
        [
            Point2::new(10.0, 10.0),
            Point2::new(50.0, 10.0),
            Point2::new(50.0, 40.0),
            Point2::new(10.0, 40.0),
        ]
    }

    #[test]
    fn table_counts_misses_and_large_errors() {
        let truth = rectangle();
        let exact = Detection {
            corners: truth,
            confidence: [1.0; 4],
            source: crate::perception::CornerSource::Detector,
        };
        let off = Detection {
            corners: truth.map(|p| Point2::new(p.x + 20.0, p.y)),
            confidence: [1.0; 4],
            source: crate::perception::CornerSource::Detector,
        };
        let frames = vec![
            ("ideal".to_string(), Some(exact), truth, [true; 4]),
            ("ideal".to_string(), Some(off), truth, [true; 4]),
            ("clutter".to_string(), None, truth, [true; 4]),
        ];
        let rows = table(&frames);
        let ideal = rows.iter().find(|r| r.world == "ideal").unwrap();
        assert_eq!((ideal.images, ideal.detected), (2, 2));
        assert!((ideal.mean_px - 10.0).abs() < 1e-9);
        assert!((ideal.share_over_10px - 0.5).abs() < 1e-9);
        let clutter = rows.iter().find(|r| r.world == "clutter").unwrap();
        assert_eq!(clutter.detected, 0);
        assert_eq!(clutter.share_over_10px, 1.0);
        let all = rows.last().unwrap();
        assert_eq!((all.world.as_str(), all.images), ("all", 3));
        // A NaN corner is a miss, as `--misses` lists it.
        let mut nan = exact;
        nan.corners[0].x = f64::NAN;
        let rows = table(&[("ideal".to_string(), Some(nan), truth, [true; 4])]);
        assert_eq!(rows[0].share_over_10px, 1.0);
    }

    #[test]
    fn a_miss_is_a_rejection_or_corners_over_10_px_on_average_and_a_hit_is_none() {
        let truth = rectangle();
        let shifted = |dx: f64| Detection {
            corners: truth.map(|p| Point2::new(p.x + dx, p.y)),
            confidence: [1.0; 4],
            source: crate::perception::CornerSource::Detector,
        };
        let all = [true; 4];
        assert_eq!(miss_line("a.png", &truth, &all, &Ok(shifted(9.0))), None);
        let off = miss_line("a.png", &truth, &all, &Ok(shifted(12.0))).unwrap();
        assert!(
            off.contains("a.png (print 50 px across)") && off.contains("12.0 px off"),
            "{off}"
        );
        let lost = miss_line("b.png", &truth, &all, &Err(DetectError::TargetLost("gone".into()))).unwrap();
        assert!(lost.starts_with("miss b.png") && lost.contains("gone"), "{lost}");
        // As the table counts: the mean over the corners inside the image.
        let mut one_far = shifted(0.0);
        one_far.corners[1].x += 30.0;
        assert_eq!(miss_line("d.png", &truth, &all, &Ok(one_far)), None, "a mean of 7.5 px");
        let only_far_inside = [false, true, false, false];
        assert!(miss_line("d.png", &truth, &only_far_inside, &Ok(one_far)).is_some());
        let mut nan = shifted(0.0);
        nan.corners[2].x = f64::NAN;
        assert!(miss_line("c.png", &truth, &all, &Ok(nan)).is_some());
    }
}
