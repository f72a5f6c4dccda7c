//! ibvs_node's own image subscriber (`deep_ibvs::ros::image_subscriber`)
//! on a real rosmaster with rospy publishers: the names it resolves, the
//! publishers it finds and loses, the bytes it refuses, and the master it
//! leaves clean.

mod common;

use std::time::Duration;

use common::{answer_to, cmd_fields, describe, late_hover, publish_frames, raw_frame, status, Echo, Echoed, Master};
use deep_ibvs::ibvs::Pose4;

/// The states answering the published frames (matched by stamp).
fn answers<'a>(states: &'a [Echoed], frames: &[serde_json::Value]) -> Vec<&'a Echoed> {
    frames
        .iter()
        .filter_map(|f| answer_to(states, f["stamp"].as_f64()?))
        .collect()
}

/// Every answer is the law's command or the hover for a frame processed
/// too slowly, and at least `servoed` of them are the law's.
fn assert_servoed(answered: &[&Echoed], servoed: usize, what: &str) {
    assert!(
        answered.iter().all(|s| status(s) == 0 || late_hover(s)),
        "{what}: a good frame was not servoed: {}",
        describe(answered)
    );
    let ok = answered.iter().filter(|s| status(s) == 0).count();
    assert!(ok >= servoed, "{what}: {ok} frames servoed: {}", describe(answered));
}

fn subscribers_of(master: &Master, topic: &str) -> String {
    let out = master
        .command("rostopic")
        .args(["info", topic])
        .output()
        .expect("rostopic");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    text.split("Subscribers:").nth(1).unwrap_or_default().to_string()
}

#[test]
fn the_image_topic_follows_the_namespace_and_the_remapping_and_is_unregistered_at_exit() {
    let master = Master::start("image_names");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let mut node = master.ibvs_node(&[("gain", "adaptive")]);
    // As roslaunch starts a node in <group ns="uav1"> with a remap.
    node.args(["__ns:=/uav1/", "bebop/image_raw:=/cam/image"]);
    let pid = master.spawn("ibvs_node", node);
    master.wait_for_publisher("/uav1/bebop/cmd_vel", Duration::from_secs(20));
    let listed = subscribers_of(&master, "/cam/image");
    assert!(listed.contains("/uav1/ibvs_node"), "rostopic info /cam/image: {listed}");
    // Not under the name before remapping.
    let unmapped = subscribers_of(&master, "/uav1/bebop/image_raw");
    assert!(
        !unmapped.contains("ibvs_node"),
        "rostopic info /uav1/bebop/image_raw: {unmapped}"
    );
    let state = "/uav1/ibvs_node/state";
    let echo = Echo::start(&master, 5.0, &[state, "/uav1/bebop/cmd_vel"]);
    let frames = publish_frames(&master, &raw, 30.0, "good*30", &["--topic", "/cam/image"]);
    let seen = echo.finish();
    let states: Vec<Echoed> = seen.iter().filter(|e| e.topic == state).cloned().collect();
    let answered = answers(&states, &frames);
    assert!(answered.len() >= 27, "{} of 30 frames answered", answered.len());
    assert_servoed(&answered, 24, "30 frames on /cam/image");
    let cmds: Vec<_> = seen.iter().filter(|e| e.topic == "/uav1/bebop/cmd_vel").collect();
    assert!(cmds.iter().any(|c| cmd_fields(c)[0] > 0.05), "never servoed");
    master.signal(pid, "INT");
    assert!(
        master.wait_exit(pid, Duration::from_secs(3)),
        "ibvs_node did not exit on SIGINT"
    );
    let listed = subscribers_of(&master, "/cam/image");
    assert!(!listed.contains("ibvs_node"), "still registered after exit: {listed}");
}

#[test]
fn a_publisher_that_leaves_and_a_new_one_are_followed_with_hover_between() {
    let master = Master::start("image_republish");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = master.start_ibvs_node("/bebop/cmd_vel");
    let echo = Echo::start(&master, 8.0, &["/ibvs_node/state", "/bebop/cmd_vel"]);
    let first = publish_frames(&master, &raw, 30.0, "good*20", &[]);
    // A second publisher process (a new URI, after the first has gone).
    let second = publish_frames(&master, &raw, 30.0, "good*20", &[]);
    let seen = echo.finish();
    let states: Vec<Echoed> = seen.iter().filter(|e| e.topic == "/ibvs_node/state").cloned().collect();
    for (which, frames) in [("first", &first), ("second", &second)] {
        let answered = answers(&states, frames);
        assert!(
            answered.len() >= 18,
            "{which} publisher: {} of 20 answered",
            answered.len()
        );
        assert_servoed(&answered, 15, &format!("{which} publisher"));
    }
    // Between the two the watchdog hovered.
    let gap = (
        first.last().and_then(|f| f["wall"].as_f64()).unwrap(),
        second.first().and_then(|f| f["wall"].as_f64()).unwrap(),
    );
    let hovers = seen
        .iter()
        .filter(|e| e.topic == "/bebop/cmd_vel" && e.received > gap.0 + 0.1 && e.received < gap.1)
        .filter(|e| cmd_fields(e) == [0.0; 4])
        .count();
    assert!(hovers > 0, "no hover between the publishers");
    assert!(master.alive(pid));
    let log = master.log("ibvs_node");
    assert!(log.contains("closed by the publisher"), "{log}");
}

#[test]
fn bytes_that_are_no_image_get_hover_with_the_reason() {
    let master = Master::start("image_garbage");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = master.start_ibvs_node("/bebop/cmd_vel");
    let echo = Echo::start(&master, 5.0, &["/ibvs_node/state"]);
    let frames = publish_frames(&master, &raw, 20.0, "good*10,garbage*6,good*10", &[]);
    let states = echo.finish();
    let refused: Vec<_> = states
        .iter()
        .filter(|s| {
            s.msg["status_text"]
                .as_str()
                .unwrap_or("")
                .contains("sensor_msgs/Image")
        })
        .collect();
    assert!(refused.len() >= 4, "{} of 6 garbage messages answered", refused.len());
    for s in &refused {
        assert_eq!(status(s), 3, "{}", s.msg["status_text"]);
        assert_eq!(s.msg["command"]["linear"]["x"].as_f64(), Some(0.0));
        assert!(s.msg["status_text"].as_str().unwrap().contains("encoding"));
    }
    let good: Vec<_> = frames.iter().filter(|f| f["kind"] == "good").cloned().collect();
    let answered = answers(&states, &good);
    assert!(answered.len() >= 18, "{} of 20 good frames answered", answered.len());
    let last_good = answers(&states, &good[15..]);
    assert_servoed(&last_good, 1, "the frames after the garbage");
    assert!(master.alive(pid), "ibvs_node died");
}
