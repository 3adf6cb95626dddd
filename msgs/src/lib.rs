//! ROS 2 message types used on every defnet transport (DDS, iceoryx2 metadata, MCAP bags).
//!
//! Each type is a plain serde struct whose field order is the ROS field order, so that
//! [`cdr::encode`] produces exactly the bytes a ROS 2 middleware (and rosbag2) produces. Each type
//! also carries its [`MessageType`]: the ROS name (`sensor_msgs/msg/Image`), the DDS name
//! (`sensor_msgs::msg::dds_::Image_`) and the ros2msg definition text, defined once here and used
//! by DDS, MCAP and tests alike.
//!
//! This crate does not depend on torch: a planner can use it on its own.

#[cfg(feature = "proptest")]
pub mod arbitrary;
pub mod cdr;
pub mod image;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod planning;
pub mod points;
pub mod schema;
pub mod topics;

pub mod builtin_interfaces;
pub mod defnet_msgs;
pub mod diagnostic_msgs;
pub mod geometry_msgs;
pub mod rosgraph_msgs;
pub mod sensor_msgs;
pub mod std_msgs;
pub mod tf2_msgs;

pub use cdr::CdrError;
pub use image::{Encoding, ImageError, ImageLayout};
pub use schema::{MessageType, RosMessage};

/// Every message type this crate defines, for tests and tools that iterate over all of them.
pub fn all_types() -> &'static [&'static MessageType] {
    static ALL: [&MessageType; 20] = [
        &builtin_interfaces::TIME,
        &std_msgs::HEADER,
        &sensor_msgs::IMAGE,
        &sensor_msgs::CAMERA_INFO,
        &sensor_msgs::REGION_OF_INTEREST,
        &sensor_msgs::POINT_FIELD,
        &sensor_msgs::POINT_CLOUD2,
        &geometry_msgs::VECTOR3,
        &geometry_msgs::POINT,
        &geometry_msgs::QUATERNION,
        &geometry_msgs::TRANSFORM,
        &geometry_msgs::TRANSFORM_STAMPED,
        &geometry_msgs::POSE,
        &geometry_msgs::POSE_STAMPED,
        &tf2_msgs::TF_MESSAGE,
        &diagnostic_msgs::KEY_VALUE,
        &diagnostic_msgs::DIAGNOSTIC_STATUS,
        &diagnostic_msgs::DIAGNOSTIC_ARRAY,
        &defnet_msgs::DEPTH_FORECAST,
        &rosgraph_msgs::CLOCK,
    ];
    &ALL
}
