//! DeFNet in tch: the geometry and the self-supervised losses (monodepth2's `layers.py` in
//! spirit: each operation one small, tested function), the networks ([`nets`], [`pose`]),
//! training ([`train`]), evaluation ([`eval`]), the streaming [`forecaster`] the node runs, and
//! where trained networks live ([`weights`]).
//!
//! Forecast the depth 5 frames ahead from the bundled drive's images and flow, with the
//! built-in weights:
//!
//! ```
//! use defnet_bag::{BagReader, MessageFilter};
//! use defnet_model::forecaster::{Forecaster, Precision};
//! use defnet_model::preprocess::{flow_tensor, image_tensor};
//! use defnet_model::weights::WeightSet;
//! use defnet_msgs::{sensor_msgs::Image, topics};
//! use std::collections::BTreeMap;
//!
//! # fn main() -> anyhow::Result<()> {
//! # let bag = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../bags/sample");
//! let mut f = Forecaster::load(&WeightSet::Builtin, &[5], tch::Device::Cpu, Precision::F32)?;
//! let (h, w) = (f.config.height, f.config.width);
//! // Pair each image with the flow stamped like it (frame t-1 -> t), in stamp order.
//! let mut frames: BTreeMap<i64, (Option<Image>, Option<Image>)> = BTreeMap::new();
//! let filter = MessageFilter::all().topics([topics::IMAGE, topics::FLOW]);
//! for m in BagReader::open(bag)?.messages(filter) {
//!     let m = m?;
//!     let i: Image = m.decode()?;
//!     let e = frames.entry(i.header.stamp.as_nanos()).or_default();
//!     if m.channel.topic == topics::IMAGE { e.0 = Some(i) } else { e.1 = Some(i) }
//! }
//! let mut forecasts = 0;
//! for (image, flow) in frames.into_values().filter_map(|(i, f)| i.zip(f)).take(15) {
//!     let (flow, _nonfinite) = flow_tensor(&flow, h, w)?;
//!     for fc in f.push(&image_tensor(&image, h, w)?, &flow) {
//!         // Metres along the optical axis at model resolution, for frame t + 5.
//!         assert_eq!((fc.k, fc.depth.size()), (5, vec![h, w]));
//!         forecasts += 1;
//!     }
//! }
//! // The window (t-9, t-6, t-3, t) needs 10 frames before the first forecast.
//! assert_eq!(forecasts, 15 - f.config.span() + 1);
//! # Ok(())
//! # }
//! ```

pub mod config;
pub mod cpu;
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
