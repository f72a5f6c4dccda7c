//! `deep_ibvs annotate DIR`: the paper's automatic annotation of real
//! photos of the target on a plain background (section III-A): grayscale,
//! Canny, then the quadrilateral. Writes `labels.jsonl` in the dataset
//! format, so real photos can join the synthetic data; `--review OUT` draws
//! the labels for a person to check.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::Args;

use super::detect::{draw_corners, load_rgb};
use crate::dataset::Label;
use crate::perception::classical::ClassicalDetector;
use crate::perception::preprocess::RawImage;

/// Options of `deep_ibvs annotate`.
#[derive(Debug, Clone, Args)]
pub struct AnnotateArgs {
    /// Folder of photos (png, jpg, jpeg); labels.jsonl is written into it.
    pub dir: PathBuf,
    /// Write each photo with its label drawn into this folder.
    #[arg(long)]
    pub review: Option<PathBuf>,
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// Runs `deep_ibvs annotate`; prints one line per photo and a summary.
pub fn main(args: &AnnotateArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let mut photos: Vec<PathBuf> = std::fs::read_dir(&args.dir)
        .map_err(|e| format!("{}: {e}", args.dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| is_image(p))
        .collect();
    photos.sort();
    if let Some(r) = &args.review {
        std::fs::create_dir_all(r).map_err(|e| format!("{}: {e}", r.display()))?;
    }
    let mut detector = ClassicalDetector::default();
    let mut labels = Vec::new();
    let mut failed = 0;
    let w = |e: std::io::Error| e.to_string();
    for path in &photos {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let mut img = match load_rgb(path) {
            Ok(i) => i,
            Err(e) => {
                failed += 1;
                writeln!(stdout, "{name}: {e}").map_err(w)?;
                continue;
            }
        };
        match detector.detect_raw(&RawImage::rgb8(img.width, img.height, &img.data)) {
            Ok(det) => {
                labels.push(Label {
                    image: name.clone(),
                    width: img.width,
                    height: img.height,
                    corners: det.corners.map(|c| [c.x, c.y]),
                    visible: [true; 4],
                    world: "photo".into(),
                    seed: 0,
                });
                if let Some(r) = &args.review {
                    draw_corners(&mut img, &det);
                    let out = r.join(Path::new(&name).with_extension("png"));
                    img.save_png(&out).map_err(|e| format!("{}: {e}", out.display()))?;
                }
                writeln!(stdout, "{name}: labelled").map_err(w)?;
            }
            Err(e) => {
                failed += 1;
                writeln!(stdout, "{name}: no label ({e})").map_err(w)?;
            }
        }
    }
    let out = args.dir.join("labels.jsonl");
    let mut text = String::new();
    for l in &labels {
        text.push_str(&serde_json::to_string(l).map_err(|e| e.to_string())?);
        text.push('\n');
    }
    std::fs::write(&out, text).map_err(|e| format!("{}: {e}", out.display()))?;
    writeln!(
        stdout,
        "{} of {} photos labelled, {} without a label; wrote {}",
        labels.len(),
        photos.len(),
        failed,
        out.display()
    )
    .map_err(w)?;
    Ok(())
}
