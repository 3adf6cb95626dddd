//! The self-supervised losses: photometric error (L1 + SSIM), per-pixel minimum reprojection
//! with automasking (monodepth2), edge-aware smoothness, pose consistency, on an image pyramid.
//!
//! The paper's objective is `L = a L_mpe + (1-a) L_ds + l L_sm + g L_pc`. Here the L1 and SSIM
//! terms are combined per pixel before the minimum over sources (as monodepth2 does), with
//! weights `l1` and `ssim`; the paper's setting is `l1 = 0.4, ssim = 0.6`.

use super::geometry::{
    inverse_warp, invert_transform, parameters_from_transform, scale_intrinsics,
    transform_from_parameters, INFINITE_DEPTH,
};
use tch::{Kind, Tensor};

/// Weights of the loss terms.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    pub l1: f64,
    pub ssim: f64,
    pub smoothness: f64,
    pub pose_consistency: f64,
}

impl LossWeights {
    /// The paper's a = 0.4, l = 0.5, g = 0.6.
    pub fn paper() -> Self {
        LossWeights {
            l1: 0.4,
            ssim: 0.6,
            smoothness: 0.5,
            pose_consistency: 0.6,
        }
    }

    /// monodepth2's 0.15 L1 + 0.85 SSIM and smoothness 1e-3: trained much faster than the
    /// paper's weights in the project's early experiments (its smoothness flattens disparity).
    pub fn monodepth2() -> Self {
        LossWeights {
            l1: 0.15,
            ssim: 0.85,
            smoothness: 1e-3,
            pose_consistency: 0.6,
        }
    }
}

/// SSIM index per pixel and channel over 3x3 windows (reflection padded): B x C x H x W.
pub fn ssim(x: &Tensor, y: &Tensor) -> Tensor {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let pool = |t: &Tensor| {
        t.reflection_pad2d([1, 1, 1, 1]).avg_pool2d(
            [3, 3],
            [1, 1],
            [0, 0],
            false,
            true,
            None::<i64>,
        )
    };
    let (mx, my) = (pool(x), pool(y));
    let sx = pool(&(x * x)) - &mx * &mx;
    let sy = pool(&(y * y)) - &my * &my;
    let sxy = pool(&(x * y)) - &mx * &my;
    let n = (&mx * &my * 2.0 + C1) * (sxy * 2.0 + C2);
    let d = (&mx * &mx + &my * &my + C1) * (sx + sy + C2);
    n / d
}

/// Per-pixel photometric error B x 1 x H x W: `l1 |x - y| + ssim (1 - SSIM) / 2`, channel mean.
pub fn photometric_error(pred: &Tensor, target: &Tensor, w: &LossWeights) -> Tensor {
    let l1 = (pred - target)
        .abs()
        .mean_dim([1i64].as_slice(), true, Kind::Float);
    let dssim: Tensor = (1.0 - ssim(pred, target)) / 2.0;
    let dssim = dssim
        .clamp(0.0, 1.0)
        .mean_dim([1i64].as_slice(), true, Kind::Float);
    l1 * w.l1 + dssim * w.ssim
}

/// Added to the reprojection error of a sample that falls outside its source image (or
/// behind its camera): larger than any photometric error (at most `l1 + ssim` = 1), so the
/// minimum takes another source where one sees the pixel.
pub const OUT_OF_VIEW_PENALTY: f64 = 2.0;

/// Per-pixel minimum over sources of the reprojection error (B x 1 x H x W), and with
/// `automask` the mask of pixels where some warped source beats every unwarped source (pixels
/// that move with the camera, or a still camera, are left out: their minimum is the unwarped
/// error, which carries no gradient).
///
/// With `valid` (per warped source, B x 1 x H x W, 1 where the sample lands inside the
/// source image) a sample outside its source does not compete in the minimum: border
/// padding would otherwise score it against the clamped edge column, a colour the depth can
/// match by moving the sample further out. Pixels no source sees are left out of the loss
/// (returned as 0 in the mask, their error as 0 without the automask).
pub fn min_reprojection(
    target: &Tensor,
    warped: &[Tensor],
    sources: &[Tensor],
    w: &LossWeights,
    automask: bool,
    valid: Option<&[Tensor]>,
) -> (Tensor, Tensor) {
    let reproj: Vec<Tensor> = warped
        .iter()
        .enumerate()
        .map(|(i, x)| {
            let e = photometric_error(x, target, w);
            match valid {
                Some(v) => e + (1.0 - &v[i]) * OUT_OF_VIEW_PENALTY,
                None => e,
            }
        })
        .collect();
    let reproj = Tensor::cat(&reproj, 1);
    if !automask {
        let (min, _) = reproj.min_dim(1, true);
        return match valid {
            Some(v) => {
                let seen = Tensor::cat(v, 1)
                    .amax([1i64].as_slice(), true)
                    .to_kind(Kind::Float);
                (min * &seen, seen)
            }
            None => (min, Tensor::ones_like(&reproj.narrow(1, 0, 1))),
        };
    }
    // A tiny offset breaks exact ties in favour of the reprojection, deterministically.
    let identity: Vec<Tensor> = sources
        .iter()
        .map(|x| photometric_error(x, target, w) + 1e-5)
        .collect();
    let combined = Tensor::cat(&[Tensor::cat(&identity, 1), reproj], 1);
    let (min, idx) = combined.min_dim(1, true);
    // A pixel no source sees has its identity error as the minimum (below the penalty).
    let mask = idx.ge(sources.len() as i64).to_kind(Kind::Float);
    (min, mask)
}

/// Edge-aware smoothness of mean-normalised disparity (B x 1 x H x W) against the image.
pub fn smoothness(disp: &Tensor, image: &Tensor) -> Tensor {
    let d = disp / (disp.mean_dim([2i64, 3].as_slice(), true, Kind::Float) + 1e-7);
    let (h, w) = (d.size()[2], d.size()[3]);
    let dx = |t: &Tensor| (t.narrow(3, 0, w - 1) - t.narrow(3, 1, w - 1)).abs();
    let dy = |t: &Tensor| (t.narrow(2, 0, h - 1) - t.narrow(2, 1, h - 1)).abs();
    let ix = dx(image).mean_dim([1i64].as_slice(), true, Kind::Float);
    let iy = dy(image).mean_dim([1i64].as_slice(), true, Kind::Float);
    (dx(&d) * (-ix).exp()).mean(Kind::Float) + (dy(&d) * (-iy).exp()).mean(Kind::Float)
}

/// Pose consistency: under constant velocity the past step `P_{t -> t+k}` equals the inverse
/// of the future step `P_{t+2k -> t+k}`; L1 between their 6-vectors (axis-angle, translation).
/// (The paper writes the difference of the two poses themselves, which would force them equal.)
pub fn pose_consistency(t_past: &Tensor, t_future: &Tensor) -> Tensor {
    let (a1, p1) = parameters_from_transform(t_past);
    let (a2, p2) = parameters_from_transform(&invert_transform(t_future));
    (a1 - a2).abs().mean(Kind::Float) + (p1 - p2).abs().mean(Kind::Float)
}

/// Axis-angle + translation (B x 6) to `T` (B x 4 x 4).
pub fn transform_from_vec(v: &Tensor) -> Tensor {
    transform_from_parameters(&v.narrow(1, 0, 3), &v.narrow(1, 3, 3), false)
}

/// A target view, its source views and the geometry linking them.
pub struct Views<'a> {
    /// B x 3 x H x W, values in [0, 1].
    pub target: &'a Tensor,
    pub sources: &'a [Tensor],
    /// `T_source_target` per source: maps target-camera points into source i's camera.
    pub t_source_target: &'a [Tensor],
    /// Intrinsics of the full-resolution images, B x 3 x 3 (ROS pixel-centre convention).
    pub k: &'a Tensor,
}

/// Photometric loss of the target synthesised from the sources with `depth` (the target's,
/// B x 1 x H x W, metres), averaged over an average-pooled image pyramid (`levels` >= 1; level
/// l at 1/2^l resolution, K rescaled): the widened basin helps optimisation early on.
/// With `mask_out_of_view`, samples outside their source are left out of the minimum
/// ([`min_reprojection`]). Returns (loss, automask of level 0).
pub fn pyramid_photometric_loss(
    views: &Views,
    depth: &Tensor,
    levels: usize,
    w: &LossWeights,
    automask: bool,
    mask_out_of_view: bool,
) -> (Tensor, Tensor) {
    let mut total = Tensor::zeros([], (Kind::Float, views.target.device()));
    let mut mask0 = None;
    let levels = levels.max(1);
    for level in 0..levels {
        let f = 0.5f64.powi(level as i32);
        let s = 1i64 << level;
        let down = |x: &Tensor| {
            if level == 0 {
                x.shallow_clone()
            } else {
                x.avg_pool2d([s, s], [s, s], [0, 0], false, true, None::<i64>)
            }
        };
        let (tgt, dep, kl) = (
            down(views.target),
            down(depth),
            scale_intrinsics(views.k, f),
        );
        let srcs: Vec<Tensor> = views.sources.iter().map(down).collect();
        let (warped, valid): (Vec<Tensor>, Vec<Tensor>) = srcs
            .iter()
            .zip(views.t_source_target)
            .map(|(s, t)| inverse_warp(s, &dep, t, &kl))
            .unzip();
        let valid = mask_out_of_view.then_some(&valid[..]);
        let (min, mask) = min_reprojection(&tgt, &warped, &srcs, w, automask, valid);
        total += min.mean(Kind::Float);
        mask0.get_or_insert(mask);
    }
    let mask = mask0.unwrap_or_else(|| Tensor::ones_like(depth));
    (total / levels as f64, mask)
}

/// The anti-saturation prior: the squared distance of the mean disparity logit from
/// `prior_logit`. With `kept` (B x 1 x H x W, 1 where the photometric automask keeps the
/// pixel) the mean runs over the kept pixels only, so the masked sky (no photometric signal)
/// is not pulled in to balance the mean of the rest.
pub fn logit_prior(logit: &Tensor, prior_logit: f64, kept: Option<&Tensor>) -> Tensor {
    let mean = match kept {
        Some(m) => {
            let m = m.detach();
            (logit * &m).sum(Kind::Float) / (m.sum(Kind::Float) + 1e-6)
        }
        None => logit.mean(Kind::Float),
    };
    (mean - prior_logit).square()
}

/// Pushes the disparity logit of the `label`led pixels (B x 1 x H x W, 1 or 0) at or below
/// `far_logit` (a logit at the far end): the mean of `max(0, logit - far_logit)` over them,
/// 0 where none is labelled. Pixels already far enough feel nothing.
pub fn far_prior(logit: &Tensor, label: &Tensor, far_logit: f64) -> Tensor {
    let label = label.detach();
    ((logit - far_logit).relu() * &label).sum(Kind::Float) / (label.sum(Kind::Float) + 1.0)
}

/// Pulls every pixel nearer than its `bound` (B x 1 x H x W disparity logits; -inf where
/// there is none): the mean over the image of `max(0, bound - logit)`. Pixels already near
/// enough feel nothing.
pub fn near_bound(logit: &Tensor, bound: &Tensor) -> Tensor {
    let bound = bound.detach();
    let gap = (&bound - logit).relu();
    gap.where_self(&bound.isfinite(), &gap.zeros_like())
        .mean(Kind::Float)
}

/// Balanced binary cross-entropy of a sky logit (B x 1 x H x W, positive: sky): the mean of
/// `softplus(-x)` over the `sky` pixels plus the mean of `softplus(x)` over the `surface`
/// pixels (both 1 or 0; pixels in neither are unlabelled, a pixel in both counts twice).
/// Balanced because the surfaces below the horizon outnumber the labelled sky.
pub fn sky_bce(logit: &Tensor, sky: &Tensor, surface: &Tensor) -> Tensor {
    let mean_over = |loss: Tensor, m: &Tensor| {
        let m = m.detach();
        (loss * &m).sum(Kind::Float) / (m.sum(Kind::Float) + 1.0)
    };
    mean_over(logit.neg().softplus(), sky) + mean_over(logit.softplus(), surface)
}

/// How much better the target's `depth` explains `source` than points at infinity do: the
/// photometric error of the source warped at infinity (`T_source_target`'s rotation alone)
/// minus that of the source warped with `depth`, B x 1 x H x W; 0 where the depth's warp
/// leaves the source. Over a wide baseline a textured surface 40 m away moves several pixels
/// and scores high, while the sky (matching itself under any pose) scores about 0, and a
/// pixel the depth explains worse than infinity scores below 0.
pub fn parallax_evidence(
    target: &Tensor,
    source: &Tensor,
    depth: &Tensor,
    t_source_target: &Tensor,
    k: &Tensor,
    w: &LossWeights,
) -> Tensor {
    let (warped, valid) = inverse_warp(source, depth, t_source_target, k);
    let (at_infinity, _) = inverse_warp(
        source,
        &(depth.ones_like() * INFINITE_DEPTH),
        t_source_target,
        k,
    );
    (photometric_error(&at_infinity, target, w) - photometric_error(&warped, target, w)) * valid
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sky_bce_falls_as_the_logit_agrees_with_the_labels_and_ignores_the_rest() {
        // Pixel 0 sky, pixel 1 surface, pixel 2 unlabelled.
        let sky = Tensor::from_slice(&[1f32, 0., 0.]).view([1, 1, 1, 3]);
        let surface = Tensor::from_slice(&[0f32, 1., 0.]).view([1, 1, 1, 3]);
        let at = |v: [f32; 3]| {
            sky_bce(&Tensor::from_slice(&v).view([1, 1, 1, 3]), &sky, &surface).double_value(&[])
        };
        let right = at([4.0, -4.0, 0.0]);
        let wrong = at([-4.0, 4.0, 0.0]);
        assert!(right < 0.02 && wrong > 4.0, "{right} {wrong}");
        // The unlabelled pixel changes nothing.
        assert!((at([4.0, -4.0, 9.0]) - right).abs() < 1e-9);
        // At logit 0 each labelled pixel costs ln 2, halved by the +1 of its mean.
        assert!((at([0.0, 0.0, 0.0]) - 2f64.ln()).abs() < 1e-6);
    }

    #[test]
    fn parallax_evidence_is_high_for_a_near_textured_plane_and_zero_for_the_sky() {
        // fx = 50 px; the source camera sits 1 m to the right: a plane 10 m away moves 5 px.
        let (h, w) = (16i64, 32i64);
        let k = Tensor::from_slice(&[50f32, 0., 15.5, 0., 50., 7.5, 0., 0., 1.]).view([1, 3, 3]);
        let mut t = [0f32; 16];
        for i in 0..4 {
            t[i * 5] = 1.0;
        }
        t[3] = -1.0;
        let t_source_target = Tensor::from_slice(&t).view([1, 4, 4]);
        let texture = |shift: f64| {
            let u = Tensor::arange(w, (Kind::Float, tch::Device::Cpu)).view([1, 1, 1, w]) + shift;
            let v = Tensor::arange(h, (Kind::Float, tch::Device::Cpu)).view([1, 1, h, 1]);
            let a: Tensor = (&u * 0.9 + &v * 0.3).sin() * 0.25 + (&u * 2.1).sin() * 0.2 + 0.5;
            a.expand([1, 3, h, w], false)
        };
        let lw = LossWeights::monodepth2();
        let interior = |e: &Tensor| e.narrow(3, 8, 16).narrow(2, 4, 8);
        // The plane: the source shows the target's texture 5 px further along.
        let (target, source) = (texture(0.0), texture(5.0));
        let plane = Tensor::ones([1, 1, h, w], (Kind::Float, tch::Device::Cpu)) * 10.0;
        let e = parallax_evidence(&target, &source, &plane, &t_source_target, &k, &lw);
        let low = interior(&e).min().double_value(&[]);
        assert!(low > 0.05, "a textured plane 5 px away scores {low}");
        // The sky: the source matches the target unwarped; a far depth scores 0, a depth
        // that places it near scores below 0 (never evidence of a surface).
        let far = plane.ones_like() * 1e5;
        let e = parallax_evidence(&target, &target, &far, &t_source_target, &k, &lw);
        assert!(interior(&e).abs().max().double_value(&[]) < 1e-3);
        let e = parallax_evidence(&target, &target, &plane, &t_source_target, &k, &lw);
        assert!(interior(&e).max().double_value(&[]) < -0.05);
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_one() {
        let x = Tensor::rand([2, 3, 10, 12], (Kind::Float, tch::Device::Cpu));
        let s = ssim(&x, &x);
        assert!((s - 1.0).abs().max().double_value(&[]) < 1e-4);
        let y = Tensor::rand([2, 3, 10, 12], (Kind::Float, tch::Device::Cpu));
        assert!(ssim(&x, &y).mean(Kind::Float).double_value(&[]) < 0.5);
        let e = photometric_error(&x, &x, &LossWeights::monodepth2());
        assert!(e.abs().max().double_value(&[]) < 1e-5);
    }

    #[test]
    fn automask_drops_pixels_a_still_source_already_explains() {
        let target = Tensor::rand([1, 3, 8, 8], (Kind::Float, tch::Device::Cpu));
        let other = Tensor::rand([1, 3, 8, 8], (Kind::Float, tch::Device::Cpu));
        // Source identical to the target (a still camera): the unwarped source wins everywhere.
        let (_, mask) = min_reprojection(
            &target,
            &[other.shallow_clone()],
            &[target.shallow_clone()],
            &LossWeights::monodepth2(),
            true,
            None,
        );
        assert_eq!(mask.sum(Kind::Float).double_value(&[]), 0.0);
        // A warp that reproduces the target beats an unrelated unwarped source everywhere.
        let (min, mask) = min_reprojection(
            &target,
            &[target.shallow_clone()],
            &[other],
            &LossWeights::monodepth2(),
            true,
            None,
        );
        assert_eq!(mask.sum(Kind::Float).double_value(&[]), 64.0);
        assert!(min.max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn samples_outside_their_source_do_not_compete() {
        let opts = (Kind::Float, tch::Device::Cpu);
        let w = LossWeights::monodepth2();
        let target = Tensor::rand([1, 3, 8, 8], opts);
        let other = Tensor::rand([1, 3, 8, 8], opts);
        // Source 0 reproduces the target, but in the left half its samples left the image
        // (what border padding gives); source 1 is unrelated and sees all but the top-left
        // 2x2 corner, which no source sees.
        let v0 = Tensor::ones([1, 1, 8, 8], opts);
        let _ = v0.narrow(3, 0, 4).fill_(0.0);
        let v1 = Tensor::ones([1, 1, 8, 8], opts);
        let _ = v1.narrow(2, 0, 2).narrow(3, 0, 2).fill_(0.0);
        let warped = [target.shallow_clone(), other.shallow_clone()];
        let valid = [v0, v1];
        let (unmasked, _) = min_reprojection(&target, &warped, &[], &w, false, None);
        assert!(unmasked.max().double_value(&[]) < 1e-6);
        let (min, seen) = min_reprojection(&target, &warped, &[], &w, false, Some(&valid));
        assert_eq!(seen.sum(Kind::Float).double_value(&[]), 60.0);
        assert!(min.narrow(3, 4, 4).max().double_value(&[]) < 1e-6);
        let left = min.narrow(2, 2, 6).narrow(3, 0, 4);
        let expected = photometric_error(&other, &target, &w)
            .narrow(2, 2, 6)
            .narrow(3, 0, 4);
        assert!((left - &expected).abs().max().double_value(&[]) < 1e-6);
        assert!(expected.min().double_value(&[]) > 0.0);
        assert_eq!(
            min.narrow(2, 0, 2)
                .narrow(3, 0, 2)
                .abs()
                .sum(Kind::Float)
                .double_value(&[]),
            0.0
        );
        // With the automask the unseen corner falls to the unwarped source: left out.
        let still = [Tensor::rand([1, 3, 8, 8], opts)];
        let (_, mask) = min_reprojection(&target, &warped, &still, &w, true, Some(&valid));
        let corner = mask.narrow(2, 0, 2).narrow(3, 0, 2);
        assert_eq!(corner.sum(Kind::Float).double_value(&[]), 0.0);
        assert_eq!(
            mask.narrow(3, 4, 4).sum(Kind::Float).double_value(&[]),
            32.0
        );
    }

    #[test]
    fn smoothness_is_zero_for_constant_disparity_and_has_gradients() {
        let img = Tensor::rand([1, 3, 8, 8], (Kind::Float, tch::Device::Cpu));
        let flat = Tensor::full([1, 1, 8, 8], 0.3, (Kind::Float, tch::Device::Cpu));
        assert!(smoothness(&flat, &img).double_value(&[]).abs() < 1e-7);
        let disp =
            Tensor::rand([1, 1, 8, 8], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let l = smoothness(&disp, &img);
        l.backward();
        assert!(disp.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    #[test]
    fn pose_consistency_is_zero_under_constant_velocity() {
        let step = Tensor::from_slice(&[0.01f32, -0.02, 0.005, 0.1, 0.0, 1.0]).view([1, 6]);
        let past = transform_from_vec(&step);
        let future = invert_transform(&past);
        assert!(pose_consistency(&past, &future).double_value(&[]) < 1e-6);
        assert!(pose_consistency(&past, &past).double_value(&[]) > 0.1);
    }

    #[test]
    fn masked_logit_prior_ignores_the_dropped_pixels() {
        // Kept half at the prior's logit, dropped half far off: only the mask hides it.
        let logit = Tensor::cat(
            &[
                Tensor::full([1, 1, 4, 4], 0.5, (Kind::Float, tch::Device::Cpu)),
                Tensor::full([1, 1, 4, 4], -6.0, (Kind::Float, tch::Device::Cpu)),
            ],
            3,
        );
        let kept = Tensor::cat(
            &[
                Tensor::ones([1, 1, 4, 4], (Kind::Float, tch::Device::Cpu)),
                Tensor::zeros([1, 1, 4, 4], (Kind::Float, tch::Device::Cpu)),
            ],
            3,
        );
        let masked = logit_prior(&logit, 0.5, Some(&kept)).double_value(&[]);
        let plain = logit_prior(&logit, 0.5, None).double_value(&[]);
        assert!(masked < 1e-9, "masked prior {masked}");
        assert!(
            (plain - 3.25f64.powi(2)).abs() < 1e-4,
            "plain prior {plain}"
        );
    }

    #[test]
    fn far_prior_pulls_only_labelled_pixels_nearer_than_the_far_end() {
        let logit = Tensor::from_slice(&[2.0f32, -3.0, 2.0, 0.5])
            .view([1, 1, 2, 2])
            .set_requires_grad(true);
        let label = Tensor::from_slice(&[1.0f32, 1.0, 0.0, 1.0]).view([1, 1, 2, 2]);
        let l = far_prior(&logit, &label, -1.0);
        // (3 + 0 + 1.5) over 3 labelled pixels, plus 1 in the denominator.
        assert!((l.double_value(&[]) - 4.5 / 4.0).abs() < 1e-6);
        l.backward();
        let g: Vec<f32> = logit.grad().view([-1]).try_into().unwrap();
        assert_eq!(g, vec![0.25, 0.0, 0.0, 0.25]);
        let none = far_prior(&logit, &label.zeros_like(), -1.0);
        assert_eq!(none.double_value(&[]), 0.0);
    }

    #[test]
    fn near_bound_pulls_only_pixels_beyond_their_bound() {
        let logit = Tensor::from_slice(&[2.0f32, -3.0, 0.0, -1.0])
            .view([1, 1, 2, 2])
            .set_requires_grad(true);
        let bound = Tensor::from_slice(&[1.0f32, -1.0, f32::NEG_INFINITY, 0.5]).view([1, 1, 2, 2]);
        let l = near_bound(&logit, &bound);
        // Pixel 0 is nearer than its bound, pixel 2 has none: (0 + 2 + 0 + 1.5) / 4.
        assert!((l.double_value(&[]) - 3.5 / 4.0).abs() < 1e-6);
        l.backward();
        let g: Vec<f32> = logit.grad().view([-1]).try_into().unwrap();
        assert_eq!(g, vec![0.0, -0.25, 0.0, -0.25]);
    }
}
