//! Interaction datasets: one SQLite file per dataset, one transaction per step.
//!
//! Schema version 3 (`PRAGMA user_version = 3`; the same text is in
//! [`SCHEMA`]):
//!
//! - `meta(key, value)`: `schema_version`, `created_by`.
//! - `episodes(id, started_at, place, environment, scenario, seed,
//!   reward_rule, notes)`: one row per day; `environment` says where the data
//!   came from (`simulator`, `robot:pepper`, `import:deephri`, …).
//! - `steps(episode, step, action, raw_reward, reward, terminal, started_at,
//!   ended_at, epsilon, greedy, q_gray, q_depth, q_fused)`: one row per step;
//!   `action` 0…3 (wait, look, wave, handshake), `raw_reward` the sensor's
//!   signal and `reward` the learning reward derived from it, times in Unix
//!   seconds, Q-values as JSON arrays (`json_extract(q_fused, '$[3]')`), NULL
//!   where the agent's view was not recorded.
//! - `frames(id, hash, camera, width, height, bits, codec, data)`: each
//!   distinct frame once (BLAKE3 of its size and pixels), losslessly
//!   compressed by `codec`.
//! - `step_frames(episode, step, camera, i, frame)`: frame `i` (1…8) of a
//!   step's `camera` (`gray` or `depth`).
//! - `states(episode, step, camera, preprocessing, side, codec, data)`: a
//!   derived cache, the step's preprocessed state as the replay memory holds
//!   it (eight `side`×`side` 8-bit frames stacked, `preprocessing` naming how
//!   they were made), so that a night's training loads a dataset without
//!   decoding and scaling every native frame. It can always be rebuilt from
//!   the frames (`mdqn dataset prepare`); version 1 files (without it) are
//!   upgraded when opened for writing and read as they are otherwise.
//! - `judgements(episode, step, judge, appropriate, note)`: which actions a
//!   judge found appropriate in a step's state (`appropriate` a bit mask,
//!   bit i for action i), as the paper's three judges did. The simulator
//!   records its ground truth here as the judge `simulator`; people add
//!   theirs with `mdqn dataset judge`. Added by version 3; older files gain
//!   it when opened for writing.
//!
//! From Python: `pandas.read_sql("select * from steps", sqlite3.connect(path))`.
//!
//! The database runs in WAL mode with `synchronous = FULL` unless told
//! otherwise ([`Durability`]): a step is on disk when
//! [`Dataset::record_step`] returns, and a process killed at any moment, or a
//! power cut, loses at most the step it was writing. With
//! [`Durability::Normal`] a killed process still loses at most that step,
//! but a power cut or an operating system crash may also lose the steps
//! committed since the WAL was last checkpointed (SQLite does so every
//! 1000 pages, a few steps of frames; [`Dataset::sync`] at once), never the
//! consistency of the file.

use std::path::{Path, PathBuf};

use mdqn_frames::Frame;
use rusqlite::{params, Connection, OpenFlags, OptionalExtension};

use crate::codec::{self, Codec};

mod judgements;
mod read;
mod states;
mod verify;

use judgements::insert_judgement;
use states::insert_states;

// The `states` table, in the full schema and in the upgrade from version 1.
macro_rules! states_table {
    () => {
        "
CREATE TABLE states (
  id INTEGER PRIMARY KEY,
  episode INTEGER NOT NULL,
  step INTEGER NOT NULL,
  camera TEXT NOT NULL CHECK (camera IN ('gray', 'depth')),
  preprocessing TEXT NOT NULL,
  side INTEGER NOT NULL,
  codec TEXT NOT NULL,
  data BLOB NOT NULL,
  UNIQUE (episode, step, preprocessing, camera),
  FOREIGN KEY (episode, step) REFERENCES steps(episode, step)
);
"
    };
}

// The `judgements` table, in the full schema and in the upgrade to version 3.
macro_rules! judgements_table {
    () => {
        "
CREATE TABLE judgements (
  episode INTEGER NOT NULL,
  step INTEGER NOT NULL,
  judge TEXT NOT NULL,
  appropriate INTEGER NOT NULL CHECK (appropriate BETWEEN 1 AND 15),
  note TEXT NOT NULL DEFAULT '',
  PRIMARY KEY (episode, step, judge),
  FOREIGN KEY (episode, step) REFERENCES steps(episode, step)
) WITHOUT ROWID;
"
    };
}

/// The schema this code writes and reads.
pub const SCHEMA_VERSION: i64 = 3;

/// The schema, as created.
pub const SCHEMA: &str = concat!(
    "
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE episodes (
  id INTEGER PRIMARY KEY,
  started_at TEXT,
  place TEXT,
  environment TEXT NOT NULL,
  scenario TEXT,
  seed INTEGER,
  reward_rule TEXT NOT NULL,
  notes TEXT NOT NULL DEFAULT ''
);
CREATE TABLE steps (
  episode INTEGER NOT NULL REFERENCES episodes(id),
  step INTEGER NOT NULL,
  action INTEGER NOT NULL CHECK (action BETWEEN 0 AND 3),
  raw_reward REAL NOT NULL,
  reward REAL NOT NULL,
  terminal INTEGER NOT NULL,
  started_at REAL,
  ended_at REAL,
  epsilon REAL,
  greedy INTEGER,
  q_gray TEXT,
  q_depth TEXT,
  q_fused TEXT,
  PRIMARY KEY (episode, step)
) WITHOUT ROWID;
CREATE TABLE frames (
  id INTEGER PRIMARY KEY,
  hash BLOB NOT NULL UNIQUE,
  camera TEXT NOT NULL,
  width INTEGER NOT NULL,
  height INTEGER NOT NULL,
  bits INTEGER NOT NULL,
  codec TEXT NOT NULL,
  data BLOB NOT NULL
);
CREATE TABLE step_frames (
  episode INTEGER NOT NULL,
  step INTEGER NOT NULL,
  camera TEXT NOT NULL CHECK (camera IN ('gray', 'depth')),
  i INTEGER NOT NULL,
  frame INTEGER NOT NULL REFERENCES frames(id),
  PRIMARY KEY (episode, step, camera, i),
  FOREIGN KEY (episode, step) REFERENCES steps(episode, step)
) WITHOUT ROWID;
",
    states_table!(),
    judgements_table!()
);

/// The table schema version 2 added to version 1.
const STATES_TABLE: &str = states_table!();

/// The table schema version 3 added to version 2.
const JUDGEMENTS_TABLE: &str = judgements_table!();

/// What can go wrong with a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// SQLite refused (a full disk, a read-only path, a corrupt file, …).
    /// Its text is SQLite's whole (not a source to chain: rusqlite's cause
    /// only says the message again as a code).
    #[error("{path}: {}", sqlite_text(path, error))]
    Sqlite {
        /// The dataset file.
        path: PathBuf,
        /// SQLite's error.
        error: rusqlite::Error,
    },
    /// A file of the dataset or of an import could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Content that is not what it should be.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// SQLite's message about `path`, said once: without the path rusqlite
/// appends where a file cannot be opened, and with what the extended code
/// adds where the cause is the file or the system (a read-only directory,
/// a short read: the families of SQLITE_READONLY, SQLITE_IOERR and
/// SQLITE_CANTOPEN), which the message alone does not say.
fn sqlite_text(path: &Path, e: &rusqlite::Error) -> String {
    use rusqlite::ffi;
    match e {
        rusqlite::Error::SqliteFailure(f, message) => {
            let code = f.extended_code;
            let text = message
                .as_deref()
                .map(|m| {
                    m.strip_suffix(&format!(": {}", path.display()))
                        .unwrap_or(m)
                        .to_string()
                })
                .unwrap_or_else(|| ffi::code_to_str(code & 0xff).into());
            let telling = matches!(
                code & 0xff,
                ffi::SQLITE_READONLY | ffi::SQLITE_IOERR | ffi::SQLITE_CANTOPEN
            );
            let more = ffi::code_to_str(code);
            if code & 0xff == code || !telling || more == "Unknown error code" {
                text
            } else {
                format!("{text} ({more})")
            }
        }
        e => e.to_string(),
    }
}

impl DataError {
    /// What is wrong, without the file's name (for a list of one file's
    /// problems).
    pub fn cause(&self) -> String {
        match self {
            DataError::Sqlite { path, error } => sqlite_text(path, error),
            DataError::Io { source, .. } => source.to_string(),
            DataError::Invalid { message, .. } => message.clone(),
        }
    }

    /// Whether the file's content is wrong (not a dataset, damaged, values
    /// of the wrong kind) rather than the system failing to read or write
    /// it: the same command cannot succeed on the same file.
    pub fn is_bad_input(&self) -> bool {
        use rusqlite::ErrorCode::{DatabaseCorrupt, NotADatabase};
        match self {
            DataError::Invalid { .. } => true,
            DataError::Sqlite { error: source, .. } => {
                matches!(
                    source.sqlite_error_code(),
                    Some(DatabaseCorrupt | NotADatabase)
                ) || matches!(
                    source,
                    rusqlite::Error::FromSqlConversionFailure(..)
                        | rusqlite::Error::InvalidColumnType(..)
                        | rusqlite::Error::IntegralValueOutOfRange(..)
                )
            }
            DataError::Io { .. } => false,
        }
    }

    /// Whether the disk is full (SQLite's SQLITE_FULL, or an I/O error
    /// saying so): room made, the same writes can succeed. A quota that
    /// SQLite hits is not recognised: it reports it as a plain write error.
    pub fn is_disk_full(&self) -> bool {
        match self {
            DataError::Sqlite { error: source, .. } => {
                source.sqlite_error_code() == Some(rusqlite::ErrorCode::DiskFull)
            }
            DataError::Io { source, .. } => crate::fs::is_full(source),
            DataError::Invalid { .. } => false,
        }
    }
}

/// Where and how an episode (day) was recorded.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeMeta {
    /// When it started (ISO 8601, or free text for imports).
    pub started_at: Option<String>,
    /// Where: `cafeteria`, `reception`, …
    pub place: Option<String>,
    /// The source: `simulator`, `robot:pepper`, `import:deephri`, …
    pub environment: String,
    /// Simulator scenario, if any.
    pub scenario: Option<String>,
    /// Simulator seed, if any.
    pub seed: Option<i64>,
    /// How raw rewards became learning rewards, e.g. `raw>3:+1, raw<0:-0.1, else 0`.
    pub reward_rule: String,
    /// Free-form notes.
    pub notes: String,
}

/// What the agent knew when it chose the action of a step.
#[derive(Clone, Debug, PartialEq)]
pub struct DecisionRecord {
    /// Grey stream's Q-values (absent for a depth-only agent).
    pub q_gray: Option<Vec<f32>>,
    /// Depth stream's Q-values.
    pub q_depth: Option<Vec<f32>>,
    /// The fused values.
    pub q_fused: Vec<f32>,
    /// ε at the step.
    pub epsilon: f64,
    /// Greedy (`true`) or random.
    pub greedy: bool,
}

/// The name under which the simulator's ground truth is stored as a judge.
pub const SIMULATOR_JUDGE: &str = "simulator";

/// A judge's verdict on a step's state: which actions would have been
/// appropriate in it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Judgement {
    /// Who judged: a person's name, or `simulator` for its ground truth.
    pub judge: String,
    /// The appropriate actions, bit i for action i (wait, look, wave,
    /// handshake); at least one.
    pub appropriate: u8,
    /// Why, in the judge's words (the simulator gives its rule).
    pub note: String,
}

impl Judgement {
    /// The actions that at least half of `judges` found appropriate (the
    /// paper's majority of three), as a bit mask; 0 when they share none.
    pub fn majority<'a>(judges: impl IntoIterator<Item = &'a Judgement>) -> u8 {
        let (mut votes, mut n) = ([0usize; 4], 0usize);
        for j in judges {
            n += 1;
            for (a, v) in votes.iter_mut().enumerate() {
                *v += (j.appropriate & (1 << a) != 0) as usize;
            }
        }
        (0..4)
            .filter(|&a| 2 * votes[a] >= n)
            .fold(0, |m, a| m | 1 << a)
    }
}

/// One recorded step.
#[derive(Clone, Debug, PartialEq)]
pub struct StepRecord {
    /// Episode (day), from 1.
    pub episode: i64,
    /// Step within the episode, from 1.
    pub step: i64,
    /// The grey frames (eight, or none).
    pub gray: Vec<Frame>,
    /// The depth frames (eight, or none).
    pub depth: Vec<Frame>,
    /// Action 0…3.
    pub action: u8,
    /// The raw reward signal (e.g. the touch sensor's reading).
    pub raw_reward: f64,
    /// The learning reward.
    pub reward: f64,
    /// Whether the step ended the episode.
    pub terminal: bool,
    /// Start time, Unix seconds.
    pub started_at: Option<f64>,
    /// End time, Unix seconds.
    pub ended_at: Option<f64>,
    /// The agent's view, if recorded.
    pub decision: Option<DecisionRecord>,
}

/// An episode and its counts.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSummary {
    /// Episode id.
    pub id: i64,
    /// Its metadata.
    pub meta: EpisodeMeta,
    /// Steps recorded.
    pub steps: i64,
    /// Steps per action 0…3.
    pub actions: [i64; 4],
    /// Handshakes whose learning reward is positive (taken).
    pub successes: i64,
    /// Handshakes nobody took (a negative raw reward).
    pub failures: i64,
    /// Steps of other actions with a raw reward: only a handshake has one,
    /// so these suggest rewards out of step with the actions (as in days
    /// 3 and 4 of the authors' logs).
    pub suspect: i64,
    /// Sum of learning rewards.
    pub reward_sum: f64,
}

/// How [`Dataset::sync`] put the committed steps on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Synced {
    /// A whole WAL checkpoint: the database file holds them, synced.
    Checkpointed,
    /// A reader kept the checkpoint from finishing: the WAL holding them
    /// was synced instead.
    LogSynced,
}

/// What a committed step survives (SQLite's `synchronous` in WAL mode).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    /// `synchronous = FULL`: each commit waits for its fsync; a step
    /// committed survives a killed process and a power cut.
    #[default]
    Full,
    /// `synchronous = NORMAL`: commits go to the WAL without waiting for
    /// the disk (it is synced when checkpointed); a step committed survives
    /// a killed process, but a power cut or an operating system crash may
    /// lose the steps since the last checkpoint of the WAL (the file stays
    /// consistent: a resumed simulator run makes them again, identically).
    Normal,
}

impl Durability {
    fn pragma(self) -> &'static str {
        match self {
            Durability::Full => "PRAGMA synchronous = FULL",
            Durability::Normal => "PRAGMA synchronous = NORMAL",
        }
    }
}

/// A dataset file.
pub struct Dataset {
    conn: Connection,
    path: PathBuf,
    codec: Codec,
    /// Whether the file has the `states` table (a version 1 file opened
    /// read-only has not).
    has_states: bool,
    /// Whether the file has the `judgements` table (version 3, or writable).
    has_judgements: bool,
}

/// A step's preprocessed state, as the replay memory holds it, for the
/// `states` cache.
#[derive(Clone, Copy, Debug)]
pub struct PreparedState<'a> {
    /// How the frames were preprocessed (a name that changes with every
    /// setting that changes the pixels).
    pub preprocessing: &'a str,
    /// Side of each square frame.
    pub side: usize,
    /// The grey state (eight frames stacked), if recorded.
    pub gray: Option<&'a [u8]>,
    /// The depth state, if recorded.
    pub depth: Option<&'a [u8]>,
}

impl PreparedState<'_> {
    /// (camera, compressed bytes) of each camera it holds.
    fn encode(&self) -> Vec<(&'static str, Vec<u8>)> {
        use rayon::prelude::*;
        [("gray", self.gray), ("depth", self.depth)]
            .into_par_iter()
            .filter_map(|(cam, px)| px.map(|px| (cam, encode_state(px, self.side))))
            .collect()
    }

    /// Its states compressed as the `states` cache stores them (both
    /// cameras in parallel), for [`Dataset::record_step_compressed`] and a
    /// replay memory that keeps them so.
    pub fn compress(&self) -> CompressedState {
        let (gray, depth) = rayon::join(
            || self.gray.map(|px| encode_state(px, self.side)),
            || self.depth.map(|px| encode_state(px, self.side)),
        );
        CompressedState {
            preprocessing: self.preprocessing.to_string(),
            side: self.side,
            gray,
            depth,
        }
    }
}

/// A step's preprocessed states compressed by [`PreparedState::compress`]
/// (the `states` table's codec `zstd-delta+blake3`).
#[derive(Clone, Debug, PartialEq)]
pub struct CompressedState {
    /// How the frames were preprocessed.
    pub preprocessing: String,
    /// Side of each square frame.
    pub side: usize,
    /// The grey state compressed, if recorded.
    pub gray: Option<Vec<u8>>,
    /// The depth state compressed, if recorded.
    pub depth: Option<Vec<u8>>,
}

impl CompressedState {
    fn cameras(&self) -> Vec<(&'static str, &[u8])> {
        [("gray", &self.gray), ("depth", &self.depth)]
            .into_iter()
            .filter_map(|(cam, b)| b.as_deref().map(|b| (cam, b)))
            .collect()
    }
}

/// Bytes of the checksum that leads each stored state.
const STATE_SUM_BYTES: usize = 16;

/// The checksum of a state's bytes (BLAKE3, truncated).
fn state_sum(state: &[u8]) -> [u8; STATE_SUM_BYTES] {
    let mut out = [0; STATE_SUM_BYTES];
    out.copy_from_slice(&blake3::hash(state).as_bytes()[..STATE_SUM_BYTES]);
    out
}

/// A state as [`STATE_CODEC`] stores it: its checksum, then its planes
/// compressed.
pub fn encode_state(state: &[u8], side: usize) -> Vec<u8> {
    let mut out = state_sum(state).to_vec();
    out.extend(codec::encode_plane(state, side));
    out
}

/// The compressed planes of an [`encode_state`] blob (after its checksum),
/// for [`codec::decode_plane`]; `None` when it is too short to hold one.
pub fn state_planes(blob: &[u8]) -> Option<&[u8]> {
    blob.get(STATE_SUM_BYTES..)
}

/// One camera's stored preprocessed state, still compressed.
#[derive(Clone, Debug)]
pub struct EncodedState {
    /// `gray` or `depth`.
    pub camera: String,
    /// Side of each frame.
    pub side: usize,
    /// Codec name.
    pub codec: String,
    /// Compressed bytes.
    pub data: Vec<u8>,
    /// Where it is used (for error messages).
    pub location: String,
}

/// The codec of the `states` table: [`encode_state`], checked on decoding.
const STATE_CODEC: &str = "zstd-delta+blake3";
/// The codec of states written before they carried a checksum.
const STATE_CODEC_UNCHECKED: &str = "zstd-delta";

impl EncodedState {
    /// Whether its bytes are an [`encode_state`] blob (the current codec,
    /// with its checksum), which a compressed replay memory keeps as it is.
    pub fn is_current_codec(&self) -> bool {
        self.codec == STATE_CODEC
    }

    /// Decodes it into `frames` stacked frames; `path` names the dataset in
    /// errors.
    pub fn decode(&self, path: &Path, frames: usize) -> Result<Vec<u8>, DataError> {
        let invalid = |message: String| DataError::Invalid {
            path: path.to_path_buf(),
            message: format!(
                "{}: preprocessed {} state: {message}",
                self.location, self.camera
            ),
        };
        let len = frames * self.side * self.side;
        match self.codec.as_str() {
            STATE_CODEC => {
                if self.data.len() < STATE_SUM_BYTES {
                    return Err(invalid("truncated before its checksum".into()));
                }
                let (sum, planes) = self.data.split_at(STATE_SUM_BYTES);
                let state =
                    codec::decode_plane(planes, self.side, len).map_err(|err| invalid(err.0))?;
                if state_sum(&state)[..] != sum[..] {
                    return Err(invalid(
                        "content does not match its checksum (damaged); empty the cache \
                         (sqlite3 FILE 'DELETE FROM states') and `mdqn dataset prepare FILE` \
                         computes it again from the frames"
                            .into(),
                    ));
                }
                Ok(state)
            }
            STATE_CODEC_UNCHECKED => {
                codec::decode_plane(&self.data, self.side, len).map_err(|err| invalid(err.0))
            }
            other => Err(invalid(format!("unknown codec {other:?}"))),
        }
    }
}

impl Dataset {
    fn sql_err(&self) -> impl Fn(rusqlite::Error) -> DataError + '_ {
        |source| DataError::Sqlite {
            path: self.path.clone(),
            error: source,
        }
    }

    /// Creates a new, empty dataset; fails if the file exists.
    pub fn create(path: &Path) -> Result<Dataset, DataError> {
        if path.exists() {
            return Err(DataError::Invalid {
                path: path.to_path_buf(),
                message: "already exists; open it to add to it".into(),
            });
        }
        Self::initialise(path)
    }

    /// Creates the schema in a new or empty file (one transaction: a file
    /// left empty by a crash during creation is initialised again).
    fn initialise(path: &Path) -> Result<Dataset, DataError> {
        let e = |source| DataError::Sqlite {
            path: path.to_path_buf(),
            error: source,
        };
        let conn = Connection::open(path).map_err(e)?;
        Self::configure(&conn).map_err(e)?;
        let tx_sql = format!(
            "BEGIN; {SCHEMA} INSERT INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}'), ('created_by', 'mdqn {}'); PRAGMA user_version = {SCHEMA_VERSION}; COMMIT;",
            env!("CARGO_PKG_VERSION")
        );
        conn.execute_batch(&tx_sql).map_err(e)?;
        Ok(Dataset {
            conn,
            path: path.to_path_buf(),
            codec: Codec::Zstd,
            has_states: true,
            has_judgements: true,
        })
    }

    /// Opens an existing dataset for reading and writing.
    pub fn open(path: &Path) -> Result<Dataset, DataError> {
        Self::open_with(path, OpenFlags::SQLITE_OPEN_READ_WRITE)
    }

    /// Opens an existing dataset for reading only.
    pub fn open_read_only(path: &Path) -> Result<Dataset, DataError> {
        Self::open_with(path, OpenFlags::SQLITE_OPEN_READ_ONLY)
    }

    /// Opens a dataset, creating it if absent.
    pub fn open_or_create(path: &Path) -> Result<Dataset, DataError> {
        let present = path.try_exists().map_err(|source| DataError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if !present {
            return Self::create(path);
        }
        // The system's words for a file it cannot read (SQLite would say
        // "unable to open database file").
        std::fs::File::open(path).map_err(|source| DataError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // A file whose creation was cut short holds no table yet.
        let e = |source| DataError::Sqlite {
            path: path.to_path_buf(),
            error: source,
        };
        let empty = {
            let conn =
                Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_WRITE).map_err(e)?;
            let tables: i64 = conn
                .query_row("SELECT COUNT(*) FROM sqlite_master", [], |r| r.get(0))
                .map_err(e)?;
            tables == 0
        };
        if empty {
            Self::initialise(path)
        } else {
            Self::open(path)
        }
    }

    fn open_with(path: &Path, flags: OpenFlags) -> Result<Dataset, DataError> {
        let io = |source| DataError::Io {
            path: path.to_path_buf(),
            source,
        };
        // The system's own words where the file cannot be reached or read
        // (SQLite would say "unable to open database file").
        let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => io(std::io::Error::new(e.kind(), "no such dataset")),
            _ => io(e),
        })?;
        let invalid = |message: &str| DataError::Invalid {
            path: path.to_path_buf(),
            message: message.to_string(),
        };
        if meta.is_dir() {
            return Err(invalid(
                "is a directory, not a dataset; name the .sqlite file (a run's is RUN/dataset.sqlite)",
            ));
        }
        if meta.len() == 0 {
            return Err(invalid(
                "is empty, not a dataset; `mdqn train` or `mdqn dataset import` makes one",
            ));
        }
        std::fs::File::open(path).map_err(io)?;
        let e = |source| DataError::Sqlite {
            path: path.to_path_buf(),
            error: source,
        };
        let read_only = flags.contains(OpenFlags::SQLITE_OPEN_READ_ONLY);
        let opened = Connection::open_with_flags(path, flags | OpenFlags::SQLITE_OPEN_NO_MUTEX)
            .and_then(|c| {
                let v: i64 = c.query_row("PRAGMA user_version", [], |r| r.get(0))?;
                Ok((c, v))
            });
        let (conn, version) = match opened {
            Ok(cv) => cv,
            // On read-only storage SQLite cannot make the WAL's shared-memory
            // file; nothing can write there, so the file can be read as immutable.
            Err(_) if read_only && !writable_dir(path) => Self::open_immutable(path)?,
            Err(err) => return Err(e(err)),
        };
        if !(1..=SCHEMA_VERSION).contains(&version) {
            return Err(DataError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "dataset schema version {version}; this mdqn reads versions 1 to {SCHEMA_VERSION}"
                ),
            });
        }
        let writable = !read_only;
        if writable {
            Self::configure(&conn).map_err(e)?;
            if version < SCHEMA_VERSION {
                let added = match version {
                    1 => format!("{STATES_TABLE}{JUDGEMENTS_TABLE}"),
                    _ => JUDGEMENTS_TABLE.to_string(),
                };
                conn.execute_batch(&format!(
                    "BEGIN; {added} UPDATE meta SET value = '{SCHEMA_VERSION}' WHERE key = 'schema_version'; PRAGMA user_version = {SCHEMA_VERSION}; COMMIT;"
                ))
                .map_err(e)?;
            }
        }
        Ok(Dataset {
            conn,
            path: path.to_path_buf(),
            codec: Codec::Zstd,
            has_states: writable || version >= 2,
            has_judgements: writable || version >= 3,
        })
    }

    /// Opens a dataset on read-only storage as an immutable file, unless its
    /// write-ahead log holds commits that are not in the file yet.
    fn open_immutable(path: &Path) -> Result<(Connection, i64), DataError> {
        let mut wal = path.as_os_str().to_owned();
        wal.push("-wal");
        if std::fs::metadata(&wal).is_ok_and(|m| m.len() > 0) {
            return Err(DataError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "is on read-only storage and its write-ahead log {} holds commits not yet in the file: copy the dataset with its -wal file to writable storage and open the copy",
                    Path::new(&wal).display()
                ),
            });
        }
        let mut uri = String::from("file:");
        for c in path.to_string_lossy().chars() {
            match c {
                '?' | '#' | '%' => uri += &format!("%{:02X}", c as u32),
                c => uri.push(c),
            }
        }
        uri += "?immutable=1";
        let sql = |source| DataError::Sqlite {
            path: path.to_path_buf(),
            error: source,
        };
        let conn = Connection::open_with_flags(
            &uri,
            OpenFlags::SQLITE_OPEN_READ_ONLY
                | OpenFlags::SQLITE_OPEN_URI
                | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(sql)?;
        let v = conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(sql)?;
        Ok((conn, v))
    }

    fn configure(conn: &Connection) -> rusqlite::Result<()> {
        conn.query_row("PRAGMA journal_mode = WAL", [], |_| Ok(()))?;
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")?;
        conn.busy_timeout(std::time::Duration::from_secs(10))
    }

    /// A value of the `meta` table (the dataset's own settings).
    pub fn meta(&self, key: &str) -> Result<Option<String>, DataError> {
        self.conn
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()
            .map_err(self.sql_err())
    }

    /// Sets a value of the `meta` table.
    pub fn set_meta(&mut self, key: &str, value: &str) -> Result<(), DataError> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?1, ?2)",
                [key, value],
            )
            .map(|_| ())
            .map_err(self.sql_err())
    }

    /// Sets what commits from now on survive (a new connection has
    /// [`Durability::Full`]).
    pub fn set_durability(&mut self, durability: Durability) -> Result<(), DataError> {
        self.conn
            .execute_batch(durability.pragma())
            .map_err(self.sql_err())
    }

    /// Puts every committed step on disk whatever the durability (a WAL
    /// checkpoint, which syncs the log and the file): before anything
    /// outside the dataset, a checkpoint of the learner say, counts on them.
    /// Where a reader of an older snapshot (another process, for up to the
    /// busy timeout) keeps the checkpoint from finishing, SQLite may sync
    /// nothing; the WAL, which holds every committed step, is then synced
    /// here.
    pub fn sync(&self) -> Result<Synced, DataError> {
        let busy: i64 = self
            .conn
            .query_row("PRAGMA wal_checkpoint(FULL)", [], |r| r.get(0))
            .map_err(self.sql_err())?;
        if busy == 0 {
            return Ok(Synced::Checkpointed);
        }
        let wal = self.wal_path();
        std::fs::File::open(&wal)
            .and_then(|f| f.sync_all())
            .map_err(|source| DataError::Io { path: wal, source })?;
        Ok(Synced::LogSynced)
    }

    /// The WAL, named as SQLite names it: after the database as SQLite
    /// opened it (a symbolic link resolved).
    fn wal_path(&self) -> PathBuf {
        match self.conn.path() {
            Some(p) if !p.is_empty() => PathBuf::from(format!("{p}-wal")),
            _ => PathBuf::from(format!("{}-wal", self.path.display())),
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Sets the codec for frames written from now on.
    pub fn set_codec(&mut self, codec: Codec) {
        self.codec = codec;
    }

    /// Limits the file to `pages` database pages (SQLite's
    /// `max_page_count`): a stand-in for a full disk, for tests.
    pub fn limit_pages(&self, pages: u64) -> Result<(), DataError> {
        self.conn
            .query_row(&format!("PRAGMA max_page_count = {pages}"), [], |_| Ok(()))
            .map_err(self.sql_err())
    }

    /// Adds an episode; `id` None takes the next free number.
    pub fn add_episode(&mut self, id: Option<i64>, meta: &EpisodeMeta) -> Result<i64, DataError> {
        let id = match id {
            Some(id) => id,
            None => self
                .conn
                .query_row("SELECT COALESCE(MAX(id), 0) + 1 FROM episodes", [], |r| {
                    r.get(0)
                })
                .map_err(self.sql_err())?,
        };
        self.conn
            .execute(
                "INSERT INTO episodes (id, started_at, place, environment, scenario, seed, reward_rule, notes) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![id, meta.started_at, meta.place, meta.environment, meta.scenario, meta.seed, meta.reward_rule, meta.notes],
            )
            .map_err(self.sql_err())?;
        Ok(id)
    }

    /// Replaces an episode's notes.
    pub fn set_episode_notes(&mut self, id: i64, notes: &str) -> Result<(), DataError> {
        self.conn
            .execute(
                "UPDATE episodes SET notes = ?1 WHERE id = ?2",
                params![notes, id],
            )
            .map_err(self.sql_err())?;
        Ok(())
    }

    /// Records one step, its frames and the agent's view, as one transaction:
    /// either all of it is stored or none of it.
    pub fn record_step(&mut self, rec: &StepRecord) -> Result<(), DataError> {
        self.record_step_prepared(rec, None, None)
    }

    /// [`Dataset::record_step`], with the step's preprocessed state and a
    /// judgement of its state in the same transaction.
    pub fn record_step_prepared(
        &mut self,
        rec: &StepRecord,
        prepared: Option<&PreparedState>,
        judgement: Option<&Judgement>,
    ) -> Result<(), DataError> {
        let compressed = prepared.map(|p| p.compress());
        self.record_step_compressed(rec, compressed.as_ref(), judgement)
    }

    /// What a step must be before it is recorded: 8 frames of each camera
    /// or none, and a judgement that names an action and a judge.
    fn check_step(&self, rec: &StepRecord, judgement: Option<&Judgement>) -> Result<(), DataError> {
        if let Some(j) = judgement {
            self.check_judgement(rec.episode, rec.step, j)?;
        }
        for (name, frames) in [("gray", &rec.gray), ("depth", &rec.depth)] {
            if !frames.is_empty() && frames.len() != 8 {
                return Err(DataError::Invalid {
                    path: self.path.clone(),
                    message: format!(
                        "step {}/{}: {} {name} frames, a step has 8 or none",
                        rec.episode,
                        rec.step,
                        frames.len()
                    ),
                });
            }
        }
        Ok(())
    }

    /// [`Dataset::record_step_prepared`] with the states already compressed
    /// (by [`PreparedState::compress`]: a caller that keeps them compressed
    /// compresses once).
    pub fn record_step_compressed(
        &mut self,
        rec: &StepRecord,
        states: Option<&CompressedState>,
        judgement: Option<&Judgement>,
    ) -> Result<(), DataError> {
        self.check_step(rec, judgement)?;
        let frames = CompressedFrames::of(rec, self.codec);
        self.insert_step(rec, &frames, states, judgement)
    }

    /// How this dataset compresses frames, for [`CompressedFrames::of`].
    pub fn frame_codec(&self) -> Codec {
        self.codec
    }

    /// [`Dataset::record_step_compressed`] with the step's frames already
    /// compressed (by [`CompressedFrames::of`], with this dataset's
    /// [`Dataset::frame_codec`]), so that a recorder can compress one step
    /// while another is written.
    pub fn record_step_encoded(
        &mut self,
        rec: &StepRecord,
        frames: &CompressedFrames,
        states: Option<&CompressedState>,
        judgement: Option<&Judgement>,
    ) -> Result<(), DataError> {
        self.check_step(rec, judgement)?;
        if !frames.are_of(rec, self.codec) {
            return Err(DataError::Invalid {
                path: self.path.clone(),
                message: format!(
                    "step {}/{}: its frames were compressed for another step or codec",
                    rec.episode, rec.step
                ),
            });
        }
        self.insert_step(rec, frames, states, judgement)
    }

    /// The step's transaction, of a step checked and its frames its own.
    fn insert_step(
        &mut self,
        rec: &StepRecord,
        frames: &CompressedFrames,
        states: Option<&CompressedState>,
        judgement: Option<&Judgement>,
    ) -> Result<(), DataError> {
        let codec = self.codec;
        let path = self.path.clone();
        let e = |source| DataError::Sqlite {
            path: path.clone(),
            error: source,
        };
        let json = |v: &Option<Vec<f32>>| {
            v.as_ref()
                .map(|q| serde_json::to_string(q).expect("floats"))
        };
        let tx = self.conn.transaction().map_err(e)?;
        let d = rec.decision.as_ref();
        tx.execute(
            "INSERT INTO steps (episode, step, action, raw_reward, reward, terminal, started_at, ended_at, epsilon, greedy, q_gray, q_depth, q_fused) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
            params![
                rec.episode,
                rec.step,
                rec.action,
                rec.raw_reward,
                rec.reward,
                rec.terminal,
                rec.started_at,
                rec.ended_at,
                d.map(|d| d.epsilon),
                d.map(|d| d.greedy),
                d.and_then(|d| json(&d.q_gray)),
                d.and_then(|d| json(&d.q_depth)),
                d.map(|d| serde_json::to_string(&d.q_fused).expect("floats")),
            ],
        )
        .map_err(e)?;
        {
            let mut ins = tx
                .prepare_cached("INSERT OR IGNORE INTO frames (hash, camera, width, height, bits, codec, data) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)")
                .map_err(e)?;
            let mut find = tx
                .prepare_cached("SELECT id FROM frames WHERE hash = ?1")
                .map_err(e)?;
            let mut link = tx.prepare_cached("INSERT INTO step_frames (episode, step, camera, i, frame) VALUES (?1, ?2, ?3, ?4, ?5)").map_err(e)?;
            for f in &frames.frames {
                ins.execute(params![
                    &f.hash[..],
                    f.camera,
                    f.width as i64,
                    f.height as i64,
                    f.bits,
                    codec.name(),
                    f.data
                ])
                .map_err(e)?;
                let id: i64 = find.query_row([&f.hash[..]], |r| r.get(0)).map_err(e)?;
                link.execute(params![rec.episode, rec.step, f.camera, f.index as i64, id])
                    .map_err(e)?;
            }
        }
        if let Some(st) = states {
            insert_states(
                &tx,
                rec.episode,
                rec.step,
                &st.preprocessing,
                st.side,
                &st.cameras(),
            )
            .map_err(e)?;
        }
        if let Some(j) = judgement {
            insert_judgement(&tx, rec.episode, rec.step, j).map_err(e)?;
        }
        tx.commit().map_err(e)
    }

    /// Moves every committed step from the WAL into the database file and
    /// empties the WAL (`PRAGMA wal_checkpoint(TRUNCATE)`): until the next
    /// write, the file alone is the whole dataset and can be copied.
    pub fn checkpoint_wal(&self) -> Result<(), DataError> {
        let (busy, _, _): (i64, i64, i64) = self
            .conn
            .query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .map_err(self.sql_err())?;
        if busy != 0 {
            return Err(DataError::Invalid {
                path: self.path.clone(),
                message: "another connection holds the WAL; the dataset cannot be copied now"
                    .into(),
            });
        }
        Ok(())
    }

    /// Size of the database file and its WAL, in bytes.
    pub fn file_bytes(&self) -> u64 {
        [self.path.clone(), self.wal_path()]
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum()
    }

    /// Bytes an unprivileged writer may still add to the filesystem that
    /// holds the dataset ([`crate::fs::available_bytes`]).
    pub fn room_bytes(&self) -> Option<u64> {
        let dir = match self.path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        crate::fs::available_bytes(dir)
    }
}

/// BLAKE3 of a frame's size, depth and pixels (each sample as two bytes,
/// little-endian).
pub fn frame_hash(f: &Frame) -> [u8; 32] {
    let mut h = blake3::Hasher::new();
    h.update(&(f.width as u64).to_le_bytes());
    h.update(&(f.height as u64).to_le_bytes());
    h.update(&[f.bits]);
    #[cfg(target_endian = "little")]
    {
        // SAFETY: u16 has no padding and any byte is a valid u8; on a
        // little-endian CPU its bytes in memory are its little-endian bytes.
        let bytes = unsafe {
            std::slice::from_raw_parts(f.pixels.as_ptr().cast::<u8>(), 2 * f.pixels.len())
        };
        h.update(bytes);
    }
    #[cfg(not(target_endian = "little"))]
    {
        let bytes: Vec<u8> = f.pixels.iter().flat_map(|p| p.to_le_bytes()).collect();
        h.update(&bytes);
    }
    *h.finalize().as_bytes()
}

/// One frame of a step, hashed and compressed.
#[derive(Clone, Debug)]
struct CompressedFrame {
    camera: &'static str,
    /// 1…8.
    index: usize,
    hash: [u8; 32],
    width: usize,
    height: usize,
    bits: u8,
    data: Vec<u8>,
}

/// A step's frames hashed and compressed for the `frames` table: the part
/// of recording a step that needs no connection.
#[derive(Clone, Debug)]
pub struct CompressedFrames {
    codec: Codec,
    episode: i64,
    step: i64,
    frames: Vec<CompressedFrame>,
}

/// `rec`'s frames as the `step_frames` table names them: (camera, index
/// 1…8, frame), grey then depth.
fn step_frames(rec: &StepRecord) -> impl Iterator<Item = (&'static str, usize, &Frame)> {
    let gray = (1..).zip(&rec.gray).map(|(i, f)| ("gray", i, f));
    gray.chain((1..).zip(&rec.depth).map(|(i, f)| ("depth", i, f)))
}

impl CompressedFrames {
    /// `rec`'s frames, grey then depth, compressed by `codec` (in
    /// parallel).
    pub fn of(rec: &StepRecord, codec: Codec) -> CompressedFrames {
        use rayon::prelude::*;
        let all: Vec<(&'static str, usize, &Frame)> = step_frames(rec).collect();
        let frames = all
            .into_par_iter()
            .map(|(camera, index, f)| CompressedFrame {
                camera,
                index,
                hash: frame_hash(f),
                width: f.width,
                height: f.height,
                bits: f.bits,
                data: codec::encode(f, codec),
            })
            .collect();
        CompressedFrames {
            codec,
            episode: rec.episode,
            step: rec.step,
            frames,
        }
    }

    /// Whether these are `rec`'s frames, compressed by `codec`.
    fn are_of(&self, rec: &StepRecord, codec: Codec) -> bool {
        self.codec == codec
            && (self.episode, self.step) == (rec.episode, rec.step)
            && self.frames.len() == rec.gray.len() + rec.depth.len()
            && self
                .frames
                .iter()
                .zip(step_frames(rec))
                .all(|(c, (camera, i, f))| {
                    (c.camera, c.index, c.width, c.height, c.bits)
                        == (camera, i, f.width, f.height, f.bits)
                })
    }
}

/// A frame as stored: compressed, with what is needed to decode it.
#[derive(Clone, Debug, PartialEq)]
pub struct EncodedFrame {
    /// Row id in `frames`.
    pub id: i64,
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Bits per sample.
    pub bits: u8,
    /// Codec name.
    pub codec: String,
    /// Compressed bytes.
    pub data: Vec<u8>,
    /// Where it is used (for error messages).
    pub location: String,
}

impl EncodedFrame {
    /// Decodes it; `path` names the dataset in errors.
    pub fn decode(&self, path: &Path) -> Result<Frame, DataError> {
        let codec = Codec::from_name(&self.codec).ok_or_else(|| DataError::Invalid {
            path: path.to_path_buf(),
            message: format!("frame {} uses unknown codec {:?}", self.id, self.codec),
        })?;
        codec::decode(&self.data, codec, self.width, self.height, self.bits).map_err(|err| {
            DataError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "frame {} ({}) does not decode: {err}",
                    self.id, self.location
                ),
            }
        })
    }
}

/// Whether a file can be created beside `path` (false on read-only storage).
fn writable_dir(path: &Path) -> bool {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let probe = dir.join(format!(".mdqn-write-probe-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            true
        }
        Err(_) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn failure(extended: i32, message: &str) -> DataError {
        DataError::Sqlite {
            path: "d.sqlite".into(),
            error: rusqlite::Error::SqliteFailure(
                rusqlite::ffi::Error::new(extended),
                Some(message.into()),
            ),
        }
    }

    #[test]
    fn sqlite_is_said_once_with_the_extended_code_where_it_says_more() {
        let plain = failure(26, "file is not a database");
        assert_eq!(plain.to_string(), "d.sqlite: file is not a database");
        assert!(plain.is_bad_input());
        assert!(std::error::Error::source(&plain).is_none());
        let dir = failure(1544, "attempt to write a readonly database");
        assert_eq!(
            dir.to_string(),
            "d.sqlite: attempt to write a readonly database (SQLITE_READONLY_DIRECTORY)"
        );
        assert!(!dir.is_bad_input());
        assert_eq!(
            dir.cause(),
            "attempt to write a readonly database (SQLITE_READONLY_DIRECTORY)"
        );
        // The path rusqlite appends is not said again.
        let cant = failure(14, "unable to open database file: d.sqlite");
        assert_eq!(cant.to_string(), "d.sqlite: unable to open database file");
        // An extended code that only restates the message adds nothing.
        let unique = failure(2067, "UNIQUE constraint failed: t.c");
        assert_eq!(
            unique.to_string(),
            "d.sqlite: UNIQUE constraint failed: t.c"
        );
    }
}
