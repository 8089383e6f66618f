//! The extension module `mdqn._mdqn`. Frames cross as `bytearray`s (the
//! Python side views them as numpy arrays without a copy); every error is a
//! Python exception whose message is the crate's own.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mdqn_data::{Dataset, RewardRule};
use mdqn_env::{Action, Environment, GroundTruth, Observation, FRAMES_PER_STEP};
use mdqn_frames::{DepthRange, Frame, Preprocessor, MAX_FRAME_PIXELS};
use mdqn_learn::{CheckpointSettings, ExperimentConfig};
use mdqn_sim::{Behaviour, SimConfig, Simulator};
use pyo3::exceptions::{
    PyFileNotFoundError, PyIndexError, PyOSError, PyRuntimeError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};

// The allocator of the `mdqn` binary, so that a step allocates as it does
// there (its frames are large: the system allocator maps and unmaps them
// every time). Python's own objects are not affected.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn value_err(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A file whose content is wrong raises ValueError, as Python's own
/// parsers do; one the system cannot read or write raises OSError.
fn file_err(bad_input: bool, e: impl std::fmt::Display) -> PyErr {
    if bad_input {
        value_err(e)
    } else {
        PyOSError::new_err(e.to_string())
    }
}

/// A frame sequence as one `bytearray`: 8-bit samples as bytes, 16-bit as
/// native-endian pairs.
fn frames_bytes<'py>(py: Python<'py>, frames: &[Frame], wide: bool) -> Bound<'py, PyByteArray> {
    let n: usize = frames.iter().map(|f| f.pixels.len()).sum();
    let size = if wide { 2 * n } else { n };
    PyByteArray::new_with(py, size, |buf| {
        let mut at = 0;
        for f in frames {
            if wide {
                for (o, &p) in buf[at..at + 2 * f.pixels.len()]
                    .chunks_exact_mut(2)
                    .zip(&f.pixels)
                {
                    o.copy_from_slice(&p.to_ne_bytes());
                }
                at += 2 * f.pixels.len();
            } else {
                for (o, &p) in buf[at..at + f.pixels.len()].iter_mut().zip(&f.pixels) {
                    *o = p as u8;
                }
                at += f.pixels.len();
            }
        }
        Ok(())
    })
    .expect("filling a new bytearray cannot fail")
}

/// The simulator with the experiment's reward rule: what `mdqn.SocialEnv`
/// steps.
#[pyclass(module = "mdqn._mdqn")]
struct Sim {
    sim: Simulator,
    rule: RewardRule,
    day_end_terminal: bool,
    last: Option<Observation>,
}

/// What a reset or a step returns to Python.
fn state<'py>(
    py: Python<'py>,
    obs: &Observation,
    truth: Option<&GroundTruth>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("gray", frames_bytes(py, &obs.gray, false))?;
    d.set_item("depth", frames_bytes(py, &obs.depth, true))?;
    let (h, w) = obs
        .gray
        .first()
        .or(obs.depth.first())
        .map_or((0, 0), |f| (f.height, f.width));
    d.set_item("shape", (obs.gray.len().max(obs.depth.len()), h, w))?;
    d.set_item("time", obs.time)?;
    if let Some(t) = truth {
        let names: Vec<&str> = t.appropriate.actions().iter().map(|a| a.name()).collect();
        d.set_item("appropriate", names)?;
        d.set_item("appropriate_mask", t.appropriate.0)?;
        d.set_item("letters", t.appropriate.letters())?;
        d.set_item("reason", &t.reason)?;
    }
    Ok(d)
}

#[pymethods]
impl Sim {
    #[new]
    #[pyo3(signature = (scenario, seed, steps, behaviour=None, experiment=None))]
    fn new(
        scenario: &str,
        seed: u64,
        steps: usize,
        behaviour: Option<PathBuf>,
        experiment: Option<PathBuf>,
    ) -> PyResult<Sim> {
        if steps == 0 {
            return Err(value_err("steps = 0: an episode needs at least one step"));
        }
        let cfg = match &experiment {
            Some(p) => ExperimentConfig::from_file(p).map_err(|e| file_err(e.is_bad_input(), e))?,
            None => ExperimentConfig::default(),
        };
        let behaviour = match &behaviour {
            Some(p) => Behaviour::from_file(p).map_err(|e| file_err(e.is_bad_input(), e))?,
            None => Behaviour::default(),
        };
        let sim = Simulator::new(SimConfig {
            behaviour,
            steps_per_episode: steps,
            scenario: (scenario != "day").then(|| scenario.to_string()),
            seed,
        })
        .map_err(value_err)?;
        Ok(Sim {
            sim,
            rule: cfg.reward_rule(),
            day_end_terminal: cfg.memory.day_end_terminal,
            last: None,
        })
    }

    /// Starts episode `episode` of the seed: the first state.
    fn reset<'py>(&mut self, py: Python<'py>, episode: u64) -> PyResult<Bound<'py, PyDict>> {
        let sim = &mut self.sim;
        let (obs, truth) = py
            .detach(|| sim.reset(episode))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let d = state(py, &obs, truth.as_ref())?;
        d.set_item(
            "scripted_action",
            self.sim.scripted_action().map(Action::index),
        )?;
        self.last = Some(obs);
        Ok(d)
    }

    /// Executes action `action` (0…3): the next state, the raw reward
    /// (the touch reading), the learning reward, whether the episode ended
    /// and whether that end is terminal (the experiment's
    /// `memory.day_end_terminal`).
    fn step<'py>(&mut self, py: Python<'py>, action: usize) -> PyResult<Bound<'py, PyDict>> {
        let a = Action::from_index(action).ok_or_else(|| {
            value_err(format!(
                "action {action}: use 0 (wait), 1 (look), 2 (wave) or 3 (handshake)"
            ))
        })?;
        if self.last.is_none() {
            return Err(PyRuntimeError::new_err(
                "step() before reset(): reset the environment first",
            ));
        }
        let sim = &mut self.sim;
        let out = py
            .detach(|| sim.step(a))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let d = state(py, &out.observation, out.truth.as_ref())?;
        d.set_item("raw_reward", out.raw_reward)?;
        d.set_item("reward", self.rule.reward(out.raw_reward, a.index()))?;
        d.set_item("episode_end", out.episode_end)?;
        d.set_item("terminal", out.episode_end && self.day_end_terminal)?;
        d.set_item(
            "scripted_action",
            self.sim.scripted_action().map(Action::index),
        )?;
        self.last = Some(out.observation);
        Ok(d)
    }

    /// The last state's last frame: grey beside false-coloured depth, RGB
    /// bytes of height × 2·width × 3, with the height and width.
    fn render<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyByteArray>, usize, usize)> {
        let obs = self.last.as_ref().ok_or_else(|| {
            PyRuntimeError::new_err("render() before reset(): nothing has been seen yet")
        })?;
        let (g, d) = (
            obs.gray.last().expect("the simulator draws grey frames"),
            obs.depth.last().expect("the simulator draws depth frames"),
        );
        let rgb = mdqn_frames::side_by_side_rgb(g, d);
        Ok((PyByteArray::new(py, &rgb), g.height, 2 * g.width))
    }

    /// Where and what the episode is (place, scenario, seed, time of day).
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let i = self.sim.info();
        let d = PyDict::new(py);
        d.set_item("place", i.place)?;
        d.set_item("scenario", i.scenario)?;
        d.set_item("episode_seed", i.seed)?;
        d.set_item("started_at", i.started_at)?;
        Ok(d)
    }

    /// The reward rule, as datasets record it.
    fn reward_rule(&self) -> String {
        self.rule.describe()
    }
}

/// Frames from a Python buffer of `n` × `h` × `w` samples.
fn frames_from(data: &[u8], n: usize, h: usize, w: usize, bits: u8) -> PyResult<Vec<Frame>> {
    let per = h * w;
    let wide = bits == 16;
    let want = n * per * if wide { 2 } else { 1 };
    if data.len() != want {
        return Err(value_err(format!(
            "{} bytes for {n} frames of {h}×{w} at {bits} bits: expected {want}",
            data.len()
        )));
    }
    Ok((0..n)
        .map(|i| {
            let pixels = if wide {
                data[2 * i * per..2 * (i + 1) * per]
                    .chunks_exact(2)
                    .map(|c| u16::from_ne_bytes([c[0], c[1]]))
                    .collect()
            } else {
                data[i * per..(i + 1) * per]
                    .iter()
                    .map(|&v| v as u16)
                    .collect()
            };
            Frame {
                width: w,
                height: h,
                bits,
                pixels,
            }
        })
        .collect())
}

/// One camera's frames as the network's state: `mdqn_frames`'
/// `Preprocessor`, the one the learner uses. `bits` is 8 (grey, or the
/// original's 8-bit depth) or 16 (depth in millimetres). The bytes the
/// replay memory holds, or with `as_input` the network's input (native
/// f32).
#[pyfunction]
#[pyo3(signature = (data, n, h, w, bits, depth_near_mm=None, depth_far_mm=None, as_input=false))]
#[allow(clippy::too_many_arguments)]
fn preprocess<'py>(
    py: Python<'py>,
    data: &[u8],
    n: usize,
    h: usize,
    w: usize,
    bits: u8,
    depth_near_mm: Option<f32>,
    depth_far_mm: Option<f32>,
    as_input: bool,
) -> PyResult<(Bound<'py, PyByteArray>, usize, usize)> {
    let paper = ExperimentConfig::default().preprocessor();
    let pre = Preprocessor::new(DepthRange {
        near_mm: depth_near_mm.unwrap_or(paper.depth.near_mm),
        far_mm: depth_far_mm.unwrap_or(paper.depth.far_mm),
    });
    pre.depth.check().map_err(value_err)?;
    if n != pre.frames {
        return Err(value_err(format!(
            "{n} frames: a state is {} frames of one camera",
            pre.frames
        )));
    }
    if h == 0 || w == 0 || (h as u64) * (w as u64) > MAX_FRAME_PIXELS {
        return Err(value_err(format!(
            "frames of {h}×{w}: use a camera frame of at least 1×1 and at most {MAX_FRAME_PIXELS} pixels"
        )));
    }
    if bits != 8 && bits != 16 {
        return Err(value_err(format!("{bits}-bit samples: use 8 or 16")));
    }
    let frames = frames_from(data, n, h, w, bits)?;
    let state = py.detach(|| {
        let state = pre.state_u8(&frames);
        if as_input {
            pre.to_input(&state)
                .iter()
                .flat_map(|v| v.to_ne_bytes())
                .collect()
        } else {
            state
        }
    });
    Ok((PyByteArray::new(py, &state), pre.frames, pre.side))
}

/// A checkpoint's tensors (name → (shape, little-endian f32 bytes)), its
/// metadata, and how its states were preprocessed.
#[pyfunction]
fn load_checkpoint<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    if !path.exists() {
        return Err(PyFileNotFoundError::new_err(format!(
            "{}: no such checkpoint",
            path.display()
        )));
    }
    let loaded = py
        .detach(|| mdqn_model::checkpoint::load(&path))
        .map_err(|e| file_err(e.is_bad_input(), e))?;
    let settings = CheckpointSettings::of(&loaded.metadata)
        .map_err(|e| value_err(format!("{}: {e}", path.display())))?;
    let tensors = PyDict::new(py);
    for (name, (dims, values)) in mdqn_model::checkpoint::tensors_of(&loaded.model) {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        tensors.set_item(name, (dims, PyByteArray::new(py, &bytes)))?;
    }
    let metadata: BTreeMap<String, String> = loaded.metadata;
    let out = PyDict::new(py);
    out.set_item("tensors", tensors)?;
    out.set_item("metadata", metadata)?;
    out.set_item("preprocessing", settings.preprocessor.to_note())?;
    out.set_item(
        "streams",
        (
            settings.provenance.gray.describe(),
            settings.provenance.depth.describe(),
        ),
    )?;
    out.set_item("assumed", settings.assumed)?;
    Ok(out)
}

/// A dataset opened read-only.
#[pyclass(module = "mdqn._mdqn")]
struct Data {
    ds: Mutex<Dataset>,
}

impl Data {
    fn with<T>(&self, f: impl FnOnce(&Dataset) -> Result<T, mdqn_data::DataError>) -> PyResult<T> {
        let ds = self
            .ds
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the dataset's lock is poisoned"))?;
        f(&ds).map_err(|e| file_err(e.is_bad_input(), e))
    }
}

#[pymethods]
impl Data {
    #[new]
    fn new(path: PathBuf) -> PyResult<Data> {
        if !path.exists() {
            return Err(PyFileNotFoundError::new_err(format!(
                "{}: no such dataset",
                path.display()
            )));
        }
        let ds = Dataset::open_read_only(&path).map_err(|e| file_err(e.is_bad_input(), e))?;
        Ok(Data { ds: Mutex::new(ds) })
    }

    /// One dict per episode: its metadata and counts.
    fn episodes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let eps = self.with(|ds| ds.episodes())?;
        let out = PyList::empty(py);
        for e in eps {
            let d = PyDict::new(py);
            d.set_item("episode", e.id)?;
            d.set_item("started_at", e.meta.started_at)?;
            d.set_item("place", e.meta.place)?;
            d.set_item("environment", e.meta.environment)?;
            d.set_item("scenario", e.meta.scenario)?;
            d.set_item("seed", e.meta.seed)?;
            d.set_item("reward_rule", e.meta.reward_rule)?;
            d.set_item("notes", e.meta.notes)?;
            d.set_item("steps", e.steps)?;
            for (a, n) in Action::ALL.iter().zip(e.actions) {
                d.set_item(a.name(), n)?;
            }
            d.set_item("successes", e.successes)?;
            d.set_item("failures", e.failures)?;
            d.set_item("reward_sum", e.reward_sum)?;
            out.append(d)?;
        }
        Ok(out)
    }

    /// Every step, without frames: a dict of columns.
    fn steps<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let rows = self.with(|ds| {
            let mut rows = Vec::new();
            for e in ds.episodes()? {
                for s in ds.steps_of(e.id)? {
                    rows.push(ds.load_step_logs(e.id, s)?);
                }
            }
            Ok(rows)
        })?;
        let d = PyDict::new(py);
        let q = |f: fn(&mdqn_data::DecisionRecord) -> Option<Vec<f32>>| -> Vec<Option<Vec<f32>>> {
            rows.iter()
                .map(|r| r.decision.as_ref().and_then(f))
                .collect()
        };
        d.set_item(
            "episode",
            rows.iter().map(|r| r.episode).collect::<Vec<_>>(),
        )?;
        d.set_item("step", rows.iter().map(|r| r.step).collect::<Vec<_>>())?;
        // (As i64: a Vec<u8> would reach Python as bytes.)
        d.set_item(
            "action",
            rows.iter().map(|r| r.action as i64).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "action_name",
            rows.iter()
                .map(|r| Action::from_index(r.action as usize).map_or("?", |a| a.name()))
                .collect::<Vec<_>>(),
        )?;
        d.set_item(
            "raw_reward",
            rows.iter().map(|r| r.raw_reward).collect::<Vec<_>>(),
        )?;
        d.set_item("reward", rows.iter().map(|r| r.reward).collect::<Vec<_>>())?;
        d.set_item(
            "terminal",
            rows.iter().map(|r| r.terminal).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "started_at",
            rows.iter().map(|r| r.started_at).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "ended_at",
            rows.iter().map(|r| r.ended_at).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "epsilon",
            rows.iter()
                .map(|r| r.decision.as_ref().map(|x| x.epsilon))
                .collect::<Vec<_>>(),
        )?;
        d.set_item(
            "greedy",
            rows.iter()
                .map(|r| r.decision.as_ref().map(|x| x.greedy))
                .collect::<Vec<_>>(),
        )?;
        d.set_item("q_gray", q(|x| x.q_gray.clone()))?;
        d.set_item("q_depth", q(|x| x.q_depth.clone()))?;
        d.set_item("q_fused", q(|x| Some(x.q_fused.clone())))?;
        Ok(d)
    }

    /// Every judgement: a dict of columns.
    fn judgements<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let all = self.with(|ds| ds.judgements())?;
        let d = PyDict::new(py);
        d.set_item("episode", all.iter().map(|j| j.0).collect::<Vec<_>>())?;
        d.set_item("step", all.iter().map(|j| j.1).collect::<Vec<_>>())?;
        d.set_item(
            "judge",
            all.iter().map(|j| j.2.judge.clone()).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "appropriate_mask",
            all.iter()
                .map(|j| j.2.appropriate as i64)
                .collect::<Vec<_>>(),
        )?;
        d.set_item(
            "appropriate",
            all.iter()
                .map(|j| mdqn_env::ActionSet(j.2.appropriate).letters())
                .collect::<Vec<_>>(),
        )?;
        d.set_item(
            "note",
            all.iter().map(|j| j.2.note.clone()).collect::<Vec<_>>(),
        )?;
        Ok(d)
    }

    /// One step's frames of `camera` (`gray` or `depth`), decoded: the
    /// bytes, their count, height, width and bits per sample.
    fn frames<'py>(
        &self,
        py: Python<'py>,
        episode: i64,
        step: i64,
        camera: &str,
    ) -> PyResult<(Bound<'py, PyByteArray>, usize, usize, usize, u8)> {
        if camera != "gray" && camera != "depth" {
            return Err(value_err(format!(
                "camera {camera:?}: use \"gray\" or \"depth\""
            )));
        }
        let (frames, known) = self.with(|ds| {
            let known = ds.steps_of(episode)?.contains(&step);
            Ok((
                if known {
                    ds.load_frames(episode, step, camera)?
                } else {
                    Vec::new()
                },
                known,
            ))
        })?;
        if !known {
            return Err(PyIndexError::new_err(format!(
                "the dataset has no step {step} in episode {episode}"
            )));
        }
        let Some(first) = frames.first() else {
            return Ok((PyByteArray::new(py, &[]), 0, 0, 0, 8));
        };
        let (h, w, bits) = (first.height, first.width, first.bits);
        if frames
            .iter()
            .any(|f| (f.height, f.width, f.bits) != (h, w, bits))
        {
            return Err(value_err(format!(
                "episode {episode}, step {step}: the {camera} frames differ in size or depth"
            )));
        }
        Ok((
            frames_bytes(py, &frames, bits == 16),
            frames.len(),
            h,
            w,
            bits,
        ))
    }
}

/// The module `mdqn._mdqn`.
#[pymodule]
fn _mdqn(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<Data>()?;
    m.add_function(wrap_pyfunction!(preprocess, m)?)?;
    m.add_function(wrap_pyfunction!(load_checkpoint, m)?)?;
    m.add("ACTIONS", Action::ALL.map(Action::name).to_vec())?;
    m.add("FRAMES_PER_STEP", FRAMES_PER_STEP)?;
    m.add("WIDTH", mdqn_sim::render::WIDTH)?;
    m.add("HEIGHT", mdqn_sim::render::HEIGHT)?;
    m.add("VERSION", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
