//! rosbag2's `metadata.yaml` (format version 9, Jazzy), written beside the `.mcap` files of a bag
//! folder and embedded in the `rosbag2` metadata record of each file.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The rosbag2 metadata format version this project writes.
pub const METADATA_VERSION: u32 = 9;

/// The ROS distribution named in bags this project writes (the format it follows).
pub const ROS_DISTRO: &str = "jazzy";

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MetadataFile {
    pub rosbag2_bagfile_information: BagMetadata,
}

#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Nanoseconds {
    pub nanoseconds: u64,
}

#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StartingTime {
    pub nanoseconds_since_epoch: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TopicMetadata {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub serialization_format: String,
    /// A list of profiles (version 9) or a YAML string of that list (version 8 and older).
    #[serde(default)]
    pub offered_qos_profiles: serde_yaml_ng::Value,
    #[serde(default)]
    pub type_description_hash: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TopicWithCount {
    pub topic_metadata: TopicMetadata,
    pub message_count: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileInformation {
    pub path: String,
    pub starting_time: StartingTime,
    pub duration: Nanoseconds,
    pub message_count: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BagMetadata {
    pub version: u32,
    pub storage_identifier: String,
    pub duration: Nanoseconds,
    pub starting_time: StartingTime,
    pub message_count: u64,
    pub topics_with_message_count: Vec<TopicWithCount>,
    #[serde(default)]
    pub compression_format: String,
    #[serde(default)]
    pub compression_mode: String,
    pub relative_file_paths: Vec<String>,
    #[serde(default)]
    pub files: Vec<FileInformation>,
    #[serde(default)]
    pub custom_data: Option<BTreeMap<String, String>>,
    #[serde(default)]
    pub ros_distro: String,
}
