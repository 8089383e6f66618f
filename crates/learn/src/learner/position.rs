//! Where a run stands, and opening one: its lock, its checkpoint checked
//! against its experiment and dataset, its first networks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::tensorboard::EventWriter;
use mdqn_data::replay::{Camera, ReplayMemory};
use mdqn_data::{Dataset, RewardRule};
use mdqn_model::checkpoint;
use mdqn_model::{Mdqn, Origin, Provenance};
use serde::{Deserialize, Serialize};

use super::*;
use crate::config::ExperimentConfig;
use crate::run_dir::RunDir;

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

impl Run {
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
        stage: &mut dyn FnMut() -> Result<(), LearnError>,
    ) -> Result<Run, LearnError> {
        let run_err = |path: &Path, message: String| LearnError::Run {
            path: path.to_path_buf(),
            message,
        };
        let checkpoints = RunDir::new(dir).checkpoints();
        std::fs::create_dir_all(&checkpoints).map_err(LearnError::io(&checkpoints))?;
        let lock = lock_run_dir(dir)?;
        stage()?;
        let cfg_path = dir.join(CONFIG_FILE);
        let latest = latest_checkpoint(dir);
        check_recorded_experiment(dir)?;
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
        // Opened before the experiment is recorded: a dataset that cannot be
        // read, or whose run is lost, leaves nothing behind to block a retry.
        let mut dataset = Dataset::open_or_create(dataset_path)?;
        if !latest.exists() {
            refuse_steps_without_checkpoint(&RunDir::new(dir), dataset_path, &dataset)?;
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
            std::fs::write(&cfg_path, text).map_err(LearnError::io(&cfg_path))?;
        }
        dataset.set_durability(cfg.durability())?;
        let (model, progress, tally, finished, run_id) = if latest.exists() {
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
            let run_id = l.metadata.get(RUN_ID_KEY).cloned();
            if let Some(id) = &run_id {
                let held = dataset.meta(RUN_ID_KEY)?;
                if held.as_deref() != Some(id) {
                    return Err(run_err(
                        dataset_path,
                        format!(
                            "holds the steps of another run ({}), not of the run whose \
                             checkpoint is {} (run {id}): a run's recorded steps are its replay \
                             memory. Put this run's own dataset back, or start a new run in \
                             another directory",
                            held.map_or("a run without a name".into(), |h| format!("run {h}")),
                            latest.display()
                        ),
                    ));
                }
            }
            (l.model, progress, tally, finished, run_id)
        } else {
            let model = first.expect("made above for a run not begun");
            // A new run's own name, in its dataset and each checkpoint.
            let run_id = format!("{:016x}", rand::random::<u64>());
            dataset.set_meta(RUN_ID_KEY, &run_id)?;
            // On disk before any checkpoint names it, whatever the
            // durability: else a power cut could leave a named checkpoint
            // beside a dataset without the name, refused for good.
            dataset.sync()?;
            (
                model,
                Progress {
                    episode: 1,
                    phase: Phase::Generate,
                },
                Tally::default(),
                None,
                Some(run_id),
            )
        };
        // A finished run whose experiment was extended goes on to its next
        // day; checked as that day, which may hold steps recorded before a
        // stop (its first checkpoint comes at its end).
        let progress = match progress.phase {
            Phase::Done if progress.episode < cfg.experiment.episodes => Progress {
                episode: progress.episode + 1,
                phase: Phase::Generate,
            },
            _ => progress,
        };
        if latest.exists() {
            check_progress(&latest, &progress, &cfg, &dataset)?;
        }
        let mut model = model;
        model.set_precision(cfg.precisions());
        let events = if cfg.experiment.tensorboard {
            let tb = RunDir::new(dir).tensorboard();
            Some(EventWriter::create(&tb).map_err(LearnError::io(&tb))?)
        } else {
            None
        };
        let mut run = Run {
            _lock: lock,
            dir: dir.to_path_buf(),
            events,
            memory: ReplayMemory::new(cfg.replay_config()),
            cfg,
            model,
            dataset,
            progress,
            show_progress: true,
            tally,
            finished,
            run_id,
            after_episode: None,
            on_save: None,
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
        let loaded = run
            .memory
            .load(&run.dataset, &[], Some(&run.cfg.reward_rule()), |_| {})?;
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

    /// Calls `hook` before and after each write of the latest checkpoint.
    pub fn on_save(mut self, hook: SaveHook) -> Self {
        self.on_save = Some(hook);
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

    pub(super) fn save(&self, name: &str) -> Result<(), LearnError> {
        let mut notes = BTreeMap::new();
        notes.insert(
            "progress".to_string(),
            serde_json::to_string(&self.progress).expect("serialisable"),
        );
        notes.insert(
            crate::checkpointed::EXPERIMENT_KEY.to_string(),
            self.cfg.to_toml(),
        );
        if let Some(id) = &self.run_id {
            notes.insert(RUN_ID_KEY.to_string(), id.clone());
        }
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
        let path = RunDir::new(&self.dir).checkpoint(name);
        let encoded = checkpoint::encode(&self.model, &path, &notes)?;
        let hook = self
            .on_save
            .as_ref()
            .filter(|_| name == RunDir::latest_name());
        if let Some(hook) = hook {
            hook(Saving::About(&encoded.checksum));
        }
        checkpoint::write_atomic(&path, &encoded.bytes)?;
        if let Some(hook) = hook {
            hook(Saving::Written(&encoded.checksum));
        }
        Ok(())
    }

    /// A new run's model: Torch7's initialisation from the seed, with the
    /// online weights of `experiment.start`'s learned streams where given
    /// (targets = online, a fresh optimiser).
    pub(super) fn first_model(cfg: &ExperimentConfig) -> Result<Mdqn, LearnError> {
        let mut model = Mdqn::new(cfg.experiment.seed, cfg.rmsprop());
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
    pub(super) fn provenance(&self) -> Provenance {
        let seed = self.cfg.experiment.seed;
        let (use_g, use_d) = self.cfg.streams_used();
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
}

/// Refuses a checkpoint whose position does not fit the experiment or the
/// dataset beside it (a checkpoint or dataset of another run, or an old
/// copy of one), which would otherwise end or train the run wrongly.
pub(super) fn check_progress(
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
    let ids = dataset.episodes_with_steps()?;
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

/// The key of a run's name in its checkpoints' metadata and its dataset's
/// `meta` table: a dataset of another run (or none made by a run) beside
/// its checkpoints is refused. Runs begun before it have none.
pub const RUN_ID_KEY: &str = "run_id";

/// Refuses a run whose recorded experiment (`config.toml`) is missing or is
/// not the one its latest checkpoint records (damaged, truncated, its
/// learning edited; episodes, the robot's address and the like may be):
/// read as it is, the defaults would fill what it lacks and the run would
/// go on with other settings. The checkpoint's experiment is written to
/// `config.toml.recovered` for the user to check and put back. Nothing to
/// check before the first checkpoint, or in one that records none.
pub fn check_recorded_experiment(dir: &Path) -> Result<(), LearnError> {
    let latest = latest_checkpoint(dir);
    if !latest.exists() {
        return Ok(());
    }
    let metadata = checkpoint::read_metadata(&latest)?;
    let Some(text) = metadata.get(crate::checkpointed::EXPERIMENT_KEY) else {
        return Ok(());
    };
    let trained = ExperimentConfig::from_recorded_toml(text).map_err(|m| LearnError::Run {
        path: latest.clone(),
        message: format!("its recorded experiment: {m}"),
    })?;
    let cfg_path = dir.join(CONFIG_FILE);
    let problem = if !cfg_path.exists() {
        "is missing".to_string()
    } else {
        match ExperimentConfig::from_recorded_file(&cfg_path) {
            // Unreadable is not damaged: nothing to recover.
            Err(e) if e.unreadable => {
                return Err(LearnError::Unavailable {
                    path: cfg_path,
                    message: e.message,
                })
            }
            Err(e) => format!("is not a valid experiment ({})", e.message),
            Ok(recorded) => {
                // What a user may change in a run's config.toml by hand:
                // its episodes (--extend adds some before the next
                // checkpoint records them; the progress check refuses too
                // few), how to reach its robot, its durability, and what
                // changes nothing of the run.
                let editable = |k: &str| {
                    matches!(k, "experiment.episodes" | "experiment.durability")
                        || k.starts_with("pepper.")
                        || k.starts_with("ros2.")
                        || ExperimentConfig::is_bookkeeping(k)
                };
                let differ: Vec<String> = trained
                    .differences(&recorded)
                    .into_iter()
                    .filter(|(k, _, _)| !editable(k))
                    .map(|(k, was, now)| format!("{k}: {was} in the checkpoint, {now} here"))
                    .collect();
                if differ.is_empty() {
                    return Ok(());
                }
                format!(
                    "is not the experiment the run was trained with ({})",
                    differ.join("; ")
                )
            }
        }
    };
    let recovered = dir.join(format!("{CONFIG_FILE}.recovered"));
    let body = format!(
        "# The experiment of this run, as {} records it (written by mdqn train).\n{}",
        latest.display(),
        trained.to_toml()
    );
    checkpoint::write_atomic(&recovered, body.as_bytes())?;
    Err(LearnError::Run {
        path: cfg_path,
        message: format!(
            "{problem}, but the run has begun ({}); the experiment that checkpoint records is in \
             {}: check it and rename it to {CONFIG_FILE}, then run the same command again",
            latest.display(),
            recovered.display()
        ),
    })
}

/// Refuses a dataset with recorded steps where the run has no latest
/// checkpoint: a new run would train fresh networks on another run's days
/// and write its own steps after them.
fn refuse_steps_without_checkpoint(
    run: &RunDir,
    dataset_path: &Path,
    dataset: &Dataset,
) -> Result<(), LearnError> {
    let days = dataset.episodes_with_steps()?;
    let (Some(first), Some(last)) = (days.first(), days.last()) else {
        return Ok(());
    };
    // Episode k's checkpoint says "episode k + 1, generating": it fits a
    // dataset of days 1 to k, or to k + 1 (whatever that day holds).
    let newest = run
        .episode_checkpoints()
        .unwrap_or_default()
        .into_iter()
        .rfind(|&(k, _)| k >= 1);
    let copy = match newest {
        Some((k, path)) if (k..=k + 1).contains(last) => format!(
            " (or copy {} over it to go on from the end of episode {k})",
            path.display()
        ),
        _ => String::new(),
    };
    Err(LearnError::Run {
        path: dataset_path.to_path_buf(),
        message: format!(
            "holds recorded steps of episodes {first} to {last}, but {} is missing: the \
             run's position and networks are lost. Put that checkpoint back{copy}, or start \
             a new run in another directory",
            run.latest().display()
        ),
    })
}

/// Takes the run directory's exclusive lock (an advisory `flock` on
/// `lock`, released when the returned file closes, also when the process
/// dies) and writes this process's id into it. A second process refuses at
/// once, naming the holder: two processes on one run would train on stale
/// memories and overwrite each other's checkpoints.
pub(super) fn lock_run_dir(dir: &Path) -> Result<std::fs::File, LearnError> {
    use std::io::{Read, Seek, Write};
    let path = RunDir::new(dir).lock();
    let err = |message: String| LearnError::Unavailable {
        path: path.clone(),
        message,
    };
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(LearnError::io(&path))?;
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
        .map_err(LearnError::io(&path))?;
    Ok(f)
}

impl Run {
    /// The day's steps already recorded (a resumed run), with the
    /// environment caught up with them and their time in the tally; a new
    /// day is entered in the dataset.
    pub(super) fn catch_up(
        &mut self,
        env: &mut dyn Environment,
        rule: &RewardRule,
    ) -> Result<(Vec<i64>, Observation, Option<mdqn_env::GroundTruth>), LearnError> {
        let e = self.progress.episode;
        let done: Vec<i64> = self.dataset.steps_of(e as i64)?;
        let actions: Vec<Action> = done
            .iter()
            .map(|&s| {
                self.dataset
                    .load_step_logs(e as i64, s)
                    .map(|r| Action::from_index(r.action as usize).expect("0..4"))
            })
            .collect::<Result<_, _>>()?;
        let (obs, truth) = env.resume(e, &actions)?;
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
        Ok((done, obs, truth))
    }
}
