//! `deep_ibvs teach IMAGE`: teach by showing. Finds the target's corners in
//! an image taken from the desired view and writes them as
//! `desired_corners` into ibvs_node's YAML, keeping the file's comments.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::Args;

use super::detect::{load_rgb, ImageDetector};
use crate::image::RgbImage;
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
    /// Also write the print as seen in the image (rectified to 600 px
    /// across, the target's aspect ratio) as the template the alignment
    /// and the verification compare frames with, and point the YAML's
    /// `template:` at it: how a user's own printed target replaces the
    /// shipped one (teach with `--detector classical` on a plain wall).
    #[arg(long)]
    pub template_out: Option<PathBuf>,
}

/// Replaces (or appends) the `desired_corners:` line of a YAML text.
pub fn set_desired_corners(yaml: &str, corners: &[f64; 8]) -> String {
    let values: Vec<String> = corners.iter().map(|v| format!("{v:.3}")).collect();
    set_yaml_line(yaml, "desired_corners", &format!("[{}]", values.join(", ")))
}

/// Replaces (or appends) the top-level `key:` line of a YAML text, keeping
/// everything else (comments included).
pub fn set_yaml_line(yaml: &str, key: &str, value: &str) -> String {
    let line = format!("{key}: {value}");
    let prefix = format!("{key}:");
    let mut replaced = false;
    let mut out: Vec<String> = yaml
        .lines()
        .map(|l| {
            if !replaced && l.starts_with(&prefix) {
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

/// The quadrilateral `corners` (TL, TR, BR, BL) of `img` resampled to a
/// `width` x `height` rectangle (2 x 2 samples per pixel).
pub fn rectify(img: &RgbImage, corners: &crate::ibvs::Corners, width: u32, height: u32) -> Result<RgbImage, String> {
    let (w, h) = (width as f64, height as f64);
    let rect = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)].map(|(x, y)| nalgebra::Point2::new(x, y));
    let hm = crate::ibvs::depth::homography_from_points(&rect, corners).map_err(|e| e.to_string())?;
    let mut out = RgbImage::new(width, height);
    for y in 0..height {
        for x in 0..width {
            let mut acc = [0.0f64; 3];
            let mut n = 0.0;
            for (dx, dy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let p = hm * nalgebra::Vector3::new(x as f64 + dx, y as f64 + dy, 1.0);
                if p.z.abs() < 1e-12 {
                    continue;
                }
                let (u, v) = (p.x / p.z, p.y / p.z);
                if u < 0.0 || v < 0.0 || u > (img.width - 1) as f64 || v > (img.height - 1) as f64 {
                    continue;
                }
                let (x0, y0) = (u as u32, v as u32);
                let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
                let (fx, fy) = (u - x0 as f64, v - y0 as f64);
                let at = |x: u32, y: u32, c: usize| img.data[((y * img.width + x) * 3) as usize + c] as f64;
                for (c, a) in acc.iter_mut().enumerate() {
                    let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
                    let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
                    *a += top * (1.0 - fy) + bottom * fy;
                }
                n += 1.0;
            }
            if n > 0.0 {
                out.put(x, y, acc.map(|a| (a / n).round().clamp(0.0, 255.0) as u8));
            }
        }
    }
    Ok(out)
}

fn detect(args: &TeachArgs, path: &Path) -> Result<(Detection, u32, u32), String> {
    let img = load_rgb(path)?;
    let raw = RawImage::rgb8(img.width, img.height, &img.data);
    let det = match args.detector {
        ImageDetector::Cnn => {
            let mut cnn = CnnDetector::load(CnnConfig {
                model: args.model.clone().unwrap_or_else(default_model_path),
                // Independent frames: nothing to track from one to the next.
                track: false,
                ..CnnConfig::default()
            })
            .map_err(|e| e.to_string())?;
            cnn.detect_still(&raw)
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
    let mut updated = set_desired_corners(&yaml, &corners);
    if let Some(template) = &args.template_out {
        let params =
            crate::servo::ServoParams::from_yaml(&updated).map_err(|e| format!("{}: {e}", args.config.display()))?;
        let aspect = params.target_height / params.target_width;
        if !(aspect.is_finite() && aspect > 0.05 && aspect < 20.0) {
            return Err(format!("target aspect ratio {aspect} from {}", args.config.display()));
        }
        let img = load_rgb(&args.image)?;
        let print = rectify(&img, &det.corners, 600, (600.0 * aspect).round() as u32)?;
        // The servo must be able to align on and verify against it.
        crate::perception::align::PrintAligner::from_rgb(print.width, print.height, &print.data, Default::default())
            .map_err(|e| format!("the taught print: {e}"))?;
        crate::perception::verify::PrintTemplate::from_rgb(print.width, print.height, &print.data, Default::default())
            .map_err(|e| format!("the taught print: {e}"))?;
        print
            .save_png(template)
            .map_err(|e| format!("{}: {e}", template.display()))?;
        updated = set_yaml_line(&updated, "template", &format!("\"{}\"", template.display()));
    }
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
        "source": det.source.to_string(),
        "template": args.template_out.as_ref().map(|p| p.display().to_string()),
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
        let t = set_yaml_line(&out, "template", "\"my print.png\"");
        assert!(t.ends_with("template: \"my print.png\"\n"));
        assert_eq!(
            crate::servo::ServoParams::from_yaml(&t).unwrap().template,
            "my print.png"
        );
    }

    #[test]
    fn rectifying_a_warped_print_gives_the_print_back() {
        let print = load_rgb(&crate::perception::verify::default_template_path()).unwrap();
        let mut frame = RgbImage::new(640, 480);
        let corners =
            [(150.0, 100.0), (480.0, 120.0), (470.0, 340.0), (160.0, 330.0)].map(|(x, y)| nalgebra::Point2::new(x, y));
        crate::dataset::scenes::warp_onto(&mut frame, &print, &corners, 4, 1.0);
        let back = rectify(&frame, &corners, 150, 100).unwrap();
        let expected = crate::dataset::scenes::resize_area(&print, 150, 100);
        let n = back.data.len() as f64;
        let mean_abs = back
            .data
            .iter()
            .zip(&expected.data)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / n;
        assert!(mean_abs < 12.0, "mean difference {mean_abs:.1} grey levels");
        // And a taught print is one the aligner accepts.
        assert!(crate::perception::align::PrintAligner::from_rgb(150, 100, &back.data, Default::default()).is_ok());
    }
}
