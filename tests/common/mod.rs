//! Helpers of the ROS tests: each test starts its own rosmaster on a free
//! port (so tests run in parallel without meeting), runs the real nodes and
//! Debian's ROS tools against it, and ends every process it started.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use deep_ibvs::ibvs::Pose4;
use deep_ibvs::image::RgbImage;
use deep_ibvs::plant::render::render;
use deep_ibvs::plant::world::{World, WorldKind};

/// ROS tests of one binary run one at a time: each is about timing on a
/// 2-core machine, and the others' nodes would eat its CPU.
static SERIAL: Mutex<()> = Mutex::new(());

pub struct Master {
    pub port: u16,
    pub home: PathBuf,
    master: Child,
    children: Mutex<Vec<Child>>,
    _serial: std::sync::MutexGuard<'static, ()>,
}

/// The port rosmaster chose itself (`-p 0`), from its log: no port is
/// bound and released here first, so two tests cannot race for one.
fn master_port(log_dir: &Path) -> Option<u16> {
    let log = std::fs::read_to_string(log_dir.join("master.log")).ok()?;
    let uri = log.split("uri[http://").nth(1)?;
    let host_port = uri.split('/').next()?;
    host_port.rsplit(':').next()?.parse().ok()
}

/// The predictive servo (issue 12) compensating `delay` s, the paper's
/// configuration otherwise: what `sim --gain predictive` flies.
pub fn predictive_servo(delay: f64) -> deep_ibvs::servo::ServoConfig {
    use deep_ibvs::ibvs::{Gain, LawConfig, PredictionConfig, Reduction};
    use deep_ibvs::servo::params::{PREDICTIVE_DAMPING, PREDICTIVE_LAMBDA};
    deep_ibvs::servo::ServoConfig {
        law: LawConfig {
            gain: Gain::Constant {
                lambda: PREDICTIVE_LAMBDA,
            },
            reduction: Reduction::VirtualCamera,
            damping: PREDICTIVE_DAMPING,
            ..LawConfig::default()
        },
        prediction: Some(PredictionConfig {
            delay,
            ..PredictionConfig::default()
        }),
        ..deep_ibvs::servo::ServoConfig::paper()
    }
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

impl Master {
    pub fn start(name: &str) -> Master {
        let serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let home = std::env::temp_dir().join(format!("deep_ibvs_{name}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&home);
        std::fs::create_dir_all(&home).expect("ros home");
        let mut master = Command::new("rosmaster");
        master
            .args(["--core", "-p", "0"])
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let mut master = Self::env_on(&mut master, 0, &home)
            .spawn()
            .expect("rosmaster not found: run scripts/setup.sh (Debian's ros-core)");
        let deadline = Instant::now() + Duration::from_secs(20);
        let port = loop {
            if let Some(port) = master_port(&home.join("log")) {
                if TcpStream::connect(("127.0.0.1", port)).is_ok() {
                    break port;
                }
            }
            if Instant::now() > deadline {
                let _ = master.kill();
                panic!(
                    "rosmaster did not come up (no uri in {})",
                    home.join("log/master.log").display()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        Master {
            port,
            home,
            master,
            children: Mutex::new(Vec::new()),
            _serial: serial,
        }
    }

    fn env_on<'a>(cmd: &'a mut Command, port: u16, home: &Path) -> &'a mut Command {
        cmd.env("ROS_MASTER_URI", format!("http://127.0.0.1:{port}"))
            .env("ROS_HOSTNAME", "127.0.0.1")
            .env_remove("ROS_IP")
            .env("ROS_HOME", home)
            .env("ROS_LOG_DIR", home.join("log"))
            .env("ROS_PACKAGE_PATH", repo())
            .env("PYTHONUNBUFFERED", "1")
    }

    /// A command wired to this master.
    pub fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut cmd = Command::new(program);
        Self::env_on(&mut cmd, self.port, &self.home);
        cmd
    }

    /// Starts a process that is ended when the master is dropped; its
    /// stdout and stderr go to files in the master's home.
    pub fn spawn(&self, label: &str, mut cmd: Command) -> u32 {
        let out = std::fs::File::create(self.home.join(format!("{label}.out"))).expect("log file");
        let err = std::fs::File::create(self.home.join(format!("{label}.err"))).expect("log file");
        let child = cmd
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {label}: {e}"));
        let pid = child.id();
        self.children.lock().unwrap().push(child);
        pid
    }

    /// Starts a process and returns it (the caller waits for it).
    pub fn run_piped(&self, mut cmd: Command) -> Child {
        cmd.stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn")
    }

    pub fn log(&self, label: &str) -> String {
        let out = std::fs::read_to_string(self.home.join(format!("{label}.out"))).unwrap_or_default();
        let err = std::fs::read_to_string(self.home.join(format!("{label}.err"))).unwrap_or_default();
        out + &err
    }

    /// Whether a spawned process is still running.
    pub fn alive(&self, pid: u32) -> bool {
        let mut children = self.children.lock().unwrap();
        children
            .iter_mut()
            .find(|c| c.id() == pid)
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    pub fn signal(&self, pid: u32, signal: &str) {
        let _ = Command::new("kill")
            .args([&format!("-{signal}"), &pid.to_string()])
            .status();
    }

    pub fn ibvs_node(&self, params: &[(&str, &str)]) -> Command {
        let mut cmd = self.command(env!("CARGO_BIN_EXE_ibvs_node"));
        for (k, v) in params {
            cmd.arg(format!("_{k}:={v}"));
        }
        cmd
    }

    /// Waits up to `timeout` for a spawned process to end; whether it did.
    pub fn wait_exit(&self, pid: u32, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while self.alive(pid) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        !self.alive(pid)
    }

    /// Starts ibvs_node with the adaptive gain and waits until it
    /// advertises `cmd_vel` (the global name it resolves to).
    pub fn start_ibvs_node(&self, cmd_vel: &str) -> u32 {
        let pid = self.spawn("ibvs_node", self.ibvs_node(&[("gain", "adaptive")]));
        self.wait_for_publisher(cmd_vel, Duration::from_secs(20));
        pid
    }

    /// Waits until a node has registered a publisher of `topic`.
    pub fn wait_for_publisher(&self, topic: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            let out = self.command("rostopic").args(["info", topic]).output();
            if let Ok(out) = out {
                let text = String::from_utf8_lossy(&out.stdout);
                if text.contains("Publishers:") && !text.contains("Publishers: None") {
                    return;
                }
            }
            assert!(Instant::now() < deadline, "no publisher of {topic}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Master {
    fn drop(&mut self) {
        let mut children = self.children.lock().unwrap_or_else(|p| p.into_inner());
        for c in children.iter_mut() {
            let _ = Command::new("kill").args(["-INT", &c.id().to_string()]).status();
        }
        let deadline = Instant::now() + Duration::from_secs(3);
        for c in children.iter_mut() {
            while matches!(c.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = self.master.kill();
        let _ = self.master.wait();
        // The home holds the nodes' logs, the bags and, for the launch
        // test, a copy of the package (400 MB): kept only when the test
        // failed, for its logs (every `make test` used to leave about
        // 420 MB in the temporary directory).
        if std::thread::panicking() {
            eprintln!("ROS home kept for its logs: {}", self.home.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.home);
        }
    }
}

/// One JSON line of tests/ros/echo_json.py.
#[derive(Debug, Clone)]
pub struct Echoed {
    pub topic: String,
    pub received: f64,
    pub msg: serde_json::Value,
}

/// Runs echo_json.py for `seconds` on `topics` in the background; returns
/// once it is subscribed, with a handle that collects its lines.
pub struct Echo {
    child: Child,
    /// Drains the pipe as lines arrive: a full pipe would stall rospy's
    /// callbacks and bunch the receive times.
    reader: std::thread::JoinHandle<Vec<String>>,
}

impl Echo {
    pub fn start(master: &Master, seconds: f64, topics: &[&str]) -> Echo {
        let mut cmd = master.command("/usr/bin/python3");
        cmd.arg(repo().join("tests/ros/echo_json.py"))
            .arg(seconds.to_string())
            .args(topics);
        let mut child = master.run_piped(cmd);
        let stdout = child.stdout.take().expect("stdout");
        let mut lines = BufReader::new(stdout);
        let mut first = String::new();
        lines.read_line(&mut first).expect("echo_json.py output");
        assert!(first.contains("ready"), "echo_json.py did not start: {first}");
        let reader = std::thread::spawn(move || lines.lines().map_while(Result::ok).collect());
        Echo { child, reader }
    }

    pub fn finish(mut self) -> Vec<Echoed> {
        let _ = self.child.wait();
        let lines = self.reader.join().unwrap_or_default();
        lines
            .iter()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v.get("topic").is_some())
            .map(|v| Echoed {
                topic: v["topic"].as_str().unwrap_or_default().to_string(),
                received: v["received"].as_f64().unwrap_or(f64::NAN),
                msg: v["msg"].clone(),
            })
            .collect()
    }
}

/// The ideal world seen from `pose` with the paper's camera.
pub fn view(pose: Pose4) -> RgbImage {
    let camera = deep_ibvs::ibvs::PinholeCamera::paper();
    let mut img = RgbImage::new(camera.width, camera.height);
    let w_t_c = pose.camera_pose(&deep_ibvs::ibvs::CameraMount::default());
    render(&World::new(WorldKind::Ideal), &camera, &w_t_c, 0.0, &mut img).expect("render");
    img
}

/// The ideal world seen from `pose`, written as raw RGB8 bytes.
pub fn raw_frame(dir: &Path, pose: Pose4) -> PathBuf {
    let img = view(pose);
    let path = dir.join("frame.rgb");
    std::fs::write(&path, &img.data).expect("write frame");
    path
}

/// Publishes frames by tests/ros/publish_frames.py and waits for it; returns
/// its JSON lines (kind, stamp, wall).
pub fn publish_frames(
    master: &Master,
    raw: &Path,
    rate: f64,
    sequence: &str,
    extra: &[&str],
) -> Vec<serde_json::Value> {
    let mut cmd = master.command("/usr/bin/python3");
    cmd.arg(repo().join("tests/ros/publish_frames.py"))
        .arg(raw)
        .args(["640", "480", &rate.to_string(), sequence])
        .args(extra);
    let out = cmd.output().expect("publish_frames.py");
    assert!(
        out.status.success(),
        "publish_frames.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The ~state answering the frame stamped `stamp`: the first with that
/// stamp and a frame_id. The watchdog's hovers are stamped with the wall
/// time and have no frame_id; one in every few hundred lands within the
/// 0.1 ms that matches a frame's stamp, and it answers no frame.
pub fn answer_to<'a>(states: impl IntoIterator<Item = &'a Echoed>, stamp: f64) -> Option<&'a Echoed> {
    states.into_iter().find(|s| {
        let matches = (s.msg["header"]["stamp"].as_f64().unwrap_or(f64::NAN) - stamp).abs() < 1e-4;
        matches && !s.msg["header"]["frame_id"].as_str().unwrap_or("").is_empty()
    })
}

/// Whether a state is the hover the node answers a frame with when its
/// processing took longer than ~frame_timeout: the safety a loaded host
/// (CI runs several nodes on two cores) may trigger on any frame.
pub fn late_hover(e: &Echoed) -> bool {
    status(e) == 5
        && e.msg["status_text"]
            .as_str()
            .unwrap_or("")
            .starts_with("processing took")
}

/// Each state's status and text, for a failing assertion's message.
pub fn describe(states: &[&Echoed]) -> String {
    states
        .iter()
        .map(|s| format!("{} {}", status(s), s.msg["status_text"].as_str().unwrap_or("")))
        .collect::<Vec<_>>()
        .join("; ")
}

/// The status code of an echoed ~state (99 if it has none).
pub fn status(e: &Echoed) -> u64 {
    e.msg["status"].as_u64().unwrap_or(99)
}

pub fn cmd_fields(e: &Echoed) -> [f64; 4] {
    let g = |a: &str, b: &str| e.msg[a][b].as_f64().unwrap_or(f64::NAN);
    [g("linear", "x"), g("linear", "y"), g("linear", "z"), g("angular", "z")]
}
