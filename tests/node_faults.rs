//! Bad input and faults, through the node's pipeline (the same code the live node runs):
//! each case is dropped or repaired with a diagnostics counter, and good frames after it
//! still produce forecasts.

mod common;

use common::repo;
use defnet_bag::{BagReader, BagWriter, MessageFilter};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::topics;
use defnet_node::pipeline::diagnostics::Reason;
use defnet_node::pipeline::params::NodeParams;
use defnet_node::pipeline::queue::{process_batch, FrameQueue};
use defnet_node::pipeline::{Input, Pipeline};
use defnet_node::replay::{replay, ReplayOptions};
use std::collections::BTreeMap;
use std::time::Instant;

struct Drive {
    info: CameraInfo,
    /// (image, flow) per frame, in order.
    frames: Vec<(Image, Image)>,
}

fn drive() -> Drive {
    let (info, frames) = defnet_node::replay::load_frames(&repo().join("bags/sample")).unwrap();
    Drive { info, frames }
}

fn pipeline() -> Pipeline {
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    p.weights = repo().join("models");
    Pipeline::new(&p).unwrap()
}

/// Feeds camera_info (once) and the frames; returns forecasts per frame index.
fn feed(p: &mut Pipeline, info: Option<&CameraInfo>, frames: &[(Image, Image)]) -> Vec<usize> {
    if let Some(i) = info {
        p.handle(Input::CameraInfo(Box::new(i.clone())), Instant::now());
    }
    frames
        .iter()
        .map(|(i, f)| {
            p.handle(Input::Image(i.clone()), Instant::now());
            p.handle(Input::Flow(f.clone()), Instant::now()).len()
        })
        .collect()
}

fn total(v: &[usize]) -> usize {
    v.iter().sum()
}

/// A clean run of `n` frames forecasts both horizons from the 10th frame on.
fn clean_forecasts(n: usize) -> usize {
    2 * n.saturating_sub(9)
}

fn restamp(f: &(Image, Image), ns: i64) -> (Image, Image) {
    let (mut i, mut fl) = f.clone();
    i.header.stamp = Time::from_nanos(ns);
    fl.header.stamp = Time::from_nanos(ns);
    (i, fl)
}

#[test]
fn wrong_encodings_are_dropped_and_counted() {
    let d = drive();
    let mut p = pipeline();
    let mut frames = d.frames[..20].to_vec();
    frames[12].0.encoding = "rgb16".into(); // known encoding, not one we take
    frames[13].1.encoding = "32FC1".into(); // flow as a depth image
    frames[14].0.encoding = "yuv_weird".into(); // unknown
    let out = feed(&mut p, Some(&d.info), &frames);
    assert_eq!(p.diag.get(Reason::WrongEncoding), 3);
    // Frames 12-14 are lost; the gap of 4 frame periods is shorter than the window, so the
    // window continues and frames 15.. forecast.
    assert_eq!(out[12..15], [0, 0, 0]);
    assert!(out[15..].iter().all(|&n| n == 2), "{out:?}");
}

#[test]
fn wrong_sizes_and_steps_are_dropped_and_counted() {
    let d = drive();
    let mut p = pipeline();
    let mut frames = d.frames[..20].to_vec();
    frames[11].0.data.truncate(100); // data shorter than step * height
    frames[12].0.step = 10; // step smaller than a row
    frames[13].1.height += 1; // claims a row it does not carry
    let out = feed(&mut p, Some(&d.info), &frames);
    assert_eq!(p.diag.get(Reason::BadSize), 3, "{:?}", p.diag.counts);
    assert!(out[14..].iter().all(|&n| n == 2), "{out:?}");
}

/// Every second pixel of every second row of a 32FC2 field, its vectors halved (`sx`, `sy`: 2
/// for half size in that direction, 1 to keep it).
fn subsample(f: &Image, sx: usize, sy: usize) -> Image {
    let v = f.to_f32(Encoding::F32C2).unwrap();
    let (w, h) = (f.width as usize, f.height as usize);
    let out: Vec<f32> = (0..h / sy)
        .flat_map(|y| (0..w / sx).map(move |x| (y * sy * w + x * sx) * 2))
        .flat_map(|i| [v[i] / sx as f32, v[i + 1] / sy as f32])
        .collect();
    Image::from_f32(
        f.header.clone(),
        (w / sx) as u32,
        (h / sy) as u32,
        Encoding::F32C2,
        &out,
    )
    .unwrap()
}

#[test]
fn flow_at_half_size_is_resampled_and_another_aspect_ratio_is_dropped() {
    let d = drive();
    let mut p = pipeline();
    let mut frames = d.frames[..20].to_vec();
    // Frames 8 to 12: half-size flow in pixels of the half-size grid, as flow nodes
    // often publish it; frame 14: half width only (a crop, not a scaled view).
    for f in &mut frames[8..=12] {
        f.1 = subsample(&f.1, 2, 2);
    }
    frames[14].1 = subsample(&frames[14].1, 2, 1);
    let out = feed(&mut p, Some(&d.info), &frames);
    assert_eq!(
        p.diag.get(Reason::ResolutionMismatch),
        1,
        "{:?}",
        p.diag.counts
    );
    // The window fills at frame 9 as in a clean run, half-size flow in it or not.
    assert_eq!(out[..9], [0; 9], "{out:?}");
    assert!(out[9..=12].iter().all(|&n| n == 2), "{out:?}");
    assert_eq!(out[14], 0);
    assert!(out[15..].iter().all(|&n| n == 2), "{out:?}");

    // The resampled half-size field is the full one at model size, to within the
    // subsampling (vectors rescaled to model pixels, not left in half-size pixels).
    use defnet_model::preprocess::flow_tensor;
    let full = &d.frames[10].1;
    let (a, _) = flow_tensor(full, 64, 128).unwrap();
    let (b, _) = flow_tensor(&subsample(full, 2, 2), 64, 128).unwrap();
    let scale = a.abs().mean(tch::Kind::Float).double_value(&[]);
    let diff = (a - b).abs().mean(tch::Kind::Float).double_value(&[]);
    assert!(scale > 0.1, "the drive moves: mean |flow| {scale}");
    assert!(
        diff < 0.25 * scale,
        "mean difference {diff} against mean |flow| {scale}"
    );
}

#[test]
fn nan_and_inf_flow_is_repaired_and_counted() {
    let d = drive();
    let mut p = pipeline();
    let mut frames = d.frames[..16].to_vec();
    let f = &frames[10].1;
    let mut v = f.to_f32(Encoding::F32C2).unwrap();
    for (i, x) in v.iter_mut().enumerate().take(3000) {
        *x = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][i % 3];
    }
    frames[10].1 =
        Image::from_f32(f.header.clone(), f.width, f.height, Encoding::F32C2, &v).unwrap();
    p.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
    let mut finite = true;
    let mut n = 0;
    for (i, fl) in &frames {
        p.handle(Input::Image(i.clone()), Instant::now());
        for o in p.handle(Input::Flow(fl.clone()), Instant::now()) {
            // +inf is valid (REP 118: beyond range, the sky); NaN or a forecast gone all
            // +inf would be the poisoned flow showing through.
            let d = o.depth_values();
            finite &= d.iter().all(|x| !x.is_nan() && *x > 0.0)
                && d.iter().filter(|x| x.is_finite()).count() > d.len() / 2;
            n += 1;
        }
    }
    assert_eq!(p.diag.get(Reason::FlowNonFinite), 1);
    assert_eq!(n, clean_forecasts(16), "the repaired frame is used");
    assert!(finite, "non-finite flow must not reach the forecast");
}

#[test]
fn frames_before_camera_info_are_held_briefly_then_dropped() {
    use defnet_node::pipeline::frontend::FRAMES_AWAITING_INFO as HELD;
    let d = drive();
    let mut p = pipeline();
    let out = feed(&mut p, None, &d.frames[..5]);
    assert_eq!(total(&out), 0);
    assert_eq!(p.diag.get(Reason::CameraInfoMissing), (5 - HELD) as u64);
    // A calibration of another size is refused, for the held frames and for new ones.
    let mut wrong = d.info.clone();
    wrong.width *= 2;
    let out = p.handle(Input::CameraInfo(Box::new(wrong)), Instant::now());
    assert!(out.is_empty());
    assert_eq!(p.diag.get(Reason::CameraInfoMismatch), HELD as u64);
    feed(&mut p, None, &d.frames[5..6]);
    assert_eq!(p.diag.get(Reason::CameraInfoMismatch), HELD as u64 + 1);
    let out = feed(&mut p, Some(&d.info), &d.frames[6..20]);
    assert_eq!(total(&out), clean_forecasts(14));
    assert_eq!(p.diag.get(Reason::CameraInfoMissing), (5 - HELD) as u64);
}

#[test]
fn a_camera_info_just_behind_the_first_frames_loses_nothing() {
    use defnet_node::pipeline::frontend::FRAMES_AWAITING_INFO as HELD;
    let d = drive();
    let mut p = pipeline();
    let mut n = total(&feed(&mut p, None, &d.frames[..HELD]));
    n += p
        .handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now())
        .len();
    n += total(&feed(&mut p, None, &d.frames[HELD..20]));
    assert_eq!(p.diag.get(Reason::CameraInfoMissing), 0);
    assert_eq!(n, clean_forecasts(20), "the held frames are in the window");
}

#[test]
fn duplicate_late_and_backwards_stamps() {
    let d = drive();
    let mut p = pipeline();
    let f = &d.frames;
    let mut seq: Vec<(Image, Image)> = f[..15].to_vec();
    seq.push(f[14].clone()); // duplicate
    seq.push(f[16].clone());
    seq.push(f[15].clone()); // late by one frame
    seq.extend(f[17..25].iter().cloned());
    // The bag loops: back to its start.
    seq.extend(f[..12].iter().cloned());
    let out = feed(&mut p, Some(&d.info), &seq);
    assert_eq!(p.diag.get(Reason::DuplicateStamp), 1, "{:?}", p.diag.counts);
    assert_eq!(p.diag.get(Reason::OutOfOrder), 1);
    assert_eq!(p.diag.get(Reason::TimeJumpBack), 1);
    assert_eq!(out[15], 0);
    assert_eq!(out[17], 0);
    // After the loop the window restarts: frames 0..8 of the second pass give nothing,
    // then forecasts resume.
    let second = &out[out.len() - 12..];
    assert_eq!(second[..9], [0; 9]);
    assert_eq!(second[9..], [2, 2, 2]);
}

#[test]
fn gaps_longer_than_the_window_restart_it() {
    let d = drive();
    let mut p = pipeline();
    let mut seq: Vec<(Image, Image)> = d.frames[..12].to_vec();
    // 1.5 s of nothing (the window spans 0.9 s at 10 Hz).
    seq.extend(d.frames[27..40].iter().cloned());
    let out = feed(&mut p, Some(&d.info), &seq);
    assert_eq!(p.diag.get(Reason::GapReset), 1);
    let after = &out[12..];
    assert_eq!(after[..9], [0; 9], "{out:?}");
    assert!(after[9..].iter().all(|&n| n == 2));
    // A short gap (one lost frame) keeps the window.
    let mut p = pipeline();
    let mut seq: Vec<(Image, Image)> = d.frames[..12].to_vec();
    seq.extend(d.frames[13..16].iter().cloned());
    let out = feed(&mut p, Some(&d.info), &seq);
    assert_eq!(p.diag.get(Reason::GapReset), 0);
    assert_eq!(out[12..], [2, 2, 2]);
}

#[test]
fn unpaired_images_and_flows_are_counted() {
    let d = drive();
    let mut p = pipeline();
    p.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
    let mut n = 0;
    for (i, (img, fl)) in d.frames[..20].iter().enumerate() {
        // Frame 11 loses its flow, frame 12 its image; a flow 3 ms late still pairs.
        if i != 12 {
            n += p.handle(Input::Image(img.clone()), Instant::now()).len();
        }
        if i != 11 {
            let mut fl = fl.clone();
            if i == 14 {
                fl.header.stamp = Time::from_nanos(fl.header.stamp.as_nanos() + 3_000_000);
            }
            n += p.handle(Input::Flow(fl), Instant::now()).len();
        }
    }
    assert_eq!(p.diag.get(Reason::Unpaired), 2, "{:?}", p.diag.counts);
    assert_eq!(n, 2 * 9, "frames 9, 10 and 13..19 forecast");
}

#[test]
fn malformed_cdr_in_a_bag_is_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.mcap");
    let r = BagReader::open(repo().join("bags/sample")).unwrap();
    let mut w = BagWriter::create(&bad).unwrap();
    let mut ids = BTreeMap::new();
    let mut images = 0;
    for m in r.messages(MessageFilter::all()) {
        let m = m.unwrap();
        let id = *ids
            .entry(m.channel.topic.clone())
            .or_insert_with(|| w.add_topic_like(&m.channel).unwrap());
        let mut data = m.data.clone();
        if m.channel.topic == topics::IMAGE {
            images += 1;
            match images {
                30 => data.truncate(40),                        // cut inside the header
                31 => data[12..16].copy_from_slice(&[0xff; 4]), // absurd frame_id length
                32 => data = vec![0, 1, 0, 0],                  // nothing after the encapsulation
                _ => {}
            }
        }
        w.write_cdr(id, m.log_time, m.publish_time, &data).unwrap();
    }
    w.finish().unwrap();
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    p.weights = repo().join("models");
    let s = replay(
        &bad,
        &p,
        &ReplayOptions {
            out: dir.path().join("out.mcap"),
            rate: None,
            outputs_only: true,
        },
    )
    .unwrap();
    assert_eq!(
        s.counters.get("malformed_cdr"),
        Some(&3),
        "{:?}",
        s.counters
    );
    // The three flows whose images were lost never pair.
    assert_eq!(s.counters.get("unpaired"), Some(&3), "{:?}", s.counters);
    assert_eq!(s.frames, 67);
    // Frames 29-31 lost, a 0.4 s gap inside the window: forecasts go on.
    assert_eq!(s.forecasts[&5], 61 - 3);
}

#[test]
fn falling_behind_skips_to_the_newest_window_with_bounded_memory() {
    let d = drive();
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    p.weights = repo().join("models");
    let mut pl = Pipeline::new(&p).unwrap();
    pl.front.camera_info_in(d.info.clone(), &mut pl.diag);
    let mut queue = FrameQueue::new(8);
    let mut forecasts = Vec::new();
    let batch = |pl: &mut Pipeline, q: &mut FrameQueue| {
        let frames = q.take();
        let diag = &mut pl.diag;
        let done = process_batch(&mut pl.back, frames, &mut |r, s| diag.count(r, s));
        done.outputs
            .iter()
            .map(|o| o.source_stamp_ns)
            .collect::<Vec<_>>()
    };
    // The model keeps up for 12 frames (one batch per frame)...
    for (i, f) in d.frames[..12].iter().enumerate() {
        pl.front.image_in(f.0.clone(), Instant::now(), &mut pl.diag);
        let fr = pl
            .front
            .flow_in(f.1.clone(), Instant::now(), &mut pl.diag)
            .unwrap();
        queue.push(fr, &mut pl.diag);
        forecasts.extend(batch(&mut pl, &mut queue));
        assert!(queue.is_empty(), "frame {i}");
    }
    // ...then stalls while 6 frames arrive: it encodes all 6, forecasts only the newest.
    for f in &d.frames[12..18] {
        pl.front.image_in(f.0.clone(), Instant::now(), &mut pl.diag);
        let fr = pl
            .front
            .flow_in(f.1.clone(), Instant::now(), &mut pl.diag)
            .unwrap();
        queue.push(fr, &mut pl.diag);
    }
    let newest = batch(&mut pl, &mut queue);
    assert_eq!(pl.diag.get(Reason::SkippedBehind), 5);
    assert_eq!(newest, vec![d.frames[17].0.header.stamp.as_nanos(); 2]);
    // The window stayed exact: the next frame's forecast equals an uninterrupted run's.
    pl.front
        .image_in(d.frames[18].0.clone(), Instant::now(), &mut pl.diag);
    let fr = pl
        .front
        .flow_in(d.frames[18].1.clone(), Instant::now(), &mut pl.diag)
        .unwrap();
    let done = pl.back.process(&fr, true);
    let mut reference = pipeline();
    let out: Vec<_> = {
        reference.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
        let mut last = Vec::new();
        for (i, f) in d.frames[..19].iter().cloned().enumerate() {
            reference.handle(Input::Image(f.0), Instant::now());
            let o = reference.handle(Input::Flow(f.1), Instant::now());
            if i == 18 {
                last = o;
            }
        }
        last
    };
    assert_eq!(done.outputs.len(), 2);
    for (a, b) in done.outputs.iter().zip(&out) {
        let diff = a
            .depth_values()
            .iter()
            .zip(b.depth_values())
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-4, "k{}: {diff}", a.k);
    }
    // A flood beyond the queue's bound: the oldest are dropped (memory stays bounded), the
    // window restarts at the first frame kept.
    for (j, f) in d.frames[19..40].iter().enumerate() {
        let f = restamp(f, f.0.header.stamp.as_nanos());
        pl.front.image_in(f.0, Instant::now(), &mut pl.diag);
        let fr = pl.front.flow_in(f.1, Instant::now(), &mut pl.diag).unwrap();
        queue.push(fr, &mut pl.diag);
        assert!(queue.len() <= 8, "{j}");
    }
    assert_eq!(pl.diag.get(Reason::QueueOverflow), 21 - 8);
    let frames = queue.take();
    assert!(frames[0].reset);
    assert_eq!(frames.len(), 8);
}

#[test]
fn camera_info_with_non_finite_or_zero_intrinsics_is_rejected_and_counted() {
    let d = drive();
    let mut p = pipeline();
    // The first calibrations are broken (NaN cx, Inf K[8], fx 0): refused, so frames wait.
    let mut bad = Vec::new();
    for (i, v) in [(2, f64::NAN), (8, f64::INFINITY), (0, 0.0), (4, -1.0)] {
        let mut info = d.info.clone();
        info.k[i] = v;
        bad.push(info);
    }
    for info in &bad {
        let out = p.handle(Input::CameraInfo(Box::new(info.clone())), Instant::now());
        assert!(out.is_empty());
    }
    assert_eq!(
        p.diag.get(Reason::CameraInfoInvalid),
        4,
        "{:?}",
        p.diag.counts
    );
    assert!(p.front.camera_info().is_none());
    let out = feed(&mut p, None, &d.frames[..3]);
    assert_eq!(total(&out), 0);
    assert!(p.diag.get(Reason::CameraInfoMissing) > 0);
    // A good one is taken; a NaN one later does not replace it and frames go on.
    let out = feed(&mut p, Some(&d.info), &d.frames[3..12]);
    assert!(total(&out) > 0);
    p.handle(Input::CameraInfo(Box::new(bad[0].clone())), Instant::now());
    assert_eq!(p.diag.get(Reason::CameraInfoInvalid), 5);
    let out = feed(&mut p, None, &d.frames[12..16]);
    assert!(out.iter().all(|&n| n == 2), "{out:?}");
    assert!(p.front.camera_info().unwrap().k[2].is_finite());
}

#[test]
fn replay_at_a_rate_survives_a_bag_whose_log_times_go_backwards() {
    use defnet_bag::BagWriterOptions;
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("backwards.mcap");
    let r = BagReader::open(repo().join("bags/sample")).unwrap();
    // One message per chunk, so the reader cannot reorder them: the first 40 messages in
    // order, then 10 logged 5 s before the first.
    let mut w = BagWriter::create_with(
        &bag,
        BagWriterOptions {
            chunk_size: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let mut ids = BTreeMap::new();
    let mut t0 = None;
    for (i, m) in r.messages(MessageFilter::all()).take(50).enumerate() {
        let m = m.unwrap();
        let id = *ids
            .entry(m.channel.topic.clone())
            .or_insert_with(|| w.add_topic_like(&m.channel).unwrap());
        let t0 = *t0.get_or_insert(m.log_time);
        let log = if i < 40 {
            m.log_time
        } else {
            t0 - 5_000_000_000
        };
        w.write_cdr(id, log, m.publish_time, &m.data).unwrap();
    }
    w.finish().unwrap();
    let logs: Vec<u64> = BagReader::open(&bag)
        .unwrap()
        .messages(MessageFilter::all())
        .map(|m| m.unwrap().log_time)
        .collect();
    assert!(
        logs[1..].iter().any(|&t| t < logs[0]),
        "the bag must go back"
    );
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    p.weights = repo().join("models");
    // Before: `log - t0` overflowed (a panic here, in a debug build; a sleep of centuries
    // in release).
    let s = replay(
        &bag,
        &p,
        &ReplayOptions {
            out: dir.path().join("out.mcap"),
            rate: Some(100.0),
            outputs_only: true,
        },
    )
    .unwrap();
    assert_eq!(s.messages_in, 50);
    assert!(s.wall_s < 30.0, "{}", s.wall_s);
}

/// Feeds `frames` through a front end and a supervised backend that panics at frame
/// `panic_at`; returns forecasts per frame, or the error that stopped it.
fn supervised(
    policy: defnet_node::pipeline::params::ModelFailurePolicy,
    panic_at: u64,
    frames: usize,
) -> (
    Vec<usize>,
    Option<String>,
    std::sync::Mutex<defnet_node::pipeline::diagnostics::Diagnostics>,
) {
    use defnet_node::pipeline::diagnostics::Diagnostics;
    use defnet_node::pipeline::supervisor::Supervisor;
    use defnet_node::pipeline::{frontend_for, load_backend};
    let d = drive();
    let mut params = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    params.weights = repo().join("models");
    let mut backend = load_backend(&params).unwrap();
    backend.inject_panic_at_frame(Some(panic_at));
    let mut front = frontend_for(&params, &backend).unwrap();
    let diag = std::sync::Mutex::new(Diagnostics::new());
    let mut sup = Supervisor::new(backend, policy, Box::new(move || load_backend(&params)));
    front.camera_info_in(d.info.clone(), &mut diag.lock().unwrap());
    let mut out = Vec::new();
    for (i, f) in &d.frames[..frames] {
        let frame = {
            let mut g = diag.lock().unwrap();
            front.image_in(i.clone(), Instant::now(), &mut g);
            front.flow_in(f.clone(), Instant::now(), &mut g)
        };
        let Some(frame) = frame else {
            out.push(0);
            continue;
        };
        match sup.run(vec![frame], &diag) {
            Ok(done) => out.push(done.outputs.len()),
            Err(e) => return (out, Some(e.to_string()), diag),
        }
    }
    (out, None, diag)
}

#[test]
fn a_model_panic_is_reported_at_once_and_the_backend_restarts() {
    use defnet_msgs::diagnostic_msgs::DiagnosticStatus;
    use defnet_node::pipeline::params::ModelFailurePolicy;
    let (out, err, diag) = supervised(ModelFailurePolicy::Restart, 12, 30);
    assert_eq!(err, None);
    let mut diag = diag.into_inner().unwrap();
    assert_eq!(diag.get(Reason::ModelFailure), 1);
    let report = diag.report(Time::default(), 1.0, "test");
    let status = &report.status[0];
    assert_eq!(status.level, DiagnosticStatus::ERROR, "{status:?}");
    assert!(
        status
            .message
            .contains("injected model failure at frame 12")
            && status.message.contains("reloaded"),
        "{}",
        status.message
    );
    let value = |k: &str| {
        status
            .values
            .iter()
            .find(|v| v.key == k)
            .map(|v| v.value.clone())
    };
    assert_eq!(value("model_failure").as_deref(), Some("1"));
    // The next period is no longer an error.
    let next = diag.report(Time::default(), 1.0, "test");
    assert_ne!(next.status[0].level, DiagnosticStatus::ERROR);
    // Frames 10 and 11 forecast, 12 is lost, the reloaded model refills its window (13-21)
    // and forecasts again from frame 22 on.
    assert_eq!(out[9..12], [2, 2, 0], "{out:?}");
    assert!(out[12..21].iter().all(|&n| n == 0), "{out:?}");
    assert!(out[21..].iter().all(|&n| n == 2), "{out:?}");
}

#[test]
fn a_model_panic_under_on_model_failure_exit_stops_with_an_error() {
    use defnet_msgs::diagnostic_msgs::DiagnosticStatus;
    use defnet_node::pipeline::params::ModelFailurePolicy;
    let (out, err, diag) = supervised(ModelFailurePolicy::Exit, 11, 30);
    assert_eq!(out.len(), 10, "stops at frame 11");
    let err = err.expect("an error");
    assert!(err.contains("injected model failure at frame 11"), "{err}");
    let mut diag = diag.into_inner().unwrap();
    let report = diag.report(Time::default(), 1.0, "test");
    assert_eq!(report.status[0].level, DiagnosticStatus::ERROR);
    assert!(report.status[0].message.contains("on_model_failure: exit"));
}

#[test]
fn images_over_the_size_limits_are_dropped_and_counted() {
    let d = drive();
    let (w, h) = (d.info.width, d.info.height);
    let mut params = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).unwrap();
    params.weights = repo().join("models");
    // Exactly the drive's size passes.
    params.limits.max_image_width = w;
    params.limits.max_image_height = h;
    let mut p = Pipeline::new(&params).unwrap();
    let out = feed(&mut p, Some(&d.info), &d.frames[..12]);
    assert_eq!(total(&out), clean_forecasts(12));
    assert_eq!(p.diag.get(Reason::TooLarge), 0);
    // A row more than allowed: the camera_info, images and flows are refused.
    params.limits.max_image_height = h - 1;
    let mut p = Pipeline::new(&params).unwrap();
    let out = feed(&mut p, Some(&d.info), &d.frames[..5]);
    assert_eq!(total(&out), 0);
    assert_eq!(
        p.diag.get(Reason::TooLarge),
        1 + 2 * 5,
        "{:?}",
        p.diag.counts
    );
    // The byte budget alone: the flows (8 bytes a pixel) are over it, the images not.
    params.limits.max_image_height = h;
    params.limits.max_image_bytes = (w * h * 3) as u64;
    let mut p = Pipeline::new(&params).unwrap();
    let out = feed(&mut p, Some(&d.info), &d.frames[..5]);
    assert_eq!(total(&out), 0);
    assert_eq!(p.diag.get(Reason::TooLarge), 5, "{:?}", p.diag.counts);
    // Invalid limits are refused at start.
    let bad = "/**:\n  ros__parameters:\n    limits.max_image_bytes: 0\n";
    assert!(NodeParams::from_yaml(bad).is_err());
    // The chunk cap reaches replay's reader: the bundled bag's 4 MiB chunks are refused.
    params.limits.max_chunk_bytes = 1 << 20;
    let dir = tempfile::tempdir().unwrap();
    let s = replay(
        &repo().join("bags/sample"),
        &params,
        &ReplayOptions {
            out: dir.path().join("out.mcap"),
            rate: None,
            outputs_only: true,
        },
    )
    .unwrap();
    assert_eq!((s.messages_in, s.frames), (0, 0));
}

// ---------------------------------------------------------------------------------------------
// Built-in flow (`flow.source: builtin`): images alone, the node computes the flow.

fn builtin_pipeline(publish: bool) -> Pipeline {
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci-camera-only.yaml")).unwrap();
    p.weights = repo().join("models");
    p.flow.publish = publish;
    Pipeline::new(&p).unwrap()
}

/// Feeds camera_info (once) and the images; returns forecasts per image.
fn feed_images(p: &mut Pipeline, info: Option<&CameraInfo>, images: &[Image]) -> Vec<usize> {
    if let Some(i) = info {
        p.handle(Input::CameraInfo(Box::new(i.clone())), Instant::now());
    }
    images
        .iter()
        .map(|i| p.handle(Input::Image(i.clone()), Instant::now()).len())
        .collect()
}

/// An rgb8 image in `enc` (bgr8: channels swapped; mono8: BT.601 luma).
fn in_encoding(img: &Image, enc: Encoding) -> Image {
    let rgb = img.to_rgb8().unwrap();
    let data = match enc {
        Encoding::Rgb8 => rgb,
        Encoding::Bgr8 => rgb
            .chunks_exact(3)
            .flat_map(|p| [p[2], p[1], p[0]])
            .collect(),
        Encoding::Mono8 => defnet_flow::Grey::from_rgb8(img.width, img.height, &rgb).data,
        _ => unreachable!(),
    };
    Image::from_bytes(img.header.clone(), img.width, img.height, enc, data).unwrap()
}

#[test]
fn builtin_flow_forecasts_from_rgb8_bgr8_and_mono8_images_alone() {
    let d = drive();
    let images: Vec<Image> = d.frames[..20].iter().map(|f| f.0.clone()).collect();
    let mut depth_of = BTreeMap::new();
    for enc in [Encoding::Rgb8, Encoding::Bgr8, Encoding::Mono8] {
        let mut p = builtin_pipeline(false);
        p.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
        let mut out = Vec::new();
        let mut last = None;
        for i in &images {
            let f = p.handle(Input::Image(in_encoding(i, enc)), Instant::now());
            out.push(f.len());
            if let Some(f) = f.last() {
                last = Some(f.image_msg().data);
            }
        }
        // The first image has no predecessor: counted, no flow; from the second the window
        // fills as with a flow topic (10 frames), so forecasts start at image 10.
        assert_eq!(p.diag.get(Reason::FlowRestart), 1, "{enc:?}");
        assert_eq!(out[..10], [0; 10], "{enc:?}: {out:?}");
        assert!(out[10..].iter().all(|&n| n == 2), "{enc:?}: {out:?}");
        depth_of.insert(enc.as_str(), last.unwrap());
    }
    // bgr8 is the same picture as rgb8: the same forecast, bit for bit.
    assert_eq!(depth_of["rgb8"], depth_of["bgr8"]);
    // Flow messages are ignored with the built-in flow: the same forecasts as images alone.
    let mut p = builtin_pipeline(false);
    p.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
    let with_flow: Vec<usize> = d.frames[..20]
        .iter()
        .map(|(i, f)| {
            let n = p.handle(Input::Image(i.clone()), Instant::now()).len();
            n + p.handle(Input::Flow(f.clone()), Instant::now()).len() * 100
        })
        .collect();
    assert_eq!(with_flow[..10], [0; 10], "{with_flow:?}");
    assert!(with_flow[10..].iter().all(|&n| n == 2), "{with_flow:?}");
    assert_eq!(p.diag.get(Reason::Unpaired), 0);
}

#[test]
fn builtin_flow_follows_the_project_convention() {
    // The published flow of image t, on image t-1's grid and pointing forward, is close to
    // the renderer's exact flow (a reversed or shifted convention would be far worse than
    // zero flow).
    let d = drive();
    let mut p = builtin_pipeline(true);
    p.handle(Input::CameraInfo(Box::new(d.info.clone())), Instant::now());
    let (mut est, mut zero, mut n) = (0.0, 0.0, 0);
    for (i, (image, exact)) in d.frames[..30].iter().enumerate() {
        p.handle(Input::Image(image.clone()), Instant::now());
        let flow = p.take_estimated_flow();
        if i == 0 {
            assert!(flow.is_none(), "the first image has no flow");
            continue;
        }
        let flow = flow.expect("flow.publish keeps every computed flow");
        assert_eq!(flow.header, image.header);
        assert_eq!(
            (flow.width, flow.height, flow.encoding.as_str()),
            (image.width, image.height, "32FC2")
        );
        let truth = exact.to_f32(Encoding::F32C2).unwrap();
        let e = flow.to_f32(Encoding::F32C2).unwrap();
        est += defnet_flow::end_point_error(&e, &truth, None).unwrap();
        zero += defnet_flow::end_point_error(&vec![0.0; truth.len()], &truth, None).unwrap();
        n += 1;
    }
    let (est, zero) = (est / n as f64, zero / n as f64);
    assert!(
        est < 0.75 * zero,
        "EPE {est:.3} px against {zero:.3} px for zero flow"
    );
}

#[test]
fn builtin_flow_restarts_on_a_resolution_change_and_a_gap() {
    let d = drive();
    // Frames 12 on at half size (2x2 averages), with a camera_info of that size.
    let half = |img: &Image| {
        let (w, h) = (img.width as usize, img.height as usize);
        let rgb = img.to_rgb8().unwrap();
        let data: Vec<u8> = (0..h / 2)
            .flat_map(|y| (0..w / 2).map(move |x| (y, x)))
            .flat_map(|(y, x)| {
                let rgb = &rgb;
                (0..3).map(move |c| {
                    let at = |yy: usize, xx: usize| rgb[(yy * w + xx) * 3 + c] as u32;
                    ((at(2 * y, 2 * x)
                        + at(2 * y, 2 * x + 1)
                        + at(2 * y + 1, 2 * x)
                        + at(2 * y + 1, 2 * x + 1)
                        + 2)
                        / 4) as u8
                })
            })
            .collect();
        Image::from_bytes(
            img.header.clone(),
            img.width / 2,
            img.height / 2,
            Encoding::Rgb8,
            data,
        )
        .unwrap()
    };
    let mut p = builtin_pipeline(false);
    let images: Vec<Image> = d.frames[..12].iter().map(|f| f.0.clone()).collect();
    let mut out = feed_images(&mut p, Some(&d.info), &images);
    let mut info = d.info.clone();
    info.width /= 2;
    info.height /= 2;
    for v in info.k.iter_mut().take(6) {
        *v /= 2.0;
    }
    let images: Vec<Image> = d.frames[12..24].iter().map(|f| half(&f.0)).collect();
    out.extend(feed_images(&mut p, Some(&info), &images));
    assert_eq!(p.diag.get(Reason::FlowRestart), 2, "{:?}", p.diag.counts);
    // Only the first half-size image is lost; the window goes on across the change.
    assert_eq!(out[12], 0, "{out:?}");
    assert!(out[13..].iter().all(|&n| n == 2), "{out:?}");

    // A gap longer than the window: the image after it gets no flow, the window restarts.
    let mut p = builtin_pipeline(false);
    let images: Vec<Image> = d.frames[..12]
        .iter()
        .chain(&d.frames[27..40])
        .map(|f| f.0.clone())
        .collect();
    let out = feed_images(&mut p, Some(&d.info), &images);
    assert_eq!(p.diag.get(Reason::FlowRestart), 2, "{:?}", p.diag.counts);
    assert_eq!(p.diag.get(Reason::GapReset), 1, "{:?}", p.diag.counts);
    let after = &out[12..];
    assert_eq!(after[..10], [0; 10], "{out:?}");
    assert!(after[10..].iter().all(|&n| n == 2), "{out:?}");
}
