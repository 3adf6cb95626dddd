//! `--record`: a thread that owns the output bag and writes whatever the node sends it, and
//! finalises the bag (summary, metadata) when the node stops, so an interrupted run still
//! leaves a readable bag. The queue to it is bounded by bytes (`record.max_queue_bytes`):
//! when the disk falls behind, new messages are dropped and counted; senders never block.

use anyhow::{Context, Result};
use defnet_bag::{BagWriter, QosProfile, TopicId};
use defnet_msgs::{MessageType, RosMessage};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;

struct Record {
    topic: String,
    ty: &'static MessageType,
    qos: QosProfile,
    log_ns: u64,
    cdr: Vec<u8>,
}

/// Bytes in flight to the recording thread, and what did not fit.
#[derive(Debug, Default)]
struct Budget {
    /// Serialised bytes queued and not yet written.
    queued: AtomicU64,
    /// Messages dropped because the queue was over budget, total.
    dropped: AtomicU64,
    /// The budget, bytes.
    max: u64,
}

/// Sends messages to the recording thread; cheap to clone.
#[derive(Clone)]
pub struct RecordSender {
    tx: Sender<Record>,
    budget: Arc<Budget>,
}

impl RecordSender {
    /// Queues `msg` for `topic`, logged at `log_ns`; `false` when it was not queued. Never
    /// blocks: when the queued bytes would exceed the budget, the message is dropped and
    /// counted ([`RecordSender::dropped`]).
    pub fn send<M: RosMessage>(&self, topic: &str, qos: QosProfile, log_ns: u64, msg: &M) -> bool {
        let cdr = match msg.to_cdr() {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("not recording a message on {topic}: {e}");
                return false;
            }
        };
        let len = cdr.len() as u64;
        let b = &self.budget;
        // Reserve the bytes first, so that concurrent senders cannot overshoot together.
        let before = b.queued.fetch_add(len, Ordering::SeqCst);
        if before.saturating_add(len) > b.max {
            b.queued.fetch_sub(len, Ordering::SeqCst);
            let n = b.dropped.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    dropped = n,
                    "recorder behind ({before} bytes queued, budget {}): a message on {topic} not recorded",
                    b.max
                );
            }
            return false;
        }
        let r = Record {
            topic: topic.to_string(),
            ty: M::TYPE,
            qos,
            log_ns,
            cdr,
        };
        if self.tx.send(r).is_err() {
            // The recorder has stopped.
            b.queued.fetch_sub(len, Ordering::SeqCst);
            return false;
        }
        true
    }

    /// Messages not recorded because the queue was over its byte budget, total.
    pub fn dropped(&self) -> u64 {
        self.budget.dropped.load(Ordering::Relaxed)
    }

    /// Serialised bytes queued for the disk now.
    pub fn queued_bytes(&self) -> u64 {
        self.budget.queued.load(Ordering::SeqCst)
    }
}

/// A sender with a budget of `max_bytes` and the receiving end (for the thread, or a test).
fn queue(max_bytes: u64) -> (RecordSender, Receiver<Record>, Arc<Budget>) {
    let (tx, rx) = channel();
    let budget = Arc::new(Budget {
        max: max_bytes,
        ..Budget::default()
    });
    (
        RecordSender {
            tx,
            budget: budget.clone(),
        },
        rx,
        budget,
    )
}

/// The recording thread.
pub struct Recorder {
    sender: Option<RecordSender>,
    thread: Option<JoinHandle<Result<u64>>>,
    path: PathBuf,
}

impl Recorder {
    /// Creates the bag at `path` and starts the thread; at most `max_queue_bytes` of
    /// serialised messages wait for it.
    pub fn start(path: &Path, max_queue_bytes: u64) -> Result<Self> {
        let writer =
            BagWriter::create(path).with_context(|| format!("creating {}", path.display()))?;
        let (sender, rx, budget) = queue(max_queue_bytes);
        let thread = std::thread::Builder::new()
            .name("defnet-recorder".into())
            .spawn(move || write_all(writer, rx, &budget))?;
        Ok(Recorder {
            sender: Some(sender),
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

fn write_all(mut w: BagWriter, rx: Receiver<Record>, budget: &Budget) -> Result<u64> {
    let mut ids: HashMap<String, TopicId> = HashMap::new();
    while let Ok(r) = rx.recv() {
        budget
            .queued
            .fetch_sub(r.cdr.len() as u64, Ordering::SeqCst);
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

#[cfg(test)]
mod tests {
    use super::*;
    use defnet_msgs::sensor_msgs::Image;

    fn image(bytes: usize) -> Image {
        Image {
            data: vec![0; bytes],
            ..Image::default()
        }
    }

    #[test]
    fn the_queue_is_bounded_by_bytes_and_counts_drops_without_blocking() {
        // Nothing drains the queue: a disk that stopped. 1 MiB budget, ~100 KB messages.
        let (tx, rx, _) = queue(1 << 20);
        let msg = image(100_000);
        let len = msg.to_cdr().unwrap().len() as u64;
        let t = std::time::Instant::now();
        let sent: Vec<bool> = (0..50)
            .map(|i| {
                tx.send(
                    defnet_msgs::topics::IMAGE,
                    QosProfile::sensor_data(),
                    i,
                    &msg,
                )
            })
            .collect();
        assert!(t.elapsed().as_secs() < 5, "a sender blocked");
        let fit = ((1u64 << 20) / len) as usize;
        assert_eq!(sent.iter().filter(|s| **s).count(), fit);
        assert!(sent[..fit].iter().all(|s| *s) && sent[fit..].iter().all(|s| !*s));
        assert_eq!(tx.dropped(), (50 - fit) as u64);
        assert!(tx.queued_bytes() <= 1 << 20);
        // Once the writer takes one, there is room for one more.
        let r = rx.recv().unwrap();
        tx.budget
            .queued
            .fetch_sub(r.cdr.len() as u64, Ordering::SeqCst);
        assert!(tx.send(
            defnet_msgs::topics::IMAGE,
            QosProfile::sensor_data(),
            99,
            &msg
        ));
        assert!(!tx.send(
            defnet_msgs::topics::IMAGE,
            QosProfile::sensor_data(),
            100,
            &msg
        ));
        assert_eq!(tx.dropped(), (51 - fit) as u64);
        // A big message alone over the budget is dropped, small ones still go.
        let (tx, _rx, _) = queue(1000);
        assert!(!tx.send("/a", QosProfile::sensor_data(), 0, &image(2000)));
        assert!(tx.send("/a", QosProfile::sensor_data(), 0, &image(10)));
    }

    #[test]
    fn a_recording_under_budget_keeps_every_message() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.mcap");
        let rec = Recorder::start(&path, 1 << 20).unwrap();
        let tx = rec.sender().unwrap();
        for i in 0..20 {
            assert!(tx.send("/a", QosProfile::sensor_data(), i, &image(1000)));
        }
        assert_eq!(tx.dropped(), 0);
        drop(tx);
        assert_eq!(rec.finish().unwrap(), 20);
    }
}
