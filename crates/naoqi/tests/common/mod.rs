//! A fake NAOqi (tests/fake_naoqi.py) served by the real libqi, with frames
//! rendered by mdqn's simulator. Each test binary uses part of it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use mdqn_frames::Frame;

/// Whether python3 with the `qi` package is here; prints why not.
pub fn have_qi() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import qi"])
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok && std::env::var_os("MDQN_REQUIRE_QI").is_some() {
        panic!("MDQN_REQUIRE_QI is set but python3 cannot import qi (pip install qi==3.1.5)");
    }
    if !ok {
        eprintln!("skipped: python3 with the PyPI package `qi` (pip install qi==3.1.5) is needed for the fake NAOqi");
    }
    ok
}

/// A free port on 127.0.0.1.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The simulator's first observation, written as raw frames for the fake.
pub fn write_frames(dir: &Path) -> (Vec<Frame>, Vec<Frame>) {
    let mut sim = mdqn_sim::Simulator::new(mdqn_sim::SimConfig {
        scenario: Some("standing-in-front".into()),
        ..Default::default()
    })
    .unwrap();
    let (obs, _) = mdqn_env::Environment::reset(&mut sim, 1).unwrap();
    for (i, f) in obs.gray.iter().enumerate() {
        let b: Vec<u8> = f.pixels.iter().map(|&p| p as u8).collect();
        std::fs::write(dir.join(format!("gray_{i}.raw")), b).unwrap();
    }
    for (i, f) in obs.depth.iter().enumerate() {
        let b: Vec<u8> = f.pixels.iter().flat_map(|p| p.to_le_bytes()).collect();
        std::fs::write(dir.join(format!("depth_{i}.raw")), b).unwrap();
    }
    (obs.gray, obs.depth)
}

/// A running fake robot.
pub struct Fake {
    pub child: Child,
    pub port: u16,
    pub log: PathBuf,
}

impl Fake {
    pub fn start(dir: &Path, port: u16, extra: &[&str]) -> Fake {
        // From this crate's tests, or from another crate's that include this.
        let here = Path::new(env!("CARGO_MANIFEST_DIR"));
        let script = [
            here.join("tests/fake_naoqi.py"),
            here.join("../naoqi/tests/fake_naoqi.py"),
        ]
        .into_iter()
        .find(|p| p.exists())
        .expect("tests/fake_naoqi.py of mdqn-naoqi");
        let (log, frames) = (dir.join("log.txt"), dir);
        let mut child = Command::new("python3")
            .arg(&script)
            .arg(port.to_string())
            .arg(frames)
            .arg(&log)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // libqi logs on stdout too: drain it, and wait for "ready".
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { return };
                if line.trim() == "ready" {
                    let _ = tx.send(());
                }
            }
        });
        rx.recv_timeout(std::time::Duration::from_secs(30))
            .expect("the fake NAOqi did not start");
        Fake { child, port, log }
    }

    pub fn url(&self) -> String {
        format!("tcp://127.0.0.1:{}", self.port)
    }

    pub fn calls(&self) -> Vec<String> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .map(str::to_string)
            .collect()
    }
}

impl Drop for Fake {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
