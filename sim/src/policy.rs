//! The controller interface and the feedback-linearization baseline (spec §7).
//!
//! Every controller — FL here, learned policies in the learner crate — sees the same input: the
//! N × 9 observations, and the true states for model-based controllers that need them. Learned
//! policies must only read the observations.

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

impl FlController {
    /// Torques that make each axis a critically damped double integrator: ë = −σ²e − 2σė.
    pub fn torques(&self, s: &TrueState) -> Torques {
        let p = &self.model;
        let f = &p.friction;
        let (sin_phi, cos_phi) = s.phi.sin_cos();
        let e_theta = wrap_angle(s.theta_ref - s.theta);
        let e_phi = wrap_angle(s.phi_ref - s.phi);
        let (st, sp) = (self.sigma_theta, self.sigma_phi);
        let m = p.j2 - p.j1 * sin_phi * sin_phi;
        let gyro = p.j_dx3 * s.omega * cos_phi;
        let theta = m * (st * st * e_theta - 2.0 * st * s.theta_dot)
            + f.f_vr * s.theta_dot
            + f.f_cr * crate::dynamics::sgn(s.theta_dot)
            - p.j1 * (2.0 * sin_phi * cos_phi) * s.theta_dot * s.phi_dot
            + gyro * s.phi_dot;
        let phi = p.j3 * sp * (sp * e_phi - 2.0 * s.phi_dot)
            + p.j1 * sin_phi * cos_phi * s.theta_dot * s.theta_dot
            + f.f_vb * s.phi_dot
            + f.f_cb * crate::dynamics::sgn(s.phi_dot)
            - gyro * s.theta_dot;
        Torques { theta, phi }
    }
}

impl Policy for FlController {
    fn name(&self) -> String {
        "fl".to_string()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        if actions.len() != input.states.len() * ACT_DIM {
            return Err(SimError::ActionShape {
                expected: input.states.len() * ACT_DIM,
                got: actions.len(),
            });
        }
        for (s, a) in input.states.iter().zip(actions.chunks_mut(ACT_DIM)) {
            let t = self.torques(s);
            a[0] = (t.theta / (MAX_VOLTAGE * K_THETA)) as f32;
            a[1] = (t.phi / (MAX_VOLTAGE * K_PHI)) as f32;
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
