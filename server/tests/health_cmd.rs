//! `gyro-server health` (the container images' health check) against real sim and learner
//! processes, and the environment variables the containers configure the servers with.

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};

/// A server child, killed when dropped; `lines` are its first stdout lines up to `until`.
struct Proc {
    child: Child,
    lines: Vec<String>,
    _stdout: BufReader<ChildStdout>,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn(args: &[&str], envs: &[(&str, &str)], until: &str) -> Proc {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gyro-server"));
    cmd.args(args)
        .env("RUST_LOG", "warn")
        .env_remove("GYRO_TOKEN")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("gyro-server starts");
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut lines = Vec::new();
    loop {
        let mut line = String::new();
        assert!(
            stdout.read_line(&mut line).unwrap() > 0,
            "exited early: {lines:?}"
        );
        let done = line.starts_with(until);
        lines.push(line.trim().to_string());
        if done {
            break;
        }
    }
    Proc {
        child,
        lines,
        _stdout: stdout,
    }
}

fn after(lines: &[String], prefix: &str) -> String {
    lines
        .iter()
        .find_map(|l| l.strip_prefix(prefix))
        .unwrap_or_else(|| panic!("no line {prefix:?} in {lines:?}"))
        .to_string()
}

fn health(args: &[&str]) -> i32 {
    Command::new(env!("CARGO_BIN_EXE_gyro-server"))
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
    let sim = spawn(
        &["sim"],
        &[("GYRO_SIM_LISTEN", "127.0.0.1:0")],
        "gyro-server sim listening on ",
    );
    let sim_url = after(&sim.lines, "gyro-server sim listening on ");
    assert_eq!(health(&["--grpc", &sim_url]), 0);
    assert_eq!(health(&["--grpc", &sim_url, "--service", "nope"]), 1);

    // The learner from environment variables only (GYRO_SIMS: a comma-separated list).
    let data = std::env::temp_dir().join(format!("gyro-health-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    let learner = spawn(
        &["learner"],
        &[
            ("GYRO_LEARNER_LISTEN", "127.0.0.1:0"),
            ("GYRO_HTTP", "127.0.0.1:0"),
            ("GYRO_DATA", data.to_str().unwrap()),
            ("GYRO_SIMS", &format!("{sim_url},http://127.0.0.1:9")),
        ],
        "dashboard: ",
    );
    assert!(
        learner
            .lines
            .iter()
            .any(|l| l == &format!("data: {}", data.display())),
        "{:?}",
        learner.lines
    );
    let http = after(&learner.lines, "learner http listening on ");
    let grpc = after(&learner.lines, "learner grpc listening on ");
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
    let _ = std::fs::remove_dir_all(&data);
}
