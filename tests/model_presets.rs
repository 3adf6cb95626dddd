//! The pose network with PCAB, training with learned poses (a few steps), and the paper
//! preset (ResNeXt-50) end to end at a small input size.

mod common;

use common::defnet;
use defnet_bag::{BagReader, MessageFilter};
use defnet_model::config::ModelConfig;
use defnet_model::nets::{normalise, DeFNet, Oracle};
use defnet_model::pose::{Pcab, PoseNet, PoseNetOptions};
use defnet_model::train::{copy_matching, load_checkpoint, pose_widths, PoseSource};
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::topics;
use defnet_synth::{write_sequence, SynthParams};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// The tiny preset's pose net on image pairs only.
fn pose_options(pcab: bool, translation_scale: f64) -> PoseNetOptions {
    PoseNetOptions {
        widths: pose_widths(defnet_model::config::Preset::Tiny),
        pcab,
        translation_scale,
        flow: false,
    }
}

#[test]
fn pcab_reweights_whole_channels() {
    tch::manual_seed(11);
    let vs = nn::VarStore::new(Device::Cpu);
    let pcab = Pcab::new(vs.root() / "pcab", 8);
    let x = Tensor::rand([2, 8, 5, 7], (Kind::Float, Device::Cpu)) + 0.5;
    let y = pcab.forward(&x);
    assert_eq!(y.size(), x.size());
    // X' = w * X with one weight per sample and channel, in (0, 1).
    let ratio = &y / &x;
    let w = ratio.mean_dim([2i64, 3].as_slice(), true, Kind::Float);
    let spread = (&ratio - &w).abs().max().double_value(&[]);
    assert!(spread < 1e-5, "{spread}");
    let (lo, hi) = (w.min().double_value(&[]), w.max().double_value(&[]));
    assert!(lo > 0.0 && hi < 1.0, "{lo} {hi}");
    // Every weight of the block gets a gradient.
    (y * Tensor::rand_like(&x)).sum(Kind::Float).backward();
    for (name, v) in vs.variables() {
        let g = v.grad().abs().sum(Kind::Float).double_value(&[]);
        assert!(g > 0.0, "{name}: zero gradient");
    }
}

#[test]
fn pose_net_starts_near_identity_and_learns_a_known_motion() {
    tch::manual_seed(12);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = PoseNet::new(&vs.root(), pose_options(true, 0.01));
    let a = Tensor::rand([4, 3, 64, 128], (Kind::Float, Device::Cpu));
    let b = a.roll([3i64].as_slice(), [3i64].as_slice());
    let v = net.forward_vec(&a, &b, None);
    assert_eq!(v.size(), [4, 6]);
    let m = v.abs().max().double_value(&[]);
    assert!(m < 0.05, "not small at init: {m}");
    // T is rigid: R^T R = I.
    let t = net.forward(&a, &b, None);
    let r = t.narrow(1, 0, 3).narrow(2, 0, 3);
    let err = (r.transpose(1, 2).matmul(&r) - Tensor::eye(3, (Kind::Float, Device::Cpu)))
        .abs()
        .max()
        .double_value(&[]);
    assert!(err < 1e-5);
    // Gradients reach every parameter, PCAB included, and a target pose is fitted.
    let target = Tensor::from_slice(&[0.0f32, 0.01, 0.0, 0.0, 0.0, 0.5]).view([1, 6]);
    let mut opt = nn::Adam::default().build(&vs, 1e-3).unwrap();
    let first = (net.forward_vec(&a, &b, None) - &target)
        .abs()
        .mean(Kind::Float)
        .double_value(&[]);
    for _ in 0..60 {
        let loss = (net.forward_vec(&a, &b, None) - &target)
            .abs()
            .mean(Kind::Float);
        opt.backward_step(&loss);
    }
    let last = (net.forward_vec(&a, &b, None) - &target)
        .abs()
        .mean(Kind::Float)
        .double_value(&[]);
    assert!(last < first * 0.5, "{first} -> {last}");
    let loss = net.forward_vec(&a, &b, None).square().sum(Kind::Float);
    opt.zero_grad();
    loss.backward();
    for (name, v) in vs.variables() {
        assert!(v.grad().defined(), "{name} has no gradient");
        assert!(
            v.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0,
            "{name}: zero gradient"
        );
    }
    let with: usize = vs.variables().len();
    let vs2 = nn::VarStore::new(Device::Cpu);
    let _ = PoseNet::new(&vs2.root(), pose_options(false, 0.01));
    assert_eq!(
        with - vs2.variables().len(),
        6,
        "PCAB adds Q, K, V convs (weights + biases)"
    );
}

#[test]
fn learned_pose_training_runs_both_stages_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let p = SynthParams {
        width: 64,
        height: 32,
        fps: 10.0,
        frames: 24,
        camera_height: defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
        stops: true,
        traffic: true,
    };
    let bag = dir.path().join("drive");
    write_sequence(&p, 5, &bag, || {}).unwrap();
    let models = dir.path().join("models");
    // The default last: the checks below read its Oracle (each run writes `oracle.*`).
    for extra in [
        &["--no-pcab", "--suffix", "_nopcab"][..],
        &[
            "--no-pose-flow",
            "--pose-translation-scale",
            "0.01",
            "--suffix",
            "_noposeflow",
        ][..],
        &[][..],
    ] {
        let out = defnet()
            .args(["train", "--data"])
            .arg(&bag)
            .arg("--out")
            .arg(&models)
            .args([
                "--steps",
                "2",
                "--batch",
                "2",
                "--horizons",
                "5",
                "--seed",
                "1",
            ])
            .args(["--pose-source", "learned"])
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let set = defnet_model::weights::WeightSet::Folder(models.clone());
    let oracle = load_checkpoint(set.oracle()).unwrap();
    assert_eq!(oracle.options.pose_source, PoseSource::Learned);
    let fc = load_checkpoint(set.forecaster(5)).unwrap();
    assert_eq!(
        fc.options.pose_source,
        PoseSource::Learned,
        "inherited from the Oracle"
    );
    assert!(
        oracle.options.pose_flow,
        "the pose net sees the flow by default"
    );
    let ablation = load_checkpoint(set.file("defnet_k5_noposeflow")).unwrap();
    assert!(!ablation.options.pose_flow, "inherited from its Oracle");
    assert_eq!(ablation.options.pose_translation_scale, 0.01);
    assert_eq!(oracle.options.pose_translation_scale, 1.0);
    let log = std::fs::read_to_string(models.join("oracle.log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    // Evaluation scales learned-pose depth by the camera height in its metric table.
    let json = dir.path().join("eval.json");
    let out = defnet()
        .args(["eval", "--data"])
        .arg(&bag)
        .arg("--weights")
        .arg(&models)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The pose net is checked against the drive's /tf: a cosine and a scale.
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("Learned pose net against /tf"))
        .unwrap_or_else(|| panic!("no pose check in {text}"));
    // Every consecutive frame pair in which /tf moved the camera more than 5 cm is compared
    // (counted here from the bag's own /tf).
    let pairs: usize = line
        .split(" on ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    let mut positions = Vec::new();
    for m in BagReader::open(&bag)
        .unwrap()
        .messages(MessageFilter::all().topics([topics::TF]))
    {
        let tf: TFMessage = m.unwrap().decode().unwrap();
        let t = tf.transforms[0].transform.translation;
        positions.push([t.x, t.y, t.z]);
    }
    let moving = positions
        .windows(2)
        .filter(|w| {
            let d: f64 = (0..3).map(|i| (w[1][i] - w[0][i]).powi(2)).sum();
            d.sqrt() > 0.05
        })
        .count();
    assert!(moving > 0);
    assert_eq!(pairs, moving, "{line}");
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(
        t["table"]["metric"]["k5"]["defnet"]["abs_rel"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "{t}"
    );
}

#[test]
fn paper_preset_runs_end_to_end_and_starts_as_copy_last() {
    tch::manual_seed(13);
    // The paper's widths and ResNeXt-50 at a small input, so the test stays quick.
    let cfg = ModelConfig {
        height: 64,
        width: 128,
        ..ModelConfig::paper(5)
    };
    let ovs = nn::VarStore::new(Device::Cpu);
    let oracle = Oracle::new(&ovs.root(), &cfg);
    let params: i64 = ovs
        .variables()
        .iter()
        .filter(|(n, _)| n.starts_with("rgb_encoder"))
        .map(|(_, v)| v.numel() as i64)
        .sum();
    // torchvision's resnext50_32x4d has 23.0 M parameters without its classifier.
    assert!((22_900_000..23_100_000).contains(&params), "{params}");
    let frames: Vec<Tensor> = (0..4)
        .map(|_| Tensor::rand([1, 3, 64, 128], (Kind::Float, Device::Cpu)))
        .collect();
    let feats: Vec<Vec<Tensor>> = tch::no_grad(|| {
        frames
            .iter()
            .map(|f| oracle.encoder.forward(&normalise(f)))
            .collect()
    });
    let shapes: Vec<Vec<i64>> = feats[0].iter().map(|t| t.size()).collect();
    assert_eq!(
        shapes,
        vec![
            vec![1, 64, 32, 64],
            vec![1, 256, 16, 32],
            vec![1, 512, 8, 16],
            vec![1, 1024, 4, 8],
            vec![1, 2048, 2, 4]
        ]
    );
    let vs = nn::VarStore::new(Device::Cpu);
    let net = DeFNet::new(&vs.root(), &cfg, true);
    assert!(copy_matching(&vs, &ovs) > 0);
    let flows: Vec<Vec<Tensor>> = (0..4)
        .map(|_| {
            net.encode_flow(&(Tensor::randn([1, 2, 64, 128], (Kind::Float, Device::Cpu)) * 3.0))
        })
        .collect();
    let out = tch::no_grad(|| net.forward(&feats, &flows, (&normalise(&frames[3]), None), 64, 128));
    assert_eq!(out.logit.size(), [1, 1, 64, 128]);
    let copy_last = tch::no_grad(|| oracle.forward(&frames[3]));
    let diff = (out.logit - copy_last).abs().max().double_value(&[]);
    assert!(
        diff < 1e-4,
        "paper-preset DeFNet differs from Copy-Last by {diff}"
    );
}

#[test]
fn pose_translation_scale_scales_only_the_translation() {
    let a = Tensor::rand([2, 3, 64, 128], (Kind::Float, Device::Cpu));
    let b = a.roll([2i64].as_slice(), [3i64].as_slice());
    let out = |scale: f64| {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PoseNet::new(&vs.root(), pose_options(true, scale));
        net.forward_vec(&a, &b, None)
    };
    let (small, metric) = (out(0.01), out(1.0));
    let rot = (small.narrow(1, 0, 3) - metric.narrow(1, 0, 3)).abs().max();
    assert_eq!(rot.double_value(&[]), 0.0);
    let ratio = metric.narrow(1, 3, 3) / small.narrow(1, 3, 3);
    let err = (ratio - 100.0).abs().max().double_value(&[]);
    assert!(err < 1e-2, "translation ratio off by {err}");
}
