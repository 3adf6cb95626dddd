//! `defnet play`: a bag's topics published over DDS at their recorded rate, as `ros2 bag play`
//! does, for machines without ROS 2 and for tests over real DDS.
//!
//! Messages go out in log-time order, paced by their log times (divided by `rate`), with
//! their recorded header stamps. Topics whose type this crate does not know are skipped
//! (named once in the log). With `clock`, `/clock` (`rosgraph_msgs/Clock`) carries the bag's
//! time at that rate, as `ros2 bag play --clock` does.

use crate::pipeline::params::NodeParams;
use crate::ros::dds;
use anyhow::{Context as _, Result};
use defnet_bag::{BagMessage, BagReader, MessageFilter};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::rosgraph_msgs::Clock;
use defnet_msgs::sensor_msgs::{CameraInfo, Image, PointCloud2};
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::RosMessage;
use ros2_client::{Node, Publisher, QosProfile};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How to play a bag.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    pub bag: PathBuf,
    /// Speed factor on the recorded rate (2: twice as fast), > 0.
    pub rate: f64,
    /// Publish `/clock` at this many Hz (None: no clock).
    pub clock_hz: Option<f64>,
    /// Start again from the beginning when the bag ends.
    pub repeat: bool,
    /// Wait up to this long for a subscriber on every played topic before the first message.
    pub wait: Duration,
    /// Only these topics (empty: every topic of a known type).
    pub topics: Vec<String>,
}

/// What was published, per topic.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PlaySummary {
    pub published: BTreeMap<String, u64>,
    /// Topics left out because their type is not one this crate can publish.
    pub skipped_topics: Vec<String>,
    /// Messages whose CDR did not decode as their recorded type (not published).
    pub undecodable: u64,
    pub clock_messages: u64,
}

/// A publisher of one of the types a bag of the node's inputs holds.
enum AnyPublisher {
    Image(Publisher<Image>),
    CameraInfo(Publisher<CameraInfo>),
    Tf(Publisher<TFMessage>),
    Points(Publisher<PointCloud2>),
}

impl AnyPublisher {
    fn new(node: &mut Node, topic: &str, ty: &str, qos: &QosProfile) -> Result<Option<Self>> {
        fn make<M: RosMessage + serde::Serialize>(
            node: &mut Node,
            topic: &str,
            qos: &QosProfile,
        ) -> Result<Publisher<M>> {
            let t = dds::topic::<M>(node, topic, qos)?;
            node.create_publisher(&t, Some(qos.clone()))
                .map_err(|e| anyhow::anyhow!("publisher {topic}: {e:?}"))
        }
        Ok(Some(match ty {
            t if t == Image::TYPE.ros_name() => Self::Image(make(node, topic, qos)?),
            t if t == CameraInfo::TYPE.ros_name() => Self::CameraInfo(make(node, topic, qos)?),
            t if t == TFMessage::TYPE.ros_name() => Self::Tf(make(node, topic, qos)?),
            t if t == PointCloud2::TYPE.ros_name() => Self::Points(make(node, topic, qos)?),
            _ => return Ok(None),
        }))
    }

    /// Decodes and publishes; `Ok(false)` when the message does not decode.
    fn publish(&self, m: &BagMessage) -> Result<bool> {
        fn go<M: RosMessage + serde::Serialize>(p: &Publisher<M>, m: &BagMessage) -> Result<bool> {
            let Ok(v) = m.decode::<M>() else {
                return Ok(false);
            };
            // Best effort (the node's input QoS) does not fail on a slow reader; a failure
            // here is the participant going away.
            p.publish(v)
                .map_err(|_| anyhow::anyhow!("publishing on {} failed", m.channel.topic))?;
            Ok(true)
        }
        match self {
            Self::Image(p) => go(p, m),
            Self::CameraInfo(p) => go(p, m),
            Self::Tf(p) => go(p, m),
            Self::Points(p) => go(p, m),
        }
    }

    fn subscribers(&self, node: &Node) -> usize {
        match self {
            Self::Image(p) => p.get_subscription_count(node),
            Self::CameraInfo(p) => p.get_subscription_count(node),
            Self::Tf(p) => p.get_subscription_count(node),
            Self::Points(p) => p.get_subscription_count(node),
        }
    }
}

/// Plays `opts.bag` over DDS with the discovery, domain and input QoS of `params` (the
/// publishers offer `qos.input`, what the node subscribes with).
pub fn play(params: &NodeParams, opts: &PlayOptions) -> Result<PlaySummary> {
    anyhow::ensure!(
        opts.rate.is_finite() && opts.rate > 0.0,
        "--rate must be > 0, got {}",
        opts.rate
    );
    if let Some(hz) = opts.clock_hz {
        anyhow::ensure!(
            hz.is_finite() && hz > 0.0,
            "--clock must be > 0 Hz, got {hz}"
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(play_async(params, opts))
}

async fn play_async(params: &NodeParams, opts: &PlayOptions) -> Result<PlaySummary> {
    let reader = BagReader::open(&opts.bag)?;
    let mut p = params.clone();
    p.node_name = format!("defnet_play_{}", std::process::id());
    let ctx = dds::context(&p)?;
    let mut node = dds::node(&ctx, &p)?;
    let qos = dds::qos(p.qos.input, p.qos.depth);
    let mut summary = PlaySummary::default();
    let mut publishers: BTreeMap<String, AnyPublisher> = BTreeMap::new();
    for ch in channels(&opts.bag)? {
        if !opts.topics.is_empty() && !opts.topics.contains(&ch.0) {
            continue;
        }
        match AnyPublisher::new(&mut node, &ch.0, &ch.1, &qos)? {
            Some(pb) => {
                publishers.insert(ch.0, pb);
            }
            None => {
                tracing::warn!(topic = ch.0, ty = ch.1, "not played: type not supported");
                summary.skipped_topics.push(ch.0);
            }
        }
    }
    anyhow::ensure!(
        !publishers.is_empty(),
        "nothing to play in {}",
        opts.bag.display()
    );
    let clock = match opts.clock_hz {
        Some(_) => {
            // rclcpp's ClockQoS: best effort, keep last 1.
            let cq = dds::qos(crate::pipeline::params::QosParam::SensorData, 1);
            let t = dds::output_topic::<Clock>(&ctx, &node, defnet_msgs::topics::CLOCK, &cq)?;
            Some(
                node.create_publisher::<Clock>(&t, Some(cq))
                    .map_err(|e| anyhow::anyhow!("publisher /clock: {e:?}"))?,
            )
        }
        None => None,
    };
    dds::spin(&mut node)?;
    // Like a driver that was already running: start once every topic has a reader (or the
    // wait is over), so the first frames are not sent into the void.
    let waited = tokio::time::Instant::now();
    while waited.elapsed() < opts.wait && publishers.values().any(|pb| pb.subscribers(&node) == 0) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let unmatched: Vec<&String> = publishers
        .iter()
        .filter(|(_, pb)| pb.subscribers(&node) == 0)
        .map(|(t, _)| t)
        .collect();
    if !unmatched.is_empty() {
        tracing::warn!(?unmatched, "no subscriber after the wait; playing anyway");
    }
    // Discovery is two-sided: give the subscribers' side a moment to match us too.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let clock_period = opts.clock_hz.map(|hz| Duration::from_secs_f64(1.0 / hz));
    loop {
        let start = tokio::time::Instant::now();
        let mut first: Option<u64> = None;
        let mut next_clock = start;
        for m in reader.messages(MessageFilter::all()) {
            let m = m?;
            let Some(pb) = publishers.get(&m.channel.topic) else {
                continue;
            };
            let t0 = *first.get_or_insert(m.log_time);
            let due = start
                + Duration::from_secs_f64(m.log_time.saturating_sub(t0) as f64 * 1e-9 / opts.rate);
            // Sleep until the message is due, publishing the clock on its period meanwhile.
            loop {
                let now = tokio::time::Instant::now();
                if let (Some(c), Some(period)) = (&clock, clock_period) {
                    if now >= next_clock {
                        let bag_ns = t0 as f64 + (now - start).as_secs_f64() * opts.rate * 1e9;
                        let msg = Clock {
                            clock: Time::from_nanos(bag_ns.min(i64::MAX as f64) as i64),
                        };
                        c.publish(msg)
                            .map_err(|e| anyhow::anyhow!("publishing /clock: {e:?}"))?;
                        summary.clock_messages += 1;
                        next_clock += period;
                    }
                }
                if now >= due {
                    break;
                }
                let wake = if clock.is_some() {
                    due.min(next_clock)
                } else {
                    due
                };
                tokio::time::sleep_until(wake).await;
            }
            if pb.publish(&m)? {
                *summary
                    .published
                    .entry(m.channel.topic.clone())
                    .or_default() += 1;
            } else {
                summary.undecodable += 1;
            }
        }
        if !opts.repeat {
            break;
        }
    }
    // Best effort keeps nothing to resend: let the last samples leave before the
    // participant goes away.
    tokio::time::sleep(Duration::from_millis(500)).await;
    Ok(summary)
}

/// (topic, ROS type) of every channel, in topic order (from the bag's summary).
fn channels(bag: &Path) -> Result<Vec<(String, String)>> {
    let info =
        defnet_bag::BagInfo::read(bag).with_context(|| format!("reading {}", bag.display()))?;
    Ok(info
        .topics
        .into_iter()
        .map(|t| (t.name, t.type_name))
        .collect())
}
