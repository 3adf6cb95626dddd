//! Offered QoS profiles as rosbag2 records them (channel metadata and `metadata.yaml`).

use serde::{Deserialize, Serialize};

/// Duration in a rosbag2 QoS profile; [`QosTime::INFINITE`] is what rosbag2 writes for "unset".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct QosTime {
    pub sec: i64,
    pub nsec: i64,
}

impl QosTime {
    /// rosbag2's representation of an infinite (default) duration.
    pub const INFINITE: QosTime = QosTime {
        sec: 9_223_372_036,
        nsec: 854_775_807,
    };
}

/// One offered QoS profile, serialised with rosbag2 v9 (Jazzy) names (`keep_last`, `best_effort`...).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct QosProfile {
    pub history: String,
    pub depth: u32,
    pub reliability: String,
    pub durability: String,
    pub deadline: QosTime,
    pub lifespan: QosTime,
    pub liveliness: String,
    pub liveliness_lease_duration: QosTime,
    pub avoid_ros_namespace_conventions: bool,
}

impl QosProfile {
    fn new(depth: u32, reliability: &str, durability: &str) -> Self {
        QosProfile {
            history: "keep_last".into(),
            depth,
            reliability: reliability.into(),
            durability: durability.into(),
            deadline: QosTime::INFINITE,
            lifespan: QosTime::INFINITE,
            liveliness: "automatic".into(),
            liveliness_lease_duration: QosTime::INFINITE,
            avoid_ros_namespace_conventions: false,
        }
    }

    /// `rclcpp::SensorDataQoS`: best effort, keep last 5, volatile. Used for images and flow.
    pub fn sensor_data() -> Self {
        QosProfile::new(5, "best_effort", "volatile")
    }

    /// Best effort, keep last `depth`, volatile: the sensor-data profile at another depth.
    pub fn best_effort(depth: u32) -> Self {
        QosProfile::new(depth, "best_effort", "volatile")
    }

    /// Reliable, keep last `depth`, volatile (the ROS 2 default profile has depth 10).
    pub fn reliable(depth: u32) -> Self {
        QosProfile::new(depth, "reliable", "volatile")
    }

    /// Reliable, transient local, keep last 1: latched topics such as `/tf_static`.
    pub fn transient_local() -> Self {
        QosProfile::new(1, "reliable", "transient_local")
    }

    /// The `offered_qos_profiles` string of an MCAP channel: a YAML list holding this profile.
    pub fn to_channel_metadata(&self) -> String {
        // Serialising a plain struct of strings and integers cannot fail.
        serde_yaml_ng::to_string(&[self])
            .unwrap_or_default()
            .trim_end()
            .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_metadata_parses_back() {
        let q = QosProfile::sensor_data();
        let text = q.to_channel_metadata();
        assert!(text.starts_with("- history: keep_last\n"), "{text}");
        let back: Vec<QosProfile> = serde_yaml_ng::from_str(&text).unwrap();
        assert_eq!(back, vec![q]);
    }
}
