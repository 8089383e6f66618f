//! The Torch7 reader on files it writes itself, on malformed and random
//! bytes, and on the authors' real files where `../shared` is present.

use std::path::PathBuf;

use mdqn_torch7::{Document, Object, Torch7Error, Value, Writer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn fixture(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/fixtures/deephri")
        .join(name);
    if p.exists() {
        Some(p)
    } else {
        assert!(
            std::env::var_os("MDQN_REQUIRE_FIXTURES").is_none(),
            "MDQN_REQUIRE_FIXTURES is set but {} is missing",
            p.display()
        );
        eprintln!(
            "skipping: {} is absent (the shared fixtures are not here)",
            p.display()
        );
        None
    }
}

/// A small `nn.Linear` as Torch7 writes it: a class object whose content is
/// its table of fields, with a tensor that shares its storage by reference.
fn small_module() -> Vec<u8> {
    let mut w = Writer::new();
    w.class("nn.Linear");
    w.table(4);
    w.string("weight");
    w.float_tensor(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    w.string("bias");
    w.float_tensor(&[2], &[0.5, -0.5]);
    w.string("train");
    w.boolean(true);
    w.string("self");
    w.reference(false, 1);
    w.into_bytes()
}

#[test]
fn reads_a_module_it_wrote() {
    let doc = Document::from_bytes(&small_module()).unwrap();
    let root = doc.root.clone().unwrap();
    assert_eq!(doc.class_of(&root), Some("nn.Linear"));
    let f = doc.fields(&root).unwrap();
    let (dims, vals) = doc.tensor_values(doc.get(f, "weight").unwrap()).unwrap();
    assert_eq!(dims, vec![2, 3]);
    assert_eq!(vals, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    assert_eq!(doc.get(f, "train"), Some(&Value::Boolean(true)));
    // The back-reference resolves to the module itself.
    assert_eq!(doc.get(f, "self"), Some(&root));
}

#[test]
fn reads_nested_lists_of_numbers() {
    // One list per day, as action_history.dat holds.
    let mut w = Writer::new();
    w.table(2);
    w.number(1.0);
    w.number_list(&[1.0, 4.0, 2.0]);
    w.number(2.0);
    w.number_list(&[3.0]);
    let doc = Document::from_bytes(&w.into_bytes()).unwrap();
    let Some(Value::Table(t)) = doc.root.clone() else {
        panic!("table")
    };
    let days = doc.array(t).unwrap();
    assert_eq!(days.len(), 2);
    let Value::Table(d1) = days[0] else {
        panic!("day table")
    };
    let v: Vec<f64> = doc
        .array(*d1)
        .unwrap()
        .iter()
        .map(|v| v.as_number().unwrap())
        .collect();
    assert_eq!(v, vec![1.0, 4.0, 2.0]);
}

#[test]
fn strided_tensor_views_follow_their_strides() {
    // A transposed view: sizes [3, 2], strides [1, 3] over a 2×3 storage.
    let mut bytes = Vec::new();
    let int = |b: &mut Vec<u8>, v: i32| b.extend_from_slice(&v.to_le_bytes());
    let long = |b: &mut Vec<u8>, v: i64| b.extend_from_slice(&v.to_le_bytes());
    let s = |b: &mut Vec<u8>, t: &str| {
        b.extend_from_slice(&(t.len() as i32).to_le_bytes());
        b.extend_from_slice(t.as_bytes());
    };
    int(&mut bytes, 4);
    int(&mut bytes, 1);
    s(&mut bytes, "V 1");
    s(&mut bytes, "torch.DoubleTensor");
    int(&mut bytes, 2);
    long(&mut bytes, 3);
    long(&mut bytes, 2);
    long(&mut bytes, 1);
    long(&mut bytes, 3);
    long(&mut bytes, 1);
    int(&mut bytes, 4);
    int(&mut bytes, 2);
    s(&mut bytes, "V 1");
    s(&mut bytes, "torch.DoubleStorage");
    long(&mut bytes, 6);
    for v in [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0] {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let doc = Document::from_bytes(&bytes).unwrap();
    let (dims, vals) = doc.tensor_values(doc.root.as_ref().unwrap()).unwrap();
    assert_eq!(dims, vec![3, 2]);
    assert_eq!(vals, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
}

#[test]
fn truncated_files_give_an_error_at_every_cut() {
    let bytes = small_module();
    for cut in 0..bytes.len() {
        match Document::from_bytes(&bytes[..cut]) {
            Err(Torch7Error::Truncated { .. }) | Err(Torch7Error::Malformed { .. }) => {}
            other => panic!("cut at {cut}: expected an error, got {other:?}"),
        }
    }
}

#[test]
fn malformed_content_is_reported() {
    let mut b = 99i32.to_le_bytes().to_vec();
    b.extend_from_slice(&[0; 8]);
    let e = Document::from_bytes(&b).unwrap_err();
    assert!(e.to_string().contains("unknown type tag 99"), "{e}");
    // A storage claiming more elements than the file holds allocates nothing.
    let mut w = Writer::new();
    w.float_tensor(&[1], &[1.0]);
    let mut bytes = w.into_bytes();
    let n = bytes.len();
    bytes[n - 12..n - 4].copy_from_slice(&(1i64 << 40).to_le_bytes());
    let e = Document::from_bytes(&bytes[..n - 4]).unwrap_err();
    assert!(matches!(e, Torch7Error::Truncated { .. }), "{e}");
    // Extra bytes after the object are not silently ignored.
    let mut bytes = small_module();
    bytes.push(0);
    assert!(Document::from_bytes(&bytes).is_err());
}

#[test]
fn random_bytes_never_panic() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let base = small_module();
    for i in 0..20_000 {
        let bytes: Vec<u8> = if i % 2 == 0 {
            // Mutations of a valid file reach deep into the decoder.
            let mut b = base.clone();
            for _ in 0..rng.random_range(1..6) {
                let at = rng.random_range(0..b.len());
                b[at] = rng.random();
            }
            b
        } else {
            let mut b: Vec<u8> = (0..rng.random_range(0..64)).map(|_| rng.random()).collect();
            // Start with a plausible tag so that more than the first check runs.
            if b.len() >= 4 {
                b[..4].copy_from_slice(&rng.random_range(0i32..9).to_le_bytes());
                b[1] = 0;
            }
            b
        };
        let _ = Document::from_bytes(&bytes);
    }
}

#[test]
fn the_authors_model_file_reads() {
    let Some(p) = fixture("model_cpu.net") else {
        return;
    };
    let doc = Document::from_bytes(&std::fs::read(p).unwrap()).unwrap();
    let root = doc.root.clone().unwrap();
    assert_eq!(doc.class_of(&root), Some("nn.Sequential"));
    let f = doc.fields(&root).unwrap();
    let Some(Value::Table(mods)) = doc.get(f, "modules") else {
        panic!("modules")
    };
    let mods = doc.array(*mods).unwrap();
    let classes: Vec<&str> = mods.iter().map(|m| doc.class_of(m).unwrap()).collect();
    assert_eq!(classes[0], "nn.SpatialConvolution");
    assert_eq!(classes.iter().filter(|c| **c == "nn.Linear").count(), 2);
    let conv = doc.fields(mods[0]).unwrap();
    let (dims, w) = doc.tensor_values(doc.get(conv, "weight").unwrap()).unwrap();
    assert_eq!(dims, vec![16, 8, 9, 9]);
    // Torch7's default initialisation: uniform within ±1/sqrt(8·9·9).
    let bound = 1.0 / (648f64).sqrt();
    assert!(w.iter().all(|v| v.abs() <= bound + 1e-9));
    assert!(matches!(
        doc.object(match mods[0] {
            Value::Object(o) => *o,
            _ => panic!(),
        }),
        Object::Class { .. }
    ));
}

#[test]
fn the_authors_history_files_read() {
    for name in ["action_history.dat", "reward_history.dat"] {
        let Some(p) = fixture(name) else { return };
        let doc = Document::from_bytes(&std::fs::read(p).unwrap()).unwrap();
        let Some(Value::Table(t)) = doc.root.clone() else {
            panic!("{name}: root is not a table")
        };
        let days = doc.array(t).unwrap();
        assert_eq!(days.len(), 14, "{name}: one list per day");
        let mut total = 0;
        for d in days {
            let Value::Table(d) = d else {
                panic!("{name}: a day is not a table")
            };
            total += doc.array(*d).unwrap().len();
        }
        assert!(total > 13_000, "{name}: {total} steps");
    }
}
