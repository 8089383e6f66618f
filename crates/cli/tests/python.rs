//! The Python package's tests (`python/tests`, pytest), run against this
//! build's `mdqn` binary, so that `cargo test --workspace` covers them.
//! They need the package installed (`pip install ./python`, README "From
//! Python"); without it they skip, saying so, unless
//! `MDQN_REQUIRE_PYTHON_PKG` is set (as CI sets it): then they fail.

mod support;

use std::path::Path;
use std::process::Command;

#[test]
fn python_package_tests_pass() {
    if !support::python_has(
        "mdqn, gymnasium, pandas, pytest, PIL",
        Some("MDQN_REQUIRE_PYTHON_PKG"),
    ) {
        eprintln!(
            "skipping the Python package's tests: `pip install ./python pytest pillow` first"
        );
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new("python3")
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "python/tests",
        ])
        .current_dir(&root)
        .env("MDQN_BIN", env!("CARGO_BIN_EXE_mdqn"))
        .output()
        .expect("run python3 -m pytest");
    let stdout = String::from_utf8_lossy(&out.stdout);
    // pytest's closing line, as `cargo test -- --nocapture` shows it.
    eprintln!("{}", stdout.lines().last().unwrap_or(""));
    assert!(
        out.status.success(),
        "pytest python/tests failed:\n{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    if std::env::var_os("MDQN_REQUIRE_PYTHON_PKG").is_some() {
        assert!(
            !stdout.contains("skipped"),
            "MDQN_REQUIRE_PYTHON_PKG is set but some Python tests skipped:\n{stdout}"
        );
    }
}
