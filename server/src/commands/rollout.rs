//! `rollout` and `eval`: one scenario trajectory, and the evaluation protocol, for a controller.

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use gyro_sim::eval::{evaluate, EvalOptions, DEFAULT_EVAL_SEED, DEFAULT_TRIALS};
use gyro_sim::{EnvConfig, FlController, Policy, Scenario};

use crate::util::envargs::EnvArgs;

/// The controllers these commands can run.
pub fn policy_by_name(name: &str) -> anyhow::Result<Box<dyn Policy>> {
    match name {
        "fl" => Ok(Box::new(FlController::default())),
        other => bail!("unknown policy `{other}` (known: fl; trained policies arrive with `--checkpoint` once the learner exists)"),
    }
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Json,
    Csv,
}

#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Controller: fl (feedback linearization on the nominal model).
    #[arg(long, default_value = "fl")]
    pub policy: String,
    /// Scenario: step, multi-step, sine, fl-check, varying-disk, varying-disk-fast.
    #[arg(long, default_value = "step")]
    pub scenario: String,
    /// Output format on stdout. JSON keys: t, theta, theta_dot, phi, phi_dot, theta_ref, phi_ref,
    /// omega, u_theta, u_phi (arrays of 441 numbers; s, rad, rad/s, V).
    #[arg(long, value_enum, default_value = "json")]
    pub format: Format,
    /// Also draw the step response (angles and references, voltages below) to this SVG file.
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<std::path::PathBuf>,
    #[command(flatten)]
    pub env: EnvArgs,
}

pub fn rollout(args: RolloutArgs) -> anyhow::Result<()> {
    let scenario = Scenario::by_name(&args.scenario)?;
    let config = args.env.apply(scenario.config.clone())?;
    let mut policy = policy_by_name(&args.policy)?;
    let scenario = Scenario { config, ..scenario };
    let traj = scenario.rollout(policy.as_mut(), |_| {})?;
    if let Some(path) = &args.plot {
        crate::util::plot::step_response(
            path,
            &traj,
            &format!("{} — {}", scenario.name, policy.name()),
        )
        .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    match args.format {
        Format::Json => println!("{}", serde_json::to_string(&traj)?),
        Format::Csv => print!("{}", traj.to_csv()),
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Controller: fl (feedback linearization on the nominal model).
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

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let env = args.env.apply(EnvConfig::default())?;
    let mut trained_algo: Box<dyn gyro_learner::algo::Algorithm>;
    let loaded = args
        .checkpoint
        .as_deref()
        .map(crate::commands::train::load_trained)
        .transpose()?;
    let mut trained;
    let mut fl;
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
            fl = policy_by_name(&args.policy)?;
            fl.as_mut()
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
