//! What can stop a run.

use std::path::PathBuf;

use mdqn_model::checkpoint;

/// What can stop a run.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A dataset problem.
    #[error(transparent)]
    Data(#[from] mdqn_data::DataError),
    /// A checkpoint problem.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The environment failed.
    #[error(transparent)]
    Env(#[from] mdqn_env::EnvError),
    /// The engine refused.
    #[error(transparent)]
    Engine(#[from] mdqn_engine::EngineError),
    /// A file of the run directory could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// The run directory's content does not fit the run (a checkpoint,
    /// dataset or experiment of another run, a file missing).
    #[error("{path}: {message}")]
    Run {
        /// The directory or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The bookkeeping around the run (its dataset's copy to or from
    /// node-local scratch) failed; the text says where.
    #[error("{message}")]
    Bookkeeping {
        /// What happened, the file named.
        message: String,
        /// Whether what it was given is wrong (a damaged copy), rather than
        /// the system failing.
        bad_input: bool,
        /// Whether a full disk stopped it.
        disk_full: bool,
    },
    /// The run directory cannot be used now: another process holds it, its
    /// lock or its dataset's scratch copy failed, or a file of it cannot be
    /// read.
    #[error("{path}: {message}")]
    Unavailable {
        /// The directory or file.
        path: PathBuf,
        /// What happened.
        message: String,
    },
}

impl LearnError {
    /// An I/O failure on `path` of the run directory.
    pub fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LearnError + '_ {
        move |source| LearnError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Whether what the run was given is wrong (a corrupt or foreign file,
    /// a run directory whose parts do not fit) rather than the system or a
    /// peer failing: the same command cannot succeed on the same files.
    pub fn is_bad_input(&self) -> bool {
        match self {
            LearnError::Data(e) => e.is_bad_input(),
            LearnError::Checkpoint(e) => e.is_bad_input(),
            LearnError::Run { .. } => true,
            LearnError::Bookkeeping { bad_input, .. } => *bad_input,
            LearnError::Env(_)
            | LearnError::Engine(_)
            | LearnError::Io { .. }
            | LearnError::Unavailable { .. } => false,
        }
    }

    /// Whether a full disk stopped the run (its dataset, a checkpoint or
    /// another file of the run directory): room made, the same command
    /// continues.
    pub fn is_disk_full(&self) -> bool {
        match self {
            LearnError::Data(e) => e.is_disk_full(),
            LearnError::Checkpoint(checkpoint::CheckpointError::Io { source, .. }) => {
                mdqn_data::fs::is_full(source)
            }
            LearnError::Io { source, .. } => mdqn_data::fs::is_full(source),
            LearnError::Bookkeeping { disk_full, .. } => *disk_full,
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_file_on_a_full_disk_says_so() {
        let full = LearnError::io(std::path::Path::new("/r/episodes.jsonl"))(std::io::Error::from(
            std::io::ErrorKind::StorageFull,
        ));
        assert!(full.is_disk_full());
        assert!(
            full.to_string().starts_with("/r/episodes.jsonl: "),
            "{full}"
        );
        let denied = LearnError::io(std::path::Path::new("/r/episodes.jsonl"))(
            std::io::Error::from(std::io::ErrorKind::PermissionDenied),
        );
        assert!(!denied.is_disk_full());
    }
}
