//! From raw reward signals to learning rewards.

/// The reward function of the paper: a successful handshake (the touch
/// signal above a threshold) earns `success`, a failed one (a negative raw
/// signal) `penalty`, everything else 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardRule {
    /// Raw readings above this are a successful handshake (original: 3).
    pub threshold: f64,
    /// Reward of a success (paper: 1).
    pub success: f64,
    /// Reward of a failed handshake (paper: −0.1).
    pub penalty: f64,
}

impl Default for RewardRule {
    fn default() -> Self {
        Self {
            threshold: 3.0,
            success: 1.0,
            penalty: -0.1,
        }
    }
}

impl RewardRule {
    /// The rule with another failure penalty.
    pub fn with_penalty(penalty: f64) -> Self {
        Self {
            penalty,
            ..Self::default()
        }
    }

    /// The learning reward of a raw signal.
    pub fn reward(&self, raw: f64) -> f64 {
        if raw > self.threshold {
            self.success
        } else if raw < 0.0 {
            self.penalty
        } else {
            0.0
        }
    }

    /// A description for dataset metadata.
    pub fn describe(&self) -> String {
        format!(
            "raw>{}:{:+}, raw<0:{:+}, else 0",
            self.threshold, self.success, self.penalty
        )
    }
}
