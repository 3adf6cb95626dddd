//! `defnet bag info`: what `ros2 bag info` prints, from the MCAP summary when it is intact,
//! otherwise by scanning every message.

use super::{BagError, BagReader, MessageFilter, ROSBAG2_METADATA_RECORD};
use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Per-topic summary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub name: String,
    /// ROS type name, `sensor_msgs/msg/Image`.
    pub type_name: String,
    pub serialization_format: String,
    pub count: u64,
}

/// Summary of a bag, as `ros2 bag info` shows it.
#[derive(Debug, Clone)]
pub struct BagInfo {
    pub path: PathBuf,
    /// Files and their sizes in bytes.
    pub files: Vec<(PathBuf, u64)>,
    pub storage_id: String,
    pub ros_distro: String,
    /// Chunk compression formats in use (`zstd`, `lz4`; empty name for uncompressed chunks).
    pub compression: BTreeSet<String>,
    pub message_count: u64,
    /// Log time of the first and last message, nanoseconds since the epoch.
    pub start_ns: u64,
    pub end_ns: u64,
    /// Sorted by topic name.
    pub topics: Vec<TopicInfo>,
    /// Files whose summary was missing or damaged, so that they were scanned.
    pub scanned: Vec<PathBuf>,
}

struct FileSummary {
    message_count: u64,
    start: u64,
    end: u64,
    topics: BTreeMap<String, TopicInfo>,
    compression: BTreeSet<String>,
    ros_distro: Option<String>,
}

impl BagInfo {
    /// Reads the summary of a bag file or folder. Fails on a damaged file only if scanning
    /// cannot read it either.
    pub fn read(path: impl AsRef<Path>) -> Result<Self, BagError> {
        let bag = BagReader::open(path.as_ref())?;
        let mut info = BagInfo {
            path: bag.path().to_path_buf(),
            files: Vec::new(),
            storage_id: "mcap".into(),
            ros_distro: bag
                .metadata()
                .map(|m| m.rosbag2_bagfile_information.ros_distro.clone())
                .unwrap_or_default(),
            compression: BTreeSet::new(),
            message_count: 0,
            start_ns: u64::MAX,
            end_ns: 0,
            topics: Vec::new(),
            scanned: Vec::new(),
        };
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        for file in bag.files() {
            let size = std::fs::metadata(file)
                .map_err(|e| BagError::io(file, e))?
                .len();
            info.files.push((file.clone(), size));
            let summary = match read_summary(file, size) {
                Some(s) => s,
                None => {
                    info.scanned.push(file.clone());
                    scan(file)?
                }
            };
            if summary.message_count > 0 {
                info.start_ns = info.start_ns.min(summary.start);
                info.end_ns = info.end_ns.max(summary.end);
            }
            info.message_count += summary.message_count;
            info.compression.extend(summary.compression);
            if info.ros_distro.is_empty() {
                info.ros_distro = summary.ros_distro.unwrap_or_default();
            }
            for (name, t) in summary.topics {
                topics
                    .entry(name)
                    .and_modify(|e| e.count += t.count)
                    .or_insert(t);
            }
        }
        if info.message_count == 0 {
            info.start_ns = 0;
        }
        info.topics = topics.into_values().collect();
        Ok(info)
    }

    /// Bag duration (last minus first log time), nanoseconds.
    pub fn duration_ns(&self) -> u64 {
        self.end_ns.saturating_sub(self.start_ns)
    }

    /// Total size of the bag's files, bytes.
    pub fn size(&self) -> u64 {
        self.files.iter().map(|(_, s)| s).sum()
    }
}

/// Summary from the file's summary section; `None` when it is absent or fails its CRC.
fn read_summary(path: &Path, size: u64) -> Option<FileSummary> {
    let mut file = File::open(path).ok()?;
    if !summary_crc_ok(&mut file, size)? {
        return None;
    }
    let mut reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(size));
    while let Some(event) = reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file.read(reader.insert(n)).ok()?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => reader.notify_seeked(file.seek(to).ok()?),
        }
    }
    let summary = reader.finish()?;
    let stats = summary.stats.as_ref()?;
    let mut topics = BTreeMap::new();
    for (id, ch) in &summary.channels {
        let t = topics.entry(ch.topic.clone()).or_insert_with(|| TopicInfo {
            name: ch.topic.clone(),
            type_name: ch
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            serialization_format: ch.message_encoding.clone(),
            count: 0,
        });
        t.count += stats.channel_message_counts.get(id).copied().unwrap_or(0);
    }
    let ros_distro = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == ROSBAG2_METADATA_RECORD)
        .and_then(|m| read_metadata_record(&mut file, m.offset, m.length, size))
        .and_then(|m| m.get("ros_distro").cloned());
    Some(FileSummary {
        message_count: stats.message_count,
        start: stats.message_start_time,
        end: stats.message_end_time,
        topics,
        compression: summary
            .chunk_indexes
            .iter()
            .map(|c| c.compression.clone())
            .collect(),
        ros_distro,
    })
}

/// Checks the footer's summary CRC; `None` when the file has no summary or no valid footer.
fn summary_crc_ok(file: &mut File, size: u64) -> Option<bool> {
    // Footer record: opcode, length, summary_start, summary_offset_start, summary_crc; then magic.
    const FOOTER: u64 = 1 + 8 + 8 + 8 + 4 + 8;
    if size < FOOTER + 8 {
        return None;
    }
    let mut footer = [0u8; FOOTER as usize];
    file.seek(SeekFrom::Start(size - FOOTER)).ok()?;
    file.read_exact(&mut footer).ok()?;
    let u64_at = |i: usize| u64::from_le_bytes(footer[i..i + 8].try_into().unwrap_or([0; 8]));
    let summary_start = u64_at(9);
    let crc = u32::from_le_bytes(footer[25..29].try_into().unwrap_or([0; 4]));
    if footer[0] != mcap::records::op::FOOTER
        || summary_start == 0
        || summary_start >= size - FOOTER
    {
        return None;
    }
    if crc == 0 {
        return Some(true);
    }
    // The CRC covers the summary section and the footer up to its CRC field.
    let covered = size - 8 - 4 - summary_start;
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    let mut hasher = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut left = covered;
    while left > 0 {
        let n = left.min(buf.len() as u64) as usize;
        file.read_exact(&mut buf[..n]).ok()?;
        hasher.update(&buf[..n]);
        left -= n as u64;
    }
    Some(hasher.finalize() == crc)
}

fn read_metadata_record(
    file: &mut File,
    offset: u64,
    length: u64,
    size: u64,
) -> Option<BTreeMap<String, String>> {
    if offset.checked_add(length)? > size || length < 9 {
        return None;
    }
    let mut buf = vec![0u8; length as usize];
    file.seek(SeekFrom::Start(offset)).ok()?;
    file.read_exact(&mut buf).ok()?;
    match mcap::parse_record(buf[0], &buf[9..]).ok()? {
        mcap::records::Record::Metadata(m) => Some(m.metadata),
        _ => None,
    }
}

/// Summary by reading every message (for files without an intact summary).
fn scan(path: &Path) -> Result<FileSummary, BagError> {
    let bag = BagReader::open(path)?;
    let mut s = FileSummary {
        message_count: 0,
        start: u64::MAX,
        end: 0,
        topics: BTreeMap::new(),
        compression: BTreeSet::new(),
        ros_distro: None,
    };
    for msg in bag.messages(MessageFilter::all()) {
        let msg = msg?;
        s.message_count += 1;
        s.start = s.start.min(msg.log_time);
        s.end = s.end.max(msg.log_time);
        let t = s
            .topics
            .entry(msg.channel.topic.clone())
            .or_insert_with(|| TopicInfo {
                name: msg.channel.topic.clone(),
                type_name: msg.channel.schema_name.clone(),
                serialization_format: msg.channel.message_encoding.clone(),
                count: 0,
            });
        t.count += 1;
    }
    Ok(s)
}

/// Bytes in binary units (`6.3 MiB`), as `ros2 bag info` prints sizes.
pub fn human_size(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut unit = 0;
    while v >= 1024.0 && unit < UNITS.len() - 1 {
        v /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

fn stamp(ns: u64) -> String {
    let secs = (ns / 1_000_000_000) as i64;
    let nanos = (ns % 1_000_000_000) as u32;
    let date = chrono::DateTime::from_timestamp(secs, nanos)
        .map(|d| d.format("%b %e %Y %H:%M:%S%.9f UTC").to_string())
        .unwrap_or_else(|| "?".into());
    format!("{date} ({secs}.{nanos:09})")
}

impl fmt::Display for BagInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let label = |f: &mut fmt::Formatter<'_>, l: &str| write!(f, "{:<19}", format!("{l}:"));
        let names: Vec<String> = self
            .files
            .iter()
            .map(|(p, _)| {
                p.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            })
            .collect();
        label(f, "Files")?;
        writeln!(f, "{}", names.join(&format!("\n{:19}", "")))?;
        label(f, "Bag size")?;
        writeln!(f, "{}", human_size(self.size()))?;
        label(f, "Storage id")?;
        writeln!(f, "{}", self.storage_id)?;
        label(f, "ROS Distro")?;
        writeln!(
            f,
            "{}",
            if self.ros_distro.is_empty() {
                "unknown"
            } else {
                &self.ros_distro
            }
        )?;
        label(f, "Compression")?;
        let comp: Vec<&str> = self
            .compression
            .iter()
            .map(|c| if c.is_empty() { "none" } else { c })
            .collect();
        writeln!(
            f,
            "{} (MCAP chunks)",
            if comp.is_empty() {
                "none".into()
            } else {
                comp.join(", ")
            }
        )?;
        let d = self.duration_ns();
        label(f, "Duration")?;
        writeln!(f, "{}.{:09}s", d / 1_000_000_000, d % 1_000_000_000)?;
        label(f, "Start")?;
        writeln!(f, "{}", stamp(self.start_ns))?;
        label(f, "End")?;
        writeln!(f, "{}", stamp(self.end_ns))?;
        label(f, "Messages")?;
        writeln!(f, "{}", self.message_count)?;
        label(f, "Topic information")?;
        if self.topics.is_empty() {
            writeln!(f)?;
        }
        for (i, t) in self.topics.iter().enumerate() {
            if i > 0 {
                write!(f, "{:19}", "")?;
            }
            writeln!(
                f,
                "Topic: {} | Type: {} | Count: {} | Serialization Format: {}",
                t.name, t.type_name, t.count, t.serialization_format
            )?;
        }
        if !self.scanned.is_empty() {
            label(f, "Note")?;
            writeln!(
                f,
                "summary missing or damaged in {} file(s); counts come from a full scan",
                self.scanned.len()
            )?;
        }
        Ok(())
    }
}
