//! What the deterministic-actor algorithms (TD3, TD3+BC) share: TD3's configuration (the TD3
//! paper's defaults and the report's preset), target policy smoothing, the core that owns the
//! actor μ_φ(s) = tanh(MLP(s)), its Polyak target, the twin critics and both optimizers, and the
//! agent that runs one update: the clipped double-Q critic step, every `policy_delay`-th update
//! the actor step on the algorithm's own objective ([`ActorObjective`]: all TD3 and TD3+BC differ
//! in), then the Polyak updates.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::{Deserialize, Serialize};

use crate::algo::{Algorithm, Metric};
use crate::error::{ensure, invalid, Context, Result};
use crate::export::{ExportedPolicy, Head, Network, PolicyGraph};
use crate::nn::{Activation, Mlp, MlpConfig, MlpWeights};
use crate::optim::{polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, RunRng};

use super::{
    act_rows, batch_tensors, check_actor_critic, grads_step, in_lanes, lane_mean, merge_lane_grads,
    parse_f64, parse_hidden, parse_usize, read_state, scalar, td_target, write_state, BatchTensors,
    ConfigRecord, TwinCritic,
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

    /// Stores one `key=value` setting (validation is at build). `preset=…` replaces every field (the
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
        Ok(())
    }

    pub fn validate(&self) -> Result<()> {
        check_actor_critic(
            (self.obs_dim, self.act_dim),
            (&self.actor_hidden, &self.critic_hidden),
            (self.discount, self.tau),
            &[("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)],
        )?;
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
    smoothed_with(a, &xi, noise_std, noise_clip)
}

/// Target policy smoothing with the given standard normal `xi` (a's shape).
fn smoothed_with(a: &Tensor, xi: &Tensor, noise_std: f64, noise_clip: f64) -> Result<Tensor> {
    (xi * noise_std)
        .and_then(|n| n.clamp(-noise_clip, noise_clip))
        .and_then(|n| n + a)
        .and_then(|a| a.clamp(-1.0, 1.0))
        .ctx("smoothed target action")
}

impl Td3Config {
    /// Whether these are the report's networks ([`Td3Config::report`]).
    pub fn is_report(&self) -> bool {
        self.actor_hidden == Td3Config::report().actor_hidden
    }
}

/// Actor, its target, twin critics and their optimizers, checkpointed under `prefix`.
pub struct DeterministicCore {
    prefix: &'static str,
    config: Td3Config,
    /// The configuration checkpoints record (the algorithm's whole configuration).
    config_record: ConfigRecord,
    actor_store: ParamStore,
    actor_target_store: ParamStore,
    actor: Mlp,
    actor_target: Mlp,
    adam_actor: Adam,
    critic: TwinCritic,
    adam_critic: Adam,
    updates: u64,
}

impl DeterministicCore {
    /// `config_record` is what checkpoints of the algorithm record and compare on load.
    pub fn new(
        prefix: &'static str,
        config: Td3Config,
        config_record: ConfigRecord,
        rng: &mut RunRng,
    ) -> Result<DeterministicCore> {
        config.validate()?;
        let c = &config;
        let mut actor_store = ParamStore::cpu_f32();
        let actor = Mlp::new(
            &mut actor_store,
            &format!("{prefix}.actor"),
            &MlpConfig::new(c.obs_dim, &c.actor_hidden, c.act_dim)
                .with_activation(Activation::Relu),
            rng,
        )?;
        let actor_target_store = actor_store.deep_copy()?;
        let actor_target = actor.bind(&actor_target_store)?;
        let critic = TwinCritic::new(
            &format!("{prefix}.critic"),
            c.obs_dim,
            c.act_dim,
            &c.critic_hidden,
            false,
            DType::F32,
            rng,
        )?;
        let adam_actor = Adam::new(&actor_store, AdamConfig::default().with_lr(c.actor_lr))?;
        let adam_critic = Adam::new(critic.store(), AdamConfig::default().with_lr(c.critic_lr))?;
        Ok(DeterministicCore {
            prefix,
            config,
            config_record,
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

    /// The deterministic action for `[N, obs]` observations (no graph).
    pub fn policy_action(&self, s: &Tensor) -> Result<Tensor> {
        Self::mu(&self.actor.detached(), s)
    }

    /// μ(s) = tanh(MLP(s)) for export.
    pub fn exported_policy(&self) -> Result<ExportedPolicy> {
        Ok(ExportedPolicy::raw(PolicyGraph::Mlp {
            net: Network::from_weights(&self.actor.detached())?,
            head: Head::Tanh,
            anchor: None,
        }))
    }

    /// The batch in the networks' dtype.
    pub fn batch(&self, batch: &Batch) -> Result<BatchTensors> {
        batch_tensors(
            batch,
            self.config.obs_dim,
            self.config.act_dim,
            DType::F32,
            &Device::Cpu,
        )
    }

    /// The critic step: target policy smoothing ã′ = clip(μ̄(s′) + clip(σ̃ξ, −c, c), −1, 1),
    /// y = r + γ(1 − terminal) min_j Q̄_j(s′, ã′), L_Q = Σ_j mean (Q_j(s, a) − y)², one Adam step,
    /// the batch run as two lanes of rows ([`in_lanes`]). Counts the update; returns its
    /// telemetry and whether the gradient was non-finite.
    pub fn critic_step(
        &mut self,
        bt: &BatchTensors,
        rng: &mut RunRng,
    ) -> Result<(Vec<Metric>, bool)> {
        let c = &self.config;
        let rows = bt.row_count()?;
        let xi = normal(rng, (rows, c.act_dim), DType::F32, &Device::Cpu)?;
        let this = &*self;
        let lanes = in_lanes("TD3's critic lanes", rows, |start, len| {
            let bt = bt.rows(start, len)?;
            let a2 = Self::mu(&this.actor_target.detached(), &bt.s2)?;
            let xi = xi.narrow(0, start, len).ctx("smoothing noise rows")?;
            let a2 = smoothed_with(&a2, &xi, c.target_noise, c.noise_clip)?;
            let next = this.critic.target_q(&bt.s2, &a2)?.min(0).ctx("min_j Q̄_j")?;
            let y = td_target(&bt, c.discount, &next)?;
            let (loss, q_mean) = this.critic.td_loss(&bt.s, &bt.a, &y)?;
            let grads = loss.backward().ctx("backward of L_Q")?;
            Ok((grads, scalar(&loss)?, q_mean))
        })?;
        let metrics = vec![
            ("train/critic_loss".to_string(), lane_mean(&lanes, |l| l.1)),
            ("train/q_mean".to_string(), lane_mean(&lanes, |l| l.2)),
        ];
        let grads = merge_lane_grads(
            lanes.iter().map(|(rows, l)| (*rows, &l.0)),
            &[self.critic.store()],
        )?;
        let skipped = grads_step(
            grads,
            self.critic.store(),
            &mut self.adam_critic,
            self.config.grad_clip,
        )?;
        self.updates += 1;
        Ok((metrics, skipped))
    }

    /// Whether this update (after [`Self::critic_step`]) is one of the delayed actor updates.
    pub fn actor_due(&self) -> bool {
        self.updates.is_multiple_of(self.config.policy_delay)
    }

    /// μ_φ(s) with its graph into the actor's parameters.
    pub fn actor_action(&self, s: &Tensor) -> Result<Tensor> {
        Self::mu(&self.actor.weights(), s)
    }

    /// Q_1(s, a) `[B, 1]` with the critic's weights detached (gradients reach only `a`).
    pub fn q1(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.critic.net().detached().member(0)?.forward_cat(&[s, a])
    }

    /// The actor step on `objective`, the batch run as two lanes of rows where the objective
    /// allows ([`ActorObjective::PER_ROW`]): one Adam step on L_μ, then the Polyak updates of the
    /// critic and actor targets (τ). Returns L_μ with the objective's telemetry, and whether the
    /// gradient was non-finite.
    pub fn actor_step<O: ActorObjective>(
        &mut self,
        objective: &O,
        bt: &BatchTensors,
    ) -> Result<(Vec<Metric>, bool)> {
        let rows = bt.row_count()?;
        let this = &*self;
        let lane = |start: usize, len: usize| -> Result<(GradStore, Vec<Metric>)> {
            let bt = bt.rows(start, len)?;
            let pi = this.actor_action(&bt.s)?;
            let q = this.q1(&bt.s, &pi)?;
            let (loss, extra) = objective.actor_loss(&bt, &pi, &q)?;
            let mut metrics = vec![("train/actor_loss".to_string(), scalar(&loss)?)];
            metrics.extend(extra);
            Ok((loss.backward().ctx("backward of L_μ")?, metrics))
        };
        let lanes = if O::PER_ROW {
            in_lanes("TD3's actor lanes", rows, lane)?
        } else {
            vec![(rows, lane(0, rows)?)]
        };
        let metrics = lanes[0]
            .1
             .1
            .iter()
            .enumerate()
            .map(|(i, (name, _))| (name.clone(), lane_mean(&lanes, |l| l.1[i].1)))
            .collect();
        let grads = merge_lane_grads(
            lanes.iter().map(|(rows, l)| (*rows, &l.0)),
            &[&self.actor_store],
        )?;
        let c = &self.config;
        let skipped = grads_step(grads, &self.actor_store, &mut self.adam_actor, c.grad_clip)?;
        self.critic.polyak(c.tau)?;
        polyak_update(&self.actor_target_store, &self.actor_store, c.tau)?;
        Ok((metrics, skipped))
    }

    /// Acting: μ(s), plus N(0, `action_noise`²) clipped to [−1, 1] when exploring.
    pub fn act(
        &self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let c = &self.config;
        act_rows(
            observations,
            actions,
            (c.obs_dim, c.act_dim),
            DType::F32,
            |s| {
                let a = self.policy_action(s)?;
                if !explore {
                    return Ok(a);
                }
                let xi = normal(rng, a.shape(), a.dtype(), a.device())?;
                (xi * c.action_noise)
                    .and_then(|n| n + a)
                    .and_then(|a| a.clamp(-1.0, 1.0))
                    .ctx("exploration noise")
            },
        )
    }

    fn stores(&self) -> [(String, &ParamStore); 4] {
        let p = self.prefix;
        [
            (format!("{p}.actor"), &self.actor_store),
            (format!("{p}.actor_target"), &self.actor_target_store),
            (format!("{p}.critic"), self.critic.store()),
            (format!("{p}.critic_target"), self.critic.target_store()),
        ]
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let p = self.prefix;
        for (name, store) in self.stores() {
            store.save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
        }
        self.adam_actor
            .save(&dir.join(format!("{p}.actor.adam.safetensors")))?;
        self.adam_critic
            .save(&dir.join(format!("{p}.critic.adam.safetensors")))?;
        write_state(dir, p, &self.config_record, &[("updates", self.updates)])
    }

    pub fn load(&mut self, dir: &Path) -> Result<()> {
        let p = self.prefix;
        let counters = read_state(dir, p, &self.config_record, &["updates"])?;
        for (name, store) in self.stores() {
            store.load(&dir.join(format!("{name}.safetensors")))?;
        }
        self.adam_actor
            .load(&dir.join(format!("{p}.actor.adam.safetensors")))?;
        self.adam_critic
            .load(&dir.join(format!("{p}.critic.adam.safetensors")))?;
        self.updates = counters[0];
        Ok(())
    }
}

/// The actor's loss of a deterministic-actor algorithm, the one thing TD3 and TD3+BC differ in.
pub trait ActorObjective: Send + Sync + 'static {
    /// The algorithm's name (its checkpoints' prefix).
    const NAME: &'static str;
    /// Whether L_μ is a mean over rows of terms of one row each, so that the batch's gradient is
    /// the row-weighted sum of its lanes' ([`in_lanes`]); false where a batch statistic enters.
    const PER_ROW: bool;
    /// L_μ from the batch, the actor's action a_π = μ_φ(s) (with its graph) and Q_1(s, a_π)
    /// `[B, 1]` (critic weights detached); returns it with any telemetry of its own.
    fn actor_loss(
        &self,
        bt: &BatchTensors,
        pi: &Tensor,
        q: &Tensor,
    ) -> Result<(Tensor, Vec<Metric>)>;
}

/// A deterministic-actor agent: the [`DeterministicCore`] driven by an [`ActorObjective`].
pub struct DeterministicAgent<O: ActorObjective> {
    pub(crate) objective: O,
    pub(crate) core: DeterministicCore,
}

impl<O: ActorObjective> DeterministicAgent<O> {
    /// `config_record` is the whole configuration as checkpoints record it.
    pub fn with_objective(
        objective: O,
        config: Td3Config,
        config_record: ConfigRecord,
        rng: &mut RunRng,
    ) -> Result<Self> {
        Ok(DeterministicAgent {
            objective,
            core: DeterministicCore::new(O::NAME, config, config_record, rng)?,
        })
    }

    pub fn config(&self) -> &Td3Config {
        self.core.config()
    }

    pub fn updates(&self) -> u64 {
        self.core.updates()
    }

    /// The deterministic action for `[N, obs]` observations.
    pub fn policy_action(&self, s: &Tensor) -> Result<Tensor> {
        self.core.policy_action(s)
    }
}

impl<O: ActorObjective> Algorithm for DeterministicAgent<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let bt = self.core.batch(batch)?;
        // 1. critic on the smoothed clipped double-Q target
        let (mut metrics, critic_skipped) = self.core.critic_step(&bt, rng)?;
        let mut skipped = critic_skipped as u8;
        // 2. delayed actor step on the objective, then both Polyak updates
        if self.core.actor_due() {
            let (actor_metrics, actor_skipped) = self.core.actor_step(&self.objective, &bt)?;
            metrics.extend(actor_metrics);
            skipped += actor_skipped as u8;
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
        self.core.act(observations, actions, rng, explore)
    }

    fn exported_policy(&self) -> Result<ExportedPolicy> {
        self.core.exported_policy()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(dir)
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        self.core.load(dir)
    }
}
