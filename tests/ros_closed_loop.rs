//! plant_node and ibvs_node on a real rosmaster: the paper's experiment in
//! the ideal world through the CNN converges (adaptive gain, real time).

mod common;

use common::{Echo, Master};

#[test]
fn plant_and_servo_converge_in_the_ideal_world() {
    let master = Master::start("closed_loop");
    let mut plant = master.command(env!("CARGO_BIN_EXE_plant_node"));
    plant.arg("_world:=ideal");
    master.spawn("plant_node", plant);
    let servo = master.ibvs_node(&[("gain", "adaptive"), ("use_odom", "true")]);
    master.spawn("ibvs_node", servo);
    master.wait_for_publisher("/bebop/cmd_vel", std::time::Duration::from_secs(20));
    let echo = Echo::start(&master, 40.0, &["/bebop/odom", "/ibvs_node/state"]);
    let seen = echo.finish();
    let odom: Vec<_> = seen.iter().filter(|e| e.topic == "/bebop/odom").collect();
    let states: Vec<_> = seen.iter().filter(|e| e.topic == "/ibvs_node/state").collect();
    assert!(
        odom.len() > 600 && states.len() > 600,
        "{} odom, {} states",
        odom.len(),
        states.len()
    );
    let p = &odom.last().unwrap().msg["pose"]["pose"]["position"];
    let (x, y, z) = (
        p["x"].as_f64().unwrap(),
        p["y"].as_f64().unwrap(),
        p["z"].as_f64().unwrap(),
    );
    let miss = (x * x + (y + 0.8) * (y + 0.8) + (z - 1.0) * (z - 1.0)).sqrt();
    println!(
        "final position ({x:.3}, {y:.3}, {z:.3}): {:.1} mm from the goal",
        miss * 1000.0
    );
    assert!(miss < 0.03, "ended {miss:.3} m from the goal");
    let last: Vec<f64> = states
        .iter()
        .rev()
        .take(30)
        .filter_map(|s| s.msg["error_norm"].as_f64())
        .collect();
    let mean = last.iter().sum::<f64>() / last.len() as f64;
    println!("mean ||e|| over the last second: {mean:.4}");
    assert!(mean < 0.01, "||e|| {mean}");
    assert!(!master.log("plant_node").contains("crashed"));
}

#[test]
fn on_sim_time_the_plant_publishes_clock_and_the_servo_still_answers() {
    let master = Master::start("sim_time");
    let set = master
        .command("rosparam")
        .args(["set", "/use_sim_time", "true"])
        .status()
        .expect("rosparam");
    assert!(set.success());
    let mut plant = master.command(env!("CARGO_BIN_EXE_plant_node"));
    plant.arg("_world:=ideal");
    master.spawn("plant_node", plant);
    master.spawn("ibvs_node", master.ibvs_node(&[("gain", "adaptive")]));
    master.wait_for_publisher("/clock", std::time::Duration::from_secs(20));
    let echo = Echo::start(&master, 4.0, &["/ibvs_node/state"]);
    // rospy itself subscribes to /clock on sim time, so read it with rostopic.
    let out = master
        .command("rostopic")
        .args(["echo", "-p", "-n", "200", "/clock"])
        .output()
        .expect("rostopic echo");
    let seen = echo.finish();
    let clock: Vec<f64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(1)?.parse::<f64>().ok())
        .map(|ns| ns * 1e-9)
        .collect();
    assert!(clock.len() > 100, "{} clock messages", clock.len());
    assert!(clock.windows(2).all(|w| w[1] >= w[0]), "/clock went backwards");
    // Images are stamped with simulated time (seconds since the start, not
    // the epoch), and the servo answers them.
    let states: Vec<_> = seen
        .iter()
        .filter(|e| e.topic == "/ibvs_node/state" && e.msg["status"].as_u64() == Some(0))
        .collect();
    assert!(states.len() > 30, "{} servoing states", states.len());
    let stamp = states.last().unwrap().msg["header"]["stamp"].as_f64().unwrap();
    assert!(stamp > 0.0 && stamp < 3600.0, "stamp {stamp} is not simulated time");
}
