//! Sweeps in the learner service: StartSweep / GetSweep / ListSweeps / StopSweep, and the three
//! calls by which workers of an `external` sweep report the runs they train elsewhere
//! (ClaimSweepRun, ReportMetrics, FinishSweepRun).
//!
//! A sweep is a row in the store and its runs are ordinary runs tagged with it: a `local` sweep's
//! runs are queued like any run (the scheduler trains them, a restart resumes them); an
//! `external` sweep's runs are never scheduled here — a worker claims run I, its events are stored
//! and published as if the run trained here (watchers, the dashboard, `/metrics`), and its final
//! report lands in `DATA/runs/ID/report.json` like a local run's. A sweep's status is derived from
//! its runs' statuses whenever it is read, so it cannot disagree with them.
//!
//! The comparison of a sweep's runs is [`gyro_learner::compare`], the library `gyro-server
//! compare` prints: the same digits from the same runs.

use std::sync::atomic::Ordering;

use gyro_learner::compare::{self, Comparison, RunResult};
use gyro_learner::run::{Execution, RunSpec, SweepSpec};
use gyro_learner::train::MetricEvent;
use gyro_sim::EvalReport;
use serde::Serialize;

use super::error::ApiError;
use super::manager::{lock, numbered_id, Manager};
use super::spec;
use super::store::{RunRow, Status, SweepRow};
use super::views::{Notice, RunView};

/// How many runs of a sweep are in each status.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SweepCounts {
    pub queued: u32,
    pub running: u32,
    pub finished: u32,
    pub failed: u32,
    pub stopped: u32,
}

/// A sweep as both APIs show it.
#[derive(Clone, Debug, Serialize)]
pub struct SweepView {
    pub id: String,
    pub name: String,
    /// `queued`, `running`, `finished` or `stopped` (see [`SweepView::status_of`]).
    pub status: &'static str,
    pub spec: serde_json::Value,
    pub execution: Execution,
    pub created_unix_ms: i64,
    pub updated_unix_ms: i64,
    pub total_runs: u32,
    pub counts: SweepCounts,
    pub stop_requested: bool,
    /// Every run, by index (GetSweep, StartSweep, StopSweep; not ListSweeps).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub runs: Option<Vec<RunView>>,
    /// The comparison of the runs so far (GetSweep only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub comparison: Option<Comparison>,
}

impl SweepView {
    /// Queued: no run has started; running: some run has not ended; stopped: every run ended and
    /// the sweep (or one of its runs) was stopped; finished: every run ended otherwise.
    fn status_of(counts: &SweepCounts, total: u32, stop_requested: bool) -> &'static str {
        if counts.queued == total {
            "queued"
        } else if counts.queued + counts.running > 0 {
            "running"
        } else if stop_requested || counts.stopped > 0 {
            "stopped"
        } else {
            "finished"
        }
    }

    fn new(row: SweepRow, runs: &[RunRow]) -> SweepView {
        let mut counts = SweepCounts::default();
        let mut updated = row.updated_unix_ms;
        for r in runs {
            *match r.status {
                Status::Queued => &mut counts.queued,
                Status::Running => &mut counts.running,
                Status::Finished => &mut counts.finished,
                Status::Failed => &mut counts.failed,
                Status::Stopped => &mut counts.stopped,
            } += 1;
            updated = updated.max(r.updated_unix_ms);
        }
        let total = runs.len() as u32;
        SweepView {
            status: Self::status_of(&counts, total, row.stop_requested),
            spec: serde_json::from_str(&row.spec).unwrap_or(serde_json::Value::Null),
            id: row.id,
            name: row.name,
            execution: row.execution,
            created_unix_ms: row.created_unix_ms,
            updated_unix_ms: updated,
            total_runs: total,
            counts,
            stop_requested: row.stop_requested,
            runs: None,
            comparison: None,
        }
    }
}

/// `sweep-N` with N a positive integer.
pub fn valid_sweep_id(id: &str) -> bool {
    numbered_id(id, "sweep-")
}

impl Manager {
    fn sweep_row(&self, id: &str) -> Result<SweepRow, ApiError> {
        if id.is_empty() {
            return Err(ApiError::Invalid("a sweep id is required".into()));
        }
        if !valid_sweep_id(id) {
            return Err(ApiError::NotFound(format!(
                "no sweep `{id}` (sweep ids look like sweep-1)"
            )));
        }
        self.store
            .get_sweep(id)
            .map_err(ApiError::internal)?
            .ok_or_else(|| ApiError::NotFound(format!("no sweep `{id}`")))
    }

    /// Validates a sweep spec (JSON text) as a whole — every run planned — and creates the sweep
    /// and its runs; a local sweep's runs are queued. Nothing is created when any run is invalid.
    /// Blocking.
    pub fn start_sweep(&self, text: &str) -> Result<SweepView, ApiError> {
        if self.is_shutting_down() {
            return Err(ApiError::Unavailable("the server is shutting down".into()));
        }
        let sweep = SweepSpec::parse(text).map_err(ApiError::Invalid)?;
        let data_dir = self.config.data_dir.clone();
        // A worker resolves dataset files on its own machine: for an external sweep any plain
        // name is accepted here.
        let external = sweep.execution == Execution::External;
        let resolve = |name: &str| {
            if external {
                Ok(std::path::PathBuf::from(name))
            } else {
                spec::dataset_file(&data_dir, name)
            }
        };
        let planned = sweep
            .plan(&resolve)
            .map_err(|e| ApiError::Invalid(format!("sweep `{}`: {e}", sweep.name)))?;
        let runs: Vec<(RunSpec, u64)> = planned
            .iter()
            .map(|(_, plan)| (plan.spec.clone(), plan.total_steps()))
            .collect();
        let stored_spec = serde_json::to_string(&sweep).map_err(ApiError::internal)?;
        let (row, rows) = self
            .store
            .create_sweep(&sweep.name, &stored_spec, sweep.execution, &runs)
            .map_err(ApiError::internal)?;
        self.counters
            .runs_created
            .fetch_add(rows.len() as u64, Ordering::Relaxed);
        tracing::info!(sweep = %row.id, name = %row.name, runs = rows.len(),
                       execution = row.execution.as_str(), "sweep created");
        let id = row.id.clone();
        for r in &rows {
            let _ = self
                .bus
                .send(Notice::Run(Box::new(RunView::bare(r.clone()))));
        }
        if !external {
            lock(&self.state)
                .queue
                .extend(rows.iter().map(|r| r.id.clone()));
            self.schedule();
        }
        self.sweep(&id, false)
    }

    /// A sweep with its runs, and with `comparison` the comparison of its runs so far.
    pub fn sweep(&self, id: &str, comparison: bool) -> Result<SweepView, ApiError> {
        let row = self.sweep_row(id)?;
        let runs = self.store.sweep_runs(id).map_err(ApiError::internal)?;
        let mut view = SweepView::new(row, &runs);
        if comparison {
            view.comparison = Some(self.compare_runs(&runs)?);
        }
        let st = lock(&self.state);
        view.runs = Some(runs.into_iter().map(|r| Manager::view_in(&st, r)).collect());
        Ok(view)
    }

    /// Every sweep, newest first (without runs or comparison).
    pub fn sweeps(&self) -> Result<Vec<SweepView>, ApiError> {
        let rows = self.store.list_sweeps().map_err(ApiError::internal)?;
        rows.into_iter()
            .map(|row| {
                let runs = self.store.sweep_runs(&row.id).map_err(ApiError::internal)?;
                Ok(SweepView::new(row, &runs))
            })
            .collect()
    }

    /// The comparison of `runs`: labels from their specs, reports from their directories,
    /// events (the keys the comparison reads) from the store.
    fn compare_runs(&self, runs: &[RunRow]) -> Result<Comparison, ApiError> {
        let keys: Vec<String> = compare::KEYS.iter().map(|k| k.to_string()).collect();
        let mut results = Vec::with_capacity(runs.len());
        for r in runs {
            let label = spec::plan(&r.spec, &self.config.data_dir)
                .or_else(|_| {
                    gyro_learner::run::plan(&r.spec, &|name| Ok(std::path::PathBuf::from(name)))
                })
                .map(|p| p.label())
                .unwrap_or_else(|_| r.spec.algo.clone());
            let report = if r.status == Status::Finished {
                std::fs::read_to_string(self.run_dir(&r.id).join("report.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str::<EvalReport>(&t).ok())
            } else {
                None
            };
            let events = self
                .store
                .events(&r.id, 0, &keys, usize::MAX)
                .map_err(ApiError::internal)?
                .into_iter()
                .map(|e| MetricEvent {
                    key: e.key,
                    value: e.value.unwrap_or(f64::NAN),
                    step: e.step,
                    time: e.time,
                })
                .collect();
            results.push(RunResult {
                id: r.id.clone(),
                label,
                spec: Some(r.spec.clone()),
                report,
                events,
            });
        }
        Ok(Comparison::build(&results))
    }

    /// Stops every run of the sweep that has not ended (local ones as StopRun does; external
    /// ones at once: their workers learn it at their next report). Blocking.
    pub fn stop_sweep(&self, id: &str) -> Result<SweepView, ApiError> {
        let row = self.sweep_row(id)?;
        self.store
            .set_sweep_stop_requested(id)
            .map_err(ApiError::internal)?;
        for r in self.store.sweep_runs(id).map_err(ApiError::internal)? {
            if r.status.is_terminal() {
                continue;
            }
            if r.external {
                let stopped = self
                    .store
                    .set_status(&r.id, Status::Stopped, None)
                    .map_err(ApiError::internal)?;
                self.counters.runs_stopped.fetch_add(1, Ordering::Relaxed);
                self.publish(stopped);
            } else {
                match self.stop(&r.id) {
                    Ok(_) | Err(ApiError::Conflict(_)) => {}
                    Err(e) => return Err(e),
                }
            }
        }
        tracing::info!(sweep = %row.id, "sweep stop requested");
        self.sweep(id, false)
    }

    /// A worker claims run `index` of external sweep `sweep_id` (again, after a restart: then
    /// the events after its checkpoint's `resume_step` are dropped). Blocking.
    pub fn claim_sweep_run(
        &self,
        sweep_id: &str,
        index: u32,
        worker_spec: &RunSpec,
        worker: &str,
        resume_step: Option<u64>,
    ) -> Result<RunView, ApiError> {
        let sweep = self.sweep_row(sweep_id)?;
        if sweep.execution != Execution::External {
            return Err(ApiError::Conflict(format!(
                "sweep {sweep_id} is trained by the learner itself (execution `local`); workers \
                 report only to external sweeps"
            )));
        }
        let worker = worker.trim();
        if worker.is_empty() || worker.len() > 253 {
            return Err(ApiError::Invalid(
                "a worker name (1–253 characters) is required".into(),
            ));
        }
        let row = self
            .store
            .sweep_run(sweep_id, index)
            .map_err(ApiError::internal)?
            .ok_or_else(|| {
                ApiError::Invalid(format!(
                    "sweep {sweep_id} has no run {index} (it has {} runs, indices from 0)",
                    self.store
                        .sweep_runs(sweep_id)
                        .map(|r| r.len())
                        .unwrap_or(0)
                ))
            })?;
        if &row.spec != worker_spec {
            return Err(ApiError::Invalid(format!(
                "the worker's run {index} differs from sweep {sweep_id}'s (is its sweep file the \
                 one the sweep was started with?): the worker has {}, the sweep {}",
                serde_json::to_string(worker_spec).unwrap_or_default(),
                serde_json::to_string(&row.spec).unwrap_or_default()
            )));
        }
        if row.status.is_terminal() {
            return Err(ApiError::Conflict(format!(
                "run {} (sweep {sweep_id} index {index}) already {}",
                row.id,
                row.status.as_str()
            )));
        }
        let dropped = self
            .store
            .truncate_after_step(&row.id, resume_step)
            .map_err(ApiError::internal)?;
        let claimed = self
            .store
            .claim(&row.id, worker)
            .map_err(ApiError::internal)?;
        tracing::info!(run = %row.id, sweep = sweep_id, index, worker, ?resume_step, dropped,
                       "external run claimed");
        Ok(self.publish(claimed))
    }

    /// An external run that a worker may report on.
    fn reporting_run(&self, run_id: &str) -> Result<RunRow, ApiError> {
        let row = self.row(run_id)?;
        if !row.external {
            return Err(ApiError::Conflict(format!(
                "run {run_id} is trained by this server; only runs of external sweeps are reported"
            )));
        }
        match row.status {
            Status::Running => Ok(row),
            Status::Queued => Err(ApiError::Conflict(format!(
                "run {run_id} is not claimed yet (ClaimSweepRun first)"
            ))),
            s => Err(ApiError::Conflict(format!(
                "run {run_id} is {}",
                s.as_str()
            ))),
        }
    }

    /// Stores and publishes a worker's events; returns the newest sequence number. Blocking.
    pub fn report_metrics(&self, run_id: &str, events: &[MetricEvent]) -> Result<u64, ApiError> {
        let row = self.reporting_run(run_id)?;
        if events.len() > 100_000 {
            return Err(ApiError::Invalid(format!(
                "{} events in one report; at most 100000",
                events.len()
            )));
        }
        if let Some(bad) = events
            .iter()
            .find(|e| e.key.is_empty() || e.key.len() > 200 || !e.time.is_finite())
        {
            return Err(ApiError::Invalid(format!(
                "event `{}` at step {}: keys are 1–200 characters and times finite",
                bad.key, bad.step
            )));
        }
        let stored = self
            .store
            .append_events(run_id, events)
            .map_err(ApiError::internal)?;
        self.counters
            .metric_events
            .fetch_add(stored.len() as u64, Ordering::Relaxed);
        let last = stored.last().map_or(row.last_seq, |e| e.seq);
        let id: std::sync::Arc<str> = std::sync::Arc::from(run_id);
        for e in stored {
            let _ = self.bus.send(Notice::Event(id.clone(), e));
        }
        Ok(last)
    }

    /// A worker's run ended: with its final report (finished) or an error (failed). Blocking.
    pub fn finish_sweep_run(
        &self,
        run_id: &str,
        report_json: &str,
        error: &str,
    ) -> Result<RunView, ApiError> {
        self.reporting_run(run_id)?;
        let row = if error.trim().is_empty() {
            let report: EvalReport = serde_json::from_str(report_json).map_err(|e| {
                ApiError::Invalid(format!("report_json is not an evaluation report: {e}"))
            })?;
            let dir = self.run_dir(run_id);
            std::fs::create_dir_all(&dir).map_err(ApiError::internal)?;
            let tmp = dir.join("report.json.tmp");
            std::fs::write(
                &tmp,
                serde_json::to_string_pretty(&report).unwrap_or_default(),
            )
            .and_then(|_| std::fs::rename(&tmp, dir.join("report.json")))
            .map_err(ApiError::internal)?;
            self.store
                .set_final_success_rate(run_id, report.success_rate)
                .map_err(ApiError::internal)?;
            self.counters.runs_finished.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                run = run_id,
                success_rate = report.success_rate,
                "external run finished"
            );
            self.store.set_status(run_id, Status::Finished, None)
        } else {
            self.counters.runs_failed.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(run = run_id, "external run failed: {error}");
            self.store.set_status(run_id, Status::Failed, Some(error))
        }
        .map_err(ApiError::internal)?;
        Ok(self.publish(row))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sweep_status_follows_its_runs() {
        let c = |q, r, f, x, s| SweepCounts {
            queued: q,
            running: r,
            finished: f,
            failed: x,
            stopped: s,
        };
        assert_eq!(SweepView::status_of(&c(3, 0, 0, 0, 0), 3, false), "queued");
        assert_eq!(SweepView::status_of(&c(2, 1, 0, 0, 0), 3, false), "running");
        assert_eq!(SweepView::status_of(&c(1, 0, 2, 0, 0), 3, false), "running");
        assert_eq!(
            SweepView::status_of(&c(0, 0, 2, 1, 0), 3, false),
            "finished"
        );
        assert_eq!(SweepView::status_of(&c(0, 0, 2, 0, 1), 3, false), "stopped");
        assert_eq!(SweepView::status_of(&c(0, 0, 3, 0, 0), 3, true), "stopped");
        assert!(valid_sweep_id("sweep-12") && !valid_sweep_id("sweep-01"));
        assert!(!valid_sweep_id("run-1") && !valid_sweep_id("sweep-"));
    }
}
