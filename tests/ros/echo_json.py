#!/usr/bin/python3
"""Subscribes to topics of any type with rospy (Debian's) and prints one JSON
line per message: topic, receive wall time, and the message's fields.

The message classes are generated from the definitions the publisher sends
in its connection header (genpy.dynamic), so deep_ibvs/ServoState needs no
generated Python package: this is the interop check of the vendored .msg.

    echo_json.py SECONDS TOPIC [TOPIC...]
"""
import json
import math
import os
import sys
import time

import genpy.dynamic
import roslib.message
import rospy

_classes = {}


def to_plain(v):
    if isinstance(v, genpy.rostime.TVal):
        return v.to_sec()
    if hasattr(v, "__slots__"):
        return {k: to_plain(getattr(v, k)) for k in v.__slots__}
    if isinstance(v, (list, tuple)):
        return [to_plain(x) for x in v]
    if isinstance(v, bytes):
        return len(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def callback(raw, topic):
    received = time.time()
    header = raw._connection_header
    mtype = header["type"]
    if mtype not in _classes:
        # Installed Python messages where Debian has them; the rest (the
        # package's own) from the publisher's definition. One dynamic type
        # per process: genpy.dynamic's helpers collide across types.
        cls = roslib.message.get_message_class(mtype)
        if cls is None:
            cls = genpy.dynamic.generate_dynamic(mtype, header["message_definition"])[mtype]
        _classes[mtype] = cls
    msg = _classes[mtype]()
    msg.deserialize(raw._buff)
    line = {"topic": topic, "type": mtype, "received": received, "msg": to_plain(msg)}
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def main():
    seconds = float(sys.argv[1])
    rospy.init_node("echo_json", anonymous=True, disable_signals=True)
    for topic in sys.argv[2:]:
        rospy.Subscriber(topic, rospy.AnyMsg, callback, callback_args=topic, tcp_nodelay=True)
    sys.stdout.write(json.dumps({"ready": True}) + "\n")
    sys.stdout.flush()
    time.sleep(seconds)
    sys.stdout.flush()
    # Leave at once: under /use_sim_time rospy's shutdown can hang on its
    # /clock subscription, and there is nothing left to clean up.
    os._exit(0)


if __name__ == "__main__":
    main()
