//! How much per-pixel depth error the planner's view tolerates (README: "The planner's
//! view and the sky"): the true depth of each frame, multiplied by log-normal noise, against
//! the same true depth, scored as `defnet eval` scores a forecast (`PlannerView`: the nearest
//! obstacle in the default corridor within 15 %, and phantoms nearer than half).
//!
//! `cargo run --release --example planner_noise -- DATA [SPLIT] [SCENES]`
//!
//! The noise is `exp(sigma * n)` per pixel, `n` of unit variance: independent per pixel, or
//! smoothed over a square of `r` pixels (then scaled back to unit variance), so that a
//! patch errs together as a network's depth does. The sky stays +inf and nothing moves: only
//! the size of the per-pixel error is measured, not the forecasting.

#[path = "common/mod.rs"]
mod common;

use anyhow::Result;
use common::Args;
use defnet_model::eval::PlannerView;
use tch::{Kind, Tensor};

/// Scored depth range, metres (the evaluation's).
const FAR_M: f32 = 80.0;
/// Noise sizes, log scale (the AbsRel each gives is printed beside it).
const SIGMAS: [f64; 6] = [0.02, 0.05, 0.1, 0.15, 0.2, 0.3];
/// Side of the square the noise is smoothed over, pixels (1: independent per pixel).
const PATCHES: [i64; 3] = [1, 5, 11];

fn main() -> Result<()> {
    let args = Args::parse("usage: planner_noise DATA [SPLIT] [SCENES]")?;
    let cfg = defnet_model::config::ModelConfig::tiny(0);
    let drives = args.drives(&cfg, None)?;
    tch::manual_seed(0);
    println!("| noise patch (px) | sigma | AbsRel | forecasts | within 15 % | phantoms (< half) |");
    println!("|---|---|---|---|---|---|");
    for patch in PATCHES {
        for sigma in SIGMAS {
            let mut view = PlannerView::default();
            let (mut err, mut n) = (0.0f64, 0usize);
            for seq in &drives {
                let size = seq.source_size;
                let k = Vec::<f64>::try_from(seq.k.to_kind(Kind::Double).flatten(0, -1))?;
                let intr = [k[0], k[4], k[2], k[5]];
                for f in &seq.frames {
                    let Some(gt) = &f.depth_gt else { continue };
                    let noise = unit_noise(patch, (size.1 as i64, size.0 as i64));
                    let pred: Vec<f32> = gt
                        .iter()
                        .zip(&noise)
                        .map(|(&g, &e)| {
                            if g.is_finite() && g < FAR_M {
                                g * (sigma * f64::from(e)).exp() as f32
                            } else {
                                g
                            }
                        })
                        .collect();
                    for (&g, &p) in gt.iter().zip(&pred) {
                        if g.is_finite() && g > 1e-3 && g < FAR_M {
                            err += f64::from((p.min(FAR_M) - g).abs() / g);
                            n += 1;
                        }
                    }
                    view.add(gt, &pred, size, intr);
                }
            }
            println!(
                "| {patch} | {sigma} | {:.3} | {} | {:.3} | {} |",
                err / n.max(1) as f64,
                view.forecasts,
                view.within_fraction(),
                view.phantoms
            );
        }
    }
    Ok(())
}

/// Unit-variance noise of `size` (rows, columns), smoothed over `patch` x `patch` pixels.
fn unit_noise(patch: i64, size: (i64, i64)) -> Vec<f32> {
    let n = Tensor::randn([1, 1, size.0, size.1], (Kind::Float, tch::Device::Cpu));
    let n = if patch > 1 {
        let s = n.avg_pool2d(
            [patch, patch],
            [1, 1],
            [patch / 2, patch / 2],
            false,
            false,
            None,
        );
        &s / s.std(true)
    } else {
        n
    };
    Vec::<f32>::try_from(n.flatten(0, -1)).unwrap_or_default()
}
