#!/usr/bin/env python3
"""The baseline of `make latency`: the least a Python servo node does.

rospy + cv2 + onnxruntime with the shipped model: the frame resized and
luma-equalized as ibvs_node does, the network, and the point law
(v = -lambda L+ e on the four corners at one fixed depth) mapped to the
drone's body axes and saturated. No alignment, no verification, no sanity
checks, no tracking, no hover paths: a node nobody should fly, kept as the
yardstick of what the Rust node's extra work costs.

Publishes bebop/cmd_vel (geometry_msgs/Twist) and then ~answer
(std_msgs/Float64MultiArray: the image's stamp, the seconds spent in
preprocessing, the network, the law and in all, the image's transport,
and the command's four values), one pair per frame, as ibvs_node
publishes cmd_vel and then ~state.

    baseline_node.py --model MODEL --desired u0 v0 u1 v1 u2 v2 u3 v3
"""
import argparse
import time

import cv2
import numpy as np
import onnxruntime as ort
import rospy
from geometry_msgs.msg import Twist
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray


def interaction_matrix(x, y, z):
    """The classic point interaction matrix (2 x 6) of a normalized point."""
    return np.array(
        [
            [-1.0 / z, 0.0, x / z, x * y, -(1.0 + x * x), y],
            [0.0, -1.0 / z, y / z, 1.0 + y * y, -x * y, -x],
        ]
    )


class Baseline:
    def __init__(self, args):
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
        shape = self.session.get_inputs()[0].shape
        self.in_h, self.in_w = int(shape[2]), int(shape[3])
        self.fx, self.cx, self.cy = args.fx, args.cx, args.cy
        desired = np.array(args.desired, dtype=float).reshape(4, 2)
        self.desired = np.column_stack([(desired[:, 0] - self.cx) / self.fx, (desired[:, 1] - self.cy) / self.fx])
        self.depth, self.gain, self.limit = args.depth, args.gain, args.limit
        self.cmd = rospy.Publisher("bebop/cmd_vel", Twist, queue_size=1, tcp_nodelay=True)
        self.answer = rospy.Publisher("~answer", Float64MultiArray, queue_size=10, tcp_nodelay=True)
        rospy.Subscriber("bebop/image_raw", Image, self.on_image, queue_size=1, buff_size=2**24, tcp_nodelay=True)

    def on_image(self, msg):
        t0 = time.perf_counter()
        # The image's transport: its stamp (wall time) to this callback.
        receive = time.time() - msg.header.stamp.to_sec()
        frame = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
        small = cv2.resize(frame, (self.in_w, self.in_h), interpolation=cv2.INTER_AREA)
        ycc = cv2.cvtColor(small, cv2.COLOR_RGB2YCrCb)
        ycc[:, :, 0] = cv2.equalizeHist(ycc[:, :, 0])
        rgb = cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)
        tensor = ((rgb.astype(np.float32) / 255.0 - 0.5) / 0.25).transpose(2, 0, 1)[None]
        t1 = time.perf_counter()
        corners = self.session.run(["corners"], {"image": np.ascontiguousarray(tensor)})[0].reshape(4, 2)
        t2 = time.perf_counter()
        u, v = corners[:, 0] * msg.width, corners[:, 1] * msg.height
        x, y = (u - self.cx) / self.fx, (v - self.cy) / self.fx
        error = (np.column_stack([x, y]) - self.desired).reshape(-1)
        jacobian = np.vstack([interaction_matrix(x[i], y[i], self.depth) for i in range(4)])
        twist_cam = -self.gain * np.linalg.pinv(jacobian) @ error
        # Optical (x right, y down, z forward) to the body's FLU axes; the
        # drone flies vx, vy, vz and the yaw rate only.
        body = np.clip([twist_cam[2], -twist_cam[0], -twist_cam[1], -twist_cam[4]], -self.limit, self.limit)
        cmd = Twist()
        cmd.linear.x, cmd.linear.y, cmd.linear.z, cmd.angular.z = (float(b) for b in body)
        t3 = time.perf_counter()
        self.cmd.publish(cmd)
        # The command follows the stages, so that the benchmark pairs this
        # answer with its cmd_vel by value.
        stages = [t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t0, receive]
        command = [cmd.linear.x, cmd.linear.y, cmd.linear.z, cmd.angular.z]
        self.answer.publish(Float64MultiArray(data=[msg.header.stamp.to_sec(), *stages, *command]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--desired", type=float, nargs=8, required=True, help="desired corners, px")
    parser.add_argument("--fx", type=float, default=462.137)
    parser.add_argument("--cx", type=float, default=320.0)
    parser.add_argument("--cy", type=float, default=240.0)
    parser.add_argument("--depth", type=float, default=1.0, help="the one depth of every corner, m")
    parser.add_argument("--gain", type=float, default=0.1)
    parser.add_argument("--limit", type=float, default=0.5)
    args, _ = parser.parse_known_args(rospy.myargv()[1:])
    rospy.init_node("baseline_node")
    Baseline(args)
    rospy.spin()


if __name__ == "__main__":
    main()
