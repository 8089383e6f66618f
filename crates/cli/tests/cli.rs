//! The `mdqn` binary end to end: init, infer (against the library and, where
//! torch is importable, against PyTorch), import, and its error messages.

use std::path::{Path, PathBuf};
use std::process::Command;

use mdqn_frames::{frame_path, write_png, Camera, Frame};

mod support;

use support::{mdqn, run_ok};

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Eight grey and (optionally) eight 16-bit depth frames of one step, with
/// a moving bright blob so that the frames differ.
fn write_step(dir: &Path, step: u64, gray: bool) {
    for i in 1..=8usize {
        let px = |x: usize, y: usize| {
            ((x as i64 - 100 - 10 * i as i64).pow(2) + (y as i64 - 120).pow(2)) < 900
        };
        if gray {
            let f = Frame {
                width: 320,
                height: 240,
                bits: 8,
                pixels: (0..320 * 240)
                    .map(|p| {
                        if px(p % 320, p / 320) {
                            230
                        } else {
                            ((p * 7) % 50) as u16
                        }
                    })
                    .collect(),
            };
            write_png(&frame_path(dir, Camera::Gray, step, i), &f).unwrap();
        }
        let d = Frame {
            width: 320,
            height: 240,
            bits: 16,
            pixels: (0..320 * 240)
                .map(|p| {
                    if px(p % 320, p / 320) {
                        1200
                    } else {
                        3500 + (p % 13) as u16
                    }
                })
                .collect(),
        };
        write_png(&frame_path(dir, Camera::Depth, step, i), &d).unwrap();
    }
}

#[test]
fn init_then_infer_matches_the_library() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("init.safetensors");
    run_ok(mdqn().args(["init", "--seed", "3", "--out"]).arg(&ckpt));
    // Not over an existing checkpoint (a run's latest, say).
    let before = std::fs::read(&ckpt).unwrap();
    let err = support::refused(mdqn().args(["init", "--seed", "4", "--out"]).arg(&ckpt));
    assert!(err.contains("init.safetensors exists"), "{err}");
    assert_eq!(std::fs::read(&ckpt).unwrap(), before);
    let state = dir.path().join("step");
    std::fs::create_dir(&state).unwrap();
    write_step(&state, 17, true);
    let out = run_ok(
        mdqn()
            .args(["infer", "--untrained", "--json", "--checkpoint"])
            .arg(&ckpt)
            .arg("--state")
            .arg(&state),
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["step"], 17);
    // The same computation in-process.
    let mut model = mdqn_model::checkpoint::load(&ckpt).unwrap().model;
    let load = |cam| {
        let s = mdqn_frames::load_state(&state, cam, 17, &mdqn_frames::Preprocessor::default())
            .unwrap();
        Some(mdqn_engine::Tensor::from_vec(&[1, 8, 198, 198], s).unwrap())
    };
    let d = model
        .decide(
            load(Camera::Gray),
            load(Camera::Depth),
            mdqn_model::Normalisation::Softmax,
        )
        .unwrap();
    let got: Vec<f32> = v["gray"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(got, d.gray.unwrap());
    assert_eq!(
        v["action_index"].as_u64().unwrap() as usize,
        d.fused.argmax()
    );
    // Text output names the decision.
    let text = run_ok(
        mdqn()
            .args(["infer", "--untrained", "--checkpoint"])
            .arg(&ckpt)
            .arg("--state")
            .arg(&state),
    );
    assert!(text.contains("decision: "), "{text}");
}

#[test]
fn depth_only_steps_use_the_depth_stream_alone() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("m.safetensors");
    run_ok(mdqn().args(["init", "--out"]).arg(&ckpt));
    write_step(dir.path(), 5, false);
    let out = run_ok(
        mdqn()
            .args(["infer", "--untrained", "--json", "--checkpoint"])
            .arg(&ckpt)
            .arg("--state")
            .arg(dir.path()),
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["gray"].is_null());
    assert_eq!(v["depth"].as_array().unwrap().len(), 4);
}

#[test]
fn errors_name_the_file_and_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"garbage").unwrap();
    let out = mdqn()
        .args(["infer", "--checkpoint"])
        .arg(&bad)
        .arg("--state")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.safetensors"), "{err}");

    let ckpt = dir.path().join("m.safetensors");
    run_ok(mdqn().args(["init", "--out"]).arg(&ckpt));
    let out = mdqn()
        .args(["infer", "--checkpoint"])
        .arg(&ckpt)
        .arg("--state")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds no frames"));

    let not_t7 = dir.path().join("x.net");
    std::fs::write(&not_t7, [1u8, 0, 0, 0, 1]).unwrap();
    let out = mdqn()
        .args(["import", "torch7"])
        .arg(&not_t7)
        .args(["--stream", "depth", "--into"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("x.net") && err.contains("truncated"), "{err}");
}

#[test]
fn the_authors_model_imports_from_the_command_line() {
    let Some(authors) = support::authors_files() else {
        return;
    };
    let fixture = authors.join("model_cpu.net");
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("imported.safetensors");
    let out = run_ok(
        mdqn()
            .args(["import", "torch7"])
            .arg(&fixture)
            .args(["--stream", "depth", "--into"])
            .arg(&ckpt),
    );
    assert!(out.contains("nn.SpatialConvolution"), "{out}");
    let l = mdqn_model::checkpoint::load(&ckpt).unwrap();
    assert!(l.metadata["imported.depth"].ends_with("model_cpu.net"));
    // Importing again into the existing checkpoint keeps its other stream.
    let before = mdqn_model::checkpoint::tensors_of(&l.model)["gray.conv1.weight"]
        .1
        .clone();
    run_ok(
        mdqn()
            .args(["import", "torch7"])
            .arg(&fixture)
            .args(["--stream", "depth", "--into"])
            .arg(&ckpt),
    );
    let after = mdqn_model::checkpoint::load(&ckpt).unwrap();
    assert_eq!(
        mdqn_model::checkpoint::tensors_of(&after.model)["gray.conv1.weight"].1,
        before
    );
}

#[test]
fn infer_matches_pytorch_loading_the_same_checkpoint() {
    if !support::python_has("torch, safetensors, PIL, numpy", Some("MDQN_REQUIRE_TORCH")) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("m.safetensors");
    run_ok(mdqn().args(["init", "--seed", "11", "--out"]).arg(&ckpt));
    write_step(dir.path(), 2, true);
    let ours: serde_json::Value = serde_json::from_str(&run_ok(
        mdqn()
            .args(["infer", "--untrained", "--json", "--checkpoint"])
            .arg(&ckpt)
            .arg("--state")
            .arg(dir.path()),
    ))
    .unwrap();
    let script = repo_root().join("bench/pytorch_reference.py");
    let theirs: serde_json::Value = serde_json::from_str(&run_ok(
        Command::new("python3")
            .arg(script)
            .arg("--infer")
            .arg(&ckpt)
            .arg("--state")
            .arg(dir.path()),
    ))
    .unwrap();
    for stream in ["gray", "depth"] {
        let a = ours[stream].as_array().unwrap();
        let b = theirs[stream].as_array().unwrap();
        for (x, y) in a.iter().zip(b) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() < 1e-4, "{stream}: mdqn {x} vs PyTorch {y}");
        }
    }
}

/// A minibatch of `n` transitions for both streams, as mdqn's library and
/// the reference script's `--update` read it.
struct Batch {
    states: [Vec<f32>; 2],
    next: [Vec<f32>; 2],
    actions: Vec<usize>,
    rewards: Vec<f32>,
    terminal: Vec<bool>,
}

impl Batch {
    fn random(n: usize, seed: u64) -> Batch {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let len = n * mdqn_model::STATE_LEN;
        let mut image = || -> Vec<f32> {
            (0..len)
                .map(|_| rng.random_range(0..=255u8) as f32 / 255.0)
                .collect()
        };
        let states = [image(), image()];
        let next = [image(), image()];
        // Rewards past the clip (3.0) so that clipped and unclipped errors
        // both occur, and none near it: with a reward of 1 the TD error
        // lies within rounding of the clip, and two correct engines may
        // clip it differently (this test failed so on an AVX2 CPU).
        let rewards = [0.5, -0.1, 0.0, 3.0, -3.0];
        Batch {
            states,
            next,
            actions: (0..n).map(|i| i % 4).collect(),
            rewards: (0..n).map(|i| rewards[i % rewards.len()]).collect(),
            terminal: (0..n).map(|i| i % 3 == 2).collect(),
        }
    }

    fn minibatch(&self, k: usize) -> mdqn_model::Minibatch {
        let n = self.actions.len();
        let dims = [n, 8, 198, 198];
        mdqn_model::Minibatch {
            states: mdqn_engine::Tensor::from_vec(&dims, self.states[k].clone()).unwrap(),
            actions: self.actions.clone(),
            rewards: self.rewards.clone(),
            terminal: self.terminal.clone(),
            next: mdqn_model::NextValues::States(
                mdqn_engine::Tensor::from_vec(&dims, self.next[k].clone()).unwrap(),
            ),
        }
    }

    fn write(&self, path: &Path) {
        use safetensors::tensor::{Dtype, TensorView};
        let n = self.actions.len();
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (k, name) in ["gray", "depth"].iter().enumerate() {
            for (what, v) in [("s", &self.states[k]), ("s2", &self.next[k])] {
                entries.push((
                    format!("{name}.{what}"),
                    Dtype::F32,
                    vec![n, 8, 198, 198],
                    f32s(v),
                ));
            }
        }
        let actions: Vec<u8> = self
            .actions
            .iter()
            .flat_map(|&a| (a as i64).to_le_bytes())
            .collect();
        entries.push(("actions".into(), Dtype::I64, vec![n], actions));
        entries.push(("rewards".into(), Dtype::F32, vec![n], f32s(&self.rewards)));
        let terminal: Vec<f32> = self.terminal.iter().map(|&t| t as u8 as f32).collect();
        entries.push(("terminal".into(), Dtype::F32, vec![n], f32s(&terminal)));
        let views: Vec<(String, TensorView)> = entries
            .iter()
            .map(|(k, t, d, b)| (k.clone(), TensorView::new(*t, d.clone(), b).unwrap()))
            .collect();
        safetensors::serialize_to_file(views, None, path).unwrap();
    }
}

#[test]
fn one_update_equals_pytorchs() {
    if !support::python_has("torch, safetensors, numpy", Some("MDQN_REQUIRE_TORCH")) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = mdqn_model::DqnConfig::default();
    let mut m = mdqn_model::Mdqn::new(5, cfg.rmsprop);
    // A first update, so that RMSProp's running averages are not zero.
    let first = Batch::random(3, 1);
    m.update(Some(first.minibatch(0)), Some(first.minibatch(1)), &cfg)
        .unwrap();
    let before = dir.path().join("before.safetensors");
    mdqn_model::checkpoint::save(&m, &before, &Default::default()).unwrap();
    let batch = Batch::random(5, 2);
    let batch_file = dir.path().join("batch.safetensors");
    batch.write(&batch_file);
    m.update(Some(batch.minibatch(0)), Some(batch.minibatch(1)), &cfg)
        .unwrap();
    let theirs_file = dir.path().join("theirs.safetensors");
    run_ok(
        Command::new("python3")
            .arg(repo_root().join("bench/pytorch_reference.py"))
            .arg("--update")
            .arg(&before)
            .arg("--batch")
            .arg(&batch_file)
            .arg("--out")
            .arg(&theirs_file),
    );
    let bytes = std::fs::read(&theirs_file).unwrap();
    let theirs = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let ours = mdqn_model::checkpoint::tensors_of(&m);
    let old =
        mdqn_model::checkpoint::tensors_of(&mdqn_model::checkpoint::load(&before).unwrap().model);
    let mut compared = 0;
    for (name, view) in theirs.tensors() {
        let (dims, want) = &ours[&name];
        assert_eq!(view.shape(), dims.as_slice(), "{name}");
        let got: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let tol = if name.starts_with("optim.") {
            // Running averages of gradients (and their squares): relative.
            1e-4 * want.iter().fold(0f32, |a, v| a.max(v.abs())).max(1e-12)
        } else {
            1e-5
        };
        let worst = want
            .iter()
            .zip(&got)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= tol,
            "{name}: mdqn and PyTorch differ by {worst} (tolerance {tol})"
        );
        compared += 1;
    }
    // 5 parameters' weight and bias, and two running averages each, per stream.
    assert_eq!(compared, 2 * 10 * 3);
    // The update moved the weights (the comparison is not of two unchanged copies).
    let moved = ours
        .iter()
        .filter(|(k, _)| k.starts_with("gray."))
        .map(|(k, (_, v))| {
            v.iter()
                .zip(&old[k].1)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max)
        })
        .fold(0f32, f32::max);
    assert!(moved > 1e-5, "the update moved no weight ({moved})");
}

/// `train` of a one-day tiny run into `run` with no closing Table I, and
/// `extra` options.
fn one_day_args(run: &Path, extra: &[&str]) -> Vec<String> {
    let mut v = vec!["train".to_string()];
    v.extend(support::tiny_experiment(1));
    v.extend(["--eval-seeds", "0"].map(String::from));
    v.extend(extra.iter().map(|s| s.to_string()));
    v.push("--run".into());
    v.push(run.display().to_string());
    v
}

fn train_args(run: &Path) -> Vec<String> {
    let mut v = vec!["train".to_string()];
    v.extend(support::tiny_experiment(3));
    v.extend(["--eval-seeds", "1", "--run"].map(String::from));
    v.push(run.display().to_string());
    v
}

#[test]
fn train_killed_at_random_moments_resumes_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let straight = dir.path().join("straight");
    let out = run_ok(mdqn().args(train_args(&straight)));
    assert!(
        out.contains("Table I on 63 held-out simulator states"),
        "{out}"
    );
    assert!(out.contains("Robots blind to the frames score"), "{out}");
    // And the fusion weighed on the validation seeds: the mean, or a share.
    let seeds = "63 states: the scenario catalogue on seed 2000000";
    assert!(
        out.contains(&format!(
            "The mean is also the fusion's best share on {seeds}"
        )) || out.contains(&format!(
            "Table I with the fusion's share fitted on {seeds}"
        )),
        "{out}"
    );
    // The run's report: Table I, the curve, the episodes, example decisions.
    run_ok(
        mdqn()
            .args(["report", "--seeds", "1", "--validation-seeds", "1"])
            .args(["--rollouts", "2", "--horizon", "3"])
            .arg(&straight),
    );
    let page = std::fs::read_to_string(straight.join("report/report.md")).unwrap();
    for part in [
        "## Table I, last episode (3): 63",
        "## Table I, chosen on validation seeds (episode ",
        "## Table I, checkpoint and grey share of the fusion chosen on validation seeds (episode ",
        "on seed 2000000, which are neither test nor training seeds",
        "## The reward-optimal ceiling (oracle)",
        "| ceiling: a reward-optimal agent breaking ties at random |",
        "| last episode (3) |",
        "| Accuracy (%) |",
        "(Fig. 4)",
        "| 3 | 8 |",
        "Over episodes 1–3, accuracy averages MDQN ",
        "What training added (fusion): before training (episode 0) ",
        "The best robot blind to the frames (always ",
        "## Example decisions",
        "Decisions of the fusion by situation",
        "| nobody |",
    ] {
        assert!(page.contains(part), "{part} missing from\n{page}");
    }
    let examples = std::fs::read_dir(straight.join("report/examples"))
        .unwrap()
        .count();
    assert_eq!(
        examples,
        12 * 6,
        "four frames and a bar chart (SVG and PNG) per scenario"
    );
    for f in ["report/curve.csv", "report/curve.svg", "report/curve.png"] {
        assert!(straight.join(f).exists(), "no {f}");
    }
    let csv = std::fs::read_to_string(straight.join("report/curve.csv")).unwrap();
    assert!(
        csv.starts_with("episode,mdqn,grey,depth,validation_mdqn,mdqn_fitted_share,blind\n"),
        "{csv}"
    );
    assert_eq!(csv.lines().count(), 5, "a header and episodes 0–3: {csv}");
    // The best blind robot is a flat line, and the page names it.
    let blind: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.rsplit(',').next().unwrap().parse().unwrap())
        .collect();
    assert!(
        blind.iter().all(|&b| b == blind[0] && b > 0.0 && b < 1.0),
        "{csv}"
    );
    assert!(
        page.contains("Robots blind to the frames score, on these states: always wait"),
        "{page}"
    );
    let png = std::fs::read(straight.join("report/curve.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(
        page.contains("| **all** | 24 |"),
        "no time total in\n{page}"
    );
    let want =
        mdqn_model::checkpoint::load(&straight.join("checkpoints/latest.safetensors")).unwrap();
    let killed = dir.path().join("killed");
    let mut x = 0x9E37_79B9u64;
    for kill in 0..8 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let mut child = mdqn()
            .args(train_args(&killed))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(30 + x % 350));
        if child.try_wait().unwrap().is_some() {
            eprintln!("run finished before kill {kill}");
            break;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    run_ok(mdqn().args(train_args(&killed)));
    let got = mdqn_model::checkpoint::load(&killed.join("checkpoints/latest.safetensors")).unwrap();
    assert_eq!(got.model.counters, want.model.counters);
    assert!(
        mdqn_model::checkpoint::tensors_of(&got.model)
            == mdqn_model::checkpoint::tensors_of(&want.model),
        "weights differ after kills"
    );
    // One line per episode, each with its whole training phase.
    let updates = |run: &std::path::Path| -> Vec<(u64, u64)> {
        std::fs::read_to_string(run.join("episodes.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (
                    v["episode"].as_u64().unwrap(),
                    v["updates"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(updates(&killed), updates(&straight));
    let eval = run_ok(
        mdqn()
            .args(["eval", "--seeds", "1", "--checkpoint"])
            .arg(killed.join("checkpoints/latest.safetensors")),
    );
    assert!(
        eval.contains("Accuracy (%)") && eval.contains("True positive rate"),
        "{eval}"
    );
}

#[test]
fn judges_grade_a_sheet_and_eval_scores_the_networks_against_them() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    run_ok(mdqn().args(train_args(&run)));
    let ds = run.join("dataset.sqlite");
    // The simulator judged every recorded state with its ground truth.
    let info = support::dataset_info(&run);
    assert_eq!(info["judged_steps"]["simulator"], 24, "{info}");
    let ckpt = run.join("checkpoints/latest.safetensors");
    let eval = || {
        run_ok(
            mdqn()
                .args(["eval", "--checkpoint"])
                .arg(&ckpt)
                .arg("--test")
                .arg(&ds),
        )
    };
    let judge = |name: &str, grades: &Path| {
        mdqn()
            .args(["dataset", "judge", "--judge", name, "--grades"])
            .arg(grades)
            .arg(&ds)
            .output()
            .unwrap()
    };
    let out = eval();
    assert!(out.contains("24 judged states"), "{out}");
    assert!(
        out.contains("Accuracy (%)") && out.contains("95.3"),
        "{out}"
    );
    assert!(out.contains("decisions of the MDQN by situation"), "{out}");
    // A sheet of five states for a person to grade, blind.
    let sheet = dir.path().join("sheet");
    run_ok(
        mdqn()
            .args(["dataset", "sheet", "--states", "5", "--out"])
            .arg(&sheet)
            .arg(&ds),
    );
    let md = std::fs::read_to_string(sheet.join("sheet.md")).unwrap();
    assert_eq!(
        md.matches("| day 1, step").count()
            + md.matches("| day 2, step").count()
            + md.matches("| day 3, step").count(),
        5,
        "{md}"
    );
    assert_eq!(
        std::fs::read_dir(sheet.join("states")).unwrap().count(),
        5 * 4
    );
    let csv = std::fs::read_to_string(sheet.join("grades.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows[0], "episode,step,actions,note");
    assert_eq!(rows.len(), 6);
    // Ann grades four of them, one with a note, and leaves one.
    let mut graded = vec![rows[0].to_string()];
    for (i, r) in rows[1..].iter().enumerate() {
        let key = r.trim_end_matches(',');
        let key = key.trim_end_matches(',');
        graded.push(match i {
            0 => format!("{key},handshake,\"offers her hand, smiling\""),
            4 => r.to_string(),
            _ => format!("{key},wait|look,"),
        });
    }
    let grades = sheet.join("grades.csv");
    std::fs::write(&grades, graded.join("\n")).unwrap();
    // Another sheet into the same directory would lose her grades: refused.
    let err = support::refused(
        mdqn()
            .args(["dataset", "sheet", "--states", "5", "--seed", "2", "--out"])
            .arg(&sheet)
            .arg(&ds),
    );
    assert!(
        err.contains("exists and is not an empty directory"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&grades).unwrap(), graded.join("\n"));
    let out = judge("ann", &grades);
    assert!(out.status.success());
    let out = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.contains("stored 4 judgements by ann") && out.contains("1 rows not graded yet"),
        "{out}"
    );
    assert_eq!(support::dataset_info(&run)["judged_steps"]["ann"], 4);
    // Stored again, one grade changed: her new verdict replaces the old,
    // and she is told so.
    let mut again = graded.clone();
    again[2] = again[2].replace("wait|look", "wave");
    let regraded = sheet.join("again.csv");
    std::fs::write(&regraded, again.join("\n")).unwrap();
    let out = judge("ann", &regraded);
    let out = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.contains("stored 4 judgements by ann")
            && out.contains("; 1 of them replace ann's earlier, different grades"),
        "{out}"
    );
    let out = judge("ann", &grades);
    assert!(String::from_utf8_lossy(&out.stdout).contains("; 1 of them replace"));
    // The simulator's judge beside hers: each state either agrees or is
    // listed where they differ.
    let out = run_ok(mdqn().args(["dataset", "agreement"]).arg(&ds));
    assert!(
        out.contains("4 states judged by the simulator and by one person (ann)"),
        "{out}"
    );
    let inside: usize = out
        .split("majority set: ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|k| k.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    assert_eq!(out.matches("\n  day ").count(), 4 - inside, "{out}");
    assert!(out.contains("the same handshake label"), "{out}");
    // A grade that names no action: refused with the file and line, nothing stored.
    let bad = sheet.join("bad.csv");
    std::fs::write(
        &bad,
        format!(
            "{}\n{}\n",
            graded[1],
            graded[2].replace("wait|look", "dance")
        ),
    )
    .unwrap();
    let out = judge("bo", &bad);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("bad.csv:2") && err.contains("\"dance\""),
        "{err}"
    );
    assert!(support::dataset_info(&run)["judged_steps"]
        .get("bo")
        .is_none());
    // The simulator's name is its own.
    assert!(!judge("simulator", &grades).status.success());
    // Judged by two now where Ann graded: still every state scored, those
    // four with both judges' verdicts.
    let out = eval();
    assert!(out.contains("24 judged states"), "{out}");
    assert!(out.contains("judged by 2 people"), "{out}");
    // And a report against the judges.
    let page = dir.path().join("judged-report");
    run_ok(
        mdqn()
            .arg("report")
            .arg(&run)
            .arg("--test")
            .arg(&ds)
            .args(["--validation-seeds", "1"])
            .arg("--out")
            .arg(&page),
    );
    let md = std::fs::read_to_string(page.join("report.md")).unwrap();
    assert!(md.contains("24 judged states of"), "{md}");
    assert!(md.contains("| judged by 2 people | 4 |"), "{md}");
}

#[test]
fn tensorboard_reads_the_runs_event_files() {
    if !support::python_has(
        "tensorboard.backend.event_processing.event_accumulator",
        Some("MDQN_REQUIRE_TENSORBOARD"),
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args = train_args(&run);
    args.push("--tensorboard".into());
    run_ok(mdqn().args(&args));
    let read = |run: &Path| -> serde_json::Value {
        let out = run_ok(
            Command::new("python3")
                .arg(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/tests/python/read_tensorboard.py"
                ))
                .arg(run.join("tensorboard")),
        );
        serde_json::from_str(&out).unwrap()
    };
    let tb = read(&run);
    let log = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let days: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(days.len(), 3);
    for (tag, key) in [
        ("episode/handshakes_ok", "successes"),
        ("episode/reward", "reward"),
        ("episode/epsilon", "epsilon"),
    ] {
        let series = tb[tag]
            .as_array()
            .unwrap_or_else(|| panic!("no {tag} in {tb}"));
        assert_eq!(series.len(), 3, "{tag}: {series:?}");
        for (d, point) in days.iter().zip(series) {
            assert_eq!(point[0], d["episode"], "{tag}");
            let (got, want) = (point[1].as_f64().unwrap(), d[key].as_f64().unwrap());
            assert!((got - want).abs() < 1e-5, "{tag}: {got} vs {want}");
        }
    }
    // Generation every 50 steps or at a day's end (8-step days: 3 points),
    // training at every checkpoint (every minibatch here), at the global
    // update count.
    assert_eq!(tb["generation/epsilon"].as_array().unwrap().len(), 3);
    let td = tb["training/td_error_depth"].as_array().unwrap();
    let updates: u64 = days.iter().map(|d| d["updates"].as_u64().unwrap()).sum();
    assert_eq!(td.len() as u64, updates, "{td:?}");
    let steps: Vec<i64> = td.iter().map(|p| p[0].as_i64().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");
    assert!(td.iter().all(|p| p[1].as_f64().unwrap().is_finite()));
}

#[test]
fn eval_oracle_gives_the_ceiling_without_a_checkpoint() {
    let oracle = |test: &str| -> serde_json::Value {
        let out = run_ok(mdqn().args([
            "eval",
            "--oracle",
            "--test",
            test,
            "--seeds",
            "1",
            "--rollouts",
            "3",
            "--horizon",
            "4",
            "--discount",
            "per-second",
            "--set",
            "reward.cost_look=0.01",
            "--json",
        ]));
        serde_json::from_str(&out).unwrap()
    };
    let v = oracle("sim");
    let o = &v["oracle"];
    assert_eq!(o["config"]["rollouts"], 3);
    assert_eq!(o["config"]["discount"], "per-second");
    assert!(o["reward"].as_str().unwrap().contains("L0.01"), "{o}");
    let states = o["states"].as_array().unwrap();
    assert_eq!(o["all"]["states"].as_u64().unwrap() as usize, states.len());
    let ceiling = o["all"]["ceiling"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&ceiling), "{ceiling}");
    assert!(v["evaluation"].is_null() && v["decision_relevant"].is_null());
    // Settings are chosen on the validation seeds: other states, the same
    // scenarios.
    let val = oracle("validation");
    let val_states = val["oracle"]["states"].as_array().unwrap();
    assert!(!val_states.is_empty());
    assert_ne!(
        val_states, states,
        "the validation seeds are not the test seeds"
    );
    // Without a run, a dataset cannot be rolled out.
    let bad = mdqn()
        .args(["eval", "--oracle", "--test", "no-such.sqlite"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--test sim"));
}

#[test]
fn sim_calibrate_sets_the_random_policy_beside_the_real_logs() {
    let Some(logs) = support::authors_files() else {
        return;
    };
    let out = run_ok(
        mdqn()
            .args([
                "sim",
                "calibrate",
                "--days",
                "2",
                "--steps",
                "300",
                "--logs",
            ])
            .arg(&logs),
    );
    // The real figures, counted from the authors' 14 days.
    for (what, real) in [
        ("handshakes that succeed ", "27.9 %"),
        ("(real: days 5-14 only)", "36.8 %"),
        ("right after a wave", "42.4 %"),
        ("right after a look", "38.6 %"),
        ("right after a wait", "30.3 %"),
        ("seconds a step", "7.2 s"),
    ] {
        let line = out
            .lines()
            .find(|l| l.contains(what))
            .unwrap_or_else(|| panic!("no {what:?} in {out}"));
        assert!(line.contains(real), "{line}");
    }
    assert!(out.contains("3231 handshakes"), "{out}");
}

#[test]
fn eval_makes_test_states_as_the_checkpoint_records() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    run_ok(mdqn().args(one_day_args(
        &run,
        &[
            "--set",
            "memory.depth_far_mm=2000",
            "--set",
            "policy.fusion=sum-ratio",
        ],
    )));
    let ckpt = run.join("checkpoints/latest.safetensors");
    let out = run_ok(
        mdqn()
            .args(["eval", "--seeds", "1", "--checkpoint"])
            .arg(&ckpt),
    );
    assert!(
        out.contains("depth 400–2000 mm); fusion sum-ratio"),
        "{out}"
    );
    let json: serde_json::Value = serde_json::from_str(&run_ok(
        mdqn()
            .args(["eval", "--seeds", "1", "--json", "--checkpoint"])
            .arg(&ckpt),
    ))
    .unwrap();
    // The library, on states made with the run's own depth range, fused as it acted.
    let loaded = mdqn_model::checkpoint::load(&ckpt).unwrap();
    let settings = mdqn_learn::CheckpointSettings::of(&loaded.metadata).unwrap();
    assert_eq!(settings.preprocessor.depth.far_mm, 2000.0);
    assert_eq!(settings.fusion, mdqn_model::Normalisation::SumRatio);
    let mut m = loaded.model;
    m.set_precision(settings.precision);
    let set = mdqn_learn::eval::simulator_test_set(1, &settings.preprocessor.depth).unwrap();
    let e = mdqn_learn::eval::evaluate(&mut m, &set, settings.fusion).unwrap();
    assert_eq!(json["evaluation"], serde_json::to_value(&e).unwrap());
    // All of the fusion given to depth: it decides as depth alone.
    let depth_only: serde_json::Value = serde_json::from_str(&run_ok(
        mdqn()
            .args(["eval", "--seeds", "1", "--json", "--gray-share", "0"])
            .arg("--checkpoint")
            .arg(&ckpt),
    ))
    .unwrap();
    let d = &depth_only["evaluation"];
    assert_eq!(d["fused"], d["depth"], "{d}");
    assert_eq!(depth_only["gray_share"], 0.0);
    assert_eq!(json["gray_share"], 0.5);
    let err = support::refused(
        mdqn()
            .args(["eval", "--gray-share", "1.5", "--checkpoint"])
            .arg(&ckpt),
    );
    assert!(err.contains("\"1.5\" is not a share from 0 to 1"), "{err}");
    // The curve as JSON: every episode's checkpoint, and the one validation chooses.
    let curve: serde_json::Value = serde_json::from_str(&run_ok(
        mdqn()
            .args([
                "eval",
                "--seeds",
                "1",
                "--validation-seeds",
                "1",
                "--json",
                "--curve",
            ])
            .arg(&run)
            .arg("--out")
            .arg(dir.path().join("curve")),
    ))
    .unwrap();
    let episodes = curve["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 2, "{curve}");
    assert_eq!(episodes[1]["test"]["fused"]["states"], 63);
    assert_eq!(curve["chosen_on_validation"], 1);
    // Each checkpoint also fused with a grey share fitted on validation, at
    // least as accurate there as the mean.
    let fitted = &episodes[1]["fitted"];
    let share = fitted["gray_share"].as_f64().unwrap() as f32;
    assert!(mdqn_learn::eval::GRAY_SHARES.contains(&share), "{fitted}");
    let accuracy = |e: &serde_json::Value| e["fused"]["accuracy"].as_f64().unwrap();
    assert!(
        accuracy(&fitted["validation"]) >= accuracy(&episodes[1]["validation"]),
        "{curve}"
    );
    assert_eq!(curve["chosen_with_share_on_validation"], 1);
    assert!(dir.path().join("curve/curve.png").exists());
    // The same JSON is written beside the figure.
    let written: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("curve/curve.json")).unwrap())
            .unwrap();
    assert_eq!(written, curve);
    // A run whose recorded experiment no longer matches its checkpoints is refused.
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace("depth_far_mm = 2000.0", "depth_far_mm = 2500.0"),
    )
    .unwrap();
    let out = mdqn()
        .args(["eval", "--seeds", "1", "--validation-seeds", "0", "--curve"])
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains(
                "episode_0.safetensors: its networks were trained on states preprocessed as"
            ),
        "{err}"
    );
}

/// Runs `script` in a mount namespace of its own and returns what it
/// printed, asserting that it succeeded; `None` (a skip, unless
/// MDQN_REQUIRE_MOUNTNS is set) where `probe` shows that this machine does
/// not let a test make `what`.
fn in_mount_namespace(probe: &str, script: &str, what: &str) -> Option<String> {
    let run = |script: &str| {
        Command::new("unshare")
            .args(["-m", "--propagation", "private", "--", "sh", "-c", script])
            .output()
    };
    match run(probe) {
        Ok(o) if o.status.success() => {}
        other => {
            let why = match other {
                Ok(o) => String::from_utf8_lossy(&o.stderr).to_string(),
                Err(e) => e.to_string(),
            };
            assert!(
                std::env::var_os("MDQN_REQUIRE_MOUNTNS").is_none(),
                "MDQN_REQUIRE_MOUNTNS is set but {what} cannot be made: {why}"
            );
            eprintln!("skipped: {what} cannot be made here ({why})");
            return None;
        }
    }
    let out = run(script).unwrap();
    let text = support::printed(&out);
    assert!(out.status.success(), "{text}");
    Some(text)
}

#[test]
fn a_full_disk_stops_train_with_what_to_do_and_the_same_command_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let exe = env!("CARGO_BIN_EXE_mdqn");
    let (small, scratch) = (dir.path().join("small"), dir.path().join("scratch"));
    std::fs::create_dir_all(small.join("a")).unwrap();
    std::fs::create_dir_all(small.join("b")).unwrap();
    // A day of 40 steps records about 32 MB; a checkpoint is 15.5 MB.
    let mut args = vec!["train".to_string()];
    args.extend(support::tiny_experiment(1));
    args[4] = "40".into();
    args.extend(["--eval-seeds", "0"].map(String::from));
    let train = format!("'{exe}' {}", args.join(" "));
    args[2] = "2".into();
    let train2 = format!("'{exe}' {}", args.join(" "));
    // a: the dataset fills its disk (40 MiB: the first checkpoints fit).
    // b: two days on a "network filesystem" (120 MiB) that holds the first
    // day's copy and five checkpoints (the last episode's, the latest and
    // its replacement) but not the second day's copy beside the first.
    let script = format!(
        "set -e; exec 2>&1; cd '{small}'; for d in a b; do mount -t tmpfs -o size=40m tmpfs $d; done; \
         mount -o remount,size=120m b; \
         if {train} --run a/run >a.out 2>&1; then cat a.out; exit 9; fi; cat a.out; \
         mount -o remount,size=300m a; {train} --run a/run; \
         '{exe}' dataset verify a/run/dataset.sqlite; echo '---'; \
         export MDQN_NETWORK_FS='{small}/b'; \
         if {train2} --scratch '{scratch}' --run b/run >b.out 2>&1; then cat b.out; exit 9; fi; \
         cat b.out; ls '{scratch}'/*/dataset.sqlite; cp -a '{scratch}' '{scratch}.old'; \
         mount -o remount,size=300m b; {train2} --scratch '{scratch}' --run b/run; \
         '{exe}' dataset verify b/run/dataset.sqlite; ls '{scratch}'; echo '+++'; \
         rm -rf '{scratch}'; mv '{scratch}.old' '{scratch}'; \
         {train2} --scratch '{scratch}' --run b/run; '{exe}' dataset verify b/run/dataset.sqlite",
        small = small.display(),
        scratch = scratch.display(),
    );
    let probe = format!(
        "mount -t tmpfs -o size=1m tmpfs '{d}' && mount -o remount,size=2m '{d}'",
        d = small.join("a").display()
    );
    let Some(text) = in_mount_namespace(&probe, &script, "a small tmpfs") else {
        return;
    };
    let (a, b) = text.split_once("---").unwrap();
    let (b, stale) = b.split_once("+++").unwrap();
    for part in [
        "the disk is full; make room on it and run the same command again, which continues \
         from the last recorded step",
        "a/run/",
        "from episode 1 (Generate)",
        "sound (40 steps",
    ] {
        assert!(a.contains(part), "{part:?} missing from\n{a}");
    }
    for part in [
        "b/run/dataset.sqlite: a copy of",
        "MB free; make room there and run the same command again",
        "the dataset could not be copied back; it is still in",
        "and the same command on this node (with the same scratch directory) goes on from it",
        "holds what the run recorded after its last copy back into b/run (the run stopped \
         before its copy back, or that copy failed); the run goes on from it",
        "copied the dataset back",
        "sound (80 steps",
    ] {
        assert!(b.contains(part), "{part:?} missing from\n{b}");
    }
    // The first scratch back, with its note, after a later process copied
    // back: the note no longer matches, so the run directory's copy wins.
    assert!(!stale.contains("goes on from it"), "{stale}");
    assert!(!stale.contains("copied the dataset back"), "{stale}");
    assert!(stale.contains("sound (80 steps"), "{stale}");
    // The failed copy said once; copied at the end of the first day, then
    // once by the resumed run, done, at its exit.
    assert_eq!(b.matches("make room there and run").count(), 1, "{b}");
    assert_eq!(b.matches("copied the dataset back").count(), 2, "{b}");
    assert!(
        std::fs::read_dir(&scratch).unwrap().next().is_none(),
        "scratch kept after the copy back"
    );
}

#[test]
fn a_run_on_read_only_storage_can_be_read_and_reported_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    run_ok(mdqn().args(one_day_args(&run, &[])));
    // A copy whose write-ahead log still holds commits (junk stands for them).
    let logged = dir.path().join("logged");
    std::fs::create_dir(&logged).unwrap();
    std::fs::copy(run.join("dataset.sqlite"), logged.join("dataset.sqlite")).unwrap();
    std::fs::write(logged.join("dataset.sqlite-wal"), [1u8; 64]).unwrap();
    let elsewhere = dir.path().join("elsewhere");
    let exe = env!("CARGO_BIN_EXE_mdqn");
    let ds = run.join("dataset.sqlite");
    let ckpt = run.join("checkpoints/latest.safetensors");
    // Mounted read-only in a mount namespace of its own, as a lab's shared
    // archive or a DVD would be.
    let script = format!(
        "set -e; for d in '{run}' '{logged}'; do mount --bind \"$d\" \"$d\"; mount -o remount,bind,ro \"$d\"; done; \
         ! touch '{run}/probe' 2>/dev/null; \
         '{exe}' dataset info '{ds}'; '{exe}' dataset verify '{ds}'; \
         '{exe}' eval --checkpoint '{ckpt}' --test '{ds}'; \
         '{exe}' report '{run}' --out '{elsewhere}' --seeds 1 --validation-seeds 0 --rollouts 0; \
         if '{exe}' dataset info '{logged}/dataset.sqlite' 2>'{elsewhere}/err'; then exit 9; fi; cat '{elsewhere}/err'",
        run = run.display(),
        logged = logged.display(),
        ds = ds.display(),
        ckpt = ckpt.display(),
        elsewhere = elsewhere.display(),
    );
    // Whether this machine lets a test make a read-only mount at all.
    let probe = format!(
        "mount --bind '{d}' '{d}' && mount -o remount,bind,ro '{d}'",
        d = logged.display()
    );
    let Some(text) = in_mount_namespace(&probe, &script, "a read-only mount") else {
        return;
    };
    for part in [
        "1 episodes, 8 steps",
        "sound (8 steps",
        "judged states",
        "Accuracy",
        "holds commits not yet in the file: copy the dataset with its -wal file",
    ] {
        assert!(text.contains(part), "{part:?} missing from\n{text}");
    }
    assert!(elsewhere.join("report.md").exists());
    assert!(elsewhere.join("curve.csv").exists());
    assert!(!run.join("report").exists() && !run.join("curve.csv").exists());
}

#[test]
fn a_run_starts_from_plain_pytorch_weights() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("m.safetensors");
    run_ok(mdqn().args(["init", "--seed", "11", "--out"]).arg(&ckpt));
    // As PyTorch would save them: the online weights under their names, nothing else.
    let bytes = std::fs::read(&ckpt).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let online: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(k, _)| k.starts_with("gray.") || k.starts_with("depth."))
        .collect();
    assert_eq!(online.len(), 20);
    let plain = dir.path().join("plain.safetensors");
    safetensors::serialize_to_file(online.clone(), None, &plain).unwrap();
    let run = dir.path().join("run");
    let args =
        |start: &Path, run: &Path| one_day_args(run, &["--start", &start.display().to_string()]);
    run_ok(mdqn().args(args(&plain, &run)));
    let first =
        mdqn_model::checkpoint::load(&run.join("checkpoints/episode_0.safetensors")).unwrap();
    let tensors = mdqn_model::checkpoint::tensors_of(&first.model);
    for (name, view) in &online {
        let want: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(tensors[name].1, want, "{name}");
        assert_eq!(tensors[&format!("target.{name}")].1, want, "target.{name}");
    }
    let latest = mdqn_model::checkpoint::load(&run.join("checkpoints/latest.safetensors")).unwrap();
    let streams = &latest.metadata[mdqn_model::provenance::STREAMS_KEY];
    assert!(
        streams.contains(&format!(
            "starting from {}",
            std::fs::canonicalize(&plain).unwrap().display()
        )),
        "{streams}"
    );
    // The run's start is part of its settings: another is refused.
    let err = support::refused(mdqn().args(args(&ckpt, &run)));
    assert!(err.contains("experiment.start"), "{err}");
    // A file without a trained or imported stream is no start.
    let out = mdqn()
        .args(args(&ckpt, &dir.path().join("other")))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("holds no trained or imported stream"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // It left no run behind: the retry with a good start begins.
    let other = dir.path().join("other");
    assert!(!other.join("config.toml").exists());
    run_ok(mdqn().args(args(&plain, &other)));
}

#[test]
fn sim_bench_times_a_step_its_judge_and_the_preprocessing() {
    let out = run_ok(mdqn().args(["sim", "bench", "--steps", "3"]));
    // Each figure a positive number of milliseconds.
    let ms = |prefix: &str, after: &str| -> f64 {
        let line = out
            .lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no {prefix:?} in {out}"));
        let rest = &line[line.find(after).unwrap_or_else(|| panic!("{line}")) + after.len()..];
        rest.trim_start()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let step = ms("sim step", "one core):");
    let judge = ms("sim step", "of which the judge");
    assert!(step > 0.0 && judge > 0.0, "{out}");
    assert!(ms("preprocessing both cameras", "build):") > 0.0, "{out}");
}

#[test]
fn output_into_a_closed_pipe_ends_the_command_quietly() {
    use std::os::fd::{FromRawFd, OwnedFd};
    use std::os::unix::process::ExitStatusExt;
    // As `mdqn sim list | head -0`: a pipe whose reader is gone before the
    // command starts.
    let mut fds = [0; 2];
    // SAFETY: pipe(2) fills `fds` with two new descriptors, each owned
    // here alone.
    let (read, write) = unsafe {
        assert_eq!(libc::pipe(fds.as_mut_ptr()), 0);
        (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1]))
    };
    drop(read);
    let child = mdqn()
        .args(["sim", "list"])
        .stdout(std::process::Stdio::from(write))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{err}");
}
