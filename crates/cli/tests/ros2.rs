//! `mdqn train --env ros2` against `mdqn sim serve --ros2`, two processes
//! on one ROS 2 graph inside a network namespace of the test's own.

#[path = "../../ros2/tests/common/mod.rs"]
mod common;
mod support;

use std::path::Path;
use std::process::{Command, Stdio};

use support::{dataset_info, mdqn, run_ok};

/// `mdqn train --env ros2` on `domain` for a few short days, training on
/// minibuffers of a day's steps.
fn train(run: &Path, domain: u16, episodes: u32, steps: u32, sets: &[&str]) -> Command {
    let mut c = mdqn();
    c.args(["train", "--env", "ros2", "--run"]).arg(run);
    c.args([
        "--episodes",
        &episodes.to_string(),
        "--steps",
        &steps.to_string(),
    ]);
    c.args(["--eval-seeds", "0", "--threads", "2"]);
    let settings = [
        format!("ros2.domain={domain}"),
        "ros2.frame_timeout_s=30.0".into(),
        "ros2.handshake_wait_s=0.5".into(),
        "training.experience_replays=1".into(),
        format!("training.minibuffer={steps}"),
        format!("training.minibatch={}", steps / 2),
    ];
    for set in settings
        .iter()
        .map(String::as_str)
        .chain(sets.iter().copied())
    {
        c.args(["--set", set]);
    }
    c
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
    let text = run_ok(&mut train(&run, 21, 2, 6, &[]));
    assert!(text.contains("done: checkpoints"), "{text}");
    let status = server.wait().unwrap();
    assert!(status.success());
    let mut served = String::new();
    std::io::Read::read_to_string(server.stdout.as_mut().unwrap(), &mut served).unwrap();
    assert!(served.contains("served 12 actions"), "{served}");
    let info = dataset_info(&run);
    for d in info["episodes"].as_array().unwrap() {
        assert_eq!(d["steps"], 6);
        assert!(d["environment"].as_str().unwrap().starts_with("robot:ros2"));
    }
}

#[test]
fn train_on_an_rclpy_robot_node() {
    if !common::in_netns("train_on_an_rclpy_robot_node") {
        return;
    }
    if !support::python_has(
        "rclpy, sensor_msgs.msg, std_msgs.msg, numpy",
        Some("MDQN_REQUIRE_RCLPY"),
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("decisions.jsonl");
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../ros2/tests/robot_node.py");
    let mut robot = Command::new("python3")
        .arg(script)
        .args(["robot", log.to_str().unwrap(), "bgr8", "16UC1", "90"])
        .env("ROS_DOMAIN_ID", "22")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let run = dir.path().join("run");
    let out = train(&run, 22, 1, 8, &["ros2.touch=\"bool\""])
        .output()
        .unwrap();
    // A streaming robot's frames do not wait for its node to log the last
    // decision: give it a moment.
    let t = std::time::Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |s| s.lines().count()) < 8
        && t.elapsed() < std::time::Duration::from_secs(10)
    {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = robot.kill();
    let _ = robot.wait();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The robot's node heard every decision, numbered, with its action.
    let decisions: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(decisions.len(), 8, "{decisions:?}");
    for (k, d) in decisions.iter().enumerate() {
        assert_eq!(d["step"], k as u64 + 1);
        assert!(d["action"].as_u64().unwrap() < 4);
    }
    let info = dataset_info(&run);
    assert_eq!(info["episodes"][0]["steps"], 8);
}
