//! TD3+BC (Fujimoto & Gu, "A Minimalist Approach to Offline Reinforcement Learning", 2021): TD3
//! with a behaviour-cloning term in the actor's loss, for offline and offline-to-online training.
//!
//! Networks and the critic step are TD3's ([`super::kit::DeterministicCore`]: actor
//! μ_φ(s) = tanh(MLP(s)), twin critics, Polyak targets, target policy smoothing). The actor step,
//! every `policy_delay`-th update, minimizes
//!
//!   L_μ = −λ · mean_b Q_1(s, μ(s)) + mean_b ‖μ(s) − a‖²,   λ = α / sg(mean_b |Q_1(s, μ(s))|),
//!
//! so the Q term has a scale independent of the reward's (α = 2.5 as the paper), and the BC term
//! keeps the policy near the data's actions `a`. The paper also normalizes observations by the
//! dataset's statistics; the gyroscope's observation features are already bounded, so it is left
//! out. Acting and exploration are TD3's.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::kit::*;
use super::registry::AlgoConfig;
use crate::algo::Metric;
use crate::error::{ensure, Context, Result};
use crate::rng::RunRng;

/// TD3+BC hyperparameters: TD3's (the TD3 paper's defaults, or `preset=report`) and α.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Td3BcConfig {
    #[serde(flatten)]
    pub td3: Td3Config,
    /// α, the weight of the normalized Q term against behaviour cloning (2.5 in the paper).
    pub alpha: f64,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            td3: Td3Config::default(),
            alpha: 2.5,
        }
    }
}

impl AlgoConfig for Td3BcConfig {
    type Algo = Td3Bc;
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        match key {
            "alpha" => self.alpha = parse_f64(key, value)?,
            _ => self.td3.set(key, value)?,
        }
        Ok(())
    }
    fn validate(&self) -> Result<()> {
        ensure!(
            self.alpha.is_finite() && self.alpha >= 0.0,
            "alpha must be ≥ 0, got {}",
            self.alpha
        );
        self.td3.validate()
    }
    fn build(self, rng: &mut RunRng) -> Result<Td3Bc> {
        Td3Bc::new(self, rng)
    }
    fn update_gflop(&self, batch: usize) -> Option<f64> {
        self.td3.update_gflop(batch)
    }
    fn critics(&self) -> Option<usize> {
        Some(2)
    }
}

/// TD3+BC's actor objective: −λ mean Q_1(s, μ(s)) + mean ‖μ(s) − a‖², λ = α / sg(mean |Q_1|).
pub struct Td3BcObjective {
    pub alpha: f64,
}

impl ActorObjective for Td3BcObjective {
    const NAME: &'static str = "td3bc";
    /// λ = α / mean_b |Q_1| is a statistic of the whole batch.
    const PER_ROW: bool = false;
    fn actor_loss(
        &self,
        bt: &BatchTensors,
        pi: &Tensor,
        q: &Tensor,
    ) -> Result<(Tensor, Vec<Metric>)> {
        let q_scale = scalar(&q.abs().and_then(|q| q.mean_all()).ctx("mean |Q|")?)?;
        let lambda = self.alpha / q_scale.max(1e-6);
        let q_term = q
            .mean_all()
            .and_then(|q| q.affine(-lambda, 0.0))
            .ctx("−λ Q")?;
        let bc_term = (pi - &bt.a)
            .and_then(|d| d.sqr())
            .and_then(|d| d.sum_keepdim(1))
            .and_then(|d| d.mean_all())
            .ctx("‖μ(s) − a‖²")?;
        let loss = (&q_term + &bc_term).ctx("L_μ")?;
        let metrics = vec![
            ("td3bc/bc_loss".to_string(), scalar(&bc_term)?),
            ("td3bc/lambda".to_string(), lambda),
        ];
        Ok((loss, metrics))
    }
}

/// The TD3+BC agent: TD3's deterministic-actor core with the objective above.
pub type Td3Bc = DeterministicAgent<Td3BcObjective>;

impl Td3Bc {
    pub fn new(config: Td3BcConfig, rng: &mut RunRng) -> Result<Td3Bc> {
        AlgoConfig::validate(&config)?;
        let record = ConfigRecord::of(&config, "TD3+BC")?;
        let objective = Td3BcObjective {
            alpha: config.alpha,
        };
        DeterministicAgent::with_objective(objective, config.td3, record, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::super::kit::testkit::{bandit_batch, check_resume};
    use super::*;
    use crate::algo::Algorithm;
    use crate::rng::seeded;
    use candle_core::{Device, Tensor};
    use gyro_sim::{ACT_DIM, OBS_DIM};

    fn config(alpha: f64) -> Td3BcConfig {
        let mut c = Td3BcConfig {
            alpha,
            ..Td3BcConfig::default()
        };
        c.td3.obs_dim = 1;
        c.td3.act_dim = 2;
        c.td3.actor_hidden = vec![32, 32];
        c.td3.critic_hidden = vec![32, 32];
        c.td3.actor_lr = 1e-3;
        c.td3.critic_lr = 1e-3;
        c
    }

    fn policy_mean(agent: &mut Td3Bc) -> Vec<f32> {
        let mut a = [0.0f32; 2];
        agent.act(&[0.0], &mut a, &mut seeded(0), false).unwrap();
        a.to_vec()
    }

    /// On the one-state bandit r = −½c‖a − m‖² with data actions all at `d`: α = 0 is behaviour
    /// cloning (the actor goes to `d`), a large α lets the critic pull it towards `m`.
    #[test]
    fn alpha_trades_the_critic_against_the_data() {
        let m = [0.6, -0.4];
        let d = [-0.5, 0.5];
        let run = |alpha: f64| {
            let mut rng = seeded(11);
            let mut agent = Td3Bc::new(config(alpha), &mut rng).unwrap();
            for _ in 0..1500 {
                // The bandit's rewards for uniform actions (the critic learns Q), but the actor's
                // BC term sees actions at `d`.
                let mut batch = bandit_batch(128, &m, 4.0, &mut rng);
                let q_batch = batch.clone();
                agent
                    .core
                    .critic_step(&agent.core.batch(&q_batch).unwrap(), &mut rng)
                    .unwrap();
                batch.actions = Tensor::from_vec(
                    d.repeat(128).iter().map(|&x| x as f32).collect(),
                    (128, 2),
                    &Device::Cpu,
                )
                .unwrap();
                let bt = agent.core.batch(&batch).unwrap();
                agent.core.actor_step(&agent.objective, &bt).unwrap();
            }
            policy_mean(&mut agent)
        };
        let bc = run(0.0);
        let dist = |a: &[f32], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (*x as f64 - y).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        assert!(dist(&bc, &d) < 0.1, "α = 0 clones the data: {bc:?}");
        let rl = run(50.0);
        assert!(dist(&rl, &m) < dist(&rl, &d), "α = 50 follows Q: {rl:?}");
    }

    #[test]
    fn save_load_continue_is_exact() {
        let mut c = Td3BcConfig::default();
        c.td3.actor_hidden = vec![16, 16];
        c.td3.critic_hidden = vec![16, 16];
        let mut a = Td3Bc::new(c.clone(), &mut seeded(1)).unwrap();
        let mut b = Td3Bc::new(c, &mut seeded(2)).unwrap();
        check_resume(&mut a, &mut b, OBS_DIM, ACT_DIM, 3, 3);
        assert_eq!(a.core.updates(), 6);
    }

    #[test]
    fn settings_reach_both_parts_and_bad_values_are_refused() {
        let mut c = Td3BcConfig::default();
        AlgoConfig::set(&mut c, "alpha", "1.5").unwrap();
        AlgoConfig::set(&mut c, "hidden", "64x2").unwrap();
        assert_eq!(c.alpha, 1.5);
        assert_eq!(c.td3.actor_hidden, vec![64, 64]);
        AlgoConfig::set(&mut c, "alpha", "-1").unwrap();
        assert!(AlgoConfig::validate(&c).is_err());
        assert!(AlgoConfig::set(&mut c, "frobnicate", "1").is_err());
    }
}
