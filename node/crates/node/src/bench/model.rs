//! `defnet bench model`: forward time per new frame, streaming feature cache against full
//! window recompute, side by side in one run.

use anyhow::Result;
use defnet_model::config::{ModelConfig, Preset};
use defnet_model::forecaster::{Forecaster, Precision};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// One measured configuration.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    pub preset: String,
    pub device: String,
    pub precision: String,
    pub threads: i32,
    pub height: i64,
    pub width: i64,
    pub horizons: Vec<usize>,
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

/// Measures `iters` new frames after `warmup` at the given size.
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
    Ok(ModelBench {
        preset: format!("{preset:?}").to_lowercase(),
        device: format!("{device:?}"),
        precision: format!("{precision:?}"),
        threads: tch::get_num_threads(),
        height,
        width,
        horizons: horizons.to_vec(),
        streaming_ms,
        recompute_ms,
    })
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
    let mut devices = vec![Device::Cpu];
    if tch::Cuda::is_available() {
        devices.push(Device::Cuda(0));
    }
    let mut rows = Vec::new();
    for device in devices {
        for &preset in presets {
            for &(h, w) in sizes {
                let p = if device.is_cuda() || precision != Precision::F16 {
                    precision
                } else {
                    Precision::F32
                };
                rows.push(bench_model(preset, h, w, horizons, device, p, iters)?);
            }
        }
    }
    Ok(rows)
}

/// The rows as a markdown table.
pub fn markdown(rows: &[ModelBench]) -> String {
    let mut s = String::from("| preset | device | precision | threads | input | horizons | streaming ms/frame | recompute ms/frame | speedup |\n|---|---|---|---|---|---|---|---|---|\n");
    for b in rows {
        s += &format!(
            "| {} | {} | {} | {} | {}x{} | {:?} | {:.1} | {:.1} | {:.2}x |\n",
            b.preset,
            b.device,
            b.precision,
            b.threads,
            b.height,
            b.width,
            b.horizons,
            b.streaming_ms,
            b.recompute_ms,
            b.speedup()
        );
    }
    s
}
