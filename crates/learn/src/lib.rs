//! The experiment: Algorithm 1 of the paper ([`learner`]), its settings
//! ([`config`]), the paper's evaluation ([`eval`]), the
//! reward-optimal ceiling it can reach ([`oracle`]), and TensorBoard event
//! files to watch a run ([`tensorboard`]).

#![warn(missing_docs)]

pub mod checkpointed;
pub mod config;
pub mod eval;
pub mod learner;
pub mod oracle;
pub mod run_dir;
pub mod tensorboard;

pub use checkpointed::CheckpointSettings;
pub use config::ExperimentConfig;
pub use learner::{EpisodeFigures, LearnError, Phase, Progress, Run};
pub use run_dir::RunDir;
