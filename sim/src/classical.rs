//! The robust classical baselines — the anchors the learned controllers are held against — and
//! the one registry that names every classical controller (`fl`, `pid`, `fl-i`) for the command
//! line, the comparisons and the dashboard.
//!
//! - [`Pid`]: one PID per axis on the wrapped tracking error, model-free (it reads angles,
//!   velocities and references, nothing of the model), derivative on the measured velocity (no
//!   derivative kick at reference changes), integral with **conditional integration** against
//!   the ±1 normalized action saturation: an axis's integral is frozen while its requested
//!   action is saturated and the error would push it further into saturation. Gains are volts
//!   per rad, per rad s and per rad/s.
//! - [`FlIntegral`] (`fl-i`): the §7 law ([`linearizing_torques`]) with an outer loop that adds
//!   integral action, ë = −k_p e − k_d ė − k_i ∫e (a triple pole at −σ per axis), with the same
//!   conditional integration. Integral action is the robustification chosen because what breaks
//!   FL under randomization is a bias, not a fast disturbance: Coulomb friction (up to 0.05 N m
//!   under `report`) leaves FL an offset e = f_c/(M σ²) (up to 1.5 rad on φ at σ = 3) that an
//!   integrator removes, while the ±30 % inertia error only rescales the linearized loop's gain.
//! - [`by_name`], [`names`], [`CLASSICAL`]: the registry; [`evaluate_all`] runs every entry on
//!   one protocol (`gyro-server baselines`, the comparisons' measured classical rows).
//!
//! Integrals advance by the control period T_s = [`CONTROL_PERIOD`] per step (forward Euler: the
//! integral of step k is the sum of the errors of steps 0 … k−1), one pair per instance. They are
//! zeroed by [`Policy::begin_episodes`] and, for batches that autoreset, for every instance whose
//! state is at episode time t = 0 (the first observation of its episode).
//!
//! ## Tuning (reproducible: `gyro-server baselines --tune`, or the ignored test
//! `tuning_reproduces_the_default_gains`)
//!
//! 1. Structure from pole placement on the nominal single-axis linearization at rest, φ = 0:
//!    θ̈ = k_θ u_θ / J2 and φ̈ = k_φ u_φ / J3 (M(0) = J2; friction, coupling and the other terms
//!    dropped). A PID (derivative on measurement) closes it to J s³ + k K_d s² + k K_p s + k K_i,
//!    which is J (s + σ)³ for K_d = 3σ J/k, K_p = 3σ² J/k, K_i = σ³ J/k ([`AxisGains::pid_triple_pole`]).
//!    FL with integral action makes each axis exactly that chain on the nominal model, with
//!    k_d = 3σ, k_p = 3σ², k_i = σ³ [1/s, 1/s², 1/s³] ([`AxisGains::outer_triple_pole`]).
//! 2. One parameter per axis is left, σ_θ and σ_φ. A grid search ([`tune`], grid
//!    [`TUNING_GRID`]: σ = 1, 1.5, …, 12 s⁻¹ on each axis) evaluates every pair with the
//!    evaluation protocol — 200 trials, the spec's default reset ranges — on the **tuning seed**
//!    [`TUNING_SEED`], never the evaluation seed [`crate::eval::DEFAULT_EVAL_SEED`], under the three
//!    training conditions the baselines are reported on (nominal, `report` and `original-code`
//!    randomization).
//! 3. Objective: the mean success rate over the three conditions; ties (to 1e-9) go to the lower
//!    mean MAE (mean of θ's and φ's, over the three conditions). The defaults
//!    [`PID_SIGMA`] and [`FL_I_SIGMA`] are the winners; the ignored test checks that the search
//!    still picks them.

use serde::Serialize;

use crate::batch::{wrap_angle, TrueState, ACT_DIM};
use crate::config::{DiskVariation, EnvConfig, Randomization, Range};
use crate::eval::{evaluate, EvalOptions, EvalReport, DEFAULT_BOUND};
use crate::params::{PhysParams, CONTROL_PERIOD, K_PHI, K_THETA, MAX_VOLTAGE};
use crate::policy::{
    check_action_shape, linearizing_torques, torques_to_actions, FlController, Policy, PolicyInput,
};
use crate::SimError;

/// Every classical controller: (name, what it is).
pub const CLASSICAL: &[(&str, &str)] = &[
    (
        "fl",
        "feedback linearization on the nominal model, double pole at −3 per axis (spec §7)",
    ),
    (
        "pid",
        "PID per axis, triple pole on the nominal single-axis model, conditional-integration anti-windup",
    ),
    (
        "fl-i",
        "feedback linearization with integral action, triple pole per axis, conditional-integration anti-windup",
    ),
];

/// The names of [`CLASSICAL`], as an error message lists them.
const KNOWN: &str = "fl, pid, fl-i";

/// The registry's names, in [`CLASSICAL`]'s order.
pub fn names() -> Vec<&'static str> {
    CLASSICAL.iter().map(|(name, _)| *name).collect()
}

/// The classical controller `name` with its default (tuned) gains.
pub fn by_name(name: &str) -> Result<Box<dyn Policy>, SimError> {
    match name {
        "fl" => Ok(Box::new(FlController::default())),
        "pid" => Ok(Box::new(Pid::default())),
        "fl-i" => Ok(Box::new(FlIntegral::default())),
        other => Err(SimError::UnknownName {
            kind: "classical controller",
            name: other.to_string(),
            known: KNOWN,
        }),
    }
}

/// The seed the gains are tuned on: distinct from [`crate::eval::DEFAULT_EVAL_SEED`], so the reported
/// figures are measured on initial conditions and parameter draws the tuning never saw.
pub const TUNING_SEED: u64 = 0x7E57_C1A5;

/// σ values [1/s] the tuning tries on each axis.
pub const TUNING_GRID: [f64; 23] = [
    1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0,
    10.5, 11.0, 11.5, 12.0,
];

/// Tuned triple-pole locations (σ_θ, σ_φ) [1/s] of [`Pid::default`] (see the module doc).
pub const PID_SIGMA: [f64; 2] = [8.0, 6.5];

/// Tuned triple-pole locations (σ_θ, σ_φ) [1/s] of [`FlIntegral::default`].
pub const FL_I_SIGMA: [f64; 2] = [6.0, 6.0];

/// Proportional, integral and derivative gains of one axis. For [`Pid`]: V/rad, V/(rad s),
/// V s/rad. For [`FlIntegral`]'s outer loop: 1/s², 1/s³, 1/s (desired acceleration per error).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AxisGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

impl AxisGains {
    /// The PID gains that put the poles of J ẍ = k u at −σ (triple): K_p = 3σ² J/k,
    /// K_i = σ³ J/k, K_d = 3σ J/k, for inertia `j` [kg m²] and torque per volt `k` [N m/V].
    pub fn pid_triple_pole(sigma: f64, j: f64, k: f64) -> AxisGains {
        let scale = j / k;
        AxisGains {
            kp: 3.0 * sigma * sigma * scale,
            ki: sigma * sigma * sigma * scale,
            kd: 3.0 * sigma * scale,
        }
    }

    /// The outer-loop gains of a linearized axis ë = v with a triple pole at −σ.
    pub fn outer_triple_pole(sigma: f64) -> AxisGains {
        AxisGains::pid_triple_pole(sigma, 1.0, 1.0)
    }

    /// kp·e + ki·∫e − kd·ẋ: the derivative acts on the measured rate, so a reference step
    /// kicks nothing (ė = −ẋ for a constant reference).
    #[inline]
    fn output(&self, error: f64, integral: f64, rate: f64) -> f64 {
        self.kp * error + self.ki * integral - self.kd * rate
    }
}

/// The integrators of a batch: per instance, ∫e_θ and ∫e_φ [rad s].
#[derive(Clone, Debug, Default, PartialEq)]
struct Integrals {
    per_instance: Vec<[f64; 2]>,
}

impl Integrals {
    fn begin(&mut self, instances: usize) {
        self.per_instance.clear();
        self.per_instance.resize(instances, [0.0; 2]);
    }

    /// Sizes the integrators to the batch (a new size is a new set of episodes) and zeroes those
    /// of instances at the first observation of an episode (autoreset batches).
    fn prepare(&mut self, states: &[TrueState]) {
        if self.per_instance.len() != states.len() {
            self.begin(states.len());
        }
        for (integral, s) in self.per_instance.iter_mut().zip(states) {
            if s.t == 0.0 {
                *integral = [0.0; 2];
            }
        }
    }
}

/// Conditional integration: the integral advances by T_s·e unless the requested normalized
/// action is saturated (|a| ≥ 1) and the error has its sign — integrating then would only wind
/// the integral up against a limit the actuator cannot pass.
#[inline]
fn integrate(integral: &mut f64, error: f64, requested_action: f64) {
    let pushes_into_saturation = requested_action.abs() >= 1.0 && requested_action * error > 0.0;
    if !pushes_into_saturation {
        *integral += CONTROL_PERIOD * error;
    }
}

/// Wrapped tracking errors e = wrap(ref − x) and rates of both axes.
#[inline]
fn errors_and_rates(s: &TrueState) -> ([f64; 2], [f64; 2]) {
    (
        [
            wrap_angle(s.theta_ref - s.theta),
            wrap_angle(s.phi_ref - s.phi),
        ],
        [s.theta_dot, s.phi_dot],
    )
}

/// A PID per axis (see the module doc): u = K_p e + K_i ∫e − K_d ẋ volts, no model.
#[derive(Clone, Debug, PartialEq)]
pub struct Pid {
    pub theta: AxisGains,
    pub phi: AxisGains,
    integrals: Integrals,
}

impl Pid {
    /// Triple poles at −σ_θ and −σ_φ on the nominal single-axis model (M(0) = J2, J3).
    pub fn triple_pole(sigma: [f64; 2]) -> Pid {
        let p = PhysParams::nominal();
        Pid::with_gains(
            AxisGains::pid_triple_pole(sigma[0], p.j2, K_THETA),
            AxisGains::pid_triple_pole(sigma[1], p.j3, K_PHI),
        )
    }

    pub fn with_gains(theta: AxisGains, phi: AxisGains) -> Pid {
        Pid {
            theta,
            phi,
            integrals: Integrals::default(),
        }
    }

    /// ∫e_θ, ∫e_φ [rad s] of every instance (for tests and diagnostics).
    pub fn integrals(&self) -> &[[f64; 2]] {
        &self.integrals.per_instance
    }
}

impl Default for Pid {
    fn default() -> Self {
        Pid::triple_pole(PID_SIGMA)
    }
}

impl Policy for Pid {
    fn name(&self) -> String {
        "pid".to_string()
    }

    fn begin_episodes(&mut self, instances: usize) {
        self.integrals.begin(instances);
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        check_action_shape(input, actions)?;
        self.integrals.prepare(input.states);
        let gains = [self.theta, self.phi];
        for ((s, a), integral) in input
            .states
            .iter()
            .zip(actions.chunks_mut(ACT_DIM))
            .zip(&mut self.integrals.per_instance)
        {
            let (error, rate) = errors_and_rates(s);
            for axis in 0..2 {
                let volts = gains[axis].output(error[axis], integral[axis], rate[axis]);
                let requested = volts / MAX_VOLTAGE;
                a[axis] = requested as f32;
                integrate(&mut integral[axis], error[axis], requested);
            }
        }
        Ok(())
    }
}

/// Feedback linearization with integral action (see the module doc): the §7 law on the
/// controller's model with desired accelerations v = k_p e + k_i ∫e − k_d ẋ per axis.
#[derive(Clone, Debug, PartialEq)]
pub struct FlIntegral {
    /// The model the controller inverts (FL's: nominal inertias, Table 3 friction).
    pub model: PhysParams,
    pub theta: AxisGains,
    pub phi: AxisGains,
    integrals: Integrals,
}

impl FlIntegral {
    /// Triple poles at −σ_θ and −σ_φ of the linearized axes, on FL's model.
    pub fn triple_pole(sigma: [f64; 2]) -> FlIntegral {
        FlIntegral {
            model: FlController::default().model,
            theta: AxisGains::outer_triple_pole(sigma[0]),
            phi: AxisGains::outer_triple_pole(sigma[1]),
            integrals: Integrals::default(),
        }
    }

    /// ∫e_θ, ∫e_φ [rad s] of every instance (for tests and diagnostics).
    pub fn integrals(&self) -> &[[f64; 2]] {
        &self.integrals.per_instance
    }
}

impl Default for FlIntegral {
    fn default() -> Self {
        FlIntegral::triple_pole(FL_I_SIGMA)
    }
}

impl Policy for FlIntegral {
    fn name(&self) -> String {
        "fl-i".to_string()
    }

    fn begin_episodes(&mut self, instances: usize) {
        self.integrals.begin(instances);
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        check_action_shape(input, actions)?;
        self.integrals.prepare(input.states);
        let (gt, gp) = (self.theta, self.phi);
        for ((s, a), integral) in input
            .states
            .iter()
            .zip(actions.chunks_mut(ACT_DIM))
            .zip(&mut self.integrals.per_instance)
        {
            let (error, rate) = errors_and_rates(s);
            let v_theta = gt.output(error[0], integral[0], rate[0]);
            let v_phi = gp.output(error[1], integral[1], rate[1]);
            let requested = torques_to_actions(linearizing_torques(&self.model, s, |inertia| {
                [inertia.m_theta * v_theta, inertia.j3 * v_phi]
            }));
            for axis in 0..2 {
                a[axis] = requested[axis] as f32;
                integrate(&mut integral[axis], error[axis], requested[axis]);
            }
        }
        Ok(())
    }
}

/// A condition the baselines are reported under: the spec's default environment with one
/// randomization preset, or (beyond the training distributions) a disk speed that varies,
/// heavier gimbals or a noisy actuator.
#[derive(Clone, Debug, PartialEq)]
pub struct Condition {
    /// `nominal`, `report`, `original-code`, `varying-disk`, `inertia-1.5` or `actuator-noise`.
    pub name: &'static str,
    /// What a table's heading calls it ("Nominal model", "`report` randomization", …).
    pub title: String,
    /// The condition on the spec's default environment.
    pub env: EnvConfig,
}

impl Condition {
    /// The condition on another environment (a run's own friction, substeps, reward): `base`
    /// with the fields a condition sets (randomization, inertia scale, disk variation, the
    /// disk-speed reset range and actuator noise) taken from [`Condition::env`].
    pub fn on(&self, base: &EnvConfig) -> EnvConfig {
        let mut env = base.clone();
        env.randomization = self.env.randomization;
        env.inertia_scale = self.env.inertia_scale;
        env.disk_variation = self.env.disk_variation;
        env.actuator_noise = self.env.actuator_noise;
        env.reset.omega_rpm = self.env.reset.omega_rpm;
        env
    }
}

/// Nominal model, `report` and `original-code` randomization (spec §5), in that order: the
/// distributions controllers train on, and what [`tune`] tunes the classical gains for.
pub fn conditions() -> Vec<Condition> {
    [
        ("nominal", Randomization::None),
        ("report", Randomization::Report),
        ("original-code", Randomization::OriginalCode),
    ]
    .into_iter()
    .map(|(name, randomization)| Condition {
        name,
        title: match randomization {
            Randomization::None => "Nominal model".to_string(),
            _ => format!("`{name}` randomization"),
        },
        env: EnvConfig {
            randomization,
            ..EnvConfig::default()
        },
    })
    .collect()
}

/// The disk speed of [`beyond_training`]'s `varying-disk`: ω(t) = 200 RPM + 50 RPM·sin(2π·0.5 Hz·t),
/// the fast end of the report's adaptability test (spec §5).
pub const VARYING_DISK: (f64, DiskVariation) = (
    200.0,
    DiskVariation {
        amplitude_rpm: 50.0,
        frequency_hz: 0.5,
    },
);

/// The actuator noise of [`beyond_training`]'s `actuator-noise`: Gaussian, 5 % of full scale
/// (0.5 V rms) on each axis, drawn every control step ([`EnvConfig::actuator_noise`]): enough to
/// part the controllers that reject a disturbance from those that do not (BENCHMARKS.md).
pub const ACTUATOR_NOISE: f64 = 0.05;

/// Conditions beyond the training distributions, on the nominal model otherwise: `varying-disk`
/// ([`VARYING_DISK`], every trial at 200 RPM on average), `inertia-1.5` (every inertia ×1.5) and
/// `actuator-noise` ([`ACTUATOR_NOISE`]).
pub fn beyond_training() -> Vec<Condition> {
    let (omega, variation) = VARYING_DISK;
    let mut disk = EnvConfig {
        disk_variation: Some(variation),
        ..EnvConfig::default()
    };
    disk.reset.omega_rpm = Range {
        lo: omega,
        hi: omega,
    };
    vec![
        Condition {
            name: "varying-disk",
            title: format!(
                "Varying disk speed (nominal model, ω = {omega} ± {} RPM at {} Hz)",
                variation.amplitude_rpm, variation.frequency_hz
            ),
            env: disk,
        },
        Condition {
            name: "inertia-1.5",
            title: "Inertias ×1.5 (nominal model otherwise)".to_string(),
            env: EnvConfig {
                inertia_scale: 1.5,
                ..EnvConfig::default()
            },
        },
        Condition {
            name: "actuator-noise",
            title: format!(
                "Actuator noise (nominal model, Gaussian, {} V rms per axis every step)",
                ACTUATOR_NOISE * MAX_VOLTAGE
            ),
            env: EnvConfig {
                actuator_noise: ACTUATOR_NOISE,
                ..EnvConfig::default()
            },
        },
    ]
}

/// What the tables report: [`conditions`], then [`beyond_training`].
pub fn reported_conditions() -> Vec<Condition> {
    conditions().into_iter().chain(beyond_training()).collect()
}

/// One classical controller's evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ClassicalReport {
    pub controller: &'static str,
    pub report: EvalReport,
}

/// Every controller of [`CLASSICAL`] on the protocol `env`, `trials`, `seed` (default bound).
pub fn evaluate_all(
    env: &EnvConfig,
    trials: usize,
    seed: u64,
    threads: usize,
) -> Result<Vec<ClassicalReport>, SimError> {
    let options = EvalOptions {
        env: env.clone(),
        trials,
        seed,
        bound: DEFAULT_BOUND,
        threads,
    };
    names()
        .into_iter()
        .map(|name| {
            let mut policy = by_name(name)?;
            Ok(ClassicalReport {
                controller: name,
                report: evaluate(policy.as_mut(), &options)?,
            })
        })
        .collect()
}

/// The controller families [`tune`] searches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    Pid,
    FlIntegral,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Pid => "pid",
            Family::FlIntegral => "fl-i",
        }
    }

    /// The family's controller with triple poles at −σ_θ, −σ_φ.
    pub fn controller(self, sigma: [f64; 2]) -> Box<dyn Policy> {
        match self {
            Family::Pid => Box::new(Pid::triple_pole(sigma)),
            Family::FlIntegral => Box::new(FlIntegral::triple_pole(sigma)),
        }
    }
}

/// One grid point of a tuning search.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Candidate {
    pub sigma: [f64; 2],
    /// Success rate per condition of [`conditions`], in its order.
    pub success: Vec<f64>,
    /// The objective: the mean of `success`.
    pub mean_success: f64,
    /// The tie-break: mean over conditions of (θ MAE + φ MAE) / 2 [rad].
    pub mean_mae: f64,
}

/// Evaluates `family` at every (σ_θ, σ_φ) of `grid` × `grid` under every condition with
/// `trials` trials on `seed`, and returns the candidates best first (module doc, step 3).
pub fn tune(
    family: Family,
    grid: &[f64],
    trials: usize,
    seed: u64,
    threads: usize,
) -> Result<Vec<Candidate>, SimError> {
    if grid.is_empty() || grid.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(SimError::InvalidConfig(format!(
            "the tuning grid must be non-empty with every σ > 0, got {grid:?}"
        )));
    }
    let conditions = conditions();
    let mut candidates = Vec::with_capacity(grid.len() * grid.len());
    for &sigma_theta in grid {
        for &sigma_phi in grid {
            let sigma = [sigma_theta, sigma_phi];
            let mut success = Vec::with_capacity(conditions.len());
            let mut mae = 0.0;
            for c in &conditions {
                let mut policy = family.controller(sigma);
                let report = evaluate(
                    policy.as_mut(),
                    &EvalOptions {
                        env: c.env.clone(),
                        trials,
                        seed,
                        bound: DEFAULT_BOUND,
                        threads,
                    },
                )?;
                success.push(report.success_rate);
                mae += 0.5 * (report.theta.mae + report.phi.mae);
            }
            let n = conditions.len() as f64;
            candidates.push(Candidate {
                sigma,
                mean_success: success.iter().sum::<f64>() / n,
                success,
                mean_mae: mae / n,
            });
        }
    }
    candidates.sort_by(|a, b| {
        if (a.mean_success - b.mean_success).abs() > 1e-9 {
            b.mean_success.total_cmp(&a.mean_success)
        } else {
            a.mean_mae.total_cmp(&b.mean_mae)
        }
    });
    Ok(candidates)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::{rk4, DiskSpeed, GyroOde, State, Torques};
    use crate::params::{Friction, Inertias};

    /// Runs `policy` in closed loop on a plant with parameters `params` (any friction), ZOH over
    /// T_s with 16 RK4 substeps and the ±1 action saturation, from `start` toward constant
    /// references; returns the states at every control step (steps + 1 of them).
    fn closed_loop(
        policy: &mut dyn Policy,
        params: PhysParams,
        start: TrueState,
        steps: usize,
    ) -> Vec<TrueState> {
        closed_loop_at(policy, params, start, steps, CONTROL_PERIOD)
    }

    /// [`closed_loop`] with another control period (for stateless controllers only: the
    /// integrators assume T_s).
    fn closed_loop_at(
        policy: &mut dyn Policy,
        params: PhysParams,
        start: TrueState,
        steps: usize,
        period: f64,
    ) -> Vec<TrueState> {
        policy.begin_episodes(1);
        let mut s = start;
        let mut out = vec![s];
        let observations = [0.0f32; crate::OBS_DIM];
        for _ in 0..steps {
            let mut a = [0.0f32; 2];
            policy
                .act(
                    &PolicyInput {
                        observations: &observations,
                        states: std::slice::from_ref(&s),
                    },
                    &mut a,
                )
                .unwrap();
            let sys = GyroOde {
                params,
                torques: Torques {
                    theta: K_THETA * MAX_VOLTAGE * (a[0] as f64).clamp(-1.0, 1.0),
                    phi: K_PHI * MAX_VOLTAGE * (a[1] as f64).clamp(-1.0, 1.0),
                },
                disk: DiskSpeed::constant(s.omega),
            };
            let x = State {
                theta: s.theta,
                theta_dot: s.theta_dot,
                phi: s.phi,
                phi_dot: s.phi_dot,
            };
            let x = State::from_vector(&rk4(&sys, s.t, &x.to_vector(), period, 16));
            s = TrueState {
                theta: x.theta,
                theta_dot: x.theta_dot,
                phi: x.phi,
                phi_dot: x.phi_dot,
                t: s.t + period,
                ..s
            };
            out.push(s);
        }
        out
    }

    /// A θ-only step: φ = φ_ref = 0 at rest and no disk speed keep φ at 0 exactly (every φ̈ term
    /// vanishes), so θ is the single axis M(0) = J2.
    fn theta_step(theta_ref: f64) -> TrueState {
        TrueState {
            theta_ref,
            ..TrueState::default()
        }
    }

    /// The continuous closed loop (3σ² s + σ³)/(s + σ)³ (a PID with derivative on measurement,
    /// triple pole) answers a unit step with 1 − e^{−σt}(1 + σt − σ²t²).
    fn triple_pole_step(sigma: f64, t: f64) -> f64 {
        let x = sigma * t;
        1.0 - (-x).exp() * (1.0 + x - x * x)
    }

    #[test]
    fn conditions_apply_to_any_environment_and_validate() {
        let names: Vec<&str> = reported_conditions().iter().map(|c| c.name).collect();
        assert_eq!(
            names,
            [
                "nominal",
                "report",
                "original-code",
                "varying-disk",
                "inertia-1.5",
                "actuator-noise"
            ]
        );
        let mut base = EnvConfig {
            substeps: 8,
            ..EnvConfig::default()
        };
        base.reward.k = 0.02;
        for c in reported_conditions() {
            c.env.validate().unwrap();
            assert_eq!(c.on(&EnvConfig::default()), c.env, "{}", c.name);
            let on = c.on(&base);
            assert_eq!((on.substeps, on.reward.k), (8, 0.02), "{}", c.name);
            assert_eq!(on.randomization, c.env.randomization);
        }
        let disk = &beyond_training()[0].env;
        assert_eq!(
            disk.reset.omega_rpm,
            Range {
                lo: 200.0,
                hi: 200.0
            }
        );
        assert_eq!(disk.disk_variation.unwrap().amplitude_rpm, 50.0);
    }

    #[test]
    fn triple_pole_gains_give_the_characteristic_polynomial() {
        // J s³ + k K_d s² + k K_p s + k K_i = J (s + σ)³ = J (s³ + 3σ s² + 3σ² s + σ³).
        let (j, k, sigma) = (0.0226, K_THETA, 4.0);
        let g = AxisGains::pid_triple_pole(sigma, j, k);
        assert!((k * g.kd / j - 3.0 * sigma).abs() < 1e-12);
        assert!((k * g.kp / j - 3.0 * sigma * sigma).abs() < 1e-12);
        assert!((k * g.ki / j - sigma.powi(3)).abs() < 1e-12);
        // In volts: J2/k_θ = 0.0226/0.045408 = 0.49771 V s²/rad.
        assert!((g.kp - 3.0 * 16.0 * 0.0226 / 0.045408).abs() < 1e-12);
    }

    #[test]
    fn small_steps_follow_the_continuous_triple_pole_response() {
        // σ T_s = 0.025: the sampled loop stays within 2 % of the continuous one (a gain error
        // of 2 on K_p moves the response by far more).
        let sigma = 0.5;
        let step = 0.1;
        for (name, mut policy) in [
            (
                "pid",
                Box::new(Pid::triple_pole([sigma, sigma])) as Box<dyn Policy>,
            ),
            ("fl-i", Box::new(FlIntegral::triple_pole([sigma, sigma]))),
        ] {
            // Frictionless nominal plant (FL-I's model has Table 3 friction: give the plant it too,
            // so that the linearization is exact).
            let friction = if name == "fl-i" {
                Friction::TABLE3
            } else {
                Friction::NONE
            };
            let params = PhysParams::new(&Inertias::NOMINAL, friction, false);
            let states = closed_loop(policy.as_mut(), params, theta_step(step), 400);
            let mut worst: f64 = 0.0;
            for s in &states {
                assert_eq!(s.phi, 0.0, "{name}: φ stays at 0");
                worst = worst.max((s.theta / step - triple_pole_step(sigma, s.t)).abs());
            }
            assert!(worst < 0.02, "{name}: worst deviation {worst}");
            // The overshoot is the closed form's: y' = σ e^{−x} x (3 − x) vanishes at x = σt = 3,
            // where y = 1 + 5 e^{−3} ≈ 1.249.
            let peak = 1.0 + 5.0 * (-3.0f64).exp();
            let measured = states.iter().map(|s| s.theta / step).fold(0.0, f64::max);
            assert!(
                (measured - peak).abs() < 0.02,
                "{name}: {measured} vs {peak}"
            );
        }
    }

    #[test]
    fn integral_action_removes_the_coulomb_offset_that_fl_keeps() {
        // Coulomb friction f_c on θ, below the saturation (0.454 N m). Under FL in continuous
        // time the approach from rest is critically damped with θ̇ > 0 throughout, so
        // ë + 2σė + σ²e = f_c/M and FL settles at e* = f_c/(M σ²), the edge of the band where
        // the restoring torque no longer beats friction. FL is stateless, so sampling it every
        // half millisecond gives the continuous limit; at T_s the sampled loop overshoots a little
        // and sticks just inside the band (the overshoot, and the distance from the band's edge,
        // shrink in proportion to σ × period). FL-I's integrator and PID's drive the error to 0.
        let f_c = 0.02;
        let friction = Friction {
            f_cr: f_c,
            ..Friction::TABLE3
        };
        let params = PhysParams::new(&Inertias::NOMINAL, friction, false);
        let start = theta_step(1.0);
        let offset = f_c / (params.j2 * 9.0);
        let fl_fast = closed_loop_at(&mut FlController::default(), params, start, 30_000, 5e-4);
        let e_fast = fl_fast[30_000].theta_ref - fl_fast[30_000].theta;
        assert!(
            (e_fast / offset - 1.0).abs() < 1e-3,
            "FL at 0.5 ms: error {e_fast}, closed form {offset}"
        );
        let fl_end = closed_loop(&mut FlController::default(), params, start, 300)[300];
        let e_fl = fl_end.theta_ref - fl_end.theta;
        assert!(
            e_fl > 0.8 * offset && e_fl <= offset,
            "FL at T_s: error {e_fl}, band edge {offset}"
        );
        for (name, mut policy) in [
            ("pid", Box::new(Pid::default()) as Box<dyn Policy>),
            ("fl-i", Box::new(FlIntegral::default())),
        ] {
            // Stick-slip makes the integrator hunt around the reference at the 1e-3 rad level
            // for a while (ten times inside the ±0.05 rad bound), then it stops on it.
            let states = closed_loop(policy.as_mut(), params, start, 2000);
            let error = |s: &TrueState| (s.theta_ref - s.theta).abs();
            let hunting = states[110..=300].iter().map(error).fold(0.0, f64::max);
            assert!(
                hunting < 0.05 * offset,
                "{name}: |e| up to {hunting} after 5.5 s (FL: {e_fl})"
            );
            let end = error(&states[2000]);
            assert!(end < 0.01 * offset, "{name}: final error {end}");
        }
    }

    #[test]
    fn the_integral_is_frozen_while_the_actuator_saturates() {
        // A red gimbal of 1e5 kg m²: θ moves < 1e-3 rad in 20 s, so the error stays at e, where
        // PID's K_p e is 5 V. The integral grows until the request reaches the 10 V saturation,
        // then stops: K_p e + K_i ∫e ends within one step's increment of 10 V. Without
        // anti-windup it would grow by T_s e every step, without bound.
        let inertias = Inertias {
            j_rx1: 1e5,
            ..Inertias::NOMINAL
        };
        let params = PhysParams::new(&inertias, Friction::NONE, false);
        let mut pid = Pid::default();
        let e = 0.5 * MAX_VOLTAGE / pid.theta.kp;
        let steps = 400;
        let states = closed_loop(&mut pid, params, theta_step(e), steps);
        assert!(
            states.iter().all(|s| s.theta.abs() < 1e-3),
            "θ barely moves"
        );
        let e_end = e - states[steps].theta;
        let integral = pid.integrals()[0][0];
        let request = pid.theta.kp * e_end + pid.theta.ki * integral;
        let one_step = pid.theta.ki * CONTROL_PERIOD * e;
        assert!(
            request >= MAX_VOLTAGE - 0.05 && request < MAX_VOLTAGE + one_step + 0.05,
            "request {request} V, integral {integral}"
        );
        assert!(integral < 0.5 * steps as f64 * CONTROL_PERIOD * e);
        // A request saturated from the start never integrates at all.
        let mut fli = FlIntegral::default();
        closed_loop(&mut fli, params, theta_step(2.0), 100);
        assert_eq!(fli.integrals()[0][0], 0.0);
    }

    #[test]
    fn new_episodes_start_with_zero_integrals_and_evaluations_repeat() {
        let options = EvalOptions {
            env: EnvConfig {
                randomization: Randomization::Report,
                ..EnvConfig::default()
            },
            trials: 16,
            ..EvalOptions::default()
        };
        for name in names() {
            let mut policy = by_name(name).unwrap();
            let first = evaluate(policy.as_mut(), &options).unwrap();
            let again = evaluate(policy.as_mut(), &options).unwrap();
            assert_eq!(first, again, "{name}: the same object twice");
            let fresh = evaluate(by_name(name).unwrap().as_mut(), &options).unwrap();
            assert_eq!(first, fresh, "{name}: a fresh object");
            let threaded = evaluate(
                by_name(name).unwrap().as_mut(),
                &EvalOptions {
                    threads: 2,
                    ..options.clone()
                },
            )
            .unwrap();
            assert_eq!(first, threaded, "{name}: 2 threads");
        }
        // begin_episodes zeroes, and so does a state at t = 0 (autoreset batches).
        let mut pid = Pid::default();
        let params = PhysParams::nominal();
        closed_loop(&mut pid, params, theta_step(0.05), 5);
        assert!(pid.integrals()[0][0] > 0.0);
        pid.begin_episodes(3);
        assert_eq!(pid.integrals(), [[0.0; 2]; 3]);
        let states = [
            TrueState {
                theta_ref: 0.05,
                t: 0.05,
                ..TrueState::default()
            },
            TrueState::default(),
        ];
        let obs = [0.0f32; 2 * crate::OBS_DIM];
        let mut a = [0.0f32; 4];
        let input = PolicyInput {
            observations: &obs,
            states: &states,
        };
        pid.act(&input, &mut a).unwrap();
        pid.act(&input, &mut a).unwrap();
        assert!(pid.integrals()[0][0] > 0.0);
        assert_eq!(pid.integrals()[1], [0.0; 2], "t = 0: a new episode");
    }

    #[test]
    fn the_registry_names_every_controller_and_rejects_others() {
        assert_eq!(names().join(", "), KNOWN);
        for name in names() {
            assert_eq!(by_name(name).unwrap().name(), name);
        }
        let err = by_name("lqr").err().unwrap().to_string();
        assert!(
            err.contains("lqr") && err.contains("fl, pid, fl-i"),
            "{err}"
        );
        let mut pid = Pid::default();
        let states = [TrueState::default()];
        let err = pid
            .act(
                &PolicyInput {
                    observations: &[0.0; crate::OBS_DIM],
                    states: &states,
                },
                &mut [0.0; 3],
            )
            .unwrap_err();
        assert!(matches!(
            err,
            SimError::ActionShape {
                expected: 2,
                got: 3
            }
        ));
        assert!(tune(Family::Pid, &[], 1, 0, 1).is_err());
        assert!(tune(Family::Pid, &[0.0], 1, 0, 1).is_err());
    }

    #[test]
    fn fl_through_the_shared_core_is_the_formula_of_section_7() {
        // T_θ = M(φ)(σ²e − 2σθ̇) + f_vr θ̇ − J1 sin 2φ θ̇ φ̇ + J_dx3 ω cos φ φ̇
        // T_φ = J3 σ(σe − 2φ̇) + J1 sin φ cos φ θ̇² + f_vb φ̇ − J_dx3 ω cos φ θ̇ (bit for bit).
        let fl = FlController::default();
        let p = fl.model;
        for k in 0..50 {
            let x = k as f64;
            let s = TrueState {
                theta: (0.37 * x).sin() * 3.0,
                theta_dot: (0.91 * x).cos() * 10.0,
                phi: (1.3 * x).sin() * 3.0,
                phi_dot: (0.53 * x).sin() * 10.0,
                theta_ref: (0.7 * x).cos() * 3.0,
                phi_ref: (0.2 * x).sin() * 3.0,
                omega: (0.11 * x).cos() * 31.0,
                t: 0.0,
            };
            let (sp, cp) = s.phi.sin_cos();
            let m = p.j2 - p.j1 * sp * sp;
            let e_t = wrap_angle(s.theta_ref - s.theta);
            let e_p = wrap_angle(s.phi_ref - s.phi);
            let want_theta = m * (9.0 * e_t - 6.0 * s.theta_dot) + p.friction.f_vr * s.theta_dot
                - p.j1 * (2.0 * sp * cp) * s.theta_dot * s.phi_dot
                + p.j_dx3 * s.omega * cp * s.phi_dot;
            let want_phi = p.j3 * 3.0 * (3.0 * e_p - 2.0 * s.phi_dot)
                + p.j1 * sp * cp * s.theta_dot * s.theta_dot
                + p.friction.f_vb * s.phi_dot
                - p.j_dx3 * s.omega * cp * s.theta_dot;
            let t = fl.torques(&s);
            assert_eq!(t.theta, want_theta);
            assert_eq!(t.phi, want_phi);
        }
    }

    /// Success counts of `policy` under `env` (200 trials, the evaluation seed) per band of
    /// |disk speed|: [0, 100), [100, 200), [200, 300] RPM, as (successes, trials).
    fn success_by_disk_speed(policy: &mut dyn Policy, env: &EnvConfig) -> [(usize, usize); 3] {
        let trials =
            crate::eval::run_trials(policy, env, 200, crate::eval::DEFAULT_EVAL_SEED, 1).unwrap();
        let mut bands = [(0, 0); 3];
        for tr in &trials {
            let axis = |angle: &[f64], reference: &[f64], u: &[f64]| {
                crate::eval::trial_axis(angle, reference, u, &tr.t, DEFAULT_BOUND).in_bounds
            };
            let rpm = tr.omega[0].abs() / crate::params::RPM;
            let band = &mut bands[((rpm / 100.0) as usize).min(2)];
            band.1 += 1;
            if axis(&tr.theta, &tr.theta_ref, &tr.u_theta) && axis(&tr.phi, &tr.phi_ref, &tr.u_phi)
            {
                band.0 += 1;
            }
        }
        bands
    }

    #[test]
    fn pid_at_fl_gains_loses_to_the_gyroscopic_coupling_and_high_gains_win_it_back() {
        // A decoupled PID ignores J_dx3 ω cos φ, which couples the axes into a fast nutation and
        // a slow precession mode; at FL's pole speed (σ = 3) the precession is too slowly
        // damped to settle in 5.5 s once the disk spins fast, while at slow disk speeds the
        // same PID is fine. The tuned gains damp it everywhere. (Nominal model.)
        let env = EnvConfig::default();
        let slow = success_by_disk_speed(&mut Pid::triple_pole([3.0, 3.0]), &env);
        println!("pid σ = 3: {slow:?}");
        assert!(slow[0].0 as f64 >= 0.95 * slow[0].1 as f64, "{slow:?}");
        assert!((slow[2].0 as f64) < 0.5 * slow[2].1 as f64, "{slow:?}");
        let tuned = success_by_disk_speed(&mut Pid::default(), &env);
        println!("pid tuned: {tuned:?}");
        for (ok, n) in tuned {
            assert!(ok as f64 >= 0.95 * n as f64, "{tuned:?}");
        }
    }

    /// What each ingredient buys (`cargo test --release -p gyro-sim ablations -- --ignored
    /// --nocapture`): FL at FL-I's σ without the integrator, PID without its integrator, PID at
    /// FL's σ, per condition and band of disk speed (evaluation seed, 200 trials).
    #[test]
    #[ignore]
    fn ablations() {
        let mut controllers: Vec<(&str, Box<dyn Policy>)> = vec![
            ("fl (σ 3)", Box::new(FlController::default())),
            (
                "fl at σ 6 (fl-i without ∫)",
                Box::new(FlController {
                    sigma_theta: FL_I_SIGMA[0],
                    sigma_phi: FL_I_SIGMA[1],
                    ..FlController::default()
                }),
            ),
            ("fl-i", Box::new(FlIntegral::default())),
            ("pid", Box::new(Pid::default())),
            ("pid without ∫ (PD)", {
                let mut pd = Pid::default();
                pd.theta.ki = 0.0;
                pd.phi.ki = 0.0;
                Box::new(pd)
            }),
            ("pid at σ 3", Box::new(Pid::triple_pole([3.0, 3.0]))),
        ];
        println!(
            "| controller | condition | success [%] | 0–100 RPM | 100–200 RPM | 200–300 RPM |"
        );
        println!("|---|---|---:|---:|---:|---:|");
        for c in conditions() {
            for (name, policy) in controllers.iter_mut() {
                let bands = success_by_disk_speed(policy.as_mut(), &c.env);
                let total: usize = bands.iter().map(|b| b.0).sum();
                let cells: Vec<String> = bands.iter().map(|(ok, n)| format!("{ok}/{n}")).collect();
                println!(
                    "| {name} | {} | {:.1} | {} |",
                    c.name,
                    100.0 * total as f64 / 200.0,
                    cells.join(" | ")
                );
            }
        }
    }

    /// Rerun the tuning of the module doc (release: `cargo test --release -p gyro-sim
    /// tuning_reproduces -- --ignored --nocapture`; `gyro-server baselines --tune` prints the same).
    #[test]
    #[ignore]
    fn tuning_reproduces_the_default_gains() {
        for (family, chosen) in [(Family::Pid, PID_SIGMA), (Family::FlIntegral, FL_I_SIGMA)] {
            let ranked = tune(family, &TUNING_GRID, 200, TUNING_SEED, 2).unwrap();
            for c in ranked.iter().take(5) {
                println!("{} {:?}", family.name(), c);
            }
            assert_eq!(ranked[0].sigma, chosen, "{}", family.name());
        }
    }
}
