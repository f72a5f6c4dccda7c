//! `deep_ibvs bench-perception`: per-stage latency of the perception
//! pipeline on 640x480 frames (convert, resize, equalize, normalize, infer,
//! decode, refine), median and p99, for the shipped model and any number of
//! baselines (the paper's VGG-19-avg, exported by
//! training/export_vgg19_avg.py), all in the same run.

use std::io::Write;
use std::path::PathBuf;

use clap::Args;

use crate::dataset::{generate_sample, DatasetConfig};
use crate::perception::cnn::{default_model_path, CnnConfig, CnnDetector};
use crate::perception::complete::CompletionConfig;
use crate::perception::preprocess::RawImage;

/// Options of `deep_ibvs bench-perception`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Models to time (default: the shipped model).
    #[arg(long)]
    pub model: Vec<PathBuf>,
    /// Frames per model (rendered once, the same for every model).
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Frames run before timing starts.
    #[arg(long, default_value_t = 10)]
    pub warmup: usize,
    /// Also time the first model without the corner completion, in the
    /// same run (the completion's cost as a ratio).
    #[arg(long)]
    pub without_completion: bool,
    /// Also time the first model without the direct alignment of the
    /// print (edge refinement instead), in the same run.
    #[arg(long)]
    pub without_alignment: bool,
    /// Also time the first model without the second look (the network
    /// again on four windows of a frame whose print did not align).
    #[arg(long)]
    pub without_second_look: bool,
    /// Also list this many of the slowest frames of each run, with their
    /// stage times and outcome (what makes the p99).
    #[arg(long, default_value_t = 0)]
    pub slowest: usize,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[(((v.len() - 1) as f64) * q).round() as usize]
}

/// Runs the benchmark and prints its table.
pub fn main(args: &BenchArgs, stdout: &mut dyn Write) -> Result<(), String> {
    let models = if args.model.is_empty() {
        vec![default_model_path()]
    } else {
        args.model.clone()
    };
    let config = DatasetConfig::default();
    let samples: Vec<_> = (0..args.frames.max(1) as u64)
        .map(|i| generate_sample(&config, 424242, i))
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    let frames: Vec<_> = samples.iter().map(|s| &s.image).collect();
    let w = |e: std::io::Error| e.to_string();
    writeln!(
        stdout,
        "perception latency, {} frames of 640x480 rgb8, {} ORT thread(s), ms",
        frames.len(),
        args.threads
    )
    .map_err(w)?;
    writeln!(stdout, "| model | input | stage | median | p99 |").map_err(w)?;
    writeln!(stdout, "|---|---|---|---|---|").map_err(w)?;
    let mut totals = Vec::new();
    // (model, with completion, with alignment, with the second look)
    let mut runs: Vec<(PathBuf, bool, bool, bool)> = models.iter().map(|m| (m.clone(), true, true, true)).collect();
    if args.without_completion {
        runs.insert(1, (models[0].clone(), false, true, true));
    }
    if args.without_alignment {
        runs.insert(1, (models[0].clone(), true, false, false));
    }
    if args.without_second_look {
        runs.insert(1, (models[0].clone(), true, true, false));
    }
    for (path, completion, align, second_look) in &runs {
        let mut det = CnnDetector::load(CnnConfig {
            model: path.clone(),
            intra_threads: args.threads,
            completion: completion.then(CompletionConfig::default),
            align: if *align { CnnConfig::default().align } else { None },
            second_look: *second_look,
            // Independent frames: nothing to track from one to the next.
            track: false,
            ..CnnConfig::default()
        })
        .map_err(|e| e.to_string())?;
        let spec = det.input_spec();
        let names = [
            "convert",
            "resize",
            "equalize",
            "normalize",
            "infer",
            "decode+check",
            "align",
            "refine+complete",
            "unattributed",
            "total",
        ];
        let mut stages: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
        // (total, infer, align, frame, outcome) of every timed frame.
        let mut outcomes: Vec<(f64, f64, f64, usize, String)> = Vec::new();
        for (i, img) in frames.iter().cycle().take(frames.len() + args.warmup).enumerate() {
            let raw = RawImage::rgb8(img.width, img.height, &img.data);
            let t = std::time::Instant::now();
            det.times = Default::default();
            let result = det.detect_raw(&raw);
            let total = t.elapsed().as_secs_f64() * 1000.0;
            if i < args.warmup {
                continue;
            }
            let s = det.times;
            if args.slowest > 0 {
                let outcome = match &result {
                    Ok(d) => d.source.to_string(),
                    Err(e) => format!("rejected: {e}"),
                };
                outcomes.push((total, s.infer_ms, s.align_ms, (i - args.warmup) % frames.len(), outcome));
            }
            let v = [
                s.preprocess.convert_ms,
                s.preprocess.resize_ms,
                s.preprocess.equalize_ms,
                s.preprocess.normalize_ms,
                s.infer_ms,
                s.decode_ms,
                s.align_ms,
                s.refine_ms,
                0.0,
                total,
            ];
            let mut v = v;
            let attributed: f64 = v[..v.len() - 2].iter().sum();
            v[v.len() - 2] = total - attributed;
            for (k, x) in v.iter().enumerate() {
                stages[k].push(*x);
            }
        }
        let name = path
            .file_name()
            .map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().to_string());
        let name = match (completion, align, second_look) {
            (true, true, true) => name,
            (false, _, _) => format!("{name} without completion"),
            (true, false, _) => format!("{name} without alignment"),
            (true, true, false) => format!("{name} without the second look"),
        };
        for (k, stage) in names.iter().enumerate() {
            let med = quantile(&mut stages[k], 0.5);
            let p99 = quantile(&mut stages[k], 0.99);
            writeln!(
                stdout,
                "| {name} ({}) | {}x{} | {stage} | {med:.2} | {p99:.2} |",
                det.arch, spec.width, spec.height
            )
            .map_err(w)?;
            if *stage == "total" {
                totals.push((name.clone(), med));
            }
        }
        outcomes.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (total, infer, align, frame, outcome) in outcomes.iter().take(args.slowest) {
            let truth = &samples[*frame];
            let seen = truth.visible.iter().filter(|v| **v).count();
            writeln!(
                stdout,
                "slowest, {name}: frame {frame} ({}, {seen} of 4 corners in view): total {total:.2}, infer {infer:.2}, align {align:.2} ms: {outcome}",
                truth.world.as_str()
            )
            .map_err(w)?;
        }
    }
    if let Some((base_name, base)) = totals.first().cloned() {
        for (name, t) in totals.iter().skip(1) {
            writeln!(
                stdout,
                "{name} takes {:.1}x the time of {base_name} (median total)",
                t / base
            )
            .map_err(w)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_the_slowest_frames_slowest_first_with_their_outcome_and_truth() {
        let args = BenchArgs {
            model: Vec::new(),
            frames: 4,
            threads: 1,
            warmup: 0,
            without_completion: false,
            without_alignment: false,
            without_second_look: false,
            slowest: 3,
        };
        let mut out = Vec::new();
        main(&args, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let slowest: Vec<&str> = text.lines().filter(|l| l.starts_with("slowest, ")).collect();
        assert_eq!(slowest.len(), 3, "{text}");
        let totals: Vec<f64> = slowest
            .iter()
            .map(|l| {
                let after = l.split("total ").nth(1).unwrap();
                after.split(',').next().unwrap().parse().unwrap()
            })
            .collect();
        assert!(totals.windows(2).all(|w| w[0] >= w[1]), "{totals:?}");
        for line in &slowest {
            assert!(line.contains(" of 4 corners in view): total "), "{line}");
            let outcome = line.rsplit(" ms: ").next().unwrap();
            assert!(
                outcome.starts_with("aligned") || outcome.starts_with("edges") || outcome.starts_with("rejected"),
                "{line}"
            );
        }
        // Without the option, no such lines.
        let mut out = Vec::new();
        main(&BenchArgs { slowest: 0, ..args }, &mut out).unwrap();
        assert!(!String::from_utf8(out).unwrap().contains("slowest, "));
    }
}
