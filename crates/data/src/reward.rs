//! From raw reward signals to learning rewards.

/// The reward function of the paper: a successful handshake (the touch
/// signal above a threshold) earns `success`, a failed one (a negative raw
/// signal) `penalty`, everything else 0; and, beyond the paper, a small
/// cost for each action that reaches out to people (see `costs`), and the
/// whole in a unit of mdqn's choosing (see `scale`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardRule {
    /// Raw readings above this are a successful handshake (original: 3).
    pub threshold: f64,
    /// Reward of a success (paper: 1).
    pub success: f64,
    /// Reward of a failed handshake (paper: −0.1).
    pub penalty: f64,
    /// What each action costs (wait, look, wave, handshake), subtracted
    /// from its reward. The paper's rule has none; a small cost for the
    /// actions that move towards people breaks the ties of an empty room,
    /// where the paper's reward cannot prefer waiting.
    pub costs: [f64; 4],
    /// What the learning reward is multiplied by (paper: 1): the unit of
    /// the values the networks learn. It changes no preference between
    /// actions; the learner learns them better at 10 than at 1, for reasons
    /// not yet measured (README, "Reproducing the paper").
    pub scale: f64,
}

impl Default for RewardRule {
    fn default() -> Self {
        Self {
            threshold: 3.0,
            success: 1.0,
            penalty: -0.1,
            costs: [0.0; 4],
            scale: 1.0,
        }
    }
}

impl RewardRule {
    /// The paper's rule with another failure penalty.
    pub fn with_penalty(penalty: f64) -> Self {
        Self {
            penalty,
            ..Self::default()
        }
    }

    /// The learning reward of a raw signal after `action` (0…3).
    pub fn reward(&self, raw: f64, action: usize) -> f64 {
        let signal = if raw > self.threshold {
            self.success
        } else if raw < 0.0 {
            self.penalty
        } else {
            0.0
        };
        (signal - self.costs.get(action).copied().unwrap_or(0.0)) * self.scale
    }

    /// A description for dataset metadata.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "raw>{}:{:+}, raw<0:{:+}, else 0",
            self.threshold, self.success, self.penalty
        );
        if self.costs.iter().any(|&c| c != 0.0) {
            let [w, l, h, k] = self.costs;
            s.push_str(&format!("; costs W{w} L{l} H{h} S{k}"));
        }
        if self.scale != 1.0 {
            s.push_str(&format!("; all times {}", self.scale));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::RewardRule;

    #[test]
    fn costs_are_subtracted_per_action_and_the_paper_has_none() {
        let paper = RewardRule::default();
        assert_eq!(paper.reward(50.0, 3), 1.0);
        assert_eq!(paper.reward(-1.0, 3), -0.1);
        assert_eq!(paper.reward(0.0, 2), 0.0);
        assert_eq!(paper.describe(), "raw>3:+1, raw<0:-0.1, else 0");
        let costly = RewardRule {
            costs: [0.0, 0.01, 0.02, 0.0],
            ..paper
        };
        assert_eq!(costly.reward(0.0, 0), 0.0);
        assert_eq!(costly.reward(0.0, 1), -0.01);
        assert_eq!(costly.reward(0.0, 2), -0.02);
        assert_eq!(costly.reward(50.0, 3), 1.0);
        assert!(costly.describe().ends_with("costs W0 L0.01 H0.02 S0"));
        let scaled = RewardRule {
            scale: 10.0,
            ..costly
        };
        assert!((scaled.reward(0.0, 2) + 0.2).abs() < 1e-12);
        assert_eq!(scaled.reward(50.0, 3), 10.0);
        assert_eq!(scaled.reward(-1.0, 3), -1.0);
        assert!(scaled.describe().ends_with("S0; all times 10"));
    }
}
