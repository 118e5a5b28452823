//! Remote actors and run telemetry against real processes on loopback: two `gyro-server sim`
//! servers and a `gyro-server learner` (with a token and `--sim`), driven by the real `gyroctl
//! actor` binary and by tonic / plain HTTP.
//!
//! - a run with `actors=remote` is fed by `gyroctl actor` until it finishes: its replay grows
//!   with the pushed transitions, and its TensorBoard event file holds every stored metric;
//! - bad input on Act and PushTransitions (wrong shapes, NaN, unknown runs, runs that take no
//!   transitions, missing or wrong token) gets the documented gRPC codes or in-band rejections,
//!   and the server keeps serving;
//! - a run stepping on a sim server shows that server `connected` in GetRun and the REST JSON,
//!   and `reconnecting` once the server is killed.

use std::process::Command;
use std::time::{Duration, Instant};

use gyro_learner::tensorboard::{event_files, proto as tb, read_events};
use gyro_proto::learner::v1::{self as pb, learner_client::LearnerClient};
use gyro_test_support::{learner, sim, temp_dir, workspace_binary};
use serde_json::{json, Value};
use tonic::transport::Channel;
use tonic::{Code, Request};

const TOKEN: &str = "s3cret";
const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

fn authed<T>(msg: T, token: Option<&str>) -> Request<T> {
    let mut r = Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

fn spec(online_steps: u64, settings: &[(&str, &str)]) -> pb::RunSpec {
    let mut s: std::collections::HashMap<String, String> = [
        ("hidden", "16x2"),
        ("batch_size", "16"),
        ("eval_trials", "2"),
        ("final_eval_trials", "2"),
        ("eval_every", "0"),
        ("checkpoint_every", "0"),
        ("log_every", "5"),
    ]
    .iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    for (k, v) in settings {
        s.insert(k.to_string(), v.to_string());
    }
    pb::RunSpec {
        algo: "bc".into(),
        dataset: String::new(),
        offline_steps: Some(0),
        online_steps: Some(online_steps),
        seed: Some(3),
        settings: s,
        env_json: String::new(),
    }
}

async fn start(c: &mut LearnerClient<Channel>, spec: pb::RunSpec) -> pb::Run {
    c.start_run(authed(
        pb::StartRunRequest { spec: Some(spec) },
        Some(TOKEN),
    ))
    .await
    .expect("starts")
    .into_inner()
}

async fn get(c: &mut LearnerClient<Channel>, id: &str) -> pb::Run {
    c.get_run(pb::GetRunRequest { id: id.into() })
        .await
        .expect("get")
        .into_inner()
}

/// Polls the run until `done` holds (or panics after `secs`).
async fn wait_for(
    c: &mut LearnerClient<Channel>,
    id: &str,
    secs: u64,
    done: impl Fn(&pb::Run) -> bool,
) -> pb::Run {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let r = get(c, id).await;
        if done(&r) {
            return r;
        }
        assert!(Instant::now() < deadline, "run never got there: {r:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn running(r: &pb::Run) -> bool {
    r.status == pb::RunStatus::Running as i32
}

/// `n` transitions with finite values.
fn batch(run: &str, n: usize) -> pb::TransitionBatch {
    pb::TransitionBatch {
        run_id: run.into(),
        observations: vec![0.1; n * 9],
        actions: vec![0.2; n * 2],
        rewards: vec![-0.5; n],
        next_observations: vec![0.1; n * 9],
        terminals: vec![0; n],
        truncations: vec![0; n],
    }
}

async fn push(
    c: &mut LearnerClient<Channel>,
    batches: Vec<pb::TransitionBatch>,
    token: Option<&str>,
) -> Result<pb::PushTransitionsResponse, tonic::Status> {
    c.push_transitions(authed(tokio_stream::iter(batches), token))
        .await
        .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_feeds_a_remote_run_to_completion_and_bad_input_is_refused() {
    let data = temp_dir("actors-feed");
    let actor_sim = sim(GYRO_SERVER, &[]);
    let mut run_sim = sim(GYRO_SERVER, &[]);
    let run_sim_url = run_sim.url.clone();
    let server = learner(
        GYRO_SERVER,
        data.path(),
        &["--token", TOKEN, "--max-runs", "4", "--sim", &run_sim_url],
    );
    let (grpc, api) = (server.grpc.clone(), server.api());
    let mut c = server.client().await;

    // A run fed by remote actors: 40 steps of 8 transitions, one update per 8 received.
    let a = start(&mut c, spec(40, &[("actors", "remote"), ("num_envs", "8")])).await;
    let a = wait_for(&mut c, &a.id, 30, running).await;
    let actors = a.actors.clone().expect("a running run shows its actors");
    assert_eq!(actors.mode, "remote");
    assert!(a.sims.is_empty(), "a remote-actor run steps no sim: {a:?}");

    let out = Command::new(workspace_binary("gyroctl", "gyroctl"))
        .args([
            "--learner",
            &grpc,
            "--sim",
            &actor_sim.url,
            "--token",
            TOKEN,
        ])
        .args([
            "--json", "actor", "--run", &a.id, "--envs", "8", "--steps", "500",
        ])
        .args(["--explore"])
        .env_remove("GYRO_TOKEN")
        .output()
        .expect("gyroctl runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "gyroctl actor failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Value = serde_json::from_str(stdout.trim()).expect("one JSON summary");
    assert_eq!(summary["run_ended"], true, "{summary}");
    // Batches that reach the run after it ended are rejected in-band (at most the last two).
    let rejected = summary["rejected"].as_u64().unwrap();
    assert!(rejected <= 16, "{summary}");
    if rejected > 0 {
        assert!(
            summary["errors"][0].as_str().unwrap().contains("ended"),
            "{summary}"
        );
    }
    let accepted = summary["accepted"].as_u64().unwrap();
    assert!(accepted >= 320, "{summary}");
    assert!(summary["steps"].as_u64().unwrap() < 500, "{summary}");
    assert!(
        summary["last_policy_version"].as_u64().unwrap() > 0,
        "{summary}"
    );

    let done = wait_for(&mut c, &a.id, 60, |r| {
        r.status != pb::RunStatus::Running as i32
    })
    .await;
    assert_eq!(done.status, pb::RunStatus::Finished as i32, "{done:?}");
    // Every budget step made its update, except the first when it found only 8 < 16 stored
    // (when two batches arrived together it had 16).
    assert_eq!(done.total_steps, 40);
    assert!((39..=40).contains(&done.step), "{done:?}");
    assert!(done.actors.is_none(), "only running runs show live actors");

    // The replay grew with the pushed transitions, step after step.
    let mut w = c
        .watch_run(pb::WatchRunRequest {
            id: a.id.clone(),
            after_seq: 0,
            follow: false,
            keys: vec!["replay/size".into(), "actors/transitions".into()],
        })
        .await
        .unwrap()
        .into_inner();
    let (mut sizes, mut received) = (vec![], vec![]);
    while let Some(m) = w.message().await.unwrap() {
        if let Some(pb::watch_run_response::Item::Event(e)) = m.item {
            match e.key.as_str() {
                "replay/size" => sizes.push(e.value),
                _ => received.push(e.value),
            }
        }
    }
    assert!(sizes.len() >= 3, "{sizes:?}");
    assert!(sizes.windows(2).all(|p| p[0] <= p[1]), "{sizes:?}");
    assert!(*sizes.last().unwrap() >= 320.0, "{sizes:?}");
    assert!(*received.last().unwrap() >= 320.0, "{received:?}");

    // Its TensorBoard file holds every stored event as a scalar (tag, step, value).
    let files = event_files(&data.path().join("runs").join(&a.id));
    assert_eq!(files.len(), 1, "{files:?}");
    let events = read_events(&files[0]).expect("a valid event file");
    assert!(matches!(&events[0].what, Some(tb::What::FileVersion(v)) if v == "brain.Event:2"));
    let scalars: Vec<(String, i64, f32)> = events
        .iter()
        .filter_map(|e| match &e.what {
            Some(tb::What::Summary(s)) => Some((
                s.value[0].tag.clone(),
                e.step,
                s.value[0].simple_value.unwrap(),
            )),
            _ => None,
        })
        .collect();
    assert_eq!(
        scalars.len() as u64,
        done.last_seq,
        "one scalar per metric event"
    );
    let tb_sizes: Vec<f64> = scalars
        .iter()
        .filter(|s| s.0 == "replay/size")
        .map(|s| s.2 as f64)
        .collect();
    assert_eq!(tb_sizes, sizes);
    assert!(scalars.iter().any(|s| s.0 == "eval/success_rate"));

    // Act with the live policy and PushTransitions on a finished run: FAILED_PRECONDITION
    // (its checkpoints still act: server/tests/serving.rs).
    let e = c
        .act(pb::ActRequest {
            run_id: a.id.clone(),
            observations: vec![0.0; 9],
            explore: false,
            checkpoint: "live".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    let e = push(&mut c, vec![batch(&a.id, 2)], Some(TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");

    // A long remote run and a local run stepping on the sim server, both kept running.
    let r = start(&mut c, spec(1_000_000, &[("actors", "remote")])).await;
    let l = start(&mut c, spec(1_000_000, &[("num_envs", "4")])).await;
    wait_for(&mut c, &r.id, 30, running).await;

    // Act: shapes, NaN, unknown runs.
    let act = |id: &str, obs: Vec<f32>| pb::ActRequest {
        run_id: id.into(),
        observations: obs,
        explore: true,
        checkpoint: String::new(),
    };
    let ok = c.act(act(&r.id, vec![0.0; 27])).await.unwrap().into_inner();
    assert_eq!(ok.actions.len(), 6);
    assert!(ok.actions.iter().all(|a| a.is_finite()));
    let mut nan = vec![0.0; 18];
    nan[10] = f32::NAN;
    for (req, code) in [
        (act(&r.id, vec![0.0; 10]), Code::InvalidArgument),
        (act(&r.id, vec![]), Code::InvalidArgument),
        (act(&r.id, nan), Code::InvalidArgument),
        (act(&r.id, vec![0.0; 9 * 16_385]), Code::InvalidArgument),
        (act("run-999", vec![0.0; 9]), Code::NotFound),
        (act("../etc", vec![0.0; 9]), Code::NotFound),
        (act("", vec![0.0; 9]), Code::InvalidArgument),
    ] {
        let e = c.act(req).await.unwrap_err();
        assert_eq!(e.code(), code, "{e:?}");
    }

    // PushTransitions: the token, the run, then in-band rejections of bad batches.
    for token in [None, Some("wrong")] {
        let e = push(&mut c, vec![batch(&r.id, 2)], token)
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}: {e:?}");
    }
    let e = push(&mut c, vec![batch("run-999", 2)], Some(TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    let e = push(&mut c, vec![batch("", 2)], Some(TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    wait_for(&mut c, &l.id, 30, running).await;
    let e = push(&mut c, vec![batch(&l.id, 2)], Some(TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("actors=remote"), "{e:?}");
    let mut short = batch("", 3);
    short.actions.pop();
    let mut non_finite = batch("", 2);
    non_finite.next_observations[4] = f32::INFINITY;
    let mut flag = batch("", 1);
    flag.terminals[0] = 7;
    let reply = push(
        &mut c,
        vec![batch(&r.id, 2), short, non_finite, flag, batch("", 5)],
        Some(TOKEN),
    )
    .await
    .expect("bad batches are rejected in-band");
    assert_eq!((reply.accepted, reply.rejected), (7, 6), "{reply:?}");
    assert_eq!((reply.accepted_batches, reply.rejected_batches), (2, 3));
    assert!(
        reply.errors[0].starts_with("batch 1: actions"),
        "{:?}",
        reply.errors
    );
    assert!(
        reply.errors[1].contains("batch 2: next_observations"),
        "{:?}",
        reply.errors
    );
    assert!(reply.errors[2].contains("0 or 1"), "{:?}", reply.errors);
    let e = push(&mut c, vec![batch(&r.id, 1), batch(&l.id, 1)], Some(TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "one run per stream: {e:?}");
    let shown = get(&mut c, &r.id).await.actors.unwrap();
    assert_eq!(shown.transitions_accepted, 8);
    assert_eq!(shown.transitions_rejected, 6);
    assert!(shown.act_requests >= 1);

    // The REST mirror of Act and of one pushed batch.
    let act_path = format!("/api/runs/{}/act", r.id);
    let acted = api
        .post_json(&act_path, None, &json!({"observations": vec![0.0f32; 18]}))
        .await;
    assert_eq!(acted.status, 200, "{}", acted.body);
    let v = acted.json();
    assert_eq!(v["actions"].as_array().unwrap().len(), 4, "{v}");
    let short = api.post(&act_path, None, r#"{"observations":[1,2]}"#).await;
    assert_eq!(short.status, 400);
    let t = r#"{"observations":[0,0,0,0,0,0,0,0,0],"actions":[0,0],"rewards":[1],"next_observations":[0,0,0,0,0,0,0,0,0],"terminals":[0],"truncations":[1]}"#;
    let path = format!("/api/runs/{}/transitions", r.id);
    assert_eq!(api.post(&path, None, t).await.status, 401);
    let pushed = api.post(&path, Some(TOKEN), t).await;
    assert_eq!(
        (pushed.status, pushed.json()["accepted"].as_u64()),
        (200, Some(1)),
        "{}",
        pushed.body
    );

    // The local run's sim server: connected, in gRPC and REST, then reconnecting once killed.
    let lr = wait_for(&mut c, &l.id, 30, |r| !r.sims.is_empty()).await;
    assert_eq!(lr.sims.len(), 1);
    assert_eq!(lr.sims[0].url, run_sim_url);
    assert_eq!(lr.sims[0].state, "connected", "{lr:?}");
    let rest = api.get(&format!("/api/runs/{}", l.id)).await.json();
    assert_eq!(
        rest["sims"]["servers"][0]["url"],
        run_sim_url.as_str(),
        "{rest}"
    );
    assert_eq!(rest["sims"]["servers"][0]["state"], "connected", "{rest}");
    assert_eq!(rest["sims"]["up"], 1, "{rest}");
    run_sim.kill();
    let lost = wait_for(&mut c, &l.id, 30, |r| {
        r.sims_waiting && r.sims.first().is_some_and(|s| s.state != "connected")
    })
    .await;
    assert_eq!(lost.sims[0].state, "reconnecting", "{lost:?}");
    let rest = api.get(&format!("/api/runs/{}", l.id)).await.json();
    assert_eq!(
        rest["sims"]["servers"][0]["state"], "reconnecting",
        "{rest}"
    );
    assert_eq!(rest["sims"]["waiting"], true, "{rest}");

    // The server still serves: the remote run acts, and both runs stop on request.
    assert_eq!(
        c.act(act(&r.id, vec![0.0; 9]))
            .await
            .unwrap()
            .into_inner()
            .actions
            .len(),
        2
    );
    for id in [&r.id, &l.id] {
        let s = c
            .stop_run(authed(pb::StopRunRequest { id: id.clone() }, Some(TOKEN)))
            .await
            .unwrap()
            .into_inner();
        assert!(
            s.status == pb::RunStatus::Stopped as i32 || s.stop_requested,
            "{s:?}"
        );
    }
}
