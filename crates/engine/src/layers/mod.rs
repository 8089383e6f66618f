//! The layers.

mod conv;
mod elementwise;
mod linear;
mod pool;

pub use conv::Conv2d;
pub use elementwise::{Flatten, Relu, ToChannelsLast};
pub use linear::Linear;
pub use pool::MaxPool2d;
