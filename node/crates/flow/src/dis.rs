//! OpenCV's DIS optical flow (Kroeger et al., ECCV 2016) on grey images: the field's standard
//! real-time dense flow on a CPU.

use defnet_msgs::image::{Encoding, ImageError};
use defnet_msgs::sensor_msgs::Image;
use defnet_msgs::std_msgs::Header;
use opencv::core::{Mat, Size, Vec2f};
use opencv::prelude::*;
use opencv::{core, imgproc, video};
use serde::{Deserialize, Serialize};

/// DIS's speed/quality presets (OpenCV's names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    Ultrafast,
    Fast,
    Medium,
}

/// How DIS is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisOptions {
    /// ultrafast, fast or medium.
    pub preset: Preset,
    /// Width the images are resized to (area averaging) before DIS, pixels; the height keeps
    /// the aspect ratio. 0, or a width at least the image's, runs at the image's size. The
    /// flow is returned at the image's size either way, its vectors rescaled.
    pub working_width: u32,
}

/// DIS medium at the image's own size: the most accurate setting (`defnet bench flow`).
impl Default for DisOptions {
    fn default() -> Self {
        DisOptions {
            preset: Preset::Medium,
            working_width: 0,
        }
    }
}

impl DisOptions {
    /// The node's built-in flow (and training's, and evaluation's), chosen by `defnet bench
    /// flow` (README): DIS medium has the lowest end-point error at every size; up to 512 px
    /// wide it costs at most ~18 ms a frame on one core, and wider cameras are shrunk to 512 px
    /// first.
    pub const NODE: DisOptions = DisOptions {
        preset: Preset::Medium,
        working_width: 512,
    };
}

/// Why DIS produced no flow.
#[derive(Debug, thiserror::Error)]
pub enum FlowError {
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("images of different sizes: {0:?} and {1:?}")]
    SizeMismatch((u32, u32), (u32, u32)),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// An 8-bit grey image, row-major and tightly packed.
#[derive(Debug, Clone, PartialEq)]
pub struct Grey {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Grey {
    /// Luma of an `rgb8`, `bgr8`, `rgba8`, `bgra8` or `mono8` image (ITU-R BT.601 weights, as
    /// OpenCV's `COLOR_RGB2GRAY`).
    pub fn from_image(image: &Image) -> Result<Grey, ImageError> {
        let layout = image.layout_as(&[
            Encoding::Rgb8,
            Encoding::Bgr8,
            Encoding::Rgba8,
            Encoding::Bgra8,
            Encoding::Mono8,
        ])?;
        if layout.encoding == Encoding::Mono8 {
            let data = image
                .data
                .chunks_exact(layout.step)
                .flat_map(|r| r[..image.width as usize].iter().copied())
                .collect();
            return Ok(Grey {
                width: image.width,
                height: image.height,
                data,
            });
        }
        Ok(Grey::from_rgb8(
            image.width,
            image.height,
            &image.to_rgb8()?,
        ))
    }

    /// Luma of tightly packed RGB bytes (`width * height * 3` of them; BT.601 weights).
    pub fn from_rgb8(width: u32, height: u32, rgb: &[u8]) -> Grey {
        let data = rgb
            .chunks_exact(3)
            .map(|p| {
                let y = 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
                y.round().clamp(0.0, 255.0) as u8
            })
            .collect();
        Grey {
            width,
            height,
            data,
        }
    }

    fn mat(&self) -> Result<Mat, opencv::Error> {
        let m = Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, &self.data)?;
        m.try_clone()
    }
}

/// A flow field: `data` holds (du, dv) per pixel, row-major, in pixels of this size.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowField {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl FlowField {
    /// As a `32FC2` image.
    pub fn to_image(&self, header: Header) -> Result<Image, ImageError> {
        Image::from_f32(header, self.width, self.height, Encoding::F32C2, &self.data)
    }
}

/// A grey image at an estimator's working size, with the size it came at (pixels).
pub struct Prepared {
    size: (u32, u32),
    mat: Mat,
}

impl Prepared {
    /// The image's own size (width, height), pixels.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }
}

impl std::fmt::Debug for Prepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared")
            .field("size", &self.size)
            .finish()
    }
}

/// A DIS estimator (it keeps OpenCV's buffers between frames).
pub struct DisFlow {
    dis: core::Ptr<video::DISOpticalFlow>,
    opts: DisOptions,
}

impl std::fmt::Debug for DisFlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DisFlow").field("opts", &self.opts).finish()
    }
}

impl DisFlow {
    /// An estimator with `opts`. OpenCV runs on the calling thread only: a second thread did
    /// not make DIS faster at these sizes, and the model needs the other cores.
    pub fn new(opts: DisOptions) -> Result<DisFlow, FlowError> {
        core::set_num_threads(1)?;
        let preset = match opts.preset {
            Preset::Ultrafast => video::DISOpticalFlow_PRESET_ULTRAFAST,
            Preset::Fast => video::DISOpticalFlow_PRESET_FAST,
            Preset::Medium => video::DISOpticalFlow_PRESET_MEDIUM,
        };
        Ok(DisFlow {
            dis: video::DISOpticalFlow::create(preset)?,
            opts,
        })
    }

    pub fn options(&self) -> DisOptions {
        self.opts
    }

    /// The working size for images of `width` x `height`.
    pub fn working_size(&self, width: u32, height: u32) -> (u32, u32) {
        let ww = self.opts.working_width;
        if ww == 0 || ww >= width {
            return (width, height);
        }
        let wh = ((height as f64 * ww as f64 / width as f64).round() as u32).max(1);
        (ww.max(1), wh)
    }

    /// `g` at the working size, ready for [`DisFlow::estimate_prepared`]: a stream prepares
    /// each image once and uses it as the next flow's first image too.
    pub fn prepare(&self, g: &Grey) -> Result<Prepared, FlowError> {
        let size = (g.width, g.height);
        let (ww, wh) = self.working_size(g.width, g.height);
        let m = g.mat()?;
        let mat = if (ww, wh) == size {
            m
        } else {
            let mut out = Mat::default();
            let to = Size::new(ww as i32, wh as i32);
            imgproc::resize(&m, &mut out, to, 0.0, 0.0, imgproc::INTER_AREA)?;
            out
        };
        Ok(Prepared { size, mat })
    }

    /// Flow from `prev` to `next` on `prev`'s grid, at their size.
    pub fn estimate(&mut self, prev: &Grey, next: &Grey) -> Result<FlowField, FlowError> {
        let (a, b) = (self.prepare(prev)?, self.prepare(next)?);
        self.estimate_prepared(&a, &b)
    }

    /// [`DisFlow::estimate`] of two prepared images (prepared by this estimator).
    pub fn estimate_prepared(
        &mut self,
        prev: &Prepared,
        next: &Prepared,
    ) -> Result<FlowField, FlowError> {
        let size = prev.size;
        if size != next.size {
            return Err(FlowError::SizeMismatch(size, next.size));
        }
        let (ww, wh) = self.working_size(size.0, size.1);
        let mut flow = Mat::default();
        self.dis.calc(&prev.mat, &next.mat, &mut flow)?;
        if (ww, wh) != size {
            let mut up = Mat::default();
            let to = Size::new(size.0 as i32, size.1 as i32);
            imgproc::resize(&flow, &mut up, to, 0.0, 0.0, imgproc::INTER_LINEAR)?;
            flow = up;
        }
        let (sx, sy) = (size.0 as f32 / ww as f32, size.1 as f32 / wh as f32);
        let flow = if flow.is_continuous() {
            flow
        } else {
            flow.try_clone()?
        };
        let data = flow
            .data_typed::<Vec2f>()?
            .iter()
            .flat_map(|v| [v[0] * sx, v[1] * sy])
            .collect();
        Ok(FlowField {
            width: size.0,
            height: size.1,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture shifted by (dx, dy) pixels.
    fn texture(w: u32, h: u32, dx: f32, dy: f32) -> Grey {
        let data = (0..h)
            .flat_map(|y| {
                (0..w).map(move |x| {
                    let (u, v) = (x as f32 - dx, y as f32 - dy);
                    let s = (u * 0.31).sin() * (v * 0.23).cos() + (u * 0.07 + v * 0.11).sin();
                    (127.5 + 60.0 * s) as u8
                })
            })
            .collect();
        Grey {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn dis_finds_a_global_shift_at_full_and_working_size() {
        let (a, b) = (texture(128, 64, 0.0, 0.0), texture(128, 64, 2.0, -1.0));
        for working_width in [0, 64] {
            let mut dis = DisFlow::new(DisOptions {
                preset: Preset::Medium,
                working_width,
            })
            .unwrap();
            let f = dis.estimate(&a, &b).unwrap();
            assert_eq!((f.width, f.height, f.data.len()), (128, 64, 128 * 64 * 2));
            // Inner pixels (borders see texture entering the view).
            let mut err = Vec::new();
            for y in 8..56 {
                for x in 8..120 {
                    let i = (y * 128 + x) * 2;
                    err.push(((f.data[i] - 2.0).powi(2) + (f.data[i + 1] + 1.0).powi(2)).sqrt());
                }
            }
            let mean = err.iter().sum::<f32>() / err.len() as f32;
            assert!(mean < 0.3, "working width {working_width}: EPE {mean}");
        }
    }

    #[test]
    fn grey_of_bgr_matches_grey_of_rgb() {
        let h = Header::default();
        let rgb =
            Image::from_bytes(h.clone(), 2, 1, Encoding::Rgb8, vec![255, 0, 0, 0, 0, 255]).unwrap();
        let bgr = Image::from_bytes(h, 2, 1, Encoding::Bgr8, vec![0, 0, 255, 255, 0, 0]).unwrap();
        let g = Grey::from_image(&rgb).unwrap();
        assert_eq!(g.data, vec![76, 29]);
        assert_eq!(g, Grey::from_image(&bgr).unwrap());
    }

    #[test]
    fn different_sizes_are_an_error() {
        let mut dis = DisFlow::new(DisOptions::default()).unwrap();
        let e = dis.estimate(&texture(32, 16, 0.0, 0.0), &texture(16, 16, 0.0, 0.0));
        assert!(matches!(e, Err(FlowError::SizeMismatch(..))));
    }
}
