//! mdqn against rclpy (Fast DDS, from PyPI's ros-rclpy wheels), both ways,
//! with full-size 320×240 images, inside a network namespace of its own.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::Duration;

use mdqn_env::{Action, Environment};
use mdqn_ros2::serve::{serve, stop_flag, ServeConfig};
use mdqn_ros2::{Ros2Config, Ros2Env, TouchKind};

fn have_rclpy() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import rclpy, sensor_msgs.msg, std_msgs.msg, numpy"])
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok && std::env::var_os("MDQN_REQUIRE_RCLPY").is_some() {
        panic!("MDQN_REQUIRE_RCLPY is set but rclpy does not import (pip install ros-rclpy ros-sensor-msgs ros-std-msgs ros-rmw-fastrtps-cpp numpy)");
    }
    if !ok {
        eprintln!("skipped: rclpy is not installed (pip install ros-rclpy ros-sensor-msgs ros-std-msgs ros-rmw-fastrtps-cpp numpy)");
    }
    ok
}

fn node(args: &[&str], domain: u16) -> Child {
    node_with(args, domain, false)
}

/// An rclpy node; `big_buffers` gives Fast DDS 4 MiB UDP socket buffers.
fn node_with(args: &[&str], domain: u16, big_buffers: bool) -> Child {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut c = Command::new("python3");
    c.arg(here.join("tests/robot_node.py"));
    if big_buffers {
        let xml = here.join("tests/fastdds_big_buffers.xml");
        c.env("FASTRTPS_DEFAULT_PROFILES_FILE", &xml)
            .env("FASTDDS_DEFAULT_PROFILES_FILE", &xml);
    }
    c.args(args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

fn robot_node_case(encoding: &str, depth_encoding: &str, domain: u16) {
    let dir = std::env::temp_dir().join(format!("mdqn-rclpy-{}-{domain}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("decisions.jsonl");
    let mut py = node(
        &[
            "robot",
            log.to_str().unwrap(),
            encoding,
            depth_encoding,
            "40",
        ],
        domain,
    );
    let cfg = Ros2Config {
        domain,
        touch: TouchKind::Bool,
        frame_timeout: Duration::from_secs(25),
        handshake_wait: Duration::from_millis(800),
        ..Ros2Config::generic()
    };
    let mut env = Ros2Env::connect(cfg).unwrap();
    let (obs, _) = env.reset(1).unwrap();
    let check = |o: &mdqn_env::Observation| {
        let mut last = None;
        for (g, d) in o.gray.iter().zip(&o.depth) {
            assert_eq!((g.width, g.height, g.bits, d.bits), (320, 240, 8, 16));
            let n = g.pixels[0] as u64;
            for (i, &p) in g.pixels.iter().enumerate() {
                let (x, y) = ((i % 320) as u64, (i / 320) as u64);
                assert_eq!(p as u64, (x + y + n) % 256, "grey pixel {x},{y}");
            }
            // Paired by stamp: the depth frame of the same n.
            let dn = d.pixels[0] as u64 - 1000;
            assert_eq!(dn % 256, n, "depth frame paired with grey frame");
            for (i, &p) in d.pixels.iter().enumerate() {
                assert_eq!(p as u64, 1000 + dn + (i % 320) as u64);
            }
            if let Some(l) = last {
                assert!(dn > l, "frames in order");
            }
            last = Some(dn);
        }
    };
    check(&obs);
    let mut raws = Vec::new();
    for (k, a) in [
        Action::Wait,
        Action::Handshake,
        Action::Wave,
        Action::Handshake,
    ]
    .into_iter()
    .enumerate()
    {
        env.decided(a, &[0.1, 0.2, 0.3, k as f32]);
        let out = env.step(a).unwrap();
        check(&out.observation);
        raws.push(out.raw_reward);
    }
    // The node touches the hand on every second handshake, from the first.
    assert_eq!(raws, vec![0.0, 100.0, 0.0, -1.0]);
    std::thread::sleep(Duration::from_millis(300));
    let _ = py.kill();
    let _ = py.wait();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let names: Vec<&str> = lines.iter().map(|d| d["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["wait", "handshake", "wave", "handshake"],
        "{lines:?}"
    );
    assert_eq!(lines[3]["q"], serde_json::json!([0.1, 0.2, 0.3, 3.0]));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rclpy_camera_mono8_and_depth_16uc1_to_mdqn() {
    if !common::in_netns("rclpy_camera_mono8_and_depth_16uc1_to_mdqn") || !have_rclpy() {
        return;
    }
    robot_node_case("mono8", "16UC1", 11);
}

#[test]
fn rclpy_camera_rgb8_and_depth_32fc1_to_mdqn() {
    if !common::in_netns("rclpy_camera_rgb8_and_depth_32fc1_to_mdqn") || !have_rclpy() {
        return;
    }
    robot_node_case("rgb8", "32FC1", 12);
}

#[test]
fn the_served_simulator_to_an_rclpy_node() {
    if !common::in_netns("the_served_simulator_to_an_rclpy_node") || !have_rclpy() {
        return;
    }
    let domain = 13;
    let dir = std::env::temp_dir().join(format!("mdqn-rclpy-watch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("watch.jsonl");
    let topics = Ros2Config {
        domain,
        ..Ros2Config::generic()
    };
    let stop = stop_flag();
    let server = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut sim = mdqn_sim::Simulator::new(mdqn_sim::SimConfig {
                scenario: Some("passing-by".into()),
                ..Default::default()
            })
            .unwrap();
            let cfg = ServeConfig {
                topics,
                frame_interval: Duration::from_millis(10),
                idle_repeat: Duration::from_millis(300),
            };
            serve(&mut sim, &cfg, &stop, None).unwrap()
        })
    };
    // The budget only bounds a failing run; a loaded machine needs more than a
    // quiet one (60 s saw 4 of 6 states with two trainings running).
    let mut py = node(&["watch", log.to_str().unwrap(), "6", "150"], domain);
    let status = py.wait().unwrap();
    stop.store(true, Ordering::SeqCst);
    let report = server.join().unwrap();
    assert!(status.success());
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.last().unwrap()["done"], 6, "{lines:?}");
    for l in &lines[..6] {
        assert_eq!(
            l["images"],
            serde_json::json!([[320, 240, "16UC1", 153600], [320, 240, "mono8", 76800]]),
            "{l}"
        );
    }
    assert_eq!(report.actions, 6);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Publishes `n` synthetic depth images of `w`×`h` at 10 Hz to an rclpy
/// node; returns the numbers of those it received.
fn delivered(w: usize, h: usize, n: usize, domain: u16, qos: &str, big: bool) -> Vec<u64> {
    use mdqn_ros2::graph::{reliable, Graph};
    use mdqn_ros2::msgs::{Header, Image, Time};
    let dir = std::env::temp_dir().join(format!("mdqn-rclpy-count-{}-{w}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("count.jsonl");
    let secs = (n as f64 * 0.1 + 50.0).to_string();
    let mut py = node_with(&["count", log.to_str().unwrap(), &secs, qos], domain, big);
    let mut g = Graph::join("mdqn_probe", domain).unwrap();
    let p = g
        .publisher::<Image>("/camera/depth/image_raw", "sensor_msgs/Image", reliable(16))
        .unwrap();
    // rclpy starts (slowly on a busy machine), then discovery.
    let t = std::time::Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("ready")
    {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the rclpy node did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let image = |k: usize| {
        let frame = mdqn_frames::Frame {
            width: w,
            height: h,
            bits: 16,
            pixels: (0..w * h)
                .map(|i| {
                    if i == 0 {
                        1000 + k as u16
                    } else {
                        (1000 + i % 3000) as u16
                    }
                })
                .collect(),
        };
        mdqn_ros2::image::image_of(
            &frame,
            Header {
                stamp: Time::now(),
                frame_id: "d".into(),
            },
        )
    };
    // Discovery matches the two ends some time after the node subscribed
    // (longer on a busy machine), and a best-effort image sent before is
    // simply gone: warm-up images (900 and up) until the node hears one, or
    // 30 s for buffers that lose everything.
    let t = std::time::Instant::now();
    let mut warm = 900;
    while t.elapsed() < Duration::from_secs(30)
        && !std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("heard")
    {
        p.publish(image(warm)).unwrap();
        warm += 1;
        std::thread::sleep(Duration::from_millis(200));
    }
    for k in 0..n {
        p.publish(image(k)).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    py.wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    v["received"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_u64().unwrap())
        .collect()
}

/// RustDDS sends an image as 1 KiB DATA_FRAGs in one burst (its
/// `data_max_size_serialized`) and sets no socket buffer; Fast DDS's UDP
/// receive buffer is the system default (208 KiB here), so a burst of 150
/// (320×240 depth) or 600 (640×480) datagrams overflows it and the images
/// are lost. With 4 MiB buffers (a Fast DDS XML profile, within
/// `net.core.rmem_max`) every image arrives.
#[test]
fn image_sizes_from_rustdds_to_fast_dds() {
    if !common::in_netns("image_sizes_from_rustdds_to_fast_dds") || !have_rclpy() {
        return;
    }
    let n = 20;
    let default_buffers = delivered(640, 480, n, 14, "best_effort", false);
    let best_effort = delivered(640, 480, n, 15, "best_effort", true);
    let reliable = delivered(640, 480, n, 16, "reliable", true);
    println!(
        "RustDDS to Fast DDS, {n} 640x480 16UC1 images (600 KB) at 10 Hz, numbers received: default buffers, best effort {default_buffers:?}; 4 MiB buffers, best effort {best_effort:?}; 4 MiB buffers, reliable {reliable:?}"
    );
    for (what, got) in [("best effort", &best_effort), ("reliable", &reliable)] {
        let first = *got
            .first()
            .unwrap_or_else(|| panic!("{what}: no image arrived"));
        assert_eq!(
            got,
            &(first..n as u64).collect::<Vec<_>>(),
            "{what}: an image lost after the first"
        );
    }
}
