//! The main job's path on a real master: `roslaunch deep_ibvs
//! experiments.launch` finds the node executables (installed into the
//! package's bin/, as `make build` does), flies, records a bag with Debian's
//! rosbag, and `deep_ibvs report` turns the bag into the paper's plots.

mod common;

use std::path::Path;
use std::time::Duration;

use common::Master;

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

#[test]
fn roslaunch_experiment_records_a_bag_that_report_plots() {
    let master = Master::start("launch");
    // A package folder laid out as `make build` leaves the checkout.
    let pkg = master.home.join("pkg/deep_ibvs");
    let repo = common::repo();
    copy_dir(&repo.join("launch"), &pkg.join("launch"));
    copy_dir(&repo.join("config"), &pkg.join("config"));
    // sim.launch hands ibvs_node the model and the print from the package.
    copy_dir(&repo.join("models"), &pkg.join("models"));
    std::fs::copy(repo.join("package.xml"), pkg.join("package.xml")).unwrap();
    std::fs::create_dir_all(pkg.join("bin")).unwrap();
    for (name, exe) in [
        ("ibvs_node", env!("CARGO_BIN_EXE_ibvs_node")),
        ("plant_node", env!("CARGO_BIN_EXE_plant_node")),
    ] {
        std::fs::copy(exe, pkg.join("bin").join(name)).unwrap();
    }
    let bag = master.home.join("experiment.bag");
    let mut launch = master.command("roslaunch");
    launch
        .env("ROS_PACKAGE_PATH", master.home.join("pkg"))
        .args(["deep_ibvs", "experiments.launch", "world:=ideal", "gain:=adaptive"])
        .arg(format!("bag:={}", bag.display()));
    let pid = master.spawn("roslaunch", launch);
    // Scenario time, not a wait: the experiment flies for 15 s (the
    // adaptive gain converges in about 7), then the launch is interrupted.
    std::thread::sleep(Duration::from_secs(15));
    master.signal(pid, "INT");
    let deadline = std::time::Instant::now() + Duration::from_secs(15);
    while master.alive(pid) && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    let log = master.log("roslaunch");
    assert!(
        !log.contains("Cannot locate node"),
        "roslaunch did not find a node:\n{log}"
    );
    assert!(bag.exists(), "no bag written:\n{log}");

    let out_dir = master.home.join("plots");
    let args = deep_ibvs::cli::report::ReportArgs {
        bag: bag.clone(),
        out: Some(out_dir.clone()),
        state_topic: "/ibvs_node/state".into(),
        odom_topic: "/bebop/odom".into(),
        goal: vec![0.0, -0.8, 1.0],
        convergence_threshold: 0.01,
    };
    let (records, odometry, _) = deep_ibvs::cli::report::records_from_bag(&args).unwrap();
    assert!(
        records.len() > 200 && odometry > 200,
        "{} states, {odometry} odometry",
        records.len()
    );
    let first = records.iter().find(|r| r.error_norm.is_finite()).unwrap();
    let last = records.iter().rev().find(|r| r.error_norm.is_finite()).unwrap();
    assert!(
        last.error_norm < 0.3 * first.error_norm,
        "||e| {} -> {}",
        first.error_norm,
        last.error_norm
    );
    let mut out = Vec::new();
    deep_ibvs::cli::report::main(&args, &mut out).unwrap();
    for plot in ["overview.png", "error_norm.png", "position.png"] {
        assert!(
            out_dir.join(plot).metadata().map(|m| m.len() > 10_000).unwrap_or(false),
            "{plot}"
        );
    }
}
