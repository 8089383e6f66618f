//! The behaviour model's parameters, from `config/behaviour.toml` (built in)
//! or a user's file.

use serde::Deserialize;

/// The built-in behaviour file.
pub const DEFAULT_BEHAVIOUR: &str = include_str!("../config/behaviour.toml");

macro_rules! section {
    ($name:ident { $($field:ident : $ty:ty),* $(,)? }) => {
        #[derive(Clone, Debug, Deserialize, PartialEq)]
        #[serde(deny_unknown_fields)]
        #[allow(missing_docs)]
        /// A section of the behaviour file (see `config/behaviour.toml`).
        pub struct $name { $(pub $field: $ty),* }
    };
}

section!(Arrivals {
    rate_per_min: f64,
    group_chance: f64,
    max_people: usize
});
section!(Intentions {
    pass_by: f64,
    approach: f64,
    work_laptop: f64,
    carry: f64,
    phone: f64,
    photo: f64,
    talk: f64,
    approach_hands_full: f64
});
section!(Motion {
    walk_speed: f64,
    approach_speed: f64,
    stop_distance_min: f64,
    stop_distance_max: f64,
    approach_distance_min: f64,
    approach_distance_max: f64,
    front_angle_max: f64,
    sideways_max: f64,
    phone_distance_min: f64,
    phone_distance_max: f64,
    photo_distance_min: f64,
    photo_distance_max: f64,
    talk_distance_min: f64,
    talk_distance_max: f64,
    turn_rate: f64
});
section!(Attention {
    initial_approach: f64,
    initial_other: f64,
    decay: f64,
    look_gain: f64,
    look_range: f64,
    wave_gain: f64,
    wave_range: f64,
    engage_threshold: f64,
    patience_min: f64,
    patience_max: f64,
    leaving_ignore_distance: f64,
    wave_hear_distance: f64,
    hand_gain: f64,
    unwelcome_loss: f64,
    annoyance_gain: f64,
    annoyance_decay: f64,
    refused_annoyance: f64,
});
section!(Handshake {
    take_chance: f64,
    reach: f64,
    facing_deg: f64,
    casual_take_chance: f64,
    stay_chance: f64,
    touch_min: f64,
    touch_max: f64,
    offer_reach: f64
});
section!(Activities {
    approach_min: f64,
    approach_max: f64,
    photo_min: f64,
    photo_max: f64,
    phone_talk_min: f64,
    phone_talk_max: f64,
    laptop_min: f64,
    laptop_max: f64
});
section!(ActionTimes {
    frames_at: FramesAt,
    between: f64,
    wait: f64,
    look: f64,
    wave: f64,
    handshake: f64
});

/// Where in a step the state's eight frames fall.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FramesAt {
    /// The action, then the pause, then the frames: the last 0.8 s before
    /// the next decision, so the next action meets what they show.
    Decision,
    /// The action's last 0.8 s, then the pause (the original system, whose
    /// frames were captured during the action and then sent over the
    /// wireless link): the next action comes `between` seconds after them.
    Action,
}

/// All behaviour parameters.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Behaviour {
    /// How people arrive.
    pub arrivals: Arrivals,
    /// What they come for.
    pub intentions: Intentions,
    /// How they move.
    pub motion: Motion,
    /// How their attention to the robot evolves.
    pub attention: Attention,
    /// When a handshake succeeds.
    pub handshake: Handshake,
    /// How long people stay at what they came for.
    pub activities: Activities,
    /// How long actions take.
    pub actions: ActionTimes,
}

impl Default for Behaviour {
    fn default() -> Self {
        toml::from_str(DEFAULT_BEHAVIOUR).expect("the built-in behaviour file parses")
    }
}

/// A behaviour file that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("behaviour file {path}: {message}")]
pub struct BehaviourError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub message: String,
    /// The file could not be read (a failure of the system, not a wrong
    /// behaviour).
    pub unreadable: bool,
}

impl BehaviourError {
    /// Whether the behaviour is wrong rather than its file unreadable.
    pub fn is_bad_input(&self) -> bool {
        !self.unreadable
    }
}

impl Behaviour {
    /// Reads a behaviour file; keys it lacks keep the built-in values.
    pub fn from_file(path: &std::path::Path) -> Result<Behaviour, BehaviourError> {
        let err = |message: String| BehaviourError {
            path: path.display().to_string(),
            message,
            unreadable: false,
        };
        let text = std::fs::read_to_string(path).map_err(|e| BehaviourError {
            unreadable: true,
            ..err(e.to_string())
        })?;
        let base = overlay(DEFAULT_BEHAVIOUR, &text).map_err(err)?;
        let b: Behaviour = toml::Value::Table(base)
            .try_into()
            .map_err(|e: toml::de::Error| err(e.to_string()))?;
        b.check().map_err(err)?;
        Ok(b)
    }

    /// Refuses values the model cannot run with: chances outside 0…1, and
    /// spans of time or distance that are empty or infinite.
    pub fn check(&self) -> Result<(), String> {
        let chances = [
            ("arrivals.group_chance", self.arrivals.group_chance),
            (
                "intentions.approach_hands_full",
                self.intentions.approach_hands_full,
            ),
            ("handshake.take_chance", self.handshake.take_chance),
            (
                "handshake.casual_take_chance",
                self.handshake.casual_take_chance,
            ),
            ("handshake.stay_chance", self.handshake.stay_chance),
        ];
        for (name, v) in chances {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} = {v} is a chance: it must lie in 0…1"));
            }
        }
        let (a, m) = (&self.activities, &self.motion);
        let (secs, metres) = ("seconds", "metres");
        // (name, min, max, unit, whether min may be 0)
        let spans = [
            (
                "activities.approach",
                a.approach_min,
                a.approach_max,
                secs,
                false,
            ),
            ("activities.photo", a.photo_min, a.photo_max, secs, false),
            (
                "activities.phone_talk",
                a.phone_talk_min,
                a.phone_talk_max,
                secs,
                false,
            ),
            ("activities.laptop", a.laptop_min, a.laptop_max, secs, false),
            (
                "motion.stop_distance",
                m.stop_distance_min,
                m.stop_distance_max,
                metres,
                false,
            ),
            (
                "motion.approach_distance",
                m.approach_distance_min,
                m.approach_distance_max,
                metres,
                false,
            ),
            (
                "motion.photo_distance",
                m.photo_distance_min,
                m.photo_distance_max,
                metres,
                false,
            ),
            (
                "motion.talk_distance",
                m.talk_distance_min,
                m.talk_distance_max,
                metres,
                false,
            ),
            // Callers may stand right at the robot.
            (
                "motion.phone_distance",
                m.phone_distance_min,
                m.phone_distance_max,
                metres,
                true,
            ),
        ];
        let halves = [
            ("motion.front_angle_max", m.front_angle_max, "radians", 1.5),
            ("motion.sideways_max", m.sideways_max, metres, 50.0),
        ];
        for (name, v, unit, limit) in halves {
            // Drawn in f32, as the spans below.
            if !(0.0 < v as f32 && v <= limit) {
                return Err(format!(
                    "{name} = {v}: {unit} either side, with 0 < {name} ≤ {limit}"
                ));
            }
        }
        for (name, min, max, unit, zero_ok) in spans {
            // Drawn in f32: the check is of what will be drawn.
            let (lo, hi) = (min as f32, max as f32);
            let above_floor = if zero_ok { 0.0 <= lo } else { 0.0 < lo };
            if !(above_floor && lo < hi && hi.is_finite()) {
                let floor = if zero_ok { "0 ≤ min" } else { "0 < min" };
                return Err(format!(
                    "{name}_min = {min} and {name}_max = {max}: \
                     {unit}, with {floor} < max, both finite"
                ));
            }
        }
        Ok(())
    }
}

/// A parse error of the TOML `text` on one line, as mdqn's errors are
/// ("line 2, column 9: extra `=`, expected nothing"), where the toml
/// crate's own shows the line under a caret.
fn parse_error(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
    match e.span() {
        Some(span) => {
            let before = text.get(..span.start).unwrap_or(text);
            let line = before.matches('\n').count() + 1;
            let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
            format!("line {line}, column {column}: {message}")
        }
        None => message,
    }
}

/// `user` TOML laid over `base` TOML, section by section: keys `user` lacks
/// keep `base`'s values. (Shared by the behaviour and experiment files.)
pub fn overlay(base: &str, user: &str) -> Result<toml::Table, String> {
    let mut base: toml::Table = toml::from_str(base).map_err(|e| parse_error(base, &e))?;
    let user: toml::Table = toml::from_str(user).map_err(|e| parse_error(user, &e))?;
    for (k, v) in user {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(u)) => b.extend(u),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
    Ok(base)
}
