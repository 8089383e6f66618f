//! Deterministic steps for the dataset tests: the same (episode, step)
//! always gives the same frames, so that a reader can check them bit for bit.

use mdqn_data::{DecisionRecord, StepRecord};
use mdqn_frames::Frame;

pub fn frame(seed: u64, bits: u8, w: usize, h: usize) -> Frame {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let pixels = (0..w * h)
        .map(|p| {
            // Smooth gradients with noise, like camera frames.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let base = ((p % w) + (p / w) + seed as usize) as u16;
            if bits == 16 {
                (base.wrapping_mul(7) % 4000) + (x % 8) as u16
            } else {
                (base % 200) + (x % 16) as u16
            }
        })
        .collect();
    Frame {
        width: w,
        height: h,
        bits,
        pixels,
    }
}

pub fn step(episode: i64, step: i64, w: usize, h: usize) -> StepRecord {
    let seed = (episode as u64) << 32 | step as u64;
    StepRecord {
        episode,
        step,
        gray: (0..8).map(|i| frame(seed * 16 + i, 8, w, h)).collect(),
        depth: (0..8).map(|i| frame(seed * 16 + 8 + i, 16, w, h)).collect(),
        action: (step % 4) as u8,
        raw_reward: if step % 4 == 3 {
            if step % 8 == 3 {
                55.0
            } else {
                -1.0
            }
        } else {
            0.0
        },
        reward: if step % 4 == 3 {
            if step % 8 == 3 {
                1.0
            } else {
                -0.1
            }
        } else {
            0.0
        },
        terminal: false,
        started_at: Some(1_700_000_000.0 + step as f64),
        ended_at: Some(1_700_000_000.5 + step as f64),
        decision: Some(DecisionRecord {
            q_gray: Some(vec![0.1, 0.2, 0.3, step as f32]),
            q_depth: Some(vec![0.4, 0.3, 0.2, 0.1]),
            q_fused: vec![0.25, 0.25, 0.25, 0.25],
            epsilon: 0.5,
            greedy: step % 2 == 0,
        }),
    }
}
