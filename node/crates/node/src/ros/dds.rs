//! DDS through ros2-client: the participant (confined to loopback unless configured
//! otherwise), QoS, and typed topics built from the message schemas in `defnet-msgs`.

use crate::pipeline::params::{DiscoveryRange, NodeParams, QosParam};
use anyhow::{Context as _, Result};
use defnet_msgs::RosMessage;
use ros2_client::dds::rustdds::policy::ResourceLimits;
use ros2_client::dds::rustdds::{
    DomainParticipantBuilder, QosPolicies, QosPolicyBuilder, Topic, TopicKind,
};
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

/// A ros2-client context on the configured domain and range, secured with the enclave that
/// `security.*` and `ROS_SECURITY_*` name ([`super::security::resolve`]).
pub fn context(p: &NodeParams) -> Result<Context> {
    use super::security::{resolve, Security, SecurityEnv};
    let mut b = DomainParticipantBuilder::new(domain_id(p)?);
    if effective_range(p) == DiscoveryRange::Localhost {
        b = b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
    }
    let security = resolve(&p.security, &SecurityEnv::from_process())?;
    if let Security::Enclave(dir) = &security {
        tracing::info!(enclave = %dir.display(), "DDS security on");
        // RustDDS 0.15.1 reads unencrypted PKCS#8 keys only; the password is unused.
        b = b.builtin_security(
            ros2_client::dds::rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(
                dir,
                String::new(),
            ),
        );
    }
    let dp = b.build().context("creating the DDS participant")?;
    Context::from_domain_participant(dp).context("creating the ROS 2 context")
}

/// The node `p` names. Its spinner is not running yet: create every topic, publisher and
/// subscription first, then call [`spin`].
pub fn node(ctx: &Context, p: &NodeParams) -> Result<Node> {
    let name = NodeName::new(&p.namespace, &p.node_name)
        .map_err(|e| anyhow::anyhow!("node name {}/{}: {e:?}", p.namespace, p.node_name))?;
    ctx.new_node(name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| anyhow::anyhow!("creating node: {e:?}"))
}

/// Starts `node`'s spinner on the current tokio runtime (parameter services, discovery
/// events, the matched-subscriber counts).
///
/// Only after the node's own DDS entities exist: the spinner creates its `/clock` reader as
/// it starts, and with DDS Security RustDDS 0.15.1 takes its participant lock and its
/// security-plugin lock in opposite orders when it creates a topic (participant, then
/// plugins) and a reader (plugins, then participant). A topic created on one thread while
/// the spinner creates its reader on another deadlocks both for good (seen: `defnet play`
/// hung in `create_topic` while the spinner waited in `create_datareader`).
pub fn spin(node: &mut Node) -> Result<()> {
    let spinner = node
        .spinner()
        .map_err(|e| anyhow::anyhow!("node spinner: {e:?}"))?;
    tokio::spawn(async move {
        if let Err(e) = spinner.spin().await {
            tracing::error!("ROS node spinner stopped: {e:?}");
        }
    });
    Ok(())
}

/// ROS QoS of a topic group.
pub fn qos(kind: QosParam, depth: usize) -> QosProfile {
    let base = QosProfile::subscription_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth });
    match kind {
        QosParam::SensorData => base.reliability(Reliability::BestEffort),
        // A full send window (a reliable reader `depth` samples behind) fails the write at
        // once instead of stalling the model thread; the node counts it.
        QosParam::Reliable => base.reliability_reliable(WhenFull::Fail),
    }
}

/// A topic of message type `M` named `topic` (absolute, or relative to the node's namespace),
/// for subscriptions.
pub fn topic<M: RosMessage>(node: &Node, topic: &str, qos: &QosProfile) -> Result<Topic> {
    let ty = M::TYPE;
    node.create_topic(
        &topic_name(node, topic)?,
        MessageTypeName::new(ty.package, ty.name),
        qos,
    )
    .map_err(|e| anyhow::anyhow!("creating topic {topic}: {e:?}"))
}

/// A topic for publishers: as [`topic`], plus DDS `ResourceLimits` of `max_samples` =
/// the history depth, which the writers inherit (RustDDS merges the topic's QoS under the
/// writer's, and ros2-client's `QosProfile` cannot name the limit). Without it a RELIABLE
/// writer of RustDDS 0.15.1 keeps every sample that a matched BEST_EFFORT reader never
/// acknowledges, up to 8192 per writer: the memory of reliable outputs grew without bound.
/// With it, a reliable writer serves both kinds of reader and holds at most `depth` samples.
pub fn output_topic<M: RosMessage>(
    ctx: &Context,
    node: &Node,
    topic: &str,
    qos: &QosProfile,
) -> Result<Topic> {
    let depth = match qos.history {
        History::KeepLast { depth } => i32::try_from(depth).unwrap_or(i32::MAX).max(1),
        History::KeepAll => i32::MAX,
    };
    let limits = QosPolicyBuilder::new()
        .resource_limits(ResourceLimits {
            max_samples: depth,
            max_instances: 1,
            max_samples_per_instance: depth,
        })
        .build();
    let dds_qos = QosPolicies::from(qos).modify_by(&limits);
    let ty = M::TYPE;
    let dds_name = topic_name(node, topic)?.to_dds_name("rt", &node_name(node)?, "");
    ctx.domain_participant()
        .create_topic(
            dds_name,
            MessageTypeName::new(ty.package, ty.name).dds_msg_type(),
            &dds_qos,
            TopicKind::NoKey,
        )
        .map_err(|e| anyhow::anyhow!("creating topic {topic}: {e:?}"))
}

fn topic_name(node: &Node, topic: &str) -> Result<Name> {
    if topic.starts_with('/') {
        Name::parse(topic)
    } else {
        Name::new(node.namespace(), topic)
    }
    .map_err(|e| anyhow::anyhow!("topic name {topic}: {e:?}"))
}

/// Only the node's namespace enters a DDS topic name.
fn node_name(node: &Node) -> Result<NodeName> {
    let fq = node.fully_qualified_name();
    let base = fq.rsplit('/').next().unwrap_or_default();
    NodeName::new(node.namespace(), base).map_err(|e| anyhow::anyhow!("node name {fq}: {e:?}"))
}
