//! ibvs_node on a real rosmaster (Debian's ros-core), driven by rospy
//! publishers and watched by a rospy subscriber: the faults of the ROS
//! issue, each answered by hover (the zero twist) while the node stays up.

mod common;

use std::time::Duration;

use common::{answer_to, cmd_fields, late_hover, publish_frames, raw_frame, status, Echo, Master};
use deep_ibvs::ibvs::Pose4;

const STATE: &str = "/ibvs_node/state";
const CMD: &str = "/bebop/cmd_vel";

/// User + system CPU seconds of a process so far (Linux /proc).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command name (which is in parentheses).
    let rest = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = [11, 12]
        .iter()
        .filter_map(|i| fields.get(*i)?.parse::<f64>().ok())
        .sum();
    ticks / 100.0 // USER_HZ is 100 on Linux
}

fn start_node(master: &Master) -> u32 {
    master.start_ibvs_node(CMD)
}

#[test]
fn frames_that_stop_get_hover_within_100_ms() {
    let master = Master::start("stop");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = start_node(&master);
    let echo = Echo::start(&master, 6.0, &[CMD, STATE]);
    let frames = publish_frames(&master, &raw, 30.0, "good*45", &[]);
    let seen = echo.finish();
    let last_frame = frames.last().and_then(|f| f["wall"].as_f64()).unwrap();
    let cmds: Vec<_> = seen.iter().filter(|e| e.topic == CMD).collect();
    assert!(cmds.iter().any(|c| cmd_fields(c)[0] > 0.05), "the node never servoed");
    let first_hover = cmds
        .iter()
        .find(|c| c.received > last_frame && cmd_fields(c) == [0.0; 4])
        .expect("no hover after the frames stopped");
    let delay = first_hover.received - last_frame;
    if delay > 0.1 {
        for c in cmds.iter().filter(|c| (c.received - last_frame).abs() < 1.0) {
            eprintln!("{:+.3} {:?}", c.received - last_frame, cmd_fields(c));
        }
    }
    println!("hover {:.1} ms after the last frame", delay * 1000.0);
    assert!(
        delay <= 0.100,
        "hover came {:.1} ms after the last frame",
        delay * 1000.0
    );
    // And it keeps coming at the watchdog's rate (>= 10 Hz).
    let later: Vec<_> = cmds.iter().filter(|c| c.received > last_frame + 0.5).collect();
    assert!(later.iter().all(|c| cmd_fields(c) == [0.0; 4]));
    let span = later.last().unwrap().received - later.first().unwrap().received;
    assert!(
        later.len() as f64 / span >= 10.0,
        "{} hovers in {span:.2} s",
        later.len()
    );
    let no_frame = seen.iter().filter(|e| e.topic == STATE && status(e) == 5).count();
    assert!(no_frame > 0, "the state never said NO_FRAME");
    assert!(master.alive(pid));
}

#[test]
fn malformed_frames_get_hover_an_error_and_the_node_stays_up() {
    let master = Master::start("malformed");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = start_node(&master);
    let echo = Echo::start(&master, 8.0, &[STATE]);
    let sequence = "good*10,bad_encoding*5,good*5,bad_step*5,good*5,truncated*5,good*5,zero_size*5,good*10";
    let frames = publish_frames(&master, &raw, 20.0, sequence, &[]);
    let states: Vec<_> = echo.finish().into_iter().filter(|e| e.topic == STATE).collect();
    // Match each state to its frame by stamp.
    let (mut checked, mut servoed) = (0, 0);
    for f in &frames {
        let stamp = f["stamp"].as_f64().unwrap();
        let kind = f["kind"].as_str().unwrap();
        // A frame processed too slowly on a loaded host is hovered
        // (late_hover): the node's safety, not this test's subject.
        let Some(s) = answer_to(&states, stamp).filter(|s| !late_hover(s)) else {
            continue;
        };
        let command = [
            s.msg["command"]["linear"]["x"].as_f64().unwrap(),
            s.msg["command"]["linear"]["y"].as_f64().unwrap(),
        ];
        if kind == "good" {
            assert_eq!(status(s), 0, "good frame: {}", s.msg["status_text"]);
            assert!(command[0] > 0.05);
            servoed += 1;
        } else {
            assert_eq!(status(s), 3, "{kind}: {}", s.msg["status_text"]);
            assert_eq!(command, [0.0, 0.0], "{kind}");
            checked += 1;
        }
    }
    assert!(checked >= 15, "only {checked} broken frames were answered");
    assert!(servoed >= 25, "only {servoed} of 35 good frames were servoed");
    assert!(master.alive(pid), "ibvs_node died");
    // Errors are logged, but throttled (20 bad frames in 4 s).
    let log = master.log("ibvs_node");
    let lines = log.lines().filter(|l| l.contains("bad image")).count();
    assert!((1..=8).contains(&lines), "{lines} 'bad image' lines:\n{log}");
}

#[test]
fn stamps_going_backwards_are_handled() {
    let master = Master::start("backwards");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = start_node(&master);
    let echo = Echo::start(&master, 5.0, &[STATE]);
    publish_frames(&master, &raw, 30.0, "good*20,backwards*20", &[]);
    let states: Vec<_> = echo
        .finish()
        .into_iter()
        .filter(|e| e.topic == STATE && status(e) != 5)
        .collect();
    assert!(states.len() >= 35, "{} states", states.len());
    assert!(
        states.iter().all(|s| status(s) == 0),
        "a frame after the jump was not servoed"
    );
    assert!(master.alive(pid));
    assert!(master.log("ibvs_node").contains("stamps went backwards"));
}

#[test]
fn camera_info_with_zeros_nan_or_a_lying_size_is_rejected() {
    for kind in ["zeros", "nan", "huge"] {
        let master = Master::start(&format!("info_{kind}"));
        let raw = raw_frame(&master.home, Pose4::paper_start());
        let pid = start_node(&master);
        let echo = Echo::start(&master, 5.0, &[STATE]);
        publish_frames(&master, &raw, 30.0, "good*30", &["--camera-info", kind]);
        let states: Vec<_> = echo
            .finish()
            .into_iter()
            .filter(|e| e.topic == STATE && status(e) != 5)
            .collect();
        assert!(states.len() >= 25);
        // Still the paper's intrinsics: servoing, and the desired view unchanged.
        assert!(states.iter().all(|s| status(s) == 0));
        let first = states[0].msg["desired_corners"].clone();
        assert!(states.iter().all(|s| s.msg["desired_corners"] == first));
        assert!(master.log("ibvs_node").contains("camera_info rejected"), "{kind}");
        assert!(master.alive(pid));
    }
}

#[test]
fn a_parameter_of_the_wrong_type_stops_the_servo_with_its_name_never_the_defaults() {
    let master = Master::start("bad_param");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    // bebop.launch sets the convention; a typo elsewhere must not send the
    // driver m/s on the defaults.
    let pid = master.spawn(
        "ibvs_node",
        master.ibvs_node(&[("convention", "bebop"), ("max_linear_speed", "fast")]),
    );
    master.wait_for_publisher(CMD, Duration::from_secs(20));
    let echo = Echo::start(&master, 4.0, &[CMD, STATE]);
    publish_frames(&master, &raw, 30.0, "good*30", &[]);
    let seen = echo.finish();
    let states: Vec<_> = seen.iter().filter(|e| e.topic == STATE && status(e) != 5).collect();
    assert!(states.len() >= 20, "{} states", states.len());
    for s in &states {
        assert_eq!(status(s), 7, "{}", s.msg);
        assert!(
            s.msg["status_text"]
                .as_str()
                .unwrap_or("")
                .contains("~max_linear_speed"),
            "{}",
            s.msg
        );
    }
    let cmds: Vec<_> = seen.iter().filter(|e| e.topic == CMD).collect();
    assert!(!cmds.is_empty() && cmds.iter().all(|c| cmd_fields(c) == [0.0; 4]));
    assert!(master.log("ibvs_node").contains("~max_linear_speed"));
    assert!(master.alive(pid));
}

#[test]
fn sigint_publishes_hover_before_the_node_leaves() {
    let master = Master::start("sigint");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = start_node(&master);
    let echo = Echo::start(&master, 5.0, &[CMD]);
    let publisher = {
        let raw = raw.clone();
        let m = &master;
        std::thread::scope(|s| {
            let h = s.spawn(|| publish_frames(m, &raw, 30.0, "good*60", &[]));
            // Scenario time, not a wait: SIGINT arrives mid-stream, 1.2 s
            // (36 frames) into the 2 s of frames.
            std::thread::sleep(Duration::from_millis(1200));
            m.signal(pid, "INT");
            h.join().unwrap()
        })
    };
    assert!(!publisher.is_empty());
    let cmds: Vec<_> = echo.finish().into_iter().filter(|e| e.topic == CMD).collect();
    assert!(cmds.iter().any(|c| cmd_fields(c)[0] > 0.05), "never servoed");
    assert_eq!(
        cmd_fields(cmds.last().unwrap()),
        [0.0; 4],
        "the last command was not hover"
    );
    assert!(
        master.wait_exit(pid, Duration::from_secs(2)),
        "ibvs_node did not exit on SIGINT within 2 s"
    );
}

#[test]
fn rospy_receives_state_and_cmd_vel_and_rostopic_hz_shows_the_rate() {
    let master = Master::start("interop");
    let raw = raw_frame(&master.home, Pose4::paper_start());
    let pid = start_node(&master);
    let cpu_before = cpu_seconds(pid);
    let wall_before = std::time::Instant::now();
    let echo = Echo::start(&master, 7.0, &[CMD, STATE]);
    let hz = master.run_piped({
        let mut c = master.command("timeout");
        c.args(["-s", "INT", "5", "rostopic", "hz", CMD]);
        c
    });
    let frames = publish_frames(&master, &raw, 30.0, "good*150", &[]);
    let cpu = (cpu_seconds(pid) - cpu_before) / wall_before.elapsed().as_secs_f64();
    let seen = echo.finish();
    let states: Vec<_> = seen.iter().filter(|e| e.topic == STATE && status(e) == 0).collect();
    assert!(states.len() > 100);
    let s = &states[10].msg;
    // The fields survive the trip through rospy's genpy.
    assert_eq!(s["current_corners"].as_array().unwrap().len(), 8);
    assert_eq!(s["header"]["frame_id"], "camera_optical");
    assert!(s["error_norm"].as_f64().unwrap() > 0.5);
    assert!(s["latency_total"].as_f64().unwrap() > 0.0);
    let out = hz.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let rate: f64 = text
        .lines()
        .rev()
        .filter_map(|l| l.trim().strip_prefix("average rate: "))
        .find_map(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("rostopic hz printed no rate:\n{text}"));
    println!("rostopic hz {CMD}: {rate:.1} Hz");

    // End to end: image header stamp (set by the publisher just before it
    // sends) -> cmd_vel received here. The node publishes cmd_vel, then the
    // state carrying the image's stamp, one pair per image, so the j-th
    // servoing command belongs to the j-th servoing state.
    let servo_cmds: Vec<_> = seen
        .iter()
        .filter(|e| e.topic == CMD && cmd_fields(e) != [0.0; 4])
        .collect();
    let mut latency: Vec<f64> = servo_cmds
        .iter()
        .zip(states.iter())
        .map(|(c, s)| c.received - s.msg["header"]["stamp"].as_f64().unwrap())
        .collect();
    latency.sort_by(|a, b| a.total_cmp(b));
    let pct = |p: f64| latency[((latency.len() - 1) as f64 * p).round() as usize] * 1000.0;
    let published = frames.len();
    println!(
        "end-to-end latency over {} frames: median {:.1} ms, p99 {:.1} ms, max {:.1} ms; {} of {published} frames answered; ibvs_node CPU {:.0} % of one core",
        latency.len(),
        pct(0.5),
        pct(0.99),
        pct(1.0),
        states.len(),
        cpu * 100.0
    );
    assert!(latency.iter().all(|l| *l > 0.0), "a command came before its image");
    assert!(pct(0.5) < 25.0, "median {:.1} ms", pct(0.5));
    assert!(
        states.len() + 3 >= published,
        "{} of {published} frames answered",
        states.len()
    );
    assert!(rate > 25.0 && rate < 60.0, "{rate}");
}
