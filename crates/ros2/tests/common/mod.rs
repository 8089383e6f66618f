//! Runs a test inside a network namespace of its own, so that no DDS
//! discovery leaves the machine: loopback, and a veth pair whose both ends
//! are inside it, multicast routed on one (RustDDS never uses the loopback
//! interface, see its `network/util.rs`; the pair leads nowhere outside the
//! namespace).
#![allow(dead_code)]

use std::process::Command;

/// True inside the namespace (run the test body); false outside, after
/// running the test again inside one (or skipping where namespaces cannot
/// be made here).
pub fn in_netns(test: &str) -> bool {
    if std::env::var_os("MDQN_IN_NETNS").is_some() {
        return true;
    }
    let exe = std::env::current_exe().unwrap();
    let script = "ip link set lo up && ip link add mdqn0 type veth peer name mdqn1 && ip addr add 10.77.0.1/24 dev mdqn0 && ip link set mdqn1 up && ip link set mdqn0 multicast on && ip link set mdqn0 up && ip route add 224.0.0.0/4 dev mdqn0 && exec \"$0\" --exact \"$1\" --nocapture --test-threads=1";
    let out = Command::new("unshare")
        .args(["-n", "--", "sh", "-c", script])
        .arg(&exe)
        .arg(test)
        .env("MDQN_IN_NETNS", "1")
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let text = String::from_utf8_lossy(&o.stdout);
            assert!(
                text.contains("1 passed"),
                "the test did not run in the namespace:\n{text}"
            );
            eprintln!("{}", String::from_utf8_lossy(&o.stdout));
        }
        Ok(o) if String::from_utf8_lossy(&o.stderr).contains("unshare failed") => {
            let why = String::from_utf8_lossy(&o.stderr).to_string();
            if std::env::var_os("MDQN_REQUIRE_NETNS").is_some() {
                panic!("MDQN_REQUIRE_NETNS is set but no network namespace can be made: {why}");
            }
            eprintln!("skipped: no network namespace can be made here ({why})");
        }
        Ok(o) => panic!(
            "{test} failed in its network namespace:\n{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => {
            if std::env::var_os("MDQN_REQUIRE_NETNS").is_some() {
                panic!("unshare: {e}");
            }
            eprintln!("skipped: unshare is not available ({e})");
        }
    }
    false
}
