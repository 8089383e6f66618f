//! The paper's evaluation (§V.E, §VI): decisions of the grey stream, the
//! depth stream and their fusion on held-out states, judged against the
//! states' ground truth (the simulator's stand-in for the three judges):
//! accuracy, true positive rate, false positive rate and misclassification
//! rate with handshake as the positive class (Table I), the confusion
//! matrix, and accuracy per scenario.

use std::collections::BTreeMap;

use mdqn_data::replay::StoredStep;
use mdqn_data::{DataError, Dataset, Judgement};
use mdqn_env::{Action, ActionSet, EnvError, Environment, GroundTruth, Observation};
use mdqn_frames::DepthRange;
use mdqn_model::fusion::Normalisation;
use mdqn_model::Mdqn;
use mdqn_sim::{scenario, SimConfig, Simulator};
use serde::{Deserialize, Serialize};

/// First seed of held-out test sets: training never uses these.
pub const TEST_SEED_BASE: u64 = 1_000_000;

/// First seed of the validation set that picks a run's checkpoint: neither
/// the test seeds (Table I must not choose on its own states) nor training's.
pub const VALIDATION_SEED_BASE: u64 = 2_000_000;

/// One judged state.
#[derive(Clone, Debug)]
pub struct TestState {
    /// Scenario it comes from.
    pub scenario: String,
    /// Grey state (8-bit, 8×198×198).
    pub gray: Box<[u8]>,
    /// Depth state.
    pub depth: Box<[u8]>,
    /// Appropriate actions.
    pub truth: ActionSet,
    /// Why they are (the ground truth's rule, or a judge's note).
    pub reason: String,
}

impl TestState {
    fn from_simulator(
        scenario: &str,
        obs: &Observation,
        truth: GroundTruth,
        range: &DepthRange,
    ) -> Self {
        let s = StoredStep::from_frames(0, &obs.gray, &obs.depth, 0, 0.0, false, range);
        TestState {
            scenario: scenario.to_string(),
            gray: s.gray.expect("grey frames"),
            depth: s.depth.expect("depth frames"),
            truth: truth.appropriate,
            reason: truth.reason,
        }
    }
}

/// Visits the states of every catalogued scenario played with its script,
/// for `seeds` seeds from `base`: the scenario's name, the live simulator
/// in that state (rollouts clone it), the state's frames and its truth.
pub fn walk_simulator(
    base: u64,
    seeds: u64,
    mut visit: impl FnMut(&'static str, &Simulator, &Observation, GroundTruth),
) -> Result<(), EnvError> {
    for sc in scenario::CATALOGUE {
        for k in 0..seeds {
            let mut sim = Simulator::new(SimConfig {
                scenario: Some(sc.name.to_string()),
                seed: base + k,
                ..SimConfig::default()
            })?;
            let (mut obs, mut truth) = sim.reset(0)?;
            for step in 1..=sc.steps + 1 {
                visit(sc.name, &sim, &obs, truth.expect("the simulator knows"));
                if step > sc.steps {
                    break;
                }
                let o = sim.step(sc.action(step))?;
                obs = o.observation;
                truth = o.truth;
            }
        }
    }
    Ok(())
}

/// The judged states of [`walk_simulator`] from `base`.
pub fn simulator_set(
    base: u64,
    seeds: u64,
    range: &DepthRange,
) -> Result<Vec<TestState>, EnvError> {
    let mut out = Vec::new();
    walk_simulator(base, seeds, |name, _, obs, truth| {
        out.push(TestState::from_simulator(name, obs, truth, range))
    })?;
    Ok(out)
}

/// The judged states of [`walk_simulator`] from `base`, and the simulator
/// in each of them.
pub fn simulator_set_with_worlds(
    base: u64,
    seeds: u64,
    range: &DepthRange,
) -> Result<(Vec<TestState>, Vec<Simulator>), EnvError> {
    let (mut set, mut worlds) = (Vec::new(), Vec::new());
    walk_simulator(base, seeds, |name, sim, obs, truth| {
        set.push(TestState::from_simulator(name, obs, truth, range));
        worlds.push(sim.clone());
    })?;
    Ok((set, worlds))
}

/// Builds the simulator test set: every catalogued scenario played with its
/// script for `seeds` held-out seeds, every state of it judged. With ten
/// seeds it has about the size of the paper's (560 states of 8 frames).
pub fn simulator_test_set(seeds: u64, range: &DepthRange) -> Result<Vec<TestState>, EnvError> {
    simulator_set(TEST_SEED_BASE, seeds, range)
}

/// The validation set: as the test set, on [`VALIDATION_SEED_BASE`]'s seeds.
pub fn simulator_validation_set(
    seeds: u64,
    range: &DepthRange,
) -> Result<Vec<TestState>, EnvError> {
    simulator_set(VALIDATION_SEED_BASE, seeds, range)
}

/// A test set from a dataset's judged steps (`mdqn dataset judge`, or the
/// simulator's ground truth recorded with each step): each step's state as
/// the replay memory would hold it, with the actions that at least half of
/// its judges found appropriate. Steps on which the judges share no such
/// action are left out; their number is returned with the set.
pub fn dataset_test_set(
    ds: &Dataset,
    range: &DepthRange,
) -> Result<(Vec<TestState>, usize), DataError> {
    let mut by_step: BTreeMap<(i64, i64), Vec<Judgement>> = BTreeMap::new();
    for (e, s, j) in ds.judgements()? {
        by_step.entry((e, s)).or_default().push(j);
    }
    if by_step.is_empty() {
        return Err(DataError::Invalid {
            path: ds.path().to_path_buf(),
            message: "no step is judged: add judgements with `mdqn dataset judge` (or record from the simulator)".into(),
        });
    }
    let names: BTreeMap<i64, String> = ds
        .episodes()?
        .into_iter()
        .map(|x| {
            let m = x.meta;
            let r#where = m.scenario.or(m.place).unwrap_or(m.environment);
            (x.id, format!("day {} ({where})", x.id))
        })
        .collect();
    let mut out = Vec::new();
    let mut skipped = 0;
    for ((e, s), js) in by_step {
        let set = Judgement::majority(&js);
        if set == 0 {
            skipped += 1;
            continue;
        }
        let (gray, depth) = dataset_state(ds, e, s, range)?;
        let reason = if js.iter().all(|j| j.note == js[0].note) && !js[0].note.is_empty() {
            js[0].note.clone()
        } else if js.len() == 1 {
            format!("judged by {}", js[0].judge)
        } else {
            format!("judged by {} people", js.len())
        };
        out.push(TestState {
            scenario: names.get(&e).cloned().unwrap_or_else(|| format!("day {e}")),
            gray,
            depth,
            truth: ActionSet(set),
            reason,
        });
    }
    Ok((out, skipped))
}

/// A state's grey and depth inputs (8-bit, 8×198×198 each).
pub type StatePair = (Box<[u8]>, Box<[u8]>);

/// A dataset step's grey and depth states as the replay memory would hold
/// them; an error naming the step where a camera is missing.
pub fn dataset_state(
    ds: &Dataset,
    episode: i64,
    step: i64,
    range: &DepthRange,
) -> Result<StatePair, DataError> {
    let rec = ds.load_step(episode, step)?;
    let st = StoredStep::from_frames(
        episode, &rec.gray, &rec.depth, rec.action, 0.0, false, range,
    );
    match (st.gray, st.depth) {
        (Some(gray), Some(depth)) => Ok((gray, depth)),
        _ => Err(DataError::Invalid {
            path: ds.path().to_path_buf(),
            message: format!(
                "step {episode}/{step} lacks grey or depth frames; judging the three networks needs both cameras"
            ),
        }),
    }
}

/// Table I's measures for one network.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Measures {
    /// States judged.
    pub states: usize,
    /// Decisions among the appropriate actions.
    pub accuracy: f64,
    /// Handshake chosen where it was appropriate / states where it was.
    pub true_positive_rate: f64,
    /// Handshake chosen where it was not / states where it was not.
    pub false_positive_rate: f64,
    /// 1 − accuracy.
    pub misclassification_rate: f64,
    /// Rows: the decision; columns: the decision where it was appropriate,
    /// else the first appropriate action (so the diagonal is what was right).
    pub confusion: [[usize; 4]; 4],
    /// Accuracy per scenario.
    pub per_scenario: BTreeMap<String, f64>,
    /// Decisions (wait, look, wave, handshake) per reason of the ground
    /// truth: what the network does in each kind of situation.
    pub per_reason: BTreeMap<String, [usize; 4]>,
}

/// The three networks' measures.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Evaluation {
    /// The fusion (MDQN).
    pub fused: Measures,
    /// The grey stream alone.
    pub gray: Measures,
    /// The depth stream alone.
    pub depth: Measures,
    /// Where the streams chose differently: the only states in which the
    /// fusion can do better or worse than a stream (where both choose
    /// alike, the fusion of their values chooses the same).
    pub disagreement: Disagreement,
}

/// The states in which the grey and the depth stream chose different
/// actions, and whose choice was appropriate there.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Disagreement {
    /// States where the streams' choices differ.
    pub states: usize,
    /// Of those, the states where grey's choice was appropriate.
    pub gray_right: usize,
    /// Depth's choice was appropriate.
    pub depth_right: usize,
    /// The fusion's choice was appropriate.
    pub fused_right: usize,
    /// The fusion chose grey's action (where it chose neither stream's,
    /// a third action, it counts in neither `took_*`).
    pub took_gray: usize,
    /// The fusion chose depth's action.
    pub took_depth: usize,
}

impl Disagreement {
    /// One line saying where the fusion won or lost against the streams.
    pub fn text(&self, of: usize) -> String {
        format!(
            "the streams disagree in {} of {of} states; there grey is right in {}, depth in {}, \
             the fusion in {} (it took grey's choice {} times, depth's {})",
            self.states,
            self.gray_right,
            self.depth_right,
            self.fused_right,
            self.took_gray,
            self.took_depth
        )
    }
}

fn measures(decisions: &[(usize, &TestState)]) -> Measures {
    let mut m = Measures {
        states: decisions.len(),
        ..Default::default()
    };
    let (mut correct, mut tp, mut pos, mut fp, mut neg) = (0, 0, 0, 0, 0);
    let mut per: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for &(d, s) in decisions {
        let a = Action::from_index(d).expect("0..4");
        let ok = s.truth.contains(a);
        correct += ok as usize;
        let e = per.entry(s.scenario.clone()).or_default();
        e.0 += ok as usize;
        e.1 += 1;
        m.per_reason.entry(s.reason.clone()).or_default()[d] += 1;
        let positive = s.truth.contains(Action::Handshake);
        if positive {
            pos += 1;
            tp += (a == Action::Handshake) as usize;
        } else {
            neg += 1;
            fp += (a == Action::Handshake) as usize;
        }
        // The column is the decision itself when it was appropriate (the
        // diagonal counts correct decisions), else the first appropriate one.
        let col = if ok {
            d
        } else {
            s.truth.actions().first().map_or(0, |a| a.index())
        };
        m.confusion[d][col] += 1;
    }
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    m.accuracy = ratio(correct, decisions.len());
    m.true_positive_rate = ratio(tp, pos);
    m.false_positive_rate = ratio(fp, neg);
    m.misclassification_rate = 1.0 - m.accuracy;
    m.per_scenario = per
        .into_iter()
        .map(|(k, (c, n))| (k, ratio(c, n)))
        .collect();
    m
}

/// The three networks' decisions on one state: fused, grey, depth.
pub type Decisions = [usize; 3];

/// Each network's decision on each state of a test set.
pub fn decide(
    model: &mut Mdqn,
    set: &[TestState],
    rule: Normalisation,
) -> Result<Vec<Decisions>, mdqn_engine::EngineError> {
    Ok(decisions_with(
        &stream_values(model, set)?,
        MEAN_SHARE,
        rule,
    ))
}

/// The two streams' Q-values on one state: grey, then depth.
pub type StreamValues = [Vec<f32>; 2];

/// Both streams' Q-values on each state of a set.
pub fn stream_values(
    model: &mut Mdqn,
    set: &[TestState],
) -> Result<Vec<StreamValues>, mdqn_engine::EngineError> {
    let tensor = |b: &[u8]| mdqn_model::input_tensor(&[b]);
    set.iter()
        .map(|s| {
            let dec = model.decide(
                Some(tensor(&s.gray)?),
                Some(tensor(&s.depth)?),
                Normalisation::Mean,
            )?;
            Ok([
                dec.gray.expect("a grey state was given"),
                dec.depth.expect("a depth state was given"),
            ])
        })
        .collect()
}

/// The decisions of a fusion that gives the grey stream `gray_share` of
/// the fused values and the depth stream the rest (0.5: the mean of the
/// two), beside each stream's own.
pub fn decisions_with(
    values: &[StreamValues],
    gray_share: f32,
    rule: Normalisation,
) -> Vec<Decisions> {
    use mdqn_model::fusion::{argmax, fuse_weighted};
    values
        .iter()
        .map(|[g, d]| {
            let fused = fuse_weighted(&[(g, gray_share), (d, 1.0 - gray_share)], rule);
            [fused.argmax(), argmax(g), argmax(d)]
        })
        .collect()
}

/// The grey stream's share of the fusion that is the mean of the two.
pub const MEAN_SHARE: f32 = 0.5;

/// A set of states and both streams' values on each of them.
pub type Valued<'a> = (&'a [StreamValues], &'a [TestState]);

/// A checkpoint fused with the grey stream's share most accurate on a
/// validation set ([`fit_gray_share`]), and judged with it on a test set.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Fitted {
    /// The grey stream's share (depth's: the rest).
    pub gray_share: f32,
    /// The measures with it on the validation set.
    pub validation: Evaluation,
    /// The measures with it on the test set.
    pub test: Evaluation,
    /// The mean's measures on the validation set, to compare.
    pub mean_validation: Evaluation,
}

impl Fitted {
    /// Fits the share on `validation` and judges it on `test`.
    pub fn new(validation: Valued, test: Valued, rule: Normalisation) -> Fitted {
        let ((gray_share, fit), mean_validation) = fit(validation.0, validation.1, rule);
        Fitted {
            gray_share,
            validation: fit,
            test: judge(&decisions_with(test.0, gray_share, rule), test.1),
            mean_validation,
        }
    }
}

/// The grey stream's shares of the fusion among which
/// [`fit_gray_share`] chooses: 0 (depth alone) to 1 (grey alone).
pub const GRAY_SHARES: [f32; 11] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];

/// The grey stream's share of the fusion (of [`GRAY_SHARES`]) whose
/// decisions are most accurate on `set` (states `values` were taken on),
/// on a tie the one nearest the mean and then the smaller, and its
/// evaluation there. Fitted on validation states, it weighs each stream
/// by how often it is right rather than equally.
pub fn fit_gray_share(
    values: &[StreamValues],
    set: &[TestState],
    rule: Normalisation,
) -> (f32, Evaluation) {
    fit(values, set, rule).0
}

/// [`fit_gray_share`]'s share and evaluation, and the mean's evaluation.
fn fit(
    values: &[StreamValues],
    set: &[TestState],
    rule: Normalisation,
) -> ((f32, Evaluation), Evaluation) {
    let judged = |w: f32| (w, judge(&decisions_with(values, w, rule), set));
    let mean = judged(MEAN_SHARE);
    // In tenths, so that equal distances from the mean are equal: nearest
    // the mean first, so that a later share must be better to win.
    let mean_at = GRAY_SHARES
        .iter()
        .position(|&w| w == MEAN_SHARE)
        .expect("the mean is one of the shares") as u8;
    let mut tenths: Vec<u8> = (0..GRAY_SHARES.len() as u8).collect();
    tenths.sort_by_key(|&k| (k.abs_diff(mean_at), k));
    let best = tenths
        .into_iter()
        .map(|k| GRAY_SHARES[k as usize])
        .filter(|&w| w != MEAN_SHARE)
        .map(judged)
        .fold(mean.clone(), |best, (w, e)| {
            if e.fused.accuracy > best.1.fused.accuracy {
                (w, e)
            } else {
                best
            }
        });
    (best, mean.1)
}

/// Judges decisions (one per state of `set`, as [`decide`] makes them).
pub fn judge(decisions: &[Decisions], set: &[TestState]) -> Evaluation {
    assert_eq!(decisions.len(), set.len(), "one decision per state");
    let of = |n: usize| -> Vec<(usize, &TestState)> {
        decisions.iter().zip(set).map(|(d, s)| (d[n], s)).collect()
    };
    let mut disagreement = Disagreement::default();
    for (d, s) in decisions.iter().zip(set) {
        let [fused, gray, depth] = *d;
        if gray == depth {
            continue;
        }
        let right = |a: usize| s.truth.contains(Action::from_index(a).expect("0..4")) as usize;
        let x = &mut disagreement;
        x.states += 1;
        x.gray_right += right(gray);
        x.depth_right += right(depth);
        x.fused_right += right(fused);
        x.took_gray += (fused == gray) as usize;
        x.took_depth += (fused == depth) as usize;
    }
    Evaluation {
        fused: measures(&of(0)),
        gray: measures(&of(1)),
        depth: measures(&of(2)),
        disagreement,
    }
}

/// What robots blind to the frames score on a set: always one action, or
/// a uniform random one. A network's accuracy reads against these: where
/// most states call for waiting, waiting always is already accurate.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Baselines {
    /// Accuracy of always choosing each action (wait, look, wave,
    /// handshake).
    pub always: [f64; 4],
    /// The expected accuracy of a uniform random choice.
    pub random: f64,
}

impl Baselines {
    /// The baselines of `set`, judged as [`judge`] judges a network.
    pub fn of(set: &[TestState]) -> Baselines {
        let always = |a: usize| measures(&set.iter().map(|s| (a, s)).collect::<Vec<_>>()).accuracy;
        let always = [0, 1, 2, 3].map(always);
        // A uniform choice is each action a quarter of the time.
        Baselines {
            always,
            random: always.iter().sum::<f64>() / 4.0,
        }
    }

    /// The most accurate blind robot: the action it always chooses (the
    /// first on a tie) and its accuracy.
    pub fn best(&self) -> (Action, f64) {
        let k = (1..4).fold(0, |b, k| {
            if self.always[k] > self.always[b] {
                k
            } else {
                b
            }
        });
        (Action::ALL[k], self.always[k])
    }

    /// One line, e.g. for beside Table I.
    pub fn text(&self) -> String {
        let [w, l, v, h] = self.always.map(|a| 100.0 * a);
        format!(
            "Robots blind to the frames score, on these states: always wait {w:.1} %, always look {l:.1} %, always wave {v:.1} %, always handshake {h:.1} %; a uniform random choice {:.1} % (expected).",
            100.0 * self.random
        )
    }
}

/// Evaluates a model on a test set (the streams' decisions and the fusion's).
pub fn evaluate(
    model: &mut Mdqn,
    set: &[TestState],
    rule: Normalisation,
) -> Result<Evaluation, mdqn_engine::EngineError> {
    Ok(judge(&decide(model, set, rule)?, set))
}

/// The paper's Table I: MDQN, grey, depth.
pub const PAPER_TABLE_I: [[f64; 3]; 4] = [
    [95.3, 85.9, 82.6],
    [90.7, 71.8, 66.2],
    [3.09, 9.4, 11.3],
    [4.6, 14.9, 16.9],
];

/// Table I's rows: the measure, its values (MDQN, grey, depth, in %) and
/// the paper's.
pub fn table_rows(e: &Evaluation) -> [(&'static str, [f64; 3], [f64; 3]); 4] {
    let m = |f: fn(&Measures) -> f64| [f(&e.fused), f(&e.gray), f(&e.depth)].map(|v| 100.0 * v);
    [
        ("Accuracy (%)", m(|x| x.accuracy), PAPER_TABLE_I[0]),
        (
            "True positive rate (%)",
            m(|x| x.true_positive_rate),
            PAPER_TABLE_I[1],
        ),
        (
            "False positive rate (%)",
            m(|x| x.false_positive_rate),
            PAPER_TABLE_I[2],
        ),
        (
            "Misclassification rate (%)",
            m(|x| x.misclassification_rate),
            PAPER_TABLE_I[3],
        ),
    ]
}

/// Table I as text, next to the paper's numbers.
pub fn table(e: &Evaluation) -> String {
    let mut s = format!(
        "{:<28} {:>8} {:>8} {:>8}   | paper: {:>6} {:>6} {:>6}\n",
        "measure", "MDQN", "grey", "depth", "MDQN", "grey", "depth"
    );
    for (name, v, p) in table_rows(e) {
        s += &format!(
            "{:<28} {:>8.1} {:>8.1} {:>8.1}   |        {:>6} {:>6} {:>6}\n",
            name, v[0], v[1], v[2], p[0], p[1], p[2]
        );
    }
    s += &format!("({} test states)\n", e.fused.states);
    s
}

/// Accuracy per scenario of the three networks, one line each.
pub fn per_scenario_text(e: &Evaluation) -> String {
    let mut s = String::from("accuracy per scenario (MDQN / grey / depth):\n");
    for (k, v) in &e.fused.per_scenario {
        s += &format!(
            "  {k:<20} {:>5.1}% {:>5.1}% {:>5.1}%\n",
            100.0 * v,
            100.0 * e.gray.per_scenario[k],
            100.0 * e.depth.per_scenario[k]
        );
    }
    s
}

/// Table I as a Markdown table.
pub fn table_markdown(e: &Evaluation) -> String {
    let mut s = String::from(
        "| measure | MDQN | grey | depth | paper MDQN | paper grey | paper depth |\n|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, v, p) in table_rows(e) {
        s += &format!(
            "| {name} | {:.1} | {:.1} | {:.1} | {} | {} | {} |\n",
            v[0], v[1], v[2], p[0], p[1], p[2]
        );
    }
    s
}

/// What a network decided in each kind of situation (the ground truth's
/// reasons): the situation and its decisions (wait, look, wave,
/// handshake), most frequent situation first.
pub fn situations(m: &Measures) -> Vec<(&str, [usize; 4])> {
    let mut rows: Vec<(&str, [usize; 4])> =
        m.per_reason.iter().map(|(r, d)| (r.as_str(), *d)).collect();
    rows.sort_by_key(|(r, d)| (std::cmp::Reverse(d.iter().sum::<usize>()), *r));
    rows
}

/// [`situations`] as a Markdown table.
pub fn situations_markdown(m: &Measures) -> String {
    let mut md = String::from(
        "| situation (ground truth) | states | wait | look | wave | handshake |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for (reason, d) in situations(m) {
        let n: usize = d.iter().sum();
        md += &format!(
            "| {reason} | {n} | {} | {} | {} | {} |\n",
            d[0], d[1], d[2], d[3]
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(truth: &[Action]) -> TestState {
        TestState {
            scenario: "s".into(),
            gray: Box::new([]),
            depth: Box::new([]),
            truth: ActionSet(truth.iter().fold(0, |m, a| m | 1 << a.index())),
            reason: String::new(),
        }
    }

    #[test]
    fn the_fusion_is_judged_where_the_streams_disagree() {
        use Action::*;
        let set = [
            state(&[Wait]),
            state(&[Handshake]),
            state(&[Wait, Look]),
            state(&[Wave]),
        ];
        // (fused, grey, depth): agreement; fusion takes depth, right;
        // fusion takes grey, right; a third action, wrong.
        let decisions = [[0, 0, 0], [3, 0, 3], [1, 1, 3], [0, 1, 3]];
        let e = judge(&decisions, &set);
        let d = e.disagreement;
        assert_eq!(
            (d.states, d.gray_right, d.depth_right, d.fused_right),
            (3, 1, 1, 2)
        );
        assert_eq!((d.took_gray, d.took_depth), (1, 1));
        assert_eq!(e.fused.accuracy, 0.75);
    }

    #[test]
    fn blind_robots_score_the_share_of_states_their_action_suits() {
        use Action::*;
        let set = [
            state(&[Wait]),
            state(&[Wait, Look]),
            state(&[Wait, Look, Wave]),
            state(&[Handshake]),
        ];
        let b = Baselines::of(&set);
        assert_eq!(b.always, [0.75, 0.5, 0.25, 0.25]);
        // A uniform choice is right in |truth| / 4 of each state's draws.
        assert_eq!(b.random, (1.0 + 2.0 + 3.0 + 1.0) / 16.0);
        assert!(b.text().contains("always wait 75.0 %"), "{}", b.text());
        assert!(b.text().contains("uniform random choice 43.8 %"));
        assert_eq!(b.best(), (Wait, 0.75));
    }

    #[test]
    fn the_fitted_share_follows_the_stream_that_is_right() {
        use Action::*;
        let set = [state(&[Wait]), state(&[Handshake]), state(&[Wait])];
        // Grey sure and wrong on the first two states, depth less sure and
        // right; they agree on the third.
        let values: Vec<StreamValues> = vec![
            [vec![0.0, 0.0, 0.0, 2.0], vec![1.0, 0.0, 0.0, 0.0]],
            [vec![2.0, 0.0, 0.0, 0.0], vec![0.0, 0.0, 0.0, 1.0]],
            [vec![1.0, 0.0, 0.0, 0.0], vec![1.0, 0.0, 0.0, 0.0]],
        ];
        let mean = judge(&decisions_with(&values, 0.5, Normalisation::Mean), &set);
        assert!((mean.fused.accuracy - 1.0 / 3.0).abs() < 1e-12);
        let (w, e) = fit_gray_share(&values, &set, Normalisation::Mean);
        // Depth wins below a grey share of 1/3; of those the nearest the mean.
        assert_eq!(w, 0.3);
        assert_eq!(e.fused.accuracy, 1.0);
        assert_eq!(
            e,
            judge(&decisions_with(&values, w, Normalisation::Mean), &set)
        );
        // Fitted on these states and judged on the same: the fit's measures
        // on both sides, and the mean's beside them.
        let f = Fitted::new((&values, &set), (&values, &set), Normalisation::Mean);
        assert_eq!((f.gray_share, &f.validation, &f.test), (w, &e, &e));
        assert_eq!(
            f.mean_validation,
            judge(&decisions_with(&values, 0.5, Normalisation::Mean), &set)
        );
        assert_ne!(f.mean_validation, e);
        // Where every share does alike, the mean.
        let same: Vec<StreamValues> = vec![values[2].clone(); 3];
        assert_eq!(fit_gray_share(&same, &set, Normalisation::Mean).0, 0.5);
        // Equally far from the mean and equally good: the smaller share.
        // (Grey right only where its share exceeds 0.85, depth only below
        // 0.15: both 0.1 and 0.9 score one of two.)
        let two = [state(&[Wait]), state(&[Look])];
        let apart: Vec<StreamValues> = vec![
            [vec![0.0, 0.0, 0.0, 1.0], vec![0.15, 0.0, 0.0, 0.0]],
            [vec![0.0, 0.15, 0.0, 0.0], vec![0.0, 0.0, 0.0, 1.0]],
        ];
        let (w, e) = fit_gray_share(&apart, &two, Normalisation::Mean);
        assert_eq!((w, e.fused.accuracy), (0.1, 0.5));
        let at = |w| {
            judge(&decisions_with(&apart, w, Normalisation::Mean), &two)
                .fused
                .accuracy
        };
        assert_eq!((at(0.9), at(0.5)), (0.5, 0.0));
        // The mean's decisions are the model's own fusion's.
        assert_eq!(
            decisions_with(&values, 0.5, Normalisation::Softmax)[0],
            [
                mdqn_model::fusion::fuse(&[&values[0][0], &values[0][1]], Normalisation::Softmax)
                    .argmax(),
                3,
                0
            ]
        );
    }
}
