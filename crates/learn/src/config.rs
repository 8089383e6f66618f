//! The experiment file: every parameter of the paper, with its value as
//! the default (`config/paper.toml`, built in).

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The built-in experiment (the paper's protocol).
pub const PAPER: &str = include_str!("../config/paper.toml");

macro_rules! section {
    ($name:ident { $($field:ident : $ty:ty),* $(,)? }) => {
        /// A section of the experiment file (see `config/paper.toml`).
        #[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
        #[serde(deny_unknown_fields)]
        #[allow(missing_docs)]
        pub struct $name { $(pub $field: $ty),* }
    };
}

/// A setting of a few named values, written in the file as text.
macro_rules! setting {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $text:literal),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
        pub enum $name {
            $($(#[$vm])* #[serde(rename = $text)] $var),+
        }
        impl $name {
            /// This value as the file writes it.
            pub fn as_str(self) -> &'static str {
                match self { $(Self::$var => $text),+ }
            }
        }
        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

setting!(
    /// `experiment.streams`: which streams act and train.
    Streams {
        /// Both, fused to act (the paper's MDQN).
        Both = "both",
        /// The grey stream alone.
        Gray = "gray",
        /// The depth stream alone.
        Depth = "depth",
    }
);
setting!(
    /// `policy.random_actions`: how ε's random actions are drawn.
    RandomActions {
        /// Uniformly at random.
        Uniform = "uniform",
        /// The original's: a fresh permutation every four random steps.
        Permutation = "permutation",
    }
);
setting!(
    /// `policy.fusion`: how the streams' Q-values are normalised to fuse.
    Fusion {
        /// Softmax of each stream's Q-values.
        Softmax = "softmax",
        /// The original's q / sum(q), guarded.
        SumRatio = "sum-ratio",
        /// The Q-values themselves, averaged (mdqn's default).
        Mean = "mean",
    }
);
setting!(
    /// `training.precision`, `policy.precision`: the networks' products.
    PrecisionSetting {
        /// fp32 operands.
        Fp32 = "fp32",
        /// bf16 operands, fp32 accumulation (AMX); elsewhere fp32, the
        /// first two convolutions by Winograd's form with the AVX2 or
        /// portable kernels.
        Bf16 = "bf16",
    }
);
setting!(
    /// `training.gradient`: how per-sample gradients combine.
    Gradient {
        /// Summed, as the original.
        Sum = "sum",
        /// Averaged.
        Mean = "mean",
    }
);
setting!(
    /// `training.optimizer`.
    Optimizer {
        /// The DQN code's centred RMSProp (the original's).
        CentredRmsprop = "centred-rmsprop",
        /// Plain RMSProp.
        Rmsprop = "rmsprop",
    }
);
setting!(
    /// `ros2.preset`: the topic names and messages.
    Ros2Preset {
        /// `/camera/image_raw`, `/camera/depth/image_raw`, `/touch`
        /// (std_msgs/Float32): what `mdqn sim serve --ros2` publishes.
        Generic = "generic",
        /// naoqi_driver2's topics, with speech and joint outputs.
        Pepper = "pepper",
    }
);
setting!(
    /// `ros2.touch`: the touch topic's message.
    Ros2Touch {
        /// The preset's.
        Preset = "",
        /// `naoqi_bridge_msgs/HandTouch`.
        HandTouch = "hand_touch",
        /// `std_msgs/Bool`.
        Bool = "bool",
        /// `std_msgs/Float32`.
        Float32 = "float32",
    }
);
setting!(
    /// `pepper.sensor`: where the handshake's reward comes from.
    PepperSensor {
        /// Pepper's right-hand touch sensors.
        Hand = "hand",
        /// The original's force sensor on a serial port.
        Serial = "serial",
    }
);
setting!(
    /// `environment.kind`: where the robot acts.
    EnvironmentKind {
        /// The built-in social simulator.
        Simulator = "simulator",
        /// Pepper through NAOqi.
        Pepper = "pepper",
        /// Any robot through ROS 2.
        Ros2 = "ros2",
    }
);

section!(Experiment {
    episodes: u64,
    steps_per_episode: u64,
    interaction_period_s: f64,
    seed: u64,
    streams: Streams,
    tensorboard: bool,
    durability: DurabilitySetting,
    start: String
});
section!(Policy {
    epsilon_start: f64,
    epsilon_end: f64,
    epsilon_steps: u64,
    random_actions: RandomActions,
    fusion: Fusion,
    precision: PrecisionSetting
});
section!(Training {
    experience_replays: u64,
    minibuffer: usize,
    minibatch: usize,
    target_sync_episodes: u64,
    target_sync_replays: u64,
    gamma: f32,
    td_clip: f32,
    gradient: Gradient,
    optimizer: Optimizer,
    learning_rate: f32,
    decay: f32,
    rms_epsilon: f32,
    precompute_targets: bool,
    precision: PrecisionSetting,
    checkpoint_every_minibatches: u64,
});
section!(Memory {
    capacity: usize,
    day_end_terminal: bool,
    depth_near_mm: f32,
    depth_far_mm: f32,
    record_states: bool,
    storage: mdqn_data::replay::Storage
});
section!(Reward {
    threshold: f64,
    success: f64,
    penalty: f64,
    cost_look: f64,
    cost_wave: f64,
    cost_handshake: f64,
    scale: f64
});
section!(EnvironmentConfig {
    kind: EnvironmentKind,
    scenario: String,
    behaviour: String
});
section!(Ros2 {
    preset: Ros2Preset,
    domain: u16,
    camera_topic: String,
    depth_topic: String,
    touch_topic: String,
    touch: Ros2Touch,
    action_topic: String,
    pepper_outputs: bool,
    frame_timeout_s: f64,
    pair_tolerance_s: f64,
    handshake_wait_s: f64,
    reliable_cameras: bool
});
section!(Pepper {
    url: String,
    user: String,
    password: String,
    sensor: PepperSensor,
    serial_port: String,
    serial_baud: u32,
    frame_interval_s: f64,
    handshake_wait_s: f64,
    depth_colour_space: i32,
    call_timeout_s: f64,
    reconnect_for_s: f64,
    tls_fingerprint: String,
    tls_insecure: bool
});

section!(Slurm {
    partition: String,
    account: String,
    time: String
});
/// `experiment.durability`: what each recorded step survives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DurabilitySetting {
    /// `full` on a robot (its data cannot be made again), `normal` in the
    /// simulator (a lost step is made again, identically, on resumption).
    Auto,
    /// Every step survives a killed process and a power cut.
    Full,
    /// Every step survives a killed process; a power cut may lose the last.
    Normal,
}

/// A whole experiment.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Episodes, steps, seed, streams.
    pub experiment: Experiment,
    /// Acting.
    pub policy: Policy,
    /// The training phase.
    pub training: Training,
    /// The replay memory.
    pub memory: Memory,
    /// The reward function.
    pub reward: Reward,
    /// Where the robot acts.
    pub environment: EnvironmentConfig,
    /// The robot, where `environment.kind` is `pepper`.
    pub pepper: Pepper,
    /// The ROS 2 graph, where `environment.kind` is `ros2`.
    pub ros2: Ros2,
    /// Where `mdqn sweep --backend slurm` submits its job array (nothing of
    /// the run itself).
    pub slurm: Slurm,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        toml::from_str(PAPER).expect("the built-in experiment parses")
    }
}

/// An experiment file that does not parse or has a wrong value.
#[derive(Debug, thiserror::Error)]
#[error("experiment file {path}: {message}")]
pub struct ConfigError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub message: String,
    /// The file could not be read (a failure of the system, not a wrong
    /// experiment).
    pub unreadable: bool,
}

impl ConfigError {
    /// Whether the experiment is wrong rather than its file unreadable.
    pub fn is_bad_input(&self) -> bool {
        !self.unreadable
    }
}

impl ExperimentConfig {
    /// Reads a file; sections and keys it lacks keep the paper's values.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let err = |message: String, unreadable| ConfigError {
            path: path.display().to_string(),
            message,
            unreadable,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string(), true))?;
        Self::from_toml(&text).map_err(|m| err(m, false))
    }

    /// Reads the experiment a run recorded (its `config.toml`, or a
    /// checkpoint's `experiment` entry). Unlike a new experiment file, a
    /// precision it does not name was fp32 (it was recorded before bf16
    /// existed), a reward without a scale was in the paper's unit, a run
    /// that names no fusion acted by softmax (the default before mean), and
    /// one that names no `target_sync_replays` synced between episodes only.
    pub fn from_recorded_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            path: path.display().to_string(),
            message: e.to_string(),
            unreadable: true,
        })?;
        Self::from_recorded_toml(&text).map_err(|message| ConfigError {
            path: path.display().to_string(),
            message,
            unreadable: false,
        })
    }

    /// [`ExperimentConfig::from_recorded_file`] on the text.
    pub fn from_recorded_toml(text: &str) -> Result<Self, String> {
        let mut cfg = Self::from_toml(text)?;
        let user: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        let names = |section: &str, key: &str| {
            user.get(section)
                .and_then(|s| s.as_table())
                .is_some_and(|t| t.contains_key(key))
        };
        if !names("training", "precision") {
            cfg.training.precision = PrecisionSetting::Fp32;
        }
        if !names("policy", "precision") {
            cfg.policy.precision = PrecisionSetting::Fp32;
        }
        // Rewards were in the paper's unit before they had a scale.
        if !names("reward", "scale") {
            cfg.reward.scale = 1.0;
        }
        if !names("policy", "fusion") {
            cfg.policy.fusion = Fusion::Softmax;
        }
        // The targets were synced between episodes only.
        if !names("training", "target_sync_replays") {
            cfg.training.target_sync_replays = 0;
        }
        Ok(cfg)
    }

    /// Parses TOML over the paper's values.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let base = mdqn_sim::config::overlay(PAPER, text)?;
        let cfg: ExperimentConfig = toml::Value::Table(base)
            .try_into()
            .map_err(|e: toml::de::Error| one_line(&e))?;
        cfg.check()?;
        Ok(cfg)
    }

    /// Sets values by `section.key = value` in order, then checks the
    /// whole (so that, say, both ends of the depth range can move).
    pub fn set_all<S: AsRef<str>>(&mut self, assignments: &[S]) -> Result<(), String> {
        let mut next = self.clone();
        for a in assignments {
            next.assign(a.as_ref())?;
        }
        next.check()?;
        *self = next;
        Ok(())
    }

    /// Sets one value by `section.key = value` (TOML syntax for the value)
    /// and checks the result.
    pub fn set(&mut self, assignment: &str) -> Result<(), String> {
        self.set_all(&[assignment])
    }

    fn assign(&mut self, assignment: &str) -> Result<(), String> {
        let (key, value) = assignment
            .split_once('=')
            .ok_or_else(|| format!("{assignment:?}: expected section.key=value"))?;
        let (section, field) = key
            .trim()
            .split_once('.')
            .ok_or_else(|| format!("{key:?}: expected section.key"))?;
        let (section, field, raw) = (section.trim(), field.trim(), value.trim());
        let current = toml::to_string(self).map_err(|e| e.to_string())?;
        let mut base: toml::Table = toml::from_str(&current).map_err(|e| e.to_string())?;
        let sections: Vec<String> = base.keys().cloned().collect();
        let Some(toml::Value::Table(b)) = base.get_mut(section) else {
            return Err(format!(
                "no section [{section}]{}",
                nearest(section, &sections)
            ));
        };
        let Some(old) = b.get(field) else {
            let fields: Vec<String> = b.keys().map(|f| format!("{section}.{f}")).collect();
            return Err(format!(
                "no setting {section}.{field}{}",
                nearest(&format!("{section}.{field}"), &fields)
            ));
        };
        // A TOML value; for a text setting, bare text too (`policy.fusion=sum-ratio`).
        let val = match toml::from_str::<toml::Table>(&format!("v = {raw}\n")) {
            Ok(mut t) => t.remove("v").expect("parsed v"),
            Err(_) if old.is_str() => toml::Value::String(raw.to_string()),
            Err(e) => return Err(format!("{assignment:?}: {e}")),
        };
        b.insert(field.to_string(), val);
        *self = toml::Value::Table(base)
            .try_into()
            .map_err(|e: toml::de::Error| format!("{assignment:?}: {}", one_line(&e)))?;
        Ok(())
    }

    /// Refuses a setting out of its range, naming it and the range.
    pub fn check(&self) -> Result<(), String> {
        let p = self.experiment.interaction_period_s;
        if !(p.is_finite() && p >= 0.0) {
            return Err(format!(
                "experiment.interaction_period_s = {p}; use seconds (0: steps only)"
            ));
        }
        // (A minibatch larger than its minibuffer, or a minibuffer larger
        // than the memory, takes what there is, as on a run's first day.)
        for (name, v) in [
            ("training.minibatch", self.training.minibatch),
            ("training.minibuffer", self.training.minibuffer),
            ("memory.capacity", self.memory.capacity),
        ] {
            if v == 0 {
                return Err(format!("{name} = 0: use at least 1"));
            }
        }
        self.check_ranges()
    }

    /// Every number within the range where it means something: a NaN, an
    /// infinity or an impossible value would otherwise train silently into
    /// NaN weights or run no episode.
    fn check_ranges(&self) -> Result<(), String> {
        fn within(name: &str, v: f64, ok: impl Fn(f64) -> bool, range: &str) -> Result<(), String> {
            if v.is_finite() && ok(v) {
                Ok(())
            } else {
                Err(format!("{name} = {v}: use {range}"))
            }
        }
        // An f32 setting as written (-0.1, not -0.10000000149011612).
        let written = |v: f32| v.to_string().parse().unwrap_or(v as f64);
        let unit = |v: f64| (0.0..=1.0).contains(&v);
        let positive = |v: f64| v > 0.0;
        let non_negative = |v: f64| v >= 0.0;
        let (e, p, t, m, r) = (
            &self.experiment,
            &self.policy,
            &self.training,
            &self.memory,
            &self.reward,
        );
        if e.episodes == 0 {
            return Err("experiment.episodes = 0: use at least 1".into());
        }
        if e.steps_per_episode == 0 {
            return Err("experiment.steps_per_episode = 0: use at least 1".into());
        }
        within(
            "policy.epsilon_start",
            p.epsilon_start,
            unit,
            "a probability in [0, 1]",
        )?;
        within(
            "policy.epsilon_end",
            p.epsilon_end,
            unit,
            "a probability in [0, 1]",
        )?;
        within(
            "training.gamma",
            written(t.gamma),
            unit,
            "a discount in [0, 1]",
        )?;
        within(
            "training.learning_rate",
            written(t.learning_rate),
            positive,
            "a finite rate > 0",
        )?;
        within(
            "training.decay",
            written(t.decay),
            |v| (0.0..1.0).contains(&v),
            "a decay in [0, 1)",
        )?;
        within(
            "training.rms_epsilon",
            written(t.rms_epsilon),
            positive,
            "a finite value > 0",
        )?;
        within(
            "training.td_clip",
            written(t.td_clip),
            non_negative,
            "a finite bound ≥ 0 (0: no clipping)",
        )?;
        if t.target_sync_episodes == 0 {
            return Err("training.target_sync_episodes = 0: use at least 1".into());
        }
        if t.checkpoint_every_minibatches == 0 {
            return Err("training.checkpoint_every_minibatches = 0: use at least 1".into());
        }
        within(
            "memory.depth_near_mm",
            written(m.depth_near_mm),
            non_negative,
            "millimetres ≥ 0",
        )?;
        within(
            "memory.depth_far_mm",
            written(m.depth_far_mm),
            |v| v > m.depth_near_mm as f64,
            &format!(
                "millimetres beyond memory.depth_near_mm ({})",
                m.depth_near_mm
            ),
        )?;
        within(
            "reward.threshold",
            r.threshold,
            non_negative,
            "a finite signal ≥ 0 (a negative signal is a failure)",
        )?;
        within(
            "reward.penalty",
            r.penalty,
            |v| v <= 0.0,
            "a finite reward ≤ 0 for a failed handshake",
        )?;
        within(
            "reward.success",
            r.success,
            |v| v > r.penalty,
            "a finite reward above reward.penalty",
        )?;
        for (name, v) in [
            ("reward.cost_look", r.cost_look),
            ("reward.cost_wave", r.cost_wave),
            ("reward.cost_handshake", r.cost_handshake),
        ] {
            within(name, v, non_negative, "a finite cost ≥ 0")?;
        }
        within(
            "reward.scale",
            r.scale,
            |v| v > 0.0,
            "a finite factor > 0 (1: the paper's unit)",
        )?;
        for (name, v) in [
            ("pepper.frame_interval_s", self.pepper.frame_interval_s),
            ("pepper.handshake_wait_s", self.pepper.handshake_wait_s),
            ("pepper.call_timeout_s", self.pepper.call_timeout_s),
            ("pepper.reconnect_for_s", self.pepper.reconnect_for_s),
            ("ros2.frame_timeout_s", self.ros2.frame_timeout_s),
            ("ros2.pair_tolerance_s", self.ros2.pair_tolerance_s),
            ("ros2.handshake_wait_s", self.ros2.handshake_wait_s),
        ] {
            within(name, v, non_negative, "seconds ≥ 0")?;
        }
        Ok(())
    }

    /// What each recorded step of this experiment survives.
    pub fn durability(&self) -> mdqn_data::Durability {
        match self.experiment.durability {
            DurabilitySetting::Full => mdqn_data::Durability::Full,
            DurabilitySetting::Normal => mdqn_data::Durability::Normal,
            DurabilitySetting::Auto if self.environment.kind == EnvironmentKind::Simulator => {
                mdqn_data::Durability::Normal
            }
            DurabilitySetting::Auto => mdqn_data::Durability::Full,
        }
    }

    /// How this experiment's frames become the network's input.
    pub fn preprocessor(&self) -> mdqn_frames::Preprocessor {
        mdqn_frames::Preprocessor::new(mdqn_frames::DepthRange {
            near_mm: self.memory.depth_near_mm,
            far_mm: self.memory.depth_far_mm,
        })
    }
    /// Which streams act and learn: (grey, depth).
    pub fn streams_used(&self) -> (bool, bool) {
        match self.experiment.streams {
            Streams::Gray => (true, false),
            Streams::Depth => (false, true),
            Streams::Both => (true, true),
        }
    }

    /// ε over the run's steps.
    pub fn epsilon(&self) -> mdqn_model::policy::LinearEpsilon {
        mdqn_model::policy::LinearEpsilon {
            start: self.policy.epsilon_start,
            end: self.policy.epsilon_end,
            steps: self.policy.epsilon_steps,
        }
    }

    /// The optimiser of both streams.
    pub fn rmsprop(&self) -> mdqn_model::RmsPropConfig {
        let t = &self.training;
        mdqn_model::RmsPropConfig {
            kind: if t.optimizer == Optimizer::Rmsprop {
                mdqn_model::RmsPropKind::Plain
            } else {
                mdqn_model::RmsPropKind::Centred
            },
            lr: t.learning_rate,
            decay: t.decay,
            eps: t.rms_epsilon,
        }
    }

    /// What one minibatch update does.
    pub fn dqn(&self) -> mdqn_model::DqnConfig {
        let t = &self.training;
        mdqn_model::DqnConfig {
            gamma: t.gamma,
            td_clip: (t.td_clip > 0.0).then_some(t.td_clip),
            reduction: if t.gradient == Gradient::Mean {
                mdqn_model::GradReduction::Mean
            } else {
                mdqn_model::GradReduction::Sum
            },
            rmsprop: self.rmsprop(),
        }
    }

    /// The reward rule of the experiment.
    pub fn reward_rule(&self) -> mdqn_data::RewardRule {
        let r = &self.reward;
        mdqn_data::RewardRule {
            threshold: r.threshold,
            success: r.success,
            penalty: r.penalty,
            costs: [0.0, r.cost_look, r.cost_wave, r.cost_handshake],
            scale: r.scale,
        }
    }

    /// The replay memory's settings.
    pub fn replay_config(&self) -> mdqn_data::replay::ReplayConfig {
        mdqn_data::replay::ReplayConfig {
            capacity: self.memory.capacity,
            day_end_terminal: self.memory.day_end_terminal,
            depth_range: self.preprocessor().depth,
            storage: self.memory.storage,
        }
    }

    /// The fusion of the streams' Q-values this experiment acts with.
    pub fn fusion(&self) -> mdqn_model::Normalisation {
        match self.policy.fusion {
            Fusion::SumRatio => mdqn_model::Normalisation::SumRatio,
            Fusion::Softmax => mdqn_model::Normalisation::Softmax,
            Fusion::Mean => mdqn_model::Normalisation::Mean,
        }
    }

    /// The arithmetic of the networks' products in training and in acting.
    pub fn precisions(&self) -> mdqn_model::Precisions {
        let of = |p: PrecisionSetting| match p {
            PrecisionSetting::Fp32 => mdqn_model::Precision::Fp32,
            PrecisionSetting::Bf16 => mdqn_model::Precision::Bf16,
        };
        mdqn_model::Precisions {
            training: of(self.training.precision),
            acting: of(self.policy.precision),
        }
    }

    /// Whether a setting (`section.key`) changes nothing of what a run
    /// learns or records: writing TensorBoard events, and where a sweep
    /// submits its jobs. It may differ between a run and its options.
    pub fn is_bookkeeping(key: &str) -> bool {
        key == "experiment.tensorboard" || key.starts_with("slurm.")
    }

    /// Each setting whose value differs in `other`: (section.key, this
    /// value, the other value), in file order.
    pub fn differences(&self, other: &ExperimentConfig) -> Vec<(String, String, String)> {
        let table = |c: &ExperimentConfig| -> toml::Table {
            toml::from_str(&c.to_toml()).expect("its own TOML parses")
        };
        let (a, b) = (table(self), table(other));
        let mut out = Vec::new();
        for (section, values) in &a {
            let (Some(va), Some(vb)) =
                (values.as_table(), b.get(section).and_then(|v| v.as_table()))
            else {
                continue;
            };
            for (key, x) in va {
                match vb.get(key) {
                    Some(y) if y == x => {}
                    y => out.push((
                        format!("{section}.{key}"),
                        x.to_string(),
                        y.map_or("(absent)".into(), |y| y.to_string()),
                    )),
                }
            }
        }
        out
    }

    /// The TOML text of this configuration.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("serialisable")
    }
}

/// A TOML error on one line ("unknown variant … in `policy.fusion`").
fn one_line(e: &toml::de::Error) -> String {
    e.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// ", did you mean X?" for the candidate nearest `name` (by edit distance),
/// if one is near enough; else nothing.
fn nearest(name: &str, candidates: &[String]) -> String {
    fn distance(a: &str, b: &str) -> usize {
        let b: Vec<char> = b.chars().collect();
        let mut row: Vec<usize> = (0..=b.len()).collect();
        for (i, ca) in a.chars().enumerate() {
            let mut prev = row[0];
            row[0] = i + 1;
            for (j, &cb) in b.iter().enumerate() {
                let here = row[j + 1];
                row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(here + 1);
                prev = here;
            }
        }
        row[b.len()]
    }
    candidates
        .iter()
        .map(|c| (distance(name, c), c))
        .min()
        .filter(|(d, _)| *d <= name.chars().count().div_ceil(3).max(2))
        .map_or(String::new(), |(_, c)| format!("; did you mean {c}?"))
}

#[cfg(test)]
mod tests {
    use super::ExperimentConfig;

    #[test]
    fn text_settings_take_bare_text_and_unknown_keys_suggest_the_nearest() {
        let mut c = ExperimentConfig::default();
        c.set("policy.fusion=sum-ratio").unwrap();
        assert_eq!(c.policy.fusion, super::Fusion::SumRatio);
        c.set("policy.fusion = \"softmax\"").unwrap();
        assert_eq!(c.policy.fusion, super::Fusion::Softmax);
        let e = c.set("policy.fusion=softmx").unwrap_err();
        assert!(e.contains("softmx") && e.contains("sum-ratio"), "{e}");
        let e = c.set("policy.fusoin=softmax").unwrap_err();
        assert!(e.contains("did you mean policy.fusion?"), "{e}");
        let e = c.set("polcy.fusion=softmax").unwrap_err();
        assert!(e.contains("did you mean policy?"), "{e}");
        let e = c.set("training.gamma=fast").unwrap_err();
        assert!(e.contains("training.gamma=fast"), "{e}");
        assert!(c
            .set("policy.zzzzzzzz=1")
            .unwrap_err()
            .ends_with("no setting policy.zzzzzzzz"));
    }
}
