//! The interface between the robot's world and everything that learns from
//! it: the simulator, a real robot's bridge and a recorded dataset all
//! implement [`Environment`]; the learner and the recorder use only this.
//!
//! A step is what the paper's robot does: execute one of four actions and,
//! while it runs, capture the eight most recent frames of each camera. The
//! environment reports the raw reward signal (the hand's touch sensor); the
//! learner maps it to a learning reward. Nothing here knows about Q-values.

#![warn(missing_docs)]

use mdqn_frames::Frame;

/// Frames per camera in one state.
pub const FRAMES_PER_STEP: usize = mdqn_frames::FRAMES;

/// The robot's four actions (the original's 1…4 are 0…3 here).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Action {
    /// Wait: random head motion, no attempt to engage.
    Wait = 0,
    /// Look towards a human: turn to and track the nearest person.
    Look = 1,
    /// Wave the hand and greet.
    Wave = 2,
    /// Offer a handshake: raise the hand for a few seconds.
    Handshake = 3,
}

impl Action {
    /// All four, in output order.
    pub const ALL: [Action; 4] = [Action::Wait, Action::Look, Action::Wave, Action::Handshake];

    /// The action with index `i` (0…3).
    pub fn from_index(i: usize) -> Option<Action> {
        Self::ALL.get(i).copied()
    }

    /// Its index, 0…3.
    pub fn index(self) -> usize {
        self as usize
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Action::Wait => "wait",
            Action::Look => "look",
            Action::Wave => "wave",
            Action::Handshake => "handshake",
        }
    }

    /// The paper's letter (W, L, H, S).
    pub fn letter(self) -> char {
        ['W', 'L', 'H', 'S'][self as usize]
    }
}

/// A set of actions (for ground truth: more than one can be appropriate).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Hash)]
pub struct ActionSet(pub u8);

impl ActionSet {
    /// The set of the given actions.
    pub fn of(actions: &[Action]) -> ActionSet {
        ActionSet(actions.iter().fold(0, |m, a| m | 1 << *a as u8))
    }
    /// Whether `a` is in the set.
    pub fn contains(self, a: Action) -> bool {
        self.0 & (1 << a as u8) != 0
    }
    /// The actions in the set, in order.
    pub fn actions(self) -> Vec<Action> {
        Action::ALL
            .into_iter()
            .filter(|a| self.contains(*a))
            .collect()
    }
    /// Letters, e.g. `LH`.
    pub fn letters(self) -> String {
        self.actions().iter().map(|a| a.letter()).collect()
    }
}

/// What the cameras saw during a step.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// The eight most recent grey frames (empty for a depth-only robot).
    pub gray: Vec<Frame>,
    /// The eight most recent depth frames (millimetres, 0 = no reading).
    pub depth: Vec<Frame>,
    /// Time of the last frame, seconds since the episode began.
    pub time: f64,
}

/// What the world knows about a state, which the robot does not: used to
/// judge decisions (the simulator's stand-in for the paper's human judges).
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// Actions appropriate in this state.
    pub appropriate: ActionSet,
    /// Why, in words (`engaged person in reach`, `nobody`, …).
    pub reason: String,
}

/// The result of executing an action.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    /// The state after the action (the frames captured while it ran).
    pub observation: Observation,
    /// The raw reward signal: for a handshake, the touch reading (> 0) or
    /// −1 when nobody took the hand; 0 for the other actions.
    pub raw_reward: f64,
    /// Whether the episode (day) is over.
    pub episode_end: bool,
    /// Ground truth of the new state, where the environment knows it.
    pub truth: Option<GroundTruth>,
}

/// How an episode is described in a dataset.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeInfo {
    /// `simulator`, `robot:pepper`, `ros2`, …
    pub environment: String,
    /// Where.
    pub place: Option<String>,
    /// Scenario, for simulated episodes.
    pub scenario: Option<String>,
    /// Seed, for simulated episodes.
    pub seed: Option<i64>,
    /// Time of day or start time, free text.
    pub started_at: Option<String>,
}

/// Errors of an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The robot or peer stopped answering, or answered wrongly.
    #[error("{peer}: {message}")]
    Peer {
        /// Who.
        peer: String,
        /// What happened.
        message: String,
    },
    /// Anything else.
    #[error("{0}")]
    Other(String),
}

/// An environment the robot acts in.
pub trait Environment {
    /// Starts episode `episode` (a day) and returns the first state.
    fn reset(&mut self, episode: u64) -> Result<(Observation, Option<GroundTruth>), EnvError>;

    /// Executes `action`; the frames of the outcome were captured while it ran.
    fn step(&mut self, action: Action) -> Result<Outcome, EnvError>;

    /// Where and what the current episode is.
    fn info(&self) -> EpisodeInfo;

    /// Hears, just before [`Environment::step`], what the agent decided and
    /// the fused values it decided on (empty where it acted at random), for
    /// environments that publish decisions (a robot's graph, a log). The
    /// values are opaque numbers here; the default ignores them.
    fn decided(&mut self, action: Action, values: &[f32]) {
        let _ = (action, values);
    }

    /// Continues episode `episode` after `done` actions were already taken
    /// (a run resumed after a stop) and returns the current state. A real
    /// robot cannot go back in time, so the default starts the episode
    /// afresh; a simulator replays the actions to reach the same state.
    fn resume(
        &mut self,
        episode: u64,
        done: &[Action],
    ) -> Result<(Observation, Option<GroundTruth>), EnvError> {
        let _ = done;
        self.reset(episode)
    }
}

/// Mixes two numbers into a seed (SplitMix64's finaliser): how every part
/// of mdqn derives a generator's seed from a run's seed and a position
/// (episode, step, replay), so that nothing random needs saving.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut x = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}
