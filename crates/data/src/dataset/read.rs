//! Reading recorded days, steps and frames back.

use super::*;

impl Dataset {
    /// The episodes that hold recorded steps, in order.
    pub fn episodes_with_steps(&self) -> Result<Vec<u64>, DataError> {
        Ok(self
            .episodes()?
            .iter()
            .filter(|e| e.steps > 0)
            .map(|e| e.id as u64)
            .collect())
    }

    /// Episodes with their counts, in order.
    pub fn episodes(&self) -> Result<Vec<EpisodeSummary>, DataError> {
        let mut st = self
            .conn
            .prepare("SELECT id, started_at, place, environment, scenario, seed, reward_rule, notes FROM episodes ORDER BY id")
            .map_err(self.sql_err())?;
        let metas: Vec<(i64, EpisodeMeta)> = st
            .query_map([], |r| {
                Ok((
                    r.get(0)?,
                    EpisodeMeta {
                        started_at: r.get(1)?,
                        place: r.get(2)?,
                        environment: r.get(3)?,
                        scenario: r.get(4)?,
                        seed: r.get(5)?,
                        reward_rule: r.get(6)?,
                        notes: r.get(7)?,
                    },
                ))
            })
            .map_err(self.sql_err())?
            .collect::<Result<_, _>>()
            .map_err(self.sql_err())?;
        let mut out = Vec::new();
        for (id, meta) in metas {
            let mut s = EpisodeSummary {
                id,
                meta,
                steps: 0,
                actions: [0; 4],
                successes: 0,
                failures: 0,
                suspect: 0,
                reward_sum: 0.0,
            };
            let mut q = self
                .conn
                .prepare_cached("SELECT action, COUNT(*), SUM(action = 3 AND reward > 0), SUM(action = 3 AND raw_reward < 0), TOTAL(reward), SUM(action != 3 AND raw_reward != 0) FROM steps WHERE episode = ?1 GROUP BY action")
                .map_err(self.sql_err())?;
            let rows = q
                .query_map([id], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, f64>(4)?,
                        r.get::<_, i64>(5)?,
                    ))
                })
                .map_err(self.sql_err())?;
            for row in rows {
                let (a, n, succ, fail, sum, odd) = row.map_err(self.sql_err())?;
                s.suspect += odd;
                s.steps += n;
                s.actions[a as usize] += n;
                s.successes += succ;
                s.failures += fail;
                s.reward_sum += sum;
            }
            out.push(s);
        }
        Ok(out)
    }

    /// The step numbers of an episode, in order.
    pub fn steps_of(&self, episode: i64) -> Result<Vec<i64>, DataError> {
        let mut st = self
            .conn
            .prepare_cached("SELECT step FROM steps WHERE episode = ?1 ORDER BY step")
            .map_err(self.sql_err())?;
        let v = st
            .query_map([episode], |r| r.get(0))
            .map_err(self.sql_err())?
            .collect::<Result<_, _>>()
            .map_err(self.sql_err())?;
        Ok(v)
    }

    /// The last step number of an episode, if it has any.
    pub fn last_step(&self, episode: i64) -> Result<Option<i64>, DataError> {
        self.conn
            .query_row(
                "SELECT MAX(step) FROM steps WHERE episode = ?1",
                [episode],
                |r| r.get(0),
            )
            .optional()
            .map(Option::flatten)
            .map_err(self.sql_err())
    }

    /// Reads one step back, frames decoded.
    pub fn load_step(&self, episode: i64, step: i64) -> Result<StepRecord, DataError> {
        let mut rec = self.step_row(episode, step)?;
        for (cam, out) in [("gray", &mut rec.gray), ("depth", &mut rec.depth)] {
            *out = self.load_frames(episode, step, cam)?;
        }
        Ok(rec)
    }

    pub(super) fn step_row(&self, episode: i64, step: i64) -> Result<StepRecord, DataError> {
        let parse = |s: Option<String>| -> Option<Vec<f32>> {
            s.and_then(|s| serde_json::from_str(&s).ok())
        };
        let mut st = self
            .conn
            .prepare_cached("SELECT action, raw_reward, reward, terminal, started_at, ended_at, epsilon, greedy, q_gray, q_depth, q_fused FROM steps WHERE episode = ?1 AND step = ?2")
            .map_err(self.sql_err())?;
        let rec = st
            .query_row([episode, step], |r| {
                let fused: Option<String> = r.get(10)?;
                let decision = match fused {
                    Some(f) => Some(DecisionRecord {
                        q_gray: parse(r.get(8)?),
                        q_depth: parse(r.get(9)?),
                        q_fused: serde_json::from_str(&f).unwrap_or_default(),
                        epsilon: r.get::<_, Option<f64>>(6)?.unwrap_or(f64::NAN),
                        greedy: r.get::<_, Option<bool>>(7)?.unwrap_or(false),
                    }),
                    None => None,
                };
                Ok(StepRecord {
                    episode,
                    step,
                    gray: Vec::new(),
                    depth: Vec::new(),
                    action: r.get(0)?,
                    raw_reward: r.get(1)?,
                    reward: r.get(2)?,
                    terminal: r.get(3)?,
                    started_at: r.get(4)?,
                    ended_at: r.get(5)?,
                    decision,
                })
            })
            .map_err(self.sql_err())?;
        Ok(rec)
    }

    /// The decoded frames of one camera of a step, in order (empty if none).
    pub fn load_frames(
        &self,
        episode: i64,
        step: i64,
        camera: &str,
    ) -> Result<Vec<Frame>, DataError> {
        self.load_encoded(episode, step, camera)?
            .iter()
            .map(|e| e.decode(&self.path))
            .collect()
    }

    /// The stored (compressed) frames of one camera of a step, in order.
    pub fn load_encoded(
        &self,
        episode: i64,
        step: i64,
        camera: &str,
    ) -> Result<Vec<EncodedFrame>, DataError> {
        let mut st = self
            .conn
            .prepare_cached(
                "SELECT f.id, f.width, f.height, f.bits, f.codec, f.data FROM step_frames s JOIN frames f ON f.id = s.frame WHERE s.episode = ?1 AND s.step = ?2 AND s.camera = ?3 ORDER BY s.i",
            )
            .map_err(self.sql_err())?;
        let rows = st
            .query_map(params![episode, step, camera], |r| {
                Ok(EncodedFrame {
                    id: r.get(0)?,
                    width: r.get::<_, i64>(1)? as usize,
                    height: r.get::<_, i64>(2)? as usize,
                    bits: r.get(3)?,
                    codec: r.get(4)?,
                    data: r.get(5)?,
                    location: format!("episode {episode}, step {step}, {camera}"),
                })
            })
            .map_err(self.sql_err())?
            .collect::<Result<_, _>>()
            .map_err(self.sql_err())?;
        Ok(rows)
    }

    /// A step without its frames (fast), for callers that decode the frames
    /// themselves (in parallel) from [`Dataset::load_encoded`].
    pub fn load_step_logs(&self, episode: i64, step: i64) -> Result<StepRecord, DataError> {
        self.step_row(episode, step)
    }

    /// Counts: (distinct frames, their compressed bytes, frame references).
    pub fn frame_counts(&self) -> Result<(i64, i64, i64), DataError> {
        let (n, bytes): (i64, i64) = self
            .conn
            .query_row(
                "SELECT COUNT(*), COALESCE(SUM(LENGTH(data)), 0) FROM frames",
                [],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .map_err(self.sql_err())?;
        let refs: i64 = self
            .conn
            .query_row("SELECT COUNT(*) FROM step_frames", [], |r| r.get(0))
            .map_err(self.sql_err())?;
        Ok((n, bytes, refs))
    }
}
