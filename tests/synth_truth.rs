//! Checks that the synthetic world's ground truth is right: flow against photometry and
//! against depth + poses, depth against known geometry, determinism, bags readable by rosbags.

mod common;

use common::{read_all, rosbag_tool};
use defnet_bag::BagMessage;
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::topics;
use defnet_synth::ego::EgoDrive;
use defnet_synth::geometry::Shape;
use defnet_synth::render::{Camera, HitKind, RenderedFrame, Scene};
use defnet_synth::world::{Material, Part, World};
use defnet_synth::{build_scene, dataset, write_dataset, write_sequence, SynthParams};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

const SMALL: SynthParams = SynthParams {
    width: 192,
    height: 96,
    fps: 10.0,
    frames: 40,
    camera_height: defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
    stops: true,
    traffic: true,
};

/// Bilinear sample of channel `k` of an rgb8 image at continuous pixel coordinates (centres at +0.5).
fn sample(rgb: &[u8], w: usize, h: usize, x: f64, y: f64, k: usize) -> Option<f64> {
    let (x, y) = (x - 0.5, y - 0.5);
    if x < 0.0 || y < 0.0 || x > (w - 1) as f64 || y > (h - 1) as f64 {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let p = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + k] as f64;
    Some(
        (p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx) * (1.0 - fy)
            + (p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx) * fy,
    )
}

/// A moment of scene `seed` where the ego moves: (frame t-1, frame t, flow of t).
fn moving_pair(seed: u64) -> (World, EgoDrive, Camera, f64) {
    let (world, ego, camera) = build_scene(&SMALL, seed);
    let t = (1..30)
        .map(|i| i as f64 * 0.1)
        .find(|&t| ego.speed(t) > 4.0)
        .expect("ego never moves");
    (world, ego, camera, t)
}

#[test]
fn warping_frame_t_by_the_flow_reproduces_frame_t_minus_1() {
    for seed in [1u64, 2] {
        let (world, ego, camera, t) = moving_pair(seed);
        let scene = Scene {
            world: &world,
            ego: &ego,
            camera,
        };
        let prev = scene.render(&scene.snapshot(t - 0.1));
        let snap = scene.snapshot(t);
        let cur = scene.render(&snap);
        let flow = scene.flow(&prev, &snap);
        let (w, h) = (camera.width as usize, camera.height as usize);
        let (mut warp_err, mut still_err, mut n, mut visible) = (0.0, 0.0, 0usize, 0usize);
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                if flow.occluded[i] != 0 {
                    continue;
                }
                visible += 1;
                // Where nothing moves, warping cannot be told from not warping.
                if flow.flow[2 * i].hypot(flow.flow[2 * i + 1]) < 1.0 {
                    continue;
                }
                let (x, y) = (
                    u as f64 + 0.5 + flow.flow[2 * i] as f64,
                    v as f64 + 0.5 + flow.flow[2 * i + 1] as f64,
                );
                for k in 0..3 {
                    if let Some(s) = sample(&cur.rgb, w, h, x, y, k) {
                        warp_err += (s - prev.rgb[i * 3 + k] as f64).abs();
                        still_err += (cur.rgb[i * 3 + k] as f64 - prev.rgb[i * 3 + k] as f64).abs();
                        n += 1;
                    }
                }
            }
        }
        let (warp, still) = (warp_err / n as f64, still_err / n as f64);
        eprintln!("seed {seed} t={t}: warped error {warp:.2}, unwarped {still:.2} (of 255), visible {visible}/{}", w * h);
        assert!(visible as f64 > 0.6 * (w * h) as f64);
        assert!(warp < 0.25 * still, "warped {warp} vs unwarped {still}");
        assert!(warp < 5.0, "warped error {warp}");
    }
}

#[test]
fn depth_and_true_pose_give_the_flow_on_static_pixels() {
    let (world, ego, camera, t) = moving_pair(3);
    let scene = Scene {
        world: &world,
        ego: &ego,
        camera,
    };
    let prev = scene.render(&scene.snapshot(t - 0.1));
    let snap = scene.snapshot(t);
    let cur = scene.render(&snap);
    let flow = scene.flow(&prev, &snap);
    // T_cur_prev maps points of camera t-1 into camera t.
    let cur_from_prev = cur.camera_pose.inverse() * prev.camera_pose;
    let w = camera.width as usize;
    let (mut checked, mut worst, mut moving_disagree) = (0usize, 0.0f64, 0usize);
    for (i, hit) in prev.hits.iter().enumerate() {
        let depth = prev.depth[i] as f64;
        if hit.kind == HitKind::Sky || !depth.is_finite() || depth > 500.0 {
            continue;
        }
        let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        let p = cur_from_prev * Point3::from(camera.ray(u, v) * depth);
        let (u2, v2) = camera.project(&p);
        let err = ((u2 - u - flow.flow[2 * i] as f64).powi(2)
            + (v2 - v - flow.flow[2 * i + 1] as f64).powi(2))
        .sqrt();
        if scene.is_moving(hit) {
            moving_disagree += usize::from(err > 0.5);
        } else {
            worst = worst.max(err);
            checked += 1;
        }
    }
    eprintln!("{checked} static pixels, worst disagreement {worst:.2e} px; {moving_disagree} moving pixels move on their own");
    assert!(checked > prev.hits.len() / 2);
    assert!(worst < 2e-3, "worst {worst} px");
    assert!(
        moving_disagree > 0,
        "no independently moving vehicle in view"
    );
}

#[test]
fn depth_of_a_known_wall_and_ground_is_exact() {
    let mut world = World::empty();
    let distance = 23.5;
    let wall = Part {
        shape: Shape::Box {
            half: Vector3::new(0.5, 60.0, 30.0),
        },
        offset: Isometry3::identity(),
        material: Material::Paint {
            colour: [0.6, 0.5, 0.4],
            seed: 1,
        },
        top: None,
    };
    // Camera at arc length 0 of the straight road looking along +x; the wall's front face at x = distance.
    world.add_static(
        vec![wall],
        Isometry3::from_parts(
            Translation3::new(distance + 0.5, 0.0, 30.0),
            UnitQuaternion::identity(),
        ),
    );
    let ego = EgoDrive::stationary(0.0, 0.0, defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M);
    let camera = Camera::kitti_like(128, 64);
    let scene = Scene {
        world: &world,
        ego: &ego,
        camera,
    };
    let frame: RenderedFrame = scene.render(&scene.snapshot(0.0));
    let (mut wall_px, mut ground_px) = (0, 0);
    for (i, hit) in frame.hits.iter().enumerate() {
        let v = (i / camera.width as usize) as f64 + 0.5;
        let d = frame.depth[i] as f64;
        match hit.kind {
            HitKind::Object { .. } => {
                assert!((d - distance).abs() < 1e-5, "wall depth {d}");
                wall_px += 1;
            }
            HitKind::Ground => {
                let expected =
                    defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M * camera.fy / (v - camera.cy);
                assert!(
                    ((d - expected) / expected).abs() < 1e-6,
                    "ground depth {d} vs {expected}"
                );
                assert!(expected < distance);
                ground_px += 1;
            }
            other => panic!("pixel {i} sees {other:?}"),
        }
    }
    assert!(wall_px > 0 && ground_px > 0 && wall_px + ground_px == frame.hits.len());
}

#[test]
fn bag_ground_truth_is_consistent_in_ros_conventions() {
    // Only what a user of the bag sees: CameraInfo K (ROS pixel centres), /tf T_world_camera,
    // depth_gt, flow and the occlusion mask.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq");
    let params = SynthParams {
        frames: 12,
        ..SMALL
    };
    write_sequence(&params, 5, &path, || {}).unwrap();
    let msgs = read_all(&path);
    let of = |topic: &str| {
        msgs.iter()
            .filter(|m| m.channel.topic == topic)
            .collect::<Vec<_>>()
    };
    let info: CameraInfo = of(topics::CAMERA_INFO)[0].decode().unwrap();
    let (fx, fy, cx, cy) = info.intrinsics();
    let poses: Vec<Isometry3<f64>> = of(topics::TF)
        .iter()
        .map(|m| {
            let tf: TFMessage = m.decode().unwrap();
            let t = &tf.transforms[0];
            assert_eq!(
                (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
                (topics::WORLD_FRAME, topics::CAMERA_FRAME)
            );
            let (p, q) = (t.transform.translation, t.transform.rotation);
            Isometry3::from_parts(
                Translation3::new(p.x, p.y, p.z),
                UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
            )
        })
        .collect();
    let images = |topic: &str, enc: Encoding| -> Vec<Vec<f32>> {
        of(topic)
            .iter()
            .map(|m| m.decode::<Image>().unwrap().to_f32(enc).unwrap())
            .collect()
    };
    let depth = images(topics::DEPTH_GT, Encoding::F32C1);
    let flow = images(topics::FLOW, Encoding::F32C2);
    let occ: Vec<Vec<u8>> = of(topics::FLOW_OCCLUSION)
        .iter()
        .map(|m| m.decode::<Image>().unwrap().data)
        .collect();
    let w = info.width as usize;
    let (mut agree, mut total) = (0usize, 0usize);
    for t in 1..params.frames as usize {
        let cur_from_prev = poses[t].inverse() * poses[t - 1];
        for i in 0..depth[t - 1].len() {
            let d = depth[t - 1][i] as f64;
            if !d.is_finite() || d > 500.0 || occ[t][i] != 0 {
                continue;
            }
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let p = cur_from_prev * Point3::new((u - cx) / fx * d, (v - cy) / fy * d, d);
            let (u2, v2) = (fx * p.x / p.z + cx, fy * p.y / p.z + cy);
            let err = ((u2 - u - flow[t][2 * i] as f64).powi(2)
                + (v2 - v - flow[t][2 * i + 1] as f64).powi(2))
            .sqrt();
            total += 1;
            agree += usize::from(err < 0.01);
        }
    }
    let fraction = agree as f64 / total as f64;
    eprintln!("{agree}/{total} = {fraction:.3} of visible pixels follow the rigid motion (the rest are moving vehicles)");
    assert!(fraction > 0.85 && fraction < 1.0, "{fraction}");
}

#[test]
fn same_seed_same_bag_other_seed_other_bag() {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        width: 64,
        height: 32,
        frames: 4,
        ..SMALL
    };
    for (name, seed) in [("a", 8u64), ("b", 8), ("c", 9)] {
        write_sequence(&params, seed, &dir.path().join(name), || {}).unwrap();
    }
    let (a, b, c) = (
        read_all(&dir.path().join("a")),
        read_all(&dir.path().join("b")),
        read_all(&dir.path().join("c")),
    );
    assert_eq!(a.len(), 24);
    assert!(a
        .iter()
        .zip(&b)
        .all(|(x, y)| x.data == y.data && x.log_time == y.log_time));
    let image = |m: &[BagMessage]| {
        m.iter()
            .find(|x| x.channel.topic == topics::IMAGE)
            .unwrap()
            .data
            .clone()
    };
    assert_ne!(image(&a), image(&c));
}

#[test]
fn dataset_has_manifest_splits_and_rosbags_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        width: 48,
        height: 24,
        frames: 3,
        ..SMALL
    };
    let manifest = write_dataset(&params, 42, 3, dir.path(), || {}).unwrap();
    let on_disk: defnet_synth::Manifest =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(on_disk, manifest);
    assert_eq!(manifest.sequences.len(), 3);
    for (i, s) in manifest.sequences.iter().enumerate() {
        assert_eq!(s.seed, dataset::sequence_seed(42, i as u32));
        assert_eq!(s.split, dataset::split_of(s.seed));
        let report = rosbag_tool(&[
            "summary",
            "--bag",
            dir.path().join(&s.name).to_str().unwrap(),
        ]);
        for topic in [
            topics::IMAGE,
            topics::CAMERA_INFO,
            topics::FLOW,
            topics::FLOW_OCCLUSION,
            topics::DEPTH_GT,
            topics::TF,
        ] {
            assert_eq!(report["rosbags"][topic], 3, "{report}");
        }
        assert_eq!(report["types"][topics::TF], "tf2_msgs/msg/TFMessage");
    }
    // The split depends on the seed alone and is about 80/10/10.
    let n = 3000;
    let test = (0..n).filter(|&s| dataset::split_of(s) == "test").count() as f64 / n as f64;
    let val = (0..n).filter(|&s| dataset::split_of(s) == "val").count() as f64 / n as f64;
    assert!(
        (test - 0.1).abs() < 0.02 && (val - 0.1).abs() < 0.02,
        "{test} {val}"
    );
}
