//! The learner service — run manager, run store, gRPC (`gyro.learner.v1.Learner`) and HTTP
//! (JSON API, Server-Sent Events, Prometheus, dashboard) in one process.
//!
//! | module | what |
//! |---|---|
//! | [`spec`] | a run's spec and its validation into a training plan |
//! | [`store`] | SQLite (runs and metric events) under `--data DIR` |
//! | [`manager`] | the run manager: state, start / stop / get / list, the queue and scheduler, resume after restart |
//! | [`run_thread`] | a run's thread: preparing and training it, its reports, its metric sink |
//! | [`watch`] | following a run (WatchRun, SSE): stored backlog, then live events |
//! | [`policy`] | GetPolicy: the latest checkpoint's files |
//! | [`serving`] | Act on any run with a checkpoint: the memory-bounded policy cache, batching workers |
//! | [`card`] | the dashboard's controller card: ExportPolicy (ONNX), step-response rollouts, classical baselines |
//! | [`sweeps`] | sweeps of many runs: start, get (with the comparison), list, stop; external workers' reports |
//! | [`views`] | a run as both APIs show it |
//! | [`error`] | [`ApiError`](error::ApiError) and its one mapping to gRPC statuses and HTTP codes |
//! | [`actors`] | the hand-off of Act and PushTransitions to a run's thread |
//! | [`grpc`] | the gRPC service |
//! | [`http`] | the axum router (JSON API, SSE, `/metrics`, `/healthz`, the dashboard) |
//! | [`auth`] | the bearer token |
//!
//! [`serve`] runs both servers on bound listeners until a shutdown future completes;
//! [`serve_until`] adds the process signals and the grace period
//! ([`crate::util::shutdown::stop_and_wait`]); [`run`] is the `gyro-server learner` command
//! around them, and `gyro-server up` reuses them.

pub mod actors;
pub mod auth;
pub mod card;
pub mod error;
pub mod grpc;
pub mod http;
pub mod manager;
pub mod policy;
pub mod run_thread;
pub mod serving;
pub mod spec;
pub mod store;
pub mod sweeps;
pub mod views;
pub mod watch;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use gyro_proto::learner::v1::learner_server::LearnerServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

use auth::Token;
use grpc::LearnerService;
use manager::{Manager, ManagerConfig};

use crate::util::shutdown::{stop_and_wait, stop_channel};

/// Largest gRPC message, in bytes (GetPolicy carries whole networks).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// How long open calls and run threads get to finish after a shutdown signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Arguments of `gyro-server learner` (and the server part of `up`).
#[derive(Args, Debug, Clone)]
pub struct LearnerArgs {
    /// gRPC address (gyro.learner.v1.Learner, health, reflection). Port 0: any free port; the
    /// chosen address is printed on stdout.
    #[arg(long, env = "GYRO_LEARNER_LISTEN", default_value = "127.0.0.1:50052")]
    pub listen: SocketAddr,
    /// HTTP address (JSON API, Server-Sent Events, /metrics, dashboard). Port 0: any free port.
    #[arg(long, env = "GYRO_HTTP", default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// Data directory: runs.sqlite (runs and metrics), runs/ID/ (checkpoints, reports),
    /// datasets/ (dataset files runs may name).
    #[arg(long, env = "GYRO_DATA", default_value = "gyro-data")]
    pub data: PathBuf,
    /// Require `Authorization: Bearer TOKEN` on every change (HTTP POST, gRPC StartRun/StopRun).
    #[arg(long, env = "GYRO_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Runs trained at once; further runs wait as `queued`.
    #[arg(long, env = "GYRO_MAX_RUNS", default_value_t = 2)]
    pub max_runs: usize,
    /// Run every run's online phase on these simulator servers (`gyro-server sim`; repeat for
    /// several, or give a comma-separated list; instances are sharded across them with failover)
    /// instead of in process.
    #[arg(
        long = "sim",
        value_name = "URL",
        env = "GYRO_SIMS",
        value_delimiter = ','
    )]
    pub sim: Vec<String>,
    /// Memory bound of the policies Act keeps loaded from checkpoints (finished runs, or
    /// `checkpoint` best/latest): each is charged its checkpoint's algorithm files, and the least
    /// recently used are unloaded past the bound. A size: 256MiB, 64KiB, 1GiB, bytes.
    #[arg(
        long,
        env = "GYRO_POLICY_CACHE",
        value_name = "SIZE",
        default_value = "256MiB",
        value_parser = serving::parse_bytes
    )]
    pub policy_cache: u64,
}

/// The addresses a started server listens on.
#[derive(Debug, Clone, Copy)]
pub struct Addresses {
    pub grpc: SocketAddr,
    pub http: SocketAddr,
}

/// Opens the store (resuming interrupted runs) and binds both listeners; call [`announce`] when
/// ready to serve.
pub async fn bind(
    args: &LearnerArgs,
) -> anyhow::Result<(Arc<Manager>, TcpListener, TcpListener, Addresses)> {
    let config = ManagerConfig {
        data_dir: args.data.clone(),
        max_runs: args.max_runs,
        sim: args.sim.clone(),
        policy_cache_bytes: args.policy_cache,
    };
    let manager = tokio::task::spawn_blocking(move || Manager::open(config))
        .await
        .context("opening the run store failed")??;
    let grpc = TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    let http = TcpListener::bind(args.http)
        .await
        .with_context(|| format!("cannot listen on {}", args.http))?;
    let addrs = Addresses {
        grpc: grpc.local_addr()?,
        http: http.local_addr()?,
    };
    if args.token.is_none() && !(addrs.grpc.ip().is_loopback() && addrs.http.ip().is_loopback()) {
        eprintln!(
            "warning: listening beyond loopback without --token: anyone who reaches this machine can start and stop runs"
        );
    }
    println!("  data: {}", args.data.display());
    for id in manager.resumed() {
        println!("  resuming {id} from its latest checkpoint");
    }
    Ok((manager, grpc, http, addrs))
}

/// Prints where the server listens, on stdout, the dashboard line last:
/// `learner grpc listening on http://ADDR`, `learner http listening on http://ADDR`,
/// `dashboard: http://ADDR/`.
pub fn announce(addrs: &Addresses) {
    println!("learner grpc listening on http://{}", addrs.grpc);
    println!("learner http listening on http://{}", addrs.http);
    println!("dashboard: http://{}/", addrs.http);
    tracing::info!(?addrs, "learner ready");
}

/// Serves the learner over gRPC on `grpc` and HTTP on `http` until `shutdown` completes; then
/// runs are interrupted (they resume at the next start), watchers end, health turns
/// NOT_SERVING, and it returns once open calls are done.
pub async fn serve<F>(
    manager: Arc<Manager>,
    token: Token,
    grpc: TcpListener,
    http: TcpListener,
    shutdown: F,
) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    // Reflection lists what this server serves: the learner's own descriptors and health's.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(gyro_proto::LEARNER_FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    // Both servers stop on one signal, sent once the run manager and health know.
    let (stop, stopped) = stop_channel();
    let stopping = manager.clone();
    tokio::spawn(async move {
        shutdown.await;
        tracing::info!("learner shutting down");
        stopping.begin_shutdown();
        health
            .set_not_serving::<LearnerServer<LearnerService>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        stop.stop();
    });
    let service = LearnerService::new(manager.clone(), token.clone());
    let grpc_server = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(
            LearnerServer::new(service)
                .max_decoding_message_size(1 << 20)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .serve_with_incoming_shutdown(
            TcpIncoming::from(grpc).with_nodelay(Some(true)),
            stopped.clone().wait(),
        );
    let app = http::router(manager.clone(), token);
    let http_server = axum::serve(http, app).with_graceful_shutdown(stopped.wait());
    let (g, h) = tokio::join!(grpc_server, http_server);
    g.context("the gRPC server failed")?;
    h.context("the HTTP server failed")?;
    Ok(())
}

/// Serves until `shutdown` (or Ctrl-C / SIGTERM), gives open calls [`SHUTDOWN_GRACE`] to
/// finish ([`stop_and_wait`]), then waits as long again for the run threads.
pub async fn serve_until<F>(
    manager: Arc<Manager>,
    token: Token,
    grpc: TcpListener,
    http: TcpListener,
    shutdown: F,
) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    let serving = manager.clone();
    let served = stop_and_wait(shutdown, SHUTDOWN_GRACE, move |stop| {
        serve(serving, token, grpc, http, stop.wait())
    })
    .await;
    manager.begin_shutdown();
    let joined = tokio::task::spawn_blocking(move || manager.join_runs(SHUTDOWN_GRACE))
        .await
        .unwrap_or(false);
    if !joined {
        tracing::warn!(
            "some runs did not stop within {SHUTDOWN_GRACE:?}; they resume at the next start"
        );
    }
    served
}

pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// `gyro-server learner`.
pub fn run(args: LearnerArgs) -> anyhow::Result<()> {
    let token = Token::new(args.token.clone())?;
    runtime()?.block_on(async move {
        println!("gyro-server learner");
        let (manager, grpc, http, addrs) = bind(&args).await?;
        announce(&addrs);
        serve_until(manager, token, grpc, http, std::future::pending()).await
    })
}
