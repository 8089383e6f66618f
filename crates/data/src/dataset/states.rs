//! The `states` cache: each step's preprocessed state as the replay
//! memory holds it.

use super::*;

impl Dataset {
    /// Stores preprocessed states of steps already recorded (replacing any
    /// of the same preprocessing), as one transaction.
    pub fn add_states(&mut self, states: &[(i64, i64, PreparedState)]) -> Result<(), DataError> {
        use rayon::prelude::*;
        let encoded: Vec<_> = states.par_iter().map(|(_, _, p)| p.encode()).collect();
        let path = self.path.clone();
        let e = |source| DataError::Sqlite {
            path: path.clone(),
            error: source,
        };
        let tx = self.conn.transaction().map_err(e)?;
        for ((episode, step, p), enc) in states.iter().zip(&encoded) {
            let enc: Vec<(&str, &[u8])> = enc.iter().map(|(c, b)| (*c, &b[..])).collect();
            insert_states(&tx, *episode, *step, p.preprocessing, p.side, &enc).map_err(e)?;
        }
        tx.commit().map_err(e)
    }

    /// A step's preprocessed states of `preprocessing`, compressed (empty
    /// when none is stored).
    pub fn load_states(
        &self,
        episode: i64,
        step: i64,
        preprocessing: &str,
    ) -> Result<Vec<EncodedState>, DataError> {
        if !self.has_states {
            return Ok(Vec::new());
        }
        let mut st = self
            .conn
            .prepare_cached(
                "SELECT camera, side, codec, data FROM states WHERE episode = ?1 AND step = ?2 AND preprocessing = ?3 ORDER BY camera DESC",
            )
            .map_err(self.sql_err())?;
        let rows = st
            .query_map(params![episode, step, preprocessing], |r| {
                Ok(EncodedState {
                    camera: r.get(0)?,
                    side: r.get::<_, i64>(1)? as usize,
                    codec: r.get(2)?,
                    data: r.get(3)?,
                    location: format!("episode {episode}, step {step}"),
                })
            })
            .map_err(self.sql_err())?
            .collect::<Result<_, _>>()
            .map_err(self.sql_err())?;
        Ok(rows)
    }

    /// Steps of an episode without a preprocessed state of `preprocessing`.
    pub fn steps_without_states(
        &self,
        episode: i64,
        preprocessing: &str,
    ) -> Result<Vec<i64>, DataError> {
        if !self.has_states {
            return self.steps_of(episode);
        }
        let mut st = self
            .conn
            .prepare(
                "SELECT step FROM steps WHERE episode = ?1 AND step NOT IN (SELECT step FROM states WHERE episode = ?1 AND preprocessing = ?2) ORDER BY step",
            )
            .map_err(self.sql_err())?;
        let rows = st
            .query_map(params![episode, preprocessing], |r| r.get(0))
            .map_err(self.sql_err())?
            .collect::<Result<_, _>>()
            .map_err(self.sql_err())?;
        Ok(rows)
    }

    /// Steps with a stored preprocessed state, and those states' bytes.
    pub fn state_counts(&self) -> Result<(i64, i64), DataError> {
        if !self.has_states {
            return Ok((0, 0));
        }
        self.conn
            .query_row(
                "SELECT COUNT(DISTINCT episode || '/' || step), COALESCE(SUM(LENGTH(data)), 0) FROM states",
                [],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .map_err(self.sql_err())
    }
}

pub(super) fn insert_states(
    tx: &rusqlite::Transaction,
    episode: i64,
    step: i64,
    preprocessing: &str,
    side: usize,
    encoded: &[(&str, &[u8])],
) -> rusqlite::Result<()> {
    let mut ins = tx.prepare_cached(
        "INSERT OR REPLACE INTO states (episode, step, camera, preprocessing, side, codec, data) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
    )?;
    for (cam, data) in encoded {
        ins.execute(params![
            episode,
            step,
            cam,
            preprocessing,
            side as i64,
            STATE_CODEC,
            data
        ])?;
    }
    Ok(())
}
