//! Each layer against an independent reference (naive loops in f64 on
//! PyTorch's NCHW layout) and against central finite differences; the
//! AVX-512 kernels and the portable kernels against each other.

use mdqn_engine::layers::{Conv2d, Flatten, Linear, MaxPool2d, Relu, ToChannelsLast};
use mdqn_engine::{Isa, Layer, Network, Sequential, Tensor};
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
                    y[yi] = acc.max(0.0);
                    if acc > 0.0 {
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
    let xl = if nchw {
        x.clone()
    } else {
        Tensor::from_vec(
            &[c.n, c.h, c.w, c.cin],
            nchw_to_nhwc(x.data(), c.n, c.cin, c.h, c.w),
        )
        .unwrap()
    };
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
    for isa in [Isa::detect(), Isa::Portable] {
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
    for isa in [Isa::detect(), Isa::Portable] {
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

#[test]
fn linear_matches_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut lin = Linear::new(33, 7);
    randomise(&mut lin, &mut rng);
    let x = random(&mut rng, &[3, 33], 1.0);
    let y = lin.forward(&x);
    let (w, b) = (lin.params()[0].value.clone(), lin.params()[1].value.clone());
    let mut want = vec![0.0f64; 21];
    for n in 0..3 {
        for o in 0..7 {
            want[n * 7 + o] = b.data()[o] as f64
                + (0..33)
                    .map(|i| x.data()[n * 33 + i] as f64 * w.data()[o * 33 + i] as f64)
                    .sum::<f64>();
        }
    }
    assert_close("linear y", y.data(), &want, 1e-6);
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
    let grads = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let mut rng = ChaCha8Rng::seed_from_u64(4);
                let mut conv = Conv2d::new(8, 16, 9, 3, 1, true).with_nchw_input();
                randomise(&mut conv, &mut rng);
                let x = random(&mut rng, &[5, 8, 60, 60], 1.0);
                let y = conv.forward(&x);
                let gy = random(&mut rng, y.dims(), 1.0);
                conv.backward(&x, &y, &gy, false);
                conv.params()[0].grad.clone()
            })
    };
    assert_eq!(grads(1), grads(2));
    assert_eq!(grads(2), grads(3));
}
