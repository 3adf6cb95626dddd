//! `rosgraph_msgs`: the simulated clock that `ros2 bag play --clock` publishes on `/clock`.

use crate::builtin_interfaces::{Time, TIME};
use crate::schema::ros_message;
use serde::{Deserialize, Serialize};

/// The current time of a simulated (or replayed) clock.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}
ros_message!(
    Clock,
    CLOCK,
    "rosgraph_msgs",
    "Clock",
    "builtin_interfaces/Time clock\n",
    [TIME]
);
