//! The live transports: DDS (ros2-client), iceoryx2 outputs, the recorder, and `defnet play`.

pub mod clock;
pub mod dds;
pub mod ipc;
pub mod keystore;
pub mod node;
pub mod play;
pub mod recorder;
pub mod security;
mod shm;
