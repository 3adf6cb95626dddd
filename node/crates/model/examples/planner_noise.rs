//! How much per-pixel depth error the planner's view tolerates (models/EXPERIMENTS.md: "How much
//! error the planner's view tolerates"): the true depth of each frame, multiplied by log-normal
//! noise, against the same true depth, scored as `defnet eval` scores a forecast (`PlannerView`:
//! the nearest obstacle in the default corridor within 15 %, and phantoms nearer than half).
//!
//! `cargo run --release --example planner_noise -- DATA [SPLIT] [SCENES]`
//!
//! The noise is `exp(sigma * n)` per pixel, `n` of unit variance: independent per pixel, or
//! smoothed over a square of `r` pixels (then scaled back to unit variance), so that a
//! patch errs together as a network's depth does. The sky stays +inf and nothing moves: only
//! the size of the per-pixel error is measured, not the forecasting.
//!
//! A second table asks whether another corridor (a higher kerb, more pixels to make an
//! obstacle) would tolerate the noise, and what it costs: how often that corridor on the
//! true depth still finds the default corridor's obstacle (within 15 %), and how often it
//! places it farther (an obstacle it misses).

#[path = "common/mod.rs"]
mod common;

use anyhow::{Context, Result};
use common::Args;
use defnet_model::data::Sequence;
use defnet_model::eval::{source_intrinsics, PlannerView};
use defnet_msgs::planning::{Corridor, DepthView};
use tch::{Kind, Tensor};

/// Scored depth range, metres (the evaluation's).
const FAR_M: f32 = 80.0;
/// Noise sizes, log scale (the AbsRel each gives is printed beside it).
const SIGMAS: [f64; 6] = [0.02, 0.05, 0.1, 0.15, 0.2, 0.3];
/// Side of the square the noise is smoothed over, pixels (1: independent per pixel).
const PATCHES: [i64; 3] = [1, 5, 11];
/// The corridors of the second table: (kerb height in metres, pixels that make an obstacle).
const CORRIDORS: [(f64, usize); 6] = [
    (0.3, 4),
    (0.3, 16),
    (0.5, 4),
    (0.5, 16),
    (0.8, 4),
    (0.8, 16),
];
/// The noise of the second table: (patch, sigma).
const HARD: [(i64, f64); 3] = [(1, 0.1), (11, 0.1), (11, 0.15)];

fn main() -> Result<()> {
    let args = Args::parse("usage: planner_noise DATA [SPLIT] [SCENES]")?;
    let cfg = defnet_model::config::ModelConfig::tiny(0);
    let drives = args.drives(&cfg, None)?;
    let default = Corridor::default();
    println!("| noise patch (px) | sigma | AbsRel | forecasts | within 15 % | phantoms (< half) |");
    println!("|---|---|---|---|---|---|");
    for patch in PATCHES {
        for sigma in SIGMAS {
            let (view, abs_rel) = score(&drives, &default, patch, sigma)?;
            println!(
                "| {patch} | {sigma} | {abs_rel:.3} | {} | {:.3} | {} |",
                view.forecasts,
                view.within_fraction(),
                view.phantoms
            );
        }
    }
    println!();
    print!("| kerb (m) | pixels | truth: the default's obstacle within 15 % / farther |");
    for (patch, sigma) in HARD {
        print!(" {sigma}, {patch} px: within 15 % / phantoms |");
    }
    println!("\n|---|---|---|{}", "---|".repeat(HARD.len()));
    for (kerb, pixels) in CORRIDORS {
        let c = Corridor {
            min_height_m: kerb,
            min_pixels: pixels,
            ..default
        };
        let (same, farther) = against_default(&drives, &c)?;
        print!("| {kerb} | {pixels} | {same:.3} / {farther:.3} |");
        for (patch, sigma) in HARD {
            let (view, _) = score(&drives, &c, patch, sigma)?;
            print!(" {:.3} / {} |", view.within_fraction(), view.phantoms);
        }
        println!();
    }
    Ok(())
}

/// Intrinsics `[fx, fy, cx, cy]` of a drive at its ground truth's size.
fn intrinsics(seq: &Sequence) -> Result<[f64; 4]> {
    source_intrinsics(seq).with_context(|| format!("{}: no 3 x 3 camera matrix", seq.name))
}

/// The planner's view in corridor `c` of the true depth times noise of `sigma` smoothed over
/// `patch` px, against the true depth, and the noisy depth's AbsRel (seeded per call, so every
/// corridor sees the same noise).
fn score(drives: &[Sequence], c: &Corridor, patch: i64, sigma: f64) -> Result<(PlannerView, f64)> {
    tch::manual_seed(0);
    let mut view = PlannerView::default();
    let (mut err, mut n) = (0.0f64, 0usize);
    for seq in drives {
        let size = seq.source_size;
        let intr = intrinsics(seq)?;
        for f in &seq.frames {
            let Some(gt) = &f.depth_gt else { continue };
            let noise = unit_noise(patch, (i64::from(size.1), i64::from(size.0)));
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
            view.add_in(c, gt, &pred, size, intr);
        }
    }
    Ok((view, err / n.max(1) as f64))
}

/// On the true depth: how often corridor `c` finds the default corridor's obstacle within
/// 15 %, and how often farther than that (a clear corridor counts as its range).
fn against_default(drives: &[Sequence], c: &Corridor) -> Result<(f64, f64)> {
    let default = Corridor::default();
    let (mut same, mut farther, mut n) = (0usize, 0usize, 0usize);
    for seq in drives {
        let (w, h) = (seq.source_size.0 as usize, seq.source_size.1 as usize);
        let intr = intrinsics(seq)?;
        for f in &seq.frames {
            let Some(gt) = &f.depth_gt else { continue };
            let view = DepthView::new(gt, w, h, intr)?;
            let a = view
                .nearest_obstacle(&default)?
                .unwrap_or(default.max_range_m);
            let b = view.nearest_obstacle(c)?.unwrap_or(c.max_range_m);
            same += usize::from((b - a).abs() <= 0.15 * a);
            farther += usize::from(b > 1.15 * a);
            n += 1;
        }
    }
    Ok((
        same as f64 / n.max(1) as f64,
        farther as f64 / n.max(1) as f64,
    ))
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
