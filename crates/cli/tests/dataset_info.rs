//! `mdqn dataset info` on the authors' logs: successful handshakes counted
//! as such, rewards on other actions reported as suspect alignment.

mod support;

use support::{mdqn, run_ok};

#[test]
fn the_authors_logs_count_handshakes_and_flag_rewards_on_other_actions() {
    let logs =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/deephri");
    if !logs.join("action_history.dat").exists() {
        assert!(
            std::env::var_os("MDQN_REQUIRE_FIXTURES").is_none(),
            "MDQN_REQUIRE_FIXTURES is set but {} is missing",
            logs.display()
        );
        eprintln!("skipped: the authors' logs are not at {}", logs.display());
        return;
    }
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
