//! Datasets on real files: round trip, frames stored once, a full disk, a
//! read-only open, a corrupt file, and a recorder killed with SIGKILL 50 times.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use mdqn_data::{Dataset, EpisodeMeta, RewardRule};

fn meta() -> EpisodeMeta {
    EpisodeMeta {
        environment: "test".into(),
        reward_rule: RewardRule::default().describe(),
        place: Some("lab".into()),
        ..EpisodeMeta::default()
    }
}

#[test]
fn steps_round_trip_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.sqlite");
    let mut ds = Dataset::create(&p).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    for s in 1..=4 {
        ds.record_step(&common::step(1, s, 320, 240)).unwrap();
    }
    drop(ds);
    let ds = Dataset::open_read_only(&p).unwrap();
    for s in 1..=4 {
        assert_eq!(ds.load_step(1, s).unwrap(), common::step(1, s, 320, 240));
    }
    assert!(ds.verify().unwrap().is_empty());
    let eps = ds.episodes().unwrap();
    assert_eq!(eps[0].steps, 4);
    assert_eq!(eps[0].actions, [1, 1, 1, 1]);
    assert_eq!((eps[0].successes, eps[0].failures), (1, 0));
    assert_eq!(eps[0].meta.place.as_deref(), Some("lab"));
}

#[test]
fn frames_are_stored_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(&dir.path().join("d.sqlite")).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    let a = common::step(1, 1, 64, 48);
    let mut b = a.clone();
    b.step = 2;
    b.depth = common::step(1, 2, 64, 48).depth;
    ds.record_step(&a).unwrap();
    ds.record_step(&b).unwrap();
    let (distinct, _, refs) = ds.frame_counts().unwrap();
    assert_eq!(
        (distinct, refs),
        (24, 32),
        "grey frames shared by both steps are stored once"
    );
    assert_eq!(ds.load_step(1, 2).unwrap(), b);
}

#[test]
fn a_full_disk_loses_nothing_committed() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("full.sqlite");
    let mut ds = Dataset::create(&p).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    ds.limit_pages(400).unwrap();
    let mut committed = 0;
    let err = loop {
        match ds.record_step(&common::step(1, committed + 1, 160, 120)) {
            Ok(()) => committed += 1,
            Err(e) => break e,
        }
        assert!(committed < 1000, "the page limit never hit");
    };
    let msg = err.to_string();
    assert!(msg.contains("full.sqlite") && msg.contains("full"), "{msg}");
    assert!(err.is_disk_full(), "{err:?}");
    drop(ds);
    let ds = Dataset::open(&p).unwrap();
    assert_eq!(ds.steps_of(1).unwrap().len() as i64, committed);
    for s in 1..=committed {
        assert_eq!(ds.load_step(1, s).unwrap(), common::step(1, s, 160, 120));
    }
    assert!(ds.verify().unwrap().is_empty());
}

#[test]
fn the_room_left_is_what_df_reports() {
    let dir = tempfile::tempdir().unwrap();
    let ds = Dataset::create(&dir.path().join("d.sqlite")).unwrap();
    let out = Command::new("df")
        .args(["--output=avail", "-B1"])
        .arg(dir.path())
        .output()
        .expect("df");
    let text = String::from_utf8(out.stdout).unwrap();
    let theirs: u64 = text.lines().nth(1).unwrap().trim().parse().unwrap();
    let ours = ds.room_bytes().expect("statvfs");
    // Other writers on the machine move both a little between the calls.
    assert!(
        ours.abs_diff(theirs) < 64 << 20,
        "{ours} against df's {theirs}"
    );
}

#[test]
fn read_only_and_corrupt_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ro.sqlite");
    Dataset::create(&p)
        .unwrap()
        .add_episode(Some(1), &meta())
        .unwrap();
    let mut ro = Dataset::open_read_only(&p).unwrap();
    let refused = ro.record_step(&common::step(1, 1, 32, 24)).unwrap_err();
    assert!(!refused.is_disk_full(), "{refused:?}");
    let e = refused.to_string();
    assert!(e.contains("ro.sqlite") && e.contains("readonly"), "{e}");

    let bad = dir.path().join("corrupt.sqlite");
    std::fs::write(&bad, vec![0x5a; 8192]).unwrap();
    let e = Dataset::open(&bad)
        .err()
        .expect("a corrupt file must not open")
        .to_string();
    assert!(
        e.contains("corrupt.sqlite") && e.contains("not a database"),
        "{e}"
    );

    let e = Dataset::open(&dir.path().join("absent.sqlite"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("absent.sqlite"), "{e}");
    assert!(Dataset::create(&p).is_err(), "create refuses to overwrite");
}

/// The child side of the kill test: records steps of episode 1 from where
/// the dataset left off, until it is killed. Runs only inside the child.
#[test]
#[ignore = "entry point of the recorder child of recorder_killed_50_times_loses_at_most_the_step_in_flight"]
fn recorder_child() {
    let Ok(path) = std::env::var("MDQN_RECORDER_CHILD") else {
        return;
    };
    let p = std::path::PathBuf::from(path);
    let mut ds = Dataset::open_or_create(&p).unwrap();
    if ds.episodes().unwrap().is_empty() {
        ds.add_episode(Some(1), &meta()).unwrap();
    }
    let mut next = ds.last_step(1).unwrap().unwrap_or(0) + 1;
    loop {
        ds.record_step(&common::step(1, next, 320, 240)).unwrap();
        next += 1;
    }
}

#[test]
fn recorder_killed_50_times_loses_at_most_the_step_in_flight() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("killed.sqlite");
    let exe = std::env::current_exe().unwrap();
    let mut rng_state = 0x1234_5678u64;
    let mut rand = || {
        rng_state ^= rng_state << 13;
        rng_state ^= rng_state >> 7;
        rng_state ^= rng_state << 17;
        rng_state
    };
    let mut last = 0;
    let mut grew = 0;
    for kill in 0..50 {
        let mut child = Command::new(&exe)
            .args([
                "--exact",
                "recorder_child",
                "--include-ignored",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("MDQN_RECORDER_CHILD", &p)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Kill at a random moment: before it opens, while it writes, between steps.
        let wait = Duration::from_millis(5 + rand() % 120);
        let t = Instant::now();
        while t.elapsed() < wait {
            if let Ok(Some(status)) = child.try_wait() {
                panic!("recorder exited by itself ({status}) before kill {kill}");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let ds = Dataset::open_read_only(&p).or_else(|_| Dataset::open_read_only(&p));
        let Ok(ds) = ds else { continue }; // killed before the file existed
        let steps = ds.steps_of(1).unwrap_or_default();
        let n = steps.len() as i64;
        assert_eq!(
            steps,
            (1..=n).collect::<Vec<_>>(),
            "steps are contiguous after kill {kill}"
        );
        assert!(n >= last, "kill {kill} lost committed steps: {last} -> {n}");
        if n > last {
            grew += 1;
        }
        // Every committed step, bit for bit (only the new ones each time).
        for s in last + 1..=n {
            assert_eq!(
                ds.load_step(1, s).unwrap(),
                common::step(1, s, 320, 240),
                "step {s} after kill {kill}"
            );
        }
        last = n;
    }
    let ds = Dataset::open(&p).unwrap();
    assert!(ds.verify().unwrap().is_empty());
    assert!(
        grew >= 10 && last >= 20,
        "the recorder made too little progress to test anything ({last} steps, grew {grew} times)"
    );
    eprintln!("kill test: 50 kills, {last} steps committed and intact");
}

#[test]
fn an_empty_file_or_a_directory_is_named_for_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.sqlite");
    std::fs::write(&empty, b"").unwrap();
    for open in [Dataset::open, Dataset::open_read_only] {
        let e = open(&empty).err().expect("an empty file").to_string();
        assert!(
            e.contains("empty.sqlite") && e.contains("is empty, not a dataset"),
            "{e}"
        );
        assert!(!e.contains("schema version"), "{e}");
        let e = open(dir.path()).err().expect("a directory").to_string();
        assert!(e.contains("is a directory, not a dataset"), "{e}");
        assert!(!e.contains("disk I/O"), "{e}");
    }
}

#[test]
fn a_damaged_cached_state_fails_its_checksum_and_verify_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.sqlite");
    let mut ds = Dataset::create(&p).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    let side = 16;
    let state: Vec<u8> = (0..8 * side * side).map(|i| (i * 7 % 251) as u8).collect();
    let prepared = mdqn_data::PreparedState {
        preprocessing: "test",
        side,
        gray: Some(&state),
        depth: None,
    };
    ds.record_step_prepared(&common::step(1, 1, 32, 24), Some(&prepared), None)
        .unwrap();
    let load = |ds: &Dataset| ds.load_states(1, 1, "test").unwrap()[0].decode(&p, 8);
    assert_eq!(load(&ds).unwrap(), state);
    assert!(ds.verify().unwrap().is_empty());
    // Any one byte of the stored bytes changed: never a silent wrong state.
    let conn = rusqlite::Connection::open(&p).unwrap();
    let good: Vec<u8> = conn
        .query_row("SELECT data FROM states", [], |r| r.get(0))
        .unwrap();
    let mut by_checksum = 0;
    for at in (0..good.len()).step_by((good.len() / 40).max(1)) {
        let mut data = good.clone();
        data[at] ^= 0x01;
        conn.execute("UPDATE states SET data = ?1", [&data])
            .unwrap();
        let ds = Dataset::open_read_only(&p).unwrap();
        let e = load(&ds).expect_err("a changed byte decoded").to_string();
        assert!(e.contains("episode 1, step 1"), "{e}");
        by_checksum += e.contains("does not match its checksum") as usize;
    }
    assert!(by_checksum > 0, "the checksum caught none");
    drop(conn);
    let ds = Dataset::open(&p).unwrap();
    let problems = ds.verify().unwrap();
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert!(problems[0].contains("episode 1, step 1"), "{problems:?}");
    // (The file is named once, by whoever lists them.)
    assert!(!problems[0].contains("d.sqlite"), "{problems:?}");
}

#[test]
fn handshakes_are_counted_by_what_the_judge_said() {
    use mdqn_data::{Judgement, SIMULATOR_JUDGE};
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(&dir.path().join("d.sqlite")).unwrap();
    let mut judged = Vec::new();
    for e in 1..=2 {
        ds.add_episode(Some(e), &meta()).unwrap();
        for s in 1..=16 {
            ds.record_step(&common::step(e, s, 16, 12)).unwrap();
            // Handshakes on steps 3, 7, 11, 15; taken on 3 and 11.
            let near = s % 8 == 3;
            let j = |judge: &str, appropriate: u8, note: &str| Judgement {
                judge: judge.into(),
                appropriate,
                note: note.into(),
            };
            judged.push((
                e,
                s,
                j(
                    SIMULATOR_JUDGE,
                    if near { 8 } else { 1 },
                    if near { "near" } else { "far" },
                ),
            ));
            judged.push((e, s, j("ann", 1, "someone")));
        }
    }
    ds.add_judgements(&judged).unwrap();
    let rows = ds.handshakes_by_judgement(SIMULATOR_JUDGE, 2).unwrap();
    assert_eq!(
        rows,
        [
            ("far".to_string(), false, 2, 0),
            ("near".to_string(), true, 2, 2)
        ]
    );
    assert_eq!(
        ds.handshakes_by_judgement(SIMULATOR_JUDGE, 1).unwrap()[0].2,
        4
    );
    assert_eq!(
        ds.handshakes_by_judgement("ann", 1).unwrap(),
        [("someone".to_string(), false, 8, 4)]
    );
}

/// The replay memory's vectorised undoing of the left-delta gives the same
/// bytes as the one-byte-at-a-time loop, in every build this CPU runs, at
/// every row width around its 32- and 64-byte blocks, and `encode_plane`
/// then `decode_plane` round-trips.
#[test]
fn undoing_the_left_delta_matches_the_byte_loop() {
    use mdqn_data::codec::{
        decode_plane, encode_plane, undo_left_delta, undo_left_delta_in, undo_left_delta_portable,
    };
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let bytes: Vec<u8> = (0..198 * 198 * 2)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let builds = mdqn_frames::VectorBuild::available();
    for width in [
        1, 15, 16, 17, 31, 32, 33, 63, 64, 65, 127, 128, 129, 198, 200,
    ] {
        let len = bytes.len() / width * width;
        let mut want = bytes[..len].to_vec();
        undo_left_delta_portable(&mut want, width);
        let mut got = bytes[..len].to_vec();
        undo_left_delta(&mut got, width);
        assert_eq!(got, want, "rows of {width}");
        // Also with a short last row.
        let short = len - width / 2;
        let mut want_short = bytes[..short].to_vec();
        undo_left_delta_portable(&mut want_short, width);
        for &build in &builds {
            let mut got = bytes[..len].to_vec();
            undo_left_delta_in(build, &mut got, width);
            assert_eq!(got, want, "rows of {width}, {build:?}");
            let mut got = bytes[..short].to_vec();
            undo_left_delta_in(build, &mut got, width);
            assert_eq!(got, want_short, "rows of {width}, short last, {build:?}");
        }
        let blob = encode_plane(&bytes[..len], width);
        assert_eq!(
            decode_plane(&blob, width, len).unwrap(),
            &bytes[..len],
            "rows of {width}"
        );
    }
}

/// A frame's hash (which the `frames` table dedups by, and `verify`
/// checks) is BLAKE3 of its width and height (u64), bits, then each sample
/// as two little-endian bytes: the same in every version of mdqn.
#[test]
fn a_frames_hash_is_blake3_of_its_little_endian_bytes() {
    for bits in [8, 16] {
        let f = common::frame(7, bits, 33, 5);
        let mut bytes = Vec::new();
        bytes.extend((f.width as u64).to_le_bytes());
        bytes.extend((f.height as u64).to_le_bytes());
        bytes.push(f.bits);
        for p in &f.pixels {
            bytes.extend(p.to_le_bytes());
        }
        assert_eq!(
            mdqn_data::dataset::frame_hash(&f),
            *blake3::hash(&bytes).as_bytes(),
            "{bits} bits"
        );
    }
}

/// Frames and states compress to the bytes of a fresh zstd context at the
/// codec's level, however many a thread has compressed before (its context
/// is reused).
#[test]
fn compression_is_zstds_at_its_level_with_a_reused_context() {
    use mdqn_data::codec::{encode, encode_plane, Codec, ZSTD_LEVEL};
    for k in 0..4u64 {
        let f = common::frame(k, if k % 2 == 0 { 8 } else { 16 }, 320, 240);
        // The left-neighbour prefilter, as the codec's format says: 16-bit
        // differences as a plane of low bytes, then one of high bytes.
        let mut d = Vec::new();
        for row in f.pixels.chunks(f.width) {
            let mut prev = 0u16;
            for &p in row {
                d.push(if f.bits == 16 {
                    p.wrapping_sub(prev)
                } else {
                    (p as u8).wrapping_sub(prev as u8) as u16
                });
                prev = p;
            }
        }
        let mut delta: Vec<u8> = d.iter().map(|&v| v as u8).collect();
        if f.bits == 16 {
            delta.extend(d.iter().map(|&v| (v >> 8) as u8));
        }
        let want = zstd::bulk::compress(&delta, ZSTD_LEVEL).unwrap();
        assert_eq!(encode(&f, Codec::Zstd), want, "frame {k}");
        let plane: Vec<u8> = f.pixels.iter().map(|&p| p as u8).collect();
        let mut delta = Vec::new();
        for row in plane.chunks(320) {
            let mut prev = 0u8;
            for &p in row {
                delta.push(p.wrapping_sub(prev));
                prev = p;
            }
        }
        let want = zstd::bulk::compress(&delta, ZSTD_LEVEL).unwrap();
        assert_eq!(encode_plane(&plane, 320), want, "plane {k}");
    }
}

/// A step's frames compressed ahead of its commit are checked against the
/// step they are recorded with: another step's are refused, nothing stored.
#[test]
fn frames_compressed_for_another_step_are_refused() {
    use mdqn_data::CompressedFrames;
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(&dir.path().join("d.sqlite")).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    let (a, b) = (common::step(1, 1, 32, 24), common::step(1, 2, 32, 24));
    let of_a = CompressedFrames::of(&a, ds.frame_codec());
    let err = ds.record_step_encoded(&b, &of_a, None, None).unwrap_err();
    assert!(err.to_string().contains("another step"), "{err}");
    // The same step with its depth frames dropped: the frames differ too.
    let mut grey_only = a.clone();
    grey_only.depth.clear();
    assert!(ds
        .record_step_encoded(&grey_only, &of_a, None, None)
        .is_err());
    assert!(ds.steps_of(1).unwrap().is_empty());
    ds.record_step_encoded(&a, &of_a, None, None).unwrap();
    assert_eq!(ds.load_step(1, 1).unwrap(), a);
}

#[test]
fn a_reader_that_keeps_the_checkpoint_from_finishing_gets_the_log_synced() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.sqlite");
    let mut ds = Dataset::create(&p).unwrap();
    ds.set_durability(mdqn_data::Durability::Normal).unwrap();
    ds.add_episode(Some(1), &meta()).unwrap();
    ds.record_step(&common::step(1, 1, 64, 48)).unwrap();
    assert_eq!(ds.sync().unwrap(), mdqn_data::Synced::Checkpointed);
    // Another process's reader, its snapshot older than the next step.
    let reader = rusqlite::Connection::open(&p).unwrap();
    reader.execute_batch("BEGIN").unwrap();
    let seen: i64 = reader
        .query_row("SELECT COUNT(*) FROM steps", [], |r| r.get(0))
        .unwrap();
    assert_eq!(seen, 1);
    ds.record_step(&common::step(1, 2, 64, 48)).unwrap();
    let wal = std::fs::metadata(format!("{}-wal", p.display())).unwrap();
    assert!(wal.len() > 0, "step 2 is in the log");
    assert_eq!(ds.sync().unwrap(), mdqn_data::Synced::LogSynced);
    reader.execute_batch("COMMIT").unwrap();
    drop(reader);
    assert_eq!(ds.sync().unwrap(), mdqn_data::Synced::Checkpointed);
    drop(ds);
    let ds = Dataset::open_read_only(&p).unwrap();
    assert_eq!(ds.episodes().unwrap()[0].steps, 2);
    drop(ds);
    // Opened through a symbolic link, whose log SQLite names after the
    // file it points to.
    let link = dir.path().join("link.sqlite");
    std::os::unix::fs::symlink(&p, &link).unwrap();
    let mut ds = Dataset::open(&link).unwrap();
    ds.set_durability(mdqn_data::Durability::Normal).unwrap();
    let reader = rusqlite::Connection::open(&p).unwrap();
    reader.execute_batch("BEGIN").unwrap();
    let _: i64 = reader
        .query_row("SELECT COUNT(*) FROM steps", [], |r| r.get(0))
        .unwrap();
    ds.record_step(&common::step(1, 3, 64, 48)).unwrap();
    assert_eq!(ds.sync().unwrap(), mdqn_data::Synced::LogSynced);
}
