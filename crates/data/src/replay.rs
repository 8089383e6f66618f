//! The replay memory of Algorithm 1.
//!
//! It holds the most recent steps, each state once: a step's state is its
//! preprocessed frames (8-bit, 198×198, eight per camera), and the next state
//! of a transition is the state of the following step. The last step of an
//! episode is terminal (`day_end_terminal`, the paper's Algorithm 1); the
//! original code never marked day ends, and with the switch off a day's last
//! step bootstraps from the next day's first, as it did there.
//!
//! Sampling follows the paper: a minibuffer of distinct transitions drawn at
//! random, then consumed in minibatches without replacement.
//!
//! States are held as [`Storage`] says: compressed as the dataset's `states`
//! cache stores them (left-delta and zstd, about 3.3 times smaller; the
//! default), decoded as each minibatch is assembled, or raw.

use std::borrow::Cow;
use std::collections::VecDeque;

use mdqn_frames::{preprocess_u8, DepthRange, Frame};
use rand::seq::{index, SliceRandom};
use rand::Rng;

use crate::dataset::{encode_state, state_planes, DataError, Dataset, PreparedState};
use crate::reward::RewardRule;

pub use mdqn_frames::{FRAMES, SIDE};
/// Bytes of one camera's preprocessed state.
pub const STATE_BYTES: usize = FRAMES * SIDE * SIDE;

/// How the replay memory holds its states.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    /// The network's 8-bit pixels as they are: 627 KB a step for both
    /// cameras, nothing to decode.
    Raw,
    /// Each state as the dataset's `states` cache stores it (codec
    /// `zstd-delta+blake3`: left-delta, zstd, its checksum), about 190 KB a
    /// step of simulated scenes, decoded when its minibatch is assembled.
    #[default]
    Compressed,
}

impl Storage {
    /// Bytes the memory holds for one camera's state, to plan memory by:
    /// exact for raw states; for compressed ones a bound above what
    /// simulated scenes take (about 96 KB; real cameras' noise may take
    /// more, so plan a robot's memory as raw).
    pub fn state_bytes_planned(self) -> usize {
        match self {
            Storage::Raw => STATE_BYTES,
            Storage::Compressed => STATE_BYTES * 2 / 5,
        }
    }
}

/// Settings of the replay memory.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReplayConfig {
    /// Transitions kept (N).
    pub capacity: usize,
    /// Whether the last step of an episode is terminal (paper: yes; original: no).
    pub day_end_terminal: bool,
    /// How 16-bit depth becomes 8 bits.
    pub depth_range: DepthRange,
    /// How states are held.
    pub storage: Storage,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 30_000,
            day_end_terminal: true,
            depth_range: DepthRange::default(),
            storage: Storage::default(),
        }
    }
}

impl ReplayConfig {
    /// The name of this preprocessing in a dataset's `states` cache: it
    /// changes with every setting that changes the pixels.
    pub fn preprocessing(&self) -> String {
        format!(
            "torch7-bilinear {SIDE}x{SIDE} u8, depth {}-{} mm",
            self.depth_range.near_mm, self.depth_range.far_mm
        )
    }
}

/// One stored step.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredStep {
    /// Episode it belongs to.
    pub episode: i64,
    /// Grey state (`STATE_BYTES`), if recorded.
    pub gray: Option<Box<[u8]>>,
    /// Depth state (`STATE_BYTES`), if recorded.
    pub depth: Option<Box<[u8]>>,
    /// Action taken.
    pub action: u8,
    /// Learning reward.
    pub reward: f32,
    /// Whether this is the last step of its episode.
    pub ends_episode: bool,
}

impl StoredStep {
    /// A step from its raw frames, preprocessed.
    pub fn from_frames(
        episode: i64,
        gray: &[Frame],
        depth: &[Frame],
        action: u8,
        reward: f32,
        ends_episode: bool,
        range: &DepthRange,
    ) -> StoredStep {
        let prep =
            |f: &[Frame]| (!f.is_empty()).then(|| preprocess_u8(f, SIDE, range).into_boxed_slice());
        // The two cameras at once: on a robot this is on the way to each
        // decision.
        let (gray, depth) = rayon::join(|| prep(gray), || prep(depth));
        StoredStep {
            episode,
            gray,
            depth,
            action,
            reward,
            ends_episode,
        }
    }
}

impl StoredStep {
    /// Its states for a dataset's `states` cache.
    pub fn prepared<'a>(&'a self, preprocessing: &'a str) -> PreparedState<'a> {
        PreparedState {
            preprocessing,
            side: SIDE,
            gray: self.gray.as_deref(),
            depth: self.depth.as_deref(),
        }
    }
}

/// A step's (grey, depth) states compressed as the dataset's `states`
/// cache stores them, where the caller has them.
pub type CompressedStates = [Option<Vec<u8>>; 2];

pub use mdqn_frames::Camera;

/// A minibatch of one camera, as the network wants it: states in [0, 1],
/// `[n, 8, 198, 198]` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// States s.
    pub states: Vec<f32>,
    /// Next states s′ (zeros where terminal).
    pub next_states: Vec<f32>,
    /// Actions.
    pub actions: Vec<usize>,
    /// Learning rewards.
    pub rewards: Vec<f32>,
    /// Terminal flags.
    pub terminal: Vec<bool>,
}

/// Transitions drawn for one experience replay, consumed in minibatches.
#[derive(Clone, Debug, PartialEq)]
pub struct Minibuffer {
    /// Positions in the memory at the time of drawing.
    pub positions: Vec<usize>,
}

impl Minibuffer {
    /// Minibatches of `size` (the last may be smaller), without replacement.
    pub fn minibatches(&self, size: usize) -> impl Iterator<Item = &[usize]> {
        self.positions.chunks(size.max(1))
    }
}

/// A stored step as the memory holds it (its states borrowed, or decoded
/// from a compressed memory).
#[derive(Clone, Debug, PartialEq)]
pub struct StepRef<'a> {
    /// Episode it belongs to.
    pub episode: i64,
    /// Grey state (`STATE_BYTES`), if recorded.
    pub gray: Option<Cow<'a, [u8]>>,
    /// Depth state, if recorded.
    pub depth: Option<Cow<'a, [u8]>>,
    /// Action taken.
    pub action: u8,
    /// Learning reward.
    pub reward: f32,
    /// Whether this is the last step of its episode.
    pub ends_episode: bool,
}

impl StepRef<'_> {
    /// An owned copy.
    pub fn to_owned(&self) -> StoredStep {
        StoredStep {
            episode: self.episode,
            gray: self.gray.as_deref().map(Box::from),
            depth: self.depth.as_deref().map(Box::from),
            action: self.action,
            reward: self.reward,
            ends_episode: self.ends_episode,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    episode: i64,
    action: u8,
    reward: f32,
    ends_episode: bool,
    /// Its slot in the camera slabs.
    slot: usize,
    gray: bool,
    depth: bool,
}

/// States in fixed slots of large chunks, allocated as first used: a state
/// costs its bytes and nothing more (a 313 KB allocation each would cost
/// an allocator's size-class rounding and fragmentation on top, 10–35 %).
#[derive(Clone, Debug)]
struct Slab {
    chunks: Vec<Box<[u8]>>,
    /// Slots per chunk.
    per_chunk: usize,
}

/// Slots per chunk at most (a chunk is then 20 MB).
const CHUNK_SLOTS: usize = 64;

impl Default for Slab {
    fn default() -> Slab {
        Slab::new(CHUNK_SLOTS)
    }
}

impl Slab {
    fn new(slots: usize) -> Slab {
        Slab {
            chunks: Vec::new(),
            per_chunk: slots.clamp(1, CHUNK_SLOTS),
        }
    }

    fn get(&self, slot: usize) -> &[u8] {
        let (c, i) = (slot / self.per_chunk, slot % self.per_chunk);
        &self.chunks[c][i * STATE_BYTES..(i + 1) * STATE_BYTES]
    }

    fn put(&mut self, slot: usize, state: &[u8]) {
        let (c, i) = (slot / self.per_chunk, slot % self.per_chunk);
        while self.chunks.len() <= c {
            let mut chunk = vec![0u8; self.per_chunk * STATE_BYTES].into_boxed_slice();
            huge_pages(&mut chunk);
            self.chunks.push(chunk);
        }
        self.chunks[c][i * STATE_BYTES..(i + 1) * STATE_BYTES].copy_from_slice(state);
    }

    fn bytes(&self) -> usize {
        self.chunks.iter().map(|c| c.len()).sum()
    }
}

/// One camera's states, by slot.
#[derive(Clone, Debug)]
enum Store {
    Raw(Slab),
    /// Each slot's [`encode_state`] blob.
    Compressed(Vec<Option<Box<[u8]>>>),
}

impl Default for Store {
    fn default() -> Store {
        Store::Raw(Slab::default())
    }
}

thread_local! {
    /// A decoding thread's zstd context and plane, reused for every state.
    static DECODER: std::cell::RefCell<Option<(zstd::bulk::Decompressor<'static>, Vec<u8>)>> =
        const { std::cell::RefCell::new(None) };
}

/// Decodes an [`encode_state`] blob of this process's making into a plane
/// of the state's bytes (the left-delta undone), which `f` sees.
fn with_plane<R>(blob: &[u8], f: impl FnOnce(&[u8]) -> R) -> R {
    DECODER.with(|d| {
        let mut d = d.borrow_mut();
        let (dec, plane) = d.get_or_insert_with(|| {
            (
                zstd::bulk::Decompressor::new().expect("a zstd context"),
                vec![0; STATE_BYTES],
            )
        });
        // The blob was made by this process (or checked against its
        // checksum when loaded): it cannot fail to decode.
        let planes = state_planes(blob).expect("a compressed state holds its checksum");
        let n = dec
            .decompress_to_buffer(planes, &mut plane[..])
            .expect("a compressed state of the memory decodes");
        assert_eq!(n, STATE_BYTES, "a compressed state of the memory's size");
        crate::codec::undo_left_delta(plane, SIDE);
        f(plane)
    })
}

impl Store {
    fn new(storage: Storage, slots: usize) -> Store {
        match storage {
            Storage::Raw => Store::Raw(Slab::new(slots)),
            Storage::Compressed => Store::Compressed(Vec::new()),
        }
    }

    /// Stores a state; `blob` is its [`encode_state`] form where the caller
    /// has it already.
    fn put(&mut self, slot: usize, state: &[u8], blob: Option<Vec<u8>>) {
        match self {
            Store::Raw(slab) => slab.put(slot, state),
            Store::Compressed(blobs) => {
                let blob = blob.unwrap_or_else(|| encode_state(state, SIDE));
                if blobs.len() <= slot {
                    blobs.resize_with(slot + 1, || None);
                }
                blobs[slot] = Some(blob.into_boxed_slice());
            }
        }
    }

    fn blob(blobs: &[Option<Box<[u8]>>], slot: usize) -> &[u8] {
        blobs[slot].as_deref().expect("a stored state in its slot")
    }

    fn get(&self, slot: usize) -> Cow<'_, [u8]> {
        match self {
            Store::Raw(slab) => Cow::Borrowed(slab.get(slot)),
            Store::Compressed(blobs) => {
                Cow::Owned(with_plane(Self::blob(blobs, slot), |p| p.to_vec()))
            }
        }
    }

    /// The state as the network's input ([`mdqn_frames::input_values`]),
    /// into `out`.
    fn to_unit(&self, slot: usize, out: &mut [f32]) {
        match self {
            Store::Raw(slab) => mdqn_frames::input_values(slab.get(slot), out),
            Store::Compressed(blobs) => with_plane(Self::blob(blobs, slot), |p| {
                mdqn_frames::input_values(p, out)
            }),
        }
    }

    fn bytes(&self) -> usize {
        match self {
            Store::Raw(slab) => slab.bytes(),
            Store::Compressed(blobs) => {
                blobs.iter().flatten().map(|b| b.len()).sum::<usize>()
                    + blobs.len() * std::mem::size_of::<Option<Box<[u8]>>>()
            }
        }
    }
}

/// Asks for transparent huge pages on a chunk: filling memory of many
/// gigabytes costs hundreds of thousands of 4 KiB page faults otherwise.
#[cfg(target_os = "linux")]
fn huge_pages(chunk: &mut [u8]) {
    const PAGE: usize = 4096;
    let start = chunk.as_mut_ptr() as usize;
    let aligned = start.next_multiple_of(PAGE);
    let end = (start + chunk.len()) / PAGE * PAGE;
    if end > aligned {
        // SAFETY: advice on pages inside our own allocation; it changes no
        // contents and a refusal (EINVAL where THP is off) is harmless.
        unsafe {
            libc::madvise(
                aligned as *mut libc::c_void,
                end - aligned,
                libc::MADV_HUGEPAGE,
            );
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn huge_pages(_chunk: &mut [u8]) {}

/// The replay memory.
#[derive(Clone, Debug, Default)]
pub struct ReplayMemory {
    config: Option<ReplayConfig>,
    steps: VecDeque<Entry>,
    gray: Store,
    depth: Store,
    /// Steps ever pushed: the next step's slot is this modulo N + 1.
    pushed: usize,
}

impl ReplayMemory {
    /// An empty memory.
    pub fn new(config: ReplayConfig) -> Self {
        Self {
            config: Some(config),
            gray: Store::new(config.storage, config.capacity + 1),
            depth: Store::new(config.storage, config.capacity + 1),
            ..Default::default()
        }
    }

    fn cfg(&self) -> ReplayConfig {
        self.config.unwrap_or_default()
    }

    /// Steps held.
    pub fn len_steps(&self) -> usize {
        self.steps.len()
    }

    /// Whether a step at `pos` forms a transition now.
    fn valid(&self, pos: usize) -> bool {
        let s = &self.steps[pos];
        (s.ends_episode && self.cfg().day_end_terminal) || pos + 1 < self.steps.len()
    }

    /// Transitions that can be sampled.
    pub fn len(&self) -> usize {
        (0..self.steps.len()).filter(|&p| self.valid(p)).count()
    }

    /// Whether no transition can be sampled.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds a step; the oldest go once more than N transitions are held.
    pub fn push(&mut self, step: StoredStep) {
        self.push_compressed(step, [None, None]);
    }

    /// [`ReplayMemory::push`], with the step's (grey, depth) states already
    /// compressed as the dataset's `states` cache stores them (by
    /// [`PreparedState::compress`](crate::PreparedState::compress), or
    /// loaded and checked): a compressed memory keeps them as they are.
    pub fn push_compressed(&mut self, step: StoredStep, compressed: CompressedStates) {
        let [gray_blob, depth_blob] = compressed;
        // N transitions need at most N + 1 steps (the last one's next state);
        // the oldest step's slot is the one the new step takes.
        let slots = self.cfg().capacity + 1;
        let slot = self.pushed % slots;
        self.pushed += 1;
        while self.steps.len() >= slots {
            self.steps.pop_front();
        }
        if let Some(g) = &step.gray {
            self.gray.put(slot, g, gray_blob);
        }
        if let Some(d) = &step.depth {
            self.depth.put(slot, d, depth_blob);
        }
        self.steps.push_back(Entry {
            episode: step.episode,
            action: step.action,
            reward: step.reward,
            ends_episode: step.ends_episode,
            slot,
            gray: step.gray.is_some(),
            depth: step.depth.is_some(),
        });
    }

    /// Draws a minibuffer of up to `size` distinct transitions, shuffled.
    pub fn minibuffer(&self, size: usize, rng: &mut impl Rng) -> Minibuffer {
        let valid: Vec<usize> = (0..self.steps.len()).filter(|&p| self.valid(p)).collect();
        let k = size.min(valid.len());
        let mut positions: Vec<usize> = index::sample(rng, valid.len(), k)
            .into_iter()
            .map(|i| valid[i])
            .collect();
        positions.shuffle(rng);
        Minibuffer { positions }
    }

    /// Whether the transition at `pos` is terminal.
    pub fn terminal(&self, pos: usize) -> bool {
        let s = &self.steps[pos];
        (s.ends_episode && self.cfg().day_end_terminal) || pos + 1 >= self.steps.len()
    }

    /// The stored step at a position.
    pub fn step(&self, pos: usize) -> StepRef<'_> {
        let e = &self.steps[pos];
        StepRef {
            episode: e.episode,
            gray: e.gray.then(|| self.gray.get(e.slot)),
            depth: e.depth.then(|| self.depth.get(e.slot)),
            action: e.action,
            reward: e.reward,
            ends_episode: e.ends_episode,
        }
    }

    /// One camera's state at a position (decoded, in a compressed memory).
    pub fn state(&self, pos: usize, camera: Camera) -> Option<Cow<'_, [u8]>> {
        let e = &self.steps[pos];
        match camera {
            Camera::Gray => e.gray.then(|| self.gray.get(e.slot)),
            Camera::Depth => e.depth.then(|| self.depth.get(e.slot)),
        }
    }

    /// Whether the step at a position holds a state of `camera` (nothing
    /// is decoded).
    pub fn has_state(&self, pos: usize, camera: Camera) -> bool {
        let e = &self.steps[pos];
        match camera {
            Camera::Gray => e.gray,
            Camera::Depth => e.depth,
        }
    }

    /// One camera's state at a position as the network's input
    /// ([`mdqn_frames::input_values`]), into `out` (`STATE_BYTES` long),
    /// decoded without a copy in a compressed memory; false where the step
    /// has no such state.
    pub fn state_input(&self, pos: usize, camera: Camera, out: &mut [f32]) -> bool {
        let e = &self.steps[pos];
        let (store, has) = match camera {
            Camera::Gray => (&self.gray, e.gray),
            Camera::Depth => (&self.depth, e.depth),
        };
        if has {
            store.to_unit(e.slot, &mut out[..STATE_BYTES]);
        }
        has
    }

    /// Whether every step holds a state of `camera`.
    pub fn has(&self, camera: Camera) -> bool {
        !self.steps.is_empty()
            && self.steps.iter().all(|s| match camera {
                Camera::Gray => s.gray,
                Camera::Depth => s.depth,
            })
    }

    /// Assembles a minibatch of one camera from positions, converting the
    /// 8-bit states to [0, 1].
    pub fn batch(&self, positions: &[usize], camera: Camera) -> Option<Batch> {
        let len = positions.len() * STATE_BYTES;
        self.assemble(positions, camera, vec![0.0; len], Some(vec![0.0; len]))
    }

    /// The same without the next states (`next_states` left empty), for a
    /// learner that has max Q̂(s′) of every state already.
    pub fn batch_without_next(&self, positions: &[usize], camera: Camera) -> Option<Batch> {
        self.batch_without_next_into(positions, camera, vec![0.0; positions.len() * STATE_BYTES])
    }

    /// [`Self::batch_without_next`] with the states written into `states`,
    /// whatever it holds (`positions.len() · STATE_BYTES` values, every one
    /// overwritten): a recycled buffer saves zeroing 31 MB each minibatch.
    ///
    /// # Panics
    /// If `states` is not of that length.
    pub fn batch_without_next_into(
        &self,
        positions: &[usize],
        camera: Camera,
        states: Vec<f32>,
    ) -> Option<Batch> {
        assert_eq!(
            states.len(),
            positions.len() * STATE_BYTES,
            "a minibatch's states"
        );
        self.assemble(positions, camera, states, None)
    }

    /// `next_states`: zeros, kept for terminal transitions.
    fn assemble(
        &self,
        positions: &[usize],
        camera: Camera,
        states: Vec<f32>,
        next_states: Option<Vec<f32>>,
    ) -> Option<Batch> {
        let n = positions.len();
        let with_next = next_states.is_some();
        let mut b = Batch {
            states,
            next_states: next_states.unwrap_or_default(),
            actions: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            terminal: Vec::with_capacity(n),
        };
        let (store, has): (&Store, fn(&Entry) -> bool) = match camera {
            Camera::Gray => (&self.gray, |e| e.gray),
            Camera::Depth => (&self.depth, |e| e.depth),
        };
        for &p in positions {
            let s = &self.steps[p];
            let term = self.terminal(p);
            if !has(s) || (with_next && !term && !has(&self.steps[p + 1])) {
                return None;
            }
            b.actions.push(s.action as usize);
            b.rewards.push(s.reward);
            b.terminal.push(term);
        }
        // Decoded in parallel: one thread decoding a minibatch's 25–50
        // states could fall behind the update on a machine of many cores.
        use rayon::prelude::*;
        b.states
            .par_chunks_mut(STATE_BYTES)
            .zip(positions.par_iter())
            .for_each(|(out, &p)| store.to_unit(self.steps[p].slot, out));
        if with_next {
            b.next_states
                .par_chunks_mut(STATE_BYTES)
                .zip(positions.par_iter())
                .filter(|(_, &p)| !self.terminal(p))
                .for_each(|(out, &p)| store.to_unit(self.steps[p + 1].slot, out));
        }
        Some(b)
    }

    /// Bytes held per transition: the states (raw: the slabs' whole chunks,
    /// of the slots in use once the memory is full; compressed: the blobs)
    /// and each step's bookkeeping.
    pub fn bytes_per_transition(&self) -> f64 {
        let n = self.steps.len().max(1);
        let bytes = self.gray.bytes() + self.depth.bytes() + n * std::mem::size_of::<Entry>();
        bytes as f64 / n as f64
    }

    /// Loads every step of the given episodes (all when empty) of a dataset,
    /// preprocessing in parallel; learning rewards recomputed with `rule`
    /// where given, else as recorded; a step ends its episode where the
    /// dataset says it was terminal.
    pub fn load(
        &mut self,
        ds: &Dataset,
        episodes: &[i64],
        rule: Option<&RewardRule>,
        mut progress: impl FnMut(usize),
    ) -> Result<usize, DataError> {
        let range = self.cfg().depth_range;
        let prep = self.cfg().preprocessing();
        let ids: Vec<i64> = if episodes.is_empty() {
            ds.episodes()?.iter().map(|e| e.id).collect()
        } else {
            episodes.to_vec()
        };
        let mut all = Vec::new();
        for ep in ids {
            all.extend(ds.steps_of(ep)?.into_iter().map(|s| (ep, s)));
        }
        let path = ds.path().to_path_buf();
        let chunks: Vec<&[(i64, i64)]> = all.chunks(32).collect();
        // Three loaders, each with its own read-only connection, read and
        // decode alternate chunks (reads overlap on a busy disk); they are
        // pushed here in order.
        let workers = chunks.len().clamp(1, 3);
        let mut loaded = 0;
        std::thread::scope(|scope| -> Result<(), DataError> {
            let mut inboxes = Vec::new();
            for w in 0..workers {
                let (tx, rx) = std::sync::mpsc::sync_channel(2);
                inboxes.push(rx);
                let mine: Vec<&[(i64, i64)]> =
                    chunks.iter().skip(w).step_by(workers).copied().collect();
                let (path, prep, range) = (&path, &prep, &range);
                scope.spawn(move || {
                    let conn = match Dataset::open_read_only(path) {
                        Ok(c) => c,
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            return;
                        }
                    };
                    for chunk in mine {
                        let r = read_chunk(&conn, chunk, prep)
                            .and_then(|raw| decode_chunk(raw, path, rule, range));
                        let failed = r.is_err();
                        if tx.send(r).is_err() || failed {
                            return;
                        }
                    }
                });
            }
            for i in 0..chunks.len() {
                let stored = inboxes[i % workers]
                    .recv()
                    .expect("a loading thread ended early")?;
                loaded += stored.len();
                for (s, blobs) in stored {
                    self.push_compressed(s, blobs);
                }
                progress(loaded);
            }
            Ok(())
        })?;
        Ok(loaded)
    }
}

/// A step as read from the dataset: episode, logs, cached states, frames.
type RawStep = (
    i64,
    crate::StepRecord,
    Vec<crate::EncodedState>,
    (Vec<crate::EncodedFrame>, Vec<crate::EncodedFrame>),
);

/// Reads steps of a dataset: the cached preprocessed state where there is
/// one, else the native frames.
fn read_chunk(ds: &Dataset, chunk: &[(i64, i64)], prep: &str) -> Result<Vec<RawStep>, DataError> {
    let mut raw = Vec::with_capacity(chunk.len());
    for &(ep, s) in chunk {
        let states = ds.load_states(ep, s, prep)?;
        let frames = if states.is_empty() {
            (
                ds.load_encoded(ep, s, "gray")?,
                ds.load_encoded(ep, s, "depth")?,
            )
        } else {
            (Vec::new(), Vec::new())
        };
        raw.push((ep, ds.load_step_logs(ep, s)?, states, frames));
    }
    Ok(raw)
}

/// A step decoded from a dataset, with the (grey, depth) states as the
/// dataset held them where they were in the current codec.
type DecodedStep = (StoredStep, CompressedStates);

/// Decodes steps read from a dataset, in parallel.
fn decode_chunk(
    raw: Vec<RawStep>,
    path: &std::path::Path,
    rule: Option<&RewardRule>,
    range: &DepthRange,
) -> Result<Vec<DecodedStep>, DataError> {
    use rayon::prelude::*;
    raw.into_par_iter()
        .map(
            |(ep, r, states, (g, d))| -> Result<DecodedStep, DataError> {
                let mut blobs = [None, None];
                let reward = rule.map_or(r.reward, |rule| {
                    rule.reward(r.raw_reward, r.action as usize)
                });
                let mut step = if states.is_empty() {
                    let decode = |fs: &Vec<crate::EncodedFrame>| {
                        fs.iter()
                            .map(|f| f.decode(path))
                            .collect::<Result<Vec<_>, _>>()
                    };
                    StoredStep::from_frames(ep, &decode(&g)?, &decode(&d)?, 0, 0.0, false, range)
                } else {
                    let mut step = StoredStep {
                        episode: ep,
                        gray: None,
                        depth: None,
                        action: 0,
                        reward: 0.0,
                        ends_episode: false,
                    };
                    for st in states {
                        // (Decoding checks it against its checksum.)
                        let px = Some(st.decode(path, FRAMES)?.into_boxed_slice());
                        let i = match st.camera.as_str() {
                            "gray" => {
                                step.gray = px;
                                0
                            }
                            _ => {
                                step.depth = px;
                                1
                            }
                        };
                        if st.is_current_codec() && st.side == SIDE {
                            blobs[i] = Some(st.data);
                        }
                    }
                    step
                };
                step.action = r.action;
                step.reward = reward as f32;
                // As recorded: a day still being recorded (a run that stopped)
                // has not ended yet.
                step.ends_episode = r.terminal;
                Ok((step, blobs))
            },
        )
        .collect()
}

/// Fills a dataset's `states` cache for `config`'s preprocessing: every step
/// without one is decoded, preprocessed and stored, a transaction per batch
/// of steps. Returns the steps prepared.
pub fn prepare_states(
    ds: &mut Dataset,
    config: &ReplayConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<usize, DataError> {
    let prep = config.preprocessing();
    let mut todo = Vec::new();
    for ep in ds.episodes()? {
        todo.extend(
            ds.steps_without_states(ep.id, &prep)?
                .into_iter()
                .map(|s| (ep.id, s)),
        );
    }
    let mut done = 0;
    let path = ds.path().to_path_buf();
    for chunk in todo.chunks(64) {
        // These steps have no cached state: reading them reads their frames.
        let raw = read_chunk(ds, chunk, &prep)?;
        let steps = decode_chunk(raw, &path, None, &config.depth_range)?;
        let rows: Vec<_> = chunk
            .iter()
            .zip(&steps)
            .map(|(&(ep, s), (st, _))| (ep, s, st.prepared(&prep)))
            .collect();
        ds.add_states(&rows)?;
        done += chunk.len();
        progress(done, todo.len());
    }
    Ok(done)
}
