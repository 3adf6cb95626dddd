//! How far the last observed optical flow, extrapolated at constant image velocity, carries frame
//! t's depth to frame t+k (models/EXPERIMENTS.md: "Extrapolating the flow"): the true depth of t
//! moved that way against the true depth of t+k, beside the true depth of t copied. It bounds what
//! a forecaster gains from seeding its feature warp with the flow.
//!
//! `cargo run --release --example flow_extrapolation -- DATA [SPLIT] [SCENES]`
//!
//! The flow of frame t runs from t-1 to t on t-1's grid. Inverted, it is the displacement of
//! t's pixels back into t-1; negated and times k, where they land in t+k; inverted once more,
//! where each pixel of t+k comes from in t (`geometry::extrapolated_displacement`). AbsRel over
//! the pixels with a true depth under 80 m at t+k, depth capped at 80 m, scene means.

#[path = "common/mod.rs"]
mod common;

use anyhow::Result;
use common::{Args, FLOWS};
use defnet_model::config::ModelConfig;
use defnet_model::geometry::{extrapolated_displacement, sample_nearest};
use tch::{Kind, Tensor};

/// Scored depth range, metres.
const FAR_M: f64 = 80.0;
/// Horizons, frames.
const HORIZONS: [i64; 3] = [1, 5, 10];
/// The first forecast frame: the window (t-9, t-6, t-3, t) must lie in the drive.
const FIRST: usize = 9;

fn main() -> Result<()> {
    let usage = "usage: flow_extrapolation DATA [SPLIT (val)] [SCENES (16)]";
    let args = Args::parse(usage)?;
    anyhow::ensure!(args.rest.is_empty(), "{usage}");
    let cfg = ModelConfig::tiny(0);
    let (h, w) = (cfg.height, cfg.width);
    println!("| flow | k | true depth of t copied | moved by the extrapolated flow | scenes where moved wins | the better of the two per pixel (a bound) |");
    println!("|---|---|---|---|---|---|");
    for (name, dis) in FLOWS {
        let drives = args.drives(&cfg, dis)?;
        for k in HORIZONS {
            let (mut copy, mut moved, mut best, mut wins) = (Vec::new(), Vec::new(), Vec::new(), 0);
            for seq in &drives {
                let (mut c, mut m, mut b, mut n) = (0.0, 0.0, 0.0, 0usize);
                for t in FIRST..seq.frames.len().saturating_sub(k as usize) {
                    let (Some(now), Some(then)) = (
                        &seq.frames[t].depth_gt,
                        &seq.frames[t + k as usize].depth_gt,
                    ) else {
                        continue;
                    };
                    let now = Tensor::from_slice(now).view([1, 1, h, w]).clamp_max(FAR_M);
                    let then = Tensor::from_slice(then).view([1, 1, h, w]);
                    let valid = then.lt(FAR_M).logical_and(&then.gt(0.0));
                    let count = valid.sum(Kind::Double).double_value(&[]);
                    if count == 0.0 {
                        continue;
                    }
                    let flow = seq.frames[t].flow.unsqueeze(0);
                    let d = extrapolated_displacement(&flow, k as f64);
                    let warped = sample_nearest(&now, &d);
                    let rel = |x: &Tensor| {
                        ((x - &then).abs() / &then.clamp_min(1e-3))
                            .where_self(&valid, &then.zeros_like())
                            .sum(Kind::Double)
                            .double_value(&[])
                            / count
                    };
                    c += rel(&now);
                    m += rel(&warped);
                    let e_now = (&now - &then).abs();
                    let best = now.where_self(&e_now.le_tensor(&(&warped - &then).abs()), &warped);
                    b += rel(&best);
                    n += 1;
                }
                if n > 0 {
                    copy.push(c / n as f64);
                    moved.push(m / n as f64);
                    best.push(b / n as f64);
                    wins += usize::from(m < c);
                }
            }
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            println!(
                "| {name} | {k} | {:.3} | {:.3} | {wins} of {} | {:.3} |",
                mean(&copy),
                mean(&moved),
                copy.len(),
                mean(&best)
            );
        }
    }
    Ok(())
}
