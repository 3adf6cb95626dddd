//! The live node over DDS against an independent ROS 2 peer (Cyclone DDS via its Python
//! binding), with iceoryx2 consumers in other processes, inside a network namespace that
//! holds only `lo`.

mod common;

use common::{cyclone_uri, python, repo, NetNs};
use defnet_msgs::topics;
use defnet_node::replay::compare::{compare, Tolerance};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The tests share iceoryx2 service names and the CPU: one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

const NODE_LOG: &str = "info,rustdds=error,ros2_client=warn,iceoryx2=error";

/// Kills the process on a failing test's unwind, so that a node or probe left over cannot hold
/// iceoryx2 services and DDS ports for the tests after it. (On success the test has already
/// reaped it, and the pid is left alone.)
struct KillOnPanic(u32);

impl Drop for KillOnPanic {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let _ = Command::new("kill")
                .args(["-KILL", &self.0.to_string()])
                .status();
        }
    }
}

/// `launch-configs/ci.yaml` with one `key: value` line set (replaced where ci.yaml has the
/// key, else added; dotted keys work), written into `dir`.
fn ci_params_with(dir: &std::path::Path, line: &str) -> std::path::PathBuf {
    let ci = std::fs::read_to_string(repo().join("launch-configs/ci.yaml")).unwrap();
    let key = line.split(':').next().unwrap().trim();
    let mut replaced = false;
    let mut text: String = ci
        .lines()
        .map(|l| {
            if l.trim_start().starts_with(&format!("{key}:")) {
                replaced = true;
                format!("    {line}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    if !replaced {
        text += &format!("    {line}\n");
    }
    let path = dir.join("params.yaml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Stops the node with SIGINT, checks that it exited cleanly, and returns its log.
fn stop_node(node: &mut Child, log: &std::path::Path) -> String {
    signal(node, "-INT");
    let status = wait_exit(node, Duration::from_secs(20));
    let node_log = std::fs::read_to_string(log).unwrap_or_default();
    assert!(status.success(), "node exit {status:?}\n{node_log}");
    node_log
}

/// The Cyclone peer's JSON report, once it exited cleanly.
fn peer_report(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "peer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("peer report")
}

fn start_node(ns: &NetNs, args: &[&str], log: &std::path::Path) -> Child {
    start_node_with(ns, &repo().join("launch-configs/ci.yaml"), args, log)
}

fn start_node_with(
    ns: &NetNs,
    params: &std::path::Path,
    args: &[&str],
    log: &std::path::Path,
) -> Child {
    ns.command(env!("CARGO_BIN_EXE_defnet"))
        .current_dir(repo())
        .args(["node", "--params", params.to_str().unwrap()])
        .args(args)
        .env("RUST_LOG", NODE_LOG)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("start defnet node")
}

fn peer(ns: &NetNs, args: &[&str]) -> Command {
    let mut c = ns.command(python());
    c.current_dir(repo())
        .arg("tests/interop/cyclone_peer.py")
        .arg("serve")
        .args(["--bag", "bags/sample"])
        .args(args)
        .env("CYCLONEDDS_URI", cyclone_uri());
    c
}

/// Starts `defnet probe` over iceoryx2; its JSON lines arrive on the channel.
fn start_probe(ns: &NetNs, extra: &[&str]) -> (Child, mpsc::Receiver<serde_json::Value>) {
    start_probe_on(ns, "ipc", extra)
}

fn start_probe_on(
    ns: &NetNs,
    source: &str,
    extra: &[&str],
) -> (Child, mpsc::Receiver<serde_json::Value>) {
    let mut child = ns
        .command(env!("CARGO_BIN_EXE_defnet"))
        .current_dir(repo())
        .args(["probe", "--source", source, "--k", "5", "--json"])
        .args(["--params", "launch-configs/ci.yaml"])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start probe");
    let out = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str(&line) {
                if tx.send(v).is_err() {
                    break;
                }
            }
        }
    });
    (child, rx)
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    wait_exit_or_kill(child, limit)
        .unwrap_or_else(|| panic!("process did not exit within {limit:?}"))
}

/// The exit status, or None (and the process killed) after `limit`.
fn wait_exit_or_kill(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return Some(s);
        }
        if t.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn cyclone_peer_exchanges_data_with_the_node_and_iceoryx2_consumers_survive_sigkill() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("dds");
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("recorded.mcap");
    let log = dir.path().join("node.log");
    let params = ci_params_with(dir.path(), "points.enabled: true");
    let mut node = start_node_with(&ns, &params, &["--record", rec.to_str().unwrap()], &log);
    let _kill_node = KillOnPanic(node.id());

    // A consumer that will be killed mid-stream, and one on DDS.
    let (mut probe_a, lines_a) = start_probe(&ns, &[]);
    let _kill_a = KillOnPanic(probe_a.id());
    let (mut probe_dds, lines_dds) =
        start_probe_on(&ns, "dds", &["--count", "3", "--timeout", "60"]);
    let _kill_dds = KillOnPanic(probe_dds.id());
    // The Cyclone peer: 3 malformed images first, then the bundled drive at 5 Hz.
    let peer_out = {
        let mut c = peer(
            &ns,
            &[
                "--rate",
                "5",
                "--wait",
                "30",
                "--linger",
                "4",
                "--bad-cdr",
                "3",
                "--check-points",
            ],
        );
        std::thread::spawn(move || c.output().expect("run cyclone peer"))
    };
    let a: Vec<serde_json::Value> = (0..5)
        .map(|_| {
            lines_a
                .recv_timeout(Duration::from_secs(60))
                .expect("probe A got forecasts")
        })
        .collect();
    signal(&probe_a, "-KILL");
    let _ = probe_a.wait();
    // A new consumer after the SIGKILL: iceoryx2 must clean up and deliver again.
    let (mut probe_b, lines_b) = start_probe(&ns, &["--count", "5", "--timeout", "30"]);
    let _kill_b = KillOnPanic(probe_b.id());
    let b: Vec<serde_json::Value> = (0..5)
        .map(|_| {
            lines_b
                .recv_timeout(Duration::from_secs(30))
                .expect("probe B got forecasts")
        })
        .collect();
    assert!(wait_exit(&mut probe_b, Duration::from_secs(10)).success());
    let d: Vec<serde_json::Value> = (0..3)
        .map(|_| {
            lines_dds
                .recv_timeout(Duration::from_secs(60))
                .expect("DDS probe got forecasts")
        })
        .collect();
    assert!(wait_exit(&mut probe_dds, Duration::from_secs(10)).success());
    assert!(
        d.iter()
            .all(|l| l["k"] == 5 && l["target_stamp_ns"].is_i64()),
        "{d:?}"
    );
    assert!(d.iter().any(|l| l["nearest_m"].is_number()), "{d:?}");

    let out = peer_out.join().unwrap();
    assert!(
        out.status.success(),
        "peer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("peer report");
    let node_log = stop_node(&mut node, &log);

    // Matched both ways before anything was sent, and the whole drive went out.
    for t in ["image", "flow", "camera_info"] {
        assert!(
            report["matched"][t].as_u64() >= Some(1),
            "{}",
            report["matched"]
        );
        assert_eq!(report["sent"][t], 70);
    }
    assert_eq!(report["matched"]["bad_cdr"], true, "{}", report["matched"]);
    let r = &report["received"];
    let diags = r[topics::DIAGNOSTICS].as_array().unwrap();
    let last = &diags.last().expect("diagnostics received")["values"];
    let num = |k: &str| -> i64 {
        last[k]
            .as_str()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{k} in {last}"))
    };
    // The counters add up whatever the machine's load: every frame that reached the node
    // was forecast (both horizons) or counted as skipped by the behind-policy, after the
    // first 9 filled the window; the window never restarted.
    let (frames, skipped) = (num("frames_in"), num("skipped_behind"));
    assert!(frames >= 60, "{last}\n{node_log}");
    assert_eq!(num("forecasts_out"), 2 * (frames - 9 - skipped), "{last}");
    for k in [
        "queue_overflow",
        "out_of_order",
        "time_jump_back",
        "gap_reset",
    ] {
        assert_eq!(num(k), 0, "{k}: {last}\n{node_log}");
    }
    if (frames, skipped) != (70, 0) {
        eprintln!("DDS test under load: {frames} of 70 frames in, {skipped} skipped");
    }
    // The peer received every forecast published (loopback, matched readers), each stamped
    // at its target time.
    let sources: Vec<i64> = report["image_stamps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_i64().unwrap())
        .collect();
    for (topic, k) in [
        (topics::forecast(5).as_str(), 5i64),
        (topics::forecast(10).as_str(), 10),
    ] {
        let f = r[topic].as_array().unwrap();
        assert_eq!(
            f.len() as i64,
            num("forecasts_out") / 2,
            "{topic}\n{node_log}"
        );
        let mut last_src = i64::MIN;
        for (i, m) in f.iter().enumerate() {
            let src = m["source_ns"].as_i64().unwrap();
            assert!(
                sources[9..].contains(&src) && src > last_src,
                "{topic} #{i}"
            );
            last_src = src;
            assert_eq!(m["stamp_ns"].as_i64().unwrap(), src + k * 100_000_000);
            assert_eq!(m["k"].as_i64().unwrap(), k);
            assert_eq!(m["encoding"], "32FC1");
            assert_eq!(m["frame_id"], "camera_optical_frame");
            assert_eq!(m["scale_mode"], 1);
            assert!(m["model_id"]
                .as_str()
                .unwrap()
                .starts_with("defnet-tiny-128x64-"));
            let (lo, hi) = (m["min"].as_f64().unwrap(), m["max"].as_f64().unwrap());
            assert!(lo >= 0.09 && hi <= 100.1 && lo < hi, "{m}");
        }
    }
    assert_eq!(
        r[topics::depth(5).as_str()].as_array().unwrap().len(),
        r[topics::forecast(5).as_str()].as_array().unwrap().len()
    );
    // Every depth image has its camera_info: same stamp and frame, the intrinsics of the
    // 128x64 output (the bag's camera is 128x64 too).
    let stamps = |topic: &str| -> Vec<i64> {
        r[topic]
            .as_array()
            .unwrap_or_else(|| panic!("{topic} in the report"))
            .iter()
            .map(|m| m["stamp_ns"].as_i64().unwrap())
            .collect()
    };
    let depth_stamps = stamps(topics::depth(5).as_str());
    assert!(!depth_stamps.is_empty());
    assert_eq!(stamps(&topics::depth_camera_info(5)), depth_stamps);
    // The default output QoS is RELIABLE: a reliable reader (RViz2's default) matches and
    // receives the same images and camera_infos as the best-effort one, none failed.
    assert_eq!(
        stamps(&format!("{}@reliable", topics::depth(5))),
        depth_stamps
    );
    assert_eq!(
        stamps(&format!("{}@reliable", topics::depth_camera_info(5))),
        depth_stamps
    );
    assert_eq!(num("publish_failed"), 0, "{last}");
    // Point clouds, reliable and best effort, one per depth image: every point lies on the
    // depth image of its stamp (u = fx x / z + cx at a pixel whose depth is z), and every
    // valid pixel (finite, within 80 m) is a point.
    for topic in [
        topics::points(5).as_str(),
        &format!("{}@reliable", topics::points(5)),
    ] {
        assert_eq!(stamps(topic), depth_stamps, "{topic}");
        let clouds = r[topic].as_array().unwrap();
        // The peer checks each cloud once the drive is over, against every depth image
        // and camera_info it received (all of them, asserted above).
        for c in clouds {
            assert!(c["on_depth_image"].is_u64(), "{topic}: {c}");
            assert!(c["points"].as_u64() > Some(100), "{c}");
            assert_eq!(c["on_depth_image"], c["points"], "{c}");
            assert_eq!(c["valid_pixels"], c["points"], "{c}");
            assert_eq!(c["is_dense"], true);
            assert_eq!(c["frame_id"], "camera_optical_frame");
        }
    }
    let bag_info = defnet_node::replay::load_frames(&repo().join("bags/sample"))
        .unwrap()
        .0;
    for ci in r[&topics::depth_camera_info(5)].as_array().unwrap() {
        assert_eq!(ci["frame_id"], "camera_optical_frame");
        assert_eq!(
            (ci["width"].as_u64(), ci["height"].as_u64()),
            (Some(128), Some(64))
        );
        let k: Vec<f64> = ci["k"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for (got, want) in k.iter().zip(bag_info.k) {
            assert!((got - want).abs() < 1e-9, "{k:?} against {:?}", bag_info.k);
        }
    }
    // Diagnostics counted the malformed samples.
    assert_eq!(last["malformed_cdr"], "3", "{last}\n{node_log}");
    assert!(diags
        .iter()
        .any(|d| d["level"] == 1 && d["message"].as_str().unwrap().contains("malformed_cdr")));

    // The iceoryx2 consumers saw consecutive forecasts with obstacle distances.
    for lines in [&a, &b] {
        let seq: Vec<u64> = lines
            .iter()
            .map(|l| l["sequence"].as_u64().unwrap())
            .collect();
        assert!(seq.windows(2).all(|w| w[1] == w[0] + 1), "{seq:?}");
        assert!(lines.iter().all(|l| l["k"] == 5));
        assert!(
            lines.iter().any(|l| l["nearest_m"].is_number()),
            "{lines:?}"
        );
    }
    assert!(b[0]["sequence"].as_u64() > a[4]["sequence"].as_u64());

    // SIGINT finalised the recording, and the live forecasts equal the golden replay's.
    assert_matches_golden(&rec, (frames, skipped), num("forecasts_out") / 2);
    let info = defnet_bag::BagInfo::read(&rec).unwrap().to_string();
    assert!(
        info.contains(&format!(
            "{} | Type: sensor_msgs/msg/Image | Count: 70",
            topics::IMAGE
        )),
        "{info}"
    );
}

/// The forecasts recorded in `rec` equal the golden replay's: all of them when all 70 frames
/// came in and none was skipped, else each one against the golden of its stamp (`published`
/// per horizon).
fn assert_matches_golden(rec: &std::path::Path, (frames, skipped): (i64, i64), published: i64) {
    let golden = repo().join("bags/golden/sample_forecasts.mcap");
    if (frames, skipped) == (70, 0) {
        let c = compare(
            rec,
            &golden,
            &[topics::DEPTH_PREFIX, topics::FORECAST_PREFIX],
            Tolerance::default(),
        )
        .unwrap();
        assert!(c.ok(), "{}", c.text());
    } else {
        let depth = |bag: &std::path::Path| {
            defnet_bag::BagReader::open(bag)
                .unwrap()
                .messages(defnet_bag::MessageFilter::all().topics([topics::depth(5).as_str()]))
                .map(|m| {
                    let img: defnet_msgs::sensor_msgs::Image = m.unwrap().decode().unwrap();
                    let v = img.to_f32(defnet_msgs::Encoding::F32C1).unwrap();
                    (img.header.stamp.as_nanos(), v)
                })
                .collect::<std::collections::BTreeMap<i64, Vec<f32>>>()
        };
        let (got, want) = (depth(rec), depth(&golden));
        assert_eq!(got.len() as i64, published);
        for (stamp, v) in &got {
            let w = want
                .get(stamp)
                .unwrap_or_else(|| panic!("no golden at {stamp}"));
            let t = Tolerance::default();
            assert!(
                v.iter().zip(w).all(|(a, b)| {
                    let (a, b) = (*a as f64, *b as f64);
                    a.is_finite() == b.is_finite()
                        && (!a.is_finite() || (a - b).abs() <= t.abs + t.rel * b.abs())
                }),
                "forecast at {stamp} differs from the golden"
            );
        }
    }
}

/// The last `/diagnostics` values recorded in `bag`.
fn last_diagnostics(bag: &std::path::Path) -> BTreeMap<String, String> {
    let last: defnet_msgs::diagnostic_msgs::DiagnosticArray = defnet_bag::BagReader::open(bag)
        .unwrap()
        .messages(defnet_bag::MessageFilter::all().topics([topics::DIAGNOSTICS]))
        .last()
        .expect("diagnostics recorded")
        .unwrap()
        .decode()
        .unwrap();
    last.status[0]
        .values
        .iter()
        .map(|kv| (kv.key.clone(), kv.value.clone()))
        .collect()
}

#[test]
fn defnet_play_into_the_node_gives_the_replay_forecasts() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("play");
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("recorded.mcap");
    let log = dir.path().join("node.log");
    // On the sim time that `defnet play --clock` publishes.
    let params = ci_params_with(dir.path(), "use_sim_time: true");
    let mut node = start_node_with(&ns, &params, &["--record", rec.to_str().unwrap()], &log);
    let _kill_node = KillOnPanic(node.id());
    // Half the recorded rate (5 Hz, as the Cyclone test) so that this machine keeps up.
    let out = ns
        .command(env!("CARGO_BIN_EXE_defnet"))
        .current_dir(repo())
        .args(["play", "bags/sample", "--params", "launch-configs/ci.yaml"])
        .args(["--rate", "0.5", "--wait", "30", "--clock"])
        .env("RUST_LOG", NODE_LOG)
        .output()
        .expect("run defnet play");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for t in [topics::IMAGE, topics::FLOW, topics::CAMERA_INFO] {
        assert_eq!(summary["published"][t], 70, "{summary}");
    }
    // 14 s of bag time at 40 Hz of wall time and half speed: about 280 clock messages.
    assert!(summary["clock_messages"].as_u64() > Some(200), "{summary}");
    std::thread::sleep(Duration::from_secs(3));
    let node_log = stop_node(&mut node, &log);
    let d = last_diagnostics(&rec);
    let num = |k: &str| -> i64 { d[k].parse().unwrap() };
    let (frames, skipped) = (num("frames_in"), num("skipped_behind"));
    assert!(frames >= 60, "{d:?}\n{node_log}");
    assert_eq!(num("forecasts_out"), 2 * (frames - 9 - skipped), "{d:?}");
    assert_matches_golden(&rec, (frames, skipped), num("forecasts_out") / 2);
    // The node's diagnostics followed play's /clock: stamped within the bag's time.
    let bag = defnet_bag::BagInfo::read(repo().join("bags/sample")).unwrap();
    let diag_stamps: Vec<i64> = defnet_bag::BagReader::open(&rec)
        .unwrap()
        .messages(defnet_bag::MessageFilter::all().topics([topics::DIAGNOSTICS]))
        .map(|m| {
            let a: defnet_msgs::diagnostic_msgs::DiagnosticArray = m.unwrap().decode().unwrap();
            a.header.stamp.as_nanos()
        })
        .collect();
    assert!(diag_stamps.len() >= 4, "{diag_stamps:?}");
    for s in diag_stamps {
        assert!(
            (bag.start_ns as i64..=bag.end_ns as i64 + 1_000_000_000).contains(&s),
            "diagnostics at {s}, the bag runs {}..{}",
            bag.start_ns,
            bag.end_ns
        );
    }
}

#[test]
fn use_sim_time_follows_clock_from_a_cyclone_peer() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("simtime");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let params = ci_params_with(dir.path(), "use_sim_time: true");
    let mut node = start_node_with(&ns, &params, &[], &log);
    let _kill_node = KillOnPanic(node.id());
    // The drive at half its recorded rate, with the bag's time on /clock
    // (rosgraph_msgs/Clock), as `ros2 bag play --clock --rate 0.5` would.
    let out = peer(
        &ns,
        &["--rate", "5", "--wait", "30", "--linger", "3", "--clock"],
    )
    .output()
    .expect("run cyclone peer");
    stop_node(&mut node, &log);
    let report = peer_report(&out);
    let images: Vec<i64> = report["image_stamps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_i64().unwrap())
        .collect();
    let (first, last) = (images[0], *images.last().unwrap());
    let diags = report["received"][topics::DIAGNOSTICS].as_array().unwrap();
    // Every report is stamped in the bag's time (the clock ran from 10 s before the first
    // frame), none in wall time nor at 0.
    let stamps: Vec<i64> = diags
        .iter()
        .map(|d| d["stamp_ns"].as_i64().unwrap())
        .collect();
    assert!(stamps.len() >= 5, "{stamps:?}");
    for s in &stamps {
        assert!(
            (first - 10_000_000_000..=last + 1_000_000_000).contains(s),
            "diagnostics at {s}, the bag runs {first}..{last}"
        );
    }
    // Reports come once per second of sim time: the 7 s drive at half speed (14 s of wall
    // time) gives about 7 of them, not 14, and the input rate is the bag's 10 Hz per sim
    // second although frames came at 5 Hz of wall time.
    let during: Vec<&serde_json::Value> = diags
        .iter()
        .filter(|d| {
            let s = d["stamp_ns"].as_i64().unwrap();
            s > first + 1_500_000_000 && s <= last
        })
        .collect();
    assert!((4..=8).contains(&during.len()), "{during:?}");
    let mut rates: Vec<f64> = during
        .iter()
        .map(|d| {
            d["values"]["input_rate_hz"]
                .as_str()
                .unwrap()
                .parse()
                .unwrap()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    let median = rates[rates.len() / 2];
    assert!(
        (7.0..=13.0).contains(&median),
        "input rates per sim second {rates:?}"
    );
}

#[test]
fn a_dev_shm_too_small_for_iceoryx2_is_a_clear_error_and_dds_goes_on() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("shm");
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("recorded.mcap");
    let log = dir.path().join("node.log");
    // A private mount namespace with a 64 KiB /dev/shm (Docker's default is 64 MiB, which
    // camera-size outputs exceed the same way). tmpfs hands out pages lazily: without the
    // node's check the first write past the space killed it with SIGBUS.
    let script = "mount -t tmpfs -o size=64k tmpfs /dev/shm && exec \"$0\" \"$@\"";
    let mut node = ns
        .command("unshare")
        .current_dir(repo())
        .args(["-m", "sh", "-c", script, env!("CARGO_BIN_EXE_defnet")])
        .args(["node", "--params", "launch-configs/ci.yaml"])
        .args(["--record", rec.to_str().unwrap()])
        .env("RUST_LOG", NODE_LOG)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("start defnet node");
    let _kill_node = KillOnPanic(node.id());
    let out = ns
        .command(env!("CARGO_BIN_EXE_defnet"))
        .current_dir(repo())
        .args(["play", "bags/sample", "--params", "launch-configs/ci.yaml"])
        .args(["--rate", "0.5", "--wait", "30"])
        .env("RUST_LOG", NODE_LOG)
        .output()
        .expect("run defnet play");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::thread::sleep(Duration::from_secs(2));
    let node_log = stop_node(&mut node, &log);
    // One error per horizon, naming /dev/shm and what to do; nothing more about it.
    let errors: Vec<&str> = node_log
        .lines()
        .filter(|l| l.contains("/dev/shm"))
        .collect();
    assert_eq!(errors.len(), 2, "{node_log}");
    for e in &errors {
        assert!(
            e.contains("ERROR") && e.contains("--shm-size") && e.contains("over DDS only"),
            "{e}"
        );
    }
    // DDS and the recording carried every forecast.
    let d = last_diagnostics(&rec);
    let num = |k: &str| -> i64 { d[k].parse().unwrap() };
    let (frames, skipped) = (num("frames_in"), num("skipped_behind"));
    assert!(frames >= 60, "{d:?}");
    assert_matches_golden(&rec, (frames, skipped), num("forecasts_out") / 2);
}

#[test]
fn camera_size_images_cross_dds_both_ways() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("camsize");
    let dir = tempfile::tempdir().unwrap();
    // KITTI's size: 1.4 MB per image and 3.7 MB per flow in, 1.9 MB per depth image and per
    // DepthForecast out, all fragmented by DDS.
    let bag = dir.path().join("kitti");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_defnet"))
        .args([
            "synth", "--width", "1242", "--height", "375", "--frames", "20",
        ])
        .args(["--seed", "5", "--out", bag.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let params = ci_params_with(dir.path(), "output_resolution: camera");
    let log = dir.path().join("node.log");
    let mut node = start_node_with(&ns, &params, &[], &log);
    let _kill_node = KillOnPanic(node.id());
    // A subscriber of multi-megabyte best-effort samples needs a receive buffer that holds
    // a burst of them: with Cyclone's default, 8 of 31 DepthForecasts were lost at 5 Hz
    // (README); with 8 MB none.
    let uri = cyclone_uri().replace(
        "</General>",
        "</General><Internal><SocketReceiveBufferSize min=\"8MB\"/></Internal>",
    );
    let out = peer(&ns, &["--rate", "5", "--wait", "30", "--linger", "4"])
        .args(["--bag", bag.to_str().unwrap()])
        .env("CYCLONEDDS_URI", uri)
        .output()
        .expect("run cyclone peer");
    stop_node(&mut node, &log);
    let report = peer_report(&out);
    let r = &report["received"];
    let v = &r[topics::DIAGNOSTICS].as_array().unwrap().last().unwrap()["values"];
    let num = |k: &str| -> u64 { v[k].as_str().unwrap().parse().unwrap() };
    // Every frame reached the node, and every output reached the peer at camera size.
    assert_eq!(num("frames_in"), 20, "{v}");
    let published = num("forecasts_out") / 2;
    assert_eq!(published, 20 - 9 - num("skipped_behind"), "{v}");
    for topic in [
        topics::depth(5).as_str(),
        &format!("{}@reliable", topics::depth(5)),
        topics::forecast(5).as_str(),
        topics::forecast(10).as_str(),
    ] {
        let got = r[topic].as_array().unwrap();
        assert_eq!(got.len() as u64, published, "{topic}");
        assert!(
            got.iter().all(|m| m["width"] == 1242 && m["height"] == 375),
            "{topic}"
        );
    }
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

#[test]
fn soak_two_minutes_at_10_hz() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("soak");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let mut node = start_node(&ns, &[], &log);
    let _kill_node = KillOnPanic(node.id());
    let pid = node.id();
    let peer_out = {
        let mut c = peer(
            &ns,
            &[
                "--rate",
                "10",
                "--duration",
                "120",
                "--wait",
                "30",
                "--linger",
                "3",
            ],
        );
        std::thread::spawn(move || c.output().expect("run cyclone peer"))
    };
    let start = Instant::now();
    let mut rss = Vec::new();
    while !peer_out.is_finished() {
        if let Some(r) = rss_kib(pid) {
            rss.push((start.elapsed().as_secs_f64(), r));
        }
        std::thread::sleep(Duration::from_secs(2));
    }
    let out = peer_out.join().unwrap();
    signal(&node, "-TERM");
    let status = wait_exit(&mut node, Duration::from_secs(20));
    let node_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "{node_log}");
    let report = peer_report(&out);
    let sent = report["sent"]["image"].as_u64().unwrap();
    assert!(sent >= 1190, "a 2-minute drive at 10 Hz: {sent}");

    // Memory is flat: after the first 30 s (warm-up, DDS and allocator pools) the RSS floor
    // (the lowest sample of the last 30 s) grows by less than 16 MiB, so nothing accumulates;
    // transient peaks (a model that falls behind fills its bounded queue, up to `max_queue`
    // frames, then drains it) stay within 48 MiB.
    let warm: Vec<u64> = rss
        .iter()
        .filter(|(t, _)| *t >= 30.0)
        .map(|(_, r)| *r)
        .collect();
    assert!(warm.len() > 20, "{rss:?}");
    let (first, peak) = (warm[0], *warm.iter().max().unwrap());
    eprintln!(
        "soak: {sent} frames, RSS at 30 s {:.1} MiB, peak after {:.1} MiB",
        first as f64 / 1024.0,
        peak as f64 / 1024.0
    );
    let floor = rss
        .iter()
        .filter(|(t, _)| *t >= rss.last().map_or(0.0, |l| l.0) - 30.0)
        .map(|(_, r)| *r)
        .min()
        .unwrap_or(u64::MAX);
    eprintln!(
        "soak: RSS floor of the last 30 s {:.1} MiB",
        floor as f64 / 1024.0
    );
    assert!(floor < first + 16 * 1024, "RSS grew: {rss:?}");
    assert!(peak < first + 48 * 1024, "RSS peaked: {rss:?}");

    // No forecast lost beyond the policy: every frame after the first window is forecast or
    // counted as skipped (the model fell behind), nothing else is dropped, and DDS delivered
    // what the node published.
    let diags = report["received"][topics::DIAGNOSTICS].as_array().unwrap();
    let v = &diags.last().unwrap()["values"];
    let num = |k: &str| v[k].as_str().unwrap().parse::<u64>().unwrap();
    assert_eq!(num("frames_in"), sent, "{v}");
    let skipped = num("skipped_behind");
    assert_eq!(num("forecasts_out"), 2 * (sent - 9 - skipped), "{v}");
    for k in [
        "queue_overflow",
        "publish_failed",
        "malformed_cdr",
        "unpaired",
        "gap_reset",
        "time_jump_back",
    ] {
        assert_eq!(num(k), 0, "{k}: {v}");
    }
    let published = num("forecasts_out") / 2;
    // Best-effort readers of reliable writers (the forecast, which would have grown the
    // writer's memory without its resource limits) and a reliable reader of the depth.
    for topic in [
        topics::forecast(5).as_str(),
        &format!("{}@reliable", topics::depth(5)),
    ] {
        let got = report["received"][topic].as_array().unwrap().len() as u64;
        assert!(
            got * 100 >= published * 99,
            "{topic}: DDS delivered {got} of {published}"
        );
    }
    eprintln!(
        "soak: {skipped} frames skipped by the behind-policy, {published} k5 forecasts published"
    );
}

/// `defnet security create-keystore KS --enclave E... [--days D]`, checked.
fn create_keystore(ks: &std::path::Path, enclaves: &[&str], days: Option<u32>) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_defnet"));
    c.args(["security", "create-keystore"]).arg(ks);
    for e in enclaves {
        c.args(["--enclave", e]);
    }
    if let Some(d) = days {
        c.args(["--days", &d.to_string()]);
    }
    let made = c.output().unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
}

/// Starts `defnet node` with `params` (and `env`), which must fail at start; its stderr.
fn refused_start(ns: &NetNs, params: &std::path::Path, env: &[(&str, &std::path::Path)]) -> String {
    let mut c = ns.command(env!("CARGO_BIN_EXE_defnet"));
    c.args([
        "node",
        "--params",
        params.to_str().unwrap(),
        "--duration",
        "5",
    ]);
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "the node started: {err}");
    err
}

#[test]
fn secured_play_node_and_probe_talk_while_an_unsecured_cyclone_peer_gets_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = NetNs::new("sros2");
    let dir = tempfile::tempdir().unwrap();
    let ks = dir.path().join("keystore");
    create_keystore(&ks, &["/defnet", "/play", "/probe"], None);
    let params = ci_params_with(
        dir.path(),
        &format!("security: {{enabled: true, keystore: {}}}", ks.display()),
    );
    let (rec, log) = (dir.path().join("rec.mcap"), dir.path().join("node.log"));
    let mut node = start_node_with(&ns, &params, &["--record", rec.to_str().unwrap()], &log);
    let _kill_node = KillOnPanic(node.id());

    // An unsecured Cyclone DDS peer publishing the bag and listening on every output topic.
    let out = peer(&ns, &["--rate", "10", "--wait", "8", "--linger", "3"])
        .output()
        .expect("run cyclone peer");
    let report = peer_report(&out);
    let m = &report["matched"];
    for w in ["image", "flow", "camera_info"] {
        assert_eq!(m[w], 0, "{w}: {report}");
    }
    assert_eq!(m["data_back"], false, "{report}");
    for (topic, n) in m["outputs"].as_object().unwrap() {
        assert_eq!(n, 0, "{topic}: {report}");
    }
    assert_eq!(report["sent"]["image"], 70, "{report}");
    for (topic, msgs) in report["received"].as_object().unwrap() {
        assert_eq!(
            msgs.as_array().map_or(0, |a| a.len()),
            0,
            "{topic}: {report}"
        );
    }

    // Secured play (its own enclave) feeds the node; a secured probe reads its forecasts. A
    // probe with a complete keystore of another CA starts, fails the handshake and gets none.
    let other = dir.path().join("other");
    create_keystore(&other, &["/defnet"], None);
    let stranger = ns
        .command(env!("CARGO_BIN_EXE_defnet"))
        .args([
            "probe", "--source", "dds", "--k", "5", "--json", "--count", "1",
        ])
        .args(["--timeout", "60", "--params", params.to_str().unwrap()])
        .env("ROS_SECURITY_KEYSTORE", &other)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.path().join("stranger.log")).unwrap())
        .spawn()
        .unwrap();
    let _kill_stranger = KillOnPanic(stranger.id());
    // One exchange: a secured probe waiting for 5 forecasts while a secured play feeds the
    // node; (the probe's exit, its output, its log).
    let exchange = |attempt: usize| {
        let probe_log = dir.path().join(format!("probe{attempt}.log"));
        let mut probe = ns
            .command(env!("CARGO_BIN_EXE_defnet"))
            .args([
                "probe", "--source", "dds", "--k", "5", "--json", "--count", "5",
            ])
            .args(["--timeout", "90", "--params", params.to_str().unwrap()])
            .env("ROS_SECURITY_ENCLAVE_OVERRIDE", "/probe")
            .stdout(Stdio::piped())
            // A file, not a pipe: RustDDS logs every refused packet, and an unread pipe that
            // fills up blocks the probe.
            .stderr(std::fs::File::create(&probe_log).unwrap())
            .spawn()
            .unwrap();
        let _kill_probe = KillOnPanic(probe.id());
        let played = ns
            .command(env!("CARGO_BIN_EXE_defnet"))
            .current_dir(repo())
            .args(["play", "bags/sample", "--params", params.to_str().unwrap()])
            .args(["--rate", "0.5", "--wait", "30"])
            .env("ROS_SECURITY_ENCLAVE_OVERRIDE", "/play")
            .output()
            .unwrap();
        assert!(
            played.status.success(),
            "{}",
            String::from_utf8_lossy(&played.stderr)
        );
        let status = wait_exit_or_kill(&mut probe, Duration::from_secs(90));
        let mut s = String::new();
        probe.stdout.take().unwrap().read_to_string(&mut s).unwrap();
        (status, s, probe_log)
    };
    let complete = |p: &(Option<std::process::ExitStatus>, String, std::path::PathBuf)| {
        p.0.is_some_and(|s| s.success()) && p.1.lines().count() == 5
    };
    let tail = |path: &std::path::Path| {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().filter(|l| !l.contains("INFO")).collect();
        lines[lines.len().saturating_sub(20)..].join("\n")
    };
    let mut probed = exchange(1);
    let mut plays = 1;
    if !complete(&probed) {
        // A secured handshake of RustDDS 0.15.1 can end with no data flowing between two
        // participants: their endpoints match and nothing is ever delivered (once in CI, 2 of
        // 17 runs here; see README, "DDS Security"). New participants get a new handshake.
        eprintln!(
            "secured probe printed {} of 5 forecasts; a new probe and play once more\nnode \
             log:\n{}\nprobe log:\n{}",
            probed.1.lines().count(),
            tail(&log),
            tail(&probed.2)
        );
        probed = exchange(2);
        plays = 2;
    }
    if !complete(&probed) {
        // Say which hop broke: the node's own count of frames in and forecasts out.
        let node_log = stop_node(&mut node, &log);
        let counts = last_diagnostics(&rec);
        panic!(
            "probe {:?} printed {} of 5 forecasts:\n{}\nnode: frames_in {:?}, forecasts_out \
             {:?}\nnode log:\n{}\nits last errors:\n{}\nprobe log:\n{}",
            probed.0,
            probed.1.lines().count(),
            probed.1,
            counts.get("frames_in"),
            counts.get("forecasts_out"),
            node_log
                .lines()
                .filter(|l| !l.contains("rustdds"))
                .collect::<Vec<_>>()
                .join("\n"),
            tail(&log),
            tail(&probed.2)
        );
    }
    let stranger = stranger.wait_with_output().unwrap();
    assert_eq!(
        String::from_utf8_lossy(&stranger.stdout).lines().count(),
        0,
        "a probe of another CA got forecasts"
    );
    let node_log = stop_node(&mut node, &log);
    assert!(node_log.contains("DDS security on"), "{node_log}");
    let d = last_diagnostics(&rec);
    // Only play's frames (70 a play at most): none of the Cyclone peer's 70 reached the node.
    let frames: i64 = d["frames_in"].parse().unwrap();
    assert!((60..=70 * plays).contains(&frames), "{d:?}\n{node_log}");

    // A keystore whose certificate is from another CA, or expired, stops the node at start.
    for f in ["enclaves/defnet/cert.pem", "enclaves/defnet/key.pem"] {
        std::fs::remove_file(ks.join(f)).unwrap();
        std::fs::copy(other.join(f), ks.join(f)).unwrap();
    }
    let err = refused_start(&ns, &params, &[]);
    assert!(err.contains("does not verify against identity CA"), "{err}");
    std::fs::remove_file(ks.join("enclaves/defnet/permissions.p7s")).unwrap();
    let err = refused_start(&ns, &params, &[]);
    assert!(err.contains("enclaves/defnet/permissions.p7s"), "{err}");

    // RustDDS does not check validity dates; the node does, for its own enclave.
    let expired = dir.path().join("expired");
    create_keystore(&expired, &["/defnet"], Some(0));
    std::thread::sleep(Duration::from_millis(1500));
    let err = refused_start(&ns, &params, &[("ROS_SECURITY_KEYSTORE", &expired)]);
    assert!(err.contains("is not valid now"), "{err}");
}
