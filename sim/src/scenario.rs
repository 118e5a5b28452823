//! Named scenarios for plots and regression tests (spec §10): fixed starts and reference profiles.

use crate::config::{DiskVariation, EnvConfig, References, ResetRanges, Signal};
use crate::eval::{run_trials, Trajectory};
use crate::params::FrictionPreset;
use crate::policy::Policy;
use crate::SimError;

/// A named, fully determined episode setup.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    pub name: &'static str,
    pub description: &'static str,
    pub config: EnvConfig,
}

fn deg(x: f64) -> f64 {
    x.to_radians()
}

fn constant(value: f64) -> Signal {
    Signal::Constant { value }
}

fn scheduled(theta: Signal, phi: Signal, start_theta: f64, start_phi: f64, rpm: f64) -> EnvConfig {
    EnvConfig {
        reset: ResetRanges::pinned(start_theta, start_phi, theta.at(0.0), phi.at(0.0), rpm),
        references: References::Schedule { theta, phi },
        ..EnvConfig::default()
    }
}

fn varying_disk(frequency_hz: f64) -> EnvConfig {
    EnvConfig {
        inertia_scale: 1.25,
        disk_variation: Some(DiskVariation {
            amplitude_rpm: 50.0,
            frequency_hz,
        }),
        ..scheduled(constant(deg(60.0)), constant(0.0), 0.0, deg(20.0), 200.0)
    }
}

impl Scenario {
    /// Every named scenario.
    pub fn all() -> Vec<Scenario> {
        vec![
            Scenario {
                name: "step",
                description:
                    "θ_ref = 60°, φ_ref = 0°, start (0°, 20°) at rest, 200 RPM, frictionless",
                config: scheduled(constant(deg(60.0)), constant(0.0), 0.0, deg(20.0), 200.0),
            },
            Scenario {
                name: "multi-step",
                description: "θ_ref 60° then −60° (switch at 2.75 s), start at rest at 0°, 200 RPM",
                config: scheduled(
                    Signal::Step {
                        before: deg(60.0),
                        after: deg(-60.0),
                        at_s: 2.75,
                    },
                    constant(0.0),
                    0.0,
                    0.0,
                    200.0,
                ),
            },
            Scenario {
                name: "sine",
                description: "θ_ref = 60° sin(2π·0.1 t), start at rest at 0°, 200 RPM",
                config: scheduled(
                    Signal::Sine {
                        offset: 0.0,
                        amplitude: deg(60.0),
                        frequency_hz: 0.1,
                    },
                    constant(0.0),
                    0.0,
                    0.0,
                    200.0,
                ),
            },
            Scenario {
                name: "fl-check",
                description:
                    "θ_ref = 45°, φ_ref = −60°, start at rest at 0°, 300 RPM, friction Table 3",
                config: EnvConfig {
                    friction: FrictionPreset::Table3,
                    ..scheduled(constant(deg(45.0)), constant(deg(-60.0)), 0.0, 0.0, 300.0)
                },
            },
            Scenario {
                name: "varying-disk",
                description: "`step` with ω(t) = 200 RPM ± 50 RPM at 0.05 Hz, inertias ×1.25",
                config: varying_disk(0.05),
            },
            Scenario {
                name: "varying-disk-fast",
                description: "`step` with ω(t) = 200 RPM ± 50 RPM at 0.5 Hz, inertias ×1.25",
                config: varying_disk(0.5),
            },
        ]
    }

    pub fn names() -> Vec<&'static str> {
        Scenario::all().iter().map(|s| s.name).collect()
    }

    pub fn by_name(name: &str) -> Result<Scenario, SimError> {
        Scenario::all()
            .into_iter()
            .find(|s| s.name == name)
            .ok_or_else(|| SimError::UnknownName {
                kind: "scenario",
                name: name.to_string(),
                known: "step, multi-step, sine, fl-check, varying-disk, varying-disk-fast",
            })
    }

    /// The scenario's episode under `policy` (441 samples), with `adjust` applied to its config
    /// (e.g. a different substep count or the legacy inertia sign). The episode is one trial of
    /// [`run_trials`], which calls [`Policy::begin_episodes`] before the first step, so a
    /// controller with memory starts it afresh.
    pub fn rollout(
        &self,
        policy: &mut dyn Policy,
        adjust: impl FnOnce(&mut EnvConfig),
    ) -> Result<Trajectory, SimError> {
        let mut config = self.config.clone();
        adjust(&mut config);
        Ok(run_trials(policy, &config, 1, 0, 1)?.remove(0))
    }
}
