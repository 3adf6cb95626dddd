//! The built-in flow of one image stream (sans-io): each image is paired with its predecessor,
//! and the stream restarts where no meaningful predecessor exists.

use super::dis::{DisFlow, FlowError, Grey, Prepared};
use defnet_msgs::sensor_msgs::Image;

/// Why an image got no flow: the next one will.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// The stream's first image.
    First,
    /// The image size changed.
    Resolution { from: (u32, u32), to: (u32, u32) },
    /// More than the allowed gap since the previous image, nanoseconds.
    Gap(i64),
    /// Not newer than the previous image (a duplicate or a late image), nanoseconds back:
    /// the image is dropped and the previous one stays the predecessor.
    NotNewer(i64),
    /// Further back in time than the allowed gap (a bag loop), nanoseconds.
    JumpBack(i64),
}

impl std::fmt::Display for Restart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Restart::First => write!(f, "first image of the stream"),
            Restart::Resolution { from, to } => {
                write!(
                    f,
                    "image size changed from {}x{} to {}x{}",
                    from.0, from.1, to.0, to.1
                )
            }
            Restart::Gap(ns) => write!(f, "{:.3} s since the previous image", *ns as f64 * 1e-9),
            Restart::NotNewer(ns) => write!(
                f,
                "stamp not newer than the previous image ({:.3} s back): image dropped",
                *ns as f64 * 1e-9
            ),
            Restart::JumpBack(ns) => write!(f, "time jumped back {:.3} s", *ns as f64 * 1e-9),
        }
    }
}

/// What one image gave.
#[derive(Debug)]
pub enum StageOutcome {
    /// The flow from the previous image to this one (`32FC2`, this image's header).
    Flow(Image),
    /// No flow for this image; it starts the stream anew.
    Restart(Restart),
}

/// Built-in flow of one stream: DIS and the previous image.
#[derive(Debug)]
pub struct FlowStage {
    dis: DisFlow,
    /// The previous image's stamp (nanoseconds), prepared once for DIS.
    prev: Option<(i64, Prepared)>,
}

impl FlowStage {
    pub fn new(dis: DisFlow) -> Self {
        FlowStage { dis, prev: None }
    }

    /// Takes the next image (`rgb8`, `bgr8`, `rgba8`, `bgra8` or `mono8`). `max_gap_ns`: a longer
    /// time since the previous image, forwards or back, restarts the stream. On an error the
    /// stream restarts too.
    pub fn push(&mut self, image: &Image, max_gap_ns: i64) -> Result<StageOutcome, FlowError> {
        let stamp = image.header.stamp.as_nanos();
        let grey = match Grey::from_image(image) {
            Ok(g) => g,
            Err(e) => {
                self.prev = None;
                return Err(e.into());
            }
        };
        let size = (grey.width, grey.height);
        let restart = match &self.prev {
            None => Some(Restart::First),
            Some((_, p)) if p.size() != size => Some(Restart::Resolution {
                from: p.size(),
                to: size,
            }),
            Some((s, _)) if stamp <= *s && s.saturating_sub(stamp) > max_gap_ns => {
                Some(Restart::JumpBack(s.saturating_sub(stamp)))
            }
            Some((s, _)) if stamp <= *s => {
                // A late or repeated image: the previous one stays the predecessor.
                return Ok(StageOutcome::Restart(Restart::NotNewer(
                    s.saturating_sub(stamp),
                )));
            }
            Some((s, _)) if stamp.saturating_sub(*s) > max_gap_ns => {
                Some(Restart::Gap(stamp.saturating_sub(*s)))
            }
            Some(_) => None,
        };
        let next = match self.dis.prepare(&grey) {
            Ok(p) => p,
            Err(e) => {
                self.prev = None;
                return Err(e);
            }
        };
        let prev = self.prev.replace((stamp, next));
        if let Some(r) = restart {
            return Ok(StageOutcome::Restart(r));
        }
        let (Some((_, prev)), Some((_, next))) = (prev, &self.prev) else {
            return Ok(StageOutcome::Restart(Restart::First));
        };
        match self.dis.estimate_prepared(&prev, next) {
            Ok(f) => Ok(StageOutcome::Flow(f.to_image(image.header.clone())?)),
            Err(e) => {
                self.prev = None;
                Err(e)
            }
        }
    }

    /// Forgets the previous image: the next one restarts the stream.
    pub fn clear(&mut self) {
        self.prev = None;
    }
}

#[cfg(test)]
mod tests {
    use super::super::dis::DisOptions;
    use super::*;
    use defnet_msgs::builtin_interfaces::Time;
    use defnet_msgs::image::Encoding;
    use defnet_msgs::std_msgs::Header;

    fn image(stamp_s: i32, w: u32, h: u32) -> Image {
        let header = Header {
            stamp: Time {
                sec: stamp_s,
                nanosec: 0,
            },
            frame_id: "cam".into(),
        };
        let data = (0..w * h).map(|i| (i * 37 % 251) as u8).collect();
        Image::from_bytes(header, w, h, Encoding::Mono8, data).unwrap()
    }

    #[test]
    fn first_image_size_change_gap_and_jump_back_restart() {
        let mut s = FlowStage::new(DisFlow::new(DisOptions::default()).unwrap());
        let gap = 1_500_000_000;
        let mut outcome = |m: Image| match s.push(&m, gap).unwrap() {
            StageOutcome::Flow(f) => {
                assert_eq!(
                    (f.width, f.height, f.encoding.as_str()),
                    (m.width, m.height, "32FC2")
                );
                assert_eq!(f.header, m.header);
                None
            }
            StageOutcome::Restart(r) => Some(r),
        };
        assert_eq!(outcome(image(1, 32, 16)), Some(Restart::First));
        assert_eq!(outcome(image(2, 32, 16)), None);
        assert!(matches!(
            outcome(image(3, 16, 16)),
            Some(Restart::Resolution { .. })
        ));
        assert_eq!(outcome(image(4, 16, 16)), None);
        assert_eq!(outcome(image(6, 16, 16)), Some(Restart::Gap(2_000_000_000)));
        // A late image is dropped; the next flow still starts at the newest image (6 s).
        assert_eq!(
            outcome(image(5, 16, 16)),
            Some(Restart::NotNewer(1_000_000_000))
        );
        assert_eq!(outcome(image(7, 16, 16)), None);
        assert_eq!(
            outcome(image(3, 16, 16)),
            Some(Restart::JumpBack(4_000_000_000))
        );
        assert_eq!(outcome(image(4, 16, 16)), None);
    }

    #[test]
    fn a_bad_image_is_an_error_and_restarts() {
        let mut s = FlowStage::new(DisFlow::new(DisOptions::default()).unwrap());
        s.push(&image(1, 8, 8), i64::MAX).unwrap();
        let mut bad = image(2, 8, 8);
        bad.encoding = "32FC1".into();
        assert!(s.push(&bad, i64::MAX).is_err());
        assert!(matches!(
            s.push(&image(3, 8, 8), i64::MAX).unwrap(),
            StageOutcome::Restart(Restart::First)
        ));
    }
}
