//! The local backend: `mdqn train` on each agent's run directory, as many
//! at once as this machine's memory and cores allow, each with its share of
//! the cores; what each prints goes to its run's `train.log`.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use super::{Plan, SweepArgs, ATTEMPTS_FILE, LOG_FILE};

/// Memory the kernel says is available (`MemAvailable`), in bytes.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// How many agents run at once, and the threads of each.
fn side_by_side(args: &SweepArgs, agents: usize, agent: u64) -> (usize, usize) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let memory = available_memory();
    // A tenth of the memory is left to everything else.
    let by_memory = memory.map_or(1, |m| ((m as f64 * 0.9) as u64 / agent).max(1) as usize);
    let at_once = args
        .jobs
        .unwrap_or(by_memory.min(cores))
        .clamp(1, agents.max(1));
    let threads = (cores / at_once).max(1);
    println!(
        "local backend: {agents} agents, {at_once} at a time with {threads} thread{} each \
         (an agent needs about {} of memory, from its replay memory; {} available, {cores} cores)",
        if threads == 1 { "" } else { "s" },
        super::gib(agent),
        memory.map_or("an unknown amount".into(), super::gib),
    );
    if let (Some(m), Some(_)) = (memory, args.jobs) {
        if at_once as u64 * agent > m {
            tracing::warn!(
                "--jobs {at_once} needs about {} of memory, more than the {} available",
                super::gib(at_once as u64 * agent),
                super::gib(m)
            );
        }
    }
    (at_once, threads)
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Runs every agent of the plan that is not done; then gathers the sweep.
pub fn run(args: &SweepArgs, base: &Path, plan: &Plan, agent: u64) -> Result<()> {
    let clock = Instant::now();
    let todo = plan.unfinished(base);
    let (at_once, threads) = side_by_side(args, todo.len(), agent);
    let exe = std::env::current_exe().context("finding the mdqn binary")?;
    let bar = ProgressBar::new(todo.len() as u64).with_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} agents {msg} ({elapsed})")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix("sweep");
    let mut queue = todo.into_iter();
    let mut running: Vec<(Child, &super::Agent, f64)> = Vec::new();
    let mut failed = Vec::new();
    let mut interrupted = false;
    // Ctrl-C reaches the agents too (one process group): each stops and
    // saves; the sweep waits for them and records it.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    loop {
        interrupted |= stop.load(std::sync::atomic::Ordering::SeqCst);
        while running.len() < at_once && !interrupted {
            let Some(a) = queue.next() else { break };
            let dir = base.join(&a.dir);
            let log = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join(LOG_FILE))
                .with_context(|| format!("opening {}", dir.join(LOG_FILE).display()))?;
            let child = Command::new(&exe)
                .arg("--threads")
                .arg(threads.to_string())
                .args(super::train_args(&dir, args.scratch.as_deref()))
                .env("NO_COLOR", "1")
                .stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log)
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?;
            running.push((child, a, unix_now()));
        }
        if running.is_empty() {
            break;
        }
        bar.set_message(format!("({} running)", running.len()));
        std::thread::sleep(Duration::from_millis(200));
        let mut k = 0;
        while k < running.len() {
            let Some(status) = running[k].0.try_wait()? else {
                k += 1;
                continue;
            };
            let (_, a, started) = running.swap_remove(k);
            let dir = base.join(&a.dir);
            let code = status.code().unwrap_or(-1);
            let line = serde_json::json!({
                "backend": "local",
                "exit": code,
                "started": started,
                "ended": unix_now(),
            });
            use std::io::Write;
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join(ATTEMPTS_FILE))
                .and_then(|mut f| writeln!(f, "{line}"))
                .with_context(|| format!("writing {}", dir.join(ATTEMPTS_FILE).display()))?;
            bar.inc(1);
            match code {
                0 => {
                    if !args.keep_datasets {
                        bar.suspend(|| super::drop_dataset(&dir));
                    }
                }
                130 | 143 => interrupted = true,
                _ => {
                    bar.suspend(|| {
                        eprintln!(
                            "{}: mdqn train failed (exit {code}); see {}",
                            dir.display(),
                            dir.join(LOG_FILE).display()
                        )
                    });
                    failed.push(dir);
                }
            }
        }
    }
    bar.finish_and_clear();
    let wall = clock.elapsed().as_secs_f64();
    if interrupted {
        println!(
            "stopped after {:.1} min; run the same command again to continue",
            wall / 60.0
        );
        std::process::exit(130);
    }
    println!(
        "local backend: {} agents in {:.1} min wall clock{}",
        plan.runs.len(),
        wall / 60.0,
        if failed.is_empty() {
            String::new()
        } else {
            format!(", {} failed", failed.len())
        }
    );
    super::collect::collect(base, None)?;
    if !failed.is_empty() {
        anyhow::bail!(
            "{} of the sweep's runs failed: {}",
            failed.len(),
            failed
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}
