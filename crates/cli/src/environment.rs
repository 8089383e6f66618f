//! The environment an experiment names: the built-in simulator, Pepper
//! through NAOqi, or a robot through ROS 2, built from the experiment's
//! settings.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mdqn_learn::config::{PepperSensor, Ros2Preset, Ros2Touch};
use mdqn_learn::ExperimentConfig;

/// The built-in simulator, as the experiment sets it up.
pub fn simulator(cfg: &ExperimentConfig) -> Result<mdqn_sim::Simulator> {
    let e = &cfg.environment;
    if e.scenario != "day" && mdqn_sim::scenario::find(&e.scenario).is_none() {
        return Err(crate::Usage(format!(
            "environment.scenario = {:?}: use day or a scenario of the catalogue ({})",
            e.scenario,
            mdqn_sim::scenario::names()
        ))
        .into());
    }
    let behaviour = (!e.behaviour.is_empty()).then(|| PathBuf::from(&e.behaviour));
    crate::sim::simulator(
        &e.scenario,
        cfg.experiment.seed,
        behaviour.as_deref(),
        cfg.experiment.steps_per_episode as usize,
    )
}

/// A setting in seconds as a duration; `key` names it in the error.
fn seconds(v: f64, key: &str) -> Result<std::time::Duration> {
    std::time::Duration::try_from_secs_f64(v)
        .with_context(|| format!("{key} = {v}: not a duration"))
}

/// The robot's settings from the experiment's `[pepper]` section.
pub fn pepper_config(cfg: &ExperimentConfig) -> Result<mdqn_naoqi::pepper::PepperConfig> {
    use mdqn_naoqi::pepper::{PepperConfig, TouchSensor};
    let p = &cfg.pepper;
    let secs = |v, what: &str| seconds(v, &format!("pepper.{what}"));
    Ok(PepperConfig {
        url: p.url.clone(),
        credentials: (!p.user.is_empty()).then(|| mdqn_naoqi::Credentials {
            user: p.user.clone(),
            token: p.password.clone(),
        }),
        sensor: match p.sensor {
            PepperSensor::Hand => TouchSensor::Hand,
            PepperSensor::Serial => TouchSensor::Serial {
                path: p.serial_port.clone(),
                baud: p.serial_baud,
            },
        },
        frame_interval: secs(p.frame_interval_s, "frame_interval_s")?,
        handshake_wait: secs(p.handshake_wait_s, "handshake_wait_s")?,
        depth_colour_space: p.depth_colour_space,
        call_timeout: secs(p.call_timeout_s, "call_timeout_s")?,
        reconnect_for: secs(p.reconnect_for_s, "reconnect_for_s")?,
        tls: mdqn_naoqi::TlsTrust {
            fingerprint: (!p.tls_fingerprint.is_empty()).then(|| p.tls_fingerprint.clone()),
            insecure: p.tls_insecure,
        },
    })
}

/// The ROS 2 settings from the experiment's `[ros2]` section.
pub fn ros2_config(cfg: &ExperimentConfig) -> Result<mdqn_ros2::Ros2Config> {
    let r = &cfg.ros2;
    let mut c = match r.preset {
        Ros2Preset::Pepper => mdqn_ros2::Ros2Config::pepper(),
        Ros2Preset::Generic => mdqn_ros2::Ros2Config::generic(),
    };
    let set = |field: &mut String, v: &str| {
        if !v.is_empty() {
            *field = v.to_string();
        }
    };
    set(&mut c.camera_topic, &r.camera_topic);
    set(&mut c.depth_topic, &r.depth_topic);
    set(&mut c.touch_topic, &r.touch_topic);
    set(&mut c.action_topic, &r.action_topic);
    match r.touch {
        Ros2Touch::Preset => {}
        Ros2Touch::HandTouch => c.touch = mdqn_ros2::TouchKind::HandTouch,
        Ros2Touch::Bool => c.touch = mdqn_ros2::TouchKind::Bool,
        Ros2Touch::Float32 => c.touch = mdqn_ros2::TouchKind::Float32,
    }
    c.domain = r.domain;
    c.pepper_outputs = r.pepper_outputs || r.preset == Ros2Preset::Pepper;
    let secs = |v, what: &str| seconds(v, &format!("ros2.{what}"));
    c.frame_timeout = secs(r.frame_timeout_s, "frame_timeout_s")?;
    c.pair_tolerance = secs(r.pair_tolerance_s, "pair_tolerance_s")?;
    c.handshake_wait = secs(r.handshake_wait_s, "handshake_wait_s")?;
    c.reliable_cameras = r.reliable_cameras;
    Ok(c)
}

/// The environment the experiment names, and for a robot what stops it.
pub fn environment(
    cfg: &ExperimentConfig,
) -> Result<(
    Box<dyn mdqn_env::Environment>,
    Option<mdqn_naoqi::pepper::Stopper>,
)> {
    use mdqn_learn::config::EnvironmentKind;
    match cfg.environment.kind {
        EnvironmentKind::Simulator => Ok((Box::new(simulator(cfg)?), None)),
        EnvironmentKind::Pepper => {
            let pc = pepper_config(cfg)?;
            let url = mdqn_naoqi::session::redact(&pc.url);
            let robot = mdqn_naoqi::pepper::Pepper::connect(pc).with_context(|| {
                format!(
                    "connecting to Pepper at {url} (check it with `mdqn robot check --url {url}`)"
                )
            })?;
            let stopper = robot.stopper();
            Ok((Box::new(robot), Some(stopper)))
        }
        EnvironmentKind::Ros2 => {
            let rc = ros2_config(cfg)?;
            let what = format!("{} and {}", rc.camera_topic, rc.depth_topic);
            let env = mdqn_ros2::Ros2Env::connect(rc)
                .with_context(|| format!("joining the ROS 2 graph for {what}"))?;
            Ok((Box::new(env), None))
        }
    }
}
