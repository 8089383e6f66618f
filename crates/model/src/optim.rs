//! RMSProp, as the original (centred) and in its plain form.

use mdqn_engine::Network;

/// Which RMSProp.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RmsPropKind {
    /// The DeepMind DQN code's, used by the original:
    /// `g = d·g + (1−d)·∇`, `g2 = d·g2 + (1−d)·∇²`,
    /// `θ −= lr · ∇ / sqrt(g2 − g² + ε)`.
    Centred,
    /// `g2 = d·g2 + (1−d)·∇²`, `θ −= lr · ∇ / (sqrt(g2) + ε)`.
    Plain,
}

/// RMSProp settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RmsPropConfig {
    /// Variant.
    pub kind: RmsPropKind,
    /// Learning rate (original: 0.00025).
    pub lr: f32,
    /// Decay of the running averages (original: 0.95).
    pub decay: f32,
    /// Added under the square root (original: 0.01).
    pub eps: f32,
}

impl Default for RmsPropConfig {
    /// The original's: centred, lr 0.00025, decay 0.95, ε 0.01.
    fn default() -> Self {
        Self {
            kind: RmsPropKind::Centred,
            lr: 0.00025,
            decay: 0.95,
            eps: 0.01,
        }
    }
}

/// RMSProp with its running averages, one pair per parameter tensor.
///
/// The original ascends `θ += lr·Δ` along the gradient of the TD error's
/// target direction; mdqn descends the loss's gradient, which is the same
/// step: the running mean square is sign-blind and the running mean flips
/// sign with the gradient, so `g2 − g²` is unchanged.
#[derive(Clone, Debug)]
pub struct RmsProp {
    /// Settings.
    pub config: RmsPropConfig,
    /// Running mean of the gradient, per parameter (zero for `Plain`).
    pub mean_grad: Vec<Vec<f32>>,
    /// Running mean of the squared gradient, per parameter.
    pub mean_square: Vec<Vec<f32>>,
    /// Updates applied so far.
    pub updates: u64,
}

impl RmsProp {
    /// Zero state for the parameters of `net`.
    pub fn new(config: RmsPropConfig, net: &dyn Network) -> Self {
        let sizes: Vec<usize> = net.params().iter().map(|(_, p)| p.value.len()).collect();
        Self {
            config,
            mean_grad: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            mean_square: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            updates: 0,
        }
    }

    /// Applies one update from the gradients held in `net`.
    pub fn step(&mut self, net: &mut dyn Network) {
        let c = self.config;
        let d = c.decay;
        for (i, (_, p)) in net.params_mut().into_iter().enumerate() {
            let (g, g2) = (&mut self.mean_grad[i], &mut self.mean_square[i]);
            let grad = p.grad.data();
            let value = p.value.data_mut();
            for j in 0..value.len() {
                let gr = grad[j];
                g2[j] = d * g2[j] + (1.0 - d) * gr * gr;
                let denom = match c.kind {
                    RmsPropKind::Centred => {
                        g[j] = d * g[j] + (1.0 - d) * gr;
                        (g2[j] - g[j] * g[j] + c.eps).sqrt()
                    }
                    RmsPropKind::Plain => g2[j].sqrt() + c.eps,
                };
                value[j] -= c.lr * gr / denom;
            }
        }
        self.updates += 1;
    }
}
