//! `sensor_msgs`: images, camera calibration and point clouds.

use crate::schema::ros_message;
use crate::std_msgs::{Header, HEADER};
use serde::{Deserialize, Serialize};

/// An uncompressed image. See [`crate::image`] for checked constructors and accessors.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    /// Rows, pixels.
    pub height: u32,
    /// Columns, pixels.
    pub width: u32,
    /// Pixel encoding as in `sensor_msgs/image_encodings.hpp`: `rgb8`, `32FC1`, ...
    pub encoding: String,
    /// 1 if multi-byte channels are big-endian.
    pub is_bigendian: u8,
    /// Row length in bytes (at least width * bytes per pixel).
    pub step: u32,
    /// `step * height` bytes, row-major.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_message!(
    Image,
    IMAGE,
    "sensor_msgs",
    "Image",
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    [HEADER]
);

/// A region of interest of an image, pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}
ros_message!(
    RegionOfInterest,
    REGION_OF_INTEREST,
    "sensor_msgs",
    "RegionOfInterest",
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    []
);

/// Camera calibration. `k` is the row-major 3x3 intrinsic matrix (pixels), `p` the 3x4
/// projection matrix of the rectified image, `r` the rectification rotation, `d` the
/// distortion coefficients of `distortion_model` (`plumb_bob`, ...).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}
ros_message!(
    CameraInfo,
    CAMERA_INFO,
    "sensor_msgs",
    "CameraInfo",
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n\
     float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n\
     sensor_msgs/RegionOfInterest roi\n",
    [HEADER, REGION_OF_INTEREST]
);

impl CameraInfo {
    /// Calibration of an undistorted pinhole camera with focal lengths `fx`, `fy` and
    /// principal point `cx`, `cy` (pixels).
    pub fn pinhole(
        header: Header,
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
    ) -> Self {
        CameraInfo {
            header,
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }

    /// `(fx, fy, cx, cy)` from `k`, pixels, unchecked (see [`CameraInfo::calibration`]).
    pub fn intrinsics(&self) -> (f64, f64, f64, f64) {
        (self.k[0], self.k[4], self.k[2], self.k[5])
    }

    /// `[fx, fy, cx, cy]` (pixels) when this is a usable pinhole calibration: a nonzero
    /// size, every entry of `k` finite and positive focal lengths.
    pub fn calibration(&self) -> Result<[f64; 4], CalibrationError> {
        if self.width == 0 || self.height == 0 {
            return Err(CalibrationError::EmptySize(self.width, self.height));
        }
        if let Some((index, &value)) = self.k.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CalibrationError::NonFinite { index, value });
        }
        let (fx, fy, cx, cy) = self.intrinsics();
        check_intrinsics([fx, fy, cx, cy])?;
        Ok([fx, fy, cx, cy])
    }
}

/// Why a calibration cannot be used to place pixels in space.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("camera_info size {0}x{1} is empty")]
    EmptySize(u32, u32),
    #[error("camera_info K[{index}] = {value} is not finite")]
    NonFinite { index: usize, value: f64 },
    #[error("intrinsics [fx, fy, cx, cy] = {0:?}: need finite values and fx, fy > 0")]
    Intrinsics([f64; 4]),
}

/// Checks pinhole intrinsics `[fx, fy, cx, cy]` (pixels): all finite, fx and fy > 0.
pub fn check_intrinsics(k: [f64; 4]) -> Result<(), CalibrationError> {
    if k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0 {
        Ok(())
    } else {
        Err(CalibrationError::Intrinsics(k))
    }
}

/// One field of a [`PointCloud2`]'s points: its name, byte offset in a point, type (the
/// `FLOAT32` style constants) and element count.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}
ros_message!(
    PointField,
    POINT_FIELD,
    "sensor_msgs",
    "PointField",
    "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\n\
     uint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n\nstring name\nuint32 offset\n\
     uint8  datatype\nuint32 count\n",
    []
);

impl PointField {
    /// `datatype` of a 32-bit float.
    pub const FLOAT32: u8 = 7;
}

/// A point cloud: `height` rows of `width` points (height 1: unordered), each `point_step`
/// bytes laid out by `fields`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    /// True when no point holds a NaN or Inf.
    pub is_dense: bool,
}
ros_message!(
    PointCloud2,
    POINT_CLOUD2,
    "sensor_msgs",
    "PointCloud2",
    "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool    is_bigendian\n\
     uint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n",
    [HEADER, POINT_FIELD]
);
