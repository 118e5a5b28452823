//! TD3 (spec §6), the gyroscope report's final agent.
//!
//! Networks: a deterministic actor μ_φ(s) = tanh(MLP(s)) (ReLU), twin critics Q_1, Q_2 on [s; a]
//! (an ensemble of two ReLU MLPs) and Polyak targets of both.
//!
//! One update:
//! 1. critic: target policy smoothing ã′ = clip(μ̄(s′) + clip(N(0, σ̃²), −c, c), −1, 1),
//!    y = r + γ(1 − terminal) min_j Q̄_j(s′, ã′), L_Q = Σ_j mean (Q_j(s, a) − y)²;
//! 2. every `policy_delay`-th update (the 2nd, 4th, … for delay 2): actor step on
//!    L_μ = −mean Q_1(s, μ_φ(s)) (critic weights detached), then the Polyak updates of the critic
//!    and actor targets (τ).
//!
//! Acting: `explore` adds Gaussian noise N(0, `action_noise`²) and clips to [−1, 1]; otherwise the
//! actor's output. The random-action warm-up is the training loop's (`warmup_steps`).
//!
//! Presets: the defaults are the TD3 paper's (256×2, γ 0.99, lr 3e-4, τ 0.005, exploration noise
//! 0.1, target noise 0.2, clip 0.5, delay 2); `preset=report` is the report's tuned agent
//! ([`Td3Config::report`]). Batch size and warm-up belong to the loop:
//! [`Td3Config::recommended_batch`] and [`Td3Config::recommended_warmup`] say what to set there
//! (the report: `batch_size = 150`, `warmup_steps = 20 000 / num_envs`).

use candle_core::Tensor;

use super::kit::*;
use super::registry::AlgoConfig;
use crate::algo::Metric;
use crate::error::{Context, Result};
use crate::rng::RunRng;

pub use super::kit::{smoothed_target_action, Td3Config};

/// TD3's actor objective: L_μ = −mean Q_1(s, μ(s)).
pub struct Td3Objective;

impl ActorObjective for Td3Objective {
    const NAME: &'static str = "td3";
    const PER_ROW: bool = true;
    fn actor_loss(
        &self,
        _: &BatchTensors,
        _: &Tensor,
        q: &Tensor,
    ) -> Result<(Tensor, Vec<Metric>)> {
        Ok((q.mean_all().and_then(|q| q.neg()).ctx("L_μ")?, vec![]))
    }
}

/// The TD3 agent: the deterministic-actor core (critic step, delayed actor step, Polyak) with
/// TD3's objective.
pub type Td3 = DeterministicAgent<Td3Objective>;

impl Td3 {
    pub fn new(config: Td3Config, rng: &mut RunRng) -> Result<Td3> {
        let record = ConfigRecord::of(&config, "TD3")?;
        DeterministicAgent::with_objective(Td3Objective, config, record, rng)
    }
}

impl AlgoConfig for Td3Config {
    type Algo = Td3;
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        Td3Config::set(self, key, value)
    }
    fn validate(&self) -> Result<()> {
        Td3Config::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Td3> {
        Td3::new(self, rng)
    }
    /// `-report` for the report's networks (its preset).
    fn variant(&self) -> String {
        if self.is_report() {
            "-report".into()
        } else {
            String::new()
        }
    }
    /// The report's preset also fixes the loop's batch and warm-up.
    fn loop_defaults(&self, num_envs: usize) -> Vec<(&'static str, u64)> {
        if self.is_report() {
            vec![
                ("batch_size", self.recommended_batch() as u64),
                ("warmup_steps", self.recommended_warmup(num_envs)),
            ]
        } else {
            vec![]
        }
    }
    fn update_gflop(&self, batch: usize) -> Option<f64> {
        Some(td3_update_gflop(
            (self.obs_dim, self.act_dim),
            (&self.actor_hidden, &self.critic_hidden),
            self.policy_delay,
            batch,
        ))
    }
    fn critics(&self) -> Option<usize> {
        Some(2)
    }
}

#[cfg(test)]
mod tests {
    use super::super::kit::testkit::{bandit_batch, check_resume, vec_f64};
    use super::*;
    use crate::algo::Algorithm;
    use crate::rng::seeded;
    use candle_core::{DType, Device};
    use gyro_sim::{ACT_DIM, OBS_DIM};

    #[test]
    fn presets_and_settings() {
        let mut c = Td3Config::default();
        c.set("preset", "report").unwrap();
        assert_eq!(c, Td3Config::report());
        assert_eq!(c.actor_hidden, vec![700, 70, 10]);
        assert_eq!(
            (c.discount, c.tau, c.actor_lr, c.critic_lr),
            (0.985, 0.001, 1.5e-3, 1.5e-3)
        );
        assert_eq!(
            (c.action_noise, c.target_noise, c.noise_clip, c.policy_delay),
            (0.5, 0.2, 0.04, 2)
        );
        assert_eq!(c.recommended_batch(), 150);
        assert_eq!(c.recommended_warmup(8), 2500);
        assert_eq!(c.recommended_warmup(3), 6667);
        c.set("tau", "0.002").unwrap();
        assert_eq!(c.tau, 0.002);
        let d = Td3Config::default();
        assert_eq!(
            (d.actor_hidden.clone(), d.discount, d.tau),
            (vec![256, 256], 0.99, 0.005)
        );
        assert_eq!(
            (d.action_noise, d.target_noise, d.noise_clip),
            (0.1, 0.2, 0.5)
        );
        let e = c.set("preset", "fast").unwrap_err().to_string();
        assert!(e.contains("unknown td3 preset"), "{e}");
        let e = c.set("noise", "1").unwrap_err().to_string();
        assert!(e.contains("unknown td3 setting `noise`"), "{e}");
        // `set` stores; validation is once, at build.
        c.set("policy_delay", "0").unwrap();
        assert!(c.validate().is_err());
        c.set("policy_delay", "2").unwrap();
        c.set("noise_clip", "-1").unwrap();
        assert!(c.validate().is_err());
        c.set("noise_clip", "0.5").unwrap();
        assert!(c
            .set("gamma", "abc")
            .unwrap_err()
            .to_string()
            .contains("not a number"));
    }

    #[test]
    fn target_smoothing_is_clipped() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[0.99f32, -0.5], [0.0, -0.99]], &dev).unwrap();
        let a = a.repeat((500, 1)).unwrap();
        let out = smoothed_target_action(&a, 10.0, 0.04, &mut seeded(1)).unwrap();
        let (av, ov) = (vec_f64(&a), vec_f64(&out));
        let mut moved = 0;
        for (x, y) in av.iter().zip(&ov) {
            assert!(y.abs() <= 1.0 && (y - x).abs() <= 0.04 + 1e-6, "{x} → {y}");
            moved += ((y - x).abs() > 0.039) as usize;
        }
        // σ̃ = 10 saturates the clip nearly always (except where the action bound cuts it).
        assert!(moved > av.len() / 2, "{moved} of {}", av.len());
    }

    /// The deterministic actor finds the optimum of a one-state quadratic bandit, and the actor
    /// steps only every `policy_delay` updates.
    #[test]
    fn learns_a_bandit_with_delayed_actor_updates() {
        let m = [0.4, -0.3];
        let config = Td3Config {
            obs_dim: 1,
            act_dim: 2,
            actor_hidden: vec![32, 32],
            critic_hidden: vec![32, 32],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            ..Td3Config::default()
        };
        let mut rng = seeded(4);
        let mut td3 = Td3::new(config, &mut rng).unwrap();
        for i in 0..1500 {
            let batch = bandit_batch(64, &m, 4.0, &mut rng);
            let metrics = td3.update(&batch, &mut rng).unwrap();
            let has_actor = metrics.iter().any(|(k, _)| k == "train/actor_loss");
            assert_eq!(has_actor, i % 2 == 1, "actor step at update {}", i + 1);
        }
        let s = Tensor::zeros((1, 1), DType::F32, &Device::Cpu).unwrap();
        let a = vec_f64(&td3.policy_action(&s).unwrap());
        eprintln!("TD3 bandit: action {a:?}, optimum {m:?}");
        for (x, y) in a.iter().zip(m) {
            assert!((x - y).abs() < 0.05, "action {a:?} vs {m:?}");
        }
    }

    #[test]
    fn save_load_continue_is_exact() {
        let config = Td3Config {
            actor_hidden: vec![16, 8],
            critic_hidden: vec![16, 8],
            ..Td3Config::default()
        };
        let mut a = Td3::new(config.clone(), &mut seeded(1)).unwrap();
        let mut b = Td3::new(config, &mut seeded(2)).unwrap();
        // 3 updates before: the 4th (after loading) must be an actor update.
        check_resume(&mut a, &mut b, OBS_DIM, ACT_DIM, 3, 3);
        assert_eq!(a.updates(), 6);
    }
}
