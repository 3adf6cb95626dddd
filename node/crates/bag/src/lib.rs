//! rosbag2-compatible MCAP bags: profile `ros2`, `ros2msg` schemas, `cdr` messages, channel
//! `offered_qos_profiles`, the `rosbag2` metadata record, zstd chunks and, for bag folders,
//! `metadata.yaml`. Readable by `ros2 bag`, rosbags, Foxglove and mcap-ros2-support.
//!
//! A *bag* is either one `.mcap` file or a folder (rosbag2's layout) holding `metadata.yaml` and
//! the `.mcap` files it lists.

mod error;
pub mod info;
pub mod metadata;
pub mod qos;
mod reader;
mod writer;

pub use error::BagError;
pub use info::BagInfo;
pub use qos::QosProfile;
pub use reader::{
    BagMessage, BagReader, ChannelInfo, MessageFilter, Messages, ReaderLimits,
    DEFAULT_MAX_CHUNK_BYTES,
};
pub use writer::{BagWriter, BagWriterOptions, Compression, TopicId, WriteSummary};

/// Profile of rosbag2 MCAP files.
pub const PROFILE: &str = "ros2";
/// Schema encoding of ROS 2 `.msg` definitions.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Message encoding of ROS 2 serialised messages.
pub const MESSAGE_ENCODING: &str = "cdr";
/// Name of the MCAP metadata record that holds rosbag2's bag metadata.
pub const ROSBAG2_METADATA_RECORD: &str = "rosbag2";
/// Channel metadata key that holds the offered QoS profiles.
pub const QOS_METADATA_KEY: &str = "offered_qos_profiles";
