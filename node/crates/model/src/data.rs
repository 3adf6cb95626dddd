//! Sequences of frames from bags, at the model's resolution, and the training samples built
//! from them. Training reads images, flow, camera info and /tf only; ground-truth depth is
//! loaded only for evaluation.

use super::config::ModelConfig;
use super::preprocess::{flow_tensor, image_tensor, k_tensor, scaled_intrinsics};
use anyhow::{bail, Context, Result};
use defnet_bag::{BagReader, MessageFilter};
use defnet_flow::{DisFlow, DisOptions, FlowStage, StageOutcome};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::tf2_msgs::TFMessage;
use defnet_msgs::topics;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// One camera frame at model resolution.
#[derive(Debug)]
pub struct Frame {
    pub stamp_ns: i64,
    /// 3 x H x W in [0, 1].
    pub image: Tensor,
    /// 2 x H x W, pixels of the model resolution: flow from the previous frame to this one, on
    /// the previous frame's grid.
    pub flow: Tensor,
    /// `T_world_camera` from /tf; `None` in drives recorded without odometry.
    pub pose: Option<Isometry3<f64>>,
    /// Ground-truth depth at the bag's resolution (metres), evaluation only.
    pub depth_gt: Option<Vec<f32>>,
}

/// A drive at model resolution.
#[derive(Debug)]
pub struct Sequence {
    pub name: String,
    pub frames: Vec<Frame>,
    /// Intrinsics at model resolution, 3 x 3 (ROS pixel-centre convention).
    pub k: Tensor,
    /// Size of the bag's images (and of depth_gt).
    pub source_size: (u32, u32),
}

/// Whether ground-truth depth may be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthLabels {
    /// Training: `/camera/depth_gt` is not even read from the bag.
    Never,
    Load,
}

fn pose_of(tf: &TFMessage) -> Option<Isometry3<f64>> {
    let t = tf
        .transforms
        .iter()
        .find(|t| t.child_frame_id == topics::CAMERA_FRAME)?;
    let (p, q) = (t.transform.translation, t.transform.rotation);
    Some(Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
    ))
}

/// Loads one bag as a sequence at the model's resolution. Frames need an image and a flow
/// field with the same stamp, and take the camera pose of that stamp when /tf has one.
pub fn load_sequence(bag: &Path, cfg: &ModelConfig, labels: DepthLabels) -> Result<Sequence> {
    load_sequence_with(bag, cfg, labels, None)
}

/// [`load_sequence`], with the flow computed from consecutive images by DIS when `builtin`
/// is given (the bag's flow topic is then not read, and its first image, which has no
/// predecessor, is no frame), as the node does with `flow.source: builtin`.
pub fn load_sequence_with(
    bag: &Path,
    cfg: &ModelConfig,
    labels: DepthLabels,
    builtin: Option<DisOptions>,
) -> Result<Sequence> {
    let reader = BagReader::open(bag)?;
    let mut wanted = vec![topics::IMAGE, topics::TF, topics::CAMERA_INFO];
    if builtin.is_none() {
        wanted.push(topics::FLOW);
    }
    if labels == DepthLabels::Load {
        wanted.push(topics::DEPTH_GT);
    }
    let mut images: BTreeMap<i64, Image> = BTreeMap::new();
    let mut flows: BTreeMap<i64, Image> = BTreeMap::new();
    let mut depths: BTreeMap<i64, Image> = BTreeMap::new();
    let mut poses: BTreeMap<i64, Isometry3<f64>> = BTreeMap::new();
    let mut info: Option<CameraInfo> = None;
    for msg in reader.messages(MessageFilter::all().topics(wanted.iter().copied())) {
        let msg = msg?;
        match msg.channel.topic.as_str() {
            topics::IMAGE => {
                let m: Image = msg.decode()?;
                images.insert(m.header.stamp.as_nanos(), m);
            }
            topics::FLOW => {
                let m: Image = msg.decode()?;
                flows.insert(m.header.stamp.as_nanos(), m);
            }
            topics::DEPTH_GT => {
                let m: Image = msg.decode()?;
                depths.insert(m.header.stamp.as_nanos(), m);
            }
            topics::TF => {
                let m: TFMessage = msg.decode()?;
                if let (Some(pose), Some(t)) = (pose_of(&m), m.transforms.first()) {
                    poses.insert(t.header.stamp.as_nanos(), pose);
                }
            }
            topics::CAMERA_INFO if info.is_none() => info = Some(msg.decode()?),
            _ => {}
        }
    }
    if let Some(o) = builtin {
        flows = builtin_flows(&images, o).with_context(|| format!("{}", bag.display()))?;
    }
    let info = info.with_context(|| format!("{}: no {}", bag.display(), topics::CAMERA_INFO))?;
    let (sw, sh) = (info.width, info.height);
    let (h, w) = (cfg.height, cfg.width);
    let k = k_tensor(scaled_intrinsics(&info, w, h));
    let mut frames = Vec::new();
    for (stamp, image) in &images {
        let Some(flow) = flows.get(stamp) else {
            continue;
        };
        if (image.width, image.height) != (sw, sh) || (flow.width, flow.height) != (sw, sh) {
            bail!(
                "{}: image, flow and camera_info sizes differ at {stamp}",
                bag.display()
            );
        }
        let (f, _) = flow_tensor(flow, h, w)?;
        let depth_gt = match depths.get(stamp) {
            Some(d) => Some(d.to_f32(Encoding::F32C1)?),
            None => None,
        };
        frames.push(Frame {
            stamp_ns: *stamp,
            image: image_tensor(image, h, w)?,
            flow: f,
            pose: poses.get(stamp).copied(),
            depth_gt,
        });
    }
    if frames.len() < 2 {
        bail!(
            "{}: fewer than 2 frames with both an image and a flow field",
            bag.display()
        );
    }
    let name = bag
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(Sequence {
        name,
        frames,
        k,
        source_size: (sw, sh),
    })
}

/// DIS flow of each image from its predecessor, keyed by the later image's stamp.
fn builtin_flows(images: &BTreeMap<i64, Image>, o: DisOptions) -> Result<BTreeMap<i64, Image>> {
    let mut stage = FlowStage::new(DisFlow::new(o)?);
    let mut flows = BTreeMap::new();
    for (stamp, image) in images {
        if let StageOutcome::Flow(f) = stage.push(image, i64::MAX)? {
            flows.insert(*stamp, f);
        }
    }
    Ok(flows)
}

impl Sequence {
    /// Whether every frame has a camera pose (odometry-trained view synthesis needs them).
    pub fn has_poses(&self) -> bool {
        self.frames.iter().all(|f| f.pose.is_some())
    }
}

/// Whether `bag` records camera poses on /tf (reads that topic only, up to the first).
pub fn bag_has_poses(bag: &Path) -> Result<bool> {
    let reader = BagReader::open(bag)?;
    for msg in reader.messages(MessageFilter::all().topics([topics::TF])) {
        let m: TFMessage = msg?.decode()?;
        if pose_of(&m).is_some() {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Bags of a dataset folder for `split` (`train`, `val`, `test`): from `manifest.json` when
/// there is one; otherwise every bag in the folder (or the path itself if it is one bag).
pub fn dataset_bags(path: &Path, split: &str) -> Result<Vec<PathBuf>> {
    let manifest = path.join("manifest.json");
    if manifest.is_file() {
        let m: defnet_synth::Manifest = serde_json::from_str(&std::fs::read_to_string(&manifest)?)?;
        return Ok(m
            .sequences
            .iter()
            .filter(|s| s.split == split)
            .map(|s| path.join(&s.name))
            .collect());
    }
    if path.is_file() || path.join("metadata.yaml").is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut bags: Vec<PathBuf> = std::fs::read_dir(path)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("metadata.yaml").is_file() || p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    bags.sort();
    Ok(bags)
}

/// `T_source_target` (4 x 4 tensor) mapping camera points of frame `target` into frame
/// `source`; `None` when either frame has no pose.
pub fn relative_pose(seq: &Sequence, source: usize, target: usize) -> Option<Tensor> {
    let (s, t) = (seq.frames[source].pose?, seq.frames[target].pose?);
    let m = (s.inverse() * t).to_homogeneous();
    let v: Vec<f32> = (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32))
        .collect();
    Some(Tensor::from_slice(&v).view([4, 4]))
}

/// Window frame indices (oldest first) ending at `t`.
pub fn window(cfg: &ModelConfig, t: usize) -> Vec<usize> {
    (0..cfg.window)
        .map(|i| t - (cfg.window - 1 - i) * cfg.stride)
        .collect()
}
