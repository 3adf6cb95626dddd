//! Turning ROS images into model inputs: one place for the resizing and the rescaling of flow
//! vectors and intrinsics, used by training, evaluation, replay and the live node alike.

use defnet_msgs::image::{Encoding, ImageError};
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use tch::{Kind, Tensor};

/// Resizes C x H x W to `h` x `w` (area-averaging when shrinking by one whole factor, bilinear
/// otherwise).
pub fn resize(x: &Tensor, h: i64, w: i64) -> Tensor {
    let s = x.size();
    let (fh, fw) = (s[1] / h, s[2] / w);
    let x = x.unsqueeze(0);
    let y = if s[1] == h * fh && s[2] == w * fw && fh == fw && fh > 1 {
        x.avg_pool2d([fh, fw], [fh, fw], [0, 0], false, true, None::<i64>)
    } else if (s[1], s[2]) == (h, w) {
        x
    } else {
        x.upsample_bilinear2d([h, w], false, None, None)
    };
    y.squeeze_dim(0)
}

/// An `rgb8`/`bgr8`/`rgba8`/`bgra8`/`mono8` image as 3 x h x w in [0, 1] at model size.
pub fn image_tensor(image: &Image, h: i64, w: i64) -> Result<Tensor, ImageError> {
    let rgb = image.to_rgb8()?;
    let t = Tensor::from_slice(&rgb)
        .view([image.height as i64, image.width as i64, 3])
        .permute([2, 0, 1])
        .to_kind(Kind::Float)
        / 255.0;
    Ok(resize(&t, h, w))
}

/// A `32FC2` flow image as 2 x h x w at model size, its vectors rescaled to model pixels.
/// Non-finite vectors become zero; the second value counts them.
pub fn flow_tensor(flow: &Image, h: i64, w: i64) -> Result<(Tensor, usize), ImageError> {
    let f = flow.to_f32(Encoding::F32C2)?;
    let nonfinite = f
        .chunks_exact(2)
        .filter(|v| !(v[0].is_finite() && v[1].is_finite()))
        .count();
    let (sx, sy) = (w as f32 / flow.width as f32, h as f32 / flow.height as f32);
    // NaN and +-inf all become 0: an unknown vector is read as no motion.
    let t = Tensor::from_slice(&f)
        .view([flow.height as i64, flow.width as i64, 2])
        .permute([2, 0, 1])
        .nan_to_num(0.0, 0.0, 0.0);
    let scale = Tensor::from_slice(&[sx, sy]).view([2, 1, 1]);
    Ok((resize(&t, h, w) * scale, nonfinite))
}

/// Pinhole intrinsics (fx, fy, cx, cy) of `info` rescaled to an image of `w` x `h` pixels
/// (ROS convention: the centre of the top-left pixel is (0, 0)).
pub fn scaled_intrinsics(info: &CameraInfo, w: i64, h: i64) -> [f64; 4] {
    let (fx, fy, cx, cy) = info.intrinsics();
    rescale_intrinsics(
        [fx, fy, cx, cy],
        (info.width, info.height),
        (w as u32, h as u32),
    )
}

/// Intrinsics [fx, fy, cx, cy] of an image of `from` (width, height) pixels, for the same
/// view resized to `to`.
pub fn rescale_intrinsics(
    [fx, fy, cx, cy]: [f64; 4],
    from: (u32, u32),
    to: (u32, u32),
) -> [f64; 4] {
    let (sx, sy) = (to.0 as f64 / from.0 as f64, to.1 as f64 / from.1 as f64);
    [
        fx * sx,
        fy * sy,
        (cx + 0.5) * sx - 0.5,
        (cy + 0.5) * sy - 0.5,
    ]
}

/// 3 x 3 intrinsics tensor from (fx, fy, cx, cy).
pub fn k_tensor([fx, fy, cx, cy]: [f64; 4]) -> Tensor {
    Tensor::from_slice(&[
        fx as f32, 0.0, cx as f32, 0.0, fy as f32, cy as f32, 0.0, 0.0, 1.0,
    ])
    .view([3, 3])
}
