//! Observation features: what an agent computes from the simulator's 9-D observation before its
//! networks see it.
//!
//! The simulator observes `[cos θ, sin θ, θ̇, cos φ, sin φ, φ̇, θ_ref/π, φ_ref/π, ω]`
//! (spec/gyroscope.md §4). To act, a controller needs the tracking errors e = wrap(x − x_ref);
//! from that observation a network has to learn them as `cos θ·cos(π·o₆) + …`, a product of an
//! observed cosine with a cosine it must first build from a linear input. [`Observation::Errors`]
//! hands it the errors' cosines and sines instead, computed exactly from the observation (no
//! information added, none lost: θ itself does not enter the dynamics or the reward, and φ_ref is
//! recovered from φ and e_φ):
//!
//! `[cos e_θ, sin e_θ, θ̇, cos φ, sin φ, φ̇, cos e_φ, sin e_φ, ω]`, still 9-D and in [−1, 1].
//!
//! [`Observation::FineErrors`] magnifies small errors on top of that: each error's sine s becomes
//! g(s) = (s + tanh(s / [`FINE_ERROR_SCALE`])) / 2, odd and strictly increasing (so still
//! lossless, and still in [−1, 1]) with slope ≈ 50 at zero and ½ beyond a few hundredths of a
//! radian. A network (critic and actor alike) then resolves a 10⁻³ rad error as a 0.05 change of
//! its input instead of 0.001, without first growing its input weights fifty-fold.
//!
//! [`Encoded`] wraps any [`Algorithm`] so that every observation it receives — minibatches,
//! acting, evaluation, remote actors — is encoded first, while the replay buffer, datasets and
//! the wire keep the simulator's observation (the environment stays as the spec defines it; the
//! encoding is the agent's).

use std::path::Path;

use candle_core::{DType, Tensor};
use gyro_sim::OBS_DIM;
use serde::{Deserialize, Serialize};

use crate::algo::{Algorithm, Metric};
use crate::error::{invalid, Context, Result};
use crate::export::ExportedPolicy;
use crate::replay::Batch;
use crate::rng::RunRng;

/// The error scale of [`Observation::FineErrors`] [rad]: below it the feature is steep.
pub const FINE_ERROR_SCALE: f64 = 0.01;

/// g(s) = (s + tanh(s / [`FINE_ERROR_SCALE`])) / 2, the fine errors' magnification of a sine.
#[inline]
pub fn fine_error(sin_e: f64) -> f64 {
    0.5 * (sin_e + (sin_e / FINE_ERROR_SCALE).tanh())
}

/// The feature values a state at rest on its target has, under [`Observation::Errors`] and
/// [`Observation::FineErrors`] (g(0) = 0): zero errors (cos 1, sin 0) and zero gimbal velocities;
/// the gimbal angle φ and the disk speed ω are any. Pairs of (feature index, value).
///
/// There the right action is exactly zero on every model the environment draws: with the gimbals
/// at rest no gyroscopic, Coriolis or viscous torque acts and Coulomb friction holds, so any
/// voltage moves the state off the target. An anchored policy ([`crate::algos::kit`]'s
/// tanh-Gaussian with `anchor`) subtracts its network's output at this point, so that its mean
/// action there is zero by construction rather than to the precision a critic resolves.
pub const ERRORS_EQUILIBRIUM: [(usize, f32); 6] =
    [(0, 1.0), (1, 0.0), (2, 0.0), (5, 0.0), (6, 1.0), (7, 0.0)];

/// An anchor's map s ↦ s₀ = s ⊙ keep + fixed that sets its (feature index, value) pairs, as the
/// rows `(keep, fixed)` of `obs_dim` entries: keep is 0 at the set features and 1 elsewhere, fixed
/// holds their values and 0 elsewhere. The policy, its ONNX graph and its native evaluation all
/// build s₀ from these rows. [`check_anchor`] first: pairs out of range are skipped here.
pub fn anchor_masks(obs_dim: usize, features: &[(usize, f32)]) -> (Vec<f32>, Vec<f32>) {
    let mut keep = vec![1.0f32; obs_dim];
    let mut fixed = vec![0.0f32; obs_dim];
    for &(i, v) in features.iter().filter(|(i, _)| *i < obs_dim) {
        keep[i] = 0.0;
        fixed[i] = v;
    }
    (keep, fixed)
}

/// An anchor's pairs must name features `0..obs_dim` and finite values.
pub fn check_anchor(obs_dim: usize, features: &[(usize, f32)]) -> Result<()> {
    match features
        .iter()
        .find(|(i, v)| *i >= obs_dim || !v.is_finite())
    {
        Some((i, v)) => Err(invalid(format!(
            "the anchor fixes feature {i} to {v} (features 0..{obs_dim}, finite values)"
        ))),
        None => Ok(()),
    }
}

/// Which features an agent's networks see.
///
/// The default is [`Observation::Errors`]: on the gyroscope it is the difference between not
/// learning the task in 300 k environment steps and learning it in 100 k (BENCHMARKS.md,
/// "Observation features").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Observation {
    /// The simulator's observation as it is (spec/gyroscope.md §4), as the report's agents saw it.
    Raw,
    /// The tracking errors' cosines and sines in place of the angles' and the references.
    #[default]
    Errors,
    /// [`Observation::Errors`] with each error's sine magnified near zero by [`fine_error`].
    #[serde(rename = "fine-errors")]
    FineErrors,
}

impl Observation {
    pub const NAMES: &'static str = "raw, errors, fine-errors";

    pub fn parse(value: &str) -> Result<Observation> {
        match value {
            "raw" => Ok(Observation::Raw),
            "errors" => Ok(Observation::Errors),
            "fine-errors" => Ok(Observation::FineErrors),
            other => Err(invalid(format!(
                "observation `{other}` is not one of {}",
                Observation::NAMES
            ))),
        }
    }

    /// The features fixed at an equilibrium ([`ERRORS_EQUILIBRIUM`]); none for the raw
    /// observation, where the angles' and the references' entries fix no single value.
    pub fn equilibrium(self) -> Option<&'static [(usize, f32)]> {
        match self {
            Observation::Raw => None,
            Observation::Errors | Observation::FineErrors => Some(&ERRORS_EQUILIBRIUM),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Observation::Raw => "raw",
            Observation::Errors => "errors",
            Observation::FineErrors => "fine-errors",
        }
    }

    /// Encodes N observations (N × 9, row-major) in place.
    pub fn encode_in_place(self, observations: &mut [f32]) -> Result<()> {
        if !observations.len().is_multiple_of(OBS_DIM) {
            return Err(invalid(format!(
                "{} observation values are not a whole number of {OBS_DIM}-D rows",
                observations.len()
            )));
        }
        if self == Observation::Raw {
            return Ok(());
        }
        for row in observations.chunks_exact_mut(OBS_DIM) {
            let (cos_t, sin_t) = (row[0] as f64, row[1] as f64);
            let (cos_p, sin_p) = (row[3] as f64, row[4] as f64);
            let (sin_tr, cos_tr) = (std::f64::consts::PI * row[6] as f64).sin_cos();
            let (sin_pr, cos_pr) = (std::f64::consts::PI * row[7] as f64).sin_cos();
            // cos(x − r) = cos x cos r + sin x sin r;  sin(x − r) = sin x cos r − cos x sin r.
            row[0] = (cos_t * cos_tr + sin_t * sin_tr) as f32;
            row[6] = (cos_p * cos_pr + sin_p * sin_pr) as f32;
            let (sin_et, sin_ep) = (
                sin_t * cos_tr - cos_t * sin_tr,
                sin_p * cos_pr - cos_p * sin_pr,
            );
            let (sin_et, sin_ep) = match self {
                Observation::FineErrors => (fine_error(sin_et), fine_error(sin_ep)),
                _ => (sin_et, sin_ep),
            };
            row[1] = sin_et as f32;
            row[7] = sin_ep as f32;
        }
        Ok(())
    }

    /// The encoded copy of an `[N, 9]` observation tensor (same dtype and device).
    pub fn encode_tensor(self, observations: &Tensor) -> Result<Tensor> {
        if self == Observation::Raw {
            return Ok(observations.clone());
        }
        let dtype = observations.dtype();
        let mut values: Vec<f32> = observations
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .ctx("observations to encode")?;
        self.encode_in_place(&mut values)?;
        Tensor::from_vec(values, observations.shape(), observations.device())
            .and_then(|t| t.to_dtype(dtype))
            .ctx("encoded observations")
    }

    fn encode_batch(self, batch: &Batch) -> Result<Batch> {
        Ok(Batch {
            observations: self.encode_tensor(&batch.observations)?,
            next_observations: self.encode_tensor(&batch.next_observations)?,
            ..batch.clone()
        })
    }
}

/// An algorithm whose networks see [`Observation`] features instead of the raw observation.
pub struct Encoded {
    inner: Box<dyn Algorithm>,
    observation: Observation,
}

impl Encoded {
    /// `inner` wrapped when `observation` is not raw, `inner` itself otherwise.
    pub fn wrap(inner: Box<dyn Algorithm>, observation: Observation) -> Box<dyn Algorithm> {
        match observation {
            Observation::Raw => inner,
            _ => Box::new(Encoded { inner, observation }),
        }
    }
}

impl Algorithm for Encoded {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let encoded = self.observation.encode_batch(batch)?;
        self.inner.update(&encoded, rng)
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let mut encoded = observations.to_vec();
        self.observation.encode_in_place(&mut encoded)?;
        self.inner.act(&encoded, actions, rng, explore)
    }

    fn pretrain_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Option<Vec<Metric>>> {
        let encoded = self.observation.encode_batch(batch)?;
        self.inner.pretrain_step(&encoded, rng)
    }

    fn finish_pretraining(&mut self) -> Result<()> {
        self.inner.finish_pretraining()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.inner.save(dir)
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        self.inner.load(dir)
    }

    fn act_from_noise(
        &mut self,
        observations: &[f32],
        noise: &[f32],
        actions: &mut [f32],
    ) -> Result<()> {
        let mut encoded = observations.to_vec();
        self.observation.encode_in_place(&mut encoded)?;
        self.inner.act_from_noise(&encoded, noise, actions)
    }

    /// The inner policy behind this encoding (which the exported graph computes itself).
    fn exported_policy(&self) -> Result<ExportedPolicy> {
        let inner = self.inner.exported_policy()?;
        if inner.observation != Observation::Raw {
            return Err(invalid(format!(
                "{} is encoded twice ({} inside {})",
                self.name(),
                inner.observation.name(),
                self.observation.name()
            )));
        }
        Ok(ExportedPolicy {
            observation: self.observation,
            ..inner
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::f64::consts::PI;

    /// The simulator's observation of a state, written out from the spec (not the sim's code).
    fn raw(theta: f64, phi: f64, theta_ref: f64, phi_ref: f64) -> [f32; OBS_DIM] {
        [
            theta.cos() as f32,
            theta.sin() as f32,
            0.25,
            phi.cos() as f32,
            phi.sin() as f32,
            -0.5,
            (theta_ref / PI) as f32,
            (phi_ref / PI) as f32,
            0.75,
        ]
    }

    fn wrap(x: f64) -> f64 {
        (x + PI).rem_euclid(2.0 * PI) - PI
    }

    #[test]
    fn errors_are_the_wrapped_tracking_errors_and_the_rest_is_untouched() {
        let cases = [
            (0.3, -0.2, 0.1, 0.4),
            (3.0, 2.9, -3.0, -2.9), // errors across the ±π seam
            (-1.0, 0.5, -1.0, 0.5), // on the reference
            (12.0, -7.5, 2.0, 3.1), // unwrapped state angles
        ];
        for (t, p, tr, pr) in cases {
            let mut o = raw(t, p, tr, pr);
            let before = o;
            Observation::Errors.encode_in_place(&mut o).unwrap();
            let (et, ep) = (wrap(t - tr), wrap(p - pr));
            // Recover the errors from the features: the encoding must lose nothing.
            let et_back = (o[1] as f64).atan2(o[0] as f64);
            let ep_back = (o[7] as f64).atan2(o[6] as f64);
            assert!((et_back - et).abs() < 2e-6, "e_θ {et_back} vs {et}");
            assert!((ep_back - ep).abs() < 2e-6, "e_φ {ep_back} vs {ep}");
            for i in [2, 3, 4, 5, 8] {
                assert_eq!(o[i], before[i], "column {i} changed");
            }
        }
    }

    /// g⁻¹ by bisection: g is strictly increasing on [−1, 1].
    fn unfine(g: f64) -> f64 {
        let (mut lo, mut hi) = (-1.0f64, 1.0f64);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if fine_error(mid) < g {
                lo = mid
            } else {
                hi = mid
            }
        }
        0.5 * (lo + hi)
    }

    #[test]
    fn the_fine_magnification_is_odd_increasing_bounded_and_steep_at_zero() {
        let xs: Vec<f64> = (-2000..=2000).map(|i| i as f64 / 2000.0).collect();
        for w in xs.windows(2) {
            assert!(
                fine_error(w[1]) > fine_error(w[0]),
                "not increasing at {}",
                w[0]
            );
        }
        for &x in &xs {
            assert_eq!(fine_error(-x), -fine_error(x));
            assert!(fine_error(x).abs() <= 1.0);
        }
        // The slope, by central differences, against the closed form (1 + 1/scale) / 2 at zero
        // and ≈ ½ far from it.
        let slope = |x: f64| (fine_error(x + 1e-7) - fine_error(x - 1e-7)) / 2e-7;
        let at_zero = 0.5 * (1.0 + 1.0 / FINE_ERROR_SCALE);
        assert!(
            (slope(0.0) - at_zero).abs() < 1e-4 * at_zero,
            "{}",
            slope(0.0)
        );
        assert!((slope(0.2) - 0.5).abs() < 1e-6, "{}", slope(0.2));
        // A 10⁻³ rad error moves the feature by ≈ 0.05 (vs 0.001 for the plain sine).
        assert!(
            (fine_error(1e-3) - 0.0502).abs() < 2e-4,
            "{}",
            fine_error(1e-3)
        );
    }

    #[test]
    fn fine_errors_lose_nothing_and_leave_the_rest_alone() {
        let cases = [
            (0.3, -0.2, 0.1, 0.4),
            (3.0, 2.9, -3.0, -2.9),
            (-1.0, 0.5, -1.0, 0.5),
            (12.0, -7.5, 2.0, 3.1),
            (0.0012, -0.0007, 0.0, 0.0), // the precision the feature is for
        ];
        for (t, p, tr, pr) in cases {
            let mut plain = raw(t, p, tr, pr);
            Observation::Errors.encode_in_place(&mut plain).unwrap();
            let mut fine = raw(t, p, tr, pr);
            Observation::FineErrors.encode_in_place(&mut fine).unwrap();
            for i in [0, 2, 3, 4, 5, 6, 8] {
                assert_eq!(fine[i], plain[i], "column {i}");
            }
            for (c, s, e) in [(0, 1, wrap(t - tr)), (6, 7, wrap(p - pr))] {
                let back = unfine(fine[s] as f64).atan2(fine[c] as f64);
                // f32 rounding of g, divided by g's slope (≥ ½), plus the cosine's rounding.
                assert!((back - e).abs() < 2e-6, "{back} vs {e}");
            }
        }
    }

    #[test]
    fn raw_is_the_identity_and_the_tensor_path_matches_the_slice_path() {
        let rows: Vec<f32> = [raw(0.3, -0.2, 0.1, 0.4), raw(3.0, 2.9, -3.0, -2.9)]
            .concat()
            .to_vec();
        let mut same = rows.clone();
        Observation::Raw.encode_in_place(&mut same).unwrap();
        assert_eq!(same, rows);

        let t = Tensor::from_slice(&rows, (2, OBS_DIM), &Device::Cpu).unwrap();
        for (observation, dtype) in [
            (Observation::Errors, DType::F32),
            (Observation::Errors, DType::F64),
            (Observation::FineErrors, DType::F32),
        ] {
            let mut encoded = rows.clone();
            observation.encode_in_place(&mut encoded).unwrap();
            let e = observation
                .encode_tensor(&t.to_dtype(dtype).unwrap())
                .unwrap();
            assert_eq!(e.dtype(), dtype);
            assert_eq!(e.dims(), &[2, OBS_DIM]);
            let back: Vec<f32> = e
                .to_dtype(DType::F32)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(back, encoded);
        }
    }

    /// The wrapper must be exactly "encode, then the inner algorithm": acting on raw observations
    /// through it equals acting on encoded ones without it, and so does an update.
    #[test]
    fn the_wrapper_feeds_the_inner_algorithm_encoded_observations() {
        use crate::algos::{Sac, SacConfig};
        use crate::rng::seeded;
        let build = || {
            let mut cfg = SacConfig::default();
            cfg.set("hidden", "16x2").unwrap();
            Box::new(Sac::new(cfg, &mut seeded(7)).unwrap()) as Box<dyn Algorithm>
        };
        let mut wrapped = Encoded::wrap(build(), Observation::Errors);
        let mut plain = build();
        let rows: Vec<f32> = [raw(0.3, -0.2, 0.1, 0.4), raw(3.0, 2.9, -3.0, -2.9)].concat();
        let mut encoded = rows.clone();
        Observation::Errors.encode_in_place(&mut encoded).unwrap();

        let act = |algo: &mut Box<dyn Algorithm>, obs: &[f32]| {
            let mut a = vec![0.0f32; 4];
            algo.act(obs, &mut a, &mut seeded(1), true).unwrap();
            a
        };
        assert_eq!(act(&mut wrapped, &rows), act(&mut plain, &encoded));
        assert_ne!(act(&mut plain, &rows), act(&mut plain, &encoded));

        let t = |v: &[f32]| Tensor::from_slice(v, (2, OBS_DIM), &Device::Cpu).unwrap();
        let batch = |obs: &[f32]| Batch {
            observations: t(obs),
            actions: Tensor::from_slice(&[0.1f32, -0.2, 0.3, 0.4], (2, 2), &Device::Cpu).unwrap(),
            rewards: Tensor::from_slice(&[-1.0f32, -0.5], 2, &Device::Cpu).unwrap(),
            next_observations: t(obs),
            terminals: Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
            truncations: Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
        };
        let m_wrapped = wrapped.update(&batch(&rows), &mut seeded(2)).unwrap();
        let m_plain = plain.update(&batch(&encoded), &mut seeded(2)).unwrap();
        assert_eq!(m_wrapped, m_plain);
        assert_eq!(act(&mut wrapped, &rows), act(&mut plain, &encoded));
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(Observation::parse("angles").is_err());
        assert_eq!(Observation::parse("errors").unwrap(), Observation::Errors);
        for o in [
            Observation::Raw,
            Observation::Errors,
            Observation::FineErrors,
        ] {
            assert_eq!(Observation::parse(o.name()).unwrap(), o);
            let json = serde_json::to_value(o).unwrap();
            assert_eq!(json, serde_json::Value::from(o.name()));
        }
        let mut ragged = vec![0.0f32; OBS_DIM + 1];
        assert!(Observation::Errors.encode_in_place(&mut ragged).is_err());
    }
}
