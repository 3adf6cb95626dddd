//! Bags and CDR against independent implementations: rosbags (reader, writer and CDR
//! serialiser) and mcap-ros2-support; and our reader on damaged bags.

mod common;

use common::{read_all, rosbag_tool};
use defnet_bag::{
    BagError, BagMessage, BagReader, BagWriter, BagWriterOptions, MessageFilter, QosProfile,
};
use defnet_msgs::arbitrary as arb;
use defnet_msgs::{MessageType, RosMessage};
use proptest::strategy::{Strategy, ValueTree};
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use serde_json::{json, Value};
use std::path::Path;

/// One message of the test corpus: its type, CDR bytes and JSON form.
#[derive(Clone)]
struct Sample {
    topic: String,
    ty: &'static MessageType,
    log_time: u64,
    cdr: Vec<u8>,
    json: Value,
}

fn sample<M: RosMessage>(m: &M, log_time: u64) -> Sample {
    Sample {
        topic: format!("/interop/{}/{}", M::TYPE.package, M::TYPE.name),
        ty: M::TYPE,
        log_time,
        cdr: m.to_cdr().unwrap(),
        json: serde_json::to_value(m).unwrap(),
    }
}

/// Decodes `bytes` as the named type; returns its JSON form and its re-encoding.
fn decode_dyn(ros_name: &str, bytes: &[u8]) -> (Value, Vec<u8>) {
    fn go<M: RosMessage>(bytes: &[u8]) -> (Value, Vec<u8>) {
        let m = M::from_cdr(bytes).unwrap_or_else(|e| panic!("{}: {e}", M::TYPE.ros_name()));
        (serde_json::to_value(&m).unwrap(), m.to_cdr().unwrap())
    }
    use ::defnet_msgs as m;
    match ros_name {
        "builtin_interfaces/msg/Time" => go::<m::builtin_interfaces::Time>(bytes),
        "std_msgs/msg/Header" => go::<m::std_msgs::Header>(bytes),
        "sensor_msgs/msg/Image" => go::<m::sensor_msgs::Image>(bytes),
        "sensor_msgs/msg/CameraInfo" => go::<m::sensor_msgs::CameraInfo>(bytes),
        "sensor_msgs/msg/RegionOfInterest" => go::<m::sensor_msgs::RegionOfInterest>(bytes),
        "geometry_msgs/msg/Vector3" => go::<m::geometry_msgs::Vector3>(bytes),
        "geometry_msgs/msg/Point" => go::<m::geometry_msgs::Point>(bytes),
        "geometry_msgs/msg/Quaternion" => go::<m::geometry_msgs::Quaternion>(bytes),
        "geometry_msgs/msg/Transform" => go::<m::geometry_msgs::Transform>(bytes),
        "geometry_msgs/msg/TransformStamped" => go::<m::geometry_msgs::TransformStamped>(bytes),
        "geometry_msgs/msg/Pose" => go::<m::geometry_msgs::Pose>(bytes),
        "geometry_msgs/msg/PoseStamped" => go::<m::geometry_msgs::PoseStamped>(bytes),
        "tf2_msgs/msg/TFMessage" => go::<m::tf2_msgs::TFMessage>(bytes),
        "diagnostic_msgs/msg/KeyValue" => go::<m::diagnostic_msgs::KeyValue>(bytes),
        "diagnostic_msgs/msg/DiagnosticStatus" => go::<m::diagnostic_msgs::DiagnosticStatus>(bytes),
        "diagnostic_msgs/msg/DiagnosticArray" => go::<m::diagnostic_msgs::DiagnosticArray>(bytes),
        "defnet_msgs/msg/DepthForecast" => go::<m::defnet_msgs::DepthForecast>(bytes),
        "sensor_msgs/msg/PointField" => go::<m::sensor_msgs::PointField>(bytes),
        "sensor_msgs/msg/PointCloud2" => go::<m::sensor_msgs::PointCloud2>(bytes),
        "rosgraph_msgs/msg/Clock" => go::<m::rosgraph_msgs::Clock>(bytes),
        other => panic!("no Rust type for {other}"),
    }
}

/// A seeded corpus: `per_type` random values of every message type, interleaved in time, plus
/// a few large images so that payloads span chunks.
fn corpus(seed: u8, per_type: usize) -> Vec<Sample> {
    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    );
    let mut out = Vec::new();
    let mut t = 1_700_000_000_000_000_000u64;
    macro_rules! gen {
        ($($s:expr),*) => {
            for _ in 0..per_type {
                $(
                    let v = $s.new_tree(&mut runner).unwrap().current();
                    t += 1_000_000;
                    out.push(sample(&v, t));
                )*
            }
        };
    }
    gen!(
        arb::time(),
        arb::header(),
        arb::image(),
        arb::camera_info(),
        arb::region_of_interest(),
        arb::vector3(),
        arb::point(),
        arb::quaternion(),
        arb::transform(),
        arb::transform_stamped(),
        arb::pose(),
        arb::pose_stamped(),
        arb::tf_message(),
        arb::key_value(),
        arb::diagnostic_status(),
        arb::diagnostic_array(),
        arb::depth_forecast(),
        arb::point_field(),
        arb::point_cloud2(),
        arb::clock()
    );
    for (i, (w, h)) in [(160u32, 120u32), (97, 31)].into_iter().enumerate() {
        use defnet_msgs::{image::Encoding, sensor_msgs::Image, std_msgs::Header};
        let values: Vec<f32> = (0..w * h)
            .map(|k| (k as f32 * 0.37).sin() * 40.0 + 41.0)
            .collect();
        let header = Header {
            frame_id: "camera_optical_frame".into(),
            ..Default::default()
        };
        let img = Image::from_f32(header.clone(), w, h, Encoding::F32C1, &values).unwrap();
        t += 1_000_000;
        out.push(sample(&img, t));
        let rgb: Vec<u8> = (0..w * h * 3).map(|k| (k * 7 + i as u32) as u8).collect();
        t += 1_000_000;
        out.push(sample(
            &Image::from_bytes(header, w, h, Encoding::Rgb8, rgb).unwrap(),
            t,
        ));
    }
    out
}

fn write_ours(path: &Path, samples: &[Sample], chunk_size: u64) {
    let mut bag = BagWriter::create_with(
        path,
        BagWriterOptions {
            chunk_size,
            ..Default::default()
        },
    )
    .unwrap();
    for s in samples {
        let topic = bag
            .add_topic(&s.topic, s.ty, QosProfile::reliable(10))
            .unwrap();
        bag.write_cdr(topic, s.log_time, s.log_time, &s.cdr)
            .unwrap();
    }
    bag.finish().unwrap();
}

fn expectations(samples: &[Sample]) -> Value {
    let messages: Vec<Value> = samples
        .iter()
        .map(|s| json!({"topic": s.topic, "type": s.ty.ros_name(), "log_time": s.log_time, "value": s.json}))
        .collect();
    json!({ "messages": messages })
}

/// Our reader on a bag another tool wrote: every message, with our decoding equal to the
/// original value and the stored bytes equal to our encoding of it.
fn assert_reads_back(path: &Path, samples: &[Sample]) {
    let got = read_all(path);
    assert_eq!(got.len(), samples.len(), "{}", path.display());
    for (m, s) in got.iter().zip(samples) {
        assert_eq!(
            (m.channel.topic.as_str(), m.log_time),
            (s.topic.as_str(), s.log_time)
        );
        assert_eq!(m.channel.schema_name, s.ty.ros_name());
        assert_eq!(m.channel.message_encoding, "cdr");
        let (value, reencoded) = decode_dyn(&m.channel.schema_name, &m.data);
        assert_eq!(value, s.json, "value of {} at {}", s.topic, s.log_time);
        assert_eq!(
            m.data, s.cdr,
            "bytes of {} at {} differ from ours",
            s.topic, s.log_time
        );
        assert_eq!(reencoded, m.data);
    }
}

fn check_report(report: &Value, n: usize, bytes_checked: bool) {
    assert_eq!(report["problem_count"], 0, "{report:#}");
    assert_eq!(report["messages"], n, "{report:#}");
    if bytes_checked {
        assert_eq!(report["bytes_equal"], n, "{report:#}");
    }
}

#[test]
fn rosbags_and_mcap_ros2_read_our_bags_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let samples = corpus(7, 6);
    let folder = dir.path().join("ours");
    // Small chunks: the corpus spans many chunks, big images span their own.
    write_ours(&folder, &samples, 16 * 1024);
    let expect = dir.path().join("expect.json");
    std::fs::write(&expect, expectations(&samples).to_string()).unwrap();
    let e = expect.to_str().unwrap();
    let file = folder.join("ours_0.mcap");
    for (bag, reader) in [
        (&folder, "rosbags"),
        (&file, "rosbags"),
        (&file, "mcap_ros2"),
    ] {
        let report = rosbag_tool(&[
            "check",
            "--bag",
            bag.to_str().unwrap(),
            "--expect",
            e,
            "--reader",
            reader,
        ]);
        check_report(&report, samples.len(), reader == "rosbags");
    }
}

#[test]
fn we_read_bags_written_by_rosbags_and_mcap_ros2() {
    let dir = tempfile::tempdir().unwrap();
    let samples = corpus(11, 4);
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, expectations(&samples).to_string()).unwrap();
    let s = spec.to_str().unwrap();
    for (out, writer) in [
        ("rosbags_folder", "rosbags"),
        ("rosbags_file.mcap", "rosbags"),
        ("mcap_ros2.mcap", "mcap_ros2"),
    ] {
        let path = dir.path().join(out);
        let report = rosbag_tool(&[
            "write",
            "--spec",
            s,
            "--out",
            path.to_str().unwrap(),
            "--writer",
            writer,
        ]);
        assert_eq!(report["messages"], samples.len());
        assert_reads_back(&path, &samples);
    }
}

#[test]
fn reader_filters_and_orders_by_log_time() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("order.mcap");
    let mut bag = BagWriter::create_with(
        &path,
        BagWriterOptions {
            chunk_size: 200,
            ..Default::default()
        },
    )
    .unwrap();
    let a = bag
        .add_topic(
            "/a",
            defnet_msgs::builtin_interfaces::Time::TYPE,
            QosProfile::sensor_data(),
        )
        .unwrap();
    let b = bag
        .add_topic(
            "/b",
            defnet_msgs::builtin_interfaces::Time::TYPE,
            QosProfile::sensor_data(),
        )
        .unwrap();
    // Out of order within chunks and overlapping across chunks, chunk start times increasing:
    // the order rosbag2 recordings have. Chunks of 200 bytes hold about 4 of these messages.
    let times: Vec<u64> = (0..60u64).map(|i| 1000 + i * 10 + (i * 13) % 30).collect();
    for (i, &t) in times.iter().enumerate() {
        let msg = defnet_msgs::builtin_interfaces::Time {
            sec: i as i32,
            nanosec: 0,
        };
        bag.write(if i % 3 == 0 { a } else { b }, t, &msg).unwrap();
    }
    bag.finish().unwrap();
    let reader = BagReader::open(&path).unwrap();
    let mut messages = reader.messages(MessageFilter::all());
    let all: Vec<u64> = messages.by_ref().map(|m| m.unwrap().log_time).collect();
    let mut sorted = times.clone();
    sorted.sort();
    assert_ne!(times, sorted);
    assert_eq!(all, sorted);
    assert_eq!(messages.out_of_order(), 0);

    let only_a: Vec<BagMessage> = reader
        .messages(MessageFilter::all().topics(["/a"]))
        .map(Result::unwrap)
        .collect();
    assert_eq!(only_a.len(), 20);
    assert!(only_a.iter().all(|m| m.channel.topic == "/a"));
    let decoded: defnet_msgs::builtin_interfaces::Time = only_a[0].decode().unwrap();
    assert_eq!(decoded.sec % 3, 0);
    assert!(matches!(
        only_a[0].decode::<defnet_msgs::sensor_msgs::Image>(),
        Err(BagError::TypeMismatch { .. })
    ));

    let window: Vec<u64> = reader
        .messages(MessageFilter::all().start(1100).end(1300))
        .map(|m| m.unwrap().log_time)
        .collect();
    let expected: Vec<u64> = sorted
        .iter()
        .copied()
        .filter(|t| (1100..1300).contains(t))
        .collect();
    assert!(expected.len() > 10);
    assert_eq!(window, expected);
}

#[test]
fn reader_counts_inversions_when_chunks_are_not_time_ordered() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shuffled.mcap");
    let mut bag = BagWriter::create_with(
        &path,
        BagWriterOptions {
            chunk_size: 200,
            ..Default::default()
        },
    )
    .unwrap();
    let a = bag
        .add_topic(
            "/a",
            defnet_msgs::builtin_interfaces::Time::TYPE,
            QosProfile::sensor_data(),
        )
        .unwrap();
    // Later chunks start earlier than earlier ones: no bounded buffer can sort this stream.
    let times: Vec<u64> = (0..40u64).map(|i| 1000 + (39 - i) * 10).collect();
    for &t in &times {
        bag.write(a, t, &defnet_msgs::builtin_interfaces::Time::default())
            .unwrap();
    }
    bag.finish().unwrap();
    let reader = BagReader::open(&path).unwrap();
    let mut messages = reader.messages(MessageFilter::all());
    let all: Vec<u64> = messages.by_ref().map(|m| m.unwrap().log_time).collect();
    assert_eq!(all.len(), times.len());
    assert!(messages.out_of_order() > 0);
}

/// A prefix of the original messages, then exactly one `Corrupt` error naming the file.
fn assert_prefix_then_error(path: &Path, originals: &[BagMessage]) -> usize {
    let mut good = 0;
    let mut error = None;
    let reader = BagReader::open(path).unwrap();
    for item in reader.messages(MessageFilter::all()) {
        match item {
            Ok(m) => {
                assert!(error.is_none(), "message after an error");
                let o = &originals[good];
                assert_eq!(
                    (m.log_time, &m.channel.topic, &m.data),
                    (o.log_time, &o.channel.topic, &o.data)
                );
                good += 1;
            }
            Err(e) => {
                assert!(error.is_none(), "two errors");
                error = Some(e);
            }
        }
    }
    let e = error.unwrap_or_else(|| {
        panic!(
            "damage at {} went unnoticed ({good} messages)",
            path.display()
        )
    });
    assert!(matches!(e, BagError::Corrupt { .. }), "{e}");
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");
    good
}

#[test]
fn truncated_bags_keep_the_messages_before_the_cut() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    write_ours(&path, &corpus(3, 5), 8 * 1024);
    let originals = read_all(&path);
    let bytes = std::fs::read(&path).unwrap();
    let mut recovered = Vec::new();
    for frac in [0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99] {
        let cut = dir.path().join(format!("cut_{frac}.mcap"));
        std::fs::write(&cut, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
        recovered.push(assert_prefix_then_error(&cut, &originals));
    }
    // The further the cut, the more survives, and most of a nearly complete file does.
    assert!(recovered.windows(2).all(|w| w[0] <= w[1]), "{recovered:?}");
    assert!(
        recovered[5] > originals.len() / 2,
        "{recovered:?} of {}",
        originals.len()
    );
    // Cut inside the footer: every message is still there.
    let cut = dir.path().join("cut_footer.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
    assert_eq!(assert_prefix_then_error(&cut, &originals), originals.len());
}

#[test]
fn bit_flips_are_detected_and_never_yield_wrong_data() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    write_ours(&path, &corpus(5, 3), 8 * 1024);
    let originals = read_all(&path);
    let bytes = std::fs::read(&path).unwrap();
    let mut rng = TestRng::from_seed(RngAlgorithm::ChaCha, &[9; 32]);
    for i in 0..150 {
        let pos = below(&mut rng, bytes.len());
        let mut damaged = bytes.clone();
        damaged[pos] ^= 1 << below(&mut rng, 8);
        let p = dir.path().join(format!("flip_{i}.mcap"));
        std::fs::write(&p, &damaged).unwrap();
        assert_prefix_then_error(&p, &originals);
    }
}

/// A uniform index from proptest's seeded RNG.
fn below(rng: &mut TestRng, n: usize) -> usize {
    use proptest::prelude::Rng;
    (rng.next_u64() % n as u64) as usize
}
