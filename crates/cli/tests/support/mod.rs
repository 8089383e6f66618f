//! What the command-line tests share: running `mdqn` and reading a run.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

/// The `mdqn` binary under test.
pub fn mdqn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mdqn"))
}

/// What a finished process printed: its standard output, then its
/// standard error.
pub fn printed(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Runs it, asserts it succeeded (showing what it printed if not) and
/// returns its standard output.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run mdqn");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "mdqn failed:\n{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// Runs it, asserts it was refused as bad usage (exit 2, showing what it
/// printed if not) and returns its standard error.
pub fn refused(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run mdqn");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(2),
        "mdqn was not refused as bad usage:\n{}{stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    stderr
}

/// `mdqn dataset info --json` of a run's dataset.
pub fn dataset_info(run: &Path) -> serde_json::Value {
    let out = run_ok(
        mdqn()
            .args(["dataset", "info", "--json"])
            .arg(run.join("dataset.sqlite")),
    );
    serde_json::from_str(&out).unwrap()
}

/// Whether python3 can import `modules` (as `import rclpy, numpy`). Where it
/// cannot, the test skips, saying so, unless the environment variable
/// `require` is set (as CI sets it): then it fails.
pub fn python_has(modules: &str, require: Option<&str>) -> bool {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        if let Some(var) = require {
            assert!(
                std::env::var_os(var).is_none(),
                "{var} is set but python3 cannot import {modules}"
            );
        }
        eprintln!("skipping: python3 cannot import {modules}");
    }
    ok
}

/// The authors' files (`../shared/fixtures/deephri`: their logs and model),
/// or `None` where they are absent: the test then skips, saying so, unless
/// `MDQN_REQUIRE_FIXTURES` is set (as CI sets it), when it fails.
pub fn authors_files() -> Option<std::path::PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/deephri");
    let present = ["action_history.dat", "reward_history.dat", "model_cpu.net"]
        .iter()
        .all(|f| dir.join(f).exists());
    if present {
        return Some(dir);
    }
    assert!(
        std::env::var_os("MDQN_REQUIRE_FIXTURES").is_none(),
        "MDQN_REQUIRE_FIXTURES is set but the authors' files are missing from {}",
        dir.display()
    );
    eprintln!("skipped: the authors' files are not in {}", dir.display());
    None
}

/// The tiny experiment of the run tests: `episodes` days of 8 steps, seed 3,
/// minibuffers of 10 and minibatches of 4, two experience replays, a
/// checkpoint after every minibatch (so that kills land everywhere).
pub fn tiny_experiment(episodes: u64) -> Vec<String> {
    let mut v: Vec<String> = [
        "--episodes",
        &episodes.to_string(),
        "--steps",
        "8",
        "--seed",
        "3",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for s in [
        "training.minibuffer=10",
        "training.minibatch=4",
        "training.experience_replays=2",
        "training.checkpoint_every_minibatches=1",
        "policy.epsilon_steps=6",
    ] {
        v.push("--set".into());
        v.push(s.into());
    }
    v
}
