//! Writing rendered drives as bags, one sequence per bag, and datasets of many sequences with
//! a manifest and a train/val/test split by scene seed.

use super::ego::EgoDrive;
use super::render::{Camera, Scene};
use super::world::{World, WorldParams};
use defnet_bag::{BagError, BagWriter, QosProfile};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::geometry_msgs::{Quaternion, Transform, TransformStamped, Vector3};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::std_msgs::Header;
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::topics;
use defnet_msgs::RosMessage;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Stamp of the first frame of every generated drive, nanoseconds since the epoch.
pub const START_NS: u64 = 1_765_000_000_000_000_000;

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SynthParams {
    pub width: u32,
    pub height: u32,
    /// Frames per second.
    pub fps: f64,
    pub frames: u32,
    /// Camera height above the road, metres.
    pub camera_height: f64,
    /// Whether drives include stops.
    pub stops: bool,
    /// Whether the traffic moves. Without, every vehicle stays where it is at the start and
    /// the one ahead in the ego's lane is left out: a static world, where only the ego moves
    /// (what a forecast can get from the ego-motion alone). Manifests from before it: moving.
    #[serde(default = "moving")]
    pub traffic: bool,
}

fn moving() -> bool {
    true
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            width: 256,
            height: 128,
            fps: 10.0,
            frames: 100,
            camera_height: defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M,
            stops: true,
            traffic: true,
        }
    }
}

/// Why [`SynthParams`] cannot be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidSynthParams {
    #[error("image must be at least 16x16, got {0}x{1}")]
    TooSmall(u32, u32),
    #[error("fps and frames must be positive, got {0} fps and {1} frames")]
    NoFrames(f64, u32),
    #[error("the camera height must be positive metres, got {0}")]
    CameraHeight(f64),
}

impl SynthParams {
    /// Checks what the types alone do not.
    pub fn validate(&self) -> Result<(), InvalidSynthParams> {
        if self.width < 16 || self.height < 16 {
            return Err(InvalidSynthParams::TooSmall(self.width, self.height));
        }
        if !(self.fps > 0.0 && self.fps.is_finite()) || self.frames == 0 {
            return Err(InvalidSynthParams::NoFrames(self.fps, self.frames));
        }
        if !(self.camera_height > 0.0 && self.camera_height.is_finite()) {
            return Err(InvalidSynthParams::CameraHeight(self.camera_height));
        }
        Ok(())
    }
}

/// One generated sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceInfo {
    /// Bag folder name (relative to the dataset folder).
    pub name: String,
    /// Scene seed.
    pub seed: u64,
    /// `train`, `val` or `test`.
    pub split: String,
    pub frames: u32,
    /// Distance driven, metres.
    pub distance: f64,
    pub moving_objects: usize,
}

/// `manifest.json` of a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub generator: String,
    pub params: SynthParams,
    pub sequences: Vec<SequenceInfo>,
}

/// Result of rendering and writing one sequence.
#[derive(Debug, Clone)]
pub struct Written {
    pub info: SequenceInfo,
    /// Time spent ray casting (image, depth, flow and occlusion), excluding bag writing.
    pub render_seconds: f64,
}

fn transform(pose: &Isometry3<f64>) -> Transform {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    Transform {
        translation: Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        rotation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// The world, ego drive and camera of scene `seed`.
pub fn build_scene(params: &SynthParams, seed: u64) -> (World, EgoDrive, Camera) {
    let duration = params.frames as f64 / params.fps;
    let camera = Camera::kitti_like(params.width, params.height);
    // The ego drives the inner lane of its direction; the road is built long enough for the drive.
    let probe = World::generate(
        seed,
        WorldParams {
            length: 0.0,
            curve_probability: 0.6,
        },
    );
    let ego = EgoDrive::generate(
        seed,
        duration,
        probe.section.lane_centre(0),
        params.camera_height,
        params.stops,
    );
    let length = ego.s(duration) + 150.0;
    let world = World::generate(
        seed,
        WorldParams {
            length,
            curve_probability: 0.6,
        },
    );
    let world = if params.traffic {
        world
    } else {
        world.without_traffic()
    };
    (world, ego, camera)
}

/// Renders the sequence of scene `seed` and writes it as a bag at `out`; `on_frame` is called
/// after each frame (for progress bars).
pub fn write_sequence(
    params: &SynthParams,
    seed: u64,
    out: &Path,
    mut on_frame: impl FnMut(),
) -> Result<Written, BagError> {
    let duration = params.frames as f64 / params.fps;
    let (world, ego, camera) = build_scene(params, seed);
    let scene = Scene {
        world: &world,
        ego: &ego,
        camera,
    };

    let err = |e: defnet_msgs::ImageError| BagError::Write {
        path: out.into(),
        why: e.to_string(),
    };
    let mut bag = BagWriter::create(out)?;
    let image_t = bag.add_topic(topics::IMAGE, Image::TYPE, QosProfile::sensor_data())?;
    let info_t = bag.add_topic(
        topics::CAMERA_INFO,
        CameraInfo::TYPE,
        QosProfile::sensor_data(),
    )?;
    let flow_t = bag.add_topic(topics::FLOW, Image::TYPE, QosProfile::sensor_data())?;
    let occ_t = bag.add_topic(
        topics::FLOW_OCCLUSION,
        Image::TYPE,
        QosProfile::sensor_data(),
    )?;
    let depth_t = bag.add_topic(topics::DEPTH_GT, Image::TYPE, QosProfile::sensor_data())?;
    let tf_t = bag.add_topic(topics::TF, TFMessage::TYPE, QosProfile::reliable(100))?;
    let period_ns = (1e9 / params.fps).round() as u64;
    let (w, h) = (params.width, params.height);
    let mut render_seconds = 0.0;
    // Frame -1 exists only so that frame 0 has a flow field too.
    let mut prev = scene.render(&scene.snapshot(-1.0 / params.fps));
    for i in 0..params.frames {
        let time = i as f64 / params.fps;
        let started = std::time::Instant::now();
        let snap = scene.snapshot(time);
        let frame = scene.render(&snap);
        let flow = scene.flow(&prev, &snap);
        render_seconds += started.elapsed().as_secs_f64();
        let t_ns = START_NS + i as u64 * period_ns;
        let header = Header {
            stamp: Time::from_nanos(t_ns as i64),
            frame_id: topics::CAMERA_FRAME.into(),
        };
        let image = Image::from_bytes(header.clone(), w, h, Encoding::Rgb8, frame.rgb.clone())
            .map_err(err)?;
        let depth =
            Image::from_f32(header.clone(), w, h, Encoding::F32C1, &frame.depth).map_err(err)?;
        let flow_img =
            Image::from_f32(header.clone(), w, h, Encoding::F32C2, &flow.flow).map_err(err)?;
        let occ =
            Image::from_bytes(header.clone(), w, h, Encoding::Mono8, flow.occluded).map_err(err)?;
        // ROS puts pixel centres at integer coordinates; the renderer at half-integers.
        let info = CameraInfo::pinhole(
            header.clone(),
            w,
            h,
            camera.fx,
            camera.fy,
            camera.cx - 0.5,
            camera.cy - 0.5,
        );
        let tf = TFMessage {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp: header.stamp,
                    frame_id: topics::WORLD_FRAME.into(),
                },
                child_frame_id: topics::CAMERA_FRAME.into(),
                transform: transform(&frame.camera_pose),
            }],
        };
        bag.write(image_t, t_ns, &image)?;
        bag.write(info_t, t_ns, &info)?;
        bag.write(flow_t, t_ns, &flow_img)?;
        bag.write(occ_t, t_ns, &occ)?;
        bag.write(depth_t, t_ns, &depth)?;
        bag.write(tf_t, t_ns, &tf)?;
        prev = frame;
        on_frame();
    }
    bag.finish()?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(Written {
        info: SequenceInfo {
            name,
            seed,
            split: String::new(),
            frames: params.frames,
            distance: ego.distance(duration),
            moving_objects: world.objects.iter().filter(|o| o.is_moving()).count(),
        },
        render_seconds,
    })
}

/// Split of a scene: its seed alone decides, so a scene is in the same split in every dataset.
/// About 80 % train, 10 % val, 10 % test.
pub fn split_of(seed: u64) -> &'static str {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    match (z ^ (z >> 31)) % 10 {
        0 => "test",
        1 => "val",
        _ => "train",
    }
}

/// Scene seed of sequence `index` of a dataset generated with `seed`.
pub fn sequence_seed(seed: u64, index: u32) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(index as u64)
}

/// Writes `count` sequences as `out/seq_NNNN/` bag folders and `out/manifest.json`.
pub fn write_dataset(
    params: &SynthParams,
    seed: u64,
    count: u32,
    out: &Path,
    on_frame: impl FnMut(),
) -> Result<Manifest, BagError> {
    write_dataset_split(params, seed, count, out, None, on_frame)
}

/// [`write_dataset`], rendering only the scenes of `split` when given (the same scenes, names
/// and splits as the full dataset: e.g. its test scenes at another resolution).
pub fn write_dataset_split(
    params: &SynthParams,
    seed: u64,
    count: u32,
    out: &Path,
    split: Option<&str>,
    mut on_frame: impl FnMut(),
) -> Result<Manifest, BagError> {
    std::fs::create_dir_all(out).map_err(|e| BagError::io(out, e))?;
    let mut sequences = Vec::new();
    for i in 0..count {
        let s = sequence_seed(seed, i);
        if split.is_some_and(|want| want != split_of(s)) {
            continue;
        }
        let path: PathBuf = out.join(format!("seq_{i:04}"));
        let mut w = write_sequence(params, s, &path, &mut on_frame)?;
        w.info.split = split_of(s).into();
        sequences.push(w.info);
    }
    let manifest = Manifest {
        generator: format!("defnet synth {}", env!("CARGO_PKG_VERSION")),
        params: *params,
        sequences,
    };
    let path = out.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| BagError::Write {
        path: path.clone(),
        why: e.to_string(),
    })?;
    std::fs::write(&path, text).map_err(|e| BagError::io(path, e))?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_written_before_the_static_world_read_as_moving_traffic() {
        let mut json = serde_json::to_value(SynthParams::default()).expect("params serialise");
        let removed = json
            .as_object_mut()
            .and_then(|o| o.remove("traffic"))
            .expect("a traffic field");
        assert_eq!(removed, serde_json::Value::Bool(true));
        let read: SynthParams = serde_json::from_value(json).expect("an older manifest's params");
        assert!(read.traffic);
        assert_eq!(read, SynthParams::default());
    }
}
