//! Checking a whole dataset.

use super::*;

impl Dataset {
    /// Checks the whole dataset: SQLite's integrity check, every frame blob
    /// decodes to its stated size and hash, every step has 0 or 8 frames per
    /// camera, steps of an episode are numbered 1…n. Returns the problems
    /// found (empty when the dataset is sound).
    pub fn verify(&self) -> Result<Vec<String>, DataError> {
        let mut problems = Vec::new();
        let ic: String = self
            .conn
            .query_row("PRAGMA integrity_check", [], |r| r.get(0))
            .map_err(self.sql_err())?;
        if ic != "ok" {
            problems.push(format!("SQLite integrity check: {ic}"));
        }
        let mut st = self
            .conn
            .prepare("SELECT id, hash, width, height, bits, codec, data FROM frames")
            .map_err(self.sql_err())?;
        let mut rows = st.query([]).map_err(self.sql_err())?;
        while let Some(r) = rows.next().map_err(self.sql_err())? {
            let hash: Vec<u8> = r.get(1).unwrap_or_default();
            let frame = EncodedFrame {
                id: r.get(0).unwrap_or_default(),
                width: r.get::<_, i64>(2).unwrap_or_default() as usize,
                height: r.get::<_, i64>(3).unwrap_or_default() as usize,
                bits: r.get(4).unwrap_or_default(),
                codec: r.get(5).unwrap_or_default(),
                data: r.get(6).unwrap_or_default(),
                location: "stored".into(),
            };
            match frame.decode(&self.path) {
                Err(e) => problems.push(e.cause()),
                Ok(f) if frame_hash(&f)[..] != hash[..] => problems.push(format!(
                    "frame {}: content does not match its hash",
                    frame.id
                )),
                Ok(_) => {}
            }
        }
        let mut st = self
            .conn
            .prepare("SELECT episode, step, camera, COUNT(*) FROM step_frames GROUP BY episode, step, camera HAVING COUNT(*) != 8")
            .map_err(self.sql_err())?;
        let bad = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, i64>(3)?,
                ))
            })
            .map_err(self.sql_err())?;
        for b in bad {
            let (e, s, c, n) = b.map_err(self.sql_err())?;
            problems.push(format!("episode {e} step {s}: {n} {c} frames instead of 8"));
        }
        for ep in self.episodes()? {
            let steps = self.steps_of(ep.id)?;
            if let Some((i, s)) = steps.iter().enumerate().find(|(i, s)| **s != *i as i64 + 1) {
                problems.push(format!(
                    "episode {}: step {} where step {} was expected",
                    ep.id,
                    s,
                    i + 1
                ));
            }
        }
        if self.has_states {
            // Each cached state decodes to eight frames of its side.
            let mut st = self
                .conn
                .prepare("SELECT episode, step, camera, side, codec, data FROM states")
                .map_err(self.sql_err())?;
            let rows = st
                .query_map([], |r| {
                    Ok(EncodedState {
                        location: format!(
                            "episode {}, step {}",
                            r.get::<_, i64>(0)?,
                            r.get::<_, i64>(1)?
                        ),
                        camera: r.get(2)?,
                        side: r.get::<_, i64>(3)? as usize,
                        codec: r.get(4)?,
                        data: r.get(5)?,
                    })
                })
                .map_err(self.sql_err())?;
            for row in rows {
                let state = row.map_err(self.sql_err())?;
                if let Err(err) = state.decode(&self.path, 8) {
                    problems.push(err.cause());
                }
            }
        }
        Ok(problems)
    }
}
