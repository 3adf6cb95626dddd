//! Streaming, validating reader of MCAP bags (a file, or a rosbag2 bag folder).
//!
//! The file is read front to back with the mcap crate's sans-io linear reader; chunks are
//! decompressed and CRC-checked here one at a time, so memory stays bounded by the chunk size.
//! A chunk may decompress to at most [`ReaderLimits::max_chunk_bytes`] (declared or actual:
//! a zstd bomb is an error, not an allocation), and messages held back for ordering are
//! released once they exceed that budget too. Messages come out in log-time order as long as
//! chunks start in non-decreasing time order (rosbag2 and this project write them so); for other
//! files they come out in file order and [`Messages::out_of_order`] counts the inversions.
//! Messages outside chunks stream: each is yielded once a later one is read (or at the end).
//!
//! Damage (truncation, a flipped bit caught by a CRC or by record parsing) ends the stream with
//! one [`BagError::Corrupt`] naming the file, after every message before the damage.

use super::metadata::MetadataFile;
use super::{BagError, MESSAGE_ENCODING};
use defnet_msgs::RosMessage;
use mcap::records::{op, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Largest read handed to the MCAP reader at once; a bogus record length cannot make us
/// allocate more than the file holds.
const READ_BLOCK: usize = 4 << 20;

/// Record header and chunk fields on top of the chunk cap, bytes.
const RECORD_SLACK: u64 = 1 << 20;

/// Default of [`ReaderLimits::max_chunk_bytes`]: 256 MiB.
pub const DEFAULT_MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Resource limits of the reader against damaged or hostile bags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReaderLimits {
    /// Largest decompressed chunk (and largest record), bytes. A chunk that declares more, or
    /// decompresses to more than it declares, ends the stream with [`BagError::Corrupt`]; it
    /// is also the budget of messages buffered for log-time ordering.
    pub max_chunk_bytes: u64,
}

impl Default for ReaderLimits {
    fn default() -> Self {
        ReaderLimits {
            max_chunk_bytes: DEFAULT_MAX_CHUNK_BYTES,
        }
    }
}

/// A channel (topic) of a bag with its schema.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
    /// ROS type name (`sensor_msgs/msg/Image`), empty when the channel has no schema.
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
}

/// One serialised message of a bag.
#[derive(Debug, Clone)]
pub struct BagMessage {
    pub channel: Arc<ChannelInfo>,
    /// Receive time, nanoseconds since the epoch.
    pub log_time: u64,
    /// Publish time, nanoseconds since the epoch.
    pub publish_time: u64,
    pub sequence: u32,
    /// CDR with its encapsulation header.
    pub data: Vec<u8>,
    /// File the message was read from (for error messages).
    pub file: Arc<Path>,
}

impl BagMessage {
    /// Decodes the message as `M`, checking the channel's type and encoding first.
    pub fn decode<M: RosMessage>(&self) -> Result<M, BagError> {
        let expected = M::TYPE.ros_name();
        if self.channel.schema_name != expected || self.channel.message_encoding != MESSAGE_ENCODING
        {
            return Err(BagError::TypeMismatch {
                path: self.file.to_path_buf(),
                topic: self.channel.topic.clone(),
                expected,
                actual: format!(
                    "{} ({})",
                    self.channel.schema_name, self.channel.message_encoding
                ),
            });
        }
        M::from_cdr(&self.data).map_err(|source| BagError::Decode {
            path: self.file.to_path_buf(),
            topic: self.channel.topic.clone(),
            log_time: self.log_time,
            source,
        })
    }
}

/// Which messages to read.
#[derive(Debug, Clone, Default)]
pub struct MessageFilter {
    topics: Option<BTreeSet<String>>,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
}

impl MessageFilter {
    /// Every message.
    pub fn all() -> Self {
        Self::default()
    }

    /// Only these topics.
    pub fn topics<I: IntoIterator<Item = S>, S: Into<String>>(mut self, topics: I) -> Self {
        self.topics = Some(topics.into_iter().map(Into::into).collect());
        self
    }

    /// Only messages with `start_ns <= log_time`.
    pub fn start(mut self, start_ns: u64) -> Self {
        self.start_ns = Some(start_ns);
        self
    }

    /// Only messages with `log_time < end_ns`.
    pub fn end(mut self, end_ns: u64) -> Self {
        self.end_ns = Some(end_ns);
        self
    }

    fn time_ok(&self, t: u64) -> bool {
        self.start_ns.is_none_or(|s| t >= s) && self.end_ns.is_none_or(|e| t < e)
    }

    fn topic_ok(&self, topic: &str) -> bool {
        self.topics.as_ref().is_none_or(|t| t.contains(topic))
    }
}

/// An opened bag: a file or a folder.
#[derive(Debug, Clone)]
pub struct BagReader {
    path: PathBuf,
    files: Vec<PathBuf>,
    metadata: Option<MetadataFile>,
    limits: ReaderLimits,
}

impl BagReader {
    /// Opens a `.mcap` file, or a bag folder (its `metadata.yaml` lists the files; without one,
    /// every `.mcap` file of the folder in name order).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, BagError> {
        let path = path.as_ref().to_path_buf();
        let meta = std::fs::metadata(&path).map_err(|e| BagError::io(&path, e))?;
        if !meta.is_dir() {
            return Ok(BagReader {
                files: vec![path.clone()],
                path,
                metadata: None,
                limits: ReaderLimits::default(),
            });
        }
        let yaml_path = path.join("metadata.yaml");
        if yaml_path.exists() {
            let text =
                std::fs::read_to_string(&yaml_path).map_err(|e| BagError::io(&yaml_path, e))?;
            let metadata: MetadataFile =
                serde_yaml_ng::from_str(&text).map_err(|e| BagError::Metadata {
                    path: yaml_path.clone(),
                    why: e.to_string(),
                })?;
            let info = &metadata.rosbag2_bagfile_information;
            if info.storage_identifier != "mcap" {
                return Err(BagError::Metadata {
                    path: yaml_path,
                    why: format!(
                        "storage {:?} is not supported (only mcap)",
                        info.storage_identifier
                    ),
                });
            }
            if !info.compression_mode.is_empty()
                && !info.compression_mode.eq_ignore_ascii_case("none")
            {
                return Err(BagError::Metadata {
                    path: yaml_path,
                    why: format!(
                        "file-level compression {:?} is not supported",
                        info.compression_mode
                    ),
                });
            }
            let mut files = Vec::new();
            for rel in &info.relative_file_paths {
                // rosbag2 resolves entries by file name inside the folder.
                let name = Path::new(rel)
                    .file_name()
                    .ok_or_else(|| BagError::Metadata {
                        path: yaml_path.clone(),
                        why: format!("bad file entry {rel:?}"),
                    })?;
                let file = path.join(name);
                if !file.is_file() {
                    return Err(BagError::Metadata {
                        path: yaml_path,
                        why: format!("listed file {rel:?} is missing"),
                    });
                }
                files.push(file);
            }
            return Ok(BagReader {
                path,
                files,
                metadata: Some(metadata),
                limits: ReaderLimits::default(),
            });
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(&path)
            .map_err(|e| BagError::io(&path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(BagError::NotABag {
                path,
                why: "folder has no metadata.yaml and no .mcap file".into(),
            });
        }
        Ok(BagReader {
            path,
            files,
            metadata: None,
            limits: ReaderLimits::default(),
        })
    }

    /// The same bag read under `limits` (the default is [`ReaderLimits::default`]).
    pub fn with_limits(mut self, limits: ReaderLimits) -> Self {
        self.limits = limits;
        self
    }

    /// The limits messages are read under.
    pub fn limits(&self) -> ReaderLimits {
        self.limits
    }

    /// The path given to [`BagReader::open`].
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `.mcap` files of the bag, in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The folder's `metadata.yaml`, if it has one.
    pub fn metadata(&self) -> Option<&MetadataFile> {
        self.metadata.as_ref()
    }

    /// Streams the messages that pass `filter`, file after file.
    pub fn messages(&self, filter: MessageFilter) -> Messages {
        Messages {
            files: self.files.clone().into(),
            next_file: 0,
            current: None,
            filter,
            limits: self.limits,
            out_of_order: 0,
            failed: false,
        }
    }
}

/// Iterator over the messages of a bag; see the module documentation for order and errors.
pub struct Messages {
    files: Arc<[PathBuf]>,
    next_file: usize,
    current: Option<FileMessages>,
    filter: MessageFilter,
    limits: ReaderLimits,
    out_of_order: u64,
    failed: bool,
}

impl Messages {
    /// Messages yielded with a log time earlier than a message before them.
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order + self.current.as_ref().map_or(0, |c| c.out_of_order)
    }

    /// Messages read from the file but not yet yielded (held for log-time ordering), and
    /// their payload bytes.
    pub fn buffered(&self) -> (usize, u64) {
        self.current
            .as_ref()
            .map_or((0, 0), |c| (c.pending.len(), c.pending_bytes))
    }

    /// Bytes read from the current file so far.
    pub fn bytes_read(&self) -> u64 {
        self.current.as_ref().map_or(0, |c| c.fed)
    }
}

impl Iterator for Messages {
    type Item = Result<BagMessage, BagError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            if self.current.is_none() {
                let path = self.files.get(self.next_file)?.clone();
                self.next_file += 1;
                match FileMessages::open(&path, self.limits) {
                    Ok(f) => self.current = Some(f),
                    Err(e) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                }
            }
            let cur = self.current.as_mut()?;
            match cur.next(&self.filter) {
                Some(Ok(m)) => return Some(Ok(m)),
                Some(Err(e)) => {
                    self.failed = true;
                    return Some(Err(e));
                }
                None => {
                    self.out_of_order += cur.out_of_order;
                    self.current = None;
                }
            }
        }
    }
}

/// Ordering key of buffered messages: log time, then arrival order.
struct Pending(u64, u64, BagMessage);
impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        (self.0, self.1) == (o.0, o.1)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (self.0, self.1).cmp(&(o.0, o.1))
    }
}

struct FileMessages {
    path: Arc<Path>,
    file: File,
    size: u64,
    fed: u64,
    reader: LinearReader,
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    pending: BinaryHeap<Reverse<Pending>>,
    /// Payload bytes in `pending`.
    pending_bytes: u64,
    arrivals: u64,
    limits: ReaderLimits,
    /// Records are being read from inside a chunk (not from the data section itself).
    in_chunk: bool,
    /// Buffered messages earlier than this log time can be yielded.
    watermark: u64,
    draining: bool,
    error: Option<BagError>,
    last_yielded: u64,
    out_of_order: u64,
}

impl FileMessages {
    fn open(path: &Path, limits: ReaderLimits) -> Result<Self, BagError> {
        let file = File::open(path).map_err(|e| BagError::io(path, e))?;
        let size = file.metadata().map_err(|e| BagError::io(path, e))?.len();
        // No record can be longer than the file, nor (compressed chunks included) than the
        // chunk cap: the reader buffers whole records.
        let record_limit = size.min(limits.max_chunk_bytes.saturating_add(RECORD_SLACK));
        let options = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(usize::try_from(record_limit).unwrap_or(usize::MAX));
        Ok(FileMessages {
            path: path.into(),
            file,
            size,
            fed: 0,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: BinaryHeap::new(),
            pending_bytes: 0,
            arrivals: 0,
            limits,
            in_chunk: false,
            watermark: 0,
            draining: false,
            error: None,
            last_yielded: 0,
            out_of_order: 0,
        })
    }

    fn corrupt(&self, why: impl std::fmt::Display) -> BagError {
        BagError::Corrupt {
            path: self.path.to_path_buf(),
            offset: self.fed,
            size: self.size,
            why: why.to_string(),
        }
    }

    fn pop_ready(&mut self) -> Option<BagMessage> {
        let ready = match self.pending.peek() {
            // Over budget (chunks whose time ranges all overlap), the earliest goes anyway.
            Some(Reverse(p)) => {
                self.draining
                    || p.0 < self.watermark
                    || self.pending_bytes > self.limits.max_chunk_bytes
            }
            None => false,
        };
        if !ready {
            return None;
        }
        let Reverse(Pending(t, _, msg)) = self.pending.pop()?;
        self.pending_bytes = self.pending_bytes.saturating_sub(msg.data.len() as u64);
        if t < self.last_yielded {
            self.out_of_order += 1;
        }
        self.last_yielded = self.last_yielded.max(t);
        Some(msg)
    }

    fn next(&mut self, filter: &MessageFilter) -> Option<Result<BagMessage, BagError>> {
        loop {
            if let Some(m) = self.pop_ready() {
                return Some(Ok(m));
            }
            if self.draining {
                return self.error.take().map(Err);
            }
            if let Err(e) = self.step(filter) {
                self.error = Some(e);
                self.draining = true;
            }
        }
    }

    /// Advances the underlying reader by one event.
    fn step(&mut self, filter: &MessageFilter) -> Result<(), BagError> {
        let event = match self.reader.next_event() {
            None => {
                self.draining = true;
                return Ok(());
            }
            Some(Err(mcap::McapError::RecordTooLarge { opcode, len })) => {
                return Err(self.corrupt(format!(
                    "record (opcode {opcode:02x}) of {len} bytes is over the limit of {} bytes (max_chunk_bytes)",
                    self.limits.max_chunk_bytes
                )))
            }
            Some(Err(e)) => return Err(self.corrupt(e)),
            Some(Ok(event)) => event,
        };
        match event {
            LinearReadEvent::ReadRequest(want) => {
                let buf = self.reader.insert(want.min(READ_BLOCK));
                let n = self
                    .file
                    .read(buf)
                    .map_err(|e| BagError::io(&*self.path, e))?;
                self.reader.notify_read(n);
                self.fed += n as u64;
                Ok(())
            }
            LinearReadEvent::Record { data, opcode } => {
                let parsed = mcap::parse_record(opcode, data).map(|r| r.into_owned());
                let record = parsed.map_err(|e| self.corrupt(e))?;
                self.handle(record, filter)
            }
        }
    }

    fn handle(&mut self, record: Record<'static>, filter: &MessageFilter) -> Result<(), BagError> {
        match record {
            Record::Chunk { header, data } => {
                self.watermark = self.watermark.max(header.message_start_time);
                if header.message_end_time < header.message_start_time {
                    return Err(self.corrupt("chunk ends before it starts"));
                }
                let body = self.decompress(&header, &data)?;
                drop(data);
                self.in_chunk = true;
                let r = self.handle_chunk_body(&body, filter);
                self.in_chunk = false;
                r
            }
            Record::Schema { header, data } => {
                let schema = mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data,
                };
                self.schemas.insert(schema.id, Arc::new(schema));
                Ok(())
            }
            Record::Channel(ch) => {
                let schema = if ch.schema_id == 0 {
                    None
                } else {
                    Some(self.schemas.get(&ch.schema_id).cloned().ok_or_else(|| {
                        self.corrupt(format!(
                            "channel {} refers to unknown schema {}",
                            ch.topic, ch.schema_id
                        ))
                    })?)
                };
                let info = ChannelInfo {
                    topic: ch.topic,
                    message_encoding: ch.message_encoding,
                    metadata: ch.metadata,
                    schema_name: schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                    schema_encoding: schema
                        .as_ref()
                        .map(|s| s.encoding.clone())
                        .unwrap_or_default(),
                    schema_data: schema.map(|s| s.data.to_vec()).unwrap_or_default(),
                };
                self.channels.insert(ch.id, Arc::new(info));
                Ok(())
            }
            Record::Message { header, data } => {
                let channel = self
                    .channels
                    .get(&header.channel_id)
                    .cloned()
                    .ok_or_else(|| {
                        self.corrupt(format!(
                            "message refers to unknown channel {}",
                            header.channel_id
                        ))
                    })?;
                if !self.in_chunk {
                    // Outside chunks there is no time range to wait for: file order rules,
                    // and everything earlier than this message is ready.
                    self.watermark = self.watermark.max(header.log_time);
                }
                if filter.time_ok(header.log_time) && filter.topic_ok(&channel.topic) {
                    let msg = BagMessage {
                        channel,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        sequence: header.sequence,
                        data: data.into_owned(),
                        file: self.path.clone(),
                    };
                    self.pending_bytes += msg.data.len() as u64;
                    self.pending
                        .push(Reverse(Pending(header.log_time, self.arrivals, msg)));
                    self.arrivals += 1;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    fn decompress(
        &self,
        header: &mcap::records::ChunkHeader,
        data: &[u8],
    ) -> Result<Vec<u8>, BagError> {
        let cap = self.limits.max_chunk_bytes;
        if header.uncompressed_size > cap {
            return Err(self.corrupt(format!(
                "chunk declares {} bytes uncompressed, over the limit of {cap} bytes (max_chunk_bytes)",
                header.uncompressed_size
            )));
        }
        let size = usize::try_from(header.uncompressed_size).map_err(|_| {
            self.corrupt(format!(
                "implausible chunk size {}",
                header.uncompressed_size
            ))
        })?;
        // Streaming decoders bounded by the declared size (itself within the cap): data that
        // decompresses to more than it declares stops one byte past the declaration.
        let mut body = Vec::with_capacity(size.min(64 << 20));
        let limit = size as u64 + 1;
        match header.compression.as_str() {
            "" => body.extend_from_slice(data),
            "zstd" => {
                zstd::stream::read::Decoder::new(data)
                    .and_then(|d| d.take(limit).read_to_end(&mut body))
                    .map_err(|e| self.corrupt(format!("zstd: {e}")))?;
            }
            "lz4" => {
                lz4::Decoder::new(data)
                    .and_then(|d| d.take(limit).read_to_end(&mut body))
                    .map_err(|e| self.corrupt(format!("lz4: {e}")))?;
            }
            other => return Err(self.corrupt(format!("unsupported chunk compression {other:?}"))),
        };
        if body.len() > size {
            return Err(self.corrupt(format!(
                "chunk decompresses to more than the {size} bytes its header declares"
            )));
        }
        if body.len() != size {
            return Err(self.corrupt(format!(
                "chunk decompressed to {} bytes, header says {size}",
                body.len()
            )));
        }
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(&body);
            if crc != header.uncompressed_crc {
                return Err(self.corrupt(format!(
                    "chunk CRC mismatch (stored {:08x}, computed {crc:08x})",
                    header.uncompressed_crc
                )));
            }
        }
        Ok(body)
    }

    fn handle_chunk_body(
        &mut self,
        mut body: &[u8],
        filter: &MessageFilter,
    ) -> Result<(), BagError> {
        while !body.is_empty() {
            if body.len() < 9 {
                return Err(self.corrupt("truncated record inside chunk"));
            }
            let opcode = body[0];
            let mut len_bytes = [0u8; 8];
            len_bytes.copy_from_slice(&body[1..9]);
            let len = u64::from_le_bytes(len_bytes);
            let len = usize::try_from(len)
                .ok()
                .filter(|&l| l <= body.len() - 9)
                .ok_or_else(|| self.corrupt("record inside chunk overruns the chunk"))?;
            let data = &body[9..9 + len];
            if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
                let record = mcap::parse_record(opcode, data)
                    .map_err(|e| self.corrupt(e))?
                    .into_owned();
                self.handle(record, filter)?;
            }
            body = &body[9 + len..];
        }
        Ok(())
    }
}
