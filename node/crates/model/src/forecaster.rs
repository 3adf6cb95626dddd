//! The inference API for the node: one preprocessed frame at a time, each frame encoded once
//! (RGB and flow features kept in a ring buffer), forecasts for every horizon as soon as a
//! window is complete.

use super::config::ModelConfig;
use super::cpu::CpuInfo;
use super::data::{ego_motion_of, mirror_flow, mirror_pose};
use super::eval::load_forecaster_on;
use super::nets::{logit_to_depth, normalise, DeFNet, DeFNetOutput, Oracle};
use super::train::load_oracle_on;
use super::weights::WeightSet;
use anyhow::{bail, Result};
use nalgebra::Isometry3;
use std::collections::VecDeque;
use tch::{nn, Device, Kind, Tensor};

/// Numeric precision of inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    F32,
    /// CUDA only.
    F16,
    Bf16,
}

impl Precision {
    pub fn kind(self) -> Kind {
        match self {
            Precision::F32 => Kind::Float,
            Precision::F16 => Kind::Half,
            Precision::Bf16 => Kind::BFloat16,
        }
    }
}

/// A forecast for one horizon.
#[derive(Debug)]
pub struct Forecast {
    /// Horizon in frames.
    pub k: usize,
    /// Depth in metres along the optical axis, H x W at model resolution (f32, CPU); the
    /// network's units for learned-pose weights. Not yet cut to the range
    /// ([`crate::nets::RangeCut`]).
    pub depth: Tensor,
    /// Whether a sky head decided which pixels are sky (at the disparity's far end).
    pub sky_head: bool,
}

struct Head {
    k: usize,
    net: DeFNet,
    _vs: nn::VarStore,
}

/// One frame as one pass of the networks sees it.
struct Cached {
    /// The normalised image (the decoders' image skip).
    image: Tensor,
    rgb: Vec<Tensor>,
    /// Per head, its flow features.
    flow: Vec<Vec<Tensor>>,
    /// The same frame mirrored, with [`Forecaster::set_mirror_tta`].
    mirrored: Option<Box<Cached>>,
    /// The camera's pose `T_world_camera` (mirrored with the frame), for heads that read the
    /// ego-motion.
    pose: Option<Isometry3<f64>>,
}

/// Streaming depth forecaster over a shared Oracle encoder and one DeFNet head per horizon.
pub struct Forecaster {
    pub config: ModelConfig,
    pub device: Device,
    pub precision: Precision,
    oracle: Oracle,
    _oracle_vs: nn::VarStore,
    heads: Vec<Head>,
    cache: VecDeque<Cached>,
    mirror_tta: bool,
}

impl Forecaster {
    /// Loads the Oracle and the forecaster of each of `horizons` from `weights`.
    pub fn load(
        weights: &WeightSet,
        horizons: &[usize],
        device: Device,
        precision: Precision,
    ) -> Result<Self> {
        check_precision(device, precision)?;
        let (ovs, oracle, config) = load_oracle_on(weights.oracle(), device)?;
        let mut heads = Vec::new();
        for &k in horizons {
            let file = weights.forecaster(k);
            let (vs, net, cfg) = load_forecaster_on(&file, device)?;
            if (cfg.height, cfg.width) != (config.height, config.width) {
                bail!(
                    "{file} was trained for {}x{}, the oracle for {}x{}",
                    cfg.width,
                    cfg.height,
                    config.width,
                    config.height
                );
            }
            if cfg.sky_residual && !config.sky_head {
                bail!("{file} corrects the Oracle's sky, but the oracle has no sky head");
            }
            heads.push(Head { k, net, _vs: vs });
        }
        Ok(Self::assemble(
            config, device, precision, oracle, ovs, heads,
        ))
    }

    /// A forecaster with freshly initialised (untrained) weights, e.g. for benchmarks at sizes
    /// without shipped weights.
    pub fn untrained(
        config: &ModelConfig,
        horizons: &[usize],
        device: Device,
        precision: Precision,
    ) -> Result<Self> {
        check_precision(device, precision)?;
        let ovs = nn::VarStore::new(device);
        let oracle = Oracle::new(&ovs.root(), config);
        let heads = horizons
            .iter()
            .map(|&k| {
                let vs = nn::VarStore::new(device);
                let net = DeFNet::new(
                    &vs.root(),
                    &ModelConfig {
                        horizon: k,
                        ..config.clone()
                    },
                    true,
                );
                Head { k, net, _vs: vs }
            })
            .collect();
        Ok(Self::assemble(
            config.clone(),
            device,
            precision,
            oracle,
            ovs,
            heads,
        ))
    }

    fn assemble(
        config: ModelConfig,
        device: Device,
        precision: Precision,
        oracle: Oracle,
        mut ovs: nn::VarStore,
        mut heads: Vec<Head>,
    ) -> Self {
        cast(&mut ovs, precision);
        for h in &mut heads {
            cast(&mut h._vs, precision);
        }
        Forecaster {
            config,
            device,
            precision,
            oracle,
            _oracle_vs: ovs,
            heads,
            cache: VecDeque::new(),
            mirror_tta: false,
        }
    }

    /// Test-time mirror averaging: every frame is also encoded mirrored (image and flow flipped
    /// left to right), each head forecasts both, and the published logits are the mean of the two,
    /// flipped back ([`mirror_average`]). Twice the compute; better depth for weights trained with
    /// `--mirror` (models/EXPERIMENTS.md: "Mirror averaging"). Clears the cache.
    pub fn set_mirror_tta(&mut self, on: bool) {
        self.mirror_tta = on;
        self.cache.clear();
    }

    /// Whether forecasts average over the mirror.
    pub fn mirror_tta(&self) -> bool {
        self.mirror_tta
    }

    /// Horizons served, frames.
    pub fn horizons(&self) -> Vec<usize> {
        self.heads.iter().map(|h| h.k).collect()
    }

    /// Forgets past frames (after a gap or a jump back in time).
    pub fn reset(&mut self) {
        self.cache.clear();
    }

    fn prepare(&self, x: &Tensor) -> Tensor {
        x.to_device(self.device)
            .to_kind(self.precision.kind())
            .unsqueeze(0)
    }

    fn encode(&self, image: &Tensor, flow: &Tensor, pose: Option<Isometry3<f64>>) -> Cached {
        let image = normalise(&self.prepare(image));
        let f = self.prepare(flow);
        let mirrored = self.mirror_tta.then(|| {
            Box::new(self.encode_pass(
                image.flip([-1]),
                &mirror_flow(&f),
                pose.as_ref().map(mirror_pose),
            ))
        });
        Cached {
            mirrored,
            ..self.encode_pass(image, &f, pose)
        }
    }

    fn encode_pass(&self, image: Tensor, flow: &Tensor, pose: Option<Isometry3<f64>>) -> Cached {
        let rgb = self.oracle.encoder.forward(&image);
        Cached {
            image,
            rgb,
            flow: self.heads.iter().map(|h| h.net.encode_flow(flow)).collect(),
            mirrored: None,
            pose,
        }
    }

    /// Whether a head reads the ego-motion ([`ModelConfig::ego_motion`]): frames then need
    /// their camera pose ([`Forecaster::observe_posed`]), or that head makes no forecast.
    pub fn reads_ego_motion(&self) -> bool {
        self.heads.iter().any(|h| h.net.reads_ego_motion())
    }

    fn forecast(&self, frames: &[&Cached]) -> Vec<Forecast> {
        let mirrored: Option<Vec<&Cached>> = frames
            .iter()
            .map(|c| c.mirrored.as_deref())
            .collect::<Option<Vec<_>>>()
            .filter(|m| !m.is_empty());
        let outs = self.forecast_pass(frames);
        let outs_m = mirrored.map(|m| self.forecast_pass(&m));
        outs.into_iter()
            .enumerate()
            .filter_map(|(i, out)| {
                let out = out?;
                let published = match outs_m.as_ref().map(|m| m[i].as_ref()) {
                    Some(Some(m)) => out.published_logit_mirror_averaged(m),
                    Some(None) => return None,
                    None => out.published_logit(),
                };
                let depth = logit_to_depth(
                    &published.to_kind(Kind::Float),
                    self.config.min_depth,
                    self.config.max_depth,
                );
                Some(Forecast {
                    k: self.heads[i].k,
                    depth: depth.squeeze_dim(0).squeeze_dim(0).to_device(Device::Cpu),
                    sky_head: self.heads[i].net.depth_decoder.has_sky_head(),
                })
            })
            .collect()
    }

    /// Every head's output for one pass (the frames as given, or all mirrored); `None` for a
    /// head that reads the ego-motion when a frame has no pose.
    fn forecast_pass(&self, frames: &[&Cached]) -> Vec<Option<DeFNetOutput>> {
        let (h, w) = (self.config.height, self.config.width);
        // No window, no forecast (both callers pass a full one).
        let Some(last) = frames.last() else {
            return Vec::new();
        };
        let latest = &last.image;
        // The Oracle's sky of frame t, once for every head that corrects it.
        let sky_t = self
            .heads
            .iter()
            .any(|h| h.net.depth_decoder.sky_residual())
            .then(|| {
                self.oracle
                    .decoder
                    .forward_parts(&last.rgb, latest, None, Some(None))
                    .1
            })
            .flatten();
        self.heads
            .iter()
            .enumerate()
            .map(|(i, head)| {
                let rgb: Vec<Vec<Tensor>> = frames
                    .iter()
                    .map(|c| c.rgb.iter().map(|t| t.shallow_clone()).collect())
                    .collect();
                let flow: Vec<Vec<Tensor>> = frames
                    .iter()
                    .map(|c| c.flow[i].iter().map(|t| t.shallow_clone()).collect())
                    .collect();
                let ego = if head.net.reads_ego_motion() {
                    let poses: Vec<Isometry3<f64>> =
                        frames.iter().map(|c| c.pose).collect::<Option<_>>()?;
                    Some(
                        ego_motion_of(&poses)
                            .unsqueeze(0)
                            .to_device(self.device)
                            .to_kind(self.precision.kind()),
                    )
                } else {
                    None
                };
                Some(head.net.forward_with_ego(
                    &rgb,
                    &flow,
                    (latest, sky_t.as_ref()),
                    ego.as_ref(),
                    h,
                    w,
                ))
            })
            .collect()
    }

    /// Adds frame t (image 3 x H x W in [0, 1], flow 2 x H x W in pixels, both at model
    /// resolution) and returns the forecasts once the window (t-9, t-6, t-3, t) is complete.
    pub fn push(&mut self, image: &Tensor, flow: &Tensor) -> Vec<Forecast> {
        self.observe(image, flow);
        self.forecast_latest()
    }

    /// Encodes frame t into the cache without forecasting (when the caller is behind and
    /// only wants the newest window forecast).
    pub fn observe(&mut self, image: &Tensor, flow: &Tensor) {
        self.observe_posed(image, flow, None)
    }

    /// [`Forecaster::observe`] with the camera's pose `T_world_camera` at frame t (from
    /// `/tf`; metres), which heads that read the ego-motion need.
    pub fn observe_posed(&mut self, image: &Tensor, flow: &Tensor, pose: Option<Isometry3<f64>>) {
        tch::no_grad(|| {
            let c = self.encode(image, flow, pose);
            self.cache.push_back(c);
            while self.cache.len() > self.config.span() {
                self.cache.pop_front();
            }
        })
    }

    /// Whether the cache holds a complete window.
    pub fn ready(&self) -> bool {
        self.cache.len() >= self.config.span()
    }

    /// Forecasts from the window ending at the newest observed frame; empty until the window
    /// is complete.
    pub fn forecast_latest(&self) -> Vec<Forecast> {
        if !self.ready() {
            return Vec::new();
        }
        tch::no_grad(|| {
            let first = self.cache.len() - self.config.span();
            let frames: Vec<&Cached> = (0..self.config.window)
                .map(|i| &self.cache[first + i * self.config.stride])
                .collect();
            self.forecast(&frames)
        })
    }

    /// Uses another window length or stride than the weights were trained with (e.g. stride
    /// 6 for a camera at twice the training frame rate). Clears the cache.
    pub fn set_window(&mut self, window: usize, stride: usize) {
        self.config.window = window.max(1);
        self.config.stride = stride.max(1);
        self.cache.clear();
    }

    /// Forecasts from a full window (oldest first) without the cache: every frame encoded anew
    /// (without poses: heads that read the ego-motion make no forecast here).
    pub fn forecast_window(&self, frames: &[(Tensor, Tensor)]) -> Vec<Forecast> {
        tch::no_grad(|| {
            let encoded: Vec<Cached> = frames
                .iter()
                .map(|(i, f)| self.encode(i, f, None))
                .collect();
            self.forecast(&encoded.iter().collect::<Vec<_>>())
        })
    }
}

fn check_precision(device: Device, precision: Precision) -> Result<()> {
    if precision == Precision::F16 && !device.is_cuda() {
        bail!("f16 inference needs CUDA (use f32 or bf16 on the CPU)");
    }
    if precision == Precision::Bf16 && !device.is_cuda() {
        let cpu = CpuInfo::here();
        // Not an error: the forecasts are right, only slow, and a benchmark may want the row.
        if cpu.native_bf16 == Some(false) {
            tracing::warn!(
                cpu = %cpu.model,
                "bf16 on a CPU without native bf16 (none of {}): libtorch emulates it, tens of \
                 times slower than f32; use precision f32 here",
                crate::cpu::BF16_FLAGS.join(", ")
            );
        }
    }
    Ok(())
}

fn cast(vs: &mut nn::VarStore, precision: Precision) {
    match precision {
        Precision::F32 => {}
        Precision::F16 => vs.half(),
        Precision::Bf16 => vs.bfloat16(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The largest gap between a depth map (H x W) and its mirror image, metres.
    fn asymmetry(depth: &Tensor) -> f64 {
        (depth - depth.flip([-1])).abs().max().double_value(&[])
    }

    #[test]
    fn mirror_averaging_makes_the_forecast_of_a_mirror_symmetric_drive_symmetric() {
        tch::manual_seed(11);
        let cfg = ModelConfig::tiny(0);
        let opts = (Kind::Float, Device::Cpu);
        // A drive that is its own mirror image: images and flow symmetric about the centre.
        let window: Vec<(Tensor, Tensor)> = (0..cfg.window)
            .map(|_| {
                let image = Tensor::rand([3, 64, 128], opts);
                let flow = Tensor::randn([2, 64, 128], opts);
                (
                    (&image + image.flip([-1])) * 0.5,
                    (&flow + mirror_flow(&flow)) * 0.5,
                )
            })
            .collect();
        let mut f = Forecaster::untrained(&cfg, &[5], Device::Cpu, Precision::F32).unwrap();
        // Random networks are not mirror-symmetric, so one pass is not either.
        let single = f.forecast_window(&window);
        assert!(asymmetry(&single[0].depth) > 1e-3);
        f.set_mirror_tta(true);
        assert!(f.mirror_tta());
        let averaged = f.forecast_window(&window);
        assert_eq!(averaged[0].depth.size(), vec![64, 128]);
        assert!(
            asymmetry(&averaged[0].depth) < 1e-4,
            "{}",
            asymmetry(&averaged[0].depth)
        );
        // And the streaming cache holds both passes: it forecasts the same.
        for (image, flow) in &window {
            for _ in 0..cfg.stride {
                f.observe(image, flow);
            }
        }
        let streamed = f.forecast_latest();
        let diff = (&streamed[0].depth - &averaged[0].depth)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn a_head_that_reads_the_ego_motion_forecasts_only_with_every_windows_pose() {
        tch::manual_seed(12);
        let cfg = ModelConfig {
            ego_motion: true,
            ..ModelConfig::tiny(0)
        };
        let opts = (Kind::Float, Device::Cpu);
        let mut f = Forecaster::untrained(&cfg, &[5, 10], Device::Cpu, Precision::F32).unwrap();
        assert!(f.reads_ego_motion());
        let pose = |i: usize| {
            Isometry3::translation(0.0, 0.0, i as f64) // 1 m a frame forward
        };
        for mirror in [false, true] {
            f.set_mirror_tta(mirror);
            let span = cfg.span();
            for i in 0..span {
                let (image, flow) = (
                    Tensor::rand([3, 64, 128], opts),
                    Tensor::randn([2, 64, 128], opts),
                );
                // The oldest window frame has no pose: no forecast.
                f.observe_posed(&image, &flow, (i > 0).then(|| pose(i)));
            }
            assert!(f.ready());
            assert!(f.forecast_latest().is_empty(), "mirror {mirror}");
            // One frame more: the window (t-9, t-6, t-3, t) starts past the pose-less frame.
            let (image, flow) = (
                Tensor::rand([3, 64, 128], opts),
                Tensor::randn([2, 64, 128], opts),
            );
            f.observe_posed(&image, &flow, Some(pose(span)));
            let ks: Vec<usize> = f.forecast_latest().iter().map(|x| x.k).collect();
            assert_eq!(ks, vec![5, 10], "mirror {mirror}");
        }
    }
}
