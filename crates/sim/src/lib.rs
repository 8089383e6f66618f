//! mdqn's social simulator: the embedded default environment.
//!
//! A robot stands in a place ([`place`]: cafeteria, reception with stairs,
//! common room) where people ([`person`]) arrive, pass, stop, work, carry
//! things, phone, take photos, talk, and respond to the robot by the
//! behaviour model of [`world`] (parameters in `config/behaviour.toml`).
//! The robot's grey and depth cameras are rendered by [`render`]; every
//! state has a [`truth`] of which actions are appropriate; [`scenario`] is
//! the catalogue of the paper's situations. [`Simulator`] implements
//! [`mdqn_env::Environment`]. It knows nothing of Q-values.

#![warn(missing_docs)]

pub mod config;
pub mod person;
pub mod place;
pub mod reference;
pub mod render;
pub mod scenario;
mod sim;
pub mod truth;
pub mod world;

pub use config::{Behaviour, FramesAt};
pub use sim::{SimConfig, Simulator};
