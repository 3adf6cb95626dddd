//! ResNeXt-50 (32x4d), the paper preset's RGB encoder (Xie et al. 2017; torchvision's layout:
//! a 7x7 stem, then bottleneck stages of 3, 4, 6 and 3 blocks with 32-group 3x3 convs).
//! Levels for the decoders: the stem (64 channels, 1/2) and the four stages (256, 512, 1024,
//! 2048 channels at 1/4 ... 1/32).

use std::cell::Cell;
use tch::nn::{self, ModuleT};
use tch::Tensor;

/// Channels of the five levels.
pub const CHANNELS: [i64; 5] = [64, 256, 512, 1024, 2048];
const BLOCKS: [usize; 4] = [3, 4, 6, 3];
const GROUPS: i64 = 32;
const WIDTH_PER_GROUP: i64 = 4;

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, groups: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            groups,
            bias: false,
            ..Default::default()
        },
    )
}

#[derive(Debug)]
struct Bottleneck {
    c1: nn::Conv2D,
    b1: nn::BatchNorm,
    c2: nn::Conv2D,
    b2: nn::BatchNorm,
    c3: nn::Conv2D,
    b3: nn::BatchNorm,
    down: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Bottleneck {
    fn new(p: nn::Path, cin: i64, planes: i64, stride: i64) -> Self {
        let width = planes * WIDTH_PER_GROUP * GROUPS / 64;
        let cout = planes * 4;
        let bn = |n: &str, c| nn::batch_norm2d(&p / n, c, Default::default());
        Bottleneck {
            c1: conv(&p / "conv1", cin, width, 1, 1, 1),
            b1: bn("bn1", width),
            c2: conv(&p / "conv2", width, width, 3, stride, GROUPS),
            b2: bn("bn2", width),
            c3: conv(&p / "conv3", width, cout, 1, 1, 1),
            b3: bn("bn3", cout),
            down: (stride != 1 || cin != cout).then(|| {
                (
                    conv(&p / "downsample" / "0", cin, cout, 1, stride, 1),
                    bn("downsample_bn", cout),
                )
            }),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let y = self
            .b1
            .forward_t(&self.c1.forward_t(x, train), train)
            .relu();
        let y = self
            .b2
            .forward_t(&self.c2.forward_t(&y, train), train)
            .relu();
        let y = self.b3.forward_t(&self.c3.forward_t(&y, train), train);
        let skip = match &self.down {
            Some((c, b)) => b.forward_t(&c.forward_t(x, train), train),
            None => x.shallow_clone(),
        };
        (y + skip).relu()
    }
}

/// The encoder. Batch norm uses batch statistics only while `set_train(true)`.
#[derive(Debug)]
pub struct ResNeXt50 {
    stem: nn::Conv2D,
    stem_bn: nn::BatchNorm,
    stages: Vec<Vec<Bottleneck>>,
    train: Cell<bool>,
}

impl ResNeXt50 {
    pub fn new(p: nn::Path, input: i64) -> Self {
        let stem = nn::conv2d(
            &p / "conv1",
            input,
            64,
            7,
            nn::ConvConfig {
                stride: 2,
                padding: 3,
                bias: false,
                ..Default::default()
            },
        );
        let stem_bn = nn::batch_norm2d(&p / "bn1", 64, Default::default());
        let mut cin = 64;
        let stages = BLOCKS
            .iter()
            .enumerate()
            .map(|(s, &n)| {
                let planes = 64 << s;
                (0..n)
                    .map(|b| {
                        let stride = if b == 0 && s > 0 { 2 } else { 1 };
                        let block = Bottleneck::new(
                            &p / format!("layer{}", s + 1) / b.to_string(),
                            cin,
                            planes,
                            stride,
                        );
                        cin = planes * 4;
                        block
                    })
                    .collect()
            })
            .collect();
        ResNeXt50 {
            stem,
            stem_bn,
            stages,
            train: Cell::new(false),
        }
    }

    pub fn set_train(&self, train: bool) {
        self.train.set(train);
    }

    /// Features of the five levels: B x C_l x H/2^(l+1) x W/2^(l+1).
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let train = self.train.get();
        let stem = self
            .stem_bn
            .forward_t(&self.stem.forward_t(x, train), train)
            .relu();
        let mut out = vec![stem.shallow_clone()];
        let mut h = stem.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for stage in &self.stages {
            for block in stage {
                h = block.forward(&h, train);
            }
            out.push(h.shallow_clone());
        }
        out
    }
}
