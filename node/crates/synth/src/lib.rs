//! `defnet synth`: a procedural urban driving world rendered by exact ray casting from a moving
//! camera, with exact depth, optical flow, occlusion and poses, written as rosbag2 bags.
//!
//! Conventions: world frame z up (REP 103); depth in metres along the optical axis with +inf
//! for the sky (REP 118: too far to measure); flow for frame t on frame t-1's grid, pointing
//! forward, pixels; `/tf` carries `T_world_camera` (`header.frame_id` world, `child_frame_id`
//! the camera optical frame). CameraInfo's K uses ROS's convention that pixel centres sit at
//! integer coordinates, so its `cx`, `cy` are this renderer's minus 0.5.

pub mod dataset;
pub mod ego;
pub mod geometry;
pub mod render;
pub mod road;
pub mod texture;
pub mod world;

pub use dataset::{
    build_scene, write_dataset, write_sequence, Manifest, SequenceInfo, SynthParams,
};
