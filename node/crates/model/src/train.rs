//! Self-supervised training in two stages (README: Our reading of the paper): the Oracle, then
//! DeFNet per horizon, warm-started from it (starting exactly as Copy-Last). Poses come from
//! the bags' /tf (odometry): that is not a depth label, and it makes the depth metric.

use super::config::{ModelConfig, Preset};
use super::data::{
    dataset_bags, ego_motion, load_sequence_with, relative_pose, window, DepthLabels, Sequence,
};
use super::geometry::{
    above_horizon, motion_hint, parallax, rigid_flow, road_plane_depth, road_scale,
};
use super::losses::{
    far_prior, logit_prior, near_bound, parallax_evidence, pose_consistency,
    pyramid_photometric_loss, sky_bce, smoothness, LossWeights, Views,
};
use super::nets::{
    logit_to_depth, mirror_average, normalise, DeFNet, Oracle, MOTION_HINT_CHANNELS, SKY_HEAD_PATH,
};
use super::pose::{PoseNet, PoseNetOptions};
use crate::weights::WeightFile;
use anyhow::{Context, Result};
use defnet_flow::FlowSource;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{nn, nn::OptimizerConfig, Kind, Tensor};

/// What to train.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Stage {
    /// The after-the-fact depth network (stage 1).
    Oracle,
    /// DeFNet for horizon `k`, from the Oracle at `oracle` (stage 2).
    Forecast { k: usize, oracle: PathBuf },
}

fn tiny() -> Preset {
    Preset::Tiny
}

/// Default weight of the forecast stage's distillation term.
pub const DEFAULT_DISTILL: f64 = 0.2;

/// Where the view synthesis gets its ego-motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum PoseSource {
    /// Relative poses from the bags' /tf: metric depth.
    #[default]
    Odometry,
    /// The paper's pose network (PCAB, L_pc), trained jointly with the Oracle: depth up to
    /// scale (metric via the camera height).
    Learned,
}

/// Stage widths of the pose network of a preset (ResNet-18 layout).
pub fn pose_widths(preset: Preset) -> [i64; 4] {
    match preset {
        Preset::Tiny => [16, 32, 64, 128],
        Preset::Paper => [64, 128, 256, 512],
    }
}

fn yes() -> bool {
    true
}

fn monodepth2_translation_scale() -> f64 {
    0.01
}

/// Default of [`TrainOptions::pose_translation_scale`]: a driving camera moves about a metre
/// per frame, a fraction of the depth's geometric mean that [`unit_scale`] divides by, so an
/// output of order one covers it (monodepth2's 0.01 would need outputs of tens).
pub const DEFAULT_POSE_TRANSLATION_SCALE: f64 = 1.0;

/// Training options. Defaults: what the shipped weights used, except the logit prior, which
/// training from scratch needs (the shipped Oracle's last run, a fine-tune, turned it off).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    pub stage: Stage,
    /// Network preset of the Oracle stage (the forecast stage takes the Oracle's).
    #[serde(default = "tiny")]
    pub preset: Preset,
    pub steps: usize,
    /// Stop after this many minutes even if `steps` are not done.
    pub minutes: Option<f64>,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub weights: LossWeights,
    pub automask: bool,
    pub use_flow: bool,
    /// Standard deviation of the additive noise on the flow input, pixels (plus 10 % of it as
    /// a relative error), so the model cannot lean on exact rendered flow.
    pub flow_noise: f64,
    pub pyramid_levels: usize,
    pub checkpoint_every: usize,
    /// Forecast stage: weight of the L1 distance between the forecast's disparity logit and
    /// the frozen Oracle's on the observed frame t+k. Self-supervised: the Oracle never saw a
    /// depth label; it tells the forecaster what depth view synthesis gives for t+k where the
    /// photometric loss is uninformative (sky, textureless road, masked pixels).
    #[serde(default)]
    pub distill: f64,
    /// Ego-motion of the view synthesis. The forecast stage takes the Oracle's.
    #[serde(default)]
    pub pose_source: PoseSource,
    /// The pose network's PCAB (off: the paper's no-PCAB ablation).
    #[serde(default = "yes")]
    pub pcab: bool,
    /// Depth (metres) that the anti-saturation prior pulls the mean disparity logit towards.
    /// `None`: logit 0, i.e. about 0.2 m with the tiny range, which the first shipped Oracles
    /// used; it parked the automasked sky at the near end and, with learned poses (scale
    /// free), dragged the whole depth there.
    #[serde(default)]
    pub prior_depth: Option<f64>,
    /// Weight of that prior (files from before it existed: 1e-2). The mean logit of a scene
    /// whose sky is far lies well below that of 10 m, so once the flow-consistency term
    /// places the sky, the prior fights it.
    #[serde(default = "default_prior_weight")]
    pub prior_weight: f64,
    /// The prior's mean over the pixels the photometric automask keeps, not the whole
    /// image: the masked sky then no longer balances the mean of the rest (the whole-image
    /// mean pulled it near). Files from before it: off.
    #[serde(default)]
    pub prior_automask: bool,
    /// Oracle stage: the depth decoder's last stage also sees the image
    /// ([`ModelConfig::decoder_image_skip`]); the forecasters inherit it from their Oracle.
    /// With `init` from an Oracle without it, the new input channels start at zero, so the
    /// start is that Oracle exactly.
    #[serde(default)]
    pub decoder_image_skip: bool,
    /// Residual blocks after each depth-decoder stage ([`ModelConfig::decoder_blocks`]).
    /// The forecasters inherit their Oracle's; in the forecast stage more grow the
    /// forecaster's decoder alone (each starts as the identity, so the start is unchanged).
    #[serde(default)]
    pub decoder_blocks: usize,
    /// Oracle stage: the depth decoder also reads the motion hint, what the previous frame's
    /// flow (with `flow_noise`) and the odometry triangulate ([`ModelConfig::motion_hint`]).
    /// With `init` from an Oracle without it, the new input channels start at zero.
    #[serde(default)]
    pub motion_hint: bool,
    /// Start from the weights in this file (every variable whose name and shape match): for
    /// the Oracle stage the depth net of any Oracle, and the pose net of a learned-pose one,
    /// e.g. to fine-tune the shipped Oracle on drives of your own; for the forecast stage a
    /// forecaster of the same horizon, loaded over the warm start from the Oracle.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Learned poses: the factor on the pose net's translation output (depth units per unit
    /// of its last layer). Files from before it existed used monodepth2's 0.01.
    #[serde(default = "monodepth2_translation_scale")]
    pub pose_translation_scale: f64,
    /// Learned poses: the pose net also sees the optical flow between its two images (the
    /// flow the node consumes anyway). Files from before it existed had no flow input.
    #[serde(default)]
    pub pose_flow: bool,
    /// Weight of the flow-consistency term: the robust distance (pixels) between the flow
    /// that the predicted depth and the view synthesis' ego-motion imply for a static scene
    /// and the input optical flow of the target to its next frame (GeoNet's and DF-Net's
    /// cross-task consistency). Flow is an input of the node, never a depth label; it gives
    /// depth a signal where the photometric loss has none (textureless sky and road).
    #[serde(default)]
    pub flow_consistency: f64,
    /// The flow-consistency term only on pixels the photometric automask keeps (objects
    /// moving with the camera show the flow of infinity). Files from before it: off.
    #[serde(default)]
    pub flow_automask: bool,
    /// With the automask: also keep pixels whose input flow differs from the flow of
    /// infinity (rotation only, under the ego-motion) by more than this many pixels, i.e.
    /// that show parallax. Textureless walls and road lose the photometric automask (the
    /// unwarped source explains them as well) although their flow fixes their depth; a car
    /// at the ego's speed shows no parallax and stays masked. 0: off (files from before it).
    #[serde(default)]
    pub flow_parallax_px: f64,
    /// Scale s of the flow-consistency term's robust penalty `s ln(1 + e / s)`, pixels: L1
    /// for errors well under s, logarithmic above (the flow of moving vehicles). Files from
    /// before it: 1 px.
    #[serde(default = "default_flow_robust_px")]
    pub flow_robust_px: f64,
    /// Forecast stage: weight of the paper's Eq. 2 as a dense loss, the L1 distance per
    /// pyramid level between the forecast features and the frozen Oracle encoder's features
    /// of the observed frame t+k (self-supervised like the distillation).
    #[serde(default)]
    pub feature_loss: f64,
    /// Forecast stage: the distillation's teacher is the Oracle averaged over the mirror
    /// ([`crate::nets::mirror_average`] of frame t+k and of its mirror image), the better
    /// depth that `--mirror-tta` measures. Files from before it: the single pass.
    #[serde(default)]
    pub distill_mirror: bool,
    /// Oracle stage: weight of a self-distillation term, L1 between the Oracle's disparity
    /// logit and that of its `init` (frozen) averaged over the mirror, the better depth that
    /// `--mirror-tta` measures, so that one pass learns what two give; 0 turns it off.
    /// Files from before it: off.
    #[serde(default)]
    pub self_distill: f64,
    /// Forecast stage: the forecaster also reads the odometry's ego-motion over its window
    /// ([`ModelConfig::ego_motion`]); needs odometry poses. Files from before it: off.
    #[serde(default)]
    pub ego_motion: bool,
    /// Forecast stage: the RGB forecasting block also reads the window's flow features
    /// ([`ModelConfig::flow_to_rgb`]). Files from before it: off.
    #[serde(default)]
    pub flow_to_rgb: bool,
    /// Forecast stage: refinement blocks per level in the RGB forecasting block
    /// ([`ModelConfig::refine_blocks`]); a forecaster keeps those of its `init`, each new
    /// one starts as the identity. Files from before it: none.
    #[serde(default)]
    pub refine_blocks: usize,
    /// Where the flow input (and the flow-consistency target) comes from: the bags' flow
    /// topic, or DIS on their images with the node's default settings (`flow.*`).
    /// Files from before it: the topic.
    #[serde(default = "topic_flow")]
    pub flow_source: FlowSource,
    /// A second photometric term with the target's neighbours this many frames away (its
    /// own per-pixel minimum and automask), added with the first one's weight. Far things
    /// and things near the focus of expansion move under a pixel between neighbouring
    /// frames, whatever their depth; N frames give them N times the parallax. Sources beyond
    /// a drive's ends are clamped to its first or last frame. With learned poses the wide
    /// poses chain the pose net's between neighbouring frames. 0: off (files from before it).
    #[serde(default)]
    pub wide_baseline: usize,
    /// Leave samples that fall outside their source image out of the photometric minimum
    /// (and pixels no source sees out of the loss), instead of scoring them against the
    /// border-padded edge. Off: files from before it.
    #[serde(default)]
    pub mask_out_of_view: bool,
    /// Train on every drive and on its mirror image ([`Sequence::mirrored`]: left and right
    /// swapped, poses and intrinsics reflected to match), so each sample is mirrored with
    /// probability one half, as monodepth2's flip augmentation. Off: files from before it.
    #[serde(default)]
    pub mirror: bool,
    /// Odometry poses: weight of a prior that pushes to the far end (beyond `far_depth`) the
    /// pixels that look like sky to the view synthesis: above the horizon of a level camera
    /// (by [`SKY_MARGIN_PX`]), in a sample whose camera moved at least [`SKY_MIN_TRAVEL_M`]
    /// over the widest baseline, dropped by the photometric automask at every baseline
    /// (the unwarped source explains them best) and with an input flow within
    /// [`TrainOptions::sky_max_parallax_px`] of the flow of infinity (a textureless facade
    /// matches itself unwarped too, but its flow shows parallax). A vehicle at the ego's
    /// speed also shows no parallax, but one lower than the camera stays below its horizon.
    /// 0: off (files from before it).
    #[serde(default)]
    pub sky_prior: f64,
    /// Parallax (pixels, between the target and its next frame, from the input flow) under
    /// which [`TrainOptions::sky_prior`] takes a pixel for sky. It must lie above the input
    /// flow's error: the rendered flow is exact, an estimated one is not.
    #[serde(default = "default_sky_max_parallax_px")]
    pub sky_max_parallax_px: f64,
    /// Weight of the sky head's loss ([`ModelConfig::sky_head`]; an Oracle
    /// trained with it gets the head, and its forecasters inherit it). A balanced binary
    /// cross-entropy of the head's logit against self-supervised labels: sky where
    /// [`TrainOptions::sky_prior`] would push (its label, with the same thresholds), surface
    /// below the horizon of a level camera and wherever the input flow shows more than
    /// [`TrainOptions::sky_surface_parallax_px`] of parallax (finite depth, or an object that
    /// moves).
    /// The rest is unlabelled. With learned poses the sample's travel is put in metres by
    /// [`metres_per_unit`] (the camera height). The head reads detached features, so the
    /// depth's own training is the same with it or without. 0: off (files from before it).
    #[serde(default)]
    pub sky_head: f64,
    /// Only the sky head trains: every other variable keeps its initial weights (`init`),
    /// e.g. to give a trained set a sky head without changing its depth.
    #[serde(default)]
    pub sky_head_only: bool,
    /// Parallax (pixels, between the target and its next frame, from the input flow) above
    /// which [`TrainOptions::sky_head`] labels a pixel as a surface. Between it and
    /// [`TrainOptions::sky_max_parallax_px`] a pixel is unlabelled, so the input flow's error
    /// (or a surface just short of infinity) labels neither.
    #[serde(default = "default_sky_surface_parallax_px")]
    pub sky_surface_parallax_px: f64,
    /// With [`TrainOptions::sky_head`] and [`TrainOptions::wide_baseline`]: the sky head's
    /// labels also take for a surface a pixel whose [`parallax_evidence`] against either
    /// wide source exceeds this (photometric error, the loss's units). Over the wide
    /// baseline a surface short of infinity moves several pixels, while the neighbouring
    /// frames' parallax test sees it move less than the input flow's (or the pose net's)
    /// error. 0: off (files from before it).
    #[serde(default)]
    pub sky_wide_evidence: f64,
    /// Forecast stage, with [`TrainOptions::sky_head`]: the forecaster's sky head corrects
    /// the Oracle's sky of frame t ([`ModelConfig::sky_residual`]) instead of inheriting the
    /// Oracle's head.
    #[serde(default)]
    pub sky_residual: bool,
    /// Weight of the road-plane bound ([`near_bound`] against [`road_plane_depth`]): below
    /// the horizon of a level camera no depth lies beyond the flat road
    /// [`TrainOptions::camera_height_m`] below it. Traffic driving the ego's way looks
    /// farther than it is to the view synthesis (it recedes while the ego follows); its
    /// wheels stand on the road, so the road behind it bounds its depth. With learned poses
    /// the depth has no metric scale: the plane is scaled to the road in each image's
    /// bottom rows ([`road_scale`]). 0: off (files from before it).
    #[serde(default)]
    pub road_bound: f64,
    /// The camera's height above the road, metres (the road-plane bound's).
    #[serde(default = "default_camera_height_m")]
    pub camera_height_m: f64,
    /// Continue from `NAME.safetensors` and its step count, if present.
    pub resume: bool,
}

fn default_camera_height_m() -> f64 {
    defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M
}

/// Rows below the horizon that the road-plane bound leaves for pitch and roll jitter, pixels
/// at model resolution (the rendered drives pitch by at most 0.0075 rad, 0.55 px at 64x128).
pub const ROAD_MARGIN_PX: f64 = 1.0;

/// With learned poses the road-plane bound and the sky labels take each image's scale from
/// its bottom height / this many rows (8 of 64: 23-31 rows below the horizon, the road 3-5 m
/// ahead).
pub const ROAD_SCALE_ROWS_DIV: i64 = 8;

fn topic_flow() -> FlowSource {
    FlowSource::Topic
}

/// The DIS settings of `source` for training and evaluation: the node's defaults.
pub fn dis_of(source: FlowSource) -> Option<defnet_flow::DisOptions> {
    (source == FlowSource::Builtin).then_some(defnet_flow::DisOptions::NODE)
}

/// Rows above the horizon that [`TrainOptions::sky_prior`] leaves out, pixels at model
/// resolution: the synthetic camera's pitch jitter moves the horizon by under one.
pub const SKY_MARGIN_PX: f64 = 2.0;

/// Default of [`TrainOptions::sky_max_parallax_px`], pixels.
pub const DEFAULT_SKY_MAX_PARALLAX_PX: f64 = 0.05;

fn default_sky_max_parallax_px() -> f64 {
    DEFAULT_SKY_MAX_PARALLAX_PX
}

/// Travel over the widest baseline below which [`TrainOptions::sky_prior`] and
/// [`TrainOptions::sky_head`] skip a sample, metres: a camera standing still sees everything
/// match itself unwarped. With learned poses the travel is in the depth's units and
/// [`metres_per_unit`] puts it in metres.
pub const SKY_MIN_TRAVEL_M: f64 = 1.0;

/// Default of [`TrainOptions::sky_surface_parallax_px`], pixels: ten times the sky's.
pub const DEFAULT_SKY_SURFACE_PARALLAX_PX: f64 = 0.5;

fn default_sky_surface_parallax_px() -> f64 {
    DEFAULT_SKY_SURFACE_PARALLAX_PX
}

/// Default of [`TrainOptions::flow_consistency`].
pub const DEFAULT_FLOW_CONSISTENCY: f64 = 0.1;

/// Default of [`TrainOptions::feature_loss`].
pub const DEFAULT_FEATURE_LOSS: f64 = 0.1;

/// Default of [`TrainOptions::flow_robust_px`], pixels.
pub const DEFAULT_FLOW_ROBUST_PX: f64 = 1.0;

fn default_flow_robust_px() -> f64 {
    DEFAULT_FLOW_ROBUST_PX
}

fn default_prior_weight() -> f64 {
    DEFAULT_PRIOR_WEIGHT
}

/// Default of [`TrainOptions::prior_weight`].
pub const DEFAULT_PRIOR_WEIGHT: f64 = 1e-2;

/// Default of [`TrainOptions::prior_depth`], metres: a typical depth of a driving scene.
pub const DEFAULT_PRIOR_DEPTH: f64 = 10.0;

impl TrainOptions {
    pub fn new(stage: Stage) -> Self {
        let stage_is_forecast = stage != Stage::Oracle;
        let lr = if stage == Stage::Oracle { 5e-4 } else { 1e-4 };
        TrainOptions {
            stage,
            preset: Preset::Tiny,
            steps: 2000,
            minutes: None,
            batch: 8,
            lr,
            seed: 0,
            weights: LossWeights::monodepth2(),
            automask: true,
            use_flow: true,
            flow_noise: 0.5,
            pyramid_levels: 3,
            checkpoint_every: 200,
            distill: if stage_is_forecast {
                DEFAULT_DISTILL
            } else {
                0.0
            },
            pose_source: PoseSource::Odometry,
            pcab: true,
            prior_depth: Some(DEFAULT_PRIOR_DEPTH),
            prior_weight: DEFAULT_PRIOR_WEIGHT,
            prior_automask: false,
            decoder_image_skip: false,
            motion_hint: false,
            init: None,
            pose_translation_scale: DEFAULT_POSE_TRANSLATION_SCALE,
            pose_flow: true,
            flow_consistency: DEFAULT_FLOW_CONSISTENCY,
            flow_automask: true,
            flow_parallax_px: 0.0,
            flow_robust_px: DEFAULT_FLOW_ROBUST_PX,
            feature_loss: if stage_is_forecast {
                DEFAULT_FEATURE_LOSS
            } else {
                0.0
            },
            distill_mirror: false,
            self_distill: 0.0,
            ego_motion: false,
            flow_to_rgb: false,
            refine_blocks: 0,
            flow_source: FlowSource::Topic,
            wide_baseline: 0,
            mask_out_of_view: false,
            mirror: false,
            decoder_blocks: 0,
            sky_prior: 0.0,
            sky_max_parallax_px: DEFAULT_SKY_MAX_PARALLAX_PX,
            sky_head: 0.0,
            sky_head_only: false,
            sky_surface_parallax_px: DEFAULT_SKY_SURFACE_PARALLAX_PX,
            sky_wide_evidence: 0.0,
            sky_residual: false,
            road_bound: 0.0,
            camera_height_m: default_camera_height_m(),
            resume: false,
        }
    }
}

/// What is saved beside the weights (`NAME.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint {
    pub config: ModelConfig,
    pub options: TrainOptions,
    pub step: usize,
    pub seconds: f64,
    pub samples_per_second: f64,
    pub last_loss: f64,
}

/// One logged training step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogLine {
    pub step: usize,
    pub seconds: f64,
    pub loss: f64,
    pub photometric: f64,
    pub smoothness: f64,
    pub automask_kept: f64,
    /// Flow-consistency error (robust, pixels); 0 when the term is off.
    #[serde(default)]
    pub flow_consistency: f64,
    /// The sky head's balanced cross-entropy; 0 when it is off.
    #[serde(default)]
    pub sky_head: f64,
}

/// A batch of CPU tensors on the training device.
fn stack(ts: &[&Tensor], device: tch::Device) -> Tensor {
    Tensor::stack(ts, 0).to_device(device)
}

/// Source images 0 and 1 of a batch of (sequence, target frame, [source frames]), each
/// stacked B x 3 x H x W on `device`.
fn source_images(
    seqs: &[Sequence],
    batch: &[(usize, usize, [usize; 2])],
    device: tch::Device,
) -> Vec<Tensor> {
    (0..2)
        .map(|i| {
            stack(
                &batch
                    .iter()
                    .map(|(s, _, src)| &seqs[*s].frames[src[i]].image)
                    .collect::<Vec<_>>(),
                device,
            )
        })
        .collect()
}

/// `T_source_target` from the drives' odometry for sources 0 and 1 of a batch, B x 4 x 4.
fn odometry_poses(
    seqs: &[Sequence],
    batch: &[(usize, usize, [usize; 2])],
    device: tch::Device,
) -> Vec<Tensor> {
    (0..2)
        .map(|i| {
            Tensor::stack(
                &batch
                    .iter()
                    .map(|(s, t, src)| {
                        relative_pose(&seqs[*s], src[i], *t)
                            .expect("training checked that every sequence has poses")
                    })
                    .collect::<Vec<_>>(),
                0,
            )
            .to_device(device)
        })
        .collect()
}

/// The neighbouring pairs (source, target) whose poses chain from `source` to `target`:
/// T_s_t = T_s_(s+1) ... T_(t-1)_t, or T_s_(s-1) ... T_(t+1)_t for a later source; none
/// where the two coincide.
fn chain_steps(source: usize, target: usize) -> Vec<(usize, usize)> {
    if source < target {
        (source..target).map(|a| (a, a + 1)).collect()
    } else {
        (target..source).rev().map(|a| (a + 1, a)).collect()
    }
}

/// `T_source_target` for sources 0 and 1 of a batch as products of poses between
/// neighbouring frames (B x 4 x 4; the identity where source and target coincide), so that
/// learned poses reach a wide baseline although the pose net sees only neighbours.
/// `pair_poses` gives `T_source_target` (4 x 4) of each (sequence, source, target) it is
/// handed, in order; each pair is asked for once.
fn chained_poses(
    batch: &[(usize, usize, [usize; 2])],
    device: tch::Device,
    pair_poses: impl FnOnce(&[(usize, usize, usize)]) -> Vec<Tensor>,
) -> Vec<Tensor> {
    let mut pairs: Vec<(usize, usize, usize)> = Vec::new();
    for &(si, t, src) in batch {
        for s in src {
            for (a, b) in chain_steps(s, t) {
                if !pairs.contains(&(si, a, b)) {
                    pairs.push((si, a, b));
                }
            }
        }
    }
    let poses = pair_poses(&pairs);
    let eye = Tensor::eye(4, (Kind::Float, device));
    (0..2)
        .map(|i| {
            let chains: Vec<Tensor> = batch
                .iter()
                .map(|&(si, t, src)| {
                    chain_steps(src[i], t)
                        .iter()
                        .fold(eye.shallow_clone(), |acc, &(a, b)| {
                            let j = pairs
                                .iter()
                                .position(|p| *p == (si, a, b))
                                .expect("every step was collected above");
                            acc.matmul(&poses[j].to_device(device))
                        })
                })
                .collect();
            Tensor::stack(&chains, 0)
        })
        .collect()
}

/// Pose-net pairs per forward in [`pose_net_pairs`].
const POSE_CHUNK: usize = 32;

/// The pose net's `T_source_target` (4 x 4 each) for (sequence, source, target) pairs of
/// neighbouring frames, batched. Run it without gradient: the pose net trains on the
/// view synthesis' own neighbouring pairs.
pub fn pose_net_pairs(
    net: &PoseNet,
    seqs: &[Sequence],
    pairs: &[(usize, usize, usize)],
    device: tch::Device,
) -> Vec<Tensor> {
    let mut poses = Vec::with_capacity(pairs.len());
    for chunk in pairs.chunks(POSE_CHUNK) {
        let images = |pick: fn(&(usize, usize, usize)) -> usize| {
            stack(
                &chunk
                    .iter()
                    .map(|p| &seqs[p.0].frames[pick(p)].image)
                    .collect::<Vec<_>>(),
                device,
            )
        };
        let flow = net.uses_flow().then(|| {
            let f: Vec<Tensor> = chunk
                .iter()
                .map(|&(si, a, b)| pair_flow(&seqs[si], a, b))
                .collect();
            stack(&f.iter().collect::<Vec<_>>(), device)
        });
        let out = net.forward(&images(|p| p.1), &images(|p| p.2), flow.as_ref());
        poses.extend((0..chunk.len() as i64).map(|i| out.get(i)));
    }
    poses
}

/// Loss of a predicted disparity logit for `target` seen from `sources` with odometry poses;
/// `prediction` is that logit and, with a sky head, the sky logit.
fn view_synthesis_loss(
    seqs: &[Sequence],
    batch: &[(usize, usize, [usize; 2])],
    prediction: (&Tensor, Option<&Tensor>),
    opt: &TrainOptions,
    cfg: &ModelConfig,
    device: tch::Device,
    pose: Option<(&PoseNet, bool)>,
) -> (Tensor, [f64; 5]) {
    let (logit, sky_logit) = prediction;
    let target = stack(
        &batch
            .iter()
            .map(|(s, t, _)| &seqs[*s].frames[*t].image)
            .collect::<Vec<_>>(),
        device,
    );
    let sources = source_images(seqs, batch, device);
    // Learned: T_source_target from the pose net, with L_pc between the past and the future
    // step while the pose net trains (the sources are target-1 and target+1).
    let (poses, pc) = match pose {
        None => (odometry_poses(seqs, batch, device), None),
        Some((net, trains)) => {
            let flows: Vec<Option<Tensor>> = (0..2)
                .map(|i| {
                    net.uses_flow().then(|| {
                        stack(
                            &batch
                                .iter()
                                .map(|(s, t, src)| pair_flow(&seqs[*s], src[i], *t))
                                .collect::<Vec<_>>()
                                .iter()
                                .collect::<Vec<_>>(),
                            device,
                        )
                    })
                })
                .collect();
            let run = || -> Vec<Tensor> {
                sources
                    .iter()
                    .zip(&flows)
                    .map(|(s, f)| net.forward(s, &target, f.as_ref()))
                    .collect()
            };
            let p: Vec<Tensor> = if trains { run() } else { tch::no_grad(run) };
            let pc = trains.then(|| pose_consistency(&p[0], &p[1]));
            (p, pc)
        }
    };
    let k = stack(
        &batch
            .iter()
            .map(|(s, _, _)| &seqs[*s].k)
            .collect::<Vec<_>>(),
        device,
    );
    let raw_depth = logit_to_depth(logit, cfg.min_depth, cfg.max_depth);
    let depth = if pose.is_some() {
        unit_scale(&raw_depth)
    } else {
        raw_depth.shallow_clone()
    };
    let photometric = |sources: &[Tensor], poses: &[Tensor]| {
        let views = Views {
            target: &target,
            sources,
            t_source_target: poses,
            k: &k,
        };
        pyramid_photometric_loss(
            &views,
            &depth,
            opt.pyramid_levels,
            &opt.weights,
            opt.automask,
            opt.mask_out_of_view,
        )
    };
    let (mut photo, mask) = photometric(&sources, &poses);
    // For the sky prior and the sky head: pixels no baseline shows parallax for, and the
    // poses of the widest.
    let sky_head = sky_logit.filter(|_| opt.sky_head > 0.0);
    // The prior (refused with learned poses) pushes the raw depth to a metric far end.
    let sky = (opt.sky_prior > 0.0 && pose.is_none()) || sky_head.is_some();
    let mut unexplained = sky.then(|| 1.0 - mask.detach());
    let mut widest = poses[1].shallow_clone();
    let mut wide_evidence = None;
    if opt.wide_baseline > 0 {
        let n = opt.wide_baseline;
        let wide: Vec<(usize, usize, [usize; 2])> = batch
            .iter()
            .map(|&(s, t, _)| {
                let last = seqs[s].frames.len() - 1;
                (s, t, [t.saturating_sub(n), (t + n).min(last)])
            })
            .collect();
        let sources = source_images(seqs, &wide, device);
        let wide_poses = match pose {
            None => odometry_poses(seqs, &wide, device),
            Some((net, _)) => tch::no_grad(|| {
                chained_poses(&wide, device, |pairs| {
                    pose_net_pairs(net, seqs, pairs, device)
                })
            }),
        };
        if sky_head.is_some() && opt.sky_wide_evidence > 0.0 {
            wide_evidence = tch::no_grad(|| {
                sources
                    .iter()
                    .zip(&wide_poses)
                    .map(|(s, p)| parallax_evidence(&target, s, &depth, p, &k, &opt.weights))
                    .reduce(|a, b| a.maximum(&b))
            });
        }
        let (wide_photo, wide_mask) = photometric(&sources, &wide_poses);
        photo += wide_photo;
        if let Some(u) = &mut unexplained {
            *u *= 1.0 - wide_mask.detach();
        }
        widest = wide_poses[1].shallow_clone();
    }
    let smooth = smoothness(&logit.sigmoid(), &target);
    // Keeps the sigmoid out of saturation early on (without it the disparity sigmoid saturated
    // to the near end in training from scratch), around a plausible depth: a
    // prior at logit 0 (0.2 m) pushed the automasked sky to the near end to balance the mean.
    let prior = opt
        .prior_depth
        .map_or(0.0, |d| depth_to_logit(d, cfg.min_depth, cfg.max_depth));
    let reg = logit_prior(logit, prior, opt.prior_automask.then_some(&mask)) * opt.prior_weight;
    let mut loss = &photo + &smooth * opt.weights.smoothness + reg;
    if opt.road_bound > 0.0 && !opt.sky_head_only {
        let (h, w) = (logit.size()[2], logit.size()[3]);
        let road = road_plane_depth(&k, h, w, opt.camera_height_m, ROAD_MARGIN_PX);
        // Learned poses leave the depth's scale free: the road just ahead gives each image
        // one, and the bound then holds the rest of the image to that road's shape (the
        // camera height cancels out).
        let road = match pose {
            None => road,
            Some(_) => &road / metres_per_unit(&raw_depth, &k, opt.camera_height_m),
        };
        loss += near_bound(logit, &depth_logit_bound(&road, cfg)) * opt.road_bound;
    }
    if let Some(pc) = pc {
        loss += pc * opt.weights.pose_consistency;
    }
    // The flow of frame target+1 lives on the target's grid and points into target+1, the
    // second source.
    let wants_flow = sky || opt.flow_consistency > 0.0;
    let next_flow = (wants_flow && batch.iter().all(|(_, t, src)| src[1] == t + 1)).then(|| {
        stack(
            &batch
                .iter()
                .map(|(s, _, src)| &seqs[*s].frames[src[1]].flow)
                .collect::<Vec<_>>(),
            device,
        )
    });
    let mut sky_err = 0.0;
    if let (Some(unexplained), Some(clean)) = (&unexplained, &next_flow) {
        let (h, w) = (logit.size()[2], logit.size()[3]);
        let travel = widest
            .narrow(1, 0, 3)
            .select(2, 3)
            .norm_scalaropt_dim(2, [1], false)
            .view([-1, 1, 1, 1]);
        let travel_m = match pose {
            None => travel,
            Some(_) => travel * metres_per_unit(&depth, &k, opt.camera_height_m),
        };
        // A sample without a road band to scale it by (NaN) counts as standing still.
        let travel = travel_m.ge(SKY_MIN_TRAVEL_M).to_kind(Kind::Float);
        // A textureless facade also matches itself unwarped; its flow still shows parallax.
        let shown = parallax(clean, &poses[1], &k);
        let still = shown.lt(opt.sky_max_parallax_px).to_kind(Kind::Float);
        let label = above_horizon(&k, h, w, SKY_MARGIN_PX) * unexplained * still * travel;
        if opt.sky_prior > 0.0 && pose.is_none() {
            let far = depth_to_logit(
                0.5 * (cfg.far_depth + cfg.max_depth),
                cfg.min_depth,
                cfg.max_depth,
            );
            loss += far_prior(logit, &label, far) * opt.sky_prior;
        }
        if let Some(sky) = sky_head {
            // Below the horizon nothing is sky (a level camera on a flat road); a pixel whose
            // flow is not that of infinity is at finite depth or moves: not sky either.
            let below: Tensor = 1.0 - above_horizon(&k, h, w, -SKY_MARGIN_PX);
            let mut moves = shown.gt(opt.sky_surface_parallax_px).to_kind(Kind::Float);
            if let Some(e) = &wide_evidence {
                moves = moves.maximum(&e.gt(opt.sky_wide_evidence).to_kind(Kind::Float));
            }
            let surface = below.maximum(&moves);
            let bce = sky_bce(sky, &label, &surface);
            sky_err = bce.double_value(&[]);
            loss += bce * opt.sky_head;
        }
    }
    let mut flow_err = 0.0;
    if opt.flow_consistency > 0.0 && !opt.sky_head_only {
        if let Some(clean) = &next_flow {
            let observed = noisy_flow(clean, opt.flow_noise);
            let rigid = rigid_flow(&depth, &poses[1], &k);
            // On the flow as given (the noise is augmentation, not evidence of parallax).
            let shows_parallax = (opt.flow_parallax_px > 0.0).then(|| {
                parallax(clean, &poses[1].detach(), &k)
                    .gt(opt.flow_parallax_px)
                    .to_kind(Kind::Float)
            });
            let e = (rigid - &observed)
                .square()
                .sum_dim_intlist([1i64].as_slice(), true, Kind::Float)
                .clamp_min(1e-8)
                .sqrt();
            let s = opt.flow_robust_px;
            let robust = (e / s).log1p() * s;
            // Only where the photometric automask keeps the pixel: a car driving at the ego's
            // speed shows the flow of infinity, and the unwarped source explains it best.
            let robust = if opt.flow_automask {
                let m = match &shows_parallax {
                    Some(p) => mask.detach().maximum(p),
                    None => mask.detach(),
                };
                (robust * &m).sum(Kind::Float) / (m.sum(Kind::Float) + 1.0)
            } else {
                robust.mean(Kind::Float)
            };
            flow_err = robust.double_value(&[]);
            loss += robust * opt.flow_consistency;
        }
    }
    let kept = mask.mean(Kind::Float).double_value(&[]);
    (
        loss,
        [
            photo.double_value(&[]),
            smooth.double_value(&[]),
            kept,
            flow_err,
            sky_err,
        ],
    )
}

/// The motion hint of frame `t` of `seq` (2 x H x W, [`motion_hint`]): from frame t's input
/// flow (with [`noisy_flow`] of `flow_noise` pixels, the same augmentation as the flow terms)
/// and the odometry from t to t-1. `None` for the first frame and without poses.
pub fn frame_motion_hint(seq: &Sequence, t: usize, flow_noise: f64) -> Option<Tensor> {
    let prev = t.checked_sub(1)?;
    let pose = relative_pose(seq, prev, t)?;
    let flow = noisy_flow(&seq.frames[t].flow.unsqueeze(0), flow_noise);
    Some(motion_hint(&flow, &pose.unsqueeze(0), &seq.k.unsqueeze(0)).squeeze_dim(0))
}

/// The hint of a frame with nothing to triangulate: zeros at the size of its `flow`
/// (2 x H x W).
pub fn zero_hint(flow: &Tensor) -> Tensor {
    let s = flow.size();
    Tensor::zeros(
        [MOTION_HINT_CHANNELS, s[1], s[2]],
        (flow.kind(), flow.device()),
    )
}

/// The optical flow from frame `source` to its neighbour `target` of `seq`, pixels: frame
/// t's flow runs from t-1 to t on t-1's grid, so for the source t+1 the negated flow of t+1
/// stands in (on t's grid: near enough for the pose net's input). Zeros for other pairs.
pub fn pair_flow(seq: &Sequence, source: usize, target: usize) -> Tensor {
    if source + 1 == target {
        seq.frames[target].flow.shallow_clone()
    } else if source == target + 1 {
        -&seq.frames[source].flow
    } else {
        seq.frames[target].flow.zeros_like()
    }
}

/// The disparity logit whose depth is `depth` metres (inverse of `logit_to_depth`).
pub fn depth_to_logit(depth: f64, min_depth: f64, max_depth: f64) -> f64 {
    let (min_disp, max_disp) = (1.0 / max_depth, 1.0 / min_depth);
    let s = ((1.0 / depth - min_disp) / (max_disp - min_disp)).clamp(1e-6, 1.0 - 1e-6);
    (s / (1.0 - s)).ln()
}

/// [`depth_to_logit`] of a depth map, -inf where the depth lies at or beyond `max_depth`
/// (no bound there).
fn depth_logit_bound(depth: &Tensor, cfg: &ModelConfig) -> Tensor {
    let (min_disp, max_disp) = (1.0 / cfg.max_depth, 1.0 / cfg.min_depth);
    let s = ((depth.reciprocal() - min_disp) / (max_disp - min_disp)).clamp(1e-6, 1.0 - 1e-6);
    let logit = s.logit(None::<f64>);
    logit.where_self(
        &depth.lt(cfg.max_depth),
        &logit.full_like(f64::NEG_INFINITY),
    )
}

/// Metres per unit of `depth` (B x 1 x H x W) for each image, B x 1 x 1 x 1: the road plane
/// of a level camera `camera_height_m` above a flat road, over the depth in the bottom
/// [`ROAD_SCALE_ROWS_DIV`]-th of its rows (as the metric evaluation of learned poses scales
/// by the camera height). NaN where that band holds no road. Detached.
pub fn metres_per_unit(depth: &Tensor, k: &Tensor, camera_height_m: f64) -> Tensor {
    let (h, w) = (depth.size()[2], depth.size()[3]);
    let road = road_plane_depth(k, h, w, camera_height_m, ROAD_MARGIN_PX);
    road_scale(&depth.detach(), &road, (h / ROAD_SCALE_ROWS_DIV).max(1))
}

/// `depth` (B x 1 x H x W) divided by each image's geometric mean, differentiated through,
/// so that the result and every loss on it ignore the depth's overall scale. With learned
/// poses the view synthesis sees this: depth and translation are only defined up to one
/// factor, and without a fixed gauge they drifted together to the near end of the range
/// (Wang et al., CVPR 2018, normalise by the mean for the same reason; the log mean is less
/// swayed by sky at the far end). The raw depth's scale is left to the logit prior; metric
/// scale comes from the camera height.
pub fn unit_scale(depth: &Tensor) -> Tensor {
    let b = depth.size()[0];
    let log_mean = depth
        .clamp_min(1e-6)
        .log()
        .view([b, -1])
        .mean_dim(1, false, Kind::Float);
    depth / log_mean.exp().view([b, 1, 1, 1])
}

fn noisy_flow(flow: &Tensor, sigma: f64) -> Tensor {
    if sigma <= 0.0 {
        return flow.shallow_clone();
    }
    flow * (1.0 + flow.randn_like() * (0.1 * sigma.min(1.0))) + flow.randn_like() * sigma
}

/// Copies the variables of `src` whose names exist in `dst`; returns how many.
pub fn copy_matching(dst: &nn::VarStore, src: &nn::VarStore) -> usize {
    copy_named(dst, src.variables())
}

/// Copies each named tensor of `src` onto the variable of `dst` with that name and shape;
/// returns how many. A conv weight of `dst` with more input channels than `src`'s (a new
/// skip input, e.g. [`ModelConfig::decoder_image_skip`]) takes `src` in its first channels
/// and zeros in the rest, so the grown layer computes what the old one did.
fn copy_named(dst: &nn::VarStore, src: impl IntoIterator<Item = (String, Tensor)>) -> usize {
    let src: std::collections::HashMap<String, Tensor> = src.into_iter().collect();
    let mut n = 0;
    tch::no_grad(|| {
        for (name, mut v) in dst.variables() {
            let Some(s) = src.get(&name) else {
                continue;
            };
            let (ss, vs) = (s.size(), v.size());
            if ss == vs {
                v.copy_(s);
                n += 1;
            } else if ss.len() == 4
                && vs.len() == 4
                && ss[0] == vs[0]
                && ss[2..] == vs[2..]
                && ss[1] < vs[1]
            {
                let _ = v.zero_();
                v.narrow(1, 0, ss[1]).copy_(s);
                n += 1;
            }
        }
    });
    n
}

/// Copies the tensors of the weight file `init` onto the variables of `vs` that match them
/// ([`copy_named`]); an error names `what` when none does. Tensors of the file that the
/// network lacks (a layer of an option this run was not given) are dropped with a warning,
/// or, with `strict` (a run that promises to keep every initial weight), refused.
fn load_initial(vs: &nn::VarStore, init: &Path, what: &str, strict: bool) -> Result<()> {
    let tensors = Tensor::read_safetensors(init)
        .with_context(|| format!("reading the initial weights {}", init.display()))?;
    let names = vs.variables();
    let mut dropped: Vec<&str> = tensors
        .iter()
        .map(|(n, _)| n.as_str())
        .filter(|n| !names.contains_key(*n))
        .collect();
    dropped.sort_unstable();
    if !dropped.is_empty() {
        let shown = dropped[..dropped.len().min(4)].join(", ");
        anyhow::ensure!(
            !strict,
            "{}: {} tensors have no variable in {what} ({shown}...); give this run the options \
             that built them (e.g. --flow-to-rgb, --ego-motion)",
            init.display(),
            dropped.len()
        );
        tracing::warn!(dropped = dropped.len(), first = %shown, init = %init.display(), "initial weights the network lacks");
    }
    let copied = copy_named(vs, tensors);
    anyhow::ensure!(copied > 0, "{}: no variable matches {what}", init.display());
    tracing::info!(copied, of = vs.len(), init = %init.display(), "initial weights");
    Ok(())
}

/// The layers a forecaster grows beside its Oracle's: the inputs it reads beside its window
/// ([`ModelConfig::ego_motion`], [`ModelConfig::flow_to_rgb`]) and its depth decoder's
/// residual blocks ([`ModelConfig::decoder_blocks`], at least the Oracle's), and the
/// forecasting block's refinement blocks ([`ModelConfig::refine_blocks`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ForecasterLayers {
    pub ego_motion: bool,
    pub flow_to_rgb: bool,
    pub decoder_blocks: usize,
    pub refine_blocks: usize,
}

/// The layers a forecast run builds: those `opt` asks for and those of the weights it starts
/// from, so that a run given fewer options than the ones that built its weights keeps their
/// layers instead of dropping them. A `--resume` continues its checkpoint (`checkpoint`,
/// when it exists) and cannot grow a layer (`--init` from it does); otherwise `opt.init`'s
/// layers are kept and the options' are added (zero-initialised, so the run starts as the
/// init). An init without its JSON keeps only the options' (its extra tensors are then
/// reported by [`load_initial`]). The Oracle's decoder blocks are added by the caller.
pub fn forecaster_layers(opt: &TrainOptions, checkpoint: &Path) -> Result<ForecasterLayers> {
    let asked = ForecasterLayers {
        ego_motion: opt.ego_motion,
        flow_to_rgb: opt.flow_to_rgb,
        decoder_blocks: opt.decoder_blocks,
        refine_blocks: opt.refine_blocks,
    };
    let of = |c: &Checkpoint| ForecasterLayers {
        ego_motion: c.config.ego_motion,
        flow_to_rgb: c.config.flow_to_rgb,
        decoder_blocks: c.config.decoder_blocks,
        refine_blocks: c.config.refine_blocks,
    };
    if opt.resume && checkpoint.exists() {
        let had = of(&load_checkpoint(checkpoint)?);
        for (name, asked, had) in [
            ("ego_motion", asked.ego_motion, had.ego_motion),
            ("flow_to_rgb", asked.flow_to_rgb, had.flow_to_rgb),
        ] {
            anyhow::ensure!(
                had || !asked,
                "{}: resuming a forecaster trained without {name}; a resume cannot add an \
                 input (start a new run from it with --init instead)",
                checkpoint.display()
            );
        }
        for (name, asked, had) in [
            ("decoder", asked.decoder_blocks, had.decoder_blocks),
            ("refine", asked.refine_blocks, had.refine_blocks),
        ] {
            anyhow::ensure!(
                asked <= had,
                "{}: resuming a forecaster with {had} {name} blocks; a resume cannot grow them \
                 to {asked} (start a new run from it with --init instead)",
                checkpoint.display(),
            );
        }
        return Ok(had);
    }
    let Some(init) = &opt.init else {
        return Ok(asked);
    };
    let file = WeightFile::from(init);
    let had = match file.checkpoint() {
        Ok(c) => of(&c),
        Err(e) => {
            tracing::warn!(init = %init.display(), error = %e, "no config beside the initial weights: the forecaster's inputs are only those of the options");
            return Ok(asked);
        }
    };
    let layers = ForecasterLayers {
        ego_motion: asked.ego_motion || had.ego_motion,
        flow_to_rgb: asked.flow_to_rgb || had.flow_to_rgb,
        decoder_blocks: asked.decoder_blocks.max(had.decoder_blocks),
        refine_blocks: asked.refine_blocks.max(had.refine_blocks),
    };
    if layers != asked {
        tracing::info!(?layers, init = %init.display(), "forecaster layers taken from the initial weights");
    }
    Ok(layers)
}

/// Loads an Oracle (weights + config) onto `device`, frozen: a path `NAME.safetensors` (config
/// in `NAME.json`) or a [`WeightFile`].
pub fn load_oracle_on(
    file: impl Into<WeightFile>,
    device: tch::Device,
) -> Result<(nn::VarStore, Oracle, ModelConfig)> {
    let file = file.into();
    let cfg = file.checkpoint()?.config;
    let mut vs = nn::VarStore::new(device);
    let oracle = Oracle::new(&vs.root(), &cfg);
    file.load_into(&mut vs)?;
    vs.freeze();
    Ok((vs, oracle, cfg))
}

/// The pose net that `opt` trains for `preset`.
pub fn pose_net_options(opt: &TrainOptions, preset: Preset) -> PoseNetOptions {
    PoseNetOptions {
        widths: pose_widths(preset),
        pcab: opt.pcab,
        translation_scale: opt.pose_translation_scale,
        flow: opt.pose_flow,
    }
}

/// Loads the pose net saved with a learned-pose Oracle onto `device`, frozen.
pub fn load_pose_net(file: impl Into<WeightFile>, device: tch::Device) -> Result<PoseNet> {
    let file = file.into();
    let c = file.checkpoint()?;
    // The variables outlive their store: tensors are reference counted.
    let mut vs = nn::VarStore::new(device);
    let net = PoseNet::new(
        &(vs.root() / "pose"),
        pose_net_options(&c.options, c.config.preset),
    );
    file.load_into(&mut vs).context("loading the pose net")?;
    vs.freeze();
    Ok(net)
}

/// [`load_oracle_on`] the CPU.
pub fn load_oracle(file: impl Into<WeightFile>) -> Result<(nn::VarStore, Oracle, ModelConfig)> {
    load_oracle_on(file, tch::Device::Cpu)
}

/// The JSON saved beside the weights (`NAME.json`).
pub fn load_checkpoint(file: impl Into<WeightFile>) -> Result<Checkpoint> {
    file.into().checkpoint()
}

/// Trains on the `train` split of `data` and writes `out/NAME.{safetensors,json,log.jsonl}`.
pub fn train(
    data: &Path,
    out: &Path,
    name: &str,
    opt: &TrainOptions,
    progress: &indicatif::ProgressBar,
) -> Result<Checkpoint> {
    tch::manual_seed(opt.seed as i64);
    // CUDA when present; the data stay on the CPU and each batch moves.
    let device = tch::Device::cuda_if_available();
    tracing::info!(?device, preset = ?opt.preset, "training");
    let mut rng = ChaCha8Rng::seed_from_u64(opt.seed);
    std::fs::create_dir_all(out)?;
    let weights_path = out.join(format!("{name}.{}", crate::weights::WEIGHTS_EXT));
    let (oracle_vs, oracle, cfg) = match &opt.stage {
        Stage::Oracle => {
            let vs = nn::VarStore::new(device);
            let mut cfg = ModelConfig::of(opt.preset, 0);
            cfg.decoder_image_skip |= opt.decoder_image_skip;
            cfg.decoder_blocks = opt.decoder_blocks;
            cfg.motion_hint |= opt.motion_hint;
            cfg.sky_head |= opt.sky_head > 0.0;
            let o = Oracle::new(&vs.root(), &cfg);
            (vs, o, cfg)
        }
        Stage::Forecast { k, oracle } => {
            let (vs, o, mut cfg) = load_oracle_on(oracle, device)?;
            cfg.horizon = *k;
            cfg.sky_residual = opt.sky_residual;
            let layers = forecaster_layers(opt, &weights_path)?;
            (cfg.ego_motion, cfg.flow_to_rgb) = (layers.ego_motion, layers.flow_to_rgb);
            cfg.refine_blocks = layers.refine_blocks;
            // Blocks beyond the Oracle's start as the identity: the warm start is unchanged.
            cfg.decoder_blocks = cfg.decoder_blocks.max(layers.decoder_blocks);
            (vs, o, cfg)
        }
    };
    // Batch norm (paper preset) learns only while the Oracle itself trains.
    oracle.encoder.set_train(opt.stage == Stage::Oracle);
    // The pose net lives in the Oracle's file: trained with it, frozen for the forecasters.
    let mut opt = opt.clone();
    // The config holds it (the Oracle's, for a forecaster): the saved options then agree.
    opt.decoder_image_skip = cfg.decoder_image_skip;
    opt.decoder_blocks = cfg.decoder_blocks;
    opt.motion_hint = cfg.motion_hint;
    opt.ego_motion = cfg.ego_motion;
    opt.flow_to_rgb = cfg.flow_to_rgb;
    opt.refine_blocks = cfg.refine_blocks;
    let pose_net = match &opt.stage {
        Stage::Oracle => (opt.pose_source == PoseSource::Learned).then(|| {
            PoseNet::new(
                &(oracle_vs.root() / "pose"),
                pose_net_options(&opt, opt.preset),
            )
        }),
        Stage::Forecast { oracle: path, .. } => {
            let o = load_checkpoint(path)?.options;
            opt.pose_source = o.pose_source;
            opt.pcab = o.pcab;
            opt.pose_flow = o.pose_flow;
            opt.pose_translation_scale = o.pose_translation_scale;
            if o.pose_source == PoseSource::Learned {
                Some(load_pose_net(path, device)?)
            } else {
                None
            }
        }
    };
    let opt = &opt;
    let pose_trains = opt.stage == Stage::Oracle;
    anyhow::ensure!(
        opt.sky_head == 0.0 || cfg.sky_head,
        "sky_head: the Oracle has no sky head (train one with sky_head first)"
    );
    // A forecaster's decoder moves away from the Oracle's, so a head copied from it and left
    // untrained would decide what is published +inf on features it never saw.
    anyhow::ensure!(
        opt.stage == Stage::Oracle || !cfg.sky_head || opt.sky_head > 0.0,
        "the Oracle has a sky head: its forecasters must train theirs (sky_head > 0)"
    );
    anyhow::ensure!(
        !opt.sky_residual || (opt.stage != Stage::Oracle && opt.sky_head > 0.0),
        "sky_residual: a forecaster's sky head, trained with sky_head, corrects the Oracle's"
    );
    anyhow::ensure!(
        !opt.sky_head_only || opt.sky_head > 0.0,
        "sky_head_only needs a sky_head weight: nothing else would train"
    );
    if let (Stage::Oracle, Some(init)) = (&opt.stage, &opt.init) {
        load_initial(&oracle_vs, init, "this preset's Oracle", opt.sky_head_only)?;
    }
    anyhow::ensure!(
        opt.self_distill == 0.0
            || (opt.self_distill > 0.0
                && opt.stage == Stage::Oracle
                && opt.init.is_some()
                && !cfg.motion_hint),
        "self_distill distils the Oracle's --init into it: it needs a positive weight, the \
         Oracle stage, --init and no motion hint, got {}",
        opt.self_distill
    );
    // The teacher: the Oracle as it starts (its init just loaded), copied into variables of
    // its own and frozen, so training leaves it.
    let self_teacher = (opt.self_distill > 0.0).then(|| {
        let mut vs = nn::VarStore::new(device);
        let teacher = Oracle::new(&vs.root(), &cfg);
        copy_matching(&vs, &oracle_vs);
        vs.freeze();
        teacher.encoder.set_train(false);
        (vs, teacher)
    });
    anyhow::ensure!(
        opt.flow_robust_px > 0.0,
        "flow_robust_px must be positive pixels, got {}",
        opt.flow_robust_px
    );
    anyhow::ensure!(
        !opt.motion_hint || opt.pose_source == PoseSource::Odometry,
        "motion_hint needs odometry poses: the hint is triangulated with them"
    );
    // The forecasters would have to read frame t's hint (and the distillation teacher frame
    // t+k's) to start as Copy-Last; that is not built.
    anyhow::ensure!(
        !opt.motion_hint || opt.stage == Stage::Oracle,
        "forecasters on a motion-hint Oracle are not supported yet"
    );
    anyhow::ensure!(
        !opt.ego_motion || opt.pose_source == PoseSource::Odometry,
        "ego_motion needs odometry poses: the forecaster reads them"
    );
    anyhow::ensure!(
        opt.refine_blocks == 0 || opt.stage != Stage::Oracle,
        "refine_blocks grow the forecasting block: they need the forecast stage"
    );
    anyhow::ensure!(
        !opt.flow_to_rgb || opt.use_flow,
        "flow_to_rgb reads the flow: it cannot be combined with the no-flow ablation"
    );
    anyhow::ensure!(
        opt.camera_height_m > 0.0 && opt.camera_height_m.is_finite(),
        "camera_height_m must be positive metres, got {}",
        opt.camera_height_m
    );
    anyhow::ensure!(
        opt.sky_prior == 0.0 || opt.pose_source == PoseSource::Odometry,
        "sky_prior needs odometry poses: it pushes the depth beyond far_depth in metres, and a learned-pose depth has no metric scale in training"
    );
    anyhow::ensure!(
        opt.sky_wide_evidence == 0.0
            || (opt.sky_wide_evidence > 0.0 && opt.sky_head > 0.0 && opt.wide_baseline > 0),
        "sky_wide_evidence labels the sky head over the wide baseline: it needs a positive value, \
         sky_head > 0 and wide_baseline > 0, got {} with sky_head {} and wide_baseline {}",
        opt.sky_wide_evidence,
        opt.sky_head,
        opt.wide_baseline
    );
    let bags = dataset_bags(data, "train")?;
    anyhow::ensure!(!bags.is_empty(), "no training bags in {}", data.display());
    let mut seqs: Vec<Sequence> = bags
        .iter()
        .map(|b| load_sequence_with(b, &cfg, DepthLabels::Never, dis_of(opt.flow_source)))
        .collect::<Result<_>>()?;
    if opt.pose_source == PoseSource::Odometry {
        if let Some((bag, _)) = bags.iter().zip(&seqs).find(|(_, s)| !s.has_poses()) {
            anyhow::bail!(
                "{}: frames without a camera pose on /tf; odometry poses need /tf for every \
                 frame (train with --pose-source learned instead)",
                bag.display()
            );
        }
    }

    if opt.mirror {
        let mirrored: Vec<Sequence> = seqs.iter().map(Sequence::mirrored).collect();
        seqs.extend(mirrored);
    }

    // (sequence, target, [source, source]) candidates.
    let k = cfg.horizon;
    let mut candidates = Vec::new();
    for (si, s) in seqs.iter().enumerate() {
        let n = s.frames.len();
        let first = if k == 0 { 1 } else { cfg.span() - 1 };
        for t in first..n {
            let target = t + k;
            if target + 1 < n {
                candidates.push((si, t, target));
            }
        }
    }
    anyhow::ensure!(
        !candidates.is_empty(),
        "sequences too short for horizon {k}"
    );

    let mut vs = nn::VarStore::new(device);
    let defnet = match &opt.stage {
        Stage::Oracle => None,
        Stage::Forecast { .. } => {
            let d = DeFNet::new(&vs.root(), &cfg, opt.use_flow);
            // Warm start: the Oracle's decoder (its encoder stays shared and frozen).
            let copied = copy_matching(&vs, &oracle_vs);
            tracing::info!(copied, "warm-started DeFNet from the Oracle");
            if let Some(init) = &opt.init {
                load_initial(&vs, init, "this forecaster", opt.sky_head_only)?;
            }
            Some(d)
        }
    };
    let mut oracle_vs = oracle_vs;
    let trained_vs: &mut nn::VarStore = if defnet.is_some() {
        &mut vs
    } else {
        &mut oracle_vs
    };
    let mut first_step = 1;
    if opt.resume && weights_path.exists() {
        let c = load_checkpoint(&weights_path)?;
        trained_vs.load(&weights_path)?;
        first_step = c.step + 1;
        // Adam's moments are not saved: they restart from zero.
        tracing::info!(step = c.step, "resuming from checkpoint");
    }
    let trained_vs: &nn::VarStore = trained_vs;
    if opt.sky_head_only {
        let mut frozen = 0;
        for (name, v) in trained_vs.variables() {
            if !name.split('.').any(|part| part == SKY_HEAD_PATH) {
                let _ = v.set_requires_grad(false);
                frozen += 1;
            }
        }
        tracing::info!(frozen, of = trained_vs.len(), "only the sky head trains");
    }
    let mut optimizer = nn::Adam::default().build(trained_vs, opt.lr)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(opt.resume)
        .write(true)
        .truncate(!opt.resume)
        .open(out.join(format!("{name}.log.jsonl")))?;
    let started = std::time::Instant::now();
    let mut last = 0.0;
    let mut done = first_step - 1;
    progress.set_length(opt.steps as u64);
    for step in first_step..=opt.steps {
        if opt
            .minutes
            .is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0)
        {
            break;
        }
        let batch: Vec<(usize, usize, [usize; 2])> = (0..opt.batch)
            .map(|_| {
                let (s, t, target) = candidates[rng.random_range(0..candidates.len())];
                (s, if k == 0 { target } else { t }, [target - 1, target + 1])
            })
            .collect();
        let (loss, terms) = match &defnet {
            None => {
                let img = stack(
                    &batch
                        .iter()
                        .map(|(s, t, _)| &seqs[*s].frames[*t].image)
                        .collect::<Vec<_>>(),
                    device,
                );
                let hint = cfg.motion_hint.then(|| {
                    let hints: Vec<Tensor> = batch
                        .iter()
                        .map(|(s, t, _)| {
                            frame_motion_hint(&seqs[*s], *t, opt.flow_noise)
                                .unwrap_or_else(|| zero_hint(&seqs[*s].frames[*t].flow))
                        })
                        .collect();
                    Tensor::stack(&hints, 0).to_device(device)
                });
                let (logit, sky) = oracle.forward_parts(&img, hint.as_ref());
                let b: Vec<(usize, usize, [usize; 2])> = batch.clone();
                let (mut loss, terms) = view_synthesis_loss(
                    &seqs,
                    &b,
                    (&logit, sky.as_ref()),
                    opt,
                    &cfg,
                    device,
                    pose_net.as_ref().map(|p| (p, pose_trains)),
                );
                if let Some((_, teacher)) = &self_teacher {
                    let target = tch::no_grad(|| {
                        let x = normalise(&img);
                        distillation_teacher(teacher, &teacher.encoder.forward(&x), &x, true)
                    });
                    loss += (&logit - target).abs().mean(Kind::Float) * opt.self_distill;
                }
                (loss, terms)
            }
            Some(net) => {
                let idx: Vec<Vec<usize>> = batch.iter().map(|(_, t, _)| window(&cfg, *t)).collect();
                let images: Vec<Tensor> = (0..cfg.window)
                    .map(|w| {
                        normalise(&stack(
                            &batch
                                .iter()
                                .zip(&idx)
                                .map(|((s, _, _), ix)| &seqs[*s].frames[ix[w]].image)
                                .collect::<Vec<_>>(),
                            device,
                        ))
                    })
                    .collect();
                let rgb: Vec<Vec<Tensor>> = images
                    .iter()
                    .map(|img| tch::no_grad(|| oracle.encoder.forward(img)))
                    .collect();
                let flow: Vec<Vec<Tensor>> = (0..cfg.window)
                    .map(|w| {
                        let f = stack(
                            &batch
                                .iter()
                                .zip(&idx)
                                .map(|((s, _, _), ix)| &seqs[*s].frames[ix[w]].flow)
                                .collect::<Vec<_>>(),
                            device,
                        );
                        net.encode_flow(&noisy_flow(&f, opt.flow_noise))
                    })
                    .collect();
                let image_t = &images[cfg.window - 1];
                let sky_t = cfg
                    .sky_residual
                    .then(|| {
                        tch::no_grad(|| {
                            oracle
                                .decoder
                                .forward_parts(&rgb[cfg.window - 1], image_t, None, Some(None))
                                .1
                        })
                    })
                    .flatten();
                let ego = if cfg.ego_motion {
                    let rows: Vec<Tensor> = batch
                        .iter()
                        .zip(&idx)
                        .map(|((s, _, _), ix)| {
                            ego_motion(&seqs[*s], ix, false)
                                .context("ego_motion: a window frame without a pose")
                        })
                        .collect::<Result<_>>()?;
                    Some(Tensor::stack(&rows, 0).to_device(device))
                } else {
                    None
                };
                let out = net.forward_with_ego(
                    &rgb,
                    &flow,
                    (image_t, sky_t.as_ref()),
                    ego.as_ref(),
                    cfg.height,
                    cfg.width,
                );
                let b: Vec<(usize, usize, [usize; 2])> =
                    batch.iter().map(|(s, t, src)| (*s, t + k, *src)).collect();
                let (mut loss, terms) = view_synthesis_loss(
                    &seqs,
                    &b,
                    (&out.logit, out.sky.as_ref()),
                    opt,
                    &cfg,
                    device,
                    pose_net.as_ref().map(|p| (p, pose_trains)),
                );
                if (opt.distill > 0.0 || opt.feature_loss > 0.0) && !opt.sky_head_only {
                    let future = stack(
                        &b.iter()
                            .map(|(s, t, _)| &seqs[*s].frames[*t].image)
                            .collect::<Vec<_>>(),
                        device,
                    );
                    let future = normalise(&future);
                    let teacher_feats = tch::no_grad(|| oracle.encoder.forward(&future));
                    if opt.distill > 0.0 {
                        let teacher = tch::no_grad(|| {
                            distillation_teacher(
                                &oracle,
                                &teacher_feats,
                                &future,
                                opt.distill_mirror,
                            )
                        });
                        loss += (&out.logit - teacher).abs().mean(Kind::Float) * opt.distill;
                    }
                    if opt.feature_loss > 0.0 {
                        let levels = out.features.len().max(1) as f64;
                        for (f, t) in out.features.iter().zip(&teacher_feats) {
                            loss += (f - t).abs().mean(Kind::Float) * (opt.feature_loss / levels);
                        }
                    }
                }
                (loss, terms)
            }
        };
        // Cosine decay to a tenth over the budget (steps or minutes, whichever ends first), and
        // clipped gradients: without both, Adam at 5e-4 diverged late in an Oracle run.
        let frac = (step as f64 / opt.steps as f64)
            .max(
                opt.minutes
                    .map_or(0.0, |m| started.elapsed().as_secs_f64() / (m * 60.0)),
            )
            .min(1.0);
        optimizer.set_lr(opt.lr * (0.1 + 0.45 * (1.0 + (std::f64::consts::PI * frac).cos())));
        optimizer.backward_step_clip_norm(&loss, 1.0);
        last = loss.double_value(&[]);
        done = step;
        let secs = started.elapsed().as_secs_f64();
        let line = LogLine {
            step,
            seconds: secs,
            loss: last,
            photometric: terms[0],
            smoothness: terms[1],
            automask_kept: terms[2],
            flow_consistency: terms[3],
            sky_head: terms[4],
        };
        writeln!(log, "{}", serde_json::to_string(&line)?)?;
        progress.set_position(step as u64);
        progress.set_message(format!(
            "loss {last:.4} photo {:.4} smooth {:.3} kept {:.2} {:.1} samples/s",
            terms[0],
            terms[1],
            terms[2],
            (step * opt.batch) as f64 / secs
        ));
        if step % opt.checkpoint_every == 0 || step == opt.steps {
            save(trained_vs, &weights_path, &cfg, opt, step, secs, last)?;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let c = save(trained_vs, &weights_path, &cfg, opt, done, secs, last)?;
    crate::viz::plot_loss_log(
        &out.join(format!("{name}.log.jsonl")),
        &out.join(format!("{name}.loss.png")),
    )?;
    progress.finish_and_clear();
    Ok(c)
}

fn save(
    vs: &nn::VarStore,
    path: &Path,
    cfg: &ModelConfig,
    opt: &TrainOptions,
    step: usize,
    secs: f64,
    loss: f64,
) -> Result<Checkpoint> {
    vs.save(path)?;
    let c = Checkpoint {
        config: cfg.clone(),
        options: opt.clone(),
        step,
        seconds: secs,
        samples_per_second: (step * opt.batch) as f64 / secs.max(1e-9),
        last_loss: loss,
    };
    std::fs::write(
        path.with_extension(crate::weights::CONFIG_EXT),
        serde_json::to_string_pretty(&c)?,
    )?;
    Ok(c)
}

/// Which stages [`train_plan`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Stages {
    /// The Oracle, then every horizon (side by side, one thread each).
    All,
    Oracle,
    Forecast,
}

/// A training run of the Oracle and/or the forecasters, as `defnet train` runs it.
#[derive(Debug, Clone)]
pub struct TrainPlan {
    /// Dataset folder (its train split), a folder of bags, or one bag.
    pub data: PathBuf,
    /// Where weights, configs and logs go.
    pub out: PathBuf,
    pub stages: Stages,
    /// Forecast horizons, frames.
    pub horizons: Vec<usize>,
    /// The Oracle of the forecast stage (default: `out`'s).
    pub oracle: Option<PathBuf>,
    /// Ego-motion of the Oracle stage (default: [`pose_source_of`] the training bags).
    pub pose_source: Option<PoseSource>,
    /// CPU threads per job (default: 2 for the Oracle, 1 for each forecaster).
    pub threads: Option<i32>,
    /// Appended to the forecasters' names (ablations, e.g. `_noflow`).
    pub suffix: String,
}

/// What one job of a [`TrainPlan`] trained.
#[derive(Debug, Clone)]
pub struct Trained {
    pub name: String,
    pub checkpoint: Checkpoint,
}

impl Trained {
    fn log(&self) {
        let c = &self.checkpoint;
        tracing::info!(
            job = self.name,
            steps = c.step,
            seconds = format!("{:.0}", c.seconds),
            samples_per_s = format!("{:.1}", c.samples_per_second),
            loss = c.last_loss,
            "trained"
        );
    }
}

/// Odometry when every training bag of `data` has /tf poses, the learned pose net otherwise.
pub fn pose_source_of(data: &Path) -> Result<PoseSource> {
    let bags = crate::data::dataset_bags(data, "train")?;
    let mut all = !bags.is_empty();
    for b in &bags {
        all &= crate::data::bag_has_poses(b)?;
    }
    Ok(if all {
        PoseSource::Odometry
    } else {
        PoseSource::Learned
    })
}

/// Runs `plan`: the Oracle first (two threads), then the forecasters side by side (one
/// thread each: two single-threaded jobs use 2 cores better than one job with two).
/// `options` gives each job its options for the stage it is called with (the pose source is
/// then set here); `progress` a bar for the job of that name. Each job is logged as it ends.
pub fn train_plan(
    plan: &TrainPlan,
    options: &(dyn Fn(Stage) -> TrainOptions + Sync),
    progress: &(dyn Fn(&str) -> indicatif::ProgressBar + Sync),
) -> Result<Vec<Trained>> {
    let trains_oracle = plan.stages != Stages::Forecast;
    // The forecast stage takes the pose source of its Oracle.
    let pose_source = match plan.pose_source {
        Some(p) => {
            if !trains_oracle {
                tracing::warn!("the pose source is ignored: the forecast stage takes the Oracle's");
            }
            p
        }
        None if !trains_oracle => PoseSource::default(),
        None => {
            let p = pose_source_of(&plan.data)?;
            tracing::info!(pose_source = ?p, "pose source from the training bags' /tf");
            p
        }
    };
    let mut trained = Vec::new();
    if trains_oracle {
        tch::set_num_threads(plan.threads.unwrap_or(2));
        let mut o = options(Stage::Oracle);
        o.pose_source = pose_source;
        let name = crate::weights::ORACLE;
        let checkpoint = train(&plan.data, &plan.out, name, &o, &progress(name))?;
        let t = Trained {
            name: name.into(),
            checkpoint,
        };
        t.log();
        trained.push(t);
    }
    if plan.stages != Stages::Oracle {
        tch::set_num_threads(plan.threads.unwrap_or(1));
        let oracle = plan.oracle.clone().unwrap_or_else(|| {
            plan.out.join(format!(
                "{}.{}",
                crate::weights::ORACLE,
                crate::weights::WEIGHTS_EXT
            ))
        });
        std::thread::scope(|scope| -> Result<()> {
            let jobs: Vec<_> = plan
                .horizons
                .iter()
                .map(|&k| {
                    let name = format!("{}{}", crate::weights::forecaster_name(k), plan.suffix);
                    let mut o = options(Stage::Forecast {
                        k,
                        oracle: oracle.clone(),
                    });
                    o.pose_source = pose_source;
                    let bar = progress(&name);
                    scope.spawn(move || {
                        train(&plan.data, &plan.out, &name, &o, &bar)
                            .map(|checkpoint| Trained { name, checkpoint })
                    })
                })
                .collect();
            for j in jobs {
                trained.push(
                    j.join()
                        .map_err(|_| anyhow::anyhow!("training thread panicked"))??,
                );
            }
            Ok(())
        })?;
    }
    Ok(trained)
}

/// The distillation's target: the Oracle's disparity logit of the (normalised) frame t+k,
/// `feats` its encoder's features; with `mirror`, averaged with the Oracle on the mirror image
/// ([`mirror_average`]).
fn distillation_teacher(
    oracle: &Oracle,
    feats: &[Tensor],
    future: &Tensor,
    mirror: bool,
) -> Tensor {
    let single = oracle.decoder.forward(feats, future);
    if !mirror {
        return single;
    }
    let mirrored = future.flip([-1]);
    let mirrored_feats = oracle.encoder.forward(&mirrored);
    mirror_average(&single, &oracle.decoder.forward(&mirrored_feats, &mirrored))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Frame;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    #[test]
    fn initial_weights_of_a_layer_the_network_lacks_are_refused_where_every_weight_must_stay() {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let file = dir.path().join("defnet_k5.safetensors");
        let grown = ModelConfig {
            flow_to_rgb: true,
            ..ModelConfig::tiny(5)
        };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _net = DeFNet::new(&vs.root(), &grown, true);
        vs.save(&file).expect("saving the grown forecaster");
        let plain = nn::VarStore::new(tch::Device::Cpu);
        let _net = DeFNet::new(&plain.root(), &ModelConfig::tiny(5), true);
        let err = load_initial(&plain, &file, "this forecaster", true)
            .expect_err("a sky-head-only run would drop the flow input silently");
        assert!(err.to_string().contains("--flow-to-rgb"), "{err}");
        load_initial(&plain, &file, "this forecaster", false).expect("dropped with a warning");
        let back = nn::VarStore::new(tch::Device::Cpu);
        let _net = DeFNet::new(&back.root(), &grown, true);
        load_initial(&back, &file, "this forecaster", true).expect("every tensor has its variable");
    }

    #[test]
    fn a_forecast_run_keeps_the_layers_of_the_weights_it_starts_from() {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let stage = Stage::Forecast {
            k: 5,
            oracle: dir.path().join("oracle.safetensors"),
        };
        // A forecaster with the given layers: `dir/NAME.json`, and an empty weight file.
        let saved_with =
            |name: &str, ego_motion: bool, flow_to_rgb: bool, (decoder_blocks, refine_blocks)| {
                let c = Checkpoint {
                    config: ModelConfig {
                        ego_motion,
                        flow_to_rgb,
                        decoder_blocks,
                        refine_blocks,
                        ..ModelConfig::tiny(5)
                    },
                    options: TrainOptions::new(stage.clone()),
                    step: 3,
                    seconds: 1.0,
                    samples_per_second: 1.0,
                    last_loss: 0.5,
                };
                let json = serde_json::to_string(&c).expect("a checkpoint serialises");
                std::fs::write(dir.path().join(format!("{name}.json")), json).expect("writing");
                // Only its presence is read here (a resume needs a checkpoint to continue).
                let weights = dir.path().join(format!("{name}.safetensors"));
                std::fs::write(&weights, b"").expect("writing");
                weights
            };
        let saved =
            |name: &str, ego_motion, flow_to_rgb| saved_with(name, ego_motion, flow_to_rgb, (0, 0));
        let inputs = |ego_motion, flow_to_rgb| ForecasterLayers {
            ego_motion,
            flow_to_rgb,
            decoder_blocks: 0,
            refine_blocks: 0,
        };
        let flow = saved("flow", false, true);
        let ego = saved("ego", true, false);
        let blocks = saved_with("blocks", false, true, (2, 0));
        let refined = saved_with("refined", false, true, (0, 1));
        let absent = dir.path().join("none.safetensors");
        let run = |init: Option<&PathBuf>, resume: bool, ego_motion: bool, flow_to_rgb: bool| {
            let mut o = TrainOptions::new(stage.clone());
            (o.init, o.resume, o.ego_motion, o.flow_to_rgb) =
                (init.cloned(), resume, ego_motion, flow_to_rgb);
            o
        };
        let got = |o: &TrainOptions, ckpt: &Path| forecaster_layers(o, ckpt).expect("layers");
        // (init, resume, --ego-motion, --flow-to-rgb, checkpoint) -> inputs built.
        let cases = [
            // From an init: its inputs stay though the options leave them out; the options add.
            (
                (Some(&flow), false, false, false, &absent),
                inputs(false, true),
            ),
            (
                (Some(&flow), false, true, false, &absent),
                inputs(true, true),
            ),
            ((None, false, true, false, &absent), inputs(true, false)),
            // An init without its JSON: only the options' (its extra tensors are reported).
            (
                (Some(&absent), false, false, true, &absent),
                inputs(false, true),
            ),
            // A resume continues its checkpoint: its inputs, over the init's.
            ((Some(&flow), true, false, false, &ego), inputs(true, false)),
            // A resume whose checkpoint is not there yet starts from the init.
            (
                (Some(&flow), true, false, false, &absent),
                inputs(false, true),
            ),
        ];
        for ((init, resume, e, f, ckpt), want) in cases {
            assert_eq!(
                got(&run(init, resume, e, f), ckpt),
                want,
                "{init:?} {resume} {e} {f}"
            );
        }
        // ... and cannot add one.
        let err = forecaster_layers(&run(None, true, false, true), &ego)
            .expect_err("a resume cannot grow the flow input");
        assert!(
            err.to_string().contains("flow_to_rgb") && err.to_string().contains("--init"),
            "{err}"
        );
        // Decoder and refinement blocks: an init's stay, the options' grow them, and a resume
        // keeps its own and cannot grow them.
        type OfOptions = fn(&mut TrainOptions) -> &mut usize;
        type OfLayers = fn(&mut ForecasterLayers) -> &mut usize;
        let cases: [(OfOptions, OfLayers, _, _, _); 2] = [
            (
                |o| &mut o.decoder_blocks,
                |l| &mut l.decoder_blocks,
                &blocks,
                2,
                "decoder",
            ),
            (
                |o| &mut o.refine_blocks,
                |l| &mut l.refine_blocks,
                &refined,
                1,
                "refine",
            ),
        ];
        for (of_options, of_layers, saved, n, name) in cases {
            let asking = |mut o: TrainOptions, n: usize| {
                *of_options(&mut o) = n;
                o
            };
            let mut want = inputs(false, true);
            *of_layers(&mut want) = n;
            assert_eq!(
                got(&run(Some(saved), false, false, false), &absent),
                want,
                "{name}"
            );
            assert_eq!(
                got(&asking(run(Some(&flow), false, false, false), n), &absent),
                want,
                "{name}"
            );
            assert_eq!(got(&run(None, true, false, false), saved), want, "{name}");
            let err = forecaster_layers(&asking(run(None, true, false, false), n + 1), saved)
                .expect_err("a resume cannot grow the blocks");
            assert!(err.to_string().contains(&format!("{name} blocks")), "{err}");
        }
    }

    /// A tensor of `shape` uniform in [0, 1) from `rng`.
    fn uniform(rng: &mut ChaCha8Rng, shape: &[i64]) -> Tensor {
        let n: i64 = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
        Tensor::from_slice(&v).view(shape)
    }

    /// A tensor of `shape` of standard normal numbers from `rng` (Box-Muller).
    fn normal(rng: &mut ChaCha8Rng, shape: &[i64]) -> Tensor {
        let n: i64 = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| {
                let (u, v) = (1.0 - rng.random::<f64>(), rng.random::<f64>());
                ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect();
        Tensor::from_slice(&v).view(shape)
    }

    /// A drive of `n` frames with poses that turn and move a little differently each frame.
    fn drive(n: usize) -> Sequence {
        let frames = (0..n)
            .map(|i| {
                let f = i as f64;
                Frame {
                    stamp_ns: i as i64 * 100_000_000,
                    image: Tensor::zeros([3, 4, 6], (Kind::Float, tch::Device::Cpu)),
                    flow: Tensor::zeros([2, 4, 6], (Kind::Float, tch::Device::Cpu)),
                    pose: Some(Isometry3::from_parts(
                        Translation3::new(0.3 * f.sin(), 0.05 * f, 1.1 * f + 0.02 * f * f),
                        UnitQuaternion::from_euler_angles(0.01 * f, 0.03 * f.cos(), -0.02 * f),
                    )),
                    depth_gt: None,
                }
            })
            .collect();
        Sequence {
            name: "drive".into(),
            frames,
            k: Tensor::eye(3, (Kind::Float, tch::Device::Cpu)),
            source_size: (6, 4),
        }
    }

    #[test]
    fn chained_neighbour_poses_are_the_pose_across_the_baseline() {
        let seqs = [drive(12)];
        // Past and future sources, one clamped to the target itself.
        let batch = [(0, 5, [1, 9]), (0, 2, [0, 6]), (0, 11, [3, 11])];
        let mut asked = Vec::new();
        let chained = chained_poses(&batch, tch::Device::Cpu, |pairs| {
            asked.extend_from_slice(pairs);
            pairs
                .iter()
                .map(|&(si, a, b)| {
                    assert_eq!(a.abs_diff(b), 1, "only neighbours are asked for");
                    relative_pose(&seqs[si], a, b).unwrap()
                })
                .collect()
        });
        for (i, &(_, t, src)) in batch.iter().enumerate() {
            for j in 0..2 {
                let want = relative_pose(&seqs[0], src[j], t).unwrap();
                let got = chained[j].get(i as i64);
                let off = (got - want).abs().max().double_value(&[]);
                assert!(off < 1e-4, "batch {i}, source {j}: off by {off}");
            }
        }
        // Each pair is asked for once, though the past chains of (5, [1, 9]) and
        // (2, [0, 6]) share (1, 2).
        let mut unique = asked.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), asked.len());
        assert_eq!(chain_steps(4, 4), Vec::<(usize, usize)>::new());
        assert_eq!(chain_steps(2, 4), vec![(2, 3), (3, 4)]);
        assert_eq!(chain_steps(6, 4), vec![(6, 5), (5, 4)]);
    }

    #[test]
    fn the_mirror_averaged_teacher_of_a_symmetric_frame_is_symmetric() {
        tch::manual_seed(12);
        let cfg = ModelConfig::tiny(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let oracle = Oracle::new(&vs.root(), &cfg);
        let image = Tensor::rand([1, 3, 64, 128], (Kind::Float, tch::Device::Cpu));
        let image = normalise(&((&image + image.flip([-1])) * 0.5));
        let feats = oracle.encoder.forward(&image);
        let asymmetry = |t: &Tensor| (t - t.flip([-1])).abs().max().double_value(&[]);
        let single = distillation_teacher(&oracle, &feats, &image, false);
        let averaged = distillation_teacher(&oracle, &feats, &image, true);
        assert!(asymmetry(&single) > 1e-4, "{}", asymmetry(&single));
        assert!(asymmetry(&averaged) < 1e-5, "{}", asymmetry(&averaged));
    }

    /// The view synthesis is blind to a mirror: a sample of the mirrored drive, scored with
    /// the mirrored depth, has the loss of the sample itself, every term included (the wide
    /// baseline, the road bound, the flow consistency). So `mirror` adds samples of the same
    /// objective, not a different one.
    #[test]
    fn a_mirrored_sample_has_the_loss_of_the_sample() {
        // The data come from a generator of the test's own: torch's is global, and the tests
        // that run beside this one (building networks) draw from it too.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (h, w) = (16, 24);
        let mut seq = drive(12);
        for f in &mut seq.frames {
            f.image = uniform(&mut rng, &[3, h, w]);
            f.flow = normal(&mut rng, &[2, h, w]);
        }
        seq.k = Tensor::from_slice(&[20f32, 0.0, 9.4, 0.0, 20.0, 7.3, 0.0, 0.0, 1.0]).view([3, 3]);
        let mirrored = [seq.mirrored()];
        let seqs = [seq];
        let mut opt = TrainOptions::new(Stage::Oracle);
        opt.wide_baseline = 3;
        opt.road_bound = 1.0;
        // The flow terms' input noise is drawn afresh on each call.
        opt.flow_noise = 0.0;
        let mut cfg = ModelConfig::tiny(0);
        (cfg.height, cfg.width) = (h, w);
        let batch = [(0, 5, [4, 6]), (0, 8, [7, 9])];
        // Depths of about 6 m on the left to 45 m on the right: everything stays in front of
        // every source camera (a point behind one projects through a clamped depth, which no
        // mirror undoes), and the unmirrored depth is wrong for the mirrored drive.
        let across = Tensor::linspace(-4.0, -6.5, w, (Kind::Float, tch::Device::Cpu));
        let logit = uniform(&mut rng, &[2, 1, h, w]) * 0.3 + across;
        let score = |seqs: &[Sequence], logit: &Tensor| {
            let (loss, terms) = view_synthesis_loss(
                seqs,
                &batch,
                (logit, None),
                &opt,
                &cfg,
                tch::Device::Cpu,
                None,
            );
            (loss.double_value(&[]), terms)
        };
        let (loss, terms) = score(&seqs, &logit);
        let (m_loss, m_terms) = score(&mirrored, &logit.flip([3]));
        assert!(
            (loss - m_loss).abs() < 1e-4 * loss,
            "loss {loss}, mirrored {m_loss}; terms {terms:?}, mirrored {m_terms:?}"
        );
        for (i, (a, b)) in terms.iter().zip(&m_terms).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * a.abs().max(1e-6),
                "term {i}: {a} against {b}"
            );
        }
        assert!(terms[3] > 0.0, "the flow term took part");
        // The unmirrored depth on the mirrored drive is another sample.
        let (_, other) = score(&mirrored, &logit);
        assert!(
            (other[3] - terms[3]).abs() > 1e-2 * terms[3],
            "flow term {} against {}",
            other[3],
            terms[3]
        );
    }

    #[test]
    fn metres_per_unit_reads_the_camera_height_off_the_road_in_the_bottom_rows() {
        let (h, w, height) = (16, 8, 1.5);
        let k = Tensor::from_slice(&[8f32, 0.0, 4.0, 0.0, 8.0, 4.0, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let road = road_plane_depth(&k, h, w, height, ROAD_MARGIN_PX);
        // The road itself at a quarter of its metres, as a unit-scaled depth would be.
        let s = metres_per_unit(&(&road / 4.0), &k, height);
        assert!((s.double_value(&[0, 0, 0, 0]) - 4.0).abs() < 1e-4, "{s}");
        // 0.3 units of travel at 4 m per unit is the 1.2 m the sky labels ask for.
        assert!(0.3 * s.double_value(&[0, 0, 0, 0]) >= SKY_MIN_TRAVEL_M);
        // A camera whose horizon lies below the image: no road to read a scale from.
        let high =
            Tensor::from_slice(&[8f32, 0.0, 4.0, 0.0, 8.0, 40.0, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let none = metres_per_unit(
            &Tensor::ones([1, 1, h, w], (Kind::Float, tch::Device::Cpu)),
            &high,
            height,
        );
        assert!(none.double_value(&[0, 0, 0, 0]).is_nan(), "{none}");
    }

    #[test]
    fn the_road_bound_is_the_depths_logit_and_none_beyond_the_range() {
        let cfg = ModelConfig::tiny(0);
        let depth = Tensor::from_slice(&[5.0f32, 40.0, cfg.max_depth as f32, f32::INFINITY])
            .view([1, 1, 2, 2]);
        let b = depth_logit_bound(&depth, &cfg);
        for (i, d) in [5.0, 40.0].iter().enumerate() {
            let want = depth_to_logit(*d, cfg.min_depth, cfg.max_depth);
            let got = b.double_value(&[0, 0, 0, i as i64]);
            assert!((got - want).abs() < 1e-4, "{d} m: {got} against {want}");
        }
        assert_eq!(b.double_value(&[0, 0, 1, 0]), f64::NEG_INFINITY);
        assert_eq!(b.double_value(&[0, 0, 1, 1]), f64::NEG_INFINITY);
        // Back through the sigmoid the bound is the depth it came from.
        let back = logit_to_depth(&b.narrow(2, 0, 1), cfg.min_depth, cfg.max_depth);
        assert!((back.double_value(&[0, 0, 0, 1]) - 40.0).abs() < 1e-2);
    }
}
