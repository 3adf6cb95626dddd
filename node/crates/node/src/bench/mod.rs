//! Benchmarks: `defnet bench flow` (built-in optical flow: error and time),
//! `defnet bench model` (forward time per frame) and `defnet bench node` (the
//! running node over DDS at fixed input rates, DDS and iceoryx2 outputs side by side).

pub mod flow;
pub mod model;
pub mod node;
pub mod peak;

pub use model::{bench_model, ModelBench};
