#!/usr/bin/python3
"""Publishes camera frames on /bebop/image_raw from a raw RGB8 file, in a
scripted sequence of good and broken frames, and prints one JSON line per
frame published (its kind, stamp and wall time).

    publish_frames.py RAW_RGB WIDTH HEIGHT RATE SEQUENCE [--camera-info KIND] [--topic T]

SEQUENCE is comma-separated KIND*COUNT items; KIND is one of good,
bad_encoding, bad_step, truncated, zero_size, backwards (good frames whose
stamps restart 5 s earlier), pause (publish nothing for COUNT frames),
garbage (bytes that are no sensor_msgs/Image: a good frame's serialization
cut inside its encoding field, sent as an Image).
--camera-info zeros|nan|huge publishes a broken camera_info before the frames.
--topic publishes the frames there instead of /bebop/image_raw.
"""
import io
import json
import sys
import time

import rospy
from sensor_msgs.msg import CameraInfo, Image


class ImageBytes(rospy.AnyMsg):
    """Bytes sent as a sensor_msgs/Image, serialized or not."""

    _md5sum = Image._md5sum
    _type = Image._type
    _full_text = Image._full_text

    def __init__(self, data):
        super().__init__()
        self._buff = data


def serialized(msg):
    out = io.BytesIO()
    msg.serialize(out)
    return out.getvalue()


def option(name):
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv[6:-1] else None


def main():
    raw_path, width, height, rate, sequence = sys.argv[1:6]
    width, height, rate = int(width), int(height), float(rate)
    info_kind = option("--camera-info")
    topic = option("--topic") or "/bebop/image_raw"
    data = open(raw_path, "rb").read()
    rospy.init_node("publish_frames", anonymous=True, disable_signals=True)
    # Raw bytes only where the sequence needs them; Image messages otherwise.
    raw_bytes = "garbage" in sequence
    pub = rospy.Publisher(topic, ImageBytes if raw_bytes else Image, queue_size=1, tcp_nodelay=True)
    info_pub = rospy.Publisher("/bebop/camera_info", CameraInfo, queue_size=1, latch=True)
    deadline = time.time() + 10.0
    while pub.get_num_connections() == 0 and time.time() < deadline:
        time.sleep(0.05)
    if info_kind:
        deadline = time.time() + 10.0
        while info_pub.get_num_connections() == 0 and time.time() < deadline:
            time.sleep(0.05)
        if info_kind == "huge":
            # A lying size with the real intrinsics.
            info = CameraInfo(width=4294967295, height=4294967295)
            info.K = [462.137, 0, 320, 0, 462.137, 240, 0, 0, 1]
        else:
            info = CameraInfo(width=width, height=height)
            value = 0.0 if info_kind == "zeros" else float("nan")
            info.K = [value, 0, value, 0, value, value, 0, 0, 1]
        info_pub.publish(info)
        time.sleep(0.3)
    time.sleep(0.3)
    offset = 0.0
    period = 1.0 / rate
    for item in sequence.split(","):
        kind, count = item.split("*")
        for _ in range(int(count)):
            start = time.time()
            if kind == "pause":
                time.sleep(period)
                continue
            if kind == "backwards" and offset == 0.0:
                offset = -5.0
            msg = Image(height=height, width=width, encoding="rgb8", step=width * 3, data=data)
            if kind == "bad_encoding":
                msg.encoding = "yuv422"
            elif kind == "bad_step":
                msg.step = width * 3 - 7
            elif kind == "truncated":
                msg.data = data[: len(data) // 2]
            elif kind == "zero_size":
                msg.width, msg.height, msg.step, msg.data = 0, 0, 0, b""
            stamp = start + offset
            msg.header.stamp = rospy.Time.from_sec(stamp)
            msg.header.frame_id = "camera_optical"
            if kind == "garbage":
                # header (12 + 4 + 14 bytes), height, width, then the
                # encoding's length (4) and 2 of its 4 bytes.
                pub.publish(ImageBytes(serialized(msg)[: 12 + 4 + 14 + 8 + 4 + 2]))
            elif raw_bytes:
                pub.publish(ImageBytes(serialized(msg)))
            else:
                pub.publish(msg)
            sys.stdout.write(json.dumps({"kind": kind, "stamp": stamp, "wall": time.time()}) + "\n")
            sys.stdout.flush()
            time.sleep(max(0.0, period - (time.time() - start)))
    time.sleep(0.2)
    rospy.signal_shutdown("done")


if __name__ == "__main__":
    main()
