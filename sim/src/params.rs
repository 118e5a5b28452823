//! Physical constants and parameter sets of the gyroscope (spec §1).
//!
//! [`Inertias`] and [`Friction`] are what the randomization presets draw; [`PhysParams`] is the
//! derived set the dynamics consume (J1, J2, J3 and the disk's J_dx3), so a draw is recomputed once
//! per reset, never per derivative evaluation.

use serde::{Deserialize, Serialize};

/// Amplifier gain K_Amp [A/V].
pub const K_AMP: f64 = 0.5;
/// Motor torque constant K_T [N m/A].
pub const K_T: f64 = 0.0704;
/// Gearbox efficiency η.
pub const ETA: f64 = 0.86;
/// Gear ratio of the red gimbal (θ axis).
pub const N_RED: f64 = 1.5;
/// Gear ratio of the blue gimbal (φ axis).
pub const N_BLUE: f64 = 1.0;
/// Torque per volt on the θ axis, K_Amp·K_T·η·n_r = 0.045408 N m/V.
pub const K_THETA: f64 = K_AMP * K_T * ETA * N_RED;
/// Torque per volt on the φ axis, K_Amp·K_T·η·n_b = 0.030272 N m/V.
pub const K_PHI: f64 = K_AMP * K_T * ETA * N_BLUE;
/// Voltage range of both amplifiers: the normalized action 1.0 is this many volts.
pub const MAX_VOLTAGE: f64 = 10.0;
/// Control period T_s [s].
pub const CONTROL_PERIOD: f64 = 0.05;
/// Episode length in control steps (5.5 s).
pub const EPISODE_STEPS: u32 = 110;

/// Revolutions per minute to rad/s.
pub const RPM: f64 = 2.0 * std::f64::consts::PI / 60.0;
/// Gimbal velocity bound and observation scale: 100 RPM ≈ 10.472 rad/s.
pub const MAX_GIMBAL_SPEED: f64 = 100.0 * RPM;
/// Disk speed observation scale: 300 RPM ≈ 31.416 rad/s.
pub const MAX_DISK_SPEED: f64 = 300.0 * RPM;

/// The six inertias of report Table 2 [kg m²]. J_dx2 is unused by the 2-DOF model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Inertias {
    pub j_rx1: f64,
    pub j_bx1: f64,
    pub j_bx2: f64,
    pub j_bx3: f64,
    pub j_dx1: f64,
    pub j_dx3: f64,
}

impl Inertias {
    /// Report Table 2.
    pub const NOMINAL: Inertias = Inertias {
        j_rx1: 0.0179,
        j_bx1: 0.0019,
        j_bx2: 0.0008,
        j_bx3: 0.0012,
        j_dx1: 0.0028,
        j_dx3: 0.0056,
    };

    /// Every inertia multiplied by `factor` (the `varying-disk` scenario uses 1.25).
    pub fn scaled(&self, factor: f64) -> Inertias {
        Inertias {
            j_rx1: self.j_rx1 * factor,
            j_bx1: self.j_bx1 * factor,
            j_bx2: self.j_bx2 * factor,
            j_bx3: self.j_bx3 * factor,
            j_dx1: self.j_dx1 * factor,
            j_dx3: self.j_dx3 * factor,
        }
    }

    pub fn as_array(&self) -> [f64; 6] {
        [
            self.j_rx1, self.j_bx1, self.j_bx2, self.j_bx3, self.j_dx1, self.j_dx3,
        ]
    }

    pub fn from_array(a: [f64; 6]) -> Inertias {
        Inertias {
            j_rx1: a[0],
            j_bx1: a[1],
            j_bx2: a[2],
            j_bx3: a[3],
            j_dx1: a[4],
            j_dx3: a[5],
        }
    }
}

/// Viscous [N m s/rad] and Coulomb [N m] friction of both gimbals.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Friction {
    /// Viscous friction of the red gimbal (θ).
    pub f_vr: f64,
    /// Viscous friction of the blue gimbal (φ).
    pub f_vb: f64,
    /// Coulomb friction of the red gimbal.
    pub f_cr: f64,
    /// Coulomb friction of the blue gimbal.
    pub f_cb: f64,
}

impl Friction {
    /// The frictionless "simplified" model of the report (its Table 17).
    pub const NONE: Friction = Friction {
        f_vr: 0.0,
        f_vb: 0.0,
        f_cr: 0.0,
        f_cb: 0.0,
    };
    /// Report Table 3.
    pub const TABLE3: Friction = Friction {
        f_vr: 0.002679,
        f_vb: 0.005308,
        f_cr: 0.0,
        f_cb: 0.0,
    };
}

/// Named friction presets of the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrictionPreset {
    /// Frictionless (the default model).
    #[default]
    None,
    /// Report Table 3.
    Table3,
}

impl FrictionPreset {
    pub fn friction(self) -> Friction {
        match self {
            FrictionPreset::None => Friction::NONE,
            FrictionPreset::Table3 => Friction::TABLE3,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            FrictionPreset::None => "none",
            FrictionPreset::Table3 => "table3",
        }
    }
}

impl std::str::FromStr for FrictionPreset {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(FrictionPreset::None),
            "table3" => Ok(FrictionPreset::Table3),
            other => Err(crate::SimError::UnknownName {
                kind: "friction preset",
                name: other.to_string(),
                known: "none, table3",
            }),
        }
    }
}

/// The parameters the equations of motion consume, derived from inertias and friction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhysParams {
    /// J1 = J_bx1 − J_bx3 + J_dx1 − J_dx3.
    pub j1: f64,
    /// J2 = J_rx1 + J_bx1 + J_dx1.
    pub j2: f64,
    /// J3 = J_bx2 + J_dx1.
    pub j3: f64,
    /// Disk inertia J_dx3 of the gyroscopic coupling.
    pub j_dx3: f64,
    pub friction: Friction,
    /// `true` reproduces the report's bug M(φ) = J2 + J1 sin²φ; the physical value is J2 − J1 sin²φ.
    pub legacy_inertia_sign: bool,
}

impl PhysParams {
    pub fn new(inertias: &Inertias, friction: Friction, legacy_inertia_sign: bool) -> PhysParams {
        let i = inertias;
        PhysParams {
            j1: i.j_bx1 - i.j_bx3 + i.j_dx1 - i.j_dx3,
            j2: i.j_rx1 + i.j_bx1 + i.j_dx1,
            j3: i.j_bx2 + i.j_dx1,
            j_dx3: i.j_dx3,
            friction,
            legacy_inertia_sign,
        }
    }

    /// Nominal inertias, frictionless, corrected inertia sign.
    pub fn nominal() -> PhysParams {
        PhysParams::new(&Inertias::NOMINAL, Friction::NONE, false)
    }

    /// Sign s in M(φ) = J2 − s·J1 sin²φ (s = 1 physical, −1 legacy).
    #[inline(always)]
    pub fn inertia_sign(&self) -> f64 {
        if self.legacy_inertia_sign {
            -1.0
        } else {
            1.0
        }
    }

    /// Inertia about the θ axis as the simulated dynamics use it.
    #[inline]
    pub fn m_theta(&self, phi: f64) -> f64 {
        let s = phi.sin();
        self.j2 - self.inertia_sign() * self.j1 * s * s
    }

    /// Smallest value of M(φ) over all φ: the dynamics are well posed only while it is positive.
    pub fn min_m_theta(&self) -> f64 {
        let at_90 = self.j2 - self.inertia_sign() * self.j1;
        self.j2.min(at_90)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn derived_constants_match_the_spec() {
        let p = PhysParams::nominal();
        assert_relative_eq!(p.j1, -0.0021, epsilon = 1e-15);
        assert_relative_eq!(p.j2, 0.0226, epsilon = 1e-15);
        assert_relative_eq!(p.j3, 0.0036, epsilon = 1e-15);
        assert_relative_eq!(K_THETA, 0.045408, epsilon = 1e-15);
        assert_relative_eq!(K_PHI, 0.030272, epsilon = 1e-15);
        assert_relative_eq!(MAX_GIMBAL_SPEED, 10.471975511965978, epsilon = 1e-12);
    }

    #[test]
    fn inertia_about_theta_has_both_closed_forms() {
        // M(φ) = J_rx1 + (J_bx1+J_dx1)cos²φ + (J_bx3+J_dx3)sin²φ (spec §1).
        let i = Inertias::NOMINAL;
        let p = PhysParams::new(&i, Friction::NONE, false);
        for k in 0..20 {
            let phi = -3.0 + 0.3 * k as f64;
            let (s, c) = phi.sin_cos();
            let direct = i.j_rx1 + (i.j_bx1 + i.j_dx1) * c * c + (i.j_bx3 + i.j_dx3) * s * s;
            assert_relative_eq!(p.m_theta(phi), direct, epsilon = 1e-15);
        }
        // The legacy sign differs by 2·J1 at ±90°, which is the 17 % of the spec.
        let legacy = PhysParams::new(&i, Friction::NONE, true);
        let ratio =
            p.m_theta(std::f64::consts::FRAC_PI_2) / legacy.m_theta(std::f64::consts::FRAC_PI_2);
        assert!(
            (ratio - 1.0).abs() > 0.16 && (ratio - 1.0).abs() < 0.25,
            "{ratio}"
        );
    }
}
