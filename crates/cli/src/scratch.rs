//! Datasets where SQLite is safe. A run directory on a network filesystem
//! (NFS, Lustre, GPFS, …, as `statfs` names it) keeps its checkpoints and
//! log there, but its dataset is written on node-local scratch
//! (`--scratch`, else `$SLURM_TMPDIR`, else `$TMPDIR`, else /tmp), where
//! SQLite's WAL and locks work, and copied back into the run directory at
//! the end of every episode and at exit. A run resumed on another node
//! (a requeued Slurm task) starts from the last copy: where the copy is
//! older than the latest checkpoint (the process was killed without its
//! exit copy), the run goes back to the checkpoint of the copy's last
//! whole episode and redoes what came after, reaching the same weights.
//! A run killed before its first copy back (in its first episode, or at
//! the second's start) starts again. But the dataset on scratch carries a
//! fingerprint of the run directory it goes with, kept current by the
//! process writing it (at its start, after each checkpoint and copy back,
//! and where its exit copy failed): the next start on the same node (with
//! the same `--scratch`) goes on from it while no other process has saved
//! or copied back since, so that a process killed hard, or whose exit copy
//! failed, loses nothing it recorded there.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use mdqn_data::Dataset;
use mdqn_learn::learner::{self, Phase, Progress};
use mdqn_model::checkpoint;

/// Treats every path under this directory as a network filesystem (for
/// tests, and for filesystems statfs does not name: a FUSE mount of a
/// cluster filesystem says only "fuse").
pub const NETWORK_FS_ENV: &str = "MDQN_NETWORK_FS";

/// In this run's scratch directory, beside its dataset: the fingerprint of
/// the run directory it goes with (taken once the run is open, around each
/// write of the latest checkpoint, after each copy back, and where the exit
/// copy failed), one a line.
const AHEAD_NOTE: &str = "dataset.ahead";

/// Beside the copied dataset in the run directory: the run's position when
/// the copy was made (JSON of [`Progress`], and a stamp of the copy).
pub const COPY_NOTE: &str = "dataset.copy.json";

/// The network filesystem `path` (or its nearest existing ancestor) lies
/// on, by name; `None` for a local one.
pub fn network_fs(path: &Path) -> Option<String> {
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    if let Some(root) = std::env::var_os(NETWORK_FS_ENV).filter(|v| !v.is_empty()) {
        let root = std::path::absolute(Path::new(&root)).unwrap_or_else(|_| root.into());
        if abs.starts_with(&root) {
            return Some(format!("network (by {NETWORK_FS_ENV})"));
        }
    }
    let existing = abs.ancestors().find(|p| p.exists())?;
    fs_name(mdqn_data::fs::fs_type(existing)?)
}

/// The network filesystems by their statfs magic (linux/magic.h and the
/// filesystems' own headers).
fn fs_name(magic: i64) -> Option<String> {
    let name = match magic as u32 {
        0x6969 => "NFS",
        0xFF53_4D42 => "CIFS",
        0xFE53_4D42 => "SMB2",
        0x517B => "SMB",
        0x0BD0_0BD0 => "Lustre",
        0x4750_4653 => "GPFS",
        0x00C3_6400 => "CephFS",
        0x1983_0326 => "BeeGFS",
        0x5346_414F | 0x6B41_4653 => "AFS",
        0x0102_1997 => "9p",
        0xAAD7_AAEA => "PanFS",
        0x2003_0528 => "OrangeFS",
        0x6573_5546 => "FUSE",
        _ => return None,
    };
    Some(name.into())
}

/// A run whose dataset lives on node-local scratch.
#[derive(Clone)]
pub struct Scratch {
    run: PathBuf,
    /// This run's directory on scratch.
    local: PathBuf,
}

impl Scratch {
    /// Scratch for the run in `run`, where it is on a network filesystem;
    /// `None` where SQLite can work in the run directory itself.
    pub fn for_run(run: &Path, scratch: Option<&Path>) -> Result<Option<Scratch>> {
        let Some(fs) = network_fs(run) else {
            return Ok(None);
        };
        let (base, from) = match scratch {
            Some(p) => (p.to_path_buf(), "--scratch"),
            None => match std::env::var_os("SLURM_TMPDIR").filter(|v| !v.is_empty()) {
                Some(p) => (PathBuf::from(p), "$SLURM_TMPDIR"),
                None => (std::env::temp_dir(), "$TMPDIR"),
            },
        };
        if let Some(also) = network_fs(&base) {
            return Err(crate::Usage(format!(
                "{} is on a network filesystem ({fs}), and so is the scratch directory {} \
                 ({from}: {also}); give --scratch a node-local directory",
                run.display(),
                base.display()
            ))
            .into());
        }
        let abs = std::path::absolute(run).unwrap_or_else(|_| run.to_path_buf());
        let name: String = abs
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
            .collect();
        let local = base.join(format!(
            "mdqn-{name}-{:016x}",
            fnv1a(abs.as_os_str().as_encoded_bytes())
        ));
        tracing::info!(
            "{} is on {fs}, where SQLite's locks are not reliable: the dataset is written to {} \
             ({from}) and copied back at the end of each episode and at exit",
            run.display(),
            local.display()
        );
        Ok(Some(Scratch {
            run: run.to_path_buf(),
            local,
        }))
    }

    /// Where the dataset is written.
    pub fn dataset(&self) -> PathBuf {
        self.local.join(learner::DATASET_FILE)
    }

    fn copy_in_run(&self) -> PathBuf {
        self.run.join(learner::DATASET_FILE)
    }

    /// Brings the run directory's copy of the dataset to scratch and, where
    /// the latest checkpoint is ahead of that copy, goes back to the
    /// checkpoint of the copy's last whole episode. Runs under the run's
    /// lock. True where the dataset on scratch was kept (it is ahead of the
    /// copy): it is then to be copied back even if the run is done.
    pub fn stage_in(&self) -> Result<bool> {
        std::fs::create_dir_all(&self.local)
            .with_context(|| format!("creating {}", self.local.display()))?;
        let here = self.dataset();
        let latest = learner::latest_checkpoint(&self.run);
        if self.ahead_of_copy(&latest)? {
            tracing::warn!(
                "{}: holds what the run recorded after its last copy back into {} (the run \
                 stopped before its copy back, or that copy failed); the run goes on from it",
                here.display(),
                self.run.display()
            );
            return Ok(true);
        }
        let copy = self.copy_in_run();
        let exists = |p: &Path| {
            p.try_exists()
                .with_context(|| format!("cannot tell whether {} exists", p.display()))
        };
        let (copied, noted) = (exists(&copy)?, exists(&self.run.join(COPY_NOTE))?);
        let begun = learner::progress_of(&self.run);
        // Killed before its first copy back was whole (none was ever noted),
        // in its first episode or at the second's start: it starts again. (A
        // run further on, say one whose dataset a sweep removed once it was
        // done, is refused.)
        let restart = !copied
            && !noted
            && begun.is_some_and(|p| {
                (p.episode == 1 && p.phase != Phase::Done)
                    || (p.episode == 2 && p.phase == Phase::Generate)
            });
        if !copied && !restart && exists(&latest)? {
            let at = begun.map_or_else(
                || "unreadable".to_string(),
                |p| format!("episode {}, {:?}", p.episode, p.phase),
            );
            refuse!(
                "{}: is missing, but {} says the run has begun ({at}): its recorded steps are \
                 the replay memory and cannot be made anew. Put the dataset back, or start a \
                 new run in another directory",
                copy.display(),
                latest.display(),
            );
        }
        for f in [
            AHEAD_NOTE,
            "dataset.sqlite",
            "dataset.sqlite-wal",
            "dataset.sqlite-shm",
        ] {
            remove_if_present(&self.local.join(f))?;
        }
        if restart {
            self.drop_episodes_after(0)?;
            std::fs::remove_file(&latest)
                .with_context(|| format!("removing {}", latest.display()))?;
            tracing::warn!(
                "{}: the process was killed before the dataset's first copy back, so nothing \
                 of the run was kept: it starts again",
                self.run.display()
            );
        }
        if !copied {
            return Ok(false);
        }
        copy_file(&copy, &here)?;
        let Some(latest) = begun else {
            return Ok(false);
        };
        // The episodes the copy holds whole: those before the last it has
        // steps of, or up to the position noted with it, whichever is more.
        // (The note comes after the copy's rename: a kill between leaves it
        // behind the copy, never ahead.)
        let last = Dataset::open_read_only(&here)
            .and_then(|ds| ds.episodes_with_steps())
            .context("reading the staged copy")?
            .last()
            .copied()
            .unwrap_or(0);
        let note = self.run.join(COPY_NOTE);
        let noted = match std::fs::read_to_string(&note) {
            Ok(text) => {
                let at: Progress = serde_json::from_str(&text).map_err(|e| {
                    crate::Usage(format!("{} is not a run's position: {e}", note.display()))
                })?;
                match at.phase {
                    Phase::Generate => at.episode - 1,
                    _ => at.episode,
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
            Err(e) => return Err(e).with_context(|| format!("reading {}", note.display())),
        };
        let whole = noted.max(last.saturating_sub(1));
        let ahead = latest.episode > whole + 1
            || (latest.episode == whole + 1 && latest.phase != Phase::Generate);
        if !ahead {
            return Ok(false);
        }
        self.go_back_to(
            whole,
            latest,
            &format!("the dataset's last copy holds episodes 1 to {whole} whole"),
        )?;
        Ok(false)
    }

    /// Makes the checkpoint of episode `whole` the latest (which was at
    /// `latest`), and keeps the log of episodes up to it: the later ones are
    /// redone (`why`: what the run directory's copy holds).
    fn go_back_to(&self, whole: u64, latest: Progress, why: &str) -> Result<()> {
        let at = format!("at episode {} ({:?})", latest.episode, latest.phase);
        let back = mdqn_learn::RunDir::new(&self.run).episode_checkpoint(whole);
        let bytes = std::fs::read(&back).with_context(|| {
            format!(
                "{why}, the latest checkpoint is {at}, and {} cannot be read",
                back.display()
            )
        })?;
        // First a new stamp on the copy's note, saying what the copy holds:
        // a note on another node's scratch that names the run directory as
        // it was then matches no state half gone back. Then the later
        // episodes: a stop between those and latest leaves a state from
        // which the same step is taken again.
        self.note_copy(Progress {
            episode: whole + 1,
            phase: Phase::Generate,
        })?;
        self.drop_episodes_after(whole)?;
        checkpoint::write_atomic(&learner::latest_checkpoint(&self.run), &bytes)?;
        tracing::warn!(
            "{}: {why} but the latest checkpoint was {at} (the process was killed before its \
             exit copy): resuming from {}",
            self.run.display(),
            back.display()
        );
        Ok(())
    }

    /// Removes the checkpoints and log lines of the episodes after `whole`,
    /// which are to be redone (an evaluation of the run's curve would
    /// otherwise mix them in).
    fn drop_episodes_after(&self, whole: u64) -> Result<()> {
        let dir = mdqn_learn::RunDir::new(&self.run);
        let listed = dir
            .episode_checkpoints()
            .with_context(|| format!("listing {}", dir.checkpoints().display()))?;
        for (k, path) in listed.into_iter().filter(|&(k, _)| k > whole) {
            std::fs::remove_file(&path)
                .with_context(|| format!("removing episode {k}'s {}", path.display()))?;
        }
        let log = self.run.join(learner::EPISODE_LOG);
        if let Ok(text) = std::fs::read_to_string(&log) {
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v["episode"].as_u64())
                        .is_some_and(|e| e <= whole)
                })
                .map(|l| format!("{l}\n"))
                .collect();
            checkpoint::write_atomic(&log, kept.as_bytes())?;
        }
        Ok(())
    }

    /// Whether the dataset here is the one to go on from: the run directory
    /// is as a line of its note says (a note taken as the latest checkpoint
    /// was being replaced has two: before and after).
    fn ahead_of_copy(&self, latest: &Path) -> Result<bool> {
        let Ok(noted) = std::fs::read_to_string(self.local.join(AHEAD_NOTE)) else {
            return Ok(false);
        };
        if !self.dataset().exists() {
            return Ok(false);
        }
        let Some(content) = content_of(latest) else {
            return Ok(false);
        };
        let now = self.fingerprint(&content);
        Ok(noted.lines().any(|l| l.trim() == now))
    }

    /// The run directory's state that a dataset on scratch goes with, its
    /// latest checkpoint's content being `latest` (see [`content_of`]): that,
    /// the last copy's note (which names each copy back apart) as FNV-1a,
    /// and the copy's length and modification time (a copy renamed into
    /// place by a process killed before its note). Any process that saved
    /// or copied since changes it.
    fn fingerprint(&self, latest: &str) -> String {
        let note = std::fs::read(self.run.join(COPY_NOTE)).map_or(0, |b| fnv1a(&b));
        let copy = std::fs::metadata(self.copy_in_run()).ok().map(|m| {
            let t = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
            (m.len(), t.map_or(0, |t| t.as_nanos()))
        });
        format!("{latest} {note:016x} {copy:?}")
    }

    /// Whether the dataset on scratch is the one the next start goes on
    /// from (see [`Scratch::stage_in`]).
    pub fn holds_the_run(&self) -> Result<bool> {
        self.ahead_of_copy(&learner::latest_checkpoint(&self.run))
    }

    /// Writes the note: `lines` of fingerprints.
    fn write_note(&self, lines: &[String]) -> Result<()> {
        let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
        checkpoint::write_atomic(&self.local.join(AHEAD_NOTE), text.as_bytes())?;
        Ok(())
    }

    /// Notes the fingerprint of the run directory that the dataset here goes
    /// with, so that the next start on this node goes on from it unless
    /// another process has saved or copied back since (see
    /// [`Scratch::note_in_use`]; also where the exit copy failed).
    pub fn note_ahead(&self) -> Result<()> {
        let latest = learner::latest_checkpoint(&self.run);
        let Some(content) = content_of(&latest) else {
            bail!("{} is missing or unreadable", latest.display());
        };
        self.write_note(&[self.fingerprint(&content)])
    }

    /// [`Scratch::note_ahead`], as a warning where it cannot be written (the
    /// next start then goes back to the last copy, as without it), once the
    /// run is open and after each copy back; around each write of the
    /// latest checkpoint, [`Scratch::note_saving`]. So a process killed hard
    /// at any moment (in its first day, before any copy back, say, or
    /// during its exit copy) goes on from the dataset here on this node.
    pub fn note_in_use(&self) {
        if let Err(e) = self.note_ahead() {
            tracing::warn!("{}", crate::error_text(&e));
        }
    }

    /// Notes, around a write of the latest checkpoint (whose content will
    /// have `checksum`), that the dataset here goes with the run directory
    /// before it and after it (`About`), then after it alone (`Written`): a
    /// kill in between finds one or the other. (A warning where the note
    /// cannot be written.)
    pub fn note_saving(&self, at: learner::Saving<'_>) {
        let (learner::Saving::About(sum) | learner::Saving::Written(sum)) = at;
        let mut lines = vec![self.fingerprint(sum)];
        if let learner::Saving::About(_) = at {
            if let Some(now) = content_of(&learner::latest_checkpoint(&self.run)) {
                lines.insert(0, self.fingerprint(&now));
            }
        }
        if let Err(e) = self.write_note(&lines) {
            tracing::warn!("{}", crate::error_text(&e));
        }
    }

    /// Copies the dataset back into the run directory (whole, then renamed
    /// over the last copy), noting the run's position `at`.
    pub fn copy_back(&self, dataset: &Dataset, at: Progress) -> Result<()> {
        dataset.checkpoint_wal()?;
        let dest = self.copy_in_run();
        copy_file(dataset.path(), &dest)?;
        self.note_copy(at)?;
        tracing::info!(
            "copied the dataset back to {} (episode {}, {:?})",
            dest.display(),
            at.episode,
            at.phase
        );
        Ok(())
    }

    /// Writes the copy's note: the run's position `at` when it was made (or
    /// the episodes it holds whole, after a going back), and a stamp that
    /// tells this note from any other at the same position.
    fn note_copy(&self, at: Progress) -> Result<()> {
        let mut note = serde_json::to_value(at).expect("serialisable");
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        note["copied"] = format!("{stamp} {}", std::process::id()).into();
        checkpoint::write_atomic(&self.run.join(COPY_NOTE), note.to_string().as_bytes())?;
        Ok(())
    }

    /// Removes this run's scratch directory.
    pub fn remove(&self) {
        if let Err(e) = std::fs::remove_dir_all(&self.local) {
            tracing::warn!("could not remove {}: {e}", self.local.display());
        }
    }
}

/// Copies `from` to `to` through `to.part`, synced, then renamed: `to` is
/// always a whole copy. Refused before it starts where `to`'s disk has no
/// room for a whole copy beside the old one; a copy that fails leaves no
/// `.part` behind.
fn copy_file(from: &Path, to: &Path) -> Result<()> {
    use mdqn_data::fs::{size_text, Rounding};
    let part = PathBuf::from(format!("{}.part", to.display()));
    remove_if_present(&part)?;
    let len = std::fs::metadata(from)
        .with_context(|| format!("reading {}", from.display()))?
        .len();
    let dir = to.parent().unwrap_or(Path::new("."));
    if let Some(room) = mdqn_data::fs::available_bytes(dir).filter(|&r| r < len) {
        bail!(
            "{}: a copy of {} needs {} and its disk has {} free; make room there and run the \
             same command again",
            to.display(),
            from.display(),
            size_text(len as f64, Rounding::Up),
            size_text(room as f64, Rounding::Down)
        );
    }
    let copied = std::fs::copy(from, &part)
        .with_context(|| format!("copying {} to {}", from.display(), to.display()))
        .and_then(|_| {
            std::fs::File::open(&part)
                .and_then(|f| f.sync_all())
                .with_context(|| format!("syncing the copy {}", to.display()))
        });
    if let Err(e) = copied {
        let _ = std::fs::remove_file(&part);
        return Err(e);
    }
    std::fs::rename(&part, to).with_context(|| format!("renaming {}", part.display()))?;
    if !to.exists() {
        bail!("{} vanished after its copy", to.display());
    }
    Ok(())
}

/// Removes `path`; one that is not there is no error.
fn remove_if_present(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("removing {}", path.display())),
    }
}

/// What a checkpoint holds, for a fingerprint: the checksum of its content
/// it records (read from its header alone), else FNV-1a of its bytes;
/// `None` where it is missing or unreadable.
fn content_of(checkpoint: &Path) -> Option<String> {
    match checkpoint::recorded_checksum(checkpoint) {
        Ok(Some(sum)) => Some(sum),
        Ok(None) => std::fs::read(checkpoint)
            .ok()
            .map(|b| format!("fnv1a:{:016x}", fnv1a(&b))),
        Err(_) => None,
    }
}

/// FNV-1a: a short, stable name for a run's scratch directory, and a
/// fingerprint of small files.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mdqn_learn::learner::Saving;

    /// A checkpoint's file and checksum, for notes `notes` of a model.
    fn checkpoint_of(dir: &Path, note: &str) -> (Vec<u8>, String) {
        let model = mdqn_model::Mdqn::new(1, Default::default());
        let notes = [("progress".to_string(), note.to_string())].into();
        let e = checkpoint::encode(&model, dir, &notes).unwrap();
        (e.bytes, e.checksum)
    }

    #[test]
    fn the_note_around_a_checkpoint_names_the_old_one_or_the_new_and_then_the_new() {
        let dir = tempfile::tempdir().unwrap();
        let s = Scratch {
            run: dir.path().join("run"),
            local: dir.path().join("scratch"),
        };
        let latest = learner::latest_checkpoint(&s.run);
        std::fs::create_dir_all(latest.parent().unwrap()).unwrap();
        std::fs::create_dir_all(&s.local).unwrap();
        std::fs::write(s.dataset(), b"").unwrap();
        let (old, _) = checkpoint_of(dir.path(), "old");
        let (new, new_sum) = checkpoint_of(dir.path(), "new");
        std::fs::write(&latest, &old).unwrap();
        assert!(!s.holds_the_run().unwrap(), "no note yet");
        s.note_in_use();
        assert!(s.holds_the_run().unwrap());
        // About to write: the old checkpoint or the new one.
        s.note_saving(Saving::About(&new_sum));
        assert!(s.holds_the_run().unwrap(), "before the write");
        std::fs::write(&latest, &new).unwrap();
        assert!(
            s.holds_the_run().unwrap(),
            "after the write, before its note"
        );
        // Written: the new one alone.
        s.note_saving(Saving::Written(&new_sum));
        assert!(s.holds_the_run().unwrap());
        std::fs::write(&latest, &old).unwrap();
        assert!(!s.holds_the_run().unwrap(), "the old checkpoint again");
        std::fs::write(&latest, &new).unwrap();
        assert!(s.holds_the_run().unwrap());
        // A copy back (or a going back) by another process since: no match.
        s.note_copy(Progress {
            episode: 2,
            phase: Phase::Generate,
        })
        .unwrap();
        assert!(!s.holds_the_run().unwrap(), "the copy's note changed");
        s.note_in_use();
        std::fs::write(s.copy_in_run(), b"a copy").unwrap();
        assert!(!s.holds_the_run().unwrap(), "a copy renamed into place");
        // Nor without its dataset, or its latest checkpoint.
        s.note_in_use();
        assert!(s.holds_the_run().unwrap());
        std::fs::remove_file(&latest).unwrap();
        assert!(!s.holds_the_run().unwrap(), "latest gone");
        std::fs::write(&latest, &new).unwrap();
        std::fs::remove_file(s.dataset()).unwrap();
        assert!(!s.holds_the_run().unwrap(), "dataset gone");
    }

    #[test]
    fn statfs_names_the_network_filesystems_and_not_local_ones() {
        assert_eq!(super::fs_name(0x6969).as_deref(), Some("NFS"));
        assert_eq!(super::fs_name(0x0BD0_0BD0).as_deref(), Some("Lustre"));
        // ext4, tmpfs, overlayfs, xfs, btrfs
        for local in [0xEF53, 0x0102_1994, 0x794C_7630, 0x5846_5342, 0x9123_683E] {
            assert_eq!(super::fs_name(local), None, "{local:x}");
        }
        // The build's own directory is local here.
        if std::env::var_os(super::NETWORK_FS_ENV).is_none() {
            let t = mdqn_data::fs::fs_type(std::path::Path::new(env!("CARGO_MANIFEST_DIR")));
            assert!(t.is_some());
        }
    }
}
