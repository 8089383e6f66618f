//! What a checkpoint says about how to use it: the preprocessing its
//! streams saw, the fusion its run acted with, and where each stream comes
//! from. `infer`, `eval`, `report` and judging read it here, so that they
//! compute what the learner computed.

use std::collections::BTreeMap;

use mdqn_frames::Preprocessor;
use mdqn_model::{Normalisation, Precisions, Provenance};

use crate::config::ExperimentConfig;

/// The metadata entry holding [`Preprocessor::to_note`].
pub const PREPROCESSING_KEY: &str = "preprocessing";
/// The metadata entry holding a run's experiment (TOML).
pub const EXPERIMENT_KEY: &str = "experiment";

/// How a checkpoint is to be used.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointSettings {
    /// The preprocessing of its states.
    pub preprocessor: Preprocessor,
    /// The fusion its run acted with (softmax where it records none).
    pub fusion: Normalisation,
    /// Where each stream comes from.
    pub provenance: Provenance,
    /// The precision its run trained and acted in (fp32 where it records
    /// none).
    pub precision: Precisions,
    /// What was assumed because the checkpoint does not record it.
    pub assumed: Vec<String>,
}

impl CheckpointSettings {
    /// Reads a checkpoint's metadata. The preprocessing comes from its
    /// `preprocessing` entry, else from its run's experiment, else it is
    /// the paper's (and [`CheckpointSettings::assumed`] says so).
    pub fn of(metadata: &BTreeMap<String, String>) -> Result<CheckpointSettings, String> {
        let experiment = match metadata.get(EXPERIMENT_KEY) {
            Some(t) => Some(
                ExperimentConfig::from_recorded_toml(t)
                    .map_err(|e| format!("metadata entry {EXPERIMENT_KEY}: {e}"))?,
            ),
            None => None,
        };
        let mut assumed: Vec<String> = metadata
            .get(mdqn_model::checkpoint::WEIGHTS_ONLY_KEY)
            .cloned()
            .into_iter()
            .collect();
        let preprocessor = match (metadata.get(PREPROCESSING_KEY), &experiment) {
            (Some(note), _) => Preprocessor::from_note(note)?,
            (None, Some(cfg)) => cfg.preprocessor(),
            (None, None) => {
                let p = Preprocessor::default();
                assumed.push(format!(
                    "the checkpoint records no preprocessing: 16-bit depth mapped over the paper's {}…{} mm",
                    p.depth.near_mm, p.depth.far_mm
                ));
                p
            }
        };
        let fusion = experiment
            .as_ref()
            .map_or(Normalisation::Softmax, ExperimentConfig::fusion);
        let precision = experiment
            .as_ref()
            .map_or(Precisions::default(), ExperimentConfig::precisions);
        Ok(CheckpointSettings {
            preprocessor,
            fusion,
            precision,
            provenance: Provenance::from_metadata(metadata)?,
            assumed,
        })
    }
}
