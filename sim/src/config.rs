//! Environment configuration: model options, randomization presets, reset ranges, references and
//! rewards (spec §3–§6). Every field has the spec's default; [`EnvConfig::validate`] rejects what
//! the dynamics cannot integrate.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::params::{
    Friction, FrictionPreset, Inertias, PhysParams, EPISODE_STEPS, MAX_GIMBAL_SPEED, RPM,
};
use crate::reward::RewardConfig;
use crate::SimError;

/// Domain randomization presets, drawn at every reset (spec §5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Randomization {
    /// Nominal parameters (Table 2) with the configured friction preset.
    #[default]
    None,
    /// The report's §7.1 text: inertias × (1 + 0.30·N(0,1)), all four friction terms ~ U[0, 0.05].
    Report,
    /// What the original code did: inertia std 25 %, viscous ~ U[0, 0.05], Coulomb ~ U[0, 0.001].
    OriginalCode,
}

impl Randomization {
    pub fn name(self) -> &'static str {
        match self {
            Randomization::None => "none",
            Randomization::Report => "report",
            Randomization::OriginalCode => "original-code",
        }
    }
}

impl std::str::FromStr for Randomization {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        match s {
            "none" => Ok(Randomization::None),
            "report" => Ok(Randomization::Report),
            "original-code" => Ok(Randomization::OriginalCode),
            other => Err(SimError::UnknownName {
                kind: "randomization preset",
                name: other.to_string(),
                known: "none, report, original-code",
            }),
        }
    }
}

/// A closed interval [lo, hi] to draw uniformly from; lo = hi pins the value.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Range {
    pub lo: f64,
    pub hi: f64,
}

impl Range {
    pub const fn new(lo: f64, hi: f64) -> Range {
        Range { lo, hi }
    }

    pub const fn fixed(v: f64) -> Range {
        Range { lo: v, hi: v }
    }

    /// Always consumes one draw, so streams stay aligned whether a range is pinned or not.
    #[inline]
    pub fn sample<R: Rng>(&self, rng: &mut R) -> f64 {
        let u: f64 = rng.random();
        self.lo + (self.hi - self.lo) * u
    }

    fn validate(&self, what: &str) -> Result<(), SimError> {
        if !(self.lo.is_finite() && self.hi.is_finite()) || self.lo > self.hi {
            return Err(SimError::InvalidConfig(format!(
                "reset range {what} = [{}, {}] must be finite with lo ≤ hi",
                self.lo, self.hi
            )));
        }
        Ok(())
    }
}

/// Where episodes start (spec §4). Angles in rad, velocities in rad/s, disk speed in RPM.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResetRanges {
    pub theta: Range,
    pub theta_dot: Range,
    pub phi: Range,
    pub phi_dot: Range,
    pub theta_ref: Range,
    pub phi_ref: Range,
    pub omega_rpm: Range,
    /// References drawn as offsets from the start angles (for "references near the start").
    pub references_relative: bool,
}

impl Default for ResetRanges {
    fn default() -> Self {
        ResetRanges {
            theta: Range::new(-PI, PI),
            theta_dot: Range::new(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED),
            phi: Range::new(-PI, PI),
            phi_dot: Range::new(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED),
            theta_ref: Range::new(-PI, PI),
            phi_ref: Range::new(-PI, PI),
            omega_rpm: Range::new(-300.0, 300.0),
            references_relative: false,
        }
    }
}

impl ResetRanges {
    /// Pins every quantity: the named scenarios start this way.
    pub fn pinned(
        theta: f64,
        phi: f64,
        theta_ref: f64,
        phi_ref: f64,
        omega_rpm: f64,
    ) -> ResetRanges {
        ResetRanges {
            theta: Range::fixed(theta),
            theta_dot: Range::fixed(0.0),
            phi: Range::fixed(phi),
            phi_dot: Range::fixed(0.0),
            theta_ref: Range::fixed(theta_ref),
            phi_ref: Range::fixed(phi_ref),
            omega_rpm: Range::fixed(omega_rpm),
            references_relative: false,
        }
    }

    fn validate(&self) -> Result<(), SimError> {
        self.theta.validate("theta")?;
        self.theta_dot.validate("theta_dot")?;
        self.phi.validate("phi")?;
        self.phi_dot.validate("phi_dot")?;
        self.theta_ref.validate("theta_ref")?;
        self.phi_ref.validate("phi_ref")?;
        self.omega_rpm.validate("omega_rpm")?;
        let limit = 1e6;
        for (name, r) in [
            ("theta", self.theta),
            ("phi", self.phi),
            ("omega_rpm", self.omega_rpm),
        ] {
            if r.lo.abs() > limit || r.hi.abs() > limit {
                return Err(SimError::InvalidConfig(format!(
                    "reset range {name} exceeds ±{limit}"
                )));
            }
        }
        Ok(())
    }
}

/// A reference signal over episode time t [s].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum Signal {
    Constant {
        value: f64,
    },
    /// `before` until `at_s`, then `after`.
    Step {
        before: f64,
        after: f64,
        at_s: f64,
    },
    /// offset + amplitude·sin(2π·frequency·t).
    Sine {
        offset: f64,
        amplitude: f64,
        frequency_hz: f64,
    },
}

impl Signal {
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        match *self {
            Signal::Constant { value } => value,
            Signal::Step {
                before,
                after,
                at_s,
            } => {
                if t < at_s {
                    before
                } else {
                    after
                }
            }
            Signal::Sine {
                offset,
                amplitude,
                frequency_hz,
            } => offset + amplitude * (2.0 * PI * frequency_hz * t).sin(),
        }
    }

    fn validate(&self) -> Result<(), SimError> {
        let ok = match *self {
            Signal::Constant { value } => value.is_finite(),
            Signal::Step {
                before,
                after,
                at_s,
            } => before.is_finite() && after.is_finite() && at_s.is_finite(),
            Signal::Sine {
                offset,
                amplitude,
                frequency_hz,
            } => offset.is_finite() && amplitude.is_finite() && frequency_hz.is_finite(),
        };
        if ok {
            Ok(())
        } else {
            Err(SimError::InvalidConfig(format!(
                "reference signal {self:?} is not finite"
            )))
        }
    }
}

/// How references are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "kebab-case")]
pub enum References {
    /// Drawn at reset from the reset ranges, constant over the episode (training and evaluation).
    #[default]
    Random,
    /// Given signals of episode time (the named scenarios).
    Schedule { theta: Signal, phi: Signal },
}

/// Sinusoidal variation of the disk speed around its drawn value (the report's adaptability test).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiskVariation {
    pub amplitude_rpm: f64,
    pub frequency_hz: f64,
}

/// Everything that defines an environment instance family.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EnvConfig {
    pub randomization: Randomization,
    /// Friction of the nominal model (ignored by presets that draw friction).
    pub friction: FrictionPreset,
    /// Multiplies every nominal inertia (1.25 in the `varying-disk` scenario).
    pub inertia_scale: f64,
    /// Reproduce the report's M(φ) = J2 + J1 sin²φ bug (off: the physical J2 − J1 sin²φ).
    pub legacy_inertia_sign: bool,
    /// RK4 substeps per 50 ms control step.
    pub substeps: u32,
    /// Clip actions to [−1, 1] (DAC saturation).
    pub saturate_actions: bool,
    /// Clip both gimbal velocities to ±100 RPM after every control step.
    pub clip_velocities: bool,
    /// Control steps per episode before truncation.
    pub episode_steps: u32,
    pub reward: RewardConfig,
    pub reset: ResetRanges,
    pub references: References,
    pub disk_variation: Option<DiskVariation>,
    /// Standard deviation of the actuator noise, as a fraction of full scale (±1 = ±10 V): each
    /// control step adds zero-mean Gaussian noise of this deviation to each axis's saturated
    /// action, holds it over the step and saturates again (the amplifier's rails; neither clip
    /// with `saturate_actions` off). The reward's control penalty and the evaluation's recorded
    /// voltages are the commanded action's, not the noise's. 0 (the default) draws nothing.
    pub actuator_noise: f64,
}

/// Largest actuator noise accepted (as a fraction of full scale).
pub const MAX_ACTUATOR_NOISE: f64 = 1.0;

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            randomization: Randomization::None,
            friction: FrictionPreset::None,
            inertia_scale: 1.0,
            legacy_inertia_sign: false,
            substeps: 4,
            saturate_actions: true,
            clip_velocities: true,
            episode_steps: EPISODE_STEPS,
            reward: RewardConfig::default(),
            reset: ResetRanges::default(),
            references: References::Random,
            disk_variation: None,
            actuator_noise: 0.0,
        }
    }
}

/// Largest substep count accepted: beyond it a step costs more than anyone needs.
pub const MAX_SUBSTEPS: u32 = 4096;
/// Largest episode length accepted.
pub const MAX_EPISODE_STEPS: u32 = 1_000_000;

impl EnvConfig {
    /// Parses and validates a configuration given as JSON, as every boundary takes it (the
    /// simulator service's `env_config_json`, `gyro-server simulate --env-config`): empty is the
    /// default, missing fields take their defaults, and an unknown top-level key is an error (a
    /// typo would otherwise silently leave a default in place).
    pub fn from_json(json: &str) -> Result<EnvConfig, SimError> {
        if json.trim().is_empty() {
            return Ok(EnvConfig::default());
        }
        let value: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| SimError::InvalidConfig(format!("not JSON: {e}")))?;
        if let (Some(given), Ok(serde_json::Value::Object(known))) = (
            value.as_object(),
            serde_json::to_value(EnvConfig::default()),
        ) {
            if let Some(k) = given.keys().find(|k| !known.contains_key(*k)) {
                let mut names: Vec<&str> = known.keys().map(String::as_str).collect();
                names.sort_unstable();
                return Err(SimError::InvalidConfig(format!(
                    "unknown field `{k}` (known: {})",
                    names.join(", ")
                )));
            }
        }
        let config: EnvConfig =
            serde_json::from_value(value).map_err(|e| SimError::InvalidConfig(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    pub fn validate(&self) -> Result<(), SimError> {
        if self.substeps == 0 || self.substeps > MAX_SUBSTEPS {
            return Err(SimError::InvalidConfig(format!(
                "substeps must be in 1..={MAX_SUBSTEPS}, got {}",
                self.substeps
            )));
        }
        if self.episode_steps == 0 || self.episode_steps > MAX_EPISODE_STEPS {
            return Err(SimError::InvalidConfig(format!(
                "episode_steps must be in 1..={MAX_EPISODE_STEPS}, got {}",
                self.episode_steps
            )));
        }
        if !(self.inertia_scale.is_finite()
            && self.inertia_scale > 0.0
            && self.inertia_scale <= 1e3)
        {
            return Err(SimError::InvalidConfig(format!(
                "inertia_scale must be in (0, 1000], got {}",
                self.inertia_scale
            )));
        }
        // The range check also refuses NaN and infinities.
        if !(0.0..=MAX_ACTUATOR_NOISE).contains(&self.actuator_noise) {
            return Err(SimError::InvalidConfig(format!(
                "actuator_noise must be in [0, {MAX_ACTUATOR_NOISE}] (a fraction of full scale), got {}",
                self.actuator_noise
            )));
        }
        self.reward.validate()?;
        self.reset.validate()?;
        if let References::Schedule { theta, phi } = &self.references {
            theta.validate()?;
            phi.validate()?;
        }
        if let Some(d) = &self.disk_variation {
            if !(d.amplitude_rpm.is_finite()
                && d.frequency_hz.is_finite()
                && d.amplitude_rpm.abs() <= 1e5)
            {
                return Err(SimError::InvalidConfig(format!(
                    "disk variation {d:?} is not finite"
                )));
            }
        }
        if self.nominal_params().min_m_theta() <= 0.0 {
            return Err(SimError::InvalidConfig(
                "the nominal inertias give M(φ) ≤ 0 somewhere".to_string(),
            ));
        }
        Ok(())
    }

    /// Nominal inertias after `inertia_scale`.
    pub fn nominal_inertias(&self) -> Inertias {
        Inertias::NOMINAL.scaled(self.inertia_scale)
    }

    /// The parameters of an instance when nothing is randomized.
    pub fn nominal_params(&self) -> PhysParams {
        PhysParams::new(
            &self.nominal_inertias(),
            self.friction.friction(),
            self.legacy_inertia_sign,
        )
    }

    /// Parameters for one episode: nominal, or a draw of the randomization preset. Draws are
    /// clamped so that every inertia stays ≥ 10 % of nominal; a draw whose M(φ) or J3 would fall
    /// below 10 % of nominal (possible only with the legacy sign) is redrawn.
    pub fn draw_params<R: Rng>(&self, rng: &mut R) -> PhysParams {
        let nominal = self.nominal_inertias();
        let (inertia_std, viscous_max, coulomb_max) = match self.randomization {
            Randomization::None => return self.nominal_params(),
            Randomization::Report => (0.30, 0.05, 0.05),
            Randomization::OriginalCode => (0.25, 0.05, 0.001),
        };
        let reference = self.nominal_params();
        for _ in 0..64 {
            let mut j = nominal.as_array();
            for v in j.iter_mut() {
                let z: f64 = rng.sample(StandardNormal);
                *v *= (1.0 + inertia_std * z).max(0.1);
            }
            let friction = Friction {
                f_vr: viscous_max * rng.random::<f64>(),
                f_vb: viscous_max * rng.random::<f64>(),
                f_cr: coulomb_max * rng.random::<f64>(),
                f_cb: coulomb_max * rng.random::<f64>(),
            };
            let p = PhysParams::new(&Inertias::from_array(j), friction, self.legacy_inertia_sign);
            if p.min_m_theta() >= 0.1 * reference.min_m_theta() && p.j3 >= 0.1 * reference.j3 {
                return p;
            }
        }
        reference
    }

    /// Disk speed amplitude [rad/s] and angular frequency [rad/s] of the variation (0, 0 if none).
    pub fn disk_wave(&self) -> (f64, f64) {
        match self.disk_variation {
            Some(d) => (d.amplitude_rpm * RPM, 2.0 * PI * d.frequency_hz),
            None => (0.0, 0.0),
        }
    }

    /// The action the motors receive for a requested normalized action.
    #[inline]
    pub fn applied_action(&self, a: f64) -> f64 {
        if self.saturate_actions {
            a.clamp(-1.0, 1.0)
        } else {
            a
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn presets_parse_and_reject_unknown_names() {
        assert_eq!(
            "report".parse::<Randomization>().unwrap(),
            Randomization::Report
        );
        assert_eq!(
            "original-code".parse::<Randomization>().unwrap(),
            Randomization::OriginalCode
        );
        let err = "reprot".parse::<Randomization>().unwrap_err().to_string();
        assert!(
            err.contains("reprot") && err.contains("original-code"),
            "{err}"
        );
    }

    #[test]
    fn report_randomization_has_the_stated_spread() {
        let cfg = EnvConfig {
            randomization: Randomization::Report,
            ..EnvConfig::default()
        };
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        let n = 20_000;
        let (mut s, mut s2, mut fric) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let p = cfg.draw_params(&mut rng);
            let r = p.j3 / cfg.nominal_params().j3;
            s += r;
            s2 += r * r;
            fric += p.friction.f_vr;
            assert!(p.min_m_theta() > 0.0 && p.j3 > 0.0);
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        // J3 = J_bx2 + J_dx1, each ×(1 + 0.3 z): relative std = 0.3·sqrt(0.0008² + 0.0028²)/0.0036.
        let want_std = 0.3 * (0.0008f64.powi(2) + 0.0028f64.powi(2)).sqrt() / 0.0036;
        assert!((mean - 1.0).abs() < 0.01, "{mean}");
        assert!(
            (var.sqrt() / want_std - 1.0).abs() < 0.05,
            "{} vs {want_std}",
            var.sqrt()
        );
        assert!((fric / n as f64 - 0.025).abs() < 0.001);
    }

    #[test]
    fn every_field_is_a_json_key_even_at_its_default() {
        let noisy = EnvConfig::from_json(r#"{"actuator_noise": 0.05}"#).unwrap();
        assert_eq!(noisy.actuator_noise, 0.05);
        let json = serde_json::to_string(&EnvConfig::default()).unwrap();
        assert_eq!(EnvConfig::from_json(&json).unwrap(), EnvConfig::default());
        let err = EnvConfig::from_json(r#"{"actuator_noise": 2}"#).unwrap_err();
        assert!(err.to_string().contains("actuator_noise"), "{err}");
    }

    #[test]
    fn invalid_configs_are_rejected_with_a_reason() {
        let bad = EnvConfig {
            substeps: 0,
            ..EnvConfig::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("substeps"));
        let mut bad = EnvConfig::default();
        bad.reset.theta = Range::new(1.0, -1.0);
        assert!(bad.validate().is_err());
        let mut bad = EnvConfig::default();
        bad.reward.k = f64::NAN;
        assert!(bad.validate().is_err());
        assert!(EnvConfig::default().validate().is_ok());
    }
}
