//! `mdqn eval`: Table I of a checkpoint on a held-out test set, the
//! reward-optimal ceiling beside it (`--oracle`), and a run's accuracy over
//! its episodes (Fig. 4) with the checkpoint chosen on validation seeds.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mdqn_frames::{DepthRange, Preprocessor};
use mdqn_learn::eval::{self, Baselines, Decisions, Evaluation, Fitted, TestState};
use mdqn_learn::oracle::{Discount, Oracle, OracleConfig, Relevant};
use mdqn_learn::{CheckpointSettings, ExperimentConfig, RunDir};
use mdqn_model::checkpoint;
use mdqn_model::fusion::Normalisation;
use mdqn_sim::Simulator;

/// Options of `mdqn eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Checkpoint to evaluate.
    #[arg(long, required_unless_present_any = ["curve", "oracle"])]
    checkpoint: Option<PathBuf>,
    /// Evaluate every episode's checkpoint of a run (the paper's Fig. 4).
    #[arg(long, conflicts_with = "oracle")]
    curve: Option<PathBuf>,
    /// Where `--curve` writes curve.csv, curve.svg, curve.png and curve.json (default:
    /// the run directory).
    #[arg(long, requires = "curve")]
    out: Option<PathBuf>,
    /// The states to judge on.
    #[command(flatten)]
    states: CurveSets,
    /// Fusion normalisation (default: the one the checkpoint's run acted
    /// with).
    #[arg(long)]
    fusion: Option<Normalisation>,
    /// The grey stream's share of the fused values, 0 to 1 (0.5, the
    /// default: the mean of the two; 0: depth alone). `--curve` also fits
    /// one to each checkpoint on the validation seeds.
    #[arg(long, requires = "checkpoint", conflicts_with = "curve", value_parser = share)]
    gray_share: Option<f32>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// The reward-optimal ceiling, with or without a checkpoint.
    #[arg(long)]
    oracle: bool,
    /// How the oracle estimates values.
    #[command(flatten)]
    rollouts: RolloutArgs,
    /// Experiment file whose reward and γ the oracle uses (default: the
    /// checkpoint's run's `config.toml`, else the paper's protocol).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Any other setting for the oracle, as section.key=value (repeatable),
    /// e.g. reward.cost_look=0.01.
    #[arg(long = "set")]
    sets: Vec<String>,
}

/// A share of the fusion, 0 to 1.
fn share(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(w) if (0.0..=1.0).contains(&w) => Ok(w),
        _ => Err(format!("{s:?} is not a share from 0 to 1")),
    }
}

/// How the oracle estimates values (`mdqn eval --oracle`, `mdqn report`).
#[derive(Args)]
pub struct RolloutArgs {
    /// Rollouts per state and first action (`report`: 0 skips the oracle).
    #[arg(long, default_value_t = 64)]
    rollouts: u64,
    /// Steps of each rollout, the first action's included.
    #[arg(long, default_value_t = 25, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    horizon: usize,
    /// How later rewards count: per-step (γ^step, the paper's) or
    /// per-second (γ per second of the robot's time, a semi-MDP).
    #[arg(long, default_value = "per-step")]
    discount: Discount,
}

impl RolloutArgs {
    /// The oracle for the reward and γ of `cfg`; `None` for no rollouts.
    pub fn oracle(&self, cfg: &ExperimentConfig) -> Result<Option<OracleConfig>> {
        if self.rollouts == 0 {
            return Ok(None);
        }
        // The setting's decimal value, not its f32 widened (0.99, not 0.9900000095).
        let gamma: f64 = cfg.training.gamma.to_string().parse()?;
        Ok(Some(OracleConfig {
            rollouts: self.rollouts,
            horizon: self.horizon,
            discount: self.discount,
            ..OracleConfig::new(cfg.reward_rule(), gamma)
        }))
    }
}

/// The test set `test` names: `sim`, or the path of a judged dataset,
/// its states preprocessed with `depth` (the networks' own: a checkpoint's
/// recorded preprocessing, or its run's).
pub fn test_set(test: &str, seeds: u64, depth: &DepthRange) -> Result<Vec<TestState>> {
    if let Some(base) = simulator_seeds(test) {
        return Ok(eval::simulator_set(base, seeds, depth)?);
    }
    let path = Path::new(test);
    if !path.exists() {
        refuse!("test set {test:?}: use `sim`, `validation` or the path of a judged dataset");
    }
    let ds = mdqn_data::Dataset::open_read_only(path)?;
    let (set, skipped) = eval::dataset_test_set(&ds, depth)?;
    if set.is_empty() {
        refuse!(
            "{test}: no state there is judged{}; judge some with `mdqn dataset sheet` and \
             `mdqn dataset judge`, or `mdqn judge serve`",
            if skipped > 0 {
                format!(" so that one action has half the judges ({skipped} states judged)")
            } else {
                String::new()
            }
        );
    }
    println!(
        "test set {test}: {} judged states{}",
        set.len(),
        if skipped > 0 {
            format!(" ({skipped} left out: no action that half the judges accept)")
        } else {
            String::new()
        }
    );
    Ok(set)
}

/// The first seed of the simulator set `test` names: `sim` (the held-out
/// test seeds) or `validation` (the seeds settings are chosen on); `None`
/// for a dataset.
fn simulator_seeds(test: &str) -> Option<u64> {
    match test {
        "sim" => Some(eval::TEST_SEED_BASE),
        "validation" => Some(eval::VALIDATION_SEED_BASE),
        _ => None,
    }
}

/// The simulator set `test` names with the simulator in each state (for
/// the oracle).
pub fn test_set_with_worlds(
    test: &str,
    seeds: u64,
    depth: &DepthRange,
) -> Result<(Vec<TestState>, Vec<Simulator>)> {
    let Some(base) = simulator_seeds(test) else {
        refuse!("--oracle rolls out the simulator's worlds: use it with --test sim or validation");
    };
    Ok(eval::simulator_set_with_worlds(base, seeds, depth)?)
}

/// The validation set of `seeds` seeds per scenario (`None` for 0).
pub fn validation_set(seeds: u64, depth: &DepthRange) -> Result<Option<Vec<TestState>>> {
    if seeds == 0 {
        return Ok(None);
    }
    Ok(Some(eval::simulator_validation_set(seeds, depth)?))
}

/// Warns where the test set is the validation set itself: what is chosen
/// on validation is then judged on the states it was chosen on.
pub fn warn_if_chosen_on_test(test: &str, validated: bool) {
    if validated && simulator_seeds(test) == Some(eval::VALIDATION_SEED_BASE) {
        tracing::warn!(
            "the test set is the validation seeds: the episode and share chosen there \
             are judged on the states they were chosen on (--validation-seeds 0 for none)"
        );
    }
}

/// What the validation set is, in words.
pub fn validation_words(seeds: u64, states: usize) -> String {
    let first = eval::VALIDATION_SEED_BASE;
    let seeds = match seeds {
        1 => format!("seed {first}"),
        n => format!("seeds {first}–{}", first + n - 1),
    };
    format!("{states} states: the scenario catalogue on {seeds}, which are neither test nor training seeds")
}

/// Rolls out every state, with a progress bar.
pub fn measure_oracle(set: &[TestState], worlds: &[Simulator], cfg: &OracleConfig) -> Oracle {
    let bar = ProgressBar::new(set.len() as u64).with_style(
        ProgressStyle::with_template("oracle {bar:30} {pos}/{len} states {elapsed}<{eta}")
            .expect("template"),
    );
    let o = Oracle::measure(set, worlds, cfg, &bar);
    bar.finish_and_clear();
    o
}

/// A checkpoint's model, deciding in the precision its run acted in, and
/// what it records of its preprocessing and fusion.
pub(crate) fn load_acting(path: &Path) -> Result<(mdqn_model::Mdqn, CheckpointSettings)> {
    let loaded = checkpoint::load(path)?;
    let settings = CheckpointSettings::of(&loaded.metadata)
        .map_err(|e| crate::Usage(format!("{}: {e}", path.display())))?;
    let mut m = loaded.model;
    m.set_precision(settings.precision);
    Ok((m, settings))
}

/// The preprocessing and fusion a run's networks were trained and acted
/// with: its recorded experiment, else its last checkpoint's metadata.
pub fn run_settings(run: &Path) -> Result<(Preprocessor, Normalisation)> {
    let config = RunDir::new(run).config();
    if config.exists() {
        let cfg = ExperimentConfig::from_recorded_file(&config)?;
        return Ok((cfg.preprocessor(), cfg.fusion()));
    }
    let (_, last) = episode_checkpoints(run)?
        .pop()
        .expect("episode_checkpoints is never empty");
    let (_, s) = load_acting(&last)?;
    Ok((s.preprocessor, s.fusion))
}

/// Refuses a checkpoint whose recorded preprocessing is not the one the
/// test states were made with.
fn same_preprocessing(path: &Path, recorded: &Preprocessor, set: &Preprocessor) -> Result<()> {
    if recorded != set {
        refuse!(
            "{}: its networks were trained on states preprocessed as {}, but the test states were made as {}; evaluate each run's checkpoints on their own",
            path.display(),
            recorded.to_note(),
            set.to_note()
        );
    }
    Ok(())
}

impl EvalArgs {
    /// The experiment whose reward and γ the oracle uses, and where it came from.
    fn experiment(&self) -> Result<(ExperimentConfig, String)> {
        let run = self.checkpoint.as_deref().and_then(RunDir::of_checkpoint);
        let (mut cfg, mut what) = match (&self.config, run) {
            (Some(p), _) => (ExperimentConfig::from_file(p)?, p.display().to_string()),
            (None, Some(run)) => (
                ExperimentConfig::from_recorded_file(&run.config())?,
                run.config().display().to_string(),
            ),
            (None, None) => (ExperimentConfig::default(), "the paper's protocol".into()),
        };
        // (Checked together: one setting may only fit beside another.)
        cfg.set_all(&self.sets).map_err(crate::Usage)?;
        for s in &self.sets {
            what += &format!(", {s}");
        }
        Ok((cfg, what))
    }
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let set_name = &args.states.test;
    if let Some(run) = &args.curve {
        let (pre, fusion) = run_settings(run)?;
        let fusion = args.fusion.unwrap_or(fusion);
        let set = test_set(set_name, args.states.seeds, &pre.depth)?;
        let validation = validation_set(args.states.validation_seeds, &pre.depth)?;
        warn_if_chosen_on_test(set_name, validation.is_some());
        let out = args.out.as_deref().unwrap_or(run);
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let sets = &args.states;
        let blind = Baselines::of(&set);
        let judged = (sets, &set[..], validation.as_deref(), &blind);
        let points = curve(run, out, &pre, judged, fusion)?;
        if args.json {
            println!(
                "{}",
                serde_json::to_string_pretty(&CurveFile::new(run, (sets, &blind), &points))?
            );
            return Ok(());
        }
        let last = points.last().expect("curve has a checkpoint");
        println!("Table I of the last episode ({}):", last.episode);
        print!("{}", eval::table(&last.test));
        println!("{}", blind.text());
        if let (Some(v), Some(c)) = (&validation, chosen(&points)) {
            println!(
                "Table I of the checkpoint chosen on validation seeds (episode {}; validation MDQN accuracy {:.1} % on {}):",
                c.episode,
                100.0 * c.validation().expect("validated").fused.accuracy,
                validation_words(args.states.validation_seeds, v.len())
            );
            print!("{}", eval::table(&c.test));
        }
        if let (Some(v), Some(c)) = (&validation, chosen_fitted(&points)) {
            let f = c.fitted.as_ref().expect("fitted");
            println!(
                "Table I of the checkpoint and grey share of the fusion chosen on validation seeds (episode {}, grey share {:.1}; validation MDQN accuracy {:.1} % on {}):",
                c.episode,
                f.gray_share,
                100.0 * f.validation.fused.accuracy,
                validation_words(args.states.validation_seeds, v.len())
            );
            print!("{}", eval::table(&f.test));
        }
        return Ok(());
    }
    // The checkpoint first: the test states are made with its preprocessing.
    let acting = match &args.checkpoint {
        Some(path) => Some(load_acting(path)?),
        None => None,
    };
    let pre = match &acting {
        Some((_, s)) => s.preprocessor,
        None => match &args.config {
            Some(p) => ExperimentConfig::from_file(p)?.preprocessor(),
            None => Preprocessor::default(),
        },
    };
    let (set, oracle) = if args.oracle {
        let (cfg, from) = args.experiment()?;
        let ocfg = args
            .rollouts
            .oracle(&cfg)?
            .ok_or_else(|| crate::Usage("--oracle needs --rollouts of 1 or more".into()))?;
        if !args.json {
            println!("oracle's reward and γ from {from}");
        }
        let (set, worlds) = test_set_with_worlds(set_name, args.states.seeds, &pre.depth)?;
        let o = measure_oracle(&set, &worlds, &ocfg);
        (set, Some(o))
    } else {
        (test_set(set_name, args.states.seeds, &pre.depth)?, None)
    };
    let decided = match acting {
        Some((mut m, settings)) => {
            let fusion = args.fusion.unwrap_or(settings.fusion);
            if !args.json {
                println!(
                    "test states preprocessed as the checkpoint records ({} frames of {}², depth {}–{} mm); fusion {fusion}",
                    pre.frames, pre.side, pre.depth.near_mm, pre.depth.far_mm
                );
            }
            let share = args.gray_share.unwrap_or(eval::MEAN_SHARE);
            if !args.json && share != eval::MEAN_SHARE {
                println!(
                    "fused with the grey stream's share {share:.2} (depth's {:.2})",
                    1.0 - share
                );
            }
            let d = eval::decisions_with(&eval::stream_values(&mut m, &set)?, share, fusion);
            Some((eval::judge(&d, &set), d))
        }
        None => None,
    };
    let relevant = match (&oracle, &decided) {
        (Some(o), Some((_, d))) => Some(Relevant::of(o, d)),
        _ => None,
    };
    if args.json {
        let out = serde_json::json!({
            "evaluation": decided.as_ref().map(|(e, _)| e),
            "gray_share": decided.as_ref().map(|_| args.gray_share.unwrap_or(eval::MEAN_SHARE)),
            "oracle": oracle,
            "decision_relevant": relevant,
            "baselines": Baselines::of(&set),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    if let Some((e, _)) = &decided {
        print!("{}", eval::table(e));
        println!("{}", Baselines::of(&set).text());
    }
    if let Some(o) = &oracle {
        print!("{}", o.text());
    }
    if let Some(r) = &relevant {
        print!("{}", r.text());
    }
    if let Some((e, _)) = &decided {
        print_details(e);
    }
    Ok(())
}

/// A run's episode checkpoints, in order (an error if it has none).
pub fn episode_checkpoints(run: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let dir = RunDir::new(run);
    let v = dir
        .episode_checkpoints()
        .with_context(|| format!("reading {}", dir.checkpoints().display()))?;
    if v.is_empty() {
        refuse!(
            "{} holds no episode checkpoints",
            dir.checkpoints().display()
        );
    }
    Ok(v)
}

/// One episode's checkpoint on the test set and the validation set.
pub struct CurvePoint {
    /// The episode (0: before training).
    pub episode: u64,
    /// Table I's measures on the test set.
    pub test: Evaluation,
    /// Its decisions on the test set (fused, grey, depth).
    pub decisions: Vec<Decisions>,
    /// The fusion with the grey share fitted on the validation set, if one
    /// was given.
    pub fitted: Option<Fitted>,
}

impl CurvePoint {
    /// The mean's measures on the validation set, if one was given.
    pub fn validation(&self) -> Option<&Evaluation> {
        self.fitted.as_ref().map(|f| &f.mean_validation)
    }
}

/// The checkpoint Table I reads when chosen on validation seeds: the
/// trained episode of best validation fusion accuracy, the later on a tie.
pub fn chosen(points: &[CurvePoint]) -> Option<&CurvePoint> {
    best_on_validation(points, |p| Some(p.validation()?.fused.accuracy))
}

/// As [`chosen`], each checkpoint fused with its fitted grey share.
pub fn chosen_fitted(points: &[CurvePoint]) -> Option<&CurvePoint> {
    best_on_validation(points, |p| {
        Some(p.fitted.as_ref()?.validation.fused.accuracy)
    })
}

/// The trained episode of highest `accuracy`, the later on a tie.
fn best_on_validation(
    points: &[CurvePoint],
    accuracy: impl Fn(&CurvePoint) -> Option<f64>,
) -> Option<&CurvePoint> {
    let trained = points.iter().filter(|p| p.episode > 0);
    let candidates: Vec<&CurvePoint> = if trained.clone().next().is_some() {
        trained.collect()
    } else {
        points.iter().collect()
    };
    candidates
        .into_iter()
        .filter_map(|p| Some((p, accuracy(p)?)))
        .fold(
            None,
            |best: Option<(&CurvePoint, f64)>, (p, acc)| match best {
                Some((_, b)) if b > acc => best,
                _ => Some((p, acc)),
            },
        )
        .map(|(p, _)| p)
}

/// The states a checkpoint or a curve is judged on: the options of `eval`
/// and `report`, and what `curve.json` records of them.
#[derive(Args, Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CurveSets {
    /// Test set: `sim` (the scenario catalogue with held-out seeds),
    /// `validation` (the same scenarios on the validation seeds, on which
    /// settings are chosen), or a dataset whose states were judged (`mdqn
    /// dataset judge`, or recorded from the simulator with its ground truth).
    #[arg(long, default_value = "sim")]
    pub test: String,
    /// Held-out seeds per scenario.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Validation seeds per scenario, on which a run's checkpoint is chosen
    /// (0: none).
    #[arg(long, default_value_t = 10)]
    pub validation_seeds: u64,
}

/// A run's curve as `curve.json` holds it (and `eval --curve --json`
/// prints it): the states it was judged on, each episode's measures, and
/// the episodes chosen on validation seeds. The file's one schema, written
/// and read.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct CurveFile {
    /// The run directory.
    pub run: PathBuf,
    /// The states it was judged on (`None` in files made before they were
    /// recorded).
    pub sets: Option<CurveSets>,
    /// What robots blind to the frames score on the test set (`None` in
    /// files made before it was recorded).
    pub baselines: Option<Baselines>,
    /// Each episode's checkpoint, in order.
    pub episodes: Vec<CurveEpisode>,
    /// The episode [`chosen`] on validation seeds.
    pub chosen_on_validation: Option<u64>,
    /// The episode [`chosen_fitted`] there, with its grey share.
    pub chosen_with_share_on_validation: Option<u64>,
}

/// One episode of a [`CurveFile`].
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct CurveEpisode {
    /// The episode (0: before training).
    pub episode: u64,
    /// Table I's measures on the test set.
    pub test: Evaluation,
    /// The mean's measures on the validation set.
    pub validation: Option<Evaluation>,
    /// The fusion with the grey share fitted on the validation set.
    pub fitted: Option<Fitted>,
}

impl CurveFile {
    /// The file of a curve judged on `sets`.
    pub fn new(
        run: &Path,
        (sets, baselines): (&CurveSets, &Baselines),
        points: &[CurvePoint],
    ) -> CurveFile {
        CurveFile {
            run: run.to_path_buf(),
            sets: Some(sets.clone()),
            baselines: Some(baselines.clone()),
            episodes: points
                .iter()
                .map(|p| CurveEpisode {
                    episode: p.episode,
                    test: p.test.clone(),
                    validation: p.validation().cloned(),
                    fitted: p.fitted.clone(),
                })
                .collect(),
            chosen_on_validation: chosen(points).map(|p| p.episode),
            chosen_with_share_on_validation: chosen_fitted(points).map(|p| p.episode),
        }
    }

    /// The choices on validation seeds; an error names an episode the file
    /// names but lacks.
    pub fn choices(&self) -> Result<CurveChoices, String> {
        let last = self.episodes.last().ok_or("no episode")?.episode;
        let find = |key: &str, k: Option<u64>| match k {
            None => Ok(None),
            Some(k) => self
                .episodes
                .iter()
                .find(|e| e.episode == k)
                .map(Some)
                .ok_or(format!("{key} names episode {k}, which it lacks")),
        };
        let figures = |episode: u64, gray_share: f64, test: &Evaluation| ChosenFigures {
            episode,
            gray_share,
            accuracy: test.fused.accuracy,
            false_positive_rate: test.fused.false_positive_rate,
        };
        let mean = find("chosen_on_validation", self.chosen_on_validation)?
            .map(|e| figures(e.episode, eval::MEAN_SHARE as f64, &e.test));
        let fitted = match find(
            "chosen_with_share_on_validation",
            self.chosen_with_share_on_validation,
        )? {
            None => None,
            Some(e) => {
                let f = e.fitted.as_ref().ok_or(format!(
                    "chosen_with_share_on_validation names episode {}, which has no fit",
                    e.episode
                ))?;
                Some(figures(e.episode, f.gray_share as f64, &f.test))
            }
        };
        Ok(CurveChoices {
            last_episode: last,
            sets: self.sets.clone(),
            mean,
            fitted,
        })
    }
}

/// The name of the file [`curve`] writes its [`CurveFile`] to.
pub const CURVE_JSON: &str = "curve.json";

/// Test accuracy and FPR of a chosen checkpoint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChosenFigures {
    /// Its episode.
    pub episode: u64,
    /// The grey share of its fusion (the mean's for the mean's choice).
    pub gray_share: f64,
    /// Fused accuracy on the test set.
    pub accuracy: f64,
    /// Fused false positive rate on the test set.
    pub false_positive_rate: f64,
}

/// What a [`CurveFile`] says of the choices on validation seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct CurveChoices {
    /// The last episode the curve covers.
    pub last_episode: u64,
    /// The states it was judged on (`None` in files made before they were
    /// recorded).
    pub sets: Option<CurveSets>,
    /// The test figures of the mean's choice (`None` without validation
    /// seeds).
    pub mean: Option<ChosenFigures>,
    /// Those of the episode and grey share chosen together.
    pub fitted: Option<ChosenFigures>,
}

/// Evaluates every episode's checkpoint of a run on the test set (the
/// paper's Fig. 4) and on the validation set, and writes `curve.csv`,
/// `curve.svg`, `curve.png` and [`CURVE_JSON`] into `out`.
pub fn curve(
    run: &Path,
    out: &Path,
    pre: &Preprocessor,
    (sets, set, validation, baselines): (
        &CurveSets,
        &[TestState],
        Option<&[TestState]>,
        &Baselines,
    ),
    fusion: Normalisation,
) -> Result<Vec<CurvePoint>> {
    let mut points = Vec::new();
    for (k, p) in episode_checkpoints(run)? {
        let (mut m, settings) = load_acting(&p)?;
        same_preprocessing(&p, &settings.preprocessor, pre)?;
        let values = eval::stream_values(&mut m, set)?;
        let decisions = eval::decisions_with(&values, eval::MEAN_SHARE, fusion);
        let test = eval::judge(&decisions, set);
        let fitted = match validation {
            Some(v) => {
                let held = eval::stream_values(&mut m, v)?;
                Some(Fitted::new((&held, v), (&values, set), fusion))
            }
            None => None,
        };
        // Progress on standard error: `eval --curve --json` prints only JSON.
        eprintln!(
            "episode {k:>3}: accuracy MDQN {:.1}%  grey {:.1}%  depth {:.1}%{}",
            100.0 * test.fused.accuracy,
            100.0 * test.gray.accuracy,
            100.0 * test.depth.accuracy,
            fitted.as_ref().map_or(String::new(), |f| format!(
                "  (validation MDQN {:.1}%)",
                100.0 * f.mean_validation.fused.accuracy
            )),
        );
        if let Some(f) = &fitted {
            eprintln!(
                "             grey share {:.1} fitted on validation ({:.1}%): MDQN {:.1}%",
                f.gray_share,
                100.0 * f.validation.fused.accuracy,
                100.0 * f.test.fused.accuracy
            );
        }
        points.push(CurvePoint {
            episode: k,
            test,
            decisions,
            fitted,
        });
    }
    let mut series = vec![("mdqn", "MDQN"), ("grey", "grey"), ("depth", "depth")];
    if validation.is_some() {
        series.push(("validation_mdqn", "MDQN, validation seeds"));
        series.push(("mdqn_fitted_share", "MDQN, fitted shares"));
    }
    // The line to beat: the best robot blind to the frames.
    let (blind, blind_accuracy) = baselines.best();
    let pts: Vec<(f64, Vec<f64>)> = points
        .iter()
        .map(|p| {
            let e = &p.test;
            let mut y = vec![e.fused.accuracy, e.gray.accuracy, e.depth.accuracy];
            y.extend(p.validation().map(|v| v.fused.accuracy));
            y.extend(p.fitted.as_ref().map(|f| f.test.fused.accuracy));
            (p.episode as f64, y)
        })
        .collect();
    let figure = Figure {
        title: "MDQN performance on the test set over episodes (Fig. 4)",
        x: ("episode", "episode"),
        y: "accuracy (%)",
        series,
        references: vec![("blind", format!("always {}", blind.name()), blind_accuracy)],
    };
    figure.write(out, "curve", &pts)?;
    let json = out.join(CURVE_JSON);
    std::fs::write(
        &json,
        serde_json::to_vec_pretty(&CurveFile::new(run, (sets, baselines), &points))?,
    )
    .with_context(|| format!("writing {}", json.display()))?;
    eprintln!("wrote {}", json.display());
    Ok(points)
}

fn print_details(e: &Evaluation) {
    println!("confusion (MDQN; rows: decision W L H S; columns: the decision where appropriate, else the first appropriate action):");
    for (i, row) in e.fused.confusion.iter().enumerate() {
        println!("  {} {:?}", ['W', 'L', 'H', 'S'][i], row);
    }
    println!("decisions of the MDQN by situation (wait, look, wave, handshake):");
    for (reason, d) in eval::situations(&e.fused) {
        println!("  {:>4} {d:?}  {reason}", d.iter().sum::<usize>());
    }
    print!("{}", eval::per_scenario_text(e));
    println!("{}", e.disagreement.text(e.fused.states));
}

/// A figure of series over x, written as `<stem>.csv`, `<stem>.svg` and
/// `<stem>.png`.
pub struct Figure {
    pub title: &'static str,
    /// CSV column name and axis label of x.
    pub x: (&'static str, &'static str),
    /// Axis label of y.
    pub y: &'static str,
    /// CSV column name and legend of each series.
    pub series: Vec<(&'static str, &'static str)>,
    /// CSV column name, legend and height of each horizontal reference line.
    pub references: Vec<(&'static str, String, f64)>,
}

impl Figure {
    /// `pts`: x and each series' value, fractions in [0, 1].
    pub fn write(&self, dir: &Path, stem: &str, pts: &[(f64, Vec<f64>)]) -> Result<()> {
        let mut csv = String::from(self.x.0);
        for (column, _) in &self.series {
            csv += &format!(",{column}");
        }
        for (column, ..) in &self.references {
            csv += &format!(",{column}");
        }
        csv.push('\n');
        for (x, y) in pts {
            assert_eq!(y.len(), self.series.len(), "a value per series");
            csv += &x.to_string();
            for v in y.iter().chain(self.references.iter().map(|r| &r.2)) {
                csv += &format!(",{v:.4}");
            }
            csv.push('\n');
        }
        let csv_path = dir.join(format!("{stem}.csv"));
        std::fs::write(&csv_path, csv)
            .with_context(|| format!("writing {}", csv_path.display()))?;
        let chart = mdqn_plot::LineChart {
            title: self.title.into(),
            x_label: self.x.1.into(),
            y_label: self.y.into(),
            y_range: (0.0, 1.0),
            percent: true,
            series: self
                .series
                .iter()
                .enumerate()
                .map(|(k, (_, legend))| mdqn_plot::Series {
                    name: (*legend).into(),
                    points: pts.iter().map(|p| (p.0, p.1[k])).collect(),
                })
                .collect(),
            references: self
                .references
                .iter()
                .map(|(_, legend, v)| (legend.clone(), *v))
                .collect(),
        };
        let [svg, png] = mdqn_plot::write(&chart, dir, stem)?;
        eprintln!(
            "wrote {}, {} and {}",
            csv_path.display(),
            svg.display(),
            png.display()
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{chosen, chosen_fitted, CurveFile, CurvePoint, CurveSets, Fitted};
    use mdqn_learn::eval::Evaluation;

    fn with_accuracy(accuracy: f64) -> Evaluation {
        let mut e = Evaluation::default();
        e.fused.accuracy = accuracy;
        e
    }

    /// A checkpoint whose mean scores `mean` on validation and whose
    /// fitted share scores `fit` there.
    fn fitted(episode: u64, mean: f64, fit: f64) -> CurvePoint {
        CurvePoint {
            episode,
            test: Evaluation::default(),
            decisions: Vec::new(),
            fitted: Some(Fitted {
                gray_share: 0.2,
                validation: with_accuracy(fit),
                test: Evaluation::default(),
                mean_validation: with_accuracy(mean),
            }),
        }
    }

    fn point(episode: u64, validation: f64) -> CurvePoint {
        fitted(episode, validation, validation)
    }

    #[test]
    fn the_chosen_checkpoint_is_the_best_trained_on_validation_the_later_on_a_tie() {
        let pts = [
            point(0, 0.9),
            point(1, 0.5),
            point(2, 0.7),
            point(3, 0.7),
            point(4, 0.6),
        ];
        assert_eq!(chosen(&pts).map(|p| p.episode), Some(3));
        assert_eq!(chosen(&pts[..1]).map(|p| p.episode), Some(0));
        let unvalidated = CurvePoint {
            fitted: None,
            ..point(5, 0.0)
        };
        assert!(chosen(&[unvalidated]).is_none());
    }

    #[test]
    fn the_curve_json_gives_back_the_choices_it_was_made_from() {
        let mut pts = vec![
            fitted(1, 0.8, 0.81),
            fitted(2, 0.7, 0.9),
            fitted(3, 0.85, 0.88),
        ];
        for (k, p) in pts.iter_mut().enumerate() {
            p.test.fused.accuracy = 0.5 + k as f64 / 10.0;
            p.test.fused.false_positive_rate = 0.2 - k as f64 / 20.0;
            let f = p.fitted.as_mut().unwrap();
            f.test.fused.accuracy = 0.6 + k as f64 / 10.0;
            f.test.fused.false_positive_rate = 0.1 - k as f64 / 50.0;
            f.gray_share = 0.1 * k as f32;
        }
        let sets = CurveSets {
            test: "sim".into(),
            seeds: 4,
            validation_seeds: 2,
        };
        // Through the file's text, as the sweep's report reads it.
        let blind = mdqn_learn::eval::Baselines {
            always: [0.8, 0.1, 0.05, 0.2],
            random: 0.29,
        };
        let text =
            serde_json::to_string(&CurveFile::new("run".as_ref(), (&sets, &blind), &pts)).unwrap();
        let file = |json: &serde_json::Value| -> CurveFile {
            serde_json::from_value(json.clone()).unwrap()
        };
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(json["episodes"][1]["fitted"]["gray_share"], 0.1);
        let read = file(&json).choices().unwrap();
        assert_eq!(read.last_episode, 3);
        assert_eq!(read.sets.as_ref(), Some(&sets));
        let (mean, fit) = (read.mean, read.fitted);
        let near = |a: f64, b: f64| (a - b).abs() < 1e-6;
        let mean = mean.unwrap();
        assert_eq!(mean.episode, 3);
        assert!(
            near(mean.accuracy, 0.7) && near(mean.false_positive_rate, 0.1),
            "{mean:?}"
        );
        assert!(near(mean.gray_share, 0.5));
        let fit = fit.unwrap();
        assert_eq!(fit.episode, 2);
        assert!(
            near(fit.accuracy, 0.7) && near(fit.false_positive_rate, 0.08),
            "{fit:?}"
        );
        assert!(near(fit.gray_share, 0.1), "{fit:?}");
        let mut broken = json.clone();
        broken["chosen_on_validation"] = 9.into();
        assert!(file(&broken).choices().unwrap_err().contains("episode 9"));
        let mut old = json.clone();
        old.as_object_mut().unwrap().remove("sets");
        assert_eq!(file(&json).baselines.as_ref(), Some(&blind));
        old.as_object_mut().unwrap().remove("baselines");
        assert_eq!(file(&old).choices().unwrap().sets, None);
        assert!(serde_json::from_str::<CurveFile>("{\"episodes\": 3}").is_err());
    }

    #[test]
    fn the_fitted_choice_reads_each_checkpoints_fitted_validation_accuracy() {
        let pts = [
            fitted(1, 0.8, 0.81),
            fitted(2, 0.7, 0.9),
            fitted(3, 0.85, 0.9),
        ];
        assert_eq!(chosen(&pts).map(|p| p.episode), Some(3));
        assert_eq!(chosen_fitted(&pts).map(|p| p.episode), Some(3));
        assert_eq!(chosen_fitted(&pts[..2]).map(|p| p.episode), Some(2));
        let unvalidated = CurvePoint {
            fitted: None,
            ..point(1, 0.5)
        };
        assert!(chosen_fitted(&[unvalidated]).is_none());
    }
}
