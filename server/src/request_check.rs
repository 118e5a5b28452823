//! Untrusted request bytes through the servers' own decoding and validation, with no network: the
//! entry points of the fuzz targets (`fuzz/`, cargo-fuzz) and of the stable-Rust robustness test
//! (`server/tests/request_fuzz.rs`, run in CI).
//!
//! - [`sim_input`]: bytes as a `gyro.sim.v1` `Session` stream (frames of a 2-byte little-endian
//!   length and a `SessionRequest`), or as one unary request, answered by the real session
//!   handler ([`LocalSession`]) on a server with small limits;
//! - [`learner_input`]: bytes as a `gyro.learner.v1` request (protobuf) or as the HTTP API's JSON
//!   run spec, through the same conversion and [`spec::plan`] that `StartRun` / `POST /api/runs`
//!   use before any run exists, or an `ActRequest` through Act's checks that need no run
//!   ([`serving::check_act`]).
//!
//! Every input must come back as a value: an error is a fine answer, a panic is a bug. Besides
//! not panicking, the functions assert the contract's invariants (a response per request with
//! its sequence number, step responses of consistent shapes, no INTERNAL errors for bad input, an
//! accepted spec that plans again to itself), so a fuzzer also finds wrong answers.

use std::path::Path;
use std::sync::OnceLock;

use gyro_proto::learner::v1 as lpb;
use gyro_proto::sim::v1 as spb;
use gyro_sim::OBS_DIM;
use prost::Message;

use crate::learner_service::error::ApiError;
use crate::learner_service::serving;
use crate::learner_service::spec::{self, RunSpec};
use crate::sim_service::{step_message_bytes, LocalSession, SimConfig};

/// Largest batch the fuzzed simulator accepts (small, so that every accepted batch is cheap).
pub const FUZZ_MAX_INSTANCES: usize = 64;

/// The simulator limits the sim harness runs under.
pub fn fuzz_sim_config() -> SimConfig {
    SimConfig {
        max_instances: FUZZ_MAX_INSTANCES,
        max_batches: 4,
        max_total_instances: 2 * FUZZ_MAX_INSTANCES,
        batch_threads: 1,
        max_message_bytes: step_message_bytes(FUZZ_MAX_INSTANCES),
    }
}

/// What one input did (for the tests' coverage checks).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Outcome {
    /// Messages that failed to decode (answered by the transport with INVALID_ARGUMENT).
    pub undecodable: usize,
    /// Requests decoded and answered with a result.
    pub accepted: usize,
    /// Requests decoded and answered with an error.
    pub rejected: usize,
}

/// Splits `data` into frames of a 2-byte little-endian length and that many bytes; a frame cut
/// short by the end of the input is the rest of it.
pub fn frames(mut data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while data.len() >= 2 {
        let len = u16::from_le_bytes([data[0], data[1]]) as usize;
        let rest = &data[2..];
        let take = len.min(rest.len());
        out.push(&rest[..take]);
        data = &rest[take..];
    }
    out
}

/// The inverse of [`frames`], for building inputs.
pub fn frame(messages: &[Vec<u8>]) -> Vec<u8> {
    let mut out = Vec::new();
    for m in messages {
        let len = u16::try_from(m.len()).expect("a frame holds at most 65535 bytes");
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(m);
    }
    out
}

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("a current-thread runtime starts")
    })
}

/// Checks one session answer against the protocol; panics (a fuzz finding) when it is broken.
fn check_sim_answer(req_seq: u64, resp: &spb::SessionResponse, outcome: &mut Outcome) {
    use spb::session_response::Response as A;
    assert_eq!(
        resp.sequence, req_seq,
        "a response carries its request's sequence"
    );
    match resp
        .response
        .as_ref()
        .expect("every response says something")
    {
        A::Error(e) => {
            let code = tonic::Code::from_i32(e.code);
            assert!(
                !matches!(
                    code,
                    tonic::Code::Ok | tonic::Code::Internal | tonic::Code::Unknown
                ),
                "bad input must be a client error, got {code:?}: {}",
                e.message
            );
            assert!(!e.message.is_empty(), "an error says what is wrong");
            outcome.rejected += 1;
        }
        A::Step(s) => {
            let n = s.rewards.len();
            assert!(
                (1..=FUZZ_MAX_INSTANCES).contains(&n),
                "step of {n} instances"
            );
            assert_eq!(s.observations.len(), n * OBS_DIM);
            assert_eq!(
                (s.terminated.len(), s.truncated.len(), s.first.len()),
                (n, n, n)
            );
            assert!(
                s.observations.iter().all(|v| v.is_finite()),
                "observations are finite"
            );
            outcome.accepted += 1;
        }
        A::Created(c) => {
            let specs = c.specs.as_ref().expect("a created batch has specs");
            assert!((1..=FUZZ_MAX_INSTANCES as u32).contains(&specs.count));
            outcome.accepted += 1;
        }
        A::Closed(_) => outcome.accepted += 1,
    }
}

/// One simulator input. The first byte picks the shape: even → the rest is a `Session` stream of
/// framed `SessionRequest`s (see [`frames`]); odd → the rest is one unary request (`CreateBatch`,
/// `Reset`, `Step`, `CloseBatch` by the second byte), answered after a 3-instance batch (id 1)
/// was created, as the unary handlers share the session's code.
pub fn sim_input(data: &[u8]) -> Outcome {
    let mut outcome = Outcome::default();
    let Some((&mode, rest)) = data.split_first() else {
        return outcome;
    };
    let rt = runtime();
    let mut session = LocalSession::new(fuzz_sim_config());
    let mut answer = |req: spb::SessionRequest, outcome: &mut Outcome| {
        let seq = req.sequence;
        let resp = rt.block_on(session.request(req));
        check_sim_answer(seq, &resp, outcome);
    };
    if mode % 2 == 0 {
        for f in frames(rest) {
            match spb::SessionRequest::decode(f) {
                Ok(req) => answer(req, &mut outcome),
                Err(_) => outcome.undecodable += 1,
            }
        }
    } else {
        use spb::session_request::Request as Q;
        let Some((&kind, body)) = rest.split_first() else {
            return outcome;
        };
        let create = spb::SessionRequest {
            sequence: 0,
            request: Some(Q::Create(spb::CreateBatchRequest {
                count: 3,
                seed: 7,
                env_config_json: String::new(),
            })),
        };
        answer(create, &mut Outcome::default());
        let request = match kind % 4 {
            0 => spb::CreateBatchRequest::decode(body).map(Q::Create),
            1 => spb::ResetRequest::decode(body).map(Q::Reset),
            2 => spb::StepRequest::decode(body).map(Q::Step),
            _ => spb::CloseBatchRequest::decode(body).map(Q::Close),
        };
        match request {
            Ok(q) => answer(
                spb::SessionRequest {
                    sequence: 1,
                    request: Some(q),
                },
                &mut outcome,
            ),
            Err(_) => outcome.undecodable += 1,
        }
    }
    assert!(
        session.instances() <= 2 * FUZZ_MAX_INSTANCES,
        "the server's instance limit holds"
    );
    outcome
}

/// A data directory with no dataset files: file datasets are always unknown, so planning reads
/// nothing from disk.
fn no_data_dir() -> &'static Path {
    Path::new("/nonexistent/gyro-request-check")
}

/// Plans a spec as `StartRun` and `POST /api/runs` do; an accepted spec must plan again to
/// itself (the run thread and a restarted server plan the stored spec once more).
fn check_plan(spec: &RunSpec, outcome: &mut Outcome) {
    match spec::plan(spec, no_data_dir()) {
        Ok(plan) => {
            assert!(plan.total_steps() > 0, "an accepted run has work to do");
            let again = spec::plan(&plan.spec, no_data_dir())
                .unwrap_or_else(|e| panic!("the filled-in spec {:?} is refused: {e}", plan.spec));
            assert_eq!(again.spec, plan.spec, "planning is idempotent");
            assert_eq!(again.total_steps(), plan.total_steps());
            outcome.accepted += 1;
        }
        Err(message) => {
            assert!(!message.is_empty(), "an error says what is wrong");
            outcome.rejected += 1;
        }
    }
}

/// One learner input. The first byte picks the decoder: 0 → a `StartRunRequest` (protobuf), as
/// gRPC `StartRun` handles it; 1 → an HTTP `POST /api/runs` JSON body; 7 → an `ActRequest`,
/// through Act's checks that need no run (the `checkpoint` choice, observations, explore);
/// otherwise one of the other request messages (`StopRun`, `GetRun`, `ListRuns`, `WatchRun`,
/// `GetPolicy`), whose only validation is decoding (ids are looked up, not parsed).
pub fn learner_input(data: &[u8]) -> Outcome {
    let mut outcome = Outcome::default();
    let Some((&mode, body)) = data.split_first() else {
        return outcome;
    };
    match mode % 8 {
        0 => match lpb::StartRunRequest::decode(body) {
            Ok(req) => match req.spec {
                Some(s) => match crate::learner_service::grpc::spec_from_pb(s) {
                    Ok(spec) => check_plan(&spec, &mut outcome),
                    Err(_) => outcome.rejected += 1,
                },
                None => outcome.rejected += 1,
            },
            Err(_) => outcome.undecodable += 1,
        },
        1 => match serde_json::from_slice::<RunSpec>(body) {
            Ok(spec) => check_plan(&spec, &mut outcome),
            Err(e) => {
                assert!(!e.to_string().is_empty());
                outcome.undecodable += 1
            }
        },
        7 => match lpb::ActRequest::decode(body) {
            Ok(req) => {
                let checked = serving::PolicyChoice::parse(&req.checkpoint)
                    .and_then(|choice| serving::check_act(choice, req.explore, &req.observations));
                match checked {
                    Ok(()) => outcome.accepted += 1,
                    Err(e) => {
                        assert!(
                            matches!(e, ApiError::Invalid(_)) && !e.message().is_empty(),
                            "bad Act input is INVALID_ARGUMENT with a message: {e:?}"
                        );
                        outcome.rejected += 1;
                    }
                }
            }
            Err(_) => outcome.undecodable += 1,
        },
        m => {
            let decoded = match m {
                2 => lpb::StopRunRequest::decode(body).is_ok(),
                3 => lpb::GetRunRequest::decode(body).is_ok(),
                4 => lpb::ListRunsRequest::decode(body).is_ok(),
                5 => lpb::WatchRunRequest::decode(body).is_ok(),
                _ => lpb::GetPolicyRequest::decode(body).is_ok(),
            };
            if decoded {
                outcome.accepted += 1;
            } else {
                outcome.undecodable += 1;
            }
        }
    }
    outcome
}

/// Well-formed and subtly wrong simulator inputs: the starting corpus of the fuzz target and of
/// the stable test's mutations.
pub fn sim_seeds() -> Vec<Vec<u8>> {
    use spb::session_request::Request as Q;
    let req = |sequence: u64, q: Q| {
        spb::SessionRequest {
            sequence,
            request: Some(q),
        }
        .encode_to_vec()
    };
    let create = |count, json: &str| {
        Q::Create(spb::CreateBatchRequest {
            count,
            seed: 3,
            env_config_json: json.into(),
        })
    };
    let step = |id, actions: Vec<f32>| {
        Q::Step(spb::StepRequest {
            batch_id: id,
            actions,
        })
    };
    let session = |msgs: Vec<Vec<u8>>| {
        let mut v = vec![0u8];
        v.extend(frame(&msgs));
        v
    };
    let mut seeds = vec![
        session(vec![
            req(1, create(2, "")),
            req(2, Q::Reset(spb::ResetRequest { batch_id: 1 })),
            req(3, step(1, vec![0.1, -0.2, 0.3, 0.0])),
            req(4, step(1, vec![0.5; 3])),
            req(5, step(1, vec![f32::NAN, 0.0, 0.0, 0.0])),
            req(6, Q::Close(spb::CloseBatchRequest { batch_id: 1 })),
            req(7, step(1, vec![0.0; 4])),
        ]),
        session(vec![
            req(1, create(1, r#"{"episode_steps": 2, "substeps": 2}"#)),
            req(2, step(1, vec![1.0, -1.0])),
            req(3, step(1, vec![1.0, -1.0])),
            req(4, step(1, vec![1.0, -1.0])),
            req(5, create(0, "")),
            req(6, create(100_000, "")),
            req(7, create(1, "{nope")),
            req(8, create(1, r#"{"episode_step": 3}"#)),
            spb::SessionRequest {
                sequence: 9,
                request: None,
            }
            .encode_to_vec(),
        ]),
        session(vec![
            req(1, create(64, "")),
            req(2, create(64, "")),
            req(3, create(64, "")),
        ]),
    ];
    let unary = |kind: u8, m: Vec<u8>| {
        let mut v = vec![1u8, kind];
        v.extend(m);
        v
    };
    seeds.push(unary(
        0,
        spb::CreateBatchRequest {
            count: 5,
            seed: 1,
            env_config_json: r#"{"randomization": "report"}"#.into(),
        }
        .encode_to_vec(),
    ));
    seeds.push(unary(1, spb::ResetRequest { batch_id: 1 }.encode_to_vec()));
    seeds.push(unary(
        2,
        spb::StepRequest {
            batch_id: 1,
            actions: vec![0.25; 6],
        }
        .encode_to_vec(),
    ));
    seeds.push(unary(
        3,
        spb::CloseBatchRequest { batch_id: 2 }.encode_to_vec(),
    ));
    seeds
}

/// Well-formed and subtly wrong learner inputs (tiny networks, so that planning is cheap).
pub fn learner_seeds() -> Vec<Vec<u8>> {
    let pb_spec = |algo: &str, dataset: &str, off, on, settings: &[(&str, &str)]| {
        let mut v = vec![0u8];
        v.extend(
            lpb::StartRunRequest {
                spec: Some(lpb::RunSpec {
                    algo: algo.into(),
                    dataset: dataset.into(),
                    offline_steps: off,
                    online_steps: on,
                    seed: Some(1),
                    settings: settings
                        .iter()
                        .map(|(k, v)| (k.to_string(), v.to_string()))
                        .collect(),
                    env_json: String::new(),
                }),
            }
            .encode_to_vec(),
        );
        v
    };
    let json = |s: &str| {
        let mut v = vec![1u8];
        v.extend(s.as_bytes());
        v
    };
    vec![
        pb_spec(
            "bc",
            "fl-noisy",
            Some(20),
            None,
            &[("hidden", "16x2"), ("batch_size", "8")],
        ),
        pb_spec(
            "trqam",
            "",
            Some(0),
            Some(30),
            &[("hidden", "8x2"), ("critic_hidden", "8x2")],
        ),
        pb_spec("sac", "", None, Some(10), &[("num_envs", "99999")]),
        pb_spec("bc", "../x", Some(1), None, &[]),
        json(
            r#"{"algo":"bc","dataset":"fl-expert","offline_steps":10,"settings":{"hidden":"16x2","dataset_episodes":2}}"#,
        ),
        json(
            r#"{"algo":"td3","online_steps":5,"settings":{"actor_hidden":"8,8","critic_hidden":"8x1","batch_size":4}}"#,
        ),
        json(r#"{"algo":"bc","settings":{"a":[1]}}"#),
        json(
            r#"{"algo":"fql","online_steps":3,"settings":{"hidden":"8x1","critic_hidden":"8x1","eval_every":"x"}}"#,
        ),
        vec![2, 10, 3, b'a', b'b', b'c'],
        vec![5, 10, 1, b'x', 16, 7, 24, 1],
        vec![6, 10, 1, b'x', 16, 200, 1],
        act(vec![0.5; 18], "", false),
        act(vec![0.5; 9], "best", true),
        act(vec![f32::NAN; 9], "latest", false),
        act(vec![0.0; 10], "live", true),
        act(vec![0.1; 9], "newest", false),
    ]
}

/// A mode-7 seed: an `ActRequest`.
fn act(observations: Vec<f32>, checkpoint: &str, explore: bool) -> Vec<u8> {
    let mut v = vec![7u8];
    v.extend(
        lpb::ActRequest {
            run_id: "run-1".into(),
            observations,
            explore,
            checkpoint: checkpoint.into(),
        }
        .encode_to_vec(),
    );
    v
}
