//! Judgements: which actions a judge (the simulator, or a person) found
//! appropriate in a step's state.

use super::*;
use rusqlite::OptionalExtension;

impl Dataset {
    pub(super) fn check_judgement(
        &self,
        episode: i64,
        step: i64,
        j: &Judgement,
    ) -> Result<(), DataError> {
        let problem = if !(1..=15).contains(&j.appropriate) {
            Some(format!(
                "appropriate actions {:#06b}: name one to four of wait, look, wave, handshake",
                j.appropriate
            ))
        } else if j.judge.trim().is_empty() {
            Some("a judgement needs the judge's name".to_string())
        } else {
            None
        };
        match problem {
            Some(p) => Err(DataError::Invalid {
                path: self.path.clone(),
                message: format!("step {episode}/{step}: {p}"),
            }),
            None => Ok(()),
        }
    }

    /// Stores judgements of steps already recorded, as one transaction (all
    /// or none); a judge's new verdict on a step replaces their old one.
    /// Returns how many replaced a different verdict of the same judge.
    pub fn add_judgements(&mut self, judged: &[(i64, i64, Judgement)]) -> Result<usize, DataError> {
        for (episode, step, j) in judged {
            self.check_judgement(*episode, *step, j)?;
        }
        let path = self.path.clone();
        let e = |source| DataError::Sqlite {
            path: path.clone(),
            error: source,
        };
        let tx = self.conn.transaction().map_err(e)?;
        let mut changed = 0;
        for (episode, step, j) in judged {
            let known: bool = tx
                .query_row(
                    "SELECT EXISTS (SELECT 1 FROM steps WHERE episode = ?1 AND step = ?2)",
                    params![episode, step],
                    |r| r.get(0),
                )
                .map_err(e)?;
            if !known {
                return Err(DataError::Invalid {
                    path: path.clone(),
                    message: format!("no step {episode}/{step} to judge; nothing was stored"),
                });
            }
            let before: Option<(i64, String)> = tx
                .query_row(
                    "SELECT appropriate, note FROM judgements WHERE episode = ?1 AND step = ?2 AND judge = ?3",
                    params![episode, step, j.judge],
                    |r| Ok((r.get(0)?, r.get(1)?)),
                )
                .optional()
                .map_err(e)?;
            changed +=
                before.is_some_and(|(a, n)| a != j.appropriate as i64 || n != j.note) as usize;
            insert_judgement(&tx, *episode, *step, j).map_err(e)?;
        }
        tx.commit().map_err(e)?;
        Ok(changed)
    }

    /// Every judgement, by episode, step and judge ([`SIMULATOR_JUDGE`] is
    /// the simulator's ground truth, recorded with each step).
    pub fn judgements(&self) -> Result<Vec<(i64, i64, Judgement)>, DataError> {
        if !self.has_judgements {
            return Ok(Vec::new());
        }
        let mut st = self
            .conn
            .prepare(
                "SELECT episode, step, judge, appropriate, note FROM judgements ORDER BY episode, step, judge",
            )
            .map_err(self.sql_err())?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get(0)?,
                    r.get(1)?,
                    Judgement {
                        judge: r.get(2)?,
                        appropriate: r.get::<_, i64>(3)? as u8,
                        note: r.get(4)?,
                    },
                ))
            })
            .map_err(self.sql_err())?;
        rows.collect::<Result<_, _>>().map_err(self.sql_err())
    }

    /// The handshakes offered from episode `from` on, grouped by what
    /// `judge` said of their states: (its reason, whether it accepted a
    /// handshake there, handshakes offered, handshakes taken), most offered
    /// first. A handshake counts as taken where its learning reward is
    /// positive.
    pub fn handshakes_by_judgement(
        &self,
        judge: &str,
        from: i64,
    ) -> Result<Vec<(String, bool, u64, u64)>, DataError> {
        if !self.has_judgements {
            return Ok(Vec::new());
        }
        let mut st = self
            .conn
            .prepare(
                "SELECT j.note, (j.appropriate & 8) != 0 AS ok, COUNT(*) AS n, SUM(s.reward > 0) \
                 FROM steps s JOIN judgements j ON j.episode = s.episode AND j.step = s.step \
                 WHERE j.judge = ?1 AND s.episode >= ?2 AND s.action = 3 \
                 GROUP BY j.note, ok ORDER BY n DESC, j.note",
            )
            .map_err(self.sql_err())?;
        let rows = st
            .query_map(rusqlite::params![judge, from], |r| {
                Ok((
                    r.get(0)?,
                    r.get::<_, bool>(1)?,
                    r.get::<_, i64>(2)? as u64,
                    r.get::<_, i64>(3)? as u64,
                ))
            })
            .map_err(self.sql_err())?;
        rows.collect::<Result<_, _>>().map_err(self.sql_err())
    }
}

pub(super) fn insert_judgement(
    tx: &rusqlite::Transaction,
    episode: i64,
    step: i64,
    j: &Judgement,
) -> rusqlite::Result<()> {
    tx.prepare_cached(
        "INSERT OR REPLACE INTO judgements (episode, step, judge, appropriate, note) VALUES (?1, ?2, ?3, ?4, ?5)",
    )?
    .execute(params![episode, step, j.judge, j.appropriate as i64, j.note])?;
    Ok(())
}
