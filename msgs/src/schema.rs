//! Type names and ros2msg schema text of ROS 2 messages.

use serde::{de::DeserializeOwned, Serialize};

/// The separator rosbag2 writes between the definitions of a concatenated ros2msg schema.
pub const SCHEMA_SEPARATOR: &str =
    "================================================================================";

/// Static description of one ROS 2 message type.
#[derive(Debug)]
pub struct MessageType {
    /// ROS package, e.g. `sensor_msgs`.
    pub package: &'static str,
    /// Type name within the package, e.g. `Image`.
    pub name: &'static str,
    /// The type's own `.msg` text (fields and constants), as in its `.msg` file.
    pub definition: &'static str,
    /// Message types referenced by fields of this one (direct dependencies only).
    pub dependencies: &'static [&'static MessageType],
}

impl MessageType {
    /// ROS 2 type name as used by rosbag2 and `ros2 topic`: `sensor_msgs/msg/Image`.
    pub fn ros_name(&self) -> String {
        format!("{}/msg/{}", self.package, self.name)
    }

    /// Short name used inside concatenated schemas: `sensor_msgs/Image`.
    pub fn short_name(&self) -> String {
        format!("{}/{}", self.package, self.name)
    }

    /// DDS type name as the ROS 2 rmw layers register it: `sensor_msgs::msg::dds_::Image_`.
    pub fn dds_name(&self) -> String {
        format!("{}::msg::dds_::{}_", self.package, self.name)
    }

    /// All transitive dependencies, depth-first in order of first reference, each once.
    pub fn transitive_dependencies(&self) -> Vec<&'static MessageType> {
        fn visit(t: &MessageType, out: &mut Vec<&'static MessageType>) {
            for dep in t.dependencies {
                if !out.iter().any(|d| std::ptr::eq(*d, *dep)) {
                    out.push(dep);
                    visit(dep, out);
                }
            }
        }
        let mut out = Vec::new();
        visit(self, &mut out);
        out
    }

    /// The full ros2msg schema as rosbag2 writes it into MCAP schema records and Foxglove reads
    /// it: the type's own definition, then for each transitive dependency a line of 80 `=`, a
    /// `MSG: pkg/Type` line and that type's definition.
    pub fn full_definition(&self) -> String {
        let mut text = self.definition.trim_end().to_string();
        for dep in self.transitive_dependencies() {
            text.push('\n');
            text.push_str(SCHEMA_SEPARATOR);
            text.push_str("\nMSG: ");
            text.push_str(&dep.short_name());
            text.push('\n');
            text.push_str(dep.definition.trim_end());
        }
        text.push('\n');
        text
    }
}

/// A Rust type that is a ROS 2 message: its serde form is its CDR form.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// Names and schema of this message type.
    const TYPE: &'static MessageType;

    /// Encode as CDR with its encapsulation header (see [`crate::cdr::encode`]).
    fn to_cdr(&self) -> Result<Vec<u8>, crate::CdrError> {
        crate::cdr::encode(self)
    }

    /// Decode from CDR with its encapsulation header (see [`crate::cdr::decode`]).
    fn from_cdr(bytes: &[u8]) -> Result<Self, crate::CdrError> {
        crate::cdr::decode(bytes)
    }
}

/// Declares the [`MessageType`] static of a message struct and implements [`RosMessage`] for it.
macro_rules! ros_message {
    ($ty:ty, $static:ident, $pkg:literal, $name:literal, $def:expr, [$($dep:expr),* $(,)?]) => {
        #[doc = concat!("Names and schema of `", $pkg, "/msg/", $name, "`.")]
        pub static $static: $crate::schema::MessageType = $crate::schema::MessageType {
            package: $pkg,
            name: $name,
            definition: $def,
            dependencies: &[$(&$dep),*],
        };
        impl $crate::schema::RosMessage for $ty {
            const TYPE: &'static $crate::schema::MessageType = &$static;
        }
    };
}
pub(crate) use ros_message;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor_msgs::IMAGE;

    #[test]
    fn names() {
        assert_eq!(IMAGE.ros_name(), "sensor_msgs/msg/Image");
        assert_eq!(IMAGE.dds_name(), "sensor_msgs::msg::dds_::Image_");
        assert_eq!(IMAGE.short_name(), "sensor_msgs/Image");
    }

    #[test]
    fn full_definition_concatenates_dependencies_once() {
        let text = crate::tf2_msgs::TF_MESSAGE.full_definition();
        let blocks: Vec<&str> = text.split(&format!("\n{SCHEMA_SEPARATOR}\n")).collect();
        let headers: Vec<&str> = blocks[1..]
            .iter()
            .map(|b| b.lines().next().unwrap())
            .collect();
        assert_eq!(
            headers,
            [
                "MSG: geometry_msgs/TransformStamped",
                "MSG: std_msgs/Header",
                "MSG: builtin_interfaces/Time",
                "MSG: geometry_msgs/Transform",
                "MSG: geometry_msgs/Vector3",
                "MSG: geometry_msgs/Quaternion",
            ]
        );
        assert!(blocks[0].starts_with("geometry_msgs/TransformStamped[] transforms"));
        assert!(text.ends_with("float64 w 1\n"));
    }

    #[test]
    fn leaf_type_has_no_separator() {
        let text = crate::builtin_interfaces::TIME.full_definition();
        assert_eq!(text, "int32 sec\nuint32 nanosec\n");
    }
}
