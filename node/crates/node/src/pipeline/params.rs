//! The node's parameters: one struct, every field with a default and a doc line, read from a
//! ROS 2 params file (`<node name or /**>: ros__parameters: {...}`). Unknown keys and invalid
//! values are rejected with a message naming them.

use anyhow::{bail, Context, Result};
use defnet_flow::{DisOptions, FlowSource, Preset};
use defnet_model::forecaster::Precision;
use defnet_model::weights::WeightSet;
use defnet_msgs::topics;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Where the model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceParam {
    /// CUDA when available, else the CPU.
    Auto,
    Cpu,
    Cuda,
}

/// Size of the published depth images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputResolution {
    /// The model's input size (cheapest).
    Model,
    /// The camera's size from camera_info (bilinear upsampling of the forecast).
    Camera,
}

/// How forecast depth is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleParam {
    /// As the weights were trained: metric for odometry-trained weights (all shipped ones).
    Auto,
    /// Raw model output, labelled relative (correct up to a global factor).
    Relative,
    /// Raw model output, labelled metric (weights trained with odometry poses).
    Odometry,
    /// Rescaled per forecast so the fitted ground plane lies `camera_height_m` below the camera.
    CameraHeight,
}

/// QoS of a group of topics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QosParam {
    /// Best effort, volatile, keep last `depth` (ROS 2 sensor-data profile).
    SensorData,
    /// Reliable, volatile, keep last `depth`.
    Reliable,
}

impl QosParam {
    /// The QoS profile a bag records for topics of this kind (`offered_qos_profiles`): the
    /// one the node offers or subscribes with, `depth` included.
    pub fn bag_profile(self, depth: usize) -> defnet_bag::QosProfile {
        let depth = u32::try_from(depth).unwrap_or(u32::MAX);
        match self {
            QosParam::SensorData => defnet_bag::QosProfile::best_effort(depth),
            QosParam::Reliable => defnet_bag::QosProfile::reliable(depth),
        }
    }
}

/// DDS discovery range (as `ROS_AUTOMATIC_DISCOVERY_RANGE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DiscoveryRange {
    /// Only this host: DDS binds and advertises loopback only.
    Localhost,
    /// Every interface of this host.
    Subnet,
}

/// Topic names (remappings). Relative names resolve in the node's namespace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TopicParams {
    /// Camera image (`sensor_msgs/Image` rgb8/bgr8/mono8).
    pub image: String,
    /// Optical flow t-1 -> t (`sensor_msgs/Image` 32FC2), stamped like image t.
    pub flow: String,
    /// Camera calibration (`sensor_msgs/CameraInfo`).
    pub camera_info: String,
    /// Forecast depth images are published on `<depth_prefix>/k<k>` (32FC1).
    pub depth_prefix: String,
    /// `defnet_msgs/DepthForecast` on `<forecast_prefix>/k<k>`.
    pub forecast_prefix: String,
    /// Forecast point clouds are published on `<points_prefix>/k<k>` (`points.enabled`).
    pub points_prefix: String,
    /// `diagnostic_msgs/DiagnosticArray`.
    pub diagnostics: String,
}

impl Default for TopicParams {
    fn default() -> Self {
        TopicParams {
            image: topics::IMAGE.into(),
            flow: topics::FLOW.into(),
            camera_info: topics::CAMERA_INFO.into(),
            depth_prefix: topics::DEPTH_PREFIX.into(),
            forecast_prefix: topics::FORECAST_PREFIX.into(),
            points_prefix: topics::POINTS_PREFIX.into(),
            diagnostics: topics::DIAGNOSTICS.into(),
        }
    }
}

impl TopicParams {
    /// Depth image topic of horizon `k`.
    pub fn depth(&self, k: usize) -> String {
        topics::per_horizon(&self.depth_prefix, k)
    }
    /// CameraInfo of the depth images of horizon `k`: `<depth topic>/camera_info`, as
    /// image_transport pairs them.
    pub fn depth_camera_info(&self, k: usize) -> String {
        topics::camera_info_of(&self.depth(k))
    }
    /// Point cloud topic of horizon `k`.
    pub fn points(&self, k: usize) -> String {
        topics::per_horizon(&self.points_prefix, k)
    }
    /// DepthForecast topic of horizon `k`.
    pub fn forecast(&self, k: usize) -> String {
        topics::per_horizon(&self.forecast_prefix, k)
    }
}

/// DDS quality of service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QosParams {
    /// Subscriptions to image, flow and camera_info.
    pub input: QosParam,
    /// Forecast publishers. `reliable` (the default) serves RELIABLE subscribers (RViz2's
    /// and `ros2 topic echo`'s default) and BEST_EFFORT ones alike, holding at most `depth`
    /// samples per writer; `sensor_data` is not matched by RELIABLE subscribers.
    pub output: QosParam,
    /// History depth of every reader and writer.
    pub depth: usize,
}

impl Default for QosParams {
    fn default() -> Self {
        QosParams {
            input: QosParam::SensorData,
            output: QosParam::Reliable,
            depth: 5,
        }
    }
}

/// DDS discovery.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiscoveryParams {
    /// Overridden by the environment's `ROS_AUTOMATIC_DISCOVERY_RANGE`/`ROS_LOCALHOST_ONLY`
    /// only towards localhost, never wider.
    pub range: DiscoveryRange,
    /// `ROS_DOMAIN_ID`, unless the environment sets one.
    pub domain_id: u16,
}

impl Default for DiscoveryParams {
    fn default() -> Self {
        DiscoveryParams {
            range: DiscoveryRange::Localhost,
            domain_id: 0,
        }
    }
}

/// DDS Security (SROS2). `ROS_SECURITY_ENABLE`, `ROS_SECURITY_KEYSTORE`,
/// `ROS_SECURITY_ENCLAVE_OVERRIDE` and `ROS_SECURITY_STRATEGY` override these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityParams {
    /// Authenticate, access-control and encrypt every DDS exchange with the enclave below.
    pub enabled: bool,
    /// An SROS2 keystore (`defnet security create-keystore`, or `ros2 security
    /// create_keystore`), relative to the params file's folder.
    pub keystore: Option<PathBuf>,
    /// The enclave of this node in the keystore.
    pub enclave: String,
}

impl Default for SecurityParams {
    fn default() -> Self {
        SecurityParams {
            enabled: false,
            keystore: None,
            enclave: "/defnet".into(),
        }
    }
}

/// Zero-copy outputs over iceoryx2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IpcParams {
    /// Publish `defnet/depth/k<k>` services.
    pub enabled: bool,
    /// Samples a slow subscriber may hold back before the oldest is overwritten.
    pub buffer: usize,
    /// Subscribers the services accept.
    pub max_subscribers: usize,
}

impl Default for IpcParams {
    fn default() -> Self {
        // What consumers open the services with unless told otherwise: iceoryx2 refuses a
        // service whose settings differ.
        let c = defnet_msgs::ipc::ServiceConfig::default();
        IpcParams {
            enabled: true,
            buffer: c.buffer,
            max_subscribers: c.max_subscribers,
        }
    }
}

impl IpcParams {
    /// The service settings that the node and its subscribers must open the services with.
    pub fn service_config(&self) -> defnet_msgs::ipc::ServiceConfig {
        defnet_msgs::ipc::ServiceConfig {
            buffer: self.buffer,
            max_subscribers: self.max_subscribers,
        }
    }
}

/// What the node does when the model thread fails (a panic, e.g. a libtorch error).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelFailurePolicy {
    /// Report it (log, diagnostics ERROR), reload the weights and go on; the window restarts.
    Restart,
    /// Report it and stop the node with a non-zero exit status.
    Exit,
}

/// Resource limits against oversized or hostile input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitParams {
    /// Widest image or flow accepted, pixels; wider ones are dropped (`too_large`).
    pub max_image_width: u32,
    /// Tallest image or flow accepted, pixels.
    pub max_image_height: u32,
    /// Largest image or flow payload (`data`) accepted, bytes.
    pub max_image_bytes: u64,
    /// Largest decompressed MCAP chunk read from a bag (replay), bytes; a chunk declaring
    /// or holding more is an error naming the file and offset.
    pub max_chunk_bytes: u64,
}

impl Default for LimitParams {
    fn default() -> Self {
        LimitParams {
            max_image_width: 8192,
            max_image_height: 8192,
            max_image_bytes: 256 << 20,
            max_chunk_bytes: defnet_bag::DEFAULT_MAX_CHUNK_BYTES,
        }
    }
}

/// Where optical flow comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowParams {
    /// `topic`: subscribe to `topics.flow`; `builtin`: compute it from consecutive images
    /// (OpenCV DIS) and subscribe to no flow topic.
    pub source: FlowSource,
    /// With `builtin`: also publish the computed flow on `topics.flow` (32FC2, at the image's
    /// size), for other consumers and for recording.
    pub publish: bool,
    /// With `builtin`: DIS preset, ultrafast, fast or medium.
    pub preset: Preset,
    /// With `builtin`: images wider than this are shrunk to it (area averaging) before DIS,
    /// pixels; 0 runs DIS at the image's size.
    pub working_width: u32,
}

/// The built-in flow's defaults are [`DisOptions::NODE`].
impl Default for FlowParams {
    fn default() -> Self {
        FlowParams {
            source: FlowSource::Topic,
            publish: false,
            preset: DisOptions::NODE.preset,
            working_width: DisOptions::NODE.working_width,
        }
    }
}

impl FlowParams {
    /// The DIS settings, when the flow is built in.
    pub fn builtin(&self) -> Option<DisOptions> {
        (self.source == FlowSource::Builtin).then_some(DisOptions {
            preset: self.preset,
            working_width: self.working_width,
        })
    }
}

/// The shipped params files (`launch-configs/`), compiled in: what `--params` defaults to, so
/// that an installed `defnet` needs no checkout.
pub mod shipped {
    /// A live camera, flow computed by the node.
    pub const LIVE: &str = include_str!("../../../../../launch-configs/live.yaml");
    /// Bags that carry their own flow.
    pub const REPLAY: &str = include_str!("../../../../../launch-configs/replay.yaml");
}

/// The value of `weights` that names the built-in networks.
pub const BUILTIN_WEIGHTS: &str = "builtin";

/// The weight set a `weights` value names: [`BUILTIN_WEIGHTS`] or a folder.
pub fn weight_set_named(name: &std::path::Path) -> WeightSet {
    if name.as_os_str() == BUILTIN_WEIGHTS {
        WeightSet::Builtin
    } else {
        WeightSet::Folder(name.to_path_buf())
    }
}

/// Point clouds of the forecasts (`sensor_msgs/PointCloud2` per horizon), as costmap layers
/// and planners consume them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointsParams {
    /// Publish them (and record and replay them). Off by default: a camera-size cloud is
    /// about 3 times the bytes of its depth image.
    pub enabled: bool,
    /// Every `stride`-th pixel in each direction becomes a point (1: all), >= 1.
    pub stride: usize,
    /// Pixels deeper than this are left out, metres (+inf, the sky, always), > 0.
    pub max_depth: f32,
}

impl Default for PointsParams {
    fn default() -> Self {
        PointsParams {
            enabled: false,
            stride: 1,
            max_depth: 80.0,
        }
    }
}

impl PointsParams {
    /// The conversion's options.
    pub fn options(&self) -> defnet_msgs::points::PointsOptions {
        defnet_msgs::points::PointsOptions {
            stride: self.stride,
            max_depth: self.max_depth,
        }
    }
}

/// `--record`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordParams {
    /// Serialised messages waiting for the disk at most, bytes; beyond it new messages are
    /// not recorded and are counted (`record_dropped`). The model never waits for the disk.
    pub max_queue_bytes: u64,
}

impl Default for RecordParams {
    fn default() -> Self {
        RecordParams {
            max_queue_bytes: 256 << 20,
        }
    }
}

/// Every parameter of the node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeParams {
    /// ROS node name: the params file's node key (`defnet` under `/**`).
    #[serde(skip)]
    pub node_name: String,
    /// ROS namespace, absolute: from the node key (`/ns/name`), else `/`.
    #[serde(skip)]
    pub namespace: String,
    /// The networks: `builtin` (the shipped ones, compiled into the binary) or a folder with
    /// `oracle.safetensors` and `defnet_k<k>.safetensors` (+ their `.json`), relative to the
    /// params file's folder (`./builtin` for a folder of that name).
    pub weights: PathBuf,
    /// Follow `/clock` (`rosgraph_msgs/Clock`, e.g. `ros2 bag play --clock`) instead of the
    /// wall clock: diagnostics are stamped, and their period and rates measured, in that
    /// time. Latencies stay wall-clock (they measure compute), as do a recording's log times.
    pub use_sim_time: bool,
    /// auto, cpu or cuda.
    pub device: DeviceParam,
    /// f32, bf16, or f16 (CUDA only).
    pub precision: Precision,
    /// libtorch's CPU threads for the model (intra-op); 0 keeps libtorch's default (one per
    /// core). 1 by default: on 2 cores, two model threads competing with DDS doubled the
    /// live node's latency (README, The node: Benchmark).
    pub cpu_threads: usize,
    /// Test-time mirror averaging: the networks also run on every frame mirrored and the
    /// published depth is the mean of both passes' logits. Twice the model's compute, so off
    /// by default (on 2 CPU cores it cannot keep 10 Hz); it helps weights trained with
    /// `--mirror` most (models/EXPERIMENTS.md: "Mirror averaging").
    pub mirror_tta: bool,
    /// Forecast horizons, frames; each needs its weights.
    pub horizons: Vec<usize>,
    /// Past frames per window; 0 takes the weights' value.
    pub window: usize,
    /// Frames between window entries; 0 takes the weights' value.
    pub stride: usize,
    /// model or camera.
    pub output_resolution: OutputResolution,
    /// auto, relative, odometry or camera_height.
    pub scale_mode: ScaleParam,
    /// Camera height above the ground, metres (scale_mode camera_height).
    pub camera_height_m: f64,
    /// Image and flow pair when their stamps differ by at most this, milliseconds.
    pub sync_tolerance_ms: f64,
    /// Frames waiting for the model at most; beyond it the oldest are dropped (and counted).
    pub max_queue: usize,
    /// Unpaired images or flows kept while waiting for their partner.
    pub max_pending: usize,
    /// A stamp gap longer than the window's span (in frames) times this resets the window.
    pub gap_reset_factor: f64,
    /// Period of `/diagnostics`, seconds, in [0.001, 3600].
    pub diagnostics_period_s: f64,
    /// restart or exit (non-zero) when the model thread fails; either way it is logged and
    /// `/diagnostics` reports ERROR at once.
    pub on_model_failure: ModelFailurePolicy,
    pub flow: FlowParams,
    pub points: PointsParams,
    pub topics: TopicParams,
    pub qos: QosParams,
    pub discovery: DiscoveryParams,
    pub security: SecurityParams,
    pub ipc: IpcParams,
    pub limits: LimitParams,
    pub record: RecordParams,
}

impl Default for NodeParams {
    fn default() -> Self {
        NodeParams {
            node_name: "defnet".into(),
            namespace: "/".into(),
            weights: PathBuf::from(BUILTIN_WEIGHTS),
            use_sim_time: false,
            device: DeviceParam::Auto,
            precision: Precision::F32,
            cpu_threads: 1,
            mirror_tta: false,
            horizons: vec![5, 10],
            window: 0,
            stride: 0,
            output_resolution: OutputResolution::Model,
            scale_mode: ScaleParam::Auto,
            camera_height_m: defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
            sync_tolerance_ms: 5.0,
            max_queue: 8,
            max_pending: 16,
            gap_reset_factor: 1.0,
            diagnostics_period_s: 1.0,
            on_model_failure: ModelFailurePolicy::Restart,
            flow: FlowParams::default(),
            points: PointsParams::default(),
            topics: TopicParams::default(),
            qos: QosParams::default(),
            discovery: DiscoveryParams::default(),
            security: SecurityParams::default(),
            ipc: IpcParams::default(),
            limits: LimitParams::default(),
            record: RecordParams::default(),
        }
    }
}

impl NodeParams {
    /// Reads a ROS 2 params file. It must hold one node entry (the node's name, or `/**`)
    /// with a `ros__parameters` map; keys may be nested maps or dotted (`qos.depth`).
    ///
    /// Relative paths in it (`weights`) are taken from the file's folder, as a user who keeps
    /// a params file beside their weights expects, whatever the working directory.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading params file {}", path.display()))?;
        let mut p =
            Self::from_yaml(&text).with_context(|| format!("params file {}", path.display()))?;
        if let Some(k) = p.security.keystore.as_mut().filter(|k| k.is_relative()) {
            *k = std::path::absolute(path.parent().unwrap_or(Path::new("")).join(&*k))
                .with_context(|| format!("resolving security.keystore: {}", k.display()))?;
        }
        if p.weight_set() != WeightSet::Builtin && p.weights.is_relative() {
            // Absolute, so that `--print-params` output loads the same folder from anywhere.
            let joined = path.parent().unwrap_or(Path::new("")).join(&p.weights);
            p.weights = std::path::absolute(&joined)
                .with_context(|| format!("resolving weights: {}", joined.display()))?;
        }
        Ok(p)
    }

    /// Every parameter with its value, as a ROS 2 params file (`node: ros__parameters: ...`).
    pub fn to_params_yaml(&self) -> Result<String> {
        let body = serde_yaml_ng::to_value(self)?;
        let doc = serde_json::json!({ self.node_name.clone(): { "ros__parameters": body } });
        Ok(serde_yaml_ng::to_string(&doc)?)
    }

    /// The networks `weights` names.
    pub fn weight_set(&self) -> WeightSet {
        weight_set_named(&self.weights)
    }

    /// Parses the text of a ROS 2 params file (see [`NodeParams::from_file`]).
    pub fn from_yaml(text: &str) -> Result<Self> {
        let doc: serde_yaml_ng::Value = serde_yaml_ng::from_str(text).context("not YAML")?;
        let map = doc
            .as_mapping()
            .context("expected `<node>: ros__parameters: {...}`")?;
        if map.len() != 1 {
            bail!("expected exactly one node entry, found {}", map.len());
        }
        let (node_key, body) = map.iter().next().context("empty params file")?;
        let node_key = node_key.as_str().context("node key must be a string")?;
        let params = body
            .get("ros__parameters")
            .with_context(|| format!("`{node_key}` has no `ros__parameters`"))?;
        let params = expand_dotted(params.clone())?;
        let mut p: NodeParams = serde_yaml_ng::from_value(params)
            .map_err(|e| anyhow::anyhow!("invalid parameter: {e}"))?;
        if node_key != "/**" {
            // The key names the node, as `--params-file` matches it: `name` or `/ns/name`.
            let (ns, name) = node_key.rsplit_once('/').unwrap_or(("", node_key));
            p.node_name = name.to_string();
            p.namespace = if ns.is_empty() {
                "/".into()
            } else {
                ns.to_string()
            };
        }
        p.validate()?;
        Ok(p)
    }

    /// Checks values that the types alone do not.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(anyhow::anyhow!("invalid parameter {what}"));
        if self.horizons.is_empty() || self.horizons.contains(&0) {
            return bad("horizons: need at least one horizon, each >= 1 frame");
        }
        if self.points.stride == 0 {
            return bad("points.stride: need >= 1");
        }
        if self.points.max_depth.is_nan() || self.points.max_depth <= 0.0 {
            return bad("points.max_depth: need > 0 metres");
        }
        if self.node_name.is_empty()
            || !self
                .node_name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_')
        {
            return bad("node_name: letters, digits and underscores only");
        }
        if !self.namespace.starts_with('/') {
            return bad("namespace: must be absolute (start with /)");
        }
        if !(self.sync_tolerance_ms >= 0.0 && self.sync_tolerance_ms < 1000.0) {
            return bad("sync_tolerance_ms: must be in [0, 1000)");
        }
        if self.max_queue == 0 || self.max_pending == 0 || self.qos.depth == 0 {
            return bad("max_queue, max_pending and qos.depth must be >= 1");
        }
        if self.max_queue > 100_000 || self.max_pending > 100_000 || self.qos.depth > 10_000 {
            return bad("max_queue, max_pending (at most 100000) or qos.depth (10000) too large");
        }
        if !(self.gap_reset_factor > 0.0 && self.gap_reset_factor <= 1000.0) {
            return bad("gap_reset_factor: must be in (0, 1000]");
        }
        if !(self.diagnostics_period_s >= 1e-3 && self.diagnostics_period_s <= 3600.0) {
            return bad("diagnostics_period_s: must be in [0.001, 3600]");
        }
        if self.cpu_threads > 1024 {
            return bad("cpu_threads: at most 1024");
        }
        if self.horizons.iter().any(|&k| k > 1000) || self.window > 1000 || self.stride > 1000 {
            return bad("horizons, window and stride: at most 1000 frames");
        }
        if self.scale_mode == ScaleParam::CameraHeight
            && !(self.camera_height_m > 0.0 && self.camera_height_m.is_finite())
        {
            return bad("camera_height_m: must be finite and > 0 with scale_mode camera_height");
        }
        let l = &self.limits;
        if l.max_image_width == 0 || l.max_image_height == 0 || l.max_image_bytes == 0 {
            return bad(
                "limits.max_image_width, max_image_height and max_image_bytes must be >= 1",
            );
        }
        if l.max_chunk_bytes < 1024 {
            return bad("limits.max_chunk_bytes: at least 1024 bytes");
        }
        if self.flow.publish && self.flow.source != FlowSource::Builtin {
            return bad("flow.publish: only with flow.source builtin");
        }
        if self.record.max_queue_bytes == 0 {
            return bad("record.max_queue_bytes must be >= 1");
        }
        if self.ipc.enabled
            && !((1..=1024).contains(&self.ipc.buffer)
                && (1..=1024).contains(&self.ipc.max_subscribers))
        {
            return bad("ipc.buffer and ipc.max_subscribers must be in [1, 1024]");
        }
        Ok(())
    }
}

/// Turns `{"a.b": 1}` into `{"a": {"b": 1}}` (ROS 2 accepts both spellings).
fn expand_dotted(v: serde_yaml_ng::Value) -> Result<serde_yaml_ng::Value> {
    use serde_yaml_ng::{Mapping, Value};
    let Value::Mapping(m) = v else {
        bail!("ros__parameters must be a map");
    };
    let mut out = Mapping::new();
    for (k, v) in m {
        let key = k
            .as_str()
            .context("parameter names must be strings")?
            .to_string();
        let v = if v.is_mapping() { expand_dotted(v)? } else { v };
        let mut parts = key.split('.').collect::<Vec<_>>();
        let last = parts.pop().unwrap_or_default();
        let mut cur = &mut out;
        for part in parts {
            let entry = cur
                .entry(Value::String(part.into()))
                .or_insert_with(|| Value::Mapping(Mapping::new()));
            cur = entry
                .as_mapping_mut()
                .with_context(|| format!("parameter {key}: `{part}` is not a group"))?;
        }
        cur.insert(Value::String(last.into()), v);
    }
    Ok(Value::Mapping(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_qos_is_the_offered_one_depth_included() {
        for (q, reliability) in [
            (QosParam::SensorData, "best_effort"),
            (QosParam::Reliable, "reliable"),
        ] {
            let b = q.bag_profile(12);
            assert_eq!((b.depth, b.reliability.as_str()), (12, reliability));
        }
    }

    #[test]
    fn relative_weights_are_taken_from_the_params_files_folder() {
        let dir = tempfile::tempdir().unwrap();
        let load = |line: &str| {
            let f = dir.path().join("p.yaml");
            std::fs::write(&f, format!("defnet:\n  ros__parameters:\n    {line}\n")).unwrap();
            NodeParams::from_file(&f).unwrap()
        };
        let file = |weights: &str| load(&format!("weights: {weights}"));
        assert_eq!(
            file("mine").weight_set(),
            WeightSet::Folder(std::path::absolute(dir.path().join("mine")).unwrap())
        );
        assert_eq!(
            file("builtin/").weight_set(),
            WeightSet::Folder(std::path::absolute(dir.path().join("builtin/")).unwrap())
        );
        assert_eq!(
            file("/abs/w").weight_set(),
            WeightSet::Folder("/abs/w".into())
        );
        assert_eq!(file("builtin").weight_set(), WeightSet::Builtin);
        let ks = |v: &str| load(&format!("security: {v}")).security;
        assert_eq!(
            ks("{enabled: true, keystore: keys}").keystore,
            Some(std::path::absolute(dir.path().join("keys")).unwrap())
        );
        assert_eq!(ks("{keystore: /etc/ks}").keystore, Some("/etc/ks".into()));
        assert_eq!(ks("{}"), SecurityParams::default());
        assert!(!SecurityParams::default().enabled);
        assert_eq!(NodeParams::default().weight_set(), WeightSet::Builtin);
        // The shipped files compiled in parse, with the built-in weights.
        for text in [shipped::LIVE, shipped::REPLAY] {
            let p = NodeParams::from_yaml(text).unwrap();
            assert_eq!(p.weight_set(), WeightSet::Builtin);
            assert!(!p.security.enabled);
        }
    }
}
