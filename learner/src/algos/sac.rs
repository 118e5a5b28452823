//! SAC v2 with automatic temperature (spec §6, i.e. the ParPI critic of spec §5 without the
//! discriminator), and the pieces ParPI builds on.
//!
//! Networks: a tanh-Gaussian policy π_φ (ReLU MLP trunk s → [μ; log σ], log σ clamped to
//! [`SacConfig::log_std_min`, `SacConfig::log_std_max`]), twin critics Q_1, Q_2 (an ensemble of
//! two ReLU MLPs on [s; a]) with Polyak targets Q̄_j, and the temperature α = exp(log α).
//!
//! One update:
//! 1. critic: y = r + γ(1 − terminal)(min_j Q̄_j(s′, ã′) − α log π(ã′|s′)), ã′ ~ π(·|s′);
//!    L_Q = Σ_j mean (Q_j(s, a) − y)² (spec §0: every member regressed to the same y);
//! 2. policy: L_π = mean (α log π(a_π|s) − min_j Q_j(s, a_π)), a_π = tanh(μ + σ ε) with its graph
//!    (the critic's weights detached: only φ is stepped); with `smoothness` λ_T > 0, plus CAPS's
//!    temporal term λ_T · mean ‖tanh μ(s) − tanh μ(s′)‖ (`SoftCore::temporal_smoothness`);
//! 3. temperature: L_α = −log α · (mean sg(log π(a_π|s)) + H̄), H̄ = −dim A by default;
//! 4. Polyak: Q̄ ← τ Q + (1 − τ) Q̄.
//!
//! Steps 1 and 2 each run as two lanes of rows on both cores (`kit::lanes`: every loss is a mean
//! over rows); all draws are made for the whole batch first, so a seed gives the same numbers.
//!
//! The log-density of a = tanh u, u ~ N(μ, σ²), is the numerically stable form of spec §5:
//! log π(a|s) = Σ_i [log N(u_i; μ_i, σ_i) − 2(log 2 − u_i − softplus(−2u_i))], the last term being
//! log(1 − tanh² u_i) without cancellation at large |u|.
//!
//! Acting: `explore` samples a = tanh(μ + σ ε); otherwise a = tanh μ.

use std::path::Path;

use super::registry::AlgoConfig;
use crate::algo::{Algorithm, Metric};
use crate::error::{Context, Result};
use crate::export::ExportedPolicy;
use crate::replay::Batch;
use crate::rng::RunRng;

pub use super::kit::SacConfig;
use super::kit::*;

/// The SAC v2 agent.
pub struct Sac {
    core: SoftCore,
    config_record: ConfigRecord,
    updates: u64,
}

impl Sac {
    pub fn new(config: SacConfig, rng: &mut RunRng) -> Result<Sac> {
        let config_record = ConfigRecord::of(&config, "SAC")?;
        Ok(Sac {
            core: SoftCore::new(config, "sac", rng)?,
            config_record,
            updates: 0,
        })
    }

    pub fn config(&self) -> &SacConfig {
        self.core.config()
    }

    pub fn core(&self) -> &SoftCore {
        &self.core
    }

    pub fn alpha(&self) -> Result<f64> {
        self.core.alpha()
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }
}

impl Algorithm for Sac {
    fn name(&self) -> &'static str {
        "sac"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let bt = self.core.tensors(batch)?;
        let alpha = self.core.alpha()?;
        let discount = self.core.config().discount;
        let rows = bt.row_count()?;
        // The whole batch's draws first, in the order of steps 1 and 2: the lanes (two halves of
        // the rows on both cores, kit::lanes) then read rows of them.
        let next_eps = self.core.noise(rows, rng)?;
        let pi_eps = self.core.noise(rows, rng)?;
        // 1. critic: y = r + γ(1 − terminal)(min_j Q̄_j(s′, ã′) − α log π(ã′|s′))
        let core = &self.core;
        let critic = in_lanes("SAC's critic lanes", rows, |start, len| {
            let bt = bt.rows(start, len)?;
            let eps = next_eps.narrow(0, start, len).ctx("ã′ noise rows")?;
            let next = core.soft_value_with(&bt.s2, alpha, &eps, None)?;
            core.critic_grads(&bt, &td_target(&bt, discount, &next)?)
        })?;
        let (critic_loss, q_mean) = (lane_mean(&critic, |c| c.1), lane_mean(&critic, |c| c.2));
        let grads = merge_lane_grads(
            critic.iter().map(|(rows, c)| (*rows, &c.0)),
            &[core.critic().store()],
        )?;
        let skip_q = self.core.critic_grads_step(grads)?;
        // 2. policy, on the stepped critic: L_π = mean(α log π(a_π|s) − min_j Q_j(s, a_π))
        let core = &self.core;
        let policy = in_lanes("SAC's policy lanes", rows, |start, len| {
            let s = bt.s.narrow(0, start, len).ctx("state rows")?;
            let eps = pi_eps.narrow(0, start, len).ctx("a_π noise rows")?;
            let pi = core.sample_tracked_with(&s, &eps)?;
            let q_pi = core.critic().min_q(&s, &pi.a)?;
            let mut loss = (&pi.log_prob * alpha)
                .and_then(|l| l - q_pi)
                .and_then(|l| l.mean_all())
                .ctx("L_π")?;
            let mut distance = 0.0;
            let s2 = bt.s2.narrow(0, start, len).ctx("next-state rows")?;
            if let Some((term, d)) = core.temporal_smoothness(&s, &s2)? {
                loss = (loss + term).ctx("L_π + λ_T · D")?;
                distance = d;
            }
            let mean_log_prob = scalar(&pi.log_prob.mean_all().ctx("mean log π")?)?;
            let grads = loss.backward().ctx("backward of L_π")?;
            Ok((grads, scalar(&loss)?, mean_log_prob, distance))
        })?;
        let (actor_value, mean_log_prob) =
            (lane_mean(&policy, |p| p.1), lane_mean(&policy, |p| p.2));
        let action_change = lane_mean(&policy, |p| p.3);
        let grads = merge_lane_grads(
            policy.iter().map(|(rows, p)| (*rows, &p.0)),
            &[core.policy_store()],
        )?;
        let skip_pi = self.core.policy_grads_step(grads)?;
        // 3. temperature, 4. Polyak
        self.core.temperature_step(mean_log_prob)?;
        self.core.polyak()?;
        self.updates += 1;
        let mut metrics = vec![
            ("train/critic_loss".into(), critic_loss),
            ("train/actor_loss".into(), actor_value),
            ("train/q_mean".into(), q_mean),
            ("alpha".into(), alpha),
            ("train/entropy".into(), -mean_log_prob),
            (
                "train/nonfinite_grads".into(),
                (skip_q as u8 + skip_pi as u8) as f64,
            ),
        ];
        if self.core.config().smoothness > 0.0 {
            metrics.push(("train/action_change".into(), action_change));
        }
        Ok(metrics)
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        self.core.act(observations, actions, rng, explore)
    }

    fn exported_policy(&self) -> Result<ExportedPolicy> {
        self.core.exported_policy()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(dir, "sac")?;
        write_state(
            dir,
            "sac",
            &self.config_record,
            &[("updates", self.updates)],
        )
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let counters = read_state(dir, "sac", &self.config_record, &["updates"])?;
        self.core.load(dir, "sac")?;
        self.updates = counters[0];
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
impl AlgoConfig for SacConfig {
    type Algo = Sac;
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        SacConfig::set(self, key, value)
    }
    fn validate(&self) -> Result<()> {
        SacConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Sac> {
        Sac::new(self, rng)
    }
    fn critics(&self) -> Option<usize> {
        Some(2)
    }
    fn variant(&self) -> String {
        self.policy_variant()
    }
}

#[cfg(test)]
mod tests {
    use super::super::kit::testkit::*;
    use super::*;
    use crate::rng::normal;
    use crate::rng::{seeded, uniform};
    use candle_core::{DType, Device, Tensor};
    use gyro_sim::{ACT_DIM, OBS_DIM};

    #[test]
    fn tanh_gaussian_log_prob_matches_change_of_variables() {
        let dev = Device::Cpu;
        let mut rng = seeded(3);
        let mu = normal(&mut rng, (64, 2), DType::F64, &dev).unwrap();
        let log_std = uniform(&mut rng, -2.0, 1.0, (64, 2), DType::F64, &dev).unwrap();
        let u = (normal(&mut rng, (64, 2), DType::F64, &dev).unwrap() * 2.5).unwrap();
        let ours = vec_f64(&tanh_gaussian_log_prob(&u, &mu, &log_std).unwrap());
        // Direct: log N(u) − Σ log |da/du| with da/du = 1 − tanh² u, in f64.
        let (uv, mv, lv) = (vec_f64(&u), vec_f64(&mu), vec_f64(&log_std));
        for (r, ours) in ours.iter().enumerate() {
            let mut direct = 0.0;
            for j in 0..2 {
                let i = 2 * r + j;
                let sd = lv[i].exp();
                let z = (uv[i] - mv[i]) / sd;
                let log_n = -0.5 * z * z - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                direct += log_n - (1.0 - uv[i].tanh().powi(2)).ln();
            }
            assert!(
                (ours - direct).abs() < 1e-9 * (1.0 + direct.abs()),
                "row {r}: {ours} vs {direct}"
            );
        }
        // The density of a integrates to one over (−1, 1) (1-D, midpoint rule in a).
        let n = 200_000;
        let a: Vec<f64> = (0..n)
            .map(|i| -1.0 + (i as f64 + 0.5) * 2.0 / n as f64)
            .collect();
        let u1: Vec<f64> = a.iter().map(|a| a.atanh()).collect();
        let u1 = Tensor::from_vec(u1, (n, 1), &dev).unwrap();
        for (m, l) in [(0.3, -0.5), (-1.5, 0.7), (2.0, -2.0)] {
            let mu = Tensor::full(m, (n, 1), &dev).unwrap();
            let ls = Tensor::full(l, (n, 1), &dev).unwrap();
            let p = vec_f64(&tanh_gaussian_log_prob(&u1, &mu, &ls).unwrap());
            let mass: f64 = p.iter().map(|lp| lp.exp() * 2.0 / n as f64).sum();
            assert!(
                (mass - 1.0).abs() < 2e-3,
                "mass {mass} for μ {m}, log σ {l}"
            );
        }
        // Stable at large |u| in f32, where 1 − tanh² u underflows: log(1 − tanh² u) ≈ log 4 − 2|u|.
        let big = Tensor::new(&[[-30.0f32], [25.0], [60.0]], &dev).unwrap();
        let got = vec_f64(&log_one_minus_tanh_sq(&big).unwrap());
        for (g, u) in got.iter().zip([-30.0f64, 25.0, 60.0]) {
            let want = 4f64.ln() - 2.0 * u.abs();
            assert!(g.is_finite() && (g - want).abs() < 1e-4, "{g} vs {want}");
        }
    }

    #[test]
    fn min_q_grad_matches_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = seeded(5);
        let critic = TwinCritic::new("q", 3, 2, &[16, 16], false, DType::F64, &mut rng).unwrap();
        let s = normal(&mut rng, (6, 3), DType::F64, &dev).unwrap();
        let a = uniform(&mut rng, -0.9, 0.9, (6, 2), DType::F64, &dev).unwrap();
        let (q, g) = critic.min_q_and_grad(&s, &a).unwrap();
        assert_eq!(vec_f64(&q), vec_f64(&critic.min_q(&s, &a).unwrap()));
        let (g, base) = (vec_f64(&g), vec_f64(&a));
        let eps = 1e-6;
        for i in 0..base.len() {
            let at = |d: f64| {
                let mut p = base.clone();
                p[i] += d;
                let at = Tensor::from_vec(p, (6, 2), &dev).unwrap();
                vec_f64(&critic.min_q(&s, &at).unwrap())[i / 2]
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!((g[i] - fd).abs() < 1e-6, "∂/∂a[{i}]: {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn config_set_parses_and_rejects() {
        let mut c = SacConfig::default();
        c.set("hidden", "32x2").unwrap();
        c.set("gamma", "0.98").unwrap();
        c.set("target_entropy", "-1.5").unwrap();
        assert_eq!(c.actor_hidden, vec![32, 32]);
        assert_eq!(c.critic_hidden, vec![32, 32]);
        assert_eq!(c.discount, 0.98);
        assert_eq!(c.entropy_target(), -1.5);
        c.set("target_entropy", "auto").unwrap();
        assert_eq!(c.entropy_target(), -2.0);
        let e = c.set("nope", "1").unwrap_err().to_string();
        assert!(e.contains("unknown sac setting `nope`"), "{e}");
        assert!(c
            .set("tau", "x")
            .unwrap_err()
            .to_string()
            .contains("not a number"));
        // `set` stores; validation is once, at build.
        c.set("tau", "2").unwrap();
        assert!(c.validate().is_err());
        c.set("tau", "0.005").unwrap();
        assert!(c.set("auto_alpha", "maybe").is_err());
        let json = serde_json::to_string(&SacConfig::default()).unwrap();
        let back: SacConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, SacConfig::default());
    }

    /// Spec §7: on a one-state bandit the temperature settles where the policy's entropy equals
    /// the target −dim A (= −2), at the α of the Gaussian optimum, and the policy centers near
    /// the optimum.
    #[test]
    fn temperature_meets_the_entropy_target_on_a_bandit() {
        let m = [0.3, -0.2];
        let c = 10.0;
        let config = SacConfig {
            obs_dim: 1,
            act_dim: 2,
            actor_hidden: vec![32, 32],
            critic_hidden: vec![32, 32],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 3e-3,
            init_alpha: 0.1,
            ..SacConfig::default()
        };
        let mut rng = seeded(11);
        let mut sac = Sac::new(config, &mut rng).unwrap();
        let (total, tail) = (2000, 500);
        let (mut ent, mut alpha) = (0.0, 0.0);
        for i in 0..total {
            let batch = bandit_batch(128, &m, c, &mut rng);
            let metrics = sac.update(&batch, &mut rng).unwrap();
            if i >= total - tail {
                let get = |k: &str| metrics.iter().find(|(n, _)| n == k).unwrap().1;
                ent += get("train/entropy") / tail as f64;
                alpha += get("alpha") / tail as f64;
            }
        }
        // Gaussian optimum exp(Q/α): σ² = α/c per dim; entropy −1 per dim ⇒ α* = c·e⁻²/(2πe).
        let alpha_star = c * (-2.0f64).exp() / (2.0 * std::f64::consts::PI * std::f64::consts::E);
        let s = Tensor::zeros((1, 1), DType::F32, &Device::Cpu).unwrap();
        let mean = vec_f64(
            &sac.core
                .policy()
                .mean_action(&sac.core.policy().mlp().detached(), &s)
                .unwrap(),
        );
        eprintln!(
            "SAC bandit: entropy {ent:.3} (target −2), α {alpha:.4} (Gaussian optimum {alpha_star:.4}), mean action {mean:?}"
        );
        assert!((ent + 2.0).abs() < 0.1, "entropy {ent}");
        assert!(
            (alpha / alpha_star - 1.0).abs() < 0.3,
            "α {alpha} vs {alpha_star}"
        );
        for (got, want) in mean.iter().zip(m) {
            // A 32×2 ReLU critic's peak sits a few hundredths off the true one.
            assert!((got - want).abs() < 0.1, "mean action {mean:?}");
        }
    }

    /// An anchored policy's mean action is exactly 0 at every equilibrium (zero errors, zero
    /// velocities, any φ and ω), and elsewhere tanh(m(s) − m(s₀)) of the unanchored network with
    /// the same weights; it trains and resumes exactly like the unanchored one.
    #[test]
    fn an_anchored_policy_rests_exactly_on_the_target() {
        use crate::features::ERRORS_EQUILIBRIUM;
        let config = |anchor| SacConfig {
            actor_hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            anchor,
            ..SacConfig::default()
        };
        // `anchor` draws nothing: the same seed gives the same weights.
        let mut anchored = Sac::new(config(true), &mut seeded(4)).unwrap();
        let mut plain = Sac::new(config(false), &mut seeded(4)).unwrap();
        let n = 64;
        let features: Vec<f32> = (0..n * OBS_DIM)
            .map(|i| ((i * 7919 % 2001) as f32 / 1000.0 - 1.0) * 0.9)
            .collect();
        let mut at_rest = features.clone();
        for row in at_rest.chunks_exact_mut(OBS_DIM) {
            for &(i, v) in &ERRORS_EQUILIBRIUM {
                row[i] = v;
            }
        }
        let act = |algo: &mut Sac, s: &[f32]| {
            let mut a = vec![0.0f32; s.len() / OBS_DIM * ACT_DIM];
            algo.act(s, &mut a, &mut seeded(0), false).unwrap();
            a
        };
        assert!(act(&mut anchored, &at_rest).iter().all(|&a| a == 0.0));
        let unanchored_at_rest = act(&mut plain, &at_rest);
        assert!(unanchored_at_rest.iter().any(|a| a.abs() > 1e-3));
        // Elsewhere: tanh(m(s) − m(s₀)) from the plain network's means (atanh of its actions).
        let (a, p) = (act(&mut anchored, &features), act(&mut plain, &features));
        for (i, got) in a.iter().enumerate() {
            let want = ((p[i] as f64).atanh() - (unanchored_at_rest[i] as f64).atanh()).tanh();
            assert!((*got as f64 - want).abs() < 1e-5, "{i}: {got} vs {want}");
        }
        assert!(a.iter().zip(&p).any(|(x, y)| (x - y).abs() > 1e-3));
        // Updates move it and keep the anchor; save, load and continue are exact.
        let mut b = Sac::new(config(true), &mut seeded(2)).unwrap();
        check_resume(&mut anchored, &mut b, OBS_DIM, ACT_DIM, 3, 3);
        assert!(act(&mut anchored, &at_rest).iter().all(|&a| a == 0.0));
        // The anchor is part of the configuration a checkpoint must match.
        let d = tempfile::tempdir().unwrap();
        anchored.save(d.path()).unwrap();
        assert!(plain.load(d.path()).is_err());
    }

    #[test]
    fn the_smoothness_term_is_caps_temporal_distance_and_smooths_the_policy() {
        let config = |smoothness| SacConfig {
            actor_hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            anchor: true,
            smoothness,
            actor_lr: 1e-2,
            ..SacConfig::default()
        };
        let act = |algo: &mut Sac, s: &Tensor| {
            let s: Vec<f32> = s.flatten_all().unwrap().to_vec1().unwrap();
            let mut a = vec![0.0f32; s.len() / OBS_DIM * ACT_DIM];
            algo.act(&s, &mut a, &mut seeded(0), false).unwrap();
            a
        };
        // D = mean ‖tanh μ(s) − tanh μ(s′)‖ from the deterministic actions; the term is λ_T · D.
        let mut smooth = Sac::new(config(100.0), &mut seeded(6)).unwrap();
        let batch = random_batch(32, OBS_DIM, ACT_DIM, &mut seeded(8));
        let distance = |algo: &mut Sac| {
            let (a, a2) = (
                act(algo, &batch.observations),
                act(algo, &batch.next_observations),
            );
            let rows = a.chunks(ACT_DIM).zip(a2.chunks(ACT_DIM));
            rows.map(|(x, y)| {
                let sq: f64 = x
                    .iter()
                    .zip(y)
                    .map(|(p, q)| (*p as f64 - *q as f64).powi(2))
                    .sum();
                (sq + 1e-12).sqrt()
            })
            .sum::<f64>()
                / 32.0
        };
        let want = distance(&mut smooth);
        let bt = smooth.core().tensors(&batch).unwrap();
        let (term, d) = smooth
            .core()
            .temporal_smoothness(&bt.s, &bt.s2)
            .unwrap()
            .unwrap();
        assert!((d - want).abs() < 1e-5 * want, "{d} vs {want}");
        assert!((scalar(&term).unwrap() - 100.0 * want).abs() < 1e-3 * want);
        // Off, there is no term, and nothing is drawn for it: the same seed, the same weights.
        let mut plain = Sac::new(config(0.0), &mut seeded(6)).unwrap();
        assert!(plain
            .core()
            .temporal_smoothness(&bt.s, &bt.s2)
            .unwrap()
            .is_none());
        assert_eq!(distance(&mut plain), want);
        // Trained on the same batches (with a weight that dominates L_π), the smooth policy's
        // actions change less from s to s′: less than half its start and half the plain policy's.
        let mut rng = (seeded(11), seeded(11));
        for _ in 0..40 {
            let b = random_batch(32, OBS_DIM, ACT_DIM, &mut seeded(8));
            let m = smooth.update(&b, &mut rng.0).unwrap();
            assert!(m
                .iter()
                .any(|(k, v)| k == "train/action_change" && v.is_finite()));
            let m = plain.update(&b, &mut rng.1).unwrap();
            assert!(m.iter().all(|(k, _)| k != "train/action_change"));
        }
        let (smoothed, unsmoothed) = (distance(&mut smooth), distance(&mut plain));
        assert!(
            smoothed < 0.5 * want && smoothed < 0.5 * unsmoothed,
            "{smoothed} against {want} at the start and {unsmoothed} unsmoothed"
        );
        // Resume is exact; the weight is part of the configuration a checkpoint must match.
        let mut b = Sac::new(config(100.0), &mut seeded(2)).unwrap();
        check_resume(&mut smooth, &mut b, OBS_DIM, ACT_DIM, 2, 2);
        let d = tempfile::tempdir().unwrap();
        smooth.save(d.path()).unwrap();
        assert!(plain.load(d.path()).is_err());
        assert_eq!(config(0.5).variant(), "-anchored-smooth0.5");
        for bad in ["-1", "NaN", "inf"] {
            let mut c = config(0.0);
            c.set("smoothness", bad).unwrap();
            assert!(c.validate().is_err(), "{bad}");
        }
    }

    #[test]
    fn save_load_continue_is_exact() {
        let config = SacConfig {
            actor_hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            ..SacConfig::default()
        };
        let mut a = Sac::new(config.clone(), &mut seeded(1)).unwrap();
        let mut b = Sac::new(config, &mut seeded(2)).unwrap();
        check_resume(&mut a, &mut b, OBS_DIM, ACT_DIM, 3, 3);
        assert_eq!(a.updates(), 6);
        // A checkpoint of another configuration is refused.
        let d = tempfile::tempdir().unwrap();
        a.save(d.path()).unwrap();
        let mut other = Sac::new(SacConfig::default(), &mut seeded(3)).unwrap();
        assert!(other.load(d.path()).is_err());
    }
}
