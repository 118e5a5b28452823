//! The binary and the library agree: what `gyro-server` prints is what the sim crate computes.

use gyro_sim::eval::{evaluate, EvalOptions};
use gyro_sim::{FlController, Scenario};
use gyro_test_support::workspace_binary;

#[test]
fn eval_json_of_the_binary_equals_the_library_report() {
    let out = std::process::Command::new(workspace_binary("gyro-server", "gyro-server"))
        .args([
            "eval", "--policy", "fl", "--trials", "40", "--seed", "7", "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let report = evaluate(
        &mut FlController::default(),
        &EvalOptions {
            trials: 40,
            seed: 7,
            ..EvalOptions::default()
        },
    )
    .unwrap();
    assert_eq!(printed, serde_json::to_value(&report).unwrap());
}

#[test]
fn rollout_of_the_binary_equals_the_library_trajectory() {
    let out = std::process::Command::new(workspace_binary("gyro-server", "gyro-server"))
        .args(["rollout", "--scenario", "multi-step"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let printed: gyro_sim::Trajectory = serde_json::from_slice(&out.stdout).unwrap();
    let traj = Scenario::by_name("multi-step")
        .unwrap()
        .rollout(&mut FlController::default(), |_| {})
        .unwrap();
    assert_eq!(printed, traj);
}
