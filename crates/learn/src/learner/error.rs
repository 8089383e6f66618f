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
    /// The run directory is not usable.
    #[error("{path}: {message}")]
    Run {
        /// The directory or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl LearnError {
    /// Whether a full disk stopped the run (its dataset or a checkpoint):
    /// room made, the same command continues.
    pub fn is_disk_full(&self) -> bool {
        match self {
            LearnError::Data(e) => e.is_disk_full(),
            LearnError::Checkpoint(checkpoint::CheckpointError::Io { source, .. }) => {
                mdqn_data::fs::is_full(source)
            }
            _ => false,
        }
    }
}
