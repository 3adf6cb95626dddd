//! `defnet bench flow`: the built-in DIS flow against the renderer's exact flow on held-out
//! synthetic drives: end-point error (all visible pixels, moving vehicles alone) and time per
//! frame, for each preset and working width, next to zero flow. It can also write the same
//! image pairs to a file, so an independent implementation (Python's cv2) is scored on exactly
//! the same images (`tests/interop/cv2_dis.py`).

use anyhow::{Context, Result};
use defnet_flow::{end_point_error, DisFlow, DisOptions, Grey, Preset};
use defnet_synth::dataset::{sequence_seed, split_of};
use defnet_synth::render::Scene;
use defnet_synth::{build_scene, SynthParams};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// What to measure.
#[derive(Debug, Clone)]
pub struct FlowBenchOptions {
    /// Image sizes, (width, height) pixels.
    pub sizes: Vec<(u32, u32)>,
    /// DIS configurations; working width 0 is the image's own width.
    pub configs: Vec<DisOptions>,
    /// Held-out scenes (of `split`) of the dataset seed, and frame pairs per scene.
    pub scenes: usize,
    pub pairs: usize,
    /// Dataset seed whose scenes of `split` are rendered (`defnet synth --seed`).
    pub seed: u64,
    /// `val` to choose settings, `test` to report them.
    pub split: String,
    /// Where to write the image pairs for cv2 (one file per size, `<dump>/pairs_WxH.bin`).
    pub dump: Option<PathBuf>,
}

/// One measured row.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FlowBenchRow {
    /// Image size, `WxH`.
    pub size: String,
    /// `zero` or `dis <preset> @<working width>`.
    pub method: String,
    /// Mean end-point error over visible pixels (not occluded in the next frame), pixels.
    pub epe_visible: f64,
    /// The same over visible pixels of moving vehicles.
    pub epe_moving: Option<f64>,
    /// Milliseconds per frame (greyscale conversion excluded, resizing included).
    pub ms_per_frame: Option<f64>,
    pub pairs: usize,
}

struct Pair {
    prev: Grey,
    next: Grey,
    flow: Vec<f32>,
    visible: Vec<bool>,
    moving: Vec<bool>,
}

fn render_pairs(o: &FlowBenchOptions, (w, h): (u32, u32)) -> Vec<Pair> {
    let params = SynthParams {
        width: w,
        height: h,
        ..SynthParams::default()
    };
    let seeds = (0u32..)
        .map(|i| sequence_seed(o.seed, i))
        .filter(|s| split_of(*s) == o.split)
        .take(o.scenes);
    let mut out = Vec::new();
    for seed in seeds {
        let (world, ego, camera) = build_scene(&params, seed);
        let scene = Scene {
            world: &world,
            ego: &ego,
            camera,
        };
        // Pairs spread over the drive (one every 2 s from 1 s), consecutive frames each.
        for p in 0..o.pairs {
            let t = 1.0 + 2.0 * p as f64;
            let prev = scene.render(&scene.snapshot(t));
            let snap = scene.snapshot(t + 1.0 / params.fps);
            let next = scene.render(&snap);
            let flow = scene.flow(&prev, &snap);
            out.push(Pair {
                prev: Grey::from_rgb8(w, h, &prev.rgb),
                next: Grey::from_rgb8(w, h, &next.rgb),
                visible: flow.occluded.iter().map(|&o| o == 0).collect(),
                moving: prev
                    .hits
                    .iter()
                    .zip(&flow.occluded)
                    .map(|(hit, &o)| o == 0 && scene.is_moving(hit))
                    .collect(),
                flow: flow.flow,
            });
        }
    }
    out
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn score(
    size: &str,
    method: String,
    pairs: &[Pair],
    est: &[Vec<f32>],
    ms: Option<f64>,
) -> FlowBenchRow {
    let all: Vec<f64> = pairs
        .iter()
        .zip(est)
        .filter_map(|(p, e)| end_point_error(e, &p.flow, Some(&p.visible)))
        .collect();
    // Moving pixels are few per pair: pool them over pairs rather than average per pair.
    let (mut sum, mut n) = (0.0, 0usize);
    for (p, e) in pairs.iter().zip(est) {
        let k = p.moving.iter().filter(|m| **m).count();
        if let Some(v) = end_point_error(e, &p.flow, Some(&p.moving)) {
            sum += v * k as f64;
            n += k;
        }
    }
    FlowBenchRow {
        size: size.into(),
        method,
        epe_visible: mean(&all).unwrap_or(f64::NAN),
        epe_moving: (n > 0).then(|| sum / n as f64),
        ms_per_frame: ms,
        pairs: pairs.len(),
    }
}

/// Writes `pairs` as: u32 count, then per pair u32 width, u32 height, prev and next grey
/// (width*height bytes each), exact flow (width*height*2 f32, little-endian), visible and
/// moving masks (width*height bytes each, 0/1).
fn dump(path: &std::path::Path, pairs: &[Pair]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    f.write_all(&(pairs.len() as u32).to_le_bytes())?;
    for p in pairs {
        f.write_all(&p.prev.width.to_le_bytes())?;
        f.write_all(&p.prev.height.to_le_bytes())?;
        f.write_all(&p.prev.data)?;
        f.write_all(&p.next.data)?;
        for v in &p.flow {
            f.write_all(&v.to_le_bytes())?;
        }
        f.write_all(&p.visible.iter().map(|&b| b as u8).collect::<Vec<_>>())?;
        f.write_all(&p.moving.iter().map(|&b| b as u8).collect::<Vec<_>>())?;
    }
    f.flush()?;
    Ok(())
}

/// Runs the benchmark.
pub fn bench_flow(o: &FlowBenchOptions) -> Result<Vec<FlowBenchRow>> {
    let mut rows = Vec::new();
    for &(w, h) in &o.sizes {
        let size = format!("{w}x{h}");
        tracing::info!("rendering {} pairs at {size}", o.scenes * o.pairs);
        let pairs = render_pairs(o, (w, h));
        if let Some(d) = &o.dump {
            std::fs::create_dir_all(d)?;
            dump(&d.join(format!("pairs_{size}.bin")), &pairs)?;
        }
        let zero: Vec<Vec<f32>> = pairs.iter().map(|p| vec![0.0; p.flow.len()]).collect();
        rows.push(score(&size, "zero".into(), &pairs, &zero, None));
        for c in &o.configs {
            let mut dis = DisFlow::new(*c)?;
            let (ww, _) = dis.working_size(w, h);
            if c.working_width != 0 && ww == w {
                continue; // the same as the full-size row
            }
            // One warm-up call (OpenCV allocates its pyramids on the first).
            dis.estimate(&pairs[0].prev, &pairs[0].next)?;
            let started = Instant::now();
            let est = pairs
                .iter()
                .map(|p| Ok(dis.estimate(&p.prev, &p.next)?.data))
                .collect::<Result<Vec<_>>>()?;
            let ms = started.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
            let name = format!("dis {} @{ww}", preset_name(c.preset));
            rows.push(score(&size, name, &pairs, &est, Some(ms)));
        }
    }
    Ok(rows)
}

pub fn preset_name(p: Preset) -> &'static str {
    match p {
        Preset::Ultrafast => "ultrafast",
        Preset::Fast => "fast",
        Preset::Medium => "medium",
    }
}

/// The rows as a markdown table.
pub fn markdown(rows: &[FlowBenchRow]) -> String {
    let mut s = String::from(
        "| image | method | EPE visible (px) | EPE moving vehicles (px) | ms/frame | pairs |\n|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let opt = |v: Option<f64>, d: usize| v.map_or("-".into(), |v| format!("{v:.d$}"));
        s += &format!(
            "| {} | {} | {:.3} | {} | {} | {} |\n",
            r.size,
            r.method,
            r.epe_visible,
            opt(r.epe_moving, 3),
            opt(r.ms_per_frame, 2),
            r.pairs
        );
    }
    s
}
