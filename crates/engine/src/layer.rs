//! The layer interface: small forward/backward pairs, as in Torch7's `nn`.

use std::fmt;

use crate::{Precision, Tensor};

/// A learnable tensor and the gradient accumulated for it.
#[derive(Clone, Debug)]
pub struct Param {
    /// Name inside its layer (`weight`, `bias`).
    pub name: &'static str,
    /// Current value, in PyTorch's layout for the layer.
    pub value: Tensor,
    /// Gradient of the loss with respect to `value`, same layout.
    pub grad: Tensor,
}

impl Param {
    /// A parameter with a zero gradient.
    pub fn new(name: &'static str, value: Tensor) -> Self {
        let grad = Tensor::zeros(value.dims());
        Self { name, value, grad }
    }
}

/// One layer: a forward map and its backward (vector–Jacobian) map.
///
/// `backward` receives the same `input` and the `output` that `forward`
/// produced, so that layers need not copy them. It adds parameter gradients
/// into [`Param::grad`] and returns the gradient with respect to the input when
/// `need_input_grad` is set (the first layer of a network needs none).
pub trait Layer: Send + Sync + fmt::Display {
    /// Output dimensions for a given input shape, or a message saying why the
    /// shape is not accepted.
    fn output_dims(&self, input: &[usize]) -> Result<Vec<usize>, String>;

    /// Computes the output for `input`.
    fn forward(&mut self, input: &Tensor) -> Tensor;

    /// Back-propagates `grad_output` (same shape as `output`).
    fn backward(
        &mut self,
        input: &Tensor,
        output: &Tensor,
        grad_output: &Tensor,
        need_input_grad: bool,
    ) -> Option<Tensor>;

    /// Learnable parameters, in a fixed order.
    fn params(&self) -> Vec<&Param> {
        Vec::new()
    }

    /// Learnable parameters, mutable, in the order of [`Layer::params`].
    /// A layer that keeps derived copies of its weights (packed layouts)
    /// drops them here: the values may change.
    fn params_mut(&mut self) -> Vec<&mut Param> {
        Vec::new()
    }

    /// Sets every parameter gradient to zero (values unchanged).
    fn zero_grad(&mut self) {
        for p in self.params_mut() {
            p.grad.fill_zero();
        }
    }

    /// The arithmetic of the layer's products from now on; layers without
    /// products ignore it.
    fn set_precision(&mut self, _precision: Precision) {}
}
