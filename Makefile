# deep_ibvs: the two set-up commands are `make sim` (the main job) and
# `make test` (every test). Both install what they need first.

CARGO ?= cargo

# What a sourced catkin workspace exports is kept from cargo, as
# cmake/cargo_build.cmake does in the workspace: rosrust_msg would generate
# types from every message package under these paths, and pkg-config's
# path would rebuild the opencv bindings. Both builds then see the same
# environment and share what cargo has built.
unexport CMAKE_PREFIX_PATH ROS_PACKAGE_PATH PKG_CONFIG_PATH
OUT ?= out
WORLD ?= ideal

.PHONY: setup build sim sim-offline test lint latency bench clean rviz-screenshot

setup:
	bash scripts/setup.sh

# roslaunch finds node executables by walking the package folder and skips
# dot-folders such as .target, so the nodes are installed into bin/.
build: setup
	$(CARGO) build --release --locked
	install -d bin
	install -m 755 .target/release/ibvs_node .target/release/plant_node .target/release/deep_ibvs bin/

# The main job: roslaunch the paper's experiment (plant_node + ibvs_node on
# a private ROS master) in $(WORLD), record a bag, and write the
# paper-style plots from it with `deep_ibvs report` into out/ros_WORLD_GAIN.
GAIN ?= constant
SECONDS ?= 75
sim: build
	scripts/experiment.sh $(WORLD) $(SECONDS) $(GAIN)

# The same experiment without ROS, in simulated time (seconds of CPU, not of
# flight): lambda = 0.1 and the adaptive gain, plus a 50-start sweep.
sim-offline: build
	./.target/release/deep_ibvs sim --world $(WORLD) --gain constant --out $(OUT)/$(WORLD)_constant
	./.target/release/deep_ibvs sim --world $(WORLD) --gain adaptive --out $(OUT)/$(WORLD)_adaptive
	./.target/release/deep_ibvs sim --sweep 50 --seed 1 --world $(WORLD) --gain adaptive

# docs/rviz.png: rviz (launch/deep_ibvs.rviz) under a virtual X server
# while sim.launch flies; rviz and xvfb are installed only for this.
rviz-screenshot: build
	bash scripts/setup.sh --rviz
	scripts/rviz_screenshot.sh docs/rviz.png

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --all-targets --locked -- -D warnings

test: lint
	$(CARGO) test --all-targets --locked
	$(CARGO) test --doc --locked

# End-to-end latency on a master of its own, no test harness: the same
# frame at 30 and 60 Hz to ibvs_node and to a minimal rospy baseline node,
# image stamp -> cmd_vel at a separate subscriber, per stage, frames
# answered and CPU (scripts/latency/bench.py; FRAMES=300 per rate;
# VIEW=goal plays the view at the paper's goal instead of its start).
FRAMES ?= 300
VIEW ?= start
latency: build
	.venv-baseline/bin/python scripts/latency/bench.py --frames $(FRAMES) --rates 30 60 --view $(VIEW)

bench: setup
	$(CARGO) bench --locked --bench core --bench render --bench track

clean:
	rm -rf .target bin $(OUT)
