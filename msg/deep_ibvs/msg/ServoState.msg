# One step of the image-based visual servo, computed from one camera image.
# Published on ~state by ibvs_node right after the command it explains.

# Stamp and frame_id of the image this step was computed from (not the time
# of publication), so that latency and replays line up with the camera.
std_msgs/Header header

# What the node did with this image.
uint8 STATUS_OK=0            # servoing: command is the law's twist, saturated
uint8 STATUS_CONVERGED=1     # ||e|| below the convergence threshold: still servoing
uint8 STATUS_TARGET_LOST=2   # no plausible target in the image: hover
uint8 STATUS_BAD_IMAGE=3     # wrong encoding, step or size, truncated data: hover
uint8 STATUS_LAW_ERROR=4     # singular interaction matrix, NaN, bad depth: hover
uint8 STATUS_NO_FRAME=5      # no frame answered within the timeout (none came, or processing stalled): hover
uint8 STATUS_NO_CAMERA_INFO=6 # no valid intrinsics yet: hover
uint8 STATUS_BAD_PARAMETER=7 # a parameter of the wrong type or value (named in status_text): hover
uint8 status
string status_text

# Corners in pixels of the incoming image, in the target's own order
# (printed top-left first, clockwise): u0 v0 u1 v1 u2 v2 u3 v3.
float64[8] current_corners
float64[8] desired_corners
# Detector confidence per corner, 0..1; corners below the node's
# ~min_corner_confidence are left out of the law.
float64[4] confidence

# Error e = s* - s in normalized image coordinates (x0 y0 ... x3 y3).
float64[8] error
float64 error_norm
# Condition number of the interaction matrix used by the law.
float64 condition_number
# Depth of each corner used in L, metres.
float64[4] depths
# Gain used at this step (the adaptive gain varies with ||e||).
float64 lambda

# The law's body twist (FLU, m/s and rad/s; angular.x/y always 0), after
# saturation, and the four fields actually sent on cmd_vel in the node's
# output convention (velocity or bebop).
geometry_msgs/Twist body_twist
geometry_msgs/Twist command

# Wall time of each stage for this image, seconds.
float64 latency_convert      # ROS image -> OpenCV, colour conversion
float64 latency_preprocess   # equalize + resize + normalize
float64 latency_infer        # network
float64 latency_decode       # heatmaps -> corners, sanity checks, refinement
float64 latency_control      # interaction matrix, law, saturation
float64 latency_total        # image callback entry -> cmd_vel published
# Wall-clock age of the image at the start of processing (now - header.stamp),
# seconds; large values mean frames queue up or clocks differ.
float64 image_age
