//! `bench`: throughput measurements that print a table or JSON (never timed inside tests):
//! `sim`, `learner` (here), `http` ([`http`]) and `act` ([`act`]: serving latency).

use gyro_learner::algos::registry;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use gyro_sim::config::Randomization;
use gyro_sim::{BatchEnv, EnvConfig, ACT_DIM};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

pub mod act;
pub mod http;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Environment steps per second of the batched simulator (random actions, autoreset on).
    Sim(SimBenchArgs),
    /// Updates per second of an algorithm on synthetic batches (after a warm-up).
    Learner(LearnerBenchArgs),
    /// A bounded load test of a learner's HTTP API on loopback: requests/s and latency
    /// percentiles of GET /api/runs, /api/runs/{id}, /metrics and /healthz.
    Http(http::HttpBenchArgs),
    /// Latency and throughput of a learner's Act (REST or gRPC) on loopback: p50/p90/p99/max,
    /// requests/s and rows/s.
    Act(act::ActBenchArgs),
}

#[derive(Args, Debug)]
pub struct LearnerBenchArgs {
    /// Algorithm (as for `train --algo`).
    #[arg(long, default_value = "bc")]
    pub algo: String,
    /// Hidden widths of every network: WIDTHxDEPTH (256x3) or a comma list.
    #[arg(long, default_value = "256x3")]
    pub hidden: String,
    /// Critic ensemble size (algorithms with critics).
    #[arg(long)]
    pub critics: Option<usize>,
    /// Minibatch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Seconds of measurement after the warm-up.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Further algorithm settings, key=value.
    #[arg(long = "set", value_name = "KEY=VALUE", num_args = 1..)]
    pub settings: Vec<String>,
    #[arg(long)]
    pub json: bool,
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
        BenchCommand::Learner(args) => learner(args),
        BenchCommand::Http(args) => http::run(args),
        BenchCommand::Act(args) => act::run(args),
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

#[derive(Serialize)]
struct LearnerBenchReport {
    algo: String,
    hidden: String,
    critics: Option<usize>,
    batch: usize,
    updates: u64,
    seconds: f64,
    updates_per_s: f64,
    ms_per_update: f64,
    /// Floating-point operations of one update by the row-forward count of spec §8 (None where
    /// the algorithm has no formula here).
    gflop_per_update: Option<f64>,
    gflop_per_s: Option<f64>,
    threads: String,
    /// The f32 matrix-product kernel in use: avx512, avx2, portable or candle (`GYRO_GEMM`).
    gemm: &'static str,
}

fn learner(args: LearnerBenchArgs) -> anyhow::Result<()> {
    use gyro_learner::replay::Batch;
    use rand::Rng;
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        anyhow::bail!("--seconds must be in (0, 3600], got {}", args.seconds);
    }
    if args.batch == 0 || args.batch > 65_536 {
        anyhow::bail!("--batch must be in 1..=65536, got {}", args.batch);
    }
    let entry = registry::lookup(&args.algo)?;
    let mut settings: Vec<(String, String)> = vec![("hidden".into(), args.hidden.clone())];
    // --hidden sizes every network of the algorithm, its critics too.
    if entry.defaults().get("critic_hidden").is_some() {
        settings.push(("critic_hidden".into(), args.hidden.clone()));
    }
    if let Some(e) = args.critics {
        settings.push(("critics".into(), e.to_string()));
    }
    for s in &args.settings {
        let (k, v) = s
            .split_once('=')
            .with_context(|| format!("setting `{s}` is not KEY=VALUE"))?;
        settings.push((k.to_string(), v.to_string()));
    }
    let config = entry.configure(&settings)?;
    let facts = entry.facts(&config, 1, args.batch)?;
    let mut algo = registry::build_from_config(entry, &config, 0)?;
    let mut rng = gyro_learner::rng::seeded(7);
    let dev = candle_core::Device::Cpu;
    let b = args.batch;
    let mut column = |width: usize, lo: f32, hi: f32| -> anyhow::Result<candle_core::Tensor> {
        let v: Vec<f32> = (0..b * width).map(|_| rng.random_range(lo..=hi)).collect();
        Ok(candle_core::Tensor::from_vec(v, (b, width), &dev)?)
    };
    let batch = Batch {
        observations: column(gyro_sim::OBS_DIM, -1.0, 1.0)?,
        actions: column(gyro_sim::ACT_DIM, -1.0, 1.0)?,
        rewards: column(1, -2.0, 0.0)?.flatten_all()?,
        next_observations: column(gyro_sim::OBS_DIM, -1.0, 1.0)?,
        terminals: candle_core::Tensor::zeros(b, candle_core::DType::F32, &dev)?,
        truncations: candle_core::Tensor::zeros(b, candle_core::DType::F32, &dev)?,
    };
    let mut rng = gyro_learner::rng::seeded(8);
    for _ in 0..3 {
        algo.update(&batch, &mut rng)?;
    }
    let bar = ProgressBar::new_spinner().with_message(format!("timing {} updates", args.algo));
    let start = Instant::now();
    let mut updates = 0u64;
    while start.elapsed().as_secs_f64() < args.seconds {
        algo.update(&batch, &mut rng)?;
        updates += 1;
        bar.tick();
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let (critics, gflop) = (facts.critics, facts.gflop_per_update);
    let ups = updates as f64 / seconds;
    let report = LearnerBenchReport {
        algo: args.algo.clone(),
        hidden: args.hidden.clone(),
        critics,
        batch: b,
        updates,
        seconds,
        updates_per_s: ups,
        ms_per_update: 1e3 / ups,
        gflop_per_update: gflop,
        gflop_per_s: gflop.map(|g| g * ups),
        threads: std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
        gemm: gyro_learner::gemm::kernel().map_or("candle", |k| k.name()),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} · hidden {} · critics {} · batch {} · {} kernel: {:.2} updates/s ({:.1} ms/update){}",
            report.algo,
            report.hidden,
            report.critics.map_or("—".into(), |c| c.to_string()),
            report.batch,
            report.gemm,
            report.updates_per_s,
            report.ms_per_update,
            match (report.gflop_per_update, report.gflop_per_s) {
                (Some(g), Some(r)) => format!(" · {g:.2} GFLOP/update · {r:.1} GFLOP/s"),
                _ => String::new(),
            }
        );
    }
    Ok(())
}
