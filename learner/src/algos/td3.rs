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

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::{Deserialize, Serialize};

use crate::algo::{Algorithm, Metric};
use crate::error::{ensure, invalid, Context, Result};
use crate::nn::{Activation, Mlp, MlpConfig, MlpWeights};
use crate::optim::{polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, RunRng};

use super::bc::parse_hidden;
use super::sac::{
    adam_step, batch_tensors, observation_tensor, parse_f64, parse_usize, read_state, scalar,
    td_target, to_json, write_actions, write_state, TwinCritic,
};

/// TD3 hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3Config {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub discount: f64,
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Standard deviation of the Gaussian exploration noise.
    pub action_noise: f64,
    /// Standard deviation σ̃ of the target policy smoothing noise.
    pub target_noise: f64,
    /// Clip c of the target policy smoothing noise.
    pub noise_clip: f64,
    /// Actor (and target) updates every `policy_delay` critic updates.
    pub policy_delay: u64,
    /// Global-norm gradient clipping per network (0 disables it, the TD3 default).
    pub grad_clip: f64,
    /// The minibatch size this configuration was tuned with (a loop setting, unused here).
    pub batch_size: usize,
    /// Random-action warm-up in transitions (a loop setting, unused here).
    pub warmup_transitions: u64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Td3Config {
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            discount: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            action_noise: 0.1,
            target_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            grad_clip: 0.0,
            batch_size: 256,
            // The TD3 reference implementation's `start_timesteps`.
            warmup_transitions: 25_000,
        }
    }
}

const TD3_KEYS: &str =
    "preset (default | report), obs_dim, act_dim, hidden (both nets), actor_hidden, \
critic_hidden, discount (gamma), tau, lr (both), actor_lr, critic_lr, action_noise, target_noise, \
noise_clip, policy_delay, grad_clip, batch_size, warmup_transitions";

impl Td3Config {
    /// The report's tuned agent: hidden (700, 70, 10) ReLU for both networks, γ 0.985, lr 1.5e-3,
    /// polyak 0.999 (τ = 0.001), batch 150, warm-up 20 000 transitions, action noise 0.5, target
    /// noise 0.2, noise clip 0.04, delay 2.
    pub fn report() -> Td3Config {
        Td3Config {
            actor_hidden: vec![700, 70, 10],
            critic_hidden: vec![700, 70, 10],
            discount: 0.985,
            tau: 0.001,
            actor_lr: 1.5e-3,
            critic_lr: 1.5e-3,
            action_noise: 0.5,
            target_noise: 0.2,
            noise_clip: 0.04,
            policy_delay: 2,
            batch_size: 150,
            warmup_transitions: 20_000,
            ..Td3Config::default()
        }
    }

    /// The loop's `batch_size` for this configuration.
    pub fn recommended_batch(&self) -> usize {
        self.batch_size
    }

    /// The loop's `warmup_steps` (batched environment steps) for `num_envs` environments:
    /// ⌈warmup_transitions / num_envs⌉.
    pub fn recommended_warmup(&self, num_envs: usize) -> u64 {
        self.warmup_transitions.div_ceil(num_envs.max(1) as u64)
    }

    /// Applies one `key=value` setting and validates. `preset=…` replaces every field (the
    /// observation and action sizes are kept), so give it first.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        match key {
            "preset" => {
                let (o, a) = (self.obs_dim, self.act_dim);
                *self = match value.trim() {
                    "default" => Td3Config::default(),
                    "report" => Td3Config::report(),
                    other => {
                        return Err(invalid(format!(
                            "unknown td3 preset `{other}` (default, report)"
                        )))
                    }
                };
                self.obs_dim = o;
                self.act_dim = a;
            }
            "obs_dim" => self.obs_dim = parse_usize(key, value)?,
            "act_dim" => self.act_dim = parse_usize(key, value)?,
            "hidden" => {
                let h = parse_hidden(value)?;
                self.actor_hidden = h.clone();
                self.critic_hidden = h;
            }
            "actor_hidden" => self.actor_hidden = parse_hidden(value)?,
            "critic_hidden" => self.critic_hidden = parse_hidden(value)?,
            "discount" | "gamma" => self.discount = parse_f64(key, value)?,
            "tau" => self.tau = parse_f64(key, value)?,
            "lr" => {
                let lr = parse_f64(key, value)?;
                self.actor_lr = lr;
                self.critic_lr = lr;
            }
            "actor_lr" => self.actor_lr = parse_f64(key, value)?,
            "critic_lr" => self.critic_lr = parse_f64(key, value)?,
            "action_noise" => self.action_noise = parse_f64(key, value)?,
            "target_noise" => self.target_noise = parse_f64(key, value)?,
            "noise_clip" => self.noise_clip = parse_f64(key, value)?,
            "policy_delay" => self.policy_delay = parse_usize(key, value)? as u64,
            "grad_clip" => self.grad_clip = parse_f64(key, value)?,
            "batch_size" => self.batch_size = parse_usize(key, value)?,
            "warmup_transitions" => self.warmup_transitions = parse_usize(key, value)? as u64,
            other => {
                return Err(invalid(format!(
                    "unknown td3 setting `{other}` (known: {TD3_KEYS})"
                )))
            }
        }
        self.validate()
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.obs_dim >= 1 && self.act_dim >= 1,
            "obs_dim and act_dim must be ≥ 1"
        );
        ensure!(
            !self.actor_hidden.is_empty() && !self.critic_hidden.is_empty(),
            "the actor and the critics need at least one hidden layer"
        );
        ensure!(
            (0.0..=1.0).contains(&self.discount),
            "discount must lie in [0, 1], got {}",
            self.discount
        );
        ensure!(
            (0.0..=1.0).contains(&self.tau),
            "tau must lie in [0, 1], got {}",
            self.tau
        );
        for (name, v) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)] {
            ensure!(v.is_finite() && v > 0.0, "{name} must be > 0, got {v}");
        }
        for (name, v) in [
            ("action_noise", self.action_noise),
            ("target_noise", self.target_noise),
            ("noise_clip", self.noise_clip),
            ("grad_clip", self.grad_clip),
        ] {
            ensure!(v.is_finite() && v >= 0.0, "{name} must be ≥ 0, got {v}");
        }
        ensure!(self.policy_delay >= 1, "policy_delay must be ≥ 1");
        ensure!(self.batch_size >= 1, "batch_size must be ≥ 1");
        Ok(())
    }
}

/// Target policy smoothing: clip(a + clip(σ̃ ξ, −c, c), −1, 1), ξ ~ N(0, I) from `rng`.
pub fn smoothed_target_action(
    a: &Tensor,
    noise_std: f64,
    noise_clip: f64,
    rng: &mut RunRng,
) -> Result<Tensor> {
    let xi = normal(rng, a.shape(), a.dtype(), a.device())?;
    (xi * noise_std)
        .and_then(|n| n.clamp(-noise_clip, noise_clip))
        .and_then(|n| n + a)
        .and_then(|a| a.clamp(-1.0, 1.0))
        .ctx("smoothed target action")
}

/// The TD3 agent.
pub struct Td3 {
    config: Td3Config,
    config_json: String,
    actor_store: ParamStore,
    actor_target_store: ParamStore,
    actor: Mlp,
    actor_target: Mlp,
    adam_actor: Adam,
    critic: TwinCritic,
    adam_critic: Adam,
    updates: u64,
}

impl Td3 {
    pub fn new(config: Td3Config, rng: &mut RunRng) -> Result<Td3> {
        config.validate()?;
        let config_json = to_json(&config, "TD3")?;
        let c = &config;
        let mut actor_store = ParamStore::cpu_f32();
        let actor = Mlp::new(
            &mut actor_store,
            "td3.actor",
            &MlpConfig::new(c.obs_dim, &c.actor_hidden, c.act_dim)
                .with_activation(Activation::Relu),
            rng,
        )?;
        let actor_target_store = actor_store.deep_copy()?;
        let actor_target = actor.bind(&actor_target_store)?;
        let critic = TwinCritic::new(
            "td3.critic",
            c.obs_dim,
            c.act_dim,
            &c.critic_hidden,
            false,
            DType::F32,
            rng,
        )?;
        let adam_actor = Adam::new(&actor_store, AdamConfig::default().with_lr(c.actor_lr))?;
        let adam_critic = Adam::new(critic.store(), AdamConfig::default().with_lr(c.critic_lr))?;
        Ok(Td3 {
            config,
            config_json,
            actor_store,
            actor_target_store,
            actor,
            actor_target,
            adam_actor,
            critic,
            adam_critic,
            updates: 0,
        })
    }

    pub fn config(&self) -> &Td3Config {
        &self.config
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// μ(s) = tanh(MLP(s)) on the given weights.
    fn mu(w: &MlpWeights, s: &Tensor) -> Result<Tensor> {
        w.forward(s)?.tanh().ctx("tanh actor output")
    }

    /// The deterministic action for `[N, obs]` observations.
    pub fn policy_action(&self, s: &Tensor) -> Result<Tensor> {
        Self::mu(&self.actor.detached(), s)
    }

    fn stores(&self) -> [(&'static str, &ParamStore); 4] {
        [
            ("td3.actor", &self.actor_store),
            ("td3.actor_target", &self.actor_target_store),
            ("td3.critic", self.critic.store()),
            ("td3.critic_target", self.critic.target_store()),
        ]
    }
}

impl Algorithm for Td3 {
    fn name(&self) -> &'static str {
        "td3"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let c = self.config.clone();
        let bt = batch_tensors(batch, c.obs_dim, c.act_dim, DType::F32, &Device::Cpu)?;
        // 1. critic: y = r + γ(1 − terminal) min_j Q̄_j(s′, clip(μ̄(s′) + clip(σ̃ξ, −c, c), −1, 1))
        let a2 = Self::mu(&self.actor_target.detached(), &bt.s2)?;
        let a2 = smoothed_target_action(&a2, c.target_noise, c.noise_clip, rng)?;
        let next = self.critic.target_q(&bt.s2, &a2)?.min(0).ctx("min_j Q̄_j")?;
        let y = td_target(&bt, c.discount, &next)?;
        let (loss, q_mean) = self.critic.td_loss(&bt.s, &bt.a, &y)?;
        let critic_loss = scalar(&loss)?;
        let mut skipped = adam_step(
            &loss,
            self.critic.store(),
            &mut self.adam_critic,
            c.grad_clip,
            "L_Q",
        )? as u8;
        self.updates += 1;
        let mut metrics = vec![
            ("train/critic_loss".to_string(), critic_loss),
            ("train/q_mean".to_string(), q_mean),
        ];
        // 2. delayed actor step on −mean Q_1(s, μ(s)), then both Polyak updates
        if self.updates.is_multiple_of(c.policy_delay) {
            let a = Self::mu(&self.actor.weights(), &bt.s)?;
            let q1 = self
                .critic
                .net()
                .detached()
                .member(0)?
                .forward_cat(&[&bt.s, &a])?;
            let actor_loss = q1.mean_all().and_then(|q| q.neg()).ctx("L_μ")?;
            metrics.push(("train/actor_loss".to_string(), scalar(&actor_loss)?));
            skipped += adam_step(
                &actor_loss,
                &self.actor_store,
                &mut self.adam_actor,
                c.grad_clip,
                "L_μ",
            )? as u8;
            self.critic.polyak(c.tau)?;
            polyak_update(&self.actor_target_store, &self.actor_store, c.tau)?;
        }
        metrics.push(("train/nonfinite_grads".to_string(), skipped as f64));
        Ok(metrics)
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let c = &self.config;
        let s = observation_tensor(
            observations,
            actions,
            c.obs_dim,
            c.act_dim,
            DType::F32,
            &Device::Cpu,
        )?;
        if s.dim(0).ctx("rows")? == 0 {
            return Ok(());
        }
        let mut a = self.policy_action(&s)?;
        if explore {
            let xi = normal(rng, a.shape(), a.dtype(), a.device())?;
            a = (xi * c.action_noise)
                .and_then(|n| n + a)
                .and_then(|a| a.clamp(-1.0, 1.0))
                .ctx("exploration noise")?;
        }
        write_actions(&a, actions)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        for (name, store) in self.stores() {
            store.save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
        }
        self.adam_actor
            .save(&dir.join("td3.actor.adam.safetensors"))?;
        self.adam_critic
            .save(&dir.join("td3.critic.adam.safetensors"))?;
        write_state(dir, "td3", &self.config_json, &[("updates", self.updates)])
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let counters = read_state(dir, "td3", &self.config_json, &["updates"])?;
        for (name, store) in self.stores() {
            store.load(&dir.join(format!("{name}.safetensors")))?;
        }
        self.adam_actor
            .load(&dir.join("td3.actor.adam.safetensors"))?;
        self.adam_critic
            .load(&dir.join("td3.critic.adam.safetensors"))?;
        self.updates = counters[0];
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::sac::tests::{bandit_batch, check_resume, vec_f64};
    use super::*;
    use crate::rng::seeded;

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
        assert!(c.set("policy_delay", "0").is_err());
        assert!(c.set("noise_clip", "-1").is_err());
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
