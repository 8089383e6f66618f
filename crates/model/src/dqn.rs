//! One stream's DQN: online and target networks, and the update on a
//! minibatch.

use mdqn_engine::{EngineError, Network, Precision, Tensor};

use crate::arch::{self, ACTIONS};
use crate::fusion::argmax;
use crate::optim::{RmsProp, RmsPropConfig};

/// How per-sample gradients combine over a minibatch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum GradReduction {
    /// Summed, as the original (its `dw` accumulates each sample's gradient):
    /// the step grows with the minibatch size.
    #[default]
    Sum,
    /// Averaged, as most PyTorch code does.
    Mean,
}

/// Settings of the DQN update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DqnConfig {
    /// Discount γ (paper: 0.99).
    pub gamma: f32,
    /// TD error clipped to `[−c, c]` before back-propagation (paper: 1);
    /// `None` for no clipping.
    pub td_clip: Option<f32>,
    /// Sum or mean over the minibatch.
    pub reduction: GradReduction,
    /// Optimiser.
    pub rmsprop: RmsPropConfig,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            td_clip: Some(1.0),
            reduction: GradReduction::Sum,
            rmsprop: RmsPropConfig::default(),
        }
    }
}

/// A minibatch of transitions for one stream.
pub struct Minibatch {
    /// States `[N, 8, 198, 198]`.
    pub states: Tensor,
    /// Action taken in each state.
    pub actions: Vec<usize>,
    /// Learning reward of each transition.
    pub rewards: Vec<f32>,
    /// Whether the next state is terminal (no bootstrap).
    pub terminal: Vec<bool>,
    /// What to bootstrap from.
    pub next: NextValues,
}

/// The bootstrap term of the targets.
pub enum NextValues {
    /// Next states `[N, 8, 198, 198]`, evaluated by the target network.
    States(Tensor),
    /// `max_a Q̂(s′, a)` already computed (the target network is frozen for a
    /// whole training phase, so a learner may compute it once per state).
    MaxQ(Vec<f32>),
}

/// Figures of one update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// Mean |TD error| before clipping.
    pub mean_abs_td: f32,
    /// Mean over the minibatch of `max_a Q(s, a)`.
    pub mean_max_q: f32,
}

/// The arithmetic of the networks' products in each use (master weights,
/// gradients and RMSProp are fp32 in both).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Precisions {
    /// Updates: the target network on s′ and the online network forward
    /// and backward.
    pub training: Precision,
    /// Decisions: the online network on one state.
    pub acting: Precision,
}

/// One stream's DQN: the online network, its frozen target copy and the
/// optimiser's state.
pub struct StreamDqn {
    /// The network being trained, `Q(s, a; θ)`.
    pub online: Box<dyn Network>,
    /// The target network, `Q̂(s, a; θ⁻)`.
    pub target: Box<dyn Network>,
    /// RMSProp state for `online`.
    pub optimizer: RmsProp,
    /// The precision of updates and of decisions.
    pub precision: Precisions,
}

impl StreamDqn {
    /// A stream initialised as Torch7 does, from a seed, with θ⁻ = θ.
    pub fn new(seed: u64, rmsprop: RmsPropConfig) -> Self {
        let mut online: Box<dyn Network> = Box::new(arch::stream_network());
        arch::init_torch7(online.as_mut(), seed);
        let mut target: Box<dyn Network> = Box::new(arch::stream_network());
        copy_params(online.as_ref(), target.as_mut());
        let optimizer = RmsProp::new(rmsprop, online.as_ref());
        Self {
            online,
            target,
            optimizer,
            precision: Precisions::default(),
        }
    }

    /// θ⁻ ← θ.
    pub fn sync_target(&mut self) {
        copy_params(self.online.as_ref(), self.target.as_mut());
    }

    /// Q-values `[N, 4]` of the online network, in the acting precision.
    pub fn q_values(&mut self, states: Tensor) -> Result<Tensor, EngineError> {
        self.online.set_precision(self.precision.acting);
        self.online.forward(states).cloned()
    }

    /// `max_a Q̂(s′, a)` of the target network for each state, in the
    /// training precision.
    pub fn target_max_q(&mut self, states: Tensor) -> Result<Vec<f32>, EngineError> {
        self.target.set_precision(self.precision.training);
        let q = self.target.forward(states)?;
        Ok(q.data()
            .chunks_exact(ACTIONS)
            .map(|r| r[argmax(r)])
            .collect())
    }

    /// One gradient step on the loss `(y − Q(s, a))²` with the TD error
    /// clipped: `y = r` for terminal transitions, else `r + γ·max Q̂(s′)`.
    #[allow(clippy::needless_range_loop)] // one index into six parallel arrays
    pub fn update(
        &mut self,
        batch: Minibatch,
        cfg: &DqnConfig,
    ) -> Result<UpdateStats, EngineError> {
        let n = batch.actions.len();
        if batch.rewards.len() != n
            || batch.terminal.len() != n
            || batch.states.dims().first() != Some(&n)
        {
            return Err(EngineError::Shape(format!(
                "minibatch of {n} actions has {} rewards, {} terminal flags and {:?} states",
                batch.rewards.len(),
                batch.terminal.len(),
                batch.states.dims()
            )));
        }
        let next_max = match batch.next {
            NextValues::States(s) => self.target_max_q(s)?,
            NextValues::MaxQ(v) => v,
        };
        if next_max.len() != n {
            return Err(EngineError::Shape(format!(
                "{} next values for {n} transitions",
                next_max.len()
            )));
        }
        self.online.set_precision(self.precision.training);
        let q = self.online.forward(batch.states)?;
        let mut grad = Tensor::zeros(q.dims());
        let scale = match cfg.reduction {
            GradReduction::Sum => 1.0,
            GradReduction::Mean => 1.0 / n as f32,
        };
        let mut stats = UpdateStats::default();
        for i in 0..n {
            let row = &q.data()[i * ACTIONS..(i + 1) * ACTIONS];
            let a = batch.actions[i];
            if a >= ACTIONS {
                return Err(EngineError::Shape(format!(
                    "action {a} out of range 0..{ACTIONS}"
                )));
            }
            let y = if batch.terminal[i] {
                batch.rewards[i]
            } else {
                batch.rewards[i] + cfg.gamma * next_max[i]
            };
            let td = y - row[a];
            stats.mean_abs_td += td.abs() / n as f32;
            stats.mean_max_q += row[argmax(row)] / n as f32;
            let td = cfg.td_clip.map_or(td, |c| td.clamp(-c, c));
            // d/dQ of ½(y − Q)², with the clipped error.
            grad.data_mut()[i * ACTIONS + a] = -td * scale;
        }
        self.online.zero_grad();
        self.online.backward(&grad)?;
        self.optimizer.step(self.online.as_mut());
        Ok(stats)
    }
}

/// Copies every parameter value of `from` into `to` (same architecture).
pub fn copy_params(from: &dyn Network, to: &mut dyn Network) {
    for ((_, src), (_, dst)) in from.params().into_iter().zip(to.params_mut()) {
        dst.value.data_mut().copy_from_slice(src.value.data());
    }
}
