//! `mdqn report RUN`: one Markdown page of a run: Table I of its last
//! episode beside the paper's, the accuracy per episode (Fig. 4), every
//! episode's figures, and example decisions drawn as in Fig. 5.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use mdqn_engine::Tensor;
use mdqn_env::Action;
use mdqn_frames::Frame;
use mdqn_learn::eval::{self, TestState};
use mdqn_model::fusion::Normalisation;
use mdqn_model::{checkpoint, FRAMES, SIDE};

/// Options of `mdqn report`.
#[derive(Args)]
pub struct ReportArgs {
    /// The run directory.
    run: PathBuf,
    /// Where to write the page and its pictures (default: RUN/report).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Held-out seeds per scenario for the evaluation.
    #[arg(long, default_value_t = 10)]
    seeds: u64,
}

/// Writes the report.
pub fn report(args: ReportArgs) -> Result<()> {
    let out = args.out.clone().unwrap_or_else(|| args.run.join("report"));
    std::fs::create_dir_all(out.join("examples"))
        .with_context(|| format!("creating {}", out.display()))?;
    let set = crate::train::test_set("sim", args.seeds)?;
    let curve = crate::train::curve(&args.run, &set, Normalisation::Softmax)?;
    let (last, e) = curve.last().context("the run has no episode checkpoint")?;
    let mut md = String::new();
    writeln!(md, "# mdqn run {}\n", args.run.display())?;
    let cfg_path = args.run.join("config.toml");
    if let Ok(cfg) = mdqn_learn::ExperimentConfig::from_file(&cfg_path) {
        writeln!(
            md,
            "{} episodes of {} steps, seed {}, failure penalty {}, environment {} ({}); settings in `config.toml`.\n",
            cfg.experiment.episodes,
            cfg.experiment.steps_per_episode,
            cfg.experiment.seed,
            cfg.reward.penalty,
            cfg.environment.kind,
            cfg.environment.scenario
        )?;
    }
    writeln!(
        md,
        "## Table I (episode {last}, {} held-out simulator states)\n",
        e.fused.states
    )?;
    md += &eval::table_markdown(e);
    writeln!(md, "\nConfusion of the fusion (rows: decision; columns: the decision where appropriate, else the first appropriate action):\n")?;
    writeln!(
        md,
        "| decision | wait | look | wave | handshake |\n|---|---:|---:|---:|---:|"
    )?;
    for (a, row) in Action::ALL.iter().zip(&e.fused.confusion) {
        writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            a.name(),
            row[0],
            row[1],
            row[2],
            row[3]
        )?;
    }
    writeln!(
        md,
        "\nAccuracy per scenario (%):\n\n| scenario | MDQN | grey | depth |\n|---|---:|---:|---:|"
    )?;
    for (k, v) in &e.fused.per_scenario {
        writeln!(
            md,
            "| {k} | {:.1} | {:.1} | {:.1} |",
            100.0 * v,
            100.0 * e.gray.per_scenario[k],
            100.0 * e.depth.per_scenario[k]
        )?;
    }
    std::fs::copy(args.run.join("curve.svg"), out.join("curve.svg"))?;
    writeln!(
        md,
        "\n## Accuracy per episode (Fig. 4)\n\n![accuracy per episode](curve.svg)\n"
    )?;
    writeln!(
        md,
        "| episode | MDQN | grey | depth |\n|---:|---:|---:|---:|"
    )?;
    for (k, e) in &curve {
        writeln!(
            md,
            "| {k} | {:.1} | {:.1} | {:.1} |",
            100.0 * e.fused.accuracy,
            100.0 * e.gray.accuracy,
            100.0 * e.depth.accuracy
        )?;
    }
    md += &episode_log(&args.run)?;
    let mut model = checkpoint::load(
        &args
            .run
            .join(format!("checkpoints/episode_{last}.safetensors")),
    )?
    .model;
    writeln!(md, "\n## Example decisions (Fig. 5)\n\nFirst and last grey and depth frame of a state, the fused Q-values normalised, the chosen action filled, the appropriate ones underlined.\n")?;
    writeln!(md, "| scenario | grey (first, last) | depth (first, last) | fused Q-values | decision |\n|---|---|---|---|---|")?;
    for (i, s) in examples(&set).into_iter().enumerate() {
        let tensor = |b: &[u8]| {
            Tensor::from_vec(
                &[1, FRAMES, SIDE, SIDE],
                b.iter().map(|&v| v as f32 / 255.0).collect(),
            )
        };
        let d = model.decide(
            Some(tensor(&s.gray)?),
            Some(tensor(&s.depth)?),
            Normalisation::Softmax,
        )?;
        let stem = format!("{i:02}_{}", s.scenario);
        let mut cells = Vec::new();
        for (cam, px) in [("grey", &s.gray), ("depth", &s.depth)] {
            let mut names = Vec::new();
            for k in [0, FRAMES - 1] {
                let name = format!("{stem}_{cam}_{}.png", k + 1);
                write_plane(
                    &out.join("examples").join(&name),
                    &px[k * SIDE * SIDE..(k + 1) * SIDE * SIDE],
                )?;
                names.push(format!("![](examples/{name})"));
            }
            cells.push(names.join(" "));
        }
        let bars = format!("{stem}_q.svg");
        std::fs::write(
            out.join("examples").join(&bars),
            q_bars(&d.fused.values, d.action(), s),
        )?;
        let chosen = Action::from_index(d.action()).expect("0..4");
        writeln!(
            md,
            "| {} | {} | {} | ![](examples/{bars}) | {} ({}) |",
            s.scenario,
            cells[0],
            cells[1],
            chosen.name(),
            if s.truth.contains(chosen) {
                "appropriate"
            } else {
                "not appropriate"
            }
        )?;
    }
    let page = out.join("report.md");
    std::fs::write(&page, md)?;
    println!("wrote {}", page.display());
    Ok(())
}

/// The run's `episodes.jsonl` as a table.
fn episode_log(run: &Path) -> Result<String> {
    let path = run.join("episodes.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(String::new());
    };
    let mut md = String::from("\n## Episodes\n\n| episode | steps | handshakes ok | failed | reward | ε | wait | look | wave | handshake | TD grey | TD depth | max Q grey | max Q depth | generation s | training s |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let f: mdqn_learn::EpisodeFigures =
            serde_json::from_str(line).with_context(|| format!("{}: {line}", path.display()))?;
        let a = f.actions;
        writeln!(
            md,
            "| {} | {} | {} | {} | {:.1} | {:.3} | {} | {} | {} | {} | {:.4} | {:.4} | {:.3} | {:.3} | {:.0} | {:.0} |",
            f.episode, f.steps, f.successes, f.failures, f.reward, f.epsilon, a[0], a[1], a[2], a[3],
            f.td_error[0], f.td_error[1], f.max_q[0], f.max_q[1], f.generation_seconds, f.training_seconds
        )?;
    }
    Ok(md)
}

/// One state from the middle of each scenario's states.
fn examples(set: &[TestState]) -> Vec<&TestState> {
    let mut names: Vec<&str> = set.iter().map(|s| s.scenario.as_str()).collect();
    names.dedup();
    names
        .iter()
        .filter_map(|n| {
            let of: Vec<&TestState> = set.iter().filter(|s| s.scenario == *n).collect();
            of.get(of.len() / 2).copied()
        })
        .collect()
}

fn write_plane(path: &Path, px: &[u8]) -> Result<()> {
    let f = Frame {
        width: SIDE,
        height: SIDE,
        bits: 8,
        pixels: px.iter().map(|&v| v as u16).collect(),
    };
    let png = mdqn_frames::encode_png(&f).map_err(anyhow::Error::msg)?;
    std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))
}

/// Four bars of the fused Q-values, the chosen one filled.
fn q_bars(values: &[f32], chosen: usize, s: &TestState) -> String {
    let (w, h) = (220.0, 120.0);
    let max = values.iter().cloned().fold(f32::MIN, f32::max).max(1e-6);
    let mut svg = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"10\">");
    for (i, (&v, a)) in values.iter().zip(Action::ALL).enumerate() {
        let bh = 80.0 * (v / max).max(0.0);
        let x = 10.0 + i as f32 * 52.0;
        let fill = if i == chosen { "#1f77b4" } else { "#c6dbef" };
        let _ = write!(
            svg,
            "<rect x=\"{x}\" y=\"{}\" width=\"40\" height=\"{bh}\" fill=\"{fill}\"/><text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{v:.2}</text><text x=\"{}\" y=\"112\" text-anchor=\"middle\"{}>{}</text>",
            95.0 - bh,
            x + 20.0,
            92.0 - bh,
            x + 20.0,
            if s.truth.contains(a) { " text-decoration=\"underline\" font-weight=\"bold\"" } else { "" },
            a.name()
        );
    }
    svg + "</svg>"
}
