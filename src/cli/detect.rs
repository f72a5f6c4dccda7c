//! `deep_ibvs detect`: corners of the target in image files, one JSON line
//! per image, with optional overlays.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use serde_json::json;

use crate::image::RgbImage;
use crate::perception::cnn::{default_model_path, CnnConfig, CnnDetector};
use crate::perception::{CornerDetector, Detection, Frame};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ImageDetector {
    Cnn,
    Classical,
}

/// Options of `deep_ibvs detect`.
#[derive(Debug, Clone, Args)]
pub struct DetectArgs {
    /// Image files (PNG or JPEG).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    #[arg(long, value_enum, default_value_t = ImageDetector::Cnn)]
    pub detector: ImageDetector,
    /// ONNX model (default: the shipped models/corners.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Write each image with its corners drawn into this folder.
    #[arg(long)]
    pub draw: Option<PathBuf>,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// Loads an image file as RGB8.
pub fn load_rgb(path: &Path) -> Result<RgbImage, String> {
    let img = image::open(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?
        .to_rgb8();
    Ok(RgbImage {
        width: img.width(),
        height: img.height(),
        data: img.into_raw(),
    })
}

/// Draws corners (TL red, TR green, BR blue, BL yellow) joined by lines.
pub fn draw_corners(image: &mut RgbImage, det: &Detection) {
    const COLOURS: [[u8; 3]; 4] = [[255, 0, 0], [0, 220, 0], [0, 80, 255], [255, 220, 0]];
    for (i, colour) in COLOURS.iter().enumerate() {
        let (a, b) = (det.corners[i], det.corners[(i + 1) % 4]);
        let n = ((b - a).norm().ceil() as usize).max(1);
        for k in 0..=n {
            let p = a + (b - a) * (k as f64 / n as f64);
            if p.x >= 0.0 && p.y >= 0.0 {
                image.put(p.x as u32, p.y as u32, [255, 0, 255]);
            }
        }
        let c = det.corners[i];
        for dy in -4i32..=4 {
            for dx in -4i32..=4 {
                if dx * dx + dy * dy <= 16 {
                    let (x, y) = (c.x.round() as i32 + dx, c.y.round() as i32 + dy);
                    if x >= 0 && y >= 0 {
                        image.put(x as u32, y as u32, *colour);
                    }
                }
            }
        }
    }
}

/// Runs `deep_ibvs detect`; returns an error only when no detector can be made.
pub fn main(args: &DetectArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let mut detector: Box<dyn CornerDetector> = match args.detector {
        ImageDetector::Cnn => Box::new(
            CnnDetector::load(CnnConfig {
                model: args.model.clone().unwrap_or_else(default_model_path),
                intra_threads: args.threads,
                // Independent frames: nothing to track from one to the next.
                track: false,
                ..CnnConfig::default()
            })
            .map_err(|e| e.to_string())?,
        ),
        ImageDetector::Classical => Box::new(crate::perception::classical::ClassicalDetector::default()),
    };
    if let Some(dir) = &args.draw {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    for path in &args.images {
        let line = match load_rgb(path) {
            Err(e) => json!({"image": path.display().to_string(), "ok": false, "error": e}),
            Ok(mut img) => {
                let result = crate::perception::detect_still(detector.as_mut(), &Frame::rgb(0.0, &img));
                let line = match &result {
                    Ok(d) => json!({
                        "image": path.display().to_string(),
                        "corners": d.corners.iter().map(|c| [c.x, c.y]).collect::<Vec<_>>(),
                        "confidence": d.confidence,
                        "source": d.source.to_string(),
                        "ok": true,
                    }),
                    Err(e) => json!({"image": path.display().to_string(), "ok": false, "error": e.to_string()}),
                };
                if let (Some(dir), Ok(d)) = (&args.draw, &result) {
                    draw_corners(&mut img, d);
                    let name = path
                        .file_name()
                        .map_or_else(|| "image.png".into(), |n| n.to_string_lossy().to_string());
                    let out = dir.join(Path::new(&name).with_extension("png"));
                    if let Err(e) = img.save_png(&out) {
                        eprintln!("deep_ibvs detect: cannot write {}: {e}", out.display());
                    }
                }
                line
            }
        };
        writeln!(stdout, "{line}").map_err(|e| e.to_string())?;
    }
    Ok(())
}
