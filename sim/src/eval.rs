//! The evaluation protocol and its metrics (spec §8), for any [`Policy`].
//!
//! N trials (default 200) start from N distinct seeded initial conditions — instance i of a batch
//! seeded with the evaluation seed — and run one episode with deterministic actions. Each trial
//! records 4 samples per control step plus the initial state (441 samples, 12.5 ms apart).
//!
//! Control variation is reported per control step (`u_variation`, mean |u_{k+1} − u_k| over the
//! 109 step boundaries); the report's figure is per sample (≈ ¼ of it), which the table shows too.

use serde::{Deserialize, Serialize};

use crate::batch::{wrap_angle, BatchEnv, TrueState, ACT_DIM, SAMPLES_PER_STEP};
use crate::config::EnvConfig;
use crate::params::{CONTROL_PERIOD, MAX_VOLTAGE};
use crate::policy::{Policy, PolicyInput};
use crate::SimError;

/// Default number of trials.
pub const DEFAULT_TRIALS: usize = 200;
/// Default in-bounds margin [rad].
pub const DEFAULT_BOUND: f64 = 0.05;
/// Default evaluation seed: distinct from the seeds training runs use for their own environments.
pub const DEFAULT_EVAL_SEED: u64 = 0x5EED_E7A1;
/// Largest number of trials accepted.
pub const MAX_TRIALS: usize = 1 << 20;

/// One trial, sampled every 12.5 ms. SI units: s, rad, rad/s, V.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub t: Vec<f64>,
    pub theta: Vec<f64>,
    pub theta_dot: Vec<f64>,
    pub phi: Vec<f64>,
    pub phi_dot: Vec<f64>,
    pub theta_ref: Vec<f64>,
    pub phi_ref: Vec<f64>,
    pub omega: Vec<f64>,
    /// Voltage the θ motor receives at each sample (held over each control step).
    pub u_theta: Vec<f64>,
    pub u_phi: Vec<f64>,
}

impl Trajectory {
    fn with_capacity(n: usize) -> Trajectory {
        let v = || Vec::with_capacity(n);
        Trajectory {
            t: v(),
            theta: v(),
            theta_dot: v(),
            phi: v(),
            phi_dot: v(),
            theta_ref: v(),
            phi_ref: v(),
            omega: v(),
            u_theta: v(),
            u_phi: v(),
        }
    }

    fn push(&mut self, s: &TrueState, u: [f64; 2]) {
        self.t.push(s.t);
        self.theta.push(s.theta);
        self.theta_dot.push(s.theta_dot);
        self.phi.push(s.phi);
        self.phi_dot.push(s.phi_dot);
        self.theta_ref.push(s.theta_ref);
        self.phi_ref.push(s.phi_ref);
        self.omega.push(s.omega);
        self.u_theta.push(u[0]);
        self.u_phi.push(u[1]);
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// CSV with a header line and the same columns as the JSON form.
    pub fn to_csv(&self) -> String {
        let mut out =
            String::from("t,theta,theta_dot,phi,phi_dot,theta_ref,phi_ref,omega,u_theta,u_phi\n");
        for i in 0..self.len() {
            out.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{}\n",
                self.t[i],
                self.theta[i],
                self.theta_dot[i],
                self.phi[i],
                self.phi_dot[i],
                self.theta_ref[i],
                self.phi_ref[i],
                self.omega[i],
                self.u_theta[i],
                self.u_phi[i]
            ));
        }
        out
    }
}

/// Runs one episode of `policy` in each of `trials` instances seeded with `seed`, recording
/// every trial. `threads` as in [`BatchEnv::new`].
pub fn run_trials(
    policy: &mut dyn Policy,
    config: &EnvConfig,
    trials: usize,
    seed: u64,
    threads: usize,
) -> Result<Vec<Trajectory>, SimError> {
    if trials == 0 || trials > MAX_TRIALS {
        return Err(SimError::InvalidConfig(format!(
            "trials must be in 1..={MAX_TRIALS}, got {trials}"
        )));
    }
    let mut env = BatchEnv::new(config.clone(), trials, seed, threads)?;
    let steps = config.episode_steps as usize;
    let samples = steps * SAMPLES_PER_STEP + 1;
    let mut trajectories: Vec<Trajectory> = (0..trials)
        .map(|_| Trajectory::with_capacity(samples))
        .collect();
    let mut observations = env.reset().observations.clone();
    let mut states = Vec::with_capacity(trials);
    env.true_states(&mut states);
    let mut actions = vec![0.0f32; trials * ACT_DIM];
    let policy_name = policy.name();
    // Every trial is a new episode: a controller with memory must not carry it over from a
    // previous evaluation (the same object evaluated twice gives the same report).
    policy.begin_episodes(trials);
    for step in 0..steps {
        policy.act(
            &PolicyInput {
                observations: &observations,
                states: &states,
            },
            &mut actions,
        )?;
        let (out, recorded) = env.step_recorded(&actions).map_err(|e| SimError::Policy {
            policy: policy_name.clone(),
            message: format!("produced an invalid action at step {step}: {e}"),
        })?;
        for (i, traj) in trajectories.iter_mut().enumerate() {
            let a = &actions[i * ACT_DIM..(i + 1) * ACT_DIM];
            let u = [
                config.applied_action(a[0] as f64) * MAX_VOLTAGE,
                config.applied_action(a[1] as f64) * MAX_VOLTAGE,
            ];
            if step == 0 {
                traj.push(&states[i], u);
            }
            for s in &recorded[i * SAMPLES_PER_STEP..(i + 1) * SAMPLES_PER_STEP] {
                traj.push(s, u);
            }
        }
        observations.copy_from_slice(&out.observations);
        env.true_states(&mut states);
    }
    Ok(trajectories)
}

/// Per-trial figures of one axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrialAxis {
    pub mae: f64,
    pub final_error: f64,
    pub converged: bool,
    pub in_bounds: bool,
    pub rise_time: f64,
    pub settling_time: f64,
    pub u_mean: f64,
    pub u_variation_per_step: f64,
    pub u_variation_per_sample: f64,
}

/// The metrics of one axis from its samples (angle, reference, voltage, time).
pub fn trial_axis(angle: &[f64], reference: &[f64], u: &[f64], t: &[f64], bound: f64) -> TrialAxis {
    let n = angle.len();
    assert!(n >= 2 && reference.len() == n && u.len() == n && t.len() == n);
    let err: Vec<f64> = angle
        .iter()
        .zip(reference)
        .map(|(a, r)| wrap_angle(a - r).abs())
        .collect();
    let mae = err.iter().sum::<f64>() / n as f64;
    let tail = (3 * n) / 4;
    let converged = angle[tail..]
        .windows(2)
        .all(|w| (w[1] - w[0]).abs() <= 0.025);
    let final_error = err[n - 1];
    let in_bounds = converged && final_error <= bound;
    let total = angle[n - 1] - angle[0];
    let rise_time = if total == 0.0 {
        0.0
    } else {
        angle
            .iter()
            .position(|a| (a - angle[0]) / total > 0.9)
            .map_or(t[n - 1], |j| t[j] - t[0])
    };
    let settling_time = err
        .iter()
        .rposition(|e| *e > bound)
        .map_or(0.0, |j| t[j] - t[0]);
    let u_mean = u.iter().map(|v| v.abs()).sum::<f64>() / n as f64;
    let u_variation_per_sample =
        u.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f64>() / (n - 1) as f64;
    // One value per control step: sample 1 + 4k lies in step k.
    let per_step: Vec<f64> = u
        .iter()
        .skip(1)
        .step_by(SAMPLES_PER_STEP)
        .copied()
        .collect();
    let u_variation_per_step = if per_step.len() >= 2 {
        per_step
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .sum::<f64>()
            / (per_step.len() - 1) as f64
    } else {
        0.0
    };
    TrialAxis {
        mae,
        final_error,
        converged,
        in_bounds,
        rise_time,
        settling_time,
        u_mean,
        u_variation_per_step,
        u_variation_per_sample,
    }
}

/// Aggregated metrics of one axis. Fractions in [0, 1], seconds, volts, radians; `None` where
/// no trial qualifies (MSSE over converged trials, times over in-bound trials).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisMetrics {
    pub mae: f64,
    pub msse: Option<f64>,
    pub in_bounds: f64,
    pub unsteady: f64,
    pub rise_time: Option<f64>,
    pub settling_time: Option<f64>,
    pub u_mean: f64,
    /// Mean |Δu| between consecutive control steps [V].
    pub u_variation: f64,
    /// Mean |Δu| between consecutive samples [V] (the report's convention; reports written
    /// before this field existed read as NaN).
    #[serde(default = "not_recorded")]
    pub u_variation_per_sample: f64,
}

fn not_recorded() -> f64 {
    f64::NAN
}

/// The result of an evaluation: the `gyro-server eval --json` schema.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub trials: usize,
    pub success_rate: f64,
    pub theta: AxisMetrics,
    pub phi: AxisMetrics,
}

fn mean_of(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| s / n as f64)
}

fn aggregate(axes: &[TrialAxis]) -> AxisMetrics {
    let n = axes.len() as f64;
    AxisMetrics {
        mae: mean_of(axes.iter().map(|a| a.mae)).unwrap_or(f64::NAN),
        msse: mean_of(axes.iter().filter(|a| a.converged).map(|a| a.final_error)),
        in_bounds: axes.iter().filter(|a| a.in_bounds).count() as f64 / n,
        unsteady: axes.iter().filter(|a| !a.converged).count() as f64 / n,
        rise_time: mean_of(axes.iter().filter(|a| a.in_bounds).map(|a| a.rise_time)),
        settling_time: mean_of(axes.iter().filter(|a| a.in_bounds).map(|a| a.settling_time)),
        u_mean: mean_of(axes.iter().map(|a| a.u_mean)).unwrap_or(f64::NAN),
        u_variation: mean_of(axes.iter().map(|a| a.u_variation_per_step)).unwrap_or(f64::NAN),
        u_variation_per_sample: mean_of(axes.iter().map(|a| a.u_variation_per_sample))
            .unwrap_or(f64::NAN),
    }
}

/// Metrics of a set of recorded trials.
pub fn metrics(trajectories: &[Trajectory], bound: f64) -> EvalReport {
    let theta: Vec<TrialAxis> = trajectories
        .iter()
        .map(|tr| trial_axis(&tr.theta, &tr.theta_ref, &tr.u_theta, &tr.t, bound))
        .collect();
    let phi: Vec<TrialAxis> = trajectories
        .iter()
        .map(|tr| trial_axis(&tr.phi, &tr.phi_ref, &tr.u_phi, &tr.t, bound))
        .collect();
    let successes = theta
        .iter()
        .zip(&phi)
        .filter(|(a, b)| a.in_bounds && b.in_bounds)
        .count();
    EvalReport {
        trials: trajectories.len(),
        success_rate: successes as f64 / trajectories.len().max(1) as f64,
        theta: aggregate(&theta),
        phi: aggregate(&phi),
    }
}

/// How to evaluate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    pub env: EnvConfig,
    pub trials: usize,
    pub seed: u64,
    /// In-bounds margin [rad].
    pub bound: f64,
    pub threads: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            env: EnvConfig::default(),
            trials: DEFAULT_TRIALS,
            seed: DEFAULT_EVAL_SEED,
            bound: DEFAULT_BOUND,
            threads: 1,
        }
    }
}

/// The protocol end to end: trials, then metrics.
pub fn evaluate(policy: &mut dyn Policy, options: &EvalOptions) -> Result<EvalReport, SimError> {
    if !(options.bound.is_finite() && options.bound > 0.0) {
        return Err(SimError::InvalidConfig(format!(
            "bound must be > 0, got {}",
            options.bound
        )));
    }
    let trajectories = run_trials(
        policy,
        &options.env,
        options.trials,
        options.seed,
        options.threads,
    )?;
    Ok(metrics(&trajectories, options.bound))
}

impl EvalReport {
    /// The metrics table in the layout of spec §9 (Markdown), under a one-line title.
    pub fn to_table(&self, title: &str) -> String {
        let f = |v: Option<f64>, digits: usize| {
            v.map_or("—".to_string(), |x| format!("{x:.digits$}"))
        };
        let pct = |v: f64| format!("{:.1}", 100.0 * v);
        let rows: Vec<(&str, String, String)> = vec![
            (
                "MAE [rad]",
                f(Some(self.theta.mae), 4),
                f(Some(self.phi.mae), 4),
            ),
            ("MSSE [rad]", f(self.theta.msse, 4), f(self.phi.msse, 4)),
            (
                "in bounds ±0.05 [%]",
                pct(self.theta.in_bounds),
                pct(self.phi.in_bounds),
            ),
            (
                "unsteady [%]",
                pct(self.theta.unsteady),
                pct(self.phi.unsteady),
            ),
            (
                "rise time [s]",
                f(self.theta.rise_time, 2),
                f(self.phi.rise_time, 2),
            ),
            (
                "settling time [s]",
                f(self.theta.settling_time, 2),
                f(self.phi.settling_time, 2),
            ),
            (
                "control magnitude [V]",
                f(Some(self.theta.u_mean), 3),
                f(Some(self.phi.u_mean), 3),
            ),
            (
                "control variation [V/step]",
                f(Some(self.theta.u_variation), 3),
                f(Some(self.phi.u_variation), 3),
            ),
            (
                "control variation [V/sample]",
                f(Some(self.theta.u_variation_per_sample), 3),
                f(Some(self.phi.u_variation_per_sample), 3),
            ),
        ];
        let mut out = format!(
            "{title} — {} trials, success rate {:.1} %\n\n| metric (θ / φ) | θ | φ |\n|---|---:|---:|\n",
            self.trials,
            100.0 * self.success_rate
        );
        for (name, a, b) in rows {
            out.push_str(&format!("| {name} | {a} | {b} |\n"));
        }
        out
    }
}

/// Time between samples [s].
pub const SAMPLE_PERIOD: f64 = CONTROL_PERIOD / SAMPLES_PER_STEP as f64;

#[cfg(test)]
mod tests {
    use super::*;

    fn times(n: usize) -> Vec<f64> {
        (0..n).map(|j| j as f64 * SAMPLE_PERIOD).collect()
    }

    #[test]
    fn ramp_then_hold_has_known_metrics() {
        // angle rises linearly from 0 to 1 rad over 1 s (80 samples) and holds; reference 1 rad.
        let t = times(441);
        let angle: Vec<f64> = t.iter().map(|t| t.min(1.0)).collect();
        let reference = vec![1.0; 441];
        let u: Vec<f64> = (0..441)
            .map(|j| {
                if j == 0 {
                    2.0
                } else {
                    2.0 + ((j - 1) / 4) as f64
                }
            })
            .collect();
        let m = trial_axis(&angle, &reference, &u, &t, 0.05);
        // Σ_{j=0}^{80} (1 − j/80) = 40.5
        assert!((m.mae - 40.5 / 441.0).abs() < 1e-12, "{}", m.mae);
        assert!(m.converged && m.in_bounds);
        assert!(m.final_error.abs() < 1e-12);
        // first sample with displacement > 0.9: t = 0.9125 s
        assert!((m.rise_time - 0.9125).abs() < 1e-9, "{}", m.rise_time);
        // last sample with error > 0.05: t = 0.9375 s (at 0.95 s the error is exactly 0.05)
        assert!(
            (m.settling_time - 0.9375).abs() < 1e-9,
            "{}",
            m.settling_time
        );
        // u steps by 1 V per control step: 109 step differences of 1 V; per sample 109/440.
        assert!((m.u_variation_per_step - 1.0).abs() < 1e-12);
        assert!((m.u_variation_per_sample - 109.0 / 440.0).abs() < 1e-12);
        let mean_u = u.iter().sum::<f64>() / 441.0;
        assert!((m.u_mean - mean_u).abs() < 1e-12);
    }

    #[test]
    fn oscillation_in_the_last_quarter_is_unsteady() {
        let t = times(441);
        let angle: Vec<f64> = (0..441)
            .map(|j| if j > 400 && j % 2 == 0 { 0.03 } else { 0.0 })
            .collect();
        let zeros = vec![0.0; 441];
        let m = trial_axis(&angle, &zeros, &zeros, &t, 0.05);
        assert!(!m.converged && !m.in_bounds);
        // a 0.02 rad wiggle converges (≤ 0.025) and ends in bounds
        let angle: Vec<f64> = (0..441)
            .map(|j| if j > 400 && j % 2 == 0 { 0.02 } else { 0.0 })
            .collect();
        let m = trial_axis(&angle, &zeros, &zeros, &t, 0.05);
        assert!(m.converged && m.in_bounds);
    }

    #[test]
    fn errors_are_wrapped_and_aggregation_counts_the_right_trials() {
        let t = times(441);
        let n = t.len();
        let traj = |theta_end: f64, phi: f64| {
            let mut tr = Trajectory::with_capacity(n);
            for &ti in &t {
                tr.push(
                    &TrueState {
                        theta: theta_end,
                        phi,
                        t: ti,
                        ..TrueState::default()
                    },
                    [0.0, 0.0],
                );
            }
            tr
        };
        // θ = 2π + 0.01 against reference 0 is an error of 0.01 (wrapped).
        let good = traj(2.0 * std::f64::consts::PI + 0.01, 0.0);
        let bad = traj(0.3, 0.0);
        let report = metrics(&[good.clone(), bad, good], 0.05);
        assert_eq!(report.trials, 3);
        assert!((report.success_rate - 2.0 / 3.0).abs() < 1e-12);
        assert!((report.theta.in_bounds - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(report.theta.unsteady, 0.0);
        // MSSE over converged trials: (0.01 + 0.3 + 0.01) / 3
        assert!((report.theta.msse.unwrap() - 0.32 / 3.0).abs() < 1e-9);
        assert_eq!(report.phi.in_bounds, 1.0);
        let json = serde_json::to_value(&report).unwrap();
        let keys: Vec<&str> = json["theta"]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(
            keys,
            [
                "in_bounds",
                "mae",
                "msse",
                "rise_time",
                "settling_time",
                "u_mean",
                "u_variation",
                "u_variation_per_sample",
                "unsteady"
            ]
        );
    }
}
