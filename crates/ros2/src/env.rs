//! Any ROS 2 robot as an mdqn environment: frames from a grey (or colour)
//! camera and a depth camera, paired by timestamp, eight of each captured
//! after the action was published; the touch signal during a handshake.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mdqn_env::{Action, EnvError, Environment, EpisodeInfo, GroundTruth, Observation, Outcome};
use mdqn_frames::Frame;

use crate::graph::{latched, reliable, sensor, Graph, Publisher};
use crate::image::{depth_frame, grey_frame};
use crate::msgs::{
    BoolMsg, Decision, Float32Msg, HandTouch, Header, Image, JointAnglesWithSpeed, StringMsg, Time,
};
use crate::Error;

/// The touch signal's message type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TouchKind {
    /// `naoqi_bridge_msgs/HandTouch`: the right hand (0…2) touched reads 100.
    HandTouch,
    /// `std_msgs/Bool`: true reads 100.
    Bool,
    /// `std_msgs/Float32`: the reading itself (an FSR's 0…100).
    Float32,
}

impl TouchKind {
    /// From its name in the experiment file.
    pub fn parse(s: &str) -> Option<TouchKind> {
        Some(match s {
            "hand_touch" | "naoqi_bridge_msgs/HandTouch" => TouchKind::HandTouch,
            "bool" | "std_msgs/Bool" => TouchKind::Bool,
            "float32" | "std_msgs/Float32" => TouchKind::Float32,
            _ => return None,
        })
    }
}

/// Topics and timings.
#[derive(Clone, Debug, PartialEq)]
pub struct Ros2Config {
    /// DDS domain (`ROS_DOMAIN_ID`).
    pub domain: u16,
    /// Grey or colour camera (`sensor_msgs/Image`: mono8, rgb8, bgr8).
    pub camera_topic: String,
    /// Depth camera (`sensor_msgs/Image`: 16UC1 mm or 32FC1 m).
    pub depth_topic: String,
    /// Touch signal.
    pub touch_topic: String,
    /// Its type.
    pub touch: TouchKind,
    /// Where mdqn publishes each decision (`std_msgs/String`, JSON
    /// `{"step", "action", "name", "q"}`).
    pub action_topic: String,
    /// Also act as naoqi_driver2 expects: `/speech` and `/joint_angles`.
    pub pepper_outputs: bool,
    /// A step fails when its frames do not come within this time.
    pub frame_timeout: Duration,
    /// Grey and depth frames pair when their stamps are this close.
    pub pair_tolerance: Duration,
    /// How long a handshake waits for a touch.
    pub handshake_wait: Duration,
    /// Subscribe to the cameras reliably. The default, best effort (ROS 2's
    /// sensor-data profile), matches reliable and best-effort publishers
    /// alike; with RustDDS 0.11 a reliable reader that lost fragments of a
    /// large image was seen to stall instead of repairing them.
    pub reliable_cameras: bool,
}

impl Ros2Config {
    /// naoqi_driver2's names (Pepper).
    pub fn pepper() -> Ros2Config {
        Ros2Config {
            domain: 0,
            camera_topic: "/camera/front/image_raw".into(),
            depth_topic: "/camera/depth/image_raw".into(),
            touch_topic: "/hand_touch".into(),
            touch: TouchKind::HandTouch,
            action_topic: "/mdqn/action".into(),
            pepper_outputs: true,
            frame_timeout: Duration::from_secs(10),
            pair_tolerance: Duration::from_millis(30),
            handshake_wait: Duration::from_secs(4),
            reliable_cameras: false,
        }
    }

    /// Generic names (and `mdqn sim serve --ros2`'s).
    pub fn generic() -> Ros2Config {
        Ros2Config {
            camera_topic: "/camera/image_raw".into(),
            depth_topic: "/camera/depth/image_raw".into(),
            touch_topic: "/touch".into(),
            touch: TouchKind::Float32,
            pepper_outputs: false,
            ..Ros2Config::pepper()
        }
    }
}

#[derive(Default)]
struct Inbox {
    grey: VecDeque<(Time, Frame)>,
    depth: VecDeque<(Time, Frame)>,
    touch: Vec<(Instant, f64)>,
    /// Messages that could not be used, per topic (newest last).
    problems: Vec<String>,
    received: [u64; 3],
}

const KEEP: usize = 64;

/// The robot on a ROS 2 graph.
pub struct Ros2Env {
    cfg: Ros2Config,
    /// Keeps the node (and its subscription threads) alive.
    _graph: Graph,
    inbox: Arc<Mutex<Inbox>>,
    decisions: Publisher<StringMsg>,
    speech: Option<Publisher<StringMsg>>,
    joints: Option<Publisher<JointAnglesWithSpeed>>,
    step: u64,
    pending: Option<(Action, Vec<f32>)>,
    started: Option<String>,
}

impl Ros2Env {
    /// Joins the graph and subscribes to the robot's topics.
    pub fn connect(cfg: Ros2Config) -> Result<Ros2Env, Error> {
        let mut graph = Graph::join("mdqn", cfg.domain)?;
        let inbox = Arc::new(Mutex::new(Inbox::default()));
        for (topic, depth) in [
            (cfg.camera_topic.clone(), false),
            (cfg.depth_topic.clone(), true),
        ] {
            let ib = inbox.clone();
            let t = topic.clone();
            let qos = if cfg.reliable_cameras {
                reliable(16)
            } else {
                sensor(16)
            };
            graph.subscribe::<Image>(&topic, "sensor_msgs/Image", qos, move |m| {
                let mut ib = ib.lock().expect("lock");
                ib.received[depth as usize] += 1;
                let frame = m.and_then(|m| {
                    let stamp = m.header.stamp;
                    let f = if depth {
                        depth_frame(&m)
                    } else {
                        grey_frame(&m)
                    };
                    f.map(|f| (stamp, f)).map_err(|e| e.0)
                });
                match frame {
                    Ok(x) => {
                        let q = if depth { &mut ib.depth } else { &mut ib.grey };
                        // A frame sent again (same stamp) is the same frame.
                        if q.iter().any(|(t, _)| *t == x.0) {
                            return;
                        }
                        q.push_back(x);
                        while q.len() > KEEP {
                            q.pop_front();
                        }
                    }
                    Err(e) => ib.problems.push(format!("{t}: {e}")),
                }
            })?;
        }
        let ib = inbox.clone();
        let reading = move |v: Result<f64, String>, t: &str| {
            let mut ib = ib.lock().expect("lock");
            ib.received[2] += 1;
            match v {
                Ok(v) => ib.touch.push((Instant::now(), v)),
                Err(e) => ib.problems.push(format!("{t}: {e}")),
            }
        };
        let t = cfg.touch_topic.clone();
        match cfg.touch {
            TouchKind::HandTouch => graph.subscribe::<HandTouch>(
                &cfg.touch_topic,
                "naoqi_bridge_msgs/HandTouch",
                reliable(10),
                move |m| {
                    reading(
                        m.map(|m| {
                            if m.hand <= 2 && m.state == 1 {
                                100.0
                            } else {
                                0.0
                            }
                        }),
                        &t,
                    )
                },
            )?,
            TouchKind::Bool => graph.subscribe::<BoolMsg>(
                &cfg.touch_topic,
                "std_msgs/Bool",
                reliable(10),
                move |m| reading(m.map(|m| if m.data { 100.0 } else { 0.0 }), &t),
            )?,
            TouchKind::Float32 => graph.subscribe::<Float32Msg>(
                &cfg.touch_topic,
                "std_msgs/Float32",
                reliable(10),
                move |m| reading(m.map(|m| m.data as f64), &t),
            )?,
        }
        let decisions = graph.publisher(&cfg.action_topic, "std_msgs/String", latched(10))?;
        let (speech, joints) = if cfg.pepper_outputs {
            (
                Some(graph.publisher("/speech", "std_msgs/String", reliable(10))?),
                Some(graph.publisher(
                    "/joint_angles",
                    "naoqi_bridge_msgs/JointAnglesWithSpeed",
                    reliable(10),
                )?),
            )
        } else {
            (None, None)
        };
        Ok(Ros2Env {
            cfg,
            _graph: graph,
            inbox,
            decisions,
            speech,
            joints,
            step: 0,
            pending: None,
            started: None,
        })
    }

    /// Eight grey/depth pairs stamped after `after` (any, if None).
    fn capture(&self, after: Option<Time>) -> Result<Observation, Error> {
        let start = Instant::now();
        let tol = self.cfg.pair_tolerance.as_secs_f64();
        loop {
            {
                let mut ib = self.inbox.lock().expect("lock");
                if let Some(p) = ib.problems.first().cloned() {
                    ib.problems.clear();
                    return Err(Error::Data(p));
                }
                let fresh = |q: &VecDeque<(Time, Frame)>| -> Vec<(Time, Frame)> {
                    let mut v: Vec<_> = q
                        .iter()
                        .filter(|(t, _)| after.is_none_or(|a| *t > a))
                        .cloned()
                        .collect();
                    v.sort_by_key(|(t, _)| *t);
                    v
                };
                let (g, d) = (fresh(&ib.grey), fresh(&ib.depth));
                // Pairs are mutual nearest stamps within the tolerance: a
                // frame whose partner was lost pairs with nothing.
                let nearest = |t: f64, q: &[(Time, Frame)]| {
                    q.iter()
                        .enumerate()
                        .min_by(|a, b| {
                            (a.1 .0.seconds() - t)
                                .abs()
                                .total_cmp(&(b.1 .0.seconds() - t).abs())
                        })
                        .map(|(i, x)| (i, (x.0.seconds() - t).abs()))
                };
                let mut pairs = Vec::new();
                for (i, (tg, fg)) in g.iter().enumerate() {
                    if let Some((j, dt)) = nearest(tg.seconds(), &d) {
                        if dt <= tol && nearest(d[j].0.seconds(), &g).map(|x| x.0) == Some(i) {
                            pairs.push((fg.clone(), d[j].1.clone()));
                        }
                    }
                }
                // A reset takes the latest eight, a step the first eight.
                if pairs.len() >= mdqn_env::FRAMES_PER_STEP {
                    let pick: Vec<_> = if after.is_none() {
                        pairs[pairs.len() - mdqn_env::FRAMES_PER_STEP..].to_vec()
                    } else {
                        pairs[..mdqn_env::FRAMES_PER_STEP].to_vec()
                    };
                    let (gray, depth) = pick.into_iter().unzip();
                    return Ok(Observation {
                        gray,
                        depth,
                        time: Time::now().seconds(),
                    });
                }
                if start.elapsed() > self.cfg.frame_timeout {
                    let silent: Vec<String> = [
                        (&self.cfg.camera_topic, g.len()),
                        (&self.cfg.depth_topic, d.len()),
                    ]
                    .iter()
                    .filter(|(_, n)| *n < mdqn_env::FRAMES_PER_STEP)
                    .map(|(t, n)| format!("{t} ({n} fresh frames)"))
                    .collect();
                    return Err(Error::Silent(
                        if silent.is_empty() {
                            format!(
                                "{} and {}: frames whose stamps do not pair within {:?}",
                                self.cfg.camera_topic,
                                self.cfg.depth_topic,
                                self.cfg.pair_tolerance
                            )
                        } else {
                            silent.join(", ")
                        },
                        self.cfg.frame_timeout,
                    ));
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn say(&self, text: &str) -> Result<(), Error> {
        if let Some(p) = &self.speech {
            p.publish(StringMsg { data: text.into() })?;
        }
        Ok(())
    }

    fn move_joints(&self, names: &[&str], angles: &[f32]) -> Result<(), Error> {
        if let Some(p) = &self.joints {
            p.publish(JointAnglesWithSpeed {
                header: Header {
                    stamp: Time::now(),
                    frame_id: String::new(),
                },
                joint_names: names.iter().map(|s| s.to_string()).collect(),
                joint_angles: angles.to_vec(),
                speed: 0.2,
                relative: 0,
            })?;
        }
        Ok(())
    }

    fn act(&mut self, action: Action) -> Result<Outcome, Error> {
        self.step += 1;
        let q = match self.pending.take() {
            Some((a, q)) if a == action => q,
            _ => Vec::new(),
        };
        let t0 = Time::now();
        let since = Instant::now();
        let decision = Decision {
            step: self.step,
            action: action.index(),
            name: action.name().into(),
            q,
        };
        self.decisions.publish(StringMsg {
            data: serde_json::to_string(&decision).expect("serialisable"),
        })?;
        let arm = ["RShoulderPitch", "RShoulderRoll", "RElbowRoll"];
        match action {
            Action::Wait => {}
            Action::Look => self.move_joints(&["HeadYaw", "HeadPitch"], &[0.0, -0.1])?,
            Action::Wave => {
                self.move_joints(&arm, &[-1.0, -0.3, 1.3])?;
                self.say("Hello")?;
            }
            Action::Handshake => self.move_joints(&arm, &[0.4, -0.2, 0.3])?,
        }
        let obs = self.capture(Some(t0))?;
        let raw = if action == Action::Handshake {
            let mut reading = None;
            loop {
                reading = self
                    .inbox
                    .lock()
                    .expect("lock")
                    .touch
                    .iter()
                    .filter(|(t, v)| *t >= since && *v > 0.0)
                    .map(|(_, v)| *v)
                    .reduce(f64::max)
                    .or(reading);
                if reading.is_some() || since.elapsed() >= self.cfg.handshake_wait {
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            if reading.is_some() {
                self.say("Nice to meet you")?;
            }
            self.move_joints(&arm, &[1.55, -0.12, 0.52])?;
            reading.unwrap_or(-1.0)
        } else {
            if action == Action::Wave {
                self.move_joints(&arm, &[1.55, -0.12, 0.52])?;
            }
            0.0
        };
        {
            let mut ib = self.inbox.lock().expect("lock");
            ib.touch
                .retain(|(t, _)| t.elapsed() < Duration::from_secs(30));
        }
        Ok(Outcome {
            observation: obs,
            raw_reward: raw,
            episode_end: false,
            truth: None,
        })
    }

    /// Messages received per topic: camera, depth, touch.
    pub fn received(&self) -> [u64; 3] {
        self.inbox.lock().expect("lock").received
    }
}

fn env_err(e: Error) -> EnvError {
    match e {
        Error::Silent(topics, t) => EnvError::Peer {
            peer: "ROS 2".into(),
            message: format!("no frames within {t:?} on {topics}: is the robot's driver running, on domain and topics as configured?"),
        },
        other => EnvError::Other(other.to_string()),
    }
}

impl Environment for Ros2Env {
    fn reset(&mut self, _episode: u64) -> Result<(Observation, Option<GroundTruth>), EnvError> {
        self.started = Some(format!("{:.0}", Time::now().seconds()));
        Ok((self.capture(None).map_err(env_err)?, None))
    }

    fn step(&mut self, action: Action) -> Result<Outcome, EnvError> {
        self.act(action).map_err(env_err)
    }

    fn decided(&mut self, action: Action, values: &[f32]) {
        self.pending = Some((action, values.to_vec()));
    }

    fn info(&self) -> EpisodeInfo {
        EpisodeInfo {
            environment: format!(
                "robot:ros2 {} + {}",
                self.cfg.camera_topic, self.cfg.depth_topic
            ),
            place: None,
            scenario: None,
            seed: None,
            started_at: self.started.clone(),
        }
    }
}
