//! Figures of an interaction log (actions and raw rewards per day): how
//! often handshakes succeed, overall and after each other action. The same
//! arithmetic reads the authors' real logs and the simulator's, so that the
//! two can be set side by side (`mdqn sim calibrate`).

/// Handshake figures of a log.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HandshakeFigures {
    /// Handshakes offered.
    pub handshakes: usize,
    /// Of those, taken (raw reading above the threshold).
    pub successes: usize,
    /// Handshakes right after each action (wait, look, wave, handshake)
    /// of the same day, and how many of them succeeded.
    pub after: [(usize, usize); 4],
}

impl HandshakeFigures {
    /// Share of handshakes that succeeded.
    pub fn success_rate(&self) -> f64 {
        self.successes as f64 / self.handshakes.max(1) as f64
    }

    /// Share of handshakes right after `action` (0…3) that succeeded.
    pub fn success_after(&self, action: usize) -> f64 {
        let (n, s) = self.after[action];
        s as f64 / n.max(1) as f64
    }

    /// Adds one day: actions 0…3 and their raw rewards, step by step.
    pub fn add_day(&mut self, actions: &[usize], raw: &[f64], threshold: f64) {
        const HANDSHAKE: usize = 3;
        for (i, (&a, &r)) in actions.iter().zip(raw).enumerate() {
            if a != HANDSHAKE {
                continue;
            }
            let ok = r > threshold;
            self.handshakes += 1;
            self.successes += ok as usize;
            if let Some(&prev) = i.checked_sub(1).and_then(|j| actions.get(j)) {
                if let Some(slot) = self.after.get_mut(prev) {
                    slot.0 += 1;
                    slot.1 += ok as usize;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::HandshakeFigures;

    #[test]
    fn counts_successes_overall_and_after_each_action() {
        let mut f = HandshakeFigures::default();
        // wait, handshake ok, wave, handshake failed, handshake ok
        f.add_day(&[0, 3, 2, 3, 3], &[0.0, 50.0, 0.0, -1.0, 10.0], 3.0);
        // A day's first step has no previous action.
        f.add_day(&[3, 1], &[2.0, 0.0], 3.0);
        assert_eq!(f.handshakes, 4);
        assert_eq!(f.successes, 2);
        assert_eq!(f.after, [(1, 1), (0, 0), (1, 0), (1, 1)]);
        assert_eq!(f.success_rate(), 0.5);
        assert_eq!(f.success_after(0), 1.0);
        assert_eq!(f.success_after(1), 0.0);
    }
}
