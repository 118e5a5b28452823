//! `compare`: the comparison table and plots of several run directories (algorithms × seeds),
//! beside the report's TD3 and FL columns (spec §9).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::train::MetricEvent;
use gyro_sim::EvalReport;

use gyro_learner::run::RunFile;

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Run directories written by `gyro-server train` (grouped by their run label).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Where to write `comparison.md`, `learning_curves.svg` and `kl_tracking.svg`.
    #[arg(long, default_value = "runs/comparison")]
    pub out: PathBuf,
}

struct Run {
    label: String,
    report: EvalReport,
    events: Vec<MetricEvent>,
}

fn read_run(dir: &Path) -> anyhow::Result<Run> {
    let run: RunFile = serde_json::from_str(
        &std::fs::read_to_string(dir.join("run.json"))
            .with_context(|| format!("{}: no run.json", dir.display()))?,
    )
    .with_context(|| format!("{}: bad run.json", dir.display()))?;
    let report: EvalReport = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report.json"))
            .with_context(|| format!("{}: no report.json (did the run finish?)", dir.display()))?,
    )
    .with_context(|| format!("{}: bad report.json", dir.display()))?;
    let text = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .with_context(|| format!("{}: no metrics.jsonl", dir.display()))?;
    let events = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(serde_json::from_str::<MetricEvent>)
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{}: bad metrics.jsonl", dir.display()))?;
    let label = run.label();
    Ok(Run {
        label,
        report,
        events,
    })
}

/// What a learning curve is plotted against.
#[derive(Clone, Copy, PartialEq)]
enum Axis {
    Updates,
    /// The environment steps seen at that evaluation (`eval/env_steps`); offline evaluations (no
    /// experience yet) are left out, and so are methods with fewer than two points.
    EnvSteps,
}

/// Per method, the mean over seeds (and over the matching keys) of the evaluation values whose key
/// `pick` accepts, against `axis`.
fn mean_curves(
    names: &[&String],
    groups: &BTreeMap<String, Vec<&Run>>,
    pick: impl Fn(&str) -> bool,
    axis: Axis,
) -> Vec<(String, Vec<(f64, f64)>)> {
    let mut curves = Vec::new();
    for n in names {
        let mut by_x: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for r in &groups[*n] {
            let env_steps_at: BTreeMap<u64, f64> = r
                .events
                .iter()
                .filter(|e| e.key == "eval/env_steps")
                .map(|e| (e.step, e.value))
                .collect();
            for e in r.events.iter().filter(|e| pick(&e.key)) {
                let x = match axis {
                    Axis::Updates => Some(e.step),
                    Axis::EnvSteps => env_steps_at.get(&e.step).map(|&v| v as u64),
                };
                if let Some(x) = x {
                    by_x.entry(x).or_default().push(e.value);
                }
            }
        }
        let points: Vec<(f64, f64)> = by_x
            .iter()
            .filter(|(x, _)| axis == Axis::Updates || **x > 0)
            .map(|(x, v)| (*x as f64, mean_std(v).0))
            .collect();
        if axis == Axis::Updates || points.len() > 1 {
            curves.push(((*n).clone(), points));
        }
    }
    curves
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

fn cell(values: &[Option<f64>], digits: usize, scale: f64) -> String {
    let present: Vec<f64> = values.iter().flatten().map(|v| v * scale).collect();
    if present.is_empty() {
        return "—".into();
    }
    let (m, s) = mean_std(&present);
    if present.len() < values.len() {
        format!(
            "{m:.digits$} ± {s:.digits$} ({}/{})",
            present.len(),
            values.len()
        )
    } else {
        format!("{m:.digits$} ± {s:.digits$}")
    }
}

pub fn run(args: CompareArgs) -> anyhow::Result<()> {
    let runs: Vec<Run> = args
        .runs
        .iter()
        .map(|d| read_run(d))
        .collect::<anyhow::Result<_>>()?;
    if runs.is_empty() {
        bail!("no runs given");
    }
    let mut groups: BTreeMap<String, Vec<&Run>> = BTreeMap::new();
    for r in &runs {
        groups.entry(r.label.clone()).or_default().push(r);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut md = String::from("| metric (θ / φ) |");
    let names: Vec<&String> = groups.keys().collect();
    for n in &names {
        md.push_str(&format!(" {n} (n={}) |", groups[*n].len()));
    }
    md.push_str(
        " TD3 (report T17) | FL (report T17) | robust TD3, randomized (report T19) |\n|---|",
    );
    for _ in &names {
        md.push_str("---|");
    }
    md.push_str("---|---|---|\n");
    type Pick = fn(&EvalReport) -> (Option<f64>, Option<f64>);
    // (row, values, digits, scale, report T17 TD3, report T17 FL, report T19 robust TD3)
    let rows: [(&str, Pick, usize, f64, [&str; 3]); 9] = [
        (
            "success rate [%]",
            |r| (Some(r.success_rate), None),
            1,
            100.0,
            ["—", "—", "—"],
        ),
        (
            "MAE [rad]",
            |r| (Some(r.theta.mae), Some(r.phi.mae)),
            3,
            1.0,
            ["0.16 / 0.11", "0.2434 / 0.2931", "0.16 / 0.09"],
        ),
        (
            "MSSE [rad]",
            |r| (r.theta.msse, r.phi.msse),
            4,
            1.0,
            ["0.0060 / 0.0134", "0 / 0", "0.0071 / 0.0131"],
        ),
        (
            "in bounds [%]",
            |r| (Some(r.theta.in_bounds), Some(r.phi.in_bounds)),
            1,
            100.0,
            ["100 / 100", "100 / 100", "100 / 99.5"],
        ),
        (
            "rise time [s]",
            |r| (r.theta.rise_time, r.phi.rise_time),
            2,
            1.0,
            ["0.59 / 0.45", "1.03 / 0.99", "—"],
        ),
        (
            "settling time [s]",
            |r| (r.theta.settling_time, r.phi.settling_time),
            2,
            1.0,
            ["0.79 / 0.73", "1.79 / 1.90", "—"],
        ),
        (
            "control magnitude [V]",
            |r| (Some(r.theta.u_mean), Some(r.phi.u_mean)),
            2,
            1.0,
            ["0.86 / 0.49", "1.32 / 1.05", "0.955 / 0.735"],
        ),
        (
            "control variation per sample [V]",
            |r| {
                let finite = |v: f64| v.is_finite().then_some(v);
                (
                    finite(r.theta.u_variation_per_sample),
                    finite(r.phi.u_variation_per_sample),
                )
            },
            3,
            1.0,
            ["0.08 / 0.07", "0.12 / 0.07", "0.14 / 0.11"],
        ),
        (
            "control variation per step [V]",
            |r| (Some(r.theta.u_variation), Some(r.phi.u_variation)),
            3,
            1.0,
            ["—", "—", "—"],
        ),
    ];
    for (name, pick, digits, scale, reference) in rows {
        md.push_str(&format!("| {name} |"));
        for n in &names {
            let theta: Vec<Option<f64>> = groups[*n].iter().map(|r| pick(&r.report).0).collect();
            let phi: Vec<Option<f64>> = groups[*n].iter().map(|r| pick(&r.report).1).collect();
            if phi.iter().all(|p| p.is_none()) {
                md.push_str(&format!(" {} |", cell(&theta, digits, scale)));
            } else {
                md.push_str(&format!(
                    " {} / {} |",
                    cell(&theta, digits, scale),
                    cell(&phi, digits, scale)
                ));
            }
        }
        md.push_str(&format!(
            " {} | {} | {} |\n",
            reference[0], reference[1], reference[2]
        ));
    }
    // Learning curves against environment steps, where the runs recorded them (runs without
    // online experience have none).
    let env_curves = mean_curves(
        &names,
        &groups,
        |key| key == "eval/success_rate",
        Axis::EnvSteps,
    );
    if !env_curves.is_empty() {
        gyro_learner::plot::curves(
            &args.out.join("learning_curves_env_steps.svg"),
            &env_curves,
            "success rate (mean over seeds)",
            "environment steps",
            0.0..1.0,
        )?;
        // The mean of the two axes' MAE moves long before the success rate does.
        let mae_curves = mean_curves(
            &names,
            &groups,
            |key| key == "eval/theta_mae" || key == "eval/phi_mae",
            Axis::EnvSteps,
        );
        gyro_learner::plot::curves(
            &args.out.join("mae_env_steps.svg"),
            &mae_curves,
            "MAE, mean of θ and φ [rad] (mean over seeds)",
            "environment steps",
            0.0..std::f64::consts::PI,
        )?;
        for (what, curves, scale, digits, unit) in [
            ("success", &env_curves, 100.0, 1, " %"),
            ("MAE (mean of θ and φ, rad)", &mae_curves, 1.0, 3, ""),
        ] {
            md.push_str(&format!(
                "\n| method | {what} at each evaluation (mean over seeds), by environment steps |\n|---|---|\n"
            ));
            for (label, points) in curves.iter() {
                let cells: Vec<String> = points
                    .iter()
                    .map(|(x, y)| format!("{:.1}k: {:.digits$}{unit}", x / 1e3, scale * y))
                    .collect();
                md.push_str(&format!("| {label} | {} |\n", cells.join(", ")));
            }
        }
    }
    // Learning curves: mean success rate over seeds at each evaluation step.
    let curves = mean_curves(
        &names,
        &groups,
        |key| key == "eval/success_rate",
        Axis::Updates,
    );
    gyro_learner::plot::curves(
        &args.out.join("learning_curves.svg"),
        &curves,
        "success rate (mean over seeds)",
        "updates",
        0.0..1.0,
    )?;
    // KL tracking: every run that logged trqam/kl_ema, against its budget.
    let mut kl = Vec::new();
    let mut budget = None;
    for r in &runs {
        let points: Vec<(f64, f64)> = r
            .events
            .iter()
            .filter(|e| e.key == "trqam/kl_ema")
            .map(|e| (e.step as f64, e.value))
            .collect();
        if !points.is_empty() {
            kl.push((r.label.clone(), points));
            budget = r
                .events
                .iter()
                .find(|e| e.key == "trqam/kl_budget")
                .map(|e| e.value)
                .or(budget);
        }
    }
    if let Some(eps) = budget {
        let x_end = kl
            .iter()
            .flat_map(|(_, p)| p.iter().map(|q| q.0))
            .fold(1.0, f64::max);
        kl.push((format!("budget ε = {eps}"), vec![(0.0, eps), (x_end, eps)]));
        let y_hi = kl
            .iter()
            .flat_map(|(_, p)| p.iter().map(|q| q.1))
            .fold(eps * 1.5, f64::max);
        gyro_learner::plot::curves(
            &args.out.join("kl_tracking.svg"),
            &kl,
            "KL EMA against the budget",
            "updates",
            0.0..y_hi,
        )?;
        // Tracking error after warm-up (second half of each run).
        md.push_str("\n| run | mean D̄ over the second half | relative to ε |\n|---|---:|---:|\n");
        for (label, points) in kl.iter().filter(|(l, _)| !l.starts_with("budget")) {
            let half = &points[points.len() / 2..];
            let m = mean_std(&half.iter().map(|p| p.1).collect::<Vec<_>>()).0;
            md.push_str(&format!(
                "| {label} | {m:.3} | {:+.1} % |\n",
                100.0 * (m / eps - 1.0)
            ));
        }
    }
    std::fs::write(args.out.join("comparison.md"), &md)?;
    print!("{md}");
    println!("\nwrote {}", args.out.display());
    Ok(())
}
