//! The multimodal deep Q-network of Qureshi et al. (2016).
//!
//! Two identical streams ([`arch::stream_network`]), grey and depth, each a
//! DQN of its own ([`dqn::StreamDqn`]: online and target network, RMSProp,
//! clipped TD error); their Q-values are fused only to act ([`fusion`]).
//! [`checkpoint`] stores everything as safetensors with PyTorch's names;
//! [`import`] reads the authors' Torch7 models.

#![warn(missing_docs)]

pub mod arch;
pub mod checkpoint;
pub mod dqn;
pub mod fusion;
pub mod import;
pub mod mdqn;
pub mod optim;
pub mod policy;
pub mod provenance;

pub use arch::{input_tensor, Action, ACTIONS, FRAMES, SIDE, STATE_DIMS, STATE_LEN};
pub use dqn::{DqnConfig, GradReduction, Minibatch, NextValues, Precisions, StreamDqn};
pub use fusion::Normalisation;
pub use mdqn::{Camera, Counters, Decision, Mdqn};
pub use mdqn_engine::Precision;
pub use optim::{RmsPropConfig, RmsPropKind};
pub use provenance::{Origin, Provenance, StreamChoice};
