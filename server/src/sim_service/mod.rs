//! `sim`: the batched simulator served over gRPC (`gyro.sim.v1.Simulator`).
//!
//! The wire contract (lifecycle, autoreset, error codes, limits) is documented in
//! `proto/proto/gyro/sim/v1/sim.proto`; this module implements it on [`BatchEnv`].
//!
//! All state lives in a [`SimService`] (no globals): a registry of batches, each behind its own
//! mutex so that calls on one batch are applied one at a time while different batches step in
//! parallel. Stepping a large batch runs on tokio's blocking pool so the reactor keeps serving
//! other calls; small batches (at most [`INLINE_WORK`] instance-substeps) step inline, where a
//! thread hop would cost more than the step.
//!
//! [`serve`] runs the service, with gRPC health checking and reflection, on a bound listener
//! until a shutdown future completes; [`run`] is the `gyro-server sim` command around it.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use gyro_proto::sim::v1 as pb;
use gyro_proto::sim::v1::simulator_server::{Simulator, SimulatorServer};
use gyro_sim::{BatchEnv, EnvConfig, SimError, StepBuffers, ACT_DIM, OBS_DIM};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status, Streaming};

/// Default `--max-instances`.
pub const DEFAULT_MAX_INSTANCES: usize = 65_536;
/// Default `--max-batches`.
pub const DEFAULT_MAX_BATCHES: usize = 64;
/// Default `--max-total-instances` (about 200 MB of simulator state).
pub const DEFAULT_MAX_TOTAL_INSTANCES: usize = 1 << 20;
/// Default `--max-message-bytes`: 8 MiB, room for a 65536-instance step (2.8 MB) with margin.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 8 << 20;
/// Batches whose count × substeps is at most this step on the calling task.
pub const INLINE_WORK: usize = 4096;
/// How long `gyro-server sim` waits for open calls to finish after a shutdown signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);
/// Responses a session buffers for a client that does not read them yet.
const SESSION_BUFFER: usize = 64;

/// Arguments of `gyro-server sim`.
#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Address to listen on (port 0: any free port; the chosen address is printed on stdout).
    #[arg(long, env = "GYRO_SIM_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Largest number of instances in one batch.
    #[arg(long, default_value_t = DEFAULT_MAX_INSTANCES)]
    pub max_instances: usize,
    /// Largest number of batches open at once on this server.
    #[arg(long, default_value_t = DEFAULT_MAX_BATCHES)]
    pub max_batches: usize,
    /// Largest number of instances over all open batches.
    #[arg(long, default_value_t = DEFAULT_MAX_TOTAL_INSTANCES)]
    pub max_total_instances: usize,
    /// Threads stepping each batch: 1 steps on one thread, k > 1 on a pool of k per batch, 0 on
    /// a pool shared by all batches (one thread per core).
    #[arg(long, env = "GYRO_SIM_BATCH_THREADS", default_value_t = 1)]
    pub batch_threads: usize,
    /// Largest gRPC message received or sent, in bytes (must fit a max-instances step).
    #[arg(long, default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
}

/// Limits and settings of a [`SimService`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimConfig {
    pub max_instances: usize,
    pub max_batches: usize,
    pub max_total_instances: usize,
    pub batch_threads: usize,
    pub max_message_bytes: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            max_instances: DEFAULT_MAX_INSTANCES,
            max_batches: DEFAULT_MAX_BATCHES,
            max_total_instances: DEFAULT_MAX_TOTAL_INSTANCES,
            batch_threads: 1,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

impl From<&SimArgs> for SimConfig {
    fn from(a: &SimArgs) -> Self {
        SimConfig {
            max_instances: a.max_instances,
            max_batches: a.max_batches,
            max_total_instances: a.max_total_instances,
            batch_threads: a.batch_threads,
            max_message_bytes: a.max_message_bytes,
        }
    }
}

/// Upper bound of the encoded size of an `count`-instance step response, wrapped in a
/// `SessionResponse` (see the limits in sim.proto).
pub fn step_message_bytes(count: usize) -> usize {
    count * (OBS_DIM * 4 + 4 + 3) + 64
}

impl SimConfig {
    /// Checks the limits are consistent: every batch the server accepts can be stepped.
    pub fn validate(&self) -> anyhow::Result<()> {
        let max = gyro_sim::batch::MAX_BATCH;
        anyhow::ensure!(
            (1..=max).contains(&self.max_instances),
            "--max-instances must be in 1..={max}, got {}",
            self.max_instances
        );
        anyhow::ensure!(self.max_batches >= 1, "--max-batches must be at least 1");
        anyhow::ensure!(
            self.max_total_instances >= self.max_instances,
            "--max-total-instances ({}) must be at least --max-instances ({})",
            self.max_total_instances,
            self.max_instances
        );
        anyhow::ensure!(
            self.batch_threads <= 1024,
            "--batch-threads must be at most 1024, got {}",
            self.batch_threads
        );
        let needed = step_message_bytes(self.max_instances);
        anyhow::ensure!(
            self.max_message_bytes >= needed,
            "--max-message-bytes {} is too small for a {}-instance step ({needed} bytes)",
            self.max_message_bytes,
            self.max_instances
        );
        Ok(())
    }
}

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

/// Parses `env_config_json`: empty is the default; unknown top-level keys are errors (a typo
/// would otherwise silently leave a default in place).
fn parse_env_config(json: &str) -> Result<EnvConfig, Status> {
    if json.trim().is_empty() {
        return Ok(EnvConfig::default());
    }
    let value: serde_json::Value = serde_json::from_str(json)
        .map_err(|e| Status::invalid_argument(format!("env_config_json is not JSON: {e}")))?;
    if let (Some(given), Ok(serde_json::Value::Object(known))) = (
        value.as_object(),
        serde_json::to_value(EnvConfig::default()),
    ) {
        if let Some(k) = given.keys().find(|k| !known.contains_key(*k)) {
            let mut names: Vec<&str> = known.keys().map(String::as_str).collect();
            names.sort_unstable();
            return Err(Status::invalid_argument(format!(
                "env_config_json: unknown field `{k}` (known: {})",
                names.join(", ")
            )));
        }
    }
    let config: EnvConfig = serde_json::from_value(value)
        .map_err(|e| Status::invalid_argument(format!("env_config_json: {e}")))?;
    config.validate().map_err(sim_status)?;
    Ok(config)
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
                .map_err(|e| internal(format!("creating the batch failed: {e}")))?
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
                .map_err(|e| internal(format!("stepping batch {id} failed: {e}")))?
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

/// Serves `gyro.sim.v1.Simulator`, gRPC health (SERVING) and reflection on `listener` until
/// `shutdown` completes; then open sessions end, health turns NOT_SERVING, and it returns once
/// the open calls are done.
pub async fn serve<F>(listener: TcpListener, config: SimConfig, shutdown: F) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    config.validate()?;
    let limit = config.max_message_bytes;
    let service = SimService::new(config);
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SimulatorServer<SimService>>().await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(gyro_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let stopping = service.clone();
    let signal = async move {
        shutdown.await;
        tracing::info!("sim service shutting down");
        health
            .set_not_serving::<SimulatorServer<SimService>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        stopping.begin_shutdown();
    };
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        .http2_adaptive_window(Some(true))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(
            SimulatorServer::new(service)
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit),
        )
        .serve_with_incoming_shutdown(incoming, signal)
        .await
        .context("the gRPC server failed")
}

/// `gyro-server sim`: binds, prints `gyro-server sim listening on http://ADDR`, serves until
/// Ctrl-C or SIGTERM (then waits up to 10 s for open calls).
pub fn run(args: SimArgs) -> anyhow::Result<()> {
    let config = SimConfig::from(&args);
    config.validate()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let listener = TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let addr = listener.local_addr()?;
        println!("gyro-server sim listening on http://{addr}");
        tracing::info!(%addr, ?config, "sim service ready");
        let (stop_tx, stop_rx) = watch::channel(false);
        tokio::spawn(async move {
            crate::util::shutdown::signal().await;
            stop_tx.send_replace(true);
        });
        let mut stop = stop_rx.clone();
        let signalled = async move {
            let _ = stop.wait_for(|s| *s).await;
        };
        let mut stop = stop_rx;
        let deadline = async move {
            let _ = stop.wait_for(|s| *s).await;
            tokio::time::sleep(SHUTDOWN_GRACE).await;
        };
        tokio::select! {
            r = serve(listener, config, signalled) => r,
            _ = deadline => {
                tracing::warn!("open calls did not finish within {SHUTDOWN_GRACE:?}; exiting");
                Ok(())
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_limits_fit_a_full_step_in_a_message() {
        SimConfig::default().validate().unwrap();
        assert!(step_message_bytes(DEFAULT_MAX_INSTANCES) < 4 << 20);
        let small = SimConfig {
            max_message_bytes: 1 << 20,
            ..SimConfig::default()
        };
        assert!(small.validate().is_err());
    }

    #[test]
    fn step_message_bound_holds_for_an_encoded_message() {
        for n in [1usize, 7, 1000] {
            let msg = pb::SessionResponse {
                sequence: u64::MAX,
                response: Some(pb::session_response::Response::Step(pb::StepResponse {
                    observations: vec![1.0; n * OBS_DIM],
                    rewards: vec![1.0; n],
                    terminated: vec![1; n],
                    truncated: vec![1; n],
                    first: vec![1; n],
                })),
            };
            let len = prost::Message::encoded_len(&msg);
            assert!(len <= step_message_bytes(n), "{n}: {len}");
        }
    }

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
