//! Any environment (the simulator) served as a ROS 2 robot: it publishes
//! its cameras and touch sensor and obeys the action topic, so that the
//! whole loop can be tried, and watched in ROS tools, without a robot.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use mdqn_env::{Action, Environment};

use crate::env::Ros2Config;
use crate::graph::{latched, reliable, Graph};
use crate::image::image_of;
use crate::msgs::{Decision, Float32Msg, Header, Image, StringMsg, Time};
use crate::Error;

/// How the served robot behaves.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// Topics (the touch is published as `std_msgs/Float32`).
    pub topics: Ros2Config,
    /// Time between the frames of a step (a camera's frame period).
    pub frame_interval: Duration,
    /// The current state's frames are sent again this often (with their
    /// first stamps) until the next action: a receiver that lost a large
    /// image (RustDDS sends 1 KiB fragments; a burst can overflow a socket
    /// buffer) completes the state from a repeat.
    pub idle_repeat: Duration,
}

/// What the server did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ServeReport {
    /// Actions obeyed.
    pub actions: u64,
    /// Images published.
    pub images: u64,
}

/// Serves `env` until `stop` is set (or `max_actions` were obeyed).
pub fn serve(
    env: &mut dyn Environment,
    cfg: &ServeConfig,
    stop: &AtomicBool,
    max_actions: Option<u64>,
) -> Result<ServeReport, Error> {
    let t = &cfg.topics;
    let mut graph = Graph::join("mdqn_sim", t.domain)?;
    let grey = graph.publisher::<Image>(&t.camera_topic, "sensor_msgs/Image", reliable(16))?;
    let depth = graph.publisher::<Image>(&t.depth_topic, "sensor_msgs/Image", reliable(16))?;
    let touch = graph.publisher::<Float32Msg>(&t.touch_topic, "std_msgs/Float32", reliable(10))?;
    let (tx, rx) = mpsc::channel::<Result<(u64, Action), String>>();
    let topic = t.action_topic.clone();
    graph.subscribe::<StringMsg>(&t.action_topic, "std_msgs/String", latched(10), move |m| {
        let a = m.and_then(|m| {
            let d: Decision =
                serde_json::from_str(&m.data).map_err(|e| format!("{topic}: {e}: {:?}", m.data))?;
            Action::from_index(d.action)
                .map(|a| (d.step, a))
                .ok_or_else(|| format!("{topic}: action {} (0…3 expected)", d.action))
        });
        let _ = tx.send(a);
    })?;
    let (mut obs, _) = env.reset(1).map_err(|e| Error::Env(e.to_string()))?;
    let mut report = ServeReport::default();
    // Each state's frames keep the stamps of their first publication, so
    // that a state sent again (until the first action) is the same frames.
    let publish = |obs: &mdqn_env::Observation,
                   stamps: &mut Vec<Time>,
                   report: &mut ServeReport|
     -> Result<(), Error> {
        let again = !stamps.is_empty();
        for (i, (g, d)) in obs.gray.iter().zip(&obs.depth).enumerate() {
            // Paced as a camera, repeats too: a burst of large images
            // overflows a receiver's socket buffer.
            if i > 0 {
                std::thread::sleep(cfg.frame_interval);
            }
            if !again {
                stamps.push(Time::now());
            }
            let header = Header {
                stamp: stamps[i],
                frame_id: "camera".into(),
            };
            grey.publish(image_of(g, header.clone()))?;
            depth.publish(image_of(
                d,
                Header {
                    frame_id: "depth_camera".into(),
                    ..header
                },
            ))?;
            report.images += 2;
        }
        Ok(())
    };
    let mut stamps = Vec::new();
    let mut last = 0;
    while !stop.load(Ordering::SeqCst) && max_actions.is_none_or(|m| report.actions < m) {
        match rx.recv_timeout(cfg.idle_repeat) {
            Ok(Ok((n, _))) if n <= last => {}
            Ok(Ok((n, action))) => {
                last = n;
                let out = env.step(action).map_err(|e| Error::Env(e.to_string()))?;
                // The touch sensor reads during the action, before its frames end.
                touch.publish(Float32Msg {
                    data: out.raw_reward.max(0.0) as f32,
                })?;
                stamps.clear();
                publish(&out.observation, &mut stamps, &mut report)?;
                obs = out.observation;
                report.actions += 1;
            }
            Ok(Err(e)) => tracing::warn!("ignoring a decision: {e}"),
            Err(mpsc::RecvTimeoutError::Timeout) => publish(&obs, &mut stamps, &mut report)?,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    Ok(report)
}

/// Keeps a stop flag for a server run on another thread.
pub fn stop_flag() -> Arc<AtomicBool> {
    Arc::new(AtomicBool::new(false))
}
