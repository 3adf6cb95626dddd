//! The node's clock: wall time, or with `use_sim_time` the time the latest `/clock`
//! (`rosgraph_msgs/Clock`, as `ros2 bag play --clock` publishes it) carried.
//!
//! As rclcpp's, a sim clock reads 0 until the first `/clock` arrives, and follows it when it
//! jumps back (a bag played with `--loop`).

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;

/// No `/clock` yet.
const UNSET: i64 = i64::MIN;

/// Wall or simulated time, nanoseconds since the epoch (sim: the bag's epoch).
#[derive(Debug, Clone)]
pub enum NodeClock {
    Wall,
    Sim(Arc<AtomicI64>),
}

impl NodeClock {
    /// The clock `use_sim_time` asks for.
    pub fn new(use_sim_time: bool) -> Self {
        if use_sim_time {
            NodeClock::Sim(Arc::new(AtomicI64::new(UNSET)))
        } else {
            NodeClock::Wall
        }
    }

    /// Now, nanoseconds: wall time, or the latest `/clock` (0 before the first).
    pub fn now_ns(&self) -> i64 {
        match self {
            NodeClock::Wall => wall_ns(),
            NodeClock::Sim(t) => match t.load(Ordering::Acquire) {
                UNSET => 0,
                v => v,
            },
        }
    }

    /// Whether a sim clock has received its first `/clock` (always true for wall time).
    pub fn started(&self) -> bool {
        match self {
            NodeClock::Wall => true,
            NodeClock::Sim(t) => t.load(Ordering::Acquire) != UNSET,
        }
    }

    pub fn is_sim(&self) -> bool {
        matches!(self, NodeClock::Sim(_))
    }

    /// A `/clock` message arrived carrying `ns`. Ignored by a wall clock.
    pub fn set(&self, ns: i64) {
        if let NodeClock::Sim(t) = self {
            t.store(ns.max(0), Ordering::Release);
        }
    }
}

/// Wall time, nanoseconds since the epoch.
pub fn wall_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_reads_zero_until_set_then_follows_clock_messages() {
        let c = NodeClock::new(true);
        assert!(c.is_sim() && !c.started());
        assert_eq!(c.now_ns(), 0);
        c.set(1_765_000_000_000_000_000);
        assert!(c.started());
        assert_eq!(c.now_ns(), 1_765_000_000_000_000_000);
        c.set(1_765_000_000_000_000_000 - 7_000_000_000); // a bag loop jumps back
        assert_eq!(c.now_ns(), 1_764_999_993_000_000_000);
        let w = NodeClock::new(false);
        w.set(5);
        assert!(w.started() && w.now_ns() > 1_700_000_000_000_000_000);
    }
}
