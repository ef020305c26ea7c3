//! History of the learning curves in SQLite (bundled), so curves survive a dashboard
//! restart. One row per (series, round) sample; at most `retention` rows per series are
//! kept (the oldest go first). Reads downsample in SQL to a bounded number of points.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{Connection, params};
use thiserror::Error;

/// A history database error.
#[derive(Debug, Error)]
#[error("history database: {0}")]
pub struct DbError(#[from] rusqlite::Error);

/// The history store of one run.
pub struct History {
    conn: Mutex<Connection>,
    run: String,
    retention: u64,
}

/// One stored sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Series name, e.g. `reward_window` or `q/3`.
    pub series: String,
    /// Round the value belongs to.
    pub round: u64,
    /// The value.
    pub value: f64,
}

impl History {
    /// Opens (or creates) the database at `path` for run `run`.
    pub fn open(path: &Path, run: &str, retention: u64) -> Result<Self, DbError> {
        let conn = Connection::open(path)?;
        // WAL: readers never block the writer; NORMAL: a crash loses at most the last
        // transaction, never corrupts the file.
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(2))?;
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS points (
                 run TEXT NOT NULL,
                 series TEXT NOT NULL,
                 round INTEGER NOT NULL,
                 value REAL NOT NULL,
                 written REAL NOT NULL DEFAULT (unixepoch('subsec'))
             );
             CREATE INDEX IF NOT EXISTS points_by_series ON points(run, series, round);",
        )?;
        Ok(Self {
            conn: Mutex::new(conn),
            run: run.to_owned(),
            retention: retention.max(1),
        })
    }

    /// Stores `samples` in one transaction.
    pub fn insert(&self, samples: &[Sample]) -> Result<(), DbError> {
        let mut conn = self.conn.lock().expect("db lock");
        let tx = conn.transaction()?;
        {
            let mut stmt = tx.prepare_cached(
                "INSERT INTO points (run, series, round, value) VALUES (?1, ?2, ?3, ?4)",
            )?;
            for s in samples {
                stmt.execute(params![self.run, s.series, s.round as i64, s.value])?;
            }
        }
        tx.commit()?;
        Ok(())
    }

    /// Deletes the oldest rows of every series beyond the retention; returns rows deleted.
    pub fn enforce_retention(&self) -> Result<usize, DbError> {
        let conn = self.conn.lock().expect("db lock");
        let series: Vec<String> = conn
            .prepare("SELECT DISTINCT series FROM points WHERE run = ?1")?
            .query_map([&self.run], |r| r.get(0))?
            .collect::<Result<_, _>>()?;
        let mut deleted = 0;
        for s in series {
            deleted += conn.execute(
                "DELETE FROM points WHERE run = ?1 AND series = ?2 AND rowid NOT IN (
                     SELECT rowid FROM points WHERE run = ?1 AND series = ?2
                     ORDER BY round DESC, rowid DESC LIMIT ?3)",
                params![self.run, s, self.retention as i64],
            )?;
        }
        Ok(deleted)
    }

    /// Rows stored for `series`.
    pub fn count(&self, series: &str) -> Result<u64, DbError> {
        let conn = self.conn.lock().expect("db lock");
        let n: i64 = conn.query_row(
            "SELECT COUNT(*) FROM points WHERE run = ?1 AND series = ?2",
            params![self.run, series],
            |r| r.get(0),
        )?;
        Ok(n as u64)
    }

    /// Lowest and highest round stored for `series`.
    pub fn span(&self, series: &str) -> Result<Option<(u64, u64)>, DbError> {
        let conn = self.conn.lock().expect("db lock");
        let (lo, hi): (Option<i64>, Option<i64>) = conn.query_row(
            "SELECT MIN(round), MAX(round) FROM points WHERE run = ?1 AND series = ?2",
            params![self.run, series],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )?;
        Ok(lo.zip(hi).map(|(a, b)| (a as u64, b as u64)))
    }

    /// `series` between rounds `from` and `to` (inclusive), at most `points` points: the
    /// range is cut into `points` equal buckets and each bucket gives (last round in it,
    /// mean value).
    pub fn query(
        &self,
        series: &str,
        from: u64,
        to: u64,
        points: u64,
    ) -> Result<Vec<(u64, f64)>, DbError> {
        if to < from || points == 0 {
            return Ok(Vec::new());
        }
        let width = to - from + 1;
        let conn = self.conn.lock().expect("db lock");
        let mut stmt = conn.prepare_cached(
            "SELECT (round - ?3) * ?5 / ?6 AS bucket, MAX(round), AVG(value) FROM points
             WHERE run = ?1 AND series = ?2 AND round BETWEEN ?3 AND ?4
             GROUP BY bucket ORDER BY bucket",
        )?;
        let rows = stmt.query_map(
            params![
                self.run,
                series,
                from as i64,
                to as i64,
                points as i64,
                width as i64
            ],
            |r| Ok((r.get::<_, i64>(1)? as u64, r.get::<_, f64>(2)?)),
        )?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(series: &str, round: u64, value: f64) -> Sample {
        Sample {
            series: series.into(),
            round,
            value,
        }
    }

    #[test]
    fn history_survives_reopening_and_downsamples() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.sqlite");
        {
            let h = History::open(&path, "r1", 1000).unwrap();
            let batch: Vec<Sample> = (0..100).map(|r| sample("x", r, r as f64)).collect();
            h.insert(&batch).unwrap();
            h.insert(&[sample("y", 5, 1.5)]).unwrap();
        }
        let h = History::open(&path, "r1", 1000).unwrap();
        assert_eq!(h.count("x").unwrap(), 100);
        assert_eq!(h.span("x").unwrap(), Some((0, 99)));
        // 100 rounds into 10 buckets of 10: the mean of each bucket, its last round.
        let q = h.query("x", 0, 99, 10).unwrap();
        assert_eq!(q.len(), 10);
        assert_eq!(q[0], (9, 4.5));
        assert_eq!(q[9], (99, 94.5));
        // More points asked than stored: every point.
        assert_eq!(h.query("x", 10, 19, 500).unwrap().len(), 10);
        // Another run's history is separate.
        let other = History::open(&path, "r2", 1000).unwrap();
        assert_eq!(other.count("x").unwrap(), 0);
    }

    #[test]
    fn retention_keeps_the_newest_rows() {
        let dir = tempfile::tempdir().unwrap();
        let h = History::open(&dir.path().join("h.sqlite"), "r", 30).unwrap();
        let batch: Vec<Sample> = (0..100).map(|r| sample("x", r, 0.0)).collect();
        h.insert(&batch).unwrap();
        assert_eq!(h.enforce_retention().unwrap(), 70);
        assert_eq!(h.span("x").unwrap(), Some((70, 99)));
    }
}
