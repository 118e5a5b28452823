//! `sweep`: a whole sweep file on this machine, without a server — every run trained into
//! `OUT/INDEX/` (`--jobs` at once, each through [`super::train::train_into`], the orchestration
//! `train` and the learner service use), then compared ([`gyro_learner::compare`], as `compare`
//! and the service's `GET /api/sweeps/{id}`) into `OUT/comparison.md`, `comparison.json` and the
//! plots. A run whose directory already has a `report.json` is kept; an interrupted one resumes
//! from its latest checkpoint, so rerunning an interrupted sweep finishes it.
//!
//! The same file started on a learner (`gyroctl sweeps start FILE`) gives the same runs: same
//! specs, same seeds, same numbers.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::compare::Comparison;
use gyro_learner::run::{RunDir, SweepSpec};
use indicatif::MultiProgress;

use super::compare::read_run;
use super::train::{dataset_path, progress_bar, train_into, SimServers};
use crate::sweep_worker::OptionalSink;

#[derive(Args, Debug)]
pub struct SweepArgs {
    /// The sweep file (JSON; see the README's "Sweeps").
    pub file: PathBuf,
    /// Where the runs (OUT/INDEX/) and the comparison go. Default: runs/NAME.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Runs trained at once (each on one thread).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Only these indices (comma-separated); the comparison covers every finished run.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<usize>,
    /// Validate the sweep and list its runs without training.
    #[arg(long)]
    pub dry_run: bool,
    /// Run the online phases on these simulator servers instead of in process.
    #[arg(long = "sim", value_name = "URL")]
    pub sim: Vec<String>,
    /// Print the comparison as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: SweepArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("cannot read the sweep file {}", args.file.display()))?;
    let sweep =
        SweepSpec::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", args.file.display()))?;
    let planned = sweep
        .plan(&dataset_path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.file.display()))?;
    if let Some(&bad) = args.only.iter().find(|&&i| i >= planned.len()) {
        bail!(
            "--only {bad}: the sweep has {} runs (0–{})",
            planned.len(),
            planned.len() - 1
        );
    }
    if !(1..=64).contains(&args.jobs) {
        bail!("--jobs must be in 1..=64");
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(&sweep.name));
    if args.dry_run {
        for (run, plan) in &planned {
            println!(
                "{:>4}  {:<28} {:>9} updates  {}",
                run.index,
                plan.label(),
                plan.total_steps(),
                run.coordinates
            );
        }
        println!("{} runs, valid", planned.len());
        return Ok(());
    }
    let chosen: Vec<usize> = if args.only.is_empty() {
        (0..planned.len()).collect()
    } else {
        args.only.clone()
    };
    let todo: Vec<usize> = chosen
        .into_iter()
        .filter(|&i| !run_dir(&out, i).join("report.json").is_file())
        .collect();
    eprintln!(
        "sweep {}: {} runs, {} to train, {} at once, into {}",
        sweep.name,
        planned.len(),
        todo.len(),
        args.jobs,
        out.display()
    );
    let sims = SimServers::new(&args.sim, 30.0)?;
    let bars = MultiProgress::new();
    let next = AtomicUsize::new(0);
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..args.jobs.min(todo.len()) {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::SeqCst);
                let Some(&index) = todo.get(k) else { break };
                let (_, plan) = &planned[index];
                let bar = bars.add(progress_bar(&format!("{index:>3} {}", plan.label())));
                let result = RunDir::open(&run_dir(&out, index)).and_then(|dir| {
                    dir.keep_metrics_through_resume()?;
                    train_into(plan, &dir, &sims, &mut OptionalSink(None), &bar)
                });
                bar.finish_and_clear();
                match result {
                    Ok(report) => bars
                        .println(format!(
                            "run {index} ({}) finished: {:.1} % success",
                            plan.label(),
                            100.0 * report.success_rate
                        ))
                        .ok(),
                    Err(e) => {
                        failures
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push(format!("run {index}: {e}"));
                        None
                    }
                };
            });
        }
    });
    let finished: Vec<PathBuf> = (0..planned.len())
        .map(|i| run_dir(&out, i))
        .filter(|d| d.join("report.json").is_file())
        .collect();
    if !finished.is_empty() {
        let runs = finished
            .iter()
            .map(|d| read_run(d))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let comparison = Comparison::build(&runs);
        comparison
            .write(&out)
            .with_context(|| format!("cannot write the comparison to {}", out.display()))?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&comparison)?);
        } else {
            print!("{}", comparison.markdown);
            println!(
                "\n{} of {} runs compared; wrote {}",
                finished.len(),
                planned.len(),
                out.display()
            );
        }
    }
    let failures = failures.into_inner().unwrap_or_else(|e| e.into_inner());
    if !failures.is_empty() {
        bail!(
            "{} runs failed:\n  {}",
            failures.len(),
            failures.join("\n  ")
        );
    }
    Ok(())
}

/// Run `index`'s directory.
pub fn run_dir(out: &Path, index: usize) -> PathBuf {
    out.join(index.to_string())
}
