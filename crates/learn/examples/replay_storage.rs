//! The training phase's throughput with the replay memory raw and
//! compressed: one dataset loaded both ways, the same minibatches, repeats
//! interleaved (raw, compressed, compressed, raw, …), medians. Each repeat
//! is what a training phase does with `training.precompute_targets` (the
//! default): max Q̂(s′) of the next states computed once, then minibatch
//! updates of both streams, each minibatch assembled (and decoded) by its
//! own thread while the one before trains.
//!
//! ```sh
//! mdqn train --run runs/gen --episodes 1 --steps 1000 --set training.experience_replays=0
//! cargo run --release -p mdqn-learn --example replay_storage -- runs/gen/dataset.sqlite [minibatches] [repeats]
//! ```

use std::time::Instant;

use anyhow::{Context, Result};
use mdqn_data::replay::{Camera, ReplayConfig, ReplayMemory, Storage};
use mdqn_data::Dataset;
use mdqn_engine::Tensor;
use mdqn_learn::learner::{pipelined, target_max_q};
use mdqn_model::{DqnConfig, Mdqn, Minibatch, NextValues, FRAMES, SIDE};
use rand::SeedableRng;

const MINIBATCH: usize = 25;

/// CPU seconds this process has used (user and system, all threads), from
/// `/proc/self/stat`: on a shared machine the wall clock also counts the
/// others' work.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command's closing parenthesis; utime and stime are
    // the 14th and 15th of the line, in ticks of 1/100 s.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .map(|x| x.parse().unwrap_or(0.0))
        .collect();
    f.get(11)
        .zip(f.get(12))
        .map_or(0.0, |(u, s)| (u + s) / 100.0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// max Q̂(s′) of `next` (in batches of 32, decoded one batch ahead), then
/// the minibatches of `positions`; (seconds of the targets, seconds of
/// the minibatches, CPU seconds of the minibatches).
fn phase(memory: &ReplayMemory, model: &mut Mdqn, positions: &[usize]) -> Result<(f64, f64, f64)> {
    let t0 = Instant::now();
    let mut next: Vec<usize> = positions
        .iter()
        .filter(|&&p| !memory.terminal(p))
        .map(|&p| p + 1)
        .collect();
    next.sort_unstable();
    next.dedup();
    let mut max_q = vec![0.0f32; memory.len_steps()];
    for cam in Camera::BOTH {
        for (p, q) in target_max_q(model, memory, cam, &next)?
            .into_iter()
            .enumerate()
        {
            if let Some(q) = q {
                max_q[p] = q;
            }
        }
    }
    let targets = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let c1 = cpu_seconds();
    let cfg = DqnConfig::default();
    let batches: Vec<&[usize]> = positions.chunks(MINIBATCH).collect();
    pipelined(
        batches,
        |b| {
            // As the learner assembles them: into recycled buffers.
            [Camera::Gray, Camera::Depth].map(|cam| {
                let states = Tensor::for_overwrite(&[b.len(), FRAMES, SIDE, SIDE]);
                memory
                    .batch_without_next_into(b, cam, states.into_vec())
                    .expect("both cameras recorded")
            })
        },
        |b, [g, d]| -> Result<bool> {
            let mb = |batch: mdqn_data::replay::Batch| -> Result<Minibatch> {
                let k = batch.actions.len();
                let q = b
                    .iter()
                    .zip(&batch.terminal)
                    .map(|(&p, &t)| if t { 0.0 } else { max_q[p + 1] })
                    .collect();
                Ok(Minibatch {
                    states: Tensor::from_vec(&[k, FRAMES, SIDE, SIDE], batch.states)?,
                    actions: batch.actions,
                    rewards: batch.rewards,
                    terminal: batch.terminal,
                    next: NextValues::MaxQ(q),
                })
            };
            model.update(Some(mb(g)?), Some(mb(d)?), &cfg)?;
            Ok(true)
        },
    )?;
    Ok((targets, t1.elapsed().as_secs_f64(), cpu_seconds() - c1))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .context("usage: replay_storage DATASET.sqlite [minibatches] [repeats]")?;
    let minibatches: usize = args.get(1).map_or(Ok(40), |s| s.parse())?;
    let repeats: usize = args.get(2).map_or(Ok(5), |s| s.parse())?;
    let ds = Dataset::open_read_only(std::path::Path::new(path))?;
    let load = |storage| -> Result<(ReplayMemory, f64)> {
        let mut m = ReplayMemory::new(ReplayConfig {
            storage,
            ..ReplayConfig::default()
        });
        let t = Instant::now();
        m.load(&ds, &[], None, |_| {})?;
        Ok((m, t.elapsed().as_secs_f64()))
    };
    let (raw, raw_load) = load(Storage::Raw)?;
    let (packed, packed_load) = load(Storage::Compressed)?;
    println!(
        "{} steps; bytes a transition: raw {:.0}, compressed {:.0} ({:.2}x); load {:.1} s / {:.1} s",
        raw.len_steps(),
        raw.bytes_per_transition(),
        packed.bytes_per_transition(),
        raw.bytes_per_transition() / packed.bytes_per_transition(),
        raw_load,
        packed_load
    );
    let mut model = Mdqn::new(1, Default::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let positions = raw.minibuffer(minibatches * MINIBATCH, &mut rng).positions;
    // A warm-up of each.
    for m in [&raw, &packed] {
        phase(
            m,
            &mut model,
            &positions[..positions.len().min(2 * MINIBATCH)],
        )?;
    }
    let (mut targets, mut updates, mut cpu) = (
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
    );
    for r in 0..repeats {
        let order = if r % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let m = if i == 0 { &raw } else { &packed };
            let (t, u, c) = phase(m, &mut model, &positions)?;
            cpu[i].push(1e3 * c / positions.len() as f64);
            let next = positions.iter().filter(|&&p| !m.terminal(p)).count();
            targets[i].push(2.0 * next as f64 / t);
            updates[i].push(positions.len() as f64 / u);
            println!(
                "repeat {r} {:<10} targets {:6.1} states/s   updates {:6.1} samples/s, {:5.2} CPU ms a sample",
                ["raw", "compressed"][i],
                targets[i].last().unwrap(),
                updates[i].last().unwrap(),
                cpu[i].last().unwrap()
            );
        }
    }
    let [tr, tc] = targets.map(|mut v| median(&mut v));
    let [ur, uc] = updates.map(|mut v| median(&mut v));
    let [cr, cc] = cpu.map(|mut v| median(&mut v));
    println!(
        "medians of {repeats}: targets raw {tr:.1}, compressed {tc:.1} states/s ({:+.1} %); \
         updates (batch {MINIBATCH}, both streams) raw {ur:.1}, compressed {uc:.1} samples/s ({:+.1} %); \
         CPU raw {cr:.2}, compressed {cc:.2} ms a sample ({:+.1} %)",
        (tc / tr - 1.0) * 100.0,
        (uc / ur - 1.0) * 100.0,
        (cc / cr - 1.0) * 100.0
    );
    Ok(())
}
