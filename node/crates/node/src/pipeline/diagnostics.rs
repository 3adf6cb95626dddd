//! What the node counts and reports on `/diagnostics`: input and output rates, latency
//! percentiles, and every dropped or repaired input with its reason.

use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use defnet_msgs::std_msgs::Header;
use std::collections::BTreeMap;

/// Why an input was dropped, skipped or repaired. The names are the diagnostics keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Reason {
    /// A message whose CDR could not be decoded.
    MalformedCdr,
    /// Image not rgb8/bgr8/mono8, or flow not 32FC2.
    WrongEncoding,
    /// step, width, height and data length disagree.
    BadSize,
    /// Image and flow of one stamp have different aspect ratios (another size alone is
    /// resampled).
    ResolutionMismatch,
    /// Frames before the first camera_info.
    CameraInfoMissing,
    /// camera_info size differs from the image's.
    CameraInfoMismatch,
    /// camera_info that is no usable pinhole calibration: empty size, a non-finite entry of
    /// K, or fx/fy <= 0 (dropped; the previous calibration stays).
    CameraInfoInvalid,
    /// Flow with NaN or Inf vectors (read as zero motion; the frame is used).
    FlowNonFinite,
    /// A frame whose stamp was already processed.
    DuplicateStamp,
    /// A frame older than the newest one, arriving late.
    OutOfOrder,
    /// Stamps jumped backwards (a bag loop): the window restarts.
    TimeJumpBack,
    /// A stamp gap longer than the window: the window restarts.
    GapReset,
    /// An image or a flow whose partner never came.
    Unpaired,
    /// Frames dropped because the model's queue was full (the window restarts).
    QueueOverflow,
    /// Frames encoded but not forecast because the model fell behind.
    SkippedBehind,
    /// Camera-height scaling found no ground plane; the forecast is not published.
    NoGroundPlane,
    /// An image, flow or camera_info over the size limits (`limits.*`).
    TooLarge,
    /// The model thread failed (a panic); its batch of frames is lost.
    ModelFailure,
    /// Messages not recorded because the recorder's queue was over its byte budget.
    RecordDropped,
    /// Built-in flow: an image with no usable predecessor (the first one, a size change, a
    /// gap longer than the window, a stamp not newer than the last); it gets no flow and
    /// starts the stream anew.
    FlowRestart,
    /// Built-in flow: the estimator failed on an image (it is dropped, the stream restarts).
    FlowFailed,
    /// A DDS write that failed: with reliable outputs, a reliable reader `qos.depth` samples
    /// behind fills the writer's send window, and the write fails at once rather than
    /// stalling the model thread (the sample goes to no DDS reader; iceoryx2 still has it).
    PublishFailed,
}

impl Reason {
    pub const ALL: [Reason; 22] = [
        Reason::MalformedCdr,
        Reason::WrongEncoding,
        Reason::BadSize,
        Reason::ResolutionMismatch,
        Reason::CameraInfoMissing,
        Reason::CameraInfoMismatch,
        Reason::CameraInfoInvalid,
        Reason::FlowNonFinite,
        Reason::DuplicateStamp,
        Reason::OutOfOrder,
        Reason::TimeJumpBack,
        Reason::GapReset,
        Reason::Unpaired,
        Reason::QueueOverflow,
        Reason::SkippedBehind,
        Reason::NoGroundPlane,
        Reason::TooLarge,
        Reason::ModelFailure,
        Reason::RecordDropped,
        Reason::FlowRestart,
        Reason::FlowFailed,
        Reason::PublishFailed,
    ];

    /// The diagnostics key.
    pub fn key(self) -> &'static str {
        match self {
            Reason::MalformedCdr => "malformed_cdr",
            Reason::WrongEncoding => "wrong_encoding",
            Reason::BadSize => "bad_size",
            Reason::ResolutionMismatch => "resolution_mismatch",
            Reason::CameraInfoMissing => "camera_info_missing",
            Reason::CameraInfoMismatch => "camera_info_mismatch",
            Reason::CameraInfoInvalid => "camera_info_invalid",
            Reason::FlowNonFinite => "flow_nonfinite",
            Reason::DuplicateStamp => "duplicate_stamp",
            Reason::OutOfOrder => "out_of_order",
            Reason::TimeJumpBack => "time_jump_back",
            Reason::GapReset => "gap_reset",
            Reason::Unpaired => "unpaired",
            Reason::QueueOverflow => "queue_overflow",
            Reason::SkippedBehind => "skipped_behind",
            Reason::NoGroundPlane => "no_ground_plane",
            Reason::TooLarge => "too_large",
            Reason::ModelFailure => "model_failure",
            Reason::RecordDropped => "record_dropped",
            Reason::FlowRestart => "flow_restart",
            Reason::FlowFailed => "flow_failed",
            Reason::PublishFailed => "publish_failed",
        }
    }

    /// Whether the input was lost (as opposed to repaired or expected).
    pub fn is_loss(self) -> bool {
        !matches!(self, Reason::FlowNonFinite | Reason::FlowRestart)
    }
}

/// Counters and the current period's samples.
#[derive(Debug, Clone)]
pub struct Diagnostics {
    /// Totals since start.
    pub counts: BTreeMap<Reason, u64>,
    /// Paired frames accepted, total.
    pub frames_in: u64,
    /// Forecasts made (one per horizon and frame), total.
    pub forecasts_out: u64,
    period_counts: BTreeMap<Reason, u64>,
    period_frames: u64,
    period_forecasts: u64,
    /// Latencies of the period, seconds: from receipt of the completing input to output.
    period_latency: Vec<f64>,
    /// Every latency since start, seconds (kept for summaries; bounded).
    all_latency: Vec<f64>,
    /// Last reason text per reason, for the status message.
    last_detail: BTreeMap<Reason, String>,
    /// A model failure in this period: the next report is an ERROR.
    failure: Option<String>,
}

/// Latency percentiles, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub count: usize,
}

impl Percentiles {
    /// Nearest-rank percentiles of `samples`.
    pub fn of(samples: &[f64]) -> Self {
        if samples.is_empty() {
            return Percentiles::default();
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
        Percentiles {
            p50: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            max: s[s.len() - 1],
            count: s.len(),
        }
    }
}

const MAX_KEPT_LATENCIES: usize = 1 << 20;

impl Default for Diagnostics {
    fn default() -> Self {
        Self::new()
    }
}

impl Diagnostics {
    pub fn new() -> Self {
        Diagnostics {
            counts: Reason::ALL.iter().map(|r| (*r, 0)).collect(),
            frames_in: 0,
            forecasts_out: 0,
            period_counts: BTreeMap::new(),
            period_frames: 0,
            period_forecasts: 0,
            period_latency: Vec::new(),
            all_latency: Vec::new(),
            last_detail: BTreeMap::new(),
            failure: None,
        }
    }

    /// The model failed: logged at ERROR now, counted, and the next report is an ERROR.
    pub fn model_failed(&mut self, detail: impl Into<String>) {
        let detail = detail.into();
        tracing::error!(reason = Reason::ModelFailure.key(), "{detail}");
        *self.counts.entry(Reason::ModelFailure).or_default() += 1;
        *self.period_counts.entry(Reason::ModelFailure).or_default() += 1;
        self.last_detail
            .insert(Reason::ModelFailure, detail.clone());
        self.failure = Some(detail);
    }

    /// Raises the total under `reason` to `total` (for counters kept elsewhere, such as
    /// the recorder's drops), counting the difference.
    pub fn count_up_to(&mut self, reason: Reason, total: u64, detail: &str) {
        let now = self.get(reason);
        if total > now {
            let n = total - now;
            *self.counts.entry(reason).or_default() = total;
            *self.period_counts.entry(reason).or_default() += n;
            tracing::warn!(reason = reason.key(), count = total, "{detail}");
            self.last_detail.insert(reason, detail.to_string());
        }
    }

    /// Counts one input under `reason` and logs `detail` (rate-limited to powers of two, so a
    /// stream of bad input does not flood the log).
    pub fn count(&mut self, reason: Reason, detail: impl Into<String>) {
        let n = self.counts.entry(reason).or_default();
        *n += 1;
        *self.period_counts.entry(reason).or_default() += 1;
        let detail = detail.into();
        if n.is_power_of_two() {
            if reason.is_loss() {
                tracing::warn!(reason = reason.key(), count = *n, "{detail}");
            } else {
                tracing::info!(reason = reason.key(), count = *n, "{detail}");
            }
        }
        self.last_detail.insert(reason, detail);
    }

    /// Total under `reason`.
    pub fn get(&self, reason: Reason) -> u64 {
        self.counts.get(&reason).copied().unwrap_or(0)
    }

    pub fn frame_in(&mut self) {
        self.frames_in += 1;
        self.period_frames += 1;
    }

    /// A forecast left the pipeline `latency_s` after its last input arrived.
    pub fn forecast_out(&mut self, latency_s: f64) {
        self.forecasts_out += 1;
        self.period_forecasts += 1;
        self.period_latency.push(latency_s);
        if self.all_latency.len() < MAX_KEPT_LATENCIES {
            self.all_latency.push(latency_s);
        }
    }

    /// Latency percentiles since start.
    pub fn latency_total(&self) -> Percentiles {
        Percentiles::of(&self.all_latency)
    }

    /// The status of the period of `period_s` seconds that ends now, stamped `stamp`; starts
    /// a new period.
    pub fn report(&mut self, stamp: Time, period_s: f64, hardware_id: &str) -> DiagnosticArray {
        let lat = Percentiles::of(&self.period_latency);
        let ms = |s: f64| format!("{:.2}", s * 1e3);
        let mut values = vec![
            kv(
                "input_rate_hz",
                format!("{:.2}", self.period_frames as f64 / period_s),
            ),
            kv(
                "output_rate_hz",
                format!("{:.2}", self.period_forecasts as f64 / period_s),
            ),
            kv("latency_p50_ms", ms(lat.p50)),
            kv("latency_p90_ms", ms(lat.p90)),
            kv("latency_p99_ms", ms(lat.p99)),
            kv("latency_max_ms", ms(lat.max)),
            kv("frames_in", self.frames_in.to_string()),
            kv("forecasts_out", self.forecasts_out.to_string()),
        ];
        values.extend(self.counts.iter().map(|(r, n)| kv(r.key(), n.to_string())));
        let grew: Vec<String> = self
            .period_counts
            .iter()
            .filter(|(r, n)| r.is_loss() && **n > 0)
            .map(|(r, n)| {
                let detail = self.last_detail.get(r).map(String::as_str).unwrap_or("");
                format!("{} +{n} ({detail})", r.key())
            })
            .collect();
        let (level, message) = if let Some(f) = self.failure.take() {
            (DiagnosticStatus::ERROR, format!("model failed: {f}"))
        } else if grew.is_empty() {
            (DiagnosticStatus::OK, "ok".to_string())
        } else {
            (DiagnosticStatus::WARN, grew.join("; "))
        };
        self.period_counts.clear();
        self.period_frames = 0;
        self.period_forecasts = 0;
        self.period_latency.clear();
        DiagnosticArray {
            header: Header {
                stamp,
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level,
                name: "defnet: depth forecast pipeline".into(),
                message,
                hardware_id: hardware_id.into(),
                values,
            }],
        }
    }
}

fn kv(key: &str, value: String) -> KeyValue {
    KeyValue {
        key: key.into(),
        value,
    }
}
