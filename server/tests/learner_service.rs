//! `gyro-server learner` and `gyro-server up` as clients see them: real server processes on
//! loopback, driven by the real `gyroctl` binary, by plain HTTP/1.1 requests (hyper) and by gRPC
//! (tonic) — including a SIGKILL in the middle of a run and bad input on every boundary.
//!
//! Runs are tiny (16×2 networks, batches of 16, 20-episode datasets, 2 evaluation trials) so
//! the whole file takes seconds.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gyro_proto::learner::v1 as pb;
use gyro_test_support::{
    learner, reflected_services, temp_dir, workspace_binary, Learner, Spawn, SseEvent,
};
use serde_json::{json, Value};
use tonic::Code;

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

const TINY: &[(&str, &str)] = &[
    ("hidden", "16x2"),
    ("batch_size", "16"),
    ("eval_trials", "2"),
    ("final_eval_trials", "2"),
    ("dataset_episodes", "20"),
    ("log_every", "10"),
];

fn tiny_settings(extra: &[(&str, &str)]) -> Value {
    let mut m = serde_json::Map::new();
    for (k, v) in TINY.iter().chain(extra) {
        m.insert(k.to_string(), Value::String(v.to_string()));
    }
    Value::Object(m)
}

fn tiny_set_args(extra: &[&str]) -> Vec<String> {
    let mut v = vec!["--set".to_string()];
    v.extend(TINY.iter().map(|(k, val)| format!("{k}={val}")));
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn gyroctl_binary() -> std::path::PathBuf {
    workspace_binary("gyroctl", "gyroctl")
}

struct Ctl {
    code: i32,
    stdout: String,
    stderr: String,
}

fn gyroctl(server: &Learner, args: &[&str]) -> Ctl {
    let out = Command::new(gyroctl_binary())
        .args(["--learner", &server.grpc])
        .args(args)
        .env_remove("GYRO_TOKEN")
        .output()
        .expect("gyroctl runs");
    Ctl {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn ok_json(c: &Ctl) -> Value {
    assert_eq!(c.code, 0, "stdout: {}\nstderr: {}", c.stdout, c.stderr);
    serde_json::from_str(c.stdout.trim()).unwrap_or_else(|e| panic!("{e}: {}", c.stdout))
}

async fn wait_for_run(
    s: &Learner,
    id: &str,
    timeout: Duration,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let run = s.api().get(&format!("/api/runs/{id}")).await.json();
        if done(&run) {
            return run;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {id}: {run}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn terminal(run: &Value) -> bool {
    matches!(
        run["status"].as_str(),
        Some("finished" | "failed" | "stopped")
    )
}

async fn all_events(s: &Learner, id: &str) -> Vec<Value> {
    let r = s
        .api()
        .get(&format!("/api/runs/{id}/metrics?limit=100000"))
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.json()["events"].as_array().unwrap().clone()
}

fn loss_steps(events: &[Value]) -> Vec<u64> {
    events
        .iter()
        .filter(|e| e["key"] == "train/bc_loss")
        .map(|e| e["step"].as_u64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gyroctl_starts_watches_shows_and_lists_a_run_and_its_policy_is_served() {
    let tmp = temp_dir("learner-ctl");
    let data = tmp.path();
    let server = learner(GYRO_SERVER, data, &[]);
    let mut args = vec![
        "runs",
        "start",
        "--algo",
        "bc",
        "--dataset",
        "fl-noisy",
        "--offline-steps",
        "200",
        "--seed",
        "3",
        "--json",
    ];
    let set = tiny_set_args(&["checkpoint_every=50", "eval_every=100"]);
    args.extend(set.iter().map(String::as_str));
    let started = ok_json(&gyroctl(&server, &args));
    let id = started["id"].as_str().unwrap().to_string();
    assert_eq!(id, "run-1");
    assert_eq!(started["spec"]["offline_steps"], 200);
    assert_eq!(started["spec"]["settings"]["hidden"], "16x2");

    // Watch to the end: JSON lines of events with contiguous sequence numbers, then the run.
    let watched = gyroctl(&server, &["runs", "watch", &id, "--json"]);
    assert_eq!(watched.code, 0, "{}", watched.stderr);
    let lines: Vec<Value> = watched
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let seqs: Vec<u64> = lines
        .iter()
        .filter_map(|l| l["event"]["seq"].as_u64())
        .collect();
    assert!(!seqs.is_empty());
    assert_eq!(seqs, (1..=seqs.len() as u64).collect::<Vec<_>>());
    let last = lines.last().unwrap();
    assert_eq!(last["run"]["status"], "finished", "{last}");
    assert_eq!(last["run"]["last_seq"], *seqs.last().unwrap());

    let shown = ok_json(&gyroctl(&server, &["runs", "show", &id, "--json"]));
    assert_eq!(shown["status"], "finished");
    assert_eq!(shown["step"], 200);
    assert!(shown["final_success_rate"].is_number());
    let text = gyroctl(&server, &["runs", "show", &id]);
    assert!(
        text.stdout.contains("finished") && text.stdout.contains("200/200"),
        "{}",
        text.stdout
    );

    let metrics = ok_json(&gyroctl(
        &server,
        &["runs", "metrics", &id, "--key", "train/bc_loss", "--json"],
    ));
    let losses = metrics["events"].as_array().unwrap();
    assert_eq!(
        loss_steps(losses),
        (1..=20).map(|i| i * 10).collect::<Vec<_>>()
    );

    let listed = ok_json(&gyroctl(&server, &["runs", "list", "--json"]));
    assert_eq!(listed["runs"].as_array().unwrap().len(), 1);
    assert!(gyroctl(&server, &["runs", "list"]).stdout.contains("run-1"));

    // The run directory has the layout `gyro-server train` writes.
    let dir = data.join("runs").join(&id);
    for f in [
        "run.json",
        "metrics.jsonl",
        "report.json",
        "report.md",
        "learning_curve.svg",
        "step_response.svg",
    ] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    assert!(dir.join("checkpoints/step-000000200/loop.json").is_file());
    let jsonl = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), seqs.len());

    // GetPolicy: the latest checkpoint's algorithm files, versioned; unchanged when not newer.
    let mut client = server.client().await;
    let policy = client
        .get_policy(pb::GetPolicyRequest {
            id: id.clone(),
            if_newer_than: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((policy.version, policy.algo.as_str()), (200, "bc"));
    let names: Vec<&str> = policy.files.iter().map(|f| f.name.as_str()).collect();
    assert!(names.contains(&"bc.safetensors"), "{names:?}");
    assert!(
        !names
            .iter()
            .any(|n| n.contains("replay") || *n == "loop.json"),
        "{names:?}"
    );
    assert!(policy.files.iter().all(|f| !f.content.is_empty()));
    let config: Value = serde_json::from_str(&policy.algo_config_json).unwrap();
    assert!(config.is_object());
    let same = client
        .get_policy(pb::GetPolicyRequest {
            id: id.clone(),
            if_newer_than: 200,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(same.unchanged && same.files.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_api_runs_a_run_with_resumable_events_prometheus_and_the_dashboard() {
    let tmp = temp_dir("learner-http");
    let data = tmp.path();
    let server = learner(GYRO_SERVER, data, &[]);
    // gRPC reflection lists the learner's services only (not the simulator's).
    let names = reflected_services(&server.grpc).await;
    for want in ["gyro.learner.v1.Learner", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
    assert!(
        !names.iter().any(|n| n.starts_with("gyro.sim")),
        "{names:?}"
    );
    let health = server.api().get("/healthz").await;
    assert_eq!(
        (health.status, health.json()["status"].clone()),
        (200, json!("ok"))
    );
    let page = server.api().get("/").await;
    assert_eq!(page.status, 200);
    assert!(page.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    for needle in [
        "<canvas",
        "EventSource",
        "trqam/kl_budget",
        "eval/success_rate",
    ] {
        assert!(page.body.contains(needle), "dashboard lacks {needle}");
    }
    assert!(
        !page.body.contains("http://") && !page.body.contains("https://"),
        "no CDN"
    );

    let spec = json!({
        "algo": "bc", "dataset": "fl-noisy", "offline_steps": 300, "seed": 1,
        "settings": tiny_settings(&[("checkpoint_every", "100"), ("eval_every", "100")]),
    });
    let created = server.api().post_json("/api/runs", None, &spec).await;
    assert_eq!(created.status, 201, "{}", created.body);
    let run = created.json();
    let id = run["id"].as_str().unwrap().to_string();
    assert_eq!(created.headers["location"], format!("/api/runs/{id}"));

    // The whole stream: run state first, metric events with their sequence numbers as SSE ids,
    // the final state, then `end`.
    let (status, events) = server
        .api()
        .sse(
            &format!("/api/runs/{id}/events"),
            &[],
            Duration::from_secs(60),
        )
        .await;
    assert_eq!(status, 200);
    assert_eq!(events.first().unwrap().event, "run");
    assert_eq!(events.last().unwrap().event, "end");
    let final_run: Value = serde_json::from_str(&events[events.len() - 2].data).unwrap();
    assert_eq!(final_run["status"], "finished");
    let metric: Vec<&SseEvent> = events.iter().filter(|e| e.event == "metric").collect();
    let ids: Vec<u64> = metric
        .iter()
        .map(|e| e.id.as_ref().unwrap().parse().unwrap())
        .collect();
    assert_eq!(ids, (1..=ids.len() as u64).collect::<Vec<_>>());
    for e in &metric {
        let v: Value = serde_json::from_str(&e.data).unwrap();
        assert_eq!(
            v["seq"].as_u64().unwrap().to_string(),
            *e.id.as_ref().unwrap()
        );
    }

    // Resume with Last-Event-ID: exactly the events after it.
    let half = ids.len() / 2;
    let (_, rest) = server
        .api()
        .sse(
            &format!("/api/runs/{id}/events"),
            &[("last-event-id", &half.to_string())],
            Duration::from_secs(30),
        )
        .await;
    let rest_ids: Vec<u64> = rest
        .iter()
        .filter_map(|e| e.id.as_ref())
        .map(|i| i.parse().unwrap())
        .collect();
    assert_eq!(rest_ids, ids[half..].to_vec());

    // The stored metrics, filtered by key; and the REST views.
    let losses = server
        .api()
        .get(&format!("/api/runs/{id}/metrics?key=train/bc_loss"))
        .await
        .json();
    assert_eq!(
        loss_steps(losses["events"].as_array().unwrap()),
        (1..=30).map(|i| i * 10).collect::<Vec<_>>()
    );
    let page2 = server
        .api()
        .get(&format!("/api/runs/{id}/metrics?after=5&limit=3"))
        .await
        .json();
    let seqs: Vec<u64> = page2["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, [6, 7, 8]);
    let shown = server.api().get(&format!("/api/runs/{id}")).await.json();
    assert_eq!(
        (shown["status"].clone(), shown["step"].clone()),
        (json!("finished"), json!(300))
    );
    let list = server.api().get("/api/runs").await.json();
    assert_eq!(list["runs"][0]["id"], json!(id));

    let prom = server.api().get("/metrics").await;
    assert_eq!(prom.status, 200);
    assert!(prom.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let text = prom.body;
    assert!(text.contains("# TYPE gyro_run_metric gauge"), "{text}");
    assert!(
        text.contains(&format!(
            "gyro_run_metric{{run=\"{id}\",key=\"eval/success_rate\"}} "
        )),
        "{text}"
    );
    assert!(text.contains("gyro_runs{status=\"finished\"} 1"), "{text}");
    assert!(text.contains("gyro_runs_created_total 1"), "{text}");
    let last_loss = losses["events"].as_array().unwrap().last().unwrap()["value"]
        .as_f64()
        .unwrap();
    let line = text
        .lines()
        .find(|l| {
            l.starts_with(&format!(
                "gyro_run_metric{{run=\"{id}\",key=\"train/bc_loss\"}}"
            ))
        })
        .unwrap();
    let exported: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
    assert_eq!(exported, last_loss, "the newest value is exported");
    for l in text.lines().filter(|l| !l.starts_with('#')) {
        let value = l.rsplit(' ').next().unwrap();
        assert!(
            value.parse::<f64>().is_ok() || value == "NaN",
            "unparsable sample {l}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigkilled_learner_resumes_its_run_from_the_checkpoint_without_losing_metrics() {
    let tmp = temp_dir("learner-kill");
    let data = tmp.path();
    let gyroctl = gyroctl_binary();
    let mut server = learner(GYRO_SERVER, data, &[]);
    let spec = json!({
        "algo": "bc", "dataset": "fl-noisy", "offline_steps": 6000, "seed": 7,
        "settings": tiny_settings(&[("checkpoint_every", "100"), ("eval_every", "2000")]),
    });
    let created = server.api().post_json("/api/runs", None, &spec).await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.json()["id"].as_str().unwrap().to_string();
    // A watching gyroctl that has to survive the restart (it reconnects to the same address).
    let watcher = Command::new(gyroctl)
        .args([
            "--learner",
            &server.grpc,
            "runs",
            "watch",
            &id,
            "--json",
            "--reconnect-for",
            "60",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = wait_for_run(&server, &id, Duration::from_secs(60), |r| {
        r["step"].as_u64().unwrap() >= 1500 || terminal(r)
    })
    .await;
    assert_eq!(
        run["status"], "running",
        "the run must still be running when it is killed"
    );
    let before = all_events(&server, &id).await;
    server.kill();

    let checkpoint = std::fs::read_dir(data.join("runs").join(&id).join("checkpoints"))
        .unwrap()
        .filter_map(|e| {
            e.ok()?
                .file_name()
                .to_str()?
                .strip_prefix("step-")?
                .parse::<u64>()
                .ok()
        })
        .max()
        .expect("a checkpoint was written before the kill");
    let before_max_step = before
        .iter()
        .map(|e| e["step"].as_u64().unwrap())
        .max()
        .unwrap();
    let before_max_seq = before
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .max()
        .unwrap();
    assert!(
        checkpoint >= 1000 && checkpoint <= before_max_step + 100,
        "{checkpoint}"
    );

    // Restarted on the same gRPC address, so the watching gyroctl reconnects to it.
    let listen = format!("127.0.0.1:{}", server.grpc_port());
    let restarted = Learner::start(Spawn::new(GYRO_SERVER).args([
        "learner",
        "--listen",
        &listen,
        "--http",
        "127.0.0.1:0",
        "--data",
        data.to_str().unwrap(),
    ]));
    assert!(
        restarted
            .process
            .lines()
            .iter()
            .any(|l| l.contains(&format!("resuming {id}"))),
        "{:?}",
        restarted.process.lines()
    );
    let run = wait_for_run(&restarted, &id, Duration::from_secs(90), terminal).await;
    assert_eq!(run["status"], "finished", "{run}");
    assert_eq!(run["resumes"], 1);
    let after = all_events(&restarted, &id).await;

    // Nothing up to the checkpoint was lost or changed: the same events, same sequence numbers.
    let kept = |e: &&Value| e["step"].as_u64().unwrap() <= checkpoint;
    let before_kept: Vec<&Value> = before.iter().filter(kept).collect();
    let after_kept: Vec<&Value> = after.iter().filter(kept).collect();
    assert!(!before_kept.is_empty());
    assert_eq!(before_kept, after_kept[..before_kept.len()].to_vec());
    // After it, every step was measured again, once, with new sequence numbers.
    assert_eq!(
        loss_steps(&after),
        (1..=600).map(|i| i * 10).collect::<Vec<_>>()
    );
    let seqs: Vec<u64> = after.iter().map(|e| e["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]));
    for e in after.iter().filter(|e| !kept(e)) {
        assert!(e["seq"].as_u64().unwrap() > before_max_seq, "{e}");
    }
    // Training resumed exactly: steps measured both before the kill and after the resume agree.
    for b in before
        .iter()
        .filter(|e| e["key"] == "train/bc_loss" && !kept(e))
    {
        let a = after
            .iter()
            .find(|a| a["key"] == "train/bc_loss" && a["step"] == b["step"])
            .unwrap();
        assert_eq!(a["value"], b["value"], "step {}", b["step"]);
    }
    let jsonl = std::fs::read_to_string(data.join("runs").join(&id).join("metrics.jsonl")).unwrap();
    assert_eq!(
        jsonl.lines().count(),
        after.len(),
        "metrics.jsonl matches the store"
    );

    // The watcher reconnected and saw the run finish.
    let out = watcher.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(last["run"]["status"], "finished");
    let watched_steps: std::collections::BTreeSet<u64> = stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|l| l["event"]["key"] == "train/bc_loss")
        .map(|l| l["event"]["step"].as_u64().unwrap())
        .collect();
    assert_eq!(watched_steps.len(), 600, "the watcher saw every step");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_on_every_boundary_is_refused_and_harms_nothing() {
    let tmp = temp_dir("learner-bad");
    let data = tmp.path();
    let server = learner(GYRO_SERVER, data, &["--token", "s3cret"]);
    let good = json!({
        "algo": "bc", "dataset": "fl-noisy", "offline_steps": 400,
        "settings": tiny_settings(&[("checkpoint_every", "100"), ("eval_every", "0")]),
    });
    let created = server
        .api()
        .post_json("/api/runs", Some("s3cret"), &good)
        .await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.json()["id"].as_str().unwrap().to_string();

    // HTTP: tokens.
    for token in [None, Some("wrong"), Some("s3cret2")] {
        let r = server.api().post_json("/api/runs", token, &good).await;
        assert_eq!(r.status, 401, "{token:?}: {}", r.body);
        assert_eq!(r.json()["code"], "unauthenticated");
        assert_eq!(r.headers["www-authenticate"], "Bearer");
    }
    let basic = server
        .api()
        .request(
            "POST",
            "/api/runs",
            &[
                ("authorization", "Basic s3cret"),
                ("content-type", "application/json"),
            ],
            good.to_string().as_bytes(),
        )
        .await;
    assert_eq!(basic.status, 401);
    let stop = server
        .api()
        .request("POST", &format!("/api/runs/{id}/stop"), &[], b"")
        .await;
    assert_eq!(stop.status, 401, "stopping needs the token too");
    let auth = [
        ("authorization", "Bearer s3cret"),
        ("content-type", "application/json"),
    ];
    let cross = server
        .api()
        .request(
            "POST",
            "/api/runs",
            &[auth[0], auth[1], ("origin", "http://evil.example")],
            good.to_string().as_bytes(),
        )
        .await;
    assert_eq!(cross.status, 403);

    // HTTP: bodies.
    let bodies: [(&[u8], u16, &str); 8] = [
        (b"{\"algo\": \"bc\",", 400, "not a valid run spec"),
        (b"not json at all", 400, "not a valid run spec"),
        (b"", 400, "must be a run spec"),
        (b"[1, 2]", 400, "not a valid run spec"),
        (
            b"{\"algo\":\"bc\",\"offline_step\":5,\"dataset\":\"fl-noisy\"}",
            400,
            "offline_step",
        ),
        (b"{\"algo\":\"nope\",\"online_steps\":5}", 400, "nope"),
        (
            b"{\"algo\":\"bc\",\"online_steps\":5,\"settings\":{\"frobnicate\":1}}",
            400,
            "frobnicate",
        ),
        (
            b"{\"algo\":\"bc\",\"dataset\":\"../../etc/passwd\"}",
            400,
            "neither a preset",
        ),
    ];
    for (body, status, needle) in bodies {
        let r = server.api().request("POST", "/api/runs", &auth, body).await;
        assert_eq!(
            r.status,
            status,
            "{}: {}",
            String::from_utf8_lossy(body),
            r.body
        );
        assert!(
            r.json()["error"].as_str().unwrap().contains(needle),
            "{}",
            r.body
        );
    }
    let text = server
        .api()
        .request(
            "POST",
            "/api/runs",
            &[auth[0], ("content-type", "text/plain")],
            good.to_string().as_bytes(),
        )
        .await;
    assert_eq!(text.status, 415);
    let huge = vec![b' '; 2 << 20];
    assert_eq!(
        server
            .api()
            .request("POST", "/api/runs", &auth, &huge)
            .await
            .status,
        413
    );

    // HTTP: unknown ids and routes, bad queries.
    for path in [
        "/api/runs/run-999",
        "/api/runs/nope",
        "/api/runs/run-0",
        "/api/runs/..%2F..%2Fetc",
        "/api/runs/run-999/metrics",
        "/api/runs/run-999/events",
        "/nowhere",
    ] {
        let r = server.api().get(path).await;
        assert_eq!(r.status, 404, "{path}: {}", r.body);
        assert_eq!(r.json()["code"], "not_found");
    }
    let r = server
        .api()
        .request("POST", "/api/runs/run-999/stop", &auth, b"")
        .await;
    assert_eq!(r.status, 404);
    for q in ["limit=0", "limit=x", "bogus=1", "after=-1"] {
        let r = server
            .api()
            .get(&format!("/api/runs/{id}/metrics?{q}"))
            .await;
        assert_eq!(r.status, 400, "{q}: {}", r.body);
    }
    let (status, _) = server
        .api()
        .sse(
            &format!("/api/runs/{id}/events"),
            &[("last-event-id", "abc")],
            Duration::from_secs(5),
        )
        .await;
    assert_eq!(status, 400);
    assert_eq!(
        server
            .api()
            .request("DELETE", "/api/runs", &auth, b"")
            .await
            .status,
        405
    );

    // gRPC: tokens, specs, ids.
    let mut client = server.client().await;
    let spec = pb::RunSpec {
        algo: "bc".into(),
        dataset: "fl-noisy".into(),
        offline_steps: Some(50),
        ..Default::default()
    };
    let start = |token: Option<&str>, spec: Option<pb::RunSpec>| {
        let mut r = tonic::Request::new(pb::StartRunRequest { spec });
        if let Some(t) = token {
            r.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        r
    };
    for token in [None, Some("wrong")] {
        let e = client
            .start_run(start(token, Some(spec.clone())))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}");
    }
    let e = client
        .stop_run(pb::StopRunRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let e = client
        .start_run(start(Some("s3cret"), None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let bad_algo = pb::RunSpec {
        algo: "nope".into(),
        ..spec.clone()
    };
    let e = client
        .start_run(start(Some("s3cret"), Some(bad_algo)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("nope"), "{}", e.message());
    let mut bad_setting = spec.clone();
    bad_setting
        .settings
        .insert("batch_size".into(), "lots".into());
    let e = client
        .start_run(start(Some("s3cret"), Some(bad_setting)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = client
        .get_run(pb::GetRunRequest {
            id: "run-999".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = client
        .get_run(pb::GetRunRequest { id: String::new() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let mut stop = tonic::Request::new(pb::StopRunRequest {
        id: "run-999".into(),
    });
    stop.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert_eq!(
        client.stop_run(stop).await.unwrap_err().code(),
        Code::NotFound
    );
    let e = client
        .watch_run(pb::WatchRunRequest {
            id: "run-999".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = client
        .get_policy(pb::GetPolicyRequest {
            id: "nope".into(),
            if_newer_than: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    // gyroctl: a wrong token is a refusal (exit 1), a server that is not there exit 2.
    let refused = gyroctl(
        &server,
        &[
            "--token",
            "wrong",
            "runs",
            "start",
            "--algo",
            "bc",
            "--online-steps",
            "5",
        ],
    );
    assert_eq!(refused.code, 1, "{}", refused.stderr);
    assert!(
        refused.stderr.contains("Unauthenticated"),
        "{}",
        refused.stderr
    );
    let missing = gyroctl(&server, &["runs", "show", "run-999"]);
    assert_eq!(missing.code, 1);
    assert!(missing.stderr.contains("NotFound"), "{}", missing.stderr);
    let nowhere = Command::new(gyroctl_binary())
        .args(["--learner", "http://127.0.0.1:9", "runs", "list"])
        .output()
        .unwrap();
    assert_eq!(nowhere.status.code(), Some(2));

    // Garbage on both ports, then the server still serves.
    for addr in [
        server.http.clone(),
        server.grpc.trim_start_matches("http://").to_string(),
    ] {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        let _ = s
            .write_all(b"\x00\xff\x16\x03garbage\r\n\r\n\xde\xad\xbe\xef")
            .await;
        let mut buf = [0u8; 256];
        let _ = tokio::time::timeout(Duration::from_secs(2), s.read(&mut buf)).await;
    }
    assert_eq!(server.api().get("/healthz").await.status, 200);

    // None of it touched the good run, and no run was created by a refused request.
    let run = wait_for_run(&server, &id, Duration::from_secs(60), terminal).await;
    assert_eq!(run["status"], "finished", "{run}");
    assert_eq!(
        loss_steps(&all_events(&server, &id).await),
        (1..=40).map(|i| i * 10).collect::<Vec<_>>()
    );
    let runs = server.api().get("/api/runs").await.json();
    assert_eq!(runs["runs"].as_array().unwrap().len(), 1, "{runs}");
    let prom = server.api().get("/metrics").await.body;
    let rejected: u64 = prom
        .lines()
        .find_map(|l| l.strip_prefix("gyro_rejected_requests_total "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(rejected >= 30, "{rejected}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_queue_behind_max_runs_and_stop_cleanly() {
    let tmp = temp_dir("learner-queue");
    let data = tmp.path();
    let server = learner(GYRO_SERVER, data, &["--max-runs", "1"]);
    let long = json!({
        "algo": "bc", "dataset": "fl-noisy", "offline_steps": 1_000_000,
        "settings": tiny_settings(&[("checkpoint_every", "50"), ("eval_every", "0")]),
    });
    let short = json!({
        "algo": "bc", "dataset": "fl-noisy", "offline_steps": 100,
        "settings": tiny_settings(&[("checkpoint_every", "0"), ("eval_every", "0")]),
    });
    let a = server
        .api()
        .post_json("/api/runs", None, &long)
        .await
        .json();
    let b = server
        .api()
        .post_json("/api/runs", None, &short)
        .await
        .json();
    let c = server
        .api()
        .post_json("/api/runs", None, &short)
        .await
        .json();
    assert_eq!(a["status"], "running");
    assert_eq!(
        (b["status"].clone(), c["status"].clone()),
        (json!("queued"), json!("queued"))
    );
    let (a, b, c) = (
        a["id"].as_str().unwrap(),
        b["id"].as_str().unwrap(),
        c["id"].as_str().unwrap(),
    );

    // A queued run has no checkpoint to serve yet, and stops at once.
    let mut client = server.client().await;
    let e = client
        .get_policy(pb::GetPolicyRequest {
            id: c.into(),
            if_newer_than: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    let stopped = server
        .api()
        .post_json(&format!("/api/runs/{c}/stop"), None, &json!({}))
        .await;
    assert_eq!(
        (stopped.status, stopped.json()["status"].clone()),
        (200, json!("stopped"))
    );

    // The running one stops when asked (gyroctl waits for it), keeping its checkpoints.
    wait_for_run(&server, a, Duration::from_secs(60), |r| {
        r["step"].as_u64().unwrap() >= 100
    })
    .await;
    let s = ok_json(&gyroctl(&server, &["runs", "stop", a, "--json"]));
    assert_eq!(s["status"], "stopped", "{s}");
    assert!(data
        .join("runs")
        .join(a)
        .join("checkpoints/step-000000050")
        .is_dir());
    let policy = client
        .get_policy(pb::GetPolicyRequest {
            id: a.into(),
            if_newer_than: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(policy.version >= 50);

    // The queued one takes the freed slot and finishes; stopping it then is refused, stopping
    // a stopped run again is harmless.
    let done = wait_for_run(&server, b, Duration::from_secs(60), terminal).await;
    assert_eq!(done["status"], "finished", "{done}");
    assert_eq!(
        server
            .api()
            .post_json(&format!("/api/runs/{b}/stop"), None, &json!({}))
            .await
            .status,
        409
    );
    let again = gyroctl(&server, &["runs", "stop", a, "--json"]);
    assert_eq!(ok_json(&again)["status"], "stopped");
    let watch_stopped = gyroctl(&server, &["runs", "watch", a]);
    assert_eq!(
        watch_stopped.code, 1,
        "watching a stopped run reports it: {}",
        watch_stopped.stderr
    );
    let c_events = all_events(&server, c).await;
    assert!(c_events.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_serves_the_dashboard_and_starts_one_default_run() {
    let tmp = temp_dir("learner-up");
    let data = tmp.path();
    let args = [
        "up",
        "--listen",
        "127.0.0.1:0",
        "--http",
        "127.0.0.1:0",
        "--data",
        data.to_str().unwrap(),
    ];
    let mut up = Learner::start(Spawn::new(GYRO_SERVER).args(args));
    let printed = up.process.lines().join("\n");
    assert!(
        printed.contains(&format!("dashboard: http://{}/", up.http)),
        "{printed}"
    );
    let default = printed
        .lines()
        .find(|l| l.contains("default run: run-1"))
        .unwrap_or_else(|| panic!("{printed}"));
    assert!(
        default.contains("fl-noisy") && (default.contains("trqam") || default.contains("bc")),
        "{default}"
    );
    let page = up.api().get("/").await;
    assert!(page.status == 200 && page.body.contains("<canvas"));
    let runs = up.api().get("/api/runs").await.json();
    let runs = runs["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert!(
        matches!(runs[0]["status"].as_str(), Some("running" | "queued")),
        "{runs:?}"
    );
    up.kill();
    // Started again on the same data, it resumes that run instead of adding another.
    let up = Learner::start(Spawn::new(GYRO_SERVER).args(args));
    let printed = up.process.lines().join("\n");
    assert!(printed.contains("resuming run-1"), "{printed}");
    let runs = up.api().get("/api/runs").await.json();
    assert_eq!(runs["runs"].as_array().unwrap().len(), 1);
    drop(up);
}
