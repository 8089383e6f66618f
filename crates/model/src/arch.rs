//! The network of one stream (paper §V.B, with the original's padding).

use mdqn_engine::layers::{Conv2d, Flatten, Linear, MaxPool2d, Relu};
use mdqn_engine::{Network, Sequential};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use mdqn_frames::{FRAMES, SIDE};
/// The four legal actions.
pub const ACTIONS: usize = 4;
/// Shape of one stream's input for one state, `[frames, height, width]`.
pub const STATE_DIMS: [usize; 3] = [FRAMES, SIDE, SIDE];
/// Values in one stream's state.
pub const STATE_LEN: usize = FRAMES * SIDE * SIDE;

/// The network's input for a minibatch of one stream's states, as the
/// replay memory and the dataset hold them (bytes, [`mdqn_frames::input_values`]).
pub fn input_tensor(states: &[&[u8]]) -> Result<mdqn_engine::Tensor, mdqn_engine::EngineError> {
    if let Some(s) = states.iter().find(|s| s.len() != STATE_LEN) {
        return Err(mdqn_engine::EngineError::Shape(format!(
            "a state of {} bytes, where one stream's is {STATE_LEN}",
            s.len()
        )));
    }
    let mut t = mdqn_engine::Tensor::for_overwrite(&[states.len(), FRAMES, SIDE, SIDE]);
    for (s, out) in states.iter().zip(t.data_mut().chunks_exact_mut(STATE_LEN)) {
        mdqn_frames::input_values(s, out);
    }
    Ok(t)
}

/// The robot's actions, in the order of the network's outputs (shared with
/// the environments).
pub use mdqn_env::Action;

/// One stream's Q-network, freshly built with zero weights:
/// C1 16@9×9/3 pad 1 → pool → C2 32@5×5 → pool → C3 64@5×5 → pool →
/// FC 256 → 4, ReLU after each convolution and after FC1. Parameter names
/// are PyTorch's (`conv1.weight` …).
pub fn stream_network() -> Sequential {
    Sequential::new()
        .push(
            "conv1",
            Conv2d::new(FRAMES, 16, 9, 3, 1, true).with_nchw_input(),
        )
        .push("", MaxPool2d::new(2, 2))
        .push("conv2", Conv2d::new(16, 32, 5, 1, 0, true))
        .push("", MaxPool2d::new(2, 2))
        .push("conv3", Conv2d::new(32, 64, 5, 1, 0, true))
        .push("", MaxPool2d::new(2, 2))
        .push("", Flatten)
        .push("fc1", Linear::new(1600, 256))
        .push("", Relu)
        .push("fc2", Linear::new(256, ACTIONS))
}

/// Torch7's default initialisation: every weight and bias uniform in
/// ±1/√fan_in, fan_in being the inputs of one output unit.
pub fn init_torch7(net: &mut dyn Network, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut fan_in = 1;
    for (name, p) in net.params_mut() {
        if name.ends_with(".weight") {
            fan_in = p.value.dims()[1..].iter().product::<usize>();
        }
        let bound = 1.0 / (fan_in as f32).sqrt();
        p.value
            .data_mut()
            .iter_mut()
            .for_each(|v| *v = rng.random_range(-bound..bound));
    }
}
