# A forecast of the depth of a future camera frame, published by defnet.
#
# header.stamp is the TARGET time (source_stamp + horizon_sec), so a consumer can pair the forecast
# with the camera frame it predicts; header.frame_id is the camera's optical frame
# (x right, y down, z forward).

uint8 SCALE_RELATIVE=0
uint8 SCALE_METRIC_ODOMETRY=1
uint8 SCALE_METRIC_CAMERA_HEIGHT=2

std_msgs/Header header
# Stamp of the newest observed frame t the forecast was made from.
builtin_interfaces/Time source_stamp
# Horizon k in frames, and the same in seconds (k * measured frame period).
uint32 horizon_frames
float64 horizon_sec
# Forecast depth: 32FC1, metres along the optical axis, NaN where unknown (REP 118).
sensor_msgs/Image depth
# Depth range of the model output, metres.
float32 min_depth
float32 max_depth
# How the depth is scaled: one of the SCALE_* constants. SCALE_RELATIVE depth is correct up to
# an unknown global factor; the metric modes are in metres.
uint8 scale_mode
# Identifies the weights that produced the forecast (preset, horizon, checksum).
string model_id
