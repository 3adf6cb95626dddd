//! Checked construction and reading of `sensor_msgs/Image`: every size, step and encoding
//! problem is an [`ImageError`], never a panic.

use crate::sensor_msgs::Image;
use crate::std_msgs::Header;

/// The pixel encodings defnet reads or writes (names from `sensor_msgs/image_encodings.hpp`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
    Mono16,
    /// `32FC1`: one f32 channel (depth in metres, per REP 118).
    F32C1,
    /// `32FC2`: two f32 channels (optical flow du, dv in pixels).
    F32C2,
    /// `8UC1`: one u8 channel (masks).
    U8C1,
}

impl Encoding {
    pub const ALL: [Encoding; 9] = [
        Encoding::Rgb8,
        Encoding::Bgr8,
        Encoding::Rgba8,
        Encoding::Bgra8,
        Encoding::Mono8,
        Encoding::Mono16,
        Encoding::F32C1,
        Encoding::F32C2,
        Encoding::U8C1,
    ];

    /// The ROS encoding string.
    pub fn as_str(self) -> &'static str {
        match self {
            Encoding::Rgb8 => "rgb8",
            Encoding::Bgr8 => "bgr8",
            Encoding::Rgba8 => "rgba8",
            Encoding::Bgra8 => "bgra8",
            Encoding::Mono8 => "mono8",
            Encoding::Mono16 => "mono16",
            Encoding::F32C1 => "32FC1",
            Encoding::F32C2 => "32FC2",
            Encoding::U8C1 => "8UC1",
        }
    }

    /// Parses a ROS encoding string (case-sensitive, as ROS compares them).
    pub fn parse(s: &str) -> Result<Self, ImageError> {
        Encoding::ALL
            .into_iter()
            .find(|e| e.as_str() == s)
            .ok_or_else(|| ImageError::UnknownEncoding(s.to_string()))
    }

    pub fn channels(self) -> usize {
        match self {
            Encoding::Rgb8 | Encoding::Bgr8 => 3,
            Encoding::Rgba8 | Encoding::Bgra8 => 4,
            Encoding::Mono8 | Encoding::Mono16 | Encoding::F32C1 | Encoding::U8C1 => 1,
            Encoding::F32C2 => 2,
        }
    }

    pub fn bytes_per_channel(self) -> usize {
        match self {
            Encoding::Mono16 => 2,
            Encoding::F32C1 | Encoding::F32C2 => 4,
            _ => 1,
        }
    }

    pub fn bytes_per_pixel(self) -> usize {
        self.channels() * self.bytes_per_channel()
    }
}

impl std::fmt::Display for Encoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why an image cannot be built or read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("unknown image encoding {0:?}")]
    UnknownEncoding(String),
    #[error("image encoding is {got}, expected {expected}")]
    WrongEncoding { expected: String, got: String },
    #[error("image has zero size ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error("image size {width}x{height} overflows")]
    TooLarge { width: u32, height: u32 },
    #[error("image step {step} is less than width {width} x {bytes_per_pixel} bytes per pixel")]
    StepTooSmall {
        step: u32,
        width: u32,
        bytes_per_pixel: usize,
    },
    #[error("image data has {got} bytes, step x height = {expected}")]
    DataSize { expected: usize, got: usize },
    #[error("pixel buffer has {got} values, {width}x{height}x{channels} = {expected} expected")]
    BufferSize {
        expected: usize,
        got: usize,
        width: u32,
        height: u32,
        channels: usize,
    },
}

/// The validated shape of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLayout {
    pub encoding: Encoding,
    pub width: u32,
    pub height: u32,
    /// Row length in bytes.
    pub step: usize,
    pub big_endian: bool,
}

impl ImageLayout {
    /// Bytes of pixel data in one row (without padding).
    pub fn row_bytes(&self) -> usize {
        self.width as usize * self.encoding.bytes_per_pixel()
    }

    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

fn dense_len(width: u32, height: u32, encoding: Encoding) -> Result<usize, ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Empty { width, height });
    }
    (width as usize)
        .checked_mul(height as usize)
        .and_then(|n| n.checked_mul(encoding.bytes_per_pixel()))
        .filter(|&n| u32::try_from(n / height as usize).is_ok())
        .ok_or(ImageError::TooLarge { width, height })
}

impl Image {
    /// An image from tightly packed bytes in `encoding` (little-endian for multi-byte channels).
    pub fn from_bytes(
        header: Header,
        width: u32,
        height: u32,
        encoding: Encoding,
        data: Vec<u8>,
    ) -> Result<Image, ImageError> {
        let expected = dense_len(width, height, encoding)?;
        if data.len() != expected {
            return Err(ImageError::DataSize {
                expected,
                got: data.len(),
            });
        }
        Ok(Image {
            header,
            height,
            width,
            encoding: encoding.as_str().to_string(),
            is_bigendian: 0,
            step: (width as usize * encoding.bytes_per_pixel()) as u32,
            data,
        })
    }

    /// A `32FC1` or `32FC2` image from row-major, channel-interleaved floats.
    pub fn from_f32(
        header: Header,
        width: u32,
        height: u32,
        encoding: Encoding,
        values: &[f32],
    ) -> Result<Image, ImageError> {
        if !matches!(encoding, Encoding::F32C1 | Encoding::F32C2) {
            return Err(ImageError::WrongEncoding {
                expected: "32FC1 or 32FC2".into(),
                got: encoding.as_str().into(),
            });
        }
        let channels = encoding.channels();
        let expected = dense_len(width, height, encoding)? / 4;
        if values.len() != expected {
            return Err(ImageError::BufferSize {
                expected,
                got: values.len(),
                width,
                height,
                channels,
            });
        }
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        Image::from_bytes(header, width, height, encoding, data)
    }

    /// Checks encoding, step and data size against each other.
    pub fn layout(&self) -> Result<ImageLayout, ImageError> {
        let encoding = Encoding::parse(&self.encoding)?;
        dense_len(self.width, self.height, encoding)?;
        let bytes_per_pixel = encoding.bytes_per_pixel();
        let row = self.width as usize * bytes_per_pixel;
        if (self.step as usize) < row {
            return Err(ImageError::StepTooSmall {
                step: self.step,
                width: self.width,
                bytes_per_pixel,
            });
        }
        let expected = (self.step as usize)
            .checked_mul(self.height as usize)
            .ok_or(ImageError::TooLarge {
                width: self.width,
                height: self.height,
            })?;
        if self.data.len() != expected {
            return Err(ImageError::DataSize {
                expected,
                got: self.data.len(),
            });
        }
        Ok(ImageLayout {
            encoding,
            width: self.width,
            height: self.height,
            step: self.step as usize,
            big_endian: self.is_bigendian != 0,
        })
    }

    /// Layout, requiring one of `allowed` encodings.
    pub fn layout_as(&self, allowed: &[Encoding]) -> Result<ImageLayout, ImageError> {
        let layout = self.layout()?;
        if !allowed.contains(&layout.encoding) {
            let expected: Vec<&str> = allowed.iter().map(|e| e.as_str()).collect();
            return Err(ImageError::WrongEncoding {
                expected: expected.join(" or "),
                got: self.encoding.clone(),
            });
        }
        Ok(layout)
    }

    fn rows(&self, layout: &ImageLayout) -> impl Iterator<Item = &[u8]> {
        let row = layout.row_bytes();
        self.data.chunks_exact(layout.step).map(move |r| &r[..row])
    }

    /// Pixels of a `32FC1`/`32FC2` image as row-major, channel-interleaved floats (row padding
    /// removed, byte order resolved). Checks the encoding is `expected`.
    pub fn to_f32(&self, expected: Encoding) -> Result<Vec<f32>, ImageError> {
        let layout = self.layout_as(&[expected])?;
        if expected.bytes_per_channel() != 4 {
            return Err(ImageError::WrongEncoding {
                expected: "32FC1 or 32FC2".into(),
                got: self.encoding.clone(),
            });
        }
        let mut out = Vec::with_capacity(layout.pixels() * expected.channels());
        for row in self.rows(&layout) {
            out.extend(row.chunks_exact(4).map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                if layout.big_endian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            }));
        }
        Ok(out)
    }

    /// Pixels as tightly packed RGB bytes, converted from `rgb8`, `bgr8`, `rgba8`, `bgra8` or `mono8`.
    pub fn to_rgb8(&self) -> Result<Vec<u8>, ImageError> {
        use Encoding::*;
        let layout = self.layout_as(&[Rgb8, Bgr8, Rgba8, Bgra8, Mono8])?;
        let mut out = Vec::with_capacity(layout.pixels() * 3);
        for row in self.rows(&layout) {
            match layout.encoding {
                Rgb8 => out.extend_from_slice(row),
                Bgr8 => row
                    .chunks_exact(3)
                    .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
                Rgba8 => row
                    .chunks_exact(4)
                    .for_each(|p| out.extend_from_slice(&p[..3])),
                Bgra8 => row
                    .chunks_exact(4)
                    .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
                _ => row.iter().for_each(|&g| out.extend_from_slice(&[g, g, g])),
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(width: u32, height: u32, encoding: &str, step: u32, len: usize) -> Image {
        Image {
            width,
            height,
            encoding: encoding.into(),
            step,
            data: vec![0; len],
            ..Default::default()
        }
    }

    #[test]
    fn layout_errors() {
        assert_eq!(img(4, 2, "rgb8", 12, 24).layout().unwrap().row_bytes(), 12);
        assert!(matches!(
            img(4, 2, "yuv422", 8, 16).layout(),
            Err(ImageError::UnknownEncoding(_))
        ));
        assert!(matches!(
            img(4, 2, "rgb8", 11, 22).layout(),
            Err(ImageError::StepTooSmall { .. })
        ));
        assert!(matches!(
            img(4, 2, "rgb8", 12, 23).layout(),
            Err(ImageError::DataSize {
                expected: 24,
                got: 23
            })
        ));
        assert!(matches!(
            img(0, 2, "rgb8", 0, 0).layout(),
            Err(ImageError::Empty { .. })
        ));
        assert!(matches!(
            img(4, 2, "rgb8", 12, 24).layout_as(&[Encoding::F32C2]),
            Err(ImageError::WrongEncoding { .. })
        ));
        assert!(matches!(
            img(u32::MAX, u32::MAX, "32FC2", 0, 0).layout(),
            Err(ImageError::TooLarge { .. })
        ));
    }

    #[test]
    fn f32_round_trip_with_padding_and_big_endian() {
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
        let im = Image::from_f32(Header::default(), 3, 2, Encoding::F32C2, &values).unwrap();
        assert_eq!(im.step, 24);
        assert_eq!(im.to_f32(Encoding::F32C2).unwrap(), values);
        assert!(im.to_f32(Encoding::F32C1).is_err());

        // The same values, big-endian, rows padded to 32 bytes.
        let mut be = im.clone();
        be.is_bigendian = 1;
        be.step = 32;
        be.data = values
            .chunks(6)
            .flat_map(|row| {
                let mut r: Vec<u8> = row.iter().flat_map(|v| v.to_be_bytes()).collect();
                r.resize(32, 0xAA);
                r
            })
            .collect();
        assert_eq!(be.to_f32(Encoding::F32C2).unwrap(), values);
    }

    #[test]
    fn rgb_conversions() {
        let bgr = Image::from_bytes(
            Header::default(),
            2,
            1,
            Encoding::Bgr8,
            vec![1, 2, 3, 4, 5, 6],
        )
        .unwrap();
        assert_eq!(bgr.to_rgb8().unwrap(), [3, 2, 1, 6, 5, 4]);
        let mono = Image::from_bytes(Header::default(), 2, 1, Encoding::Mono8, vec![7, 9]).unwrap();
        assert_eq!(mono.to_rgb8().unwrap(), [7, 7, 7, 9, 9, 9]);
        assert!(Image::from_bytes(Header::default(), 2, 1, Encoding::Rgb8, vec![0; 5]).is_err());
        assert!(Image::from_f32(Header::default(), 2, 1, Encoding::F32C1, &[0.0; 3]).is_err());
        let f = Image::from_f32(Header::default(), 1, 1, Encoding::F32C1, &[1.0]).unwrap();
        assert!(f.to_rgb8().is_err());
    }
}
