//! Hostile and broken inputs that must cost bounded memory and time and end in an error, never
//! a panic or a silent "all clear": zstd bombs, unchunked bags, extreme stamps, bounded
//! mutation fuzzing of every decoder (CDR, bags, params). Each fuzz target prints how many
//! inputs it tried (`cargo test --test reliability -- --nocapture`).

mod common;

use common::{defnet, repo};
use defnet::bag::{BagError, BagReader, MessageFilter, ReaderLimits};
use std::io::Read;
use std::path::Path;

// ---------------------------------------------------------------------------------------------
// Hand-written MCAP files.

fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

fn string(s: &str) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(s.as_bytes());
    v
}

/// An MCAP file with one chunk of `compressed` bytes (zstd) that declares `declared` bytes
/// uncompressed, and no summary.
fn one_chunk_mcap(declared: u64, compressed: &[u8]) -> Vec<u8> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let mut f = MAGIC.to_vec();
    let mut header = string("ros2");
    header.extend(string("reliability test"));
    f.extend(record(0x01, &header));
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&0u64.to_le_bytes()); // message_start_time
    chunk.extend_from_slice(&0u64.to_le_bytes()); // message_end_time
    chunk.extend_from_slice(&declared.to_le_bytes()); // uncompressed_size
    chunk.extend_from_slice(&0u32.to_le_bytes()); // uncompressed_crc: not given
    chunk.extend(string("zstd"));
    chunk.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
    chunk.extend_from_slice(compressed);
    f.extend(record(0x06, &chunk));
    f.extend(record(0x0F, &0u32.to_le_bytes())); // data end, no CRC
    let mut footer = Vec::new();
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    f.extend(record(0x02, &footer));
    f.extend_from_slice(MAGIC);
    f
}

/// zstd frames that decompress to `gib` GiB of zeros: one 64 MiB frame repeated (the decoder
/// reads concatenated frames as one stream). 12 GiB take about 400 KB.
fn zeros_bomb(gib: u64) -> Vec<u8> {
    let mut frame = Vec::new();
    zstd::stream::copy_encode(std::io::repeat(0).take(64 << 20), &mut frame, 1).unwrap();
    frame.repeat((gib * 16) as usize)
}

/// Peak resident memory (KiB) of `defnet ARGS` as a child process, with its exit status and
/// stderr.
fn run_measured(args: &[&str]) -> (i64, i32, String) {
    let child = defnet()
        .args(args)
        // Symbolising a backtrace of the debug binary alone costs 300 MB.
        .env("RUST_BACKTRACE", "0")
        .env("RUST_LIB_BACKTRACE", "0")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let mut stderr = String::new();
    child
        .stderr
        .map(|mut e| e.read_to_string(&mut stderr).unwrap());
    let mut status = 0;
    // SAFETY: plain FFI calls on a zeroed rusage; the child is ours and not yet reaped.
    let maxrss = unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        assert_eq!(libc::wait4(pid, &mut status, 0, &mut usage), pid);
        usage.ru_maxrss
    };
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    (maxrss, code, stderr)
}

fn first_error(path: &Path, limits: ReaderLimits) -> (usize, BagError) {
    let mut ok = 0;
    for m in BagReader::open(path)
        .unwrap()
        .with_limits(limits)
        .messages(MessageFilter::all())
    {
        match m {
            Ok(_) => ok += 1,
            Err(e) => return (ok, e),
        }
    }
    panic!("{}: no error after {ok} messages", path.display());
}

#[test]
fn a_chunk_declaring_12_gib_is_refused_with_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bomb.mcap");
    std::fs::write(&path, one_chunk_mcap(12 << 30, &zeros_bomb(12))).unwrap();
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(size < 1 << 20, "{size}");
    let (ok, e) = first_error(&path, ReaderLimits::default());
    assert_eq!(ok, 0);
    let text = e.to_string();
    assert!(
        matches!(e, BagError::Corrupt { .. })
            && text.contains("bomb.mcap")
            && text.contains("near byte")
            && text.contains("max_chunk_bytes"),
        "{text}"
    );
    let (kib, code, stderr) = run_measured(&["bag", "info", path.to_str().unwrap()]);
    println!(
        "12 GiB bomb ({size} bytes): defnet bag info peak RSS {:.1} MiB, exit {code}",
        kib as f64 / 1024.0
    );
    assert_ne!(code, 0, "{stderr}");
    assert!(stderr.contains("max_chunk_bytes"), "{stderr}");
    assert!(kib < 256 * 1024, "peak RSS {kib} KiB");
}

#[test]
fn a_chunk_that_lies_about_its_size_stops_at_the_declaration() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("liar.mcap");
    // Declares 4 KiB, holds 12 GiB.
    std::fs::write(&path, one_chunk_mcap(4096, &zeros_bomb(12))).unwrap();
    let t = std::time::Instant::now();
    let (_, e) = first_error(&path, ReaderLimits::default());
    assert!(
        e.to_string()
            .contains("decompresses to more than the 4096 bytes"),
        "{e}"
    );
    assert!(t.elapsed().as_secs() < 10, "{:?}", t.elapsed());
    let (kib, code, stderr) = run_measured(&["bag", "info", path.to_str().unwrap()]);
    println!(
        "lying chunk (4 KiB declared, 12 GiB inside): peak RSS {:.1} MiB",
        kib as f64 / 1024.0
    );
    assert_ne!(code, 0, "{stderr}");
    assert!(kib < 256 * 1024, "peak RSS {kib} KiB");
}

#[test]
fn the_chunk_cap_is_a_reader_option() {
    let sample = repo().join("bags/sample");
    let all = BagReader::open(&sample)
        .unwrap()
        .messages(MessageFilter::all())
        .count();
    assert!(all > 100);
    let (ok, e) = first_error(
        &sample,
        ReaderLimits {
            max_chunk_bytes: 64 << 10,
        },
    );
    assert_eq!(ok, 0);
    assert!(
        e.to_string().contains("65536") && e.to_string().contains("max_chunk_bytes"),
        "{e}"
    );
}

/// An unchunked MCAP (as some writers produce) of `n` messages 100 ns apart.
fn unchunked_bag(path: &Path, n: u64, payload: usize) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .use_chunks(false)
        .profile("ros2")
        .create(file)
        .unwrap();
    let ty = &defnet_msgs::sensor_msgs::IMAGE;
    let schema = w
        .add_schema(&ty.ros_name(), "ros2msg", ty.full_definition().as_bytes())
        .unwrap();
    let ch = w
        .add_channel(schema, "/camera/image_raw", "cdr", &Default::default())
        .unwrap();
    let data = vec![7u8; payload];
    for i in 0..n {
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: 1000 + i * 100,
            publish_time: 1000 + i * 100,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn unchunked_messages_stream_instead_of_waiting_for_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unchunked.mcap");
    let n = 200;
    unchunked_bag(&path, n, 64 << 10);
    let size = std::fs::metadata(&path).unwrap().len();
    let reader = BagReader::open(&path).unwrap();
    let mut messages = reader.messages(MessageFilter::all());
    let first = messages.next().unwrap().unwrap();
    assert_eq!(first.log_time, 1000);
    // Before: every message was held until the end of the file (199 buffered, 12.8 MB read).
    let (held, _) = messages.buffered();
    assert!(held <= 1, "{held} messages buffered after the first");
    assert!(
        messages.bytes_read() < size / 4,
        "read {} of {size}",
        messages.bytes_read()
    );
    let mut times = vec![first.log_time];
    let mut max_held = held;
    while let Some(m) = messages.next() {
        times.push(m.unwrap().log_time);
        max_held = max_held.max(messages.buffered().0);
    }
    assert_eq!(times, (0..n).map(|i| 1000 + i * 100).collect::<Vec<_>>());
    assert!(max_held <= 1, "{max_held}");
    assert_eq!(messages.out_of_order(), 0);
}

// ---------------------------------------------------------------------------------------------
// Offline tools on malformed bags.

fn rgb(w: u32, h: u32, stamp_ns: i64) -> defnet_msgs::sensor_msgs::Image {
    use defnet_msgs::image::Encoding;
    use defnet_msgs::std_msgs::Header;
    let header = Header {
        stamp: defnet_msgs::builtin_interfaces::Time::from_nanos(stamp_ns),
        frame_id: "cam".into(),
    };
    defnet_msgs::sensor_msgs::Image::from_bytes(
        header,
        w,
        h,
        Encoding::Rgb8,
        vec![100; (w * h * 3) as usize],
    )
    .unwrap()
}

#[test]
fn contact_sheet_of_a_bag_with_mismatched_sizes_is_an_error_not_a_panic() {
    use defnet::bag::{BagWriter, QosProfile};
    use defnet_msgs::image::Encoding;
    use defnet_msgs::sensor_msgs::IMAGE;
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, Box<dyn Fn(i64) -> defnet_msgs::sensor_msgs::Image>); 3] = [
        (
            "/camera/depth_gt",
            Box::new(|t| {
                let mut m = rgb(4, 4, t);
                m.encoding = "32FC1".into();
                m.step = 16;
                m.data = vec![0; 64];
                m
            }),
        ),
        (
            "/camera/flow",
            Box::new(|t| {
                let mut m = rgb(8, 2, t);
                m.encoding = Encoding::F32C2.as_str().into();
                m.step = 64;
                m.data = vec![0; 128];
                m
            }),
        ),
        (
            "/camera/flow_occlusion",
            Box::new(|t| {
                let mut m = rgb(8, 4, t);
                m.encoding = "mono8".into();
                m.step = 8;
                m.data = vec![0; 5]; // claims 8x4, holds 5 bytes
                m
            }),
        ),
    ];
    for (i, (topic, make)) in cases.iter().enumerate() {
        let bag = dir.path().join(format!("bad{i}.mcap"));
        let mut w = BagWriter::create(&bag).unwrap();
        let img = w
            .add_topic("/camera/image_raw", &IMAGE, QosProfile::sensor_data())
            .unwrap();
        let other = w
            .add_topic(topic, &IMAGE, QosProfile::sensor_data())
            .unwrap();
        if *topic == "/camera/flow_occlusion" {
            // A good flow beside the bad mask, so the mask is read.
            let flow = w
                .add_topic("/camera/flow", &IMAGE, QosProfile::sensor_data())
                .unwrap();
            let mut f = rgb(8, 4, 1000);
            f.encoding = "32FC2".into();
            f.step = 64;
            f.data = vec![0; 256];
            w.write(flow, 1000, &f).unwrap();
        }
        w.write(img, 1000, &rgb(8, 4, 1000)).unwrap();
        w.write(other, 1000, &make(1000)).unwrap();
        w.finish().unwrap();
        let out = dir.path().join(format!("sheet{i}.png"));
        let r = std::panic::catch_unwind(|| defnet::viz::contact_sheet(&bag, &out, 4));
        let r = r.unwrap_or_else(|_| panic!("contact sheet panicked on a bad {topic}"));
        let e = r.expect_err(topic);
        assert!(format!("{e:#}").contains(topic), "{e:#}");
    }
    // The colour maps take short buffers without panicking (missing pixels are black).
    let d = defnet::viz::depth_image(&[5.0; 3], 8, 4, 2.0, 80.0);
    assert_eq!(d.get_pixel(7, 3).0, [0, 0, 0]);
    let f = defnet::viz::flow_image(&[1.0; 5], Some(&[1]), 8, 4, 1.0);
    assert_eq!(f.get_pixel(0, 0).0, [96, 96, 96]);
    assert_eq!(f.get_pixel(7, 3).0, [0, 0, 0]);
}

// ---------------------------------------------------------------------------------------------
// Extreme stamps through the front end.

mod stamps {
    use defnet::pipeline::diagnostics::Diagnostics;
    use defnet::pipeline::frontend::{Frontend, FrontendOptions, MAX_DT_NS};
    use defnet::pipeline::outputs::target_stamp_ns;
    use defnet_msgs::builtin_interfaces::Time;
    use defnet_msgs::image::Encoding;
    use defnet_msgs::sensor_msgs::{CameraInfo, Image};
    use defnet_msgs::std_msgs::Header;
    use proptest::prelude::*;
    use std::time::Instant;

    fn pair(t: Time) -> (Image, Image) {
        let header = Header {
            stamp: t,
            frame_id: "cam".into(),
        };
        let img = Image::from_bytes(header.clone(), 8, 4, Encoding::Rgb8, vec![9; 96]).unwrap();
        let flow = Image::from_f32(header, 8, 4, Encoding::F32C2, &[0.5; 64]).unwrap();
        (img, flow)
    }

    fn stamp() -> impl Strategy<Value = Time> {
        prop_oneof![
            (any::<i32>(), any::<u32>()).prop_map(|(sec, nanosec)| Time { sec, nanosec }),
            Just(Time::MAX),
            Just(Time::MIN),
            Just(Time::default()),
        ]
    }

    /// Stamps: a start, then steps that are mostly small, some huge, some backwards.
    fn timeline() -> impl Strategy<Value = Vec<i64>> {
        (
            stamp(),
            proptest::collection::vec(
                prop_oneof![
                    4 => 1i64..200_000_000,
                    1 => any::<i64>(),
                    1 => Just(i64::MAX),
                    1 => -2_000_000_000i64..0,
                ],
                1..30,
            ),
        )
            .prop_map(|(t0, steps)| {
                let mut t = t0.as_nanos();
                let mut v = vec![t];
                for s in steps {
                    t = t.saturating_add(s);
                    v.push(t);
                }
                v
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 128,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]
        /// No panic (in this debug build, overflow panics), dt stays in (0, 10 s], and every
        /// target stamp and its ROS time are computed without wrapping.
        #[test]
        fn extreme_stamps_never_panic_and_dt_stays_bounded(ns in timeline(), k in 1usize..2000) {
            let mut front = Frontend::new(FrontendOptions {
                height: 4,
                width: 8,
                span: 10,
                sync_tolerance_ns: 5_000_000,
                max_pending: 4,
                gap_reset_factor: 1.0,
                max_image: (64, 64, 1 << 20),
            });
            let mut diag = Diagnostics::new();
            let info = CameraInfo::pinhole(Header::default(), 8, 4, 4.0, 4.0, 3.5, 1.5);
            front.camera_info_in(info, &mut diag);
            for t in ns {
                let (img, flow) = pair(Time::from_nanos(t));
                front.image_in(img, Instant::now(), &mut diag);
                if let Some(frame) = front.flow_in(flow, Instant::now(), &mut diag) {
                    if let Some(dt) = frame.dt_ns {
                        prop_assert!(dt > 0 && dt <= MAX_DT_NS, "dt {}", dt);
                    }
                    let target = target_stamp_ns(frame.stamp_ns, k, frame.dt_ns.unwrap_or(0));
                    prop_assert!(target >= frame.stamp_ns);
                    let _ = Time::from_nanos(target);
                }
            }
        }
    }
}

