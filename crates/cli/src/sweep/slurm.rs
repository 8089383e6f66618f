//! The Slurm backend: one sbatch job array, one task per agent. Each task
//! runs `mdqn train --run` on its run directory as a job step (`srun`, so
//! that `scancel --signal=TERM`, which spares the batch shell, reaches it).
//! Slurm sends SIGTERM before it preempts a task or ends it at its time
//! limit (`--signal=TERM@120` asks for it two minutes ahead); mdqn then
//! saves at once and exits 143, and the task requeues itself with
//! `scontrol requeue` (possible because the array is submitted with
//! `--requeue`): the requeued task starts the script again, and `mdqn
//! train` resumes where it stopped. (Slurm's own `RequeueExit` would do the
//! same, but only where the cluster's slurm.conf sets it.)

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

use anyhow::{bail, Context, Result};
use mdqn_learn::{learner, ExperimentConfig};

use super::{Agent, Plan, SweepArgs, ATTEMPTS_FILE};
use crate::train::EXIT_TERMINATED;

/// The default time limit of a task.
const DEFAULT_TIME: &str = "23:59:00";

/// A word for bash, single-quoted.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The job script of the sweep in `base` (absolute): one task for each of
/// `todo`, the agents of `plan` not finished.
pub fn script(
    args: &SweepArgs,
    base: &Path,
    (plan, todo): (&Plan, &[&Agent]),
    cfg: &ExperimentConfig,
    agent: u64,
    exe: &Path,
) -> String {
    let pick = |flag: &Option<String>, file: &str| {
        flag.clone()
            .or_else(|| (!file.is_empty()).then(|| file.to_string()))
    };
    let partition = pick(&args.partition, &cfg.slurm.partition);
    let account = pick(&args.account, &cfg.slurm.account);
    let time = pick(&args.time, &cfg.slurm.time).unwrap_or_else(|| DEFAULT_TIME.into());
    let cpus = args.cpus_per_task;
    let mem_mib = agent.div_ceil(1 << 20);
    let logs = base.join("slurm");
    let mut s = String::new();
    let _ = writeln!(s, "#!/bin/bash");
    let _ = writeln!(
        s,
        "# mdqn sweep: {} of its {} agents (penalty x seed) not finished, one array task each.",
        todo.len(),
        plan.runs.len()
    );
    let _ = writeln!(s, "#SBATCH --job-name=mdqn-sweep");
    let _ = writeln!(s, "#SBATCH --array=0-{}", todo.len() - 1);
    let _ = writeln!(s, "#SBATCH --ntasks=1");
    let _ = writeln!(s, "#SBATCH --cpus-per-task={cpus}");
    let _ = writeln!(
        s,
        "# An agent's replay memory and the networks: about {}.",
        super::gib(agent)
    );
    let _ = writeln!(s, "#SBATCH --mem={mem_mib}M");
    let _ = writeln!(s, "#SBATCH --time={time}");
    let _ = writeln!(s, "#SBATCH --requeue");
    let _ = writeln!(s, "#SBATCH --signal=TERM@120");
    let _ = writeln!(s, "#SBATCH --open-mode=append");
    let _ = writeln!(s, "#SBATCH --output={}/%A_%a.out", logs.display());
    if let Some(p) = partition {
        let _ = writeln!(s, "#SBATCH --partition={p}");
    }
    if let Some(a) = account {
        let _ = writeln!(s, "#SBATCH --account={a}");
    }
    let _ = writeln!(s, "set -u");
    let _ = writeln!(s, "runs=(");
    for a in todo {
        let _ = writeln!(s, "  {}", quote(&base.join(&a.dir).display().to_string()));
    }
    let _ = writeln!(s, ")");
    let _ = writeln!(s, "run=${{runs[$SLURM_ARRAY_TASK_ID]}}");
    let _ = writeln!(
        s,
        "task=\"${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}\""
    );
    let _ = writeln!(
        s,
        "echo \"task $task (restart ${{SLURM_RESTART_COUNT:-0}}) on $(hostname): $run\""
    );
    let mut cmd = vec![
        "srun".to_string(),
        "--ntasks=1".into(),
        format!("--cpus-per-task={cpus}"),
        quote(&exe.display().to_string()),
        "--threads".into(),
        cpus.to_string(),
    ];
    cmd.extend(
        super::train_args(Path::new("RUN"), args.scratch.as_deref())
            .into_iter()
            .map(|a| {
                if a == "RUN" {
                    "\"$run\"".to_string()
                } else {
                    quote(&a)
                }
            }),
    );
    let _ = writeln!(s, "{}", cmd.join(" "));
    let _ = writeln!(s, "rc=$?");
    let _ = writeln!(
        s,
        "printf '{{\"backend\":\"slurm\",\"job\":\"%s\",\"restart\":%s,\"host\":\"%s\",\"exit\":%d,\"ended\":%s}}\\n' \
         \"$task\" \"${{SLURM_RESTART_COUNT:-0}}\" \"$(hostname)\" \"$rc\" \"$(date +%s)\" >> \"$run/{ATTEMPTS_FILE}\""
    );
    let _ = writeln!(
        s,
        "# {EXIT_TERMINATED}: mdqn saved on SIGTERM (preemption, time limit, scancel --signal=TERM)."
    );
    let _ = writeln!(s, "if [ \"$rc\" -eq {EXIT_TERMINATED} ]; then");
    let _ = writeln!(s, "  scontrol requeue \"$task\"");
    let _ = writeln!(s, "  exit 0");
    let _ = writeln!(s, "fi");
    if !args.keep_datasets {
        let ds = learner::DATASET_FILE;
        let _ = writeln!(
            s,
            "# A finished agent keeps its checkpoints and log, not its dataset."
        );
        let _ = writeln!(
            s,
            "[ \"$rc\" -eq 0 ] && rm -f \"$run/{ds}\" \"$run/{ds}-wal\" \"$run/{ds}-shm\" \"$run/{}\"",
            crate::scratch::COPY_NOTE
        );
    }
    let _ = writeln!(s, "exit $rc");
    s
}

/// Writes the job script and submits it (or prints it, with --dry-run).
pub fn submit(
    args: &SweepArgs,
    base: &Path,
    plan: &Plan,
    cfg: &ExperimentConfig,
    agent: u64,
) -> Result<()> {
    let base = std::path::absolute(base).context("the sweep's directory")?;
    let todo = plan.unfinished(&base);
    if todo.is_empty() {
        println!(
            "every agent of the sweep in {} is finished: nothing to submit; gather it with \
             `mdqn sweep --collect {}`",
            base.display(),
            base.display()
        );
        return Ok(());
    }
    let exe = std::env::current_exe().context("finding the mdqn binary")?;
    let text = script(args, &base, (plan, &todo), cfg, agent, &exe);
    if args.dry_run {
        print!("{text}");
        return Ok(());
    }
    let dir = base.join("slurm");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("sweep.sbatch");
    std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
    let out = Command::new("sbatch")
        .arg("--parsable")
        .arg(&path)
        .output()
        .context("running sbatch (is Slurm installed here?)")?;
    if !out.status.success() {
        bail!(
            "sbatch {} failed: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let job = String::from_utf8_lossy(&out.stdout)
        .trim()
        .split(';')
        .next()
        .unwrap_or_default()
        .to_string();
    use std::io::Write;
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("jobs"))
        .and_then(|mut f| writeln!(f, "{job}"))?;
    println!(
        "submitted job array {job}: {} tasks ({}){}, script {}; watch it with `squeue -j {job}`, \
         gather it with `mdqn sweep --collect {}`",
        todo.len(),
        super::gib(agent) + " each",
        match plan.runs.len() - todo.len() {
            0 => String::new(),
            done => format!(", the other {done} agents being finished"),
        },
        path.display(),
        base.display()
    );
    Ok(())
}
