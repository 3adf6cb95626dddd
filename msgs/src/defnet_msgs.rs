//! `defnet_msgs`: the forecast message. Its `.msg` file (in `msgs/ros/defnet_msgs/`, a ROS 2
//! package that C++/Python nodes can build) is the definition this crate uses.

use crate::builtin_interfaces::{Time, TIME};
use crate::schema::ros_message;
use crate::sensor_msgs::{Image, IMAGE};
use crate::std_msgs::{Header, HEADER};
use serde::{Deserialize, Serialize};

/// How the depth of a forecast is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ScaleMode {
    /// Correct up to an unknown global factor (self-supervised with a learned pose).
    Relative = 0,
    /// Metres: the model was trained with odometry poses.
    MetricOdometry = 1,
    /// Metres: rescaled so the fitted ground plane lies at the known camera height.
    MetricCameraHeight = 2,
}

impl ScaleMode {
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(ScaleMode::Relative),
            1 => Some(ScaleMode::MetricOdometry),
            2 => Some(ScaleMode::MetricCameraHeight),
            _ => None,
        }
    }
}

/// A depth forecast for the frame `horizon_frames` ahead of `source_stamp`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthForecast {
    /// `stamp`: the target time; `frame_id`: the camera optical frame.
    pub header: Header,
    /// Stamp of the newest observed frame the forecast was made from.
    pub source_stamp: Time,
    /// Horizon k in frames.
    pub horizon_frames: u32,
    /// Horizon in seconds (k times the measured frame period).
    pub horizon_sec: f64,
    /// 32FC1 depth in metres along the optical axis (REP 118).
    pub depth: Image,
    /// Lower bound of the model's depth range, metres.
    pub min_depth: f32,
    /// Upper bound of the model's depth range, metres.
    pub max_depth: f32,
    /// One of the `SCALE_*` constants, see [`ScaleMode`].
    pub scale_mode: u8,
    /// Identifies the weights that produced the forecast.
    pub model_id: String,
}

impl DepthForecast {
    pub const SCALE_RELATIVE: u8 = ScaleMode::Relative as u8;
    pub const SCALE_METRIC_ODOMETRY: u8 = ScaleMode::MetricOdometry as u8;
    pub const SCALE_METRIC_CAMERA_HEIGHT: u8 = ScaleMode::MetricCameraHeight as u8;
}

ros_message!(
    DepthForecast,
    DEPTH_FORECAST,
    "defnet_msgs",
    "DepthForecast",
    include_str!("../ros/defnet_msgs/msg/DepthForecast.msg"),
    [HEADER, TIME, IMAGE]
);
