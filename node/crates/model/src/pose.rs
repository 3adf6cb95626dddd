//! The paper's pose network: a ResNet-18-style encoder on an image pair (6 channels), the
//! pose channel-attention block (PCAB), and two fully connected layers to a 6-DoF pose
//! (axis-angle, translation). With the optical flow between the two images as a third input
//! (our addition), it perceives how far the camera moved, not only the direction.

use super::losses::transform_from_vec;
use super::nets::{conv, normalise};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Pose channel-attention block (README: Our reading of the paper): three 3x3 convs give Q, K, V; a C x C channel
/// affinity softmax(Q K^T) reweights V; a pooled sigmoid of the result gives per-channel
/// weights w; the output is w * X. Two departures keep it trainable: a cosine affinity and a
/// channel-standardised sigmoid input (see `forward`).
#[derive(Debug)]
pub struct Pcab {
    q: nn::Conv2D,
    k: nn::Conv2D,
    v: nn::Conv2D,
}

impl Pcab {
    pub fn new(p: nn::Path, c: i64) -> Self {
        Pcab {
            q: conv(&p / "q", c, c, 3, 1),
            k: conv(&p / "k", c, c, 3, 1),
            v: conv(&p / "v", c, c, 3, 1),
        }
    }

    /// X' = w * X, w = sigmoid(mean_hw(softmax(τ Q̂ K̂^T) V)): B x C x h x w. Q̂ and K̂ are
    /// unit vectors over the positions (a cosine affinity, temperature τ = 4): a raw dot
    /// product saturated the softmax at the coarse level and stopped its gradients.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let s = x.size();
        let (b, c, n) = (s[0], s[1], s[2] * s[3]);
        let unit = |t: Tensor| {
            let norm = t
                .square()
                .sum_dim_intlist([2i64].as_slice(), true, Kind::Float)
                .sqrt()
                .clamp_min(1e-6);
            t / norm
        };
        let q = unit(self.q.forward(x).view([b, c, n]));
        let k = unit(self.k.forward(x).view([b, c, n]));
        let v = self.v.forward(x).view([b, c, n]);
        let affinity = (q.matmul(&k.transpose(1, 2)) * 4.0).softmax(-1, Kind::Float);
        let attended = affinity.matmul(&v); // B x C x n
                                            // Standardised over the channels before the sigmoid, so it cannot saturate (a raw
                                            // pooled V drifted to w = 1 everywhere and froze the block within 60 Adam steps).
        let pooled = attended.mean_dim([2i64].as_slice(), false, Kind::Float);
        let mean = pooled.mean_dim([1i64].as_slice(), true, Kind::Float);
        let std = pooled
            .std_dim([1i64].as_slice(), false, true)
            .clamp_min(1e-5);
        let w = ((pooled - mean) / std).sigmoid();
        x * w.view([b, c, 1, 1])
    }
}

/// Group norm: batch-size independent, so small CPU batches train like large ones, and the
/// features keep unit scale through the residual stages.
fn norm(p: nn::Path, c: i64) -> nn::GroupNorm {
    nn::group_norm(p, 8.min(c), c, Default::default())
}

#[derive(Debug)]
struct Basic {
    a: nn::Conv2D,
    na: nn::GroupNorm,
    b: nn::Conv2D,
    nb: nn::GroupNorm,
    down: Option<nn::Conv2D>,
}

impl Basic {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        Basic {
            a: conv(&p / "a", cin, cout, 3, stride),
            na: norm(&p / "na", cout),
            b: conv(&p / "b", cout, cout, 3, 1),
            nb: norm(&p / "nb", cout),
            down: (stride != 1 || cin != cout).then(|| conv(&p / "down", cin, cout, 1, stride)),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self
            .nb
            .forward(&self.b.forward(&self.na.forward(&self.a.forward(x)).elu()));
        let skip = match &self.down {
            Some(d) => d.forward(x),
            None => x.shallow_clone(),
        };
        (y + skip).elu()
    }
}

/// The pose network.
#[derive(Debug)]
pub struct PoseNet {
    stem: nn::Conv2D,
    stem_norm: nn::GroupNorm,
    blocks: Vec<Basic>,
    pcab: Option<Pcab>,
    fc1: nn::Linear,
    fc2: nn::Linear,
    translation_scale: f64,
    flow: bool,
}

/// The shape of a [`PoseNet`].
#[derive(Debug, Clone, Copy)]
pub struct PoseNetOptions {
    /// The four ResNet-18 stages (two basic blocks each).
    pub widths: [i64; 4],
    /// Off: the paper's no-PCAB ablation.
    pub pcab: bool,
    /// Factor on the translation output: the depth's units per unit of the last layer.
    pub translation_scale: f64,
    /// The optical flow between the two images is a third input (2 more channels).
    pub flow: bool,
}

/// Flow input divided by this (pixels), so that it enters at about the images' scale.
const FLOW_INPUT_SCALE: f64 = 10.0;

impl PoseNet {
    pub fn new(p: &nn::Path, o: PoseNetOptions) -> Self {
        let PoseNetOptions {
            widths,
            pcab,
            translation_scale,
            flow,
        } = o;
        let stem = conv(p / "stem", if flow { 8 } else { 6 }, widths[0], 7, 2);
        let mut blocks = Vec::new();
        let mut cin = widths[0];
        for (s, &w) in widths.iter().enumerate() {
            for b in 0..2 {
                let stride = if b == 0 && s > 0 { 2 } else { 1 };
                blocks.push(Basic::new(p / format!("s{s}b{b}"), cin, w, stride));
                cin = w;
            }
        }
        let c = widths[3];
        PoseNet {
            stem_norm: norm(p / "stem_norm", widths[0]),
            stem,
            blocks,
            pcab: pcab.then(|| Pcab::new(p / "pcab", c)),
            fc1: nn::linear(p / "fc1", c, 256, Default::default()),
            // Small weights and no bias: the first poses are near identity whatever the
            // (unnormalised) features' scale.
            fc2: nn::linear(
                p / "fc2",
                256,
                6,
                nn::LinearConfig {
                    ws_init: nn::Init::Randn {
                        mean: 0.0,
                        stdev: 1e-2,
                    },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ),
            translation_scale,
            flow,
        }
    }

    /// Whether [`forward_vec`](Self::forward_vec) uses its flow argument.
    pub fn uses_flow(&self) -> bool {
        self.flow
    }

    /// Pose 6-vectors (axis-angle, translation in the depth's units) of the motion from
    /// `target` to `source` (B x 3 x H x W each, values in [0, 1]). `flow` (B x 2 x H x W,
    /// pixels): the optical flow from `source` to `target`, used when the net was built with
    /// `flow` (zeros if `None` then).
    pub fn forward_vec(&self, source: &Tensor, target: &Tensor, flow: Option<&Tensor>) -> Tensor {
        let mut inputs = vec![normalise(source), normalise(target)];
        if self.flow {
            inputs.push(match flow {
                Some(f) => f / FLOW_INPUT_SCALE,
                None => source.narrow(1, 0, 2).zeros_like(),
            });
        }
        let x = Tensor::cat(&inputs, 1);
        let mut h = self
            .stem_norm
            .forward(&self.stem.forward(&x))
            .elu()
            .max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for b in &self.blocks {
            h = b.forward(&h);
        }
        if let Some(p) = &self.pcab {
            h = p.forward(&h);
        }
        let pooled = h.mean_dim([2i64, 3].as_slice(), false, h.kind());
        let v = self.fc2.forward(&self.fc1.forward(&pooled).relu());
        // Rotation small at the start (monodepth2's 0.01: a few hundredths of a radian per
        // frame); the translation's factor suits the depth's units (see `translation_scale`).
        let scale = Tensor::from_slice(&[
            0.01,
            0.01,
            0.01,
            self.translation_scale,
            self.translation_scale,
            self.translation_scale,
        ])
        .to_kind(v.kind())
        .to_device(v.device());
        v * scale
    }

    /// `T_source_target` (B x 4 x 4): maps target-camera points into the source camera.
    pub fn forward(&self, source: &Tensor, target: &Tensor, flow: Option<&Tensor>) -> Tensor {
        transform_from_vec(&self.forward_vec(source, target, flow))
    }
}
