//! Everything between the transport and the model (sans-io): validation, image+flow pairing,
//! the timeline (duplicates, late frames, jumps back, gaps), dt, and the model-size tensors.

use super::diagnostics::{Diagnostics, Reason};
use super::sync::{InputSync, Pair};
use defnet_flow::{DisFlow, DisOptions, FlowError, FlowStage, StageOutcome};
use defnet_model::preprocess::{flow_tensor, image_tensor};
use defnet_msgs::image::{Encoding, ImageError};
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use std::collections::VecDeque;
use std::time::Instant;
use tch::Tensor;

/// A validated frame at model size, ready for the model.
#[derive(Debug)]
pub struct Prepared {
    /// Stamp of frame t, nanoseconds.
    pub stamp_ns: i64,
    /// Measured frame period (median of recent stamp differences), nanoseconds.
    pub dt_ns: Option<i64>,
    /// The window must restart at this frame (first frame, gap, jump back, overflow).
    pub reset: bool,
    /// 3 x H x W in [0, 1].
    pub image: Tensor,
    /// 2 x H x W, model pixels.
    pub flow: Tensor,
    /// The camera's optical frame.
    pub frame_id: String,
    /// The camera's image size (width, height) and its intrinsics [fx, fy, cx, cy].
    pub camera_size: (u32, u32),
    pub camera_intrinsics: [f64; 4],
    /// When the message that completed this frame arrived.
    pub received: Instant,
}

/// Settings of the front end.
#[derive(Debug, Clone)]
pub struct FrontendOptions {
    /// Model input size.
    pub height: i64,
    pub width: i64,
    /// Frames spanned by the window.
    pub span: usize,
    pub sync_tolerance_ns: i64,
    pub max_pending: usize,
    /// A gap longer than `span * dt * gap_reset_factor` restarts the window.
    pub gap_reset_factor: f64,
    /// Largest image or flow accepted: width, height (pixels) and payload (bytes).
    pub max_image: (u32, u32, u64),
    /// Compute the flow from consecutive images with these settings instead of taking flow
    /// messages.
    pub builtin_flow: Option<DisOptions>,
    /// Keep each computed flow for [`Frontend::take_estimated_flow`] (to publish it).
    pub keep_estimated_flow: bool,
}

const DT_HISTORY: usize = 15;
/// Before dt is known, a jump back of more than this is a loop, not a late frame.
const DEFAULT_JUMP_NS: i64 = 1_000_000_000;
/// Longest frame period taken into dt, nanoseconds (10 s): a longer gap, even the first one,
/// restarts the window instead of stretching dt (and the target stamps t + k dt).
pub const MAX_DT_NS: i64 = 10_000_000_000;
/// Frames held while no camera_info has arrived: a driver's first camera_info may reach us
/// just after its first image and flow (DDS gives no order across topics).
pub const FRAMES_AWAITING_INFO: usize = 2;

/// The diagnostics reason of an image or flow that cannot be read.
fn image_reason(e: &ImageError) -> Reason {
    match e {
        ImageError::WrongEncoding { .. } | ImageError::UnknownEncoding(_) => Reason::WrongEncoding,
        _ => Reason::BadSize,
    }
}

/// The front end's state.
#[derive(Debug)]
pub struct Frontend {
    opts: FrontendOptions,
    sync: InputSync,
    camera_info: Option<CameraInfo>,
    /// Paired frames that came before any camera_info, oldest first.
    awaiting_info: VecDeque<(Pair, Instant)>,
    last_stamp: Option<i64>,
    diffs: VecDeque<i64>,
    /// The built-in flow, when `opts.builtin_flow` asks for it.
    flow_stage: Option<FlowStage>,
    estimated_flow: Option<Image>,
}

impl Frontend {
    /// Fails only if the built-in flow's estimator cannot be created.
    pub fn new(opts: FrontendOptions) -> Result<Self, FlowError> {
        let flow_stage = match opts.builtin_flow {
            Some(o) => Some(FlowStage::new(DisFlow::new(o)?)),
            None => None,
        };
        Ok(Frontend {
            sync: InputSync::new(opts.sync_tolerance_ns, opts.max_pending),
            opts,
            camera_info: None,
            awaiting_info: VecDeque::new(),
            last_stamp: None,
            diffs: VecDeque::new(),
            flow_stage,
            estimated_flow: None,
        })
    }

    /// Whether flow is computed here from the images (flow messages are then ignored).
    pub fn builtin_flow(&self) -> bool {
        self.flow_stage.is_some()
    }

    /// The flow computed for the latest image, once (with `keep_estimated_flow`).
    pub fn take_estimated_flow(&mut self) -> Option<Image> {
        self.estimated_flow.take()
    }

    /// The latest valid camera_info.
    pub fn camera_info(&self) -> Option<&CameraInfo> {
        self.camera_info.as_ref()
    }

    /// Takes a camera_info (the newest valid one wins); returns the frames held for it.
    pub fn camera_info_in(&mut self, info: CameraInfo, diag: &mut Diagnostics) -> Vec<Prepared> {
        let (w, h, _) = self.opts.max_image;
        if info.width > w || info.height > h {
            diag.count(
                Reason::TooLarge,
                format!(
                    "camera_info {}x{} dropped: over the limits {w}x{h}",
                    info.width, info.height
                ),
            );
            return Vec::new();
        }
        if let Err(e) = info.calibration() {
            diag.count(
                Reason::CameraInfoInvalid,
                format!("camera_info dropped, not a usable pinhole calibration: {e}"),
            );
            return Vec::new();
        }
        self.camera_info = Some(info);
        std::mem::take(&mut self.awaiting_info)
            .into_iter()
            .filter_map(|(pair, received)| self.accept(pair, received, diag))
            .collect()
    }

    /// Takes an image; returns a frame when it completes one.
    pub fn image_in(
        &mut self,
        image: Image,
        received: Instant,
        diag: &mut Diagnostics,
    ) -> Option<Prepared> {
        if !self.size_ok("image", &image, diag) {
            return None;
        }
        if self.flow_stage.is_some() {
            return self.image_with_builtin_flow(image, received, diag);
        }
        let pair = self.sync.push_image(image, diag)?;
        self.accept(pair, received, diag)
    }

    fn image_with_builtin_flow(
        &mut self,
        image: Image,
        received: Instant,
        diag: &mut Diagnostics,
    ) -> Option<Prepared> {
        let stamp_ns = image.header.stamp.as_nanos();
        // The same gap that restarts the window restarts the flow (jumps back alike).
        let max_gap = self
            .reset_gap_ns()
            .unwrap_or(DEFAULT_JUMP_NS)
            .min(MAX_DT_NS);
        let stage = self.flow_stage.as_mut()?;
        match stage.push(&image, max_gap) {
            Ok(StageOutcome::Flow(flow)) => {
                if self.opts.keep_estimated_flow {
                    self.estimated_flow = Some(flow.clone());
                }
                let pair = Pair {
                    stamp_ns,
                    image,
                    flow,
                };
                self.accept(pair, received, diag)
            }
            Ok(StageOutcome::Restart(r)) => {
                diag.count(
                    Reason::FlowRestart,
                    format!("image at {stamp_ns} ns gets no built-in flow: {r}"),
                );
                None
            }
            Err(FlowError::Image(e)) => {
                diag.count(
                    image_reason(&e),
                    format!("image at {stamp_ns} ns dropped: {e}"),
                );
                None
            }
            Err(e) => {
                diag.count(
                    Reason::FlowFailed,
                    format!("image at {stamp_ns} ns dropped: built-in flow failed: {e}"),
                );
                None
            }
        }
    }

    /// Whether `m` is within the size limits (counted as `too_large` if not).
    fn size_ok(&self, what: &str, m: &Image, diag: &mut Diagnostics) -> bool {
        let (w, h, bytes) = self.opts.max_image;
        if m.width <= w && m.height <= h && m.data.len() as u64 <= bytes {
            return true;
        }
        diag.count(
            Reason::TooLarge,
            format!(
                "{what} at {} ns dropped: {}x{} with {} bytes is over the limits {w}x{h}, {bytes} bytes",
                m.header.stamp.as_nanos(),
                m.width,
                m.height,
                m.data.len()
            ),
        );
        false
    }

    /// Takes a flow field; returns a frame when it completes one.
    pub fn flow_in(
        &mut self,
        flow: Image,
        received: Instant,
        diag: &mut Diagnostics,
    ) -> Option<Prepared> {
        if self.flow_stage.is_some() || !self.size_ok("flow", &flow, diag) {
            return None;
        }
        let pair = self.sync.push_flow(flow, diag)?;
        self.accept(pair, received, diag)
    }

    /// A stamp gap longer than this restarts the window: its span times `gap_reset_factor`,
    /// nanoseconds; `None` until dt is known.
    fn reset_gap_ns(&self) -> Option<i64> {
        self.dt_ns()
            .map(|dt| (dt as f64 * self.opts.span as f64 * self.opts.gap_reset_factor) as i64)
    }

    /// Current frame period estimate, nanoseconds.
    pub fn dt_ns(&self) -> Option<i64> {
        if self.diffs.is_empty() {
            return None;
        }
        let mut d: Vec<i64> = self.diffs.iter().copied().collect();
        d.sort_unstable();
        Some(d[d.len() / 2])
    }

    fn accept(
        &mut self,
        pair: Pair,
        received: Instant,
        diag: &mut Diagnostics,
    ) -> Option<Prepared> {
        let Some(info) = &self.camera_info else {
            self.awaiting_info.push_back((pair, received));
            while self.awaiting_info.len() > FRAMES_AWAITING_INFO {
                if let Some((old, _)) = self.awaiting_info.pop_front() {
                    diag.count(
                        Reason::CameraInfoMissing,
                        format!(
                            "frame at {} ns dropped: no camera_info received yet",
                            old.stamp_ns
                        ),
                    );
                }
            }
            return None;
        };
        let Pair {
            stamp_ns,
            image,
            flow,
        } = pair;
        let what = image_reason;
        use Encoding::*;
        if let Err(e) = image.layout_as(&[Rgb8, Bgr8, Mono8]) {
            diag.count(what(&e), format!("image at {stamp_ns} ns dropped: {e}"));
            return None;
        }
        if let Err(e) = flow.layout_as(&[F32C2]) {
            diag.count(what(&e), format!("flow at {stamp_ns} ns dropped: {e}"));
            return None;
        }
        // Flow at another size (flow nodes often work at half size) is resampled with its
        // vectors rescaled; only another aspect ratio (a crop) cannot be placed.
        let expected_h = image.height as f64 * flow.width as f64 / image.width as f64;
        if (flow.height as f64 - expected_h).abs() > 1.0 {
            diag.count(
                Reason::ResolutionMismatch,
                format!(
                    "frame at {stamp_ns} ns dropped: image {}x{} but flow {}x{}, another aspect ratio",
                    image.width, image.height, flow.width, flow.height
                ),
            );
            return None;
        }
        if (image.width, image.height) != (info.width, info.height) {
            diag.count(
                Reason::CameraInfoMismatch,
                format!(
                    "frame at {stamp_ns} ns dropped: image {}x{} but camera_info {}x{}",
                    image.width, image.height, info.width, info.height
                ),
            );
            return None;
        }
        let (fx, fy, cx, cy) = info.intrinsics();
        let camera_intrinsics = [fx, fy, cx, cy];
        let reset = self.timeline(stamp_ns, diag)?;
        let (h, w) = (self.opts.height, self.opts.width);
        // Layouts were checked above, so these conversions cannot fail on size or encoding.
        let image_t = match image_tensor(&image, h, w) {
            Ok(t) => t,
            Err(e) => {
                diag.count(what(&e), format!("image at {stamp_ns} ns dropped: {e}"));
                return None;
            }
        };
        let (flow_t, nonfinite) = match flow_tensor(&flow, h, w) {
            Ok(t) => t,
            Err(e) => {
                diag.count(what(&e), format!("flow at {stamp_ns} ns dropped: {e}"));
                return None;
            }
        };
        if nonfinite > 0 {
            diag.count(
                Reason::FlowNonFinite,
                format!("flow at {stamp_ns} ns has {nonfinite} NaN/Inf vectors, read as zero"),
            );
        }
        diag.frame_in();
        Some(Prepared {
            stamp_ns,
            dt_ns: self.dt_ns(),
            reset,
            image: image_t,
            flow: flow_t,
            frame_id: image.header.frame_id.clone(),
            camera_size: (image.width, image.height),
            camera_intrinsics,
            received,
        })
    }

    /// Places `stamp` on the timeline: `Some(reset)` to use the frame, `None` to drop it.
    fn timeline(&mut self, stamp: i64, diag: &mut Diagnostics) -> Option<bool> {
        let span_ns = self.reset_gap_ns();
        let Some(last) = self.last_stamp else {
            self.last_stamp = Some(stamp);
            return Some(true);
        };
        if stamp == last {
            diag.count(
                Reason::DuplicateStamp,
                format!("frame at {stamp} ns dropped: stamp already processed"),
            );
            return None;
        }
        if stamp < last {
            if last.saturating_sub(stamp) > span_ns.unwrap_or(DEFAULT_JUMP_NS) {
                diag.count(
                    Reason::TimeJumpBack,
                    format!(
                        "time jumped back {:.3} s (bag loop?): window restarts",
                        last.saturating_sub(stamp) as f64 * 1e-9
                    ),
                );
                self.last_stamp = Some(stamp);
                self.sync.clear();
                return Some(true);
            }
            diag.count(
                Reason::OutOfOrder,
                format!(
                    "frame at {stamp} ns dropped: {:.3} s older than the newest",
                    last.saturating_sub(stamp) as f64 * 1e-9
                ),
            );
            return None;
        }
        self.last_stamp = Some(stamp);
        // Stamps are ROS times (|t| < 2^31 s), so the difference cannot overflow; saturate
        // anyway.
        let gap = stamp.saturating_sub(last);
        if span_ns.is_some_and(|s| gap > s) || gap > MAX_DT_NS {
            diag.count(
                Reason::GapReset,
                format!(
                    "gap of {:.3} s is longer than the window: window restarts",
                    gap as f64 * 1e-9
                ),
            );
            return Some(true);
        }
        self.diffs.push_back(gap);
        while self.diffs.len() > DT_HISTORY {
            self.diffs.pop_front();
        }
        Some(false)
    }
}
