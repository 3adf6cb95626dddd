//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

/// Root of the repository (the workspace's folder, above every crate's).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .find(|d| d.join("Cargo.lock").exists())
        .expect("the workspace root holds Cargo.lock")
        .to_path_buf()
}

/// The project's Python (installed by `.ci/setup`); the test tools are independent
/// implementations the project is checked against, so their absence is a failure, not a skip.
pub fn python() -> PathBuf {
    let p = repo().join(".deps/venv/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run .ci/setup first",
        p.display()
    );
    p
}

/// Runs `tests/interop/rosbag_tool.py` and returns its JSON report; panics with its output
/// when it fails.
pub fn rosbag_tool(args: &[&str]) -> serde_json::Value {
    let out = Command::new(python())
        .arg(repo().join("tests/interop/rosbag_tool.py"))
        .args(args)
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "rosbag_tool {args:?} failed\nstdout: {stdout}\nstderr: {stderr}"
    );
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("bad report {stdout}: {e}"))
}

/// The `defnet` binary built for this test run (only the `defnet` package's tests have it).
pub fn defnet() -> Command {
    match option_env!("CARGO_BIN_EXE_defnet") {
        Some(bin) => Command::new(bin),
        None => panic!("only the defnet package's tests have the binary"),
    }
}

/// Copies the shipped set's networks (`models/`: the Oracle and both forecasters, weights
/// and configs) into `to`, which must exist: a user's own copy of the built-in weights.
pub fn copy_shipped_weights(to: &std::path::Path) {
    for name in ["oracle", "defnet_k5", "defnet_k10"] {
        for ext in ["safetensors", "json"] {
            let f = format!("{name}.{ext}");
            std::fs::copy(repo().join("models").join(&f), to.join(&f)).unwrap();
        }
    }
}

/// Every message of a bag, in log-time order; panics on any error.
pub fn read_all(path: &std::path::Path) -> Vec<defnet_bag::BagMessage> {
    defnet_bag::BagReader::open(path)
        .unwrap()
        .messages(defnet_bag::MessageFilter::all())
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

/// Runs `cmd` to completion and fails the test with its stderr unless it succeeded.
pub fn run_ok(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().expect("run command");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A network namespace holding only `lo` (up, multicast on), so DDS traffic cannot leave
/// loopback whatever the peers do. Deleted on drop. Needs root, as in CI.
pub struct NetNs {
    pub name: String,
}

impl NetNs {
    pub fn new(tag: &str) -> Self {
        let name = format!("defnet-{tag}-{}", std::process::id());
        let ip = |args: &[&str]| {
            let o = Command::new("ip")
                .args(args)
                .output()
                .expect("run ip (iproute2)");
            assert!(
                o.status.success(),
                "ip {args:?}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        };
        let _ = Command::new("ip").args(["netns", "del", &name]).output();
        remove_stale_namespaces();
        ip(&["netns", "add", &name]);
        let ns = NetNs { name };
        ip(&["netns", "exec", &ns.name, "ip", "link", "set", "lo", "up"]);
        ip(&[
            "netns",
            "exec",
            &ns.name,
            "ip",
            "link",
            "set",
            "lo",
            "multicast",
            "on",
        ]);
        ip(&[
            "netns",
            "exec",
            &ns.name,
            "ip",
            "route",
            "add",
            "224.0.0.0/4",
            "dev",
            "lo",
        ]);
        // Nothing but loopback may exist in it.
        let o = Command::new("ip")
            .args(["netns", "exec", &ns.name, "ip", "-o", "link"])
            .output()
            .unwrap();
        let links = String::from_utf8_lossy(&o.stdout).to_string();
        assert_eq!(links.lines().count(), 1, "{links}");
        assert!(links.contains(": lo:"), "{links}");
        ns
    }

    /// A command that runs `program` inside the namespace.
    pub fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(program);
        c
    }
}

/// Deletes the namespaces a killed test run left behind (its `Drop` never ran): ours are
/// named `defnet-TAG-PID`, and one whose process is gone and that holds no process is stale.
fn remove_stale_namespaces() {
    let Ok(o) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&o.stdout).lines() {
        let Some(name) = line.split_whitespace().next() else {
            continue;
        };
        let Some(pid) = name
            .strip_prefix("defnet-")
            .and_then(|rest| rest.rsplit_once('-'))
            .and_then(|(_, pid)| pid.parse::<u32>().ok())
        else {
            continue;
        };
        let alive = std::path::Path::new(&format!("/proc/{pid}")).exists();
        let holds = Command::new("ip")
            .args(["netns", "pids", name])
            .output()
            .map(|o| !o.stdout.is_empty())
            .unwrap_or(true);
        if !alive && !holds {
            let _ = Command::new("ip").args(["netns", "del", name]).output();
        }
    }
}

impl Drop for NetNs {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .output();
    }
}

/// Cyclone DDS configuration confined to `lo`, for the Python peer.
pub fn cyclone_uri() -> String {
    "<CycloneDDS><Domain><General><Interfaces><NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces><AllowMulticast>true</AllowMulticast></General></Domain></CycloneDDS>".into()
}

/// Copies `bag` to `out` without the messages of `drop` (e.g. a camera-only recording made
/// from a bag with flow), every other message byte for byte.
pub fn copy_without(bag: &std::path::Path, out: &std::path::Path, drop: &[&str]) {
    use defnet_bag::{BagReader, BagWriter, MessageFilter};
    let r = BagReader::open(bag).unwrap();
    let mut w = BagWriter::create(out).unwrap();
    let mut ids = std::collections::HashMap::new();
    for m in r.messages(MessageFilter::all()) {
        let m = m.unwrap();
        if drop.contains(&m.channel.topic.as_str()) {
            continue;
        }
        let id = *ids
            .entry(m.channel.topic.clone())
            .or_insert_with(|| w.add_topic_like(&m.channel).unwrap());
        w.write_cdr(id, m.log_time, m.publish_time, &m.data)
            .unwrap();
    }
    w.finish().unwrap();
}
