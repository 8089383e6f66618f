//! Does a stream learn its own days rather than the world? Every episode's
//! checkpoint of a run, judged on a sample of the states it trained on (the
//! run's recorded days, with the simulator's truth) and on a sample of a
//! day it never saw (another run's dataset, e.g. one day of a different
//! seed). A gap that opens over the episodes is overfitting to the days.
//!
//! ```sh
//! mdqn train --run runs/heldout --episodes 1 --steps 800 --seed 99 --set training.experience_replays=0
//! cargo run --release -p mdqn-learn --example overfit_probe -- \
//!     runs/R runs/heldout/dataset.sqlite [states per set] [trained days, e.g. 1,2]
//! ```
//!
//! With `PROBE_REASONS=1` it also prints the grey stream's decisions on the
//! unseen day by situation (which action it takes where it goes wrong).

use std::path::Path;

use anyhow::{Context, Result};
use mdqn_data::{Dataset, Judgement, SIMULATOR_JUDGE};
use mdqn_frames::DepthRange;
use mdqn_learn::eval::{dataset_state, evaluate, TestState};
use mdqn_learn::{CheckpointSettings, ExperimentConfig};
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// `n` steps of `episodes` (all when empty) that the simulator judged,
/// drawn at random.
fn sample(path: &Path, episodes: &[i64], n: usize, range: &DepthRange) -> Result<Vec<TestState>> {
    let ds = Dataset::open_read_only(path).with_context(|| path.display().to_string())?;
    let mut judged: Vec<_> = ds
        .judgements()?
        .into_iter()
        .filter(|(e, _, j)| {
            j.judge == SIMULATOR_JUDGE
                && Judgement::majority([j]) != 0
                && (episodes.is_empty() || episodes.contains(e))
        })
        .collect();
    judged.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(7));
    judged.truncate(n);
    judged
        .into_iter()
        .map(|(e, s, j)| {
            let (gray, depth) = dataset_state(&ds, e, s, range)?;
            Ok(TestState {
                scenario: format!("day {e}"),
                gray,
                depth,
                truth: mdqn_env::ActionSet(Judgement::majority([&j])),
                reason: j.note,
            })
        })
        .collect()
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "overfit_probe RUN HELDOUT_DATASET [states] [days]";
    let run = Path::new(args.get(1).context(usage)?);
    let heldout = Path::new(args.get(2).context(usage)?);
    let n: usize = args.get(3).map_or(Ok(600), |s| s.parse())?;
    let days: Vec<i64> = match args.get(4) {
        Some(s) => s.split(',').map(str::parse).collect::<Result<_, _>>()?,
        None => Vec::new(),
    };
    let cfg = ExperimentConfig::from_recorded_file(&run.join("config.toml"))?;
    let range = cfg.preprocessor().depth;
    let trained = sample(&run.join("dataset.sqlite"), &days, n, &range)?;
    let unseen = sample(heldout, &[], n, &range)?;
    println!(
        "{} trained states (days {:?}), {} unseen; accuracy % grey / depth / fused",
        trained.len(),
        days,
        unseen.len()
    );
    println!("episode  trained: grey depth fused   unseen: grey depth fused");
    for e in 0.. {
        let p = run.join(format!("checkpoints/episode_{e}.safetensors"));
        if !p.exists() {
            break;
        }
        let loaded = mdqn_model::checkpoint::load(&p)?;
        let settings = CheckpointSettings::of(&loaded.metadata).map_err(anyhow::Error::msg)?;
        anyhow::ensure!(
            settings.preprocessor == cfg.preprocessor(),
            "{}: preprocessed otherwise than its run",
            p.display()
        );
        let mut m = loaded.model;
        m.set_precision(settings.precision);
        let a = evaluate(&mut m, &trained, cfg.fusion())?;
        let b = evaluate(&mut m, &unseen, cfg.fusion())?;
        let pc = |x: f64| 100.0 * x;
        println!(
            "{e:7}  {:14.1} {:5.1} {:5.1}   {:12.1} {:5.1} {:5.1}",
            pc(a.gray.accuracy),
            pc(a.depth.accuracy),
            pc(a.fused.accuracy),
            pc(b.gray.accuracy),
            pc(b.depth.accuracy),
            pc(b.fused.accuracy)
        );
        if std::env::var_os("PROBE_REASONS").is_some() {
            for (reason, d) in &b.gray.per_reason {
                println!("         grey on unseen, {reason}: wait/look/wave/handshake {d:?}");
            }
        }
    }
    Ok(())
}
