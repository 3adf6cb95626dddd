//! A small analytic drive for the bundled sample bag: a camera moving straight ahead over a
//! textured ground plane towards a textured wall, with exact depth and flow.
//!
//! This is a placeholder world with closed-form ground truth until the synthetic-world
//! generator (`defnet synth`) lands; it exercises every input topic the node reads.

use crate::bag::{BagError, BagWriter, QosProfile, WriteSummary};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::geometry_msgs::{Transform, TransformStamped, Vector3};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::std_msgs::Header;
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::RosMessage;
use std::path::Path;

/// Topic names of camera inputs and ground truth, as recorded in bags.
pub mod topics {
    pub const IMAGE: &str = "/camera/image_raw";
    pub const CAMERA_INFO: &str = "/camera/camera_info";
    pub const FLOW: &str = "/camera/flow";
    pub const DEPTH_GT: &str = "/camera/depth_gt";
    pub const TF: &str = "/tf";
}

/// Frame ids used by generated bags.
pub const WORLD_FRAME: &str = "world";
pub const CAMERA_FRAME: &str = "camera_optical_frame";

/// Parameters of the sample drive. Distances in metres, times in seconds.
#[derive(Debug, Clone)]
pub struct SampleDrive {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub fps: f64,
    /// Camera height above the ground plane.
    pub camera_height: f64,
    /// Forward speed.
    pub speed: f64,
    /// Distance of the wall from the starting position.
    pub wall_distance: f64,
    /// Stamp of the first frame, nanoseconds since the epoch.
    pub start_ns: u64,
}

impl Default for SampleDrive {
    fn default() -> Self {
        SampleDrive {
            width: 256,
            height: 128,
            frames: 30,
            fps: 10.0,
            camera_height: 1.65,
            speed: 8.0,
            wall_distance: 40.0,
            start_ns: 1_765_000_000_000_000_000,
        }
    }
}

/// Procedural texture in [0, 1]^3 on surface coordinates (metres).
fn texture(a: f64, b: f64, seed: f64) -> [f64; 3] {
    let checker = if ((a * 2.0).floor() + (b * 2.0).floor()) as i64 % 2 == 0 {
        0.15
    } else {
        -0.15
    };
    let fine = 0.12 * (a * 7.3 + seed).sin() * (b * 5.1 - seed).cos();
    let coarse = 0.1 * (a * 0.9 + b * 0.7 + seed).sin();
    let base = 0.5 + checker + fine + coarse;
    [base, 0.9 * base + 0.05 * (b * 3.0).sin(), 0.8 * base + 0.1]
}

impl SampleDrive {
    fn intrinsics(&self) -> (f64, f64, f64, f64) {
        // KITTI-like horizontal field of view (about 81 degrees).
        let f = 0.58 * self.width as f64;
        (f, f, self.width as f64 / 2.0, self.height as f64 / 2.0)
    }

    /// Camera position along the world z axis at frame `i`.
    fn position(&self, i: u32) -> f64 {
        self.speed * i as f64 / self.fps
    }

    /// Depth (metres along the optical axis) and texture of the surface seen through pixel
    /// centre (u, v) from a camera at world z = `z`.
    fn cast(&self, u: f64, v: f64, z: f64) -> (f64, [f64; 3]) {
        let (fx, fy, cx, cy) = self.intrinsics();
        let (dx, dy) = ((u - cx) / fx, (v - cy) / fy);
        let wall = self.wall_distance - z;
        let ground = if dy > 0.0 {
            self.camera_height / dy
        } else {
            f64::INFINITY
        };
        if ground < wall {
            (ground, texture(dx * ground, z + ground, 0.3))
        } else {
            (wall, texture(dx * wall, dy * wall, 1.7))
        }
    }

    /// Writes the drive as a bag (a folder, or one file when `out` ends in `.mcap`).
    pub fn write(&self, out: &Path) -> Result<WriteSummary, BagError> {
        let (fx, fy, cx, cy) = self.intrinsics();
        let (w, h) = (self.width, self.height);
        let mut bag = BagWriter::create(out)?;
        let image_t = bag.add_topic(topics::IMAGE, Image::TYPE, QosProfile::sensor_data())?;
        let info_t = bag.add_topic(
            topics::CAMERA_INFO,
            CameraInfo::TYPE,
            QosProfile::sensor_data(),
        )?;
        let flow_t = bag.add_topic(topics::FLOW, Image::TYPE, QosProfile::sensor_data())?;
        let depth_t = bag.add_topic(topics::DEPTH_GT, Image::TYPE, QosProfile::sensor_data())?;
        let tf_t = bag.add_topic(topics::TF, TFMessage::TYPE, QosProfile::reliable(100))?;
        let period_ns = (1e9 / self.fps).round() as u64;
        let other = |e: defnet_msgs::ImageError| BagError::Write {
            path: out.into(),
            why: e.to_string(),
        };
        for i in 0..self.frames {
            let t_ns = self.start_ns + i as u64 * period_ns;
            let header = Header {
                stamp: Time::from_nanos(t_ns as i64),
                frame_id: CAMERA_FRAME.into(),
            };
            let z = self.position(i);
            let mut rgb = Vec::with_capacity((w * h * 3) as usize);
            let mut depth = Vec::with_capacity((w * h) as usize);
            let mut flow = Vec::with_capacity((w * h * 2) as usize);
            for v in 0..h {
                for u in 0..w {
                    let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
                    let (d, c) = self.cast(uf, vf, z);
                    rgb.extend(c.iter().map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
                    depth.push(d as f32);
                    // Flow from frame i-1 to i on frame i-1's grid: the camera moved forward by
                    // `step`, so a static point at depth d is at depth d - step.
                    let (du, dv) = if i == 0 {
                        (0.0, 0.0)
                    } else {
                        let step = z - self.position(i - 1);
                        let (d0, _) = self.cast(uf, vf, z - step);
                        let (x, y) = ((uf - cx) / fx * d0, (vf - cy) / fy * d0);
                        let d1 = d0 - step;
                        (fx * x / d1 + cx - uf, fy * y / d1 + cy - vf)
                    };
                    flow.push(du as f32);
                    flow.push(dv as f32);
                }
            }
            let image =
                Image::from_bytes(header.clone(), w, h, Encoding::Rgb8, rgb).map_err(other)?;
            let depth =
                Image::from_f32(header.clone(), w, h, Encoding::F32C1, &depth).map_err(other)?;
            let flow =
                Image::from_f32(header.clone(), w, h, Encoding::F32C2, &flow).map_err(other)?;
            let info = CameraInfo::pinhole(header.clone(), w, h, fx, fy, cx, cy);
            let tf = TFMessage {
                transforms: vec![TransformStamped {
                    header: Header {
                        stamp: header.stamp,
                        frame_id: WORLD_FRAME.into(),
                    },
                    child_frame_id: CAMERA_FRAME.into(),
                    transform: Transform {
                        translation: Vector3 { x: 0.0, y: 0.0, z },
                        ..Default::default()
                    },
                }],
            };
            bag.write(image_t, t_ns, &image)?;
            bag.write(info_t, t_ns, &info)?;
            bag.write(flow_t, t_ns, &flow)?;
            bag.write(depth_t, t_ns, &depth)?;
            bag.write(tf_t, t_ns, &tf)?;
        }
        bag.finish()
    }
}
