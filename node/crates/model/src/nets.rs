//! The networks of DeFNet (one module per idea) and the after-the-fact Oracle.
//!
//! Pyramid levels are indexed 0..L from fine to coarse; level l is at 1/2^(l+1) of the input.

use super::config::{ModelConfig, Preset};
use super::resnext::{self, ResNeXt50};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// A k x k conv with "same" padding and a bias.
pub(crate) fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            ..Default::default()
        },
    )
}

/// A conv initialised to zero: added to a signal, it starts as the identity.
fn zero_conv(p: nn::Path, cin: i64, cout: i64, k: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            padding: k / 2,
            ws_init: nn::Init::Const(0.0),
            bs_init: nn::Init::Const(0.0),
            ..Default::default()
        },
    )
}

/// A residual block that starts as the identity: `x + conv(elu(conv(input)))`, 3x3 convs,
/// the second initialised to zero, so a network grown blocks by `init` from one without them
/// computes what that one did. Its variables are `{name}a` and `{name}b` under `p`.
#[derive(Debug)]
struct IdentityBlock {
    a: nn::Conv2D,
    b: nn::Conv2D,
}

impl IdentityBlock {
    /// `cin`: channels of the block's input; `c`: of the signal it adds to.
    fn new(p: &nn::Path, name: &str, cin: i64, c: i64) -> Self {
        IdentityBlock {
            a: conv(p / format!("{name}a"), cin, c, 3, 1),
            b: zero_conv(p / format!("{name}b"), c, c, 3),
        }
    }

    /// `x` plus the block's correction read from `input` (`x` itself for a plain block).
    fn forward(&self, input: &Tensor, x: &Tensor) -> Tensor {
        x + self.b.forward(&self.a.forward(input).elu())
    }
}

fn up2(x: &Tensor) -> Tensor {
    let s = x.size();
    x.upsample_nearest2d([s[2] * 2, s[3] * 2], None, None)
}

/// Bilinear resize of B x C x h0 x w0 to h x w.
fn upsample_to(x: &Tensor, h: i64, w: i64) -> Tensor {
    x.upsample_bilinear2d([h, w], false, None, None)
}

/// Strided conv pyramid: level l halves the resolution of level l-1, optionally followed by
/// residual blocks (deeper features and a wider receptive field for little compute).
#[derive(Debug)]
pub struct PyramidEncoder {
    levels: Vec<(nn::Conv2D, nn::Conv2D)>,
    blocks: Vec<Vec<(nn::Conv2D, nn::Conv2D)>>,
}

impl PyramidEncoder {
    pub fn new(p: nn::Path, input: i64, channels: &[i64]) -> Self {
        Self::with_blocks(p, input, channels, 0)
    }

    /// With `blocks` residual blocks per level.
    pub fn with_blocks(p: nn::Path, input: i64, channels: &[i64], blocks: usize) -> Self {
        let mut cin = input;
        let mut levels = Vec::new();
        let mut res = Vec::new();
        for (l, &c) in channels.iter().enumerate() {
            levels.push((
                conv(&p / format!("l{l}a"), cin, c, 3, 2),
                conv(&p / format!("l{l}b"), c, c, 3, 1),
            ));
            res.push(
                (0..blocks)
                    .map(|i| {
                        (
                            conv(&p / format!("l{l}r{i}a"), c, c, 3, 1),
                            conv(&p / format!("l{l}r{i}b"), c, c, 3, 1),
                        )
                    })
                    .collect(),
            );
            cin = c;
        }
        PyramidEncoder {
            levels,
            blocks: res,
        }
    }

    /// Features of every level of one frame: B x C_l x H/2^(l+1) x W/2^(l+1).
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let mut out = Vec::with_capacity(self.levels.len());
        let mut h = x.shallow_clone();
        for ((a, b), blocks) in self.levels.iter().zip(&self.blocks) {
            h = b.forward(&a.forward(&h).elu()).elu();
            for (ra, rb) in blocks {
                h = (rb.forward(&ra.forward(&h).elu()) + &h).elu();
            }
            out.push(h.shallow_clone());
        }
        out
    }
}

/// Coarse-to-fine disparity decoder: a first disparity from the coarsest level, refined level
/// by level with the skip features. Returns the disparity logit at full resolution.
#[derive(Debug)]
pub struct DepthDecoder {
    up: Vec<nn::Conv2D>,
    fuse: Vec<nn::Conv2D>,
    /// Per stage (coarse to fine, as `fuse`): residual blocks after the fuse conv
    /// ([`ModelConfig::decoder_blocks`]).
    blocks: Vec<Vec<IdentityBlock>>,
    out: nn::Conv2D,
    image_skip: bool,
    motion_hint: bool,
    sky: Option<SkyHead>,
    sky_threshold: f64,
    /// With a sky head, the lowest disparity logit a surface is published at
    /// ([`DepthDecoder::with_range_cap`]); `-inf` for none.
    surface_cap_logit: f64,
}

/// Name of the sky head's variables' folder under the depth decoder's.
pub const SKY_HEAD_PATH: &str = "sky";

/// Hidden width of [`SkyHead`].
const SKY_HEAD_CHANNELS: i64 = 16;

/// Logit a sky pixel's published disparity is set to: the disparity mapping's far end
/// (`max_depth`), beyond `far_depth`, so it is published +inf.
pub const SKY_DISPARITY_LOGIT: f64 = -30.0;

/// The sky logit of every pixel (positive: no surface within range), from the depth decoder's last
/// features and the normalised image, three 3x3 convs. Its input is detached: the depth is trained
/// by view synthesis only, and a label that pushed sky pixels through the shared features spread to
/// the far surfaces beside them (models/EXPERIMENTS.md: "A sky head").
#[derive(Debug)]
struct SkyHead {
    convs: [nn::Conv2D; 3],
    residual: bool,
}

/// Name of a residual [`SkyHead`]'s last conv ([`ModelConfig::sky_residual`]): not the plain
/// head's, so that the warm start from the Oracle leaves it at zero.
const SKY_RESIDUAL_OUT: &str = "sky_residual";

impl SkyHead {
    fn new(p: nn::Path, features: i64, residual: bool) -> Self {
        let c = SKY_HEAD_CHANNELS;
        // The residual head also reads the sky logit it corrects.
        let cin = features + IMAGE_SKIP_CHANNELS + i64::from(residual);
        SkyHead {
            convs: [
                conv(&p / "sky0", cin, c, 3, 1),
                conv(&p / "sky1", c, c, 3, 1),
                if residual {
                    zero_conv(&p / SKY_RESIDUAL_OUT, c, 1, 3)
                } else {
                    conv(&p / "sky2", c, 1, 3, 1)
                },
            ],
            residual,
        }
    }

    /// `sky_t`: the Oracle's sky logit of frame t, read (and added to) by a residual head;
    /// `None` for a residual head reads as an Oracle sure of no sky anywhere.
    fn forward(&self, features: &Tensor, image: &Tensor, sky_t: Option<&Tensor>) -> Tensor {
        let image = image_like(image, features);
        let mut parts = vec![features.detach(), image];
        let prior = self.residual.then(|| match sky_t {
            Some(s) => s.detach().to_kind(features.kind()),
            None => features.narrow(1, 0, 1).full_like(SKY_DISPARITY_LOGIT),
        });
        parts.extend(prior.iter().map(|p| p.shallow_clone()));
        let x = Tensor::cat(&parts, 1);
        let x = self.convs[0].forward(&x).elu();
        let x = self.convs[1].forward(&x).elu();
        let out = self.convs[2].forward(&x);
        match prior {
            Some(p) => p + out,
            None => out,
        }
    }
}

/// `image` at the size and kind of the feature map `x` (B x C x H x W), resampled only when
/// the sizes differ.
fn image_like(image: &Tensor, x: &Tensor) -> Tensor {
    let s = x.size();
    let image = if image.size()[2..] == s[2..] {
        image.shallow_clone()
    } else {
        upsample_to(image, s[2], s[3])
    };
    image.to_kind(x.kind())
}

/// The published disparity logit: `logit` with the pixels whose `sky` logit lies above
/// `threshold` set to [`SKY_DISPARITY_LOGIT`] (so +inf once published) and the others
/// floored at `surface_cap` (a pixel the head calls a surface within range is published
/// within range, [`depth_to_logit`] of [`range_cap_depth`]); `logit` itself without a sky
/// head.
pub fn sky_to_far(
    logit: &Tensor,
    sky: Option<&Tensor>,
    threshold: f64,
    surface_cap: f64,
) -> Tensor {
    match sky {
        Some(sky) => logit
            .clamp_min(surface_cap)
            .where_self(&sky.le(threshold), &logit.full_like(SKY_DISPARITY_LOGIT)),
        None => logit.shallow_clone(),
    }
}

/// The depth a surface beyond the range is published at when a sky head decides what is
/// +inf: just under `far_depth` (metres), so it stays a return within range.
pub fn range_cap_depth(far_depth: f64) -> f64 {
    far_depth * (1.0 - 1e-3)
}

/// The disparity logit of `depth` (metres): the inverse of [`logit_to_depth`].
pub fn depth_to_logit(depth: f64, min_depth: f64, max_depth: f64) -> f64 {
    let (min_disp, max_disp) = (1.0 / max_depth, 1.0 / min_depth);
    let s = ((1.0 / depth - min_disp) / (max_disp - min_disp)).clamp(1e-12, 1.0 - 1e-12);
    (s / (1.0 - s)).ln()
}

/// Channels of the image that [`DepthDecoder`]'s last stage sees with `image_skip`.
const IMAGE_SKIP_CHANNELS: i64 = 3;

/// Channels of [`crate::geometry::motion_hint`], read by every stage of a [`DepthDecoder`]
/// with `motion_hint`.
pub const MOTION_HINT_CHANNELS: i64 = 2;

impl DepthDecoder {
    /// `image_skip`: the last stage also sees the (normalised) image, see
    /// [`ModelConfig::decoder_image_skip`].
    pub fn new(p: nn::Path, enc: &[i64], dec: &[i64], image_skip: bool) -> Self {
        Self::with_sky(p, enc, dec, image_skip, None, false, false)
    }

    /// [`DepthDecoder::new`], with a sky head if `sky` holds its threshold
    /// ([`ModelConfig::sky_head`], [`ModelConfig::sky_threshold`]), residual with
    /// `sky_residual` ([`ModelConfig::sky_residual`]), reading the motion hint at every
    /// stage with `motion_hint` ([`ModelConfig::motion_hint`]; its channels come last, so
    /// [`crate::train::copy_matching`] grows a decoder without them with zeros there).
    pub fn with_sky(
        p: nn::Path,
        enc: &[i64],
        dec: &[i64],
        image_skip: bool,
        sky: Option<f64>,
        sky_residual: bool,
        motion_hint: bool,
    ) -> Self {
        let n = enc.len();
        let mut up = Vec::new();
        let mut fuse = Vec::new();
        for l in (0..n).rev() {
            let cin = if l == n - 1 { enc[l] } else { dec[l + 1] };
            up.push(conv(&p / format!("up{l}"), cin, dec[l], 3, 1));
            let skip = match l {
                0 if image_skip => IMAGE_SKIP_CHANNELS,
                0 => 0,
                _ => enc[l - 1],
            };
            let hint = if motion_hint { MOTION_HINT_CHANNELS } else { 0 };
            fuse.push(conv(
                &p / format!("fuse{l}"),
                dec[l] + skip + hint,
                dec[l],
                3,
                1,
            ));
        }
        DepthDecoder {
            blocks: up.iter().map(|_| Vec::new()).collect(),
            up,
            fuse,
            out: conv(&p / "disp", dec[0], 1, 3, 1),
            image_skip,
            motion_hint,
            sky: sky.map(|_| SkyHead::new(p / SKY_HEAD_PATH, dec[0], sky_residual)),
            sky_threshold: sky.unwrap_or(0.0),
            surface_cap_logit: f64::NEG_INFINITY,
        }
    }

    /// The same decoder publishing every pixel its sky head calls a surface within the
    /// range, `far_depth` metres ([`range_cap_depth`]; the disparity mapping's `min_depth`
    /// and `max_depth`): the head alone decides what is +inf. Without it a surface the depth
    /// places a little beyond the range (a facade at 70 m put at 85 m) is +inf as well,
    /// which is most of the surfaces published +inf (models/EXPERIMENTS.md: "The head alone
    /// decides +inf"). No effect without a sky head.
    pub fn with_range_cap(mut self, min_depth: f64, max_depth: f64, far_depth: f64) -> Self {
        self.surface_cap_logit = depth_to_logit(range_cap_depth(far_depth), min_depth, max_depth);
        self
    }

    /// The lowest disparity logit a surface is published at ([`DepthDecoder::with_range_cap`]).
    pub fn surface_cap_logit(&self) -> f64 {
        self.surface_cap_logit
    }

    /// The same decoder with `blocks` residual blocks after each stage's fuse conv
    /// ([`ModelConfig::decoder_blocks`]), under the same path `p` as [`DepthDecoder::with_sky`]
    /// and the same `dec` widths. Each block adds `conv(elu(conv(x)))` to `x`, its second
    /// conv initialised to zero: it starts as the identity, so a decoder grown blocks by
    /// `init` from one without them starts as that decoder exactly.
    pub fn with_residual_blocks(mut self, p: nn::Path, dec: &[i64], blocks: usize) -> Self {
        let n = dec.len();
        self.blocks = (0..n)
            .rev()
            .map(|l| {
                let c = dec[l];
                (0..blocks)
                    .map(|j| IdentityBlock::new(&p, &format!("fuse{l}r{j}"), c, c))
                    .collect()
            })
            .collect();
        self
    }

    /// The sky logit above which the published depth is +inf.
    pub fn sky_threshold(&self) -> f64 {
        self.sky_threshold
    }

    /// Whether there is a sky head (so a threshold that means something).
    pub fn has_sky_head(&self) -> bool {
        self.sky.is_some()
    }

    /// Publishes +inf above this sky logit instead of the file's
    /// ([`ModelConfig::sky_threshold`]), e.g. to choose it on the val split.
    pub fn set_sky_threshold(&mut self, logit: f64) {
        self.sky_threshold = logit;
    }

    /// Disparity logit from the encoder's features and `image`, the normalised image at
    /// full resolution (B x 3 x H x W; read only with `image_skip`).
    pub fn forward(&self, feats: &[Tensor], image: &Tensor) -> Tensor {
        self.forward_parts(feats, image, None, None).0
    }

    /// Whether the decoder reads the motion hint ([`ModelConfig::motion_hint`]).
    pub fn reads_motion_hint(&self) -> bool {
        self.motion_hint
    }

    /// Whether the sky head corrects the Oracle's sky of frame t ([`ModelConfig::sky_residual`]).
    pub fn sky_residual(&self) -> bool {
        self.sky.as_ref().is_some_and(|h| h.residual)
    }

    /// The disparity logit and, with `sky` and a sky head, the sky logit (B x 1 x H x W).
    /// `sky` holds what a residual head corrects: the Oracle's sky logit of frame t (`None`
    /// inside for a plain head). `hint` is the motion hint at full resolution (B x 2 x H x W,
    /// [`crate::geometry::motion_hint`]), read only with `motion_hint`; `None` reads as zeros.
    pub fn forward_parts(
        &self,
        feats: &[Tensor],
        image: &Tensor,
        hint: Option<&Tensor>,
        sky: Option<Option<&Tensor>>,
    ) -> (Tensor, Option<Tensor>) {
        let n = feats.len();
        let mut x = feats[n - 1].shallow_clone();
        for (i, l) in (0..n).rev().enumerate() {
            x = up2(&self.up[i].forward(&x).elu());
            if l > 0 {
                x = Tensor::cat(&[&x, &feats[l - 1]], 1);
            } else if self.image_skip {
                x = Tensor::cat(&[&x, &image_like(image, &x)], 1);
            }
            if self.motion_hint {
                let s = x.size();
                let h = match hint {
                    // Area averages: the trust channel then says how much of a cell moved.
                    Some(h) if h.size()[2..] != s[2..] => h.adaptive_avg_pool2d([s[2], s[3]]),
                    Some(h) => h.shallow_clone(),
                    None => x.zeros_like().narrow(1, 0, MOTION_HINT_CHANNELS),
                };
                x = Tensor::cat(&[&x, &h.to_kind(x.kind())], 1);
            }
            x = self.fuse[i].forward(&x).elu();
            for block in &self.blocks[i] {
                x = block.forward(&x, &x);
            }
        }
        let sky = self
            .sky
            .as_ref()
            .zip(sky)
            .map(|(h, sky_t)| h.forward(&x, image, sky_t));
        (self.out.forward(&x), sky)
    }
}

/// The mean of a logit (B x C x H x W) and the same network's logit on the mirrored input,
/// flipped back: test-time mirror averaging (monodepth2's post-processing, without its
/// edge ramp).
pub fn mirror_average(logit: &Tensor, mirrored: &Tensor) -> Tensor {
    (logit + mirrored.flip([-1])) * 0.5
}

/// [`mirror_average`] of two passes' sky logits, where both passes have one.
pub fn mirror_average_sky(sky: Option<&Tensor>, mirrored: Option<&Tensor>) -> Option<Tensor> {
    match (sky, mirrored) {
        (Some(a), Some(b)) => Some(mirror_average(a, b)),
        (a, _) => a.map(|a| a.shallow_clone()),
    }
}

/// Disparity logit -> depth in metres (monodepth2's mapping of a sigmoid to [min, max] depth).
pub fn logit_to_depth(logit: &Tensor, min_depth: f64, max_depth: f64) -> Tensor {
    let (min_disp, max_disp) = (1.0 / max_depth, 1.0 / min_depth);
    (logit.sigmoid() * (max_disp - min_disp) + min_disp).reciprocal()
}

/// Metric depth with every value at or beyond `far` (metres) set to +inf, REP 118's "no
/// return within range": what the node publishes and what evaluation scores for a network
/// without a sky head ([`RangeCut`] for one with).
pub fn far_to_infinity(depth: &Tensor, far: f64) -> Tensor {
    RangeCut::metric(far).apply(depth)
}

/// [`far_to_infinity`] on a buffer.
pub fn far_to_infinity_slice(depth: &mut [f32], far: f64) {
    RangeCut::metric(far).apply_slice(depth)
}

/// How a network's depth, once in metres, is cut to REP 118's range before it is published
/// and scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeCut {
    /// Metres: a depth at or beyond it is no return within range (+inf).
    pub far: f64,
    /// The factor that took the network's depth to metres: 1 for metric networks, the
    /// camera-height scale for learned-pose ones.
    pub scale: f64,
    /// Whether a sky head decided which pixels are sky (published at the disparity's far
    /// end, at or beyond `far` in the network's own units). Those stay +inf whatever the
    /// scale: a scale under 1 (a camera mounted lower than the network's depth implies)
    /// would otherwise bring the sky within the range, a wall where there is nothing.
    pub sky_head: bool,
}

impl RangeCut {
    /// A metric network without a sky head: at or beyond `far`, +inf.
    pub fn metric(far: f64) -> Self {
        RangeCut {
            far,
            scale: 1.0,
            sky_head: false,
        }
    }

    /// Metres from which a depth is +inf: `far`; with a sky head also `far` in the
    /// network's own units, where the head's sky lies.
    fn infinite_from(&self) -> f64 {
        if self.sky_head {
            self.far * self.scale.min(1.0)
        } else {
            self.far
        }
    }

    /// The published depth of one value `d` (metres); NaN (unknown) stays NaN.
    pub fn cut(&self, d: f64) -> f64 {
        if d >= self.infinite_from() {
            f64::INFINITY
        } else {
            d
        }
    }

    /// [`Self::cut`] of every value of `depth`.
    pub fn apply(&self, depth: &Tensor) -> Tensor {
        depth.masked_fill(&depth.ge(self.infinite_from()), f64::INFINITY)
    }

    /// [`Self::cut`] of every value of a buffer.
    pub fn apply_slice(&self, depth: &mut [f32]) {
        for d in depth.iter_mut() {
            *d = self.cut(f64::from(*d)) as f32;
        }
    }
}

/// The RGB encoder of a preset.
#[derive(Debug)]
pub enum RgbEncoder {
    /// Tiny: a strided conv pyramid.
    Pyramid(PyramidEncoder),
    /// Paper: ResNeXt-50 (32x4d).
    ResNeXt(Box<ResNeXt50>),
}

impl RgbEncoder {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> Self {
        match cfg.preset {
            Preset::Tiny => RgbEncoder::Pyramid(PyramidEncoder::with_blocks(
                p,
                3,
                &cfg.rgb_channels,
                cfg.encoder_blocks,
            )),
            Preset::Paper => {
                assert_eq!(cfg.rgb_channels, resnext::CHANNELS, "paper preset channels");
                RgbEncoder::ResNeXt(Box::new(ResNeXt50::new(p, 3)))
            }
        }
    }

    /// Features of every level of one frame: B x C_l x H/2^(l+1) x W/2^(l+1).
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        match self {
            RgbEncoder::Pyramid(e) => e.forward(x),
            RgbEncoder::ResNeXt(e) => e.forward(x),
        }
    }

    /// Batch norm in training mode (ResNeXt only; the pyramid has none).
    pub fn set_train(&self, train: bool) {
        if let RgbEncoder::ResNeXt(e) = self {
            e.set_train(train);
        }
    }
}

/// The after-the-fact depth network: RGB encoder + depth decoder on one frame.
#[derive(Debug)]
pub struct Oracle {
    pub encoder: RgbEncoder,
    pub decoder: DepthDecoder,
}

impl Oracle {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> Self {
        Oracle {
            encoder: RgbEncoder::new(p / "rgb_encoder", cfg),
            decoder: DepthDecoder::with_sky(
                p / "depth_decoder",
                &cfg.rgb_channels,
                &cfg.decoder_channels,
                cfg.decoder_image_skip,
                cfg.sky_head.then_some(cfg.sky_threshold),
                false,
                cfg.motion_hint,
            )
            .with_residual_blocks(
                p / "depth_decoder",
                &cfg.decoder_channels,
                cfg.decoder_blocks,
            )
            .with_range_cap(cfg.min_depth, cfg.max_depth, cfg.far_depth),
        }
    }

    /// Disparity logit of images B x 3 x H x W (values in [0, 1]).
    pub fn forward(&self, image: &Tensor) -> Tensor {
        let image = normalise(image);
        self.decoder.forward(&self.encoder.forward(&image), &image)
    }

    /// The disparity logit and, with a sky head, the sky logit of images B x 3 x H x W;
    /// `hint` as [`DepthDecoder::forward_parts`]'s.
    pub fn forward_parts(&self, image: &Tensor, hint: Option<&Tensor>) -> (Tensor, Option<Tensor>) {
        let image = normalise(image);
        self.decoder
            .forward_parts(&self.encoder.forward(&image), &image, hint, Some(None))
    }
}

/// Images in [0, 1] to roughly zero mean, unit range.
pub fn normalise(image: &Tensor) -> Tensor {
    (image - 0.45) / 0.225
}

/// Convolutional GRU cell.
#[derive(Debug)]
pub struct ConvGru {
    gates: nn::Conv2D,
    candidate: nn::Conv2D,
    hidden: i64,
}

impl ConvGru {
    pub fn new(p: nn::Path, input: i64, hidden: i64) -> Self {
        ConvGru {
            gates: conv(&p / "gates", input + hidden, 2 * hidden, 3, 1),
            candidate: conv(&p / "cand", input + hidden, hidden, 3, 1),
            hidden,
        }
    }

    pub fn step(&self, x: &Tensor, h: &Tensor) -> Tensor {
        let g = self.gates.forward(&Tensor::cat(&[x, h], 1)).sigmoid();
        let (z, r) = (
            g.narrow(1, 0, self.hidden),
            g.narrow(1, self.hidden, self.hidden),
        );
        let n = self
            .candidate
            .forward(&Tensor::cat(&[x, &(&r * h)], 1))
            .tanh();
        (1.0 - &z) * h + z * n
    }
}

/// Convolutional LSTM cell.
#[derive(Debug)]
pub struct ConvLstm {
    gates: nn::Conv2D,
    hidden: i64,
}

impl ConvLstm {
    pub fn new(p: nn::Path, input: i64, hidden: i64) -> Self {
        ConvLstm {
            gates: conv(p, input + hidden, 4 * hidden, 3, 1),
            hidden,
        }
    }

    pub fn step(&self, x: &Tensor, state: &(Tensor, Tensor)) -> (Tensor, Tensor) {
        let (h, c) = state;
        let g = self.gates.forward(&Tensor::cat(&[x, h], 1));
        let part = |i: i64| g.narrow(1, i * self.hidden, self.hidden);
        let (i, f, o, cand) = (
            part(0).sigmoid(),
            part(1).sigmoid(),
            part(2).sigmoid(),
            part(3).tanh(),
        );
        let c = f * c + i * cand;
        (o * c.tanh(), c)
    }
}

/// RGB forecasting block: per level a 1x1 reduction, a ConvGRU unrolled over the window
/// (intra-level) fed the upsampled hidden state of the coarser level (inter-level, top-down),
/// and a 1x1 projection of [last hidden, frame t's feature] initialised to pass frame t's
/// feature through unchanged, so the forecaster starts as Copy-Last.
#[derive(Debug)]
pub struct RgbForecaster {
    reduce: Vec<nn::Conv2D>,
    cells: Vec<ConvGru>,
    project: Vec<nn::Conv2D>,
    /// Warp-then-refine: per level a zero-initialised conv from the hidden state (and the
    /// upsampled coarser displacement) to a residual displacement, pixels of that level.
    displace: Option<Vec<nn::Conv2D>>,
    /// Ego-motion input ([`ModelConfig::ego_motion`]): per level a zero-initialised linear
    /// layer from a window step's six ego-motion numbers to an offset of that step's input.
    ego: Option<Vec<nn::Linear>>,
    /// Flow input ([`ModelConfig::flow_to_rgb`]): per level a zero-initialised 3x3 conv from
    /// a window step's flow features to an offset of that step's input.
    flow_in: Option<Vec<nn::Conv2D>>,
    /// Refinement ([`ModelConfig::refine_blocks`]): per level, residual blocks over [last
    /// hidden state, forecast feature] adding to the forecast feature.
    refine: Vec<Vec<IdentityBlock>>,
    hidden: Vec<i64>,
}

impl RgbForecaster {
    pub fn new(p: nn::Path, feat: &[i64], hidden: &[i64]) -> Self {
        Self::with_warp(p, feat, hidden, false)
    }

    /// With `warp_refine`, frame t's features are moved by a forecast displacement field
    /// before the projection (F2M's warp-then-refine).
    pub fn with_warp(p: nn::Path, feat: &[i64], hidden: &[i64], warp_refine: bool) -> Self {
        let n = feat.len();
        let mut reduce = Vec::new();
        let mut cells = Vec::new();
        let mut project = Vec::new();
        for l in 0..n {
            reduce.push(conv(&p / format!("reduce{l}"), feat[l], hidden[l], 1, 1));
            let top_down = if l + 1 < n { hidden[l + 1] } else { 0 };
            cells.push(ConvGru::new(
                &p / format!("gru{l}"),
                hidden[l] + top_down,
                hidden[l],
            ));
            let proj = conv(&p / format!("proj{l}"), hidden[l] + feat[l], feat[l], 1, 1);
            tch::no_grad(|| {
                let w = Tensor::zeros(
                    [feat[l], hidden[l] + feat[l], 1, 1],
                    (Kind::Float, p.device()),
                );
                w.narrow(1, hidden[l], feat[l]).copy_(
                    &Tensor::eye(feat[l], (Kind::Float, p.device())).view([feat[l], feat[l], 1, 1]),
                );
                let mut ws = proj.ws.shallow_clone();
                ws.copy_(&w);
                if let Some(b) = &proj.bs {
                    let mut b = b.shallow_clone();
                    let _ = b.zero_();
                }
            });
            project.push(proj);
        }
        let displace = warp_refine.then(|| {
            (0..n)
                .map(|l| zero_conv(&p / format!("displace{l}"), hidden[l] + 2, 2, 3))
                .collect()
        });
        RgbForecaster {
            reduce,
            cells,
            project,
            displace,
            ego: None,
            flow_in: None,
            refine: (0..n).map(|_| Vec::new()).collect(),
            hidden: hidden.to_vec(),
        }
    }

    /// Adds `blocks` refinement blocks per level ([`ModelConfig::refine_blocks`]), under
    /// the same path `p` and the same `feat` widths as [`RgbForecaster::with_warp`]. Each
    /// adds `conv(elu(conv([h, f])))` to the forecast feature `f` (3x3 convs, so the
    /// forecast can be corrected where the warp cannot move it: disocclusions, content that
    /// changes shape), its second conv initialised to zero: a forecaster grown blocks by
    /// `init` starts as the one it came from exactly.
    pub fn with_refine_blocks(mut self, p: nn::Path, feat: &[i64], blocks: usize) -> Self {
        self.refine = feat
            .iter()
            .zip(&self.hidden)
            .enumerate()
            .map(|(l, (&c, &h))| {
                (0..blocks)
                    .map(|j| IdentityBlock::new(&p, &format!("refine{l}r{j}"), h + c, c))
                    .collect()
            })
            .collect();
        self
    }

    /// Refinement blocks per level.
    pub fn refine_blocks(&self) -> usize {
        self.refine.first().map_or(0, Vec::len)
    }

    fn refined(&self, l: usize, h: &Tensor, f: Tensor) -> Tensor {
        self.refine[l]
            .iter()
            .fold(f, |f, block| block.forward(&Tensor::cat(&[h, &f], 1), &f))
    }

    /// Adds the ego-motion input: zero at the start, so the forecast is unchanged until it
    /// trains.
    pub fn with_ego_motion(mut self, p: nn::Path) -> Self {
        let zero = nn::LinearConfig {
            ws_init: nn::Init::Const(0.0),
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        };
        self.ego = Some(
            self.hidden
                .iter()
                .enumerate()
                .map(|(l, &h)| nn::linear(&p / format!("ego{l}"), EGO_MOTION_DIM, h, zero))
                .collect(),
        );
        self
    }

    /// Whether this block reads the ego-motion.
    pub fn reads_ego_motion(&self) -> bool {
        self.ego.is_some()
    }

    /// Adds the flow input (`flow_channels`: the flow encoder's width per level): zero at
    /// the start, so the forecast is unchanged until it trains.
    pub fn with_flow_input(mut self, p: nn::Path, flow_channels: &[i64]) -> Self {
        self.flow_in = Some(
            self.hidden
                .iter()
                .zip(flow_channels)
                .enumerate()
                .map(|(l, (&h, &c))| zero_conv(&p / format!("flow_in{l}"), c, h, 3))
                .collect(),
        );
        self
    }

    /// Whether this block reads the window's flow features.
    pub fn reads_flow(&self) -> bool {
        self.flow_in.is_some()
    }

    /// `frames[τ][l]`: features of window frame τ (oldest first) at level l. Returns the
    /// forecast feature of every level.
    ///
    /// `ego`: B x window x 6, [`crate::data::ego_motion_of`] of the window, read where the
    /// block has the ego-motion input (`None` leaves that input out). `flow[τ][l]`: the flow
    /// features of window frame τ, read where the block has the flow input.
    pub fn forward(
        &self,
        frames: &[Vec<Tensor>],
        ego: Option<&Tensor>,
        flow: Option<&[Vec<Tensor>]>,
    ) -> Vec<Tensor> {
        let n = self.cells.len();
        let last = &frames[frames.len() - 1];
        let mut hidden: Vec<Option<Tensor>> = (0..n).map(|_| None).collect();
        for (step, feats) in frames.iter().enumerate() {
            for l in (0..n).rev() {
                let x = self.reduce[l].forward(&feats[l]).elu();
                // Not in place: the ELU's backward reads its output.
                let x = match (&self.ego, ego) {
                    (Some(layers), Some(ego)) => {
                        let s = x.size();
                        let e = layers[l].forward(&ego.select(1, step as i64).to_kind(x.kind()));
                        x + e.view([s[0], s[1], 1, 1])
                    }
                    _ => x,
                };
                let x = match (&self.flow_in, flow.and_then(|f| f.get(step))) {
                    (Some(convs), Some(f)) => {
                        let (s, o) = (x.size(), convs[l].forward(&f[l]));
                        if o.size()[2..] == s[2..] {
                            x + o
                        } else {
                            x + upsample_to(&o, s[2], s[3])
                        }
                    }
                    _ => x,
                };
                let s = x.size();
                let h = hidden[l].take().unwrap_or_else(|| {
                    Tensor::zeros([s[0], self.hidden[l], s[2], s[3]], (x.kind(), x.device()))
                });
                let x = match hidden.get(l + 1).and_then(|h| h.as_ref()) {
                    Some(coarse) => Tensor::cat(&[&x, &upsample_to(coarse, s[2], s[3])], 1),
                    None => x,
                };
                hidden[l] = Some(self.cells[l].step(&x, &h));
            }
        }
        let h_of = |l: usize| {
            hidden[l]
                .as_ref()
                .map(|h| h.shallow_clone())
                .unwrap_or_else(|| last[l].zeros_like())
        };
        let Some(displace) = &self.displace else {
            return (0..n)
                .map(|l| {
                    let h = h_of(l);
                    let f = self.project[l].forward(&Tensor::cat(&[&h, &last[l]], 1));
                    self.refined(l, &h, f)
                })
                .collect();
        };
        // Coarse to fine: each level refines the upsampled (and doubled) coarser field.
        let mut out: Vec<Tensor> = Vec::with_capacity(n);
        let mut field: Option<Tensor> = None;
        for l in (0..n).rev() {
            let s = last[l].size();
            let up = match &field {
                Some(f) => upsample_to(f, s[2], s[3]) * 2.0,
                None => Tensor::zeros([s[0], 2, s[2], s[3]], (last[l].kind(), last[l].device())),
            };
            let h = h_of(l);
            let d = &up + displace[l].forward(&Tensor::cat(&[&h, &up], 1));
            let moved = warp_features(&last[l], &d);
            let f = self.project[l].forward(&Tensor::cat(&[&h, &moved], 1));
            out.push(self.refined(l, &h, f));
            field = Some(d);
        }
        out.reverse();
        out
    }
}

/// Numbers per window step of the ego-motion input ([`crate::data::ego_motion_of`]).
pub const EGO_MOTION_DIM: i64 = 6;

/// Flow forecasting block: one ConvLSTM per level over the window's flow features, then a 1x1 conv.
#[derive(Debug)]
pub struct FlowForecaster {
    cells: Vec<ConvLstm>,
    out: Vec<nn::Conv2D>,
    channels: Vec<i64>,
}

impl FlowForecaster {
    pub fn new(p: nn::Path, channels: &[i64]) -> Self {
        FlowForecaster {
            cells: channels
                .iter()
                .enumerate()
                .map(|(l, &c)| ConvLstm::new(&p / format!("lstm{l}"), c, c))
                .collect(),
            out: channels
                .iter()
                .enumerate()
                .map(|(l, &c)| conv(&p / format!("out{l}"), c, c, 1, 1))
                .collect(),
            channels: channels.to_vec(),
        }
    }

    pub fn forward(&self, frames: &[Vec<Tensor>]) -> Vec<Tensor> {
        (0..self.cells.len())
            .map(|l| {
                let s = frames[0][l].size();
                let z = Tensor::zeros(
                    [s[0], self.channels[l], s[2], s[3]],
                    (frames[0][l].kind(), frames[0][l].device()),
                );
                let mut state = (z.shallow_clone(), z);
                for f in frames {
                    state = self.cells[l].step(&f[l], &state);
                }
                self.out[l].forward(&state.0)
            })
            .collect()
    }
}

pub use crate::geometry::warp_features;

/// Local correlation (cost volume) of two feature maps within `radius`: B x (2r+1)^2 x H x W.
pub fn local_correlation(a: &Tensor, b: &Tensor, radius: i64) -> Tensor {
    let s = a.size();
    let padded = b.constant_pad_nd([radius, radius, radius, radius]);
    let mut out = Vec::new();
    for dy in 0..=2 * radius {
        for dx in 0..=2 * radius {
            let shifted = padded.narrow(2, dy, s[2]).narrow(3, dx, s[3]);
            out.push((a * shifted).mean_dim([1i64].as_slice(), true, a.kind()));
        }
    }
    Tensor::cat(&out, 1)
}

/// Cascaded flow decoder: per level, coarse to fine, upsample the coarser flow (scaling the
/// vectors), warp the last observed flow feature with it, correlate with the forecast flow
/// feature, and regress a residual. Returns the forecast flow at full resolution (pixels).
#[derive(Debug)]
pub struct FlowDecoder {
    regress: Vec<(nn::Conv2D, nn::Conv2D)>,
    radius: i64,
}

impl FlowDecoder {
    pub fn new(p: nn::Path, channels: &[i64], radius: i64) -> Self {
        let corr = (2 * radius + 1) * (2 * radius + 1);
        FlowDecoder {
            regress: channels
                .iter()
                .enumerate()
                .map(|(l, &c)| {
                    (
                        conv(&p / format!("r{l}a"), corr + c + 2, c, 3, 1),
                        conv(&p / format!("r{l}b"), c, 2, 3, 1),
                    )
                })
                .collect(),
            radius,
        }
    }

    pub fn forward(
        &self,
        forecast: &[Tensor],
        last_observed: &[Tensor],
        height: i64,
        width: i64,
    ) -> Tensor {
        let n = forecast.len();
        let mut flow: Option<Tensor> = None;
        for l in (0..n).rev() {
            let s = forecast[l].size();
            let up = match &flow {
                Some(f) => upsample_to(f, s[2], s[3]) * 2.0,
                None => Tensor::zeros(
                    [s[0], 2, s[2], s[3]],
                    (forecast[l].kind(), forecast[l].device()),
                ),
            };
            let warped = warp_features(&last_observed[l], &up);
            let corr = local_correlation(&forecast[l], &warped, self.radius);
            let (a, b) = &self.regress[l];
            let residual = b.forward(
                &a.forward(&Tensor::cat(&[&corr, &forecast[l], &up], 1))
                    .elu(),
            );
            flow = Some(up + residual);
        }
        let f = flow.unwrap_or_else(|| {
            Tensor::zeros([1, 2, height, width], (Kind::Float, tch::Device::Cpu))
        });
        let scale = width as f64 / f.size()[3] as f64;
        upsample_to(&f, height, width) * scale
    }
}

fn standardise(x: &Tensor) -> Tensor {
    let mean = x.mean_dim([1i64, 2, 3].as_slice(), true, x.kind());
    let std = x.std_dim([1i64, 2, 3].as_slice(), true, true);
    (x - mean) / (std + 1e-3)
}

/// DeFNet for one horizon: forecasting blocks, decoders and fusion. The RGB encoder is the
/// Oracle's, shared by all horizons and frozen, so that each frame is encoded once.
#[derive(Debug)]
pub struct DeFNet {
    pub flow_encoder: PyramidEncoder,
    pub rgb_forecaster: RgbForecaster,
    pub flow_forecaster: FlowForecaster,
    pub depth_decoder: DepthDecoder,
    pub flow_decoder: FlowDecoder,
    fusion: nn::Conv2D,
    /// Whether the flow branch is used (the no-flow ablation switches it off).
    pub use_flow: bool,
}

/// Intermediate outputs of a forecast.
pub struct DeFNetOutput {
    /// Fused disparity logit at full resolution, B x 1 x H x W.
    pub logit: Tensor,
    /// Forecast flow, B x 2 x H x W (pixels).
    pub flow: Tensor,
    /// Forecast RGB features of every level (what Eq. 2 of the paper regresses).
    pub features: Vec<Tensor>,
    /// Sky logit of the forecast frame (B x 1 x H x W; positive: no surface within range),
    /// with a sky head.
    pub sky: Option<Tensor>,
    /// The sky logit above which the published depth is +inf.
    pub sky_threshold: f64,
    /// The lowest disparity logit a surface is published at ([`DepthDecoder::with_range_cap`]).
    pub surface_cap_logit: f64,
}

impl DeFNetOutput {
    /// The published disparity logit: [`sky_to_far`] of the fused one.
    pub fn published_logit(&self) -> Tensor {
        sky_to_far(
            &self.logit,
            self.sky.as_ref(),
            self.sky_threshold,
            self.surface_cap_logit,
        )
    }

    /// The published disparity logit averaged over the mirror: `mirrored` is the same
    /// network's output on the mirrored window, its disparity and sky logits are averaged
    /// with these ([`mirror_average`]), then [`sky_to_far`] at this output's threshold.
    pub fn published_logit_mirror_averaged(&self, mirrored: &DeFNetOutput) -> Tensor {
        sky_to_far(
            &mirror_average(&self.logit, &mirrored.logit),
            mirror_average_sky(self.sky.as_ref(), mirrored.sky.as_ref()).as_ref(),
            self.sky_threshold,
            self.surface_cap_logit,
        )
    }
}

impl DeFNet {
    pub fn new(p: &nn::Path, cfg: &ModelConfig, use_flow: bool) -> Self {
        DeFNet {
            flow_encoder: PyramidEncoder::new(p / "flow_encoder", 2, &cfg.flow_channels),
            rgb_forecaster: {
                let f = RgbForecaster::with_warp(
                    p / "rgb_forecaster",
                    &cfg.rgb_channels,
                    &cfg.hidden_channels,
                    cfg.warp_refine,
                );
                let f = if cfg.ego_motion {
                    f.with_ego_motion(p / "rgb_forecaster")
                } else {
                    f
                };
                let f = if cfg.flow_to_rgb {
                    f.with_flow_input(p / "rgb_forecaster", &cfg.flow_channels)
                } else {
                    f
                };
                f.with_refine_blocks(p / "rgb_forecaster", &cfg.rgb_channels, cfg.refine_blocks)
            },
            flow_forecaster: FlowForecaster::new(p / "flow_forecaster", &cfg.flow_channels),
            depth_decoder: DepthDecoder::with_sky(
                p / "depth_decoder",
                &cfg.rgb_channels,
                &cfg.decoder_channels,
                cfg.decoder_image_skip,
                cfg.sky_head.then_some(cfg.sky_threshold),
                cfg.sky_residual,
                cfg.motion_hint,
            )
            .with_residual_blocks(
                p / "depth_decoder",
                &cfg.decoder_channels,
                cfg.decoder_blocks,
            )
            .with_range_cap(cfg.min_depth, cfg.max_depth, cfg.far_depth),
            flow_decoder: FlowDecoder::new(
                p / "flow_decoder",
                &cfg.flow_channels,
                cfg.correlation_radius,
            ),
            // Residual fusion over [norm(disparity logit), norm(flow)], zero at the start:
            // the fused output starts exactly as the decoder's.
            fusion: zero_conv(p / "fusion", 3, 1, 3),
            use_flow,
        }
    }

    /// Flow features of one flow field (B x 2 x H x W, pixels), scaled to a unit-ish range.
    pub fn encode_flow(&self, flow: &Tensor) -> Vec<Tensor> {
        self.flow_encoder.forward(&(flow / 10.0))
    }

    /// Forecast from the window's RGB features and flow features (oldest first); `image_t`
    /// is frame t's normalised image (read with [`ModelConfig::decoder_image_skip`] and by
    /// the sky head), `sky_t` the Oracle's sky logit of frame t (read by a residual sky head,
    /// [`ModelConfig::sky_residual`]).
    pub fn forward(
        &self,
        rgb: &[Vec<Tensor>],
        flow: &[Vec<Tensor>],
        frame_t: (&Tensor, Option<&Tensor>),
        height: i64,
        width: i64,
    ) -> DeFNetOutput {
        self.forward_with_ego(rgb, flow, frame_t, None, height, width)
    }

    /// Whether this forecaster reads the ego-motion ([`ModelConfig::ego_motion`]); its
    /// callers then pass it to [`DeFNet::forward_with_ego`].
    pub fn reads_ego_motion(&self) -> bool {
        self.rgb_forecaster.reads_ego_motion()
    }

    /// [`DeFNet::forward`] with the window's ego-motion (B x window x 6,
    /// [`crate::data::ego_motion_of`]) for a forecaster that reads it.
    pub fn forward_with_ego(
        &self,
        rgb: &[Vec<Tensor>],
        flow: &[Vec<Tensor>],
        (image_t, sky_t): (&Tensor, Option<&Tensor>),
        ego: Option<&Tensor>,
        height: i64,
        width: i64,
    ) -> DeFNetOutput {
        // The no-flow ablation keeps the flow out of the RGB branch too.
        let feats = self
            .rgb_forecaster
            .forward(rgb, ego, self.use_flow.then_some(flow));
        let (logit, sky) = self
            .depth_decoder
            .forward_parts(&feats, image_t, None, Some(sky_t));
        if !self.use_flow {
            let s = logit.size();
            return DeFNetOutput {
                logit: logit.shallow_clone(),
                flow: Tensor::zeros([s[0], 2, s[2], s[3]], (logit.kind(), logit.device())),
                features: feats,
                sky,
                sky_threshold: self.depth_decoder.sky_threshold(),
                surface_cap_logit: self.depth_decoder.surface_cap_logit(),
            };
        }
        let flow_feats = self.flow_forecaster.forward(flow);
        let flow = self
            .flow_decoder
            .forward(&flow_feats, &flow[flow.len() - 1], height, width);
        let fused = &logit
            + self
                .fusion
                .forward(&Tensor::cat(&[standardise(&logit), standardise(&flow)], 1));
        DeFNetOutput {
            logit: fused,
            flow,
            features: feats,
            sky,
            sky_threshold: self.depth_decoder.sky_threshold(),
            surface_cap_logit: self.depth_decoder.surface_cap_logit(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    #[test]
    fn a_positive_sky_logit_publishes_infinity_and_the_rest_is_unchanged() {
        let cfg = ModelConfig::tiny(0);
        let logit = Tensor::from_slice(&[1.5f32, -2.0, 0.3]);
        let sky = Tensor::from_slice(&[0.7f32, -0.1, 0.0]);
        let published = sky_to_far(&logit, Some(&sky), 0.0, f64::NEG_INFINITY);
        let depth = far_to_infinity(
            &logit_to_depth(&published, cfg.min_depth, cfg.max_depth),
            cfg.far_depth,
        );
        let raw = logit_to_depth(&logit, cfg.min_depth, cfg.max_depth);
        let d = |t: &Tensor, i: i64| t.double_value(&[i]);
        assert!(d(&depth, 0).is_infinite());
        assert_eq!(d(&depth, 1), d(&raw, 1));
        assert_eq!(d(&depth, 2), d(&raw, 2));
        assert_eq!(sky_to_far(&logit, None, 0.0, 0.0).double_value(&[0]), 1.5);
        // A higher threshold keeps the surface.
        let kept = sky_to_far(&logit, Some(&sky), 1.0, f64::NEG_INFINITY);
        assert_eq!(kept.double_value(&[0]), 1.5);
    }

    #[test]
    fn with_a_sky_head_the_sky_stays_infinite_whatever_the_scale() {
        let cap = range_cap_depth(80.0);
        // A headed network's own units: surfaces at 60 m and at the cap, sky at the far end.
        let own = [60.0f32, cap as f32, 100.0, f32::NAN];
        let publish = |scale: f64, sky_head: bool| {
            let cut = RangeCut {
                far: 80.0,
                scale,
                sky_head,
            };
            let scaled: Vec<f32> = own.iter().map(|d| d * scale as f32).collect();
            let mut slice = scaled.clone();
            cut.apply_slice(&mut slice);
            let tensor =
                Vec::<f32>::try_from(cut.apply(&Tensor::from_slice(&scaled))).expect("a vector");
            for (a, b) in slice.iter().zip(&tensor) {
                assert!(a == b || (a.is_nan() && b.is_nan()), "{slice:?} {tensor:?}");
            }
            slice
        };
        let close = |a: f32, b: f64| (f64::from(a) - b).abs() < 1e-3;
        // Scaled down to half, the sky lands at 50 m: still +inf; the surfaces as scaled.
        let d = publish(0.5, true);
        assert!(close(d[0], 30.0) && close(d[1], cap / 2.0), "{d:?}");
        assert!(d[2].is_infinite() && d[3].is_nan(), "{d:?}");
        // Without a head the depth in metres alone decides: the same sky is a surface.
        let d = publish(0.5, false);
        assert!(close(d[2], 50.0), "{d:?}");
        // Scaled up, what lands beyond the range in metres is +inf, with or without a head.
        for headed in [true, false] {
            let d = publish(1.5, headed);
            assert!(d[0].is_infinite() && d[1].is_infinite() && d[2].is_infinite());
        }
        let d = publish(1.2, true);
        assert!(close(d[0], 72.0) && d[1].is_infinite(), "{d:?}");
        let mut m = [79.0f32, 80.0];
        far_to_infinity_slice(&mut m, 80.0);
        assert_eq!(m, [79.0, f32::INFINITY]);
    }

    #[test]
    fn with_a_sky_head_a_surface_beyond_the_range_is_published_just_inside_it() {
        let cfg = ModelConfig::tiny(0);
        let to_logit = |d: f64| depth_to_logit(d, cfg.min_depth, cfg.max_depth);
        // The logit mapping inverts logit_to_depth.
        for d in [0.5, 12.0, 79.0] {
            let back = logit_to_depth(&Tensor::from(to_logit(d)), cfg.min_depth, cfg.max_depth);
            assert!((back.double_value(&[]) / d - 1.0).abs() < 1e-9, "{d}");
        }
        // Surfaces at 90 m and 20 m, and sky; the head calls the first two surfaces.
        let logit = Tensor::from_slice(&[to_logit(90.0), to_logit(20.0), to_logit(90.0)]);
        let sky = Tensor::from_slice(&[-1.0, -1.0, 1.0]);
        let cap = to_logit(range_cap_depth(cfg.far_depth));
        let publish = |sky: Option<&Tensor>| {
            let p = sky_to_far(&logit, sky, 0.0, cap);
            let depth = far_to_infinity(
                &logit_to_depth(&p, cfg.min_depth, cfg.max_depth),
                cfg.far_depth,
            );
            Vec::<f64>::try_from(depth).expect("a vector")
        };
        let d = publish(Some(&sky));
        assert!(d[0] < cfg.far_depth && d[0] > 0.99 * cfg.far_depth, "{d:?}");
        assert!((d[1] - 20.0).abs() < 1e-6, "{d:?}");
        assert!(d[2].is_infinite(), "{d:?}");
        // Without a head the depth alone decides: 90 m is beyond the range, +inf.
        let d = publish(None);
        assert!(d[0].is_infinite() && d[2].is_infinite() && (d[1] - 20.0).abs() < 1e-6);
        // The decoders of both networks carry the cap of their configuration.
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let headed = ModelConfig {
            sky_head: true,
            ..cfg.clone()
        };
        let oracle = Oracle::new(&(vs.root() / "oracle"), &headed);
        assert!((oracle.decoder.surface_cap_logit() - cap).abs() < 1e-12);
        let net = DeFNet::new(&(vs.root() / "defnet"), &headed, true);
        assert!((net.depth_decoder.surface_cap_logit() - cap).abs() < 1e-12);
    }

    /// A forecaster of `cfg` and one of `grown` (`cfg` with an input added) holding the
    /// first's variables, and the added layers besides (a weight and a bias per level).
    /// `a` built from `cfg`, `b` from `grown` with `a`'s variables copied in: `b` has
    /// `extra` more variables per pyramid level.
    fn grown_pair_by(
        cfg: &ModelConfig,
        grown: &ModelConfig,
        extra: usize,
    ) -> ((nn::VarStore, DeFNet), (nn::VarStore, DeFNet)) {
        let dev = tch::Device::Cpu;
        let (vs_a, mut vs_b) = (nn::VarStore::new(dev), nn::VarStore::new(dev));
        let a = DeFNet::new(&vs_a.root(), cfg, true);
        let b = DeFNet::new(&vs_b.root(), grown, true);
        vs_b.copy(&vs_a).expect_err("b has variables that a lacks");
        let named_a = vs_a.variables();
        tch::no_grad(|| {
            for (name, mut v) in vs_b.variables() {
                if let Some(src) = named_a.get(&name) {
                    v.copy_(src);
                }
            }
        });
        assert_eq!(vs_b.len(), vs_a.len() + extra * cfg.hidden_channels.len());
        ((vs_a, a), (vs_b, b))
    }

    /// [`grown_pair_by`] one zero-initialised layer (a weight and a bias) per level.
    fn grown_pair(
        cfg: &ModelConfig,
        grown: &ModelConfig,
    ) -> ((nn::VarStore, DeFNet), (nn::VarStore, DeFNet)) {
        grown_pair_by(cfg, grown, 2)
    }

    /// Four random normalised images and their features from a fresh RGB encoder in `vs`.
    fn window_of_random_images(
        vs: &nn::VarStore,
        cfg: &ModelConfig,
    ) -> (Vec<Tensor>, Vec<Vec<Tensor>>) {
        let encoder = RgbEncoder::new(&vs.root() / "e", cfg);
        let images: Vec<Tensor> = (0..4)
            .map(|_| {
                normalise(&Tensor::rand(
                    [1, 3, 64, 128],
                    (Kind::Float, tch::Device::Cpu),
                ))
            })
            .collect();
        let rgb = images.iter().map(|i| encoder.forward(i)).collect();
        (images, rgb)
    }

    #[test]
    fn an_ego_motion_forecaster_starts_as_the_one_without_and_then_reads_it() {
        tch::manual_seed(4);
        let cfg = ModelConfig::tiny(5);
        let with = ModelConfig {
            ego_motion: true,
            ..cfg.clone()
        };
        let dev = tch::Device::Cpu;
        let ((vs_a, a), (vs_b, b)) = grown_pair(&cfg, &with);
        assert!(!a.reads_ego_motion() && b.reads_ego_motion());
        let (images, rgb) = window_of_random_images(&vs_a, &cfg);
        let flow: Vec<Vec<Tensor>> = (0..4)
            .map(|_| a.encode_flow(&(Tensor::randn([1, 2, 64, 128], (Kind::Float, dev)) * 3.0)))
            .collect();
        let ego = Tensor::randn([1, 4, 6], (Kind::Float, dev));
        let logit = |net: &DeFNet, ego: Option<&Tensor>| {
            tch::no_grad(|| {
                net.forward_with_ego(&rgb, &flow, (&images[3], None), ego, 64, 128)
                    .logit
            })
        };
        let start = (logit(&b, Some(&ego)) - logit(&a, None)).abs().max();
        assert_eq!(start.double_value(&[]), 0.0);
        // As if trained: the recurrent state reaches the output only once the projection
        // and the displacement have moved from their Copy-Last start.
        tch::no_grad(|| {
            for (name, mut v) in vs_b.variables() {
                if name.starts_with("rgb_forecaster.") {
                    let _ = v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, dev)) * 0.1));
                }
            }
        });
        let read = (logit(&b, Some(&ego)) - logit(&b, Some(&(&ego * 2.0))))
            .abs()
            .max()
            .double_value(&[]);
        assert!(read > 1e-4, "the forecast ignores the ego-motion ({read})");
    }

    #[test]
    fn a_flow_to_rgb_forecaster_starts_as_the_one_without_and_then_reads_the_flow() {
        tch::manual_seed(5);
        let cfg = ModelConfig::tiny(10);
        let with = ModelConfig {
            flow_to_rgb: true,
            ..cfg.clone()
        };
        let dev = tch::Device::Cpu;
        let ((vs_a, a), (vs_b, b)) = grown_pair(&cfg, &with);
        assert!(!a.rgb_forecaster.reads_flow() && b.rgb_forecaster.reads_flow());
        let (images, rgb) = window_of_random_images(&vs_a, &cfg);
        let fields: Vec<Tensor> = (0..4)
            .map(|_| Tensor::randn([1, 2, 64, 128], (Kind::Float, dev)) * 3.0)
            .collect();
        let logit = |net: &DeFNet, scale: f64| {
            tch::no_grad(|| {
                let flow: Vec<Vec<Tensor>> = fields
                    .iter()
                    .map(|f| net.encode_flow(&(f * scale)))
                    .collect();
                net.forward(&rgb, &flow, (&images[3], None), 64, 128).logit
            })
        };
        let start = (logit(&b, 1.0) - logit(&a, 1.0)).abs().max();
        assert_eq!(start.double_value(&[]), 0.0);
        // As if trained: move the RGB forecasting block only. The fusion stays at zero, so
        // the flow can reach the output only through the new input.
        for vs in [&vs_a, &vs_b] {
            tch::manual_seed(6);
            tch::no_grad(|| {
                let mut vars: Vec<_> = vs.variables().into_iter().collect();
                vars.sort_by(|x, y| x.0.cmp(&y.0));
                for (name, mut v) in vars {
                    if name.starts_with("rgb_forecaster.") {
                        let _ = v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, dev)) * 0.1));
                    }
                }
            });
        }
        let diff = |net: &DeFNet| {
            (logit(net, 1.0) - logit(net, 2.0))
                .abs()
                .max()
                .double_value(&[])
        };
        assert_eq!(
            diff(&a),
            0.0,
            "without the input the flow reaches depth only by the fusion"
        );
        let read = diff(&b);
        assert!(read > 1e-4, "the forecast ignores the flow ({read})");
    }

    #[test]
    fn a_refined_forecaster_starts_as_the_one_without_and_then_corrects_it() {
        tch::manual_seed(7);
        let cfg = ModelConfig::tiny(5);
        let with = ModelConfig {
            refine_blocks: 1,
            ..cfg.clone()
        };
        // Two convs (weight and bias each) per block and level.
        let ((vs_a, a), (vs_b, b)) = grown_pair_by(&cfg, &with, 4);
        assert_eq!(
            (
                a.rgb_forecaster.refine_blocks(),
                b.rgb_forecaster.refine_blocks()
            ),
            (0, 1)
        );
        let (images, rgb) = window_of_random_images(&vs_a, &cfg);
        let flow: Vec<Vec<Tensor>> = (0..4)
            .map(|_| {
                a.encode_flow(&Tensor::zeros(
                    [1, 2, 64, 128],
                    (Kind::Float, tch::Device::Cpu),
                ))
            })
            .collect();
        let logit = |net: &DeFNet| {
            tch::no_grad(|| net.forward(&rgb, &flow, (&images[3], None), 64, 128).logit)
        };
        let start = (logit(&b) - logit(&a)).abs().max().double_value(&[]);
        assert_eq!(
            start, 0.0,
            "the grown forecaster must start as the one it came from"
        );
        // As if trained: move the refinement blocks' second convs only.
        tch::no_grad(|| {
            for (name, mut v) in vs_b.variables() {
                if name.contains(".refine") && name.contains("b.") {
                    let _ =
                        v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, tch::Device::Cpu)) * 0.1));
                }
            }
        });
        let moved = (logit(&b) - logit(&a)).abs().max().double_value(&[]);
        assert!(
            moved > 1e-4,
            "the refinement blocks do not reach the forecast ({moved})"
        );
    }

    #[test]
    fn the_sky_head_sends_no_gradient_into_the_depth_network() {
        tch::manual_seed(1);
        let cfg = ModelConfig {
            sky_head: true,
            ..ModelConfig::tiny(0)
        };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let oracle = Oracle::new(&vs.root(), &cfg);
        let image = Tensor::rand([1, 3, 64, 128], (Kind::Float, tch::Device::Cpu));
        let (logit, sky) = oracle.forward_parts(&image, None);
        let sky = sky.expect("a sky head");
        assert_eq!(sky.size(), logit.size());
        sky.square().sum(Kind::Float).backward();
        let (mut head, mut depth) = (0, 0);
        for (name, v) in vs.variables() {
            let g = v.grad();
            let moved = g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0;
            if name.split('.').any(|p| p == SKY_HEAD_PATH) {
                assert!(moved, "{name}: the head itself got no gradient");
                head += 1;
            } else {
                assert!(
                    !moved,
                    "{name}: the sky head's loss reached the depth network"
                );
                depth += 1;
            }
        }
        assert!(
            head == 6 && depth > 10,
            "{head} head, {depth} other variables"
        );
    }

    #[test]
    fn a_residual_sky_head_starts_as_frame_ts_sky_and_reads_it() {
        tch::manual_seed(2);
        let cfg = ModelConfig {
            sky_head: true,
            sky_residual: true,
            ..ModelConfig::tiny(5)
        };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let encoder = RgbEncoder::new(&vs.root() / "e", &cfg);
        let decoder = DepthDecoder::with_sky(
            vs.root() / "d",
            &cfg.rgb_channels,
            &cfg.decoder_channels,
            false,
            Some(0.0),
            true,
            false,
        );
        assert!(decoder.sky_residual());
        let image = normalise(&Tensor::rand(
            [1, 3, 64, 128],
            (Kind::Float, tch::Device::Cpu),
        ));
        let feats = encoder.forward(&image);
        let sky_t = Tensor::randn([1, 1, 64, 128], (Kind::Float, tch::Device::Cpu)) * 5.0;
        let sky_of = |s: &Tensor| decoder.forward_parts(&feats, &image, None, Some(Some(s))).1;
        let start = sky_of(&sky_t).expect("a sky head");
        assert_eq!((&start - &sky_t).abs().max().double_value(&[]), 0.0);
        // A trained correction depends on the sky it corrects.
        tch::no_grad(|| {
            for (name, mut v) in vs.variables() {
                if name.contains(SKY_RESIDUAL_OUT) {
                    let _ = v.fill_(0.01);
                }
            }
        });
        let correction = |s: &Tensor| sky_of(s).expect("a sky head") - s;
        let moved = correction(&sky_t).abs().max().double_value(&[]);
        assert!(moved > 1e-3, "the correction stayed at zero ({moved})");
        let read = (correction(&sky_t) - correction(&(&sky_t + 3.0)))
            .abs()
            .max()
            .double_value(&[]);
        assert!(read > 1e-4, "the correction ignores frame t's sky ({read})");
    }
}
