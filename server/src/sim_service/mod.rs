//! The sim service: the batched simulator served over gRPC (`gyro.sim.v1.Simulator`), with
//! gRPC health checking and reflection, and beside it, on the same port, DeepMind's environment
//! protocol `dm_env_rpc.v1.Environment` over the same batches ([`DmEnvService`]).
//!
//! The wire contract (lifecycle, autoreset, error codes, limits) is documented in
//! `proto/proto/gyro/sim/v1/sim.proto`; this module implements it on `gyro_sim::BatchEnv`.
//!
//! | file | what |
//! |---|---|
//! | `config.rs` | `gyro-server sim`'s options ([`SimArgs`]) and the limits ([`SimConfig`]) |
//! | `service.rs` | [`SimService`]: batches, unary calls, the `Session` stream; [`LocalSession`] |
//! | `dm_env.rs` | [`DmEnvService`]: dm_env_rpc v1 (worlds = batches; the mapping is its doc) |
//! | `mod.rs` | [`serve`] and [`run`] |
//!
//! [`serve`] runs the service on a bound listener until a shutdown future completes; [`run`] is
//! the `gyro-server sim` command around it (signals and the grace period:
//! [`crate::util::shutdown::stop_and_wait`]).

mod config;
mod dm_env;
mod service;

pub use config::{
    step_message_bytes, SimArgs, SimConfig, DEFAULT_MAX_BATCHES, DEFAULT_MAX_INSTANCES,
    DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_MAX_TOTAL_INSTANCES,
};
pub use dm_env::{DmEnvService, ACTION_UID, OBSERVATION_UID, REWARD_UID};
pub use service::{LocalSession, SimService, INLINE_WORK};

use std::future::Future;
use std::time::Duration;

use anyhow::Context;
use gyro_proto::dm_env_rpc::v1::environment_server::EnvironmentServer;
use gyro_proto::sim::v1::simulator_server::SimulatorServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

use crate::util::shutdown::stop_and_wait;

/// How long `gyro-server sim` waits for open calls to finish after a shutdown signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Serves `gyro.sim.v1.Simulator`, `dm_env_rpc.v1.Environment`, gRPC health (SERVING) and
/// reflection on `listener` until `shutdown` completes; then open sessions and streams end,
/// health turns NOT_SERVING, and it returns once the open calls are done.
pub async fn serve<F>(listener: TcpListener, config: SimConfig, shutdown: F) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    config.validate()?;
    let limit = config.max_message_bytes;
    let service = SimService::new(config);
    let dm_env = DmEnvService::new(service.clone());
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SimulatorServer<SimService>>().await;
    health
        .set_serving::<EnvironmentServer<DmEnvService>>()
        .await;
    // Reflection lists what this server serves: the simulator's, dm_env_rpc's and health's.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(gyro_proto::SIM_FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(gyro_proto::DM_ENV_RPC_FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let stopping = service.clone();
    let stopping_dm_env = dm_env.clone();
    let signal = async move {
        shutdown.await;
        tracing::info!("sim service shutting down");
        health
            .set_not_serving::<SimulatorServer<SimService>>()
            .await;
        health
            .set_not_serving::<EnvironmentServer<DmEnvService>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        stopping.begin_shutdown();
        stopping_dm_env.begin_shutdown();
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
        .add_service(
            EnvironmentServer::new(dm_env)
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
        stop_and_wait(std::future::pending(), SHUTDOWN_GRACE, |stop| {
            serve(listener, config, stop.wait())
        })
        .await
    })
}
