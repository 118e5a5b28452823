//! The run manager: creates runs, queues and schedules them on background threads, stops them,
//! and resumes interrupted runs when the server starts.
//!
//! All state is in a [`Manager`]: the store (SQLite + run directories), the active runs with
//! their cancellation flags, the queue of runs waiting for a slot (`--max-runs`), and a broadcast
//! channel on which run threads publish every stored metric event and status change. The
//! manager's work is split by job over the files of this service:
//!
//! | file | what of the manager |
//! |---|---|
//! | `manager.rs` | its state, [`Manager::open`] (resume), start / stop / get / list, the scheduler, shutdown |
//! | `run_thread.rs` | a run's thread: preparing, training, reports, how it ended; the metric sink |
//! | `watch.rs` | following a run (backlog, then live events) and waiting for it to settle |
//! | `policy.rs` | GetPolicy: the latest checkpoint's files |
//! | `serving.rs` | Act on any run with a checkpoint: the policy cache and its batching workers |
//! | `card.rs` | the dashboard's controller card: ExportPolicy, rollouts, classical baselines |
//! | `sweeps.rs` | sweeps: start / get / list / stop, and the reports of external sweeps' workers |
//! | `views.rs` | [`RunView`]: a run as both APIs show it |
//! | `error.rs` | [`ApiError`], the errors every method returns |
//!
//! Live state of a running run, beside the stored row: its [`RunPort`] (the channel to its
//! thread for Act and PushTransitions, with the actors' counters) and, with sim servers, a status
//! handle its [`RemoteEnv`] keeps up to date (which servers it uses and which are up). Both are
//! in the run's `Active` entry and shown in its [`RunView`] while it runs.
//!
//! Stopping: StopRun (or server shutdown) sets a flag. The trainer's progress callback (called
//! after every update and environment step, and by the dataset generator after every round of
//! episodes) returns `false` once it is set, which ends the trainer with `Cancelled`; the sink
//! also refuses further events. Checkpoint writes are atomic renames, so the latest checkpoint is
//! always complete. An evaluation in progress runs to its end first. A run interrupted by
//! shutdown keeps the status `running` in the store, so the next start resumes it from its
//! latest checkpoint, exactly as after a crash.
//!
//! [`RemoteEnv`]: crate::remote_env::RemoteEnv

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use gyro_learner::actors::ActorMode;
use tokio::sync::{broadcast, watch};

use super::actors::RunPort;
use super::error::ApiError;
use super::serving::PolicyCache;
use super::spec::{self, RunSpec};
use super::store::{RunRow, Status, Store, StoredEvent};
use super::views::Notice;
use super::views::{RunView, SimsView};
use crate::remote_env::StatusHandle;

/// Capacity of the broadcast channel of metric events and status changes.
const BUS_CAPACITY: usize = 4096;

/// Server counters, exported on `/metrics`.
#[derive(Default)]
pub struct Counters {
    pub runs_created: AtomicU64,
    pub runs_resumed: AtomicU64,
    pub runs_finished: AtomicU64,
    pub runs_failed: AtomicU64,
    pub runs_stopped: AtomicU64,
    pub metric_events: AtomicU64,
    pub http_requests: AtomicU64,
    pub grpc_requests: AtomicU64,
    pub rejected_requests: AtomicU64,
    pub watchers: AtomicI64,
}

#[derive(Debug, Clone)]
pub struct ManagerConfig {
    /// `--data DIR`: `DIR/runs.sqlite`, `DIR/runs/ID/`, `DIR/datasets/`.
    pub data_dir: PathBuf,
    /// Runs training at once; more wait in the queue.
    pub max_runs: usize,
    /// `--sim URL…`: online phases step on these simulator servers (`RemoteEnv`); empty: in
    /// process (`LocalEnv`).
    pub sim: Vec<String>,
    /// `--policy-cache`: bytes of checkpoint policies kept loaded for Act ([`PolicyCache`]).
    pub policy_cache_bytes: u64,
}

/// A run that has a thread.
pub(super) struct Active {
    cancel: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Act and PushTransitions go through here to the run's thread.
    port: RunPort,
    /// Written by the run's `RemoteEnv` (None until it connects; never with in-process envs).
    sims: StatusHandle,
}

impl Active {
    fn sims_view(&self) -> Option<SimsView> {
        lock(&self.sims).clone().map(SimsView::from)
    }
}

#[derive(Default)]
pub(super) struct State {
    pub(super) active: HashMap<String, Active>,
    pub(super) queue: VecDeque<String>,
    pub(super) stop_requested: HashSet<String>,
}

pub struct Manager {
    pub(super) store: Store,
    pub(super) config: ManagerConfig,
    pub(super) state: Mutex<State>,
    pub(super) bus: broadcast::Sender<Notice>,
    shutting_down: AtomicBool,
    pub(super) shutdown: watch::Sender<bool>,
    pub counters: Counters,
    started: Instant,
    pub(super) me: Weak<Manager>,
    /// Runs that were interrupted (status `running`) when this server started.
    resumed: Vec<String>,
    /// Checkpoint policies loaded for Act.
    pub serving: PolicyCache,
    /// The classical baselines' evaluations, by environment (see `card.rs`).
    pub(super) baselines: Mutex<HashMap<String, serde_json::Value>>,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// `run-N` with N a positive integer: anything else is no run (and never becomes a path).
pub fn valid_id(id: &str) -> bool {
    numbered_id(id, "run-")
}

/// `PREFIXN` with N a positive integer without leading zeros (at most 18 digits).
pub(super) fn numbered_id(id: &str, prefix: &str) -> bool {
    id.strip_prefix(prefix).is_some_and(|n| {
        !n.is_empty()
            && n.len() <= 18
            && n.bytes().all(|b| b.is_ascii_digit())
            && !n.starts_with('0')
    })
}

impl Manager {
    /// Opens the store under `config.data_dir`, queues the runs that were running or queued when
    /// the server last stopped (interrupted ones first) and starts as many as `max_runs` allows.
    pub fn open(config: ManagerConfig) -> anyhow::Result<Arc<Manager>> {
        anyhow::ensure!(
            (1..=256).contains(&config.max_runs),
            "--max-runs must be in 1..=256, got {}",
            config.max_runs
        );
        let runs = config.data_dir.join("runs");
        std::fs::create_dir_all(&runs)
            .with_context(|| format!("cannot create {}", runs.display()))?;
        let store = Store::open(&config.data_dir.join("runs.sqlite"))?;
        let interrupted = store.ids_with_status(Status::Running)?;
        let queued = store.ids_with_status(Status::Queued)?;
        for id in &interrupted {
            store.add_resume(id)?;
            store.set_status(id, Status::Queued, None)?;
        }
        let manager = Arc::new_cyclic(|me| Manager {
            store,
            state: Mutex::new(State {
                queue: interrupted.iter().chain(&queued).cloned().collect(),
                ..State::default()
            }),
            bus: broadcast::channel(BUS_CAPACITY).0,
            shutting_down: AtomicBool::new(false),
            shutdown: watch::Sender::new(false),
            counters: Counters::default(),
            started: Instant::now(),
            me: me.clone(),
            resumed: interrupted.clone(),
            serving: PolicyCache::new(config.policy_cache_bytes),
            baselines: Mutex::new(HashMap::new()),
            config,
        });
        manager
            .counters
            .runs_resumed
            .store(interrupted.len() as u64, Ordering::Relaxed);
        manager.schedule();
        Ok(manager)
    }

    /// Runs that were interrupted when this server started and are resumed now.
    pub fn resumed(&self) -> &[String] {
        &self.resumed
    }

    pub fn max_runs(&self) -> usize {
        self.config.max_runs
    }

    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }

    pub(super) fn run_dir(&self, id: &str) -> PathBuf {
        self.config.data_dir.join("runs").join(id)
    }

    fn view(&self, row: RunRow) -> RunView {
        let st = lock(&self.state);
        Self::view_in(&st, row)
    }

    /// The row with the live state `st` holds about it.
    pub(super) fn view_in(st: &State, row: RunRow) -> RunView {
        let live = st.active.get(&row.id).filter(|_| !row.status.is_terminal());
        RunView {
            stop_requested: !row.status.is_terminal() && st.stop_requested.contains(&row.id),
            actors: live.map(|a| a.port.view()),
            sims: live.and_then(Active::sims_view),
            row,
        }
    }

    pub(super) fn publish(&self, row: RunRow) -> RunView {
        let view = self.view(row);
        let _ = self.bus.send(Notice::Run(Box::new(view.clone())));
        view
    }

    pub(super) fn row(&self, id: &str) -> Result<RunRow, ApiError> {
        if id.is_empty() {
            return Err(ApiError::Invalid("a run id is required".into()));
        }
        if !valid_id(id) {
            return Err(ApiError::NotFound(format!(
                "no run `{id}` (run ids look like run-1)"
            )));
        }
        self.store
            .get(id)
            .map_err(ApiError::internal)?
            .ok_or_else(|| ApiError::NotFound(format!("no run `{id}`")))
    }

    pub fn get(&self, id: &str) -> Result<RunView, ApiError> {
        self.row(id).map(|r| self.view(r))
    }

    /// Every run, newest first.
    pub fn list(&self) -> Result<Vec<RunView>, ApiError> {
        let rows = self.store.list().map_err(ApiError::internal)?;
        let st = lock(&self.state);
        Ok(rows
            .into_iter()
            .map(|row| Self::view_in(&st, row))
            .collect())
    }

    /// Stored events of a run after `after` (at most `limit`), optionally only some keys.
    pub fn events(
        &self,
        id: &str,
        after: u64,
        keys: &[String],
        limit: usize,
    ) -> Result<Vec<StoredEvent>, ApiError> {
        self.row(id)?;
        self.store
            .events(id, after, keys, limit)
            .map_err(ApiError::internal)
    }

    /// The newest value of every (run, key).
    pub fn latest_values(&self) -> Result<Vec<(String, String, Option<f64>)>, ApiError> {
        self.store.latest_values().map_err(ApiError::internal)
    }

    /// Validates `spec`, creates the run and queues it. Blocking (builds the algorithm once to
    /// check its settings): call it off the async reactor.
    pub fn start(&self, spec: &RunSpec) -> Result<RunView, ApiError> {
        if self.is_shutting_down() {
            return Err(ApiError::Unavailable("the server is shutting down".into()));
        }
        let plan = spec::plan(spec, &self.config.data_dir).map_err(ApiError::Invalid)?;
        let row = self
            .store
            .create_run(&plan.spec, Status::Queued, plan.total_steps())
            .map_err(ApiError::internal)?;
        self.counters.runs_created.fetch_add(1, Ordering::Relaxed);
        tracing::info!(run = %row.id, algo = %plan.spec.algo, "run created");
        let id = row.id.clone();
        self.publish(row);
        lock(&self.state).queue.push_back(id.clone());
        self.schedule();
        self.get(&id)
    }

    /// Stops a queued run at once, or asks a running one to stop (see [`Manager::wait_settled`]).
    pub fn stop(&self, id: &str) -> Result<RunView, ApiError> {
        let row = self.row(id)?;
        let mut st = lock(&self.state);
        if let Some(pos) = st.queue.iter().position(|q| q == id) {
            st.queue.remove(pos);
            drop(st);
            let row = self
                .store
                .set_status(id, Status::Stopped, None)
                .map_err(ApiError::internal)?;
            self.counters.runs_stopped.fetch_add(1, Ordering::Relaxed);
            tracing::info!(run = id, "queued run stopped");
            return Ok(self.publish(row));
        }
        if let Some(active) = st.active.get(id) {
            active.cancel.store(true, Ordering::SeqCst);
            st.stop_requested.insert(id.to_string());
            drop(st);
            tracing::info!(run = id, "stop requested");
            let row = self
                .store
                .get(id)
                .map_err(ApiError::internal)?
                .unwrap_or(row);
            return Ok(self.view(row));
        }
        drop(st);
        if row.external && !row.status.is_terminal() {
            // Its worker learns it at its next report and stops.
            let row = self
                .store
                .set_status(id, Status::Stopped, None)
                .map_err(ApiError::internal)?;
            self.counters.runs_stopped.fetch_add(1, Ordering::Relaxed);
            tracing::info!(run = id, "external run stopped");
            return Ok(self.publish(row));
        }
        match row.status {
            Status::Stopped => Ok(self.view(row)),
            Status::Finished | Status::Failed => Err(ApiError::Conflict(format!(
                "run {id} already {}; only queued or running runs can be stopped",
                row.status.as_str()
            ))),
            Status::Queued | Status::Running => Err(ApiError::Unavailable(format!(
                "run {id} is between states (the server is shutting down); try again"
            ))),
        }
    }

    /// Runs a blocking call `f` on the manager (one that reads the store or files) on tokio's
    /// blocking pool, so the reactor keeps serving; both front ends call the manager so.
    pub async fn blocking<T, F>(self: &Arc<Self>, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&Manager) -> Result<T, ApiError> + Send + 'static,
    {
        let m = self.clone();
        tokio::task::spawn_blocking(move || f(&m))
            .await
            .map_err(ApiError::from_join)?
    }

    /// The channel to a running run's thread, without touching the store (Act and
    /// PushTransitions call it for every request); `None` when the run is not running here.
    pub fn active_port(&self, id: &str) -> Option<RunPort> {
        lock(&self.state).active.get(id).map(|a| a.port.clone())
    }

    /// The channel to a running run's thread (PushTransitions), or why there is none: an unknown
    /// or malformed id, or a run that is not running. Blocking (reads the store when the run is
    /// not running).
    pub fn port(&self, id: &str) -> Result<RunPort, ApiError> {
        if let Some(p) = self.active_port(id) {
            return Ok(p);
        }
        let row = self.row(id)?;
        match self.active_port(id) {
            Some(p) => Ok(p),
            None => Err(ApiError::Conflict(format!(
                "run {id} is {}; only a running run takes transitions (its checkpoints act: \
                 Act with checkpoint best or latest)",
                row.status.as_str()
            ))),
        }
    }

    /// Starts queued runs while fewer than `max_runs` are active.
    pub(super) fn schedule(&self) {
        if self.is_shutting_down() {
            return;
        }
        let Some(me) = self.me.upgrade() else {
            return;
        };
        let mut st = lock(&self.state);
        while st.active.len() < self.config.max_runs {
            let Some(id) = st.queue.pop_front() else {
                break;
            };
            let row = match self.store.set_status(&id, Status::Running, None) {
                Ok(row) => row,
                Err(e) => {
                    tracing::error!(run = %id, "cannot mark the run running: {e:#}");
                    continue;
                }
            };
            let mode = row
                .spec
                .settings
                .get(spec::ACTORS)
                .map(|m| ActorMode::parse(m).unwrap_or_default())
                .unwrap_or_default();
            let seed = row.spec.seed.unwrap_or(0);
            let _ = self.bus.send(Notice::Run(Box::new(RunView::bare(row))));
            let cancel = Arc::new(AtomicBool::new(false));
            let sims = StatusHandle::default();
            let (run, flag, mgr, handle) = (id.clone(), cancel.clone(), me.clone(), sims.clone());
            let spawned = RunPort::new(mode, seed).and_then(|(port, hub)| {
                let thread = std::thread::Builder::new()
                    .name(id.clone())
                    .spawn(move || mgr.run_thread(run, flag, hub, handle))?;
                Ok((port, thread))
            });
            match spawned {
                Ok((port, handle)) => {
                    st.active.insert(
                        id,
                        Active {
                            cancel,
                            thread: Some(handle),
                            port,
                            sims,
                        },
                    );
                }
                Err(e) => {
                    tracing::error!(run = %id, "cannot start a thread: {e}");
                    if let Ok(row) = self.store.set_status(
                        &id,
                        Status::Failed,
                        Some(&format!("cannot start: {e}")),
                    ) {
                        let _ = self.bus.send(Notice::Run(Box::new(RunView::bare(row))));
                    }
                }
            }
        }
    }

    /// Stops scheduling, makes every run end at its next metric report (they keep the status
    /// `running` and resume at the next start) and ends every watcher.
    pub fn begin_shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        self.shutdown.send_replace(true);
    }

    /// Waits up to `timeout` for the run threads to end; returns whether they all did.
    pub fn join_runs(&self, timeout: Duration) -> bool {
        let handles: Vec<JoinHandle<()>> = lock(&self.state)
            .active
            .values_mut()
            .filter_map(|a| a.thread.take())
            .collect();
        let deadline = Instant::now() + timeout;
        while handles.iter().any(|h| !h.is_finished()) {
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        for h in handles {
            let _ = h.join();
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_canonical_run_ids_are_ids() {
        for ok in ["run-1", "run-42"] {
            assert!(valid_id(ok), "{ok}");
        }
        for bad in [
            "",
            "run-",
            "run-01",
            "run-1/../x",
            "../run-1",
            "run-1 ",
            "RUN-1",
            "run-x",
        ] {
            assert!(!valid_id(bad), "{bad}");
        }
    }
}
