//! The batched environment's contract: determinism, autoreset, observations, bad input; and the
//! FL baseline under the evaluation protocol.

use gyro_sim::batch::{BatchEnv, MAX_BATCH, OBS_DIM};
use gyro_sim::config::{EnvConfig, Randomization};
use gyro_sim::eval::{evaluate, EvalOptions};
use gyro_sim::policy::FlController;
use gyro_sim::{Scenario, SimError};

/// A deterministic, instance- and step-dependent action, the same whatever the batch layout.
fn action(instance: usize, step: usize) -> [f32; 2] {
    let x = (instance as f32 * 0.618 + step as f32 * 0.377).sin();
    let y = (instance as f32 * 1.37 - step as f32 * 0.211).cos();
    [1.3 * x, 0.9 * y]
}

/// Observations, rewards and flags of the first `n` instances over `steps` steps.
fn run(
    config: &EnvConfig,
    batch: usize,
    threads: usize,
    steps: usize,
    n: usize,
) -> Vec<(Vec<f32>, Vec<f32>, Vec<u8>)> {
    let mut env = BatchEnv::new(config.clone(), batch, 42, threads).unwrap();
    let mut out = vec![];
    let first = env.reset();
    out.push((
        first.observations[..n * OBS_DIM].to_vec(),
        first.rewards[..n].to_vec(),
        first.first[..n].to_vec(),
    ));
    for k in 0..steps {
        let actions: Vec<f32> = (0..batch).flat_map(|i| action(i, k)).collect();
        let o = env.step(&actions).unwrap();
        out.push((
            o.observations[..n * OBS_DIM].to_vec(),
            o.rewards[..n].to_vec(),
            o.truncated[..n].to_vec(),
        ));
    }
    out
}

#[test]
fn same_seed_and_index_give_the_same_episodes_whatever_the_batch_and_threads() {
    for config in [
        EnvConfig::default(),
        EnvConfig {
            randomization: Randomization::Report,
            ..EnvConfig::default()
        },
        EnvConfig {
            randomization: Randomization::Report,
            actuator_noise: 0.05,
            ..EnvConfig::default()
        },
    ] {
        // 250 steps cross two autoresets.
        let reference = run(&config, 13, 1, 250, 13);
        assert_eq!(reference, run(&config, 4096, 1, 250, 13));
        assert_eq!(reference, run(&config, 4096, 2, 250, 13));
        assert_eq!(reference, run(&config, 777, 3, 250, 13));
        // and different seeds give different episodes
        let mut other = BatchEnv::new(config.clone(), 13, 43, 1).unwrap();
        assert_ne!(reference[0].0, other.reset().observations);
    }
}

#[test]
fn autoreset_returns_the_final_observation_then_ignores_the_next_action() {
    let config = EnvConfig {
        episode_steps: 3,
        ..EnvConfig::default()
    };
    let mut a = BatchEnv::new(config.clone(), 2, 9, 1).unwrap();
    let mut b = BatchEnv::new(config, 2, 9, 1).unwrap();
    let start = a.reset().observations.clone();
    b.reset();
    for k in 0..3 {
        let oa = a.step(&[0.5, -0.5, 0.1, 0.2]).unwrap().clone();
        let ob = b.step(&[0.5, -0.5, 0.1, 0.2]).unwrap().clone();
        assert_eq!(oa.observations, ob.observations);
        assert_eq!(oa.truncated, if k == 2 { vec![1, 1] } else { vec![0, 0] });
        assert_eq!(oa.first, vec![0, 0]);
        assert_eq!(
            oa.terminated,
            vec![0, 0],
            "time limits are truncations, never terminations"
        );
        assert_ne!(oa.observations, start);
    }
    // The step after truncation resets: the action is ignored, reward 0, first = 1.
    let oa = a.step(&[1.0, 1.0, -1.0, -1.0]).unwrap().clone();
    let ob = b.step(&[-0.3, 0.0, 0.7, 0.0]).unwrap().clone();
    assert_eq!(oa.observations, ob.observations);
    assert_eq!(oa.first, vec![1, 1]);
    assert_eq!(oa.rewards, vec![0.0, 0.0]);
    assert_eq!(oa.truncated, vec![0, 0]);
    assert_ne!(oa.observations, start, "the new episode is a fresh draw");
    assert_eq!(a.episode_step(0), Some(0));
    // … and the episode after it runs normally.
    let oa = a.step(&[0.0; 4]).unwrap();
    assert_eq!(oa.first, vec![0, 0]);
    assert_eq!(a.episode_step(0), Some(1));
}

#[test]
fn observations_are_normalized_and_consistent_with_the_state() {
    let mut env = BatchEnv::new(EnvConfig::default(), 500, 3, 1).unwrap();
    env.reset();
    let mut states = Vec::new();
    for k in 0..120 {
        let actions: Vec<f32> = (0..500).flat_map(|i| action(i, k)).collect();
        let out = env.step(&actions).unwrap().clone();
        env.true_states(&mut states);
        for (i, s) in states.iter().enumerate() {
            let o = &out.observations[i * OBS_DIM..(i + 1) * OBS_DIM];
            assert!(o.iter().all(|v| (-1.0..=1.0).contains(v)), "{o:?}");
            assert!(
                (o[0] as f64 - s.theta.cos()).abs() < 1e-6
                    && (o[1] as f64 - s.theta.sin()).abs() < 1e-6
            );
            assert!(
                (o[3] as f64 - s.phi.cos()).abs() < 1e-6
                    && (o[4] as f64 - s.phi.sin()).abs() < 1e-6
            );
            assert!((o[6] as f64 * std::f64::consts::PI - s.theta_ref).abs() < 1e-5);
            assert!(out.rewards[i] <= 0.0 && out.rewards[i].is_finite());
        }
    }
}

#[test]
fn bad_input_is_a_clear_error_and_changes_nothing() {
    let mut env = BatchEnv::new(EnvConfig::default(), 3, 1, 1).unwrap();
    let mut twin = BatchEnv::new(EnvConfig::default(), 3, 1, 1).unwrap();
    env.reset();
    twin.reset();
    let err = env.step(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::NonFiniteAction {
                instance: 1,
                component: 0,
                ..
            }
        ),
        "{err}"
    );
    let err = env
        .step(&[0.0, f32::INFINITY, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err();
    assert!(err.to_string().contains("not finite"), "{err}");
    let err = env.step(&[0.0; 5]).unwrap_err();
    assert_eq!(
        err,
        SimError::ActionShape {
            expected: 6,
            got: 5
        }
    );
    assert!(err.to_string().contains("expected 6"));
    // nothing changed: the next valid step equals the twin's
    let good = [0.2, -0.1, 0.3, 0.0, -1.0, 1.0];
    assert_eq!(
        env.step(&good).unwrap().observations,
        twin.step(&good).unwrap().observations
    );

    for n in [0, MAX_BATCH + 1, usize::MAX] {
        let err = BatchEnv::new(EnvConfig::default(), n, 0, 1)
            .err()
            .expect("must fail");
        assert!(matches!(err, SimError::InvalidBatchSize { .. }), "{err}");
    }
    let err = Scenario::by_name("stepp").unwrap_err().to_string();
    assert!(err.contains("stepp") && err.contains("fl-check"), "{err}");
    assert!("table4"
        .parse::<gyro_sim::params::FrictionPreset>()
        .is_err());
    let bad = EnvConfig {
        episode_steps: 0,
        ..EnvConfig::default()
    };
    assert!(BatchEnv::new(bad, 1, 0, 1).is_err());
}

#[test]
fn fl_evaluation_reproduces_the_reference_protocol() {
    let report = evaluate(&mut FlController::default(), &EvalOptions::default()).unwrap();
    assert_eq!(report.trials, 200);
    assert!(report.success_rate >= 0.99, "{report:?}");
    // independent reference of this protocol: θ MAE 0.225–0.255 rad, settling 1.75–1.81 s
    assert!(
        (0.20..0.27).contains(&report.theta.mae),
        "θ MAE {}",
        report.theta.mae
    );
    let settling = report.theta.settling_time.unwrap();
    assert!((1.65..1.95).contains(&settling), "θ settling {settling}");
    assert!(report.theta.msse.unwrap() < 1e-3 && report.phi.msse.unwrap() < 1e-3);
    // The same seed gives the same numbers; multi-threaded evaluation too.
    let again = evaluate(
        &mut FlController::default(),
        &EvalOptions {
            threads: 2,
            ..EvalOptions::default()
        },
    )
    .unwrap();
    assert_eq!(report, again);
}

#[test]
fn fl_degrades_under_report_randomization() {
    let nominal = evaluate(&mut FlController::default(), &EvalOptions::default()).unwrap();
    let randomized = evaluate(
        &mut FlController::default(),
        &EvalOptions {
            env: EnvConfig {
                randomization: Randomization::Report,
                ..EnvConfig::default()
            },
            ..EvalOptions::default()
        },
    )
    .unwrap();
    // Coulomb friction up to 0.05 N m against a model without it leaves steady-state errors.
    assert!(
        randomized.success_rate < nominal.success_rate - 0.2,
        "{randomized:?}"
    );
    assert!(randomized.theta.msse.unwrap() > 10.0 * nominal.theta.msse.unwrap().max(1e-6));
}

#[test]
fn vector_and_portable_kernels_agree_bit_for_bit() {
    let config = EnvConfig {
        randomization: Randomization::Report,
        actuator_noise: 0.05,
        ..EnvConfig::default()
    };
    let mut wide = BatchEnv::new(config.clone(), 37, 5, 1).unwrap();
    let mut portable = BatchEnv::new(config, 37, 5, 1).unwrap();
    portable.use_portable_kernel();
    assert_eq!(wide.reset().observations, portable.reset().observations);
    for k in 0..230 {
        let actions: Vec<f32> = (0..37).flat_map(|i| action(i, k)).collect();
        let a = wide.step(&actions).unwrap().clone();
        let b = portable.step(&actions).unwrap().clone();
        assert_eq!(a.observations, b.observations, "step {k}");
        assert_eq!(a.rewards, b.rewards);
    }
}

/// An environment whose every instance starts at rest at θ = φ = 0 with the disk stopped, on the
/// frictionless nominal model: from there one control step of a small constant action u on both
/// axes gives θ̇ = k_θ·10 V·u·T_s / J2 and φ̇ = k_φ·10 V·u·T_s / J3 up to terms second order in
/// the velocities (≈ 1e-4 relative here), so the step's velocities recover the applied actions.
fn at_rest(actuator_noise: f64) -> EnvConfig {
    let zero = gyro_sim::config::Range { lo: 0.0, hi: 0.0 };
    let mut config = EnvConfig {
        actuator_noise,
        ..EnvConfig::default()
    };
    let r = &mut config.reset;
    (r.theta, r.theta_dot, r.phi, r.phi_dot, r.omega_rpm) = (zero, zero, zero, zero, zero);
    config
}

/// The actions that one step from [`at_rest`] applied, recovered from the velocities it reached.
fn applied_actions(config: &EnvConfig, commanded: [f32; 2], n: usize, seed: u64) -> Vec<[f64; 2]> {
    use gyro_sim::params::{Inertias, CONTROL_PERIOD, K_PHI, K_THETA, MAX_VOLTAGE};
    let p = gyro_sim::params::PhysParams::new(
        &Inertias::NOMINAL,
        gyro_sim::params::Friction::default(),
        false,
    );
    let mut env = BatchEnv::new(config.clone(), n, seed, 1).unwrap();
    env.reset();
    let actions: Vec<f32> = (0..n).flat_map(|_| commanded).collect();
    env.step(&actions).unwrap();
    let mut states = Vec::new();
    env.true_states(&mut states);
    states
        .iter()
        .map(|s| {
            [
                s.theta_dot * p.j2 / (K_THETA * MAX_VOLTAGE * CONTROL_PERIOD),
                s.phi_dot * p.j3 / (K_PHI * MAX_VOLTAGE * CONTROL_PERIOD),
            ]
        })
        .collect()
}

#[test]
fn actuator_noise_is_zero_mean_gaussian_of_the_given_deviation() {
    let sigma = 0.02;
    let n = 8192;
    // Without noise the recovery is exact to the second-order terms: the check of the check.
    for a in applied_actions(&at_rest(0.0), [0.01, -0.01], 64, 3) {
        assert!(
            (a[0] - 0.01).abs() < 1e-5 && (a[1] + 0.01).abs() < 1e-5,
            "{a:?}"
        );
    }
    let applied = applied_actions(&at_rest(sigma), [0.01, -0.01], n, 3);
    for (axis, commanded) in [(0, 0.01), (1, -0.01)] {
        let noise: Vec<f64> = applied.iter().map(|a| a[axis] - commanded).collect();
        let mean = noise.iter().sum::<f64>() / n as f64;
        let var = noise.iter().map(|z| (z - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let kurtosis =
            noise.iter().map(|z| (z - mean).powi(4)).sum::<f64>() / n as f64 / var.powi(2);
        // 5 standard errors: mean σ/√n, variance σ²·√(2/n), kurtosis √(24/n).
        assert!(
            mean.abs() < 5.0 * sigma / (n as f64).sqrt(),
            "axis {axis}: mean {mean}"
        );
        assert!(
            (var / (sigma * sigma) - 1.0).abs() < 5.0 * (2.0 / n as f64).sqrt(),
            "axis {axis}: std {} against {sigma}",
            var.sqrt()
        );
        assert!(
            (kurtosis - 3.0).abs() < 5.0 * (24.0 / n as f64).sqrt(),
            "axis {axis}: kurtosis {kurtosis}"
        );
    }
    // The axes draw independently.
    let corr = applied
        .iter()
        .map(|a| (a[0] - 0.01) * (a[1] + 0.01))
        .sum::<f64>()
        / n as f64
        / (sigma * sigma);
    assert!(
        corr.abs() < 5.0 / (n as f64).sqrt(),
        "θ/φ noise correlation {corr}"
    );
}

#[test]
fn actuator_noise_saturates_at_the_rails_and_leaves_the_resets_alone() {
    // A full-scale command with noise never exceeds full scale (the recovery is good to ≈ 1e-3
    // at full scale): the half of the draws that would push past the rail sits on it.
    let applied = applied_actions(&at_rest(0.5), [1.0, -1.0], 512, 9);
    for a in &applied {
        assert!(a[0] <= 1.0 + 1e-3 && a[1] >= -1.0 - 1e-3, "{a:?}");
    }
    let on_rail = applied.iter().filter(|a| a[0] > 0.99).count();
    assert!(
        (200..312).contains(&on_rail),
        "{on_rail} of 512 on the rail"
    );
    // Noise has its own stream: the same seed starts every episode where it starts without
    // noise (the same trials, for paired comparisons), and the rewards' control penalty is the
    // commanded action's.
    let quiet = EnvConfig {
        randomization: Randomization::Report,
        ..EnvConfig::default()
    };
    let noisy = EnvConfig {
        actuator_noise: 0.1,
        ..quiet.clone()
    };
    let (a, b) = (run(&quiet, 16, 1, 230, 16), run(&noisy, 16, 1, 230, 16));
    assert_eq!(a[0], b[0], "first observations");
    // After the autoreset at step 110 the next episode starts from the same state too.
    assert_eq!(a[111].0, b[111].0, "observations after the autoreset");
    assert_ne!(a[5].0, b[5].0, "noise changes the trajectory");
    // and an invalid deviation is a clear error
    for bad in [-0.1, 1.5, f64::NAN] {
        let err = BatchEnv::new(at_rest(bad), 4, 0, 1)
            .err()
            .expect("rejected");
        assert!(err.to_string().contains("actuator_noise"), "{err}");
    }
}
