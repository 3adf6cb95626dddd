//! Proptest strategies for every message type (feature `proptest`).
//!
//! Floats are finite (the interop tests pass values through JSON) and strings have no control
//! characters (CDR strings are NUL-terminated); everything else spans its full range.

use crate::builtin_interfaces::Time;
use crate::defnet_msgs::DepthForecast;
use crate::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use crate::geometry_msgs::{
    Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Vector3,
};
use crate::sensor_msgs::{CameraInfo, Image, PointCloud2, PointField, RegionOfInterest};
use crate::std_msgs::Header;
use crate::tf2_msgs::TFMessage;
use proptest::collection::vec;
use proptest::prelude::*;

pub fn finite_f64() -> impl Strategy<Value = f64> {
    use proptest::num::f64::*;
    NORMAL | SUBNORMAL | ZERO | POSITIVE | NEGATIVE
}

pub fn finite_f32() -> impl Strategy<Value = f32> {
    use proptest::num::f32::*;
    NORMAL | SUBNORMAL | ZERO | POSITIVE | NEGATIVE
}

pub fn text() -> impl Strategy<Value = String> {
    "\\PC{0,12}"
}

pub fn time() -> impl Strategy<Value = Time> {
    (any::<i32>(), any::<u32>()).prop_map(|(sec, nanosec)| Time { sec, nanosec })
}

pub fn header() -> impl Strategy<Value = Header> {
    (time(), text()).prop_map(|(stamp, frame_id)| Header { stamp, frame_id })
}

pub fn image() -> impl Strategy<Value = Image> {
    (
        header(),
        any::<u32>(),
        any::<u32>(),
        text(),
        any::<u8>(),
        any::<u32>(),
        vec(any::<u8>(), 0..64),
    )
        .prop_map(
            |(header, height, width, encoding, is_bigendian, step, data)| Image {
                header,
                height,
                width,
                encoding,
                is_bigendian,
                step,
                data,
            },
        )
}

pub fn region_of_interest() -> impl Strategy<Value = RegionOfInterest> {
    (
        any::<u32>(),
        any::<u32>(),
        any::<u32>(),
        any::<u32>(),
        any::<bool>(),
    )
        .prop_map(
            |(x_offset, y_offset, height, width, do_rectify)| RegionOfInterest {
                x_offset,
                y_offset,
                height,
                width,
                do_rectify,
            },
        )
}

pub fn camera_info() -> impl Strategy<Value = CameraInfo> {
    let arrays = (
        vec(finite_f64(), 0..6),
        vec(finite_f64(), 9),
        vec(finite_f64(), 9),
        vec(finite_f64(), 12),
    );
    (
        header(),
        any::<u32>(),
        any::<u32>(),
        text(),
        arrays,
        any::<u32>(),
        any::<u32>(),
        region_of_interest(),
    )
        .prop_map(
            |(header, height, width, distortion_model, (d, k, r, p), binning_x, binning_y, roi)| {
                CameraInfo {
                    header,
                    height,
                    width,
                    distortion_model,
                    d,
                    k: k.try_into().unwrap_or_default(),
                    r: r.try_into().unwrap_or_default(),
                    p: p.try_into().unwrap_or([0.0; 12]),
                    binning_x,
                    binning_y,
                    roi,
                }
            },
        )
}

pub fn vector3() -> impl Strategy<Value = Vector3> {
    (finite_f64(), finite_f64(), finite_f64()).prop_map(|(x, y, z)| Vector3 { x, y, z })
}

pub fn point() -> impl Strategy<Value = Point> {
    (finite_f64(), finite_f64(), finite_f64()).prop_map(|(x, y, z)| Point { x, y, z })
}

pub fn quaternion() -> impl Strategy<Value = Quaternion> {
    (finite_f64(), finite_f64(), finite_f64(), finite_f64()).prop_map(|(x, y, z, w)| Quaternion {
        x,
        y,
        z,
        w,
    })
}

pub fn transform() -> impl Strategy<Value = Transform> {
    (vector3(), quaternion()).prop_map(|(translation, rotation)| Transform {
        translation,
        rotation,
    })
}

pub fn transform_stamped() -> impl Strategy<Value = TransformStamped> {
    (header(), text(), transform()).prop_map(|(header, child_frame_id, transform)| {
        TransformStamped {
            header,
            child_frame_id,
            transform,
        }
    })
}

pub fn pose() -> impl Strategy<Value = Pose> {
    (point(), quaternion()).prop_map(|(position, orientation)| Pose {
        position,
        orientation,
    })
}

pub fn pose_stamped() -> impl Strategy<Value = PoseStamped> {
    (header(), pose()).prop_map(|(header, pose)| PoseStamped { header, pose })
}

pub fn tf_message() -> impl Strategy<Value = TFMessage> {
    vec(transform_stamped(), 0..4).prop_map(|transforms| TFMessage { transforms })
}

pub fn key_value() -> impl Strategy<Value = KeyValue> {
    (text(), text()).prop_map(|(key, value)| KeyValue { key, value })
}

pub fn diagnostic_status() -> impl Strategy<Value = DiagnosticStatus> {
    (any::<u8>(), text(), text(), text(), vec(key_value(), 0..4)).prop_map(
        |(level, name, message, hardware_id, values)| DiagnosticStatus {
            level,
            name,
            message,
            hardware_id,
            values,
        },
    )
}

pub fn diagnostic_array() -> impl Strategy<Value = DiagnosticArray> {
    (header(), vec(diagnostic_status(), 0..3))
        .prop_map(|(header, status)| DiagnosticArray { header, status })
}

pub fn depth_forecast() -> impl Strategy<Value = DepthForecast> {
    (
        header(),
        time(),
        any::<u32>(),
        finite_f64(),
        image(),
        finite_f32(),
        finite_f32(),
        any::<u8>(),
        text(),
    )
        .prop_map(
            |(
                header,
                source_stamp,
                horizon_frames,
                horizon_sec,
                depth,
                min_depth,
                max_depth,
                scale_mode,
                model_id,
            )| {
                DepthForecast {
                    header,
                    source_stamp,
                    horizon_frames,
                    horizon_sec,
                    depth,
                    min_depth,
                    max_depth,
                    scale_mode,
                    model_id,
                }
            },
        )
}

pub fn point_field() -> impl Strategy<Value = PointField> {
    (text(), any::<u32>(), any::<u8>(), any::<u32>()).prop_map(|(name, offset, datatype, count)| {
        PointField {
            name,
            offset,
            datatype,
            count,
        }
    })
}

pub fn point_cloud2() -> impl Strategy<Value = PointCloud2> {
    (
        header(),
        (any::<u32>(), any::<u32>()),
        vec(point_field(), 0..4),
        any::<bool>(),
        (any::<u32>(), any::<u32>()),
        vec(any::<u8>(), 0..64),
        any::<bool>(),
    )
        .prop_map(
            |(
                header,
                (height, width),
                fields,
                is_bigendian,
                (point_step, row_step),
                data,
                is_dense,
            )| {
                PointCloud2 {
                    header,
                    height,
                    width,
                    fields,
                    is_bigendian,
                    point_step,
                    row_step,
                    data,
                    is_dense,
                }
            },
        )
}

pub fn clock() -> impl Strategy<Value = crate::rosgraph_msgs::Clock> {
    time().prop_map(|clock| crate::rosgraph_msgs::Clock { clock })
}
