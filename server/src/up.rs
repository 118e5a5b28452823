//! `up`: everything on one machine.
//!
//! The learner service and dashboard are not built yet, so `up` runs what exists for real: the
//! batched simulator driven by the FL controller, with live throughput, episode returns and a
//! periodic evaluation with the protocol of spec §8. It trains nothing and says so.

use std::time::{Duration, Instant};

use clap::Args;
use gyro_sim::eval::{evaluate, EvalOptions};
use gyro_sim::{BatchEnv, EnvConfig, FlController, Policy, PolicyInput, ACT_DIM};

#[derive(Args, Debug)]
pub struct UpArgs {
    /// Stop after this many seconds (0: run until interrupted).
    #[arg(long, default_value_t = 0.0)]
    pub duration: f64,
    /// Instances stepped together by the demo.
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Seconds between evaluations.
    #[arg(long, default_value_t = 10.0)]
    pub eval_every: f64,
}

pub fn run(args: UpArgs) -> anyhow::Result<()> {
    let valid = args.duration.is_finite()
        && args.duration >= 0.0
        && args.eval_every.is_finite()
        && args.eval_every > 0.0;
    if !valid {
        anyhow::bail!("--duration must be ≥ 0 and --eval-every > 0");
    }
    println!("gyro-server up");
    println!("  dashboard: not available yet — the learner service and HTTP dashboard are not built in this version");
    println!("  running instead: the batched simulator ({} instances) under the FL controller; no training happens", args.batch);
    let mut env = BatchEnv::new(EnvConfig::default(), args.batch, 1, 0)?;
    let mut fl = FlController::default();
    let mut obs = env.reset().observations.clone();
    let mut states = Vec::new();
    let mut actions = vec![0.0f32; args.batch * ACT_DIM];
    let mut returns = vec![0.0f64; args.batch];
    let (mut finished, mut return_sum) = (0u64, 0.0f64);
    let started = Instant::now();
    let mut last_report = Instant::now();
    let mut last_eval: Option<Instant> = None;
    let mut steps_since = 0u64;
    loop {
        if last_eval.is_none_or(|t| t.elapsed().as_secs_f64() >= args.eval_every) {
            let report = evaluate(&mut FlController::default(), &EvalOptions::default())?;
            println!(
                "  eval: success rate {:.1} % · θ MAE {:.3} rad · θ settling {} s",
                100.0 * report.success_rate,
                report.theta.mae,
                report
                    .theta
                    .settling_time
                    .map_or("—".into(), |s| format!("{s:.2}"))
            );
            last_eval = Some(Instant::now());
        }
        env.true_states(&mut states);
        fl.act(
            &PolicyInput {
                observations: &obs,
                states: &states,
            },
            &mut actions,
        )?;
        let out = env.step(&actions)?;
        for (i, ret) in returns.iter_mut().enumerate() {
            if out.first[i] == 1 {
                continue;
            }
            *ret += out.rewards[i] as f64;
            if out.truncated[i] == 1 {
                finished += 1;
                return_sum += *ret;
                *ret = 0.0;
            }
        }
        obs.copy_from_slice(&out.observations);
        steps_since += args.batch as u64;
        if last_report.elapsed() >= Duration::from_secs(2) {
            println!(
                "  sim: {:.2e} env steps/s · {} episodes · mean return {:.2}",
                steps_since as f64 / last_report.elapsed().as_secs_f64(),
                finished,
                if finished > 0 {
                    return_sum / finished as f64
                } else {
                    f64::NAN
                }
            );
            steps_since = 0;
            last_report = Instant::now();
        }
        if args.duration > 0.0 && started.elapsed().as_secs_f64() >= args.duration {
            println!("  stopped after {:.1} s", started.elapsed().as_secs_f64());
            return Ok(());
        }
    }
}
