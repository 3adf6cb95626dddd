//! `builtin_interfaces`: time stamps.

use crate::schema::ros_message;
use serde::{Deserialize, Serialize};

/// A ROS time: seconds and nanoseconds since the Unix epoch (or since sim start).
/// `nanosec` is always below 1e9.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

ros_message!(
    Time,
    TIME,
    "builtin_interfaces",
    "Time",
    "int32 sec\nuint32 nanosec\n",
    []
);

impl Time {
    /// Time from nanoseconds since the epoch (negative times round toward minus infinity).
    pub fn from_nanos(ns: i64) -> Self {
        Time {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the epoch.
    pub fn as_nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    /// Seconds since the epoch as a float.
    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nanos_round_trip() {
        for ns in [
            0i64,
            1,
            999_999_999,
            1_000_000_000,
            1_765_651_143_123_456_789,
            -1,
            -1_500_000_000,
        ] {
            let t = Time::from_nanos(ns);
            assert!(t.nanosec < 1_000_000_000);
            assert_eq!(t.as_nanos(), ns);
        }
        assert_eq!(
            Time::from_nanos(-1),
            Time {
                sec: -1,
                nanosec: 999_999_999
            }
        );
    }
}
