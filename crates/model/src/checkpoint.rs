//! Checkpoints as safetensors, with PyTorch's names and layouts.
//!
//! Tensors: `gray.conv1.weight` `[16, 8, 9, 9]` … `gray.fc2.bias` `[4]`, the
//! same under `depth.`, the target networks under `target.gray.` and
//! `target.depth.`, and RMSProp's running averages under
//! `optim.<stream>.<param>.mean_grad` and `.mean_square`. A PyTorch user
//! loads a stream with
//! `net.load_state_dict({k[5:]: v for k, v in sd.items() if k.startswith("gray.")})`.
//! Metadata (all strings, in the safetensors header): `format` (`mdqn`),
//! `format_version`, `architecture`, `optimizer` and `counters` (JSON),
//! `checksum` (BLAKE3 over the tensors and the other entries, verified on
//! load), and notes such as where each stream comes from (`streams`).
//!
//! Files are written atomically: a temporary file beside the target, fsync,
//! rename, fsync of the directory. A crash leaves the old checkpoint or the
//! new one, never a mixture.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::mdqn::{Camera, Counters, Mdqn};
use crate::optim::{RmsPropConfig, RmsPropKind};

/// The format version this code writes and reads.
pub const FORMAT_VERSION: &str = "1";
/// Architecture tag: the paper's stream network.
pub const ARCHITECTURE: &str =
    "mdqn-qureshi2016: conv1 16@9x9/3 pad1, pool2, conv2 32@5x5, pool2, conv3 64@5x5, pool2, fc1 1600->256, fc2 256->4; input 8x198x198";

/// What can go wrong with a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a readable safetensors file or not an mdqn checkpoint.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The file's tensors do not match the model.
    #[error("{path} does not match the MDQN model:\n  {}", problems.join("\n  "))]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// Each missing, unexpected or misshapen tensor.
        problems: Vec<String>,
    },
}

impl CheckpointError {
    /// Whether the file's content is wrong (not a checkpoint, another
    /// model's tensors, non-finite weights) rather than unreadable.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, CheckpointError::Io { .. })
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Every tensor of a checkpoint, by name, as shape and values.
pub fn tensors_of(model: &Mdqn) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let mut out = BTreeMap::new();
    for kind in Camera::BOTH {
        let s = model.stream(kind);
        let k = kind.name();
        for (name, p) in s.online.params() {
            out.insert(
                format!("{k}.{name}"),
                (p.value.dims().to_vec(), p.value.data().to_vec()),
            );
        }
        for (name, p) in s.target.params() {
            out.insert(
                format!("target.{k}.{name}"),
                (p.value.dims().to_vec(), p.value.data().to_vec()),
            );
        }
        for (i, (name, p)) in s.online.params().into_iter().enumerate() {
            let dims = p.value.dims().to_vec();
            out.insert(
                format!("optim.{k}.{name}.mean_grad"),
                (dims.clone(), s.optimizer.mean_grad[i].clone()),
            );
            out.insert(
                format!("optim.{k}.{name}.mean_square"),
                (dims, s.optimizer.mean_square[i].clone()),
            );
        }
    }
    out
}

fn optimizer_json(c: &RmsPropConfig, updates: [u64; 2]) -> String {
    serde_json::json!({
        "kind": match c.kind { RmsPropKind::Centred => "centred-rmsprop", RmsPropKind::Plain => "rmsprop" },
        "lr": c.lr, "decay": c.decay, "eps": c.eps,
        "updates": { "gray": updates[0], "depth": updates[1] },
    })
    .to_string()
}

/// Writes `model` to `path` atomically, with extra metadata `notes`.
pub fn save(
    model: &Mdqn,
    path: &Path,
    notes: &BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    write_atomic(path, &encode(model, path, notes)?.bytes)
}

/// A checkpoint's file content, made before it is written.
pub struct Encoded {
    /// The safetensors file.
    pub bytes: Vec<u8>,
    /// Its content's checksum (the [`CHECKSUM_KEY`] entry): the same for
    /// the same weights and metadata, whatever order the file lists them in.
    pub checksum: String,
}

/// What [`save`] writes of `model` and `notes` (`path` names it in errors).
pub fn encode(
    model: &Mdqn,
    path: &Path,
    notes: &BTreeMap<String, String>,
) -> Result<Encoded, CheckpointError> {
    let tensors = tensors_of(model);
    let bytes: BTreeMap<&str, (Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, (d, v))| {
            (
                k.as_str(),
                (d.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            )
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(k, (d, b))| TensorView::new(Dtype::F32, d.clone(), b).map(|v| (k.to_string(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| CheckpointError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let mut meta: HashMap<String, String> = notes.clone().into_iter().collect();
    meta.insert("format".into(), "mdqn".into());
    meta.insert("format_version".into(), FORMAT_VERSION.into());
    meta.insert("architecture".into(), ARCHITECTURE.into());
    meta.insert(
        "optimizer".into(),
        optimizer_json(
            &model.gray.optimizer.config,
            [model.gray.optimizer.updates, model.depth.optimizer.updates],
        ),
    );
    let c = model.counters;
    meta.insert(
        "counters".into(),
        serde_json::json!({"episodes": c.episodes, "steps": c.steps, "updates": c.updates})
            .to_string(),
    );
    meta.remove(CHECKSUM_KEY);
    let sum = checksum(
        bytes
            .iter()
            .map(|(k, (d, b))| (*k, d.as_slice(), b.as_slice())),
        &meta,
    );
    meta.insert(CHECKSUM_KEY.into(), sum.clone());
    let data =
        safetensors::tensor::serialize(views, Some(meta)).map_err(|e| CheckpointError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(Encoded {
        bytes: data,
        checksum: sum,
    })
}

/// A safetensors file's metadata, read from its header alone (nothing of
/// it checked against the tensors: [`load`] does that); empty for a file
/// without any.
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, CheckpointError> {
    use std::io::Read;
    let fmt_err = |message: String| CheckpointError::Format {
        path: path.to_path_buf(),
        message,
    };
    let mut f = fs::File::open(path).map_err(io_err(path))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => {
            fmt_err("shorter than a safetensors header (8 bytes)".into())
        }
        _ => io_err(path)(e),
    })?;
    let len = u64::from_le_bytes(len);
    let size = f.metadata().map_err(io_err(path))?.len();
    if len > size.saturating_sub(8) {
        return Err(fmt_err(format!(
            "its header says {len} bytes, more than the file holds"
        )));
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header).map_err(io_err(path))?;
    let header: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| fmt_err(format!("not a readable safetensors header ({e})")))?;
    Ok(header["__metadata__"]
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default())
}

/// The checksum a checkpoint records of its content ([`read_metadata`]);
/// `None` for a file without one (weights from elsewhere).
pub fn recorded_checksum(path: &Path) -> Result<Option<String>, CheckpointError> {
    Ok(read_metadata(path)?.remove(CHECKSUM_KEY))
}

/// The metadata entry holding the checkpoint's checksum.
pub const CHECKSUM_KEY: &str = "checksum";

/// BLAKE3 over every tensor (name, shape, bytes) and every other metadata
/// entry, in name order, each length-prefixed: a flipped byte anywhere in
/// the file's content changes it.
fn checksum<'a>(
    tensors: impl Iterator<Item = (&'a str, &'a [usize], &'a [u8])>,
    meta: &HashMap<String, String>,
) -> String {
    let mut h = blake3::Hasher::new();
    let mut put = |b: &[u8]| {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    };
    let mut tensors: Vec<_> = tensors.collect();
    tensors.sort_by_key(|t| t.0);
    for (name, dims, bytes) in tensors {
        put(name.as_bytes());
        let dims: Vec<u8> = dims
            .iter()
            .flat_map(|&d| (d as u64).to_le_bytes())
            .collect();
        put(&dims);
        put(bytes);
    }
    let mut entries: Vec<_> = meta.iter().filter(|(k, _)| *k != CHECKSUM_KEY).collect();
    entries.sort();
    for (k, v) in entries {
        put(k.as_bytes());
        put(v.as_bytes());
    }
    format!("blake3:{}", h.finalize().to_hex())
}

/// Writes `data` to `path` through a temporary file, fsync and rename.
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<(), CheckpointError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    // Errors name the file the user asked for: the temporary one is gone
    // after a failure.
    let result = (|| {
        let mut f = fs::File::create(&tmp).map_err(io_err(path))?;
        f.write_all(data).map_err(io_err(path))?;
        f.sync_all().map_err(io_err(path))?;
        drop(f);
        fs::rename(&tmp, path).map_err(io_err(path))?;
        if let Ok(d) = fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// A checkpoint read from disk, before it is put into a model.
pub struct Loaded {
    /// The model.
    pub model: Mdqn,
    /// All metadata entries.
    pub metadata: BTreeMap<String, String>,
}

impl std::fmt::Debug for Loaded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Loaded")
            .field("counters", &self.model.counters)
            .field("metadata", &self.metadata)
            .finish_non_exhaustive()
    }
}

/// Reads and checks a checkpoint: every expected tensor present, `F32`, with
/// its shape, and nothing else; the format tag and version known.
pub fn load(path: &Path) -> Result<Loaded, CheckpointError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    let fmt_err = |message: String| CheckpointError::Format {
        path: path.to_path_buf(),
        message,
    };
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| fmt_err(format!("not a readable safetensors file ({e})")))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| fmt_err(e.to_string()))?;
    let metadata: BTreeMap<String, String> = header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    match metadata.get("format").map(String::as_str) {
        Some("mdqn") => {}
        None => return load_weights_only(path, &st, metadata),
        other => {
            return Err(fmt_err(format!(
                "not an mdqn checkpoint (format tag {other:?}); `mdqn init` writes one"
            )))
        }
    }
    if metadata.get("format_version").map(String::as_str) != Some(FORMAT_VERSION) {
        return Err(fmt_err(format!(
            "checkpoint format version {:?}; this mdqn reads version {FORMAT_VERSION}",
            metadata.get("format_version")
        )));
    }
    let rmsprop = parse_optimizer(metadata.get("optimizer")).map_err(fmt_err)?;
    let mut model = Mdqn::new(0, rmsprop.0);
    model.gray.optimizer.updates = rmsprop.1[0];
    model.depth.optimizer.updates = rmsprop.1[1];
    model.counters = parse_counters(metadata.get("counters")).map_err(fmt_err)?;

    let expected = tensors_of(&model);
    let mut problems = Vec::new();
    for (name, (dims, _)) in &expected {
        problems.extend(tensor_problem(&st, name, dims));
    }
    for name in st.names() {
        if !expected.contains_key(name) {
            problems.push(format!("unexpected tensor {name}"));
        }
    }
    if !problems.is_empty() {
        problems.sort();
        return Err(CheckpointError::Mismatch {
            path: path.to_path_buf(),
            problems,
        });
    }
    // (Checkpoints written before the checksum have none.)
    if let Some(want) = metadata.get(CHECKSUM_KEY) {
        let meta: HashMap<String, String> = metadata.clone().into_iter().collect();
        let tensors: Vec<(String, Vec<usize>, &[u8])> = st
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.shape().to_vec(), t.data()))
            .collect();
        let got = checksum(
            tensors
                .iter()
                .map(|(n, d, b)| (n.as_str(), d.as_slice(), *b)),
            &meta,
        );
        if &got != want {
            return Err(fmt_err(
                "checksum mismatch: its tensors or metadata changed after it was written \
                 (damaged or edited). Use another checkpoint (the run's episode_<k>.safetensors) \
                 or write it again"
                    .into(),
            ));
        }
    }
    let values = |name: &str| -> Vec<f32> {
        let t = st.tensor(name).expect("checked above");
        t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    for kind in Camera::BOTH {
        let k = kind.name();
        let s = model.stream_mut(kind);
        for (name, p) in s.online.params_mut() {
            p.value
                .data_mut()
                .copy_from_slice(&values(&format!("{k}.{name}")));
        }
        for (name, p) in s.target.params_mut() {
            p.value
                .data_mut()
                .copy_from_slice(&values(&format!("target.{k}.{name}")));
        }
        let names: Vec<String> = s.online.params().into_iter().map(|(n, _)| n).collect();
        for (i, name) in names.iter().enumerate() {
            s.optimizer.mean_grad[i] = values(&format!("optim.{k}.{name}.mean_grad"));
            s.optimizer.mean_square[i] = values(&format!("optim.{k}.{name}.mean_square"));
        }
    }
    Ok(Loaded { model, metadata })
}

fn parse_optimizer(s: Option<&String>) -> Result<(RmsPropConfig, [u64; 2]), String> {
    let s = s.ok_or("metadata has no optimizer entry")?;
    let v: serde_json::Value =
        serde_json::from_str(s).map_err(|e| format!("optimizer metadata: {e}"))?;
    let num = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| format!("optimizer metadata lacks {k}"))
    };
    let kind = match v["kind"].as_str() {
        Some("centred-rmsprop") => RmsPropKind::Centred,
        Some("rmsprop") => RmsPropKind::Plain,
        other => return Err(format!("unknown optimizer {other:?}")),
    };
    let upd = |k: &str| v["updates"][k].as_u64().unwrap_or(0);
    Ok((
        RmsPropConfig {
            kind,
            lr: num("lr")? as f32,
            decay: num("decay")? as f32,
            eps: num("eps")? as f32,
        },
        [upd("gray"), upd("depth")],
    ))
}

fn parse_counters(s: Option<&String>) -> Result<Counters, String> {
    let Some(s) = s else {
        return Ok(Counters::default());
    };
    let v: serde_json::Value =
        serde_json::from_str(s).map_err(|e| format!("counters metadata: {e}"))?;
    let get = |k: &str| {
        v[k].as_u64()
            .ok_or_else(|| format!("counters metadata lacks {k}"))
    };
    Ok(Counters {
        episodes: get("episodes")?,
        steps: get("steps")?,
        updates: get("updates")?,
    })
}

/// The metadata entry that marks a model loaded from weights alone.
pub const WEIGHTS_ONLY_KEY: &str = "weights_only";

/// A plain safetensors file of PyTorch's names without mdqn's metadata
/// (`save_file({"gray." + k: v …} | {"depth." + k: v …})`): the online
/// weights of one or both streams. Loaded as weights only: the target
/// networks equal the online ones, the optimiser is fresh, the counters
/// zero, and a stream the file lacks is a fresh initialisation; the
/// metadata says so (`weights_only`, `streams`).
fn load_weights_only(
    path: &Path,
    st: &SafeTensors<'_>,
    mut metadata: BTreeMap<String, String>,
) -> Result<Loaded, CheckpointError> {
    let mut model = Mdqn::new(0, RmsPropConfig::default());
    let mut problems = Vec::new();
    let mut present = Vec::new();
    for kind in Camera::BOTH {
        let k = kind.name();
        let expected: Vec<(String, Vec<usize>)> = model
            .stream(kind)
            .online
            .params()
            .into_iter()
            .map(|(n, p)| (format!("{k}.{n}"), p.value.dims().to_vec()))
            .collect();
        let found = expected
            .iter()
            .filter(|(n, _)| st.tensor(n).is_ok())
            .count();
        if found == 0 {
            continue;
        }
        for (name, dims) in &expected {
            problems.extend(tensor_problem(st, name, dims));
        }
        present.push(kind);
    }
    for name in st.names() {
        let ours = Camera::BOTH
            .iter()
            .any(|k| name.starts_with(&format!("{}.", k.name())));
        if !ours {
            problems.push(format!("unexpected tensor {name}"));
        }
    }
    if present.is_empty() || !problems.is_empty() {
        return Err(CheckpointError::Format {
            path: path.to_path_buf(),
            message: format!(
                "not an mdqn checkpoint (no format tag), nor a stream's weights under \
                 PyTorch's names (gray.conv1.weight … depth.fc2.bias){}",
                if problems.is_empty() {
                    String::new()
                } else {
                    problems.sort();
                    format!(":\n  {}", problems.join("\n  "))
                }
            ),
        });
    }
    let mut provenance = crate::provenance::Provenance::initialised(
        "torch7-default seed=0: the weights file lacks this stream",
    );
    for &kind in &present {
        let k = kind.name();
        let s = model.stream_mut(kind);
        for (name, p) in s.online.params_mut() {
            let t = st.tensor(&format!("{k}.{name}")).expect("checked above");
            for (v, c) in p.value.data_mut().iter_mut().zip(t.data().chunks_exact(4)) {
                *v = f32::from_le_bytes(c.try_into().expect("4 bytes"));
            }
        }
        provenance.set(
            kind,
            crate::provenance::Origin::Imported {
                from: format!("{} (weights only)", path.display()),
            },
        );
    }
    model.sync_targets();
    metadata.insert(
        WEIGHTS_ONLY_KEY.into(),
        format!(
            "{} holds weights only ({}): targets = online, a fresh optimiser, counters 0",
            path.display(),
            present
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    );
    metadata.insert(crate::provenance::STREAMS_KEY.into(), provenance.to_note());
    Ok(Loaded { model, metadata })
}

/// What is wrong with tensor `name` of a file, expected f32 of `dims`.
fn tensor_problem(st: &SafeTensors, name: &str, dims: &[usize]) -> Option<String> {
    match st.tensor(name) {
        Err(_) => Some(format!("missing tensor {name} (expected f32 {dims:?})")),
        Ok(t) if t.dtype() != Dtype::F32 => {
            Some(format!("{name} is {:?}, expected F32", t.dtype()))
        }
        Ok(t) if t.shape() != dims => Some(format!(
            "{name} has shape {:?}, expected {dims:?}",
            t.shape()
        )),
        Ok(t) => {
            // A NaN or an infinity would make every Q-value NaN downstream.
            let bad = t
                .data()
                .chunks_exact(4)
                .filter(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
                .count();
            (bad > 0)
                .then(|| format!("{name}: {bad} of its values are not finite (NaN or infinite)"))
        }
    }
}
