//! The files of a run directory, the one owner of their names: what
//! `mdqn train` writes and `eval`, `report`, `sweep` and the scratch copy
//! read.

use std::path::{Path, PathBuf};

/// The experiment file of a run directory.
pub const CONFIG_FILE: &str = "config.toml";
/// The dataset of a run directory.
pub const DATASET_FILE: &str = "dataset.sqlite";
/// The checkpoints of a run directory.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// The per-episode figures of a run directory.
pub const EPISODE_LOG: &str = "episodes.jsonl";
/// The name of a run directory's lock file.
pub const LOCK_FILE: &str = "lock";
/// The checkpoint of where the run stands.
const LATEST: &str = "latest";

/// A run directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The run directory at `root`.
    pub fn new(root: impl Into<PathBuf>) -> RunDir {
        RunDir { root: root.into() }
    }

    /// The run directory a checkpoint `RUN/checkpoints/<name>.safetensors`
    /// lies in, if it lies in one that holds an experiment file.
    pub fn of_checkpoint(ckpt: &Path) -> Option<RunDir> {
        let dir = ckpt.parent()?;
        if dir.file_name()? != CHECKPOINTS_DIR {
            return None;
        }
        let run = RunDir::new(dir.parent()?);
        run.config().exists().then_some(run)
    }

    /// The directory itself.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Its experiment, as recorded when the run began.
    pub fn config(&self) -> PathBuf {
        self.root.join(CONFIG_FILE)
    }

    /// Its dataset (the recorded interaction, which is the replay memory).
    pub fn dataset(&self) -> PathBuf {
        self.root.join(DATASET_FILE)
    }

    /// The folder of its checkpoints.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join(CHECKPOINTS_DIR)
    }

    /// The checkpoint called `name`.
    pub fn checkpoint(&self, name: &str) -> PathBuf {
        self.checkpoints().join(format!("{name}.safetensors"))
    }

    /// The checkpoint after episode `k` (0: before training).
    pub fn episode_checkpoint(&self, k: u64) -> PathBuf {
        self.checkpoint(&Self::episode_name(k))
    }

    /// The name of the checkpoint after episode `k`.
    pub fn episode_name(k: u64) -> String {
        format!("episode_{k}")
    }

    /// The checkpoint of where the run stands.
    pub fn latest(&self) -> PathBuf {
        self.checkpoint(LATEST)
    }

    /// The name of the checkpoint of where the run stands.
    pub fn latest_name() -> &'static str {
        LATEST
    }

    /// Its per-episode figures, one JSON line each.
    pub fn episode_log(&self) -> PathBuf {
        self.root.join(EPISODE_LOG)
    }

    /// Its lock file.
    pub fn lock(&self) -> PathBuf {
        self.root.join(LOCK_FILE)
    }

    /// Its TensorBoard event files.
    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tensorboard")
    }

    /// Its report's folder (`mdqn report`'s default).
    pub fn report(&self) -> PathBuf {
        self.root.join("report")
    }

    /// Every episode's checkpoint, by episode.
    pub fn episode_checkpoints(&self) -> std::io::Result<Vec<(u64, PathBuf)>> {
        let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(self.checkpoints())?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let k = name
                    .strip_prefix("episode_")?
                    .strip_suffix(".safetensors")?
                    .parse()
                    .ok()?;
                Some((k, e.path()))
            })
            .collect();
        v.sort();
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::RunDir;

    #[test]
    fn names_and_the_run_of_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        assert_eq!(
            run.episode_checkpoint(3),
            dir.path().join("checkpoints/episode_3.safetensors")
        );
        assert_eq!(
            run.latest(),
            dir.path().join("checkpoints/latest.safetensors")
        );
        std::fs::create_dir_all(run.checkpoints()).unwrap();
        for k in [10, 2, 0] {
            std::fs::write(run.episode_checkpoint(k), b"").unwrap();
        }
        std::fs::write(run.latest(), b"").unwrap();
        let ks: Vec<u64> = run
            .episode_checkpoints()
            .unwrap()
            .into_iter()
            .map(|(k, _)| k)
            .collect();
        assert_eq!(ks, [0, 2, 10]);
        assert_eq!(
            RunDir::of_checkpoint(&run.latest()),
            None,
            "no experiment file"
        );
        std::fs::write(run.config(), b"").unwrap();
        assert_eq!(RunDir::of_checkpoint(&run.latest()), Some(run.clone()));
        assert_eq!(
            RunDir::of_checkpoint(&dir.path().join("x.safetensors")),
            None
        );
    }
}
