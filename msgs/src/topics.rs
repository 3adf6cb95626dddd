//! Topic names and frame ids: defined once, used by the generator, the node, replay and tests.

/// Camera image (`sensor_msgs/Image`, rgb8/bgr8/mono8).
pub const IMAGE: &str = "/camera/image_raw";
/// Camera calibration (`sensor_msgs/CameraInfo`).
pub const CAMERA_INFO: &str = "/camera/camera_info";
/// Optical flow from frame t-1 to frame t (`sensor_msgs/Image` 32FC2, pixels, on frame t-1's
/// grid, stamped like frame t).
pub const FLOW: &str = "/camera/flow";
/// Pixels of frame t-1 that are not visible in frame t (`sensor_msgs/Image` mono8, 255 =
/// occluded or outside the image), stamped like `FLOW`.
pub const FLOW_OCCLUSION: &str = "/camera/flow_occlusion";
/// Ground-truth depth (`sensor_msgs/Image` 32FC1, metres): for evaluation only, never read by
/// training.
pub const DEPTH_GT: &str = "/camera/depth_gt";
/// Transforms (`tf2_msgs/TFMessage`): the camera's pose in the world.
pub const TF: &str = "/tf";

/// Forecast depth images (`sensor_msgs/Image` 32FC1) are published on `<DEPTH_PREFIX>/k<k>`.
pub const DEPTH_PREFIX: &str = "/defnet/depth";
/// `defnet_msgs/DepthForecast` on `<FORECAST_PREFIX>/k<k>`.
pub const FORECAST_PREFIX: &str = "/defnet/forecast";
/// Forecast point clouds (`sensor_msgs/PointCloud2`, float32 x, y, z in the camera's optical
/// frame) on `<POINTS_PREFIX>/k<k>`, with `points.enabled`.
pub const POINTS_PREFIX: &str = "/defnet/points";
/// `<prefix>/k<k>`: the topic of horizon `k` (frames) under a per-horizon prefix.
pub fn per_horizon(prefix: &str, k: usize) -> String {
    format!("{prefix}/k{k}")
}

/// `<image topic>/camera_info`: the CameraInfo beside an image topic, as image_transport pairs
/// them.
pub fn camera_info_of(image_topic: &str) -> String {
    format!("{image_topic}/camera_info")
}

/// `<DEPTH_PREFIX>/k<k>`: the default depth topic of horizon `k` (frames).
pub fn depth(k: usize) -> String {
    per_horizon(DEPTH_PREFIX, k)
}

/// CameraInfo of [`depth`]`(k)`.
pub fn depth_camera_info(k: usize) -> String {
    camera_info_of(&depth(k))
}

/// `<FORECAST_PREFIX>/k<k>`.
pub fn forecast(k: usize) -> String {
    per_horizon(FORECAST_PREFIX, k)
}

/// `<POINTS_PREFIX>/k<k>`.
pub fn points(k: usize) -> String {
    per_horizon(POINTS_PREFIX, k)
}

/// `diagnostic_msgs/DiagnosticArray`.
pub const DIAGNOSTICS: &str = "/diagnostics";
/// History depth of [`DIAGNOSTICS`] (reliable, keep last), as ROS 2's diagnostic_updater
/// publishes it; whatever `qos.depth` says, reports are few and each one matters.
pub const DIAGNOSTICS_DEPTH: usize = 10;

/// Simulated time (`rosgraph_msgs/Clock`): `defnet play --clock` publishes it, the node
/// follows it with `use_sim_time`.
pub const CLOCK: &str = "/clock";

/// Fixed world frame of generated drives.
pub const WORLD_FRAME: &str = "world";
/// The camera's optical frame (x right, y down, z forward).
pub const CAMERA_FRAME: &str = "camera_optical_frame";
