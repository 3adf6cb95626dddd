//! `diagnostic_msgs`: the `/diagnostics` messages.

use crate::schema::ros_message;
use crate::std_msgs::{Header, HEADER};
use serde::{Deserialize, Serialize};

/// A named value of a diagnostic status.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}
ros_message!(
    KeyValue,
    KEY_VALUE,
    "diagnostic_msgs",
    "KeyValue",
    "string key\nstring value\n",
    []
);

/// The state of one component; `level` is one of the `LEVEL_*` constants.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}
impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}
ros_message!(
    DiagnosticStatus,
    DIAGNOSTIC_STATUS,
    "diagnostic_msgs",
    "DiagnosticStatus",
    "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n\
     byte level\nstring name\nstring message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values\n",
    [KEY_VALUE]
);

/// All diagnostic statuses published at one time.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}
ros_message!(
    DiagnosticArray,
    DIAGNOSTIC_ARRAY,
    "diagnostic_msgs",
    "DiagnosticArray",
    "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n",
    [HEADER, DIAGNOSTIC_STATUS]
);
