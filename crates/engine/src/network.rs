//! Networks: a sequence of layers, and the seam where another backend fits.

use std::fmt;
use std::sync::Mutex;
use std::time::Instant;

use crate::{EngineError, Layer, Param, Precision, Tensor};

/// What a learner needs from a Q-network, whatever computes it.
///
/// The CPU engine implements it with [`Sequential`]; a GPU backend would
/// implement it with its own buffers and expose its parameters through the
/// same `Param` list (copied to the host when asked), so that the learner,
/// the optimiser and the checkpoints do not change.
pub trait Network: Send + Sync + fmt::Display {
    /// Computes the outputs of a batch and keeps what `backward` needs.
    fn forward(&mut self, input: Tensor) -> Result<&Tensor, EngineError>;

    /// Back-propagates `grad_output` (the shape of the last forward's output),
    /// adding into each parameter's gradient.
    fn backward(&mut self, grad_output: &Tensor) -> Result<(), EngineError>;

    /// Named parameters (`conv1.weight`, …) in a fixed order.
    fn params(&self) -> Vec<(String, &Param)>;

    /// Named parameters, mutable, in the order of [`Network::params`].
    fn params_mut(&mut self) -> Vec<(String, &mut Param)>;

    /// Sets every gradient to zero.
    fn zero_grad(&mut self) {
        for (_, p) in self.params_mut() {
            p.grad.fill_zero();
        }
    }

    /// The arithmetic of convolutions and linear layers from now on (master
    /// weights, gradients and the optimiser stay fp32).
    fn set_precision(&mut self, precision: Precision);
}

/// Time spent per layer (by its printed description), forward and backward,
/// summed over every [`Sequential`] of the process while profiling is on.
static PROFILE: Mutex<Option<Vec<(String, f64, f64)>>> = Mutex::new(None);

/// Starts (or restarts) per-layer timing of every [`Sequential`].
pub fn profile_start() {
    *PROFILE.lock().expect("profile lock") = Some(Vec::new());
}

/// Stops per-layer timing and returns (layer, forward seconds, backward
/// seconds), in order of first appearance.
pub fn profile_take() -> Vec<(String, f64, f64)> {
    PROFILE
        .lock()
        .expect("profile lock")
        .take()
        .unwrap_or_default()
}

fn profile_add(layer: &dyn Layer, forward: f64, backward: f64) {
    let mut guard = PROFILE.lock().expect("profile lock");
    if let Some(rows) = guard.as_mut() {
        let key = layer.to_string();
        match rows.iter_mut().find(|r| r.0 == key) {
            Some(r) => {
                r.1 += forward;
                r.2 += backward;
            }
            None => rows.push((key, forward, backward)),
        }
    }
}

fn profiling() -> bool {
    PROFILE.lock().expect("profile lock").is_some()
}

/// Layers applied one after another, as Torch7's `nn.Sequential`.
pub struct Sequential {
    layers: Vec<(String, Box<dyn Layer>)>,
    /// Input of the last forward, then each layer's output.
    activations: Vec<Tensor>,
}

impl Sequential {
    /// An empty sequence.
    pub fn new() -> Self {
        Self {
            layers: Vec::new(),
            activations: Vec::new(),
        }
    }

    /// Appends a layer; `name` prefixes its parameter names (`conv1`), or is
    /// empty for a layer without parameters.
    pub fn push(mut self, name: &str, layer: impl Layer + 'static) -> Self {
        self.layers.push((name.to_string(), Box::new(layer)));
        self
    }

    /// Output dimensions for an input shape, or which layer refuses it.
    pub fn output_dims(&self, input: &[usize]) -> Result<Vec<usize>, EngineError> {
        let mut d = input.to_vec();
        for (i, (_, l)) in self.layers.iter().enumerate() {
            d = l
                .output_dims(&d)
                .map_err(|e| EngineError::Shape(format!("layer ({}): {e}", i + 1)))?;
        }
        Ok(d)
    }

    /// The layers, for inspection.
    pub fn layers(&self) -> impl Iterator<Item = &dyn Layer> {
        self.layers.iter().map(|(_, l)| l.as_ref())
    }
}

impl Default for Sequential {
    fn default() -> Self {
        Self::new()
    }
}

impl Network for Sequential {
    fn forward(&mut self, input: Tensor) -> Result<&Tensor, EngineError> {
        self.output_dims(input.dims())?;
        self.activations.clear();
        self.activations.push(input);
        let timed = profiling();
        for (_, layer) in &mut self.layers {
            let t = timed.then(Instant::now);
            let y = layer.forward(self.activations.last().expect("input pushed"));
            if let Some(t) = t {
                profile_add(layer.as_ref(), t.elapsed().as_secs_f64(), 0.0);
            }
            self.activations.push(y);
        }
        Ok(self.activations.last().expect("input pushed"))
    }

    fn backward(&mut self, grad_output: &Tensor) -> Result<(), EngineError> {
        let Some(out) = self.activations.last() else {
            return Err(EngineError::State("backward called before forward".into()));
        };
        if out.dims() != grad_output.dims() {
            return Err(EngineError::Shape(format!(
                "output gradient {:?} does not match the output {:?}",
                grad_output.dims(),
                out.dims()
            )));
        }
        // The first layer with parameters needs no input gradient, nor does
        // anything before it.
        let first_learning = self
            .layers
            .iter()
            .position(|(_, l)| !l.params().is_empty())
            .unwrap_or(self.layers.len());
        let mut grad = None::<Tensor>;
        for i in (first_learning..self.layers.len()).rev() {
            let g = grad.as_ref().unwrap_or(grad_output);
            let need = i > first_learning;
            let (x, y) = (&self.activations[i], &self.activations[i + 1]);
            let t = profiling().then(Instant::now);
            let next = self.layers[i].1.backward(x, y, g, need);
            if let Some(t) = t {
                profile_add(self.layers[i].1.as_ref(), 0.0, t.elapsed().as_secs_f64());
            }
            grad = next;
        }
        Ok(())
    }

    fn zero_grad(&mut self) {
        // Through each layer, so that packed weights survive.
        for (_, l) in &mut self.layers {
            l.zero_grad();
        }
    }

    fn set_precision(&mut self, precision: Precision) {
        for (_, l) in &mut self.layers {
            l.set_precision(precision);
        }
    }

    fn params(&self) -> Vec<(String, &Param)> {
        self.layers
            .iter()
            .flat_map(|(name, l)| {
                l.params()
                    .into_iter()
                    .map(move |p| (format!("{name}.{}", p.name), p))
            })
            .collect()
    }

    fn params_mut(&mut self) -> Vec<(String, &mut Param)> {
        self.layers
            .iter_mut()
            .flat_map(|(name, l)| {
                let name = name.clone();
                l.params_mut()
                    .into_iter()
                    .map(move |p| (format!("{name}.{}", p.name), p))
            })
            .collect()
    }
}

impl fmt::Display for Sequential {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "nn.Sequential {{\n  [input")?;
        for i in 0..self.layers.len() {
            write!(f, " -> ({})", i + 1)?;
        }
        writeln!(f, " -> output]")?;
        for (i, (name, l)) in self.layers.iter().enumerate() {
            if name.is_empty() {
                writeln!(f, "  ({}): {l}", i + 1)?;
            } else {
                writeln!(f, "  ({}): {l}  [{name}]", i + 1)?;
            }
        }
        write!(f, "}}")
    }
}
