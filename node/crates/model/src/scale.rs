//! Metric scale from a known camera height: fit the ground plane in a depth map and scale the
//! depth so that the camera sits at its known height above it (for models whose depth is only
//! correct up to a factor, e.g. trained with learned poses).

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Ground-plane fit of a depth map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundFit {
    /// Unit normal of the plane in camera coordinates (x right, y down, z forward), pointing
    /// from the plane towards the camera side (negative y for a level camera).
    pub normal: Vector3<f64>,
    /// Distance from the camera centre to the plane, in the depth map's units.
    pub height: f64,
    /// Fraction of the candidate points within the inlier band.
    pub inlier_fraction: f64,
}

/// Settings of the fit.
#[derive(Debug, Clone, Copy)]
pub struct GroundFitOptions {
    /// Rows from this fraction of the height down are ground candidates (below the horizon).
    pub first_row: f64,
    /// Inlier band, as a fraction of the candidate plane's height.
    pub band: f64,
    /// Largest angle between the plane normal and the camera's -y axis, degrees.
    pub max_tilt_deg: f64,
    pub iterations: usize,
    /// The fit is rejected with fewer inliers than this fraction of the candidates.
    pub min_inliers: f64,
}

impl Default for GroundFitOptions {
    fn default() -> Self {
        GroundFitOptions {
            first_row: 0.6,
            band: 0.05,
            max_tilt_deg: 20.0,
            iterations: 200,
            min_inliers: 0.2,
        }
    }
}

/// Fits the ground plane to `depth` (row-major `width` x `height`, depth along the optical
/// axis) seen through pinhole intrinsics `[fx, fy, cx, cy]` of that size. RANSAC with a fixed
/// seed (deterministic), then a least-squares refit on the inliers. `None` when no plane
/// close to level carries enough points.
pub fn fit_ground(
    depth: &[f32],
    width: usize,
    height: usize,
    [fx, fy, cx, cy]: [f64; 4],
    opts: &GroundFitOptions,
) -> Option<GroundFit> {
    let first = ((height as f64) * opts.first_row) as usize;
    let mut points = Vec::new();
    for v in first..height {
        for u in (0..width).step_by(2) {
            let z = depth[v * width + u] as f64;
            if z.is_finite() && z > 0.0 {
                points.push(Vector3::new(
                    (u as f64 - cx) / fx * z,
                    (v as f64 - cy) / fy * z,
                    z,
                ));
            }
        }
    }
    if points.len() < 16 {
        return None;
    }
    let cos_tilt = opts.max_tilt_deg.to_radians().cos();
    let plane_of = |a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>| {
        let n = (b - a).cross(&(c - a));
        let norm = n.norm();
        if norm < 1e-12 {
            return None;
        }
        let mut n = n / norm;
        // Orient towards the camera (origin): n . p + d = 0 with d > 0 at the camera.
        let mut d = -n.dot(a);
        if d < 0.0 {
            n = -n;
            d = -d;
        }
        (-n.y >= cos_tilt).then_some((n, d))
    };
    let inliers = |n: &Vector3<f64>, d: f64| -> Vec<usize> {
        let tol = opts.band * d;
        (0..points.len())
            .filter(|&i| (n.dot(&points[i]) + d).abs() <= tol)
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0x6772_6f75_6e64);
    let mut best: Option<(Vec<usize>, Vector3<f64>, f64)> = None;
    for _ in 0..opts.iterations {
        let i = rng.random_range(0..points.len());
        let j = rng.random_range(0..points.len());
        let k = rng.random_range(0..points.len());
        let Some((n, d)) = plane_of(&points[i], &points[j], &points[k]) else {
            continue;
        };
        let inl = inliers(&n, d);
        if best.as_ref().is_none_or(|b| inl.len() > b.0.len()) {
            best = Some((inl, n, d));
        }
    }
    let (inl, _, _) = best?;
    let fraction = inl.len() as f64 / points.len() as f64;
    if fraction < opts.min_inliers || inl.len() < 3 {
        return None;
    }
    // Least squares: the normal is the smallest eigenvector of the inliers' covariance.
    let mean = inl.iter().map(|&i| points[i]).sum::<Vector3<f64>>() / inl.len() as f64;
    let mut cov = Matrix3::zeros();
    for &i in &inl {
        let p = points[i] - mean;
        cov += p * p.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (idx, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut n: Vector3<f64> = eig.eigenvectors.column(idx).into_owned();
    let mut d = -n.dot(&mean);
    if d < 0.0 {
        n = -n;
        d = -d;
    }
    (-n.y >= cos_tilt).then_some(GroundFit {
        normal: n,
        height: d,
        inlier_fraction: fraction,
    })
}

/// Factor that maps `depth` to metres given the camera's true height above the ground
/// (metres): `camera_height / fitted_height`. `None` when no ground plane is found.
pub fn camera_height_scale(
    depth: &[f32],
    width: usize,
    height: usize,
    intrinsics: [f64; 4],
    camera_height: f64,
) -> Option<f64> {
    let fit = fit_ground(
        depth,
        width,
        height,
        intrinsics,
        &GroundFitOptions::default(),
    )?;
    (fit.height > 0.0).then(|| camera_height / fit.height)
}
