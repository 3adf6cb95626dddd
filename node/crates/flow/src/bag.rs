//! `defnet flow`: a copy of a bag with its optical-flow topic computed from its images, so
//! camera-only recordings can be trained on and replayed through the topic path too.

use super::dis::{DisFlow, DisOptions};
use super::stage::{FlowStage, StageOutcome};
use anyhow::{bail, Context, Result};
use defnet_bag::{BagReader, BagWriter, MessageFilter, QosProfile, TopicId};
use defnet_msgs::sensor_msgs::Image;
use defnet_msgs::RosMessage;
use std::collections::HashMap;
use std::path::Path;

/// Topics and estimator of a rewrite.
#[derive(Debug, Clone)]
pub struct RewriteOptions {
    /// Images to compute the flow from (`sensor_msgs/Image` rgb8/bgr8/mono8).
    pub image_topic: String,
    /// Topic the flow is written to; a topic of that name in the input is replaced.
    pub flow_topic: String,
    pub dis: DisOptions,
    /// A longer time between consecutive images restarts the flow (no flow for that image),
    /// nanoseconds.
    pub max_gap_ns: i64,
}

/// What a rewrite did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RewriteSummary {
    pub images: u64,
    /// Flow fields written (images minus restarts and unreadable images).
    pub flows: u64,
    /// Images without a usable predecessor (the first, a size change, a gap or jump back,
    /// a late image).
    pub restarts: u64,
    /// Images that could not be read (wrong encoding, bad size, undecodable CDR).
    pub unreadable: u64,
    /// Messages of the input's own flow topic that were replaced.
    pub replaced: u64,
    /// Every other message, copied as it was.
    pub copied: u64,
}

/// Writes `out`: every message of `bag` as it was, except the flow topic, which holds the
/// flow computed from consecutive images (stamped and logged like the later image).
pub fn rewrite_with_flow(bag: &Path, out: &Path, o: &RewriteOptions) -> Result<RewriteSummary> {
    let reader = BagReader::open(bag).with_context(|| format!("opening {}", bag.display()))?;
    let has_images = reader
        .messages(MessageFilter::all().topics([o.image_topic.as_str()]))
        .next()
        .is_some();
    if !has_images {
        bail!(
            "{} has no messages on {} (sensor_msgs/Image): no images to compute flow from",
            bag.display(),
            o.image_topic
        );
    }
    let mut writer =
        BagWriter::create(out).with_context(|| format!("creating {}", out.display()))?;
    let flow_id = writer.add_topic(&o.flow_topic, Image::TYPE, QosProfile::sensor_data())?;
    let mut stage = FlowStage::new(DisFlow::new(o.dis)?);
    let mut copied: HashMap<String, TopicId> = HashMap::new();
    let mut s = RewriteSummary::default();
    for msg in reader.messages(MessageFilter::all()) {
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                writer.finish()?;
                return Err(anyhow::Error::new(e).context(format!(
                    "{} is damaged: {} holds what came before the damage",
                    bag.display(),
                    out.display()
                )));
            }
        };
        let topic = msg.channel.topic.as_str();
        if topic == o.flow_topic {
            s.replaced += 1;
            continue;
        }
        let id = match copied.get(topic) {
            Some(id) => *id,
            None => {
                let id = writer.add_topic_like(&msg.channel)?;
                copied.insert(topic.to_string(), id);
                id
            }
        };
        writer.write_cdr(id, msg.log_time, msg.publish_time, &msg.data)?;
        s.copied += 1;
        if topic != o.image_topic {
            continue;
        }
        s.images += 1;
        let image: Image = match msg.decode() {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!("image at log time {} ns unreadable: {e}", msg.log_time);
                s.unreadable += 1;
                stage.clear();
                continue;
            }
        };
        match stage.push(&image, o.max_gap_ns) {
            Ok(StageOutcome::Flow(flow)) => {
                writer.write(flow_id, msg.log_time, &flow)?;
                s.flows += 1;
            }
            Ok(StageOutcome::Restart(r)) => {
                tracing::debug!("image at {} ns: {r}", image.header.stamp.as_nanos());
                s.restarts += 1;
            }
            Err(e) => {
                tracing::warn!("image at {} ns: {e}", image.header.stamp.as_nanos());
                s.unreadable += 1;
            }
        }
    }
    writer.finish()?;
    if s.flows == 0 {
        bail!(
            "{}: no flow could be computed ({} images on {}, {} unreadable)",
            bag.display(),
            s.images,
            o.image_topic,
            s.unreadable
        );
    }
    Ok(s)
}
