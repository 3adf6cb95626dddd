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

    /// Width of the images at model resolution, pixels (0 for a drive without frames).
    fn model_width(&self) -> i64 {
        self.frames.first().map_or(0, |f| f.image.size()[2])
    }

    /// The same drive seen in a mirror (left and right swapped), for training augmentation:
    /// images and flow flipped left to right (the flow's x negated), the principal point
    /// mirrored (`cx -> W - 1 - cx`, pixel centres) and each pose reflected in the camera's
    /// y-z plane ([`mirror_pose`]), so every relative pose, and with it the view synthesis,
    /// stays consistent with the flipped images.
    pub fn mirrored(&self) -> Sequence {
        let frames = self
            .frames
            .iter()
            .map(|f| Frame {
                stamp_ns: f.stamp_ns,
                image: f.image.flip([2]),
                flow: mirror_flow(&f.flow),
                pose: f.pose.map(|p| mirror_pose(&p)),
                depth_gt: f.depth_gt.as_ref().map(|d| {
                    let w = self.source_size.0 as usize;
                    d.chunks(w.max(1))
                        .flat_map(|row| row.iter().rev().copied())
                        .collect()
                }),
            })
            .collect();
        Sequence {
            name: format!("{}~mirrored", self.name),
            frames,
            k: mirror_intrinsics(&self.k, self.model_width()),
            source_size: self.source_size,
        }
    }
}

/// A flow field (2 x H x W or B x 2 x H x W, pixels) in a mirror: flipped left to right, x
/// negated.
pub fn mirror_flow(flow: &Tensor) -> Tensor {
    flow.flip([-1])
        * Tensor::from_slice(&[-1f32, 1.0])
            .view([2, 1, 1])
            .to_kind(flow.kind())
            .to_device(flow.device())
}

/// Intrinsics (3 x 3) of the mirrored image `width` pixels wide: `cx -> width - 1 - cx` in the
/// pixel-centre convention, and the skew negated.
pub fn mirror_intrinsics(k: &Tensor, width: i64) -> Tensor {
    let m = k.copy();
    let cx = m.double_value(&[0, 2]);
    let skew = m.double_value(&[0, 1]);
    let _ = m.get(0).get(2).fill_((width - 1) as f64 - cx);
    let _ = m.get(0).get(1).fill_(-skew);
    m
}

/// `S T S` with `S = diag(-1, 1, 1)`: the pose of the mirrored camera in the mirrored world.
/// A proper rigid motion again (the two reflections cancel), and the relative pose of two
/// mirrored poses is the mirrored relative pose.
pub fn mirror_pose(p: &Isometry3<f64>) -> Isometry3<f64> {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    // S R S keeps the rotation angle and maps the axis (x, y, z) to (x, -y, -z).
    Isometry3::from_parts(
        Translation3::new(-t.x, t.y, t.z),
        UnitQuaternion::new_unchecked(Quaternion::new(q.w, q.i, -q.j, -q.k)),
    )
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
    Some(pose_tensor(&(s.inverse() * t)))
}

/// A rigid motion as a 4 x 4 homogeneous matrix (f32).
pub fn pose_tensor(p: &Isometry3<f64>) -> Tensor {
    let m = p.to_homogeneous();
    let v: Vec<f32> = (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32))
        .collect();
    Tensor::from_slice(&v).view([4, 4])
}

/// How [`ego_motion_of`] scales a rotation (radians): to a range like the translation's
/// metres at driving speeds over a window stride.
pub const EGO_ROTATION_SCALE: f64 = 10.0;

/// The ego-motion a forecaster with [`ModelConfig::ego_motion`] reads, for window frames
/// with camera poses `T_world_camera` (oldest first): a `window x 6` tensor (f32) whose row
/// `w` is `T_(w-1)_w` (frame w's camera in frame w-1's: translation in metres, x right, y
/// down, z forward, then the rotation's axis times its angle in radians, times
/// [`EGO_ROTATION_SCALE`]); row 0 is zeros (no step before the window).
pub fn ego_motion_of(poses: &[Isometry3<f64>]) -> Tensor {
    let mut v = vec![0f32; poses.len() * 6];
    for (w, pair) in poses.windows(2).enumerate() {
        let rel = pair[0].inverse() * pair[1];
        let t = rel.translation.vector;
        let r = rel.rotation.scaled_axis() * EGO_ROTATION_SCALE;
        let row = &mut v[(w + 1) * 6..(w + 2) * 6];
        for i in 0..3 {
            row[i] = t[i] as f32;
            row[3 + i] = r[i] as f32;
        }
    }
    Tensor::from_slice(&v).view([poses.len() as i64, 6])
}

/// [`ego_motion_of`] for the window frames `idx` of `seq`, of the mirrored drive with
/// `mirrored` ([`mirror_pose`]); `None` when one has no pose.
pub fn ego_motion(seq: &Sequence, idx: &[usize], mirrored: bool) -> Option<Tensor> {
    let poses: Option<Vec<Isometry3<f64>>> = idx
        .iter()
        .map(|&i| {
            let p = seq.frames[i].pose?;
            Some(if mirrored { mirror_pose(&p) } else { p })
        })
        .collect();
    Some(ego_motion_of(&poses?))
}

/// Window frame indices (oldest first) ending at `t`.
pub fn window(cfg: &ModelConfig, t: usize) -> Vec<usize> {
    (0..cfg.window)
        .map(|i| t - (cfg.window - 1 - i) * cfg.stride)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rigid_flow;
    use nalgebra::{Matrix4, Vector3};

    fn pose() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.4, -0.1, 1.3),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.02, -0.05, 0.01)),
        )
    }

    fn to_tensor(p: &Isometry3<f64>) -> Tensor {
        pose_tensor(p).unsqueeze(0)
    }

    #[test]
    fn ego_motion_is_each_frame_in_the_one_before_it() {
        // A camera turning left at 0.05 rad a step while it drives 2 m a step forward
        // (camera z), starting from an arbitrary pose in the world.
        let step = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 2.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, -0.05, 0.0)),
        );
        let mut poses = vec![pose()];
        for _ in 0..3 {
            let last = poses[poses.len() - 1];
            poses.push(last * step);
        }
        let e = ego_motion_of(&poses);
        assert_eq!(e.size(), [4, 6]);
        let row = |w: i64| Vec::<f32>::try_from(e.get(w)).expect("a row");
        assert_eq!(row(0), vec![0.0; 6]);
        for w in 1..4 {
            let r = row(w);
            let want = [0.0, 0.0, 2.0, 0.0, -0.05 * EGO_ROTATION_SCALE as f32, 0.0];
            for (a, b) in r.iter().zip(want) {
                assert!((a - b).abs() < 1e-5, "row {w}: {r:?}, want {want:?}");
            }
        }
        // Moving the whole drive in the world changes nothing.
        let moved: Vec<_> = poses.iter().map(|p| step.inverse() * pose() * p).collect();
        let d = (ego_motion_of(&moved) - &e).abs().max().double_value(&[]);
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn a_mirrored_pose_is_the_reflection_conjugate() {
        let s = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, 1.0, 1.0, 1.0));
        let p = pose();
        let want = s * p.to_homogeneous() * s;
        let got = mirror_pose(&p).to_homogeneous();
        assert!((got - want).abs().max() < 1e-12, "{got} vs {want}");
        let q = Isometry3::from_parts(
            Translation3::new(-2.0, 0.3, 7.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(-0.1, 0.3, 0.2)),
        );
        let rel = mirror_pose(&(q.inverse() * p)).to_homogeneous();
        let of_mirrored = (mirror_pose(&q).inverse() * mirror_pose(&p)).to_homogeneous();
        assert!((rel - of_mirrored).abs().max() < 1e-12);
    }

    /// The view synthesis' geometry of a mirrored scene is the mirror of the scene's: the
    /// rigid flow of the flipped depth under the mirrored pose and intrinsics is the
    /// mirrored rigid flow.
    #[test]
    fn the_mirrored_scene_moves_as_the_mirror_of_the_scene() {
        tch::manual_seed(3);
        let (h, w) = (16i64, 24i64);
        let depth = Tensor::rand([1, 1, h, w], (tch::Kind::Float, tch::Device::Cpu)) * 20.0 + 2.0;
        let k = Tensor::from_slice(&[20f32, 0.0, 9.3, 0.0, 21.0, 7.6, 0.0, 0.0, 1.0]).view([3, 3]);
        let flow = rigid_flow(&depth, &to_tensor(&pose()), &k.unsqueeze(0));
        let mirrored = rigid_flow(
            &depth.flip([3]),
            &to_tensor(&mirror_pose(&pose())),
            &mirror_intrinsics(&k, w).unsqueeze(0),
        );
        let want = mirror_flow(&flow.squeeze_dim(0));
        let err = (mirrored.squeeze_dim(0) - &want)
            .abs()
            .max()
            .double_value(&[]);
        assert!(err < 1e-3, "max difference {err} px");
        // And it is not the unmirrored flow (the scene is not symmetric).
        let diff = (&want - flow.squeeze_dim(0)).abs().max().double_value(&[]);
        assert!(diff > 0.1, "{diff}");
        assert!((mirror_intrinsics(&k, w).double_value(&[0, 2]) - (23.0 - 9.3)).abs() < 1e-5);
    }

    #[test]
    fn a_mirrored_sequence_flips_every_frame_and_mirrors_twice_to_itself() {
        tch::manual_seed(4);
        let frame = |i: i64| Frame {
            stamp_ns: i,
            image: Tensor::rand([3, 4, 6], (tch::Kind::Float, tch::Device::Cpu)),
            flow: Tensor::randn([2, 4, 6], (tch::Kind::Float, tch::Device::Cpu)),
            pose: Some(pose()),
            depth_gt: Some((0..6).map(|v| v as f32).collect()),
        };
        let seq = Sequence {
            name: "a".into(),
            frames: vec![frame(0), frame(1)],
            k: Tensor::from_slice(&[5f32, 0.0, 2.0, 0.0, 5.0, 1.5, 0.0, 0.0, 1.0]).view([3, 3]),
            source_size: (3, 2),
        };
        let m = seq.mirrored();
        assert_eq!(
            m.frames[0].depth_gt.as_deref(),
            Some(&[2f32, 1.0, 0.0, 5.0, 4.0, 3.0][..])
        );
        let img = &seq.frames[1].image;
        assert!(m.frames[1].image.double_value(&[0, 2, 5]) == img.double_value(&[0, 2, 0]));
        let back = m.mirrored();
        for (a, b) in seq.frames.iter().zip(&back.frames) {
            assert!(a.image.equal(&b.image));
            assert!(a.flow.allclose(&b.flow, 0.0, 0.0, false));
            let (pa, pb) = (a.pose.unwrap(), b.pose.unwrap());
            assert!((pa.to_homogeneous() - pb.to_homogeneous()).abs().max() < 1e-12);
        }
        assert!(seq.k.allclose(&back.k, 0.0, 1e-6, false));
        assert!(!seq.k.allclose(&m.k, 0.0, 1e-6, false));
    }
}
