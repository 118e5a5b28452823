//! dm_env_rpc v1 on `gyro-server sim` as a client sees it: a real server process on loopback,
//! the `dm_env_rpc.v1.Environment/Process` stream through a tonic client of the generated stubs.
//!
//! What is checked: the session of the protocol (create, join with its specs, reset, an episode
//! of 110 steps ending INTERRUPTED, the next sequence), observations and rewards equal to an
//! in-process `gyro_sim::BatchEnv` of the same seed and config bit for bit, every error case
//! with its code and the stream surviving it (a failed request changes nothing), ResetWorld,
//! worlds ending with their stream, the simulator's limits, health and reflection.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use gyro_proto::dm_env_rpc::v1::{self as dm, environment_client::EnvironmentClient};
use gyro_sim::{BatchEnv, EnvConfig, StepBuffers};
use gyro_test_support::{grpc_channel, reflected_services, sim, Sim};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Streaming};

use dm::environment_request::Payload as Q;
use dm::environment_response::Payload as A;
use dm::EnvironmentStateType as State;

const ACTION: u64 = 1;
const OBS: u64 = 1;
const REWARD: u64 = 2;

fn server(extra: &[&str]) -> Sim {
    sim(env!("CARGO_BIN_EXE_gyro-server"), extra)
}

/// One `Process` stream: one request, then its one response.
struct Conn {
    tx: mpsc::Sender<dm::EnvironmentRequest>,
    rx: Streaming<dm::EnvironmentResponse>,
}

impl Conn {
    async fn open(url: &str) -> Conn {
        let (tx, rx) = mpsc::channel(16);
        let mut client = EnvironmentClient::new(grpc_channel(url).await);
        let rx = client
            .process(ReceiverStream::new(rx))
            .await
            .expect("Process opens")
            .into_inner();
        Conn { tx, rx }
    }

    async fn send(&mut self, payload: Option<Q>) -> A {
        self.tx
            .send(dm::EnvironmentRequest { payload })
            .await
            .expect("stream open");
        let r = tokio::time::timeout(Duration::from_secs(30), self.rx.message())
            .await
            .expect("an answer within 30 s")
            .expect("no stream error")
            .expect("the stream stays open");
        r.payload.expect("a response payload")
    }

    async fn ok(&mut self, q: Q) -> A {
        match self.send(Some(q)).await {
            A::Error(e) => panic!("unexpected error {} {}", e.code, e.message),
            a => a,
        }
    }

    /// The request fails with `code`; returns the message.
    async fn err(&mut self, q: Option<Q>, code: Code) -> String {
        match self.send(q).await {
            A::Error(e) => {
                assert_eq!(Code::from_i32(e.code), code, "{}", e.message);
                e.message
            }
            a => panic!("expected {code:?}, got {a:?}"),
        }
    }

    async fn create(&mut self, settings: Settings) -> String {
        match self
            .ok(Q::CreateWorld(dm::CreateWorldRequest { settings }))
            .await
        {
            A::CreateWorld(r) => r.world_name,
            a => panic!("{a:?}"),
        }
    }

    async fn join(&mut self, name: &str) -> dm::ActionObservationSpecs {
        match self.ok(join(name)).await {
            A::JoinWorld(r) => r.specs.expect("specs"),
            a => panic!("{a:?}"),
        }
    }

    async fn step(&mut self, actions: Option<Vec<f32>>, shape: Vec<i32>) -> dm::StepResponse {
        match self.ok(step_request(actions, shape)).await {
            A::Step(s) => s,
            a => panic!("{a:?}"),
        }
    }
}

type Settings = HashMap<String, dm::Tensor>;

fn join(name: &str) -> Q {
    Q::JoinWorld(dm::JoinWorldRequest {
        world_name: name.into(),
        settings: HashMap::new(),
    })
}

fn floats(array: Vec<f32>, shape: Vec<i32>) -> dm::Tensor {
    dm::Tensor {
        payload: Some(dm::tensor::Payload::Floats(dm::tensor::FloatArray {
            array,
        })),
        shape,
    }
}

fn uint(v: u64) -> dm::Tensor {
    dm::Tensor {
        payload: Some(dm::tensor::Payload::Uint64s(dm::tensor::Uint64Array {
            array: vec![v],
        })),
        shape: vec![],
    }
}

fn string(s: &str) -> dm::Tensor {
    dm::Tensor {
        payload: Some(dm::tensor::Payload::Strings(dm::tensor::StringArray {
            array: vec![s.into()],
        })),
        shape: vec![],
    }
}

fn settings(pairs: &[(&str, dm::Tensor)]) -> Settings {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

fn step_request(actions: Option<Vec<f32>>, shape: Vec<i32>) -> Q {
    Q::Step(dm::StepRequest {
        actions: actions
            .map(|a| HashMap::from([(ACTION, floats(a, shape))]))
            .unwrap_or_default(),
        requested_observations: vec![OBS, REWARD],
    })
}

/// Deterministic in-bounds actions for step t.
fn actions(n: usize, t: usize) -> Vec<f32> {
    (0..n)
        .flat_map(|i| {
            let (i, t) = (i as f32, t as f32);
            [(0.3 * t + i).sin(), 0.9 * (0.2 * t + 0.5 * i).cos()]
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn tensor_floats(t: &dm::Tensor) -> &[f32] {
    match &t.payload {
        Some(dm::tensor::Payload::Floats(a)) => &a.array,
        other => panic!("expected floats, got {other:?}"),
    }
}

/// The response carries exactly `local`'s observations and rewards, in the spec's shapes.
fn assert_same(s: &dm::StepResponse, local: &StepBuffers, n: usize, what: &str) {
    let lead: Vec<i32> = if n == 1 { vec![] } else { vec![n as i32] };
    let obs = &s.observations[&OBS];
    let rew = &s.observations[&REWARD];
    assert_eq!(obs.shape, [lead.clone(), vec![9]].concat(), "{what}");
    assert_eq!(rew.shape, lead, "{what}");
    assert_eq!(
        bits(tensor_floats(obs)),
        bits(&local.observations),
        "{what}: observations"
    );
    assert_eq!(
        bits(tensor_floats(rew)),
        bits(&local.rewards),
        "{what}: rewards"
    );
}

fn state(s: &dm::StepResponse) -> State {
    State::try_from(s.state).expect("a known state")
}

fn local_env(json: &str, n: usize, seed: u64) -> BatchEnv {
    BatchEnv::new(EnvConfig::from_json(json).unwrap(), n, seed, 1).unwrap()
}

fn check_specs(specs: &dm::ActionObservationSpecs, n: usize) {
    let lead: Vec<i32> = if n == 1 { vec![] } else { vec![n as i32] };
    assert_eq!(specs.actions.len(), 1);
    let a = &specs.actions[&ACTION];
    assert_eq!(a.name, "action");
    assert_eq!(a.shape, [lead.clone(), vec![2]].concat());
    assert_eq!(a.dtype, dm::DataType::Float as i32);
    let bound =
        |v: &Option<dm::tensor_spec::Value>| match v.as_ref().and_then(|v| v.payload.clone()) {
            Some(dm::tensor_spec::value::Payload::Floats(f)) => f.array,
            other => panic!("expected a float bound, got {other:?}"),
        };
    assert_eq!(bound(&a.min), vec![-1.0]);
    assert_eq!(bound(&a.max), vec![1.0]);
    assert_eq!(specs.observations.len(), 2);
    let o = &specs.observations[&OBS];
    assert_eq!(
        (o.name.as_str(), o.shape.clone(), o.dtype),
        ("observation", [lead.clone(), vec![9]].concat(), 1)
    );
    let r = &specs.observations[&REWARD];
    assert_eq!(
        (r.name.as_str(), r.shape.clone(), r.dtype),
        ("reward", lead, 1)
    );
}

/// Create, join, reset, a full 110-step episode, the next sequence: bit for bit against
/// `BatchEnv` (the ignored action after the end is the autoreset of the reference).
#[tokio::test]
async fn a_session_equals_batch_env_bit_for_bit_across_the_episode_end() {
    let server = server(&[]);
    let mut c = Conn::open(&server.url).await;
    let n = 3;
    let name = c
        .create(settings(&[("seed", uint(42)), ("count", uint(n as u64))]))
        .await;
    let specs = c.join(&name).await;
    check_specs(&specs, n);
    match c.ok(Q::Reset(dm::ResetRequest::default())).await {
        A::Reset(r) => assert_eq!(r.specs.as_ref(), Some(&specs), "Reset resends the specs"),
        a => panic!("{a:?}"),
    }
    let mut local = local_env("", n, 42);
    // The first step of a sequence ignores its actions (here none) and starts the episode.
    let s = c.step(None, vec![]).await;
    assert_eq!(state(&s), State::Running);
    assert_same(&s, local.reset(), n, "first");
    let shape = vec![n as i32, 2];
    for t in 1..=110 {
        let a = actions(n, t);
        let s = c.step(Some(a.clone()), shape.clone()).await;
        let want = if t < 110 {
            State::Running
        } else {
            State::Interrupted
        };
        assert_eq!(state(&s), want, "step {t}");
        let l = local.step(&a).unwrap();
        assert_eq!(
            l.truncated,
            vec![u8::from(t == 110); n],
            "reference, step {t}"
        );
        assert_same(&s, l, n, &format!("step {t}"));
    }
    // After INTERRUPTED the next step's action is ignored and a new sequence starts.
    let s = c.step(Some(vec![0.25; 2 * n]), shape.clone()).await;
    assert_eq!(state(&s), State::Running);
    let l = local.step(&[0.9; 6]).unwrap();
    assert_eq!(l.first, vec![1; n]);
    assert_same(&s, l, n, "next sequence's first");
    for t in 1..=3 {
        let a = actions(n, t + 200);
        let s = c.step(Some(a.clone()), shape.clone()).await;
        assert_eq!(state(&s), State::Running);
        assert_same(&s, local.step(&a).unwrap(), n, "second episode");
    }
    // Reset in the middle of a sequence: the next step starts a new one.
    c.ok(Q::Reset(dm::ResetRequest::default())).await;
    let s = c.step(Some(vec![0.0; 2 * n]), shape.clone()).await;
    assert_eq!(state(&s), State::Running);
    assert_same(&s, local.reset(), n, "after Reset");
    // Only the requested observations come back.
    let s = match c
        .ok(Q::Step(dm::StepRequest {
            actions: HashMap::from([(ACTION, floats(vec![0.1; 2 * n], shape.clone()))]),
            requested_observations: vec![REWARD],
        }))
        .await
    {
        A::Step(s) => s,
        a => panic!("{a:?}"),
    };
    assert_eq!(
        s.observations.keys().copied().collect::<Vec<_>>(),
        vec![REWARD]
    );
    local.step(&[0.1; 6]).unwrap();
    c.ok(Q::LeaveWorld(dm::LeaveWorldRequest {})).await;
    c.ok(Q::LeaveWorld(dm::LeaveWorldRequest {})).await; // a no-op when not joined
    c.ok(Q::DestroyWorld(dm::DestroyWorldRequest {
        world_name: name.clone(),
    }))
    .await;
    c.err(Some(join(&name)), Code::NotFound).await;
}

/// One instance has the plain shapes ([2], [9], []); settings reach the config (episode
/// length, randomization preset), and a broadcast action (one value) fills the shape.
#[tokio::test]
async fn one_instance_settings_and_a_short_randomized_episode() {
    let server = server(&[]);
    let mut c = Conn::open(&server.url).await;
    let json = r#"{"episode_steps": 4}"#;
    let name = c
        .create(settings(&[
            ("seed", uint(9)),
            ("env_config_json", string(json)),
            ("randomization", string("report")),
        ]))
        .await;
    check_specs(&c.join(&name).await, 1);
    let mut cfg = EnvConfig::from_json(json).unwrap();
    cfg.randomization = gyro_sim::Randomization::Report;
    let mut local = BatchEnv::new(cfg, 1, 9, 1).unwrap();
    for episode in 0..2 {
        let s = c.step(None, vec![]).await;
        assert_eq!(state(&s), State::Running);
        let first = if episode == 0 {
            local.reset()
        } else {
            local.step(&[0.0, 0.0]).unwrap()
        };
        assert_same(&s, first, 1, "first");
        for t in 1..=4 {
            let s = c.step(Some(vec![0.5]), vec![2]).await;
            let want = if t < 4 {
                State::Running
            } else {
                State::Interrupted
            };
            assert_eq!(state(&s), want, "episode {episode} step {t}");
            assert_same(&s, local.step(&[0.5, 0.5]).unwrap(), 1, "broadcast step");
        }
    }
    // The same world settings with the preset written in the JSON instead: the same episodes.
    let mut d = Conn::open(&server.url).await;
    let other = d
        .create(settings(&[
            ("seed", uint(9)),
            (
                "env_config_json",
                string(r#"{"episode_steps": 4, "randomization": "report"}"#),
            ),
        ]))
        .await;
    d.join(&other).await;
    let s = d.step(None, vec![]).await;
    let mut again = local_env(r#"{"episode_steps": 4, "randomization": "report"}"#, 1, 9);
    assert_same(&s, again.reset(), 1, "same preset via JSON");
}

/// Every error case: the right code, a message naming the problem, no effect, the stream open.
#[tokio::test]
async fn errors_come_back_in_band_change_nothing_and_the_stream_survives() {
    let server = server(&[]);
    let mut c = Conn::open(&server.url).await;
    // Not joined yet.
    c.err(Some(step_request(None, vec![])), Code::FailedPrecondition)
        .await;
    c.err(
        Some(Q::Reset(dm::ResetRequest::default())),
        Code::FailedPrecondition,
    )
    .await;
    c.err(None, Code::InvalidArgument).await;
    let any = gyro_proto::prost_types::Any {
        type_url: "type.googleapis.com/x.Y".into(),
        value: vec![],
    };
    c.err(Some(Q::Extension(any)), Code::Unimplemented).await;
    // Bad world settings.
    let create = |s: Settings| Some(Q::CreateWorld(dm::CreateWorldRequest { settings: s }));
    let m = c
        .err(create(settings(&[("sed", uint(1))])), Code::InvalidArgument)
        .await;
    assert!(m.contains("`sed`") && m.contains("seed"), "{m}");
    let m = c
        .err(
            create(settings(&[("seed", floats(vec![1.0], vec![]))])),
            Code::InvalidArgument,
        )
        .await;
    assert!(m.contains("seed") && m.contains("integer"), "{m}");
    let m = c
        .err(
            create(settings(&[(
                "env_config_json",
                string(r#"{"episode_step": 5}"#),
            )])),
            Code::InvalidArgument,
        )
        .await;
    assert!(m.contains("episode_step"), "{m}");
    c.err(
        create(settings(&[("env_config_json", uint(3))])),
        Code::InvalidArgument,
    )
    .await;
    let m = c
        .err(
            create(settings(&[("randomization", string("bogus"))])),
            Code::InvalidArgument,
        )
        .await;
    assert!(m.contains("bogus"), "{m}");
    c.err(
        create(settings(&[("count", uint(0))])),
        Code::InvalidArgument,
    )
    .await;
    c.err(
        create(settings(&[("count", uint(100_000))])),
        Code::ResourceExhausted,
    )
    .await;
    // Worlds that do not exist.
    c.err(Some(join("world-999")), Code::NotFound).await;
    c.err(
        Some(Q::DestroyWorld(dm::DestroyWorldRequest {
            world_name: "nope".into(),
        })),
        Code::NotFound,
    )
    .await;
    c.err(
        Some(Q::ResetWorld(dm::ResetWorldRequest {
            world_name: "nope".into(),
            settings: HashMap::new(),
        })),
        Code::NotFound,
    )
    .await;

    let n = 2;
    let name = c
        .create(settings(&[("seed", uint(5)), ("count", uint(n as u64))]))
        .await;
    let m = c
        .err(
            Some(Q::JoinWorld(dm::JoinWorldRequest {
                world_name: name.clone(),
                settings: settings(&[("class", uint(1))]),
            })),
            Code::InvalidArgument,
        )
        .await;
    assert!(m.contains("class"), "{m}");
    c.join(&name).await;
    c.err(Some(join(&name)), Code::FailedPrecondition).await;
    let mut other = Conn::open(&server.url).await;
    let m = other.err(Some(join(&name)), Code::FailedPrecondition).await;
    assert!(m.contains("one join per world"), "{m}");
    c.err(
        Some(Q::Reset(dm::ResetRequest {
            settings: settings(&[("x", uint(1))]),
        })),
        Code::InvalidArgument,
    )
    .await;

    let mut local = local_env("", n, 5);
    let s = c.step(None, vec![]).await;
    assert_same(&s, local.reset(), n, "first");
    // Bad steps in a running sequence: none of them advances the world.
    let shape = vec![n as i32, 2];
    let bad_steps: Vec<(Q, &str)> = vec![
        (step_request(Some(vec![0.0; 3]), vec![3]), "shape"),
        (step_request(Some(vec![0.0; 6]), vec![3, 2]), "shape"),
        (step_request(Some(vec![0.0; 3]), vec![-1, 2]), "variable"),
        (
            step_request(Some(vec![0.0, 0.0, 0.0]), shape.clone()),
            "needs 4",
        ),
        (
            step_request(Some(vec![0.0, f32::NAN, 0.0, 0.0]), shape.clone()),
            "not finite",
        ),
        (
            step_request(Some(vec![0.0, 0.0, f32::INFINITY, 0.0]), shape.clone()),
            "not finite",
        ),
        (
            step_request(Some(vec![0.0, 1.5, 0.0, 0.0]), shape.clone()),
            "bounds",
        ),
        (step_request(None, vec![]), "required"),
        (
            Q::Step(dm::StepRequest {
                actions: HashMap::from([(
                    ACTION,
                    dm::Tensor {
                        payload: Some(dm::tensor::Payload::Doubles(dm::tensor::DoubleArray {
                            array: vec![0.0; 4],
                        })),
                        shape: shape.clone(),
                    },
                )]),
                requested_observations: vec![OBS],
            }),
            "float32",
        ),
        (
            Q::Step(dm::StepRequest {
                actions: HashMap::from([(7, floats(vec![0.0; 4], shape.clone()))]),
                requested_observations: vec![OBS],
            }),
            "action uid 7",
        ),
        (
            Q::Step(dm::StepRequest {
                actions: HashMap::from([(ACTION, floats(vec![0.0; 4], shape.clone()))]),
                requested_observations: vec![OBS, 3],
            }),
            "observation uid 3",
        ),
    ];
    for (q, want) in bad_steps {
        let m = c.err(Some(q), Code::InvalidArgument).await;
        assert!(m.contains(want), "{want:?} in {m:?}");
    }
    // A (-1, 2) variable shape that resolves to the spec is accepted.
    let a = actions(n, 1);
    let s = c.step(Some(a.clone()), vec![-1, 2]).await;
    assert_eq!(state(&s), State::Running);
    assert_same(
        &s,
        local.step(&a).unwrap(),
        n,
        "the first good step after the errors",
    );

    let m = c
        .err(
            Some(Q::DestroyWorld(dm::DestroyWorldRequest {
                world_name: name.clone(),
            })),
            Code::FailedPrecondition,
        )
        .await;
    assert!(m.contains("LeaveWorld"), "{m}");
    let a = actions(n, 2);
    let s = c.step(Some(a.clone()), shape.clone()).await;
    assert_same(
        &s,
        local.step(&a).unwrap(),
        n,
        "still joined after the refusal",
    );
    c.ok(Q::LeaveWorld(dm::LeaveWorldRequest {})).await;
    c.err(Some(step_request(None, vec![])), Code::FailedPrecondition)
        .await;
    // Another connection may destroy a world it did not create.
    other
        .ok(Q::DestroyWorld(dm::DestroyWorldRequest {
            world_name: name.clone(),
        }))
        .await;
    c.err(Some(join(&name)), Code::NotFound).await;
    // Still serving: a new world works on the same stream.
    let again = c.create(HashMap::new()).await;
    c.join(&again).await;
    assert_eq!(state(&c.step(None, vec![]).await), State::Running);
}

/// The simulator's limits apply to worlds, and a world's batch is freed with its stream.
#[tokio::test]
async fn worlds_count_against_the_limits_and_end_with_their_stream() {
    let server = server(&["--max-batches", "1"]);
    let mut a = Conn::open(&server.url).await;
    let name = a.create(HashMap::new()).await;
    let mut b = Conn::open(&server.url).await;
    let m = b
        .err(
            Some(Q::CreateWorld(dm::CreateWorldRequest::default())),
            Code::ResourceExhausted,
        )
        .await;
    assert!(m.contains("limit"), "{m}");
    // b joins a's world and steps it.
    b.join(&name).await;
    assert_eq!(state(&b.step(None, vec![]).await), State::Running);
    drop(a);
    // a's stream ended: its world is destroyed; b is told on its next request, and b can now
    // create one (the batch was freed).
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match b
            .send(Some(step_request(Some(vec![0.0, 0.0]), vec![2])))
            .await
        {
            A::Error(e) => {
                assert_eq!(Code::from_i32(e.code), Code::NotFound, "{}", e.message);
                break;
            }
            A::Step(_) => {}
            other => panic!("{other:?}"),
        }
        assert!(Instant::now() < deadline, "the world outlived its stream");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    b.err(Some(step_request(None, vec![])), Code::FailedPrecondition)
        .await;
    let mine = b.create(HashMap::new()).await;
    b.join(&mine).await;
    assert_eq!(state(&b.step(None, vec![]).await), State::Running);
}

/// ResetWorld: a new seed swaps in a fresh batch; from another connection the running agent
/// gets INTERRUPTED (its last observation again, reward 0) and then the new sequence.
#[tokio::test]
async fn reset_world_reseeds_and_interrupts_the_joined_agent() {
    let server = server(&[]);
    let mut host = Conn::open(&server.url).await;
    let name = host.create(settings(&[("seed", uint(1))])).await;
    let mut agent = Conn::open(&server.url).await;
    agent.join(&name).await;
    let mut old = local_env("", 1, 1);
    assert_same(&agent.step(None, vec![]).await, old.reset(), 1, "first");
    let mut last = None;
    for t in 1..=3 {
        let a = actions(1, t);
        let s = agent.step(Some(a.clone()), vec![2]).await;
        assert_same(&s, old.step(&a).unwrap(), 1, "old seed");
        last = Some(s);
    }
    let reset_world = |seed: Option<u64>, extra: &[(&str, dm::Tensor)]| {
        let mut s = settings(extra);
        if let Some(seed) = seed {
            s.insert("seed".into(), uint(seed));
        }
        Q::ResetWorld(dm::ResetWorldRequest {
            world_name: name.clone(),
            settings: s,
        })
    };
    let m = host
        .err(
            Some(reset_world(Some(7), &[("map", uint(1))])),
            Code::InvalidArgument,
        )
        .await;
    assert!(m.contains("map"), "{m}");
    host.ok(reset_world(Some(7), &[])).await;
    let s = agent.step(Some(vec![0.3, 0.3]), vec![2]).await;
    assert_eq!(state(&s), State::Interrupted);
    let last = last.unwrap();
    assert_eq!(
        bits(tensor_floats(&s.observations[&OBS])),
        bits(tensor_floats(&last.observations[&OBS]))
    );
    assert_eq!(tensor_floats(&s.observations[&REWARD]), &[0.0]);
    let mut new = local_env("", 1, 7);
    let s = agent.step(Some(vec![0.3, 0.3]), vec![2]).await;
    assert_eq!(state(&s), State::Running);
    assert_same(&s, new.reset(), 1, "new seed's first");
    // From the joined connection ResetWorld acts as Reset: the next step starts a sequence.
    match agent.ok(reset_world(None, &[])).await {
        A::ResetWorld(_) => {}
        a => panic!("{a:?}"),
    }
    let s = agent.step(Some(vec![0.3, 0.3]), vec![2]).await;
    assert_eq!(state(&s), State::Running);
    assert_same(&s, new.reset(), 1, "second sequence of the new seed");
}

#[tokio::test]
async fn health_and_reflection_list_the_environment_service() {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient};
    let server = server(&[]);
    let mut health = HealthClient::new(grpc_channel(&server.url).await);
    let r = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "dm_env_rpc.v1.Environment".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.status(), ServingStatus::Serving);
    let names = reflected_services(&server.url).await;
    for want in ["dm_env_rpc.v1.Environment", "gyro.sim.v1.Simulator"] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
}
