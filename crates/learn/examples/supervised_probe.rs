//! How far can one stream's network get from these frames when it is told
//! the answer? Each stream is trained on a dataset's judged steps with the
//! judge's verdict as its targets (Q = 1 for an appropriate action, 0 for
//! the others, all four outputs regressed, error clipped as the DQN clips
//! its TD error), with the learner's own optimiser, minibatch and learning
//! rate; its Table I on the held-out simulator test set is printed every so
//! many updates. The reinforcement learner cannot do better from the same
//! states in the same number of updates than this supervised bound, so the
//! figures say whether a gap lies in what the frames carry (and how many
//! updates the network needs to read it) or in the reinforcement learning.
//!
//! A trial `bandit[:SCALE[:LR]]` instead teaches each state only the action
//! taken in it, towards the reward it earned (times SCALE), at learning
//! rate LR: the DQN's update with γ = 0 on the same states, so that the
//! trials side by side separate what the reinforcement signal costs from
//! what bootstrapping costs. Switches after either (`bandit:scale=10:clip=0`,
//! see [`Trial`]) change the loss and the optimiser one at a time. Trials
//! run one after another on the loaded states, each from the same initial
//! weights.
//!
//! ```sh
//! mdqn train --run runs/gen --episodes 2 --steps 2000 --set training.experience_replays=0
//! cargo run --release -p mdqn-learn --example supervised_probe -- \
//!     runs/gen/dataset.sqlite [updates] [report-every] [episodes, e.g. 1,2] [trial ...]
//! ```

use std::time::Instant;

use anyhow::{Context, Result};
use mdqn_data::replay::StoredStep;
use mdqn_data::{Dataset, Judgement};
use mdqn_engine::Tensor;
use mdqn_frames::{Camera, DepthRange};
use mdqn_learn::eval::{
    evaluate, per_scenario_text, simulator_test_set, simulator_validation_set, TestState,
};
use mdqn_model::fusion::Normalisation;
use mdqn_model::{Mdqn, RmsPropConfig, RmsPropKind};
use rand::{Rng, SeedableRng};

const MINIBATCH: usize = 25;

/// The action taken in a training state and its learning reward.
type Taken = (usize, f32);

/// The judged steps of `episodes` (all when empty), as the replay memory
/// holds their states.
fn training_set(
    path: &str,
    episodes: &[i64],
    range: &DepthRange,
) -> Result<(Vec<TestState>, Vec<Taken>)> {
    let ds = Dataset::open_read_only(path.as_ref()).with_context(|| path.to_string())?;
    let (mut out, mut taken) = (Vec::new(), Vec::new());
    for (e, s, j) in ds.judgements()? {
        if !episodes.is_empty() && !episodes.contains(&e) {
            continue;
        }
        let set = Judgement::majority([&j]);
        let rec = ds.load_step(e, s)?;
        let st = StoredStep::from_frames(e, &rec.gray, &rec.depth, rec.action, 0.0, false, range);
        let (Some(gray), Some(depth)) = (st.gray, st.depth) else {
            anyhow::bail!("step {e}/{s} lacks a camera");
        };
        taken.push((rec.action as usize, rec.reward as f32));
        out.push(TestState {
            scenario: format!("day {e}"),
            gray,
            depth,
            truth: mdqn_env::ActionSet(set),
            reason: j.note,
        });
    }
    Ok((out, taken))
}

/// One way of training the probe: `supervised` or `bandit`, then
/// `:key=value` switches (positional `:SCALE[:LR]` also read):
/// `scale`, `lr`, `clip` (0: squared error), `eps` (RMSProp's ε),
/// `decay`, `opt` (`centred` or `plain`), `reduce` (`sum` or `mean`) and
/// `batch` (the minibatch).
struct Trial {
    bandit: bool,
    scale: f32,
    clip: f32,
    mean: bool,
    batch: usize,
    rmsprop: RmsPropConfig,
}

impl std::str::FromStr for Trial {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Trial> {
        let usage =
            "supervised|bandit[:key=value...], keys scale lr clip eps decay opt reduce batch";
        let mut parts = s.split(':');
        let bandit = match parts.next() {
            Some("supervised") => false,
            Some("bandit") => true,
            _ => anyhow::bail!("trial {s:?}: {usage}"),
        };
        let mut t = Trial {
            bandit,
            scale: 1.0,
            clip: 1.0,
            mean: false,
            batch: MINIBATCH,
            rmsprop: RmsPropConfig::default(),
        };
        for (i, part) in parts.enumerate() {
            let (key, value) = match part.split_once('=') {
                Some(kv) => kv,
                None if i == 0 => ("scale", part),
                None if i == 1 => ("lr", part),
                None => anyhow::bail!("trial {s:?}: {usage}"),
            };
            let bad = || anyhow::anyhow!("trial {s:?}: bad {key} {value:?}");
            match key {
                "scale" => t.scale = value.parse().map_err(|_| bad())?,
                "lr" => t.rmsprop.lr = value.parse().map_err(|_| bad())?,
                "clip" => t.clip = value.parse().map_err(|_| bad())?,
                "eps" => t.rmsprop.eps = value.parse().map_err(|_| bad())?,
                "decay" => t.rmsprop.decay = value.parse().map_err(|_| bad())?,
                "batch" => t.batch = value.parse().map_err(|_| bad())?,
                "opt" => {
                    t.rmsprop.kind = match value {
                        "centred" => RmsPropKind::Centred,
                        "plain" => RmsPropKind::Plain,
                        _ => return Err(bad()),
                    }
                }
                "reduce" => {
                    t.mean = match value {
                        "sum" => false,
                        "mean" => true,
                        _ => return Err(bad()),
                    }
                }
                _ => anyhow::bail!("trial {s:?}: unknown key {key:?}; {usage}"),
            }
        }
        Ok(t)
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).context(
        "usage: supervised_probe DATASET [updates] [report-every] [episodes] [trial ...]",
    )?;
    let updates: usize = args.get(2).map_or(Ok(4000), |s| s.parse())?;
    let every: usize = args.get(3).map_or(Ok(500), |s| s.parse())?;
    let episodes: Vec<i64> = match args.get(4).filter(|s| !s.is_empty() && *s != "all") {
        Some(s) => s.split(',').map(str::parse).collect::<Result<_, _>>()?,
        None => Vec::new(),
    };
    let mut trials: Vec<Trial> = args
        .get(5..)
        .unwrap_or_default()
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_>>()?;
    if trials.is_empty() {
        trials.push("supervised".parse()?);
    }
    let range = DepthRange::default();
    let t0 = Instant::now();
    let (train, taken) = training_set(path, &episodes, &range)?;
    let test = simulator_test_set(10, &range)?;
    let validation = simulator_validation_set(10, &range)?;
    let mut counts = [0usize; 16];
    for s in &train {
        counts[s.truth.0 as usize] += 1;
    }
    println!(
        "{} training states ({:.0} s to load); {} test, {} validation",
        train.len(),
        t0.elapsed().as_secs_f64(),
        test.len(),
        validation.len()
    );
    for (mask, n) in counts.iter().enumerate().filter(|(_, &n)| n > 0) {
        println!(
            "  judged {:>5}: {n}",
            mdqn_env::ActionSet(mask as u8).letters()
        );
    }
    let report = |model: &mut Mdqn, done: usize, t: &Instant| -> Result<()> {
        let e = evaluate(model, &test, Normalisation::Softmax)?;
        let v = evaluate(model, &validation, Normalisation::Softmax)?;
        // Some of the states it trains on, judged alike: memorising them
        // while the held-out states fall is overfitting.
        let seen = evaluate(
            model,
            &train[..train.len().min(630)],
            Normalisation::Softmax,
        )?;
        println!(
            "{done:>7} | {:5.1} / {:5.1} / {:5.1} ({:5.1}) | {:5.1} / {:5.1} / {:5.1} | {:5.1} | {:.0}",
            100.0 * e.fused.accuracy,
            100.0 * e.gray.accuracy,
            100.0 * e.depth.accuracy,
            100.0 * e.fused.false_positive_rate,
            100.0 * v.fused.accuracy,
            100.0 * v.gray.accuracy,
            100.0 * v.depth.accuracy,
            100.0 * seen.fused.accuracy,
            t.elapsed().as_secs_f64()
        );
        Ok(())
    };
    for trial in &trials {
        let mut model = Mdqn::new(7, trial.rmsprop);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let r = &trial.rmsprop;
        println!(
            "\n{} targets, scale {}, lr {}, clip {}, {:?} RMSProp (ε {}, decay {}), {} of {}",
            if trial.bandit { "bandit" } else { "supervised" },
            trial.scale,
            r.lr,
            trial.clip,
            r.kind,
            r.eps,
            r.decay,
            if trial.mean { "mean" } else { "sum" },
            trial.batch
        );
        println!(
            "updates | test fused / grey / depth (FPR fused) | validation fused / grey / depth | trained-on | s"
        );
        let t = Instant::now();
        report(&mut model, 0, &t)?;
        for done in 1..=updates {
            let picks: Vec<usize> = (0..trial.batch)
                .map(|_| rng.random_range(0..train.len()))
                .collect();
            for cam in [Camera::Gray, Camera::Depth] {
                let states: Vec<&[u8]> = picks
                    .iter()
                    .map(|&i| match cam {
                        Camera::Gray => &train[i].gray[..],
                        Camera::Depth => &train[i].depth[..],
                    })
                    .collect();
                let stream = model.stream_mut(cam);
                let q = stream
                    .online
                    .forward(mdqn_model::input_tensor(&states)?)?
                    .clone();
                let mut grad = Tensor::zeros(q.dims());
                for (k, &i) in picks.iter().enumerate() {
                    let targets: Vec<(usize, f32)> = if trial.bandit {
                        vec![taken[i]]
                    } else {
                        (0..4)
                            .map(|a| (a, f32::from(train[i].truth.0 >> a & 1)))
                            .collect()
                    };
                    for (a, y) in targets {
                        let mut err = q.data()[k * 4 + a] - trial.scale * y;
                        if trial.clip > 0.0 {
                            err = err.clamp(-trial.clip, trial.clip);
                        }
                        if trial.mean {
                            err /= trial.batch as f32;
                        }
                        grad.data_mut()[k * 4 + a] = err;
                    }
                }
                stream.online.zero_grad();
                stream.online.backward(&grad)?;
                stream.optimizer.step(stream.online.as_mut());
            }
            if done % every == 0 {
                report(&mut model, done, &t)?;
            }
        }
        let e = evaluate(&mut model, &test, Normalisation::Softmax)?;
        print!("test seeds: {}", per_scenario_text(&e));
    }
    Ok(())
}
