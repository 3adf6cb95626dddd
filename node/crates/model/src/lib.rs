//! DeFNet in tch. So far: the geometry and the self-supervised losses (monodepth2's `layers.py`
//! in spirit: each operation one small, tested function). The networks, training, evaluation
//! and the streaming forecaster build on these.

pub mod config;
pub mod data;
pub mod eval;
pub mod forecaster;
pub mod geometry;
pub mod losses;
pub mod nets;
pub mod pose;
pub mod preprocess;
pub mod resnext;
pub mod scale;
pub mod torch_info;
pub mod train;
pub mod viz;
pub mod weights;
