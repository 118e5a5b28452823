//! `rollout`: one scenario episode with a controller, printed as JSON or CSV (and optionally
//! drawn as a step-response plot).

use anyhow::Context;
use clap::{Args, ValueEnum};
use gyro_sim::{Policy, Scenario};

use crate::util::envargs::EnvArgs;

/// The controllers `rollout` and `eval` can run by name: the classical registry
/// ([`gyro_sim::classical`]).
pub fn policy_by_name(name: &str) -> anyhow::Result<Box<dyn Policy>> {
    gyro_sim::classical::by_name(name)
        .map_err(|e| anyhow::anyhow!("{e}; for a trained run: `eval --checkpoint DIR`"))
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Json,
    Csv,
}

#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Controller: fl (feedback linearization on the nominal model), pid (PID per axis) or fl-i
    /// (FL with integral action); `gyro-server baselines` compares them.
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

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let scenario = Scenario::by_name(&args.scenario)?;
    let config = args.env.apply(scenario.config.clone())?;
    let mut policy = policy_by_name(&args.policy)?;
    let scenario = Scenario { config, ..scenario };
    let traj = scenario.rollout(policy.as_mut(), |_| {})?;
    if let Some(path) = &args.plot {
        gyro_learner::plot::step_response(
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
