//! The node's pipeline, transport-free: messages in, forecasts out. The live node feeds it from
//! DDS (model on its own thread), `defnet replay` from a bag (synchronously, deterministic).
//!
//! transport -> [`frontend`] (validate, pair, timeline) -> [`backend`] (model, scale) ->
//! [`outputs`] (messages) ; [`diagnostics`] counts everything dropped on the way.

pub mod backend;
pub mod diagnostics;
pub mod frontend;
pub mod outputs;
pub mod params;
pub mod queue;
pub mod supervisor;
pub mod sync;

use anyhow::{bail, Context, Result};
use backend::{Backend, Scaling};
use defnet_model::forecaster::Forecaster;
use defnet_model::weights::WeightSet;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use diagnostics::{Diagnostics, Reason};
use frontend::{Frontend, FrontendOptions};
use outputs::ForecastOutput;
use params::{DeviceParam, NodeParams, ScaleParam};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;
use tch::Device;

/// One decoded input message.
#[derive(Debug, Clone)]
pub enum Input {
    Image(Image),
    Flow(Image),
    CameraInfo(Box<CameraInfo>),
}

/// The device `p` asks for.
pub fn device_of(p: &NodeParams) -> Result<Device> {
    Ok(match p.device {
        DeviceParam::Cpu => Device::Cpu,
        DeviceParam::Auto => Device::cuda_if_available(),
        DeviceParam::Cuda => {
            if !tch::Cuda::is_available() {
                bail!("device cuda requested but CUDA is not available (build with --features cuda after .ci/setup --gpu, or use device auto/cpu)");
            }
            Device::Cuda(0)
        }
    })
}

/// Identifies the weights of horizon `k`: preset, size, horizon and a CRC32 of the Oracle's
/// and the forecaster's weights and configs (a sky threshold set with `defnet weights
/// set-sky-threshold` changes what is published, so it changes the id too; the training
/// options beside the config do not).
pub fn model_id(weights: &WeightSet, k: usize, forecaster: &Forecaster) -> Result<String> {
    let mut h = crc32fast::Hasher::new();
    for f in [weights.oracle(), weights.forecaster(k)] {
        h.update(&f.weights()?);
        h.update(&serde_json::to_vec(&f.checkpoint()?.config)?);
    }
    let c = &forecaster.config;
    Ok(format!(
        "defnet-{:?}-{}x{}-k{k}-{:08x}",
        c.preset,
        c.width,
        c.height,
        h.finalize()
    )
    .to_lowercase())
}

/// Loads the weights `p` names and builds the model side.
pub fn load_backend(p: &NodeParams) -> Result<Backend> {
    let device = device_of(p)?;
    if p.cpu_threads > 0 {
        // Process-wide in libtorch: the node runs one model, so this is its setting.
        tch::set_num_threads(i32::try_from(p.cpu_threads).unwrap_or(i32::MAX));
    }
    let weights = p.weight_set();
    let mut forecaster = Forecaster::load(&weights, &p.horizons, device, p.precision)
        .with_context(|| format!("loading weights from {weights}"))?;
    // Not built yet: /tf into the pipeline. Such weights would load and publish nothing.
    if forecaster.reads_ego_motion() {
        bail!(
            "{weights}: the forecasters read the ego-motion (trained with --ego-motion), which \
             the node does not take yet (it has no /tf input), so they would publish nothing; \
             use weights trained without --ego-motion (`defnet eval` scores them)"
        );
    }
    forecaster.set_mirror_tta(p.mirror_tta);
    let (w0, s0) = (forecaster.config.window, forecaster.config.stride);
    let window = if p.window == 0 { w0 } else { p.window };
    let stride = if p.stride == 0 { s0 } else { p.stride };
    if (window, stride) != (w0, s0) {
        tracing::warn!(
            "window {window} stride {stride} differs from the weights' {w0}/{s0}: forecasts may degrade"
        );
        forecaster.set_window(window, stride);
    }
    let learned = weights.oracle().checkpoint()?.options.pose_source
        == defnet_model::train::PoseSource::Learned;
    let scaling = match p.scale_mode {
        // Odometry-trained weights (all shipped ones) are metric; learned-pose weights are
        // made metric by the camera height.
        ScaleParam::Auto if learned => Scaling::CameraHeight(p.camera_height_m),
        ScaleParam::Auto | ScaleParam::Odometry => Scaling::Odometry,
        ScaleParam::Relative => Scaling::Relative,
        ScaleParam::CameraHeight => Scaling::CameraHeight(p.camera_height_m),
    };
    let mut ids = BTreeMap::new();
    for &k in &p.horizons {
        ids.insert(k, Arc::from(model_id(&weights, k, &forecaster)?));
    }
    tracing::info!(
        device = ?device,
        precision = ?p.precision,
        horizons = ?p.horizons,
        "model loaded from {weights}"
    );
    Ok(Backend::new(forecaster, p.output_resolution, scaling, ids))
}

/// The front end that suits `backend`.
pub fn frontend_for(p: &NodeParams, backend: &Backend) -> Result<Frontend> {
    let c = &backend.forecaster.config;
    let front = Frontend::new(FrontendOptions {
        height: c.height,
        width: c.width,
        span: backend.span(),
        sync_tolerance_ns: (p.sync_tolerance_ms * 1e6) as i64,
        max_pending: p.max_pending,
        gap_reset_factor: p.gap_reset_factor,
        max_image: (
            p.limits.max_image_width,
            p.limits.max_image_height,
            p.limits.max_image_bytes,
        ),
        builtin_flow: p.flow.builtin(),
        keep_estimated_flow: p.flow.publish,
    })
    .context("creating the built-in optical flow (OpenCV DIS)")?;
    Ok(front)
}

/// Front end, model and counters in one synchronous pipeline: every frame is forecast.
pub struct Pipeline {
    pub front: Frontend,
    pub back: Backend,
    pub diag: Diagnostics,
}

impl Pipeline {
    pub fn new(p: &NodeParams) -> Result<Self> {
        let back = load_backend(p)?;
        Ok(Pipeline {
            front: frontend_for(p, &back)?,
            back,
            diag: Diagnostics::new(),
        })
    }

    /// Feeds one message; returns the forecasts it completes.
    pub fn handle(&mut self, input: Input, received: Instant) -> Vec<ForecastOutput> {
        let frames = match input {
            Input::CameraInfo(info) => self.front.camera_info_in(*info, &mut self.diag),
            Input::Image(m) => self
                .front
                .image_in(m, received, &mut self.diag)
                .into_iter()
                .collect(),
            Input::Flow(m) => self
                .front
                .flow_in(m, received, &mut self.diag)
                .into_iter()
                .collect(),
        };
        let mut out = Vec::new();
        for frame in frames {
            let done = self.back.process(&frame, true);
            for (reason, detail) in done.dropped {
                self.diag.count(reason, detail);
            }
            for _ in &done.outputs {
                self.diag
                    .forecast_out(frame.received.elapsed().as_secs_f64());
            }
            out.extend(done.outputs);
        }
        out
    }

    /// The flow the built-in estimator computed for the latest image (with `flow.publish`).
    pub fn take_estimated_flow(&mut self) -> Option<Image> {
        self.front.take_estimated_flow()
    }

    /// Counts a message of `topic` that could not be decoded.
    pub fn malformed(&mut self, topic: &str, error: impl std::fmt::Display) {
        self.diag.count(
            Reason::MalformedCdr,
            format!("message on {topic} dropped: {error}"),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defnet_model::forecaster::Precision;
    use defnet_model::weights::write_sky_threshold;

    #[test]
    fn the_model_id_follows_the_weights_and_their_sky_thresholds() {
        let builtin = WeightSet::Builtin;
        let forecaster = Forecaster::load(&builtin, &[5], Device::Cpu, Precision::F32).unwrap();
        let shipped = model_id(&builtin, 5, &forecaster).unwrap();
        assert!(shipped.starts_with("defnet-tiny-128x64-k5-"), "{shipped}");
        assert_ne!(shipped, model_id(&builtin, 10, &forecaster).unwrap());
        // A copy of the set has the same id; a threshold set on it changes the id.
        let dir = tempfile::tempdir().unwrap();
        // The built-in set is compiled from the repository's models/.
        let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../models");
        for name in ["oracle", "defnet_k5", "defnet_k10"] {
            for ext in ["safetensors", "json"] {
                let f = format!("{name}.{ext}");
                std::fs::copy(models.join(&f), dir.path().join(&f)).unwrap();
            }
        }
        let copy = WeightSet::Folder(dir.path().to_path_buf());
        assert_eq!(model_id(&copy, 5, &forecaster).unwrap(), shipped);
        write_sky_threshold(dir.path(), "defnet_k5", 3.5).unwrap();
        let moved = model_id(&copy, 5, &forecaster).unwrap();
        assert_ne!(moved, shipped);
        write_sky_threshold(dir.path(), "defnet_k5", 3.0).unwrap();
        assert_eq!(
            model_id(&copy, 5, &forecaster).unwrap(),
            shipped,
            "3 is the shipped k5 threshold"
        );
    }
}
