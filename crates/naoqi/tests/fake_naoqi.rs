//! The client against the real libqi: a fake NAOqi served by PyPI's `qi`.

mod common;

use std::time::Duration;

use common::{free_port, have_qi, write_frames, Fake};
use mdqn_env::{Action, Environment};
use mdqn_naoqi::pepper::{Pepper, PepperConfig};
use mdqn_naoqi::session::Session;
use mdqn_naoqi::{Error, Value};

fn config(url: String) -> PepperConfig {
    PepperConfig {
        url,
        frame_interval: Duration::ZERO,
        handshake_wait: Duration::from_millis(600),
        call_timeout: Duration::from_secs(5),
        reconnect_for: Duration::from_secs(20),
        ..Default::default()
    }
}

#[test]
fn calls_errors_and_signals_against_libqi() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    write_frames(dir.path());
    let fake = Fake::start(dir.path(), free_port(), &[]);
    let s = Session::connect(&fake.url(), None, Duration::from_secs(5)).unwrap();
    let services = s.services().unwrap();
    for name in [
        "ServiceDirectory",
        "ALVideoDevice",
        "ALMotion",
        "ALMemory",
        "Fake",
    ] {
        assert!(services.iter().any(|x| x == name), "{name} in {services:?}");
    }
    let f = s.service("Fake").unwrap();
    assert_eq!(
        f.call("add", &[Value::Int32(40), Value::Int32(2)]).unwrap(),
        Value::Int32(42)
    );
    let m = Value::Map(vec![
        (Value::from("b"), Value::Int32(2)),
        (Value::from("a"), Value::Int32(1)),
    ]);
    assert_eq!(
        f.call("keys", &[m]).unwrap(),
        Value::List(vec![Value::from("a"), Value::from("b")])
    );
    match f.call("fail", &[]) {
        Err(Error::Remote(peer, msg)) => {
            assert_eq!(peer, fake.url());
            assert!(msg.contains("the fake robot refuses"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(f.call("nothing", &[]), Err(Error::NoMethod(..))));
    assert!(matches!(
        f.call("add", &[Value::from("x"), Value::Int32(1)]),
        Err(Error::Encode(_))
    ));
    match s.service("ALNothing") {
        Err(Error::NoService(_, name, _)) => assert_eq!(name, "ALNothing"),
        other => panic!("{:?}", other.map(|s| s.name)),
    }
    // Signals: events arrive on the subscription.
    let sub = f.subscribe("touched").unwrap();
    f.call("poke", &[Value::from("hand")]).unwrap();
    let ev = sub.events.recv_timeout(Duration::from_secs(5)).unwrap();
    assert_eq!(
        ev,
        Value::Tuple(vec![Value::from("hand"), Value::Double(0.5)])
    );
    // The server going away fails calls with a clear error, not a hang.
    drop(fake);
    std::thread::sleep(Duration::from_millis(300));
    assert!(!s.is_connected());
    assert!(matches!(
        f.call("add", &[Value::Int32(1), Value::Int32(2)]),
        Err(Error::Disconnected(_))
    ));
    assert!(matches!(
        Session::connect(
            &format!("tcp://127.0.0.1:{}", free_port()),
            None,
            Duration::from_secs(2)
        ),
        Err(Error::Peer(..))
    ));
}

#[test]
fn pepper_captures_frames_acts_and_reads_the_hand_end_to_end() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (gray, depth) = write_frames(dir.path());
    let fake = Fake::start(dir.path(), free_port(), &[]);
    let mut robot = Pepper::connect(config(fake.url())).unwrap();
    let (obs, truth) = robot.reset(1).unwrap();
    assert!(truth.is_none());
    assert_eq!(obs.gray.len(), 8);
    assert_eq!(obs.depth.len(), 8);
    // Frames arrive bit for bit as served (the fake serves them in turn).
    for i in 0..8 {
        assert_eq!(obs.gray[i], gray[i % gray.len()], "grey frame {i}");
        assert_eq!(obs.depth[i], depth[i % depth.len()], "depth frame {i}");
        assert_eq!(obs.depth[i].bits, 16);
    }
    let mut rewards = Vec::new();
    for a in [
        Action::Wait,
        Action::Look,
        Action::Wave,
        Action::Handshake,
        Action::Handshake,
    ] {
        let out = robot.step(a).unwrap();
        assert_eq!(out.observation.gray.len(), 8);
        rewards.push(out.raw_reward);
    }
    // The fake's hand is touched on every second handshake, from the first.
    assert_eq!(rewards, vec![0.0, 0.0, 0.0, 100.0, -1.0]);
    drop(robot);
    let calls = fake.calls();
    let has = |s: &str| calls.iter().any(|c| c.starts_with(s));
    assert!(has("subscribeCamera mdqn_gray 0 1 0 5"), "{calls:?}");
    assert!(has("subscribeCamera mdqn_depth 2 1 17 5"));
    assert!(has("angleInterpolation HeadYaw,HeadPitch"));
    assert!(has("setEngagementMode FullyEngaged") && has("track Face") && has("stopTracker"));
    assert!(has("say Hello"));
    assert_eq!(
        calls
            .iter()
            .filter(|c| *c == "say Nice to meet you")
            .count(),
        1
    );
    // Dropping the environment stops motion and rests the arm.
    assert!(
        calls.iter().rev().take(2).any(|c| c == "stopMove"),
        "{calls:?}"
    );
    assert!(calls
        .last()
        .unwrap()
        .starts_with("angleInterpolation RShoulderPitch"));
}

#[test]
fn a_robot_that_disappears_mid_step_is_reconnected_and_the_step_redone() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    write_frames(dir.path());
    let port = free_port();
    // 16 frames for the first state, then the fake dies 4 frames into the
    // first step.
    let first = Fake::start(dir.path(), port, &["--die-after-frames", "20"]);
    let mut robot = Pepper::connect(config(first.url())).unwrap();
    robot.reset(1).unwrap();
    let restart = std::thread::spawn({
        let dir = dir.path().to_path_buf();
        move || {
            let mut first = first;
            first.child.wait().unwrap();
            std::thread::sleep(Duration::from_millis(500));
            Fake::start(&dir, port, &[])
        }
    });
    let out = robot.step(Action::Wait).unwrap();
    assert_eq!(out.observation.gray.len(), 8);
    let second = restart.join().unwrap();
    let calls = second.calls();
    assert!(calls.iter().any(|c| c == "dying"));
    // The step was done again from the start on the new connection.
    let after: Vec<_> = calls.iter().skip_while(|c| *c != "dying").collect();
    assert!(
        after
            .iter()
            .any(|c| c.starts_with("subscribeCamera mdqn_gray")),
        "{after:?}"
    );
    assert!(
        after
            .iter()
            .any(|c| c.starts_with("angleInterpolation HeadYaw")),
        "{after:?}"
    );
    drop(robot);
}

#[test]
fn robot_check_reports_services_and_frames() {
    if !have_qi() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    write_frames(dir.path());
    let fake = Fake::start(dir.path(), free_port(), &[]);
    let r = mdqn_naoqi::pepper::check(&config(fake.url())).unwrap();
    assert!(r.missing.is_empty(), "{:?}", r.missing);
    assert_eq!(r.gray, Some((320, 240, 8)));
    assert_eq!(r.depth, Some((320, 240, 16)));
    assert!(r.problems.is_empty(), "{:?}", r.problems);
}
