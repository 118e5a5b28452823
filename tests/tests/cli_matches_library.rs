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

fn write_actions(path: &std::path::Path, shape: &[u64], values: &[f32]) {
    use npyz::WriterBuilder;
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(std::io::BufWriter::new(
            std::fs::File::create(path).unwrap(),
        ))
        .begin_nd()
        .unwrap();
    w.extend(values.iter().copied()).unwrap();
    w.finish().unwrap();
}

fn read_npy<T: npyz::Deserialize>(path: &std::path::Path) -> (Vec<u64>, Vec<T>) {
    let npy = npyz::NpyFile::new(std::fs::File::open(path).unwrap()).unwrap();
    (npy.shape().to_vec(), npy.into_vec().unwrap())
}

#[test]
fn simulate_of_the_binary_equals_the_batch_env_across_an_autoreset() {
    let dir = tempfile_dir("simulate");
    let (steps, count) = (30usize, 5usize);
    // Deterministic, varied, partly saturating actions.
    let actions: Vec<f32> = (0..steps * count * 2)
        .map(|i| ((i as f32 * 0.37).sin() * 1.3).clamp(-2.0, 2.0))
        .collect();
    write_actions(
        &dir.join("a.npy"),
        &[steps as u64, count as u64, 2],
        &actions,
    );
    let config = r#"{"episode_steps": 12, "randomization": "report"}"#;
    let out = std::process::Command::new(workspace_binary("gyro-server", "gyro-server"))
        .args([
            "simulate",
            "--seed",
            "11",
            "--env-config",
            config,
            "--json",
            "--actions",
        ])
        .arg(dir.join("a.npy"))
        .arg("-o")
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["episodes_ended"], 2 * count);

    let mut env = gyro_sim::BatchEnv::new(
        gyro_sim::EnvConfig::from_json(config).unwrap(),
        count,
        11,
        1,
    )
    .unwrap();
    let mut want_obs = env.reset().observations.clone();
    let mut want_first = env.buffers().first.clone();
    for a in actions.chunks_exact(count * 2) {
        let b = env.step(a).unwrap();
        want_obs.extend_from_slice(&b.observations);
        want_first.extend_from_slice(&b.first);
    }
    let (shape, obs) = read_npy::<f32>(&dir.join("out/observations.npy"));
    assert_eq!(shape, [steps as u64 + 1, count as u64, 9]);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&obs), bits(&want_obs));
    let (_, first) = read_npy::<u8>(&dir.join("out/first.npy"));
    assert_eq!(first, want_first);
    // The autoreset happened: the instances start new episodes after step 12 and 24.
    assert!(first[13 * count..14 * count].iter().all(|&f| f == 1));

    // Bad input: a clear error, no panic.
    write_actions(&dir.join("bad.npy"), &[4, 3], &[0.0; 12]);
    let bad = std::process::Command::new(workspace_binary("gyro-server", "gyro-server"))
        .args(["simulate", "--actions"])
        .arg(dir.join("bad.npy"))
        .arg("-o")
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(2), "{err}");
    assert!(err.contains("shape [T, N, 2]"), "{err}");
    write_actions(&dir.join("nan.npy"), &[1, 1, 2], &[0.0, f32::NAN]);
    let nan = std::process::Command::new(workspace_binary("gyro-server", "gyro-server"))
        .args(["simulate", "--actions"])
        .arg(dir.join("nan.npy"))
        .arg("-o")
        .arg(dir.join("nan"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&nan.stderr);
    assert!(
        err.contains("step 0") && err.contains("not finite"),
        "{err}"
    );
}

/// A fresh directory under the system temp dir, emptied first.
fn tempfile_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("gyro-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
