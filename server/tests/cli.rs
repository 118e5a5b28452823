//! The headless commands as a user runs them: real processes, real output, real errors.

use std::process::{Command, Output};

use gyro_test_support::temp_dir;

fn gyro(args: &[&str]) -> Output {
    gyro_with(args, &[])
}

/// `gyro-server ARGS` with environment variables `envs` (and no `GYRO_LOG_FORMAT` of the caller's).
fn gyro_with(args: &[&str], envs: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gyro-server"))
        .args(args)
        .env_remove("GYRO_LOG_FORMAT")
        .envs(envs.iter().copied())
        .output()
        .expect("gyro-server runs")
}

/// Asserts the command succeeded; shows its stderr when it did not.
fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn stdout_json(out: &Output) -> serde_json::Value {
    assert_ok(out);
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

#[test]
fn rollout_prints_the_documented_json_and_draws_a_plot() {
    let dir = temp_dir("cli-rollout");
    let svg = dir.path().join("step.svg");
    let out = gyro(&[
        "rollout",
        "--policy",
        "fl",
        "--scenario",
        "step",
        "--plot",
        svg.to_str().unwrap(),
    ]);
    let v = stdout_json(&out);
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    keys.sort();
    assert_eq!(
        keys,
        [
            "omega",
            "phi",
            "phi_dot",
            "phi_ref",
            "t",
            "theta",
            "theta_dot",
            "theta_ref",
            "u_phi",
            "u_theta"
        ]
    );
    for k in keys {
        assert_eq!(v[k].as_array().unwrap().len(), 441, "{k}");
    }
    assert!((v["t"][440].as_f64().unwrap() - 5.5).abs() < 1e-9);
    assert!((v["theta_ref"][0].as_f64().unwrap() - 60f64.to_radians()).abs() < 1e-12);
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(
        plot.starts_with("<svg") && plot.contains("polyline"),
        "an SVG with lines"
    );
    let csv = gyro(&["rollout", "--scenario", "fl-check", "--format", "csv"]);
    assert!(csv.status.success());
    let text = String::from_utf8(csv.stdout).unwrap();
    assert_eq!(text.lines().count(), 442);
    assert!(
        text.starts_with("t,theta,theta_dot,phi,phi_dot,theta_ref,phi_ref,omega,u_theta,u_phi\n")
    );
}

#[test]
fn eval_prints_the_schema_and_the_table() {
    let v = stdout_json(&gyro(&[
        "eval", "--policy", "fl", "--trials", "20", "--json",
    ]));
    assert_eq!(v["trials"], 20);
    assert!(v["success_rate"].as_f64().unwrap() > 0.9);
    for axis in ["theta", "phi"] {
        let mut keys: Vec<&str> = v[axis]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                "in_bounds",
                "mae",
                "msse",
                "rise_time",
                "settling_time",
                "u_mean",
                "u_variation",
                "u_variation_per_sample",
                "unsteady"
            ]
        );
    }
    let table = gyro(&[
        "eval",
        "--trials",
        "10",
        "--friction",
        "table3",
        "--legacy-inertia-sign",
        "--no-saturation",
    ]);
    assert!(table.status.success());
    let text = String::from_utf8(table.stdout).unwrap();
    assert!(
        text.contains("| MAE [rad] |")
            && text.contains("settling time")
            && text.contains("legacy inertia sign")
    );
}

#[test]
fn eval_runs_every_classical_controller_by_name() {
    for policy in ["pid", "fl-i"] {
        let v = stdout_json(&gyro(&[
            "eval",
            "--policy",
            policy,
            "--trials",
            "20",
            "--randomization",
            "report",
            "--json",
        ]));
        assert_eq!(v["trials"], 20, "{policy}");
        // Both are tuned to hold under `report` randomization, where FL drops to a few %.
        let success = v["success_rate"].as_f64().unwrap();
        assert!(success > 0.9, "{policy}: {success}");
        assert!(v["theta"]["u_variation"].as_f64().unwrap() > 0.0);
    }
    let table = gyro(&["eval", "--policy", "pid", "--trials", "5"]);
    assert_ok(&table);
    assert!(String::from_utf8(table.stdout)
        .unwrap()
        .starts_with("pid · randomization none"));
    let rollout = stdout_json(&gyro(&[
        "rollout",
        "--policy",
        "fl-i",
        "--scenario",
        "step",
    ]));
    assert_eq!(rollout["theta"].as_array().unwrap().len(), 441);
}

/// The conditions `baselines` and `card` report, in their order.
const REPORTED_CONDITIONS: [&str; 6] = [
    "nominal",
    "report",
    "original-code",
    "varying-disk",
    "inertia-1.5",
    "actuator-noise",
];

/// (controller, condition) of each row of a `baselines` or `card` JSON table.
fn controller_condition_pairs(rows: &serde_json::Value) -> Vec<(String, String)> {
    rows.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["controller"].as_str().unwrap().to_string(),
                r["condition"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// Every condition, each with `controllers` in order.
fn every_condition_of(controllers: &[&str]) -> Vec<(String, String)> {
    REPORTED_CONDITIONS
        .iter()
        .flat_map(|c| controllers.iter().map(|k| (k.to_string(), c.to_string())))
        .collect()
}

#[test]
fn baselines_evaluates_every_classical_controller_under_every_condition() {
    let v = stdout_json(&gyro(&["baselines", "--trials", "20", "--json"]));
    assert_eq!(v["trials"], 20);
    assert_eq!(v["seed"], gyro_sim::eval::DEFAULT_EVAL_SEED);
    let results = v["results"].as_array().unwrap();
    assert_eq!(
        controller_condition_pairs(&v["results"]),
        every_condition_of(&["fl", "pid", "fl-i"])
    );
    for r in results {
        assert_eq!(r["report"]["trials"], 20);
    }
    // The same figures as `eval` of one controller under one condition.
    let eval = stdout_json(&gyro(&[
        "eval",
        "--policy",
        "fl-i",
        "--trials",
        "20",
        "--randomization",
        "original-code",
        "--json",
    ]));
    assert_eq!(results[8]["report"], eval);
    // and `eval --actuator-noise` is the `actuator-noise` condition (its noise on the same trials)
    let noisy = stdout_json(&gyro(&[
        "eval",
        "--policy",
        "fl-i",
        "--trials",
        "20",
        "--actuator-noise",
        &gyro_sim::classical::ACTUATOR_NOISE.to_string(),
        "--json",
    ]));
    assert_eq!(results[17]["report"], noisy);
    assert_ne!(
        results[2]["report"], noisy,
        "the noise changes the nominal figures"
    );
    let table = gyro(&["baselines", "--trials", "5"]);
    assert_ok(&table);
    let text = String::from_utf8(table.stdout).unwrap();
    // fl and fl-i under six conditions
    assert_eq!(text.lines().filter(|l| l.starts_with("| fl")).count(), 12);
    assert!(text.contains("| pid | original-code |"), "{text}");
    assert!(text.contains("| fl-i | inertia-1.5 |"), "{text}");
}

#[test]
fn bad_input_is_a_clear_error_without_a_panic() {
    let out = gyro(&["eval", "--policy", "lqr"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("unknown classical controller `lqr` (known: fl, pid, fl-i)"),
        "{stderr}"
    );
    let out = gyro(&["rollout", "--policy", "pid2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("fl, pid, fl-i"));
    for args in [
        vec!["eval", "--policy", "td4"],
        vec!["eval", "--policy", "lqr"],
        vec!["baselines", "--trials", "0"],
        vec!["eval", "--randomization", "reprot"],
        vec!["eval", "--friction", "table4"],
        vec!["eval", "--trials", "0"],
        vec!["eval", "--substeps", "0"],
        vec!["rollout", "--scenario", "stepp"],
        vec!["bench", "sim", "--batch", "0"],
        vec!["bench", "sim", "--batch", "999999999999"],
        vec!["bench", "sim", "--seconds", "nan"],
    ] {
        let out = gyro(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.starts_with("error:"), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}

#[test]
fn bench_sim_reports_steps_per_second_for_both_models() {
    let v = stdout_json(&gyro(&[
        "bench",
        "sim",
        "--batch",
        "256",
        "--seconds",
        "0.05",
        "--json",
    ]));
    assert!(v["env_steps_per_s"].as_f64().unwrap() > 0.0);
    let models: Vec<&str> = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["model"].as_str().unwrap())
        .collect();
    assert_eq!(models, ["none", "report"]);
    assert!(v["env_bytes"].as_u64().unwrap() > 256 * 100);
}

#[test]
fn up_says_what_it_runs_and_stops_when_asked() {
    let started = std::time::Instant::now();
    let (out, data) = up_for("0.5", &[], &[], &[]);
    assert_ok(&out);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("dashboard: http://127.0.0.1:"), "{text}");
    assert!(text.contains("default run: run-1"), "{text}");
    assert!(text.contains("stopping after 0.5 s"), "{text}");
    assert!(started.elapsed().as_secs() < 10, "the run stops promptly");
    assert!(data.path().join("runs.sqlite").is_file());
}

#[test]
fn dataset_writes_a_safetensors_file_readable_without_rust() {
    let dir = temp_dir("cli-dataset");
    let path = dir.path().join("mixed.safetensors");
    let out = gyro(&[
        "dataset",
        "--preset",
        "mixed",
        "--episodes",
        "6",
        "-o",
        path.to_str().unwrap(),
    ]);
    assert_ok(&out);
    // The safetensors layout: 8-byte little-endian header length, then a JSON header.
    let bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert_eq!(header["observations"]["shape"], serde_json::json!([660, 9]));
    assert_eq!(header["actions"]["shape"], serde_json::json!([660, 2]));
    assert_eq!(header["truncations"]["dtype"], "U8");
    let meta = &header["__metadata__"];
    assert_eq!(meta["episodes"], "6");
    assert!(meta["generating_policy"]
        .as_str()
        .unwrap()
        .starts_with("mixed"));
    assert!(meta["env_config"]
        .as_str()
        .unwrap()
        .contains("\"substeps\":4"));
    std::fs::remove_file(&path).ok();
    let bad = gyro(&[
        "dataset",
        "--preset",
        "expert",
        "-o",
        path.to_str().unwrap(),
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(!path.exists(), "nothing written on error");
}

#[test]
fn train_writes_a_complete_run_directory_and_rejects_bad_settings() {
    let dir = temp_dir("cli-train");
    let ds = dir.path().join("tiny.safetensors");
    assert!(gyro(&[
        "dataset",
        "--preset",
        "fl-expert",
        "--episodes",
        "4",
        "-o",
        ds.to_str().unwrap()
    ])
    .status
    .success());
    let out_dir = dir.path().join("run");
    let out = gyro(&[
        "train",
        "--algo",
        "bc",
        "--dataset",
        ds.to_str().unwrap(),
        "--offline-steps",
        "30",
        "--out",
        out_dir.to_str().unwrap(),
        "--set",
        "hidden=16x2",
        "batch_size=16",
        "eval_every=10",
        "eval_trials=2",
        "final_eval_trials=3",
        "checkpoint_every=10",
        "log_every=10",
    ]);
    assert_ok(&out);
    for f in [
        "metrics.jsonl",
        "report.json",
        "report.md",
        "run.json",
        "learning_curve.svg",
        "step_response.svg",
    ] {
        assert!(out_dir.join(f).exists(), "{f} missing");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["trials"], 3);
    let metrics = std::fs::read_to_string(out_dir.join("metrics.jsonl")).unwrap();
    for line in metrics.lines() {
        let e: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(
            e["key"].is_string()
                && e["value"].is_number()
                && e["step"].is_u64()
                && e["time"].is_number()
        );
    }
    assert!(metrics.contains("\"eval/success_rate\""));
    assert!(out_dir
        .join("checkpoints/step-000000030/loop.json")
        .exists());
    for bad in [
        vec!["train", "--algo", "ppo", "--dataset", "fl-expert"],
        vec![
            "train",
            "--algo",
            "bc",
            "--dataset",
            "fl-expert",
            "--set",
            "lr=fast",
        ],
        vec![
            "train",
            "--algo",
            "bc",
            "--dataset",
            "fl-expert",
            "--set",
            "colour=blue",
        ],
        vec![
            "train",
            "--algo",
            "bc",
            "--dataset",
            "/nonexistent.safetensors",
        ],
        vec![
            "train",
            "--algo",
            "bc",
            "--dataset",
            ds.to_str().unwrap(),
            "--set",
            "batch_size",
        ],
    ] {
        let out = gyro(&bad);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn train_online_from_scratch_under_randomization_records_it_and_env_steps() {
    let dir = temp_dir("cli-train-rand");
    let out_dir = dir.path().join("run");
    let common = [
        "train",
        "--algo",
        "td3",
        "--offline-steps",
        "0",
        "--online-steps",
        "40",
        "--out",
        out_dir.to_str().unwrap(),
        "--set",
        "hidden=16x2",
        "num_envs=2",
        "warmup_steps=10",
        "batch_size=16",
        "eval_every=10",
        "eval_trials=2",
        "final_eval_trials=3",
        "checkpoint_every=0",
        "log_every=10",
    ];
    let mut args = common.to_vec();
    args.extend(["--randomization", "report"]);
    let out = gyro(&args);
    assert_ok(&out);
    let run: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["train"]["env"]["randomization"], "report");
    let metrics = std::fs::read_to_string(out_dir.join("metrics.jsonl")).unwrap();
    let env_steps: Vec<(u64, f64)> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|e| e["key"] == "eval/env_steps")
        .map(|e| (e["step"].as_u64().unwrap(), e["value"].as_f64().unwrap()))
        .collect();
    // One update per batched step once the replay holds a batch (8 batched steps of 2 envs),
    // so the evaluation after update u has seen 2·(7 + u) environment steps; the final one all 80.
    assert_eq!(
        env_steps,
        [(10, 34.0), (20, 54.0), (30, 74.0), (33, 80.0)],
        "{metrics}"
    );
    // Its card: the controller and every classical one under every reported condition.
    let models = dir.path().join("models");
    let card = stdout_json(&gyro(&[
        "card",
        "--checkpoint",
        out_dir.to_str().unwrap(),
        "--name",
        "tiny",
        "--which",
        "latest",
        "--trials",
        "3",
        "--out",
        models.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(card["trained_on"], "report");
    assert_eq!(
        controller_condition_pairs(&card["evaluation"]["rows"]),
        every_condition_of(&["tiny", "fl", "pid", "fl-i"])
    );
    let md = std::fs::read_to_string(models.join("tiny.md")).unwrap();
    for heading in [
        "### Nominal model",
        "### `report` randomization",
        "### Varying disk speed (nominal model, ω = 200 ± 50 RPM at 0.5 Hz)",
        "### Inertias ×1.5",
        "### Actuator noise (nominal model, Gaussian, 0.5 V rms per axis every step)",
    ] {
        assert!(md.contains(heading), "{heading} in {md}");
    }
    for ext in ["onnx", "json", "step.svg"] {
        assert!(models.join(format!("tiny.{ext}")).is_file(), "{ext}");
    }

    let mut bad = common.to_vec();
    bad.extend(["--randomization", "wobbly"]);
    let out = gyro(&bad);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("wobbly"), "{stderr}");
}

/// `gyro-server GLOBAL… up --duration SECONDS` on free loopback ports with a fresh data dir
/// and `UP_ARGS…`; returns its output and the data dir.
fn up_for(
    seconds: &str,
    global: &[&str],
    up_args: &[&str],
    envs: &[(&str, &str)],
) -> (Output, tempfile::TempDir) {
    let data = temp_dir("cli-up");
    let mut args = global.to_vec();
    args.extend(["up", "--duration", seconds]);
    args.extend(["--listen", "127.0.0.1:0", "--http", "127.0.0.1:0"]);
    args.extend(["--data", data.path().to_str().unwrap()]);
    args.extend(up_args);
    (gyro_with(&args, envs), data)
}

/// `up` for a moment without a run, with `RUST_LOG=info`: a command that logs, starts and stops
/// by itself.
fn briefly_up(global: &[&str], envs: &[(&str, &str)]) -> Output {
    let mut envs = envs.to_vec();
    envs.push(("RUST_LOG", "info"));
    let (out, _data) = up_for("0.2", global, &["--no-default-run"], &envs);
    assert_ok(&out);
    out
}

#[test]
fn log_format_json_writes_one_json_object_per_stderr_line() {
    for out in [
        briefly_up(&["--log-format", "json"], &[]),
        briefly_up(&[], &[("GYRO_LOG_FORMAT", "json")]),
    ] {
        let stderr = String::from_utf8(out.stderr).unwrap();
        let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
        assert!(!lines.is_empty(), "no log lines");
        let messages: Vec<String> = lines
            .iter()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l)
                    .unwrap_or_else(|e| panic!("not a JSON line ({e}): {l:?}"));
                assert!(v["level"].is_string() && v["timestamp"].is_string(), "{l}");
                v["fields"]["message"]
                    .as_str()
                    .unwrap_or_default()
                    .to_string()
            })
            .collect();
        assert!(
            messages.iter().any(|m| m == "learner ready"),
            "{messages:?}"
        );
    }
    let bad = gyro(&["--log-format", "xml", "eval", "--trials", "1"]);
    assert_eq!(bad.status.code(), Some(2));
}

#[test]
fn piped_text_logs_carry_no_colour_codes() {
    let out = briefly_up(&[], &[]);
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(stderr.contains("learner ready"), "{stderr}");
    assert!(!stderr.contains("\x1b["), "ANSI escapes in {stderr:?}");
    assert!(
        serde_json::from_str::<serde_json::Value>(stderr.lines().next().unwrap()).is_err(),
        "text, not JSON: {stderr}"
    );
}
