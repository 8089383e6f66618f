//! The multimodal DQN: a grey stream and a depth stream, fused to act.

use mdqn_engine::{EngineError, Tensor};

use crate::arch::ACTIONS;
use crate::dqn::{DqnConfig, Minibatch, Precisions, StreamDqn, UpdateStats};
use crate::fusion::{fuse, Fused, Normalisation};
use crate::optim::RmsPropConfig;

pub use mdqn_frames::Camera;

/// Counters that a checkpoint carries so that a run can resume.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Episodes (days) completed.
    pub episodes: u64,
    /// Data-generation steps taken (drives ε).
    pub steps: u64,
    /// Minibatch updates applied to each stream.
    pub updates: u64,
}

/// The two streams and their counters.
pub struct Mdqn {
    /// Grey stream.
    pub gray: StreamDqn,
    /// Depth stream.
    pub depth: StreamDqn,
    /// Progress counters.
    pub counters: Counters,
}

/// One decision: each stream's Q-values and the fusion.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// Grey stream's Q-values, if a grey state was given.
    pub gray: Option<Vec<f32>>,
    /// Depth stream's Q-values, if a depth state was given.
    pub depth: Option<Vec<f32>>,
    /// The fused values.
    pub fused: Fused,
}

impl Decision {
    /// The greedy action on the fused values.
    pub fn action(&self) -> usize {
        self.fused.argmax()
    }
}

impl Mdqn {
    /// Both streams initialised from one seed (the depth stream from
    /// `seed + 1`), targets equal to the online networks.
    pub fn new(seed: u64, rmsprop: RmsPropConfig) -> Self {
        Self {
            gray: StreamDqn::new(seed, rmsprop),
            depth: StreamDqn::new(seed.wrapping_add(1), rmsprop),
            counters: Counters::default(),
        }
    }

    /// One stream.
    pub fn stream(&self, kind: Camera) -> &StreamDqn {
        match kind {
            Camera::Gray => &self.gray,
            Camera::Depth => &self.depth,
        }
    }

    /// One stream, mutable.
    pub fn stream_mut(&mut self, kind: Camera) -> &mut StreamDqn {
        match kind {
            Camera::Gray => &mut self.gray,
            Camera::Depth => &mut self.depth,
        }
    }

    /// Q-values of one state per stream given (`[1, 8, 198, 198]` each; at
    /// least one), and their fusion. The two streams run in parallel.
    pub fn decide(
        &mut self,
        gray: Option<Tensor>,
        depth: Option<Tensor>,
        rule: Normalisation,
    ) -> Result<Decision, EngineError> {
        let (g, d) = rayon::join(
            || gray.map(|s| self.gray.q_values(s)).transpose(),
            || depth.map(|s| self.depth.q_values(s)).transpose(),
        );
        let first_row = |t: Tensor| t.data()[..ACTIONS].to_vec();
        let (g, d) = (g?.map(first_row), d?.map(first_row));
        let present: Vec<&[f32]> = [g.as_deref(), d.as_deref()].into_iter().flatten().collect();
        if present.is_empty() {
            return Err(EngineError::State(
                "a decision needs a grey or a depth state".into(),
            ));
        }
        let fused = fuse(&present, rule);
        Ok(Decision {
            gray: g,
            depth: d,
            fused,
        })
    }

    /// One update of each stream given a minibatch, independently (each
    /// from its own Q-values), the two in parallel.
    pub fn update(
        &mut self,
        gray: Option<Minibatch>,
        depth: Option<Minibatch>,
        cfg: &DqnConfig,
    ) -> Result<[Option<UpdateStats>; 2], EngineError> {
        let (g, d) = rayon::join(
            || gray.map(|b| self.gray.update(b, cfg)).transpose(),
            || depth.map(|b| self.depth.update(b, cfg)).transpose(),
        );
        self.counters.updates += 1;
        Ok([g?, d?])
    }

    /// The precision of both streams' updates and decisions.
    pub fn set_precision(&mut self, precision: Precisions) {
        self.gray.precision = precision;
        self.depth.precision = precision;
    }

    /// θ⁻ ← θ for both streams.
    pub fn sync_targets(&mut self) {
        self.gray.sync_target();
        self.depth.sync_target();
    }
}
