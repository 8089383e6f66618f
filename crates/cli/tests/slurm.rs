//! `mdqn sweep --backend slurm` against a real Slurm: a one-node cluster
//! the test starts itself (munged with a key it makes, slurmctld and
//! slurmd in the foreground, a slurm.conf it writes, all under a temporary
//! directory, on 127.0.0.1 only, run as root as CI runs). A sweep of
//! 2 penalties × 2 seeds is submitted as a job array; one task gets
//! SIGTERM through `scancel --signal=TERM`, requeues itself and resumes to
//! the weights of a run never stopped; then the sweep is collected.
//!
//! Without Slurm (Debian's slurm-wlm and munge) or root it skips, saying
//! so, unless MDQN_REQUIRE_SLURM is set (as CI sets it): then it fails.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod support;

use support::{mdqn, run_ok};

/// Whether the cluster can be started here; false (skip) or a panic (with
/// MDQN_REQUIRE_SLURM) where not.
fn slurm_here() -> bool {
    // (sbatch -V needs a configuration already.)
    let have = |p: &str| {
        Command::new("sh")
            .args(["-c", &format!("command -v {p}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    let missing: Vec<&str> = ["slurmctld", "slurmd", "sbatch", "munged"]
        .into_iter()
        .filter(|p| !have(p))
        .collect();
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    let why = if !missing.is_empty() {
        format!("no {} (Debian: slurm-wlm munge)", missing.join(", "))
    } else if !root {
        "slurmd must run as root to start jobs".to_string()
    } else {
        return true;
    };
    assert!(
        std::env::var_os("MDQN_REQUIRE_SLURM").is_none(),
        "MDQN_REQUIRE_SLURM is set but Slurm cannot run here: {why}"
    );
    eprintln!("skipping: {why}");
    false
}

/// A free TCP port on 127.0.0.1 (free when asked).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A one-node cluster; its daemons stop with it.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<Child>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for d in self.daemons.iter_mut().rev() {
            let _ = d.kill();
            let _ = d.wait();
        }
    }
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let dir = dir.to_path_buf();
        for d in ["munge", "state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        let munge = dir.join("munge");
        let key = munge.join("munge.key");
        let mut bytes = vec![0u8; 1024];
        use std::io::Read;
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut bytes))
            .unwrap();
        std::fs::write(&key, bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o400)).unwrap();
        std::fs::set_permissions(&munge, std::fs::Permissions::from_mode(0o755)).unwrap();
        let socket = munge.join("socket");
        let log = |name: &str| std::fs::File::create(dir.join("log").join(name)).unwrap();
        let mut daemons = vec![Command::new("munged")
            .arg("--foreground")
            .arg("--force")
            .arg(format!("--socket={}", socket.display()))
            .arg(format!("--key-file={}", key.display()))
            .arg(format!(
                "--log-file={}",
                dir.join("log/munged.log").display()
            ))
            .arg(format!("--pid-file={}", munge.join("pid").display()))
            .arg(format!("--seed-file={}", munge.join("seed").display()))
            .stdout(log("munged.out"))
            .stderr(log("munged.err"))
            .spawn()
            .expect("munged")];
        let t0 = Instant::now();
        while !socket.exists() {
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "munged made no socket"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        // Memory: what the machine has, less a margin (a node that claims
        // more than it has is drained).
        let mem_mb = std::fs::read_to_string("/proc/meminfo")
            .unwrap()
            .lines()
            .find(|l| l.starts_with("MemTotal:"))
            .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
            .unwrap()
            / 1024
            * 9
            / 10;
        let d = dir.display();
        let conf = dir.join("slurm.conf");
        std::fs::write(
            &conf,
            format!(
                "ClusterName=mdqntest
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort={ctld}
SlurmdPort={slurmd}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
# A requeued job is held for cred_expire + 1 s (default 120), so that it
# does not start again before the old credential is revoked; lifting the
# hold by hand raced that revocation (the relaunch was refused and the
# task lost), so the test shortens the lifetime instead (it is also a job
# step's credential lifetime, so not below what a loaded launch may take).
AuthInfo=socket={socket},cred_expire=30
CredType=cred/munge
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/log/slurmctld.log
SlurmdLogFile={d}/log/slurmd.log
# No cgroups in a container: Linux process tracking, no task plugin.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
MpiDefault=none
ReturnToService=2
MinJobAge=3600
KillWait=10
NodeName=localhost NodeAddr=127.0.0.1 CPUs=2 RealMemory={mem_mb} State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
",
                ctld = free_port(),
                slurmd = free_port(),
                socket = socket.display(),
            ),
        )
        .unwrap();
        daemons.push(
            Command::new("slurmctld")
                .args(["-D", "-i", "-f"])
                .arg(&conf)
                .stdout(log("slurmctld.out"))
                .stderr(log("slurmctld.err"))
                .spawn()
                .expect("slurmctld"),
        );
        daemons.push(
            Command::new("slurmd")
                .args(["-D", "-N", "localhost", "-f"])
                .arg(&conf)
                .stdout(log("slurmd.out"))
                .stderr(log("slurmd.err"))
                .spawn()
                .expect("slurmd"),
        );
        let cluster = Cluster { dir, conf, daemons };
        let t0 = Instant::now();
        loop {
            let out = cluster
                .cmd("sinfo")
                .args(["-h", "-o", "%T"])
                .output()
                .unwrap();
            let state = String::from_utf8_lossy(&out.stdout).trim().to_string();
            if state == "idle" {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(120),
                "the node is {state:?}, not idle:\n{}",
                cluster.logs()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        cluster
    }

    /// A Slurm command of this cluster.
    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn logs(&self) -> String {
        let mut s = String::new();
        for f in [
            "slurmctld.log",
            "slurmd.log",
            "slurmctld.err",
            "slurmd.err",
            "munged.err",
        ] {
            let text = std::fs::read_to_string(self.dir.join("log").join(f)).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            s += &format!("== {f}\n");
            for l in tail.into_iter().rev() {
                s += l;
                s.push('\n');
            }
        }
        s
    }

    /// Pending and running tasks of a job, as `squeue` lists them.
    fn queued(&self, job: &str) -> Vec<(String, String)> {
        let out = self
            .cmd("squeue")
            .args(["-h", "-r", "-j", job, "-o", "%i %T"])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| {
                let (id, st) = l.split_once(' ')?;
                Some((id.to_string(), st.to_string()))
            })
            .collect()
    }
}

/// The experiment of the test: tiny episodes, enough of them that a SIGTERM
/// after the first finds the task still running.
fn tiny() -> Vec<String> {
    support::tiny_experiment(5)
}

fn attempts(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("attempts.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_sweep_runs_as_a_job_array_and_a_task_stopped_by_sigterm_requeues_and_resumes() {
    if !slurm_here() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&dir.path().join("cluster"));
    let base = dir.path().join("sweep");
    let sweep = |extra: &[&str]| -> Command {
        let mut c = mdqn();
        c.env("SLURM_CONF", &cluster.conf)
            .args([
                "sweep",
                "--backend",
                "slurm",
                "--penalty",
                "0,-1",
                "--seeds",
                "2",
            ])
            .args(["--eval-seeds", "1", "--cpus-per-task", "1", "--time", "20"])
            .args(["--partition", "debug"])
            .args(tiny())
            .arg("--run")
            .arg(&base)
            .args(extra);
        c
    };
    // The script, as it would be submitted.
    let script = run_ok(&mut sweep(&["--dry-run", "--account", "hri"]));
    for line in [
        "#SBATCH --array=0-3",
        "#SBATCH --cpus-per-task=1",
        "#SBATCH --mem=1",
        "#SBATCH --time=20",
        "#SBATCH --requeue",
        "#SBATCH --signal=TERM@120",
        "#SBATCH --partition=debug",
        "#SBATCH --account=hri",
        "scontrol requeue",
        "/penalty_-1/seed_4'",
    ] {
        assert!(script.contains(line), "no {line:?} in\n{script}");
    }
    assert!(
        !base.join("sweep.json").exists(),
        "--dry-run wrote the plan"
    );

    let out = run_ok(&mut sweep(&[]));
    let job = out
        .split_whitespace()
        .nth(3)
        .expect("submitted job array <id>")
        .trim_end_matches(':')
        .to_string();
    assert!(job.parse::<u64>().is_ok(), "{out}");
    // Task 0 (penalty 0, seed 3): SIGTERM once its first episode is done.
    let run0 = base.join("penalty_0/seed_3");
    let t0 = Instant::now();
    while !run0.join("checkpoints/episode_1.safetensors").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "task 0 never finished an episode:\n{:?}\n{}",
            cluster.queued(&job),
            cluster.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let task0 = format!("{job}_0");
    let stopped = || attempts(&run0).iter().any(|a| a["exit"] == 143);
    // One SIGTERM. A task just started may answer "can not be altered now,
    // try again later", and scancel then retries by itself for about 95 s:
    // a retry that outlived the stop signalled the requeued task again. So
    // a scancel still running once the task has stopped is killed, and a
    // failed one is repeated only while the task runs on.
    let scancel_err = dir.path().join("scancel.err");
    let refused = || {
        format!(
            "scancel --signal=TERM {task0} refused for two minutes: {}\n{}",
            std::fs::read_to_string(&scancel_err).unwrap_or_default(),
            cluster.logs()
        )
    };
    let t0 = Instant::now();
    let too_long = || t0.elapsed() > Duration::from_secs(120);
    'signal: loop {
        let mut scancel = cluster
            .cmd("scancel")
            .args(["--signal=TERM", &task0])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&scancel_err).unwrap())
            .spawn()
            .unwrap();
        loop {
            if stopped() {
                let _ = scancel.kill();
                let _ = scancel.wait();
                break 'signal;
            }
            if let Some(status) = scancel.try_wait().unwrap() {
                if status.success() {
                    break 'signal;
                }
                break;
            }
            if too_long() {
                let _ = scancel.kill();
                panic!("{}", refused());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        // Refused: give a signal that did arrive time to show, then retry.
        let t1 = Instant::now();
        while !stopped() && t1.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(100));
        }
        if stopped() {
            break;
        }
        assert!(!too_long(), "{}", refused());
    }
    // It saves, exits 143 and requeues itself; Slurm holds the requeued
    // task back for cred_expire + 1 s (31), then starts it again.
    let t0 = Instant::now();
    while !stopped() {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "task 0 recorded no exit 143: {:?}\n{}",
            attempts(&run0),
            cluster.logs()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let t0 = Instant::now();
    loop {
        let q = cluster.queued(&job);
        // A task requeued is out of the queue for a moment: the sweep has
        // ended only once task 0 finished (exit 0).
        let finished = attempts(&run0).last().is_some_and(|a| a["exit"] == 0);
        if q.is_empty() && finished {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "the sweep did not end: {q:?}, attempts of task 0: {:?}\n{}",
            attempts(&run0),
            cluster.logs()
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    // Stopped (143) and requeued, each time as the next restart, until it
    // finished. (A refused scancel is repeated after 5 s without a stop; a
    // task slower than that to save may be signalled twice, and must then
    // requeue and resume again.)
    let a = attempts(&run0);
    assert!(a.len() >= 2, "{a:?}");
    if a.len() > 2 {
        eprintln!(
            "task 0 was stopped {} times:\n{}",
            a.len() - 1,
            cluster.logs()
        );
    }
    for (k, x) in a.iter().enumerate() {
        assert_eq!(x["restart"].as_i64(), Some(k as i64), "{a:?}");
        assert_eq!(x["job"], serde_json::json!(task0), "{a:?}");
        let want = if k + 1 == a.len() { 0 } else { 143 };
        assert_eq!(x["exit"].as_i64(), Some(want), "{a:?}");
    }
    let log = std::fs::read_to_string(base.join(format!("slurm/{job}_0.out"))).unwrap();
    assert!(log.contains("stopped by SIGTERM"), "{log}");
    assert!(log.contains("(restart 1)"), "{log}");
    for (p, s) in [("0", 4), ("-1", 3), ("-1", 4)] {
        let a = attempts(&base.join(format!("penalty_{p}/seed_{s}")));
        assert_eq!(a.len(), 1, "{p}/{s}: {a:?}");
        assert_eq!(a[0]["exit"], 0, "{p}/{s}: {a:?}");
    }
    // The stopped task reached the weights of a run never stopped.
    let straight = dir.path().join("straight");
    run_ok(
        mdqn()
            .arg("train")
            .arg("--config")
            .arg(run0.join("config.toml"))
            .args(["--eval-seeds", "0", "--run"])
            .arg(&straight),
    );
    let tensors = |run: &Path| {
        let l = mdqn_model::checkpoint::load(&run.join("checkpoints/latest.safetensors")).unwrap();
        (
            l.model.counters,
            mdqn_model::checkpoint::tensors_of(&l.model),
        )
    };
    assert!(
        tensors(&run0) == tensors(&straight),
        "weights differ after the requeue"
    );
    assert!(
        !run0.join("dataset.sqlite").exists(),
        "a finished task kept its dataset"
    );

    let out = run_ok(
        mdqn()
            .args(["sweep", "--eval-seeds", "1", "--collect"])
            .arg(&base),
    );
    assert!(out.contains("4 of 4 runs finished"), "{out}");
    let csv = std::fs::read_to_string(base.join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.lines().nth(1).unwrap().starts_with("0,2,"), "{csv}");
    assert!(base.join("sweep.png").exists());

    // Submitted again, the sweep has nothing to run: its agents are done,
    // their datasets gone.
    let out = run_ok(&mut sweep(&[]));
    assert!(
        out.contains("every agent of the sweep in") && out.contains("nothing to submit"),
        "{out}"
    );
    let jobs = std::fs::read_to_string(base.join("slurm/jobs")).unwrap();
    assert_eq!(jobs.lines().collect::<Vec<_>>(), [job.as_str()], "{jobs}");
    // With one agent back at an unfinished episode, only that one.
    std::fs::copy(
        run0.join("checkpoints/episode_1.safetensors"),
        run0.join("checkpoints/latest.safetensors"),
    )
    .unwrap();
    let script = run_ok(&mut sweep(&["--dry-run"]));
    assert!(
        script.contains("#SBATCH --array=0-0")
            && script.contains("1 of its 4 agents (penalty x seed)"),
        "{script}"
    );
    assert!(
        script.contains("/penalty_0/seed_3'") && !script.contains("/seed_4'"),
        "{script}"
    );
    drop(cluster);
}
