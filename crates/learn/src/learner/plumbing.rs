//! What the algorithm hands off: steps on their way to the dataset,
//! minibatches assembled one ahead, progress bars, batched targets.

use indicatif::{ProgressBar, ProgressStyle};
use mdqn_data::replay::{Batch, Camera, CompressedStates, ReplayMemory, StoredStep, STATE_BYTES};
use mdqn_data::{Dataset, Judgement, StepRecord};
use mdqn_engine::Tensor;
use mdqn_model::{Minibatch, NextValues, FRAMES, SIDE};

use super::*;

impl Run {
    /// The data-generation phase's bar: seconds of the interaction period
    /// where there is one, else steps; resumed where the day stands.
    pub(super) fn day_bar(&self, period: f64, day_start: Option<f64>, done: u64) -> ProgressBar {
        let e = self.progress.episode;
        if period > 0.0 {
            let b = self.bar(
                period.ceil() as u64,
                &format!("day {e} data generation (s)"),
            );
            b.set_position(day_start.map_or(0.0, |t| unix_now() - t).max(0.0) as u64);
            b
        } else {
            let b = self.bar(
                self.cfg.experiment.steps_per_episode,
                &format!("day {e} data generation"),
            );
            b.set_position(done);
            b
        }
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

/// A stream's minibatch from its assembled batch and, where precomputed,
/// the max Q̂(s′) of every state; `None` where the camera is missing.
pub(super) fn minibatch(
    batch: Option<Batch>,
    positions: &[usize],
    pre: &Option<Vec<Option<f32>>>,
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

/// max Q̂(s′) of the states at `positions` of `memory` (a training
/// phase's next states, in memory order, in fixed batches), computed once:
/// the target networks are frozen for the whole phase. A state without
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
            let mut data = vec![0.0; chunk.len() * STATE_BYTES];
            for (&p, out) in chunk.iter().zip(data.chunks_mut(STATE_BYTES)) {
                let present = memory.state_floats(p, cam, out, |v| v as f32 / 255.0);
                debug_assert!(present, "filtered above");
            }
            data
        },
        |chunk, data| -> Result<bool, LearnError> {
            let t = Tensor::from_vec(&[chunk.len(), FRAMES, SIDE, SIDE], data)?;
            let q = model.stream_mut(cam).target_max_q(t)?;
            for (&p, v) in chunk.iter().zip(q) {
                out[p] = Some(v);
            }
            Ok(true)
        },
    )?;
    Ok(out)
}
