//! How good the motion hint is on its own (models/EXPERIMENTS.md: "A motion hint"): the depth that
//! the previous frame's flow and the /tf motion triangulate for the current frame, against the
//! ground truth, with the bags' exact flow and with the built-in DIS flow.
//!
//! `cargo run --release --example motion_hint -- DATA [SPLIT] [SCENES]`
//!
//! Per band of the hint's trust channel, over frames with a previous frame and a pose and
//! pixels with a true depth under 80 m: the share of such pixels in the band, and there the
//! AbsRel of the hint's depth (its inverse depth, clamped at 1 m, capped at 80 m) and the
//! share within 25 % of the truth (d < 1.25). Moving traffic and the focus of expansion
//! make the mean large: the network has to learn where to believe it.

#[path = "common/mod.rs"]
mod common;

use anyhow::Result;
use common::{Args, FLOWS};
use defnet_model::config::ModelConfig;
use defnet_model::geometry::HINT_DEPTH_M;
use defnet_model::train::frame_motion_hint;
use tch::{Kind, Tensor};

/// Lower edges of the trust bands.
const BANDS: [f64; 5] = [0.0, 0.2, 0.5, 0.8, 0.95];
/// Scored depth range, metres.
const FAR_M: f64 = 80.0;

fn main() -> Result<()> {
    let usage = "usage: motion_hint DATA [SPLIT (val)] [SCENES (16)]";
    let args = Args::parse(usage)?;
    anyhow::ensure!(args.rest.is_empty(), "{usage}");
    let cfg = ModelConfig::tiny(0);
    let (h, w) = (cfg.height, cfg.width);
    for (name, dis) in FLOWS {
        let mut px = [0f64; BANDS.len()];
        let mut err = [0f64; BANDS.len()];
        let mut close = [0f64; BANDS.len()];
        let mut frames = 0;
        let drives = args.drives(&cfg, dis)?;
        for seq in &drives {
            for t in 1..seq.frames.len() {
                let (Some(hint), Some(gt)) =
                    (frame_motion_hint(seq, t, 0.0), &seq.frames[t].depth_gt)
                else {
                    continue;
                };
                frames += 1;
                let gt = Tensor::from_slice(gt).view([1, h, w]);
                let valid = gt.lt(FAR_M).logical_and(&gt.gt(0.0));
                let depth =
                    (hint.get(0).clamp_min(1e-3).reciprocal() * HINT_DEPTH_M).clamp_max(FAR_M);
                let rel = ((&depth - &gt).abs() / &gt).where_self(&valid, &gt.zeros_like());
                let ratio = (&depth / &gt).maximum(&(&gt / &depth));
                let near = ratio.lt(1.25).logical_and(&valid).to_kind(Kind::Float);
                let trust = hint.get(1);
                for (i, lo) in BANDS.iter().enumerate() {
                    let hi = BANDS.get(i + 1).copied().unwrap_or(2.0);
                    let band = trust.ge(*lo).logical_and(&trust.lt(hi)).logical_and(&valid);
                    px[i] += band.sum(Kind::Double).double_value(&[]);
                    let band = band.to_kind(Kind::Float);
                    err[i] += (&rel * &band).sum(Kind::Double).double_value(&[]);
                    close[i] += (&near * &band).sum(Kind::Double).double_value(&[]);
                }
            }
        }
        let total: f64 = px.iter().sum();
        println!(
            "{name} flow, {}, {} scenes, {frames} frames:",
            args.split,
            drives.len()
        );
        println!("| trust | share of pixels < {FAR_M} m | hint AbsRel | hint d < 1.25 |");
        println!("|---|---|---|---|");
        for (i, lo) in BANDS.iter().enumerate() {
            let hi = BANDS.get(i + 1).map_or("1".to_string(), |v| v.to_string());
            println!(
                "| [{lo}, {hi}) | {:.3} | {:.3} | {:.3} |",
                px[i] / total.max(1.0),
                err[i] / px[i].max(1.0),
                close[i] / px[i].max(1.0)
            );
        }
        println!(
            "| all | 1.000 | {:.3} | {:.3} |",
            err.iter().sum::<f64>() / total.max(1.0),
            close.iter().sum::<f64>() / total.max(1.0)
        );
    }
    Ok(())
}
