//! The live transports: DDS (ros2-client), iceoryx2 outputs, and the recorder.

pub mod dds;
pub mod ipc;
pub mod node;
pub mod recorder;
