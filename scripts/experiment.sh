#!/usr/bin/env bash
# The main job: roslaunch the paper's experiment (plant_node + ibvs_node on
# a private ROS master), record a bag, then write the paper-style plots
# from it with `deep_ibvs report`.
#   scripts/experiment.sh [WORLD] [SECONDS] [GAIN] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
WORLD=${1:-ideal}
SECONDS_TO_FLY=${2:-60}
GAIN=${3:-constant}
OUT=${4:-out/ros_${WORLD}_${GAIN}}
mkdir -p "$OUT"
BAG="$(pwd)/$OUT/experiment.bag"
rm -f "$BAG"

# A free port for this run's own master, so that it never touches another.
PORT=$(/usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
export ROS_MASTER_URI=http://127.0.0.1:$PORT ROS_HOSTNAME=127.0.0.1
export ROS_PACKAGE_PATH="$(pwd)${ROS_PACKAGE_PATH:+:$ROS_PACKAGE_PATH}"
export ROS_HOME="$(pwd)/$OUT/ros_home"

echo "experiment: world $WORLD, gain $GAIN, $SECONDS_TO_FLY s, master on port $PORT"
roslaunch -p "$PORT" deep_ibvs experiments.launch world:="$WORLD" gain:="$GAIN" bag:="$BAG" > "$OUT/roslaunch.log" 2>&1 &
LAUNCH=$!
trap 'kill -INT $LAUNCH 2>/dev/null || true' EXIT
sleep "$SECONDS_TO_FLY"
kill -INT "$LAUNCH"
wait "$LAUNCH" || true
trap - EXIT
# rosbag record leaves BAG.active if it was killed before closing the file.
if [ ! -f "$BAG" ] && [ -f "$BAG.active" ]; then rosbag reindex "$BAG.active" >/dev/null && mv "$BAG.active" "$BAG"; fi
./bin/deep_ibvs report "$BAG" --out "$OUT" | tee "$OUT/summary.json"
