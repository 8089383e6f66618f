//! ε-greedy action selection with linear annealing.

use rand::Rng;

/// ε annealed linearly from `start` to `end` over `steps` steps, then held.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearEpsilon {
    /// ε at step 0.
    pub start: f64,
    /// ε from step `steps` on.
    pub end: f64,
    /// Length of the annealing.
    pub steps: u64,
}

impl LinearEpsilon {
    /// The paper's schedule: 1 → 0.1 over 28 000 steps.
    pub const PAPER: LinearEpsilon = LinearEpsilon {
        start: 1.0,
        end: 0.1,
        steps: 28_000,
    };
    /// The original code's schedule: 1 → 0.1 over 30 000 steps.
    pub const ORIGINAL: LinearEpsilon = LinearEpsilon {
        start: 1.0,
        end: 0.1,
        steps: 30_000,
    };

    /// ε at a step.
    pub fn at(&self, step: u64) -> f64 {
        if self.steps == 0 || step >= self.steps {
            return self.end;
        }
        self.start + (self.end - self.start) * step as f64 / self.steps as f64
    }
}

impl Default for LinearEpsilon {
    fn default() -> Self {
        Self::PAPER
    }
}

/// A chosen action and how it was chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Choice {
    /// Action index.
    pub action: usize,
    /// Greedy on the fused values (`false`: random).
    pub greedy: bool,
}

/// With probability ε a uniformly random action, otherwise the greedy one.
pub fn epsilon_greedy(
    greedy_action: usize,
    actions: usize,
    epsilon: f64,
    rng: &mut impl Rng,
) -> Choice {
    if rng.random::<f64>() < epsilon {
        Choice {
            action: rng.random_range(0..actions),
            greedy: false,
        }
    } else {
        Choice {
            action: greedy_action,
            greedy: true,
        }
    }
}
