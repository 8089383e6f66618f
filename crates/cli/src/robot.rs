//! `mdqn robot check`: can mdqn drive this robot?

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Subcommand;
use mdqn_learn::ExperimentConfig;

/// Robot commands.
#[derive(Subcommand)]
pub enum RobotCommand {
    /// Connect, list the services mdqn needs, grab one frame of each camera
    /// and say what is missing.
    Check {
        /// NAOqi's address, e.g. tcp://pepper.local:9559 (default: the
        /// experiment file's pepper.url).
        #[arg(long)]
        url: Option<String>,
        /// Experiment file whose [pepper] section to use.
        #[arg(long)]
        config: Option<PathBuf>,
        /// User, where the robot asks (NAOqi 2.9).
        #[arg(long)]
        user: Option<String>,
        /// Password.
        #[arg(long)]
        password: Option<String>,
        /// tcps:// only: the SHA-256 fingerprint the robot's certificate must have.
        #[arg(long)]
        tls_fingerprint: Option<String>,
    },
}

/// Runs a robot command.
pub fn run(cmd: RobotCommand) -> Result<()> {
    let RobotCommand::Check {
        url,
        config,
        user,
        password,
        tls_fingerprint,
    } = cmd;
    let mut cfg = match config {
        Some(p) => ExperimentConfig::from_file(&p)?,
        None => ExperimentConfig::default(),
    };
    if let Some(u) = url {
        cfg.pepper.url = u;
    }
    if let Some(u) = user {
        cfg.pepper.user = u;
    }
    if let Some(p) = password {
        cfg.pepper.password = p;
    }
    if let Some(f) = tls_fingerprint {
        cfg.pepper.tls_fingerprint = f;
    }
    let pc = crate::environment::pepper_config(&cfg)?;
    let r = mdqn_naoqi::pepper::check(&pc)?;
    println!("{}: connected", pc.url);
    for s in &r.present {
        println!("  service {s}: present");
    }
    for s in &r.missing {
        println!("  service {s}: MISSING");
    }
    let frame = |what: &str, f: Option<(usize, usize, u8)>| match f {
        Some((w, h, b)) => println!("  {what} camera: one {w}x{h} {b}-bit frame"),
        None => println!("  {what} camera: NO FRAME"),
    };
    frame("grey (top)", r.gray);
    frame("depth", r.depth);
    for p in &r.problems {
        println!("  problem: {p}");
    }
    let required_missing: Vec<_> = r
        .missing
        .iter()
        .filter(|s| !matches!(s.as_str(), "ALBasicAwareness" | "ALTracker"))
        .collect();
    if !required_missing.is_empty() || r.gray.is_none() || r.depth.is_none() {
        bail!(
            "{}: mdqn cannot run the experiment on this robot (see above)",
            pc.url
        );
    }
    if !r.missing.is_empty() {
        println!("  (without ALBasicAwareness/ALTracker, `look` only moves the head)");
    }
    println!(
        "{}: ready for `mdqn train --env pepper --url {}`",
        pc.url, pc.url
    );
    Ok(())
}
