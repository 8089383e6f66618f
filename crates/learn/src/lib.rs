//! The experiment: Algorithm 1 of the paper ([`learner`]), its settings
//! ([`config`]), and the paper's evaluation ([`eval`]).

#![warn(missing_docs)]

pub mod config;
pub mod eval;
pub mod learner;

pub use config::ExperimentConfig;
pub use learner::{EpisodeFigures, LearnError, Phase, Progress, Run};
