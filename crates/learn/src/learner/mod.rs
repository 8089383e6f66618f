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

mod plumbing;
mod position;
mod tally;

use std::path::PathBuf;
use std::time::Instant;

use crate::tensorboard::EventWriter;
use mdqn_data::replay::{Batch, Camera, ReplayMemory, Storage, StoredStep};
use mdqn_data::{Dataset, DecisionRecord, EpisodeMeta, StepRecord};
use mdqn_engine::Tensor;
use mdqn_env::{mix_seed as mix, Action, Environment, Observation};
use mdqn_model::checkpoint;
use mdqn_model::fusion::{fuse, Normalisation};
use mdqn_model::policy::LinearEpsilon;
use mdqn_model::{DqnConfig, GradReduction, Mdqn, FRAMES, SIDE};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::ExperimentConfig;
use crate::run_dir::RunDir;

use plumbing::{minibatch, unix_now, Commit, Job, Recorder};
pub use plumbing::{pipelined, target_max_q};
pub use position::{latest_checkpoint, progress_of, Phase, Progress};
pub use tally::EpisodeFigures;
use tally::Tally;

/// What can stop a run.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A dataset problem.
    #[error(transparent)]
    Data(#[from] mdqn_data::DataError),
    /// A checkpoint problem.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The environment failed.
    #[error(transparent)]
    Env(#[from] mdqn_env::EnvError),
    /// The engine refused.
    #[error(transparent)]
    Engine(#[from] mdqn_engine::EngineError),
    /// The run directory is not usable.
    #[error("{path}: {message}")]
    Run {
        /// The directory or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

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
    /// Called with the dataset and the run's position after each episode's
    /// checkpoints (a copy of a dataset on scratch back to the run, say).
    after_episode: Option<EpisodeHook>,
}

/// What [`Run::after_episode`] calls: the dataset and the position after
/// the episode just done (the next episode's start, or done).
pub type EpisodeHook = Box<dyn FnMut(&Dataset, Progress) -> Result<(), LearnError>>;

pub use crate::run_dir::{CHECKPOINTS_DIR, CONFIG_FILE, DATASET_FILE, EPISODE_LOG, LOCK_FILE};

impl Run {
    fn streams(&self) -> (bool, bool) {
        use crate::config::Streams;
        match self.cfg.experiment.streams {
            Streams::Gray => (true, false),
            Streams::Depth => (false, true),
            Streams::Both => (true, true),
        }
    }

    fn epsilon(&self) -> LinearEpsilon {
        LinearEpsilon {
            start: self.cfg.policy.epsilon_start,
            end: self.cfg.policy.epsilon_end,
            steps: self.cfg.policy.epsilon_steps,
        }
    }

    fn fusion(&self) -> Normalisation {
        self.cfg.fusion()
    }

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
                self.dataset.sync()?;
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
            let mut figures = self.tally.figures(e);
            self.fill_episode_counts(&mut figures)?;
            self.tally = Tally::default();
            self.finished = Some(figures.clone());
            self.progress = if e >= self.cfg.experiment.episodes {
                Progress {
                    episode: e,
                    phase: Phase::Done,
                }
            } else {
                Progress {
                    episode: e + 1,
                    phase: Phase::Generate,
                }
            };
            self.save(&RunDir::episode_name(e))?;
            self.save(RunDir::latest_name())?;
            self.log_episode(&figures)?;
            if let Some(hook) = &mut self.after_episode {
                hook(&self.dataset, self.progress)?;
            }
            self.log_episode_scalars(&figures);
            all.push(figures);
        }
        Ok(all)
    }

    /// The network's view of an observation: preprocessed as the replay
    /// memory holds it, so that acting and learning see the same input.
    fn state_tensors(&self, obs: &Observation) -> (Option<Tensor>, Option<Tensor>, StoredStep) {
        let range = Self::replay_config(&self.cfg).depth_range;
        let (use_g, use_d) = self.streams();
        let g: &[mdqn_frames::Frame] = if use_g { &obs.gray } else { &[] };
        let d: &[mdqn_frames::Frame] = if use_d { &obs.depth } else { &[] };
        let stored = StoredStep::from_frames(0, g, d, 0, 0.0, false, &range);
        let t = |s: &Option<Box<[u8]>>| {
            s.as_ref().map(|b| {
                Tensor::from_vec(
                    &[1, FRAMES, SIDE, SIDE],
                    b.iter().map(|&v| v as f32 / 255.0).collect(),
                )
                .expect("state size")
            })
        };
        (t(&stored.gray), t(&stored.depth), stored)
    }

    fn choose(
        &mut self,
        obs: &Observation,
    ) -> Result<(Action, DecisionRecord, StoredStep), LearnError> {
        let (g, d, stored) = self.state_tensors(obs);
        let decision = self.model.decide(g, d, self.fusion())?;
        let step = self.model.counters.steps;
        let eps = self.epsilon().at(step);
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.cfg.experiment.seed, mix(0xAC7, step)));
        let random = rng.random::<f64>() < eps;
        let action = if !random {
            decision.action()
        } else if self.cfg.policy.random_actions == crate::config::RandomActions::Permutation {
            // The original: a fresh permutation of the four actions every four steps.
            let mut perm = [0usize, 1, 2, 3];
            perm.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(
                self.cfg.experiment.seed,
                mix(0x9E7, step / 4),
            )));
            perm[(step % 4) as usize]
        } else {
            rng.random_range(0..4)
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
        let rule = Self::reward_rule(&self.cfg);
        // The name under which each step's preprocessed state is recorded.
        let prep = Self::replay_config(&self.cfg).preprocessing();
        let (done, mut obs, mut truth) = self.catch_up(env, &rule)?;
        let clock = Instant::now();
        // The global step counter (ε) counts every recorded step.
        self.model.counters.steps = self
            .dataset
            .episodes()?
            .iter()
            .map(|x| x.steps as u64)
            .sum();
        // With an interaction period the day ends by the clock, counted from
        // its first step (recorded before a stop, or now).
        let period = self.cfg.experiment.interaction_period_s;
        let mut day_start = match done.first() {
            Some(&s) => self.dataset.load_step_logs(e as i64, s)?.started_at,
            None => None,
        };
        let bar = self.day_bar(period, day_start, done.len() as u64);
        // (A day whose period ran out while mdqn was stopped ends with the
        // next step, so that its last recorded step is terminal.)
        let mut recorder = Recorder::start(
            &self.dataset,
            self.cfg.durability(),
            prep,
            self.cfg.memory.record_states,
            self.cfg.memory.storage == Storage::Compressed,
        )?;
        let (use_g, use_d) = self.streams();
        let (mut succ, mut fail) = (0u64, 0u64);
        let mut last = None;
        let mut steps = done.len() as u64 + 1..=t_max;
        let finished = loop {
            let Some(step) = steps.next() else {
                break true;
            };
            if stop() {
                break false;
            }
            let (action, decision, mut stored) = self.choose(&obs)?;
            let started = unix_now();
            let day_start = *day_start.get_or_insert(started);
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
            let out_of_time = period > 0.0 && ended - day_start >= period;
            let terminal = out.episode_end || step == t_max || out_of_time;
            stored.episode = e as i64;
            stored.action = action.index() as u8;
            stored.reward = reward as f32;
            stored.ends_episode = terminal;
            if !use_g {
                obs.gray.clear();
            }
            if !use_d {
                obs.depth.clear();
            }
            let job = Commit {
                record: StepRecord {
                    episode: e as i64,
                    step: step as i64,
                    gray: std::mem::take(&mut obs.gray),
                    depth: std::mem::take(&mut obs.depth),
                    action: action.index() as u8,
                    raw_reward: out.raw_reward,
                    reward,
                    terminal,
                    started_at: Some(started),
                    ended_at: Some(ended),
                    decision: Some(decision.clone()),
                },
                stored,
                judgement: truth.as_ref().map(Commit::judgement),
            };
            recorder.record(job, &mut self.memory)?;
            self.model.counters.steps += 1;
            let handshake = action == Action::Handshake;
            succ += (handshake && out.raw_reward > rule.threshold) as u64;
            fail += (handshake && out.raw_reward < 0.0) as u64;
            bar.set_position(if period > 0.0 {
                (unix_now() - day_start) as u64
            } else {
                step
            });
            bar.set_message(format!(
                "ε {:.3}  handshakes {succ} ok / {fail} failed",
                decision.epsilon
            ));
            if step.is_multiple_of(50) || terminal {
                self.log_generation_scalars(decision.epsilon, succ, fail);
            }
            obs = out.observation;
            truth = out.truth;
            if terminal {
                last = Some(step);
                break true;
            }
        };
        recorder.finish(&mut self.memory)?;
        if !finished {
            bar.abandon();
            return Ok(false);
        }
        if let Some(step) = last {
            self.tally.generation_steps = step;
        }
        self.tally.generation_seconds += clock.elapsed().as_secs_f64();
        bar.finish_and_clear();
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
        let (use_g, use_d) = self.streams();
        let cfg = DqnConfig {
            gamma: tr.gamma,
            td_clip: (tr.td_clip > 0.0).then_some(tr.td_clip),
            reduction: if tr.gradient == crate::config::Gradient::Mean {
                GradReduction::Mean
            } else {
                GradReduction::Sum
            },
            rmsprop: Self::rmsprop(&self.cfg),
        };
        if memory.is_empty() {
            return Ok(true);
        }
        // The phase's minibuffers, drawn from their own seeds: their next
        // states are the only ones whose max Q̂(s′) is needed. All of them,
        // also when resuming at replay r0, so that the values are computed
        // in the same batches whenever the phase was interrupted.
        let minibuffers: Vec<_> = (0..tr.experience_replays)
            .map(|r| {
                let mut rng =
                    ChaCha8Rng::seed_from_u64(mix(self.cfg.experiment.seed, mix(e, 0x7E9 + r)));
                memory.minibuffer(tr.minibuffer, &mut rng)
            })
            .collect();
        let clock = Instant::now();
        let trained_before = self.tally.training_seconds;
        let (tg, td) = if tr.precompute_targets {
            let mut next: Vec<usize> = minibuffers
                .iter()
                .flat_map(|mb| mb.positions.iter())
                .filter(|&&p| !memory.terminal(p))
                .map(|&p| p + 1)
                .collect();
            next.sort_unstable();
            next.dedup();
            (
                if use_g {
                    Some(target_max_q(&mut self.model, memory, Camera::Gray, &next)?)
                } else {
                    None
                },
                if use_d {
                    Some(target_max_q(&mut self.model, memory, Camera::Depth, &next)?)
                } else {
                    None
                },
            )
        } else {
            (None, None)
        };
        self.tally.target_seconds += clock.elapsed().as_secs_f64();
        let per_replay = (tr.minibuffer.min(memory.len()) as u64).div_ceil(tr.minibatch as u64);
        let bar = self.bar(
            tr.experience_replays * per_replay,
            &format!("day {e} training"),
        );
        bar.set_position(r0 * per_replay + b0);
        // The phase's work in order: each minibatch, and each replay's end.
        let mut jobs = Vec::new();
        for (r, mb) in (0..tr.experience_replays)
            .zip(&minibuffers)
            .skip(r0 as usize)
        {
            let start = if r == r0 { b0 } else { 0 };
            for (b, positions) in mb
                .minibatches(tr.minibatch)
                .enumerate()
                .skip(start as usize)
            {
                jobs.push(Job::Minibatch(r, b as u64, positions));
            }
            jobs.push(Job::EndOfReplay(r));
        }
        // Assembled (and decoded) by a thread of their own, one ahead; with
        // max Q̂(s′) precomputed the next states are not needed.
        let assemble = |job: &Job| -> [Option<Batch>; 2] {
            let Job::Minibatch(_, _, positions) = job else {
                return [None, None];
            };
            let one = |used: bool, cam: Camera, pre: &Option<Vec<Option<f32>>>| {
                if !used {
                    None
                } else if pre.is_some() {
                    memory.batch_without_next(positions, cam)
                } else {
                    memory.batch(positions, cam)
                }
            };
            [
                one(use_g, Camera::Gray, &tg),
                one(use_d, Camera::Depth, &td),
            ]
        };
        let done = pipelined(
            jobs,
            assemble,
            |job, [bg, bd]| -> Result<bool, LearnError> {
                let (r, b, positions) = match job {
                    Job::Minibatch(r, b, positions) => (r, b, positions),
                    Job::EndOfReplay(r) => {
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
                    // A stop (SIGTERM before a preemption, say) keeps every
                    // minibatch done so far.
                    self.save(RunDir::latest_name())?;
                    bar.abandon();
                    return Ok(false);
                }
                let g = minibatch(bg, positions, &tg)?;
                let d = minibatch(bd, positions, &td)?;
                let stats = self.model.update(g, d, &cfg)?;
                for (i, s) in stats.iter().enumerate() {
                    if let Some(s) = s {
                        self.tally.td_sum[i] += s.mean_abs_td as f64;
                        self.tally.q_sum[i] += s.mean_max_q as f64;
                    }
                }
                self.tally.updates += 1;
                self.tally.training_seconds = trained_before + clock.elapsed().as_secs_f64();
                let means = self.tally.figures(e);
                let (td_mean, q_mean) = (means.td_error, means.max_q);
                bar.inc(1);
                bar.set_message(format!(
                    "replay {}/{}  |TD| {:.4}/{:.4}  max Q {:.3}/{:.3}",
                    r + 1,
                    tr.experience_replays,
                    td_mean[0],
                    td_mean[1],
                    q_mean[0],
                    q_mean[1]
                ));
                self.progress.phase = Phase::Train {
                    replay: r,
                    minibatch: b + 1,
                };
                if (b + 1).is_multiple_of(tr.checkpoint_every_minibatches.max(1)) {
                    self.save(RunDir::latest_name())?;
                    self.log_training_scalars(td_mean, q_mean);
                }
                Ok(true)
            },
        )?;
        if !done {
            return Ok(false);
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
