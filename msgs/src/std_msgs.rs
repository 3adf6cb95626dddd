//! `std_msgs`: the common header.

use crate::builtin_interfaces::{Time, TIME};
use crate::schema::ros_message;
use serde::{Deserialize, Serialize};

/// Stamp and coordinate frame of a message.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time of the data (for defnet forecasts: the *target* time).
    pub stamp: Time,
    /// Coordinate frame the data is in, e.g. `camera_optical_frame`.
    pub frame_id: String,
}

ros_message!(
    Header,
    HEADER,
    "std_msgs",
    "Header",
    "builtin_interfaces/Time stamp\nstring frame_id\n",
    [TIME]
);
