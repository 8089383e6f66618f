//! What the algorithm hands off: steps on their way to the dataset,
//! minibatches assembled one ahead, progress bars, batched targets.

use indicatif::{ProgressBar, ProgressStyle};
use mdqn_data::codec::Codec;
use mdqn_data::replay::{
    Batch, Camera, CompressedStates, Minibuffer, ReplayMemory, StoredStep, STATE_BYTES,
};
use mdqn_data::{CompressedFrames, CompressedState, Dataset, Judgement, StepRecord};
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

    /// Whether the dataset's disk has room for the run's `steps_left`
    /// more steps, at the bytes a step the dataset has taken so far
    /// (`recorded` steps committed): a warning where it has not.
    pub(super) fn room_warning(&self, recorded: u64, steps_left: u64) -> Option<String> {
        let room = self.dataset.room_bytes()?;
        let per_step = self.dataset.file_bytes() as f64 / recorded.max(1) as f64;
        short_of_room(self.dataset.path(), per_step, steps_left, room)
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

/// Steps recorded before a run estimates the room its dataset needs from
/// their size (a day's first steps weigh no more than its others).
pub(super) const ROOM_SAMPLE_STEPS: u64 = 100;

/// The warning for a dataset at `path` that needs `per_step` bytes for each
/// of `steps_left` more steps on a disk with `room` bytes free, if they do
/// not fit.
pub(super) fn short_of_room(
    path: &std::path::Path,
    per_step: f64,
    steps_left: u64,
    room: u64,
) -> Option<String> {
    let need = per_step * steps_left as f64;
    if need <= room as f64 {
        return None;
    }
    // What is needed rounded up, what is free down: the room to free is
    // never understated.
    use mdqn_data::fs::{size_text, Rounding::*};
    Some(format!(
        "{}: the run's remaining {steps_left} steps need up to {} more for the dataset alone \
         ({} a step, as recorded so far), and its disk has {} free. Free at least {} more: a \
         full disk stops the run with an error, keeping every step recorded before it",
        path.display(),
        size_text(need, Up),
        size_text(per_step, Up),
        size_text(room as f64, Down),
        size_text(need - room as f64, Up),
    ))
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

    /// Compresses its frames, and its states where they are recorded or
    /// kept compressed: the part of its commit that needs no connection.
    fn encode(self, codec: Codec, preprocessing: &str, compress: bool) -> EncodedStep {
        let (frames, states) = rayon::join(
            || CompressedFrames::of(&self.record, codec),
            || compress.then(|| self.stored.prepared(preprocessing).compress()),
        );
        EncodedStep {
            commit: self,
            frames,
            states,
        }
    }
}

/// A step encoded for its commit.
struct EncodedStep {
    commit: Commit,
    frames: CompressedFrames,
    states: Option<CompressedState>,
}

impl EncodedStep {
    /// Commits it, and hands back what the replay memory takes.
    fn write(
        self,
        ds: &mut Dataset,
        record_states: bool,
    ) -> Result<(StoredStep, CompressedStates), LearnError> {
        let EncodedStep {
            commit,
            frames,
            states,
        } = self;
        ds.record_step_encoded(
            &commit.record,
            &frames,
            states.as_ref().filter(|_| record_states),
            commit.judgement.as_ref(),
        )?;
        let blobs = states.map_or([None, None], |c| [c.gray, c.depth]);
        Ok((commit.stored, blobs))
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

/// Commits each step of a data-generation phase while the next ones are
/// decided and simulated: one thread compresses a step's frames and states
/// while another writes earlier ones on a connection of its own. A step
/// counts (enters the replay memory) once its commit has returned, in
/// order; the phase ends only when the last one has. After a failed commit
/// nothing later is written and the error is returned; the recorder is then
/// done with (drop it).
pub(super) struct Recorder {
    jobs: Option<std::sync::mpsc::SyncSender<Commit>>,
    done: std::sync::mpsc::Receiver<Result<(StoredStep, CompressedStates), LearnError>>,
    threads: Vec<std::thread::JoinHandle<()>>,
    /// Steps sent and not yet in the memory.
    in_flight: usize,
}

impl Recorder {
    /// The encoding and writing threads, the latter on its own connection
    /// to `dataset`.
    pub(super) fn start(
        dataset: &Dataset,
        durability: mdqn_data::Durability,
        preprocessing: String,
        record_states: bool,
        compressed_memory: bool,
    ) -> Result<Recorder, LearnError> {
        let mut writer = Dataset::open(dataset.path())?;
        writer.set_durability(durability)?;
        let codec = writer.frame_codec();
        let compress = record_states || compressed_memory;
        // One step waiting at each stage, one in it: with the one `record`
        // hands over, at most five are simulated and not yet committed.
        let (job_tx, job_rx) = std::sync::mpsc::sync_channel::<Commit>(1);
        let (encoded_tx, encoded_rx) = std::sync::mpsc::sync_channel::<EncodedStep>(1);
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let encoding = std::thread::spawn(move || {
            for job in job_rx {
                if encoded_tx
                    .send(job.encode(codec, &preprocessing, compress))
                    .is_err()
                {
                    return;
                }
            }
        });
        let writing = std::thread::spawn(move || {
            for step in encoded_rx {
                let r = step.write(&mut writer, record_states);
                let failed = r.is_err();
                if done_tx.send(r).is_err() || failed {
                    return;
                }
            }
        });
        Ok(Recorder {
            jobs: Some(job_tx),
            done: done_rx,
            threads: vec![encoding, writing],
            in_flight: 0,
        })
    }

    /// Every committed step that is ready into `memory`, without waiting.
    fn settle_ready(&mut self, memory: &mut ReplayMemory) -> Result<(), LearnError> {
        while self.in_flight > 0 {
            match self.done.try_recv() {
                Ok(r) => self.settle(r, memory)?,
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => self.panicked(),
            }
        }
        Ok(())
    }

    /// Every step in flight into `memory`, waiting for each commit.
    fn settle_all(&mut self, memory: &mut ReplayMemory) -> Result<(), LearnError> {
        while self.in_flight > 0 {
            match self.done.recv() {
                Ok(r) => self.settle(r, memory)?,
                Err(_) => self.panicked(),
            }
        }
        Ok(())
    }

    fn settle(
        &mut self,
        committed: Result<(StoredStep, CompressedStates), LearnError>,
        memory: &mut ReplayMemory,
    ) -> Result<(), LearnError> {
        let (stored, blobs) = committed?;
        self.in_flight -= 1;
        memory.push_compressed(stored, blobs);
        Ok(())
    }

    /// A thread ended without answering a step it had: it panicked, and so
    /// does this one, with its panic.
    fn panicked(&mut self) -> ! {
        self.jobs = None;
        for t in self.threads.drain(..) {
            if let Err(panic) = t.join() {
                std::panic::resume_unwind(panic);
            }
        }
        unreachable!("a recorder's thread ended without an answer or a panic")
    }

    /// Sends a step to be committed, after taking the committed ones into
    /// `memory`.
    pub(super) fn record(
        &mut self,
        job: Commit,
        memory: &mut ReplayMemory,
    ) -> Result<(), LearnError> {
        self.settle_ready(memory)?;
        let sent = self
            .jobs
            .as_ref()
            .expect("open until finished")
            .send(job)
            .is_ok();
        if !sent {
            // A commit failed and the threads ended: its error is waiting
            // (or a thread panicked).
            self.settle_all(memory)?;
            self.panicked();
        }
        self.in_flight += 1;
        Ok(())
    }

    /// Steps sent and not yet in the memory (some may be committed).
    pub(super) fn in_flight(&self) -> usize {
        self.in_flight
    }

    /// Waits for the last step's commit; the threads end.
    pub(super) fn finish(mut self, memory: &mut ReplayMemory) -> Result<(), LearnError> {
        self.jobs = None;
        self.settle_all(memory)
    }
}

impl Drop for Recorder {
    /// The threads end once every step sent is committed (each whole), or
    /// at a failed commit, also when the phase ended early by an error
    /// elsewhere.
    fn drop(&mut self) {
        self.jobs = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// max Q̂(s′) of the states at `positions` of `memory` (the next states of
/// a training phase's period, in memory order, in fixed batches), computed
/// once: the target networks are frozen until the next sync. A state without
/// this camera has none (`None`), and a minibatch that needs it is not
/// trained, as when the targets are computed in each update.
/// The states are assembled one batch ahead by a thread of their own,
/// each batch's decoded in parallel on the worker threads.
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
            use rayon::prelude::*;
            let mut t = Tensor::for_overwrite(&[chunk.len(), FRAMES, SIDE, SIDE]);
            t.data_mut()
                .par_chunks_mut(STATE_BYTES)
                .zip(chunk.par_iter())
                .for_each(|(out, &p)| {
                    let present = memory.state_input(p, cam, out);
                    debug_assert!(present, "filtered above");
                });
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

#[cfg(test)]
mod tests {
    use super::*;
    use mdqn_data::replay::ReplayConfig;
    use mdqn_data::{Durability, EpisodeMeta, Judgement};
    use mdqn_frames::{DepthRange, Frame};

    fn commit(step: i64, appropriate: u8) -> Commit {
        let frame = |bits: u8, k: i64| Frame {
            width: 32,
            height: 24,
            bits,
            pixels: (0..32 * 24)
                .map(|p| ((p as i64 * 7 + k * 131 + step * 977) % 250) as u16)
                .collect(),
        };
        let gray: Vec<Frame> = (0..8).map(|k| frame(8, k)).collect();
        let depth: Vec<Frame> = (0..8).map(|k| frame(16, k + 8)).collect();
        let stored = StoredStep::from_frames(
            1,
            &gray,
            &depth,
            (step % 4) as u8,
            0.0,
            false,
            &DepthRange::default(),
        );
        Commit {
            record: StepRecord {
                episode: 1,
                step,
                gray,
                depth,
                action: (step % 4) as u8,
                raw_reward: 0.0,
                reward: 0.0,
                terminal: false,
                started_at: None,
                ended_at: None,
                decision: None,
            },
            stored,
            judgement: Some(Judgement {
                judge: "test".into(),
                appropriate,
                note: String::new(),
            }),
        }
    }

    /// Steps in flight are committed in order; a failed commit is reported,
    /// the steps before it are recorded and counted, none after it.
    #[test]
    fn a_failed_commit_ends_the_phase_keeping_every_step_before_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.sqlite");
        let mut ds = Dataset::create(&path).unwrap();
        ds.add_episode(Some(1), &EpisodeMeta::default()).unwrap();
        let mut memory = ReplayMemory::new(ReplayConfig::default());
        let mut rec = Recorder::start(&ds, Durability::Normal, "p".into(), true, true).unwrap();
        let mut failed = None;
        for step in 1..=12 {
            // Step 6's judgement names no action: the dataset refuses it.
            let appropriate = if step == 6 { 0 } else { 1 };
            if let Err(e) = rec.record(commit(step, appropriate), &mut memory) {
                failed = Some(e);
                break;
            }
        }
        let failed = match failed {
            Some(e) => {
                // Its threads end first: nothing after step 6 is written.
                drop(rec);
                e
            }
            None => rec.finish(&mut memory).unwrap_err(),
        };
        assert!(failed.to_string().contains("appropriate"), "{failed}");
        assert_eq!(ds.steps_of(1).unwrap(), vec![1, 2, 3, 4, 5]);
        assert_eq!(memory.len_steps(), 5);

        // Without a failure every step is recorded, and counted in order.
        let mut memory = ReplayMemory::new(ReplayConfig::default());
        ds.add_episode(Some(2), &EpisodeMeta::default()).unwrap();
        let mut rec = Recorder::start(&ds, Durability::Normal, "p".into(), true, true).unwrap();
        let mut want = Vec::new();
        for step in 1..=7 {
            let mut c = commit(step, 1);
            c.record.episode = 2;
            c.stored.episode = 2;
            want.push(c.stored.action as usize);
            rec.record(c, &mut memory).unwrap();
        }
        rec.finish(&mut memory).unwrap();
        assert_eq!(ds.steps_of(2).unwrap(), (1..=7).collect::<Vec<_>>());
        assert_eq!(memory.len_steps(), 7);
        // Steps 1…6 have a next state: the memory holds them in order, each
        // with its own states.
        let positions: Vec<usize> = (0..6).collect();
        let batch = memory
            .batch_without_next(&positions, Camera::Depth)
            .unwrap();
        assert_eq!(batch.actions, want[..6]);
        for (k, state) in batch.states.chunks(STATE_BYTES).enumerate() {
            let c = commit(k as i64 + 1, 1);
            let bytes = c.stored.depth.as_deref().unwrap();
            let want: Vec<f32> = bytes.iter().map(|&b| mdqn_frames::input_value(b)).collect();
            assert!(state == &want[..], "step {}", k + 1);
        }
    }

    #[test]
    fn a_run_is_warned_when_its_other_steps_will_not_fit_on_the_disk() {
        let p = std::path::Path::new("/runs/r/dataset.sqlite");
        // 600 kB a step: 26 000 more steps need 15.6 GB.
        assert_eq!(short_of_room(p, 600e3, 26_000, 16_000_000_000), None);
        let w = short_of_room(p, 600e3, 26_000, 9_000_000_000).expect("short");
        assert!(w.starts_with("/runs/r/dataset.sqlite: "), "{w}");
        for says in [
            "26000 steps",
            "15.6 GB more",
            "600 kB a step",
            "9.0 GB free",
            "at least 6.6 GB more",
        ] {
            assert!(w.contains(says), "{says}: {w}");
        }
        let w = short_of_room(p, 750e3, 400, 20_000_000).expect("short");
        for says in ["300 MB more", "20 MB free", "at least 280 MB more"] {
            assert!(w.contains(says), "{says}: {w}");
        }
        let w = short_of_room(p, 750e3, 1, 100).expect("short");
        assert!(w.contains("750 kB more") && w.contains("0 kB free"), "{w}");
        assert_eq!(
            short_of_room(p, 750e3, 0, 0),
            None,
            "nothing left to record"
        );
    }
}
