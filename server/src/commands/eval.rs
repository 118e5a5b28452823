//! `eval`: the evaluation protocol (spec §8: seeded trials, the §9 metrics) for a controller
//! (`--policy fl|pid|fl-i`, the classical registry) or a trained run directory (`--checkpoint DIR`), as a table or JSON.

use clap::Args;
use gyro_sim::eval::{evaluate, EvalOptions, DEFAULT_EVAL_SEED, DEFAULT_TRIALS};
use gyro_sim::{EnvConfig, Policy};

use super::rollout::policy_by_name;
use crate::util::envargs::EnvArgs;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Controller: fl (feedback linearization on the nominal model), pid (PID per axis) or fl-i
    /// (FL with integral action); `gyro-server baselines` runs them all.
    #[arg(long, default_value = "fl", conflicts_with = "checkpoint")]
    pub policy: String,
    /// Evaluate the trained policy of a run directory (written by `gyro-server train`) instead.
    #[arg(long, value_name = "DIR")]
    pub checkpoint: Option<std::path::PathBuf>,
    /// Number of trials, each from its own seeded initial condition.
    #[arg(long, default_value_t = DEFAULT_TRIALS)]
    pub trials: usize,
    /// Evaluation seed (trial i starts from instance i of this seed).
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    pub seed: u64,
    /// In-bounds margin [rad].
    #[arg(long, default_value_t = gyro_sim::eval::DEFAULT_BOUND)]
    pub bound: f64,
    /// Threads for stepping the trials (0: all cores).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print JSON: {"trials","success_rate","theta":{…},"phi":{…}}.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub env: EnvArgs,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let env = args.env.apply(EnvConfig::default())?;
    let mut trained_algo: Box<dyn gyro_learner::algo::Algorithm>;
    let loaded = args
        .checkpoint
        .as_deref()
        .map(gyro_learner::run::load_trained)
        .transpose()?;
    let mut trained;
    let mut classical;
    let policy: &mut dyn Policy = match loaded {
        Some((algo, run, checkpoint)) => {
            trained_algo = algo;
            trained = gyro_learner::algo::AlgoPolicy {
                algo: trained_algo.as_mut(),
                rng: gyro_learner::rng::seeded(args.seed ^ 0xE7A1),
                label: format!("{} ({})", run.algo, checkpoint.display()),
            };
            &mut trained
        }
        None => {
            classical = policy_by_name(&args.policy)?;
            classical.as_mut()
        }
    };
    let options = EvalOptions {
        env,
        trials: args.trials,
        seed: args.seed,
        bound: args.bound,
        threads: args.threads,
    };
    let report = evaluate(policy, &options)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let title = format!(
            "{} · randomization {} · friction {} · {} · {}",
            policy.name(),
            options.env.randomization.name(),
            options.env.friction.name(),
            if options.env.legacy_inertia_sign {
                "legacy inertia sign"
            } else {
                "corrected model"
            },
            if options.env.saturate_actions {
                "saturated"
            } else {
                "unsaturated"
            },
        );
        print!("{}", report.to_table(&title));
    }
    Ok(())
}
