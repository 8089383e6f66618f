//! Each episode's figures: tallied while it runs, logged when it ends.

use std::path::PathBuf;

use crate::tensorboard::EventWriter;
use serde::{Deserialize, Serialize};

use super::*;

/// One episode's figures, as logged to `episodes.jsonl`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct EpisodeFigures {
    /// Episode.
    pub episode: u64,
    /// Steps taken.
    pub steps: u64,
    /// Successful handshakes.
    pub successes: u64,
    /// Failed handshakes.
    pub failures: u64,
    /// Sum of learning rewards.
    pub reward: f64,
    /// ε at the episode's end.
    pub epsilon: f64,
    /// Steps per action (wait, look, wave, handshake).
    pub actions: [u64; 4],
    /// Minibatch updates of the training phase.
    pub updates: u64,
    /// Mean |TD error| over the phase, per stream (grey, depth).
    pub td_error: [f64; 2],
    /// Mean of max Q over the phase, per stream.
    pub max_q: [f64; 2],
    /// Seconds of the data-generation phase.
    pub generation_seconds: f64,
    /// Seconds of the training phase.
    pub training_seconds: f64,
    /// Of which computing max Q̂(s′) once per state.
    pub target_seconds: f64,
}

/// The figures of the episode in progress, kept in every checkpoint so that
/// an episode resumed after a stop reports its whole phases, not the part
/// since the resumption.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct Tally {
    /// Seconds of data generation so far.
    pub(super) generation_seconds: f64,
    /// The day's recorded steps whose time `generation_seconds` holds.
    pub(super) generation_steps: u64,
    /// Seconds of training so far (up to the last checkpoint).
    pub(super) training_seconds: f64,
    /// Of which computing max Q̂(s′), once per process that trained.
    pub(super) target_seconds: f64,
    /// Minibatch updates so far.
    pub(super) updates: u64,
    /// Sums of the updates' mean |TD error| and mean max Q, per stream.
    pub(super) td_sum: [f64; 2],
    pub(super) q_sum: [f64; 2],
}

impl Tally {
    /// Counts one minibatch update's statistics (per stream, where trained).
    pub(super) fn add_update(&mut self, stats: &[Option<mdqn_model::dqn::UpdateStats>]) {
        for (i, s) in stats.iter().enumerate() {
            if let Some(s) = s {
                self.td_sum[i] += s.mean_abs_td as f64;
                self.q_sum[i] += s.mean_max_q as f64;
            }
        }
        self.updates += 1;
    }

    /// The mean |TD error| and mean max Q of the updates so far, per stream.
    fn means(&self) -> ([f64; 2], [f64; 2]) {
        let f = self.figures(0);
        (f.td_error, f.max_q)
    }

    /// The training bar's message during replay `r` of `n`.
    pub(super) fn training_message(&self, r: u64, n: u64) -> String {
        let (td, q) = self.means();
        format!(
            "replay {}/{n}  |TD| {:.4}/{:.4}  max Q {:.3}/{:.3}",
            r + 1,
            td[0],
            td[1],
            q[0],
            q[1]
        )
    }

    pub(super) fn figures(&self, episode: u64) -> EpisodeFigures {
        let n = self.updates.max(1) as f64;
        EpisodeFigures {
            episode,
            updates: self.updates,
            td_error: self.td_sum.map(|s| s / n),
            max_q: self.q_sum.map(|s| s / n),
            generation_seconds: self.generation_seconds,
            training_seconds: self.training_seconds,
            target_seconds: self.target_seconds,
            ..Default::default()
        }
    }
}

/// Writes scalars to the event file, if any. A failed write costs the
/// TensorBoard view, not the experiment: it is logged and writing stops.
pub(super) fn log_scalars(events: &mut Option<EventWriter>, step: u64, scalars: &[(&str, f32)]) {
    if let Some(w) = events {
        if let Err(e) = w.scalars(step, scalars) {
            tracing::warn!("{}: {e}; no more TensorBoard events", w.path().display());
            *events = None;
        }
    }
}

impl Run {
    /// Episode `e`'s end, its training done: its figures kept, the position
    /// moved on, its checkpoints, its log line, the hook.
    pub(super) fn end_episode(&mut self, e: u64) -> Result<EpisodeFigures, LearnError> {
        let mut figures = self.tally.figures(e);
        self.fill_episode_counts(&mut figures)?;
        self.tally = Tally::default();
        self.finished = Some(figures.clone());
        self.progress = if e >= self.cfg.experiment.episodes {
            Progress {
                episode: e,
                phase: Phase::Done,
            }
        } else {
            Progress {
                episode: e + 1,
                phase: Phase::Generate,
            }
        };
        self.save(&RunDir::episode_name(e))?;
        self.save(RunDir::latest_name())?;
        self.log_episode(&figures)?;
        if let Some(hook) = &mut self.after_episode {
            hook(&self.dataset, self.progress)?;
        }
        self.log_episode_scalars(&figures);
        Ok(figures)
    }

    pub(super) fn episode_log(&self) -> PathBuf {
        self.dir.join(EPISODE_LOG)
    }

    /// The episodes `episodes.jsonl` has a line for.
    pub(super) fn logged_episodes(&self) -> Result<Vec<u64>, LearnError> {
        let path = self.episode_log();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(LearnError::io(&path)(e)),
        };
        Ok(text
            .lines()
            .filter_map(|l| serde_json::from_str::<EpisodeFigures>(l).ok())
            .map(|f| f.episode)
            .collect())
    }

    /// Appends the episode's line in one write. A last line left without
    /// its newline (a full disk, a kill) is ended where it is whole and
    /// dropped where it was cut short, so that every line is whole.
    pub(super) fn log_episode(&self, figures: &EpisodeFigures) -> Result<(), LearnError> {
        use std::io::{Read, Write};
        let path = self.episode_log();
        let mut line = serde_json::to_string(figures).expect("serialisable");
        line.push('\n');
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(&path)
            .map_err(LearnError::io(&path))?;
        let mut text = Vec::new();
        f.read_to_end(&mut text).map_err(LearnError::io(&path))?;
        if text.last().is_some_and(|&b| b != b'\n') {
            let start = text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            if serde_json::from_slice::<EpisodeFigures>(&text[start..]).is_ok() {
                line.insert(0, '\n');
            } else {
                f.set_len(start as u64).map_err(LearnError::io(&path))?;
            }
        }
        f.write_all(line.as_bytes()).map_err(LearnError::io(&path))
    }

    pub(super) fn fill_episode_counts(&self, f: &mut EpisodeFigures) -> Result<(), LearnError> {
        if let Some(ep) = self
            .dataset
            .episodes()?
            .into_iter()
            .find(|s| s.id == f.episode as i64)
        {
            f.steps = ep.steps as u64;
            f.successes = ep.successes as u64;
            f.failures = ep.failures as u64;
            f.reward = ep.reward_sum;
            f.actions = ep.actions.map(|a| a as u64);
        }
        f.epsilon = self.cfg.epsilon().at(self.model.counters.steps);
        Ok(())
    }

    /// The episode's figures as TensorBoard scalars.
    pub(super) fn log_episode_scalars(&mut self, f: &EpisodeFigures) {
        log_scalars(
            &mut self.events,
            f.episode,
            &[
                ("episode/handshakes_ok", f.successes as f32),
                ("episode/handshakes_failed", f.failures as f32),
                ("episode/reward", f.reward as f32),
                ("episode/epsilon", f.epsilon as f32),
                ("episode/wait", f.actions[0] as f32),
                ("episode/look", f.actions[1] as f32),
                ("episode/wave", f.actions[2] as f32),
                ("episode/handshake", f.actions[3] as f32),
                ("episode/td_error_gray", f.td_error[0] as f32),
                ("episode/td_error_depth", f.td_error[1] as f32),
                ("episode/max_q_gray", f.max_q[0] as f32),
                ("episode/max_q_depth", f.max_q[1] as f32),
                ("episode/generation_seconds", f.generation_seconds as f32),
                ("episode/training_seconds", f.training_seconds as f32),
            ],
        );
    }

    /// The data-generation phase so far as TensorBoard scalars.
    pub(super) fn log_generation_scalars(&mut self, epsilon: f64, (succ, fail): (u64, u64)) {
        log_scalars(
            &mut self.events,
            self.model.counters.steps,
            &[
                ("generation/epsilon", epsilon as f32),
                ("generation/handshakes_ok_today", succ as f32),
                ("generation/handshakes_failed_today", fail as f32),
            ],
        );
    }

    /// The training phase's mean |TD| and max Q so far as TensorBoard
    /// scalars.
    pub(super) fn log_training_scalars(&mut self) {
        let (td, q) = self.tally.means();
        log_scalars(
            &mut self.events,
            self.model.counters.updates,
            &[
                ("training/td_error_gray", td[0] as f32),
                ("training/td_error_depth", td[1] as f32),
                ("training/max_q_gray", q[0] as f32),
                ("training/max_q_depth", q[1] as f32),
            ],
        );
    }
}
