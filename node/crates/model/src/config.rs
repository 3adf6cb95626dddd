//! One config struct for shapes, widths and horizons, saved beside the weights.

use serde::{Deserialize, Serialize};

/// Network presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Narrow encoders for 2 CPU cores, 64x128 input.
    Tiny,
    /// The paper's: ResNeXt-50 (32x4d) RGB encoder, 512x1024 input (needs a GPU to train).
    Paper,
}

/// Everything that fixes the networks' shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub preset: Preset,
    /// Input size, pixels.
    pub height: i64,
    pub width: i64,
    /// Channels of the RGB encoder's levels (level l at 1/2^(l+1) resolution).
    pub rgb_channels: Vec<i64>,
    /// Residual blocks (two 3x3 convs and a skip, as ResNet's basic block) after each level's
    /// strided conv in the tiny preset's RGB encoder. Files from before it existed had none.
    #[serde(default)]
    pub encoder_blocks: usize,
    /// Channels of the flow encoder's levels.
    pub flow_channels: Vec<i64>,
    /// Hidden channels of the recurrent forecasting cells per level.
    pub hidden_channels: Vec<i64>,
    /// Channels of the depth decoder per level.
    pub decoder_channels: Vec<i64>,
    /// Past frames in a window and the stride between them (frames t-9, t-6, t-3, t).
    pub window: usize,
    pub stride: usize,
    /// Horizon k in frames (0 for the after-the-fact Oracle).
    pub horizon: usize,
    /// Depth range of the disparity mapping, metres.
    pub min_depth: f64,
    pub max_depth: f64,
    /// Local correlation radius of the flow decoder, feature pixels.
    pub correlation_radius: i64,
    /// Warp-then-refine in the RGB forecasting block: per level, coarse to fine, a
    /// displacement field (initialised to zero, so the start is still Copy-Last) predicted
    /// from the recurrent state moves frame t's features before the projection. Files from
    /// before it existed had none.
    #[serde(default)]
    pub warp_refine: bool,
    /// Metric depth at or beyond this is published as +inf (REP 118: nothing within range),
    /// metres: at 64x128 and driving speeds, parallax beyond it is below a pixel over the
    /// window, so the depth net cannot tell such a surface from the sky.
    #[serde(default = "default_far_depth")]
    pub far_depth: f64,
    /// The depth decoder's last (full-resolution) stage also sees the image (frame t's for a
    /// forecast), so that edges such as the skyline can be placed to the pixel: the encoder's
    /// finest level is at half resolution. Files from before it existed had none.
    #[serde(default)]
    pub decoder_image_skip: bool,
    /// Residual blocks after each depth-decoder stage (more depth for the decoder, whose
    /// widths are the tiny preset's narrowest). Each starts as the identity, so an Oracle
    /// grown them by `init` starts as the one it came from. Files from before it: none.
    /// Left out of the JSON when 0, so a config without blocks reads and writes as before
    /// (the node's model id hashes the config).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub decoder_blocks: usize,
    /// A sky head beside the depth decoder: a per-pixel logit that the pixel has no surface
    /// within range (sky), read from the decoder's last features (detached: depth training
    /// never sees it) and the image. Where it is positive the published depth is +inf.
    /// Trained by `train`'s `sky_head` on labels from the view synthesis. Files from before
    /// it existed had none.
    #[serde(default)]
    pub sky_head: bool,
    /// Sky logit above which [`ModelConfig::sky_head`] publishes a pixel as +inf (0: even
    /// odds under the head's balanced loss). Raising it trades sky published as a surface
    /// for fewer surfaces published as sky; chosen on the val split.
    #[serde(default)]
    pub sky_threshold: f64,
    /// A forecaster's sky head ([`ModelConfig::sky_head`]) predicts a correction to the
    /// Oracle's sky logit of frame t, which it also reads, rather than the logit itself. The
    /// correction's last conv starts at zero, so a forecast's sky starts as frame t's
    /// (Copy-Last's), and training learns how the skyline moves. Off: files from before it.
    #[serde(default)]
    pub sky_residual: bool,
    /// The depth decoder also reads, at every level, what the previous frame's optical flow
    /// and the ego-motion triangulate for the current frame (`geometry::motion_hint`: an
    /// inverse depth and how far to trust it). Its new input channels start at zero, so a
    /// decoder grown from one without it computes what that one did. Where a frame has no
    /// pose or no previous frame the hint is zeros (nothing to trust). Off: the paper's
    /// model, and files from before it.
    #[serde(default)]
    pub motion_hint: bool,
    /// A forecaster also reads the ego-motion between its window frames (odometry from
    /// `/tf`, which every driving stack has; [`crate::data::ego_motion`]): per recurrent step
    /// the relative pose of the previous window frame to this one, as six numbers added to
    /// the step's input through a zero-initialised linear layer per level, so a forecaster
    /// grown from one without it computes what that one did. Off: the paper's model, and
    /// files from before it (left out of the JSON when off, so that the model ids of weights
    /// from before it, which hash the config, stay as they were).
    #[serde(default, skip_serializing_if = "is_false")]
    pub ego_motion: bool,
    /// The RGB forecasting block also reads the flow: per recurrent step and level, that
    /// window frame's flow features (the flow branch's encoder) are added to the ConvGRU's
    /// input through a zero-initialised 3x3 conv, so the recurrent state that drives the
    /// warp sees the motion per pixel rather than inferring it from the RGB features alone.
    /// A forecaster grown from one without it computes what that one did. Off: the paper's
    /// model (flow reaches depth only through the fusion), and files from before it (left
    /// out of the JSON when off, as `ego_motion`).
    #[serde(default, skip_serializing_if = "is_false")]
    pub flow_to_rgb: bool,
    /// Refinement blocks per level in the RGB forecasting block: after the warp and the
    /// projection, residual blocks of two 3x3 convs over [last hidden state, forecast
    /// feature] add a correction to the forecast feature (the projection alone is 1x1, so
    /// nothing the warp cannot move, such as a disocclusion, could be corrected). Each
    /// starts as the identity, so a forecaster grown them computes what it did. Left out
    /// of the JSON when 0, as `decoder_blocks`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub refine_blocks: usize,
}

/// Default of [`ModelConfig::far_depth`]: the evaluation cap (KITTI's 80 m).
pub const DEFAULT_FAR_DEPTH: f64 = 80.0;

fn default_far_depth() -> f64 {
    DEFAULT_FAR_DEPTH
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl ModelConfig {
    pub fn tiny(horizon: usize) -> Self {
        ModelConfig {
            preset: Preset::Tiny,
            height: 64,
            width: 128,
            rgb_channels: vec![16, 32, 48, 64],
            encoder_blocks: 2,
            flow_channels: vec![8, 12, 16, 24],
            hidden_channels: vec![16, 24, 32, 48],
            decoder_channels: vec![16, 24, 32, 48],
            window: 4,
            stride: 3,
            horizon,
            min_depth: 0.1,
            max_depth: 100.0,
            correlation_radius: 1,
            warp_refine: true,
            far_depth: DEFAULT_FAR_DEPTH,
            decoder_image_skip: false,
            decoder_blocks: 0,
            sky_head: false,
            sky_threshold: 0.0,
            sky_residual: false,
            motion_hint: false,
            ego_motion: false,
            flow_to_rgb: false,
            refine_blocks: 0,
        }
    }

    /// The paper preset: ResNeXt-50 (32x4d) at 512x1024, five pyramid levels. Widths past
    /// the encoder are our choice (the paper's appendix is missing): a LiteFlowNet-like flow
    /// pyramid and monodepth2's decoder widths.
    pub fn paper(horizon: usize) -> Self {
        ModelConfig {
            preset: Preset::Paper,
            height: 512,
            width: 1024,
            rgb_channels: super::resnext::CHANNELS.to_vec(),
            encoder_blocks: 0,
            flow_channels: vec![16, 32, 64, 96, 128],
            hidden_channels: vec![32, 64, 96, 128, 128],
            decoder_channels: vec![16, 32, 64, 128, 256],
            window: 4,
            stride: 3,
            horizon,
            min_depth: 0.1,
            max_depth: 100.0,
            correlation_radius: 3,
            warp_refine: true,
            far_depth: DEFAULT_FAR_DEPTH,
            decoder_image_skip: false,
            decoder_blocks: 0,
            sky_head: false,
            sky_threshold: 0.0,
            sky_residual: false,
            motion_hint: false,
            ego_motion: false,
            flow_to_rgb: false,
            refine_blocks: 0,
        }
    }

    /// The preset's config for `horizon`.
    pub fn of(preset: Preset, horizon: usize) -> Self {
        match preset {
            Preset::Tiny => Self::tiny(horizon),
            Preset::Paper => Self::paper(horizon),
        }
    }

    /// Frames spanned by the window: (window - 1) * stride + 1.
    pub fn span(&self) -> usize {
        (self.window - 1) * self.stride + 1
    }
}
