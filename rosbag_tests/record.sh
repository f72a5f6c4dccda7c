#!/usr/bin/env bash
# Re-records the test bags and their golden files (run by hand; the bags and
# goldens are committed). For each world: plant_node at 10 Hz with ibvs_node
# servoing (adaptive gain, so the drone moves), then Debian's
# `rosbag record --bz2` of the camera and odometry for 2 s, then the golden
# file: `deep_ibvs replay` of the bag with the paper's parameters.
#   rosbag_tests/record.sh [WORLD...]
set -euo pipefail
cd "$(dirname "$0")/.."
WORLDS=("$@")
[ ${#WORLDS[@]} -eq 0 ] && WORLDS=(ideal occlusion background)
make build >/dev/null
for WORLD in "${WORLDS[@]}"; do
  PORT=$(/usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  export ROS_MASTER_URI=http://127.0.0.1:$PORT ROS_HOSTNAME=127.0.0.1 ROS_HOME=/tmp/deep_ibvs_record_$PORT
  rosmaster --core -p "$PORT" >/dev/null 2>&1 &
  MASTER=$!
  sleep 2
  ./bin/plant_node _world:="$WORLD" _frame_rate:=10 >/dev/null 2>&1 &
  PLANT=$!
  ./bin/ibvs_node _gain:=adaptive >/dev/null 2>&1 &
  SERVO=$!
  sleep 2
  rm -f "rosbag_tests/$WORLD.bag"
  rosbag record --bz2 --duration=2 -O "rosbag_tests/$WORLD.bag" /bebop/image_raw /bebop/camera_info /bebop/odom >/dev/null
  kill -INT $SERVO $PLANT; sleep 1; kill $MASTER; wait 2>/dev/null || true
  ./bin/deep_ibvs replay "rosbag_tests/$WORLD.bag" > "rosbag_tests/$WORLD.golden.jsonl"
  echo "$WORLD: $(du -h "rosbag_tests/$WORLD.bag" | cut -f1), $(wc -l < "rosbag_tests/$WORLD.golden.jsonl") frames"
done
