//! Whether the Oracle's objective or its optimisation holds the depth back (models/EXPERIMENTS.md:
//! "Traffic and the road plane"): the view synthesis' per-pixel photometric error with the Oracle's
//! depth against the same error with the true depth, on the pixels where the Oracle is more than
//! 25 % off.
//!
//! `cargo run --release --example objective_at_truth -- DATA [SPLIT] [SCENES] [WEIGHTS]`
//!
//! The error is the training objective's at full resolution: monodepth2's SSIM + L1 with the
//! per-pixel minimum over the neighbours t-1 and t+1 and the automask, plus the same over
//! t-8 and t+8 (the shipped `--wide-baseline 8`), with the odometry poses. Where the true
//! depth's error is lower, the objective would move the Oracle towards the truth and the
//! optimisation has not got there; where it is higher, the objective itself prefers the
//! wrong depth (moving traffic breaks the static-scene warp); where both are equal the
//! automask dropped the pixel and nothing pulls it either way. It also prints how much of the
//! AbsRel the moving pixels hold too near and too far, and the AbsRel with the depth cut at
//! the road plane below the horizon (what `defnet train --road-bound` trains for).

#[path = "common/mod.rs"]
mod common;

use anyhow::{Context, Result};
use common::Args;
use defnet_model::data::{relative_pose, Sequence};
use defnet_model::geometry::{inverse_warp, rigid_flow, road_plane_depth};
use defnet_model::losses::{min_reprojection, LossWeights};
use defnet_model::nets::logit_to_depth;
use defnet_model::train::load_oracle;
use std::path::PathBuf;
use tch::{Kind, Tensor};

/// Scored depth range, metres (the evaluation's).
const FAR_M: f64 = 80.0;
/// The shipped wide baseline, frames.
const WIDE: usize = 8;
/// Where the Oracle counts as wrong: off by more than this ratio (d < 1.25 fails).
const WRONG_RATIO: f64 = 1.25;
/// A pixel moves on its own when its input flow is this far (px) from the true depth's rigid flow.
const MOVES_PX: f64 = 1.0;
/// Errors closer than this count as a tie (the automask's identity error, equal for both).
const TIE: f64 = 1e-6;
/// The drives' camera height above the road, metres.
const CAMERA_HEIGHT_M: f64 = defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M;
/// How far beyond the road plane a depth may lie before the bound cuts it (pitch jitter).
const GROUND_MARGIN: f64 = 0.05;

/// Per-pixel objective (1 x 1 x H x W): the near and the wide term's per-pixel minimum.
fn objective(seq: &Sequence, t: usize, depth: &Tensor, w: &LossWeights) -> Option<Tensor> {
    let target = seq.frames[t].image.unsqueeze(0);
    let k = seq.k.unsqueeze(0);
    let term = |sources: [usize; 2]| -> Option<Tensor> {
        let mut warped = Vec::new();
        let mut images = Vec::new();
        for s in sources {
            let pose = relative_pose(seq, s, t)?.unsqueeze(0);
            let image = seq.frames[s].image.unsqueeze(0);
            warped.push(inverse_warp(&image, depth, &pose, &k).0);
            images.push(image);
        }
        Some(min_reprojection(&target, &warped, &images, w, true, None).0)
    };
    Some(term([t - 1, t + 1])? + term([t - WIDE, t + WIDE])?)
}

/// The sum of `x` over the pixels where `mask` (bool) holds.
fn masked_sum(x: &Tensor, mask: &Tensor) -> f64 {
    x.where_self(mask, &x.zeros_like())
        .sum(Kind::Double)
        .double_value(&[])
}

fn main() -> Result<()> {
    let usage = "usage: objective_at_truth DATA [SPLIT (val)] [SCENES (16)] [WEIGHTS (models)]";
    let args = Args::parse(usage)?;
    anyhow::ensure!(args.rest.len() <= 1, "{usage}");
    let weights = PathBuf::from(args.rest.first().map_or("models", String::as_str));
    let (_vs, oracle, cfg) = load_oracle(weights.join("oracle"))
        .with_context(|| format!("loading {}/oracle", weights.display()))?;
    let (h, w) = (cfg.height, cfg.width);
    let loss_weights = LossWeights::monodepth2();
    let drives = args.drives(&cfg, None)?;
    // Per class of wrong pixel: [truth lower, tie, truth higher]; moving pixels apart.
    let mut counts = [[0f64; 3]; 2];
    // The same classes' summed relative error (their share of the AbsRel).
    let mut errors = [[0f64; 3]; 2];
    let mut total_error = 0f64;
    // The moving wrong pixels' summed relative error: published too near, too far.
    let mut direction = [0f64; 2];
    let mut bounded_error = 0f64;
    let (mut mean_oracle, mut mean_truth, mut pixels, mut wrong, mut frames) =
        (0f64, 0f64, 0f64, 0f64, 0usize);
    let _guard = tch::no_grad_guard();
    for seq in &drives {
        let n = seq.frames.len();
        for t in WIDE..n.saturating_sub(WIDE) {
            let Some(gt) = &seq.frames[t].depth_gt else {
                continue;
            };
            let gt = Tensor::from_slice(gt).view([1, 1, h, w]);
            let logit = oracle.forward(&seq.frames[t].image.unsqueeze(0));
            let depth = logit_to_depth(&logit, cfg.min_depth, cfg.max_depth);
            // The truth as the network could output it: within its depth range, the sky at
            // the far end.
            let truth = gt
                .nan_to_num(cfg.max_depth, cfg.max_depth, 0.0)
                .clamp(cfg.min_depth, cfg.max_depth);
            let (Some(e_oracle), Some(e_truth)) = (
                objective(seq, t, &depth, &loss_weights),
                objective(seq, t, &truth, &loss_weights),
            ) else {
                continue;
            };
            frames += 1;
            let valid = gt.lt(FAR_M).logical_and(&gt.gt(0.0));
            let vf = valid.to_kind(Kind::Float);
            pixels += vf.sum(Kind::Double).double_value(&[]);
            mean_oracle += (&e_oracle * &vf).sum(Kind::Double).double_value(&[]);
            mean_truth += (&e_truth * &vf).sum(Kind::Double).double_value(&[]);
            let ratio = (&depth / &truth).maximum(&(&truth / &depth));
            let is_wrong = ratio.gt(WRONG_RATIO).logical_and(&valid);
            wrong += is_wrong.sum(Kind::Double).double_value(&[]);
            // Flow t -> t+1 on t's grid is frame t+1's input flow.
            let flow = seq.frames[t + 1].flow.unsqueeze(0);
            let pose = relative_pose(seq, t + 1, t).context("pose")?.unsqueeze(0);
            let k = seq.k.unsqueeze(0);
            let moves = (rigid_flow(&truth, &pose, &k) - &flow)
                .square()
                .sum_dim_intlist([1i64].as_slice(), true, Kind::Float)
                .sqrt()
                .gt(MOVES_PX);
            let d = &e_truth - &e_oracle;
            let abs_rel = |d: &Tensor| (d.clamp_max(FAR_M) - &gt).abs() / &gt;
            let rel = abs_rel(&depth);
            total_error += masked_sum(&rel, &valid);
            // What the ground plane bounds: below the horizon nothing lies beyond the road.
            let road = road_plane_depth(&k, h, w, CAMERA_HEIGHT_M, 0.0);
            let bounded = depth.minimum(&(road * (1.0 + GROUND_MARGIN)));
            bounded_error += masked_sum(&abs_rel(&bounded), &valid);
            // Where the moving pixels' error lies: too near or too far.
            let mw = is_wrong.logical_and(&moves);
            let nearer = depth.lt_tensor(&truth);
            for (i, o) in [
                mw.logical_and(&nearer),
                mw.logical_and(&nearer.logical_not()),
            ]
            .iter()
            .enumerate()
            {
                direction[i] += masked_sum(&rel, o);
            }
            for (class, sel) in [
                (0, is_wrong.logical_and(&moves.logical_not())),
                (1, is_wrong.logical_and(&moves)),
            ] {
                let outcomes = [d.lt(-TIE), d.abs().le(TIE), d.gt(TIE)];
                for (i, o) in outcomes.iter().enumerate() {
                    let o = o.logical_and(&sel);
                    counts[class][i] += o.sum(Kind::Double).double_value(&[]);
                    errors[class][i] += masked_sum(&rel, &o);
                }
            }
        }
    }
    println!(
        "{}, {} scenes, {frames} frames, weights {}:",
        args.split,
        drives.len(),
        weights.display()
    );
    println!(
        "mean objective on pixels < {FAR_M} m: Oracle's depth {:.4}, true depth {:.4}",
        mean_oracle / pixels.max(1.0),
        mean_truth / pixels.max(1.0)
    );
    println!(
        "Oracle off by more than {WRONG_RATIO}x: {:.3} of those pixels",
        wrong / pixels.max(1.0)
    );
    println!(
        "| wrong pixels | share of them | truth's error lower | tie (automasked) | truth's error \
         higher | share of the AbsRel: lower / tie / higher |"
    );
    println!("|---|---|---|---|---|---|");
    for (name, c, e) in [
        ("static", counts[0], errors[0]),
        ("moving", counts[1], errors[1]),
    ] {
        let all: f64 = c.iter().sum();
        let share = |x: f64| x / total_error.max(1e-9);
        println!(
            "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} / {:.3} / {:.3} |",
            all / wrong.max(1.0),
            c[0] / all.max(1.0),
            c[1] / all.max(1.0),
            c[2] / all.max(1.0),
            share(e[0]),
            share(e[1]),
            share(e[2])
        );
    }
    println!(
        "moving wrong pixels' share of the AbsRel: too near {:.3}, too far {:.3}",
        direction[0] / total_error.max(1e-9),
        direction[1] / total_error.max(1e-9)
    );
    println!(
        "AbsRel on these pixels (depth capped at {FAR_M} m): {:.3}",
        total_error / pixels.max(1.0)
    );
    println!(
        "the same with the depth cut at the road plane's (+{GROUND_MARGIN}) below the horizon: {:.3}",
        bounded_error / pixels.max(1.0)
    );
    Ok(())
}
