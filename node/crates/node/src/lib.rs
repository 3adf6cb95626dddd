//! The defnet ROS 2 node: data flows one way, transport (DDS, or MCAP replay) -> sync/window ->
//! model -> outputs. [`pipeline`] is the sans-io core; [`ros`] holds the transports (DDS through
//! ros2-client, iceoryx2, the MCAP recorder, `play`); [`replay`] drives the pipeline from a bag;
//! [`bench`](mod@bench) measures it; [`probe`] is the planner's view of the published forecasts.

pub mod bench;
pub mod pipeline;
pub mod probe;
pub mod replay;
pub mod ros;
