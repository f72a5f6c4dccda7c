#!/usr/bin/env bash
# Writes docs/rviz.png: rviz with launch/deep_ibvs.rviz (the textured
# target print on its wall, the flown path, TF, the servo's view) while
# sim.launch flies the paper's experiment, under a virtual X server.
#
#   make build                          # bin/ibvs_node, bin/plant_node
#   bash scripts/setup.sh --rviz        # rviz, xvfb, imagemagick (Debian)
#   scripts/rviz_screenshot.sh [OUT.png] [SECONDS]
#
# Its own rosmaster on a free port and its own X display; everything it
# starts is stopped when it exits.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-docs/rviz.png}"
SECONDS_FLOWN="${2:-12}"
for tool in rviz Xvfb import roslaunch; do
  command -v "$tool" >/dev/null || { echo "rviz_screenshot: $tool not found (bash scripts/setup.sh --rviz)" >&2; exit 1; }
done
[ -x bin/plant_node ] && [ -x bin/ibvs_node ] || { echo "rviz_screenshot: run make build first" >&2; exit 1; }

WORK="$(mktemp -d)"
PIDS=()
cleanup() {
  # Last started first: roslaunch (and its nodes), the master, the X server.
  for ((i = ${#PIDS[@]} - 1; i >= 0; i--)); do
    pid=${PIDS[$i]}
    kill -INT "$pid" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
  done
  rm -rf "$WORK"
}
trap cleanup EXIT

# A free display number and a free port, chosen by the tools themselves.
Xvfb -displayfd 3 -screen 0 1200x800x24 -nolisten tcp 3>"$WORK/display" >"$WORK/xvfb.log" 2>&1 &
PIDS+=($!)
for _ in $(seq 50); do [ -s "$WORK/display" ] && break; sleep 0.1; done
export DISPLAY=":$(cat "$WORK/display")"

export ROS_HOME="$WORK" ROS_LOG_DIR="$WORK/log" ROS_HOSTNAME=127.0.0.1
export ROS_PACKAGE_PATH="$PWD${ROS_PACKAGE_PATH:+:$ROS_PACKAGE_PATH}"
rosmaster --core -p 0 >/dev/null 2>&1 &
PIDS+=($!)
for _ in $(seq 100); do
  PORT=$(grep -o 'uri\[http://[^]]*' "$WORK/log/master.log" 2>/dev/null | head -1 | sed 's#.*:\([0-9]*\)/$#\1#') || true
  [ -n "${PORT:-}" ] && break
  sleep 0.1
done
export ROS_MASTER_URI="http://127.0.0.1:$PORT"

roslaunch deep_ibvs sim.launch rviz:=true gain:=adaptive >"$WORK/launch.log" 2>&1 &
PIDS+=($!)
sleep "$SECONDS_FLOWN"
mkdir -p "$(dirname "$OUT")"
import -window root "$OUT"
echo "rviz_screenshot: wrote $OUT ($DISPLAY, master port $PORT, after ${SECONDS_FLOWN} s)"
