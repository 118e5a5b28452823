//! One orchestration: the same run spec started through `gyro-server train --spec` and through
//! the learner service (`POST /api/runs`) with the same seed is the same run — identical metric
//! events (every key, step and value; timings aside) and the same final evaluation.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use gyro_test_support::{learner, temp_dir};
use serde_json::{json, Value};

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

/// (key, step, value) of every event but the timings (`perf/…` are wall-clock rates).
fn events(path: &Path) -> Vec<(String, u64, String)> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|e| !e["key"].as_str().unwrap().starts_with("perf/"))
        .map(|e| {
            (
                e["key"].as_str().unwrap().to_string(),
                e["step"].as_u64().unwrap(),
                // Bit-exact comparison, NaN included.
                e["value"].to_string(),
            )
        })
        .collect()
}

fn report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_cli_and_the_service_train_the_same_run_from_the_same_spec() {
    // Offline then online, under the report's randomization, with the newest algorithm: every
    // part of the orchestration (dataset preset, loop settings, env overrides, registry).
    let spec = json!({
        "algo": "td3bc",
        "dataset": "fl-noisy",
        "offline_steps": 40,
        "online_steps": 30,
        "seed": 5,
        "settings": {
            "dataset_episodes": 4, "hidden": "16x2", "batch_size": 32, "num_envs": 2,
            "warmup_steps": 5, "eval_every": 30, "eval_trials": 3, "final_eval_trials": 6,
            "log_every": 10, "checkpoint_every": 50
        },
        "env": { "randomization": "report" }
    });
    let tmp = temp_dir("same-run");
    let spec_file = tmp.path().join("spec.json");
    std::fs::write(&spec_file, spec.to_string()).unwrap();
    let cli_dir = tmp.path().join("cli");
    let out = Command::new(GYRO_SERVER)
        .args(["train", "--spec"])
        .arg(&spec_file)
        .arg("--out")
        .arg(&cli_dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "train: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    let data = tmp.path().join("data");
    let server = learner(GYRO_SERVER, &data, &[]);
    let api = server.api();
    let started = api.post_json("/api/runs", None, &spec).await;
    assert_eq!(started.status, 201, "{}", started.body);
    let id = started.json()["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(300);
    let run = loop {
        let run = api.get(&format!("/api/runs/{id}")).await.json();
        if run["status"] != "running" && run["status"] != "queued" {
            break run;
        }
        assert!(Instant::now() < deadline, "the run did not finish: {run}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(run["status"], "finished", "{run}");
    let service_dir = data.join("runs").join(&id);

    let (cli, service) = (
        events(&cli_dir.join("metrics.jsonl")),
        events(&service_dir.join("metrics.jsonl")),
    );
    assert!(cli.iter().any(|(k, _, _)| k == "eval/success_rate"));
    assert!(cli.iter().any(|(k, _, _)| k == "td3bc/lambda"));
    assert_eq!(cli.len(), service.len(), "event counts");
    for (i, (a, b)) in cli.iter().zip(&service).enumerate() {
        assert_eq!(a, b, "event {i}");
    }
    assert_eq!(report(&cli_dir), report(&service_dir), "final evaluation");
    // Both recorded the same filled-in spec and the environment it names.
    let run_file = |dir: &Path| -> Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap()
    };
    let (a, b) = (run_file(&cli_dir), run_file(&service_dir));
    assert_eq!(a["spec"], b["spec"]);
    assert_eq!(a["train"], b["train"]);
    assert_eq!(a["train"]["env"]["randomization"], "report");
    assert_eq!(a["algo_config"], b["algo_config"]);
}
