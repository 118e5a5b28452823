//! `bench`: throughput measurements that print a table or JSON (never timed inside tests).

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use gyro_sim::config::Randomization;
use gyro_sim::{BatchEnv, EnvConfig, ACT_DIM};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Environment steps per second of the batched simulator (random actions, autoreset on).
    Sim(SimBenchArgs),
}

#[derive(Args, Debug)]
pub struct SimBenchArgs {
    /// Instances stepped together.
    #[arg(long, default_value_t = 4096)]
    pub batch: usize,
    /// Threads (1: the calling thread only; 0: all cores).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Measure only this randomization preset (default: none, then report).
    #[arg(long, value_name = "PRESET")]
    pub randomization: Option<String>,
    /// RK4 substeps per control step.
    #[arg(long, default_value_t = 4)]
    pub substeps: u32,
    /// Seconds of measurement per model.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct ModelResult {
    model: String,
    env_steps: u64,
    seconds: f64,
    env_steps_per_s: f64,
    ns_per_env_step: f64,
}

#[derive(Serialize)]
struct SimBenchReport {
    batch: usize,
    threads: usize,
    substeps: u32,
    /// Steps per second of the first model measured (the default frictionless one unless chosen).
    env_steps_per_s: f64,
    results: Vec<ModelResult>,
    /// Bytes the environment holds for the whole batch.
    env_bytes: usize,
    /// Peak resident set size of this process [bytes] (Linux VmHWM).
    peak_rss_bytes: Option<u64>,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Sim(args) => sim(args),
    }
}

/// A status line of /proc/self/status in bytes (Linux only).
pub fn proc_status_bytes(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn sim(args: SimBenchArgs) -> anyhow::Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        anyhow::bail!("--seconds must be in (0, 3600], got {}", args.seconds);
    }
    let presets: Vec<Randomization> = match &args.randomization {
        Some(name) => vec![name.parse()?],
        None => vec![Randomization::None, Randomization::Report],
    };
    let mut results = Vec::new();
    let mut env_bytes = 0;
    for preset in presets {
        let config = EnvConfig {
            randomization: preset,
            substeps: args.substeps,
            ..EnvConfig::default()
        };
        let mut env =
            BatchEnv::new(config, args.batch, 1, args.threads).context("cannot build the batch")?;
        env.reset();
        env_bytes = env_bytes.max(env.memory_bytes());
        // A fixed pseudo-random action pattern: the cost of a step does not depend on its values.
        let actions: Vec<f32> = (0..args.batch * ACT_DIM)
            .map(|i| ((i as f32) * 0.7548).sin())
            .collect();
        let calibrate = Instant::now();
        let mut calib_steps = 0u64;
        while calibrate.elapsed() < Duration::from_millis(200) {
            env.step(&actions)?;
            calib_steps += 1;
        }
        let per_step = calibrate.elapsed().as_secs_f64() / calib_steps as f64;
        let steps = ((args.seconds / per_step).ceil() as u64).max(1);
        let bar = ProgressBar::new(steps).with_message(format!("{} model", preset.name()));
        bar.set_style(
            ProgressStyle::with_template("{msg:>16} [{bar:40}] {pos}/{len} batched steps ({eta})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        let start = Instant::now();
        for k in 0..steps {
            env.step(&actions)?;
            if k % 64 == 0 {
                bar.set_position(k);
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        bar.finish_and_clear();
        let env_steps = steps * args.batch as u64;
        results.push(ModelResult {
            model: preset.name().to_string(),
            env_steps,
            seconds,
            env_steps_per_s: env_steps as f64 / seconds,
            ns_per_env_step: seconds * 1e9 / env_steps as f64,
        });
    }
    let report = SimBenchReport {
        batch: args.batch,
        threads: args.threads,
        substeps: args.substeps,
        env_steps_per_s: results[0].env_steps_per_s,
        results,
        env_bytes,
        peak_rss_bytes: proc_status_bytes("VmHWM:"),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "simulator throughput · batch {} · threads {} · {} substeps",
            report.batch, report.threads, report.substeps
        );
        println!("| model | env steps/s | ns/env step |\n|---|---:|---:|");
        for r in &report.results {
            println!(
                "| {} | {:.3e} | {:.1} |",
                r.model, r.env_steps_per_s, r.ns_per_env_step
            );
        }
        println!(
            "environment memory {:.1} MiB for the batch; peak RSS {}",
            report.env_bytes as f64 / 1048576.0,
            report.peak_rss_bytes.map_or("n/a".to_string(), |b| format!(
                "{:.1} MiB",
                b as f64 / 1048576.0
            ))
        );
    }
    Ok(())
}
