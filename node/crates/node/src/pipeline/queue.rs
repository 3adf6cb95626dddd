//! The bounded hand-over between the transport and the model thread, and the policy when the
//! model falls behind: every queued frame is encoded (so windows stay exact), only the newest
//! is forecast, and the skipped ones are counted. Memory is bounded by the queue's length.

use super::backend::{Backend, Processed};
use super::diagnostics::{Diagnostics, Reason};
use super::frontend::Prepared;
use std::collections::VecDeque;

/// Frames waiting for the model.
#[derive(Debug)]
pub struct FrameQueue {
    frames: VecDeque<Prepared>,
    max: usize,
    /// Frames were dropped: the next one taken must restart the window.
    broken: bool,
}

impl FrameQueue {
    pub fn new(max: usize) -> Self {
        FrameQueue {
            frames: VecDeque::new(),
            max: max.max(1),
            broken: false,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Adds a frame; beyond the bound the oldest is dropped, counted, and the window
    /// restarts at the next frame taken.
    pub fn push(&mut self, frame: Prepared, diag: &mut Diagnostics) {
        self.frames.push_back(frame);
        while self.frames.len() > self.max {
            if let Some(old) = self.frames.pop_front() {
                self.broken = true;
                diag.count(
                    Reason::QueueOverflow,
                    format!(
                        "frame at {} ns dropped: model queue full ({})",
                        old.stamp_ns, self.max
                    ),
                );
            }
        }
    }

    /// Everything queued, oldest first, the first marked as a restart if frames were lost.
    pub fn take(&mut self) -> Vec<Prepared> {
        let mut frames: Vec<Prepared> = self.frames.drain(..).collect();
        if std::mem::take(&mut self.broken) {
            if let Some(f) = frames.first_mut() {
                f.reset = true;
            }
        }
        frames
    }
}

/// Runs a batch taken from the queue: encodes all, forecasts the newest, counts the others
/// as skipped (when a window was complete for them).
pub fn process_batch(
    backend: &mut Backend,
    frames: Vec<Prepared>,
    diag: &mut dyn FnMut(Reason, String),
) -> Processed {
    let n = frames.len();
    let mut all = Processed::default();
    for (i, frame) in frames.into_iter().enumerate() {
        let newest = i + 1 == n;
        if !newest && backend.forecaster.ready() && !frame.reset {
            diag(
                Reason::SkippedBehind,
                format!(
                    "frame at {} ns encoded but not forecast: model behind by {} frames",
                    frame.stamp_ns,
                    n - 1 - i
                ),
            );
        }
        let done = backend.process(&frame, newest);
        all.outputs.extend(done.outputs);
        all.dropped.extend(done.dropped);
    }
    all
}
