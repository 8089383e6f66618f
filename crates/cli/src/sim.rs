//! `mdqn sim …`: the simulator's scenarios, as pictures a person can look at.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use mdqn_env::{Action, Environment, GroundTruth, Observation};
use mdqn_frames::{false_colour, frame_path, side_by_side_rgb, write_png, Camera};
use mdqn_sim::{scenario, SimConfig, Simulator};

/// `mdqn sim` subcommands.
#[derive(Subcommand)]
pub enum SimCommand {
    /// List the scenario catalogue.
    List,
    /// Render a scenario's steps as PNG frames, false-coloured depth, an
    /// animated image of each eight-frame state, and the ground truth.
    Render {
        /// Scenario name (see `mdqn sim list`), or `day` for an ordinary day.
        #[arg(long)]
        scenario: String,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Directory to write into.
        #[arg(long)]
        out: PathBuf,
        /// Steps to render (default: the scenario's length; 6 for a day).
        #[arg(long)]
        steps: Option<usize>,
        /// Behaviour file (default: the built-in one).
        #[arg(long)]
        behaviour: Option<PathBuf>,
    },
    /// Serve the simulator as a robot: `--ros2` joins a ROS 2 graph,
    /// publishes its cameras (/camera/image_raw mono8, /camera/depth/image_raw
    /// 16UC1) and touch sensor (/touch, std_msgs/Float32), and obeys the
    /// decisions on /mdqn/action (`mdqn train --env ros2` against it).
    Serve {
        /// Join a ROS 2 graph (the only transport so far).
        #[arg(long)]
        ros2: bool,
        /// ROS 2 domain.
        #[arg(long, default_value_t = 0)]
        domain: u16,
        /// Scenario name, or `day`.
        #[arg(long, default_value = "day")]
        scenario: String,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Time between the frames of a step, ms (a 10 fps camera: 100).
        #[arg(long, default_value_t = 100)]
        frame_interval_ms: u64,
        /// Stop after this many actions (default: serve until Ctrl-C).
        #[arg(long)]
        actions: Option<u64>,
    },
    /// Set the simulator's people beside the authors' real logs: handshake
    /// success under a uniform random policy, success right after a wave,
    /// a look and a wait, and the length of a step.
    Calibrate {
        /// Simulated days of the random policy.
        #[arg(long, default_value_t = 30)]
        days: u64,
        /// Steps a day.
        #[arg(long, default_value_t = 1000)]
        steps: usize,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Behaviour file (default: the built-in one).
        #[arg(long)]
        behaviour: Option<PathBuf>,
        /// The authors' logs (`action_history.dat`, `reward_history.dat`).
        #[arg(long, default_value = "../shared/fixtures/deephri")]
        logs: PathBuf,
    },
    /// Time simulator steps (eight grey and eight depth frames each).
    Bench {
        /// Steps to time.
        #[arg(long, default_value_t = 200)]
        steps: usize,
    },
}

/// A simulator for a scenario name (`day` for ordinary days).
pub fn simulator(
    scenario: &str,
    seed: u64,
    behaviour: Option<&Path>,
    steps_per_episode: usize,
) -> Result<Simulator> {
    let behaviour = match behaviour {
        Some(p) => mdqn_sim::Behaviour::from_file(p)?,
        None => mdqn_sim::Behaviour::default(),
    };
    let cfg = SimConfig {
        behaviour,
        steps_per_episode,
        scenario: (scenario != "day").then(|| scenario.to_string()),
        seed,
    };
    Ok(Simulator::new(cfg)?)
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Serve {
            ros2,
            domain,
            scenario,
            seed,
            frame_interval_ms,
            actions,
        } => {
            if !ros2 {
                refuse!("say how to serve: --ros2");
            }
            let mut sim = simulator(&scenario, seed, None, 1_000_000)?;
            let topics = mdqn_ros2::Ros2Config {
                domain,
                ..mdqn_ros2::Ros2Config::generic()
            };
            println!(
                "serving the simulator ({scenario}, seed {seed}) on ROS 2 domain {domain}: {} and {} (mono8, 16UC1, 320x240), {} (std_msgs/Float32); obeying {}",
                topics.camera_topic, topics.depth_topic, topics.touch_topic, topics.action_topic
            );
            let stop = mdqn_ros2::serve::stop_flag();
            {
                let stop = stop.clone();
                let _ = ctrlc::set_handler(move || {
                    stop.store(true, std::sync::atomic::Ordering::SeqCst)
                });
            }
            let cfg = mdqn_ros2::serve::ServeConfig {
                topics,
                frame_interval: std::time::Duration::from_millis(frame_interval_ms),
                idle_repeat: std::time::Duration::from_millis(500),
            };
            let r = mdqn_ros2::serve::serve(&mut sim, &cfg, &stop, actions)?;
            println!("served {} actions, {} images", r.actions, r.images);
            Ok(())
        }
        SimCommand::List => {
            println!(
                "{:<20} {:<28} {:<12} {:>5}  what happens",
                "scenario", "paper", "place", "steps"
            );
            for s in scenario::CATALOGUE {
                println!(
                    "{:<20} {:<28} {:<12} {:>5}  {}",
                    s.name,
                    s.paper,
                    s.place.name(),
                    s.steps,
                    s.description
                );
            }
            println!("{:<20} {:<28} {:<12} {:>5}  an ordinary day: people arrive, pass, work, approach (the training default)", "day", "§V.D", "any", 2000);
            Ok(())
        }
        SimCommand::Render {
            scenario,
            seed,
            out,
            steps,
            behaviour,
        } => render(&scenario, seed, &out, steps, behaviour.as_deref()),
        SimCommand::Bench { steps } => bench(steps),
        SimCommand::Calibrate {
            days,
            steps,
            seed,
            behaviour,
            logs,
        } => calibrate(days, steps, seed, behaviour.as_deref(), &logs),
    }
}

fn write_rgb(path: &Path, w: usize, h: usize, rgb: &[u8]) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header()?;
    wr.write_image_data(rgb)?;
    Ok(())
}

/// The eight frames of a state as an animation: grey left, depth right.
fn write_gif(path: &Path, obs: &Observation) -> Result<()> {
    let (w, h) = (obs.gray[0].width, obs.gray[0].height);
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), (2 * w) as u16, h as u16, &[])?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    for (g, d) in obs.gray.iter().zip(&obs.depth) {
        let rgb = side_by_side_rgb(g, d);
        let mut frame = gif::Frame::from_rgb_speed((2 * w) as u16, h as u16, &rgb, 10);
        frame.delay = 10; // 10 fps
        enc.write_frame(&frame)?;
    }
    Ok(())
}

fn write_state(out: &Path, step: u64, obs: &Observation) -> Result<()> {
    for (i, (g, d)) in obs.gray.iter().zip(&obs.depth).enumerate() {
        write_png(&frame_path(out, Camera::Gray, step, i + 1), g)?;
        write_png(&frame_path(out, Camera::Depth, step, i + 1), d)?;
        write_rgb(
            &out.join(format!("depthvis_{step}_{}.png", i + 1)),
            d.width,
            d.height,
            &false_colour(d),
        )?;
    }
    write_gif(&out.join(format!("state_{step}.gif")), obs)
}

fn render(
    name: &str,
    seed: u64,
    out: &Path,
    steps: Option<usize>,
    behaviour: Option<&Path>,
) -> Result<()> {
    let mut sim = simulator(name, seed, behaviour, steps.unwrap_or(6))?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (obs, truth) = sim.reset(0)?;
    let info = sim.info();
    let n = steps.unwrap_or_else(|| scenario::find(name).map_or(6, |s| s.steps));
    let mut log = Vec::new();
    let mut record = |step: u64,
                      obs: &Observation,
                      truth: &Option<GroundTruth>,
                      action: Option<Action>,
                      raw: f64|
     -> Result<()> {
        write_state(out, step, obs)?;
        let t = truth.as_ref().expect("the simulator knows");
        log.push(serde_json::json!({
            "step": step,
            "appropriate": t.appropriate.actions().iter().map(|a| a.name()).collect::<Vec<_>>(),
            "letters": t.appropriate.letters(),
            "reason": t.reason,
            "action_before": action.map(|a| a.name()),
            "raw_reward": raw,
        }));
        println!(
            "step {step}: appropriate {:<4} ({}){}",
            t.appropriate.letters(),
            t.reason,
            action
                .map(|a| format!(", after {} (raw reward {raw})", a.name()))
                .unwrap_or_default()
        );
        Ok(())
    };
    record(0, &obs, &truth, None, 0.0)?;
    for step in 1..=n as u64 {
        let action = sim
            .scripted_action()
            .unwrap_or(Action::ALL[(step as usize - 1) % 4]);
        let o = sim.step(action)?;
        record(step, &o.observation, &o.truth, Some(action), o.raw_reward)?;
        if o.episode_end {
            break;
        }
    }
    let meta = serde_json::json!({"scenario": name, "seed": seed, "place": info.place, "time_of_day": info.started_at, "steps": log});
    let p = out.join("truth.json");
    std::fs::File::create(&p)?.write_all(serde_json::to_string_pretty(&meta)?.as_bytes())?;
    println!("wrote {} (image_/depth_<step>_<i>.png raw, depthvis_ false colour, state_<step>.gif, truth.json)", out.display());
    Ok(())
}

fn bench(steps: usize) -> Result<()> {
    // One core, as the figure is defined.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| -> Result<()> {
        let mut sim = simulator("day", 3, None, steps + 10)?;
        sim.reset(0)?;
        let pre = mdqn_frames::Preprocessor::new(Default::default());
        let (mut stepping, mut judging, mut preprocessing) = (0.0, 0.0, 0.0);
        for i in 0..steps {
            let t = Instant::now();
            let o = sim.step(Action::ALL[i % 4])?;
            stepping += t.elapsed().as_secs_f64();
            // The step judged its state already; again, to time the judge.
            let t = Instant::now();
            std::hint::black_box(sim.truth());
            judging += t.elapsed().as_secs_f64();
            let t = Instant::now();
            for frames in [&o.observation.gray, &o.observation.depth] {
                std::hint::black_box(pre.state_u8(frames));
            }
            preprocessing += t.elapsed().as_secs_f64();
        }
        let ms = |s: f64| 1e3 * s / steps as f64;
        println!(
            "sim step (8 grey + 8 depth frames, 320x240, one core): {:.2} ms, of which the judge {:.2} ms",
            ms(stepping),
            ms(judging)
        );
        println!(
            "preprocessing both cameras' eight frames ({:?} build): {:.2} ms",
            mdqn_frames::VectorBuild::detected(),
            ms(preprocessing)
        );
        println!("sim day of 2000 steps: {:.1} s", stepping / steps as f64 * 2000.0);
        Ok(())
    })
}

/// The real experiment's step: four hours gave about 2010 steps
/// (`../shared/reference/original-system.md`).
const REAL_STEP_SECONDS: f64 = 4.0 * 3600.0 / 2010.0;

/// The real logs' first days followed a fixed cycle (wait, look, wave,
/// handshake), so success after an action is counted from this day on.
const REAL_FREE_FROM_DAY: usize = 5;

fn calibrate(
    days: u64,
    steps: usize,
    seed: u64,
    behaviour: Option<&Path>,
    logs: &Path,
) -> Result<()> {
    use mdqn_data::logs::HandshakeFigures;
    use rand::{Rng, SeedableRng};
    let threshold = mdqn_data::RewardRule::default().threshold;
    let real = {
        let path = |name: &str| {
            mdqn_data::deephri::history_file(logs, name)
                .with_context(|| format!("the authors' logs in {} (--logs DIR)", logs.display()))
        };
        let actions = mdqn_data::deephri::read_history(&path("action_history.dat")?)?;
        let rewards = mdqn_data::deephri::read_history(&path("reward_history.dat")?)?;
        let (mut all, mut free) = (HandshakeFigures::default(), HandshakeFigures::default());
        for (day, (a, r)) in actions.iter().zip(&rewards).enumerate() {
            let a: Vec<usize> = a.iter().map(|&x| (x as usize).saturating_sub(1)).collect();
            all.add_day(&a, r, threshold);
            if day + 1 >= REAL_FREE_FROM_DAY {
                free.add_day(&a, r, threshold);
            }
        }
        (all, free)
    };
    let mut sim = simulator("day", seed, behaviour, steps)?;
    let bar = indicatif::ProgressBar::new(days * steps as u64);
    let mut figures = HandshakeFigures::default();
    let mut seconds = 0.0;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // The handshakes by what the judge saw in their states: (its reason,
    // whether it accepts a handshake) → (offered, taken).
    let mut judged: std::collections::BTreeMap<(String, bool), (u64, u64)> = Default::default();
    for day in 0..days {
        sim.reset(day)?;
        let (mut acts, mut raws) = (Vec::with_capacity(steps), Vec::with_capacity(steps));
        for _ in 0..steps {
            let a = Action::from_index(rng.random_range(0..4)).expect("0..4");
            let truth = (a == Action::Handshake).then(|| sim.truth());
            let (raw, secs) = sim.step_unseen(a);
            if let Some(t) = truth {
                let e = judged
                    .entry((t.reason, t.appropriate.contains(Action::Handshake)))
                    .or_default();
                e.0 += 1;
                e.1 += u64::from(raw > threshold);
            }
            acts.push(a.index());
            raws.push(raw);
            seconds += secs;
            bar.inc(1);
        }
        figures.add_day(&acts, &raws, threshold);
    }
    bar.finish_and_clear();
    let (all, free) = real;
    let step = seconds / (days as f64 * steps as f64);
    let row = |what: &str, sim: f64, real: f64, unit: &str| {
        let rel = (sim - real) / real * 100.0;
        println!("{what:<44} {sim:>8.1}{unit} {real:>8.1}{unit}   {rel:+6.1} %");
    };
    println!(
        "simulator: {days} days x {steps} steps of a uniform random policy (seed {seed}); real: {} ({} handshakes; after an action: days {REAL_FREE_FROM_DAY}-14)",
        logs.display(),
        all.handshakes
    );
    println!(
        "{:<44} {:>9} {:>9}   {:>8}",
        "", "simulator", "real", "relative"
    );
    row(
        "handshakes that succeed",
        100.0 * figures.success_rate(),
        100.0 * all.success_rate(),
        " %",
    );
    row(
        &format!("  (real: days {REAL_FREE_FROM_DAY}-14 only)"),
        100.0 * figures.success_rate(),
        100.0 * free.success_rate(),
        " %",
    );
    for (a, name) in [(2, "wave"), (1, "look"), (0, "wait"), (3, "handshake")] {
        row(
            &format!("handshakes that succeed right after a {name}"),
            100.0 * figures.success_after(a),
            100.0 * free.success_after(a),
            " %",
        );
    }
    row("seconds a step", step, REAL_STEP_SECONDS, " s");
    print_judged(&judged);
    Ok(())
}

/// The random policy's handshakes by what the judge saw: where the world
/// rewards a hand the judge would not offer, the reward teaches what
/// Table I counts as wrong.
fn print_judged(judged: &std::collections::BTreeMap<(String, bool), (u64, u64)>) {
    let mut rows: Vec<_> = judged.iter().collect();
    rows.sort_by_key(|(_, &(n, _))| std::cmp::Reverse(n));
    println!("\nhandshakes of the random policy, by what the judge saw in their states");
    println!(
        "{:<60} {:>8} {:>8} {:>8}",
        "the judge's reason", "accepts", "offered", "taken"
    );
    let mut sums = [(0u64, 0u64); 2];
    for ((reason, ok), &(n, taken)) in rows {
        println!(
            "{reason:<60} {:>8} {n:>8} {:>6.1} %",
            if *ok { "yes" } else { "no" },
            100.0 * taken as f64 / n as f64
        );
        let s = &mut sums[usize::from(*ok)];
        s.0 += n;
        s.1 += taken;
    }
    for (ok, (n, taken)) in [(true, sums[1]), (false, sums[0])] {
        println!(
            "taken where the judge {} a handshake: {:.1} % of {n}",
            if ok { "accepts" } else { "rejects" },
            100.0 * taken as f64 / n.max(1) as f64
        );
    }
}
