//! The authors' layout (the real logs where present; export and import of
//! our own), and the replay memory.

mod common;

use std::path::PathBuf;

use mdqn_data::replay::{Camera, ReplayConfig, ReplayMemory, Storage, StoredStep, STATE_BYTES};
use mdqn_data::{deephri, Dataset, EpisodeMeta, RewardRule};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn fixtures() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/deephri");
    if p.join("action_history.dat").exists() {
        Some(p)
    } else {
        assert!(
            std::env::var_os("MDQN_REQUIRE_FIXTURES").is_none(),
            "MDQN_REQUIRE_FIXTURES is set but {} is missing",
            p.display()
        );
        eprintln!(
            "skipping: {} is absent (the shared fixtures are not here)",
            p.display()
        );
        None
    }
}

#[test]
fn the_real_logs_import_with_their_per_day_counts() {
    let Some(root) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(&dir.path().join("logs.sqlite")).unwrap();
    let reports = deephri::import(&root, &mut ds, &RewardRule::default(), true, |_, _| {}).unwrap();
    assert_eq!(reports.len(), 14);
    let actions = deephri::read_history(&root.join("action_history.dat")).unwrap();
    let rewards = deephri::read_history(&root.join("reward_history.dat")).unwrap();
    let eps = ds.episodes().unwrap();
    for (d, rep) in reports.iter().enumerate() {
        assert_eq!(rep.actions, actions[d].len());
        assert_eq!(rep.rewards, rewards[d].len());
        assert_eq!(eps[d].steps as usize, rep.imported);
        // Disagreeing days are reported, and their extra values kept.
        if actions[d].len() != rewards[d].len() {
            assert!(!rep.problems.is_empty());
            let notes: serde_json::Value = serde_json::from_str(&eps[d].meta.notes).unwrap();
            let kept = notes["unmatched"]["actions"].as_array().unwrap().len()
                + notes["unmatched"]["rewards"].as_array().unwrap().len();
            assert_eq!(kept, actions[d].len().abs_diff(rewards[d].len()));
        }
    }
    let total: i64 = eps.iter().map(|e| e.steps).sum();
    // The paper: 13 938 steps over 14 days.
    assert!((13_000..=14_500).contains(&total), "{total} steps");
    assert!(ds.verify().unwrap().is_empty());
    // The two logs swapped: refused, nothing imported.
    let swapped = dir.path().join("swapped");
    std::fs::create_dir(&swapped).unwrap();
    for (from, to) in [
        ("action_history.dat", "reward_history.dat"),
        ("reward_history.dat", "action_history.dat"),
    ] {
        std::fs::copy(root.join(from), swapped.join(to)).unwrap();
    }
    let mut ds = Dataset::create(&dir.path().join("swapped.sqlite")).unwrap();
    let e =
        deephri::import(&swapped, &mut ds, &RewardRule::default(), true, |_, _| {}).unwrap_err();
    assert!(e.is_bad_input());
    let e = e.to_string();
    assert!(
        e.contains("action_history.dat: ") && e.contains("look swapped"),
        "{e}"
    );
    assert!(ds.episodes().unwrap().is_empty());
}

#[test]
fn export_to_the_authors_layout_and_import_back_identical() {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(&dir.path().join("a.sqlite")).unwrap();
    let rule = RewardRule::default();
    for ep in 1..=2 {
        ds.add_episode(
            Some(ep),
            &EpisodeMeta {
                environment: "test".into(),
                reward_rule: rule.describe(),
                ..Default::default()
            },
        )
        .unwrap();
        for s in 1..=3 {
            let mut st = common::step(ep, s, 80, 60);
            st.decision = None;
            st.started_at = None;
            st.ended_at = None;
            st.terminal = s == 3;
            ds.record_step(&st).unwrap();
        }
    }
    let out = dir.path().join("export");
    deephri::export(&ds, &out, |_, _| {}).unwrap();
    assert!(out.join("dataset/Depth/ep2/depth_3_8.png").exists());
    assert!(out.join("dataset/RGB/ep1/image_1_1.png").exists());
    let mut back = Dataset::create(&dir.path().join("b.sqlite")).unwrap();
    let reports = deephri::import(&out, &mut back, &rule, false, |_, _| {}).unwrap();
    assert!(reports
        .iter()
        .all(|r| r.problems.is_empty() && r.with_depth == 3 && r.with_gray == 3));
    for ep in 1..=2 {
        for s in 1..=3 {
            assert_eq!(back.load_step(ep, s).unwrap(), ds.load_step(ep, s).unwrap());
        }
    }
}

fn stored(episode: i64, action: u8, ends: bool, fill: u8) -> StoredStep {
    StoredStep {
        episode,
        gray: Some(vec![fill; STATE_BYTES].into_boxed_slice()),
        depth: Some(vec![fill / 2; STATE_BYTES].into_boxed_slice()),
        action,
        reward: fill as f32,
        ends_episode: ends,
    }
}

#[test]
fn replay_memory_links_states_and_evicts_the_oldest() {
    let cfg = ReplayConfig {
        capacity: 5,
        ..ReplayConfig::default()
    };
    let mut m = ReplayMemory::new(cfg);
    // Two episodes of three steps.
    for (i, (ep, ends)) in [
        (1, false),
        (1, false),
        (1, true),
        (2, false),
        (2, false),
        (2, true),
    ]
    .into_iter()
    .enumerate()
    {
        m.push(stored(ep, (i % 4) as u8, ends, i as u8 * 10));
    }
    assert_eq!(m.len_steps(), 6);
    assert_eq!(m.len(), 6, "day ends are terminal transitions");
    let b = m.batch(&[0, 2], Camera::Gray).unwrap();
    // Transition 0's next state is step 1's state; step 2 ends its day.
    assert_eq!(b.next_states[0], 10.0 / 255.0);
    assert!(b.terminal[1] && b.next_states[STATE_BYTES..].iter().all(|&v| v == 0.0));
    assert_eq!(b.rewards, vec![0.0, 20.0]);
    m.push(stored(3, 0, false, 60));
    assert_eq!(m.len_steps(), 6, "N + 1 steps kept for N transitions");
    assert_eq!(m.step(0).reward, 10.0, "the oldest step went first");
    assert_eq!(m.len(), 5, "the newest step has no next state yet");
    // The original's switch: day ends bootstrap from the next day's first step.
    let mut o = ReplayMemory::new(ReplayConfig {
        day_end_terminal: false,
        ..cfg
    });
    for (ep, ends) in [(1, false), (1, true), (2, false)] {
        o.push(stored(ep, 0, ends, ep as u8));
    }
    assert!(!o.terminal(1));
    assert_eq!(
        o.batch(&[1], Camera::Depth).unwrap().next_states[0],
        1.0 / 255.0
    );
    // Memory per transition stays within 1.1× one state pair.
    assert!(m.bytes_per_transition() <= 1.1 * (2 * STATE_BYTES) as f64);
}

#[test]
fn minibuffers_are_distinct_reproducible_and_consumed_without_replacement() {
    let mut m = ReplayMemory::new(ReplayConfig {
        capacity: 100,
        ..ReplayConfig::default()
    });
    for i in 0..100 {
        m.push(StoredStep {
            episode: 1,
            gray: None,
            depth: None,
            action: 0,
            reward: i as f32,
            ends_episode: i == 99,
        });
    }
    let a = m.minibuffer(40, &mut ChaCha8Rng::seed_from_u64(3));
    let b = m.minibuffer(40, &mut ChaCha8Rng::seed_from_u64(3));
    assert_eq!(a, b);
    let mut seen = a.positions.clone();
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen.len(), 40);
    let batches: Vec<&[usize]> = a.minibatches(25).collect();
    assert_eq!(
        batches.iter().map(|b| b.len()).collect::<Vec<_>>(),
        vec![25, 15]
    );
    // More than the memory holds: everything once.
    assert_eq!(
        m.minibuffer(2000, &mut ChaCha8Rng::seed_from_u64(1))
            .positions
            .len(),
        100
    );
}

#[test]
fn replay_loads_a_dataset_with_preprocessed_states() {
    let dir = tempfile::tempdir().unwrap();
    let ds = recorded(dir.path(), 5, false);
    let mut m = ReplayMemory::new(ReplayConfig::default());
    let n = m
        .load(&ds, &[], Some(&RewardRule::with_penalty(-0.5)), |_| {})
        .unwrap();
    assert_eq!(n, 5);
    assert!(m.has(Camera::Gray) && m.has(Camera::Depth));
    assert!(m.step(4).ends_episode && !m.step(3).ends_episode);
    assert_eq!(m.step(2).reward, 1.0); // raw 55 at step 3: a success
    assert_eq!(m.step(1).reward, 0.0);
    // States are Torch7-scaled frames, quantised.
    let want =
        mdqn_frames::preprocess_u8(&common::step(1, 2, 320, 240).gray, 198, &Default::default());
    assert_eq!(m.step(1).gray.unwrap(), &want[..]);
}

fn recorded(dir: &std::path::Path, steps: i64, prepared: bool) -> Dataset {
    let mut ds = Dataset::create(&dir.join("s.sqlite")).unwrap();
    ds.add_episode(
        Some(1),
        &EpisodeMeta {
            environment: "test".into(),
            reward_rule: "x".into(),
            ..Default::default()
        },
    )
    .unwrap();
    let cfg = ReplayConfig::default();
    let prep = cfg.preprocessing();
    for s in 1..=steps {
        let mut st = common::step(1, s, 320, 240);
        st.terminal = s == steps;
        let stored =
            StoredStep::from_frames(1, &st.gray, &st.depth, 0, 0.0, false, &cfg.depth_range);
        let p = stored.prepared(&prep);
        ds.record_step_prepared(&st, prepared.then_some(&p), None)
            .unwrap();
    }
    ds
}

fn loaded(ds: &Dataset, cfg: ReplayConfig) -> Vec<StoredStep> {
    let mut m = ReplayMemory::new(cfg);
    m.load(ds, &[], None, |_| {}).unwrap();
    (0..m.len_steps()).map(|i| m.step(i).to_owned()).collect()
}

#[test]
fn prepared_states_load_exactly_as_the_native_frames_do() {
    let dir = tempfile::tempdir().unwrap();
    let ds = recorded(dir.path(), 6, true);
    assert_eq!(ds.state_counts().unwrap().0, 6);
    let cached = loaded(&ds, ReplayConfig::default());
    // Another depth range names another preprocessing: the cache is not
    // used, the frames are decoded and scaled again.
    let other = ReplayConfig {
        depth_range: mdqn_frames::DepthRange {
            near_mm: 500.0,
            far_mm: 4000.0,
        },
        ..Default::default()
    };
    assert_ne!(
        other.preprocessing(),
        ReplayConfig::default().preprocessing()
    );
    std::fs::create_dir(dir.path().join("plain")).unwrap();
    let plain = recorded(&dir.path().join("plain"), 6, false);
    assert_eq!(plain.state_counts().unwrap().0, 0);
    assert_eq!(cached, loaded(&plain, ReplayConfig::default()));
    assert_ne!(cached, loaded(&ds, other));
    assert!(ds.verify().unwrap().is_empty());
}

#[test]
fn prepare_fills_the_cache_of_a_dataset_recorded_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = recorded(dir.path(), 70, false);
    let before = loaded(&ds, ReplayConfig::default());
    let mut calls = Vec::new();
    let n = mdqn_data::replay::prepare_states(&mut ds, &ReplayConfig::default(), |d, all| {
        calls.push((d, all))
    })
    .unwrap();
    assert_eq!(n, 70);
    assert_eq!(calls, vec![(64, 70), (70, 70)]);
    assert_eq!(ds.state_counts().unwrap().0, 70);
    assert_eq!(before, loaded(&ds, ReplayConfig::default()));
    // Nothing left to do the second time.
    assert_eq!(
        mdqn_data::replay::prepare_states(&mut ds, &ReplayConfig::default(), |_, _| {}).unwrap(),
        0
    );
}

#[test]
fn a_version_1_dataset_reads_as_it_is_and_upgrades_when_opened_for_writing() {
    let dir = tempfile::tempdir().unwrap();
    let path = {
        let ds = recorded(dir.path(), 3, false);
        ds.path().to_path_buf()
    };
    // What mdqn wrote before the states cache.
    rusqlite::Connection::open(&path)
        .unwrap()
        .execute_batch("DROP TABLE states; DROP TABLE judgements; PRAGMA user_version = 1;")
        .unwrap();
    let ro = Dataset::open_read_only(&path).unwrap();
    assert_eq!(ro.state_counts().unwrap(), (0, 0));
    assert_eq!(loaded(&ro, ReplayConfig::default()).len(), 3);
    drop(ro);
    let mut rw = Dataset::open(&path).unwrap();
    assert_eq!(
        mdqn_data::replay::prepare_states(&mut rw, &ReplayConfig::default(), |_, _| {}).unwrap(),
        3
    );
    drop(rw);
    let version: i64 = rusqlite::Connection::open(&path)
        .unwrap()
        .query_row("PRAGMA user_version", [], |r| r.get(0))
        .unwrap();
    assert_eq!(version, mdqn_data::dataset::SCHEMA_VERSION);
    // The upgrade brought the judgements table too.
    let mut rw = Dataset::open(&path).unwrap();
    rw.add_judgements(&[(1, 2, judgement("ann", 0b0001))])
        .unwrap();
    assert_eq!(rw.judgements().unwrap().len(), 1);
}

fn judgement(judge: &str, appropriate: u8) -> mdqn_data::Judgement {
    mdqn_data::Judgement {
        judge: judge.into(),
        appropriate,
        note: format!("{judge}'s note"),
    }
}

#[test]
fn a_version_2_dataset_has_no_judgements_until_opened_for_writing() {
    let dir = tempfile::tempdir().unwrap();
    let path = recorded(dir.path(), 2, true).path().to_path_buf();
    rusqlite::Connection::open(&path)
        .unwrap()
        .execute_batch("DROP TABLE judgements; PRAGMA user_version = 2;")
        .unwrap();
    let ro = Dataset::open_read_only(&path).unwrap();
    assert!(ro.judgements().unwrap().is_empty());
    assert_eq!(ro.state_counts().unwrap().0, 2);
    drop(ro);
    let mut rw = Dataset::open(&path).unwrap();
    rw.add_judgements(&[(1, 1, judgement("bo", 0b1000))])
        .unwrap();
    assert_eq!(rw.judgements().unwrap()[0].2, judgement("bo", 0b1000));
}

#[test]
fn judgements_are_stored_with_their_step_replaced_per_judge_and_all_or_none() {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = recorded(dir.path(), 3, false);
    // Recorded with its step, in the same transaction.
    let mut st = common::step(1, 4, 64, 48);
    st.terminal = true;
    ds.record_step_prepared(&st, None, Some(&judgement("simulator", 0b0101)))
        .unwrap();
    ds.add_judgements(&[
        (1, 1, judgement("ann", 0b0001)),
        (1, 1, judgement("bo", 0b0011)),
    ])
    .unwrap();
    // Ann changes her mind: her verdict is replaced, Bo's kept.
    ds.add_judgements(&[(1, 1, judgement("ann", 0b0100))])
        .unwrap();
    let all = ds.judgements().unwrap();
    assert_eq!(
        all,
        vec![
            (1, 1, judgement("ann", 0b0100)),
            (1, 1, judgement("bo", 0b0011)),
            (1, 4, judgement("simulator", 0b0101)),
        ]
    );
    let path = ds.path().display().to_string();
    // A step that does not exist: an error naming it, and nothing of the
    // batch stored.
    let err = ds
        .add_judgements(&[(1, 2, judgement("cy", 1)), (1, 9, judgement("cy", 1))])
        .unwrap_err()
        .to_string();
    assert!(err.contains(&path) && err.contains("1/9"), "{err}");
    // No action, or more than the four, or no judge: refused.
    for bad in [judgement("cy", 0), judgement("cy", 16), judgement(" ", 1)] {
        let err = ds.add_judgements(&[(1, 2, bad)]).unwrap_err().to_string();
        assert!(err.contains("step 1/2"), "{err}");
    }
    let mut st = common::step(1, 5, 64, 48);
    st.terminal = true;
    assert!(ds
        .record_step_prepared(&st, None, Some(&judgement("simulator", 0)))
        .is_err());
    assert!(
        ds.load_step(1, 5).is_err(),
        "the step was stored without its judgement"
    );
    assert_eq!(ds.judgements().unwrap().len(), 3);
    assert!(ds.verify().unwrap().is_empty());
}

#[test]
fn a_corrupt_prepared_state_is_reported_with_the_file_and_step() {
    let dir = tempfile::tempdir().unwrap();
    let path = recorded(dir.path(), 3, true).path().to_path_buf();
    rusqlite::Connection::open(&path)
        .unwrap()
        .execute(
            "UPDATE states SET data = x'00010203' WHERE step = 2 AND camera = 'depth'",
            [],
        )
        .unwrap();
    let ds = Dataset::open_read_only(&path).unwrap();
    let problems = ds.verify().unwrap();
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert!(problems[0].contains("episode 1, step 2: preprocessed depth state"));
    let mut m = ReplayMemory::new(ReplayConfig::default());
    let err = m.load(&ds, &[], None, |_| {}).unwrap_err().to_string();
    assert!(err.contains(&path.display().to_string()), "{err}");
    assert!(err.contains("episode 1, step 2"), "{err}");
}

#[test]
fn a_compressed_memory_holds_and_batches_exactly_what_a_raw_one_does() {
    use mdqn_data::replay::Storage;
    let dir = tempfile::tempdir().unwrap();
    // Recorded with their states (kept as loaded) and without (compressed
    // by the memory itself).
    for prepared in [true, false] {
        let sub = dir.path().join(format!("prepared_{prepared}"));
        std::fs::create_dir(&sub).unwrap();
        let ds = recorded(&sub, 6, prepared);
        let cfg = |storage| ReplayConfig {
            storage,
            ..ReplayConfig::default()
        };
        let mut raw = ReplayMemory::new(cfg(Storage::Raw));
        let mut packed = ReplayMemory::new(cfg(Storage::Compressed));
        raw.load(&ds, &[], None, |_| {}).unwrap();
        packed.load(&ds, &[], None, |_| {}).unwrap();
        assert_eq!(packed.len_steps(), 6);
        for p in 0..6 {
            assert_eq!(packed.step(p), raw.step(p), "step {p}");
        }
        for cam in [Camera::Gray, Camera::Depth] {
            let positions = [4, 0, 2, 5];
            assert_eq!(packed.batch(&positions, cam), raw.batch(&positions, cam));
            assert_eq!(
                packed.batch_without_next(&positions, cam),
                raw.batch_without_next(&positions, cam)
            );
            // Decoded in parallel, each state into its own place: the
            // stored bytes through `input_value`, zeros after a terminal.
            let four = rayon::ThreadPoolBuilder::new()
                .num_threads(4)
                .build()
                .unwrap();
            let b = four.install(|| packed.batch(&positions, cam)).unwrap();
            let unit = |p: usize| -> Vec<f32> {
                let bytes = packed.state(p, cam).unwrap();
                bytes.iter().map(|&v| mdqn_frames::input_value(v)).collect()
            };
            for (i, &p) in positions.iter().enumerate() {
                let at = i * STATE_BYTES..(i + 1) * STATE_BYTES;
                assert!(b.states[at.clone()] == unit(p)[..], "state {p}");
                let next = if packed.terminal(p) {
                    vec![0.0; STATE_BYTES]
                } else {
                    unit(p + 1)
                };
                assert!(b.next_states[at] == next[..], "next state of {p}");
            }
            let recycled = vec![f32::NAN; positions.len() * STATE_BYTES];
            let r = four
                .install(|| packed.batch_without_next_into(&positions, cam, recycled))
                .unwrap();
            assert!(r.states == b.states && r.next_states.is_empty());
        }
        // Frames of a camera scene: several times smaller, and within what
        // a sweep plans for a compressed state (two per transition).
        let (r, c) = (raw.bytes_per_transition(), packed.bytes_per_transition());
        assert!(c < r / 2.0, "compressed {c} bytes a transition, raw {r}");
        let planned = 2 * Storage::Compressed.state_bytes_planned();
        assert!(
            c <= planned as f64,
            "compressed {c} bytes a transition, planned {planned}"
        );
    }
    // Pushed steps, their slots reused once the memory is full.
    let cfg = |storage| ReplayConfig {
        capacity: 3,
        storage,
        ..ReplayConfig::default()
    };
    let (mut raw, mut packed) = (
        ReplayMemory::new(cfg(Storage::Raw)),
        ReplayMemory::new(cfg(Storage::Compressed)),
    );
    for i in 0..7u8 {
        let mut s = stored(1 + i as i64 / 3, i % 4, i % 3 == 2, i * 30);
        // Rows with structure, not one value.
        for (k, v) in s.gray.as_mut().unwrap().iter_mut().enumerate() {
            *v = (k as u8).wrapping_mul(i + 1) ^ (k / 198) as u8;
        }
        raw.push(s.clone());
        packed.push(s);
    }
    assert_eq!(packed.len_steps(), 4);
    for p in 0..4 {
        assert_eq!(packed.step(p), raw.step(p), "step {p}");
    }
    assert_eq!(
        packed.batch(&[0, 1, 2], Camera::Gray),
        raw.batch(&[0, 1, 2], Camera::Gray)
    );
}

#[test]
fn every_state_byte_reaches_the_network_as_acting_sees_it() {
    // Learning's minibatches (raw and compressed memory) and acting's input
    // map each byte through one function; a second copy of v / 255 (say
    // v · (1/255), which differs in the last bit for 126 of the 256 bytes)
    // would have the networks learn from other floats than they act on.
    let bytes: Vec<u8> = (0..STATE_BYTES).map(|i| (i * 7 % 256) as u8).collect();
    let acting = mdqn_frames::Preprocessor::new(Default::default()).to_input(&bytes);
    for v in 0..=255u8 {
        assert_eq!(mdqn_frames::input_value(v), v as f32 / 255.0, "byte {v}");
    }
    for storage in [Storage::Raw, Storage::Compressed] {
        let mut m = ReplayMemory::new(ReplayConfig {
            capacity: 4,
            storage,
            ..ReplayConfig::default()
        });
        for ends in [false, true] {
            let mut s = stored(1, 0, ends, 0);
            s.gray = Some(bytes.clone().into_boxed_slice());
            s.depth = Some(bytes.clone().into_boxed_slice());
            m.push(s);
        }
        for cam in [Camera::Gray, Camera::Depth] {
            let b = m.batch(&[0], cam).unwrap();
            assert!(b.states == acting, "{storage:?} {cam:?}: states");
            assert!(b.next_states == acting, "{storage:?} {cam:?}: next states");
        }
    }
}
