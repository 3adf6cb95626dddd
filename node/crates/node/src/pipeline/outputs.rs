//! A forecast as it leaves the model, and the ROS messages built from it (REP 118 depth,
//! stamped at the target time).

use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::defnet_msgs::{DepthForecast, ScaleMode};
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use defnet_msgs::std_msgs::Header;
use std::sync::Arc;
use tch::Tensor;

/// One forecast depth map with its stamps and metadata.
#[derive(Debug)]
pub struct ForecastOutput {
    /// Horizon, frames.
    pub k: usize,
    /// Stamp of the newest observed frame t, nanoseconds.
    pub source_stamp_ns: i64,
    /// Frame period used for the target stamp, nanoseconds.
    pub dt_ns: i64,
    /// Depth, metres along the optical axis (or relative, see `scale_mode`): `height` x
    /// `width`, f32, contiguous on the CPU.
    pub depth: Tensor,
    pub width: u32,
    pub height: u32,
    /// Pinhole intrinsics [fx, fy, cx, cy] at this resolution, pixels.
    pub intrinsics: [f64; 4],
    pub scale_mode: ScaleMode,
    /// The camera's optical frame.
    pub frame_id: String,
    /// Counts forecasts of this horizon since start.
    pub sequence: u64,
    /// Identifies the weights.
    pub model_id: Arc<str>,
    pub min_depth: f32,
    pub max_depth: f32,
    /// When the input that completed frame t arrived.
    pub received: std::time::Instant,
}

/// `source + k * dt`, nanoseconds, saturating at the ends of `i64`.
pub fn target_stamp_ns(source_ns: i64, k: usize, dt_ns: i64) -> i64 {
    let k = i64::try_from(k).unwrap_or(i64::MAX);
    source_ns.saturating_add(k.saturating_mul(dt_ns))
}

impl ForecastOutput {
    /// Target stamp t + k * dt, nanoseconds (saturating: never wraps, never panics).
    pub fn target_stamp_ns(&self) -> i64 {
        target_stamp_ns(self.source_stamp_ns, self.k, self.dt_ns)
    }

    /// Copies the depth values (row-major) into `out`, which must hold `width * height`.
    pub fn copy_depth(&self, out: &mut [f32]) {
        let n = out.len();
        self.depth.copy_data(out, n);
    }

    /// The depth values, row-major.
    pub fn depth_values(&self) -> Vec<f32> {
        let mut v = vec![0f32; self.width as usize * self.height as usize];
        self.copy_depth(&mut v);
        v
    }

    /// `sensor_msgs/Image` 32FC1 stamped at the target time.
    pub fn image_msg(&self) -> Image {
        self.image_msg_of(&self.depth_values())
    }

    /// [`ForecastOutput::image_msg`] of depth values already copied out of the tensor
    /// ([`ForecastOutput::depth_values`]), for callers that need them for more than one message.
    pub fn image_msg_of(&self, v: &[f32]) -> Image {
        let header = Header {
            stamp: Time::from_nanos(self.target_stamp_ns()),
            frame_id: self.frame_id.clone(),
        };
        let mut data = Vec::with_capacity(v.len() * 4);
        for x in v {
            data.extend_from_slice(&x.to_le_bytes());
        }
        Image {
            header,
            height: self.height,
            width: self.width,
            encoding: Encoding::F32C1.as_str().into(),
            is_bigendian: 0,
            step: self.width * 4,
            data,
        }
    }

    /// `sensor_msgs/CameraInfo` of the depth image: the same stamp (the target time) and frame
    /// id, the pinhole intrinsics at the output resolution (ROS pixel-centre convention), no
    /// distortion, so depth_image_proc or RViz2's DepthCloud can back-project it.
    pub fn camera_info_msg(&self) -> CameraInfo {
        let header = Header {
            stamp: Time::from_nanos(self.target_stamp_ns()),
            frame_id: self.frame_id.clone(),
        };
        let [fx, fy, cx, cy] = self.intrinsics;
        CameraInfo::pinhole(header, self.width, self.height, fx, fy, cx, cy)
    }

    /// `sensor_msgs/PointCloud2` of the depth values `depth` ([`ForecastOutput::depth_values`]):
    /// the image's stamp and frame id, float32 x, y, z in the optical frame (REP 103), one
    /// point per valid pixel of `opts`' grid.
    pub fn points_msg(
        &self,
        depth: &[f32],
        opts: &defnet_msgs::points::PointsOptions,
    ) -> Result<defnet_msgs::sensor_msgs::PointCloud2, defnet_msgs::points::PointsError> {
        let header = Header {
            stamp: Time::from_nanos(self.target_stamp_ns()),
            frame_id: self.frame_id.clone(),
        };
        defnet_msgs::points::depth_to_points(
            header,
            depth,
            self.width as usize,
            self.height as usize,
            self.intrinsics,
            opts,
        )
    }

    /// `defnet_msgs/DepthForecast` wrapping [`ForecastOutput::image_msg`].
    pub fn forecast_msg(&self) -> DepthForecast {
        self.forecast_msg_with(self.image_msg())
    }

    /// `defnet_msgs/DepthForecast` around an already built [`ForecastOutput::image_msg`]
    /// (publishers need both messages; this saves a second copy out of the tensor).
    pub fn forecast_msg_with(&self, depth: Image) -> DepthForecast {
        DepthForecast {
            header: depth.header.clone(),
            source_stamp: Time::from_nanos(self.source_stamp_ns),
            horizon_frames: self.k as u32,
            horizon_sec: self.k as f64 * self.dt_ns as f64 * 1e-9,
            depth,
            min_depth: self.min_depth,
            max_depth: self.max_depth,
            scale_mode: self.scale_mode as u8,
            model_id: self.model_id.to_string(),
        }
    }
}
