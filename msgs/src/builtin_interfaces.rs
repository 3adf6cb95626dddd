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
    /// Earliest representable time.
    pub const MIN: Time = Time {
        sec: i32::MIN,
        nanosec: 0,
    };
    /// Latest representable time.
    pub const MAX: Time = Time {
        sec: i32::MAX,
        nanosec: 999_999_999,
    };

    /// Time from nanoseconds since the epoch (negative times round toward minus infinity);
    /// beyond the range of `sec` (about 1901..2038) it saturates at [`Time::MIN`] /
    /// [`Time::MAX`] instead of wrapping.
    pub fn from_nanos(ns: i64) -> Self {
        Self::try_from_nanos(ns).unwrap_or(if ns < 0 { Time::MIN } else { Time::MAX })
    }

    /// Time from nanoseconds since the epoch; `None` when `sec` cannot hold it.
    pub fn try_from_nanos(ns: i64) -> Option<Self> {
        Some(Time {
            sec: i32::try_from(ns.div_euclid(1_000_000_000)).ok()?,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        })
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

    #[test]
    fn out_of_range_saturates_instead_of_wrapping() {
        // 2^31 s after the epoch: `as i32` made this 1901.
        let ns = (i32::MAX as i64 + 1) * 1_000_000_000;
        assert_eq!(Time::from_nanos(ns), Time::MAX);
        assert_eq!(Time::try_from_nanos(ns), None);
        assert_eq!(Time::from_nanos(i64::MAX), Time::MAX);
        assert_eq!(Time::from_nanos(i64::MIN), Time::MIN);
        assert_eq!(Time::MAX.as_nanos() + 1, ns);
        assert_eq!(Time::from_nanos(Time::MIN.as_nanos()), Time::MIN);
    }

    proptest::proptest! {
        #[test]
        fn from_nanos_never_panics_and_is_monotonic(a: i64, b: i64) {
            let (ta, tb) = (Time::from_nanos(a), Time::from_nanos(b));
            proptest::prop_assert!(ta.nanosec < 1_000_000_000);
            if a <= b {
                proptest::prop_assert!(ta <= tb);
            }
            if let Some(t) = Time::try_from_nanos(a) {
                proptest::prop_assert_eq!(t.as_nanos(), a);
                proptest::prop_assert_eq!(t, ta);
            }
        }
    }
}
