//! Hostile and broken inputs that must cost bounded memory and time and end in an error, never
//! a panic or a silent "all clear": zstd bombs, unchunked bags, extreme stamps, bounded
//! mutation fuzzing of every decoder (CDR, bags, params). Each fuzz target prints how many
//! inputs it tried (`cargo test --test reliability -- --nocapture`).

mod common;

use common::{defnet, repo};
use defnet_bag::{BagError, BagReader, MessageFilter, ReaderLimits};
use defnet_msgs::topics;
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
// The child is reaped by wait4 (for its rusage), not by Child::wait.
#[allow(clippy::zombie_processes)]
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
        .add_channel(schema, topics::IMAGE, "cdr", &Default::default())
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
    use defnet_bag::{BagWriter, QosProfile};
    use defnet_msgs::image::Encoding;
    use defnet_msgs::sensor_msgs::IMAGE;
    let dir = tempfile::tempdir().unwrap();
    type Make = Box<dyn Fn(i64) -> defnet_msgs::sensor_msgs::Image>;
    let cases: [(&str, Make); 3] = [
        (
            topics::DEPTH_GT,
            Box::new(|t| {
                let mut m = rgb(4, 4, t);
                m.encoding = "32FC1".into();
                m.step = 16;
                m.data = vec![0; 64];
                m
            }),
        ),
        (
            topics::FLOW,
            Box::new(|t| {
                let mut m = rgb(8, 2, t);
                m.encoding = Encoding::F32C2.as_str().into();
                m.step = 64;
                m.data = vec![0; 128];
                m
            }),
        ),
        (
            topics::FLOW_OCCLUSION,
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
            .add_topic(topics::IMAGE, &IMAGE, QosProfile::sensor_data())
            .unwrap();
        let other = w
            .add_topic(topic, &IMAGE, QosProfile::sensor_data())
            .unwrap();
        if *topic == topics::FLOW_OCCLUSION {
            // A good flow beside the bad mask, so the mask is read.
            let flow = w
                .add_topic(topics::FLOW, &IMAGE, QosProfile::sensor_data())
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
        let r = std::panic::catch_unwind(|| defnet_model::viz::contact_sheet(&bag, &out, 4));
        let r = r.unwrap_or_else(|_| panic!("contact sheet panicked on a bad {topic}"));
        let e = r.expect_err(topic);
        assert!(format!("{e:#}").contains(topic), "{e:#}");
    }
    // The colour maps take short buffers without panicking (missing pixels are black).
    let d = defnet_model::viz::depth_image(&[5.0; 3], 8, 4, 2.0, 80.0);
    assert_eq!(d.get_pixel(7, 3).0, [0, 0, 0]);
    let f = defnet_model::viz::flow_image(&[1.0; 5], Some(&[1]), 8, 4, 1.0);
    assert_eq!(f.get_pixel(0, 0).0, [96, 96, 96]);
    assert_eq!(f.get_pixel(7, 3).0, [0, 0, 0]);
}

// ---------------------------------------------------------------------------------------------
// Extreme stamps through the front end.

mod stamps {
    use defnet_msgs::builtin_interfaces::Time;
    use defnet_msgs::image::Encoding;
    use defnet_msgs::sensor_msgs::{CameraInfo, Image};
    use defnet_msgs::std_msgs::Header;
    use defnet_node::pipeline::diagnostics::Diagnostics;
    use defnet_node::pipeline::frontend::{Frontend, FrontendOptions, MAX_DT_NS};
    use defnet_node::pipeline::outputs::target_stamp_ns;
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
        fn extreme_stamps_never_panic_and_dt_stays_bounded(
            ns in timeline(),
            k in 1usize..2000,
            builtin in any::<bool>(),
        ) {
            let mut front = Frontend::new(FrontendOptions {
                height: 4,
                width: 8,
                span: 10,
                sync_tolerance_ns: 5_000_000,
                max_pending: 4,
                gap_reset_factor: 1.0,
                max_image: (64, 64, 1 << 20),
                // Built-in flow: the stamps also drive its restarts (flow messages are ignored).
                builtin_flow: builtin.then(defnet_flow::DisOptions::default),
                keep_estimated_flow: builtin,
            })
            .unwrap();
            let mut diag = Diagnostics::new();
            let info = CameraInfo::pinhole(Header::default(), 8, 4, 4.0, 4.0, 3.5, 1.5);
            front.camera_info_in(info, &mut diag);
            for t in ns {
                let (img, flow) = pair(Time::from_nanos(t));
                let from_image = front.image_in(img, Instant::now(), &mut diag);
                let from_flow = front.flow_in(flow, Instant::now(), &mut diag);
                prop_assert!(!(builtin && from_flow.is_some()), "flow message used with builtin flow");
                for frame in from_image.into_iter().chain(from_flow) {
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

// ---------------------------------------------------------------------------------------------
// Bounded mutation fuzzing: seeded, a few seconds each, run with the suite. A panic is
// counted (not propagated) so that the report says how many; any panic fails the test and
// its input is written under target/fuzz-crashes/ to be kept in tests/regressions/.

mod fuzz {
    use super::common::repo;
    use defnet_bag::{BagInfo, BagReader, BagWriter, BagWriterOptions, Compression, MessageFilter};
    use defnet_msgs::RosMessage;
    use std::panic::{catch_unwind, AssertUnwindSafe};
    use std::path::{Path, PathBuf};

    /// xorshift64*: deterministic, no dependency.
    pub struct Rng(u64);
    impl Rng {
        pub fn new(seed: u64) -> Self {
            Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
        }
        pub fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        pub fn below(&mut self, n: usize) -> usize {
            (self.next() % n.max(1) as u64) as usize
        }
    }

    /// Values a length or count field is most likely to be wrong with.
    const INTERESTING: [u32; 8] = [0, 1, 3, 0x7f, 0xffff, 0x7fff_ffff, 0xffff_ffff, 0x1000_0000];

    /// 1-4 mutations of `input`; `focus` (if any) is where most of them land.
    pub fn mutate(rng: &mut Rng, input: &[u8], focus: Option<std::ops::Range<usize>>) -> Vec<u8> {
        let mut v = input.to_vec();
        for _ in 0..1 + rng.below(4) {
            let len = v.len().max(1);
            let pos = match &focus {
                Some(r) if rng.below(4) != 0 && r.start < r.end.min(len) => {
                    r.start + rng.below(r.end.min(len) - r.start)
                }
                _ => rng.below(len),
            };
            match rng.below(7) {
                0 if !v.is_empty() => {
                    let i = pos % v.len();
                    v[i] ^= 1 << rng.below(8);
                }
                1 if !v.is_empty() => {
                    let i = pos % v.len();
                    v[i] = rng.next() as u8;
                }
                2 => v.truncate(pos),
                3 => {
                    let n = 1 + rng.below(16);
                    let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                    let at = pos.min(v.len());
                    v.splice(at..at, bytes);
                }
                4 if v.len() >= 4 => {
                    let at = (pos & !3).min(v.len() - 4);
                    let x = INTERESTING[rng.below(INTERESTING.len())];
                    v[at..at + 4].copy_from_slice(&x.to_le_bytes());
                }
                5 if v.len() >= 8 => {
                    let at = pos.min(v.len() - 8);
                    let x = [0u64, u64::MAX, 1 << 40, v.len() as u64 * 2][rng.below(4)];
                    v[at..at + 8].copy_from_slice(&x.to_le_bytes());
                }
                _ => {
                    let at = pos.min(v.len());
                    let n = rng.below(64).min(v.len() - at);
                    let copy = v[at..at + n].to_vec();
                    v.splice(at..at, copy);
                }
            }
        }
        v
    }

    /// Runs `f` on every input, counting panics; saves the inputs that panicked.
    pub struct Harness {
        pub name: &'static str,
        pub tried: usize,
        pub panics: Vec<PathBuf>,
    }

    impl Harness {
        pub fn new(name: &'static str) -> Self {
            Harness {
                name,
                tried: 0,
                panics: Vec::new(),
            }
        }

        pub fn run(&mut self, input: &[u8], f: impl FnOnce(&[u8])) {
            self.tried += 1;
            if catch_unwind(AssertUnwindSafe(|| f(input))).is_err() {
                let dir = repo().join("target/fuzz-crashes");
                let _ = std::fs::create_dir_all(&dir);
                let p = dir.join(format!("{}-{}.bin", self.name, self.tried));
                let _ = std::fs::write(&p, input);
                self.panics.push(p);
            }
        }

        pub fn report(&self) {
            println!(
                "fuzz {}: {} inputs, {} panics",
                self.name,
                self.tried,
                self.panics.len()
            );
            assert!(
                self.panics.is_empty(),
                "{}: {} inputs panicked, saved as {:?}",
                self.name,
                self.panics.len(),
                self.panics
            );
        }
    }

    /// Decodes `bytes` as every message type, and uses what decodes the way the node would.
    pub fn decode_everything(bytes: &[u8]) {
        use defnet_msgs as m;
        macro_rules! each {
            ($($t:ty),*) => { $( let _ = <$t>::from_cdr(bytes); )* };
        }
        each!(
            m::builtin_interfaces::Time,
            m::std_msgs::Header,
            m::sensor_msgs::RegionOfInterest,
            m::geometry_msgs::Vector3,
            m::geometry_msgs::Point,
            m::geometry_msgs::Quaternion,
            m::geometry_msgs::Transform,
            m::geometry_msgs::TransformStamped,
            m::geometry_msgs::Pose,
            m::geometry_msgs::PoseStamped,
            m::tf2_msgs::TFMessage,
            m::diagnostic_msgs::KeyValue,
            m::diagnostic_msgs::DiagnosticStatus,
            m::diagnostic_msgs::DiagnosticArray
        );
        if let Ok(img) = m::sensor_msgs::Image::from_cdr(bytes) {
            use_image(&img);
        }
        if let Ok(info) = m::sensor_msgs::CameraInfo::from_cdr(bytes) {
            let _ = info.calibration();
        }
        if let Ok(f) = m::defnet_msgs::DepthForecast::from_cdr(bytes) {
            use_image(&f.depth);
            if let Ok(d) = f.depth.to_f32(m::Encoding::F32C1) {
                let k = [f.depth.width as f64, f.depth.width as f64, 1.0, 1.0];
                let _ = m::planning::DepthView::new(
                    &d,
                    f.depth.width as usize,
                    f.depth.height as usize,
                    k,
                )
                .and_then(|v| v.nearest_obstacle(&m::planning::Corridor::default()));
            }
        }
    }

    fn use_image(m: &defnet_msgs::sensor_msgs::Image) {
        use defnet_msgs::Encoding;
        let _ = m.layout();
        let _ = m.to_rgb8();
        let _ = m.to_f32(Encoding::F32C1);
        let _ = m.to_f32(Encoding::F32C2);
    }

    /// Seeds: random values of every message type (the interop strategies), encoded.
    pub fn cdr_seeds(per_type: usize) -> Vec<Vec<u8>> {
        use defnet_msgs::arbitrary as arb;
        use proptest::strategy::{Strategy, ValueTree};
        use proptest::test_runner::TestRunner;
        let mut runner = TestRunner::deterministic();
        let mut seeds = Vec::new();
        macro_rules! seed {
            ($($s:expr),*) => { $(
                for _ in 0..per_type {
                    let v = $s.new_tree(&mut runner).unwrap().current();
                    seeds.push(v.to_cdr().unwrap());
                }
            )* };
        }
        seed!(
            arb::time(),
            arb::header(),
            arb::image(),
            arb::region_of_interest(),
            arb::camera_info(),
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
        seeds
    }

    /// Reads a bag the ways the tools do: `bag info`, every message, every message decoded.
    pub fn read_bag(path: &Path) {
        let _ = BagInfo::read(path);
        if let Ok(r) = BagReader::open(path) {
            for m in r.messages(MessageFilter::all()) {
                match m {
                    Ok(m) => decode_everything(&m.data),
                    Err(_) => break,
                }
            }
        }
    }

    /// A small bag of the bundled drive's first messages (every topic), in `compression`.
    pub fn small_bag(path: &Path, messages: usize, compression: Compression) {
        let r = BagReader::open(repo().join("bags/sample")).unwrap();
        let mut w = BagWriter::create_with(
            path,
            BagWriterOptions {
                compression,
                chunk_size: 64 << 10,
            },
        )
        .unwrap();
        let mut ids = std::collections::BTreeMap::new();
        for m in r.messages(MessageFilter::all()).take(messages) {
            let m = m.unwrap();
            let id = *ids
                .entry(m.channel.topic.clone())
                .or_insert_with(|| w.add_topic_like(&m.channel).unwrap());
            // Keep the files small: images and flows cut to their first rows.
            let data = if m.data.len() > 4096 {
                let mut img: defnet_msgs::sensor_msgs::Image = m.decode().unwrap();
                img.height = 2;
                img.data.truncate(2 * img.step as usize);
                img.to_cdr().unwrap()
            } else {
                m.data.clone()
            };
            w.write_cdr(id, m.log_time, m.publish_time, &data).unwrap();
        }
        w.finish().unwrap();
    }
}

#[test]
fn fuzz_cdr_decoding_of_every_message_type() {
    let seeds = fuzz::cdr_seeds(8);
    let mut rng = fuzz::Rng::new(14);
    let mut h = fuzz::Harness::new("cdr");
    for seed in &seeds {
        h.run(seed, fuzz::decode_everything);
        for _ in 0..120 {
            let m = fuzz::mutate(&mut rng, seed, None);
            h.run(&m, fuzz::decode_everything);
        }
    }
    for path in regressions("cdr") {
        h.run(&std::fs::read(&path).unwrap(), fuzz::decode_everything);
    }
    h.report();
}

/// Inputs kept from earlier fuzzing under `tests/regressions/<kind>/`.
fn regressions(kind: &str) -> Vec<std::path::PathBuf> {
    let dir = repo().join("tests/regressions").join(kind);
    let mut v: Vec<_> = std::fs::read_dir(&dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn fuzz_the_bag_reader_and_bag_info_on_mutated_bags() {
    use defnet_bag::Compression;
    let dir = tempfile::tempdir().unwrap();
    let mut seeds = Vec::new();
    for (name, c) in [
        ("zstd.mcap", Compression::Zstd),
        ("none.mcap", Compression::None),
        ("lz4.mcap", Compression::Lz4),
    ] {
        let p = dir.path().join(name);
        fuzz::small_bag(&p, 60, c);
        seeds.push(std::fs::read(&p).unwrap());
    }
    let un = dir.path().join("unchunked.mcap");
    unchunked_bag(&un, 20, 300);
    seeds.push(std::fs::read(&un).unwrap());
    let mut rng = fuzz::Rng::new(1414);
    let mut h = fuzz::Harness::new("bag");
    let target = dir.path().join("mutant.mcap");
    let run = |h: &mut fuzz::Harness, bytes: &[u8]| {
        h.run(bytes, |b| {
            std::fs::write(&target, b).unwrap();
            fuzz::read_bag(&target);
        })
    };
    for seed in &seeds {
        let n = seed.len();
        for i in 0..250 {
            // Head (header, first records), tail (summary, footer) or anywhere.
            let focus = match i % 3 {
                0 => Some(0..4096.min(n)),
                1 => Some(n.saturating_sub(4096)..n),
                _ => None,
            };
            let m = fuzz::mutate(&mut rng, seed, focus);
            run(&mut h, &m);
        }
    }
    // The bundled bag itself, a few times (6 MB each).
    let sample = std::fs::read(repo().join("bags/sample/sample_0.mcap")).unwrap();
    for _ in 0..10 {
        let n = sample.len();
        let m = fuzz::mutate(&mut rng, &sample, Some(n.saturating_sub(8192)..n));
        run(&mut h, &m);
    }
    for path in regressions("bag") {
        run(&mut h, &std::fs::read(&path).unwrap());
    }
    h.report();
    print_peak_rss("after the bag fuzz");
}

#[test]
fn fuzz_params_parsing() {
    use defnet_node::pipeline::params::{NodeParams, ScaleParam};
    let mut seeds: Vec<String> = ["live", "replay", "ci"]
        .iter()
        .map(|n| std::fs::read_to_string(repo().join(format!("launch-configs/{n}.yaml"))).unwrap())
        .collect();
    seeds.push(
        "/**:\n  ros__parameters:\n    qos.depth: 3\n    limits.max_chunk_bytes: 4096\n".into(),
    );
    // Values most likely to break arithmetic on parameters.
    let extremes = [
        "0",
        "-1",
        "1e308",
        "-1e308",
        ".nan",
        ".inf",
        "-.inf",
        "1e-300",
        "18446744073709551616",
        "9223372036854775807",
        "\"\"",
        "[]",
        "{}",
        "~",
        "[0]",
        "[1000000]",
        "true",
        "x.y",
    ];
    let mut rng = fuzz::Rng::new(7);
    let mut h = fuzz::Harness::new("params");
    let check = |b: &[u8]| {
        let Ok(text) = std::str::from_utf8(b) else {
            return;
        };
        if let Ok(p) = NodeParams::from_yaml(text) {
            // Whatever parses, validates, and the node's arithmetic on it stays in range.
            p.validate().unwrap();
            let _ = std::time::Duration::from_secs_f64(p.diagnostics_period_s);
            let _ = (p.sync_tolerance_ms * 1e6) as i64;
            assert!(((p.diagnostics_period_s * 1e9) as u64) > 0);
            assert!(p.camera_height_m.is_finite() || p.scale_mode != ScaleParam::CameraHeight);
        }
    };
    for seed in &seeds {
        for _ in 0..400 {
            let m = fuzz::mutate(&mut rng, seed.as_bytes(), None);
            h.run(&m, check);
        }
        // Structured: one value replaced by an extreme.
        let lines: Vec<&str> = seed.lines().collect();
        for _ in 0..300 {
            let i = rng.below(lines.len());
            let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            if let Some((k, _)) = l[i].split_once(':') {
                l[i] = format!("{k}: {}", extremes[rng.below(extremes.len())]);
            }
            h.run(l.join("\n").as_bytes(), check);
        }
    }
    for path in regressions("params") {
        h.run(&std::fs::read(&path).unwrap(), check);
    }
    h.report();
}

fn print_peak_rss(when: &str) {
    // SAFETY: plain FFI call on a zeroed rusage.
    let kib = unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        libc::getrusage(libc::RUSAGE_SELF, &mut usage);
        usage.ru_maxrss
    };
    println!(
        "peak RSS of the test process {when}: {:.1} MiB",
        kib as f64 / 1024.0
    );
    assert!(kib < 2 << 20, "{kib} KiB");
}

#[test]
fn messages_held_for_ordering_stay_within_the_chunk_budget() {
    use defnet_bag::{BagWriter, BagWriterOptions, QosProfile};
    // 100 messages of 10 KB, all logged at the same time: no chunk start ever passes them,
    // so before they were all held until the end of the file.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("same_time.mcap");
    let mut w = BagWriter::create_with(
        &path,
        BagWriterOptions {
            chunk_size: 16 << 10,
            ..Default::default()
        },
    )
    .unwrap();
    let t = w
        .add_topic(
            topics::IMAGE,
            &defnet_msgs::sensor_msgs::IMAGE,
            QosProfile::sensor_data(),
        )
        .unwrap();
    for i in 0..100 {
        w.write(t, 5, &rgb(60, 56, i)).unwrap();
    }
    w.finish().unwrap();
    let limits = ReaderLimits {
        max_chunk_bytes: 64 << 10,
    };
    let reader = BagReader::open(&path).unwrap().with_limits(limits);
    let mut messages = reader.messages(MessageFilter::all());
    let (mut n, mut peak) = (0, 0);
    while let Some(m) = messages.next() {
        m.unwrap();
        n += 1;
        peak = peak.max(messages.buffered().1);
    }
    assert_eq!(n, 100);
    // The budget plus at most one chunk's messages.
    assert!(peak <= (64 << 10) + (32 << 10), "{peak} bytes buffered");
}
