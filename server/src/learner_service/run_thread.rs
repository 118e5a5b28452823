//! A run's thread: prepares the run from its spec (resuming from its latest checkpoint), trains
//! it through the one orchestration ([`gyro_learner::run::execute`]: the learner's trainer, reports
//! and plots, the same as `gyro-server train`), and records how it ended.
//!
//! [`Manager::run_thread`] is what the scheduler starts for every run; it catches a panic, turns
//! the outcome into the run's final status (finished, failed, stopped — or none when the server
//! is shutting down, so the run resumes at the next start), frees the slot and schedules the next
//! queued run. `execute` does the work: the environment is the in-process simulator, remote simulator servers ([`RemoteEnv`], with `--sim URL…`) or none at all
//! (`actors=remote`: remote actors push the experience, see [`super::actors`]).
//!
//! Its [`MetricSink`] ([`RunSink`]) writes every event to the store, `metrics.jsonl` and a
//! TensorBoard event file, and publishes it to watchers; once the run is to stop it refuses
//! further events with [`LearnerError::Cancelled`], which ends the trainer.
//!
//! TensorBoard: `runs/ID/events.out.tfevents.<time>.<host>`. Whenever a run (re)starts, its
//! event files are replaced by one new file holding every stored event (wall time = the run's
//! creation + the event's training time), so after a resume it shows exactly what the store
//! keeps; live events are appended with their real wall time. `metrics.jsonl` is rewritten from
//! the store the same way.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use gyro_learner::actors::ActorHub;
use gyro_learner::env::EnvSource;
use gyro_learner::run::{self, RunDir, RunHooks};
use gyro_learner::tensorboard::{event_files, EventWriter};
use gyro_learner::train::{MetricEvent, MetricSink};
use gyro_learner::LearnerError;

use super::actors::ChannelHub;
use super::manager::{lock, Manager};
use super::spec;
use super::store::{RunRow, Status, StoredEvent};
use super::views::Notice;
use super::watch::BACKLOG_PAGE;
use crate::remote_env::{RemoteEnv, StatusHandle};

impl Manager {
    pub(super) fn run_thread(
        self: Arc<Self>,
        id: String,
        cancel: Arc<AtomicBool>,
        mut hub: ChannelHub,
        sims: StatusHandle,
    ) {
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.execute(&id, &cancel, &mut hub, &sims)
        }));
        // Queued Act requests and pushes get "the run ended" from here on.
        drop(hub);
        let outcome = match result {
            Ok(Ok(rate)) => Some((Status::Finished, None, Some(rate))),
            Ok(Err(_)) if cancel.load(Ordering::SeqCst) => Some((Status::Stopped, None, None)),
            Ok(Err(e)) if self.is_shutting_down() => {
                tracing::info!(run = %id, "interrupted by shutdown ({e:#}); it resumes at the next start");
                None
            }
            Ok(Err(e)) => Some((Status::Failed, Some(format!("{e:#}")), None)),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                Some((
                    Status::Failed,
                    Some(format!("the run panicked: {what}")),
                    None,
                ))
            }
        };
        if let Some((status, error, rate)) = outcome {
            if let Some(rate) = rate {
                if let Err(e) = self.store.set_final_success_rate(&id, rate) {
                    tracing::error!(run = %id, "cannot store the final success rate: {e:#}");
                }
            }
            let counter = match status {
                Status::Finished => &self.counters.runs_finished,
                Status::Stopped => &self.counters.runs_stopped,
                _ => &self.counters.runs_failed,
            };
            counter.fetch_add(1, Ordering::Relaxed);
            match &error {
                Some(e) => tracing::warn!(run = %id, "run failed: {e}"),
                None => tracing::info!(run = %id, status = status.as_str(), "run ended"),
            }
            match self.store.set_status(&id, status, error.as_deref()) {
                Ok(row) => {
                    lock(&self.state).stop_requested.remove(&id);
                    self.publish(row);
                }
                Err(e) => tracing::error!(run = %id, "cannot store the run's end: {e:#}"),
            }
        }
        {
            let mut st = lock(&self.state);
            st.active.remove(&id);
            st.stop_requested.remove(&id);
        }
        self.schedule();
    }

    /// Prepares and trains one run through the one orchestration ([`gyro_learner::run`]),
    /// resuming from its latest checkpoint if it has one; returns the final success rate.
    fn execute(
        &self,
        id: &str,
        cancel: &AtomicBool,
        hub: &mut dyn ActorHub,
        sims: &StatusHandle,
    ) -> anyhow::Result<f64> {
        let row = self.store.get(id)?.context("the run is not in the store")?;
        let plan = spec::plan(&row.spec, &self.config.data_dir).map_err(anyhow::Error::msg)?;
        let dir = self.run_dir(id);
        let run_dir = RunDir::open(&dir)?;
        let dropped = self.store.truncate_after_step(id, run_dir.resume_step)?;
        if let (Some(r), Some(step)) = (&run_dir.resume, run_dir.resume_step) {
            tracing::info!(run = id, step, dropped, checkpoint = %r.display(), "resuming");
        }
        self.rewrite_jsonl(id, &run_dir.metrics_path())?;
        let tensorboard = self.rewrite_tensorboard(&row, &dir)?;
        let mut sink = RunSink {
            manager: self,
            id: Arc::from(id),
            cancel,
            jsonl: std::io::BufWriter::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(run_dir.metrics_path())?,
            ),
            tensorboard,
        };
        // Tells the trainer (or the dataset generator) to stop when the run must.
        let mut progress =
            |_: u64, _: u64| !(cancel.load(Ordering::SeqCst) || self.is_shutting_down());
        let env = |config: &gyro_sim::EnvConfig, n: usize, seed: u64| {
            if self.config.sim.is_empty() {
                return run::local_env(config, n, seed);
            }
            let mut remote = RemoteEnv::connect(&self.config.sim, config.clone(), n, seed)
                .map_err(|e| LearnerError::Invalid(format!("{e:#}")))?;
            remote.observe(sims.clone());
            Ok(Box::new(remote) as Box<dyn EnvSource>)
        };
        let report = run::execute(
            &plan,
            &run_dir,
            RunHooks {
                sink: &mut sink,
                progress: &mut progress,
                actors: Some(hub),
                env: &env,
                title_prefix: format!("{id} · "),
            },
        )?;
        Ok(report.success_rate)
    }

    /// Writes `metrics.jsonl` anew from the store (after a resume dropped re-measured events).
    fn rewrite_jsonl(&self, id: &str, path: &Path) -> anyhow::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        let mut after = 0;
        loop {
            let page = self.store.events(id, after, &[], BACKLOG_PAGE)?;
            for e in &page {
                after = e.seq;
                writeln!(out, "{}", serde_json::to_string(&jsonl_event(e))?)?;
            }
            if page.len() < BACKLOG_PAGE {
                break;
            }
        }
        out.flush()?;
        Ok(())
    }

    /// Replaces the run's TensorBoard event files by one new file with every stored event.
    fn rewrite_tensorboard(&self, row: &RunRow, dir: &Path) -> anyhow::Result<EventWriter> {
        for old in event_files(dir) {
            std::fs::remove_file(&old)
                .with_context(|| format!("cannot replace {}", old.display()))?;
        }
        let mut writer = EventWriter::create(dir)?;
        let created = row.created_unix_ms as f64 / 1000.0;
        let mut after = 0;
        loop {
            let page = self.store.events(&row.id, after, &[], BACKLOG_PAGE)?;
            for e in &page {
                after = e.seq;
                writer.scalar(
                    &e.key,
                    e.step,
                    created + e.time,
                    e.value.unwrap_or(f64::NAN),
                )?;
            }
            if page.len() < BACKLOG_PAGE {
                break;
            }
        }
        writer.flush()?;
        Ok(writer)
    }
}

/// The `metrics.jsonl` line of an event (the format `gyro-server train` writes).
fn jsonl_event(e: &StoredEvent) -> MetricEvent {
    MetricEvent {
        key: e.key.clone(),
        value: e.value.unwrap_or(f64::NAN),
        step: e.step,
        time: e.time,
    }
}

/// Stores and publishes a run's events; refuses them once the run is to stop.
struct RunSink<'a> {
    manager: &'a Manager,
    id: Arc<str>,
    cancel: &'a AtomicBool,
    jsonl: std::io::BufWriter<std::fs::File>,
    tensorboard: EventWriter,
}

impl MetricSink for RunSink<'_> {
    fn record(&mut self, events: &[MetricEvent]) -> gyro_learner::Result<()> {
        // A stop request or the server's shutdown ends the trainer as cancelled (the run thread
        // then records it as stopped, or leaves it to resume at the next start).
        if self.cancel.load(Ordering::SeqCst) || self.manager.is_shutting_down() {
            return Err(LearnerError::Cancelled);
        }
        let stored = self
            .manager
            .store
            .append_events(&self.id, events)
            .map_err(|e| LearnerError::Invalid(format!("storing metric events: {e:#}")))?;
        let io = |source| LearnerError::Io {
            path: PathBuf::from("metrics.jsonl"),
            source,
        };
        for e in &stored {
            let line = serde_json::to_string(&jsonl_event(e))
                .map_err(|e| LearnerError::Invalid(e.to_string()))?;
            writeln!(self.jsonl, "{line}").map_err(io)?;
        }
        self.jsonl.flush().map_err(io)?;
        let now = gyro_learner::tensorboard::unix_now();
        for e in &stored {
            self.tensorboard
                .scalar(&e.key, e.step, now, e.value.unwrap_or(f64::NAN))?;
        }
        self.tensorboard.flush()?;
        self.manager
            .counters
            .metric_events
            .fetch_add(stored.len() as u64, Ordering::Relaxed);
        for e in stored {
            let _ = self.manager.bus.send(Notice::Event(self.id.clone(), e));
        }
        Ok(())
    }
}
