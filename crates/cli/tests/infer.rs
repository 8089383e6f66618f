//! `mdqn infer` computes what the learner computed: the same preprocessing
//! (the run's depth range, recorded in each checkpoint) and only the
//! streams the checkpoint records as learned.

use std::path::Path;
use std::process::Command;

mod support;

use support::{mdqn, run_ok};

/// A one-day run of a few steps in the simulator.
fn tiny_run(run: &Path, extra: &[&str]) {
    let mut cmd = mdqn();
    cmd.args([
        "train",
        "--episodes",
        "1",
        "--steps",
        "4",
        "--seed",
        "5",
        "--eval-seeds",
        "0",
    ]);
    for s in [
        "training.minibuffer=4",
        "training.minibatch=2",
        "training.experience_replays=1",
        // Not the paper's range, so that a default one would show.
        "memory.depth_near_mm=300",
        "memory.depth_far_mm=6000",
    ]
    .iter()
    .chain(extra)
    {
        cmd.args(["--set", s]);
    }
    run_ok(cmd.arg("--run").arg(run));
}

/// `mdqn infer --json` of one step.
fn infer(ckpt: &Path, state: &Path, step: i64, extra: &[&str]) -> serde_json::Value {
    let out = run_ok(
        mdqn()
            .args([
                "infer",
                "--json",
                "--step",
                &step.to_string(),
                "--checkpoint",
            ])
            .arg(ckpt)
            .arg("--state")
            .arg(state)
            .args(extra),
    );
    serde_json::from_str(&out).unwrap()
}

fn values(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap_or_else(|| panic!("{v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The run's day 1 exported in the authors' layout, both cameras' frames
/// in one directory as `infer` reads them.
fn exported_day(run: &Path, out: &Path) -> std::path::PathBuf {
    let export = out.join("export");
    run_ok(
        mdqn()
            .args(["dataset", "export"])
            .arg(run.join("dataset.sqlite"))
            .args(["--layout", "deephri", "--out"])
            .arg(&export),
    );
    let state = out.join("state");
    std::fs::create_dir_all(&state).unwrap();
    for sub in ["Depth", "RGB"] {
        let dir = export.join("dataset").join(sub).join("ep1");
        for f in std::fs::read_dir(&dir).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), state.join(f.file_name())).unwrap();
        }
    }
    state
}

#[test]
fn infer_on_exported_frames_gives_the_q_values_the_learner_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    tiny_run(&run, &[]);
    let state = exported_day(&run, dir.path());
    // Day 1 acted with the initial network, episode_0.
    let ckpt = run.join("checkpoints/episode_0.safetensors");
    let ds = mdqn_data::Dataset::open_read_only(&run.join("dataset.sqlite")).unwrap();
    let mut worst = 0.0f32;
    for step in ds.steps_of(1).unwrap() {
        let rec = ds.load_step(1, step).unwrap();
        assert!(rec.depth[0].bits == 16, "the simulator's depth is 16-bit");
        let want = rec.decision.expect("the learner records its Q-values");
        let got = infer(&ckpt, &state, step, &[]);
        for (cam, w) in [("gray", &want.q_gray), ("depth", &want.q_depth)] {
            let w = w.as_ref().expect("both streams");
            let g = values(&got[cam]);
            assert_eq!(g.len(), 4);
            for (a, b) in g.iter().zip(w) {
                worst = worst.max((a - b).abs());
                assert!(
                    (a - b).abs() <= 1e-5,
                    "step {step}, {cam}: infer {g:?}, the learner {w:?}"
                );
            }
        }
        for (a, b) in values(&got["fused"]).iter().zip(&want.q_fused) {
            assert!((a - b).abs() <= 1e-5, "step {step}, fused");
        }
        assert!(
            got["preprocessing"].as_str().unwrap().contains("6000"),
            "{got}"
        );
    }
    eprintln!("largest |infer − recorded| over both streams: {worst:e}");
}

#[test]
fn a_stream_never_trained_is_left_out_or_refused_unless_asked() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    tiny_run(&run, &["experiment.streams=\"depth\""]);
    // A state with both cameras: the run's exported depth, and grey frames.
    let state = dir.path().join("state");
    std::fs::create_dir_all(&state).unwrap();
    let export = dir.path().join("export");
    run_ok(
        mdqn()
            .args(["dataset", "export"])
            .arg(run.join("dataset.sqlite"))
            .args(["--layout", "deephri", "--out"])
            .arg(&export),
    );
    // Again into the same directory (the authors' files, say): refused.
    let actions = export.join("files/action_history.dat");
    std::fs::write(&actions, b"theirs").unwrap();
    let err = support::refused(
        mdqn()
            .args(["dataset", "export"])
            .arg(run.join("dataset.sqlite"))
            .args(["--layout", "deephri", "--out"])
            .arg(&export),
    );
    assert!(
        err.contains("exists and is not an empty directory"),
        "{err}"
    );
    assert_eq!(std::fs::read(&actions).unwrap(), b"theirs");
    for f in std::fs::read_dir(export.join("dataset/Depth/ep1")).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), state.join(f.file_name())).unwrap();
        let grey = f.file_name().to_string_lossy().replace("depth_", "image_");
        let frame = mdqn_frames::Frame {
            width: 320,
            height: 240,
            bits: 8,
            pixels: (0..320 * 240).map(|p| (p % 251) as u16).collect(),
        };
        mdqn_frames::write_png(&state.join(grey), &frame).unwrap();
    }
    let ckpt = run.join("checkpoints/latest.safetensors");
    // The grey stream was never trained: the decision is the depth stream's alone.
    let got = infer(&ckpt, &state, 1, &[]);
    assert!(got["gray"].is_null(), "{got}");
    assert_eq!(values(&got["fused"]).len(), 4);
    let notes = got["notes"].to_string();
    assert!(notes.contains("gray stream is untrained"), "{notes}");
    assert!(got["streams"]["depth"]
        .as_str()
        .unwrap()
        .starts_with("trained"));
    // Asked, it fuses both.
    let both = infer(&ckpt, &state, 1, &["--untrained"]);
    assert_eq!(values(&both["gray"]).len(), 4);
    // The text output says so too.
    let text = run_ok(
        mdqn()
            .args(["infer", "--step", "1", "--checkpoint"])
            .arg(&ckpt)
            .arg("--state")
            .arg(&state),
    );
    assert!(text.contains("left out of the decision"), "{text}");
    // A checkpoint of untrained streams only is refused, saying what to do.
    let init = dir.path().join("init.safetensors");
    run_ok(mdqn().args(["init", "--out"]).arg(&init));
    let out: std::process::Output = Command::new(env!("CARGO_BIN_EXE_mdqn"))
        .args(["infer", "--step", "1", "--checkpoint"])
        .arg(&init)
        .arg("--state")
        .arg(&state)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("untrained") && err.contains("--untrained"),
        "{err}"
    );
    infer(&init, &state, 1, &["--untrained"]);
    // The authors' depth stream imported beside a random grey one (where
    // their files are present): the decision is the depth stream's.
    let Some(authors) = support::authors_files() else {
        return;
    };
    let model = authors.join("model_cpu.net");
    let imported = dir.path().join("imported.safetensors");
    run_ok(
        mdqn()
            .args(["import", "torch7"])
            .arg(&model)
            .args(["--stream", "depth", "--into"])
            .arg(&imported),
    );
    let got = infer(&imported, &state, 1, &[]);
    assert!(got["gray"].is_null(), "{got}");
    assert!(got["streams"]["depth"]
        .as_str()
        .unwrap()
        .contains("model_cpu.net"));
    assert!(got["notes"]
        .to_string()
        .contains("gray stream is untrained"));
}
