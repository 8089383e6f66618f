//! What the algorithm hands off: steps on their way to the dataset,
//! minibatches assembled one ahead, progress bars, batched targets.

use indicatif::{ProgressBar, ProgressStyle};
use mdqn_data::replay::{
    Batch, Camera, CompressedStates, Minibuffer, ReplayMemory, StoredStep, STATE_BYTES,
};
use mdqn_data::{Dataset, Judgement, StepRecord};
use mdqn_engine::Tensor;
use mdqn_model::{Minibatch, NextValues, FRAMES, SIDE};

use super::*;

impl Run {
    /// The day in progress, resumed where it stands: the global step
    /// counter (ε) counts every recorded step, and the clock of an
    /// interaction period runs from the day's first recorded step.
    pub(super) fn open_day(&mut self, done: &[i64]) -> Result<Day, LearnError> {
        let e = self.progress.episode;
        let recorded = self.dataset.episodes()?;
        self.model.counters.steps = recorded.iter().map(|x| x.steps as u64).sum();
        let start = match done.first() {
            Some(&s) => self.dataset.load_step_logs(e as i64, s)?.started_at,
            None => None,
        };
        let period = self.cfg.experiment.interaction_period_s;
        let bar = if period > 0.0 {
            let b = self.bar(
                period.ceil() as u64,
                &format!("day {e} data generation (s)"),
            );
            b.set_position(start.map_or(0.0, |t| unix_now() - t).max(0.0) as u64);
            b
        } else {
            let b = self.bar(
                self.cfg.experiment.steps_per_episode,
                &format!("day {e} data generation"),
            );
            b.set_position(done.len() as u64);
            b
        };
        Ok(Day {
            bar,
            period,
            start,
            handshakes: (0, 0),
        })
    }

    pub(super) fn bar(&self, len: u64, what: &str) -> ProgressBar {
        if !self.show_progress {
            return ProgressBar::hidden();
        }
        ProgressBar::new(len).with_style(
            ProgressStyle::with_template(&format!(
                "{what} {{bar:30}} {{pos}}/{{len}} {{elapsed}}<{{eta}} {{msg}}"
            ))
            .expect("template"),
        )
    }
}

/// A data-generation phase's clock and bar. With an interaction period the
/// day ends by the clock, counted from its first step (a day whose period
/// ran out while mdqn was stopped ends with the next step, so that its last
/// recorded step is terminal); the bar shows its seconds, else its steps.
pub(super) struct Day {
    pub(super) bar: ProgressBar,
    period: f64,
    start: Option<f64>,
    /// This process's handshakes of the day: (succeeded, failed).
    pub(super) handshakes: (u64, u64),
}

impl Day {
    /// A step starts now; its start.
    pub(super) fn start_step(&mut self) -> f64 {
        let now = unix_now();
        self.start.get_or_insert(now);
        now
    }

    /// Whether the interaction period has run out by `now`.
    pub(super) fn out_of_time(&self, now: f64) -> bool {
        self.period > 0.0 && self.start.is_some_and(|s| now - s >= self.period)
    }

    /// Counts a step's handshake, if it was one.
    pub(super) fn count(&mut self, action: Action, succeeded: bool, failed: bool) {
        if action == Action::Handshake {
            self.handshakes.0 += succeeded as u64;
            self.handshakes.1 += failed as u64;
        }
    }

    /// The bar after `step`.
    pub(super) fn show(&self, step: u64, epsilon: f64) {
        self.bar.set_position(match self.start {
            Some(s) if self.period > 0.0 => (unix_now() - s) as u64,
            _ => step,
        });
        let (ok, failed) = self.handshakes;
        self.bar.set_message(format!(
            "ε {epsilon:.3}  handshakes {ok} ok / {failed} failed"
        ));
    }
}

/// A step of the data-generation phase on its way to the dataset.
pub(super) struct Commit {
    pub(super) record: StepRecord,
    /// Its preprocessed states, for the replay memory.
    pub(super) stored: StoredStep,
    pub(super) judgement: Option<Judgement>,
}

impl Commit {
    /// The simulator's judgement of a step's state, as the dataset keeps it.
    pub(super) fn judgement(t: &mdqn_env::GroundTruth) -> Judgement {
        Judgement {
            judge: mdqn_data::SIMULATOR_JUDGE.into(),
            appropriate: t.appropriate.0,
            note: t.reason.clone(),
        }
    }

    /// Compresses its states where they are recorded or kept compressed,
    /// commits it, and hands back what the replay memory takes.
    pub(super) fn commit(
        self,
        ds: &mut Dataset,
        preprocessing: &str,
        record_states: bool,
        compress: bool,
    ) -> Result<(StoredStep, CompressedStates), LearnError> {
        let compressed = compress.then(|| self.stored.prepared(preprocessing).compress());
        ds.record_step_compressed(
            &self.record,
            compressed.as_ref().filter(|_| record_states),
            self.judgement.as_ref(),
        )?;
        let blobs = compressed.map_or([None, None], |c| [c.gray, c.depth]);
        Ok((self.stored, blobs))
    }
}

/// A piece of a training phase's work, in order.
pub(super) enum Job<'a> {
    /// Replay r's minibatch b, of these transitions.
    Minibatch(u64, u64, &'a [usize]),
    /// Replay r is done.
    EndOfReplay(u64),
}

impl<'a> Job<'a> {
    /// A phase's work from replay `r0`'s minibatch `b0` on: each replay's
    /// minibatches of its minibuffer, then its end.
    pub(super) fn schedule(
        minibuffers: &'a [Minibuffer],
        (r0, b0): (u64, u64),
        minibatch: usize,
    ) -> Vec<Job<'a>> {
        let mut jobs = Vec::new();
        for (r, mb) in (0u64..).zip(minibuffers).skip(r0 as usize) {
            let start = if r == r0 { b0 } else { 0 };
            for (b, positions) in mb.minibatches(minibatch).enumerate().skip(start as usize) {
                jobs.push(Job::Minibatch(r, b as u64, positions));
            }
            jobs.push(Job::EndOfReplay(r));
        }
        jobs
    }
}

/// A minibatch job's batches of the (grey, depth) streams in use; with
/// max Q̂(s′) precomputed (`targets`) the next states are not assembled.
pub(super) fn assemble(
    memory: &ReplayMemory,
    job: &Job,
    used: (bool, bool),
    targets: [&PhaseTargets; 2],
) -> [Option<Batch>; 2] {
    let Job::Minibatch(_, _, positions) = job else {
        return [None, None];
    };
    let one = |used: bool, cam: Camera, pre: &PhaseTargets| {
        if !used {
            None
        } else if pre.is_some() {
            let states = Tensor::for_overwrite(&[positions.len(), FRAMES, SIDE, SIDE]);
            memory.batch_without_next_into(positions, cam, states.into_vec())
        } else {
            memory.batch(positions, cam)
        }
    };
    [
        one(used.0, Camera::Gray, targets[0]),
        one(used.1, Camera::Depth, targets[1]),
    ]
}

/// A stream's max Q̂(s′) by position, where precomputed for a period of a
/// phase (between two syncs of the targets).
pub(super) type PhaseTargets = Option<Vec<Option<f32>>>;

/// max Q̂(s′) of every next state these minibuffers hold (a period's), for
/// the (grey, depth) streams in use: the target networks are frozen until
/// the next sync, so each is computed once.
pub(super) fn phase_targets(
    model: &mut Mdqn,
    memory: &ReplayMemory,
    minibuffers: &[Minibuffer],
    used: (bool, bool),
) -> Result<(PhaseTargets, PhaseTargets), LearnError> {
    let mut next: Vec<usize> = minibuffers
        .iter()
        .flat_map(|mb| mb.positions.iter())
        .filter(|&&p| !memory.terminal(p))
        .map(|&p| p + 1)
        .collect();
    next.sort_unstable();
    next.dedup();
    let mut of = |used: bool, cam: Camera| {
        used.then(|| target_max_q(model, memory, cam, &next))
            .transpose()
    };
    Ok((of(used.0, Camera::Gray)?, of(used.1, Camera::Depth)?))
}

impl Run {
    /// An exploratory action: uniform from `rng`, or the original's fresh
    /// permutation of the four actions every four steps.
    pub(super) fn random_action(&self, step: u64, rng: &mut ChaCha8Rng) -> usize {
        if self.cfg.policy.random_actions != crate::config::RandomActions::Permutation {
            return rng.random_range(0..4);
        }
        let mut perm = [0usize, 1, 2, 3];
        perm.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(
            self.cfg.experiment.seed,
            mix(0x9E7, step / 4),
        )));
        perm[(step % 4) as usize]
    }
}

/// A stream's minibatch from its assembled batch and, where precomputed,
/// the max Q̂(s′) of every state; `None` where the camera is missing.
pub(super) fn minibatch(
    batch: Option<Batch>,
    positions: &[usize],
    pre: &PhaseTargets,
) -> Result<Option<Minibatch>, LearnError> {
    let Some(batch) = batch else {
        return Ok(None);
    };
    let k = batch.actions.len();
    let next = match pre {
        Some(v) => {
            let q: Option<Vec<f32>> = positions
                .iter()
                .zip(&batch.terminal)
                .map(|(&p, &t)| if t { Some(0.0) } else { v[p + 1] })
                .collect();
            let Some(q) = q else {
                return Ok(None);
            };
            NextValues::MaxQ(q)
        }
        None => NextValues::States(Tensor::from_vec(
            &[k, FRAMES, SIDE, SIDE],
            batch.next_states,
        )?),
    };
    Ok(Some(Minibatch {
        states: Tensor::from_vec(&[k, FRAMES, SIDE, SIDE], batch.states)?,
        actions: batch.actions,
        rewards: batch.rewards,
        terminal: batch.terminal,
        next,
    }))
}

/// Runs `make` on each item in order on a thread of its own, at most one
/// item ahead of `consume`, which gets each item with what `make` made of
/// it: a minibatch's states are assembled (and decoded) while the one before
/// trains, and the results are exactly those of doing it in turn. `consume`
/// returning false (stopped) or an error ends it early; that is returned.
pub fn pipelined<I: Send, T: Send, E>(
    items: Vec<I>,
    make: impl Fn(&I) -> T + Sync,
    mut consume: impl FnMut(I, T) -> Result<bool, E>,
) -> Result<bool, E> {
    std::thread::scope(|scope| {
        // One made and waiting, one being made.
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let make = &make;
        scope.spawn(move || {
            for item in items {
                let made = make(&item);
                if tx.send((item, made)).is_err() {
                    return;
                }
            }
        });
        for (item, made) in rx {
            if !consume(item, made)? {
                return Ok(false);
            }
        }
        Ok(true)
    })
}

pub(super) fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Commits each step of a data-generation phase by a thread with its own
/// connection while the next one is decided and simulated. A step counts
/// (enters the replay memory) once its commit has returned, and the phase
/// ends only when the last one has.
pub(super) struct Recorder {
    jobs: Option<std::sync::mpsc::SyncSender<Commit>>,
    done: std::sync::mpsc::Receiver<Result<(StoredStep, CompressedStates), LearnError>>,
    thread: Option<std::thread::JoinHandle<()>>,
    in_flight: bool,
}

impl Recorder {
    /// A committing thread on its own connection to `dataset`.
    pub(super) fn start(
        dataset: &Dataset,
        durability: mdqn_data::Durability,
        preprocessing: String,
        record_states: bool,
        compressed_memory: bool,
    ) -> Result<Recorder, LearnError> {
        let mut writer = Dataset::open(dataset.path())?;
        writer.set_durability(durability)?;
        let compress = record_states || compressed_memory;
        let (job_tx, job_rx) = std::sync::mpsc::sync_channel::<Commit>(1);
        let (done_tx, done_rx) = std::sync::mpsc::sync_channel(1);
        let thread = std::thread::spawn(move || {
            for job in job_rx {
                let r = job.commit(&mut writer, &preprocessing, record_states, compress);
                if done_tx.send(r).is_err() {
                    return;
                }
            }
        });
        Ok(Recorder {
            jobs: Some(job_tx),
            done: done_rx,
            thread: Some(thread),
            in_flight: false,
        })
    }

    /// The step in flight, once committed, into `memory`.
    fn settle(&mut self, memory: &mut ReplayMemory) -> Result<(), LearnError> {
        if std::mem::take(&mut self.in_flight) {
            let (stored, blobs) = self
                .done
                .recv()
                .expect("the committing thread answers each step")?;
            memory.push_compressed(stored, blobs);
        }
        Ok(())
    }

    /// Sends a step to be committed, after the step before has been.
    pub(super) fn record(
        &mut self,
        job: Commit,
        memory: &mut ReplayMemory,
    ) -> Result<(), LearnError> {
        self.settle(memory)?;
        self.jobs
            .as_ref()
            .expect("open until finished")
            .send(job)
            .expect("the committing thread takes each step");
        self.in_flight = true;
        Ok(())
    }

    /// Waits for the last step's commit; the thread ends.
    pub(super) fn finish(mut self, memory: &mut ReplayMemory) -> Result<(), LearnError> {
        self.settle(memory)
    }
}

impl Drop for Recorder {
    /// The thread ends once its last step is committed, also when the
    /// phase stopped early or by an error (that step is whole).
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// max Q̂(s′) of the states at `positions` of `memory` (the next states of
/// a training phase's period, in memory order, in fixed batches), computed
/// once: the target networks are frozen until the next sync. A state without
/// this camera has none (`None`), and a minibatch that needs it is not
/// trained, as when the targets are computed in each update.
/// The states are decoded one batch ahead, by a thread of their own.
pub fn target_max_q(
    model: &mut Mdqn,
    memory: &ReplayMemory,
    cam: Camera,
    positions: &[usize],
) -> Result<Vec<Option<f32>>, LearnError> {
    let mut out = vec![None; memory.len_steps()];
    let present: Vec<usize> = positions
        .iter()
        .copied()
        .filter(|&p| memory.has_state(p, cam))
        .collect();
    let chunks: Vec<&[usize]> = present.chunks(32).collect();
    pipelined(
        chunks,
        |chunk| {
            let mut t = Tensor::for_overwrite(&[chunk.len(), FRAMES, SIDE, SIDE]);
            for (&p, out) in chunk.iter().zip(t.data_mut().chunks_mut(STATE_BYTES)) {
                let present = memory.state_input(p, cam, out);
                debug_assert!(present, "filtered above");
            }
            t
        },
        |chunk, t| -> Result<bool, LearnError> {
            let q = model.stream_mut(cam).target_max_q(t)?;
            for (&p, v) in chunk.iter().zip(q) {
                out[p] = Some(v);
            }
            Ok(true)
        },
    )?;
    Ok(out)
}
