//! `mdqn`: the command line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use mdqn_engine::Tensor;
use mdqn_frames::Camera;
use mdqn_frames::Preprocessor;
use mdqn_learn::checkpointed::PREPROCESSING_KEY;
use mdqn_learn::CheckpointSettings;
use mdqn_model::checkpoint;
use mdqn_model::provenance::STREAMS_KEY;
use mdqn_model::{Action, Mdqn, Normalisation, Origin, Provenance, RmsPropConfig};

/// Returns from the function with a [`Usage`] error (exit code 2), its text
/// made as by `format!`: for a command line, setting or input file that
/// cannot be used.
macro_rules! refuse {
    ($($text:tt)*) => {
        return Err($crate::Usage(format!($($text)*)).into())
    };
}

mod bench;
mod dataset;
mod environment;
mod eval;
mod judge;
mod report;
mod robot;
mod scratch;
mod serve;
mod sim;
mod sweep;
mod train;

// Large activation buffers are allocated and freed at every minibatch;
// mimalloc keeps them mapped instead of returning them to the kernel each time.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mdqn: a social robot learns, by trial and error, how to greet people
/// (Qureshi et al., Humanoids 2016).
#[derive(Parser)]
#[command(name = "mdqn", version, about, long_about = None)]
struct Cli {
    /// Worker threads (default: one per core).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a freshly initialised two-stream checkpoint (Torch7's default
    /// initialisation from a seed).
    Init {
        /// Seed of the grey stream (the depth stream uses seed + 1).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Checkpoint to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Q-values and the decision for one recorded step.
    Infer {
        /// Checkpoint to use.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Directory holding one step's frames in the authors' naming
        /// (`image_<step>_<i>.png`, `depth_<step>_<i>.png`, i = 1…8).
        #[arg(long)]
        state: PathBuf,
        /// Which step, when the directory holds several.
        #[arg(long)]
        step: Option<u64>,
        /// Fusion normalisation: mean, softmax or sum-ratio (the
        /// original's); default: the one the checkpoint's run acted with
        /// (softmax where it records none).
        #[arg(long)]
        fusion: Option<Normalisation>,
        /// Also use a stream the checkpoint records as never trained (a
        /// random initialisation), which is otherwise left out or refused.
        #[arg(long)]
        untrained: bool,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Import a model from another system.
    Import {
        #[command(subcommand)]
        what: ImportCommand,
    },
    /// Measure training throughput, decision latency and memory.
    Bench(bench::BenchArgs),
    /// Run (or resume) an experiment: Algorithm 1 in the simulator (the default).
    Train(train::TrainArgs),
    /// Table I of a checkpoint on a held-out test set, the reward-optimal
    /// ceiling (--oracle), or a run's curve (Fig. 4).
    Eval(eval::EvalArgs),
    /// One agent per failure penalty and seed, here or as a Slurm job array,
    /// and the rates against the penalty with confidence intervals (Fig. 8).
    Sweep(sweep::SweepArgs),
    /// One Markdown page of a run: Table I, the curve, the episodes, example
    /// decisions (Fig. 5).
    Report(report::ReportArgs),
    /// A real robot: check that mdqn can drive it.
    Robot {
        #[command(subcommand)]
        what: robot::RobotCommand,
    },
    /// The social simulator: list and render scenarios, time a step.
    Sim {
        #[command(subcommand)]
        what: sim::SimCommand,
    },
    /// Interaction datasets: info, verify, import, export, codecs.
    Dataset {
        #[command(subcommand)]
        what: dataset::DatasetCommand,
    },
    /// People grading a dataset's states in their browser.
    Judge {
        #[command(subcommand)]
        what: serve::JudgeCommand,
    },
}

#[derive(Subcommand)]
enum ImportCommand {
    /// One stream from the authors' Torch7 `nn.Sequential` (e.g. model_cpu.net).
    Torch7 {
        /// The Torch7 file.
        file: PathBuf,
        /// Which stream it is.
        #[arg(long)]
        stream: Camera,
        /// Checkpoint to update (created, with the other stream initialised
        /// from --seed, if absent).
        #[arg(long)]
        into: PathBuf,
        /// Seed for the other stream when the checkpoint is created.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

/// Most worker threads: more than this only costs memory and start-up time.
const MAX_THREADS: usize = 1024;

fn main() -> std::process::ExitCode {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            std::process::ExitCode::from(if e.chain().any(is_bad_input) { 2 } else { 1 })
        }
    }
}

/// Exit code 2 (as clap's own) for bad input: a command line or setting
/// that cannot be used, or a file whose content is wrong (corrupt, of
/// another kind, of another run). 1 is left for failures of the system or
/// of a peer (a file that cannot be read, a full disk, a robot that stops
/// answering), after which the same command may succeed.
pub fn is_bad_input(c: &(dyn std::error::Error + 'static)) -> bool {
    c.is::<Usage>()
        || c.downcast_ref::<mdqn_learn::config::ConfigError>()
            .is_some_and(mdqn_learn::config::ConfigError::is_bad_input)
        || c.is::<mdqn_torch7::Torch7Error>()
        || c.downcast_ref::<mdqn_sim::config::BehaviourError>()
            .is_some_and(mdqn_sim::config::BehaviourError::is_bad_input)
        || c.downcast_ref::<mdqn_data::DataError>()
            .is_some_and(mdqn_data::DataError::is_bad_input)
        || c.downcast_ref::<checkpoint::CheckpointError>()
            .is_some_and(checkpoint::CheckpointError::is_bad_input)
        || c.downcast_ref::<mdqn_learn::LearnError>()
            .is_some_and(mdqn_learn::LearnError::is_bad_input)
        || c.downcast_ref::<mdqn_frames::FrameError>()
            .is_some_and(mdqn_frames::FrameError::is_bad_input)
}

/// Lets a write to a closed pipe end the process (SIGPIPE's default), where
/// Rust's runtime ignores the signal and `println!` then panics. Only for
/// processes whose sockets and pipes to peers are none of its own: a
/// vectored write to a closed socket (tokio, rustls) would end them too.
pub fn end_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: sets the signal's disposition back to the default; no
    // handler is installed.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Refuses an output directory that holds anything: `what` writes files
/// whose names may be those of files there (a judge's grades, the
/// authors' logs), and replaces nothing.
pub fn new_or_empty_dir(out: &Path, what: &str) -> Result<()> {
    let used = match std::fs::read_dir(out) {
        Ok(mut entries) => entries.next().is_some(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
        Err(_) => true,
    };
    if used {
        return Err(Usage(format!(
            "{} exists and is not an empty directory; {what} writes into a new or empty one, \
             so that nothing there is replaced",
            out.display()
        ))
        .into());
    }
    Ok(())
}

/// A command line, setting or input file that cannot be used (exit code 2).
#[derive(Debug)]
pub struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// An error and its causes on one line, each said once: many of mdqn's
/// errors already include their cause's text, which anyhow's chain would
/// repeat.
fn error_text(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

fn run(cli: Cli) -> Result<()> {
    if let Some(t) = cli.threads {
        if t == 0 || t > MAX_THREADS {
            return Err(Usage(format!(
                "--threads {t}: use 1 to {MAX_THREADS} (default: one per core)"
            ))
            .into());
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("setting up worker threads")?;
    }
    // Commands that talk to no network peer end quietly when what reads
    // their output stops (`mdqn dataset info D | head`), as Unix tools do;
    // `train` does so once it knows its world is the simulator.
    let peers = matches!(
        cli.command,
        Command::Judge { .. }
            | Command::Robot { .. }
            | Command::Train(_)
            | Command::Sim {
                what: sim::SimCommand::Serve { .. }
            }
    );
    if !peers {
        end_quietly_on_closed_stdout();
    }
    match cli.command {
        Command::Init { seed, out } => {
            if out.exists() {
                return Err(Usage(format!(
                    "{} exists; mdqn init writes a new checkpoint only where there is none \
                     (remove it first if it is to be replaced)",
                    out.display()
                ))
                .into());
            }
            let model = Mdqn::new(seed, RmsPropConfig::default());
            checkpoint::save(&model, &out, &init_notes(seed))?;
            println!("wrote {} (seed {seed})", out.display());
        }
        Command::Infer {
            checkpoint: ckpt,
            state,
            step,
            fusion,
            untrained,
            json,
        } => infer(&ckpt, &state, step, fusion, untrained, json)?,
        Command::Import {
            what:
                ImportCommand::Torch7 {
                    file,
                    stream,
                    into,
                    seed,
                },
        } => import_torch7(&file, stream, &into, seed)?,
        Command::Bench(args) => bench::run(args)?,
        Command::Dataset { what } => dataset::run(what)?,
        Command::Judge { what } => serve::run(what)?,
        Command::Sim { what } => sim::run(what)?,
        Command::Robot { what } => robot::run(what)?,
        Command::Report(args) => report::report(args)?,
        Command::Train(args) => train::train(args)?,
        Command::Eval(args) => eval::eval(args)?,
        Command::Sweep(args) => sweep::sweep(args)?,
    }
    Ok(())
}

fn import_torch7(file: &Path, stream: Camera, into: &Path, seed: u64) -> Result<()> {
    let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let doc = mdqn_torch7::Document::from_bytes(&bytes)
        .with_context(|| format!("{} is not a readable Torch7 file", file.display()))?;
    let (mut model, mut notes) = if into.exists() {
        let l = checkpoint::load(into)?;
        (l.model, l.metadata)
    } else {
        (Mdqn::new(seed, RmsPropConfig::default()), init_notes(seed))
    };
    let mut provenance =
        Provenance::from_metadata(&notes).map_err(|e| Usage(format!("{}: {e}", into.display())))?;
    let report = mdqn_model::import::import_stream(&doc, model.stream_mut(stream))
        .with_context(|| format!("{} does not hold an MDQN stream", file.display()))?;
    notes.insert(
        format!("imported.{}", stream.name()),
        file.display().to_string(),
    );
    provenance.set(
        stream,
        Origin::Imported {
            from: file.display().to_string(),
        },
    );
    notes.insert(STREAMS_KEY.into(), provenance.to_note());
    notes
        .entry(PREPROCESSING_KEY.into())
        .or_insert_with(|| Preprocessor::default().to_note());
    for k in [
        "format",
        "format_version",
        "architecture",
        "optimizer",
        "counters",
    ] {
        notes.remove(k);
    }
    checkpoint::save(&model, into, &notes)?;
    println!(
        "imported the {} stream from {} ({} modules: {}) into {}",
        stream.name(),
        file.display(),
        report.modules.len(),
        report.modules.join(", "),
        into.display()
    );
    Ok(())
}

/// The metadata of a fresh initialisation: both streams untrained, the
/// paper's preprocessing.
fn init_notes(seed: u64) -> BTreeMap<String, String> {
    let how = format!("torch7-default seed={seed} (depth: seed+1)");
    let mut notes = BTreeMap::new();
    notes.insert(
        STREAMS_KEY.into(),
        Provenance::initialised(&format!("mdqn init, {how}")).to_note(),
    );
    notes.insert(PREPROCESSING_KEY.into(), Preprocessor::default().to_note());
    notes.insert("init".into(), how);
    notes
}

fn infer(
    ckpt: &Path,
    dir: &Path,
    step: Option<u64>,
    fusion: Option<Normalisation>,
    untrained: bool,
    json: bool,
) -> Result<()> {
    let loaded = checkpoint::load(ckpt)?;
    let settings = CheckpointSettings::of(&loaded.metadata)
        .map_err(|e| Usage(format!("{}: {e}", ckpt.display())))?;
    let mut model = loaded.model;
    // The arithmetic the run acted with, so that infer gives its Q-values.
    model.set_precision(settings.precision);
    let fusion = fusion.unwrap_or(settings.fusion);
    let pre = settings.preprocessor;
    let gray_steps = mdqn_frames::steps_in(dir, Camera::Gray)?;
    let depth_steps = mdqn_frames::steps_in(dir, Camera::Depth)?;
    let step = match step {
        Some(s) => s,
        None => {
            let mut all: Vec<u64> = gray_steps.iter().chain(&depth_steps).copied().collect();
            all.sort_unstable();
            all.dedup();
            match all.as_slice() {
                [] => refuse!(
                    "{} holds no frames named image_<step>_<i>.png or depth_<step>_<i>.png",
                    dir.display()
                ),
                [s] => *s,
                many => refuse!(
                    "{} holds steps {many:?}; choose one with --step",
                    dir.display()
                ),
            }
        }
    };
    let have = [gray_steps.contains(&step), depth_steps.contains(&step)];
    if have == [false, false] {
        refuse!("{} has no frames of step {step}", dir.display());
    }
    let choice = settings
        .provenance
        .select(have, untrained)
        .map_err(|e| Usage(format!("{}: {e}", ckpt.display())))?;
    let load = |cam: Camera, used: bool| -> Result<Option<Tensor>> {
        if !used {
            return Ok(None);
        }
        let v = mdqn_frames::load_state(dir, cam, step, &pre)?;
        Ok(Some(Tensor::from_vec(
            &[1, pre.frames, pre.side, pre.side],
            v,
        )?))
    };
    let gray = load(Camera::Gray, choice.gray)?;
    let depth = load(Camera::Depth, choice.depth)?;
    let notes: Vec<String> = settings
        .assumed
        .iter()
        .chain(&choice.notes)
        .cloned()
        .collect();
    let d = model.decide(gray, depth, fusion)?;
    let action = Action::from_index(d.action()).expect("four actions");
    if json {
        let out = serde_json::json!({
            "step": step,
            "gray": d.gray,
            "depth": d.depth,
            "fused": d.fused.values,
            "fusion": format!("{fusion:?}").to_lowercase(),
            "fusion_fell_back": d.fused.fell_back,
            "streams": {
                "gray": settings.provenance.gray.describe(),
                "depth": settings.provenance.depth.describe(),
            },
            "notes": notes,
            "preprocessing": pre.to_note(),
            "action": action.name(),
            "action_index": d.action(),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let fmt = |q: &[f32]| {
            Action::ALL
                .iter()
                .zip(q)
                .map(|(a, v)| format!("{}={v:.6}", a.name()))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!("step {step}");
        for n in &notes {
            println!("note: {n}");
        }
        if let Some(q) = &d.gray {
            println!("gray   Q: {}", fmt(q));
        }
        if let Some(q) = &d.depth {
            println!("depth  Q: {}", fmt(q));
        }
        println!("fused ({fusion:?}): {}", fmt(&d.fused.values));
        if d.fused.fell_back {
            println!(
                "note: a stream's Q-values were not all positive, so it was normalised by softmax"
            );
        }
        println!("decision: {}", action.name());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    /// clap's own consistency checks of every subcommand (a clash of two
    /// options' names, say), which otherwise show only when that
    /// subcommand is run from a debug build.
    #[test]
    fn the_command_line_is_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }

    /// Each subcommand's help is its own (`report` once had `sim`'s).
    #[test]
    fn each_subcommand_has_its_own_help() {
        use clap::CommandFactory;
        let cli = super::Cli::command();
        let about = |name: &str| {
            cli.find_subcommand(name)
                .and_then(|c| c.get_about())
                .map(|a| a.to_string())
                .unwrap_or_default()
        };
        assert!(
            about("report").starts_with("One Markdown page"),
            "{}",
            about("report")
        );
        assert!(
            about("sim").starts_with("The social simulator"),
            "{}",
            about("sim")
        );
    }
}
