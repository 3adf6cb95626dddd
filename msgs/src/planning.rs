//! What a planner takes from a forecast depth map: the nearest obstacle in a corridor ahead
//! of the vehicle, and the time to reach it. Camera coordinates: x right, y down, z forward,
//! metres.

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

impl Default for Corridor {
    fn default() -> Self {
        Corridor {
            width_m: 2.0,
            camera_height_m: 1.65,
            min_height_m: 0.3,
            max_height_m: 2.5,
            max_range_m: 80.0,
            min_pixels: 4,
        }
    }
}

/// Distance (along z, metres) to the nearest obstacle in `corridor`: the `min_pixels`-th
/// nearest point inside it. `depth` is `width` x `height` row-major, intrinsics
/// `[fx, fy, cx, cy]` of that size. `None` when the corridor is clear.
pub fn nearest_obstacle(
    depth: &[f32],
    width: usize,
    height: usize,
    [fx, fy, cx, cy]: [f64; 4],
    corridor: &Corridor,
) -> Option<f64> {
    let mut zs: Vec<f64> = Vec::new();
    for v in 0..height {
        let ry = (v as f64 - cy) / fy;
        for u in 0..width {
            let z = depth.get(v * width + u).copied().unwrap_or(f32::NAN) as f64;
            if !(z.is_finite() && z > 0.0 && z <= corridor.max_range_m) {
                continue;
            }
            let x = (u as f64 - cx) / fx * z;
            let above_ground = corridor.camera_height_m - ry * z;
            if x.abs() <= corridor.width_m / 2.0
                && above_ground >= corridor.min_height_m
                && above_ground <= corridor.max_height_m
            {
                zs.push(z);
            }
        }
    }
    if zs.len() < corridor.min_pixels.max(1) {
        return None;
    }
    let i = corridor.min_pixels.max(1) - 1;
    zs.select_nth_unstable_by(i, f64::total_cmp);
    Some(zs[i])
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

    #[test]
    fn wall_ahead_is_found_and_ground_is_not() {
        let (w, h) = (64usize, 32usize);
        let k = [32.0, 32.0, 31.5, 15.5];
        let c = Corridor::default();
        // A flat ground plane 1.65 m below the camera: depth z = f * h / (v - cy).
        let mut depth = vec![f32::INFINITY; w * h];
        for v in 16..h {
            for u in 0..w {
                depth[v * w + u] = (32.0 * 1.65 / (v as f64 - 15.5)) as f32;
            }
        }
        assert_eq!(nearest_obstacle(&depth, w, h, k, &c), None);
        // A wall 12 m ahead filling the centre columns.
        for v in 0..h {
            for u in 28..36 {
                if (depth[v * w + u] as f64) > 12.0 {
                    depth[v * w + u] = 12.0;
                }
            }
        }
        assert_eq!(nearest_obstacle(&depth, w, h, k, &c), Some(12.0));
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
