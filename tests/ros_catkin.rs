//! The package as a ROS user gets it: cloned into `src` of a fresh catkin
//! workspace and built with Debian's catkin (`catkin_make`,
//! `catkin_make_isolated`, `catkin_make install`) and catkin-tools
//! (`catkin build`). Each workspace is sourced the way a user sources it
//! (`source devel/setup.bash`), and then only ROS's own tools are used:
//! catkin_lint, rosmsg, rosrun, roslaunch, rostopic, rospack.
//!
//! The workspace's `src/deep_ibvs` is a folder of links to this checkout
//! (everything but .git, .target, bin, .venv, .venv-baseline and out), and cargo's target
//! dir is the checkout's .target with the dev profile: cargo then finds the
//! nodes built by `cargo test` and rebuilds nothing, while catkin does all
//! of its own work (configure, message generation, install) from scratch.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::Master;
use rosrust::Message;
use rosrust_msg::deep_ibvs::ServoState;

/// A fresh workspace under `home` whose src/deep_ibvs links this checkout.
fn workspace(home: &Path, name: &str) -> PathBuf {
    let ws = home.join(name);
    let pkg = ws.join("src/deep_ibvs");
    std::fs::create_dir_all(&pkg).unwrap();
    let repo = common::repo();
    for entry in std::fs::read_dir(&repo).unwrap() {
        let entry = entry.unwrap();
        let file_name = entry.file_name();
        if [".git", ".target", "bin", ".venv", ".venv-baseline", "out"]
            .iter()
            .any(|s| file_name == *s)
        {
            continue;
        }
        std::os::unix::fs::symlink(entry.path(), pkg.join(&file_name)).unwrap();
    }
    ws
}

/// PATH of a Debian ROS user with a Rust toolchain: the toolchain of this
/// `cargo test` first (so cargo reuses its build), then the system's, so
/// that catkin and CMake find Debian's /usr/bin/python3 and not another
/// python3 earlier on this machine's PATH.
fn user_path() -> String {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let toolchain = Path::new(&cargo)
        .parent()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    format!("{toolchain}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
}

/// A command run in `dir` as the user would, plus cargo's target dir.
fn user_command(program: &str, dir: &Path) -> Command {
    let mut cmd = Command::new(program);
    // PWD too: catkin_make takes the workspace from it.
    cmd.current_dir(dir)
        .env("PWD", dir)
        .env("PATH", user_path())
        .env("CARGO_TARGET_DIR", common::repo().join(".target"))
        .env_remove("CMAKE_PREFIX_PATH")
        .env_remove("ROS_PACKAGE_PATH")
        .env_remove("PYTHONPATH");
    cmd
}

fn text(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr)
}

/// Runs `cmd`, asserts it succeeded, returns its output and its seconds.
fn run_ok(what: &str, cmd: &mut Command) -> (String, f64) {
    let t = Instant::now();
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    let secs = t.elapsed().as_secs_f64();
    let log = text(&out);
    assert!(out.status.success(), "{what} failed ({}):\n{log}", out.status);
    eprintln!("{what}: {secs:.1} s");
    (log, secs)
}

/// The environment `source SETUP` gives, without the master settings
/// (those come from the test's own master).
fn sourced_env(setup: &Path) -> HashMap<String, String> {
    let out = Command::new("bash")
        .env("PATH", user_path())
        .env_remove("CMAKE_PREFIX_PATH")
        .env_remove("ROS_PACKAGE_PATH")
        .env_remove("PYTHONPATH")
        .arg("-c")
        .arg(format!("source {} && env -0", setup.display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "source {}: {}", setup.display(), text(&out));
    let env: HashMap<String, String> = out
        .stdout
        .split(|b| *b == 0)
        .filter_map(|kv| {
            let kv = String::from_utf8_lossy(kv);
            let (k, v) = kv.split_once('=')?;
            Some((k.to_string(), v.to_string()))
        })
        .filter(|(k, _)| {
            !matches!(
                k.as_str(),
                "ROS_MASTER_URI" | "ROS_HOSTNAME" | "ROS_IP" | "ROS_HOME" | "ROS_LOG_DIR"
            )
        })
        .collect();
    assert!(
        env.contains_key("ROS_PACKAGE_PATH"),
        "{} set no ROS_PACKAGE_PATH",
        setup.display()
    );
    env
}

/// A command against `master` in the sourced environment `env`.
fn ros(master: &Master, env: &HashMap<String, String>, program: &str) -> Command {
    let mut cmd = master.command(program);
    cmd.envs(env).current_dir(&master.home).env("PWD", &master.home);
    cmd
}

/// The message's md5sum as the ROS tools see it, and its definition.
fn check_message(env: &HashMap<String, String>, ws: &Path) {
    let rust_md5 = ServoState::md5sum();
    let mut rosmsg = Command::new("rosmsg");
    rosmsg.envs(env).current_dir(ws).args(["md5", "deep_ibvs/ServoState"]);
    let (md5, _) = run_ok("rosmsg md5", &mut rosmsg);
    assert_eq!(md5.trim(), rust_md5, "rosmsg md5 against the Rust node's");
    let mut show = Command::new("rosmsg");
    show.envs(env).current_dir(ws).args(["show", "deep_ibvs/ServoState"]);
    let (definition, _) = run_ok("rosmsg show", &mut show);
    for field in [
        "uint8 STATUS_NO_CAMERA_INFO=6",
        "float64 error_norm",
        "geometry_msgs/Twist command",
    ] {
        assert!(definition.contains(field), "rosmsg show lacks {field}:\n{definition}");
    }
    let mut py = Command::new("/usr/bin/python3");
    py.envs(env).current_dir(ws).args([
        "-c",
        "from deep_ibvs.msg import ServoState; print(ServoState._md5sum, ServoState._type)",
    ]);
    let (py_out, _) = run_ok("from deep_ibvs.msg import ServoState", &mut py);
    assert_eq!(py_out.trim(), format!("{rust_md5} deep_ibvs/ServoState"));
}

/// The C++ header gencpp wrote under `include`, with the same md5sum.
fn check_cpp_header(include: &Path) {
    let header = include.join("deep_ibvs/ServoState.h");
    let text = std::fs::read_to_string(&header).unwrap_or_else(|e| panic!("{}: {e}", header.display()));
    assert!(
        text.contains(&ServoState::md5sum()),
        "{} has another md5sum",
        header.display()
    );
}

/// Waits until `rostopic echo -n 1 TOPIC` prints a message; returns it.
fn echo_once(master: &Master, env: &HashMap<String, String>, topic: &str, timeout: Duration) -> String {
    echo_filtered(master, env, topic, None, timeout)
}

/// [`echo_once`] of the first message for which the Python expression
/// `filter` of `m` holds (rostopic echo --filter).
fn echo_filtered(
    master: &Master,
    env: &HashMap<String, String>,
    topic: &str,
    filter: Option<&str>,
    timeout: Duration,
) -> String {
    let deadline = Instant::now() + timeout;
    loop {
        let mut cmd = ros(master, env, "timeout");
        cmd.args(["10", "rostopic", "echo", "-n", "1", topic]);
        if let Some(f) = filter {
            cmd.args(["--filter", f]);
        }
        let out = cmd.output().unwrap();
        let log = text(&out);
        if out.status.success() && !log.trim().is_empty() {
            return log;
        }
        assert!(Instant::now() < deadline, "rostopic echo -n 1 {topic}:\n{log}");
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// The drone's height from one bebop/odom.
fn height(master: &Master, env: &HashMap<String, String>) -> f64 {
    let out = echo_once(master, env, "/bebop/odom/pose/pose/position/z", Duration::from_secs(20));
    out.lines()
        .find_map(|l| l.trim().parse::<f64>().ok())
        .unwrap_or_else(|| panic!("no height in {out}"))
}

/// Waits until the height satisfies `ok`; returns it and the seconds taken.
fn wait_height(master: &Master, env: &HashMap<String, String>, timeout: f64, ok: impl Fn(f64) -> bool) -> (f64, f64) {
    let t = Instant::now();
    loop {
        let z = height(master, env);
        if ok(z) || t.elapsed().as_secs_f64() > timeout {
            return (z, t.elapsed().as_secs_f64());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn publish_empty(master: &Master, env: &HashMap<String, String>, topic: &str) {
    let mut cmd = ros(master, env, "rostopic");
    cmd.args(["pub", "-1", topic, "std_msgs/Empty", "{}"]);
    run_ok(&format!("rostopic pub -1 {topic}"), &mut cmd);
}

/// roslaunch deep_ibvs sim.launch in `env`; waits for ~state.
fn launch_sim(master: &Master, env: &HashMap<String, String>, label: &str, args: &[&str]) -> u32 {
    let mut launch = ros(master, env, "roslaunch");
    launch.args(["deep_ibvs", "sim.launch"]).args(args);
    let pid = master.spawn(label, launch);
    let deadline = Instant::now() + Duration::from_secs(40);
    loop {
        let mut info = ros(master, env, "rostopic");
        let out = info.args(["info", "/ibvs_node/state"]).output().unwrap();
        let t = text(&out);
        if t.contains("Publishers:") && !t.contains("Publishers: None") {
            break;
        }
        let log = master.log(label);
        assert!(
            master.alive(pid) && Instant::now() < deadline,
            "roslaunch did not start ibvs_node:\n{log}"
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    pid
}

/// Ends a roslaunch started by [`launch_sim`] and waits for it.
fn stop(master: &Master, pid: u32) {
    master.signal(pid, "INT");
    master.wait_exit(pid, Duration::from_secs(15));
}

/// One ~state through rostopic echo: the Python class genpy generated in
/// the workspace decodes what the Rust node sends (rostopic drops a
/// connection whose md5sum differs, and then prints nothing).
fn check_state(master: &Master, env: &HashMap<String, String>) -> String {
    let mut ty = ros(master, env, "rostopic");
    let (t, _) = run_ok("rostopic type", ty.args(["type", "/ibvs_node/state"]));
    assert_eq!(t.trim(), "deep_ibvs/ServoState");
    let state = echo_once(master, env, "/ibvs_node/state", Duration::from_secs(30));
    for field in ["status:", "error_norm:", "body_twist:", "latency_total:"] {
        assert!(state.contains(field), "rostopic echo lacks {field}:\n{state}");
    }
    state
}

#[test]
fn catkin_workspaces_build_source_launch_and_fly() {
    let master = Master::start("catkin");
    let t_all = Instant::now();

    // catkin_make in a fresh workspace.
    let ws = workspace(&master.home, "catkin_ws");
    let (_, make_secs) = run_ok(
        "catkin_make",
        user_command("catkin_make", &ws)
            .args(["-Ddeep_ibvs_CARGO_PROFILE=dev", "-DPYTHON_EXECUTABLE=/usr/bin/python3"]),
    );
    let (lint, _) = run_ok(
        "catkin_lint",
        user_command("catkin_lint", &ws).args(["-W2", "--strict", "src/deep_ibvs"]),
    );
    assert!(lint.contains("found 0 problems"), "catkin_lint:\n{lint}");
    let devel = sourced_env(&ws.join("devel/setup.bash"));
    check_message(&devel, &ws);
    check_cpp_header(&ws.join("devel/include"));
    for exe in ["ibvs_node", "plant_node", "deep_ibvs"] {
        assert!(
            ws.join("devel/lib/deep_ibvs").join(exe).is_file(),
            "devel space lacks {exe}"
        );
    }
    let mut rosrun = Command::new("rosrun");
    rosrun
        .envs(&devel)
        .current_dir(&ws)
        .args(["deep_ibvs", "deep_ibvs", "--help"]);
    let (help, _) = run_ok("rosrun deep_ibvs deep_ibvs --help", &mut rosrun);
    assert!(help.contains("Usage"), "{help}");

    // sim.launch from the devel space, the drone on the floor: ~state is
    // read with rostopic, then takeoff and land against plant_node.
    let pid = launch_sim(&master, &devel, "devel_launch", &["start_landed:=true"]);
    let state = check_state(&master, &devel);
    // A field path, as rqt_plot /ibvs_node/state/error_norm resolves it
    // (rqt_plot itself is not packaged in Debian).
    let norm = echo_once(&master, &devel, "/ibvs_node/state/error_norm", Duration::from_secs(10));
    let norm: f64 = norm.lines().find_map(|l| l.trim().parse().ok()).unwrap_or(f64::NAN);
    assert!(norm.is_finite() && norm > 0.0, "error_norm {norm}");
    eprintln!(
        "devel space ~state:\n{}",
        state.lines().take(12).collect::<Vec<_>>().join("\n")
    );
    let marker = echo_filtered(
        &master,
        &devel,
        "/plant_node/target",
        Some("m.ns == 'target'"),
        Duration::from_secs(10),
    );
    assert!(marker.contains("package://deep_ibvs/models/target.dae"), "{marker}");
    let mut find = ros(&master, &devel, "rospack");
    let (pkg, _) = run_ok("rospack find", find.args(["find", "deep_ibvs"]));
    assert!(Path::new(pkg.trim()).join("models/target.dae").is_file());
    assert!(Path::new(pkg.trim()).join("models/target_print.png").is_file());

    let ground = height(&master, &devel);
    assert!((0.15..0.3).contains(&ground), "starts on the floor: z {ground}");
    // The servo is publishing cmd_vel all along; landed, the drone ignores it.
    std::thread::sleep(Duration::from_secs(2));
    let still = height(&master, &devel);
    assert!((still - ground).abs() < 1e-6, "moved while landed: {ground} -> {still}");
    publish_empty(&master, &devel, "/bebop/takeoff");
    let (up, climb_secs) = wait_height(&master, &devel, 12.0, |z| z > 1.2);
    assert!(
        up > 1.2,
        "takeoff climbed only to {up} m:\n{}",
        master.log("devel_launch")
    );
    eprintln!("takeoff: {ground:.2} m -> {up:.2} m in {climb_secs:.1} s");
    publish_empty(&master, &devel, "/bebop/land");
    let (down, land_secs) = wait_height(&master, &devel, 15.0, |z| (z - ground).abs() < 1e-6);
    assert!(
        (down - ground).abs() < 1e-6,
        "land ended at {down} m:\n{}",
        master.log("devel_launch")
    );
    eprintln!("land: {down:.2} m in {land_secs:.1} s");
    stop(&master, pid);
    let log = master.log("devel_launch");
    for line in ["taking off to 1.5 m", "Flying at z", "landing", "Landed at z"] {
        assert!(log.contains(line), "plant_node did not log '{line}':\n{log}");
    }
    assert!(!log.contains("crashed"), "{log}");

    // catkin_make install, then sim.launch from the install space alone.
    run_ok(
        "catkin_make install",
        user_command("catkin_make", &ws).args(["install", "-Ddeep_ibvs_CARGO_PROFILE=dev"]),
    );
    let install = ws.join("install");
    for file in [
        "lib/deep_ibvs/ibvs_node",
        "lib/deep_ibvs/plant_node",
        "lib/deep_ibvs/deep_ibvs",
        "share/deep_ibvs/package.xml",
        "share/deep_ibvs/launch/sim.launch",
        "share/deep_ibvs/launch/bebop.launch",
        "share/deep_ibvs/launch/deep_ibvs.rviz",
        "share/deep_ibvs/config/ibvs.yaml",
        "share/deep_ibvs/models/corners.onnx",
        "share/deep_ibvs/models/README.md",
        "share/deep_ibvs/models/target.dae",
        "share/deep_ibvs/models/target_print.png",
        "share/deep_ibvs/msg/ServoState.msg",
        "lib/python3/dist-packages/deep_ibvs/msg/_ServoState.py",
        // ONNX Runtime for the CNN, found through LD_LIBRARY_PATH.
        "lib/libonnxruntime.so.1.31.1",
    ] {
        assert!(install.join(file).is_file(), "install space lacks {file}");
    }
    check_cpp_header(&install.join("include"));
    let installed = sourced_env(&install.join("setup.bash"));
    let ld_path = installed.get("LD_LIBRARY_PATH").cloned().unwrap_or_default();
    assert!(
        ld_path.split(':').any(|p| Path::new(p) == install.join("lib")),
        "install/setup.bash: LD_LIBRARY_PATH {ld_path}"
    );
    let mut find = ros(&master, &installed, "rospack");
    let (pkg, _) = run_ok("rospack find (install)", find.args(["find", "deep_ibvs"]));
    assert_eq!(Path::new(pkg.trim()), install.join("share/deep_ibvs"));
    check_message(&installed, &master.home);
    let pid = launch_sim(&master, &installed, "install_launch", &[]);
    let state = check_state(&master, &installed);
    let mut model = ros(&master, &installed, "rosparam");
    let (model, _) = run_ok("rosparam get model", model.args(["get", "/ibvs_node/model"]));
    assert!(
        model
            .trim()
            .starts_with(&install.join("share/deep_ibvs/models").display().to_string()),
        "model not from the install space: {model}"
    );
    stop(&master, pid);
    let status = state
        .lines()
        .find_map(|l| l.trim().strip_prefix("status: "))
        .and_then(|s| s.trim().parse::<u8>().ok());
    assert!(
        matches!(status, Some(0..=2)),
        "install space servo status {status:?}:\n{state}\n{}",
        master.log("install_launch")
    );

    // catkin_make_isolated in another fresh workspace.
    let ws_iso = workspace(&master.home, "isolated_ws");
    run_ok(
        "catkin_make_isolated",
        user_command("catkin_make_isolated", &ws_iso).args([
            "--cmake-args",
            "-Ddeep_ibvs_CARGO_PROFILE=dev",
            "-DPYTHON_EXECUTABLE=/usr/bin/python3",
        ]),
    );
    let iso = sourced_env(&ws_iso.join("devel_isolated/setup.bash"));
    check_message(&iso, &ws_iso);
    assert!(ws_iso
        .join("devel_isolated/deep_ibvs/lib/deep_ibvs/ibvs_node")
        .is_file());

    // catkin build (catkin-tools) in another fresh workspace.
    let ws_tools = workspace(&master.home, "tools_ws");
    run_ok("catkin init", user_command("catkin", &ws_tools).arg("init"));
    run_ok(
        "catkin config",
        user_command("catkin", &ws_tools).args([
            "config",
            "--cmake-args",
            "-Ddeep_ibvs_CARGO_PROFILE=dev",
            "-DPYTHON_EXECUTABLE=/usr/bin/python3",
        ]),
    );
    let (build_log, tools_secs) = run_ok(
        "catkin build",
        user_command("catkin", &ws_tools).args(["build", "--no-status"]),
    );
    assert!(
        build_log.contains("1 packages succeeded") || build_log.contains("[build] Summary: All 1 packages succeeded"),
        "{build_log}"
    );
    let tools = sourced_env(&ws_tools.join("devel/setup.bash"));
    check_message(&tools, &ws_tools);
    check_cpp_header(&ws_tools.join("devel/include"));
    let mut rosrun = Command::new("rosrun");
    rosrun
        .envs(&tools)
        .current_dir(&ws_tools)
        .args(["deep_ibvs", "deep_ibvs", "--help"]);
    run_ok("rosrun deep_ibvs deep_ibvs --help (catkin build)", &mut rosrun);
    assert!(ws_tools.join("devel/lib/deep_ibvs/plant_node").is_file());

    // The workspaces' build folders hold links or copies of the binaries:
    // gone with them (the links in src point at this checkout and are
    // removed, not followed).
    for w in [&ws, &ws_iso, &ws_tools] {
        let _ = std::fs::remove_dir_all(w);
    }
    eprintln!(
        "catkin_make {make_secs:.1} s, catkin build {tools_secs:.1} s, whole test {:.1} s",
        t_all.elapsed().as_secs_f64()
    );
}
