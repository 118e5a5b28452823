//! `card`: a trained run's controller as a shippable product — the ONNX file and a card (JSON and
//! Markdown) that says what it is, how it was made and how it does, beside the classical
//! controllers on the same protocol. What `models/` holds (see `models/README.md`).
//!
//! The card evaluates the selected checkpoint's native policy (the ONNX file computes the same
//! actions to ≤ 1e-5, checked at export on the embedded test vectors and in the learner's tract
//! tests) under every condition of [`classical::reported_conditions`] (the nominal model, the
//! `report` and `original-code` randomizations, a varying disk speed, inertias ×1.5, actuator
//! noise) on the
//! run's own environment otherwise, with the evaluation protocol's defaults (200 trials, seed
//! `0x5EED_E7A1`, ±0.05 rad), and every
//! classical controller of [`gyro_sim::classical`] on the same trials.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::algo::AlgoPolicy;
use gyro_learner::export::{onnx_for_run, ExportOptions};
use gyro_learner::run::checkpoints::{self, Which};
use gyro_learner::run::read_metrics;
use gyro_sim::eval::{evaluate, EvalOptions, DEFAULT_BOUND, DEFAULT_EVAL_SEED, DEFAULT_TRIALS};
use gyro_sim::{classical, EvalReport, Policy, Scenario};
use serde::Serialize;
use serde_json::{json, Value};

#[derive(Args, Debug)]
pub struct CardArgs {
    /// The run directory (written by `gyro-server train` or `sweep`).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The controller's name: the files are NAME.onnx, NAME.json, NAME.md and NAME.step.svg.
    #[arg(long)]
    pub name: String,
    /// Where to write them.
    #[arg(long, default_value = "models")]
    pub out: PathBuf,
    /// Which checkpoint: best (the best evaluation's, else the latest) or latest.
    #[arg(long, default_value = "best")]
    pub which: Which,
    /// Trials per evaluation (the protocol's default: 200).
    #[arg(long, default_value_t = DEFAULT_TRIALS)]
    pub trials: usize,
    /// The command that reproduces the run, recorded on the card (default: `gyro-server train`
    /// with the run's recorded spec).
    #[arg(long)]
    pub reproduce: Option<String>,
    /// Print the card's JSON instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// One controller's results on one environment, as the card's tables show them.
#[derive(Serialize)]
struct Row {
    controller: String,
    /// The condition's name ([`classical::reported_conditions`]).
    condition: &'static str,
    /// Its randomization preset.
    randomization: &'static str,
    report: EvalReport,
}

pub fn run(args: CardArgs) -> anyhow::Result<()> {
    let name = args.name.trim();
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        bail!("--name `{name}` must be non-empty and use only letters, digits, '-', '_' and '.'");
    }
    let dir = &args.checkpoint;
    let (mut algo, run, selected) = checkpoints::load(dir, args.which)
        .with_context(|| format!("loading the {} checkpoint of {}", args.which, dir.display()))?;
    let export = onnx_for_run(dir, args.which, &ExportOptions::default())
        .with_context(|| format!("exporting {}", dir.display()))?;
    let label = run.label();
    // The run's own environment (friction, substeps, …) under each condition.
    let base_env = run.train.env.clone();
    let options = |c: &classical::Condition| EvalOptions {
        env: c.on(&base_env),
        trials: args.trials,
        seed: DEFAULT_EVAL_SEED,
        bound: DEFAULT_BOUND,
        threads: 1,
    };

    let conditions = classical::reported_conditions();
    let mut rows = Vec::new();
    for c in &conditions {
        let randomization = c.env.randomization.name();
        let mut policy = AlgoPolicy {
            algo: algo.as_mut(),
            rng: gyro_learner::rng::seeded(DEFAULT_EVAL_SEED ^ 0xE7A1),
            label: label.clone(),
        };
        let report = evaluate(&mut policy, &options(c))
            .with_context(|| format!("evaluating {label} under {}", c.name))?;
        rows.push(Row {
            controller: name.to_string(),
            condition: c.name,
            randomization,
            report,
        });
        for baseline in classical::names() {
            let mut controller = classical::by_name(baseline)?;
            let report = evaluate(controller.as_mut(), &options(c))
                .with_context(|| format!("evaluating {baseline} under {}", c.name))?;
            rows.push(Row {
                controller: baseline.to_string(),
                condition: c.name,
                randomization,
                report,
            });
        }
    }

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let file = |ext: &str| args.out.join(format!("{name}.{ext}"));
    write(&file("onnx"), &export.bytes)?;

    let step_svg = file("step.svg");
    let mut policy = AlgoPolicy {
        algo: algo.as_mut(),
        rng: gyro_learner::rng::seeded(1),
        label: label.clone(),
    };
    let trajectory = Scenario::by_name("step")?.rollout(&mut policy as &mut dyn Policy, |_| {})?;
    gyro_learner::plot::step_response(&step_svg, &trajectory, &format!("step — {name} ({label})"))?;

    let (env_steps, seconds) = training_of(dir);
    let reproduce = args.reproduce.clone().unwrap_or_else(|| match &run.spec {
        Some(spec) => format!(
            "gyro-server train --spec SPEC.json --out runs/{name}   # SPEC.json = this card's run_spec: {}",
            serde_json::to_string(spec).unwrap_or_default()
        ),
        None => format!("gyro-server train --algo {} (no recorded spec)", run.algo),
    });
    let card = json!({
        "name": name,
        "algorithm": run.algo,
        "label": label,
        "algo_config": run.algo_config,
        "run_spec": run.spec,
        "trained_on": base_env.randomization.name(),
        "reproduce": reproduce,
        "training": {
            "environment_steps": env_steps,
            "updates": selected.updates,
            "seconds": seconds,
            "machine": this_machine(),
        },
        "checkpoint": {"which": selected.which.as_str(), "updates": selected.updates},
        "onnx": {
            "file": format!("{name}.onnx"),
            "bytes": export.size,
            "opset": export.opset,
            "policy": export.policy,
            "observation_features": export.observation,
            "inputs": if export.noise_input.is_some() {
                json!(["observation [N, 9]", "noise [N, 2] (optional, default 0)"])
            } else {
                json!(["observation [N, 9]"])
            },
            "outputs": ["action [N, 2] in [-1, 1]; volts = 10 · action"],
            "max_test_deviation": export.max_test_deviation,
        },
        "evaluation": {
            "trials": args.trials,
            "seed": DEFAULT_EVAL_SEED,
            "bound": DEFAULT_BOUND,
            "rows": rows,
        },
        "step_response": format!("{name}.step.svg"),
    });
    write(
        &file("json"),
        serde_json::to_string_pretty(&card)?.as_bytes(),
    )?;
    write(&file("md"), markdown(&card, &rows, &conditions).as_bytes())?;

    if args.json {
        println!("{}", serde_json::to_string_pretty(&card)?);
    } else {
        let ours: Vec<String> = rows
            .iter()
            .filter(|r| r.controller == name)
            .map(|r| format!("{} {:.1} %", r.condition, 100.0 * r.report.success_rate))
            .collect();
        println!(
            "wrote {}.{{onnx,json,md,step.svg}} in {} — {label}, {} updates ({}); success {}",
            name,
            args.out.display(),
            selected.updates,
            selected.which,
            ours.join(", ")
        );
    }
    Ok(())
}

/// The machine the card is written on (the CPU model and its cores), which is where the shipped
/// runs trained; the card cannot know more of a run trained elsewhere.
fn this_machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{cores} cores of {model}")
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Environment steps and wall-clock seconds of the training, from the run's metrics (`None`
/// when it recorded none).
fn training_of(dir: &Path) -> (Option<u64>, Option<f64>) {
    let events = read_metrics(&dir.join("metrics.jsonl")).unwrap_or_default();
    let env_steps = events
        .iter()
        .filter(|e| e.key == "eval/env_steps")
        .map(|e| e.value as u64)
        .max();
    let seconds = events
        .iter()
        .map(|e| e.time)
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    (env_steps, seconds)
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or("—".into(), |x| format!("{x:.digits$}"))
}

/// The card as Markdown: what it is, how to reproduce and use it, and the tables.
fn markdown(card: &Value, rows: &[Row], conditions: &[classical::Condition]) -> String {
    let s = |v: &Value| match v {
        Value::String(s) => s.clone(),
        Value::Null => "—".into(),
        other => other.to_string(),
    };
    let name = s(&card["name"]);
    let mut md = format!(
        "# {name}\n\n{} ({}), trained on the {} model; checkpoint `{}` at {} updates.\n\n",
        s(&card["label"]),
        s(&card["onnx"]["policy"]),
        match s(&card["trained_on"]).as_str() {
            "none" => "nominal".to_string(),
            other => format!("`{other}`-randomized"),
        },
        s(&card["checkpoint"]["which"]),
        s(&card["checkpoint"]["updates"]),
    );
    let seconds = card["training"]["seconds"].as_f64();
    md.push_str(&format!(
        "- **Training**: {} environment steps, {} updates, {} on {}.\n",
        s(&card["training"]["environment_steps"]),
        s(&card["training"]["updates"]),
        seconds.map_or("—".into(), |t| format!("{:.1} min", t / 60.0)),
        s(&card["training"]["machine"]),
    ));
    md.push_str(&format!(
        "- **Reproduce**: `{}`\n- **File**: `{}` ({} bytes, ONNX opset {}); inputs {}; output {}. \
         Features are computed inside the graph from the simulator's raw observation \
         (`{}` encoding).\n\n",
        s(&card["reproduce"]),
        s(&card["onnx"]["file"]),
        s(&card["onnx"]["bytes"]),
        s(&card["onnx"]["opset"]),
        card["onnx"]["inputs"]
            .as_array()
            .map(|a| a
                .iter()
                .map(|v| format!("`{}`", s(v)))
                .collect::<Vec<_>>()
                .join(", "))
            .unwrap_or_default(),
        card["onnx"]["outputs"]
            .as_array()
            .map(|a| a
                .iter()
                .map(|v| format!("`{}`", s(v)))
                .collect::<Vec<_>>()
                .join(", "))
            .unwrap_or_default(),
        s(&card["onnx"]["observation_features"]),
    ));
    md.push_str(&format!(
        "```python\nimport numpy as np, onnxruntime as ort\n\
         session = ort.InferenceSession(\"{name}.onnx\")\n\
         # observation: [cos θ, sin θ, θ̇/10.472, cos φ, sin φ, φ̇/10.472, θ_ref/π, φ_ref/π, ω/31.416]\n\
         action = session.run([\"action\"], {{\"observation\": obs.astype(np.float32).reshape(-1, 9)}})[0]\n\
         volts = 10.0 * action\n```\n\n"
    ));
    md.push_str(&format!(
        "## Evaluation protocol: {} trials, seed 0x{:X}, ±{} rad, beside the classical controllers\n\n\
         Pairs are θ / φ; control variation is the mean |Δu| between control steps (per sample ≈ ¼ of it).\n\n",
        s(&card["evaluation"]["trials"]),
        DEFAULT_EVAL_SEED,
        DEFAULT_BOUND
    ));
    for c in conditions {
        md.push_str(&format!(
            "### {}\n\n| controller | success % | MAE [rad] | MSSE [rad] | settling [s] | control variation [V/step] | control magnitude [V] |\n|---|---:|---:|---:|---:|---:|---:|\n",
            c.title
        ));
        for row in rows.iter().filter(|x| x.condition == c.name) {
            let (t, p) = (&row.report.theta, &row.report.phi);
            let strong = if row.controller == name { "**" } else { "" };
            md.push_str(&format!(
                "| {strong}{}{strong} | {strong}{:.1}{strong} | {:.4} / {:.4} | {} / {} | {} / {} | {:.3} / {:.3} | {:.3} / {:.3} |\n",
                row.controller,
                100.0 * row.report.success_rate,
                t.mae,
                p.mae,
                cell(t.msse, 4),
                cell(p.msse, 4),
                cell(t.settling_time, 2),
                cell(p.settling_time, 2),
                t.u_variation,
                p.u_variation,
                t.u_mean,
                p.u_mean,
            ));
        }
        md.push('\n');
    }
    for c in conditions {
        for row in rows
            .iter()
            .filter(|x| x.controller == name && x.condition == c.name)
        {
            md.push_str(
                &row.report
                    .to_table(&format!("### {name}, spec §9 table — {}", c.title)),
            );
            md.push('\n');
        }
    }
    md.push_str(&format!(
        "## Step response (`step` scenario: θ_ref = 60°, from (0°, 20°) at rest, 200 RPM)\n\n![step response]({})\n",
        s(&card["step_response"])
    ));
    md
}
