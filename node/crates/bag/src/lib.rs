//! rosbag2-compatible MCAP bags: profile `ros2`, `ros2msg` schemas, `cdr` messages, channel
//! `offered_qos_profiles`, the `rosbag2` metadata record, zstd chunks and, for bag folders,
//! `metadata.yaml`. Readable by `ros2 bag`, rosbags, Foxglove and mcap-ros2-support.
//!
//! A *bag* is either one `.mcap` file or a folder (rosbag2's layout) holding `metadata.yaml` and
//! the `.mcap` files it lists.
//!
//! Read the camera images of the bundled drive, in log-time order:
//!
//! ```
//! use defnet_bag::{BagReader, MessageFilter};
//! use defnet_msgs::{sensor_msgs::Image, topics};
//!
//! # fn main() -> Result<(), defnet_bag::BagError> {
//! # let bag = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../bags/sample");
//! let reader = BagReader::open(bag)?;
//! let mut frames = 0;
//! for m in reader.messages(MessageFilter::all().topics([topics::IMAGE])) {
//!     // A damaged chunk or a message of another type is an error, not a panic.
//!     let image: Image = m?.decode()?;
//!     assert_eq!((image.width, image.height, image.encoding.as_str()), (128, 64, "rgb8"));
//!     frames += 1;
//! }
//! assert_eq!(frames, 70);
//! # Ok(())
//! # }
//! ```
//!
//! Write one:
//!
//! ```
//! use defnet_bag::{BagReader, BagWriter, MessageFilter, QosProfile};
//! use defnet_msgs::{diagnostic_msgs::DiagnosticArray, topics, RosMessage};
//!
//! # fn main() -> Result<(), defnet_bag::BagError> {
//! # let dir = tempfile::tempdir().map_err(|e| defnet_bag::BagError::io("tmp", e))?;
//! let path = dir.path().join("out.mcap");
//! let mut w = BagWriter::create(&path)?;
//! let topic = w.add_topic(topics::DIAGNOSTICS, DiagnosticArray::TYPE, QosProfile::reliable(10))?;
//! w.write(topic, 1_000, &DiagnosticArray::default())?;
//! w.finish()?;
//! assert_eq!(BagReader::open(&path)?.messages(MessageFilter::all()).count(), 1);
//! # Ok(())
//! # }
//! ```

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
