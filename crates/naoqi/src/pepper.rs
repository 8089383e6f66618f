//! Pepper as an mdqn environment, as the original drove it: grey frames
//! from the top camera and depth frames from the depth camera, eight of each
//! captured while the action runs; the four actions through ALMotion,
//! ALTextToSpeech, ALBasicAwareness and ALTracker; the handshake's reward
//! from the right hand's touch sensors (ALMemory) or an external force
//! sensor on a serial port.
//!
//! A lost connection is retried with backoff; the step in flight is then
//! done again from the start, and nothing recorded before it is touched.

use std::time::{Duration, Instant};

use mdqn_env::{Action, EnvError, Environment, EpisodeInfo, GroundTruth, Observation, Outcome};
use mdqn_frames::Frame;
use rand::{Rng, SeedableRng};

use crate::fsr::ForceSensor;
use crate::session::{ConnectOptions, Credentials, Service, Session, TlsTrust};
use crate::{Error, Value};

/// Where the handshake's reward comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum TouchSensor {
    /// Pepper's right-hand touch sensors (ALMemory `HandRight*Touched`);
    /// a touch reads as 100.
    Hand,
    /// A force sensor printing readings on a serial port.
    Serial {
        /// Port path.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

/// How mdqn drives the robot.
#[derive(Clone, Debug, PartialEq)]
pub struct PepperConfig {
    /// `tcp://robot:9559`.
    pub url: String,
    /// User and password, if the robot asks (NAOqi 2.9).
    pub credentials: Option<Credentials>,
    /// The handshake's sensor.
    pub sensor: TouchSensor,
    /// Time between the frames of a step (the original asked for 5 fps).
    pub frame_interval: Duration,
    /// How long a handshake waits for a touch.
    pub handshake_wait: Duration,
    /// Colour space of the depth camera: 17 (16-bit millimetres) or 0 (the
    /// original's 8-bit Y).
    pub depth_colour_space: i32,
    /// Bound on each call.
    pub call_timeout: Duration,
    /// How long to keep reconnecting before giving up.
    pub reconnect_for: Duration,
    /// How a `tcps://` robot's certificate is trusted.
    pub tls: TlsTrust,
}

impl PepperConfig {
    /// The session's options.
    pub fn connect_options(&self) -> ConnectOptions {
        ConnectOptions {
            credentials: self.credentials.clone(),
            timeout: self.call_timeout,
            tls: self.tls.clone(),
        }
    }
}

impl Default for PepperConfig {
    fn default() -> Self {
        PepperConfig {
            url: "tcp://pepper.local:9559".into(),
            credentials: None,
            sensor: TouchSensor::Hand,
            frame_interval: Duration::from_millis(200),
            handshake_wait: Duration::from_secs(4),
            depth_colour_space: 17,
            call_timeout: Duration::from_secs(10),
            reconnect_for: Duration::from_secs(120),
            tls: TlsTrust::default(),
        }
    }
}

/// The services mdqn uses.
pub const SERVICES: [&str; 6] = [
    "ALVideoDevice",
    "ALMotion",
    "ALTextToSpeech",
    "ALMemory",
    "ALBasicAwareness",
    "ALTracker",
];

/// The right hand's touch keys in ALMemory.
pub const HAND_KEYS: [&str; 3] = [
    "HandRightBackTouched",
    "HandRightLeftTouched",
    "HandRightRightTouched",
];

const TOP_CAMERA: i32 = 0;
const DEPTH_CAMERA: i32 = 2;
const QVGA: i32 = 1;
const Y: i32 = 0;
const RGB: i32 = 11;
const DEPTH_MM: i32 = 17;

/// A connection with the services and camera subscriptions.
struct Link {
    video: Service,
    motion: Service,
    tts: Service,
    memory: Service,
    awareness: Option<Service>,
    tracker: Option<Service>,
    gray: String,
    depth: String,
}

impl Link {
    fn open(cfg: &PepperConfig, session: &Session) -> Result<Link, Error> {
        let video = session.service("ALVideoDevice")?;
        let subscribe = |name: &str, cam: i32, cs: i32| -> Result<String, Error> {
            let v = video.call(
                "subscribeCamera",
                &[
                    Value::from(name),
                    Value::Int32(cam),
                    Value::Int32(QVGA),
                    Value::Int32(cs),
                    Value::Int32(5),
                ],
            )?;
            v.as_str()
                .ok_or_else(|| Error::Decode(format!("subscribeCamera returned {v:?}")))
        };
        let gray = subscribe("mdqn_gray", TOP_CAMERA, Y)?;
        let depth = subscribe("mdqn_depth", DEPTH_CAMERA, cfg.depth_colour_space)?;
        Ok(Link {
            motion: session.service("ALMotion")?,
            tts: session.service("ALTextToSpeech")?,
            memory: session.service("ALMemory")?,
            awareness: session.service("ALBasicAwareness").ok(),
            tracker: session.service("ALTracker").ok(),
            video,
            gray,
            depth,
        })
    }

    fn frame(&self, handle: &str) -> Result<Frame, Error> {
        let v = self.video.call("getImageRemote", &[Value::from(handle)])?;
        image_to_frame(&v).map_err(|m| {
            Error::Decode(format!(
                "{handle}: getImageRemote returned an image that {m}"
            ))
        })
    }
}

/// Converts getImageRemote's answer (`[width, height, layers, colour
/// space, seconds, microseconds, bytes, camera, …]`) to a frame: Y as 8-bit
/// grey, RGB to grey, depth (colour space 17) as 16-bit millimetres.
pub fn image_to_frame(v: &Value) -> Result<Frame, String> {
    let f = v.items().ok_or("is not a list")?;
    let int = |i: usize| {
        f.get(i)
            .and_then(Value::as_i64)
            .ok_or(format!("has no field {i}"))
    };
    let (w, h, layers, cs) = (
        int(0)? as usize,
        int(1)? as usize,
        int(2)? as usize,
        int(3)?,
    );
    let bytes = f
        .get(6)
        .and_then(Value::as_bytes)
        .ok_or("has no pixel buffer")?;
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("is {w}x{h}"));
    }
    let n = w * h;
    let want = |k: usize| {
        if bytes.len() == n * k {
            Ok(())
        } else {
            Err(format!(
                "holds {} bytes for {w}x{h}, colour space {cs}, {layers} layers ({} expected)",
                bytes.len(),
                n * k
            ))
        }
    };
    let (bits, pixels): (u8, Vec<u16>) = match cs as i32 {
        Y => {
            want(1)?;
            (8, bytes.iter().map(|&b| b as u16).collect())
        }
        RGB => {
            want(3)?;
            let grey = bytes
                .chunks_exact(3)
                .map(|p| {
                    ((299 * p[0] as u32 + 587 * p[1] as u32 + 114 * p[2] as u32 + 500) / 1000)
                        as u16
                })
                .collect();
            (8, grey)
        }
        DEPTH_MM => {
            want(2)?;
            (
                16,
                bytes
                    .chunks_exact(2)
                    .map(|p| u16::from_le_bytes([p[0], p[1]]))
                    .collect(),
            )
        }
        other => {
            return Err(format!(
                "is in colour space {other}, which mdqn does not read"
            ))
        }
    };
    Ok(Frame {
        width: w,
        height: h,
        bits,
        pixels,
    })
}

/// Pepper, learning to greet.
pub struct Pepper {
    cfg: PepperConfig,
    session: Option<Session>,
    link: Option<Link>,
    fsr: Option<ForceSensor>,
    started: Option<String>,
    rng: rand::rngs::StdRng,
}

fn env_err(e: Error) -> EnvError {
    match e {
        Error::Peer(peer, m) | Error::Remote(peer, m) | Error::Auth(peer, m) => {
            EnvError::Peer { peer, message: m }
        }
        other => EnvError::Other(other.to_string()),
    }
}

fn lost(e: &Error) -> bool {
    matches!(
        e,
        Error::Disconnected(_) | Error::Timeout(..) | Error::Io(_) | Error::Peer(..)
    )
}

impl Pepper {
    /// Connects to the robot (and the force sensor, if configured).
    pub fn connect(cfg: PepperConfig) -> Result<Pepper, EnvError> {
        let fsr = match &cfg.sensor {
            TouchSensor::Serial { path, baud } => {
                Some(ForceSensor::open(path, *baud).map_err(env_err)?)
            }
            TouchSensor::Hand => None,
        };
        Self::with_force_sensor(cfg, fsr)
    }

    /// Connects, with a force sensor already opened (or none).
    pub fn with_force_sensor(
        cfg: PepperConfig,
        fsr: Option<ForceSensor>,
    ) -> Result<Pepper, EnvError> {
        let mut p = Pepper {
            cfg,
            session: None,
            link: None,
            fsr,
            started: None,
            rng: SeedableRng::from_os_rng(),
        };
        p.reconnect(false).map_err(env_err)?;
        Ok(p)
    }

    fn reconnect(&mut self, retry: bool) -> Result<(), Error> {
        self.link = None;
        let session = if retry {
            Session::connect_with_backoff(
                &self.cfg.url,
                &self.cfg.connect_options(),
                self.cfg.reconnect_for,
                |n, e| tracing::warn!("{}: reconnecting (attempt {n}): {e}", self.cfg.url),
            )?
        } else {
            Session::connect(
                &self.cfg.url,
                self.cfg.credentials.as_ref(),
                self.cfg.call_timeout,
            )?
        };
        self.link = Some(Link::open(&self.cfg, &session)?);
        self.session = Some(session);
        Ok(())
    }

    fn link(&self) -> &Link {
        self.link.as_ref().expect("connected")
    }

    /// Does `f`, and where the connection was lost, reconnects and does it
    /// again (once).
    fn with_retry<T>(
        &mut self,
        mut f: impl FnMut(&mut Pepper) -> Result<T, Error>,
    ) -> Result<T, EnvError> {
        match f(self) {
            Err(e) if lost(&e) => {
                tracing::warn!(
                    "{}: {e}; the experiment pauses until the robot is back",
                    self.cfg.url
                );
                self.reconnect(true).map_err(env_err)?;
                tracing::info!("{}: reconnected; redoing the step in flight", self.cfg.url);
                f(self).map_err(env_err)
            }
            r => r.map_err(env_err),
        }
    }

    /// Eight frames of each camera, `frame_interval` apart.
    fn capture(&self) -> Result<Observation, Error> {
        let link = self.link();
        let (mut gray, mut depth) = (Vec::new(), Vec::new());
        for i in 0..mdqn_env::FRAMES_PER_STEP {
            if i > 0 {
                std::thread::sleep(self.cfg.frame_interval);
            }
            gray.push(link.frame(&link.gray)?);
            depth.push(link.frame(&link.depth)?);
        }
        Ok(Observation {
            gray,
            depth,
            time: unix_now(),
        })
    }

    fn joints(&self, names: &[&str], angles: &[f64], seconds: f64) -> Result<(), Error> {
        let names = Value::List(names.iter().map(|&n| Value::from(n)).collect());
        let angles = Value::List(angles.iter().map(|&a| Value::Float(a as f32)).collect());
        let times = Value::List(vec![
            Value::Float(seconds as f32);
            angles.items().map_or(0, |a| a.len())
        ]);
        self.link()
            .motion
            .call(
                "angleInterpolation",
                &[names, angles, times, Value::Bool(true)],
            )
            .map(|_| ())
    }

    fn say(&self, text: &str) -> Result<(), Error> {
        self.link()
            .tts
            .call("say", &[Value::from(text)])
            .map(|_| ())
    }

    /// The right arm back at rest.
    pub fn rest_arm(&self) -> Result<(), Error> {
        self.joints(
            &[
                "RShoulderPitch",
                "RShoulderRoll",
                "RElbowYaw",
                "RElbowRoll",
                "RWristYaw",
            ],
            &[1.55, -0.12, 1.22, 0.52, 0.0],
            1.0,
        )
    }

    /// Stops any motion and returns the arm to rest (on Ctrl-C, and when
    /// the environment is dropped).
    pub fn stop(&self) -> Result<(), Error> {
        self.stopper().stop()
    }

    /// A handle that stops the robot from another thread (a Ctrl-C
    /// handler) while a step runs.
    pub fn stopper(&self) -> Stopper {
        Stopper {
            motion: self.link.as_ref().map(|l| l.motion.clone()),
        }
    }

    /// Whether the right hand is touched now.
    fn hand_touched(&self) -> Result<bool, Error> {
        for k in HAND_KEYS {
            let v = self.link().memory.call("getData", &[Value::from(k)])?;
            if v.as_f64().unwrap_or(0.0) > 0.5 {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Performs `action` while capturing the next state; returns the state
    /// and the raw reward (0; for a handshake −1 without a touch, else the
    /// sensor's reading).
    fn act(&mut self, action: Action) -> Result<(Observation, f64), Error> {
        let glance = (
            self.rng.random_range(-0.5..0.5),
            self.rng.random_range(-0.3..0.2),
        );
        // The motion runs on its own connection thread while the frames
        // are captured, as the original recorded during the action.
        let me: &Pepper = self;
        std::thread::scope(|s| -> Result<(Observation, f64), Error> {
            let motion = s.spawn(|| -> Result<f64, Error> {
                match action {
                    Action::Wait => {
                        me.joints(&["HeadYaw", "HeadPitch"], &[glance.0, glance.1], 1.0)?;
                        Ok(0.0)
                    }
                    Action::Look => {
                        // Face the room, then let awareness find a person.
                        me.joints(&["HeadYaw", "HeadPitch"], &[0.0, -0.1], 0.8)?;
                        if let Some(a) = &me.link().awareness {
                            a.call("setEngagementMode", &[Value::from("FullyEngaged")])?;
                            a.call("setTrackingMode", &[Value::from("Head")])?;
                            for stim in ["People", "Movement", "Sound", "Touch"] {
                                a.call(
                                    "setStimulusDetectionEnabled",
                                    &[Value::from(stim), Value::Bool(true)],
                                )?;
                            }
                            a.call("startAwareness", &[])?;
                        }
                        if let Some(t) = &me.link().tracker {
                            t.call("registerTarget", &[Value::from("Face"), Value::Float(0.1)])?;
                            t.call("track", &[Value::from("Face")])?;
                        }
                        Ok(0.0)
                    }
                    Action::Wave => {
                        let arm = ["RShoulderPitch", "RShoulderRoll", "RElbowRoll"];
                        me.joints(&arm, &[-1.0, -0.3, 1.3], 0.6)?;
                        me.say("Hello")?;
                        me.joints(&arm, &[-1.0, -0.3, 0.4], 0.4)?;
                        me.joints(&arm, &[-1.0, -0.3, 1.3], 0.4)?;
                        me.rest_arm()?;
                        Ok(0.0)
                    }
                    Action::Handshake => {
                        me.joints(
                            &["RShoulderPitch", "RShoulderRoll", "RElbowRoll", "RElbowYaw"],
                            &[0.4, -0.2, 0.3, 1.2],
                            1.0,
                        )?;
                        if let Some(f) = &me.fsr {
                            f.reset_peak();
                        }
                        let start = Instant::now();
                        let mut reading = -1.0;
                        while start.elapsed() < me.cfg.handshake_wait {
                            let touched = match &me.fsr {
                                Some(f) => f.peak()?.filter(|&v| v > 0.0),
                                None => me.hand_touched()?.then_some(100.0),
                            };
                            if let Some(v) = touched {
                                reading = v;
                                break;
                            }
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        if reading > 0.0 {
                            me.say("Nice to meet you")?;
                        }
                        me.rest_arm()?;
                        Ok(reading)
                    }
                }
            });
            let obs = me.capture();
            let reward = motion.join().expect("the motion thread panicked")?;
            if action == Action::Look {
                if let Some(t) = &me.link().tracker {
                    t.call("stopTracker", &[])?;
                    t.call("unregisterAllTargets", &[])?;
                }
                if let Some(a) = &me.link().awareness {
                    a.call("stopAwareness", &[])?;
                }
            }
            Ok((obs?, reward))
        })
    }
}

fn joints(motion: &Service, names: &[&str], angles: &[f64], seconds: f64) -> Result<(), Error> {
    let names = Value::List(names.iter().map(|&n| Value::from(n)).collect());
    let angles = Value::List(angles.iter().map(|&a| Value::Float(a as f32)).collect());
    let times = Value::List(vec![
        Value::Float(seconds as f32);
        angles.items().map_or(0, |a| a.len())
    ]);
    motion
        .call(
            "angleInterpolation",
            &[names, angles, times, Value::Bool(true)],
        )
        .map(|_| ())
}

fn rest(motion: &Service) -> Result<(), Error> {
    joints(
        motion,
        &[
            "RShoulderPitch",
            "RShoulderRoll",
            "RElbowYaw",
            "RElbowRoll",
            "RWristYaw",
        ],
        &[1.55, -0.12, 1.22, 0.52, 0.0],
        1.0,
    )
}

/// Stops the robot's motion and rests its arm, from any thread.
#[derive(Clone)]
pub struct Stopper {
    motion: Option<Service>,
}

impl Stopper {
    /// Stops every move and returns the arm to rest.
    pub fn stop(&self) -> Result<(), Error> {
        let Some(m) = &self.motion else {
            return Ok(());
        };
        if m.has_method("stopMove") {
            m.call("stopMove", &[])?;
        }
        rest(m)
    }
}

impl Drop for Pepper {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            tracing::warn!("{}: could not return the arm to rest: {e}", self.cfg.url);
        }
    }
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl Environment for Pepper {
    fn reset(&mut self, _episode: u64) -> Result<(Observation, Option<GroundTruth>), EnvError> {
        self.started = Some(format!("{:.0}", unix_now()));
        Ok((self.with_retry(|p| p.capture())?, None))
    }

    fn step(&mut self, action: Action) -> Result<Outcome, EnvError> {
        let (obs, raw) = self.with_retry(|p| p.act(action))?;
        Ok(Outcome {
            observation: obs,
            raw_reward: raw,
            episode_end: false,
            truth: None,
        })
    }

    fn info(&self) -> EpisodeInfo {
        EpisodeInfo {
            environment: format!("robot:pepper {}", self.cfg.url),
            place: None,
            scenario: None,
            seed: None,
            started_at: self.started.clone(),
        }
    }
}

/// What `mdqn robot check` reports.
#[derive(Clone, Debug, Default)]
pub struct CheckReport {
    /// Services found.
    pub present: Vec<String>,
    /// Services mdqn needs that are missing.
    pub missing: Vec<String>,
    /// Size of a grey frame, if one came.
    pub gray: Option<(usize, usize, u8)>,
    /// Size of a depth frame, if one came.
    pub depth: Option<(usize, usize, u8)>,
    /// Problems met.
    pub problems: Vec<String>,
}

/// Connects, lists the services mdqn needs, grabs one frame of each camera.
pub fn check(cfg: &PepperConfig) -> Result<CheckReport, Error> {
    let session = Session::connect_with(&cfg.url, &cfg.connect_options())?;
    let all = session.services()?;
    let mut r = CheckReport::default();
    for s in SERVICES {
        if all.iter().any(|x| x == s) {
            r.present.push(s.to_string());
        } else {
            r.missing.push(s.to_string());
        }
    }
    match Link::open(cfg, &session) {
        Ok(link) => {
            for (handle, slot) in [(&link.gray, &mut r.gray), (&link.depth, &mut r.depth)] {
                match link.frame(handle) {
                    Ok(f) => *slot = Some((f.width, f.height, f.bits)),
                    Err(e) => r.problems.push(e.to_string()),
                }
            }
        }
        Err(e) => r.problems.push(e.to_string()),
    }
    Ok(r)
}
