//! Pictures for people: colour maps for depth and flow, and contact sheets of bags.

use anyhow::Context;
use defnet_bag::{BagError, BagReader, MessageFilter};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::Image;
use defnet_msgs::topics;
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

/// Row-major index of pixel (x, y), in `usize` (no `u32` overflow).
fn at(x: u32, y: u32, width: u32) -> usize {
    y as usize * width as usize + x as usize
}

/// Depth (metres) as colours by inverse depth between `min` and `max` metres; non-finite
/// depth (sky, unknown) and pixels missing from a short buffer are black.
pub fn depth_image(depth: &[f32], width: u32, height: u32, min: f32, max: f32) -> RgbImage {
    let (lo, hi) = (1.0 / max, 1.0 / min);
    RgbImage::from_fn(width, height, |x, y| {
        let d = depth.get(at(x, y, width)).copied().unwrap_or(f32::NAN);
        if d.is_finite() && d > 0.0 {
            colour_map((1.0 / d.clamp(min, max) - lo) / (hi - lo))
        } else {
            Rgb([0, 0, 0])
        }
    })
}

/// Values in [0, 1] through the colour map (NaN and missing pixels black).
pub fn colour_map_image(values: &[f32], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let v = values.get(at(x, y, width)).copied().unwrap_or(f32::NAN);
        if v.is_finite() {
            colour_map(v)
        } else {
            Rgb([0, 0, 0])
        }
    })
}

/// Flow (du, dv pixels) in the usual colour wheel: hue is direction, saturation is magnitude
/// relative to `max_magnitude`. Pixels flagged in `mask` are grey; pixels missing from a
/// short buffer are black.
pub fn flow_image(
    flow: &[f32],
    mask: Option<&[u8]>,
    width: u32,
    height: u32,
    max_magnitude: f32,
) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let i = at(x, y, width);
        if mask.is_some_and(|m| m.get(i).is_some_and(|&v| v != 0)) {
            return Rgb([96, 96, 96]);
        }
        let (Some(&u), Some(&v)) = (flow.get(2 * i), flow.get(2 * i + 1)) else {
            return Rgb([0, 0, 0]);
        };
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

/// Largest contact sheet drawn, bytes of RGB (a malformed bag must not ask for more).
const MAX_SHEET_BYTES: u64 = 1 << 30;

/// Writes a PNG with one row per chosen frame (`frames` evenly spaced over the bag) and the
/// columns image | ground-truth depth | flow (occluded grey) for the bag's camera topics.
/// Every image is checked against the first one's size: a malformed bag is an error.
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
    let sheet_bytes = (w as u64 * 3)
        .checked_mul(h as u64)
        .and_then(|b| b.checked_mul(n as u64 * 3));
    anyhow::ensure!(
        w > 0 && h > 0 && sheet_bytes.is_some_and(|b| b <= MAX_SHEET_BYTES),
        "{}: images of {w}x{h} make a contact sheet over {MAX_SHEET_BYTES} bytes (or are empty)",
        bag.display()
    );
    let mut sheet = RgbImage::new(w * 3, h * n as u32);
    let size_of = |topic: &str, m: &Image| {
        anyhow::ensure!(
            (m.width, m.height) == (w, h),
            "{}: {topic} at {} ns is {}x{}, the images {w}x{h}",
            bag.display(),
            m.header.stamp.as_nanos(),
            m.width,
            m.height
        );
        Ok(())
    };
    let at = |topic: &str, m: &Image| {
        format!(
            "{}: {topic} at {} ns",
            bag.display(),
            m.header.stamp.as_nanos()
        )
    };
    for (row, &i) in picks.iter().enumerate() {
        let set = complete[i];
        let y0 = row as u32 * h;
        let img = &set[topics::IMAGE];
        size_of(topics::IMAGE, img)?;
        let rgb = img.to_rgb8().map_err(|e| BagError::NotABag {
            path: bag.into(),
            why: format!(
                "{} at {} ns: {e}",
                topics::IMAGE,
                img.header.stamp.as_nanos()
            ),
        })?;
        paste(
            &mut sheet,
            &RgbImage::from_raw(w, h, rgb).unwrap_or_else(|| RgbImage::new(w, h)),
            0,
            y0,
        );
        if let Some(d) = set.get(topics::DEPTH_GT) {
            size_of(topics::DEPTH_GT, d)?;
            let depth = d
                .to_f32(Encoding::F32C1)
                .with_context(|| at(topics::DEPTH_GT, d))?;
            paste(&mut sheet, &depth_image(&depth, w, h, 2.0, 80.0), w, y0);
        }
        if let Some(f) = set.get(topics::FLOW) {
            size_of(topics::FLOW, f)?;
            let flow = f
                .to_f32(Encoding::F32C2)
                .with_context(|| at(topics::FLOW, f))?;
            let mask = match set.get(topics::FLOW_OCCLUSION) {
                Some(m) => {
                    size_of(topics::FLOW_OCCLUSION, m)?;
                    m.layout_as(&[Encoding::Mono8])
                        .with_context(|| at(topics::FLOW_OCCLUSION, m))?;
                    // Dense rows (step may pad them): one grey byte per pixel.
                    let grey = m.to_rgb8().with_context(|| at(topics::FLOW_OCCLUSION, m))?;
                    Some(grey.into_iter().step_by(3).collect::<Vec<u8>>())
                }
                None => None,
            };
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

/// Plots a training log (`NAME.log.jsonl`, one [`crate::train::LogLine`] per line) with
/// [`loss_curve`]; lines that are not log lines are skipped.
pub fn plot_loss_log(log: &Path, out: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    let text =
        std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    let losses: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<crate::train::LogLine>(l).ok())
        .map(|l| l.loss)
        .collect();
    loss_curve(&losses, 50, out)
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
