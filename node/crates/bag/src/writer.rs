//! Writing rosbag2-compatible MCAP bags.

use super::metadata::{
    BagMetadata, FileInformation, MetadataFile, Nanoseconds, StartingTime, TopicMetadata,
    TopicWithCount, METADATA_VERSION, ROS_DISTRO,
};
use super::reader::ChannelInfo;
use super::{
    BagError, QosProfile, MESSAGE_ENCODING, PROFILE, QOS_METADATA_KEY, ROSBAG2_METADATA_RECORD,
    SCHEMA_ENCODING,
};
use defnet_msgs::{MessageType, RosMessage};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Zstd,
    Lz4,
}

/// How a bag is written.
#[derive(Debug, Clone)]
pub struct BagWriterOptions {
    /// Chunk compression (rosbag2's MCAP default is zstd).
    pub compression: Compression,
    /// Target uncompressed chunk size in bytes. A chunk is also the unit of memory a reader holds.
    pub chunk_size: u64,
}

impl Default for BagWriterOptions {
    fn default() -> Self {
        BagWriterOptions {
            compression: Compression::Zstd,
            chunk_size: 4 * 1024 * 1024,
        }
    }
}

/// A topic registered with [`BagWriter::add_topic`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicId(usize);

#[derive(Debug)]
struct Topic {
    name: String,
    /// The type, for topics registered with [`BagWriter::add_topic`]; copied topics have none.
    ty: Option<&'static MessageType>,
    type_name: String,
    /// `offered_qos_profiles` as metadata.yaml lists it.
    qos: serde_yaml_ng::Value,
    channel: u16,
    count: u64,
    sequence: u32,
}

/// What a finished bag holds.
#[derive(Debug, Clone)]
pub struct WriteSummary {
    /// The `.mcap` file written.
    pub file: PathBuf,
    /// The bag folder, when one was written.
    pub folder: Option<PathBuf>,
    pub message_count: u64,
    /// Log time of the first and last message, nanoseconds.
    pub start_ns: u64,
    pub end_ns: u64,
}

/// Writes one rosbag2 bag: either a single `.mcap` file, or a bag folder with `metadata.yaml`.
///
/// Call [`BagWriter::finish`]; a writer dropped without it still writes the MCAP summary (the
/// mcap crate finishes on drop) but no `metadata.yaml`.
pub struct BagWriter {
    mcap: mcap::Writer<BufWriter<File>>,
    file: PathBuf,
    folder: Option<PathBuf>,
    topics: Vec<Topic>,
    schemas: HashMap<String, u16>,
    bounds: Option<(u64, u64)>,
}

impl BagWriter {
    /// Creates a bag. A path ending in `.mcap` is written as a single file; any other path is
    /// a bag folder (created; it must not already hold a bag) with `<name>_0.mcap` and `metadata.yaml`.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, BagError> {
        Self::create_with(path, BagWriterOptions::default())
    }

    pub fn create_with(
        path: impl AsRef<Path>,
        options: BagWriterOptions,
    ) -> Result<Self, BagError> {
        let path = path.as_ref();
        let (file, folder) = if path.extension().is_some_and(|e| e == "mcap") {
            (path.to_path_buf(), None)
        } else {
            if path.join("metadata.yaml").exists() {
                return Err(BagError::Write {
                    path: path.into(),
                    why: "folder already holds a bag".into(),
                });
            }
            std::fs::create_dir_all(path).map_err(|e| BagError::io(path, e))?;
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "bag".into());
            (
                path.join(format!("{name}_0.mcap")),
                Some(path.to_path_buf()),
            )
        };
        if let Some(parent) = file.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| BagError::io(parent, e))?;
        }
        let out = File::create(&file).map_err(|e| BagError::io(&file, e))?;
        let compression = match options.compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let mcap = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("defnet ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            .create(BufWriter::with_capacity(1 << 20, out))
            .map_err(|e| BagError::Write {
                path: file.clone(),
                why: e.to_string(),
            })?;
        Ok(BagWriter {
            mcap,
            file,
            folder,
            topics: Vec::new(),
            schemas: HashMap::new(),
            bounds: None,
        })
    }

    fn mcap_err(&self, e: mcap::McapError) -> BagError {
        BagError::Write {
            path: self.file.clone(),
            why: e.to_string(),
        }
    }

    /// Registers a topic of message type `ty` offered with `qos`. Registering the same name
    /// and type again returns the same id.
    pub fn add_topic(
        &mut self,
        name: &str,
        ty: &'static MessageType,
        qos: QosProfile,
    ) -> Result<TopicId, BagError> {
        if let Some(i) = self.topics.iter().position(|t| t.name == name) {
            let t = &self.topics[i];
            if !t.ty.is_some_and(|t| std::ptr::eq(t, ty)) {
                return Err(BagError::TypeMismatch {
                    path: self.file.clone(),
                    topic: name.into(),
                    expected: ty.ros_name(),
                    actual: t.type_name.clone(),
                });
            }
            return Ok(TopicId(i));
        }
        let ros_name = ty.ros_name();
        let schema = match self.schemas.get(&ros_name) {
            Some(&id) => id,
            None => {
                let text = ty.full_definition();
                let id = self
                    .mcap
                    .add_schema(&ros_name, SCHEMA_ENCODING, text.as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(ros_name, id);
                id
            }
        };
        let metadata = BTreeMap::from([(QOS_METADATA_KEY.to_string(), qos.to_channel_metadata())]);
        let channel = self
            .mcap
            .add_channel(schema, name, MESSAGE_ENCODING, &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.topics.push(Topic {
            name: name.into(),
            ty: Some(ty),
            type_name: ty.ros_name(),
            qos: serde_yaml_ng::to_value([&qos]).unwrap_or_default(),
            channel,
            count: 0,
            sequence: 0,
        });
        Ok(TopicId(self.topics.len() - 1))
    }

    /// Registers a topic copied from another bag: same name, schema and channel metadata
    /// (QoS included), for writing its messages with [`BagWriter::write_cdr`].
    pub fn add_topic_like(&mut self, channel: &ChannelInfo) -> Result<TopicId, BagError> {
        if let Some(i) = self.topics.iter().position(|t| t.name == channel.topic) {
            return Ok(TopicId(i));
        }
        let schema = match self.schemas.get(&channel.schema_name) {
            Some(&id) => id,
            None => {
                let id = self
                    .mcap
                    .add_schema(
                        &channel.schema_name,
                        &channel.schema_encoding,
                        &channel.schema_data,
                    )
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(channel.schema_name.clone(), id);
                id
            }
        };
        let id = self
            .mcap
            .add_channel(
                schema,
                &channel.topic,
                &channel.message_encoding,
                &channel.metadata,
            )
            .map_err(|e| self.mcap_err(e))?;
        let qos = channel
            .metadata
            .get(QOS_METADATA_KEY)
            .and_then(|q| serde_yaml_ng::from_str(q).ok())
            .unwrap_or(serde_yaml_ng::Value::Sequence(Vec::new()));
        self.topics.push(Topic {
            name: channel.topic.clone(),
            ty: None,
            type_name: channel.schema_name.clone(),
            qos,
            channel: id,
            count: 0,
            sequence: 0,
        });
        Ok(TopicId(self.topics.len() - 1))
    }

    /// Writes `msg` on `topic` with log (receive) time and publish time `time_ns`, nanoseconds
    /// since the epoch. The message type must be the topic's.
    pub fn write<M: RosMessage>(
        &mut self,
        topic: TopicId,
        time_ns: u64,
        msg: &M,
    ) -> Result<(), BagError> {
        let t = self.topic(topic)?;
        if !t.ty.is_some_and(|t| std::ptr::eq(t, M::TYPE)) {
            return Err(BagError::TypeMismatch {
                path: self.file.clone(),
                topic: t.name.clone(),
                expected: t.type_name.clone(),
                actual: M::TYPE.ros_name(),
            });
        }
        let data = msg.to_cdr().map_err(|e| BagError::Write {
            path: self.file.clone(),
            why: e.to_string(),
        })?;
        self.write_cdr(topic, time_ns, time_ns, &data)
    }

    /// Writes an already serialised CDR message (encapsulation header included).
    pub fn write_cdr(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<(), BagError> {
        self.topic(topic)?;
        let t = &mut self.topics[topic.0];
        let header = mcap::records::MessageHeader {
            channel_id: t.channel,
            sequence: t.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        t.sequence = t.sequence.wrapping_add(1);
        t.count += 1;
        self.bounds = Some(match self.bounds {
            None => (log_time_ns, log_time_ns),
            Some((a, b)) => (a.min(log_time_ns), b.max(log_time_ns)),
        });
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(|e| self.mcap_err(e))
    }

    fn yaml<T: serde::Serialize>(&self, value: &T) -> Result<String, BagError> {
        serde_yaml_ng::to_string(value).map_err(|e| BagError::Write {
            path: self.file.clone(),
            why: e.to_string(),
        })
    }

    fn topic(&self, topic: TopicId) -> Result<&Topic, BagError> {
        self.topics.get(topic.0).ok_or_else(|| BagError::Write {
            path: self.file.clone(),
            why: format!("unknown topic id {}", topic.0),
        })
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.topics.iter().map(|t| t.count).sum()
    }

    fn metadata(&self) -> BagMetadata {
        let (start, end) = self.bounds.unwrap_or((0, 0));
        let count = self.message_count();
        let file_name = self
            .file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        BagMetadata {
            version: METADATA_VERSION,
            storage_identifier: "mcap".into(),
            duration: Nanoseconds {
                nanoseconds: end - start,
            },
            starting_time: StartingTime {
                nanoseconds_since_epoch: start,
            },
            message_count: count,
            topics_with_message_count: self
                .topics
                .iter()
                .map(|t| TopicWithCount {
                    topic_metadata: TopicMetadata {
                        name: t.name.clone(),
                        type_name: t.type_name.clone(),
                        serialization_format: MESSAGE_ENCODING.into(),
                        offered_qos_profiles: t.qos.clone(),
                        type_description_hash: String::new(),
                    },
                    message_count: t.count,
                })
                .collect(),
            // File-level compression; chunk compression is internal to MCAP and not listed here.
            compression_format: String::new(),
            compression_mode: String::new(),
            relative_file_paths: vec![file_name.clone()],
            files: vec![FileInformation {
                path: file_name,
                starting_time: StartingTime {
                    nanoseconds_since_epoch: start,
                },
                duration: Nanoseconds {
                    nanoseconds: end - start,
                },
                message_count: count,
            }],
            custom_data: None,
            ros_distro: ROS_DISTRO.into(),
        }
    }

    /// Writes the `rosbag2` metadata record and the MCAP summary, then `metadata.yaml` for a folder.
    pub fn finish(mut self) -> Result<WriteSummary, BagError> {
        let metadata = self.metadata();
        let inner = self.yaml(&metadata)?;
        let record = mcap::records::Metadata {
            name: ROSBAG2_METADATA_RECORD.into(),
            metadata: BTreeMap::from([
                (
                    "serialized_metadata".to_string(),
                    inner.trim_end().to_string(),
                ),
                ("ros_distro".to_string(), ROS_DISTRO.to_string()),
            ]),
        };
        self.mcap
            .write_metadata(&record)
            .map_err(|e| self.mcap_err(e))?;
        self.mcap.finish().map_err(|e| self.mcap_err(e))?;
        if let Some(folder) = &self.folder {
            let text = self.yaml(&MetadataFile {
                rosbag2_bagfile_information: metadata.clone(),
            })?;
            let path = folder.join("metadata.yaml");
            std::fs::write(&path, text).map_err(|e| BagError::io(path, e))?;
        }
        Ok(WriteSummary {
            file: self.file.clone(),
            folder: self.folder.clone(),
            message_count: metadata.message_count,
            start_ns: metadata.starting_time.nanoseconds_since_epoch,
            end_ns: metadata.starting_time.nanoseconds_since_epoch + metadata.duration.nanoseconds,
        })
    }
}
