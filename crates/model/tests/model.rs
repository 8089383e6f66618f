//! The model: checkpoints (round trip and every corrupt case), the DQN
//! update (it learns a fixed set; TD clipping), fusion, ε, Torch7 import.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mdqn_engine::Tensor;
use mdqn_model::checkpoint::{self, CheckpointError};
use mdqn_model::fusion::{fuse, fuse_weighted, normalise};
use mdqn_model::policy::LinearEpsilon;
use mdqn_model::{
    Camera, DqnConfig, GradReduction, Mdqn, Minibatch, NextValues, Normalisation, RmsPropConfig,
    STATE_LEN,
};
use mdqn_torch7::{Document, Writer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn states(rng: &mut ChaCha8Rng, n: usize) -> Tensor {
    Tensor::from_vec(
        &[n, 8, 198, 198],
        (0..n * STATE_LEN)
            .map(|_| rng.random_range(0u8..=255) as f32 / 255.0)
            .collect(),
    )
    .unwrap()
}

fn trained_model() -> Mdqn {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut m = Mdqn::new(5, RmsPropConfig::default());
    let batch = |rng: &mut ChaCha8Rng| Minibatch {
        states: states(rng, 2),
        actions: vec![3, 1],
        rewards: vec![1.0, 0.0],
        terminal: vec![false, true],
        next: NextValues::States(states(rng, 2)),
    };
    let (g, d) = (batch(&mut rng), batch(&mut rng));
    m.update(Some(g), Some(d), &DqnConfig::default()).unwrap();
    m.counters.steps = 1234;
    m.counters.episodes = 3;
    m
}

#[test]
fn checkpoint_round_trip_keeps_everything() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let m = trained_model();
    let mut notes = BTreeMap::new();
    notes.insert("note".to_string(), "hello".to_string());
    checkpoint::save(&m, &path, &notes).unwrap();
    let l = checkpoint::load(&path).unwrap();
    assert_eq!(checkpoint::tensors_of(&m), checkpoint::tensors_of(&l.model));
    assert_eq!(l.model.counters, m.counters);
    assert_eq!(l.model.gray.optimizer.updates, 1);
    assert_eq!(l.metadata.get("note").map(String::as_str), Some("hello"));
    // The optimiser state is really there (non-zero after one update).
    assert!(l.model.gray.optimizer.mean_square[0]
        .iter()
        .any(|&v| v > 0.0));
    // PyTorch names and layouts.
    let t = checkpoint::tensors_of(&m);
    assert_eq!(t["gray.conv1.weight"].0, vec![16, 8, 9, 9]);
    assert_eq!(t["depth.fc1.weight"].0, vec![256, 1600]);
    assert_eq!(t["target.gray.fc2.bias"].0, vec![4]);
    assert_eq!(
        t["optim.depth.conv3.weight.mean_square"].0,
        vec![64, 32, 5, 5]
    );
    // No temporary file left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

fn write_tensors(
    path: &Path,
    tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    meta: Option<BTreeMap<String, String>>,
) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, (d, v))| {
            (
                k.clone(),
                d.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(k, d, b)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, d.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let data =
        safetensors::tensor::serialize(views, meta.map(|m| m.into_iter().collect())).unwrap();
    std::fs::write(path, data).unwrap();
}

fn good_metadata(path: &Path) -> BTreeMap<String, String> {
    checkpoint::save(&trained_model(), path, &BTreeMap::new()).unwrap();
    checkpoint::load(path).unwrap().metadata
}

#[test]
fn corrupt_checkpoints_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| -> PathBuf { dir.path().join(n) };
    let meta = good_metadata(&path("good.safetensors"));
    let good = std::fs::read(path("good.safetensors")).unwrap();

    // Truncated.
    std::fs::write(path("cut.safetensors"), &good[..good.len() / 2]).unwrap();
    let e = checkpoint::load(&path("cut.safetensors")).unwrap_err();
    assert!(matches!(e, CheckpointError::Format { .. }), "{e}");
    assert!(e.to_string().contains("cut.safetensors"), "{e}");

    // Not safetensors at all.
    std::fs::write(path("junk.safetensors"), b"hello world, not a checkpoint").unwrap();
    assert!(matches!(
        checkpoint::load(&path("junk.safetensors")).unwrap_err(),
        CheckpointError::Format { .. }
    ));

    // Missing file.
    assert!(matches!(
        checkpoint::load(&path("absent.safetensors")).unwrap_err(),
        CheckpointError::Io { .. }
    ));

    let base = checkpoint::tensors_of(&trained_model());
    // Wrong shape.
    let mut t = base.clone();
    t.insert(
        "gray.conv1.weight".into(),
        (vec![16, 8, 9, 8], vec![0.0; 16 * 8 * 9 * 8]),
    );
    write_tensors(&path("shape.safetensors"), &t, Some(meta.clone()));
    let e = checkpoint::load(&path("shape.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("gray.conv1.weight has shape [16, 8, 9, 8], expected [16, 8, 9, 9]"),
        "{e}"
    );

    // Values that are not numbers, here and in a plain state dict.
    let mut t = base.clone();
    let bias = t.get_mut("gray.fc2.bias").unwrap();
    bias.1[1] = f32::NAN;
    bias.1[2] = f32::INFINITY;
    for (name, meta) in [
        ("nan.safetensors", Some(meta.clone())),
        ("plain.safetensors", None),
    ] {
        let plain: std::collections::BTreeMap<_, _> = t
            .iter()
            .filter(|(k, _)| meta.is_some() || k.starts_with("gray.") || k.starts_with("depth."))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        write_tensors(&path(name), &plain, meta);
        let e = checkpoint::load(&path(name)).unwrap_err().to_string();
        assert!(
            e.contains("gray.fc2.bias: 2 of its values are not finite"),
            "{name}: {e}"
        );
    }

    // Missing tensor and an unexpected one.
    let mut t = base.clone();
    t.remove("depth.fc2.bias");
    t.insert("depth.fc3.weight".into(), (vec![1], vec![0.0]));
    write_tensors(&path("missing.safetensors"), &t, Some(meta.clone()));
    let e = checkpoint::load(&path("missing.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing tensor depth.fc2.bias"), "{e}");
    assert!(e.contains("unexpected tensor depth.fc3.weight"), "{e}");

    // A safetensors file that is not an mdqn checkpoint.
    write_tensors(&path("foreign.safetensors"), &base, None);
    let e = checkpoint::load(&path("foreign.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an mdqn checkpoint"), "{e}");
}

#[test]
fn a_failed_save_keeps_the_old_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    checkpoint::save(&trained_model(), &path, &BTreeMap::new()).unwrap();
    let before = std::fs::read(&path).unwrap();
    // A directory where the file should go cannot be replaced by rename.
    let blocked = dir.path().join("dir.safetensors");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("x"), b"x").unwrap();
    assert!(checkpoint::save(&trained_model(), &blocked, &BTreeMap::new()).is_err());
    assert_eq!(std::fs::read(&path).unwrap(), before);
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn the_update_learns_a_fixed_set_of_transitions() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut m = Mdqn::new(
        4,
        RmsPropConfig {
            lr: 0.001,
            ..RmsPropConfig::default()
        },
    );
    let n = 6;
    // Distinguishable states: a bright square at a different place in each,
    // on faint noise (i.i.d. noise alone would look alike to the network).
    let pixel = |i: usize, rng: &mut ChaCha8Rng| {
        let (k, p) = (i / STATE_LEN, i % (198 * 198));
        let (y, x) = (p / 198, p % 198);
        let inside = (k * 30..k * 30 + 40).contains(&y) && (k * 30..k * 30 + 40).contains(&x);
        let base: f32 = if inside { 0.9 } else { 0.0 };
        base + rng.random_range(0.0..0.1)
    };
    let s = Tensor::from_vec(
        &[n, 8, 198, 198],
        (0..n * STATE_LEN).map(|i| pixel(i, &mut rng)).collect(),
    )
    .unwrap();
    let actions = vec![0, 1, 2, 3, 3, 2];
    let rewards = vec![0.0, 0.5, -0.1, 1.0, -0.1, 0.3];
    let cfg = DqnConfig {
        reduction: GradReduction::Sum,
        ..DqnConfig::default()
    };
    let mut tds = Vec::new();
    for _ in 0..60 {
        let b = Minibatch {
            states: s.clone(),
            actions: actions.clone(),
            rewards: rewards.clone(),
            terminal: vec![true; n],
            next: NextValues::MaxQ(vec![0.0; n]),
        };
        let [g, _] = m.update(Some(b), None, &cfg).unwrap();
        tds.push(g.unwrap().mean_abs_td);
    }
    assert!(
        tds[59] < 0.05 * tds[0],
        "TD error {} -> {}",
        tds[0],
        tds[59]
    );
    // Q(s, a) approaches the rewards.
    let q = m.gray.q_values(s).unwrap();
    for i in 0..n {
        let v = q.data()[i * 4 + actions[i]];
        assert!(
            (v - rewards[i]).abs() < 0.05,
            "Q[{i}] = {v}, reward {}",
            rewards[i]
        );
    }
}

#[test]
fn bootstrapping_uses_the_target_network_and_gamma() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let mut m = Mdqn::new(6, RmsPropConfig::default());
    let (s, s2) = (states(&mut rng, 1), states(&mut rng, 1));
    let q_next = m.gray.target_max_q(s2.clone()).unwrap()[0];
    let q = m.gray.q_values(s.clone()).unwrap().data()[2];
    let b = Minibatch {
        states: s,
        actions: vec![2],
        rewards: vec![0.3],
        terminal: vec![false],
        next: NextValues::States(s2),
    };
    let cfg = DqnConfig {
        td_clip: None,
        ..DqnConfig::default()
    };
    let [g, _] = m.update(Some(b), None, &cfg).unwrap();
    let want = (0.3 + 0.99 * q_next - q).abs();
    assert!((g.unwrap().mean_abs_td - want).abs() < 1e-5);
}

#[test]
fn td_error_is_clipped_before_backpropagation() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let s = states(&mut rng, 1);
    let grad_for = |reward: f32, clip: Option<f32>| -> f32 {
        let mut m = Mdqn::new(7, RmsPropConfig::default());
        let b = Minibatch {
            states: s.clone(),
            actions: vec![1],
            rewards: vec![reward],
            terminal: vec![true],
            next: NextValues::MaxQ(vec![0.0]),
        };
        m.update(
            Some(b),
            None,
            &DqnConfig {
                td_clip: clip,
                ..DqnConfig::default()
            },
        )
        .unwrap();
        m.gray
            .online
            .params()
            .iter()
            .find(|(n, _)| n == "fc2.bias")
            .unwrap()
            .1
            .grad
            .data()[1]
    };
    // With clipping, rewards of 50 and 500 give the same gradient (−1).
    assert_eq!(grad_for(50.0, Some(1.0)), -1.0);
    assert_eq!(grad_for(500.0, Some(1.0)), -1.0);
    assert!(grad_for(50.0, None) < -40.0);
}

#[test]
fn fusion_rules() {
    let (f, fb) = normalise(&[1.0, 2.0, 3.0, 4.0], Normalisation::SumRatio);
    assert!(!fb);
    assert_eq!(f, vec![0.1, 0.2, 0.3, 0.4]);
    // The original rule is undefined here and falls back to softmax.
    let (f, fb) = normalise(&[-1.0, 0.5, 0.2, 0.3], Normalisation::SumRatio);
    assert!(fb);
    assert_eq!(
        f,
        normalise(&[-1.0, 0.5, 0.2, 0.3], Normalisation::Softmax).0
    );
    let s = normalise(&[-3.0, 0.0, 2.0, 1.0], Normalisation::Softmax).0;
    assert!((s.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    assert_eq!(mdqn_model::fusion::argmax(&s), 2);
    // Two streams average; one stream alone is its own normalisation.
    let a = [0.1, 0.2, 0.3, 0.9];
    let b = [0.8, 0.1, 0.1, 0.1];
    let fused = fuse(&[&a, &b], Normalisation::SumRatio);
    let (na, nb) = (
        normalise(&a, Normalisation::SumRatio).0,
        normalise(&b, Normalisation::SumRatio).0,
    );
    for i in 0..4 {
        assert!((fused.values[i] - 0.5 * (na[i] + nb[i])).abs() < 1e-6);
    }
    assert_eq!(fuse(&[&b], Normalisation::SumRatio).values, nb);
    // The mean keeps the Q-values' unit: depth's low value of action 1
    // counts in full, where a softmax caps each stream's say at 1 and lets
    // grey's wide gap carry action 1.
    let (g, d) = ([0.0f32, 3.0, 0.0, 0.0], [2.0f32, -3.0, 0.0, 0.0]);
    let mean = fuse(&[&g, &d], Normalisation::Mean);
    assert_eq!(mean.values, vec![1.0, 0.0, 0.0, 0.0]);
    assert_eq!(mean.argmax(), 0);
    assert_eq!(fuse(&[&g, &d], Normalisation::Softmax).argmax(), 1);
    // Shares: a stream given all of it decides alone; halves are the mean.
    let weighted = |w: f32| fuse_weighted(&[(&g, w), (&d, 1.0 - w)], Normalisation::Mean);
    assert_eq!(weighted(0.5).values, mean.values);
    assert_eq!(weighted(1.0).values, g.to_vec());
    assert_eq!(weighted(0.0).values, d.to_vec());
    assert_eq!(weighted(0.8).argmax(), 1);
    assert_eq!("mean".parse::<Normalisation>(), Ok(Normalisation::Mean));
    assert_eq!(Normalisation::Mean.to_string(), "mean");
}

#[test]
fn epsilon_anneals_linearly_then_holds() {
    let e = LinearEpsilon::PAPER;
    assert_eq!(e.at(0), 1.0);
    assert!((e.at(14_000) - 0.55).abs() < 1e-12);
    assert_eq!(e.at(28_000), 0.1);
    assert_eq!(e.at(1_000_000), 0.1);
    assert_eq!(LinearEpsilon::ORIGINAL.steps, 30_000);
}

/// A Torch7 `nn.Sequential` shaped like one stream, with recognisable weights.
fn torch7_stream(conv1_pad: f64) -> (Vec<u8>, Vec<f32>) {
    let mut w = Writer::new();
    w.class("nn.Sequential");
    w.table(1);
    w.string("modules");
    let layers: [(&str, usize, usize, usize, usize, f64); 5] = [
        ("conv", 8, 16, 9, 3, conv1_pad),
        ("conv", 16, 32, 5, 1, 0.0),
        ("conv", 32, 64, 5, 1, 0.0),
        ("lin", 1600, 256, 0, 0, 0.0),
        ("lin", 256, 4, 0, 0, 0.0),
    ];
    let mut classes: Vec<&str> = Vec::new();
    for (i, l) in layers.iter().enumerate() {
        classes.push(if l.0 == "conv" {
            "nn.SpatialConvolution"
        } else {
            "nn.Linear"
        });
        if i < 3 {
            classes.push("nn.ReLU");
            classes.push("nn.SpatialMaxPooling");
        }
        if i == 2 {
            classes.push("nn.View");
        }
        if i == 3 {
            classes.push("nn.ReLU");
        }
    }
    w.table(classes.len());
    let mut li = 0;
    let mut conv1 = Vec::new();
    for (i, c) in classes.iter().enumerate() {
        w.number(i as f64 + 1.0);
        w.class(c);
        if *c == "nn.SpatialConvolution" || *c == "nn.Linear" {
            let (kind, cin, cout, k, s, p) = layers[li];
            li += 1;
            let nw = if kind == "conv" {
                cout * cin * k * k
            } else {
                cout * cin
            };
            let vals: Vec<f32> = (0..nw)
                .map(|j| ((j * 7 + li) % 13) as f32 * 0.01 - 0.06)
                .collect();
            if li == 1 {
                conv1 = vals.clone();
            }
            let dims: Vec<usize> = if kind == "conv" {
                vec![cout, cin, k, k]
            } else {
                vec![cout, cin]
            };
            if kind == "conv" {
                w.table(10);
                for (key, v) in [
                    ("nInputPlane", cin as f64),
                    ("nOutputPlane", cout as f64),
                    ("kW", k as f64),
                    ("kH", k as f64),
                    ("dW", s as f64),
                    ("dH", s as f64),
                    ("padW", p),
                    ("padH", p),
                ] {
                    w.string(key);
                    w.number(v);
                }
            } else {
                w.table(2);
            }
            w.string("weight");
            w.float_tensor(&dims, &vals);
            w.string("bias");
            w.float_tensor(&[cout], &vec![0.25; cout]);
        } else {
            w.table(0);
        }
    }
    (w.into_bytes(), conv1)
}

#[test]
fn torch7_stream_imports_into_pytorch_names() {
    let (bytes, conv1) = torch7_stream(1.0);
    let doc = Document::from_bytes(&bytes).unwrap();
    let mut m = Mdqn::new(1, RmsPropConfig::default());
    let report = mdqn_model::import::import_stream(&doc, m.stream_mut(Camera::Depth)).unwrap();
    assert_eq!(report.modules[0], "nn.SpatialConvolution");
    let t = checkpoint::tensors_of(&m);
    assert_eq!(t["depth.conv1.weight"].1, conv1);
    assert_eq!(t["target.depth.conv1.weight"].1, conv1);
    assert!(t["depth.fc2.bias"].1.iter().all(|&v| v == 0.25));
    // The other stream is untouched.
    assert_ne!(t["gray.conv1.weight"].1, conv1);
}

#[test]
fn a_torch7_stream_with_a_value_that_is_not_a_number_is_refused() {
    let (mut bytes, _) = torch7_stream(1.0);
    // The last bias value (fc2's, 0.25) made NaN.
    let quarter = 0.25f32.to_le_bytes();
    let at = bytes.windows(4).rposition(|w| w == quarter).unwrap();
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let doc = Document::from_bytes(&bytes).unwrap();
    let mut m = Mdqn::new(1, RmsPropConfig::default());
    let e = mdqn_model::import::import_stream(&doc, m.stream_mut(Camera::Depth))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("fc2.bias: 1 of its values are not finite"),
        "{e}"
    );
}

#[test]
fn torch7_stream_with_another_architecture_is_refused() {
    let (bytes, _) = torch7_stream(0.0);
    let doc = Document::from_bytes(&bytes).unwrap();
    let mut m = Mdqn::new(1, RmsPropConfig::default());
    let e = mdqn_model::import::import_stream(&doc, m.stream_mut(Camera::Gray))
        .unwrap_err()
        .to_string();
    assert!(e.contains("conv1") && e.contains("padW"), "{e}");
}

#[test]
fn the_authors_model_imports() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/fixtures/deephri/model_cpu.net");
    if !p.exists() {
        assert!(
            std::env::var_os("MDQN_REQUIRE_FIXTURES").is_none(),
            "MDQN_REQUIRE_FIXTURES is set but {} is missing",
            p.display()
        );
        eprintln!("skipping: {} is absent", p.display());
        return;
    }
    let doc = Document::from_bytes(&std::fs::read(&p).unwrap()).unwrap();
    let mut m = Mdqn::new(1, RmsPropConfig::default());
    mdqn_model::import::import_stream(&doc, m.stream_mut(Camera::Depth)).unwrap();
    // Same values as the file's first convolution.
    let root = doc.root.clone().unwrap();
    let f = doc.fields(&root).unwrap();
    let Some(mdqn_torch7::Value::Table(mods)) = doc.get(f, "modules") else {
        panic!()
    };
    let first = doc.array(*mods).unwrap()[0].clone();
    let (_, w) = doc
        .tensor_values(doc.get(doc.fields(&first).unwrap(), "weight").unwrap())
        .unwrap();
    let ours = &checkpoint::tensors_of(&m)["depth.conv1.weight"].1;
    assert!(ours.iter().zip(&w).all(|(a, b)| *a == *b as f32));
    // And it computes: Q-values of a state are finite.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let d = m
        .decide(None, Some(states(&mut rng, 1)), Normalisation::Softmax)
        .unwrap();
    assert!(d.depth.unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn a_changed_byte_in_tensors_or_metadata_fails_the_checksum() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let mut notes = BTreeMap::new();
    notes.insert("progress".to_string(), r#"{"episode":2}"#.to_string());
    checkpoint::save(&trained_model(), &path, &notes).unwrap();
    let good = std::fs::read(&path).unwrap();
    assert!(checkpoint::load(&path).is_ok());
    // One digit of the metadata, as a hand edit would.
    let at = good
        .windows(11)
        .position(|w| w == br#"episode\":2"#)
        .expect("the progress note in the header");
    let mut edited = good.clone();
    edited[at + 10] = b'6';
    std::fs::write(&path, &edited).unwrap();
    let e = checkpoint::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("m.safetensors") && e.contains("checksum mismatch"),
        "{e}"
    );
    // One byte of tensor data.
    let mut flipped = good.clone();
    let last = flipped.len() - 3;
    flipped[last] ^= 0x10;
    std::fs::write(&path, &flipped).unwrap();
    let e = checkpoint::load(&path).unwrap_err().to_string();
    assert!(e.contains("checksum mismatch"), "{e}");
}

#[test]
fn a_pytorch_state_dict_loads_as_weights_only() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("from_pytorch.safetensors");
    let model = trained_model();
    // What `save_file({"gray." + k: v …} | {"depth." + k: v …})` writes:
    // the online weights under PyTorch's names, no metadata.
    let online: BTreeMap<_, _> = checkpoint::tensors_of(&model)
        .into_iter()
        .filter(|(k, _)| k.starts_with("gray.") || k.starts_with("depth."))
        .collect();
    write_tensors(&path, &online, None);
    let l = checkpoint::load(&path).unwrap();
    let got = checkpoint::tensors_of(&l.model);
    for (name, (_, v)) in &online {
        assert_eq!(&got[name].1, v, "{name}");
        assert_eq!(
            &got[&format!("target.{name}")].1,
            v,
            "target.{name} = online"
        );
    }
    assert!(got["optim.gray.fc2.bias.mean_square"]
        .1
        .iter()
        .all(|&x| x == 0.0));
    assert!(l.metadata[checkpoint::WEIGHTS_ONLY_KEY].contains("weights only"));
    let p = mdqn_model::Provenance::from_metadata(&l.metadata).unwrap();
    assert!(p.gray.is_learned() && p.depth.is_learned(), "{p:?}");
    // One stream alone: the other is a fresh initialisation, said so.
    let gray_only: BTreeMap<_, _> = online
        .iter()
        .filter(|(k, _)| k.starts_with("gray."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    write_tensors(&path, &gray_only, None);
    let l = checkpoint::load(&path).unwrap();
    let p = mdqn_model::Provenance::from_metadata(&l.metadata).unwrap();
    assert!(p.gray.is_learned() && !p.depth.is_learned(), "{p:?}");
    // A stream with a missing tensor is refused, naming it.
    let mut partial = gray_only.clone();
    partial.remove("gray.fc1.bias");
    write_tensors(&path, &partial, None);
    let e = checkpoint::load(&path).unwrap_err().to_string();
    assert!(e.contains("missing tensor gray.fc1.bias"), "{e}");
}

#[test]
fn a_checkpoints_recorded_checksum_is_read_from_its_header_alone() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let m = trained_model();
    let notes = BTreeMap::from([("progress".to_string(), "{}".to_string())]);
    let encoded = checkpoint::encode(&m, &path, &notes).unwrap();
    checkpoint::save(&m, &path, &notes).unwrap();
    // The same content, whatever order the file's header lists it in.
    assert_eq!(
        checkpoint::recorded_checksum(&path).unwrap().as_deref(),
        Some(encoded.checksum.as_str())
    );
    let loaded = checkpoint::load(&path).unwrap();
    assert_eq!(
        loaded.metadata.get(checkpoint::CHECKSUM_KEY),
        Some(&encoded.checksum)
    );
    // Other notes, another checksum.
    let other = BTreeMap::from([("progress".to_string(), "{\"x\":1}".to_string())]);
    assert_ne!(
        checkpoint::encode(&m, &path, &other).unwrap().checksum,
        encoded.checksum
    );
    // A header cut short is an error naming the file.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..40]).unwrap();
    let err = checkpoint::recorded_checksum(&path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("m.safetensors"), "{err}");
}
