//! The run manager: creates runs, runs them on background threads, stops them, streams their
//! metrics, and resumes interrupted runs when the server starts.
//!
//! All state is in a [`Manager`]: the store (SQLite + run directories), the active runs with
//! their cancellation flags, the queue of runs waiting for a slot (`--max-runs`), and a broadcast
//! channel on which run threads publish every stored metric event and status change. Watchers
//! subscribe to it *before* reading the stored backlog and skip what they already sent, so no
//! event is lost between the two; a watcher that falls behind the channel reads the store again.
//!
//! A run thread drives the learner's synchronous [`Trainer`] with the in-process simulator
//! ([`LocalEnv`]), or with remote simulator servers ([`RemoteEnv`]) when the server was started
//! with `--sim URL…`, or with no environment at all when its spec says `actors=remote` (its
//! online experience then comes from remote actors; see [`super::actors`]). Its [`MetricSink`]
//! writes events to the store, `metrics.jsonl` and a TensorBoard event file, and publishes them.
//!
//! Live state of a running run, beside the stored row: its [`RunPort`] (the channel to its
//! thread for Act and PushTransitions, with the actors' counters) and, with sim servers, a status
//! handle its [`RemoteEnv`] keeps up to date (which servers it uses and which are up). Both are
//! in the run's `Active` entry and shown in its [`RunView`] while it runs.
//!
//! TensorBoard: `runs/ID/events.out.tfevents.<time>.<host>`. Whenever a run (re)starts, its
//! event files are replaced by one new file holding every stored event (wall time = the run's
//! creation + the event's training time), so after a resume it shows exactly what the store
//! keeps; live events are appended with their real wall time.
//!
//! Stopping: StopRun (or server shutdown) sets a flag. The trainer's progress callback (called
//! after every update and environment step, and by the dataset generator after every round of
//! episodes) returns `false` once it is set, which ends the trainer with `Cancelled`; the sink
//! also refuses further events. Checkpoint writes are atomic renames, so the latest checkpoint is
//! always complete. An evaluation in progress runs
//! to its end first. A run interrupted by shutdown keeps the status `running` in the store, so
//! the next start resumes it from its latest checkpoint, exactly as after a crash.

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use gyro_learner::actors::{ActorHub, ActorMode};
use gyro_learner::algo::AlgoPolicy;
use gyro_learner::env::{EnvSource, LocalEnv};
use gyro_learner::rng::seeded;
use gyro_learner::tensorboard::{event_files, EventWriter};
use gyro_learner::train::{latest_checkpoint, MetricEvent, MetricSink, Trainer};
use gyro_learner::{datagen, Dataset, LearnerError};
use serde::Serialize;
use tokio::sync::{broadcast, mpsc, watch};

use super::actors::{ActorView, ChannelHub, RunPort};
use super::spec::{self, DataChoice, RunSpec};
use super::store::{RunRow, Status, Store, StoredEvent};
use crate::remote_env::{RemoteEnv, SimState, StatusHandle};
use crate::commands::train::{build_algorithm, RunFile};

/// Capacity of the broadcast channel of metric events and status changes.
const BUS_CAPACITY: usize = 4096;
/// Events read from the store per query while a watcher catches up.
const BACKLOG_PAGE: usize = 2000;
/// Items buffered for one watcher that does not read them yet.
const WATCH_BUFFER: usize = 256;

/// What went wrong, in the terms both APIs answer with.
#[derive(Debug, Clone, PartialEq)]
pub enum ApiError {
    /// INVALID_ARGUMENT / 400.
    Invalid(String),
    /// NOT_FOUND / 404.
    NotFound(String),
    /// FAILED_PRECONDITION / 409.
    Conflict(String),
    /// UNAUTHENTICATED / 401.
    Unauthenticated(String),
    /// UNAVAILABLE / 503.
    Unavailable(String),
    /// INTERNAL / 500 (logged).
    Internal(String),
}

impl ApiError {
    pub fn internal(e: impl std::fmt::Display) -> ApiError {
        tracing::error!("internal error: {e:#}");
        ApiError::Internal(format!("{e:#}"))
    }

    pub fn message(&self) -> &str {
        match self {
            ApiError::Invalid(m)
            | ApiError::NotFound(m)
            | ApiError::Conflict(m)
            | ApiError::Unauthenticated(m)
            | ApiError::Unavailable(m)
            | ApiError::Internal(m) => m,
        }
    }
}

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        ApiError::internal(e)
    }
}

/// A run as both APIs show it.
#[derive(Clone, Debug, Serialize)]
pub struct RunView {
    #[serde(flatten)]
    pub row: RunRow,
    pub stop_requested: bool,
    /// While running: its remote actors.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actors: Option<ActorView>,
    /// While running on sim servers: which ones, and how each stands.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sims: Option<SimsView>,
}

/// One sim server of a running run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SimView {
    pub url: String,
    pub state: SimState,
    pub failures: u32,
    pub shards: Vec<usize>,
}

/// The sim servers of a running run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SimsView {
    pub servers: Vec<SimView>,
    /// Servers connected now.
    pub up: usize,
    /// No server is healthy and the run waits for one.
    pub waiting: bool,
    /// Shards moved to another server after a failure, so far.
    pub rehomes: u64,
}

impl RunView {
    fn bare(row: RunRow) -> RunView {
        RunView {
            row,
            stop_requested: false,
            actors: None,
            sims: None,
        }
    }
}

/// What the broadcast channel carries.
#[derive(Clone, Debug)]
enum Notice {
    Event(Arc<str>, StoredEvent),
    Run(Box<RunView>),
}

/// What a watcher receives.
#[derive(Clone, Debug)]
pub enum WatchItem {
    Event(StoredEvent),
    Run(Box<RunView>),
}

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
    /// `--sim URL…`: online phases step on these simulator servers ([`RemoteEnv`]); empty: in
    /// process ([`LocalEnv`]).
    pub sim: Vec<String>,
}

struct Active {
    cancel: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Act and PushTransitions go through here to the run's thread.
    port: RunPort,
    /// Written by the run's [`RemoteEnv`] (None until it connects; never with in-process envs).
    sims: StatusHandle,
}

impl Active {
    fn sims_view(&self) -> Option<SimsView> {
        let status = lock(&self.sims).clone()?;
        Some(SimsView {
            up: status.servers.iter().filter(|s| s.up).count(),
            servers: status
                .servers
                .into_iter()
                .map(|s| SimView {
                    url: s.url,
                    state: s.state,
                    failures: s.failures,
                    shards: s.shards,
                })
                .collect(),
            waiting: status.waiting,
            rehomes: status.rehomes,
        })
    }
}

#[derive(Default)]
struct State {
    active: HashMap<String, Active>,
    queue: VecDeque<String>,
    stop_requested: HashSet<String>,
}

/// The latest checkpoint's policy files (see GetPolicy).
pub struct PolicyFiles {
    pub algo: String,
    pub algo_config_json: String,
    pub version: u64,
    pub files: Vec<(String, Vec<u8>)>,
    pub unchanged: bool,
}

pub struct Manager {
    store: Store,
    config: ManagerConfig,
    state: Mutex<State>,
    bus: broadcast::Sender<Notice>,
    shutting_down: AtomicBool,
    shutdown: watch::Sender<bool>,
    pub counters: Counters,
    started: Instant,
    me: Weak<Manager>,
    /// Runs that were interrupted (status `running`) when this server started.
    resumed: Vec<String>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// `run-N` with N a positive integer: anything else is no run (and never becomes a path).
pub fn valid_id(id: &str) -> bool {
    id.strip_prefix("run-").is_some_and(|n| {
        !n.is_empty()
            && n.len() <= 18
            && n.bytes().all(|b| b.is_ascii_digit())
            && !n.starts_with('0')
    })
}

/// The update count of a `step-N` checkpoint directory.
fn checkpoint_step(dir: &Path) -> Option<u64> {
    dir.file_name()?
        .to_str()?
        .strip_prefix("step-")?
        .parse()
        .ok()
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
            config,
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

    fn run_dir(&self, id: &str) -> PathBuf {
        self.config.data_dir.join("runs").join(id)
    }

    fn view(&self, row: RunRow) -> RunView {
        let st = lock(&self.state);
        Self::view_in(&st, row)
    }

    /// The row with the live state `st` holds about it.
    fn view_in(st: &State, row: RunRow) -> RunView {
        let live = st.active.get(&row.id).filter(|_| !row.status.is_terminal());
        RunView {
            stop_requested: !row.status.is_terminal() && st.stop_requested.contains(&row.id),
            actors: live.map(|a| a.port.view()),
            sims: live.and_then(Active::sims_view),
            row,
        }
    }

    fn publish(&self, row: RunRow) -> RunView {
        let view = self.view(row);
        let _ = self.bus.send(Notice::Run(Box::new(view.clone())));
        view
    }

    fn row(&self, id: &str) -> Result<RunRow, ApiError> {
        if id.is_empty() {
            return Err(ApiError::Invalid("a run id is required".into()));
        }
        if !valid_id(id) {
            return Err(ApiError::NotFound(format!(
                "no run `{id}` (run ids look like run-1)"
            )));
        }
        self.store
            .get(id)?
            .ok_or_else(|| ApiError::NotFound(format!("no run `{id}`")))
    }

    pub fn get(&self, id: &str) -> Result<RunView, ApiError> {
        self.row(id).map(|r| self.view(r))
    }

    /// Every run, newest first.
    pub fn list(&self) -> Result<Vec<RunView>, ApiError> {
        let rows = self.store.list()?;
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
        Ok(self.store.events(id, after, keys, limit)?)
    }

    /// The newest value of every (run, key).
    pub fn latest_values(&self) -> Result<Vec<(String, String, Option<f64>)>, ApiError> {
        Ok(self.store.latest_values()?)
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
            .create_run(&plan.spec, Status::Queued, plan.total_steps())?;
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
            let row = self.store.set_status(id, Status::Stopped, None)?;
            self.counters.runs_stopped.fetch_add(1, Ordering::Relaxed);
            tracing::info!(run = id, "queued run stopped");
            return Ok(self.publish(row));
        }
        if let Some(active) = st.active.get(id) {
            active.cancel.store(true, Ordering::SeqCst);
            st.stop_requested.insert(id.to_string());
            drop(st);
            tracing::info!(run = id, "stop requested");
            let row = self.store.get(id)?.unwrap_or(row);
            return Ok(self.view(row));
        }
        drop(st);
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

    /// Waits until the run is finished, failed or stopped, or `timeout` passes; returns it then.
    pub async fn wait_settled(&self, id: &str, timeout: Duration) -> Result<RunView, ApiError> {
        let mut bus = self.bus.subscribe();
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let view = self.get(id)?;
            if view.row.status.is_terminal() {
                return Ok(view);
            }
            loop {
                match tokio::time::timeout_at(deadline, bus.recv()).await {
                    Err(_) => return self.get(id),
                    Ok(Ok(Notice::Run(v))) if v.row.id == id => break,
                    Ok(Err(broadcast::error::RecvError::Closed)) => return self.get(id),
                    Ok(Err(broadcast::error::RecvError::Lagged(_))) => break,
                    Ok(Ok(_)) => {}
                }
            }
        }
    }

    /// Streams the run's events after `after` and its status changes (see WatchRun in
    /// learner.proto). Must be called inside the tokio runtime.
    pub fn watch(
        &self,
        id: &str,
        after: u64,
        keys: Vec<String>,
        follow: bool,
    ) -> Result<mpsc::Receiver<WatchItem>, ApiError> {
        let first = self.get(id)?;
        let me = self
            .me
            .upgrade()
            .ok_or_else(|| ApiError::Unavailable("the server is shutting down".into()))?;
        // Subscribe before the backlog is read: events stored meanwhile arrive on the channel.
        let bus = self.bus.subscribe();
        let (tx, rx) = mpsc::channel(WATCH_BUFFER);
        tokio::spawn(async move {
            me.counters.watchers.fetch_add(1, Ordering::Relaxed);
            me.clone()
                .watch_task(first, after, keys, follow, bus, tx)
                .await;
            me.counters.watchers.fetch_sub(1, Ordering::Relaxed);
        });
        Ok(rx)
    }

    /// Sends the stored events after `*last` (in pages); false when the watcher went away.
    async fn send_backlog(
        self: &Arc<Self>,
        id: &str,
        last: &mut u64,
        keys: &[String],
        tx: &mpsc::Sender<WatchItem>,
    ) -> bool {
        loop {
            let (me, run, after, k) = (self.clone(), id.to_string(), *last, keys.to_vec());
            let page =
                tokio::task::spawn_blocking(move || me.store.events(&run, after, &k, BACKLOG_PAGE))
                    .await;
            let page = match page {
                Ok(Ok(page)) => page,
                Ok(Err(e)) => {
                    tracing::error!(run = id, "reading events for a watcher failed: {e:#}");
                    return false;
                }
                Err(e) => {
                    tracing::error!(run = id, "reading events for a watcher failed: {e}");
                    return false;
                }
            };
            let full = page.len() == BACKLOG_PAGE;
            for e in page {
                *last = e.seq;
                if tx.send(WatchItem::Event(e)).await.is_err() {
                    return false;
                }
            }
            if !full {
                return true;
            }
        }
    }

    async fn watch_task(
        self: Arc<Self>,
        first: RunView,
        after: u64,
        keys: Vec<String>,
        follow: bool,
        mut bus: broadcast::Receiver<Notice>,
        tx: mpsc::Sender<WatchItem>,
    ) {
        let id = first.row.id.clone();
        let mut last = after;
        let terminal = first.row.status.is_terminal();
        if tx.send(WatchItem::Run(Box::new(first))).await.is_err() {
            return;
        }
        if !self.send_backlog(&id, &mut last, &keys, &tx).await || !follow {
            return;
        }
        if terminal {
            if let Ok(v) = self.get(&id) {
                let _ = tx.send(WatchItem::Run(Box::new(v))).await;
            }
            return;
        }
        let mut shutdown = self.shutdown.subscribe();
        loop {
            let notice = tokio::select! {
                n = bus.recv() => n,
                _ = shutdown.wait_for(|s| *s) => return,
                _ = tx.closed() => return,
            };
            match notice {
                Ok(Notice::Event(run, e)) if *run == *id => {
                    if e.seq <= last {
                        continue;
                    }
                    last = e.seq;
                    let wanted = keys.is_empty() || keys.contains(&e.key);
                    if wanted && tx.send(WatchItem::Event(e)).await.is_err() {
                        return;
                    }
                }
                Ok(Notice::Run(v)) if v.row.id == id => {
                    let end = v.row.status.is_terminal();
                    if end && !self.send_backlog(&id, &mut last, &keys, &tx).await {
                        return;
                    }
                    if tx.send(WatchItem::Run(v)).await.is_err() || end {
                        return;
                    }
                }
                Ok(_) => {}
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    tracing::debug!(run = %id, skipped = n, "watcher lagged; reading the store");
                    if !self.send_backlog(&id, &mut last, &keys, &tx).await {
                        return;
                    }
                }
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }

    /// The channel to a running run's thread, without touching the store (Act and
    /// PushTransitions call it for every request); `None` when the run is not running here.
    pub fn active_port(&self, id: &str) -> Option<RunPort> {
        lock(&self.state).active.get(id).map(|a| a.port.clone())
    }

    /// The channel to a running run's thread, or why there is none: an unknown or malformed id,
    /// or a run that is not running. Blocking (reads the store when the run is not running).
    pub fn port(&self, id: &str) -> Result<RunPort, ApiError> {
        if let Some(p) = self.active_port(id) {
            return Ok(p);
        }
        let row = self.row(id)?;
        match self.active_port(id) {
            Some(p) => Ok(p),
            None => Err(ApiError::Conflict(format!(
                "run {id} is {}; only a running run acts and takes transitions (GetPolicy serves \
                 its latest checkpoint)",
                row.status.as_str()
            ))),
        }
    }

    /// The latest checkpoint's algorithm files (GetPolicy). Blocking (reads files).
    pub fn policy(&self, id: &str, if_newer_than: u64) -> Result<PolicyFiles, ApiError> {
        let row = self.row(id)?;
        let dir = self.run_dir(id);
        let none = || ApiError::Conflict(format!("run {id} has no checkpoint yet"));
        let ckpt = latest_checkpoint(&dir.join("checkpoints")).ok_or_else(none)?;
        let version = checkpoint_step(&ckpt).ok_or_else(none)?;
        let run_file: RunFile = serde_json::from_str(
            &std::fs::read_to_string(dir.join("run.json")).map_err(ApiError::internal)?,
        )
        .map_err(ApiError::internal)?;
        let mut out = PolicyFiles {
            algo: row.spec.algo.clone(),
            algo_config_json: run_file.algo_config.to_string(),
            version,
            files: vec![],
            unchanged: if_newer_than > 0 && version <= if_newer_than,
        };
        if out.unchanged {
            return Ok(out);
        }
        let mut stack = vec![ckpt.clone()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d).map_err(ApiError::internal)? {
                let path = entry.map_err(ApiError::internal)?.path();
                let rel = path
                    .strip_prefix(&ckpt)
                    .map_err(ApiError::internal)?
                    .to_string_lossy()
                    .replace('\\', "/");
                if path.is_dir() {
                    stack.push(path);
                } else if rel != "replay.safetensors" && rel != "loop.json" {
                    out.files
                        .push((rel, std::fs::read(&path).map_err(ApiError::internal)?));
                }
            }
        }
        out.files.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
    }

    /// Starts queued runs while fewer than `max_runs` are active.
    fn schedule(&self) {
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

    fn run_thread(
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

    /// Prepares and trains one run (resuming from its latest checkpoint if it has one) and writes
    /// its reports; returns the final success rate.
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
        let checkpoints = dir.join("checkpoints");
        std::fs::create_dir_all(&checkpoints)
            .with_context(|| format!("cannot create {}", checkpoints.display()))?;
        let resume = latest_checkpoint(&checkpoints).filter(|c| checkpoint_step(c).is_some());
        let resume_step = resume.as_deref().and_then(checkpoint_step);
        let dropped = self.store.truncate_after_step(id, resume_step)?;
        if let (Some(r), Some(resume_step)) = (&resume, resume_step) {
            tracing::info!(run = id, step = resume_step, dropped, checkpoint = %r.display(), "resuming");
        }
        self.rewrite_jsonl(id, &dir.join("metrics.jsonl"))?;
        let tensorboard = self.rewrite_tensorboard(&row, &dir)?;
        // Tells the trainer (or the dataset generator) to stop when the run must.
        let check = || !(cancel.load(Ordering::SeqCst) || self.is_shutting_down());
        let mut train = plan.train.clone();
        let dataset = match &plan.data {
            DataChoice::None => None,
            DataChoice::Preset(p) => Some(datagen::generate(p, |_| check())?),
            DataChoice::File(path) => Some(Dataset::load(path)?),
        };
        if let Some(d) = &dataset {
            train.env = d.meta.env_config.clone();
        }
        anyhow::ensure!(!cancel.load(Ordering::SeqCst), "stopped before training");
        anyhow::ensure!(!self.is_shutting_down(), "shutting down");
        let seed = train.seed;
        let (mut algo, algo_config) = build_algorithm(&row.spec.algo, &plan.algo_settings, seed)?;
        let run_file = RunFile {
            algo: row.spec.algo.clone(),
            algo_config,
            train: train.clone(),
            dataset: row.spec.dataset.clone(),
        };
        std::fs::write(
            dir.join("run.json"),
            serde_json::to_string_pretty(&run_file)?,
        )?;
        let mut env: Option<Box<dyn EnvSource>> =
            if train.online_steps == 0 || train.actors == ActorMode::Remote {
                None
            } else if self.config.sim.is_empty() {
                Some(Box::new(LocalEnv::new(
                    train.env.clone(),
                    train.num_envs,
                    seed,
                    1,
                )?))
            } else {
                let mut remote =
                    RemoteEnv::connect(&self.config.sim, train.env.clone(), train.num_envs, seed)?;
                remote.observe(sims.clone());
                Some(Box::new(remote))
            };
        let mut sink = RunSink {
            manager: self,
            id: Arc::from(id),
            cancel,
            jsonl: std::io::BufWriter::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(dir.join("metrics.jsonl"))?,
            ),
            tensorboard,
        };
        let mut progress = |_: u64, _: u64| check();
        let report = Trainer {
            config: train.clone(),
            algo: algo.as_mut(),
            sink: &mut sink,
            checkpoint_dir: Some(checkpoints),
            progress: &mut progress,
            actors: Some(hub),
        }
        .run(
            dataset.as_ref(),
            env.as_mut().map(|e| e.as_mut() as &mut dyn EnvSource),
            resume.as_deref(),
        )?;
        drop(sink);
        std::fs::write(
            dir.join("report.json"),
            serde_json::to_string_pretty(&report)?,
        )?;
        let title = format!(
            "{} · {} · seed {} · {} offline + {} online steps",
            id, row.spec.algo, seed, train.offline_steps, train.online_steps
        );
        std::fs::write(dir.join("report.md"), report.to_table(&title))?;
        // Plots are a convenience: a failure is logged, the run still finished.
        let curve: Vec<(f64, f64)> = self
            .store
            .events(id, 0, &["eval/success_rate".to_string()], usize::MAX)?
            .iter()
            .filter_map(|e| e.value.map(|v| (e.step as f64, v)))
            .collect();
        let label = row.spec.algo.clone();
        let plots = crate::util::plot::learning_curve(
            &dir.join("learning_curve.svg"),
            &curve,
            &format!("{id} {label} success rate"),
        )
        .and_then(|()| {
            let mut policy = AlgoPolicy {
                algo: algo.as_mut(),
                rng: seeded(1),
                label: label.clone(),
            };
            let traj = gyro_sim::Scenario::by_name("step")?.rollout(&mut policy, |_| {})?;
            crate::util::plot::step_response(
                &dir.join("step_response.svg"),
                &traj,
                &format!("step — {id} {label}"),
            )
        });
        if let Err(e) = plots {
            tracing::warn!(run = id, "plots not written: {e:#}");
        }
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
        if self.cancel.load(Ordering::SeqCst) {
            return Err(LearnerError::Invalid("the run was stopped".into()));
        }
        if self.manager.is_shutting_down() {
            return Err(LearnerError::Invalid("the server is shutting down".into()));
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
        assert_eq!(checkpoint_step(Path::new("a/step-000000020")), Some(20));
        assert_eq!(checkpoint_step(Path::new("a/.tmp-step-1")), None);
    }
}
