//! `mdqn train --env ros2` against `mdqn sim serve --ros2`, two processes
//! on one ROS 2 graph inside a network namespace of the test's own.

#[path = "../../ros2/tests/common/mod.rs"]
mod common;

use std::process::{Command, Stdio};

fn mdqn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mdqn"))
}

#[test]
fn train_on_the_simulator_served_over_ros2() {
    if !common::in_netns("train_on_the_simulator_served_over_ros2") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut server = mdqn()
        .args([
            "sim",
            "serve",
            "--ros2",
            "--domain",
            "21",
            "--frame-interval-ms",
            "5",
            "--actions",
            "12",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let run = dir.path().join("run");
    let out = mdqn()
        .args(["train", "--env", "ros2", "--set", "ros2.domain=21", "--run"])
        .arg(&run)
        .args([
            "--episodes",
            "2",
            "--steps",
            "6",
            "--eval-seeds",
            "0",
            "--threads",
            "2",
        ])
        .args([
            "--set",
            "ros2.frame_timeout_s=30.0",
            "--set",
            "ros2.handshake_wait_s=0.5",
        ])
        .args([
            "--set",
            "training.experience_replays=1",
            "--set",
            "training.minibuffer=6",
            "--set",
            "training.minibatch=3",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("done: checkpoints"), "{text}");
    let status = server.wait().unwrap();
    assert!(status.success());
    let mut served = String::new();
    std::io::Read::read_to_string(server.stdout.as_mut().unwrap(), &mut served).unwrap();
    assert!(served.contains("served 12 actions"), "{served}");
    let out = mdqn()
        .args(["dataset", "info", "--json"])
        .arg(run.join("dataset.sqlite"))
        .output()
        .unwrap();
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for d in info["episodes"].as_array().unwrap() {
        assert_eq!(d["steps"], 6);
        assert!(d["environment"].as_str().unwrap().starts_with("robot:ros2"));
    }
}
