//! What a planner takes from a forecast depth map: the nearest obstacle in a corridor ahead
//! of the vehicle, and the time to reach it. Camera coordinates: x right, y down, z forward,
//! metres.
//!
//! Invalid input (intrinsics that are not finite, a depth buffer of the wrong size, a
//! corridor that makes no sense) is an error, never "clear".

use crate::sensor_msgs::{check_intrinsics, CalibrationError};

/// Why a depth map cannot be searched for obstacles.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanningError {
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error("depth buffer holds {len} values, {width}x{height} needs {expected:?}")]
    DepthSize {
        len: usize,
        width: usize,
        height: usize,
        /// `width * height`, `None` when it overflows.
        expected: Option<usize>,
    },
    #[error("corridor {0:?}: sizes must be finite and >= 0, heights ordered, range > 0")]
    Corridor(Corridor),
}

/// Height of the camera above the road, metres: the bundled and generated drives'
/// (`defnet synth`), and so the default of every parameter that needs it (the corridor, the
/// node's `camera_height_m` scale, learned-pose evaluation).
pub const DEFAULT_CAMERA_HEIGHT_M: f64 = 1.65;

/// Points lower than this above the road are road, not obstacles, metres (the default
/// corridor's kerb; costmap_2d's `min_obstacle_height`).
pub const DEFAULT_MIN_OBSTACLE_HEIGHT_M: f64 = 0.3;

/// Fewest pixels that make an obstacle in the default corridor.
pub const DEFAULT_MIN_OBSTACLE_PIXELS: usize = 4;

/// The volume ahead of the vehicle that must stay clear.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corridor {
    /// Width centred on the optical axis, metres.
    pub width_m: f64,
    /// Camera height above the ground, metres (the ground is at y = camera_height_m).
    pub camera_height_m: f64,
    /// Points lower than this above the ground are road, not obstacles, metres.
    pub min_height_m: f64,
    /// Points higher than this above the ground are overhead (signs, bridges), metres.
    pub max_height_m: f64,
    /// Farthest distance considered, metres.
    pub max_range_m: f64,
    /// Fewest pixels an obstacle must cover (rejects single noisy pixels).
    pub min_pixels: usize,
}

impl Corridor {
    /// An error unless every size is finite and >= 0, the heights are ordered and the
    /// range is > 0.
    pub fn check(&self) -> Result<(), PlanningError> {
        let c = self;
        let sizes = [c.width_m, c.camera_height_m, c.min_height_m, c.max_height_m];
        if sizes.iter().all(|v| v.is_finite() && *v >= 0.0)
            && c.min_height_m <= c.max_height_m
            && c.max_range_m > 0.0
        {
            Ok(())
        } else {
            Err(PlanningError::Corridor(*c))
        }
    }
}

impl Default for Corridor {
    fn default() -> Self {
        Corridor {
            width_m: 2.0,
            camera_height_m: DEFAULT_CAMERA_HEIGHT_M,
            min_height_m: DEFAULT_MIN_OBSTACLE_HEIGHT_M,
            max_height_m: 2.5,
            max_range_m: 80.0,
            min_pixels: DEFAULT_MIN_OBSTACLE_PIXELS,
        }
    }
}

/// A depth map with its camera, checked once: `depth` is `width` x `height` row-major,
/// metres along z (+inf or NaN: no return), intrinsics `[fx, fy, cx, cy]` of that size.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    depth: &'a [f32],
    width: usize,
    intrinsics: [f64; 4],
}

impl<'a> DepthView<'a> {
    /// An error when the intrinsics are invalid or the buffer is not `width * height` long.
    pub fn new(
        depth: &'a [f32],
        width: usize,
        height: usize,
        intrinsics: [f64; 4],
    ) -> Result<Self, PlanningError> {
        check_intrinsics(intrinsics)?;
        let expected = width.checked_mul(height);
        if expected != Some(depth.len()) {
            return Err(PlanningError::DepthSize {
                len: depth.len(),
                width,
                height,
                expected,
            });
        }
        Ok(DepthView {
            depth,
            width,
            intrinsics,
        })
    }

    /// Distance (along z, metres) to the nearest obstacle in `corridor`: the
    /// `min_pixels`-th nearest point inside it. `Ok(None)` when the corridor is clear; an
    /// error when the corridor is invalid.
    pub fn nearest_obstacle(&self, corridor: &Corridor) -> Result<Option<f64>, PlanningError> {
        let points = self.obstacle_points(corridor)?;
        Ok(points.get(corridor.min_pixels.max(1) - 1).map(|&(_, z)| z))
    }

    /// The pixels that make [`Self::nearest_obstacle`]'s obstacle: the `min_pixels` nearest
    /// points in `corridor` as (row-major index, depth in metres), nearest first (equal
    /// depths by index). Fewer than `min_pixels` when the corridor is clear.
    pub fn obstacle_points(&self, corridor: &Corridor) -> Result<Vec<(usize, f64)>, PlanningError> {
        let mut points = self.corridor_points(corridor)?;
        let n = corridor.min_pixels.max(1);
        let order = |a: &(usize, f64), b: &(usize, f64)| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0));
        if points.len() > n {
            points.select_nth_unstable_by(n - 1, order);
            points.truncate(n);
        }
        points.sort_unstable_by(order);
        Ok(points)
    }

    /// Every pixel inside `corridor`: (row-major index, depth in metres).
    pub fn corridor_points(&self, corridor: &Corridor) -> Result<Vec<(usize, f64)>, PlanningError> {
        let c = corridor;
        c.check()?;
        Ok(self
            .depth
            .iter()
            .enumerate()
            .filter_map(|(i, &z)| {
                let z = z as f64;
                let at = placement(i % self.width, i / self.width, z, self.intrinsics, c);
                (at == Placement::Corridor).then_some((i, z))
            })
            .collect())
    }
}

/// Where a depth pixel lies against `corridor`, from its back-projected point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// No return within the corridor's range (+inf, NaN, <= 0 or beyond `max_range_m`).
    NoReturn,
    /// Lower than `min_height_m` above the ground: road.
    Ground,
    /// Inside the corridor: an obstacle.
    Corridor,
    /// Beside the corridor or above `max_height_m`.
    Outside,
}

/// Where pixel (`u`, `v`) at depth `z` (metres along the optical axis) lies against
/// `corridor`, with intrinsics `[fx, fy, cx, cy]` (checked by the caller).
pub fn placement(
    u: usize,
    v: usize,
    z: f64,
    intrinsics: [f64; 4],
    corridor: &Corridor,
) -> Placement {
    if !(z.is_finite() && z > 0.0 && z <= corridor.max_range_m) {
        return Placement::NoReturn;
    }
    let [fx, fy, cx, cy] = intrinsics;
    let x = (u as f64 - cx) / fx * z;
    let above_ground = corridor.camera_height_m - (v as f64 - cy) / fy * z;
    if above_ground < corridor.min_height_m {
        Placement::Ground
    } else if x.abs() <= corridor.width_m / 2.0 && above_ground <= corridor.max_height_m {
        Placement::Corridor
    } else {
        Placement::Outside
    }
}

/// Time to collision from successive nearest-obstacle distances.
#[derive(Debug, Clone, Default)]
pub struct TimeToCollision {
    last: Option<(i64, f64)>,
}

impl TimeToCollision {
    /// Feeds the distance at `stamp_ns` (nanoseconds); returns seconds until the distance
    /// reaches zero at the current closing speed, `None` if not closing (or first sample).
    pub fn update(&mut self, stamp_ns: i64, distance_m: Option<f64>) -> Option<f64> {
        let Some(d) = distance_m else {
            self.last = None;
            return None;
        };
        let prev = self.last.replace((stamp_ns, d));
        let (t0, d0) = prev?;
        let dt = (stamp_ns - t0) as f64 * 1e-9;
        if dt <= 0.0 {
            return None;
        }
        let closing = (d0 - d) / dt;
        (closing > 1e-3).then(|| d / closing)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nearest(
        depth: &[f32],
        w: usize,
        h: usize,
        k: [f64; 4],
        c: &Corridor,
    ) -> Result<Option<f64>, PlanningError> {
        DepthView::new(depth, w, h, k)?.nearest_obstacle(c)
    }

    #[test]
    fn wall_ahead_is_found_and_ground_is_not() {
        let (w, h) = (64usize, 32usize);
        let k = [32.0, 32.0, 31.5, 15.5];
        let c = Corridor::default();
        // A flat ground plane 1.65 m below the camera: depth z = f * h / (v - cy).
        let mut depth = vec![f32::INFINITY; w * h];
        for v in 16..h {
            for u in 0..w {
                depth[v * w + u] = (32.0 * DEFAULT_CAMERA_HEIGHT_M / (v as f64 - 15.5)) as f32;
            }
        }
        assert_eq!(nearest(&depth, w, h, k, &c), Ok(None));
        // A wall 12 m ahead filling the centre columns.
        for v in 0..h {
            for u in 28..36 {
                if (depth[v * w + u] as f64) > 12.0 {
                    depth[v * w + u] = 12.0;
                }
            }
        }
        assert_eq!(nearest(&depth, w, h, k, &c), Ok(Some(12.0)));
    }

    #[test]
    fn invalid_input_is_an_error_never_clear() {
        let (w, h) = (16usize, 8usize);
        let depth = vec![f32::INFINITY; w * h];
        let c = Corridor::default();
        let good = [8.0, 8.0, 7.5, 3.5];
        assert_eq!(nearest(&depth, w, h, good, &c), Ok(None));
        for i in 0..4 {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut k = good;
                k[i] = bad;
                assert!(
                    matches!(
                        nearest(&depth, w, h, k, &c),
                        Err(PlanningError::Calibration(_))
                    ),
                    "{k:?}"
                );
            }
        }
        for k in [[0.0, 8.0, 7.5, 3.5], [8.0, -1.0, 7.5, 3.5]] {
            assert!(nearest(&depth, w, h, k, &c).is_err(), "{k:?}");
        }
        assert!(matches!(
            nearest(&depth[1..], w, h, good, &c),
            Err(PlanningError::DepthSize { .. })
        ));
        assert!(matches!(
            nearest(&depth, usize::MAX, 2, good, &c),
            Err(PlanningError::DepthSize { expected: None, .. })
        ));
        let nan_corridor = Corridor {
            width_m: f64::NAN,
            ..c
        };
        assert!(matches!(
            nearest(&depth, w, h, good, &nan_corridor),
            Err(PlanningError::Corridor(_))
        ));
    }

    #[test]
    fn ttc_from_closing_speed() {
        let mut t = TimeToCollision::default();
        assert_eq!(t.update(0, Some(20.0)), None);
        // 2 m closer in 0.5 s: 4 m/s, 18 m left: 4.5 s.
        let ttc = t.update(500_000_000, Some(18.0)).unwrap();
        assert!((ttc - 4.5).abs() < 1e-9);
        assert_eq!(t.update(1_000_000_000, Some(19.0)), None);
    }
}
