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
