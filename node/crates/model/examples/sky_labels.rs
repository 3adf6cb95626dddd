//! How well the sky head's parallax test tells true sky from surfaces, with the bags' exact
//! flow and with the built-in DIS flow (models/EXPERIMENTS.md: "Sky heads and estimated flow").
//!
//! `cargo run --release --example sky_labels -- DATA [SPLIT] [SCENES] [MIN_TRAVEL_M] [POSE_NET]`
//!
//! For every frame pair (t, t+1) whose camera moved at least MIN_TRAVEL_M, and every pixel
//! more than [`SKY_MARGIN_PX`] above the horizon, the parallax of the input flow against the
//! flow of infinity under the /tf motion (what `--sky-parallax-px` and
//! `--sky-surface-parallax-px` threshold), split by the ground truth: sky (+inf) and
//! surfaces nearer than 80 m. Prints, per threshold, the share of each under it. With
//! POSE_NET (a learned-pose Oracle's `.safetensors`) the flow of infinity is that of the pose
//! net's motion instead, as the labels see it with learned poses (/tf still picks the pairs).

#[path = "common/mod.rs"]
mod common;

use anyhow::{Context, Result};
use common::{Args, FLOWS};
use defnet_model::config::ModelConfig;
use defnet_model::data::relative_pose;
use defnet_model::geometry::{above_horizon, parallax};
use defnet_model::train::{load_pose_net, pose_net_pairs, SKY_MARGIN_PX};
use tch::{Kind, Tensor};

/// Parallax thresholds, pixels between neighbouring frames.
const THRESHOLDS_PX: [f64; 8] = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0];
/// True depth under which a pixel counts as a surface, metres (as the planner's view).
const SURFACE_M: f64 = 80.0;

fn main() -> Result<()> {
    let args = Args::parse(
        "usage: sky_labels DATA [SPLIT (val)] [SCENES (16)] [MIN_TRAVEL_M (0.4)] [POSE_NET]",
    )?;
    let min_travel: f64 = args
        .rest
        .first()
        .map_or(Ok(0.4), |s| s.parse())
        .context("MIN_TRAVEL_M: metres")?;
    let pose_net = args
        .rest
        .get(1)
        .map(|p| load_pose_net(std::path::PathBuf::from(p), tch::Device::Cpu))
        .transpose()?;
    let cfg = ModelConfig::tiny(5);
    let (h, w) = (cfg.height, cfg.width);
    for (name, dis) in FLOWS {
        let mut sky_under = [0f64; THRESHOLDS_PX.len()];
        let mut surface_under = [0f64; THRESHOLDS_PX.len()];
        let (mut sky_px, mut surface_px, mut pairs) = (0f64, 0f64, 0usize);
        let drives = args.drives(&cfg, dis)?;
        for seq in &drives {
            let k = seq.k.unsqueeze(0);
            let up = above_horizon(&k, h, w, SKY_MARGIN_PX);
            for t in 0..seq.frames.len().saturating_sub(1) {
                // The flow of frame t+1 lives on frame t's grid and points into t+1.
                let (Some(pose), Some(gt)) =
                    (relative_pose(seq, t + 1, t), &seq.frames[t].depth_gt)
                else {
                    continue;
                };
                let travel = pose.narrow(0, 0, 3).select(1, 3).norm().double_value(&[]);
                if travel < min_travel {
                    continue;
                }
                pairs += 1;
                let gt = Tensor::from_slice(gt).view([1, 1, h, w]);
                let motion = match &pose_net {
                    None => pose.unsqueeze(0),
                    Some(net) => tch::no_grad(|| {
                        let pair = [(0, t + 1, t)];
                        pose_net_pairs(net, std::slice::from_ref(seq), &pair, tch::Device::Cpu)
                            .remove(0)
                            .unsqueeze(0)
                    }),
                };
                let shown = parallax(&seq.frames[t + 1].flow.unsqueeze(0), &motion, &k);
                let sky = gt.isinf().to_kind(Kind::Float) * &up;
                let surface = gt.lt(SURFACE_M).to_kind(Kind::Float) * &up;
                let sum = |x: &Tensor| x.sum(Kind::Double).double_value(&[]);
                sky_px += sum(&sky);
                surface_px += sum(&surface);
                for (i, &th) in THRESHOLDS_PX.iter().enumerate() {
                    let under = shown.lt(th).to_kind(Kind::Float);
                    sky_under[i] += sum(&(&under * &sky));
                    surface_under[i] += sum(&(&under * &surface));
                }
            }
        }
        println!(
            "{name} flow, {}, {} scenes, {pairs} frame pairs moving >= {min_travel} m: \
             {sky_px:.0} px of true sky and {surface_px:.0} px of surfaces < {SURFACE_M} m above the horizon",
            args.split,
            drives.len()
        );
        println!("| parallax under (px) | of the true sky | of the surfaces |");
        println!("|---|---|---|");
        for (i, th) in THRESHOLDS_PX.iter().enumerate() {
            println!(
                "| {th} | {:.3} | {:.3} |",
                sky_under[i] / sky_px.max(1.0),
                surface_under[i] / surface_px.max(1.0)
            );
        }
    }
    Ok(())
}
