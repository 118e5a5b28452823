//! `RemoteEnv` against real `gyro-server sim` processes: sharding, determinism, failover, and
//! `gyro-server train --sim` surviving a killed server.

use std::path::Path;
use std::time::{Duration, Instant};

use gyro_learner::env::{EnvSource, LocalEnv};
use gyro_server::remote_env::{RemoteEnv, RemoteEnvOptions};
use gyro_sim::{EnvConfig, StepBuffers};
use gyro_test_support::{learner_with, sim, temp_dir, Sim, Spawn};

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

/// A `gyro-server sim` on a free loopback port, killed when dropped.
fn start_sim() -> Sim {
    sim(GYRO_SERVER, &[])
}

fn config() -> EnvConfig {
    serde_json::from_str(r#"{"episode_steps": 20}"#).unwrap()
}

fn actions(n: usize, t: usize) -> Vec<f32> {
    (0..n)
        .flat_map(|i| {
            let (i, t) = (i as f32, t as f32);
            [(0.3 * t + i).sin(), (0.2 * t + 0.5 * i).cos()]
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same(a: &StepBuffers, b: &StepBuffers, what: &str) {
    assert_eq!(bits(&a.observations), bits(&b.observations), "{what}: obs");
    assert_eq!(bits(&a.rewards), bits(&b.rewards), "{what}: rewards");
    assert_eq!(a.terminated, b.terminated, "{what}: terminated");
    assert_eq!(a.truncated, b.truncated, "{what}: truncated");
    assert_eq!(a.first, b.first, "{what}: first");
}

fn fast_options(max_wait: Duration) -> RemoteEnvOptions {
    RemoteEnvOptions {
        max_wait,
        connect_timeout: Duration::from_millis(500),
        backoff_initial: Duration::from_millis(50),
        backoff_max: Duration::from_millis(400),
        ..Default::default()
    }
}

#[test]
fn sharded_remote_env_is_deterministic_and_one_server_equals_local_env() {
    let (s1, s2) = (start_sim(), start_sim());
    let (n, seed) = (10, 7);
    let mut local = LocalEnv::new(config(), n, seed, 1).unwrap();
    let mut one = RemoteEnv::connect(std::slice::from_ref(&s1.url), config(), n, seed).unwrap();
    let urls = vec![s1.url.clone(), s2.url.clone()];
    let mut a = RemoteEnv::connect(&urls, config(), n, seed).unwrap();
    let mut b = RemoteEnv::connect(&urls, config(), n, seed).unwrap();
    let st = a.status();
    assert_eq!(st.shard_ranges, vec![(0, 5), (5, 10)]);
    assert!(st.servers.iter().all(|s| s.up));
    assert_eq!(st.servers[0].shards, vec![0]);
    assert_eq!(st.servers[1].shards, vec![1]);
    assert_eq!(a.len(), n);

    let l = local.reset().unwrap().clone();
    assert_same(one.reset().unwrap(), &l, "reset, one server");
    let ra = a.reset().unwrap().clone();
    assert_same(&ra, b.reset().unwrap(), "reset, two servers");
    assert!(ra.first.iter().all(|&f| f == 1));
    // Shard 0 keeps the LocalEnv's instance identity.
    assert_eq!(
        bits(&ra.observations[..5 * 9]),
        bits(&l.observations[..5 * 9])
    );
    for t in 1..=45 {
        let act = actions(n, t);
        let l = local.step(&act).unwrap().clone();
        assert_same(
            one.step(&act).unwrap(),
            &l,
            &format!("step {t}, one server"),
        );
        let ra = a.step(&act).unwrap().clone();
        assert_same(
            &ra,
            b.step(&act).unwrap(),
            &format!("step {t}, two servers"),
        );
        assert_eq!(ra.observations.len(), n * 9);
        assert!(ra.observations.iter().all(|x| x.is_finite()));
        assert!(ra.rewards.iter().all(|x| x.is_finite()));
        assert_eq!(bits(&ra.observations[..45]), bits(&l.observations[..45]));
        // Autoreset: truncated 20 steps after an episode's first observation (steps 20, 41),
        // first on the step after (21, 42).
        let (trunc, first) = (t == 20 || t == 41, t == 21 || t == 42);
        assert!(ra.truncated.iter().all(|&f| f == trunc as u8), "t={t}");
        assert!(ra.first.iter().all(|&f| f == first as u8), "t={t}");
        if first {
            assert!(ra.rewards.iter().all(|&r| r == 0.0));
        }
    }
    // Bad actions are refused before anything is sent.
    assert!(a.step(&[0.0; 3]).is_err());
    let mut nan = actions(n, 0);
    nan[3] = f32::NAN;
    assert!(a.step(&nan).is_err());
    assert!(a.status().servers.iter().all(|s| s.up));
}

#[test]
fn a_killed_server_s_shard_is_rehomed_and_no_server_is_an_error() {
    let (mut s1, mut s2) = (start_sim(), start_sim());
    let urls = vec![s1.url.clone(), s2.url.clone()];
    let n = 6;
    let mut env =
        RemoteEnv::connect_with(&urls, config(), n, 3, fast_options(Duration::from_secs(1)))
            .unwrap();
    env.reset().unwrap();
    for t in 0..5 {
        env.step(&actions(n, t)).unwrap();
    }
    s2.kill();
    let out = env.step(&actions(n, 5)).unwrap().clone();
    assert_eq!(out.first, vec![0, 0, 0, 1, 1, 1], "shard 1 restarts");
    assert!(out.rewards[3..].iter().all(|&r| r == 0.0));
    assert!(out.observations.iter().all(|x| x.is_finite()));
    let st = env.status();
    assert!(st.servers[0].up && !st.servers[1].up, "{st}");
    assert_eq!(st.servers[0].shards, vec![0, 1]);
    assert_eq!(st.rehomes, 1);
    // It goes on stepping on the surviving server.
    for t in 6..30 {
        let out = env.step(&actions(n, t)).unwrap();
        assert!(out.observations.iter().all(|x| x.is_finite()));
    }
    // With no server left, a step fails after the bounded wait and says why.
    s1.kill();
    let started = Instant::now();
    let err = env.step(&actions(n, 30)).unwrap_err().to_string();
    assert!(err.contains("no healthy sim server"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5));
    // Nothing listens at all: connect fails after the wait too.
    assert!(RemoteEnv::connect_with(
        &urls,
        config(),
        n,
        3,
        fast_options(Duration::from_millis(300))
    )
    .is_err());
}

fn metrics_lines(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .map(|s| s.lines().count())
        .unwrap_or(0)
}

#[test]
fn train_with_two_sims_finishes_after_one_is_killed() {
    let (s1, mut s2) = (start_sim(), start_sim());
    let tmp = temp_dir("remote-train");
    let dir = tmp.path().join("run");
    let mut train = Spawn::new(GYRO_SERVER)
        .args([
            "train",
            "--algo",
            "bc",
            "--offline-steps",
            "0",
            "--online-steps",
            "200",
            "--out",
            dir.to_str().unwrap(),
            "--sim",
            &s1.url,
            "--sim",
            &s2.url,
            "--set",
            "hidden=16x2",
            "batch_size=16",
            "num_envs=8",
            "warmup_steps=20",
            "eval_every=0",
            "eval_trials=2",
            "final_eval_trials=2",
            "checkpoint_every=0",
            "log_every=20",
        ])
        .start();
    let metrics = dir.join("metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut killed_while_running = false;
    loop {
        if metrics_lines(&metrics) >= 2 {
            killed_while_running = train.try_wait().is_none();
            s2.kill();
            break;
        }
        if train.try_wait().is_some() || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = train.wait_exit(Duration::from_secs(120));
    let log = train.stderr();
    assert!(status.success(), "train failed: {log}");
    assert!(killed_while_running, "the run ended before the kill: {log}");
    assert!(dir.join("report.json").exists());
    assert!(log.contains("re-homed shard"), "no re-home logged: {log}");
    drop(s1);
}

#[tokio::test]
async fn learner_runs_use_the_sims_given_with_sim() {
    let (s1, s2) = (start_sim(), start_sim());
    let data = temp_dir("remote-learner");
    let mut learner = learner_with(
        Spawn::new(GYRO_SERVER).env("RUST_LOG", "info"),
        data.path(),
        &["--sim", &s1.url, "--sim", &s2.url],
    );
    let api = learner.api();
    let spec = serde_json::json!({
        "algo": "bc", "offline_steps": 0, "online_steps": 100, "seed": 1,
        "settings": {"hidden": "16x2", "batch_size": 16, "num_envs": 8, "warmup_steps": 20,
            "eval_every": 0, "eval_trials": 2, "final_eval_trials": 2, "log_every": 20},
    });
    let created = api.post_json("/api/runs", None, &spec).await;
    assert_eq!(created.status, 201, "{}", created.body);
    let id = created.json()["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(30);
    let run = loop {
        let run = api.get(&format!("/api/runs/{id}")).await.json();
        if matches!(
            run["status"].as_str(),
            Some("finished" | "failed" | "stopped")
        ) {
            break run;
        }
        assert!(Instant::now() < deadline, "run did not end: {run}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    learner.kill();
    let log = learner.process.stderr();
    assert_eq!(run["status"], "finished", "{run}\n{log}");
    assert!(log.contains("remote environment connected"), "{log}");
}
