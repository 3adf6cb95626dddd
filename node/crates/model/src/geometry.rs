//! Batched camera geometry on tensors (f32). Conventions: camera frame x right, y down,
//! z forward; pixel coordinates in ROS's convention (pixel (u, v) has its centre at (u, v));
//! `T_a_b` (a 4x4 tensor) maps points from frame b to frame a; depth in metres along z.

use tch::{Kind, Tensor};

/// Smallest angle treated as non-zero by the axis-angle maps, radians.
const SMALL_ANGLE: f64 = 1e-6;

/// Skew-symmetric matrices `[v]x` of vectors `v`: B x 3 -> B x 3 x 3.
pub fn skew(v: &Tensor) -> Tensor {
    let (x, y, z) = (v.select(1, 0), v.select(1, 1), v.select(1, 2));
    let o = x.zeros_like();
    Tensor::stack(&[&o, &(-&z), &y, &z, &o, &(-&x), &(-&y), &x, &o], 1).view([-1, 3, 3])
}

/// Rotation matrices from axis-angle vectors (Rodrigues): B x 3 -> B x 3 x 3.
pub fn axis_angle_to_matrix(aa: &Tensor) -> Tensor {
    let theta = aa.norm_scalaropt_dim(2, [1], true).clamp_min(SMALL_ANGLE); // B x 1
    let k = skew(&(aa / &theta));
    let (s, c) = (theta.sin().unsqueeze(-1), theta.cos().unsqueeze(-1));
    let eye = Tensor::eye(3, (aa.kind(), aa.device())).unsqueeze(0);
    eye + &k * s + k.matmul(&k) * (1.0 - c)
}

/// Axis-angle vectors of rotation matrices (the log map): B x 3 x 3 -> B x 3. Angles in [0, pi).
pub fn matrix_to_axis_angle(r: &Tensor) -> Tensor {
    let trace = r
        .diagonal(0, 1, 2)
        .sum_dim_intlist([1i64].as_slice(), false, r.kind());
    let cos = ((trace - 1.0) / 2.0).clamp(-1.0 + 1e-7, 1.0 - 1e-7);
    let theta = cos.acos().unsqueeze(1); // B x 1
    let at = |i: i64, j: i64| r.select(1, i).select(1, j);
    let vee = Tensor::stack(
        &[
            at(2, 1) - at(1, 2),
            at(0, 2) - at(2, 0),
            at(1, 0) - at(0, 1),
        ],
        1,
    );
    // theta / (2 sin theta), with its series near 0.
    let small = theta.lt(1e-4);
    let series: Tensor = 0.5 + theta.square() / 12.0;
    let factor = series.where_self(&small, &(&theta / (2.0 * theta.sin())));
    vee * factor
}

/// 4x4 transforms `[R t; 0 1]` from axis-angle and translation (B x 3 each); with `invert`,
/// the inverse transform `[R^T, -R^T t]` (monodepth2's `transformation_from_parameters`).
pub fn transform_from_parameters(aa: &Tensor, t: &Tensor, invert: bool) -> Tensor {
    let r = axis_angle_to_matrix(aa);
    let (r, t) = if invert {
        let rt = r.transpose(1, 2);
        let t = -rt.matmul(&t.unsqueeze(-1));
        (rt, t)
    } else {
        (r, t.unsqueeze(-1))
    };
    let top = Tensor::cat(&[r, t], 2); // B x 3 x 4
    let bottom = Tensor::from_slice(&[0f32, 0.0, 0.0, 1.0])
        .to_kind(aa.kind())
        .to_device(aa.device())
        .view([1, 1, 4])
        .expand([aa.size()[0], 1, 4], true);
    Tensor::cat(&[top, bottom], 1)
}

/// Axis-angle and translation of 4x4 transforms: B x 4 x 4 -> (B x 3, B x 3).
pub fn parameters_from_transform(t: &Tensor) -> (Tensor, Tensor) {
    let r = t.narrow(1, 0, 3).narrow(2, 0, 3);
    (matrix_to_axis_angle(&r), t.narrow(1, 0, 3).select(2, 3))
}

/// Inverse of rigid 4x4 transforms.
pub fn invert_transform(t: &Tensor) -> Tensor {
    let r = t.narrow(1, 0, 3).narrow(2, 0, 3).transpose(1, 2);
    let p = t.narrow(1, 0, 3).narrow(2, 3, 1);
    let top = Tensor::cat(&[r.shallow_clone(), -r.matmul(&p)], 2);
    Tensor::cat(&[top, t.narrow(1, 3, 1)], 1)
}

/// Intrinsics of an image resized by `factor` (e.g. 0.5): focal lengths and principal point
/// scale, the latter in ROS's pixel-centre convention (`c' = (c + 0.5) * factor - 0.5`).
pub fn scale_intrinsics(k: &Tensor, factor: f64) -> Tensor {
    let s = Tensor::from_slice(&[
        factor as f32,
        1.0,
        factor as f32,
        1.0,
        factor as f32,
        factor as f32,
        1.0,
        1.0,
        1.0,
    ])
    .to_kind(k.kind())
    .to_device(k.device())
    .view([1, 3, 3]);
    let o = (factor - 1.0) * 0.5;
    let offset = Tensor::from_slice(&[0f32, 0.0, o as f32, 0.0, 0.0, o as f32, 0.0, 0.0, 0.0])
        .to_kind(k.kind())
        .to_device(k.device())
        .view([1, 3, 3]);
    k * s + offset
}

/// Homogeneous pixel grid (u, v, 1) for an H x W image: 3 x (H W), row-major.
fn pixel_grid(h: i64, w: i64, kind: Kind, device: tch::Device) -> Tensor {
    let u = Tensor::arange(w, (kind, device))
        .view([1, w])
        .expand([h, w], true);
    let v = Tensor::arange(h, (kind, device))
        .view([h, 1])
        .expand([h, w], true);
    Tensor::stack(
        &[
            u.reshape([-1]),
            v.reshape([-1]),
            Tensor::ones([h * w], (kind, device)),
        ],
        0,
    )
}

/// Camera-frame points of every pixel at its depth, homogeneous: depth B x 1 x H x W and
/// `inv_k` B x 3 x 3 -> B x 4 x (H W).
pub fn backproject(depth: &Tensor, inv_k: &Tensor) -> Tensor {
    let (b, h, w) = (depth.size()[0], depth.size()[2], depth.size()[3]);
    let pix = pixel_grid(h, w, depth.kind(), depth.device()).unsqueeze(0);
    let rays = inv_k.matmul(&pix); // B x 3 x HW
    let points = rays * depth.view([b, 1, h * w]);
    Tensor::cat(
        &[
            points,
            Tensor::ones([b, 1, h * w], (depth.kind(), depth.device())),
        ],
        1,
    )
}

/// Projects homogeneous points (B x 4 x N, in a frame b) through `T_a_b` and K into an H x W
/// image of camera a. Returns the sampling grid for `grid_sampler` (B x H x W x 2, normalised
/// with `align_corners = false`) and the depth of the points in camera a (B x 1 x H x W).
pub fn project(points: &Tensor, k: &Tensor, t_a_b: &Tensor, h: i64, w: i64) -> (Tensor, Tensor) {
    let b = points.size()[0];
    let cam = t_a_b.matmul(points).narrow(1, 0, 3); // B x 3 x N
    let pix = k.matmul(&cam);
    let z = pix.narrow(1, 2, 1);
    let uv = pix.narrow(1, 0, 2) / z.clamp_min(1e-6);
    let u = (uv.select(1, 0) * 2.0 + 1.0) / w as f64 - 1.0;
    let v = (uv.select(1, 1) * 2.0 + 1.0) / h as f64 - 1.0;
    let grid = Tensor::stack(&[u, v], 2).view([b, h, w, 2]);
    (grid, cam.narrow(1, 2, 1).view([b, 1, h, w]))
}

/// Synthesises the target view from a source image: for each target pixel, back-project with
/// the target depth, move into the source camera with `T_source_target`, sample the source
/// bilinearly. Returns the warped image and a mask of target pixels that land inside the source
/// image in front of its camera.
pub fn inverse_warp(
    source: &Tensor,
    target_depth: &Tensor,
    t_source_target: &Tensor,
    k: &Tensor,
) -> (Tensor, Tensor) {
    let (h, w) = (source.size()[2], source.size()[3]);
    let points = backproject(target_depth, &k.inverse());
    let (grid, z) = project(&points, k, t_source_target, h, w);
    // grid_sampler modes: bilinear (0), border padding (1).
    let warped = source.grid_sampler(&grid, 0, 1, false);
    let inside = grid.abs().le(1.0).all_dim(3, false).unsqueeze(1);
    let valid = inside.logical_and(&z.gt(1e-3)).to_kind(source.kind());
    (warped, valid)
}

/// The optical flow a static scene would show: where each target pixel (at its depth) lands
/// in a second camera `T_other_target`, minus where it is. Depth B x 1 x H x W (metres or any
/// unit shared with the translation), K B x 3 x 3; returns B x 2 x H x W pixels, the project's
/// flow convention (on the target's grid, pointing into the other frame).
pub fn rigid_flow(target_depth: &Tensor, t_other_target: &Tensor, k: &Tensor) -> Tensor {
    let (b, h, w) = (
        target_depth.size()[0],
        target_depth.size()[2],
        target_depth.size()[3],
    );
    let points = backproject(target_depth, &k.inverse());
    let cam = t_other_target.matmul(&points).narrow(1, 0, 3);
    let pix = k.matmul(&cam);
    let uv = pix.narrow(1, 0, 2) / pix.narrow(1, 2, 1).clamp_min(1e-3);
    let grid = pixel_grid(h, w, target_depth.kind(), target_depth.device()).narrow(0, 0, 2);
    (uv - grid.unsqueeze(0)).view([b, 2, h, w])
}

/// The depth that stands for infinity (metres, or the unit-scaled depth's units): far enough
/// that any translation of a drive moves it by a negligible fraction of a pixel, so warping
/// with it leaves the rotation alone.
pub const INFINITE_DEPTH: f64 = 1e6;

/// How far an observed flow (B x 2 x H x W, pixels, on the target's grid into the other
/// frame) departs from the flow of points at infinity under `T_other_target` (the rotation's
/// alone): the parallax a static point shows, B x 1 x H x W pixels. 0 for the sky.
pub fn parallax(flow: &Tensor, t_other_target: &Tensor, k: &Tensor) -> Tensor {
    let far = flow.narrow(1, 0, 1).ones_like() * INFINITE_DEPTH;
    (flow - rigid_flow(&far, t_other_target, k))
        .square()
        .sum_dim_intlist([1i64].as_slice(), true, Kind::Float)
        .sqrt()
}

/// Bilinear backward warp of features by a flow field (pixels of that level): output pixel
/// p takes `x` at p + flow(p), border-padded.
pub fn warp_features(x: &Tensor, flow: &Tensor) -> Tensor {
    sample_at(x, flow, 0)
}

/// `x` sampled at p + flow(p): grid_sampler's `mode` (0 bilinear, 1 nearest), border padding.
fn sample_at(x: &Tensor, flow: &Tensor, mode: i64) -> Tensor {
    let s = x.size();
    let (h, w) = (s[2], s[3]);
    let opts = (x.kind(), x.device());
    let u = Tensor::arange(w, opts)
        .view([1, 1, w])
        .expand([s[0], h, w], true);
    let v = Tensor::arange(h, opts)
        .view([1, h, 1])
        .expand([s[0], h, w], true);
    let gu = ((u + flow.select(1, 0)) * 2.0 + 1.0) / w as f64 - 1.0;
    let gv = ((v + flow.select(1, 1)) * 2.0 + 1.0) / h as f64 - 1.0;
    x.grid_sampler(&Tensor::stack(&[gu, gv], 3), mode, 1, false)
}

/// The backward flow of a forward one: `flow` (B x 2 x H x W, pixels) on frame a's grid
/// pointing into frame b -> the flow on b's grid pointing into a, by the fixed point
/// g(q) = -f(q + g(q)) from g = -f, `iterations` rounds. Exact for a flow that varies
/// slowly; where a surface is occluded in b, a pixel takes the flow of what lands there.
pub fn invert_flow(flow: &Tensor, iterations: usize) -> Tensor {
    let mut g = -flow;
    for _ in 0..iterations {
        g = -warp_features(flow, &g);
    }
    g
}

/// Rounds of [`invert_flow`] in [`extrapolated_displacement`].
pub const EXTRAPOLATION_ITERATIONS: usize = 5;

/// Where each pixel of frame t+k comes from in frame t, if every pixel keeps the image
/// velocity it had from t-1 to t: `flow` (B x 2 x H x W, pixels) is that flow on t-1's grid;
/// inverted it moves t's pixels back into t-1, so t's pixels land at q - k g(q) in t+k, and
/// that forward field inverted once more is the backward displacement on t+k's grid into t
/// (pixels; [`warp_features`] of frame t's features by it is the extrapolation).
pub fn extrapolated_displacement(flow: &Tensor, k: f64) -> Tensor {
    let back = invert_flow(flow, EXTRAPOLATION_ITERATIONS);
    invert_flow(&(back * -k), EXTRAPOLATION_ITERATIONS)
}

/// [`warp_features`] with nearest-neighbour sampling, for depth (no blend across an edge).
pub fn sample_nearest(x: &Tensor, flow: &Tensor) -> Tensor {
    sample_at(x, flow, 1)
}

/// Two-view triangulation of every target pixel: its correspondence in another camera is
/// `flow` (B x 2 x H x W, pixels, on the target's grid into the other frame), with
/// `T_other_target` and K (B x 3 x 3). Returns the inverse depth along z (B x 1 x H x W, in
/// the inverse of the translation's unit; least squares over both image axes, so noise can
/// make it negative) and the baseline: how far, in pixels, the translation moves a point at
/// depth 1 seen at the correspondence (the parallax is about baseline / depth). Where the baseline
/// is small, at the focus of expansion or standing still, the inverse depth is noise.
pub fn triangulate(flow: &Tensor, t_other_target: &Tensor, k: &Tensor) -> (Tensor, Tensor) {
    let (b, h, w) = (flow.size()[0], flow.size()[2], flow.size()[3]);
    let pix = pixel_grid(h, w, flow.kind(), flow.device()).unsqueeze(0);
    let rotation = t_other_target.narrow(1, 0, 3).narrow(2, 0, 3);
    let translation = t_other_target.narrow(1, 0, 3).narrow(2, 3, 1);
    // The other camera sees the point z x (x = K^-1 p) at K (z R x + t) = z a + c.
    let a = k.matmul(&rotation).matmul(&k.inverse()).matmul(&pix);
    let c = k.matmul(&translation);
    let q = pix.narrow(1, 0, 2) + flow.reshape([b, 2, h * w]);
    // q = (z a_xy + c_xy) / (z a_z + c_z), so with rho = 1/z: a_xy - q a_z = rho (q c_z - c_xy).
    let lhs = a.narrow(1, 0, 2) - &q * a.narrow(1, 2, 1);
    let per_rho = &q * c.narrow(1, 2, 1) - c.narrow(1, 0, 2);
    let norm2 = per_rho
        .square()
        .sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
    let rho =
        (lhs * &per_rho).sum_dim_intlist([1i64].as_slice(), true, Kind::Float) / (&norm2 + 1e-9);
    (rho.view([b, 1, h, w]), norm2.sqrt().view([b, 1, h, w]))
}

/// Depth at which [`motion_hint`]'s first channel is 1, metres.
pub const HINT_DEPTH_M: f64 = 10.0;
/// Largest value of [`motion_hint`]'s first channel (depth `HINT_DEPTH_M` / 10 = 1 m).
pub const HINT_MAX: f64 = 10.0;
/// Baseline at which [`motion_hint`]'s second channel is tanh(1), pixels (at 1 m).
pub const HINT_BASELINE_PX: f64 = 16.0;

/// What the previous frame's optical flow and the ego-motion say about the depth of the
/// current frame, B x 2 x H x W on its grid ([`crate::config::ModelConfig::motion_hint`]):
/// the triangulated inverse depth times [`HINT_DEPTH_M`], clamped to [0, [`HINT_MAX`]], and
/// how far it can be trusted, tanh(baseline / [`HINT_BASELINE_PX`]) in [0, 1) (0 where the
/// camera did not move). `flow` is the current frame's input flow (from the previous frame,
/// on the previous frame's grid, pixels), `t_prev_cur` maps the current camera's points into
/// the previous camera's (metres), K is B x 3 x 3 at the flow's resolution.
pub fn motion_hint(flow: &Tensor, t_prev_cur: &Tensor, k: &Tensor) -> Tensor {
    let back = invert_flow(flow, 3);
    let (rho, baseline) = triangulate(&back, t_prev_cur, k);
    Tensor::cat(
        &[
            (rho * HINT_DEPTH_M).clamp(0.0, HINT_MAX),
            (baseline / HINT_BASELINE_PX).tanh(),
        ],
        1,
    )
}

/// 1 for the pixel rows that lie more than `margin_px` above the horizon of a level camera
/// (row `cy`: where the ground plane's points at infinity project), else 0. K is B x 3 x 3
/// (pixels); returns B x 1 x H x W. On a flat road nothing lower than the camera is seen
/// above its horizon; the margin absorbs pitch jitter.
pub fn above_horizon(k: &Tensor, h: i64, w: i64, margin_px: f64) -> Tensor {
    let b = k.size()[0];
    let cy = k.select(1, 1).select(1, 2).view([b, 1, 1, 1]);
    let rows = Tensor::arange(h, (k.kind(), k.device())).view([1, 1, h, 1]);
    rows.lt_tensor(&(cy - margin_px))
        .to_kind(k.kind())
        .expand([b, 1, h, w], false)
        .contiguous()
}

/// Depth along the optical axis (metres) at which each pixel's ray meets a flat road
/// `camera_height_m` below a level camera, B x 1 x H x W for K B x 3 x 3 (pixels): camera
/// height times fy over the row's distance below the horizon (row `cy`), taken `margin_px`
/// rows lower so that pitch and roll jitter do not cut a real surface; +inf on the rows
/// above. Nothing seen on such a ray lies beyond it while the road is flat: what stands on
/// the road hides the road behind it.
pub fn road_plane_depth(
    k: &Tensor,
    h: i64,
    w: i64,
    camera_height_m: f64,
    margin_px: f64,
) -> Tensor {
    let b = k.size()[0];
    let fy = k.select(1, 1).select(1, 1).view([b, 1, 1, 1]);
    let cy = k.select(1, 1).select(1, 2).view([b, 1, 1, 1]);
    let rows = Tensor::arange(h, (k.kind(), k.device())).view([1, 1, h, 1]);
    let below = rows - cy - margin_px;
    let depth = fy * camera_height_m / &below;
    depth
        .where_self(&below.gt(0.0), &depth.full_like(f64::INFINITY))
        .expand([b, 1, h, w], false)
        .contiguous()
}

/// Per-image factor that carries `depth` (B x 1 x H x W, any scale: the learned-pose
/// Oracle's, whose scale the view synthesis never sees) onto the flat road `road` of
/// [`road_plane_depth`] (same shape): the median of `road / depth` over the bottom `rows`
/// rows, where a level camera sees the road just ahead. B x 1 x 1 x 1. A median, so traffic
/// on less than half of those pixels does not move it; pixels without a finite ratio (above
/// the horizon, a depth of 0) are left out, and an image without any gets NaN, which
/// [`crate::losses::near_bound`] treats as no bound.
pub fn road_scale(depth: &Tensor, road: &Tensor, rows: i64) -> Tensor {
    let (b, h) = (depth.size()[0], depth.size()[2]);
    let rows = rows.clamp(1, h);
    let band = |t: &Tensor| t.narrow(2, h - rows, rows).reshape([b, -1]);
    let ratio = band(road) / band(depth);
    let ratio = ratio.where_self(&ratio.isfinite(), &ratio.full_like(f64::NAN));
    ratio.nanmedian_dim(1, false).0.view([b, 1, 1, 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn the_road_scale_maps_a_depth_of_any_scale_onto_the_road_and_ignores_a_car_on_it() {
        // fy = 10, cy = 1, 1.5 m: rows 2 and 3 meet the road at 15 m and 7.5 m.
        let k = t(&[10.0, 0.0, 2.0, 0.0, 10.0, 1.0, 0.0, 0.0, 1.0], &[1, 3, 3]);
        let road = road_plane_depth(&k, 4, 3, 1.5, 0.0);
        // The road at a third of its scale: the factor is 3 whatever the band.
        let depth = &road / 3.0;
        for rows in [1, 2] {
            let s = road_scale(&depth, &road, rows);
            assert_eq!(s.size(), [1, 1, 1, 1]);
            assert!((s.double_value(&[0, 0, 0, 0]) - 3.0).abs() < 1e-5);
        }
        // A car on one of the three bottom pixels, nearer than the road: the median holds.
        let car = depth.copy();
        let _ = car.get(0).get(0).get(3).get(1).fill_(0.5);
        assert!((road_scale(&car, &road, 1).double_value(&[0, 0, 0, 0]) - 3.0).abs() < 1e-5);
        // Rows above the horizon carry no ratio; a band holding only those has no factor.
        assert!((road_scale(&depth, &road, 4).double_value(&[0, 0, 0, 0]) - 3.0).abs() < 1e-5);
        let sky = road_plane_depth(&k, 4, 3, 1.5, 5.0);
        assert!(road_scale(&depth, &sky, 1)
            .double_value(&[0, 0, 0, 0])
            .is_nan());
    }

    #[test]
    fn the_road_plane_is_where_a_ray_below_the_horizon_meets_the_ground() {
        // fy = 10, cy = 1: row 3 lies 2 rows below the horizon, so a level camera 1.5 m up
        // meets the road at 1.5 * 10 / 2 = 7.5 m; with a 1-row margin at 1.5 * 10 / 1 = 15 m.
        let k = t(&[10.0, 0.0, 2.0, 0.0, 10.0, 1.0, 0.0, 0.0, 1.0], &[1, 3, 3]);
        let d = road_plane_depth(&k, 4, 3, 1.5, 0.0);
        assert_eq!(d.size(), [1, 1, 4, 3]);
        assert!((d.double_value(&[0, 0, 3, 2]) - 7.5).abs() < 1e-5);
        assert!((d.double_value(&[0, 0, 2, 0]) - 15.0).abs() < 1e-5);
        assert!(d.double_value(&[0, 0, 1, 1]).is_infinite());
        let m = road_plane_depth(&k, 4, 3, 1.5, 1.0);
        assert!((m.double_value(&[0, 0, 3, 0]) - 15.0).abs() < 1e-5);
        assert!(m.double_value(&[0, 0, 2, 0]).is_infinite());
    }

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    fn max_abs(a: &Tensor) -> f64 {
        a.abs().max().double_value(&[])
    }

    #[test]
    fn rodrigues_matches_nalgebra_and_log_inverts_it() {
        let vs = [
            [0.3f32, -0.2, 0.1],
            [0.0, 0.0, 1.2],
            [1e-8, 0.0, 0.0],
            [-2.0, 1.0, 0.5],
            [0.0, 2.9, 0.0],
        ];
        let flat: Vec<f32> = vs.iter().flatten().copied().collect();
        let aa = t(&flat, &[5, 3]);
        let r = axis_angle_to_matrix(&aa);
        for (i, v) in vs.iter().enumerate() {
            let expected =
                Rotation3::from_scaled_axis(Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64));
            for a in 0..3 {
                for b in 0..3 {
                    let got = r.double_value(&[i as i64, a, b]);
                    assert!(
                        (got - expected[(a as usize, b as usize)]).abs() < 1e-6,
                        "{v:?}"
                    );
                }
            }
        }
        let back = matrix_to_axis_angle(&r);
        assert!(max_abs(&(back - &aa)) < 1e-4);
    }

    #[test]
    fn transform_inverse_round_trips() {
        let aa = t(&[0.1, -0.3, 0.2], &[1, 3]);
        let tr = t(&[1.0, 2.0, -0.5], &[1, 3]);
        let m = transform_from_parameters(&aa, &tr, false);
        let inv = transform_from_parameters(&aa, &tr, true);
        let eye = Tensor::eye(4, (Kind::Float, tch::Device::Cpu)).unsqueeze(0);
        assert!(max_abs(&(m.matmul(&inv) - &eye)) < 1e-6);
        assert!(max_abs(&(invert_transform(&m) - &inv)) < 1e-6);
        let (aa2, tr2) = parameters_from_transform(&m);
        assert!(max_abs(&(aa2 - aa)) < 1e-5 && max_abs(&(tr2 - tr)) < 1e-6);
    }

    fn k(fx: f32, cx: f32, cy: f32) -> Tensor {
        t(&[fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0], &[1, 3, 3])
    }

    #[test]
    fn identity_pose_warps_an_image_onto_itself() {
        let img = Tensor::rand([1, 3, 12, 20], (Kind::Float, tch::Device::Cpu));
        let depth = Tensor::rand([1, 1, 12, 20], (Kind::Float, tch::Device::Cpu)) * 10.0 + 1.0;
        let eye = Tensor::eye(4, (Kind::Float, tch::Device::Cpu)).unsqueeze(0);
        let (warped, valid) = inverse_warp(&img, &depth, &eye, &k(15.0, 9.5, 5.5));
        assert!(max_abs(&(warped - &img)) < 1e-5);
        assert_eq!(valid.sum(Kind::Float).double_value(&[]), 240.0);
    }

    #[test]
    fn translation_moves_a_fronto_parallel_plane_by_f_t_over_z() {
        // Source: a horizontal ramp, value = u, so bilinear sampling is exact.
        let (h, w) = (8i64, 32i64);
        let ramp = Tensor::arange(w, (Kind::Float, tch::Device::Cpu))
            .view([1, 1, 1, w])
            .expand([1, 1, h, w], true)
            .contiguous();
        let (f, z, tx) = (20.0f32, 10.0f32, 1.5f32);
        let depth = Tensor::full([1, 1, h, w], z as f64, (Kind::Float, tch::Device::Cpu));
        // T_source_target: the source camera is tx to the left of the target camera, so
        // points move +tx in x from target to source coordinates.
        let t_st = transform_from_parameters(
            &t(&[0.0, 0.0, 0.0], &[1, 3]),
            &t(&[tx, 0.0, 0.0], &[1, 3]),
            false,
        );
        let (warped, valid) = inverse_warp(&ramp, &depth, &t_st, &k(f, 15.5, 3.5));
        let shift = (f * tx / z) as f64; // 3 px
        for u in 0..(w - 4) {
            let got = warped.double_value(&[0, 0, 4, u]);
            assert!((got - (u as f64 + shift)).abs() < 1e-4, "u={u}: {got}");
            assert_eq!(valid.double_value(&[0, 0, 4, u]), 1.0);
        }
        assert_eq!(valid.double_value(&[0, 0, 4, w - 1]), 0.0);
    }

    #[test]
    fn scaled_intrinsics_keep_pixel_centres() {
        let k2 = scale_intrinsics(&k(100.0, 63.5, 31.5), 0.5);
        assert!((k2.double_value(&[0, 0, 0]) - 50.0).abs() < 1e-6);
        assert!((k2.double_value(&[0, 0, 2]) - 31.5).abs() < 1e-6);
        assert!((k2.double_value(&[0, 1, 2]) - 15.5).abs() < 1e-6);
        assert_eq!(k2.double_value(&[0, 2, 2]), 1.0);
    }

    #[test]
    fn rigid_flow_of_a_plane_is_f_t_over_z_and_infinity_has_rotation_only_flow() {
        let (h, w) = (6i64, 10i64);
        let kk = k(20.0, 4.5, 2.5);
        let (z, tx) = (10.0f64, 1.5f32);
        let depth = Tensor::full([1, 1, h, w], z, (Kind::Float, tch::Device::Cpu));
        let t_ot = transform_from_parameters(
            &t(&[0.0, 0.0, 0.0], &[1, 3]),
            &t(&[tx, 0.0, 0.0], &[1, 3]),
            false,
        );
        let f = rigid_flow(&depth, &t_ot, &kk);
        assert_eq!(f.size(), vec![1, 2, h, w]);
        assert!(max_abs(&(f.select(1, 0) - 3.0)) < 1e-4);
        assert!(max_abs(&f.select(1, 1)) < 1e-4);
        // Far away a translation shows no parallax: the flow is the rotation's alone.
        let far = Tensor::full(
            [1, 1, h, w],
            INFINITE_DEPTH,
            (Kind::Float, tch::Device::Cpu),
        );
        let rot = transform_from_parameters(
            &t(&[0.0, 0.02, 0.0], &[1, 3]),
            &t(&[0.0, 0.0, 0.0], &[1, 3]),
            false,
        );
        let moved = transform_from_parameters(
            &t(&[0.0, 0.02, 0.0], &[1, 3]),
            &t(&[0.3, 0.0, 1.0], &[1, 3]),
            false,
        );
        let (a, b) = (rigid_flow(&far, &rot, &kk), rigid_flow(&far, &moved, &kk));
        assert!(max_abs(&(a - &b)) < 1e-3);
        assert!(max_abs(&b) > 0.3);
        // The plane's flow under the moving pose shows parallax; infinity's own shows none.
        assert!(max_abs(&parallax(&b, &moved, &kk)) < 1e-3);
        let near = rigid_flow(&depth, &moved, &kk);
        assert!(parallax(&near, &moved, &kk).min().double_value(&[]) > 0.1);
    }

    #[test]
    fn inverted_flow_undoes_a_smooth_forward_flow() {
        // A flow that varies across the image: a zoom about a point plus a shift.
        let (h, w) = (16i64, 24i64);
        let opts = (Kind::Float, tch::Device::Cpu);
        let u = Tensor::arange(w, opts)
            .view([1, 1, 1, w])
            .expand([1, 1, h, w], true);
        let v = Tensor::arange(h, opts)
            .view([1, 1, h, 1])
            .expand([1, 1, h, w], true);
        let f = Tensor::cat(&[(&u - 11.5) * 0.05 + 0.7, (&v - 7.5) * 0.05 - 0.4], 1);
        let g = invert_flow(&f, 3);
        // Following f then g lands back where it started (inside the border).
        let round = &f + warp_features(&g, &f);
        let inner = round.narrow(2, 3, h - 6).narrow(3, 3, w - 6);
        assert!(max_abs(&inner) < 1e-3, "{}", max_abs(&inner));
        // The zero-round estimate, -f, is off by the flow's gradient times itself.
        assert!(
            max_abs(
                &(&f + warp_features(&(-&f), &f))
                    .narrow(2, 3, h - 6)
                    .narrow(3, 3, w - 6)
            ) > 1e-2
        );
    }

    #[test]
    fn the_extrapolated_displacement_carries_a_steady_motion_k_frames_on() {
        let (h, w) = (8i64, 32i64);
        let opts = (Kind::Float, tch::Device::Cpu);
        // Everything moved 2 px right and 0.5 px up from t-1 to t.
        let flow = Tensor::cat(
            &[
                Tensor::full([1, 1, h, w], 2.0, opts),
                Tensor::full([1, 1, h, w], -0.5, opts),
            ],
            1,
        );
        let d = extrapolated_displacement(&flow, 3.0);
        // A pixel of t+3 comes from 6 px left and 1.5 px down in t.
        let want = Tensor::cat(
            &[
                Tensor::full([1, 1, h, w], -6.0, opts),
                Tensor::full([1, 1, h, w], 1.5, opts),
            ],
            1,
        );
        assert!(max_abs(&(&d - &want)) < 1e-4, "{}", max_abs(&(&d - want)));
        // A step edge moved by it stays a step: nearest sampling blends nothing.
        let u = Tensor::arange(w, opts)
            .view([1, 1, 1, w])
            .expand([1, 1, h, w], true);
        let step = u.ge(16).to_kind(Kind::Float) * 10.0 + 5.0;
        let moved = sample_nearest(&step, &d);
        let row = moved.get(0).get(0).get(4);
        let values: Vec<f32> = Vec::try_from(row).expect("a row of f32");
        assert!(values.iter().all(|v| *v == 5.0 || *v == 15.0), "{values:?}");
        // The edge is 6 px further right, as the motion carries it.
        assert_eq!(values[21], 5.0);
        assert_eq!(values[22], 15.0);
        // Bilinear sampling would blend it.
        let blended = warp_features(&step, &(d + 0.5));
        assert!(Vec::<f32>::try_from(blended.get(0).get(0).get(4))
            .expect("a row of f32")
            .iter()
            .any(|v| *v > 5.0 && *v < 15.0));
    }

    #[test]
    fn triangulation_recovers_the_depth_that_made_the_flow() {
        let (h, w) = (12i64, 20i64);
        let opts = (Kind::Float, tch::Device::Cpu);
        let kk = k(18.0, 9.5, 5.5);
        // Depth varies per pixel; the other camera moved forward, sideways and turned.
        let depth = Tensor::rand([1, 1, h, w], opts) * 30.0 + 2.0;
        let t_ot = transform_from_parameters(
            &t(&[0.01, -0.03, 0.005], &[1, 3]),
            &t(&[0.4, -0.05, -1.2], &[1, 3]),
            false,
        );
        let flow = rigid_flow(&depth, &t_ot, &kk);
        let (rho, baseline) = triangulate(&flow, &t_ot, &kk);
        assert!(
            max_abs(&(&rho * &depth - 1.0)) < 1e-3,
            "{}",
            max_abs(&(&rho * &depth - 1.0))
        );
        // The parallax a point shows is baseline / depth, up to the rotation's change of the
        // ray's z (a few percent at these angles).
        let shown = parallax(&flow, &t_ot, &kk);
        let off = max_abs(&((&baseline / &depth) / shown.clamp_min(1e-3) - 1.0));
        assert!(off < 0.03, "{off}");
        // Standing still there is no baseline, and no depth to read.
        let eye = Tensor::eye(4, opts).unsqueeze(0);
        let (_, none) = triangulate(&flow.zeros_like(), &eye, &kk);
        assert!(max_abs(&none) < 1e-6);
    }

    #[test]
    fn the_motion_hint_reads_the_current_frames_depth_from_the_previous_frames_flow() {
        // A fronto-parallel wall 8 m ahead; the camera moves 1 m sideways: every pixel of
        // the previous frame moves f * 1 / 8 = 2.5 px, and the hint reads 10 m / 8 m = 1.25.
        let (h, w) = (10i64, 24i64);
        let opts = (Kind::Float, tch::Device::Cpu);
        let kk = k(20.0, 11.5, 4.5);
        let depth = Tensor::full([1, 1, h, w], 8.0, opts);
        // T_prev_cur: the current camera sits 1 m to the right of the previous one.
        let t_prev_cur = transform_from_parameters(
            &t(&[0.0, 0.0, 0.0], &[1, 3]),
            &t(&[1.0, 0.0, 0.0], &[1, 3]),
            false,
        );
        // The input flow runs from the previous frame into the current one, on the previous grid.
        let flow = rigid_flow(&depth, &invert_transform(&t_prev_cur), &kk);
        assert!(max_abs(&(flow.select(1, 0) + 2.5)) < 1e-4);
        let hint = motion_hint(&flow, &t_prev_cur, &kk);
        assert_eq!(hint.size(), vec![1, 2, h, w]);
        assert!(max_abs(&(hint.select(1, 0) - 1.25)) < 1e-3);
        assert!(max_abs(&(hint.select(1, 1) - (20.0f64 / HINT_BASELINE_PX).tanh())) < 1e-4);
        // Standing still: no baseline, nothing to trust, and an inverse depth of 0.
        let eye = Tensor::eye(4, opts).unsqueeze(0);
        let still = motion_hint(&flow.zeros_like(), &eye, &kk);
        assert!(max_abs(&still) < 1e-6);
    }

    #[test]
    fn above_horizon_marks_the_rows_over_cy_less_the_margin() {
        let kk = Tensor::cat(&[k(20.0, 4.5, 2.5), k(20.0, 4.5, 4.0)], 0);
        let m = above_horizon(&kk, 6, 10, 1.0);
        assert_eq!(m.size(), vec![2, 1, 6, 10]);
        let rows = |i: i64| -> Vec<f64> {
            (0..6)
                .map(|r| m.get(i).get(0).get(r).mean(Kind::Float).double_value(&[]))
                .collect()
        };
        // cy 2.5, margin 1: rows 0 and 1 (< 1.5); cy 4: rows 0 to 2 (< 3).
        assert_eq!(rows(0), vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(rows(1), vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
    }
}
