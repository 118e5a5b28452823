//! The model against independent truths: conservation laws, the power balance, RK4's order, and
//! an adaptive high-accuracy reference integrator (spec §2–§3).

use gyro_sim::batch::{BatchEnv, TrueState};
use gyro_sim::config::{EnvConfig, Range, ResetRanges};
use gyro_sim::dynamics::{
    self, dopri5, energy, power, theta_momentum, DiskSpeed, GyroOde, OdeSystem, State, Torques,
};
use gyro_sim::params::{
    FrictionPreset, PhysParams, CONTROL_PERIOD, K_PHI, K_THETA, MAX_GIMBAL_SPEED, RPM,
};
use gyro_sim::policy::{FlController, Policy, PolicyInput};
use gyro_sim::Scenario;
use nalgebra::SVector;

/// Runs one episode with actions from `action(instance, step)` and returns every instance's true
/// state after each step (including the initial one).
fn episode(
    config: EnvConfig,
    n: usize,
    seed: u64,
    action: impl Fn(usize, usize) -> [f32; 2],
) -> Vec<Vec<TrueState>> {
    let steps = config.episode_steps as usize;
    let mut env = BatchEnv::new(config, n, seed, 1).unwrap();
    env.reset();
    let mut states = Vec::new();
    env.true_states(&mut states);
    let mut history = vec![states.clone()];
    for k in 0..steps - 1 {
        let actions: Vec<f32> = (0..n).flat_map(|i| action(i, k)).collect();
        env.step(&actions).unwrap();
        env.true_states(&mut states);
        history.push(states.clone());
    }
    history
}

fn frictionless_unclipped(substeps: u32) -> EnvConfig {
    EnvConfig {
        substeps,
        clip_velocities: false,
        saturate_actions: false,
        ..EnvConfig::default()
    }
}

fn state_of(s: &TrueState) -> State {
    State {
        theta: s.theta,
        theta_dot: s.theta_dot,
        phi: s.phi,
        phi_dot: s.phi_dot,
    }
}

/// Largest relative change of `quantity` over the episode, over all instances.
fn max_drift(
    history: &[Vec<TrueState>],
    quantity: impl Fn(&TrueState) -> f64,
    scale: impl Fn(&TrueState) -> f64,
) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..history[0].len() {
        let q0 = quantity(&history[0][i]);
        let s = scale(&history[0][i]);
        for step in history {
            worst = worst.max((quantity(&step[i]) - q0).abs() / s);
        }
    }
    worst
}

#[test]
fn energy_is_conserved_without_input_or_friction_and_drift_falls_as_h4() {
    let p = PhysParams::nominal();
    let drift = |substeps: u32| {
        let h = episode(frictionless_unclipped(substeps), 32, 11, |_, _| [0.0, 0.0]);
        max_drift(
            &h,
            |s| energy(&p, &state_of(s)),
            |s| energy(&p, &state_of(s)),
        )
    };
    // 1 ms substeps (50 per control step)
    let fine = drift(50);
    assert!(fine < 1e-7, "relative energy drift at 1 ms: {fine:e}");
    let coarse = drift(25);
    // Halving h divides the drift by ≈ 28–31 here (order ≈ 4.8: the h⁴ term of RK4's energy error
    // nearly cancels on this system); anything below 2⁴ would be a lower-order integrator.
    let order = (coarse / fine).log2();
    assert!(
        (3.7..5.5).contains(&order),
        "energy drift order {order} (want ≥ 4)"
    );
    // The default 4 substeps from violent states stays below the spec's 1e-3.
    let default = drift(4);
    assert!(default < 1e-3, "{default:e}");
}

#[test]
fn theta_momentum_is_conserved_under_any_phi_torque() {
    let p = PhysParams::nominal();
    let omega = |s: &TrueState| s.omega;
    let drift = |substeps: u32| {
        let h = episode(frictionless_unclipped(substeps), 32, 5, |i, k| {
            [
                0.0,
                (0.9 * ((i * 7 + k) as f32 * 0.37).sin()).clamp(-1.0, 1.0),
            ]
        });
        // p_θ can be near zero: scale by the largest momentum magnitude the gimbal can carry.
        max_drift(
            &h,
            |s| theta_momentum(&p, &state_of(s), omega(s)),
            |_| p.j2 * MAX_GIMBAL_SPEED,
        )
    };
    let fine = drift(50);
    assert!(fine < 1e-8, "relative p_θ drift at 1 ms: {fine:e}");
    let ratio = drift(25) / fine;
    assert!(
        (12.0..22.0).contains(&ratio),
        "h⁴ scaling of p_θ drift: {ratio}"
    );
}

#[test]
fn a_sign_error_would_break_conservation() {
    // The same check on the legacy (wrong) inertia sign must fail: the test can catch a bug.
    let legacy = PhysParams {
        legacy_inertia_sign: true,
        ..PhysParams::nominal()
    };
    let config = EnvConfig {
        legacy_inertia_sign: true,
        ..frictionless_unclipped(50)
    };
    let h = episode(config, 16, 5, |_, _| [0.0, 0.0]);
    let correct = PhysParams::nominal();
    // With the legacy dynamics, the physical energy is not conserved.
    let drift = max_drift(
        &h,
        |s| energy(&correct, &state_of(s)),
        |s| energy(&correct, &state_of(s)),
    );
    assert!(drift > 1e-3, "{drift:e}");
    let _ = legacy;
}

#[test]
fn power_balance_holds_pointwise_and_integrated() {
    // Pointwise: dE/dt by the chain rule through the model equals (T − friction)·velocity.
    let p = PhysParams::new(
        &gyro_sim::params::Inertias::NOMINAL,
        FrictionPreset::Table3.friction(),
        false,
    );
    let p = PhysParams {
        friction: gyro_sim::params::Friction {
            f_cr: 0.01,
            f_cb: 0.02,
            ..p.friction
        },
        ..p
    };
    for k in 0..50 {
        let x = State {
            theta: 0.1 * k as f64,
            theta_dot: -9.0 + 0.37 * k as f64,
            phi: -3.0 + 0.13 * k as f64,
            phi_dot: 8.0 - 0.29 * k as f64,
        };
        let tq = Torques {
            theta: 0.3 * (k as f64).sin(),
            phi: -0.2 * (k as f64).cos(),
        };
        let omega = (-300.0 + 12.0 * k as f64) * RPM;
        let f = dynamics::derivative(&p, &x, tq, omega);
        let (s, c) = x.phi.sin_cos();
        let dm_dphi = -2.0 * p.j1 * s * c;
        let de_dt = 0.5 * dm_dphi * x.phi_dot * x.theta_dot * x.theta_dot
            + p.m_theta(x.phi) * x.theta_dot * f.theta_dot
            + p.j3 * x.phi_dot * f.phi_dot;
        let pw = power(&p, &x, tq);
        assert!(
            (de_dt - pw).abs() < 1e-12 * (1.0 + pw.abs()),
            "{de_dt} vs {pw}"
        );
    }
    // Integrated: E(t) − E(0) = ∫ P dt along a trajectory with inputs and viscous friction.
    struct WithWork {
        gyro: GyroOde,
    }
    impl OdeSystem<5> for WithWork {
        fn eval(&self, t: f64, x: &SVector<f64, 5>) -> SVector<f64, 5> {
            let s = State {
                theta: x[0],
                theta_dot: x[1],
                phi: x[2],
                phi_dot: x[3],
            };
            let d = self.gyro.eval(t, &s.to_vector());
            SVector::<f64, 5>::new(
                d[0],
                d[1],
                d[2],
                d[3],
                power(&self.gyro.params, &s, self.gyro.torques),
            )
        }
    }
    let sys = WithWork {
        gyro: GyroOde {
            params: PhysParams::new(
                &gyro_sim::params::Inertias::NOMINAL,
                FrictionPreset::Table3.friction(),
                false,
            ),
            torques: Torques {
                theta: 0.2,
                phi: -0.15,
            },
            disk: DiskSpeed::constant(250.0 * RPM),
        },
    };
    let x0 = SVector::<f64, 5>::new(0.3, 2.0, -0.7, -4.0, 0.0);
    let x1 = dynamics::rk4(&sys, 0.0, &x0, 1.0, 2000);
    let e = |x: &SVector<f64, 5>| {
        energy(
            &sys.gyro.params,
            &State {
                theta: x[0],
                theta_dot: x[1],
                phi: x[2],
                phi_dot: x[3],
            },
        )
    };
    let balance = e(&x1) - e(&x0) - x1[4];
    assert!(
        balance.abs() < 1e-10 * e(&x0),
        "power balance residual {balance:e}"
    );
}

/// One control step of the production (batched) kernel from `start` with `action`.
fn batched_step(
    start: State,
    omega_rpm: f64,
    action: [f32; 2],
    substeps: u32,
    friction: FrictionPreset,
) -> TrueState {
    let config = EnvConfig {
        substeps,
        friction,
        clip_velocities: false,
        reset: ResetRanges {
            theta: Range::fixed(start.theta),
            theta_dot: Range::fixed(start.theta_dot),
            phi: Range::fixed(start.phi),
            phi_dot: Range::fixed(start.phi_dot),
            omega_rpm: Range::fixed(omega_rpm),
            ..ResetRanges::default()
        },
        ..EnvConfig::default()
    };
    let mut env = BatchEnv::new(config, 1, 0, 1).unwrap();
    env.reset();
    env.step(&action).unwrap();
    let mut s = Vec::new();
    env.true_states(&mut s);
    s[0]
}

fn reference_step(
    start: State,
    omega_rpm: f64,
    action: [f32; 2],
    friction: FrictionPreset,
) -> State {
    let sys = GyroOde {
        params: PhysParams::new(
            &gyro_sim::params::Inertias::NOMINAL,
            friction.friction(),
            false,
        ),
        torques: Torques {
            theta: K_THETA * 10.0 * action[0] as f64,
            phi: K_PHI * 10.0 * action[1] as f64,
        },
        disk: DiskSpeed::constant(omega_rpm * RPM),
    };
    State::from_vector(&dopri5(
        &sys,
        0.0,
        &start.to_vector(),
        CONTROL_PERIOD,
        1e-11,
        1e-13,
    ))
}

#[test]
fn one_step_local_error_meets_the_spec_bounds_and_is_fourth_order() {
    // A deterministic sweep over the reset range with saturated and intermediate actions.
    let mut worst = [[0.0f64; 2]; 3];
    let mut ratio_sum = 0.0;
    let mut ratio_n = 0;
    let v = MAX_GIMBAL_SPEED;
    for k in 0..60 {
        let u = |m: u32| ((k * m + 3) % 17) as f64 / 16.0 * 2.0 - 1.0;
        let start = State {
            theta: std::f64::consts::PI * u(7),
            theta_dot: v * u(5),
            phi: std::f64::consts::PI * u(11),
            phi_dot: v * u(13),
        };
        let rpm = 300.0 * u(3);
        let action = [u(2) as f32, u(9) as f32];
        let truth = reference_step(start, rpm, action, FrictionPreset::None);
        let mut errs = [0.0; 3];
        for (slot, substeps) in [4u32, 8, 16].into_iter().enumerate() {
            let got = batched_step(start, rpm, action, substeps, FrictionPreset::None);
            let angle = (got.theta - truth.theta)
                .abs()
                .max((got.phi - truth.phi).abs());
            let vel = (got.theta_dot - truth.theta_dot)
                .abs()
                .max((got.phi_dot - truth.phi_dot).abs());
            worst[slot][0] = worst[slot][0].max(angle);
            worst[slot][1] = worst[slot][1].max(vel);
            errs[slot] = angle;
        }
        if errs[1] > 1e-9 {
            ratio_sum += errs[0] / errs[1];
            ratio_n += 1;
        }
    }
    // spec §3: ≈5e-5 rad / 1.2e-3 rad/s at 4, ≈4e-6 / 7e-5 at 8, ≈2e-7 / 5e-6 at 16
    assert!(
        worst[0][0] < 6e-5 && worst[0][1] < 1.5e-3,
        "4 substeps: {:?}",
        worst[0]
    );
    assert!(
        worst[1][0] < 5e-6 && worst[1][1] < 9e-5,
        "8 substeps: {:?}",
        worst[1]
    );
    assert!(
        worst[2][0] < 3e-7 && worst[2][1] < 7e-6,
        "16 substeps: {:?}",
        worst[2]
    );
    let mean_ratio = ratio_sum / ratio_n as f64;
    assert!(
        (12.0..22.0).contains(&mean_ratio),
        "halving the substep divides the error by {mean_ratio}"
    );
}

#[test]
fn batched_kernel_matches_the_scalar_model_to_round_off() {
    let start = State {
        theta: 0.4,
        theta_dot: -3.0,
        phi: 1.2,
        phi_dot: 5.5,
    };
    let got = batched_step(start, 170.0, [0.6, -0.8], 4, FrictionPreset::Table3);
    let sys = GyroOde {
        params: PhysParams::new(
            &gyro_sim::params::Inertias::NOMINAL,
            FrictionPreset::Table3.friction(),
            false,
        ),
        torques: Torques {
            theta: K_THETA * 10.0 * 0.6f32 as f64,
            phi: K_PHI * 10.0 * (-0.8f32) as f64,
        },
        disk: DiskSpeed::constant(170.0 * RPM),
    };
    let want = State::from_vector(&dynamics::rk4(
        &sys,
        0.0,
        &start.to_vector(),
        CONTROL_PERIOD,
        4,
    ));
    for (a, b) in [
        (got.theta, want.theta),
        (got.theta_dot, want.theta_dot),
        (got.phi, want.phi),
        (got.phi_dot, want.phi_dot),
    ] {
        assert!((a - b).abs() < 1e-13 * (1.0 + b.abs()), "{a} vs {b}");
    }
}

/// FL in closed loop on the reference integrator, with the environment's saturation and clipping.
fn reference_closed_loop(scenario: &Scenario) -> Vec<State> {
    let cfg = &scenario.config;
    let r = &cfg.reset;
    let mut x = State {
        theta: r.theta.lo,
        theta_dot: r.theta_dot.lo,
        phi: r.phi.lo,
        phi_dot: r.phi_dot.lo,
    };
    let params = cfg.nominal_params();
    let (amp, w) = cfg.disk_wave();
    let omega0 = r.omega_rpm.lo * RPM;
    let fl = FlController::default();
    let refs = |t: f64| match &cfg.references {
        gyro_sim::config::References::Schedule { theta, phi } => (theta.at(t), phi.at(t)),
        _ => unreachable!(),
    };
    let mut out = vec![x];
    for k in 0..cfg.episode_steps {
        let t = k as f64 * CONTROL_PERIOD;
        let (theta_ref, phi_ref) = refs(t);
        let s = TrueState {
            theta: x.theta,
            theta_dot: x.theta_dot,
            phi: x.phi,
            phi_dot: x.phi_dot,
            theta_ref,
            phi_ref,
            omega: omega0 + amp * (w * t).sin(),
            t,
        };
        let tq = fl.torques(&s);
        let a = [
            ((tq.theta / (10.0 * K_THETA)) as f32).clamp(-1.0, 1.0),
            ((tq.phi / (10.0 * K_PHI)) as f32).clamp(-1.0, 1.0),
        ];
        let sys = GyroOde {
            params,
            torques: Torques {
                theta: K_THETA * 10.0 * a[0] as f64,
                phi: K_PHI * 10.0 * a[1] as f64,
            },
            disk: DiskSpeed {
                omega0,
                amplitude: amp,
                frequency_hz: w / (2.0 * std::f64::consts::PI),
            },
        };
        let mut v = dopri5(&sys, t, &x.to_vector(), CONTROL_PERIOD, 1e-11, 1e-13);
        v[1] = v[1].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
        v[3] = v[3].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
        x = State::from_vector(&v);
        out.push(x);
    }
    out
}

#[test]
fn gentle_scenarios_under_fl_agree_with_the_reference_within_1e5_rad() {
    for name in ["step", "fl-check"] {
        let scenario = Scenario::by_name(name).unwrap();
        let traj = scenario
            .rollout(&mut FlController::default(), |_| {})
            .unwrap();
        let reference = reference_closed_loop(&scenario);
        let mut worst: f64 = 0.0;
        for (k, x) in reference.iter().enumerate() {
            let j = 4 * k;
            worst = worst
                .max((traj.theta[j] - x.theta).abs())
                .max((traj.phi[j] - x.phi).abs());
        }
        assert!(
            worst < 1e-5,
            "{name}: max angle deviation from the reference {worst:e}"
        );
    }
}

#[test]
fn fl_reaches_the_references_with_zero_steady_state_error() {
    for name in ["step", "fl-check"] {
        let scenario = Scenario::by_name(name).unwrap();
        let final_errors = |steps: u32| {
            let traj = scenario
                .rollout(&mut FlController::default(), |c| c.episode_steps = steps)
                .unwrap();
            let n = traj.len();
            assert_eq!(n, 4 * steps as usize + 1);
            // and it actually moved there: the start was ≥ 45° away on θ
            assert!((traj.theta[0] - traj.theta_ref[0]).abs() > 0.7);
            (
                gyro_sim::batch::wrap_angle(traj.theta[n - 1] - traj.theta_ref[n - 1]).abs(),
                gyro_sim::batch::wrap_angle(traj.phi[n - 1] - traj.phi_ref[n - 1]).abs(),
            )
        };
        // At the end of the 5.5 s episode only the e^{−3t}(1 + 3t) transient is left (≈ 1e-6 rad) …
        let (et, ep) = final_errors(110);
        assert!(
            et < 1e-4 && ep < 1e-4,
            "{name}: errors at 5.5 s {et:e}, {ep:e}"
        );
        // … and it keeps decaying to zero: no steady-state error.
        let (et, ep) = final_errors(400);
        assert!(
            et < 1e-12 && ep < 1e-12,
            "{name}: errors at 20 s {et:e}, {ep:e}"
        );
    }
}

#[test]
fn policy_input_carries_true_states() {
    // FL reads true states; make sure the environment hands it the ones it integrates.
    let scenario = Scenario::by_name("step").unwrap();
    let mut env = BatchEnv::new(scenario.config.clone(), 1, 0, 1).unwrap();
    let obs = env.reset().observations.clone();
    let mut states = Vec::new();
    env.true_states(&mut states);
    assert!((states[0].phi - 20f64.to_radians()).abs() < 1e-15);
    assert!((states[0].theta_ref - 60f64.to_radians()).abs() < 1e-15);
    let mut a = [0.0f32; 2];
    FlController::default()
        .act(
            &PolicyInput {
                observations: &obs,
                states: &states,
            },
            &mut a,
        )
        .unwrap();
    assert!(a[0] > 0.0, "FL pushes θ towards a larger reference");
}

#[test]
fn time_varying_disk_speed_is_integrated_as_a_function_of_time() {
    // The varying-disk-fast scenario: ω(t) = 200 ± 50 RPM at 0.5 Hz, inertias ×1.25. Step the
    // batched kernel through several control steps and compare with the scalar RK4 of the same
    // time-dependent ODE, then check the recorded disk speed is the profile.
    let scenario = Scenario::by_name("varying-disk-fast").unwrap();
    let mut fl = FlController::default();
    let traj = scenario.rollout(&mut fl, |_| {}).unwrap();
    for (t, w) in traj.t.iter().zip(&traj.omega) {
        let want = (200.0 + 50.0 * (2.0 * std::f64::consts::PI * 0.5 * t).sin()) * RPM;
        assert!((w - want).abs() < 1e-12, "ω({t}) = {w}, want {want}");
    }
    let params = scenario.config.nominal_params();
    let disk = DiskSpeed {
        omega0: 200.0 * RPM,
        amplitude: 50.0 * RPM,
        frequency_hz: 0.5,
    };
    let mut x = State {
        theta: traj.theta[0],
        theta_dot: traj.theta_dot[0],
        phi: traj.phi[0],
        phi_dot: traj.phi_dot[0],
    };
    for k in 0..40 {
        let sys = GyroOde {
            params,
            torques: Torques {
                theta: K_THETA * traj.u_theta[4 * k + 1],
                phi: K_PHI * traj.u_phi[4 * k + 1],
            },
            disk,
        };
        let mut v = dynamics::rk4(
            &sys,
            k as f64 * CONTROL_PERIOD,
            &x.to_vector(),
            CONTROL_PERIOD,
            4,
        );
        v[1] = v[1].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
        v[3] = v[3].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
        x = State::from_vector(&v);
        let j = 4 * (k + 1);
        assert!(
            (traj.theta[j] - x.theta).abs() < 1e-11,
            "step {k}: {} vs {}",
            traj.theta[j],
            x.theta
        );
        assert!((traj.phi_dot[j] - x.phi_dot).abs() < 1e-10);
    }
    // With a constant disk instead, the trajectory differs: the variation is really applied.
    let constant = Scenario::by_name("step").unwrap();
    let plain = constant
        .rollout(&mut fl, |c| c.inertia_scale = 1.25)
        .unwrap();
    assert!((plain.phi[200] - traj.phi[200]).abs() > 1e-6);
}
