//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

/// Root of the repository.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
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

/// The `defnet` binary built for this test run.
pub fn defnet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_defnet"))
}
