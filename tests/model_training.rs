//! The training and evaluation machinery, a few steps only: trains on a bag without ground
//! truth depth, DeFNet starts exactly as Copy-Last, eval produces the documented table.

mod common;

use common::{defnet, run_ok};
use defnet_bag::{BagReader, BagWriter, MessageFilter, QosProfile};
use defnet_model::config::ModelConfig;
use defnet_model::nets::{normalise, DeFNet, Oracle};
use defnet_model::train::copy_matching;
use defnet_msgs::topics;
use defnet_synth::{write_dataset, write_sequence, SynthParams};
use std::path::Path;
use tch::{nn, Kind, Tensor};

const TINY: SynthParams = SynthParams {
    width: 64,
    height: 32,
    fps: 10.0,
    frames: 24,
    camera_height: defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
    stops: true,
    traffic: true,
};

/// Copies a bag without the topics in `drop`.
fn without(src: &Path, dst: &Path, drop: &[&str]) {
    let mut out = BagWriter::create(dst).unwrap();
    for m in BagReader::open(src).unwrap().messages(MessageFilter::all()) {
        let m = m.unwrap();
        if drop.contains(&m.channel.topic.as_str()) {
            continue;
        }
        let ty = defnet_msgs::all_types()
            .iter()
            .find(|t| t.ros_name() == m.channel.schema_name)
            .unwrap();
        let id = out
            .add_topic(&m.channel.topic, ty, QosProfile::sensor_data())
            .unwrap();
        out.write_cdr(id, m.log_time, m.publish_time, &m.data)
            .unwrap();
    }
    out.finish().unwrap();
}

#[test]
fn forecaster_starts_exactly_as_copy_last() {
    // With the decoder's image skip the forecast must read frame t's image, as the Oracle
    // on frame t does.
    // A residual sky head starts as the Oracle's sky of frame t, which it is given.
    for (image_skip, sky_head, sky_residual) in [
        (false, false, false),
        (true, false, false),
        (false, true, false),
        (false, true, true),
    ] {
        tch::manual_seed(3);
        let cfg = ModelConfig {
            decoder_image_skip: image_skip,
            sky_head,
            sky_residual,
            ..ModelConfig::tiny(5)
        };
        let ovs = nn::VarStore::new(tch::Device::Cpu);
        let oracle = Oracle::new(&ovs.root(), &cfg);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let net = DeFNet::new(&vs.root(), &cfg, true);
        assert!(copy_matching(&vs, &ovs) > 0);
        let frames: Vec<Tensor> = (0..4)
            .map(|_| Tensor::rand([1, 3, 64, 128], (Kind::Float, tch::Device::Cpu)))
            .collect();
        let flows: Vec<Tensor> = (0..4)
            .map(|_| Tensor::randn([1, 2, 64, 128], (Kind::Float, tch::Device::Cpu)) * 3.0)
            .collect();
        let rgb: Vec<Vec<Tensor>> = frames
            .iter()
            .map(|f| oracle.encoder.forward(&normalise(f)))
            .collect();
        let fl: Vec<Vec<Tensor>> = flows.iter().map(|f| net.encode_flow(f)).collect();
        let (copy_last, copy_sky) = oracle.forward_parts(&frames[3], None);
        let sky_t = copy_sky.as_ref().filter(|_| sky_residual);
        let out = net.forward(&rgb, &fl, (&normalise(&frames[3]), sky_t), 64, 128);
        let diff = (&out.logit - copy_last).abs().max().double_value(&[]);
        assert!(
            diff < 1e-5,
            "forecast (image skip {image_skip}) differs from Copy-Last by {diff}"
        );
        // The sky head too: the forecast's sky starts as frame t's.
        assert_eq!(out.sky.is_some(), sky_head);
        if let (Some(a), Some(b)) = (&out.sky, &copy_sky) {
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "forecast sky differs from frame t's by {diff}");
        }
    }
}

#[test]
fn an_oracle_grown_an_image_skip_a_motion_hint_or_decoder_blocks_starts_as_the_oracle_it_came_from()
{
    tch::manual_seed(5);
    let cfg = ModelConfig::tiny(0);
    let old_vs = nn::VarStore::new(tch::Device::Cpu);
    let old = Oracle::new(&old_vs.root(), &cfg);
    let image = Tensor::rand([2, 3, 64, 128], (Kind::Float, tch::Device::Cpu));
    // Any hint: the grown inputs start at zero, so what they read does not matter yet.
    let hint = Tensor::rand([2, 2, 64, 128], (Kind::Float, tch::Device::Cpu)) * 5.0;
    for grown_cfg in [
        ModelConfig {
            decoder_image_skip: true,
            ..cfg.clone()
        },
        ModelConfig {
            motion_hint: true,
            ..cfg.clone()
        },
        ModelConfig {
            decoder_blocks: 2,
            ..cfg.clone()
        },
    ] {
        let grown_vs = nn::VarStore::new(tch::Device::Cpu);
        let grown = Oracle::new(&grown_vs.root(), &grown_cfg);
        let logit = |o: &Oracle| o.forward_parts(&image, Some(&hint)).0;
        let before = (logit(&grown) - logit(&old)).abs().max().double_value(&[]);
        assert!(
            before > 1e-3,
            "the two Oracles start equal ({before}): the test would prove nothing"
        );
        assert_eq!(copy_matching(&grown_vs, &old_vs), old_vs.len());
        let diff = (logit(&grown) - logit(&old)).abs().max().double_value(&[]);
        assert!(
            diff < 1e-5,
            "{grown_cfg:?}: the grown Oracle differs by {diff}"
        );
        // Once its hint weights move, the hinted Oracle reads the hint.
        if grown_cfg.motion_hint {
            tch::no_grad(|| {
                for (name, v) in grown_vs.variables() {
                    if name.ends_with("fuse0.weight") {
                        let c = v.size()[1];
                        let _ = v.narrow(1, c - 2, 2).fill_(0.1);
                    }
                }
            });
            let a = grown.forward_parts(&image, Some(&hint)).0;
            let b = grown.forward_parts(&image, None).0;
            assert!((a - b).abs().max().double_value(&[]) > 1e-3);
        }
        // The blocks are there: once their second convs move, the depth does too.
        if grown_cfg.decoder_blocks > 0 {
            let mut moved = 0;
            tch::no_grad(|| {
                for (name, mut v) in grown_vs.variables() {
                    if name.contains("fuse") && name.ends_with("r1b.weight") {
                        let _ = v.fill_(0.01);
                        moved += 1;
                    }
                }
            });
            assert_eq!(moved, cfg.decoder_channels.len());
            let diff = (logit(&grown) - logit(&old)).abs().max().double_value(&[]);
            assert!(diff > 1e-3, "the blocks change nothing: {diff}");
        }
    }
}

#[test]
fn a_motion_hint_oracle_trains_and_its_forecasters_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 8);
    let hinted = dir.path().join("hinted");
    let (ok, err) = train_oracle(&full, &hinted, &["--steps", "2", "--motion-hint"]);
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&hinted)["config"]["motion_hint"], true);
    assert_eq!(oracle_json(&hinted)["options"]["motion_hint"], true);
    // Not built: forecasters that read frame t's hint.
    let o = train_forecast(&full, &hinted, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("motion-hint"), "{err}");
    // The hint is triangulated with the odometry: a drive without /tf is refused.
    let (ok, err) = train_oracle(
        &bag,
        &dir.path().join("no_tf"),
        &["--steps", "1", "--motion-hint"],
    );
    assert!(!ok && err.contains("motion_hint"), "{err}");
}

#[test]
fn an_ego_motion_forecaster_trains_evaluates_and_the_node_refuses_it_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 9);
    let models = dir.path().join("models");
    let (ok, err) = train_oracle(
        &full,
        &models,
        &["--steps", "1", "--pose-source", "odometry"],
    );
    assert!(ok, "{err}");
    let o = train_forecast(&full, &models, &["--ego-motion"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(forecaster_json(&models)["config"]["ego_motion"], true);
    // A run from it that leaves the option out keeps the input (its layers are not dropped).
    let o = train_forecast(&full, &models, &["--init", models.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json = forecaster_json(&models);
    assert_eq!(json["config"]["ego_motion"], true, "{json}");
    assert_eq!(json["options"]["ego_motion"], true, "{json}");
    // eval feeds it the drive's odometry.
    let json = dir.path().join("eval.json");
    run_ok(
        defnet()
            .args(["eval", "--data"])
            .arg(&full)
            .arg("--weights")
            .arg(&models)
            .arg("--json")
            .arg(&json),
    );
    let scenes: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let abs_rel = &scenes["scenes"]["metric/k5/defnet"];
    assert!(
        abs_rel.as_object().is_some_and(|m| !m.is_empty()),
        "no k5 forecast scored: {abs_rel}"
    );
    // Without /tf there is no ego-motion: the learned-pose Oracle's forecasters are refused.
    let learned = dir.path().join("learned");
    let (ok, err) = train_oracle(&bag, &learned, &["--steps", "1"]);
    assert!(ok, "{err}");
    let o = train_forecast(&bag, &learned, &["--ego-motion"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("ego_motion needs odometry"),
        "{err}"
    );
    // The node has no /tf input yet: it says so instead of publishing nothing.
    let params = defnet_node::pipeline::params::NodeParams {
        weights: models.clone(),
        horizons: vec![5],
        ..Default::default()
    };
    let err = match defnet_node::pipeline::load_backend(&params) {
        Ok(_) => panic!("the node loaded weights it cannot feed"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("ego-motion") && err.contains("/tf"), "{err}");
}

#[test]
fn train_without_depth_labels_then_eval() {
    let dir = tempfile::tempdir().unwrap();
    let with_depth = dir.path().join("with_depth");
    write_sequence(&TINY, 4, &with_depth, || {}).unwrap();
    let train_bag = dir.path().join("no_depth");
    without(&with_depth, &train_bag, &[topics::DEPTH_GT]);
    assert!(BagReader::open(&train_bag)
        .unwrap()
        .messages(MessageFilter::all())
        .all(|m| m.unwrap().channel.topic != topics::DEPTH_GT));
    let models = dir.path().join("models");
    let out = defnet()
        .args(["train", "--data"])
        .arg(&train_bag)
        .arg("--out")
        .arg(&models)
        .args([
            "--steps",
            "3",
            "--batch",
            "2",
            "--horizons",
            "5",
            "--seed",
            "1",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "oracle.safetensors",
        "oracle.json",
        "oracle.log.jsonl",
        "oracle.loss.png",
        "defnet_k5.safetensors",
        "defnet_k5.json",
    ] {
        assert!(models.join(f).is_file(), "{f} missing");
    }
    let log = std::fs::read_to_string(models.join("defnet_k5.log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3);

    // Evaluate on a small dataset with ground truth (its test split, or every bag).
    let data = dir.path().join("data");
    write_dataset(&TINY, 77, 2, &data, || {}).unwrap();
    let eval_on = data.join("seq_0000");
    let json = dir.path().join("eval.json");
    let viz = dir.path().join("viz");
    let out = run_ok(
        defnet()
            .args(["eval", "--data"])
            .arg(&eval_on)
            .arg("--weights")
            .arg(&models)
            .arg("--json")
            .arg(&json)
            .arg("--viz")
            .arg(&viz),
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("| defnet |") && text.contains("| copy_last |"),
        "{text}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let table = &doc["table"];
    // Per-scene AbsRel beside the table: one scene here.
    assert!(doc["scenes"]["metric/k5/defnet"]["seq_0000"]
        .as_f64()
        .is_some_and(f64::is_finite));
    for scale in ["median", "metric"] {
        for method in ["defnet", "copy_last", "oracle", "cv_warp"] {
            let m = &table[scale]["k5"][method];
            for key in ["a1", "a2", "a3", "abs_rel", "sq_rel", "rmse", "rmse_log"] {
                assert!(
                    m[key].as_f64().is_some_and(f64::is_finite),
                    "{scale}/{method}/{key}: {table}"
                );
            }
        }
    }
    assert!(
        std::fs::read_dir(&viz).unwrap().count() > 0,
        "no PNG strips"
    );
    // The Oracle on the current frame (k0) and the ground-truth headroom rows are there.
    assert!(table["metric"]["k0"]["oracle"]["abs_rel"]
        .as_f64()
        .is_some_and(f64::is_finite));
    // Copying the true depth of frame t is exact at k = 0 and not at k = 5.
    let gt_copy = table["metric"]["k5"]["ref_gt_copy_last"]["abs_rel"]
        .as_f64()
        .unwrap();
    assert!(gt_copy > 0.0 && gt_copy.is_finite(), "{gt_copy}");
    assert!(doc["planner"]["k5/defnet"]["forecasts"].as_u64().unwrap() > 0);
    // The planner's view says which corridor it used: the default one here.
    assert_eq!(doc["corridor"]["min_obstacle_height_m"], 0.3);
    assert_eq!(doc["corridor"]["min_pixels"], 4);
}

/// The shipped default weights beat Copy-Last on the bundled drive at both horizons, in
/// metric and in median scale (one evaluation pass over `bags/sample`, which the shipped
/// weights never trained on: scene seed 0 is not in their dataset).
#[test]
fn shipped_weights_beat_copy_last_on_the_bundled_drive() {
    let root = common::repo();
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    run_ok(
        defnet()
            .args(["eval", "--data"])
            .arg(root.join("bags/sample"))
            .arg("--weights")
            .arg(root.join("models"))
            .arg("--json")
            .arg(&json),
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // The table says which sky thresholds it was made with: the files' own.
    assert_eq!(
        doc["sky_thresholds"],
        serde_json::json!({"oracle": 2.5, "defnet_k5": 3.0, "defnet_k10": 4.0})
    );
    for scale in ["metric", "median"] {
        for k in ["k5", "k10"] {
            let get = |m: &str| doc["table"][scale][k][m]["abs_rel"].as_f64().unwrap();
            let (defnet, copy) = (get("defnet"), get("copy_last"));
            assert!(
                defnet < copy,
                "{scale} {k}: DeFNet {defnet} vs Copy-Last {copy}"
            );
        }
    }
}

#[test]
fn streaming_forecaster_equals_full_window_recompute() {
    use defnet_model::forecaster::{Forecaster, Precision};
    tch::manual_seed(5);
    let cfg = ModelConfig::tiny(0);
    let mut f = Forecaster::untrained(&cfg, &[5, 10], tch::Device::Cpu, Precision::F32).unwrap();
    let frames: Vec<(Tensor, Tensor)> = (0..13)
        .map(|_| {
            (
                Tensor::rand([3, 64, 128], (Kind::Float, tch::Device::Cpu)),
                Tensor::randn([2, 64, 128], (Kind::Float, tch::Device::Cpu)),
            )
        })
        .collect();
    let mut last = Vec::new();
    for (i, (img, flow)) in frames.iter().enumerate() {
        last = f.push(img, flow);
        // The first complete window (10 frames) is at index 9.
        assert_eq!(last.len(), if i >= 9 { 2 } else { 0 }, "frame {i}");
    }
    let window: Vec<(Tensor, Tensor)> = [3usize, 6, 9, 12]
        .iter()
        .map(|&j| (frames[j].0.shallow_clone(), frames[j].1.shallow_clone()))
        .collect();
    let full = f.forecast_window(&window);
    for (a, b) in last.iter().zip(&full) {
        assert_eq!(a.k, b.k);
        assert_eq!(a.depth.size(), vec![64, 128]);
        let diff = (&a.depth - &b.depth).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "k={}: {diff}", a.k);
    }
    f.reset();
    assert!(f.push(&frames[0].0, &frames[0].1).is_empty());
    assert!(Forecaster::untrained(&cfg, &[5], tch::Device::Cpu, Precision::F16).is_err());
}

#[test]
fn shipped_weights_forecast_the_bundled_drive() {
    use defnet_model::data::{load_sequence, DepthLabels};
    use defnet_model::forecaster::{Forecaster, Precision};
    // The odometry set and the learned-pose set.
    use defnet_model::weights::WeightSet;
    for models in [
        WeightSet::Builtin,
        WeightSet::Folder(common::repo().join("models/learned")),
    ] {
        let mut f = Forecaster::load(&models, &[5, 10], tch::Device::Cpu, Precision::F32).unwrap();
        let seq = load_sequence(
            &common::repo().join("bags/sample"),
            &f.config,
            DepthLabels::Never,
        )
        .unwrap();
        let mut forecasts = 0;
        for frame in &seq.frames[..16] {
            for out in f.push(&frame.image, &frame.flow) {
                let (lo, hi) = (
                    out.depth.min().double_value(&[]),
                    out.depth.max().double_value(&[]),
                );
                assert!(
                    lo >= 0.09 && hi <= 100.1 && lo < hi,
                    "{}, k={}: depth range {lo}..{hi}",
                    models,
                    out.k
                );
                forecasts += 1;
            }
        }
        assert_eq!(forecasts, 2 * (16 - 9));
    }
}

#[test]
fn shipped_learned_pose_net_follows_the_bundled_drives_odometry() {
    let check = defnet_model::eval::pose_check(
        &common::repo().join("bags/sample"),
        "test",
        &common::repo()
            .join("models/learned/oracle.safetensors")
            .into(),
    )
    .unwrap()
    .expect("the bundled drive has /tf");
    // Measured: cosine 0.999, spread 0.05 here (0.995 and 0.09 on the test split; the set
    // before the mirrored drives 0.997 and 0.09 here, the one before it 0.997 and 0.32); the
    // paper's image-only pose net spread 0.41 on an earlier test split.
    assert!(check.pairs > 40, "{check:?}");
    assert!(check.direction_cos > 0.95, "{check:?}");
    assert!(check.scale_spread < 0.2, "{check:?}");
}

#[test]
fn bf16_forecasts_match_f32_on_the_cpu() {
    use defnet_model::forecaster::{Forecaster, Precision};
    // Shipped weights and synthetic inputs: nothing depends on the global RNG, which tests
    // running in parallel share.
    let models = defnet_model::weights::WeightSet::Builtin;
    let run = |precision| {
        let mut f = Forecaster::load(&models, &[5], tch::Device::Cpu, precision).unwrap();
        let mut out = Vec::new();
        for i in 0..10 {
            let img = ((Tensor::arange(3 * 64 * 128, (Kind::Float, tch::Device::Cpu))
                * (0.01 + 0.001 * i as f64))
                .sin()
                + 1.0)
                / 2.0;
            let flow =
                Tensor::ones([2, 64, 128], (Kind::Float, tch::Device::Cpu)) * (0.5 * i as f64);
            out = f.push(&img.view([3, 64, 128]), &flow);
        }
        out.remove(0).depth
    };
    let (a, b) = (run(Precision::F32), run(Precision::Bf16));
    assert_eq!(b.kind(), Kind::Float);
    let rel = ((&a - &b).abs() / &a).mean(Kind::Float).double_value(&[]);
    assert!(rel < 0.05, "bf16 differs from f32 by {rel} on average");
}

#[test]
fn depth_to_logit_inverts_logit_to_depth() {
    use defnet_model::nets::logit_to_depth;
    use defnet_model::train::depth_to_logit;
    for d in [0.5, 10.0, 60.0] {
        let logit = depth_to_logit(d, 0.1, 100.0);
        let back =
            logit_to_depth(&Tensor::from_slice(&[logit as f32]), 0.1, 100.0).double_value(&[0]);
        assert!((back - d).abs() / d < 1e-4, "{d} m -> {logit} -> {back} m");
    }
}

#[test]
fn unit_scale_removes_the_scale_of_each_image() {
    use defnet_model::train::unit_scale;
    tch::manual_seed(9);
    let d = Tensor::rand([2, 1, 8, 16], (Kind::Float, tch::Device::Cpu)) * 20.0 + 1.0;
    let scaled = Tensor::cat(&[d.narrow(0, 0, 1) * 3.0, d.narrow(0, 1, 1) * 0.01], 0);
    let (a, b) = (unit_scale(&d), unit_scale(&scaled));
    assert!((&a - &b).abs().max().double_value(&[]) < 1e-4);
    let log_mean = a.log().view([2, -1]).mean_dim(1, false, Kind::Float);
    assert!(log_mean.abs().max().double_value(&[]) < 1e-5);
    // No gradient along the overall scale: d/ds L(unit_scale(s * d)) = 0 at s = 1.
    let s = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
    let loss = (unit_scale(&(&d * &s)) - 0.5).square().sum(Kind::Float);
    loss.backward();
    assert!(s.grad().abs().double_value(&[0]) < 1e-3, "{:?}", s.grad());
}

/// A drive with /tf (`full`) and the same drive without /tf and depth (`no_tf`), in `dir`.
fn drive_with_and_without_tf(dir: &Path, seed: u64) -> (std::path::PathBuf, std::path::PathBuf) {
    let full = dir.join("full");
    write_sequence(&TINY, seed, &full, || {}).unwrap();
    let bag = dir.join("no_tf");
    without(&full, &bag, &[topics::DEPTH_GT, topics::TF]);
    (full, bag)
}

/// `defnet train --stage forecast --horizons 5 --batch 2 --steps 1` on `data`, with the Oracle
/// in `out` and the forecaster written there.
fn train_forecast(data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    defnet()
        .args([
            "train",
            "--stage",
            "forecast",
            "--horizons",
            "5",
            "--batch",
            "2",
        ])
        .args(["--steps", "1"])
        .args(extra)
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// `defnet train --stage oracle --batch 2` on `data` into `out`: (succeeded, stderr).
fn train_oracle(data: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let o = defnet()
        .args(["train", "--stage", "oracle", "--batch", "2", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// (loss, photometric term) of the first step in the Oracle's training log in `dir`.
fn first_step(dir: &Path) -> (f64, f64) {
    let log = std::fs::read_to_string(dir.join("oracle.log.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    (
        line["loss"].as_f64().unwrap(),
        line["photometric"].as_f64().unwrap(),
    )
}

/// The JSON saved beside the Oracle in `dir`.
fn oracle_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("oracle.json")).unwrap()).unwrap()
}

fn forecaster_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("defnet_k5.json")).unwrap()).unwrap()
}

#[test]
fn drives_without_odometry_train_with_learned_poses() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bag) = drive_with_and_without_tf(dir.path(), 5);
    // Odometry asked for explicitly: a clear error naming the bag and the way out.
    let (ok, err) = train_oracle(
        &bag,
        &dir.path().join("odo"),
        &["--steps", "2", "--pose-source", "odometry"],
    );
    assert!(!ok);
    assert!(
        err.contains("no_tf") && err.contains("--pose-source learned"),
        "{err}"
    );
    // By default the missing /tf selects the learned pose net.
    let models = dir.path().join("auto");
    let (ok, err) = train_oracle(&bag, &models, &["--steps", "2"]);
    assert!(ok, "{err}");
    let json = oracle_json(&models);
    assert_eq!(json["options"]["pose_source"], "learned", "{json}");
}

#[test]
fn fine_tuning_starts_from_the_init_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 6);
    let weights = |dir: &Path| -> std::collections::HashMap<String, Tensor> {
        Tensor::read_safetensors(dir.join("oracle.safetensors"))
            .unwrap()
            .into_iter()
            .collect()
    };
    // The odometry Oracle a user starts from (the shipped one, in life).
    let base = dir.path().join("base");
    let (ok, err) = train_oracle(&full, &base, &["--steps", "2", "--pose-source", "odometry"]);
    assert!(ok, "{err}");
    let init = base.join("oracle.safetensors");
    let init_arg = init.to_str().unwrap();
    let base_w = weights(&base);

    // Fine-tuned on the drive without /tf, with learned poses, by a step too small to
    // matter: the depth net is the initial one (a fresh one would differ by whole units),
    // and the pose net is new.
    let tuned = dir.path().join("tuned");
    let (ok, err) = train_oracle(
        &bag,
        &tuned,
        &["--steps", "1", "--lr", "1e-9", "--init", init_arg],
    );
    assert!(ok, "{err}");
    let tuned_w = weights(&tuned);
    for (name, t) in &base_w {
        let d = (t - &tuned_w[name]).abs().max().double_value(&[]);
        assert!(d < 1e-6, "{name} is not the initial weight: off by {d}");
    }
    assert!(tuned_w.keys().any(|n| n.starts_with("pose.")));
    let json = oracle_json(&tuned);
    assert_eq!(json["options"]["pose_source"], "learned", "{json}");
    assert_eq!(json["options"]["init"], init_arg, "{json}");
    assert_eq!(json["options"]["lr"], 1e-9, "{json}");

    // A missing init file is a clear error naming it.
    let missing = dir.path().join("missing.safetensors");
    let (ok, err) = train_oracle(
        &bag,
        &dir.path().join("bad"),
        &["--steps", "1", "--init", missing.to_str().unwrap()],
    );
    assert!(!ok && err.contains("missing.safetensors"), "{err}");
}

#[test]
fn a_wide_baseline_and_the_out_of_view_mask_change_the_photometric_term() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 7);
    let first_photometric = |out: &Path| first_step(out).1;
    // The same seed draws the same first batch: the wide term adds its own error to it.
    let odometry = ["--steps", "1", "--seed", "3", "--pose-source", "odometry"];
    let base = dir.path().join("base");
    let (ok, err) = train_oracle(&full, &base, &odometry);
    assert!(ok, "{err}");
    let wide = dir.path().join("wide");
    let (ok, err) = train_oracle(
        &full,
        &wide,
        &[&odometry[..], &["--wide-baseline", "3"]].concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&wide)["options"]["wide_baseline"], 3);
    let (b, w) = (first_photometric(&base), first_photometric(&wide));
    assert!(
        b > 0.0 && w > 1.2 * b,
        "photometric without {b}, with the wide term {w}"
    );
    // Driving forward, the next frame loses the image's edges: with the mask those samples
    // no longer score against the border-padded edge, so the first batch's term changes.
    let masked = dir.path().join("masked");
    let (ok, err) = train_oracle(
        &full,
        &masked,
        &[&odometry[..], &["--mask-out-of-view"]].concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&masked)["options"]["mask_out_of_view"], true);
    assert_eq!(oracle_json(&base)["options"]["mask_out_of_view"], false);
    let m = first_photometric(&masked);
    assert!(
        m > 0.0 && (m - b).abs() > 1e-6 * b,
        "without {b}, masked {m}"
    );
    // Learned poses (the drive without /tf): the wide poses chain the pose net's, and the
    // wide term adds its error to the same first batch.
    let learned = ["--steps", "1", "--seed", "3"];
    let lbase = dir.path().join("learned_base");
    let (ok, err) = train_oracle(&bag, &lbase, &learned);
    assert!(ok, "{err}");
    let lwide = dir.path().join("learned_wide");
    let (ok, err) = train_oracle(
        &bag,
        &lwide,
        &[&learned[..], &["--wide-baseline", "3"]].concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&lwide)["options"]["pose_source"], "learned");
    let (b, w) = (first_photometric(&lbase), first_photometric(&lwide));
    assert!(
        b > 0.0 && w > 1.2 * b,
        "learned poses: photometric without {b}, with the wide term {w}"
    );
}

/// Oracle runs that label sky: odometry poses, a fixed seed, a baseline wide enough to
/// travel the labels' metre.
const SKY_RUN: [&str; 6] = [
    "--seed",
    "3",
    "--pose-source",
    "odometry",
    "--wide-baseline",
    "3",
];

#[test]
fn the_sky_prior_adds_to_the_loss_and_leaves_the_photometric_term() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 7);
    // The same seed draws the same first batch; from scratch the sky starts near, above
    // the far end, so the prior has something to push.
    let args = [&["--steps", "1"][..], &SKY_RUN].concat();
    let base = dir.path().join("base");
    let (ok, err) = train_oracle(&full, &base, &args);
    assert!(ok, "{err}");
    let sky = dir.path().join("sky");
    let (ok, err) = train_oracle(&full, &sky, &[&args[..], &["--sky-prior", "0.1"]].concat());
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&sky)["options"]["sky_prior"], 0.1);
    assert_eq!(oracle_json(&base)["options"]["sky_prior"], 0.0);
    let ((lb, pb), (ls, ps)) = (first_step(&base), first_step(&sky));
    assert!(
        (pb - ps).abs() <= 1e-9 * pb,
        "photometric {pb} against {ps}"
    );
    assert!(ls > lb + 1e-3, "loss without {lb}, with the sky prior {ls}");
    let (ok, err) = train_oracle(
        &bag,
        &dir.path().join("learned"),
        &["--steps", "1", "--sky-prior", "0.1"],
    );
    assert!(!ok && err.contains("sky_prior"), "{err}");
}

#[test]
fn the_road_bound_adds_to_the_loss_and_leaves_the_photometric_term() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 7);
    // The same seed draws the same first batch, so the photometric term is equal and the
    // loss is higher by what the bound adds: (loss without, loss with).
    let with_and_without = |data: &Path, tag: &str, args: &[&str]| -> (f64, f64) {
        let base = dir.path().join(format!("{tag}_base"));
        let (ok, err) = train_oracle(data, &base, args);
        assert!(ok, "{err}");
        let bound = dir.path().join(format!("{tag}_bound"));
        let (ok, err) = train_oracle(data, &bound, &[args, &["--road-bound", "1"]].concat());
        assert!(ok, "{err}");
        assert_eq!(oracle_json(&bound)["options"]["road_bound"], 1.0);
        assert_eq!(oracle_json(&base)["options"]["road_bound"], 0.0);
        assert_eq!(oracle_json(&bound)["options"]["pose_source"], tag);
        let ((lb, pb), (lr, pr)) = (first_step(&base), first_step(&bound));
        assert!(
            (pb - pr).abs() <= 1e-9 * pb,
            "{tag}: photometric {pb} against {pr}"
        );
        (lb, lr)
    };
    // From scratch the depth starts at the prior, beyond the road a few metres ahead in the
    // bottom rows, so the bound has something to pull.
    let (lb, lr) = with_and_without(
        &full,
        "odometry",
        &["--steps", "1", "--seed", "3", "--pose-source", "odometry"],
    );
    assert!(
        lr > lb + 1e-3,
        "loss without {lb}, with the road bound {lr}"
    );
    // Learned poses (the drive without /tf): the plane takes its scale from each image's
    // bottom rows, so only the depth beyond the road's shape pays, and less.
    let (lb, lr) = with_and_without(&bag, "learned", &["--steps", "1", "--seed", "3"]);
    assert!(
        lr > lb + 1e-6,
        "learned poses: loss without {lb}, with the road bound {lr}"
    );
}

#[test]
fn self_distillation_pulls_the_oracle_towards_its_init_averaged_over_the_mirror() {
    let dir = tempfile::tempdir().unwrap();
    let (full, _) = drive_with_and_without_tf(dir.path(), 8);
    let odometry = ["--pose-source", "odometry"];
    let base = dir.path().join("base");
    let (ok, err) = train_oracle(&full, &base, &[&odometry[..], &["--steps", "2"]].concat());
    assert!(ok, "{err}");
    let init = base.join("oracle.safetensors");
    let from_init = [
        &odometry[..],
        &[
            "--steps",
            "1",
            "--seed",
            "4",
            "--init",
            init.to_str().unwrap(),
        ],
    ]
    .concat();
    // The same seed draws the same first batch: the photometric term is equal, and the
    // loss is higher by the distance to the mirror average (a trained network is not
    // mirror-symmetric, so it is not zero at the start).
    let plain = dir.path().join("plain");
    let (ok, err) = train_oracle(&full, &plain, &from_init);
    assert!(ok, "{err}");
    let distilled = dir.path().join("distilled");
    let (ok, err) = train_oracle(
        &full,
        &distilled,
        &[&from_init[..], &["--self-distill", "1"]].concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&distilled)["options"]["self_distill"], 1.0);
    let ((lp, pp), (ld, pd)) = (first_step(&plain), first_step(&distilled));
    assert!(
        (pp - pd).abs() <= 1e-9 * pp,
        "photometric {pp} against {pd}"
    );
    assert!(
        ld > lp + 1e-6,
        "loss without {lp}, with self-distillation {ld}"
    );
    // Without an init there is no teacher: a clear error, not a silent no-op.
    let (ok, err) = train_oracle(
        &full,
        &dir.path().join("no_init"),
        &[&odometry[..], &["--steps", "1", "--self-distill", "1"]].concat(),
    );
    assert!(
        !ok && err.contains("self_distill") && err.contains("--init"),
        "{err}"
    );
}

#[test]
fn the_sky_head_trains_alone_on_self_supervised_labels_and_leaves_the_depth() {
    let dir = tempfile::tempdir().unwrap();
    let (full, bag) = drive_with_and_without_tf(dir.path(), 7);
    let log_of = |out: &Path, name: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(out.join(format!("{name}.log.jsonl")))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let args = [&["--steps", "2"][..], &SKY_RUN].concat();
    let base = dir.path().join("base");
    let (ok, err) = train_oracle(&full, &base, &args);
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&base)["config"]["sky_head"], false);
    // The head is added after every other variable, so the same seed gives the same depth
    // net and the same first photometric term; the head's loss is there on top.
    let sky = dir.path().join("sky");
    let (ok, err) = train_oracle(&full, &sky, &[&args[..], &["--sky-head", "1"]].concat());
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&sky)["config"]["sky_head"], true);
    let (b, s) = (&log_of(&base, "oracle")[0], &log_of(&sky, "oracle")[0]);
    let pb = b["photometric"].as_f64().unwrap();
    assert!((pb - s["photometric"].as_f64().unwrap()).abs() <= 1e-9 * pb);
    let bce = s["sky_head"].as_f64().unwrap();
    assert!(bce > 0.1 && b["sky_head"].as_f64().unwrap() == 0.0, "{bce}");
    // Only the head trains: every other variable keeps its initial weights.
    let init = sky.join("oracle.safetensors");
    let head_only = dir.path().join("head_only");
    let (ok, err) = train_oracle(
        &full,
        &head_only,
        &[
            &args[..],
            &[
                "--sky-head",
                "1",
                "--sky-head-only",
                "--lr",
                "1e-2",
                "--init",
            ],
            &[init.to_str().unwrap()],
        ]
        .concat(),
    );
    assert!(ok, "{err}");
    let before: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&init)
        .unwrap()
        .into_iter()
        .collect();
    let after = Tensor::read_safetensors(head_only.join("oracle.safetensors")).unwrap();
    assert_eq!(after.len(), before.len());
    let (mut moved, mut kept) = (0, 0);
    for (name, t) in &after {
        let same = t.equal(&before[name]);
        if name
            .split('.')
            .any(|p| p == defnet_model::nets::SKY_HEAD_PATH)
        {
            moved += usize::from(!same);
        } else {
            assert!(same, "{name} changed although only the sky head trains");
            kept += 1;
        }
    }
    assert!(
        moved > 0 && kept > 10,
        "{moved} head tensors moved, {kept} kept"
    );
    // The forecasters inherit the head and train it on frame t+k's labels.
    let forecast = |extra: &[&str]| {
        train_forecast(
            &full,
            &head_only,
            &[&["--pose-source", "odometry"][..], extra].concat(),
        )
    };
    let o = forecast(&["--sky-head", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = &log_of(&head_only, "defnet_k5")[0];
    assert!(f["sky_head"].as_f64().unwrap() > 0.0, "{f}");
    assert_eq!(forecaster_json(&head_only)["config"]["sky_residual"], false);
    // Or they correct the Oracle's sky of frame t with a head of their own.
    let o = forecast(&["--sky-head", "1", "--sky-residual"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(forecaster_json(&head_only)["config"]["sky_residual"], true);
    let f = &log_of(&head_only, "defnet_k5")[0];
    assert!(f["sky_head"].as_f64().unwrap() > 0.0, "{f}");
    // Without training it, a copied head would publish +inf from features it never saw.
    let o = forecast(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("sky_head"), "{err}");
    // Learned poses (the drive without /tf): the camera height puts the travel in metres,
    // so the head trains there too.
    let learned = dir.path().join("learned");
    let (ok, err) = train_oracle(&bag, &learned, &["--steps", "1", "--sky-head", "1"]);
    assert!(ok, "{err}");
    let json = oracle_json(&learned);
    assert_eq!(json["options"]["pose_source"], "learned", "{json}");
    assert_eq!(json["config"]["sky_head"], true, "{json}");
    let l = &log_of(&learned, "oracle")[0];
    assert!(l["sky_head"].as_f64().unwrap() > 0.1, "{l}");
    // Surface labels over the wide baseline: refused without one (they would do nothing),
    // trained with one.
    let evidence = [
        "--steps",
        "1",
        "--sky-head",
        "1",
        "--sky-wide-evidence",
        "0.02",
    ];
    let (ok, err) = train_oracle(&bag, &learned, &evidence);
    assert!(!ok && err.contains("wide_baseline"), "{err}");
    let (ok, err) = train_oracle(
        &bag,
        &learned,
        &[&evidence[..], &["--wide-baseline", "2"]].concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(oracle_json(&learned)["options"]["sky_wide_evidence"], 0.02);
    assert!(log_of(&learned, "oracle")[0]["sky_head"].as_f64().unwrap() > 0.1);
}
