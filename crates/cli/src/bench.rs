//! `mdqn bench`: training throughput, decision latency and memory, and the
//! same figures from the PyTorch reference in the same run.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mdqn_engine::Tensor;
use mdqn_model::{
    DqnConfig, Mdqn, Minibatch, NextValues, Normalisation, Precision, Precisions, RmsPropConfig,
    FRAMES, SIDE, STATE_LEN,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Options of `mdqn bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Minibatch sizes for the training figure.
    #[arg(long, value_delimiter = ',', default_value = "25,32,128", value_parser = positive)]
    batches: Vec<usize>,
    /// Timed training iterations per batch size (after one warm-up).
    #[arg(long, default_value_t = 7, value_parser = positive)]
    iters: usize,
    /// Timed decisions.
    #[arg(long, default_value_t = 50, value_parser = positive)]
    decisions: usize,
    /// Also run bench/pytorch_reference.py (where torch is importable) and
    /// print both side by side.
    #[arg(long)]
    compare_pytorch: bool,
    /// Python interpreter for the reference.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Precisions to measure mdqn (and, with --compare-pytorch, PyTorch:
    /// bf16 there is torch.autocast) in.
    #[arg(long, value_delimiter = ',', default_value = "fp32,bf16")]
    precisions: Vec<Precision>,
    /// Rounds of every measurement, interleaved (mdqn in each precision,
    /// then PyTorch); each figure is the median over rounds.
    #[arg(long, default_value_t = 1, value_parser = positive)]
    rounds: usize,
    /// Print time per layer (forward and backward) of the training runs
    /// and of the decisions (their figures then include the timing's own
    /// cost).
    #[arg(long)]
    layers: bool,
    /// Also measure the replay memory: write this many synthetic 320×240
    /// steps to a temporary dataset, load them, fill a minibuffer (0: skip).
    #[arg(long, default_value_t = 0)]
    replay: usize,
    /// Skip the network figures (with --replay, to measure the memory alone).
    #[arg(long)]
    no_network: bool,
    /// Path of the reference script.
    #[arg(long, default_value = "bench/pytorch_reference.py")]
    reference: PathBuf,
}

/// A count of at least one: every figure is a median of timings.
fn positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n > 0 => Ok(n),
        _ => Err(format!("{s:?} is not a whole number of at least 1")),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite timings"));
    v[v.len() / 2]
}

fn random_states(rng: &mut ChaCha8Rng, n: usize) -> Tensor {
    // Pixel-like values: what a preprocessed u8 frame divided by 255 gives.
    let data = (0..n * STATE_LEN)
        .map(|_| rng.random_range(0u8..=255) as f32 / 255.0)
        .collect();
    Tensor::from_vec(&[n, FRAMES, SIDE, SIDE], data).expect("shape")
}

fn minibatch(rng: &mut ChaCha8Rng, n: usize) -> Minibatch {
    Minibatch {
        states: random_states(rng, n),
        actions: (0..n).map(|_| rng.random_range(0..4)).collect(),
        rewards: (0..n)
            .map(|_| [0.0, 0.0, 1.0, -0.1][rng.random_range(0..4)])
            .collect(),
        terminal: (0..n).map(|_| rng.random_range(0..20) == 0).collect(),
        next: NextValues::States(random_states(rng, n)),
    }
}

/// Peak resident memory of this process (VmHWM), in MiB.
fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// One measured figure.
struct Figure {
    key: String,
    value: f64,
    unit: &'static str,
}

pub fn run(args: BenchArgs) -> Result<()> {
    if args.replay > 0 {
        replay_bench(args.replay)?;
    }
    if args.no_network {
        return Ok(());
    }
    // The reference's interpreter and torch checked before mdqn's own runs,
    // which take minutes.
    let mut pytorch_missing = if args.compare_pytorch {
        pytorch_available(&args)?.err()
    } else {
        None
    };
    if let Some(why) = &pytorch_missing {
        println!("PyTorch reference unavailable: {why}; measuring mdqn alone");
    }
    let threads = rayon::current_num_threads();
    let isa = mdqn_engine::Isa::detect();
    println!(
        "mdqn bench: engine kernels {isa}, {threads} threads, full two-stream DQN update (online forward and backward, target forward on s', centred RMSProp)"
    );
    for &p in &args.precisions {
        println!(
            "mdqn {p}: convolutions and linear layers on {}",
            isa.path(p)
        );
    }
    let rounds = args.rounds;
    if rounds > 1 || args.compare_pytorch {
        println!(
            "{rounds} rounds, each mdqn in every precision then PyTorch, interleaved; each figure the median over rounds of each round's median"
        );
    }
    let per_precision: u64 = args
        .batches
        .iter()
        .map(|_| args.iters as u64 + 1)
        .sum::<u64>()
        + args.iters as u64
        + 1
        + 2 * args.decisions as u64;
    let bar = ProgressBar::new(rounds as u64 * per_precision * args.precisions.len() as u64)
        .with_style(ProgressStyle::with_template("{bar:40} {pos}/{len} {msg}").expect("template"));
    let mut table = Table::default();
    let mut model = Mdqn::new(1, RmsPropConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for round in 0..rounds {
        for &p in &args.precisions {
            model.set_precision(Precisions {
                training: p,
                acting: p,
            });
            bar.set_message(format!("round {}, mdqn {p}", round + 1));
            for f in measure(&args, &mut model, &mut rng, &bar, p)? {
                // Said as measured, so that a stopped run keeps its figures.
                bar.suspend(|| {
                    println!(
                        "round {}: mdqn {p} {}: {:.2} {}",
                        round + 1,
                        f.key,
                        f.value,
                        f.unit
                    )
                });
                table.add(&format!("mdqn {p}"), f);
            }
        }
        if args.compare_pytorch && pytorch_missing.is_none() {
            bar.set_message(format!("round {}, PyTorch", round + 1));
            match bar.suspend(|| pytorch(&args, threads))? {
                Ok(figures) => {
                    for (column, f) in figures {
                        println!(
                            "round {}: {column} {}: {:.2} {}",
                            round + 1,
                            f.key,
                            f.value,
                            f.unit
                        );
                        table.add(&column, f);
                    }
                }
                Err(why) => pytorch_missing = Some(why),
            }
        }
    }
    bar.finish_and_clear();
    if let Some(m) = peak_rss_mib() {
        table.add(
            &format!("mdqn {}", args.precisions[0]),
            Figure {
                key: "peak memory".into(),
                value: m,
                unit: "MiB",
            },
        );
    }
    if let Some(why) = &pytorch_missing {
        println!("PyTorch reference unavailable: {why}");
    }
    table.print();
    Ok(())
}

/// One precision's figures: training at each batch size, with max Q̂(s′)
/// precomputed, and decisions.
fn measure(
    args: &BenchArgs,
    model: &mut Mdqn,
    rng: &mut ChaCha8Rng,
    bar: &ProgressBar,
    precision: Precision,
) -> Result<Vec<Figure>> {
    let cfg = DqnConfig::default();
    let mut figures = Vec::new();
    for &b in &args.batches {
        if args.layers {
            mdqn_engine::profile_start();
        }
        let mut times = Vec::new();
        for it in 0..=args.iters {
            let (g, d) = (minibatch(rng, b), minibatch(rng, b));
            let t = Instant::now();
            model.update(Some(g), Some(d), &cfg)?;
            if it > 0 {
                times.push(t.elapsed().as_secs_f64());
            }
            bar.inc(1);
        }
        if args.layers {
            let rows = mdqn_engine::profile_take();
            let n = (args.iters + 1) as f64;
            bar.suspend(|| {
                println!("per layer, {precision}, batch={b}, ms per update of both streams (forward incl. target, backward):");
                for (layer, f, bw) in rows {
                    println!("  {layer:<52} {:>8.2} {:>8.2}", f / n * 1e3, bw / n * 1e3);
                }
            });
        }
        figures.push(Figure {
            key: format!("train batch={b}"),
            value: b as f64 / median(times),
            unit: "samples/s",
        });
    }
    // The learner computes max Q̂(s′) once per state and training phase;
    // an update then needs no target forward pass.
    if let Some(&b) = args.batches.first() {
        let mut times = Vec::new();
        for it in 0..=args.iters {
            let (mut g, mut d) = (minibatch(rng, b), minibatch(rng, b));
            g.next = NextValues::MaxQ(vec![0.5; b]);
            d.next = NextValues::MaxQ(vec![0.5; b]);
            let t = Instant::now();
            model.update(Some(g), Some(d), &cfg)?;
            if it > 0 {
                times.push(t.elapsed().as_secs_f64());
            }
            bar.inc(1);
        }
        figures.push(Figure {
            key: format!("train batch={b} (max Q(s') precomputed)"),
            value: b as f64 / median(times),
            unit: "samples/s",
        });
    }
    // Decision: both streams on one state, network only.
    let (sg, sd) = (random_states(rng, 1), random_states(rng, 1));
    let mut times = Vec::new();
    for i in 0..args.decisions + 3 {
        if args.layers && i == 3 {
            mdqn_engine::profile_start();
        }
        let (g, d) = (sg.clone(), sd.clone());
        let t = Instant::now();
        model.decide(Some(g), Some(d), Normalisation::Softmax)?;
        if i >= 3 {
            times.push(t.elapsed().as_secs_f64());
            bar.inc(1);
        }
    }
    if args.layers {
        let rows = mdqn_engine::profile_take();
        let n = args.decisions as f64;
        bar.suspend(|| {
            println!("per layer, {precision}, decision batch=1, ms of both streams' forwards (run side by side):");
            for (layer, f, _) in rows {
                println!("  {layer:<52} {:>8.3}", f / n * 1e3);
            }
        });
    }
    figures.push(Figure {
        key: "decide batch=1".into(),
        value: median(times) * 1e3,
        unit: "ms",
    });
    // Decision from raw camera frames: eight 320×240 grey (u8) and depth
    // (u16 mm) frames, scaled to 198×198, then both streams.
    let gray_raw: Vec<Vec<u16>> = (0..FRAMES)
        .map(|_| (0..320 * 240).map(|_| rng.random_range(0..256)).collect())
        .collect();
    let depth_raw: Vec<Vec<u16>> = (0..FRAMES)
        .map(|_| (0..320 * 240).map(|_| rng.random_range(0..4000)).collect())
        .collect();
    let mut times = Vec::new();
    for i in 0..args.decisions + 3 {
        let t = Instant::now();
        let prep = |frames: &[Vec<u16>], max: f32| -> Tensor {
            use rayon::prelude::*;
            let planes: Vec<Vec<f32>> = frames
                .par_iter()
                .map(|f| {
                    let unit: Vec<f32> = f.iter().map(|&p| p as f32 / max).collect();
                    mdqn_frames::scale_bilinear_torch(&unit, 320, 240, SIDE, SIDE)
                })
                .collect();
            Tensor::from_vec(&[1, FRAMES, SIDE, SIDE], planes.concat()).expect("shape")
        };
        let (g, d) = rayon::join(|| prep(&gray_raw, 255.0), || prep(&depth_raw, 65535.0));
        model.decide(Some(g), Some(d), Normalisation::Softmax)?;
        if i >= 3 {
            times.push(t.elapsed().as_secs_f64());
            bar.inc(1);
        }
    }
    figures.push(Figure {
        key: "decide from frames batch=1".into(),
        value: median(times) * 1e3,
        unit: "ms",
    });
    Ok(figures)
}

/// Every round's value of each figure, by column (`mdqn bf16`,
/// `pytorch fp32`, …), in order of first appearance.
#[derive(Default)]
struct Table {
    columns: Vec<String>,
    rows: Vec<(String, &'static str)>,
    values: std::collections::HashMap<(String, String), Vec<f64>>,
}

impl Table {
    fn add(&mut self, column: &str, f: Figure) {
        if !self.columns.iter().any(|c| c == column) {
            self.columns.push(column.to_string());
        }
        if !self.rows.iter().any(|r| r.0 == f.key) {
            self.rows.push((f.key.clone(), f.unit));
        }
        self.values
            .entry((column.to_string(), f.key))
            .or_default()
            .push(f.value);
    }

    fn get(&self, column: &str, key: &str) -> Option<f64> {
        let v = self.values.get(&(column.to_string(), key.to_string()))?;
        Some(median(v.clone()))
    }

    /// One line per figure (`column figure: value unit`), then the table
    /// with mdqn bf16's ratio to each PyTorch column (> 1: mdqn better).
    fn print(&self) {
        for (key, unit) in &self.rows {
            for c in &self.columns {
                if let Some(v) = self.get(c, key) {
                    println!("{c} {key}: {v:.2} {unit}");
                }
            }
        }
        let best = ["mdqn bf16", "mdqn fp32"]
            .into_iter()
            .find(|c| self.columns.iter().any(|x| x == c));
        let theirs: Vec<&String> = self
            .columns
            .iter()
            .filter(|c| c.starts_with("pytorch"))
            .collect();
        let mut header = format!("{:<40}", "figure");
        for c in &self.columns {
            header += &format!(" {c:>13}");
        }
        if let Some(b) = best {
            for t in &theirs {
                header += &format!(
                    " {:>20}",
                    format!("{} / {}", b.trim_start_matches("mdqn "), t)
                );
            }
        }
        println!("{header}");
        for (key, unit) in &self.rows {
            let mut line = format!("{:<40}", format!("{key} ({unit})"));
            for c in &self.columns {
                line += &match self.get(c, key) {
                    Some(v) => format!(" {v:>13.2}"),
                    None => format!(" {:>13}", "-"),
                };
            }
            if let Some(b) = best {
                for t in &theirs {
                    let ratio = match (self.get(b, key), self.get(t, key)) {
                        // Ratio > 1 means mdqn is better: higher throughput, lower latency.
                        (Some(m), Some(p)) if *unit == "samples/s" => format!("{:.2}x", m / p),
                        (Some(m), Some(p)) => format!("{:.2}x", p / m),
                        _ => "-".into(),
                    };
                    line += &format!(" {ratio:>20}");
                }
            }
            println!("{line}");
        }
    }
}

/// Refuses a reference script or interpreter that is not there (exit code
/// 2); says why PyTorch cannot run where torch does not import.
fn pytorch_available(args: &BenchArgs) -> Result<Result<(), String>> {
    if !args.reference.is_file() {
        refuse!(
            "--reference {}: no such file (run mdqn bench from the repository's root, or give \
             the path of bench/pytorch_reference.py)",
            args.reference.display()
        );
    }
    let out = match Command::new(&args.python)
        .args(["-c", "import torch, numpy"])
        .output()
    {
        Ok(out) => out,
        Err(e) => refuse!("--python {}: cannot be started: {e}", args.python),
    };
    if out.status.success() {
        return Ok(Ok(()));
    }
    let err = String::from_utf8_lossy(&out.stderr);
    Ok(Err(format!(
        "{} cannot import torch and numpy: {}",
        args.python,
        err.lines().last().unwrap_or("no message")
    )))
}

/// One run of the PyTorch reference in every precision asked: its figures
/// by column (`pytorch fp32`, …), or why it could not run.
#[allow(clippy::type_complexity)]
fn pytorch(args: &BenchArgs, threads: usize) -> Result<Result<Vec<(String, Figure)>, String>> {
    let batches: Vec<String> = args.batches.iter().map(|b| b.to_string()).collect();
    let precisions: Vec<String> = args.precisions.iter().map(|p| p.to_string()).collect();
    let out = Command::new(&args.python)
        .arg(&args.reference)
        .arg("--batches")
        .arg(batches.join(","))
        .arg("--iters")
        .arg(args.iters.to_string())
        .arg("--decisions")
        .arg(args.decisions.to_string())
        .arg("--threads")
        .arg(threads.to_string())
        .arg("--precisions")
        .arg(precisions.join(","))
        .output()
        .with_context(|| format!("starting {} {}", args.python, args.reference.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Ok(Err(format!(
            "{} {} ({}): {}",
            args.python,
            args.reference.display(),
            out.status,
            err.lines().last().unwrap_or("no message")
        )));
    }
    let mut figures = Vec::new();
    for line in text.lines() {
        // "[bf16] train batch=25: 123.4 samples/s"
        let parsed = line.strip_prefix('[').and_then(|l| {
            let (precision, rest) = l.split_once("] ")?;
            let (key, rest) = rest.split_once(": ")?;
            let mut words = rest.split_whitespace();
            let value = words.next()?.parse::<f64>().ok()?;
            let unit = match words.next()? {
                "samples/s" => "samples/s",
                "ms" => "ms",
                _ => return None,
            };
            Some((precision.to_string(), key.to_string(), value, unit))
        });
        match parsed {
            Some((precision, key, value, unit)) => {
                figures.push((format!("pytorch {precision}"), Figure { key, value, unit }))
            }
            None if !line.trim().is_empty() => println!("pytorch: {line}"),
            None => {}
        }
    }
    Ok(Ok(figures))
}

/// A synthetic camera frame: a lit wall gradient, a blob that moves with
/// `t`, sensor noise. Grey frames 8-bit, depth frames 16-bit millimetres.
fn synthetic_frame(t: u64, depth: bool, rng: &mut ChaCha8Rng) -> mdqn_frames::Frame {
    let (w, h) = (320usize, 240usize);
    let cx = 60.0 + (t % 200) as f32;
    let pixels = (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            let blob = ((x - cx).powi(2) + (y - 120.0).powi(2)) < 1600.0;
            if depth {
                if blob {
                    1500 + rng.random_range(0..12)
                } else {
                    3000 + (y * 3.0) as u16 + rng.random_range(0..20)
                }
            } else if blob {
                200 + rng.random_range(0..10)
            } else {
                (60.0 + x * 0.2 + y * 0.1) as u16 + rng.random_range(0..6)
            }
        })
        .collect();
    mdqn_frames::Frame {
        width: w,
        height: h,
        bits: if depth { 16 } else { 8 },
        pixels,
    }
}

fn replay_bench(steps: usize) -> Result<()> {
    use mdqn_data::replay::{Camera, ReplayConfig, ReplayMemory, STATE_BYTES};
    use mdqn_data::{Dataset, EpisodeMeta, StepRecord};
    let dir = std::env::temp_dir().join(format!("mdqn-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench.sqlite");
    let result = (|| -> Result<()> {
        let mut ds = Dataset::create(&path)?;
        ds.add_episode(
            Some(1),
            &EpisodeMeta {
                environment: "bench:synthetic".into(),
                reward_rule: "synthetic".into(),
                ..Default::default()
            },
        )?;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let bar = ProgressBar::new(steps as u64).with_style(
            ProgressStyle::with_template("writing {bar:40} {pos}/{len} {per_sec}")
                .expect("template"),
        );
        let t = Instant::now();
        for s in 1..=steps as i64 {
            let gray = (0..8)
                .map(|i| synthetic_frame(s as u64 * 8 + i, false, &mut rng))
                .collect();
            let depth = (0..8)
                .map(|i| synthetic_frame(s as u64 * 8 + i, true, &mut rng))
                .collect();
            ds.record_step(&StepRecord {
                episode: 1,
                step: s,
                gray,
                depth,
                action: (s % 4) as u8,
                raw_reward: 0.0,
                reward: 0.0,
                terminal: s == steps as i64,
                started_at: None,
                ended_at: None,
                decision: None,
            })?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        let write_rate = steps as f64 / t.elapsed().as_secs_f64();
        let frames_bytes = ds.file_bytes();
        let t = Instant::now();
        let mut from_frames = ReplayMemory::new(ReplayConfig::default());
        from_frames.load(&ds, &[], None, |_| {})?;
        let frames_rate = steps as f64 / t.elapsed().as_secs_f64();
        drop(from_frames);
        let t = Instant::now();
        mdqn_data::replay::prepare_states(&mut ds, &ReplayConfig::default(), |_, _| {})?;
        let prepare_rate = steps as f64 / t.elapsed().as_secs_f64();
        let (_, state_bytes) = ds.state_counts()?;
        let mut mem = ReplayMemory::new(ReplayConfig::default());
        let t = Instant::now();
        mem.load(&ds, &[], None, |_| {})?;
        let load_rate = steps as f64 / t.elapsed().as_secs_f64();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let t = Instant::now();
        let mb = mem.minibuffer(2000, &mut rng);
        let draw = t.elapsed().as_secs_f64();
        // Filling the minibuffer: every minibatch of both cameras as the
        // network takes it (s and s′ in [0, 1]).
        let t = Instant::now();
        let mut n = 0;
        for batch in mb.minibatches(25) {
            for cam in [Camera::Gray, Camera::Depth] {
                n += mem.batch(batch, cam).map_or(0, |b| b.actions.len());
            }
        }
        let fill = t.elapsed().as_secs_f64();
        let per = mem.bytes_per_transition();
        println!("replay write (dataset, zstd, fsync per step): {write_rate:.1} steps/s");
        println!(
            "replay load from native frames (decode + scale to 198x198): {frames_rate:.1} steps/s"
        );
        println!(
            "replay prepare (store each step's preprocessed state): {prepare_rate:.1} steps/s, {:.0} bytes/step ({:.1} % more disk)",
            state_bytes as f64 / steps as f64,
            100.0 * state_bytes as f64 / frames_bytes as f64
        );
        println!("replay load from prepared states: {load_rate:.1} steps/s");
        println!(
            "replay minibuffer draw ({} transitions): {:.3} ms",
            mb.positions.len(),
            draw * 1e3
        );
        println!(
            "replay minibuffer fill ({} minibatches of 25, both cameras, {n} states): {:.3} s",
            mb.positions.len().div_ceil(25),
            fill
        );
        println!(
            "replay memory: {per:.0} bytes/transition ({:.4}x one preprocessed state pair of {} bytes); 30000 transitions: {:.2} GiB",
            per / (2 * STATE_BYTES) as f64,
            2 * STATE_BYTES,
            per * 30000.0 / (1u64 << 30) as f64
        );
        println!(
            "dataset on disk: {:.0} bytes/step",
            ds.file_bytes() as f64 / steps as f64
        );
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}
