//! Property tests: CDR encode then decode gives the value back, for every message type, and
//! malformed payloads are errors, never panics.

use defnet_msgs::arbitrary as arb;
use defnet_msgs::RosMessage;
use proptest::prelude::*;

fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(m: &M) -> Result<(), TestCaseError> {
    let bytes = m.to_cdr().map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(&bytes[..4], &[0u8, 1, 0, 0][..]);
    let back = M::from_cdr(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(&back, m);
    // Cutting more than the possible alignment padding off the end never decodes.
    if bytes.len() >= 8 + 4 {
        prop_assert!(M::from_cdr(&bytes[..bytes.len() - 4]).is_err());
    }
    Ok(())
}

macro_rules! round_trip_tests {
    ($($name:ident: $strategy:expr;)*) => {
        proptest! {
            #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
            $(#[test] fn $name(m in $strategy) { round_trip(&m)?; })*
        }
    };
}

round_trip_tests! {
    time: arb::time();
    header: arb::header();
    image: arb::image();
    region_of_interest: arb::region_of_interest();
    camera_info: arb::camera_info();
    vector3: arb::vector3();
    point: arb::point();
    quaternion: arb::quaternion();
    transform: arb::transform();
    transform_stamped: arb::transform_stamped();
    pose: arb::pose();
    pose_stamped: arb::pose_stamped();
    tf_message: arb::tf_message();
    key_value: arb::key_value();
    diagnostic_status: arb::diagnostic_status();
    diagnostic_array: arb::diagnostic_array();
    depth_forecast: arb::depth_forecast();
    point_field: arb::point_field();
    point_cloud2: arb::point_cloud2();
    clock: arb::clock();
}

proptest! {
    /// NaN and infinities survive bit for bit (REP 118 uses NaN for unknown depth).
    #[test]
    fn non_finite_floats_keep_their_bits(x in any::<f64>(), y in any::<f32>()) {
        use defnet_msgs::{defnet_msgs::DepthForecast, geometry_msgs::Vector3};
        let v = Vector3 { x, y: f64::NAN, z: f64::NEG_INFINITY };
        let back = Vector3::from_cdr(&v.to_cdr().unwrap()).unwrap();
        prop_assert_eq!(back.x.to_bits(), x.to_bits());
        prop_assert!(back.y.is_nan() && back.z == f64::NEG_INFINITY);
        let f = DepthForecast { min_depth: y, ..Default::default() };
        let back = DepthForecast::from_cdr(&f.to_cdr().unwrap()).unwrap();
        prop_assert_eq!(back.min_depth.to_bits(), y.to_bits());
    }

    /// Arbitrary bytes after a valid header never make the decoder panic.
    #[test]
    fn garbage_never_panics(body in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut bytes = vec![0u8, 1, 0, 0];
        bytes.extend_from_slice(&body);
        let _ = defnet_msgs::sensor_msgs::CameraInfo::from_cdr(&bytes);
        let _ = defnet_msgs::sensor_msgs::Image::from_cdr(&bytes);
        let _ = defnet_msgs::tf2_msgs::TFMessage::from_cdr(&bytes);
        let _ = defnet_msgs::diagnostic_msgs::DiagnosticArray::from_cdr(&bytes);
        let _ = defnet_msgs::defnet_msgs::DepthForecast::from_cdr(&bytes);
    }
}
