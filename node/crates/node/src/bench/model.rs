//! `defnet bench model`: forward time per new frame, streaming feature cache against full
//! window recompute, side by side in one run.

use anyhow::{Context, Result};
use defnet_model::config::{ModelConfig, Preset};
use defnet_model::forecaster::{Forecaster, Precision};
use defnet_model::weights::WeightSet;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// One measured configuration.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    /// The preset (random weights) or the weight set measured.
    pub network: String,
    pub device: String,
    pub precision: String,
    pub threads: i32,
    pub height: i64,
    pub width: i64,
    pub horizons: Vec<usize>,
    /// Test-time mirror averaging (twice the networks' work).
    pub mirror_tta: bool,
    /// Milliseconds per new frame with the cache (encode one frame, forecast every horizon).
    pub streaming_ms: f64,
    /// Milliseconds per new frame re-encoding the whole window.
    pub recompute_ms: f64,
}

impl ModelBench {
    pub fn speedup(&self) -> f64 {
        self.recompute_ms / self.streaming_ms
    }
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Measures `iters` new frames at the given size, random weights of `preset`.
pub fn bench_model(
    preset: Preset,
    height: i64,
    width: i64,
    horizons: &[usize],
    device: Device,
    precision: Precision,
    iters: usize,
) -> Result<ModelBench> {
    tch::manual_seed(0);
    let config = ModelConfig {
        height,
        width,
        ..ModelConfig::of(preset, 0)
    };
    let mut f = Forecaster::untrained(&config, horizons, device, precision)?;
    let label = format!("{preset:?}").to_lowercase();
    Ok(time_forecaster(&mut f, label, iters))
}

/// Times `f` on `iters` new frames of random images and flow at its own input size, after
/// filling its window: first streaming (the cache), then recomputing the whole window.
pub fn time_forecaster(f: &mut Forecaster, network: String, iters: usize) -> ModelBench {
    tch::manual_seed(0);
    let device = f.device;
    let config = f.config.clone();
    let (height, width) = (config.height, config.width);
    let horizons = f.horizons();
    f.reset();
    let frames: Vec<(Tensor, Tensor)> = (0..config.span() + iters + 2)
        .map(|_| {
            (
                Tensor::rand([3, height, width], (Kind::Float, Device::Cpu)),
                Tensor::randn([2, height, width], (Kind::Float, Device::Cpu)),
            )
        })
        .collect();
    // Fill the window and warm up.
    for (i, fl) in &frames[..config.span() + 2] {
        f.push(i, fl);
    }
    sync(device);
    let t0 = Instant::now();
    for (i, fl) in &frames[config.span() + 2..] {
        let out = f.push(i, fl);
        assert_eq!(out.len(), horizons.len());
    }
    sync(device);
    let streaming_ms = t0.elapsed().as_secs_f64() * 1e3 / iters as f64;
    let window: Vec<usize> = (0..config.window).map(|i| i * config.stride).collect();
    let t0 = Instant::now();
    for it in 0..iters {
        let w: Vec<(Tensor, Tensor)> = window
            .iter()
            .map(|&j| {
                (
                    frames[it + j].0.shallow_clone(),
                    frames[it + j].1.shallow_clone(),
                )
            })
            .collect();
        f.forecast_window(&w);
    }
    sync(device);
    let recompute_ms = t0.elapsed().as_secs_f64() * 1e3 / iters as f64;
    ModelBench {
        network,
        device: format!("{device:?}"),
        precision: format!("{:?}", f.precision),
        threads: tch::get_num_threads(),
        height,
        width,
        horizons,
        mirror_tta: f.mirror_tta(),
        streaming_ms,
        recompute_ms,
    }
}

/// The devices measured: the CPU and, when present, CUDA.
fn devices() -> Vec<Device> {
    let mut devices = vec![Device::Cpu];
    if tch::Cuda::is_available() {
        devices.push(Device::Cuda(0));
    }
    devices
}

/// What `precision` runs as on `device`: f16 is CUDA only, the CPU uses f32 for it.
fn precision_on(device: Device, precision: Precision) -> Precision {
    if device.is_cuda() || precision != Precision::F16 {
        precision
    } else {
        Precision::F32
    }
}

/// [`time_forecaster`] of each weight set (named by its label) at its own size, without and,
/// if `mirror_tta`, also with test-time mirror averaging, side by side in one run, on the
/// CPU and, when present, on CUDA.
pub fn bench_weight_sets(
    sets: &[(String, WeightSet)],
    horizons: &[usize],
    iters: usize,
    threads: Option<i32>,
    precision: Precision,
    mirror_tta: bool,
) -> Result<Vec<ModelBench>> {
    if let Some(t) = threads {
        tch::set_num_threads(t);
    }
    let mut rows = Vec::new();
    for device in devices() {
        for (label, set) in sets {
            let mut f = Forecaster::load(set, horizons, device, precision_on(device, precision))
                .with_context(|| format!("loading the weight set {label}"))?;
            rows.push(time_forecaster(&mut f, label.clone(), iters));
            if mirror_tta {
                f.set_mirror_tta(true);
                rows.push(time_forecaster(&mut f, label.clone(), iters));
            }
        }
    }
    Ok(rows)
}

/// [`bench_model`] of every preset at every size (height, width), on the CPU and, when
/// present, on CUDA. f16 is CUDA only: the CPU runs of an f16 request use f32.
pub fn bench_models(
    presets: &[Preset],
    sizes: &[(i64, i64)],
    horizons: &[usize],
    iters: usize,
    threads: Option<i32>,
    precision: Precision,
) -> Result<Vec<ModelBench>> {
    if let Some(t) = threads {
        tch::set_num_threads(t);
    }
    let mut rows = Vec::new();
    for device in devices() {
        for &preset in presets {
            for &(h, w) in sizes {
                let p = precision_on(device, precision);
                rows.push(bench_model(preset, h, w, horizons, device, p, iters)?);
            }
        }
    }
    Ok(rows)
}

/// The rows as a markdown table.
pub fn markdown(rows: &[ModelBench]) -> String {
    let mut s = String::from("| network | device | precision | threads | input | horizons | mirror averaging | streaming ms/frame | recompute ms/frame | speedup |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for b in rows {
        s += &format!(
            "| {} | {} | {} | {} | {}x{} | {:?} | {} | {:.1} | {:.1} | {:.2}x |\n",
            b.network,
            b.device,
            b.precision,
            b.threads,
            b.height,
            b.width,
            b.horizons,
            if b.mirror_tta { "on" } else { "off" },
            b.streaming_ms,
            b.recompute_ms,
            b.speedup()
        );
    }
    s
}
