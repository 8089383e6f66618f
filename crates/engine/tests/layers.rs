//! Each layer against an independent reference (naive loops in f64 on
//! PyTorch's NCHW layout) and against central finite differences; the
//! AVX-512 kernels and the portable kernels against each other.

use mdqn_engine::layers::{Conv2d, Flatten, Linear, MaxPool2d, Relu, ToChannelsLast};
use mdqn_engine::{Isa, Layer, Network, Precision, Sequential, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(rng: &mut ChaCha8Rng, dims: &[usize], scale: f32) -> Tensor {
    let n = dims.iter().product();
    Tensor::from_vec(
        dims,
        (0..n).map(|_| rng.random_range(-scale..scale)).collect(),
    )
    .unwrap()
}

fn nchw_to_nhwc(x: &[f32], n: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut y = vec![0.0; x.len()];
    for s in 0..n {
        for ch in 0..c {
            for i in 0..h {
                for j in 0..w {
                    y[((s * h + i) * w + j) * c + ch] = x[((s * c + ch) * h + i) * w + j];
                }
            }
        }
    }
    y
}

/// The case's NCHW input `x` as a layer takes it: as it is, or channels-last.
fn input_in_layout(c: &ConvCase, x: &Tensor, nchw: bool) -> Tensor {
    if nchw {
        return x.clone();
    }
    let data = nchw_to_nhwc(x.data(), c.n, c.cin, c.h, c.w);
    Tensor::from_vec(&[c.n, c.h, c.w, c.cin], data).unwrap()
}

#[derive(Clone, Copy)]
struct ConvCase {
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
}

/// Naive convolution, NCHW, f64: returns (y, dx, dw, db) for output gradient gy
/// (all NCHW / PyTorch layout), ReLU applied.
#[allow(clippy::type_complexity)]
fn reference_conv(
    c: &ConvCase,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    gy: &[f32],
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    reference_conv_act(c, x, w, b, gy, true)
}

/// [`reference_conv`], with or without the ReLU.
#[allow(clippy::type_complexity)]
fn reference_conv_act(
    c: &ConvCase,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    gy: &[f32],
    relu: bool,
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let oh = (c.h + 2 * c.p - c.k) / c.s + 1;
    let ow = (c.w + 2 * c.p - c.k) / c.s + 1;
    let mut y = vec![0.0f64; c.n * c.cout * oh * ow];
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; w.len()];
    let mut db = vec![0.0f64; b.len()];
    for n in 0..c.n {
        for co in 0..c.cout {
            for i in 0..oh {
                for j in 0..ow {
                    let mut acc = b[co] as f64;
                    let mut taps = Vec::new();
                    for ci in 0..c.cin {
                        for kh in 0..c.k {
                            for kw in 0..c.k {
                                let ih = (i * c.s + kh) as isize - c.p as isize;
                                let iw = (j * c.s + kw) as isize - c.p as isize;
                                if ih < 0 || iw < 0 || ih >= c.h as isize || iw >= c.w as isize {
                                    continue;
                                }
                                let xi = ((n * c.cin + ci) * c.h + ih as usize) * c.w + iw as usize;
                                let wi = ((co * c.cin + ci) * c.k + kh) * c.k + kw;
                                acc += x[xi] as f64 * w[wi] as f64;
                                taps.push((xi, wi));
                            }
                        }
                    }
                    let yi = ((n * c.cout + co) * oh + i) * ow + j;
                    y[yi] = if relu { acc.max(0.0) } else { acc };
                    if !relu || acc > 0.0 {
                        let g = gy[yi] as f64;
                        db[co] += g;
                        for (xi, wi) in taps {
                            dx[xi] += g * w[wi] as f64;
                            dw[wi] += g * x[xi] as f64;
                        }
                    }
                }
            }
        }
    }
    (y, dx, dw, db)
}

fn assert_close(name: &str, got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{name}: lengths differ");
    let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - w).abs() <= tol * scale,
            "{name}[{i}]: got {g}, want {w} (scale {scale})"
        );
    }
}

fn check_conv_case(c: ConvCase, isa: Isa) {
    check_conv_layout(&c, isa, false);
    check_conv_layout(&c, isa, true);
}

fn check_conv_layout(c: &ConvCase, isa: Isa, nchw: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(7 + c.cout as u64);
    let x = random(&mut rng, &[c.n, c.cin, c.h, c.w], 1.0);
    let mut conv = Conv2d::new(c.cin, c.cout, c.k, c.s, c.p, true).with_isa(isa);
    if nchw {
        conv = conv.with_nchw_input();
    }
    {
        let mut ps = conv.params_mut();
        let wd = ps[0].value.dims().to_vec();
        ps[0].value = random(&mut rng, &wd, 0.3);
        ps[1].value = random(&mut rng, &[c.cout], 0.1);
    }
    let (w, b) = {
        let ps = conv.params();
        (ps[0].value.data().to_vec(), ps[1].value.data().to_vec())
    };
    let xl = input_in_layout(c, &x, nchw);
    let y = conv.forward(&xl);
    let (oh, ow) = (y.dims()[1], y.dims()[2]);
    let gy = random(&mut rng, &[c.n, c.cout, oh, ow], 1.0);
    let gyl = Tensor::from_vec(y.dims(), nchw_to_nhwc(gy.data(), c.n, c.cout, oh, ow)).unwrap();
    let dx = conv.backward(&xl, &y, &gyl, true).unwrap();
    let (ry, rdx, rdw, rdb) = reference_conv(c, x.data(), &w, &b, gy.data());
    let to_nhwc64 = |v: &[f64], ch: usize, h: usize, w: usize| {
        let f: Vec<f32> = v.iter().map(|&a| a as f32).collect();
        nchw_to_nhwc(&f, c.n, ch, h, w)
            .into_iter()
            .map(f64::from)
            .collect::<Vec<_>>()
    };
    assert_close("y", y.data(), &to_nhwc64(&ry, c.cout, oh, ow), 1e-5);
    if nchw {
        assert_close("dx", dx.data(), &rdx, 1e-5);
    } else {
        assert_close("dx", dx.data(), &to_nhwc64(&rdx, c.cin, c.h, c.w), 1e-5);
    }
    let ps = conv.params();
    assert_close("dw", ps[0].grad.data(), &rdw, 1e-5);
    assert_close("db", ps[1].grad.data(), &rdb, 1e-5);
}

#[test]
fn conv_matches_reference_on_every_kernel_shape() {
    for isa in supported_isas() {
        // The network's five cases in miniature: C1 (stride 3, pad 1, 16 out),
        // C2 (32 out), C3 (64 out), odd sizes that leave kernel edges.
        check_conv_case(
            ConvCase {
                n: 2,
                cin: 8,
                cout: 16,
                h: 53,
                w: 56,
                k: 9,
                s: 3,
                p: 1,
            },
            isa,
        );
        check_conv_case(
            ConvCase {
                n: 2,
                cin: 16,
                cout: 32,
                h: 20,
                w: 19,
                k: 5,
                s: 1,
                p: 0,
            },
            isa,
        );
        check_conv_case(
            ConvCase {
                n: 3,
                cin: 32,
                cout: 64,
                h: 14,
                w: 14,
                k: 5,
                s: 1,
                p: 0,
            },
            isa,
        );
        // Output pixels leaving every remainder of the input gradient's
        // tiles of six: 25 (1), 15 (3) and 35 (5).
        for (h, w) in [(9, 9), (7, 9), (9, 11)] {
            check_conv_case(
                ConvCase {
                    n: 2,
                    cin: 16,
                    cout: 16,
                    h,
                    w,
                    k: 5,
                    s: 1,
                    p: 0,
                },
                isa,
            );
        }
        check_conv_case(
            ConvCase {
                n: 1,
                cin: 3,
                cout: 5,
                h: 9,
                w: 8,
                k: 3,
                s: 2,
                p: 1,
            },
            isa,
        );
        check_conv_case(
            ConvCase {
                n: 2,
                cin: 4,
                cout: 16,
                h: 7,
                w: 7,
                k: 3,
                s: 1,
                p: 1,
            },
            isa,
        );
    }
}

/// Loss `Σ r·y` in f64, for finite differences.
fn loss(layer: &mut dyn Layer, x: &Tensor, r: &[f32]) -> f64 {
    let y = layer.forward(x);
    y.data()
        .iter()
        .zip(r)
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum()
}

/// Central differences on a sample of input and parameter coordinates.
fn finite_difference_check(name: &str, layer: &mut dyn Layer, x: Tensor, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let y = layer.forward(&x);
    let r: Vec<f32> = (0..y.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
    let gy = Tensor::from_vec(y.dims(), r.clone()).unwrap();
    for p in layer.params_mut().into_iter() {
        p.grad.fill_zero();
    }
    let dx = layer.backward(&x, &y, &gy, true).expect("input gradient");
    let eps = 1e-2f32;
    let tol = |ana: f32| 2e-2 * (ana.abs() as f64).max(1.0);
    for _ in 0..40 {
        let i = rng.random_range(0..x.len());
        let mut xp = x.clone();
        xp.data_mut()[i] += eps;
        let mut xm = x.clone();
        xm.data_mut()[i] -= eps;
        let num = (loss(layer, &xp, &r) - loss(layer, &xm, &r)) / (2.0 * eps as f64);
        let ana = dx.data()[i];
        assert!(
            (num - ana as f64).abs() <= tol(ana),
            "{name}: d/dx[{i}] numeric {num} analytic {ana}"
        );
    }
    let nparams = layer.params().len();
    for pi in 0..nparams {
        let grad = layer.params()[pi].grad.clone();
        for _ in 0..20 {
            let i = rng.random_range(0..grad.len());
            let orig = layer.params()[pi].value.data()[i];
            layer.params_mut()[pi].value.data_mut()[i] = orig + eps;
            let lp = loss(layer, &x, &r);
            layer.params_mut()[pi].value.data_mut()[i] = orig - eps;
            let lm = loss(layer, &x, &r);
            layer.params_mut()[pi].value.data_mut()[i] = orig;
            let num = (lp - lm) / (2.0 * eps as f64);
            let ana = grad.data()[i];
            assert!(
                (num - ana as f64).abs() <= tol(ana),
                "{name}: d/dparam{pi}[{i}] numeric {num} analytic {ana}"
            );
        }
    }
}

fn randomise(layer: &mut dyn Layer, rng: &mut ChaCha8Rng) {
    for p in layer.params_mut() {
        let d = p.value.dims().to_vec();
        p.value = random(rng, &d, 0.3);
    }
}

#[test]
fn conv_backward_matches_finite_differences() {
    for isa in supported_isas() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (cin, cout, k, s, p, h) in [
            (8, 16, 9, 3, 1, 50),
            (16, 32, 5, 1, 0, 18),
            (3, 4, 3, 2, 1, 9),
        ] {
            let mut conv = Conv2d::new(cin, cout, k, s, p, false).with_isa(isa);
            randomise(&mut conv, &mut rng);
            let x = random(&mut rng, &[2, h, h, cin], 1.0);
            finite_difference_check(&format!("{conv} {isa}"), &mut conv, x, 3);
        }
        // The first convolution with 8×8 outputs in bf16 where that is
        // Winograd's form (AMX's bf16 rounding is checked against the
        // reference instead, below).
        if !matches!(isa, Isa::Avx2 | Isa::Portable) {
            continue;
        }
        let mut conv = Conv2d::new(8, 16, 9, 3, 1, false)
            .with_isa(isa)
            .with_precision(Precision::Bf16);
        randomise(&mut conv, &mut rng);
        let x = random(&mut rng, &[2, 28, 28, 8], 1.0);
        finite_difference_check(&format!("{conv} {isa} bf16"), &mut conv, x, 3);
    }
}

#[test]
fn pool_backward_matches_finite_differences_and_routes_to_the_max() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut pool = MaxPool2d::new(2, 2);
    // Distinct values 0.05 apart, so that no perturbation changes a window's
    // winner (the check is only meaningful away from ties).
    let mut vals: Vec<f32> = (0..2 * 9 * 8 * 16)
        .map(|i| i as f32 * 0.05 - 50.0)
        .collect();
    for i in (1..vals.len()).rev() {
        vals.swap(i, rng.random_range(0..=i));
    }
    finite_difference_check(
        "pool",
        &mut pool,
        Tensor::from_vec(&[2, 9, 8, 16], vals.clone()).unwrap(),
        9,
    );
    // Overlapping windows (3×3, stride 2) add up where they share an input.
    finite_difference_check(
        "pool 3x3/2",
        &mut MaxPool2d::new(3, 2),
        Tensor::from_vec(&[2, 9, 8, 16], vals).unwrap(),
        9,
    );
    // Each window's gradient goes to its maximum, whole.
    let x = Tensor::from_vec(&[1, 2, 2, 1], vec![0.5, 3.0, -1.0, 2.0]).unwrap();
    let y = pool.forward(&x);
    assert_eq!(y.data(), &[3.0]);
    let g = Tensor::from_vec(&[1, 1, 1, 1], vec![1.0]).unwrap();
    let dx = pool.backward(&x, &y, &g, true).unwrap();
    assert_eq!(dx.data(), &[0.0, 1.0, 0.0, 0.0]);
}

#[test]
fn linear_relu_and_layouts_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut lin = Linear::new(37, 19);
    randomise(&mut lin, &mut rng);
    finite_difference_check("linear", &mut lin, random(&mut rng, &[5, 37], 1.0), 1);
    finite_difference_check("relu", &mut Relu, random(&mut rng, &[4, 30], 1.0), 2);
    finite_difference_check(
        "channels-last",
        &mut ToChannelsLast,
        random(&mut rng, &[2, 3, 4, 5], 1.0),
        3,
    );
    finite_difference_check(
        "flatten",
        &mut Flatten,
        random(&mut rng, &[2, 3, 4, 5], 1.0),
        4,
    );
}

/// `b + x·wᵀ` in f64: rows of `i` inputs into `o` outputs, `w` `[o][i]`.
fn linear_reference(x: &[f32], w: &[f32], b: &[f32], i: usize, o: usize) -> Vec<f64> {
    x.chunks_exact(i)
        .flat_map(|xr| {
            (0..o).map(move |c| {
                let row = &w[c * i..(c + 1) * i];
                b[c] as f64
                    + xr.iter()
                        .zip(row)
                        .map(|(&p, &q)| p as f64 * q as f64)
                        .sum::<f64>()
            })
        })
        .collect()
}

#[test]
fn linear_matches_reference() {
    // Three rows and more: the matrix product. One or two (a decision):
    // dot products along the weight's rows, whole vector pairs (1600, 64)
    // or not (33), outputs in fours (256) or not (7, 9).
    let cases = [
        (3, 33, 7),
        (5, 64, 9),
        (1, 33, 7),
        (2, 64, 9),
        (1, 1600, 256),
        (2, 96, 4),
    ];
    for isa in supported_isas() {
        for &(n, i, o) in &cases {
            let mut rng = ChaCha8Rng::seed_from_u64(8 + (n * i + o) as u64);
            let mut lin = Linear::new(i, o).with_isa(isa);
            randomise(&mut lin, &mut rng);
            let x = random(&mut rng, &[n, i], 1.0);
            let y = lin.forward(&x);
            let (w, b) = (lin.params()[0].value.clone(), lin.params()[1].value.clone());
            let want = linear_reference(x.data(), w.data(), b.data(), i, o);
            assert_close(
                &format!("linear y {isa} {n}x{i}->{o}"),
                y.data(),
                &want,
                1e-6,
            );
        }
    }
}

#[test]
fn flatten_uses_pytorch_chw_order() {
    // [1, H=1, W=2, C=3] channels-last: pixel0 = (0,1,2), pixel1 = (3,4,5).
    let x = Tensor::from_vec(&[1, 1, 2, 3], vec![0., 1., 2., 3., 4., 5.]).unwrap();
    let y = Flatten.forward(&x);
    assert_eq!(y.data(), &[0., 3., 1., 4., 2., 5.]);
}

#[test]
fn sequential_whole_stream_gradient_check() {
    // A miniature stream with every layer kind, checked end to end.
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut net = Sequential::new()
        .push("conv1", Conv2d::new(8, 16, 9, 3, 1, true).with_nchw_input())
        .push("", MaxPool2d::new(2, 2))
        .push("conv2", Conv2d::new(16, 32, 3, 1, 0, true))
        .push("", MaxPool2d::new(2, 2))
        .push("", Flatten)
        .push("fc1", Linear::new(32 * 2 * 2, 24))
        .push("", Relu)
        .push("fc2", Linear::new(24, 4));
    for (_, p) in net.params_mut() {
        let d = p.value.dims().to_vec();
        p.value = random(&mut rng, &d, 0.2);
    }
    let x = random(&mut rng, &[2, 8, 40, 40], 1.0);
    let r: Vec<f32> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
    let l = |net: &mut Sequential, x: &Tensor| -> f64 {
        let y = net.forward(x.clone()).unwrap();
        y.data()
            .iter()
            .zip(&r)
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    net.forward(x.clone()).unwrap();
    net.backward(&Tensor::from_vec(&[2, 4], r.clone()).unwrap())
        .unwrap();
    let grads: Vec<(String, Tensor)> = net
        .params()
        .into_iter()
        .map(|(n, p)| (n, p.grad.clone()))
        .collect();
    let eps = 5e-3f32;
    for (pi, (name, grad)) in grads.iter().enumerate() {
        for _ in 0..8 {
            let i = rng.random_range(0..grad.len());
            let orig = net.params()[pi].1.value.data()[i];
            net.params_mut()[pi].1.value.data_mut()[i] = orig + eps;
            let lp = l(&mut net, &x);
            net.params_mut()[pi].1.value.data_mut()[i] = orig - eps;
            let lm = l(&mut net, &x);
            net.params_mut()[pi].1.value.data_mut()[i] = orig;
            let num = (lp - lm) / (2.0 * eps as f64);
            let ana = grad.data()[i] as f64;
            assert!(
                (num - ana).abs() <= 3e-2 * ana.abs().max(0.3),
                "{name}[{i}]: numeric {num} analytic {ana}"
            );
        }
    }
    assert!(net
        .to_string()
        .contains("nn.SpatialConvolution(8 -> 16, 9x9, 3,3, 1,1)"));
}

#[test]
fn gradients_are_identical_on_any_number_of_threads() {
    // The detected kernels, and those that run Winograd's form in bf16.
    let mut isas = vec![Isa::detect()];
    isas.extend(
        [Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|i| i.supported()),
    );
    for isa in isas {
        let grads = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    // In each precision (bf16 runs the AMX kernels where the
                    // CPU has them).
                    [Precision::Fp32, Precision::Bf16].map(|p| {
                        let mut rng = ChaCha8Rng::seed_from_u64(4);
                        // The first and second convolutions with whole 4×4
                        // tiles of outputs (20×20, 16×20), so that bf16 runs
                        // Winograd's form where the CPU has no AMX.
                        let first = Conv2d::new(8, 16, 9, 3, 1, true).with_nchw_input();
                        let second = Conv2d::new(16, 32, 5, 1, 0, true);
                        [(first, [5, 8, 64, 64]), (second, [5, 20, 24, 16])].map(|(c, dims)| {
                            let mut conv = c.with_isa(isa).with_precision(p);
                            randomise(&mut conv, &mut rng);
                            let x = random(&mut rng, &dims, 1.0);
                            let y = conv.forward(&x);
                            let gy = random(&mut rng, y.dims(), 1.0);
                            // The input gradient too: the second's is
                            // Winograd's form in bf16.
                            let dx = conv.backward(&x, &y, &gy, true);
                            let ps = conv.params();
                            (y, ps[0].grad.clone(), ps[1].grad.clone(), dx)
                        })
                    })
                })
        };
        assert_eq!(grads(1), grads(2), "{isa}");
        assert_eq!(grads(2), grads(3), "{isa}");
    }
}

// --- bf16 ------------------------------------------------------------------

/// `v` rounded to bf16 and back.
fn round_bf16(v: &[f32]) -> Vec<f32> {
    v.iter()
        .map(|&x| mdqn_engine::from_bf16(mdqn_engine::to_bf16(x)))
        .collect()
}

/// bf16 keeps 8 significant bits: a product of rounded operands is off by
/// up to about 2⁻⁸ of its size, and a sum of them, relative to the largest
/// value, by less. Within 1 % of the largest value is bf16's tolerance here.
const BF16_TOL: f64 = 1e-2;

/// The bf16 layer on `isa` against the reference: forward and input
/// gradient equal (to fp32 accumulation) to the reference on operands
/// rounded to bf16; without the ReLU (whose mask flips where an output
/// near zero changes sign), all four products within bf16's tolerance of
/// the fp32 reference. Returns whether the bf16 output differs from the
/// fp32 layer's (it does where a bf16 kernel ran).
fn check_conv_bf16(c: &ConvCase, isa: Isa, relu: bool, nchw: bool) -> bool {
    let mut rng = ChaCha8Rng::seed_from_u64(70 + c.cout as u64);
    let x = random(&mut rng, &[c.n, c.cin, c.h, c.w], 1.0);
    let make = |p| {
        let conv = Conv2d::new(c.cin, c.cout, c.k, c.s, c.p, relu)
            .with_isa(isa)
            .with_precision(p);
        if nchw {
            conv.with_nchw_input()
        } else {
            conv
        }
    };
    // The layer's input and input gradient in its layout, the reference's NCHW.
    let xl = input_in_layout(c, &x, nchw);
    let dx_nchw = |dx: Tensor| {
        if nchw {
            return dx.into_vec();
        }
        let mut out = vec![0.0; dx.len()];
        for s in 0..c.n {
            for i in 0..c.h * c.w {
                for ch in 0..c.cin {
                    out[(s * c.cin + ch) * c.h * c.w + i] =
                        dx.data()[(s * c.h * c.w + i) * c.cin + ch];
                }
            }
        }
        out
    };
    let (mut conv, mut fp32) = (make(Precision::Bf16), make(Precision::Fp32));
    let wd = conv.params()[0].value.dims().to_vec();
    let (w, b) = (random(&mut rng, &wd, 0.3), random(&mut rng, &[c.cout], 0.1));
    for l in [&mut conv, &mut fp32] {
        let mut ps = l.params_mut();
        ps[0].value = w.clone();
        ps[1].value = b.clone();
    }
    let y = conv.forward(&xl);
    let (oh, ow) = (y.dims()[1], y.dims()[2]);
    let gy = random(&mut rng, &[c.n, c.cout, oh, ow], 1.0);
    let gyl = Tensor::from_vec(y.dims(), nchw_to_nhwc(gy.data(), c.n, c.cout, oh, ow)).unwrap();
    let dx = dx_nchw(conv.backward(&xl, &y, &gyl, true).unwrap());
    // Without an input gradient (the network's first layer): no input
    // gradient, and the same parameter gradients.
    let mut first = make(Precision::Bf16);
    {
        let mut ps = first.params_mut();
        ps[0].value = w.clone();
        ps[1].value = b.clone();
    }
    assert_eq!(first.forward(&xl), y);
    assert!(first.backward(&xl, &y, &gyl, false).is_none());
    for (a, b) in first.params().iter().zip(conv.params()) {
        assert_eq!(
            a.grad, b.grad,
            "{isa} {c:?} relu {relu} nchw {nchw}: {}",
            a.name
        );
    }
    let to_nhwc64 = |v: &[f64]| {
        let f: Vec<f32> = v.iter().map(|&a| a as f32).collect();
        nchw_to_nhwc(&f, c.n, c.cout, oh, ow)
            .into_iter()
            .map(f64::from)
            .collect::<Vec<_>>()
    };
    let name = |what: &str| format!("bf16 {isa} {c:?} relu {relu} nchw {nchw} {what}");
    if !relu {
        let (ry, rdx, rdw, rdb) =
            reference_conv_act(c, x.data(), w.data(), b.data(), gy.data(), false);
        assert_close(&name("y"), y.data(), &to_nhwc64(&ry), BF16_TOL);
        assert_close(&name("dx"), &dx, &rdx, BF16_TOL);
        let ps = conv.params();
        assert_close(&name("dw"), ps[0].grad.data(), &rdw, BF16_TOL);
        assert_close(&name("db"), ps[1].grad.data(), &rdb, BF16_TOL);
    }
    let y32 = fp32.forward(&xl);
    if y32 == y {
        return false;
    }
    if winograd_runs(c, isa) {
        // fp32 by Winograd's F(4×4, 3×3): the reference's products to
        // within its rounding (up to about 1e-5 of the largest), with a
        // margin.
        let (ry, rdx, rdw, _) =
            reference_conv_act(c, x.data(), w.data(), b.data(), gy.data(), relu);
        let dw = conv.params()[0].grad.data().to_vec();
        assert_close(&name("y, Winograd"), y.data(), &to_nhwc64(&ry), 5e-5);
        assert_close(&name("dw, Winograd"), &dw, &rdw, 5e-5);
        // The input gradient (Winograd's too at stride 1 where its outputs
        // come in whole tiles).
        assert_close(&name("dx, Winograd"), &dx, &rdx, 5e-5);
        return true;
    }
    // A bf16 kernel ran: its forward and input gradient are the reference's
    // on rounded operands (the mask of the ReLU is the rounded output's).
    let (xr, wr, gr) = (
        round_bf16(x.data()),
        round_bf16(w.data()),
        round_bf16(gy.data()),
    );
    let (ry, rdx, rdw, _) = reference_conv_act(c, &xr, &wr, b.data(), &gr, relu);
    let dw = conv.params()[0].grad.data().to_vec();
    assert_close(&name("dw, rounded operands"), &dw, &rdw, 1e-5);
    assert_close(
        &name("y, rounded operands"),
        y.data(),
        &to_nhwc64(&ry),
        1e-5,
    );
    // (Strided input gradients scatter in fp32; the network's only strided
    // convolution is its first, which needs none. The input gradient is a
    // convolution into `cin` channels: bf16 where those fill tiles.)
    if c.s == 1 && c.cin.is_multiple_of(16) {
        assert_close(&name("dx, rounded operands"), &dx, &rdx, 1e-5);
    }
    true
}

impl std::fmt::Debug for ConvCase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = self;
        write!(
            f,
            "{}x{}x{}x{} -> {} k{} s{} p{}",
            c.n, c.cin, c.h, c.w, c.cout, c.k, c.s, c.p
        )
    }
}

/// Whether bf16 runs the convolution of `c` by Winograd's F(4×4, 3×3) on
/// `isa`: a kernel of three strides or one of five or six taps at stride
/// 1, whole 4×4 tiles of outputs, AVX2 or the portable loops (the engine's
/// rule, `kernels::conv::winograd_fits`).
fn winograd_runs(c: &ConvCase, isa: Isa) -> bool {
    let out = |side: usize| (side + 2 * c.p - c.k) / c.s + 1;
    matches!(isa, Isa::Avx2 | Isa::Portable)
        && (c.k == 3 * c.s || (c.s == 1 && (c.k == 5 || c.k == 6)))
        && out(c.h).is_multiple_of(4)
        && out(c.w).is_multiple_of(4)
}

/// Every instruction set this CPU runs, the best first.
fn supported_isas() -> Vec<Isa> {
    [Isa::Amx, Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

#[test]
fn conv_in_bf16_is_within_bf16_tolerance_of_the_fp32_reference() {
    let cases = [
        // The network's three convolutions in miniature (C1: 72 taps a
        // kernel row, 3 chunks of 32 with a partial one; C2 and C3), an
        // output row shorter than a tile, and channels that fit no tile.
        ConvCase {
            n: 2,
            cin: 8,
            cout: 16,
            h: 53,
            w: 56,
            k: 9,
            s: 3,
            p: 1,
        },
        // C1 with whole 4×4 tiles of outputs (8×12): Winograd's form
        // without AMX.
        ConvCase {
            n: 2,
            cin: 8,
            cout: 16,
            h: 28,
            w: 40,
            k: 9,
            s: 3,
            p: 1,
        },
        // C1's full row of 64 pixels and one more: four tiles of pixels,
        // then one overlapping the last.
        ConvCase {
            n: 1,
            cin: 8,
            cout: 16,
            h: 14,
            w: 200,
            k: 9,
            s: 3,
            p: 1,
        },
        ConvCase {
            n: 2,
            cin: 16,
            cout: 32,
            h: 20,
            w: 19,
            k: 5,
            s: 1,
            p: 0,
        },
        // C2 with whole 4×4 tiles of outputs (16×20): Winograd's form, in
        // two pieces of three taps, without AMX.
        ConvCase {
            n: 2,
            cin: 16,
            cout: 32,
            h: 20,
            w: 24,
            k: 5,
            s: 1,
            p: 0,
        },
        ConvCase {
            n: 3,
            cin: 32,
            cout: 64,
            h: 14,
            w: 14,
            k: 5,
            s: 1,
            p: 0,
        },
        ConvCase {
            n: 2,
            cin: 16,
            cout: 48,
            h: 9,
            w: 7,
            k: 3,
            s: 1,
            p: 1,
        },
        ConvCase {
            n: 1,
            cin: 3,
            cout: 5,
            h: 9,
            w: 8,
            k: 3,
            s: 2,
            p: 1,
        },
        // Kernel rows of 12, 24 and 64 taps (one, two and four tap blocks
        // of the weight gradient); an odd number of output rows at stride 2.
        ConvCase {
            n: 2,
            cin: 4,
            cout: 16,
            h: 13,
            w: 10,
            k: 3,
            s: 2,
            p: 1,
        },
        ConvCase {
            n: 1,
            cin: 8,
            cout: 16,
            h: 8,
            w: 21,
            k: 3,
            s: 1,
            p: 0,
        },
        ConvCase {
            n: 2,
            cin: 16,
            cout: 32,
            h: 9,
            w: 9,
            k: 4,
            s: 1,
            p: 0,
        },
    ];
    for isa in supported_isas() {
        for c in &cases {
            for relu in [false, true] {
                for nchw in [true, false] {
                    let differs = check_conv_bf16(c, isa, relu, nchw);
                    // bf16 kernels exist on AMX for channels in multiples
                    // of 16; Winograd's form runs elsewhere where it fits.
                    let amx = isa == Isa::Amx && c.cout % 16 == 0;
                    assert_eq!(differs, amx || winograd_runs(c, isa), "{isa} {c:?}");
                }
            }
        }
    }
    if !Isa::Amx.supported() {
        println!("skipped the AMX kernels: this CPU (or OS) has no AMX-BF16");
    }
}

#[test]
fn linear_in_bf16_is_within_bf16_tolerance_of_the_fp32_reference() {
    // (batch, in, out): the network's FC1 and FC2 at batch 25 and 1, and a
    // batch between one tile and two.
    let cases = [
        (25, 1600, 256),
        (1, 1600, 256),
        (25, 256, 4),
        (1, 256, 4),
        (20, 64, 48),
    ];
    for isa in supported_isas() {
        for &(n, i, o) in &cases {
            let mut rng = ChaCha8Rng::seed_from_u64((n * i + o) as u64);
            let mut lin = Linear::new(i, o)
                .with_isa(isa)
                .with_precision(Precision::Bf16);
            randomise(&mut lin, &mut rng);
            let x = random(&mut rng, &[n, i], 1.0);
            let gy = random(&mut rng, &[n, o], 1.0);
            let y = lin.forward(&x);
            let dx = lin.backward(&x, &y, &gy, true).unwrap();
            let (w, b) = (lin.params()[0].value.clone(), lin.params()[1].value.clone());
            let (w, b) = (w.data(), b.data());
            let want_y = linear_reference(x.data(), w, b, i, o);
            let want_dx: Vec<f64> = (0..n * i)
                .map(|k| {
                    (0..o)
                        .map(|r| gy.data()[k / i * o + r] as f64 * w[r * i + k % i] as f64)
                        .sum()
                })
                .collect();
            let want_dw: Vec<f64> = (0..o * i)
                .map(|k| {
                    (0..n)
                        .map(|s| gy.data()[s * o + k / i] as f64 * x.data()[s * i + k % i] as f64)
                        .sum()
                })
                .collect();
            let name = |what: &str| format!("linear bf16 {isa} {n}x{i}->{o} {what}");
            assert_close(&name("y"), y.data(), &want_y, BF16_TOL);
            assert_close(&name("dx"), dx.data(), &want_dx, BF16_TOL);
            assert_close(&name("dw"), lin.params()[0].grad.data(), &want_dw, 1e-5);
            // Where the bf16 kernel ran, the products are the reference's on
            // rounded operands.
            if isa == Isa::Amx {
                let (xr, wr, gr) = (round_bf16(x.data()), round_bf16(w), round_bf16(gy.data()));
                let rounded_y = linear_reference(&xr, &wr, b, i, o);
                let rounded_dx: Vec<f64> = (0..n * i)
                    .map(|k| {
                        (0..o)
                            .map(|r| gr[k / i * o + r] as f64 * wr[r * i + k % i] as f64)
                            .sum()
                    })
                    .collect();
                if o % 16 == 0 {
                    assert_close(&name("y, rounded operands"), y.data(), &rounded_y, 1e-5);
                }
                assert_close(&name("dx, rounded operands"), dx.data(), &rounded_dx, 1e-5);
            }
        }
    }
}

#[test]
fn bf16_packed_weights_follow_every_change_of_the_weights() {
    // Packed once, reused across calls, and made again after params_mut:
    // a changed weight changes the next output.
    let isa = supported_isas()[0];
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut conv = Conv2d::new(16, 32, 5, 1, 0, true)
        .with_isa(isa)
        .with_precision(Precision::Bf16);
    randomise(&mut conv, &mut rng);
    let x = random(&mut rng, &[1, 12, 12, 16], 1.0);
    let y1 = conv.forward(&x);
    assert_eq!(
        conv.forward(&x),
        y1,
        "the same weights give the same output"
    );
    conv.zero_grad();
    assert_eq!(conv.forward(&x), y1, "zeroing gradients keeps the weights");
    conv.params_mut()[1].value.data_mut()[0] += 1.0;
    let y2 = conv.forward(&x);
    let changed = y1
        .data()
        .iter()
        .zip(y2.data())
        .filter(|(a, b)| a != b)
        .count();
    assert!(changed > 0, "a changed bias reached the output");
    // Only channel 0 changed.
    for (k, (a, b)) in y1.data().iter().zip(y2.data()).enumerate() {
        if k % 32 != 0 {
            assert_eq!(a, b, "channel {} changed", k % 32);
        }
    }
}

#[test]
fn isa_names_and_kernel_paths() {
    assert_eq!(Isa::parse("AMX"), Some(Isa::Amx));
    assert_eq!(Isa::parse("avx512"), Some(Isa::Avx512));
    assert_eq!(Isa::parse("AVX2"), Some(Isa::Avx2));
    assert_eq!(Isa::parse("portable"), Some(Isa::Portable));
    assert_eq!(Isa::parse("sse2"), None);
    assert!(Isa::Portable.supported());
    assert!(Isa::detect().supported());
    assert!(Isa::Amx.path(Precision::Bf16).starts_with("AMX bf16"));
    assert_eq!(Isa::Amx.path(Precision::Fp32), "AVX-512 fp32");
    assert_eq!(Isa::Avx512.path(Precision::Bf16), "AVX-512 fp32");
    assert!(Isa::Portable
        .path(Precision::Bf16)
        .starts_with("portable fp32"));
    assert!(Isa::Avx2.path(Precision::Bf16).contains("Winograd"));
    assert!(!Isa::Avx2.path(Precision::Fp32).contains("Winograd"));
    assert!(Isa::Avx2.path(Precision::Bf16).starts_with("AVX2 fp32"));
    assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
    assert!("fp16".parse::<Precision>().is_err());
}

/// Run in a child process by `mdqn_isa_is_obeyed`: prints what it detected.
#[test]
#[ignore = "run by mdqn_isa_is_obeyed in a child process with MDQN_ISA set"]
fn print_detected_isa() {
    println!("detected isa: {}", Isa::detect());
}

#[test]
fn mdqn_isa_is_obeyed() {
    let detected = |want: &str| -> (String, String) {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "print_detected_isa", "--nocapture"])
            .env("MDQN_ISA", want)
            .output()
            .unwrap();
        assert!(out.status.success(), "child with MDQN_ISA={want} failed");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout
            .lines()
            .find_map(|l| l.strip_prefix("detected isa: "))
            .unwrap_or_else(|| panic!("child printed no isa: {stdout}"));
        (
            line.to_string(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let best = supported_isas()[0];
    for isa in [Isa::Amx, Isa::Avx512, Isa::Avx2, Isa::Portable] {
        let (got, err) = detected(&isa.to_string());
        if isa.supported() {
            assert_eq!(got, isa.to_string());
        } else {
            assert_eq!(got, best.to_string(), "an unsupported ISA falls back");
            assert!(err.contains("this CPU has no"), "{err}");
        }
    }
    let (got, err) = detected("sse9");
    assert_eq!(got, best.to_string());
    assert!(err.contains("MDQN_ISA=sse9: unknown"), "{err}");
}

#[test]
fn pooling_forgets_the_last_batch_where_no_value_wins() {
    // Three channels (the loop for channels not in sixteens): the first
    // batch's maxima lie last in each window; then a window where nothing
    // beats −∞ (NaN) takes the first element, as Torch7 does on ties, not
    // the last batch's winner.
    let mut pool = MaxPool2d::new(2, 2);
    let x = Tensor::from_vec(&[1, 2, 2, 3], (0..12).map(|v| v as f32).collect()).unwrap();
    let y = pool.forward(&x);
    assert_eq!(y.data(), &[9.0, 10.0, 11.0]);
    let nan = Tensor::from_vec(&[1, 2, 2, 3], vec![f32::NAN; 12]).unwrap();
    let y = pool.forward(&nan);
    let g = Tensor::from_vec(&[1, 1, 1, 3], vec![1.0; 3]).unwrap();
    let dx = pool.backward(&nan, &y, &g, true).unwrap();
    assert_eq!(
        &dx.data()[..3],
        &[1.0; 3],
        "the first element of the window"
    );
    assert!(dx.data()[3..].iter().all(|&v| v == 0.0));
}
