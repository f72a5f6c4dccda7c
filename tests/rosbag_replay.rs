//! The recorded bags of rosbag_tests/ (Debian's `rosbag record`, bz2, from
//! plant_node with the servo flying), replayed (a) in-process through
//! `ServoCore` against their golden files, (b) through a real master with
//! `rosbag play` and the real ibvs_node against the in-process replay.

mod common;

use std::path::PathBuf;

use common::{Echo, Master};
use deep_ibvs::ros::bag::{replay, ReplayedStep};
use deep_ibvs::servo::ServoParams;

const WORLDS: [&str; 3] = ["ideal", "occlusion", "background"];
/// Commands may differ in the last digits across CPUs (ONNX Runtime picks
/// kernels by instruction set); a real change of the pipeline moves them by
/// far more.
const COMMAND_TOLERANCE: f64 = 2e-3;

fn bag(world: &str) -> PathBuf {
    common::repo().join(format!("rosbag_tests/{world}.bag"))
}

fn golden(world: &str) -> Vec<ReplayedStep> {
    let path = common::repo().join(format!("rosbag_tests/{world}.golden.jsonl"));
    std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).expect("golden line"))
        .collect()
}

fn assert_close(world: &str, got: &[f64; 4], want: &[f64; 4], stamp: f64) {
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g - w).abs() <= COMMAND_TOLERANCE,
            "{world} at {stamp}: command {got:?}, expected {want:?}"
        );
    }
}

#[test]
fn in_process_replay_matches_the_golden_files() {
    for world in WORLDS {
        let want = golden(world);
        let got = replay(
            &bag(world),
            &ServoParams::default(),
            "/bebop/image_raw",
            "/bebop/camera_info",
        )
        .unwrap();
        assert_eq!(got.len(), want.len(), "{world}: frames");
        assert!(got.len() >= 15, "{world}: only {} frames in the bag", got.len());
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g.stamp - w.stamp).abs() < 1e-6,
                "{world}: stamp {} vs {}",
                g.stamp,
                w.stamp
            );
            assert_eq!(g.status, w.status, "{world} at {}", g.stamp);
            assert_close(world, &g.command, &w.command, g.stamp);
            for (a, b) in g.corners.iter().zip(&w.corners) {
                match (a, b) {
                    (Some(a), Some(b)) => assert!((a - b).abs() < 0.05, "{world}: corner {a} vs {b}"),
                    (None, None) => {}
                    _ => panic!("{world}: a corner is lost in one run only"),
                }
            }
        }
    }
}

#[test]
fn a_missing_or_corrupt_bag_is_a_clear_error() {
    let dir = std::env::temp_dir().join("deep_ibvs_bad_bag");
    std::fs::create_dir_all(&dir).unwrap();
    let corrupt = dir.join("corrupt.bag");
    std::fs::write(&corrupt, b"#ROSBAG V2.0\nnot a bag at all").unwrap();
    for path in [dir.join("missing.bag"), corrupt] {
        let err = replay(&path, &ServoParams::default(), "/bebop/image_raw", "/bebop/camera_info").unwrap_err();
        assert!(err.contains("cannot read bag"), "{err}");
    }
}

/// Through ROS the node answers each frame as it arrives; with queue 1 a
/// frame may be missed, and the frame-to-frame check would then compare
/// other pairs of frames than the in-process replay. This test is about the
/// plumbing (bag -> rosbag play -> ibvs_node -> ServoState), so both sides
/// run without that check; the golden files above pin the default.
#[test]
fn rosbag_play_through_a_real_master_matches_the_in_process_replay() {
    // Nothing carried from frame to frame (neither the corner tracker nor
    // the print followed from the last frame): a frame the node skips
    // under load (queue 1, newest wins) then changes no later answer. With
    // the print tracked, one skipped frame beside a parallel build moved
    // the next frames' commands by 0.01.
    let params = ServoParams {
        track_corners: false,
        track_print: false,
        ..ServoParams::default()
    };
    for world in WORLDS {
        let want = replay(&bag(world), &params, "/bebop/image_raw", "/bebop/camera_info").unwrap();
        let master = Master::start(&format!("play_{world}"));
        master.spawn(
            "ibvs_node",
            master.ibvs_node(&[("track_corners", "false"), ("track_print", "false")]),
        );
        master.wait_for_publisher("/bebop/cmd_vel", std::time::Duration::from_secs(20));
        let echo = Echo::start(&master, 9.0, &["/ibvs_node/state"]);
        // At half the recorded rate (frames 200 ms apart; the stamps, which
        // the servo reads, are the bag's): on a loaded 2-core machine the
        // node or rosbag stalls now and then, frames then arrive two at a
        // time and the newest wins, which at 10 Hz cost two of 18 frames.
        let play = master
            .command("rosbag")
            .args(["play", "-q", "-d", "1", "-r", "0.5"])
            .arg(bag(world))
            .output()
            .expect("rosbag play");
        assert!(
            play.status.success(),
            "rosbag play: {}",
            String::from_utf8_lossy(&play.stderr)
        );
        let states: Vec<_> = echo
            .finish()
            .into_iter()
            .filter(|e| e.msg["status"].as_u64() != Some(5))
            .collect();
        let mut matched = 0;
        for w in &want {
            let Some(s) = states
                .iter()
                .find(|s| (s.msg["header"]["stamp"].as_f64().unwrap_or(0.0) - w.stamp).abs() < 1e-6)
            else {
                continue;
            };
            matched += 1;
            assert_eq!(s.msg["status"].as_u64(), Some(w.status as u64), "{world}");
            let c = &s.msg["command"];
            let got = [
                c["linear"]["x"].as_f64().unwrap(),
                c["linear"]["y"].as_f64().unwrap(),
                c["linear"]["z"].as_f64().unwrap(),
                c["angular"]["z"].as_f64().unwrap(),
            ];
            assert_close(world, &got, &w.command, w.stamp);
        }
        // Queue 1, newest frame wins: at 5 Hz the node keeps up with all.
        assert!(
            matched + 1 >= want.len(),
            "{world}: {matched} of {} frames answered",
            want.len()
        );
    }
}
