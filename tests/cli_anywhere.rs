//! `defnet` run as a user runs an installed tool: from a folder of their own, with the bags
//! there, and no checkout. The weights and the default params travel with the binary;
//! relative paths in a params file are taken from that file's folder.

mod common;

use common::{defnet, repo};
use std::path::Path;
use std::process::Command;

/// Copies a folder's plain files (one level) to `to`.
fn copy_folder(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// Runs `cmd` and returns (success, stdout, stderr).
fn run(cmd: &mut Command) -> (bool, String, String) {
    let o = cmd.output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn replay_from_another_folder_takes_the_weights_beside_its_params_file() {
    let tmp = tempfile::tempdir().unwrap();
    let (conf, elsewhere) = (tmp.path().join("conf"), tmp.path().join("elsewhere"));
    std::fs::create_dir_all(&elsewhere).unwrap();
    // A user's copy of the shipped weights, and a params file naming them relatively.
    let weights = conf.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    common::copy_shipped_weights(&weights);
    let ci = std::fs::read_to_string(repo().join("launch-configs/ci.yaml")).unwrap();
    let (weights_line, n) = (
        ci.lines()
            .find(|l| l.trim_start().starts_with("weights:"))
            .unwrap(),
        ci.lines()
            .filter(|l| l.trim_start().starts_with("weights:"))
            .count(),
    );
    assert_eq!(n, 1);
    std::fs::write(
        conf.join("params.yaml"),
        ci.replace(weights_line, "    weights: weights"),
    )
    .unwrap();
    let (ok, stdout, stderr) = run(defnet()
        .current_dir(&elsewhere)
        .arg("replay")
        .arg(repo().join("bags/sample"))
        .args([
            "--params",
            "../conf/params.yaml",
            "--outputs-only",
            "--out",
            "out.mcap",
        ])
        .arg("--compare")
        .arg(repo().join("bags/golden/sample_forecasts.mcap")));
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("replay matches the expected bag"),
        "{stdout}"
    );
    assert!(elsewhere.join("out.mcap").exists());
    assert!(stderr.contains("/elsewhere/../conf/weights"), "{stderr}");

    // A folder that is not there is named as the params file resolved it.
    std::fs::write(
        conf.join("missing.yaml"),
        ci.replace(weights_line, "    weights: nope"),
    )
    .unwrap();
    let (ok, _, stderr) = run(defnet()
        .current_dir(&elsewhere)
        .arg("replay")
        .arg(repo().join("bags/sample"))
        .args(["--params", "../conf/missing.yaml", "--out", "x.mcap"]));
    assert!(!ok);
    assert!(stderr.contains("../conf/nope/oracle.json"), "{stderr}");
}

#[test]
fn an_installed_binary_replays_and_runs_the_node_without_the_checkout() {
    let tmp = tempfile::tempdir().unwrap();
    // What `cargo install` leaves: the binary alone in <root>/bin.
    let bin = tmp.path().join("root/bin/defnet");
    std::fs::create_dir_all(bin.parent().unwrap()).unwrap();
    std::fs::copy(env!("CARGO_BIN_EXE_defnet"), &bin).unwrap();
    let drives = tmp.path().join("drives");
    copy_folder(&repo().join("bags/sample"), &drives.join("sample"));
    copy_folder(&repo().join("bags/golden"), &drives.join("golden"));
    // Nothing of the checkout is reachable by a relative path from here.
    assert!(!drives.join("models").exists() && !drives.join("launch-configs").exists());

    // Replay with the built-in params (launch-configs/replay.yaml) and weights.
    let (ok, stdout, stderr) = run(Command::new(&bin).current_dir(&drives).args([
        "replay",
        "sample",
        "--outputs-only",
        "--out",
        "out.mcap",
        "--compare",
        "golden/sample_forecasts.mcap",
    ]));
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("replay matches the expected bag"),
        "{stdout}"
    );
    assert!(
        stderr.contains("model loaded from the built-in weights"),
        "{stderr}"
    );

    // The node with its built-in params (live.yaml): up over DDS, in a namespace that holds
    // only loopback, for a few seconds without peers.
    let (ok, stdout, stderr) = run(Command::new(&bin)
        .current_dir(&drives)
        .args(["node", "--print-params"]));
    assert!(ok, "{stderr}");
    assert!(stdout.contains("weights: builtin"), "{stdout}");
    let ns = common::NetNs::new("anywhere");
    let (ok, _, stderr) =
        run(ns
            .command(&bin)
            .current_dir(&drives)
            .args(["node", "--duration", "3"]));
    assert!(ok, "{stderr}");
    assert!(
        stderr.contains("model loaded from the built-in weights"),
        "{stderr}"
    );

    // Evaluation defaults to the built-in weights too (one bag, no ground-truth split).
    let (ok, stdout, stderr) = run(Command::new(&bin)
        .current_dir(&drives)
        .args(["eval", "--data", "sample"]));
    assert!(ok, "{stderr}");
    assert!(stdout.contains("| defnet |"), "{stdout}");
}
