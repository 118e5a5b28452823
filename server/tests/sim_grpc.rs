//! `gyro-server sim` as clients see it: real server processes on loopback, real gRPC calls.
//!
//! The protocol tests (lifecycle, autoreset, bit-exact observations, pipelining, in-band errors,
//! isolation between clients, full-size batches, health and reflection) are a conformance suite
//! for any simulator backend: with `GYRO_SIM_CONFORMANCE_URL=http://HOST:PORT` they run against
//! that server instead of a spawned `gyro-server sim` (its observations must equal the `gyro-sim`
//! reference bit for bit, as the protocol requires). The tests that need our own process (flags,
//! limits, SIGTERM, startup checks) always spawn it.

use std::process::Command;
use std::time::{Duration, Instant};

use gyro_proto::sim::v1::{self as pb, simulator_client::SimulatorClient};
use gyro_sim::{BatchEnv, EnvConfig, StepBuffers};
use gyro_test_support::{grpc_channel, reflected_services, sim, Process, Sim};
use pb::session_request::Request as Q;
use pb::session_response::Response as A;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;

/// The server a test talks to: an external backend (conformance runs) or a spawned
/// `gyro-server sim` on a free loopback port, killed when dropped.
struct Server {
    url: String,
    spawned: Option<Sim>,
}

impl Server {
    /// The conformance backend: `GYRO_SIM_CONFORMANCE_URL`, or else a spawned server.
    fn backend() -> Server {
        match std::env::var("GYRO_SIM_CONFORMANCE_URL") {
            Ok(url) if !url.trim().is_empty() => Server {
                url: url.trim().to_string(),
                spawned: None,
            },
            _ => Server::start(&[]),
        }
    }

    /// Always our own `gyro-server sim`, with `extra` options.
    fn start(extra: &[&str]) -> Server {
        let sim = sim(env!("CARGO_BIN_EXE_gyro-server"), extra);
        assert!(sim.url.starts_with("http://127.0.0.1:"), "{}", sim.url);
        Server {
            url: sim.url.clone(),
            spawned: Some(sim),
        }
    }

    fn process(&mut self) -> &mut Process {
        &mut self.spawned.as_mut().expect("a spawned server").process
    }

    async fn channel(&self) -> Channel {
        grpc_channel(&self.url).await
    }

    async fn client(&self) -> SimulatorClient<Channel> {
        SimulatorClient::new(self.channel().await).max_decoding_message_size(16 << 20)
    }
}

fn create(count: u32, seed: u64, json: &str) -> pb::CreateBatchRequest {
    pb::CreateBatchRequest {
        count,
        seed,
        env_config_json: json.to_string(),
    }
}

fn step(batch_id: u64, actions: Vec<f32>) -> pb::StepRequest {
    pb::StepRequest { batch_id, actions }
}

/// Deterministic actions for step t, partly beyond [−1, 1] so clipping is exercised.
fn actions(n: usize, t: usize) -> Vec<f32> {
    (0..n)
        .flat_map(|i| {
            let (i, t) = (i as f32, t as f32);
            [1.3 * (0.3 * t + i).sin(), 1.1 * (0.2 * t + 0.5 * i).cos()]
        })
        .collect()
}

fn local_env(json: &str, n: usize, seed: u64) -> BatchEnv {
    let cfg: EnvConfig = if json.is_empty() {
        EnvConfig::default()
    } else {
        serde_json::from_str(json).unwrap()
    };
    BatchEnv::new(cfg, n, seed, 1).unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The wire response equals the in-process buffers bit for bit.
fn assert_same(wire: &pb::StepResponse, local: &StepBuffers, what: &str) {
    assert_eq!(
        bits(&wire.observations),
        bits(&local.observations),
        "{what}: observations"
    );
    assert_eq!(bits(&wire.rewards), bits(&local.rewards), "{what}: rewards");
    assert_eq!(wire.terminated, local.terminated, "{what}: terminated");
    assert_eq!(wire.truncated, local.truncated, "{what}: truncated");
    assert_eq!(wire.first, local.first, "{what}: first");
}

fn req(sequence: u64, r: Q) -> pb::SessionRequest {
    pb::SessionRequest {
        sequence,
        request: Some(r),
    }
}

fn in_band_error(resp: &pb::SessionResponse) -> (Code, &str) {
    match &resp.response {
        Some(A::Error(e)) => (Code::from_i32(e.code), e.message.as_str()),
        other => panic!("expected an error, got {other:?}"),
    }
}

fn step_of(resp: pb::SessionResponse) -> pb::StepResponse {
    match resp.response {
        Some(A::Step(s)) => s,
        other => panic!("expected a step, got {other:?}"),
    }
}

#[tokio::test]
async fn unary_lifecycle_create_specs_reset_step_close() {
    let server = Server::backend();
    let mut c = server.client().await;
    let created = c
        .create_batch(create(3, 42, ""))
        .await
        .unwrap()
        .into_inner();
    let specs = created.specs.unwrap();
    assert_eq!(
        (specs.count, specs.observation_dim, specs.action_dim),
        (3, 9, 2)
    );
    assert_eq!(specs.observation_low, vec![-1.0; 9]);
    assert_eq!(specs.observation_high, vec![1.0; 9]);
    assert_eq!(specs.action_low, vec![-1.0; 2]);
    assert_eq!(specs.action_high, vec![1.0; 2]);
    assert_eq!(specs.episode_steps, 110);
    assert_eq!(specs.control_period_s, 0.05);
    let id = created.batch_id;
    let reset = c
        .reset(pb::ResetRequest { batch_id: id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reset.observations.len(), 27);
    assert_eq!(reset.rewards, vec![0.0; 3]);
    assert_eq!(reset.first, vec![1; 3]);
    assert_eq!(reset.truncated, vec![0; 3]);
    assert_eq!(reset.terminated, vec![0; 3]);
    let s = c.step(step(id, vec![0.5; 6])).await.unwrap().into_inner();
    assert_eq!(s.observations.len(), 27);
    assert_eq!(s.first, vec![0; 3]);
    assert_eq!(s.truncated, vec![0; 3]);
    assert!(s.rewards.iter().all(|r| r.is_finite()));
    assert!(s.observations.iter().all(|o| (-1.0..=1.0).contains(o)));
    assert_ne!(s.observations, reset.observations);
    c.close_batch(pb::CloseBatchRequest { batch_id: id })
        .await
        .unwrap();
    let e = c.step(step(id, vec![0.5; 6])).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e}");
    let e = c
        .reset(pb::ResetRequest { batch_id: id })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .close_batch(pb::CloseBatchRequest { batch_id: id })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
}

#[tokio::test]
async fn autoreset_over_the_wire_truncates_then_starts_ignoring_the_action() {
    let server = Server::backend();
    let mut c = server.client().await;
    let json = r#"{"episode_steps": 3}"#;
    let a = c
        .create_batch(create(4, 5, json))
        .await
        .unwrap()
        .into_inner();
    let b = c
        .create_batch(create(4, 5, json))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.specs.unwrap().episode_steps, 3);
    let (a, b) = (a.batch_id, b.batch_id);
    for id in [a, b] {
        c.reset(pb::ResetRequest { batch_id: id }).await.unwrap();
    }
    let mut last = None;
    for t in 1..=3 {
        let sa = c.step(step(a, actions(4, t))).await.unwrap().into_inner();
        let sb = c.step(step(b, actions(4, t))).await.unwrap().into_inner();
        assert_eq!(bits(&sa.observations), bits(&sb.observations));
        assert_eq!(sa.first, vec![0; 4], "step {t}");
        assert_eq!(sa.truncated, vec![(t == 3) as u8; 4], "step {t}");
        assert_eq!(sa.terminated, vec![0; 4]);
        last = Some(sa);
    }
    // After truncation the actions are ignored: wildly different ones give the same new episode.
    let sa = c.step(step(a, vec![0.9; 8])).await.unwrap().into_inner();
    let sb = c.step(step(b, vec![-0.9; 8])).await.unwrap().into_inner();
    assert_eq!(sa.first, vec![1; 4]);
    assert_eq!(sa.truncated, vec![0; 4]);
    assert_eq!(sa.rewards, vec![0.0; 4]);
    assert_eq!(bits(&sa.observations), bits(&sb.observations));
    assert_eq!(sa, sb);
    assert_ne!(sa.observations, last.unwrap().observations);
    let mut truncated = Vec::new();
    for t in 5..=7 {
        let s = c.step(step(a, actions(4, t))).await.unwrap().into_inner();
        assert_eq!(s.first, vec![0; 4]);
        truncated.push(s.truncated[0]);
    }
    assert_eq!(truncated, [0, 0, 1], "the next episode is 3 steps too");
}

#[tokio::test]
async fn observations_equal_an_in_process_batch_env_bit_for_bit() {
    let server = Server::backend();
    let mut c = server.client().await;
    let json = r#"{"episode_steps": 7, "randomization": "report", "friction": "table3"}"#;
    let n = 13;
    let id = c
        .create_batch(create(n as u32, 123, json))
        .await
        .unwrap()
        .into_inner()
        .batch_id;
    let mut local = local_env(json, n, 123);
    let wire = c
        .reset(pb::ResetRequest { batch_id: id })
        .await
        .unwrap()
        .into_inner();
    assert_same(&wire, local.reset(), "reset");
    for t in 0..20 {
        let wire = c.step(step(id, actions(n, t))).await.unwrap().into_inner();
        assert_same(
            &wire,
            local.step(&actions(n, t)).unwrap(),
            &format!("step {t}"),
        );
    }
}

#[tokio::test]
async fn session_pipelines_50_steps_in_order() {
    let server = Server::backend();
    let mut c = server.client().await;
    let (tx, rx) = mpsc::channel(128);
    let mut responses = c
        .session(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let n = 6;
    tx.send(req(100, Q::Create(create(n as u32, 77, ""))))
        .await
        .unwrap();
    let created = responses.message().await.unwrap().unwrap();
    assert_eq!(created.sequence, 100);
    let Some(A::Created(created)) = created.response else {
        panic!("{created:?}")
    };
    let id = created.batch_id;
    // Everything sent before anything is read.
    tx.send(req(101, Q::Reset(pb::ResetRequest { batch_id: id })))
        .await
        .unwrap();
    for t in 0..50 {
        tx.send(req(102 + t as u64, Q::Step(step(id, actions(n, t)))))
            .await
            .unwrap();
    }
    let mut local = local_env("", n, 77);
    let first = responses.message().await.unwrap().unwrap();
    assert_eq!(first.sequence, 101);
    assert_same(&step_of(first), local.reset(), "reset");
    for t in 0..50 {
        let r = responses.message().await.unwrap().unwrap();
        assert_eq!(r.sequence, 102 + t as u64, "in order");
        assert_same(
            &step_of(r),
            local.step(&actions(n, t)).unwrap(),
            &format!("step {t}"),
        );
    }
    tx.send(req(152, Q::Close(pb::CloseBatchRequest { batch_id: id })))
        .await
        .unwrap();
    let closed = responses.message().await.unwrap().unwrap();
    assert_eq!(closed.sequence, 152);
    assert!(matches!(closed.response, Some(A::Closed(_))), "{closed:?}");
    drop(tx);
    assert!(
        responses.message().await.unwrap().is_none(),
        "the server ends the stream when the client does"
    );
}

#[tokio::test]
async fn in_band_errors_keep_the_session_open() {
    let server = Server::start(&["--max-instances", "1000"]);
    let mut c = server.client().await;
    let (tx, rx) = mpsc::channel(64);
    let mut responses = c
        .session(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(req(0, Q::Create(create(2, 9, "")))).await.unwrap();
    let Some(A::Created(created)) = responses.message().await.unwrap().unwrap().response else {
        panic!()
    };
    let id = created.batch_id;
    let bad: Vec<(Option<Q>, Code, &str)> = vec![
        (
            Some(Q::Reset(pb::ResetRequest { batch_id: id })),
            Code::Ok,
            "",
        ),
        (
            Some(Q::Step(step(id, vec![0.1, f32::NAN, 0.0, 0.0]))),
            Code::InvalidArgument,
            "not finite",
        ),
        (
            Some(Q::Step(step(id, vec![0.1; 3]))),
            Code::InvalidArgument,
            "expected 4",
        ),
        (
            Some(Q::Step(step(id + 1000, vec![0.1; 4]))),
            Code::NotFound,
            "no batch",
        ),
        (
            Some(Q::Reset(pb::ResetRequest { batch_id: 0 })),
            Code::NotFound,
            "no batch",
        ),
        (
            Some(Q::Close(pb::CloseBatchRequest { batch_id: 424242 })),
            Code::NotFound,
            "no batch",
        ),
        (
            Some(Q::Create(create(2, 1, "{not json"))),
            Code::InvalidArgument,
            "not JSON",
        ),
        (
            Some(Q::Create(create(2, 1, r#"{"episode_step": 3}"#))),
            Code::InvalidArgument,
            "unknown field",
        ),
        (
            Some(Q::Create(create(2, 1, r#"{"substeps": 0}"#))),
            Code::InvalidArgument,
            "substeps",
        ),
        (
            Some(Q::Create(create(0, 1, ""))),
            Code::InvalidArgument,
            "count",
        ),
        (
            Some(Q::Create(create(1001, 1, ""))),
            Code::ResourceExhausted,
            "limit",
        ),
        (None, Code::InvalidArgument, "no request"),
    ];
    // Pipelined: all sent, then all read.
    for (k, (r, _, _)) in bad.iter().enumerate() {
        tx.send(pb::SessionRequest {
            sequence: k as u64 + 1,
            request: r.clone(),
        })
        .await
        .unwrap();
    }
    for (k, (_, code, needle)) in bad.iter().enumerate() {
        let r = responses.message().await.unwrap().unwrap();
        assert_eq!(r.sequence, k as u64 + 1);
        if *code == Code::Ok {
            continue;
        }
        let (got, message) = in_band_error(&r);
        assert_eq!(got, *code, "request {k}: {message}");
        assert!(message.contains(needle), "request {k}: {message}");
    }
    // Still open, and the rejected steps changed nothing.
    let mut local = local_env("", 2, 9);
    local.reset();
    tx.send(req(99, Q::Step(step(id, actions(2, 0)))))
        .await
        .unwrap();
    let r = responses.message().await.unwrap().unwrap();
    assert_eq!(r.sequence, 99);
    assert_same(
        &step_of(r),
        local.step(&actions(2, 0)).unwrap(),
        "after errors",
    );
}

#[tokio::test]
async fn a_second_clients_batch_is_unaffected_and_session_batches_close_with_the_stream() {
    let server = Server::backend();
    let mut good = server.client().await;
    let mut bad = server.client().await;
    let mine = good
        .create_batch(create(4, 11, ""))
        .await
        .unwrap()
        .into_inner()
        .batch_id;
    let mut local = local_env("", 4, 11);
    assert_same(
        &good
            .reset(pb::ResetRequest { batch_id: mine })
            .await
            .unwrap()
            .into_inner(),
        local.reset(),
        "reset",
    );

    let (tx, rx) = mpsc::channel(64);
    let mut responses = bad
        .session(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(req(1, Q::Create(create(3, 1, "")))).await.unwrap();
    let Some(A::Created(theirs)) = responses.message().await.unwrap().unwrap().response else {
        panic!()
    };
    let theirs = theirs.batch_id;
    let attacks = [
        Q::Step(step(mine, vec![f32::INFINITY; 8])),
        Q::Step(step(mine, vec![0.0; 7])),
        Q::Step(step(mine, vec![])),
        Q::Step(step(theirs, vec![f32::NAN; 6])),
        Q::Close(pb::CloseBatchRequest { batch_id: 9999 }),
    ];
    for (k, q) in attacks.into_iter().enumerate() {
        tx.send(req(2 + k as u64, q)).await.unwrap();
        let r = responses.message().await.unwrap().unwrap();
        assert_ne!(in_band_error(&r).0, Code::Ok);
    }
    for t in 0..5 {
        let wire = good
            .step(step(mine, actions(4, t)))
            .await
            .unwrap()
            .into_inner();
        assert_same(&wire, local.step(&actions(4, t)).unwrap(), "good client");
    }
    // The session ends without closing its batch: the server closes it.
    drop(tx);
    drop(responses);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match good.reset(pb::ResetRequest { batch_id: theirs }).await {
            Err(e) if e.code() == Code::NotFound => break,
            _ if Instant::now() < deadline => tokio::time::sleep(Duration::from_millis(20)).await,
            other => panic!("the session's batch outlived it: {other:?}"),
        }
    }
    let wire = good
        .step(step(mine, actions(4, 5)))
        .await
        .unwrap()
        .into_inner();
    assert_same(
        &wire,
        local.step(&actions(4, 5)).unwrap(),
        "after the session",
    );
}

#[tokio::test]
async fn limits_are_reported_with_proper_status_codes() {
    let server = Server::start(&[
        "--max-instances",
        "1000",
        "--max-batches",
        "2",
        "--max-total-instances",
        "1500",
    ]);
    let mut c = server.client().await;
    for count in [u32::MAX, 1001] {
        let e = c.create_batch(create(count, 1, "")).await.unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{count}: {e}");
    }
    let e = c.create_batch(create(0, 1, "")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = c.create_batch(create(1, 1, "[1, 2")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = c
        .create_batch(create(1, 1, r#"{"randomization": "lots"}"#))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    let big = c
        .create_batch(create(1000, 1, ""))
        .await
        .unwrap()
        .into_inner();
    let e = c.create_batch(create(600, 1, "")).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "total instances: {e}");
    let small = c.create_batch(create(2, 1, "")).await.unwrap().into_inner();
    let e = c.create_batch(create(2, 1, "")).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "batch count: {e}");

    c.reset(pb::ResetRequest {
        batch_id: small.batch_id,
    })
    .await
    .unwrap();
    let e = c
        .step(step(small.batch_id, vec![f32::NAN; 4]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = c
        .step(step(small.batch_id, vec![0.0; 5]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    c.close_batch(pb::CloseBatchRequest {
        batch_id: big.batch_id,
    })
    .await
    .unwrap();
    c.create_batch(create(1000, 2, "")).await.unwrap();
}

#[tokio::test]
async fn a_full_size_batch_steps_over_the_wire() {
    let server = Server::backend();
    let mut c = server.client().await;
    let n = 65_536;
    let created = c
        .create_batch(create(n as u32, 3, ""))
        .await
        .unwrap()
        .into_inner();
    let id = created.batch_id;
    let r = c
        .reset(pb::ResetRequest { batch_id: id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.observations.len(), n * 9);
    let s = c
        .step(step(id, vec![0.25; n * 2]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.observations.len(), n * 9);
    assert_eq!(s.first.len(), n);
    assert!(s.observations.iter().all(|o| o.is_finite()));
}

#[tokio::test]
async fn health_reports_serving_and_reflection_lists_the_services() {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient};
    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let server = Server::backend();
    let channel = server.channel().await;
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "gyro.sim.v1.Simulator"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status(), ServingStatus::Serving, "{service:?}");
    }

    let names = reflected_services(&server.url).await;
    for want in ["gyro.sim.v1.Simulator", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
    // Ours lists only what it serves: not the learner's service.
    if server.spawned.is_some() {
        assert!(
            !names.iter().any(|n| n.starts_with("gyro.learner")),
            "{names:?}"
        );
    }
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::FileContainingSymbol(
            "gyro.sim.v1.Simulator".into(),
        )),
    };
    let mut stream = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::FileDescriptorResponse(files)) =
        stream.message().await.unwrap().unwrap().message_response
    else {
        panic!("expected the descriptor of sim.proto")
    };
    assert!(!files.file_descriptor_proto.is_empty());
}

#[cfg(unix)]
#[tokio::test]
async fn sigterm_ends_open_sessions_and_exits_cleanly() {
    let mut server = Server::start(&[]);
    let mut c = server.client().await;
    let (tx, rx) = mpsc::channel(8);
    let mut responses = c
        .session(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(req(1, Q::Create(create(2, 1, "")))).await.unwrap();
    responses.message().await.unwrap().unwrap();
    let status = Command::new("kill")
        .args(["-TERM", &server.process().id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    // The stream ends (cleanly or with a transport error) although the client keeps it open.
    // Generous limits: the suite runs beside other test binaries on two cores.
    let ended = tokio::time::timeout(Duration::from_secs(30), responses.message()).await;
    assert!(!matches!(ended, Ok(Ok(Some(_))) | Err(_)), "{ended:?}");
    let exit = server.process().wait_exit(Duration::from_secs(30));
    assert!(exit.success(), "{exit:?}");
    drop(tx);
}

#[test]
fn inconsistent_limits_are_refused_at_startup() {
    let out = Command::new(env!("CARGO_BIN_EXE_gyro-server"))
        .args([
            "sim",
            "--listen",
            "127.0.0.1:0",
            "--max-message-bytes",
            "1000",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--max-message-bytes"), "{stderr}");
    assert!(out.stdout.is_empty());
}
