//! What the measuring examples share: their arguments and the drives they score.

use anyhow::{ensure, Context, Result};
use defnet_flow::DisOptions;
use defnet_model::config::ModelConfig;
use defnet_model::data::{dataset_bags, load_sequence_with, DepthLabels, Sequence};
use std::path::PathBuf;

/// The flows the examples compare: the bags' exact flow and the node's built-in DIS.
#[allow(dead_code)] // not every example compares flows
pub const FLOWS: [(&str, Option<DisOptions>); 2] = [
    ("exact", None),
    ("DIS (node defaults)", Some(DisOptions::NODE)),
];

/// `DATA [SPLIT (val)] [SCENES (16)]`, then the example's own arguments.
pub struct Args {
    pub data: PathBuf,
    pub split: String,
    pub scenes: usize,
    #[allow(dead_code)] // not every example takes arguments of its own
    pub rest: Vec<String>,
}

impl Args {
    /// The command line, or `usage` as the error.
    pub fn parse(usage: &str) -> Result<Self> {
        let args: Vec<String> = std::env::args().skip(1).collect();
        Ok(Args {
            data: PathBuf::from(args.first().context(usage.to_string())?),
            split: args.get(1).cloned().unwrap_or_else(|| "val".into()),
            scenes: args
                .get(2)
                .map_or(Ok(16), |s| s.parse())
                .context(usage.to_string())?,
            rest: args.iter().skip(3).cloned().collect(),
        })
    }

    /// The first `scenes` drives of the split with their ground truth, flow from `dis`
    /// (the bags' own with `None`). The ground truth must be at the model's size, since the
    /// examples compare it pixel by pixel with what the model's inputs say.
    pub fn drives(&self, cfg: &ModelConfig, dis: Option<DisOptions>) -> Result<Vec<Sequence>> {
        let bags = dataset_bags(&self.data, &self.split)?;
        ensure!(
            !bags.is_empty(),
            "no {} bags in {}",
            self.split,
            self.data.display()
        );
        bags.iter()
            .take(self.scenes)
            .map(|bag| {
                let seq = load_sequence_with(bag, cfg, DepthLabels::Load, dis)?;
                let (w, h) = (i64::from(seq.source_size.0), i64::from(seq.source_size.1));
                ensure!(
                    (w, h) == (cfg.width, cfg.height),
                    "{}: {w}x{h} bags, the ground truth must be at model size",
                    bag.display()
                );
                Ok(seq)
            })
            .collect()
    }
}
