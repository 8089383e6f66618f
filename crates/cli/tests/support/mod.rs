//! What the command-line tests share: running `mdqn` and reading a run.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

/// The `mdqn` binary under test.
pub fn mdqn() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mdqn"))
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

/// `mdqn dataset info --json` of a run's dataset.
pub fn dataset_info(run: &Path) -> serde_json::Value {
    let out = run_ok(
        mdqn()
            .args(["dataset", "info", "--json"])
            .arg(run.join("dataset.sqlite")),
    );
    serde_json::from_str(&out).unwrap()
}
