//! Sweeps on a real `gyro-server learner` on loopback: started with the real `gyroctl`, their runs
//! resumed after a SIGKILL of the learner, their comparison equal to `gyro-server compare` on the
//! same run directories to the printed digit; external sweeps trained by real `gyro-server train
//! --sweep … --learner …` worker processes; and bad input on every new boundary.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use gyro_proto::learner::v1 as pb;
use gyro_test_support::{learner, temp_dir, workspace_binary, Learner};
use serde_json::{json, Value};
use tonic::Code;

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

/// A sweep of 2 methods × 2 seeds, offline on a 20-episode preset dataset, in seconds.
fn tiny_sweep(name: &str, offline_steps: u64, execution: &str) -> Value {
    json!({
        "name": name,
        "base": {
            "dataset": "fl-noisy",
            "offline_steps": offline_steps,
            "settings": {
                "hidden": "16x2", "batch_size": 16, "eval_trials": 2, "final_eval_trials": 4,
                "dataset_episodes": 20, "log_every": 10, "eval_every": 200,
                "checkpoint_every": 50, "pretrain_steps": 20
            }
        },
        "runs": [{"algo": "bc"}, {"algo": "trqam", "settings": {"critic_hidden": "16x2"}}],
        "grid": {"seed": [0, 1]},
        "execution": execution
    })
}

struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

fn run(program: &Path, args: &[&str]) -> Out {
    let out = Command::new(program)
        .args(args)
        .env_remove("GYRO_TOKEN")
        .env_remove("JOB_COMPLETION_INDEX")
        .output()
        .expect("the program runs");
    Out {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn gyroctl(server: &Learner, args: &[&str]) -> Out {
    let mut all = vec!["--learner", &server.grpc];
    all.extend_from_slice(args);
    run(&workspace_binary("gyroctl", "gyroctl"), &all)
}

async fn sweep(server: &Learner, id: &str) -> Value {
    let r = server.api().get(&format!("/api/sweeps/{id}")).await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.json()
}

async fn wait_sweep(
    server: &Learner,
    id: &str,
    limit: Duration,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + limit;
    loop {
        let s = sweep(server, id).await;
        if done(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {id}: {s}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn ended(s: &Value) -> bool {
    matches!(s["status"].as_str(), Some("finished" | "stopped"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_survives_a_learner_kill_and_compares_like_the_cli() {
    let tmp = temp_dir("sweep-restart");
    let data = tmp.path().join("data");
    let file = tmp.path().join("sweep.json");
    std::fs::write(&file, tiny_sweep("restart", 1200, "local").to_string()).unwrap();
    let mut server = learner(GYRO_SERVER, &data, &["--max-runs", "2"]);

    let started = gyroctl(
        &server,
        &["--json", "sweeps", "start", file.to_str().unwrap()],
    );
    assert_eq!(started.code, 0, "{}{}", started.stdout, started.stderr);
    let started: Value = serde_json::from_str(started.stdout.trim()).unwrap();
    let id = started["id"].as_str().unwrap().to_string();
    assert_eq!(started["total_runs"], 4);
    assert_eq!(started["runs"].as_array().unwrap().len(), 4);
    assert_eq!(started["runs"][1]["spec"]["algo"], "trqam");
    assert_eq!(started["runs"][2]["spec"]["seed"], 1);
    // Runs of a sweep are ordinary runs, tagged with it.
    let listed = server.api().get("/api/runs").await.json();
    assert!(listed["runs"]
        .as_array()
        .unwrap()
        .iter()
        .all(|r| r["sweep"]["id"] == id.as_str()));

    // Kill the learner while runs are in the middle of training.
    let s = wait_sweep(&server, &id, Duration::from_secs(120), |s| {
        s["runs"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["status"] == "running" && r["step"].as_u64().unwrap() >= 300)
    })
    .await;
    let interrupted: Vec<String> = s["runs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["status"] == "running")
        .map(|r| r["id"].as_str().unwrap().to_string())
        .collect();
    server.kill();
    let restarted = learner(GYRO_SERVER, &data, &["--max-runs", "2"]);
    let done = wait_sweep(&restarted, &id, Duration::from_secs(300), ended).await;
    assert_eq!(done["status"], "finished", "{done}");
    assert_eq!(done["counts"]["finished"], 4, "{done}");
    for r in done["runs"].as_array().unwrap() {
        let rid = r["id"].as_str().unwrap();
        if interrupted.iter().any(|i| i == rid) {
            assert_eq!(r["resumes"], 1, "{r}");
        }
        // Nothing lost or doubled: per key, every logged step appears once, in order.
        let events = restarted
            .api()
            .get(&format!("/api/runs/{rid}/metrics?limit=100000"))
            .await
            .json();
        let mut by_key: std::collections::BTreeMap<String, Vec<u64>> = Default::default();
        for e in events["events"].as_array().unwrap() {
            by_key
                .entry(e["key"].as_str().unwrap().to_string())
                .or_default()
                .push(e["step"].as_u64().unwrap());
        }
        for (key, steps) in by_key.iter().filter(|(k, _)| k.starts_with("train/")) {
            let trained: Vec<u64> = steps.iter().copied().filter(|&s| s > 0).collect();
            assert!(
                trained.windows(2).all(|w| w[0] < w[1]),
                "{rid} {key}: {steps:?}"
            );
        }
        if r["spec"]["algo"] == "bc" {
            let expected: Vec<u64> = (1..=120).map(|k| 10 * k).collect();
            assert_eq!(by_key["train/bc_loss"], expected, "{rid}");
        }
    }

    // The table the service shows is `gyro-server compare` on the same run directories.
    let comparison = &done["comparison"];
    assert_eq!(comparison["methods"].as_array().unwrap().len(), 2);
    let markdown = comparison["markdown"].as_str().unwrap();
    let dirs: Vec<String> = done["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            data.join("runs")
                .join(r["id"].as_str().unwrap())
                .display()
                .to_string()
        })
        .collect();
    let out_dir = tmp.path().join("comparison");
    let mut args = vec!["compare", "--out", out_dir.to_str().unwrap()];
    args.extend(dirs.iter().map(String::as_str));
    let cli = run(Path::new(GYRO_SERVER), &args);
    assert_eq!(cli.code, 0, "{}", cli.stderr);
    assert_eq!(
        std::fs::read_to_string(out_dir.join("comparison.md")).unwrap(),
        markdown
    );
    assert!(cli.stdout.starts_with(markdown));
    for row in comparison["rows"].as_array().unwrap() {
        for cell in row["cells"].as_array().unwrap() {
            assert!(!cell.as_str().unwrap().contains('—') || row["metric"] != "success rate [%]");
        }
    }
    // gyroctl shows the same table, and lists the sweep.
    let shown = gyroctl(&restarted, &["sweeps", "show", &id]);
    assert_eq!(shown.code, 0, "{}", shown.stderr);
    assert!(shown.stdout.contains(markdown), "{}", shown.stdout);
    let list = gyroctl(&restarted, &["--json", "sweeps", "list"]);
    let list: Value = serde_json::from_str(list.stdout.trim()).unwrap();
    assert_eq!(list["sweeps"][0]["id"], id.as_str());
    assert_eq!(list["sweeps"][0]["status"], "finished");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn external_sweeps_are_trained_by_workers_and_bad_input_is_refused() {
    let tmp = temp_dir("sweep-external");
    let data = tmp.path().join("data");
    let token = "s3cret";
    let server = learner(GYRO_SERVER, &data, &["--token", token]);
    let api = server.api();
    let spec = tiny_sweep("external", 200, "external");
    let file = tmp.path().join("sweep.json");
    std::fs::write(&file, spec.to_string()).unwrap();

    // Bad sweep specs: each a 400 that says what is wrong, nothing created.
    let bad = [
        (
            json!({"name": "x", "grid": {"seed": []}}),
            "grid axis `seed` is empty",
        ),
        (json!({"name": "x", "colour": 1}), "colour"),
        (
            json!({"name": "x", "grid": {"settings.hidden": ["16x2"], "flavour": [1]}}),
            "flavour",
        ),
        (
            json!({"name": "x", "grid": {"seed": (0..101).collect::<Vec<_>>(), "online_steps": (1..102).collect::<Vec<_>>()}}),
            "10201 runs",
        ),
        (
            json!({"name": "x", "base": {"online_steps": 5}, "runs": [{"algo": "sac"}, {"algo": "nope"}]}),
            "run 1 (algo=nope)",
        ),
        (
            json!({"name": "bad/name", "base": {"algo": "sac", "online_steps": 5}}),
            "sweep name",
        ),
    ];
    for (body, needle) in bad {
        let r = api.post_json("/api/sweeps", Some(token), &body).await;
        assert_eq!(r.status, 400, "{body}: {}", r.body);
        assert!(
            r.json()["error"].as_str().unwrap().contains(needle),
            "{needle}: {}",
            r.body
        );
    }
    let r = api.post("/api/sweeps", Some(token), b"{not json").await;
    assert_eq!(r.status, 400, "{}", r.body);
    let r = api.post_json("/api/sweeps", None, &spec).await;
    assert_eq!(r.status, 401, "{}", r.body);
    assert_eq!(api.get("/api/sweeps").await.json()["sweeps"], json!([]));
    let r = api.get("/api/sweeps/sweep-9").await;
    assert_eq!(r.status, 404, "{}", r.body);
    let r = api.get("/api/sweeps/..%2Fx").await;
    assert_eq!(r.status, 404, "{}", r.body);
    let mut client = server.client().await;
    let e = client
        .start_sweep(pb::StartSweepRequest {
            spec_json: "{}".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

    // The external sweep: created, never scheduled here.
    let created = api.post_json("/api/sweeps", Some(token), &spec).await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.json()["id"].as_str().unwrap().to_string();
    assert_eq!(created.json()["execution"], "external");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(sweep(&server, &id).await["counts"]["queued"], 4);

    // Workers that cannot report: each a clear error.
    let worker = |index: &str, sweep_id: &str, token: Option<&str>, file: &Path| {
        let out = tmp.path().join(format!("w-{index}-{sweep_id}"));
        let mut args = vec![
            "train",
            "--sweep",
            file.to_str().unwrap(),
            "--index",
            index,
            "--learner",
            &server.grpc,
            "--sweep-id",
            sweep_id,
            "--worker",
            "w",
            "--out",
            out.to_str().unwrap(),
        ]
        .into_iter()
        .map(str::to_string)
        .collect::<Vec<_>>();
        if let Some(t) = token {
            args.extend(["--token".to_string(), t.to_string()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        run(Path::new(GYRO_SERVER), &args)
    };
    let e = worker("0", &id, None, &file);
    assert_eq!(e.code, 3, "refused for good: {}", e.stderr);
    assert!(
        e.stderr
            .contains("Unauthenticated: this server requires `Authorization: Bearer"),
        "{}",
        e.stderr
    );
    let e = worker("0", "sweep-77", Some(token), &file);
    assert_eq!(e.code, 3, "{}", e.stderr);
    assert!(e.stderr.contains("no sweep `sweep-77`"), "{}", e.stderr);
    let e = worker("9", &id, Some(token), &file);
    assert_ne!(e.code, 0);
    assert!(e.stderr.contains("outside the sweep"), "{}", e.stderr);
    let mut other = spec.clone();
    other["base"]["settings"]["hidden"] = json!("8x2");
    let other_file = tmp.path().join("other.json");
    std::fs::write(&other_file, other.to_string()).unwrap();
    let e = worker("0", &id, Some(token), &other_file);
    assert_eq!(e.code, 3, "{}", e.stderr);
    assert!(e.stderr.contains("differs"), "{}", e.stderr);
    let e = client
        .report_metrics(authorized(
            pb::ReportMetricsRequest {
                run_id: created.json()["runs"][0]["id"].as_str().unwrap().into(),
                events: vec![],
            },
            token,
        ))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("not claimed"), "{e:?}");

    // Two workers, two indices each, at once.
    let spawn = |indices: [&'static str; 2], name: &'static str| {
        let (grpc, file, out, id) = (
            server.grpc.clone(),
            file.clone(),
            tmp.path().join(name),
            id.clone(),
        );
        std::thread::spawn(move || {
            indices
                .iter()
                .map(|i| {
                    run(
                        Path::new(GYRO_SERVER),
                        &[
                            "train",
                            "--sweep",
                            file.to_str().unwrap(),
                            "--index",
                            i,
                            "--learner",
                            &grpc,
                            "--sweep-id",
                            &id,
                            "--token",
                            token,
                            "--worker",
                            name,
                            "--out",
                            out.join(i).to_str().unwrap(),
                        ],
                    )
                })
                .collect::<Vec<_>>()
        })
    };
    let a = spawn(["0", "2"], "worker-a");
    let b = spawn(["1", "3"], "worker-b");
    for outs in [a.join().unwrap(), b.join().unwrap()] {
        for o in outs {
            assert_eq!(o.code, 0, "{}", o.stderr);
        }
    }
    let done = sweep(&server, &id).await;
    assert_eq!(done["status"], "finished", "{done}");
    let workers: Vec<&str> = done["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["worker"].as_str().unwrap())
        .collect();
    assert_eq!(workers, ["worker-a", "worker-b", "worker-a", "worker-b"]);
    let cells = &done["comparison"]["rows"][0]["cells"];
    assert_eq!(cells.as_array().unwrap().len(), 2);
    assert!(
        cells
            .as_array()
            .unwrap()
            .iter()
            .all(|c| !c.as_str().unwrap().contains('—')),
        "{cells}"
    );
    // The runs' events reached the learner as they were measured.
    let rid = done["runs"][0]["id"].as_str().unwrap();
    let events = api
        .get(&format!("/api/runs/{rid}/metrics?key=train/bc_loss"))
        .await
        .json();
    assert_eq!(events["events"].as_array().unwrap().len(), 20);
    // A finished run is not trained again: a retried index has nothing to do.
    let e = worker("0", &id, Some(token), &file);
    assert_eq!(e.code, 0, "{}", e.stderr);
    assert!(
        e.stderr.contains("already finished") && e.stderr.contains("nothing to do"),
        "{}",
        e.stderr
    );
    // A refused worker leaves no run directory behind.
    assert!(!tmp.path().join("w-0-sweep-77").exists());

    // SIGTERM stops a worker at its next update; the run stays running for the next try, which
    // resumes it. A stopped sweep refuses its workers for good.
    let long = tiny_sweep("long", 1_000_000, "external");
    let long_file = tmp.path().join("long.json");
    std::fs::write(&long_file, long.to_string()).unwrap();
    let created = api.post_json("/api/sweeps", Some(token), &long).await;
    let long_id = created.json()["id"].as_str().unwrap().to_string();
    let out = tmp.path().join("long-0");
    let long_args = [
        "train",
        "--sweep",
        long_file.to_str().unwrap(),
        "--index",
        "0",
        "--learner",
        &server.grpc,
        "--sweep-id",
        &long_id,
        "--token",
        token,
        "--out",
        out.to_str().unwrap(),
    ];
    let mut child = Command::new(GYRO_SERVER)
        .args(long_args)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let s = wait_sweep(&server, &long_id, Duration::from_secs(60), |s| {
        s["runs"][0]["step"].as_u64().unwrap() >= 100
    })
    .await;
    assert_eq!(s["runs"][0]["status"], "running");
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "the worker ignored SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("interrupted by a signal"), "{stderr}");
    assert_eq!(
        sweep(&server, &long_id).await["runs"][0]["status"],
        "running"
    );
    let stop = api
        .post(&format!("/api/sweeps/{long_id}/stop"), Some(token), b"")
        .await;
    assert_eq!(stop.status, 200, "{}", stop.body);
    assert_eq!(stop.json()["status"], "stopped", "{}", stop.body);
    let e = run(Path::new(GYRO_SERVER), &long_args);
    assert_eq!(e.code, 3, "{}", e.stderr);
    assert!(e.stderr.contains("already stopped"), "{}", e.stderr);
}

fn authorized<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stopping_a_sweep_stops_every_run() {
    let tmp = temp_dir("sweep-stop");
    let server = learner(GYRO_SERVER, tmp.path(), &["--max-runs", "1"]);
    let created = server
        .api()
        .post_json("/api/sweeps", None, &tiny_sweep("stop", 100_000, "local"))
        .await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.json()["id"].as_str().unwrap().to_string();
    wait_sweep(&server, &id, Duration::from_secs(60), |s| {
        s["status"] == "running"
    })
    .await;
    let stopped = gyroctl(&server, &["--json", "sweeps", "stop", &id]);
    assert_eq!(stopped.code, 0, "{}", stopped.stderr);
    let s = wait_sweep(&server, &id, Duration::from_secs(60), ended).await;
    assert_eq!(s["status"], "stopped");
    assert_eq!(s["counts"]["stopped"], 4, "{s}");
    let watch = gyroctl(&server, &["sweeps", "show", &id]);
    assert!(watch.stdout.contains("stopped"), "{}", watch.stdout);
    // Claiming a run of a local sweep is refused.
    let mut client = server.client().await;
    let e = client
        .claim_sweep_run(pb::ClaimSweepRunRequest {
            sweep_id: id.clone(),
            index: 0,
            spec_json: "{\"algo\":\"bc\"}".into(),
            worker: "w".into(),
            resume_step: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
}
