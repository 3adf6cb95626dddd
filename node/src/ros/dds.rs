//! DDS through ros2-client: the participant (confined to loopback unless configured
//! otherwise), QoS, and typed topics built from the message schemas in `defnet-msgs`.

use crate::pipeline::params::{DiscoveryRange, NodeParams, QosParam};
use anyhow::{Context as _, Result};
use defnet_msgs::RosMessage;
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, QosProfile};
use std::net::{IpAddr, Ipv4Addr};

/// The discovery range in effect: the params' range, narrowed to localhost when the
/// environment asks for it (`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST|OFF` or
/// `ROS_LOCALHOST_ONLY=1`). The environment never widens it.
pub fn effective_range(p: &NodeParams) -> DiscoveryRange {
    let env_local = std::env::var("ROS_AUTOMATIC_DISCOVERY_RANGE")
        .map(|v| matches!(v.to_ascii_uppercase().as_str(), "LOCALHOST" | "OFF"))
        .unwrap_or(false)
        || std::env::var("ROS_LOCALHOST_ONLY").is_ok_and(|v| v == "1");
    if env_local {
        DiscoveryRange::Localhost
    } else {
        p.discovery.range
    }
}

/// Domain id: `ROS_DOMAIN_ID` if set, else the params'.
pub fn domain_id(p: &NodeParams) -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(v) if !v.is_empty() => v
            .parse()
            .with_context(|| format!("ROS_DOMAIN_ID={v} is not a domain id")),
        _ => Ok(p.discovery.domain_id),
    }
}

/// A ros2-client context on the configured domain and range.
pub fn context(p: &NodeParams) -> Result<Context> {
    let mut b = DomainParticipantBuilder::new(domain_id(p)?);
    if effective_range(p) == DiscoveryRange::Localhost {
        b = b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
    }
    let dp = b.build().context("creating the DDS participant")?;
    Context::from_domain_participant(dp).context("creating the ROS 2 context")
}

/// The node `p` names, with its spinner running on the current tokio runtime.
pub fn node(ctx: &Context, p: &NodeParams) -> Result<Node> {
    let name = NodeName::new(&p.namespace, &p.node_name)
        .map_err(|e| anyhow::anyhow!("node name {}/{}: {e:?}", p.namespace, p.node_name))?;
    let mut node = ctx
        .new_node(name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| anyhow::anyhow!("creating node: {e:?}"))?;
    let spinner = node
        .spinner()
        .map_err(|e| anyhow::anyhow!("node spinner: {e:?}"))?;
    tokio::spawn(async move {
        if let Err(e) = spinner.spin().await {
            tracing::error!("ROS node spinner stopped: {e:?}");
        }
    });
    Ok(node)
}

/// ROS QoS of a topic group.
pub fn qos(kind: QosParam, depth: usize) -> QosProfile {
    let base = QosProfile::subscription_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth });
    match kind {
        QosParam::SensorData => base.reliability(Reliability::BestEffort),
        QosParam::Reliable => {
            base.reliability_reliable(WhenFull::Wait(std::time::Duration::from_millis(10)))
        }
    }
}

/// A topic of message type `M` named `topic` (absolute, or relative to the node's namespace).
pub fn topic<M: RosMessage>(
    node: &Node,
    topic: &str,
    qos: &QosProfile,
) -> Result<ros2_client::dds::rustdds::Topic> {
    let name = if topic.starts_with('/') {
        Name::parse(topic)
    } else {
        Name::new(node.namespace(), topic)
    }
    .map_err(|e| anyhow::anyhow!("topic name {topic}: {e:?}"))?;
    let ty = M::TYPE;
    node.create_topic(&name, MessageTypeName::new(ty.package, ty.name), qos)
        .map_err(|e| anyhow::anyhow!("creating topic {topic}: {e:?}"))
}
