//! `mdqn sweep` on this machine: seeds × penalties side by side, gathered
//! into Fig. 8 with confidence intervals and a report; and a run on a
//! network filesystem, whose dataset lives on scratch and is copied back.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod support;

use support::{mdqn, run_ok};

/// The experiment of these tests: a few tiny episodes.
fn tiny(episodes: u64) -> Vec<String> {
    support::tiny_experiment(episodes)
}

/// Trains `args` into `run` on this machine's own disk: what a run stopped
/// and resumed on scratch must reach.
fn train_straight(args: &[String], run: &Path) {
    run_ok(
        mdqn()
            .arg("train")
            .args(args)
            .args(["--eval-seeds", "0", "--run"])
            .arg(run),
    );
}

/// `train` of `args` into `run` under `nfs`, a directory that says it is on
/// a network filesystem (statfs cannot be made to say NFS without a server;
/// see MDQN_NETWORK_FS), its dataset on `scratch`; its output piped.
fn train_on_scratch(nfs: &Path, args: &[String], scratch: &Path, run: &Path) -> Command {
    let mut c = mdqn();
    c.env("MDQN_NETWORK_FS", nfs)
        .arg("train")
        .args(args)
        .args(["--eval-seeds", "0", "--scratch"])
        .arg(scratch)
        .arg("--run")
        .arg(run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

fn tensors(run: &Path) -> std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let l = mdqn_model::checkpoint::load(&run.join("checkpoints/latest.safetensors")).unwrap();
    mdqn_model::checkpoint::tensors_of(&l.model)
}

#[test]
fn a_local_sweep_trains_each_penalty_and_seed_and_collects_fig_8_with_intervals() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("sweep");
    let out = run_ok(
        mdqn()
            .args([
                "sweep",
                "--penalty",
                "0,-1",
                "--seeds",
                "2",
                "--eval-seeds",
                "1",
            ])
            .args(tiny(2))
            .arg("--run")
            .arg(&base),
    );
    assert!(
        out.contains("local backend: 4 agents, ") && out.contains(" at a time with "),
        "{out}"
    );
    assert!(out.contains("an agent needs about 1.0 GiB"), "{out}");
    assert!(out.contains("local backend: 4 agents in "), "{out}");
    for (p, s) in [("0", 3), ("0", 4), ("-1", 3), ("-1", 4)] {
        let run = base.join(format!("penalty_{p}/seed_{s}"));
        assert!(run.join("checkpoints/latest.safetensors").exists());
        assert!(!run.join("dataset.sqlite").exists(), "dataset kept");
        let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(cfg.contains(&format!("penalty = {p}.0")), "{cfg}");
        assert!(cfg.contains(&format!("seed = {s}\n")), "{cfg}");
        let attempts = std::fs::read_to_string(run.join("attempts.jsonl")).unwrap();
        assert!(attempts.contains("\"exit\":0"), "{attempts}");
    }
    // Two seeds of one penalty are two agents, not one.
    assert!(tensors(&base.join("penalty_0/seed_3")) != tensors(&base.join("penalty_0/seed_4")));
    let csv = std::fs::read_to_string(base.join("sweep.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(
        rows[0],
        "penalty,finished,tpr,tpr_ci_low,tpr_ci_high,accuracy,accuracy_ci_low,accuracy_ci_high,fpr,fpr_ci_low,fpr_ci_high"
    );
    assert_eq!(rows.len(), 3, "{csv}");
    for (r, p) in rows[1..].iter().zip(["0", "-1"]) {
        let v: Vec<&str> = r.split(',').collect();
        assert_eq!((v[0], v[1]), (p, "2"), "{r}");
        for k in [2, 5, 8] {
            let (m, lo, hi): (f64, f64, f64) = (
                v[k].parse().unwrap(),
                v[k + 1].parse().unwrap(),
                v[k + 2].parse().unwrap(),
            );
            assert!((0.0..=1.0).contains(&m) && lo <= m && m <= hi, "{r}");
            assert!(
                ((m - lo) - (hi - m)).abs() < 1e-3,
                "a symmetric interval: {r}"
            );
        }
    }
    // The per-run figures are what the intervals are made of.
    let runs = std::fs::read_to_string(base.join("sweep_runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 5, "{runs}");
    let tpr = |p: &str| -> Vec<f64> {
        runs.lines()
            .skip(1)
            .filter(|l| l.starts_with(&format!("{p},")))
            .map(|l| l.split(',').nth(5).unwrap().parse().unwrap())
            .collect()
    };
    let t = tpr("0");
    let first: Vec<&str> = rows[1].split(',').collect();
    let mean: f64 = first[2].parse().unwrap();
    assert!((mean - (t[0] + t[1]) / 2.0).abs() < 1e-3, "{t:?} {csv}");
    let half = 12.706 * (t[0] - t[1]).abs() / 2.0;
    let hi: f64 = first[4].parse().unwrap();
    assert!(
        (hi - (mean + half)).abs() < 2e-3,
        "t(1) interval: {t:?} {csv}"
    );
    assert_eq!(
        &std::fs::read(base.join("sweep.png")).unwrap()[1..4],
        b"PNG"
    );
    assert!(std::fs::read_to_string(base.join("sweep.svg"))
        .unwrap()
        .contains("95 % CI"));

    // A run gone missing and one that failed are named, with why.
    std::fs::remove_dir_all(base.join("penalty_-1/seed_4")).unwrap();
    let broken = base.join("penalty_-1/seed_3");
    std::fs::write(
        broken.join("attempts.jsonl"),
        "{\"backend\":\"local\",\"exit\":1}\n",
    )
    .unwrap();
    std::fs::write(broken.join("train.log"), "error: the disk is full\n").unwrap();
    // (Back to an unfinished episode: its checkpoint of episode 1.)
    std::fs::copy(
        broken.join("checkpoints/episode_1.safetensors"),
        broken.join("checkpoints/latest.safetensors"),
    )
    .unwrap();
    let out = run_ok(
        mdqn()
            .args(["sweep", "--eval-seeds", "1", "--collect"])
            .arg(&base),
    );
    assert!(out.contains("2 of 4 runs finished"), "{out}");
    assert!(
        out.contains("penalty_-1/seed_4 (missing): no run directory"),
        "{out}"
    );
    assert!(
        out.contains("penalty_-1/seed_3 (unfinished): at episode 2 of 2 (Generate): failed: exit 1: error: the disk is full"),
        "{out}"
    );
    let csv = std::fs::read_to_string(base.join("sweep.csv")).unwrap();
    assert!(csv.lines().nth(2).unwrap().starts_with("-1,0,,,"), "{csv}");

    // The sweep's report links each run's own.
    // A sweep's report judges on its own states: other ones are refused.
    let err = support::refused(
        mdqn()
            .args(["report", "--seeds", "1", "--test", "validation"])
            .arg(&base),
    );
    assert!(
        err.contains("is a sweep") && err.contains("--test"),
        "{err}"
    );
    let out = run_ok(
        mdqn()
            .args(["report", "--seeds", "1", "--validation-seeds", "1"])
            .arg(&base),
    );
    assert!(out.contains("report.md"), "{out}");
    let page = std::fs::read_to_string(base.join("report/report.md")).unwrap();
    assert!(page.contains("![Fig. 8](sweep.svg)"), "{page}");
    assert!(
        page.contains("[report](../penalty_0/seed_3/report/report.md)"),
        "{page}"
    );
    assert!(page.contains("**Penalty 0** (2 finished seeds"), "{page}");
    assert!(base.join("penalty_0/seed_3/report/report.md").exists());
    // Each finished run with its choices on validation seeds, read from
    // the curve.json its report wrote.
    let curve: serde_json::Value = serde_json::from_slice(
        &std::fs::read(base.join("penalty_0/seed_3/report/curve.json")).unwrap(),
    )
    .unwrap();
    let k = curve["chosen_on_validation"].as_u64().unwrap();
    let chosen = curve["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["episode"].as_u64() == Some(k))
        .unwrap();
    let f = &chosen["test"]["fused"];
    let mean = format!(
        "{:.1} / {:.1} (episode {k})",
        100.0 * f["accuracy"].as_f64().unwrap(),
        100.0 * f["false_positive_rate"].as_f64().unwrap()
    );
    let row = page
        .lines()
        .find(|l| l.starts_with("| 0 | 3 | finished"))
        .unwrap_or_else(|| panic!("{page}"));
    assert!(row.contains(&mean), "{row} lacks {mean}");
    let k = curve["chosen_with_share_on_validation"].as_u64().unwrap();
    let fitted = &curve["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["episode"].as_u64() == Some(k))
        .unwrap()["fitted"];
    let f = &fitted["test"]["fused"];
    let with_share = format!(
        "{:.1} / {:.1} (episode {k}, share {:.1})",
        100.0 * f["accuracy"].as_f64().unwrap(),
        100.0 * f["false_positive_rate"].as_f64().unwrap(),
        fitted["gray_share"].as_f64().unwrap()
    );
    assert!(row.contains(&with_share), "{row} lacks {with_share}");
    assert_eq!(row.matches(" | ").count(), 8, "nine cells: {row}");

    // A run's page that lacks only its curve.json keeps the page and gets
    // the file; one whose curve stops before the run's last episode is
    // made again.
    let run_page = base.join("penalty_0/seed_3/report/report.md");
    let run_curve = base.join("penalty_0/seed_3/report/curve.json");
    let mut kept = std::fs::read_to_string(&run_page).unwrap();
    kept.push_str("\nA note by hand.\n");
    std::fs::write(&run_page, &kept).unwrap();
    std::fs::remove_file(&run_curve).unwrap();
    run_ok(
        mdqn()
            .args(["report", "--seeds", "1", "--validation-seeds", "1"])
            .arg(&base),
    );
    assert_eq!(std::fs::read_to_string(&run_page).unwrap(), kept);
    let mut short: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&run_curve).unwrap()).unwrap();
    assert_eq!(short, curve);
    let episodes = short["episodes"].as_array_mut().unwrap();
    episodes.pop();
    let last = episodes.last().unwrap()["episode"].clone();
    short["chosen_on_validation"] = last.clone();
    short["chosen_with_share_on_validation"] = last;
    std::fs::write(&run_curve, serde_json::to_vec(&short).unwrap()).unwrap();
    run_ok(
        mdqn()
            .args(["report", "--seeds", "1", "--validation-seeds", "1"])
            .arg(&base),
    );
    assert!(!std::fs::read_to_string(&run_page)
        .unwrap()
        .contains("A note by hand."));
    // The curve records the states it was judged on: a page whose curve
    // was made on other seeds, or does not say on which (an older file),
    // is made again.
    let curve: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&run_curve).unwrap()).unwrap();
    assert_eq!(
        curve["sets"],
        serde_json::json!({"test": "sim", "seeds": 1, "validation_seeds": 1})
    );
    let with_note = |curve: &serde_json::Value| {
        let mut page = std::fs::read_to_string(&run_page).unwrap();
        page.push_str("\nA note by hand.\n");
        std::fs::write(&run_page, &page).unwrap();
        std::fs::write(&run_curve, serde_json::to_vec(curve).unwrap()).unwrap();
        run_ok(
            mdqn()
                .args(["report", "--seeds", "1", "--validation-seeds", "1"])
                .arg(&base),
        );
        std::fs::read_to_string(&run_page)
            .unwrap()
            .contains("A note by hand.")
    };
    let mut old = curve.clone();
    old.as_object_mut().unwrap().remove("sets");
    assert!(!with_note(&old), "a curve of unknown seeds is made again");
    assert_eq!(
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(&run_curve).unwrap()).unwrap(),
        curve
    );
    for (key, value) in [
        ("seeds", serde_json::json!(2)),
        ("validation_seeds", serde_json::json!(0)),
        ("test", serde_json::json!("validation")),
    ] {
        let mut other = curve.clone();
        other["sets"][key] = value;
        assert!(!with_note(&other), "a curve of other {key} is made again");
    }
    assert!(with_note(&curve), "a current page is kept");
    assert!(
        page.contains("| chosen on validation | with the grey share |"),
        "{page}"
    );
    assert!(base.join("report/sweep.png").exists());
}

/// Waits until `path` exists, or the child ends (then false).
fn wait_for(path: &Path, child: &mut std::process::Child) -> bool {
    let t0 = Instant::now();
    while !path.exists() {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no {}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    true
}

#[test]
fn a_run_on_a_network_filesystem_keeps_its_dataset_on_scratch_and_resumes_from_the_copy() {
    let dir = tempfile::tempdir().unwrap();
    let straight = dir.path().join("local");
    train_straight(&tiny(4), &straight);
    let (nfs, args) = (dir.path().join("nfs"), tiny(4));
    let run = nfs.join("run");
    let train = |scratch: &str| train_on_scratch(&nfs, &args, &dir.path().join(scratch), &run);
    // SIGTERM once episode 1 is done: it saves, copies back, exits 143.
    let mut child = train("scratch1").spawn().unwrap();
    assert!(
        wait_for(&run.join("checkpoints/episode_1.safetensors"), &mut child),
        "the run ended before its SIGTERM"
    );
    let scratch_ds: Vec<PathBuf> = std::fs::read_dir(dir.path().join("scratch1"))
        .unwrap()
        .map(|e| e.unwrap().path().join("dataset.sqlite"))
        .collect();
    assert_eq!(scratch_ds.len(), 1);
    assert!(scratch_ds[0].exists(), "no dataset on scratch");
    assert!(
        !run.join("dataset.sqlite-wal").exists(),
        "SQLite wrote a WAL on the network filesystem"
    );
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let text = support::printed(&out);
    assert_eq!(out.status.code(), Some(143), "{text}");
    assert!(text.contains("stopped by SIGTERM"), "{text}");
    assert!(
        text.contains("is on network (by MDQN_NETWORK_FS)")
            && text.contains("copied the dataset back"),
        "{text}"
    );
    assert!(run.join("dataset.sqlite").exists() && run.join("dataset.copy.json").exists());
    assert!(!scratch_ds[0].exists(), "scratch kept after the copy");
    // A hard kill (no exit copy) in a later episode: the next start goes
    // back to the last copy's episode.
    let mut child = train("scratch2").spawn().unwrap();
    if wait_for(&run.join("checkpoints/episode_2.safetensors"), &mut child) {
        std::thread::sleep(Duration::from_millis(300));
        let _ = child.kill();
    }
    child.wait().unwrap();
    let out = train("scratch3").output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        tensors(&run) == tensors(&straight),
        "weights differ after a SIGTERM, a kill and two other scratch directories:\n{text}"
    );
    let episodes: Vec<u64> = std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["episode"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(episodes, [1, 2, 3, 4], "each episode logged once");
    // The run's dataset is the whole run, readable where it was copied.
    let info = support::dataset_info(&run);
    assert_eq!(info["episodes"].as_array().map(Vec::len), Some(4), "{info}");
}

/// A child process killed (also when stopped) and reaped when dropped, a
/// failed assertion included.
struct KilledOnDrop(std::process::Child);

impl Drop for KilledOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The position a checkpoint records, read from its header alone (a
/// whole load, 15 MB, would hold a stopped process up for long).
fn progress_in_header(path: &Path) -> Option<mdqn_learn::Progress> {
    let notes = mdqn_model::checkpoint::read_metadata(path).ok()?;
    serde_json::from_str(notes.get("progress")?).ok()
}

/// Steps of episode `k` a dataset holds, read beside the process writing
/// it (WAL).
fn steps_of(dataset: &Path, k: i64) -> i64 {
    let db =
        rusqlite::Connection::open_with_flags(dataset, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY);
    db.and_then(|db| {
        db.query_row("SELECT COUNT(*) FROM steps WHERE episode = ?1", [k], |r| {
            r.get(0)
        })
    })
    .unwrap_or(0)
}

#[test]
fn a_run_on_a_network_filesystem_killed_before_its_first_copy_goes_on_on_its_node_or_starts_again()
{
    let dir = tempfile::tempdir().unwrap();
    let mut args = tiny(2);
    args[3] = "40".into();
    let straight = dir.path().join("local");
    train_straight(&args, &straight);
    let nfs = dir.path().join("nfs");
    let train = |scratch: &Path, run: &Path| train_on_scratch(&nfs, &args, scratch, run);
    // Killed hard once `now` says so of the dataset on scratch (and the
    // run's position), also while the process is held still (SIGSTOP):
    // the dataset there.
    let kill_when = |scratch: &Path, run: &Path, now: &dyn Fn(&Path) -> bool| -> PathBuf {
        let mut child = KilledOnDrop(train(scratch, run).spawn().unwrap());
        let child = &mut child.0;
        let pid = child.id() as libc::pid_t;
        let t0 = Instant::now();
        let local = loop {
            assert!(child.try_wait().unwrap().is_none(), "the run ended first");
            assert!(t0.elapsed() < Duration::from_secs(600), "never the moment");
            let found = std::fs::read_dir(scratch).ok().and_then(|mut d| d.next());
            if let Some(d) = found {
                let ds = d.unwrap().path().join("dataset.sqlite");
                // Asked again of the process held still, once it says so
                // running. SAFETY: signals to our own child, which has not
                // been waited for, so its pid is still its own.
                if now(&ds) {
                    let mut status = 0;
                    let stopped = unsafe {
                        libc::kill(pid, libc::SIGSTOP);
                        libc::waitpid(pid, &mut status, libc::WUNTRACED)
                    };
                    assert!(
                        stopped == pid && libc::WIFSTOPPED(status),
                        "the run ended first"
                    );
                    if now(&ds) {
                        break ds;
                    }
                    unsafe { libc::kill(pid, libc::SIGCONT) };
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        child.kill().unwrap();
        child.wait().unwrap();
        local
    };
    // In day `k`'s data-generation phase, once it has recorded steps (in
    // day 1, before anything was copied back).
    let kill_in_day = |k: i64, scratch: &Path, run: &Path| -> PathBuf {
        let local = kill_when(scratch, run, &|ds| steps_of(ds, k) >= 5);
        if k == 1 {
            assert!(
                !run.join("dataset.sqlite").exists(),
                "copied back before the kill"
            );
        }
        assert!(steps_of(&local, k) >= 5);
        local
    };
    // In day 1's training phase, once a minibatch's checkpoint has been
    // written (or is being written: the note covers both).
    let kill_in_training = |scratch: &Path, run: &Path| {
        kill_when(scratch, run, &|_| {
            progress_in_header(&run.join("checkpoints/latest.safetensors")).is_some_and(|p| {
                p.episode == 1
                    && matches!(p.phase, mdqn_learn::Phase::Train { replay, minibatch } if replay + minibatch > 0)
            })
        });
        assert!(
            !run.join("dataset.sqlite").exists(),
            "copied back before the kill"
        );
    };
    let first_step = |ds: &Path, k: i64| -> f64 {
        let db =
            rusqlite::Connection::open_with_flags(ds, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
                .unwrap();
        db.query_row(
            "SELECT started_at FROM steps WHERE episode = ?1 AND step = 1",
            [k],
            |r| r.get(0),
        )
        .unwrap()
    };
    // On the same node (the same scratch directory), it goes on from the
    // steps it recorded there: killed in day 1's data-generation phase,
    // then in its training, then in day 2.
    let (run, scratch) = (nfs.join("same"), dir.path().join("scratch_same"));
    let day_1 = first_step(&kill_in_day(1, &scratch, &run), 1);
    kill_in_training(&scratch, &run);
    let day_2 = first_step(&kill_in_day(2, &scratch, &run), 2);
    let out = train(&scratch, &run).output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("holds what the run recorded after its last copy back"),
        "{text}"
    );
    let copy = run.join("dataset.sqlite");
    assert_eq!(first_step(&copy, 1), day_1, "day 1 made again");
    assert_eq!(first_step(&copy, 2), day_2, "day 2 made again");
    assert!(
        tensors(&run) == tensors(&straight),
        "weights differ after going on from scratch:\n{text}"
    );
    // On another node, nothing of it was kept: it starts again.
    let (run, scratch) = (nfs.join("run"), dir.path().join("scratch"));
    kill_in_day(1, &dir.path().join("scratch_elsewhere"), &run);
    let out = train(&scratch, &run).output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains(
            "before the dataset's first copy back, so nothing of the run was kept: it starts again"
        ),
        "{text}"
    );
    assert!(
        tensors(&run) == tensors(&straight),
        "weights differ after a kill before the first copy:\n{text}"
    );
    let info = support::dataset_info(&run);
    assert_eq!(info["episodes"].as_array().map(Vec::len), Some(2), "{info}");
    assert!(!scratch.read_dir().unwrap().any(|_| true), "scratch kept");
    // Done, its dataset removed as a sweep removes it: started again (a
    // sweep resubmitted, a task requeued), it has nothing to do.
    std::fs::remove_file(run.join("dataset.sqlite")).unwrap();
    std::fs::remove_file(run.join("dataset.copy.json")).unwrap();
    let out = train(&scratch, &run).output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("all 2 episodes are done and its dataset was removed; nothing to train"),
        "{text}"
    );
    // The same where its scratch is on the network filesystem too (a
    // requeued task on a node without local disk): it needs no scratch.
    let out = train(&nfs.join("tmp"), &run).output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("nothing to train"), "{text}");
    // Extended by a day, it needs the dataset: refused, not redone, its
    // experiment unchanged.
    let experiment = std::fs::read(run.join("config.toml")).unwrap();
    let mut longer = args.clone();
    longer[1] = "3".into();
    longer.push("--extend".into());
    let out = train_on_scratch(&nfs, &longer, &scratch, &run)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("dataset.sqlite is missing: an extended run's next days train on")
            && text.contains("train a new run of 3 episodes in another directory"),
        "{text}"
    );
    assert!(
        tensors(&run) == tensors(&straight),
        "a finished run was changed"
    );
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), experiment);
    assert!(!run.join("dataset.sqlite").exists(), "made anew");
}

#[test]
fn a_copy_whose_note_lags_behind_it_still_resumes_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = tiny(4);
    args[3] = "40".into();
    let straight = dir.path().join("local");
    train_straight(&args, &straight);
    let nfs = dir.path().join("nfs");
    let run = nfs.join("run");
    let train = |scratch: &str| train_on_scratch(&nfs, &args, &dir.path().join(scratch), &run);
    // Killed hard in the third episode, after two copies back.
    let mut child = train("scratch1").spawn().unwrap();
    assert!(
        wait_for(&run.join("checkpoints/episode_2.safetensors"), &mut child),
        "the run ended first"
    );
    std::thread::sleep(Duration::from_millis(300));
    let _ = child.kill();
    child.wait().unwrap();
    // Its copy gone (and its note), on another node: refused before
    // anything is deleted.
    let aside = dir.path().join("aside");
    std::fs::create_dir(&aside).unwrap();
    for f in ["dataset.sqlite", "dataset.copy.json"] {
        std::fs::rename(run.join(f), aside.join(f)).unwrap();
    }
    let checkpoints = || std::fs::read_dir(run.join("checkpoints")).unwrap().count();
    let before = (checkpoints(), tensors(&run));
    let out = train("scratch_elsewhere").output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains(&format!(
            "{}: is missing, but",
            run.join("dataset.sqlite").display()
        )) && text.contains("says the run has begun (episode 3, "),
        "{text}"
    );
    assert!(
        (checkpoints(), tensors(&run)) == before,
        "changed by a refusal"
    );
    for f in ["dataset.sqlite", "dataset.copy.json"] {
        std::fs::rename(aside.join(f), run.join(f)).unwrap();
    }
    // As if the last copies' notes had not been written: the note says
    // nothing is whole, though the copy holds more.
    std::fs::write(
        run.join("dataset.copy.json"),
        r#"{"episode":1,"phase":"Generate"}"#,
    )
    .unwrap();
    let out = train("scratch2").output().unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        tensors(&run) == tensors(&straight),
        "weights differ after a lagging note:\n{text}"
    );
    let info = support::dataset_info(&run);
    assert_eq!(info["episodes"].as_array().map(Vec::len), Some(4), "{info}");
}

#[test]
fn a_finished_run_whose_only_dataset_is_on_scratch_copies_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let args = tiny(1);
    let nfs = dir.path().join("nfs");
    let (run, scratch) = (nfs.join("run"), dir.path().join("scratch"));
    // Scratch on the network filesystem as well is refused, nothing made.
    let out = train_on_scratch(&nfs, &args, &nfs.join("tmp"), &run)
        .output()
        .unwrap();
    let text = support::printed(&out);
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(
        text.contains("and so is the scratch directory")
            && text.contains("give --scratch a node-local directory"),
        "{text}"
    );
    assert!(!run.exists(), "{text}");
    // Its copy back cannot be made (a directory where the copy is
    // written): the run ends done, its dataset only on scratch.
    let blocker = run.join("dataset.sqlite.part");
    std::fs::create_dir_all(&blocker).unwrap();
    let out = train_on_scratch(&nfs, &args, &scratch, &run)
        .output()
        .unwrap();
    let text = support::printed(&out);
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("the dataset could not be copied back; it is still in"),
        "{text}"
    );
    assert!(!run.join("dataset.sqlite").exists());
    std::fs::remove_dir(&blocker).unwrap();
    // Done, with no dataset in the run directory: not "nothing to train".
    let out = train_on_scratch(&nfs, &args, &scratch, &run)
        .output()
        .unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    assert!(!text.contains("nothing to train"), "{text}");
    assert!(
        text.contains("holds what the run recorded after its last copy back")
            && text.contains("copied the dataset back"),
        "{text}"
    );
    let info = support::dataset_info(&run);
    assert_eq!(info["episodes"].as_array().map(Vec::len), Some(1), "{info}");
    assert!(!scratch.read_dir().unwrap().any(|_| true), "scratch kept");
    // A damaged dataset brought to scratch is bad input, as it is without
    // scratch (exit code 2), named once.
    std::fs::write(run.join("dataset.sqlite"), vec![0x5a_u8; 8192]).unwrap();
    let out = train_on_scratch(&nfs, &args, &scratch, &run)
        .output()
        .unwrap();
    let text = support::printed(&out);
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert_eq!(text.matches("file is not a database").count(), 1, "{text}");
    let error = text.lines().find(|l| l.starts_with("error: ")).unwrap();
    assert_eq!(error.matches("scratch/").count(), 1, "{text}");
}
