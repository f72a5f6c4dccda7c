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
    /// again on four windows of a frame whose print did not align, and
    /// close up on small prints).
    #[arg(long)]
    pub without_second_look: bool,
    /// Also time the first model with the search for a print that the
    /// first look did not align run in one frame (`frame_steps` unbounded,
    /// as before the search was spread over frames), in the same run.
    #[arg(long)]
    pub one_frame_search: bool,
    /// The share of a frame the search may take (`CnnConfig::frame_steps`).
    #[arg(long, default_value_t = crate::perception::cnn::DEFAULT_FRAME_STEPS)]
    pub frame_steps: u32,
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
    // (model, with completion, with alignment, with the second look,
    // the search spread over frames)
    let mut runs: Vec<(PathBuf, bool, bool, bool, bool)> =
        models.iter().map(|m| (m.clone(), true, true, true, true)).collect();
    if args.without_completion {
        runs.insert(1, (models[0].clone(), false, true, true, true));
    }
    if args.without_alignment {
        runs.insert(1, (models[0].clone(), true, false, false, true));
    }
    if args.without_second_look {
        runs.insert(1, (models[0].clone(), true, true, false, true));
    }
    if args.one_frame_search {
        runs.insert(1, (models[0].clone(), true, true, true, false));
    }
    for (path, completion, align, second_look, spread) in &runs {
        let mut det = CnnDetector::load(CnnConfig {
            model: path.clone(),
            intra_threads: args.threads,
            completion: completion.then(CompletionConfig::default),
            align: if *align { CnnConfig::default().align } else { None },
            second_look: *second_look,
            frame_steps: if *spread { args.frame_steps } else { u32::MAX },
            // Independent views: nothing to track from one to the next.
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
        // (total, infer, align, view, outcome) of every timed frame.
        let mut outcomes: Vec<(f64, f64, f64, u32, usize, String)> = Vec::new();
        // Per view: the frames and the time its answer took.
        let mut answers: Vec<(usize, f64)> = Vec::new();
        // Each view is held still while the detector's search goes on (a
        // hovering drone sees it again and again): every frame it takes
        // is timed.
        let mut timed_frames = Vec::new();
        for (i, img) in frames.iter().cycle().take(frames.len() + args.warmup).enumerate() {
            let raw = RawImage::rgb8(img.width, img.height, &img.data);
            det.start_over();
            let mut answer = (0, 0.0);
            for _ in 0..crate::perception::MAX_STILL_FRAMES {
                let t = std::time::Instant::now();
                let result = det.detect_raw(&raw);
                let total = t.elapsed().as_secs_f64() * 1000.0;
                answer = (answer.0 + 1, answer.1 + total);
                timed_frames.push((i, det.times, total, result));
                if !det.searching() {
                    break;
                }
            }
            if i >= args.warmup {
                answers.push(answer);
            }
        }
        for (i, s, total, result) in timed_frames {
            if i < args.warmup {
                continue;
            }
            if args.slowest > 0 {
                let outcome = match &result {
                    Ok(d) => d.source.to_string(),
                    Err(e) => format!("rejected: {e}"),
                };
                outcomes.push((total, s.infer_ms, s.align_ms, s.alignments, i % frames.len(), outcome));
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
        let name = match (completion, align, second_look, spread) {
            (true, true, true, true) => name,
            (false, _, _, _) => format!("{name} without completion"),
            (true, false, _, _) => format!("{name} without alignment"),
            (true, true, false, _) => format!("{name} without the second look"),
            (true, true, true, false) => format!("{name}, search in one frame"),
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
        let frames_taken = answers.iter().map(|a| a.0).sum::<usize>();
        let mut per_view: Vec<f64> = answers.iter().map(|a| a.0 as f64).collect();
        let mut to_answer: Vec<f64> = answers.iter().map(|a| a.1).collect();
        writeln!(
            stdout,
            "answers, {name}: {} views in {frames_taken} frames; frames per answer median {:.0}, max {:.0}; time to an answer median {:.2}, p99 {:.2} ms",
            answers.len(),
            quantile(&mut per_view, 0.5),
            quantile(&mut per_view, 1.0),
            quantile(&mut to_answer, 0.5),
            quantile(&mut to_answer, 0.99),
        )
        .map_err(w)?;
        outcomes.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (total, infer, align, alignments, frame, outcome) in outcomes.iter().take(args.slowest) {
            let truth = &samples[*frame];
            let seen = truth.visible.iter().filter(|v| **v).count();
            writeln!(
                stdout,
                "slowest, {name}: frame {frame} ({}, {seen} of 4 corners in view): total {total:.2}, infer {infer:.2}, align {align:.2} ms ({alignments} alignments): {outcome}",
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
            one_frame_search: false,
            frame_steps: crate::perception::cnn::DEFAULT_FRAME_STEPS,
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
            let outcome = line.rsplit(" alignments): ").next().unwrap();
            assert!(
                outcome.starts_with("aligned") || outcome.starts_with("edges") || outcome.starts_with("rejected"),
                "{line}"
            );
            // An aligned print took at least one alignment.
            let alignments: u32 = line
                .split(" ms (")
                .nth(1)
                .unwrap()
                .split(' ')
                .next()
                .unwrap()
                .parse()
                .unwrap();
            assert!(!outcome.starts_with("aligned") || alignments >= 1, "{line}");
        }
        // Without the option, no such lines.
        let mut out = Vec::new();
        main(&BenchArgs { slowest: 0, ..args }, &mut out).unwrap();
        assert!(!String::from_utf8(out).unwrap().contains("slowest, "));
    }
}
