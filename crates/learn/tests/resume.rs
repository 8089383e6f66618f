//! A run stopped at random points and resumed reaches exactly the weights,
//! optimiser state, counters and dataset of a run that never stopped.

use std::cell::Cell;
use std::path::Path;

use mdqn_env::Environment;
use mdqn_learn::{EpisodeFigures, ExperimentConfig, Phase, Run};
use mdqn_model::checkpoint;
use mdqn_sim::{SimConfig, Simulator};

fn small() -> ExperimentConfig {
    let mut c = ExperimentConfig::default();
    c.set_all(&[
        "experiment.episodes=2",
        "experiment.steps_per_episode=6",
        "experiment.seed=7",
        "training.minibuffer=10",
        "training.minibatch=4",
        "training.experience_replays=2",
        "training.checkpoint_every_minibatches=2",
        "memory.capacity=100",
        "policy.epsilon_steps=8",
    ])
    .unwrap();
    c
}

fn env(cfg: &ExperimentConfig) -> Simulator {
    Simulator::new(SimConfig {
        seed: cfg.experiment.seed,
        steps_per_episode: cfg.experiment.steps_per_episode as usize,
        ..SimConfig::default()
    })
    .unwrap()
}

fn finish(dir: &Path, cfg: &ExperimentConfig, stop_after: Option<u64>) -> bool {
    let mut run = Run::open(dir, cfg.clone()).unwrap().quiet();
    let mut e: Box<dyn Environment> = Box::new(env(cfg));
    let calls = Cell::new(0u64);
    let stop = || {
        calls.set(calls.get() + 1);
        stop_after.is_some_and(|k| calls.get() > k)
    };
    run.run(e.as_mut(), &stop).unwrap();
    run.progress().phase == Phase::Done
}

/// A run's end state: every tensor, the counters, and (episode, step, action, raw reward) of each step.
type State = (
    std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    mdqn_model::Counters,
    Vec<(i64, i64, u8, f64)>,
);

fn state(dir: &Path) -> State {
    let l = checkpoint::load(&dir.join("checkpoints/latest.safetensors")).unwrap();
    let ds = mdqn_data::Dataset::open_read_only(&dir.join("dataset.sqlite")).unwrap();
    let mut log = Vec::new();
    for e in ds.episodes().unwrap() {
        for s in ds.steps_of(e.id).unwrap() {
            let r = ds.load_step_logs(e.id, s).unwrap();
            log.push((e.id, s, r.action, r.raw_reward));
        }
    }
    (checkpoint::tensors_of(&l.model), l.model.counters, log)
}

#[test]
fn stopped_and_resumed_runs_equal_an_uninterrupted_one() {
    stopped_and_resumed(&small());
}

/// Also with the targets synced inside a training phase, after each replay;
/// which trains otherwise than syncing between episodes only, while a
/// period of the whole phase is the same as none.
#[test]
fn targets_synced_after_each_replay_resume_and_differ() {
    let mut cfg = small();
    cfg.set("training.target_sync_replays=1").unwrap();
    let each = stopped_and_resumed(&cfg);
    let base = tempfile::tempdir().unwrap();
    let between = trained(&base.path().join("between"), &[] as &[&str]);
    assert!(
        each.0 != between.0,
        "syncing after each replay changed nothing"
    );
    let whole = trained(
        &base.path().join("whole"),
        &["training.target_sync_replays=2"],
    );
    assert!(
        whole == between,
        "a period of the whole phase differs from none"
    );
}

/// Periods of two replays in a phase of three: a resume inside the first
/// period recomputes its targets over both its minibuffers, and the short
/// last period follows a sync inside the phase.
#[test]
fn periods_of_several_replays_resume_alike() {
    let mut cfg = small();
    cfg.set("training.experience_replays=3").unwrap();
    cfg.set("training.target_sync_replays=2").unwrap();
    stopped_and_resumed(&cfg);
}

/// The end state of `small()` with `sets`, run straight in `dir`.
fn trained<S: AsRef<str>>(dir: &Path, sets: &[S]) -> State {
    let mut cfg = small();
    cfg.set_all(sets).unwrap();
    assert!(finish(dir, &cfg, None));
    state(dir)
}

/// Runs `cfg` straight and stopped at random points, asserts they end alike
/// and returns the end state.
fn stopped_and_resumed(cfg: &ExperimentConfig) -> State {
    let base = tempfile::tempdir().unwrap();
    let straight = base.path().join("straight");
    assert!(finish(&straight, cfg, None));
    let want = state(&straight);
    assert_eq!(want.2.len(), 12, "two days of six steps");
    assert!(want.1.updates > 0);
    // Stop after every number of checks from 1 to 30, resuming each time.
    let mut rng = 0x2545_F491u64;
    for trial in 0..3 {
        let dir = base.path().join(format!("stopped_{trial}"));
        let mut stops = 0;
        loop {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            if finish(&dir, cfg, Some(1 + rng % 12)) {
                break;
            }
            stops += 1;
            assert!(stops < 200, "the run makes no progress");
        }
        let got = state(&dir);
        assert!(stops >= 2, "trial {trial} stopped only {stops} times");
        assert_eq!(got.2, want.2, "trial {trial}: the recorded steps differ");
        assert_eq!(got.1, want.1, "trial {trial}: counters differ");
        assert!(
            got.0 == want.0,
            "trial {trial}: weights or optimiser state differ after {stops} stops"
        );
        // Each episode's figures cover its whole phases, whatever the stops.
        let (mine, theirs) = (figures(&dir), figures(&straight));
        assert_eq!(mine.len(), 2, "trial {trial}: one line per episode");
        for (m, t) in mine.iter().zip(&theirs) {
            assert_eq!(
                (
                    m.episode,
                    m.steps,
                    m.updates,
                    m.actions,
                    m.successes,
                    m.failures
                ),
                (
                    t.episode,
                    t.steps,
                    t.updates,
                    t.actions,
                    t.successes,
                    t.failures
                ),
                "trial {trial}"
            );
            for (a, b) in m
                .td_error
                .iter()
                .chain(&m.max_q)
                .zip(t.td_error.iter().chain(&t.max_q))
            {
                assert!(
                    (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                    "trial {trial}: {a} vs {b}"
                );
            }
            assert!(
                m.generation_seconds > 0.0 && m.training_seconds > 0.0,
                "{m:?}"
            );
        }
    }
    want
}

#[test]
fn raw_and_compressed_memories_and_both_durabilities_train_the_same() {
    let base = tempfile::tempdir().unwrap();
    let mut states = Vec::new();
    for (storage, durability) in [("raw", "full"), ("compressed", "normal")] {
        let dir = base.path().join(storage);
        let mut cfg = small();
        cfg.set(&format!("memory.storage=\"{storage}\"")).unwrap();
        cfg.set(&format!("experiment.durability=\"{durability}\""))
            .unwrap();
        let mut run = Run::open(&dir, cfg.clone()).unwrap().quiet();
        run.run(&mut env(&cfg), &|| false).unwrap();
        assert_eq!(run.progress().phase, Phase::Done);
        drop(run);
        states.push(state(&dir));
    }
    assert!(states[0].1.updates > 0);
    assert_eq!(states[0].2, states[1].2, "the recorded steps differ");
    assert_eq!(states[0].1, states[1].1, "counters differ");
    assert!(
        states[0].0 == states[1].0,
        "weights or optimiser state differ"
    );
    // A robot's data cannot be made again: FULL unless told otherwise.
    let mut c = ExperimentConfig::default();
    assert_eq!(c.durability(), mdqn_data::Durability::Normal);
    c.set("environment.kind=\"pepper\"").unwrap();
    assert_eq!(c.durability(), mdqn_data::Durability::Full);
    assert!(ExperimentConfig::default()
        .set("memory.storage=\"zip\"")
        .unwrap_err()
        .contains("compressed"));
}

fn figures(dir: &Path) -> Vec<EpisodeFigures> {
    std::fs::read_to_string(dir.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn an_episode_line_lost_or_cut_short_is_written_whole_on_resumption() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    assert!(finish(&run, &small(), None));
    let log = run.join("episodes.jsonl");
    let whole = std::fs::read_to_string(&log).unwrap();
    // The log as a stop left it; then the run opened twice (the second
    // adds nothing).
    let resumed_from = |left: &str, why: &str| {
        std::fs::write(&log, left).unwrap();
        for _ in 0..2 {
            Run::open(&run, small()).unwrap();
            assert_eq!(std::fs::read_to_string(&log).unwrap(), whole, "{why}");
        }
    };
    let (first, _) = whole.split_once('\n').unwrap();
    resumed_from(
        &format!("{first}\n"),
        "killed between the episode's checkpoint and its line",
    );
    let (before, last) = whole.trim_end().rsplit_once('\n').unwrap();
    resumed_from(
        &format!("{before}\n{}", &last[..last.len() / 2]),
        "the disk filled while the last episode's line was written",
    );
    resumed_from(
        first,
        "whole but for its newline: kept, ended before the next",
    );
}

#[test]
fn settings_are_checked_and_overridable() {
    let mut c = ExperimentConfig::default();
    assert_eq!(c.policy.epsilon_steps, 28_000);
    assert_eq!(c.training.minibuffer, 2000);
    assert_eq!(c.training.minibatch, 25);
    assert_eq!(c.training.experience_replays, 10);
    assert_eq!(c.reward.penalty, -1.0);
    c.set("policy.epsilon_steps=30000").unwrap();
    assert_eq!(c.policy.epsilon_steps, 30_000);
    assert!(c
        .set("policy.fusion=\"average\"")
        .unwrap_err()
        .contains("sum-ratio"));
    assert!(c
        .set("training.nonsense=1")
        .unwrap_err()
        .contains("no setting"));
    let c = ExperimentConfig::from_toml("[memory]\nday_end_terminal = false\n").unwrap();
    assert!(!c.memory.day_end_terminal);
    assert_eq!(c.training.gamma, 0.5);
    assert_eq!(c.reward.scale, 10.0);
    assert_eq!(c.fusion(), mdqn_model::Normalisation::Mean);
    let old = ExperimentConfig::from_recorded_toml("[reward]\npenalty = -0.1\n").unwrap();
    assert_eq!(
        old.reward.scale, 1.0,
        "a run recorded before the scale kept the paper's unit"
    );
    assert_eq!(
        old.fusion(),
        mdqn_model::Normalisation::Softmax,
        "a run recorded before the mean acted by softmax"
    );
    assert_eq!(
        old.training.target_sync_replays, 0,
        "a run recorded before it synced between episodes only"
    );
}

/// (step, terminal, started_at, ended_at) of each step of a day.
fn day_steps(dir: &Path, day: i64) -> Vec<(i64, bool, f64, f64)> {
    let ds = mdqn_data::Dataset::open_read_only(&dir.join("dataset.sqlite")).unwrap();
    ds.steps_of(day)
        .unwrap()
        .into_iter()
        .map(|s| {
            let r = ds.load_step_logs(day, s).unwrap();
            (s, r.terminal, r.started_at.unwrap(), r.ended_at.unwrap())
        })
        .collect()
}

#[test]
fn an_interaction_period_ends_each_day_by_the_clock_even_across_a_stop() {
    let mut cfg = small();
    for s in [
        "experiment.steps_per_episode=100000",
        "experiment.interaction_period_s=2.0",
    ] {
        cfg.set(s).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let open = || Run::open(dir.path(), cfg.clone()).unwrap().quiet();
    let sim = || -> Box<dyn Environment> { Box::new(env(&cfg)) };
    // Stopped a few steps into day 1, and left stopped past its period.
    let calls = Cell::new(0u64);
    open()
        .run(sim().as_mut(), &|| {
            calls.set(calls.get() + 1);
            calls.get() > 2
        })
        .unwrap();
    let before = day_steps(dir.path(), 1);
    assert!(!before.is_empty());
    assert!(!before.iter().any(|s| s.1));
    std::thread::sleep(std::time::Duration::from_millis(2100));
    let mut run = open();
    run.run(sim().as_mut(), &|| false).unwrap();
    assert_eq!(run.progress().phase, Phase::Done);
    // Day 1 ended with the first step after the stop, which is terminal.
    let d1 = day_steps(dir.path(), 1);
    assert_eq!(d1.len(), before.len() + 1, "{d1:?}");
    assert!(d1.last().unwrap().1);
    // Day 2 ran by the clock: its last step is the first to end after the
    // period, the only terminal one.
    let d2 = day_steps(dir.path(), 2);
    let start = d2[0].2;
    let last = d2.last().unwrap();
    assert!(d2.len() >= 2 && d2.len() < 100_000, "{} steps", d2.len());
    assert!(last.1 && d2[..d2.len() - 1].iter().all(|s| !s.1));
    assert!(last.3 - start >= 2.0, "{}", last.3 - start);
    assert!(d2[d2.len() - 2].3 - start < 2.0);
}

#[test]
fn precomputed_targets_train_as_targets_computed_in_each_update() {
    let base = tempfile::tempdir().unwrap();
    // Also with syncs inside a phase: each period's values precomputed.
    for sync in [0, 1] {
        let mut weights = Vec::new();
        for precompute in [true, false] {
            let dir = base.path().join(format!("precompute_{precompute}_{sync}"));
            weights.push(trained(
                &dir,
                &[
                    format!("training.precompute_targets={precompute}"),
                    format!("training.target_sync_replays={sync}"),
                ],
            ));
        }
        assert_alike(&weights[0], &weights[1]);
    }
}

fn assert_alike(a: &State, b: &State) {
    assert_eq!(a.1, b.1, "counters");
    assert_eq!(a.2, b.2, "the recorded steps");
    let mut worst = 0.0f32;
    for (name, (shape, x)) in &a.0 {
        let (s, y) = &b.0[name];
        assert_eq!(shape, s, "{name}");
        for (p, q) in x.iter().zip(y) {
            worst = worst.max((p - q).abs() / p.abs().max(q.abs()).max(1e-3));
        }
    }
    eprintln!("largest relative difference of a tensor element: {worst:e}");
    assert!(
        worst <= 1e-4,
        "precomputing max Q(s') changed training by {worst:e}"
    );
}

/// The simulator with the grey camera blind on every third step, as a
/// robot whose camera drops out: those states have depth only.
struct GreyDropouts {
    sim: Simulator,
    steps: u64,
}

impl GreyDropouts {
    fn drop(&mut self, obs: &mut mdqn_env::Observation) {
        self.steps += 1;
        if self.steps.is_multiple_of(3) {
            obs.gray.clear();
        }
    }
}

impl Environment for GreyDropouts {
    fn reset(
        &mut self,
        episode: u64,
    ) -> Result<(mdqn_env::Observation, Option<mdqn_env::GroundTruth>), mdqn_env::EnvError> {
        let (mut obs, truth) = self.sim.reset(episode)?;
        self.drop(&mut obs);
        Ok((obs, truth))
    }
    fn step(&mut self, action: mdqn_env::Action) -> Result<mdqn_env::Outcome, mdqn_env::EnvError> {
        let mut out = self.sim.step(action)?;
        self.drop(&mut out.observation);
        Ok(out)
    }
    fn info(&self) -> mdqn_env::EpisodeInfo {
        self.sim.info()
    }
}

#[test]
fn precomputed_targets_survive_states_without_a_camera() {
    let base = tempfile::tempdir().unwrap();
    let mut weights = Vec::new();
    for precompute in [true, false] {
        let dir = base.path().join(format!("precompute_{precompute}"));
        let mut cfg = small();
        cfg.set(&format!("training.precompute_targets={precompute}"))
            .unwrap();
        let mut run = Run::open(&dir, cfg.clone()).unwrap().quiet();
        let mut e = GreyDropouts {
            sim: env(&cfg),
            steps: 0,
        };
        run.run(&mut e, &|| false).unwrap();
        weights.push(state(&dir));
    }
    let (a, b) = (&weights[0], &weights[1]);
    assert_eq!(a.1, b.1, "counters");
    let mut worst = 0.0f32;
    for (name, (_, x)) in &a.0 {
        for (p, q) in x.iter().zip(&b.0[name].1) {
            worst = worst.max((p - q).abs() / p.abs().max(q.abs()).max(1e-3));
        }
    }
    assert!(
        worst <= 1e-4,
        "with grey states missing, precomputing max Q(s') changed training by {worst:e}"
    );
}

/// `config/paper-exact.toml` is the paper's reward and discount, one switch
/// away from the defaults, and differs from them in nothing else.
#[test]
fn the_paper_exact_file_is_the_defaults_with_the_papers_reward() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/paper-exact.toml");
    let exact = ExperimentConfig::from_file(&path).unwrap();
    assert_eq!(exact.training.gamma, 0.99);
    assert_eq!(
        (
            exact.reward.cost_look,
            exact.reward.cost_wave,
            exact.reward.cost_handshake
        ),
        (0.0, 0.0, 0.0)
    );
    assert_eq!(exact.reward.scale, 1.0);
    let mut defaults = ExperimentConfig::default();
    defaults.training.gamma = exact.training.gamma;
    defaults.reward = exact.reward.clone();
    assert_eq!(defaults, exact);
}

#[test]
fn a_day_that_ended_early_is_not_extended_when_its_training_is_redone() {
    // Days that a scenario ends before their steps run out.
    let mut cfg = small();
    cfg.set("experiment.steps_per_episode=40").unwrap();
    let sim = |cfg: &ExperimentConfig| {
        Simulator::new(SimConfig {
            seed: cfg.experiment.seed,
            steps_per_episode: 40,
            scenario: Some("standing-in-front".into()),
            ..SimConfig::default()
        })
    };
    let run_to_end = |dir: &Path| {
        let mut run = Run::open(dir, cfg.clone()).unwrap().quiet();
        run.run(&mut sim(&cfg).unwrap(), &|| false).unwrap();
        assert_eq!(run.progress().phase, Phase::Done);
    };
    let tmp = tempfile::tempdir().unwrap();
    let straight = tmp.path().join("straight");
    run_to_end(&straight);
    let want = state(&straight);
    let day2 = want.2.iter().filter(|s| s.0 == 2).count();
    assert!(day2 < 40, "day 2 ran its {day2} steps out");
    // As a rollback leaves it (or a kill after day 2's last step, before
    // its training saved): at day 2's start, with day 2 recorded whole.
    let again = tmp.path().join("again");
    std::fs::create_dir_all(again.join("checkpoints")).unwrap();
    for f in [
        "config.toml",
        "dataset.sqlite",
        "checkpoints/episode_0.safetensors",
    ] {
        std::fs::copy(straight.join(f), again.join(f)).unwrap();
    }
    let first = straight.join("checkpoints/episode_1.safetensors");
    std::fs::copy(&first, again.join("checkpoints/episode_1.safetensors")).unwrap();
    std::fs::copy(&first, again.join("checkpoints/latest.safetensors")).unwrap();
    run_to_end(&again);
    let got = state(&again);
    assert_eq!(got.2, want.2, "the steps recorded differ");
    assert_eq!(got.1, want.1, "the counters differ");
    assert!(got.0 == want.0, "the weights differ");
}
