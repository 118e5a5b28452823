//! `compare`: the comparison of several run directories (algorithms × seeds) beside the report's
//! TD3 and FL columns (spec §9) and the classical controllers measured on the runs' own
//! evaluation protocol (the environment and trial count each `run.json` records) — the one
//! comparison library ([`gyro_learner::compare`]) that the learner service's sweeps show too, so
//! the same runs give the same digits here and there.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::compare::{Comparison, Protocol, RunResult};
use gyro_learner::run::{read_metrics, read_run_file};
use gyro_sim::EvalReport;

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Run directories written by `gyro-server train` (grouped by their run label).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Where to write `comparison.md`, `comparison.json` and the plots (`learning_curves.svg`,
    /// `learning_curves_env_steps.svg`, `mae_env_steps.svg`, `kl_tracking.svg`).
    #[arg(long, default_value = "runs/comparison")]
    pub out: PathBuf,
    /// Print the comparison as JSON (the `comparison.json` schema, as `GET /api/sweeps/{id}`
    /// has it under `comparison`; measured classical baselines under `classical`, their cells
    /// under each row's `classical`) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// A finished run directory as the comparison reads it.
pub fn read_run(dir: &Path) -> anyhow::Result<RunResult> {
    let run = read_run_file(dir)?;
    let report: EvalReport = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report.json"))
            .with_context(|| format!("{}: no report.json (did the run finish?)", dir.display()))?,
    )
    .with_context(|| format!("{}: bad report.json", dir.display()))?;
    let events = read_metrics(&dir.join("metrics.jsonl"))?;
    Ok(RunResult {
        id: dir.display().to_string(),
        label: run.label(),
        spec: run.spec.clone(),
        report: Some(report),
        events,
    })
}

/// The protocol of a run directory's final evaluation, exactly as its `run.json` records it
/// (environment, trial count of `report.json`).
fn recorded_protocol(dir: &Path, run: &RunResult) -> Result<Protocol, String> {
    let file = read_run_file(dir).map_err(|e| e.to_string())?;
    let mut protocol = Protocol::of_train(&file.train);
    if let Some(report) = &run.report {
        protocol.trials = report.trials;
    }
    Ok(protocol)
}

pub fn run(args: CompareArgs) -> anyhow::Result<()> {
    let runs: Vec<RunResult> = args
        .runs
        .iter()
        .map(|d| read_run(d))
        .collect::<anyhow::Result<_>>()?;
    if runs.is_empty() {
        bail!("no runs given");
    }
    let protocols: Vec<Result<Protocol, String>> = args
        .runs
        .iter()
        .zip(&runs)
        .map(|(dir, run)| recorded_protocol(dir, run))
        .collect();
    let comparison = Comparison::build_with_protocols(&runs, &protocols);
    comparison
        .write(&args.out)
        .with_context(|| format!("cannot write the comparison to {}", args.out.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&comparison)?);
    } else {
        print!("{}", comparison.markdown);
        println!("\nwrote {}", args.out.display());
    }
    Ok(())
}
