//! `mdqn dataset …`: inspect, check, import and export interaction datasets.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use mdqn_data::codec::{self, Codec};
use mdqn_data::{deephri, Dataset, RewardRule};

/// Dataset layouts on disk other than mdqn's own.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Layout {
    /// The authors' published layout: dataset/{RGB,Depth}/ep<N>/… and files/*_history.dat.
    Deephri,
}

/// `mdqn dataset` subcommands.
#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Episodes, steps, actions and rewards per day, and sizes.
    Info {
        /// The dataset.
        dataset: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Check that every frame decodes and every count agrees.
    Verify {
        /// The dataset.
        dataset: PathBuf,
    },
    /// Write a dataset in another layout.
    Export {
        /// The dataset.
        dataset: PathBuf,
        /// Layout to write.
        #[arg(long, value_enum, default_value = "deephri")]
        layout: Layout,
        /// Directory to write into.
        #[arg(long)]
        out: PathBuf,
    },
    /// Import data in another layout into a new dataset (written under a
    /// temporary name and renamed when complete: a failed import leaves
    /// nothing behind).
    Import {
        /// Root of the data (for deephri: the folder holding dataset/ and files/,
        /// or holding the two history files).
        source: PathBuf,
        /// Layout of the source.
        #[arg(long, value_enum, default_value = "deephri")]
        layout: Layout,
        /// Dataset to create.
        #[arg(long)]
        into: PathBuf,
        /// Import the action and reward logs only, not the frames.
        #[arg(long)]
        logs_only: bool,
        /// Learning reward of a failed handshake, under the paper's rule
        /// (no costs, unscaled; the raw rewards are kept beside it). The
        /// default is the authors' own, −0.1, not the −1 that mdqn's
        /// experiments default to.
        #[arg(long, default_value_t = -0.1, allow_negative_numbers = true)]
        penalty: f64,
    },
    /// Store every step's preprocessed state (the replay memory's view) in
    /// the dataset, so that loading it for training skips decoding and
    /// scaling the native frames.
    Prepare {
        /// The dataset.
        dataset: PathBuf,
        /// Depth mapped onto 1…255 from this distance (mm)…
        #[arg(long, default_value_t = 400.0)]
        depth_near_mm: f32,
        /// …to this one (mm); as the experiment's `memory` section.
        #[arg(long, default_value_t = 4500.0)]
        depth_far_mm: f32,
    },
    /// Draw a sample of the dataset's states into a grading sheet for human
    /// judges (pictures, without what the robot did, and a CSV to fill in).
    Sheet {
        /// The dataset.
        dataset: PathBuf,
        /// Folder to write the sheet into.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        draw: crate::judge::Draw,
    },
    /// Store a judge's filled-in grades (`episode,step,actions,note`, the
    /// actions as `wave|look`) as their judgements of those states.
    Judge {
        /// The dataset.
        dataset: PathBuf,
        /// The judge's name.
        #[arg(long)]
        judge: String,
        /// The grades file (`grades.csv` of `mdqn dataset sheet`).
        #[arg(long)]
        grades: PathBuf,
    },
    /// How far the simulator's judge agrees with the people who graded the
    /// same states: the simulator's actions inside the people's majority
    /// set, and the same handshake label.
    Agreement {
        /// The dataset.
        dataset: PathBuf,
    },
    /// Compare the frame codecs (size, speed) on a dataset's frames.
    Codecs {
        /// The dataset whose frames to use.
        dataset: PathBuf,
        /// At most this many steps.
        #[arg(long, default_value_t = 50)]
        steps: usize,
    },
}

fn bar(len: u64, what: &str) -> ProgressBar {
    ProgressBar::new(len).with_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} {{per_sec}} eta {{eta}}"
        ))
        .expect("template"),
    )
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Info { dataset, json } => info(&dataset, json),
        DatasetCommand::Sheet { dataset, out, draw } => crate::judge::sheet(&dataset, &out, &draw),
        DatasetCommand::Judge {
            dataset,
            judge,
            grades,
        } => crate::judge::judge(&dataset, &judge, &grades),
        DatasetCommand::Agreement { dataset } => crate::judge::agreement(&dataset),
        DatasetCommand::Verify { dataset } => {
            let ds = Dataset::open_read_only(&dataset)?;
            let problems = ds.verify()?;
            let (frames, _, refs) = ds.frame_counts()?;
            let steps: i64 = ds.episodes()?.iter().map(|e| e.steps).sum();
            if problems.is_empty() {
                println!("{}: sound ({steps} steps, {frames} distinct frames for {refs} frame slots, every blob decodes)", dataset.display());
                Ok(())
            } else {
                for p in &problems {
                    println!("{}: {p}", dataset.display());
                }
                let n = problems.len();
                let s = if n == 1 { "" } else { "s" };
                refuse!("{}: {n} problem{s}", dataset.display())
            }
        }
        DatasetCommand::Export {
            dataset,
            layout: Layout::Deephri,
            out,
        } => {
            crate::new_or_empty_dir(&out, "mdqn dataset export")?;
            let ds = Dataset::open_read_only(&dataset)?;
            let total: i64 = ds.episodes()?.iter().map(|e| e.steps).sum();
            let pb = bar(total as u64, "export");
            deephri::export(&ds, &out, |d, _| pb.set_position(d as u64))?;
            pb.finish_and_clear();
            println!(
                "wrote {total} steps of {} in the deephri layout under {}",
                dataset.display(),
                out.display()
            );
            Ok(())
        }
        DatasetCommand::Import {
            source,
            layout: Layout::Deephri,
            into,
            logs_only,
            penalty,
        } => {
            if into.exists() {
                return Err(crate::Usage(format!(
                    "{} exists: import into a new file (an import is not added to an existing dataset)",
                    into.display()
                ))
                .into());
            }
            if !(penalty.is_finite() && penalty <= 0.0) {
                return Err(crate::Usage(format!(
                    "--penalty {penalty}: use a finite reward ≤ 0 for a failed handshake"
                ))
                .into());
            }
            let name = into
                .file_name()
                .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
            let partial = into.with_file_name(format!(".{name}.importing"));
            let remove_partial = || {
                for ext in ["", "-wal", "-shm"] {
                    let _ = std::fs::remove_file(format!("{}{ext}", partial.display()));
                }
            };
            remove_partial();
            let pb = bar(0, "import");
            let imported = Dataset::create(&partial).and_then(|mut ds| {
                deephri::import(
                    &source,
                    &mut ds,
                    &RewardRule::with_penalty(penalty),
                    logs_only,
                    |d, t| {
                        pb.set_length(t as u64);
                        pb.set_position(d as u64);
                    },
                )
            });
            pb.finish_and_clear();
            let reports = match imported {
                Ok(r) => r,
                Err(e) => {
                    remove_partial();
                    return Err(e.into());
                }
            };
            // The dataset is closed, so its WAL is checkpointed into the file
            // (what a WAL left behind holds moves with it).
            for ext in ["-wal", "-shm", ""] {
                let from = PathBuf::from(format!("{}{ext}", partial.display()));
                if ext.is_empty() || from.exists() {
                    let to = PathBuf::from(format!("{}{ext}", into.display()));
                    std::fs::rename(&from, &to).with_context(|| {
                        format!("renaming {} to {}", from.display(), to.display())
                    })?;
                }
            }
            println!(
                "{:>4} {:>8} {:>8} {:>9} {:>11} {:>10}",
                "day", "actions", "rewards", "imported", "with depth", "with grey"
            );
            for r in &reports {
                println!(
                    "{:>4} {:>8} {:>8} {:>9} {:>11} {:>10}",
                    r.day, r.actions, r.rewards, r.imported, r.with_depth, r.with_gray
                );
            }
            for r in &reports {
                for p in &r.problems {
                    println!("note: {p}");
                }
            }
            println!("imported into {}", into.display());
            Ok(())
        }
        DatasetCommand::Codecs { dataset, steps } => codecs(&dataset, steps),
        DatasetCommand::Prepare {
            dataset,
            depth_near_mm,
            depth_far_mm,
        } => {
            let depth_range = mdqn_frames::DepthRange {
                near_mm: depth_near_mm,
                far_mm: depth_far_mm,
            };
            depth_range
                .check()
                .map_err(|e| crate::Usage(format!("--depth-near-mm/--depth-far-mm: {e}")))?;
            let mut ds = Dataset::open(&dataset)?;
            let cfg = mdqn_data::replay::ReplayConfig {
                depth_range,
                ..Default::default()
            };
            let pb = bar(0, "preparing");
            let t = std::time::Instant::now();
            let n = mdqn_data::replay::prepare_states(&mut ds, &cfg, |done, all| {
                pb.set_length(all as u64);
                pb.set_position(done as u64);
            })?;
            pb.finish_and_clear();
            let (steps, bytes) = ds.state_counts()?;
            println!(
                "{}: {n} steps prepared in {:.1} s ({}); {steps} steps have a prepared state, {:.1} MiB",
                dataset.display(),
                t.elapsed().as_secs_f64(),
                cfg.preprocessing(),
                bytes as f64 / 1048576.0
            );
            Ok(())
        }
    }
}

fn info(path: &std::path::Path, json: bool) -> Result<()> {
    let ds = Dataset::open_read_only(path)?;
    let eps = ds.episodes()?;
    let (frames, frame_bytes, refs) = ds.frame_counts()?;
    let (state_steps, state_bytes) = ds.state_counts()?;
    let mut judged: std::collections::BTreeMap<String, usize> = Default::default();
    for (_, _, j) in ds.judgements()? {
        *judged.entry(j.judge).or_default() += 1;
    }
    if json {
        let days: Vec<_> = eps
            .iter()
            .map(|e| {
                serde_json::json!({
                    "episode": e.id, "steps": e.steps,
                    "actions": {"wait": e.actions[0], "look": e.actions[1], "wave": e.actions[2], "handshake": e.actions[3]},
                    "successes": e.successes, "failures": e.failures, "suspect_rewards": e.suspect, "reward_sum": e.reward_sum,
                    "environment": e.meta.environment, "place": e.meta.place, "scenario": e.meta.scenario, "seed": e.meta.seed,
                    "reward_rule": e.meta.reward_rule,
                })
            })
            .collect();
        let out = serde_json::json!({"dataset": path, "file_bytes": ds.file_bytes(), "frames": frames, "frame_bytes": frame_bytes, "frame_slots": refs, "prepared_steps": state_steps, "prepared_bytes": state_bytes, "judged_steps": judged, "episodes": days});
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{}: {} episodes, {} steps, {:.1} MiB on disk ({} distinct frames, {:.1} MiB compressed, {} frame slots)",
        path.display(),
        eps.len(),
        eps.iter().map(|e| e.steps).sum::<i64>(),
        ds.file_bytes() as f64 / 1048576.0,
        frames,
        frame_bytes as f64 / 1048576.0,
        refs
    );
    if state_steps > 0 {
        println!(
            "prepared states (the replay memory's view) of {state_steps} steps, {:.1} MiB",
            state_bytes as f64 / 1048576.0
        );
    }
    for (judge, n) in &judged {
        println!("{n} steps judged by {judge}");
    }
    println!(
        "{:>4} {:>6} {:>6} {:>6} {:>6} {:>9} {:>8} {:>8} {:>9}  environment",
        "day", "steps", "wait", "look", "wave", "handshake", "success", "failure", "reward"
    );
    for e in &eps {
        println!(
            "{:>4} {:>6} {:>6} {:>6} {:>6} {:>9} {:>8} {:>8} {:>9.2}  {}{}",
            e.id,
            e.steps,
            e.actions[0],
            e.actions[1],
            e.actions[2],
            e.actions[3],
            e.successes,
            e.failures,
            e.reward_sum,
            e.meta.environment,
            e.meta
                .place
                .as_ref()
                .map(|p| format!(" ({p})"))
                .unwrap_or_default()
        );
    }
    let t = |f: fn(&mdqn_data::EpisodeSummary) -> i64| eps.iter().map(f).sum::<i64>();
    println!(
        " all {:>6} {:>6} {:>6} {:>6} {:>9} {:>8} {:>8} {:>9.2}",
        t(|e| e.steps),
        t(|e| e.actions[0]),
        t(|e| e.actions[1]),
        t(|e| e.actions[2]),
        t(|e| e.actions[3]),
        t(|e| e.successes),
        t(|e| e.failures),
        eps.iter().map(|e| e.reward_sum).sum::<f64>()
    );
    let suspect: Vec<String> = eps
        .iter()
        .filter(|e| e.suspect > 0)
        .map(|e| format!("day {}: {}", e.id, e.suspect))
        .collect();
    if !suspect.is_empty() {
        println!(
            "suspect alignment: {} steps of actions other than a handshake carry a reward \
             (only a handshake has one; the rewards may be out of step with the actions): {}",
            t(|e| e.suspect),
            suspect.join(", ")
        );
    }
    Ok(())
}

fn codecs(path: &std::path::Path, max_steps: usize) -> Result<()> {
    let ds = Dataset::open_read_only(path)?;
    let mut frames = Vec::new();
    'outer: for e in ds.episodes()? {
        for s in ds.steps_of(e.id)? {
            let r = ds.load_step(e.id, s)?;
            frames.extend(r.gray.into_iter().map(|f| ("gray", f)));
            frames.extend(r.depth.into_iter().map(|f| ("depth", f)));
            if frames.len() >= max_steps * 16 {
                break 'outer;
            }
        }
    }
    if frames.is_empty() {
        refuse!("{} holds no frames", path.display());
    }
    println!(
        "{:<6} {:<11} {:>7} {:>12} {:>13} {:>13}",
        "camera", "codec", "frames", "bytes/frame", "encode MB/s", "decode MB/s"
    );
    for cam in ["gray", "depth"] {
        let fs: Vec<_> = frames
            .iter()
            .filter(|(c, _)| *c == cam)
            .map(|(_, f)| f)
            .collect();
        if fs.is_empty() {
            continue;
        }
        let raw: usize = fs
            .iter()
            .map(|f| f.pixels.len() * if f.bits == 16 { 2 } else { 1 })
            .sum();
        for c in Codec::ALL {
            let t = Instant::now();
            let enc: Vec<Vec<u8>> = fs.iter().map(|f| codec::encode(f, c)).collect();
            let te = t.elapsed().as_secs_f64();
            let t = Instant::now();
            for (b, f) in enc.iter().zip(&fs) {
                let d = codec::decode(b, c, f.width, f.height, f.bits)?;
                assert_eq!(&d, *f, "lossless");
            }
            let td = t.elapsed().as_secs_f64();
            let bytes: usize = enc.iter().map(Vec::len).sum();
            println!(
                "{cam:<6} {:<11} {:>7} {:>12.0} {:>13.0} {:>13.0}   ({:.1}% of raw)",
                c.name(),
                fs.len(),
                bytes as f64 / fs.len() as f64,
                raw as f64 / te / 1e6,
                raw as f64 / td / 1e6,
                100.0 * bytes as f64 / raw as f64
            );
        }
    }
    Ok(())
}
