//! [`SimService`]: `gyro.sim.v1.Simulator` on [`BatchEnv`] — the registry of batches, unary
//! calls and the pipelined `Session` stream with in-band errors — and [`LocalSession`], the same
//! session handler without the network.
//!
//! All state lives in a [`SimService`] (no globals): a registry of batches, each behind its own
//! mutex so that calls on one batch are applied one at a time while different batches step in
//! parallel. Stepping a large batch runs on tokio's blocking pool so the reactor keeps serving
//! other calls; small batches (at most [`INLINE_WORK`] instance-substeps) step inline, where a
//! thread hop would cost more than the step.

use std::collections::{HashMap, HashSet};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use gyro_proto::sim::v1 as pb;
use gyro_proto::sim::v1::simulator_server::Simulator;
use gyro_sim::{BatchEnv, EnvConfig, SimError, StepBuffers, ACT_DIM, OBS_DIM};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::config::SimConfig;

/// Batches whose count × substeps is at most this step on the calling task.
pub const INLINE_WORK: usize = 4096;
/// Responses a session buffers for a client that does not read them yet.
const SESSION_BUFFER: usize = 64;

/// One batch and what is needed to step it without taking its lock.
struct Batch {
    env: Mutex<BatchEnv>,
    count: usize,
    /// count × substeps: the cost of one step, in instance-substeps.
    work: usize,
}

#[derive(Default)]
struct Registry {
    batches: HashMap<u64, Arc<Batch>>,
    /// Instances in `batches`.
    instances: usize,
    /// Batches being created (counted against the limits before they exist).
    pending_batches: usize,
    pending_instances: usize,
}

struct Inner {
    config: SimConfig,
    registry: Mutex<Registry>,
    next_id: AtomicU64,
    /// Becomes true when the server shuts down: open sessions end.
    shutdown: watch::Sender<bool>,
}

/// The simulator service: batches by id, and the limits that bound them. Cheap to clone (shared).
#[derive(Clone)]
pub struct SimService {
    inner: Arc<Inner>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The registry holds no invariant a panic could break halfway; keep serving.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn sim_status(e: SimError) -> Status {
    match e {
        SimError::UnknownName { .. }
        | SimError::InvalidConfig(_)
        | SimError::ActionShape { .. }
        | SimError::NonFiniteAction { .. } => Status::invalid_argument(e.to_string()),
        SimError::InvalidBatchSize { .. } => Status::resource_exhausted(e.to_string()),
        SimError::Policy { .. } => internal(e.to_string()),
    }
}

fn internal(message: String) -> Status {
    tracing::error!("internal error: {message}");
    Status::internal(message)
}

/// A step or creation on the blocking pool that did not complete: cancelled (the runtime is
/// shutting down) or panicked (a bug).
fn unfinished(what: &str, e: tokio::task::JoinError) -> Status {
    if e.is_cancelled() {
        Status::cancelled(format!("{what} was cancelled: the server is shutting down"))
    } else {
        internal(format!("{what} failed: {e}"))
    }
}

/// Parses `env_config_json` ([`EnvConfig::from_json`]), naming the field in the error.
fn parse_env_config(json: &str) -> Result<EnvConfig, Status> {
    EnvConfig::from_json(json)
        .map_err(|e| Status::invalid_argument(format!("env_config_json: {e}")))
}

fn specs(count: usize, config: &EnvConfig) -> pb::Specs {
    pb::Specs {
        count: count as u32,
        observation_dim: OBS_DIM as u32,
        action_dim: ACT_DIM as u32,
        observation_low: vec![-1.0; OBS_DIM],
        observation_high: vec![1.0; OBS_DIM],
        action_low: vec![-1.0; ACT_DIM],
        action_high: vec![1.0; ACT_DIM],
        episode_steps: config.episode_steps,
        control_period_s: gyro_sim::params::CONTROL_PERIOD,
    }
}

fn step_response(b: &StepBuffers) -> pb::StepResponse {
    pb::StepResponse {
        observations: b.observations.clone(),
        rewards: b.rewards.clone(),
        terminated: b.terminated.clone(),
        truncated: b.truncated.clone(),
        first: b.first.clone(),
    }
}

/// Releases a creation's reservation if it does not complete.
struct Reservation<'a> {
    inner: &'a Inner,
    count: usize,
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        let mut r = lock(&self.inner.registry);
        r.pending_batches -= 1;
        r.pending_instances -= self.count;
    }
}

impl SimService {
    /// A service with no batches. Call [`SimConfig::validate`] first for a useful error.
    pub fn new(config: SimConfig) -> SimService {
        SimService {
            inner: Arc::new(Inner {
                config,
                registry: Mutex::new(Registry::default()),
                next_id: AtomicU64::new(1),
                shutdown: watch::Sender::new(false),
            }),
        }
    }

    /// Ends open sessions (closing their batches); unary calls are still answered. Call it when
    /// the server begins a graceful shutdown, so long-lived streams do not hold it open.
    pub fn begin_shutdown(&self) {
        self.inner.shutdown.send_replace(true);
    }

    fn config(&self) -> &SimConfig {
        &self.inner.config
    }

    fn batch(&self, id: u64) -> Result<Arc<Batch>, Status> {
        lock(&self.inner.registry)
            .batches
            .get(&id)
            .cloned()
            .ok_or_else(|| Status::not_found(format!("no batch {id} (never created or closed)")))
    }

    /// Creates a batch: checks the request and the limits, then builds it.
    async fn create(&self, req: pb::CreateBatchRequest) -> Result<pb::CreateBatchResponse, Status> {
        let cfg = self.config();
        let count = req.count as usize;
        if count == 0 {
            return Err(Status::invalid_argument("count must be at least 1"));
        }
        if count > cfg.max_instances {
            return Err(Status::resource_exhausted(format!(
                "count {count} exceeds this server's limit of {} instances per batch",
                cfg.max_instances
            )));
        }
        let config = parse_env_config(&req.env_config_json)?;
        let reservation = {
            let mut r = lock(&self.inner.registry);
            if r.batches.len() + r.pending_batches >= cfg.max_batches {
                return Err(Status::resource_exhausted(format!(
                    "this server already holds its limit of {} batches; close one first",
                    cfg.max_batches
                )));
            }
            let held = r.instances + r.pending_instances;
            if held + count > cfg.max_total_instances {
                return Err(Status::resource_exhausted(format!(
                    "{count} more instances would exceed this server's limit of {} (held: {held})",
                    cfg.max_total_instances
                )));
            }
            r.pending_batches += 1;
            r.pending_instances += count;
            Reservation {
                inner: &self.inner,
                count,
            }
        };
        let work = count * config.substeps as usize;
        let spec = specs(count, &config);
        let (threads, seed) = (cfg.batch_threads, req.seed);
        let build = move || BatchEnv::new(config, count, seed, threads);
        let env = if work <= INLINE_WORK {
            build()
        } else {
            tokio::task::spawn_blocking(build)
                .await
                .map_err(|e| unfinished("creating the batch", e))?
        }
        .map_err(sim_status)?;
        let id = self.inner.next_id.fetch_add(1, Ordering::Relaxed);
        let batch = Arc::new(Batch {
            env: Mutex::new(env),
            count,
            work,
        });
        {
            let mut r = lock(&self.inner.registry);
            r.batches.insert(id, batch);
            r.instances += count;
        }
        drop(reservation);
        tracing::debug!(id, count, seed, "batch created");
        Ok(pb::CreateBatchResponse {
            batch_id: id,
            specs: Some(spec),
        })
    }

    /// Runs `f` on a batch's environment, off the reactor when the batch is large.
    async fn with_env<F>(
        &self,
        batch: Arc<Batch>,
        id: u64,
        f: F,
    ) -> Result<pb::StepResponse, Status>
    where
        F: FnOnce(&mut BatchEnv) -> Result<pb::StepResponse, SimError> + Send + 'static,
    {
        let inline = batch.work <= INLINE_WORK;
        let run = move || {
            let mut env = batch
                .env
                .lock()
                .map_err(|_| internal(format!("batch {id} is unusable after a panic")))?;
            f(&mut env).map_err(sim_status)
        };
        if inline {
            run()
        } else {
            tokio::task::spawn_blocking(run)
                .await
                .map_err(|e| unfinished(&format!("stepping batch {id}"), e))?
        }
    }

    async fn reset(&self, req: pb::ResetRequest) -> Result<pb::StepResponse, Status> {
        let batch = self.batch(req.batch_id)?;
        self.with_env(batch, req.batch_id, |env| Ok(step_response(env.reset())))
            .await
    }

    async fn step(&self, req: pb::StepRequest) -> Result<pb::StepResponse, Status> {
        let batch = self.batch(req.batch_id)?;
        let expected = batch.count * ACT_DIM;
        if req.actions.len() != expected {
            // Checked here too so a wrong shape never waits for the batch's lock.
            return Err(sim_status(SimError::ActionShape {
                expected,
                got: req.actions.len(),
            }));
        }
        let actions = req.actions;
        self.with_env(batch, req.batch_id, move |env| {
            env.step(&actions).map(step_response)
        })
        .await
    }

    fn close(&self, id: u64) -> Result<(), Status> {
        let mut r = lock(&self.inner.registry);
        match r.batches.remove(&id) {
            Some(b) => {
                r.instances -= b.count;
                tracing::debug!(id, "batch closed");
                Ok(())
            }
            None => Err(Status::not_found(format!(
                "no batch {id} (never created or already closed)"
            ))),
        }
    }

    /// Answers one session request; errors become in-band responses.
    async fn session_request(
        &self,
        req: pb::SessionRequest,
        owned: &mut SessionBatches,
    ) -> pb::SessionResponse {
        use pb::session_request::Request as Q;
        use pb::session_response::Response as A;
        let result = match req.request {
            Some(Q::Create(c)) => self.create(c).await.map(|r| {
                owned.ids.insert(r.batch_id);
                A::Created(r)
            }),
            Some(Q::Reset(r)) => self.reset(r).await.map(A::Step),
            Some(Q::Step(s)) => self.step(s).await.map(A::Step),
            Some(Q::Close(c)) => self.close(c.batch_id).map(|()| {
                owned.ids.remove(&c.batch_id);
                A::Closed(pb::CloseBatchResponse {})
            }),
            None => Err(Status::invalid_argument(
                "SessionRequest has no request set (create, reset, step or close)",
            )),
        };
        pb::SessionResponse {
            sequence: req.sequence,
            response: Some(result.unwrap_or_else(|s| {
                A::Error(pb::Error {
                    code: s.code() as i32,
                    message: s.message().to_string(),
                })
            })),
        }
    }

    /// Serves one session stream until the client ends it, drops it, or the server shuts down.
    async fn run_session(
        self,
        mut inbound: Streaming<pb::SessionRequest>,
        tx: mpsc::Sender<Result<pb::SessionResponse, Status>>,
    ) {
        let mut shutdown = self.inner.shutdown.subscribe();
        let mut owned = SessionBatches {
            service: self.clone(),
            ids: HashSet::new(),
        };
        loop {
            let next = tokio::select! {
                m = inbound.message() => m,
                _ = shutdown.wait_for(|s| *s) => break,
            };
            let req = match next {
                Ok(Some(req)) => req,
                Ok(None) => break,
                Err(status) => {
                    tracing::debug!("session stream ended: {status}");
                    break;
                }
            };
            let resp = self.session_request(req, &mut owned).await;
            tokio::select! {
                sent = tx.send(Ok(resp)) => if sent.is_err() { break },
                _ = shutdown.wait_for(|s| *s) => break,
            }
        }
    }
}

/// The batches a session created; closed when the session ends, however it ends.
struct SessionBatches {
    service: SimService,
    ids: HashSet<u64>,
}

impl Drop for SessionBatches {
    fn drop(&mut self) {
        for id in self.ids.drain() {
            let _ = self.service.close(id);
        }
    }
}

/// A `Session` stream without the network: requests go straight to [`SimService`]'s session
/// handler, in order, exactly as the gRPC stream applies them; the batches it creates close when
/// it is dropped. For tests and fuzzing of the request path (see `request_check`).
pub struct LocalSession {
    service: SimService,
    owned: SessionBatches,
}

impl LocalSession {
    /// A session on a new service with these limits (call [`SimConfig::validate`] first).
    pub fn new(config: SimConfig) -> LocalSession {
        let service = SimService::new(config);
        LocalSession {
            owned: SessionBatches {
                service: service.clone(),
                ids: HashSet::new(),
            },
            service,
        }
    }

    /// Answers one request as the stream would (errors in-band). Large batches step on tokio's
    /// blocking pool, so call it inside a tokio runtime.
    pub async fn request(&mut self, req: pb::SessionRequest) -> pb::SessionResponse {
        self.service.session_request(req, &mut self.owned).await
    }

    /// Instances held by open batches on this session's service.
    pub fn instances(&self) -> usize {
        lock(&self.service.inner.registry).instances
    }
}

type SessionStream = Pin<Box<dyn Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Simulator for SimService {
    async fn create_batch(
        &self,
        request: Request<pb::CreateBatchRequest>,
    ) -> Result<Response<pb::CreateBatchResponse>, Status> {
        self.create(request.into_inner()).await.map(Response::new)
    }

    async fn reset(
        &self,
        request: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        SimService::reset(self, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn step(
        &self,
        request: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        SimService::step(self, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn close_batch(
        &self,
        request: Request<pb::CloseBatchRequest>,
    ) -> Result<Response<pb::CloseBatchResponse>, Status> {
        self.close(request.into_inner().batch_id)?;
        Ok(Response::new(pb::CloseBatchResponse {}))
    }

    type SessionStream = SessionStream;

    async fn session(
        &self,
        request: Request<Streaming<pb::SessionRequest>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let (tx, rx) = mpsc::channel(SESSION_BUFFER);
        tokio::spawn(self.clone().run_session(request.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_config_json_rejects_typos_and_accepts_partial_objects() {
        assert_eq!(parse_env_config("").unwrap(), EnvConfig::default());
        assert_eq!(
            parse_env_config(r#"{"episode_steps": 5}"#)
                .unwrap()
                .episode_steps,
            5
        );
        let e = parse_env_config(r#"{"episode_step": 5}"#).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("episode_step"), "{}", e.message());
        let e = parse_env_config("{nope").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        let e = parse_env_config(r#"{"episode_steps": 0}"#).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
    }
}
