//! The agent core QAM and TRQAM share: every network, target and optimizer, and the one update
//! parameterized by [`AmScales`].

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};

use serde_json::Value;

use crate::algo::{Metric, Noise};
use crate::error::{ensure, Context, Result};
use crate::export::ExportedPolicy;
use crate::flow::{bc_loss, bc_loss_sampled, clip_action, sample_actions, FlowPolicy};
use crate::nn::Mlp;
use crate::optim::{clip_grad_norm, grad_norm, polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, uniform, RunRng};

use super::*;
use crate::algos::kit::*;

// ---------------------------------------------------------------------------------------------
// The agent core
// ---------------------------------------------------------------------------------------------

/// How one update scales the adjoint-matching problem (the only thing QAM and TRQAM differ in).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AmScales {
    /// c in ã_K = −c·∇_a Q̄ (QAM: inv_temp; TRQAM: 1).
    pub adjoint: f64,
    /// σ_k = g_k·sigma (QAM: 1; TRQAM internal: 1/√(κλ); external: 1/√κ).
    pub sigma: f64,
    /// Weight of a differentiable D̂ term in v_θ's loss (TRQAM external: λ; otherwise 0).
    pub kl_penalty: f64,
}

/// ∇_a Q(s, a) of a critic the caller supplies instead of the learned one (tests, bandits):
/// given s [B, obs] and clipped actions [B, d], returns the gradient [B, d].
pub type FixedCritic<'a> = &'a (dyn Fn(&Tensor, &Tensor) -> Result<Tensor> + Sync);

/// The random numbers of one update, drawn before its parts run concurrently.
pub(crate) struct UpdateDraws {
    /// x₀ and t of L_BC's interpolant.
    bc_x0: Tensor,
    bc_t: Tensor,
    /// X_0 and the noise of the controlled rollout.
    x0: Tensor,
    noise: Tensor,
}

impl UpdateDraws {
    /// The draws of batch rows `start..start + len` (the noise is [K−1, B, d]).
    fn rows(&self, start: usize, len: usize) -> Result<UpdateDraws> {
        Ok(UpdateDraws {
            bc_x0: self.bc_x0.narrow(0, start, len).ctx("bc x₀ rows")?,
            bc_t: self.bc_t.narrow(0, start, len).ctx("bc t rows")?,
            x0: self.x0.narrow(0, start, len).ctx("x₀ rows")?,
            noise: self.noise.narrow(1, start, len).ctx("noise rows")?,
        })
    }
}

/// Everything one lane of an update computes on its rows: the gradients of its losses (means over
/// its rows) and their values.
struct Lane {
    grads: GradStore,
    /// (L_Q, mean Q(s, a)); `None` with a fixed critic.
    critic: Option<(f64, f64)>,
    policy: PolicyHalf,
}

/// What the policy half of an update hands back: gradients of v_ψ (L_BC) and v_θ (L_AM) and
/// telemetry.
struct PolicyHalf {
    grads: GradStore,
    bc_value: f64,
    am_loss: f64,
    kl: f64,
    adjoint_norm: f64,
}

/// Result of [`AmCore::update`]: telemetry and the KL estimate (for TRQAM's dual step).
pub struct AmUpdate {
    pub metrics: Vec<Metric>,
    pub kl: f64,
}

/// Every network, target and optimizer of a QAM/TRQAM agent, and the shared update.
///
/// v_θ and v_0 start as copies of v_ψ (spec §4: v_θ initialized from v_ψ; the official code draws
/// v_θ independently, which makes the first updates fight a large v_θ − v_0 gap).
pub struct AmCore {
    config: AmConfig,
    critic_store: ParamStore,
    critic: Mlp,
    critic_target_store: ParamStore,
    critic_target: Mlp,
    bc_store: ParamStore,
    bc: FlowPolicy,
    v0_store: ParamStore,
    v0: FlowPolicy,
    policy_store: ParamStore,
    policy: FlowPolicy,
    adam_critic: Adam,
    adam_bc: Adam,
    adam_policy: Adam,
    /// Updates of [`AmCore::update`] (counts of the fixed-critic ones included).
    updates: u64,
    /// BC pretraining steps of [`AmCore::bc_step`].
    bc_updates: u64,
}

const FILES: [&str; 8] = [
    "critic",
    "critic_target",
    "bc_flow",
    "reference_flow",
    "policy_flow",
    "adam_critic",
    "adam_bc",
    "adam_policy",
];

impl AmCore {
    /// Seeded initialization: the critic ensemble, then v_ψ (copied into v_0 and v_θ).
    pub fn new(config: &AmConfig, rng: &mut RunRng) -> Result<AmCore> {
        config.validate()?;
        let mut critic_store = ParamStore::cpu_f32();
        let critic = Mlp::new_ensemble(
            &mut critic_store,
            "critic",
            &config.critic_config(),
            config.critics,
            rng,
        )?;
        let critic_target_store = critic_store.deep_copy()?;
        let critic_target = critic.bind(&critic_target_store)?;
        let mut bc_store = ParamStore::cpu_f32();
        let bc = FlowPolicy::new(&mut bc_store, "flow", &config.flow_config(), rng)?;
        let v0_store = bc_store.deep_copy()?;
        let v0 = bc.bind(&v0_store)?;
        let policy_store = bc_store.deep_copy()?;
        let policy = bc.bind(&policy_store)?;
        let adam = |s: &ParamStore| Adam::new(s, AdamConfig::default().with_lr(config.lr));
        Ok(AmCore {
            adam_critic: adam(&critic_store)?,
            adam_bc: adam(&bc_store)?,
            adam_policy: adam(&policy_store)?,
            config: config.clone(),
            critic_store,
            critic,
            critic_target_store,
            critic_target,
            bc_store,
            bc,
            v0_store,
            v0,
            policy_store,
            policy,
            updates: 0,
            bc_updates: 0,
        })
    }

    pub fn config(&self) -> &AmConfig {
        &self.config
    }

    /// v_θ, the fine-tuned policy that acts.
    pub fn policy(&self) -> &FlowPolicy {
        &self.policy
    }

    /// v_0, the Polyak target of v_ψ (the reference).
    pub fn reference(&self) -> &FlowPolicy {
        &self.v0
    }

    /// v_ψ, the BC flow.
    pub fn bc_policy(&self) -> &FlowPolicy {
        &self.bc
    }

    pub fn critic(&self) -> &Mlp {
        &self.critic
    }

    pub fn critic_target(&self) -> &Mlp {
        &self.critic_target
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn bc_updates(&self) -> u64 {
        self.bc_updates
    }

    /// Every parameter store: (file stem, store), targets included.
    pub fn stores(&self) -> [(&'static str, &ParamStore); 5] {
        [
            (FILES[0], &self.critic_store),
            (FILES[1], &self.critic_target_store),
            (FILES[2], &self.bc_store),
            (FILES[3], &self.v0_store),
            (FILES[4], &self.policy_store),
        ]
    }

    fn dtype(&self) -> DType {
        self.bc_store.dtype()
    }

    fn device(&self) -> Device {
        self.bc_store.device().clone()
    }

    fn tensor(&self, t: &Tensor) -> Result<Tensor> {
        t.to_dtype(self.dtype())
            .and_then(|t| t.to_device(&self.device()))
            .ctx("batch tensor")
    }

    fn check_batch(&self, batch: &Batch) -> Result<()> {
        check_batch_shapes(batch, self.config.obs_dim, self.config.act_dim)
    }

    /// Actions of v_θ's ODE sampler for N observations (row-major N × obs → N × d): x₀ ~ N(0, I)
    /// from `rng` when exploring, x₀ = 0 (the noise's mode, so a deterministic function of s, as
    /// the evaluation protocol requires) otherwise.
    pub fn act(
        &self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        self.act_from(observations, actions, Noise::for_acting(rng, explore))
    }

    /// v_θ's ODE sampler from the given x₀ ([`Algorithm::act_from_noise`]).
    ///
    /// [`Algorithm::act_from_noise`]: crate::algo::Algorithm::act_from_noise
    pub fn act_from(&self, observations: &[f32], actions: &mut [f32], x0: Noise<'_>) -> Result<()> {
        let (o, d) = (self.config.obs_dim, self.config.act_dim);
        ensure!(
            observations.len().is_multiple_of(o) && actions.len() * o == observations.len() * d,
            "{} observation values and {} action slots do not describe N × {o} → N × {d}",
            observations.len(),
            actions.len()
        );
        let n = observations.len() / o;
        if n == 0 {
            return Ok(());
        }
        let s = Tensor::from_slice(observations, (n, o), &self.device())
            .and_then(|s| s.to_dtype(self.dtype()))
            .ctx("observations")?;
        let x0 = x0.tensor((n, d), self.dtype(), &self.device())?;
        let a: Vec<f32> = self
            .policy
            .act(&s, &x0)?
            .to_dtype(DType::F32)
            .and_then(|a| a.flatten_all())
            .and_then(|a| a.to_vec1())
            .ctx("reading actions")?;
        actions.copy_from_slice(&a);
        Ok(())
    }

    /// v_θ's sampler, the policy that acts, for export.
    pub fn exported_policy(&self) -> Result<ExportedPolicy> {
        Ok(ExportedPolicy::raw(self.policy.exported_graph()?))
    }

    /// Steps v_ψ, v_θ and (with `critic`) the critic with `grads`; returns how many groups
    /// skipped their step for a non-finite gradient.
    fn step(&mut self, mut grads: GradStore, critic: bool) -> Result<usize> {
        let clip = self.config.grad_clip;
        let mut skipped = 0;
        let mut groups: Vec<(&ParamStore, &mut Adam)> = vec![
            (&self.bc_store, &mut self.adam_bc),
            (&self.policy_store, &mut self.adam_policy),
        ];
        if critic {
            groups.insert(0, (&self.critic_store, &mut self.adam_critic));
        }
        for (store, adam) in groups {
            let norm = if clip > 0.0 {
                clip_grad_norm(&mut grads, store, clip)?
            } else {
                grad_norm(&grads, store)?
            };
            if norm.is_finite() {
                adam.step(&grads)?;
            } else {
                skipped += 1;
            }
        }
        Ok(skipped)
    }

    /// The TD loss Σ_e mean_b (Q_e(s,a) − y)² with y = r + γ(1 − terminal)·agg Q̄(s′, a′),
    /// a′ = clip(ODE of v_θ at s′ from `x0`); returns (loss, mean Q(s, a), the critic's
    /// gradients).
    fn critic_loss(&self, batch: &Batch, x0: &Tensor) -> Result<(f64, f64, GradStore)> {
        let c = &self.config;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        let r = self.tensor(&batch.rewards)?;
        let done = self.tensor(&batch.terminals)?;
        let s2 = self.tensor(&batch.next_observations)?;
        let a2 = sample_actions(&self.policy.net().detached(), &s2, x0, c.flow_steps)?;
        let (loss, q_mean, layer_grads) = td_loss_grads(
            &self.critic,
            &self.critic_target,
            TdInputs {
                s: &s,
                a: &a,
                r: &r,
                done: &done,
                s2: &s2,
                a2: &a2,
            },
            c.aggregate,
            c.rho,
            c.discount,
        )?;
        let mut grads = GradStore::default();
        self.critic.insert_grads(&mut grads, layer_grads)?;
        Ok((loss, q_mean, grads))
    }

    /// One lane of an update on the rows of `batch`: the critic's TD step (skipped without
    /// `target_x0`, the fixed-critic case) and the policy's steps 2–5. With `overlap` they run
    /// concurrently, and the reference pass beside the adjoint (how one lane uses the second
    /// core); otherwise one after the other (two lanes use both cores).
    fn lane(
        &self,
        batch: &Batch,
        target_x0: Option<&Tensor>,
        draws: &UpdateDraws,
        scales: AmScales,
        fixed: Option<FixedCritic<'_>>,
        overlap: bool,
    ) -> Result<Lane> {
        let critic_half = || -> Result<Option<(GradStore, f64, f64)>> {
            let Some(x0) = target_x0 else {
                return Ok(None);
            };
            let (value, q_mean, grads) = self.critic_loss(batch, x0)?;
            Ok(Some((grads, value, q_mean)))
        };
        let (critic, policy) = if overlap {
            let (policy, critic) = fork(
                "the critic half of the update",
                || self.policy_half(batch, draws, scales, fixed, true),
                critic_half,
            );
            (critic, policy)
        } else {
            (
                critic_half(),
                self.policy_half(batch, draws, scales, fixed, false),
            )
        };
        let (critic, mut policy) = (critic?, policy?);
        let critic = match critic {
            Some((g, value, q_mean)) => {
                policy
                    .grads
                    .extend(g)
                    .ctx("merging the critic's gradients")?;
                Some((value, q_mean))
            }
            None => None,
        };
        Ok(Lane {
            grads: std::mem::take(&mut policy.grads),
            critic,
            policy,
        })
    }

    /// Steps 2–5 of an update (BC loss and its gradient, rollout, lean adjoint, adjoint matching
    /// with v_θ's gradient), independent of the critic's step 1.
    fn policy_half(
        &self,
        batch: &Batch,
        draws: &UpdateDraws,
        scales: AmScales,
        fixed: Option<FixedCritic<'_>>,
        overlap: bool,
    ) -> Result<PolicyHalf> {
        let c = &self.config;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        // 2. BC
        let bc = bc_loss(&self.bc.net().weights(), &s, &a, &draws.bc_x0, &draws.bc_t)?;
        let bc_value = scalar(&bc)?;
        let mut grads = bc.backward().ctx("backward of L_BC")?;
        // 3. controlled rollout
        let (theta_d, v0_d) = (self.policy.net().detached(), self.v0.net().detached());
        let roll = controlled_rollout(&theta_d, &v0_d, &s, &draws.x0, &draws.noise, c.flow_steps)?;
        // 4. lean adjoint
        let grad = match fixed {
            None => critic_action_grad(&self.critic_target.detached(), &s, &roll.terminal)?.0,
            Some(f) => {
                let mask = roll
                    .terminal
                    .abs()
                    .and_then(|m| m.le(1.0))
                    .and_then(|m| m.to_dtype(self.dtype()))
                    .ctx("clip mask")?;
                f(&s, &clip_action(&roll.terminal)?)?
                    .mul(&mask)
                    .ctx("fixed critic gradient")?
            }
        };
        let a_k = (grad * (-scales.adjoint)).ctx("ã_K")?;
        let adjoint_norm = scalar(
            &a_k.sqr()
                .and_then(|t| t.sum(1))
                .and_then(|t| t.sqrt())
                .and_then(|t| t.mean_all())
                .ctx("|ã_K|")?,
        )?;
        // the adjoint and v_0 at the rollout states are independent: overlap them
        let (adjoints, vb) = if overlap {
            fork(
                "the reference pass",
                || lean_adjoint(&v0_d, &s, &roll.xs, &a_k),
                || reference_velocities(&v0_d, &s, &roll.xs),
            )
        } else {
            (
                lean_adjoint(&v0_d, &s, &roll.xs, &a_k),
                reference_velocities(&v0_d, &s, &roll.xs),
            )
        };
        let (adjoints, vb) = (adjoints?, vb?);
        // 5. adjoint matching on v_θ, gradient by hand through the rollout's own passes
        let am = adjoint_matching_grads(
            &theta_d,
            &vb,
            &s,
            &roll,
            &adjoints,
            scales.sigma,
            scales.kl_penalty,
        )?;
        self.policy.net().insert_grads(&mut grads, am.grads)?;
        Ok(PolicyHalf {
            grads,
            bc_value,
            am_loss: am.am_loss,
            kl: am.kl,
            adjoint_norm,
        })
    }

    /// One L_BC step on v_ψ alone (BC pretraining, spec §4); call [`AmCore::sync_policy_from_bc`]
    /// when it is done.
    pub fn bc_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        self.check_batch(batch)?;
        let s = self.tensor(&batch.observations)?;
        let a = self.tensor(&batch.actions)?;
        let loss = bc_loss_sampled(&self.bc.net().weights(), &s, &a, rng)?;
        let value = scalar(&loss)?;
        let mut grads = loss.backward().ctx("backward of L_BC")?;
        let norm = if self.config.grad_clip > 0.0 {
            clip_grad_norm(&mut grads, &self.bc_store, self.config.grad_clip)?
        } else {
            grad_norm(&grads, &self.bc_store)?
        };
        if norm.is_finite() {
            self.adam_bc.step(&grads)?;
        }
        self.bc_updates += 1;
        Ok(vec![("train/bc_loss".to_string(), value)])
    }

    /// Sets the learning rate of all three optimizers (schedules; the moments are kept).
    pub fn set_lr(&mut self, lr: f64) -> Result<()> {
        self.adam_critic.set_lr(lr)?;
        self.adam_bc.set_lr(lr)?;
        self.adam_policy.set_lr(lr)
    }

    /// Copies v_ψ into v_θ and v_0 (after BC pretraining, spec §4) and clears v_θ's Adam moments.
    pub fn sync_policy_from_bc(&mut self) -> Result<()> {
        self.v0_store.copy_from(&self.bc_store)?;
        self.policy_store.copy_from(&self.bc_store)?;
        self.adam_policy = Adam::new(&self.policy_store, *self.adam_policy.config())?;
        Ok(())
    }

    /// One update (spec §2 steps 1–6, with the scaling of `scales`). With `fixed` the critic is
    /// not learned: ã_K comes from the given ∇_a Q, and the critic and Q̄ are left alone.
    ///
    /// Every loss is a mean over rows and reads only parameters from before the update, so a
    /// batch of 64 rows or more is split into two lanes of rows that run on both cores
    /// ([`fork`]), each computing all of steps 1–5 on its rows; their gradients and telemetry are
    /// merged with the rows' weights. Halves of a batch cost half as much at the gyroscope's
    /// sizes, which a split between the critic's step and the policy's (unequal, and the
    /// policy's a chain of K sequential passes) could not use. Smaller batches run in one lane,
    /// the critic's step beside the policy's. Every random number is drawn first, in a fixed
    /// order, and the split depends on the batch size alone, so a seed gives the same numbers on
    /// every machine and with any number of threads.
    pub fn update(
        &mut self,
        batch: &Batch,
        rng: &mut RunRng,
        scales: AmScales,
        fixed: Option<FixedCritic<'_>>,
    ) -> Result<AmUpdate> {
        self.check_batch(batch)?;
        let c = self.config.clone();
        let (b, d) = (batch.len(), c.act_dim);
        let (dtype, dev) = (self.dtype(), self.device());
        let target_x0 = match fixed {
            None => Some(normal(rng, (b, d), dtype, &dev)?),
            Some(_) => None,
        };
        let draws = UpdateDraws {
            bc_x0: normal(rng, (b, d), dtype, &dev)?,
            bc_t: uniform(rng, 0.0, 1.0, (b, 1), dtype, &dev)?,
            x0: normal(rng, (b, d), dtype, &dev)?,
            noise: normal(
                rng,
                (c.flow_steps.saturating_sub(1).max(1), b, d),
                dtype,
                &dev,
            )?,
        };
        let this = &*self;
        // Below 2·MIN_LANE_ROWS rows one lane, its critic beside its policy chain; otherwise
        // two lanes of rows, one per core.
        let lanes: Vec<(usize, Lane)> = if row_lanes(b).len() == 1 {
            vec![(
                b,
                this.lane(batch, target_x0.as_ref(), &draws, scales, fixed, true)?,
            )]
        } else {
            in_lanes("the lanes of the update", b, |start, rows| {
                let x0 = match &target_x0 {
                    Some(x0) => Some(x0.narrow(0, start, rows).ctx("target x₀ rows")?),
                    None => None,
                };
                let (batch, draws) = (batch.rows(start, rows)?, draws.rows(start, rows)?);
                this.lane(&batch, x0.as_ref(), &draws, scales, fixed, false)
            })?
        };
        let mean = |f: &dyn Fn(&Lane) -> f64| lane_mean(&lanes, f);
        let (critic_value, q_mean) = match fixed {
            None => (
                mean(&|l| l.critic.map_or(0.0, |c| c.0)),
                mean(&|l| l.critic.map_or(0.0, |c| c.1)),
            ),
            Some(_) => (0.0, 0.0),
        };
        let (bc_value, am_loss) = (mean(&|l| l.policy.bc_value), mean(&|l| l.policy.am_loss));
        let (kl, adjoint_norm) = (mean(&|l| l.policy.kl), mean(&|l| l.policy.adjoint_norm));
        // 6. three Adam steps, Polyak
        let grads = if lanes.len() == 1 {
            lanes.into_iter().next().expect("one lane").1.grads
        } else {
            let mut stores = vec![&self.bc_store, &self.policy_store];
            if fixed.is_none() {
                stores.push(&self.critic_store);
            }
            merge_lane_grads(lanes.iter().map(|(rows, l)| (*rows, &l.grads)), &stores)?
        };
        let skipped = self.step(grads, fixed.is_none())?;
        if fixed.is_none() {
            polyak_update(&self.critic_target_store, &self.critic_store, c.tau)?;
        }
        polyak_update(&self.v0_store, &self.bc_store, c.tau)?;
        self.updates += 1;
        let metrics = vec![
            ("train/critic_loss".to_string(), critic_value),
            ("train/bc_loss".to_string(), bc_value),
            ("train/am_loss".to_string(), am_loss),
            ("train/q_mean".to_string(), q_mean),
            ("train/adjoint_norm".to_string(), adjoint_norm),
            ("train/path_kl".to_string(), kl),
            ("train/nonfinite_grads".to_string(), skipped as f64),
        ];
        Ok(AmUpdate { metrics, kl })
    }

    /// Writes every store and optimizer state, and `state` (the caller's scalars) with the
    /// algorithm's name and configuration as `state.json`, into `dir`.
    pub fn save(
        &self,
        dir: &Path,
        algorithm: &str,
        config: &ConfigRecord,
        mut state: serde_json::Map<String, Value>,
    ) -> Result<()> {
        let mut file = StateFile::new(dir, algorithm, config);
        file.fields.append(&mut state);
        if let Ok(readable) = serde_json::from_str::<Value>(config.text()) {
            file.fields.insert("config".into(), readable);
        }
        for (name, store) in self.stores() {
            store.save(&dir.join(format!("{name}.safetensors")), HashMap::new())?;
        }
        for (name, adam) in [
            (FILES[5], &self.adam_critic),
            (FILES[6], &self.adam_bc),
            (FILES[7], &self.adam_policy),
        ] {
            adam.save(&dir.join(format!("{name}.safetensors")))?;
        }
        file.fields
            .insert("updates".into(), Value::from(self.updates));
        file.fields
            .insert("bc_updates".into(), Value::from(self.bc_updates));
        file.write()
    }

    /// Restores what [`AmCore::save`] wrote and returns the caller's f64 scalars named `scalars`
    /// (read and checked before any tensor is touched).
    /// The saved `algorithm` must be `algorithm` and its configuration match `config` (a
    /// checkpoint continues exactly the run that wrote it: [`ConfigRecord::matches`]).
    pub fn load(
        &mut self,
        dir: &Path,
        algorithm: &str,
        config: &ConfigRecord,
        scalars: &[&str],
    ) -> Result<Vec<f64>> {
        let file = StateFile::read(dir, algorithm, config)?;
        let (updates, bc_updates) = (file.count("updates")?, file.count("bc_updates")?);
        let values = scalars
            .iter()
            .map(|k| file.scalar(k))
            .collect::<Result<Vec<f64>>>()?;
        for (name, store) in self.stores() {
            store.load(&dir.join(format!("{name}.safetensors")))?;
        }
        self.adam_critic
            .load(&dir.join(format!("{}.safetensors", FILES[5])))?;
        self.adam_bc
            .load(&dir.join(format!("{}.safetensors", FILES[6])))?;
        self.adam_policy
            .load(&dir.join(format!("{}.safetensors", FILES[7])))?;
        self.updates = updates;
        self.bc_updates = bc_updates;
        Ok(values)
    }
}

#[cfg(test)]
#[path = "tests.rs"]
mod tests;
