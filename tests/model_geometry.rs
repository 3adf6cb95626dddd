//! The view-synthesis geometry and losses on real renders of the synthetic world: warping with
//! the true depth and pose explains the next frame far better than not warping, and gradients
//! reach depth and pose.

use defnet_model::geometry::inverse_warp;
use defnet_model::losses::{
    photometric_error, pyramid_photometric_loss, transform_from_vec, LossWeights, Views,
};
use defnet_synth::render::Scene;
use defnet_synth::{build_scene, SynthParams};
use nalgebra::Isometry3;
use tch::{Kind, Tensor};

struct Pair {
    target: Tensor,
    source: Tensor,
    depth: Tensor,
    t_source_target: Tensor,
    k: Tensor,
}

fn image(rgb: &[u8], w: i64, h: i64) -> Tensor {
    Tensor::from_slice(rgb)
        .view([h, w, 3])
        .permute([2, 0, 1])
        .unsqueeze(0)
        .to_kind(Kind::Float)
        / 255.0
}

fn matrix(m: &Isometry3<f64>) -> Tensor {
    let h = m.to_homogeneous();
    let v: Vec<f32> = (0..4)
        .flat_map(|r| (0..4).map(move |c| h[(r, c)] as f32))
        .collect();
    Tensor::from_slice(&v).view([1, 4, 4])
}

/// Frames t-1 (source) and t (target) of a moving drive, with the target's true depth and pose.
fn pair() -> Pair {
    let params = SynthParams {
        width: 160,
        height: 80,
        frames: 30,
        ..Default::default()
    };
    let (world, ego, camera) = build_scene(&params, 12);
    let t = (1..30)
        .map(|i| i as f64 * 0.1)
        .find(|&t| ego.speed(t) > 5.0)
        .unwrap();
    let scene = Scene {
        world: &world,
        ego: &ego,
        camera,
    };
    let src = scene.render(&scene.snapshot(t - 0.1));
    let tgt = scene.render(&scene.snapshot(t));
    let (w, h) = (camera.width as i64, camera.height as i64);
    let depth: Vec<f32> = tgt
        .depth
        .iter()
        .map(|d| if d.is_finite() { d.min(1e4) } else { 1e4 })
        .collect();
    // ROS pixel-centre convention: the renderer's principal point minus 0.5.
    let (fx, fy, cx, cy) = (
        camera.fx as f32,
        camera.fy as f32,
        camera.cx as f32 - 0.5,
        camera.cy as f32 - 0.5,
    );
    Pair {
        target: image(&tgt.rgb, w, h),
        source: image(&src.rgb, w, h),
        depth: Tensor::from_slice(&depth).view([1, 1, h, w]),
        t_source_target: matrix(&(src.camera_pose.inverse() * tgt.camera_pose)),
        k: Tensor::from_slice(&[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]).view([1, 3, 3]),
    }
}

#[test]
fn true_depth_and_pose_explain_the_next_frame() {
    let p = pair();
    let w = LossWeights::monodepth2();
    let (warped, valid) = inverse_warp(&p.source, &p.depth, &p.t_source_target, &p.k);
    let n = valid.sum(Kind::Float).double_value(&[]);
    let warp_err = (photometric_error(&warped, &p.target, &w) * &valid)
        .sum(Kind::Float)
        .double_value(&[])
        / n;
    let still_err = (photometric_error(&p.source, &p.target, &w) * &valid)
        .sum(Kind::Float)
        .double_value(&[])
        / n;
    eprintln!("photometric error: warped {warp_err:.4}, unwarped {still_err:.4} over {n} pixels");
    assert!(n > 0.6 * 160.0 * 80.0);
    assert!(
        warp_err < 0.5 * still_err,
        "warped {warp_err} vs unwarped {still_err}"
    );

    // The pyramid loss prefers the true pose to standing still.
    let eye = Tensor::eye(4, (Kind::Float, tch::Device::Cpu)).unsqueeze(0);
    let loss = |t: &Tensor| {
        let sources = [p.source.shallow_clone()];
        let poses = [t.shallow_clone()];
        let views = Views {
            target: &p.target,
            sources: &sources,
            t_source_target: &poses,
            k: &p.k,
        };
        pyramid_photometric_loss(&views, &p.depth, 3, &w, true, false)
            .0
            .double_value(&[])
    };
    let (true_loss, zero_loss) = (loss(&p.t_source_target), loss(&eye));
    eprintln!("pyramid loss: true pose {true_loss:.4}, zero motion {zero_loss:.4}");
    assert!(true_loss < 0.8 * zero_loss);
}

#[test]
fn gradients_reach_depth_and_pose() {
    let p = pair();
    let w = LossWeights::monodepth2();
    let depth = (&p.depth * 1.1).set_requires_grad(true);
    let pose = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0, 0.0, 0.5])
        .view([1, 6])
        .set_requires_grad(true);
    let sources = [p.source.shallow_clone()];
    let poses = [transform_from_vec(&pose)];
    let views = Views {
        target: &p.target,
        sources: &sources,
        t_source_target: &poses,
        k: &p.k,
    };
    let (loss, _) = pyramid_photometric_loss(&views, &depth, 2, &w, false, false);
    loss.backward();
    let gd = depth.grad().abs().sum(Kind::Float).double_value(&[]);
    let gp = pose.grad().abs().sum(Kind::Float).double_value(&[]);
    assert!(gd > 0.0 && gd.is_finite(), "depth gradient {gd}");
    assert!(gp > 0.0 && gp.is_finite(), "pose gradient {gp}");
}
