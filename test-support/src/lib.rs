//! What the cross-process integration tests (`server/tests/*.rs`, `tests/tests/*.rs`) share:
//! real `gyro-server` processes on loopback and the clients to talk to them.
//!
//! | item | what |
//! |---|---|
//! | [`Spawn`], [`Process`] | start a program (killed on drop) with stdout lines and stderr captured; wait for a printed line |
//! | [`sim`], [`learner`], [`learner_with`] ([`Sim`], [`Learner`]) | a `gyro-server sim` / `learner` (or `up`) on free loopback ports, up once its address is printed and (learner) `/healthz` answers |
//! | [`workspace_binary`] | a workspace binary (e.g. `gyroctl`) built once, next to the test's own profile |
//! | [`grpc_channel`], [`Learner::client`], [`reflected_services`] | a gRPC channel to a URL; a learner's gRPC client; the services a server's reflection lists |
//! | [`Http`], [`Reply`], [`SseEvent`] | a minimal HTTP/1.1 client: GET, POST JSON with a bearer token, raw requests, Server-Sent Events |
//! | [`temp_dir`], [`free_port`] | a fresh temporary directory (removed on drop), a free loopback port |
//!
//! Servers are started with `RUST_LOG=warn` and without `GYRO_TOKEN` unless a test says
//! otherwise; their stderr is kept (and printed when waiting for them fails) rather than mixed
//! into the test's output.

mod http;
mod process;

pub use http::{Http, Reply, SseEvent};
pub use process::{learner, learner_with, sim, workspace_binary, Learner, Process, Sim, Spawn};

/// A gRPC channel to `url` (`http://HOST:PORT`), connected; panics when it cannot connect.
pub async fn grpc_channel(url: &str) -> tonic::transport::Channel {
    tonic::transport::Channel::from_shared(url.to_string())
        .unwrap_or_else(|e| panic!("{url} is not a URL: {e}"))
        .connect()
        .await
        .unwrap_or_else(|e| panic!("cannot connect to {url}: {e}"))
}

/// The services the gRPC server at `url` lists through reflection (`grpc.reflection.v1`).
pub async fn reflected_services(url: &str) -> Vec<String> {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = ServerReflectionClient::new(grpc_channel(url).await)
        .server_reflection_info(tokio_stream::once(request))
        .await
        .expect("reflection answers")
        .into_inner();
    match stream.message().await {
        Ok(Some(reply)) => match reply.message_response {
            Some(MessageResponse::ListServicesResponse(list)) => {
                list.service.into_iter().map(|s| s.name).collect()
            }
            other => panic!("expected a service list, got {other:?}"),
        },
        other => panic!("no reflection answer: {other:?}"),
    }
}

/// A new empty directory under the system's temp dir, named after `name`; removed on drop.
pub fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("gyro-{name}-"))
        .tempdir()
        .expect("a temporary directory")
}

/// A loopback port that was free a moment ago (for programs that cannot bind port 0 and say
/// which port they got).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port()
}
