//! `deep_ibvs teach IMAGE`: teach by showing. Finds the target's corners in
//! an image taken from the desired view and writes them as
//! `desired_corners` into ibvs_node's YAML, keeping the file's comments.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::Args;

use super::detect::{load_rgb, ImageDetector};
use crate::perception::classical::{ClassicalConfig, ClassicalDetector};
use crate::perception::cnn::{default_model_path, CnnConfig, CnnDetector};
use crate::perception::preprocess::RawImage;
use crate::perception::Detection;

/// Options of `deep_ibvs teach`.
#[derive(Debug, Clone, Args)]
pub struct TeachArgs {
    /// An image of the target from the desired view (PNG or JPEG).
    pub image: PathBuf,
    /// The YAML to update (created if missing).
    #[arg(long, default_value = "config/ibvs.yaml")]
    pub config: PathBuf,
    #[arg(long, value_enum, default_value_t = ImageDetector::Cnn)]
    pub detector: ImageDetector,
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Every corner must be at least this confident.
    #[arg(long, default_value_t = 0.5)]
    pub min_confidence: f64,
}

/// Replaces (or appends) the `desired_corners:` line of a YAML text.
pub fn set_desired_corners(yaml: &str, corners: &[f64; 8]) -> String {
    let values: Vec<String> = corners.iter().map(|v| format!("{v:.3}")).collect();
    let line = format!("desired_corners: [{}]", values.join(", "));
    let mut replaced = false;
    let mut out: Vec<String> = yaml
        .lines()
        .map(|l| {
            if !replaced && l.starts_with("desired_corners:") {
                replaced = true;
                line.clone()
            } else {
                l.to_string()
            }
        })
        .collect();
    if !replaced {
        out.push(line);
    }
    let mut text = out.join("\n");
    text.push('\n');
    text
}

fn detect(args: &TeachArgs, path: &Path) -> Result<(Detection, u32, u32), String> {
    let img = load_rgb(path)?;
    let raw = RawImage::rgb8(img.width, img.height, &img.data);
    let det = match args.detector {
        ImageDetector::Cnn => {
            let mut cnn = CnnDetector::load(CnnConfig {
                model: args.model.clone().unwrap_or_else(default_model_path),
                ..CnnConfig::default()
            })
            .map_err(|e| e.to_string())?;
            cnn.detect_raw(&raw)
        }
        ImageDetector::Classical => ClassicalDetector::new(ClassicalConfig::default()).detect_raw(&raw),
    }
    .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((det, img.width, img.height))
}

pub fn main(args: &TeachArgs, out: &mut dyn Write) -> Result<(), String> {
    let (det, width, height) = detect(args, &args.image)?;
    if let Some(c) = det.confidence.iter().find(|c| **c < args.min_confidence) {
        return Err(format!(
            "a corner's confidence is {c:.2} (< {}): teach from a view with the whole target visible",
            args.min_confidence
        ));
    }
    let mut corners = [0.0; 8];
    for i in 0..4 {
        corners[2 * i] = det.corners[i].x;
        corners[2 * i + 1] = det.corners[i].y;
    }
    let yaml = match std::fs::read_to_string(&args.config) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(format!("{}: {e}", args.config.display())),
    };
    let updated = set_desired_corners(&yaml, &corners);
    // The result must still be a valid parameter file.
    crate::servo::ServoParams::from_yaml(&updated)
        .and_then(|p| p.to_config())
        .map_err(|e| format!("{}: {e}", args.config.display()))?;
    std::fs::write(&args.config, updated).map_err(|e| format!("{}: {e}", args.config.display()))?;
    let line = serde_json::json!({
        "image": args.image.display().to_string(),
        "config": args.config.display().to_string(),
        "width": width,
        "height": height,
        "desired_corners": corners,
        "confidence": det.confidence,
    });
    writeln!(out, "{line}").map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_line_and_keeps_comments() {
        let yaml = "# comment\ngain: constant\ndesired_corners: []\nfx: 1.0\n";
        let c = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.25];
        let out = set_desired_corners(yaml, &c);
        assert!(out.starts_with("# comment\ngain: constant\n"));
        assert!(out.contains("desired_corners: [1.000, 2.000, 3.000, 4.000, 5.000, 6.000, 7.000, 8.250]\nfx: 1.0"));
        let p = crate::servo::ServoParams::from_yaml(&out).unwrap();
        assert_eq!(p.desired_corners[7], 8.25);
        // Appended when missing.
        assert!(set_desired_corners("gain: adaptive\n", &c).ends_with("8.250]\n"));
    }
}
