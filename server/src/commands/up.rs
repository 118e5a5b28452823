//! `up`: everything on one machine, in one process — the learner service (gRPC and HTTP with the
//! dashboard) training on the in-process simulator, with a default TRQAM run (see
//! [`default_spec`]) so a new user sees training at once. It is `gyro-server learner` plus that
//! run: the same options, the same store, and interrupted runs resume at the next start.

use std::collections::BTreeMap;
use std::time::Duration;

use clap::Args;

use crate::learner_service::auth::Token;
use crate::learner_service::manager::Manager;
use crate::learner_service::spec::RunSpec;
use crate::learner_service::store::Status;
use crate::learner_service::{self, LearnerArgs};

#[derive(Args, Debug)]
pub struct UpArgs {
    #[command(flatten)]
    pub server: LearnerArgs,
    /// Start no default run.
    #[arg(long)]
    pub no_default_run: bool,
    /// Stop after this many seconds (0: run until interrupted). Unfinished runs resume at the
    /// next start.
    #[arg(long, default_value_t = 0.0)]
    pub duration: f64,
}

/// The default run: TRQAM on `fl-noisy` data — the budget of `experiments/flow-comparison.json`
/// (2 000 BC pretraining updates, 3 000 offline, 25 000 batched online steps of 4 environments;
/// 64×2 networks), whose 20-trial evaluations first reach ≥ 95 % success after ≈ 18 s and which
/// ends after ≈ 50 s on 2 cores (Zen 5, BENCHMARKS.md), with frequent metrics and evaluations so
/// the dashboard's curves fill from the first seconds.
pub fn default_spec() -> RunSpec {
    let settings: BTreeMap<String, String> = [
        ("eval_every", "2500"),
        ("eval_trials", "20"),
        ("final_eval_trials", "100"),
        ("checkpoint_every", "2500"),
        ("log_every", "25"),
        ("hidden", "64x2"),
        ("pretrain_steps", "2000"),
        ("critic_hidden", "64x2"),
        ("num_envs", "4"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    RunSpec {
        algo: "trqam".to_string(),
        dataset: Some("fl-noisy".to_string()),
        offline_steps: Some(3_000),
        online_steps: Some(25_000),
        seed: Some(0),
        settings,
        env: None,
    }
}

/// Starts the default run unless a run is already queued or running (resumed from last time).
fn start_default_run(manager: &Manager) -> anyhow::Result<()> {
    let runs = manager.list()?;
    if let Some(active) = runs
        .iter()
        .find(|r| matches!(r.row.status, Status::Queued | Status::Running))
    {
        println!(
            "  default run: not started — {} ({}) is already training",
            active.row.id, active.row.spec.algo
        );
        return Ok(());
    }
    let spec = default_spec();
    let run = manager
        .start(&spec)
        .map_err(|e| anyhow::anyhow!("the default run was refused: {e}"))?;
    let pretraining = spec
        .settings
        .get("pretrain_steps")
        .map(|n| format!("{n} pretraining + "))
        .unwrap_or_default();
    println!(
        "  default run: {} — {} on {}, {pretraining}{} offline + {} online steps",
        run.row.id,
        spec.algo,
        spec.dataset.as_deref().unwrap_or("no dataset"),
        spec.offline_steps.unwrap_or(0),
        spec.online_steps.unwrap_or(0),
    );
    Ok(())
}

pub fn run(args: UpArgs) -> anyhow::Result<()> {
    if !(args.duration.is_finite() && args.duration >= 0.0) {
        anyhow::bail!("--duration must be ≥ 0");
    }
    let token = Token::new(args.server.token.clone())?;
    learner_service::runtime()?.block_on(async move {
        println!("gyro-server up: learner (gRPC + HTTP + dashboard) with the in-process simulator");
        let (manager, grpc, http, addrs) = learner_service::bind(&args.server).await?;
        if !args.no_default_run {
            let m = manager.clone();
            tokio::task::spawn_blocking(move || start_default_run(&m)).await??;
        }
        learner_service::announce(&addrs);
        let duration = args.duration;
        let stop = async move {
            if duration > 0.0 {
                tokio::time::sleep(Duration::from_secs_f64(duration)).await;
                println!("  stopping after {duration} s");
            } else {
                std::future::pending::<()>().await;
            }
        };
        learner_service::serve_until(manager, token, grpc, http, stop).await
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_run_is_a_valid_spec_with_pretraining_and_small_networks() {
        let spec = default_spec();
        assert_eq!(spec.algo, "trqam");
        let plan = crate::learner_service::spec::plan(&spec, std::path::Path::new("/nonexistent"))
            .expect("the default spec plans");
        assert_eq!(plan.train.pretrain_steps, 2_000);
        assert_eq!(
            (plan.train.offline_steps, plan.train.online_steps),
            (3_000, 25_000)
        );
        assert_eq!(plan.train.num_envs, 4);
        assert_eq!(plan.algo_config["hidden"], serde_json::json!([64, 64]));
        assert_eq!(
            plan.algo_config["critic_hidden"],
            serde_json::json!([64, 64])
        );
    }
}
