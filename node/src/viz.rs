//! Pictures for people: colour maps for depth and flow, and contact sheets of bags.

use crate::bag::{BagError, BagReader, MessageFilter};
use crate::topics;
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::Image;
use image::{Rgb, RgbImage};
use std::collections::BTreeMap;
use std::path::Path;

/// Anchors of a perceptual colour map (dark blue, purple, orange, yellow), for near = bright.
const ANCHORS: [[f32; 3]; 5] = [
    [0.05, 0.03, 0.2],
    [0.35, 0.05, 0.5],
    [0.8, 0.2, 0.35],
    [0.98, 0.55, 0.1],
    [0.99, 0.95, 0.6],
];

fn colour_map(x: f32) -> Rgb<u8> {
    let x = x.clamp(0.0, 1.0) * (ANCHORS.len() - 1) as f32;
    let i = (x.floor() as usize).min(ANCHORS.len() - 2);
    let f = x - i as f32;
    let c: Vec<u8> = (0..3)
        .map(|k| ((ANCHORS[i][k] + (ANCHORS[i + 1][k] - ANCHORS[i][k]) * f) * 255.0) as u8)
        .collect();
    Rgb([c[0], c[1], c[2]])
}

/// Depth (metres) as colours by inverse depth between `min` and `max` metres; non-finite
/// depth (sky, unknown) is black.
pub fn depth_image(depth: &[f32], width: u32, height: u32, min: f32, max: f32) -> RgbImage {
    let (lo, hi) = (1.0 / max, 1.0 / min);
    RgbImage::from_fn(width, height, |x, y| {
        let d = depth[(y * width + x) as usize];
        if d.is_finite() && d > 0.0 {
            colour_map((1.0 / d.clamp(min, max) - lo) / (hi - lo))
        } else {
            Rgb([0, 0, 0])
        }
    })
}

/// Values in [0, 1] through the colour map (NaN black).
pub fn colour_map_image(values: &[f32], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let v = values[(y * width + x) as usize];
        if v.is_finite() {
            colour_map(v)
        } else {
            Rgb([0, 0, 0])
        }
    })
}

/// Flow (du, dv pixels) in the usual colour wheel: hue is direction, saturation is magnitude
/// relative to `max_magnitude`. Pixels flagged in `mask` are grey.
pub fn flow_image(
    flow: &[f32],
    mask: Option<&[u8]>,
    width: u32,
    height: u32,
    max_magnitude: f32,
) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let i = (y * width + x) as usize;
        if mask.is_some_and(|m| m[i] != 0) {
            return Rgb([96, 96, 96]);
        }
        let (u, v) = (flow[2 * i], flow[2 * i + 1]);
        let m = ((u * u + v * v).sqrt() / max_magnitude).min(1.0);
        let hue = (v.atan2(u) / std::f32::consts::TAU).rem_euclid(1.0) * 6.0;
        let c = |n: f32| {
            let k = (n + hue) % 6.0;
            1.0 - m * (k.min(4.0 - k).clamp(0.0, 1.0))
        };
        Rgb([
            (c(5.0) * 255.0) as u8,
            (c(3.0) * 255.0) as u8,
            (c(1.0) * 255.0) as u8,
        ])
    })
}

fn paste(sheet: &mut RgbImage, tile: &RgbImage, x0: u32, y0: u32) {
    for (x, y, p) in tile.enumerate_pixels() {
        sheet.put_pixel(x0 + x, y0 + y, *p);
    }
}

/// Writes a PNG with one row per chosen frame (`frames` evenly spaced over the bag) and the
/// columns image | ground-truth depth | flow (occluded grey) for the bag's camera topics.
pub fn contact_sheet(bag: &Path, out: &Path, frames: usize) -> anyhow::Result<()> {
    let reader = BagReader::open(bag)?;
    let wanted = [
        topics::IMAGE,
        topics::DEPTH_GT,
        topics::FLOW,
        topics::FLOW_OCCLUSION,
    ];
    let mut by_stamp: BTreeMap<i64, BTreeMap<&str, Image>> = BTreeMap::new();
    for msg in reader.messages(MessageFilter::all().topics(wanted)) {
        let msg = msg?;
        let image: Image = msg.decode()?;
        let topic = wanted
            .iter()
            .find(|t| **t == msg.channel.topic)
            .copied()
            .unwrap_or("");
        by_stamp
            .entry(image.header.stamp.as_nanos())
            .or_default()
            .insert(topic, image);
    }
    let complete: Vec<&BTreeMap<&str, Image>> = by_stamp
        .values()
        .filter(|m| m.contains_key(topics::IMAGE))
        .collect();
    anyhow::ensure!(
        !complete.is_empty(),
        "{} has no {} messages",
        bag.display(),
        topics::IMAGE
    );
    let n = frames.clamp(1, complete.len());
    let picks: Vec<usize> = (0..n)
        .map(|i| i * (complete.len() - 1) / (n - 1).max(1))
        .collect();
    let first = &complete[0][topics::IMAGE];
    let (w, h) = (first.width, first.height);
    let mut sheet = RgbImage::new(w * 3, h * n as u32);
    for (row, &i) in picks.iter().enumerate() {
        let set = complete[i];
        let y0 = row as u32 * h;
        let img = &set[topics::IMAGE];
        anyhow::ensure!(
            (img.width, img.height) == (w, h),
            "image size changes within the bag"
        );
        let rgb = img.to_rgb8().map_err(|e| BagError::NotABag {
            path: bag.into(),
            why: e.to_string(),
        })?;
        paste(
            &mut sheet,
            &RgbImage::from_raw(w, h, rgb).unwrap_or_else(|| RgbImage::new(w, h)),
            0,
            y0,
        );
        if let Some(d) = set.get(topics::DEPTH_GT) {
            let depth = d.to_f32(Encoding::F32C1)?;
            paste(&mut sheet, &depth_image(&depth, w, h, 2.0, 80.0), w, y0);
        }
        if let Some(f) = set.get(topics::FLOW) {
            let flow = f.to_f32(Encoding::F32C2)?;
            let mask = set.get(topics::FLOW_OCCLUSION).map(|m| m.data.clone());
            // Saturate at the 95th percentile so that a few fast pixels do not wash out the rest.
            let mut mags: Vec<f32> = flow
                .chunks(2)
                .map(|v| v[0].hypot(v[1]))
                .filter(|m| m.is_finite())
                .collect();
            mags.sort_by(f32::total_cmp);
            let p95 = mags
                .get(mags.len() * 95 / 100)
                .copied()
                .unwrap_or(1.0)
                .max(0.5);
            paste(
                &mut sheet,
                &flow_image(&flow, mask.as_deref(), w, h, p95),
                2 * w,
                y0,
            );
        }
    }
    sheet.save(out)?;
    Ok(())
}

/// A loss curve (moving average over `window` steps) as a PNG: x is the step, y spans the
/// curve's range with horizontal grid lines at quarters. No text: the numbers are in the log.
pub fn loss_curve(losses: &[f64], window: usize, out: &Path) -> anyhow::Result<()> {
    let (w, h) = (800u32, 300u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let smooth: Vec<f64> = (0..losses.len())
        .map(|i| {
            let a = i.saturating_sub(window.max(1) - 1);
            losses[a..=i].iter().sum::<f64>() / (i - a + 1) as f64
        })
        .filter(|v| v.is_finite())
        .collect();
    if smooth.len() >= 2 {
        let lo = smooth.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = smooth
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .max(lo + 1e-12);
        for q in 0..=4 {
            let y = ((h - 21) as f64 * q as f64 / 4.0) as u32 + 10;
            for x in 0..w {
                img.put_pixel(x, y, Rgb([225, 225, 225]));
            }
        }
        let mut prev: Option<(i64, i64)> = None;
        for (i, v) in smooth.iter().enumerate() {
            let x = (i as f64 / (smooth.len() - 1) as f64 * (w - 1) as f64) as i64;
            let y = 10 + ((hi - v) / (hi - lo) * (h - 21) as f64) as i64;
            if let Some((px, py)) = prev {
                let steps = (x - px).abs().max((y - py).abs()).max(1);
                for s in 0..=steps {
                    let (xx, yy) = (px + (x - px) * s / steps, py + (y - py) * s / steps);
                    img.put_pixel(
                        xx.clamp(0, w as i64 - 1) as u32,
                        yy.clamp(0, h as i64 - 1) as u32,
                        Rgb([200, 40, 40]),
                    );
                }
            }
            prev = Some((x, y));
        }
    }
    img.save(out)?;
    Ok(())
}
