//! `defnet replay`: the golden regression on the bundled bag, determinism, bags of other
//! sizes, output bags that independent readers accept, and parameter validation.

mod common;

use common::{defnet, repo, rosbag_tool};
use defnet_bag::{BagReader, BagWriter, MessageFilter};
use defnet_model::scale::{fit_ground, GroundFitOptions};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image, PointCloud2};
use defnet_msgs::topics;
use defnet_msgs::RosMessage;
use defnet_node::pipeline::params::{NodeParams, OutputResolution, ScaleParam};
use defnet_node::replay::compare::{compare, Tolerance};
use defnet_node::replay::{replay, ReplayOptions};
use std::collections::BTreeMap;
use std::path::Path;

fn ci_params() -> NodeParams {
    let mut p = NodeParams::from_file(&repo().join("launch-configs/ci.yaml")).expect("ci.yaml");
    p.weights = repo().join("models");
    p
}

fn counts(bag: &Path) -> BTreeMap<String, usize> {
    let mut c = BTreeMap::new();
    for m in BagReader::open(bag).unwrap().messages(MessageFilter::all()) {
        *c.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
    }
    c
}

const PREFIXES: [&str; 2] = [topics::DEPTH_PREFIX, topics::FORECAST_PREFIX];

#[test]
fn golden_replay_of_the_bundled_bag() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let o = defnet()
        .current_dir(repo())
        .args([
            "replay",
            "bags/sample",
            "--params",
            "launch-configs/ci.yaml",
            "--out",
        ])
        .arg(&out)
        .args(["--compare", "bags/golden/sample_forecasts.mcap"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("replay matches the expected bag"),
        "{stdout}"
    );
    assert!(stdout.contains("forecasts k5: 61, k10: 61"), "{stdout}");
    // The output holds every input topic plus the forecasts and diagnostics.
    let c = counts(&out);
    for t in [topics::IMAGE, topics::FLOW, topics::DEPTH_GT, topics::TF] {
        assert_eq!(c[t], 70, "{t}");
    }
    assert_eq!(c[topics::forecast(5).as_str()], 61);
    assert!(c[topics::DIAGNOSTICS] >= 7);
}

#[test]
fn camera_only_bag_replays_with_the_builtin_flow_against_its_golden() {
    // bags/sample without its flow topics: what a camera-only stack records.
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("camera_only.mcap");
    common::copy_without(
        &repo().join("bags/sample"),
        &bag,
        &[topics::FLOW, topics::FLOW_OCCLUSION],
    );
    let golden = "bags/golden/sample_builtin_flow_forecasts.mcap";
    let replay_of = |bag: &Path, out: &Path| {
        let o = defnet()
            .current_dir(repo())
            .arg("replay")
            .arg(bag)
            .args(["--params", "launch-configs/ci-camera-only.yaml", "--out"])
            .arg(out)
            .args(["--compare", golden])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(
            o.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        stdout
    };
    let out = dir.path().join("out.mcap");
    let stdout = replay_of(&bag, &out);
    assert!(
        stdout.contains("replay matches the expected bag"),
        "{stdout}"
    );
    // Every possible frame: 70 images, the first without a predecessor, windows of 10.
    assert!(
        stdout.contains("69 frames, forecasts k5: 60, k10: 60"),
        "{stdout}"
    );
    assert!(stdout.contains("flow_restart 1"), "{stdout}");
    assert_eq!(counts(&out)[topics::depth(5).as_str()], 60);
    // The bag with its flow topic gives the same forecasts: the built-in flow ignores it.
    let stdout = replay_of(&repo().join("bags/sample"), &dir.path().join("out2.mcap"));
    assert!(
        stdout.contains("replay matches the expected bag"),
        "{stdout}"
    );
}

#[test]
fn compare_fails_on_a_changed_forecast() {
    let golden = repo().join("bags/golden/sample_forecasts.mcap");
    let dir = tempfile::tempdir().unwrap();
    let changed = dir.path().join("changed.mcap");
    // Copy the golden bag, adding 5 cm to one pixel of one forecast.
    let reader = BagReader::open(&golden).unwrap();
    let mut w = BagWriter::create(&changed).unwrap();
    let mut ids = BTreeMap::new();
    let mut done = false;
    for m in reader.messages(MessageFilter::all()) {
        let m = m.unwrap();
        let id = *ids
            .entry(m.channel.topic.clone())
            .or_insert_with(|| w.add_topic_like(&m.channel).unwrap());
        let mut data = m.data.clone();
        if !done && m.channel.topic == topics::depth(10).as_str() {
            let mut img: Image = m.decode().unwrap();
            let mut v = img.to_f32(Encoding::F32C1).unwrap();
            v[1000] += 0.05;
            img = Image::from_f32(
                img.header.clone(),
                img.width,
                img.height,
                Encoding::F32C1,
                &v,
            )
            .unwrap();
            data = img.to_cdr().unwrap();
            done = true;
        }
        w.write_cdr(id, m.log_time, m.publish_time, &data).unwrap();
    }
    w.finish().unwrap();
    let c = compare(&changed, &golden, &PREFIXES, Tolerance::default()).unwrap();
    assert!(!c.ok(), "{}", c.text());
    let d = &c.topics[topics::depth(10).as_str()];
    assert_eq!(d.value_mismatches, 1);
    assert!((d.max_abs_diff - 0.05).abs() < 1e-3, "{}", d.max_abs_diff);
    assert!(c.topics[topics::depth(5).as_str()].ok());
    // And through the command line: a regression exits non-zero.
    let o = defnet()
        .current_dir(repo())
        .args([
            "replay",
            "bags/sample",
            "--params",
            "launch-configs/ci.yaml",
            "--outputs-only",
        ])
        .arg("--out")
        .arg(dir.path().join("out.mcap"))
        .arg("--compare")
        .arg(&changed)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("REGRESSION"));
}

#[test]
fn replay_is_bit_identical_run_to_run() {
    let dir = tempfile::tempdir().unwrap();
    let p = ci_params();
    let run = |name: &str| {
        let out = dir.path().join(name);
        let opts = ReplayOptions {
            out: out.clone(),
            rate: None,
            outputs_only: true,
        };
        replay(&repo().join("bags/sample"), &p, &opts).unwrap();
        out
    };
    let (a, b) = (run("a.mcap"), run("b.mcap"));
    let exact = Tolerance { abs: 0.0, rel: 0.0 };
    let c = compare(&a, &b, &PREFIXES, exact).unwrap();
    assert!(c.ok(), "{}", c.text());
    assert_eq!(c.topics.len(), 4);
}

#[test]
fn replay_at_the_recorded_rate_is_paced_and_gives_the_same_forecasts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("paced.mcap");
    let t = std::time::Instant::now();
    // The bundled drive lasts 6.9 s; at 4x it cannot take less than 1.7 s.
    replay(
        &repo().join("bags/sample"),
        &ci_params(),
        &ReplayOptions {
            out: out.clone(),
            rate: Some(4.0),
            outputs_only: true,
        },
    )
    .unwrap();
    assert!(t.elapsed().as_secs_f64() >= 6.9 / 4.0, "{:?}", t.elapsed());
    let golden = repo().join("bags/golden/sample_forecasts.mcap");
    let c = compare(&out, &golden, &PREFIXES, Tolerance::default()).unwrap();
    assert!(c.ok(), "{}", c.text());
}

#[test]
fn replay_takes_bags_of_other_sizes_and_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("wide");
    let o = defnet()
        .args([
            "synth", "--width", "200", "--height", "96", "--frames", "20", "--seed", "7",
        ])
        .arg("--out")
        .arg(&bag)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut p = ci_params();
    p.output_resolution = OutputResolution::Camera;
    p.points.enabled = true;
    p.points.stride = 2;
    let out = dir.path().join("out.mcap");
    let s = replay(
        &bag,
        &p,
        &ReplayOptions {
            out: out.clone(),
            rate: None,
            outputs_only: false,
        },
    )
    .unwrap();
    // 20 frames, a window spanning 10: forecasts from the 10th frame on.
    assert_eq!(s.forecasts[&5], 11);
    assert_eq!(s.forecasts[&10], 11);
    assert!(s.counters.is_empty(), "{:?}", s.counters);
    let mut seen = 0;
    for m in BagReader::open(&out)
        .unwrap()
        .messages(MessageFilter::all().topics([topics::depth(5).as_str()]))
    {
        let img: Image = m.unwrap().decode().unwrap();
        assert_eq!(
            (img.width, img.height, img.encoding.as_str()),
            (200, 96, "32FC1")
        );
        let v = img.to_f32(Encoding::F32C1).unwrap();
        // Metres within the model's range below `far_depth`, +inf beyond it (REP 118).
        assert!(v
            .iter()
            .all(|d| *d == f32::INFINITY || (0.09..80.0).contains(d)));
        assert!(v.iter().any(|d| d.is_finite()));
        seen += 1;
    }
    assert_eq!(seen, 11);
    // Each depth image has a camera_info of its stamp and size: at camera resolution the
    // camera's own intrinsics, at model resolution (128x64) the same view rescaled.
    let info_of = |bag: &Path, topic: &str| -> Vec<CameraInfo> {
        BagReader::open(bag)
            .unwrap()
            .messages(MessageFilter::all().topics([topic]))
            .map(|m| m.unwrap().decode().unwrap())
            .collect()
    };
    let camera = &info_of(&bag, topics::CAMERA_INFO)[0];
    let depth_stamps: Vec<i64> = BagReader::open(&out)
        .unwrap()
        .messages(MessageFilter::all().topics([topics::depth(5).as_str()]))
        .map(|m| {
            m.unwrap()
                .decode::<Image>()
                .unwrap()
                .header
                .stamp
                .as_nanos()
        })
        .collect();
    let infos = info_of(&out, &topics::depth_camera_info(5));
    let info_stamps: Vec<i64> = infos.iter().map(|i| i.header.stamp.as_nanos()).collect();
    assert_eq!(info_stamps, depth_stamps);
    for i in &infos {
        assert_eq!((i.width, i.height), (200, 96));
        assert_eq!(i.k, camera.k);
        assert_eq!(i.header.frame_id, camera.header.frame_id);
    }
    // Each depth image has its point cloud (stride 2): every point projects onto a pixel of
    // the even grid whose depth is its z, and every such pixel within 80 m is a point.
    let depths: Vec<Image> = BagReader::open(&out)
        .unwrap()
        .messages(MessageFilter::all().topics([topics::depth(5).as_str()]))
        .map(|m| m.unwrap().decode().unwrap())
        .collect();
    let clouds: Vec<PointCloud2> = BagReader::open(&out)
        .unwrap()
        .messages(MessageFilter::all().topics([topics::points(5).as_str()]))
        .map(|m| m.unwrap().decode().unwrap())
        .collect();
    assert_eq!(clouds.len(), depths.len());
    let (fx, fy, cx, cy) = camera.intrinsics();
    for (c, d) in clouds.iter().zip(&depths) {
        assert_eq!(c.header, d.header);
        let v = d.to_f32(Encoding::F32C1).unwrap();
        let pts = defnet_msgs::points::xyz(c).unwrap();
        let valid = (0..96)
            .step_by(2)
            .flat_map(|y| (0..200).step_by(2).map(move |x| y * 200 + x))
            .filter(|&i| v[i].is_finite() && v[i] <= 80.0)
            .count();
        assert!(valid > 100);
        assert_eq!(pts.len(), valid);
        for [x, y, z] in pts {
            let (u, w) = (fx * x as f64 / z as f64 + cx, fy * y as f64 / z as f64 + cy);
            let (ui, wi) = (u.round() as usize, w.round() as usize);
            assert!((u - ui as f64).abs() < 1e-3 && (w - wi as f64).abs() < 1e-3);
            assert!(ui % 2 == 0 && wi % 2 == 0);
            assert_eq!(v[wi * 200 + ui], z);
        }
    }
    p.points.enabled = false;
    p.output_resolution = OutputResolution::Model;
    let out_model = dir.path().join("out_model.mcap");
    let opts = ReplayOptions {
        out: out_model.clone(),
        rate: None,
        outputs_only: true,
    };
    replay(&bag, &p, &opts).unwrap();
    let (fx, fy, cx, cy) = camera.intrinsics();
    let want = defnet_model::preprocess::rescale_intrinsics([fx, fy, cx, cy], (200, 96), (128, 64));
    for i in info_of(&out_model, &topics::depth_camera_info(5)) {
        assert_eq!((i.width, i.height), (128, 64));
        let (gx, gy, gcx, gcy) = i.intrinsics();
        for (g, w) in [gx, gy, gcx, gcy].iter().zip(want) {
            assert!((g - w).abs() < 1e-9, "{:?} against {want:?}", i.k);
        }
    }
    // Targets t+5 inside the bag: frames 10..15 of 20.
    let (m, n) = s.accuracy[&5];
    assert_eq!(n, 6);
    assert!(m.abs_rel < 1.0, "{m:?}");
}

#[test]
fn output_bags_are_read_by_rosbags_and_mcap_ros2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let mut p = ci_params();
    p.points.enabled = true;
    replay(
        &repo().join("bags/sample"),
        &p,
        &ReplayOptions {
            out: out.clone(),
            rate: None,
            outputs_only: false,
        },
    )
    .unwrap();
    let r = rosbag_tool(&["summary", "--bag", out.to_str().unwrap()]);
    for (topic, n) in [
        (topics::forecast(5).as_str(), 61),
        (topics::depth(10).as_str(), 61),
        (topics::depth_camera_info(10).as_str(), 61),
        (topics::points(10).as_str(), 61),
        (topics::IMAGE, 70),
    ] {
        assert_eq!(r["rosbags"][topic], n, "{r}");
        assert_eq!(r["mcap_ros2"][topic], n, "{r}");
    }
    for (topic, ty) in [
        (
            topics::forecast(5).as_str(),
            "defnet_msgs/msg/DepthForecast",
        ),
        (topics::DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray"),
        (&topics::depth_camera_info(5), "sensor_msgs/msg/CameraInfo"),
        (topics::points(5).as_str(), "sensor_msgs/msg/PointCloud2"),
    ] {
        assert_eq!(r["types"][topic], ty, "{topic}");
    }
}

#[test]
fn params_files_are_validated() {
    let ok = NodeParams::from_yaml(
        "/robot/defnet_front:\n  ros__parameters:\n    horizons: [5]\n    qos.depth: 3\n    discovery: {range: localhost}\n",
    )
    .unwrap();
    assert_eq!(
        (ok.node_name.as_str(), ok.namespace.as_str()),
        ("defnet_front", "/robot")
    );
    assert_eq!((ok.horizons.clone(), ok.qos.depth), (vec![5], 3));
    let any =
        NodeParams::from_yaml("/**:\n  ros__parameters:\n    scale_mode: camera_height\n").unwrap();
    assert_eq!(
        (any.node_name.as_str(), any.scale_mode),
        ("defnet", ScaleParam::CameraHeight)
    );
    for (text, needle) in [
        (
            "defnet:\n  ros__parameters:\n    horizon: [5]\n",
            "unknown field `horizon`",
        ),
        (
            "defnet:\n  ros__parameters:\n    device: tpu\n",
            "unknown variant `tpu`",
        ),
        (
            "defnet:\n  ros__parameters:\n    qos: {depht: 3}\n",
            "unknown field `depht`",
        ),
        (
            "defnet:\n  ros__parameters:\n    horizons: []\n",
            "horizons",
        ),
        (
            "defnet:\n  ros__parameters:\n    sync_tolerance_ms: -1\n",
            "sync_tolerance_ms",
        ),
        ("defnet:\n  horizons: [5]\n", "ros__parameters"),
        (
            "a:\n  ros__parameters: {}\nb:\n  ros__parameters: {}\n",
            "exactly one node",
        ),
        (
            "defnet:\n  ros__parameters:\n    flow.publish: true\n",
            "flow.publish: only with flow.source builtin",
        ),
        (
            "defnet:\n  ros__parameters:\n    flow: {source: dis}\n",
            "unknown variant `dis`",
        ),
        (
            "defnet:\n  ros__parameters:\n    points.stride: 0\n",
            "points.stride",
        ),
        (
            "defnet:\n  ros__parameters:\n    points: {max_depth: .nan}\n",
            "points.max_depth",
        ),
    ] {
        let e = format!("{:#}", NodeParams::from_yaml(text).unwrap_err());
        assert!(e.contains(needle), "{text:?}: {e}");
    }
    // Every shipped config parses, and confines discovery to this host.
    for f in ["live.yaml", "replay.yaml", "ci.yaml", "ci-camera-only.yaml"] {
        let p = NodeParams::from_file(&repo().join("launch-configs").join(f)).unwrap();
        assert_eq!(
            p.discovery.range,
            defnet_node::pipeline::params::DiscoveryRange::Localhost,
            "{f}"
        );
    }
    // --print-params round-trips.
    let o = defnet()
        .current_dir(repo())
        .args([
            "node",
            "--params",
            "launch-configs/live.yaml",
            "--print-params",
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let printed = NodeParams::from_yaml(&String::from_utf8_lossy(&o.stdout)).unwrap();
    let live = NodeParams::from_file(&repo().join("launch-configs/live.yaml")).unwrap();
    assert_eq!(printed, live);
    // Dotted keys reach the flow group; the live config computes its own flow.
    let dotted = NodeParams::from_yaml(
        "defnet:\n  ros__parameters:\n    flow.source: builtin\n    flow.preset: fast\n",
    )
    .unwrap();
    assert_eq!(
        dotted.flow.builtin().map(|o| o.preset),
        Some(defnet_flow::Preset::Fast)
    );
    assert!(live.flow.builtin().is_some());
    // RELIABLE outputs by default (every subscriber matches) and point clouds in the live
    // config; point clouds are opt-in otherwise.
    assert_eq!(
        NodeParams::default().qos.output,
        defnet_node::pipeline::params::QosParam::Reliable
    );
    assert_eq!(
        live.qos.output,
        defnet_node::pipeline::params::QosParam::Reliable
    );
    assert!(live.points.enabled && !NodeParams::default().points.enabled);
}

#[test]
fn ground_plane_fit_recovers_the_camera_height() {
    // The bundled drive's camera is 1.65 m above the road (plus a small bounce).
    let bag = repo().join("bags/sample");
    let reader = BagReader::open(&bag).unwrap();
    let info: CameraInfo = reader
        .messages(MessageFilter::all().topics([topics::CAMERA_INFO]))
        .next()
        .unwrap()
        .unwrap()
        .decode()
        .unwrap();
    let (fx, fy, cx, cy) = info.intrinsics();
    let mut heights = Vec::new();
    for m in reader
        .messages(MessageFilter::all().topics([topics::DEPTH_GT]))
        .step_by(7)
    {
        let d: Image = m.unwrap().decode().unwrap();
        let v = d.to_f32(Encoding::F32C1).unwrap();
        let fit = fit_ground(
            &v,
            d.width as usize,
            d.height as usize,
            [fx, fy, cx, cy],
            &GroundFitOptions::default(),
        )
        .expect("ground found");
        heights.push(fit.height);
        // Scaling the depth scales the fitted height.
        let half: Vec<f32> = v.iter().map(|x| x * 0.5).collect();
        let f2 = fit_ground(
            &half,
            d.width as usize,
            d.height as usize,
            [fx, fy, cx, cy],
            &GroundFitOptions::default(),
        )
        .unwrap();
        assert!((f2.height - fit.height * 0.5).abs() < 1e-3 * fit.height);
    }
    for h in &heights {
        assert!(
            (h - defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M).abs() < 0.1,
            "{heights:?}"
        );
    }
    // No ground: a wall everywhere.
    let wall = vec![5.0f32; 128 * 64];
    assert!(fit_ground(
        &wall,
        128,
        64,
        [fx, fy, cx, cy],
        &GroundFitOptions::default()
    )
    .is_none());
}
