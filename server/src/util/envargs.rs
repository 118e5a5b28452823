//! Command-line options that describe an environment, shared by every command that builds one.

use anyhow::Context;
use clap::Args;
use gyro_sim::config::Randomization;
use gyro_sim::params::FrictionPreset;
use gyro_sim::EnvConfig;

/// Model options (spec §3, §5).
#[derive(Args, Debug, Clone)]
pub struct EnvArgs {
    /// Domain randomization drawn at every reset: none, report (inertias ±30 %, friction up to
    /// 0.05) or original-code (what the report's code did).
    #[arg(long, default_value = "none", value_name = "PRESET")]
    pub randomization: String,
    /// Friction of the simulated model: none (the report's simplified model) or table3.
    #[arg(long, default_value = "none", value_name = "none|table3")]
    pub friction: String,
    /// Reproduce the report's inertia-sign bug, M(φ) = J2 + J1 sin²φ.
    #[arg(long)]
    pub legacy_inertia_sign: bool,
    /// Do not clip actions to [−1, 1] (the report's FL numbers were produced unsaturated).
    #[arg(long)]
    pub no_saturation: bool,
    /// RK4 substeps per 50 ms control step (more is more accurate and slower).
    #[arg(long, default_value_t = 4, value_name = "N")]
    pub substeps: u32,
    /// Actuator noise: the standard deviation of the Gaussian noise added to each axis's action
    /// every control step, as a fraction of full scale (0.05 = 0.5 V); 0 is none.
    #[arg(long, default_value_t = 0.0, value_name = "SIGMA")]
    pub actuator_noise: f64,
}

impl EnvArgs {
    /// Applies these options on top of `base`.
    pub fn apply(&self, mut base: EnvConfig) -> anyhow::Result<EnvConfig> {
        base.randomization = self.randomization.parse::<Randomization>()?;
        // A scenario's own friction stays unless the user asked for one explicitly.
        let friction = self.friction.parse::<FrictionPreset>()?;
        if friction != FrictionPreset::None {
            base.friction = friction;
        }
        base.legacy_inertia_sign |= self.legacy_inertia_sign;
        if self.no_saturation {
            base.saturate_actions = false;
        }
        base.substeps = self.substeps;
        if self.actuator_noise != 0.0 {
            base.actuator_noise = self.actuator_noise;
        }
        base.validate().context("invalid environment options")?;
        Ok(base)
    }
}
