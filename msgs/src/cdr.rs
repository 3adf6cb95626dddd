//! CDR (XCDR1, as ROS 2 uses it) with the 4-byte RTPS encapsulation header.
//!
//! ROS 2 serialised messages (on DDS and in rosbag2) start with an encapsulation header:
//! `00 01 00 00` for little-endian plain CDR, `00 00 00 00` for big-endian. Alignment of the
//! body is relative to the end of that header.

use cdr_encoding::{from_bytes, to_vec};
use serde::{de::DeserializeOwned, Serialize};

/// Encapsulation header for little-endian plain CDR, the one every ROS 2 rmw writes.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// Encapsulation header for big-endian plain CDR (accepted on decode).
pub const CDR_BE_HEADER: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// Padding a writer may append after the body to reach a multiple of 4 bytes.
const MAX_TRAILING_PADDING: usize = 3;

/// Why a CDR payload could not be encoded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("CDR payload of {0} bytes is shorter than its 4-byte encapsulation header")]
    TooShort(usize),
    #[error("unsupported CDR encapsulation {0:02x} {1:02x} (expected 00 01 little-endian or 00 00 big-endian plain CDR)")]
    Encapsulation(u8, u8),
    #[error("malformed CDR body: {0}")]
    Malformed(String),
    #[error("CDR body has {0} unexpected trailing bytes (wrong message type?)")]
    Trailing(usize),
    #[error("CDR encoding failed: {0}")]
    Encode(String),
}

/// Serialise `value` as little-endian CDR, header included.
pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, CdrError> {
    let body =
        to_vec::<T, byteorder::LittleEndian>(value).map_err(|e| CdrError::Encode(e.to_string()))?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&CDR_LE_HEADER);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Deserialise a CDR payload (header included) of either byte order.
///
/// Rejects unknown encapsulations and more trailing bytes than alignment padding can explain,
/// which catches most payloads of the wrong type.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::TooShort(bytes.len()));
    }
    let body = &bytes[4..];
    let (value, used) = match (bytes[0], bytes[1]) {
        (0x00, 0x01) => from_bytes::<T, byteorder::LittleEndian>(body),
        (0x00, 0x00) => from_bytes::<T, byteorder::BigEndian>(body),
        (a, b) => return Err(CdrError::Encapsulation(a, b)),
    }
    .map_err(|e| CdrError::Malformed(e.to_string()))?;
    let trailing = body.len().saturating_sub(used);
    if trailing > MAX_TRAILING_PADDING {
        return Err(CdrError::Trailing(trailing));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::builtin_interfaces::Time;
    use crate::std_msgs::Header;

    #[test]
    fn header_bytes_by_hand() {
        let h = Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "ab".into(),
        };
        let bytes = encode(&h).unwrap();
        #[rustfmt::skip]
        let expected = [
            0, 1, 0, 0,            // encapsulation
            1, 0, 0, 0,            // sec
            2, 0, 0, 0,            // nanosec
            3, 0, 0, 0, b'a', b'b', 0, // string: length incl. NUL, bytes, NUL
        ];
        assert_eq!(bytes, expected);
        assert_eq!(decode::<Header>(&bytes).unwrap(), h);
    }

    #[test]
    fn big_endian_is_decoded() {
        let be = [0, 0, 0, 0, 0, 0, 0, 7, 0, 0, 0, 9];
        assert_eq!(decode::<Time>(&be).unwrap(), Time { sec: 7, nanosec: 9 });
    }

    #[test]
    fn errors_are_reported_not_panics() {
        assert!(matches!(
            decode::<Time>(&[0, 1]),
            Err(CdrError::TooShort(2))
        ));
        assert!(matches!(
            decode::<Time>(&[0, 7, 0, 0, 1, 2, 3, 4]),
            Err(CdrError::Encapsulation(0, 7))
        ));
        assert!(matches!(
            decode::<Time>(&[0, 1, 0, 0, 1, 0]),
            Err(CdrError::Malformed(_))
        ));
        let mut long = encode(&Time { sec: 1, nanosec: 1 }).unwrap();
        long.extend_from_slice(&[0; 8]);
        assert!(matches!(decode::<Time>(&long), Err(CdrError::Trailing(8))));
        // A string length far beyond the payload must fail cleanly.
        let bad = [
            0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 0xff, 0xff, 0xff, 0x7f, b'x',
        ];
        assert!(matches!(
            decode::<Header>(&bad),
            Err(CdrError::Malformed(_))
        ));
    }
}
