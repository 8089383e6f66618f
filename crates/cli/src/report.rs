//! `mdqn report RUN`: one Markdown page of a run: Table I of its last
//! episode and of the checkpoint chosen on validation seeds beside the
//! paper's, the reward-optimal ceiling, the accuracy per episode (Fig. 4),
//! every episode's figures, and example decisions drawn as in Fig. 5.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use mdqn_env::Action;
use mdqn_frames::Frame;
use mdqn_learn::eval::{self, TestState};
use mdqn_learn::oracle::{Oracle, Relevant};

use crate::eval::{CurvePoint, RolloutArgs};
use mdqn_model::{FRAMES, SIDE};

/// Options of `mdqn report`.
#[derive(Args)]
pub struct ReportArgs {
    /// The run directory (or a sweep's: its figures, and a link to each
    /// run's report).
    run: PathBuf,
    /// Where to write the page and its pictures (default: RUN/report).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The states to judge on.
    #[command(flatten)]
    states: crate::eval::CurveSets,
    /// The reward-optimal ceiling on the simulator test set, with the run's
    /// reward and γ (`--rollouts 0` leaves it out).
    #[command(flatten)]
    rollouts: RolloutArgs,
}

/// Writes the report.
pub fn report(args: ReportArgs) -> Result<()> {
    if args.run.join(crate::sweep::PLAN_FILE).exists() {
        let st = &args.states;
        // (Its runs are judged on --seeds held-out and --validation-seeds
        // validation seeds per scenario, which the pages it keeps record.)
        if st.test != "sim" {
            return Err(crate::Usage(format!(
                "{} is a sweep: its report judges every run on the simulator's held-out states (--seeds per scenario); --test is for one run's report",
                args.run.display()
            ))
            .into());
        }
        return crate::sweep::sweep_report(&args.run, st, args.out.as_deref());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| mdqn_learn::RunDir::new(&args.run).report());
    // Read before the evaluation (minutes): a damaged log is said at once.
    let episodes = episode_log(&args.run)?;
    std::fs::create_dir_all(out.join("examples"))
        .with_context(|| format!("creating {}", out.display()))?;
    let cfg = mdqn_learn::ExperimentConfig::from_recorded_file(
        &mdqn_learn::RunDir::new(&args.run).config(),
    )
    .ok();
    let oracle_cfg = match (&cfg, args.states.test == "sim") {
        (Some(c), true) => args.rollouts.oracle(c)?,
        _ => None,
    };
    // The states as the run's networks saw them, fused as it acted.
    let (pre, fusion) = crate::eval::run_settings(&args.run)?;
    let (set, worlds) = if oracle_cfg.is_some() {
        crate::eval::test_set_with_worlds("sim", args.states.seeds, &pre.depth)?
    } else {
        (
            crate::eval::test_set(&args.states.test, args.states.seeds, &pre.depth)?,
            Vec::new(),
        )
    };
    let judged_by = if args.states.test == "sim" {
        "held-out simulator states".to_string()
    } else {
        format!("judged states of {}", args.states.test)
    };
    let validation = crate::eval::validation_set(args.states.validation_seeds, &pre.depth)?;
    crate::eval::warn_if_chosen_on_test(&args.states.test, validation.is_some());
    let sets = &args.states;
    let blind = eval::Baselines::of(&set);
    let curve = crate::eval::curve(
        &args.run,
        &out,
        &pre,
        (sets, &set, validation.as_deref(), &blind),
        fusion,
    )?;
    let last_point = curve.last().context("the run has no episode checkpoint")?;
    let (last, e) = (last_point.episode, &last_point.test);
    let chosen = crate::eval::chosen(&curve);
    let oracle = oracle_cfg.map(|c| crate::eval::measure_oracle(&set, &worlds, &c));
    drop(worlds);
    let mut md = String::new();
    writeln!(md, "# mdqn run {}\n", args.run.display())?;
    if let Some(cfg) = &cfg {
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
        "## Table I, last episode ({last}): {} {judged_by}\n",
        e.fused.states
    )?;
    md += &eval::table_markdown(e);
    writeln!(md, "\n{}", blind.text())?;
    if let (Some(c), Some(v)) = (chosen, &validation) {
        let acc = c.validation().expect("validated").fused.accuracy;
        writeln!(
            md,
            "\n## Table I, chosen on validation seeds (episode {}): {} {judged_by}\n\nThe paper does not say which checkpoint its Table I reads. This one is the trained episode whose fusion was most accurate ({:.1} %) on the validation set, {}; on a tie, the later episode.\n",
            c.episode,
            c.test.fused.states,
            100.0 * acc,
            crate::eval::validation_words(args.states.validation_seeds, v.len())
        )?;
        md += &eval::table_markdown(&c.test);
    }
    if let Some(c) = crate::eval::chosen_fitted(&curve) {
        let f = c.fitted.as_ref().expect("fitted");
        writeln!(
            md,
            "\n## Table I, checkpoint and grey share of the fusion chosen on validation seeds (episode {}, grey share {:.1}): {} {judged_by}\n\nThe fusion weighs the grey stream by the share, of 0, 0.1, … 1 (0.5: the mean; 0: depth alone), most accurate on the same validation set ({:.1} %), the one nearest the mean on a tie; the episode is then chosen as above. The run acted with equal shares ({fusion}).\n",
            c.episode,
            f.gray_share,
            f.test.fused.states,
            100.0 * f.validation.fused.accuracy,
        )?;
        md += &eval::table_markdown(&f.test);
    }
    if let Some(o) = &oracle {
        md += &oracle_section(o, last_point, chosen);
    }
    writeln!(md, "\n## The last episode's decisions\n\nConfusion of the fusion (rows: decision; columns: the decision where appropriate, else the first appropriate action):\n")?;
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
        "\nDecisions of the fusion by situation (the ground truth's reason):\n"
    )?;
    md += &eval::situations_markdown(&e.fused);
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
    writeln!(
        md,
        "\n## Accuracy per episode (Fig. 4)\n\n![accuracy per episode](curve.png) ([SVG](curve.svg))\n"
    )?;
    let validated = validation.is_some();
    writeln!(
        md,
        "| episode | MDQN | grey | depth |{}\n|---:|---:|---:|---:|{}",
        if validated {
            " MDQN, validation seeds |"
        } else {
            ""
        },
        if validated { "---:|" } else { "" }
    )?;
    for p in &curve {
        let e = &p.test;
        write!(
            md,
            "| {} | {:.1} | {:.1} | {:.1} |",
            p.episode,
            100.0 * e.fused.accuracy,
            100.0 * e.gray.accuracy,
            100.0 * e.depth.accuracy
        )?;
        if let Some(v) = p.validation() {
            write!(md, " {:.1} |", 100.0 * v.fused.accuracy)?;
        }
        md.push('\n');
    }
    md += &last_episodes_summary(&curve, 5, &blind);
    md += &episodes;
    md += &handshakes_taken(&args.run)?;
    let (mut model, _) =
        crate::eval::load_acting(&mdqn_learn::RunDir::new(&args.run).episode_checkpoint(last))?;
    writeln!(md, "\n## Example decisions (Fig. 5)\n\nFirst and last grey and depth frame of a state, the fused Q-values normalised, the chosen action filled, the appropriate ones ticked.\n")?;
    writeln!(md, "| scenario | grey (first, last) | depth (first, last) | fused Q-values | decision |\n|---|---|---|---|---|")?;
    for (i, s) in examples(&set).into_iter().enumerate() {
        let tensor = |b: &[u8]| mdqn_model::input_tensor(&[b]);
        let d = model.decide(Some(tensor(&s.gray)?), Some(tensor(&s.depth)?), fusion)?;
        let stem = format!("{i:02}_{}", s.scenario);
        let mut cells = Vec::new();
        for (cam, px) in [("grey", &s.gray), ("depth", &s.depth)] {
            let names = write_first_and_last(&out.join("examples"), &format!("{stem}_{cam}"), px)?;
            cells.push(names.map(|n| format!("![](examples/{n})")).join(" "));
        }
        let bars = format!("{stem}_q");
        mdqn_plot::write(
            &q_bars(&d.fused.values, d.action(), s),
            &out.join("examples"),
            &bars,
        )?;
        let chosen = Action::from_index(d.action()).expect("0..4");
        writeln!(
            md,
            "| {} | {} | {} | ![](examples/{bars}.png) | {} ({}) |",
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

/// How often the handshakes of the run's second half were taken, by what
/// the simulator's judge said of their states: where the world rewards a
/// handshake that the judge rejects, the reward teaches what Table I counts
/// as wrong.
fn handshakes_taken(run: &Path) -> Result<String> {
    let path = mdqn_learn::RunDir::new(run).dataset();
    // A run whose dataset was removed (a sweep's, when done) has no such
    // table; a damaged or unreadable one is said.
    if !path.exists() {
        return Ok(String::new());
    }
    let ds = mdqn_data::Dataset::open_read_only(&path)?;
    let days = ds.episodes()?.len() as i64;
    let from = days / 2 + 1;
    let rows = ds.handshakes_by_judgement(mdqn_data::SIMULATOR_JUDGE, from)?;
    if rows.is_empty() {
        return Ok(String::new());
    }
    let mut md = format!(
        "\n## Handshakes offered, by what the judge saw (days {from}–{days})\n\nHow often the people took the hand, by the simulator's judgement of the state. At the penalty of a failed handshake p, a handshake taken more often than p/(1+p) of the time pays on average, whatever the judge says.\n\n| the judge's reason | judge accepts a handshake | offered | taken (%) |\n|---|---|---:|---:|\n"
    );
    for (reason, ok, n, taken) in rows {
        writeln!(
            md,
            "| {reason} | {} | {n} | {:.1} |",
            if ok { "yes" } else { "no" },
            100.0 * taken as f64 / n as f64
        )?;
    }
    Ok(md)
}

/// The run's `episodes.jsonl` as a table.
fn episode_log(run: &Path) -> Result<String> {
    let path = mdqn_learn::RunDir::new(run).episode_log();
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(String::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut md = String::from("\n## Episodes\n\n| episode | steps | handshakes ok | failed | reward | ε | wait | look | wave | handshake | TD grey | TD depth | max Q grey | max Q depth | generation s | training s | of which targets s |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    let mut total = [0.0f64; 3];
    let mut steps = 0;
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let f: mdqn_learn::EpisodeFigures = serde_json::from_str(line).map_err(|e| {
            crate::Usage(format!(
                "{}:{}: not an episode's figures ({e}): {line}",
                path.display(),
                i + 1
            ))
        })?;
        let a = f.actions;
        writeln!(
            md,
            "| {} | {} | {} | {} | {:.1} | {:.3} | {} | {} | {} | {} | {:.4} | {:.4} | {:.3} | {:.3} | {:.0} | {:.0} | {:.0} |",
            f.episode, f.steps, f.successes, f.failures, f.reward, f.epsilon, a[0], a[1], a[2], a[3],
            f.td_error[0], f.td_error[1], f.max_q[0], f.max_q[1], f.generation_seconds, f.training_seconds, f.target_seconds
        )?;
        steps += f.steps;
        for (t, v) in
            total
                .iter_mut()
                .zip([f.generation_seconds, f.training_seconds, f.target_seconds])
        {
            *t += v;
        }
    }
    writeln!(
        md,
        "| **all** | {steps} | | | | | | | | | | | | | {:.0} | {:.0} | {:.0} |\n\nTime: {:.1} min in all, {:.1} min generating and {:.1} min training ({:.1} min of it computing max Q̂(s′) once per state). A phase interrupted and resumed counts its time before the stop (to the last checkpoint in training, to the last recorded step in data generation) but not the stop itself.",
        total[0],
        total[1],
        total[2],
        (total[0] + total[1]) / 60.0,
        total[0] / 60.0,
        total[1] / 60.0,
        total[2] / 60.0
    )?;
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

/// The first and the last frame of a state (eight 198×198 planes) as grey
/// PNGs `<stem>_1.png` and `<stem>_8.png` in `dir`; returns their names.
pub fn write_first_and_last(dir: &Path, stem: &str, state: &[u8]) -> Result<[String; 2]> {
    let names = [1, FRAMES].map(|k| format!("{stem}_{k}.png"));
    for (name, k) in names.iter().zip([0, FRAMES - 1]) {
        write_plane(
            &dir.join(name),
            &state[k * SIDE * SIDE..(k + 1) * SIDE * SIDE],
        )?;
    }
    Ok(names)
}

/// One 8-bit plane of a state (198×198) as a grey PNG.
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

/// Four bars of the fused Q-values, the chosen one filled, the appropriate
/// ones ticked.
fn q_bars(values: &[f32], chosen: usize, s: &TestState) -> mdqn_plot::Bars {
    mdqn_plot::Bars {
        bars: values
            .iter()
            .zip(Action::ALL)
            .enumerate()
            .map(|(i, (&v, a))| mdqn_plot::Bar {
                label: a.name().into(),
                value: v as f64,
                chosen: i == chosen,
                marked: s.truth.contains(a),
            })
            .collect(),
    }
}

/// How much the last `k` trained episodes' accuracies vary (Table I reads
/// one checkpoint, and the greedy policy can swing from one day to the
/// next), and what training added: the fusion before training, after the
/// first episode and over the last `k`, beside the best robot blind to the
/// frames. On a test set where waiting is right in most states, the first
/// episode often learns that already; the blind robot says how much of an
/// accuracy is the frames'.
fn last_episodes_summary(curve: &[CurvePoint], k: usize, blind: &eval::Baselines) -> String {
    let trained: Vec<_> = curve.iter().filter(|p| p.episode > 0).collect();
    let last = &trained[trained.len().saturating_sub(k)..];
    let (Some(first), Some(end)) = (trained.first(), last.last()) else {
        return String::new();
    };
    let percents = |f: &dyn Fn(&eval::Evaluation) -> f64| -> Vec<f64> {
        last.iter().map(|p| 100.0 * f(&p.test)).collect()
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let stats = |f: &dyn Fn(&eval::Evaluation) -> f64| {
        let v = percents(f);
        let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        format!("{:.1} % (from {lo:.1} to {hi:.1})", mean(&v))
    };
    let mut md = format!(
        "\nOver episodes {}–{}, accuracy averages MDQN {}, grey {}, depth {}.\n",
        last[0].episode,
        end.episode,
        stats(&|c| c.fused.accuracy),
        stats(&|c| c.gray.accuracy),
        stats(&|c| c.depth.accuracy),
    );
    let acc = mean(&percents(&|c| c.fused.accuracy));
    let tpr = mean(&percents(&|c| c.fused.true_positive_rate));
    let before = curve
        .iter()
        .find(|p| p.episode == 0)
        .map(|p| {
            format!(
                "before training (episode 0) {:.1} % accurate (TPR {:.1} %), ",
                100.0 * p.test.fused.accuracy,
                100.0 * p.test.fused.true_positive_rate
            )
        })
        .unwrap_or_default();
    // Only where the last episodes do not include the first.
    let rise = if last[0].episode > first.episode {
        format!(
            ", {:+.1} points over episode {}",
            acc - 100.0 * first.test.fused.accuracy,
            first.episode
        )
    } else {
        String::new()
    };
    let (action, best) = blind.best();
    md += &format!(
        "\nWhat training added (fusion): {before}after episode {} {:.1} % (TPR {:.1} %), over episodes {}–{} {acc:.1} % (TPR {tpr:.1} %){rise}. The best robot blind to the frames (always {}) scores {:.1} %: the last episodes' mean is {:+.1} points against it.\n",
        first.episode,
        100.0 * first.test.fused.accuracy,
        100.0 * first.test.fused.true_positive_rate,
        last[0].episode,
        end.episode,
        action.name(),
        100.0 * best,
        acc - 100.0 * best,
    );
    md
}

/// The reward-optimal ceiling, and how near the last and the chosen
/// checkpoint come on the states where the reward decides.
fn oracle_section(o: &Oracle, last: &CurvePoint, chosen: Option<&CurvePoint>) -> String {
    let c = &o.all;
    let cfg = &o.config;
    let mut md = format!(
        "\n## The reward-optimal ceiling (oracle)\n\nFrom each test state, every first action followed by a reference policy that sees the hidden world, {} rollouts of {} steps on the same seeds for every first action, γ {} {}, reward {}; actions within two standard errors of the best are reward-optimal ({:.1} s).\n\n",
        cfg.rollouts, cfg.horizon, cfg.gamma, cfg.discount, o.reward, o.seconds
    );
    let pc = |x: f64| format!("{:.1} %", 100.0 * x);
    md += &format!(
        "| measure | value |\n|---|---:|\n| ceiling: a reward-optimal agent breaking ties at random | {} |\n| optimistic ceiling: some reward-optimal action appropriate | {} |\n| states where the reward separates the actions | {} |\n| states where it picks one action | {} |\n| largest standard error of a difference | {:.4} |\n",
        pc(c.ceiling),
        pc(c.optimistic),
        pc(c.separated),
        pc(c.single),
        c.max_se
    );
    let mut rows = vec![(format!("last episode ({})", last.episode), last)];
    if let Some(ch) = chosen {
        rows.push((
            format!("chosen on validation seeds (episode {})", ch.episode),
            ch,
        ));
    }
    let relevant: Vec<(String, Relevant)> = rows
        .into_iter()
        .map(|(name, p)| (name, Relevant::of(o, &p.decisions)))
        .collect();
    if let Some((_, r)) = relevant.first() {
        md += &format!(
            "\nOn the {} decision-relevant states (where the reward separates the actions), accuracy against the judge and the share of reward-optimal decisions (%):\n\n| checkpoint | MDQN | grey | depth | MDQN reward-optimal | grey reward-optimal | depth reward-optimal |\n|---|---:|---:|---:|---:|---:|---:|\n",
            r.states
        );
    }
    for (name, r) in &relevant {
        let [a, b, d] = r.accuracy.map(|x| 100.0 * x);
        let [oa, ob, od] = r.optimal.map(|x| 100.0 * x);
        md += &format!("| {name} | {a:.1} | {b:.1} | {d:.1} | {oa:.1} | {ob:.1} | {od:.1} |\n");
    }
    md += "\nPer scenario (%):\n\n| scenario | ceiling | separated | one action | states |\n|---|---:|---:|---:|---:|\n";
    for (k, c) in &o.per_scenario {
        md += &format!(
            "| {k} | {:.1} | {:.1} | {:.1} | {} |\n",
            100.0 * c.ceiling,
            100.0 * c.separated,
            100.0 * c.single,
            c.states
        );
    }
    md
}
