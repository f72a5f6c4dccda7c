//! `deep_ibvs eval-scenes`: the servo's perception (frame checks, CNN,
//! alignment, verification; what `ServoCore` would fly on) judged on the
//! second scene generator's frames ([`crate::dataset::scenes`]), which the
//! plant's renderer did not make and whose photographs training never saw;
//! and `deep_ibvs scenes`, which writes such frames as a labelled dataset
//! (the training split's photographs for training).

use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use serde::Serialize;

use crate::dataset::scenes::{absent_scene, scene, AbsentCategory, PhotoLibrary, PhotoSplit, SceneCategory};
use crate::dataset::Label;
use crate::ibvs::{Corners, PinholeCamera};
use crate::image::RgbImage;
use crate::perception::Frame;
use crate::servo::{ServoConfig, ServoCore};

/// Options of `deep_ibvs eval-scenes`.
#[derive(Debug, Clone, Args)]
pub struct EvalScenesArgs {
    /// Frames per category with the print.
    #[arg(long, default_value_t = 40)]
    pub per_category: usize,
    /// Frames per category without the print.
    #[arg(long, default_value_t = 120)]
    pub absent_per_category: usize,
    #[arg(long, default_value_t = 7000)]
    pub seed: u64,
    /// Use at most this many photographs (evenly spread); all by default.
    #[arg(long)]
    pub photos: Option<usize>,
    /// The photographs' split; evaluation is the honest one.
    #[arg(long, value_enum, default_value_t = PhotoSplit::Evaluation)]
    pub split: PhotoSplit,
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Without the direct alignment (edge refinement only).
    #[arg(long)]
    pub no_align: bool,
    /// Without the verification against the print.
    #[arg(long)]
    pub no_verify: bool,
    /// Write every frame with its detection drawn into this folder.
    #[arg(long)]
    pub draw: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Also print why frames with the print were rejected, per category.
    #[arg(long)]
    pub reasons: bool,
    /// Calibrate the verification: run without it, score every detection
    /// against the print, and print the false accepts and rejects at
    /// several thresholds.
    #[arg(long)]
    pub calibrate: bool,
}

/// One category's row of the table of frames with the print.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SceneRow {
    pub category: String,
    pub frames: usize,
    pub accepted: usize,
    /// Mean corner error, px, with a rejected frame counted as 100 px.
    pub mean_px: f64,
    /// Frames rejected or with a mean corner error over 10 px.
    pub share_over_10px: f64,
    /// Median of the accepted frames' mean corner errors, px.
    pub median_accepted_px: f64,
    /// Accepted frames with a mean corner error over 20 px.
    pub wrong_accepts: usize,
    /// Accepted frames with one corner or more over 5 px off: a
    /// misplaced corner, which the mean over four corners dilutes.
    pub corner_over_5px: usize,
}

/// One category's row of the table of frames without the print.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AbsentRow {
    pub category: String,
    pub frames: usize,
    /// Frames the servo would have flown on.
    pub accepted: usize,
}

/// Per category: the frames' mean corner errors (`None` = rejected).
/// Per frame: its category and, when accepted, the mean and the largest
/// corner error, px.
pub fn scene_rows(results: &[(String, Option<(f64, f64)>)]) -> Vec<SceneRow> {
    let mut names: Vec<String> = Vec::new();
    for (c, _) in results {
        if !names.contains(c) {
            names.push(c.clone());
        }
    }
    names.push("all".into());
    names
        .into_iter()
        .map(|name| {
            let frames_of: Vec<Option<(f64, f64)>> = results
                .iter()
                .filter(|(c, _)| name == "all" || *c == name)
                .map(|(_, e)| *e)
                .collect();
            let corner_over_5px = frames_of.iter().flatten().filter(|(_, worst)| *worst > 5.0).count();
            let sel: Vec<Option<f64>> = frames_of.iter().map(|e| e.map(|(mean, _)| mean)).collect();
            let mut accepted: Vec<f64> = sel.iter().flatten().copied().collect();
            accepted.sort_by(|a, b| a.total_cmp(b));
            let frames = sel.len();
            let counted: f64 = sel.iter().map(|e| e.unwrap_or(100.0)).sum();
            SceneRow {
                category: name,
                frames,
                accepted: accepted.len(),
                mean_px: if frames == 0 { f64::NAN } else { counted / frames as f64 },
                share_over_10px: if frames == 0 {
                    0.0
                } else {
                    sel.iter().filter(|e| e.map_or(true, |v| v > 10.0)).count() as f64 / frames as f64
                },
                median_accepted_px: if accepted.is_empty() {
                    f64::NAN
                } else {
                    accepted[accepted.len() / 2]
                },
                wrong_accepts: accepted.iter().filter(|e| **e > 20.0).count(),
                corner_over_5px,
            }
        })
        .collect()
}

fn mean_error(a: &Corners, b: &Corners) -> f64 {
    (0..4).map(|i| (a[i] - b[i]).norm()).sum::<f64>() / 4.0
}

/// The servo the evaluation judges: the paper's configuration with the
/// options applied, no tracker (every frame stands alone).
pub fn servo_for(args: &EvalScenesArgs) -> Result<ServoCore, String> {
    let mut config = ServoConfig::paper();
    if let Some(m) = &args.model {
        config.model = m.clone();
    }
    if args.no_align {
        config.align = None;
    }
    if args.no_verify || args.calibrate {
        config.verify = None;
    }
    config.track = None;
    ServoCore::new(config).map_err(|e| e.to_string())
}

fn load_print() -> Result<RgbImage, String> {
    super::detect::load_rgb(&crate::perception::verify::default_template_path())
}

/// Both tables: with the print per [`SceneCategory`], without it per
/// [`AbsentCategory`].
pub fn evaluate(
    args: &EvalScenesArgs,
    photos: &PhotoLibrary,
    servo: &mut ServoCore,
) -> Result<(Vec<SceneRow>, Vec<AbsentRow>), String> {
    let print = load_print()?;
    let lookalike = crate::plant::texgen::generate_lookalike_texture();
    let camera = PinholeCamera::paper();
    if let Some(dir) = &args.draw {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let mut results = Vec::new();
    let mut reasons = std::collections::BTreeMap::new();
    let template = crate::perception::verify::PrintTemplate::load(
        &crate::perception::verify::default_template_path(),
        crate::perception::verify::VerifyConfig::default(),
    )
    .map_err(|e| e.to_string())?;
    // (with the print and within 3 px, score, turned) of every detection,
    // for --calibrate; a detection more than 3 px off is neither.
    let mut scored: Vec<(bool, f64, f64)> = Vec::new();
    let mut score_of = |image: &RgbImage, det: &crate::perception::Detection, error: Option<f64>| {
        if args.calibrate && error.map_or(true, |e| e <= 3.0) {
            let raw = crate::perception::preprocess::RawImage::rgb8(image.width, image.height, &image.data);
            let v = template.check_exact(&raw, &det.corners);
            scored.push((error.is_some(), v.score, v.turned));
        }
    };
    for category in SceneCategory::ALL {
        for i in 0..args.per_category {
            let s = scene(photos, &print, &camera, category, args.seed, i as u64).map_err(|e| e.to_string())?;
            let got = servo.perceive(&Frame::rgb(0.0, &s.image));
            let error = got.as_ref().ok().map(|d| mean_error(&d.corners, &s.corners));
            if let Ok(d) = &got {
                score_of(&s.image, d, error);
            }
            if let Some(dir) = &args.draw {
                let mut img = s.image.clone();
                if let Ok(d) = &got {
                    super::detect::draw_corners(&mut img, d);
                }
                let tag = error.map_or("rejected".to_string(), |e| format!("{e:.1}px"));
                img.save_png(&dir.join(format!("{category}_{i:03}_{tag}.png")))
                    .map_err(|e| e.to_string())?;
            }
            if let (Err(e), true) = (&got, args.reasons) {
                let text = super::reason_key(&e.to_string());
                *reasons.entry((category.to_string(), text)).or_insert(0usize) += 1;
            }
            let worst = got
                .as_ref()
                .ok()
                .map(|d| (0..4).map(|k| (d.corners[k] - s.corners[k]).norm()).fold(0.0, f64::max));
            results.push((category.to_string(), error.zip(worst)));
        }
    }
    let mut absent = Vec::new();
    for category in AbsentCategory::ALL {
        let mut accepted = 0;
        for i in 0..args.absent_per_category {
            let img =
                absent_scene(photos, &lookalike, &camera, category, args.seed, i as u64).map_err(|e| e.to_string())?;
            let got = servo.perceive(&Frame::rgb(0.0, &img));
            if let Ok(d) = got {
                score_of(&img, &d, None);
                accepted += 1;
                if let Some(dir) = &args.draw {
                    eprintln!("accepted without the print: {category} {i}: {}", d.source);
                    let mut img = img.clone();
                    super::detect::draw_corners(&mut img, &d);
                    img.save_png(&dir.join(format!("absent_{category}_{i:03}.png")))
                        .map_err(|e| e.to_string())?;
                }
            }
        }
        absent.push(AbsentRow {
            category: category.to_string(),
            frames: args.absent_per_category,
            accepted,
        });
    }
    let total = absent.iter().map(|r| r.frames).sum();
    let total_accepted = absent.iter().map(|r| r.accepted).sum();
    absent.push(AbsentRow {
        category: "all".into(),
        frames: total,
        accepted: total_accepted,
    });
    if args.calibrate {
        let positives = scored.iter().filter(|s| s.0).count();
        let negatives = scored.iter().filter(|s| !s.0).count();
        eprintln!(
            "calibration: {positives} detections of the print within 3 px, {negatives} detections without the print"
        );
        let mut pos: Vec<f64> = scored.iter().filter(|s| s.0).map(|s| s.1).collect();
        pos.sort_by(|a, b| a.total_cmp(b));
        if !pos.is_empty() {
            eprintln!(
                "  scores with the print: min {:.3}, 1 % {:.3}, 5 % {:.3}, median {:.3}",
                pos[0],
                pos[pos.len() / 100],
                pos[pos.len() / 20],
                pos[pos.len() / 2]
            );
        }
        for threshold in [0.5, 0.6, 0.7, 0.75, 0.8, 0.85] {
            let passes = |s: &&(bool, f64, f64)| s.1 >= threshold && s.1 > s.2;
            let fa = scored.iter().filter(|s| !s.0).filter(passes).count();
            let fr = scored.iter().filter(|s| s.0).filter(|s| !passes(s)).count();
            eprintln!("  threshold {threshold:.2}: {fa} false accepts, {fr} false rejects");
        }
        let worst = scored
            .iter()
            .filter(|s| !s.0 && s.1 > s.2)
            .map(|s| s.1)
            .fold(f64::NEG_INFINITY, f64::max);
        eprintln!("  highest passing-order score without the print: {worst:.3}");
    }
    for ((category, reason), n) in &reasons {
        eprintln!("{category}: {n} x {reason}");
    }
    Ok((scene_rows(&results), absent))
}

/// Runs `deep_ibvs eval-scenes`.
pub fn main(args: &EvalScenesArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let photos = PhotoLibrary::load(args.split, args.photos).map_err(|e| e.to_string())?;
    let mut servo = servo_for(args)?;
    let (rows, absent) = evaluate(args, &photos, &mut servo)?;
    let io = |e: std::io::Error| e.to_string();
    if args.json {
        let out = serde_json::json!({ "with_print": rows, "without_print": absent });
        writeln!(stdout, "{out}").map_err(io)?;
        return Ok(());
    }
    writeln!(
        stdout,
        "{} photographs ({:?} split), seed {}\n",
        photos.photos.len(),
        photos.split,
        args.seed
    )
    .map_err(io)?;
    writeln!(
        stdout,
        "| category | frames | accepted | mean px (rejected = 100) | over 10 px or rejected | median of accepted, px | accepted over 20 px | accepted with a corner over 5 px |"
    )
    .map_err(io)?;
    writeln!(stdout, "|---|---|---|---|---|---|---|---|").map_err(io)?;
    for r in &rows {
        writeln!(
            stdout,
            "| {} | {} | {} | {:.2} | {:.1} % | {:.2} | {} | {} |",
            r.category,
            r.frames,
            r.accepted,
            r.mean_px,
            100.0 * r.share_over_10px,
            r.median_accepted_px,
            r.wrong_accepts,
            r.corner_over_5px
        )
        .map_err(io)?;
    }
    writeln!(stdout, "\n| without the print | frames | accepted (false accepts) |").map_err(io)?;
    writeln!(stdout, "|---|---|---|").map_err(io)?;
    for r in &absent {
        writeln!(stdout, "| {} | {} | {} |", r.category, r.frames, r.accepted).map_err(io)?;
    }
    Ok(())
}

/// Options of `deep_ibvs scenes`.
#[derive(Debug, Clone, Args)]
pub struct ScenesArgs {
    /// Output folder (images/ and labels.jsonl, as `deep_ibvs dataset`).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1000)]
    pub count: usize,
    #[arg(long, default_value_t = 300)]
    pub seed: u64,
    /// Training by default: the evaluation photographs are never trained on.
    #[arg(long, value_enum, default_value_t = PhotoSplit::Training)]
    pub split: PhotoSplit,
}

/// Runs `deep_ibvs scenes`: `count` frames, the categories in turn.
pub fn write(args: &ScenesArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let photos = PhotoLibrary::load(args.split, None).map_err(|e| e.to_string())?;
    let print = load_print()?;
    let camera = PinholeCamera::paper();
    let labels = crate::dataset::write_labelled(&args.out, args.count, "s", &|_| {}, &|i| {
        let category = SceneCategory::ALL[i % SceneCategory::ALL.len()];
        let index = (i / SceneCategory::ALL.len()) as u64;
        let s = scene(&photos, &print, &camera, category, args.seed, index)?;
        let label = Label {
            image: String::new(),
            width: s.image.width,
            height: s.image.height,
            corners: s.corners.map(|c| [c.x, c.y]),
            visible: s.visible,
            world: format!("scene_{category}"),
            seed: s.seed,
        };
        Ok((s.image, label))
    })
    .map_err(|e| e.to_string())?;
    let meta = serde_json::json!({
        "generator": "scenes",
        "seed": args.seed,
        "count": args.count,
        "split": args.split,
        "photographs": photos.paths,
    });
    let meta_path = args.out.join("dataset.json");
    std::fs::write(&meta_path, serde_json::to_string_pretty(&meta).unwrap_or_default())
        .map_err(|e| format!("{}: {e}", meta_path.display()))?;
    writeln!(
        stdout,
        "wrote {} scenes from {} photographs ({:?} split) to {}",
        labels.len(),
        photos.photos.len(),
        args.split,
        args.out.display()
    )
    .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_count_rejections_as_misses() {
        let results = vec![
            ("plain_wall".to_string(), Some((0.5, 0.9))),
            ("plain_wall".to_string(), None),
            ("dark".to_string(), Some((25.0, 30.0))),
            ("dark".to_string(), Some((1.0, 6.0))),
        ];
        let rows = scene_rows(&results);
        let plain = &rows[0];
        assert_eq!((plain.frames, plain.accepted), (2, 1));
        assert!((plain.mean_px - 50.25).abs() < 1e-9);
        assert_eq!(plain.share_over_10px, 0.5);
        assert_eq!(plain.median_accepted_px, 0.5);
        let dark = &rows[1];
        assert_eq!(dark.wrong_accepts, 1);
        assert_eq!((dark.corner_over_5px, plain.corner_over_5px), (2, 0));
        assert_eq!(dark.share_over_10px, 0.5);
        let all = rows.last().unwrap();
        assert_eq!((all.category.as_str(), all.frames, all.accepted), ("all", 4, 3));
    }
}
