//! One `mdqn train` per run directory, and a stopped run says so in its
//! exit code.

use std::time::{Duration, Instant};

mod support;

use support::mdqn;

#[test]
fn a_second_train_on_a_run_is_refused_and_ctrl_c_exits_130() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = |cmd: &mut std::process::Command| {
        cmd.args([
            "train",
            "--episodes",
            "1",
            "--steps",
            "100000",
            "--eval-seeds",
            "0",
            "--run",
        ])
        .arg(&run)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    };
    let mut first = mdqn();
    args(&mut first);
    let first = first.spawn().unwrap();
    let pid = first.id().to_string();
    // Until it holds the lock and is generating.
    let t0 = Instant::now();
    while std::fs::read_to_string(run.join("lock"))
        .unwrap_or_default()
        .trim()
        != pid
    {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the first train never locked the run"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(1500));
    let mut second = mdqn();
    args(&mut second);
    let t1 = Instant::now();
    let out = second.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    // Not bad input: the same command succeeds once the first has ended.
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("in use by process {pid}")), "{err}");
    assert!(
        t1.elapsed() < Duration::from_secs(10),
        "refused only after {:?}",
        t1.elapsed()
    );
    // Ctrl-C: it stops after the step, and says it stopped.
    let kill = std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = first.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(130),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("stopped; run the same command again"),
        "{stdout}"
    );
}

#[test]
fn options_that_would_change_an_existing_run_are_refused_and_extend_adds_days() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let train = |extra: &[&str]| {
        let mut cmd = mdqn();
        cmd.args(["train", "--steps", "3", "--eval-seeds", "0"]);
        for s in [
            "training.minibuffer=4",
            "training.minibatch=2",
            "training.experience_replays=1",
        ] {
            cmd.args(["--set", s]);
        }
        cmd.args(extra).arg("--run").arg(&run).output().unwrap()
    };
    // A robot that cannot be reached: no run is created.
    let out = train(&[
        "--episodes",
        "1",
        "--env",
        "pepper",
        "--url",
        "tcp://127.0.0.1:1",
    ]);
    assert!(!out.status.success());
    assert!(
        !run.join("config.toml").exists(),
        "config.toml written for a run that never started"
    );
    // A scenario the simulator does not have: a usage error naming the
    // setting, no run created.
    let out = train(&["--episodes", "1", "--set", "environment.scenario=nope"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("environment.scenario = \"nope\": use day or a scenario of the catalogue"),
        "{err}"
    );
    assert!(!run.join("config.toml").exists());
    let ok = |out: std::process::Output| {
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        text
    };
    ok(train(&["--episodes", "1"]));
    // The same command again: nothing to do, fine.
    ok(train(&["--episodes", "1"]));
    // Other settings: refused with the difference, nothing changed.
    for (extra, says) in [
        (
            vec!["--episodes", "1", "--seed", "9"],
            "experiment.seed: 1 in the run, 9 asked",
        ),
        (
            vec!["--episodes", "1", "--penalty", "-0.5"],
            "reward.penalty: -1.0 in the run, -0.5 asked",
        ),
        (vec!["--episodes", "2"], "add --extend"),
    ] {
        let out = train(&extra);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(says), "{extra:?}: {err}");
    }
    // An --extend whose run does not open (its latest checkpoint damaged)
    // leaves the experiment as it was: the first command still fits it.
    let latest = run.join("checkpoints/latest.safetensors");
    let (config, good) = (
        std::fs::read(run.join("config.toml")).unwrap(),
        std::fs::read(&latest).unwrap(),
    );
    std::fs::write(&latest, &good[..good.len() / 2]).unwrap();
    let out = train(&["--episodes", "2", "--extend"]);
    let (text, err) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(!out.status.success(), "{text}{err}");
    assert!(err.contains("latest.safetensors"), "{err}");
    assert!(!text.contains("extended"), "{text}");
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config);
    std::fs::write(&latest, &good).unwrap();
    ok(train(&["--episodes", "1"]));
    // A lost record of the experiment is refused, not read as the defaults.
    std::fs::remove_file(run.join("config.toml")).unwrap();
    let out = train(&["--episodes", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("config.toml: is missing, but the run has begun")
            && err.contains("config.toml.recovered: check it and rename it to config.toml"),
        "{err}"
    );
    std::fs::rename(run.join("config.toml.recovered"), run.join("config.toml")).unwrap();
    // --extend adds a day to the finished run.
    let text = ok(train(&["--episodes", "2", "--extend"]));
    assert!(text.contains("extended from 1 to 2 episodes"), "{text}");
    assert_eq!(
        support::dataset_info(&run)["episodes"]
            .as_array()
            .map(|a| a.len()),
        Some(2)
    );
}
