//! The model side of the pipeline: the streaming forecaster, output resizing and scaling.

use super::diagnostics::Reason;
use super::frontend::Prepared;
use super::outputs::ForecastOutput;
use super::params::OutputResolution;
use defnet_model::forecaster::Forecaster;
use defnet_model::preprocess::rescale_intrinsics;
use defnet_model::scale::camera_height_scale;
use defnet_msgs::defnet_msgs::ScaleMode;
use std::collections::BTreeMap;
use std::sync::Arc;
use tch::{Device, Kind};

/// How outputs are scaled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scaling {
    /// Raw output, labelled relative.
    Relative,
    /// Raw output of odometry-trained weights: metres.
    Odometry,
    /// Rescaled so the ground plane lies this many metres below the camera.
    CameraHeight(f64),
}

impl Scaling {
    pub fn mode(self) -> ScaleMode {
        match self {
            Scaling::Relative => ScaleMode::Relative,
            Scaling::Odometry => ScaleMode::MetricOdometry,
            Scaling::CameraHeight(_) => ScaleMode::MetricCameraHeight,
        }
    }
}

/// What one frame gave.
#[derive(Debug, Default)]
pub struct Processed {
    pub outputs: Vec<ForecastOutput>,
    /// Forecasts made but not published, with why.
    pub dropped: Vec<(Reason, String)>,
}

/// The model and what it needs to turn forecasts into outputs.
pub struct Backend {
    pub forecaster: Forecaster,
    resolution: OutputResolution,
    scaling: Scaling,
    model_ids: BTreeMap<usize, Arc<str>>,
    sequence: BTreeMap<usize, u64>,
    /// Frames processed since this backend was built.
    frames: u64,
    /// Fault injection for tests: panic when processing this frame (1-based).
    panic_at_frame: Option<u64>,
}

impl Backend {
    /// `model_ids`: the id published with each horizon's forecasts.
    pub fn new(
        forecaster: Forecaster,
        resolution: OutputResolution,
        scaling: Scaling,
        model_ids: BTreeMap<usize, Arc<str>>,
    ) -> Self {
        Backend {
            forecaster,
            resolution,
            scaling,
            model_ids,
            sequence: BTreeMap::new(),
            frames: 0,
            panic_at_frame: None,
        }
    }

    /// Testing only: the `n`-th frame processed from now on (1-based) panics, as a libtorch
    /// error would; `None` disarms it.
    #[doc(hidden)]
    pub fn inject_panic_at_frame(&mut self, n: Option<u64>) {
        self.frames = 0;
        self.panic_at_frame = n;
    }

    /// Continues the output sequence numbers of `old` (a backend this one replaces).
    pub fn continue_sequences(&mut self, old: &Backend) {
        self.sequence = old.sequence.clone();
    }

    /// Frames the window spans.
    pub fn span(&self) -> usize {
        self.forecaster.config.span()
    }

    /// Encodes `frame` and, if `forecast`, forecasts every horizon from the window ending at
    /// it. Frames with `reset` restart the window. Forecasts that could not be published
    /// come back as reasons, for the caller's diagnostics.
    pub fn process(&mut self, frame: &Prepared, forecast: bool) -> Processed {
        self.frames += 1;
        if self.panic_at_frame == Some(self.frames) {
            panic!("injected model failure at frame {}", self.frames);
        }
        let mut dropped = Vec::new();
        let outputs = self.forecasts(frame, forecast, &mut dropped);
        Processed { outputs, dropped }
    }

    fn forecasts(
        &mut self,
        frame: &Prepared,
        forecast: bool,
        dropped: &mut Vec<(Reason, String)>,
    ) -> Vec<ForecastOutput> {
        if frame.reset {
            self.forecaster.reset();
        }
        self.forecaster.observe(&frame.image, &frame.flow);
        if !forecast {
            return Vec::new();
        }
        let Some(dt_ns) = frame.dt_ns else {
            return Vec::new();
        };
        let cfg = &self.forecaster.config;
        let (min_depth, max_depth) = (cfg.min_depth as f32, cfg.max_depth as f32);
        let far_depth = cfg.far_depth;
        let (mh, mw) = (cfg.height, cfg.width);
        let (w, h) = match self.resolution {
            OutputResolution::Model => (mw as u32, mh as u32),
            OutputResolution::Camera => frame.camera_size,
        };
        let intrinsics = rescale_intrinsics(frame.camera_intrinsics, frame.camera_size, (w, h));
        let mut out = Vec::new();
        for f in self.forecaster.forecast_latest() {
            let mut depth = f.depth.to_device(Device::Cpu).to_kind(Kind::Float);
            if (w as i64, h as i64) != (mw, mh) {
                depth = depth
                    .view([1, 1, mh, mw])
                    .upsample_bilinear2d([h as i64, w as i64], false, None, None)
                    .view([h as i64, w as i64]);
            }
            let mut depth = depth.contiguous();
            let mut scale = 1.0;
            if let Scaling::CameraHeight(metres) = self.scaling {
                let n = w as usize * h as usize;
                let mut v = vec![0f32; n];
                depth.copy_data(&mut v, n);
                match camera_height_scale(&v, w as usize, h as usize, intrinsics, metres) {
                    Some(s) => {
                        depth *= s;
                        scale = s;
                    }
                    None => {
                        dropped.push((
                            Reason::NoGroundPlane,
                            format!(
                                "k={} forecast at {} ns not published: no ground plane found",
                                f.k, frame.stamp_ns
                            ),
                        ));
                        continue;
                    }
                }
            }
            // Beyond the range the depth net resolves: +inf (sky, far facades), in metres,
            // so after any rescaling, and the sky head's sky whatever the scale. Relative
            // depth has no metric range to cut.
            if self.scaling != Scaling::Relative {
                let cut = defnet_model::nets::RangeCut {
                    far: far_depth,
                    scale,
                    sky_head: f.sky_head,
                };
                depth = cut.apply(&depth);
            }
            let seq = self.sequence.entry(f.k).or_default();
            *seq += 1;
            out.push(ForecastOutput {
                k: f.k,
                source_stamp_ns: frame.stamp_ns,
                dt_ns,
                depth,
                width: w,
                height: h,
                intrinsics,
                scale_mode: self.scaling.mode(),
                frame_id: frame.frame_id.clone(),
                sequence: *seq,
                model_id: self
                    .model_ids
                    .get(&f.k)
                    .cloned()
                    .unwrap_or_else(|| "".into()),
                min_depth,
                max_depth,
                received: frame.received,
            });
        }
        out
    }
}
