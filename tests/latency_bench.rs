//! `make latency`'s harness (scripts/latency/bench.py) end to end on a
//! master of its own, with few frames: both nodes answer, the figures are
//! there and plausible. Timings are the benchmark's business, not this
//! test's: it checks that the benchmark measures, not how fast.

use std::path::Path;
use std::process::Command;

mod common;

/// bench.py with `args` and the built nodes: its table and its JSON line
/// (it must succeed).
fn run_bench(args: &[&str]) -> (String, serde_json::Value) {
    let repo = common::repo();
    let python = repo.join(".venv-baseline/bin/python");
    assert!(
        python.exists(),
        "{} missing: scripts/setup.sh makes it",
        python.display()
    );
    let bin = Path::new(env!("CARGO_BIN_EXE_ibvs_node")).parent().unwrap();
    let out = Command::new(&python)
        .arg(repo.join("scripts/latency/bench.py"))
        .args(args)
        .args(["--json", "--bin"])
        .arg(bin)
        .current_dir(&repo)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench.py failed:\n{stdout}\n{stderr}");
    // The table, then one JSON line.
    let json: serde_json::Value = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON line:\n{stdout}"));
    (stdout, json)
}

#[test]
fn the_latency_benchmark_measures_ibvs_node_and_the_rospy_baseline() {
    let per_frame = std::env::temp_dir().join(format!("deep_ibvs_latency_frames_{}.jsonl", std::process::id()));
    let per_frame_arg = per_frame.to_string_lossy().into_owned();
    let (stdout, json) = run_bench(&["--frames", "30", "--rates", "30", "--per-frame", &per_frame_arg]);
    assert!(stdout.contains("| ibvs_node | 30 Hz |"), "{stdout}");
    assert!(stdout.contains("| rospy baseline | 30 Hz |"), "{stdout}");
    assert!(
        stdout.contains("| ibvs_node, network every frame | 30 Hz |"),
        "{stdout}"
    );
    let node_stages = &[
        "convert",
        "preprocess",
        "infer",
        "decode",
        "control",
        "total",
        "unattributed",
        "receive",
    ][..];
    for (node, stages) in [
        ("ibvs_node", node_stages),
        ("ibvs_node, network every frame", node_stages),
        (
            "rospy baseline",
            &["preprocess", "infer", "control", "total", "receive"][..],
        ),
    ] {
        let row = &json[node][0];
        assert_eq!(row["answers_without_cmd_vel"], 0, "{node}: {row}");
        let answered = row["answered"].as_u64().unwrap();
        assert!(answered >= 27, "{node}: {answered} of 30 frames answered: {row}");
        let e2e = &row["end_to_end_ms"];
        let (median, max) = (e2e["median"].as_f64().unwrap(), e2e["max"].as_f64().unwrap());
        // A command before its image, or one a second late, is a pairing
        // bug of the harness, whatever the machine.
        assert!(median > 0.0 && median <= max && max < 1000.0, "{node}: {e2e}");
        for stage in stages {
            let s = row["stages_ms"][stage]["median"].as_f64().unwrap_or(f64::NAN);
            assert!(s >= 0.0 && s < median, "{node} {stage}: {s} ms (end to end {median})");
        }
        let cpu = row["cpu_share"].as_f64().unwrap();
        assert!(cpu > 0.0 && cpu < 2.5, "{node}: CPU {cpu}");
    }
    // The same view frame after frame: ibvs_node tracks the print and
    // runs no network on most of them; with tracking off it runs it on
    // every one.
    let infer = |node: &str| json[node][0]["stages_ms"]["infer"]["median"].as_f64().unwrap();
    assert_eq!(infer("ibvs_node"), 0.0, "{}", json["ibvs_node"][0]);
    // The servo verifies every tracked print outside the stages the state
    // names: the node's total holds it.
    let unattributed = json["ibvs_node"][0]["stages_ms"]["unattributed"]["median"]
        .as_f64()
        .unwrap();
    assert!(unattributed > 0.0, "{}", json["ibvs_node"][0]);
    assert!(infer("ibvs_node, network every frame") > 0.0);
    // ibvs_node servoed the start view: its answers are commands.
    assert!(
        json["ibvs_node"][0]["statuses"].as_array().unwrap().contains(&0.into()),
        "{}",
        json["ibvs_node"][0]
    );
    assert_eq!(json["ibvs_node"][0]["view"], "start");
    // --per-frame: one line per answered frame, whose end to end values
    // are the ones the summary's median and max were taken from.
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&per_frame)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let _ = std::fs::remove_file(&per_frame);
    for node in ["ibvs_node", "ibvs_node, network every frame", "rospy baseline"] {
        let mut e2e: Vec<f64> = lines
            .iter()
            .filter(|l| l["node"] == node && l["rate_hz"] == 30.0)
            .map(|l| {
                assert!(
                    l["stamp"].as_f64().is_some() && l["stages_ms"]["total"].as_f64().is_some(),
                    "{l}"
                );
                l["end_to_end_ms"].as_f64().unwrap()
            })
            .collect();
        let row = &json[node][0];
        assert_eq!(e2e.len() as u64, row["answered"].as_u64().unwrap(), "{node}");
        e2e.sort_by(f64::total_cmp);
        let max = row["end_to_end_ms"]["max"].as_f64().unwrap();
        assert!(
            (e2e[e2e.len() - 1] - max).abs() < 1e-6,
            "{node}: {e2e:?} against max {max}"
        );
    }
}

/// `--view goal` (`make latency VIEW=goal`) plays the view at the paper's
/// goal pose, where the drone hovers once it has converged and the print
/// is about 200 px wide: ibvs_node answers it as converged (the start view
/// never is), tracking it as it tracks the start.
#[test]
fn the_latency_benchmark_plays_the_goal_view_when_asked() {
    let (stdout, json) = run_bench(&["--frames", "15", "--rates", "30", "--view", "goal"]);
    assert!(stdout.contains("view: goal"), "{stdout}");
    for node in ["ibvs_node", "ibvs_node, network every frame", "rospy baseline"] {
        let row = &json[node][0];
        assert_eq!(row["view"], "goal", "{node}: {row}");
        assert!(row["answered"].as_u64().unwrap() >= 13, "{node}: {row}");
    }
    // STATUS_CONVERGED, and nothing else: the frame is the goal's view.
    for node in ["ibvs_node", "ibvs_node, network every frame"] {
        let row = &json[node][0];
        assert_eq!(row["statuses"], serde_json::json!([1]), "{node}: {row}");
    }
    let infer = json["ibvs_node"][0]["stages_ms"]["infer"]["median"].as_f64().unwrap();
    assert_eq!(infer, 0.0, "{}", json["ibvs_node"][0]);
}

/// The pairing of cmd_vel arrivals with answers, on recorded sequences:
/// a watchdog hover whose cmd_vel came before the measurement began and
/// whose answer after it must not shift the frames' pairs by one (which
/// read as a one-frame hold of every command at 30 Hz); nor may a frame's
/// cmd_vel taken before the measurement when every frame answers the
/// same command (the benchmark plays one frame over and over: this is
/// how the full suite, run beside another test, once read 36.6 ms at the
/// median with one answer left without a cmd_vel).
#[test]
fn the_benchmark_pairs_each_answer_with_the_cmd_vel_of_the_same_command() {
    let repo = common::repo();
    let python = repo.join(".venv-baseline/bin/python");
    let script = r#"
import sys
sys.path.insert(0, "scripts/latency")
from bench import pair
hover = (0.0, 0.0, 0.0, 0.0)
a, b = (0.1, 0.2, 0.0, 0.01), (0.1, 0.2, 0.0, 0.02)
# The hover's cmd_vel was taken before; its answer came after.
cmds = [(10.0035, a), (10.037, b), (10.08, hover)]
answers = [(None, None, 5, hover, 10.0001), (10.0, {}, 0, a, 10.0036), (10.0333, {}, 0, b, 10.0372), (None, None, 5, hover, 10.0801)]
print(pair(cmds, answers))
# One command for every frame; the first frame's cmd_vel was taken before.
cmds = [(10.0370, a), (10.0703, a), (10.1036, a)]
answers = [(10.0, {}, 0, a, 10.0040), (10.0333, {}, 0, a, 10.0372), (10.0667, {}, 0, a, 10.0704), (10.1, {}, 0, a, 10.1038)]
print(pair(cmds, answers))
# A cmd_vel that arrives just after its answer (separate connections).
cmds = [(10.0041, a), (10.0375, a)]
answers = [(10.0, {}, 0, a, 10.0040), (10.0333, {}, 0, a, 10.0374)]
print(pair(cmds, answers))
# Ten milliseconds after it (a loaded host's threads).
cmds = [(10.0140, a), (10.0475, a)]
answers = [(10.0, {}, 0, a, 10.0040), (10.0333, {}, 0, a, 10.0374)]
print(pair(cmds, answers))
"#;
    let out = Command::new(&python)
        .args(["-c", script])
        .current_dir(&repo)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(
        lines,
        [
            "[None, 10.0035, 10.037, 10.08]",
            "[None, 10.037, 10.0703, 10.1036]",
            "[10.0041, 10.0375]",
            "[10.014, 10.0475]"
        ],
        "{stdout}"
    );
}
