# ibvs_node's private parameters (loaded by the launch files into ~).
# Every key is optional: a missing key takes the default shown here, which
# is the paper's setup. A key of the wrong type or value stops the servo
# (it hovers, ~state says BAD_PARAMETER and names the key); it never falls
# back to the defaults. `deep_ibvs teach IMAGE --config config/ibvs.yaml`
# rewrites the desired_corners line from an image of the desired view.

# Perception: cnn (models/corners.onnx when model is empty) or classical.
detector: cnn
model: ""
intra_threads: 1
cuda: false
# The print the CNN aligns and every detection is verified against (PNG or
# JPEG; empty: the shipped models/target_print.png; `deep_ibvs teach IMAGE
# --template-out PNG` writes one from an image of the desired view).
# align_target: align the whole print on the frame after the network (else
# edge refinement only); second_look: when it does not align, run the
# network again on four windows of the frame; zoom_look: and close up (a
# window four times its size) on a small print a look found but could not
# align; refusal_search: when the verification refuses the print aligned
# from the network's corners, search the next frame of the same view for
# another (once per view; needs second_look); track_print: align the print
# from the last flown frame's corners first, and run the network only when
# that fails (most frames of a flight cost no inference); verify_target: a
# frame flies
# only when the print matches where the corners put it (median cell ZNCC >=
# min_target_score).
template: ""
align_target: true
second_look: true
zoom_look: true
refusal_search: true
# The share of a frame the search for a print the first look did not align
# may take (the network counts 1 and an alignment 1: the first look 2, a
# rebuilt start 1, a window of the second look 2, the edges 1, or 0 without
# an alignment; every frame after a searching one runs one step at least);
# the rest goes on on the next frames, which hover with status "still
# searching". The value is at least 1. 2: the first look alone on the
# search's first frame, one step a frame after.
search_frame_steps: 2
track_print: true
verify_target: true
min_target_score: 0.5

# Gain: constant (the paper's lambda = 0.1), adaptive (ViSP's) or predictive.
gain: constant
lambda: 0.1
gain_at_zero: 2.0
gain_at_infinity: 0.5
gain_slope: 30.0
# predictive (issue 12's law, see the README's *Fast servo*): the constant
# predictive_lambda on the features predicted to the time the command acts,
# from the commands in flight through the autopilot's velocity lag
# (velocity_time_constant and yaw_rate_time_constant, each led by its time
# constant with lag_compensation),
# and filtered (each measurement weighted filter_weight against the
# prediction; 1: no filter). predict turns that on for the other gains.
# predict_delay: the capture-to-action delay the image stamps do not show
# (a Bebop 2's WiFi stream: about 0.15); the node adds now minus the stamp
# and its own time.
predictive_lambda: 4.0
# predictive_damping: the 4-DOF inverse is damped least squares (a lateral
# offset with a compensating yaw, which the image barely sees, is not
# amplified out of a pixel of noise); 0: the pseudo-inverse.
predictive_damping: 0.05
predict: false
predict_delay: 0.03333333333333333
velocity_time_constant: 0.2
yaw_rate_time_constant: 0.07
lag_compensation: true
filter_weight: 0.5
# With use_odom: the autopilot's horizontal velocity offset (the drone
# flying slower or faster than commanded) is estimated from the measured
# velocity, weighted velocity_offset_gain per frame, and cancelled in the
# velocity convention (0: off; in the simulator it did not converge faster).
velocity_offset_gain: 0.0

# Interaction matrix at the current, desired or mean features; 4-DOF
# reduction by least squares or the paper's virtual camera (needs use_odom).
interaction: current
reduction: least_squares

# Depth per corner from the target's known size (metres), or fixed.
depth: target_size
target_width: 0.30
target_height: 0.20
fixed_depth: 0.7
# Where the target hangs, for desired_pose (x, y, z of its centre, m, on a
# wall parallel to the world's x-z plane, facing -y).
target_center: [0.0, 0.0, 1.0]

# Desired view: taught corners (pixels, target order u0 v0 .. u3 v3), or,
# when empty, the target seen from desired_pose (x, y, z, yaw in the
# paper's world: 0.8 m in front of the target).
desired_corners: []
desired_pose: [0.0, -0.8, 1.0, 1.5707963267948966]

# Camera: its mount on the body (FLU, metres and radians), and the
# intrinsics used until a valid camera_info arrives. A camera_info is taken
# only with a plausible size (16..8192 px a side) and finite, positive
# intrinsics with the principal point inside the image; its distortion D
# (plumb_bob or rational_polynomial) is applied to the detected corners.
# rectified: true for an image_rect stream: camera_info's P is used, D not.
# image_transport: raw (bebop/image_raw, sensor_msgs/Image) or compressed
# (bebop/image_raw/compressed, sensor_msgs/CompressedImage, JPEG or PNG).
rectified: false
image_transport: raw
camera_xyz: [0.1, 0.0, 0.0]
camera_rpy: [0.0, 0.0, 0.0]
width: 640
height: 480
fx: 462.137
fy: 462.137
cx: 320.0
cy: 240.0

# Output: velocity (m/s, rad/s) or bebop (bebop_autonomy's [-1, 1] fields),
# and the limits every command is saturated to.
convention: velocity
max_linear_speed: 0.5
max_vertical_speed: 0.5
max_yaw_rate: 0.8
bebop_speed_at_full_tilt: 5.7
bebop_max_vertical_speed: 1.0
bebop_max_yaw_rate: 1.7453292519943295
bebop_velocity_feedback: 6.0

# Corners the detector is less sure of than this are left out of the law.
min_corner_confidence: 0.5
# Rebuild a corner the image does not show (under an occluder or a light
# spot) from the other three and the target's shape (target_width /
# target_height, the camera_info intrinsics); cnn detector only.
complete_corners: true
# Leave a corner that jumps on its own between frames out of the law (it is
# taken back after 15 frames in a row, or when it moves with the others).
track_corners: true
convergence_threshold: 0.01
# A frame whose brightness varies less than this (std over a grid, 0..255)
# shows nothing (covered lens, dark room, saturated sensor): target lost.
min_brightness_spread: 1.0

# Safety: hover when no frame has been answered for frame_timeout seconds
# (wall time: none came, or one is stuck in processing; 0.001..10); the
# watchdog checks at watchdog_rate (10..1000 Hz). A frame whose processing
# took longer than frame_timeout is answered with hover, not its command.
frame_timeout: 0.07
watchdog_rate: 50.0
use_odom: false
publish_debug_image: true
