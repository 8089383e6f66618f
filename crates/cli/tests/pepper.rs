//! `mdqn robot check` and `mdqn train --env pepper` against a fake NAOqi
//! served by the real libqi (PyPI `qi`).

#[path = "../../naoqi/tests/common/mod.rs"]
mod common;
mod support;

use common::{free_port, have_qi, write_frames, Fake};
use support::{dataset_info, mdqn, run_ok};

#[test]
fn robot_check_and_a_short_experiment_on_the_fake_pepper() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    write_frames(dir.path());
    let fake = Fake::start(dir.path(), free_port(), &[]);
    let text = run_ok(mdqn().args(["robot", "check", "--url", &fake.url()]));
    assert!(text.contains("service ALVideoDevice: present"), "{text}");
    assert!(
        text.contains("depth camera: one 320x240 16-bit frame"),
        "{text}"
    );
    assert!(
        text.contains("ready for `mdqn train --env pepper"),
        "{text}"
    );

    let run = dir.path().join("run");
    let text = run_ok(
        mdqn()
            .args(["train", "--env", "pepper", "--url", &fake.url(), "--run"])
            .arg(&run)
            .args(["--episodes", "2", "--steps", "12", "--threads", "2"])
            .args(["--set", "pepper.frame_interval_s=0.0"])
            .args(["--set", "pepper.handshake_wait_s=0.3"])
            .args(["--set", "training.experience_replays=1"])
            .args(["--set", "training.minibuffer=10"])
            .args(["--set", "training.minibatch=5"]),
    );
    assert!(text.contains("in the pepper (tcp://127.0.0.1:"), "{text}");
    assert!(text.contains("done: checkpoints"), "{text}");
    // Every step is in the dataset, recorded as the robot's.
    let info = dataset_info(&run);
    let days = info["episodes"].as_array().unwrap();
    assert_eq!(days.len(), 2);
    for d in days {
        assert_eq!(d["steps"], 12);
        assert!(d["environment"]
            .as_str()
            .unwrap()
            .starts_with("robot:pepper tcp://127.0.0.1:"));
    }
    let calls = fake.calls();
    let frames = calls.len();
    assert!(frames > 0);
    assert!(calls
        .iter()
        .any(|c| c.starts_with("subscribeCamera mdqn_depth 2 1 17")));
    assert!(dir
        .path()
        .join("run/checkpoints/latest.safetensors")
        .exists());
}
