//! `mdqn sweep --collect DIR`: every run of a sweep, finished or not, and
//! Fig. 8 over the finished ones: the mean over seeds of the true positive
//! rate, accuracy and false positive rate at each penalty, with a 95 %
//! confidence interval (Student's t over the seeds); Table I per penalty;
//! which runs are missing, unfinished or failed, and why. Writes
//! `sweep.csv` (per penalty), `sweep_runs.csv` (per run), `sweep.svg` and
//! `sweep.png`; `mdqn report DIR` adds a page linking each run's report,
//! with the test figures of the checkpoints chosen on its validation seeds.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mdqn_learn::eval::{self, Evaluation, Measures};
use mdqn_learn::learner::{self, Phase};
use mdqn_learn::ExperimentConfig;
use mdqn_model::checkpoint;

use super::{Agent, Plan, LOG_FILE};

/// Where a run stands.
#[derive(Clone, Debug, PartialEq)]
pub enum State {
    /// Every episode done.
    Finished,
    /// Begun, not done: why, as far as its directory tells.
    Unfinished(String),
    /// No checkpoint: why.
    Missing(String),
}

/// One run of a sweep, gathered.
pub struct Gathered {
    /// The agent.
    pub agent: Agent,
    /// Where it stands.
    pub state: State,
    /// Table I of its latest checkpoint, where it has one.
    pub eval: Option<Evaluation>,
}

/// Two-sided 95 % quantiles of Student's t with 1 to 30 degrees of freedom.
const T95: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// Mean and the half-width of its 95 % confidence interval (0 for one value).
pub fn mean_ci(v: &[f64]) -> (f64, f64) {
    let n = v.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = T95.get(n - 2).copied().unwrap_or(1.96);
    (mean, t * (var / n as f64).sqrt())
}

/// The last error line a run printed (its train.log, else its Slurm
/// output), for the reason it failed.
fn last_error(base: &Path, dir: &Path, job: Option<&str>) -> Option<String> {
    let mut files = vec![dir.join(LOG_FILE)];
    if let Some(job) = job {
        files.push(base.join("slurm").join(format!("{job}.out")));
    }
    files.iter().find_map(|f| {
        let text = std::fs::read_to_string(f).ok()?;
        text.lines()
            .rev()
            .find(|l| l.starts_with("error:") || l.contains("panicked"))
            .map(|l| l.trim().to_string())
    })
}

/// Why a run is not done, from its lock, its attempts and its logs.
fn why(base: &Path, dir: &Path) -> String {
    if let Ok(f) = std::fs::File::open(dir.join(learner::LOCK_FILE)) {
        if let Err(std::fs::TryLockError::WouldBlock) = f.try_lock_shared() {
            return "running".into();
        }
    }
    let Some(last) = super::last_attempt(dir) else {
        return "never started".into();
    };
    let job = last["job"].as_str();
    let on = job.map_or(String::new(), |j| format!(" (Slurm task {j})"));
    match last["exit"].as_i64() {
        Some(0) => format!("its last attempt{on} ended without finishing"),
        Some(143) => format!("stopped by SIGTERM{on}; waiting to be requeued or resumed"),
        Some(130) => format!("stopped by Ctrl-C{on}; run the sweep again to resume"),
        Some(code) => {
            let err = last_error(base, dir, job).unwrap_or_else(|| "no error message".into());
            format!("failed{on}: exit {code}: {err}")
        }
        None => format!("its last attempt{on} recorded no exit code"),
    }
}

/// Gathers every run of the plan.
fn gather(base: &Path, plan: &Plan, eval_seeds: u64) -> Result<Vec<Gathered>> {
    // One test set per preprocessing among the runs (a sweep of one
    // experiment has one), each made as that run's networks saw states.
    let mut sets: Vec<(mdqn_frames::Preprocessor, Vec<eval::TestState>)> = Vec::new();
    let mut out = Vec::new();
    for a in &plan.runs {
        let dir = base.join(&a.dir);
        let progress = learner::progress_of(&dir);
        let state = match progress {
            None if !dir.exists() => State::Missing("no run directory".into()),
            None => State::Missing(why(base, &dir)),
            Some(p) if p.phase == Phase::Done => State::Finished,
            Some(p) => {
                let of = ExperimentConfig::from_recorded_file(&dir.join(learner::CONFIG_FILE))
                    .map_or(String::new(), |c| format!(" of {}", c.experiment.episodes));
                State::Unfinished(format!(
                    "at episode {}{of} ({:?}): {}",
                    p.episode,
                    p.phase,
                    why(base, &dir)
                ))
            }
        };
        let eval = if progress.is_some() {
            let cfg = ExperimentConfig::from_recorded_file(&dir.join(learner::CONFIG_FILE))?;
            let ckpt = learner::latest_checkpoint(&dir);
            let mut m = checkpoint::load(&ckpt)
                .with_context(|| format!("loading {}", ckpt.display()))?
                .model;
            m.set_precision(cfg.precisions());
            let pre = cfg.preprocessor();
            let k = match sets.iter().position(|(p, _)| *p == pre) {
                Some(k) => k,
                None => {
                    sets.push((pre, crate::eval::test_set("sim", eval_seeds, &pre.depth)?));
                    sets.len() - 1
                }
            };
            Some(eval::evaluate(&mut m, &sets[k].1, cfg.fusion())?)
        } else {
            None
        };
        out.push(Gathered {
            agent: a.clone(),
            state,
            eval,
        });
    }
    Ok(out)
}

/// The penalties of the plan, in its order, each once.
fn penalties(plan: &Plan) -> Vec<f64> {
    let mut ps: Vec<f64> = Vec::new();
    for a in &plan.runs {
        if !ps.contains(&a.penalty) {
            ps.push(a.penalty);
        }
    }
    ps
}

/// The finished runs' evaluations at penalty `p`.
fn finished_at(runs: &[Gathered], p: f64) -> Vec<&Evaluation> {
    runs.iter()
        .filter(|r| r.agent.penalty == p && r.state == State::Finished)
        .filter_map(|r| r.eval.as_ref())
        .collect()
}

/// "1 seed", "2 seeds".
fn n_seeds(n: usize) -> String {
    format!("{n} seed{}", if n == 1 { "" } else { "s" })
}

/// A measure of Fig. 8: its CSV column, its legend, and its value.
type Fig8Measure = (&'static str, &'static str, fn(&Measures) -> f64);

/// The three measures of Fig. 8.
const FIG8: [Fig8Measure; 3] = [
    ("tpr", "true positive rate", |m| m.true_positive_rate),
    ("accuracy", "accuracy", |m| m.accuracy),
    ("fpr", "false positive rate", |m| m.false_positive_rate),
];

/// Table I of each penalty: the mean and 95 % interval over its finished
/// seeds of every measure, for the fusion and each stream.
fn table_i(runs: &[Gathered], ps: &[f64]) -> String {
    let mut md = String::new();
    for &p in ps {
        let evals = finished_at(runs, p);
        let _ = writeln!(
            md,
            "\n**Penalty {p}** ({} finished seed{}; mean ± 95 % CI, %):\n",
            evals.len(),
            if evals.len() == 1 { "" } else { "s" }
        );
        if evals.is_empty() {
            let _ = writeln!(md, "no finished run.");
            continue;
        }
        let _ = writeln!(
            md,
            "| measure | MDQN | grey | depth | paper MDQN |\n|---|---:|---:|---:|---:|"
        );
        let rows: Vec<_> = evals.iter().map(|e| eval::table_rows(e)).collect();
        for (k, (name, _, paper)) in rows[0].iter().enumerate() {
            let cell = |col: usize| {
                let v: Vec<f64> = rows.iter().map(|r| r[k].1[col]).collect();
                let (m, h) = mean_ci(&v);
                format!("{m:.1} ± {h:.1}")
            };
            let _ = writeln!(
                md,
                "| {name} | {} | {} | {} | {} |",
                cell(0),
                cell(1),
                cell(2),
                paper[0]
            );
        }
    }
    md
}

/// What `collect` found, for the report.
pub struct Collected {
    /// Every run.
    pub runs: Vec<Gathered>,
    /// Fig. 8's table and Table I per penalty, as Markdown.
    pub markdown: String,
    /// The figure's files.
    pub figure: [PathBuf; 2],
}

/// Gathers the sweep in `base` and writes its figures and tables.
pub fn collect(base: &Path, eval_seeds: Option<u64>) -> Result<Collected> {
    let plan = Plan::read(base)?;
    let seeds = eval_seeds.unwrap_or(plan.eval_seeds);
    let runs = gather(base, &plan, seeds)?;
    let ps = penalties(&plan);
    let mut csv = String::from("penalty,finished");
    for (c, _, _) in FIG8 {
        let _ = write!(csv, ",{c},{c}_ci_low,{c}_ci_high");
    }
    csv.push('\n');
    let mut md = String::from(
        "| penalty | finished seeds | TPR (%) | accuracy (%) | FPR (%) |\n|---:|---:|---:|---:|---:|\n",
    );
    let mut series: Vec<mdqn_plot::Series> = FIG8
        .iter()
        .map(|(_, legend, _)| mdqn_plot::Series {
            name: (*legend).into(),
            points: Vec::new(),
        })
        .collect();
    let mut bands = vec![Vec::new(); FIG8.len()];
    println!("Fig. 8 over the finished seeds (mean ± 95 % confidence interval):");
    for &p in &ps {
        let evals = finished_at(&runs, p);
        let _ = write!(csv, "{p},{}", evals.len());
        let _ = write!(md, "| {p} | {} |", evals.len());
        let mut line = format!("  penalty {p:>5}: {}", n_seeds(evals.len()));
        for (k, (c, _, f)) in FIG8.iter().enumerate() {
            let v: Vec<f64> = evals.iter().map(|e| f(&e.fused)).collect();
            let (m, h) = mean_ci(&v);
            if evals.is_empty() {
                csv.push_str(",,,");
                md.push_str(" – |");
                continue;
            }
            let _ = write!(csv, ",{m:.4},{:.4},{:.4}", m - h, m + h);
            let _ = write!(md, " {:.1} ± {:.1} |", 100.0 * m, 100.0 * h);
            let _ = write!(line, ", {c} {:.1} ± {:.1}%", 100.0 * m, 100.0 * h);
            series[k].points.push((p, m));
            bands[k].push((p, m - h, m + h));
        }
        csv.push('\n');
        md.push('\n');
        println!("{line}");
    }
    let csv_path = base.join("sweep.csv");
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    let mut runs_csv = String::from("penalty,seed,dir,state,reason,tpr,accuracy,fpr\n");
    let mut problems = Vec::new();
    for r in &runs {
        let (state, reason) = match &r.state {
            State::Finished => ("finished", String::new()),
            State::Unfinished(w) => ("unfinished", w.clone()),
            State::Missing(w) => ("missing", w.clone()),
        };
        let figs = r.eval.as_ref().map_or(",,".into(), |e| {
            format!(
                "{:.4},{:.4},{:.4}",
                e.fused.true_positive_rate, e.fused.accuracy, e.fused.false_positive_rate
            )
        });
        let _ = writeln!(
            runs_csv,
            "{},{},{},{state},\"{}\",{figs}",
            r.agent.penalty,
            r.agent.seed,
            r.agent.dir,
            reason.replace('"', "'")
        );
        if r.state != State::Finished {
            problems.push(format!("{} ({state}): {reason}", r.agent.dir));
        }
    }
    let runs_path = base.join("sweep_runs.csv");
    std::fs::write(&runs_path, runs_csv)
        .with_context(|| format!("writing {}", runs_path.display()))?;
    let finished = runs.iter().filter(|r| r.state == State::Finished).count();
    println!(
        "{finished} of {} runs finished (the means are over those)",
        runs.len()
    );
    for p in &problems {
        println!("  {p}");
    }
    let figure = if series.iter().all(|s| s.points.is_empty()) {
        anyhow::bail!(
            "no run of {} has finished: nothing to plot yet",
            base.display()
        );
    } else {
        let chart = mdqn_plot::IntervalChart {
            chart: mdqn_plot::LineChart {
                title: format!(
                    "Effect of the failure penalty (Fig. 8), mean and 95 % CI over {}",
                    n_seeds(plan.runs.len() / ps.len().max(1))
                ),
                x_label: "penalty on a failed handshake".into(),
                y_label: "rate (%)".into(),
                y_range: (0.0, 1.0),
                percent: true,
                series,
                references: Vec::new(),
            },
            intervals: bands,
        };
        mdqn_plot::write(&chart, base, "sweep")?
    };
    println!(
        "wrote {}, {}, {} and {}",
        csv_path.display(),
        runs_path.display(),
        figure[0].display(),
        figure[1].display()
    );
    let mut markdown = md;
    markdown.push_str(&table_i(&runs, &ps));
    if !problems.is_empty() {
        markdown.push_str("\nNot in the means:\n\n");
        for p in &problems {
            let _ = writeln!(markdown, "- {p}");
        }
    }
    Ok(Collected {
        runs,
        markdown,
        figure,
    })
}

/// `mdqn report` of a sweep: its figures and tables on one page, and a link
/// to each run's own report (written where it is missing, without the
/// oracle's rollouts).
/// Each run is judged on `--seeds` held-out and `--validation-seeds`
/// validation seeds per scenario of `states` (whose test set is the
/// simulator's).
pub fn sweep_report(
    base: &Path,
    states: &crate::eval::CurveSets,
    out: Option<&Path>,
) -> Result<()> {
    let exe = std::env::current_exe().context("finding the mdqn binary")?;
    let eval_seeds = states.seeds;
    let c = collect(base, Some(eval_seeds))?;
    let out = out.map_or_else(|| base.join("report"), Path::to_path_buf);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    for f in &c.figure {
        let to = out.join(f.file_name().expect("a file"));
        std::fs::copy(f, &to).with_context(|| format!("copying to {}", to.display()))?;
    }
    let mut md = format!("# mdqn sweep {}\n\n", base.display());
    md.push_str("![Fig. 8](sweep.svg)\n\n");
    md.push_str(&c.markdown);
    md.push_str("\n## The runs\n\nTPR, accuracy and FPR of the last episode; then accuracy and FPR (%) of the episode chosen on the validation seeds, and of the episode and grey share of the fusion chosen there together (from each run's report, whose `curve.json` has the rest): choose a penalty by those, not by the test seeds.\n\n| penalty | seed | state | TPR (%) | accuracy (%) | FPR (%) | chosen on validation | with the grey share | report |\n|---:|---:|---|---:|---:|---:|---|---|---|\n");
    for r in &c.runs {
        let dir = base.join(&r.agent.dir);
        let page = dir.join("report/report.md");
        let curve = dir.join("report").join(crate::eval::CURVE_JSON);
        if r.eval.is_some() {
            let latest = crate::eval::episode_checkpoints(&dir)
                .ok()
                .and_then(|v| v.last().map(|(k, _)| *k));
            let sets = crate::eval::CurveSets {
                test: "sim".into(),
                ..states.clone()
            };
            // A page is kept only where its curve.json shows it judged the
            // run's last episode on these states; one made before the run
            // went on, on other states, or with a curve.json that does not
            // say which, is made again. A page without a curve.json (made
            // before there was one, maybe by hand with the oracle's
            // ceiling) keeps its page and gets the file.
            let made = match (page.exists(), read_choices(&curve)) {
                (true, Some(c))
                    if Some(c.last_episode) == latest && c.sets.as_ref() == Some(&sets) =>
                {
                    None
                }
                (true, None) if !curve.exists() => Some(Remake::Curve),
                _ => Some(Remake::Report),
            }
            .map(|r| (r, r.command(&exe, &dir, &sets)));
            if let Some((remake, mut cmd)) = made {
                let command = remake.name();
                let status = cmd
                    .stdout(std::process::Stdio::null())
                    .status()
                    .with_context(|| format!("running mdqn {command} {}", dir.display()))?;
                if !status.success() {
                    tracing::warn!("mdqn {command} {} failed ({status})", dir.display());
                }
            }
        }
        let state = match &r.state {
            State::Finished => "finished".to_string(),
            State::Unfinished(w) => format!("unfinished: {w}"),
            State::Missing(w) => format!("missing: {w}"),
        };
        let figs = r.eval.as_ref().map_or("| – | – | –".into(), |e| {
            format!(
                "| {:.1} | {:.1} | {:.1}",
                100.0 * e.fused.true_positive_rate,
                100.0 * e.fused.accuracy,
                100.0 * e.fused.false_positive_rate
            )
        });
        let choices = validation_choices(&curve);
        let link = if page.exists() {
            format!("[report](../{}/report/report.md)", r.agent.dir)
        } else {
            "–".into()
        };
        let _ = writeln!(
            md,
            "| {} | {} | {state} {figs} | {} | {} | {link} |",
            r.agent.penalty, r.agent.seed, choices[0], choices[1]
        );
    }
    let path = out.join("report.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}

/// What the sweep's report makes again of a run's own report.
#[derive(Clone, Copy)]
enum Remake {
    /// The page and its curve (`mdqn report`).
    Report,
    /// The curve alone, beside the page (`mdqn eval --curve`).
    Curve,
}

impl Remake {
    fn name(self) -> &'static str {
        match self {
            Remake::Report => "report",
            Remake::Curve => "eval --curve",
        }
    }

    /// The command, judging on `sets`' test and validation seeds.
    fn command(
        self,
        exe: &Path,
        dir: &Path,
        sets: &crate::eval::CurveSets,
    ) -> std::process::Command {
        let (seeds, validation) = (sets.seeds.to_string(), sets.validation_seeds.to_string());
        let seeds = ["--seeds", &seeds, "--validation-seeds", &validation];
        let mut cmd = std::process::Command::new(exe);
        match self {
            Remake::Report => cmd.arg("report").arg(dir).args(["--rollouts", "0"]),
            Remake::Curve => cmd
                .arg("eval")
                .arg("--json")
                .arg("--curve")
                .arg(dir)
                .arg("--out")
                .arg(dir.join("report")),
        };
        cmd.args(seeds);
        cmd
    }
}

/// A run's `curve.json` read ([`crate::eval::CurveFile::choices`]); `None`,
/// with a warning naming the file where it is there but unreadable.
fn read_choices(curve: &Path) -> Option<crate::eval::CurveChoices> {
    let bytes = std::fs::read(curve).ok()?;
    let read = serde_json::from_slice::<crate::eval::CurveFile>(&bytes)
        .map_err(|e| e.to_string())
        .and_then(|f| f.choices());
    match read {
        Ok(c) => Some(c),
        Err(e) => {
            tracing::warn!("{}: {e}", curve.display());
            None
        }
    }
}

/// The table cells of a run's choices on validation seeds: the mean's,
/// then with the grey share ("–" where there is none).
fn validation_choices(curve: &Path) -> [String; 2] {
    let cell = |c: Option<crate::eval::ChosenFigures>, share: bool| {
        c.map_or("–".to_string(), |c| {
            format!(
                "{:.1} / {:.1} (episode {}{})",
                100.0 * c.accuracy,
                100.0 * c.false_positive_rate,
                c.episode,
                if share {
                    format!(", share {:.1}", c.gray_share)
                } else {
                    String::new()
                }
            )
        })
    };
    match read_choices(curve) {
        Some(c) => [cell(c.mean, false), cell(c.fitted, true)],
        None => [cell(None, false), cell(None, true)],
    }
}

#[cfg(test)]
mod tests {
    use super::mean_ci;

    #[test]
    fn the_interval_is_students_t_over_the_seeds() {
        let (m, h) = mean_ci(&[0.2, 0.4]);
        assert!((m - 0.3).abs() < 1e-12);
        // s = 0.1414, s/√2 = 0.1, t(1) = 12.706
        assert!((h - 1.2706).abs() < 1e-9, "{h}");
        let (m, h) = mean_ci(&[0.5; 5]);
        assert_eq!((m, h), (0.5, 0.0));
        assert_eq!(mean_ci(&[0.7]), (0.7, 0.0));
    }
}
