//! Import of the authors' Torch7 models (`nn.Sequential` of one stream).

use mdqn_torch7::{Document, Torch7Error, Value};

use crate::dqn::StreamDqn;

/// What an import found.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportReport {
    /// The modules of the Torch7 network, in order, as class names.
    pub modules: Vec<String>,
}

/// The layers with parameters that the stream network expects, as
/// (name, class family, in, out, kernel, stride, pad).
const EXPECTED: [(&str, &str, usize, usize, usize, usize, usize); 5] = [
    ("conv1", "conv", 8, 16, 9, 3, 1),
    ("conv2", "conv", 16, 32, 5, 1, 0),
    ("conv3", "conv", 32, 64, 5, 1, 0),
    ("fc1", "linear", 1600, 256, 0, 0, 0),
    ("fc2", "linear", 256, 4, 0, 0, 0),
];

fn err(msg: impl Into<String>) -> Torch7Error {
    Torch7Error::Unexpected(msg.into())
}

/// Reads a Torch7 `nn.Sequential` stream and puts its weights into `stream`
/// (online and target); the optimiser state is reset.
pub fn import_stream(doc: &Document, stream: &mut StreamDqn) -> Result<ImportReport, Torch7Error> {
    let root = doc.root.as_ref().ok_or_else(|| err("empty document"))?;
    match doc.class_of(root) {
        Some("nn.Sequential") => {}
        other => {
            return Err(err(format!(
                "expected an nn.Sequential, found {}",
                other.unwrap_or("a plain value")
            )))
        }
    }
    let fields = doc
        .fields(root)
        .ok_or_else(|| err("nn.Sequential without fields"))?;
    let modules = doc
        .get(fields, "modules")
        .ok_or_else(|| err("nn.Sequential without a modules list"))?;
    let Value::Table(list) = modules else {
        return Err(err("modules is not a table"));
    };
    let modules = doc.array(*list)?;
    let classes: Vec<String> = modules
        .iter()
        .map(|m| doc.class_of(m).unwrap_or("?").to_string())
        .collect();
    let learning: Vec<&Value> = modules
        .iter()
        .copied()
        .filter(|m| {
            let c = doc.class_of(m).unwrap_or("");
            c.contains("Convolution") || c == "nn.Linear"
        })
        .collect();
    if learning.len() != EXPECTED.len() {
        return Err(err(format!(
            "expected 3 convolutions and 2 linear layers, found {} layers with weights among {classes:?}",
            learning.len()
        )));
    }
    let pools = classes.iter().filter(|c| c.contains("MaxPooling")).count();
    if pools != 3 {
        return Err(err(format!(
            "expected 3 max-pooling layers, found {pools} in {classes:?}"
        )));
    }
    let mut weights = Vec::new();
    for (m, &(name, family, cin, cout, k, s, p)) in learning.iter().zip(&EXPECTED) {
        let class = doc.class_of(m).unwrap_or("?");
        let f = doc
            .fields(m)
            .ok_or_else(|| err(format!("{class} without fields")))?;
        let num = |key: &str| doc.get(f, key).and_then(Value::as_number);
        if family == "conv" {
            if !class.contains("Convolution") {
                return Err(err(format!(
                    "{name}: expected a convolution, found {class}"
                )));
            }
            let got = [
                num("nInputPlane"),
                num("nOutputPlane"),
                num("kW"),
                num("kH"),
                num("dW"),
                num("dH"),
                Some(num("padW").unwrap_or(0.0)),
                Some(num("padH").unwrap_or(0.0)),
            ];
            let want = [cin, cout, k, k, s, s, p, p].map(|v| Some(v as f64));
            if got != want {
                return Err(err(format!(
                    "{name}: {class} has (in, out, kW, kH, dW, dH, padW, padH) = {got:?}, expected {want:?}"
                )));
            }
        } else if class != "nn.Linear" {
            return Err(err(format!("{name}: expected nn.Linear, found {class}")));
        }
        let tensor = |key: &str| -> Result<Vec<f32>, Torch7Error> {
            let v = doc
                .get(f, key)
                .ok_or_else(|| err(format!("{name}: {class} has no {key}")))?;
            let (_, vals) = doc
                .tensor_values(v)
                .map_err(|e| err(format!("{name}.{key}: {e}")))?;
            let vals: Vec<f32> = vals.into_iter().map(|x| x as f32).collect();
            let bad = vals.iter().filter(|v| !v.is_finite()).count();
            if bad > 0 {
                return Err(err(format!(
                    "{name}.{key}: {bad} of its values are not finite (NaN, infinite, or \
                     beyond f32); the file is damaged"
                )));
            }
            Ok(vals)
        };
        let (w, b) = (tensor("weight")?, tensor("bias")?);
        let want_w = if family == "conv" {
            cout * cin * k * k
        } else {
            cout * cin
        };
        if w.len() != want_w || b.len() != cout {
            return Err(err(format!(
                "{name}: weight has {} values and bias {}, expected {want_w} and {cout}",
                w.len(),
                b.len()
            )));
        }
        weights.push((name, w, b));
    }
    // Torch7's [out, in, kh, kw] (and SpatialConvolutionMM's [out, in·kh·kw])
    // is PyTorch's layout in memory, so values copy straight across.
    for (name, w, b) in &weights {
        for (pname, p) in stream.online.params_mut() {
            if pname == format!("{name}.weight") {
                p.value.data_mut().copy_from_slice(w);
            } else if pname == format!("{name}.bias") {
                p.value.data_mut().copy_from_slice(b);
            }
        }
    }
    stream.sync_target();
    let config = stream.optimizer.config;
    stream.optimizer = crate::optim::RmsProp::new(config, stream.online.as_ref());
    Ok(ImportReport { modules: classes })
}
