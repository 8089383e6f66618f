//! Compute kernels behind the layers: direct convolution in channels-last
//! layout, vectorised over output channels.
//!
//! Why channels-last: with the output channels of a pixel contiguous, one
//! AVX-512 register holds 16 of them (the network has 16, 32 and 64), the
//! weights for one input tap are one to four vector loads, and the input tap
//! is a broadcast whose address is a compile-time displacement from the tile's
//! base, whatever the stride. The same kernel computes the forward pass and,
//! on the zero-padded output gradient with flipped weights, the input
//! gradient (with AVX2, where that would run the direct kernel on an
//! unpadded convolution, the gradient is instead scattered through the
//! taps, which skips the products of the padding's zeros: half of the third
//! convolution's); a second kernel computes the weight gradient with the
//! taps in registers and the pixels streaming.
//!
//! In bf16 ([`Precision::Bf16`]) the forward kernel (and so the input
//! gradient) and the linear layers' forward and input-gradient products take
//! bf16 operands and accumulate in fp32 on AMX tiles (`TDPBF16PS`), where
//! the CPU has them: 16 output pixels × 16 output channels per tile, 32 taps
//! per instruction, the input tile read straight from the padded bf16 image
//! with the pixel distance as the tile's row stride (no im2col); so do the
//! convolutions' weight gradients, from a copy of the bf16 input with each
//! element paired with one a few rows below (see `amx::weight_grad`). Elsewhere bf16
//! runs the fp32 kernels, and with AVX2 or the portable loops the first
//! convolution (9×9, stride 3) and the second (5×5) by Winograd's
//! F(4×4, 3×3) (`winograd`): a quarter and 36 % of the multiply-adds,
//! rounding far inside bf16's. The linear
//! layers' weight gradients, every sum over the batch and the optimiser
//! stay fp32.

use std::sync::OnceLock;

#[cfg(target_arch = "x86_64")]
pub(crate) mod amx;
pub(crate) mod conv;
pub(crate) mod portable;
pub(crate) mod winograd;
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Which instruction set the kernels use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AMX tiles (`amx_bf16`, `amx_tile`, granted by the OS) for bf16
    /// products, AVX-512F for everything else.
    Amx,
    /// AVX-512F microkernels (x86-64, detected at run time).
    Avx512,
    /// The same microkernels on AVX2 with FMA: half the width, half the
    /// registers (most laptops; AMD Zen 2 and 3).
    Avx2,
    /// Plain Rust loops that the compiler vectorises as it can; any CPU.
    Portable,
}

/// The arithmetic of convolutions and linear layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// fp32 operands and accumulation.
    #[default]
    Fp32,
    /// bf16 operands (weights and activations rounded to nearest even),
    /// fp32 accumulation, fp32 results; on CPUs without a bf16 kernel
    /// ([`Isa::Amx`]) the fp32 kernels run instead, with the convolutions
    /// of three strides or of five or six taps at stride 1 whose outputs
    /// come in whole 4×4 tiles (the first two) by Winograd's F(4×4, 3×3)
    /// with AVX2 or the portable loops: rounding far inside bf16's, a
    /// quarter and 36 % of the multiply-adds (`conv::winograd_fits`).
    Bf16,
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fp32" => Ok(Precision::Fp32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!("precision {s:?}: use \"fp32\" or \"bf16\"")),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        })
    }
}

impl Isa {
    /// The best instruction set this CPU supports, detected once; the
    /// environment variable `MDQN_ISA` (`amx`, `avx512`, `avx2` or `portable`) asks
    /// for another. One the CPU lacks, or an unknown name, is said once on
    /// standard error and the best supported one is used.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            let best = Isa::best();
            let Ok(want) = std::env::var("MDQN_ISA") else {
                return best;
            };
            match Isa::parse(&want) {
                Some(isa) if isa.supported() => isa,
                Some(isa) => {
                    eprintln!("MDQN_ISA={want}: this CPU has no {isa}; using {best}");
                    best
                }
                None => {
                    eprintln!(
                        "MDQN_ISA={want}: unknown; use amx, avx512, avx2 or portable; using {best}"
                    );
                    best
                }
            }
        })
    }

    /// The instruction set named `amx`, `avx512`, `avx2` or `portable` (any
    /// case).
    pub fn parse(name: &str) -> Option<Isa> {
        match name.to_ascii_lowercase().as_str() {
            "amx" => Some(Isa::Amx),
            "avx512" => Some(Isa::Avx512),
            "avx2" => Some(Isa::Avx2),
            "portable" => Some(Isa::Portable),
            _ => None,
        }
    }

    /// Whether this CPU (and, for AMX, the operating system) runs these
    /// kernels.
    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => std::arch::is_x86_feature_detected!("avx512f") && amx::available(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    fn best() -> Isa {
        [Isa::Amx, Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|i| i.supported())
            .unwrap_or(Isa::Portable)
    }

    /// What the convolutions and linear layers run in `precision` with
    /// these kernels: `AMX bf16`, `AVX-512 fp32`, `AVX2 fp32` or `portable
    /// fp32`.
    pub fn path(self, precision: Precision) -> &'static str {
        match (self, precision) {
            (Isa::Amx, Precision::Bf16) => "AMX bf16 (TDPBF16PS, fp32 accumulation)",
            (Isa::Amx | Isa::Avx512, _) => "AVX-512 fp32",
            (Isa::Avx2, Precision::Bf16) => {
                "AVX2 fp32 (FMA), the first two convolutions by Winograd F(4x4, 3x3)"
            }
            (Isa::Avx2, _) => "AVX2 fp32 (FMA)",
            (Isa::Portable, Precision::Bf16) => {
                "portable fp32, the first two convolutions by Winograd F(4x4, 3x3)"
            }
            (Isa::Portable, _) => "portable fp32",
        }
    }

    /// Whether `precision` runs bf16 kernels with these instructions.
    pub(crate) fn bf16(self, precision: Precision) -> bool {
        self == Isa::Amx && precision == Precision::Bf16
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Isa::Amx => "amx",
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        })
    }
}

/// `y [n, m] = bias + x [n, k] · wᵀ`, `w` given `[m][k]` (a linear layer's
/// weight as it is stored): one dot product along a row of `w` for each
/// output, nothing packed. For the few rows of a decision, where a matrix
/// product's packing of `w` takes longer than the products themselves.
pub(crate) fn dense(
    isa: Isa,
    k: usize,
    m: usize,
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    y: &mut [f32],
) {
    assert!(isa.supported());
    assert_eq!(w.len(), m * k);
    assert_eq!(bias.len(), m);
    assert_eq!(x.len() * m, y.len() * k);
    assert!(k == 0 || x.len().is_multiple_of(k));
    if m == 0 {
        return;
    }
    if k == 0 {
        y.chunks_exact_mut(m).for_each(|r| r.copy_from_slice(bias));
        return;
    }
    #[cfg(target_arch = "x86_64")]
    match isa {
        Isa::Amx | Isa::Avx512 => return x86::dense_avx512(k, m, x, w, bias, y),
        Isa::Avx2 => return x86::dense_avx2(k, m, x, w, bias, y),
        Isa::Portable => {}
    }
    let _ = isa;
    portable::dense_rows(k, m, x, w, bias, y, 0);
}

/// `x` rounded to the nearest bf16 (ties to even), as its 16 bits.
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// Whether a ReLU whose output is `y` passes its gradient back (it does not
/// where `y <= 0`). Every layer that masks a gradient by it asks here.
#[inline]
pub(crate) fn relu_passes(y: f32) -> bool {
    y > 0.0 || y.is_nan()
}

/// The value of a bf16.
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Extra zeros after a bf16 activation buffer: the AMX kernels read whole
/// 32-tap chunks, and the last chunk of the last pixel may run past the
/// image by up to 31 taps (their weights are zero).
pub(crate) const BF16_SLACK: usize = 32;

/// `src` rounded to bf16 into `dst` (resized to `src.len()` plus
/// [`BF16_SLACK`] zeros).
pub(crate) fn to_bf16_buf(src: &[f32], dst: &mut Vec<u16>) {
    use rayon::prelude::*;
    dst.clear();
    dst.resize(src.len() + BF16_SLACK, 0);
    dst[..src.len()]
        .par_chunks_mut(1 << 14)
        .zip(src.par_chunks(1 << 14))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, &s)| *d = to_bf16(s)));
}
