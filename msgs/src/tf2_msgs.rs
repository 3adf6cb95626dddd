//! `tf2_msgs`: the `/tf` message.

use crate::geometry_msgs::{TransformStamped, TRANSFORM_STAMPED};
use crate::schema::ros_message;
use serde::{Deserialize, Serialize};

/// A batch of transforms, as published on `/tf` and `/tf_static`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}
ros_message!(
    TFMessage,
    TF_MESSAGE,
    "tf2_msgs",
    "TFMessage",
    "geometry_msgs/TransformStamped[] transforms\n",
    [TRANSFORM_STAMPED]
);
