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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::tensorboard::EventWriter;
use indicatif::{ProgressBar, ProgressStyle};
use mdqn_data::replay::{
    Batch, Camera, CompressedStates, ReplayConfig, ReplayMemory, Storage, StoredStep, STATE_BYTES,
};
use mdqn_data::{Dataset, DecisionRecord, EpisodeMeta, Judgement, RewardRule, StepRecord};
use mdqn_engine::Tensor;
use mdqn_env::{mix_seed as mix, Action, Environment, Observation};
use mdqn_model::checkpoint;
use mdqn_model::fusion::{fuse, Normalisation};
use mdqn_model::policy::LinearEpsilon;
use mdqn_model::{
    DqnConfig, GradReduction, Mdqn, Minibatch, NextValues, Origin, Provenance, RmsPropConfig,
    RmsPropKind, FRAMES, SIDE,
};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::ExperimentConfig;
use crate::run_dir::RunDir;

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

/// Where a run stands (saved in the latest checkpoint's metadata).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    /// The data-generation phase of the episode (its steps are in the dataset).
    Generate,
    /// The training phase, at experience replay `replay`, minibatch `minibatch`.
    Train {
        /// Experience replay, from 0.
        replay: u64,
        /// Minibatch within it, from 0.
        minibatch: u64,
    },
    /// Every episode is done.
    Done,
}

/// The run's position.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Progress {
    /// The current episode, from 1.
    pub episode: u64,
    /// Its phase.
    pub phase: Phase,
}

/// One episode's figures, as logged to `episodes.jsonl`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct EpisodeFigures {
    /// Episode.
    pub episode: u64,
    /// Steps taken.
    pub steps: u64,
    /// Successful handshakes.
    pub successes: u64,
    /// Failed handshakes.
    pub failures: u64,
    /// Sum of learning rewards.
    pub reward: f64,
    /// ε at the episode's end.
    pub epsilon: f64,
    /// Steps per action (wait, look, wave, handshake).
    pub actions: [u64; 4],
    /// Minibatch updates of the training phase.
    pub updates: u64,
    /// Mean |TD error| over the phase, per stream (grey, depth).
    pub td_error: [f64; 2],
    /// Mean of max Q over the phase, per stream.
    pub max_q: [f64; 2],
    /// Seconds of the data-generation phase.
    pub generation_seconds: f64,
    /// Seconds of the training phase.
    pub training_seconds: f64,
    /// Of which computing max Q̂(s′) once per state.
    pub target_seconds: f64,
}

/// The figures of the episode in progress, kept in every checkpoint so that
/// an episode resumed after a stop reports its whole phases, not the part
/// since the resumption.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
struct Tally {
    /// Seconds of data generation so far.
    generation_seconds: f64,
    /// The day's recorded steps whose time `generation_seconds` holds.
    generation_steps: u64,
    /// Seconds of training so far (up to the last checkpoint).
    training_seconds: f64,
    /// Of which computing max Q̂(s′), once per process that trained.
    target_seconds: f64,
    /// Minibatch updates so far.
    updates: u64,
    /// Sums of the updates' mean |TD error| and mean max Q, per stream.
    td_sum: [f64; 2],
    q_sum: [f64; 2],
}

impl Tally {
    fn figures(&self, episode: u64) -> EpisodeFigures {
        let n = self.updates.max(1) as f64;
        EpisodeFigures {
            episode,
            updates: self.updates,
            td_error: self.td_sum.map(|s| s / n),
            max_q: self.q_sum.map(|s| s / n),
            generation_seconds: self.generation_seconds,
            training_seconds: self.training_seconds,
            target_seconds: self.target_seconds,
            ..Default::default()
        }
    }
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

/// The latest checkpoint of the run in `dir` (where it stands).
pub fn latest_checkpoint(dir: &Path) -> PathBuf {
    RunDir::new(dir).latest()
}

/// Where the run in `dir` stands, from its latest checkpoint; `None` for a
/// run not begun (or not a run).
pub fn progress_of(dir: &Path) -> Option<Progress> {
    let l = checkpoint::load(&latest_checkpoint(dir)).ok()?;
    serde_json::from_str(l.metadata.get("progress")?).ok()
}

/// Writes scalars to the event file, if any. A failed write costs the
/// TensorBoard view, not the experiment: it is logged and writing stops.
fn log_scalars(events: &mut Option<EventWriter>, step: u64, scalars: &[(&str, f32)]) {
    if let Some(w) = events {
        if let Err(e) = w.scalars(step, scalars) {
            tracing::warn!("{}: {e}; no more TensorBoard events", w.path().display());
            *events = None;
        }
    }
}

impl Run {
    fn rmsprop(cfg: &ExperimentConfig) -> RmsPropConfig {
        let t = &cfg.training;
        RmsPropConfig {
            kind: if t.optimizer == crate::config::Optimizer::Rmsprop {
                RmsPropKind::Plain
            } else {
                RmsPropKind::Centred
            },
            lr: t.learning_rate,
            decay: t.decay,
            eps: t.rms_epsilon,
        }
    }

    /// The reward rule of the experiment.
    pub fn reward_rule(cfg: &ExperimentConfig) -> RewardRule {
        RewardRule {
            threshold: cfg.reward.threshold,
            success: cfg.reward.success,
            penalty: cfg.reward.penalty,
            costs: [
                0.0,
                cfg.reward.cost_look,
                cfg.reward.cost_wave,
                cfg.reward.cost_handshake,
            ],
        }
    }

    fn replay_config(cfg: &ExperimentConfig) -> ReplayConfig {
        ReplayConfig {
            capacity: cfg.memory.capacity,
            day_end_terminal: cfg.memory.day_end_terminal,
            depth_range: cfg.preprocessor().depth,
            storage: cfg.memory.storage,
        }
    }

    /// Opens the run in `dir`: a new one with `cfg`, or the one there, which
    /// continues where it stopped (its own configuration is kept).
    pub fn open(dir: &Path, cfg: ExperimentConfig) -> Result<Run, LearnError> {
        Self::open_with_dataset(dir, cfg, &dir.join(DATASET_FILE), &mut || Ok(()))
    }

    /// [`Run::open`] with the dataset at `dataset_path` instead of in the
    /// run directory (node-local scratch, where the run's directory is on a
    /// network filesystem); `stage` runs once the run directory is locked
    /// and before anything of it is read (to bring the dataset there).
    pub fn open_with_dataset(
        dir: &Path,
        cfg: ExperimentConfig,
        dataset_path: &Path,
        stage: &mut dyn FnMut() -> Result<(), String>,
    ) -> Result<Run, LearnError> {
        let run_err = |path: &Path, message: String| LearnError::Run {
            path: path.to_path_buf(),
            message,
        };
        std::fs::create_dir_all(RunDir::new(dir).checkpoints())
            .map_err(|e| run_err(dir, e.to_string()))?;
        let lock = lock_run_dir(dir)?;
        stage().map_err(|m| run_err(dir, m))?;
        let cfg_path = dir.join(CONFIG_FILE);
        let latest = latest_checkpoint(dir);
        if latest.exists() && !dataset_path.exists() {
            return Err(run_err(
                dataset_path,
                format!(
                    "is missing, but {} says the run has begun: its recorded steps are the \
                     replay memory and cannot be made anew. Put the dataset back, or start \
                     a new run in another directory",
                    latest.display()
                ),
            ));
        }
        let recorded = cfg_path.exists();
        let cfg = if recorded {
            crate::config::ExperimentConfig::from_recorded_file(&cfg_path)
                .map_err(|e| run_err(&cfg_path, e.message))?
        } else {
            cfg
        };
        // A new run's model before its experiment is recorded: a start that
        // cannot be read leaves no run behind to block the retry.
        let first = if latest.exists() {
            None
        } else {
            Some(Self::first_model(&cfg)?)
        };
        if !recorded {
            let text = format!(
                "# The experiment of this run (written by mdqn train).\n{}",
                cfg.to_toml()
            );
            std::fs::write(&cfg_path, text).map_err(|e| run_err(&cfg_path, e.to_string()))?;
        }
        let mut dataset = Dataset::open_or_create(dataset_path)?;
        dataset.set_durability(cfg.durability())?;
        let (model, progress, tally, finished) = if latest.exists() {
            let l = checkpoint::load(&latest)?;
            let progress: Progress = l
                .metadata
                .get("progress")
                .and_then(|p| serde_json::from_str(p).ok())
                .ok_or_else(|| {
                    run_err(
                        &latest,
                        "has no progress entry; it is not a run's checkpoint".into(),
                    )
                })?;
            // (Checkpoints before the tally have none: the figures then count
            // from the resumption.)
            fn note<T: serde::de::DeserializeOwned>(
                m: &BTreeMap<String, String>,
                k: &str,
            ) -> Option<T> {
                m.get(k).and_then(|t| serde_json::from_str(t).ok())
            }
            let tally: Tally = note(&l.metadata, "tally").unwrap_or_default();
            let finished: Option<EpisodeFigures> = note(&l.metadata, "finished_episode");
            (l.model, progress, tally, finished)
        } else {
            let model = first.expect("made above for a run not begun");
            (
                model,
                Progress {
                    episode: 1,
                    phase: Phase::Generate,
                },
                Tally::default(),
                None,
            )
        };
        if latest.exists() {
            check_progress(&latest, &progress, &cfg, &dataset)?;
        }
        let mut model = model;
        model.set_precision(cfg.precisions());
        // A finished run whose experiment was extended goes on to its next day.
        let progress = match progress.phase {
            Phase::Done if progress.episode < cfg.experiment.episodes => Progress {
                episode: progress.episode + 1,
                phase: Phase::Generate,
            },
            _ => progress,
        };
        let events = if cfg.experiment.tensorboard {
            let tb = RunDir::new(dir).tensorboard();
            Some(EventWriter::create(&tb).map_err(|e| run_err(&tb, e.to_string()))?)
        } else {
            None
        };
        let mut run = Run {
            _lock: lock,
            dir: dir.to_path_buf(),
            events,
            memory: ReplayMemory::new(Self::replay_config(&cfg)),
            cfg,
            model,
            dataset,
            progress,
            show_progress: true,
            tally,
            finished,
            after_episode: None,
        };
        if !latest.exists() {
            run.save(&RunDir::episode_name(0))?;
            run.save(RunDir::latest_name())?;
        }
        if let Some(f) = run.finished.clone() {
            if !run.logged_episodes()?.contains(&f.episode) {
                run.log_episode(&f)?;
            }
        }
        // The replay memory is what the dataset holds (the last N transitions).
        let loaded = run.memory.load(
            &run.dataset,
            &[],
            Some(&Self::reward_rule(&run.cfg)),
            |_| {},
        )?;
        if loaded > 0 {
            tracing::info!(
                "resumed {}: episode {} ({:?}), {} steps replayed into memory",
                dir.display(),
                run.progress.episode,
                run.progress.phase,
                loaded
            );
        }
        Ok(run)
    }

    /// Calls `hook` after each episode's checkpoints and log line.
    pub fn after_episode(mut self, hook: EpisodeHook) -> Self {
        self.after_episode = Some(hook);
        self
    }

    /// Switches the progress bars off (tests, logs).
    pub fn quiet(mut self) -> Self {
        self.show_progress = false;
        self
    }

    /// The model.
    pub fn model(&self) -> &Mdqn {
        &self.model
    }

    /// The dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    /// Where it stands.
    pub fn progress(&self) -> Progress {
        self.progress
    }

    fn save(&self, name: &str) -> Result<(), LearnError> {
        let mut notes = BTreeMap::new();
        notes.insert(
            "progress".to_string(),
            serde_json::to_string(&self.progress).expect("serialisable"),
        );
        notes.insert(
            crate::checkpointed::EXPERIMENT_KEY.to_string(),
            self.cfg.to_toml(),
        );
        notes.insert(
            crate::checkpointed::PREPROCESSING_KEY.to_string(),
            self.cfg.preprocessor().to_note(),
        );
        notes.insert(
            mdqn_model::provenance::STREAMS_KEY.to_string(),
            self.provenance().to_note(),
        );
        notes.insert(
            "tally".to_string(),
            serde_json::to_string(&self.tally).expect("serialisable"),
        );
        if let Some(f) = &self.finished {
            notes.insert(
                "finished_episode".to_string(),
                serde_json::to_string(f).expect("serialisable"),
            );
        }
        checkpoint::save(
            &self.model,
            &RunDir::new(&self.dir).checkpoint(name),
            &notes,
        )?;
        Ok(())
    }

    /// A new run's model: Torch7's initialisation from the seed, with the
    /// online weights of `experiment.start`'s learned streams where given
    /// (targets = online, a fresh optimiser).
    fn first_model(cfg: &ExperimentConfig) -> Result<Mdqn, LearnError> {
        let mut model = Mdqn::new(cfg.experiment.seed, Self::rmsprop(cfg));
        let start = &cfg.experiment.start;
        if start.is_empty() {
            return Ok(model);
        }
        let path = Path::new(start);
        let from = checkpoint::load(path)?;
        let origins = Provenance::from_metadata(&from.metadata).map_err(|m| LearnError::Run {
            path: path.to_path_buf(),
            message: m,
        })?;
        let mut taken = Vec::new();
        for kind in Camera::BOTH {
            if origins.get(kind).is_learned() {
                mdqn_model::dqn::copy_params(
                    from.model.stream(kind).online.as_ref(),
                    model.stream_mut(kind).online.as_mut(),
                );
                taken.push(kind.name());
            }
        }
        if taken.is_empty() {
            return Err(LearnError::Run {
                path: path.to_path_buf(),
                message: "holds no trained or imported stream to start from (experiment.start)"
                    .into(),
            });
        }
        model.sync_targets();
        tracing::info!(
            "starting from the {} weights of {} (targets = online, a fresh optimiser)",
            taken.join(" and "),
            path.display()
        );
        Ok(model)
    }

    /// Where the streams come from: those the experiment trains are the
    /// run's, however many updates they have had; the others stay as
    /// initialised.
    fn provenance(&self) -> Provenance {
        let seed = self.cfg.experiment.seed;
        let (use_g, use_d) = self.streams();
        let mut p = Provenance::initialised(&format!(
            "torch7-default seed={seed} (depth: seed+1), not trained by this run"
        ));
        for (kind, used) in [(Camera::Gray, use_g), (Camera::Depth, use_d)] {
            if used {
                let updates = self.model.stream(kind).optimizer.updates;
                let start = match self.cfg.experiment.start.as_str() {
                    "" => String::new(),
                    s => format!(", starting from {s}"),
                };
                p.set(
                    kind,
                    Origin::Trained {
                        from: format!(
                            "mdqn train {}, seed {seed}, {updates} updates{start}",
                            self.dir.display()
                        ),
                    },
                );
            }
        }
        p
    }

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
            let f = &figures;
            log_scalars(
                &mut self.events,
                e,
                &[
                    ("episode/handshakes_ok", f.successes as f32),
                    ("episode/handshakes_failed", f.failures as f32),
                    ("episode/reward", f.reward as f32),
                    ("episode/epsilon", f.epsilon as f32),
                    ("episode/wait", f.actions[0] as f32),
                    ("episode/look", f.actions[1] as f32),
                    ("episode/wave", f.actions[2] as f32),
                    ("episode/handshake", f.actions[3] as f32),
                    ("episode/td_error_gray", f.td_error[0] as f32),
                    ("episode/td_error_depth", f.td_error[1] as f32),
                    ("episode/max_q_gray", f.max_q[0] as f32),
                    ("episode/max_q_depth", f.max_q[1] as f32),
                    ("episode/generation_seconds", f.generation_seconds as f32),
                    ("episode/training_seconds", f.training_seconds as f32),
                ],
            );
            all.push(figures);
        }
        Ok(all)
    }

    fn episode_log(&self) -> PathBuf {
        self.dir.join(EPISODE_LOG)
    }

    /// The episodes `episodes.jsonl` has a line for.
    fn logged_episodes(&self) -> Result<Vec<u64>, LearnError> {
        let path = self.episode_log();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => {
                return Err(LearnError::Run {
                    path,
                    message: e.to_string(),
                })
            }
        };
        Ok(text
            .lines()
            .filter_map(|l| serde_json::from_str::<EpisodeFigures>(l).ok())
            .map(|f| f.episode)
            .collect())
    }

    fn log_episode(&self, figures: &EpisodeFigures) -> Result<(), LearnError> {
        use std::io::Write;
        let path = self.episode_log();
        let line = serde_json::to_string(figures).expect("serialisable");
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .and_then(|mut f| writeln!(f, "{line}"))
            .map_err(|e| LearnError::Run {
                path,
                message: e.to_string(),
            })
    }

    fn fill_episode_counts(&self, f: &mut EpisodeFigures) -> Result<(), LearnError> {
        if let Some(ep) = self
            .dataset
            .episodes()?
            .into_iter()
            .find(|s| s.id == f.episode as i64)
        {
            f.steps = ep.steps as u64;
            f.successes = ep.successes as u64;
            f.failures = ep.failures as u64;
            f.reward = ep.reward_sum;
            f.actions = ep.actions.map(|a| a as u64);
        }
        f.epsilon = self.epsilon().at(self.model.counters.steps);
        Ok(())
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
        // Steps already recorded (a resumed run): the environment catches up.
        let done: Vec<i64> = self.dataset.steps_of(e as i64)?;
        let actions: Vec<Action> = done
            .iter()
            .map(|&s| {
                self.dataset
                    .load_step_logs(e as i64, s)
                    .map(|r| Action::from_index(r.action as usize).expect("0..4"))
            })
            .collect::<Result<_, _>>()?;
        let (mut obs, mut truth) = env.resume(e, &actions)?;
        if done.is_empty() {
            let info = env.info();
            let meta = EpisodeMeta {
                started_at: info.started_at,
                place: info.place,
                environment: info.environment,
                scenario: info.scenario,
                seed: info.seed,
                reward_rule: rule.describe(),
                notes: String::new(),
            };
            if !self.dataset.episodes()?.iter().any(|x| x.id == e as i64) {
                self.dataset.add_episode(Some(e as i64), &meta)?;
            }
        }
        // Steps recorded by a process that stopped: their time is what their
        // recorded clock says, from the first one's start to the last one's end.
        if done.len() as u64 > self.tally.generation_steps {
            let first = done[self.tally.generation_steps as usize];
            let last = *done.last().expect("non-empty");
            let t0 = self.dataset.load_step_logs(e as i64, first)?.started_at;
            let t1 = self.dataset.load_step_logs(e as i64, last)?.ended_at;
            if let (Some(t0), Some(t1)) = (t0, t1) {
                self.tally.generation_seconds += (t1 - t0).max(0.0);
            }
            self.tally.generation_steps = done.len() as u64;
            self.save(RunDir::latest_name())?;
        }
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
        let bar = if period > 0.0 {
            let b = self.bar(
                period.ceil() as u64,
                &format!("day {e} data generation (s)"),
            );
            b.set_position(day_start.map_or(0.0, |t| unix_now() - t).max(0.0) as u64);
            b
        } else {
            let b = self.bar(t_max, &format!("day {e} data generation"));
            b.set_position(done.len() as u64);
            b
        };
        // (A day whose period ran out while mdqn was stopped ends with the
        // next step, so that its last recorded step is terminal.)
        // Each step is compressed and committed by a thread with its own
        // connection while the next one is decided and simulated; a step
        // counts (enters the replay memory) once its commit has returned,
        // and the phase ends only when the last one has.
        let mut writer = Dataset::open(self.dataset.path())?;
        writer.set_durability(self.cfg.durability())?;
        let record_states = self.cfg.memory.record_states;
        let compress = record_states || self.cfg.memory.storage == Storage::Compressed;
        let (use_g, use_d) = self.streams();
        let (mut succ, mut fail) = (0u64, 0u64);
        let (finished, last) = std::thread::scope(|scope| -> Result<_, LearnError> {
            let (job_tx, job_rx) = std::sync::mpsc::sync_channel::<Commit>(1);
            let (done_tx, done_rx) = std::sync::mpsc::sync_channel(1);
            let prep = &prep;
            scope.spawn(move || {
                for job in job_rx {
                    let r = job.commit(&mut writer, prep, record_states, compress);
                    if done_tx.send(r).is_err() {
                        return;
                    }
                }
            });
            let mut in_flight = false;
            // The step in flight counts once committed.
            let settle = |memory: &mut ReplayMemory, in_flight: &mut bool| {
                if std::mem::take(in_flight) {
                    let (stored, blobs) = done_rx
                        .recv()
                        .expect("the committing thread answers each step")?;
                    memory.push_compressed(stored, blobs);
                }
                Ok::<(), LearnError>(())
            };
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
                let job = Commit {
                    record: StepRecord {
                        episode: e as i64,
                        step: step as i64,
                        gray: if use_g {
                            std::mem::take(&mut obs.gray)
                        } else {
                            Vec::new()
                        },
                        depth: if use_d {
                            std::mem::take(&mut obs.depth)
                        } else {
                            Vec::new()
                        },
                        action: action.index() as u8,
                        raw_reward: out.raw_reward,
                        reward,
                        terminal,
                        started_at: Some(started),
                        ended_at: Some(ended),
                        decision: Some(decision.clone()),
                    },
                    stored,
                    judgement: truth.as_ref().map(|t| Judgement {
                        judge: mdqn_data::SIMULATOR_JUDGE.into(),
                        appropriate: t.appropriate.0,
                        note: t.reason.clone(),
                    }),
                };
                // The step before must have committed before this one goes.
                settle(&mut self.memory, &mut in_flight)?;
                job_tx
                    .send(job)
                    .expect("the committing thread takes each step");
                in_flight = true;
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
                    log_scalars(
                        &mut self.events,
                        self.model.counters.steps,
                        &[
                            ("generation/epsilon", decision.epsilon as f32),
                            ("generation/handshakes_ok_today", succ as f32),
                            ("generation/handshakes_failed_today", fail as f32),
                        ],
                    );
                }
                obs = out.observation;
                truth = out.truth;
                if terminal {
                    last = Some(step);
                    break true;
                }
            };
            settle(&mut self.memory, &mut in_flight)?;
            Ok((finished, last))
        })?;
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

    fn bar(&self, len: u64, what: &str) -> ProgressBar {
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

    /// max Q̂(s′) of the states at `positions` (the next states of the
    /// phase's minibuffers, in memory order, in fixed batches), computed once:
    /// the target networks are frozen for the whole phase. A state without
    /// this camera has none (`None`), and a minibatch that needs it is not
    /// trained, as when the targets are computed in each update.
    /// The states are decoded one batch ahead, by a thread of their own.
    fn precompute_targets(
        &mut self,
        memory: &ReplayMemory,
        kind: Camera,
        positions: &[usize],
    ) -> Result<Vec<Option<f32>>, LearnError> {
        let cam = kind;
        let mut out = vec![None; memory.len_steps()];
        let present: Vec<usize> = positions
            .iter()
            .copied()
            .filter(|&p| memory.has_state(p, cam))
            .collect();
        let chunks: Vec<&[usize]> = present.chunks(32).collect();
        let model = &mut self.model;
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
                let q = model.stream_mut(kind).target_max_q(t)?;
                for (&p, v) in chunk.iter().zip(q) {
                    out[p] = Some(v);
                }
                Ok(true)
            },
        )?;
        Ok(out)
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
                    Some(self.precompute_targets(memory, Camera::Gray, &next)?)
                } else {
                    None
                },
                if use_d {
                    Some(self.precompute_targets(memory, Camera::Depth, &next)?)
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
                    log_scalars(
                        &mut self.events,
                        self.model.counters.updates,
                        &[
                            ("training/td_error_gray", td_mean[0] as f32),
                            ("training/td_error_depth", td_mean[1] as f32),
                            ("training/max_q_gray", q_mean[0] as f32),
                            ("training/max_q_depth", q_mean[1] as f32),
                        ],
                    );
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

/// A step of the data-generation phase on its way to the dataset.
struct Commit {
    record: StepRecord,
    /// Its preprocessed states, for the replay memory.
    stored: StoredStep,
    judgement: Option<Judgement>,
}

impl Commit {
    /// Compresses its states where they are recorded or kept compressed,
    /// commits it, and hands back what the replay memory takes.
    fn commit(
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
enum Job<'a> {
    /// Replay r's minibatch b, of these transitions.
    Minibatch(u64, u64, &'a [usize]),
    /// Replay r is done.
    EndOfReplay(u64),
}

/// A stream's minibatch from its assembled batch and, where precomputed,
/// the max Q̂(s′) of every state; `None` where the camera is missing.
fn minibatch(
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

/// Refuses a checkpoint whose position does not fit the experiment or the
/// dataset beside it (a checkpoint or dataset of another run, or an old
/// copy of one), which would otherwise end or train the run wrongly.
fn check_progress(
    latest: &Path,
    progress: &Progress,
    cfg: &ExperimentConfig,
    dataset: &Dataset,
) -> Result<(), LearnError> {
    let e = progress.episode;
    let refuse = |what: String| LearnError::Run {
        path: latest.to_path_buf(),
        message: format!(
            "says the run is at episode {e} ({:?}), but {what}; restore the checkpoint \
             and dataset of one moment (or start a new run in another directory)",
            progress.phase
        ),
    };
    if e == 0 || e > cfg.experiment.episodes {
        return Err(refuse(format!(
            "the experiment has episodes 1 to {}",
            cfg.experiment.episodes
        )));
    }
    if let Phase::Train { replay, .. } = progress.phase {
        if replay > cfg.training.experience_replays {
            return Err(refuse(format!(
                "an episode has {} experience replays",
                cfg.training.experience_replays
            )));
        }
    }
    let ids: Vec<u64> = dataset
        .episodes()?
        .iter()
        .filter(|x| x.steps > 0)
        .map(|x| x.id as u64)
        .collect();
    let done: Vec<u64> = (1..e).collect();
    let fits = match progress.phase {
        // The day in progress may have recorded steps, or none yet.
        Phase::Generate => ids == done || ids == (1..=e).collect::<Vec<_>>(),
        _ => ids == (1..=e).collect::<Vec<_>>(),
    };
    if !fits {
        return Err(refuse(format!(
            "the dataset holds steps of episodes {ids:?}"
        )));
    }
    Ok(())
}

/// Takes the run directory's exclusive lock (an advisory `flock` on
/// `lock`, released when the returned file closes, also when the process
/// dies) and writes this process's id into it. A second process refuses at
/// once, naming the holder: two processes on one run would train on stale
/// memories and overwrite each other's checkpoints.
fn lock_run_dir(dir: &Path) -> Result<std::fs::File, LearnError> {
    use std::io::{Read, Seek, Write};
    let path = RunDir::new(dir).lock();
    let err = |message: String| LearnError::Run {
        path: path.clone(),
        message,
    };
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| err(e.to_string()))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = f.read_to_string(&mut holder);
            let holder = holder.trim();
            let who = if holder.is_empty() {
                "another process".to_string()
            } else {
                format!("process {holder}")
            };
            return Err(err(format!(
                "the run {} is in use by {who}; wait for it to end or stop it \
                 (Ctrl-C, or kill {}), then run this again",
                dir.display(),
                if holder.is_empty() { "it" } else { holder }
            )));
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(err(format!("cannot lock the run directory: {e}")))
        }
    }
    f.set_len(0)
        .and_then(|_| f.rewind())
        .and_then(|_| writeln!(f, "{}", std::process::id()))
        .and_then(|_| f.flush())
        .map_err(|e| err(e.to_string()))?;
    Ok(f)
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The stream-level fusion used for acting, re-exported for evaluation.
pub fn fused(q: &[&[f32]], rule: Normalisation) -> Vec<f32> {
    fuse(q, rule).values
}
