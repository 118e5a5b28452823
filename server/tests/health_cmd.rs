//! `gyro-server health` (the container images' health check) against real sim and learner
//! processes, and the environment variables the containers configure the servers with.

use std::process::{Command, Stdio};

use gyro_test_support::{temp_dir, Learner, Spawn};

const GYRO_SERVER: &str = env!("CARGO_BIN_EXE_gyro-server");

fn health(args: &[&str]) -> i32 {
    Command::new(GYRO_SERVER)
        .arg("health")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap()
        .code()
        .unwrap()
}

#[test]
fn health_probes_a_sim_over_grpc_and_a_learner_over_http_and_grpc() {
    // GYRO_SIM_LISTEN configures the sim like --listen.
    let sim = Spawn::new(GYRO_SERVER)
        .arg("sim")
        .env("GYRO_SIM_LISTEN", "127.0.0.1:0")
        .start();
    let sim_url = sim.wait_for("gyro-server sim listening on ");
    assert_eq!(health(&["--grpc", &sim_url]), 0);
    assert_eq!(health(&["--grpc", &sim_url, "--service", "nope"]), 1);

    // The learner from environment variables only (GYRO_SIMS: a comma-separated list).
    let data = temp_dir("health");
    let learner = Learner::start(
        Spawn::new(GYRO_SERVER)
            .arg("learner")
            .env("GYRO_LEARNER_LISTEN", "127.0.0.1:0")
            .env("GYRO_HTTP", "127.0.0.1:0")
            .env("GYRO_DATA", data.path())
            .env("GYRO_SIMS", format!("{sim_url},http://127.0.0.1:9")),
    );
    let data_line = format!("data: {}", data.path().display());
    let printed = learner.process.lines();
    assert!(printed.iter().any(|l| l.trim() == data_line), "{printed:?}");
    let http = format!("http://{}", learner.http);
    let grpc = learner.grpc.clone();
    assert_eq!(health(&["--http", &http]), 0);
    assert_eq!(health(&["--http", &format!("{http}/healthz")]), 0);
    assert_eq!(health(&["--http", &http, "--grpc", &grpc]), 0);
    assert_eq!(health(&["--http", &format!("{http}/no-such-page")]), 1);
    // Both must pass; a sim has no HTTP.
    assert_eq!(
        health(&["--http", &http, "--grpc", "http://127.0.0.1:9"]),
        1
    );
    drop(learner);
    drop(sim);

    // Nothing listening: unhealthy, quickly.
    let t = std::time::Instant::now();
    assert_eq!(health(&["--grpc", &sim_url, "--timeout", "2"]), 1);
    assert_eq!(health(&["--http", &http, "--timeout", "2"]), 1);
    assert!(t.elapsed().as_secs() < 10);
    // Usage: at least one of --grpc, --http.
    assert_eq!(health(&[]), 2);
}
