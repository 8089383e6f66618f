//! The run directory is checked before it is trusted: one process at a
//! time, no dataset made anew under checkpoints that need it, and no
//! setting out of its range.

use mdqn_learn::{ExperimentConfig, Run};

fn small() -> ExperimentConfig {
    let mut c = ExperimentConfig::default();
    c.set_all(&[
        "experiment.episodes=1",
        "experiment.steps_per_episode=3",
        "training.minibuffer=4",
        "training.minibatch=2",
        "training.experience_replays=1",
    ])
    .unwrap();
    c
}

/// The simulator of `cfg`'s experiment: its seed, its days' steps.
fn simulator(cfg: &ExperimentConfig) -> mdqn_sim::Simulator {
    mdqn_sim::Simulator::new(mdqn_sim::SimConfig {
        seed: cfg.experiment.seed,
        steps_per_episode: cfg.experiment.steps_per_episode as usize,
        ..mdqn_sim::SimConfig::default()
    })
    .unwrap()
}

#[test]
fn a_second_process_on_a_run_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let first = Run::open(dir.path(), small()).unwrap().quiet();
    let err = Run::open(dir.path(), small())
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("in use by process") && err.contains(&std::process::id().to_string()),
        "{err}"
    );
    // Released with the run.
    drop(first);
    Run::open(dir.path(), small()).unwrap();
}

#[test]
fn a_missing_dataset_is_not_made_anew_under_existing_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small();
    let mut sim = simulator(&cfg);
    Run::open(dir.path(), cfg.clone())
        .unwrap()
        .quiet()
        .run(&mut sim, &|| false)
        .unwrap();
    for ext in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(dir.path().join(format!("dataset.sqlite{ext}")));
    }
    let err = Run::open(dir.path(), cfg)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("dataset.sqlite")
            && err.contains("is missing")
            && err.contains("Put the dataset back"),
        "{err}"
    );
    assert!(!dir.path().join("dataset.sqlite").exists(), "made anew");
}

#[test]
fn recorded_steps_without_their_latest_checkpoint_are_not_trained_anew() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small();
    cfg.set_all(&["experiment.episodes=2"]).unwrap();
    let mut sim = simulator(&cfg);
    let run = mdqn_learn::RunDir::new(dir.path());
    // Stopped in day 2, after its first step.
    let asked_since_day_1 = std::sync::atomic::AtomicUsize::new(0);
    let stop = || {
        run.episode_checkpoint(1).exists()
            && asked_since_day_1.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= 2
    };
    Run::open(dir.path(), cfg.clone())
        .unwrap()
        .quiet()
        .run(&mut sim, &stop)
        .unwrap();
    let steps = |ds: &mdqn_data::Dataset| -> Vec<(i64, i64)> {
        ds.episodes()
            .unwrap()
            .iter()
            .map(|e| (e.id, e.steps))
            .collect()
    };
    let recorded = steps(&mdqn_data::Dataset::open(&run.dataset()).unwrap());
    assert!(
        recorded.len() == 2 && recorded[0] == (1, 3) && recorded[1].1 < 3,
        "{recorded:?}"
    );
    let first = std::fs::read(run.episode_checkpoint(0)).unwrap();
    std::fs::remove_file(run.latest()).unwrap();
    let err = Run::open(dir.path(), cfg.clone())
        .err()
        .expect("refused")
        .to_string();
    let newest = run.episode_checkpoint(1).display().to_string();
    assert!(
        err.contains("dataset.sqlite")
            && err.contains("episodes 1 to 2")
            && err.contains("latest.safetensors is missing")
            && err.contains(&newest),
        "{err}"
    );
    assert!(!run.latest().exists(), "a new run's checkpoint was written");
    assert_eq!(std::fs::read(run.episode_checkpoint(0)).unwrap(), first);
    assert_eq!(
        steps(&mdqn_data::Dataset::open(&run.dataset()).unwrap()),
        recorded
    );
    // A dataset behind the newest episode's checkpoint (an older backup)
    // is not told to take it.
    let later = run.episode_checkpoint(5);
    std::fs::copy(run.episode_checkpoint(1), &later).unwrap();
    let err = Run::open(dir.path(), cfg.clone())
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("is missing") && !err.contains("or copy"),
        "{err}"
    );
    std::fs::remove_file(&later).unwrap();
    // The way out the error gives goes on from day 2's recorded steps.
    std::fs::copy(run.episode_checkpoint(1), run.latest()).unwrap();
    let mut run_again = Run::open(dir.path(), cfg).unwrap().quiet();
    run_again.run(&mut sim, &|| false).unwrap();
    assert_eq!(steps(run_again.dataset()), [(1, 3), (2, 3)]);
}

#[test]
fn settings_out_of_their_range_are_refused_naming_setting_and_range() {
    for (set, says) in [
        (
            "training.gamma=nan",
            "training.gamma = NaN: use a discount in [0, 1]",
        ),
        ("training.gamma=1.5", "training.gamma = 1.5"),
        // As written, not as the f32 widened (-0.10000000149011612).
        (
            "training.gamma=-0.1",
            "training.gamma = -0.1: use a discount in [0, 1]",
        ),
        (
            "training.learning_rate=inf",
            "training.learning_rate = inf: use a finite rate > 0",
        ),
        ("training.learning_rate=-1", "training.learning_rate = -1"),
        (
            "policy.epsilon_start=2.0",
            "policy.epsilon_start = 2: use a probability in [0, 1]",
        ),
        ("policy.epsilon_end=-0.1", "policy.epsilon_end"),
        (
            "experiment.episodes=0",
            "experiment.episodes = 0: use at least 1",
        ),
        (
            "experiment.steps_per_episode=0",
            "experiment.steps_per_episode = 0",
        ),
        (
            "reward.cost_wave=-0.5",
            "reward.cost_wave = -0.5: use a finite cost ≥ 0",
        ),
        ("reward.cost_look=nan", "reward.cost_look"),
        (
            "reward.penalty=-inf",
            "reward.penalty = -inf: use a finite reward ≤ 0 for a failed handshake",
        ),
        (
            "reward.penalty=3",
            "reward.penalty = 3: use a finite reward ≤ 0",
        ),
        (
            "reward.threshold=-5",
            "reward.threshold = -5: use a finite signal ≥ 0",
        ),
        (
            "reward.success=-2",
            "reward.success = -2: use a finite reward above reward.penalty",
        ),
        (
            "training.minibatch=0",
            "training.minibatch = 0: use at least 1",
        ),
        (
            "memory.depth_far_mm=300",
            "memory.depth_far_mm = 300: use millimetres beyond memory.depth_near_mm (400)",
        ),
        ("memory.depth_near_mm=nan", "memory.depth_near_mm"),
        ("training.rms_epsilon=0", "training.rms_epsilon"),
    ] {
        let mut c = ExperimentConfig::default();
        let before = c.clone();
        let err = c.set(set).expect_err(set);
        assert!(err.contains(says), "{set}: {err}");
        assert_eq!(c, before, "{set}: a refused setting changes nothing");
    }
    // Both ends of the range may move together, in either order.
    let mut c = ExperimentConfig::default();
    c.set_all(&["memory.depth_near_mm=5000", "memory.depth_far_mm=8000"])
        .unwrap();
    // An experiment file is checked the same way.
    let err = ExperimentConfig::from_toml("[training]\ngamma = nan\n").unwrap_err();
    assert!(err.contains("training.gamma"), "{err}");
}

#[test]
fn a_checkpoint_whose_progress_does_not_fit_the_dataset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small();
    cfg.set("experiment.episodes=3").unwrap();
    let mut sim = simulator(&cfg);
    // Stopped during day 2.
    let calls = std::cell::Cell::new(0);
    Run::open(dir.path(), cfg.clone())
        .unwrap()
        .quiet()
        .run(&mut sim, &|| {
            calls.set(calls.get() + 1);
            calls.get() > 6
        })
        .unwrap();
    let latest = dir.path().join("checkpoints/latest.safetensors");
    let l = mdqn_model::checkpoint::load(&latest).unwrap();
    let progress = l.metadata["progress"].clone();
    assert!(progress.contains(r#""episode":2"#), "{progress}");
    // Moved on (a checkpoint of a later moment, or an edit), with a valid checksum.
    for (from, to, says) in [
        (
            r#""episode":2"#,
            r#""episode":3"#,
            "the dataset holds steps of episodes [1",
        ),
        (
            r#""episode":2"#,
            r#""episode":6"#,
            "the experiment has episodes 1 to 3",
        ),
    ] {
        let mut meta = l.metadata.clone();
        meta.insert("progress".into(), progress.replace(from, to));
        mdqn_model::checkpoint::save(&l.model, &latest, &meta).unwrap();
        let err = Run::open(dir.path(), cfg.clone())
            .err()
            .expect(to)
            .to_string();
        assert!(
            err.contains("latest.safetensors") && err.contains(says),
            "{err}"
        );
    }
    // The right one resumes.
    mdqn_model::checkpoint::save(&l.model, &latest, &l.metadata).unwrap();
    Run::open(dir.path(), cfg).unwrap();
}

#[test]
fn a_finished_run_extended_by_a_day_equals_a_run_of_two_days() {
    let base = tempfile::tempdir().unwrap();
    let state = |dir: &std::path::Path| {
        let l = mdqn_model::checkpoint::load(&dir.join("checkpoints/latest.safetensors")).unwrap();
        (
            mdqn_model::checkpoint::tensors_of(&l.model),
            l.model.counters,
        )
    };
    let mut two = small();
    two.set("experiment.episodes=2").unwrap();
    let straight = base.path().join("straight");
    Run::open(&straight, two.clone())
        .unwrap()
        .quiet()
        .run(&mut simulator(&two), &|| false)
        .unwrap();
    let extended = base.path().join("extended");
    Run::open(&extended, small())
        .unwrap()
        .quiet()
        .run(&mut simulator(&two), &|| false)
        .unwrap();
    // As `mdqn train --extend --episodes 2` writes it.
    std::fs::write(extended.join("config.toml"), two.to_toml()).unwrap();
    // Stopped a few steps into its new day, before any checkpoint of it
    // (latest still says episode 1 is done), it goes on from those steps.
    let checks = std::sync::atomic::AtomicUsize::new(0);
    let mut run = Run::open(&extended, small()).unwrap().quiet();
    assert_eq!(run.progress().episode, 2);
    run.run(&mut simulator(&two), &|| {
        checks.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= 3
    })
    .unwrap();
    assert_eq!(run.progress().phase, mdqn_learn::Phase::Generate);
    drop(run);
    let info = mdqn_data::Dataset::open_read_only(&extended.join("dataset.sqlite")).unwrap();
    assert_eq!(info.episodes_with_steps().unwrap(), [1, 2]);
    drop(info);
    let mut run = Run::open(&extended, small()).unwrap().quiet();
    assert_eq!(run.progress().episode, 2);
    run.run(&mut simulator(&two), &|| false).unwrap();
    assert_eq!(run.progress().phase, mdqn_learn::Phase::Done);
    let (a, b) = (state(&straight), state(&extended));
    assert_eq!(a.1, b.1, "counters");
    assert!(a.0 == b.0, "weights differ from the straight run's");
}

#[test]
fn precisions_are_checked_recorded_in_the_run_and_reach_the_model() {
    let mut c = ExperimentConfig::default();
    let err = c.set("training.precision=\"fp16\"").unwrap_err();
    assert!(
        err.contains("unknown variant `fp16`, expected `fp32` or `bf16` in `training.precision`"),
        "{err}"
    );
    let err = c.set("policy.precision=\"half\"").unwrap_err();
    assert!(err.contains("policy.precision"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small();
    cfg.set_all(&["training.precision=\"fp32\"", "policy.precision=\"bf16\""])
        .unwrap();
    let want = mdqn_model::Precisions {
        training: mdqn_model::Precision::Fp32,
        acting: mdqn_model::Precision::Bf16,
    };
    {
        let run = Run::open(dir.path(), cfg).unwrap().quiet();
        assert_eq!(run.model().gray.precision, want);
        assert_eq!(run.model().depth.precision, want);
    }
    let stored = std::fs::read_to_string(dir.path().join("config.toml")).unwrap();
    let stored = ExperimentConfig::from_toml(&stored).unwrap();
    assert_eq!(stored.precisions(), want);
    // Reopened, the run keeps its own.
    let run = Run::open(dir.path(), ExperimentConfig::default())
        .unwrap()
        .quiet();
    assert_eq!(run.model().gray.precision, want);
}

#[test]
fn the_save_hook_brackets_each_write_of_latest_with_its_checksum() {
    use mdqn_learn::learner::Saving;
    use std::sync::{Arc, Mutex};
    let dir = tempfile::tempdir().unwrap();
    let cfg = small();
    let mut sim = simulator(&cfg);
    let calls: Arc<Mutex<Vec<(bool, String)>>> = Arc::default();
    let latest = mdqn_learn::RunDir::new(dir.path()).latest();
    let (seen, path) = (calls.clone(), latest.clone());
    let hook = move |at: Saving<'_>| {
        let on_disk = mdqn_model::checkpoint::recorded_checksum(&path).unwrap();
        let mut seen = seen.lock().unwrap();
        match at {
            Saving::About(sum) => seen.push((false, sum.to_string())),
            Saving::Written(sum) => {
                assert_eq!(on_disk.as_deref(), Some(sum));
                seen.push((true, sum.to_string()));
            }
        }
    };
    Run::open(dir.path(), cfg)
        .unwrap()
        .quiet()
        .on_save(Box::new(hook))
        .run(&mut sim, &|| false)
        .unwrap();
    let calls = calls.lock().unwrap();
    // The phase's start, its minibatches' checkpoints, the episode's end.
    assert!(
        calls.len() >= 4 && calls.len().is_multiple_of(2),
        "{calls:?}"
    );
    for pair in calls.chunks(2) {
        assert!(
            !pair[0].0 && pair[1].0 && pair[0].1 == pair[1].1,
            "{calls:?}"
        );
    }
    let last = mdqn_model::checkpoint::recorded_checksum(&latest).unwrap();
    assert_eq!(last.as_deref(), Some(calls.last().unwrap().1.as_str()));
}

#[test]
fn a_run_whose_recorded_experiment_was_lost_or_damaged_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small();
    Run::open(dir.path(), cfg.clone())
        .unwrap()
        .quiet()
        .run(&mut simulator(&cfg), &|| false)
        .unwrap();
    let config = dir.path().join("config.toml");
    let recovered = dir.path().join("config.toml.recovered");
    let good = std::fs::read_to_string(&config).unwrap();
    let dataset = std::fs::read(dir.path().join("dataset.sqlite")).unwrap();
    let truncated: String = good.lines().take(12).map(|l| format!("{l}\n")).collect();
    for (what, text, says) in [
        ("missing", None, "is missing"),
        ("empty", Some(String::new()), "is not the experiment"),
        ("truncated", Some(truncated), "is not the experiment"),
    ] {
        match &text {
            None => std::fs::remove_file(&config).unwrap(),
            Some(t) => std::fs::write(&config, t).unwrap(),
        }
        // Whatever experiment is asked for (a missing record is made from it).
        let err = Run::open(dir.path(), ExperimentConfig::default())
            .err()
            .unwrap_or_else(|| panic!("{what}: opened"))
            .to_string();
        assert!(
            err.contains(says) && err.contains("config.toml.recovered"),
            "{what}: {err}"
        );
        if what != "missing" {
            assert!(err.contains("in the checkpoint"), "{what}: {err}");
        }
        assert_eq!(
            std::fs::read(dir.path().join("dataset.sqlite")).unwrap(),
            dataset
        );
        assert_eq!(
            ExperimentConfig::from_recorded_file(&recovered).unwrap(),
            ExperimentConfig::from_recorded_toml(&good).unwrap(),
            "{what}"
        );
        // Put back, as the message says, the run opens.
        std::fs::rename(&recovered, &config).unwrap();
        Run::open(dir.path(), ExperimentConfig::default()).unwrap();
    }
    // More episodes (as --extend records them), the robot's address or the
    // durability edited by hand are no disagreement.
    let mut longer = ExperimentConfig::from_recorded_file(&config).unwrap();
    longer
        .set_all(&[
            "experiment.episodes=2",
            "pepper.url=\"tcp://10.0.0.7:9559\"",
            "experiment.durability=\"full\"",
        ])
        .unwrap();
    std::fs::write(&config, longer.to_toml()).unwrap();
    assert_eq!(
        Run::open(dir.path(), ExperimentConfig::default())
            .unwrap()
            .progress()
            .episode,
        2
    );
}

#[test]
fn another_runs_dataset_beside_a_runs_checkpoints_is_refused() {
    let base = tempfile::tempdir().unwrap();
    let (a, b) = (base.path().join("a"), base.path().join("b"));
    let cfg = small();
    for dir in [&a, &b] {
        Run::open(dir, cfg.clone())
            .unwrap()
            .quiet()
            .run(&mut simulator(&cfg), &|| false)
            .unwrap();
    }
    // The same settings, even the same seed: still another run's steps.
    let (mine, theirs) = (a.join("dataset.sqlite"), b.join("dataset.sqlite"));
    let kept = std::fs::read(&mine).unwrap();
    std::fs::copy(&theirs, &mine).unwrap();
    let copied = std::fs::read(&mine).unwrap();
    let err = Run::open(&a, cfg.clone())
        .err()
        .expect("opened")
        .to_string();
    assert!(
        err.contains("holds the steps of another run (run ")
            && err.contains("Put this run's own dataset back"),
        "{err}"
    );
    assert_eq!(std::fs::read(&mine).unwrap(), copied, "changed");
    std::fs::write(&mine, kept).unwrap();
    Run::open(&a, cfg).unwrap();
}
