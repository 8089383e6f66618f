//! `mdqn train`: the experiment.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use mdqn_learn::eval;
use mdqn_learn::{ExperimentConfig, Phase, Run};
use mdqn_model::checkpoint;

/// Options of `mdqn train`.
#[derive(Args)]
pub struct TrainArgs {
    /// The experiment.
    #[command(flatten)]
    experiment: ExperimentArgs,
    /// Failure penalty of the reward function.
    #[arg(long, allow_negative_numbers = true)]
    penalty: Option<f64>,
    /// Held-out seeds per scenario of the closing Table I (0: none).
    #[arg(long, default_value_t = 10)]
    eval_seeds: u64,
    /// Let --episodes add episodes to an existing (or finished) run; any
    /// other change of an existing run's settings is refused.
    #[arg(long)]
    extend: bool,
    /// Node-local directory for the dataset when the run directory is on a
    /// network filesystem (default: $SLURM_TMPDIR, else $TMPDIR).
    #[arg(long)]
    scratch: Option<PathBuf>,
}

/// The exit code of a run stopped by SIGTERM (128 + 15, as a shell reports
/// it): resumable; a Slurm task that sees it requeues itself.
pub const EXIT_TERMINATED: i32 = 143;

/// Set by SIGTERM (what Slurm sends before a preemption or the time limit).
static TERMINATED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigterm(_: libc::c_int) {
    TERMINATED.store(true, Ordering::SeqCst);
}

/// Makes SIGTERM stop the run after its step or minibatch, as Ctrl-C does.
fn catch_sigterm() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGTERM,
            on_sigterm as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
    }
}

/// Options that say which experiment to run and where (`mdqn train` and
/// `mdqn sweep`).
#[derive(Args)]
pub struct ExperimentArgs {
    /// Experiment file (default: the paper's protocol).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory: created, or resumed where it stopped (default:
    /// runs/default, or runs/quick with --quick).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// A short but real experiment on the paper's settings: 3 days of 400
    /// steps, ε annealed over those 1200 steps (a few minutes on 2 cores).
    #[arg(long)]
    quick: bool,
    /// Where the robot acts: `simulator` (the default), `pepper` or `ros2`
    /// (default: the experiment file's `environment.kind`).
    #[arg(long)]
    env: Option<String>,
    /// The robot's address, e.g. `tcp://pepper.local:9559` (with `--env pepper`).
    #[arg(long)]
    url: Option<String>,
    /// Episodes (days), M.
    #[arg(long)]
    episodes: Option<u64>,
    /// Steps of each data-generation phase, T.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Any other setting, as section.key=value (repeatable).
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Weights to start a new run from: an mdqn checkpoint, or a plain
    /// safetensors file of PyTorch names (`gray.conv1.weight`, …); their
    /// online weights, with targets = online and a fresh optimiser.
    #[arg(long, value_name = "CHECKPOINT")]
    start: Option<PathBuf>,
    /// Also write TensorBoard event files into RUN/tensorboard.
    #[arg(long)]
    tensorboard: bool,
}

impl ExperimentArgs {
    fn run_dir(&self) -> PathBuf {
        self.run.clone().unwrap_or_else(|| {
            PathBuf::from(if self.quick {
                "runs/quick"
            } else {
                "runs/default"
            })
        })
    }

    /// The experiment file with these options applied, and `penalty` as the
    /// failure penalty where given.
    pub fn config(&self, penalty: Option<f64>) -> Result<ExperimentConfig> {
        self.over(ExperimentConfig::default(), penalty)
    }

    /// `base` (the experiment file instead, where one is given) with these
    /// options applied.
    fn over(&self, base: ExperimentConfig, penalty: Option<f64>) -> Result<ExperimentConfig> {
        let mut cfg = match &self.config {
            Some(p) => ExperimentConfig::from_file(p)?,
            None => base,
        };
        let mut sets = Vec::new();
        if self.quick {
            sets.extend(
                [
                    "experiment.episodes=3",
                    "experiment.steps_per_episode=400",
                    "policy.epsilon_steps=1200",
                ]
                .map(String::from),
            );
        }
        sets.extend(self.sets.iter().cloned());
        if self.tensorboard {
            sets.push("experiment.tensorboard=true".into());
        }
        if let Some(v) = self.episodes {
            sets.push(format!("experiment.episodes={v}"));
        }
        if let Some(v) = self.steps {
            sets.push(format!("experiment.steps_per_episode={v}"));
        }
        if let Some(v) = self.seed {
            sets.push(format!("experiment.seed={v}"));
        }
        if let Some(p) = &self.start {
            let abs =
                std::fs::canonicalize(p).with_context(|| format!("--start {}", p.display()))?;
            sets.push(format!(
                "experiment.start={}",
                serde_json::to_string(&abs.to_string_lossy())?
            ));
        }
        if let Some(v) = penalty {
            // (TOML spells them nan and inf; the range check names them.)
            sets.push(match v {
                v if v.is_nan() => "reward.penalty=nan".into(),
                v if v.is_infinite() => {
                    format!("reward.penalty={}inf", if v < 0.0 { "-" } else { "" })
                }
                v => format!("reward.penalty={v:?}"),
            });
        }
        if let Some(v) = &self.env {
            sets.push(format!("environment.kind={v:?}"));
        }
        if let Some(v) = &self.url {
            sets.push(format!("pepper.url={v:?}"));
        }
        cfg.set_all(&sets).map_err(crate::Usage)?;
        Ok(cfg)
    }
}

/// The experiment of `mdqn train`: a new run's from the options; an
/// existing run's own, which the options may not change (they were once
/// dropped silently), except that with --extend --episodes may add episodes.
fn run_config(
    args: &TrainArgs,
    dir: &std::path::Path,
) -> Result<(ExperimentConfig, Option<Extension>)> {
    // A damaged or lost record would be read as the defaults below.
    mdqn_learn::learner::check_recorded_experiment(dir)?;
    let stored_path = mdqn_learn::RunDir::new(dir).config();
    if !stored_path.exists() {
        return Ok((args.experiment.config(args.penalty)?, None));
    }
    let stored = ExperimentConfig::from_recorded_file(&stored_path)?;
    let wanted = args.experiment.over(stored.clone(), args.penalty)?;
    // (Writing TensorBoard events or not, or where a sweep submits its
    // jobs, changes nothing of the run.)
    let diff: Vec<_> = stored
        .differences(&wanted)
        .into_iter()
        .filter(|d| !ExperimentConfig::is_bookkeeping(&d.0))
        .collect();
    if diff.is_empty() {
        return Ok((wanted, None));
    }
    let more_episodes = diff.iter().all(|d| d.0 == "experiment.episodes")
        && wanted.experiment.episodes > stored.experiment.episodes;
    if args.extend && more_episodes {
        let dataset = mdqn_learn::RunDir::new(dir).dataset();
        let done = mdqn_learn::learner::progress_of(dir).is_some_and(|p| p.phase == Phase::Done);
        if done && !dataset.exists() {
            // (Refused before the experiment is rewritten: the run stays as
            // it was.)
            refuse!(
                "{} is missing: an extended run's next days train on the steps of the days \
                 before, and this run's were removed when it finished (a sweep removes them \
                 without --keep-datasets). Put the dataset back to extend it, or train a new \
                 run of {} episodes in another directory",
                dataset.display(),
                wanted.experiment.episodes
            );
        }
        let text = format!(
            "# The experiment of this run (written by mdqn train; extended to {} episodes).\n{}",
            wanted.experiment.episodes,
            wanted.to_toml()
        );
        let before = std::fs::read(&stored_path)
            .with_context(|| format!("reading {}", stored_path.display()))?;
        checkpoint::write_atomic(&stored_path, text.as_bytes())?;
        let extension = Extension {
            path: stored_path,
            before,
            episodes: (stored.experiment.episodes, wanted.experiment.episodes),
            opened: false,
        };
        return Ok((wanted, Some(extension)));
    }
    let lines: Vec<String> = diff
        .iter()
        .map(|(k, have, asked)| format!("  {k}: {have} in the run, {asked} asked"))
        .collect();
    let hint = if more_episodes {
        "add --extend to add the episodes"
    } else {
        "run it with the options it was started with (or none), or start a new run with --run elsewhere"
    };
    Err(crate::Usage(format!(
        "{} is an existing run whose settings these options would change:\n{}\n{hint}",
        dir.display(),
        lines.join("\n")
    ))
    .into())
}

/// An extension of the run's experiment, written into its `config.toml`
/// before the run opens (which reads it there) and put back as it was if
/// the run does not open: a failed --extend leaves the run as it was.
struct Extension {
    path: std::path::PathBuf,
    before: Vec<u8>,
    /// (from, to) episodes.
    episodes: (u64, u64),
    opened: bool,
}

impl Drop for Extension {
    fn drop(&mut self) {
        if !self.opened {
            if let Err(e) = checkpoint::write_atomic(&self.path, &self.before) {
                eprintln!(
                    "{}: the extension could not be undone ({e}); it says {} episodes",
                    self.path.display(),
                    self.episodes.1
                );
            }
        }
    }
}

/// A run's error, with what to do where a full disk caused it.
fn with_disk_full_hint(e: mdqn_learn::LearnError) -> anyhow::Error {
    let full = e.is_disk_full();
    let e = anyhow::Error::from(e);
    if full {
        e.context(
            "the disk is full; make room on it and run the same command again, which continues \
             from the last recorded step",
        )
    } else {
        e
    }
}

/// A failure of the dataset's copy to or from scratch, as the learner's.
fn bookkeeping(e: anyhow::Error) -> mdqn_learn::LearnError {
    let full = |c: &(dyn std::error::Error + 'static)| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(mdqn_data::fs::is_full)
            || c.downcast_ref::<mdqn_data::DataError>()
                .is_some_and(mdqn_data::DataError::is_disk_full)
            || c.downcast_ref::<mdqn_learn::LearnError>()
                .is_some_and(mdqn_learn::LearnError::is_disk_full)
    };
    mdqn_learn::LearnError::Bookkeeping {
        bad_input: e.chain().any(crate::is_bad_input),
        disk_full: e.chain().any(full),
        message: crate::error_text(&e),
    }
}

/// Runs (or resumes) an experiment; Ctrl-C or SIGTERM stops it cleanly
/// between steps.
pub fn train(args: TrainArgs) -> Result<()> {
    let dir = args.experiment.run_dir();
    if dir.join(crate::sweep::PLAN_FILE).exists() {
        refuse!(
            "{} is a sweep's directory (it has {}), not one run's; train in one of its \
             agents' directories, or in another --run",
            dir.display(),
            crate::sweep::PLAN_FILE
        );
    }
    let (cfg, mut extension) = run_config(&args, &dir)?;
    if cfg.environment.kind == mdqn_learn::config::EnvironmentKind::Simulator {
        crate::end_quietly_on_closed_stdout();
    }
    let run_dir = mdqn_learn::RunDir::new(&dir);
    // Asked only where the dataset is gone (a run's checkpoint is not read
    // twice at every start).
    let done_without_dataset = !run_dir.dataset().exists()
        && mdqn_learn::learner::progress_of(&dir)
            .is_some_and(|p| p.phase == Phase::Done && p.episode >= cfg.experiment.episodes);
    let scratch = match crate::scratch::Scratch::for_run(&dir, args.scratch.as_deref()) {
        // A scratch directory mdqn refuses never held a dataset of this
        // run, and a finished one needs none.
        Err(e) if done_without_dataset => {
            tracing::debug!("scratch not used: {e:#}");
            None
        }
        s => s?,
    };
    // A dataset on scratch that the run goes on from is copied back first.
    let nothing_to_train = done_without_dataset
        && !match &scratch {
            Some(s) => s.holds_the_run()?,
            None => false,
        };
    if nothing_to_train {
        // A sweep's finished agent (its dataset removed), started again.
        println!(
            "run {}: all {} episodes are done and its dataset was removed; nothing to train",
            dir.display(),
            cfg.experiment.episodes
        );
        return final_table(&cfg, &run_dir, args.eval_seeds);
    }
    // The environment first: a run is created only once it can start.
    let (mut env, stopper) = crate::environment::environment(&cfg)?;
    // Whether the dataset on scratch may be newer than the run directory's
    // copy (it was kept from a process that stopped without copying it
    // back, and no episode has ended since): then copied back at exit,
    // done or not.
    let scratch_ahead = Arc::new(AtomicBool::new(false));
    let opened = match &scratch {
        None => Run::open(&dir, cfg),
        Some(s) => {
            let mut stage = || {
                s.stage_in()
                    .map(|kept| scratch_ahead.store(kept, Ordering::SeqCst))
                    .map_err(bookkeeping)
            };
            Run::open_with_dataset(&dir, cfg, &s.dataset(), &mut stage).map(|run| {
                let saved = s.clone();
                let (s, ahead) = (s.clone(), scratch_ahead.clone());
                run.on_save(Box::new(move |at| saved.note_saving(at)))
                    .after_episode(Box::new(move |ds, at| {
                        s.copy_back(ds, at).map_err(bookkeeping)?;
                        ahead.store(false, Ordering::SeqCst);
                        s.note_in_use();
                        Ok(())
                    }))
            })
        }
    };
    let mut run = opened
        .map_err(with_disk_full_hint)
        .with_context(|| format!("opening the run in {}", dir.display()))?;
    if let Some(x) = &mut extension {
        x.opened = true;
        println!(
            "run {}: extended from {} to {} episodes",
            dir.display(),
            x.episodes.0,
            x.episodes.1
        );
    }
    if let Some(s) = &scratch {
        s.note_in_use();
    }
    let cfg = ExperimentConfig::from_recorded_file(&dir.join(mdqn_learn::learner::CONFIG_FILE))?;
    catch_sigterm();
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A robot stops moving at once; the run stops after the step.
        let _ = ctrlc::set_handler(move || {
            stop.store(true, Ordering::SeqCst);
            if let Some(s) = &stopper {
                if let Err(e) = s.stop() {
                    eprintln!("could not stop the robot: {e}");
                }
            }
        });
    }
    println!(
        "run {}: {} episodes of {} steps in the {} ({}), from episode {} ({:?})",
        dir.display(),
        cfg.experiment.episodes,
        cfg.experiment.steps_per_episode,
        cfg.environment.kind,
        if cfg.environment.kind == mdqn_learn::config::EnvironmentKind::Simulator {
            cfg.environment.scenario.clone()
        } else {
            cfg.pepper.url.clone()
        },
        run.progress().episode,
        run.progress().phase
    );
    let result = run
        .run(env.as_mut(), &|| {
            stop.load(Ordering::SeqCst) || TERMINATED.load(Ordering::SeqCst)
        })
        .map_err(with_disk_full_hint);
    let progress = run.progress();
    if let Some(s) = &scratch {
        // At exit, also after a failure: what was recorded is kept. (A run
        // that ended done was copied at the end of its last episode, or was
        // done and unchanged when it was opened, unless its copy back had
        // failed. A failure can come after the position says done: its
        // last checkpoint, say.)
        let copied = if result.is_ok()
            && progress.phase == Phase::Done
            && !scratch_ahead.load(Ordering::SeqCst)
        {
            Ok(())
        } else {
            s.copy_back(run.dataset(), progress)
        };
        if let Err(e) = copied {
            // Noted while the run directory is still locked, so that nothing
            // can change what the note names in between.
            let noted = s.note_ahead();
            drop(run);
            let copy_error = crate::error_text(&e);
            match &result {
                // The episode's copy back that stopped the run, again.
                Err(stopped) if crate::error_text(stopped).contains(&copy_error) => {}
                Err(stopped) => eprintln!("error: {}", crate::error_text(stopped)),
                Ok(_) => {}
            }
            eprintln!("error: {copy_error}");
            if let Err(e) = &noted {
                eprintln!("error: {}", crate::error_text(e));
            }
            bail!(
                "the dataset could not be copied back; it is still in {}{}",
                s.dataset().display(),
                if noted.is_ok() {
                    ", and the same command on this node (with the same scratch directory) goes \
                     on from it; elsewhere the run goes back to the copy in the run directory"
                } else {
                    "; the next start may replace it with the run directory's copy: copy it \
                     away first to keep it"
                }
            );
        }
        drop(run);
        s.remove();
    } else {
        drop(run);
    }
    let figures = result?;
    for f in &figures {
        println!(
            "episode {:>3}: {:>5} steps, handshakes {:>4} ok {:>4} failed, reward {:>7.2}, ε {:.3}, {} updates, |TD| {:.4}/{:.4}, max Q {:.3}/{:.3}, {:.0}+{:.0} s",
            f.episode, f.steps, f.successes, f.failures, f.reward, f.epsilon, f.updates, f.td_error[0], f.td_error[1], f.max_q[0], f.max_q[1], f.generation_seconds, f.training_seconds
        );
    }
    let terminated = TERMINATED.load(Ordering::SeqCst);
    if (stop.load(Ordering::SeqCst) || terminated) && progress.phase != Phase::Done {
        println!(
            "stopped{}; run the same command again to continue from episode {} ({:?})",
            if terminated { " by SIGTERM" } else { "" },
            progress.episode,
            progress.phase
        );
        // Stopped is not finished: 128 + the signal, as a shell reports it.
        use std::io::Write;
        let _ = std::io::stdout().flush();
        std::process::exit(if terminated { EXIT_TERMINATED } else { 130 });
    }
    final_table(&cfg, &run_dir, args.eval_seeds)
}

/// Where a finished run's checkpoints are, and Table I of its final agent
/// on `eval_seeds` held-out simulator states (none for 0 or a robot's run).
fn final_table(
    cfg: &ExperimentConfig,
    run_dir: &mdqn_learn::RunDir,
    eval_seeds: u64,
) -> Result<()> {
    println!("done: checkpoints in {}", run_dir.checkpoints().display());
    if cfg.environment.kind == mdqn_learn::config::EnvironmentKind::Simulator && eval_seeds > 0 {
        // Table I of the final agent on held-out simulator states.
        let set = crate::eval::test_set("sim", eval_seeds, &cfg.preprocessor().depth)?;
        let mut m = checkpoint::load(&run_dir.latest())?.model;
        m.set_precision(cfg.precisions());
        let tested = eval::stream_values(&mut m, &set)?;
        let e = eval::judge(
            &eval::decisions_with(&tested, eval::MEAN_SHARE, cfg.fusion()),
            &set,
        );
        println!("Table I on {} held-out simulator states:", set.len());
        print!("{}", eval::table(&e));
        println!("{}", eval::Baselines::of(&set).text());
        // The fusion weighed on validation seeds, as `eval --curve` does.
        let depth = cfg.preprocessor().depth;
        let validation = eval::simulator_validation_set(eval_seeds, &depth)?;
        let held = eval::stream_values(&mut m, &validation)?;
        let f = eval::Fitted::new((&held, &validation), (&tested, &set), cfg.fusion());
        let words = crate::eval::validation_words(eval_seeds, validation.len());
        if f.gray_share == eval::MEAN_SHARE {
            println!("The mean is also the fusion's best share on {words}.");
        } else {
            let mean = &f.mean_validation;
            println!(
                "Table I with the fusion's share fitted on {words} \
                     (grey {:.1}, depth {:.1}; there MDQN {:.1} % against the mean's {:.1} %):",
                f.gray_share,
                1.0 - f.gray_share,
                100.0 * f.validation.fused.accuracy,
                100.0 * mean.fused.accuracy,
            );
            print!("{}", eval::table(&f.test));
        }
    }
    Ok(())
}
