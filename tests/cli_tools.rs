//! The command line's bag tools against independent readers: `defnet bag info` (against
//! rosbags' counts), `defnet synth` (the bundled sample is what its command regenerates),
//! `defnet flow` (against the exact flow and Python's cv2) and `defnet bag contact-sheet`;
//! and `defnet weights` on a copy of the shipped set.

mod common;

use common::{defnet, read_all, rosbag_tool, run_ok};
use defnet_msgs::topics;
use serde_json::Value;
use std::path::Path;

#[test]
fn bag_info_cli_matches_rosbags_counts_and_reports_damage() {
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("drive");
    let params = defnet_synth::SynthParams {
        frames: 5,
        width: 64,
        height: 32,
        ..Default::default()
    };
    defnet_synth::write_sequence(&params, 1, &folder, || {}).unwrap();
    let out = defnet()
        .args(["bag", "info"])
        .arg(&folder)
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("Messages:          30\n"), "{text}");
    assert!(text.contains("Duration:          0.400000000s\n"), "{text}");
    assert!(text.contains("Topic: /camera/image_raw | Type: sensor_msgs/msg/Image | Count: 5 | Serialization Format: cdr"), "{text}");
    assert!(text.contains("Compression:       zstd"), "{text}");
    let report = rosbag_tool(&["summary", "--bag", folder.to_str().unwrap()]);
    for (topic, count) in report["rosbags"].as_object().unwrap() {
        let line = format!(
            "Topic: {topic} | Type: {} | Count: {count} |",
            report["types"][topic].as_str().unwrap()
        );
        assert!(text.contains(&line), "{line} missing in\n{text}");
    }
    assert_eq!(report["rosbags"].as_object().unwrap().len(), 6);

    let file = folder.join("drive_0.mcap");
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = defnet().args(["bag", "info"]).arg(&cut).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("cut.mcap") && err.contains("corrupt or truncated"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bundled_sample_bag_is_what_its_command_regenerates() {
    // The command is stated once, in bags/README.md; run it with the output redirected.
    let readme = std::fs::read_to_string(common::repo().join("bags/README.md")).unwrap();
    let line = readme
        .lines()
        .find(|l| l.trim_start().starts_with("defnet synth "))
        .expect("command in bags/README.md");
    let mut args: Vec<String> = line.split_whitespace().skip(1).map(String::from).collect();
    let out_at = args.iter().position(|a| a == "--out").expect("--out") + 1;
    assert_eq!(args[out_at], "bags/sample");
    let dir = tempfile::tempdir().unwrap();
    let fresh = dir.path().join("sample");
    args[out_at] = fresh.to_string_lossy().into_owned();
    run_ok(defnet().args(&args));
    let bundled = read_all(&common::repo().join("bags/sample"));
    let regenerated = read_all(&fresh);
    assert_eq!(bundled.len(), regenerated.len());
    assert!(bundled.len() >= 100);
    for (a, b) in bundled.iter().zip(&regenerated) {
        assert_eq!(
            (a.log_time, &a.channel.topic, &a.data),
            (b.log_time, &b.channel.topic, &b.data)
        );
    }
}

// ---------------------------------------------------------------------------------------------
// `defnet flow`: a camera-only bag gains a flow topic.

/// (stamp, values) of every 32FC2 / mono8 message on `topic`.
fn images_of(bag: &Path, topic: &str) -> Vec<(i64, defnet_msgs::sensor_msgs::Image)> {
    read_all(bag)
        .into_iter()
        .filter(|m| m.channel.topic == topic)
        .map(|m| {
            let i: defnet_msgs::sensor_msgs::Image = m.decode().unwrap();
            (i.header.stamp.as_nanos(), i)
        })
        .collect()
}

#[test]
fn defnet_flow_adds_flow_close_to_the_exact_flow_that_independent_readers_read() {
    use defnet_msgs::image::Encoding;
    let sample = common::repo().join("bags/sample");
    let dir = tempfile::tempdir().unwrap();
    let camera_only = dir.path().join("camera_only.mcap");
    common::copy_without(&sample, &camera_only, &[topics::FLOW]);
    let out = dir.path().join("with_flow.mcap");
    let o = run_ok(
        defnet()
            .arg("flow")
            .arg(&camera_only)
            .arg("--out")
            .arg(&out),
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("70 images: 69 flow fields"), "{stdout}");

    // End-point error on pixels visible in the next frame, against the renderer's exact
    // flow: DIS medium measured 0.73 px at this size on held-out drives (README); zero flow
    // is 1.3 px. The bound leaves room for this one short drive.
    let exact: std::collections::BTreeMap<i64, _> =
        images_of(&sample, topics::FLOW).into_iter().collect();
    let occlusion: std::collections::BTreeMap<i64, _> = images_of(&sample, topics::FLOW_OCCLUSION)
        .into_iter()
        .collect();
    let (mut est, mut zero, mut n) = (0.0, 0.0, 0);
    for (stamp, f) in images_of(&out, topics::FLOW) {
        let truth = exact[&stamp].to_f32(Encoding::F32C2).unwrap();
        let visible: Vec<bool> = occlusion[&stamp].data.iter().map(|&o| o == 0).collect();
        let e = f.to_f32(Encoding::F32C2).unwrap();
        est += defnet_flow::end_point_error(&e, &truth, Some(&visible)).unwrap();
        zero +=
            defnet_flow::end_point_error(&vec![0.0; truth.len()], &truth, Some(&visible)).unwrap();
        n += 1;
    }
    assert_eq!(n, 69);
    let (est, zero) = (est / n as f64, zero / n as f64);
    assert!(
        est < 1.0 && est < 0.75 * zero,
        "EPE {est:.3} px, zero flow {zero:.3} px"
    );

    let r = rosbag_tool(&["summary", "--bag", out.to_str().unwrap()]);
    for (topic, n) in [(topics::FLOW, 69), (topics::IMAGE, 70), (topics::TF, 70)] {
        assert_eq!(r["rosbags"][topic], n, "{r}");
        assert_eq!(r["mcap_ros2"][topic], n, "{r}");
    }
    assert_eq!(r["types"][topics::FLOW], "sensor_msgs/msg/Image");
}

#[test]
fn defnet_flow_of_a_bag_without_images_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let no_images = dir.path().join("tf_only.mcap");
    let sample = common::repo().join("bags/sample");
    let all: Vec<String> = read_all(&sample)
        .iter()
        .map(|m| m.channel.topic.clone())
        .filter(|t| t != topics::TF)
        .collect();
    let drop: Vec<&str> = all.iter().map(String::as_str).collect();
    common::copy_without(&sample, &no_images, &drop);
    let o = defnet()
        .arg("flow")
        .arg(&no_images)
        .arg("--out")
        .arg(dir.path().join("out.mcap"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("has no messages on /camera/image_raw") && stderr.contains("no images"),
        "{stderr}"
    );
}

#[test]
fn builtin_dis_is_as_accurate_as_pythons_cv2_on_the_same_image_pairs() {
    // Independent implementation: OpenCV 5.1's Python wheel against our Rust binding of
    // Debian's OpenCV 4.6, scored by two separate scripts on identical images.
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("ours.json");
    run_ok(
        defnet()
            .args([
                "bench",
                "flow",
                "--sizes",
                "128x64",
                "--presets",
                "fast,medium",
            ])
            .args([
                "--working-widths",
                "0",
                "--scenes",
                "2",
                "--pairs",
                "3",
                "--dump",
            ])
            .arg(dir.path())
            .arg("--json")
            .arg(&json),
    );
    let ours: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let py = std::process::Command::new(common::python())
        .arg(common::repo().join("tests/interop/cv2_dis.py"))
        .arg(dir.path().join("pairs_128x64.bin"))
        .args([
            "--presets",
            "fast,medium",
            "--working-widths",
            "0",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let theirs: Vec<Value> = serde_json::from_slice(&py.stdout).unwrap();
    let epe = |rows: &[Value], method: &str| {
        rows.iter()
            .find(|r| r["method"].as_str().unwrap().contains(method))
            .unwrap_or_else(|| panic!("{method} in {rows:?}"))["epe_visible"]
            .as_f64()
            .unwrap()
    };
    let zero = epe(&ours, "zero");
    for preset in ["dis fast", "dis medium"] {
        let (a, b) = (epe(&ours, preset), epe(&theirs, preset));
        assert!(a < 0.8 * zero, "{preset}: {a} against zero flow {zero}");
        assert!(a <= 1.1 * b + 0.02, "{preset}: ours {a} px, cv2 {b} px");
    }
}

#[test]
fn synth_and_contact_sheet_commands() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("drive");
    run_ok(
        defnet()
            .args([
                "synth", "--width", "64", "--height", "32", "--frames", "5", "--seed", "3", "--out",
            ])
            .arg(&bag),
    );
    let info = defnet().args(["bag", "info"]).arg(&bag).output().unwrap();
    let text = String::from_utf8(info.stdout).unwrap();
    assert!(
        text.contains("Topic: /camera/flow_occlusion | Type: sensor_msgs/msg/Image | Count: 5"),
        "{text}"
    );
    let png = dir.path().join("sheet.png");
    run_ok(
        defnet()
            .args(["bag", "contact-sheet"])
            .arg(&bag)
            .args(["--frames", "3", "--out"])
            .arg(&png),
    );
    let sheet = image::open(&png).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (64 * 3, 32 * 3));
}

#[test]
fn weights_show_and_set_sky_threshold() {
    let dir = tempfile::tempdir().unwrap();
    common::copy_shipped_weights(dir.path());
    let show = |d: Option<&Path>| {
        let mut c = defnet();
        c.args(["weights", "show"]);
        if let Some(d) = d {
            c.arg(d);
        }
        String::from_utf8(run_ok(&mut c).stdout).unwrap()
    };
    let builtin = show(None);
    assert!(
        builtin.contains("| defnet_k5 | 5 | 128x64 | residual | 3 |"),
        "{builtin}"
    );
    assert!(
        builtin.contains("| oracle | 0 | 128x64 | yes | 2.5 |"),
        "{builtin}"
    );
    run_ok(
        defnet()
            .args(["weights", "set-sky-threshold"])
            .arg(dir.path())
            .args(["1.5", "defnet_k5=3.25"]),
    );
    let after = show(Some(dir.path()));
    for row in [
        "| oracle | 0 | 128x64 | yes | 1.5 |",
        "| defnet_k5 | 5 | 128x64 | residual | 3.25 |",
        "| defnet_k10 | 10 | 128x64 | residual | 1.5 |",
    ] {
        assert!(after.contains(row), "{row} in {after}");
    }
    // A name the set lacks is refused before anything is written.
    let before: Vec<Vec<u8>> = ["oracle", "defnet_k5", "defnet_k10"]
        .iter()
        .map(|n| std::fs::read(dir.path().join(format!("{n}.json"))).unwrap())
        .collect();
    let out = defnet()
        .args(["weights", "set-sky-threshold"])
        .arg(dir.path())
        .args(["oracle=9", "defnet_k7=1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no network defnet_k7"), "{err}");
    for (n, b) in ["oracle", "defnet_k5", "defnet_k10"].iter().zip(&before) {
        assert_eq!(
            &std::fs::read(dir.path().join(format!("{n}.json"))).unwrap(),
            b,
            "{n}"
        );
    }
    let out = defnet()
        .args(["weights", "set-sky-threshold"])
        .arg(dir.path())
        .arg("oracle=x")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("[NAME=]LOGIT"));
}

#[test]
fn eval_refuses_a_corridor_that_makes_no_sense() {
    // A kerb above the corridor's 2.5 m ceiling: every point would be road or overhead.
    let out = defnet()
        .args(["eval", "--data"])
        .arg(common::repo().join("bags/sample"))
        .args(["--min-obstacle-height", "3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("heights ordered"), "{err}");
}

#[test]
fn bench_model_times_weight_sets_with_and_without_mirror_averaging() {
    let mirror = common::repo().join("models/mirror");
    let out = run_ok(defnet().args([
        "bench",
        "model",
        "--weights",
        &format!("builtin,{}", mirror.display()),
        "--mirror-tta",
        "--horizons",
        "5",
        "--iters",
        "2",
        "--threads",
        "1",
    ]));
    let table = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<Vec<&str>> = table
        .lines()
        .skip(2)
        .map(|l| l.split('|').map(str::trim).collect())
        .collect();
    // Each set at its own size, without and with mirror averaging, on the CPU at least.
    let cpu: Vec<(&str, &str, &str)> = rows
        .iter()
        .filter(|r| r[2] == "Cpu")
        .map(|r| (r[1], r[5], r[7]))
        .collect();
    let mirror = mirror.display().to_string();
    assert_eq!(
        cpu,
        [
            ("builtin", "64x128", "off"),
            ("builtin", "64x128", "on"),
            (mirror.as_str(), "64x128", "off"),
            (mirror.as_str(), "64x128", "on"),
        ],
        "{table}"
    );
    for r in &rows {
        let ms: f64 = r[8].parse().unwrap_or(f64::NAN);
        assert!(ms > 0.0 && ms.is_finite(), "{table}");
    }
    // A folder without weights is a clear error naming it.
    let o = defnet()
        .args([
            "bench",
            "model",
            "--weights",
            "/nonexistent/set",
            "--iters",
            "1",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("/nonexistent/set"),
        "{err}"
    );
}
