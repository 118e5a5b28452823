//! The run store: one SQLite file (`DATA/runs.sqlite`, WAL mode) with the runs, their metric
//! events and the sweeps they belong to. Checkpoints and reports are files under `DATA/runs/ID/` (written by the run threads).
//!
//! Two connections: one for writes (run threads and the manager, serialized by its mutex) and one
//! for reads, so queries from HTTP and gRPC handlers never wait behind a write transaction (WAL
//! lets a reader see the last committed state while a writer works).

use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;
use gyro_learner::train::MetricEvent;
use rusqlite::{params, Connection, OptionalExtension, Row};
use serde::Serialize;

use gyro_learner::run::Execution;

use super::spec::RunSpec;

/// Schema version in `PRAGMA user_version`. 2: sweeps, and the runs' sweep, index, external
/// flag and worker (a version-1 file is migrated when opened).
const SCHEMA_VERSION: i64 = 2;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS runs (
    n INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    spec TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'finished', 'failed', 'stopped')),
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL,
    error TEXT,
    total_steps INTEGER NOT NULL,
    step INTEGER NOT NULL DEFAULT 0,
    last_seq INTEGER NOT NULL DEFAULT 0,
    resumes INTEGER NOT NULL DEFAULT 0,
    final_success_rate REAL
);
CREATE TABLE IF NOT EXISTS metrics (
    run_id TEXT NOT NULL REFERENCES runs(id),
    seq INTEGER NOT NULL,
    key TEXT NOT NULL,
    value REAL,
    step INTEGER NOT NULL,
    time REAL NOT NULL,
    PRIMARY KEY (run_id, seq)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS metrics_by_key ON metrics (run_id, key, seq);
CREATE TABLE IF NOT EXISTS sweeps (
    n INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    execution TEXT NOT NULL CHECK (execution IN ('local', 'external')),
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL,
    stop_requested INTEGER NOT NULL DEFAULT 0
);
";

/// Columns version 2 added to `runs` (added to a version-1 file by `ALTER TABLE`).
const RUN_COLUMNS_V2: [(&str, &str); 4] = [
    ("sweep_id", "TEXT REFERENCES sweeps(id)"),
    ("sweep_index", "INTEGER"),
    ("external", "INTEGER NOT NULL DEFAULT 0"),
    ("worker", "TEXT"),
];

/// A run's status, as stored (`queued`, `running`, `finished`, `failed`, `stopped`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Queued,
    Running,
    Finished,
    Failed,
    Stopped,
}

impl Status {
    pub const ALL: [Status; 5] = [
        Status::Queued,
        Status::Running,
        Status::Finished,
        Status::Failed,
        Status::Stopped,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Finished => "finished",
            Status::Failed => "failed",
            Status::Stopped => "stopped",
        }
    }

    fn parse(s: &str) -> Option<Status> {
        Status::ALL.into_iter().find(|x| x.as_str() == s)
    }

    /// Finished, failed or stopped: nothing more happens to the run.
    pub fn is_terminal(self) -> bool {
        matches!(self, Status::Finished | Status::Failed | Status::Stopped)
    }
}

/// One run as stored.
#[derive(Clone, Debug, Serialize)]
pub struct RunRow {
    pub id: String,
    pub spec: RunSpec,
    pub status: Status,
    pub created_unix_ms: i64,
    pub updated_unix_ms: i64,
    pub error: Option<String>,
    pub step: u64,
    pub total_steps: u64,
    pub last_seq: u64,
    pub resumes: u32,
    pub final_success_rate: Option<f64>,
    /// The sweep the run belongs to, and its index there.
    pub sweep: Option<SweepTag>,
    /// Trained by a worker of an external sweep (never scheduled here).
    pub external: bool,
    pub worker: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SweepTag {
    pub id: String,
    pub index: u32,
}

/// One stored sweep.
#[derive(Clone, Debug, Serialize)]
pub struct SweepRow {
    pub id: String,
    pub name: String,
    /// The sweep spec (JSON text, as parsed: the fields given, defaults left out).
    pub spec: String,
    pub execution: Execution,
    pub created_unix_ms: i64,
    pub updated_unix_ms: i64,
    pub stop_requested: bool,
}

/// One stored metric event (`value` is `None` for NaN, which SQLite stores as NULL).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StoredEvent {
    pub seq: u64,
    pub key: String,
    pub value: Option<f64>,
    pub step: u64,
    pub time: f64,
}

pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

pub struct Store {
    write: Mutex<Connection>,
    read: Mutex<Connection>,
}

fn lock(m: &Mutex<Connection>) -> MutexGuard<'_, Connection> {
    // A panic while holding the lock leaves SQLite consistent (transactions roll back on drop).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

const RUN_COLUMNS: &str = "id, spec, status, created_ms, updated_ms, error, step, total_steps, \
                           last_seq, resumes, final_success_rate, sweep_id, sweep_index, \
                           external, worker";

const SWEEP_COLUMNS: &str = "id, name, spec, execution, created_ms, updated_ms, stop_requested";

fn run_row(row: &Row<'_>) -> rusqlite::Result<RunRow> {
    let spec: String = row.get(1)?;
    let status: String = row.get(2)?;
    let bad = |i: usize, what: String| {
        rusqlite::Error::FromSqlConversionFailure(i, rusqlite::types::Type::Text, what.into())
    };
    Ok(RunRow {
        id: row.get(0)?,
        spec: serde_json::from_str(&spec).map_err(|e| bad(1, format!("spec: {e}")))?,
        status: Status::parse(&status).ok_or_else(|| bad(2, format!("status `{status}`")))?,
        created_unix_ms: row.get(3)?,
        updated_unix_ms: row.get(4)?,
        error: row.get(5)?,
        step: row.get::<_, i64>(6)? as u64,
        total_steps: row.get::<_, i64>(7)? as u64,
        last_seq: row.get::<_, i64>(8)? as u64,
        resumes: row.get::<_, i64>(9)? as u32,
        final_success_rate: row.get(10)?,
        sweep: row
            .get::<_, Option<String>>(11)?
            .map(|id| -> rusqlite::Result<SweepTag> {
                Ok(SweepTag {
                    id,
                    index: row.get::<_, Option<i64>>(12)?.unwrap_or(0) as u32,
                })
            })
            .transpose()?,
        external: row.get::<_, i64>(13)? != 0,
        worker: row.get(14)?,
    })
}

/// The run `id` as stored (after a write, on the writing connection).
fn run_by_id(conn: &Connection, id: &str) -> rusqlite::Result<RunRow> {
    conn.query_row(
        &format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = ?1"),
        [id],
        run_row,
    )
}

fn sweep_row(row: &Row<'_>) -> rusqlite::Result<SweepRow> {
    let execution: String = row.get(3)?;
    Ok(SweepRow {
        id: row.get(0)?,
        name: row.get(1)?,
        spec: row.get(2)?,
        execution: if execution == "external" {
            Execution::External
        } else {
            Execution::Local
        },
        created_unix_ms: row.get(4)?,
        updated_unix_ms: row.get(5)?,
        stop_requested: row.get::<_, i64>(6)? != 0,
    })
}

fn event_row(row: &Row<'_>) -> rusqlite::Result<StoredEvent> {
    Ok(StoredEvent {
        seq: row.get::<_, i64>(0)? as u64,
        key: row.get(1)?,
        value: row.get(2)?,
        step: row.get::<_, i64>(3)? as u64,
        time: row.get(4)?,
    })
}

fn open_connection(path: &Path) -> anyhow::Result<Connection> {
    let conn = Connection::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    conn.busy_timeout(std::time::Duration::from_secs(10))?;
    let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
    anyhow::ensure!(
        mode.eq_ignore_ascii_case("wal"),
        "{}: cannot use WAL mode (got {mode})",
        path.display()
    );
    conn.execute_batch("PRAGMA synchronous = NORMAL; PRAGMA foreign_keys = ON;")?;
    Ok(conn)
}

impl Store {
    /// Opens (creating if needed) the store at `path`.
    pub fn open(path: &Path) -> anyhow::Result<Store> {
        let write = open_connection(path)?;
        let version: i64 = write.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        anyhow::ensure!(
            version <= SCHEMA_VERSION,
            "{} was written by a newer gyro-server (schema {version}, this one knows {SCHEMA_VERSION})",
            path.display()
        );
        write
            .execute_batch(SCHEMA)
            .with_context(|| format!("cannot create the tables in {}", path.display()))?;
        let have: Vec<String> = write
            .prepare("SELECT name FROM pragma_table_info('runs')")?
            .query_map([], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        for (column, decl) in RUN_COLUMNS_V2 {
            if !have.iter().any(|c| c == column) {
                write
                    .execute_batch(&format!("ALTER TABLE runs ADD COLUMN {column} {decl}"))
                    .with_context(|| format!("cannot migrate {} to schema 2", path.display()))?;
            }
        }
        write.execute_batch(
            "CREATE INDEX IF NOT EXISTS runs_by_sweep ON runs (sweep_id, sweep_index)",
        )?;
        write.execute_batch(&format!("PRAGMA user_version = {SCHEMA_VERSION}"))?;
        let read = open_connection(path)?;
        Ok(Store {
            write: Mutex::new(write),
            read: Mutex::new(read),
        })
    }

    /// Creates a run `run-N` (N one more than the largest so far) with the given status.
    pub fn create_run(
        &self,
        spec: &RunSpec,
        status: Status,
        total_steps: u64,
    ) -> anyhow::Result<RunRow> {
        let spec_json = serde_json::to_string(spec)?;
        let mut conn = lock(&self.write);
        let tx = conn.transaction()?;
        let n: i64 = tx.query_row("SELECT COALESCE(MAX(n), 0) + 1 FROM runs", [], |r| r.get(0))?;
        let id = format!("run-{n}");
        let now = now_ms();
        tx.execute(
            "INSERT INTO runs (n, id, spec, status, created_ms, updated_ms, total_steps) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?5, ?6)",
            params![n, id, spec_json, status.as_str(), now, total_steps as i64],
        )?;
        let row = run_by_id(&tx, &id)?;
        tx.commit()?;
        Ok(row)
    }

    /// Creates a sweep `sweep-N` and its runs (queued; `external` ones are never scheduled
    /// here), in one transaction: all of them or none.
    pub fn create_sweep(
        &self,
        name: &str,
        spec_text: &str,
        execution: Execution,
        runs: &[(RunSpec, u64)],
    ) -> anyhow::Result<(SweepRow, Vec<RunRow>)> {
        let mut conn = lock(&self.write);
        let tx = conn.transaction()?;
        let n: i64 = tx.query_row("SELECT COALESCE(MAX(n), 0) + 1 FROM sweeps", [], |r| {
            r.get(0)
        })?;
        let id = format!("sweep-{n}");
        let now = now_ms();
        tx.execute(
            "INSERT INTO sweeps (n, id, name, spec, execution, created_ms, updated_ms) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?6)",
            params![n, id, name, spec_text, execution.as_str(), now],
        )?;
        let external = execution == Execution::External;
        let mut run_n: i64 =
            tx.query_row("SELECT COALESCE(MAX(n), 0) FROM runs", [], |r| r.get(0))?;
        let mut rows = Vec::with_capacity(runs.len());
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO runs (n, id, spec, status, created_ms, updated_ms, total_steps, \
                 sweep_id, sweep_index, external) VALUES (?1, ?2, ?3, 'queued', ?4, ?4, ?5, ?6, ?7, ?8)",
            )?;
            let mut select =
                tx.prepare_cached(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE n = ?1"))?;
            for (index, (spec, total_steps)) in runs.iter().enumerate() {
                run_n += 1;
                insert.execute(params![
                    run_n,
                    format!("run-{run_n}"),
                    serde_json::to_string(spec)?,
                    now,
                    *total_steps as i64,
                    id,
                    index as i64,
                    external as i64
                ])?;
                rows.push(select.query_row([run_n], run_row)?);
            }
        }
        let sweep = tx.query_row(
            &format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = ?1"),
            [&id],
            sweep_row,
        )?;
        tx.commit()?;
        Ok((sweep, rows))
    }

    pub fn get_sweep(&self, id: &str) -> anyhow::Result<Option<SweepRow>> {
        let conn = lock(&self.read);
        Ok(conn
            .query_row(
                &format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = ?1"),
                [id],
                sweep_row,
            )
            .optional()?)
    }

    /// Every sweep, newest first.
    pub fn list_sweeps(&self) -> anyhow::Result<Vec<SweepRow>> {
        let conn = lock(&self.read);
        let mut stmt = conn.prepare(&format!(
            "SELECT {SWEEP_COLUMNS} FROM sweeps ORDER BY n DESC"
        ))?;
        let rows = stmt.query_map([], sweep_row)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// The runs of a sweep, by index.
    pub fn sweep_runs(&self, id: &str) -> anyhow::Result<Vec<RunRow>> {
        let conn = lock(&self.read);
        let mut stmt = conn.prepare_cached(&format!(
            "SELECT {RUN_COLUMNS} FROM runs WHERE sweep_id = ?1 ORDER BY sweep_index"
        ))?;
        let rows = stmt.query_map([id], run_row)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Run `index` of a sweep.
    pub fn sweep_run(&self, id: &str, index: u32) -> anyhow::Result<Option<RunRow>> {
        let conn = lock(&self.read);
        Ok(conn
            .query_row(
                &format!("SELECT {RUN_COLUMNS} FROM runs WHERE sweep_id = ?1 AND sweep_index = ?2"),
                params![id, index as i64],
                run_row,
            )
            .optional()?)
    }

    pub fn set_sweep_stop_requested(&self, id: &str) -> anyhow::Result<()> {
        lock(&self.write).execute(
            "UPDATE sweeps SET stop_requested = 1, updated_ms = ?2 WHERE id = ?1",
            params![id, now_ms()],
        )?;
        Ok(())
    }

    /// Marks an external run as claimed by `worker` (running); returns it.
    pub fn claim(&self, id: &str, worker: &str) -> anyhow::Result<RunRow> {
        let conn = lock(&self.write);
        conn.execute(
            "UPDATE runs SET status = 'running', worker = ?2, error = NULL, updated_ms = ?3, \
             resumes = resumes + (CASE WHEN status = 'running' OR worker IS NOT NULL THEN 1 ELSE 0 END) \
             WHERE id = ?1",
            params![id, worker, now_ms()],
        )?;
        Ok(run_by_id(&conn, id)?)
    }

    pub fn get(&self, id: &str) -> anyhow::Result<Option<RunRow>> {
        let conn = lock(&self.read);
        Ok(conn
            .query_row(
                &format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = ?1"),
                [id],
                run_row,
            )
            .optional()?)
    }

    /// Every run, newest first.
    pub fn list(&self) -> anyhow::Result<Vec<RunRow>> {
        let conn = lock(&self.read);
        let mut stmt = conn.prepare(&format!("SELECT {RUN_COLUMNS} FROM runs ORDER BY n DESC"))?;
        let rows = stmt.query_map([], run_row)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Ids of the runs with `status` that this server trains (not those of external sweeps),
    /// oldest first.
    pub fn ids_with_status(&self, status: Status) -> anyhow::Result<Vec<String>> {
        let conn = lock(&self.read);
        let mut stmt =
            conn.prepare("SELECT id FROM runs WHERE status = ?1 AND external = 0 ORDER BY n")?;
        let rows = stmt.query_map([status.as_str()], |r| r.get(0))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Sets the status (and error, cleared when `None`); returns the updated run.
    pub fn set_status(
        &self,
        id: &str,
        status: Status,
        error: Option<&str>,
    ) -> anyhow::Result<RunRow> {
        let conn = lock(&self.write);
        conn.execute(
            "UPDATE runs SET status = ?2, error = ?3, updated_ms = ?4 WHERE id = ?1",
            params![id, status.as_str(), error, now_ms()],
        )?;
        Ok(run_by_id(&conn, id)?)
    }

    pub fn set_final_success_rate(&self, id: &str, rate: f64) -> anyhow::Result<()> {
        lock(&self.write).execute(
            "UPDATE runs SET final_success_rate = ?2 WHERE id = ?1",
            params![id, rate],
        )?;
        Ok(())
    }

    pub fn add_resume(&self, id: &str) -> anyhow::Result<()> {
        lock(&self.write).execute("UPDATE runs SET resumes = resumes + 1 WHERE id = ?1", [id])?;
        Ok(())
    }

    /// Appends events with the run's next sequence numbers, in one transaction.
    pub fn append_events(
        &self,
        id: &str,
        events: &[MetricEvent],
    ) -> anyhow::Result<Vec<StoredEvent>> {
        let mut conn = lock(&self.write);
        let tx = conn.transaction()?;
        let mut seq: i64 = tx.query_row("SELECT last_seq FROM runs WHERE id = ?1", [id], |r| {
            r.get(0)
        })?;
        let mut stored = Vec::with_capacity(events.len());
        let mut max_step = 0u64;
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO metrics (run_id, seq, key, value, step, time) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            )?;
            for e in events {
                seq += 1;
                let value = e.value.is_finite().then_some(e.value);
                insert.execute(params![id, seq, e.key, value, e.step as i64, e.time])?;
                max_step = max_step.max(e.step);
                stored.push(StoredEvent {
                    seq: seq as u64,
                    key: e.key.clone(),
                    value,
                    step: e.step,
                    time: e.time,
                });
            }
        }
        tx.execute(
            "UPDATE runs SET last_seq = ?2, step = MAX(step, ?3) WHERE id = ?1",
            params![id, seq, max_step as i64],
        )?;
        tx.commit()?;
        Ok(stored)
    }

    /// Deletes the events measured after update `step` (before a resume from that step's
    /// checkpoint re-measures them), or every event when `step` is `None` (no checkpoint: the
    /// run starts over, pretraining events at step 0 included). Sequence numbers are not reused.
    /// Returns how many events went.
    pub fn truncate_after_step(&self, id: &str, step: Option<u64>) -> anyhow::Result<usize> {
        let keep = step.map_or(-1, |s| s as i64);
        let mut conn = lock(&self.write);
        let tx = conn.transaction()?;
        let n = tx.execute(
            "DELETE FROM metrics WHERE run_id = ?1 AND step > ?2",
            params![id, keep],
        )?;
        tx.execute(
            "UPDATE runs SET step = MIN(step, ?2) WHERE id = ?1",
            params![id, keep.max(0)],
        )?;
        tx.commit()?;
        Ok(n)
    }

    /// Up to `limit` events with seq > `after`, in order, optionally only some keys.
    pub fn events(
        &self,
        id: &str,
        after: u64,
        keys: &[String],
        limit: usize,
    ) -> anyhow::Result<Vec<StoredEvent>> {
        let conn = lock(&self.read);
        let limit = limit.min(i64::MAX as usize) as i64;
        let after = after.min(i64::MAX as u64) as i64;
        if keys.is_empty() {
            let mut stmt = conn.prepare_cached(
                "SELECT seq, key, value, step, time FROM metrics WHERE run_id = ?1 AND seq > ?2 \
                 ORDER BY seq LIMIT ?3",
            )?;
            let rows = stmt.query_map(params![id, after, limit], event_row)?;
            return Ok(rows.collect::<rusqlite::Result<_>>()?);
        }
        let keys_json = serde_json::to_string(keys)?;
        let mut stmt = conn.prepare_cached(
            "SELECT seq, key, value, step, time FROM metrics WHERE run_id = ?1 AND seq > ?2 \
             AND key IN (SELECT value FROM json_each(?4)) ORDER BY seq LIMIT ?3",
        )?;
        let rows = stmt.query_map(params![id, after, limit, keys_json], event_row)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// The `eval/…` events of a run's newest evaluation (the step of its newest
    /// `eval/success_rate`), in order; none before its first evaluation.
    pub fn latest_eval(&self, id: &str) -> anyhow::Result<Vec<StoredEvent>> {
        let conn = lock(&self.read);
        let mut stmt = conn.prepare_cached(
            "SELECT seq, key, value, step, time FROM metrics WHERE run_id = ?1 \
             AND key LIKE 'eval/%' AND step = (SELECT step FROM metrics WHERE run_id = ?1 \
             AND key = 'eval/success_rate' ORDER BY seq DESC LIMIT 1) ORDER BY seq",
        )?;
        let rows = stmt.query_map(params![id], event_row)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// The newest value of every (run, key): `(run id, key, value)`.
    pub fn latest_values(&self) -> anyhow::Result<Vec<(String, String, Option<f64>)>> {
        let conn = lock(&self.read);
        // SQLite takes the bare columns of an aggregate query from the row holding the MAX.
        let mut stmt = conn.prepare_cached(
            "SELECT run_id, key, value, MAX(seq) FROM metrics GROUP BY run_id, key ORDER BY run_id, key",
        )?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(key: &str, value: f64, step: u64) -> MetricEvent {
        MetricEvent {
            key: key.into(),
            value,
            step,
            time: step as f64 / 10.0,
        }
    }

    #[test]
    fn runs_and_events_survive_reopening_and_truncation_keeps_sequence_numbers() {
        let dir = std::env::temp_dir().join(format!("gyro-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("runs.sqlite");
        let _ = std::fs::remove_file(&path);
        let spec = RunSpec {
            algo: "bc".into(),
            ..RunSpec::default()
        };
        {
            let store = Store::open(&path).unwrap();
            let a = store.create_run(&spec, Status::Queued, 40).unwrap();
            let b = store.create_run(&spec, Status::Queued, 40).unwrap();
            assert_eq!((a.id.as_str(), b.id.as_str()), ("run-1", "run-2"));
            let s = store
                .append_events(
                    "run-1",
                    &[
                        event("a", 1.0, 10),
                        event("b", f64::NAN, 10),
                        event("a", 2.0, 20),
                    ],
                )
                .unwrap();
            assert_eq!(s.iter().map(|e| e.seq).collect::<Vec<_>>(), [1, 2, 3]);
            assert_eq!(s[1].value, None);
            store.set_status("run-1", Status::Running, None).unwrap();
        }
        let store = Store::open(&path).unwrap();
        let journal: String = lock(&store.read)
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .unwrap();
        assert_eq!(journal, "wal");
        let run = store.get("run-1").unwrap().unwrap();
        assert_eq!(
            (run.status, run.step, run.last_seq),
            (Status::Running, 20, 3)
        );
        assert_eq!(store.ids_with_status(Status::Running).unwrap(), ["run-1"]);
        assert_eq!(store.list().unwrap()[0].id, "run-2");
        assert_eq!(store.truncate_after_step("run-1", Some(10)).unwrap(), 1);
        let more = store
            .append_events("run-1", &[event("a", 3.0, 20)])
            .unwrap();
        assert_eq!(more[0].seq, 4, "sequence numbers never repeat");
        let a = store.events("run-1", 0, &["a".into()], 100).unwrap();
        assert_eq!(
            a.iter().map(|e| (e.seq, e.step)).collect::<Vec<_>>(),
            [(1, 10), (4, 20)]
        );
        assert_eq!(store.events("run-1", 2, &[], 100).unwrap().len(), 1);
        let latest = store.latest_values().unwrap();
        assert!(latest.contains(&("run-1".into(), "a".into(), Some(3.0))));
        assert!(store.get("run-9").unwrap().is_none());
        store.append_events("run-2", &[event("p", 1.0, 0)]).unwrap();
        assert_eq!(store.truncate_after_step("run-2", None).unwrap(), 1);
        assert_eq!(
            store.append_events("run-2", &[event("p", 1.0, 0)]).unwrap()[0].seq,
            2
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
