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
    assert!(!out.status.success(), "the second train ran: {err}");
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
