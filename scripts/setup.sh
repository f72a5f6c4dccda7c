#!/usr/bin/env bash
# Installs what deep_ibvs needs on a fresh Debian (bookworm) machine.
# Idempotent: packages already present are not reinstalled, and apt-get
# update runs only when something is missing.
set -euo pipefail

# Debian packages:
#  - fonts-dejavu-core: the font the plots are labelled with;
#  - python3-numpy: the independent implementation the law is cross-checked
#    against (tests/law_crosscheck.py, run with Debian's /usr/bin/python3);
#  - libopencv-dev (4.6), clang, libclang-dev: the opencv crate and its
#    binding generator;
#  - ros-core (rosmaster, roslaunch, rosbag, rostopic) and the Python
#    message packages: the ROS tests, the launch files and the interop
#    subscriber (Debian's ROS Python lives in /usr/bin/python3);
#  - python3-opencv: the rospy baseline node of `make latency`;
#  - catkin, catkin-tools, catkin-lint, ros-message-generation (genmsg,
#    genpy, gencpp) with the std_msgs/geometry_msgs definitions and C++
#    headers, rosbash (rosrun), python3-visualization-msgs (rostopic echo
#    of the rviz markers), cmake, make, g++: the package in a catkin
#    workspace (tests/ros_catkin.rs);
#  - mate-backgrounds, ukui-wallpapers: the photographs of the independent
#    evaluation (`deep_ibvs eval-scenes`, tests/scenes_eval.rs), never
#    trained on. Training's photographs (plasma-workspace-wallpapers,
#    lomiri-wallpapers) are only needed to write training scenes:
#    `bash scripts/setup.sh --training`.
APT_PACKAGES=(fonts-dejavu-core python3 python3-numpy python3-venv libopencv-dev clang libclang-dev pkg-config
  ros-core python3-rospy python3-roslib python3-rosbag python3-genpy python3-std-msgs python3-sensor-msgs
  python3-geometry-msgs python3-nav-msgs python3-opencv lz4 mate-backgrounds ukui-wallpapers
  catkin catkin-tools catkin-lint ros-message-generation python3-genmsg python3-gencpp ros-std-msgs ros-geometry-msgs
  libstd-msgs-dev libgeometry-msgs-dev rosbash python3-visualization-msgs cmake make g++)
if [ "${1:-}" = "--training" ]; then
  APT_PACKAGES+=(plasma-workspace-wallpapers lomiri-wallpapers)
fi
# rviz and a virtual X server for scripts/rviz_screenshot.sh (docs/rviz.png);
# no test needs them.
if [ "${1:-}" = "--rviz" ]; then
  APT_PACKAGES+=(rviz xvfb xauth imagemagick)
fi

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$pkg")
  fi
done

if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "setup: Debian packages present"
fi

# ONNX Runtime: the shared library inside the onnxruntime==1.31.1 wheel, in
# a virtual environment of the project (.venv, git-ignored); ort loads it at
# run time (src/perception/cnn.rs finds it there, or at $ORT_DYLIB_PATH).
ORT_VERSION=1.31.1
if ! ls .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION >/dev/null 2>&1; then
  echo "setup: installing onnxruntime==$ORT_VERSION into .venv"
  PY=python3
  if ! $PY -m venv .venv 2>/dev/null; then PY=/usr/bin/python3; $PY -m venv .venv; fi
  .venv/bin/pip install -q --disable-pip-version-check "onnxruntime==$ORT_VERSION"
else
  echo "setup: onnxruntime $ORT_VERSION present in .venv"
fi

# The latency benchmark's baseline node (`make latency`,
# scripts/latency/baseline_node.py) runs on Debian's Python, where rospy and
# python3-opencv live, with the same onnxruntime wheel in a second virtual
# environment that sees the system's packages (.venv-baseline, git-ignored).
if ! .venv-baseline/bin/python -c "import onnxruntime, cv2, rospy" >/dev/null 2>&1; then
  echo "setup: making .venv-baseline (Debian's python3 + onnxruntime==$ORT_VERSION)"
  rm -rf .venv-baseline
  /usr/bin/python3 -m venv --system-site-packages .venv-baseline
  .venv-baseline/bin/pip install -q --disable-pip-version-check "onnxruntime==$ORT_VERSION"
else
  echo "setup: .venv-baseline present"
fi

if ! command -v cargo >/dev/null; then
  echo "setup: cargo not found; install a Rust toolchain (rustup) first" >&2
  exit 1
fi
for component in clippy rustfmt; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$component"
  fi
done
