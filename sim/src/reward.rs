//! The seven reward functions of spec §6, with the report's weights as defaults.

use serde::{Deserialize, Serialize};

use crate::SimError;

/// Which reward the environment pays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// Q: −(q_θ e_θ² + q_φ e_φ² + q_θ̇ θ̇² + q_φ̇ φ̇² + p_θ a_θ² + p_φ a_φ²).
    Quadratic,
    /// A: Q with absolute values instead of squares.
    Absolute,
    /// N (default): saturating error terms (|e|/k)/(1+|e|/k) plus quadratic velocity and action costs.
    #[default]
    Normalized,
    /// QE: Q − α(1 − exp(−β e²)) per axis.
    QuadraticExp,
    /// QP: Q − c while either error is outside ±b.
    QuadraticPenalty,
    /// QB: Q + c while either error is inside ±b.
    QuadraticBonus,
    /// QEP: Q − c at the last step of the episode if either final error is outside ±b.
    QuadraticEndPenalty,
}

impl RewardKind {
    pub const ALL: [(&'static str, RewardKind); 7] = [
        ("quadratic", RewardKind::Quadratic),
        ("absolute", RewardKind::Absolute),
        ("normalized", RewardKind::Normalized),
        ("quadratic-exp", RewardKind::QuadraticExp),
        ("quadratic-penalty", RewardKind::QuadraticPenalty),
        ("quadratic-bonus", RewardKind::QuadraticBonus),
        ("quadratic-end-penalty", RewardKind::QuadraticEndPenalty),
    ];

    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, k)| *k == self)
            .map(|(n, _)| *n)
            .unwrap_or("?")
    }
}

impl std::str::FromStr for RewardKind {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        Self::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, k)| *k)
            .ok_or_else(|| SimError::UnknownName {
                kind: "reward",
                name: s.to_string(),
                known: "quadratic, absolute, normalized, quadratic-exp, quadratic-penalty, quadratic-bonus, quadratic-end-penalty",
            })
    }
}

/// Reward kind and all its weights. Build with [`RewardConfig::for_kind`] to get that kind's
/// defaults (the normalized reward uses different velocity and action weights than Q).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardConfig {
    pub kind: RewardKind,
    /// Weights of the squared (or absolute) angle errors.
    pub q_theta: f64,
    pub q_phi: f64,
    /// Weights of the squared gimbal velocities [per (rad/s)²].
    pub q_theta_dot: f64,
    pub q_phi_dot: f64,
    /// Weights of the squared normalized actions.
    pub p_theta: f64,
    pub p_phi: f64,
    /// Error scale k of the normalized reward [rad].
    pub k: f64,
    /// QE depth α and sharpness β per axis.
    pub alpha_theta: f64,
    pub alpha_phi: f64,
    pub beta_theta: f64,
    pub beta_phi: f64,
    /// Error bound b [rad] of QP, QB and QEP.
    pub bound: f64,
    /// Penalty or bonus c of QP, QB and QEP.
    pub c: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig::for_kind(RewardKind::Normalized)
    }
}

impl RewardConfig {
    /// The report's weights for `kind`: Q-family 9 / 0.05 / 0.1, normalized k 0.05, q 0.01, p 0.5;
    /// QE α 10 β 5; QP b 0.2 c 40; QB b 0.05 c 2; QEP c 100 (bound 0.05, the evaluation bound).
    pub fn for_kind(kind: RewardKind) -> RewardConfig {
        let (q_vel, p_act) = if kind == RewardKind::Normalized {
            (0.01, 0.5)
        } else {
            (0.05, 0.1)
        };
        let (bound, c) = match kind {
            RewardKind::QuadraticPenalty => (0.2, 40.0),
            RewardKind::QuadraticBonus => (0.05, 2.0),
            RewardKind::QuadraticEndPenalty => (0.05, 100.0),
            _ => (0.05, 0.0),
        };
        RewardConfig {
            kind,
            q_theta: 9.0,
            q_phi: 9.0,
            q_theta_dot: q_vel,
            q_phi_dot: q_vel,
            p_theta: p_act,
            p_phi: p_act,
            k: 0.05,
            alpha_theta: 10.0,
            alpha_phi: 10.0,
            beta_theta: 5.0,
            beta_phi: 5.0,
            bound,
            c,
        }
    }

    pub fn validate(&self) -> Result<(), SimError> {
        let fields = [
            ("q_theta", self.q_theta),
            ("q_phi", self.q_phi),
            ("q_theta_dot", self.q_theta_dot),
            ("q_phi_dot", self.q_phi_dot),
            ("p_theta", self.p_theta),
            ("p_phi", self.p_phi),
            ("k", self.k),
            ("alpha_theta", self.alpha_theta),
            ("alpha_phi", self.alpha_phi),
            ("beta_theta", self.beta_theta),
            ("beta_phi", self.beta_phi),
            ("bound", self.bound),
            ("c", self.c),
        ];
        for (name, v) in fields {
            if !v.is_finite() {
                return Err(SimError::InvalidConfig(format!(
                    "reward weight {name} = {v} is not finite"
                )));
            }
        }
        if self.k <= 0.0 {
            return Err(SimError::InvalidConfig(format!(
                "reward scale k must be > 0, got {}",
                self.k
            )));
        }
        if self.bound < 0.0 {
            return Err(SimError::InvalidConfig(format!(
                "reward bound must be ≥ 0, got {}",
                self.bound
            )));
        }
        Ok(())
    }

    /// Reward after one step. Errors are wrapped to [−π, π) [rad], velocities in rad/s, actions
    /// the normalized actions the motors received (after saturation).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn reward(
        &self,
        e_theta: f64,
        e_phi: f64,
        theta_dot: f64,
        phi_dot: f64,
        a_theta: f64,
        a_phi: f64,
        last_step: bool,
    ) -> f64 {
        let quadratic = || {
            -(self.q_theta * e_theta * e_theta
                + self.q_phi * e_phi * e_phi
                + self.q_theta_dot * theta_dot * theta_dot
                + self.q_phi_dot * phi_dot * phi_dot
                + self.p_theta * a_theta * a_theta
                + self.p_phi * a_phi * a_phi)
        };
        let (et, ep) = (e_theta.abs(), e_phi.abs());
        match self.kind {
            RewardKind::Quadratic => quadratic(),
            RewardKind::Absolute => {
                -(self.q_theta * et
                    + self.q_phi * ep
                    + self.q_theta_dot * theta_dot.abs()
                    + self.q_phi_dot * phi_dot.abs()
                    + self.p_theta * a_theta.abs()
                    + self.p_phi * a_phi.abs())
            }
            RewardKind::Normalized => {
                let nt = et / self.k;
                let np = ep / self.k;
                -(nt / (1.0 + nt)
                    + np / (1.0 + np)
                    + self.q_theta_dot * theta_dot * theta_dot
                    + self.q_phi_dot * phi_dot * phi_dot
                    + self.p_theta * a_theta * a_theta
                    + self.p_phi * a_phi * a_phi)
            }
            RewardKind::QuadraticExp => {
                quadratic()
                    - self.alpha_theta * (1.0 - (-self.beta_theta * e_theta * e_theta).exp())
                    - self.alpha_phi * (1.0 - (-self.beta_phi * e_phi * e_phi).exp())
            }
            RewardKind::QuadraticPenalty => {
                let outside = et > self.bound || ep > self.bound;
                quadratic() - if outside { self.c } else { 0.0 }
            }
            RewardKind::QuadraticBonus => {
                let inside = et <= self.bound || ep <= self.bound;
                quadratic() + if inside { self.c } else { 0.0 }
            }
            RewardKind::QuadraticEndPenalty => {
                let out = last_step && (et > self.bound || ep > self.bound);
                quadratic() - if out { self.c } else { 0.0 }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    // One state, computed by hand: e = (0.1, −0.2) rad, velocities (1, −2) rad/s, a = (0.5, −0.25).
    const E: (f64, f64, f64, f64, f64, f64) = (0.1, -0.2, 1.0, -2.0, 0.5, -0.25);

    fn eval(kind: RewardKind, last: bool) -> f64 {
        RewardConfig::for_kind(kind).reward(E.0, E.1, E.2, E.3, E.4, E.5, last)
    }

    #[test]
    fn rewards_match_hand_computed_values() {
        // Q = −(9·0.01 + 9·0.04 + 0.05·1 + 0.05·4 + 0.1·0.25 + 0.1·0.0625) = −0.73125
        let q = -0.73125;
        assert_relative_eq!(eval(RewardKind::Quadratic, false), q, epsilon = 1e-12);
        // A = −(0.9 + 1.8 + 0.05 + 0.1 + 0.05 + 0.025) = −2.925
        assert_relative_eq!(eval(RewardKind::Absolute, false), -2.925, epsilon = 1e-12);
        // N: |e|/k = 2 and 4 → 2/3 + 4/5; 0.01·(1 + 4) = 0.05; 0.5·(0.25 + 0.0625) = 0.15625
        let n = -(2.0 / 3.0 + 0.8 + 0.05 + 0.15625);
        assert_relative_eq!(eval(RewardKind::Normalized, false), n, epsilon = 1e-12);
        // QE: − 10(1 − e^{−0.05}) − 10(1 − e^{−0.2})
        let qe = q - 10.0 * (1.0 - (-0.05f64).exp()) - 10.0 * (1.0 - (-0.2f64).exp());
        assert_relative_eq!(eval(RewardKind::QuadraticExp, false), qe, epsilon = 1e-12);
        // QP (b = 0.2): |e_φ| = 0.2 is not > 0.2, |e_θ| = 0.1 neither → no penalty
        assert_relative_eq!(
            eval(RewardKind::QuadraticPenalty, false),
            q,
            epsilon = 1e-12
        );
        // QB (b = 0.05): neither inside → no bonus
        assert_relative_eq!(eval(RewardKind::QuadraticBonus, false), q, epsilon = 1e-12);
        // QEP: only at the last step
        assert_relative_eq!(
            eval(RewardKind::QuadraticEndPenalty, false),
            q,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            eval(RewardKind::QuadraticEndPenalty, true),
            q - 100.0,
            epsilon = 1e-12
        );
    }

    #[test]
    fn penalty_and_bonus_switch_at_their_bounds() {
        let qp = RewardConfig::for_kind(RewardKind::QuadraticPenalty);
        let base = RewardConfig::for_kind(RewardKind::Quadratic);
        let r = |c: &RewardConfig, et: f64| c.reward(et, 0.0, 0.0, 0.0, 0.0, 0.0, false);
        assert_relative_eq!(r(&qp, 0.21), r(&base, 0.21) - 40.0, epsilon = 1e-12);
        assert_relative_eq!(r(&qp, 0.19), r(&base, 0.19), epsilon = 1e-12);
        let qb = RewardConfig::for_kind(RewardKind::QuadraticBonus);
        // e_φ = 0 is inside, so the bonus is paid whatever e_θ is ("or" in the spec).
        assert_relative_eq!(r(&qb, 1.0), r(&base, 1.0) + 2.0, epsilon = 1e-12);
        let zero = RewardConfig::default().reward(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, false);
        assert_eq!(zero, 0.0);
    }

    #[test]
    fn names_round_trip_and_unknown_names_are_errors() {
        for (name, kind) in RewardKind::ALL {
            assert_eq!(name.parse::<RewardKind>().unwrap(), kind);
            assert_eq!(kind.name(), name);
        }
        assert!("quadratik".parse::<RewardKind>().is_err());
    }
}
