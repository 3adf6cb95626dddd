//! Evaluation as the paper does it: the seven standard metrics on the test split at each
//! horizon, against Oracle, Copy-Last and a constant-velocity-warp baseline, with per-image
//! median scaling and, separately, in metric scale (raw output of odometry-trained models).

use super::config::ModelConfig;
use super::data::{
    dataset_bags, load_sequence, load_sequence_with, relative_pose, window, DepthLabels, Sequence,
};
use super::nets::{
    logit_to_depth, mirror_average, mirror_average_sky, normalise, sky_to_far, DeFNet, Oracle,
    RangeCut,
};
use super::preprocess::rescale_intrinsics;
use super::scale::camera_height_scale;
use super::train::{frame_motion_hint, load_checkpoint, load_oracle, PoseSource};
use crate::weights::{resolve_sky_thresholds, SkyThreshold, WeightFile};
use anyhow::{Context, Result};
use defnet_msgs::planning::Corridor;
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use tch::{nn, Tensor};

/// Depth is evaluated up to this distance, metres (the KITTI convention).
pub const MAX_EVAL_DEPTH: f32 = 80.0;
const MIN_EVAL_DEPTH: f32 = 1e-3;

/// The standard depth metrics, monodepth2's names.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub a1: f64,
    pub a2: f64,
    pub a3: f64,
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
}

impl Metrics {
    /// Metrics of one image over pixels with valid ground truth; `None` if there are none.
    pub fn of(gt: &[f32], pred: &[f32]) -> Option<Metrics> {
        let mut m = Metrics::default();
        let mut n = 0.0;
        for (&g, &p) in gt.iter().zip(pred) {
            // +inf (REP 118: nothing within range) counts as the cap; NaN (unknown) is left out.
            if !(g.is_finite() && g > MIN_EVAL_DEPTH && g < MAX_EVAL_DEPTH) || p.is_nan() {
                continue;
            }
            let (g, p) = (g as f64, (p.clamp(MIN_EVAL_DEPTH, MAX_EVAL_DEPTH)) as f64);
            let thresh = (g / p).max(p / g);
            m.a1 += f64::from(thresh < 1.25);
            m.a2 += f64::from(thresh < 1.25 * 1.25);
            m.a3 += f64::from(thresh < 1.25 * 1.25 * 1.25);
            m.abs_rel += (g - p).abs() / g;
            m.sq_rel += (g - p).powi(2) / g;
            m.rmse += (g - p).powi(2);
            m.rmse_log += (g.ln() - p.ln()).powi(2);
            n += 1.0;
        }
        if n == 0.0 {
            return None;
        }
        Some(Metrics {
            a1: m.a1 / n,
            a2: m.a2 / n,
            a3: m.a3 / n,
            abs_rel: m.abs_rel / n,
            sq_rel: m.sq_rel / n,
            rmse: (m.rmse / n).sqrt(),
            rmse_log: (m.rmse_log / n).sqrt(),
        })
    }
}

/// Per-image mean of metrics.
#[derive(Debug, Clone, Default)]
pub struct Mean {
    sum: Metrics,
    n: usize,
}

impl Mean {
    /// Images added.
    pub fn count(&self) -> usize {
        self.n
    }

    pub fn add(&mut self, m: Metrics) {
        self.merge(&Mean { sum: m, n: 1 });
    }

    /// Adds every image of `other`.
    pub fn merge(&mut self, other: &Mean) {
        let (s, o) = (&mut self.sum, &other.sum);
        s.a1 += o.a1;
        s.a2 += o.a2;
        s.a3 += o.a3;
        s.abs_rel += o.abs_rel;
        s.sq_rel += o.sq_rel;
        s.rmse += o.rmse;
        s.rmse_log += o.rmse_log;
        self.n += other.n;
    }

    pub fn get(&self) -> Metrics {
        let n = self.n.max(1) as f64;
        let s = &self.sum;
        Metrics {
            a1: s.a1 / n,
            a2: s.a2 / n,
            a3: s.a3 / n,
            abs_rel: s.abs_rel / n,
            sq_rel: s.sq_rel / n,
            rmse: s.rmse / n,
            rmse_log: s.rmse_log / n,
        }
    }
}

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// Prediction scaled so that its median over valid pixels matches the ground truth's.
pub fn median_scaled(gt: &[f32], pred: &[f32]) -> Vec<f32> {
    let valid = |g: f32| g.is_finite() && g > MIN_EVAL_DEPTH && g < MAX_EVAL_DEPTH;
    let g: Vec<f32> = gt.iter().copied().filter(|&g| valid(g)).collect();
    let p: Vec<f32> = gt
        .iter()
        .zip(pred)
        .filter(|(g, _)| valid(**g))
        .map(|(_, p)| *p)
        .collect();
    let ratio = median(g) / median(p);
    pred.iter().map(|p| p * ratio).collect()
}

/// `pred` (at the ground truth's size) scaled so its fitted ground plane lies
/// `camera_height` below the camera, and the factor; unchanged (1) when no ground plane is
/// found.
fn camera_height_scaled(seq: &Sequence, pred: &[f32], camera_height: f64) -> (Vec<f32>, f64) {
    let Some(intr) = source_intrinsics(seq) else {
        return (pred.to_vec(), 1.0);
    };
    let (w, h) = (seq.source_size.0 as usize, seq.source_size.1 as usize);
    match camera_height_scale(pred, w, h, intr, camera_height) {
        Some(f) => (pred.iter().map(|p| p * f as f32).collect(), f),
        None => (pred.to_vec(), 1.0),
    }
}

/// `pred` (at the ground truth's size) as published in metres: camera-height scaled for
/// learned-pose models, then cut to the range ([`RangeCut`]).
fn as_published(
    seq: &Sequence,
    pred: &[f32],
    camera_height: Option<f64>,
    far: f64,
    sky_head: bool,
) -> Vec<f32> {
    let (mut metric, scale) = match camera_height {
        Some(h) => camera_height_scaled(seq, pred, h),
        None => (pred.to_vec(), 1.0),
    };
    RangeCut {
        far,
        scale,
        sky_head,
    }
    .apply_slice(&mut metric);
    metric
}

/// A forecaster's row label at horizon `k`: `defnet` for the shipped name, else its name
/// without the horizon.
fn method_label(name: &str, k: usize) -> String {
    if name == crate::weights::forecaster_name(k) {
        "defnet".to_string()
    } else {
        name.replace(&format!("_k{k}"), "")
    }
}

/// Upsamples a model-resolution depth (1 x 1 x h x w) to the ground truth's size.
pub fn to_gt_size(depth: &Tensor, size: (u32, u32)) -> Vec<f32> {
    let d = depth
        .upsample_bilinear2d([size.1 as i64, size.0 as i64], false, None, None)
        .contiguous()
        .view([-1]);
    Vec::<f32>::try_from(&d).unwrap_or_default()
}

/// Intrinsics (fx, fy, cx, cy) of `seq` at the ground truth's size; `None` when its
/// camera matrix is not 3 x 3.
pub fn source_intrinsics(seq: &Sequence) -> Option<[f64; 4]> {
    let k = Vec::<f32>::try_from(&seq.k.contiguous().view([-1])).ok()?;
    if k.len() != 9 {
        return None;
    }
    let (mw, mh) = (
        seq.frames[0].image.size()[2] as u32,
        seq.frames[0].image.size()[1] as u32,
    );
    Some(rescale_intrinsics(
        [k[0] as f64, k[4] as f64, k[2] as f64, k[5] as f64],
        (mw, mh),
        seq.source_size,
    ))
}

/// `depth` (h x w, metres, row-major) of a camera seen from a camera moved by `motion`
/// (`T_new_old`, mapping old camera points into the new camera): each pixel with a finite
/// depth is forward-splatted to the 2 x 2 pixels around where it lands, z-buffered (the
/// nearest wins; corners with a bilinear weight under 0.05 are skipped); pixels nothing lands on keep `depth` (disocclusions, entering content).
/// Non-finite depth (sky, REP 118's +inf) is not splatted, so it cannot cover a surface.
pub fn forward_warp_depth(
    depth: &[f32],
    h: usize,
    w: usize,
    [fx, fy, cx, cy]: [f64; 4],
    motion: &nalgebra::Isometry3<f64>,
) -> Vec<f32> {
    let mut out = vec![f32::INFINITY; h * w];
    let mut hit = vec![false; h * w];
    for v in 0..h {
        for u in 0..w {
            let d = depth[v * w + u] as f64;
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let p = Point3::new((u as f64 - cx) / fx * d, (v as f64 - cy) / fy * d, d);
            let q = motion * p;
            if q.z <= 1e-3 {
                continue;
            }
            let (x, y) = (fx * q.x / q.z + cx, fy * q.y / q.z + cy);
            let (x0, y0) = (x.floor(), y.floor());
            for (xi, yi) in [
                (x0, y0),
                (x0 + 1.0, y0),
                (x0, y0 + 1.0),
                (x0 + 1.0, y0 + 1.0),
            ] {
                // The bilinear footprint: a corner the point barely touches is left alone,
                // so the identity motion splats every pixel onto itself only.
                let weight = (1.0 - (x - xi).abs()) * (1.0 - (y - yi).abs());
                if weight > 0.05 && xi >= 0.0 && yi >= 0.0 && (xi as usize) < w && (yi as usize) < h
                {
                    let i = yi as usize * w + xi as usize;
                    hit[i] = true;
                    out[i] = out[i].min(q.z as f32);
                }
            }
        }
    }
    out.iter()
        .zip(depth)
        .zip(&hit)
        .map(|((&o, &d), &hit)| if hit { o } else { d })
        .collect()
}

/// The ego-motion of the last frame step extrapolated `k` steps (constant velocity):
/// `T_{t+k, t}`; `None` without odometry for frames t-1 and t.
pub fn constant_velocity_motion(seq: &Sequence, t: usize, k: usize) -> Option<Isometry3<f64>> {
    let step = seq.frames[t].pose?.inverse() * seq.frames[t - 1].pose?; // T_{t, t-1}
    let mut motion = Isometry3::identity();
    for _ in 0..k {
        motion = step * motion;
    }
    Some(motion)
}

/// The ego-motion of the last `k` frames (fewer where the drive is younger) extrapolated
/// over the next `k` (constant velocity measured over the horizon): `T_{t+k, t}`. The camera's
/// jitter, which one frame step extrapolated `k` times multiplies, averages out over the
/// longer baseline. `None` without odometry for those frames, or at the first frame.
pub fn horizon_velocity_motion(seq: &Sequence, t: usize, k: usize) -> Option<Isometry3<f64>> {
    let b = k.min(t);
    if b == 0 {
        return None;
    }
    let past = seq.frames[t].pose?.inverse() * seq.frames[t - b].pose?; // T_{t, t-b}
    if b == k {
        return Some(past);
    }
    // A fraction of a motion: rotation and translation scaled alike (small steps).
    let f = k as f64 / b as f64;
    Some(Isometry3::from_parts(
        (past.translation.vector * f).into(),
        past.rotation.powf(f),
    ))
}

/// A depth image of `seq` at the ground truth's size forward-warped by `motion`
/// ([`forward_warp_depth`]); `None` without camera intrinsics.
fn warp_by(seq: &Sequence, depth: &[f32], motion: &Isometry3<f64>) -> Option<Vec<f32>> {
    let (w, h) = (seq.source_size.0 as usize, seq.source_size.1 as usize);
    Some(forward_warp_depth(
        depth,
        h,
        w,
        source_intrinsics(seq)?,
        motion,
    ))
}

/// The true motion `T_{t+k, t}` from odometry.
pub fn true_motion(seq: &Sequence, t: usize, k: usize) -> Option<Isometry3<f64>> {
    Some(seq.frames[t + k].pose?.inverse() * seq.frames[t].pose?)
}

/// A forecaster for one horizon, loaded from its weights.
pub struct LoadedForecaster {
    pub name: String,
    pub k: usize,
    pub net: DeFNet,
    _vs: nn::VarStore,
}

/// Applies `overrides` ([`resolve_sky_thresholds`]) to the Oracle (named `oracle_name`) and
/// the forecasters; returns the threshold each network with a sky head now has.
fn set_sky_thresholds(
    oracle_name: &str,
    oracle: &mut Oracle,
    nets: &mut [LoadedForecaster],
    overrides: &[SkyThreshold],
) -> Result<BTreeMap<String, f64>> {
    let mut networks = vec![(oracle_name, oracle.decoder.has_sky_head())];
    networks.extend(
        nets.iter()
            .map(|n| (n.name.as_str(), n.net.depth_decoder.has_sky_head())),
    );
    let chosen = resolve_sky_thresholds(&networks, overrides)?;
    let mut now = BTreeMap::new();
    let decoders = std::iter::once((oracle_name.to_string(), &mut oracle.decoder)).chain(
        nets.iter_mut()
            .map(|n| (n.name.clone(), &mut n.net.depth_decoder)),
    );
    for (name, d) in decoders {
        if let Some(&t) = chosen.get(&name) {
            d.set_sky_threshold(t);
        }
        if d.has_sky_head() {
            now.insert(name, d.sky_threshold());
        }
    }
    Ok(now)
}

/// Loads `NAME.safetensors` + `NAME.json` of a DeFNet onto `device`.
pub fn load_forecaster_on(
    file: impl Into<WeightFile>,
    device: tch::Device,
) -> Result<(nn::VarStore, DeFNet, ModelConfig)> {
    let file = file.into();
    let c = file.checkpoint()?;
    let mut vs = nn::VarStore::new(device);
    let net = DeFNet::new(&vs.root(), &c.config, c.options.use_flow);
    file.load_into(&mut vs)?;
    vs.freeze();
    Ok((vs, net, c.config))
}

/// Loads a DeFNet on the CPU, named after its file.
pub fn load_forecaster(file: impl Into<WeightFile>) -> Result<(LoadedForecaster, ModelConfig)> {
    let file = file.into();
    let (vs, net, config) = load_forecaster_on(&file, tch::Device::Cpu)?;
    let name = file.name.clone();
    Ok((
        LoadedForecaster {
            name,
            k: config.horizon,
            net,
            _vs: vs,
        },
        config,
    ))
}

/// Mean metrics per scaling (`median`, `metric`), horizon (`k5`) and method.
pub type Table = BTreeMap<String, BTreeMap<String, BTreeMap<String, Metrics>>>;

/// AbsRel of each scene (bag name -> per-image mean in that scene) per (scaling, horizon,
/// method).
pub type SceneTable = BTreeMap<(String, String, String), BTreeMap<String, f64>>;

/// What [`evaluate`] measured.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// Means over all images.
    pub table: Table,
    /// Per-scene AbsRel, for means and intervals over scenes.
    pub scenes: SceneTable,
    /// The planner's view per (horizon, method) and scene (bag name), metric scale
    /// ([`Evaluation::planner`] pools the scenes).
    pub planner_scenes: BTreeMap<(String, String), BTreeMap<String, PlannerView>>,
    /// Forecast images evaluated.
    pub images: usize,
    /// Where the AbsRel comes from, per (horizon, method), metric scale (Oracle and DeFNet).
    pub breakdown: BTreeMap<(String, String), ErrorBreakdown>,
    /// The sky threshold (logit) each network with a sky head was evaluated at, by name.
    pub sky_thresholds: BTreeMap<String, f64>,
    /// The planner's view's corridor.
    pub corridor: Corridor,
    /// Whether every network's output was averaged over the mirror ([`EvalOptions::mirror_tta`]).
    pub mirror_tta: bool,
}

impl Evaluation {
    /// The planner's view per (horizon, method) over every scene.
    pub fn planner(&self) -> BTreeMap<(String, String), PlannerView> {
        self.planner_scenes
            .iter()
            .map(|(key, scenes)| {
                let mut all = PlannerView::default();
                scenes.values().for_each(|p| all.merge(p));
                (key.clone(), all)
            })
            .collect()
    }

    /// Every table as markdown: the metrics, the per-scene spread, the planner's view and
    /// where the AbsRel comes from.
    pub fn markdown(&self) -> String {
        [
            markdown(&self.table),
            scene_markdown(&self.scenes),
            planner_markdown(&self.planner(), &self.corridor),
            planner_scene_markdown(&self.planner_scenes),
            breakdown_markdown(&self.breakdown),
        ]
        .concat()
    }

    /// The tables as JSON (per-scene keys `scene/k/method`, planner keys `k/method`).
    pub fn to_json(&self) -> serde_json::Value {
        let scenes: BTreeMap<String, &BTreeMap<String, f64>> = self
            .scenes
            .iter()
            .map(|((s, k, m), v)| (format!("{s}/{k}/{m}"), v))
            .collect();
        let planner: BTreeMap<String, PlannerView> = self
            .planner()
            .into_iter()
            .map(|((k, m), p)| (format!("{k}/{m}"), p))
            .collect();
        serde_json::json!({
            "table": self.table,
            "scenes": scenes,
            "planner": planner,
            "planner_scenes": self
                .planner_scenes
                .iter()
                .map(|((k, m), v)| (format!("{k}/{m}"), v))
                .collect::<BTreeMap<String, _>>(),
            "sky_thresholds": self.sky_thresholds,
            "mirror_tta": self.mirror_tta,
            "corridor": {
                "width_m": self.corridor.width_m,
                "camera_height_m": self.corridor.camera_height_m,
                "min_obstacle_height_m": self.corridor.min_height_m,
                "max_obstacle_height_m": self.corridor.max_height_m,
                "max_range_m": self.corridor.max_range_m,
                "min_pixels": self.corridor.min_pixels,
            },
        })
    }
}

/// Bounds of the true-depth bins of [`ErrorBreakdown`], metres.
pub const BREAKDOWN_BINS: [f32; 5] = [0.0, 10.0, 20.0, 40.0, MAX_EVAL_DEPTH];

/// Where a method's AbsRel comes from: per bin of true depth ([`BREAKDOWN_BINS`]) and for
/// road against the rest (true point under 0.3 m above the ground at the default corridor's
/// camera height), the pixels, their summed AbsRel and how much of it is under-estimation
/// (nearer than true, what a planner brakes for). Shares are of all scored pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ErrorBreakdown {
    /// Per depth bin, then road and not road: pixels, AbsRel sum, under-estimation's share of it.
    pub pixels: [usize; 6],
    pub abs_rel: [f64; 6],
    pub under: [f64; 6],
}

impl ErrorBreakdown {
    /// Adds one image (`gt`, `pred` at `size`, intrinsics `intr` of that size, metres).
    pub fn add(&mut self, gt: &[f32], pred: &[f32], size: (u32, u32), intr: [f64; 4]) {
        let c = defnet_msgs::planning::Corridor::default();
        let w = size.0 as usize;
        for (i, (&g, &p)) in gt.iter().zip(pred).enumerate() {
            if !(g.is_finite() && g > MIN_EVAL_DEPTH && g < MAX_EVAL_DEPTH) || p.is_nan() {
                continue;
            }
            let p = p.clamp(MIN_EVAL_DEPTH, MAX_EVAL_DEPTH);
            let e = ((g - p).abs() / g) as f64;
            let under = if p < g { e } else { 0.0 };
            let bin = BREAKDOWN_BINS
                .windows(2)
                .position(|b| g >= b[0] && g < b[1])
                .unwrap_or(3);
            let ry = ((i / w) as f64 - intr[3]) / intr[1];
            let road = c.camera_height_m - ry * f64::from(g) < c.min_height_m;
            for j in [bin, if road { 4 } else { 5 }] {
                self.pixels[j] += 1;
                self.abs_rel[j] += e;
                self.under[j] += under;
            }
        }
    }
}

/// Markdown of the error breakdowns.
pub fn breakdown_markdown(b: &BTreeMap<(String, String), ErrorBreakdown>) -> String {
    let mut s = String::from(
        "\n**Where the AbsRel comes from** (metric; per true-depth bin and road / not road: share of pixels, mean AbsRel, share of the total AbsRel, of it under-estimated)\n\n| horizon | method | 0-10 m | 10-20 m | 20-40 m | 40-80 m | road | not road |\n|---|---|---|---|---|---|---|---|\n",
    );
    for ((k, method), e) in b {
        let n: usize = e.pixels[..4].iter().sum();
        let total: f64 = e.abs_rel[..4].iter().sum();
        s += &format!("| {k} | {method} |");
        for j in 0..6 {
            s += &format!(
                " {:.2} / {:.3} / {:.2} / {:.2} |",
                e.pixels[j] as f64 / n.max(1) as f64,
                e.abs_rel[j] / e.pixels[j].max(1) as f64,
                e.abs_rel[j] / total.max(1e-12),
                e.under[j] / e.abs_rel[j].max(1e-12),
            );
        }
        s += "\n";
    }
    s
}

/// How far from a true surface (pixels, Chebyshev) a sky pixel counts as the skyline's edge.
pub const SKYLINE_PX: usize = 2;

/// How often the nearest obstacle in the corridor ahead
/// (`planning::DepthView::nearest_obstacle` with the default 2 m corridor) of a forecast
/// agrees with the same function on the true depth at the target time. A clear corridor
/// counts as an obstacle at the corridor's range.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PlannerView {
    /// Forecasts compared.
    pub forecasts: usize,
    /// Within 15 % of the true distance.
    pub within_15: usize,
    /// Phantoms: nearer than half the true distance (a planner would brake for nothing).
    pub phantoms: usize,
    /// Pixels of true sky (+inf), and those published as a surface nearer than 80 m.
    pub sky_pixels: usize,
    pub sky_as_surface: usize,
    /// Of `sky_as_surface`, those within [`SKYLINE_PX`] pixels of a true surface: the
    /// skyline's edge, against the open sky.
    #[serde(default)]
    pub sky_as_surface_at_skyline: usize,
    /// Pixels of real surfaces nearer than 80 m, and those published as +inf.
    pub surface_pixels: usize,
    pub surface_as_sky: usize,
    /// Of `surface_as_sky`, those whose true depth is under [`NEAR_SURFACE_M`]: free space
    /// where a planner could reach a real surface.
    #[serde(default)]
    pub surface_as_sky_near: usize,
    /// Of `surface_as_sky`, those within [`SKYLINE_PX`] pixels of true sky.
    #[serde(default)]
    pub surface_as_sky_at_skyline: usize,
    /// Misses: the forecast's obstacle more than 15 % nearer / farther than the true one.
    #[serde(default)]
    pub nearer: usize,
    #[serde(default)]
    pub farther: usize,
    /// What the pixels that make a `nearer` miss's obstacle are in the true depth, by
    /// majority of the `min_pixels` nearest: sky, road, a real obstacle in the corridor
    /// (placed too near), or something beside or above it.
    #[serde(default)]
    pub nearer_from: MissCause,
}

/// What the pixels of a forecast's too-near obstacle are in the true depth.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MissCause {
    pub sky: usize,
    pub ground: usize,
    pub obstacle: usize,
    pub outside: usize,
}

impl PlannerView {
    /// Compares one forecast `pred` with the true depth `gt` (both at `size`, intrinsics
    /// `intr` of that size, metres) in the default corridor.
    pub fn add(&mut self, gt: &[f32], pred: &[f32], size: (u32, u32), intr: [f64; 4]) {
        self.add_in(&Corridor::default(), gt, pred, size, intr);
    }

    /// [`Self::add`] in corridor `c` (the same for the forecast and the truth).
    pub fn add_in(
        &mut self,
        c: &Corridor,
        gt: &[f32],
        pred: &[f32],
        size: (u32, u32),
        intr: [f64; 4],
    ) {
        let (w, h) = (size.0 as usize, size.1 as usize);
        let n = c.min_pixels.max(1);
        let dist = |points: &[(usize, f64)]| points.get(n - 1).map_or(c.max_range_m, |p| p.1);
        // Sizes and intrinsics come from the bag's own camera_info: an error here is a bag
        // that evaluation should not score.
        let obstacle = |d: &[f32]| {
            defnet_msgs::planning::DepthView::new(d, w, h, intr).and_then(|v| v.obstacle_points(c))
        };
        let (Ok(truth), Ok(forecast)) = (obstacle(gt), obstacle(pred)) else {
            return;
        };
        let (t, p) = (dist(&truth), dist(&forecast));
        self.forecasts += 1;
        self.within_15 += usize::from((p - t).abs() <= 0.15 * t);
        self.phantoms += usize::from(p < 0.5 * t);
        self.farther += usize::from(p > 1.15 * t);
        if p < 0.85 * t {
            self.nearer += 1;
            self.nearer_from.add(gt, &forecast, w, intr, c);
        }
        // Whether a pixel lies within SKYLINE_PX of a true pixel of the given kind.
        let near = |i: usize, sky: bool| {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            let r = SKYLINE_PX as isize;
            (-r..=r).any(|dy| {
                (-r..=r).any(|dx| {
                    let (u, v) = (x + dx, y + dy);
                    u >= 0
                        && v >= 0
                        && (u as usize) < w
                        && (v as usize) < h
                        && (gt[v as usize * w + u as usize] == f32::INFINITY) == sky
                        && !gt[v as usize * w + u as usize].is_nan()
                })
            })
        };
        for (i, (&g, &d)) in gt.iter().zip(pred).enumerate() {
            if g == f32::INFINITY {
                self.sky_pixels += 1;
                let surface = d < MAX_EVAL_DEPTH;
                self.sky_as_surface += usize::from(surface);
                self.sky_as_surface_at_skyline += usize::from(surface && near(i, false));
            } else if g.is_finite() && g < MAX_EVAL_DEPTH {
                self.surface_pixels += 1;
                self.surface_as_sky += usize::from(d == f32::INFINITY);
                let inf = d == f32::INFINITY;
                self.surface_as_sky_near += usize::from(inf && (g as f64) < NEAR_SURFACE_M);
                self.surface_as_sky_at_skyline += usize::from(inf && near(i, true));
            }
        }
    }

    /// Fraction of forecasts within 15 %.
    pub fn within_fraction(&self) -> f64 {
        self.within_15 as f64 / self.forecasts.max(1) as f64
    }

    /// Adds `other`'s counts (another scene's).
    pub fn merge(&mut self, other: &PlannerView) {
        self.forecasts += other.forecasts;
        self.within_15 += other.within_15;
        self.phantoms += other.phantoms;
        self.sky_pixels += other.sky_pixels;
        self.sky_as_surface += other.sky_as_surface;
        self.sky_as_surface_at_skyline += other.sky_as_surface_at_skyline;
        self.surface_pixels += other.surface_pixels;
        self.surface_as_sky += other.surface_as_sky;
        self.surface_as_sky_near += other.surface_as_sky_near;
        self.surface_as_sky_at_skyline += other.surface_as_sky_at_skyline;
        self.nearer += other.nearer;
        self.farther += other.farther;
        self.nearer_from.sky += other.nearer_from.sky;
        self.nearer_from.ground += other.nearer_from.ground;
        self.nearer_from.obstacle += other.nearer_from.obstacle;
        self.nearer_from.outside += other.nearer_from.outside;
    }
}

impl MissCause {
    /// Classifies the pixels of a forecast's obstacle (`planning::DepthView::obstacle_points`,
    /// image width `w`) by where the true depth `gt` places them, and counts the majority
    /// (ties: sky, ground, obstacle, outside).
    fn add(
        &mut self,
        gt: &[f32],
        obstacle: &[(usize, f64)],
        w: usize,
        intr: [f64; 4],
        c: &defnet_msgs::planning::Corridor,
    ) {
        use defnet_msgs::planning::{placement, Placement};
        let mut n = [0usize; 4];
        for &(i, _) in obstacle {
            let g = gt[i] as f64;
            let j = if g == f64::INFINITY {
                0
            } else {
                match placement(i % w, i / w, g, intr, c) {
                    Placement::Ground => 1,
                    Placement::Corridor => 2,
                    Placement::Outside | Placement::NoReturn => 3,
                }
            };
            n[j] += 1;
        }
        let best = (0..4).fold(0, |b, j| if n[j] > n[b] { j } else { b });
        *[
            &mut self.sky,
            &mut self.ground,
            &mut self.obstacle,
            &mut self.outside,
        ][best] += 1;
    }
}

/// True depth under which a surface published as +inf counts as near in
/// [`PlannerView::surface_as_sky_near`], metres: half the published range.
pub const NEAR_SURFACE_M: f64 = 40.0;

/// Markdown of the planner's view.
pub fn planner_markdown(
    planner: &BTreeMap<(String, String), PlannerView>,
    corridor: &Corridor,
) -> String {
    let mut s = format!(
        "\n**Planner's view** (nearest obstacle in the {} m corridor, from {} m above the road and \
         of at least {} px, metric scale, against the \
         same on the true depth at the target time; sky: true +inf pixels published nearer \
         than 80 m, of them within 2 px of a true surface, and surfaces nearer than 80 m published \
         as +inf, of them nearer than 40 m and within 2 px of true sky; misses: the forecast's obstacle > 15 % nearer / farther than the true one, \
         and what the true depth has where the forecast puts a too-near obstacle)\n\n| horizon | method | forecasts | within 15 % | phantoms (< half) | sky as surface | of it at the skyline | surface as sky | of it < 40 m | of it at the skyline | nearer / farther | nearer from sky / road / obstacle / beside |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        corridor.width_m,
        corridor.min_height_m,
        corridor.min_pixels,
    );
    for ((k, method), p) in planner {
        s += &format!(
            "| {k} | {method} | {} | {:.3} | {} | {:.3} | {:.2} | {:.4} | {:.2} | {:.2} | {} / {} | {} / {} / {} / {} |\n",
            p.forecasts,
            p.within_fraction(),
            p.phantoms,
            p.sky_as_surface as f64 / p.sky_pixels.max(1) as f64,
            p.sky_as_surface_at_skyline as f64 / p.sky_as_surface.max(1) as f64,
            p.surface_as_sky as f64 / p.surface_pixels.max(1) as f64,
            p.surface_as_sky_near as f64 / p.surface_as_sky.max(1) as f64,
            p.surface_as_sky_at_skyline as f64 / p.surface_as_sky.max(1) as f64,
            p.nearer,
            p.farther,
            p.nearer_from.sky,
            p.nearer_from.ground,
            p.nearer_from.obstacle,
            p.nearer_from.outside,
        );
    }
    s
}

/// Markdown of the planner's view over scenes (goals 4 and 5): per (horizon, method), the
/// pooled shares of forecasts whose nearest obstacle is within 15 % of the truth's and of
/// phantoms (nearer than half), of true sky published as a surface nearer than 80 m and of
/// surfaces nearer than 80 m published as +inf, each with its 95 % bootstrap interval over
/// scenes ([`bootstrap_ratio`]).
pub fn planner_scene_markdown(
    scenes: &BTreeMap<(String, String), BTreeMap<String, PlannerView>>,
) -> String {
    type Share = fn(&PlannerView) -> (usize, usize);
    const SHARES: [(Share, usize); 4] = [
        (|p| (p.within_15, p.forecasts), 3),
        (|p| (p.phantoms, p.forecasts), 3),
        (|p| (p.sky_as_surface, p.sky_pixels), 3),
        (|p| (p.surface_as_sky, p.surface_pixels), 4),
    ];
    let mut s = String::new();
    for ((k, method), v) in scenes {
        let cells: Vec<String> = SHARES
            .iter()
            .map(|&(share, digits)| {
                let pairs: Vec<(f64, f64)> = v
                    .values()
                    .map(|p| {
                        let (n, d) = share(p);
                        (n as f64, d as f64)
                    })
                    .collect();
                bootstrap_ratio(&pairs, 2000, 0).map_or_else(String::new, |(r, lo, hi)| {
                    format!("{r:.digits$} [{lo:.digits$}, {hi:.digits$}]")
                })
            })
            .collect();
        if s.is_empty() {
            s += &format!(
                "\n**Planner's view over {} scenes** (pooled share [95 % bootstrap interval over scenes])\n\n| horizon | method | within 15 % | phantoms | sky as surface < 80 m | surface < 80 m as +inf |\n|---|---|---|---|---|---|\n",
                v.len()
            );
        }
        s += &format!("| {k} | {method} | {} |\n", cells.join(" | "));
    }
    s
}

/// A pooled ratio `sum(num) / sum(den)` over scenes given as `(num, den)`, and its 95 %
/// percentile-bootstrap interval (scenes resampled, `resamples` draws, fixed `seed`):
/// `(ratio, low, high)`; `None` without scenes or when the denominators sum to 0.
pub fn bootstrap_ratio(
    scenes: &[(f64, f64)],
    resamples: usize,
    seed: u64,
) -> Option<(f64, f64, f64)> {
    use rand::{RngExt, SeedableRng};
    let ratio = |it: &mut dyn Iterator<Item = (f64, f64)>| {
        let (n, d) = it.fold((0.0, 0.0), |(n, d), (a, b)| (n + a, d + b));
        (d > 0.0).then(|| n / d)
    };
    let whole = ratio(&mut scenes.iter().copied())?;
    let n = scenes.len();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut draws: Vec<f64> = (0..resamples.max(1))
        .filter_map(|_| ratio(&mut (0..n).map(|_| scenes[rng.random_range(0..n)])))
        .collect();
    if draws.is_empty() {
        return None;
    }
    draws.sort_by(f64::total_cmp);
    let at = |q: f64| draws[((draws.len() - 1) as f64 * q).round() as usize];
    Some((whole, at(0.025), at(0.975)))
}

/// Mean and 95 % percentile-bootstrap interval over scenes (`resamples` draws with a fixed
/// seed, so the interval is reproducible): `(mean, low, high)`; `None` without values.
pub fn bootstrap_mean(values: &[f64], resamples: usize, seed: u64) -> Option<(f64, f64, f64)> {
    // A mean is the pooled ratio of the values over one unit each.
    let scenes: Vec<(f64, f64)> = values.iter().map(|&v| (v, 1.0)).collect();
    bootstrap_ratio(&scenes, resamples, seed)
}

/// Per-scene differences `a - b` over the scenes both have (paired).
pub fn paired_differences(a: &BTreeMap<String, f64>, b: &BTreeMap<String, f64>) -> Vec<f64> {
    a.iter()
        .filter_map(|(scene, x)| b.get(scene).map(|y| x - y))
        .collect()
}

/// Markdown of the scene-level view: per scaling and horizon, each method's AbsRel as a mean
/// over scenes with its 95 % bootstrap interval, and for forecasts the paired Copy-Last minus
/// method difference with its interval (positive: the method is better).
pub fn scene_markdown(scenes: &SceneTable) -> String {
    let mut s = String::new();
    type Scenes<'a> = Vec<(&'a String, &'a BTreeMap<String, f64>)>;
    let mut groups: BTreeMap<(String, String), Scenes> = BTreeMap::new();
    for ((scale, k, method), v) in scenes {
        groups
            .entry((scale.clone(), k.clone()))
            .or_default()
            .push((method, v));
    }
    for ((scale, k), methods) in groups {
        let n = methods.iter().map(|(_, v)| v.len()).max().unwrap_or(0);
        s += &format!(
            "\n**{k}, {scale} scaling, over {n} scenes** (AbsRel mean [95 % bootstrap interval])\n\n| method | AbsRel | Copy-Last - method |\n|---|---|---|\n"
        );
        let copy = methods
            .iter()
            .find(|(m, _)| m.as_str() == "copy_last")
            .map(|x| x.1);
        for (method, v) in &methods {
            let vals: Vec<f64> = v.values().copied().collect();
            let Some((m, lo, hi)) = bootstrap_mean(&vals, 2000, 0) else {
                continue;
            };
            let diff = match copy {
                Some(c)
                    if !["copy_last", "oracle"].contains(&method.as_str())
                        && !method.starts_with("ref_") =>
                {
                    bootstrap_mean(&paired_differences(c, v), 2000, 0)
                        .map(|(d, l, h)| format!("{d:+.3} [{l:+.3}, {h:+.3}]"))
                        .unwrap_or_default()
                }
                _ => String::new(),
            };
            s += &format!("| {method} | {m:.3} [{lo:.3}, {hi:.3}] | {diff} |\n");
        }
    }
    s
}

/// How [`evaluate`] reads the data and the networks.
#[derive(Debug, Clone, Copy)]
pub struct EvalOptions<'a> {
    /// Which split of a dataset with a manifest (`test`; choose settings on `val`).
    pub split: &'a str,
    /// Flow input: the bags' flow topic or the built-in DIS.
    pub flow: defnet_flow::FlowSource,
    /// Camera height, metres: the metric scale of learned-pose models.
    pub camera_height: f64,
    /// Sky thresholds over the files' own ([`resolve_sky_thresholds`]).
    pub sky_thresholds: &'a [SkyThreshold],
    /// Write PNG strips (frame t | ground truth t+k | forecast | Copy-Last | error) here.
    pub viz: Option<&'a Path>,
    /// The planner's view's corridor (the same for forecasts and the truth).
    pub corridor: Corridor,
    /// Test-time mirror averaging: every network also runs on the mirrored drive (images and
    /// flow flipped left to right, as `--mirror` trains), and its disparity and sky logits
    /// are the mean of the two passes, flipped back. Twice the compute; Copy-Last and CV warp
    /// copy the averaged Oracle.
    pub mirror_tta: bool,
}

/// Evaluates `forecasters` (and the baselines) on a split of `data`.
pub fn evaluate(
    data: &Path,
    oracle_path: &WeightFile,
    forecasters: &[WeightFile],
    opts: &EvalOptions,
) -> Result<Evaluation> {
    let EvalOptions {
        split,
        flow,
        camera_height,
        sky_thresholds,
        viz,
        corridor,
        mirror_tta,
    } = *opts;
    corridor.check()?;
    let (_ovs, mut oracle, cfg): (nn::VarStore, Oracle, ModelConfig) = load_oracle(oracle_path)?;
    // Learned-pose models give depth up to scale: their metric rows use the camera height.
    let learned = load_checkpoint(oracle_path)?.options.pose_source == PoseSource::Learned;
    let mut nets: Vec<LoadedForecaster> = forecasters
        .iter()
        .map(|p| load_forecaster(p).map(|x| x.0))
        .collect::<Result<_>>()?;
    let sky_thresholds =
        set_sky_thresholds(&oracle_path.name, &mut oracle, &mut nets, sky_thresholds)?;
    anyhow::ensure!(
        !(mirror_tta && oracle.decoder.reads_motion_hint()),
        "mirror averaging is not built for an Oracle that reads the motion hint"
    );
    if let Some(n) = nets
        .iter()
        .find(|n| n.net.depth_decoder.sky_residual() && !cfg.sky_head)
    {
        anyhow::bail!(
            "{} corrects the Oracle's sky, but the oracle has no sky head",
            n.name
        );
    }
    let oracle_sky_head = oracle.decoder.has_sky_head();
    // Whether a sky head decided each forecaster's row, by (horizon, label).
    let sky_head_of: BTreeMap<(usize, String), bool> = nets
        .iter()
        .map(|n| {
            (
                (n.k, method_label(&n.name, n.k)),
                n.net.depth_decoder.has_sky_head(),
            )
        })
        .collect();
    let metric_height = learned.then_some(camera_height);
    let bags = dataset_bags(data, split)?;
    anyhow::ensure!(!bags.is_empty(), "no {split} bags in {}", data.display());
    let mut means: BTreeMap<(String, String, String), Mean> = BTreeMap::new();
    let mut images = 0;
    let (h, w) = (cfg.height, cfg.width);
    let mut per_scene: SceneTable = BTreeMap::new();
    let mut planner_scenes: BTreeMap<(String, String), BTreeMap<String, PlannerView>> =
        BTreeMap::new();
    let mut breakdown: BTreeMap<(String, String), ErrorBreakdown> = BTreeMap::new();
    for bag in &bags {
        let seq = load_sequence_with(bag, &cfg, DepthLabels::Load, super::train::dis_of(flow))?;
        let mut local: BTreeMap<(String, String, String), Mean> = BTreeMap::new();
        let mut planner: BTreeMap<(String, String), PlannerView> = BTreeMap::new();
        let n = seq.frames.len();
        tch::no_grad(|| -> Result<()> {
            // Each frame is encoded once; forecasts reuse the cached features.
            let normalised: Vec<Tensor> = seq
                .frames
                .iter()
                .map(|f| normalise(&f.image.unsqueeze(0)))
                .collect();
            let feats: Vec<Vec<Tensor>> = normalised
                .iter()
                .map(|i| oracle.encoder.forward(i))
                .collect();
            // The mirrored drive, when averaging over the mirror.
            let normalised_m: Vec<Tensor> = if mirror_tta {
                normalised.iter().map(|i| i.flip([-1])).collect()
            } else {
                Vec::new()
            };
            let feats_m: Vec<Vec<Tensor>> = normalised_m
                .iter()
                .map(|i| oracle.encoder.forward(i))
                .collect();
            // The Oracle's raw sky logits of each pass are kept for the forecasters that
            // correct them.
            let mut oracle_sky_m: Vec<Option<Tensor>> = Vec::new();
            let (oracle_depth, oracle_sky): (Vec<Tensor>, Vec<Option<Tensor>>) = feats
                .iter()
                .zip(&normalised)
                .enumerate()
                .map(|(t, (f, i))| {
                    // The flow as given: noise is a training augmentation.
                    let hint = oracle
                        .decoder
                        .reads_motion_hint()
                        .then(|| frame_motion_hint(&seq, t, 0.0).map(|h| h.unsqueeze(0)))
                        .flatten();
                    let (mut logit, sky) =
                        oracle
                            .decoder
                            .forward_parts(f, i, hint.as_ref(), Some(None));
                    let mut published_sky = sky.as_ref().map(|s| s.shallow_clone());
                    if mirror_tta {
                        let (logit_m, sky_m) = oracle.decoder.forward_parts(
                            &feats_m[t],
                            &normalised_m[t],
                            None,
                            Some(None),
                        );
                        logit = mirror_average(&logit, &logit_m);
                        published_sky = mirror_average_sky(sky.as_ref(), sky_m.as_ref());
                        oracle_sky_m.push(sky_m);
                    }
                    let published = sky_to_far(
                        &logit,
                        published_sky.as_ref(),
                        oracle.decoder.sky_threshold(),
                        oracle.decoder.surface_cap_logit(),
                    );
                    (
                        logit_to_depth(&published, cfg.min_depth, cfg.max_depth),
                        sky,
                    )
                })
                .unzip();
            // The Oracle on every frame with ground truth: the depth of the current frame,
            // the bound on every forecast (`k0`).
            for (t, d) in oracle_depth.iter().enumerate() {
                let Some(gt) = seq.frames[t].depth_gt.as_ref() else {
                    continue;
                };
                let pred = to_gt_size(d, seq.source_size);
                if let Some(m) = Metrics::of(gt, &median_scaled(gt, &pred)) {
                    local
                        .entry(("median".into(), "k0".into(), "oracle".into()))
                        .or_default()
                        .add(m);
                }
                let metric =
                    as_published(&seq, &pred, metric_height, cfg.far_depth, oracle_sky_head);
                if let Some(m) = Metrics::of(gt, &metric) {
                    local
                        .entry(("metric".into(), "k0".into(), "oracle".into()))
                        .or_default()
                        .add(m);
                }
                if let Some(intr) = source_intrinsics(&seq) {
                    planner
                        .entry(("k0".into(), "oracle".into()))
                        .or_default()
                        .add_in(&corridor, gt, &metric, seq.source_size, intr);
                    breakdown
                        .entry(("k0".into(), "oracle".into()))
                        .or_default()
                        .add(gt, &metric, seq.source_size, intr);
                }
            }
            let horizons: std::collections::BTreeSet<usize> = nets.iter().map(|n| n.k).collect();
            for &k in &horizons {
                let hk = format!("k{k}");
                let encode_flows = |mirrored: bool| -> BTreeMap<usize, Vec<Vec<Tensor>>> {
                    nets.iter()
                        .filter(|n| n.k == k)
                        .enumerate()
                        .map(|(i, net)| {
                            (
                                i,
                                seq.frames
                                    .iter()
                                    .map(|f| {
                                        let flow = f.flow.unsqueeze(0);
                                        let flow = if mirrored {
                                            crate::data::mirror_flow(&flow)
                                        } else {
                                            flow
                                        };
                                        net.net.encode_flow(&flow)
                                    })
                                    .collect(),
                            )
                        })
                        .collect()
                };
                let flows = encode_flows(false);
                let flows_m = if mirror_tta {
                    encode_flows(true)
                } else {
                    BTreeMap::new()
                };
                for t in cfg.span() - 1..n.saturating_sub(k) {
                    let Some(gt) = seq.frames[t + k].depth_gt.as_ref() else {
                        continue;
                    };
                    let copy_last = to_gt_size(&oracle_depth[t], seq.source_size);
                    let mut preds: Vec<(String, Vec<f32>)> = vec![
                        ("copy_last".into(), copy_last),
                        (
                            "oracle".into(),
                            to_gt_size(&oracle_depth[t + k], seq.source_size),
                        ),
                    ];
                    // The constant-velocity motions, once for the Oracle's depth and the
                    // true depth; drives without odometry have none.
                    let cv_motions = [
                        ("cv_warp", constant_velocity_motion(&seq, t, k)),
                        ("cv_warp_horizon", horizon_velocity_motion(&seq, t, k)),
                    ];
                    for (name, m) in &cv_motions {
                        if let Some(cv) = m.as_ref().and_then(|m| warp_by(&seq, &preds[0].1, m)) {
                            preds.push(((*name).into(), cv));
                        }
                    }
                    // Headroom: what perfect current depth would give (ground truth of t,
                    // copied, and warped by constant velocity and by the true ego-motion).
                    if let Some(gt_t) = seq.frames[t].depth_gt.as_ref() {
                        preds.push(("ref_gt_copy_last".into(), gt_t.clone()));
                        for (name, m) in &cv_motions {
                            if let Some(cv) = m.as_ref().and_then(|m| warp_by(&seq, gt_t, m)) {
                                preds.push((format!("ref_gt_{name}"), cv));
                            }
                        }
                        if let Some(warped) =
                            true_motion(&seq, t, k).and_then(|m| warp_by(&seq, gt_t, &m))
                        {
                            preds.push(("ref_gt_true_warp".into(), warped));
                        }
                    }
                    let idx = window(&cfg, t);
                    // The window's ego-motion, once for the forecasters that read it (and
                    // mirrored with the drive for the mirrored pass).
                    let reads_ego = nets.iter().any(|n| n.k == k && n.net.reads_ego_motion());
                    let ego_of = |mirrored: bool| -> Result<Tensor> {
                        let ego =
                            crate::data::ego_motion(&seq, &idx, mirrored).with_context(|| {
                                format!(
                                "{}: a forecaster reads the ego-motion, but frame {t}'s window \
                                 has a frame without a camera pose on /tf",
                                bag.display()
                            )
                            })?;
                        Ok(ego.unsqueeze(0))
                    };
                    let ego = reads_ego.then(|| ego_of(false)).transpose()?;
                    let ego_m = (reads_ego && mirror_tta)
                        .then(|| ego_of(true))
                        .transpose()?;
                    for (i, net) in nets.iter().filter(|n| n.k == k).enumerate() {
                        let pass = |feats: &[Vec<Tensor>],
                                    flows: &BTreeMap<usize, Vec<Vec<Tensor>>>,
                                    image: &Tensor,
                                    sky_t: Option<&Tensor>,
                                    ego: Option<&Tensor>| {
                            let rgb: Vec<Vec<Tensor>> = idx
                                .iter()
                                .map(|&j| feats[j].iter().map(|x| x.shallow_clone()).collect())
                                .collect();
                            let fl: Vec<Vec<Tensor>> = idx
                                .iter()
                                .map(|&j| flows[&i][j].iter().map(|x| x.shallow_clone()).collect())
                                .collect();
                            net.net
                                .forward_with_ego(&rgb, &fl, (image, sky_t), ego, h, w)
                        };
                        let out = pass(
                            &feats,
                            &flows,
                            &normalised[t],
                            oracle_sky[t].as_ref(),
                            ego.as_ref(),
                        );
                        let published = if mirror_tta {
                            let out_m = pass(
                                &feats_m,
                                &flows_m,
                                &normalised_m[t],
                                oracle_sky_m[t].as_ref(),
                                ego_m.as_ref(),
                            );
                            out.published_logit_mirror_averaged(&out_m)
                        } else {
                            out.published_logit()
                        };
                        let depth = logit_to_depth(&published, cfg.min_depth, cfg.max_depth);
                        preds.push((
                            method_label(&net.name, k),
                            to_gt_size(&depth, seq.source_size),
                        ));
                    }
                    if let Some(dir) = viz.filter(|_| t % 15 == 0) {
                        write_strip(dir, &seq, t, k, gt, &preds)?;
                    }
                    for (method, pred) in &preds {
                        if let Some(m) = Metrics::of(gt, &median_scaled(gt, pred)) {
                            local
                                .entry(("median".into(), hk.clone(), method.clone()))
                                .or_default()
                                .add(m);
                        }
                        // As published (the references are exact); copy-last and CV warp are
                        // the Oracle's depth.
                        let metric = if method.starts_with("ref_") {
                            pred.clone()
                        } else {
                            let sky_head = sky_head_of.get(&(k, method.clone()));
                            let sky_head = *sky_head.unwrap_or(&oracle_sky_head);
                            as_published(&seq, pred, metric_height, cfg.far_depth, sky_head)
                        };
                        if let Some(m) = Metrics::of(gt, &metric) {
                            local
                                .entry(("metric".into(), hk.clone(), method.clone()))
                                .or_default()
                                .add(m);
                        }
                        if let Some(intr) = source_intrinsics(&seq) {
                            planner
                                .entry((hk.clone(), method.clone()))
                                .or_default()
                                .add_in(&corridor, gt, &metric, seq.source_size, intr);
                            if method == "defnet" || method == "copy_last" {
                                breakdown
                                    .entry((hk.clone(), method.clone()))
                                    .or_default()
                                    .add(gt, &metric, seq.source_size, intr);
                            }
                        }
                    }
                    images += 1;
                }
            }
            Ok(())
        })?;
        for (key, m) in local {
            per_scene
                .entry(key.clone())
                .or_default()
                .insert(seq.name.clone(), m.get().abs_rel);
            means.entry(key).or_default().merge(&m);
        }
        for (key, p) in planner {
            planner_scenes
                .entry(key)
                .or_default()
                .insert(seq.name.clone(), p);
        }
    }
    let mut table: Table = BTreeMap::new();
    for ((scale, k, method), m) in means {
        table
            .entry(scale)
            .or_default()
            .entry(k)
            .or_default()
            .insert(method, m.get());
    }
    Ok(Evaluation {
        table,
        scenes: per_scene,
        planner_scenes,
        images,
        breakdown,
        sky_thresholds,
        corridor,
        mirror_tta,
    })
}

/// How a learned pose net's frame-to-frame motion compares with the bags' /tf.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct PoseCheck {
    /// Consecutive frame pairs compared (the camera moved more than 5 cm).
    pub pairs: usize,
    /// Mean cosine between the predicted and the /tf translation direction (1: same).
    pub direction_cos: f64,
    /// Median of |t_pred| / |t_tf|: the learned scale (free: the depth has the same factor).
    pub scale: f64,
    /// Median spread of that ratio, |ratio / scale - 1|: 0 when the scale is consistent.
    pub scale_spread: f64,
}

/// [`PoseCheck`] of the pose net saved with a learned-pose Oracle, on `split` of `data` (the
/// split `eval` scores, so that choosing on val never reads test); `None` for
/// odometry-trained Oracles or drives without /tf.
pub fn pose_check(data: &Path, split: &str, oracle_path: &WeightFile) -> Result<Option<PoseCheck>> {
    use super::train::{load_pose_net, pair_flow};
    let o = load_checkpoint(oracle_path)?;
    if o.options.pose_source != PoseSource::Learned {
        return Ok(None);
    }
    let net = load_pose_net(oracle_path, tch::Device::Cpu)?;
    let (mut cos, mut ratios) = (Vec::new(), Vec::new());
    for bag in dataset_bags(data, split)? {
        let seq = load_sequence(&bag, &o.config, DepthLabels::Never)?;
        tch::no_grad(|| {
            for t in 1..seq.frames.len() {
                let Some(odo) = relative_pose(&seq, t - 1, t) else {
                    continue;
                };
                let (src, tgt) = (
                    seq.frames[t - 1].image.unsqueeze(0),
                    seq.frames[t].image.unsqueeze(0),
                );
                let flow = pair_flow(&seq, t - 1, t).unsqueeze(0);
                let pred = net.forward(&src, &tgt, Some(&flow)).squeeze_dim(0);
                let tr = |m: &Tensor| {
                    Vec::<f32>::try_from(&m.narrow(0, 0, 3).select(1, 3).contiguous())
                        .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
                        .unwrap_or_else(|_| Vector3::zeros())
                };
                let (tp, to) = (tr(&pred), tr(&odo));
                if to.norm() > 0.05 && tp.norm() > 0.0 {
                    cos.push(tp.dot(&to) / (tp.norm() * to.norm()));
                    ratios.push((tp.norm() / to.norm()) as f32);
                }
            }
        });
    }
    if cos.is_empty() {
        return Ok(None);
    }
    let scale = median(ratios.clone()) as f64;
    let spread = median(
        ratios
            .iter()
            .map(|r| ((*r as f64 / scale) - 1.0).abs() as f32)
            .collect(),
    ) as f64;
    Ok(Some(PoseCheck {
        pairs: cos.len(),
        direction_cos: cos.iter().sum::<f64>() / cos.len() as f64,
        scale,
        scale_spread: spread,
    }))
}

/// PNG strip for a person: frame t | ground truth t+k | forecast | Copy-Last | forecast error
/// (|pred - gt| / gt, black 0 to bright 0.5; median-scaled).
fn write_strip(
    dir: &Path,
    seq: &Sequence,
    t: usize,
    k: usize,
    gt: &[f32],
    preds: &[(String, Vec<f32>)],
) -> Result<()> {
    use crate::viz::{colour_map_image, depth_image};
    std::fs::create_dir_all(dir)?;
    let (w, h) = seq.source_size;
    let find = |name: &str| {
        preds
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, p)| median_scaled(gt, p))
    };
    let (Some(forecast), Some(copy_last)) = (find("defnet"), find("copy_last")) else {
        return Ok(());
    };
    let img = seq.frames[t].image.unsqueeze(0).upsample_bilinear2d(
        [h as i64, w as i64],
        false,
        None,
        None,
    );
    let rgb: Vec<u8> = Vec::<f32>::try_from(
        &(img
            .squeeze_dim(0)
            .permute([1, 2, 0])
            .contiguous()
            .view([-1])
            * 255.0),
    )
    .unwrap_or_default()
    .iter()
    .map(|v| v.clamp(0.0, 255.0) as u8)
    .collect();
    let error: Vec<f32> = gt
        .iter()
        .zip(&forecast)
        .map(|(g, p)| {
            if g.is_finite() && *g < MAX_EVAL_DEPTH {
                ((p - g).abs() / g / 0.5).min(1.0)
            } else {
                f32::NAN
            }
        })
        .collect();
    let tiles = [
        image::RgbImage::from_raw(w, h, rgb).unwrap_or_else(|| image::RgbImage::new(w, h)),
        depth_image(gt, w, h, 2.0, MAX_EVAL_DEPTH),
        depth_image(&forecast, w, h, 2.0, MAX_EVAL_DEPTH),
        depth_image(&copy_last, w, h, 2.0, MAX_EVAL_DEPTH),
        colour_map_image(&error, w, h),
    ];
    let mut strip = image::RgbImage::new(w * tiles.len() as u32, h);
    for (i, tile) in tiles.iter().enumerate() {
        for (x, y, p) in tile.enumerate_pixels() {
            strip.put_pixel(i as u32 * w + x, y, *p);
        }
    }
    strip.save(dir.join(format!("{}_t{t:03}_k{k}.png", seq.name)))?;
    Ok(())
}

/// The table as Markdown, with the fraction of the Copy-Last -> Oracle AbsRel gap each
/// forecaster closes.
pub fn markdown(table: &Table) -> String {
    let mut s = String::new();
    for (scale, horizons) in table {
        for (k, methods) in horizons {
            s += &format!("\n**{k}, {scale} scaling**\n\n| method | AbsRel | SqRel | RMSE | RMSE log | d<1.25 | d<1.25^2 | d<1.25^3 | gap closed |\n|---|---|---|---|---|---|---|---|---|\n");
            let (cl, or) = (
                methods.get("copy_last").map(|m| m.abs_rel),
                methods.get("oracle").map(|m| m.abs_rel),
            );
            for (name, m) in methods {
                let gap = match (cl, or) {
                    (Some(c), Some(o))
                        if !["copy_last", "oracle"].contains(&name.as_str())
                            && !name.starts_with("ref_")
                            && (c - o).abs() > 1e-9 =>
                    {
                        format!("{:.2}", (c - m.abs_rel) / (c - o))
                    }
                    _ => String::new(),
                };
                s += &format!(
                    "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {gap} |\n",
                    m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3
                );
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sky_threshold_overrides_reach_the_networks() {
        let set = crate::weights::WeightSet::Builtin;
        let (_vs, mut oracle, cfg) = load_oracle(set.oracle()).unwrap();
        let mut nets: Vec<LoadedForecaster> = set
            .forecasters()
            .unwrap()
            .iter()
            .map(|f| load_forecaster(f).unwrap().0)
            .collect();
        let over: Vec<SkyThreshold> = ["-50", "defnet_k5=7"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        let now = set_sky_thresholds("oracle", &mut oracle, &mut nets, &over).unwrap();
        let want: BTreeMap<String, f64> =
            [("defnet_k10", -50.0), ("defnet_k5", 7.0), ("oracle", -50.0)]
                .into_iter()
                .map(|(n, t)| (n.to_string(), t))
                .collect();
        assert_eq!(now, want);
        assert_eq!(oracle.decoder.sky_threshold(), -50.0);
        // What a forecast publishes follows the new threshold: at -50 all of it is +inf.
        tch::manual_seed(3);
        let (h, w) = (cfg.height, cfg.width);
        let image = normalise(&Tensor::rand(
            [1, 3, h, w],
            (tch::Kind::Float, tch::Device::Cpu),
        ));
        let flow = Tensor::zeros([1, 2, h, w], (tch::Kind::Float, tch::Device::Cpu));
        let k10 = nets.iter().find(|n| n.name == "defnet_k10").unwrap();
        let out = tch::no_grad(|| {
            let rgb = oracle.encoder.forward(&image);
            let sky_t = oracle
                .decoder
                .forward_parts(&rgb, &image, None, Some(None))
                .1;
            let window: Vec<Vec<Tensor>> = (0..cfg.window)
                .map(|_| rgb.iter().map(Tensor::shallow_clone).collect())
                .collect();
            let flows: Vec<Vec<Tensor>> = (0..cfg.window)
                .map(|_| k10.net.encode_flow(&flow))
                .collect();
            k10.net
                .forward(&window, &flows, (&image, sky_t.as_ref()), h, w)
        });
        assert_eq!(out.sky_threshold, -50.0);
        let depth = logit_to_depth(&out.published_logit(), cfg.min_depth, cfg.max_depth);
        let far = depth.ge(cfg.far_depth).all().int64_value(&[]);
        assert_eq!(far, 1, "every pixel beyond far_depth: published +inf");
        // An override naming a network without a sky head, or none of the set, is refused.
        let bad: Vec<SkyThreshold> = vec!["defnet_k3=1".parse().unwrap()];
        assert!(set_sky_thresholds("oracle", &mut oracle, &mut nets, &bad).is_err());
    }

    #[test]
    fn sky_published_as_a_surface_is_split_at_the_skyline() {
        // 8 x 1: a surface in column 0, sky in 1..8, all published at 10 m. The sky within
        // SKYLINE_PX (2) columns of the surface is the skyline's: columns 1 and 2.
        let mut gt = vec![f32::INFINITY; 8];
        gt[0] = 20.0;
        let mut p = PlannerView::default();
        p.add(&gt, &[10.0; 8], (8, 1), [4.0, 4.0, 4.0, 0.5]);
        assert_eq!((p.sky_pixels, p.sky_as_surface), (7, 7));
        assert_eq!(p.sky_as_surface_at_skyline, SKYLINE_PX);
        assert_eq!((p.surface_pixels, p.surface_as_sky), (1, 0));
        // The other way: the surface column published +inf, next to the sky; a second
        // surface 30 m away, 3 columns from the sky, published +inf too.
        let gt = [
            20.0,
            f32::INFINITY,
            f32::INFINITY,
            30.0,
            30.0,
            30.0,
            30.0,
            30.0,
        ];
        let mut pred = [10.0f32; 8];
        pred[0] = f32::INFINITY;
        pred[5] = f32::INFINITY;
        let mut p = PlannerView::default();
        p.add(&gt, &pred, (8, 1), [4.0, 4.0, 4.0, 0.5]);
        assert_eq!((p.surface_pixels, p.surface_as_sky), (6, 2));
        assert_eq!(p.surface_as_sky_at_skyline, 1);
        assert_eq!(p.surface_as_sky_near, 2);
    }

    /// 64 x 32 px (size, intrinsics, true depth): a flat road 1.65 m below the camera, a wall
    /// 12 m ahead in the centre columns, sky above.
    fn road_and_wall() -> (usize, usize, [f64; 4], Vec<f32>) {
        let (w, h) = (64usize, 32usize);
        let intr = [32.0, 32.0, 31.5, 15.5];
        let mut gt = vec![f32::INFINITY; w * h];
        for v in 16..h {
            for u in 0..w {
                gt[v * w + u] = (32.0 * 1.65 / (v as f64 - 15.5)) as f32;
            }
        }
        for v in 0..h {
            for u in 28..36 {
                gt[v * w + u] = gt[v * w + u].min(12.0);
            }
        }
        (w, h, intr, gt)
    }

    #[test]
    fn a_higher_kerb_takes_road_published_too_near_for_road() {
        let (w, h, intr, gt) = road_and_wall();
        // Road 4.0-4.2 m ahead (rows 28-29) published at 3 m: 0.38-0.48 m above the ground.
        let mut pred = gt.clone();
        for v in 28..30 {
            for u in 30..32 {
                pred[v * w + u] = 3.0;
            }
        }
        let size = (w as u32, h as u32);
        let mut kerb_03 = PlannerView::default();
        kerb_03.add(&gt, &pred, size, intr);
        assert_eq!((kerb_03.within_15, kerb_03.phantoms), (0, 1));
        let c = Corridor {
            min_height_m: 0.5,
            ..Corridor::default()
        };
        let mut kerb_05 = PlannerView::default();
        kerb_05.add_in(&c, &gt, &pred, size, intr);
        assert_eq!((kerb_05.within_15, kerb_05.phantoms), (1, 0));
    }

    #[test]
    fn planner_misses_are_traced_to_what_the_truth_has_there() {
        let (w, h, intr, gt) = road_and_wall();
        let mut p = PlannerView::default();
        p.add(&gt, &gt, (w as u32, h as u32), intr);
        assert_eq!((p.within_15, p.nearer, p.farther), (1, 0, 0));
        // Road 4.2 m ahead (rows 28-29) published at 2 m rises 0.87 m above the ground: a
        // phantom made of road.
        let mut pred = gt.clone();
        for v in 28..30 {
            for u in 30..32 {
                pred[v * w + u] = 2.0;
            }
        }
        p.add(&gt, &pred, (w as u32, h as u32), intr);
        assert_eq!((p.nearer, p.phantoms), (1, 1));
        assert_eq!(
            p.nearer_from,
            MissCause {
                ground: 1,
                ..MissCause::default()
            }
        );
        // Sky beside the wall (rows 12-13, columns 20-21) published at 2 m: 1.9 m up and
        // 0.7 m left of the axis, a phantom made of sky.
        let mut sky = gt.clone();
        for v in 12..14 {
            for u in 20..22 {
                sky[v * w + u] = 2.0;
            }
        }
        p.add(&gt, &sky, (w as u32, h as u32), intr);
        assert_eq!(
            p.nearer_from,
            MissCause {
                ground: 1,
                sky: 1,
                ..MissCause::default()
            }
        );
        // The same published at 20 m: 4.4 m up, overhead, not an obstacle.
        let overhead: Vec<f32> = sky
            .iter()
            .map(|&d| if d == 2.0 { 20.0 } else { d })
            .collect();
        p.add(&gt, &overhead, (w as u32, h as u32), intr);
        assert_eq!((p.nearer, p.within_15), (2, 2));
        // The wall itself published at 20 m: a miss on the far side.
        let pred: Vec<f32> = gt
            .iter()
            .map(|&d| if d == 12.0 { 20.0 } else { d })
            .collect();
        p.add(&gt, &pred, (w as u32, h as u32), intr);
        assert_eq!((p.nearer, p.farther, p.forecasts), (2, 1, 5));
    }

    #[test]
    fn breakdown_by_hand() {
        // A 1x4 image on the optical axis row (cy = 0): nothing there is road (a point on
        // the axis is 1.65 m above the ground). Then a 2x1 image whose second row, at
        // v - cy = 1 with fy = 1, puts a 2 m point on the ground (1.65 - 2 < 0.3): road.
        let intr = [1.0, 1.0, 0.0, 0.0];
        let mut b = ErrorBreakdown::default();
        let gt = [5.0f32, 15.0, 30.0, f32::INFINITY];
        b.add(&gt, &[4.0, 18.0, 30.0, 1.0], (4, 1), intr);
        assert_eq!(b.pixels, [1, 1, 1, 0, 0, 3]);
        assert!((b.abs_rel[0] - 0.2).abs() < 1e-6 && (b.under[0] - 0.2).abs() < 1e-6);
        assert!((b.abs_rel[1] - 0.2).abs() < 1e-6 && b.under[1] == 0.0);
        assert!(b.abs_rel[2].abs() < 1e-9);
        assert!((b.abs_rel[5] - 0.4).abs() < 1e-6);
        b.add(&[50.0, 2.0], &[50.0, 1.0], (1, 2), intr);
        assert_eq!(b.pixels, [2, 1, 1, 1, 1, 4]);
        assert!((b.abs_rel[4] - 0.5).abs() < 1e-6 && (b.under[4] - 0.5).abs() < 1e-6);
        let md = breakdown_markdown(&BTreeMap::from([(("k0".into(), "oracle".into()), b)]));
        // 5 pixels, 0-10 m holds 2 of them and 0.7 of the 0.9 AbsRel summed.
        assert!(
            md.contains("| k0 | oracle | 0.40 / 0.350 / 0.78 / 1.00 |"),
            "{md}"
        );
    }

    #[test]
    fn metrics_by_hand() {
        let gt = [10.0f32, 20.0, f32::INFINITY, 90.0];
        let pred = [12.0f32, 20.0, 5.0, 1.0];
        let m = Metrics::of(&gt, &pred).unwrap();
        assert!((m.abs_rel - 0.1).abs() < 1e-9); // (0.2 + 0) / 2
        assert!((m.sq_rel - 0.2).abs() < 1e-9); // (4/10 + 0) / 2
        assert!((m.rmse - 2f64.sqrt()).abs() < 1e-9);
        assert_eq!((m.a1, m.a2, m.a3), (1.0, 1.0, 1.0));
        assert!(Metrics::of(&[f32::INFINITY], &[1.0]).is_none());
        let scaled = median_scaled(&[10.0, 20.0, 30.0], &[1.0, 2.0, 3.0]);
        assert!(Metrics::of(&[10.0, 20.0, 30.0], &scaled).unwrap().abs_rel < 1e-6);
    }

    #[test]
    fn beyond_range_is_published_as_infinity_and_scored_as_the_cap() {
        let mut d = vec![5.0f32, 79.9, 80.0, 95.0];
        crate::nets::far_to_infinity_slice(&mut d, 80.0);
        assert_eq!(d, vec![5.0, 79.9, f32::INFINITY, f32::INFINITY]);
        let t = crate::nets::far_to_infinity(&Tensor::from_slice(&[5.0f32, 80.0]), 80.0);
        assert_eq!(Vec::<f32>::try_from(&t).unwrap(), vec![5.0, f32::INFINITY]);
        // A surface at 50 m published as +inf scores as 80 m; NaN (unknown) is left out.
        let m = Metrics::of(&[50.0, 10.0], &[f32::INFINITY, f32::NAN]).unwrap();
        assert!((m.abs_rel - 0.6).abs() < 1e-9, "{m:?}");
    }

    #[test]
    fn pooled_ratio_weighs_scenes_by_their_pixels_and_its_interval_holds_it() {
        // 1 of 10 and 30 of 100: pooled 31 / 110, not the mean of 0.1 and 0.3.
        let scenes = [(1.0, 10.0), (30.0, 100.0)];
        let (r, lo, hi) = bootstrap_ratio(&scenes, 2000, 0).expect("scenes");
        assert!((r - 31.0 / 110.0).abs() < 1e-12);
        assert!(lo <= r && r <= hi);
        assert!(
            (lo - 0.1).abs() < 1e-12 && (hi - 0.3).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert!(bootstrap_ratio(&[(0.0, 0.0)], 100, 0).is_none());
        // Per-scene views merge into the counts of one view over both.
        let (h, w, intr, gt) = road_and_wall();
        let (mut a, mut b, mut both) = (
            PlannerView::default(),
            PlannerView::default(),
            PlannerView::default(),
        );
        let near: Vec<f32> = gt.iter().map(|d| d * 0.4).collect();
        a.add(&gt, &gt, (w as u32, h as u32), intr);
        b.add(&gt, &near, (w as u32, h as u32), intr);
        both.add(&gt, &gt, (w as u32, h as u32), intr);
        both.add(&gt, &near, (w as u32, h as u32), intr);
        let scenes = BTreeMap::from([(
            ("k5".to_string(), "defnet".to_string()),
            BTreeMap::from([("s0".to_string(), a), ("s1".to_string(), b)]),
        )]);
        // Of two scenes of one forecast each, one phantom: pooled 0.5, the interval [0, 1].
        let md = planner_scene_markdown(&scenes);
        assert!(md.contains("over 2 scenes"), "{md}");
        assert!(md.contains("| 0.500 [0.000, 1.000] |"), "{md}");
        a.merge(&b);
        assert_eq!(a, both);
        assert_eq!((a.forecasts, a.phantoms), (2, 1));
    }

    #[test]
    fn bootstrap_interval_holds_the_mean_and_narrows_with_agreeing_scenes() {
        let spread = [0.1, 0.3, 0.2, 0.4, 0.25, 0.15];
        let (m, lo, hi) = bootstrap_mean(&spread, 2000, 0).unwrap();
        assert!((m - 0.233_333).abs() < 1e-5);
        assert!(lo < m && m < hi && lo >= 0.1 && hi <= 0.4, "{lo} {m} {hi}");
        let (_, lo2, hi2) = bootstrap_mean(&[0.2; 6], 2000, 0).unwrap();
        assert!(
            (lo2 - 0.2).abs() < 1e-12 && (hi2 - 0.2).abs() < 1e-12,
            "{lo2} {hi2}"
        );
        assert_eq!(
            bootstrap_mean(&spread, 500, 7),
            bootstrap_mean(&spread, 500, 7)
        );
        assert!(bootstrap_mean(&[], 10, 0).is_none());
        let a: BTreeMap<String, f64> = [("s1".into(), 0.3), ("s2".into(), 0.5)].into();
        let b: BTreeMap<String, f64> = [("s2".into(), 0.1), ("s3".into(), 0.9)].into();
        assert_eq!(paired_differences(&a, &b), vec![0.4]);
    }

    /// True depth of a static scene (a ground plane 1.65 m below the camera and a wall at
    /// `wall` metres, sky above) seen by a pinhole camera: metres along the optical axis.
    fn static_scene(h: usize, w: usize, intr: [f64; 4], wall: f64) -> Vec<f32> {
        let [fx, fy, cx, cy] = intr;
        let mut d = vec![f32::INFINITY; h * w];
        for v in 0..h {
            for u in 0..w {
                let (x, y) = ((u as f64 - cx) / fx, (v as f64 - cy) / fy);
                // Ground: y = 1.65 (camera y down), so z = 1.65 / y; the wall's x > 2 m side
                // is a facade at x = 4 m: z = 4 / x.
                let mut z = f64::INFINITY;
                if y > 1e-6 {
                    z = z.min(defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M / y);
                }
                if x > 1e-6 {
                    z = z.min(4.0 / x);
                }
                z = z.min(wall);
                if y < -0.05 && x.abs() < 0.2 {
                    z = f64::INFINITY; // a gap in the wall: sky
                }
                d[v * w + u] = z as f32;
            }
        }
        d
    }

    /// A drive whose camera poses (`T_world_camera`) are `poses`, one frame each.
    fn drive_along(poses: &[Isometry3<f64>]) -> Sequence {
        let zeros = |s: [i64; 3]| Tensor::zeros(s, (tch::Kind::Float, tch::Device::Cpu));
        Sequence {
            name: "drive".into(),
            frames: poses
                .iter()
                .enumerate()
                .map(|(i, p)| crate::data::Frame {
                    stamp_ns: i as i64 * 100_000_000,
                    image: zeros([3, 2, 2]),
                    flow: zeros([2, 2, 2]),
                    pose: Some(*p),
                    depth_gt: None,
                })
                .collect(),
            k: Tensor::eye(3, (tch::Kind::Float, tch::Device::Cpu)),
            source_size: (2, 2),
        }
    }

    #[test]
    fn the_velocity_over_the_horizon_averages_the_cameras_jitter_out() {
        // A constant step of 1 m along the optical axis and a 0.01 rad turn per frame (10
        // fps), with a pitch jitter of `a` rad at 3 Hz on top.
        let step = Isometry3::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 1.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.01, 0.0),
        );
        let pose = |i: usize, a: f64| {
            let jitter = a * (2.0 * std::f64::consts::PI * 3.0 * i as f64 / 10.0).sin();
            let drive = (0..i).fold(Isometry3::identity(), |p, _| p * step);
            drive * nalgebra::UnitQuaternion::from_euler_angles(jitter, 0.0, 0.0)
        };
        let error = |m: Isometry3<f64>, truth: Isometry3<f64>| {
            let e = m.inverse() * truth;
            e.rotation.angle() + e.translation.vector.norm()
        };
        let smooth = drive_along(&(0..30).map(|i| pose(i, 0.0)).collect::<Vec<_>>());
        let shaky = drive_along(&(0..30).map(|i| pose(i, 0.005)).collect::<Vec<_>>());
        for k in [5, 10] {
            let (mut one_step, mut horizon) = (0.0, 0.0);
            for t in 10..18 {
                // Without jitter both are the motion itself (a constant turn is exact).
                let truth = true_motion(&smooth, t, k).expect("poses");
                let cv = constant_velocity_motion(&smooth, t, k).expect("poses");
                let hv = horizon_velocity_motion(&smooth, t, k).expect("poses");
                assert!(
                    error(cv, truth) < 1e-9 && error(hv, truth) < 1e-9,
                    "k={k} t={t}"
                );
                let truth = true_motion(&shaky, t, k).expect("poses");
                one_step += error(
                    constant_velocity_motion(&shaky, t, k).expect("poses"),
                    truth,
                );
                horizon += error(horizon_velocity_motion(&shaky, t, k).expect("poses"), truth);
            }
            assert!(horizon < 0.5 * one_step, "k={k}: {horizon} vs {one_step}");
        }
        // A drive younger than the horizon: the motion so far, scaled to the horizon.
        let straight: Vec<Isometry3<f64>> = (0..12)
            .map(|i| Isometry3::translation(0.0, 0.0, i as f64))
            .collect();
        let young = drive_along(&straight);
        let truth = true_motion(&young, 3, 5).expect("poses");
        let hv = horizon_velocity_motion(&young, 3, 5).expect("poses");
        assert!(error(hv, truth) < 1e-9);
        assert!(horizon_velocity_motion(&young, 0, 5).is_none());
    }

    #[test]
    fn forward_warp_by_the_true_motion_beats_copy_last_on_a_static_scene() {
        let (h, w) = (64usize, 128usize);
        let intr = [74.0, 74.0, 63.5, 31.5];
        // The camera drives 1 m per frame forward; k = 5 frames ahead the wall is 5 m nearer.
        let now = static_scene(h, w, intr, 40.0);
        let later = static_scene(h, w, intr, 35.0);
        let motion = Isometry3::translation(0.0, 0.0, -5.0);
        let warped = forward_warp_depth(&now, h, w, intr, &motion);
        let copy = Metrics::of(&later, &now).unwrap().abs_rel;
        let warp = Metrics::of(&later, &warped).unwrap().abs_rel;
        assert!(warp < 0.5 * copy, "warp {warp} vs copy-last {copy}");
        // Sky is never splatted: the gap in the wall stays +inf, not covered by a surface.
        let gap = (10 * w) + 64;
        assert!(now[gap].is_infinite() && warped[gap].is_infinite());
        // No motion: the warp is the identity.
        let same = forward_warp_depth(&now, h, w, intr, &Isometry3::identity());
        assert!(same
            .iter()
            .zip(&now)
            .all(|(a, b)| a == b || (a - b).abs() < 1e-4));
    }
}
