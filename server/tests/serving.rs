//! Serving trained controllers, as clients see it: a real `gyro-server learner` on loopback,
//! gRPC (tonic) and REST (hyper), against the library loading the same checkpoints natively.
//!
//! - Act on a finished run answers with exactly the actions of its checkpoint loaded by
//!   `gyro_learner::run::checkpoints`, best and latest, over both APIs; the response says which
//!   checkpoint acted, its update count and its evaluation.
//! - The policy is loaded once (the cache's counters: loads, hits); concurrent requests are
//!   batched and each gets its own rows' actions; a tiny `--policy-cache` evicts.
//! - A running run acts live unless asked for a checkpoint; a newer checkpoint replaces the
//!   cached one.
//! - Bad input: unknown runs, no checkpoint yet, wrong widths, empty, too many rows, non-finite
//!   values, explore with a checkpoint, an unknown checkpoint, a damaged checkpoint.
//! - ExportPolicy over REST and gRPC (and `gyroctl runs export`) gives the bytes of
//!   `gyro_learner::export::onnx_for_run`; `gyroctl runs act` prints the served actions; the
//!   rollout endpoint gives the step scenario of the native policy.
//!
//! Runs are tiny (16×2 networks, batches of 16, 2-trial evaluations) so the file takes seconds.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use gyro_learner::algo::{AlgoPolicy, Algorithm};
use gyro_learner::rng::seeded;
use gyro_learner::run::checkpoints::{self, Which};
use gyro_proto::learner::v1 as pb;
use gyro_test_support::{learner, temp_dir, workspace_binary, Learner};
use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;
use serde_json::{json, Value};
use tonic::Code;

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

/// A tiny BC run: `offline` updates, evaluations every 50, checkpoints every 100.
fn tiny_spec(offline: u64, extra: &[(&str, &str)]) -> Value {
    let mut settings = serde_json::Map::new();
    for (k, v) in [
        ("hidden", "16x2"),
        ("batch_size", "16"),
        ("eval_trials", "2"),
        ("final_eval_trials", "2"),
        ("dataset_episodes", "20"),
        ("log_every", "10"),
        ("eval_every", "50"),
        ("checkpoint_every", "100"),
    ]
    .iter()
    .chain(extra)
    {
        settings.insert(k.to_string(), Value::String(v.to_string()));
    }
    json!({"algo": "bc", "dataset": "fl-noisy", "offline_steps": offline, "seed": 4,
           "settings": settings})
}

async fn start_run(s: &Learner, spec: &Value) -> String {
    let r = s.api().post_json("/api/runs", None, spec).await;
    assert_eq!(r.status, 201, "{}", r.body);
    r.json()["id"].as_str().unwrap().to_string()
}

async fn wait_for(s: &Learner, id: &str, limit: Duration, done: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + limit;
    loop {
        let run = s.api().get(&format!("/api/runs/{id}")).await.json();
        if done(&run) {
            return run;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {id}: {run}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn finished_run(s: &Learner, spec: &Value) -> String {
    let id = start_run(s, spec).await;
    let run = wait_for(s, &id, Duration::from_secs(120), |r| {
        matches!(
            r["status"].as_str(),
            Some("finished" | "failed" | "stopped")
        )
    })
    .await;
    assert_eq!(run["status"], "finished", "{run}");
    id
}

fn run_dir(data: &Path, id: &str) -> PathBuf {
    data.join("runs").join(id)
}

/// Observations like the simulator's, different in every row (`salt` makes sets differ).
fn observations(rows: usize, salt: f32) -> Vec<f32> {
    (0..rows)
        .flat_map(|r| {
            let a = r as f32 * 0.61 + salt;
            [
                a.cos(),
                a.sin(),
                (a * 1.7).sin() * 0.4,
                (a * 0.3).cos(),
                (a * 0.3).sin(),
                (a * 2.3).cos() * 0.2,
                (a * 0.5).sin(),
                (a * 0.9).cos() * 0.5,
                0.5,
            ]
        })
        .collect()
}

/// The checkpoint's actions, loaded natively as the library loads it.
fn native_actions(dir: &Path, which: Which, obs: &[f32]) -> (Vec<f32>, checkpoints::Selected) {
    let (mut algo, _, selected) = checkpoints::load(dir, which).unwrap();
    let mut actions = vec![0.0f32; obs.len() / 9 * 2];
    algo.act(obs, &mut actions, &mut seeded(0), false).unwrap();
    (actions, selected)
}

fn act_request(id: &str, obs: Vec<f32>, checkpoint: &str) -> pb::ActRequest {
    pb::ActRequest {
        run_id: id.into(),
        observations: obs,
        explore: false,
        checkpoint: checkpoint.into(),
    }
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

async fn serving(s: &Learner) -> Value {
    let r = s.api().get("/api/serving").await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.json()
}

/// `gyroctl ARGS` against `s` (with `stdin` piped in): exit code, stdout, stderr.
fn gyroctl(s: &Learner, args: &[&str], stdin: Option<&str>) -> (i32, String, String) {
    use std::io::Write;
    use std::process::{Command, Stdio};
    let mut child = Command::new(workspace_binary("gyroctl", "gyroctl"))
        .args(["--learner", &s.grpc])
        .args(args)
        .env_remove("GYRO_TOKEN")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("gyroctl runs");
    let mut input = child.stdin.take().unwrap();
    input.write_all(stdin.unwrap_or("").as_bytes()).unwrap();
    drop(input);
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// GET `path` with the body as bytes (the test client reads bodies as text).
async fn get_bytes(host: &str, path: &str) -> (u16, hyper::HeaderMap, Vec<u8>) {
    let stream = tokio::net::TcpStream::connect(host).await.unwrap();
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
        .await
        .unwrap();
    tokio::spawn(conn);
    let request = hyper::Request::builder()
        .uri(path)
        .header("host", host)
        .body(Full::new(Bytes::new()))
        .unwrap();
    let response = sender.send_request(request).await.unwrap();
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    let body = response.into_body().collect().await.unwrap().to_bytes();
    (status, headers, body.to_vec())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_run_acts_with_its_checkpoints_exactly_as_they_load_natively() {
    let tmp = temp_dir("serving");
    let data = tmp.path();
    let s = learner(GYRO_SERVER, data, &[]);
    let mut c = s.client().await;
    let id = finished_run(&s, &tiny_spec(300, &[])).await;
    let dir = run_dir(data, &id);
    let obs = observations(5, 0.0);
    let (best, best_sel) = native_actions(&dir, Which::Best, &obs);
    let (latest, latest_sel) = native_actions(&dir, Which::Latest, &obs);
    assert_eq!((best_sel.which, latest_sel.updates), (Which::Best, 300));
    let best_rate = best_sel.report.as_ref().unwrap().success_rate;

    // gRPC, no checkpoint named: a finished run answers with its best checkpoint.
    let a = c
        .act(act_request(&id, obs.clone(), ""))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.actions, best);
    assert_eq!(
        (a.checkpoint.as_str(), a.policy_version),
        ("best", best_sel.updates)
    );
    assert_eq!(a.success_rate, Some(best_rate));
    let l = c
        .act(act_request(&id, obs.clone(), "latest"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(l.actions, latest);
    assert_eq!((l.checkpoint.as_str(), l.policy_version), ("latest", 300));
    // The final checkpoint carries the final evaluation.
    let final_rate =
        s.api().get(&format!("/api/runs/{id}")).await.json()["final_success_rate"].as_f64();
    assert_eq!(l.success_rate, final_rate);

    // REST: the query parameter or the body field.
    let path = format!("/api/runs/{id}/act");
    let r = s
        .api()
        .post_json(
            &format!("{path}?checkpoint=latest"),
            None,
            &json!({"observations": obs}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let v = r.json();
    assert_eq!(floats(&v["actions"]), latest);
    assert_eq!(
        (v["checkpoint"].as_str(), v["policy_version"].as_u64()),
        (Some("latest"), Some(300))
    );
    let v = s
        .api()
        .post_json(
            &path,
            None,
            &json!({"observations": obs, "checkpoint": "best"}),
        )
        .await
        .json();
    assert_eq!(floats(&v["actions"]), best, "{v}");
    assert_eq!(v["success_rate"].as_f64(), Some(best_rate));
    let conflict = s
        .api()
        .post_json(
            &format!("{path}?checkpoint=best"),
            None,
            &json!({"observations": obs, "checkpoint": "latest"}),
        )
        .await;
    assert_eq!(conflict.status, 400, "{}", conflict.body);

    // Loaded once each: the repeated calls were hits.
    let cache = serving(&s).await;
    assert_eq!(cache["loads"], 2, "{cache}");
    assert!(cache["hits"].as_u64().unwrap() >= 2, "{cache}");
    assert_eq!(cache["cached_policies"], 2, "{cache}");
    let metrics = s.api().get("/metrics").await.body;
    assert!(
        metrics.contains("gyro_policy_cache_loads_total 2"),
        "{metrics}"
    );

    // Concurrent requests: batched into fewer forward passes, each answered with its own rows.
    let before = serving(&s).await;
    let sets: Vec<Vec<f32>> = (0..32).map(|k| observations(400, k as f32)).collect();
    let mut tasks = Vec::new();
    for set in &sets {
        let mut client = c.clone();
        let req = act_request(&id, set.clone(), "best");
        tasks.push(tokio::spawn(async move { client.act(req).await }));
    }
    let mut answers = Vec::new();
    for t in tasks {
        answers.push(t.await.unwrap().unwrap().into_inner());
    }
    let (mut algo, _, _) = checkpoints::load(&dir, Which::Best).unwrap();
    for (set, answer) in sets.iter().zip(&answers) {
        let mut expected = vec![0.0f32; 800];
        algo.act(set, &mut expected, &mut seeded(0), false).unwrap();
        assert_eq!(answer.actions.len(), expected.len());
        // Rows share a forward pass with other requests' rows: equal up to float rounding.
        for (x, y) in answer.actions.iter().zip(&expected) {
            assert!((x - y).abs() <= 1e-5, "{x} vs {y}");
        }
    }
    let after = serving(&s).await;
    let delta = |k: &str| after[k].as_u64().unwrap() - before[k].as_u64().unwrap();
    assert_eq!(delta("requests"), 32);
    assert_eq!(delta("rows"), 32 * 400);
    assert!(
        delta("batches") < 32,
        "32 concurrent requests took {} forward passes",
        delta("batches")
    );
    assert_eq!(after["loads"], 2, "no reload: {after}");

    // The step response through the served policy is the native one.
    let r = s
        .api()
        .get(&format!(
            "/api/runs/{id}/rollout?scenario=step&checkpoint=best"
        ))
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let rollout = r.json();
    assert_eq!(rollout["checkpoint"], "best");
    let (mut native, _, _) = checkpoints::load(&dir, Which::Best).unwrap();
    let mut policy = AlgoPolicy {
        algo: native.as_mut() as &mut dyn Algorithm,
        rng: seeded(1),
        label: "native".into(),
    };
    let traj = gyro_sim::Scenario::by_name("step")
        .unwrap()
        .rollout(&mut policy, |_| {})
        .unwrap();
    let served_theta: Vec<f64> = rollout["trajectory"]["theta"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let native_theta = serde_json::to_value(&traj).unwrap()["theta"].clone();
    assert_eq!(served_theta.len(), 441);
    assert_eq!(json!(served_theta), native_theta);
    for bad in ["scenario=nope", "checkpoint=live", "checkpoint=newest"] {
        let r = s.api().get(&format!("/api/runs/{id}/rollout?{bad}")).await;
        assert_eq!(r.status, 400, "{bad}: {}", r.body);
    }

    // The controller card and the baselines on the run's environment.
    let card = s
        .api()
        .get(&format!("/api/runs/{id}/controller"))
        .await
        .json();
    assert_eq!(card["best"]["updates"], best_sel.updates, "{card}");
    assert_eq!(card["latest"]["updates"], 300, "{card}");
    assert!(
        card["latest_evaluation"]["metrics"]["eval/success_rate"].is_number(),
        "{card}"
    );
    let base = s
        .api()
        .get(&format!("/api/baselines?run={id}&trials=4"))
        .await;
    assert_eq!(base.status, 200, "{}", base.body);
    let names: Vec<String> = base.json()["baselines"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["controller"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, gyro_sim::classical::names());
    for bad in ["trials=0", "randomization=sideways", "run=run-99"] {
        let r = s.api().get(&format!("/api/baselines?{bad}")).await;
        assert!(r.status == 400 || r.status == 404, "{bad}: {}", r.body);
    }

    // Export: REST and gRPC give the library's bytes.
    let expected = gyro_learner::export::onnx_for_run(
        &dir,
        Which::Best,
        &gyro_learner::export::ExportOptions::default(),
    )
    .unwrap();
    let (status, headers, bytes) = get_bytes(
        &s.http,
        &format!("/api/runs/{id}/export?format=onnx&checkpoint=best"),
    )
    .await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
    assert_eq!(bytes, expected.bytes);
    assert_eq!(headers["content-type"], "application/octet-stream");
    let name = format!("{id}-bc-{}.onnx", best_sel.updates);
    assert_eq!(
        headers["content-disposition"].to_str().unwrap(),
        format!("attachment; filename=\"{name}\"")
    );
    assert_eq!(headers["x-gyro-checkpoint"], "best");
    let e = c
        .export_policy(pb::ExportPolicyRequest {
            run_id: id.clone(),
            checkpoint: String::new(),
            format: "onnx".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(e.model, expected.bytes);
    assert_eq!(
        (e.checkpoint.as_str(), e.updates, e.algo.as_str()),
        ("best", best_sel.updates, "bc")
    );
    assert_eq!(e.file_name, name);
    let meta: Value = serde_json::from_str(&e.metadata_json).unwrap();
    assert_eq!(meta["gyro.algorithm"], "bc", "{meta}");
    let latest_export = c
        .export_policy(pb::ExportPolicyRequest {
            run_id: id.clone(),
            checkpoint: "latest".into(),
            format: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (latest_export.checkpoint.as_str(), latest_export.updates),
        ("latest", 300)
    );
    for (req, code) in [
        (("run-99", "", "onnx"), Code::NotFound),
        ((id.as_str(), "", "tflite"), Code::InvalidArgument),
        ((id.as_str(), "newest", ""), Code::InvalidArgument),
    ] {
        let err = c
            .export_policy(pb::ExportPolicyRequest {
                run_id: req.0.into(),
                checkpoint: req.1.into(),
                format: req.2.into(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), code, "{req:?}: {err:?}");
    }
    let (status, _, _) = get_bytes(&s.http, &format!("/api/runs/{id}/export?format=zip")).await;
    assert_eq!(status, 400);

    // gyroctl: export to a file, act from an argument and from stdin.
    let out = tmp.path().join("policy.onnx");
    let ctl = gyroctl(
        &s,
        &["runs", "export", &id, "-o", out.to_str().unwrap(), "--json"],
        None,
    );
    assert_eq!(ctl.0, 0, "{ctl:?}");
    let printed: Value = serde_json::from_str(ctl.1.trim()).unwrap();
    assert_eq!(printed["updates"], best_sel.updates, "{printed}");
    assert_eq!(printed["file_name"], name.as_str(), "{printed}");
    assert_eq!(std::fs::read(&out).unwrap(), expected.bytes);
    let rows: Vec<Vec<f32>> = obs.chunks(9).map(<[f32]>::to_vec).collect();
    let rows_json = serde_json::to_string(&rows).unwrap();
    let ctl = gyroctl(
        &s,
        &[
            "runs",
            "act",
            &id,
            "--observations",
            &rows_json,
            "--checkpoint",
            "latest",
            "--json",
        ],
        None,
    );
    assert_eq!(ctl.0, 0, "{ctl:?}");
    let printed: Value = serde_json::from_str(ctl.1.trim()).unwrap();
    let printed_actions: Vec<f32> = printed["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(floats)
        .collect();
    assert_eq!(printed_actions, latest);
    assert_eq!(printed["checkpoint"], "latest");
    let ctl = gyroctl(
        &s,
        &["runs", "act", &id, "--observations", "-"],
        Some(&rows_json),
    );
    assert_eq!(ctl.0, 0, "{ctl:?}");
    let text_rows: Vec<Vec<f32>> = ctl
        .1
        .lines()
        .map(|l| l.split(' ').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(text_rows.concat(), best);
    assert!(ctl.2.contains("best policy"), "{ctl:?}");
    for (args, code, needle) in [
        (
            vec!["runs", "export", "run-99", "-o", "/dev/null"],
            1,
            "NotFound",
        ),
        (
            vec!["runs", "act", &id, "--observations", "[1, 2]"],
            1,
            "multiple of 9",
        ),
        (vec!["runs", "act", &id, "--observations", "{"], 2, "JSON"),
    ] {
        let ctl = gyroctl(&s, &args, None);
        assert_eq!(ctl.0, code, "{args:?}: {ctl:?}");
        assert!(ctl.2.contains(needle), "{args:?}: {ctl:?}");
    }

    // Bad input: each a clear error, naming what is wrong.
    let mut nan = obs.clone();
    nan[12] = f32::NAN;
    for (req, code, needle) in [
        (
            act_request("run-99", obs.clone(), ""),
            Code::NotFound,
            "run-99",
        ),
        (
            act_request("", obs.clone(), ""),
            Code::InvalidArgument,
            "run id",
        ),
        (
            act_request(&id, vec![0.0; 10], ""),
            Code::InvalidArgument,
            "multiple of 9",
        ),
        (
            act_request(&id, vec![], ""),
            Code::InvalidArgument,
            "required",
        ),
        (
            act_request(&id, vec![0.0; 9 * 16_385], "best"),
            Code::InvalidArgument,
            "limit",
        ),
        (
            act_request(&id, nan, "latest"),
            Code::InvalidArgument,
            "non-finite",
        ),
        (
            act_request(&id, obs.clone(), "newest"),
            Code::InvalidArgument,
            "newest",
        ),
        (
            act_request(&id, obs.clone(), "live"),
            Code::FailedPrecondition,
            "finished",
        ),
        (
            pb::ActRequest {
                explore: true,
                ..act_request(&id, obs.clone(), "")
            },
            Code::InvalidArgument,
            "explore",
        ),
    ] {
        let err = c.act(req).await.unwrap_err();
        assert_eq!(err.code(), code, "{err:?}");
        assert!(err.message().contains(needle), "{needle}: {err:?}");
    }
    for (body, status) in [
        (json!({"observations": [1, 2]}), 400),
        (json!({"observations": obs, "explore": true}), 400),
        (json!({"observations": obs, "checkpoint": "live"}), 409),
    ] {
        let r = s.api().post_json(&path, None, &body).await;
        assert_eq!(r.status, status, "{body}: {}", r.body);
    }
    let r = s
        .api()
        .post_json("/api/runs/run-99/act", None, &json!({"observations": obs}))
        .await;
    assert_eq!(r.status, 404, "{}", r.body);

    // A damaged checkpoint: 500 / INTERNAL naming the file; the other checkpoint still serves.
    let damaged = finished_run(&s, &tiny_spec(200, &[])).await;
    let best_dir = run_dir(data, &damaged).join("checkpoints/best");
    let (file_name, file) = checkpoints::policy_files(&best_dir)
        .unwrap()
        .into_iter()
        .find(|(n, _)| n.ends_with(".safetensors"))
        .unwrap();
    let content = std::fs::read(&file).unwrap();
    std::fs::write(&file, &content[..content.len() / 2]).unwrap();
    let err = c
        .act(act_request(&damaged, obs.clone(), "best"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Internal, "{err:?}");
    assert!(err.message().contains(&file_name), "{err:?}");
    let r = s
        .api()
        .post_json(
            &format!("/api/runs/{damaged}/act"),
            None,
            &json!({"observations": obs}),
        )
        .await;
    assert_eq!(r.status, 500, "{}", r.body);
    assert!(serving(&s).await["load_failures"].as_u64().unwrap() >= 2);
    let ok = c
        .act(act_request(&damaged, obs.clone(), "latest"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ok.actions.len(), 10);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_run_acts_live_or_from_checkpoints_that_newer_ones_replace() {
    let tmp = temp_dir("serving-live");
    let data = tmp.path();
    let s = learner(GYRO_SERVER, data, &[]);
    let mut c = s.client().await;
    // Long enough to watch several checkpoints appear.
    let id = start_run(&s, &tiny_spec(10_000_000, &[("eval_every", "100000")])).await;
    wait_for(&s, &id, Duration::from_secs(60), |r| {
        r["status"] == "running"
    })
    .await;
    let obs = observations(3, 0.5);
    let live = c
        .act(act_request(&id, obs.clone(), ""))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (live.checkpoint.as_str(), live.success_rate),
        ("live", None)
    );
    assert_eq!(live.actions.len(), 6);
    let named = c.act(act_request(&id, obs.clone(), "live")).await.unwrap();
    assert_eq!(named.into_inner().checkpoint, "live");

    // A run that writes no checkpoint before it is stopped: acting from one, or exporting it,
    // is "no checkpoint yet" (409), running and stopped alike.
    let bare = start_run(
        &s,
        &tiny_spec(
            10_000_000,
            &[
                ("eval_every", "100000000"),
                ("checkpoint_every", "100000000"),
            ],
        ),
    )
    .await;
    wait_for(&s, &bare, Duration::from_secs(60), |r| {
        r["status"] == "running"
    })
    .await;
    let no_checkpoint = |e: tonic::Status| {
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(
            e.message().contains("no checkpoint yet") && e.message().contains(&bare),
            "{e:?}"
        );
    };
    no_checkpoint(
        c.act(act_request(&bare, obs.clone(), "best"))
            .await
            .unwrap_err(),
    );
    let r = s.api().get(&format!("/api/runs/{bare}/export")).await;
    assert_eq!(r.status, 409, "{}", r.body);
    let stopped = s
        .api()
        .post(&format!("/api/runs/{bare}/stop"), None, "")
        .await;
    assert_eq!(stopped.status, 200, "{}", stopped.body);
    wait_for(&s, &bare, Duration::from_secs(30), |r| {
        r["status"] == "stopped"
    })
    .await;
    no_checkpoint(
        c.act(act_request(&bare, obs.clone(), ""))
            .await
            .unwrap_err(),
    );
    let e = c
        .export_policy(pb::ExportPolicyRequest {
            run_id: bare.clone(),
            checkpoint: String::new(),
            format: String::new(),
        })
        .await
        .unwrap_err();
    no_checkpoint(e);

    // Its latest checkpoint, and a newer one once it is written.
    let first = loop {
        match c.act(act_request(&id, obs.clone(), "latest")).await {
            Ok(a) => break a.into_inner(),
            Err(e) if e.code() == Code::FailedPrecondition => {
                tokio::time::sleep(Duration::from_millis(100)).await
            }
            Err(e) => panic!("{e:?}"),
        }
    };
    assert_eq!(first.checkpoint, "latest");
    assert_eq!(first.policy_version % 100, 0);
    let deadline = Instant::now() + Duration::from_secs(90);
    let newer = loop {
        let a = c
            .act(act_request(&id, obs.clone(), "latest"))
            .await
            .unwrap()
            .into_inner();
        if a.policy_version > first.policy_version {
            break a;
        }
        assert!(Instant::now() < deadline, "no newer checkpoint was served");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let dir = run_dir(data, &id);
    let step = dir.join(format!("checkpoints/step-{:09}", newer.policy_version));
    let mut algo = gyro_learner::algos::registry::from_recorded(
        "bc",
        &gyro_learner::run::read_run_file(&dir).unwrap().algo_config,
    )
    .unwrap();
    algo.load(&step).unwrap();
    let mut expected = vec![0.0f32; 6];
    algo.act(&obs, &mut expected, &mut seeded(0), false)
        .unwrap();
    assert_eq!(newer.actions, expected);
    let cache = serving(&s).await;
    assert!(cache["invalidations"].as_u64().unwrap() >= 1, "{cache}");
    assert_eq!(
        cache["cached_policies"], 1,
        "the superseded one was dropped: {cache}"
    );

    // Still live when nothing is named; explore only there.
    let explored = c
        .act(pb::ActRequest {
            explore: true,
            ..act_request(&id, obs.clone(), "")
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(explored.checkpoint, "live");
    let stop = s
        .api()
        .post(&format!("/api/runs/{id}/stop"), None, "")
        .await;
    assert_eq!(stop.status, 200, "{}", stop.body);
    wait_for(&s, &id, Duration::from_secs(30), |r| {
        r["status"] == "stopped"
    })
    .await;
    // Stopped: its checkpoints answer (best when it has one, else latest).
    let after = c
        .act(act_request(&id, obs.clone(), ""))
        .await
        .unwrap()
        .into_inner();
    assert!(
        matches!(after.checkpoint.as_str(), "best" | "latest"),
        "{after:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_small_policy_cache_evicts_the_least_recently_used_policy() {
    let tmp = temp_dir("serving-evict");
    let data = tmp.path();
    let mut s = learner(GYRO_SERVER, data, &[]);
    let a = finished_run(&s, &tiny_spec(200, &[])).await;
    let b = finished_run(&s, &tiny_spec(200, &[])).await;
    s.kill();
    // Room for one policy, not two.
    let one = checkpoints::policy_bytes(&run_dir(data, &a).join("checkpoints/best")).unwrap();
    let bound = (one * 3 / 2).to_string();
    let s = learner(GYRO_SERVER, data, &["--policy-cache", &bound]);
    let c = s.client().await;
    let obs = observations(2, 1.0);
    let act = |id: String| {
        let req = act_request(&id, obs.clone(), "best");
        let mut c = c.clone();
        async move { c.act(req).await.unwrap().into_inner() }
    };
    let first = act(a.clone()).await;
    act(b.clone()).await;
    let again = act(a.clone()).await;
    assert_eq!(first.actions, again.actions);
    let cache = serving(&s).await;
    assert_eq!(cache["bound_bytes"].as_u64(), Some(one * 3 / 2), "{cache}");
    assert_eq!(cache["loads"], 3, "{cache}");
    assert_eq!(cache["evictions"], 2, "{cache}");
    assert_eq!(cache["cached_policies"], 1, "{cache}");
    assert!(
        cache["cached_bytes"].as_u64().unwrap() <= one * 3 / 2,
        "{cache}"
    );
    // The one cached is served without loading.
    act(a.clone()).await;
    assert_eq!(serving(&s).await["loads"], 3);
}
