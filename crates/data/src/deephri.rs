//! The authors' published layout ("deephri"):
//!
//! ```text
//! dataset/RGB/ep<N>/image_<step>_<i>.png     (grey frames; never published)
//! dataset/Depth/ep<N>/depth_<step>_<i>.png   (depth frames)
//! files/action_history.dat                   (Torch7: one list of actions 1…4 per day)
//! files/reward_history.dat                   (Torch7: one list of raw rewards per day)
//! ```
//!
//! The history files may also lie directly in the root. Days whose two lists
//! disagree in length are imported up to the shorter one; every value that
//! could not be imported is kept in the episode's notes (as JSON under
//! `unmatched`) and reported.

use std::path::{Path, PathBuf};

use mdqn_frames::{read_png, write_png, Camera, Frame};
use mdqn_torch7::{Document, Value, Writer};

use crate::dataset::{DataError, Dataset, EpisodeMeta, StepRecord};
use crate::reward::RewardRule;

/// What the import of one day found.
#[derive(Clone, Debug, PartialEq)]
pub struct DayReport {
    /// Day (episode) number.
    pub day: i64,
    /// Actions in action_history.dat.
    pub actions: usize,
    /// Raw rewards in reward_history.dat.
    pub rewards: usize,
    /// Steps imported.
    pub imported: usize,
    /// Imported steps with all eight depth frames.
    pub with_depth: usize,
    /// Imported steps with all eight grey frames.
    pub with_gray: usize,
    /// Each disagreement, in words.
    pub problems: Vec<String>,
}

fn invalid(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Where a history file of the authors' layout is: `files/NAME` or `NAME`.
pub fn history_file(root: &Path, name: &str) -> Result<PathBuf, DataError> {
    for p in [root.join("files").join(name), root.join(name)] {
        if p.exists() {
            return Ok(p);
        }
    }
    Err(DataError::Io {
        path: root.join("files").join(name),
        source: std::io::Error::new(
            std::io::ErrorKind::NotFound,
            "history file not found (looked in files/ and the root)",
        ),
    })
}

/// Reads a Torch7 list of per-day lists of numbers.
pub fn read_history(path: &Path) -> Result<Vec<Vec<f64>>, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let doc = Document::from_bytes(&bytes)
        .map_err(|e| invalid(path, format!("not a readable Torch7 file: {e}")))?;
    let Some(Value::Table(t)) = doc.root.clone() else {
        return Err(invalid(path, "expected a table of days"));
    };
    let days = doc.array(t).map_err(|e| invalid(path, e.to_string()))?;
    days.iter()
        .enumerate()
        .map(|(d, v)| {
            let Value::Table(dt) = v else {
                return Err(invalid(path, format!("day {} is not a list", d + 1)));
            };
            doc.array(*dt)
                .map_err(|e| invalid(path, format!("day {}: {e}", d + 1)))?
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_number().ok_or_else(|| {
                        invalid(path, format!("day {} step {}: not a number", d + 1, i + 1))
                    })
                })
                .collect()
        })
        .collect()
}

fn step_frames(dir: &Path, camera: Camera, step: usize) -> Option<Result<Vec<Frame>, DataError>> {
    let paths: Vec<PathBuf> = (1..=8)
        .map(|i| mdqn_frames::frame_path(dir, camera, step as u64, i))
        .collect();
    if !paths.iter().all(|p| p.exists()) {
        return None;
    }
    Some(
        paths
            .iter()
            .map(|p| {
                read_png(p).map_err(|e| match e {
                    mdqn_frames::FrameError::Io { path, source } => DataError::Io { path, source },
                    mdqn_frames::FrameError::Decode { path, message } => {
                        DataError::Invalid { path, message }
                    }
                    mdqn_frames::FrameError::Layout(message) => DataError::Invalid {
                        path: p.clone(),
                        message,
                    },
                })
            })
            .collect(),
    )
}

/// Whether `v` is an action of the authors' logs (1…4).
fn is_action(v: f64) -> bool {
    v.fract() == 0.0 && (1.0..=4.0).contains(&v)
}

/// Refuses an action log of which most values are no action: the import
/// would skip those steps and keep only notes of them (two history files
/// swapped, or another log in the action log's place). A few such values
/// are imported as skipped steps, as the authors' own logs need.
fn refuse_non_actions(
    ap: &Path,
    actions: &[Vec<f64>],
    rp: &Path,
    rewards: &[Vec<f64>],
) -> Result<(), DataError> {
    let all = actions.iter().flatten();
    let (n, bad) = (all.clone().count(), all.filter(|&&v| !is_action(v)).count());
    if n == 0 || bad * 2 <= n {
        return Ok(());
    }
    let mut other = rewards.iter().flatten();
    let swapped = other.clone().next().is_some() && other.all(|&v| is_action(v));
    Err(DataError::Invalid {
        path: ap.to_path_buf(),
        message: format!(
            "{bad} of its {n} values are no action 1…4 (wait, look, wave, handshake){}; \
             nothing was imported",
            if swapped {
                format!(
                    ", and every value of {} is one: the two history files look swapped",
                    rp.display()
                )
            } else {
                String::new()
            }
        ),
    })
}

/// Imports a root in the authors' layout into `ds`, one episode per day.
/// With `logs_only` the frames are not read (for analysing the logs alone).
pub fn import(
    root: &Path,
    ds: &mut Dataset,
    rule: &RewardRule,
    logs_only: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<DayReport>, DataError> {
    let (ap, rp) = (
        history_file(root, "action_history.dat")?,
        history_file(root, "reward_history.dat")?,
    );
    let (actions, rewards) = (read_history(&ap)?, read_history(&rp)?);
    refuse_non_actions(&ap, &actions, &rp, &rewards)?;
    let days = actions.len().max(rewards.len());
    let total: usize = (0..days)
        .map(|d| {
            actions
                .get(d)
                .map_or(0, Vec::len)
                .min(rewards.get(d).map_or(0, Vec::len))
        })
        .sum();
    let mut done = 0;
    let mut reports = Vec::new();
    for d in 0..days {
        let day = d as i64 + 1;
        let (a, r) = (
            actions.get(d).cloned().unwrap_or_default(),
            rewards.get(d).cloned().unwrap_or_default(),
        );
        let n = a.len().min(r.len());
        let mut rep = DayReport {
            day,
            actions: a.len(),
            rewards: r.len(),
            imported: 0,
            with_depth: 0,
            with_gray: 0,
            problems: Vec::new(),
        };
        if a.len() != r.len() {
            rep.problems.push(format!(
                "day {day}: {} actions but {} rewards; steps 1…{n} imported, the {} unmatched values kept in the episode notes",
                a.len(),
                r.len(),
                a.len().abs_diff(r.len())
            ));
        }
        let depth_dir = root.join("dataset").join("Depth").join(format!("ep{day}"));
        let gray_dir = root.join("dataset").join("RGB").join(format!("ep{day}"));
        let meta = EpisodeMeta {
            environment: "import:deephri".into(),
            reward_rule: rule.describe(),
            notes: format!("imported from {}", root.display()),
            ..EpisodeMeta::default()
        };
        ds.add_episode(Some(day), &meta)?;
        let mut bad_actions = Vec::new();
        let mut missing_frames = 0;
        // Steps are renumbered 1…k over those imported, so that a dataset's
        // steps stay contiguous; skipped ones are listed in the notes.
        for i in 0..n {
            let act = a[i];
            if !is_action(act) {
                bad_actions.push((i + 1, act, r[i]));
                continue;
            }
            let load = |dir: &Path, cam| -> Result<Vec<Frame>, DataError> {
                if logs_only {
                    return Ok(Vec::new());
                }
                step_frames(dir, cam, i + 1)
                    .transpose()
                    .map(Option::unwrap_or_default)
            };
            let depth = load(&depth_dir, Camera::Depth)?;
            let gray = load(&gray_dir, Camera::Gray)?;
            if !logs_only && depth.is_empty() && gray.is_empty() {
                missing_frames += 1;
            }
            rep.with_depth += !depth.is_empty() as usize;
            rep.with_gray += !gray.is_empty() as usize;
            rep.imported += 1;
            ds.record_step(&StepRecord {
                episode: day,
                step: rep.imported as i64,
                gray,
                depth,
                action: act as u8 - 1,
                raw_reward: r[i],
                reward: rule.reward(r[i], act as usize - 1),
                terminal: i + 1 == n,
                started_at: None,
                ended_at: None,
                decision: None,
            })?;
            done += 1;
            progress(done, total);
        }
        if !bad_actions.is_empty() {
            rep.problems.push(format!(
                "day {day}: {} steps with an action outside 1…4 skipped (kept in the notes)",
                bad_actions.len()
            ));
        }
        if missing_frames > 0 {
            rep.problems.push(format!("day {day}: {missing_frames} steps have no complete set of eight frames (imported as logs only)"));
        }
        let notes = serde_json::json!({
            "imported_from": root.display().to_string(),
            "unmatched": {
                "actions": a.get(n..).unwrap_or(&[]),
                "rewards": r.get(n..).unwrap_or(&[]),
            },
            "skipped_steps": bad_actions.iter().map(|(s, a, r)| serde_json::json!({"step": s, "action": a, "raw_reward": r})).collect::<Vec<_>>(),
        });
        ds.set_episode_notes(day, &notes.to_string())?;
        reports.push(rep);
    }
    Ok(reports)
}

/// Writes `ds` in the authors' layout under `out`: frames as PNG (at the
/// stored bit depth), and the two history files. Episodes become days 1…n
/// in order.
pub fn export(
    ds: &Dataset,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<(), DataError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DataError::Io { path, source }
    };
    let episodes = ds.episodes()?;
    let total: usize = episodes.iter().map(|e| e.steps as usize).sum();
    let mut done = 0;
    let (mut actions, mut rewards) = (Vec::new(), Vec::new());
    for (day0, ep) in episodes.iter().enumerate() {
        let day = day0 + 1;
        let (mut a, mut r) = (Vec::new(), Vec::new());
        for step in ds.steps_of(ep.id)? {
            let rec = ds.load_step(ep.id, step)?;
            a.push(rec.action as f64 + 1.0);
            r.push(rec.raw_reward);
            for (sub, cam, frames) in [
                ("Depth", Camera::Depth, &rec.depth),
                ("RGB", Camera::Gray, &rec.gray),
            ] {
                if frames.is_empty() {
                    continue;
                }
                let dir = out.join("dataset").join(sub).join(format!("ep{day}"));
                std::fs::create_dir_all(&dir).map_err(io(&dir))?;
                for (i, f) in frames.iter().enumerate() {
                    let p = mdqn_frames::frame_path(&dir, cam, step as u64, i + 1);
                    write_png(&p, f).map_err(|e| invalid(&p, e.to_string()))?;
                }
            }
            done += 1;
            progress(done, total);
        }
        actions.push(a);
        rewards.push(r);
    }
    let files = out.join("files");
    std::fs::create_dir_all(&files).map_err(io(&files))?;
    for (name, lists) in [
        ("action_history.dat", &actions),
        ("reward_history.dat", &rewards),
    ] {
        let mut w = Writer::new();
        w.table(lists.len());
        for (d, l) in lists.iter().enumerate() {
            w.number(d as f64 + 1.0);
            w.number_list(l);
        }
        let p = files.join(name);
        std::fs::write(&p, w.into_bytes()).map_err(io(&p))?;
    }
    Ok(())
}
