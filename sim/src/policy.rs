//! The controller interface and the feedback-linearization baseline (spec §7).
//!
//! Every controller — FL here, the robust classical baselines of [`crate::classical`], learned
//! policies in the learner crate — sees the same input: the N × 9 observations, and the true
//! states for model-based controllers that need them. Learned policies must only read the
//! observations. The §7 law's model part is one function, [`linearizing_torques`], which FL and
//! FL with integral action share.

use serde::{Deserialize, Serialize};

use crate::batch::{wrap_angle, TrueState, ACT_DIM, OBS_DIM};
use crate::dynamics::Torques;
use crate::params::{Friction, Inertias, PhysParams, K_PHI, K_THETA, MAX_VOLTAGE};
use crate::SimError;

/// What a controller sees for a batch of N instances.
pub struct PolicyInput<'a> {
    /// N × 9 observations (spec §4).
    pub observations: &'a [f32],
    /// N true states, aligned with the observations.
    pub states: &'a [TrueState],
}

impl PolicyInput<'_> {
    pub fn len(&self) -> usize {
        self.observations.len() / OBS_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.observations.is_empty()
    }
}

/// A deterministic controller of a batch of gyroscopes.
pub trait Policy: Send {
    /// A short name for reports ("fl", "trqam@step 20000", …).
    fn name(&self) -> String;
    /// Writes N × 2 normalized actions (volts / 10) for the N instances of `input`.
    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError>;
    /// New episodes start in all `instances` (before the first `act` of an evaluation or a
    /// scenario): controllers with memory (integrators) forget it here. Stateless controllers
    /// need nothing, hence the default.
    fn begin_episodes(&mut self, instances: usize) {
        let _ = instances;
    }
}

/// Feedback linearization with a double pole at −σ per axis, on the controller's own model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlController {
    /// The model the controller inverts (nominal inertias and Table 3 friction by default; always
    /// the physical inertia sign).
    pub model: PhysParams,
    pub sigma_theta: f64,
    pub sigma_phi: f64,
}

impl Default for FlController {
    fn default() -> Self {
        FlController {
            model: PhysParams::new(&Inertias::NOMINAL, Friction::TABLE3, false),
            sigma_theta: 3.0,
            sigma_phi: 3.0,
        }
    }
}

/// The inertias of a controller's model at the current φ: what the outer loop's desired
/// accelerations are multiplied by.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelInertias {
    /// M(φ) = J2 − J1 sin²φ (always the physical sign: the controller's model is the true one).
    pub m_theta: f64,
    pub j3: f64,
}

/// The core of the §7 law, shared by every feedback-linearizing controller (FL here, FL with
/// integral action in [`crate::classical`]): the torques that cancel the model's friction,
/// Coriolis and gyroscopic terms and add the inertial torques `inertial` returns for the model's
/// M(φ) and J3 (M(φ)·v_θ and J3·v_φ for desired accelerations v). The outer loop supplies the
/// inertial part as a closure so that each controller keeps its own arithmetic: FL's torques
/// are bit for bit those of the formula in §7.
pub fn linearizing_torques(
    model: &PhysParams,
    s: &TrueState,
    inertial: impl FnOnce(ModelInertias) -> [f64; 2],
) -> Torques {
    let p = model;
    let f = &p.friction;
    let (sin_phi, cos_phi) = s.phi.sin_cos();
    let m = p.j2 - p.j1 * sin_phi * sin_phi;
    let [inertial_theta, inertial_phi] = inertial(ModelInertias {
        m_theta: m,
        j3: p.j3,
    });
    let gyro = p.j_dx3 * s.omega * cos_phi;
    let theta = inertial_theta + f.f_vr * s.theta_dot + f.f_cr * crate::dynamics::sgn(s.theta_dot)
        - p.j1 * (2.0 * sin_phi * cos_phi) * s.theta_dot * s.phi_dot
        + gyro * s.phi_dot;
    let phi = inertial_phi
        + p.j1 * sin_phi * cos_phi * s.theta_dot * s.theta_dot
        + f.f_vb * s.phi_dot
        + f.f_cb * crate::dynamics::sgn(s.phi_dot)
        - gyro * s.theta_dot;
    Torques { theta, phi }
}

/// Normalized actions (volts / 10, unsaturated) that produce `t` through the motor chain.
#[inline]
pub fn torques_to_actions(t: Torques) -> [f64; 2] {
    [
        t.theta / (MAX_VOLTAGE * K_THETA),
        t.phi / (MAX_VOLTAGE * K_PHI),
    ]
}

/// The error every batch controller returns when `actions` is not N × 2 for N states.
pub(crate) fn check_action_shape(input: &PolicyInput<'_>, actions: &[f32]) -> Result<(), SimError> {
    if actions.len() != input.states.len() * ACT_DIM {
        return Err(SimError::ActionShape {
            expected: input.states.len() * ACT_DIM,
            got: actions.len(),
        });
    }
    Ok(())
}

impl FlController {
    /// Torques that make each axis a critically damped double integrator: ë = −σ²e − 2σė.
    pub fn torques(&self, s: &TrueState) -> Torques {
        let e_theta = wrap_angle(s.theta_ref - s.theta);
        let e_phi = wrap_angle(s.phi_ref - s.phi);
        let (st, sp) = (self.sigma_theta, self.sigma_phi);
        linearizing_torques(&self.model, s, |inertia| {
            [
                inertia.m_theta * (st * st * e_theta - 2.0 * st * s.theta_dot),
                inertia.j3 * sp * (sp * e_phi - 2.0 * s.phi_dot),
            ]
        })
    }
}

impl Policy for FlController {
    fn name(&self) -> String {
        "fl".to_string()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        check_action_shape(input, actions)?;
        for (s, a) in input.states.iter().zip(actions.chunks_mut(ACT_DIM)) {
            let [a_theta, a_phi] = torques_to_actions(self.torques(s));
            a[0] = a_theta as f32;
            a[1] = a_phi as f32;
        }
        Ok(())
    }
}

/// The same action for every instance (zero input for drift tests, fixed probes).
#[derive(Clone, Copy, Debug, Default)]
pub struct ConstantPolicy(pub [f32; 2]);

impl Policy for ConstantPolicy {
    fn name(&self) -> String {
        format!("constant({}, {})", self.0[0], self.0[1])
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        for a in actions.chunks_mut(ACT_DIM).take(input.len()) {
            a.copy_from_slice(&self.0);
        }
        Ok(())
    }
}
