//! Evaluation as the paper does it: the seven standard metrics on the test split at each
//! horizon, against Oracle, Copy-Last and a constant-velocity-warp baseline, with per-image
//! median scaling and, separately, in metric scale (raw output of odometry-trained models).

use super::config::ModelConfig;
use super::data::{dataset_bags, load_sequence, relative_pose, window, DepthLabels, Sequence};
use super::nets::{logit_to_depth, normalise, DeFNet, Oracle};
use super::preprocess::rescale_intrinsics;
use super::scale::camera_height_scale;
use super::train::{load_checkpoint, load_oracle, PoseSource};
use anyhow::{Context, Result};
use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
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
            if !(g.is_finite() && g > MIN_EVAL_DEPTH && g < MAX_EVAL_DEPTH && p.is_finite()) {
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
        let s = &mut self.sum;
        s.a1 += m.a1;
        s.a2 += m.a2;
        s.a3 += m.a3;
        s.abs_rel += m.abs_rel;
        s.sq_rel += m.sq_rel;
        s.rmse += m.rmse;
        s.rmse_log += m.rmse_log;
        self.n += 1;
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

/// Camera height of the synthetic drives (`defnet synth --camera-height`), metres.
pub const SYNTH_CAMERA_HEIGHT: f64 = 1.65;

/// `pred` (at the ground truth's size) scaled so its fitted ground plane lies
/// `camera_height` below the camera; unchanged when no ground plane is found.
fn camera_height_scaled(seq: &Sequence, pred: &[f32], camera_height: f64) -> Vec<f32> {
    let k = Vec::<f32>::try_from(&seq.k.contiguous().view([-1])).unwrap_or_default();
    if k.len() != 9 {
        return pred.to_vec();
    }
    let (mw, mh) = (
        seq.frames[0].image.size()[2] as u32,
        seq.frames[0].image.size()[1] as u32,
    );
    let intr = rescale_intrinsics(
        [k[0] as f64, k[4] as f64, k[2] as f64, k[5] as f64],
        (mw, mh),
        seq.source_size,
    );
    let (w, h) = (seq.source_size.0 as usize, seq.source_size.1 as usize);
    match camera_height_scale(pred, w, h, intr, camera_height) {
        Some(f) => pred.iter().map(|p| p * f as f32).collect(),
        None => pred.to_vec(),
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

/// Depth of frame t forward-warped by the ego-motion of the last frame step extrapolated k
/// steps (constant velocity), z-buffered; holes keep the unwarped depth. `None` without
/// odometry for frames t-1 and t.
pub fn constant_velocity_warp(
    seq: &Sequence,
    t: usize,
    k: usize,
    depth: &[f32],
    h: usize,
    w: usize,
) -> Option<Vec<f32>> {
    let kv = Vec::<f32>::try_from(&seq.k.contiguous().view([-1])).unwrap_or_default();
    let kmat = Matrix3::from_row_slice(&kv.iter().map(|&x| x as f64).collect::<Vec<_>>());
    let kinv = kmat.try_inverse().unwrap_or_else(Matrix3::identity);
    let step = seq.frames[t].pose?.inverse() * seq.frames[t - 1].pose?; // T_{t, t-1}
    let mut motion = nalgebra::Isometry3::identity();
    for _ in 0..k {
        motion = step * motion;
    }
    let mut out = vec![f32::INFINITY; h * w];
    for v in 0..h {
        for u in 0..w {
            let d = depth[v * w + u] as f64;
            let p = motion * Point3::from(kinv * Vector3::new(u as f64, v as f64, 1.0) * d);
            if p.z <= 1e-3 {
                continue;
            }
            let q = kmat * p.coords;
            let (u2, v2) = ((q.x / q.z).round(), (q.y / q.z).round());
            if u2 >= 0.0 && v2 >= 0.0 && (u2 as usize) < w && (v2 as usize) < h {
                let i = v2 as usize * w + u2 as usize;
                out[i] = out[i].min(p.z as f32);
            }
        }
    }
    Some(
        out.iter()
            .zip(depth)
            .map(|(&o, &d)| if o.is_finite() { o } else { d })
            .collect(),
    )
}

/// A forecaster for one horizon, loaded from its weights.
pub struct LoadedForecaster {
    pub name: String,
    pub k: usize,
    pub net: DeFNet,
    _vs: nn::VarStore,
}

/// Loads `NAME.safetensors` + `NAME.json` of a DeFNet onto `device`.
pub fn load_forecaster_on(
    path: &Path,
    device: tch::Device,
) -> Result<(nn::VarStore, DeFNet, ModelConfig)> {
    let c = load_checkpoint(path)?;
    let mut vs = nn::VarStore::new(device);
    let net = DeFNet::new(&vs.root(), &c.config, c.options.use_flow);
    vs.load(path)
        .with_context(|| format!("loading {}", path.display()))?;
    vs.freeze();
    Ok((vs, net, c.config))
}

/// Loads a DeFNet on the CPU, named after its file.
pub fn load_forecaster(path: &Path) -> Result<(LoadedForecaster, ModelConfig)> {
    let (vs, net, config) = load_forecaster_on(path, tch::Device::Cpu)?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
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

/// Evaluates `forecasters` (and the baselines) on the test split of `data`.
pub fn evaluate(
    data: &Path,
    oracle_path: &Path,
    forecasters: &[PathBuf],
    viz: Option<&Path>,
    camera_height: f64,
) -> Result<(Table, usize)> {
    let (_ovs, oracle, cfg): (nn::VarStore, Oracle, ModelConfig) = load_oracle(oracle_path)?;
    // Learned-pose models give depth up to scale: their metric rows use the camera height.
    let learned = load_checkpoint(oracle_path)?.options.pose_source == PoseSource::Learned;
    let nets: Vec<LoadedForecaster> = forecasters
        .iter()
        .map(|p| load_forecaster(p).map(|x| x.0))
        .collect::<Result<_>>()?;
    let bags = dataset_bags(data, "test")?;
    anyhow::ensure!(!bags.is_empty(), "no test bags in {}", data.display());
    let mut means: BTreeMap<(String, String, String), Mean> = BTreeMap::new();
    let mut images = 0;
    let (h, w) = (cfg.height, cfg.width);
    for bag in &bags {
        let seq = load_sequence(bag, &cfg, DepthLabels::Load)?;
        let n = seq.frames.len();
        tch::no_grad(|| -> Result<()> {
            // Each frame is encoded once; forecasts reuse the cached features.
            let feats: Vec<Vec<Tensor>> = seq
                .frames
                .iter()
                .map(|f| oracle.encoder.forward(&normalise(&f.image.unsqueeze(0))))
                .collect();
            let oracle_depth: Vec<Tensor> = feats
                .iter()
                .map(|f| logit_to_depth(&oracle.decoder.forward(f), cfg.min_depth, cfg.max_depth))
                .collect();
            let horizons: std::collections::BTreeSet<usize> = nets.iter().map(|n| n.k).collect();
            for &k in &horizons {
                let hk = format!("k{k}");
                let flows: BTreeMap<usize, Vec<Vec<Tensor>>> = nets
                    .iter()
                    .filter(|n| n.k == k)
                    .enumerate()
                    .map(|(i, net)| {
                        (
                            i,
                            seq.frames
                                .iter()
                                .map(|f| net.net.encode_flow(&f.flow.unsqueeze(0)))
                                .collect(),
                        )
                    })
                    .collect();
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
                    let d_t = Vec::<f32>::try_from(&oracle_depth[t].contiguous().view([-1]))
                        .unwrap_or_default();
                    // Drives without odometry have no constant-velocity baseline.
                    if let Some(cv) =
                        constant_velocity_warp(&seq, t, k, &d_t, h as usize, w as usize)
                    {
                        preds.push((
                            "cv_warp".into(),
                            to_gt_size(
                                &Tensor::from_slice(&cv).view([1, 1, h, w]),
                                seq.source_size,
                            ),
                        ));
                    }
                    let idx = window(&cfg, t);
                    for (i, net) in nets.iter().filter(|n| n.k == k).enumerate() {
                        let rgb: Vec<Vec<Tensor>> = idx
                            .iter()
                            .map(|&j| feats[j].iter().map(|x| x.shallow_clone()).collect())
                            .collect();
                        let fl: Vec<Vec<Tensor>> = idx
                            .iter()
                            .map(|&j| flows[&i][j].iter().map(|x| x.shallow_clone()).collect())
                            .collect();
                        let out = net.net.forward(&rgb, &fl, h, w);
                        let depth = logit_to_depth(&out.logit, cfg.min_depth, cfg.max_depth);
                        let label = if net.name == format!("defnet_k{k}") {
                            "defnet".to_string()
                        } else {
                            net.name.replace(&format!("_k{k}"), "")
                        };
                        preds.push((label, to_gt_size(&depth, seq.source_size)));
                    }
                    if let Some(dir) = viz.filter(|_| t % 15 == 0) {
                        write_strip(dir, &seq, t, k, gt, &preds)?;
                    }
                    for (method, pred) in &preds {
                        if let Some(m) = Metrics::of(gt, &median_scaled(gt, pred)) {
                            means
                                .entry(("median".into(), hk.clone(), method.clone()))
                                .or_default()
                                .add(m);
                        }
                        let metric = if learned {
                            camera_height_scaled(&seq, pred, camera_height)
                        } else {
                            pred.clone()
                        };
                        if let Some(m) = Metrics::of(gt, &metric) {
                            means
                                .entry(("metric".into(), hk.clone(), method.clone()))
                                .or_default()
                                .add(m);
                        }
                    }
                    images += 1;
                }
            }
            Ok(())
        })?;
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
    Ok((table, images))
}

/// How a learned pose net's frame-to-frame motion compares with the bags' /tf.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct PoseCheck {
    /// Consecutive test frame pairs compared (the camera moved more than 5 cm).
    pub pairs: usize,
    /// Mean cosine between the predicted and the /tf translation direction (1: same).
    pub direction_cos: f64,
    /// Median of |t_pred| / |t_tf|: the learned scale (free: the depth has the same factor).
    pub scale: f64,
    /// Median spread of that ratio, |ratio / scale - 1|: 0 when the scale is consistent.
    pub scale_spread: f64,
}

/// [`PoseCheck`] of the pose net saved with a learned-pose Oracle, on the test split of
/// `data`; `None` for odometry-trained Oracles or test drives without /tf.
pub fn pose_check(data: &Path, oracle_path: &Path) -> Result<Option<PoseCheck>> {
    use super::train::{load_pose_net, pair_flow};
    let o = load_checkpoint(oracle_path)?;
    if o.options.pose_source != PoseSource::Learned {
        return Ok(None);
    }
    let net = load_pose_net(oracle_path, tch::Device::Cpu)?;
    let (mut cos, mut ratios) = (Vec::new(), Vec::new());
    for bag in dataset_bags(data, "test")? {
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
}
