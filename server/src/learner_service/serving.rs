//! Serving trained controllers: Act on any run with a checkpoint, from a memory-bounded cache of
//! loaded policies, with concurrent requests to one policy batched into one forward pass.
//!
//! Which policy acts ([`PolicyChoice`], the request's `checkpoint`): a running run's live policy
//! (through its thread's hub, [`super::actors`]) unless a checkpoint is named; any other run, or
//! a running one when asked, acts with a checkpoint's policy — `best` (the best evaluation's,
//! falling back to the latest for runs without one) or `latest` — chosen by
//! [`gyro_learner::run::checkpoints::select`]. Checkpoint policies act deterministically only
//! (`explore` is refused: exploration belongs to a run collecting experience).
//!
//! The cache ([`PolicyCache`]):
//! - **Selection**: which checkpoint `(run, best|latest)` means is looked up at most once per
//!   [`SELECTION_TTL`] (it reads `best.json` or lists `step-N/`), so a newer best or latest of a
//!   running run is served within that time; the entry it replaces is dropped then
//!   (an invalidation).
//! - **Entries**: keyed by (run, checkpoint directory, update count), loaded once
//!   ([`checkpoints::load_selected`], off the async runtime) however many requests arrive while
//!   it loads. Each is charged the size of its checkpoint's algorithm files (weights, targets,
//!   optimizer moments — what the loaded algorithm holds). When the total passes the bound
//!   (`--policy-cache`), least recently used entries are evicted; a single policy larger than the
//!   bound is still served, alone.
//! - **Workers**: each entry owns a thread with the algorithm. Requests queue on its channel;
//!   the thread takes every queued request (up to [`MAX_ACT_ROWS`] rows in all), acts once on the
//!   concatenated rows and splits the actions back. So concurrent callers share forward passes
//!   and nothing blocks the async runtime. A batched row's action equals the unbatched one up to
//!   float rounding of the matrix products (about 1e-7).
//!
//! Counters ([`ServingCounters`], on `/metrics` as `gyro_policy_cache_*` and
//! `gyro_serving_*`): loads, load failures, hits, evictions, invalidations, and the requests,
//! rows and forward passes (batches) the workers served.
//!
//! Errors: an unknown run is NOT_FOUND; a run without a checkpoint, or `live` on a run that is
//! not running, FAILED_PRECONDITION; bad observations or `explore` with a checkpoint,
//! INVALID_ARGUMENT; a damaged checkpoint or a run directory of another version, INTERNAL with
//! the file named (and logged): the server's storage is at fault, not the request.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gyro_learner::algo::Algorithm;
use gyro_learner::rng::seeded;
use gyro_learner::run::checkpoints::{self, CheckpointError, Selected, Which};
use gyro_sim::{Policy, PolicyInput, SimError, ACT_DIM, OBS_DIM};
use serde::Serialize;
use tokio::sync::{mpsc, oneshot, OnceCell};

use super::actors::{check_observations, MAX_ACT_ROWS};
use super::error::ApiError;
use super::manager::{lock, Manager};

/// The default bound of the policy cache (`--policy-cache`).
pub const DEFAULT_POLICY_CACHE_BYTES: u64 = 256 << 20;
/// How long a selection (which checkpoint `best` or `latest` is) is used before it is looked up
/// again.
pub const SELECTION_TTL: Duration = Duration::from_secs(1);
/// Requests queued for one policy's worker before callers wait.
const WORKER_QUEUE: usize = 1024;

/// Which policy a request asks for (the `checkpoint` field or query parameter).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyChoice {
    /// `""`: the live policy of a running run, else the best checkpoint.
    Auto,
    /// `live`: the running run's current policy.
    Live,
    /// `best` or `latest`.
    Checkpoint(Which),
}

impl PolicyChoice {
    pub fn parse(value: &str) -> Result<PolicyChoice, ApiError> {
        match value.trim() {
            "" => Ok(PolicyChoice::Auto),
            "live" => Ok(PolicyChoice::Live),
            other => other.parse().map(PolicyChoice::Checkpoint).map_err(|_| {
                ApiError::Invalid(format!(
                    "unknown checkpoint `{other}`: live (a running run's current policy), best \
                     (the best evaluation's checkpoint, else the latest) or latest"
                ))
            }),
        }
    }
}

/// `""` or `best` → best, `latest` → latest (export and rollouts: always a checkpoint).
pub fn parse_checkpoint(value: &str) -> Result<Which, ApiError> {
    match PolicyChoice::parse(value)? {
        PolicyChoice::Auto => Ok(Which::Best),
        PolicyChoice::Checkpoint(w) => Ok(w),
        PolicyChoice::Live => Err(ApiError::Invalid(
            "`live` is not a checkpoint here: best or latest".into(),
        )),
    }
}

/// What an Act answered.
#[derive(Debug, Clone, PartialEq)]
pub struct ServedActions {
    pub actions: Vec<f32>,
    /// `live`, `best` or `latest`.
    pub checkpoint: &'static str,
    /// Updates the acting policy had.
    pub updates: u64,
    /// The checkpoint's evaluation success rate, when known.
    pub success_rate: Option<f64>,
}

/// The cache's and workers' counters.
#[derive(Default, Debug)]
pub struct ServingCounters {
    pub loads: AtomicU64,
    pub load_failures: AtomicU64,
    pub hits: AtomicU64,
    pub evictions: AtomicU64,
    pub invalidations: AtomicU64,
    /// Act requests answered from checkpoints, their rows, and the forward passes they took.
    pub requests: AtomicU64,
    pub rows: AtomicU64,
    pub batches: AtomicU64,
}

/// The counters and the cache's contents now, as `/metrics` shows them.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ServingView {
    pub bound_bytes: u64,
    pub cached_policies: usize,
    pub cached_bytes: u64,
    pub loads: u64,
    pub load_failures: u64,
    pub hits: u64,
    pub evictions: u64,
    pub invalidations: u64,
    pub requests: u64,
    pub rows: u64,
    pub batches: u64,
}

/// A selected checkpoint of a run, with what the cache needs to know of it.
#[derive(Debug)]
pub struct Selection {
    pub run_dir: PathBuf,
    pub selected: Selected,
    /// Its algorithm files' size: what an entry is charged.
    pub bytes: u64,
}

impl Selection {
    pub fn success_rate(&self) -> Option<f64> {
        self.selected.report.as_ref().map(|r| r.success_rate)
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct Key {
    run: String,
    path: PathBuf,
    updates: u64,
}

/// A cache entry: the policy, loaded once.
#[derive(Default)]
struct Slot {
    worker: OnceCell<PolicyWorker>,
}

struct Entry {
    slot: Arc<Slot>,
    bytes: u64,
    last_used: u64,
}

#[derive(Default)]
struct CacheState {
    selections: HashMap<(String, Which), (Arc<Selection>, Instant)>,
    entries: HashMap<Key, Entry>,
    bytes: u64,
    /// Advances on every use; entries remember theirs (least recently used = smallest).
    tick: u64,
}

/// Loaded checkpoint policies, bounded by the size of their files (see the module docs).
pub struct PolicyCache {
    bound: u64,
    state: Mutex<CacheState>,
    pub counters: Arc<ServingCounters>,
}

/// A checkpoint error as the APIs answer it, naming the run.
pub fn checkpoint_error(run: &str, e: CheckpointError) -> ApiError {
    match e {
        CheckpointError::NoCheckpoint { .. } => ApiError::Conflict(format!(
            "run {run} has no checkpoint yet (the first is written after `checkpoint_every` \
             updates, and the last when it ends)"
        )),
        other => ApiError::internal(format!("run {run}: its checkpoint cannot be used: {other}")),
    }
}

impl PolicyCache {
    pub fn new(bound: u64) -> PolicyCache {
        PolicyCache {
            bound,
            state: Mutex::new(CacheState::default()),
            counters: Arc::new(ServingCounters::default()),
        }
    }

    pub fn view(&self) -> ServingView {
        let st = lock(&self.state);
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ServingView {
            bound_bytes: self.bound,
            cached_policies: st.entries.len(),
            cached_bytes: st.bytes,
            loads: get(&c.loads),
            load_failures: get(&c.load_failures),
            hits: get(&c.hits),
            evictions: get(&c.evictions),
            invalidations: get(&c.invalidations),
            requests: get(&c.requests),
            rows: get(&c.rows),
            batches: get(&c.batches),
        }
    }

    /// Which checkpoint `which` means for run `id` now (from the selection cache when fresh).
    pub async fn selection(
        &self,
        manager: &Arc<Manager>,
        id: &str,
        which: Which,
    ) -> Result<Arc<Selection>, ApiError> {
        let key = (id.to_string(), which);
        if let Some((s, at)) = lock(&self.state).selections.get(&key) {
            if at.elapsed() < SELECTION_TTL {
                return Ok(s.clone());
            }
        }
        let run = id.to_string();
        let selection = manager
            .blocking(move |m| {
                m.row(&run)?;
                let run_dir = m.run_dir(&run);
                let selected =
                    checkpoints::select(&run_dir, which).map_err(|e| checkpoint_error(&run, e))?;
                let bytes = checkpoints::policy_bytes(&selected.path)
                    .map_err(|e| checkpoint_error(&run, e))?;
                Ok(Selection {
                    run_dir,
                    selected,
                    bytes,
                })
            })
            .await?;
        let selection = Arc::new(selection);
        lock(&self.state)
            .selections
            .insert(key, (selection.clone(), Instant::now()));
        Ok(selection)
    }

    /// The entry of `selection`: found (a hit) or added, evicting others past the bound.
    fn slot(&self, id: &str, selection: &Selection) -> (Key, Arc<Slot>) {
        let key = Key {
            run: id.to_string(),
            path: selection.selected.path.clone(),
            updates: selection.selected.updates,
        };
        let mut st = lock(&self.state);
        st.tick += 1;
        let tick = st.tick;
        if let Some(entry) = st.entries.get_mut(&key) {
            entry.last_used = tick;
            self.counters.hits.fetch_add(1, Ordering::Relaxed);
            return (key, entry.slot.clone());
        }
        // Entries of this run that no current selection points at were superseded by a newer
        // best or latest: they are never asked for again.
        let current: Vec<(PathBuf, u64)> = st
            .selections
            .iter()
            .filter(|((run, _), _)| run == id)
            .map(|(_, (s, _))| (s.selected.path.clone(), s.selected.updates))
            .collect();
        let superseded: Vec<Key> = st
            .entries
            .keys()
            .filter(|k| k.run == id && !current.contains(&(k.path.clone(), k.updates)))
            .cloned()
            .collect();
        for k in superseded {
            if let Some(e) = st.entries.remove(&k) {
                st.bytes -= e.bytes;
                self.counters.invalidations.fetch_add(1, Ordering::Relaxed);
            }
        }
        let slot = Arc::new(Slot::default());
        st.entries.insert(
            key.clone(),
            Entry {
                slot: slot.clone(),
                bytes: selection.bytes,
                last_used: tick,
            },
        );
        st.bytes += selection.bytes;
        while st.bytes > self.bound {
            let Some(oldest) = st
                .entries
                .iter()
                .filter(|(k, _)| **k != key)
                .min_by_key(|(_, e)| e.last_used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some(e) = st.entries.remove(&oldest) {
                st.bytes -= e.bytes;
                self.counters.evictions.fetch_add(1, Ordering::Relaxed);
            }
        }
        (key, slot)
    }

    /// Drops the entry `key` if it still holds `slot` (its load failed).
    fn forget(&self, key: &Key, slot: &Arc<Slot>) {
        let mut st = lock(&self.state);
        if st
            .entries
            .get(key)
            .is_some_and(|e| Arc::ptr_eq(&e.slot, slot))
        {
            if let Some(e) = st.entries.remove(key) {
                st.bytes -= e.bytes;
            }
        }
    }

    /// The worker of `selection`'s policy, loading it if this is the first request.
    pub async fn worker(
        &self,
        id: &str,
        selection: &Arc<Selection>,
    ) -> Result<PolicyHandle, ApiError> {
        let (key, slot) = self.slot(id, selection);
        let loaded = slot
            .worker
            .get_or_try_init(|| async {
                let s = selection.clone();
                let run = id.to_string();
                let counters = self.counters.clone();
                tokio::task::spawn_blocking(move || {
                    let (algo, _) = checkpoints::load_selected(&s.run_dir, &s.selected)
                        .map_err(|e| checkpoint_error(&run, e))?;
                    let name = format!("{run}-{}-{}", s.selected.which, s.selected.updates);
                    PolicyWorker::spawn(algo, name, counters).map_err(|e| {
                        ApiError::internal(format!("cannot start a policy worker thread: {e}"))
                    })
                })
                .await
                .map_err(ApiError::from_join)?
            })
            .await;
        match loaded {
            Ok(_) => Ok(PolicyHandle { slot }),
            Err(e) => {
                self.counters.load_failures.fetch_add(1, Ordering::Relaxed);
                self.forget(&key, &slot);
                Err(e)
            }
        }
    }

    /// Actions of the selected checkpoint of run `id` (observations already checked).
    pub async fn act(
        &self,
        id: &str,
        selection: &Arc<Selection>,
        observations: Vec<f32>,
    ) -> Result<ServedActions, ApiError> {
        let handle = self.worker(id, selection).await?;
        let rows = observations.len() / OBS_DIM;
        let actions = handle.act(observations).await?;
        self.counters.requests.fetch_add(1, Ordering::Relaxed);
        self.counters.rows.fetch_add(rows as u64, Ordering::Relaxed);
        Ok(ServedActions {
            actions,
            checkpoint: selection.selected.which.as_str(),
            updates: selection.selected.updates,
            success_rate: selection.success_rate(),
        })
    }
}

/// A loaded policy, held while a request uses it (an evicted one lives until its last user is
/// done).
pub struct PolicyHandle {
    slot: Arc<Slot>,
}

impl PolicyHandle {
    fn worker(&self) -> &PolicyWorker {
        self.slot
            .worker
            .get()
            .expect("a handle is made once its worker is loaded")
    }

    /// The policy's actions for checked observations.
    pub async fn act(&self, observations: Vec<f32>) -> Result<Vec<f32>, ApiError> {
        let (reply, answer) = oneshot::channel();
        self.worker()
            .tx
            .send(Job {
                observations,
                reply,
            })
            .await
            .map_err(|_| ApiError::internal("a policy worker stopped"))?;
        answer
            .await
            .map_err(|_| ApiError::internal("a policy worker dropped a request"))?
            .map_err(ApiError::internal)
    }

    /// The policy as a simulator [`Policy`] (one request per call), for rollouts on a blocking
    /// thread.
    pub fn blocking_policy(&self, label: String) -> BlockingPolicy {
        BlockingPolicy {
            tx: self.worker().tx.clone(),
            label,
        }
    }
}

/// A queued request.
struct Job {
    observations: Vec<f32>,
    reply: oneshot::Sender<Result<Vec<f32>, String>>,
}

impl Job {
    fn rows(&self) -> usize {
        self.observations.len() / OBS_DIM
    }
}

/// The sending end of a policy's thread; the thread ends when the last one is dropped.
struct PolicyWorker {
    tx: mpsc::Sender<Job>,
}

impl PolicyWorker {
    fn spawn(
        algo: Box<dyn Algorithm>,
        name: String,
        counters: Arc<ServingCounters>,
    ) -> std::io::Result<PolicyWorker> {
        let (tx, rx) = mpsc::channel(WORKER_QUEUE);
        counters.loads.fetch_add(1, Ordering::Relaxed);
        std::thread::Builder::new()
            .name(name)
            .spawn(move || serve_jobs(algo, rx, &counters))?;
        Ok(PolicyWorker { tx })
    }
}

/// The worker loop: every queued request (up to [`MAX_ACT_ROWS`] rows) in one forward pass.
fn serve_jobs(
    mut algo: Box<dyn Algorithm>,
    mut rx: mpsc::Receiver<Job>,
    counters: &ServingCounters,
) {
    // Deterministic acting draws nothing from it; the trait wants one.
    let mut rng = seeded(0);
    let mut carried: Option<Job> = None;
    loop {
        let Some(first) = carried.take().or_else(|| rx.blocking_recv()) else {
            return;
        };
        let mut rows = first.rows();
        let mut jobs = vec![first];
        while rows < MAX_ACT_ROWS {
            match rx.try_recv() {
                Ok(job) if rows + job.rows() > MAX_ACT_ROWS => {
                    carried = Some(job);
                    break;
                }
                Ok(job) => {
                    rows += job.rows();
                    jobs.push(job);
                }
                Err(_) => break,
            }
        }
        let observations: Vec<f32> = if jobs.len() == 1 {
            std::mem::take(&mut jobs[0].observations)
        } else {
            jobs.iter()
                .flat_map(|j| j.observations.iter().copied())
                .collect()
        };
        let sizes: Vec<usize> = if jobs.len() == 1 {
            vec![rows]
        } else {
            jobs.iter().map(Job::rows).collect()
        };
        let mut actions = vec![0.0f32; rows * ACT_DIM];
        let acted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            algo.act(&observations, &mut actions, &mut rng, false)
        }));
        counters.batches.fetch_add(1, Ordering::Relaxed);
        let outcome = match acted {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(format!("acting failed: {e}")),
            Err(_) => Err("acting panicked".to_string()),
        };
        let mut start = 0;
        for (job, n) in jobs.into_iter().zip(sizes) {
            let answer = outcome
                .clone()
                .map(|()| actions[start * ACT_DIM..(start + n) * ACT_DIM].to_vec());
            start += n;
            let _ = job.reply.send(answer);
        }
    }
}

/// A cached policy driven synchronously: for the simulator's rollouts, on a blocking thread.
pub struct BlockingPolicy {
    tx: mpsc::Sender<Job>,
    label: String,
}

impl Policy for BlockingPolicy {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        let failed = |message: String| SimError::Policy {
            policy: self.label.clone(),
            message,
        };
        if actions.len() != input.len() * ACT_DIM {
            return Err(SimError::ActionShape {
                expected: input.len() * ACT_DIM,
                got: actions.len(),
            });
        }
        let (reply, answer) = oneshot::channel();
        self.tx
            .blocking_send(Job {
                observations: input.observations.to_vec(),
                reply,
            })
            .map_err(|_| failed("the policy worker stopped".into()))?;
        let a = answer
            .blocking_recv()
            .map_err(|_| failed("the policy worker dropped the request".into()))?
            .map_err(failed)?;
        actions.copy_from_slice(&a);
        Ok(())
    }
}

impl Manager {
    /// Act (gRPC and REST): the actions of run `id`'s policy that `checkpoint` names (see
    /// [`PolicyChoice`]) for `observations` (N × 9).
    pub async fn act(
        self: &Arc<Self>,
        id: &str,
        observations: Vec<f32>,
        explore: bool,
        checkpoint: &str,
    ) -> Result<ServedActions, ApiError> {
        let choice = PolicyChoice::parse(checkpoint)?;
        let which = match choice {
            PolicyChoice::Checkpoint(which) => which,
            PolicyChoice::Auto | PolicyChoice::Live => {
                if let Some(port) = self.active_port(id) {
                    match port.act(observations.clone(), explore).await {
                        Ok(acted) => {
                            return Ok(ServedActions {
                                actions: acted.actions,
                                checkpoint: "live",
                                updates: acted.version,
                                success_rate: None,
                            })
                        }
                        // The run ended while the request waited (the port's only conflict):
                        // its checkpoints answer.
                        Err(ApiError::Conflict(_)) if choice == PolicyChoice::Auto => {}
                        Err(e) => return Err(e),
                    }
                } else if choice == PolicyChoice::Live {
                    let run = id.to_string();
                    let row = self.blocking(move |m| m.row(&run)).await?;
                    if row.status != super::store::Status::Running {
                        return Err(ApiError::Conflict(format!(
                            "run {id} is {}; only a running run acts live (ask for checkpoint \
                             best or latest)",
                            row.status.as_str()
                        )));
                    }
                    return Err(ApiError::Unavailable(format!(
                        "run {id} is between states; try again"
                    )));
                }
                Which::Best
            }
        };
        // The run and its checkpoint first: an unknown run is NOT_FOUND whatever else is wrong.
        let selection = self.serving.selection(self, id, which).await?;
        check_act(PolicyChoice::Checkpoint(which), explore, &observations)?;
        self.serving.act(id, &selection, observations).await
    }
}

/// What an Act request must satisfy whatever the run: observations N × 9, finite, 1 ≤ N ≤
/// [`MAX_ACT_ROWS`] ([`check_observations`]); no `explore` when a checkpoint acts. (The
/// request-fuzzing harness checks requests with it too.)
pub fn check_act(
    choice: PolicyChoice,
    explore: bool,
    observations: &[f32],
) -> Result<(), ApiError> {
    if let (PolicyChoice::Checkpoint(which), true) = (choice, explore) {
        return Err(ApiError::Invalid(format!(
            "explore needs the live policy of a running run; checkpoint {which} acts \
             deterministically only"
        )));
    }
    check_observations(observations).map_err(ApiError::Invalid)?;
    Ok(())
}

/// `256MiB`, `64k`, `1048576`: a byte count with an optional binary unit (B, KiB/k, MiB/M,
/// GiB/G; case-insensitive).
pub fn parse_bytes(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let value: f64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a size (e.g. 256MiB, 64KiB, 1048576)"))?;
    let scale = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1u64,
        "k" | "kb" | "kib" => 1 << 10,
        "m" | "mb" | "mib" => 1 << 20,
        "g" | "gb" | "gib" => 1 << 30,
        other => return Err(format!("unknown size unit `{other}` (B, KiB, MiB, GiB)")),
    };
    let bytes = value * scale as f64;
    if !(0.0..1e18).contains(&bytes) {
        return Err(format!("`{text}` is out of range"));
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_and_sizes_parse() {
        assert_eq!(PolicyChoice::parse("").unwrap(), PolicyChoice::Auto);
        assert_eq!(PolicyChoice::parse("live").unwrap(), PolicyChoice::Live);
        assert_eq!(
            PolicyChoice::parse(" latest").unwrap(),
            PolicyChoice::Checkpoint(Which::Latest)
        );
        let e = PolicyChoice::parse("newest").unwrap_err();
        assert!(matches!(e, ApiError::Invalid(_)) && e.message().contains("newest"));
        assert_eq!(parse_checkpoint("").unwrap(), Which::Best);
        assert!(parse_checkpoint("live").is_err());
        // The CLI default (`--policy-cache 256MiB`).
        assert_eq!(parse_bytes("256MiB"), Ok(DEFAULT_POLICY_CACHE_BYTES));
        assert_eq!(parse_bytes("64k"), Ok(64 << 10));
        assert_eq!(parse_bytes("1048576"), Ok(1 << 20));
        assert_eq!(parse_bytes("1.5 GiB"), Ok(3 << 29));
        assert!(parse_bytes("lots").is_err());
        assert!(parse_bytes("5 parsecs").is_err());
    }
}
