//! `mdqn dataset info` on the authors' logs: successful handshakes counted
//! as such, rewards on other actions reported as suspect alignment.

mod support;

use support::{mdqn, run_ok};

#[test]
fn the_authors_logs_count_handshakes_and_flag_rewards_on_other_actions() {
    let Some(logs) = support::authors_files() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("logs.sqlite");
    run_ok(
        mdqn()
            .args(["dataset", "import", "--layout", "deephri", "--logs-only"])
            .arg(&logs)
            .arg("--into")
            .arg(&ds),
    );
    let text = run_ok(mdqn().args(["dataset", "info"]).arg(&ds));
    let all = text.lines().find(|l| l.starts_with(" all")).unwrap();
    assert!(all.contains(" 901 "), "{all}");
    assert!(
        text.contains("suspect alignment: 21 steps") && text.contains("day 3: 12, day 4: 9"),
        "{text}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&run_ok(mdqn().args(["dataset", "info", "--json"]).arg(&ds))).unwrap();
    let suspect: i64 = json["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["suspect_rewards"].as_i64().unwrap())
        .sum();
    assert_eq!(suspect, 21);
}

#[test]
fn a_failed_import_leaves_nothing_and_an_existing_dataset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    for f in ["action_history.dat", "reward_history.dat"] {
        std::fs::write(bad.join(f), b"not a torch7 file").unwrap();
    }
    let into = dir.path().join("d.sqlite");
    let import = |src: &std::path::Path| {
        mdqn()
            .args(["dataset", "import", "--layout", "deephri", "--logs-only"])
            .arg(src)
            .arg("--into")
            .arg(&into)
            .output()
            .unwrap()
    };
    let out = import(&bad);
    assert!(!out.status.success());
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n != "bad")
        .collect();
    assert!(left.is_empty(), "a failed import left {left:?}");
    // A retry from good data then works, and a second import is refused.
    let Some(logs) = support::authors_files() else {
        return;
    };
    let out = import(&logs);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info: serde_json::Value = serde_json::from_str(&run_ok(
        mdqn().args(["dataset", "info", "--json"]).arg(&into),
    ))
    .unwrap();
    assert_eq!(info["episodes"].as_array().unwrap().len(), 14);
    let out = import(&logs);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("import into a new file"),
        "{err}"
    );
}
