//! Compute kernels behind the layers: direct convolution in channels-last
//! layout, vectorised over output channels.
//!
//! Why channels-last: with the output channels of a pixel contiguous, one
//! AVX-512 register holds 16 of them (the network has 16, 32 and 64), the
//! weights for one input tap are one to four vector loads, and the input tap
//! is a broadcast whose address is a compile-time displacement from the tile's
//! base, whatever the stride. The same kernel computes the forward pass and,
//! on the zero-padded output gradient with flipped weights, the input
//! gradient; a second kernel computes the weight gradient with the taps in
//! registers and the pixels streaming.

use std::sync::OnceLock;

pub(crate) mod conv;
pub(crate) mod portable;
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Which instruction set the kernels use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F microkernels (x86-64, detected at run time).
    Avx512,
    /// Plain Rust loops that the compiler vectorises as it can; any CPU.
    Portable,
}

impl Isa {
    /// The best instruction set this CPU supports, unless the environment
    /// variable `MDQN_ISA=portable` asks for the portable kernels.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            if std::env::var("MDQN_ISA").is_ok_and(|v| v.eq_ignore_ascii_case("portable")) {
                return Isa::Portable;
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            Isa::Portable
        })
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Isa::Avx512 => "avx512",
            Isa::Portable => "portable",
        })
    }
}
