//! mdqn against the simulator served as a ROS 2 robot, both on RustDDS,
//! inside a network namespace of the test's own.

mod common;

use std::sync::atomic::Ordering;
use std::time::Duration;

use mdqn_env::{Action, Environment};
use mdqn_ros2::serve::{serve, stop_flag, ServeConfig};
use mdqn_ros2::{Ros2Config, Ros2Env};

fn sim() -> mdqn_sim::Simulator {
    mdqn_sim::Simulator::new(mdqn_sim::SimConfig {
        scenario: Some("standing-in-front".into()),
        seed: 5,
        ..Default::default()
    })
    .unwrap()
}

#[test]
fn the_served_simulator_and_mdqn_exchange_full_size_frames_and_actions() {
    if !common::in_netns("the_served_simulator_and_mdqn_exchange_full_size_frames_and_actions") {
        return;
    }
    let topics = Ros2Config {
        domain: 7,
        frame_timeout: Duration::from_secs(20),
        ..Ros2Config::generic()
    };
    let stop = stop_flag();
    let server = {
        let (topics, stop) = (topics.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut s = sim();
            let cfg = ServeConfig {
                topics,
                frame_interval: Duration::from_millis(10),
                idle_repeat: Duration::from_millis(300),
            };
            serve(&mut s, &cfg, &stop, None).unwrap()
        })
    };
    let mut env = Ros2Env::connect(topics).unwrap();
    let (obs, _) = env.reset(1).unwrap();
    // The same simulator, stepped alike, gives the frames to expect.
    let mut reference = sim();
    let (first, _) = reference.reset(1).unwrap();
    assert_eq!(obs.gray, first.gray);
    assert_eq!(obs.depth, first.depth);
    assert_eq!(
        (obs.gray[0].width, obs.gray[0].height, obs.depth[0].bits),
        (320, 240, 16)
    );
    for a in [
        Action::Wait,
        Action::Look,
        Action::Wave,
        Action::Handshake,
        Action::Wait,
    ] {
        env.decided(a, &[0.1, 0.2, 0.3, 0.4]);
        let out = env.step(a).unwrap();
        let want = reference.step(a).unwrap();
        assert_eq!(
            out.observation.gray, want.observation.gray,
            "grey frames after {a:?}"
        );
        assert_eq!(
            out.observation.depth, want.observation.depth,
            "depth frames after {a:?}"
        );
        let raw = if a == Action::Handshake {
            if want.raw_reward > 0.0 {
                want.raw_reward
            } else {
                -1.0
            }
        } else {
            0.0
        };
        assert!(
            (out.raw_reward - raw).abs() < 1e-3,
            "{a:?}: {} vs {raw}",
            out.raw_reward
        );
    }
    stop.store(true, Ordering::SeqCst);
    let report = server.join().unwrap();
    assert_eq!(report.actions, 5);
    let [g, d, _] = env.received();
    assert!(g >= 48 && d >= 48, "{g} {d}");
}

#[test]
fn a_silent_topic_and_a_wrong_encoding_are_reported_and_never_recorded() {
    if !common::in_netns("a_silent_topic_and_a_wrong_encoding_are_reported_and_never_recorded") {
        return;
    }
    use mdqn_ros2::graph::{reliable, Graph};
    use mdqn_ros2::msgs::{Header, Image, Time};
    let cfg = Ros2Config {
        domain: 8,
        frame_timeout: Duration::from_secs(8),
        ..Ros2Config::generic()
    };
    let mut env = Ros2Env::connect(cfg).unwrap();
    let e = env.reset(1).unwrap_err().to_string();
    assert!(
        e.contains("/camera/image_raw (0 fresh frames)") && e.contains("/camera/depth/image_raw"),
        "{e}"
    );
    // A camera that sends YUV: the error names the topic and the encoding.
    let mut g = Graph::join("bad_camera", 8).unwrap();
    let p = g
        .publisher::<Image>("/camera/image_raw", "sensor_msgs/Image", reliable(10))
        .unwrap();
    let bad = Image {
        header: Header {
            stamp: Time::now(),
            frame_id: "c".into(),
        },
        height: 240,
        width: 320,
        encoding: "yuv422".into(),
        is_bigendian: 0,
        step: 640,
        data: vec![0; 320 * 240 * 2],
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                p.publish(bad.clone()).unwrap();
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let e = env.reset(1).unwrap_err().to_string();
    stop.store(true, Ordering::SeqCst);
    sender.join().unwrap();
    assert!(
        e.contains("/camera/image_raw") && e.contains("\"yuv422\""),
        "{e}"
    );
}
