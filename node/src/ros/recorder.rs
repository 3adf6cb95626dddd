//! `--record`: a thread that owns the output bag and writes whatever the node sends it, and
//! finalises the bag (summary, metadata) when the node stops, so an interrupted run still
//! leaves a readable bag.

use crate::bag::{BagWriter, QosProfile, TopicId};
use anyhow::{Context, Result};
use defnet_msgs::{MessageType, RosMessage};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

struct Record {
    topic: String,
    ty: &'static MessageType,
    qos: QosProfile,
    log_ns: u64,
    cdr: Vec<u8>,
}

/// Sends messages to the recording thread; cheap to clone.
#[derive(Clone)]
pub struct RecordSender {
    tx: SyncSender<Record>,
}

impl RecordSender {
    /// Queues `msg` for `topic`, logged at `log_ns`. Never blocks: when the disk falls far
    /// behind, the message is dropped and logged.
    pub fn send<M: RosMessage>(&self, topic: &str, qos: QosProfile, log_ns: u64, msg: &M) {
        let cdr = match msg.to_cdr() {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("not recording a message on {topic}: {e}");
                return;
            }
        };
        let r = Record {
            topic: topic.to_string(),
            ty: M::TYPE,
            qos,
            log_ns,
            cdr,
        };
        match self.tx.try_send(r) {
            Ok(()) => {}
            Err(TrySendError::Full(r)) => {
                tracing::warn!("recorder behind: a message on {} not recorded", r.topic)
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
}

/// The recording thread.
pub struct Recorder {
    sender: Option<RecordSender>,
    thread: Option<JoinHandle<Result<u64>>>,
    path: PathBuf,
}

impl Recorder {
    /// Creates the bag at `path` and starts the thread.
    pub fn start(path: &Path) -> Result<Self> {
        let writer =
            BagWriter::create(path).with_context(|| format!("creating {}", path.display()))?;
        let (tx, rx) = sync_channel(1024);
        let thread = std::thread::Builder::new()
            .name("defnet-recorder".into())
            .spawn(move || write_all(writer, rx))?;
        Ok(Recorder {
            sender: Some(RecordSender { tx }),
            thread: Some(thread),
            path: path.to_path_buf(),
        })
    }

    pub fn sender(&self) -> Option<RecordSender> {
        self.sender.clone()
    }

    /// Stops taking messages, writes what is queued and finalises the bag. Every other
    /// [`RecordSender`] must have been dropped.
    pub fn finish(mut self) -> Result<u64> {
        self.sender = None;
        let n = match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| anyhow::anyhow!("recorder thread panicked"))??,
            None => 0,
        };
        tracing::info!(messages = n, "recording finalised: {}", self.path.display());
        Ok(n)
    }
}

fn write_all(mut w: BagWriter, rx: Receiver<Record>) -> Result<u64> {
    let mut ids: HashMap<String, TopicId> = HashMap::new();
    while let Ok(r) = rx.recv() {
        let id = match ids.get(&r.topic) {
            Some(id) => *id,
            None => {
                let id = w.add_topic(&r.topic, r.ty, r.qos)?;
                ids.insert(r.topic.clone(), id);
                id
            }
        };
        if let Err(e) = w.write_cdr(id, r.log_ns, r.log_ns, &r.cdr) {
            tracing::error!("recording: {e}");
        }
    }
    let n = w.message_count();
    w.finish()?;
    Ok(n)
}
