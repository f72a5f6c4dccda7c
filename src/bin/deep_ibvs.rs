//! The `deep_ibvs` command: the closed-loop experiment and the servo law
//! for scripting. Thin: the work is in `deep_ibvs::cli`.

use std::io::{BufRead, Write};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use deep_ibvs::cli::sim::SimArgs;

#[derive(Parser)]
#[command(
    name = "deep_ibvs",
    version,
    about = "Image-based visual servoing of a Parrot Bebop 2"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly the paper's experiment (or a sweep of random starts) in simulation.
    Sim(SimArgs),
    /// Read JSON lines of corners on stdin, print the servo law's twists.
    Law,
    /// Render labelled synthetic images (domain-randomized) for training and evaluation.
    Dataset(deep_ibvs::cli::dataset::DatasetArgs),
    /// Find the target's corners in image files (one JSON line per image).
    Detect(deep_ibvs::cli::detect::DetectArgs),
    /// Corner accuracy of a detector on a labelled dataset, per world.
    Eval(deep_ibvs::cli::eval::EvalArgs),
    /// Judge the servo's perception on the second scene generator (photos
    /// training never saw), with and without the print.
    EvalScenes(deep_ibvs::cli::scenes::EvalScenesArgs),
    /// Write the second generator's scenes as a labelled dataset.
    Scenes(deep_ibvs::cli::scenes::ScenesArgs),
    /// Label photos of the target on a plain background (the paper's Canny route).
    Annotate(deep_ibvs::cli::annotate::AnnotateArgs),
    /// Per-stage latency of the perception pipeline (shipped model and baselines).
    BenchPerception(deep_ibvs::cli::bench::BenchArgs),
    /// Paper-style plots and a summary of a recorded experiment bag.
    Report(deep_ibvs::cli::report::ReportArgs),
    /// Replay a bag's images through the servo in-process (JSON lines, as ibvs_node would answer).
    Replay(deep_ibvs::cli::replay::ReplayArgs),
    /// Teach by showing: write the desired corners of an image into ibvs_node's YAML.
    Teach(deep_ibvs::cli::teach::TeachArgs),
    /// Write the target print (the PNG the servo verifies detections against).
    Print(deep_ibvs::cli::print::PrintArgs),
}

/// Maps a subcommand's result to the exit code, printing the error.
fn report<E: std::fmt::Display>(command: &str, result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("deep_ibvs {command}: {e}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match cli.command {
        Command::Sim(args) => report("sim", deep_ibvs::cli::sim::main(&args, &mut out)),
        Command::Dataset(args) => report("dataset", deep_ibvs::cli::dataset::main(&args, &mut out)),
        Command::Detect(args) => report("detect", deep_ibvs::cli::detect::main(&args, &mut out)),
        Command::Eval(args) => report("eval", deep_ibvs::cli::eval::main(&args, &mut out)),
        Command::EvalScenes(args) => report("eval-scenes", deep_ibvs::cli::scenes::main(&args, &mut out)),
        Command::Scenes(args) => report("scenes", deep_ibvs::cli::scenes::write(&args, &mut out)),
        Command::BenchPerception(args) => report("bench-perception", deep_ibvs::cli::bench::main(&args, &mut out)),
        Command::Annotate(args) => report("annotate", deep_ibvs::cli::annotate::main(&args, &mut out)),
        Command::Report(args) => report("report", deep_ibvs::cli::report::main(&args, &mut out)),
        Command::Replay(args) => report("replay", deep_ibvs::cli::replay::main(&args, &mut out)),
        Command::Teach(args) => report("teach", deep_ibvs::cli::teach::main(&args, &mut out)),
        Command::Print(args) => report("print", deep_ibvs::cli::print::main(&args, &mut out)),
        Command::Law => {
            let stdin = std::io::stdin();
            for (i, line) in stdin.lock().lines().enumerate() {
                let line = match line {
                    Ok(l) => l,
                    Err(e) => {
                        eprintln!("deep_ibvs law: reading stdin: {e}");
                        return ExitCode::FAILURE;
                    }
                };
                if line.trim().is_empty() {
                    continue;
                }
                let reply = deep_ibvs::cli::law::process_line(&line, i + 1);
                if writeln!(out, "{reply}").and_then(|_| out.flush()).is_err() {
                    return ExitCode::SUCCESS; // stdout closed (e.g. piped into head)
                }
            }
            ExitCode::SUCCESS
        }
    }
}
