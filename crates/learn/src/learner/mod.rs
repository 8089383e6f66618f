//! Algorithm 1: for each episode (day), a data-generation phase acting
//! ε-greedily on the fused Q-values, then an offline training phase of
//! experience replays over minibuffers and minibatches; target networks
//! synced every C episodes. Resumable after any stop.
//!
//! A run lives in a directory: `config.toml` (the experiment),
//! `dataset.sqlite` (every step, committed one by one), `checkpoints/`
//! (`latest.safetensors`, whose metadata says where the run stands, and
//! `episode_<k>.safetensors` after each episode, `episode_0` being the
//! random initial network), and `episodes.jsonl` (each episode's figures).
//!
//! Resuming needs nothing else: all randomness is drawn from generators
//! seeded by the run's seed and the position (episode, step, replay), the
//! weights change only in the training phase and are checkpointed there,
//! and the engine's arithmetic does not depend on thread scheduling. A run
//! stopped at any moment and started again reaches the same weights as one
//! that never stopped; it redoes at most the step or the minibatches since
//! the last checkpoint.

mod error;
mod plumbing;
mod position;
mod tally;

use std::path::PathBuf;
use std::time::Instant;

use crate::tensorboard::EventWriter;
use mdqn_data::replay::{ReplayMemory, Storage, StoredStep};
use mdqn_data::{Dataset, DecisionRecord, EpisodeMeta, StepRecord};
use mdqn_engine::Tensor;
use mdqn_env::{mix_seed as mix, Action, Environment, Observation};
use mdqn_model::fusion::{fuse, Normalisation};
use mdqn_model::Mdqn;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::ExperimentConfig;
use crate::run_dir::RunDir;

pub use error::LearnError;
use plumbing::{
    assemble, minibatch, phase_targets, unix_now, Commit, Job, Recorder, ROOM_SAMPLE_STEPS,
};
pub use plumbing::{pipelined, target_max_q};
pub use position::{check_recorded_experiment, latest_checkpoint, progress_of, Phase, Progress};
pub use tally::EpisodeFigures;
use tally::Tally;

/// A run of Algorithm 1.
pub struct Run {
    /// The run directory's lock, held while the run is open.
    _lock: std::fs::File,
    dir: PathBuf,
    cfg: ExperimentConfig,
    model: Mdqn,
    memory: ReplayMemory,
    dataset: Dataset,
    progress: Progress,
    show_progress: bool,
    /// TensorBoard event file, when the experiment asks for one.
    events: Option<EventWriter>,
    /// The episode in progress.
    tally: Tally,
    /// The last finished episode's figures, kept in the checkpoint until the
    /// next one ends: a stop between its checkpoint and its line in
    /// `episodes.jsonl` does not lose the line.
    finished: Option<EpisodeFigures>,
    /// The run's name ([`position::RUN_ID_KEY`]); none for runs begun
    /// before runs had one.
    run_id: Option<String>,
    /// Called with the dataset and the run's position after each episode's
    /// checkpoints (a copy of a dataset on scratch back to the run, say).
    after_episode: Option<EpisodeHook>,
    /// Called around each write of the latest checkpoint.
    on_save: Option<SaveHook>,
}

/// What [`Run::after_episode`] calls: the dataset and the position after
/// the episode just done (the next episode's start, or done).
pub type EpisodeHook = Box<dyn FnMut(&Dataset, Progress) -> Result<(), LearnError>>;

/// What [`Run::on_save`] calls around each write of the latest checkpoint,
/// with the new checkpoint's checksum (to note what a dataset on scratch
/// goes with, say: before the write, the old one or the new; after it, the
/// new one alone).
pub type SaveHook = Box<dyn Fn(Saving<'_>)>;

/// The moment of a [`SaveHook`]'s call.
#[derive(Clone, Copy, Debug)]
pub enum Saving<'a> {
    /// The latest checkpoint is about to be replaced by one whose content
    /// has this checksum.
    About(&'a str),
    /// It was.
    Written(&'a str),
}

pub use crate::run_dir::{CHECKPOINTS_DIR, CONFIG_FILE, DATASET_FILE, EPISODE_LOG, LOCK_FILE};

impl Run {
    /// Runs until every episode is done (or `stop` says so between steps
    /// and minibatches).
    pub fn run(
        &mut self,
        env: &mut dyn Environment,
        stop: &dyn Fn() -> bool,
    ) -> Result<Vec<EpisodeFigures>, LearnError> {
        let mut all = Vec::new();
        while self.progress.phase != Phase::Done {
            if stop() {
                break;
            }
            let e = self.progress.episode;
            if self.progress.phase == Phase::Generate {
                if !self.generation_phase(env, stop)? {
                    break;
                }
                // The checkpoint below says the day is whole: with
                // `durability = "normal"` its last steps may not be on disk
                // yet.
                if self.dataset.sync()? == mdqn_data::Synced::LogSynced {
                    tracing::info!(
                        "another process reads the dataset: its log was synced in place of a \
                         checkpoint of it"
                    );
                }
                self.progress.phase = Phase::Train {
                    replay: 0,
                    minibatch: 0,
                };
                self.save(RunDir::latest_name())?;
            }
            if !self.training_phase(stop)? {
                break;
            }
            if e.is_multiple_of(self.cfg.training.target_sync_episodes.max(1)) {
                self.model.sync_targets();
            }
            self.model.counters.episodes = e;
            all.push(self.end_episode(e)?);
        }
        Ok(all)
    }

    /// The network's view of an observation: preprocessed as the replay
    /// memory holds it, so that acting and learning see the same input.
    fn state_tensors(&self, obs: &Observation) -> (Option<Tensor>, Option<Tensor>, StoredStep) {
        let range = self.cfg.replay_config().depth_range;
        let (use_g, use_d) = self.cfg.streams_used();
        let g: &[mdqn_frames::Frame] = if use_g { &obs.gray } else { &[] };
        let d: &[mdqn_frames::Frame] = if use_d { &obs.depth } else { &[] };
        let stored = StoredStep::from_frames(0, g, d, 0, 0.0, false, &range);
        let t = |s: &Option<Box<[u8]>>| {
            s.as_ref()
                .map(|b| mdqn_model::input_tensor(&[b]).expect("state size"))
        };
        (t(&stored.gray), t(&stored.depth), stored)
    }

    fn choose(
        &mut self,
        obs: &Observation,
    ) -> Result<(Action, DecisionRecord, StoredStep), LearnError> {
        let (g, d, stored) = self.state_tensors(obs);
        let decision = self.model.decide(g, d, self.cfg.fusion())?;
        let step = self.model.counters.steps;
        let eps = self.cfg.epsilon().at(step);
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.cfg.experiment.seed, mix(0xAC7, step)));
        let random = rng.random::<f64>() < eps;
        let action = if random {
            self.random_action(step, &mut rng)
        } else {
            decision.action()
        };
        let record = DecisionRecord {
            q_gray: decision.gray.clone(),
            q_depth: decision.depth.clone(),
            q_fused: decision.fused.values.clone(),
            epsilon: eps,
            greedy: !random,
        };
        Ok((Action::from_index(action).expect("0..4"), record, stored))
    }

    /// The data-generation phase; false when stopped.
    fn generation_phase(
        &mut self,
        env: &mut dyn Environment,
        stop: &dyn Fn() -> bool,
    ) -> Result<bool, LearnError> {
        let e = self.progress.episode;
        let t_max = self.cfg.experiment.steps_per_episode;
        let rule = self.cfg.reward_rule();
        let (done, mut obs, mut truth) = self.catch_up(env, &rule)?;
        // A day whose last recorded step ended it (a scenario's end, the
        // clock) is whole: a run stopped after that step, before training,
        // records no step past it.
        let ended = match done.last() {
            Some(&last) => self.dataset.load_step_logs(e as i64, last)?.terminal,
            None => false,
        };
        let first = if ended {
            t_max + 1
        } else {
            done.len() as u64 + 1
        };
        let clock = Instant::now();
        let mut day = self.open_day(&done)?;
        let mut recorder = Recorder::start(
            &self.dataset,
            self.cfg.durability(),
            // The name under which each step's preprocessed state is recorded.
            self.cfg.replay_config().preprocessing(),
            self.cfg.memory.record_states,
            self.cfg.memory.storage == Storage::Compressed,
        )?;
        let (use_g, use_d) = self.cfg.streams_used();
        let mut finished = true;
        // Once a phase, as soon as the dataset holds enough steps to say.
        let mut room_checked = false;
        for step in first..=t_max {
            if stop() {
                finished = false;
                break;
            }
            let (action, decision, mut stored) = self.choose(&obs)?;
            let started = day.start_step();
            let values: &[f32] = if decision.greedy {
                &decision.q_fused
            } else {
                &[]
            };
            env.decided(action, values);
            let out = env.step(action)?;
            // The step's end, as recorded, is what the day's clock reads.
            let ended = unix_now();
            let reward = rule.reward(out.raw_reward, action.index());
            let terminal = out.episode_end || step == t_max || day.out_of_time(ended);
            stored.episode = e as i64;
            stored.action = action.index() as u8;
            stored.reward = reward as f32;
            stored.ends_episode = terminal;
            let take = |used: bool, frames: &mut Vec<_>| {
                if used {
                    std::mem::take(frames)
                } else {
                    Vec::new()
                }
            };
            let record = StepRecord {
                episode: e as i64,
                step: step as i64,
                gray: take(use_g, &mut obs.gray),
                depth: take(use_d, &mut obs.depth),
                action: action.index() as u8,
                raw_reward: out.raw_reward,
                reward,
                terminal,
                started_at: Some(started),
                ended_at: Some(ended),
                decision: Some(decision.clone()),
            };
            let judgement = truth.as_ref().map(Commit::judgement);
            recorder.record(
                Commit {
                    record,
                    stored,
                    judgement,
                },
                &mut self.memory,
            )?;
            self.model.counters.steps += 1;
            let recorded = self.model.counters.steps - recorder.in_flight() as u64;
            if !room_checked && recorded >= ROOM_SAMPLE_STEPS {
                room_checked = true;
                let left = self.cfg.experiment.episodes.saturating_sub(e) * t_max + (t_max - step);
                if let Some(w) = self.room_warning(recorded, left) {
                    day.bar.suspend(|| tracing::warn!("{w}"));
                }
            }
            day.count(
                action,
                out.raw_reward > rule.threshold,
                out.raw_reward < 0.0,
            );
            day.show(step, decision.epsilon);
            if step.is_multiple_of(50) || terminal {
                self.log_generation_scalars(decision.epsilon, day.handshakes);
            }
            (obs, truth) = (out.observation, out.truth);
            if terminal {
                self.tally.generation_steps = step;
                break;
            }
        }
        recorder.finish(&mut self.memory)?;
        if !finished {
            day.bar.abandon();
            return Ok(false);
        }
        self.tally.generation_seconds += clock.elapsed().as_secs_f64();
        day.bar.finish_and_clear();
        Ok(true)
    }

    /// The training phase; false when stopped. The memory is lent out of
    /// the run for the phase, so that a thread of its own can assemble
    /// (and decode) the next minibatch while the current one trains.
    fn training_phase(&mut self, stop: &dyn Fn() -> bool) -> Result<bool, LearnError> {
        let memory = std::mem::take(&mut self.memory);
        let done = self.train_from(&memory, stop);
        self.memory = memory;
        done
    }

    fn train_from(
        &mut self,
        memory: &ReplayMemory,
        stop: &dyn Fn() -> bool,
    ) -> Result<bool, LearnError> {
        let Phase::Train {
            replay: r0,
            minibatch: b0,
        } = self.progress.phase
        else {
            return Ok(true);
        };
        let e = self.progress.episode;
        let tr = self.cfg.training.clone();
        let (use_g, use_d) = self.cfg.streams_used();
        let cfg = self.cfg.dqn();
        if memory.is_empty() {
            return Ok(true);
        }
        // The phase's minibuffers, drawn from their own seeds (all of them,
        // also when resuming at replay r0): their next states are the only
        // ones whose max Q̂(s′) is needed, a period's at a time (below).
        let minibuffers: Vec<_> = (0..tr.experience_replays)
            .map(|r| {
                let mut rng =
                    ChaCha8Rng::seed_from_u64(mix(self.cfg.experiment.seed, mix(e, 0x7E9 + r)));
                memory.minibuffer(tr.minibuffer, &mut rng)
            })
            .collect();
        let clock = Instant::now();
        let trained_before = self.tally.training_seconds;
        let per_replay = (tr.minibuffer.min(memory.len()) as u64).div_ceil(tr.minibatch as u64);
        let bar = self.bar(
            tr.experience_replays * per_replay,
            &format!("day {e} training"),
        );
        bar.set_position(r0 * per_replay + b0);
        // The replays between two syncs of the target networks: the whole
        // phase, or `target_sync_replays` at a time. Each period's max Q̂(s′)
        // is computed at its start, for all its minibuffers (also when
        // resuming inside it), so that the values come in the same batches
        // whenever the phase was interrupted.
        let period = match tr.target_sync_replays {
            0 => tr.experience_replays.max(1),
            k => k,
        };
        let mut from = (r0, b0);
        while from.0 < tr.experience_replays {
            let first = from.0 - from.0 % period;
            let end = (first + period).min(tr.experience_replays);
            let started = Instant::now();
            let (tg, td) = if tr.precompute_targets {
                let mbs = &minibuffers[first as usize..end as usize];
                phase_targets(&mut self.model, memory, mbs, (use_g, use_d))?
            } else {
                (None, None)
            };
            self.tally.target_seconds += started.elapsed().as_secs_f64();
            // The period's work in order, from where it stopped; each
            // minibatch assembled (and decoded) by a thread of its own, one
            // ahead.
            let jobs = Job::schedule(&minibuffers[..end as usize], from, tr.minibatch);
            let assemble = |job: &Job| assemble(memory, job, (use_g, use_d), [&tg, &td]);
            let done = pipelined(
                jobs,
                assemble,
                |job, [bg, bd]| -> Result<bool, LearnError> {
                    let (r, b, positions) = match job {
                        Job::Minibatch(r, b, positions) => (r, b, positions),
                        Job::EndOfReplay(r) => {
                            // Synced before the checkpoint that says the
                            // replay is done, so that a resumed run computes
                            // the next period's targets from the same nets.
                            if r + 1 == end && end < tr.experience_replays {
                                self.model.sync_targets();
                            }
                            self.progress.phase = Phase::Train {
                                replay: r + 1,
                                minibatch: 0,
                            };
                            self.tally.training_seconds =
                                trained_before + clock.elapsed().as_secs_f64();
                            self.save(RunDir::latest_name())?;
                            return Ok(true);
                        }
                    };
                    if stop() {
                        // A stop (SIGTERM before a preemption, say) keeps
                        // every minibatch done so far.
                        self.save(RunDir::latest_name())?;
                        bar.abandon();
                        return Ok(false);
                    }
                    let g = minibatch(bg, positions, &tg)?;
                    let d = minibatch(bd, positions, &td)?;
                    let stats = self.model.update(g, d, &cfg)?;
                    self.tally.add_update(&stats);
                    self.tally.training_seconds = trained_before + clock.elapsed().as_secs_f64();
                    bar.inc(1);
                    bar.set_message(self.tally.training_message(r, tr.experience_replays));
                    self.progress.phase = Phase::Train {
                        replay: r,
                        minibatch: b + 1,
                    };
                    if (b + 1).is_multiple_of(tr.checkpoint_every_minibatches.max(1)) {
                        self.save(RunDir::latest_name())?;
                        self.log_training_scalars();
                    }
                    Ok(true)
                },
            )?;
            if !done {
                return Ok(false);
            }
            from = (end, 0);
        }
        bar.finish_and_clear();
        self.tally.training_seconds = trained_before + clock.elapsed().as_secs_f64();
        Ok(true)
    }
}

/// The stream-level fusion used for acting, re-exported for evaluation.
pub fn fused(q: &[&[f32]], rule: Normalisation) -> Vec<f32> {
    fuse(q, rule).values
}
