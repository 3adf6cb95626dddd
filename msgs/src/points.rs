//! Depth images as point clouds: each valid pixel back-projected into the camera's optical
//! frame (REP 103: x right, y down, z forward, metres), as depth_image_proc's
//! `point_cloud_xyz` does, into an unordered `sensor_msgs/PointCloud2` of float32 x, y, z.
//!
//! A point (x, y, z) comes from pixel (u, v) of depth z with x = (u - cx) z / fx and
//! y = (v - cy) z / fy, so it projects back onto that pixel: u = fx x / z + cx.

use crate::sensor_msgs::{check_intrinsics, CalibrationError, PointCloud2, PointField};
use crate::std_msgs::Header;

/// Which pixels become points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointsOptions {
    /// Every `stride`-th pixel in each direction (1: all), starting at (0, 0).
    pub stride: usize,
    /// Pixels deeper than this are left out, metres (the sky, +inf under REP 118, always).
    pub max_depth: f32,
}

impl Default for PointsOptions {
    fn default() -> Self {
        PointsOptions {
            stride: 1,
            max_depth: 80.0,
        }
    }
}

/// Why a depth image cannot be turned into points.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PointsError {
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error("depth buffer holds {len} values, {width}x{height} needs {expected:?}")]
    DepthSize {
        len: usize,
        width: usize,
        height: usize,
        expected: Option<usize>,
    },
    #[error("stride must be at least 1")]
    Stride,
    #[error("point cloud is not float32 x, y, z at offsets 0, 4, 8 in little endian")]
    Layout,
}

/// Bytes per point: x, y, z as float32.
const POINT_STEP: u32 = 12;

/// The cloud of `depth` (`width` x `height`, row-major, metres along the optical axis) with
/// intrinsics `[fx, fy, cx, cy]` of that size. Pixels that are not finite, not positive or
/// beyond `max_depth` are omitted, so the cloud is dense (`is_dense`, `height` 1).
pub fn depth_to_points(
    header: Header,
    depth: &[f32],
    width: usize,
    height: usize,
    intrinsics: [f64; 4],
    opts: &PointsOptions,
) -> Result<PointCloud2, PointsError> {
    check_intrinsics(intrinsics)?;
    let expected = width.checked_mul(height);
    if expected != Some(depth.len()) {
        return Err(PointsError::DepthSize {
            len: depth.len(),
            width,
            height,
            expected,
        });
    }
    if opts.stride == 0 {
        return Err(PointsError::Stride);
    }
    let [fx, fy, cx, cy] = intrinsics;
    let mut data = Vec::new();
    for v in (0..height).step_by(opts.stride) {
        let ry = (v as f64 - cy) / fy;
        for u in (0..width).step_by(opts.stride) {
            let z = depth[v * width + u];
            if !(z.is_finite() && z > 0.0 && z <= opts.max_depth) {
                continue;
            }
            let x = ((u as f64 - cx) / fx * f64::from(z)) as f32;
            let y = (ry * f64::from(z)) as f32;
            for c in [x, y, z] {
                data.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    let n = data.len() as u32 / POINT_STEP;
    let field = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: PointField::FLOAT32,
        count: 1,
    };
    Ok(PointCloud2 {
        header,
        height: 1,
        width: n,
        fields: vec![field("x", 0), field("y", 4), field("z", 8)],
        is_bigendian: false,
        point_step: POINT_STEP,
        row_step: n * POINT_STEP,
        data,
        is_dense: true,
    })
}

/// The points of a cloud made by [`depth_to_points`] (or any little-endian cloud with
/// float32 x, y, z at offsets 0, 4, 8), metres.
pub fn xyz(cloud: &PointCloud2) -> Result<Vec<[f32; 3]>, PointsError> {
    let at = |name: &str, offset: u32| {
        cloud.fields.iter().any(|f| {
            f.name == name
                && f.offset == offset
                && f.datatype == PointField::FLOAT32
                && f.count == 1
        })
    };
    let step = cloud.point_step as usize;
    let n = cloud.width as usize * cloud.height as usize;
    if cloud.is_bigendian
        || !(at("x", 0) && at("y", 4) && at("z", 8))
        || step < 12
        || n.checked_mul(step).is_none_or(|len| len > cloud.data.len())
    {
        return Err(PointsError::Layout);
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    Ok(cloud
        .data
        .chunks_exact(step)
        .take(n)
        .map(|p| [f(&p[0..4]), f(&p[4..8]), f(&p[8..12])])
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_point_projects_back_onto_its_pixel_at_its_depth() {
        let (w, h) = (7usize, 5usize);
        let intr = [4.0, 5.0, 3.2, 2.1];
        let mut depth: Vec<f32> = (0..w * h).map(|i| 1.0 + i as f32 * 0.5).collect();
        depth[3] = f32::INFINITY; // sky
        depth[4] = f32::NAN;
        depth[5] = 0.0;
        depth[6] = 81.0; // beyond max_depth
        let cloud = depth_to_points(
            Header::default(),
            &depth,
            w,
            h,
            intr,
            &PointsOptions::default(),
        )
        .unwrap();
        let pts = xyz(&cloud).unwrap();
        assert_eq!(pts.len(), w * h - 4);
        assert!(cloud.is_dense && cloud.height == 1 && cloud.row_step == 12 * pts.len() as u32);
        let mut seen = 0;
        for [x, y, z] in pts {
            let u = (4.0 * x / z + 3.2).round() as usize;
            let v = (5.0 * y / z + 2.1).round() as usize;
            assert!((4.0 * x / z + 3.2 - u as f32).abs() < 1e-4);
            assert_eq!(depth[v * w + u], z);
            seen += 1;
        }
        assert_eq!(seen, w * h - 4);
    }

    #[test]
    fn stride_and_errors() {
        let depth = vec![2.0f32; 6 * 4];
        let intr = [1.0, 1.0, 0.0, 0.0];
        let opts = PointsOptions {
            stride: 2,
            ..Default::default()
        };
        let cloud = depth_to_points(Header::default(), &depth, 6, 4, intr, &opts).unwrap();
        assert_eq!(cloud.width, 3 * 2);
        let bad = PointsOptions {
            stride: 0,
            ..Default::default()
        };
        assert_eq!(
            depth_to_points(Header::default(), &depth, 6, 4, intr, &bad),
            Err(PointsError::Stride)
        );
        assert!(depth_to_points(Header::default(), &depth, 5, 4, intr, &opts).is_err());
        assert!(
            depth_to_points(Header::default(), &depth, 6, 4, [0.0, 1.0, 0.0, 0.0], &opts).is_err()
        );
        let mut short = cloud.clone();
        short.data.truncate(20);
        assert_eq!(xyz(&short), Err(PointsError::Layout));
    }
}
