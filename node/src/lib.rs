//! defnet: forecasts the depth of future camera frames (DeFNet, Nag et al. 2021) as a ROS 2 node.
//!
//! Data flows one way: transport (DDS, or MCAP replay) -> sync/window -> model -> outputs.
//! This library holds the parts; the `defnet` binary is a thin command line over it.

pub mod bag;
pub mod bench;
pub mod flow;
pub mod model;
pub mod pipeline;
pub mod probe;
pub mod replay;
pub mod ros;
pub mod synth;
pub mod topics;
pub mod torch_info;
pub mod viz;
