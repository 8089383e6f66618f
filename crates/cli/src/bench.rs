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
    DqnConfig, Mdqn, Minibatch, NextValues, Normalisation, RmsPropConfig, FRAMES, SIDE, STATE_LEN,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Options of `mdqn bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Minibatch sizes for the training figure.
    #[arg(long, value_delimiter = ',', default_value = "25,32,128")]
    batches: Vec<usize>,
    /// Timed training iterations per batch size (after one warm-up).
    #[arg(long, default_value_t = 7)]
    iters: usize,
    /// Timed decisions.
    #[arg(long, default_value_t = 50)]
    decisions: usize,
    /// Also run bench/pytorch_reference.py (where torch is importable) and
    /// print both side by side.
    #[arg(long)]
    compare_pytorch: bool,
    /// Python interpreter for the reference.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Print time per layer (forward and backward) of the training runs.
    #[arg(long)]
    layers: bool,
    /// Path of the reference script.
    #[arg(long, default_value = "bench/pytorch_reference.py")]
    reference: PathBuf,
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

impl Figure {
    fn line(&self) -> String {
        format!("{}: {:.2} {}", self.key, self.value, self.unit)
    }
}

pub fn run(args: BenchArgs) -> Result<()> {
    let threads = rayon::current_num_threads();
    println!(
        "mdqn bench: engine kernels {}, {threads} threads, full two-stream DQN update (online forward and backward, target forward on s', centred RMSProp)",
        mdqn_engine::Isa::detect()
    );
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut model = Mdqn::new(1, RmsPropConfig::default());
    let cfg = DqnConfig::default();
    let mut figures = Vec::new();
    let total: u64 = args
        .batches
        .iter()
        .map(|_| args.iters as u64 + 1)
        .sum::<u64>()
        + 2 * args.decisions as u64;
    let bar = ProgressBar::new(total)
        .with_style(ProgressStyle::with_template("{bar:40} {pos}/{len} {msg}").expect("template"));
    for &b in &args.batches {
        if args.layers {
            mdqn_engine::profile_start();
        }
        bar.set_message(format!("train batch={b}"));
        let mut times = Vec::new();
        for it in 0..=args.iters {
            let (g, d) = (minibatch(&mut rng, b), minibatch(&mut rng, b));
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
                println!("per layer, batch={b}, ms per update of both streams (forward incl. target, backward):");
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
    // Decision: both streams on one state, network only.
    bar.set_message("decide");
    let (sg, sd) = (random_states(&mut rng, 1), random_states(&mut rng, 1));
    let mut times = Vec::new();
    for i in 0..args.decisions + 3 {
        let (g, d) = (sg.clone(), sd.clone());
        let t = Instant::now();
        model.decide(Some(g), Some(d), Normalisation::Softmax)?;
        if i >= 3 {
            times.push(t.elapsed().as_secs_f64());
            bar.inc(1);
        }
    }
    figures.push(Figure {
        key: "decide batch=1".into(),
        value: median(times) * 1e3,
        unit: "ms",
    });
    // Decision from raw camera frames: eight 320×240 grey (u8) and depth
    // (u16 mm) frames, scaled to 198×198, then both streams.
    bar.set_message("decide from frames");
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
    bar.finish_and_clear();
    figures.push(Figure {
        key: "decide from frames batch=1".into(),
        value: median(times) * 1e3,
        unit: "ms",
    });
    if let Some(m) = peak_rss_mib() {
        figures.push(Figure {
            key: "peak memory".into(),
            value: m,
            unit: "MiB",
        });
    }
    for f in &figures {
        println!("{}", f.line());
    }
    if args.compare_pytorch {
        compare(&args, threads, &figures)?;
    }
    Ok(())
}

fn compare(args: &BenchArgs, threads: usize, ours: &[Figure]) -> Result<()> {
    let batches: Vec<String> = args.batches.iter().map(|b| b.to_string()).collect();
    println!(
        "running the PyTorch reference ({}) …",
        args.reference.display()
    );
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
        .output()
        .with_context(|| format!("starting {} {}", args.python, args.reference.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        println!(
            "PyTorch reference unavailable ({}): {}",
            out.status,
            err.lines().last().unwrap_or("no message")
        );
        return Ok(());
    }
    let mut theirs = std::collections::HashMap::new();
    for line in text.lines() {
        if let Some((k, rest)) = line.split_once(": ") {
            if let Some(v) = rest
                .split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
            {
                theirs.insert(k.trim().to_string(), v);
            }
        } else if !line.trim().is_empty() {
            println!("pytorch: {line}");
        }
    }
    println!(
        "{:<28} {:>12} {:>12} {:>8}",
        "figure", "mdqn", "pytorch", "ratio"
    );
    for f in ours {
        if let Some(&t) = theirs.get(&f.key) {
            // Ratio > 1 means mdqn is better: higher throughput, lower latency.
            let ratio = if f.unit == "samples/s" {
                f.value / t
            } else {
                t / f.value
            };
            println!(
                "{:<28} {:>12.2} {:>12.2} {:>7.2}x  ({})",
                f.key, f.value, t, ratio, f.unit
            );
        }
    }
    Ok(())
}
