#!/usr/bin/env python3
"""`make latency`: end-to-end latency of ibvs_node and of a minimal rospy
baseline (baseline_node.py), in one run, on a master of their own.

For each node and each frame rate it publishes the same camera frame (the
paper's start view, or with --view goal the view at the paper's goal pose,
where the drone hovers once it has converged; grabbed once from plant_node)
on bebop/image_raw, each
stamped just before it is sent, and a separate subscriber (this process)
receives bebop/cmd_vel and the node's answer (ibvs_node's ~state, the
baseline's ~answer), both carrying the image's stamp; each node publishes
cmd_vel and then its answer, one pair per frame it answered. End to end is
the image stamp to the cmd_vel's arrival here. Per stage: ibvs_node's
latency_* fields and `unattributed` (its total less those stages: the
servo's verification, the frame's checks, the tracker); the baseline's own
timings. CPU: the node's user + system time over the frames' wall time,
from /proc.

    bench.py [--frames 300] [--rates 30 60] [--view start|goal] [--json] [--bin DIR] [--python PY] [--per-frame FILE]
"""
import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import genpy.dynamic
import rospy
from geometry_msgs.msg import Twist
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STAGES = ["convert", "preprocess", "infer", "decode", "control", "total"]
BASELINE_STAGES = ["preprocess", "infer", "control", "total", "receive"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid):
    """User + system seconds of a process (fields 14 and 15 of /proc/PID/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(sorted_values, p):
    if not sorted_values:
        return float("nan")
    return sorted_values[round((len(sorted_values) - 1) * p)]


def summary_ms(values):
    v = sorted(values)
    return {"median": percentile(v, 0.5) * 1e3, "p99": percentile(v, 0.99) * 1e3, "max": percentile(v, 1.0) * 1e3}


class Processes:
    """Child processes, stopped last first with SIGINT (then SIGKILL)."""

    def __init__(self, env, log_dir):
        self.env, self.log_dir, self.children = env, log_dir, []

    def start(self, name, argv):
        log = open(os.path.join(self.log_dir, name + ".log"), "w")
        p = subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.children.append((name, p))
        return p

    def stop(self, p):
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

    def stop_all(self):
        for _, p in reversed(self.children):
            self.stop(p)


class Answers:
    """cmd_vel arrivals and the answers that follow them, in order."""

    def __init__(self, answer_topic, kind):
        self.lock = threading.Lock()
        self.cmds, self.answers = [], []
        self.kind, self.cls = kind, None
        self.subs = [
            rospy.Subscriber("/bebop/cmd_vel", Twist, self.on_cmd, tcp_nodelay=True),
            rospy.Subscriber(answer_topic, rospy.AnyMsg, self.on_answer, tcp_nodelay=True),
        ]

    def on_cmd(self, msg):
        t = time.time()
        with self.lock:
            self.cmds.append((t, twist_key(msg)))

    def on_answer(self, raw):
        arrival = time.time()
        if self.cls is None:
            header = raw._connection_header
            if self.kind == "baseline":
                self.cls = Float64MultiArray
            else:
                self.cls = genpy.dynamic.generate_dynamic(header["type"], header["message_definition"])[header["type"]]
        msg = self.cls()
        msg.deserialize(raw._buff)
        if self.kind == "baseline":
            n = len(BASELINE_STAGES)
            stamp, stages = msg.data[0], dict(zip(BASELINE_STAGES, msg.data[1 : 1 + n]))
            status, command = 0, tuple(msg.data[1 + n : 5 + n])
        else:
            # The watchdog's hover (no frame answered in time) is not an
            # answer to a frame: it is paired with its own cmd_vel and left
            # out of the figures.
            if msg.status == 5 and msg.status_text.startswith("no frame answered"):
                stamp, stages, status = None, None, msg.status
            else:
                stamp = msg.header.stamp.to_sec()
                stages = {s: getattr(msg, "latency_" + s) for s in STAGES}
                # The node's own time in none of its stages: the servo's
                # verification of the print, the frame's checks and the
                # corner tracker (~state has no field for them).
                staged = sum(stages[s] for s in STAGES if s != "total")
                stages["unattributed"] = max(0.0, stages["total"] - staged)
                # The image's transport: its stamp to the callback's entry.
                stages["receive"] = msg.image_age
                status = msg.status
            self.desired = list(msg.desired_corners)
            command = twist_key(msg.command)
        with self.lock:
            self.answers.append((stamp, stages, status, command, arrival))

    def paired(self):
        """Whether both a cmd_vel and an answer have come since the last take."""
        with self.lock:
            return bool(self.cmds) and bool(self.answers)

    def take(self):
        with self.lock:
            cmds, answers = self.cmds, self.answers
            self.cmds, self.answers = [], []
        return cmds, answers

    def close(self):
        for s in self.subs:
            s.unregister()


def twist_key(t):
    """The four values the drone flies, which pair a cmd_vel with its answer."""
    return (t.linear.x, t.linear.y, t.linear.z, t.angular.z)


# How much later than its answer a cmd_vel may still arrive here: the two
# topics come over separate connections, so their order at this
# subscriber is not the node's.
# On a loaded 2-core host (the test suite runs three benchmarks at once)
# this side's threads record the two arrivals up to about 10 ms apart:
# at 5 ms one answer of 30 was left without its cmd_vel twice in one
# session. Under a 60 Hz frame period less the node's time, so that the
# next frame's cmd_vel never enters an answer's window.
REORDER_S = 0.012


def pair(cmds, answers):
    """The cmd_vel arrival time of each answer, None where none matches.

    An answer's cmd_vel carries the same command and arrived after the
    image was stamped and before the answer did (or up to REORDER_S
    after: separate connections): of those, the last before the answer,
    else the first after it. Not by position, nor by value alone: the
    benchmark plays one frame over and over, so that every answer carries
    the same command, and a cmd_vel taken before the measurement began
    (whose answer came after it) would shift every later pair by one
    frame (at 30 Hz, a one-frame "hold" of 33 ms that no message ever
    had). A watchdog hover (no stamp) takes the last unpaired hover that
    arrived before it.
    """
    used = [False] * len(cmds)
    out = []
    for stamp, _, _, key, arrival in answers:
        lo = float("-inf") if stamp is None else stamp
        window = [
            i for i, (t, k) in enumerate(cmds) if not used[i] and k == key and lo <= t <= arrival + REORDER_S
        ]
        before = [i for i in window if cmds[i][0] <= arrival]
        pick = before[-1] if before else (window[0] if window else None)
        if pick is not None:
            used[pick] = True
        out.append(None if pick is None else cmds[pick][0])
    return out


def publish(pub, frame, rate, count):
    period = 1.0 / rate
    start = time.time()
    for k in range(count):
        due = start + k * period
        time.sleep(max(0.0, due - time.time()))
        frame.header.stamp = rospy.Time.from_sec(time.time())
        pub.publish(frame)


def measure(pub, frame, answers, pid, rate, frames):
    publish(pub, frame, rate, 15)  # warm-up, not counted
    # On a loaded machine the node (loading its model) or this side's
    # connections to its topics can take longer than the warm-up: more of
    # it until a cmd_vel and an answer have both come (at most 20 s), so
    # that no frame measured is lost to a connection still being made.
    deadline = time.time() + 20.0
    while not answers.paired() and time.time() < deadline:
        publish(pub, frame, rate, 5)
        time.sleep(0.1)
    time.sleep(0.5)
    answers.take()
    cpu0, wall0 = cpu_seconds(pid), time.time()
    begun = wall0
    publish(pub, frame, rate, frames)
    time.sleep(1.0 / rate)
    cpu = (cpu_seconds(pid) - cpu0) / (time.time() - wall0)
    time.sleep(0.5)
    cmds, got = answers.take()
    # An answer to a warm-up frame that came after the take is not a frame
    # of the measurement.
    got = [g for g in got if g[0] is None or g[0] >= begun]
    arrivals = pair(cmds, got)
    end_to_end = [t - g[0] for t, g in zip(arrivals, got) if g[0] is not None and t is not None]
    per_frame = [
        {"stamp": g[0], "end_to_end_ms": (t - g[0]) * 1e3, "stages_ms": {k: v * 1e3 for k, v in g[1].items()}}
        for t, g in zip(arrivals, got)
        if g[0] is not None and t is not None
    ]
    unpaired = sum(1 for t, g in zip(arrivals, got) if g[0] is not None and t is None)
    watchdog = sum(1 for g in got if g[0] is None)
    got = [g for g in got if g[0] is not None]
    stages = {s: summary_ms([g[1][s] for g in got]) for s in got[0][1]} if got else {}
    return {
        "rate_hz": rate,
        "published": frames,
        "answered": len(got),
        "end_to_end_ms": summary_ms(end_to_end),
        "stages_ms": stages,
        "cpu_share": cpu,
        "watchdog_hovers": watchdog,
        "answers_without_cmd_vel": unpaired,
        "statuses": sorted({g[2] for g in got}),
        "per_frame": per_frame,
    }


def wait_for(condition, seconds, what):
    deadline = time.time() + seconds
    while not condition():
        if time.time() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.05)


# plant_node's ~start_pose (x, y, z, yaw) per view: the paper's start is
# plant_node's default; its goal (Pose4::paper_goal) is where the print is
# about 200 px wide, aligned on two pyramid levels instead of one.
VIEWS = {"start": None, "goal": "[0.0, -0.8, 1.0, 1.5707963267948966]"}


def grab_frame(procs, bin_dir, view):
    argv = [os.path.join(bin_dir, "plant_node")]
    if VIEWS[view] is not None:
        argv.append(f"_start_pose:={VIEWS[view]}")
    plant = procs.start("plant_node", argv)
    try:
        frame = rospy.wait_for_message("/bebop/image_raw", Image, timeout=30)
    finally:
        procs.stop(plant)
    frame.header.frame_id = "camera_optical"
    return frame


def run_node(procs, pub, frame, kind, argv, answer_topic, rates, frames, desired=None):
    node = procs.start(kind, argv)
    answers = Answers(answer_topic, kind)
    try:
        wait_for(lambda: pub.get_num_connections() > 0 or node.poll() is not None, 30, f"{kind} to subscribe")
        if node.poll() is not None:
            raise RuntimeError(f"{kind} exited with {node.returncode}; see its log")
        rows = [measure(pub, frame, answers, node.pid, rate, frames) for rate in rates]
        return rows, getattr(answers, "desired", desired)
    finally:
        answers.close()
        procs.stop(node)


def table(results):
    lines = [
        "| node | rate | frames answered | end to end median / p99 / max, ms | CPU, % of a core | per stage median / p99 / max, ms |",
        "|---|---|---|---|---|---|",
    ]
    for name, rows in results.items():
        for r in rows:
            e = r["end_to_end_ms"]
            stages = "; ".join(
                f"{s} {v['median']:.2f} / {v['p99']:.2f} / {v['max']:.2f}" for s, v in r["stages_ms"].items()
            )
            lost = r["answers_without_cmd_vel"]
            answered = f"{r['answered']} of {r['published']}" + (f" ({lost} without a cmd_vel)" if lost else "")
            lines.append(
                f"| {name} | {r['rate_hz']:g} Hz | {answered} "
                f"| {e['median']:.2f} / {e['p99']:.2f} / {e['max']:.2f} | {100 * r['cpu_share']:.0f} | {stages} |"
            )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--rates", type=float, nargs="+", default=[30.0, 60.0])
    parser.add_argument(
        "--view", choices=sorted(VIEWS), default="start",
        help="the frame played: the paper's start view (the issue's figures) or its goal view",
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON after the table")
    parser.add_argument("--python", default=sys.executable, help="the interpreter of the baseline node")
    parser.add_argument("--bin", default=os.path.join(REPO, "bin"), help="where ibvs_node and plant_node are")
    parser.add_argument(
        "--per-frame", metavar="FILE",
        help="write one JSON line per answered frame (node, rate, stamp, end to end and stages, ms): what makes the p99",
    )
    args = parser.parse_args()

    home = tempfile.mkdtemp(prefix="deep_ibvs_latency_")
    port = free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOME=home, ROS_LOG_DIR=home, ROS_IP="127.0.0.1")
    env.pop("ROS_HOSTNAME", None)
    os.environ.update(ROS_MASTER_URI=env["ROS_MASTER_URI"], ROS_HOME=home, ROS_LOG_DIR=home, ROS_IP="127.0.0.1")
    procs = Processes(env, home)
    try:
        procs.start("rosmaster", ["rosmaster", "--core", "-p", str(port)])

        def master_up():
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0

        wait_for(master_up, 20, "the master")
        rospy.init_node("latency_bench", anonymous=True, disable_signals=True)
        frame = grab_frame(procs, args.bin, args.view)
        pub = rospy.Publisher("/bebop/image_raw", Image, queue_size=1, tcp_nodelay=True)
        results = {}
        rows, desired = run_node(
            procs, pub, frame, "ibvs_node", [os.path.join(args.bin, "ibvs_node")], "/ibvs_node/state",
            args.rates, args.frames,
        )
        results["ibvs_node"] = rows
        # The same node with every frame through the network (no tracking
        # of the print from one frame to the next): what a frame costs when
        # the print is first found, or found again.
        rows, _ = run_node(
            procs, pub, frame, "ibvs_node", [os.path.join(args.bin, "ibvs_node"), "_track_print:=false"],
            "/ibvs_node/state", args.rates, args.frames,
        )
        results["ibvs_node, network every frame"] = rows
        if not desired:
            raise RuntimeError("ibvs_node published no state: no desired corners for the baseline")
        baseline = [
            args.python, os.path.join(REPO, "scripts", "latency", "baseline_node.py"),
            "--model", os.path.join(REPO, "models", "corners.onnx"), "--desired", *[str(d) for d in desired],
        ]
        rows, _ = run_node(procs, pub, frame, "baseline", baseline, "/baseline_node/answer", args.rates, args.frames)
        results["rospy baseline"] = rows
    finally:
        procs.stop_all()
    if args.per_frame:
        with open(args.per_frame, "w") as out:
            for name, rows in results.items():
                for r in rows:
                    for f in r["per_frame"]:
                        out.write(json.dumps(dict(node=name, rate_hz=r["rate_hz"], **f)) + "\n")
    for rows in results.values():
        for r in rows:
            del r["per_frame"]
            r["view"] = args.view
    print(f"view: {args.view}")
    print(table(results))
    if args.json:
        print(json.dumps(results))
    print(f"(logs in {home})", file=sys.stderr)


if __name__ == "__main__":
    main()
