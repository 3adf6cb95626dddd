//! The ego vehicle's drive: a speed profile with cruising, braking, stops and starts along the
//! road, a camera at a fixed height with small pitch and roll jitter.

use super::road::Road;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Integration step of the speed profile, seconds.
const DT: f64 = 1e-3;

/// Rotation from the camera optical frame (x right, y down, z forward) to the vehicle body
/// frame (x forward, y left, z up).
pub fn body_from_optical() -> UnitQuaternion<f64> {
    let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// The ego drive: arc length along the road and camera pose as functions of time.
#[derive(Debug, Clone)]
pub struct EgoDrive {
    /// Arc length at t = 0, metres.
    s_start: f64,
    /// Arc length at `i * DT` seconds from the start.
    s_table: Vec<f64>,
    /// Speed before t = 0 (the drive extends backwards at constant speed).
    v_start: f64,
    pub lateral: f64,
    pub camera_height: f64,
    jitter: [(f64, f64, f64); 4],
}

impl EgoDrive {
    /// A drive of `duration` seconds. With `stops`, it brakes to standstill at least once
    /// when the drive is longer than 4 s.
    pub fn generate(
        seed: u64,
        duration: f64,
        lateral: f64,
        camera_height: f64,
        stops: bool,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x05EE_DE60);
        let v_start = rng.random_range(6.0..12.0);
        // Phases of (target speed, acceleration magnitude, hold time at target).
        let mut phases = Vec::new();
        let mut t = 0.0;
        if stops && duration > 4.0 {
            // One stop for sure, standing still from about 30-60 % of the drive.
            let decel = rng.random_range(2.5..3.5);
            let standstill = rng.random_range(0.3..0.6) * duration;
            let cruise = (standstill - v_start / decel).max(0.0);
            phases.push((v_start, 1.0, cruise));
            phases.push((0.0, decel, rng.random_range(1.0..2.0)));
            t = standstill + 2.0;
        }
        while t < duration + 5.0 {
            let stop = stops && rng.random_bool(0.2);
            let target: f64 = if stop {
                0.0
            } else {
                rng.random_range(4.0..14.0)
            };
            let accel = rng.random_range(1.2..3.0);
            let hold = if stop {
                rng.random_range(1.0..2.5)
            } else {
                rng.random_range(1.5..5.0)
            };
            phases.push((target, accel, hold));
            t += hold + 3.0;
        }
        let n = (duration / DT).ceil() as usize + 2;
        let mut s_table = Vec::with_capacity(n);
        let (mut s, mut v): (f64, f64) = (0.0, v_start);
        let (mut phase, mut held) = (0usize, 0.0);
        for _ in 0..n {
            s_table.push(s);
            let (target, accel, hold) = phases[phase.min(phases.len() - 1)];
            if (v - target).abs() < 1e-9 {
                held += DT;
                if held >= hold {
                    phase += 1;
                    held = 0.0;
                }
            } else {
                v += (target - v).clamp(-accel * DT, accel * DT);
            }
            s += v * DT;
        }
        let mut jitter = [(0.0, 0.0, 0.0); 4];
        for j in &mut jitter {
            *j = (
                rng.random_range(0.0015..0.005),
                rng.random_range(0.7..3.5),
                rng.random_range(0.0..6.3),
            );
        }
        EgoDrive {
            s_start: 20.0,
            s_table,
            v_start,
            lateral,
            camera_height,
            jitter,
        }
    }

    /// A camera standing still at arc length `s`, with no jitter (for tests with known geometry).
    pub fn stationary(s: f64, lateral: f64, camera_height: f64) -> Self {
        EgoDrive {
            s_start: s,
            s_table: vec![0.0, 0.0],
            v_start: 0.0,
            lateral,
            camera_height,
            jitter: [(0.0, 1.0, 0.0); 4],
        }
    }

    /// Arc length along the road at `time` seconds (linear between table entries).
    pub fn s(&self, time: f64) -> f64 {
        if time <= 0.0 {
            return self.s_start + self.v_start * time;
        }
        let x = time / DT;
        let i = (x.floor() as usize).min(self.s_table.len() - 2);
        let f = (x - i as f64).min(1.0);
        self.s_start + self.s_table[i] + (self.s_table[i + 1] - self.s_table[i]) * f
    }

    /// Speed at `time`, m/s.
    pub fn speed(&self, time: f64) -> f64 {
        (self.s(time + 0.005) - self.s(time - 0.005)) / 0.01
    }

    /// Distance driven in `duration` seconds.
    pub fn distance(&self, duration: f64) -> f64 {
        self.s(duration) - self.s(0.0)
    }

    /// `T_world_camera`: the camera optical frame's pose in the world (maps camera points to world points).
    pub fn camera_pose(&self, road: &Road, time: f64) -> Isometry3<f64> {
        let s = self.s(time);
        let (c, heading) = road.pose(s);
        let p = c + nalgebra::Vector2::new(-heading.sin(), heading.cos()) * self.lateral;
        let wave =
            |(a, f, ph): (f64, f64, f64)| a * (2.0 * std::f64::consts::PI * f * time + ph).sin();
        let pitch = wave(self.jitter[0]) + 0.5 * wave(self.jitter[1]);
        let roll = wave(self.jitter[2]);
        let yaw = heading + 0.3 * wave(self.jitter[3]);
        let bounce = 2.0 * wave(self.jitter[1]);
        let body = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let translation = Translation3::from(Vector3::new(p.x, p.y, self.camera_height + bounce));
        Isometry3::from_parts(translation, body * body_from_optical())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn optical_axes_map_to_body_axes() {
        let q = body_from_optical();
        assert!((q * Vector3::z() - Vector3::x()).norm() < 1e-12); // forward
        assert!((q * Vector3::x() + Vector3::y()).norm() < 1e-12); // right = -left
        assert!((q * Vector3::y() + Vector3::z()).norm() < 1e-12); // down = -up
    }

    #[test]
    fn drive_stops_and_restarts() {
        let d = EgoDrive::generate(
            4,
            20.0,
            -1.6,
            defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
            true,
        );
        let speeds: Vec<f64> = (0..200).map(|i| d.speed(i as f64 * 0.1)).collect();
        assert!(speeds.iter().any(|&v| v < 1e-6), "never stopped");
        let first_stop = speeds.iter().position(|&v| v < 1e-6).unwrap();
        assert!(
            speeds[first_stop..].iter().any(|&v| v > 2.0),
            "never restarted"
        );
        assert!(speeds.iter().all(|&v| (0.0..=14.5).contains(&v)));
        // Arc length never decreases and is continuous through t = 0.
        assert!((0..199).all(|i| d.s(i as f64 * 0.1 + 0.1) >= d.s(i as f64 * 0.1)));
        assert!((d.s(1e-4) - d.s(-1e-4)).abs() < 0.01);
    }
}
