//! Errors are printed once, on one line, with exit code 2 for bad input (a
//! command line, setting or file that cannot be used) and 1 for a failure
//! of the system.

mod support;

use support::mdqn;

fn fails(args: &[&str]) -> (Option<i32>, String) {
    let out = mdqn().args(args).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn errors_are_said_once_with_an_exit_code_for_their_kind() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run = run.to_str().unwrap();
    // A setting out of its range: usage, and nothing written.
    let (code, err) = fails(&["train", "--set", "training.gamma=nan", "--run", run]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("training.gamma = NaN: use a discount in [0, 1]"),
        "{err}"
    );
    assert!(!std::path::Path::new(run).exists(), "the run was created");
    let (code, err) = fails(&["train", "--episodes", "0", "--run", run]);
    assert_eq!(code, Some(2), "{err}");
    let (code, err) = fails(&["--threads", "100000", "sim", "list"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--threads 100000: use 1 to 1024"), "{err}");
    // A depth range that maps nothing.
    for (near, far) in [("5000", "400"), ("NaN", "4500")] {
        let (code, err) = fails(&[
            "dataset",
            "prepare",
            "absent.sqlite",
            "--depth-near-mm",
            near,
            "--depth-far-mm",
            far,
        ]);
        assert_eq!(code, Some(2), "{err}");
        assert!(err.contains("0 ≤ near < far"), "{err}");
    }
    // A failure: its cause said once, no "Caused by".
    let absent = dir.path().join("absent.safetensors");
    let (code, err) = fails(&[
        "infer",
        "--checkpoint",
        absent.to_str().unwrap(),
        "--state",
        ".",
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    assert!(!err.contains("Caused by"), "{err}");
    // Not a terminal: no colour codes.
    assert!(!err.contains('\u{1b}'), "{err:?}");
}

#[test]
fn files_whose_content_is_wrong_are_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk");
    std::fs::write(&junk, vec![0x5a_u8; 8192]).unwrap();
    let junk = junk.to_str().unwrap();
    // Not a dataset, read and verified.
    for args in [
        vec!["dataset", "info", junk],
        vec!["dataset", "verify", junk],
    ] {
        let (code, err) = fails(&args);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert!(err.contains(junk), "{args:?}: {err}");
        // SQLite's text said once, not again as its code's.
        assert!(!err.contains("Error code"), "{args:?}: {err}");
    }
    // Not a dataset to grade: the fault is the file, not its permission.
    let (code, err) = fails(&["judge", "serve", junk, "--port", "0"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("file is not a database"), "{err}");
    assert!(!err.contains("writable"), "{err}");
    // Not a checkpoint.
    let (code, err) = fails(&["infer", "--checkpoint", junk, "--state", "."]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(junk), "{err}");
    // Shorter than any checkpoint's header.
    let short = dir.path().join("short.safetensors");
    std::fs::write(&short, b"abc").unwrap();
    let (code, err) = fails(&[
        "infer",
        "--checkpoint",
        short.to_str().unwrap(),
        "--state",
        ".",
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("header too small"), "{err}");
    // ... and as a run's latest checkpoint, whose header is read alone.
    let begun = dir.path().join("begun");
    std::fs::create_dir_all(begun.join("checkpoints")).unwrap();
    std::fs::copy(&short, begun.join("checkpoints/latest.safetensors")).unwrap();
    let (code, err) = fails(&["train", "--quick", "--run", begun.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("shorter than a safetensors header"), "{err}");
    // A sweep's plan that is not one, and one run's directory gathered as
    // a sweep.
    let sweep = dir.path().join("sweep");
    std::fs::create_dir(&sweep).unwrap();
    std::fs::write(sweep.join("sweep.json"), "[1, 2]").unwrap();
    let (code, err) = fails(&["sweep", "--collect", sweep.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("is not a sweep's plan"), "{err}");
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    std::fs::write(run.join("config.toml"), "").unwrap();
    let (code, err) = fails(&["sweep", "--collect", run.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("is the directory of one run"), "{err}");
    // ... or swept into, and a sweep's directory trained in as one run.
    let (code, err) = fails(&[
        "sweep",
        "--dry-run",
        "--backend",
        "slurm",
        "--run",
        run.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("is the directory of one run") && err.contains("sweep into another --run"),
        "{err}"
    );
    let (code, err) = fails(&["train", "--quick", "--run", sweep.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("is a sweep's directory"), "{err}");
    assert!(
        !sweep.join("config.toml").exists(),
        "a run was made in the sweep"
    );
    // An experiment that does not parse: where, on one line.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[training]\ngamma = = 3\n").unwrap();
    let (code, err) = fails(&[
        "train",
        "--config",
        bad.to_str().unwrap(),
        "--run",
        dir.path().join("never").to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("bad.toml: line 2, column 9: "), "{err}");
    // Not a Torch7 file.
    let into = dir.path().join("into.safetensors");
    let (code, err) = fails(&[
        "import",
        "torch7",
        junk,
        "--stream",
        "depth",
        "--into",
        into.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(!into.exists(), "a checkpoint was written");
}

#[test]
fn bench_refuses_a_reference_it_cannot_start_before_measuring() {
    // Each refused before any measurement (minutes at the defaults).
    let bench = |extra: &[&str]| {
        let small = ["--batches", "2", "--iters", "1", "--decisions", "1"];
        fails(&[&["bench", "--compare-pytorch"][..], extra, &small].concat())
    };
    let reference = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../bench/pytorch_reference.py"
    );
    let (code, err) = bench(&["--python", "/nonexistent/python", "--reference", reference]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("--python /nonexistent/python: cannot be started"),
        "{err}"
    );
    let (code, err) = bench(&["--reference", "/nonexistent.py"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("--reference /nonexistent.py: no such file"),
        "{err}"
    );
}

#[test]
fn a_damaged_episode_log_is_said_with_its_line_before_the_report_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    support::run_ok(
        mdqn()
            .arg("train")
            .args(support::tiny_experiment(1))
            .args(["--eval-seeds", "0", "--run"])
            .arg(&run),
    );
    let log = run.join("episodes.jsonl");
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str("{\"episode\": 2, \"steps\":\n");
    std::fs::write(&log, text).unwrap();
    let (code, err) = fails(&["report", run.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("episodes.jsonl:2: not an episode's figures"),
        "{err}"
    );
    assert!(!run.join("report").exists(), "the report was begun: {err}");
}
