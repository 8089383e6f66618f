//! The reward-optimal ceiling (issue 13): which first actions maximise the
//! expected discounted reward from each held-out state, estimated by
//! rollouts of the simulator saved in that state, and how often those
//! actions are the ones the judge accepts. A learner that maximises reward
//! cannot score above this against the judge, whatever it sees.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use indicatif::ProgressBar;
use mdqn_data::RewardRule;
use mdqn_env::{mix_seed, Action, ActionSet};
use mdqn_sim::Simulator;
use rayon::prelude::*;
use serde::Serialize;

use crate::eval::{Decisions, TestState};

/// How rewards further ahead count.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Discount {
    /// γ per step, the paper's.
    PerStep,
    /// γ per second of the robot's time: a semi-MDP, in which a longer
    /// action brings the next reward later.
    PerSecond,
}

impl Discount {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Discount::PerStep => "per-step",
            Discount::PerSecond => "per-second",
        }
    }
}

impl fmt::Display for Discount {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Discount {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "per-step" => Ok(Discount::PerStep),
            "per-second" => Ok(Discount::PerSecond),
            other => Err(format!(
                "discount {other:?}: expected per-step or per-second"
            )),
        }
    }
}

/// Seed base of the rollouts' futures (the same for every first action).
pub const ROLLOUT_SEED: u64 = 0x0AC1_E000;

/// How the oracle estimates values.
#[derive(Clone, Debug, Serialize)]
pub struct OracleConfig {
    /// Rollouts per first action.
    pub rollouts: u64,
    /// Steps of a rollout, the first action's included.
    pub horizon: usize,
    /// γ, per step or per second as `discount` says.
    pub gamma: f64,
    /// How rewards further ahead count.
    pub discount: Discount,
    /// The learning reward.
    #[serde(skip)]
    pub rule: RewardRule,
    /// Rollout k of every state and first action draws its future from
    /// `mix_seed(seed, k)`.
    pub seed: u64,
}

impl OracleConfig {
    /// 64 rollouts of 25 steps, discounted per step.
    pub fn new(rule: RewardRule, gamma: f64) -> Self {
        Self {
            rollouts: 64,
            horizon: 25,
            gamma,
            discount: Discount::PerStep,
            rule,
            seed: ROLLOUT_SEED,
        }
    }
}

/// The discounted return of one rollout: `first`, then the reference
/// policy, from the saved world `sim` with its future drawn from `seed`
/// (a scenario's script ends there: the future is the world's own).
/// A step's reward counts as of the time its step began: γ^h per step,
/// γ^(seconds of the steps before it) per second, as the semi-MDP's target
/// r + γ^τ max Q(s′) would weigh it.
pub fn rollout(sim: &Simulator, first: Action, seed: u64, cfg: &OracleConfig) -> f64 {
    let mut sim = sim.clone();
    sim.reseed(seed);
    sim.end_script();
    let (mut ret, mut weight) = (0.0, 1.0);
    let mut action = first;
    for _ in 0..cfg.horizon {
        let (raw, seconds) = sim.step_unseen(action);
        ret += weight * cfg.rule.reward(raw, action.index());
        weight *= match cfg.discount {
            Discount::PerStep => cfg.gamma,
            Discount::PerSecond => cfg.gamma.powf(seconds),
        };
        action = sim.reference_action();
    }
    ret
}

/// The rollouts' verdict on one state.
#[derive(Clone, Debug, Serialize)]
pub struct StateValues {
    /// Scenario of the state.
    pub scenario: String,
    /// The judge's appropriate actions.
    #[serde(serialize_with = "letters")]
    pub judge: ActionSet,
    /// Mean return of each first action (wait, look, wave, handshake).
    pub value: [f64; 4],
    /// Standard error of the paired difference from the best action's
    /// return (0 for the best itself).
    pub se: [f64; 4],
    /// The reward-optimal actions: within two standard errors of the best.
    #[serde(serialize_with = "letters")]
    pub optimal: ActionSet,
}

fn letters<S: serde::Serializer>(set: &ActionSet, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&set.letters())
}

/// Differences below this count as exact ties (float rounding).
const TIE: f64 = 1e-9;

/// Values every first action from `sim`'s state by paired rollouts.
pub fn state_values(
    sim: &Simulator,
    scenario: &str,
    judge: ActionSet,
    cfg: &OracleConfig,
) -> StateValues {
    let n = cfg.rollouts.max(1);
    let returns: Vec<[f64; 4]> = (0..n)
        .map(|k| {
            let seed = mix_seed(cfg.seed, k);
            Action::ALL.map(|a| rollout(sim, a, seed, cfg))
        })
        .collect();
    let mut value = [0.0; 4];
    for r in &returns {
        for a in 0..4 {
            value[a] += r[a] / n as f64;
        }
    }
    let best = (0..4).fold(0, |b, a| if value[a] > value[b] { a } else { b });
    let mut se = [0.0; 4];
    let mut optimal = ActionSet::default();
    for a in 0..4 {
        let d: Vec<f64> = returns.iter().map(|r| r[best] - r[a]).collect();
        let mean = value[best] - value[a];
        if n > 1 {
            let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            se[a] = (var / n as f64).sqrt();
        }
        if mean <= 2.0 * se[a] + TIE {
            optimal = ActionSet(optimal.0 | (1 << a));
        }
    }
    StateValues {
        scenario: scenario.to_string(),
        judge,
        value,
        se,
        optimal,
    }
}

/// Values every state of `set`, `worlds` holding the simulator in each (in
/// parallel); `bar` counts states.
pub fn values(
    set: &[TestState],
    worlds: &[Simulator],
    cfg: &OracleConfig,
    bar: &ProgressBar,
) -> Vec<StateValues> {
    assert_eq!(set.len(), worlds.len(), "one world per state");
    set.par_iter()
        .zip(worlds)
        .map(|(s, sim)| {
            let v = state_values(sim, &s.scenario, s.truth, cfg);
            bar.inc(1);
            v
        })
        .collect()
}

/// A ceiling over a set of states.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Ceiling {
    /// States.
    pub states: usize,
    /// Mean of |O ∩ J| / |O|: the accuracy of a reward-optimal agent that
    /// breaks ties at random.
    pub ceiling: f64,
    /// Share of states where some reward-optimal action is appropriate.
    pub optimistic: f64,
    /// Share of states where the reward separates the actions (O ≠ all).
    pub separated: f64,
    /// Share of states where one action alone is reward-optimal.
    pub single: f64,
    /// The largest standard error of a difference seen.
    pub max_se: f64,
}

impl Ceiling {
    /// The ceiling of `values`.
    pub fn of<'a>(values: impl IntoIterator<Item = &'a StateValues>) -> Ceiling {
        let mut c = Ceiling::default();
        for v in values {
            let o = v.optimal.actions().len();
            let both = ActionSet(v.optimal.0 & v.judge.0).actions().len();
            c.states += 1;
            c.ceiling += both as f64 / o as f64;
            c.optimistic += (both > 0) as u8 as f64;
            c.separated += (o < 4) as u8 as f64;
            c.single += (o == 1) as u8 as f64;
            c.max_se = v.se.iter().fold(c.max_se, |m, &s| m.max(s));
        }
        if c.states > 0 {
            let n = c.states as f64;
            c.ceiling /= n;
            c.optimistic /= n;
            c.separated /= n;
            c.single /= n;
        }
        c
    }
}

/// The oracle's findings on a test set.
#[derive(Clone, Debug, Serialize)]
pub struct Oracle {
    /// How values were estimated.
    pub config: OracleConfig,
    /// The reward rule, described.
    pub reward: String,
    /// Over all states.
    pub all: Ceiling,
    /// Per scenario.
    pub per_scenario: BTreeMap<String, Ceiling>,
    /// Seconds the rollouts took.
    pub seconds: f64,
    /// Each state's values.
    pub states: Vec<StateValues>,
}

impl Oracle {
    /// Rolls out every state of `set` from its world; `bar` counts states.
    pub fn measure(
        set: &[TestState],
        worlds: &[Simulator],
        cfg: &OracleConfig,
        bar: &ProgressBar,
    ) -> Oracle {
        let start = std::time::Instant::now();
        let states = values(set, worlds, cfg, bar);
        let seconds = start.elapsed().as_secs_f64();
        let mut by: BTreeMap<String, Vec<&StateValues>> = BTreeMap::new();
        for v in &states {
            by.entry(v.scenario.clone()).or_default().push(v);
        }
        Oracle {
            config: cfg.clone(),
            reward: cfg.rule.describe(),
            all: Ceiling::of(&states),
            per_scenario: by.into_iter().map(|(k, v)| (k, Ceiling::of(v))).collect(),
            seconds,
            states,
        }
    }

    /// Which states the reward decides: those where O is not all four.
    pub fn relevant(&self) -> Vec<bool> {
        self.states.iter().map(|v| v.optimal.0 != 0b1111).collect()
    }

    /// The oracle as text.
    pub fn text(&self) -> String {
        let c = &self.all;
        let mut s = format!(
            "oracle: {} states, {} rollouts of {} steps per first action, γ {} {}, reward {}; {:.1} s\n",
            c.states,
            self.config.rollouts,
            self.config.horizon,
            self.config.gamma,
            self.config.discount,
            self.reward,
            self.seconds
        );
        s += &format!(
            "  ceiling (a reward-optimal agent, ties at random): {:.1} %\n",
            100.0 * c.ceiling
        );
        s += &format!(
            "  optimistic ceiling (some reward-optimal action appropriate): {:.1} %\n",
            100.0 * c.optimistic
        );
        s += &format!(
            "  the reward separates the actions in {:.1} % of states, picks one action in {:.1} %\n",
            100.0 * c.separated,
            100.0 * c.single
        );
        s += &format!(
            "  largest standard error of a difference: {:.4}\n",
            c.max_se
        );
        s += "  per scenario: ceiling, states separated, one action\n";
        for (k, c) in &self.per_scenario {
            s += &format!(
                "    {k:<20} {:>5.1} % {:>5.1} % {:>5.1} %  ({} states)\n",
                100.0 * c.ceiling,
                100.0 * c.separated,
                100.0 * c.single,
                c.states
            );
        }
        s
    }
}

/// The networks' accuracy on the decision-relevant states.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Relevant {
    /// Decision-relevant states (O ≠ all four).
    pub states: usize,
    /// Accuracy against the judge: fused, grey, depth.
    pub accuracy: [f64; 3],
    /// Share of decisions that are reward-optimal: fused, grey, depth.
    pub optimal: [f64; 3],
}

impl Relevant {
    /// Scores `decisions` (one per state of the oracle, as
    /// [`crate::eval::decide`] makes them) on the decision-relevant states.
    pub fn of(oracle: &Oracle, decisions: &[Decisions]) -> Relevant {
        assert_eq!(
            oracle.states.len(),
            decisions.len(),
            "one decision per state"
        );
        let mut r = Relevant {
            states: 0,
            accuracy: [0.0; 3],
            optimal: [0.0; 3],
        };
        for (v, d) in oracle.states.iter().zip(decisions) {
            if v.optimal.0 == 0b1111 {
                continue;
            }
            r.states += 1;
            for (n, &i) in d.iter().enumerate() {
                let a = Action::from_index(i).expect("0..4");
                r.accuracy[n] += v.judge.contains(a) as u8 as f64;
                r.optimal[n] += v.optimal.contains(a) as u8 as f64;
            }
        }
        if r.states > 0 {
            for x in r.accuracy.iter_mut().chain(r.optimal.iter_mut()) {
                *x /= r.states as f64;
            }
        }
        r
    }

    /// As text.
    pub fn text(&self) -> String {
        let p = |v: [f64; 3]| v.map(|x| format!("{:.1}", 100.0 * x));
        let [af, ag, ad] = p(self.accuracy);
        let [of, og, od] = p(self.optimal);
        format!(
            "  on the {} decision-relevant states: accuracy MDQN {af} % grey {ag} % depth {ad} %; reward-optimal decisions MDQN {of} % grey {og} % depth {od} %\n",
            self.states
        )
    }
}
