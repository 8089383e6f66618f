//! Where each stream of a checkpoint comes from, recorded in its metadata
//! (`streams`), and which streams a decision may use.
//!
//! A stream is initialised (a random network nobody trained), trained by
//! `mdqn train`, or imported (the authors' Torch7 network). Fusing a random
//! stream with a trained one gives a decision that looks like the agent's
//! but is partly noise, so a decision uses the learned streams only, says
//! which it left out, and uses an untrained one only when asked.

use std::collections::BTreeMap;

use crate::mdqn::Camera;

/// The metadata entry holding [`Provenance::to_note`].
pub const STREAMS_KEY: &str = "streams";

/// Where one stream's weights come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Origin {
    /// A fresh initialisation (`from`: how, e.g. `torch7-default seed=1`).
    Initialised {
        /// How it was initialised.
        from: String,
    },
    /// Trained by `mdqn train` (`from`: the run and its updates).
    Trained {
        /// By what.
        from: String,
    },
    /// Imported from another system (`from`: the file).
    Imported {
        /// From where.
        from: String,
    },
}

impl Origin {
    /// Whether the weights were learned (trained or imported).
    pub fn is_learned(&self) -> bool {
        !matches!(self, Origin::Initialised { .. })
    }

    /// One line for a person.
    pub fn describe(&self) -> String {
        match self {
            Origin::Initialised { from } => format!("untrained ({from})"),
            Origin::Trained { from } => format!("trained ({from})"),
            Origin::Imported { from } => format!("imported from {from}"),
        }
    }

    fn to_json(&self) -> serde_json::Value {
        let (origin, from) = match self {
            Origin::Initialised { from } => ("initialised", from),
            Origin::Trained { from } => ("trained", from),
            Origin::Imported { from } => ("imported", from),
        };
        serde_json::json!({ "origin": origin, "from": from })
    }

    fn from_json(v: &serde_json::Value) -> Result<Origin, String> {
        let from = v["from"].as_str().unwrap_or_default().to_string();
        match v["origin"].as_str() {
            Some("initialised") => Ok(Origin::Initialised { from }),
            Some("trained") => Ok(Origin::Trained { from }),
            Some("imported") => Ok(Origin::Imported { from }),
            other => Err(format!(
                "stream origin {other:?}: expected initialised, trained or imported"
            )),
        }
    }
}

/// Where both streams come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Provenance {
    /// The grey stream.
    pub gray: Origin,
    /// The depth stream.
    pub depth: Origin,
}

impl Provenance {
    /// Both freshly initialised by `from`.
    pub fn initialised(from: &str) -> Provenance {
        let o = Origin::Initialised { from: from.into() };
        Provenance {
            gray: o.clone(),
            depth: o,
        }
    }

    /// One stream's origin.
    pub fn get(&self, kind: Camera) -> &Origin {
        match kind {
            Camera::Gray => &self.gray,
            Camera::Depth => &self.depth,
        }
    }

    /// Sets one stream's origin.
    pub fn set(&mut self, kind: Camera, origin: Origin) {
        match kind {
            Camera::Gray => self.gray = origin,
            Camera::Depth => self.depth = origin,
        }
    }

    /// The metadata entry (JSON).
    pub fn to_note(&self) -> String {
        serde_json::json!({ "gray": self.gray.to_json(), "depth": self.depth.to_json() })
            .to_string()
    }

    /// Reads a checkpoint's metadata: its `streams` entry, or for a
    /// checkpoint written before there was one, what its other notes say
    /// (`imported.<stream>` from `mdqn import`, `progress` from a run,
    /// `init` from `mdqn init`).
    pub fn from_metadata(m: &BTreeMap<String, String>) -> Result<Provenance, String> {
        if let Some(note) = m.get(STREAMS_KEY) {
            let v: serde_json::Value = serde_json::from_str(note)
                .map_err(|e| format!("metadata entry {STREAMS_KEY}: {e}"))?;
            return Ok(Provenance {
                gray: Origin::from_json(&v["gray"])
                    .map_err(|e| format!("metadata entry {STREAMS_KEY}, gray: {e}"))?,
                depth: Origin::from_json(&v["depth"])
                    .map_err(|e| format!("metadata entry {STREAMS_KEY}, depth: {e}"))?,
            });
        }
        let base = if m.contains_key("progress") {
            Origin::Trained {
                from: "mdqn train (a checkpoint that records no stream origins)".into(),
            }
        } else {
            Origin::Initialised {
                from: m
                    .get("init")
                    .cloned()
                    .unwrap_or_else(|| "origin not recorded".into()),
            }
        };
        let mut p = Provenance {
            gray: base.clone(),
            depth: base,
        };
        for kind in Camera::BOTH {
            if let Some(file) = m.get(&format!("imported.{}", kind.name())) {
                p.set(kind, Origin::Imported { from: file.clone() });
            }
        }
        Ok(p)
    }

    /// Which streams a decision on a state with the given cameras uses:
    /// the learned ones it has; an untrained one only with `use_untrained`,
    /// and with only untrained ones at hand, none (refused) unless asked.
    pub fn select(&self, have: [bool; 2], use_untrained: bool) -> Result<StreamChoice, String> {
        let mut use_ = [false; 2];
        let mut notes = Vec::new();
        let learned_at_hand = Camera::BOTH
            .iter()
            .zip(have)
            .any(|(&k, h)| h && self.get(k).is_learned());
        for (i, kind) in Camera::BOTH.into_iter().enumerate() {
            let o = self.get(kind);
            if !have[i] {
                continue;
            }
            if o.is_learned() || use_untrained {
                use_[i] = true;
                if !o.is_learned() {
                    notes.push(format!(
                        "the {} stream is {}: used as asked (--untrained)",
                        kind.name(),
                        o.describe()
                    ));
                }
            } else if learned_at_hand {
                notes.push(format!(
                    "the {} stream is {}: left out of the decision (--untrained uses it)",
                    kind.name(),
                    o.describe()
                ));
            } else {
                return Err(format!(
                    "the {} stream is {}; a decision of untrained streams is noise. \
                     Use a trained or imported checkpoint, or pass --untrained to use it anyway",
                    kind.name(),
                    o.describe()
                ));
            }
        }
        Ok(StreamChoice {
            gray: use_[0],
            depth: use_[1],
            notes,
        })
    }
}

/// The streams a decision uses, and what was left out or allowed, in words.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StreamChoice {
    /// Use the grey stream.
    pub gray: bool,
    /// Use the depth stream.
    pub depth: bool,
    /// What a person should be told.
    pub notes: Vec<String>,
}
