//! `mdqn sweep`: one agent per failure penalty and seed (the paper's Fig. 8,
//! with error bars), each an ordinary `mdqn train` run directory
//! (resumable, reportable), run side by side on this machine ([`local`]) or
//! as a Slurm job array ([`slurm`]), then gathered ([`collect`]).
//!
//! A sweep directory holds `sweep.json` (the plan: every penalty and seed
//! and its run directory's name), one run per (penalty, seed) under
//! `penalty_<p>/seed_<s>`, and what [`collect`] writes.

mod collect;
mod local;
mod slurm;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use mdqn_learn::learner;
use mdqn_learn::ExperimentConfig;
use serde::{Deserialize, Serialize};

use crate::train::ExperimentArgs;

pub use collect::sweep_report;

/// Where the agents run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// This machine, as many agents at once as its memory and cores allow.
    Local,
    /// A Slurm job array, one task per agent (sbatch).
    Slurm,
}

/// Options of `mdqn sweep`.
#[derive(Args)]
#[command(mut_arg("run", |a| a.help(
    "The sweep's directory: one run directory per agent under it, created or resumed \
     (default: runs/sweep)"
)))]
pub struct SweepArgs {
    /// Failure penalties, one agent per seed each.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,-0.1,-0.2,-0.5,-1"
    )]
    penalty: Vec<f64>,
    /// Training seeds per penalty: the experiment's seed (--seed) and the
    /// next ones.
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// Everything else of the experiment (as `mdqn train`); --run is the
    /// sweep's directory (default: runs/sweep).
    #[command(flatten)]
    experiment: ExperimentArgs,
    /// Held-out seeds per scenario for the evaluation of each agent.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    eval_seeds: u64,
    /// Keep each finished agent's dataset (about 17 GB at the paper's
    /// scale); by default it is removed once the agent is done, keeping its
    /// checkpoints and episodes.jsonl.
    #[arg(long)]
    keep_datasets: bool,
    /// Where the agents run.
    #[arg(long, value_enum, default_value = "local")]
    backend: Backend,
    /// Local: agents at once (default: as many as memory and cores allow).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    jobs: Option<usize>,
    /// Slurm: print the job script instead of submitting it.
    #[arg(long)]
    dry_run: bool,
    /// Slurm partition (default: the experiment's slurm.partition, else
    /// the cluster's default).
    #[arg(long)]
    partition: Option<String>,
    /// Slurm account (default: the experiment's slurm.account).
    #[arg(long)]
    account: Option<String>,
    /// Each task's time limit, as sbatch's --time (default: the
    /// experiment's slurm.time, else 23:59:00); a task stopped at its limit
    /// is requeued and resumes.
    #[arg(long)]
    time: Option<String>,
    /// Slurm: cores per task.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..))]
    cpus_per_task: u32,
    /// Node-local directory for the datasets of runs on a network
    /// filesystem (default: $SLURM_TMPDIR, else $TMPDIR).
    #[arg(long)]
    scratch: Option<PathBuf>,
    /// Only gather the sweep in DIR: Fig. 8 with 95 % confidence intervals
    /// over seeds, Table I per penalty, the runs missing or failed and why.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["dry_run", "jobs"])]
    collect: Option<PathBuf>,
}

/// The plan of a sweep (`sweep.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    /// Every agent.
    pub runs: Vec<Agent>,
    /// Held-out seeds per scenario of the evaluation.
    pub eval_seeds: u64,
}

/// One agent of a sweep.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Agent {
    /// Its failure penalty.
    pub penalty: f64,
    /// Its training seed.
    pub seed: u64,
    /// Its run directory, relative to the sweep's.
    pub dir: String,
}

/// The plan's file in a sweep directory.
pub const PLAN_FILE: &str = "sweep.json";

/// The run directory's name of one agent, relative to the sweep's: the one
/// place that names them.
pub fn run_name(penalty: f64, seed: u64) -> String {
    format!("penalty_{penalty}/seed_{seed}")
}

/// Each attempt at a run, one JSON line each, written by the backends: the
/// exit code and, under Slurm, the job, node and restart count.
pub const ATTEMPTS_FILE: &str = "attempts.jsonl";
/// What each attempt printed (local backend; Slurm writes its own files).
pub const LOG_FILE: &str = "train.log";

/// The last attempt at the run in `dir` its backend recorded.
fn last_attempt(dir: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join(ATTEMPTS_FILE)).ok()?;
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
}

impl Plan {
    /// The agents in `base` not done yet (a sweep started again runs only
    /// those: a finished agent's dataset is gone, its run cannot go on),
    /// and those done whose last attempt failed after its last episode (its
    /// copy back from scratch, say), which the same command finishes: from
    /// scratch on the same node, else by redoing that episode from the
    /// last copy.
    pub fn unfinished(&self, base: &Path) -> Vec<&Agent> {
        self.runs
            .iter()
            .filter(|a| {
                let dir = base.join(&a.dir);
                let done =
                    learner::progress_of(&dir).is_some_and(|p| p.phase == learner::Phase::Done);
                let failed = last_attempt(&dir).is_some_and(|l| l["exit"].as_i64() != Some(0));
                !done || failed
            })
            .collect()
    }

    /// The plan in `dir`.
    pub fn read(dir: &Path) -> Result<Plan> {
        let path = dir.join(PLAN_FILE);
        if !path.exists() {
            refuse_one_run(dir, "")?;
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Usage(format!("{} is not a sweep's plan: {e}", path.display())).into()
        })
    }
}

/// Bytes of memory one agent of `cfg` needs: its replay memory (the last
/// `memory.capacity` steps, or all of them if fewer, each a 198×198×8
/// state per stream, raw or compressed as `memory.storage` says) and about
/// 1 GiB for the networks, the minibatches' activations and the process
/// (the paper's protocol measured 18.0 GB at its peak with raw states,
/// 6.8 GB with compressed ones).
pub fn agent_bytes(cfg: &ExperimentConfig) -> u64 {
    let steps = (cfg.experiment.episodes * cfg.experiment.steps_per_episode)
        .min(cfg.memory.capacity as u64);
    let streams = if cfg.experiment.streams == mdqn_learn::config::Streams::Both {
        2
    } else {
        1
    };
    steps * streams * cfg.memory.storage.state_bytes_planned() as u64 + (1 << 30)
}

/// Runs the sweep, or gathers it (`--collect`).
pub fn sweep(args: SweepArgs) -> Result<()> {
    if let Some(dir) = &args.collect {
        return collect::collect(dir, Some(args.eval_seeds)).map(|_| ());
    }
    if args.seeds == 0 || args.penalty.is_empty() {
        return Err(crate::Usage("--seeds and --penalty need at least one value".into()).into());
    }
    let base = args
        .experiment
        .run
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/sweep"));
    refuse_one_run(&base, "; sweep into another --run")?;
    let first = args.experiment.config(None)?.experiment.seed;
    let mut plan = Plan {
        runs: Vec::new(),
        eval_seeds: args.eval_seeds,
    };
    let mut configs = Vec::new();
    for &p in &args.penalty {
        for seed in first..first + args.seeds {
            let dir = run_name(p, seed);
            let mut cfg = args.experiment.config(Some(p))?;
            cfg.experiment.seed = seed;
            configs.push((base.join(&dir), cfg));
            plan.runs.push(Agent {
                penalty: p,
                seed,
                dir,
            });
        }
    }
    if !args.dry_run {
        for (dir, cfg) in &configs {
            prepare(dir, cfg)?;
        }
        std::fs::create_dir_all(&base)?;
        let text = serde_json::to_string_pretty(&plan).expect("serialisable");
        mdqn_model::checkpoint::write_atomic(&base.join(PLAN_FILE), text.as_bytes())?;
    }
    let agent = agent_bytes(&configs[0].1);
    match args.backend {
        Backend::Local => local::run(&args, &base, &plan, agent),
        Backend::Slurm => slurm::submit(&args, &base, &plan, &configs[0].1, agent),
    }
}

/// Refuses `dir` as a sweep's directory where it is one run's (it holds
/// that run's experiment); `hint` ends the message.
fn refuse_one_run(dir: &Path, hint: &str) -> Result<()> {
    if dir.join(learner::CONFIG_FILE).exists() {
        refuse!(
            "{} is the directory of one run (it has {}), not a sweep's{hint}",
            dir.display(),
            learner::CONFIG_FILE
        );
    }
    Ok(())
}

/// Writes a run's experiment into its directory, where it has none yet; an
/// existing run must have the same (else the sweep would mix experiments).
fn prepare(dir: &Path, cfg: &ExperimentConfig) -> Result<()> {
    let path = dir.join(learner::CONFIG_FILE);
    if path.exists() {
        let stored = ExperimentConfig::from_recorded_file(&path)?;
        let diff: Vec<String> = stored
            .differences(cfg)
            .into_iter()
            .filter(|d| !ExperimentConfig::is_bookkeeping(&d.0))
            .map(|(k, have, asked)| format!("  {k}: {have} in the run, {asked} asked"))
            .collect();
        if !diff.is_empty() {
            return Err(crate::Usage(format!(
                "{} is a run of another experiment than this sweep's:\n{}\nsweep into another --run",
                dir.display(),
                diff.join("\n")
            ))
            .into());
        }
        return Ok(());
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let text = format!(
        "# The experiment of this run (written by mdqn sweep).\n{}",
        cfg.to_toml()
    );
    mdqn_model::checkpoint::write_atomic(&path, text.as_bytes())?;
    Ok(())
}

/// The arguments of `mdqn train` for one agent of a sweep.
fn train_args(run: &Path, scratch: Option<&Path>) -> Vec<String> {
    let mut v = vec![
        "train".to_string(),
        "--run".into(),
        run.display().to_string(),
        "--eval-seeds".into(),
        "0".into(),
    ];
    if let Some(s) = scratch {
        v.push("--scratch".into());
        v.push(s.display().to_string());
    }
    v
}

/// Removes a finished run's dataset (and its WAL), saying how much it freed.
fn drop_dataset(dir: &Path) {
    let mut freed = 0;
    for ext in ["", "-wal", "-shm"] {
        let f = dir.join(format!("{}{ext}", learner::DATASET_FILE));
        freed += std::fs::metadata(&f).map_or(0, |m| m.len());
        let _ = std::fs::remove_file(&f);
    }
    let _ = std::fs::remove_file(dir.join(crate::scratch::COPY_NOTE));
    if freed > 1 << 20 {
        println!(
            "{}: done; its dataset ({:.1} GB) removed (--keep-datasets keeps it)",
            dir.display(),
            freed as f64 / 1e9
        );
    }
}

/// `bytes` in GiB, for people.
fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
}
