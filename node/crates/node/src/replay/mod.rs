//! `defnet replay`: a bag through the node's pipeline without DDS, deterministic, into an
//! output bag; and `--compare` against a golden output bag, as a regression test for CI.

pub mod compare;

use crate::pipeline::diagnostics::{Percentiles, Reason};
use crate::pipeline::outputs::ForecastOutput;
use crate::pipeline::params::NodeParams;
use crate::pipeline::{Input, Pipeline};
use anyhow::{bail, Context, Result};
use defnet_bag::{
    BagMessage, BagReader, BagWriter, MessageFilter, QosProfile, ReaderLimits, TopicId,
};
use defnet_model::eval::{to_gt_size, Mean, Metrics};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::diagnostic_msgs::DiagnosticArray;
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image, PointCloud2};
use defnet_msgs::topics;
use defnet_msgs::RosMessage;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tch::Tensor;

/// How to replay.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Output bag (`.mcap` file or a folder).
    pub out: PathBuf,
    /// Feed at this multiple of the recorded rate; `None`: as fast as possible.
    pub rate: Option<f64>,
    /// Write only the node's outputs (forecasts, diagnostics), not the input topics.
    pub outputs_only: bool,
}

/// What a replay did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReplaySummary {
    pub messages_in: u64,
    pub frames: u64,
    /// Forecasts per horizon.
    pub forecasts: BTreeMap<usize, u64>,
    /// From the arrival of the message that completed a frame to its forecasts, seconds.
    pub latency: Percentiles,
    /// Nonzero diagnostics counters.
    pub counters: BTreeMap<String, u64>,
    /// Per horizon: mean metrics against the bag's ground truth at the target frame, and the
    /// number of forecasts evaluated (only when the bag has `/camera/depth_gt`).
    pub accuracy: BTreeMap<usize, (Metrics, usize)>,
    pub wall_s: f64,
    pub out: PathBuf,
}

impl ReplaySummary {
    /// A few lines for a person.
    pub fn text(&self) -> String {
        let mut s = format!(
            "replayed {} messages: {} frames, forecasts {}, in {:.1} s\n",
            self.messages_in,
            self.frames,
            self.forecasts
                .iter()
                .map(|(k, n)| format!("k{k}: {n}"))
                .collect::<Vec<_>>()
                .join(", "),
            self.wall_s
        );
        let l = &self.latency;
        s += &format!(
            "latency per frame (all horizons): p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms\n",
            l.p50 * 1e3,
            l.p90 * 1e3,
            l.p99 * 1e3,
            l.max * 1e3
        );
        for (k, (m, n)) in &self.accuracy {
            s += &format!(
                "k{k} vs ground truth ({n} forecasts, metric scale): AbsRel {:.3}  RMSE {:.2} m  delta<1.25 {:.3}\n",
                m.abs_rel, m.rmse, m.a1
            );
        }
        if self.accuracy.is_empty() {
            s += "no ground truth in the bag: accuracy not computed\n";
        }
        if self.counters.is_empty() {
            s += "dropped or repaired inputs: none\n";
        } else {
            s += &format!(
                "dropped or repaired inputs: {}\n",
                self.counters
                    .iter()
                    .map(|(k, n)| format!("{k} {n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        s += &format!("output bag: {}\n", self.out.display());
        s
    }
}

/// Output topics in a bag.
struct OutputTopics {
    depth: BTreeMap<usize, TopicId>,
    /// With `points.enabled`.
    points: BTreeMap<usize, TopicId>,
    camera_info: BTreeMap<usize, TopicId>,
    forecast: BTreeMap<usize, TopicId>,
    diagnostics: TopicId,
}

fn add_outputs(w: &mut BagWriter, p: &NodeParams) -> Result<OutputTopics> {
    let qos = || p.qos.output.bag_profile(p.qos.depth);
    let mut depth = BTreeMap::new();
    let mut camera_info = BTreeMap::new();
    let mut forecast = BTreeMap::new();
    let mut points = BTreeMap::new();
    for &k in &p.horizons {
        camera_info.insert(
            k,
            w.add_topic(&p.topics.depth_camera_info(k), CameraInfo::TYPE, qos())?,
        );
        depth.insert(k, w.add_topic(&p.topics.depth(k), Image::TYPE, qos())?);
        if p.points.enabled {
            points.insert(
                k,
                w.add_topic(&p.topics.points(k), PointCloud2::TYPE, qos())?,
            );
        }
        forecast.insert(
            k,
            w.add_topic(&p.topics.forecast(k), DepthForecast::TYPE, qos())?,
        );
    }
    let diagnostics = w.add_topic(
        &p.topics.diagnostics,
        DiagnosticArray::TYPE,
        QosProfile::reliable(topics::DIAGNOSTICS_DEPTH as u32),
    )?;
    Ok(OutputTopics {
        depth,
        points,
        camera_info,
        forecast,
        diagnostics,
    })
}

/// Forecasts waiting for the ground truth of their target frame.
#[derive(Default)]
struct Accuracy {
    pending: Vec<(usize, i64, i64, Tensor)>,
    sums: BTreeMap<usize, Mean>,
}

impl Accuracy {
    fn forecast(&mut self, f: &ForecastOutput) {
        self.pending.push((
            f.k,
            f.target_stamp_ns(),
            f.dt_ns,
            f.depth.view([1, 1, f.height as i64, f.width as i64]),
        ));
        // Bags without ground truth must not make this grow without bound.
        if self.pending.len() > 64 {
            let _ = self.pending.remove(0);
        }
    }

    fn ground_truth(&mut self, gt: &Image) {
        let Ok(values) = gt.to_f32(Encoding::F32C1) else {
            return;
        };
        let stamp = gt.header.stamp.as_nanos();
        let mut keep = Vec::new();
        for (k, target, dt, depth) in self.pending.drain(..) {
            if (target - stamp).abs() <= dt / 2 {
                let pred = to_gt_size(&depth, (gt.width, gt.height));
                if let Some(m) = Metrics::of(&values, &pred) {
                    self.sums.entry(k).or_default().add(m);
                }
            } else if target > stamp {
                keep.push((k, target, dt, depth));
            }
        }
        self.pending = keep;
    }

    fn means(&self) -> BTreeMap<usize, (Metrics, usize)> {
        self.sums
            .iter()
            .map(|(k, m)| (*k, (m.get(), m.count())))
            .collect()
    }
}

/// The camera_info and the (image, flow) pairs of a bag, in stamp order, decoded: for
/// feeding a bag over DDS (`defnet bench node`) or frame by frame (tests).
pub fn load_frames(bag: &Path) -> Result<(CameraInfo, Vec<(Image, Image)>)> {
    let r = BagReader::open(bag)?;
    let mut info = None;
    let mut images = BTreeMap::new();
    let mut flows = BTreeMap::new();
    for m in r.messages(MessageFilter::all().topics([
        defnet_msgs::topics::IMAGE,
        defnet_msgs::topics::FLOW,
        defnet_msgs::topics::CAMERA_INFO,
    ])) {
        let m = m?;
        match m.channel.topic.as_str() {
            defnet_msgs::topics::CAMERA_INFO => info = Some(m.decode::<CameraInfo>()?),
            defnet_msgs::topics::IMAGE => {
                let i: Image = m.decode()?;
                images.insert(i.header.stamp.as_nanos(), i);
            }
            _ => {
                let i: Image = m.decode()?;
                flows.insert(i.header.stamp.as_nanos(), i);
            }
        }
    }
    let frames: Vec<(Image, Image)> = images
        .into_iter()
        .filter_map(|(s, i)| flows.remove(&s).map(|f| (i, f)))
        .collect();
    let info = info.context("the bag has no camera_info")?;
    if frames.len() < 2 {
        bail!("the bag has fewer than 2 image+flow frames");
    }
    Ok((info, frames))
}

/// Decodes a bag message into a pipeline input, if it is on one of the input topics.
fn input_of(p: &NodeParams, msg: &BagMessage) -> Option<Result<Input, String>> {
    let t = msg.channel.topic.as_str();
    let r = if t == p.topics.image {
        msg.decode::<Image>().map(Input::Image)
    } else if t == p.topics.flow && p.flow.builtin().is_none() {
        msg.decode::<Image>().map(Input::Flow)
    } else if t == p.topics.camera_info {
        msg.decode::<CameraInfo>()
            .map(|m| Input::CameraInfo(Box::new(m)))
    } else {
        return None;
    };
    Some(r.map_err(|e| e.to_string()))
}

/// Replays `bag` through the pipeline `params` describe and writes the output bag.
pub fn replay(bag: &Path, params: &NodeParams, opts: &ReplayOptions) -> Result<ReplaySummary> {
    let start = Instant::now();
    let reader = BagReader::open(bag)
        .with_context(|| format!("opening {}", bag.display()))?
        .with_limits(ReaderLimits {
            max_chunk_bytes: params.limits.max_chunk_bytes,
        });
    let mut pipeline = Pipeline::new(params)?;
    let mut writer =
        BagWriter::create(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let outputs = add_outputs(&mut writer, params)?;
    // Built-in flow with flow.publish: the computed flow replaces the bag's own on that topic.
    let flow_out = if params.flow.builtin().is_some() && params.flow.publish {
        let qos = params.qos.output.bag_profile(params.qos.depth);
        Some(writer.add_topic(&params.topics.flow, Image::TYPE, qos)?)
    } else {
        None
    };
    let mut copied: HashMap<String, TopicId> = HashMap::new();
    let mut accuracy = Accuracy::default();
    let mut forecasts: BTreeMap<usize, u64> = BTreeMap::new();
    let mut messages_in = 0u64;
    // At least 1 ns: a period that rounds to 0 must not divide by zero below.
    let period_ns = ((params.diagnostics_period_s * 1e9) as u64).max(1);
    let mut next_report: Option<u64> = None;
    let mut first_log: Option<u64> = None;
    let mut last_log = 0u64;
    for msg in reader.messages(MessageFilter::all()) {
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                // A damaged bag: everything before the damage was replayed.
                tracing::error!("{e}; replay stops here");
                break;
            }
        };
        messages_in += 1;
        let log = msg.log_time;
        last_log = log;
        let t0 = *first_log.get_or_insert(log);
        if let Some(rate) = opts.rate {
            // Out-of-order bags: a message logged before the first is due at once.
            let due = Duration::try_from_secs_f64(log.saturating_sub(t0) as f64 * 1e-9 / rate)
                .unwrap_or(Duration::MAX);
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let replaced = flow_out.is_some() && msg.channel.topic == params.topics.flow;
        if !opts.outputs_only && !replaced {
            let id = match copied.get(&msg.channel.topic) {
                Some(id) => *id,
                None => {
                    let id = writer.add_topic_like(&msg.channel)?;
                    copied.insert(msg.channel.topic.clone(), id);
                    id
                }
            };
            writer.write_cdr(id, log, msg.publish_time, &msg.data)?;
        }
        if msg.channel.topic == topics::DEPTH_GT {
            if let Ok(gt) = msg.decode::<Image>() {
                accuracy.ground_truth(&gt);
            }
        }
        let out = match input_of(params, &msg) {
            None => Vec::new(),
            Some(Err(e)) => {
                pipeline.malformed(&msg.channel.topic, e);
                Vec::new()
            }
            Some(Ok(input)) => pipeline.handle(input, Instant::now()),
        };
        if let (Some(id), Some(flow)) = (flow_out, pipeline.take_estimated_flow()) {
            writer.write(id, log, &flow)?;
        }
        for f in &out {
            // Copied out of the tensor once, for the image and the cloud.
            let depth = f.depth_values();
            let img = f.image_msg_of(&depth);
            writer.write(outputs.camera_info[&f.k], log, &f.camera_info_msg())?;
            writer.write(outputs.depth[&f.k], log, &img)?;
            if let Some(&id) = outputs.points.get(&f.k) {
                writer.write(id, log, &f.points_msg(&depth, &params.points.options())?)?;
            }
            writer.write(outputs.forecast[&f.k], log, &f.forecast_msg_with(img))?;
            accuracy.forecast(f);
            *forecasts.entry(f.k).or_default() += 1;
        }
        let due = *next_report.get_or_insert(log.saturating_add(period_ns));
        if log >= due {
            let report = pipeline.diag.report(
                Time::from_nanos(i64::try_from(log).unwrap_or(i64::MAX)),
                params.diagnostics_period_s,
                &params.node_name,
            );
            writer.write(outputs.diagnostics, log, &report)?;
            next_report =
                Some(due.saturating_add(period_ns.saturating_mul((log - due) / period_ns + 1)));
        }
    }
    let report = pipeline.diag.report(
        Time::from_nanos(i64::try_from(last_log).unwrap_or(i64::MAX)),
        params.diagnostics_period_s,
        &params.node_name,
    );
    writer.write(outputs.diagnostics, last_log, &report)?;
    writer.finish()?;
    let counters = Reason::ALL
        .iter()
        .filter(|r| pipeline.diag.get(**r) > 0)
        .map(|r| (r.key().to_string(), pipeline.diag.get(*r)))
        .collect();
    Ok(ReplaySummary {
        messages_in,
        frames: pipeline.diag.frames_in,
        forecasts,
        latency: pipeline.diag.latency_total(),
        counters,
        accuracy: accuracy.means(),
        wall_s: start.elapsed().as_secs_f64(),
        out: opts.out.clone(),
    })
}

/// A replay and, against a golden bag, the comparison of its forecasts.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CheckedReplay {
    pub summary: ReplaySummary,
    pub comparison: Option<compare::Comparison>,
}

impl CheckedReplay {
    /// False when the forecasts differ from the golden bag's beyond the tolerance.
    pub fn ok(&self) -> bool {
        self.comparison.as_ref().is_none_or(|c| c.ok())
    }
}

/// [`compare::compare`] of the depth and forecast topics (as `params` names them) of a
/// replay's output bag `out` against `expected`.
pub fn compare_outputs(
    params: &NodeParams,
    out: &Path,
    expected: &Path,
    tol: compare::Tolerance,
) -> Result<compare::Comparison> {
    let prefixes = [
        params.topics.depth_prefix.as_str(),
        params.topics.forecast_prefix.as_str(),
    ];
    compare::compare(out, expected, &prefixes, tol)
}
