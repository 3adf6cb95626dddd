//! `geometry_msgs`: vectors, rotations, transforms and poses (metres, unit quaternions).

use crate::schema::ros_message;
use crate::std_msgs::{Header, HEADER};
use serde::{Deserialize, Serialize};

/// A 3-vector (metres for translations).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}
ros_message!(
    Vector3,
    VECTOR3,
    "geometry_msgs",
    "Vector3",
    "float64 x\nfloat64 y\nfloat64 z\n",
    []
);

/// A position in space (metres).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}
ros_message!(
    Point,
    POINT,
    "geometry_msgs",
    "Point",
    "float64 x\nfloat64 y\nfloat64 z\n",
    []
);

/// A rotation as a unit quaternion (x, y, z, w); the default is the identity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}
impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}
ros_message!(
    Quaternion,
    QUATERNION,
    "geometry_msgs",
    "Quaternion",
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    []
);

/// A rigid transform: rotation, then translation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}
ros_message!(
    Transform,
    TRANSFORM,
    "geometry_msgs",
    "Transform",
    "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    [VECTOR3, QUATERNION]
);

/// The pose of `child_frame_id` in `header.frame_id`, i.e. `T_parent_child`: it maps points
/// from the child frame to the parent frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}
ros_message!(
    TransformStamped,
    TRANSFORM_STAMPED,
    "geometry_msgs",
    "TransformStamped",
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    [HEADER, TRANSFORM]
);

/// A position and orientation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}
ros_message!(
    Pose,
    POSE,
    "geometry_msgs",
    "Pose",
    "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    [POINT, QUATERNION]
);

/// A pose with stamp and the frame it is expressed in.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}
ros_message!(
    PoseStamped,
    POSE_STAMPED,
    "geometry_msgs",
    "PoseStamped",
    "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    [HEADER, POSE]
);
