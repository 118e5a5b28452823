//! Equations of motion as pure functions and generic fixed-step integrators (spec §2–§3).
//!
//! [`derivative`] is the model, written once for readers and tests. The batched kernel in
//! [`crate::batch`] evaluates the same [`accelerations`] lane by lane, so the two can differ only in
//! the sine/cosine implementation (tested to agree to round-off).

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::params::PhysParams;

/// Gimbal state x = (θ, θ̇, φ, φ̇): angles in rad (not wrapped), velocities in rad/s.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    pub theta: f64,
    pub theta_dot: f64,
    pub phi: f64,
    pub phi_dot: f64,
}

impl State {
    pub fn to_vector(self) -> SVector<f64, 4> {
        SVector::<f64, 4>::new(self.theta, self.theta_dot, self.phi, self.phi_dot)
    }

    pub fn from_vector(v: &SVector<f64, 4>) -> State {
        State {
            theta: v[0],
            theta_dot: v[1],
            phi: v[2],
            phi_dot: v[3],
        }
    }
}

/// Motor torques [N m] held over a control step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Torques {
    pub theta: f64,
    pub phi: f64,
}

/// Disk speed ω(t) = ω₀ + A sin(2πft) [rad/s]; A = 0 is the constant-speed default.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiskSpeed {
    pub omega0: f64,
    pub amplitude: f64,
    pub frequency_hz: f64,
}

impl DiskSpeed {
    pub fn constant(omega: f64) -> DiskSpeed {
        DiskSpeed {
            omega0: omega,
            amplitude: 0.0,
            frequency_hz: 0.0,
        }
    }

    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        if self.amplitude == 0.0 {
            self.omega0
        } else {
            self.omega0
                + self.amplitude * (2.0 * std::f64::consts::PI * self.frequency_hz * t).sin()
        }
    }
}

/// sgn with sgn(0) = 0, as Coulomb friction needs (f64::signum maps ±0 to ±1).
#[inline(always)]
pub fn sgn(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Angular accelerations (θ̈, φ̈) given sin φ and cos φ (spec §2, corrected inertia sign by default).
#[inline(always)]
pub fn accelerations(
    p: &PhysParams,
    theta_dot: f64,
    phi_dot: f64,
    sin_phi: f64,
    cos_phi: f64,
    omega: f64,
    torques: Torques,
) -> (f64, f64) {
    let f = &p.friction;
    let m = p.j2 - p.inertia_sign() * p.j1 * sin_phi * sin_phi;
    let gyro = p.j_dx3 * omega * cos_phi;
    let theta_ddot = (torques.theta - f.f_vr * theta_dot - f.f_cr * sgn(theta_dot)
        + p.j1 * (2.0 * sin_phi * cos_phi) * theta_dot * phi_dot
        - gyro * phi_dot)
        / m;
    let phi_ddot = (torques.phi
        - f.f_vb * phi_dot
        - f.f_cb * sgn(phi_dot)
        - p.j1 * sin_phi * cos_phi * theta_dot * theta_dot
        + gyro * theta_dot)
        / p.j3;
    (theta_ddot, phi_ddot)
}

/// ẋ = f(x, T, ω): the model as one pure function.
pub fn derivative(p: &PhysParams, x: &State, torques: Torques, omega: f64) -> State {
    let (s, c) = x.phi.sin_cos();
    let (theta_ddot, phi_ddot) = accelerations(p, x.theta_dot, x.phi_dot, s, c, omega, torques);
    State {
        theta: x.theta_dot,
        theta_dot: theta_ddot,
        phi: x.phi_dot,
        phi_dot: phi_ddot,
    }
}

/// Conjugate momentum of the cyclic coordinate θ: p_θ = M(φ)θ̇ + J_dx3 ω sin φ.
pub fn theta_momentum(p: &PhysParams, x: &State, omega: f64) -> f64 {
    p.m_theta(x.phi) * x.theta_dot + p.j_dx3 * omega * x.phi.sin()
}

/// Kinetic energy of the gimbals E = ½M(φ)θ̇² + ½J3φ̇².
pub fn energy(p: &PhysParams, x: &State) -> f64 {
    0.5 * p.m_theta(x.phi) * x.theta_dot * x.theta_dot + 0.5 * p.j3 * x.phi_dot * x.phi_dot
}

/// Power delivered by motors and friction, dE/dt = (T_θ − fric_θ)θ̇ + (T_φ − fric_φ)φ̇.
pub fn power(p: &PhysParams, x: &State, torques: Torques) -> f64 {
    let f = &p.friction;
    let fric_theta = f.f_vr * x.theta_dot + f.f_cr * sgn(x.theta_dot);
    let fric_phi = f.f_vb * x.phi_dot + f.f_cb * sgn(x.phi_dot);
    (torques.theta - fric_theta) * x.theta_dot + (torques.phi - fric_phi) * x.phi_dot
}

/// A (possibly time-dependent) ODE ẋ = f(t, x) in N dimensions.
pub trait OdeSystem<const N: usize> {
    fn eval(&self, t: f64, x: &SVector<f64, N>) -> SVector<f64, N>;
}

/// The gyroscope with torques held constant (zero-order hold) and a disk-speed profile.
pub struct GyroOde {
    pub params: PhysParams,
    pub torques: Torques,
    pub disk: DiskSpeed,
}

impl OdeSystem<4> for GyroOde {
    fn eval(&self, t: f64, x: &SVector<f64, 4>) -> SVector<f64, 4> {
        derivative(
            &self.params,
            &State::from_vector(x),
            self.torques,
            self.disk.at(t),
        )
        .to_vector()
    }
}

/// One classical fourth-order Runge–Kutta step of size h.
pub fn rk4_step<S: OdeSystem<N>, const N: usize>(
    sys: &S,
    t: f64,
    x: &SVector<f64, N>,
    h: f64,
) -> SVector<f64, N> {
    let k1 = sys.eval(t, x);
    let k2 = sys.eval(t + 0.5 * h, &(x + k1 * (0.5 * h)));
    let k3 = sys.eval(t + 0.5 * h, &(x + k2 * (0.5 * h)));
    let k4 = sys.eval(t + h, &(x + k3 * h));
    x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
}

/// Integrates over `duration` with `substeps` equal RK4 steps.
pub fn rk4<S: OdeSystem<N>, const N: usize>(
    sys: &S,
    t0: f64,
    x0: &SVector<f64, N>,
    duration: f64,
    substeps: usize,
) -> SVector<f64, N> {
    let h = duration / substeps as f64;
    let mut x = *x0;
    for i in 0..substeps {
        x = rk4_step(sys, t0 + i as f64 * h, &x, h);
    }
    x
}

/// Adaptive Dormand–Prince 5(4) with tight tolerances: the independent high-accuracy reference the
/// tests hold RK4 against (spec §3 asks for an adaptive solver at rtol 1e-11).
pub fn dopri5<S: OdeSystem<N>, const N: usize>(
    sys: &S,
    t0: f64,
    x0: &SVector<f64, N>,
    duration: f64,
    rtol: f64,
    atol: f64,
) -> SVector<f64, N> {
    const C: [f64; 7] = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
    const A: [[f64; 6]; 7] = [
        [0.0; 6],
        [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
        [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
        [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
        [
            19372.0 / 6561.0,
            -25360.0 / 2187.0,
            64448.0 / 6561.0,
            -212.0 / 729.0,
            0.0,
            0.0,
        ],
        [
            9017.0 / 3168.0,
            -355.0 / 33.0,
            46732.0 / 5247.0,
            49.0 / 176.0,
            -5103.0 / 18656.0,
            0.0,
        ],
        [
            35.0 / 384.0,
            0.0,
            500.0 / 1113.0,
            125.0 / 192.0,
            -2187.0 / 6784.0,
            11.0 / 84.0,
        ],
    ];
    const B5: [f64; 7] = [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
        0.0,
    ];
    const B4: [f64; 7] = [
        5179.0 / 57600.0,
        0.0,
        7571.0 / 16695.0,
        393.0 / 640.0,
        -92097.0 / 339200.0,
        187.0 / 2100.0,
        1.0 / 40.0,
    ];
    let t_end = t0 + duration;
    let mut t = t0;
    let mut x = *x0;
    let mut h = duration.min(1e-3);
    while t < t_end {
        if t + h > t_end {
            h = t_end - t;
        }
        let mut k = [SVector::<f64, N>::zeros(); 7];
        for s in 0..7 {
            let mut xs = x;
            for (j, kj) in k.iter().enumerate().take(s) {
                xs += kj * (h * A[s][j]);
            }
            k[s] = sys.eval(t + C[s] * h, &xs);
        }
        let mut x5 = x;
        let mut x4 = x;
        for s in 0..7 {
            x5 += k[s] * (h * B5[s]);
            x4 += k[s] * (h * B4[s]);
        }
        let mut err: f64 = 0.0;
        for i in 0..N {
            let scale = atol + rtol * x[i].abs().max(x5[i].abs());
            err = err.max(((x5[i] - x4[i]) / scale).abs());
        }
        if err <= 1.0 {
            t += h;
            x = x5;
        }
        let factor = if err == 0.0 {
            5.0
        } else {
            (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
        };
        h *= factor;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{Friction, Inertias};

    #[test]
    fn derivative_matches_euler_lagrange_by_finite_differences() {
        // L = ½M(φ)θ̇² + ½J3φ̇² + J_dx3 ω sinφ θ̇ (the disk's gyroscopic term); the Euler–Lagrange
        // equations with generalized forces Q give the accelerations. Solve them numerically from
        // finite differences of L and compare with the closed form.
        let p = PhysParams::new(&Inertias::NOMINAL, Friction::TABLE3, false);
        let omega = 200.0 * crate::params::RPM;
        let lagrangian = |thd: f64, phi: f64, phd: f64| {
            0.5 * p.m_theta(phi) * thd * thd
                + 0.5 * p.j3 * phd * phd
                + p.j_dx3 * omega * phi.sin() * thd
        };
        let x = State {
            theta: 0.3,
            theta_dot: 1.7,
            phi: 0.8,
            phi_dot: -2.1,
        };
        let tq = Torques {
            theta: 0.2,
            phi: -0.1,
        };
        let d = 1e-5;
        // ∂L/∂θ̇ and ∂L/∂φ̇ as functions of (θ̇, φ, φ̇); their total time derivatives are linear in
        // the accelerations: d/dt ∂L/∂q̇ = Σ ∂²L/∂q̇∂q̇' q̈' + ∂²L/∂q̇∂φ φ̇.
        let dl_dthd = |thd: f64, phi: f64, phd: f64| {
            (lagrangian(thd + d, phi, phd) - lagrangian(thd - d, phi, phd)) / (2.0 * d)
        };
        let dl_dphd = |thd: f64, phi: f64, phd: f64| {
            (lagrangian(thd, phi, phd + d) - lagrangian(thd, phi, phd - d)) / (2.0 * d)
        };
        let dl_dphi = (lagrangian(x.theta_dot, x.phi + d, x.phi_dot)
            - lagrangian(x.theta_dot, x.phi - d, x.phi_dot))
            / (2.0 * d);
        let e = 1e-4;
        let m11 = (dl_dthd(x.theta_dot + e, x.phi, x.phi_dot)
            - dl_dthd(x.theta_dot - e, x.phi, x.phi_dot))
            / (2.0 * e);
        let m22 = (dl_dphd(x.theta_dot, x.phi, x.phi_dot + e)
            - dl_dphd(x.theta_dot, x.phi, x.phi_dot - e))
            / (2.0 * e);
        let m12 = (dl_dthd(x.theta_dot, x.phi, x.phi_dot + e)
            - dl_dthd(x.theta_dot, x.phi, x.phi_dot - e))
            / (2.0 * e);
        let c1 = (dl_dthd(x.theta_dot, x.phi + e, x.phi_dot)
            - dl_dthd(x.theta_dot, x.phi - e, x.phi_dot))
            / (2.0 * e)
            * x.phi_dot;
        let c2 = (dl_dphd(x.theta_dot, x.phi + e, x.phi_dot)
            - dl_dphd(x.theta_dot, x.phi - e, x.phi_dot))
            / (2.0 * e)
            * x.phi_dot;
        let q1 = tq.theta - p.friction.f_vr * x.theta_dot;
        let q2 = tq.phi - p.friction.f_vb * x.phi_dot + dl_dphi;
        // [m11 m12; m12 m22] q̈ = [q1 − c1; q2 − c2]
        let (r1, r2) = (q1 - c1, q2 - c2);
        let det = m11 * m22 - m12 * m12;
        let thdd = (r1 * m22 - m12 * r2) / det;
        let phdd = (m11 * r2 - m12 * r1) / det;
        let f = derivative(&p, &x, tq, omega);
        assert!(
            (f.theta_dot - thdd).abs() < 1e-5 * thdd.abs().max(1.0),
            "{} vs {}",
            f.theta_dot,
            thdd
        );
        assert!(
            (f.phi_dot - phdd).abs() < 1e-5 * phdd.abs().max(1.0),
            "{} vs {}",
            f.phi_dot,
            phdd
        );
    }

    #[test]
    fn rk4_integrates_an_oscillator_to_fourth_order() {
        struct Osc;
        impl OdeSystem<2> for Osc {
            fn eval(&self, _t: f64, x: &SVector<f64, 2>) -> SVector<f64, 2> {
                SVector::<f64, 2>::new(x[1], -x[0])
            }
        }
        let x0 = SVector::<f64, 2>::new(1.0, 0.0);
        let err = |n| (rk4(&Osc, 0.0, &x0, 1.0, n)[0] - 1f64.cos()).abs();
        let ratio = err(10) / err(20);
        assert!((ratio - 16.0).abs() < 1.0, "{ratio}");
        let reference = dopri5(&Osc, 0.0, &x0, 1.0, 1e-12, 1e-14);
        assert!((reference[0] - 1f64.cos()).abs() < 1e-11);
    }
}
