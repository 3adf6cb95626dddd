//! `defnet probe`: a consumer as a planner would be: per forecast, the nearest obstacle in a
//! corridor ahead of the vehicle and the time to reach it, over iceoryx2 or DDS.

use crate::pipeline::params::NodeParams;
use crate::ros::clock::wall_ns;
use crate::ros::dds;
use anyhow::{anyhow, Context, Result};
use defnet_model::preprocess::rescale_intrinsics;
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::image::Encoding;
use defnet_msgs::ipc::DepthSubscriber;
use defnet_msgs::planning::{Corridor, DepthView, PlanningError, TimeToCollision};
use defnet_msgs::sensor_msgs::CameraInfo;
use futures::StreamExt;
use std::time::{Duration, Instant};

/// One line of probe output.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ProbeLine {
    pub k: usize,
    pub sequence: u64,
    /// Target stamp of the forecast, nanoseconds.
    pub target_stamp_ns: i64,
    /// Nearest obstacle in the corridor, metres (None: clear, or see `invalid`).
    pub nearest_m: Option<f64>,
    /// Why this forecast could not be searched (bad intrinsics or buffer): neither clear
    /// nor blocked.
    pub invalid: Option<String>,
    /// Seconds to reach it at the current closing speed (None: not closing).
    pub ttc_s: Option<f64>,
    /// Receipt time minus the source frame's stamp, milliseconds (meaningful when the
    /// publisher's clock is this host's).
    pub age_ms: f64,
}

impl std::fmt::Display for ProbeLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(why) = &self.invalid {
            return write!(
                f,
                "k{} #{} target {:.3} s: INVALID forecast ({why}): no obstacle information",
                self.k,
                self.sequence,
                self.target_stamp_ns as f64 * 1e-9
            );
        }
        let near = self
            .nearest_m
            .map(|d| format!("{d:.2} m"))
            .unwrap_or_else(|| "clear".into());
        let ttc = self
            .ttc_s
            .map(|t| format!("{t:.2} s"))
            .unwrap_or_else(|| "-".into());
        write!(
            f,
            "k{} #{} target {:.3} s: nearest obstacle {near}, time to collision {ttc}",
            self.k,
            self.sequence,
            self.target_stamp_ns as f64 * 1e-9
        )
    }
}

/// Where to listen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Source {
    Ipc,
    Dds,
}

/// The distance, or why there is none to give (logged).
fn split(r: Result<Option<f64>, PlanningError>) -> (Option<f64>, Option<String>) {
    match r {
        Ok(near) => (near, None),
        Err(e) => {
            tracing::error!("forecast cannot be searched for obstacles: {e}");
            (None, Some(e.to_string()))
        }
    }
}

/// Prints (via `emit`) up to `count` forecasts of horizon `k`, waiting at most `timeout` in
/// all. Returns how many arrived.
pub fn probe(
    source: Source,
    k: usize,
    params: &NodeParams,
    corridor: &Corridor,
    count: Option<usize>,
    timeout: Option<Duration>,
    emit: &mut dyn FnMut(&ProbeLine),
) -> Result<usize> {
    match source {
        Source::Ipc => probe_ipc(k, params, corridor, count, timeout, emit),
        Source::Dds => {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(probe_dds(k, params, corridor, count, timeout, emit))
        }
    }
}

fn probe_ipc(
    k: usize,
    params: &NodeParams,
    corridor: &Corridor,
    count: Option<usize>,
    timeout: Option<Duration>,
    emit: &mut dyn FnMut(&ProbeLine),
) -> Result<usize> {
    let cfg = params.ipc.service_config();
    let sub = DepthSubscriber::new(k, &cfg).context("iceoryx2")?;
    let start = Instant::now();
    let mut ttc = TimeToCollision::default();
    let mut n = 0;
    while count.is_none_or(|c| n < c) && timeout.is_none_or(|t| start.elapsed() < t) {
        let mut lines = Vec::new();
        // Every waiting sample is read in place, without copying the depth map.
        sub.drain(|h, depth| {
            let (near, invalid) = split(
                DepthView::new(
                    depth,
                    h.width as usize,
                    h.height as usize,
                    [h.fx, h.fy, h.cx, h.cy],
                )
                .and_then(|v| v.nearest_obstacle(corridor)),
            );
            lines.push(ProbeLine {
                k: h.k as usize,
                sequence: h.sequence,
                target_stamp_ns: h.target_stamp_ns,
                nearest_m: near,
                invalid,
                ttc_s: ttc.update(h.target_stamp_ns, near),
                age_ms: (wall_ns() - h.source_stamp_ns) as f64 * 1e-6,
            });
        })
        .context("iceoryx2")?;
        if lines.is_empty() {
            // Sleep on the event service until the node publishes.
            sub.wait(Duration::from_millis(100)).context("iceoryx2")?;
        }
        for l in &lines {
            emit(l);
            n += 1;
        }
    }
    Ok(n)
}

async fn probe_dds(
    k: usize,
    params: &NodeParams,
    corridor: &Corridor,
    count: Option<usize>,
    timeout: Option<Duration>,
    emit: &mut dyn FnMut(&ProbeLine),
) -> Result<usize> {
    let mut p = params.clone();
    p.node_name = format!("defnet_probe_{}", std::process::id());
    let ctx = dds::context(&p)?;
    let mut node = dds::node(&ctx, &p)?;
    let qos = dds::qos(p.qos.output, p.qos.depth);
    let t = dds::topic::<DepthForecast>(&node, &p.topics.forecast(k), &qos)?;
    let sub: ros2_client::Subscription<DepthForecast> = node
        .create_subscription(&t, Some(qos.clone()))
        .map_err(|e| anyhow!("subscribing: {e:?}"))?;
    // The forecast's own camera_info, which the node publishes beside every forecast: the
    // probe then needs nothing but the node (the input camera_info is volatile and best
    // effort, and a probe that joins late, or whose secure handshake with the camera's
    // participant is slow, may never see one).
    let ti = dds::topic::<CameraInfo>(&node, &p.topics.depth_camera_info(k), &qos)?;
    let info_sub: ros2_client::Subscription<CameraInfo> = node
        .create_subscription(&ti, Some(qos))
        .map_err(|e| anyhow!("subscribing: {e:?}"))?;
    dds::spin(&mut node)?;
    let mut forecasts = std::pin::pin!(sub.async_stream());
    let mut infos = std::pin::pin!(info_sub.async_stream());
    let mut info: Option<CameraInfo> = None;
    let mut ttc = TimeToCollision::default();
    let deadline = timeout.map(|t| tokio::time::Instant::now() + t);
    let mut n = 0;
    while count.is_none_or(|c| n < c) {
        let sleep = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = sleep => break,
            Some(r) = infos.next() => if let Ok((m, _)) = r { info = Some(m) },
            Some(r) = forecasts.next() => {
                let Ok((f, _)) = r else { continue };
                let Some(ci) = &info else {
                    tracing::warn!("forecast before camera_info: cannot place obstacles yet");
                    continue;
                };
                let Ok(depth) = f.depth.to_f32(Encoding::F32C1) else { continue };
                let (fx, fy, cx, cy) = ci.intrinsics();
                let kk = rescale_intrinsics(
                    [fx, fy, cx, cy],
                    (ci.width, ci.height),
                    (f.depth.width, f.depth.height),
                );
                let (near, invalid) = split(
                    DepthView::new(&depth, f.depth.width as usize, f.depth.height as usize, kk)
                        .and_then(|v| v.nearest_obstacle(corridor)),
                );
                let target = f.header.stamp.as_nanos();
                let line = ProbeLine {
                    k: f.horizon_frames as usize,
                    sequence: n as u64 + 1,
                    target_stamp_ns: target,
                    nearest_m: near,
                    invalid,
                    ttc_s: ttc.update(target, near),
                    age_ms: (wall_ns() - f.source_stamp.as_nanos()) as f64 * 1e-6,
                };
                emit(&line);
                n += 1;
            }
        }
    }
    Ok(n)
}
