//! What a robot records, and what the learner replays.
//!
//! - [`dataset`]: interaction datasets in SQLite, one transaction per step,
//!   frames compressed and stored once.
//! - [`codec`]: the frame codecs.
//! - [`deephri`]: import and export of the authors' published layout.
//! - [`replay`]: the replay memory of Algorithm 1.
//! - [`reward`]: from raw reward signals to learning rewards.

#![warn(missing_docs)]

pub mod codec;
pub mod dataset;
pub mod deephri;
pub mod fs;
pub mod logs;
pub mod replay;
pub mod reward;

pub use dataset::{
    CompressedFrames, CompressedState, DataError, Dataset, DecisionRecord, Durability,
    EncodedFrame, EncodedState, EpisodeMeta, EpisodeSummary, Judgement, PreparedState, StepRecord,
    Synced, SIMULATOR_JUDGE,
};
pub use reward::RewardRule;
