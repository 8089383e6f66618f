//! mdqn's numerical engine.
//!
//! Layers in the manner of Torch7's `nn`: each a small [`Layer`] with an
//! explicit `forward` and `backward`, composed into a [`Sequential`] that
//! prints like Torch7's and that implements [`Network`], the interface the
//! learner uses. Tensors are dense `f32`; convolutions and pooling work
//! channels-last (`[N, H, W, C]`) because that is what lets the kernels keep
//! 16 output channels in one AVX-512 register (see [`kernels`]).

#![warn(missing_docs)]

pub mod kernels;
mod layer;
pub mod layers;
mod network;
mod tensor;

pub use kernels::{from_bf16, to_bf16, Isa, Precision};
pub use layer::{Layer, Param};
pub use network::{profile_start, profile_take, Network, Sequential};
pub use tensor::Tensor;

/// What can go wrong in the engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A tensor has the wrong shape for an operation.
    #[error("shape error: {0}")]
    Shape(String),
    /// An operation was called out of order.
    #[error("{0}")]
    State(String),
}
